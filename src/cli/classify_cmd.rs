//! `volpaint classify`: apply a saved model to a whole volume.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};

use super::RawArgs;
use crate::classify::apply::classify_volume;
use crate::classify::metrics;
use crate::classify::model::ModelFile;
use crate::volume::Volume;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Device {
    Cpu,
    Gpu,
    Auto,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Normalise {
    /// The training volume's normalisation (recorded in the model).
    Trained,
    /// This volume's own 1st/99th percentiles (for differently scaled scans).
    Percentile,
}

#[derive(Debug, Args)]
pub struct ClassifyArgs {
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long)]
    pub volume: PathBuf,
    /// Certainty volume to write (float32 NIfTI, 4-D when several materials).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value_t = Device::Auto)]
    pub device: Device,
    #[arg(long, value_enum, default_value_t = Normalise::Trained)]
    pub normalise: Normalise,
    /// Ground truth (NIfTI) to score the first material against.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Truth voxels equal to this value are the material (default: any value > 0).
    #[arg(long)]
    pub truth_label: Option<u8>,
    /// Certainty above which a voxel counts as the material for --truth scoring.
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f32,
    #[command(flatten)]
    pub raw: RawArgs,
}

pub fn run(args: ClassifyArgs) -> Result<()> {
    let model = ModelFile::load(&args.model)?;
    let volume = super::load_volume(&args.volume, &args.raw)?;
    for w in model.check_volume(&volume)? {
        eprintln!("warning: {w}");
    }
    let spec = match args.normalise {
        Normalise::Trained => model.features.clone(),
        Normalise::Percentile => model.spec_with_percentile_normalisation(&volume),
    };
    match args.device {
        Device::Gpu => bail!(
            "--device gpu: the Vulkan classification path is not part of this build yet; use --device cpu"
        ),
        Device::Auto => eprintln!("device: cpu (auto; the GPU path is not built yet)"),
        Device::Cpu => eprintln!("device: cpu"),
    }
    let mut channels = Vec::new();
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
    let refs: Vec<&[f32]> = channels.iter().map(|c| c.as_slice()).collect();
    crate::volume::nifti::write_f32_channels(
        &args.out,
        volume.dims(),
        volume.spacing_mm(),
        volume.world_from_voxel(),
        &refs,
    )?;
    println!("wrote {}", args.out.display());
    if let Some(truth_path) = &args.truth {
        let truth_mask = load_truth_mask(truth_path, &volume, args.truth_label)?;
        let pred = metrics::certainty_to_mask(&channels[0], args.threshold);
        println!("dice vs truth: {:.4}", metrics::dice(&pred, &truth_mask));
    }
    Ok(())
}

/// A truth volume as a mask on `volume`'s grid: voxels equal to `label`, or
/// any value > 0 when no label is given.
pub fn load_truth_mask(path: &Path, volume: &Volume, label: Option<u8>) -> Result<Vec<bool>> {
    let truth = crate::volume::nifti::read(path)
        .with_context(|| format!("reading truth {}", path.display()))?;
    if !volume.same_grid(truth.dims(), truth.world_from_voxel()) {
        bail!(
            "{}: truth is on a different grid ({:?} voxels) than the volume ({:?})",
            path.display(),
            truth.dims(),
            volume.dims()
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
