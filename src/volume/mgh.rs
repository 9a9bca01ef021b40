//! FreeSurfer MGH / MGZ reader (MGZ is MGH gzip-compressed; told apart by the
//! magic bytes, not the name).
//!
//! Layout: a 284-byte big-endian header (version 1; width, height, depth,
//! frames; type; dof; `goodRASFlag`; voxel sizes; the direction cosines
//! `Mdc`, stored column by column; `Pxyz_c`, the world position of the
//! voxel at dims/2), then the voxels x fastest and frames slowest, then
//! optional scan parameters and tags, which volpaint does not need.
//!
//! vox2ras, as FreeSurfer and nibabel compute it: `M = Mdc · diag(delta)`
//! and `P0 = Pxyz_c − M · dims/2`. Without `goodRASFlag` the geometry is
//! FreeSurfer's default (coronal, 1 mm, centred), as nibabel reads it.

use std::path::Path;

use glam::{DMat3, DMat4, DVec3};

use super::decode::{self, open_stream, read_fully, ElemType};
use super::nifti::NiftiGeometry;
use super::{max_bytes, Result, Volume, VolumeError};

const FORMAT: &str = "MGH";
/// Header bytes before the voxels (the unused rest of the 284 is zeros).
const DATA_OFFSET: u64 = 284;
/// The fields volpaint reads end here.
const FIELDS_BYTES: usize = 90;

fn format_err(path: &Path, reason: impl Into<String>) -> VolumeError {
    VolumeError::Format {
        path: path.display().to_string(),
        format: FORMAT,
        reason: reason.into(),
    }
}

/// Reads a single-frame MGH/MGZ file as a 3-D volume, with the payload
/// limit [`max_bytes`].
pub fn read(path: &Path) -> Result<Volume> {
    read_with_limit(path, max_bytes())
}

/// [`read`] with an explicit payload limit in bytes.
pub fn read_with_limit(path: &Path, limit_bytes: u64) -> Result<Volume> {
    let (geometry, frames, elem, bytes) = read_raw(path, false, limit_bytes)?;
    debug_assert_eq!(frames, 1);
    let p = path.display().to_string();
    let data = decode::decode(bytes, elem, true, None, &p, FORMAT)?;
    let g = geometry;
    Volume::new(g.dims, g.spacing_mm, g.world_from_voxel, 1, data)
}

/// Reads every frame as f32 channels (frames are the 4th axis).
pub fn read_f32_channels(path: &Path) -> Result<(NiftiGeometry, Vec<Vec<f32>>)> {
    read_f32_channels_with_limit(path, max_bytes())
}

/// [`read_f32_channels`] with an explicit payload limit in bytes.
pub fn read_f32_channels_with_limit(
    path: &Path,
    limit_bytes: u64,
) -> Result<(NiftiGeometry, Vec<Vec<f32>>)> {
    let (geometry, frames, elem, bytes) = read_raw(path, true, limit_bytes)?;
    let p = path.display().to_string();
    let identity = decode::Scaling {
        slope: 1.0,
        inter: 0.0,
    };
    let all = decode::decode_f32(&bytes, elem, true, identity, &p, FORMAT)?;
    let per_frame = all.len() / frames;
    let channels = all.chunks_exact(per_frame).map(<[f32]>::to_vec).collect();
    Ok((geometry, channels))
}

/// Header, frame count, element type and the payload bytes (validated).
fn read_raw(
    path: &Path,
    allow_frames: bool,
    limit: u64,
) -> Result<(NiftiGeometry, usize, ElemType, Vec<u8>)> {
    let p = path.display().to_string();
    let (mut stream, gzip, file_len) = open_stream(path)?;
    let stream_err = |e| decode::stream_error(&p, FORMAT, gzip, e);
    let mut head = [0u8; DATA_OFFSET as usize];
    let got = read_fully(&mut stream, &mut head).map_err(stream_err)?;
    if got < FIELDS_BYTES {
        return Err(format_err(
            path,
            format!("header truncated: {got} of {DATA_OFFSET} bytes"),
        ));
    }
    let i32_at = |o: usize| i32::from_be_bytes([head[o], head[o + 1], head[o + 2], head[o + 3]]);
    let f32_at = |o: usize| f32::from_be_bytes([head[o], head[o + 1], head[o + 2], head[o + 3]]);
    let version = i32_at(0);
    if version != 1 {
        return Err(format_err(
            path,
            format!("version {version}, expected 1 (big-endian)"),
        ));
    }
    let raw_dims: [i32; 4] = std::array::from_fn(|i| i32_at(4 + 4 * i));
    if let Some(i) = raw_dims.iter().position(|&d| d < 1) {
        return Err(VolumeError::BadDims {
            dims: raw_dims.iter().map(|&d| d as i64).collect(),
            reason: format!(
                "{} = {} must be at least 1",
                ["width", "height", "depth", "frames"][i],
                raw_dims[i]
            ),
        });
    }
    let [w, h, d, frames] = raw_dims.map(|v| v as usize);
    if frames > 1 && !allow_frames {
        return Err(format_err(
            path,
            format!("{frames} frames: only single-frame (3-D) volumes are supported"),
        ));
    }
    let elem = match i32_at(20) {
        0 => ElemType::U8,
        1 => ElemType::I32,
        3 => ElemType::F32,
        4 => ElemType::I16,
        10 => ElemType::U16,
        t => {
            return Err(VolumeError::UnsupportedDtype(format!(
                "MGH type {t} (supported: 0 uchar, 1 int, 3 float, 4 short, 10 ushort)"
            )))
        }
    };
    let dims = [w, h, d];
    let (_, payload_bytes) =
        decode::payload_size(dims, frames, elem, elem.memory_dtype(false), limit)?;
    let good_ras = i16::from_be_bytes([head[28], head[29]]) > 0;
    let geometry = geometry(path, dims, good_ras, f32_at)?;

    if let Some(len) = file_len {
        let have = len.saturating_sub(DATA_OFFSET);
        if have < payload_bytes {
            return Err(VolumeError::Truncated {
                path: p,
                expected: payload_bytes,
                found: have,
            });
        }
    }
    if (got as u64) < DATA_OFFSET {
        return Err(VolumeError::Truncated {
            path: p,
            expected: payload_bytes,
            found: 0,
        });
    }
    let bytes =
        decode::read_up_to(&mut stream, payload_bytes, file_len.is_some()).map_err(stream_err)?;
    if (bytes.len() as u64) < payload_bytes {
        return Err(VolumeError::Truncated {
            path: p,
            expected: payload_bytes,
            found: bytes.len() as u64,
        });
    }
    if gzip {
        // The scan parameters and tags follow; read to the end so the CRC
        // of every member is checked.
        decode::verify_gzip_tail(&mut stream, &p, FORMAT)?;
    }
    Ok((geometry, frames, elem, bytes))
}

fn geometry(
    path: &Path,
    dims: [usize; 3],
    good_ras: bool,
    f32_at: impl Fn(usize) -> f32,
) -> Result<NiftiGeometry> {
    let (delta, mdc, c_ras) = if good_ras {
        let delta: [f64; 3] = std::array::from_fn(|i| f32_at(30 + 4 * i) as f64);
        // Stored x_r x_a x_s, y_r ..., z_r ...: one direction per voxel axis.
        let mdc: [[f64; 3]; 3] =
            std::array::from_fn(|c| std::array::from_fn(|r| f32_at(42 + 12 * c + 4 * r) as f64));
        let c_ras: [f64; 3] = std::array::from_fn(|i| f32_at(78 + 4 * i) as f64);
        if !mdc.iter().flatten().chain(&c_ras).all(|v| v.is_finite()) {
            return Err(format_err(
                path,
                "direction cosines or centre have a non-finite entry",
            ));
        }
        (delta, mdc, c_ras)
    } else {
        (
            [1.0; 3],
            [[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]],
            [0.0; 3],
        )
    };
    if !delta.iter().all(|s| s.is_finite() && *s > 0.0) {
        return Err(format_err(
            path,
            format!("voxel sizes {delta:?}: spacing must be finite and > 0"),
        ));
    }
    let m = DMat3::from_cols(
        DVec3::from_array(mdc[0]) * delta[0],
        DVec3::from_array(mdc[1]) * delta[1],
        DVec3::from_array(mdc[2]) * delta[2],
    );
    let det = m.determinant();
    if !det.is_finite() || det.abs() < 1e-12 {
        return Err(VolumeError::BadAffine(format!(
            "{}: the direction cosines are singular (determinant {det})",
            path.display()
        )));
    }
    let centre = DVec3::new(dims[0] as f64, dims[1] as f64, dims[2] as f64) / 2.0;
    let origin = DVec3::from_array(c_ras) - m * centre;
    let world_from_voxel = DMat4::from_cols(
        m.x_axis.extend(0.0),
        m.y_axis.extend(0.0),
        m.z_axis.extend(0.0),
        origin.extend(1.0),
    );
    Ok(NiftiGeometry {
        dims,
        spacing_mm: delta.map(|s| s as f32),
        world_from_voxel,
    })
}

/// True for names the MGH reader handles.
pub fn is_mgh_path(path: &Path) -> bool {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    name.ends_with(".mgh") || name.ends_with(".mgz") || name.ends_with(".mgh.gz")
}
