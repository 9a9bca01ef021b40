//! `volpaint pyramid`: a multiscale OME-Zarr pyramid of a volume.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use super::RawArgs;
use crate::volume::chunks::VolumeChunks;
use crate::volume::zarr::{self, Compression, PyramidOptions, ZarrVolume};

#[derive(Debug, Args)]
pub struct PyramidArgs {
    /// Volume to downsample (a Zarr store is streamed; NIfTI/NRRD are loaded).
    #[arg(long)]
    pub volume: PathBuf,
    /// Output store (OME-Zarr 0.5 multiscales: arrays 0, 1, ...).
    #[arg(long)]
    pub out: PathBuf,
    /// Chunk edge in voxels of every level.
    #[arg(long, default_value_t = 64)]
    pub chunk: usize,
    /// Most levels (level 0 included); stops earlier once a level fits one chunk.
    #[arg(long, default_value_t = 8)]
    pub levels: usize,
    /// Chunk compression: zstd[:level], gzip[:level] or none.
    #[arg(long, default_value = "zstd")]
    pub compression: Compression,
    #[command(flatten)]
    pub raw: RawArgs,
}

pub fn run(args: PyramidArgs) -> Result<()> {
    super::check_output_not_input(&args.out, &[&args.volume])?;
    if args.chunk == 0 || args.levels == 0 {
        anyhow::bail!("--chunk and --levels must be at least 1");
    }
    let options = PyramidOptions {
        chunk: [args.chunk; 3],
        compression: args.compression,
        max_levels: args.levels,
        show_progress: true,
    };
    let file = args
        .volume
        .file_name()
        .map_or("volume".into(), |s| s.to_string_lossy().into_owned());
    // "scan.nii.gz" -> "scan"
    let name = file.split('.').next().unwrap_or("volume").to_string();
    let levels = if zarr::is_zarr_path(&args.volume) {
        let source = ZarrVolume::open(&args.volume)?;
        zarr::write_pyramid(&source, &args.out, &name, &options)?
    } else {
        let volume = super::load_volume(&args.volume, &args.raw)?;
        let source = VolumeChunks {
            volume: &volume,
            chunk: options.chunk,
        };
        zarr::write_pyramid(&source, &args.out, &name, &options)?
    };
    for k in 0..levels {
        let d = zarr::level_dims(ZarrVolume::open_level(&args.out, 0)?.dims(), k);
        println!("level {k}: {}x{}x{}", d[0], d[1], d[2]);
    }
    println!("wrote {} ({levels} level(s))", args.out.display());
    Ok(())
}
