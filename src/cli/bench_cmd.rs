//! `volpaint bench`: measure the speed/accuracy trade on one volume (the
//! phantom by default), every configuration in one run.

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
    /// Phantom edge length when no --volume is given.
    #[arg(long, default_value_t = 256)]
    pub size: usize,
    /// Runs per timing (the best is reported).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Write the rows as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    #[command(flatten)]
    pub raw: RawArgs,
}

pub fn run(args: BenchArgs) -> Result<()> {
    let (volume, labels, truth) = match (&args.volume, &args.labels) {
        (Some(v), Some(l)) => {
            let volume = super::load_volume(v, &args.raw)?;
            let labels = super::train_cmd::load_labels(l, &volume)?;
            let truth = match &args.truth {
                Some(t) => Some(super::classify_cmd::load_truth_mask(
                    t,
                    &volume,
                    args.truth_label,
                )?),
                None => None,
            };
            (volume, labels, truth)
        }
        (Some(_), None) => anyhow::bail!("--volume needs --labels (the paint to train from)"),
        _ => {
            let ph = phantom::generate(&PhantomParams {
                size: args.size,
                ..PhantomParams::default()
            })?;
            let mut paint = PaintSession::for_volume(&ph.volume);
            for s in &ph.strokes {
                paint.apply(s)?;
            }
            let truth = ph.truth_mask(Tissue::Brain);
            (ph.volume, paint.into_labels(), Some(truth))
        }
    };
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
    if let Some(path) = &args.json {
        crate::volume::write_atomic(path, serde_json::to_string_pretty(&rows)?.as_bytes())?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
