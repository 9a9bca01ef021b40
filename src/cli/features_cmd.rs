//! `volpaint features`: compute a volume's feature bank, time it, and
//! optionally write the features (as the learners see them) to a 4-D NIfTI
//! for inspection in any viewer.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::Args;

use super::RawArgs;
use crate::features::{BankPlanes, FeatureChoice, FeatureSpec};
use crate::gpu::bank::{BankFormat, BankOptions};
use crate::gpu::GpuClassifier;
use crate::volume::Volume;

#[derive(Debug, Args)]
pub struct FeaturesArgs {
    #[arg(long)]
    pub volume: PathBuf,
    /// Bank groups (as `train --features`; the paper's inputs are ignored here).
    #[arg(long, default_value = "bank")]
    pub features: String,
    /// Scales σ in mm, comma-separated (default 0.7,1,1.6,3.5,5).
    #[arg(long)]
    pub scales: Option<String>,
    /// Compute the bank this many times and report each time (the first
    /// includes page faults of fresh buffers).
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
    /// Write the normalised bank features, one 4-D channel each, here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also filter the bank on the GPU (Vulkan compute), in each storage
    /// format of its feature images, and report the time, the GPU memory
    /// and the max |GPU − CPU| per feature kind.
    #[arg(long)]
    pub gpu: bool,
    /// Vulkan adapter for --gpu (substring of its name).
    #[arg(long)]
    pub adapter: Option<String>,
    /// --gpu: z/y passes through shared memory (true) or image loads
    /// (false); default by adapter (shared memory on GPUs).
    #[arg(long)]
    pub gpu_tiled: Option<bool>,
    #[command(flatten)]
    pub raw: RawArgs,
}

pub fn run(args: FeaturesArgs) -> Result<()> {
    if let Some(out) = &args.out {
        super::check_output_not_input(out, &[&args.volume])?;
    }
    let volume = super::load_volume(&args.volume, &args.raw)?;
    let choice = FeatureChoice::parse(&args.features, args.scales.as_deref(), volume.channels())?;
    let Some(bank) = choice.bank else {
        bail!("--features names no bank group (e.g. bank, smooth, hessian)");
    };
    let [nx, ny, nz] = volume.dims();
    let mut planes = None;
    let mut spec = None;
    for run in 0..args.repeat.max(1) {
        let t = Instant::now();
        let (s, p) = FeatureSpec::for_volume_with_bank(&volume, choice.inputs, Some(bank.clone()))?;
        println!(
            "run {}: {} bank features of {nx}x{ny}x{nz} ({} threads) in {:.3} s (filtering, eigenvalues and fitting the normalisation)",
            run + 1,
            s.bank_len(),
            rayon::current_num_threads(),
            t.elapsed().as_secs_f64()
        );
        planes = p;
        spec = Some(s);
    }
    let (spec, planes) = (spec.expect("one run"), planes.expect("a bank"));
    let names = spec
        .bank
        .as_ref()
        .map(|b| b.names(spec.channels))
        .unwrap_or_default();
    println!("features: {}", names.join(", "));
    if args.gpu {
        gpu_runs(&args, &volume, &spec, &planes, &names)?;
    }
    if let Some(out) = &args.out {
        let refs: Vec<&[f32]> = (0..planes.len()).map(|f| planes.plane(f)).collect();
        crate::volume::nifti::write_f32_channels(
            out,
            volume.dims(),
            volume.spacing_mm(),
            volume.world_from_voxel(),
            &refs,
        )?;
        println!(
            "wrote {} ({} channels in the order above)",
            out.display(),
            refs.len()
        );
    }
    Ok(())
}

/// The bank on the GPU in every storage format, against the CPU's planes.
fn gpu_runs(
    args: &FeaturesArgs,
    volume: &Volume,
    spec: &FeatureSpec,
    cpu: &BankPlanes,
    names: &[String],
) -> Result<()> {
    let ctx = super::classify_cmd::open_gpu(args.adapter.as_deref())?;
    let mut gpu = GpuClassifier::new(&ctx);
    let upload_s = gpu.upload(volume)?;
    println!(
        "gpu: {} (volume upload {upload_s:.3} s)",
        ctx.adapter().name
    );
    let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
    for format in BankFormat::ALL {
        for run in 0..args.repeat.max(1) {
            let options = BankOptions {
                format,
                tiled: args.gpu_tiled,
            };
            let (features, images) = gpu.bank_features(spec, options)?;
            let (mut filters, mut eigen) = (0.0f32, 0.0f32);
            for (f, name) in names.iter().enumerate() {
                let d = features[f]
                    .iter()
                    .zip(cpu.plane(f))
                    .map(|(g, c)| (g - c).abs())
                    .fold(0.0f32, f32::max);
                if name.starts_with("hess") || name.starts_with("st") {
                    eigen = eigen.max(d);
                } else {
                    filters = filters.max(d);
                }
            }
            let gpu_s = images
                .gpu_s
                .map_or("no timestamps".to_string(), |s| format!("{s:.3} s GPU"));
            println!(
                "gpu {} run {}: {} features in {:.3} s wall ({gpu_s}); images {:.0} MiB, pass planes {:.0} MiB; max |GPU - CPU| {filters:.2e} (filters), {eigen:.2e} (eigenvalues)",
                format.name(),
                run + 1,
                features.len(),
                images.wall_s,
                mib(images.memory.images_bytes),
                mib(images.memory.planes_bytes),
            );
        }
    }
    Ok(())
}
