//! Chunked volumes in Zarr stores on the filesystem (through the `zarrs`
//! crate): Zarr v3 arrays and OME-Zarr 0.5 multiscale groups (Zarr v2 /
//! OME-Zarr 0.4 stores that `zarrs` reads are accepted too).
//!
//! Axes: Zarr arrays are C-ordered, so a volume with x fastest is the array
//! `[z, y, x]`; leading singleton axes (OME `t`, `c`) are accepted on read.
//! Geometry: an OME dataset's `scale` and `translation` (z, y, x; converted
//! from the axes' units to mm, mm assumed when no unit is given) give an
//! axis-aligned `world_from_voxel`; stores written by volpaint also carry the
//! full affine per level under the group attribute `volpaint`, which wins
//! (oblique NIfTI geometry survives a round trip).
//!
//! Writing: every array's metadata is written atomically (temporary file +
//! rename) and only when it differs from what is there, so any number of
//! processes may create the same output array at once; chunks are whole
//! files, so processes writing disjoint chunks need no coordination.
//! Codecs: zstd (default), gzip or none.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use glam::{DMat4, DVec3};
use serde_json::{json, Value};
use zarrs::array::{Array, ArrayBuilder};
use zarrs::filesystem::FilesystemStore;

use super::chunks::{copy_region, ChunkData, ChunkGrid, ChunkSink, ChunkSource, SourceInfo};
use super::{DType, Result, Volume, VolumeError, VoxelData};

const FORMAT: &str = "Zarr";

fn bad(path: &Path, reason: impl Into<String>) -> VolumeError {
    VolumeError::Format {
        path: path.display().to_string(),
        format: FORMAT,
        reason: reason.into(),
    }
}

/// True when `path` looks like a Zarr store (a folder with `zarr.json`,
/// `.zarray` or `.zgroup`, or a name ending in `.zarr`).
pub fn is_zarr_path(path: &Path) -> bool {
    let named = path
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase())
        .is_some_and(|n| n.ends_with(".zarr") || n.ends_with(".zarr/"));
    named
        || ["zarr.json", ".zarray", ".zgroup"]
            .iter()
            .any(|f| path.join(f).is_file())
}

/// Compression of written chunks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    None,
    /// zstd at this level (1-22; 3 is zstd's default).
    Zstd(i32),
    /// gzip at this level (0-9).
    Gzip(u32),
}

impl Default for Compression {
    fn default() -> Self {
        Compression::Zstd(3)
    }
}

impl std::str::FromStr for Compression {
    type Err = VolumeError;
    fn from_str(s: &str) -> Result<Compression> {
        let lower = s.to_ascii_lowercase();
        let (name, level) = lower.split_once(':').unwrap_or((lower.as_str(), ""));
        let level_or = |d: i64| -> Result<i64> {
            if level.is_empty() {
                Ok(d)
            } else {
                level.parse().map_err(|_| {
                    VolumeError::Invalid(format!("compression level '{level}' is not a number"))
                })
            }
        };
        match name {
            "none" | "raw" => Ok(Compression::None),
            "zstd" => {
                let l = level_or(3)?;
                if !(1..=22).contains(&l) {
                    return Err(VolumeError::Invalid(format!(
                        "zstd level {l} (expected 1-22)"
                    )));
                }
                Ok(Compression::Zstd(l as i32))
            }
            "gzip" => {
                let l = level_or(5)?;
                if !(0..=9).contains(&l) {
                    return Err(VolumeError::Invalid(format!(
                        "gzip level {l} (expected 0-9)"
                    )));
                }
                Ok(Compression::Gzip(l as u32))
            }
            other => Err(VolumeError::Invalid(format!(
                "unknown compression '{other}' (expected zstd[:level], gzip[:level] or none)"
            ))),
        }
    }
}

/// One level of a volume stored in a Zarr store, read chunk by chunk.
pub struct ZarrVolume {
    path: PathBuf,
    array: Array<FilesystemStore>,
    info: SourceInfo,
    /// Chunk edge per axis (x, y, z).
    chunk: [usize; 3],
    /// Leading singleton axes before (z, y, x).
    lead: usize,
}

impl std::fmt::Debug for ZarrVolume {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZarrVolume")
            .field("path", &self.path)
            .field("info", &self.info)
            .field("chunk", &self.chunk)
            .finish_non_exhaustive()
    }
}

fn read_json(path: &Path) -> Result<Option<Value>> {
    match std::fs::read(path) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| bad(path, format!("invalid JSON: {e}"))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(VolumeError::Io {
            path: path.display().to_string(),
            source: e,
        }),
    }
}

/// Where an array lives in a store and its geometry from the metadata.
struct Located {
    array_path: String,
    /// OME scale and translation (z, y, x, in mm), when given.
    scale_mm: Option<[f64; 3]>,
    translation_mm: [f64; 3],
    /// The volpaint affine for this level, when the store has one.
    affine: Option<DMat4>,
    levels: usize,
}

fn unit_to_mm(unit: Option<&str>) -> f64 {
    match unit.unwrap_or("millimeter") {
        "meter" => 1e3,
        "centimeter" => 10.0,
        "micrometer" => 1e-3,
        "nanometer" => 1e-6,
        "angstrom" => 1e-7,
        _ => 1.0,
    }
}

/// Finds array `level` in the store at `path`.
fn locate(path: &Path, level: usize) -> Result<Located> {
    if !path.is_dir() {
        return Err(bad(path, "no such folder (a Zarr store is a folder)"));
    }
    let (attrs, node) = if let Some(v3) = read_json(&path.join("zarr.json"))? {
        let node = v3
            .get("node_type")
            .and_then(Value::as_str)
            .unwrap_or_default()
            .to_string();
        (v3.get("attributes").cloned().unwrap_or(Value::Null), node)
    } else if path.join(".zarray").is_file() {
        let attrs = read_json(&path.join(".zattrs"))?.unwrap_or(Value::Null);
        (attrs, "array".to_string())
    } else if path.join(".zgroup").is_file() {
        let attrs = read_json(&path.join(".zattrs"))?.unwrap_or(Value::Null);
        (attrs, "group".to_string())
    } else {
        return Err(bad(
            path,
            "not a Zarr store: no zarr.json, .zarray or .zgroup in this folder",
        ));
    };
    let volpaint_affine = |k: usize| -> Option<DMat4> {
        let list = attrs.get("volpaint")?.get("world_from_voxel")?.as_array()?;
        let cols: Vec<f64> = list
            .get(k)?
            .as_array()?
            .iter()
            .filter_map(Value::as_f64)
            .collect();
        let cols: [f64; 16] = cols.try_into().ok()?;
        Some(DMat4::from_cols_array(&cols))
    };
    if node == "array" {
        if level > 0 {
            return Err(bad(
                path,
                format!("a single array has one level (0), not level {level}"),
            ));
        }
        return Ok(Located {
            array_path: "/".into(),
            scale_mm: None,
            translation_mm: [0.0; 3],
            affine: volpaint_affine(0),
            levels: 1,
        });
    }
    if node != "group" {
        return Err(bad(path, format!("zarr.json has node_type '{node}'")));
    }
    let ms = attrs
        .get("ome")
        .and_then(|o| o.get("multiscales"))
        .or_else(|| attrs.get("multiscales"))
        .and_then(|m| m.get(0))
        .ok_or_else(|| {
            bad(
                path,
                "a group without OME-Zarr multiscales metadata: open one of its arrays (e.g. store.zarr/0) instead",
            )
        })?;
    let datasets = ms
        .get("datasets")
        .and_then(Value::as_array)
        .filter(|d| !d.is_empty())
        .ok_or_else(|| bad(path, "multiscales without datasets"))?;
    let ds = datasets.get(level).ok_or_else(|| {
        bad(
            path,
            format!(
                "the pyramid has {} level(s) (0..{}), not level {level}",
                datasets.len(),
                datasets.len() - 1
            ),
        )
    })?;
    let ds_path = ds
        .get("path")
        .and_then(Value::as_str)
        .ok_or_else(|| bad(path, format!("dataset {level} has no path")))?;
    // Spatial axes are the last three; their units scale to mm.
    let axes: Vec<&Value> = ms
        .get("axes")
        .and_then(Value::as_array)
        .map(|a| a.iter().collect())
        .unwrap_or_default();
    let unit = |i: usize| -> f64 {
        axes.len()
            .checked_sub(3 - i)
            .and_then(|k| axes.get(k))
            .and_then(|a| a.get("unit"))
            .and_then(Value::as_str)
            .map_or(1.0, |u| unit_to_mm(Some(u)))
    };
    let mut scale_mm = None;
    let mut translation_mm = [0.0; 3];
    for t in ds
        .get("coordinateTransformations")
        .and_then(Value::as_array)
        .into_iter()
        .flatten()
    {
        let last3 = |key: &str| -> Option<[f64; 3]> {
            let v: Vec<f64> = t
                .get(key)?
                .as_array()?
                .iter()
                .filter_map(Value::as_f64)
                .collect();
            (v.len() >= 3).then(|| {
                let n = v.len();
                [v[n - 3] * unit(0), v[n - 2] * unit(1), v[n - 1] * unit(2)]
            })
        };
        match t.get("type").and_then(Value::as_str) {
            Some("scale") => scale_mm = last3("scale"),
            Some("translation") => translation_mm = last3("translation").unwrap_or([0.0; 3]),
            _ => {}
        }
    }
    Ok(Located {
        array_path: format!("/{}", ds_path.trim_matches('/')),
        scale_mm,
        translation_mm,
        affine: volpaint_affine(level),
        levels: datasets.len(),
    })
}

fn dtype_of(dt: &zarrs::array::DataType) -> Option<DType> {
    use zarrs::array::data_type as t;
    if *dt == t::uint8() {
        Some(DType::U8)
    } else if *dt == t::uint16() {
        Some(DType::U16)
    } else if *dt == t::int16() {
        Some(DType::I16)
    } else if *dt == t::float32() {
        Some(DType::F32)
    } else {
        None
    }
}

impl ZarrVolume {
    /// Level 0 of the store at `path` (an array, or an OME-Zarr group).
    pub fn open(path: &Path) -> Result<ZarrVolume> {
        ZarrVolume::open_level(path, 0)
    }

    /// Level `level` of an OME-Zarr pyramid (0 = full resolution).
    pub fn open_level(path: &Path, level: usize) -> Result<ZarrVolume> {
        let loc = locate(path, level)?;
        let store = FilesystemStore::new(path).map_err(|e| bad(path, e.to_string()))?;
        let array = Array::open(Arc::new(store), &loc.array_path)
            .map_err(|e| bad(path, format!("array {}: {e}", loc.array_path)))?;
        let shape = array.shape().to_vec();
        let n = shape.len();
        if n < 3 || shape[..n - 3].iter().any(|&d| d != 1) {
            return Err(VolumeError::BadDims {
                dims: shape.iter().map(|&d| d as i64).collect(),
                reason: format!(
                    "{}: volpaint reads 3-D scalar arrays (z, y, x), optionally after singleton t/c axes; this array has shape {shape:?}",
                    path.display()
                ),
            });
        }
        let lead = n - 3;
        let dims = [shape[n - 1], shape[n - 2], shape[n - 3]].map(|d| d as usize);
        super::checked_len_with_limit(dims, 1, DType::U8, u64::MAX)?;
        let dtype = dtype_of(array.data_type()).ok_or_else(|| {
            VolumeError::UnsupportedDtype(format!(
                "{}: Zarr data type {} (volpaint reads uint8, uint16, int16 and float32)",
                path.display(),
                array.data_type()
            ))
        })?;
        let zero = vec![0u64; n];
        let cs = array
            .chunk_shape(&zero)
            .map_err(|e| bad(path, format!("chunk grid: {e}")))?;
        let chunk = [cs[n - 1].get(), cs[n - 2].get(), cs[n - 3].get()].map(|c| c as usize);
        // Only regular grids: every chunk must have the first chunk's shape.
        let grid = ChunkGrid::new(dims, chunk).map_err(|e| bad(path, e.to_string()))?;
        let expect: Vec<u64> = (0..lead)
            .map(|_| 1)
            .chain([grid.counts[2], grid.counts[1], grid.counts[0]].map(|c| c as u64))
            .collect();
        if array.chunk_grid_shape() != expect.as_slice() || cs[..lead].iter().any(|c| c.get() != 1)
        {
            return Err(bad(
                path,
                format!(
                    "chunk grid mismatch: volpaint needs a regular chunk grid ({:?} chunks of {:?} voxels expected, the array has {:?})",
                    expect,
                    cs.iter().map(|c| c.get()).collect::<Vec<_>>(),
                    array.chunk_grid_shape()
                ),
            ));
        }
        let world_from_voxel = match (loc.affine, loc.scale_mm) {
            (Some(a), _) => a,
            (None, Some([sz, sy, sx])) => {
                let [tz, ty, tx] = loc.translation_mm;
                DMat4::from_translation(DVec3::new(tx, ty, tz))
                    * DMat4::from_scale(DVec3::new(sx, sy, sz))
            }
            (None, None) => DMat4::IDENTITY,
        };
        let spacing_mm = [0, 1, 2].map(|a| world_from_voxel.col(a).truncate().length() as f32);
        super::check_spacing(spacing_mm.map(|s| s as f64))?;
        let det = world_from_voxel.determinant();
        if !det.is_finite() || det.abs() < 1e-12 {
            return Err(VolumeError::BadAffine(format!(
                "{}: determinant {det} (singular)",
                path.display()
            )));
        }
        Ok(ZarrVolume {
            path: path.to_path_buf(),
            array,
            info: SourceInfo {
                dims,
                spacing_mm,
                world_from_voxel,
                channels: 1,
                dtype,
            },
            chunk,
            lead,
        })
        .inspect(|_| {
            tracing::debug!("opened {} level {level} of {}", path.display(), loc.levels);
        })
    }

    /// Number of levels of the store's pyramid (1 for a plain array).
    pub fn level_count(path: &Path) -> Result<usize> {
        Ok(locate(path, 0)?.levels)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn dims(&self) -> [usize; 3] {
        self.info.dims
    }

    /// Reads the whole level into memory.
    pub fn load(&self) -> Result<Volume> {
        self.load_observed(&mut |_, _| true)?
            .ok_or_else(|| VolumeError::Invalid("the read was cancelled".into()))
    }

    /// [`ZarrVolume::load`] one slab of chunk rows along z at a time,
    /// calling `on_slab(slabs_done, slabs_total)` after each (a progress
    /// bar); it returning false stops the read (Ok(None): cancelled).
    pub fn load_observed(
        &self,
        on_slab: &mut dyn FnMut(usize, usize) -> bool,
    ) -> Result<Option<Volume>> {
        let dims = self.info.dims;
        super::checked_len(dims, 1, self.info.dtype)?;
        // Whole chunk rows per slab: each chunk is decoded once.
        let depth = self.chunk[2].clamp(1, dims[2]);
        let slabs = dims[2].div_ceil(depth);
        let mut data: Option<VoxelData> = None;
        for i in 0..slabs {
            let z0 = i * depth;
            let slab = self.read_region([0, 0, z0], [dims[0], dims[1], depth.min(dims[2] - z0)])?;
            // x fastest, z slowest: z slabs are contiguous runs.
            data = Some(match (data, slab) {
                (None, mut s) => {
                    // One allocation for the whole level.
                    let total = dims.iter().product::<usize>();
                    let more = total.saturating_sub(s.len());
                    match &mut s {
                        VoxelData::U8(v) => v.reserve_exact(more),
                        VoxelData::U16(v) => v.reserve_exact(more),
                        VoxelData::I16(v) => v.reserve_exact(more),
                        VoxelData::F32(v) => v.reserve_exact(more),
                    }
                    s
                }
                (Some(VoxelData::U8(mut a)), VoxelData::U8(b)) => {
                    a.extend(b);
                    VoxelData::U8(a)
                }
                (Some(VoxelData::U16(mut a)), VoxelData::U16(b)) => {
                    a.extend(b);
                    VoxelData::U16(a)
                }
                (Some(VoxelData::I16(mut a)), VoxelData::I16(b)) => {
                    a.extend(b);
                    VoxelData::I16(a)
                }
                (Some(VoxelData::F32(mut a)), VoxelData::F32(b)) => {
                    a.extend(b);
                    VoxelData::F32(a)
                }
                _ => {
                    return Err(VolumeError::Invalid(
                        "Zarr slabs of different data types".into(),
                    ))
                }
            });
            if !on_slab(i + 1, slabs) {
                return Ok(None);
            }
        }
        let data = data.ok_or_else(|| VolumeError::Invalid("empty Zarr array".into()))?;
        Volume::new(
            dims,
            self.info.spacing_mm,
            self.info.world_from_voxel,
            1,
            data,
        )
        .map(Some)
    }

    /// The `size` box at `origin` (x, y, z), x fastest.
    pub fn read_region(&self, origin: [usize; 3], size: [usize; 3]) -> Result<VoxelData> {
        let d = self.info.dims;
        if (0..3).any(|a| size[a] == 0 || origin[a] + size[a] > d[a]) {
            return Err(VolumeError::Invalid(format!(
                "region of {size:?} voxels at {origin:?} is outside the {d:?} volume"
            )));
        }
        let mut subset: Vec<std::ops::Range<u64>> = (0..self.lead).map(|_| 0..1).collect();
        for a in [2, 1, 0] {
            subset.push(origin[a] as u64..(origin[a] + size[a]) as u64);
        }
        let err = |e: zarrs::array::ArrayError| bad(&self.path, e.to_string());
        Ok(match self.info.dtype {
            DType::U8 => VoxelData::U8(self.array.retrieve_array_subset(&subset).map_err(err)?),
            DType::U16 => VoxelData::U16(self.array.retrieve_array_subset(&subset).map_err(err)?),
            DType::I16 => VoxelData::I16(self.array.retrieve_array_subset(&subset).map_err(err)?),
            DType::F32 => VoxelData::F32(self.array.retrieve_array_subset(&subset).map_err(err)?),
        })
    }

    fn chunk_index(&self, c: [usize; 3]) -> Vec<u64> {
        let mut idx = vec![0u64; self.lead];
        idx.extend([c[2], c[1], c[0]].map(|v| v as u64));
        idx
    }
}

impl ChunkSource for ZarrVolume {
    fn info(&self) -> SourceInfo {
        self.info
    }
    fn chunk_shape(&self) -> [usize; 3] {
        self.chunk
    }
    fn read_chunk(&self, c: [usize; 3]) -> Result<ChunkData> {
        let idx = self.chunk_index(c);
        let err = |e: zarrs::array::ArrayError| bad(&self.path, format!("chunk {c:?}: {e}"));
        let data = match self.info.dtype {
            DType::U8 => VoxelData::U8(self.array.retrieve_chunk(&idx).map_err(err)?),
            DType::U16 => VoxelData::U16(self.array.retrieve_chunk(&idx).map_err(err)?),
            DType::I16 => VoxelData::I16(self.array.retrieve_chunk(&idx).map_err(err)?),
            DType::F32 => VoxelData::F32(self.array.retrieve_chunk(&idx).map_err(err)?),
        };
        Ok(ChunkData {
            dims: self.chunk,
            data,
        })
    }
}

/// Loads level `level` of a Zarr store as an in-memory volume (the viewer
/// opens a coarse level of a pyramid this way).
pub fn open_level(path: &Path, level: usize) -> Result<Volume> {
    ZarrVolume::open_level(path, level)?.load()
}

/// Voxels the viewer holds in memory at most when it picks a pyramid level
/// by itself (256³: slicing, live training and the 3-D view stay interactive).
pub const VIEW_MAX_VOXELS: usize = 256 * 256 * 256;

/// The finest level of the store at `path` with at most `max_voxels`
/// voxels (the coarsest one when none is that small): where the viewer
/// paints on a large volume; the trained model is then applied at full
/// resolution through the bricked path (`volpaint classify --memory-limit`).
pub fn viewing_level(path: &Path, max_voxels: usize) -> Result<usize> {
    let levels = ZarrVolume::level_count(path)?;
    for level in 0..levels {
        let dims = ZarrVolume::open_level(path, level)?.dims();
        if dims.iter().product::<usize>() <= max_voxels {
            return Ok(level);
        }
    }
    Ok(levels.saturating_sub(1))
}

/// Description of one array to create.
#[derive(Debug, Clone)]
pub struct ArraySpec {
    /// x, y, z.
    pub dims: [usize; 3],
    /// x, y, z.
    pub chunk: [usize; 3],
    pub dtype: DType,
    /// Some(n): a leading channel axis of n (e.g. one per material).
    pub channels: Option<usize>,
    pub compression: Compression,
}

fn zarr_dtype(d: DType) -> zarrs::array::DataType {
    use zarrs::array::data_type as t;
    match d {
        DType::U8 => t::uint8(),
        DType::U16 => t::uint16(),
        DType::I16 => t::int16(),
        DType::F32 => t::float32(),
    }
}

/// Writes `bytes` to `path` unless it already holds exactly them
/// (atomically, so concurrent creators of the same metadata are safe).
fn write_if_changed(path: &Path, bytes: &[u8]) -> Result<()> {
    if std::fs::read(path).ok().as_deref() == Some(bytes) {
        return Ok(());
    }
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| VolumeError::Io {
            path: dir.display().to_string(),
            source: e,
        })?;
    }
    super::write_atomic(path, bytes).map_err(|e| VolumeError::Io {
        path: path.display().to_string(),
        source: e,
    })
}

/// Creates (or reuses, when identical) the array `name` of the store at
/// `store`. With `must_match`, an existing array with other metadata is an
/// error instead of being replaced.
pub fn create_array(
    store: &Path,
    name: &str,
    spec: &ArraySpec,
    must_match: bool,
) -> Result<Array<FilesystemStore>> {
    let [nx, ny, nz] = spec.dims.map(|d| d as u64);
    let [cx, cy, cz] = spec.chunk.map(|c| c.max(1) as u64);
    let (shape, chunks, names) = match spec.channels {
        Some(c) => (
            vec![c as u64, nz, ny, nx],
            vec![1, cz, cy, cx],
            vec!["c", "z", "y", "x"],
        ),
        None => (vec![nz, ny, nx], vec![cz, cy, cx], vec!["z", "y", "x"]),
    };
    std::fs::create_dir_all(store).map_err(|e| VolumeError::Io {
        path: store.display().to_string(),
        source: e,
    })?;
    let fs = FilesystemStore::new(store).map_err(|e| bad(store, e.to_string()))?;
    let fill: zarrs::array::FillValue = match spec.dtype {
        DType::U8 => 0u8.into(),
        DType::U16 => 0u16.into(),
        DType::I16 => 0i16.into(),
        DType::F32 => 0f32.into(),
    };
    let mut builder = ArrayBuilder::new(shape, chunks, zarr_dtype(spec.dtype), fill);
    builder.dimension_names(Some(names));
    match spec.compression {
        Compression::None => {}
        Compression::Zstd(level) => {
            builder.bytes_to_bytes_codecs(vec![Arc::new(zarrs::array::codec::ZstdCodec::new(
                level, false,
            ))]);
        }
        Compression::Gzip(level) => {
            let codec = zarrs::array::codec::GzipCodec::new(level)
                .map_err(|e| VolumeError::Invalid(e.to_string()))?;
            builder.bytes_to_bytes_codecs(vec![Arc::new(codec)]);
        }
    }
    let path = format!("/{}", name.trim_matches('/'));
    let array = builder
        .build(Arc::new(fs), &path)
        .map_err(|e| bad(store, format!("cannot create array {path}: {e}")))?;
    let meta = serde_json::to_vec_pretty(array.metadata())
        .map_err(|e| VolumeError::Invalid(e.to_string()))?;
    let meta_path = store.join(name.trim_matches('/')).join("zarr.json");
    if must_match {
        if let Some(existing) = std::fs::read(&meta_path).ok().filter(|e| *e != meta) {
            let shown = String::from_utf8_lossy(&existing);
            return Err(bad(
                store,
                format!(
                    "the output array {path} exists with other metadata (shape, chunks, type or codecs differ: were the parts started with other options or another volume?); remove {} first. Existing: {}",
                    store.display(),
                    shown.chars().take(300).collect::<String>()
                ),
            ));
        }
    }
    write_if_changed(&meta_path, &meta)?;
    Ok(array)
}

/// Geometry of one level of a written pyramid.
#[derive(Debug, Clone, Copy)]
pub struct LevelGeometry {
    pub world_from_voxel: DMat4,
}

/// Writes the group metadata of an OME-Zarr 0.5 multiscale image with the
/// given levels (arrays "0", "1", ...), axes z, y, x (and a leading channel
/// axis `c` when `channel_names` is given) in millimetres.
pub fn write_group_metadata(
    store: &Path,
    name: &str,
    levels: &[LevelGeometry],
    channel_names: Option<&[String]>,
    certainty_max: Option<f64>,
) -> Result<()> {
    let with_c = |v: [f64; 3], c: f64| -> Vec<f64> {
        let mut out = Vec::new();
        if channel_names.is_some() {
            out.push(c);
        }
        out.extend(v);
        out
    };
    let datasets: Vec<Value> = levels
        .iter()
        .enumerate()
        .map(|(k, l)| {
            let m = l.world_from_voxel;
            let s = [2, 1, 0].map(|a| m.col(a).truncate().length());
            let t = [m.w_axis.z, m.w_axis.y, m.w_axis.x];
            json!({
                "path": k.to_string(),
                "coordinateTransformations": [
                    {"type": "scale", "scale": with_c(s, 1.0)},
                    {"type": "translation", "translation": with_c(t, 0.0)}
                ]
            })
        })
        .collect();
    let mut axes = Vec::new();
    if channel_names.is_some() {
        axes.push(json!({"name": "c", "type": "channel"}));
    }
    for a in ["z", "y", "x"] {
        axes.push(json!({"name": a, "type": "space", "unit": "millimeter"}));
    }
    let mut volpaint = json!({
        "world_from_voxel": levels.iter().map(|l| l.world_from_voxel.to_cols_array().to_vec()).collect::<Vec<_>>(),
    });
    if let Some(names) = channel_names {
        volpaint["channels"] = json!(names);
    }
    if let Some(max) = certainty_max {
        volpaint["certainty_max"] = json!(max);
    }
    let group = json!({
        "zarr_format": 3,
        "node_type": "group",
        "attributes": {
            "ome": {
                "version": "0.5",
                "multiscales": [{
                    "name": name,
                    "axes": axes,
                    "datasets": datasets,
                    "type": "mean 2x2x2",
                }]
            },
            "volpaint": volpaint,
        }
    });
    let bytes =
        serde_json::to_vec_pretty(&group).map_err(|e| VolumeError::Invalid(e.to_string()))?;
    write_if_changed(&store.join("zarr.json"), &bytes)
}

/// Whether `size` of chunk `c` is the whole chunk (else it must be padded
/// to the chunk shape for `store_chunk`).
fn pad_chunk<T: Copy + Default>(src: &[T], size: [usize; 3], chunk: [usize; 3]) -> Vec<T> {
    if size == chunk {
        return src.to_vec();
    }
    let mut out = vec![T::default(); chunk.iter().product()];
    for z in 0..size[2] {
        for y in 0..size[1] {
            let s = (z * size[1] + y) * size[0];
            let d = (z * chunk[1] + y) * chunk[0];
            out[d..d + size[0]].copy_from_slice(&src[s..s + size[0]]);
        }
    }
    out
}

/// A certainty output: an array `[z, y, x]` (one material) or
/// `[c, z, y, x]` (one channel per material) in an OME-Zarr group; f32, or
/// quantised to u16 / u8 (certainty × 65535 or × 255, rounded: a quarter or
/// half of the bytes, error ≤ 0.5 / 65535 or 0.5 / 255; the group attribute
/// `volpaint.certainty_max` holds the divisor).
pub struct ZarrCertaintySink {
    store: PathBuf,
    array: Array<FilesystemStore>,
    grid: ChunkGrid,
    materials: usize,
    dtype: DType,
}

impl ZarrCertaintySink {
    /// Creates the output (idempotently: parts of one `--block` run all call
    /// this with the same arguments).
    pub fn create(
        store: &Path,
        info: &SourceInfo,
        chunk: [usize; 3],
        material_names: &[String],
        compression: Compression,
        dtype: DType,
    ) -> Result<ZarrCertaintySink> {
        if dtype == DType::I16 {
            return Err(VolumeError::UnsupportedDtype(
                "certainty is stored as f32, u16 or u8".into(),
            ));
        }
        let materials = material_names.len();
        let spec = ArraySpec {
            dims: info.dims,
            chunk,
            dtype,
            channels: (materials > 1).then_some(materials),
            compression,
        };
        let array = create_array(store, "0", &spec, true)?;
        write_group_metadata(
            store,
            "certainty",
            &[LevelGeometry {
                world_from_voxel: info.world_from_voxel,
            }],
            (materials > 1).then_some(material_names),
            certainty_max(dtype),
        )?;
        Ok(ZarrCertaintySink {
            store: store.to_path_buf(),
            array,
            grid: ChunkGrid::new(info.dims, chunk)
                .map_err(|e| VolumeError::Invalid(e.to_string()))?,
            materials,
            dtype,
        })
    }
}

/// The stored value of certainty 1 for a quantised certainty type.
fn certainty_max(dtype: DType) -> Option<f64> {
    match dtype {
        DType::U16 => Some(65535.0),
        DType::U8 => Some(255.0),
        DType::I16 | DType::F32 => None,
    }
}

impl ChunkSink for ZarrCertaintySink {
    fn write_chunk(&self, c: [usize; 3], materials: &[&[f32]]) -> Result<()> {
        let size = self.grid.bounded(c);
        for (m, values) in materials.iter().enumerate() {
            let mut idx: Vec<u64> = Vec::with_capacity(4);
            if self.materials > 1 {
                idx.push(m as u64);
            }
            idx.extend([c[2], c[1], c[0]].map(|v| v as u64));
            let quantise = |max: f32| {
                values
                    .iter()
                    .map(move |v| (v.clamp(0.0, 1.0) * max).round())
            };
            let stored = match self.dtype {
                DType::U16 => {
                    let q: Vec<u16> = quantise(65535.0).map(|v| v as u16).collect();
                    self.array
                        .store_chunk(&idx, pad_chunk(&q, size, self.grid.chunk).as_slice())
                }
                DType::U8 => {
                    let q: Vec<u8> = quantise(255.0).map(|v| v as u8).collect();
                    self.array
                        .store_chunk(&idx, pad_chunk(&q, size, self.grid.chunk).as_slice())
                }
                DType::F32 | DType::I16 => self
                    .array
                    .store_chunk(&idx, pad_chunk(values, size, self.grid.chunk).as_slice()),
            };
            stored.map_err(|e| {
                VolumeError::Output(format!("{}: chunk {c:?}: {e}", self.store.display()))
            })?;
        }
        Ok(())
    }
}

/// Writes chunks of one scalar array from a generator `fill(origin, size)`
/// returning the `size` box at `origin` (x fastest), in parallel and without
/// holding more than a few chunks.
pub fn write_chunks_with(
    array: &Array<FilesystemStore>,
    grid: &ChunkGrid,
    dtype: DType,
    fill: &(dyn Fn([usize; 3], [usize; 3]) -> Result<VoxelData> + Sync),
    show_progress: bool,
) -> Result<()> {
    use rayon::prelude::*;
    let bar = crate::progress::bar(grid.len() as u64, "write chunks", show_progress);
    let result = (0..grid.len())
        .into_par_iter()
        .try_for_each(|l| -> Result<()> {
            let c = grid.unravel(l);
            let size = grid.bounded(c);
            let data = fill(grid.origin(c), size)?;
            if data.dtype() != dtype {
                return Err(VolumeError::Invalid(
                    "generator returned another voxel type".into(),
                ));
            }
            let idx = [c[2], c[1], c[0]].map(|v| v as u64);
            let err =
                |e: zarrs::array::ArrayError| VolumeError::Invalid(format!("chunk {c:?}: {e}"));
            match &data {
                VoxelData::U8(v) => {
                    array.store_chunk(&idx, pad_chunk(v, size, grid.chunk).as_slice())
                }
                VoxelData::U16(v) => {
                    array.store_chunk(&idx, pad_chunk(v, size, grid.chunk).as_slice())
                }
                VoxelData::I16(v) => {
                    array.store_chunk(&idx, pad_chunk(v, size, grid.chunk).as_slice())
                }
                VoxelData::F32(v) => {
                    array.store_chunk(&idx, pad_chunk(v, size, grid.chunk).as_slice())
                }
            }
            .map_err(err)?;
            bar.inc(1);
            Ok(())
        });
    bar.finish_and_clear();
    result
}

/// Options for [`write_pyramid`].
#[derive(Debug, Clone, Copy)]
pub struct PyramidOptions {
    /// x, y, z chunk edge of every level.
    pub chunk: [usize; 3],
    pub compression: Compression,
    /// Most levels to write (level 0 included); fewer when a level fits in
    /// one chunk.
    pub max_levels: usize,
    pub show_progress: bool,
}

/// Geometry of level k of a 2x pyramid: voxel i of level k averages level-0
/// voxels 2^k i .. 2^k i + 2^k - 1, so its centre is at 2^k i + (2^k - 1) / 2.
pub fn level_affine(level0: DMat4, k: usize) -> DMat4 {
    let f = (1u64 << k) as f64;
    let shift = (f - 1.0) / 2.0;
    level0 * DMat4::from_translation(DVec3::splat(shift)) * DMat4::from_scale(DVec3::splat(f))
}

/// Dims of level k (each level halves, rounding up).
pub fn level_dims(dims: [usize; 3], k: usize) -> [usize; 3] {
    dims.map(|d| {
        let mut d = d;
        for _ in 0..k {
            d = d.div_ceil(2);
        }
        d
    })
}

/// Writes a multiscale OME-Zarr pyramid of `source` at `out`: level 0 is a
/// chunked copy, each further level the 2x2x2 mean of the previous one (of
/// the voxels that exist at odd edges; integers rounded half up), until a
/// level fits in one chunk or `max_levels` are written. Streams: memory is
/// a few chunks per thread. Returns the number of levels.
pub fn write_pyramid(
    source: &dyn ChunkSource,
    out: &Path,
    name: &str,
    options: &PyramidOptions,
) -> Result<usize> {
    let info = source.info();
    if info.channels != 1 {
        return Err(VolumeError::Invalid(
            "Zarr pyramids hold scalar volumes; this volume has 3 channels (RGB)".into(),
        ));
    }
    let chunk = options.chunk;
    let mut levels = vec![info.dims];
    while levels.len() < options.max_levels.max(1) {
        let last = *levels.last().expect("level 0");
        if (0..3).all(|a| last[a] <= chunk[a]) || last.iter().all(|&d| d == 1) {
            break;
        }
        levels.push(level_dims(info.dims, levels.len()));
    }
    let geometry: Vec<LevelGeometry> = (0..levels.len())
        .map(|k| LevelGeometry {
            world_from_voxel: level_affine(info.world_from_voxel, k),
        })
        .collect();
    let spec = |dims| ArraySpec {
        dims,
        chunk,
        dtype: info.dtype,
        channels: None,
        compression: options.compression,
    };
    // Level 0: copy the source chunk by chunk (any source chunking).
    let a0 = create_array(out, "0", &spec(info.dims), false)?;
    let grid0 =
        ChunkGrid::new(info.dims, chunk).map_err(|e| VolumeError::Invalid(e.to_string()))?;
    let src_grid = ChunkGrid::new(info.dims, source.chunk_shape())
        .map_err(|e| VolumeError::Invalid(e.to_string()))?;
    let copy = |origin: [usize; 3], size: [usize; 3]| -> Result<VoxelData> {
        let mut out = super::chunks::empty_of(info.dtype, size, 1);
        let lo = [0, 1, 2].map(|a| origin[a] / src_grid.chunk[a]);
        let hi = [0, 1, 2].map(|a| (origin[a] + size[a] - 1) / src_grid.chunk[a]);
        for cz in lo[2]..=hi[2] {
            for cy in lo[1]..=hi[1] {
                for cx in lo[0]..=hi[0] {
                    let c = [cx, cy, cz];
                    let d = source
                        .read_chunk(c)
                        .map_err(|e| VolumeError::Invalid(e.to_string()))?;
                    let co = src_grid.origin(c);
                    let cb = src_grid.bounded(c);
                    let s = [0, 1, 2].map(|a| co[a].max(origin[a]));
                    let e = [0, 1, 2].map(|a| (co[a] + cb[a]).min(origin[a] + size[a]));
                    copy_region(
                        &d.data,
                        d.dims,
                        [0, 1, 2].map(|a| s[a] - co[a]),
                        &mut out,
                        size,
                        [0, 1, 2].map(|a| s[a] - origin[a]),
                        [0, 1, 2].map(|a| e[a] - s[a]),
                        1,
                    );
                }
            }
        }
        Ok(out)
    };
    write_chunks_with(&a0, &grid0, info.dtype, &copy, options.show_progress)?;
    // Group metadata after level 0 so a reader can open level 0 early.
    write_group_metadata(out, name, &geometry[..1], None, None)?;
    for k in 1..levels.len() {
        write_group_metadata(out, name, &geometry[..k], None, None)?;
        let prev = ZarrVolume::open_level(out, k - 1)?;
        let pd = levels[k - 1];
        let ak = create_array(out, &k.to_string(), &spec(levels[k]), false)?;
        let grid =
            ChunkGrid::new(levels[k], chunk).map_err(|e| VolumeError::Invalid(e.to_string()))?;
        let down = |origin: [usize; 3], size: [usize; 3]| -> Result<VoxelData> {
            let so = origin.map(|o| 2 * o);
            let ss = [0, 1, 2].map(|a| (2 * size[a]).min(pd[a] - so[a]));
            let src = prev.read_region(so, ss)?;
            Ok(downsample(&src, ss, size))
        };
        write_chunks_with(&ak, &grid, info.dtype, &down, options.show_progress)?;
    }
    write_group_metadata(out, name, &geometry, None, None)?;
    Ok(levels.len())
}

/// 2x2x2 mean of `src` (dims `sd`) into `size` voxels, over the source
/// voxels that exist (odd edges average fewer); integers round half up.
fn downsample(src: &VoxelData, sd: [usize; 3], size: [usize; 3]) -> VoxelData {
    fn go<T: Copy>(
        s: &[T],
        sd: [usize; 3],
        size: [usize; 3],
        to: impl Fn(T) -> f64,
        from: impl Fn(f64, usize) -> T,
    ) -> Vec<T> {
        let mut out = Vec::with_capacity(size.iter().product());
        for z in 0..size[2] {
            for y in 0..size[1] {
                for x in 0..size[0] {
                    let (mut sum, mut n) = (0.0f64, 0usize);
                    for dz in 0..2 {
                        for dy in 0..2 {
                            for dx in 0..2 {
                                let (xx, yy, zz) = (2 * x + dx, 2 * y + dy, 2 * z + dz);
                                if xx < sd[0] && yy < sd[1] && zz < sd[2] {
                                    sum += to(s[(zz * sd[1] + yy) * sd[0] + xx]);
                                    n += 1;
                                }
                            }
                        }
                    }
                    out.push(from(sum, n));
                }
            }
        }
        out
    }
    let round = |sum: f64, n: usize| (sum / n as f64 + 0.5).floor();
    match src {
        VoxelData::U8(v) => VoxelData::U8(go(v, sd, size, f64::from, |s, n| round(s, n) as u8)),
        VoxelData::U16(v) => VoxelData::U16(go(v, sd, size, f64::from, |s, n| round(s, n) as u16)),
        VoxelData::I16(v) => VoxelData::I16(go(v, sd, size, f64::from, |s, n| round(s, n) as i16)),
        VoxelData::F32(v) => {
            VoxelData::F32(go(v, sd, size, f64::from, |s, n| (s / n as f64) as f32))
        }
    }
}

/// Writes `volume` as a one-level OME-Zarr store (scalar volumes).
pub fn write_volume(
    path: &Path,
    volume: &Volume,
    chunk: [usize; 3],
    compression: Compression,
) -> Result<()> {
    let source = super::chunks::VolumeChunks { volume, chunk };
    write_pyramid(
        &source,
        path,
        "volume",
        &PyramidOptions {
            chunk,
            compression,
            max_levels: 1,
            show_progress: false,
        },
    )
    .map(|_| ())
}
