//! Offscreen GPU ray caster: a full-screen triangle whose fragment shader
//! (shaders/lib/raycast_main.glsl) marches one ray per pixel through the
//! volume's physical box, in two modes:
//!
//! * **PRE** ([`RayCaster::render_pre`]): samples certainty images (from
//!   [`super::GpuClassifier::classify_to_image`] or uploaded from a CPU
//!   `Vec<f32>` with [`RayCaster::upload_certainty`]) trilinearly;
//! * **POST** ([`RayCaster::render_post`]): computes the feature vector at
//!   every ray sample from the trilinearly interpolated volume (value, six
//!   neighbours at ±1 voxel, gradient, position) and evaluates the MLP there
//!   (or, with a logged warning about the cost, an RBF-SVM: all support
//!   vectors per sample).
//!
//! Both map certainty through each material's ramp (opacity =
//! clamp((c − lo)/(hi − lo)) × max_opacity), shade with Blinn-Phong and a
//! head light (gradient by central differences of the normalised data —
//! `ChannelNorm`, as the CPU's `FeatureSpec::shading_gradient`, so shading
//! does not depend on the data's units — luminance for RGB: POST at the
//! sample from its six neighbour fetches, PRE from a per-voxel normal
//! texture built once per volume, one fetch instead of six, whose alpha
//! carries material 0's certainty, packed once per classification, so a
//! shaded one-material sample fetches once), and composite front to back with opacity correction
//! α' = 1 − (1 − α)^(Δ/Δ_ref) (Δ_ref = one voxel of the smallest spacing),
//! stopping once α > 0.99. Cutting planes clip the ray interval exactly;
//! the three axis-aligned slicer planes ([`SlicerPlanes`]) are composited as
//! greyscale planes where each ray crosses them. PRE can skip empty bricks
//! ([`Occupancy`]) without changing the image: one grid lookup per brick a
//! ray crosses, the march clipped to the occupied bricks' bounding box.
//! POST can too ([`PostOccupancy`]): certified per-brick bounds of each
//! MLP's certainty (interval arithmetic over the brick's feature ranges,
//! [`super::post_bounds`]) skip bricks no sample of which can be visible
//! and composite "full" bricks (every material saturated) without the MLP;
//! the image is unchanged.
//! Classifier and ray caster can share one uploaded volume
//! ([`SharedVolume`]).
//!
//! Lavapipe (Mesa 22) executes both sides of every branch under a mask, so
//! whatever is uniform over a frame (material count, shading, colour source,
//! skipping, step kind, slicer planes) is a specialization constant
//! ([`RaySpecialization`]) and pipelines are cached per key: before this, a
//! one-material PRE frame paid for four certainty fetches, the normal fetch
//! and the RGB fetch at every sample. Measured (256³ phantom → 512², step ½
//! voxel, 2 shared cores, CPU seconds per frame, same run): PRE + skipping
//! translucent (max opacity 0.05) 3.04 → 1.68, opaque 1.18 → 0.48; POST
//! 12.4 → 7.9 / 7.6 → 4.8. See BENCHMARKS.md for fps and VTK side by side.
//!
//! Every render is one fenced submission (draw, copy to a host buffer), so
//! pipelines, descriptor sets and parameter buffers of a frame can be freed
//! right after it.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use ash::vk;
use glam::Vec3;
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme};
use gpu_allocator::MemoryLocation;

use super::bank::{BankFormat, BankKey, BankMemory, BankOptions, GpuBankImages, MAX_BANK_IMAGES};
use super::camera::{CameraError, OrbitCamera};
use super::classify::{ShaderPath, WeightSource, MAX_GPU_FEATURES};
use super::context::vk_err;
use super::frames::{BufferRange, DescriptorBudget, FrameSlots, FrameTicket};
use super::gpu_data::{BankClassifySpecialization, ClassifySpecialization, FeatureParams};
use super::gpu_model::{mlp_weights, storage_block, MlpBlock, ModelBlockError};
use super::memory::colour_range;
use super::post_bounds::BrickRanges;
use super::submission::SubmissionId;
use super::volume_texture::{GpuVolumeImage, SharedVolume, VolumeTexels};
use super::{
    shaders, workgroup_count, BindingKind, Buffer, ComputePipeline, Descriptor, GpuContext,
    GpuError, Image3d, ImageState, Spirv, Staging, TexelFormat, Timestamps, DEFAULT_STAGING_BYTES,
};
use crate::classify::model::AnyClassifier;
use crate::classify::svm::SvmModel;
use crate::classify::Classifier;
use crate::features::{ChannelNorm, FeatureError, FeatureSpec, LUMINANCE};
use crate::volume::{CuttingPlane, Volume};

pub use super::gpu_data::{
    NeighbourhoodParams, NormalsParams, OccupancyParams, PackParams, RaySpecialization,
    RenderParams, MAX_MATERIALS, MAX_PLANES,
};

/// Largest frame side accepted (far below maxFramebufferWidth on any device,
/// and 16384² RGBA8 is already 1 GiB of readback).
pub const MAX_FRAME_SIDE: u32 = 16384;
const TARGET_FORMAT: vk::Format = vk::Format::R8G8B8A8_UNORM;

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(transparent)]
    Gpu(#[from] GpuError),
    #[error(transparent)]
    Features(#[from] FeatureError),
    #[error(transparent)]
    Camera(#[from] CameraError),
    #[error("no volume has been uploaded to the ray caster")]
    NoVolume,
    #[error("render settings: {0}")]
    Invalid(String),
    #[error("ray casting: {0}")]
    Unsupported(String),
    #[error("cannot write {path}: {source}")]
    Image {
        path: String,
        source: image::ImageError,
    },
}

impl From<ModelBlockError> for RenderError {
    fn from(e: ModelBlockError) -> Self {
        match e {
            ModelBlockError::Unsupported(why) => RenderError::Unsupported(why),
            ModelBlockError::Gpu(e) => RenderError::Gpu(e),
        }
    }
}

/// How one material looks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    /// Linear RGB in [0, 1].
    pub colour: [f32; 3],
    /// Opacity at certainty ≥ `ramp_hi`, per reference step (one voxel).
    pub max_opacity: f32,
    /// Certainty where the opacity ramp starts (opacity 0 at or below).
    pub ramp_lo: f32,
    /// Certainty where the ramp reaches `max_opacity` (> `ramp_lo`).
    pub ramp_hi: f32,
    pub enabled: bool,
}

impl Material {
    /// Ramp 0.4 → 0.8 (certainty 0.5 is the classifier's decision boundary),
    /// opacity 0.5 per voxel.
    pub fn new(colour: [f32; 3]) -> Material {
        Material {
            colour,
            max_opacity: 0.5,
            ramp_lo: 0.4,
            ramp_hi: 0.8,
            enabled: true,
        }
    }

    fn validate(&self) -> Result<(), RenderError> {
        let finite = self.colour.iter().all(|c| c.is_finite())
            && self.max_opacity.is_finite()
            && self.ramp_lo.is_finite()
            && self.ramp_hi.is_finite();
        if !finite || !(0.0..=1.0).contains(&self.max_opacity) || self.ramp_hi <= self.ramp_lo {
            return Err(RenderError::Invalid(format!(
                "material {self:?}: needs finite values, max_opacity in [0, 1] and ramp_hi > ramp_lo"
            )));
        }
        Ok(())
    }
}

/// Blinn-Phong coefficients (head light).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Shading {
    pub enabled: bool,
    pub ambient: f32,
    pub diffuse: f32,
    pub specular: f32,
    pub shininess: f32,
}

impl Default for Shading {
    fn default() -> Self {
        Shading {
            enabled: true,
            ambient: 0.3,
            diffuse: 0.7,
            specular: 0.2,
            shininess: 32.0,
        }
    }
}

/// The three axis-aligned slicer planes (the 2-D views' positions) drawn
/// into the 3-D view as greyscale planes of the data, composited where each
/// ray crosses them, in depth order with the volume's samples; clipped by the
/// box and the cutting planes like the volume.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SlicerPlanes {
    /// Positions along x, y and z in box millimetres (0..dims × spacing).
    pub position_mm: [f32; 3],
    /// Which of the three planes are drawn.
    pub enabled: [bool; 3],
    /// Opacity of the planes (1 = opaque: hides what lies behind).
    pub opacity: f32,
    /// Raw data values shown black and white (luminance for RGB); None:
    /// the texture's full range (0..255 for u8, 0..65535 for u16, ...).
    pub window: Option<(f32, f32)>,
}

impl Default for SlicerPlanes {
    /// All three off.
    fn default() -> Self {
        SlicerPlanes {
            position_mm: [0.0; 3],
            enabled: [false; 3],
            opacity: 1.0,
            window: None,
        }
    }
}

impl SlicerPlanes {
    /// Whether any plane is drawn.
    pub fn any(&self) -> bool {
        self.enabled.iter().any(|&e| e)
    }

    fn validate(&self) -> Result<(), RenderError> {
        let window_ok = self
            .window
            .is_none_or(|(lo, hi)| lo.is_finite() && hi.is_finite() && hi > lo);
        if !(self.position_mm.iter().all(|p| p.is_finite())
            && (0.0..=1.0).contains(&self.opacity)
            && window_ok)
        {
            return Err(RenderError::Invalid(format!(
                "slicer planes {self:?}: need finite positions, opacity in [0, 1] and a window with white > black"
            )));
        }
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct RenderSettings {
    pub width: u32,
    pub height: u32,
    pub camera: OrbitCamera,
    /// Ray step in voxels of the smallest spacing (0.5 = half a voxel).
    pub step_voxels: f32,
    /// At most [`MAX_PLANES`].
    pub planes: Vec<CuttingPlane>,
    pub shading: Shading,
    /// Stop a ray once its opacity exceeds this.
    pub early_termination_alpha: f32,
    /// RGB volumes: colour from the data, opacity from the classifier.
    pub colour_from_data: bool,
    /// Slicer planes shown in 3-D (default: none).
    pub slices: SlicerPlanes,
    /// How POST reads a sample's value and six neighbours.
    pub post_fetch: PostFetch,
}

/// How a POST ray sample reads the volume at itself and its six ±1 voxel
/// neighbours. Both give the same features (the packed path interpolates
/// with full f32 weights, the sampler with the device's sub-texel
/// precision: 8 bits on lavapipe), so the choice is speed against memory.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum PostFetch {
    /// Packed on CPU devices (lavapipe) for 8- and 16-bit scalar volumes,
    /// trilinear elsewhere.
    #[default]
    Auto,
    /// Seven trilinear lookups of the volume texture (56 texels).
    Trilinear,
    /// Eight texel fetches of the neighbourhood image
    /// (shaders/neighbourhood.comp): each texel holds a voxel and its six
    /// face neighbours, 8 bytes a voxel for 8-bit data, 16 for 16-bit,
    /// built once per volume. Falls back to trilinear for other volumes
    /// (R32F, RGB), sides within 2 of max3DImageDimension and devices
    /// without shaderStorageImageWriteWithoutFormat; [`PostFetch::Auto`]
    /// also where the image cannot be allocated.
    Packed,
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings {
            width: 512,
            height: 512,
            camera: OrbitCamera::default(),
            step_voxels: 0.5,
            planes: Vec::new(),
            shading: Shading::default(),
            early_termination_alpha: 0.99,
            colour_from_data: false,
            slices: SlicerPlanes::default(),
            post_fetch: PostFetch::Auto,
        }
    }
}

impl RenderSettings {
    fn validate(&self) -> Result<(), RenderError> {
        self.camera.validate()?;
        if self.width == 0
            || self.height == 0
            || self.width > MAX_FRAME_SIDE
            || self.height > MAX_FRAME_SIDE
        {
            return Err(RenderError::Invalid(format!(
                "frame size {}x{} (each side 1..={MAX_FRAME_SIDE})",
                self.width, self.height
            )));
        }
        // Below 1/64 voxel a 256³ ray would need > 28 000 steps.
        if !(self.step_voxels.is_finite() && self.step_voxels >= 1.0 / 64.0) {
            return Err(RenderError::Invalid(format!(
                "step {} voxels (must be ≥ 1/64)",
                self.step_voxels
            )));
        }
        if self.planes.len() > MAX_PLANES {
            return Err(RenderError::Invalid(format!(
                "{} cutting planes (at most {MAX_PLANES})",
                self.planes.len()
            )));
        }
        for p in &self.planes {
            if !(p.normal.is_finite() && p.offset_mm.is_finite() && p.normal.length() > 0.0) {
                return Err(RenderError::Invalid(format!(
                    "cutting plane {p:?}: needs a finite non-zero normal"
                )));
            }
        }
        self.slices.validate()?;
        if !(0.0..=1.0).contains(&self.early_termination_alpha) {
            return Err(RenderError::Invalid(format!(
                "early termination opacity {} (must be in [0, 1])",
                self.early_termination_alpha
            )));
        }
        Ok(())
    }
}

/// The k ≤ 8 with `shininess` = 2^k exactly, if any: the specular power by
/// k squarings instead of `pow`, which lavapipe evaluates as exp2(y log2 x)
/// (≈ 10 % of a shaded PRE frame at the default 32).
fn specular_squarings(shininess: f32) -> u32 {
    (1..=8u32)
        .find(|&k| shininess == (1u32 << k) as f32)
        .unwrap_or(0)
}

/// First `constant_id` of [`RaySpecialization`] (0..=9 are the feature and
/// MLP constants of [`ClassifySpecialization`]).
const RAY_SPEC_FIRST_ID: usize = 16;

impl RaySpecialization {
    fn new(
        materials: usize,
        settings: &RenderSettings,
        colour_from_data: bool,
        skip: bool,
    ) -> Self {
        RaySpecialization {
            materials: materials.clamp(1, MAX_MATERIALS) as u32,
            shade: settings.shading.enabled.into(),
            colour_from_data: colour_from_data.into(),
            skip: skip.into(),
            step_kind: if settings.step_voxels == 1.0 {
                1
            } else if settings.step_voxels == 0.5 {
                2
            } else {
                0
            },
            slices: settings.slices.any().into(),
            specular_squarings: specular_squarings(settings.shading.shininess),
            full_normals: 0,
            packed_bits: 0,
        }
    }

    /// All specialization words, `constant_id` = index: `classify` (or
    /// zeros) at 0..=9, this block from [`RAY_SPEC_FIRST_ID`].
    fn words(&self, classify: Option<&ClassifySpecialization>) -> Vec<u32> {
        let mut words = vec![0u32; RAY_SPEC_FIRST_ID];
        if let Some(c) = classify {
            words[..c.words().len()].copy_from_slice(c.words());
        }
        words.extend_from_slice(bytemuck::cast_slice(std::slice::from_ref(self)));
        words
    }
}

/// A rendered frame: RGBA8, sRGB-encoded colour with premultiplied alpha
/// (the straight colour encoded, then multiplied by α: what egui textures
/// take), rows top to bottom. Compositing and shading ran on linear colour.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgba: Vec<u8>,
    /// GPU time of the draw (timestamps), if the queue has them.
    pub gpu_s: Option<f64>,
    /// Host wall time of the whole render call (setup, draw, readback).
    pub wall_s: f64,
    /// POST: where the MLP weights came from.
    pub weights: Option<ShaderPath>,
    /// POST: how samples read the volume ([`PostFetch::Trilinear`] or
    /// [`PostFetch::Packed`], `Auto` resolved).
    pub post_fetch: Option<PostFetch>,
}

/// Per-pixel difference of two frames: the largest channel difference of a
/// pixel, in [0, 1].
#[derive(Clone, Debug, PartialEq)]
pub struct FrameDiff {
    pub mean: f64,
    pub max: f64,
    /// Pixels whose difference exceeds `threshold` of [`Frame::diff`].
    pub pixels_over: usize,
    /// Structural similarity (Wang et al. 2004) of the luminance of both
    /// frames composited over black: 8×8 windows every 4 pixels, C1 =
    /// (0.01)², C2 = (0.03)²; 1 = identical structure.
    pub ssim: f64,
    /// Opaque RGBA visualisation: |a − b| per channel, scaled ×4.
    pub image: Frame,
}

/// SSIM window side and stride in pixels.
const SSIM_WINDOW: usize = 8;
const SSIM_STRIDE: usize = 4;

/// Mean SSIM of two luminance images (values in [0, 1], row-major).
fn ssim(a: &[f64], b: &[f64], width: usize, height: usize) -> f64 {
    const C1: f64 = 0.01 * 0.01;
    const C2: f64 = 0.03 * 0.03;
    let w = SSIM_WINDOW.min(width).min(height).max(1);
    let n = (w * w) as f64;
    let mut total = 0.0;
    let mut windows = 0usize;
    let mut y = 0;
    while y + w <= height {
        let mut x = 0;
        while x + w <= width {
            let (mut sa, mut sb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0);
            for row in y..y + w {
                for i in row * width + x..row * width + x + w {
                    let (p, q) = (a[i], b[i]);
                    sa += p;
                    sb += q;
                    saa += p * p;
                    sbb += q * q;
                    sab += p * q;
                }
            }
            let (ma, mb) = (sa / n, sb / n);
            let va = (saa / n - ma * ma).max(0.0);
            let vb = (sbb / n - mb * mb).max(0.0);
            let cov = sab / n - ma * mb;
            total += ((2.0 * ma * mb + C1) * (2.0 * cov + C2))
                / ((ma * ma + mb * mb + C1) * (va + vb + C2));
            windows += 1;
            x += SSIM_STRIDE;
        }
        y += SSIM_STRIDE;
    }
    if windows == 0 {
        1.0
    } else {
        total / windows as f64
    }
}

impl Frame {
    /// Pixels with non-zero alpha.
    pub fn coverage(&self) -> usize {
        self.rgba.chunks_exact(4).filter(|p| p[3] > 0).count()
    }

    /// Straight-alpha RGBA8 (what PNG stores).
    pub fn straight_rgba(&self) -> Vec<u8> {
        let mut out = self.rgba.clone();
        for p in out.chunks_exact_mut(4) {
            let a = u32::from(p[3]);
            for c in &mut p[..3] {
                // Fully transparent pixels (a = 0) have no colour.
                *c = (u32::from(*c) * 255 + a / 2)
                    .checked_div(a)
                    .map_or(0, |v| v.min(255) as u8);
            }
        }
        out
    }

    /// A frame from straight-alpha RGBA8 (e.g. a PNG), premultiplied.
    pub fn from_straight_rgba(width: u32, height: u32, straight: &[u8]) -> Frame {
        let mut rgba = straight.to_vec();
        for p in rgba.chunks_exact_mut(4) {
            let a = u32::from(p[3]);
            for c in &mut p[..3] {
                *c = ((u32::from(*c) * a + 127) / 255) as u8;
            }
        }
        Frame {
            width,
            height,
            rgba,
            gpu_s: None,
            wall_s: 0.0,
            weights: None,
            post_fetch: None,
        }
    }

    /// Writes a straight-alpha RGBA PNG.
    pub fn save_png(&self, path: &Path) -> Result<(), RenderError> {
        image::save_buffer_with_format(
            path,
            &self.straight_rgba(),
            self.width,
            self.height,
            image::ExtendedColorType::Rgba8,
            image::ImageFormat::Png,
        )
        .map_err(|source| RenderError::Image {
            path: path.display().to_string(),
            source,
        })
    }

    /// Compares premultiplied pixels; `threshold` (in [0, 1]) counts pixels
    /// that differ by more. Frames of different sizes are an error.
    pub fn diff(&self, other: &Frame, threshold: f64) -> Result<FrameDiff, RenderError> {
        if (self.width, self.height) != (other.width, other.height) {
            return Err(RenderError::Invalid(format!(
                "frames of {}x{} and {}x{} cannot be compared",
                self.width, self.height, other.width, other.height
            )));
        }
        let mut sum = 0.0;
        let mut max = 0.0f64;
        let mut over = 0;
        let mut vis = Vec::with_capacity(self.rgba.len());
        for (a, b) in self.rgba.chunks_exact(4).zip(other.rgba.chunks_exact(4)) {
            let d = a
                .iter()
                .zip(b)
                .map(|(&x, &y)| x.abs_diff(y))
                .max()
                .unwrap_or(0);
            let d = f64::from(d) / 255.0;
            sum += d;
            max = max.max(d);
            if d > threshold {
                over += 1;
            }
            for (&x, &y) in a.iter().zip(b).take(3) {
                vis.push(x.abs_diff(y).saturating_mul(4));
            }
            vis.push(255);
        }
        let n = (self.width as usize * self.height as usize).max(1);
        let luminance = |f: &Frame| -> Vec<f64> {
            f.rgba
                .chunks_exact(4)
                .map(|p| {
                    (0..3)
                        .map(|c| f64::from(LUMINANCE[c]) * f64::from(p[c]) / 255.0)
                        .sum()
                })
                .collect()
        };
        Ok(FrameDiff {
            mean: sum / n as f64,
            max,
            pixels_over: over,
            ssim: ssim(
                &luminance(self),
                &luminance(other),
                self.width as usize,
                self.height as usize,
            ),
            image: Frame {
                width: self.width,
                height: self.height,
                rgba: vis,
                gpu_s: None,
                wall_s: 0.0,
                weights: None,
                post_fetch: None,
            },
        })
    }
}

/// Side of an empty-space-skipping brick in voxels. 8: a 256³ volume has
/// 32³ bricks (a 128 KiB grid); each brick's apron (1 voxel) adds 27 % to
/// the voxels the build reads.
pub const BRICK_VOXELS: u32 = 8;

/// Coarse grid for PRE empty-space skipping: per brick of
/// [`BRICK_VOXELS`]³ voxels, each material's largest certainty (over the
/// brick and a one-voxel apron, rounded up to 1/255). A ray skips a brick in
/// which no enabled material's maximum exceeds its ramp start, which leaves
/// the image unchanged. Built by [`RayCaster::build_occupancy`] from the
/// certainty images it is then rendered with; rebuild after reclassifying.
#[derive(Debug)]
pub struct Occupancy {
    image: Image3d,
    bricks: [u32; 3],
    /// Brick side in voxels ([`BRICK_VOXELS`] for PRE; POST's bounds may
    /// use another).
    side: u32,
    materials: usize,
    /// The grid on the host (RGBA8 per brick, x fastest), for the
    /// occupied bounding box of each render.
    host: Vec<[u8; 4]>,
    /// GPU time of the build, if the queue has timestamps.
    pub build_s: Option<f64>,
}

impl Occupancy {
    pub fn bricks(&self) -> [u32; 3] {
        self.bricks
    }

    /// Bounding box in box millimetres of the bricks in which some enabled
    /// material's bound exceeds its ramp start (a hair below, so the box is
    /// never smaller than what the shader finds occupied); None when none is.
    fn occupied_box_mm(&self, materials: &[Material], brick_mm: Vec3) -> Option<(Vec3, Vec3)> {
        let [nx, ny, nz] = self.bricks.map(|b| b as usize);
        let mut lo = [usize::MAX; 3];
        let mut hi = [0usize; 3];
        for z in 0..nz {
            for y in 0..ny {
                for x in 0..nx {
                    let bound = self.host[(z * ny + y) * nx + x];
                    let occupied = materials.iter().enumerate().any(|(m, mat)| {
                        mat.enabled && f32::from(bound[m]) / 255.0 > mat.ramp_lo - 1e-6
                    });
                    if occupied {
                        for (a, v) in [x, y, z].into_iter().enumerate() {
                            lo[a] = lo[a].min(v);
                            hi[a] = hi[a].max(v + 1);
                        }
                    }
                }
            }
        }
        (lo[0] != usize::MAX).then(|| {
            (
                Vec3::from_array(lo.map(|v| v as f32)) * brick_mm,
                Vec3::from_array(hi.map(|v| v as f32)) * brick_mm,
            )
        })
    }
}

/// What POST does in bricks where every enabled material is certainly
/// invisible or saturated ([`PostOccupancy`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FullBricks {
    /// No lower bounds: such bricks run the MLP like any other.
    Off,
    /// Known opacities, no MLP; shading from the six neighbour fetches at
    /// the sample (the image is unchanged).
    NeighbourShading,
    /// Known opacities, no MLP; shading from PRE's per-voxel normals
    /// texture (one fetch instead of six; RGBA8 normals interpolated, so
    /// the shading differs slightly, see BENCHMARKS.md).
    NormalShading,
}

/// POST empty-space skipping and full bricks: per brick of
/// [`BRICK_VOXELS`]³ voxels, certified bounds `[lo, hi]` of each material's
/// MLP certainty at any ray sample in it ([`super::post_bounds`]). Bricks
/// whose `hi` is at most an enabled material's ramp start are skipped (as
/// PRE's empty bricks); bricks where every enabled material is either
/// skipped or saturated (`lo` at or past its ramp end) are "full": their
/// samples take the known opacities without running the MLP. Built by
/// [`RayCaster::build_post_occupancy`] per weight update; rendered with
/// [`RayCaster::render_post_with`].
#[derive(Debug)]
pub struct PostOccupancy {
    /// Upper bounds rounded up to 1/255 (binding 6, and the occupied box).
    upper: Occupancy,
    /// Lower bounds rounded down to 1/255 (binding 4); all 0 when full
    /// bricks are off.
    lower: Image3d,
    /// The lower bounds on the host (RGBA8 per brick, x fastest).
    lower_host: Vec<[u8; 4]>,
    full: FullBricks,
    /// Host time of the interval pass and both uploads.
    pub build_s: f64,
}

impl PostOccupancy {
    pub fn bricks(&self) -> [u32; 3] {
        self.upper.bricks
    }

    /// GPU bytes of both grids.
    pub fn byte_len(&self) -> usize {
        self.upper.image.byte_len() + self.lower.byte_len()
    }

    /// Bricks (of all) that `materials` skip, treat as full and must
    /// evaluate, with the rules of the shader (`post_brick_kind`).
    pub fn brick_counts(&self, materials: &[Material]) -> PostBrickCounts {
        let mut counts = PostBrickCounts::default();
        for (hi, lo) in self.upper.host.iter().zip(&self.lower_host) {
            let mut visible = false;
            let mut decided = true;
            for (m, mat) in materials.iter().enumerate().take(MAX_MATERIALS) {
                if !mat.enabled {
                    continue;
                }
                let (h, l) = (f32::from(hi[m]) / 255.0, f32::from(lo[m]) / 255.0);
                if h > mat.ramp_lo {
                    visible = true;
                    decided &= (l - mat.ramp_lo) * (1.0 / (mat.ramp_hi - mat.ramp_lo)) >= 1.0;
                }
            }
            match (visible, decided) {
                (false, _) => counts.empty += 1,
                (true, true) => counts.full += 1,
                (true, false) => counts.mixed += 1,
            }
        }
        counts
    }
}

/// How the bricks of a [`PostOccupancy`] fall for some materials.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PostBrickCounts {
    /// No enabled material can be visible: skipped.
    pub empty: usize,
    /// Every visible material saturates: no MLP.
    pub full: usize,
    /// The MLP runs at every sample.
    pub mixed: usize,
}

/// The PRE shading texture read and written in place by
/// shaders/pack_certainty.comp (imageLoad + imageStore of the same texel).
const COMPUTE_READ_WRITE: ImageState = ImageState {
    layout: vk::ImageLayout::GENERAL,
    stage: vk::PipelineStageFlags::COMPUTE_SHADER,
    access: vk::AccessFlags::from_raw(
        vk::AccessFlags::SHADER_READ.as_raw() | vk::AccessFlags::SHADER_WRITE.as_raw(),
    ),
};

/// The volume as the renderer samples it.
#[derive(Debug)]
struct RenderVolume {
    /// Possibly shared with a [`super::GpuClassifier`] ([`SharedVolume`]).
    texture: Arc<GpuVolumeImage>,
    /// PRE shading texture, built on first use: rgb the normal (RGBA8,
    /// 0.5 + 0.5 n), alpha material 0's certainty
    /// ([`RayCaster::ensure_packed`]), so a shaded sample fetches once.
    normals: Option<Image3d>,
    /// [`Image3d::contents_version`] of the certainty image whose values
    /// are in `normals`' alpha (None: not packed yet).
    packed_certainty: Option<u64>,
    /// POST neighbourhood image ([`PostFetch::Packed`]), built on first use.
    neighbourhood: Option<Image3d>,
    /// Per-channel normalisation of the volume's own statistics, for the
    /// normals (offset, scale; unused channels 0, 1).
    norm_offset: [f32; 4],
    norm_scale: [f32; 4],
    /// POST of a bank model: the feature bank's images of this volume,
    /// filtered on first use, kept while the bank and its normalisation
    /// stay (a retrained model keeps them).
    bank: Option<(BankKey, GpuBankImages)>,
}

/// First binding of the feature bank's images in the POST bank shaders
/// (`VOLPAINT_BANK_BINDING` in shaders/raycast_post_bank_*.frag).
pub const POST_BANK_BINDING_0: usize = 8;

/// Per-channel normalisation (offset, scale) of `volume`'s own statistics,
/// for the shading normals; unused channels 0, 1.
fn own_normalisation(volume: &Volume) -> ([f32; 4], [f32; 4]) {
    let (mut offset, mut scale) = ([0.0f32; 4], [1.0f32; 4]);
    for (c, stats) in volume.all_stats().iter().enumerate().take(4) {
        let n = ChannelNorm::from_stats(stats);
        offset[c] = n.offset;
        scale[c] = n.scale;
    }
    (offset, scale)
}

impl RenderVolume {
    fn box_mm(&self) -> Vec3 {
        Vec3::from_array(
            [0, 1, 2].map(|a| self.texture.dims[a] as f32 * self.texture.spacing_mm[a]),
        )
    }
}

/// The colour attachment and its readback buffer for one frame size.
struct Target {
    ctx: Arc<GpuContext>,
    image: vk::Image,
    view: vk::ImageView,
    framebuffer: vk::Framebuffer,
    allocation: Option<Allocation>,
    readback: Buffer,
    size: (u32, u32),
}

impl Target {
    fn new(
        ctx: &Arc<GpuContext>,
        render_pass: vk::RenderPass,
        width: u32,
        height: u32,
    ) -> Result<Target, GpuError> {
        let device = ctx.device();
        let readback = Buffer::new(
            ctx,
            "raycast readback",
            u64::from(width) * u64::from(height) * 4,
            vk::BufferUsageFlags::TRANSFER_DST,
            MemoryLocation::GpuToCpu,
        )?;
        let info = vk::ImageCreateInfo::default()
            .image_type(vk::ImageType::TYPE_2D)
            .format(TARGET_FORMAT)
            .extent(vk::Extent3D {
                width,
                height,
                depth: 1,
            })
            .mip_levels(1)
            .array_layers(1)
            .samples(vk::SampleCountFlags::TYPE_1)
            .tiling(vk::ImageTiling::OPTIMAL)
            .usage(vk::ImageUsageFlags::COLOR_ATTACHMENT | vk::ImageUsageFlags::TRANSFER_SRC)
            .sharing_mode(vk::SharingMode::EXCLUSIVE)
            .initial_layout(vk::ImageLayout::UNDEFINED);
        // SAFETY: valid create info; destroyed in Drop (also on failure below,
        // since each handle is stored as soon as it exists).
        let image = unsafe { device.create_image(&info, None) }.map_err(vk_err("vkCreateImage"))?;
        let mut target = Target {
            ctx: Arc::clone(ctx),
            image,
            view: vk::ImageView::null(),
            framebuffer: vk::Framebuffer::null(),
            allocation: None,
            readback,
            size: (width, height),
        };
        ctx.set_name(image, "raycast target");
        let requirements = unsafe { device.get_image_memory_requirements(image) };
        let allocation = ctx
            .allocate(&AllocationCreateDesc {
                name: "raycast target",
                requirements,
                location: MemoryLocation::GpuOnly,
                linear: false,
                allocation_scheme: AllocationScheme::GpuAllocatorManaged,
            })
            .map_err(|e| GpuError::from_allocation("raycast target", e))?;
        // SAFETY: the memory handle is only used to bind this image to it.
        let (memory, offset) = (unsafe { allocation.memory() }, allocation.offset());
        target.allocation = Some(allocation);
        unsafe { device.bind_image_memory(image, memory, offset) }
            .map_err(vk_err("vkBindImageMemory"))?;
        let view_info = vk::ImageViewCreateInfo::default()
            .image(image)
            .view_type(vk::ImageViewType::TYPE_2D)
            .format(TARGET_FORMAT)
            .subresource_range(colour_range());
        target.view = unsafe { device.create_image_view(&view_info, None) }
            .map_err(vk_err("vkCreateImageView"))?;
        let attachments = [target.view];
        let fb_info = vk::FramebufferCreateInfo::default()
            .render_pass(render_pass)
            .attachments(&attachments)
            .width(width)
            .height(height)
            .layers(1);
        target.framebuffer = unsafe { device.create_framebuffer(&fb_info, None) }
            .map_err(vk_err("vkCreateFramebuffer"))?;
        Ok(target)
    }
}

impl Drop for Target {
    fn drop(&mut self) {
        let (framebuffer, view, image) = (self.framebuffer, self.view, self.image);
        let allocation = self.allocation.take();
        self.ctx.defer_destroy(move |device, allocator| {
            // SAFETY: no submission in flight uses the target any more.
            unsafe {
                device.destroy_framebuffer(framebuffer, None);
                device.destroy_image_view(view, None);
                device.destroy_image(image, None);
            }
            if let Some(allocation) = allocation {
                if let Err(e) = allocator.free(allocation) {
                    tracing::warn!("freeing the raycast target: {e}");
                }
            }
        });
    }
}

/// One graphics pipeline with its set layout (sets come from the frame
/// slots' pools).
struct RayPipeline {
    ctx: Arc<GpuContext>,
    set_layout: vk::DescriptorSetLayout,
    layout: vk::PipelineLayout,
    pipeline: vk::Pipeline,
    push_constant_bytes: u32,
}

impl Drop for RayPipeline {
    fn drop(&mut self) {
        // Destroyed after the submissions in flight now.
        super::pipeline::destroy_pipeline_objects(
            &self.ctx,
            vk::DescriptorPool::null(),
            self.pipeline,
            self.layout,
            self.set_layout,
        );
    }
}

impl RayPipeline {
    fn new(
        ctx: &Arc<GpuContext>,
        render_pass: vk::RenderPass,
        fragment: &Spirv,
        bindings: &[vk::DescriptorType],
        push_constant_bytes: u32,
        specialization: &[u32],
    ) -> Result<RayPipeline, GpuError> {
        let device = ctx.device();
        let mut p = RayPipeline {
            ctx: Arc::clone(ctx),
            set_layout: vk::DescriptorSetLayout::null(),
            layout: vk::PipelineLayout::null(),
            pipeline: vk::Pipeline::null(),
            push_constant_bytes,
        };
        let stage = vk::ShaderStageFlags::FRAGMENT;
        // raycast.vert reads the camera from binding 1 (see there why).
        p.set_layout = super::pipeline::create_set_layout(
            ctx,
            bindings,
            vk::ShaderStageFlags::VERTEX | vk::ShaderStageFlags::FRAGMENT,
        )?;
        p.layout =
            super::pipeline::create_pipeline_layout(ctx, p.set_layout, stage, push_constant_bytes)?;

        // SAFETY (all calls below): create infos are valid and outlive the calls.
        let make_module = |spirv: &Spirv| {
            let info = vk::ShaderModuleCreateInfo::default().code(spirv.words());
            unsafe { device.create_shader_module(&info, None) }
                .map_err(vk_err("vkCreateShaderModule"))
        };
        let vert = make_module(&shaders::RAYCAST_VERT)?;
        let frag = match make_module(fragment) {
            Ok(m) => m,
            Err(e) => {
                unsafe { device.destroy_shader_module(vert, None) };
                return Err(e);
            }
        };
        let entries = super::pipeline::specialization_entries(specialization.len());
        let spec_info = vk::SpecializationInfo::default()
            .map_entries(&entries)
            .data(bytemuck::cast_slice(specialization));
        let mut frag_stage = vk::PipelineShaderStageCreateInfo::default()
            .stage(vk::ShaderStageFlags::FRAGMENT)
            .module(frag)
            .name(c"main");
        if !specialization.is_empty() {
            frag_stage = frag_stage.specialization_info(&spec_info);
        }
        let stages = [
            vk::PipelineShaderStageCreateInfo::default()
                .stage(vk::ShaderStageFlags::VERTEX)
                .module(vert)
                .name(c"main"),
            frag_stage,
        ];
        let vertex_input = vk::PipelineVertexInputStateCreateInfo::default();
        let input_assembly = vk::PipelineInputAssemblyStateCreateInfo::default()
            .topology(vk::PrimitiveTopology::TRIANGLE_LIST);
        let viewport_state = vk::PipelineViewportStateCreateInfo::default()
            .viewport_count(1)
            .scissor_count(1);
        let raster = vk::PipelineRasterizationStateCreateInfo::default()
            .polygon_mode(vk::PolygonMode::FILL)
            .cull_mode(vk::CullModeFlags::NONE)
            .front_face(vk::FrontFace::COUNTER_CLOCKWISE)
            .line_width(1.0);
        let multisample = vk::PipelineMultisampleStateCreateInfo::default()
            .rasterization_samples(vk::SampleCountFlags::TYPE_1);
        let blend_attachments = [vk::PipelineColorBlendAttachmentState::default()
            .blend_enable(false)
            .color_write_mask(vk::ColorComponentFlags::RGBA)];
        let blend =
            vk::PipelineColorBlendStateCreateInfo::default().attachments(&blend_attachments);
        let dynamic_states = [vk::DynamicState::VIEWPORT, vk::DynamicState::SCISSOR];
        let dynamic = vk::PipelineDynamicStateCreateInfo::default().dynamic_states(&dynamic_states);
        let create = vk::GraphicsPipelineCreateInfo::default()
            .stages(&stages)
            .vertex_input_state(&vertex_input)
            .input_assembly_state(&input_assembly)
            .viewport_state(&viewport_state)
            .rasterization_state(&raster)
            .multisample_state(&multisample)
            .color_blend_state(&blend)
            .dynamic_state(&dynamic)
            .layout(p.layout)
            .render_pass(render_pass)
            .subpass(0);
        let started = std::time::Instant::now();
        let created =
            unsafe { device.create_graphics_pipelines(ctx.pipeline_cache(), &[create], None) };
        ctx.record_pipeline_build(fragment.name, started.elapsed());
        unsafe {
            device.destroy_shader_module(vert, None);
            device.destroy_shader_module(frag, None);
        }
        p.pipeline =
            created.map_err(|(_, e)| GpuError::from_vk("vkCreateGraphicsPipelines", e))?[0];
        ctx.set_name(p.pipeline, fragment.name);
        Ok(p)
    }

    /// Allocates a set from a frame slot's `pool` and writes `resources`
    /// (binding order).
    fn create_set(
        &self,
        pool: vk::DescriptorPool,
        sampler: vk::Sampler,
        resources: &[Binding],
    ) -> Result<vk::DescriptorSet, GpuError> {
        let layouts = [self.set_layout];
        let info = vk::DescriptorSetAllocateInfo::default()
            .descriptor_pool(pool)
            .set_layouts(&layouts);
        // SAFETY: the pool was reset when its frame slot was acquired, and
        // the layout belongs to this pipeline.
        let set = unsafe { self.ctx.device().allocate_descriptor_sets(&info) }
            .map_err(vk_err("vkAllocateDescriptorSets"))?[0];
        let image_infos: Vec<_> = resources
            .iter()
            .map(|r| match r {
                Binding::Sampled(view) => vk::DescriptorImageInfo {
                    sampler,
                    image_view: *view,
                    image_layout: vk::ImageLayout::SHADER_READ_ONLY_OPTIMAL,
                },
                Binding::SampledNearest(view) => vk::DescriptorImageInfo {
                    sampler: self.ctx.nearest_sampler(),
                    image_view: *view,
                    image_layout: vk::ImageLayout::SHADER_READ_ONLY_OPTIMAL,
                },
                _ => vk::DescriptorImageInfo::default(),
            })
            .collect();
        let buffer_infos: Vec<_> = resources
            .iter()
            .map(|r| match r {
                Binding::Uniform(b) | Binding::Storage(b) => vk::DescriptorBufferInfo {
                    buffer: b.buffer,
                    offset: b.offset,
                    range: b.range,
                },
                Binding::Sampled(_) | Binding::SampledNearest(_) => {
                    vk::DescriptorBufferInfo::default()
                }
            })
            .collect();
        let writes: Vec<_> = resources
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let write = vk::WriteDescriptorSet::default()
                    .dst_set(set)
                    .dst_binding(i as u32);
                match r {
                    Binding::Sampled(_) | Binding::SampledNearest(_) => write
                        .descriptor_type(vk::DescriptorType::COMBINED_IMAGE_SAMPLER)
                        .image_info(std::slice::from_ref(&image_infos[i])),
                    Binding::Uniform(_) => write
                        .descriptor_type(vk::DescriptorType::UNIFORM_BUFFER)
                        .buffer_info(std::slice::from_ref(&buffer_infos[i])),
                    Binding::Storage(_) => write
                        .descriptor_type(vk::DescriptorType::STORAGE_BUFFER)
                        .buffer_info(std::slice::from_ref(&buffer_infos[i])),
                }
            })
            .collect();
        // SAFETY: the infos outlive the call; resources belong to this device.
        unsafe { self.ctx.device().update_descriptor_sets(&writes, &[]) };
        Ok(set)
    }
}

enum Binding {
    /// With the ray caster's trilinear sampler.
    Sampled(vk::ImageView),
    /// With the context's nearest sampler (integer formats).
    SampledNearest(vk::ImageView),
    /// Blocks of the frame slot's arena.
    Uniform(BufferRange),
    Storage(BufferRange),
}

impl Binding {
    fn descriptor_type(&self) -> vk::DescriptorType {
        match self {
            Binding::Sampled(_) | Binding::SampledNearest(_) => {
                vk::DescriptorType::COMBINED_IMAGE_SAMPLER
            }
            Binding::Uniform(_) => vk::DescriptorType::UNIFORM_BUFFER,
            Binding::Storage(_) => vk::DescriptorType::STORAGE_BUFFER,
        }
    }
}

/// Renders an uploaded volume offscreen. Owns its copy of the volume (a
/// trilinear, clamp-to-edge 3-D texture), a render pass and the frame target.
pub struct RayCaster {
    ctx: Arc<GpuContext>,
    staging: Staging,
    sampler: vk::Sampler,
    render_pass: vk::RenderPass,
    /// Per-frame target, readback, uniform arena, descriptors, timestamps.
    frames: FrameSlots<Target>,
    volume: Option<RenderVolume>,
    pipelines: RayPipelines,
    /// A 1-voxel RG32UI image bound as the neighbourhood image when POST
    /// reads trilinearly (the binding exists in every POST pipeline).
    unused_uint: Option<Image3d>,
}

impl std::fmt::Debug for RayCaster {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RayCaster")
            .field("adapter", &self.ctx.adapter().name)
            .field("volume", &self.volume.as_ref().map(|v| v.texture.dims))
            .finish_non_exhaustive()
    }
}

impl Drop for RayCaster {
    fn drop(&mut self) {
        self.frames.clear_outputs();
        self.pipelines.clear();
        self.unused_uint = None;
        let (render_pass, sampler) = (self.render_pass, self.sampler);
        // SAFETY (in the closure): no submission in flight uses them then.
        self.ctx.defer_destroy(move |device, _| unsafe {
            device.destroy_render_pass(render_pass, None);
            device.destroy_sampler(sampler, None);
        });
    }
}

impl RayCaster {
    pub fn new(ctx: &Arc<GpuContext>) -> Result<RayCaster, RenderError> {
        let device = ctx.device();
        let sampler_info = vk::SamplerCreateInfo::default()
            .mag_filter(vk::Filter::LINEAR)
            .min_filter(vk::Filter::LINEAR)
            .mipmap_mode(vk::SamplerMipmapMode::NEAREST)
            .address_mode_u(vk::SamplerAddressMode::CLAMP_TO_EDGE)
            .address_mode_v(vk::SamplerAddressMode::CLAMP_TO_EDGE)
            .address_mode_w(vk::SamplerAddressMode::CLAMP_TO_EDGE)
            .max_lod(0.0);
        // SAFETY: valid create info; destroyed in Drop.
        let sampler = unsafe { device.create_sampler(&sampler_info, None) }
            .map_err(vk_err("vkCreateSampler"))?;
        ctx.set_name(sampler, "raycast trilinear sampler");
        let attachments = [vk::AttachmentDescription::default()
            .format(TARGET_FORMAT)
            .samples(vk::SampleCountFlags::TYPE_1)
            .load_op(vk::AttachmentLoadOp::CLEAR)
            .store_op(vk::AttachmentStoreOp::STORE)
            .stencil_load_op(vk::AttachmentLoadOp::DONT_CARE)
            .stencil_store_op(vk::AttachmentStoreOp::DONT_CARE)
            .initial_layout(vk::ImageLayout::UNDEFINED)
            .final_layout(vk::ImageLayout::TRANSFER_SRC_OPTIMAL)];
        let colour_refs = [vk::AttachmentReference {
            attachment: 0,
            layout: vk::ImageLayout::COLOR_ATTACHMENT_OPTIMAL,
        }];
        let subpasses = [vk::SubpassDescription::default()
            .pipeline_bind_point(vk::PipelineBindPoint::GRAPHICS)
            .color_attachments(&colour_refs)];
        // In: the previous frame's copy read the image (write-after-read).
        // Out: this frame's copy reads what the subpass wrote.
        let dependencies = [
            vk::SubpassDependency::default()
                .src_subpass(vk::SUBPASS_EXTERNAL)
                .dst_subpass(0)
                .src_stage_mask(vk::PipelineStageFlags::TRANSFER)
                .dst_stage_mask(vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT)
                .src_access_mask(vk::AccessFlags::TRANSFER_READ)
                .dst_access_mask(vk::AccessFlags::COLOR_ATTACHMENT_WRITE),
            vk::SubpassDependency::default()
                .src_subpass(0)
                .dst_subpass(vk::SUBPASS_EXTERNAL)
                .src_stage_mask(vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT)
                .dst_stage_mask(vk::PipelineStageFlags::TRANSFER)
                .src_access_mask(vk::AccessFlags::COLOR_ATTACHMENT_WRITE)
                .dst_access_mask(vk::AccessFlags::TRANSFER_READ),
        ];
        let rp_info = vk::RenderPassCreateInfo::default()
            .attachments(&attachments)
            .subpasses(&subpasses)
            .dependencies(&dependencies);
        let render_pass = match unsafe { device.create_render_pass(&rp_info, None) } {
            Ok(rp) => rp,
            Err(e) => {
                unsafe { device.destroy_sampler(sampler, None) };
                return Err(GpuError::from_vk("vkCreateRenderPass", e).into());
            }
        };
        ctx.set_name(render_pass, "raycast render pass");
        Ok(RayCaster {
            ctx: Arc::clone(ctx),
            staging: Staging::new(ctx, DEFAULT_STAGING_BYTES),
            sampler,
            render_pass,
            frames: FrameSlots::new(ctx, "raycast", FRAME_DESCRIPTORS, 2),
            volume: None,
            pipelines: RayPipelines::new(RAY_PIPELINES),
            unused_uint: None,
        })
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Bytes of GPU memory the uploaded volume texture takes.
    pub fn volume_bytes(&self) -> usize {
        self.volume
            .as_ref()
            .map_or(0, |v| v.texture.image.byte_len())
    }

    /// Bytes of the PRE shading-normal texture (0 until the first PRE render).
    pub fn normals_bytes(&self) -> usize {
        self.volume
            .as_ref()
            .and_then(|v| v.normals.as_ref())
            .map_or(0, Image3d::byte_len)
    }

    /// Bytes of the POST neighbourhood image (0 until a packed POST render).
    /// POST of a bank model: filters the feature bank of the uploaded
    /// volume on the GPU unless this bank's images are already there.
    fn ensure_post_bank(
        &mut self,
        spec: &FeatureSpec,
        classifiers: &[&AnyClassifier],
        skipping: bool,
    ) -> Result<(), RenderError> {
        if classifiers
            .iter()
            .any(|c| matches!(c, AnyClassifier::Svm(_)))
        {
            return Err(RenderError::Unsupported(
                "POST of an SVM on feature-bank inputs is not built (MLPs only); render with --mode pre".into(),
            ));
        }
        if skipping {
            return Err(RenderError::Unsupported(
                "POST skipping bounds are certified for the paper's inputs only; render a bank model without occupancy".into(),
            ));
        }
        super::bank::fits_gpu(spec).map_err(|why| {
            RenderError::Unsupported(format!(
                "POST: {why}; render with --mode pre or train on fewer bank features"
            ))
        })?;
        let options = BankOptions::default();
        let Some(key) = BankKey::new(spec, options) else {
            return Ok(());
        };
        let volume = self.volume.as_mut().ok_or(RenderError::NoVolume)?;
        if volume.bank.as_ref().is_some_and(|(k, _)| *k == key) {
            return Ok(());
        }
        volume.bank = None; // free the old images first
        let texture = Arc::clone(&volume.texture);
        // Trilinear sampling of the feature images.
        self.check_linear(match options.format {
            BankFormat::R16Unorm => TexelFormat::Rgba16Unorm,
            BankFormat::R16Float => TexelFormat::Rgba16Float,
            BankFormat::R32Float => TexelFormat::Rgba32Float,
        })?;
        let params = super::classify::feature_params_for(
            spec,
            texture.dims,
            texture.spacing_mm,
            &texture.world_from_voxel,
            [texture.decode_scale, texture.decode_offset],
        );
        let images = super::bank::extract(
            &self.ctx,
            &mut self.staging,
            &texture,
            &params,
            spec,
            texture.dims,
            options,
        )
        .map_err(|e| RenderError::Unsupported(format!("POST feature bank: {e}")))?;
        if let Some(v) = self.volume.as_mut() {
            v.bank = Some((key, images));
        }
        Ok(())
    }

    /// GPU bytes of the POST feature-bank images (0 without a bank model).
    pub fn bank_bytes(&self) -> usize {
        self.volume
            .as_ref()
            .and_then(|v| v.bank.as_ref())
            .map_or(0, |(_, b)| b.memory.images_bytes as usize)
    }

    /// What POST of `spec` would add in feature-bank images on the
    /// uploaded volume (0 without a bank), before filtering anything: for
    /// the PRE/POST choice and the memory reports.
    pub fn planned_bank_bytes(&self, spec: &FeatureSpec) -> usize {
        match (&spec.bank, &self.volume) {
            (Some(bank), Some(v)) => {
                let plan = BankMemory::plan(
                    bank,
                    spec.channels,
                    v.texture.dims,
                    BankOptions::default().format,
                );
                plan.images_bytes as usize
            }
            _ => 0,
        }
    }

    pub fn neighbourhood_bytes(&self) -> usize {
        self.volume
            .as_ref()
            .and_then(|v| v.neighbourhood.as_ref())
            .map_or(0, Image3d::byte_len)
    }

    /// The neighbourhood image's bits per texel if `fetch` packs the
    /// uploaded volume (8- or 16-bit scalar data; [`PostFetch::Auto`] only
    /// on CPU devices, where a texel fetch is cheap and a filtered lookup
    /// is not), else None.
    fn packed_bits(&self, fetch: PostFetch) -> Option<u32> {
        let volume = self.volume.as_ref()?;
        let wanted = match fetch {
            PostFetch::Trilinear => false,
            PostFetch::Packed => true,
            PostFetch::Auto => self.ctx.adapter().device_type == vk::PhysicalDeviceType::CPU,
        };
        if !wanted || volume.texture.channels != 1 {
            return None;
        }
        // The image has a one-voxel apron, and its builder writes without a
        // format qualifier.
        let max = self.ctx.adapter().max_image_dimension_3d;
        if volume.texture.image.dims().iter().any(|&d| d > max - 2) {
            return None;
        }
        if !self.ctx.adapter().storage_image_write_without_format {
            return None;
        }
        match volume.texture.image.format() {
            TexelFormat::R8Unorm => Some(8),
            TexelFormat::R16Unorm => Some(16),
            _ => None,
        }
    }

    /// Builds the POST neighbourhood image once per uploaded volume
    /// (shaders/neighbourhood.comp): dims + 2 per axis (the apron), RG32UI
    /// for 8-bit texels, RGBA32UI for 16-bit.
    fn ensure_neighbourhood(&mut self, bits: u32) -> Result<(), RenderError> {
        let volume = self.volume.as_mut().ok_or(RenderError::NoVolume)?;
        if volume.neighbourhood.is_some() {
            return Ok(());
        }
        let dims = volume.texture.image.dims();
        let format = if bits == 8 {
            TexelFormat::Rg32Uint
        } else {
            TexelFormat::Rgba32Uint
        };
        let push = NeighbourhoodParams {
            // Dims fit i32: Image3d::new checked them against max3DImageDimension.
            dims: [dims[0] as i32, dims[1] as i32, dims[2] as i32, bits as i32],
        };
        volume.neighbourhood = Some(derive_volume_image(
            &self.ctx,
            &volume.texture.image,
            "raycast POST neighbourhood",
            format,
            dims.map(|d| d + 2),
            &shaders::NEIGHBOURHOOD,
            bytemuck::bytes_of(&push),
        )?);
        Ok(())
    }

    /// The placeholder for the neighbourhood binding (see `unused_uint`).
    fn ensure_unused_uint(&mut self) -> Result<(), RenderError> {
        if self.unused_uint.is_none() {
            let mut image = Image3d::new(
                &self.ctx,
                "raycast unused neighbourhood",
                TexelFormat::Rg32Uint,
                [1, 1, 1],
                vk::ImageUsageFlags::SAMPLED,
            )?;
            self.ctx
                .submit_one_shot("raycast unused neighbourhood", |cmd| {
                    image.cmd_transition(cmd, ImageState::SHADER_READ);
                    Ok::<_, GpuError>(())
                })??;
            self.unused_uint = Some(image);
        }
        Ok(())
    }

    /// Builds the PRE shading normals once per uploaded volume: one
    /// trilinear fetch per shaded sample instead of six.
    fn ensure_normals(&mut self) -> Result<(), RenderError> {
        let volume = self.volume.as_mut().ok_or(RenderError::NoVolume)?;
        if volume.normals.is_some() {
            return Ok(());
        }
        let dims = volume.texture.image.dims();
        let luminance = if volume.texture.channels == 3 {
            LUMINANCE
        } else {
            [1.0, 0.0, 0.0]
        };
        let [sx, sy, sz] = volume.texture.spacing_mm.map(|s| 0.5 / s);
        let push = NormalsParams {
            // Dims fit i32: Image3d::new checked them against max3DImageDimension.
            dims: [dims[0] as i32, dims[1] as i32, dims[2] as i32, 0],
            half_inv_spacing: [sx, sy, sz, 0.0],
            luminance: [luminance[0], luminance[1], luminance[2], 0.0],
            norm_offset: volume.norm_offset,
            norm_scale: volume.norm_scale,
            decode: [
                volume.texture.decode_scale,
                volume.texture.decode_offset,
                f32::from(u8::from(volume.texture.decode_round)),
                0.0,
            ],
        };
        volume.normals = Some(derive_volume_image(
            &self.ctx,
            &volume.texture.image,
            "raycast normals",
            TexelFormat::Rgba8Unorm,
            dims,
            &shaders::NORMALS,
            bytemuck::bytes_of(&push),
        )?);
        volume.packed_certainty = None;
        Ok(())
    }

    /// Puts `certainty`'s values into the alpha of the shading texture
    /// (built by [`RayCaster::ensure_normals`]) unless they are there
    /// already: once per classification, not per frame. RGBA8 rounds them
    /// to 1/255 (error ≤ 0.002; ≤ 0.5 % of the maximum opacity for a ramp
    /// 0.4 wide), where the R16 certainty image keeps 1/65535.
    fn ensure_packed(&mut self, certainty: &mut Image3d) -> Result<(), RenderError> {
        let volume = self.volume.as_mut().ok_or(RenderError::NoVolume)?;
        let version = certainty.contents_version();
        if volume.packed_certainty == Some(version) {
            return Ok(());
        }
        let normals = volume
            .normals
            .as_mut()
            .ok_or_else(|| GpuError::Internal("normals missing before packing".into()))?;
        let dims = normals.dims();
        let pipeline = ComputePipeline::new(
            &self.ctx,
            "raycast pack certainty",
            &shaders::PACK_CERTAINTY,
            &[BindingKind::SampledImage, BindingKind::StorageImage],
            std::mem::size_of::<PackParams>() as u32,
            1,
        )?;
        let push = PackParams {
            // Dims fit i32: Image3d::new checked them against max3DImageDimension.
            dims: [dims[0] as i32, dims[1] as i32, dims[2] as i32, 0],
        };
        self.ctx.submit_one_shot("raycast pack certainty", |cmd| {
            if certainty.state() != ImageState::SHADER_READ {
                certainty.cmd_transition(cmd, ImageState::SHADER_READ);
            }
            normals.cmd_transition(cmd, COMPUTE_READ_WRITE);
            let set = pipeline.create_set(&[
                Descriptor::SampledImage(&*certainty),
                Descriptor::StorageImage(&*normals),
            ])?;
            pipeline.cmd_dispatch(
                cmd,
                Some(set),
                bytemuck::bytes_of(&push),
                workgroup_count(dims, [8, 8, 4]),
            )?;
            normals.cmd_transition(cmd, ImageState::SHADER_READ);
            Ok::<_, GpuError>(())
        })??;
        // Read after the transitions: the certainty's own only read it.
        volume.packed_certainty = Some(certainty.contents_version());
        Ok(())
    }

    /// Uploads `volume` (replacing any earlier one); returns the seconds taken.
    /// Texel formats as in [`super::GpuClassifier::upload`].
    pub fn upload_volume(&mut self, volume: &Volume) -> Result<f64, RenderError> {
        let start = Instant::now();
        let texels = VolumeTexels::new(volume).map_err(|e| RenderError::Unsupported(e.0))?;
        self.check_linear(texels.format)?;
        self.volume = None;
        let (texture, _) = texels.upload(&self.ctx, &mut self.staging, "raycast volume")?;
        let (norm_offset, norm_scale) = own_normalisation(volume);
        self.volume = Some(RenderVolume {
            texture: Arc::new(texture),
            normals: None,
            packed_certainty: None,
            neighbourhood: None,
            norm_offset,
            norm_scale,
            bank: None,
        });
        Ok(start.elapsed().as_secs_f64())
    }

    /// The uploaded volume as a handle another [`super::GpuClassifier`] or
    /// [`RayCaster`] of the same context can use without a second upload.
    pub fn shared_volume(&self) -> Option<SharedVolume> {
        self.volume
            .as_ref()
            .map(|v| SharedVolume::new(&self.ctx, &v.texture))
    }

    /// Renders `volume` (uploaded by a classifier or another ray caster of
    /// the same context) instead of an own copy; replaces any earlier one.
    /// Memory: [`RayCaster::volume_bytes`] then counts the shared image.
    /// `source` is the CPU volume it was uploaded from: the shading normals
    /// need its own normalisation statistics (dims must match).
    pub fn use_volume(
        &mut self,
        volume: &SharedVolume,
        source: &Volume,
    ) -> Result<(), RenderError> {
        volume.check_context(&self.ctx)?;
        self.check_linear(volume.image().image.format())?;
        if volume.dims() != source.dims() {
            return Err(RenderError::Unsupported(format!(
                "shared volume of {:?} voxels with statistics of a {:?} volume",
                volume.dims(),
                source.dims()
            )));
        }
        let (norm_offset, norm_scale) = own_normalisation(source);
        self.volume = Some(RenderVolume {
            texture: volume.image(),
            normals: None,
            packed_certainty: None,
            neighbourhood: None,
            norm_offset,
            norm_scale,
            bank: None,
        });
        Ok(())
    }

    /// Uploads a CPU certainty volume (one value per voxel of the uploaded
    /// volume, x fastest) as an R32F image for [`RayCaster::render_pre`].
    pub fn upload_certainty(&mut self, values: &[f32]) -> Result<Image3d, RenderError> {
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        let mut image = Image3d::new(
            &self.ctx,
            "uploaded certainty",
            TexelFormat::R32Float,
            volume.texture.image.dims(),
            vk::ImageUsageFlags::SAMPLED,
        )?;
        self.staging
            .upload_image_3d(&mut image, bytemuck::cast_slice(values))?;
        Ok(image)
    }

    fn check_linear(&self, format: TexelFormat) -> Result<(), GpuError> {
        // SAFETY: plain query on this instance's physical device.
        let props = unsafe {
            self.ctx
                .instance()
                .get_physical_device_format_properties(self.ctx.physical_device(), format.vk())
        };
        if props
            .optimal_tiling_features
            .contains(vk::FormatFeatureFlags::SAMPLED_IMAGE_FILTER_LINEAR)
        {
            Ok(())
        } else {
            Err(GpuError::FormatUnsupported {
                format: format.vk(),
                usage: "linearly filtered sampled image".into(),
                adapter: self.ctx.adapter().name.clone(),
            })
        }
    }

    /// Preclassified rendering: `certainty[m]` (one image per material, the
    /// volume's dims) through `materials[m]`, skipping empty bricks when an
    /// `occupancy` grid built from the same images is given. Images are
    /// transitioned to shader-read as needed.
    pub fn render_pre(
        &mut self,
        certainty: &mut [&mut Image3d],
        occupancy: Option<&Occupancy>,
        materials: &[Material],
        settings: &RenderSettings,
    ) -> Result<Frame, RenderError> {
        let pending = self.submit_pre(certainty, occupancy, materials, settings)?;
        self.finish(pending)
    }

    /// [`RayCaster::render_pre`] without waiting: the frame is read back by
    /// [`RayCaster::finish`], and up to
    /// [`MAX_FRAMES_IN_FLIGHT`](super::frames::MAX_FRAMES_IN_FLIGHT) may be
    /// pending at once. The images may change or drop meanwhile (later
    /// submissions are ordered after this one; drops are deferred).
    pub fn submit_pre(
        &mut self,
        certainty: &mut [&mut Image3d],
        occupancy: Option<&Occupancy>,
        materials: &[Material],
        settings: &RenderSettings,
    ) -> Result<PendingFrame, RenderError> {
        let started = Instant::now();
        settings.validate()?;
        check_materials(materials)?;
        if certainty.len() != materials.len() {
            return Err(RenderError::Invalid(format!(
                "{} certainty images for {} materials",
                certainty.len(),
                materials.len()
            )));
        }
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        for image in certainty.iter() {
            if image.dims() != volume.texture.image.dims() {
                return Err(RenderError::Invalid(format!(
                    "certainty image {:?} is {:?} voxels, the volume {:?}",
                    image.name(),
                    image.dims(),
                    volume.texture.image.dims()
                )));
            }
            self.check_linear(image.format())?;
        }
        if settings.shading.enabled {
            self.ensure_normals()?;
            if let Some(first) = certainty.first_mut() {
                self.ensure_packed(first)?;
            }
        }
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        if let Some(occ) = occupancy {
            if occ.materials != materials.len() {
                return Err(RenderError::Invalid(format!(
                    "the occupancy grid was built for {} materials, rendering {}",
                    occ.materials,
                    materials.len()
                )));
            }
        }
        let mut params = render_params(volume, materials, settings, [0; 4]);
        if let Some(occ) = occupancy {
            set_occupancy_params(&mut params, occ, materials, volume);
        }
        let spec = RaySpecialization::new(
            materials.len(),
            settings,
            params.counts[3] != 0,
            occupancy.is_some(),
        );
        let slot = self.frames.acquire()?;
        let blocks = self.frames.upload(slot, &[bytemuck::bytes_of(&params)])?;
        let mut bindings = vec![
            Binding::Sampled(volume.texture.image.view()),
            Binding::Uniform(blocks[0]),
        ];
        for m in 0..MAX_MATERIALS {
            let image = certainty.get(m).unwrap_or(&certainty[0]);
            bindings.push(Binding::Sampled(image.view()));
        }
        // Without a grid the binding still needs a valid image (unused: brick.w = 0).
        bindings.push(Binding::Sampled(
            occupancy.map_or(certainty[0].view(), |o| o.image.view()),
        ));
        // Without shading the normals are not read (nor built): any image will do.
        bindings.push(Binding::Sampled(
            volume
                .normals
                .as_ref()
                .map_or(certainty[0].view(), Image3d::view),
        ));
        let types: Vec<_> = bindings.iter().map(Binding::descriptor_type).collect();
        let key = PipelineKey {
            shader: shaders::RAYCAST_PRE.name,
            bindings: types,
            push_constant_bytes: 0,
            specialization: spec.words(None),
        };
        let pipeline = pipeline_for(
            &self.ctx,
            self.render_pass,
            &mut self.pipelines,
            key,
            &shaders::RAYCAST_PRE,
        )?;
        let pool = self.frames.slot_mut(slot).pool;
        let set = pipeline.create_set(pool, self.sampler, &bindings)?;
        let ticket = submit_draw(
            &self.ctx,
            self.render_pass,
            &mut self.frames,
            slot,
            pipeline,
            set,
            &[],
            settings,
            certainty,
        )?;
        Ok(PendingFrame {
            ticket,
            started,
            weights: None,
            post_fetch: None,
        })
    }

    /// Builds the empty-space-skipping grid of `certainty` (one image per
    /// material, as later passed to [`RayCaster::render_pre`]).
    pub fn build_occupancy(
        &mut self,
        certainty: &mut [&mut Image3d],
    ) -> Result<Occupancy, RenderError> {
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        if certainty.is_empty() || certainty.len() > MAX_MATERIALS {
            return Err(RenderError::Invalid(format!(
                "{} certainty images (1..={MAX_MATERIALS})",
                certainty.len()
            )));
        }
        let dims = volume.texture.image.dims();
        if let Some(image) = certainty.iter().find(|i| i.dims() != dims) {
            return Err(RenderError::Invalid(format!(
                "certainty image {:?} is {:?} voxels, the volume {dims:?}",
                image.name(),
                image.dims()
            )));
        }
        let bricks = dims.map(|d| d.div_ceil(BRICK_VOXELS));
        let mut image = Image3d::new(
            &self.ctx,
            "raycast occupancy",
            TexelFormat::Rgba8Unorm,
            bricks,
            vk::ImageUsageFlags::STORAGE | vk::ImageUsageFlags::SAMPLED,
        )?;
        let mut bindings = vec![BindingKind::SampledImage; MAX_MATERIALS];
        bindings.push(BindingKind::StorageImage);
        let pipeline = ComputePipeline::new(
            &self.ctx,
            "raycast occupancy",
            &shaders::OCCUPANCY,
            &bindings,
            std::mem::size_of::<OccupancyParams>() as u32,
            1,
        )?;
        let push = OccupancyParams {
            // Dims fit i32: Image3d::new checked them against max3DImageDimension.
            dims: [
                dims[0] as i32,
                dims[1] as i32,
                dims[2] as i32,
                certainty.len() as i32,
            ],
            bricks: [
                bricks[0] as i32,
                bricks[1] as i32,
                bricks[2] as i32,
                BRICK_VOXELS as i32,
            ],
        };
        let timestamps = match Timestamps::new(&self.ctx, "occupancy timestamps", 2) {
            Ok(t) => Some(t),
            Err(GpuError::TimestampsUnsupported { .. }) => None,
            Err(e) => return Err(e.into()),
        };
        let ctx = Arc::clone(&self.ctx);
        ctx.submit_one_shot("raycast occupancy", |cmd| {
            if let Some(t) = &timestamps {
                t.cmd_reset(cmd);
            }
            for c in certainty.iter_mut() {
                if c.state() != ImageState::SHADER_READ {
                    c.cmd_transition(cmd, ImageState::SHADER_READ);
                }
            }
            image.cmd_transition(cmd, ImageState::COMPUTE_WRITE);
            let mut resources: Vec<Descriptor<'_>> = (0..MAX_MATERIALS)
                .map(|m| {
                    // Unused slots repeat the first image (never read).
                    let i = if m < certainty.len() { m } else { 0 };
                    Descriptor::SampledImage(&*certainty[i])
                })
                .collect();
            resources.push(Descriptor::StorageImage(&image));
            let set = pipeline.create_set(&resources)?;
            drop(resources);
            if let Some(t) = &timestamps {
                t.cmd_write(cmd, vk::PipelineStageFlags::TOP_OF_PIPE, 0);
            }
            pipeline.cmd_dispatch(
                cmd,
                Some(set),
                bytemuck::bytes_of(&push),
                workgroup_count(bricks, [4, 4, 4]),
            )?;
            if let Some(t) = &timestamps {
                t.cmd_write(cmd, vk::PipelineStageFlags::COMPUTE_SHADER, 1);
            }
            image.cmd_transition(cmd, ImageState::SHADER_READ);
            Ok::<_, GpuError>(())
        })??;
        let build_s = match &timestamps {
            Some(t) => {
                let ns = t.read_ns()?;
                Some((ns[1] - ns[0]) * 1e-9)
            }
            None => None,
        };
        // 4 bytes per brick (128 KiB at 256³): the host copy gives each
        // render its occupied bounding box without a GPU round trip.
        let bytes = self.staging.readback_image_3d(&mut image)?;
        let host = bytes
            .chunks_exact(4)
            .map(|b| [b[0], b[1], b[2], b[3]])
            .collect();
        Ok(Occupancy {
            image,
            bricks,
            side: BRICK_VOXELS,
            materials: certainty.len(),
            host,
            build_s,
        })
    }

    /// Certified per-brick certainty bounds of `classifiers` (MLPs only) for
    /// POST skipping, from `ranges` of the uploaded volume (built once per
    /// volume with [`BrickRanges::new`]; its brick side is the grid's). `full` says
    /// what bricks with every material decided do ([`FullBricks::Off`]
    /// stores no lower bounds: for measuring the gains apart). Cheap:
    /// bricks × MLP size on the CPU, so rebuild after every weight update.
    pub fn build_post_occupancy(
        &mut self,
        ranges: &BrickRanges,
        classifiers: &[&AnyClassifier],
        spec: &FeatureSpec,
        full: FullBricks,
    ) -> Result<PostOccupancy, RenderError> {
        let full_bricks = full != FullBricks::Off;
        let start = Instant::now();
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        if classifiers.is_empty() || classifiers.len() > MAX_MATERIALS {
            return Err(RenderError::Invalid(format!(
                "{} classifiers (1..={MAX_MATERIALS})",
                classifiers.len()
            )));
        }
        if ranges.dims() != volume.texture.dims {
            return Err(RenderError::Invalid(format!(
                "brick ranges of {:?} voxels, the volume has {:?}",
                ranges.dims(),
                volume.texture.dims
            )));
        }
        let params = feature_params(spec, volume);
        let bricks = ranges.bricks();
        let n_bricks = bricks.iter().product::<usize>();
        let mut upper = vec![[0u8; 4]; n_bricks];
        let mut lower = vec![[0u8; 4]; n_bricks];
        for (m, classifier) in classifiers.iter().enumerate() {
            let AnyClassifier::Mlp(mlp) = classifier else {
                return Err(RenderError::Unsupported(
                    "POST skipping needs MLPs (an RBF-SVM has no per-brick certainty bound here); render without skipping".into(),
                ));
            };
            let bounds = super::post_bounds::mlp_certainty_bounds(ranges, spec, &params, mlp)
                .map_err(|e| RenderError::Invalid(e.to_string()))?;
            for ((hi, lo), [b_lo, b_hi]) in upper.iter_mut().zip(&mut lower).zip(bounds) {
                // Outward to the 1/255 grid (the bounds already carry margins).
                hi[m] = (f64::from(b_hi) * 255.0).ceil().clamp(0.0, 255.0) as u8;
                if full_bricks {
                    lo[m] = (f64::from(b_lo) * 255.0).floor().clamp(0.0, 255.0) as u8;
                }
            }
        }
        // Bricks fit u32: the volume's dims do.
        let grid_dims = bricks.map(|b| b as u32);
        let mut upload = |name: &str, host: &[[u8; 4]]| -> Result<Image3d, RenderError> {
            let mut image = Image3d::new(
                &self.ctx,
                name,
                TexelFormat::Rgba8Unorm,
                grid_dims,
                vk::ImageUsageFlags::SAMPLED,
            )?;
            self.staging
                .upload_image_3d(&mut image, bytemuck::cast_slice(host))?;
            Ok(image)
        };
        let upper_image = upload("raycast POST upper bounds", &upper)?;
        let lower_image = upload("raycast POST lower bounds", &lower)?;
        Ok(PostOccupancy {
            upper: Occupancy {
                image: upper_image,
                bricks: grid_dims,
                // BrickRanges::new checked 1..=64.
                side: ranges.brick_side() as u32,
                materials: classifiers.len(),
                host: upper,
                build_s: None,
            },
            lower: lower_image,
            lower_host: lower,
            full,
            build_s: start.elapsed().as_secs_f64(),
        })
    }

    /// [`RayCaster::render_post_with`] without skipping.
    pub fn render_post(
        &mut self,
        classifiers: &[&AnyClassifier],
        spec: &FeatureSpec,
        materials: &[Material],
        settings: &RenderSettings,
        weights: WeightSource,
    ) -> Result<Frame, RenderError> {
        self.render_post_with(classifiers, spec, materials, settings, weights, None)
    }

    /// Postclassified rendering: every ray sample computes `spec`'s features
    /// from the interpolated volume and runs `classifiers[m]` (MLPs of one
    /// hidden size), then `materials[m]`'s ramp. `weights` as in
    /// classification: push constants (one material, ≤ 32 weights), uniform
    /// block (≤ 4096 weights in all) or storage buffer. With `occupancy`
    /// (built for these classifiers and this spec) empty bricks are skipped
    /// and full bricks composited without the MLP: the same image up to
    /// float rounding.
    pub fn render_post_with(
        &mut self,
        classifiers: &[&AnyClassifier],
        spec: &FeatureSpec,
        materials: &[Material],
        settings: &RenderSettings,
        weights: WeightSource,
        occupancy: Option<&PostOccupancy>,
    ) -> Result<Frame, RenderError> {
        let pending =
            self.submit_post_with(classifiers, spec, materials, settings, weights, occupancy)?;
        self.finish(pending)
    }

    /// [`RayCaster::render_post_with`] without waiting (as
    /// [`RayCaster::submit_pre`]).
    pub fn submit_post_with(
        &mut self,
        classifiers: &[&AnyClassifier],
        spec: &FeatureSpec,
        materials: &[Material],
        settings: &RenderSettings,
        weights: WeightSource,
        occupancy: Option<&PostOccupancy>,
    ) -> Result<PendingFrame, RenderError> {
        let started = Instant::now();
        settings.validate()?;
        check_materials(materials)?;
        let full_normals = settings.shading.enabled
            && occupancy.is_some_and(|o| o.full == FullBricks::NormalShading);
        if full_normals {
            self.ensure_normals()?;
        }
        let mut packed_bits = self.packed_bits(settings.post_fetch);
        if let Some(bits) = packed_bits {
            if let Err(e) = self.ensure_neighbourhood(bits) {
                // Auto only chose it for speed: without the memory for it,
                // the trilinear lookups draw the same image.
                if settings.post_fetch != PostFetch::Auto {
                    return Err(e);
                }
                tracing::warn!(
                    "POST neighbourhood image unavailable ({e}); sampling the volume trilinearly"
                );
                packed_bits = None;
            }
        }
        if packed_bits.is_none() {
            self.ensure_unused_uint()?;
        }
        if classifiers.len() != materials.len() {
            return Err(RenderError::Invalid(format!(
                "{} classifiers for {} materials",
                classifiers.len(),
                materials.len()
            )));
        }
        let bank = spec.bank.is_some();
        if bank {
            self.ensure_post_bank(spec, classifiers, occupancy.is_some())?;
        }
        let volume = self.volume.as_ref().ok_or(RenderError::NoVolume)?;
        volume.texture.check_spec(spec)?;
        let n_features = spec.len();
        if !bank && n_features > MAX_GPU_FEATURES {
            return Err(RenderError::Unsupported(format!(
                "{n_features} features (the shaders hold at most {MAX_GPU_FEATURES})"
            )));
        }
        let bank_images = volume.bank.as_ref().map(|(_, b)| b).filter(|_| bank);
        let gpu_order = bank_images.map(|b| super::bank::gpu_input_order(spec, &b.packing));
        for (m, classifier) in classifiers.iter().enumerate() {
            if classifier.n_inputs() != n_features {
                return Err(FeatureError::InvalidSpec(format!(
                    "classifier {m} takes {} inputs, the feature spec defines {n_features}",
                    classifier.n_inputs()
                ))
                .into());
            }
        }
        let svms: Vec<&SvmModel> = classifiers
            .iter()
            .filter_map(|c| match c {
                AnyClassifier::Svm(svm) => Some(svm.model()),
                AnyClassifier::Mlp(_) => None,
            })
            .collect();
        // One specialization for all materials: extreme-γ SVMs (direct
        // distances, see svm.glsl) cannot share a pass with ordinary ones.
        let svm_direct = svms.iter().any(|m| m.direct_distance());
        if svm_direct && svms.iter().any(|m| !m.direct_distance()) {
            return Err(RenderError::Unsupported(
                "POST cannot mix SVMs of extreme γ (direct distances) with ordinary ones in one pass; use --mode pre".into(),
            ));
        }
        let mut base = [0i32; 4];
        let mut hidden = None;
        let mut push = Vec::new();
        // The weights' bytes, and whether they are a uniform block.
        let weight_block: Option<(Vec<u8>, bool)>;
        let (shader, path) = if !svms.is_empty() {
            if svms.len() != classifiers.len() {
                return Err(RenderError::Unsupported(
                    "POST mode needs every material's classifier to be of one kind (all MLPs or all SVMs)".into(),
                ));
            }
            let n_sv: usize = svms.iter().map(|m| m.n_support()).sum();
            tracing::warn!(
                "POST with RBF-SVMs: every ray sample loops over all {n_sv} support vectors \
                 (roughly {n_sv}× the exp and dot-product work of an MLP hidden unit per sample); \
                 PRE classifies each voxel once instead"
            );
            let (floats, bases) = svm_blocks(&svms);
            base = bases;
            let storage_range = self.ctx.adapter().max_storage_buffer_range_bytes;
            weight_block = Some((
                storage_block(storage_range, "SVM support vectors", &floats)?,
                false,
            ));
            (&shaders::RAYCAST_POST_SVM, ShaderPath::SvmStorage)
        } else {
            // Concatenated weights; all nets share one hidden size (a
            // specialization constant of the pipeline).
            let mut theta: Vec<f32> = Vec::new();
            for (m, classifier) in classifiers.iter().enumerate() {
                let mlp = match classifier {
                    AnyClassifier::Mlp(mlp) => mlp,
                    AnyClassifier::Svm(_) => {
                        return Err(RenderError::Unsupported(
                            "POST mode needs every material's classifier to be of one kind (all MLPs or all SVMs)".into(),
                        ))
                    }
                };
                if hidden.is_some_and(|h| h != mlp.hidden()) {
                    return Err(RenderError::Unsupported(
                        "POST mode needs every material's MLP to have the same hidden size".into(),
                    ));
                }
                hidden = Some(mlp.hidden());
                base[m] = i32::try_from(theta.len()).unwrap_or(i32::MAX);
                match &gpu_order {
                    Some(order) => theta.extend(super::bank::permute_mlp_parameters(
                        mlp.parameters(),
                        mlp.n_inputs(),
                        mlp.hidden(),
                        order,
                    )),
                    None => theta.extend_from_slice(mlp.parameters()),
                }
            }
            let shape = format!("{n_features}-{}-1", hidden.unwrap_or(0));
            let name = match classifiers.len() {
                1 => format!("MLP {shape}"),
                k => format!("{k} MLPs {shape}"),
            };
            let storage_range = self.ctx.adapter().max_storage_buffer_range_bytes;
            // The bank shaders have no push-constant variant.
            let placed = mlp_weights(storage_range, &theta, &name, weights, !bank)?;
            let (uniform_shader, storage_shader) = if bank {
                (
                    &shaders::RAYCAST_POST_BANK_UNIFORM,
                    &shaders::RAYCAST_POST_BANK_STORAGE,
                )
            } else {
                (
                    &shaders::RAYCAST_POST_UNIFORM,
                    &shaders::RAYCAST_POST_STORAGE,
                )
            };
            let shader = match placed.block {
                MlpBlock::Push(bytes) => {
                    push = bytes;
                    weight_block = None;
                    &shaders::RAYCAST_POST_PUSH
                }
                MlpBlock::Uniform(bytes) => {
                    weight_block = Some((bytes, true));
                    uniform_shader
                }
                MlpBlock::Storage(bytes) => {
                    weight_block = Some((bytes, false));
                    storage_shader
                }
            };
            (shader, placed.path)
        };
        if let Some(occ) = occupancy {
            if occ.upper.materials != materials.len() {
                return Err(RenderError::Invalid(format!(
                    "the POST brick bounds were built for {} materials, rendering {}",
                    occ.upper.materials,
                    materials.len()
                )));
            }
        }
        let mut params = render_params(volume, materials, settings, base);
        if let Some(occ) = occupancy {
            set_occupancy_params(&mut params, &occ.upper, materials, volume);
        }
        let features = feature_params(spec, volume);
        let slot = self.frames.acquire()?;
        let mut block_bytes = vec![bytemuck::bytes_of(&params), bytemuck::bytes_of(&features)];
        if let Some((bytes, _)) = &weight_block {
            block_bytes.push(bytes);
        }
        let blocks = self.frames.upload(slot, &block_bytes)?;
        let mut bindings = vec![
            Binding::Sampled(volume.texture.image.view()),
            Binding::Uniform(blocks[0]),
            Binding::Uniform(blocks[1]),
        ];
        match &weight_block {
            Some((_, true)) => bindings.push(Binding::Uniform(blocks[2])),
            Some((_, false)) => bindings.push(Binding::Storage(blocks[2])),
            // Not declared by the push variant: any valid descriptor.
            None => bindings.push(Binding::Sampled(volume.texture.image.view())),
        }
        // Binding 4: the lower bounds, 6: the upper bounds (both unread
        // without skipping); 5: the normals (read only with full_normals).
        let (lower, upper) = occupancy.map_or(
            (volume.texture.image.view(), volume.texture.image.view()),
            |o| (o.lower.view(), o.upper.image.view()),
        );
        let normals = volume
            .normals
            .as_ref()
            .filter(|_| full_normals)
            .map_or(volume.texture.image.view(), Image3d::view);
        bindings.push(Binding::Sampled(lower));
        bindings.push(Binding::Sampled(normals));
        bindings.push(Binding::Sampled(upper));
        // Binding 7: the neighbourhood image (integer texels: fetched, never
        // filtered, so bound with the nearest sampler).
        let neighbourhood = volume
            .neighbourhood
            .as_ref()
            .filter(|_| packed_bits.is_some())
            .or(self.unused_uint.as_ref())
            .ok_or_else(|| GpuError::Internal("POST neighbourhood placeholder missing".into()))?;
        bindings.push(Binding::SampledNearest(neighbourhood.view()));
        // Bindings 8..=23: the bank's images (unused ones: the volume).
        if let Some(b) = bank_images {
            debug_assert_eq!(bindings.len(), POST_BANK_BINDING_0);
            for i in 0..MAX_BANK_IMAGES {
                let view = b
                    .images
                    .get(i)
                    .map_or(volume.texture.image.view(), Image3d::view);
                bindings.push(Binding::Sampled(view));
            }
        }
        let spec_consts = ClassifySpecialization {
            channels: spec.channels as u32,
            use_value: spec.inputs.value.into(),
            use_gradient: spec.inputs.gradient.into(),
            use_neighbors: spec.inputs.neighbors.into(),
            use_position: spec.inputs.position.is_some().into(),
            // Interpolated values are not integers: never round.
            decode_round: 0,
            local_size: [1; 3],
            hidden: hidden.unwrap_or(1) as u32,
            svm_direct: svm_direct.into(),
        };
        let types: Vec<_> = bindings.iter().map(Binding::descriptor_type).collect();
        let ray_spec = RaySpecialization {
            full_normals: full_normals.into(),
            packed_bits: packed_bits.unwrap_or(0),
            ..RaySpecialization::new(
                materials.len(),
                settings,
                params.counts[3] != 0,
                occupancy.is_some(),
            )
        };
        let mut specialization = ray_spec.words(Some(&spec_consts));
        if let Some(b) = bank_images {
            let words = BankClassifySpecialization {
                base: spec_consts,
                n_bank_images: b.images.len() as u32,
                bank_unorm: u32::from(b.format == BankFormat::R16Unorm),
            };
            specialization[..13].copy_from_slice(words.words());
        }
        let key = PipelineKey {
            shader: shader.name,
            bindings: types,
            push_constant_bytes: push.len() as u32,
            specialization,
        };
        let pipeline = pipeline_for(
            &self.ctx,
            self.render_pass,
            &mut self.pipelines,
            key,
            shader,
        )?;
        let pool = self.frames.slot_mut(slot).pool;
        let set = pipeline.create_set(pool, self.sampler, &bindings)?;
        let ticket = submit_draw(
            &self.ctx,
            self.render_pass,
            &mut self.frames,
            slot,
            pipeline,
            set,
            &push,
            settings,
            &mut [],
        )?;
        Ok(PendingFrame {
            ticket,
            started,
            weights: Some(path),
            post_fetch: Some(if packed_bits.is_some() {
                PostFetch::Packed
            } else {
                PostFetch::Trilinear
            }),
        })
    }

    /// Waits for a frame of [`RayCaster::submit_pre`] or
    /// [`RayCaster::submit_post_with`] and reads it back. Its `wall_s` runs
    /// from the submit call to now.
    pub fn finish(&mut self, pending: PendingFrame) -> Result<Frame, RenderError> {
        let slot = self.frames.finish(pending.ticket)?;
        let target = slot
            .output
            .as_ref()
            .ok_or_else(|| GpuError::Internal("a finished frame has no render target".into()))?;
        let gpu_s = match &slot.timestamps {
            Some(t) => Some(t.elapsed_s(0, 1)?),
            None => None,
        };
        let rgba = target
            .readback
            .mapped()
            .ok_or_else(|| {
                GpuError::Internal("ray-cast readback buffer is not host-mapped".into())
            })?
            .to_vec();
        Ok(Frame {
            width: target.size.0,
            height: target.size.1,
            rgba,
            gpu_s,
            wall_s: pending.started.elapsed().as_secs_f64(),
            weights: pending.weights,
            post_fetch: pending.post_fetch,
        })
    }
}

/// Descriptors of one frame's set, at most: the POST bank layout (volume,
/// three uniform blocks or two and a storage buffer, four images before the
/// bank's, the bank images) or the PRE layout (one certainty image per
/// material, the grid, the normals), whichever is larger.
const FRAME_DESCRIPTORS: DescriptorBudget = DescriptorBudget {
    sets: 1,
    combined_image_samplers: (POST_BANK_BINDING_0 + MAX_BANK_IMAGES + MAX_MATERIALS) as u32,
    uniform_buffers: 3,
    storage_buffers: 1,
};

/// A frame submitted and not yet read back ([`RayCaster::finish`]).
#[must_use = "a pending frame is read back with RayCaster::finish"]
#[derive(Debug)]
pub struct PendingFrame {
    ticket: FrameTicket,
    started: Instant,
    weights: Option<ShaderPath>,
    post_fetch: Option<PostFetch>,
}

impl PendingFrame {
    /// The submission that draws the frame.
    pub fn submission(&self) -> SubmissionId {
        self.ticket.submission
    }
}

/// Records the draw and the readback into frame slot `slot` (its target
/// (re)made for the frame size) and submits them without waiting.
#[allow(clippy::too_many_arguments)]
fn submit_draw(
    ctx: &Arc<GpuContext>,
    render_pass: vk::RenderPass,
    frames: &mut FrameSlots<Target>,
    slot: usize,
    pipeline: &RayPipeline,
    set: vk::DescriptorSet,
    push: &[u8],
    settings: &RenderSettings,
    sampled: &mut [&mut Image3d],
) -> Result<FrameTicket, RenderError> {
    let (width, height) = (settings.width, settings.height);
    let frame = frames.slot_mut(slot);
    if frame.output.as_ref().map(|t| t.size) != Some((width, height)) {
        frame.output = None;
        frame.output = Some(Target::new(ctx, render_pass, width, height)?);
    }
    let Some(target) = frame.output.as_ref() else {
        return Err(GpuError::Internal("render target missing after creation".into()).into());
    };
    let timestamps = frame.timestamps.as_ref();
    let ((), submission) = ctx.submit("raycast", &[], |cmd| {
        let device = ctx.device();
        if let Some(t) = timestamps {
            t.cmd_reset(cmd);
        }
        for image in sampled.iter_mut() {
            if image.state() != ImageState::SHADER_READ {
                image.cmd_transition(cmd, ImageState::SHADER_READ);
            }
        }
        if let Some(t) = timestamps {
            t.cmd_write(cmd, vk::PipelineStageFlags::TOP_OF_PIPE, 0);
        }
        let clear = [vk::ClearValue {
            color: vk::ClearColorValue { float32: [0.0; 4] },
        }];
        let area = vk::Rect2D {
            offset: vk::Offset2D { x: 0, y: 0 },
            extent: vk::Extent2D { width, height },
        };
        let begin = vk::RenderPassBeginInfo::default()
            .render_pass(render_pass)
            .framebuffer(target.framebuffer)
            .render_area(area)
            .clear_values(&clear);
        let viewport = vk::Viewport {
            x: 0.0,
            y: 0.0,
            width: width as f32,
            height: height as f32,
            min_depth: 0.0,
            max_depth: 1.0,
        };
        // SAFETY: cmd is recording; every handle belongs to this device and
        // outlives the submission (drops are deferred past it).
        unsafe {
            device.cmd_begin_render_pass(cmd, &begin, vk::SubpassContents::INLINE);
            device.cmd_bind_pipeline(cmd, vk::PipelineBindPoint::GRAPHICS, pipeline.pipeline);
            device.cmd_set_viewport(cmd, 0, &[viewport]);
            device.cmd_set_scissor(cmd, 0, &[area]);
            device.cmd_bind_descriptor_sets(
                cmd,
                vk::PipelineBindPoint::GRAPHICS,
                pipeline.layout,
                0,
                &[set],
                &[],
            );
            if pipeline.push_constant_bytes > 0 {
                device.cmd_push_constants(
                    cmd,
                    pipeline.layout,
                    vk::ShaderStageFlags::FRAGMENT,
                    0,
                    push,
                );
            }
            device.cmd_draw(cmd, 3, 1, 0, 0);
            device.cmd_end_render_pass(cmd);
        }
        if let Some(t) = timestamps {
            t.cmd_write(cmd, vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT, 1);
        }
        let region = super::memory::tight_copy_region([0; 3], [width, height, 1]);
        let to_host = vk::BufferMemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::TRANSFER_WRITE)
            .dst_access_mask(vk::AccessFlags::HOST_READ)
            .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .buffer(target.readback.raw())
            .offset(0)
            .size(vk::WHOLE_SIZE);
        // SAFETY: the render pass left the image in TRANSFER_SRC_OPTIMAL
        // (its final layout, ordered by the outgoing dependency).
        unsafe {
            device.cmd_copy_image_to_buffer(
                cmd,
                target.image,
                vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
                target.readback.raw(),
                &[region],
            );
            device.cmd_pipeline_barrier(
                cmd,
                vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::HOST,
                vk::DependencyFlags::empty(),
                &[],
                &[to_host],
                &[],
            );
        }
    })?;
    Ok(frames.submitted(slot, submission))
}

/// An image of `dims` computed from the volume image `source` by one
/// compute pass of `shader` (binding 0 the volume, 1 the image written;
/// `push` its push constants, one invocation per texel in 8×8×4 groups),
/// left readable by the ray-casting shaders.
fn derive_volume_image(
    ctx: &Arc<GpuContext>,
    source: &Image3d,
    name: &str,
    format: TexelFormat,
    dims: [u32; 3],
    shader: &Spirv,
    push: &[u8],
) -> Result<Image3d, RenderError> {
    let mut image = Image3d::new(
        ctx,
        name,
        format,
        dims,
        vk::ImageUsageFlags::STORAGE | vk::ImageUsageFlags::SAMPLED,
    )?;
    let pipeline = ComputePipeline::new(
        ctx,
        name,
        shader,
        &[BindingKind::SampledImage, BindingKind::StorageImage],
        push.len() as u32,
        1,
    )?;
    let set = pipeline.create_set(&[
        Descriptor::SampledImage(source),
        Descriptor::StorageImage(&image),
    ])?;
    ctx.submit_one_shot(name, |cmd| {
        image.cmd_transition(cmd, ImageState::COMPUTE_WRITE);
        pipeline.cmd_dispatch(cmd, Some(set), push, workgroup_count(dims, [8, 8, 4]))?;
        image.cmd_transition(cmd, ImageState::SHADER_READ);
        Ok::<_, GpuError>(())
    })??;
    Ok(image)
}

/// What makes two ray-casting pipelines interchangeable.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
struct PipelineKey {
    shader: &'static str,
    bindings: Vec<vk::DescriptorType>,
    push_constant_bytes: u32,
    specialization: Vec<u32>,
}

/// Pipelines kept per [`RayCaster`], least recently used evicted past
/// [`RAY_PIPELINES`]: lavapipe compiles a pipeline for seconds, so an
/// orbiting viewer must never rebuild one per frame, and toggling
/// PRE/POST/compare or a material must not throw away the others.
type RayPipelines = super::pipeline::LruMap<PipelineKey, RayPipeline>;
const RAY_PIPELINES: usize = 16;

fn pipeline_for<'a>(
    ctx: &Arc<GpuContext>,
    render_pass: vk::RenderPass,
    cache: &'a mut RayPipelines,
    key: PipelineKey,
    fragment: &Spirv,
) -> Result<&'a mut RayPipeline, GpuError> {
    // Nothing is in flight between renders, so an evicted pipeline may go.
    if cache.get_mut(&key).is_none() {
        let pipeline = RayPipeline::new(
            ctx,
            render_pass,
            fragment,
            &key.bindings,
            key.push_constant_bytes,
            &key.specialization,
        )?;
        return Ok(cache.insert(key, pipeline));
    }
    Ok(cache.get_mut(&key).expect("present: checked above"))
}

/// Every SVM as one block of vec4s for the POST SVM shader (layout in
/// shaders/lib/raycast_main.glsl, CLASSIFIER_SVM): header, centroid, then
/// the records of `classify::svm_prepare` (the compute pass's numbers).
/// Returns the floats and each material's first vec4.
fn svm_blocks(svms: &[&SvmModel]) -> (Vec<f32>, [i32; 4]) {
    let mut floats = Vec::new();
    let mut bases = [0i32; 4];
    for (m, svm) in svms.iter().enumerate().take(MAX_MATERIALS) {
        bases[m] = i32::try_from(floats.len() / 4).unwrap_or(i32::MAX);
        let prepared = super::classify::svm_prepare(svm, super::gpu_data::SVM_CENTER_VEC4S, None);
        // The compute pass's header, as one vec4 (w: the count's bits).
        let header = super::classify::svm_header(svm, svm.n_support());
        floats.extend_from_slice(&bytemuck::cast::<_, [f32; 4]>(header));
        floats.extend_from_slice(&prepared.center);
        floats.extend_from_slice(&prepared.records);
    }
    (floats, bases)
}

/// Fills the skipping fields of `params` from `occ` for `materials`.
fn set_occupancy_params(
    params: &mut RenderParams,
    occ: &Occupancy,
    materials: &[Material],
    volume: &RenderVolume,
) {
    let [bx, by, bz] = occ.bricks.map(|b| b as f32);
    params.brick = [bx, by, bz, occ.side as f32];
    let brick_mm = Vec3::from_array(volume.texture.spacing_mm) * occ.side as f32;
    match occ.occupied_box_mm(materials, brick_mm) {
        Some((lo, hi)) => {
            params.occupied_lo_mm = [lo.x, lo.y, lo.z, 0.0];
            params.occupied_hi_mm = [hi.x, hi.y, hi.z, 0.0];
        }
        None => {
            params.occupied_lo_mm = [1.0, 0.0, 0.0, 0.0];
            params.occupied_hi_mm = [0.0; 4];
        }
    }
}

fn check_materials(materials: &[Material]) -> Result<(), RenderError> {
    if materials.is_empty() || materials.len() > MAX_MATERIALS {
        return Err(RenderError::Invalid(format!(
            "{} materials (1..={MAX_MATERIALS} per render)",
            materials.len()
        )));
    }
    materials.iter().try_for_each(Material::validate)
}

fn render_params(
    volume: &RenderVolume,
    materials: &[Material],
    settings: &RenderSettings,
    weight_base: [i32; 4],
) -> RenderParams {
    let box_mm = volume.box_mm();
    let aspect = settings.width as f32 / settings.height as f32;
    let world_from_clip = settings.camera.clip_from_world(box_mm, aspect).inverse();
    let (eye, _) = settings.camera.eye_and_target_mm(box_mm);
    let ref_step_mm = volume
        .texture
        .spacing_mm
        .iter()
        .copied()
        .fold(f32::INFINITY, f32::min);
    let step_mm = settings.step_voxels * ref_step_mm;
    // A ray crosses the box in at most its diagonal; +2 for the partial ends.
    let max_steps = (box_mm.length() / step_mm).ceil() + 2.0;
    let mut planes = [[0.0; 4]; MAX_PLANES];
    for (slot, p) in planes.iter_mut().zip(&settings.planes) {
        *slot = [p.normal.x, p.normal.y, p.normal.z, p.offset_mm];
    }
    let mut material_colour = [[0.0; 4]; MAX_MATERIALS];
    let mut material_ramp = [[0.0; 4]; MAX_MATERIALS];
    for (m, mat) in materials.iter().enumerate().take(MAX_MATERIALS) {
        material_colour[m] = [mat.colour[0], mat.colour[1], mat.colour[2], mat.max_opacity];
        material_ramp[m] = [
            mat.ramp_lo,
            1.0 / (mat.ramp_hi - mat.ramp_lo),
            f32::from(u8::from(mat.enabled)),
            0.0,
        ];
    }
    let luminance = if volume.texture.channels == 3 {
        LUMINANCE
    } else {
        [1.0, 0.0, 0.0]
    };
    let s = settings.shading;
    RenderParams {
        world_from_clip: world_from_clip.to_cols_array_2d(),
        eye_mm: [eye.x, eye.y, eye.z, step_mm],
        box_mm: [box_mm.x, box_mm.y, box_mm.z, ref_step_mm],
        texel_size: [
            1.0 / volume.texture.dims[0] as f32,
            1.0 / volume.texture.dims[1] as f32,
            1.0 / volume.texture.dims[2] as f32,
            settings.early_termination_alpha,
        ],
        light: [s.ambient, s.diffuse, s.specular, s.shininess],
        luminance: [
            luminance[0],
            luminance[1],
            luminance[2],
            f32::from(u8::from(s.enabled)),
        ],
        planes,
        material_colour,
        material_ramp,
        counts: [
            settings.planes.len().min(MAX_PLANES) as i32,
            materials.len().min(MAX_MATERIALS) as i32,
            max_steps.min(i32::MAX as f32) as i32,
            i32::from(settings.colour_from_data && volume.texture.channels == 3),
        ],
        weight_base,
        brick: [0.0; 4],
        occupied_lo_mm: [0.0; 4],
        occupied_hi_mm: [0.0; 4],
        slice_mm: [
            settings.slices.position_mm[0],
            settings.slices.position_mm[1],
            settings.slices.position_mm[2],
            settings.slices.opacity,
        ],
        slice_on: [
            f32::from(u8::from(settings.slices.enabled[0])),
            f32::from(u8::from(settings.slices.enabled[1])),
            f32::from(u8::from(settings.slices.enabled[2])),
            0.0,
        ],
        slice_window: slice_window(volume, &settings.slices),
    }
}

/// The slicer-plane window in texel units (raw = texel × scale + offset).
fn slice_window(volume: &RenderVolume, slices: &SlicerPlanes) -> [f32; 4] {
    let (black, white) = match slices.window {
        Some((lo, hi)) => {
            let t = |raw: f32| (raw - volume.texture.decode_offset) / volume.texture.decode_scale;
            (t(lo), t(hi))
        }
        None => (0.0, 1.0),
    };
    let span = (white - black).abs().max(f32::MIN_POSITIVE);
    [black, 1.0 / span, 0.0, 0.0]
}

/// The same numbers the classify shaders get (one definition, in `gpu::classify`).
fn feature_params(spec: &FeatureSpec, volume: &RenderVolume) -> FeatureParams {
    super::classify::feature_params_for(
        spec,
        volume.texture.dims,
        volume.texture.spacing_mm,
        &volume.texture.world_from_voxel,
        [volume.texture.decode_scale, volume.texture.decode_offset],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specular_squarings_only_for_exact_powers_of_two() {
        assert_eq!(specular_squarings(32.0), 5);
        assert_eq!(specular_squarings(2.0), 1);
        assert_eq!(specular_squarings(256.0), 8);
        for other in [0.0, 1.0, 3.0, 31.9, 48.0, 512.0, f32::NAN, f32::INFINITY] {
            assert_eq!(specular_squarings(other), 0, "{other}");
        }
    }

    #[test]
    fn premultiply_round_trip_is_within_one_step() {
        let frame = Frame::from_straight_rgba(2, 1, &[200, 100, 0, 128, 255, 255, 255, 0]);
        let back = frame.straight_rgba();
        for (a, b) in back.iter().zip([200u8, 100, 0, 128, 0, 0, 0, 0]) {
            assert!(a.abs_diff(b) <= 1, "{back:?}");
        }
    }

    #[test]
    fn ssim_is_one_for_equal_images_and_drops_with_noise() {
        let (w, h) = (32, 24);
        let a: Vec<f64> = (0..w * h).map(|i| (i % w) as f64 / w as f64).collect();
        assert!((ssim(&a, &a, w, h) - 1.0).abs() < 1e-12);
        // Alternating ±0.2 destroys the local structure of a smooth ramp.
        let b: Vec<f64> = a
            .iter()
            .enumerate()
            .map(|(i, v)| v + if i % 2 == 0 { 0.2 } else { -0.2 })
            .collect();
        let s = ssim(&a, &b, w, h);
        assert!(s < 0.5, "{s}");
    }

    #[test]
    fn axis_plane_keeps_the_chosen_side() {
        let p = CuttingPlane::axis(0, 5.0, true);
        assert!(p.normal.dot(Vec3::new(6.0, 0.0, 0.0)) + p.offset_mm > 0.0);
        assert!(p.normal.dot(Vec3::new(4.0, 0.0, 0.0)) + p.offset_mm < 0.0);
        let q = CuttingPlane::through(Vec3::splat(5.0), Vec3::new(-1.0, 0.0, 0.0));
        assert!(q.normal.dot(Vec3::new(4.0, 9.0, 9.0)) + q.offset_mm > 0.0);
    }
}
