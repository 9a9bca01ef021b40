//! Buffers, 3-D images, staged upload/readback and timestamp queries.
//!
//! Synchronisation model: every submission here is one-shot and waited on
//! with a fence, so host/device ordering is simple; device-side hazards
//! (transfer vs shader access, layout changes) are handled with classic
//! `vkCmdPipelineBarrier` barriers driven by the [`ImageState`] each
//! [`Image3d`] carries (its most recent layout, stage and access).

use std::sync::Arc;
use std::time::Instant;

use ash::vk;
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme};
use gpu_allocator::MemoryLocation;

use super::context::{vk_err, GpuContext, GpuError};

/// Default staging buffer size: large enough that a 256³ R16 volume goes up
/// in two slabs, small enough not to matter next to the volume itself.
pub const DEFAULT_STAGING_BYTES: u64 = 16 << 20;

// Resources are shared across threads together with the context.
const _: () = {
    const fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Buffer>();
    assert_send_sync::<Image3d>();
    assert_send_sync::<GpuContext>();
};

/// A Vulkan buffer with its memory. Freed on drop.
pub struct Buffer {
    ctx: Arc<GpuContext>,
    raw: vk::Buffer,
    allocation: Option<Allocation>,
    size_bytes: u64,
    name: String,
}

impl std::fmt::Debug for Buffer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Buffer")
            .field("name", &self.name)
            .field("size_bytes", &self.size_bytes)
            .finish_non_exhaustive()
    }
}

impl Buffer {
    /// Creates a buffer; `location` picks device-local (`GpuOnly`) or
    /// host-visible (`CpuToGpu`, `GpuToCpu`) memory.
    pub fn new(
        ctx: &Arc<GpuContext>,
        name: &str,
        size_bytes: u64,
        usage: vk::BufferUsageFlags,
        location: MemoryLocation,
    ) -> Result<Self, GpuError> {
        let device = ctx.device();
        let info = vk::BufferCreateInfo::default()
            .size(size_bytes.max(1))
            .usage(usage)
            .sharing_mode(vk::SharingMode::EXCLUSIVE);
        // SAFETY: valid create info; the buffer is destroyed in Drop.
        let raw = unsafe { device.create_buffer(&info, None) }.map_err(vk_err("vkCreateBuffer"))?;
        ctx.set_name(raw, name);
        let requirements = unsafe { device.get_buffer_memory_requirements(raw) };
        let allocation = ctx.allocate(&AllocationCreateDesc {
            name,
            requirements,
            location,
            linear: true,
            allocation_scheme: AllocationScheme::GpuAllocatorManaged,
        });
        let allocation = match allocation {
            Ok(allocation) => allocation,
            Err(e) => {
                unsafe { device.destroy_buffer(raw, None) };
                return Err(GpuError::from_allocation(name, e));
            }
        };
        // SAFETY: memory and offset come from an allocation for these requirements.
        if let Err(e) =
            unsafe { device.bind_buffer_memory(raw, allocation.memory(), allocation.offset()) }
        {
            let _ = ctx.allocator().free(allocation);
            unsafe { device.destroy_buffer(raw, None) };
            return Err(GpuError::from_vk("vkBindBufferMemory", e));
        }
        Ok(Buffer {
            ctx: Arc::clone(ctx),
            raw,
            allocation: Some(allocation),
            size_bytes,
            name: name.to_owned(),
        })
    }

    pub fn raw(&self) -> vk::Buffer {
        self.raw
    }

    pub fn size_bytes(&self) -> u64 {
        self.size_bytes
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The mapped bytes of a host-visible buffer (`None` if device-local).
    /// Host-visible memory from gpu-allocator is host-coherent, so no flush
    /// or invalidate is needed around these accesses.
    pub fn mapped(&self) -> Option<&[u8]> {
        let slice = self.allocation.as_ref()?.mapped_slice()?;
        slice.get(..usize::try_from(self.size_bytes).ok()?)
    }

    pub fn mapped_mut(&mut self) -> Option<&mut [u8]> {
        let size = usize::try_from(self.size_bytes).ok()?;
        self.allocation
            .as_mut()?
            .mapped_slice_mut()?
            .get_mut(..size)
    }

    /// Copies `data` into a host-visible buffer at `offset_bytes`.
    pub fn write(&mut self, offset_bytes: usize, data: &[u8]) -> Result<(), GpuError> {
        let name = self.name.clone();
        let size = self.size_bytes;
        let mapped = self.mapped_mut().ok_or_else(|| {
            GpuError::Internal(format!(
                "host write to buffer {name:?}, which is not host-visible"
            ))
        })?;
        let target = offset_bytes
            .checked_add(data.len())
            .and_then(|end| mapped.get_mut(offset_bytes..end))
            .ok_or_else(|| GpuError::SizeMismatch {
                what: format!(
                    "write of {} bytes at {offset_bytes} into buffer {name:?}",
                    data.len()
                ),
                expected: usize::try_from(size).unwrap_or(usize::MAX),
                actual: offset_bytes.saturating_add(data.len()),
            })?;
        target.copy_from_slice(data);
        Ok(())
    }
}

impl Drop for Buffer {
    fn drop(&mut self) {
        let (raw, allocation) = (self.raw, self.allocation.take());
        let name = std::mem::take(&mut self.name);
        // Destroyed once the submissions that may use it completed.
        self.ctx.defer_destroy(move |device, allocator| {
            // SAFETY: no submission in flight uses the buffer any more.
            unsafe { device.destroy_buffer(raw, None) };
            if let Some(allocation) = allocation {
                if let Err(e) = allocator.free(allocation) {
                    tracing::warn!("freeing buffer {name:?}: {e}");
                }
            }
        });
    }
}

/// Texel formats of the volume and certainty images.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TexelFormat {
    R8Unorm,
    R16Unorm,
    R32Float,
    Rgba8Unorm,
    /// Packed integers (the POST neighbourhood image of 8-bit volumes).
    Rg32Uint,
    /// Packed integers (the POST neighbourhood image of 16-bit volumes).
    Rgba32Uint,
    /// Four feature-bank features per texel (gpu::bank::BankFormat).
    Rgba16Float,
    Rgba16Unorm,
    Rgba32Float,
}

impl TexelFormat {
    pub fn vk(self) -> vk::Format {
        match self {
            TexelFormat::R8Unorm => vk::Format::R8_UNORM,
            TexelFormat::R16Unorm => vk::Format::R16_UNORM,
            TexelFormat::R32Float => vk::Format::R32_SFLOAT,
            TexelFormat::Rgba8Unorm => vk::Format::R8G8B8A8_UNORM,
            TexelFormat::Rg32Uint => vk::Format::R32G32_UINT,
            TexelFormat::Rgba32Uint => vk::Format::R32G32B32A32_UINT,
            TexelFormat::Rgba16Float => vk::Format::R16G16B16A16_SFLOAT,
            TexelFormat::Rgba16Unorm => vk::Format::R16G16B16A16_UNORM,
            TexelFormat::Rgba32Float => vk::Format::R32G32B32A32_SFLOAT,
        }
    }

    pub fn bytes_per_texel(self) -> usize {
        match self {
            TexelFormat::R8Unorm => 1,
            TexelFormat::R16Unorm => 2,
            TexelFormat::R32Float | TexelFormat::Rgba8Unorm => 4,
            TexelFormat::Rg32Uint | TexelFormat::Rgba16Float | TexelFormat::Rgba16Unorm => 8,
            TexelFormat::Rgba32Uint | TexelFormat::Rgba32Float => 16,
        }
    }
}

/// Most recent use of an image: the layout it is in and the stage/access that
/// touched it last (the source scope of the next barrier).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ImageState {
    pub layout: vk::ImageLayout,
    pub stage: vk::PipelineStageFlags,
    pub access: vk::AccessFlags,
}

impl ImageState {
    pub const UNDEFINED: ImageState = ImageState {
        layout: vk::ImageLayout::UNDEFINED,
        stage: vk::PipelineStageFlags::TOP_OF_PIPE,
        access: vk::AccessFlags::empty(),
    };
    /// Readable by any shader stage (sampled), e.g. after an upload.
    pub const SHADER_READ: ImageState = ImageState {
        layout: vk::ImageLayout::SHADER_READ_ONLY_OPTIMAL,
        stage: vk::PipelineStageFlags::ALL_COMMANDS,
        access: vk::AccessFlags::SHADER_READ,
    };
    /// Written as a storage image by a compute shader.
    pub const COMPUTE_WRITE: ImageState = ImageState {
        layout: vk::ImageLayout::GENERAL,
        stage: vk::PipelineStageFlags::COMPUTE_SHADER,
        access: vk::AccessFlags::SHADER_WRITE,
    };
    const TRANSFER_DST: ImageState = ImageState {
        layout: vk::ImageLayout::TRANSFER_DST_OPTIMAL,
        stage: vk::PipelineStageFlags::TRANSFER,
        access: vk::AccessFlags::TRANSFER_WRITE,
    };
    const TRANSFER_SRC: ImageState = ImageState {
        layout: vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
        stage: vk::PipelineStageFlags::TRANSFER,
        access: vk::AccessFlags::TRANSFER_READ,
    };
}

/// A 3-D image with one mip level and its view. Freed on drop.
pub struct Image3d {
    ctx: Arc<GpuContext>,
    raw: vk::Image,
    view: vk::ImageView,
    allocation: Option<Allocation>,
    format: TexelFormat,
    dims: [u32; 3],
    state: ImageState,
    name: String,
    /// Identifies the current contents (see [`Image3d::contents_version`]).
    version: u64,
}

/// Source of [`Image3d::contents_version`]s: unique across all images.
static NEXT_CONTENTS_VERSION: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);

fn next_contents_version() -> u64 {
    NEXT_CONTENTS_VERSION.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

impl std::fmt::Debug for Image3d {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Image3d")
            .field("name", &self.name)
            .field("format", &self.format)
            .field("dims", &self.dims)
            .finish_non_exhaustive()
    }
}

impl Image3d {
    /// Creates a device-local 3-D image of `dims` = `[x, y, z]` voxels.
    /// Transfer source and destination usage are always added (upload and
    /// readback); pass SAMPLED and/or STORAGE as needed.
    pub fn new(
        ctx: &Arc<GpuContext>,
        name: &str,
        format: TexelFormat,
        dims: [u32; 3],
        usage: vk::ImageUsageFlags,
    ) -> Result<Self, GpuError> {
        let max = ctx.adapter().max_image_dimension_3d;
        if dims.iter().any(|&d| d == 0 || d > max) {
            return Err(GpuError::LimitExceeded {
                what: format!("3-D image {name:?} of {}×{}×{}", dims[0], dims[1], dims[2]),
                detail: format!("every side must be in 1..={max} (max3DImageDimension)"),
            });
        }
        let usage = usage | vk::ImageUsageFlags::TRANSFER_DST | vk::ImageUsageFlags::TRANSFER_SRC;
        check_format(ctx, format, usage)?;
        let device = ctx.device();
        let info = vk::ImageCreateInfo::default()
            .image_type(vk::ImageType::TYPE_3D)
            .format(format.vk())
            .extent(vk::Extent3D {
                width: dims[0],
                height: dims[1],
                depth: dims[2],
            })
            .mip_levels(1)
            .array_layers(1)
            .samples(vk::SampleCountFlags::TYPE_1)
            .tiling(vk::ImageTiling::OPTIMAL)
            .usage(usage)
            .sharing_mode(vk::SharingMode::EXCLUSIVE)
            .initial_layout(vk::ImageLayout::UNDEFINED);
        // SAFETY: valid create info (format support checked above).
        let raw = unsafe { device.create_image(&info, None) }.map_err(vk_err("vkCreateImage"))?;
        ctx.set_name(raw, name);
        let requirements = unsafe { device.get_image_memory_requirements(raw) };
        let allocation = match ctx.allocate(&AllocationCreateDesc {
            name,
            requirements,
            location: MemoryLocation::GpuOnly,
            linear: false,
            allocation_scheme: AllocationScheme::GpuAllocatorManaged,
        }) {
            Ok(allocation) => allocation,
            Err(e) => {
                unsafe { device.destroy_image(raw, None) };
                return Err(GpuError::from_allocation(name, e));
            }
        };
        let bound =
            unsafe { device.bind_image_memory(raw, allocation.memory(), allocation.offset()) };
        let view = bound.and_then(|()| {
            let view_info = vk::ImageViewCreateInfo::default()
                .image(raw)
                .view_type(vk::ImageViewType::TYPE_3D)
                .format(format.vk())
                .subresource_range(colour_range());
            unsafe { device.create_image_view(&view_info, None) }
        });
        let view = match view {
            Ok(view) => view,
            Err(e) => {
                let _ = ctx.allocator().free(allocation);
                unsafe { device.destroy_image(raw, None) };
                return Err(GpuError::from_vk("vkBindImageMemory/vkCreateImageView", e));
            }
        };
        ctx.set_name(view, &format!("{name} view"));
        Ok(Image3d {
            ctx: Arc::clone(ctx),
            raw,
            view,
            allocation: Some(allocation),
            format,
            dims,
            state: ImageState::UNDEFINED,
            name: name.to_owned(),
            version: next_contents_version(),
        })
    }

    pub fn raw(&self) -> vk::Image {
        self.raw
    }

    pub fn view(&self) -> vk::ImageView {
        self.view
    }

    pub fn format(&self) -> TexelFormat {
        self.format
    }

    /// `[x, y, z]` size in voxels.
    pub fn dims(&self) -> [u32; 3] {
        self.dims
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn state(&self) -> ImageState {
        self.state
    }

    /// A number that changes whenever the image may have been written and
    /// is never shared by two images, so a cache derived from the contents
    /// (the ray caster's packed shading texture) can tell when to rebuild.
    /// Every write needs a transition (or [`Image3d::set_state`]) into a
    /// state with write access, which takes `&mut self`; each one bumps it.
    pub fn contents_version(&self) -> u64 {
        self.version
    }

    fn note_state(&mut self, state: ImageState) {
        let writes = vk::AccessFlags::SHADER_WRITE
            | vk::AccessFlags::TRANSFER_WRITE
            | vk::AccessFlags::MEMORY_WRITE
            | vk::AccessFlags::COLOR_ATTACHMENT_WRITE;
        if state.access.intersects(writes) {
            self.version = next_contents_version();
        }
        self.state = state;
    }

    /// Tightly packed size of the whole image in bytes (x fastest, then y, z).
    pub fn byte_len(&self) -> usize {
        self.dims.iter().map(|&d| d as usize).product::<usize>() * self.format.bytes_per_texel()
    }

    /// Records a barrier from the current state to `to` (layout transition
    /// plus memory dependency) and makes `to` the current state.
    pub fn cmd_transition(&mut self, cmd: vk::CommandBuffer, to: ImageState) {
        let barrier = vk::ImageMemoryBarrier::default()
            .src_access_mask(self.state.access)
            .dst_access_mask(to.access)
            .old_layout(self.state.layout)
            .new_layout(to.layout)
            .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .image(self.raw)
            .subresource_range(colour_range());
        // SAFETY: cmd is in the recording state (caller contract of
        // submit_one_shot) and the image belongs to this device.
        unsafe {
            self.ctx.device().cmd_pipeline_barrier(
                cmd,
                self.state.stage,
                to.stage,
                vk::DependencyFlags::empty(),
                &[],
                &[],
                &[barrier],
            )
        };
        self.note_state(to);
    }

    /// Declares that recorded commands left the image in `state` without a
    /// barrier of ours (e.g. a dispatch that wrote it as a storage image).
    pub fn set_state(&mut self, state: ImageState) {
        self.note_state(state);
    }
}

impl Drop for Image3d {
    fn drop(&mut self) {
        let (raw, view, allocation) = (self.raw, self.view, self.allocation.take());
        let name = std::mem::take(&mut self.name);
        // Destroyed once the submissions that may use it completed.
        self.ctx.defer_destroy(move |device, allocator| {
            // SAFETY: no submission in flight uses the image any more.
            unsafe {
                device.destroy_image_view(view, None);
                device.destroy_image(raw, None);
            }
            if let Some(allocation) = allocation {
                if let Err(e) = allocator.free(allocation) {
                    tracing::warn!("freeing image {name:?}: {e}");
                }
            }
        });
    }
}

/// The one mip level and array layer of a colour image (every image volpaint
/// makes).
pub(crate) fn colour_range() -> vk::ImageSubresourceRange {
    vk::ImageSubresourceRange {
        aspect_mask: vk::ImageAspectFlags::COLOR,
        base_mip_level: 0,
        level_count: 1,
        base_array_layer: 0,
        layer_count: 1,
    }
}

fn check_format(
    ctx: &GpuContext,
    format: TexelFormat,
    usage: vk::ImageUsageFlags,
) -> Result<(), GpuError> {
    // SAFETY: plain query on this instance's physical device.
    let props = unsafe {
        ctx.instance()
            .get_physical_device_format_properties(ctx.physical_device(), format.vk())
    };
    let have = props.optimal_tiling_features;
    let needed = [
        (
            vk::ImageUsageFlags::SAMPLED,
            vk::FormatFeatureFlags::SAMPLED_IMAGE,
            "sampled image",
        ),
        (
            vk::ImageUsageFlags::STORAGE,
            vk::FormatFeatureFlags::STORAGE_IMAGE,
            "storage image",
        ),
        (
            vk::ImageUsageFlags::TRANSFER_DST,
            vk::FormatFeatureFlags::TRANSFER_DST,
            "transfer destination",
        ),
        (
            vk::ImageUsageFlags::TRANSFER_SRC,
            vk::FormatFeatureFlags::TRANSFER_SRC,
            "transfer source",
        ),
    ];
    for (flag, feature, what) in needed {
        if usage.contains(flag) && !have.contains(feature) {
            return Err(GpuError::FormatUnsupported {
                format: format.vk(),
                usage: what.into(),
                adapter: ctx.adapter().name.clone(),
            });
        }
    }
    Ok(())
}

/// One rectangular piece of an image copy: whole rows of whole or partial
/// z-slices, small enough for the staging buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Slab {
    /// First row (y) and slice (z).
    y: u32,
    z: u32,
    rows: u32,
    slices: u32,
}

/// Splits a `dims` image into slabs of at most `staging_bytes` (at least one
/// row, so a staging buffer smaller than a row is treated as one row).
/// Whole slices when a slice fits, otherwise runs of rows within a slice.
fn plan_slabs(dims: [u32; 3], bytes_per_texel: usize, staging_bytes: u64) -> Vec<Slab> {
    let row_bytes = (dims[0] as u64) * bytes_per_texel as u64;
    let slice_bytes = row_bytes * dims[1] as u64;
    let mut slabs = Vec::new();
    if slice_bytes <= staging_bytes {
        let per_slab = u32::try_from(staging_bytes / slice_bytes).unwrap_or(u32::MAX);
        let mut z = 0;
        while z < dims[2] {
            let slices = per_slab.min(dims[2] - z);
            slabs.push(Slab {
                y: 0,
                z,
                rows: dims[1],
                slices,
            });
            z += slices;
        }
    } else {
        let per_slab = u32::try_from((staging_bytes / row_bytes).max(1)).unwrap_or(u32::MAX);
        for z in 0..dims[2] {
            let mut y = 0;
            while y < dims[1] {
                let rows = per_slab.min(dims[1] - y);
                slabs.push(Slab {
                    y,
                    z,
                    rows,
                    slices: 1,
                });
                y += rows;
            }
        }
    }
    slabs
}

/// A buffer ⇄ colour-image copy of `extent` texels at `offset`, mip 0,
/// layer 0, with tightly packed rows and slices in the buffer (offset 0).
pub(crate) fn tight_copy_region(offset: [i32; 3], extent: [u32; 3]) -> vk::BufferImageCopy {
    vk::BufferImageCopy {
        buffer_offset: 0,
        // 0 = tightly packed rows and slices.
        buffer_row_length: 0,
        buffer_image_height: 0,
        image_subresource: vk::ImageSubresourceLayers {
            aspect_mask: vk::ImageAspectFlags::COLOR,
            mip_level: 0,
            base_array_layer: 0,
            layer_count: 1,
        },
        image_offset: vk::Offset3D {
            x: offset[0],
            y: offset[1],
            z: offset[2],
        },
        image_extent: vk::Extent3D {
            width: extent[0],
            height: extent[1],
            depth: extent[2],
        },
    }
}

impl Slab {
    fn byte_range(&self, dims: [u32; 3], bytes_per_texel: usize) -> std::ops::Range<usize> {
        let row = dims[0] as usize * bytes_per_texel;
        let slice = row * dims[1] as usize;
        let start = self.z as usize * slice + self.y as usize * row;
        let len = row * self.rows as usize * self.slices as usize;
        start..start + len
    }

    fn copy_region(&self, dims: [u32; 3]) -> vk::BufferImageCopy {
        // Bounded by dims, which are ≤ max3DImageDimension (< 2³¹).
        tight_copy_region(
            [0, self.y as i32, self.z as i32],
            [dims[0], self.rows, self.slices],
        )
    }
}

/// How long one staged transfer took.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TransferTiming {
    /// Host wall time of the whole call: staging copies, submissions and
    /// fence waits.
    pub wall_s: f64,
    /// Device time of the transfer commands from GPU timestamps, summed over
    /// the slabs (each slab's command buffer is bracketed, so the host's work
    /// between slabs is not counted); `None` where the queue family has no
    /// timestamps (timestampValidBits = 0) and only `wall_s` is known.
    pub gpu_s: Option<f64>,
}

/// Brackets each slab's command buffer with two timestamps and sums the
/// durations. Does nothing where the queue has no timestamps.
struct SlabTimer {
    timestamps: Option<Timestamps>,
    gpu_s: f64,
}

impl SlabTimer {
    fn new(ctx: &Arc<GpuContext>, name: &str) -> Result<Self, GpuError> {
        Ok(SlabTimer {
            timestamps: Timestamps::new_if_supported(ctx, name, 2)?,
            gpu_s: 0.0,
        })
    }

    /// [`GpuContext::submit_one_shot`] with `record` between a TOP_OF_PIPE
    /// and a BOTTOM_OF_PIPE timestamp (the latter waits for all of it).
    fn submit(
        &mut self,
        ctx: &GpuContext,
        label: &str,
        record: impl FnOnce(vk::CommandBuffer),
    ) -> Result<(), GpuError> {
        let Some(t) = &self.timestamps else {
            return ctx.submit_one_shot(label, record);
        };
        ctx.submit_one_shot(label, |cmd| {
            // Queries must be reset before each reuse; host reset
            // (hostQueryReset) is not enabled, so reset in the command buffer.
            t.cmd_reset(cmd);
            t.cmd_write(cmd, vk::PipelineStageFlags::TOP_OF_PIPE, 0);
            record(cmd);
            t.cmd_write(cmd, vk::PipelineStageFlags::BOTTOM_OF_PIPE, 1);
        })?;
        // The fence has signalled, so the results are available at once.
        self.gpu_s += t.elapsed_s(0, 1)?;
        Ok(())
    }

    fn finish(self, start: Instant) -> TransferTiming {
        TransferTiming {
            wall_s: start.elapsed().as_secs_f64(),
            gpu_s: self.timestamps.map(|_| self.gpu_s),
        }
    }
}

/// Host-visible buffers through which data moves to and from device-local
/// resources, in pieces of at most `size_bytes`. Each piece is one waited-on
/// submission, so the staging memory can be reused right away.
pub struct Staging {
    ctx: Arc<GpuContext>,
    size_bytes: u64,
    upload: Option<Buffer>,
    readback: Option<Buffer>,
}

impl Staging {
    /// `size_bytes` bounds the staging memory; tests pass tiny sizes to force
    /// many slabs. Buffers are created on first use.
    pub fn new(ctx: &Arc<GpuContext>, size_bytes: u64) -> Self {
        Staging {
            ctx: Arc::clone(ctx),
            size_bytes: size_bytes.max(4),
            upload: None,
            readback: None,
        }
    }

    fn buffer(&mut self, upload: bool, min_bytes: u64) -> Result<&mut Buffer, GpuError> {
        let slot = if upload {
            &mut self.upload
        } else {
            &mut self.readback
        };
        let size = self.size_bytes.max(min_bytes);
        if slot.as_ref().is_none_or(|b| b.size_bytes() < size) {
            let (name, usage, location) = if upload {
                (
                    "staging upload",
                    vk::BufferUsageFlags::TRANSFER_SRC,
                    MemoryLocation::CpuToGpu,
                )
            } else {
                (
                    "staging readback",
                    vk::BufferUsageFlags::TRANSFER_DST,
                    MemoryLocation::GpuToCpu,
                )
            };
            *slot = Some(Buffer::new(&self.ctx, name, size, usage, location)?);
        }
        slot.as_mut()
            .ok_or_else(|| GpuError::Internal("staging buffer missing after creation".into()))
    }

    /// Uploads a whole image (`data` tightly packed, x fastest) and leaves it
    /// in [`ImageState::SHADER_READ`].
    pub fn upload_image_3d(&mut self, image: &mut Image3d, data: &[u8]) -> Result<(), GpuError> {
        self.upload_image_3d_timed(image, data).map(|_| ())
    }

    /// [`Staging::upload_image_3d`], timed on the host and with GPU timestamps.
    pub fn upload_image_3d_timed(
        &mut self,
        image: &mut Image3d,
        data: &[u8],
    ) -> Result<TransferTiming, GpuError> {
        let start = Instant::now();
        if data.len() != image.byte_len() {
            return Err(GpuError::SizeMismatch {
                what: format!("upload to image {:?}", image.name()),
                expected: image.byte_len(),
                actual: data.len(),
            });
        }
        let dims = image.dims();
        let texel = image.format().bytes_per_texel();
        let row_bytes = dims[0] as u64 * texel as u64;
        let ctx = Arc::clone(&self.ctx);
        let slabs = plan_slabs(dims, texel, self.size_bytes);
        let count = slabs.len();
        let mut timer = SlabTimer::new(&ctx, "upload timestamps")?;
        for (i, slab) in slabs.into_iter().enumerate() {
            let range = slab.byte_range(dims, texel);
            let staging = self.buffer(true, row_bytes)?;
            staging.write(0, &data[range])?;
            let staging_raw = staging.raw();
            let label = format!("upload {} slab {}/{}", image.name(), i + 1, count);
            timer.submit(&ctx, &label, |cmd| {
                // The first barrier changes the layout; later ones order the
                // slab copies after each other (write-after-write on the image).
                image.cmd_transition(cmd, ImageState::TRANSFER_DST);
                // SAFETY: region lies within both the staging buffer and the image.
                unsafe {
                    ctx.device().cmd_copy_buffer_to_image(
                        cmd,
                        staging_raw,
                        image.raw(),
                        vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                        &[slab.copy_region(dims)],
                    )
                };
                if i + 1 == count {
                    image.cmd_transition(cmd, ImageState::SHADER_READ);
                }
            })?;
        }
        Ok(timer.finish(start))
    }

    /// Reads a whole image back (tightly packed, x fastest). Afterwards the
    /// image is back in the layout it had (so descriptors stay valid), unless
    /// it had none yet (UNDEFINED), in which case it stays a transfer source.
    pub fn readback_image_3d(&mut self, image: &mut Image3d) -> Result<Vec<u8>, GpuError> {
        self.readback_image_3d_timed(image).map(|(bytes, _)| bytes)
    }

    /// [`Staging::readback_image_3d`], timed on the host and with GPU
    /// timestamps.
    pub fn readback_image_3d_timed(
        &mut self,
        image: &mut Image3d,
    ) -> Result<(Vec<u8>, TransferTiming), GpuError> {
        let start = Instant::now();
        let restore = image.state();
        let dims = image.dims();
        let texel = image.format().bytes_per_texel();
        let row_bytes = dims[0] as u64 * texel as u64;
        let mut out = vec![0u8; image.byte_len()];
        let ctx = Arc::clone(&self.ctx);
        let slabs = plan_slabs(dims, texel, self.size_bytes);
        let count = slabs.len();
        let mut timer = SlabTimer::new(&ctx, "readback timestamps")?;
        for (i, slab) in slabs.into_iter().enumerate() {
            let range = slab.byte_range(dims, texel);
            let staging = self.buffer(false, row_bytes)?;
            let staging_raw = staging.raw();
            let label = format!("readback {} slab {}/{}", image.name(), i + 1, count);
            timer.submit(&ctx, &label, |cmd| {
                image.cmd_transition(cmd, ImageState::TRANSFER_SRC);
                unsafe {
                    // SAFETY: region lies within both the image and the buffer.
                    ctx.device().cmd_copy_image_to_buffer(
                        cmd,
                        image.raw(),
                        vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
                        staging_raw,
                        &[slab.copy_region(dims)],
                    );
                    cmd_transfer_to_host(&ctx, cmd, staging_raw);
                }
                if i + 1 == count && restore.layout != vk::ImageLayout::UNDEFINED {
                    image.cmd_transition(cmd, restore);
                }
            })?;
            let staging = self.buffer(false, row_bytes)?;
            let mapped = staging.mapped().ok_or_else(|| {
                GpuError::Internal("readback staging buffer is not host-mapped".into())
            })?;
            out[range.clone()].copy_from_slice(&mapped[..range.len()]);
        }
        Ok((out, timer.finish(start)))
    }

    /// Uploads `data` into `dst` at `offset_bytes` and makes it readable by
    /// shaders (storage/uniform reads in any stage).
    pub fn upload_buffer(
        &mut self,
        dst: &Buffer,
        offset_bytes: u64,
        data: &[u8],
    ) -> Result<(), GpuError> {
        let end = offset_bytes.checked_add(data.len() as u64);
        if end.is_none_or(|end| end > dst.size_bytes()) {
            return Err(GpuError::SizeMismatch {
                what: format!(
                    "upload at offset {offset_bytes} into buffer {:?}",
                    dst.name()
                ),
                expected: usize::try_from(dst.size_bytes()).unwrap_or(usize::MAX),
                actual: data.len(),
            });
        }
        let ctx = Arc::clone(&self.ctx);
        let chunk = usize::try_from(self.size_bytes).unwrap_or(usize::MAX);
        let count = data.len().div_ceil(chunk);
        for (i, piece) in data.chunks(chunk).enumerate() {
            let staging = self.buffer(true, 0)?;
            staging.write(0, piece)?;
            let staging_raw = staging.raw();
            let region = vk::BufferCopy {
                src_offset: 0,
                dst_offset: offset_bytes + (i * chunk) as u64,
                size: piece.len() as u64,
            };
            let label = format!("upload {} chunk {}/{}", dst.name(), i + 1, count);
            ctx.submit_one_shot(&label, |cmd| unsafe {
                // SAFETY: the region was bounds-checked above.
                let device = ctx.device();
                // Earlier shader reads or chunk writes finish before this write.
                let before = vk::MemoryBarrier::default()
                    .src_access_mask(vk::AccessFlags::SHADER_READ | vk::AccessFlags::TRANSFER_WRITE)
                    .dst_access_mask(vk::AccessFlags::TRANSFER_WRITE);
                device.cmd_pipeline_barrier(
                    cmd,
                    vk::PipelineStageFlags::ALL_COMMANDS,
                    vk::PipelineStageFlags::TRANSFER,
                    vk::DependencyFlags::empty(),
                    &[before],
                    &[],
                    &[],
                );
                device.cmd_copy_buffer(cmd, staging_raw, dst.raw(), &[region]);
                let after = vk::MemoryBarrier::default()
                    .src_access_mask(vk::AccessFlags::TRANSFER_WRITE)
                    .dst_access_mask(vk::AccessFlags::SHADER_READ | vk::AccessFlags::UNIFORM_READ);
                device.cmd_pipeline_barrier(
                    cmd,
                    vk::PipelineStageFlags::TRANSFER,
                    vk::PipelineStageFlags::ALL_COMMANDS,
                    vk::DependencyFlags::empty(),
                    &[after],
                    &[],
                    &[],
                );
            })?;
        }
        Ok(())
    }

    /// Reads `len_bytes` of `src` from `offset_bytes`, after earlier shader
    /// writes to it (any stage) have finished.
    pub fn readback_buffer(
        &mut self,
        src: &Buffer,
        offset_bytes: u64,
        len_bytes: usize,
    ) -> Result<Vec<u8>, GpuError> {
        let end = offset_bytes.checked_add(len_bytes as u64);
        if end.is_none_or(|end| end > src.size_bytes()) {
            return Err(GpuError::SizeMismatch {
                what: format!(
                    "readback at offset {offset_bytes} from buffer {:?}",
                    src.name()
                ),
                expected: usize::try_from(src.size_bytes()).unwrap_or(usize::MAX),
                actual: len_bytes,
            });
        }
        let ctx = Arc::clone(&self.ctx);
        let chunk = usize::try_from(self.size_bytes).unwrap_or(usize::MAX);
        let mut out = vec![0u8; len_bytes];
        let count = len_bytes.div_ceil(chunk);
        for (i, piece) in out.chunks_mut(chunk).enumerate() {
            let staging_raw = self.buffer(false, 0)?.raw();
            let region = vk::BufferCopy {
                src_offset: offset_bytes + (i * chunk) as u64,
                dst_offset: 0,
                size: piece.len() as u64,
            };
            let label = format!("readback {} chunk {}/{}", src.name(), i + 1, count);
            ctx.submit_one_shot(&label, |cmd| unsafe {
                // SAFETY: the region was bounds-checked above.
                let device = ctx.device();
                let before = vk::MemoryBarrier::default()
                    .src_access_mask(
                        vk::AccessFlags::SHADER_WRITE | vk::AccessFlags::TRANSFER_WRITE,
                    )
                    .dst_access_mask(vk::AccessFlags::TRANSFER_READ);
                device.cmd_pipeline_barrier(
                    cmd,
                    vk::PipelineStageFlags::ALL_COMMANDS,
                    vk::PipelineStageFlags::TRANSFER,
                    vk::DependencyFlags::empty(),
                    &[before],
                    &[],
                    &[],
                );
                device.cmd_copy_buffer(cmd, src.raw(), staging_raw, &[region]);
                cmd_transfer_to_host(&ctx, cmd, staging_raw);
            })?;
            let mapped = self.buffer(false, 0)?.mapped().ok_or_else(|| {
                GpuError::Internal("readback staging buffer is not host-mapped".into())
            })?;
            piece.copy_from_slice(&mapped[..piece.len()]);
        }
        Ok(out)
    }
}

/// Makes transfer writes to `buffer` visible to host reads after the fence.
///
/// # Safety
/// `cmd` must be recording and `buffer` belong to `ctx`'s device.
pub(crate) unsafe fn cmd_transfer_to_host(
    ctx: &GpuContext,
    cmd: vk::CommandBuffer,
    buffer: vk::Buffer,
) {
    let barrier = vk::BufferMemoryBarrier::default()
        .src_access_mask(vk::AccessFlags::TRANSFER_WRITE)
        .dst_access_mask(vk::AccessFlags::HOST_READ)
        .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
        .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
        .buffer(buffer)
        .offset(0)
        .size(vk::WHOLE_SIZE);
    unsafe {
        ctx.device().cmd_pipeline_barrier(
            cmd,
            vk::PipelineStageFlags::TRANSFER,
            vk::PipelineStageFlags::HOST,
            vk::DependencyFlags::empty(),
            &[],
            &[barrier],
            &[],
        )
    };
}

/// A pool of timestamp queries for timing GPU work.
pub struct Timestamps {
    ctx: Arc<GpuContext>,
    pool: vk::QueryPool,
    count: u32,
}

impl Timestamps {
    /// Creates `count` timestamp slots. Fails when the queue family has no
    /// timestamp support (timestampValidBits = 0).
    pub fn new(ctx: &Arc<GpuContext>, name: &str, count: u32) -> Result<Self, GpuError> {
        if ctx.adapter().timestamp_valid_bits == 0 {
            return Err(GpuError::TimestampsUnsupported {
                adapter: ctx.adapter().name.clone(),
            });
        }
        let info = vk::QueryPoolCreateInfo::default()
            .query_type(vk::QueryType::TIMESTAMP)
            .query_count(count.max(1));
        // SAFETY: valid create info.
        let pool = unsafe { ctx.device().create_query_pool(&info, None) }
            .map_err(vk_err("vkCreateQueryPool"))?;
        ctx.set_name(pool, name);
        Ok(Timestamps {
            ctx: Arc::clone(ctx),
            pool,
            count: count.max(1),
        })
    }

    /// [`Timestamps::new`], or `None` where the queue family has no
    /// timestamps (callers then fall back to host timing).
    pub fn new_if_supported(
        ctx: &Arc<GpuContext>,
        name: &str,
        count: u32,
    ) -> Result<Option<Self>, GpuError> {
        match Timestamps::new(ctx, name, count) {
            Ok(t) => Ok(Some(t)),
            Err(GpuError::TimestampsUnsupported { .. }) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// Resets all slots; record before the first `cmd_write` in a submission.
    pub fn cmd_reset(&self, cmd: vk::CommandBuffer) {
        // SAFETY: cmd is recording; the range is the whole pool.
        unsafe {
            self.ctx
                .device()
                .cmd_reset_query_pool(cmd, self.pool, 0, self.count)
        };
    }

    /// Writes slot `index` once all earlier work reaches `stage`.
    pub fn cmd_write(&self, cmd: vk::CommandBuffer, stage: vk::PipelineStageFlags, index: u32) {
        debug_assert!(index < self.count, "timestamp slot out of range");
        // SAFETY: cmd is recording; index < count (clamped for release builds).
        unsafe {
            self.ctx
                .device()
                .cmd_write_timestamp(cmd, stage, self.pool, index.min(self.count - 1))
        };
    }

    /// Reads all slots (after the submission completed), in nanoseconds
    /// since an arbitrary origin; differences between slots are durations.
    pub fn read_ns(&self) -> Result<Vec<f64>, GpuError> {
        let mut ticks = vec![0u64; self.count as usize];
        // SAFETY: the buffer matches count 64-bit results.
        unsafe {
            self.ctx.device().get_query_pool_results(
                self.pool,
                0,
                &mut ticks,
                vk::QueryResultFlags::TYPE_64 | vk::QueryResultFlags::WAIT,
            )
        }
        .map_err(vk_err("vkGetQueryPoolResults"))?;
        let mask = self.valid_mask();
        let period = f64::from(self.ctx.adapter().timestamp_period_ns);
        Ok(ticks.iter().map(|t| (t & mask) as f64 * period).collect())
    }

    /// Seconds from slot `from` to slot `to` (after the submission that
    /// wrote both completed). Wraps modulo the valid bits, so a counter that
    /// overflowed in between still gives the right duration.
    pub fn elapsed_s(&self, from: u32, to: u32) -> Result<f64, GpuError> {
        let mut ticks = vec![0u64; self.count as usize];
        // SAFETY: the buffer matches count 64-bit results.
        unsafe {
            self.ctx.device().get_query_pool_results(
                self.pool,
                0,
                &mut ticks,
                vk::QueryResultFlags::TYPE_64 | vk::QueryResultFlags::WAIT,
            )
        }
        .map_err(vk_err("vkGetQueryPoolResults"))?;
        let tick = |i: u32| ticks[i.min(self.count - 1) as usize];
        let delta = tick(to).wrapping_sub(tick(from)) & self.valid_mask();
        Ok(delta as f64 * f64::from(self.ctx.adapter().timestamp_period_ns) * 1e-9)
    }

    fn valid_mask(&self) -> u64 {
        let bits = self.ctx.adapter().timestamp_valid_bits;
        if bits >= 64 {
            u64::MAX
        } else {
            (1u64 << bits) - 1
        }
    }
}

impl Drop for Timestamps {
    fn drop(&mut self) {
        let pool = self.pool;
        // SAFETY (in the closure): no submission in flight uses the pool.
        self.ctx
            .defer_destroy(move |device, _| unsafe { device.destroy_query_pool(pool, None) });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every byte of the image is covered exactly once, in order.
    fn assert_tiles(dims: [u32; 3], texel: usize, staging: u64) {
        let slabs = plan_slabs(dims, texel, staging);
        let mut next = 0;
        for slab in &slabs {
            let range = slab.byte_range(dims, texel);
            assert_eq!(range.start, next, "{dims:?} staging {staging}");
            assert!(range.len() as u64 <= staging.max(dims[0] as u64 * texel as u64));
            next = range.end;
        }
        assert_eq!(
            next,
            dims.iter().map(|&d| d as usize).product::<usize>() * texel
        );
    }

    #[test]
    fn slabs_tile_the_image() {
        assert_tiles([181, 217, 3], 4, 1000); // rows within slices
        assert_tiles([181, 217, 3], 2, 181 * 217 * 2 * 2); // two slices at a time
        assert_tiles([1, 1, 37], 1, 5); // 5 slices per slab, last partial
        assert_tiles([64, 3, 2], 4, 1); // smaller than a row: one row each
        assert_tiles([7, 5, 3], 1, 1 << 20); // everything in one slab
        assert_eq!(plan_slabs([7, 5, 3], 1, 1 << 20).len(), 1);
        assert_eq!(plan_slabs([1, 1, 37], 1, 5).len(), 8);
    }
}
