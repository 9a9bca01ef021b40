//! `volpaint bench`: measure the speed/accuracy trade on one volume (the
//! phantom by default), every configuration in one run: the sweep of
//! [`crate::bench::sweep`] (table, JSON, CSV, Pareto PNG), or with
//! `--classic` the earlier fixed learner table.

use crate::paint::phantom_strokes;
use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use super::RawArgs;
use crate::bench::{cpu_rows, features_only_s, print_table};
use crate::features::{FeatureSpec, Inputs};
use crate::paint::PaintSession;
use crate::volume::phantom::{self, PhantomParams, Tissue};

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Volume to measure on (default: the phantom at --size).
    #[arg(long)]
    pub volume: Option<PathBuf>,
    /// Labels for --volume (material 1 is trained).
    #[arg(long, requires = "volume")]
    pub labels: Option<PathBuf>,
    /// Truth (NIfTI) for --volume: scores Dice.
    #[arg(long, requires = "volume")]
    pub truth: Option<PathBuf>,
    /// Truth voxels equal to this value are the material (default: any value > 0).
    #[arg(long)]
    pub truth_label: Option<u8>,
    /// Phantom edge length when no --volume is given (default 128; 32 with
    /// --quick; --classic used 256).
    #[arg(long)]
    pub size: Option<usize>,
    /// Use the RGB ("colour cryosection") phantom: the sweep's input sets
    /// become colour; +neighbours; +position.
    #[arg(long, conflicts_with = "volume")]
    pub rgb: bool,
    /// Material to train and score (1-based).
    #[arg(long, default_value_t = 1)]
    pub material: u8,
    /// Small grid (two sizes, two input sets, one SVM) for tests and smoke runs.
    #[arg(long)]
    pub quick: bool,
    /// The earlier fixed table (MLP 8/32, trained SVM, SVMs with 100 and
    /// 800 SVs) instead of the sweep.
    #[arg(long)]
    pub classic: bool,
    /// Pruning tolerance: largest accepted loss of held-out balanced accuracy.
    #[arg(long, default_value_t = 0.01)]
    pub tolerance: f64,
    /// Target accuracy of the learner comparison (default: 98 % of the weaker
    /// learner's best).
    #[arg(long)]
    pub target: Option<f64>,
    /// Write the sweep rows as CSV here.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Draw the accuracy-vs-time Pareto plot as a PNG here.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Write the sweep's Markdown table here.
    #[arg(long)]
    pub markdown: Option<PathBuf>,
    /// Runs per timing (the best is reported).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Also measure the GPU paths (GPU-PRE, GPU-POST) in the sweep; with
    /// --classic, time the GPU compute path (Vulkan; lavapipe on machines without
    /// a GPU) on a synthetic volume of --gpu-size³ for MLP 11-8-1 (uniform
    /// and storage weights), 11-32-1, SVM with 100 and 800 SVs, side by side
    /// with the CPU path on the same volume.
    #[arg(long)]
    pub gpu: bool,
    #[arg(long, default_value_t = 128)]
    pub gpu_size: usize,
    /// Vulkan adapter (substring of its name) for --gpu.
    #[arg(long)]
    pub adapter: Option<String>,
    /// Write the report (sweep) or the rows (--classic) as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    #[command(flatten)]
    pub raw: RawArgs,
}

pub fn run(args: BenchArgs) -> Result<()> {
    if !(1..=254).contains(&args.material) {
        anyhow::bail!("--material must be 1 to 254, got {}", args.material);
    }
    if !(args.tolerance.is_finite() && args.tolerance >= 0.0) {
        anyhow::bail!(
            "--tolerance must be a finite number >= 0, got {}",
            args.tolerance
        );
    }
    if let Some(t) = args.target {
        if !(0.0..=1.0).contains(&t) {
            anyhow::bail!("--target must be in [0, 1], got {t}");
        }
    }
    let size = args.size.unwrap_or(match (args.classic, args.quick) {
        (true, _) => 256,
        (false, true) => 32,
        (false, false) => 128,
    });
    let (volume, labels, truth) = match (&args.volume, &args.labels) {
        (Some(v), Some(l)) => {
            let volume = super::load_volume(v, &args.raw)?;
            let labels = super::train_cmd::load_labels(l, &volume)?;
            let truth = match &args.truth {
                Some(t) => Some(super::classify_cmd::load_truth_mask(
                    t,
                    volume.dims(),
                    volume.world_from_voxel(),
                    args.truth_label,
                )?),
                None => None,
            };
            (volume, labels, truth)
        }
        (Some(_), None) => anyhow::bail!("--volume needs --labels (the paint to train from)"),
        _ => {
            let ph = phantom::generate(&PhantomParams {
                size,
                rgb: args.rgb,
                ..PhantomParams::default()
            })?;
            let mut paint = PaintSession::for_volume(&ph.volume);
            for s in &phantom_strokes(&ph) {
                paint.apply(s)?;
            }
            let truth = ph.truth_mask(Tissue::Brain);
            (ph.volume, paint.into_labels(), Some(truth))
        }
    };
    if !args.classic {
        return run_sweep(&args, &volume, &labels, truth.as_deref(), size);
    }
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(volume.channels()))?;
    let [nx, ny, nz] = volume.dims();
    println!(
        "volpaint bench: {nx}x{ny}x{nz} ({} voxels), {} inputs, {} rayon threads, best of {}",
        volume.voxel_count(),
        spec.len(),
        rayon::current_num_threads(),
        args.repeats
    );
    println!(
        "features only (whole volume): {:.3} s",
        features_only_s(&spec, &volume, args.repeats)?
    );
    let rows = cpu_rows(&volume, &labels, &spec, truth.as_deref(), args.repeats)?;
    print_table(&rows);
    if args.gpu {
        let ctx = crate::gpu::GpuContext::new(&crate::gpu::GpuOptions {
            validation: false,
            adapter: args.adapter.clone(),
            ..Default::default()
        })?;
        let n = args.gpu_size;
        let gpu_rows = crate::gpu::bench::bench_gpu(
            &ctx,
            [n, n, n],
            Inputs::all(1),
            &crate::gpu::bench::STANDARD_MODELS,
            &crate::gpu::GpuClassifyOptions::default(),
            true,
        )?;
        println!("\nGPU compute path, synthetic {n}^3 u16 volume:");
        print!(
            "{}",
            crate::gpu::bench::format_rows(&ctx.adapter().name, &gpu_rows)
        );
    }
    if let Some(path) = &args.json {
        crate::volume::write_atomic(path, serde_json::to_string_pretty(&rows)?.as_bytes())?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn gpu_context(args: &BenchArgs) -> Result<std::sync::Arc<crate::gpu::GpuContext>> {
    Ok(crate::gpu::GpuContext::new(&crate::gpu::GpuOptions {
        validation: false,
        adapter: args.adapter.clone(),
        ..Default::default()
    })?)
}

fn run_sweep(
    args: &BenchArgs,
    volume: &crate::volume::Volume,
    labels: &crate::paint::LabelVolume,
    truth: Option<&[bool]>,
    size: usize,
) -> Result<()> {
    use crate::bench::sweep::{
        format_report, run_sweep, to_csv, SweepGrid, SweepInput, SweepOptions,
    };
    let gpu = if args.gpu {
        Some(gpu_context(args)?)
    } else {
        None
    };
    let channels = volume.channels();
    let name = match &args.volume {
        Some(v) => v.display().to_string(),
        None => format!(
            "{} phantom {size}^3 (built-in strokes, truth = brain)",
            if args.rgb { "RGB" } else { "scalar" }
        ),
    };
    let input = SweepInput {
        name,
        volume,
        labels,
        truth,
        material: args.material,
    };
    let options = SweepOptions {
        grid: if args.quick {
            SweepGrid::quick(channels)
        } else {
            SweepGrid::full(channels)
        },
        repeats: args.repeats,
        gpu,
        tolerance: args.tolerance,
        target: args.target,
        verbose: true,
    };
    let report = run_sweep(&input, &options)?;
    let table = format_report(&report);
    print!("{table}");
    if let Some(path) = &args.json {
        crate::volume::write_atomic(path, serde_json::to_string_pretty(&report)?.as_bytes())?;
        println!("wrote {}", path.display());
    }
    if let Some(path) = &args.csv {
        crate::volume::write_atomic(path, to_csv(&report.rows).as_bytes())?;
        println!("wrote {}", path.display());
    }
    if let Some(path) = &args.markdown {
        crate::volume::write_atomic(path, table.as_bytes())?;
        println!("wrote {}", path.display());
    }
    if let Some(path) = &args.plot {
        let [nx, ny, nz] = report.dims;
        let title = format!("volpaint bench, {nx}x{ny}x{nz}");
        let text = crate::bench::plot::pareto_png(&report.rows, &title, path, 960, 640)?;
        if !text {
            eprintln!(
                "warning: no TrueType font found (set VOLPAINT_FONT): plot drawn without text"
            );
        }
        println!("wrote {}", path.display());
    }
    Ok(())
}
