//! The NIfTI-1 (348-byte) and NIfTI-2 (540-byte) headers: the fields
//! volpaint uses, decoded into one version-neutral [`Header`], and the
//! headers the writer emits. NIfTI-2 widens dims to i64 and the float fields
//! to f64 and reorders them; nothing else differs for us.

use glam::{DMat3, DMat4};

use super::{format_err, Result, VolumeError};
use std::path::Path;

pub(super) const V1_BYTES: usize = 348;
pub(super) const V2_BYTES: usize = 540;
/// NIfTI-2's `eol_check` bytes: a transfer that rewrote line ends changes them.
const EOL_CHECK: [u8; 4] = [0x0d, 0x0a, 0x1a, 0x0a];
/// NIfTI-1 stores dims as i16.
pub const NIFTI1_MAX_DIM: usize = i16::MAX as usize;
/// `xform_code` NIFTI_XFORM_ALIGNED_ANAT, what the writer declares.
const XFORM_ALIGNED: i16 = 2;

/// Which header a file has (or the writer emits).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Version {
    One,
    Two,
}

impl Version {
    pub(super) fn header_bytes(self) -> usize {
        match self {
            Version::One => V1_BYTES,
            Version::Two => V2_BYTES,
        }
    }
    /// Header plus the 4-byte extension flag: the first legal data offset in
    /// a single file.
    pub(super) fn min_vox_offset(self) -> u64 {
        self.header_bytes() as u64 + 4
    }
    pub(super) fn name(self) -> &'static str {
        match self {
            Version::One => "NIfTI-1",
            Version::Two => "NIfTI-2",
        }
    }
}

/// The header fields volpaint uses, in the file's byte order decoded and
/// widened to NIfTI-2's types (NIfTI-1's i16/f32 convert exactly).
#[derive(Debug, Clone)]
pub(super) struct Header {
    pub version: Version,
    pub big_endian: bool,
    pub dim: [i64; 8],
    pub intent_code: i32,
    pub datatype: i16,
    pub bitpix: i16,
    pub pixdim: [f64; 8],
    pub vox_offset: f64,
    pub scl_slope: f64,
    pub scl_inter: f64,
    pub xyzt_units: u8,
    pub qform_code: i32,
    pub sform_code: i32,
    pub quatern: [f64; 3],
    pub qoffset: [f64; 3],
    pub srow: [[f64; 4]; 3],
    /// True for "n+1"/"n+2" (voxels in this file), false for "ni1"/"ni2"
    /// (a .hdr/.img pair).
    pub single_file: bool,
}

/// Reads the version and byte order from the first 4 bytes (`sizeof_hdr`).
pub(super) fn sniff(path: &Path, first4: [u8; 4]) -> Result<(Version, bool)> {
    let le = i32::from_le_bytes(first4);
    let be = i32::from_be_bytes(first4);
    for (version, size) in [(Version::One, V1_BYTES), (Version::Two, V2_BYTES)] {
        if le == size as i32 {
            return Ok((version, false));
        }
        if be == size as i32 {
            return Ok((version, true));
        }
    }
    Err(format_err(
        path,
        format!("sizeof_hdr is {le}, expected 348 (NIfTI-1) or 540 (NIfTI-2) in either byte order"),
    ))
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
    fn i32(&self, off: usize) -> i32 {
        i32::from_le_bytes(self.bytes(off))
    }
    fn i64(&self, off: usize) -> i64 {
        i64::from_le_bytes(self.bytes(off))
    }
    fn f32(&self, off: usize) -> f64 {
        f32::from_le_bytes(self.bytes(off)) as f64
    }
    fn f64(&self, off: usize) -> f64 {
        f64::from_le_bytes(self.bytes(off))
    }
    fn array<const N: usize, T>(&self, off: usize, step: usize, f: impl Fn(usize) -> T) -> [T; N] {
        std::array::from_fn(|i| f(off + step * i))
    }
}

/// Decodes a whole header (`b` holds exactly `version.header_bytes()` bytes).
pub(super) fn parse(path: &Path, b: &[u8], version: Version, big_endian: bool) -> Result<Header> {
    let f = Fields { b, be: big_endian };
    let (magic, single, pair) = match version {
        Version::One => (&b[344..348], b"n+1\0", b"ni1\0"),
        Version::Two => (&b[4..8], b"n+2\0", b"ni2\0"),
    };
    let single_file = if magic == single {
        true
    } else if magic == pair {
        false
    } else {
        let (s, p) = match version {
            Version::One => ("n+1", "ni1"),
            Version::Two => ("n+2", "ni2"),
        };
        return Err(format_err(
            path,
            format!(
                "bad magic {:?} for a {} header: expected \"{s}\" or \"{p}\" (plain Analyze 7.5 is not supported)",
                String::from_utf8_lossy(magic),
                version.name()
            ),
        ));
    };
    Ok(match version {
        Version::One => Header {
            version,
            big_endian,
            dim: f.array(40, 2, |o| f.i16(o) as i64),
            intent_code: f.i16(68) as i32,
            datatype: f.i16(70),
            bitpix: f.i16(72),
            pixdim: f.array(76, 4, |o| f.f32(o)),
            vox_offset: f.f32(108),
            scl_slope: f.f32(112),
            scl_inter: f.f32(116),
            xyzt_units: b[123],
            qform_code: f.i16(252) as i32,
            sform_code: f.i16(254) as i32,
            quatern: f.array(256, 4, |o| f.f32(o)),
            qoffset: f.array(268, 4, |o| f.f32(o)),
            srow: f.array(280, 16, |r| f.array(r, 4, |o| f.f32(o))),
            single_file,
        },
        Version::Two => {
            // All zeros is what some writers leave; anything else but the
            // real bytes means the file went through a text-mode transfer.
            let eol = &b[8..12];
            if eol != EOL_CHECK && eol != [0; 4] {
                return Err(format_err(
                    path,
                    format!(
                        "NIfTI-2 eol_check bytes are {eol:02x?}, expected 0d 0a 1a 0a: the file \
                         was probably damaged by a text-mode transfer"
                    ),
                ));
            }
            let vox_offset = f.i64(168);
            Header {
                version,
                big_endian,
                dim: f.array(16, 8, |o| f.i64(o)),
                intent_code: f.i32(504),
                datatype: f.i16(12),
                bitpix: f.i16(14),
                pixdim: f.array(104, 8, |o| f.f64(o)),
                vox_offset: vox_offset as f64,
                scl_slope: f.f64(176),
                scl_inter: f.f64(184),
                // Only the low byte carries units (space in bits 0-2, time 3-5).
                xyzt_units: (f.i32(500) & 0xff) as u8,
                qform_code: f.i32(344),
                sform_code: f.i32(348),
                quatern: f.array(352, 8, |o| f.f64(o)),
                qoffset: f.array(376, 8, |o| f.f64(o)),
                srow: f.array(400, 32, |r| f.array(r, 8, |o| f.f64(o))),
                single_file,
            }
        }
    })
}

/// What the writer puts in a header.
pub(super) struct Written {
    pub version: Version,
    pub single_file: bool,
    pub dims: [usize; 3],
    pub channels: usize,
    pub datatype: i16,
    pub bitpix: i16,
    pub spacing_mm: [f32; 3],
    pub world_from_voxel: DMat4,
    pub scl_slope: f64,
    pub scl_inter: f64,
}

/// The version a writer needs for `dims` × `channels`: NIfTI-1 unless a
/// dimension exceeds its i16 limit.
pub fn version_for(dims: [usize; 3], channels: usize) -> Version {
    if dims.iter().chain([&channels]).any(|&d| d > NIFTI1_MAX_DIM) {
        Version::Two
    } else {
        Version::One
    }
}

/// The little-endian header plus an empty extension flag (352 or 544
/// bytes). A single file's voxels follow at once; a pair's start the .img.
pub(super) fn build(w: &Written) -> Result<Vec<u8>> {
    let v = w.version;
    let max = match v {
        Version::One => NIFTI1_MAX_DIM,
        Version::Two => i64::MAX as usize,
    };
    if let Some(&d) = w
        .dims
        .iter()
        .chain([&w.channels])
        .find(|&&d| d == 0 || d > max)
    {
        return Err(VolumeError::BadDims {
            dims: w.dims.iter().map(|&d| d as i64).collect(),
            reason: format!("{} dimensions must be 1 to {max}, got {d}", v.name()),
        });
    }
    super::super::check_spacing(w.spacing_mm.map(|s| s as f64))?;
    let m = w.world_from_voxel;
    if !m.to_cols_array().iter().all(|v| v.is_finite()) {
        return Err(VolumeError::BadAffine("non-finite entry".into()));
    }
    let (quatern, qfac) = quaternion_from_linear(DMat3::from_mat4(m))?;

    let ndim: usize = if w.channels > 1 { 4 } else { 3 };
    let dim = [ndim, w.dims[0], w.dims[1], w.dims[2], w.channels, 1, 1, 1];
    let s = w.spacing_mm.map(|s| s as f64);
    let pixdim = [qfac, s[0], s[1], s[2], 1.0, 1.0, 1.0, 1.0];
    let t = m.w_axis;
    let qoffset = [t.x, t.y, t.z];
    let srow: [[f64; 4]; 3] = std::array::from_fn(|r| m.row(r).to_array());
    let vox_offset = if w.single_file { v.min_vox_offset() } else { 0 };

    let mut h = vec![0u8; v.min_vox_offset() as usize];
    let mut put = |off: usize, bytes: &[u8]| h[off..off + bytes.len()].copy_from_slice(bytes);
    put(0, &(v.header_bytes() as i32).to_le_bytes());
    match v {
        Version::One => {
            for (i, d) in dim.iter().enumerate() {
                put(40 + 2 * i, &(*d as i16).to_le_bytes());
            }
            put(70, &w.datatype.to_le_bytes());
            put(72, &w.bitpix.to_le_bytes());
            for (i, p) in pixdim.iter().enumerate() {
                put(76 + 4 * i, &(*p as f32).to_le_bytes());
            }
            put(108, &(vox_offset as f32).to_le_bytes());
            put(112, &(w.scl_slope as f32).to_le_bytes());
            put(116, &(w.scl_inter as f32).to_le_bytes());
            put(123, &[2]); // xyzt_units: mm (time unknown)
            put(148, b"volpaint");
            put(252, &XFORM_ALIGNED.to_le_bytes());
            put(254, &XFORM_ALIGNED.to_le_bytes());
            for (i, q) in quatern.iter().enumerate() {
                put(256 + 4 * i, &(*q as f32).to_le_bytes());
            }
            for (i, o) in qoffset.iter().enumerate() {
                put(268 + 4 * i, &(*o as f32).to_le_bytes());
            }
            for (r, row) in srow.iter().enumerate() {
                for (i, x) in row.iter().enumerate() {
                    put(280 + 16 * r + 4 * i, &(*x as f32).to_le_bytes());
                }
            }
            put(344, if w.single_file { b"n+1\0" } else { b"ni1\0" });
        }
        Version::Two => {
            put(4, if w.single_file { b"n+2\0" } else { b"ni2\0" });
            put(8, &EOL_CHECK);
            put(12, &w.datatype.to_le_bytes());
            put(14, &w.bitpix.to_le_bytes());
            for (i, d) in dim.iter().enumerate() {
                put(16 + 8 * i, &(*d as i64).to_le_bytes());
            }
            for (i, p) in pixdim.iter().enumerate() {
                put(104 + 8 * i, &p.to_le_bytes());
            }
            put(168, &(vox_offset as i64).to_le_bytes());
            put(176, &w.scl_slope.to_le_bytes());
            put(184, &w.scl_inter.to_le_bytes());
            put(240, b"volpaint");
            put(344, &(XFORM_ALIGNED as i32).to_le_bytes());
            put(348, &(XFORM_ALIGNED as i32).to_le_bytes());
            for (i, q) in quatern.iter().enumerate() {
                put(352 + 8 * i, &q.to_le_bytes());
            }
            for (i, o) in qoffset.iter().enumerate() {
                put(376 + 8 * i, &o.to_le_bytes());
            }
            for (r, row) in srow.iter().enumerate() {
                for (i, x) in row.iter().enumerate() {
                    put(400 + 32 * r + 8 * i, &x.to_le_bytes());
                }
            }
            put(500, &2i32.to_le_bytes()); // xyzt_units: mm
        }
    }
    Ok(h)
}

/// The qform quaternion (b, c, d) and qfac of the rotation closest to the
/// linear part `m` (polar decomposition, as nifti1_io's `mat44_to_quatern`).
fn quaternion_from_linear(m: DMat3) -> Result<([f64; 3], f64)> {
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
