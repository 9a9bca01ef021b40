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
//! # Lifetimes: the rule
//!
//! - Every submission gets a [`SubmissionId`] and signals the context's
//!   timeline semaphore with it ([`submission`]). [`GpuContext::submit`]
//!   returns at once; [`GpuContext::wait`] blocks holding no lock, so other
//!   threads record and submit meanwhile (the queue lock covers recording
//!   and `vkQueueSubmit` only). [`GpuContext::submit_one_shot`] is both.
//! - Each resource (buffer, image, query pool, descriptor pool, pipeline,
//!   render target) has one owner. Its drop never destroys a handle that a
//!   submission in flight may use: the handles go to the context and are
//!   destroyed once every submission issued by then has completed (at once
//!   when none is in flight). Owners therefore never wait before dropping.
//! - Per-frame resources are reused, not made per frame ([`frames`]): a
//!   frame slot holds the frame's uniform/storage arena, descriptor pool,
//!   timestamps and output, and is taken again only after its frame was
//!   finished. The ray caster keeps up to [`frames::MAX_FRAMES_IN_FLIGHT`]
//!   frames pending ([`RayCaster::submit_pre`], [`RayCaster::finish`]).
//! - Host access to a resource's memory (a readback) happens after waiting
//!   for the submission that wrote it; GPU-side order between submissions
//!   comes from queue order plus the barriers each recording makes (image
//!   states tracked in [`Image3d`]). Synchronisation validation checks this
//!   in every test.
//! - Building a pipeline needs no queue: the ray caster may build one on a
//!   thread of its own ([`raycast::PipelineWait::Background`]) while its
//!   owner records and submits. That thread is joined before the caster
//!   destroys the render pass its builds name.
//! - The context is dropped last (every resource holds an `Arc` to it): it
//!   waits for the device, runs the deferred destructions, then frees the
//!   allocator and the device.
//!
//! Whole-volume preclassification: [`GpuClassifier::upload`] once, then
//! [`GpuClassifier::classify`] (certainty as `Vec<f32>`) or
//! [`GpuClassifier::classify_to_image`] (certainty image for the renderer)
//! per model; [`bench::bench_gpu`] times it against the CPU path.

pub mod bank;
pub mod bench;
pub mod bindings;
pub mod classify;
pub mod context;
pub mod frames;
pub mod gpu_data;
mod gpu_model;
pub mod memory;
pub mod path_choice;
pub mod pipeline;
pub mod pipeline_cache;
pub mod shaders;
pub mod submission;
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
pub use submission::{SemaphoreWait, SubmissionId};

// Ray casting (graphics pipeline, offscreen).
pub mod camera;
pub mod post_bounds;
pub mod progressive;
pub mod raycast;
pub use camera::{CameraError, OrbitCamera};
pub use post_bounds::BrickRanges;
pub use raycast::{
    Frame, FrameDiff, Material, Occupancy, PendingFrame, RayCaster, RenderError, RenderSettings,
    Shading, SlicerPlanes,
};
pub use raycast::{FullBricks, PipelineWait, PostBrickCounts, PostFetch, PostOccupancy};
pub use volume_texture::SharedVolume;
