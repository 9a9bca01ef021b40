//! Pieces shared by the file readers: element types as stored on disk, size
//! checks done before any allocation, bounded reads, and the conversion of
//! raw bytes to [`VoxelData`] (byte order, scaling, range checks).

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;

use flate2::read::MultiGzDecoder;

use super::{checked_len_with_limit, DType, Result, VolumeError, VoxelData};

/// Initial buffer for streams whose real length is unknown (gzip): the buffer
/// then grows with the data actually present, so a header that lies about the
/// size cannot make us allocate gigabytes for a tiny file.
const STREAM_CHUNK_BYTES: u64 = 64 << 20;

/// An element type as stored in a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ElemType {
    U8,
    I8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl ElemType {
    pub(crate) fn size_bytes(self) -> usize {
        match self {
            ElemType::U8 | ElemType::I8 => 1,
            ElemType::I16 | ElemType::U16 => 2,
            ElemType::I32 | ElemType::U32 | ElemType::F32 => 4,
            ElemType::F64 => 8,
        }
    }

    /// The in-memory type: types a [`DType`] holds exactly stay integer
    /// (i8 widens to i16); everything else, and anything scaled, is f32.
    pub(crate) fn memory_dtype(self, scaled: bool) -> DType {
        if scaled {
            return DType::F32;
        }
        match self {
            ElemType::U8 => DType::U8,
            ElemType::I8 | ElemType::I16 => DType::I16,
            ElemType::U16 => DType::U16,
            ElemType::I32 | ElemType::U32 | ElemType::F32 | ElemType::F64 => DType::F32,
        }
    }
}

/// `value * slope + inter`, applied on load (NIfTI `scl_slope`/`scl_inter`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Scaling {
    pub slope: f64,
    pub inter: f64,
}

/// Values and on-disk bytes for `dims` × `channels` elements of `elem`, after
/// checking both the file payload and the decoded payload against `limit`.
pub(crate) fn payload_size(
    dims: [usize; 3],
    channels: usize,
    elem: ElemType,
    memory: DType,
    limit: u64,
) -> Result<(usize, u64)> {
    let n = checked_len_with_limit(dims, channels, memory, limit)?;
    let file_bytes = (n as u64).saturating_mul(elem.size_bytes() as u64);
    if file_bytes > limit {
        return Err(VolumeError::TooLarge {
            needed: file_bytes,
            limit,
        });
    }
    Ok((n, file_bytes))
}

/// An empty vector with room for `n` elements, or an error (never an abort)
/// when the allocator refuses.
pub(crate) fn try_alloc<T>(n: usize) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(n).map_err(|_| {
        VolumeError::Invalid(format!(
            "cannot allocate {} bytes for the voxels",
            (n as u64).saturating_mul(std::mem::size_of::<T>() as u64)
        ))
    })?;
    Ok(v)
}

/// Reads at most `nbytes` from `reader`, stopping early at the end of the
/// stream (the caller compares the length). With `known_available` the
/// caller has checked the file is long enough, so the buffer is allocated
/// once; otherwise it grows as data arrives.
pub(crate) fn read_up_to<R: Read>(
    reader: &mut R,
    nbytes: u64,
    known_available: bool,
) -> std::io::Result<Vec<u8>> {
    let initial = if known_available {
        nbytes
    } else {
        nbytes.min(STREAM_CHUNK_BYTES)
    };
    let mut buf = Vec::new();
    buf.try_reserve_exact(initial as usize).map_err(|_| {
        std::io::Error::new(
            std::io::ErrorKind::OutOfMemory,
            format!("cannot allocate {initial} bytes"),
        )
    })?;
    reader.take(nbytes).read_to_end(&mut buf)?;
    Ok(buf)
}

/// Skips up to `nbytes`, returning how many were really there.
pub(crate) fn skip<R: Read>(reader: &mut R, nbytes: u64) -> std::io::Result<u64> {
    std::io::copy(&mut reader.take(nbytes), &mut std::io::sink())
}

/// True when `bytes` start with the gzip magic number.
pub(crate) fn is_gzip(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0x1f, 0x8b])
}

/// Maps a read error to a [`VolumeError`]: inside a gzip stream, data errors
/// mean a corrupt or cut-off file, not an I/O failure.
pub(crate) fn stream_error(
    path: &str,
    format: &'static str,
    gzip: bool,
    e: std::io::Error,
) -> VolumeError {
    use std::io::ErrorKind;
    let reason = match e.kind() {
        // flate2 cannot tell a cut-off stream from a garbled one.
        ErrorKind::UnexpectedEof if gzip => format!("corrupt or truncated gzip data: {e}"),
        ErrorKind::InvalidData | ErrorKind::InvalidInput if gzip => {
            format!("corrupt gzip data: {e}")
        }
        _ => String::new(),
    };
    if !reason.is_empty() {
        VolumeError::Format {
            path: path.to_string(),
            format,
            reason,
        }
    } else {
        VolumeError::Io {
            path: path.to_string(),
            source: e,
        }
    }
}

/// Maps fixed-size little-endian chunks of `bytes` through `f` (chunks are
/// byte-swapped first when `big_endian`).
fn map_elems<const N: usize, T>(
    bytes: &[u8],
    big_endian: bool,
    mut f: impl FnMut([u8; N]) -> T,
) -> Result<Vec<T>> {
    let mut out = try_alloc(bytes.len() / N)?;
    out.extend(bytes.chunks_exact(N).map(|c| {
        let mut a = [0u8; N];
        a.copy_from_slice(c);
        if big_endian {
            a.reverse();
        }
        f(a)
    }));
    Ok(out)
}

/// Decodes `bytes` (a whole number of `elem`s) into voxel data of
/// `elem.memory_dtype(scaling.is_some())`. Finite values that do not fit in
/// f32 are an error rather than silently becoming infinite.
pub(crate) fn decode(
    bytes: Vec<u8>,
    elem: ElemType,
    big_endian: bool,
    scaling: Option<Scaling>,
    path: &str,
    format: &'static str,
) -> Result<VoxelData> {
    if let Some(s) = scaling {
        return decode_f32(&bytes, elem, big_endian, s, path, format).map(VoxelData::F32);
    }
    Ok(match elem {
        ElemType::U8 => VoxelData::U8(bytes),
        ElemType::I8 => VoxelData::I16(map_elems(&bytes, false, |a: [u8; 1]| {
            i8::from_le_bytes(a) as i16
        })?),
        ElemType::I16 => VoxelData::I16(map_elems(&bytes, big_endian, i16::from_le_bytes)?),
        ElemType::U16 => VoxelData::U16(map_elems(&bytes, big_endian, u16::from_le_bytes)?),
        ElemType::F32 => VoxelData::F32(map_elems(&bytes, big_endian, f32::from_le_bytes)?),
        ElemType::I32 | ElemType::U32 | ElemType::F64 => {
            let identity = Scaling {
                slope: 1.0,
                inter: 0.0,
            };
            VoxelData::F32(decode_f32(
                &bytes, elem, big_endian, identity, path, format,
            )?)
        }
    })
}

/// Decodes to f32 through f64 (exact for every input type), applying `s`.
pub(crate) fn decode_f32(
    bytes: &[u8],
    elem: ElemType,
    big_endian: bool,
    s: Scaling,
    path: &str,
    format: &'static str,
) -> Result<Vec<f32>> {
    let mut out_of_range: Option<f64> = None;
    let mut conv = |v: f64| -> f32 {
        let y = v * s.slope + s.inter;
        if y.is_finite() && y.abs() > f32::MAX as f64 && out_of_range.is_none() {
            out_of_range = Some(y);
        }
        y as f32
    };
    let be = big_endian;
    let out = match elem {
        ElemType::U8 => map_elems(bytes, be, |a: [u8; 1]| conv(a[0] as f64))?,
        ElemType::I8 => map_elems(bytes, be, |a| conv(i8::from_le_bytes(a) as f64))?,
        ElemType::I16 => map_elems(bytes, be, |a| conv(i16::from_le_bytes(a) as f64))?,
        ElemType::U16 => map_elems(bytes, be, |a| conv(u16::from_le_bytes(a) as f64))?,
        ElemType::I32 => map_elems(bytes, be, |a| conv(i32::from_le_bytes(a) as f64))?,
        ElemType::U32 => map_elems(bytes, be, |a| conv(u32::from_le_bytes(a) as f64))?,
        ElemType::F32 => map_elems(bytes, be, |a| conv(f32::from_le_bytes(a) as f64))?,
        ElemType::F64 => map_elems(bytes, be, |a| conv(f64::from_le_bytes(a)))?,
    };
    if let Some(v) = out_of_range {
        return Err(VolumeError::Format {
            path: path.to_string(),
            format,
            reason: format!("voxel value {v:e} is outside the float32 range"),
        });
    }
    Ok(out)
}

/// Reads a gzip stream to its end so the decoder checks every member's CRC
/// and length (reading just the payload would stop before the trailer).
pub(crate) fn verify_gzip_tail<R: Read>(
    reader: &mut R,
    path: &str,
    format: &'static str,
) -> Result<()> {
    skip(reader, u64::MAX)
        .map(|_| ())
        .map_err(|e| stream_error(path, format, true, e))
}

/// Opens `path` as a byte stream (plain or gzip, told apart by the magic
/// bytes). Returns the stream, whether it is gzip, and the length of a plain file.
pub(crate) fn open_stream(path: &Path) -> Result<(Box<dyn Read>, bool, Option<u64>)> {
    let io_err = |e| VolumeError::Io {
        path: path.display().to_string(),
        source: e,
    };
    let mut file = File::open(path).map_err(io_err)?;
    let len = file.metadata().map_err(io_err)?.len();
    let mut magic = [0u8; 2];
    let got = read_fully(&mut file, &mut magic).map_err(io_err)?;
    file.seek(SeekFrom::Start(0)).map_err(io_err)?;
    let file = BufReader::new(file);
    if is_gzip(&magic[..got]) {
        Ok((Box::new(MultiGzDecoder::new(file)), true, None))
    } else {
        Ok((Box::new(file), false, Some(len)))
    }
}

/// Like `read_exact`, but returns how many bytes there were instead of failing.
pub(crate) fn read_fully<R: Read>(r: &mut R, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}
