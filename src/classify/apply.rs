//! Whole-volume classification on the CPU: features row by row in
//! structure-of-arrays chunks, the classifier's batched `predict_soa`, rayon
//! over z slices. No allocation per voxel: one feature buffer per task.

use rayon::prelude::*;

use super::Classifier;
use crate::features::{FeatureError, FeatureSpec};
use crate::volume::Volume;

/// Certainty in [0, 1] for every voxel of `volume` (x fastest), computed
/// with `classifier` on the features `spec` defines. Shows a progress bar
/// over z slices when `show_progress`.
pub fn classify_volume(
    classifier: &dyn Classifier,
    spec: &FeatureSpec,
    volume: &Volume,
    show_progress: bool,
) -> Result<Vec<f32>, FeatureError> {
    spec.check_volume(volume)?;
    if classifier.n_inputs() != spec.len() {
        return Err(FeatureError::InputCountMismatch {
            classifier: classifier.n_inputs(),
            spec: spec.len(),
        });
    }
    let [nx, ny, nz] = volume.dims();
    let n_features = spec.len();
    let bar = crate::progress::bar(nz as u64, "classify", show_progress);
    let mut out = vec![0.0f32; nx * ny * nz];
    out.par_chunks_mut(nx * ny)
        .enumerate()
        .for_each_init(
            || vec![0.0f32; n_features * nx],
            |features, (z, slice_out)| {
                for (y, row_out) in slice_out.chunks_mut(nx).enumerate() {
                    spec.extract_row_soa(volume, y, z, features);
                    classifier.predict_soa(features, nx, row_out);
                }
                bar.inc(1);
            },
        );
    bar.finish_and_clear();
    Ok(out)
}
