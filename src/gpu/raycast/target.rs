//! One frame on the GPU: the colour target and readback of a frame slot,
//! recording and submitting the draw, and reading a finished frame back.

use super::*;

impl Target {
    pub(super) fn new(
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

/// Descriptors of one frame's set, at most: the POST bank layout (volume,
/// three uniform blocks or two and a storage buffer, four images before the
/// bank's, the bank images) or the PRE layout (one certainty image per
/// material, the grid, the normals), whichever is larger.
pub(super) const FRAME_DESCRIPTORS: DescriptorBudget = DescriptorBudget {
    sets: 1,
    combined_image_samplers: (POST_BANK_BINDING_0 + MAX_BANK_IMAGES + MAX_MATERIALS) as u32,
    uniform_buffers: 3,
    storage_buffers: 1,
};

impl PendingFrame {
    /// The submission that draws the frame.
    pub fn submission(&self) -> SubmissionId {
        self.ticket.submission
    }
}

impl RayCaster {
    /// The PRE and POST tail: the pipeline of `shader` for these bindings,
    /// push constants and specialization (cached), the frame's set from
    /// slot `slot`'s pool, and the draw submitted ([`submit_draw`]).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn submit_frame(
        &mut self,
        slot: usize,
        shader: &'static Spirv,
        bindings: &[Binding],
        push: &[u8],
        specialization: Vec<u32>,
        settings: &RenderSettings,
        sampled: &mut [&mut Image3d],
    ) -> Result<FrameTicket, RenderError> {
        let key = PipelineKey {
            shader: shader.name,
            bindings: bindings.iter().map(Binding::descriptor_type).collect(),
            push_constant_bytes: push.len() as u32,
            specialization,
        };
        let pipeline = pipeline_for(
            &self.ctx,
            self.render_pass,
            &mut self.pipelines,
            &mut self.builder,
            key,
            shader,
            self.pipeline_wait,
        )?
        .ok_or(RenderError::PipelineBuilding {
            shader: shader.name,
        })?;
        let pool = self.frames.slot_mut(slot).pool;
        let set = pipeline.create_set(pool, self.sampler, bindings)?;
        submit_draw(
            &self.ctx,
            self.render_pass,
            &mut self.frames,
            slot,
            pipeline,
            set,
            push,
            settings,
            sampled,
        )
    }
}

/// Records the draw and the readback into frame slot `slot` (its target
/// (re)made for the frame size) and submits them without waiting.
#[allow(clippy::too_many_arguments)]
pub(super) fn submit_draw(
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
        let region = crate::gpu::memory::tight_copy_region([0; 3], [width, height, 1]);
        // SAFETY: the render pass left the image in TRANSFER_SRC_OPTIMAL
        // (its final layout, ordered by the outgoing dependency); the
        // readback buffer belongs to this device.
        unsafe {
            device.cmd_copy_image_to_buffer(
                cmd,
                target.image,
                vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
                target.readback.raw(),
                &[region],
            );
            crate::gpu::memory::cmd_transfer_to_host(ctx, cmd, target.readback.raw());
        }
    })?;
    Ok(frames.submitted(slot, submission))
}

impl RayCaster {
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
