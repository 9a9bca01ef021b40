//! One path from a [`Volume`] to a sampled 3-D image, shared by the
//! classifier and the ray caster. Texel formats, chosen so the shader
//! reconstructs the stored value exactly (`raw = texel × scale + offset`,
//! rounded for UNORM):
//! * U8 → R8_UNORM (scale 255), U16 → R16_UNORM (scale 65535);
//! * I16 → R16_UNORM of `v + 32768` (scale 65535, offset −32768): half the
//!   memory of R32F and still exact;
//! * F32 → R32_SFLOAT (bits as stored, NaN/Inf included);
//! * RGB u8 → R8G8B8A8_UNORM (alpha 255, unused).

use std::borrow::Cow;

use ash::vk;

use super::{GpuContext, GpuError, Image3d, Staging, TexelFormat, TransferTiming};
use crate::features::{FeatureError, FeatureSpec};
use crate::volume::{Volume, VoxelData};

/// A volume's dtype/channel combination has no texel format; the text names it.
#[derive(Debug)]
pub(crate) struct UnsupportedVolume(pub String);

/// A volume converted to texel bytes, not yet on the GPU (so the caller can
/// check the format and free an older image before allocating).
pub(crate) struct VolumeTexels<'a> {
    pub format: TexelFormat,
    /// Tightly packed, x fastest; borrowed where the layout already is.
    bytes: Cow<'a, [u8]>,
    dims: [usize; 3],
    spacing_mm: [f32; 3],
    world_from_voxel: glam::DMat4,
    channels: usize,
    decode_scale: f32,
    decode_offset: f32,
    decode_round: bool,
}

/// The uploaded volume and what a shader needs to decode its texels.
#[derive(Debug)]
pub(crate) struct GpuVolumeImage {
    pub image: Image3d,
    pub dims: [usize; 3],
    pub spacing_mm: [f32; 3],
    pub world_from_voxel: glam::DMat4,
    pub channels: usize,
    /// raw = texel × scale + offset.
    pub decode_scale: f32,
    pub decode_offset: f32,
    /// Whether `texel × scale` is rounded first (UNORM formats).
    pub decode_round: bool,
}

/// An uploaded volume image that a [`super::GpuClassifier`] and a
/// [`super::RayCaster`] of one context share (one upload, one copy in GPU
/// memory): get it from either's `shared_volume`, hand it to the other's
/// `use_volume`. The image lives until its last user lets go; every user
/// only samples it, so no layout changes race.
#[derive(Clone, Debug)]
pub struct SharedVolume {
    ctx: std::sync::Arc<GpuContext>,
    image: std::sync::Arc<GpuVolumeImage>,
}

impl SharedVolume {
    pub(crate) fn new(
        ctx: &std::sync::Arc<GpuContext>,
        image: &std::sync::Arc<GpuVolumeImage>,
    ) -> SharedVolume {
        SharedVolume {
            ctx: std::sync::Arc::clone(ctx),
            image: std::sync::Arc::clone(image),
        }
    }

    pub(crate) fn image(&self) -> std::sync::Arc<GpuVolumeImage> {
        std::sync::Arc::clone(&self.image)
    }

    /// Voxels along x, y, z.
    pub fn dims(&self) -> [usize; 3] {
        self.image.dims
    }

    /// Bytes of GPU memory the image takes (once, however many users).
    pub fn byte_len(&self) -> usize {
        self.image.image.byte_len()
    }

    /// Images are only valid on the device that made them.
    pub(crate) fn check_context(&self, ctx: &std::sync::Arc<GpuContext>) -> Result<(), GpuError> {
        if std::sync::Arc::ptr_eq(&self.ctx, ctx) {
            Ok(())
        } else {
            Err(GpuError::WrongContext {
                what: "the shared volume image".into(),
            })
        }
    }
}

impl GpuVolumeImage {
    /// Checks that `spec` is valid and matches this volume's channel count.
    pub fn check_spec(&self, spec: &FeatureSpec) -> Result<(), FeatureError> {
        spec.validate()?;
        if spec.channels != self.channels {
            return Err(FeatureError::ChannelMismatch {
                expected: spec.channels,
                found: self.channels,
            });
        }
        Ok(())
    }
}

impl<'a> VolumeTexels<'a> {
    /// Picks the texel format and converts where the stored layout differs.
    pub fn new(volume: &'a Volume) -> Result<VolumeTexels<'a>, UnsupportedVolume> {
        let channels = volume.channels();
        let (format, bytes, decode_scale, decode_offset, decode_round): (
            _,
            Cow<'_, [u8]>,
            _,
            _,
            _,
        ) = match (volume.data(), channels) {
            (VoxelData::U8(v), 1) => (TexelFormat::R8Unorm, v.as_slice().into(), 255.0, 0.0, true),
            (VoxelData::U16(v), 1) => (
                TexelFormat::R16Unorm,
                bytemuck::cast_slice::<u16, u8>(v).into(),
                65535.0,
                0.0,
                true,
            ),
            (VoxelData::I16(v), 1) => {
                // v + 32768 in 0..=65535: exact as u16.
                let shifted: Vec<u8> = v
                    .iter()
                    .flat_map(|&x| ((i32::from(x) + 32768) as u16).to_ne_bytes())
                    .collect();
                (
                    TexelFormat::R16Unorm,
                    shifted.into(),
                    65535.0,
                    -32768.0,
                    true,
                )
            }
            (VoxelData::F32(v), 1) => (
                TexelFormat::R32Float,
                bytemuck::cast_slice::<f32, u8>(v).into(),
                1.0,
                0.0,
                false,
            ),
            (VoxelData::U8(v), 3) => {
                let mut rgba = Vec::with_capacity(v.len() / 3 * 4);
                for px in v.chunks_exact(3) {
                    rgba.extend_from_slice(&[px[0], px[1], px[2], 255]);
                }
                (TexelFormat::Rgba8Unorm, rgba.into(), 255.0, 0.0, true)
            }
            (data, c) => {
                return Err(UnsupportedVolume(format!(
                    "{c}-channel {:?} volumes (scalar u8/u16/i16/f32 and RGB u8 are supported)",
                    data.dtype()
                )))
            }
        };
        Ok(VolumeTexels {
            format,
            bytes,
            dims: volume.dims(),
            spacing_mm: volume.spacing_mm(),
            world_from_voxel: volume.world_from_voxel(),
            channels,
            decode_scale,
            decode_offset,
            decode_round,
        })
    }

    /// Creates the sampled image `name` and uploads the texels into it.
    pub fn upload(
        self,
        ctx: &std::sync::Arc<GpuContext>,
        staging: &mut Staging,
        name: &str,
    ) -> Result<(GpuVolumeImage, TransferTiming), GpuError> {
        let mut image = Image3d::new(
            ctx,
            name,
            self.format,
            self.dims.map(|d| u32::try_from(d).unwrap_or(u32::MAX)),
            vk::ImageUsageFlags::SAMPLED,
        )?;
        let transfer = staging.upload_image_3d_timed(&mut image, &self.bytes)?;
        let volume = GpuVolumeImage {
            image,
            dims: self.dims,
            spacing_mm: self.spacing_mm,
            world_from_voxel: self.world_from_voxel,
            channels: self.channels,
            decode_scale: self.decode_scale,
            decode_offset: self.decode_offset,
            decode_round: self.decode_round,
        };
        Ok((volume, transfer))
    }
}
