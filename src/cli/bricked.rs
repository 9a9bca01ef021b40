//! `volpaint classify` out of core (Zarr stores, `--memory-limit`,
//! `--block i/n`) and `phantom --format zarr`: see [`crate::bricks`].

use std::path::Path;
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{bail, Result};

use super::classify_cmd::{gpu_options, load_truth_mask, select_device, ClassifyArgs, Normalise};
use crate::bricks::{self, Block, BrickOptions, Engine, DEFAULT_CHUNK};
use crate::classify::metrics;
use crate::classify::model::{ApplyWarning, ModelFile};
use crate::classify::Classifier;
use crate::features::PositionMode;
use crate::volume::chunks::{ChunkGrid, ChunkSink, ChunkSource, VolumeChunks};
use crate::volume::nifti::{CertaintyDtype, NiftiCertaintySink, NiftiSlabs};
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
}

enum Source {
    Zarr(Box<ZarrVolume>),
    /// A NIfTI image read slab by slab (`--memory-limit`).
    Slabs(Box<NiftiSlabs>),
    Memory(Box<Volume>),
}

/// The deepest slab a streamed NIfTI source gets (deeper slabs only save
/// halo copies; the plan shrinks them to fit the limit).
const MAX_SLAB_PLANES: usize = 32;

/// Whether `path` names a NIfTI file (read slab by slab under a limit).
fn is_nifti_path(path: &Path) -> bool {
    let name = path.to_string_lossy().to_ascii_lowercase();
    [".nii", ".nii.gz", ".hdr", ".hdr.gz"]
        .iter()
        .any(|e| name.ends_with(e))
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
    if args.truth.is_some() && zarr_out {
        bail!(
            "--truth scores a NIfTI output; with a Zarr output, score the merged store afterwards"
        );
    }
    let model = ModelFile::load(&args.model)?;
    let limit = args.memory_limit.unwrap_or(DEFAULT_LIMIT);
    keep_freed_buffers();
    let source = if zarr_in {
        Source::Zarr(Box::new(ZarrVolume::open(&args.volume)?))
    } else if args.memory_limit.is_some() && is_nifti_path(&args.volume) {
        Source::Slabs(Box::new(open_slabs(&args, &model, limit)?))
    } else {
        Source::Memory(Box::new(super::load_volume(&args.volume, &args.raw)?))
    };
    let memory_chunks;
    let chunked: &dyn ChunkSource = match &source {
        Source::Zarr(z) => z.as_ref(),
        Source::Slabs(s) => s.as_ref(),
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
    // Statistics: the in-memory volume has them; a streamed NIfTI image
    // gets a streaming pass (so the result is the in-memory one); a store
    // only when percentile normalisation needs them. `auto` does not pay
    // for that pass on a store: it keeps the trained normalisation.
    let stats = match (&source, args.normalise) {
        (Source::Memory(v), _) => Some(v.all_stats().to_vec()),
        (Source::Slabs(_), Normalise::Trained) => None,
        (Source::Slabs(_), _) => {
            let spin = crate::progress::spinner("volume statistics (streaming pass)", true);
            let s = bricks::stream_stats(chunked);
            spin.finish_and_clear();
            Some(s?)
        }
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
        Source::Zarr(_) | Source::Slabs(_) => {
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
    let names: Vec<String> = model.materials.iter().map(|m| m.name.clone()).collect();
    // The truth mask is held in memory (one byte per voxel, outside the
    // limit); the sink below scores each chunk as it is written.
    let truth_mask = match &args.truth {
        Some(t) => Some(load_truth_mask(
            t,
            info.dims,
            info.world_from_voxel,
            args.truth_label,
        )?),
        None => None,
    };
    let zarr_sink;
    let mut nifti_sink = None;
    let sink: &dyn ChunkSink = if zarr_out {
        zarr_sink = ZarrCertaintySink::create(
            &args.out,
            &info,
            chunked.chunk_shape(),
            &names,
            args.compression,
            match out_dtype(&args) {
                CertaintyDtype::U16 => crate::volume::DType::U16,
                CertaintyDtype::U8 => crate::volume::DType::U8,
                CertaintyDtype::F32 => crate::volume::DType::F32,
            },
        )?;
        &zarr_sink
    } else {
        super::classify_cmd::note_nifti2(info.dims, names.len());
        nifti_sink.insert(NiftiCertaintySink::create(
            &args.out,
            info.dims,
            chunked.chunk_shape(),
            info.spacing_mm,
            info.world_from_voxel,
            names.len(),
            out_dtype(&args),
        )?)
    };
    let scoring = match &truth_mask {
        Some(mask) => Some(ScoringSink::new(
            sink,
            mask,
            info.dims,
            chunked.chunk_shape(),
            args.threshold,
        )?),
        None => None,
    };
    let sink: &dyn ChunkSink = match &scoring {
        Some(s) => s,
        None => sink,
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
    if let Source::Slabs(s) = &source {
        if s.restarts() > 0 {
            eprintln!(
                "note: the gzip input was decoded {} more time(s) from the top (the chunk cache held too few slabs; a larger --memory-limit avoids it)",
                s.restarts()
            );
        }
    }
    let dice = scoring.as_ref().map(ScoringSink::dice);
    let t = Instant::now();
    if let Some(sink) = nifti_sink {
        sink.finish()?;
    }
    println!(
        "wrote {} ({:?}) in {:.3} s",
        args.out.display(),
        out_dtype(&args),
        t.elapsed().as_secs_f64()
    );
    if let Some(dice) = dice {
        println!("dice vs truth: {dice:.4}");
    }
    Ok(())
}

/// Every brick allocates buffers of the same few sizes (the brick, its
/// certainties, the chunks handed out). glibc returns freed ones of more
/// than a few MiB to the system (munmap, or trimming the heap top), so
/// each brick page-faulted them in again: at 1024³ a third of the CPU time
/// was the kernel zeroing pages and flushing TLBs (BENCHMARKS.md,
/// "Streamed NIfTI"). Serving them from the heap (up to the largest
/// threshold mallopt allows) and never trimming keeps them for the next
/// brick; the plan's allocator slack covers what stays mapped.
fn keep_freed_buffers() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters (thread-safe in
    // glibc); a value it refuses leaves the default.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

/// The output's certainty type: `--out-dtype`, else per extension for
/// NIfTI (see [`CertaintyDtype::for_path`]), f32 for Zarr.
fn out_dtype(args: &ClassifyArgs) -> CertaintyDtype {
    args.out_dtype.unwrap_or_else(|| {
        if zarr::is_zarr_path(&args.out) {
            CertaintyDtype::F32
        } else {
            CertaintyDtype::for_path(&args.out)
        }
    })
}

/// Opens a NIfTI volume as slabs deep enough to be cheap and shallow
/// enough for the limit.
fn open_slabs(args: &ClassifyArgs, model: &ModelFile, limit: u64) -> Result<NiftiSlabs> {
    // The header first (geometry and type), then the slab depth.
    let probe = NiftiSlabs::open(&args.volume, 1)?;
    let kept = if probe.is_sequential() {
        crate::volume::nifti::KEPT_SLABS
    } else {
        0
    };
    let planes = bricks::slab_planes(
        &probe.info(),
        &model.features,
        model.materials.len(),
        args.device == super::classify_cmd::Device::Gpu,
        limit,
        kept,
        MAX_SLAB_PLANES,
    );
    drop(probe);
    Ok(NiftiSlabs::open(&args.volume, planes)?)
}

/// Passes chunks on to a sink and counts them against a truth mask, so a
/// streamed output is scored without holding the certainty.
struct ScoringSink<'a> {
    inner: &'a dyn ChunkSink,
    truth: &'a [bool],
    grid: ChunkGrid,
    threshold: f32,
    counts: Mutex<metrics::Confusion>,
}

impl<'a> ScoringSink<'a> {
    fn new(
        inner: &'a dyn ChunkSink,
        truth: &'a [bool],
        dims: [usize; 3],
        chunk: [usize; 3],
        threshold: f32,
    ) -> Result<ScoringSink<'a>> {
        Ok(ScoringSink {
            inner,
            truth,
            grid: ChunkGrid::new(dims, chunk)?,
            threshold,
            counts: Mutex::new(metrics::Confusion::default()),
        })
    }
    /// Dice of the first material over the chunks written so far.
    fn dice(&self) -> f64 {
        self.counts.lock().unwrap_or_else(|e| e.into_inner()).dice()
    }
}

impl ChunkSink for ScoringSink<'_> {
    fn write_chunk(&self, c: [usize; 3], materials: &[&[f32]]) -> crate::volume::Result<()> {
        let (origin, size) = (self.grid.origin(c), self.grid.bounded(c));
        let [nx, ny, _] = self.grid.dims;
        let mut counts = metrics::Confusion::default();
        if let Some(first) = materials.first() {
            for (r, row) in first.chunks_exact(size[0]).enumerate() {
                let (y, z) = (origin[1] + r % size[1], origin[2] + r / size[1]);
                let t0 = (z * ny + y) * nx + origin[0];
                let truth = &self.truth[t0..t0 + size[0]];
                for (&v, &t) in row.iter().zip(truth) {
                    counts.add(v >= self.threshold, t);
                }
            }
        }
        self.counts
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .merge(&counts);
        self.inner.write_chunk(c, materials)
    }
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
