//! The classified slice: certainty of one axis slice, computed on the CPU
//! from that slice's voxels only.

use std::time::Instant;

use crate::classify::Classifier;
use crate::features::{FeatureError, FeatureSpec};
use crate::paint::Axis;
use crate::volume::Volume;

/// Voxels per batch: the features of a batch (≤ 24 × 1024 floats) stay in
/// L2 while the classifier runs over them.
const BATCH: usize = 1024;

/// Certainty in [0, 1] of every voxel of one slice, `certainty[v * width + u]`
/// in the slice's (u, v) coordinates (see [`crate::paint::Stroke`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ClassifiedSlice {
    pub axis: Axis,
    pub slice: usize,
    pub width: usize,
    pub height: usize,
    pub certainty: Vec<f32>,
    /// Trainer generation of the model that produced it.
    pub generation: u64,
    pub classify_ms: f64,
}

/// (width, height) of a slice on `axis`: the sizes of its (u, v) axes.
pub fn slice_dims(dims: [usize; 3], axis: Axis) -> (usize, usize) {
    let (u, v) = axis.in_plane();
    (dims[u], dims[v])
}

/// Linear voxel index of slice pixel (u, v) of slice `slice` on `axis`.
pub fn slice_voxel_index(dims: [usize; 3], axis: Axis, slice: usize, u: usize, v: usize) -> usize {
    let mut p = [0usize; 3];
    let (ua, va) = axis.in_plane();
    p[axis.index()] = slice;
    p[ua] = u;
    p[va] = v;
    (p[2] * dims[1] + p[1]) * dims[0] + p[0]
}

/// Classifies one slice. Features come from [`FeatureSpec::extract_samples`]
/// (the scalar reference path, identical to whole-volume classification),
/// in batches transposed to the classifier's feature-major layout.
pub fn classify_slice(
    classifier: &dyn Classifier,
    spec: &FeatureSpec,
    volume: &Volume,
    axis: Axis,
    slice: usize,
) -> Result<ClassifiedSlice, FeatureError> {
    let start = Instant::now();
    if classifier.n_inputs() != spec.len() {
        return Err(FeatureError::InvalidSpec(format!(
            "the classifier takes {} inputs, the feature spec defines {}",
            classifier.n_inputs(),
            spec.len()
        )));
    }
    let dims = volume.dims();
    if slice >= dims[axis.index()] {
        return Err(FeatureError::InvalidSpec(format!(
            "slice {slice} on axis {axis:?} is outside the volume (size {})",
            dims[axis.index()]
        )));
    }
    let (width, height) = slice_dims(dims, axis);
    let n = width * height;
    let nf = spec.len();
    let mut certainty = vec![0.0f32; n];
    let mut indices = Vec::with_capacity(BATCH);
    let mut soa = vec![0.0f32; nf * BATCH];
    for (b, out) in certainty.chunks_mut(BATCH).enumerate() {
        indices.clear();
        indices.extend(
            (b * BATCH..b * BATCH + out.len())
                .map(|p| slice_voxel_index(dims, axis, slice, p % width, p / width)),
        );
        let rows = spec.extract_samples(volume, &indices)?;
        let m = out.len();
        for (i, row) in rows.chunks_exact(nf).enumerate() {
            for (f, &x) in row.iter().enumerate() {
                soa[f * m + i] = x;
            }
        }
        classifier.predict_soa(&soa[..nf * m], m, out);
    }
    Ok(ClassifiedSlice {
        axis,
        slice,
        width,
        height,
        certainty,
        generation: 0,
        classify_ms: start.elapsed().as_secs_f64() * 1e3,
    })
}
