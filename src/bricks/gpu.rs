//! Bricks through the Vulkan compute classifier: each brick is uploaded
//! with its halo, classified by the compute shader for every material, read
//! back, and its interior kept. Same features as the CPU bricks (positions
//! to the last f32 bit, see `gpu::classify::brick_position_from_voxel`), so
//! results agree with the in-memory GPU path within the GPU tolerance.

use std::sync::Arc;

use super::BrickError;
use crate::classify::model::AnyClassifier;
use crate::features::{BrickPlacement, FeatureSpec};
use crate::gpu::{GpuClassifier, GpuClassifyOptions, GpuContext};
use crate::volume::{Volume, VoxelData};

/// A GPU classifier with the materials and options bricks are classified with.
pub struct GpuBricks {
    classifier: GpuClassifier,
    materials: Vec<AnyClassifier>,
    options: GpuClassifyOptions,
    /// Seconds spent uploading, classifying (dispatch + readback) so far.
    pub upload_s: f64,
    pub classify_s: f64,
}

impl GpuBricks {
    pub fn new(
        ctx: &Arc<GpuContext>,
        materials: Vec<AnyClassifier>,
        options: GpuClassifyOptions,
    ) -> GpuBricks {
        GpuBricks {
            classifier: GpuClassifier::new(ctx),
            materials,
            options,
            upload_s: 0.0,
            classify_s: 0.0,
        }
    }

    /// As [`super::classify_brick_cpu`], on the GPU. `brick` is consumed
    /// into an uploadable volume.
    pub fn classify_brick(
        &mut self,
        spec: &FeatureSpec,
        brick: &VoxelData,
        placement: &BrickPlacement,
        lo: [usize; 3],
        wdims: [usize; 3],
    ) -> Result<Vec<Vec<f32>>, BrickError> {
        let o = placement.origin.map(|v| v as f64);
        // The brick's own affine (its voxel 0 is the volume's `origin`):
        // world-mm positions and the GPU volume checks stay meaningful.
        let world = placement.world_from_voxel
            * glam::DMat4::from_translation(glam::DVec3::new(o[0], o[1], o[2]));
        let volume = Volume::new(
            placement.dims,
            placement.spacing_mm,
            world,
            spec.channels,
            brick.clone(),
        )?;
        let gpu = |e: crate::gpu::GpuClassifyError| BrickError::Gpu(e.to_string());
        self.upload_s += self
            .classifier
            .upload_brick(&volume, placement)
            .map_err(gpu)?;
        drop(volume);
        let [nx, ny, _] = placement.dims;
        let start = std::time::Instant::now();
        let mut results = Vec::with_capacity(self.materials.len());
        for m in &self.materials {
            let out = self
                .classifier
                .classify(m, spec, &self.options)
                .map_err(gpu)?;
            let mut interior = Vec::with_capacity(wdims.iter().product());
            for z in 0..wdims[2] {
                for y in 0..wdims[1] {
                    let s = ((lo[2] + z) * ny + lo[1] + y) * nx + lo[0];
                    interior.extend_from_slice(&out.values[s..s + wdims[0]]);
                }
            }
            results.push(interior);
        }
        self.classify_s += start.elapsed().as_secs_f64();
        Ok(results)
    }
}
