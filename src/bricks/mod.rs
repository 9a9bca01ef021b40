//! Out-of-core classification: the volume is read chunk by chunk, classified
//! in bricks that carry a one-voxel halo, and written chunk by chunk, so peak
//! memory is bounded by a budget instead of by the volume.
//!
//! # Bricks
//! The unit of output is one chunk of the source's chunk grid (a Zarr
//! array's chunks, or a virtual grid over an in-memory volume). Consecutive
//! chunks of one chunk row (same y and z chunk index) form a *window*; a
//! window is classified as one brick: the window's box grown by one voxel on
//! every face that is not the volume's face. Neighbour and gradient features
//! of the window's voxels then read real neighbours across window borders,
//! and clamp-to-edge applies only at the true volume border (the brick's
//! faces coincide with the volume's there), so the features — and with the
//! CPU learners the certainties — are bit-identical to the in-memory path.
//! Positions come from whole-volume voxel indices
//! ([`crate::features::BrickPlacement`]).
//!
//! # Memory
//! Decoded source chunks live in a small cache (least recently used chunks
//! go first) so the halo of the next window usually costs no decoding. The
//! budget pays for a fixed allowance ([`BASE_BYTES`]: code, thread stacks,
//! allocator slack), the brick and its results, per-thread feature buffers,
//! and the cache, which must hold at least the 3 × 3 chunk rows around a
//! window. The window length is the longest that fits; when not even one
//! chunk fits, [`BrickError::MemoryTooSmall`] names the minimum.
//!
//! # Parts
//! `--block i/n` splits the chunks, in storage order (x fastest, then y,
//! then z), into n contiguous runs of nearly equal length and classifies run
//! i only. Runs never share a chunk, so n processes write disjoint chunk
//! files of one output array and need no coordination.
//!
//! # Normalisation
//! The model file's stored normalisation (offset/scale from the training
//! volume's 1st/99th percentiles) is what classification uses, so no pass
//! over the whole volume is needed. Only `--normalise percentile` needs this
//! volume's percentiles: [`stream_stats`] computes them in one streaming pass
//! (an exact histogram for integer types) or two passes for float data (min
//! and max first, then a 2^20-bin histogram: percentiles are the lower edge
//! of their bin, within (max - min) / 2^20 of the exact value).

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;
use thiserror::Error;

use crate::classify::Classifier;
use crate::features::{BrickPlacement, FeatureError, FeatureSpec, RowExtractor};
use crate::volume::chunks::{
    copy_region, empty_of, ChunkData, ChunkGrid, ChunkSink, ChunkSource, SourceInfo,
};
use crate::volume::{DType, IntensityStats, VolumeError, VoxelData};

pub mod gpu;

/// Memory the budget reserves for everything that is not a brick, a result
/// or the chunk cache (binary, thread stacks, allocator slack, the model).
/// Measured: a classify of a small (64³) store peaks at ~10 MiB RSS; the
/// rest is slack for allocator fragmentation and codec scratch.
pub const BASE_BYTES: u64 = 40 << 20;

/// The chunk edge used to brick an in-memory volume (no chunk grid of its
/// own): 64³ voxels, a few hundred KiB per chunk.
pub const DEFAULT_CHUNK: [usize; 3] = [64, 64, 64];

/// Rows per feature batch inside a brick (as the in-memory path).
const ROWS_PER_TASK: usize = crate::features::DEFAULT_CHUNK_ROWS;

#[derive(Debug, Error)]
pub enum BrickError {
    #[error(transparent)]
    Volume(#[from] VolumeError),
    #[error(transparent)]
    Features(#[from] FeatureError),
    #[error(
        "--memory-limit {limit} bytes is too small for one brick: a {chunk:?}-voxel chunk with its halo and chunk cache needs at least {needed} bytes ({} MiB); raise the limit or use smaller chunks",
        needed.div_ceil(1 << 20)
    )]
    MemoryTooSmall {
        limit: u64,
        needed: u64,
        chunk: [usize; 3],
    },
    #[error("--block {index}/{count}: {reason}")]
    BadBlock {
        index: usize,
        count: usize,
        reason: String,
    },
    #[error("invalid memory size '{0}' (expected a number with an optional K, M, G or T suffix, e.g. 512M)")]
    BadMemorySize(String),
    #[error("GPU: {0}")]
    Gpu(String),
}

/// Parses a memory size such as `512M`, `2G`, `1.5GiB` or `1048576` (bytes;
/// K/M/G/T are binary multiples).
pub fn parse_memory_size(s: &str) -> Result<u64, BrickError> {
    let bad = || BrickError::BadMemorySize(s.to_string());
    let t = s.trim();
    let lower = t.to_ascii_lowercase();
    let digits_end = lower
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(lower.len());
    let (num, unit) = lower.split_at(digits_end);
    let value: f64 = num.parse().map_err(|_| bad())?;
    let shift = match unit.trim() {
        "" | "b" => 0,
        "k" | "kb" | "kib" => 10,
        "m" | "mb" | "mib" => 20,
        "g" | "gb" | "gib" => 30,
        "t" | "tb" | "tib" => 40,
        _ => return Err(bad()),
    };
    let bytes = value * (1u64 << shift) as f64;
    if !(bytes.is_finite() && bytes >= 1.0 && bytes < u64::MAX as f64) {
        return Err(bad());
    }
    Ok(bytes as u64)
}

/// Part `index` of `count` (0-based: `0/4` .. `3/4`), as given to `--block`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Block {
    pub index: usize,
    pub count: usize,
}

impl std::str::FromStr for Block {
    type Err = BrickError;
    fn from_str(s: &str) -> Result<Block, BrickError> {
        let malformed = || BrickError::BadBlock {
            index: 0,
            count: 0,
            reason: format!("expected i/n with 0 <= i < n (e.g. 0/4), got '{s}'"),
        };
        let (i, n) = s.split_once('/').ok_or_else(malformed)?;
        let index: usize = i.trim().parse().map_err(|_| malformed())?;
        let count: usize = n.trim().parse().map_err(|_| malformed())?;
        let block = Block { index, count };
        block.check()?;
        Ok(block)
    }
}

impl Block {
    /// The whole volume as one part.
    pub const ALL: Block = Block { index: 0, count: 1 };

    fn check(self) -> Result<(), BrickError> {
        if self.count == 0 || self.index >= self.count {
            return Err(BrickError::BadBlock {
                index: self.index,
                count: self.count,
                reason: format!(
                    "out of range: the index must be 0..{} (0-based; Slurm: $SLURM_ARRAY_TASK_ID with --array=0-{})",
                    self.count.saturating_sub(1),
                    self.count.saturating_sub(1)
                ),
            });
        }
        Ok(())
    }

    /// The linear chunk indices `[start, end)` of this part among `chunks`.
    pub fn range(self, chunks: usize) -> Result<std::ops::Range<usize>, BrickError> {
        self.check()?;
        let at = |i: usize| (i as u128 * chunks as u128 / self.count as u128) as usize;
        Ok(at(self.index)..at(self.index + 1))
    }
}

/// How to run [`classify_chunked`].
#[derive(Debug, Clone, Copy)]
pub struct BrickOptions {
    pub memory_limit_bytes: u64,
    pub block: Block,
    pub show_progress: bool,
}

/// What [`classify_chunked`] did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BrickReport {
    /// Output chunks written by this part.
    pub chunks_written: usize,
    /// Bricks (windows) classified.
    pub bricks: usize,
    /// Chunks of the window (longest brick) along x.
    pub window_chunks: usize,
    /// Source chunks decoded (> chunks_written when halos had to be re-read).
    pub chunks_decoded: usize,
    /// The planned peak of this process's working set (bytes): the fixed
    /// allowance, the brick and its buffers, and the cache's capacity.
    pub planned_bytes: u64,
    /// Of which the chunk cache may take (bytes).
    pub cache_bytes: u64,
    pub elapsed_s: f64,
}

/// The classifier engine bricks go through.
pub enum Engine<'a> {
    Cpu,
    /// Each brick is uploaded with its halo, classified by the compute
    /// shader and read back (see [`gpu::GpuBricks`]).
    Gpu(&'a mut gpu::GpuBricks),
}

/// Working-set sizes for a window of `r` chunks (see the module doc).
#[derive(Debug, Clone, Copy)]
struct Plan {
    window: usize,
    window_bytes: u64,
    cache_bytes: u64,
    cache_min_bytes: u64,
}

/// Halo voxels a brick needs on each axis: one for the paper's neighbours
/// and gradient, the bank's largest kernel reach where it has one.
fn brick_halo(spec: &FeatureSpec, info: &SourceInfo) -> [usize; 3] {
    let bank = spec
        .bank
        .as_ref()
        .map_or([0; 3], |b| b.halo_voxels(info.spacing_mm, info.dims));
    bank.map(|h| h.max(1))
}

/// What feature extraction costs per brick voxel.
struct FeatureCost {
    n_features: usize,
    /// Bank planes (f32 per brick voxel each), plus the filters' transients.
    n_bank: usize,
    halo: [usize; 3],
}

#[allow(clippy::too_many_arguments)]
fn plan(
    grid: &ChunkGrid,
    info: &SourceInfo,
    chunk_bytes: u64,
    cost: FeatureCost,
    n_materials: usize,
    gpu: bool,
    limit: u64,
    resident: u64,
) -> Result<Plan, BrickError> {
    let n_features = cost.n_features;
    let [h0, h1, h2] = cost.halo.map(|h| 2 * h as u64);
    let bpv = (info.channels * info.dtype.size_bytes()) as u64;
    let threads = rayon::current_num_threads() as u64;
    let [c0, c1, c2] = grid.chunk.map(|c| c as u64);
    let chunk_vox = c0 * c1 * c2;
    let need = |r: u64| -> (u64, u64) {
        let nx = r * c0 + h0;
        let box_vox = nx * (c1 + h1) * (c2 + h2);
        // The bank: its planes, the normalised channels and up to nine
        // intermediate planes while filtering (the Hessian's passes).
        let bank_planes = if cost.n_bank > 0 {
            (cost.n_bank as u64 + info.channels as u64 + 9) * box_vox * 4
        } else {
            0
        };
        let mut bytes = box_vox * bpv // the brick
            + bank_planes
            + r * chunk_vox * 4 * n_materials as u64 // its certainties
            // per thread: features, normalised source rows, predictions,
            // one padded output chunk and its encoding
            + threads * (n_features as u64 * ROWS_PER_TASK as u64 * nx * 4
                + info.channels as u64 * 5 * nx * 4
                + ROWS_PER_TASK as u64 * nx * 4
                + 3 * chunk_vox * 4 * n_materials as u64);
        if gpu {
            // a Volume copy to upload, its texels, the read-back certainty
            bytes += box_vox * (2 * bpv + 8);
        }
        // Chunk layers a brick overlaps: the window's, plus those its halo
        // reaches on each side (one for the paper's one-voxel halo).
        let reach = |h: u64, c: u64| (h / 2).div_ceil(c.max(1));
        let (ry, rz) = (1 + 2 * reach(h1, c1), 1 + 2 * reach(h2, c2));
        let rx = 2 * reach(h0, c0);
        let cache_min = ry * rz * (r + rx).min(grid.counts[0] as u64 + rx) * chunk_bytes;
        (bytes, cache_min)
    };
    let avail = limit.saturating_sub(BASE_BYTES + resident);
    let (b1, m1) = need(1);
    if b1 + m1 > avail {
        return Err(BrickError::MemoryTooSmall {
            limit,
            needed: BASE_BYTES + resident + b1 + m1,
            chunk: grid.chunk,
        });
    }
    // The longest window whose brick takes at most a quarter of the budget
    // (the rest caches chunks for reuse), at least one chunk.
    let mut r = 1u64;
    while r < grid.counts[0] as u64 {
        let (b, m) = need(r + 1);
        if b > avail / 4 || b + m > avail {
            break;
        }
        r += 1;
    }
    let (window_bytes, cache_min_bytes) = need(r);
    // A chunk is used by the windows of three chunk layers; in storage order
    // that is about three layers of chunk rows from first to last use, so a
    // cache of that size decodes every chunk once. More buys nothing; and
    // a quarter of the remainder stays free as allocator slack (freed
    // chunk buffers are not always returned to the system at once).
    let [gx, gy, _] = grid.counts.map(|c| c as u64);
    let full_reuse = (3 * gy + 6) * (gx + 2) * chunk_bytes;
    let cache_bytes = full_reuse
        .min((avail - window_bytes) / 4 * 3)
        .max(cache_min_bytes);
    Ok(Plan {
        window: r as usize,
        window_bytes,
        cache_bytes,
        cache_min_bytes,
    })
}

/// The deepest slab, in z-planes (at most `max_planes`), for a source of
/// whole-plane chunks (streamed NIfTI) whose brick and the chunk cache it
/// needs take at most half of `limit`, so the rest caches and pays for
/// slack. `kept_slabs` are slabs the source itself holds (a gzip stream).
/// 1 when even that does not fit ([`classify_chunked`] then says how much
/// memory one slab needs).
pub fn slab_planes(
    info: &SourceInfo,
    spec: &FeatureSpec,
    materials: usize,
    gpu: bool,
    limit: u64,
    kept_slabs: usize,
    max_planes: usize,
) -> usize {
    let [nx, ny, nz] = info.dims;
    let plane_bytes = (nx * ny * info.channels * info.dtype.size_bytes()) as u64;
    let cost = || FeatureCost {
        n_features: spec.len(),
        n_bank: spec.bank_len(),
        halo: brick_halo(spec, info),
    };
    (1..=max_planes.min(nz).max(1))
        .rev()
        .find(|&p| {
            let chunk_bytes = plane_bytes * p as u64;
            let resident = kept_slabs as u64 * chunk_bytes;
            ChunkGrid::new(info.dims, [nx, ny, p])
                .ok()
                .and_then(|grid| {
                    plan(
                        &grid,
                        info,
                        chunk_bytes,
                        cost(),
                        materials,
                        gpu,
                        limit,
                        resident,
                    )
                    .ok()
                })
                .is_some_and(|pl| {
                    BASE_BYTES + resident + pl.window_bytes + pl.cache_min_bytes <= limit / 2
                })
        })
        .unwrap_or(1)
}

/// Decoded chunks, least recently used evicted first.
struct ChunkCache {
    map: HashMap<[usize; 3], (Arc<ChunkData>, u64)>,
    bytes: u64,
    capacity: u64,
    chunk_bytes: u64,
    clock: u64,
    decoded: usize,
}

impl ChunkCache {
    /// The chunks `needed`, decoding missing ones in parallel; evicts
    /// unneeded ones beyond the capacity.
    fn fetch(
        &mut self,
        source: &dyn ChunkSource,
        needed: &[[usize; 3]],
    ) -> Result<Vec<Arc<ChunkData>>, BrickError> {
        self.clock += 1;
        let missing: Vec<[usize; 3]> = needed
            .iter()
            .copied()
            .filter(|c| !self.map.contains_key(c))
            .collect();
        // Make room first so the new chunks stay within the capacity.
        let incoming = missing.len() as u64 * self.chunk_bytes;
        if self.bytes + incoming > self.capacity {
            let mut old: Vec<([usize; 3], u64)> = self
                .map
                .iter()
                .filter(|(c, _)| !needed.contains(c))
                .map(|(c, (_, t))| (*c, *t))
                .collect();
            old.sort_by_key(|&(_, t)| t);
            for (c, _) in old {
                if self.bytes + incoming <= self.capacity {
                    break;
                }
                self.map.remove(&c);
                self.bytes -= self.chunk_bytes;
            }
        }
        let read = |&c: &[usize; 3]| source.read_chunk(c).map(|d| (c, d));
        let decoded: Vec<([usize; 3], ChunkData)> = if source.sequential() {
            // `needed` is in storage order: the stream only goes forward.
            missing.iter().map(read).collect::<Result<_, _>>()?
        } else {
            missing.par_iter().map(read).collect::<Result<_, _>>()?
        };
        self.decoded += decoded.len();
        for (c, d) in decoded {
            self.map.insert(c, (Arc::new(d), self.clock));
            self.bytes += self.chunk_bytes;
        }
        let clock = self.clock;
        Ok(needed
            .iter()
            .map(|c| {
                let e = self.map.get_mut(c).expect("fetched above");
                e.1 = clock;
                Arc::clone(&e.0)
            })
            .collect())
    }
}

/// Classifies the chunks of part `options.block` of `source` with every
/// classifier in `materials` (features per `spec`) and hands each finished
/// chunk to `sink`.
pub fn classify_chunked(
    source: &dyn ChunkSource,
    spec: &FeatureSpec,
    materials: &[&dyn Classifier],
    sink: &dyn ChunkSink,
    options: &BrickOptions,
    mut engine: Engine<'_>,
) -> Result<BrickReport, BrickError> {
    let start = Instant::now();
    let info = source.info();
    if info.channels != spec.channels {
        return Err(FeatureError::ChannelMismatch {
            expected: spec.channels,
            found: info.channels,
        }
        .into());
    }
    spec.validate()?;
    for m in materials {
        if m.n_inputs() != spec.len() {
            return Err(FeatureError::InvalidSpec(format!(
                "the classifier takes {} inputs, the feature spec defines {}",
                m.n_inputs(),
                spec.len()
            ))
            .into());
        }
    }
    let grid = ChunkGrid::new(info.dims, source.chunk_shape())?;
    let is_gpu = matches!(engine, Engine::Gpu(_));
    let halo = brick_halo(spec, &info);
    let plan = plan(
        &grid,
        &info,
        source.chunk_bytes(),
        FeatureCost {
            n_features: spec.len(),
            n_bank: spec.bank_len(),
            halo,
        },
        materials.len(),
        is_gpu,
        options.memory_limit_bytes,
        source.resident_bytes(),
    )?;
    tracing::info!(
        "bricks: window of {} chunk(s) ({} bytes), chunk cache {} bytes (at least {})",
        plan.window,
        plan.window_bytes,
        plan.cache_bytes,
        plan.cache_min_bytes
    );
    let mut cache = ChunkCache {
        map: HashMap::new(),
        bytes: 0,
        capacity: plan.cache_bytes,
        chunk_bytes: source.chunk_bytes(),
        clock: 0,
        decoded: 0,
    };
    let part = options.block.range(grid.len())?;
    let bar = crate::progress::bar(part.len() as u64, "classify chunks", options.show_progress);
    let mut report = BrickReport {
        window_chunks: plan.window,
        planned_bytes: BASE_BYTES + source.resident_bytes() + plan.window_bytes + plan.cache_bytes,
        cache_bytes: plan.cache_bytes,
        ..BrickReport::default()
    };
    let mut l = part.start;
    while l < part.end {
        let first = grid.unravel(l);
        let run = plan.window.min(part.end - l).min(grid.counts[0] - first[0]);
        classify_window(
            source,
            spec,
            materials,
            sink,
            &grid,
            &info,
            &mut cache,
            first,
            run,
            &mut engine,
        )?;
        report.bricks += 1;
        report.chunks_written += run;
        bar.inc(run as u64);
        l += run;
    }
    bar.finish_and_clear();
    report.chunks_decoded = cache.decoded;
    report.elapsed_s = start.elapsed().as_secs_f64();
    Ok(report)
}

/// Classifies the `run` chunks from chunk `first` along x.
#[allow(clippy::too_many_arguments)]
fn classify_window(
    source: &dyn ChunkSource,
    spec: &FeatureSpec,
    materials: &[&dyn Classifier],
    sink: &dyn ChunkSink,
    grid: &ChunkGrid,
    info: &SourceInfo,
    cache: &mut ChunkCache,
    first: [usize; 3],
    run: usize,
    engine: &mut Engine<'_>,
) -> Result<(), BrickError> {
    let dims = info.dims;
    // The window's voxels, then the brick = window + halo (clipped).
    let w0 = grid.origin(first);
    let w1 = [
        ((first[0] + run) * grid.chunk[0]).min(dims[0]),
        ((first[1] + 1) * grid.chunk[1]).min(dims[1]),
        ((first[2] + 1) * grid.chunk[2]).min(dims[2]),
    ];
    let halo = brick_halo(spec, info);
    let b0 = [0, 1, 2].map(|a| w0[a].saturating_sub(halo[a]));
    let b1 = [0, 1, 2].map(|a| (w1[a] + halo[a]).min(dims[a]));
    let bdims = [0, 1, 2].map(|a| b1[a] - b0[a]);
    // Every chunk overlapping the brick.
    let c_lo = [0, 1, 2].map(|a| b0[a] / grid.chunk[a]);
    let c_hi = [0, 1, 2].map(|a| (b1[a] - 1) / grid.chunk[a]);
    let mut needed = Vec::new();
    for cz in c_lo[2]..=c_hi[2] {
        for cy in c_lo[1]..=c_hi[1] {
            for cx in c_lo[0]..=c_hi[0] {
                needed.push([cx, cy, cz]);
            }
        }
    }
    let chunks = cache.fetch(source, &needed)?;
    let ch = info.channels;
    let mut brick = empty_of(info.dtype, bdims, ch);
    for (c, data) in needed.iter().zip(&chunks) {
        let o = grid.origin(*c);
        // The chunk's part inside the brick, in whole-volume voxels.
        let lo = [0, 1, 2].map(|a| o[a].max(b0[a]));
        let hi = [0, 1, 2].map(|a| (o[a] + grid.bounded(*c)[a]).min(b1[a]));
        copy_region(
            &data.data,
            data.dims,
            [0, 1, 2].map(|a| lo[a] - o[a]),
            &mut brick,
            bdims,
            [0, 1, 2].map(|a| lo[a] - b0[a]),
            [0, 1, 2].map(|a| hi[a] - lo[a]),
            ch,
        );
    }
    drop(chunks);
    let placement = BrickPlacement {
        volume_dims: dims,
        spacing_mm: info.spacing_mm,
        world_from_voxel: info.world_from_voxel,
        origin: b0,
        dims: bdims,
    };
    let interior_lo = [0, 1, 2].map(|a| w0[a] - b0[a]);
    let wdims = [0, 1, 2].map(|a| w1[a] - w0[a]);
    let results = match engine {
        Engine::Cpu => classify_brick_cpu(spec, materials, &brick, &placement, interior_lo, wdims)?,
        Engine::Gpu(g) => g.classify_brick(spec, &brick, &placement, interior_lo, wdims)?,
    };
    drop(brick);
    if run == 1 && grid.bounded(first) == wdims {
        // The window is one chunk (a slab of a NIfTI image, say): its
        // certainties are already in the chunk's layout.
        let refs: Vec<&[f32]> = results.iter().map(Vec::as_slice).collect();
        return Ok(sink.write_chunk(first, &refs)?);
    }
    // Hand out the window's chunks (in parallel: encoding is the work).
    (0..run).into_par_iter().try_for_each(|k| {
        let c = [first[0] + k, first[1], first[2]];
        let size = grid.bounded(c);
        let x0 = k * grid.chunk[0];
        let per_material: Vec<Vec<f32>> = results
            .iter()
            .map(|r| {
                let mut out = Vec::with_capacity(size.iter().product());
                for z in 0..size[2] {
                    for y in 0..size[1] {
                        let s = (z * wdims[1] + y) * wdims[0] + x0;
                        out.extend_from_slice(&r[s..s + size[0]]);
                    }
                }
                out
            })
            .collect();
        let refs: Vec<&[f32]> = per_material.iter().map(Vec::as_slice).collect();
        Ok(sink.write_chunk(c, &refs)?)
    })
}

/// Certainties of the `wdims` interior voxels at `lo` of a brick, one
/// array per material (x fastest), on the CPU.
pub fn classify_brick_cpu(
    spec: &FeatureSpec,
    materials: &[&dyn Classifier],
    brick: &VoxelData,
    placement: &BrickPlacement,
    lo: [usize; 3],
    wdims: [usize; 3],
) -> Result<Vec<Vec<f32>>, BrickError> {
    let proto = RowExtractor::for_brick(spec, brick, placement)?;
    let [nx, ny, _] = placement.dims;
    let n_interior: usize = wdims.iter().product();
    let mut results: Vec<Vec<f32>> = vec![vec![0.0; n_interior]; materials.len()];
    // Tasks: up to ROWS_PER_TASK consecutive interior rows of one z slice.
    // Each task owns the matching contiguous span of every result.
    struct Task<'o> {
        z: usize,
        y0: usize,
        rows: usize,
        out: Vec<&'o mut [f32]>,
    }
    let mut tasks: Vec<Task> = Vec::new();
    {
        let mut rests: Vec<&mut [f32]> = results.iter_mut().map(Vec::as_mut_slice).collect();
        for z in 0..wdims[2] {
            let mut y = 0;
            while y < wdims[1] {
                let rows = ROWS_PER_TASK.min(wdims[1] - y);
                let len = rows * wdims[0];
                let out = rests
                    .iter_mut()
                    .map(|r| {
                        let (head, tail) = std::mem::take(r).split_at_mut(len);
                        *r = tail;
                        head
                    })
                    .collect();
                tasks.push(Task {
                    z,
                    y0: y,
                    rows,
                    out,
                });
                y += rows;
            }
        }
    }
    let nf = spec.len();
    tasks.into_par_iter().for_each_init(
        || (proto.clone(), Vec::<f32>::new(), Vec::<f32>::new()),
        |(ex, feats, pred), mut task| {
            let n = task.rows * nx;
            feats.resize(nf * n, 0.0);
            pred.resize(n, 0.0);
            let first_row = (lo[2] + task.z) * ny + lo[1] + task.y0;
            ex.extract_rows_soa(first_row, task.rows, feats);
            for (m, out) in materials.iter().zip(task.out.iter_mut()) {
                m.predict_soa(feats, n, pred);
                for r in 0..task.rows {
                    let s = r * nx + lo[0];
                    out[r * wdims[0]..(r + 1) * wdims[0]].copy_from_slice(&pred[s..s + wdims[0]]);
                }
            }
        },
    );
    Ok(results)
}

/// Per-channel statistics of a chunked source without loading it: see the
/// module doc (exact for integer types; float percentiles within
/// (max - min) / 2^20).
pub fn stream_stats(source: &dyn ChunkSource) -> Result<Vec<IntensityStats>, BrickError> {
    let info = source.info();
    let grid = ChunkGrid::new(info.dims, source.chunk_shape())?;
    let mut acc: Vec<crate::volume::StatsAccumulator> = (0..info.channels)
        .map(|_| crate::volume::StatsAccumulator::new(info.dtype))
        .collect();
    let passes = if info.dtype == DType::F32 { 2 } else { 1 };
    for pass in 0..passes {
        if pass == 1 {
            for a in &mut acc {
                a.start_second_pass();
            }
        }
        // A few chunks at a time: bounded memory, parallel decoding (one at
        // a time, in order, from a sequential source).
        let batch = if source.sequential() {
            1
        } else {
            rayon::current_num_threads().max(1) * 2
        };
        let mut l = 0;
        while l < grid.len() {
            let end = (l + batch).min(grid.len());
            let chunks: Vec<(ChunkData, [usize; 3])> = (l..end)
                .into_par_iter()
                .map(|i| {
                    let c = grid.unravel(i);
                    source.read_chunk(c).map(|d| (d, grid.bounded(c)))
                })
                .collect::<Result<_, _>>()?;
            for (d, size) in &chunks {
                for (c, a) in acc.iter_mut().enumerate() {
                    a.add_box(&d.data, d.dims, *size, info.channels, c);
                }
            }
            l = end;
        }
    }
    Ok(acc.into_iter().map(|a| a.finish()).collect())
}
