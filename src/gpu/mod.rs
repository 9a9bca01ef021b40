//! Vulkan compute (ash + gpu-allocator): context, memory, pipelines and the
//! embedded shaders. Headless; libvulkan is loaded at run time, so a machine
//! without Vulkan still runs the CPU paths and gets a clear [`GpuError`].
//!
//! Typical flow: [`GpuContext::new`] → [`Image3d::new`] + [`Staging::upload_image_3d`]
//! → [`ComputePipeline::new`] / [`ComputePipeline::create_set`] →
//! [`GpuContext::submit_one_shot`] with [`ComputePipeline::cmd_dispatch`] →
//! [`Staging::readback_image_3d`].
//!
//! Every pipeline is built through the context's one `VkPipelineCache`
//! ([`GpuContext::pipeline_cache`], kept on disk by [`pipeline_cache`]).
//!
//! Whole-volume preclassification: [`GpuClassifier::upload`] once, then
//! [`GpuClassifier::classify`] (certainty as `Vec<f32>`) or
//! [`GpuClassifier::classify_to_image`] (certainty image for the renderer)
//! per model; [`bench::bench_gpu`] times it against the CPU path.

pub mod bank;
pub mod bench;
pub mod classify;
pub mod context;
pub mod gpu_data;
pub mod memory;
pub mod path_choice;
pub mod pipeline;
pub mod pipeline_cache;
pub mod shaders;
mod volume_texture;

pub use classify::{
    CertaintyFormat, GpuCertainty, GpuCertaintyImage, GpuClassifier, GpuClassifyError,
    GpuClassifyOptions, GpuTiming, ShaderPath, WeightSource,
};
pub use context::{AdapterInfo, GpuContext, GpuError, GpuOptions, ValidationLog, ADAPTER_ENV};
pub use memory::{
    Buffer, Image3d, ImageState, Staging, TexelFormat, Timestamps, TransferTiming,
    DEFAULT_STAGING_BYTES,
};
pub use pipeline::{workgroup_count, BindingKind, ComputePipeline, Descriptor};
pub use pipeline_cache::{PipelineCacheLocation, PipelineCacheStats, PIPELINE_CACHE_ENV};
pub use shaders::Spirv;

// Ray casting (graphics pipeline, offscreen).
pub mod camera;
pub mod post_bounds;
pub mod progressive;
pub mod raycast;
pub use camera::{CameraError, OrbitCamera};
pub use post_bounds::BrickRanges;
pub use raycast::{
    Frame, FrameDiff, Material, Occupancy, RayCaster, RenderError, RenderSettings, Shading,
    SlicerPlanes,
};
pub use raycast::{FullBricks, PostBrickCounts, PostFetch, PostOccupancy};
pub use volume_texture::SharedVolume;
