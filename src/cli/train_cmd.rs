//! `volpaint train`: train one classifier per painted material.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use clap::{Args, ValueEnum};

use super::RawArgs;
use crate::classify::mlp::MlpParams;
use crate::classify::model::{ModelFile, SourceInfo};
use crate::classify::svm::{Gamma, SvmParams};
use crate::classify::train::{train_material, LearnerChoice};
use crate::features::{FeatureSpec, Inputs};
use crate::paint::LabelVolume;
use crate::volume::Volume;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ClassifierKind {
    Mlp,
    Svm,
}

#[derive(Debug, Args)]
pub struct LearnerArgs {
    /// Learner: a 3-layer neural network or an RBF support-vector machine.
    #[arg(long, value_enum, default_value_t = ClassifierKind::Mlp)]
    pub classifier: ClassifierKind,
    /// Inputs, comma-separated: value, gradient, neighbors, position (grid) or position-mm; or all.
    #[arg(long, default_value = "all")]
    pub features: String,
    /// MLP hidden-layer size.
    #[arg(long, default_value_t = 8)]
    pub hidden: usize,
    /// SVM penalty C.
    #[arg(long, default_value_t = 1.0)]
    pub c: f64,
    /// SVM RBF gamma (default: 'scale' = 1 / (n_features * variance)).
    #[arg(long)]
    pub gamma: Option<f64>,
    /// Cap on training samples (balanced subsample); default depends on the learner.
    #[arg(long)]
    pub max_samples: Option<usize>,
    /// Seed for weight initialisation and sampling.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

impl LearnerArgs {
    pub fn learner(&self) -> Result<LearnerChoice> {
        Ok(match self.classifier {
            ClassifierKind::Mlp => {
                if self.hidden == 0 || self.hidden > 4096 {
                    bail!("--hidden must be between 1 and 4096, got {}", self.hidden);
                }
                LearnerChoice::Mlp(MlpParams {
                    hidden: self.hidden,
                    seed: self.seed,
                    ..MlpParams::default()
                })
            }
            ClassifierKind::Svm => {
                if !(self.c.is_finite() && self.c > 0.0) {
                    bail!("--c must be a finite number > 0, got {}", self.c);
                }
                if let Some(g) = self.gamma {
                    if !(g.is_finite() && g > 0.0) {
                        bail!("--gamma must be a finite number > 0, got {g}");
                    }
                }
                LearnerChoice::Svm(SvmParams {
                    c: self.c,
                    gamma: self.gamma.map(Gamma::Value).unwrap_or(Gamma::Scale),
                    ..SvmParams::default()
                })
            }
        })
    }
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    #[arg(long)]
    pub volume: PathBuf,
    /// Label volume (NIfTI): 0 unpainted, 1 out, k >= 2 material k-1.
    #[arg(long)]
    pub labels: PathBuf,
    #[command(flatten)]
    pub learner: LearnerArgs,
    /// Train only this material (1-based); default: every painted material.
    #[arg(long)]
    pub material: Option<u8>,
    /// Model file to write (JSON).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub raw: RawArgs,
}

/// Loads a label volume and checks it lies on `volume`'s grid.
pub fn load_labels(path: &Path, volume: &Volume) -> Result<LabelVolume> {
    Ok(LabelVolume::load_nifti(path, volume)?)
}

pub fn run(args: TrainArgs) -> Result<()> {
    let volume = super::load_volume(&args.volume, &args.raw)?;
    let labels = load_labels(&args.labels, &volume)?;
    let inputs = Inputs::parse(&args.learner.features, volume.channels())?;
    let spec = FeatureSpec::for_volume(&volume, inputs)?;
    let learner = args.learner.learner()?;
    let materials: Vec<u8> = match args.material {
        Some(m) if m >= 1 && m < 255 => vec![m],
        Some(m) => bail!("--material must be between 1 and 254, got {m}"),
        None => labels.materials_present(),
    };
    if materials.is_empty() {
        bail!(
            "{}: no material paint found (labels >= 2); paint 'in' voxels first",
            args.labels.display()
        );
    }
    let mut trained = Vec::new();
    for &m in &materials {
        let t = train_material(
            &volume,
            &labels,
            &spec,
            m,
            &learner,
            args.learner.max_samples,
        )?;
        println!(
            "material {m}: {} — {} in / {} out samples, {} iterations, training error {:.4}, {:.2} s",
            t.material.classifier.summary(),
            t.material.samples_in,
            t.material.samples_out,
            t.report.iterations,
            t.report.error,
            t.material.training_seconds
        );
        trained.push(t.material);
    }
    let model = ModelFile::new(spec, trained, SourceInfo::of(&volume, Some(&args.volume)));
    model.save(&args.out)?;
    println!(
        "wrote {} ({} bytes)",
        args.out.display(),
        std::fs::metadata(&args.out)?.len()
    );
    Ok(())
}
