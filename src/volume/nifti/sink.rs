//! Streamed NIfTI output: certainty chunks written by offset into the final
//! file's layout, so `classify --memory-limit` never holds the result.
//!
//! The voxels go to a temporary file in the output's folder (positioned
//! writes, any order, any thread: one write per z-plane run when a chunk
//! spans whole planes, one per x-row otherwise). [`NiftiCertaintySink::finish`]
//! then makes it the output atomically, as [`super::write_certainty`] does:
//! an uncompressed image is synced and renamed; a `.gz` one is compressed
//! from the temporary file in bounded batches of parallel gzip members and
//! written atomically, and the temporary file is removed. A pair (`.hdr`)
//! gets its `.img` first and its header last.

use std::fs::File;
use std::path::{Path, PathBuf};

use glam::DMat4;
use tempfile::NamedTempFile;

use super::{certainty_bytes, header, image_path, version_for, CertaintyDtype};
use crate::volume::chunks::{ChunkGrid, ChunkSink};
use crate::volume::{gzip, Result, VolumeError};

/// Writes certainty chunks into a NIfTI image (3-D, or 4-D with one volume
/// per material).
pub struct NiftiCertaintySink {
    path: PathBuf,
    grid: ChunkGrid,
    materials: usize,
    dtype: CertaintyDtype,
    gz: bool,
    pair: bool,
    /// Header bytes (written at the top of the data file for a single file,
    /// as the .hdr of a pair).
    head: Vec<u8>,
    data_start: u64,
    data: NamedTempFile,
}

impl NiftiCertaintySink {
    /// A sink for `materials` certainty volumes on `dims` (chunks of
    /// `chunk`), written to `path` (.nii, .nii.gz, .hdr, .hdr.gz) by
    /// [`NiftiCertaintySink::finish`].
    pub fn create(
        path: &Path,
        dims: [usize; 3],
        chunk: [usize; 3],
        spacing_mm: [f32; 3],
        world_from_voxel: DMat4,
        materials: usize,
        dtype: CertaintyDtype,
    ) -> Result<NiftiCertaintySink> {
        if materials == 0 {
            return Err(VolumeError::Invalid("no channels to write".into()));
        }
        let lower = path.to_string_lossy().to_ascii_lowercase();
        let gz = lower.ends_with(".gz");
        let pair = lower.ends_with(".hdr") || lower.ends_with(".hdr.gz");
        let (datatype, bitpix, (scl_slope, scl_inter)) = dtype.header_fields();
        let head = header::build(&header::Written {
            version: version_for(dims, materials),
            single_file: !pair,
            dims,
            channels: materials,
            datatype,
            bitpix,
            spacing_mm,
            world_from_voxel,
            scl_slope,
            scl_inter,
        })?;
        let voxels =
            crate::volume::checked_len(dims, materials, crate::volume::DType::F32)? / materials;
        let data_start = if pair { 0 } else { head.len() as u64 };
        let total = data_start + (voxels * materials * dtype.size_bytes()) as u64;
        let target = if pair {
            image_path(path)?
        } else {
            path.to_path_buf()
        };
        let io = |e| VolumeError::io(path, e);
        let data = crate::volume::temp_file_beside(&target).map_err(io)?;
        data.as_file().set_len(total).map_err(io)?;
        if !pair {
            use std::os::unix::fs::FileExt;
            data.as_file().write_all_at(&head, 0).map_err(io)?;
        }
        Ok(NiftiCertaintySink {
            path: path.to_path_buf(),
            grid: ChunkGrid::new(dims, chunk)?,
            materials,
            dtype,
            gz,
            pair,
            head,
            data_start,
            data,
        })
    }

    /// Makes the written chunks the output (see the module doc). Chunks
    /// never written read as certainty 0.
    pub fn finish(self) -> Result<()> {
        let io = |e| VolumeError::io(&self.path, e);
        let data_target = if self.pair {
            image_path(&self.path)?
        } else {
            self.path.clone()
        };
        if self.gz {
            compress_file(self.data.as_file(), &data_target)?;
            drop(self.data);
        } else {
            if crate::volume::sync_writes() {
                self.data.as_file().sync_all().map_err(io)?;
            }
            self.data.persist(&data_target).map_err(|e| io(e.error))?;
            crate::volume::sync_parent(&data_target);
        }
        if self.pair {
            let head = &self.head;
            if self.gz {
                let members = gzip::compress(&[head], gzip::LEVEL);
                crate::volume::write_atomic(&self.path, &members.concat()).map_err(io)?;
            } else {
                crate::volume::write_atomic(&self.path, head).map_err(io)?;
            }
        }
        Ok(())
    }
}

impl ChunkSink for NiftiCertaintySink {
    fn write_chunk(&self, c: [usize; 3], materials: &[&[f32]]) -> Result<()> {
        use std::os::unix::fs::FileExt;
        if materials.len() != self.materials {
            return Err(VolumeError::Invalid(format!(
                "{} certainty channels for a {}-channel output",
                materials.len(),
                self.materials
            )));
        }
        let g = &self.grid;
        let (origin, size) = (g.origin(c), g.bounded(c));
        let [nx, ny, _] = g.dims;
        let voxels: u64 = g.dims.iter().map(|&d| d as u64).product();
        let esize = self.dtype.size_bytes() as u64;
        let io = |e| VolumeError::io(&self.path, e);
        // Runs of voxels contiguous in the file: whole planes when the chunk
        // spans them, else x-rows.
        let whole_planes = size[0] == nx && size[1] == ny;
        for (m, values) in materials.iter().enumerate() {
            let n: usize = size.iter().product();
            if values.len() != n {
                return Err(VolumeError::Invalid(format!(
                    "chunk {c:?} has {} values, its size {size:?} needs {n}",
                    values.len()
                )));
            }
            let bytes = certainty_bytes(values, self.dtype);
            let base = self.data_start + m as u64 * voxels * esize;
            let at = |x: usize, y: usize, z: usize| base + (((z * ny + y) * nx + x) as u64) * esize;
            if whole_planes {
                self.data
                    .as_file()
                    .write_all_at(&bytes, at(0, 0, origin[2]))
                    .map_err(io)?;
            } else {
                let row = size[0] * esize as usize;
                for (r, chunk_row) in bytes.chunks_exact(row).enumerate() {
                    let (y, z) = (r % size[1], r / size[1]);
                    self.data
                        .as_file()
                        .write_all_at(chunk_row, at(origin[0], origin[1] + y, origin[2] + z))
                        .map_err(io)?;
                }
            }
        }
        Ok(())
    }
}

/// Compresses `src` (from its start) into `target` atomically, in batches
/// of parallel gzip members: memory stays at a few blocks per thread.
fn compress_file(src: &File, target: &Path) -> Result<()> {
    use std::io::{Seek, SeekFrom, Write};
    let io = |e| VolumeError::io(target, e);
    let mut reader = src.try_clone().map_err(io)?;
    reader.seek(SeekFrom::Start(0)).map_err(io)?;
    let batch = gzip::BLOCK_BYTES * 2 * rayon::current_num_threads().max(1);
    let mut buf = vec![0u8; batch];
    crate::volume::write_atomic_with(target, |out| {
        let mut out = std::io::BufWriter::with_capacity(1 << 20, out);
        loop {
            let n = super::read_fully(&mut reader, &mut buf)?;
            if n == 0 {
                break;
            }
            for member in gzip::compress(&[&buf[..n]], gzip::LEVEL) {
                out.write_all(&member)?;
            }
            if n < batch {
                break;
            }
        }
        out.flush()
    })
    .map_err(io)
}
