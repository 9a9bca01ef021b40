//! `volpaint phantom`: write the default data set, its truth and its strokes.

use crate::paint::phantom_strokes;
use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use crate::paint::PaintSession;
use crate::volume::nifti;
use crate::volume::phantom::{self, PhantomParams};

#[derive(Debug, Args)]
pub struct PhantomArgs {
    /// Output folder (phantom.nii.gz, truth.nii.gz, labels.nii.gz).
    #[arg(long)]
    pub out: PathBuf,
    /// Edge length in voxels.
    #[arg(long, default_value_t = 128)]
    pub size: usize,
    /// The RGB ("colour cryosection") variant.
    #[arg(long)]
    pub rgb: bool,
    #[arg(long, default_value_t = PhantomParams::default().seed)]
    pub seed: u64,
    /// Overwrite existing files (labels.nii.gz may hold a user's paint).
    #[arg(long)]
    pub force: bool,
    /// nifti (volume, truth, strokes) or zarr: phantom.zarr streamed chunk by
    /// chunk (for volumes larger than memory; no truth or strokes).
    #[arg(long, default_value = "nifti", value_parser = ["nifti", "zarr"])]
    pub format: String,
    /// Chunk edge of a Zarr phantom.
    #[arg(long, default_value_t = 64)]
    pub chunk: usize,
}

pub fn run(args: PhantomArgs) -> Result<()> {
    let params = PhantomParams {
        size: args.size,
        seed: args.seed,
        rgb: args.rgb,
        ..PhantomParams::default()
    };
    if args.format == "zarr" {
        if args.chunk == 0 {
            anyhow::bail!("--chunk must be at least 1");
        }
        let compression = crate::volume::zarr::Compression::default();
        return super::bricked::write_phantom_zarr(
            &args.out,
            &params,
            args.chunk,
            compression,
            args.force,
        );
    }
    if !args.force {
        for name in ["phantom.nii.gz", "truth.nii.gz", "labels.nii.gz"] {
            let p = args.out.join(name);
            if p.exists() {
                anyhow::bail!("{} exists; pass --force to overwrite it", p.display());
            }
        }
    }
    let spin = crate::progress::spinner("generating the phantom", true);
    let ph = phantom::generate(&params)?;
    spin.finish_and_clear();
    let v = &ph.volume;
    let volume_path = super::out_path(&args.out, "phantom.nii.gz")?;
    nifti::write(&volume_path, v)?;
    let truth_path = super::out_path(&args.out, "truth.nii.gz")?;
    nifti::write_u8_labels(
        &truth_path,
        v.dims(),
        v.spacing_mm(),
        v.world_from_voxel(),
        &ph.truth,
    )?;
    let mut paint = PaintSession::for_volume(v);
    for stroke in &phantom_strokes(&ph) {
        paint.apply(stroke)?;
    }
    let labels_path = super::out_path(&args.out, "labels.nii.gz")?;
    paint.labels().save_nifti(&labels_path, v)?;
    println!("wrote {}", volume_path.display());
    println!(
        "wrote {} (truth: 0 background, 1 brain, 2 lesion, 3 skull, 4 scalp)",
        truth_path.display()
    );
    println!(
        "wrote {} ({} built-in strokes; 1 = out, 2 = brain, 3 = lesion)",
        labels_path.display(),
        phantom_strokes(&ph).len()
    );
    Ok(())
}
