//! Streamed NIfTI input: a NIfTI image read a slab of z-planes at a time,
//! as a [`ChunkSource`] whose chunks are whole slabs (`[nx, ny, planes]`),
//! so that `classify --memory-limit` never holds the volume.
//!
//! An uncompressed image (`.nii`, `.hdr/.img`) is read by offset: a slab is
//! one contiguous positioned read (one per colour for planar RGB), any
//! order, any thread. A gzip image can only be decoded front to back: the
//! decoder sits behind a lock, decodes forward to the slab asked for and
//! keeps the last [`KEPT_SLABS`] slabs, which covers the out-of-core
//! classifier's access pattern (slabs in z order, each window also asking
//! for its neighbours). A slab older than that restarts the decoder from
//! the top of the file (correct, slow, logged).
//!
//! The header goes through the same validation as [`super::read`]; a plain
//! file is checked for truncation before anything is read, a gzip one as
//! its slabs arrive, and its CRC and length when the last slab is decoded.

use std::collections::VecDeque;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use super::{format_err, image_path, open_header, Kind, FORMAT};
use crate::volume::chunks::{ChunkData, ChunkSource, SourceInfo};
use crate::volume::decode::{self, open_stream, Scaling};
use crate::volume::{Result, VolumeError, VoxelData};

/// Slabs a gzip source keeps decoded (the window's and those around it).
pub const KEPT_SLABS: usize = 3;

/// A NIfTI image as a chunk source of z-slabs.
pub struct NiftiSlabs {
    data_path: PathBuf,
    info: SourceInfo,
    kind: Kind,
    big_endian: bool,
    scaling: Option<Scaling>,
    planes: usize,
    /// File bytes of one z-plane of one colour plane / of interleaved voxels.
    plane_bytes: u64,
    /// Offset of the voxels in the data file.
    data_start: u64,
    payload_bytes: u64,
    access: Access,
}

enum Access {
    Plain(File),
    Gzip(Mutex<GzipState>),
}

struct GzipState {
    reader: Box<dyn Read + Send>,
    /// The next slab the decoder would produce.
    next: usize,
    kept: VecDeque<(usize, VoxelData)>,
    restarts: usize,
}

impl NiftiSlabs {
    /// Opens `path` for streaming in slabs of `planes` z-planes (clamped to
    /// 1..=nz). No payload limit applies: nothing is held but slabs.
    pub fn open(path: &Path, planes: usize) -> Result<NiftiSlabs> {
        let (open, layout) = open_header(path, false, u64::MAX)?;
        let header = &open.header;
        let g = &layout.geometry;
        let [nx, ny, nz] = g.dims;
        let (elem_bytes, channels) = match layout.kind {
            Kind::Scalar(e) => (e.size_bytes(), 1),
            Kind::Rgb24 => (3, 3),
            Kind::RgbPlanar => (1, 3),
        };
        let plane_bytes = (nx * ny * elem_bytes) as u64;
        let dtype = match layout.kind {
            Kind::Scalar(e) => e.memory_dtype(layout.scaling.is_some()),
            Kind::Rgb24 | Kind::RgbPlanar => crate::volume::DType::U8,
        };
        let data_path = if header.single_file {
            path.to_path_buf()
        } else {
            image_path(path)?
        };
        let data_start = layout.vox_offset;
        let (stream, gzip, file_len) = if header.single_file {
            (open.stream, open.gzip, open.file_len)
        } else {
            open_stream(&data_path)?
        };
        let access = if gzip {
            if layout.kind == Kind::RgbPlanar {
                return Err(format_err(
                    path,
                    "planar RGB (one colour plane after another) cannot be streamed from a gzip file in z order; decompress it (gunzip) to classify it out of core",
                ));
            }
            drop(stream);
            let mut state = GzipState {
                reader: Box::new(std::io::empty()),
                next: 0,
                kept: VecDeque::new(),
                restarts: 0,
            };
            rewind(&data_path, data_start, &mut state)?;
            Access::Gzip(Mutex::new(state))
        } else {
            drop(stream);
            let len = file_len.unwrap_or(0);
            if data_start > len {
                return Err(format_err(
                    &data_path,
                    format!("vox_offset {data_start} is past the end of the file ({len} bytes)"),
                ));
            }
            if len - data_start < layout.payload_bytes {
                return Err(VolumeError::Truncated {
                    path: data_path.display().to_string(),
                    expected: layout.payload_bytes,
                    found: len - data_start,
                });
            }
            Access::Plain(File::open(&data_path).map_err(|e| VolumeError::io(&data_path, e))?)
        };
        Ok(NiftiSlabs {
            info: SourceInfo {
                dims: g.dims,
                spacing_mm: g.spacing_mm,
                world_from_voxel: g.world_from_voxel,
                channels,
                dtype,
            },
            data_path,
            kind: layout.kind,
            big_endian: header.big_endian,
            scaling: layout.scaling,
            planes: planes.clamp(1, nz.max(1)),
            plane_bytes,
            data_start,
            payload_bytes: layout.payload_bytes,
            access,
        })
    }

    /// z-planes per slab.
    pub fn planes(&self) -> usize {
        self.planes
    }

    /// Whether slabs come from a gzip stream (front to back only).
    pub fn is_sequential(&self) -> bool {
        matches!(self.access, Access::Gzip(_))
    }

    /// Times a gzip source had to start decoding again from the top.
    pub fn restarts(&self) -> usize {
        match &self.access {
            Access::Gzip(s) => s.lock().map_or(0, |s| s.restarts),
            Access::Plain(_) => 0,
        }
    }

    /// z-planes `z0..z1` of slab `s`.
    fn slab_planes(&self, s: usize) -> (usize, usize) {
        let nz = self.info.dims[2];
        let z0 = (s * self.planes).min(nz);
        (z0, (z0 + self.planes).min(nz))
    }

    fn decode_slab(&self, bytes: Vec<u8>) -> Result<VoxelData> {
        let p = self.data_path.display().to_string();
        match self.kind {
            Kind::Scalar(e) => decode::decode(bytes, e, self.big_endian, self.scaling, &p, FORMAT),
            Kind::Rgb24 | Kind::RgbPlanar => Ok(VoxelData::U8(bytes)),
        }
    }

    fn read_plain(&self, file: &File, s: usize) -> Result<VoxelData> {
        use std::os::unix::fs::FileExt;
        let (z0, z1) = self.slab_planes(s);
        let n = (z1 - z0) as u64 * self.plane_bytes;
        let read = |offset: u64, buf: &mut [u8]| {
            file.read_exact_at(buf, offset)
                .map_err(|e| VolumeError::io(&self.data_path, e))
        };
        let at = self.data_start + z0 as u64 * self.plane_bytes;
        let bytes = if self.kind == Kind::RgbPlanar {
            // One colour plane after another: read each colour's part of
            // the slab and interleave.
            let colour_bytes = self.payload_bytes / 3;
            let mut planar = decode::try_alloc::<u8>(3 * n as usize)?;
            planar.resize(3 * n as usize, 0);
            for (c, part) in planar.chunks_exact_mut(n as usize).enumerate() {
                read(at + c as u64 * colour_bytes, part)?;
            }
            super::interleave_planar(&planar, 3)?
        } else {
            let mut b = decode::try_alloc::<u8>(n as usize)?;
            b.resize(n as usize, 0);
            read(at, &mut b)?;
            b
        };
        self.decode_slab(bytes)
    }

    fn read_gzip(&self, state: &Mutex<GzipState>, s: usize) -> Result<VoxelData> {
        let mut st = state.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, d)) = st.kept.iter().find(|(k, _)| *k == s) {
            return Ok(d.clone());
        }
        if s < st.next {
            // Slab 0 starts a new pass (statistics, then classification);
            // any other slab means the reader went back further than kept.
            if s > 0 {
                tracing::warn!(
                    "{}: slab {s} was decoded and dropped; decoding the gzip stream again from the top",
                    self.data_path.display()
                );
                st.restarts += 1;
            }
            rewind(&self.data_path, self.data_start, &mut st)?;
        }
        let slabs = self.info.dims[2].div_ceil(self.planes);
        let p = self.data_path.display().to_string();
        while st.next <= s {
            let k = st.next;
            let (z0, z1) = self.slab_planes(k);
            let n = (z1 - z0) as u64 * self.plane_bytes;
            let bytes = decode::read_up_to(&mut st.reader, n, false)
                .map_err(|e| decode::stream_error(&p, FORMAT, true, e))?;
            if (bytes.len() as u64) < n {
                return Err(VolumeError::Truncated {
                    path: p,
                    expected: self.payload_bytes,
                    found: z0 as u64 * self.plane_bytes + bytes.len() as u64,
                });
            }
            if k + 1 == slabs {
                decode::verify_gzip_tail(&mut st.reader, &p, FORMAT)?;
            }
            let data = self.decode_slab(bytes)?;
            st.kept.push_back((k, data));
            if st.kept.len() > KEPT_SLABS {
                st.kept.pop_front();
            }
            st.next += 1;
        }
        Ok(st
            .kept
            .iter()
            .find(|(k, _)| *k == s)
            .map(|(_, d)| d.clone())
            .expect("decoded above"))
    }
}

/// Reopens the gzip stream and skips to the voxels.
fn rewind(data_path: &Path, data_start: u64, st: &mut GzipState) -> Result<()> {
    let p = data_path.display().to_string();
    let file = File::open(data_path).map_err(|e| VolumeError::io(data_path, e))?;
    let mut reader: Box<dyn Read + Send> = Box::new(flate2::read::MultiGzDecoder::new(
        std::io::BufReader::with_capacity(1 << 20, file),
    ));
    let skipped = decode::skip(&mut reader, data_start)
        .map_err(|e| decode::stream_error(&p, FORMAT, true, e))?;
    if skipped < data_start {
        return Err(format_err(
            data_path,
            format!("vox_offset {data_start} is past the end of the data ({skipped} bytes)"),
        ));
    }
    st.reader = reader;
    st.next = 0;
    st.kept.clear();
    Ok(())
}

impl ChunkSource for NiftiSlabs {
    fn info(&self) -> SourceInfo {
        self.info
    }
    fn chunk_shape(&self) -> [usize; 3] {
        let [nx, ny, _] = self.info.dims;
        [nx, ny, self.planes]
    }
    fn read_chunk(&self, c: [usize; 3]) -> Result<ChunkData> {
        let [nx, ny, nz] = self.info.dims;
        let slabs = nz.div_ceil(self.planes);
        if c[0] != 0 || c[1] != 0 || c[2] >= slabs {
            return Err(VolumeError::Invalid(format!(
                "slab {c:?} is outside the {slabs} slabs of {}",
                self.data_path.display()
            )));
        }
        let data = match &self.access {
            Access::Plain(file) => self.read_plain(file, c[2])?,
            Access::Gzip(state) => self.read_gzip(state, c[2])?,
        };
        let (z0, z1) = self.slab_planes(c[2]);
        Ok(ChunkData {
            dims: [nx, ny, z1 - z0],
            data,
        })
    }
    fn sequential(&self) -> bool {
        self.is_sequential()
    }
    fn resident_bytes(&self) -> u64 {
        match self.access {
            Access::Gzip(_) => KEPT_SLABS as u64 * self.chunk_bytes() + (1 << 20),
            Access::Plain(_) => 0,
        }
    }
}
