//! Command-line interface (stable: scripts depend on it; see DESIGN.md).

mod bench_cmd;
mod bricked;
pub(crate) mod classify_cmd;
mod demo;
mod features_cmd;
mod gpu_report_cmd;
mod info;
mod phantom_cmd;
mod prune_cmd;
mod pyramid_cmd;
mod render_cmd;
mod serve_cmd;
pub(crate) mod train_cmd;
mod view_cmd;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};

use crate::volume::{RawParams, Volume};

#[derive(Debug, Parser)]
#[command(
    name = "volpaint",
    version,
    about = "Paint-based high-dimensional classification of volume data"
)]
pub struct Cli {
    /// More log output (-v info, -vv debug).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Train on the built-in phantom from its built-in strokes, report Dice vs truth and timings.
    Demo(demo::DemoArgs),
    /// Train a classifier from painted labels.
    Train(train_cmd::TrainArgs),
    /// Classify a whole volume with a saved model into a certainty volume.
    Classify(classify_cmd::ClassifyArgs),
    /// Compute a volume's multi-scale feature bank: timing, names, optional 4-D NIfTI.
    Features(features_cmd::FeaturesArgs),
    /// Show a volume's header and statistics, or a model file's summary.
    Info(info::InfoArgs),
    /// Write the procedural phantom, its ground truth and its built-in strokes.
    Phantom(phantom_cmd::PhantomArgs),
    /// Ray-cast a classified volume offscreen (Vulkan) into a PNG.
    Render(render_cmd::RenderArgs),
    /// Render PRE and POST classification of one view; PNGs, difference and timings.
    Compare(render_cmd::CompareArgs),
    /// Measure training and classification time and accuracy of each learner.
    Bench(bench_cmd::BenchArgs),
    /// Adapter, GPU classification and PRE/POST frame times: report.json and report.md (tools/gpu-check.sh).
    GpuReport(gpu_report_cmd::GpuReportArgs),
    /// Publish the newest model over HTTP for renderers started with --follow URL.
    ServeModel(serve_cmd::ServeArgs),
    /// Suggest the smallest input set / network / SV count within an accuracy tolerance.
    Prune(prune_cmd::PruneArgs),
    /// Write a multiscale OME-Zarr pyramid (2x levels) of a volume.
    Pyramid(pyramid_cmd::PyramidArgs),
    /// Open the desktop viewer (window): paint, train live, 3-D view.
    View(view_cmd::ViewArgs),
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Demo(a) => demo::run(a),
        Command::Train(a) => train_cmd::run(a),
        Command::Classify(a) => classify_cmd::run(a),
        Command::Features(a) => features_cmd::run(a),
        Command::Info(a) => info::run(a),
        Command::Phantom(a) => phantom_cmd::run(a),
        Command::Render(a) => render_cmd::run_render(a),
        Command::Compare(a) => render_cmd::run_compare(a),
        Command::Bench(a) => bench_cmd::run(a),
        Command::GpuReport(a) => gpu_report_cmd::run(a),
        Command::ServeModel(a) => serve_cmd::run(a),
        Command::Prune(a) => prune_cmd::run(a),
        Command::Pyramid(a) => pyramid_cmd::run(a),
        Command::View(a) => view_cmd::run(a),
    }
}

pub fn init_logging(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_env("VOLPAINT_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// How to read a headerless raw volume (all three needed for .raw files).
#[derive(Debug, Clone, Args, Default)]
pub struct RawArgs {
    /// Dimensions of a raw volume, e.g. 256x256x128.
    #[arg(long, value_parser = parse_dims)]
    pub raw_dims: Option<[usize; 3]>,
    /// Element type of a raw volume: u8, i16, u16, i32, f32, f64.
    #[arg(long)]
    pub raw_dtype: Option<String>,
    /// Voxel spacing of a raw volume in mm, e.g. 1,1,2.5 (default 1,1,1).
    #[arg(long, value_parser = parse_spacing)]
    pub raw_spacing: Option<[f32; 3]>,
    /// Raw volume is big-endian.
    #[arg(long)]
    pub raw_big_endian: bool,
    /// Bytes to skip at the start of a raw volume.
    #[arg(long, default_value_t = 0)]
    pub raw_header_bytes: u64,
    /// Raw volume is interleaved RGB (u8).
    #[arg(long)]
    pub raw_rgb: bool,
}

pub fn parse_dims(s: &str) -> Result<[usize; 3], String> {
    let parts: Vec<&str> = s.split(['x', 'X', ',']).collect();
    if parts.len() != 3 {
        return Err(format!(
            "expected three dimensions like 256x256x128, got '{s}'"
        ));
    }
    let mut dims = [0usize; 3];
    for (d, p) in dims.iter_mut().zip(parts) {
        *d = p
            .trim()
            .parse()
            .map_err(|_| format!("'{p}' is not a dimension"))?;
        if *d == 0 {
            return Err("dimensions must be at least 1".into());
        }
    }
    Ok(dims)
}

/// `1280x800` → `[1280, 800]` (window sizes, at least 64 pixels a side).
pub fn parse_window_size(s: &str) -> Result<[u32; 2], String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected a size like 1280x800, got '{s}'"))?;
    let parse = |p: &str| -> Result<u32, String> {
        let v: u32 = p
            .trim()
            .parse()
            .map_err(|_| format!("'{p}' is not a size"))?;
        if !(64..=16384).contains(&v) {
            return Err(format!("window sides must be 64..=16384 pixels, got {v}"));
        }
        Ok(v)
    };
    Ok([parse(w)?, parse(h)?])
}

pub fn parse_spacing(s: &str) -> Result<[f32; 3], String> {
    let parts: Vec<&str> = s.split([',', 'x']).collect();
    if parts.len() != 3 {
        return Err(format!("expected three spacings like 1,1,2.5, got '{s}'"));
    }
    let mut sp = [0f32; 3];
    for (d, p) in sp.iter_mut().zip(parts) {
        *d = p
            .trim()
            .parse()
            .map_err(|_| format!("'{p}' is not a number"))?;
        if !(d.is_finite() && *d > 0.0) {
            return Err(format!("spacing must be a finite number > 0, got {d}"));
        }
    }
    Ok(sp)
}

/// Loads a volume by file type; raw files need the raw options.
pub fn load_volume(path: &Path, raw: &RawArgs) -> Result<Volume> {
    let is_raw = raw.raw_dims.is_some()
        || path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("raw") || e.eq_ignore_ascii_case("bin"));
    let spin = crate::progress::spinner(&format!("loading {}", path.display()), true);
    // The spinner must stop on every path, errors included.
    let loaded = (|| -> Result<Volume> {
        Ok(if is_raw {
            let dims = raw
                .raw_dims
                .context("a raw volume needs --raw-dims (e.g. 256x256x128) and --raw-dtype")?;
            let dtype = raw
                .raw_dtype
                .as_deref()
                .context("a raw volume needs --raw-dtype (u8, i16, u16, i32, f32, f64)")?
                .parse()?;
            let params = RawParams {
                dims,
                dtype,
                spacing_mm: raw.raw_spacing.unwrap_or([1.0; 3]),
                channels: if raw.raw_rgb { 3 } else { 1 },
                big_endian: raw.raw_big_endian,
                header_bytes: raw.raw_header_bytes,
            };
            crate::volume::raw::read(path, &params)?
        } else {
            crate::volume::load(path)?
        })
    })();
    spin.finish_and_clear();
    let volume = loaded?;
    tracing::info!(
        "loaded {}: {:?} voxels, spacing {:?} mm, {:?}, {} channel(s)",
        path.display(),
        volume.dims(),
        volume.spacing_mm(),
        volume.dtype(),
        volume.channels()
    );
    Ok(volume)
}

/// `dir/name`, creating `dir`.
pub fn out_path(dir: &Path, name: &str) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(dir.join(name))
}

/// Refuses an output path that is one of the inputs (a typo must not
/// overwrite the scan or the paint).
pub fn check_output_not_input(out: &Path, inputs: &[&Path]) -> Result<()> {
    let canon = |p: &Path| std::fs::canonicalize(p).ok();
    if let Some(o) = canon(out) {
        for i in inputs {
            if canon(i).as_deref() == Some(o.as_path()) {
                anyhow::bail!(
                    "refusing to overwrite the input {} with the output",
                    i.display()
                );
            }
        }
    }
    Ok(())
}
