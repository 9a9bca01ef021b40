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
//! ([`RaySpecialization`]) and pipelines are cached per key (measured in
//! BENCHMARKS.md, "After the lavapipe rework").
//!
//! A frame is one submission (draw, copy to a host buffer) into a frame
//! slot ([`crate::gpu::frames`]): [`RayCaster::submit_pre`] and
//! [`RayCaster::submit_post_with`] return at once, [`RayCaster::finish`]
//! waits and reads back; `render_*` do both. Resources dropped meanwhile
//! are destroyed after the submission (`gpu` module docs).
//!
//! Files: `settings` (materials, shading, settings), `params` (their
//! uniform blocks), `volume` (the volume and its derived images),
//! `occupancy` (skipping), `pipelines`, `target` (one frame on the GPU),
//! `pre` and `post` (the two modes), `frame` (the result).

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use ash::vk;
use glam::Vec3;
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme};
use gpu_allocator::MemoryLocation;

use super::bank::{BankFormat, BankKey, BankMemory, BankOptions, GpuBankImages, MAX_BANK_IMAGES};
use super::bindings as binding_no;
use super::camera::{CameraError, OrbitCamera};
use super::classify::{ShaderPath, WeightSource, MAX_GPU_FEATURES};
use super::context::vk_err;
use super::frames::{BufferRange, DescriptorBudget, FrameSlots, FrameTicket};
use super::gpu_data::{BankClassifySpecialization, ClassifySpecialization, FeatureParams};
use super::gpu_model::{mlp_weights, storage_block, MlpBlock, ModelBlockError};
use super::memory::colour_range;
use super::post_bounds::{BankBrickRanges, BrickRanges};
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

mod frame;
mod occupancy;
mod params;
mod pipelines;
mod post;
mod pre;
mod settings;
mod target;
mod volume;

pub use frame::*;
pub use occupancy::*;
pub use pipelines::PipelineWait;
pub use settings::*;

use params::*;
use pipelines::*;
use target::*;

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
    /// Only with [`PipelineWait::Background`]: retry later, or draw with a
    /// pipeline at hand.
    #[error("the ray-casting pipeline of {shader} is being built")]
    PipelineBuilding { shader: &'static str },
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
    /// `normals` read back once, for packing host certainty on the CPU
    /// ([`RayCaster::pack_certainty_from_host`]; its alphas hold the last
    /// certainty packed there).
    normals_host: Option<Vec<u8>>,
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
    /// The per-brick ranges of `bank`'s images for POST skipping, by bank
    /// and brick side ([`RayCaster::build_post_occupancy`]).
    bank_ranges: Option<(BankKey, usize, Arc<BankBrickRanges>)>,
}

/// First binding of the feature bank's images in the POST bank shaders
/// (`VOLPAINT_BANK_BINDING` in shaders/raycast_post_bank_*.frag).
pub const POST_BANK_BINDING_0: usize = binding_no::RAY_POST_BANK_0 as usize;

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

/// One graphics pipeline with its set layout (sets come from the frame
/// slots' pools).
struct RayPipeline {
    ctx: Arc<GpuContext>,
    set_layout: vk::DescriptorSetLayout,
    layout: vk::PipelineLayout,
    pipeline: vk::Pipeline,
    push_constant_bytes: u32,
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
    /// Builds what [`PipelineWait::Background`] renders queue.
    builder: PipelineBuilder,
    pipeline_wait: PipelineWait,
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
        // Joined before the render pass its builds name is destroyed.
        drop(std::mem::take(&mut self.builder));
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
            builder: PipelineBuilder::default(),
            pipeline_wait: PipelineWait::Build,
            unused_uint: None,
        })
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Whether the next renders wait for a pipeline they lack (the
    /// default) or queue it on the builder thread and fail with
    /// [`RenderError::PipelineBuilding`].
    pub fn set_pipeline_wait(&mut self, wait: PipelineWait) {
        self.pipeline_wait = wait;
    }

    /// Ray-casting pipelines queued or building in the background.
    pub fn pipelines_building(&self) -> usize {
        self.builder.pending()
    }
}

/// A frame submitted and not yet read back ([`RayCaster::finish`]).
#[must_use = "a pending frame is read back with RayCaster::finish"]
#[derive(Debug)]
pub struct PendingFrame {
    ticket: FrameTicket,
    started: Instant,
    weights: Option<ShaderPath>,
    post_fetch: Option<PostFetch>,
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
