//! The ray-casting graphics pipelines, their descriptor bindings and the
//! pipeline cache of the caster.

use std::sync::{Condvar, Mutex};

use super::*;
use crate::gpu::context::lock_ignoring_poison;

impl Drop for RayPipeline {
    fn drop(&mut self) {
        // Destroyed after the submissions in flight now.
        crate::gpu::pipeline::destroy_pipeline_objects(
            &self.ctx,
            vk::DescriptorPool::null(),
            self.pipeline,
            self.layout,
            self.set_layout,
        );
    }
}

impl RayPipeline {
    pub(super) fn new(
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
        p.set_layout = crate::gpu::pipeline::create_set_layout(
            ctx,
            bindings,
            vk::ShaderStageFlags::VERTEX | vk::ShaderStageFlags::FRAGMENT,
        )?;
        p.layout = crate::gpu::pipeline::create_pipeline_layout(
            ctx,
            p.set_layout,
            stage,
            push_constant_bytes,
        )?;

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
        let entries = crate::gpu::pipeline::specialization_entries(specialization.len());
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

    fn for_key(
        ctx: &Arc<GpuContext>,
        render_pass: vk::RenderPass,
        key: &PipelineKey,
        fragment: &Spirv,
    ) -> Result<RayPipeline, GpuError> {
        RayPipeline::new(
            ctx,
            render_pass,
            fragment,
            &key.bindings,
            key.push_constant_bytes,
            &key.specialization,
        )
    }

    /// Allocates a set from a frame slot's `pool` and writes `resources`
    /// (binding order).
    pub(super) fn create_set(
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

impl Binding {
    pub(super) fn descriptor_type(&self) -> vk::DescriptorType {
        match self {
            Binding::Sampled(_) | Binding::SampledNearest(_) => {
                vk::DescriptorType::COMBINED_IMAGE_SAMPLER
            }
            Binding::Uniform(_) => vk::DescriptorType::UNIFORM_BUFFER,
            Binding::Storage(_) => vk::DescriptorType::STORAGE_BUFFER,
        }
    }
}

/// What makes two ray-casting pipelines interchangeable.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub(super) struct PipelineKey {
    pub(super) shader: &'static str,
    pub(super) bindings: Vec<vk::DescriptorType>,
    pub(super) push_constant_bytes: u32,
    pub(super) specialization: Vec<u32>,
}

/// Pipelines kept per [`RayCaster`], least recently used evicted past
/// [`RAY_PIPELINES`]: lavapipe compiles a pipeline for seconds, so an
/// orbiting viewer must never rebuild one per frame, and toggling
/// PRE/POST/compare or a material must not throw away the others.
pub(super) type RayPipelines = crate::gpu::pipeline::LruMap<PipelineKey, RayPipeline>;

pub(super) const RAY_PIPELINES: usize = 16;

/// Whether a render may wait for a pipeline that is not built yet.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PipelineWait {
    /// Build it now (or wait for its background build): the render draws.
    #[default]
    Build,
    /// Queue it on the caster's builder thread and fail the render with
    /// [`RenderError::PipelineBuilding`] at once, so that an interactive
    /// caller draws with a pipeline it has (a POST pipeline takes seconds
    /// to build on lavapipe; see BENCHMARKS.md "Compare while orbiting").
    Background,
}

/// The cached pipeline for `key`: `Ok(None)` when `wait` is
/// [`PipelineWait::Background`] and it is being built there.
pub(super) fn pipeline_for<'a>(
    ctx: &Arc<GpuContext>,
    render_pass: vk::RenderPass,
    cache: &'a mut RayPipelines,
    builder: &mut PipelineBuilder,
    key: PipelineKey,
    fragment: &'static Spirv,
    wait: PipelineWait,
) -> Result<Option<&'a mut RayPipeline>, GpuError> {
    builder.collect(cache);
    if cache.get_mut(&key).is_none() {
        let waited = match wait {
            PipelineWait::Background if builder.queue(ctx, render_pass, &key, fragment) => {
                return Ok(None)
            }
            _ => builder.wait_for(&key, cache),
        };
        // Evicted pipelines are destroyed after the submissions in flight.
        if !waited {
            let pipeline = RayPipeline::for_key(ctx, render_pass, &key, fragment)?;
            return Ok(Some(cache.insert(key, pipeline)));
        }
    }
    Ok(cache.get_mut(&key))
}

/// A thread of the caster's own that builds the pipelines queued by
/// [`PipelineWait::Background`] renders, one at a time (creating a pipeline
/// needs no queue and is thread-safe on a device; the driver's pipeline
/// cache is internally synchronised). Dropped, it skips what is still
/// queued and joins the thread after the build in progress, before the
/// caster destroys the render pass the builds name.
#[derive(Default)]
pub(super) struct PipelineBuilder {
    shared: Arc<BuilderShared>,
    thread: Option<std::thread::JoinHandle<()>>,
}

#[derive(Default)]
struct BuilderShared {
    state: Mutex<BuilderState>,
    /// Signalled when a job is queued or on shutdown (the thread waits).
    queued: Condvar,
    /// Signalled when a build finished (renders that wait for it).
    built: Condvar,
}

#[derive(Default)]
struct BuilderState {
    jobs: std::collections::VecDeque<(PipelineKey, &'static Spirv)>,
    /// Queued or building, not yet collected.
    pending: Vec<PipelineKey>,
    done: Vec<(PipelineKey, Result<RayPipeline, GpuError>)>,
    /// Failed in the background: a render that needs one builds it itself
    /// and so reports the error.
    failed: Vec<PipelineKey>,
    shutdown: bool,
}

impl PipelineBuilder {
    /// Moves finished builds into `cache`.
    fn collect(&mut self, cache: &mut RayPipelines) {
        let done = std::mem::take(&mut lock_ignoring_poison(&self.shared.state).done);
        for (key, built) in done {
            match built {
                Ok(pipeline) => {
                    cache.insert(key, pipeline);
                }
                Err(e) => {
                    tracing::warn!("background build of {:?} failed: {e}", key.shader);
                    lock_ignoring_poison(&self.shared.state).failed.push(key);
                }
            }
        }
    }

    /// Queues `key` unless it failed before; true when it is (or already
    /// was) pending.
    fn queue(
        &mut self,
        ctx: &Arc<GpuContext>,
        render_pass: vk::RenderPass,
        key: &PipelineKey,
        fragment: &'static Spirv,
    ) -> bool {
        let mut state = lock_ignoring_poison(&self.shared.state);
        if state.failed.contains(key) {
            return false;
        }
        if !state.pending.contains(key) {
            if self.thread.is_none() {
                let shared = Arc::clone(&self.shared);
                let ctx = Arc::clone(ctx);
                match std::thread::Builder::new()
                    .name("volpaint pipelines".into())
                    .spawn(move || build_queued(&shared, &ctx, render_pass))
                {
                    Ok(thread) => self.thread = Some(thread),
                    Err(e) => {
                        tracing::warn!("no pipeline builder thread ({e}); building in place");
                        return false;
                    }
                }
            }
            state.pending.push(key.clone());
            state.jobs.push_back((key.clone(), fragment));
            self.shared.queued.notify_all();
        }
        true
    }

    /// Waits for `key`'s background build when one is pending and moves
    /// it into `cache`; false when there was none (or it failed).
    fn wait_for(&mut self, key: &PipelineKey, cache: &mut RayPipelines) -> bool {
        let mut state = lock_ignoring_poison(&self.shared.state);
        if !state.pending.contains(key) {
            return false;
        }
        while state.pending.contains(key) {
            state = match self.shared.built.wait(state) {
                Ok(s) => s,
                Err(poisoned) => poisoned.into_inner(),
            };
        }
        drop(state);
        self.collect(cache);
        cache.get_mut(key).is_some()
    }

    /// Pipelines queued or building now.
    pub(super) fn pending(&self) -> usize {
        lock_ignoring_poison(&self.shared.state).pending.len()
    }
}

impl Drop for PipelineBuilder {
    fn drop(&mut self) {
        {
            let mut state = lock_ignoring_poison(&self.shared.state);
            state.shutdown = true;
            state.jobs.clear();
            self.shared.queued.notify_all();
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
        // Built but never collected: destroyed (deferred) with the state.
        lock_ignoring_poison(&self.shared.state).done.clear();
    }
}

fn build_queued(shared: &BuilderShared, ctx: &Arc<GpuContext>, render_pass: vk::RenderPass) {
    // Runs at the priority of the thread that spawned it (Linux threads
    // inherit the nice value): the viewer's 3-D worker, lowered, so a
    // build never takes a core from the UI thread.
    let mut state = lock_ignoring_poison(&shared.state);
    loop {
        if state.shutdown {
            return;
        }
        let Some((key, fragment)) = state.jobs.pop_front() else {
            state = match shared.queued.wait(state) {
                Ok(s) => s,
                Err(poisoned) => poisoned.into_inner(),
            };
            continue;
        };
        drop(state);
        let built = RayPipeline::for_key(ctx, render_pass, &key, fragment);
        state = lock_ignoring_poison(&shared.state);
        state.pending.retain(|k| *k != key);
        state.done.push((key, built));
        shared.built.notify_all();
    }
}

/// Checks that the next binding pushed onto `bindings` (built in binding
/// order) gets the number `binding` names (`gpu::bindings`, shared with the
/// shaders).
pub(super) fn at_binding(bindings: &[Binding], binding: u32) -> Result<(), GpuError> {
    if bindings.len() == binding as usize {
        Ok(())
    } else {
        Err(GpuError::Internal(format!(
            "ray-casting binding list out of step: next is {}, expected {binding}",
            bindings.len()
        )))
    }
}
