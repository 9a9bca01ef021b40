//! `volpaint gpu-report`: the figures a real-GPU run is for, in one command
//! (tools/gpu-check.sh runs it beside the GPU tests): the adapter, whole-
//! volume classification per model, and PRE/POST frame times at two frame
//! sizes, written as `report.json` and `report.md`. Timing only: the
//! correctness checks against the CPU are the GPU tests'.

use crate::paint::phantom_strokes;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::classify::mlp::MlpParams;
use crate::classify::model::AnyClassifier;
use crate::classify::train::{train_material, LearnerChoice};
use crate::features::{FeatureSpec, Inputs};
use crate::gpu::bench::{bench_gpu, STANDARD_MODELS};
use crate::gpu::raycast::BRICK_VOXELS;
use crate::gpu::{
    BrickRanges, FullBricks, GpuClassifier, GpuClassifyOptions, GpuContext, GpuOptions, Material,
    OrbitCamera, PipelineCacheLocation, RayCaster, RenderSettings, WeightSource,
};
use crate::paint::PaintSession;
use crate::volume::phantom::{self, PhantomParams};
use crate::volume::Volume;

#[derive(Debug, clap::Args)]
pub struct GpuReportArgs {
    /// Folder for report.json and report.md (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Vulkan adapter (substring of its name); default: the best device.
    #[arg(long)]
    pub adapter: Option<String>,
    /// Edge of the phantom that is classified and rendered.
    #[arg(long, default_value_t = 256)]
    pub size: usize,
    /// Timed frames per render case (after one untimed frame).
    #[arg(long, default_value_t = 5)]
    pub frames: usize,
    /// Frame sizes, e.g. 512x512,1920x1080.
    #[arg(long, value_delimiter = ',', default_value = "512x512,1920x1080")]
    pub frame_sizes: Vec<String>,
    /// Smoke run (tests, lavapipe): 48³, one 128×96 frame size, 1 frame.
    #[arg(long)]
    pub quick: bool,
}

/// The adapter as the report names it.
#[derive(Debug, Serialize)]
struct AdapterReport {
    name: String,
    device_type: String,
    driver_name: String,
    driver_info: String,
    vulkan_version: String,
    timestamps: bool,
}

#[derive(Debug, Serialize)]
struct ClassifyRow {
    model: String,
    shader_path: String,
    voxels: usize,
    /// The classify dispatches (GPU timestamps), when the queue has them.
    dispatch_gpu_ms: Option<f64>,
    /// The classify submission, waited on (host clock).
    dispatch_wall_ms: f64,
    /// The whole classify call: set-up, dispatch, read-back.
    call_wall_ms: f64,
}

/// The default feature bank filtered on the device, and a bank MLP
/// classified from its images.
#[derive(Debug, Serialize)]
struct BankRow {
    /// "shared-memory tile" or "image loads" (z/y passes).
    passes: String,
    features: usize,
    voxels: usize,
    /// The extraction's passes (GPU timestamps) and its host wall time.
    extract_gpu_ms: Option<f64>,
    extract_wall_ms: f64,
    /// MLP (value + bank)-8-1 with the bank's images kept: the dispatch.
    classify_gpu_ms: Option<f64>,
    images_mib: f64,
    planes_mib: f64,
}

#[derive(Debug, Serialize)]
struct RenderRow {
    mode: String,
    model: String,
    max_opacity: f32,
    width: u32,
    height: u32,
    frames: usize,
    /// Best and median frame time: GPU timestamps of the draw when the
    /// queue has them, else the host's wall time.
    best_ms: f64,
    median_ms: f64,
    fps: f64,
    timed_by: &'static str,
    /// Median host wall time per frame, read-back to CPU memory included
    /// (what the viewer's 3-D view pays today).
    median_wall_ms: f64,
}

/// The first POST frame of a fresh context, without and with the pipeline
/// cache file the previous context wrote (issue: first POST frame after a
/// restart).
#[derive(Debug, Serialize)]
struct PipelineCacheRow {
    case: &'static str,
    /// Context creation to the first POST frame read back: pipeline builds,
    /// upload, classification-free POST draw.
    first_post_frame_ms: f64,
    /// Pipelines built by the context and their total time.
    pipelines_built: u32,
    pipeline_build_ms: f64,
    loaded_bytes: usize,
    /// What the driver keeps in the cache after the frame (a header-only
    /// 32 bytes: the driver caches nothing through Vulkan, e.g. lavapipe 22).
    driver_bytes: usize,
}

#[derive(Debug, Serialize)]
struct Report {
    adapter: AdapterReport,
    volume: String,
    classify_ms: Vec<ClassifyRow>,
    bank_ms: Vec<BankRow>,
    render: Vec<RenderRow>,
    pipeline_cache: Vec<PipelineCacheRow>,
    seconds: f64,
}

fn parse_frame_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s
        .split_once('x')
        .with_context(|| format!("frame size {s:?}: expected WxH, e.g. 512x512"))?;
    let (w, h): (u32, u32) = (
        w.trim()
            .parse()
            .with_context(|| format!("frame size {s:?}"))?,
        h.trim()
            .parse()
            .with_context(|| format!("frame size {s:?}"))?,
    );
    if !(1..=8192).contains(&w) || !(1..=8192).contains(&h) {
        bail!("frame size {s:?}: each side must be 1..=8192 pixels");
    }
    Ok((w, h))
}

pub fn run(args: GpuReportArgs) -> Result<()> {
    let start = Instant::now();
    let (size, frames, sizes) = if args.quick {
        (48, 1, vec![(128, 96)])
    } else {
        let sizes = args
            .frame_sizes
            .iter()
            .map(|s| parse_frame_size(s))
            .collect::<Result<Vec<_>>>()?;
        (args.size, args.frames.max(1), sizes)
    };
    if !(8..=1024).contains(&size) {
        bail!("--size must be 8..=1024 voxels, got {size}");
    }
    let ctx = GpuContext::new(&GpuOptions {
        validation: false,
        adapter: args.adapter.clone(),
        ..Default::default()
    })?;
    let a = ctx.adapter();
    let adapter = AdapterReport {
        name: a.name.clone(),
        device_type: format!("{:?}", a.device_type),
        driver_name: a.driver_name.clone(),
        driver_info: a.driver_info.clone(),
        vulkan_version: format!(
            "{}.{}.{}",
            a.api_version.0, a.api_version.1, a.api_version.2
        ),
        timestamps: a.timestamp_valid_bits > 0,
    };
    eprintln!(
        "adapter: {} ({}, {} {}), Vulkan {}",
        adapter.name,
        adapter.device_type,
        adapter.driver_name,
        adapter.driver_info,
        adapter.vulkan_version
    );
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;

    let classify_ms = classify_rows(&ctx, size)?;
    let bank_ms = bank_rows(&ctx, size)?;
    let render = render_rows(&ctx, size, frames, &sizes)?;
    let pipeline_cache = pipeline_cache_rows(args.adapter.as_deref(), sizes[0])?;
    let report = Report {
        adapter,
        volume: format!("phantom {size}³ u8"),
        classify_ms,
        bank_ms,
        render,
        pipeline_cache,
        seconds: start.elapsed().as_secs_f64(),
    };
    let json = args.out.join("report.json");
    crate::volume::write_atomic(&json, serde_json::to_string_pretty(&report)?.as_bytes())?;
    let md = args.out.join("report.md");
    crate::volume::write_atomic(&md, markdown(&report).as_bytes())?;
    println!("{}", markdown(&report));
    println!("wrote {} and {}", json.display(), md.display());
    Ok(())
}

/// Whole-volume classification of a synthetic `size`³ volume for the
/// standard models (MLP 11-8-1 with automatic and storage weights, 11-32-1,
/// SVMs with 100 and 800 support vectors).
fn classify_rows(ctx: &Arc<GpuContext>, size: usize) -> Result<Vec<ClassifyRow>> {
    let spin = crate::progress::spinner("classify timings", true);
    let rows = bench_gpu(
        ctx,
        [size; 3],
        Inputs::all(1),
        &STANDARD_MODELS,
        &GpuClassifyOptions::default(),
        false,
    );
    spin.finish_and_clear();
    Ok(rows?
        .into_iter()
        .map(|r| ClassifyRow {
            model: r.name,
            shader_path: format!("{:?}", r.path),
            voxels: r.voxels,
            dispatch_gpu_ms: r.gpu.dispatch_gpu_s.map(|s| 1e3 * s),
            dispatch_wall_ms: 1e3 * r.gpu.dispatch_wall_s,
            call_wall_ms: 1e3 * r.gpu_wall_s,
        })
        .collect())
}

/// The default bank on the phantom, both z/y pass variants, best of 3
/// extractions each; then a value + bank MLP 31-8-1 from the kept images.
fn bank_rows(ctx: &Arc<GpuContext>, size: usize) -> Result<Vec<BankRow>> {
    use crate::features::{BankPlanes, BankSpec, DEFAULT_GROUPS, DEFAULT_SCALES_MM};
    use crate::gpu::bank::BankOptions;
    let spin = crate::progress::spinner("feature bank timings", true);
    let volume = phantom::generate(&PhantomParams {
        size,
        ..PhantomParams::default()
    })?
    .volume;
    let inputs = Inputs {
        value: true,
        gradient: false,
        neighbors: false,
        position: None,
    };
    let bank = BankSpec::new(&DEFAULT_GROUPS, &DEFAULT_SCALES_MM)?;
    let (spec, _) = FeatureSpec::for_volume_with_bank(&volume, inputs, Some(bank))?;
    BankPlanes::clear_cache();
    let n = spec.len();
    let net = crate::classify::mlp::Mlp::from_weights(
        n,
        &vec![0.01; 8 * n],
        &[0.0; 8],
        &[0.1; 8],
        0.0,
        MlpParams::default(),
    )?;
    let net = AnyClassifier::Mlp(net);
    let mut classifier = GpuClassifier::new(ctx);
    classifier.upload(&volume)?;
    let mut rows = Vec::new();
    for tiled in [true, false] {
        let options = GpuClassifyOptions {
            bank: BankOptions {
                tiled: Some(tiled),
                ..BankOptions::default()
            },
            ..GpuClassifyOptions::default()
        };
        let (mut gpu, mut wall) = (Vec::new(), Vec::new());
        let mut memory = None;
        for _ in 0..3 {
            classifier.forget_bank();
            let out = classifier.classify_to_image(&net, &spec, &options)?;
            wall.push(out.timing.bank_wall_s);
            gpu.extend(out.timing.bank_gpu_s);
            memory = out.bank_memory;
        }
        // The bank kept: classification alone.
        let kept = classifier.classify_to_image(&net, &spec, &options)?;
        let memory = memory.unwrap_or_default();
        let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
        rows.push(BankRow {
            passes: if tiled {
                "shared-memory tile"
            } else {
                "image loads"
            }
            .into(),
            features: spec.bank_len(),
            voxels: volume.voxel_count(),
            extract_gpu_ms: (!gpu.is_empty()).then(|| 1e3 * best_median(&mut gpu).0),
            extract_wall_ms: 1e3 * best_median(&mut wall).0,
            classify_gpu_ms: kept.timing.dispatch_gpu_s.map(|s| 1e3 * s),
            images_mib: mib(memory.images_bytes),
            planes_mib: mib(memory.planes_bytes),
        });
    }
    spin.finish_and_clear();
    Ok(rows)
}

/// PRE and POST (both with empty-space skipping), translucent and opaque,
/// of the phantom with an MLP 11-8-1 trained on its built-in strokes.
fn render_rows(
    ctx: &Arc<GpuContext>,
    size: usize,
    frames: usize,
    sizes: &[(u32, u32)],
) -> Result<Vec<RenderRow>> {
    let spin = crate::progress::spinner("phantom, training, upload", true);
    let (volume, spec, net) = trained_phantom(size)?;
    let volume = &volume;
    let model = net.summary();
    let mut caster = RayCaster::new(ctx)?;
    caster.upload_volume(volume)?;
    let mut classifier = GpuClassifier::new(ctx);
    match caster.shared_volume() {
        Some(shared) => classifier.use_volume(&shared)?,
        None => {
            classifier.upload(volume)?;
        }
    }
    let mut certainty = classifier
        .classify_to_image(&net, &spec, &GpuClassifyOptions::default())?
        .image;
    drop(classifier);
    let pre_occupancy = caster.build_occupancy(&mut [&mut certainty])?;
    let ranges = BrickRanges::new(volume, BRICK_VOXELS)?;
    let post_occupancy =
        caster.build_post_occupancy(&ranges, &[&net], &spec, FullBricks::NeighbourShading)?;
    spin.finish_and_clear();

    let mut rows = Vec::new();
    for &(width, height) in sizes {
        for max_opacity in [0.05f32, 1.0] {
            let material = Material {
                max_opacity,
                ..Material::new([1.0, 0.6, 0.3])
            };
            let settings = RenderSettings {
                width,
                height,
                camera: OrbitCamera::new(30.0, 20.0, 3.0),
                ..RenderSettings::default()
            };
            for mode in ["pre+skip", "post+skip"] {
                let spin = crate::progress::spinner(
                    &format!("{mode} {width}x{height} opacity {max_opacity}"),
                    true,
                );
                let mut gpu_ms = Vec::new();
                let mut wall_ms = Vec::new();
                // One untimed frame first: pipeline creation.
                for i in 0..=frames {
                    let frame = if mode == "pre+skip" {
                        caster.render_pre(
                            &mut [&mut certainty],
                            Some(&pre_occupancy),
                            &[material],
                            &settings,
                        )?
                    } else {
                        caster.render_post_with(
                            &[&net],
                            &spec,
                            &[material],
                            &settings,
                            WeightSource::Auto,
                            Some(&post_occupancy),
                        )?
                    };
                    if i > 0 {
                        wall_ms.push(1e3 * frame.wall_s);
                        gpu_ms.push(1e3 * frame.gpu_s.unwrap_or(frame.wall_s));
                    }
                }
                spin.finish_and_clear();
                let timed_by = if caster_has_timestamps(ctx) {
                    "gpu timestamps"
                } else {
                    "wall"
                };
                let (best, median) = best_median(&mut gpu_ms);
                let (_, median_wall) = best_median(&mut wall_ms);
                rows.push(RenderRow {
                    mode: mode.into(),
                    model: model.clone(),
                    max_opacity,
                    width,
                    height,
                    frames,
                    best_ms: best,
                    median_ms: median,
                    fps: 1e3 / best,
                    timed_by,
                    median_wall_ms: median_wall,
                });
            }
        }
    }
    Ok(rows)
}

/// The phantom at `size`³ with an 11-8-1 MLP trained on its strokes.
fn trained_phantom(size: usize) -> Result<(Volume, FeatureSpec, AnyClassifier)> {
    let ph = phantom::generate(&PhantomParams {
        size,
        ..PhantomParams::default()
    })?;
    let strokes = phantom_strokes(&ph);
    let volume = ph.volume;
    let mut paint = PaintSession::for_volume(&volume);
    for s in &strokes {
        paint.apply(s)?;
    }
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(1))?;
    let learner = LearnerChoice::Mlp(MlpParams {
        hidden: 8,
        ..MlpParams::default()
    });
    let net = train_material(&volume, paint.labels(), &spec, 1, &learner, None)?
        .material
        .classifier;
    Ok((volume, spec, net))
}

/// Two fresh contexts sharing a temporary cache folder: the first builds
/// its POST pipeline from nothing and saves the cache on drop, the second
/// starts from that file. The driver's own disk caches (Mesa's, NVIDIA's)
/// help both alike.
fn pipeline_cache_rows(
    adapter: Option<&str>,
    (width, height): (u32, u32),
) -> Result<Vec<PipelineCacheRow>> {
    let spin = crate::progress::spinner("pipeline cache: first POST frame, twice", true);
    let (volume, spec, net) = trained_phantom(48)?;
    let dir = tempfile::tempdir().context("temporary pipeline-cache folder")?;
    let settings = RenderSettings {
        width,
        height,
        camera: OrbitCamera::new(30.0, 20.0, 3.0),
        ..RenderSettings::default()
    };
    let mut rows = Vec::new();
    for case in ["no cache file", "cache file of the previous run"] {
        let started = Instant::now();
        let ctx = GpuContext::new(&GpuOptions {
            adapter: adapter.map(str::to_owned),
            pipeline_cache: PipelineCacheLocation::Dir(dir.path().to_owned()),
            ..Default::default()
        })?;
        let mut caster = RayCaster::new(&ctx)?;
        caster.upload_volume(&volume)?;
        caster.render_post_with(
            &[&net],
            &spec,
            &[Material::new([1.0, 0.6, 0.3])],
            &settings,
            WeightSource::Auto,
            None,
        )?;
        let first_post_frame_ms = 1e3 * started.elapsed().as_secs_f64();
        let stats = ctx.pipeline_cache_stats();
        rows.push(PipelineCacheRow {
            case,
            first_post_frame_ms,
            pipelines_built: stats.pipelines_built,
            pipeline_build_ms: 1e3 * stats.build_seconds,
            loaded_bytes: stats.loaded_bytes,
            driver_bytes: stats.driver_bytes,
        });
        // Dropping the context writes the cache for the next case.
        drop(caster);
        drop(ctx);
    }
    spin.finish_and_clear();
    Ok(rows)
}

fn caster_has_timestamps(ctx: &GpuContext) -> bool {
    ctx.adapter().timestamp_valid_bits > 0
}

fn best_median(v: &mut [f64]) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (
        v.first().copied().unwrap_or(f64::NAN),
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN),
    )
}

fn markdown(r: &Report) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let a = &r.adapter;
    let _ = writeln!(
        s,
        "# GPU report\n\n**{}** ({}), driver {} {}, Vulkan {}; {}; {:.0} s.\n",
        a.name, a.device_type, a.driver_name, a.driver_info, a.vulkan_version, r.volume, r.seconds
    );
    let _ = writeln!(s, "## Whole-volume classification\n");
    let _ = writeln!(
        s,
        "| model | shader path | dispatch (GPU) ms | dispatch (wall) ms | call (wall) ms |\n|---|---|---|---|---|"
    );
    for c in &r.classify_ms {
        let gpu = c
            .dispatch_gpu_ms
            .map_or("–".to_string(), |m| format!("{m:.2}"));
        let _ = writeln!(
            s,
            "| {} | {} | {gpu} | {:.2} | {:.1} |",
            c.model, c.shader_path, c.dispatch_wall_ms, c.call_wall_ms
        );
    }
    let _ = writeln!(s, "\n## Feature bank (default, on the phantom)\n");
    let _ = writeln!(
        s,
        "| z/y passes | features | voxels | extract (GPU) ms | extract (wall) ms | classify 31-8-1 (GPU) ms | images MiB | pass planes MiB |\n|---|---|---|---|---|---|---|---|"
    );
    let opt = |v: Option<f64>| v.map_or("–".to_string(), |m| format!("{m:.2}"));
    for b in &r.bank_ms {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {:.1} | {} | {:.0} | {:.0} |",
            b.passes,
            b.features,
            b.voxels,
            opt(b.extract_gpu_ms),
            b.extract_wall_ms,
            opt(b.classify_gpu_ms),
            b.images_mib,
            b.planes_mib
        );
    }
    let _ = writeln!(
        s,
        "\n## First POST frame of a fresh context (pipeline cache)\n"
    );
    let _ = writeln!(
        s,
        "| case | first POST frame ms | pipelines | build ms | loaded bytes | driver bytes |\n|---|---|---|---|---|---|"
    );
    for c in &r.pipeline_cache {
        let _ = writeln!(
            s,
            "| {} | {:.0} | {} | {:.0} | {} | {} |",
            c.case,
            c.first_post_frame_ms,
            c.pipelines_built,
            c.pipeline_build_ms,
            c.loaded_bytes,
            c.driver_bytes
        );
    }
    let _ = writeln!(s, "\n## Ray casting\n");
    let _ = writeln!(
        s,
        "| mode | model | max opacity | frame | best ms | median ms | fps | timed by | median wall ms (with read-back) |\n|---|---|---|---|---|---|---|---|---|"
    );
    for f in &r.render {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {}×{} | {:.2} | {:.2} | {:.1} | {} | {:.2} |",
            f.mode,
            f.model,
            f.max_opacity,
            f.width,
            f.height,
            f.best_ms,
            f.median_ms,
            f.fps,
            f.timed_by,
            f.median_wall_ms
        );
    }
    s
}
