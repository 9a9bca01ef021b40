//! GPU infrastructure on lavapipe: context creation, staged 3-D upload and
//! readback in slabs, a compute dispatch end to end, timestamps, and the
//! validation-message accounting the other GPU tests rely on.

mod gpu_support;

use std::sync::Arc;

use ash::vk;
use gpu_allocator::MemoryLocation;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use volpaint::gpu::gpu_data::CopyParams;
use volpaint::gpu::pipeline_cache::{self, DriverKey, PipelineCacheLocation};
use volpaint::gpu::{
    shaders, workgroup_count, BindingKind, Buffer, ComputePipeline, Descriptor, GpuContext,
    GpuError, GpuOptions, Image3d, ImageState, Staging, TexelFormat, Timestamps,
    DEFAULT_STAGING_BYTES,
};

use gpu_support::{assert_no_validation_messages, context};

/// Odd sizes: not multiples of the 8×8×2 workgroup, a single-voxel column,
/// and a slice larger than the small staging sizes below.
const SHAPES: [[u32; 3]; 3] = [[181, 217, 3], [1, 1, 37], [5, 3, 2]];
/// Staging sizes: smaller than a row of the big shape (one row per slab, or
/// rows split across slabs), a few rows, and the default (one slab).
const STAGING_BYTES: [u64; 3] = [64, 1000, DEFAULT_STAGING_BYTES];
const COPY_TEST_LOCAL_SIZE: [u32; 3] = [8, 8, 2];

fn random_bytes(len: usize, seed: u64) -> Vec<u8> {
    let mut rng = Pcg64::seed_from_u64(seed);
    (0..len).map(|_| rng.random()).collect()
}

/// Finite, normal f32 values of both signs, so `× 2` is exact and no
/// denormal flushing can interfere.
fn random_f32(len: usize, seed: u64) -> Vec<f32> {
    let mut rng = Pcg64::seed_from_u64(seed);
    (0..len)
        .map(|_| rng.random_range(-1000.0f32..1000.0))
        .collect()
}

fn voxel_count(dims: [u32; 3]) -> usize {
    dims.iter().map(|&d| d as usize).product()
}

#[test]
fn context_selects_lavapipe_and_reports_limits() {
    let ctx = context();
    let adapter = ctx.adapter().clone();
    if std::env::var_os("VOLPAINT_REAL_GPU").is_none() {
        assert!(
            adapter.name.contains("llvmpipe"),
            "adapter {:?}",
            adapter.name
        );
        assert!(
            gpu_support::logs().contains("llvmpipe"),
            "adapter name not logged"
        );
    }
    assert!(
        adapter.api_version >= (1, 2, 0),
        "{:?}",
        adapter.api_version
    );
    // The Vulkan spec's guaranteed minimums.
    assert!(adapter.max_push_constants_size_bytes >= 128);
    assert!(adapter.max_storage_buffer_range_bytes >= 1 << 27);
    assert!(adapter.max_image_dimension_3d >= 256);
    assert!(adapter.max_compute_work_group_invocations >= 128);
    let logs = gpu_support::logs();
    for limit in [
        "max_push_constants_size_bytes",
        "max_storage_buffer_range_bytes",
        "max_image_dimension_3d",
        "max_compute_work_group_invocations",
    ] {
        assert!(logs.contains(limit), "{limit} not logged");
    }
    let log = Arc::clone(ctx.validation_log());
    drop(ctx);
    // Destruction (device, messenger, instance) is validation-clean too.
    assert_no_validation_messages(&log);
}

#[test]
fn validation_messages_are_counted() {
    // Proves the messenger counts what the layer would report, so the
    // zero-message assertions in the other tests mean something.
    let ctx = context();
    assert_eq!(ctx.validation_log().count(), 0);
    ctx.submit_debug_message(
        vk::DebugUtilsMessageSeverityFlagsEXT::WARNING,
        "injected warning",
    );
    ctx.submit_debug_message(
        vk::DebugUtilsMessageSeverityFlagsEXT::ERROR,
        "injected error",
    );
    assert_eq!(ctx.validation_log().count(), 2);
    let messages = ctx.validation_log().messages();
    assert!(messages[0].contains("injected warning"), "{messages:?}");
    assert!(messages[1].contains("injected error"), "{messages:?}");
}

#[test]
fn unknown_adapter_is_a_clear_error() {
    gpu_support::init();
    let options = GpuOptions {
        validation: true,
        adapter: Some("no-such-adapter-xyz".into()),
        ..Default::default()
    };
    match GpuContext::new(&options) {
        Err(e @ GpuError::AdapterNotFound { .. }) => {
            let text = e.to_string();
            assert!(text.contains("no-such-adapter-xyz"), "{text}");
            if std::env::var_os("VOLPAINT_REAL_GPU").is_none() {
                assert!(
                    text.contains("llvmpipe"),
                    "available adapters not listed: {text}"
                );
            }
        }
        other => panic!("expected AdapterNotFound, got {other:?}"),
    }
    // Choosing by a substring works, case-insensitively.
    let name = context().adapter().name.clone();
    let wanted = name[..name.len().min(4)].to_uppercase();
    let ctx = GpuContext::new(&GpuOptions {
        validation: true,
        adapter: Some(wanted),
        ..Default::default()
    })
    .expect("adapter chosen by name prefix");
    assert_eq!(ctx.adapter().name, name);
}

#[test]
fn image_upload_and_readback_round_trip_in_slabs() {
    let ctx = context();
    let formats = [
        TexelFormat::R8Unorm,
        TexelFormat::R16Unorm,
        TexelFormat::R32Float,
        TexelFormat::Rgba8Unorm,
    ];
    for (f, format) in formats.into_iter().enumerate() {
        for (s, dims) in SHAPES.into_iter().enumerate() {
            for staging_bytes in STAGING_BYTES {
                let len = voxel_count(dims) * format.bytes_per_texel();
                let data = random_bytes(len, (f * 10 + s) as u64);
                let mut image = Image3d::new(
                    &ctx,
                    "round trip",
                    format,
                    dims,
                    vk::ImageUsageFlags::SAMPLED,
                )
                .expect("image");
                let mut staging = Staging::new(&ctx, staging_bytes);
                staging.upload_image_3d(&mut image, &data).expect("upload");
                assert_eq!(image.state(), ImageState::SHADER_READ);
                let back = staging.readback_image_3d(&mut image).expect("readback");
                // Readback restores the layout, so sampled descriptors stay valid.
                assert_eq!(image.state(), ImageState::SHADER_READ);
                // Transfers copy bits: exact equality.
                assert!(
                    back == data,
                    "{format:?} {dims:?} staging {staging_bytes}: round trip differs"
                );
            }
        }
    }
    let wrong = Image3d::new(
        &ctx,
        "size check",
        TexelFormat::R8Unorm,
        [4, 4, 4],
        vk::ImageUsageFlags::SAMPLED,
    )
    .and_then(|mut image| Staging::new(&ctx, 1024).upload_image_3d(&mut image, &[0; 63]));
    assert!(
        matches!(wrong, Err(GpuError::SizeMismatch { .. })),
        "{wrong:?}"
    );
    let log = Arc::clone(ctx.validation_log());
    drop(ctx);
    assert_no_validation_messages(&log);
}

#[test]
fn buffer_upload_and_readback_round_trip_in_chunks() {
    let ctx = context();
    let data = random_bytes(10_007, 7);
    let buffer = Buffer::new(
        &ctx,
        "ssbo round trip",
        data.len() as u64 + 16,
        vk::BufferUsageFlags::STORAGE_BUFFER
            | vk::BufferUsageFlags::TRANSFER_DST
            | vk::BufferUsageFlags::TRANSFER_SRC,
        MemoryLocation::GpuOnly,
    )
    .expect("buffer");
    let mut staging = Staging::new(&ctx, 1000);
    staging.upload_buffer(&buffer, 16, &data).expect("upload");
    let back = staging
        .readback_buffer(&buffer, 16, data.len())
        .expect("readback");
    assert!(back == data, "buffer round trip differs");
    let past_end = staging.upload_buffer(&buffer, 17, &data);
    assert!(
        matches!(past_end, Err(GpuError::SizeMismatch { .. })),
        "{past_end:?}"
    );
    let log = Arc::clone(ctx.validation_log());
    drop((buffer, staging, ctx));
    assert_no_validation_messages(&log);
}

/// Uploads `data` as a `format` volume, runs copy_test.comp (out = texel[channel]
/// × 2) and returns the R32F result plus the dispatch time in ns.
fn run_copy_test(
    ctx: &Arc<GpuContext>,
    format: TexelFormat,
    dims: [u32; 3],
    data: &[u8],
    channel: i32,
    staging_bytes: u64,
) -> (Vec<f32>, f64) {
    let mut volume = Image3d::new(
        ctx,
        "copy test volume",
        format,
        dims,
        vk::ImageUsageFlags::SAMPLED,
    )
    .expect("volume image");
    let mut out = Image3d::new(
        ctx,
        "copy test output",
        TexelFormat::R32Float,
        dims,
        vk::ImageUsageFlags::STORAGE,
    )
    .expect("output image");
    let mut staging = Staging::new(ctx, staging_bytes);
    staging.upload_image_3d(&mut volume, data).expect("upload");

    let pipeline = ComputePipeline::new(
        ctx,
        "copy test",
        &shaders::COPY_TEST,
        &[BindingKind::SampledImage, BindingKind::StorageImage],
        std::mem::size_of::<CopyParams>() as u32,
        1,
    )
    .expect("pipeline");
    let set = pipeline
        .create_set(&[
            Descriptor::SampledImage(&volume),
            Descriptor::StorageImage(&out),
        ])
        .expect("descriptor set");
    let params = CopyParams {
        dims: dims.map(|d| d as i32),
        scale: 2.0,
        channel,
    };
    let timestamps = Timestamps::new(ctx, "copy test timestamps", 2).expect("timestamps");
    ctx.submit_one_shot("copy test dispatch", |cmd| {
        timestamps.cmd_reset(cmd);
        out.cmd_transition(cmd, ImageState::COMPUTE_WRITE);
        timestamps.cmd_write(cmd, vk::PipelineStageFlags::TOP_OF_PIPE, 0);
        let groups = workgroup_count(dims, COPY_TEST_LOCAL_SIZE);
        pipeline.cmd_dispatch(cmd, Some(set), bytemuck::bytes_of(&params), groups)?;
        timestamps.cmd_write(cmd, vk::PipelineStageFlags::COMPUTE_SHADER, 1);
        Ok::<_, GpuError>(())
    })
    .expect("submit")
    .expect("record");
    let ns = timestamps.read_ns().expect("timestamps");
    let bytes = staging.readback_image_3d(&mut out).expect("readback");
    let values = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    (values, ns[1] - ns[0])
}

#[test]
fn dispatch_doubles_r32f_volume_exactly() {
    let ctx = context();
    for (s, dims) in SHAPES.into_iter().enumerate() {
        let values = random_f32(voxel_count(dims), 100 + s as u64);
        let (out, dispatch_ns) = run_copy_test(
            &ctx,
            TexelFormat::R32Float,
            dims,
            bytemuck::cast_slice(&values),
            0,
            1000,
        );
        assert!(dispatch_ns > 0.0, "dispatch time {dispatch_ns} ns");
        eprintln!("copy_test {dims:?}: dispatch {:.3} ms", dispatch_ns * 1e-6);
        for (i, (&o, &v)) in out.iter().zip(&values).enumerate() {
            // texelFetch of R32F returns the stored bits; × 2 is exact for
            // normal floats far from overflow. Bitwise equality.
            assert_eq!(
                o.to_bits(),
                (v * 2.0).to_bits(),
                "{dims:?} voxel {i}: {o} vs 2×{v}"
            );
        }
    }
    let log = Arc::clone(ctx.validation_log());
    drop(ctx);
    assert_no_validation_messages(&log);
}

#[test]
fn dispatch_reads_unorm_volumes_and_channels() {
    let ctx = context();
    let dims = [181, 217, 3];
    let n = voxel_count(dims);
    let mut max_rel_err = 0.0f64;
    let cases: [(TexelFormat, i32, f64); 3] = [
        (TexelFormat::R8Unorm, 0, 255.0),
        (TexelFormat::R16Unorm, 0, 65535.0),
        (TexelFormat::Rgba8Unorm, 2, 255.0),
    ];
    for (format, channel, max_code) in cases {
        let data = random_bytes(n * format.bytes_per_texel(), 200);
        let (out, _) = run_copy_test(&ctx, format, dims, &data, channel, 4096);
        for (i, &o) in out.iter().enumerate() {
            let code = match format {
                TexelFormat::R8Unorm => f64::from(data[i]),
                TexelFormat::R16Unorm => {
                    f64::from(u16::from_le_bytes([data[2 * i], data[2 * i + 1]]))
                }
                _ => f64::from(data[4 * i + channel as usize]),
            };
            let expected = 2.0 * code / max_code;
            let err = (f64::from(o) - expected).abs();
            if expected > 0.0 {
                max_rel_err = max_rel_err.max(err / expected);
            }
            // The spec defines UNORM → float as c / (2^b − 1); a driver may
            // compute it as c × (1 / (2^b − 1)), two f32 roundings, so allow
            // 2 ulp of the result (× 2 itself is exact). Zero maps exactly.
            let tolerance = 2.0 * f64::from(f32::EPSILON) * expected;
            assert!(err <= tolerance, "{format:?} voxel {i}: {o} vs {expected}");
        }
    }
    eprintln!("UNORM conversion: max relative error {max_rel_err:e}");
    let log = Arc::clone(ctx.validation_log());
    drop(ctx);
    assert_no_validation_messages(&log);
}

#[test]
fn synchronization_validation_reports_a_missing_barrier() {
    // Two copies into the same image region with no barrier between them:
    // a write-after-write hazard that only synchronization validation sees.
    // Proves it is enabled (the other tests' zero counts include it).
    let ctx = context();
    let mut image = Image3d::new(
        &ctx,
        "hazard",
        TexelFormat::R8Unorm,
        [4, 4, 4],
        vk::ImageUsageFlags::SAMPLED,
    )
    .expect("image");
    let mut source = Buffer::new(
        &ctx,
        "hazard source",
        64,
        vk::BufferUsageFlags::TRANSFER_SRC,
        MemoryLocation::CpuToGpu,
    )
    .expect("buffer");
    source.write(0, &[7; 64]).expect("write");
    let to_transfer = ImageState {
        layout: vk::ImageLayout::TRANSFER_DST_OPTIMAL,
        stage: vk::PipelineStageFlags::TRANSFER,
        access: vk::AccessFlags::TRANSFER_WRITE,
    };
    let region = vk::BufferImageCopy {
        image_subresource: vk::ImageSubresourceLayers {
            aspect_mask: vk::ImageAspectFlags::COLOR,
            mip_level: 0,
            base_array_layer: 0,
            layer_count: 1,
        },
        image_extent: vk::Extent3D {
            width: 4,
            height: 4,
            depth: 4,
        },
        ..Default::default()
    };
    ctx.submit_one_shot("hazard", |cmd| {
        image.cmd_transition(cmd, to_transfer);
        for _ in 0..2 {
            // SAFETY: valid handles and region; the missing barrier is the point.
            unsafe {
                ctx.device().cmd_copy_buffer_to_image(
                    cmd,
                    source.raw(),
                    image.raw(),
                    vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                    &[region],
                )
            };
        }
    })
    .expect("submit");
    let messages = ctx.validation_log().messages();
    assert!(
        messages
            .iter()
            .any(|m| m.contains("SYNC-HAZARD-WRITE-AFTER-WRITE") && m.contains("hazard")),
        "expected a named write-after-write hazard, got {messages:?}"
    );
}

/// GPU time may exceed the wall time it lies within only through the two
/// clocks disagreeing: timestampPeriod is nominal (1% covers any real
/// oscillator's drift many times over) and each timestamp is quantised to one
/// tick (≤ 2 ticks per slab, a few µs here at most; 0.1 ms covers it).
const GPU_WITHIN_WALL_REL: f64 = 0.01;
const GPU_WITHIN_WALL_ABS_S: f64 = 1e-4;

/// Staged image transfers report GPU timestamp seconds next to their wall
/// time: present wherever the queue has timestamps (lavapipe does), positive,
/// and not above the wall time of the call; one slab and many.
#[test]
fn staged_transfers_time_with_gpu_timestamps() {
    let ctx = context();
    let has_timestamps = ctx.adapter().timestamp_valid_bits > 0;
    if std::env::var_os("VOLPAINT_REAL_GPU").is_none() {
        assert!(has_timestamps, "lavapipe reports timestamps");
    }
    let dims = [181, 217, 3];
    let data = random_bytes(voxel_count(dims) * 2, 77);
    // 1000 bytes: two rows per slab, 327 slabs; the default: one slab.
    for staging_bytes in [1000, DEFAULT_STAGING_BYTES] {
        let mut image = Image3d::new(
            &ctx,
            "timed transfer",
            TexelFormat::R16Unorm,
            dims,
            vk::ImageUsageFlags::SAMPLED,
        )
        .expect("image");
        let mut staging = Staging::new(&ctx, staging_bytes);
        let up = staging
            .upload_image_3d_timed(&mut image, &data)
            .expect("upload");
        let (back, down) = staging
            .readback_image_3d_timed(&mut image)
            .expect("readback");
        assert!(back == data, "round trip with staging {staging_bytes}");
        for (what, t) in [("upload", up), ("readback", down)] {
            eprintln!("{what}, staging {staging_bytes} B: {t:?}");
            assert!(t.wall_s > 0.0, "{what}: {t:?}");
            match t.gpu_s {
                None => assert!(!has_timestamps, "{what}: no GPU time: {t:?}"),
                Some(gpu_s) => {
                    assert!(has_timestamps, "{what}: GPU time without timestamps");
                    assert!(gpu_s > 0.0, "{what}: {t:?}");
                    assert!(
                        gpu_s <= t.wall_s * (1.0 + GPU_WITHIN_WALL_REL) + GPU_WITHIN_WALL_ABS_S,
                        "{what}: GPU time above wall time: {t:?}"
                    );
                }
            }
        }
    }
    let log = Arc::clone(ctx.validation_log());
    drop(ctx);
    assert_no_validation_messages(&log);
}

/// Not a pass/fail test: prints upload, dispatch and readback times for a
/// 256³ volume. `cargo test --test gpu_context -- --ignored --nocapture`.
#[test]
#[ignore = "timing report, run explicitly"]
fn timing_256_cubed() {
    let ctx = context();
    let dims = [256, 256, 256];
    let data = random_bytes(voxel_count(dims) * 2, 300);
    // Warm-up: the first dispatch after pipeline creation is slow on lavapipe.
    let _ = run_copy_test(
        &ctx,
        TexelFormat::R16Unorm,
        [8, 8, 8],
        &data[..1024],
        0,
        DEFAULT_STAGING_BYTES,
    );
    let mut volume = Image3d::new(
        &ctx,
        "timing volume",
        TexelFormat::R16Unorm,
        dims,
        vk::ImageUsageFlags::SAMPLED,
    )
    .expect("image");
    let mut staging = Staging::new(&ctx, DEFAULT_STAGING_BYTES);
    let upload = staging
        .upload_image_3d_timed(&mut volume, &data)
        .expect("upload");
    let start = std::time::Instant::now();
    let (out, dispatch_ns) = run_copy_test(
        &ctx,
        TexelFormat::R16Unorm,
        dims,
        &data,
        0,
        DEFAULT_STAGING_BYTES,
    );
    let total_s = start.elapsed().as_secs_f64();
    assert_eq!(out.len(), voxel_count(dims));
    eprintln!(
        "256³ on {}: R16 upload (32 MiB) {:.3} s wall, {:.3} s GPU timestamps; copy_test \
         dispatch {:.3} s (GPU timestamps); upload + dispatch + R32F readback (64 MiB) {:.3} s wall",
        ctx.adapter().name,
        upload.wall_s,
        upload.gpu_s.unwrap_or(f64::NAN),
        dispatch_ns * 1e-9,
        total_s
    );
    let log = Arc::clone(ctx.validation_log());
    drop((volume, staging, ctx));
    assert_no_validation_messages(&log);
}

/// A context on `dir`'s cache file that builds one compute pipeline.
fn context_with_cache(dir: &std::path::Path) -> Arc<GpuContext> {
    gpu_support::init();
    let ctx = GpuContext::new(&GpuOptions {
        validation: true,
        pipeline_cache: PipelineCacheLocation::Dir(dir.to_owned()),
        ..Default::default()
    })
    .expect("context");
    ComputePipeline::new(
        &ctx,
        "cache test",
        &shaders::COPY_TEST,
        &[BindingKind::SampledImage, BindingKind::StorageImage],
        std::mem::size_of::<CopyParams>() as u32,
        1,
    )
    .expect("pipeline");
    ctx
}

/// Vulkan's version-one pipeline-cache header for `key`, as a driver
/// writes it at the start of its data.
fn vulkan_header(key: &DriverKey) -> Vec<u8> {
    let mut d = Vec::new();
    for word in [32u32, 1, key.vendor_id, key.device_id] {
        d.extend_from_slice(&word.to_le_bytes());
    }
    d.extend_from_slice(&key.pipeline_cache_uuid);
    d
}

#[test]
fn pipeline_cache_file_is_used_only_when_intact_and_for_this_driver() {
    let dir = tempfile::tempdir().unwrap();
    let ctx = context_with_cache(dir.path());
    let stats = ctx.pipeline_cache_stats();
    let key = ctx.adapter().driver_key;
    let file = dir.path().join(key.file_name());
    assert_eq!(stats.file.as_deref(), Some(file.as_path()));
    assert_eq!(stats.pipelines_built, 1);
    assert!(stats.build_seconds > 0.0);
    assert_eq!(stats.loaded_bytes, 0, "nothing on disk yet");
    let keeps = stats.driver_keeps_pipelines();
    let log = Arc::clone(ctx.validation_log());
    drop(ctx);
    assert_no_validation_messages(&log);
    // A driver that caches pipelines gets them back on the next start; one
    // that reports only its header (lavapipe 22) gets no file at all.
    assert_eq!(file.exists(), keeps, "driver_bytes {}", stats.driver_bytes);
    if keeps {
        let ctx = context_with_cache(dir.path());
        assert!(ctx.pipeline_cache_stats().loaded_bytes > 32);
    }

    // A well-formed file for this driver reaches it (header-only data is
    // what every driver must accept) ...
    let valid = pipeline_cache::encode(&vulkan_header(&key));
    std::fs::write(&file, &valid).unwrap();
    let ctx = context_with_cache(dir.path());
    assert_eq!(ctx.pipeline_cache_stats().loaded_bytes, 32);
    let log = Arc::clone(ctx.validation_log());
    drop(ctx);
    assert_no_validation_messages(&log);

    // ... while damaged files and other drivers' data never do, and the
    // context still works.
    let mut flipped = valid.clone();
    *flipped.last_mut().unwrap() ^= 0x40;
    let mut other_driver_key = key;
    other_driver_key.pipeline_cache_uuid[15] ^= 1;
    let other_driver = pipeline_cache::encode(&vulkan_header(&other_driver_key));
    let damaged: [(&str, &[u8]); 5] = [
        ("truncated", &valid[..valid.len() - 5]),
        ("bit flip", &flipped),
        ("another driver's data", &other_driver),
        ("raw driver data", &vulkan_header(&key)),
        ("empty", b""),
    ];
    for (what, bytes) in damaged {
        std::fs::write(&file, bytes).unwrap();
        let ctx = context_with_cache(dir.path());
        let stats = ctx.pipeline_cache_stats();
        assert_eq!(stats.loaded_bytes, 0, "{what}");
        assert_eq!(stats.pipelines_built, 1, "{what}");
        let log = Arc::clone(ctx.validation_log());
        drop(ctx);
        assert_no_validation_messages(&log);
    }
}

#[test]
fn identical_compute_pipelines_are_compiled_once_per_context() {
    let ctx = context();
    let make = |specialization: &[u32]| {
        ComputePipeline::new_specialized(
            &ctx,
            "copy test",
            &shaders::COPY_TEST,
            &[BindingKind::SampledImage, BindingKind::StorageImage],
            std::mem::size_of::<CopyParams>() as u32,
            1,
            specialization,
        )
        .expect("pipeline")
    };
    let before = ctx.pipeline_cache_stats();
    let first = make(&[]);
    let again = make(&[]);
    let other = make(&[7]);
    let after = ctx.pipeline_cache_stats();
    assert_eq!(
        after.pipelines_built - before.pipelines_built,
        2,
        "[] once, [7] once"
    );
    assert_eq!(after.pipelines_reused - before.pipelines_reused, 1);
    drop((first, again, other));
    // A pipeline whose users all dropped is still served from the store,
    // and the shared pipeline computes what a fresh one does.
    let dims = [5, 3, 2];
    let values = random_f32(voxel_count(dims), 9);
    let (out, _) = run_copy_test(
        &ctx,
        TexelFormat::R32Float,
        dims,
        bytemuck::cast_slice(&values),
        0,
        DEFAULT_STAGING_BYTES,
    );
    assert_eq!(
        ctx.pipeline_cache_stats().pipelines_built,
        after.pipelines_built
    );
    for (o, v) in out.iter().zip(&values) {
        assert_eq!(o.to_bits(), (v * 2.0).to_bits());
    }
    let log = Arc::clone(ctx.validation_log());
    drop(ctx);
    assert_no_validation_messages(&log);
}

/// A timeline semaphore the test signals from the host, so a submission
/// that waits on it stays in flight for as long as the test wants.
struct HostGate {
    ctx: Arc<GpuContext>,
    semaphore: vk::Semaphore,
}

impl HostGate {
    fn new(ctx: &Arc<GpuContext>) -> HostGate {
        let mut timeline = vk::SemaphoreTypeCreateInfo::default()
            .semaphore_type(vk::SemaphoreType::TIMELINE)
            .initial_value(0);
        let info = vk::SemaphoreCreateInfo::default().push_next(&mut timeline);
        // SAFETY: valid create info on the context's device.
        let semaphore = unsafe { ctx.device().create_semaphore(&info, None) }.expect("semaphore");
        ctx.set_name(semaphore, "host gate");
        HostGate {
            ctx: Arc::clone(ctx),
            semaphore,
        }
    }

    fn wait(&self) -> volpaint::gpu::SemaphoreWait {
        volpaint::gpu::SemaphoreWait {
            semaphore: self.semaphore,
            value: 1,
            stage: vk::PipelineStageFlags::TRANSFER,
        }
    }

    fn open(&self) {
        let info = vk::SemaphoreSignalInfo::default()
            .semaphore(self.semaphore)
            .value(1);
        // SAFETY: the semaphore is ours; 1 is above its value of 0.
        unsafe { self.ctx.device().signal_semaphore(&info) }.expect("host signal");
    }
}

impl Drop for HostGate {
    fn drop(&mut self) {
        // Opened here too when an assertion failed first, so that a failing
        // test fails instead of waiting forever; then everything waiting on
        // the gate must be done before it goes.
        // SAFETY: the semaphore is ours.
        if unsafe {
            self.ctx
                .device()
                .get_semaphore_counter_value(self.semaphore)
        } == Ok(0)
        {
            self.open();
        }
        let _ = self.ctx.wait_all();
        // SAFETY: no submission waits on the semaphore any more.
        unsafe { self.ctx.device().destroy_semaphore(self.semaphore, None) };
    }
}

/// Records a copy of `from` into `to` and makes it visible to the host.
fn cmd_copy_for_host(ctx: &GpuContext, cmd: vk::CommandBuffer, from: &Buffer, to: &Buffer) {
    let region = vk::BufferCopy::default().size(from.size_bytes());
    let to_host = vk::BufferMemoryBarrier::default()
        .src_access_mask(vk::AccessFlags::TRANSFER_WRITE)
        .dst_access_mask(vk::AccessFlags::HOST_READ)
        .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
        .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
        .buffer(to.raw())
        .size(vk::WHOLE_SIZE);
    // SAFETY: cmd is recording; both buffers belong to ctx and are big enough.
    unsafe {
        ctx.device()
            .cmd_copy_buffer(cmd, from.raw(), to.raw(), &[region]);
        ctx.device().cmd_pipeline_barrier(
            cmd,
            vk::PipelineStageFlags::TRANSFER,
            vk::PipelineStageFlags::HOST,
            vk::DependencyFlags::empty(),
            &[],
            &[to_host],
            &[],
        );
    }
}

fn host_buffer(ctx: &Arc<GpuContext>, name: &str, data: &[u8], location: MemoryLocation) -> Buffer {
    let usage = vk::BufferUsageFlags::TRANSFER_SRC | vk::BufferUsageFlags::TRANSFER_DST;
    let mut buffer = Buffer::new(ctx, name, data.len() as u64, usage, location).expect("buffer");
    buffer.write(0, data).expect("write");
    buffer
}

/// The lifetime rule of `gpu::submission`: a buffer dropped while the
/// submission that reads it is in flight is destroyed only after that
/// submission completes (the validation layer reports a destroyed in-use
/// buffer, and the copy would read freed memory, if it were destroyed at
/// once).
#[test]
fn a_buffer_dropped_in_flight_is_destroyed_after_its_submission() {
    let ctx = context();
    let gate = HostGate::new(&ctx);
    let data = random_bytes(4096, 11);
    let source = host_buffer(&ctx, "in-flight source", &data, MemoryLocation::CpuToGpu);
    let target = host_buffer(
        &ctx,
        "in-flight target",
        &[0; 4096],
        MemoryLocation::GpuToCpu,
    );
    let before = ctx.deferred_destructions();
    let ((), id) = ctx
        .submit("copy behind the gate", &[gate.wait()], |cmd| {
            cmd_copy_for_host(&ctx, cmd, &source, &target)
        })
        .expect("submit");
    drop(source);
    assert!(!ctx.is_done(id), "the copy waits for the host gate");
    assert_eq!(
        ctx.deferred_destructions(),
        before + 1,
        "the dropped source waits for the submission"
    );
    gate.open();
    ctx.wait("copy behind the gate", id).expect("wait");
    assert!(ctx.is_done(id));
    assert_eq!(
        ctx.deferred_destructions(),
        0,
        "destroyed once it completed"
    );
    assert!(
        target.mapped().expect("mapped") == data,
        "the copy read the source"
    );
    // With nothing in flight, a drop destroys at once.
    drop(host_buffer(
        &ctx,
        "idle drop",
        &[1; 16],
        MemoryLocation::CpuToGpu,
    ));
    assert_eq!(ctx.deferred_destructions(), 0);
    let log = Arc::clone(ctx.validation_log());
    drop((gate, target, ctx));
    assert_no_validation_messages(&log);
}

/// A thread waiting for a submission holds no lock: another thread records
/// and submits meanwhile (with the queue lock held while waiting, the second
/// submit would block until the first completed, here: forever).
#[test]
fn waiting_for_a_submission_does_not_block_other_submissions() {
    use std::sync::mpsc;
    use std::time::Duration;
    let ctx = context();
    let gate = HostGate::new(&ctx);
    let first_source = host_buffer(&ctx, "first source", &[3; 256], MemoryLocation::CpuToGpu);
    let first_target = host_buffer(&ctx, "first target", &[0; 256], MemoryLocation::GpuToCpu);
    let ((), first) = ctx
        .submit("first, behind the gate", &[gate.wait()], |cmd| {
            cmd_copy_for_host(&ctx, cmd, &first_source, &first_target)
        })
        .expect("submit");
    let (waited_tx, waited_rx) = mpsc::channel();
    let waiter = {
        let ctx = Arc::clone(&ctx);
        std::thread::spawn(move || {
            let result = ctx.wait("first, behind the gate", first);
            let _ = waited_tx.send(result.is_ok());
        })
    };
    // Give the waiter time to block inside the wait.
    std::thread::sleep(Duration::from_millis(100));
    let (submitted_tx, submitted_rx) = mpsc::channel();
    let submitter = {
        let ctx = Arc::clone(&ctx);
        std::thread::spawn(move || {
            let source = host_buffer(&ctx, "second source", &[5; 256], MemoryLocation::CpuToGpu);
            let target = host_buffer(&ctx, "second target", &[0; 256], MemoryLocation::GpuToCpu);
            let submitted = ctx
                .submit("second", &[], |cmd| {
                    cmd_copy_for_host(&ctx, cmd, &source, &target)
                })
                .map(|((), id)| id);
            let _ = submitted_tx.send(submitted.is_ok());
            // Queue order: the second completes after the first.
            if let Ok(id) = submitted {
                ctx.wait("second", id).expect("wait second");
                assert!(target.mapped().expect("mapped").iter().all(|&b| b == 5));
            }
        })
    };
    let submitted = submitted_rx.recv_timeout(Duration::from_secs(20));
    let still_waiting = waited_rx.try_recv().is_err();
    gate.open();
    assert_eq!(
        submitted,
        Ok(true),
        "the second submit returned while the first was waited on"
    );
    assert!(
        still_waiting,
        "the first was still in flight while the second was submitted"
    );
    assert_eq!(waited_rx.recv_timeout(Duration::from_secs(20)), Ok(true));
    waiter.join().expect("waiter");
    submitter.join().expect("submitter");
    assert!(first_target
        .mapped()
        .expect("mapped")
        .iter()
        .all(|&b| b == 3));
    let log = Arc::clone(ctx.validation_log());
    drop((gate, first_source, first_target, ctx));
    assert_no_validation_messages(&log);
}
