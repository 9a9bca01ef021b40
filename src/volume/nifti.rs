//! NIfTI-1 reader and writer (.nii, .nii.gz, and .hdr/.img pairs for reading).
//!
//! A small reader of our own: every header field we use is validated before
//! it is trusted (sizes, dims, bitpix against datatype, spacing, vox_offset,
//! quaternion), the payload size is checked against the byte limit before
//! anything is allocated, gzip is detected from the magic bytes and read
//! through a multi-member decoder, and the voxels are read from `vox_offset`.
//!
//! World coordinates are the file's (RAS+ mm for NIfTI): the sform when
//! `sform_code > 0`, else the qform, else a plain pixdim scaling. Spatial
//! units of metres or microns (`xyzt_units`) are converted to mm.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use flate2::read::MultiGzDecoder;
use glam::{DMat3, DMat4, DVec3, DVec4};

use super::decode::{self, ElemType, Scaling};
use super::{max_bytes, write_atomic, DType, Result, Volume, VolumeError, VoxelData};

const FORMAT: &str = "NIfTI-1";
const HEADER_BYTES: usize = 348;
/// Header plus the 4-byte extension flag: the first legal data offset in a .nii.
const MIN_VOX_OFFSET: u64 = 352;
/// NIfTI-1 stores dims as i16.
const MAX_DIM: usize = i16::MAX as usize;
/// `intent_code` NIFTI_INTENT_RGB_VECTOR (u8 RGB stored as a 4th/5th axis of 3).
const INTENT_RGB_VECTOR: i16 = 2003;
/// `xform_code` NIFTI_XFORM_ALIGNED_ANAT, what the writer declares.
const XFORM_ALIGNED: i16 = 2;
/// b² + c² + d² may exceed 1 by this much (float32 storage of a unit quaternion).
const QUATERN_EPS: f64 = 1e-6;

/// Grid geometry of a NIfTI image, as read by [`read_f32_channels`].
#[derive(Debug, Clone, PartialEq)]
pub struct NiftiGeometry {
    pub dims: [usize; 3],
    pub spacing_mm: [f32; 3],
    pub world_from_voxel: DMat4,
}

/// Reads a NIfTI-1 file as a 3-D volume, with the payload limit [`max_bytes`].
pub fn read(path: &Path) -> Result<Volume> {
    read_with_limit(path, max_bytes())
}

/// [`read`] with an explicit payload limit in bytes.
pub fn read_with_limit(path: &Path, limit_bytes: u64) -> Result<Volume> {
    let (open, layout) = open_header(path, false, limit_bytes)?;
    let big_endian = open.header.big_endian;
    let bytes = read_payload(path, open, &layout)?;
    let p = path.display().to_string();
    let (channels, data) = match layout.kind {
        Kind::Scalar(elem) => (
            1,
            decode::decode(bytes, elem, big_endian, layout.scaling, &p, FORMAT)?,
        ),
        Kind::Rgb24 => (3, VoxelData::U8(bytes)),
        Kind::RgbPlanar => (3, VoxelData::U8(interleave_planar(&bytes, 3)?)),
    };
    let g = layout.geometry;
    Volume::new(g.dims, g.spacing_mm, g.world_from_voxel, channels, data)
}

/// Reads a scalar 3-D or 4-D image as f32 channels (the 4th axis is the
/// channel, e.g. one certainty volume per material). Scaling is applied.
pub fn read_f32_channels(path: &Path) -> Result<(NiftiGeometry, Vec<Vec<f32>>)> {
    read_f32_channels_with_limit(path, max_bytes())
}

/// [`read_f32_channels`] with an explicit payload limit in bytes.
pub fn read_f32_channels_with_limit(
    path: &Path,
    limit_bytes: u64,
) -> Result<(NiftiGeometry, Vec<Vec<f32>>)> {
    let (open, layout) = open_header(path, true, limit_bytes)?;
    let big_endian = open.header.big_endian;
    let elem = match layout.kind {
        Kind::Scalar(e) => e,
        Kind::Rgb24 | Kind::RgbPlanar => {
            return Err(VolumeError::UnsupportedDtype(
                "RGB images have no float channels".into(),
            ))
        }
    };
    let bytes = read_payload(path, open, &layout)?;
    let scaling = layout.scaling.unwrap_or(Scaling {
        slope: 1.0,
        inter: 0.0,
    });
    let p = path.display().to_string();
    let all = decode::decode_f32(&bytes, elem, big_endian, scaling, &p, FORMAT)?;
    let per_channel = layout.values / layout.channels;
    let channels = all.chunks_exact(per_channel).map(<[f32]>::to_vec).collect();
    Ok((layout.geometry, channels))
}

/// Writes `volume` as .nii, or .nii.gz when the name ends in `.gz`, keeping
/// its `world_from_voxel` as sform and qform (both code 2, "aligned").
pub fn write(path: &Path, volume: &Volume) -> Result<()> {
    let (datatype, bitpix) = match (volume.channels(), volume.dtype()) {
        (3, DType::U8) => (DT_RGB24, 24),
        (1, DType::U8) => (DT_UINT8, 8),
        (1, DType::I16) => (DT_INT16, 16),
        (1, DType::U16) => (DT_UINT16, 16),
        (1, DType::F32) => (DT_FLOAT32, 32),
        (c, t) => {
            return Err(VolumeError::UnsupportedDtype(format!(
                "cannot write {c} channels of {t:?} as NIfTI"
            )))
        }
    };
    let payload: Vec<u8> = match volume.data() {
        VoxelData::U8(v) => v.clone(),
        VoxelData::I16(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        VoxelData::U16(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        VoxelData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    };
    let header = build_header(
        volume.dims(),
        1,
        datatype,
        bitpix,
        volume.spacing_mm(),
        volume.world_from_voxel(),
    )?;
    save(path, header, &payload)
}

/// Writes float32 channels on one grid: a 3-D image for one channel, a 4-D
/// image (`dim[4]` = number of channels, channel slowest) for several.
pub fn write_f32_channels(
    path: &Path,
    dims: [usize; 3],
    spacing_mm: [f32; 3],
    world_from_voxel: DMat4,
    channels: &[&[f32]],
) -> Result<()> {
    if channels.is_empty() {
        return Err(VolumeError::Invalid("no channels to write".into()));
    }
    let n = super::checked_len(dims, channels.len(), DType::F32)? / channels.len();
    if let Some((i, c)) = channels.iter().enumerate().find(|(_, c)| c.len() != n) {
        return Err(VolumeError::Invalid(format!(
            "channel {i} has {} values, dims {dims:?} need {n}",
            c.len()
        )));
    }
    let header = build_header(
        dims,
        channels.len(),
        DT_FLOAT32,
        32,
        spacing_mm,
        world_from_voxel,
    )?;
    let payload: Vec<u8> = channels
        .iter()
        .flat_map(|c| c.iter().flat_map(|x| x.to_le_bytes()))
        .collect();
    save(path, header, &payload)
}

/// Writes a u8 label volume (0 unpainted, 1 background, k ≥ 2 material k−1).
pub fn write_u8_labels(
    path: &Path,
    dims: [usize; 3],
    spacing_mm: [f32; 3],
    world_from_voxel: DMat4,
    labels: &[u8],
) -> Result<()> {
    let n = super::checked_len(dims, 1, DType::U8)?;
    if labels.len() != n {
        return Err(VolumeError::Invalid(format!(
            "label volume has {} values, dims {dims:?} need {n}",
            labels.len()
        )));
    }
    let header = build_header(dims, 1, DT_UINT8, 8, spacing_mm, world_from_voxel)?;
    save(path, header, labels)
}

// ---------------------------------------------------------------- datatypes

const DT_UINT8: i16 = 2;
const DT_INT16: i16 = 4;
const DT_INT32: i16 = 8;
const DT_FLOAT32: i16 = 16;
const DT_FLOAT64: i16 = 64;
const DT_RGB24: i16 = 128;
const DT_INT8: i16 = 256;
const DT_UINT16: i16 = 512;
const DT_UINT32: i16 = 768;

/// How the voxels are laid out.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Scalar(ElemType),
    /// datatype 128: r, g, b interleaved per voxel.
    Rgb24,
    /// u8 with an extra axis of 3 (intent RGB_VECTOR): one plane per colour.
    RgbPlanar,
}

/// The element kind and the bitpix it requires, or why it is unsupported.
fn datatype_kind(datatype: i16) -> Result<(Kind, i16)> {
    let scalar = |e: ElemType| Ok((Kind::Scalar(e), 8 * e.size_bytes() as i16));
    match datatype {
        DT_UINT8 => scalar(ElemType::U8),
        DT_INT16 => scalar(ElemType::I16),
        DT_INT32 => scalar(ElemType::I32),
        DT_FLOAT32 => scalar(ElemType::F32),
        DT_FLOAT64 => scalar(ElemType::F64),
        DT_RGB24 => Ok((Kind::Rgb24, 24)),
        DT_INT8 => scalar(ElemType::I8),
        DT_UINT16 => scalar(ElemType::U16),
        DT_UINT32 => scalar(ElemType::U32),
        other => {
            let name = match other {
                0 => "unknown",
                1 => "binary",
                32 => "complex64",
                1024 => "int64",
                1280 => "uint64",
                1536 => "float128",
                1792 => "complex128",
                2048 => "complex256",
                2304 => "RGBA32",
                _ => "not a NIfTI-1 datatype",
            };
            Err(VolumeError::UnsupportedDtype(format!(
                "NIfTI datatype {other} ({name})"
            )))
        }
    }
}

// ------------------------------------------------------------------- header

/// The header fields volpaint uses, decoded in the file's byte order.
#[derive(Debug, Clone)]
struct Header {
    big_endian: bool,
    dim: [i16; 8],
    intent_code: i16,
    datatype: i16,
    bitpix: i16,
    pixdim: [f32; 8],
    vox_offset: f32,
    scl_slope: f32,
    scl_inter: f32,
    xyzt_units: u8,
    qform_code: i16,
    sform_code: i16,
    quatern: [f32; 3],
    qoffset: [f32; 3],
    srow: [[f32; 4]; 3],
    /// True for "n+1" (voxels in this file), false for "ni1" (.hdr/.img pair).
    single_file: bool,
}

/// The validated interpretation of a header.
#[derive(Debug, Clone)]
struct Layout {
    geometry: NiftiGeometry,
    kind: Kind,
    /// Channels along the 4th axis (1 unless reading channels).
    channels: usize,
    /// Values in the payload (voxels × channels).
    values: usize,
    payload_bytes: u64,
    vox_offset: u64,
    scaling: Option<Scaling>,
}

struct Fields<'a> {
    b: &'a [u8],
    be: bool,
}

impl Fields<'_> {
    fn bytes<const N: usize>(&self, off: usize) -> [u8; N] {
        let mut a = [0u8; N];
        a.copy_from_slice(&self.b[off..off + N]);
        if self.be {
            a.reverse();
        }
        a
    }
    fn i16(&self, off: usize) -> i16 {
        i16::from_le_bytes(self.bytes(off))
    }
    fn f32(&self, off: usize) -> f32 {
        f32::from_le_bytes(self.bytes(off))
    }
    fn i16s<const N: usize>(&self, off: usize) -> [i16; N] {
        std::array::from_fn(|i| self.i16(off + 2 * i))
    }
    fn f32s<const N: usize>(&self, off: usize) -> [f32; N] {
        std::array::from_fn(|i| self.f32(off + 4 * i))
    }
}

fn format_err(path: &Path, reason: impl Into<String>) -> VolumeError {
    VolumeError::Format {
        path: path.display().to_string(),
        format: FORMAT,
        reason: reason.into(),
    }
}

fn parse_header(path: &Path, b: &[u8; HEADER_BYTES]) -> Result<Header> {
    let sizeof_le = i32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    let big_endian = if sizeof_le == HEADER_BYTES as i32 {
        false
    } else if sizeof_le.swap_bytes() == HEADER_BYTES as i32 {
        true
    } else if sizeof_le == 540 || sizeof_le.swap_bytes() == 540 {
        return Err(format_err(path, "NIfTI-2 files are not supported"));
    } else {
        return Err(format_err(
            path,
            format!("sizeof_hdr is {sizeof_le}, expected 348 (in either byte order)"),
        ));
    };
    let single_file = match &b[344..348] {
        b"n+1\0" => true,
        b"ni1\0" => false,
        m => {
            return Err(format_err(
                path,
                format!(
                "bad magic {:?}: expected \"n+1\" or \"ni1\" (plain Analyze 7.5 is not supported)",
                String::from_utf8_lossy(m)
            ),
            ))
        }
    };
    let f = Fields { b, be: big_endian };
    Ok(Header {
        big_endian,
        dim: f.i16s(40),
        intent_code: f.i16(68),
        datatype: f.i16(70),
        bitpix: f.i16(72),
        pixdim: f.f32s(76),
        vox_offset: f.f32(108),
        scl_slope: f.f32(112),
        scl_inter: f.f32(116),
        xyzt_units: b[123],
        qform_code: f.i16(252),
        sform_code: f.i16(254),
        quatern: f.f32s(256),
        qoffset: f.f32s(268),
        srow: [f.f32s(280), f.f32s(296), f.f32s(312)],
        single_file,
    })
}

/// Checks the header and works out the layout and geometry.
/// `allow_channels`: accept a 4th axis > 1 as channels.
fn validate(path: &Path, h: &Header, allow_channels: bool, limit: u64) -> Result<Layout> {
    let ndim = h.dim[0];
    if !(1..=7).contains(&ndim) {
        return Err(format_err(
            path,
            format!("dim[0] = {ndim}: the number of dimensions must be 1 to 7"),
        ));
    }
    let ndim = ndim as usize;
    let used: Vec<i64> = h.dim[1..=ndim].iter().map(|&d| d as i64).collect();
    if let Some(i) = used.iter().position(|&d| d < 1) {
        return Err(VolumeError::BadDims {
            dims: used.clone(),
            reason: format!("dim[{}] = {} must be at least 1", i + 1, used[i]),
        });
    }
    let dim = |i: usize| if i <= ndim { h.dim[i] as usize } else { 1 };
    let dims = [dim(1), dim(2), dim(3)];

    let (mut kind, bitpix) = datatype_kind(h.datatype)?;
    if h.bitpix != bitpix {
        return Err(format_err(
            path,
            format!(
                "bitpix {} does not match datatype {} (which needs {bitpix})",
                h.bitpix, h.datatype
            ),
        ));
    }

    // Extra axes: dim[4] may hold channels; dim[4] or dim[5] = 3 with the
    // RGB-vector intent is a planar RGB image; anything else beyond 3-D is refused.
    let mut channels = 1;
    let rgb_axis = (4..=5).find(|&i| dim(i) == 3);
    let extra_ok = |skip: usize| (4..=7).all(|i| i == skip || dim(i) == 1);
    if kind == Kind::Scalar(ElemType::U8)
        && h.intent_code == INTENT_RGB_VECTOR
        && rgb_axis.is_some_and(extra_ok)
        && !allow_channels
    {
        kind = Kind::RgbPlanar;
    } else if allow_channels && extra_ok(4) {
        channels = dim(4);
    } else if let Some(i) = (4..=7).find(|&i| dim(i) > 1) {
        return Err(format_err(
            path,
            format!(
                "dim[{i}] = {}: only 3-D images are supported (a 4-D file holds several \
                 volumes; read float channels with nifti::read_f32_channels)",
                dim(i)
            ),
        ));
    }

    let (elem, memory, value_channels) = match kind {
        Kind::Scalar(e) => (e, e.memory_dtype(false), channels),
        Kind::Rgb24 | Kind::RgbPlanar => (ElemType::U8, DType::U8, 3),
    };
    let scaling = match kind {
        Kind::Scalar(_) => scaling(h),
        // NIfTI: scaling does not apply to RGB.
        Kind::Rgb24 | Kind::RgbPlanar => None,
    };
    let memory = if scaling.is_some() {
        DType::F32
    } else {
        memory
    };
    let (values, payload_bytes) = decode::payload_size(dims, value_channels, elem, memory, limit)?;

    let vox_offset = h.vox_offset;
    let min_offset = if h.single_file { MIN_VOX_OFFSET } else { 0 };
    if !vox_offset.is_finite()
        || vox_offset.fract() != 0.0
        || (vox_offset as f64) < min_offset as f64
    {
        return Err(format_err(
            path,
            format!("vox_offset {vox_offset} is invalid: it must be a whole number ≥ {min_offset}"),
        ));
    }

    let geometry = geometry(path, h, dims)?;
    Ok(Layout {
        geometry,
        kind,
        channels,
        values,
        payload_bytes,
        vox_offset: vox_offset as u64,
        scaling,
    })
}

/// The scaling to apply, if any: slope 0 or non-finite means none (as in
/// nibabel), a non-finite intercept counts as 0, and 1/0 is the identity.
fn scaling(h: &Header) -> Option<Scaling> {
    let slope = h.scl_slope as f64;
    if slope == 0.0 || !slope.is_finite() {
        return None;
    }
    let inter = if h.scl_inter.is_finite() {
        h.scl_inter as f64
    } else {
        0.0
    };
    (slope != 1.0 || inter != 0.0).then_some(Scaling { slope, inter })
}

fn geometry(path: &Path, h: &Header, dims: [usize; 3]) -> Result<NiftiGeometry> {
    let ndim = h.dim[0] as usize;
    let unit_mm = match h.xyzt_units & 0x07 {
        1 => 1000.0, // metres
        3 => 0.001,  // microns
        _ => 1.0,    // mm, or unknown (taken as mm)
    };
    let mut spacing = [1.0f64; 3];
    for (i, s) in spacing.iter_mut().enumerate() {
        let p = h.pixdim[i + 1] as f64;
        if i < ndim {
            if !(p.is_finite() && p > 0.0) {
                return Err(format_err(
                    path,
                    format!(
                        "pixdim[{}] = {p}: voxel spacing must be finite and > 0",
                        i + 1
                    ),
                ));
            }
            *s = p * unit_mm;
        } else if p.is_finite() && p > 0.0 {
            // An axis beyond dim[0] (a 2-D image): use its spacing if sane.
            *s = p * unit_mm;
        }
    }
    super::check_spacing(spacing)?;
    let spacing_mm = spacing.map(|s| s as f32);

    let code_ok = |c: i16| (0..=5).contains(&c);
    if !code_ok(h.qform_code) || !code_ok(h.sform_code) {
        return Err(format_err(
            path,
            format!(
                "qform_code {} / sform_code {} outside 0..=5",
                h.qform_code, h.sform_code
            ),
        ));
    }
    let world_from_voxel = if h.sform_code > 0 {
        let rows = h.srow.map(|r| r.map(|v| v as f64));
        if !rows.iter().flatten().all(|v| v.is_finite()) {
            return Err(format_err(
                path,
                "sform (srow_x/y/z) has a non-finite entry",
            ));
        }
        let m = DMat4::from_cols_array_2d(&[
            [rows[0][0], rows[1][0], rows[2][0], 0.0],
            [rows[0][1], rows[1][1], rows[2][1], 0.0],
            [rows[0][2], rows[1][2], rows[2][2], 0.0],
            [rows[0][3], rows[1][3], rows[2][3], 1.0],
        ]);
        let unit = DMat4::from_scale(DVec3::splat(unit_mm));
        unit * m
    } else if h.qform_code > 0 {
        qform_affine(path, h, spacing)?
    } else {
        DMat4::from_scale(DVec3::from_array(spacing))
    };
    let det = world_from_voxel.determinant();
    if !det.is_finite() || det.abs() < 1e-12 {
        return Err(VolumeError::BadAffine(format!(
            "{}: the {} is singular (determinant {det})",
            path.display(),
            if h.sform_code > 0 { "sform" } else { "qform" }
        )));
    }
    Ok(NiftiGeometry {
        dims,
        spacing_mm,
        world_from_voxel,
    })
}

/// The qform affine (NIfTI "method 2"), after checking the quaternion.
fn qform_affine(path: &Path, h: &Header, spacing_mm: [f64; 3]) -> Result<DMat4> {
    let [b, c, d] = h.quatern.map(|v| v as f64);
    let offset = h.qoffset.map(|v| v as f64);
    if ![b, c, d].iter().chain(&offset).all(|v| v.is_finite()) {
        return Err(format_err(
            path,
            "qform quaternion/offset has a non-finite entry",
        ));
    }
    let norm2 = b * b + c * c + d * d;
    if norm2 > 1.0 + QUATERN_EPS {
        return Err(format_err(
            path,
            format!("qform quaternion b²+c²+d² = {norm2} exceeds 1"),
        ));
    }
    let a = (1.0 - norm2).max(0.0).sqrt();
    // The standard says a qfac other than ±1 is taken as 1; 0 is common in
    // the wild. Any other value is a corrupt header.
    let q = h.pixdim[0];
    let qfac = if q == -1.0 {
        -1.0
    } else if q == 1.0 || q == 0.0 {
        1.0
    } else {
        return Err(format_err(
            path,
            format!("pixdim[0] (qfac) = {q}, expected 1 or -1"),
        ));
    };
    let r = DMat3::from_cols(
        DVec3::new(
            a * a + b * b - c * c - d * d,
            2.0 * (b * c + a * d),
            2.0 * (b * d - a * c),
        ),
        DVec3::new(
            2.0 * (b * c - a * d),
            a * a + c * c - b * b - d * d,
            2.0 * (c * d + a * b),
        ),
        DVec3::new(
            2.0 * (b * d + a * c),
            2.0 * (c * d - a * b),
            a * a + d * d - c * c - b * b,
        ),
    );
    let unit_mm = match h.xyzt_units & 0x07 {
        1 => 1000.0,
        3 => 0.001,
        _ => 1.0,
    };
    let scaled = r * DMat3::from_diagonal(DVec3::new(
        spacing_mm[0],
        spacing_mm[1],
        qfac * spacing_mm[2],
    ));
    Ok(DMat4::from_cols(
        scaled.x_axis.extend(0.0),
        scaled.y_axis.extend(0.0),
        scaled.z_axis.extend(0.0),
        DVec4::new(
            offset[0] * unit_mm,
            offset[1] * unit_mm,
            offset[2] * unit_mm,
            1.0,
        ),
    ))
}

// -------------------------------------------------------------------- input

/// Opens `path` as a byte stream (plain or gzip, told apart by the magic
/// bytes). Returns the stream, whether it is gzip, and the length of a plain file.
fn open_stream(path: &Path) -> Result<(Box<dyn Read>, bool, Option<u64>)> {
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
    if decode::is_gzip(&magic[..got]) {
        Ok((Box::new(MultiGzDecoder::new(file)), true, None))
    } else {
        Ok((Box::new(file), false, Some(len)))
    }
}

/// Like `read_exact`, but returns how many bytes there were instead of failing.
fn read_fully<R: Read>(r: &mut R, buf: &mut [u8]) -> std::io::Result<usize> {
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

/// An open image: the header and the stream positioned just after it.
struct OpenHeader {
    header: Header,
    stream: Box<dyn Read>,
    gzip: bool,
    file_len: Option<u64>,
}

fn open_header(path: &Path, allow_channels: bool, limit: u64) -> Result<(OpenHeader, Layout)> {
    let (mut stream, gzip, file_len) = open_stream(path)?;
    let mut raw = [0u8; HEADER_BYTES];
    let p = path.display().to_string();
    let got =
        read_fully(&mut stream, &mut raw).map_err(|e| decode::stream_error(&p, FORMAT, gzip, e))?;
    if got < HEADER_BYTES {
        return Err(format_err(
            path,
            format!("header truncated: {got} of {HEADER_BYTES} bytes"),
        ));
    }
    let header = parse_header(path, &raw)?;
    let layout = validate(path, &header, allow_channels, limit)?;
    Ok((
        OpenHeader {
            header,
            stream,
            gzip,
            file_len,
        },
        layout,
    ))
}

/// The image file of a .hdr/.img pair.
fn image_path(path: &Path) -> Result<PathBuf> {
    let name = path.to_string_lossy();
    let lower = name.to_ascii_lowercase();
    for (hdr, img) in [(".hdr.gz", ".img.gz"), (".hdr", ".img")] {
        if lower.ends_with(hdr) {
            let stem = &name[..name.len() - hdr.len()];
            return Ok(PathBuf::from(format!("{stem}{img}")));
        }
    }
    Err(format_err(
        path,
        "magic \"ni1\" says the voxels are in a separate .img file, but this is not a .hdr file",
    ))
}

/// Reads the voxel bytes: skips to `vox_offset` and reads exactly the payload.
fn read_payload(path: &Path, open: OpenHeader, layout: &Layout) -> Result<Vec<u8>> {
    let (mut stream, gzip, file_len, data_path, position) = if open.header.single_file {
        (
            open.stream,
            open.gzip,
            open.file_len,
            path.to_path_buf(),
            HEADER_BYTES as u64,
        )
    } else {
        let img = image_path(path)?;
        let (stream, gzip, len) = open_stream(&img)?;
        (stream, gzip, len, img, 0)
    };
    let p = data_path.display().to_string();
    let offset = layout.vox_offset;
    let need = layout.payload_bytes;
    if let Some(len) = file_len {
        // Plain file: check the length before reading anything.
        if offset > len {
            return Err(format_err(
                &data_path,
                format!("vox_offset {offset} is past the end of the file ({len} bytes)"),
            ));
        }
        if len - offset < need {
            return Err(VolumeError::Truncated {
                path: p,
                expected: need,
                found: len - offset,
            });
        }
    }
    let to_skip = offset.saturating_sub(position);
    let skipped = decode::skip(&mut stream, to_skip)
        .map_err(|e| decode::stream_error(&p, FORMAT, gzip, e))?;
    if skipped < to_skip {
        return Err(format_err(
            &data_path,
            format!(
                "vox_offset {offset} is past the end of the data ({} bytes)",
                position + skipped
            ),
        ));
    }
    let bytes = decode::read_up_to(&mut stream, need, file_len.is_some())
        .map_err(|e| decode::stream_error(&p, FORMAT, gzip, e))?;
    if (bytes.len() as u64) < need {
        return Err(VolumeError::Truncated {
            path: p,
            expected: need,
            found: bytes.len() as u64,
        });
    }
    if gzip {
        decode::verify_gzip_tail(&mut stream, &p, FORMAT)?;
    }
    Ok(bytes)
}

/// Planar channels (all of channel 0, then 1, ...) to interleaved voxels.
fn interleave_planar(planar: &[u8], channels: usize) -> Result<Vec<u8>> {
    let per_channel = planar.len() / channels;
    let mut out = decode::try_alloc(planar.len())?;
    out.extend((0..planar.len()).map(|i| planar[(i % channels) * per_channel + i / channels]));
    Ok(out)
}

// ------------------------------------------------------------------- output

/// The 352-byte header (348 + empty extension flag) for a little-endian .nii.
fn build_header(
    dims: [usize; 3],
    channels: usize,
    datatype: i16,
    bitpix: i16,
    spacing_mm: [f32; 3],
    world_from_voxel: DMat4,
) -> Result<Vec<u8>> {
    if let Some(&d) = dims
        .iter()
        .chain([&channels])
        .find(|&&d| d == 0 || d > MAX_DIM)
    {
        return Err(VolumeError::BadDims {
            dims: dims.iter().map(|&d| d as i64).collect(),
            reason: format!("NIfTI-1 dimensions must be 1 to {MAX_DIM}, got {d}"),
        });
    }
    super::check_spacing(spacing_mm.map(|s| s as f64))?;
    let m = world_from_voxel;
    if !m.to_cols_array().iter().all(|v| v.is_finite()) {
        return Err(VolumeError::BadAffine("non-finite entry".into()));
    }
    let linear = DMat3::from_mat4(m);
    let (quatern, qfac) = quaternion_from_linear(linear)?;

    let mut h = vec![0u8; MIN_VOX_OFFSET as usize];
    let put = |h: &mut Vec<u8>, off: usize, bytes: &[u8]| {
        h[off..off + bytes.len()].copy_from_slice(bytes)
    };
    put(&mut h, 0, &(HEADER_BYTES as i32).to_le_bytes());
    let ndim: i16 = if channels > 1 { 4 } else { 3 };
    let dim: [i16; 8] = [
        ndim,
        dims[0] as i16,
        dims[1] as i16,
        dims[2] as i16,
        channels as i16,
        1,
        1,
        1,
    ];
    for (i, d) in dim.iter().enumerate() {
        put(&mut h, 40 + 2 * i, &d.to_le_bytes());
    }
    put(&mut h, 70, &datatype.to_le_bytes());
    put(&mut h, 72, &bitpix.to_le_bytes());
    let pixdim = [
        qfac,
        spacing_mm[0],
        spacing_mm[1],
        spacing_mm[2],
        1.0,
        1.0,
        1.0,
        1.0,
    ];
    for (i, p) in pixdim.iter().enumerate() {
        put(&mut h, 76 + 4 * i, &p.to_le_bytes());
    }
    put(&mut h, 108, &(MIN_VOX_OFFSET as f32).to_le_bytes());
    put(&mut h, 112, &1.0f32.to_le_bytes()); // scl_slope: identity
    h[123] = 2; // xyzt_units: mm (time unknown)
    let descrip = b"volpaint";
    put(&mut h, 148, descrip);
    put(&mut h, 252, &XFORM_ALIGNED.to_le_bytes());
    put(&mut h, 254, &XFORM_ALIGNED.to_le_bytes());
    for (i, q) in quatern.iter().enumerate() {
        put(&mut h, 256 + 4 * i, &(*q as f32).to_le_bytes());
    }
    let t = m.w_axis;
    for (i, o) in [t.x, t.y, t.z].iter().enumerate() {
        put(&mut h, 268 + 4 * i, &(*o as f32).to_le_bytes());
    }
    for row in 0..3 {
        let r = m.row(row);
        for (i, v) in [r.x, r.y, r.z, r.w].iter().enumerate() {
            put(&mut h, 280 + 16 * row + 4 * i, &(*v as f32).to_le_bytes());
        }
    }
    put(&mut h, 344, b"n+1\0");
    Ok(h)
}

/// The qform quaternion (b, c, d) and qfac of the rotation closest to the
/// linear part `m` (polar decomposition, as nifti1_io's `mat44_to_quatern`).
fn quaternion_from_linear(m: DMat3) -> Result<([f64; 3], f32)> {
    let det = m.determinant();
    if !det.is_finite() || det.abs() < 1e-12 {
        return Err(VolumeError::BadAffine(format!(
            "determinant {det} (singular)"
        )));
    }
    // Normalise the columns, then iterate Q <- (Q + Q^-T) / 2 to the nearest
    // orthogonal matrix; converges quadratically, 1e-12 is far below f32.
    let mut q = DMat3::from_cols(
        m.x_axis.normalize(),
        m.y_axis.normalize(),
        m.z_axis.normalize(),
    );
    for _ in 0..50 {
        let next = (q + q.inverse().transpose()) * 0.5;
        let delta = (next - q)
            .to_cols_array()
            .iter()
            .fold(0.0f64, |a, v| a.max(v.abs()));
        q = next;
        if delta < 1e-12 {
            break;
        }
    }
    let qfac = if q.determinant() < 0.0 {
        q.z_axis = -q.z_axis;
        -1.0
    } else {
        1.0
    };
    // r[i][j]: row i, column j.
    let r = |i: usize, j: usize| q.col(j)[i];
    let trace = r(0, 0) + r(1, 1) + r(2, 2) + 1.0;
    let (a, b, c, d);
    if trace > 0.5 {
        a = 0.5 * trace.sqrt();
        b = 0.25 * (r(2, 1) - r(1, 2)) / a;
        c = 0.25 * (r(0, 2) - r(2, 0)) / a;
        d = 0.25 * (r(1, 0) - r(0, 1)) / a;
    } else {
        let xd = 1.0 + r(0, 0) - (r(1, 1) + r(2, 2));
        let yd = 1.0 + r(1, 1) - (r(0, 0) + r(2, 2));
        let zd = 1.0 + r(2, 2) - (r(0, 0) + r(1, 1));
        if xd > 1.0 {
            b = 0.5 * xd.sqrt();
            c = 0.25 * (r(0, 1) + r(1, 0)) / b;
            d = 0.25 * (r(0, 2) + r(2, 0)) / b;
            a = 0.25 * (r(2, 1) - r(1, 2)) / b;
        } else if yd > 1.0 {
            c = 0.5 * yd.sqrt();
            b = 0.25 * (r(0, 1) + r(1, 0)) / c;
            d = 0.25 * (r(1, 2) + r(2, 1)) / c;
            a = 0.25 * (r(0, 2) - r(2, 0)) / c;
        } else {
            d = 0.5 * zd.sqrt();
            b = 0.25 * (r(0, 2) + r(2, 0)) / d;
            c = 0.25 * (r(1, 2) + r(2, 1)) / d;
            a = 0.25 * (r(1, 0) - r(0, 1)) / d;
        }
    }
    // q and -q are the same rotation; NIfTI stores the one with a ≥ 0
    // (a itself is implied by b, c, d).
    let sign = if a < 0.0 { -1.0 } else { 1.0 };
    Ok(([sign * b, sign * c, sign * d], qfac))
}

/// Appends the payload, gzips for `.gz` names, and writes atomically.
fn save(path: &Path, mut bytes: Vec<u8>, payload: &[u8]) -> Result<()> {
    let io_err = |e| VolumeError::Io {
        path: path.display().to_string(),
        source: e,
    };
    bytes.extend_from_slice(payload);
    let gz = path.to_string_lossy().to_ascii_lowercase().ends_with(".gz");
    if gz {
        let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
        enc.write_all(&bytes).map_err(io_err)?;
        bytes = enc.finish().map_err(io_err)?;
    }
    write_atomic(path, &bytes).map_err(io_err)
}
