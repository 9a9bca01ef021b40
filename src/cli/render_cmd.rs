//! `volpaint render` (one offscreen frame to a PNG) and `volpaint compare`
//! (the same view preclassified and postclassified, with a difference image
//! and timings): the Vulkan ray caster in [`crate::gpu::raycast`].

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};

use super::classify_cmd::{GpuWeightsArg, Normalise};
use super::RawArgs;
use crate::classify::model::{percentile_normalised, AnyClassifier, MaterialModel, ModelFile};
use crate::features::FeatureSpec;
use crate::gpu::progressive::{upscale, CostModel, LEVELS};
use crate::gpu::raycast::BRICK_VOXELS;
use crate::gpu::{
    BrickRanges, Frame, FullBricks, GpuClassifier, GpuClassifyOptions, GpuContext, GpuOptions,
    Material, OrbitCamera, PostFetch, RayCaster, RenderSettings, Shading, SlicerPlanes,
    WeightSource,
};
use crate::remote::{FollowOptions, ModelFollower};
use crate::volume::{CuttingPlane, Volume};

/// `--post-fetch` ([`PostFetch`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PostFetchArg {
    Auto,
    Packed,
    Trilinear,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Mode {
    /// Classify the whole volume first (compute pass), sample certainties.
    Pre,
    /// Evaluate the classifier at every ray sample (SVMs: with a warning, all
    /// support vectors per sample).
    Post,
}

/// Options shared by `render` and `compare`.
#[derive(Debug, Args)]
pub struct ViewArgs {
    /// Model file (render: or --follow URL).
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[arg(long)]
    pub volume: PathBuf,
    /// Frame size, e.g. 512x512.
    #[arg(long, default_value = "512x512", value_parser = parse_size)]
    pub size: (u32, u32),
    /// Orbit camera: azimuth and elevation in degrees, distance in bounding
    /// radii (half the box diagonal), e.g. 30,20,4.
    #[arg(long, default_value = "30,20,4", allow_hyphen_values = true)]
    pub camera: OrbitCamera,
    /// Ray step in voxels of the smallest spacing.
    #[arg(long, default_value_t = 0.5)]
    pub step: f32,
    /// Maximum opacity per voxel length of every material.
    #[arg(long, default_value_t = 0.5)]
    pub opacity: f32,
    /// Certainty ramp lo,hi: opacity rises from 0 at lo to --opacity at hi.
    #[arg(long, default_value = "0.4,0.8", value_parser = parse_ramp)]
    pub ramp: (f32, f32),
    /// Render only these materials (0-based indices, comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub materials: Option<Vec<usize>>,
    /// Cutting plane nx,ny,nz,d in box millimetres (keeps n·p + d ≥ 0;
    /// the box spans 0..dims×spacing); up to 3.
    #[arg(long = "plane", value_parser = parse_plane, allow_hyphen_values = true)]
    pub planes: Vec<CuttingPlane>,
    /// Draw the slicer planes into the 3-D view: voxel indices along x, y
    /// and z, `-` for a plane not drawn (e.g. 64,-,40).
    #[arg(long, value_parser = parse_slices, allow_hyphen_values = true)]
    pub slices: Option<[Option<usize>; 3]>,
    /// Opacity of the slicer planes (1 hides what lies behind them).
    #[arg(long, default_value_t = 1.0, requires = "slices")]
    pub slice_opacity: f32,
    /// No empty-space skipping (same image, for timing comparisons): PRE's
    /// brick grid, POST's certified per-brick MLP bounds (MLPs only).
    #[arg(long)]
    pub no_skipping: bool,
    /// No Blinn-Phong shading (flat colours).
    #[arg(long)]
    pub no_shading: bool,
    /// RGB volumes: colour from the data, opacity from the classifier.
    #[arg(long)]
    pub colour_from_data: bool,
    /// Where the POST shader reads the MLP weights.
    #[arg(long, value_enum, default_value_t = GpuWeightsArg::Auto)]
    pub gpu_weights: GpuWeightsArg,
    /// How POST reads a sample and its six neighbours: `packed` from a
    /// per-volume neighbourhood image (8 texel fetches; 8 bytes a voxel for
    /// 8-bit data, 16 for 16-bit), `trilinear` from seven filtered lookups
    /// of the volume; `auto` packs on CPU devices (lavapipe). Same image.
    #[arg(long, value_enum, default_value_t = PostFetchArg::Auto)]
    pub post_fetch: PostFetchArg,
    #[arg(long, value_enum, default_value_t = Normalise::Auto)]
    pub normalise: Normalise,
    /// Vulkan adapter (substring of its name); default: the best one.
    #[arg(long)]
    pub adapter: Option<String>,
    #[command(flatten)]
    pub raw: RawArgs,
}

#[derive(Debug, Args)]
pub struct RenderArgs {
    #[command(flatten)]
    pub view: ViewArgs,
    #[arg(long, value_enum, default_value_t = Mode::Pre)]
    pub mode: Mode,
    /// Render at the progressive level (½–¼ resolution, a longer ray step;
    /// see `view --budget-ms`) whose predicted frame time meets this many
    /// ms, upscaled to --size, and say which; a frame at the cheapest level
    /// first predicts the full frame's time.
    #[arg(long, conflicts_with = "follow")]
    pub budget_ms: Option<f64>,
    /// PNG to write (straight alpha; transparent where no material is).
    #[arg(long, required_unless_present = "follow")]
    pub out: Option<PathBuf>,
    /// Follow a `volpaint serve-model` URL instead of --model: poll it every
    /// frame and write one PNG per new model into --out-dir (until
    /// --frames/--until-idle, or until interrupted).
    #[arg(long, conflicts_with_all = ["model", "out"], requires = "out_dir")]
    pub follow: Option<String>,
    /// --follow: folder for frame-NNNNN.png (N = model generation).
    #[arg(long, requires = "follow")]
    pub out_dir: Option<PathBuf>,
    /// --follow: stop after this many frames (polls).
    #[arg(long, requires = "follow")]
    pub frames: Option<u64>,
    /// --follow: stop when no new model arrived for this many seconds.
    #[arg(long, requires = "follow", value_parser = parse_seconds)]
    pub until_idle: Option<f64>,
    /// --follow: time between the starts of two polls, in milliseconds.
    #[arg(long, default_value_t = 100)]
    pub poll_ms: u64,
    /// --follow: limit on one poll (connect, headers and body), in milliseconds.
    #[arg(long, default_value_t = 2000)]
    pub poll_timeout_ms: u64,
}

#[derive(Debug, Args)]
pub struct CompareArgs {
    #[command(flatten)]
    pub view: ViewArgs,
    /// Folder for pre.png, post.png and diff.png.
    #[arg(long, default_value = ".")]
    pub out_dir: PathBuf,
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WxH like 512x512, got '{s}'"))?;
    let parse = |p: &str| {
        p.trim()
            .parse::<u32>()
            .ok()
            .filter(|&v| v > 0)
            .ok_or_else(|| format!("'{p}' is not a positive size"))
    };
    Ok((parse(w)?, parse(h)?))
}

fn parse_seconds(s: &str) -> Result<f64, String> {
    s.trim()
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite() && *v >= 0.0)
        .ok_or_else(|| format!("'{s}' is not a number of seconds >= 0"))
}

fn parse_floats<const N: usize>(s: &str, what: &str) -> Result<[f32; N], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != N {
        return Err(format!("expected {what}, got '{s}'"));
    }
    let mut out = [0.0; N];
    for (o, p) in out.iter_mut().zip(parts) {
        *o = p
            .parse::<f32>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("'{p}' is not a finite number"))?;
    }
    Ok(out)
}

fn parse_ramp(s: &str) -> Result<(f32, f32), String> {
    let [lo, hi] = parse_floats::<2>(s, "lo,hi like 0.4,0.8")?;
    if hi <= lo {
        return Err(format!("ramp hi ({hi}) must exceed lo ({lo})"));
    }
    Ok((lo, hi))
}

fn parse_plane(s: &str) -> Result<CuttingPlane, String> {
    let [x, y, z, d] = parse_floats::<4>(s, "nx,ny,nz,d like 1,0,0,-64")?;
    if x == 0.0 && y == 0.0 && z == 0.0 {
        return Err("a cutting plane needs a non-zero normal".into());
    }
    Ok(CuttingPlane {
        normal: glam::Vec3::new(x, y, z),
        offset_mm: d,
    })
}

fn parse_slices(s: &str) -> Result<[Option<usize>; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [x, y, z] = parts[..] else {
        return Err(format!(
            "expected three voxel indices x,y,z (or - for none), got '{s}'"
        ));
    };
    let parse = |p: &str| -> Result<Option<usize>, String> {
        if p == "-" {
            return Ok(None);
        }
        p.parse::<usize>()
            .map(Some)
            .map_err(|_| format!("'{p}' is not a voxel index or -"))
    };
    Ok([parse(x)?, parse(y)?, parse(z)?])
}

/// The slicer planes of `--slices`, checked against the volume's grid;
/// planes sit at voxel centres ((i + ½) × spacing, as the slicers show them).
fn slicer_planes(
    slices: [Option<usize>; 3],
    opacity: f32,
    volume: &Volume,
) -> Result<SlicerPlanes> {
    let dims = volume.dims();
    let spacing_mm = volume.spacing_mm();
    let mut planes = SlicerPlanes {
        opacity,
        ..SlicerPlanes::default()
    };
    for axis in 0..3 {
        if let Some(i) = slices[axis] {
            if i >= dims[axis] {
                bail!(
                    "--slices: index {i} along {} is outside the volume (0..{})",
                    ["x", "y", "z"][axis],
                    dims[axis]
                );
            }
            planes.enabled[axis] = true;
            planes.position_mm[axis] = (i as f32 + 0.5) * spacing_mm[axis];
        }
    }
    if !(0.0..=1.0).contains(&opacity) {
        bail!("--slice-opacity {opacity}: must lie in [0, 1]");
    }
    Ok(planes)
}

/// What a render needs besides the model: the volume, the view and the device.
struct Loaded {
    volume: Volume,
    settings: RenderSettings,
    weights: WeightSource,
    skipping: bool,
    /// POST skipping's per-brick data ranges, built on first use (per
    /// volume; a followed model only changes the bounds).
    post_ranges: std::cell::OnceCell<BrickRanges>,
    ctx: Arc<GpuContext>,
}

/// What one model contributes: the selected materials' classifiers and
/// their display parameters, and the spec to compute their inputs.
struct Scene {
    spec: FeatureSpec,
    classifiers: Vec<AnyClassifier>,
    materials: Vec<Material>,
}

/// The model file of `render`/`compare` (a followed model comes from the
/// network instead).
fn model_path(view: &ViewArgs) -> Result<&Path> {
    view.model
        .as_deref()
        .context("--model is required (render also takes --follow URL instead)")
}

fn load_model(path: &Path, volume: &Volume) -> Result<ModelFile> {
    let model = ModelFile::load(path)?;
    for w in model.check_volume(volume)? {
        eprintln!("warning: {w}");
    }
    Ok(model)
}

/// The materials `view` selects from `models`, with the spec they need.
/// `trained_stats`: the training volume's intensity statistics, for
/// `--normalise auto` (empty when unknown, e.g. a followed model: auto then
/// keeps the trained normalisation).
fn scene(
    view: &ViewArgs,
    features: &FeatureSpec,
    models: &[MaterialModel],
    volume: &Volume,
    trained_stats: &[crate::volume::IntensityStats],
) -> Result<Scene> {
    let shifted =
        || !crate::classify::model::intensity_shifts(trained_stats, volume.all_stats()).is_empty();
    let spec = match view.normalise {
        Normalise::Trained => features.clone(),
        Normalise::Percentile => percentile_normalised(features, volume),
        Normalise::Auto if shifted() => {
            eprintln!("normalise auto: the intensities differ from the training volume's; applying this volume's percentile normalisation (--normalise trained keeps the trained one)");
            percentile_normalised(features, volume)
        }
        Normalise::Auto => features.clone(),
    };
    let selected: Vec<usize> = match &view.materials {
        Some(list) => list.clone(),
        None => (0..models.len()).collect(),
    };
    if let Some(&bad) = selected.iter().find(|&&m| m >= models.len()) {
        bail!(
            "--materials {bad}: the model has {} material(s) (0-based)",
            models.len()
        );
    }
    if selected.is_empty() || selected.len() > crate::gpu::raycast::MAX_MATERIALS {
        bail!(
            "{} materials selected; one render shows 1 to {} (choose with --materials)",
            selected.len(),
            crate::gpu::raycast::MAX_MATERIALS
        );
    }
    let materials = selected
        .iter()
        .map(|&m| Material {
            colour: models[m].colour,
            max_opacity: view.opacity,
            ramp_lo: view.ramp.0,
            ramp_hi: view.ramp.1,
            enabled: true,
        })
        .collect();
    let classifiers = selected
        .iter()
        .map(|&m| models[m].classifier.clone())
        .collect();
    Ok(Scene {
        spec,
        classifiers,
        materials,
    })
}

fn load(view: &ViewArgs, volume: Volume) -> Result<Loaded> {
    let settings = RenderSettings {
        width: view.size.0,
        height: view.size.1,
        camera: view.camera,
        step_voxels: view.step,
        planes: view.planes.clone(),
        shading: Shading {
            enabled: !view.no_shading,
            ..Shading::default()
        },
        colour_from_data: view.colour_from_data,
        slices: match view.slices {
            Some(slices) => slicer_planes(slices, view.slice_opacity, &volume)?,
            None => SlicerPlanes::default(),
        },
        post_fetch: match view.post_fetch {
            PostFetchArg::Auto => PostFetch::Auto,
            PostFetchArg::Packed => PostFetch::Packed,
            PostFetchArg::Trilinear => PostFetch::Trilinear,
        },
        ..RenderSettings::default()
    };
    let weights = match view.gpu_weights {
        GpuWeightsArg::Auto => WeightSource::Auto,
        GpuWeightsArg::Push => WeightSource::PushConstants,
        GpuWeightsArg::Uniform => WeightSource::Uniform,
        GpuWeightsArg::Storage => WeightSource::Storage,
    };
    let ctx = GpuContext::new(&GpuOptions {
        validation: false,
        adapter: view.adapter.clone(),
        ..Default::default()
    })
    .context("rendering needs Vulkan (run tools/setup.sh for the lavapipe CPU driver)")?;
    eprintln!("device: {}", ctx.adapter().name);
    Ok(Loaded {
        volume,
        settings,
        weights,
        skipping: !view.no_skipping,
        post_ranges: std::cell::OnceCell::new(),
        ctx,
    })
}

/// A GPU classifier on the ray caster's copy of the volume when it has one
/// (no second upload), else on its own upload.
fn upload_classifier(l: &Loaded, caster: &RayCaster) -> Result<GpuClassifier> {
    let mut classifier = GpuClassifier::new(&l.ctx);
    match caster.shared_volume() {
        Some(shared) => classifier.use_volume(&shared)?,
        None => {
            classifier.upload(&l.volume)?;
        }
    }
    Ok(classifier)
}

/// One rendered path with what it cost.
struct Rendered {
    frame: Frame,
    classify_s: f64,
    render_s: f64,
    /// Resident while rendering.
    gpu_bytes: usize,
    /// PRE of a bank model: the feature bank's images and pass planes at
    /// their peak during classification (freed before ray casting unless a
    /// follower keeps its classifier).
    bank_peak_bytes: usize,
}

/// PRE: classify with `cached` (a classifier holding the volume, kept by a
/// follower across models) or a temporary one freed before ray casting.
fn render_pre(
    l: &Loaded,
    scene: &Scene,
    caster: &mut RayCaster,
    cached: Option<&mut GpuClassifier>,
) -> Result<Rendered> {
    let start = Instant::now();
    let mut temporary = None;
    let classifier = match cached {
        Some(c) => c,
        None => temporary.insert(upload_classifier(l, caster)?),
    };
    let mut images = Vec::new();
    let mut bank_peak_bytes = 0;
    for c in &scene.classifiers {
        let out = classifier.classify_to_image(c, &scene.spec, &GpuClassifyOptions::default())?;
        if let Some(m) = out.bank_memory {
            bank_peak_bytes = m.peak_bytes() as usize;
        }
        images.push(out.image);
    }
    // A kept classifier keeps the bank's images too.
    let kept_bank = classifier.bank_bytes() as usize * usize::from(temporary.is_none());
    // The temporary classifier's copy of the volume is no longer needed.
    drop(temporary);
    let mut refs: Vec<&mut crate::gpu::Image3d> = images.iter_mut().collect();
    let occupancy = if l.skipping {
        Some(caster.build_occupancy(&mut refs)?)
    } else {
        None
    };
    let classify_s = start.elapsed().as_secs_f64();
    let gpu_bytes = caster.volume_bytes()
        + kept_bank
        + refs.iter().map(|i| i.byte_len()).sum::<usize>()
        + occupancy.as_ref().map_or(0, |o| {
            4 * o.bricks().iter().map(|&b| b as usize).product::<usize>()
        });
    let frame = caster.render_pre(&mut refs, occupancy.as_ref(), &scene.materials, &l.settings)?;
    let gpu_bytes = gpu_bytes + caster.normals_bytes();
    Ok(Rendered {
        render_s: frame.wall_s,
        frame,
        classify_s,
        bank_peak_bytes,
        gpu_bytes,
    })
}

fn render_post(l: &Loaded, scene: &Scene, caster: &mut RayCaster) -> Result<Rendered> {
    let classifiers: Vec<&AnyClassifier> = scene.classifiers.iter().collect();
    let n_sv: usize = classifiers
        .iter()
        .map(|c| match c {
            AnyClassifier::Svm(s) => s.model().n_support(),
            AnyClassifier::Mlp(_) => 0,
        })
        .sum();
    if n_sv > 0 {
        eprintln!(
            "warning: POST with SVM models evaluates all {n_sv} support vectors at every ray sample; this is far slower than --mode pre (which classifies each voxel once)"
        );
    }
    // Certified brick bounds need MLPs (on the paper's inputs or a bank);
    // SVMs render without skipping.
    let start = Instant::now();
    let occupancy = if l.skipping && n_sv == 0 {
        if l.post_ranges.get().is_none() {
            let _ = l
                .post_ranges
                .set(BrickRanges::new(&l.volume, BRICK_VOXELS)?);
        }
        let ranges = l.post_ranges.get().context("POST brick ranges")?;
        Some(caster.build_post_occupancy(
            ranges,
            &classifiers,
            &scene.spec,
            FullBricks::NeighbourShading,
        )?)
    } else {
        None
    };
    let classify_s = start.elapsed().as_secs_f64();
    if let Some(o) = &occupancy {
        let c = o.brick_counts(&scene.materials);
        tracing::info!(
            "POST skipping: {} empty, {} full, {} mixed bricks",
            c.empty,
            c.full,
            c.mixed
        );
    }
    let frame = caster.render_post_with(
        &classifiers,
        &scene.spec,
        &scene.materials,
        &l.settings,
        l.weights,
        occupancy.as_ref(),
    )?;
    let weight_bytes: usize = classifiers
        .iter()
        .map(|c| match c {
            AnyClassifier::Mlp(m) => 4 * m.parameters().len(),
            // Header, centroid and one record per support vector (vec4s).
            AnyClassifier::Svm(s) => {
                16 * (7 + s.model().n_support()
                    * crate::gpu::gpu_data::svm_record_vec4s(s.model().n_features()))
            }
        })
        .sum();
    Ok(Rendered {
        render_s: frame.wall_s,
        frame,
        classify_s,
        bank_peak_bytes: 0,
        gpu_bytes: caster.volume_bytes()
            + caster.neighbourhood_bytes()
            + caster.bank_bytes()
            + weight_bytes
            + occupancy.as_ref().map_or(0, |o| o.byte_len()),
    })
}

fn describe(mode: &str, r: &Rendered) -> String {
    let gpu = r
        .frame
        .gpu_s
        .map_or("n/a".to_string(), |s| format!("{s:.3} s"));
    let fetch = match r.frame.post_fetch {
        Some(PostFetch::Packed) => " (packed neighbourhood fetch)",
        Some(_) => " (trilinear fetch)",
        None => "",
    };
    let bank = if r.bank_peak_bytes > 0 {
        format!(
            " (feature bank: {:.1} MiB while classifying)",
            r.bank_peak_bytes as f64 / (1u64 << 20) as f64
        )
    } else {
        String::new()
    };
    format!(
        "{mode}: classify (+ skipping grid) {:.3} s + render {:.3} s (draw {gpu}) = {:.3} s; GPU memory {:.1} MiB{bank}{fetch}; {} of {} pixels covered",
        r.classify_s,
        r.render_s,
        r.classify_s + r.render_s,
        r.gpu_bytes as f64 / (1u64 << 20) as f64,
        r.frame.coverage(),
        r.frame.width as usize * r.frame.height as usize
    )
}

fn render_mode(
    mode: Mode,
    l: &Loaded,
    scene: &Scene,
    caster: &mut RayCaster,
    cached: Option<&mut GpuClassifier>,
) -> Result<(&'static str, Rendered)> {
    Ok(match mode {
        Mode::Pre => ("pre", render_pre(l, scene, caster, cached)?),
        Mode::Post => ("post", render_post(l, scene, caster)?),
    })
}

pub fn run_render(args: RenderArgs) -> Result<()> {
    if let Some(url) = &args.follow {
        return run_follow(&args, url);
    }
    let out = args
        .out
        .as_ref()
        .context("render needs --out (or --follow URL with --out-dir)")?;
    let model_path = model_path(&args.view)?;
    let volume = super::load_volume(&args.view.volume, &args.view.raw)?;
    let model = load_model(model_path, &volume)?;
    let scene = scene(
        &args.view,
        &model.features,
        &model.materials,
        &volume,
        &model.provenance.source.stats,
    )?;
    let mut l = load(&args.view, volume)?;
    let mut caster = RayCaster::new(&l.ctx)?;
    caster.upload_volume(&l.volume)?;
    let Some(budget_ms) = args.budget_ms else {
        let (name, r) = render_mode(args.mode, &l, &scene, &mut caster, None)?;
        r.frame.save_png(out)?;
        println!("{}", describe(name, &r));
        println!("wrote {}", out.display());
        return Ok(());
    };
    if !(budget_ms.is_finite() && budget_ms > 0.0) {
        bail!("--budget-ms must be a positive number of milliseconds, got {budget_ms}");
    }
    let full = l.settings.clone();
    // The two cheapest levels first predict the others (fixed costs and a
    // part that scales with rays × samples, gpu::progressive::CostModel);
    // the first frame builds the pipeline (seconds on lavapipe) and is not
    // timed.
    let mut costs = CostModel::default();
    let (cheapest, next) = (LEVELS[LEVELS.len() - 1], LEVELS[LEVELS.len() - 2]);
    l.settings = cheapest.apply(&full);
    render_mode(args.mode, &l, &scene, &mut caster, None)?;
    let mut probes = Vec::new();
    for probe in [cheapest, next] {
        l.settings = probe.apply(&full);
        let (name, r) = render_mode(args.mode, &l, &scene, &mut caster, None)?;
        costs.record(probe, r.render_s * 1e3);
        probes.push((probe, name, r));
    }
    let level = costs.best_within(budget_ms);
    let predicted = costs.predict(level).unwrap_or(f64::NAN);
    let (name, r) = match probes.into_iter().find(|(p, ..)| *p == level) {
        Some((_, name, r)) => (name, r),
        None => {
            l.settings = level.apply(&full);
            render_mode(args.mode, &l, &scene, &mut caster, None)?
        }
    };
    println!(
        "budget {budget_ms:.0} ms: level {} ({}), predicted {predicted:.1} ms, rendered in {:.1} ms (full quality predicted {:.1} ms)",
        level.index,
        level.label(),
        r.render_s * 1e3,
        costs.predict(LEVELS[0]).unwrap_or(f64::NAN),
    );
    let shown = upscale(&r.frame, full.width, full.height);
    shown.save_png(out)?;
    println!("{}", describe(name, &r));
    println!(
        "wrote {} ({}×{} upscaled from {}×{})",
        out.display(),
        full.width,
        full.height,
        r.frame.width,
        r.frame.height
    );
    Ok(())
}

pub fn run_compare(args: CompareArgs) -> Result<()> {
    let model_path = model_path(&args.view)?;
    let volume = super::load_volume(&args.view.volume, &args.view.raw)?;
    let model = load_model(model_path, &volume)?;
    let scene = scene(
        &args.view,
        &model.features,
        &model.materials,
        &volume,
        &model.provenance.source.stats,
    )?;
    let l = load(&args.view, volume)?;
    let mut caster = RayCaster::new(&l.ctx)?;
    caster.upload_volume(&l.volume)?;
    let pre = render_pre(&l, &scene, &mut caster, None)?;
    let post = render_post(&l, &scene, &mut caster)?;
    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("cannot create {}", args.out_dir.display()))?;
    let write = |name: &str, frame: &Frame| -> Result<PathBuf> {
        let path = Path::new(&args.out_dir).join(name);
        frame.save_png(&path)?;
        Ok(path)
    };
    // 8/255: differences below are hard to see on a typical display.
    let threshold = 8.0 / 255.0;
    let diff = pre.frame.diff(&post.frame, threshold)?;
    let paths = [
        write("pre.png", &pre.frame)?,
        write("post.png", &post.frame)?,
        write("diff.png", &diff.image)?,
    ];
    println!("{}", describe("pre", &pre));
    println!("{}", describe("post", &post));
    println!(
        "difference (largest premultiplied RGBA channel per pixel, 0..1): mean {:.4}, max {:.4}; {} pixels differ by more than 8/255; SSIM (luminance over black) {:.4}",
        diff.mean, diff.max, diff.pixels_over, diff.ssim
    );
    for p in paths {
        println!("wrote {}", p.display());
    }
    Ok(())
}

/// `render --follow URL`: poll the server every `--poll-ms`, and render and
/// write a frame whenever a new model was accepted. Models the follower
/// refuses (malformed, oversized, slow, another feature spec) and models
/// this view cannot show are reported once and skipped; the last frame
/// stays the last good model's.
fn run_follow(args: &RenderArgs, url: &str) -> Result<()> {
    let view = &args.view;
    let out_dir = args
        .out_dir
        .as_ref()
        .context("--follow needs --out-dir for its frames")?;
    std::fs::create_dir_all(out_dir)
        .with_context(|| format!("cannot create {}", out_dir.display()))?;
    let volume = super::load_volume(&view.volume, &view.raw)?;
    let options = FollowOptions {
        timeout: Duration::from_millis(args.poll_timeout_ms.max(1)),
        ..FollowOptions::for_volume(&volume)
    };
    let mut follower = ModelFollower::new(url, options)?;
    let l = load(view, volume)?;
    let mut caster = RayCaster::new(&l.ctx)?;
    caster.upload_volume(&l.volume)?;
    // PRE re-classifies the whole volume per model: keep its copy resident.
    let mut classifier = match args.mode {
        Mode::Pre => Some(upload_classifier(&l, &caster)?),
        Mode::Post => None,
    };
    let interval = Duration::from_millis(args.poll_ms);
    let mut last_new = Instant::now();
    let mut last_error = String::new();
    let (mut polls, mut written) = (0u64, 0u64);
    println!("following {}", follower.url());
    loop {
        let started = Instant::now();
        polls += 1;
        let mut report = |message: String| {
            if message != last_error {
                eprintln!("warning: {message}");
                last_error = message;
            }
        };
        match follower.poll() {
            Ok(Some(model)) => {
                last_new = Instant::now();
                let rendered = scene(view, &model.features, &model.materials, &l.volume, &[])
                    .and_then(|scene| {
                        render_mode(args.mode, &l, &scene, &mut caster, classifier.as_mut())
                    });
                match rendered {
                    Ok((name, r)) => {
                        let path = out_dir.join(format!("frame-{:05}.png", model.generation));
                        r.frame.save_png(&path)?;
                        written += 1;
                        println!(
                            "generation {} ({} bytes): {}; wrote {}",
                            model.generation,
                            model.body_bytes,
                            describe(name, &r),
                            path.display()
                        );
                    }
                    Err(e) => report(format!(
                        "cannot render model generation {}: {e:#}",
                        model.generation
                    )),
                }
            }
            Ok(None) => {}
            Err(e) => report(match follower.generation() {
                0 => format!("{e} (no model yet)"),
                g => format!("{e} (keeping generation {g})"),
            }),
        }
        if args.frames.is_some_and(|n| polls >= n)
            || args
                .until_idle
                .is_some_and(|s| last_new.elapsed().as_secs_f64() >= s)
        {
            break;
        }
        std::thread::sleep(interval.saturating_sub(started.elapsed()));
    }
    println!("{polls} polls, {written} frame(s) written");
    if written == 0 {
        bail!("no model could be rendered from {}", follower.url());
    }
    Ok(())
}
