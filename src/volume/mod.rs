//! Volumes: a regular 3-D grid of scalar or RGB voxels with its physical
//! geometry (spacing, `world_from_voxel`) and the intensity statistics the
//! feature normalisation needs. Loaders live in submodules, one per format.

pub mod chunks;
mod cutting_plane;
mod decode;
pub mod gzip;
pub mod mgh;
pub mod nifti;
pub mod nrrd;
pub mod phantom;
pub mod raw;
mod stats;
pub mod zarr;

use std::path::Path;

use glam::{DMat4, DVec3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use cutting_plane::CuttingPlane;
pub use stats::{IntensityStats, StatsAccumulator};

/// Largest voxel payload we agree to allocate for one volume (bytes). Files
/// whose header promises more are refused before any allocation, so a corrupt
/// header cannot abort the process. Overridable with `VOLPAINT_MAX_BYTES`.
pub const DEFAULT_MAX_BYTES: u64 = 16 << 30;

/// The payload limit in force: env `VOLPAINT_MAX_BYTES` when set, otherwise
/// the smaller of [`DEFAULT_MAX_BYTES`] and the memory available now (a
/// volume that cannot fit is refused with a clear error instead of being
/// killed by the kernel half-way through decompression).
pub fn max_bytes() -> u64 {
    if let Some(limit) = std::env::var("VOLPAINT_MAX_BYTES")
        .ok()
        .and_then(|s| s.parse().ok())
    {
        return limit;
    }
    available_memory_bytes().map_or(DEFAULT_MAX_BYTES, |a| a.min(DEFAULT_MAX_BYTES))
}

/// Memory the system can give us now (Linux `MemAvailable`), if known.
pub fn available_memory_bytes() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib.saturating_mul(1024))
}

/// Refuses an allocation of `bytes` for `what` that exceeds the memory
/// available now, with a message naming both numbers.
pub fn check_allocation(bytes: u64, what: &str) -> Result<()> {
    match available_memory_bytes() {
        Some(avail) if bytes > avail => Err(VolumeError::Invalid(format!(
            "{what} needs {bytes} bytes of memory, only {avail} are available"
        ))),
        _ => Ok(()),
    }
}

#[derive(Debug, Error)]
pub enum VolumeError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a valid {format} file: {reason}")]
    Format {
        path: String,
        format: &'static str,
        reason: String,
    },
    #[error("{path}: file is truncated: expected {expected} bytes of voxel data, found {found}")]
    Truncated {
        path: String,
        expected: u64,
        found: u64,
    },
    #[error("unsupported data type: {0}")]
    UnsupportedDtype(String),
    #[error("invalid dimensions {dims:?}: {reason}")]
    BadDims { dims: Vec<i64>, reason: String },
    #[error("invalid voxel spacing {spacing:?}: every spacing must be a finite number > 0 mm")]
    BadSpacing { spacing: [f64; 3] },
    #[error("volume needs {needed} bytes, more than the limit of {limit} bytes (set VOLPAINT_MAX_BYTES to raise it)")]
    TooLarge { needed: u64, limit: u64 },
    #[error("invalid world_from_voxel affine: {0}")]
    BadAffine(String),
    #[error("{0}")]
    Invalid(String),
    #[error("invalid chunk shape {0:?}: every edge must be at least 1")]
    BadChunk([usize; 3]),
    #[error("output: {0}")]
    Output(String),
    #[error("{path}: unknown file type (expected .nii, .nii.gz, .hdr, .mgh, .mgz, .nrrd, .nhdr, .zarr or .raw)")]
    UnknownFormat { path: String },
}

impl VolumeError {
    /// An I/O error on `path`.
    pub(crate) fn io(path: &Path, source: std::io::Error) -> VolumeError {
        VolumeError::Io {
            path: path.display().to_string(),
            source,
        }
    }
}

pub type Result<T, E = VolumeError> = std::result::Result<T, E>;

/// How voxels are stored in memory (and on the GPU later: R8/R16 UNORM, R32F).
/// Other file types (i32, f64, scaled integers) are converted to `F32` on load.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    U8,
    I16,
    U16,
    F32,
}

impl DType {
    pub fn size_bytes(self) -> usize {
        match self {
            DType::U8 => 1,
            DType::I16 | DType::U16 => 2,
            DType::F32 => 4,
        }
    }
}

/// Voxel payload, channels interleaved, x fastest then y then z:
/// index = ((z * ny + y) * nx + x) * channels + c.
#[derive(Debug, Clone, PartialEq)]
pub enum VoxelData {
    U8(Vec<u8>),
    I16(Vec<i16>),
    U16(Vec<u16>),
    F32(Vec<f32>),
}

impl VoxelData {
    pub fn len(&self) -> usize {
        match self {
            VoxelData::U8(v) => v.len(),
            VoxelData::I16(v) => v.len(),
            VoxelData::U16(v) => v.len(),
            VoxelData::F32(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn dtype(&self) -> DType {
        match self {
            VoxelData::U8(_) => DType::U8,
            VoxelData::I16(_) => DType::I16,
            VoxelData::U16(_) => DType::U16,
            VoxelData::F32(_) => DType::F32,
        }
    }
    /// Element `i` as f32 (exact for every stored type).
    #[inline]
    pub fn get_f32(&self, i: usize) -> f32 {
        match self {
            VoxelData::U8(v) => v[i] as f32,
            VoxelData::I16(v) => v[i] as f32,
            VoxelData::U16(v) => v[i] as f32,
            VoxelData::F32(v) => v[i],
        }
    }
    /// Copies elements `start, start+step, ...` (`out.len()` of them) as f32.
    #[inline]
    pub fn copy_strided_f32(&self, start: usize, step: usize, out: &mut [f32]) {
        macro_rules! go {
            ($v:expr) => {
                for (k, o) in out.iter_mut().enumerate() {
                    *o = $v[start + k * step] as f32;
                }
            };
        }
        match self {
            VoxelData::U8(v) => go!(v),
            VoxelData::I16(v) => go!(v),
            VoxelData::U16(v) => go!(v),
            VoxelData::F32(v) => go!(v),
        }
    }
}

/// Validated voxel count for `dims` with `channels`, refusing zero dims,
/// overflow and payloads above [`max_bytes`].
pub fn checked_len(dims: [usize; 3], channels: usize, dtype: DType) -> Result<usize> {
    checked_len_with_limit(dims, channels, dtype, max_bytes())
}

/// [`checked_len`] with an explicit payload limit in bytes (loaders take the
/// limit as an argument so tests need not touch the process environment).
pub fn checked_len_with_limit(
    dims: [usize; 3],
    channels: usize,
    dtype: DType,
    limit: u64,
) -> Result<usize> {
    let as_i64 = || dims.iter().map(|&d| d as i64).collect::<Vec<_>>();
    if dims.contains(&0) {
        return Err(VolumeError::BadDims {
            dims: as_i64(),
            reason: "every dimension must be at least 1".into(),
        });
    }
    let n = dims[0]
        .checked_mul(dims[1])
        .and_then(|n| n.checked_mul(dims[2]))
        .and_then(|n| n.checked_mul(channels))
        .ok_or_else(|| VolumeError::BadDims {
            dims: as_i64(),
            reason: "the voxel count overflows".into(),
        })?;
    let bytes = (n as u64).saturating_mul(dtype.size_bytes() as u64);
    if bytes > limit {
        return Err(VolumeError::TooLarge {
            needed: bytes,
            limit,
        });
    }
    Ok(n)
}

/// Checks that every spacing is finite and > 0.
pub fn check_spacing(spacing_mm: [f64; 3]) -> Result<()> {
    if spacing_mm.iter().all(|s| s.is_finite() && *s > 0.0) {
        Ok(())
    } else {
        Err(VolumeError::BadSpacing {
            spacing: spacing_mm,
        })
    }
}

/// The affine for an axis-aligned grid with `spacing_mm` and the origin at voxel 0.
pub fn axis_aligned_affine(spacing_mm: [f32; 3]) -> DMat4 {
    DMat4::from_scale(DVec3::new(
        spacing_mm[0] as f64,
        spacing_mm[1] as f64,
        spacing_mm[2] as f64,
    ))
}

/// A 3-D volume. Fields are private so that every `Volume` is valid:
/// dims ≥ 1, payload length matches, spacing finite and positive, affine
/// finite and invertible, RGB only as u8.
#[derive(Debug, Clone)]
pub struct Volume {
    dims: [usize; 3],
    spacing_mm: [f32; 3],
    world_from_voxel: DMat4,
    channels: usize,
    data: VoxelData,
    stats: Vec<IntensityStats>,
    /// Unique per constructed volume (clones share it: a volume never
    /// changes after construction), so caches of derived data can key on it.
    id: u64,
}

impl Volume {
    /// An identifier unique to this volume's contents in this process
    /// (shared by its clones).
    pub fn content_id(&self) -> u64 {
        self.id
    }

    /// Builds a volume, validating everything and computing per-channel statistics.
    pub fn new(
        dims: [usize; 3],
        spacing_mm: [f32; 3],
        world_from_voxel: DMat4,
        channels: usize,
        data: VoxelData,
    ) -> Result<Volume> {
        if channels != 1 && channels != 3 {
            return Err(VolumeError::Invalid(format!(
                "volumes have 1 (scalar) or 3 (RGB) channels, not {channels}"
            )));
        }
        if channels == 3 && data.dtype() != DType::U8 {
            return Err(VolumeError::UnsupportedDtype(format!(
                "RGB volumes are stored as u8, not {:?}",
                data.dtype()
            )));
        }
        let n = checked_len(dims, channels, data.dtype())?;
        if data.len() != n {
            return Err(VolumeError::Invalid(format!(
                "voxel payload has {} values, dims {:?} x {} channels need {}",
                data.len(),
                dims,
                channels,
                n
            )));
        }
        check_spacing(spacing_mm.map(|s| s as f64))?;
        let m = world_from_voxel.to_cols_array();
        if !m.iter().all(|v| v.is_finite()) {
            return Err(VolumeError::BadAffine("non-finite entry".into()));
        }
        let det = world_from_voxel.determinant();
        if !det.is_finite() || det.abs() < 1e-12 {
            return Err(VolumeError::BadAffine(format!(
                "determinant {det} (singular)"
            )));
        }
        let stats = (0..channels)
            .map(|c| IntensityStats::compute(&data, channels, c))
            .collect();
        static NEXT_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
        Ok(Volume {
            dims,
            spacing_mm,
            world_from_voxel,
            channels,
            data,
            stats,
            id: NEXT_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
        })
    }

    /// A scalar f32 volume with an axis-aligned affine (tests, phantoms).
    pub fn from_f32(dims: [usize; 3], spacing_mm: [f32; 3], values: Vec<f32>) -> Result<Volume> {
        Volume::new(
            dims,
            spacing_mm,
            axis_aligned_affine(spacing_mm),
            1,
            VoxelData::F32(values),
        )
    }

    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }
    pub fn spacing_mm(&self) -> [f32; 3] {
        self.spacing_mm
    }
    pub fn world_from_voxel(&self) -> DMat4 {
        self.world_from_voxel
    }
    pub fn channels(&self) -> usize {
        self.channels
    }
    pub fn dtype(&self) -> DType {
        self.data.dtype()
    }
    pub fn data(&self) -> &VoxelData {
        &self.data
    }
    pub fn into_data(self) -> VoxelData {
        self.data
    }
    /// Statistics of channel `c` (finite voxels only).
    pub fn stats(&self, c: usize) -> &IntensityStats {
        &self.stats[c]
    }
    pub fn all_stats(&self) -> &[IntensityStats] {
        &self.stats
    }
    /// Number of voxels (not values: RGB has 3 values per voxel).
    pub fn voxel_count(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }
    /// Linear voxel index of (x, y, z).
    #[inline]
    pub fn index(&self, x: usize, y: usize, z: usize) -> usize {
        (z * self.dims[1] + y) * self.dims[0] + x
    }
    /// Value of channel `c` at (x, y, z) as f32.
    #[inline]
    pub fn get(&self, x: usize, y: usize, z: usize, c: usize) -> f32 {
        self.data.get_f32(self.index(x, y, z) * self.channels + c)
    }
    /// True when `other` lies on the same grid (dims, spacing, affine within 1e-4 mm).
    pub fn same_grid(&self, dims: [usize; 3], world_from_voxel: DMat4) -> bool {
        self.dims == dims
            && self
                .world_from_voxel
                .to_cols_array()
                .iter()
                .zip(world_from_voxel.to_cols_array())
                .all(|(a, b)| (a - b).abs() <= 1e-4 * (1.0 + a.abs()))
    }
}

/// How to read a headerless raw file: all of this must come from the user.
#[derive(Debug, Clone)]
pub struct RawParams {
    pub dims: [usize; 3],
    pub dtype: RawDtype,
    pub spacing_mm: [f32; 3],
    pub channels: usize,
    pub big_endian: bool,
    /// Bytes to skip before the voxels.
    pub header_bytes: u64,
}

/// Element types a raw file may hold (converted to a [`DType`] on load).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RawDtype {
    U8,
    I16,
    U16,
    I32,
    F32,
    F64,
}

impl std::str::FromStr for RawDtype {
    type Err = VolumeError;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s.to_ascii_lowercase().as_str() {
            "u8" | "uint8" | "uchar" => RawDtype::U8,
            "i16" | "int16" | "short" => RawDtype::I16,
            "u16" | "uint16" | "ushort" => RawDtype::U16,
            "i32" | "int32" | "int" => RawDtype::I32,
            "f32" | "float32" | "float" => RawDtype::F32,
            "f64" | "float64" | "double" => RawDtype::F64,
            other => return Err(VolumeError::UnsupportedDtype(other.to_string())),
        })
    }
}

/// Loads a volume, choosing the reader from the file name (.nii, .nii.gz,
/// .nrrd, .nhdr). Raw files need [`raw::read`] with explicit [`RawParams`].
pub fn load(path: &Path) -> Result<Volume> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    if name.ends_with(".nii")
        || name.ends_with(".nii.gz")
        || name.ends_with(".hdr")
        || name.ends_with(".hdr.gz")
    {
        nifti::read(path)
    } else if mgh::is_mgh_path(path) {
        mgh::read(path)
    } else if name.ends_with(".nrrd") || name.ends_with(".nhdr") {
        nrrd::read(path)
    } else if zarr::is_zarr_path(path) {
        // Full resolution, in memory (within the payload limit); larger
        // stores go through `classify --memory-limit` (bricks).
        zarr::open_level(path, 0)
    } else {
        Err(VolumeError::UnknownFormat {
            path: path.display().to_string(),
        })
    }
}

/// Writes `bytes` to `path` atomically: a uniquely named temporary file in
/// the same folder, flushed to disk and then renamed over the target (and the
/// folder synced), so a crash never leaves a half-written file where a good
/// one was, and concurrent saves never share a temporary file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    write_atomic_with(path, |f| f.write_all(bytes))
}

/// [`write_atomic`] for content produced by `fill`, which writes to the
/// temporary file (so large outputs need not be assembled in memory first).
pub fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&mut std::fs::File) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let mut tmp = temp_file_beside(path)?;
    fill(tmp.as_file_mut())?;
    if sync_writes() {
        tmp.as_file().sync_all()?;
    }
    tmp.persist(path).map_err(|e| e.error)?;
    sync_parent(path);
    Ok(())
}

static SYNC_WRITES: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Whether saves flush the file to disk before renaming it into place and
/// then flush the folder (the default: after a crash or power loss the
/// output is the old file or the complete new one). `classify --no-sync`
/// turns this off for its process: the rename stays atomic for other
/// processes, but after a power loss the new file may be empty. Measured:
/// fsync of a 67 MB certainty is ~20 % of a 256³ classify (BENCHMARKS.md,
/// "Batch output").
pub fn set_sync_writes(on: bool) {
    SYNC_WRITES.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// See [`set_sync_writes`].
pub fn sync_writes() -> bool {
    SYNC_WRITES.load(std::sync::atomic::Ordering::Relaxed)
}

/// A uniquely named temporary file in `path`'s folder (removed when dropped
/// unless persisted), with the permissions any other new file gets.
pub(crate) fn temp_file_beside(path: &Path) -> std::io::Result<tempfile::NamedTempFile> {
    let mut builder = tempfile::Builder::new();
    builder.prefix(".volpaint-").suffix(".tmp");
    // tempfile creates 0600 files; a saved volume, label or model file should
    // get the permissions any other new file gets (0666 less the umask), as
    // the user's other tools expect (shared lab folders).
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    builder.tempfile_in(parent_dir(path))
}

/// Makes a rename into `path`'s folder durable (best effort: not every
/// platform can open a directory).
pub(crate) fn sync_parent(path: &Path) {
    if !sync_writes() {
        return;
    }
    if let Ok(d) = std::fs::File::open(parent_dir(path)) {
        let _ = d.sync_all();
    }
}

fn parent_dir(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}
