//! Chunked storage: a regular chunk grid over a volume, sources that read
//! one chunk at a time and sinks that receive classified chunks. Loaders
//! (Zarr, streamed NIfTI) implement these; the out-of-core classifier in
//! `bricks` consumes them, so the dependency runs from `bricks` to `volume`.

use std::sync::Mutex;

use super::{DType, Result, Volume, VolumeError, VoxelData};

/// A regular chunk grid over a volume (chunk indices and voxel ranges).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkGrid {
    pub dims: [usize; 3],
    pub chunk: [usize; 3],
    /// Chunks per axis.
    pub counts: [usize; 3],
}

impl ChunkGrid {
    pub fn new(dims: [usize; 3], chunk: [usize; 3]) -> Result<ChunkGrid> {
        if chunk.contains(&0) {
            return Err(VolumeError::BadChunk(chunk));
        }
        let counts = [0, 1, 2].map(|a| dims[a].div_ceil(chunk[a]));
        Ok(ChunkGrid {
            dims,
            chunk,
            counts,
        })
    }
    pub fn len(&self) -> usize {
        self.counts.iter().product()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Chunk index (x, y, z) of linear index `l` (x fastest).
    pub fn unravel(&self, l: usize) -> [usize; 3] {
        let [gx, gy, _] = self.counts;
        [l % gx, (l / gx) % gy, l / (gx * gy)]
    }
    /// First voxel of chunk `c`.
    pub fn origin(&self, c: [usize; 3]) -> [usize; 3] {
        [0, 1, 2].map(|a| c[a] * self.chunk[a])
    }
    /// Voxels of chunk `c` inside the volume (edge chunks are smaller).
    pub fn bounded(&self, c: [usize; 3]) -> [usize; 3] {
        [0, 1, 2].map(|a| self.chunk[a].min(self.dims[a] - c[a] * self.chunk[a]))
    }
    pub fn voxels_per_chunk(&self) -> usize {
        self.chunk.iter().product()
    }
}

/// Geometry and voxel type of a chunked source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SourceInfo {
    pub dims: [usize; 3],
    pub spacing_mm: [f32; 3],
    pub world_from_voxel: glam::DMat4,
    pub channels: usize,
    pub dtype: DType,
}

/// One decoded chunk: `dims` may exceed the chunk's part inside the volume
/// (Zarr edge chunks are stored full size); x fastest, channels interleaved.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkData {
    pub dims: [usize; 3],
    pub data: VoxelData,
}

/// A volume that can be read one chunk at a time.
pub trait ChunkSource: Sync {
    fn info(&self) -> SourceInfo;
    fn chunk_shape(&self) -> [usize; 3];
    /// The voxels of chunk `c` (at least its part inside the volume).
    fn read_chunk(&self, c: [usize; 3]) -> Result<ChunkData>;
    /// True when chunks can only be read efficiently in storage order (a
    /// gzip stream): readers then ask for them one at a time, in order.
    fn sequential(&self) -> bool {
        false
    }
    /// Memory the source itself holds while reading (decoder state, slabs
    /// it keeps), counted against the budget.
    fn resident_bytes(&self) -> u64 {
        0
    }
    /// Bytes one decoded chunk occupies (for the budget).
    fn chunk_bytes(&self) -> u64 {
        let info = self.info();
        let v: usize = self.chunk_shape().iter().product();
        (v * info.channels * info.dtype.size_bytes()) as u64
    }
}

/// Receives classified chunks: `materials[m]` holds the certainty of
/// material m over the chunk's part inside the volume (x fastest).
pub trait ChunkSink: Sync {
    fn write_chunk(&self, c: [usize; 3], materials: &[&[f32]]) -> Result<()>;
}

/// An in-memory volume seen through a virtual chunk grid.
#[derive(Debug, Clone, Copy)]
pub struct VolumeChunks<'a> {
    pub volume: &'a Volume,
    pub chunk: [usize; 3],
}

impl ChunkSource for VolumeChunks<'_> {
    fn info(&self) -> SourceInfo {
        SourceInfo {
            dims: self.volume.dims(),
            spacing_mm: self.volume.spacing_mm(),
            world_from_voxel: self.volume.world_from_voxel(),
            channels: self.volume.channels(),
            dtype: self.volume.dtype(),
        }
    }
    fn chunk_shape(&self) -> [usize; 3] {
        self.chunk
    }
    fn read_chunk(&self, c: [usize; 3]) -> Result<ChunkData> {
        let grid = ChunkGrid::new(self.volume.dims(), self.chunk)?;
        let dims = grid.bounded(c);
        let mut data = empty_like(self.volume.data(), dims, self.volume.channels());
        copy_region(
            self.volume.data(),
            self.volume.dims(),
            grid.origin(c),
            &mut data,
            dims,
            [0; 3],
            dims,
            self.volume.channels(),
        );
        Ok(ChunkData { dims, data })
    }
}

/// Collects classified chunks into whole-volume certainty arrays (for a
/// NIfTI output or a test).
#[derive(Debug)]
pub struct MemorySink {
    dims: [usize; 3],
    chunk: [usize; 3],
    out: Mutex<Vec<Vec<f32>>>,
}

impl MemorySink {
    pub fn new(dims: [usize; 3], chunk: [usize; 3], materials: usize) -> MemorySink {
        let n: usize = dims.iter().product();
        MemorySink {
            dims,
            chunk,
            out: Mutex::new(vec![vec![0.0; n]; materials]),
        }
    }
    /// One certainty array per material (x fastest).
    pub fn into_inner(self) -> Vec<Vec<f32>> {
        self.out.into_inner().unwrap_or_else(|e| e.into_inner())
    }
}

impl ChunkSink for MemorySink {
    fn write_chunk(&self, c: [usize; 3], materials: &[&[f32]]) -> Result<()> {
        let grid = ChunkGrid::new(self.dims, self.chunk)?;
        let (origin, size) = (grid.origin(c), grid.bounded(c));
        let mut out = self.out.lock().unwrap_or_else(|e| e.into_inner());
        for (dst, src) in out.iter_mut().zip(materials) {
            for z in 0..size[2] {
                for y in 0..size[1] {
                    let d =
                        ((origin[2] + z) * self.dims[1] + origin[1] + y) * self.dims[0] + origin[0];
                    let s = (z * size[1] + y) * size[0];
                    dst[d..d + size[0]].copy_from_slice(&src[s..s + size[0]]);
                }
            }
        }
        Ok(())
    }
}

/// Voxel data of `dtype` for `dims` × `channels`, zero-filled.
pub fn empty_of(dtype: DType, dims: [usize; 3], channels: usize) -> VoxelData {
    let n = dims.iter().product::<usize>() * channels;
    match dtype {
        DType::U8 => VoxelData::U8(vec![0; n]),
        DType::I16 => VoxelData::I16(vec![0; n]),
        DType::U16 => VoxelData::U16(vec![0; n]),
        DType::F32 => VoxelData::F32(vec![0.0; n]),
    }
}

fn empty_like(data: &VoxelData, dims: [usize; 3], channels: usize) -> VoxelData {
    empty_of(data.dtype(), dims, channels)
}

/// Copies a `size` box from `src` (dims `src_dims`) at `src_at` into `dst`
/// (dims `dst_dims`) at `dst_at`; both of the same type.
#[allow(clippy::too_many_arguments)]
pub fn copy_region(
    src: &VoxelData,
    src_dims: [usize; 3],
    src_at: [usize; 3],
    dst: &mut VoxelData,
    dst_dims: [usize; 3],
    dst_at: [usize; 3],
    size: [usize; 3],
    channels: usize,
) {
    fn go<T: Copy>(
        s: &[T],
        sd: [usize; 3],
        sa: [usize; 3],
        d: &mut [T],
        dd: [usize; 3],
        da: [usize; 3],
        size: [usize; 3],
        ch: usize,
    ) {
        let row = size[0] * ch;
        for z in 0..size[2] {
            for y in 0..size[1] {
                let si = (((sa[2] + z) * sd[1] + sa[1] + y) * sd[0] + sa[0]) * ch;
                let di = (((da[2] + z) * dd[1] + da[1] + y) * dd[0] + da[0]) * ch;
                d[di..di + row].copy_from_slice(&s[si..si + row]);
            }
        }
    }
    match (src, dst) {
        (VoxelData::U8(s), VoxelData::U8(d)) => {
            go(s, src_dims, src_at, d, dst_dims, dst_at, size, channels)
        }
        (VoxelData::I16(s), VoxelData::I16(d)) => {
            go(s, src_dims, src_at, d, dst_dims, dst_at, size, channels)
        }
        (VoxelData::U16(s), VoxelData::U16(d)) => {
            go(s, src_dims, src_at, d, dst_dims, dst_at, size, channels)
        }
        (VoxelData::F32(s), VoxelData::F32(d)) => {
            go(s, src_dims, src_at, d, dst_dims, dst_at, size, channels)
        }
        _ => unreachable!("copy_region between different voxel types"),
    }
}
