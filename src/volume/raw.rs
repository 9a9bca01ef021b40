//! Headerless raw volumes: geometry, type and byte order come from the user
//! ([`RawParams`]). The file length must match them exactly (after the
//! header bytes), which catches most wrong dims or types.

use std::fs::File;
use std::io::{BufReader, Seek, SeekFrom};
use std::path::Path;

use super::decode::{self, ElemType};
use super::{
    axis_aligned_affine, max_bytes, RawDtype, RawParams, Result, Volume, VolumeError, VoxelData,
};

const FORMAT: &str = "raw";

/// Reads a raw file described by `params`, with the payload limit [`max_bytes`].
pub fn read(path: &Path, params: &RawParams) -> Result<Volume> {
    read_with_limit(path, params, max_bytes())
}

/// [`read`] with an explicit payload limit in bytes.
pub fn read_with_limit(path: &Path, params: &RawParams, limit_bytes: u64) -> Result<Volume> {
    let p = path.display().to_string();
    let io_err = |e| VolumeError::Io {
        path: p.clone(),
        source: e,
    };
    let elem = match params.dtype {
        RawDtype::U8 => ElemType::U8,
        RawDtype::I16 => ElemType::I16,
        RawDtype::U16 => ElemType::U16,
        RawDtype::I32 => ElemType::I32,
        RawDtype::F32 => ElemType::F32,
        RawDtype::F64 => ElemType::F64,
    };
    match params.channels {
        1 => {}
        3 if elem == ElemType::U8 => {}
        3 => {
            return Err(VolumeError::UnsupportedDtype(format!(
                "RGB raw data must be u8, not {:?}",
                params.dtype
            )))
        }
        c => {
            return Err(VolumeError::Invalid(format!(
                "raw volumes have 1 (scalar) or 3 (RGB) channels, not {c}"
            )))
        }
    }
    super::check_spacing(params.spacing_mm.map(|s| s as f64))?;
    let (_, need) = decode::payload_size(
        params.dims,
        params.channels,
        elem,
        elem.memory_dtype(false),
        limit_bytes,
    )?;

    let mut file = File::open(path).map_err(io_err)?;
    let len = file.metadata().map_err(io_err)?.len();
    let found = len
        .checked_sub(params.header_bytes)
        .ok_or_else(|| VolumeError::Format {
            path: p.clone(),
            format: FORMAT,
            reason: format!(
                "the file has {len} bytes, fewer than the {} header bytes to skip",
                params.header_bytes
            ),
        })?;
    if found != need {
        return Err(VolumeError::Format {
            path: p.clone(),
            format: FORMAT,
            reason: format!(
                "expected {need} bytes of voxel data ({:?} x {} channel(s) of {:?}) after \
                 {} header bytes, but the file holds {found}: check dims, type and header size",
                params.dims, params.channels, params.dtype, params.header_bytes
            ),
        });
    }
    file.seek(SeekFrom::Start(params.header_bytes))
        .map_err(io_err)?;
    let bytes = decode::read_up_to(&mut BufReader::new(file), need, true).map_err(io_err)?;
    if (bytes.len() as u64) < need {
        // The file shrank between the length check and the read.
        return Err(VolumeError::Truncated {
            path: p,
            expected: need,
            found: bytes.len() as u64,
        });
    }
    let data: VoxelData = decode::decode(bytes, elem, params.big_endian, None, &p, FORMAT)?;
    Volume::new(
        params.dims,
        params.spacing_mm,
        axis_aligned_affine(params.spacing_mm),
        params.channels,
        data,
    )
}
