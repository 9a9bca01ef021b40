//! Training one material's classifier from paint: gather samples, build the
//! chosen learner, train it, and package it for the model file.

use std::time::Instant;

use thiserror::Error;

use super::mlp::{Mlp, MlpParams};
use super::model::{AnyClassifier, MaterialModel};
use super::svm::{Svm, SvmParams};
use super::{Classifier, TrainReport, TrainingSet};
use crate::features::FeatureSpec;
use crate::paint::{gather_samples, LabelVolume};
use crate::volume::Volume;

#[derive(Debug, Error)]
pub enum TrainError {
    #[error("material {material} has no 'in' paint (label {label}): paint some voxels of the material first")]
    NoInPaint { material: u8, label: u8 },
    #[error("material {material} has no 'out' paint: paint some background (label 1) or another material first")]
    NoOutPaint { material: u8 },
    #[error(transparent)]
    Paint(#[from] crate::paint::PaintError),
    #[error(transparent)]
    Mlp(#[from] super::mlp::MlpError),
    #[error(transparent)]
    Svm(#[from] super::svm::SvmError),
}

/// Which learner to train and its size.
#[derive(Debug, Clone)]
pub enum LearnerChoice {
    Mlp(MlpParams),
    Svm(SvmParams),
}

impl LearnerChoice {
    /// Default cap on training samples: the MLP's cost grows linearly, SMO's
    /// roughly quadratically, so the SVM gets fewer (balanced) samples —
    /// the paper's SVM needed ~10x fewer samples than its network.
    pub fn default_max_samples(&self) -> usize {
        match self {
            LearnerChoice::Mlp(_) => 20_000,
            LearnerChoice::Svm(_) => 4_000,
        }
    }
}

/// A trained material and what its training did.
pub struct Trained {
    pub material: MaterialModel,
    pub report: TrainReport,
    pub set: TrainingSet,
}

/// Gathers `material`'s samples from `labels` (other materials' paint counts
/// as "out"), trains the chosen learner to its stopping rule and returns it
/// ready for the model file.
pub fn train_material(
    volume: &Volume,
    labels: &LabelVolume,
    spec: &FeatureSpec,
    material: u8,
    learner: &LearnerChoice,
    max_samples: Option<usize>,
) -> Result<Trained, TrainError> {
    labels.check_grid(volume)?;
    let max = max_samples.unwrap_or_else(|| learner.default_max_samples());
    let set = gather_samples(labels, volume, spec, material, Some(max))?;
    let n_in = set.count_in();
    if n_in == 0 {
        return Err(TrainError::NoInPaint {
            material,
            label: crate::paint::material_label(material),
        });
    }
    if n_in == set.len() {
        return Err(TrainError::NoOutPaint { material });
    }
    let start = Instant::now();
    let mut classifier = match learner {
        LearnerChoice::Mlp(p) => AnyClassifier::Mlp(Mlp::new(spec.len(), p.clone())?),
        LearnerChoice::Svm(p) => AnyClassifier::Svm(Svm::new(spec.len(), p.clone())?),
    };
    let report = classifier.train(&set);
    let training_seconds = start.elapsed().as_secs_f64();
    Ok(Trained {
        material: MaterialModel {
            name: format!("material {material}"),
            label: crate::paint::material_label(material),
            colour: default_colour(material),
            classifier,
            samples_in: n_in,
            samples_out: set.len() - n_in,
            training_seconds,
        },
        report,
        set,
    })
}

/// Distinct default colours per material, linear RGB: the linear values of
/// the sRGB colours pink ff73b3, sky 4dccff, amber ffcc33, green 66ff66,
/// violet cc80ff and orange ff804d, which the colour picker, the paint
/// overlay and the 3-D view show.
pub fn default_colour(material: u8) -> [f32; 3] {
    const PALETTE: [[f32; 3]; 6] = [
        [1.0, 0.171, 0.448],
        [0.073, 0.604, 1.0],
        [1.0, 0.604, 0.033],
        [0.133, 1.0, 0.133],
        [0.604, 0.214, 1.0],
        [1.0, 0.214, 0.073],
    ];
    PALETTE[(material.max(1) as usize - 1) % PALETTE.len()]
}
