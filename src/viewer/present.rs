//! Presentation: the window surface, the swapchain, frames in flight and the
//! egui draw (egui-ash-renderer) into our own render pass.
//!
//! Ownership and destruction order (see [`Presenter`]'s Drop): wait for the
//! device → egui renderer (its pipeline, buffers, textures) → swapchain
//! objects (framebuffers, views, per-image semaphores, swapchain) → frame
//! slots (fences, semaphores, command pools) → render pass, upload pool →
//! surface. The [`GpuContext`] (device, instance) outlives all of it through
//! the `Arc`.
//!
//! Synchronisation: [`FRAMES_IN_FLIGHT`] slots, each with a command pool, an
//! "image available" semaphore and an "in flight" fence; the "render
//! finished" semaphore is per swapchain image, since an image is re-acquired
//! only after its present completed (a per-slot semaphore could still be in
//! use by the presentation engine).

use std::sync::Arc;

use ash::vk;
use egui::TextureId;
use egui_ash_renderer::allocator::DefaultAllocator;
use egui_ash_renderer::{Options, RenderMode, Renderer};
use gpu_allocator::MemoryLocation;
use raw_window_handle::{RawDisplayHandle, RawWindowHandle};

use crate::gpu::memory::colour_range;
use crate::gpu::{Buffer, GpuContext, GpuError};

/// Frames the CPU may record ahead of the GPU.
pub const FRAMES_IN_FLIGHT: usize = 2;

#[derive(Debug, thiserror::Error)]
pub enum PresentError {
    #[error(transparent)]
    Gpu(#[from] GpuError),
    #[error("egui renderer: {0}")]
    Egui(#[from] egui_ash_renderer::RendererError),
    #[error("the GPU queue of {adapter} cannot present to this window")]
    NoPresentQueue { adapter: String },
    #[error("the window surface supports no 8-bit BGRA/RGBA format")]
    NoSurfaceFormat,
    #[error("the swapchain images cannot be copied from (needed for --screenshot) on {adapter}")]
    NoScreenshotSupport { adapter: String },
}

fn vk_fail(call: &'static str) -> impl Fn(vk::Result) -> PresentError {
    move |r| PresentError::Gpu(GpuError::from_vk(call, r))
}

/// An RGBA8 screenshot (straight alpha, opaque), rows top to bottom.
#[derive(Clone, Debug)]
pub struct Screenshot {
    pub width: u32,
    pub height: u32,
    pub rgba: Vec<u8>,
}

impl Screenshot {
    pub fn save_png(&self, path: &std::path::Path) -> Result<(), image::ImageError> {
        image::save_buffer_with_format(
            path,
            &self.rgba,
            self.width,
            self.height,
            image::ExtendedColorType::Rgba8,
            image::ImageFormat::Png,
        )
    }
}

struct FrameSlot {
    pool: vk::CommandPool,
    cmd: vk::CommandBuffer,
    image_available: vk::Semaphore,
    in_flight: vk::Fence,
    /// Number of the frame last submitted from this slot.
    frame: u64,
}

struct Swapchain {
    handle: vk::SwapchainKHR,
    extent: vk::Extent2D,
    views: Vec<vk::ImageView>,
    images: Vec<vk::Image>,
    framebuffers: Vec<vk::Framebuffer>,
    render_finished: Vec<vk::Semaphore>,
}

/// Where one [`Presenter::draw`] spent its time (the viewer's `--report`).
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct DrawStats {
    /// Applying egui's texture changes.
    pub upload_ms: f64,
    /// Texture deltas applied, and their RGBA8 bytes.
    pub uploads: usize,
    pub upload_bytes: usize,
    /// Waiting for the frame slot's fence and acquiring the swapchain image.
    pub wait_ms: f64,
    /// Recording the egui draw, submitting and presenting.
    pub submit_ms: f64,
    /// Of that, vkQueuePresentKHR (on lavapipe: waits for the frame to be
    /// rasterised, then copies it to the X server).
    pub present_ms: f64,
}

/// What one [`Presenter::draw`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Drawn {
    Presented,
    /// Minimised (zero-sized) or the swapchain was out of date: nothing shown.
    Skipped,
}

pub struct Presenter {
    ctx: Arc<GpuContext>,
    surface_fn: ash::khr::surface::Instance,
    surface: vk::SurfaceKHR,
    swapchain_fn: ash::khr::swapchain::Device,
    format: vk::SurfaceFormatKHR,
    render_pass: vk::RenderPass,
    upload_pool: vk::CommandPool,
    frames: Vec<FrameSlot>,
    swapchain: Option<Swapchain>,
    renderer: Option<Renderer<DefaultAllocator>>,
    frame_number: u64,
    /// Textures egui asked to free, with the frame after which they may go.
    pending_free: Vec<(u64, TextureId)>,
    rebuild: bool,
    screenshot_supported: bool,
    stats: DrawStats,
    /// What the render pass clears to (UNORM target: gamma-encoded, as egui
    /// colours are).
    clear_rgba: [f32; 4],
}

impl Presenter {
    /// Creates the surface for the window and everything needed to draw into
    /// it. `ctx` must come from [`GpuContext::new_with_presentation`].
    pub fn new(
        ctx: &Arc<GpuContext>,
        display: RawDisplayHandle,
        window: RawWindowHandle,
        size_px: [u32; 2],
    ) -> Result<Presenter, PresentError> {
        let surface_fn = ash::khr::surface::Instance::new(ctx.entry(), ctx.instance());
        // SAFETY: the handles come from a live winit window that the caller
        // keeps alive longer than the presenter (the viewer drops the
        // presenter before the window).
        let surface = unsafe {
            ash_window::create_surface(ctx.entry(), ctx.instance(), display, window, None)
        }
        .map_err(vk_fail("vkCreate*SurfaceKHR"))?;
        let mut presenter = Presenter {
            ctx: Arc::clone(ctx),
            surface_fn,
            surface,
            swapchain_fn: ash::khr::swapchain::Device::new(ctx.instance(), ctx.device()),
            format: vk::SurfaceFormatKHR::default(),
            render_pass: vk::RenderPass::null(),
            upload_pool: vk::CommandPool::null(),
            frames: Vec::new(),
            swapchain: None,
            renderer: None,
            frame_number: 0,
            pending_free: Vec::new(),
            rebuild: false,
            screenshot_supported: false,
            stats: DrawStats::default(),
            clear_rgba: [0.08, 0.08, 0.09, 1.0],
        };
        // From here on `presenter`'s Drop cleans up whatever exists.
        let can_present = unsafe {
            presenter.surface_fn.get_physical_device_surface_support(
                ctx.physical_device(),
                ctx.queue_family_index(),
                surface,
            )
        }
        .map_err(vk_fail("vkGetPhysicalDeviceSurfaceSupportKHR"))?;
        if !can_present {
            return Err(PresentError::NoPresentQueue {
                adapter: ctx.adapter().name.clone(),
            });
        }
        presenter.format = presenter.choose_format()?;
        presenter.create_render_pass()?;
        presenter.create_frames()?;
        let device = ctx.device();
        let pool_info = vk::CommandPoolCreateInfo::default()
            .queue_family_index(ctx.queue_family_index())
            .flags(vk::CommandPoolCreateFlags::TRANSIENT);
        presenter.upload_pool = unsafe { device.create_command_pool(&pool_info, None) }
            .map_err(vk_fail("vkCreateCommandPool"))?;
        ctx.set_name(presenter.upload_pool, "egui texture upload pool");
        presenter.renderer = Some(Renderer::with_default_allocator(
            ctx.instance(),
            ctx.physical_device(),
            device.clone(),
            RenderMode::RenderPass(presenter.render_pass),
            Options {
                in_flight_frames: FRAMES_IN_FLIGHT,
                enable_depth_test: false,
                enable_depth_write: false,
                // UNORM target: the renderer's shader does the sRGB encoding.
                srgb_framebuffer: false,
            },
        )?);
        presenter.create_swapchain(size_px)?;
        Ok(presenter)
    }

    pub fn extent(&self) -> Option<[u32; 2]> {
        self.swapchain
            .as_ref()
            .map(|s| [s.extent.width, s.extent.height])
    }

    /// Timings of the last [`Presenter::draw`].
    pub fn last_stats(&self) -> DrawStats {
        self.stats
    }

    /// The background of the next frames (the viewer clears to egui's
    /// panel colour and lets the panels skip their fills).
    pub fn set_clear_colour(&mut self, colour: egui::Color32) {
        self.clear_rgba = colour.to_normalized_gamma_f32();
    }

    /// Asks for a new swapchain before the next frame (window resized).
    pub fn request_rebuild(&mut self) {
        self.rebuild = true;
    }

    fn choose_format(&self) -> Result<vk::SurfaceFormatKHR, PresentError> {
        let formats = unsafe {
            self.surface_fn
                .get_physical_device_surface_formats(self.ctx.physical_device(), self.surface)
        }
        .map_err(vk_fail("vkGetPhysicalDeviceSurfaceFormatsKHR"))?;
        // UNORM: egui blends in gamma space and its shader encodes sRGB itself.
        [vk::Format::B8G8R8A8_UNORM, vk::Format::R8G8B8A8_UNORM]
            .iter()
            .find_map(|want| formats.iter().find(|f| f.format == *want).copied())
            .ok_or(PresentError::NoSurfaceFormat)
    }

    fn create_render_pass(&mut self) -> Result<(), PresentError> {
        let attachments = [vk::AttachmentDescription::default()
            .format(self.format.format)
            .samples(vk::SampleCountFlags::TYPE_1)
            .load_op(vk::AttachmentLoadOp::CLEAR)
            .store_op(vk::AttachmentStoreOp::STORE)
            .stencil_load_op(vk::AttachmentLoadOp::DONT_CARE)
            .stencil_store_op(vk::AttachmentStoreOp::DONT_CARE)
            .initial_layout(vk::ImageLayout::UNDEFINED)
            .final_layout(vk::ImageLayout::PRESENT_SRC_KHR)];
        let colour_refs = [vk::AttachmentReference {
            attachment: 0,
            layout: vk::ImageLayout::COLOR_ATTACHMENT_OPTIMAL,
        }];
        let subpasses = [vk::SubpassDescription::default()
            .pipeline_bind_point(vk::PipelineBindPoint::GRAPHICS)
            .color_attachments(&colour_refs)];
        // The acquire semaphore is waited at COLOR_ATTACHMENT_OUTPUT; the
        // layout transition must happen after it, hence this dependency.
        // Outgoing: a screenshot copy reads what the subpass wrote.
        let dependencies = [
            vk::SubpassDependency::default()
                .src_subpass(vk::SUBPASS_EXTERNAL)
                .dst_subpass(0)
                .src_stage_mask(vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT)
                .dst_stage_mask(vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT)
                .src_access_mask(vk::AccessFlags::empty())
                .dst_access_mask(vk::AccessFlags::COLOR_ATTACHMENT_WRITE),
            vk::SubpassDependency::default()
                .src_subpass(0)
                .dst_subpass(vk::SUBPASS_EXTERNAL)
                .src_stage_mask(vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT)
                .dst_stage_mask(vk::PipelineStageFlags::TRANSFER)
                .src_access_mask(vk::AccessFlags::COLOR_ATTACHMENT_WRITE)
                .dst_access_mask(vk::AccessFlags::TRANSFER_READ),
        ];
        let info = vk::RenderPassCreateInfo::default()
            .attachments(&attachments)
            .subpasses(&subpasses)
            .dependencies(&dependencies);
        self.render_pass = unsafe { self.ctx.device().create_render_pass(&info, None) }
            .map_err(vk_fail("vkCreateRenderPass"))?;
        self.ctx
            .set_name(self.render_pass, "viewer egui render pass");
        Ok(())
    }

    fn create_frames(&mut self) -> Result<(), PresentError> {
        let device = self.ctx.device();
        for i in 0..FRAMES_IN_FLIGHT {
            let pool_info = vk::CommandPoolCreateInfo::default()
                .queue_family_index(self.ctx.queue_family_index())
                .flags(vk::CommandPoolCreateFlags::TRANSIENT);
            let pool = unsafe { device.create_command_pool(&pool_info, None) }
                .map_err(vk_fail("vkCreateCommandPool"))?;
            // Stored at once so Drop frees it on a later failure.
            self.frames.push(FrameSlot {
                pool,
                cmd: vk::CommandBuffer::null(),
                image_available: vk::Semaphore::null(),
                in_flight: vk::Fence::null(),
                frame: 0,
            });
            let slot = self.frames.last_mut().expect("pushed above");
            let alloc = vk::CommandBufferAllocateInfo::default()
                .command_pool(pool)
                .level(vk::CommandBufferLevel::PRIMARY)
                .command_buffer_count(1);
            slot.cmd = unsafe { device.allocate_command_buffers(&alloc) }
                .map_err(vk_fail("vkAllocateCommandBuffers"))?[0];
            slot.image_available =
                unsafe { device.create_semaphore(&vk::SemaphoreCreateInfo::default(), None) }
                    .map_err(vk_fail("vkCreateSemaphore"))?;
            // Signalled: the first wait on a fresh slot returns at once.
            slot.in_flight = unsafe {
                device.create_fence(
                    &vk::FenceCreateInfo::default().flags(vk::FenceCreateFlags::SIGNALED),
                    None,
                )
            }
            .map_err(vk_fail("vkCreateFence"))?;
            let ctx = &self.ctx;
            ctx.set_name(pool, &format!("frame {i} command pool"));
            ctx.set_name(slot.cmd, &format!("frame {i} commands"));
            ctx.set_name(slot.image_available, &format!("frame {i} image available"));
            ctx.set_name(slot.in_flight, &format!("frame {i} in flight"));
        }
        Ok(())
    }

    /// Waits until no frame is in flight (swapchain rebuild, texture
    /// replacement, shutdown).
    fn wait_all_frames(&self) -> Result<(), PresentError> {
        let fences: Vec<_> = self.frames.iter().map(|f| f.in_flight).collect();
        if fences.is_empty() {
            return Ok(());
        }
        unsafe { self.ctx.device().wait_for_fences(&fences, true, u64::MAX) }
            .map_err(vk_fail("vkWaitForFences (frames in flight)"))
    }

    /// (Re)creates the swapchain for `size_px`; a zero size (minimised)
    /// leaves none until the window is restored.
    fn create_swapchain(&mut self, size_px: [u32; 2]) -> Result<(), PresentError> {
        self.wait_all_frames()?;
        // Presentation of the old images is a queue operation: wait for it too.
        self.ctx
            .with_queue(|queue| unsafe { self.ctx.device().queue_wait_idle(queue) })
            .map_err(vk_fail("vkQueueWaitIdle (swapchain rebuild)"))?;
        let caps = unsafe {
            self.surface_fn
                .get_physical_device_surface_capabilities(self.ctx.physical_device(), self.surface)
        }
        .map_err(vk_fail("vkGetPhysicalDeviceSurfaceCapabilitiesKHR"))?;
        let extent = if caps.current_extent.width != u32::MAX {
            caps.current_extent
        } else {
            vk::Extent2D {
                width: size_px[0].clamp(caps.min_image_extent.width, caps.max_image_extent.width),
                height: size_px[1]
                    .clamp(caps.min_image_extent.height, caps.max_image_extent.height),
            }
        };
        let old = self.swapchain.take();
        if extent.width == 0 || extent.height == 0 {
            if let Some(old) = old {
                self.destroy_swapchain(old);
            }
            self.rebuild = false;
            return Ok(());
        }
        let mut image_count = caps.min_image_count.max(FRAMES_IN_FLIGHT as u32 + 1);
        if caps.max_image_count > 0 {
            image_count = image_count.min(caps.max_image_count);
        }
        self.screenshot_supported = caps
            .supported_usage_flags
            .contains(vk::ImageUsageFlags::TRANSFER_SRC);
        let mut usage = vk::ImageUsageFlags::COLOR_ATTACHMENT;
        if self.screenshot_supported {
            usage |= vk::ImageUsageFlags::TRANSFER_SRC;
        }
        let composite = if caps
            .supported_composite_alpha
            .contains(vk::CompositeAlphaFlagsKHR::OPAQUE)
        {
            vk::CompositeAlphaFlagsKHR::OPAQUE
        } else {
            vk::CompositeAlphaFlagsKHR::INHERIT
        };
        let info = vk::SwapchainCreateInfoKHR::default()
            .surface(self.surface)
            .min_image_count(image_count)
            .image_format(self.format.format)
            .image_color_space(self.format.color_space)
            .image_extent(extent)
            .image_array_layers(1)
            .image_usage(usage)
            .image_sharing_mode(vk::SharingMode::EXCLUSIVE)
            .pre_transform(caps.current_transform)
            .composite_alpha(composite)
            // FIFO is always available and paces the loop to the display.
            .present_mode(vk::PresentModeKHR::FIFO)
            .clipped(true)
            .old_swapchain(old.as_ref().map_or(vk::SwapchainKHR::null(), |s| s.handle));
        let created = unsafe { self.swapchain_fn.create_swapchain(&info, None) };
        if let Some(old) = old {
            // Retired either way; nothing in flight uses it (waited above).
            self.destroy_swapchain(old);
        }
        let handle = created.map_err(vk_fail("vkCreateSwapchainKHR"))?;
        self.ctx.set_name(handle, "viewer swapchain");
        let mut swapchain = Swapchain {
            handle,
            extent,
            views: Vec::new(),
            images: Vec::new(),
            framebuffers: Vec::new(),
            render_finished: Vec::new(),
        };
        let built = self.fill_swapchain(&mut swapchain);
        self.swapchain = Some(swapchain);
        built?;
        self.rebuild = false;
        Ok(())
    }

    fn fill_swapchain(&self, swapchain: &mut Swapchain) -> Result<(), PresentError> {
        let device = self.ctx.device();
        swapchain.images = unsafe { self.swapchain_fn.get_swapchain_images(swapchain.handle) }
            .map_err(vk_fail("vkGetSwapchainImagesKHR"))?;
        for (i, &image) in swapchain.images.iter().enumerate() {
            self.ctx.set_name(image, &format!("swapchain image {i}"));
            let view_info = vk::ImageViewCreateInfo::default()
                .image(image)
                .view_type(vk::ImageViewType::TYPE_2D)
                .format(self.format.format)
                .subresource_range(colour_range());
            let view = unsafe { device.create_image_view(&view_info, None) }
                .map_err(vk_fail("vkCreateImageView"))?;
            swapchain.views.push(view);
            self.ctx.set_name(view, &format!("swapchain view {i}"));
            let attachments = [view];
            let fb_info = vk::FramebufferCreateInfo::default()
                .render_pass(self.render_pass)
                .attachments(&attachments)
                .width(swapchain.extent.width)
                .height(swapchain.extent.height)
                .layers(1);
            let fb = unsafe { device.create_framebuffer(&fb_info, None) }
                .map_err(vk_fail("vkCreateFramebuffer"))?;
            swapchain.framebuffers.push(fb);
            self.ctx.set_name(fb, &format!("swapchain framebuffer {i}"));
            let sem = unsafe { device.create_semaphore(&vk::SemaphoreCreateInfo::default(), None) }
                .map_err(vk_fail("vkCreateSemaphore"))?;
            swapchain.render_finished.push(sem);
            self.ctx
                .set_name(sem, &format!("swapchain image {i} render finished"));
        }
        Ok(())
    }

    fn destroy_swapchain(&self, swapchain: Swapchain) {
        let device = self.ctx.device();
        // SAFETY: callers waited for every frame and the queue first.
        unsafe {
            for fb in swapchain.framebuffers {
                device.destroy_framebuffer(fb, None);
            }
            for view in swapchain.views {
                device.destroy_image_view(view, None);
            }
            for sem in swapchain.render_finished {
                device.destroy_semaphore(sem, None);
            }
            self.swapchain_fn.destroy_swapchain(swapchain.handle, None);
        }
    }

    /// Applies egui's texture changes, draws `primitives` into the next
    /// swapchain image and presents it. With `screenshot`, also copies the
    /// image to the host and returns it (waits for this frame).
    pub fn draw(
        &mut self,
        size_px: [u32; 2],
        textures: &egui::TexturesDelta,
        primitives: &[egui::ClippedPrimitive],
        pixels_per_point: f32,
        screenshot: bool,
    ) -> Result<(Drawn, Option<Screenshot>), PresentError> {
        if screenshot && !self.screenshot_supported && self.swapchain.is_some() {
            return Err(PresentError::NoScreenshotSupport {
                adapter: self.ctx.adapter().name.clone(),
            });
        }
        self.stats = DrawStats::default();
        let upload_start = std::time::Instant::now();
        // egui expects its texture changes applied whether or not we draw.
        if !textures.set.is_empty() {
            // The renderer replaces or rewrites textures in place; none of
            // the frames in flight may still be sampling them.
            self.wait_all_frames()?;
            let renderer = self.renderer.as_mut().expect("renderer lives until Drop");
            let pool = self.upload_pool;
            // egui 0.36 batches several deltas per texture, in order.
            for (id, deltas) in &textures.set {
                for delta in deltas {
                    self.ctx
                        .with_queue(|queue| renderer.set_texture(queue, pool, *id, delta))?;
                    self.stats.uploads += 1;
                    self.stats.upload_bytes +=
                        delta.image.bytes_per_pixel() * delta.image.width() * delta.image.height();
                }
            }
        }
        self.stats.upload_ms = upload_start.elapsed().as_secs_f64() * 1e3;
        self.pending_free
            .extend(textures.free.iter().map(|id| (self.frame_number, *id)));

        let wanted = size_px;
        let current = self.extent();
        if self.rebuild || current.is_none() || current != Some(wanted) {
            if wanted[0] == 0 || wanted[1] == 0 {
                return Ok((Drawn::Skipped, None));
            }
            self.create_swapchain(wanted)?;
        }
        let Some(swapchain) = self.swapchain.as_ref() else {
            return Ok((Drawn::Skipped, None));
        };
        let (handle, extent) = (swapchain.handle, swapchain.extent);
        let slot_index = (self.frame_number % FRAMES_IN_FLIGHT as u64) as usize;
        let device = self.ctx.device().clone();
        let (fence, image_available, cmd, pool) = {
            let slot = &self.frames[slot_index];
            (slot.in_flight, slot.image_available, slot.cmd, slot.pool)
        };
        let wait_start = std::time::Instant::now();
        unsafe { device.wait_for_fences(&[fence], true, u64::MAX) }
            .map_err(vk_fail("vkWaitForFences (frame slot)"))?;
        // The frame last submitted from this slot is done, and with it every
        // earlier one on this queue: free what egui released back then.
        let done = self.frames[slot_index].frame;
        self.free_textures_up_to(done)?;

        let acquired = unsafe {
            self.swapchain_fn.acquire_next_image(
                handle,
                u64::MAX,
                image_available,
                vk::Fence::null(),
            )
        };
        let image_index = match acquired {
            Ok((index, suboptimal)) => {
                if suboptimal {
                    self.rebuild = true;
                }
                index as usize
            }
            Err(vk::Result::ERROR_OUT_OF_DATE_KHR) => {
                self.rebuild = true;
                return Ok((Drawn::Skipped, None));
            }
            Err(e) => return Err(vk_fail("vkAcquireNextImageKHR")(e)),
        };
        self.stats.wait_ms = wait_start.elapsed().as_secs_f64() * 1e3;
        let submit_start = std::time::Instant::now();
        let swapchain = self.swapchain.as_ref().expect("checked above");
        let framebuffer = swapchain.framebuffers[image_index];
        let image = swapchain.images[image_index];
        let render_finished = swapchain.render_finished[image_index];

        // Reset only now that a submission with this fence will follow.
        unsafe { device.reset_fences(&[fence]) }.map_err(vk_fail("vkResetFences"))?;
        unsafe { device.reset_command_pool(pool, vk::CommandPoolResetFlags::empty()) }
            .map_err(vk_fail("vkResetCommandPool"))?;
        let begin = vk::CommandBufferBeginInfo::default()
            .flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT);
        unsafe { device.begin_command_buffer(cmd, &begin) }
            .map_err(vk_fail("vkBeginCommandBuffer"))?;
        let clear = [vk::ClearValue {
            color: vk::ClearColorValue {
                float32: self.clear_rgba,
            },
        }];
        let rp_begin = vk::RenderPassBeginInfo::default()
            .render_pass(self.render_pass)
            .framebuffer(framebuffer)
            .render_area(vk::Rect2D {
                offset: vk::Offset2D::default(),
                extent,
            })
            .clear_values(&clear);
        unsafe { device.cmd_begin_render_pass(cmd, &rp_begin, vk::SubpassContents::INLINE) };
        let drawn = self
            .renderer
            .as_mut()
            .expect("renderer lives until Drop")
            .cmd_draw(cmd, extent, pixels_per_point, primitives);
        unsafe { device.cmd_end_render_pass(cmd) };
        let readback = if screenshot {
            Some(self.record_readback(cmd, image, extent)?)
        } else {
            None
        };
        unsafe { device.end_command_buffer(cmd) }.map_err(vk_fail("vkEndCommandBuffer"))?;

        let wait = [image_available];
        let stages = [vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT];
        let cmds = [cmd];
        let signal = [render_finished];
        let submit = vk::SubmitInfo::default()
            .wait_semaphores(&wait)
            .wait_dst_stage_mask(&stages)
            .command_buffers(&cmds)
            .signal_semaphores(&signal);
        let swapchains = [handle];
        let indices = [image_index as u32];
        let present = vk::PresentInfoKHR::default()
            .wait_semaphores(&signal)
            .swapchains(&swapchains)
            .image_indices(&indices);
        let swapchain_fn = &self.swapchain_fn;
        let (submitted, presented, present_ms) = self.ctx.with_queue(|queue| unsafe {
            let submitted = device.queue_submit(queue, &[submit], fence);
            let present_start = std::time::Instant::now();
            let presented = if submitted.is_ok() {
                swapchain_fn.queue_present(queue, &present)
            } else {
                Ok(false)
            };
            (
                submitted,
                presented,
                present_start.elapsed().as_secs_f64() * 1e3,
            )
        });
        self.stats.present_ms = present_ms;
        submitted.map_err(vk_fail("vkQueueSubmit (frame)"))?;
        self.frames[slot_index].frame = self.frame_number;
        self.frame_number += 1;
        self.stats.submit_ms = submit_start.elapsed().as_secs_f64() * 1e3;
        match presented {
            Ok(false) => {}
            Ok(true) | Err(vk::Result::ERROR_OUT_OF_DATE_KHR) => self.rebuild = true,
            Err(e) => return Err(vk_fail("vkQueuePresentKHR")(e)),
        }
        // Reported only now: the frame was submitted regardless, so the
        // fence and the acquire semaphore are consistent for the next frame.
        drawn?;
        let shot = match readback {
            Some(buffer) => {
                unsafe { device.wait_for_fences(&[fence], true, u64::MAX) }
                    .map_err(vk_fail("vkWaitForFences (screenshot)"))?;
                Some(self.screenshot_from(&buffer, extent))
            }
            None => None,
        };
        Ok((Drawn::Presented, shot))
    }

    fn free_textures_up_to(&mut self, done_frame: u64) -> Result<(), PresentError> {
        let renderer = self.renderer.as_mut().expect("renderer lives until Drop");
        let mut keep = Vec::new();
        for (frame, id) in self.pending_free.drain(..) {
            if frame <= done_frame {
                renderer.free_texture(id)?;
            } else {
                keep.push((frame, id));
            }
        }
        self.pending_free = keep;
        Ok(())
    }

    /// Copies the rendered image (in PRESENT_SRC layout after the render
    /// pass) into a host buffer and puts it back for presentation.
    fn record_readback(
        &self,
        cmd: vk::CommandBuffer,
        image: vk::Image,
        extent: vk::Extent2D,
    ) -> Result<Buffer, PresentError> {
        let device = self.ctx.device();
        let buffer = Buffer::new(
            &self.ctx,
            "screenshot readback",
            u64::from(extent.width) * u64::from(extent.height) * 4,
            vk::BufferUsageFlags::TRANSFER_DST,
            MemoryLocation::GpuToCpu,
        )?;
        let to_src = vk::ImageMemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::COLOR_ATTACHMENT_WRITE)
            .dst_access_mask(vk::AccessFlags::TRANSFER_READ)
            .old_layout(vk::ImageLayout::PRESENT_SRC_KHR)
            .new_layout(vk::ImageLayout::TRANSFER_SRC_OPTIMAL)
            .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .image(image)
            .subresource_range(colour_range());
        let region = vk::BufferImageCopy::default()
            .image_subresource(vk::ImageSubresourceLayers {
                aspect_mask: vk::ImageAspectFlags::COLOR,
                mip_level: 0,
                base_array_layer: 0,
                layer_count: 1,
            })
            .image_extent(vk::Extent3D {
                width: extent.width,
                height: extent.height,
                depth: 1,
            });
        let to_present = vk::ImageMemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::TRANSFER_READ)
            .dst_access_mask(vk::AccessFlags::empty())
            .old_layout(vk::ImageLayout::TRANSFER_SRC_OPTIMAL)
            .new_layout(vk::ImageLayout::PRESENT_SRC_KHR)
            .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .image(image)
            .subresource_range(colour_range());
        let to_host = vk::BufferMemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::TRANSFER_WRITE)
            .dst_access_mask(vk::AccessFlags::HOST_READ)
            .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .buffer(buffer.raw())
            .offset(0)
            .size(vk::WHOLE_SIZE);
        // SAFETY: cmd is recording; image and buffer outlive the submission
        // (the caller waits for the fence before dropping the buffer).
        unsafe {
            device.cmd_pipeline_barrier(
                cmd,
                vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT,
                vk::PipelineStageFlags::TRANSFER,
                vk::DependencyFlags::empty(),
                &[],
                &[],
                &[to_src],
            );
            device.cmd_copy_image_to_buffer(
                cmd,
                image,
                vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
                buffer.raw(),
                &[region],
            );
            device.cmd_pipeline_barrier(
                cmd,
                vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::BOTTOM_OF_PIPE | vk::PipelineStageFlags::HOST,
                vk::DependencyFlags::empty(),
                &[],
                &[to_host],
                &[to_present],
            );
        }
        Ok(buffer)
    }

    fn screenshot_from(&self, buffer: &Buffer, extent: vk::Extent2D) -> Screenshot {
        let bytes = buffer.mapped().map(<[u8]>::to_vec).unwrap_or_default();
        let mut rgba = bytes;
        if self.format.format == vk::Format::B8G8R8A8_UNORM {
            for p in rgba.chunks_exact_mut(4) {
                p.swap(0, 2);
            }
        }
        // The window is opaque: whatever alpha egui left is not what is seen.
        for p in rgba.chunks_exact_mut(4) {
            p[3] = 255;
        }
        Screenshot {
            width: extent.width,
            height: extent.height,
            rgba,
        }
    }
}

impl Drop for Presenter {
    fn drop(&mut self) {
        // Best effort: a lost device still lets us destroy the objects.
        let _ = self.wait_all_frames();
        let _ = self
            .ctx
            .with_queue(|queue| unsafe { self.ctx.device().queue_wait_idle(queue) });
        // The renderer's own Drop destroys its pipeline, buffers, textures.
        self.renderer = None;
        if let Some(swapchain) = self.swapchain.take() {
            self.destroy_swapchain(swapchain);
        }
        let device = self.ctx.device();
        // SAFETY: nothing is in flight (waited above); every handle below
        // was created by this presenter (null handles are ignored).
        unsafe {
            for slot in self.frames.drain(..) {
                device.destroy_fence(slot.in_flight, None);
                device.destroy_semaphore(slot.image_available, None);
                device.destroy_command_pool(slot.pool, None);
            }
            device.destroy_command_pool(self.upload_pool, None);
            device.destroy_render_pass(self.render_pass, None);
            self.surface_fn.destroy_surface(self.surface, None);
        }
    }
}
