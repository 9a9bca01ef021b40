//! Compute pipelines: shader module, descriptor set layout, push-constant
//! range, pipeline, and a small descriptor pool for its sets.

use std::sync::{Arc, Weak};

use ash::vk;

use super::context::{vk_err, GpuContext, GpuError};
use super::memory::{Buffer, Image3d};
use super::shaders::Spirv;

/// What one binding of set 0 holds (binding numbers are the slice indices).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum BindingKind {
    /// `sampler3D`, read in SHADER_READ_ONLY_OPTIMAL with the context's
    /// nearest clamp-to-edge sampler.
    SampledImage,
    /// `image3D`, accessed in GENERAL layout.
    StorageImage,
    StorageBuffer,
    UniformBuffer,
}

impl BindingKind {
    fn descriptor_type(self) -> vk::DescriptorType {
        match self {
            BindingKind::SampledImage => vk::DescriptorType::COMBINED_IMAGE_SAMPLER,
            BindingKind::StorageImage => vk::DescriptorType::STORAGE_IMAGE,
            BindingKind::StorageBuffer => vk::DescriptorType::STORAGE_BUFFER,
            BindingKind::UniformBuffer => vk::DescriptorType::UNIFORM_BUFFER,
        }
    }
}

/// A resource for one binding, in binding order.
#[derive(Clone, Copy, Debug)]
pub enum Descriptor<'a> {
    SampledImage(&'a Image3d),
    StorageImage(&'a Image3d),
    StorageBuffer(&'a Buffer),
    UniformBuffer(&'a Buffer),
}

impl Descriptor<'_> {
    fn kind(&self) -> BindingKind {
        match self {
            Descriptor::SampledImage(_) => BindingKind::SampledImage,
            Descriptor::StorageImage(_) => BindingKind::StorageImage,
            Descriptor::StorageBuffer(_) => BindingKind::StorageBuffer,
            Descriptor::UniformBuffer(_) => BindingKind::UniformBuffer,
        }
    }
}

/// A compute pipeline and the pool its descriptor sets come from. The
/// compiled part is shared through the context's store
/// (`ComputePipelineStore`): asking again for the same shader, bindings,
/// push-constant size and specialization (a retrained model of the same
/// shape, the next material) costs a hash lookup, not a driver compile.
pub struct ComputePipeline {
    /// Declared before `ctx`, so it is released while the context lives.
    compiled: Arc<CompiledPipeline>,
    ctx: Arc<GpuContext>,
    name: String,
    bindings: Vec<BindingKind>,
    push_constant_bytes: u32,
    /// This object's own: sets are never shared between users.
    pool: vk::DescriptorPool,
}

/// Set layout, pipeline layout and pipeline of one build. Released when the
/// last user and the store let go, and destroyed after the submissions in
/// flight by then (`gpu::submission`). The store lives in the context, so
/// this holds a weak reference: when the context itself is being dropped
/// (device idle), it destroys at once.
pub(crate) struct CompiledPipeline {
    ctx: Weak<GpuContext>,
    device: ash::Device,
    set_layout: vk::DescriptorSetLayout,
    layout: vk::PipelineLayout,
    pipeline: vk::Pipeline,
}

impl Drop for CompiledPipeline {
    fn drop(&mut self) {
        let (pipeline, layout, set_layout) = (self.pipeline, self.layout, self.set_layout);
        // SAFETY: no user is left (Arc) and no submission in flight refers
        // to the handles when this runs; null handles are no-ops.
        let destroy = move |device: &ash::Device| unsafe {
            device.destroy_pipeline(pipeline, None);
            device.destroy_pipeline_layout(layout, None);
            device.destroy_descriptor_set_layout(set_layout, None);
        };
        match self.ctx.upgrade() {
            Some(ctx) => ctx.defer_destroy(move |device, _| destroy(device)),
            None => destroy(&self.device),
        }
    }
}

/// What makes two compute pipelines interchangeable. The SPIR-V is
/// identified by its embedded words (name, address, length): shaders are
/// `'static` data compiled into the binary.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub(crate) struct ComputeKey {
    shader: &'static str,
    code: (usize, usize),
    bindings: Vec<BindingKind>,
    push_constant_bytes: u32,
    specialization: Vec<u32>,
}

/// A map that evicts its least recently used entry past `capacity`: the
/// pipeline caches of the context and of the ray caster.
pub(crate) struct LruMap<K, V> {
    entries: std::collections::HashMap<K, (V, u64)>,
    capacity: usize,
    tick: u64,
}

impl<K: std::hash::Hash + Eq + Clone, V> LruMap<K, V> {
    pub(crate) fn new(capacity: usize) -> Self {
        LruMap {
            entries: std::collections::HashMap::new(),
            capacity: capacity.max(1),
            tick: 0,
        }
    }

    /// The entry for `key`, marked as used now.
    pub(crate) fn get_mut(&mut self, key: &K) -> Option<&mut V> {
        self.tick += 1;
        let tick = self.tick;
        self.entries.get_mut(key).map(|(value, used)| {
            *used = tick;
            value
        })
    }

    /// Stores `value` under `key` (replacing any), evicting the least
    /// recently used entry when full.
    pub(crate) fn insert(&mut self, key: K, value: V) -> &mut V {
        if !self.entries.contains_key(&key) && self.entries.len() >= self.capacity {
            let oldest = self
                .entries
                .iter()
                .min_by_key(|(_, (_, used))| *used)
                .map(|(k, _)| k.clone());
            if let Some(oldest) = oldest {
                self.entries.remove(&oldest);
            }
        }
        self.tick += 1;
        let slot = match self.entries.entry(key) {
            std::collections::hash_map::Entry::Occupied(mut o) => {
                o.insert((value, self.tick));
                o.into_mut()
            }
            std::collections::hash_map::Entry::Vacant(v) => v.insert((value, self.tick)),
        };
        &mut slot.0
    }

    pub(crate) fn clear(&mut self) {
        self.entries.clear();
    }
}

/// The context's compiled compute pipelines, least recently used evicted
/// past [`ComputePipelineStore::CAPACITY`] (an evicted pipeline lives on
/// while a user holds it).
pub(crate) struct ComputePipelineStore {
    entries: LruMap<ComputeKey, Arc<CompiledPipeline>>,
    hits: u64,
}

impl Default for ComputePipelineStore {
    fn default() -> Self {
        ComputePipelineStore {
            entries: LruMap::new(Self::CAPACITY),
            hits: 0,
        }
    }
}

impl ComputePipelineStore {
    const CAPACITY: usize = 64;

    fn get(&mut self, key: &ComputeKey) -> Option<Arc<CompiledPipeline>> {
        let compiled = Arc::clone(self.entries.get_mut(key)?);
        self.hits += 1;
        Some(compiled)
    }

    /// Keeps `compiled` unless another thread stored the same key first
    /// (then that one is returned and this one dropped).
    fn insert(
        &mut self,
        key: ComputeKey,
        compiled: Arc<CompiledPipeline>,
    ) -> Arc<CompiledPipeline> {
        if let Some(existing) = self.get(&key) {
            return existing;
        }
        Arc::clone(self.entries.insert(key, compiled))
    }

    /// Requests answered from the store so far.
    pub(crate) fn hits(&self) -> u64 {
        self.hits
    }

    /// Drops every entry (the context does it before destroying the device).
    pub(crate) fn clear(&mut self) {
        self.entries.clear();
    }
}

impl ComputePipeline {
    /// Builds a pipeline for `shader` (entry point `main`) whose set 0 has
    /// `bindings` and whose push-constant block is `push_constant_bytes`
    /// long (0 = none). `max_sets` descriptor sets can be allocated.
    pub fn new(
        ctx: &Arc<GpuContext>,
        name: &str,
        shader: &Spirv,
        bindings: &[BindingKind],
        push_constant_bytes: u32,
        max_sets: u32,
    ) -> Result<Self, GpuError> {
        Self::new_specialized(
            ctx,
            name,
            shader,
            bindings,
            push_constant_bytes,
            max_sets,
            &[],
        )
    }

    /// As [`ComputePipeline::new`], with 32-bit specialization constants:
    /// `constant_id = i` gets `specialization[i]` (ints and bools as 0/1;
    /// floats as their bits). Lets one shader be compiled for a fixed
    /// feature layout / network size, so the driver can unroll and fold.
    pub fn new_specialized(
        ctx: &Arc<GpuContext>,
        name: &str,
        shader: &Spirv,
        bindings: &[BindingKind],
        push_constant_bytes: u32,
        max_sets: u32,
        specialization: &[u32],
    ) -> Result<Self, GpuError> {
        let limit = ctx.adapter().max_push_constants_size_bytes;
        if push_constant_bytes > limit || !push_constant_bytes.is_multiple_of(4) {
            return Err(GpuError::LimitExceeded {
                what: format!("push constants of pipeline {name:?} ({push_constant_bytes} bytes)"),
                detail: format!(
                    "must be a multiple of 4 and at most maxPushConstantsSize = {limit}"
                ),
            });
        }
        let types: Vec<_> = bindings.iter().map(|k| k.descriptor_type()).collect();
        let key = ComputeKey {
            shader: shader.name,
            code: (shader.words().as_ptr() as usize, shader.words().len()),
            bindings: bindings.to_vec(),
            push_constant_bytes,
            specialization: specialization.to_vec(),
        };
        let cached = ctx.compute_pipelines().get(&key);
        let compiled = match cached {
            Some(compiled) => compiled,
            None => {
                // Built without holding the store's lock: a slow compile must
                // not stall other threads' cache hits.
                let built = Arc::new(build_compute(
                    ctx,
                    name,
                    shader,
                    &types,
                    push_constant_bytes,
                    specialization,
                )?);
                ctx.compute_pipelines().insert(key, built)
            }
        };
        let mut pipeline = ComputePipeline {
            ctx: Arc::clone(ctx),
            name: name.to_owned(),
            bindings: bindings.to_vec(),
            push_constant_bytes,
            compiled,
            pool: vk::DescriptorPool::null(),
        };
        let sizes = descriptor_pool_sizes(&types, max_sets);
        if !sizes.is_empty() {
            let pool_info = vk::DescriptorPoolCreateInfo::default()
                .max_sets(max_sets.max(1))
                .pool_sizes(&sizes);
            // SAFETY: the create info is valid and outlives the call.
            pipeline.pool = unsafe { ctx.device().create_descriptor_pool(&pool_info, None) }
                .map_err(vk_err("vkCreateDescriptorPool"))?;
            ctx.set_name(pipeline.pool, &format!("{name} descriptor pool"));
        }
        Ok(pipeline)
    }

    /// Allocates a set and points its bindings at `resources` (in binding
    /// order; kinds must match the pipeline's bindings). Sets live as long as
    /// the pipeline; at most `max_sets` (see [`ComputePipeline::new`]) can be
    /// created. The resources must outlive every dispatch that uses the set.
    pub fn create_set(&self, resources: &[Descriptor<'_>]) -> Result<vk::DescriptorSet, GpuError> {
        if self.bindings.is_empty() {
            return Err(GpuError::Internal(format!(
                "descriptor set for pipeline {:?}, which declares no bindings",
                self.name
            )));
        }
        let kinds: Vec<_> = resources.iter().map(Descriptor::kind).collect();
        if kinds != self.bindings {
            return Err(GpuError::Internal(format!(
                "descriptor set for pipeline {:?}: resources {kinds:?} do not match bindings {:?}",
                self.name, self.bindings
            )));
        }
        let layouts = [self.compiled.set_layout];
        let info = vk::DescriptorSetAllocateInfo::default()
            .descriptor_pool(self.pool)
            .set_layouts(&layouts);
        // SAFETY: pool and layout belong to this pipeline.
        let set = unsafe { self.ctx.device().allocate_descriptor_sets(&info) }
            .map_err(vk_err("vkAllocateDescriptorSets"))?[0];
        self.ctx.set_name(set, &format!("{} set", self.name));

        let image_infos: Vec<_> = resources
            .iter()
            .map(|r| match r {
                Descriptor::SampledImage(image) => vk::DescriptorImageInfo {
                    sampler: self.ctx.nearest_sampler(),
                    image_view: image.view(),
                    image_layout: vk::ImageLayout::SHADER_READ_ONLY_OPTIMAL,
                },
                Descriptor::StorageImage(image) => vk::DescriptorImageInfo {
                    sampler: vk::Sampler::null(),
                    image_view: image.view(),
                    image_layout: vk::ImageLayout::GENERAL,
                },
                _ => vk::DescriptorImageInfo::default(),
            })
            .collect();
        let buffer_infos: Vec<_> = resources
            .iter()
            .map(|r| match r {
                Descriptor::StorageBuffer(buffer) | Descriptor::UniformBuffer(buffer) => {
                    vk::DescriptorBufferInfo {
                        buffer: buffer.raw(),
                        offset: 0,
                        range: vk::WHOLE_SIZE,
                    }
                }
                _ => vk::DescriptorBufferInfo::default(),
            })
            .collect();
        let writes: Vec<_> = resources
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let write = vk::WriteDescriptorSet::default()
                    .dst_set(set)
                    .dst_binding(i as u32)
                    .descriptor_type(r.kind().descriptor_type());
                match r {
                    Descriptor::SampledImage(_) | Descriptor::StorageImage(_) => {
                        write.image_info(std::slice::from_ref(&image_infos[i]))
                    }
                    _ => write.buffer_info(std::slice::from_ref(&buffer_infos[i])),
                }
            })
            .collect();
        // SAFETY: the infos outlive the call; resources belong to this device.
        unsafe { self.ctx.device().update_descriptor_sets(&writes, &[]) };
        Ok(set)
    }

    /// Binds the pipeline and `set` (required when the pipeline has
    /// bindings), pushes `push_constants` (exactly the declared size) and
    /// dispatches `groups` workgroups.
    pub fn cmd_dispatch(
        &self,
        cmd: vk::CommandBuffer,
        set: Option<vk::DescriptorSet>,
        push_constants: &[u8],
        groups: [u32; 3],
    ) -> Result<(), GpuError> {
        if push_constants.len() != self.push_constant_bytes as usize {
            return Err(GpuError::SizeMismatch {
                what: format!("push constants of pipeline {:?}", self.name),
                expected: self.push_constant_bytes as usize,
                actual: push_constants.len(),
            });
        }
        if set.is_none() != self.bindings.is_empty() {
            return Err(GpuError::Internal(format!(
                "dispatch of pipeline {:?}: descriptor set given: {}, bindings declared: {}",
                self.name,
                set.is_some(),
                self.bindings.len()
            )));
        }
        let limit = self.ctx.adapter().max_compute_work_group_count;
        if groups.iter().zip(limit).any(|(&g, max)| g > max) {
            return Err(GpuError::LimitExceeded {
                what: format!("dispatch of {groups:?} workgroups ({})", self.name),
                detail: format!("maxComputeWorkGroupCount = {limit:?}"),
            });
        }
        let device = self.ctx.device();
        // SAFETY: cmd is recording; all handles belong to this device.
        unsafe {
            device.cmd_bind_pipeline(cmd, vk::PipelineBindPoint::COMPUTE, self.compiled.pipeline);
            if let Some(set) = set {
                device.cmd_bind_descriptor_sets(
                    cmd,
                    vk::PipelineBindPoint::COMPUTE,
                    self.compiled.layout,
                    0,
                    &[set],
                    &[],
                );
            }
            if !push_constants.is_empty() {
                device.cmd_push_constants(
                    cmd,
                    self.compiled.layout,
                    vk::ShaderStageFlags::COMPUTE,
                    0,
                    push_constants,
                );
            }
            device.cmd_dispatch(cmd, groups[0], groups[1], groups[2]);
        }
        Ok(())
    }
}

/// Workgroups needed to cover `dims` voxels with `local_size` invocations per
/// group in each axis (the shader discards the overhang).
pub fn workgroup_count(dims: [u32; 3], local_size: [u32; 3]) -> [u32; 3] {
    [0, 1, 2].map(|i| dims[i].div_ceil(local_size[i].max(1)))
}

/// Compiles `shader` into a compute pipeline with set-0 bindings `types`.
fn build_compute(
    ctx: &Arc<GpuContext>,
    name: &str,
    shader: &Spirv,
    types: &[vk::DescriptorType],
    push_constant_bytes: u32,
    specialization: &[u32],
) -> Result<CompiledPipeline, GpuError> {
    let device = ctx.device();
    // Handles are stored as they are made so Drop cleans up on failure.
    let mut compiled = CompiledPipeline {
        ctx: Arc::downgrade(ctx),
        device: device.clone(),
        set_layout: vk::DescriptorSetLayout::null(),
        layout: vk::PipelineLayout::null(),
        pipeline: vk::Pipeline::null(),
    };
    let stage = vk::ShaderStageFlags::COMPUTE;
    compiled.set_layout = create_set_layout(ctx, types, stage)?;
    ctx.set_name(compiled.set_layout, &format!("{name} set layout"));
    compiled.layout = create_pipeline_layout(ctx, compiled.set_layout, stage, push_constant_bytes)?;
    ctx.set_name(compiled.layout, &format!("{name} layout"));

    // SAFETY (all calls below): create infos are valid and outlive the calls.
    let module_info = vk::ShaderModuleCreateInfo::default().code(shader.words());
    let module = unsafe { device.create_shader_module(&module_info, None) }
        .map_err(vk_err("vkCreateShaderModule"))?;
    ctx.set_name(module, shader.name);
    let entries = specialization_entries(specialization.len());
    let spec_info = vk::SpecializationInfo::default()
        .map_entries(&entries)
        .data(bytemuck::cast_slice(specialization));
    let mut stage_info = vk::PipelineShaderStageCreateInfo::default()
        .stage(stage)
        .module(module)
        .name(c"main");
    if !specialization.is_empty() {
        stage_info = stage_info.specialization_info(&spec_info);
    }
    let create = vk::ComputePipelineCreateInfo::default()
        .stage(stage_info)
        .layout(compiled.layout);
    let started = std::time::Instant::now();
    let created = unsafe { device.create_compute_pipelines(ctx.pipeline_cache(), &[create], None) };
    ctx.record_pipeline_build(name, started.elapsed());
    // The module is only needed during pipeline creation.
    unsafe { device.destroy_shader_module(module, None) };
    compiled.pipeline =
        created.map_err(|(_, e)| GpuError::from_vk("vkCreateComputePipelines", e))?[0];
    ctx.set_name(compiled.pipeline, name);
    Ok(compiled)
}

impl Drop for ComputePipeline {
    fn drop(&mut self) {
        let pool = self.pool;
        // SAFETY (in the closure): runs after the submissions in flight now,
        // the last that can use this pool's sets; the compiled part is
        // released with the Arc.
        self.ctx
            .defer_destroy(move |device, _| unsafe { device.destroy_descriptor_pool(pool, None) });
    }
}

/// Destroys what a pipeline owns, in dependency order (pool and its sets,
/// pipeline, layout, set layout), after the submissions in flight now; null
/// handles are no-ops.
pub(crate) fn destroy_pipeline_objects(
    ctx: &GpuContext,
    pool: vk::DescriptorPool,
    pipeline: vk::Pipeline,
    layout: vk::PipelineLayout,
    set_layout: vk::DescriptorSetLayout,
) {
    // SAFETY: every handle belongs to ctx's device, and no submission in
    // flight uses them when the closure runs.
    ctx.defer_destroy(move |device, _| unsafe {
        device.destroy_descriptor_pool(pool, None);
        device.destroy_pipeline(pipeline, None);
        device.destroy_pipeline_layout(layout, None);
        device.destroy_descriptor_set_layout(set_layout, None);
    });
}

/// A descriptor set layout with binding `i` of type `types[i]` (one
/// descriptor each), visible to `stage`.
pub(crate) fn create_set_layout(
    ctx: &GpuContext,
    types: &[vk::DescriptorType],
    stage: vk::ShaderStageFlags,
) -> Result<vk::DescriptorSetLayout, GpuError> {
    let layout_bindings: Vec<_> = types
        .iter()
        .enumerate()
        .map(|(i, &ty)| {
            vk::DescriptorSetLayoutBinding::default()
                .binding(i as u32)
                .descriptor_type(ty)
                .descriptor_count(1)
                .stage_flags(stage)
        })
        .collect();
    let info = vk::DescriptorSetLayoutCreateInfo::default().bindings(&layout_bindings);
    // SAFETY: the create info is valid and outlives the call.
    unsafe { ctx.device().create_descriptor_set_layout(&info, None) }
        .map_err(vk_err("vkCreateDescriptorSetLayout"))
}

/// A pipeline layout with one set and, when `push_constant_bytes > 0`, one
/// push-constant range at offset 0, visible to `stage`.
pub(crate) fn create_pipeline_layout(
    ctx: &GpuContext,
    set_layout: vk::DescriptorSetLayout,
    stage: vk::ShaderStageFlags,
    push_constant_bytes: u32,
) -> Result<vk::PipelineLayout, GpuError> {
    let ranges = [vk::PushConstantRange::default()
        .stage_flags(stage)
        .offset(0)
        .size(push_constant_bytes)];
    let set_layouts = [set_layout];
    let mut layout_info = vk::PipelineLayoutCreateInfo::default().set_layouts(&set_layouts);
    if push_constant_bytes > 0 {
        layout_info = layout_info.push_constant_ranges(&ranges);
    }
    // SAFETY: the create info is valid and outlives the call.
    unsafe { ctx.device().create_pipeline_layout(&layout_info, None) }
        .map_err(vk_err("vkCreatePipelineLayout"))
}

/// Pool sizes for `sets_per_type` sets of a layout with bindings `types`
/// (one entry per distinct type).
pub(crate) fn descriptor_pool_sizes(
    types: &[vk::DescriptorType],
    sets_per_type: u32,
) -> Vec<vk::DescriptorPoolSize> {
    let mut sizes: Vec<vk::DescriptorPoolSize> = Vec::new();
    for &ty in types {
        match sizes.iter_mut().find(|s| s.ty == ty) {
            Some(size) => size.descriptor_count += sets_per_type,
            None => sizes.push(vk::DescriptorPoolSize {
                ty,
                descriptor_count: sets_per_type,
            }),
        }
    }
    sizes
}

/// Map entries for `count` consecutive 32-bit specialization constants with
/// ids 0..count (the layout every volpaint shader uses).
pub(crate) fn specialization_entries(count: usize) -> Vec<vk::SpecializationMapEntry> {
    (0..count as u32)
        .map(|i| vk::SpecializationMapEntry {
            constant_id: i,
            offset: 4 * i,
            size: 4,
        })
        .collect()
}

#[cfg(test)]
mod lru_tests {
    use super::LruMap;

    #[test]
    fn evicts_the_least_recently_used() {
        let mut m = LruMap::new(2);
        m.insert("a", 1);
        m.insert("b", 2);
        assert_eq!(m.get_mut(&"a"), Some(&mut 1)); // b is now the oldest
        m.insert("c", 3);
        assert_eq!(m.get_mut(&"b"), None);
        assert_eq!(m.get_mut(&"a"), Some(&mut 1));
        assert_eq!(m.get_mut(&"c"), Some(&mut 3));
        // Replacing a key never evicts another.
        m.insert("c", 4);
        assert_eq!(m.get_mut(&"a"), Some(&mut 1));
        assert_eq!(m.get_mut(&"c"), Some(&mut 4));
    }
}
