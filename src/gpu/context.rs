//! Vulkan instance, device, queue, allocator and validation bookkeeping.
//!
//! One [`GpuContext`] per process is the norm; it is shared as
//! `Arc<GpuContext>` and every GPU resource ([`super::Buffer`],
//! [`super::Image3d`], pipelines) holds a clone, so the context (and with it
//! the device and instance) is destroyed only after the last resource.
//! Headless: no surface or swapchain extension is requested here.

use std::ffi::{c_void, CStr, CString};
use std::mem::ManuallyDrop;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use ash::vk;
use gpu_allocator::vulkan::{Allocator, AllocatorCreateDesc};

use super::pipeline::ComputePipelineStore;
use super::pipeline_cache::{DriverKey, PipelineCache, PipelineCacheLocation, PipelineCacheStats};
use super::submission::{SemaphoreWait, SubmissionId, Submissions};

/// Environment variable selecting the adapter by a substring of its name
/// (case-insensitive), e.g. `VOLPAINT_ADAPTER=llvmpipe`.
pub const ADAPTER_ENV: &str = "VOLPAINT_ADAPTER";

const VALIDATION_LAYER: &CStr = c"VK_LAYER_KHRONOS_validation";
/// Keep at most this many validation messages; the count keeps going.
const MAX_STORED_MESSAGES: usize = 256;

/// Errors from the GPU layer. Each message says what the user can do.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error("no Vulkan loader (libvulkan.so.1) could be loaded: {0}; run tools/setup.sh to install the Vulkan loader and Mesa drivers")]
    LoaderMissing(String),
    #[error("no usable Vulkan device (Vulkan 1.2 with a compute queue){detail}; run tools/setup.sh (installs mesa-vulkan-drivers for the lavapipe CPU driver) or check VK_DRIVER_FILES")]
    NoDevice { detail: String },
    #[error(
        "no Vulkan adapter name contains {wanted:?} (set by {origin}); available: {available}"
    )]
    AdapterNotFound {
        wanted: String,
        origin: &'static str,
        available: String,
    },
    #[error("the GPU device was lost during {during} (driver crash, GPU reset or a shader that ran too long); restart the program, or use --device cpu")]
    DeviceLost { during: String },
    #[error("out of GPU or host memory during {during}; use a smaller volume or --device cpu")]
    OutOfMemory { during: String },
    #[error("Vulkan call {call} failed: {result}")]
    Vulkan { call: String, result: vk::Result },
    #[error("GPU memory allocation for {name:?} failed: {source}")]
    Allocation {
        name: String,
        source: gpu_allocator::AllocationError,
    },
    #[error("{format:?} cannot be used as {usage} on {adapter}")]
    FormatUnsupported {
        format: vk::Format,
        usage: String,
        adapter: String,
    },
    #[error("{what} exceeds a device limit: {detail}")]
    LimitExceeded { what: String, detail: String },
    #[error("{what}: expected {expected} bytes, got {actual}")]
    SizeMismatch {
        what: String,
        expected: usize,
        actual: usize,
    },
    #[error("the queue family does not support timestamp queries on {adapter}")]
    TimestampsUnsupported { adapter: String },
    #[error("{what} belongs to another GpuContext (device)")]
    WrongContext { what: String },
    /// An invariant of volpaint's own code broke (a bug, not the user's
    /// input or the device): reported instead of a misleading variant.
    #[error("internal error in volpaint ({0}); please report it with the log (-vv)")]
    Internal(String),
    #[error("could not save the pipeline cache {}: {source} (set VOLPAINT_PIPELINE_CACHE=off or to a writable folder)", path.display())]
    PipelineCacheSave {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}

impl GpuError {
    /// Maps a failed Vulkan call, giving device loss and memory exhaustion
    /// their own variants so that callers (and users) can tell them apart.
    pub fn from_vk(call: &str, result: vk::Result) -> Self {
        match result {
            vk::Result::ERROR_DEVICE_LOST => GpuError::DeviceLost {
                during: call.to_owned(),
            },
            vk::Result::ERROR_OUT_OF_DEVICE_MEMORY
            | vk::Result::ERROR_OUT_OF_HOST_MEMORY
            | vk::Result::ERROR_OUT_OF_POOL_MEMORY => GpuError::OutOfMemory {
                during: call.to_owned(),
            },
            _ => GpuError::Vulkan {
                call: call.to_owned(),
                result,
            },
        }
    }

    pub(crate) fn from_allocation(name: &str, source: gpu_allocator::AllocationError) -> Self {
        match source {
            gpu_allocator::AllocationError::OutOfMemory => GpuError::OutOfMemory {
                during: format!("allocation of {name:?}"),
            },
            source => GpuError::Allocation {
                name: name.to_owned(),
                source,
            },
        }
    }
}

/// Shorthand: `.map_err(vk_err("vkCreateBuffer"))`.
pub(crate) fn vk_err(call: &'static str) -> impl Fn(vk::Result) -> GpuError {
    move |result| GpuError::from_vk(call, result)
}

/// How to create a [`GpuContext`].
#[derive(Clone, Debug, Default)]
pub struct GpuOptions {
    /// Enable `VK_LAYER_KHRONOS_validation` (with synchronization validation)
    /// when installed. Messages are counted in [`GpuContext::validation_log`].
    pub validation: bool,
    /// Substring of the adapter name to use (case-insensitive). Takes
    /// precedence over the `VOLPAINT_ADAPTER` environment variable.
    pub adapter: Option<String>,
    /// Where compiled pipelines are kept between runs.
    pub pipeline_cache: PipelineCacheLocation,
}

/// Environment variable: `1` turns validation on for every context of the
/// process, whatever [`GpuOptions::validation`] says, and makes the CLI fail
/// when any message was reported (tests set it for the commands they spawn).
pub const VALIDATION_ENV: &str = "VOLPAINT_VALIDATION";

/// Messages reported to any context of this process so far.
static PROCESS_MESSAGES: AtomicUsize = AtomicUsize::new(0);

/// Whether [`VALIDATION_ENV`] asks for validation everywhere.
pub fn validation_forced() -> bool {
    std::env::var_os(VALIDATION_ENV).is_some_and(|v| v == "1")
}

/// Validation (and other debug-messenger) messages of all contexts of this
/// process, including ones already destroyed.
pub fn process_validation_messages() -> usize {
    PROCESS_MESSAGES.load(Ordering::SeqCst)
}

/// Warnings and errors reported by the debug messenger (validation layer,
/// loader, driver). Tests assert the count is zero.
#[derive(Debug, Default)]
pub struct ValidationLog {
    count: AtomicUsize,
    messages: Mutex<Vec<String>>,
}

impl ValidationLog {
    /// Number of warning- or error-severity messages received so far.
    pub fn count(&self) -> usize {
        self.count.load(Ordering::SeqCst)
    }

    /// The stored messages (at most the first 256).
    pub fn messages(&self) -> Vec<String> {
        lock_ignoring_poison(&self.messages).clone()
    }

    fn record(&self, message: String) {
        self.count.fetch_add(1, Ordering::SeqCst);
        PROCESS_MESSAGES.fetch_add(1, Ordering::SeqCst);
        let mut messages = lock_ignoring_poison(&self.messages);
        if messages.len() < MAX_STORED_MESSAGES {
            messages.push(message);
        }
    }
}

/// What the chosen adapter is and the limits the compute code depends on.
#[derive(Clone, Debug)]
pub struct AdapterInfo {
    pub name: String,
    pub device_type: vk::PhysicalDeviceType,
    /// Vulkan version the device supports, as `(major, minor, patch)`.
    pub api_version: (u32, u32, u32),
    pub driver_name: String,
    pub driver_info: String,
    pub max_push_constants_size_bytes: u32,
    pub max_storage_buffer_range_bytes: u32,
    pub max_uniform_buffer_range_bytes: u32,
    pub max_image_dimension_3d: u32,
    /// The largest device-local memory heap (lavapipe: 2 GiB): what the
    /// PRE/POST choice weighs the feature bank's images against.
    pub device_local_heap_bytes: u64,
    /// maxPerStageDescriptorStorageImages / SampledImages: the feature
    /// bank's passes bind up to 19 of one kind (gpu::bank).
    pub max_per_stage_storage_images: u32,
    pub max_per_stage_sampled_images: u32,
    pub max_compute_work_group_invocations: u32,
    pub max_compute_work_group_count: [u32; 3],
    /// Nanoseconds per timestamp tick.
    pub timestamp_period_ns: f32,
    /// Valid bits of timestamps on the chosen queue family; 0 = unsupported.
    pub timestamp_valid_bits: u32,
    /// shaderStorageImageWriteWithoutFormat: supported, and then enabled on
    /// the device (imageStore to an image declared without a format).
    pub storage_image_write_without_format: bool,
    /// Vendor, device and pipelineCacheUUID: what pipeline-cache data is
    /// valid for (a driver update changes the UUID).
    pub driver_key: DriverKey,
}

impl AdapterInfo {
    /// A CPU Vulkan driver (lavapipe, SwiftShader): it runs the shaders on
    /// the cores the CPU paths use, so those paths are chosen where they
    /// are faster (classification, host-side occupancy, packed POST
    /// fetches, the feature bank).
    pub fn is_cpu(&self) -> bool {
        self.device_type == vk::PhysicalDeviceType::CPU
    }
}

pub struct GpuContext {
    // Field order is not relied on for destruction: Drop below is explicit.
    allocator: ManuallyDrop<Mutex<Allocator>>,
    submissions: Submissions,
    pipeline_cache: PipelineCache,
    compute_pipelines: Mutex<ComputePipelineStore>,
    nearest_sampler: vk::Sampler,
    device_debug: Option<ash::ext::debug_utils::Device>,
    device: ash::Device,
    queue_family_index: u32,
    physical_device: vk::PhysicalDevice,
    adapter: AdapterInfo,
    messenger: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
    instance: ash::Instance,
    validation_enabled: bool,
    validation: Arc<ValidationLog>,
    _entry: ash::Entry,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.adapter.name)
            .field("validation_enabled", &self.validation_enabled)
            .finish_non_exhaustive()
    }
}

impl GpuContext {
    /// Loads libvulkan, creates the instance (with validation when asked and
    /// installed), picks an adapter and creates the device, one queue and the
    /// allocator.
    pub fn new(options: &GpuOptions) -> Result<Arc<Self>, GpuError> {
        Self::new_with_presentation(options, &[])
    }

    /// As [`GpuContext::new`], for a context that also presents to a window:
    /// `surface_extensions` are the instance extensions the window system
    /// needs (`ash_window::enumerate_required_extensions`), and the device
    /// gets `VK_KHR_swapchain`. Whether the chosen queue can present to a
    /// given surface is checked by the caller once the surface exists
    /// (`vkGetPhysicalDeviceSurfaceSupportKHR`), since no surface exists yet.
    pub fn new_with_presentation(
        options: &GpuOptions,
        surface_extensions: &[*const std::ffi::c_char],
    ) -> Result<Arc<Self>, GpuError> {
        // SAFETY: loading libvulkan runs its initialisers; that is the
        // documented way to use the loader and has no preconditions.
        let entry =
            unsafe { ash::Entry::load() }.map_err(|e| GpuError::LoaderMissing(e.to_string()))?;
        let validation = Arc::new(ValidationLog::default());

        let layer_available = unsafe { entry.enumerate_instance_layer_properties() }
            .map_err(vk_err("vkEnumerateInstanceLayerProperties"))?
            .iter()
            .any(|layer| layer.layer_name_as_c_str() == Ok(VALIDATION_LAYER));
        let wanted = options.validation || validation_forced();
        let validation_enabled = wanted && layer_available;
        if wanted && !layer_available {
            tracing::warn!("validation requested but VK_LAYER_KHRONOS_validation is not installed (tools/setup.sh installs vulkan-validationlayers)");
        }

        let instance_extensions = instance_extension_names(&entry, validation_enabled)?;
        let has_debug_utils = instance_extensions.contains(&ash::ext::debug_utils::NAME);
        let has_validation_features =
            instance_extensions.contains(&ash::ext::validation_features::NAME);
        let mut enabled_extensions = Vec::new();
        if has_debug_utils {
            enabled_extensions.push(ash::ext::debug_utils::NAME.as_ptr());
        }
        if validation_enabled && has_validation_features {
            enabled_extensions.push(ash::ext::validation_features::NAME.as_ptr());
        }
        enabled_extensions.extend_from_slice(surface_extensions);
        let presenting = !surface_extensions.is_empty();
        let layers = if validation_enabled {
            vec![VALIDATION_LAYER.as_ptr()]
        } else {
            Vec::new()
        };

        let app_info = vk::ApplicationInfo::default()
            .application_name(c"volpaint")
            .application_version(vk::make_api_version(0, 0, 1, 0))
            .engine_name(c"volpaint")
            .api_version(vk::API_VERSION_1_2);
        let user_data = Arc::as_ptr(&validation) as *mut c_void;
        let mut messenger_info = messenger_create_info(user_data);
        let sync_validation = [vk::ValidationFeatureEnableEXT::SYNCHRONIZATION_VALIDATION];
        let mut validation_features =
            vk::ValidationFeaturesEXT::default().enabled_validation_features(&sync_validation);
        let mut instance_info = vk::InstanceCreateInfo::default()
            .application_info(&app_info)
            .enabled_layer_names(&layers)
            .enabled_extension_names(&enabled_extensions);
        if has_debug_utils {
            // Also report problems during vkCreateInstance/vkDestroyInstance.
            instance_info = instance_info.push_next(&mut messenger_info);
        }
        if validation_enabled && has_validation_features {
            instance_info = instance_info.push_next(&mut validation_features);
        }
        // SAFETY: every pointer in instance_info outlives the call.
        let instance = unsafe { entry.create_instance(&instance_info, None) }.map_err(|e| {
            if e == vk::Result::ERROR_INCOMPATIBLE_DRIVER {
                // The loader's way of saying "no driver (ICD) found".
                GpuError::NoDevice {
                    detail: " (the Vulkan loader found no driver)".into(),
                }
            } else {
                GpuError::from_vk("vkCreateInstance", e)
            }
        })?;

        // From here on, failures must destroy what was created; `Partial`
        // does it in its Drop.
        let mut partial = Partial {
            instance: Some(instance.clone()),
            messenger: None,
        };
        if has_debug_utils {
            let loader = ash::ext::debug_utils::Instance::new(&entry, &instance);
            let info = messenger_create_info(user_data);
            // SAFETY: user_data points into `validation`, which the context
            // keeps alive until after the messenger is destroyed.
            let messenger = unsafe { loader.create_debug_utils_messenger(&info, None) }
                .map_err(vk_err("vkCreateDebugUtilsMessengerEXT"))?;
            partial.messenger = Some((loader, messenger));
        }

        let (wanted, origin) = match (&options.adapter, std::env::var(ADAPTER_ENV)) {
            (Some(name), _) => (Some(name.clone()), "the adapter option"),
            (None, Ok(name)) if !name.is_empty() => (Some(name), ADAPTER_ENV),
            _ => (None, ""),
        };
        let chosen = choose_physical_device(&instance, wanted.as_deref(), origin)?;
        let adapter = chosen.info;
        tracing::info!(
            adapter = %adapter.name,
            device_type = ?adapter.device_type,
            api = ?adapter.api_version,
            driver = %adapter.driver_name,
            driver_info = %adapter.driver_info,
            validation = validation_enabled,
            "Vulkan adapter selected"
        );
        tracing::info!(
            max_push_constants_size_bytes = adapter.max_push_constants_size_bytes,
            max_storage_buffer_range_bytes = adapter.max_storage_buffer_range_bytes,
            max_image_dimension_3d = adapter.max_image_dimension_3d,
            max_compute_work_group_invocations = adapter.max_compute_work_group_invocations,
            "Vulkan limits"
        );

        // Optional features that later shaders may want (e.g. imageStore to
        // r16 storage images); enabled only where supported.
        let supported = unsafe { instance.get_physical_device_features(chosen.physical_device) };
        let features = vk::PhysicalDeviceFeatures::default()
            .shader_storage_image_extended_formats(
                supported.shader_storage_image_extended_formats == vk::TRUE,
            )
            .shader_storage_image_write_without_format(
                supported.shader_storage_image_write_without_format == vk::TRUE,
            );
        let priorities = [1.0f32];
        let queue_infos = [vk::DeviceQueueCreateInfo::default()
            .queue_family_index(chosen.queue_family_index)
            .queue_priorities(&priorities)];
        let device_extensions = if presenting {
            vec![ash::khr::swapchain::NAME.as_ptr()]
        } else {
            Vec::new()
        };
        // Every submission signals the context's timeline (core in 1.2,
        // and required by adapter selection).
        let mut vulkan12 = vk::PhysicalDeviceVulkan12Features::default().timeline_semaphore(true);
        let device_info = vk::DeviceCreateInfo::default()
            .queue_create_infos(&queue_infos)
            .enabled_extension_names(&device_extensions)
            .enabled_features(&features)
            .push_next(&mut vulkan12);
        // SAFETY: physical_device comes from this instance; infos outlive the call.
        let device = unsafe { instance.create_device(chosen.physical_device, &device_info, None) }
            .map_err(vk_err("vkCreateDevice"))?;
        // SAFETY: the queue family and index 0 were requested above.
        let queue = unsafe { device.get_device_queue(chosen.queue_family_index, 0) };

        let device_debug =
            has_debug_utils.then(|| ash::ext::debug_utils::Device::new(&instance, &device));
        let cleanup_device = |device: &ash::Device| unsafe { device.destroy_device(None) };

        let pool_info = vk::CommandPoolCreateInfo::default()
            .queue_family_index(chosen.queue_family_index)
            .flags(
                vk::CommandPoolCreateFlags::TRANSIENT
                    | vk::CommandPoolCreateFlags::RESET_COMMAND_BUFFER,
            );
        let pool = match unsafe { device.create_command_pool(&pool_info, None) } {
            Ok(pool) => pool,
            Err(e) => {
                cleanup_device(&device);
                return Err(GpuError::from_vk("vkCreateCommandPool", e));
            }
        };
        let submissions = match Submissions::new(&device, queue, pool) {
            Ok(submissions) => submissions,
            Err(e) => unsafe {
                device.destroy_command_pool(pool, None);
                cleanup_device(&device);
                return Err(e);
            },
        };
        // Undoes the above on a later failure (the semaphore and the pool).
        let cleanup_submissions = |device: &ash::Device| unsafe {
            device.destroy_semaphore(submissions.timeline(), None);
            device.destroy_command_pool(pool, None);
        };
        // texelFetch ignores filtering; clamp-to-edge matches the CPU feature
        // extraction for any normalised-coordinate lookups.
        let sampler_info = vk::SamplerCreateInfo::default()
            .mag_filter(vk::Filter::NEAREST)
            .min_filter(vk::Filter::NEAREST)
            .mipmap_mode(vk::SamplerMipmapMode::NEAREST)
            .address_mode_u(vk::SamplerAddressMode::CLAMP_TO_EDGE)
            .address_mode_v(vk::SamplerAddressMode::CLAMP_TO_EDGE)
            .address_mode_w(vk::SamplerAddressMode::CLAMP_TO_EDGE)
            .max_lod(0.0);
        let nearest_sampler = match unsafe { device.create_sampler(&sampler_info, None) } {
            Ok(sampler) => sampler,
            Err(e) => {
                cleanup_submissions(&device);
                cleanup_device(&device);
                return Err(GpuError::from_vk("vkCreateSampler", e));
            }
        };
        let allocator = match Allocator::new(&AllocatorCreateDesc {
            instance: instance.clone(),
            device: device.clone(),
            physical_device: chosen.physical_device,
            debug_settings: Default::default(),
            buffer_device_address: false,
            allocation_sizes: Default::default(),
        }) {
            Ok(allocator) => allocator,
            Err(e) => unsafe {
                device.destroy_sampler(nearest_sampler, None);
                cleanup_submissions(&device);
                cleanup_device(&device);
                return Err(GpuError::from_allocation("allocator", e));
            },
        };
        let pipeline_cache =
            match PipelineCache::create(&device, adapter.driver_key, &options.pipeline_cache) {
                Ok(cache) => cache,
                Err(e) => unsafe {
                    drop(allocator);
                    device.destroy_sampler(nearest_sampler, None);
                    cleanup_submissions(&device);
                    cleanup_device(&device);
                    return Err(e);
                },
            };

        let messenger = partial.messenger.take();
        let instance = partial.instance.take().unwrap_or(instance);
        let context = GpuContext {
            allocator: ManuallyDrop::new(Mutex::new(allocator)),
            submissions,
            pipeline_cache,
            compute_pipelines: Mutex::default(),
            nearest_sampler,
            device_debug,
            device,
            queue_family_index: chosen.queue_family_index,
            physical_device: chosen.physical_device,
            adapter,
            messenger,
            instance,
            validation_enabled,
            validation,
            _entry: entry,
        };
        context.set_name(context.device.handle(), "volpaint device");
        context.set_name(queue, "volpaint queue");
        context.set_name(pool, "one-shot command pool");
        context.set_name(nearest_sampler, "nearest clamp-to-edge sampler");
        Ok(Arc::new(context))
    }

    pub fn device(&self) -> &ash::Device {
        &self.device
    }

    /// The loader entry points (surface creation needs them).
    pub fn entry(&self) -> &ash::Entry {
        &self._entry
    }

    /// Runs `f` with the queue while holding the queue lock, for callers
    /// that submit or present themselves (the viewer's frame loop). Vulkan
    /// requires external synchronisation of every queue operation.
    pub fn with_queue<R>(&self, f: impl FnOnce(vk::Queue) -> R) -> R {
        self.submissions.with_queue(f)
    }

    pub fn instance(&self) -> &ash::Instance {
        &self.instance
    }

    pub fn physical_device(&self) -> vk::PhysicalDevice {
        self.physical_device
    }

    pub fn queue_family_index(&self) -> u32 {
        self.queue_family_index
    }

    pub fn adapter(&self) -> &AdapterInfo {
        &self.adapter
    }

    /// Whether the validation layer is active (requested and installed).
    pub fn validation_enabled(&self) -> bool {
        self.validation_enabled
    }

    /// Counted debug-messenger warnings and errors.
    pub fn validation_log(&self) -> &Arc<ValidationLog> {
        &self.validation
    }

    /// The context's pipeline cache: pass it to every vkCreate*Pipelines,
    /// then [`GpuContext::record_pipeline_build`].
    pub fn pipeline_cache(&self) -> vk::PipelineCache {
        self.pipeline_cache.handle()
    }

    /// Counts a pipeline built through [`GpuContext::pipeline_cache`] (and
    /// saves the cache at once when the build was slow).
    pub fn record_pipeline_build(&self, name: &str, elapsed: std::time::Duration) {
        self.pipeline_cache
            .record_build(&self.device, name, elapsed);
    }

    /// Cache file, bytes loaded at start-up, pipelines built and their time.
    pub fn pipeline_cache_stats(&self) -> PipelineCacheStats {
        PipelineCacheStats {
            pipelines_reused: lock_ignoring_poison(&self.compute_pipelines).hits(),
            ..self.pipeline_cache.stats(&self.device)
        }
    }

    /// Compiled compute pipelines shared by every pass of this context.
    pub(crate) fn compute_pipelines(&self) -> MutexGuard<'_, ComputePipelineStore> {
        lock_ignoring_poison(&self.compute_pipelines)
    }

    /// Writes the pipeline cache now (it is also written on drop). Returns
    /// the bytes written, `None` when there was nothing new to write.
    pub fn save_pipeline_cache(&self) -> Result<Option<usize>, GpuError> {
        self.pipeline_cache.save(&self.device)
    }

    /// Nearest-filter, clamp-to-edge sampler for `texelFetch`-style reads.
    pub fn nearest_sampler(&self) -> vk::Sampler {
        self.nearest_sampler
    }

    pub(crate) fn allocator(&self) -> MutexGuard<'_, Allocator> {
        lock_ignoring_poison(&self.allocator)
    }

    /// Names a Vulkan object for validation messages and debuggers (RenderDoc).
    /// A no-op without VK_EXT_debug_utils; naming failures are only logged,
    /// since names are diagnostics.
    pub fn set_name<H: vk::Handle>(&self, handle: H, name: &str) {
        let Some(debug) = &self.device_debug else {
            return;
        };
        let name = CString::new(name.replace('\0', " ")).unwrap_or_default();
        let info = vk::DebugUtilsObjectNameInfoEXT::default()
            .object_handle(handle)
            .object_name(&name);
        // SAFETY: the handle belongs to this device (callers name their own objects).
        if let Err(e) = unsafe { debug.set_debug_utils_object_name(&info) } {
            tracing::debug!("vkSetDebugUtilsObjectNameEXT failed: {e}");
        }
    }

    /// Injects a message into the debug-messenger stream, as the validation
    /// layer would. Used to prove that the counting works.
    pub fn submit_debug_message(
        &self,
        severity: vk::DebugUtilsMessageSeverityFlagsEXT,
        text: &str,
    ) {
        let Some((loader, _)) = &self.messenger else {
            return;
        };
        let text = CString::new(text.replace('\0', " ")).unwrap_or_default();
        let data = vk::DebugUtilsMessengerCallbackDataEXT::default().message(&text);
        // SAFETY: data and its string outlive the call.
        unsafe {
            loader.submit_debug_utils_message(
                severity,
                vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION,
                &data,
            )
        };
    }

    /// Records commands with `record`, submits them and waits for them to
    /// finish. The queue lock is held while recording and submitting, not
    /// while waiting, so other threads submit meanwhile.
    pub fn submit_one_shot<R>(
        &self,
        label: &str,
        record: impl FnOnce(vk::CommandBuffer) -> R,
    ) -> Result<R, GpuError> {
        let (value, id) = self.submit(label, &[], record)?;
        self.wait(label, id)?;
        Ok(value)
    }

    /// Records commands with `record` and submits them after `waits`,
    /// without waiting: the returned id says when they are done
    /// ([`GpuContext::wait`], [`GpuContext::is_done`]). Resources used by
    /// the commands may be dropped at once; they are destroyed after the
    /// submission completes (module `submission`).
    pub fn submit<R>(
        &self,
        label: &str,
        waits: &[SemaphoreWait],
        record: impl FnOnce(vk::CommandBuffer) -> R,
    ) -> Result<(R, SubmissionId), GpuError> {
        self.submissions.submit(
            &self.device,
            &self.allocator,
            label,
            waits,
            |cmd| self.set_name(cmd, label),
            record,
        )
    }

    /// Blocks until submission `id` has completed (holding no lock).
    pub fn wait(&self, label: &str, id: SubmissionId) -> Result<(), GpuError> {
        self.submissions
            .wait(&self.device, &self.allocator, label, id)
    }

    /// Whether submission `id` has completed.
    pub fn is_done(&self, id: SubmissionId) -> bool {
        self.submissions.is_done(&self.device, id)
    }

    /// Blocks until every submission so far has completed, and destroys
    /// what waited for them.
    pub fn wait_all(&self) -> Result<(), GpuError> {
        self.submissions.wait_all(&self.device, &self.allocator)
    }

    /// The timeline semaphore every submission of this context signals
    /// with its [`SubmissionId`] (for other queues or devices to wait on).
    pub fn timeline_semaphore(&self) -> vk::Semaphore {
        self.submissions.timeline()
    }

    /// Destroys what `destroy` captures once every submission issued so
    /// far has completed (at once when none is in flight). Resource drops
    /// go through here.
    pub(crate) fn defer_destroy(
        &self,
        destroy: impl FnOnce(&ash::Device, &mut Allocator) + Send + 'static,
    ) {
        self.submissions
            .defer(&self.device, &self.allocator, Box::new(destroy));
    }

    /// Resources dropped while a submission that may use them is in flight.
    pub fn deferred_destructions(&self) -> usize {
        self.submissions.deferred_count()
    }

    /// Allocates device memory; destroys what completed submissions freed
    /// first, and when memory runs out, waits for the submissions in flight
    /// (their dropped resources) once and retries.
    pub(crate) fn allocate(
        &self,
        desc: &gpu_allocator::vulkan::AllocationCreateDesc<'_>,
    ) -> Result<gpu_allocator::vulkan::Allocation, gpu_allocator::AllocationError> {
        self.submissions.collect(&self.device, &self.allocator);
        let first = self.allocator().allocate(desc);
        match first {
            Err(gpu_allocator::AllocationError::OutOfMemory)
                if self.deferred_destructions() > 0 =>
            {
                if let Err(e) = self.wait_all() {
                    tracing::warn!("waiting for submissions before retrying an allocation: {e}");
                }
                self.allocator().allocate(desc)
            }
            other => other,
        }
    }
}

impl Drop for GpuContext {
    fn drop(&mut self) {
        // SAFETY: every resource holds an Arc to the context, so none is
        // alive now; after device_wait_idle nothing is executing. Order:
        // allocator (frees device memory) -> device objects -> device ->
        // messenger -> instance.
        unsafe {
            let _ = self.device.device_wait_idle();
            // What waited for submissions goes before the allocator.
            self.submissions.destroy(&self.device, &self.allocator);
            ManuallyDrop::drop(&mut self.allocator);
            self.device.destroy_sampler(self.nearest_sampler, None);
            lock_ignoring_poison(&self.compute_pipelines).clear();
            self.pipeline_cache.destroy(&self.device);
            self.device.destroy_device(None);
            if let Some((loader, messenger)) = self.messenger.take() {
                loader.destroy_debug_utils_messenger(messenger, None);
            }
            self.instance.destroy_instance(None);
        }
    }
}

/// Destroys a half-built instance when `GpuContext::new` fails early.
struct Partial {
    instance: Option<ash::Instance>,
    messenger: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
}

impl Drop for Partial {
    fn drop(&mut self) {
        // SAFETY: only objects not yet handed to a GpuContext remain here.
        unsafe {
            if let Some((loader, messenger)) = self.messenger.take() {
                loader.destroy_debug_utils_messenger(messenger, None);
            }
            if let Some(instance) = self.instance.take() {
                instance.destroy_instance(None);
            }
        }
    }
}

struct ChosenDevice {
    physical_device: vk::PhysicalDevice,
    queue_family_index: u32,
    info: AdapterInfo,
}

fn instance_extension_names(
    entry: &ash::Entry,
    with_validation_layer: bool,
) -> Result<Vec<&'static CStr>, GpuError> {
    let mut available = unsafe { entry.enumerate_instance_extension_properties(None) }
        .map_err(vk_err("vkEnumerateInstanceExtensionProperties"))?;
    if with_validation_layer {
        available.extend(
            unsafe { entry.enumerate_instance_extension_properties(Some(VALIDATION_LAYER)) }
                .map_err(vk_err("vkEnumerateInstanceExtensionProperties"))?,
        );
    }
    let has = |name: &CStr| {
        available
            .iter()
            .any(|ext| ext.extension_name_as_c_str() == Ok(name))
    };
    Ok([
        ash::ext::debug_utils::NAME,
        ash::ext::validation_features::NAME,
    ]
    .into_iter()
    .filter(|name| has(name))
    .collect())
}

/// Discrete > integrated > virtual > CPU > other; among equals the first.
fn type_rank(device_type: vk::PhysicalDeviceType) -> u32 {
    match device_type {
        vk::PhysicalDeviceType::DISCRETE_GPU => 4,
        vk::PhysicalDeviceType::INTEGRATED_GPU => 3,
        vk::PhysicalDeviceType::VIRTUAL_GPU => 2,
        vk::PhysicalDeviceType::CPU => 1,
        _ => 0,
    }
}

fn choose_physical_device(
    instance: &ash::Instance,
    wanted: Option<&str>,
    origin: &'static str,
) -> Result<ChosenDevice, GpuError> {
    let devices = unsafe { instance.enumerate_physical_devices() }
        .map_err(vk_err("vkEnumeratePhysicalDevices"))?;
    let mut candidates = Vec::new();
    let mut rejected = Vec::new();
    for physical_device in devices {
        let mut driver = vk::PhysicalDeviceDriverProperties::default();
        let mut props2 = vk::PhysicalDeviceProperties2::default().push_next(&mut driver);
        // SAFETY: the device comes from this instance; Vulkan 1.1+ core call.
        unsafe { instance.get_physical_device_properties2(physical_device, &mut props2) };
        let props = props2.properties;
        let name = props
            .device_name_as_c_str()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|_| "<unnamed>".into());
        if props.api_version < vk::API_VERSION_1_2 {
            rejected.push(format!("{name} (Vulkan < 1.2)"));
            continue;
        }
        let mut vulkan12 = vk::PhysicalDeviceVulkan12Features::default();
        let mut features2 = vk::PhysicalDeviceFeatures2::default().push_next(&mut vulkan12);
        // SAFETY: Vulkan 1.1+ core query on an enumerated physical device.
        unsafe { instance.get_physical_device_features2(physical_device, &mut features2) };
        if vulkan12.timeline_semaphore != vk::TRUE {
            rejected.push(format!("{name} (no timeline semaphores)"));
            continue;
        }
        let families =
            unsafe { instance.get_physical_device_queue_family_properties(physical_device) };
        // Prefer a family that does graphics too, so a renderer can share it.
        let family = families
            .iter()
            .enumerate()
            .filter(|(_, f)| f.queue_flags.contains(vk::QueueFlags::COMPUTE))
            .max_by_key(|(_, f)| f.queue_flags.contains(vk::QueueFlags::GRAPHICS));
        let Some((family_index, family)) = family else {
            rejected.push(format!("{name} (no compute queue)"));
            continue;
        };
        let limits = props.limits;
        // SAFETY: plain query on an enumerated physical device.
        let memory = unsafe { instance.get_physical_device_memory_properties(physical_device) };
        let device_local_heap_bytes = memory.memory_heaps
            [..memory.memory_heap_count.min(vk::MAX_MEMORY_HEAPS as u32) as usize]
            .iter()
            .filter(|h| h.flags.contains(vk::MemoryHeapFlags::DEVICE_LOCAL))
            .map(|h| h.size)
            .max()
            .unwrap_or(0);
        // SAFETY: plain query on an enumerated physical device.
        let features = unsafe { instance.get_physical_device_features(physical_device) };
        let info = AdapterInfo {
            name,
            device_type: props.device_type,
            api_version: (
                vk::api_version_major(props.api_version),
                vk::api_version_minor(props.api_version),
                vk::api_version_patch(props.api_version),
            ),
            driver_name: driver
                .driver_name_as_c_str()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            driver_info: driver
                .driver_info_as_c_str()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            max_push_constants_size_bytes: limits.max_push_constants_size,
            max_storage_buffer_range_bytes: limits.max_storage_buffer_range,
            max_uniform_buffer_range_bytes: limits.max_uniform_buffer_range,
            max_image_dimension_3d: limits.max_image_dimension3_d,
            device_local_heap_bytes,
            max_per_stage_storage_images: limits.max_per_stage_descriptor_storage_images,
            max_per_stage_sampled_images: limits
                .max_per_stage_descriptor_sampled_images
                .min(limits.max_per_stage_descriptor_samplers),
            max_compute_work_group_invocations: limits.max_compute_work_group_invocations,
            max_compute_work_group_count: limits.max_compute_work_group_count,
            timestamp_period_ns: limits.timestamp_period,
            timestamp_valid_bits: family.timestamp_valid_bits,
            storage_image_write_without_format: features.shader_storage_image_write_without_format
                == vk::TRUE,
            driver_key: DriverKey {
                vendor_id: props.vendor_id,
                device_id: props.device_id,
                pipeline_cache_uuid: props.pipeline_cache_uuid,
            },
        };
        candidates.push(ChosenDevice {
            physical_device,
            // Queue family counts are u32 in Vulkan, so the index fits.
            queue_family_index: family_index as u32,
            info,
        });
    }
    let listed: Vec<(&str, vk::PhysicalDeviceType)> = candidates
        .iter()
        .map(|c| (c.info.name.as_str(), c.info.device_type))
        .collect();
    let Some(i) = pick_adapter(&listed, wanted) else {
        return Err(match wanted {
            Some(wanted) => {
                let available = candidates
                    .iter()
                    .map(|c| c.info.name.clone())
                    .chain(rejected.iter().cloned())
                    .collect::<Vec<_>>()
                    .join(", ");
                GpuError::AdapterNotFound {
                    wanted: wanted.to_owned(),
                    origin,
                    available: if available.is_empty() {
                        "none".into()
                    } else {
                        available
                    },
                }
            }
            None => GpuError::NoDevice {
                detail: if rejected.is_empty() {
                    String::new()
                } else {
                    format!(" (found but unusable: {})", rejected.join(", "))
                },
            },
        });
    };
    Ok(candidates.swap_remove(i))
}

/// Which of the usable adapters (name, type, in the loader's order) to
/// open: the first whose name contains `wanted` (any case), else the best
/// type by [`type_rank`], the first listed among equals.
fn pick_adapter(
    adapters: &[(&str, vk::PhysicalDeviceType)],
    wanted: Option<&str>,
) -> Option<usize> {
    match wanted {
        Some(wanted) => {
            let needle = wanted.to_lowercase();
            adapters
                .iter()
                .position(|(name, _)| name.to_lowercase().contains(&needle))
        }
        // max_by_key returns the last maximum; reverse so the first wins ties.
        None => (0..adapters.len())
            .rev()
            .max_by_key(|&i| type_rank(adapters[i].1)),
    }
}

fn messenger_create_info<'a>(user_data: *mut c_void) -> vk::DebugUtilsMessengerCreateInfoEXT<'a> {
    vk::DebugUtilsMessengerCreateInfoEXT::default()
        .message_severity(
            vk::DebugUtilsMessageSeverityFlagsEXT::WARNING
                | vk::DebugUtilsMessageSeverityFlagsEXT::ERROR,
        )
        .message_type(
            vk::DebugUtilsMessageTypeFlagsEXT::GENERAL
                | vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION
                | vk::DebugUtilsMessageTypeFlagsEXT::PERFORMANCE,
        )
        .pfn_user_callback(Some(debug_callback))
        .user_data(user_data)
}

/// Counts and stores every warning/error, and logs it. Must not unwind.
unsafe extern "system" fn debug_callback(
    severity: vk::DebugUtilsMessageSeverityFlagsEXT,
    message_type: vk::DebugUtilsMessageTypeFlagsEXT,
    data: *const vk::DebugUtilsMessengerCallbackDataEXT<'_>,
    user_data: *mut c_void,
) -> vk::Bool32 {
    // SAFETY: the loader passes valid callback data for the duration of the
    // call; user_data is the ValidationLog the context keeps alive.
    let text = unsafe {
        data.as_ref()
            .and_then(|d| d.message_as_c_str())
            .map(|m| m.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let message = format!("[{severity:?} {message_type:?}] {text}");
    if severity.contains(vk::DebugUtilsMessageSeverityFlagsEXT::ERROR) {
        tracing::error!(target: "vulkan", "{message}");
    } else {
        tracing::warn!(target: "vulkan", "{message}");
    }
    if let Some(log) = unsafe { (user_data as *const ValidationLog).as_ref() } {
        log.record(message);
    }
    // VK_FALSE: do not abort the call that triggered the message.
    vk::FALSE
}

pub(crate) fn lock_ignoring_poison<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic while holding one of these locks leaves no broken invariant
    // (the data is handles / a message list), so keep going.
    mutex
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;
    use vk::PhysicalDeviceType as T;

    #[test]
    fn the_best_device_type_wins_and_the_first_among_equals() {
        // A GPU machine whose loader also lists lavapipe, in either order.
        let h100 = ("NVIDIA H100 80GB HBM3", T::DISCRETE_GPU);
        let lvp = ("llvmpipe (LLVM 15.0.6, 256 bits)", T::CPU);
        assert_eq!(pick_adapter(&[lvp, h100], None), Some(1));
        assert_eq!(pick_adapter(&[h100, lvp], None), Some(0));
        // Discrete > integrated > virtual > CPU.
        let igpu = ("Intel(R) UHD Graphics 770", T::INTEGRATED_GPU);
        let virt = ("Virtio-GPU Venus", T::VIRTUAL_GPU);
        assert_eq!(pick_adapter(&[lvp, virt, igpu], None), Some(2));
        assert_eq!(pick_adapter(&[lvp, igpu, h100], None), Some(2));
        assert_eq!(pick_adapter(&[lvp, virt], None), Some(1));
        // Two equal GPUs: the loader's first.
        let second = ("NVIDIA H100 (second)", T::DISCRETE_GPU);
        assert_eq!(pick_adapter(&[lvp, h100, second], None), Some(1));
        // Only lavapipe: it is chosen (the callers decide whether a CPU
        // driver is worth it); nothing usable: none.
        assert_eq!(pick_adapter(&[lvp], None), Some(0));
        assert_eq!(pick_adapter(&[], None), None);
    }

    #[test]
    fn a_named_adapter_matches_by_substring_in_any_case() {
        let h100 = ("NVIDIA H100 80GB HBM3", T::DISCRETE_GPU);
        let lvp = ("llvmpipe (LLVM 15.0.6, 256 bits)", T::CPU);
        assert_eq!(pick_adapter(&[h100, lvp], Some("LLVMpipe")), Some(1));
        assert_eq!(pick_adapter(&[lvp, h100], Some("h100")), Some(1));
        assert_eq!(pick_adapter(&[lvp, h100], Some("radeon")), None);
    }
}
