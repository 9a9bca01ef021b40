//! `volpaint features`: compute a volume's feature bank, time it, and
//! optionally write the features (as the learners see them) to a 4-D NIfTI
//! for inspection in any viewer.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::Args;

use super::RawArgs;
use crate::features::{FeatureChoice, FeatureSpec};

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
