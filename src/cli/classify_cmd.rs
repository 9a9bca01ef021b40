//! `volpaint classify`: apply a saved model to a whole volume.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};

use super::RawArgs;
use crate::classify::apply::classify_volume;
use crate::classify::metrics;
use crate::classify::model::{ApplyWarning, ModelFile, NormaliseMode};
use crate::gpu::{
    CertaintyFormat, GpuClassifier, GpuClassifyOptions, GpuContext, GpuOptions, WeightSource,
};
use crate::volume::nifti::{self, CertaintyDtype};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Device {
    Cpu,
    Gpu,
    Auto,
}

/// Texel format of the GPU certainty image (the output file is f32 either way).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CertaintyFormatArg {
    /// 16-bit UNORM: quantisation error ≤ 0.5/65535 (7.6e-6).
    R16,
    /// 32-bit float.
    R32f,
}

/// Where the GPU MLP shader reads its weights from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum GpuWeightsArg {
    Auto,
    Push,
    Uniform,
    Storage,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Normalise {
    /// The training volume's normalisation (recorded in the model).
    Trained,
    /// This volume's own 1st/99th percentiles (for differently scaled scans).
    Percentile,
    /// Percentile when this volume's 1st/99th percentiles differ from the
    /// training volume's by more than 10 % of its range, else trained.
    Auto,
}

impl From<Normalise> for NormaliseMode {
    fn from(n: Normalise) -> NormaliseMode {
        match n {
            Normalise::Trained => NormaliseMode::Trained,
            Normalise::Percentile => NormaliseMode::Percentile,
            Normalise::Auto => NormaliseMode::Auto,
        }
    }
}

/// Prints `warnings`, and under `auto` what it chose (an intensity shift
/// is then reported as the choice, not as advice).
pub(crate) fn report_normalisation(
    warnings: &[ApplyWarning],
    mode: Normalise,
    percentile_chosen: bool,
) {
    for w in warnings {
        if mode == Normalise::Auto && matches!(w, ApplyWarning::IntensityShift { .. }) {
            continue;
        }
        eprintln!("warning: {w}");
    }
    if mode == Normalise::Auto && percentile_chosen {
        let detail = warnings
            .iter()
            .find_map(|w| match w {
                ApplyWarning::IntensityShift { channel, trained, found } => Some(format!(
                    "channel {channel}: 1st-99th percentile {:.4}..{:.4} here, {:.4}..{:.4} when trained",
                    found.0, found.1, trained.0, trained.1
                )),
                _ => None,
            })
            .unwrap_or_default();
        eprintln!("normalise auto: the intensities differ from the training volume's by more than 10 % of its range ({detail}); applying this volume's percentile normalisation (--normalise trained keeps the trained one)");
    }
}

#[derive(Debug, Args)]
pub struct ClassifyArgs {
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long)]
    pub volume: PathBuf,
    /// Certainty volume to write: NIfTI (.nii, .nii.gz, .hdr) or Zarr
    /// (.zarr); 4-D when several materials. Its value type: --out-dtype.
    #[arg(long)]
    pub out: PathBuf,
    /// cpu, gpu (Vulkan compute), or auto: a hardware GPU when there is
    /// one, else the CPU (a software Vulkan driver such as lavapipe is slower
    /// than the CPU path, so auto does not pick it; --device gpu does).
    #[arg(long, value_enum, default_value_t = Device::Auto)]
    pub device: Device,
    /// Vulkan adapter to use (substring of its name; also VOLPAINT_ADAPTER).
    #[arg(long)]
    pub adapter: Option<String>,
    /// Certainty image format on the GPU.
    #[arg(long, value_enum, default_value_t = CertaintyFormatArg::R16)]
    pub certainty_format: CertaintyFormatArg,
    /// Where the GPU MLP reads its weights (auto: push constants if they fit,
    /// else a uniform block, else a storage buffer).
    #[arg(long, value_enum, default_value_t = GpuWeightsArg::Auto)]
    pub gpu_weights: GpuWeightsArg,
    #[arg(long, value_enum, default_value_t = Normalise::Auto)]
    pub normalise: Normalise,
    /// Ground truth (NIfTI) to score the first material against.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Truth voxels equal to this value are the material (default: any value > 0).
    #[arg(long)]
    pub truth_label: Option<u8>,
    /// Certainty at or above which a voxel counts as the material for --truth scoring.
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f32,
    /// Classify out of core within this much memory (e.g. 512M, 2G): the
    /// volume is read, classified and written in chunk-aligned bricks with a
    /// one-voxel halo (same result as in memory). Implied, at 1G, for Zarr
    /// volumes and outputs.
    #[arg(long, value_parser = super::bricked::parse_memory)]
    pub memory_limit: Option<u64>,
    /// Classify only part i of n (0-based, e.g. 3/8) of a Zarr volume into a
    /// Zarr output: parts are disjoint runs of whole chunks, so n processes
    /// (a Slurm array, GNU parallel, Dask) fill one output with no coordination.
    #[arg(long)]
    pub block: Option<crate::bricks::Block>,
    /// Compression of a Zarr output: zstd[:level], gzip[:level] or none.
    #[arg(long, default_value = "zstd")]
    pub compression: crate::volume::zarr::Compression,
    /// Value type of the certainty: f32, or quantised to u16 (error ≤
    /// 0.5/65535) or u8 (≤ 0.5/255) for a half or a quarter of the bytes.
    /// NIfTI stores u16/u8 with scl_slope, so nibabel, ITK and Slicer read
    /// floats in [0, 1]. Default: u16 for .nii.gz, f32 for .nii and Zarr.
    #[arg(long, alias = "certainty-type")]
    pub out_dtype: Option<CertaintyDtype>,
    /// Do not fsync the output before renaming it into place. The rename
    /// stays atomic for other processes, but after a power loss the output
    /// may be empty. For scratch outputs of large batches: the sync is
    /// ~20 % of a 256³ classify (BENCHMARKS.md, "Batch output").
    #[arg(long)]
    pub no_sync: bool,
    #[command(flatten)]
    pub raw: RawArgs,
}

/// A Vulkan context without validation (the user's run, not a test).
pub(crate) fn open_gpu(adapter: Option<&str>) -> Result<std::sync::Arc<GpuContext>> {
    Ok(GpuContext::new(&GpuOptions {
        validation: false,
        adapter: adapter.map(str::to_owned),
        ..Default::default()
    })?)
}

pub fn run(args: ClassifyArgs) -> Result<()> {
    super::check_output_not_input(&args.out, &[&args.volume, &args.model])?;
    crate::volume::set_sync_writes(!args.no_sync);
    if !(0.0..=1.0).contains(&args.threshold) {
        bail!(
            "--threshold must be a certainty between 0 and 1, got {}",
            args.threshold
        );
    }
    if super::bricked::wants_bricks(&args) {
        return super::bricked::classify(args);
    }
    let model = ModelFile::load(&args.model)?;
    // The volume is read (a .nii.gz decoded) on a worker while Vulkan
    // starts for `--device`: the two are 30-150 ms each on Colin27 and
    // 256³ (BENCHMARKS.md, "Batch output"). The device depends on the
    // bank's layout only, which the model's spec already has.
    let (volume, gpu) = std::thread::scope(|scope| {
        let reading = scope.spawn(|| super::load_volume(&args.volume, &args.raw));
        let gpu = select_device(&args, &model.features);
        let volume = reading
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
        (volume, gpu)
    });
    let volume = volume?;
    // Validate the truth before the (long) classification, not after.
    let truth_mask = match &args.truth {
        Some(t) => Some(load_truth_mask(
            t,
            volume.dims(),
            volume.world_from_voxel(),
            args.truth_label,
        )?),
        None => None,
    };
    let warnings = model.check_volume(&volume)?;
    let (spec, percentile) = model.spec_for_stats(volume.all_stats(), args.normalise.into());
    report_normalisation(&warnings, args.normalise, percentile);
    let gpu = gpu?;
    let mut channels = Vec::new();
    match gpu {
        None => {
            if spec.bank.is_some() {
                // Filtered once here (and timed); the materials below read
                // the cached planes.
                let t = Instant::now();
                let spin = crate::progress::spinner("feature bank", true);
                let planes = crate::features::BankPlanes::for_volume(&spec, &volume)?;
                spin.finish_and_clear();
                println!(
                    "feature bank: {} features in {:.3} s",
                    planes.len(),
                    t.elapsed().as_secs_f64()
                );
            }
            for m in &model.materials {
                let t = Instant::now();
                let c = classify_volume(m.classifier.as_classifier(), &spec, &volume, true)?;
                println!(
                    "material '{}' ({}): classified {} voxels in {:.3} s",
                    m.name,
                    m.classifier.summary(),
                    volume.voxel_count(),
                    t.elapsed().as_secs_f64()
                );
                channels.push(c);
            }
        }
        Some(ctx) => {
            let options = gpu_options(&args);
            let mut classifier = GpuClassifier::new(&ctx);
            let upload_s = classifier.upload(&volume)?;
            println!(
                "uploaded {} voxels in {upload_s:.3} s",
                volume.voxel_count()
            );
            for m in &model.materials {
                let t = Instant::now();
                let out = classifier.classify(&m.classifier, &spec, &options)?;
                let dispatch = out
                    .timing
                    .dispatch_gpu_s
                    .map_or("n/a".to_string(), |s| format!("{s:.3} s"));
                // The bank is filtered once per run (later materials reuse it).
                let bank = match (out.bank_memory, out.timing.bank_wall_s) {
                    (Some(mem), s) if s > 0.0 => format!(
                        ", feature bank filtered in {s:.3} s ({:.0} MiB of images, {:.0} MiB of pass planes)",
                        mem.images_bytes as f64 / (1024.0 * 1024.0),
                        mem.planes_bytes as f64 / (1024.0 * 1024.0)
                    ),
                    (Some(_), _) => ", feature bank reused".to_string(),
                    (None, _) => String::new(),
                };
                println!(
                    "material '{}' ({}): classified {} voxels in {:.3} s on the GPU ({:?}; dispatch {dispatch}, readback {:.3} s{bank})",
                    m.name,
                    m.classifier.summary(),
                    volume.voxel_count(),
                    t.elapsed().as_secs_f64(),
                    out.path,
                    out.timing.readback_wall_s
                );
                channels.push(out.values);
            }
        }
    }
    let refs: Vec<&[f32]> = channels.iter().map(|c| c.as_slice()).collect();
    write_certainty_nifti(
        &args,
        volume.dims(),
        volume.spacing_mm(),
        volume.world_from_voxel(),
        &refs,
    )?;
    if let Some(truth_mask) = &truth_mask {
        let pred = metrics::certainty_to_mask(&channels[0], args.threshold);
        println!("dice vs truth: {:.4}", metrics::dice(&pred, truth_mask));
    }
    Ok(())
}

/// Writes the certainty channels to the NIfTI output with the chosen type,
/// saying when the file has to be NIfTI-2 and what was written.
pub(crate) fn write_certainty_nifti(
    args: &ClassifyArgs,
    dims: [usize; 3],
    spacing_mm: [f32; 3],
    world_from_voxel: glam::DMat4,
    channels: &[&[f32]],
) -> Result<()> {
    let dtype = args
        .out_dtype
        .unwrap_or_else(|| CertaintyDtype::for_path(&args.out));
    note_nifti2(dims, channels.len());
    let t = Instant::now();
    nifti::write_certainty(
        &args.out,
        dims,
        spacing_mm,
        world_from_voxel,
        channels,
        dtype,
    )?;
    println!(
        "wrote {} ({dtype:?}) in {:.3} s",
        args.out.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Says so when an output of `dims` × `channels` has to be NIfTI-2.
pub(crate) fn note_nifti2(dims: [usize; 3], channels: usize) {
    if nifti::version_for(dims, channels) == nifti::Version::Two {
        println!(
            "note: {dims:?} × {channels} exceeds NIfTI-1's {} per axis: writing NIfTI-2 (nibabel, ITK ≥ 5 and FSL ≥ 6 read it)",
            nifti::NIFTI1_MAX_DIM
        );
    }
}

/// The GPU options the arguments ask for.
pub(crate) fn gpu_options(args: &ClassifyArgs) -> GpuClassifyOptions {
    GpuClassifyOptions {
        format: match args.certainty_format {
            CertaintyFormatArg::R16 => CertaintyFormat::R16Unorm,
            CertaintyFormatArg::R32f => CertaintyFormat::R32Float,
        },
        weights: match args.gpu_weights {
            GpuWeightsArg::Auto => WeightSource::Auto,
            GpuWeightsArg::Push => WeightSource::PushConstants,
            GpuWeightsArg::Uniform => WeightSource::Uniform,
            GpuWeightsArg::Storage => WeightSource::Storage,
        },
        ..GpuClassifyOptions::default()
    }
}

/// The Vulkan context `--device` asks for (None: the CPU), saying which.
pub(crate) fn select_device(
    args: &ClassifyArgs,
    spec: &crate::features::FeatureSpec,
) -> Result<Option<std::sync::Arc<GpuContext>>> {
    // A bank the GPU path cannot bind is classified on the CPU.
    if let Err(why) = crate::gpu::bank::fits_gpu(spec) {
        if args.device == Device::Gpu {
            bail!("--device gpu: {why}; use --device cpu or auto");
        }
        eprintln!("device: cpu ({why})");
        return Ok(None);
    }
    Ok(match args.device {
        Device::Cpu => {
            eprintln!("device: cpu");
            None
        }
        Device::Gpu => {
            let ctx = open_gpu(args.adapter.as_deref())
                .context("--device gpu (use --device cpu to classify without Vulkan)")?;
            eprintln!("device: gpu ({})", ctx.adapter().name);
            Some(ctx)
        }
        Device::Auto => match open_gpu(args.adapter.as_deref()) {
            Ok(ctx) if auto_uses(ctx.adapter().device_type) => {
                eprintln!("device: gpu ({}, auto)", ctx.adapter().name);
                Some(ctx)
            }
            Ok(ctx) => {
                eprintln!(
                    "device: cpu (auto: the only Vulkan adapter, {}, is a CPU driver and slower than the CPU path; --device gpu forces it)",
                    ctx.adapter().name
                );
                None
            }
            Err(e) => {
                eprintln!("device: cpu (auto: no GPU: {e})");
                None
            }
        },
    })
}

/// Whether `--device auto` classifies on an adapter of this type: any
/// hardware or virtual GPU, not a CPU driver (lavapipe is slower than the
/// CPU path on the same cores).
fn auto_uses(device_type: ash::vk::PhysicalDeviceType) -> bool {
    device_type != ash::vk::PhysicalDeviceType::CPU
}

/// A truth volume as a mask on `volume`'s grid: voxels equal to `label`, or
/// any value > 0 when no label is given.
pub fn load_truth_mask(
    path: &Path,
    dims: [usize; 3],
    world_from_voxel: glam::DMat4,
    label: Option<u8>,
) -> Result<Vec<bool>> {
    let truth = crate::volume::nifti::read(path)
        .with_context(|| format!("reading truth {}", path.display()))?;
    if truth.channels() != 1 {
        bail!("{}: a truth volume has one channel", path.display());
    }
    if !truth.same_grid(dims, world_from_voxel) {
        bail!(
            "{}: truth is on a different grid ({:?} voxels) than the volume ({dims:?})",
            path.display(),
            truth.dims(),
        );
    }
    Ok((0..truth.voxel_count())
        .map(|i| {
            let v = truth.data().get_f32(i);
            match label {
                Some(l) => v == l as f32,
                None => v > 0.0,
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use ash::vk::PhysicalDeviceType as T;

    #[test]
    fn auto_takes_any_gpu_and_leaves_a_cpu_driver() {
        for t in [T::DISCRETE_GPU, T::INTEGRATED_GPU, T::VIRTUAL_GPU] {
            assert!(super::auto_uses(t), "{t:?}");
        }
        assert!(!super::auto_uses(T::CPU));
    }
}
