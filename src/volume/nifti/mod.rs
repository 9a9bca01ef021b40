//! NIfTI-1 and NIfTI-2 reader and writer (.nii, .nii.gz and .hdr/.img pairs).
//!
//! A small reader of our own: every header field we use is validated before
//! it is trusted (sizes, dims, bitpix against datatype, spacing, vox_offset,
//! quaternion), the payload size is checked against the byte limit before
//! anything is allocated, gzip is detected from the magic bytes and read
//! through a multi-member decoder, and the voxels are read from `vox_offset`.
//! Both header versions decode into one `header::Header`; everything after
//! that is shared.
//!
//! World coordinates are the file's (RAS+ mm for NIfTI): the sform when
//! `sform_code > 0`, else the qform, else a plain pixdim scaling. Spatial
//! units of metres or microns (`xyzt_units`) are converted to mm.
//!
//! [`NiftiSlabs`] reads an image a slab of z-planes at a time and
//! [`NiftiCertaintySink`] writes certainty by offset, for out-of-core
//! classification (see their modules).
//!
//! The writer emits NIfTI-1 unless a dimension exceeds its i16 limit
//! ([`version_for`]), a .hdr name as a .hdr/.img pair, and `.gz` names as
//! multi-member gzip compressed in parallel ([`super::gzip`]).

mod header;
mod sink;
mod stream;

use std::borrow::Cow;
use std::io::Read;
use std::path::{Path, PathBuf};

use glam::{DMat3, DMat4, DVec3, DVec4};

use super::decode::{self, open_stream, read_fully, ElemType, Scaling};
use super::{max_bytes, DType, Result, Volume, VolumeError, VoxelData};
use header::Header;
pub use header::{version_for, Version, NIFTI1_MAX_DIM};
pub use sink::NiftiCertaintySink;
pub use stream::{NiftiSlabs, KEPT_SLABS};

const FORMAT: &str = "NIfTI";
/// `intent_code` NIFTI_INTENT_RGB_VECTOR (u8 RGB stored as a 4th/5th axis of 3).
const INTENT_RGB_VECTOR: i32 = 2003;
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

/// How certainty values are stored: f32, or quantised to u16/u8 with
/// `scl_slope` = 1/65535 or 1/255 so that readers that apply the scaling
/// (nibabel, ITK, Slicer, volpaint) get floats in [0, 1] back. Rounding to the
/// nearest level keeps the error ≤ 0.5/65535 or ≤ 0.5/255 (plus f32 rounding
/// of the slope, ~1e-7 relative).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CertaintyDtype {
    #[default]
    F32,
    U16,
    U8,
}

impl CertaintyDtype {
    /// The largest stored level (1.0 maps to it); `None` for f32.
    pub fn levels(self) -> Option<f64> {
        match self {
            CertaintyDtype::F32 => None,
            CertaintyDtype::U16 => Some(65535.0),
            CertaintyDtype::U8 => Some(255.0),
        }
    }
    /// The type an output gets when the user names none: u16 for
    /// compressed outputs (`.gz`: half the bytes to deflate, error ≤ 0.5/65535),
    /// f32 otherwise (an uncompressed write is already cheap, and the file
    /// keeps the classifier's exact values). BENCHMARKS.md "Batch output" has
    /// the measurements behind this.
    pub fn for_path(path: &Path) -> CertaintyDtype {
        let name = path.to_string_lossy().to_ascii_lowercase();
        if name.ends_with(".gz") {
            CertaintyDtype::U16
        } else {
            CertaintyDtype::F32
        }
    }
    /// NIfTI datatype, bitpix and (scl_slope, scl_inter).
    fn header_fields(self) -> (i16, i16, (f64, f64)) {
        match self {
            CertaintyDtype::F32 => (DT_FLOAT32, 32, (1.0, 0.0)),
            CertaintyDtype::U16 => (DT_UINT16, 16, (1.0 / 65535.0, 0.0)),
            CertaintyDtype::U8 => (DT_UINT8, 8, (1.0 / 255.0, 0.0)),
        }
    }
    pub fn size_bytes(self) -> usize {
        match self {
            CertaintyDtype::F32 => 4,
            CertaintyDtype::U16 => 2,
            CertaintyDtype::U8 => 1,
        }
    }
}

impl std::str::FromStr for CertaintyDtype {
    type Err = VolumeError;
    fn from_str(s: &str) -> Result<CertaintyDtype> {
        match s.to_ascii_lowercase().as_str() {
            "f32" | "float32" => Ok(CertaintyDtype::F32),
            "u16" | "uint16" => Ok(CertaintyDtype::U16),
            "u8" | "uint8" => Ok(CertaintyDtype::U8),
            other => Err(VolumeError::UnsupportedDtype(format!(
                "certainty type '{other}' (expected f32, u16 or u8)"
            ))),
        }
    }
}

/// Writes `volume` as .nii, .nii.gz (a `.gz` name) or a .hdr/.img pair,
/// keeping its `world_from_voxel` as sform and qform (both code 2, "aligned").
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
    let payload = match volume.data() {
        VoxelData::U8(v) => Cow::Borrowed(v.as_slice()),
        VoxelData::I16(v) => le_bytes(v),
        VoxelData::U16(v) => le_bytes(v),
        VoxelData::F32(v) => le_bytes(v),
    };
    let grid = Grid {
        dims: volume.dims(),
        spacing_mm: volume.spacing_mm(),
        world_from_voxel: volume.world_from_voxel(),
    };
    save(path, &grid, 1, datatype, bitpix, (1.0, 0.0), &[payload])
}

/// The grid a writer describes.
struct Grid {
    dims: [usize; 3],
    spacing_mm: [f32; 3],
    world_from_voxel: DMat4,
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
    write_certainty(
        path,
        dims,
        spacing_mm,
        world_from_voxel,
        channels,
        CertaintyDtype::F32,
    )
}

/// [`write_f32_channels`] for certainties in [0, 1], stored as `dtype`
/// (values outside [0, 1] are clamped when quantising).
pub fn write_certainty(
    path: &Path,
    dims: [usize; 3],
    spacing_mm: [f32; 3],
    world_from_voxel: DMat4,
    channels: &[&[f32]],
    dtype: CertaintyDtype,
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
    let (datatype, bitpix, scaling) = dtype.header_fields();
    let payload: Vec<Cow<[u8]>> = channels.iter().map(|c| certainty_bytes(c, dtype)).collect();
    let grid = Grid {
        dims,
        spacing_mm,
        world_from_voxel,
    };
    save(
        path,
        &grid,
        channels.len(),
        datatype,
        bitpix,
        scaling,
        &payload,
    )
}

/// The stored little-endian bytes of certainties `c` as `dtype`: f32 as is
/// (borrowed on little-endian hosts), u16/u8 rounded to the nearest level
/// of [0, 1] (values outside are clamped), in parallel.
pub(crate) fn certainty_bytes(c: &[f32], dtype: CertaintyDtype) -> Cow<'_, [u8]> {
    use rayon::prelude::*;
    let quantise = |v: f32, levels: f32| (v.clamp(0.0, 1.0) * levels).round();
    match dtype {
        CertaintyDtype::F32 => le_bytes(c),
        CertaintyDtype::U16 => {
            // Quantised straight into the little-endian payload: one pass.
            let mut bytes = vec![0u8; c.len() * 2];
            bytes
                .par_chunks_exact_mut(2)
                .zip(c.par_iter())
                .for_each(|(b, &v)| {
                    b.copy_from_slice(&(quantise(v, 65535.0) as u16).to_le_bytes())
                });
            Cow::Owned(bytes)
        }
        CertaintyDtype::U8 => Cow::Owned(c.par_iter().map(|&v| quantise(v, 255.0) as u8).collect()),
    }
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
    let grid = Grid {
        dims,
        spacing_mm,
        world_from_voxel,
    };
    save(
        path,
        &grid,
        1,
        DT_UINT8,
        8,
        (1.0, 0.0),
        &[Cow::Borrowed(labels)],
    )
}

/// Little-endian bytes of `values`: borrowed on little-endian hosts.
fn le_bytes<T: bytemuck::Pod + LeBytes>(values: &[T]) -> Cow<'_, [u8]> {
    if cfg!(target_endian = "little") {
        Cow::Borrowed(bytemuck::cast_slice(values))
    } else {
        Cow::Owned(values.iter().flat_map(|v| v.le()).collect())
    }
}

trait LeBytes {
    fn le(&self) -> Vec<u8>;
}
macro_rules! le_impl {
    ($($t:ty),*) => {$(impl LeBytes for $t {
        fn le(&self) -> Vec<u8> {
            self.to_le_bytes().to_vec()
        }
    })*};
}
le_impl!(i16, u16, f32);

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

// ------------------------------------------------------------------- layout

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

fn format_err(path: &Path, reason: impl Into<String>) -> VolumeError {
    VolumeError::Format {
        path: path.display().to_string(),
        format: FORMAT,
        reason: reason.into(),
    }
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
    let used: Vec<i64> = h.dim[1..=ndim].to_vec();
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
    let min_offset = if h.single_file {
        h.version.min_vox_offset()
    } else {
        0
    };
    if !vox_offset.is_finite() || vox_offset.fract() != 0.0 || vox_offset < min_offset as f64 {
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
    let slope = h.scl_slope;
    if slope == 0.0 || !slope.is_finite() {
        return None;
    }
    let inter = if h.scl_inter.is_finite() {
        h.scl_inter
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
        let p = h.pixdim[i + 1];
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

    let code_ok = |c: i32| (0..=5).contains(&c);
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
        let rows = h.srow;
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
    let [b, c, d] = h.quatern;
    let offset = h.qoffset;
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

/// An open image: the header and the stream positioned just after it.
struct OpenHeader {
    header: Header,
    stream: Box<dyn Read>,
    gzip: bool,
    file_len: Option<u64>,
}

fn open_header(path: &Path, allow_channels: bool, limit: u64) -> Result<(OpenHeader, Layout)> {
    let (mut stream, gzip, file_len) = open_stream(path)?;
    let p = path.display().to_string();
    let mut raw = vec![0u8; header::V2_BYTES];
    let stream_err = |e| decode::stream_error(&p, FORMAT, gzip, e);
    let got = read_fully(&mut stream, &mut raw[..4]).map_err(stream_err)?;
    if got < 4 {
        return Err(format_err(
            path,
            format!("header truncated: {got} of 348 bytes (NIfTI-1) or 540 (NIfTI-2)"),
        ));
    }
    let (version, big_endian) = header::sniff(path, [raw[0], raw[1], raw[2], raw[3]])?;
    let size = version.header_bytes();
    let got = 4 + read_fully(&mut stream, &mut raw[4..size]).map_err(stream_err)?;
    if got < size {
        return Err(format_err(
            path,
            format!("{} header truncated: {got} of {size} bytes", version.name()),
        ));
    }
    let header = header::parse(path, &raw[..size], version, big_endian)?;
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
            open.header.version.header_bytes() as u64,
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

/// Writes header and payload to `path` (a .nii, .nii.gz, or the .hdr of a
/// pair, whose voxels go to the .img beside it), gzip-compressed for `.gz`
/// names, each file atomically. NIfTI-2 when a dimension needs it.
fn save(
    path: &Path,
    grid: &Grid,
    channels: usize,
    datatype: i16,
    bitpix: i16,
    (scl_slope, scl_inter): (f64, f64),
    payload: &[Cow<[u8]>],
) -> Result<()> {
    let lower = path.to_string_lossy().to_ascii_lowercase();
    let gz = lower.ends_with(".gz");
    let pair = lower.ends_with(".hdr") || lower.ends_with(".hdr.gz");
    let head = header::build(&header::Written {
        version: version_for(grid.dims, channels),
        single_file: !pair,
        dims: grid.dims,
        channels,
        datatype,
        bitpix,
        spacing_mm: grid.spacing_mm,
        world_from_voxel: grid.world_from_voxel,
        scl_slope,
        scl_inter,
    })?;
    let voxels = payload.iter().map(|p| p.as_ref());
    if pair {
        // The voxels first: a crash in between leaves the old header (if
        // any) next to new voxels of the same size, never a header without
        // its image.
        let segments: Vec<&[u8]> = voxels.collect();
        write_segments(&image_path(path)?, &segments, gz)?;
        write_segments(path, &[&head], gz)
    } else {
        let segments: Vec<&[u8]> = std::iter::once(head.as_slice()).chain(voxels).collect();
        write_segments(path, &segments, gz)
    }
}

/// Writes the concatenation of `segments` into `file` with positioned
/// writes of up to [`WRITE_PIECE_BYTES`] spread over rayon's threads:
/// copying into the page cache runs at about 0.6 GB/s per core here, a
/// quarter of a 256³ classify when done on one.
fn write_parallel(file: &std::fs::File, segments: &[&[u8]]) -> std::io::Result<()> {
    use rayon::prelude::*;
    use std::os::unix::fs::FileExt;
    let mut pieces = Vec::new();
    let mut offset = 0u64;
    for s in segments {
        for p in s.chunks(WRITE_PIECE_BYTES) {
            pieces.push((offset, p));
            offset += p.len() as u64;
        }
    }
    file.set_len(offset)?;
    // (Starting write-back per piece with sync_file_range did not shorten
    // the fsync that follows: BENCHMARKS.md, "Batch output".)
    pieces
        .par_iter()
        .try_for_each(|&(at, p)| file.write_all_at(p, at))
}

/// Bytes per positioned write of [`write_parallel`].
const WRITE_PIECE_BYTES: usize = 8 << 20;

/// The concatenation of `segments`, gzip-compressed (in parallel, as
/// several members) when `gz`, written atomically.
fn write_segments(path: &Path, segments: &[&[u8]], gz: bool) -> Result<()> {
    let io_err = |e| VolumeError::io(path, e);
    let members = if gz {
        super::gzip::compress(segments, super::gzip::LEVEL)
    } else {
        Vec::new()
    };
    super::write_atomic_with(path, |file| {
        if gz {
            let members: Vec<&[u8]> = members.iter().map(Vec::as_slice).collect();
            write_parallel(file, &members)
        } else {
            write_parallel(file, segments)
        }
    })
    .map_err(io_err)
}
