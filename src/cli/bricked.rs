//! `volpaint classify` out of core (Zarr stores, `--memory-limit`,
//! `--block i/n`) and `phantom --format zarr`: see [`crate::bricks`].

use std::path::Path;

use anyhow::{bail, Result};

use super::classify_cmd::{gpu_options, load_truth_mask, select_device, ClassifyArgs, Normalise};
use crate::bricks::{self, Block, BrickOptions, Engine, DEFAULT_CHUNK};
use crate::classify::metrics;
use crate::classify::model::{ApplyWarning, ModelFile};
use crate::classify::Classifier;
use crate::features::PositionMode;
use crate::volume::chunks::{ChunkGrid, ChunkSink, ChunkSource, MemorySink, VolumeChunks};
use crate::volume::zarr::{self, ZarrCertaintySink, ZarrVolume};
use crate::volume::Volume;

/// The budget for Zarr inputs/outputs when `--memory-limit` is not given.
const DEFAULT_LIMIT: u64 = 1 << 30;

pub fn parse_memory(s: &str) -> Result<u64, String> {
    bricks::parse_memory_size(s).map_err(|e| e.to_string())
}

/// True when `classify` should take the bricked path.
pub fn wants_bricks(args: &ClassifyArgs) -> bool {
    args.memory_limit.is_some()
        || args.block.is_some()
        || zarr::is_zarr_path(&args.volume)
        || zarr::is_zarr_path(&args.out)
        || args.certainty_type != "f32"
}

enum Source {
    Zarr(Box<ZarrVolume>),
    Memory(Box<Volume>),
}

pub fn classify(args: ClassifyArgs) -> Result<()> {
    if !(0.0..=1.0).contains(&args.threshold) {
        bail!(
            "--threshold must be a certainty between 0 and 1, got {}",
            args.threshold
        );
    }
    let zarr_in = zarr::is_zarr_path(&args.volume);
    let zarr_out = zarr::is_zarr_path(&args.out);
    let block = args.block.unwrap_or(Block::ALL);
    if args.block.is_some() && !(zarr_in && zarr_out) {
        bail!(
            "--block needs a Zarr volume and a Zarr output (--volume data.zarr --out certainty.zarr): parts of a NIfTI file cannot be read or written independently"
        );
    }
    if args.certainty_type != "f32" && !zarr_out {
        bail!(
            "--certainty-type {} applies to a Zarr output; NIfTI certainty is float32",
            args.certainty_type
        );
    }
    if args.truth.is_some() && zarr_out {
        bail!(
            "--truth scores a NIfTI output; with a Zarr output, score the merged store afterwards"
        );
    }
    let model = ModelFile::load(&args.model)?;
    let source = if zarr_in {
        Source::Zarr(Box::new(ZarrVolume::open(&args.volume)?))
    } else {
        Source::Memory(Box::new(super::load_volume(&args.volume, &args.raw)?))
    };
    let memory_chunks;
    let chunked: &dyn ChunkSource = match &source {
        Source::Zarr(z) => z.as_ref(),
        Source::Memory(v) => {
            memory_chunks = VolumeChunks {
                volume: v,
                chunk: DEFAULT_CHUNK,
            };
            &memory_chunks
        }
    };
    let info = chunked.info();
    if info.channels != model.features.channels {
        bail!(
            "the model expects {}-channel data, {} has {} channel(s)",
            model.features.channels,
            args.volume.display(),
            info.channels
        );
    }
    // Statistics: the in-memory volume has them; a store only when
    // percentile normalisation needs them (a streaming pass). `auto` does
    // not pay for that pass on a store: it keeps the trained normalisation.
    let stats = match (&source, args.normalise) {
        (Source::Memory(v), _) => Some(v.all_stats().to_vec()),
        (Source::Zarr(_), Normalise::Auto) => {
            eprintln!("normalise auto: a Zarr store's statistics need a streaming pass, so the trained normalisation is kept (--normalise percentile computes them)");
            None
        }
        (Source::Zarr(_), Normalise::Percentile) => {
            let spin = crate::progress::spinner("volume statistics (streaming pass)", true);
            let s = bricks::stream_stats(chunked);
            spin.finish_and_clear();
            Some(s?)
        }
        (Source::Zarr(_), Normalise::Trained) => None,
    };
    let mut warnings = match &source {
        Source::Memory(v) => model.check_volume(v)?,
        Source::Zarr(_) => {
            let mut w = stats
                .as_deref()
                .map(|s| model.intensity_shifts(s))
                .unwrap_or_default();
            if model.features.inputs.position == Some(PositionMode::Grid)
                && model.provenance.source.dims != info.dims
            {
                w.push(ApplyWarning::PositionOnOtherGrid {
                    trained: model.provenance.source.dims,
                    found: info.dims,
                });
            }
            w
        }
    };
    let spec = match &stats {
        Some(stats) => {
            let (spec, percentile) = model.spec_for_stats(stats, args.normalise.into());
            super::classify_cmd::report_normalisation(&warnings, args.normalise, percentile);
            spec
        }
        None => {
            for w in warnings.drain(..) {
                eprintln!("warning: {w}");
            }
            model.features.clone()
        }
    };
    let limit = args.memory_limit.unwrap_or(DEFAULT_LIMIT);
    let names: Vec<String> = model.materials.iter().map(|m| m.name.clone()).collect();
    let truth_mask = match (&args.truth, &source) {
        (Some(t), Source::Memory(v)) => Some(load_truth_mask(t, v, args.truth_label)?),
        (Some(t), Source::Zarr(z)) => {
            let v = z.load()?;
            Some(load_truth_mask(t, &v, args.truth_label)?)
        }
        (None, _) => None,
    };
    let zarr_sink;
    let mut memory_sink = None;
    let sink: &dyn ChunkSink = if zarr_out {
        zarr_sink = ZarrCertaintySink::create(
            &args.out,
            &info,
            chunked.chunk_shape(),
            &names,
            args.compression,
            match args.certainty_type.as_str() {
                "u16" => crate::volume::DType::U16,
                "u8" => crate::volume::DType::U8,
                _ => crate::volume::DType::F32,
            },
        )?;
        &zarr_sink
    } else {
        let n = info.dims.iter().product::<usize>() as u64;
        crate::volume::check_allocation(n * 4 * names.len() as u64, "the certainty volume")?;
        memory_sink.insert(MemorySink::new(
            info.dims,
            chunked.chunk_shape(),
            names.len(),
        ))
    };
    let classifiers: Vec<&dyn Classifier> = model
        .materials
        .iter()
        .map(|m| m.classifier.as_classifier())
        .collect();
    let options = BrickOptions {
        memory_limit_bytes: limit,
        block,
        show_progress: true,
    };
    let ctx = select_device(&args, &spec)?;
    let mut gpu_bricks = ctx.map(|ctx| {
        bricks::gpu::GpuBricks::new(
            &ctx,
            model
                .materials
                .iter()
                .map(|m| m.classifier.clone())
                .collect(),
            gpu_options(&args),
        )
    });
    let engine = match gpu_bricks.as_mut() {
        Some(g) => Engine::Gpu(g),
        None => Engine::Cpu,
    };
    let report = bricks::classify_chunked(chunked, &spec, &classifiers, sink, &options, engine)?;
    let voxels: usize = report.chunks_written * info.dims.iter().product::<usize>()
        / ChunkGrid::new(info.dims, chunked.chunk_shape())?
            .len()
            .max(1);
    println!(
        "part {}/{}: classified {} chunk(s) (~{} voxels, {} material(s)) in {} brick(s) of up to {} chunk(s) in {:.3} s; decoded {} source chunk(s); planned peak {} MiB (chunk cache up to {} MiB) of --memory-limit {} MiB",
        block.index,
        block.count,
        report.chunks_written,
        voxels,
        names.len(),
        report.bricks,
        report.window_chunks,
        report.elapsed_s,
        report.chunks_decoded,
        report.planned_bytes >> 20,
        report.cache_bytes >> 20,
        limit >> 20
    );
    if let Some(g) = &gpu_bricks {
        println!(
            "GPU: upload {:.3} s, classify + readback {:.3} s",
            g.upload_s, g.classify_s
        );
    }
    drop(gpu_bricks);
    let Some(memory_sink) = memory_sink else {
        println!("wrote {}", args.out.display());
        return Ok(());
    };
    let channels = memory_sink.into_inner();
    let refs: Vec<&[f32]> = channels.iter().map(|c| c.as_slice()).collect();
    crate::volume::nifti::write_f32_channels(
        &args.out,
        info.dims,
        info.spacing_mm,
        info.world_from_voxel,
        &refs,
    )?;
    println!("wrote {}", args.out.display());
    if let Some(truth_mask) = &truth_mask {
        let pred = metrics::certainty_to_mask(&channels[0], args.threshold);
        println!("dice vs truth: {:.4}", metrics::dice(&pred, truth_mask));
    }
    Ok(())
}

/// `phantom --format zarr`: streams the phantom into `dir/phantom.zarr`
/// chunk by chunk (never the whole volume in memory).
pub fn write_phantom_zarr(
    dir: &Path,
    params: &crate::volume::phantom::PhantomParams,
    chunk: usize,
    compression: zarr::Compression,
    force: bool,
) -> Result<()> {
    use crate::volume::phantom::PhantomRegions;
    use crate::volume::{DType, VoxelData};
    if params.rgb {
        bail!("--format zarr writes scalar phantoms (Zarr stores hold scalar volumes)");
    }
    let path = dir.join("phantom.zarr");
    if path.exists() && !force {
        bail!("{} exists; pass --force to overwrite it", path.display());
    }
    let gen = PhantomRegions::new(params)?;
    let dims = gen.dims();
    let chunk = [chunk; 3];
    let spec = zarr::ArraySpec {
        dims,
        chunk,
        dtype: DType::U8,
        channels: None,
        compression,
    };
    let array = zarr::create_array(&path, "0", &spec, false)?;
    let grid = ChunkGrid::new(dims, chunk)?;
    let fill = |origin: [usize; 3], size: [usize; 3]| -> crate::volume::Result<VoxelData> {
        Ok(VoxelData::U8(gen.region(origin, size).0))
    };
    zarr::write_chunks_with(&array, &grid, DType::U8, &fill, true)?;
    zarr::write_group_metadata(
        &path,
        "phantom",
        &[zarr::LevelGeometry {
            world_from_voxel: gen.world_from_voxel(),
        }],
        None,
        None,
    )?;
    println!(
        "wrote {} ({}x{}x{} u8, chunks of {}³)",
        path.display(),
        dims[0],
        dims[1],
        dims[2],
        chunk[0]
    );
    Ok(())
}
