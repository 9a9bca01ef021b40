//! The measurement harness behind `volpaint bench`: times training and
//! whole-volume classification of each learner on one volume, side by side in
//! one run, and scores them against the truth when known.

use std::time::Instant;

pub mod plot;
pub mod sweep;

use serde::Serialize;

use crate::classify::apply::classify_volume;
use crate::classify::metrics::{certainty_to_mask, dice};
use crate::classify::mlp::MlpParams;
use crate::classify::model::AnyClassifier;
use crate::classify::svm::{Svm, SvmModel, SvmParams};
use crate::classify::train::{train_material, LearnerChoice, TrainError};
use crate::classify::TrainingSet;
use crate::features::{FeatureError, FeatureSpec};
use crate::paint::LabelVolume;
use crate::volume::Volume;

/// One measured configuration.
#[derive(Debug, Clone, Serialize)]
pub struct BenchRow {
    pub name: String,
    pub path: String,
    pub samples: usize,
    pub support_vectors: Option<usize>,
    pub train_s: Option<f64>,
    /// Best of `repeats` whole-volume runs, features included.
    pub classify_s: f64,
    pub voxels_per_s: f64,
    pub dice: Option<f64>,
    pub model_bytes: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Features(#[from] FeatureError),
    #[error(transparent)]
    Prune(#[from] crate::classify::prune::PruneError),
    #[error("bench: {0}")]
    Other(String),
}

/// Best wall time of `repeats` runs of `f` (the machine is shared: the
/// minimum is the least disturbed run) and the last result.
pub fn best_of<T>(repeats: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut best = f64::INFINITY;
    let mut last = None;
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        let r = f();
        best = best.min(t.elapsed().as_secs_f64());
        last = Some(r);
    }
    (best, last.expect("at least one run"))
}

/// An SVM with exactly `n_sv` support vectors taken from real feature rows
/// of `set` (alternating coefficient signs): classify cost depends only on
/// the support-vector count, so this times "an SVM with N SVs" honestly
/// without tuning a training run to land on N.
pub fn timing_svm(set: &TrainingSet, n_sv: usize, gamma: f64) -> Result<Svm, BenchError> {
    let nf = set.n_features;
    if set.is_empty() {
        return Err(BenchError::Other("no samples for the timing SVM".into()));
    }
    let sv: Vec<f32> = (0..n_sv)
        .flat_map(|i| set.row(i * 7919 % set.len()).to_vec())
        .collect();
    let coef: Vec<f64> = (0..n_sv)
        .map(|i| if i % 2 == 0 { 0.5 } else { -0.5 })
        .collect();
    let model: SvmModel = serde_json::from_value(serde_json::json!({
        "n_features": nf,
        "gamma": gamma,
        "support_vectors": sv,
        "dual_coef": coef,
        "bias": 0.0,
        "platt_slope": 1.0,
    }))
    .map_err(|e| BenchError::Other(e.to_string()))?;
    Svm::from_model(model, SvmParams::default()).map_err(|e| BenchError::Other(e.to_string()))
}

fn row(
    name: String,
    classifier: &AnyClassifier,
    spec: &FeatureSpec,
    volume: &Volume,
    truth: Option<&[bool]>,
    repeats: usize,
    train: Option<(f64, usize)>,
) -> Result<BenchRow, BenchError> {
    let (classify_s, certainty) = best_of(repeats, || {
        classify_volume(classifier.as_classifier(), spec, volume, false)
    });
    let certainty = certainty?;
    let dice = truth.map(|t| dice(&certainty_to_mask(&certainty, 0.5), t));
    let support_vectors = match classifier {
        AnyClassifier::Svm(s) => Some(s.model().n_support()),
        AnyClassifier::Mlp(_) => None,
    };
    Ok(BenchRow {
        name,
        path: "cpu".into(),
        samples: train.map(|t| t.1).unwrap_or(0),
        support_vectors,
        train_s: train.map(|t| t.0),
        classify_s,
        voxels_per_s: volume.voxel_count() as f64 / classify_s,
        dice,
        model_bytes: serde_json::to_string(classifier)
            .map(|s| s.len())
            .unwrap_or(0),
    })
}

/// CPU rows: MLP 11-8-1 and 11-32-1 and the RBF-SVM trained from `labels`
/// (material 1), plus SVMs with exactly 100 and 800 support vectors.
pub fn cpu_rows(
    volume: &Volume,
    labels: &LabelVolume,
    spec: &FeatureSpec,
    truth: Option<&[bool]>,
    repeats: usize,
) -> Result<Vec<BenchRow>, BenchError> {
    let mut rows = Vec::new();
    let mut set = TrainingSet::new(spec.len());
    let mut gamma = 1.0 / spec.len() as f64;
    for (name, learner) in [
        (
            format!("MLP {}-8-1", spec.len()),
            LearnerChoice::Mlp(MlpParams::default()),
        ),
        (
            format!("MLP {}-32-1", spec.len()),
            LearnerChoice::Mlp(MlpParams {
                hidden: 32,
                ..MlpParams::default()
            }),
        ),
        (
            "RBF-SVM (trained)".to_string(),
            LearnerChoice::Svm(SvmParams::default()),
        ),
    ] {
        let trained = train_material(volume, labels, spec, 1, &learner, None)?;
        if let AnyClassifier::Svm(s) = &trained.material.classifier {
            gamma = s.model().gamma();
        }
        let train = (trained.material.training_seconds, trained.set.len());
        rows.push(row(
            name,
            &trained.material.classifier,
            spec,
            volume,
            truth,
            repeats,
            Some(train),
        )?);
        set = trained.set;
    }
    for n_sv in [100, 800] {
        let svm = AnyClassifier::Svm(timing_svm(&set, n_sv, gamma)?);
        rows.push(row(
            format!("RBF-SVM, exactly {n_sv} SVs (timing)"),
            &svm,
            spec,
            volume,
            None,
            repeats,
            None,
        )?);
    }
    Ok(rows)
}

/// Time of one whole-volume feature pass (no classifier), best of `repeats`.
pub fn features_only_s(
    spec: &FeatureSpec,
    volume: &Volume,
    repeats: usize,
) -> Result<f64, BenchError> {
    let mut sink = vec![0.0f32; volume.voxel_count()];
    let (s, r) = best_of(repeats, || {
        spec.par_apply(
            volume,
            crate::features::DEFAULT_CHUNK_ROWS,
            &mut sink,
            |x, n, o| {
                o[..n].copy_from_slice(&x[..n]);
            },
        )
    });
    r?;
    Ok(s)
}

/// Prints rows as a table.
pub fn print_table(rows: &[BenchRow]) {
    println!(
        "{:<38} {:>5} {:>8} {:>6} {:>9} {:>11} {:>12} {:>7} {:>8}",
        "configuration",
        "path",
        "samples",
        "SVs",
        "train s",
        "classify s",
        "Mvoxels/s",
        "Dice",
        "bytes"
    );
    for r in rows {
        println!(
            "{:<38} {:>5} {:>8} {:>6} {:>9} {:>11.3} {:>12.1} {:>7} {:>8}",
            r.name,
            r.path,
            r.samples,
            r.support_vectors
                .map(|n| n.to_string())
                .unwrap_or_else(|| "-".into()),
            r.train_s
                .map(|t| format!("{t:.3}"))
                .unwrap_or_else(|| "-".into()),
            r.classify_s,
            r.voxels_per_s / 1e6,
            r.dice
                .map(|d| format!("{d:.4}"))
                .unwrap_or_else(|| "-".into()),
            r.model_bytes
        );
    }
}
