//! Per-frame resources, reused frame after frame: a host-visible arena for
//! the frame's uniform and storage blocks, a descriptor pool for its sets,
//! timestamps, and the frame's output (the ray caster's colour target and
//! readback). A slot is reused once the frame it held has been finished,
//! which means its submission completed, so nothing in flight is
//! overwritten; up to [`MAX_FRAMES_IN_FLIGHT`] frames may be pending at once.

use std::sync::Arc;

use ash::vk;
use gpu_allocator::MemoryLocation;

use super::context::{vk_err, GpuContext, GpuError};
use super::memory::{Buffer, Timestamps};
use super::submission::SubmissionId;

/// Frames that may be submitted and not yet finished. Past it, the oldest
/// pending frame's slot is taken (finishing that frame then fails).
pub const MAX_FRAMES_IN_FLIGHT: usize = 3;

/// Offsets of blocks in the arena: Vulkan caps both
/// minUniformBufferOffsetAlignment and minStorageBufferOffsetAlignment at
/// 256 bytes, so 256 suits every device.
const BLOCK_ALIGNMENT: u64 = 256;

/// Descriptors one frame's sets may use, per type.
#[derive(Clone, Copy, Debug)]
pub(crate) struct DescriptorBudget {
    pub(crate) sets: u32,
    pub(crate) combined_image_samplers: u32,
    pub(crate) uniform_buffers: u32,
    pub(crate) storage_buffers: u32,
}

/// A block of a frame's arena, bound as a uniform or storage buffer.
#[derive(Clone, Copy, Debug)]
pub(crate) struct BufferRange {
    pub(crate) buffer: vk::Buffer,
    pub(crate) offset: u64,
    pub(crate) range: u64,
}

pub(crate) struct FrameSlot<T> {
    /// The frame's output, kept between frames (e.g. a render target of
    /// the last size).
    pub(crate) output: Option<T>,
    pub(crate) timestamps: Option<Timestamps>,
    pub(crate) pool: vk::DescriptorPool,
    arena: Option<Buffer>,
    /// The submission of the frame this slot holds, until it is finished.
    pending: Option<SubmissionId>,
    /// Counts the slot's frames, so a stale [`FrameTicket`] is refused.
    generation: u64,
}

/// Which slot and frame a submitted frame occupies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct FrameTicket {
    pub(crate) slot: usize,
    pub(crate) generation: u64,
    pub(crate) submission: SubmissionId,
}

/// The ring of frame slots of one renderer.
pub(crate) struct FrameSlots<T> {
    ctx: Arc<GpuContext>,
    name: &'static str,
    budget: DescriptorBudget,
    timestamp_slots: u32,
    slots: Vec<FrameSlot<T>>,
    /// Submission order of the pending slots (oldest first).
    order: Vec<usize>,
}

impl<T> FrameSlots<T> {
    pub(crate) fn new(
        ctx: &Arc<GpuContext>,
        name: &'static str,
        budget: DescriptorBudget,
        timestamp_slots: u32,
    ) -> FrameSlots<T> {
        FrameSlots {
            ctx: Arc::clone(ctx),
            name,
            budget,
            timestamp_slots,
            slots: Vec::new(),
            order: Vec::new(),
        }
    }

    /// A slot for the next frame, its descriptor pool reset: a finished
    /// one, a new one while fewer than [`MAX_FRAMES_IN_FLIGHT`] exist, or
    /// else the oldest pending one (after its submission completed).
    pub(crate) fn acquire(&mut self) -> Result<usize, GpuError> {
        let index = match self.slots.iter().position(|s| s.pending.is_none()) {
            Some(free) => free,
            None if self.slots.len() < MAX_FRAMES_IN_FLIGHT => {
                let slot = self.new_slot()?;
                self.slots.push(slot);
                self.slots.len() - 1
            }
            None => {
                let oldest = self.order.first().copied().unwrap_or(0);
                tracing::debug!(
                    "{}: {MAX_FRAMES_IN_FLIGHT} frames pending, reusing the oldest's slot",
                    self.name
                );
                if let Some(id) = self.slots[oldest].pending.take() {
                    self.ctx.wait(self.name, id)?;
                }
                self.order.retain(|&s| s != oldest);
                oldest
            }
        };
        let slot = &mut self.slots[index];
        slot.generation += 1;
        // SAFETY: the slot's last frame completed (finished, or waited on
        // above), so no set from this pool is in use.
        unsafe {
            self.ctx
                .device()
                .reset_descriptor_pool(slot.pool, vk::DescriptorPoolResetFlags::empty())
        }
        .map_err(vk_err("vkResetDescriptorPool"))?;
        Ok(index)
    }

    fn new_slot(&self) -> Result<FrameSlot<T>, GpuError> {
        let b = self.budget;
        let sizes: Vec<_> = [
            (
                vk::DescriptorType::COMBINED_IMAGE_SAMPLER,
                b.combined_image_samplers,
            ),
            (vk::DescriptorType::UNIFORM_BUFFER, b.uniform_buffers),
            (vk::DescriptorType::STORAGE_BUFFER, b.storage_buffers),
        ]
        .into_iter()
        .filter(|&(_, n)| n > 0)
        .map(|(ty, n)| vk::DescriptorPoolSize {
            ty,
            descriptor_count: n,
        })
        .collect();
        let info = vk::DescriptorPoolCreateInfo::default()
            .max_sets(b.sets.max(1))
            .pool_sizes(&sizes);
        // SAFETY: valid create info; destroyed (deferred) in Drop.
        let pool = unsafe { self.ctx.device().create_descriptor_pool(&info, None) }
            .map_err(vk_err("vkCreateDescriptorPool"))?;
        let index = self.slots.len();
        self.ctx
            .set_name(pool, &format!("{} frame {index} descriptors", self.name));
        let mut slot = FrameSlot {
            output: None,
            timestamps: None,
            pool,
            arena: None,
            pending: None,
            generation: 0,
        };
        slot.timestamps = Timestamps::new_if_supported(
            &self.ctx,
            &format!("{} frame {index} timestamps", self.name),
            self.timestamp_slots,
        )?;
        Ok(slot)
    }

    pub(crate) fn slot_mut(&mut self, index: usize) -> &mut FrameSlot<T> {
        &mut self.slots[index]
    }

    /// Writes `blocks` into slot `index`'s arena (grown when too small) and
    /// returns where each lies. All of a frame's blocks in one call: growing
    /// replaces the arena, which earlier ranges of the frame would still name.
    pub(crate) fn upload(
        &mut self,
        index: usize,
        blocks: &[&[u8]],
    ) -> Result<Vec<BufferRange>, GpuError> {
        let mut offsets = Vec::with_capacity(blocks.len());
        let mut end = 0u64;
        for block in blocks {
            offsets.push(end);
            end = (end + block.len() as u64).next_multiple_of(BLOCK_ALIGNMENT);
        }
        let slot = &mut self.slots[index];
        if slot.arena.as_ref().is_none_or(|a| a.size_bytes() < end) {
            // Doubling keeps regrowth rare when blocks vary (SVM sizes).
            let capacity = end.max(slot.arena.as_ref().map_or(0, |a| 2 * a.size_bytes()));
            slot.arena = None;
            slot.arena = Some(Buffer::new(
                &self.ctx,
                &format!("{} frame {index} arena", self.name),
                capacity.max(BLOCK_ALIGNMENT),
                vk::BufferUsageFlags::UNIFORM_BUFFER | vk::BufferUsageFlags::STORAGE_BUFFER,
                MemoryLocation::CpuToGpu,
            )?);
        }
        let arena = slot
            .arena
            .as_mut()
            .ok_or_else(|| GpuError::Internal("frame arena missing after creation".into()))?;
        for (block, &offset) in blocks.iter().zip(&offsets) {
            // Host-coherent memory: visible to the next submission.
            arena.write(offset as usize, block)?;
        }
        let buffer = arena.raw();
        Ok(blocks
            .iter()
            .zip(offsets)
            .map(|(block, offset)| BufferRange {
                buffer,
                offset,
                range: (block.len() as u64).max(4),
            })
            .collect())
    }

    /// Marks slot `index` as holding the frame of `submission`.
    pub(crate) fn submitted(&mut self, index: usize, submission: SubmissionId) -> FrameTicket {
        let slot = &mut self.slots[index];
        slot.pending = Some(submission);
        self.order.retain(|&s| s != index);
        self.order.push(index);
        FrameTicket {
            slot: index,
            generation: slot.generation,
            submission,
        }
    }

    /// Waits for the ticket's frame and frees its slot for reuse; the slot
    /// stays readable until the next `acquire`. Fails for a ticket whose
    /// slot was taken by a newer frame.
    pub(crate) fn finish(&mut self, ticket: FrameTicket) -> Result<&mut FrameSlot<T>, GpuError> {
        let current = self.slots.get(ticket.slot).is_some_and(|s| {
            s.generation == ticket.generation && s.pending == Some(ticket.submission)
        });
        if !current {
            return Err(GpuError::Internal(format!(
                "{}: this frame was finished already, or its slot was reused (more than {MAX_FRAMES_IN_FLIGHT} frames in flight)",
                self.name
            )));
        }
        self.ctx.wait(self.name, ticket.submission)?;
        self.order.retain(|&s| s != ticket.slot);
        let slot = &mut self.slots[ticket.slot];
        slot.pending = None;
        Ok(slot)
    }

    /// Drops every slot's output (e.g. render targets when the caster goes).
    pub(crate) fn clear_outputs(&mut self) {
        for slot in &mut self.slots {
            slot.output = None;
        }
    }
}

impl<T> Drop for FrameSlots<T> {
    fn drop(&mut self) {
        for slot in &mut self.slots {
            let pool = slot.pool;
            // SAFETY (in the closure): runs after every submission issued by
            // now, the last that can use the pool's sets.
            self.ctx.defer_destroy(move |device, _| unsafe {
                device.destroy_descriptor_pool(pool, None)
            });
        }
    }
}
