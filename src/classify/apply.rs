//! Whole-volume classification on the CPU: features in structure-of-arrays
//! chunks of rows (normalised on the fly, no copy of the volume), the
//! classifier's batched `predict_soa`, rayon over chunks. No allocation per
//! voxel: one feature buffer per worker.

use super::Classifier;
use crate::features::{FeatureError, FeatureSpec, DEFAULT_CHUNK_ROWS};
use crate::volume::Volume;

/// Certainty in [0, 1] for every voxel of `volume` (x fastest), computed
/// with `classifier` on the features `spec` defines. Shows a progress bar
/// when `show_progress`.
pub fn classify_volume(
    classifier: &dyn Classifier,
    spec: &FeatureSpec,
    volume: &Volume,
    show_progress: bool,
) -> Result<Vec<f32>, FeatureError> {
    let bar = crate::progress::bar(volume.voxel_count() as u64, "classify", show_progress);
    let out = classify_volume_observed(classifier, spec, volume, &|n| {
        bar.inc(n as u64);
        true
    })?;
    bar.finish_and_clear();
    Ok(out)
}

/// [`classify_volume`] calling `on_voxels(n)` after each chunk of `n`
/// voxels (from the worker threads: a progress count). Once it returns
/// false the remaining chunks are not classified (their features are
/// still computed) and keep certainty 0: a caller
/// that stops it (cancel) discards the result.
pub fn classify_volume_observed(
    classifier: &dyn Classifier,
    spec: &FeatureSpec,
    volume: &Volume,
    on_voxels: &(dyn Fn(usize) -> bool + Sync),
) -> Result<Vec<f32>, FeatureError> {
    if classifier.n_inputs() != spec.len() {
        return Err(FeatureError::InvalidSpec(format!(
            "the classifier takes {} inputs, the feature spec defines {}",
            classifier.n_inputs(),
            spec.len()
        )));
    }
    crate::volume::check_allocation(volume.voxel_count() as u64 * 4, "the certainty volume")
        .map_err(|e| FeatureError::InvalidSpec(e.to_string()))?;
    let stopped = std::sync::atomic::AtomicBool::new(false);
    let mut out = vec![0.0f32; volume.voxel_count()];
    spec.par_apply(volume, DEFAULT_CHUNK_ROWS, &mut out, |x, n, o| {
        use std::sync::atomic::Ordering::Relaxed;
        if stopped.load(Relaxed) {
            return;
        }
        classifier.predict_soa(x, n, o);
        if !on_voxels(n) {
            stopped.store(true, Relaxed);
        }
    })?;
    Ok(out)
}
