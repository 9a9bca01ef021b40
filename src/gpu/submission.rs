//! Submissions and the lifetime of what they use.
//!
//! Every submission to the context's queue gets the next [`SubmissionId`]
//! and signals the context's timeline semaphore with that value when it
//! completes, so "is submission N done" is one counter read and waiting
//! needs no lock: the queue lock is held while recording and submitting,
//! never while waiting.
//!
//! A resource (buffer, image, query pool, descriptor pool, pipeline) that
//! drops hands its handles to the context (`Submissions::defer`): they are destroyed
//! once every submission handed out by then has completed, which includes
//! one being recorded at that moment. Nothing is destroyed while in flight,
//! and a resource needs no record of which submission used it last.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;

use ash::vk;
use gpu_allocator::vulkan::Allocator;

use super::context::{lock_ignoring_poison, vk_err, GpuError};

/// The number a submission signals on the context's timeline semaphore.
/// Ordered: a later submission has a larger id and completes no earlier.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct SubmissionId(u64);

impl SubmissionId {
    pub fn value(self) -> u64 {
        self.0
    }
}

/// A semaphore wait before a submission's commands run (another queue's or
/// the host's signal).
#[derive(Clone, Copy, Debug)]
pub struct SemaphoreWait {
    pub semaphore: vk::Semaphore,
    /// Timeline value to wait for (ignored for binary semaphores).
    pub value: u64,
    pub stage: vk::PipelineStageFlags,
}

/// Destroys handles once the submissions that may use them are done.
type Garbage = Box<dyn FnOnce(&ash::Device, &mut Allocator) + Send>;

/// Queue, command pool and the command buffers still in flight: all need
/// external synchronisation, so they share one lock.
struct Recording {
    queue: vk::Queue,
    pool: vk::CommandPool,
    in_flight: VecDeque<(u64, vk::CommandBuffer)>,
    /// Completed command buffers, reset and recorded again by the next
    /// submissions (the pool allows resetting single buffers).
    spare: Vec<vk::CommandBuffer>,
}

/// Spare command buffers kept; more completed at once are freed.
const SPARE_COMMAND_BUFFERS: usize = 8;

pub(crate) struct Submissions {
    recording: Mutex<Recording>,
    timeline: vk::Semaphore,
    /// The last id handed out (0: none yet).
    issued: AtomicU64,
    /// Every id up to this one has completed.
    completed: AtomicU64,
    /// A submit failed after its id was handed out: the timeline may never
    /// reach it, so waits report the failure instead of blocking forever.
    broken: AtomicBool,
    garbage: Mutex<VecDeque<(u64, Garbage)>>,
}

impl Submissions {
    pub(crate) fn new(
        device: &ash::Device,
        queue: vk::Queue,
        pool: vk::CommandPool,
    ) -> Result<Submissions, GpuError> {
        let mut timeline_info = vk::SemaphoreTypeCreateInfo::default()
            .semaphore_type(vk::SemaphoreType::TIMELINE)
            .initial_value(0);
        let info = vk::SemaphoreCreateInfo::default().push_next(&mut timeline_info);
        // SAFETY: valid create info; timelineSemaphore is enabled on the device.
        let timeline = unsafe { device.create_semaphore(&info, None) }
            .map_err(vk_err("vkCreateSemaphore (timeline)"))?;
        Ok(Submissions {
            recording: Mutex::new(Recording {
                queue,
                pool,
                in_flight: VecDeque::new(),
                spare: Vec::new(),
            }),
            timeline,
            issued: AtomicU64::new(0),
            completed: AtomicU64::new(0),
            broken: AtomicBool::new(false),
            garbage: Mutex::default(),
        })
    }

    pub(crate) fn timeline(&self) -> vk::Semaphore {
        self.timeline
    }

    /// Records commands with `record` into a fresh command buffer and
    /// submits them after `waits`; returns at once.
    pub(crate) fn submit<R>(
        &self,
        device: &ash::Device,
        allocator: &Mutex<Allocator>,
        label: &str,
        waits: &[SemaphoreWait],
        name: impl Fn(vk::CommandBuffer),
        record: impl FnOnce(vk::CommandBuffer) -> R,
    ) -> Result<(R, SubmissionId), GpuError> {
        self.poll(device);
        let mut recording = lock_ignoring_poison(&self.recording);
        let completed = self.completed.load(Ordering::Acquire);
        while let Some(&(id, cmd)) = recording.in_flight.front() {
            if id > completed {
                break;
            }
            recording.in_flight.pop_front();
            if recording.spare.len() < SPARE_COMMAND_BUFFERS {
                recording.spare.push(cmd);
            } else {
                // SAFETY: its submission completed; the pool is locked.
                unsafe { device.free_command_buffers(recording.pool, &[cmd]) };
            }
        }
        let cmd = match recording.spare.pop() {
            // vkBeginCommandBuffer below resets it (the pool has
            // RESET_COMMAND_BUFFER).
            Some(cmd) => cmd,
            None => {
                let alloc_info = vk::CommandBufferAllocateInfo::default()
                    .command_pool(recording.pool)
                    .level(vk::CommandBufferLevel::PRIMARY)
                    .command_buffer_count(1);
                // SAFETY: the pool belongs to this device and is locked.
                unsafe { device.allocate_command_buffers(&alloc_info) }
                    .map_err(vk_err("vkAllocateCommandBuffers"))?[0]
            }
        };
        name(cmd);
        // From here on, anything dropped waits for this submission too.
        let id = self.issued.fetch_add(1, Ordering::AcqRel) + 1;
        let begin = vk::CommandBufferBeginInfo::default()
            .flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT);
        // SAFETY: cmd is freshly allocated from the locked pool.
        let recorded = unsafe { device.begin_command_buffer(cmd, &begin) }
            .map_err(vk_err("vkBeginCommandBuffer"))
            .map(|()| record(cmd))
            .and_then(|value| {
                unsafe { device.end_command_buffer(cmd) }
                    .map_err(vk_err("vkEndCommandBuffer"))
                    .map(|()| value)
            });
        let signal_values = [id];
        let signals = [self.timeline];
        let wait_semaphores: Vec<_> = waits.iter().map(|w| w.semaphore).collect();
        let wait_values: Vec<_> = waits.iter().map(|w| w.value).collect();
        let wait_stages: Vec<_> = waits.iter().map(|w| w.stage).collect();
        let mut timeline_info = vk::TimelineSemaphoreSubmitInfo::default()
            .wait_semaphore_values(&wait_values)
            .signal_semaphore_values(&signal_values);
        let cmds = [cmd];
        // A recording that failed still signals its id (no commands), so
        // the timeline stays gap-free.
        let submitted_cmds: &[vk::CommandBuffer] = if recorded.is_ok() { &cmds } else { &[] };
        let submit = vk::SubmitInfo::default()
            .wait_semaphores(&wait_semaphores)
            .wait_dst_stage_mask(&wait_stages)
            .command_buffers(submitted_cmds)
            .signal_semaphores(&signals)
            .push_next(&mut timeline_info);
        // SAFETY: the queue is externally synchronised by the lock; every
        // array outlives the call.
        let submitted =
            unsafe { device.queue_submit(recording.queue, &[submit], vk::Fence::null()) };
        recording.in_flight.push_back((id, cmd));
        drop(recording);
        if let Err(e) = submitted {
            self.broken.store(true, Ordering::Release);
            // Best effort: nothing of ours may still run once we report.
            let queue = lock_ignoring_poison(&self.recording).queue;
            let _ = unsafe { device.queue_wait_idle(queue) };
            self.collect(device, allocator);
            return Err(GpuError::from_vk(&format!("vkQueueSubmit ({label})"), e));
        }
        let value = recorded?;
        Ok((value, SubmissionId(id)))
    }

    /// Reads the timeline: what has completed by now.
    fn poll(&self, device: &ash::Device) -> u64 {
        // SAFETY: the semaphore belongs to this device.
        match unsafe { device.get_semaphore_counter_value(self.timeline) } {
            Ok(value) => self.completed.fetch_max(value, Ordering::AcqRel).max(value),
            Err(_) => self.completed.load(Ordering::Acquire),
        }
    }

    pub(crate) fn is_done(&self, device: &ash::Device, id: SubmissionId) -> bool {
        self.completed.load(Ordering::Acquire) >= id.0 || self.poll(device) >= id.0
    }

    /// Blocks until `id` has completed, holding no lock; then destroys what
    /// waited for it.
    pub(crate) fn wait(
        &self,
        device: &ash::Device,
        allocator: &Mutex<Allocator>,
        label: &str,
        id: SubmissionId,
    ) -> Result<(), GpuError> {
        if self.completed.load(Ordering::Acquire) < id.0 {
            if self.broken.load(Ordering::Acquire) && self.poll(device) < id.0 {
                return Err(GpuError::DeviceLost {
                    during: format!("{label} (an earlier submission failed)"),
                });
            }
            let semaphores = [self.timeline];
            let values = [id.0];
            let info = vk::SemaphoreWaitInfo::default()
                .semaphores(&semaphores)
                .values(&values);
            // SAFETY: the semaphore belongs to this device.
            unsafe { device.wait_semaphores(&info, u64::MAX) }
                .map_err(|e| GpuError::from_vk(&format!("vkWaitSemaphores ({label})"), e))?;
            self.completed.fetch_max(id.0, Ordering::AcqRel);
        }
        self.collect(device, allocator);
        Ok(())
    }

    /// Blocks until everything submitted so far has completed.
    pub(crate) fn wait_all(
        &self,
        device: &ash::Device,
        allocator: &Mutex<Allocator>,
    ) -> Result<(), GpuError> {
        let last = SubmissionId(self.issued.load(Ordering::Acquire));
        self.wait(device, allocator, "waiting for all submissions", last)
    }

    /// Runs `destroy` once every submission issued so far has completed:
    /// at once when none is in flight.
    pub(crate) fn defer(
        &self,
        device: &ash::Device,
        allocator: &Mutex<Allocator>,
        destroy: Garbage,
    ) {
        let after = self.issued.load(Ordering::Acquire);
        if self.completed.load(Ordering::Acquire) >= after || self.poll(device) >= after {
            destroy(device, &mut lock_ignoring_poison(allocator));
            return;
        }
        lock_ignoring_poison(&self.garbage).push_back((after, destroy));
    }

    /// Destroys what no submission in flight can use any more.
    pub(crate) fn collect(&self, device: &ash::Device, allocator: &Mutex<Allocator>) {
        let completed = self.poll(device);
        let ready: Vec<Garbage> = {
            let mut garbage = lock_ignoring_poison(&self.garbage);
            let mut ready = Vec::new();
            // Pushed in issue order, so the ready ones lead.
            while garbage
                .front()
                .is_some_and(|(after, _)| *after <= completed)
            {
                if let Some((_, destroy)) = garbage.pop_front() {
                    ready.push(destroy);
                }
            }
            ready
        };
        if !ready.is_empty() {
            let mut allocator = lock_ignoring_poison(allocator);
            for destroy in ready {
                destroy(device, &mut allocator);
            }
        }
    }

    /// Resources waiting for submissions in flight.
    pub(crate) fn deferred_count(&self) -> usize {
        lock_ignoring_poison(&self.garbage).len()
    }

    /// Runs `f` with the queue under the queue lock (callers that submit
    /// or present themselves).
    pub(crate) fn with_queue<R>(&self, f: impl FnOnce(vk::Queue) -> R) -> R {
        f(lock_ignoring_poison(&self.recording).queue)
    }

    /// Frees everything; the device must be idle.
    ///
    /// # Safety
    /// No submission may be in flight and no other thread may use `self`.
    pub(crate) unsafe fn destroy(&self, device: &ash::Device, allocator: &Mutex<Allocator>) {
        self.completed.store(u64::MAX, Ordering::Release);
        let garbage: Vec<Garbage> = lock_ignoring_poison(&self.garbage)
            .drain(..)
            .map(|(_, destroy)| destroy)
            .collect();
        {
            let mut allocator = lock_ignoring_poison(allocator);
            for destroy in garbage {
                destroy(device, &mut allocator);
            }
        }
        let mut recording = lock_ignoring_poison(&self.recording);
        let mut cmds: Vec<_> = recording.in_flight.drain(..).map(|(_, cmd)| cmd).collect();
        cmds.append(&mut recording.spare);
        unsafe {
            if !cmds.is_empty() {
                device.free_command_buffers(recording.pool, &cmds);
            }
            device.destroy_command_pool(recording.pool, None);
            device.destroy_semaphore(self.timeline, None);
        }
    }
}
