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
    if classifier.n_inputs() != spec.len() {
        return Err(FeatureError::InvalidSpec(format!(
            "the classifier takes {} inputs, the feature spec defines {}",
            classifier.n_inputs(),
            spec.len()
        )));
    }
    crate::volume::check_allocation(volume.voxel_count() as u64 * 4, "the certainty volume")
        .map_err(|e| FeatureError::InvalidSpec(e.to_string()))?;
    let bar = crate::progress::bar(volume.voxel_count() as u64, "classify", show_progress);
    let mut out = vec![0.0f32; volume.voxel_count()];
    spec.par_apply(volume, DEFAULT_CHUNK_ROWS, &mut out, |x, n, o| {
        classifier.predict_soa(x, n, o);
        bar.inc(n as u64);
    })?;
    bar.finish_and_clear();
    Ok(out)
}
