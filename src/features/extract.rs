//! CPU feature extraction: the scalar reference ([`FeatureSpec::extract_voxel`])
//! and the batched structure-of-arrays path over a pre-normalised copy of the
//! volume ([`NormalisedVolume`]) used to classify whole volumes. Both run
//! the same f32 operations in the same order, so they agree bit for bit.

use std::sync::Arc;

use glam::DMat4;
use rayon::prelude::*;

use super::{ChannelNorm, FeatureError, FeatureSpec, Inputs, Layout, PositionMode, LUMINANCE};
use crate::volume::{Volume, VoxelData};

/// Rows per chunk that the `par_apply` callers should use by default.
/// Measured on 256³ u8 with 2 threads (tests/features.rs, best of 3): 1 to
/// 64 rows per chunk are within noise (23–28 ms with a summing consumer),
/// 256 rows (an 11 MiB feature buffer, far beyond L2) are ~50% slower. 16
/// rows keep the buffer in L2 and give `predict_soa` batches of 16 · nx voxels.
pub const DEFAULT_CHUNK_ROWS: usize = 16;

/// Banks kept by [`BankPlanes::for_volume`]: the viewer alternates between at
/// most a couple of banks (a material's, a suggestion's), and each entry
/// holds `features × voxels × 4` bytes.
pub const CACHE_ENTRIES: usize = 2;

#[derive(PartialEq)]
struct CacheKey {
    volume: u64,
    norm: Vec<(u32, u32)>,
    bank: String,
}

impl CacheKey {
    fn new(spec: &FeatureSpec, bank: &super::BankSpec, vol: &Volume) -> CacheKey {
        CacheKey {
            volume: vol.content_id(),
            norm: spec
                .norm
                .iter()
                .map(|n| (n.offset.to_bits(), n.scale.to_bits()))
                .collect(),
            bank: serde_json::to_string(bank).expect("a bank serialises"),
        }
    }
}

type BankCache = std::sync::Mutex<Vec<(CacheKey, Arc<BankPlanes>)>>;

fn bank_cache() -> &'static BankCache {
    static CACHE: std::sync::OnceLock<BankCache> = std::sync::OnceLock::new();
    CACHE.get_or_init(Default::default)
}

/// The feature bank's normalised responses on one grid (a whole volume, or
/// a brick with its halo), one plane per bank feature, x fastest.
#[derive(Debug, Clone, PartialEq)]
pub struct BankPlanes {
    dims: [usize; 3],
    planes: Vec<Vec<f32>>,
}

impl BankPlanes {
    pub(crate) fn from_planes(dims: [usize; 3], planes: Vec<Vec<f32>>) -> BankPlanes {
        BankPlanes { dims, planes }
    }

    /// The spec's bank on `vol` (normalised with the spec's fitted bank
    /// normalisation), shared: the last [`CACHE_ENTRIES`] results are kept
    /// per (volume, channel normalisation, bank), so that the viewer's
    /// slices, the trainer and whole-volume classification filter a volume
    /// once. Computing happens outside the cache's lock.
    pub fn for_volume(spec: &FeatureSpec, vol: &Volume) -> Result<Arc<BankPlanes>, FeatureError> {
        spec.check_volume(vol)?;
        let bank = spec.bank.as_ref().ok_or(FeatureError::InvalidSpec(
            "the feature spec has no bank".into(),
        ))?;
        let key = CacheKey::new(spec, bank, vol);
        if let Some(hit) = bank_cache()
            .lock()
            .expect("cache lock")
            .iter()
            .find(|(k, _)| *k == key)
        {
            return Ok(Arc::clone(&hit.1));
        }
        let planes = Arc::new(Self::compute(spec, vol)?);
        Self::remember(key, &planes);
        Ok(planes)
    }

    /// Records planes computed elsewhere (when fitting a spec) in the cache.
    pub(crate) fn remember_for(spec: &FeatureSpec, vol: &Volume, planes: &Arc<BankPlanes>) {
        if let Some(bank) = &spec.bank {
            Self::remember(CacheKey::new(spec, bank, vol), planes);
        }
    }

    fn remember(key: CacheKey, planes: &Arc<BankPlanes>) {
        let mut cache = bank_cache().lock().expect("cache lock");
        cache.retain(|(k, _)| *k != key);
        cache.push((key, Arc::clone(planes)));
        if cache.len() > CACHE_ENTRIES {
            cache.remove(0);
        }
    }

    /// Bytes held by the cached banks (the viewer's status bar shows it).
    pub fn cached_bytes() -> u64 {
        bank_cache()
            .lock()
            .expect("cache lock")
            .iter()
            .map(|(_, p)| p.bytes())
            .sum()
    }

    /// Drops every cached bank (frees their memory once no one holds them).
    pub fn clear_cache() {
        bank_cache().lock().expect("cache lock").clear();
    }

    fn compute(spec: &FeatureSpec, vol: &Volume) -> Result<BankPlanes, FeatureError> {
        let bank = spec.bank.as_ref().ok_or(FeatureError::InvalidSpec(
            "the feature spec has no bank".into(),
        ))?;
        let mut raw = Self::raw_for_volume(spec, bank, vol)?;
        bank.normalise(&mut raw);
        Ok(BankPlanes::from_planes(vol.dims(), raw))
    }

    /// Raw responses of `bank` on a whole volume normalised with `spec`'s
    /// channel normalisation.
    pub(crate) fn raw_for_volume(
        spec: &FeatureSpec,
        bank: &super::BankSpec,
        vol: &Volume,
    ) -> Result<Vec<Vec<f32>>, FeatureError> {
        Self::raw_for_grid(
            spec,
            bank,
            vol.data(),
            vol.dims(),
            vol.spacing_mm(),
            vol.dims(),
        )
    }

    fn raw_for_grid(
        spec: &FeatureSpec,
        bank: &super::BankSpec,
        data: &VoxelData,
        dims: [usize; 3],
        spacing_mm: [f32; 3],
        volume_dims: [usize; 3],
    ) -> Result<Vec<Vec<f32>>, FeatureError> {
        let n: usize = dims.iter().product();
        let count = bank.len(spec.channels) + spec.channels;
        // The channels, the bank's planes and the filters' transients: the
        // three z and six zy passes of a scale (kept for the next scale),
        // or the structure tensor's products and passes, at most 12.
        crate::volume::check_allocation(
            (count as u64 + 12) * n as u64 * 4,
            "the feature bank's planes",
        )
        .map_err(|e| FeatureError::InvalidSpec(e.to_string()))?;
        let planes = normalised_planes(data, n, &spec.norm);
        let refs: Vec<&[f32]> = planes.iter().map(Vec::as_slice).collect();
        Ok(bank.compute_raw(&refs, dims, spacing_mm, volume_dims))
    }

    /// The bank on a brick of a larger volume (see
    /// [`RowExtractor::for_brick`]); the brick needs
    /// [`super::BankSpec::halo_voxels`] of halo where its faces are not the
    /// volume's for its interior to match the whole volume bit for bit.
    pub fn for_brick(
        spec: &FeatureSpec,
        data: &VoxelData,
        brick: &BrickPlacement,
    ) -> Result<BankPlanes, FeatureError> {
        let bank = spec.bank.as_ref().ok_or(FeatureError::InvalidSpec(
            "the feature spec has no bank".into(),
        ))?;
        let mut raw = Self::raw_for_grid(
            spec,
            bank,
            data,
            brick.dims,
            brick.spacing_mm,
            brick.volume_dims,
        )?;
        bank.normalise(&mut raw);
        Ok(BankPlanes::from_planes(brick.dims, raw))
    }

    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// Plane `f` (bank feature `f` in [`super::BankSpec::names`] order).
    pub fn plane(&self, f: usize) -> &[f32] {
        &self.planes[f]
    }

    pub fn len(&self) -> usize {
        self.planes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.planes.is_empty()
    }

    /// Bytes held.
    pub fn bytes(&self) -> u64 {
        self.planes.iter().map(|p| p.len() as u64 * 4).sum()
    }

    /// Copies the bank features of the x-row starting at voxel `start`
    /// into the feature-major chunk `out` of `n` voxels at voxel `i0`.
    #[inline(always)]
    fn copy_row(&self, first_feature: usize, start: usize, out: &mut [f32], n: usize, i0: usize) {
        let nx = self.dims[0];
        for (f, plane) in self.planes.iter().enumerate() {
            let at = (first_feature + f) * n + i0;
            out[at..at + nx].copy_from_slice(&plane[start..start + nx]);
        }
    }

    fn check(&self, spec: &FeatureSpec, dims: [usize; 3]) -> Result<(), FeatureError> {
        if self.dims != dims || self.planes.len() != spec.bank_len() {
            return Err(FeatureError::InvalidSpec(format!(
                "bank planes of {:?} voxels × {} features for a {dims:?} grid with {} bank features",
                self.dims,
                self.planes.len(),
                spec.bank_len()
            )));
        }
        Ok(())
    }
}

/// The per-volume constants feature extraction needs besides the spec (the
/// GPU shader receives the same numbers as uniforms).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridConstants {
    pub dims: [usize; 3],
    /// `0.5 / spacing_mm` per axis, in f32: the central-difference factor.
    pub half_inv_spacing: [f32; 3],
    /// Position features from voxel indices: feature a =
    /// `((m[a][0] * x + m[a][1] * y) + m[a][2] * z) + m[a][3]` in f32.
    /// `Grid`: diag(w / (dim - 1)) in f32 (0 for a dimension of 1); `WorldMm`:
    /// `w * world_scale_per_mm * (world_from_voxel - world_offset_mm)`,
    /// composed in f64 and rounded to f32; w = `FeatureSpec::position_weight`.
    pub position_from_voxel: [[f32; 4]; 3],
}

impl FeatureSpec {
    /// The constants for extracting features from `volume` with this spec.
    pub fn grid_constants(&self, volume: &Volume) -> GridConstants {
        self.grid_constants_for(
            volume.dims(),
            volume.spacing_mm(),
            &volume.world_from_voxel(),
        )
    }

    /// [`FeatureSpec::grid_constants`] from the geometry alone (e.g. of a
    /// volume that now lives on the GPU).
    pub fn grid_constants_for(
        &self,
        dims: [usize; 3],
        spacing: [f32; 3],
        world_from_voxel: &DMat4,
    ) -> GridConstants {
        let mode = self.inputs.position.unwrap_or(PositionMode::Grid);
        let m = position_matrix(self, mode, dims, world_from_voxel);
        GridConstants {
            dims,
            half_inv_spacing: spacing.map(|s| 0.5 / s),
            position_from_voxel: m,
        }
    }

    /// Features of voxel (x, y, z) into `out` (`out.len() == self.len()`):
    /// the scalar reference implementation.
    ///
    /// # Panics
    /// If the voxel is outside the volume, `out` has the wrong length, or the
    /// volume does not pass [`FeatureSpec::check_volume`].
    pub fn extract_voxel(&self, vol: &Volume, x: usize, y: usize, z: usize, out: &mut [f32]) {
        assert_eq!(vol.channels(), self.channels, "check_volume first");
        let consts = self.grid_constants(vol);
        let fetch =
            |x: usize, y: usize, z: usize, c: usize| self.norm[c].apply(vol.get(x, y, z, c));
        let bank = self
            .bank
            .as_ref()
            .map(|_| BankPlanes::for_volume(self, vol).expect("check_volume first"));
        voxel_features(self, &self.layout(), &consts, fetch, [x, y, z], out);
        fill_bank(&self.layout(), bank.as_deref(), [x, y, z], out);
    }

    /// Features of the voxels at linear `voxel_indices`, row-major
    /// (`indices.len() × self.len()`), for training sets.
    pub fn extract_samples(
        &self,
        vol: &Volume,
        voxel_indices: &[usize],
    ) -> Result<Vec<f32>, FeatureError> {
        let bank = match self.bank {
            Some(_) => Some(BankPlanes::for_volume(self, vol)?),
            None => None,
        };
        self.extract_samples_with_bank(vol, bank.as_deref(), voxel_indices)
    }

    /// [`FeatureSpec::extract_samples`] with the bank's planes for `vol`
    /// already computed (required when the spec has a bank).
    pub fn extract_samples_with_bank(
        &self,
        vol: &Volume,
        bank: Option<&BankPlanes>,
        voxel_indices: &[usize],
    ) -> Result<Vec<f32>, FeatureError> {
        self.check_volume(vol)?;
        check_bank_given(self, bank, vol.dims())?;
        let count = vol.voxel_count();
        if let Some(&index) = voxel_indices.iter().find(|&&i| i >= count) {
            return Err(FeatureError::VoxelOutOfRange { index, count });
        }
        let (layout, consts) = (self.layout(), self.grid_constants(vol));
        let [nx, ny, _] = vol.dims();
        let fetch =
            |x: usize, y: usize, z: usize, c: usize| self.norm[c].apply(vol.get(x, y, z, c));
        let mut out = vec![0.0f32; voxel_indices.len() * layout.len];
        for (&i, row) in voxel_indices
            .iter()
            .zip(out.chunks_exact_mut(layout.len.max(1)))
        {
            let voxel = [i % nx, (i / nx) % ny, i / (nx * ny)];
            voxel_features(self, &layout, &consts, fetch, voxel, row);
            fill_bank(&layout, bank, voxel, row);
        }
        Ok(out)
    }

    /// The gradient used for shading at (x, y, z): of n for scalar data, of
    /// the luminance `(0.299 n_r + 0.587 n_g) + 0.114 n_b` for RGB; central
    /// differences as for the gradient feature, times `gradient_scale`.
    ///
    /// # Panics
    /// As [`FeatureSpec::extract_voxel`].
    pub fn shading_gradient(&self, vol: &Volume, x: usize, y: usize, z: usize) -> [f32; 3] {
        assert_eq!(vol.channels(), self.channels, "check_volume first");
        let [nx, ny, nz] = vol.dims();
        assert!(x < nx && y < ny && z < nz, "voxel outside the volume");
        let consts = self.grid_constants(vol);
        let lum = |x: usize, y: usize, z: usize| {
            if self.channels == 1 {
                self.norm[0].apply(vol.get(x, y, z, 0))
            } else {
                let n = |c: usize| self.norm[c].apply(vol.get(x, y, z, c));
                (LUMINANCE[0] * n(0) + LUMINANCE[1] * n(1)) + LUMINANCE[2] * n(2)
            }
        };
        let g = gradient_vector(&consts, |x, y, z, _| lum(x, y, z), [x, y, z]);
        g.map(|v| v * self.gradient_scale)
    }
}

/// See [`GridConstants::position_from_voxel`].
fn position_matrix(
    spec: &FeatureSpec,
    mode: PositionMode,
    dims: [usize; 3],
    world_from_voxel: &DMat4,
) -> [[f32; 4]; 3] {
    let mut m = [[0.0f32; 4]; 3];
    match mode {
        PositionMode::WorldMm => {
            let s = spec.world_scale_per_mm as f64 * spec.position_weight as f64;
            for (a, row) in m.iter_mut().enumerate() {
                let r = world_from_voxel.row(a);
                *row = [
                    (r.x * s) as f32,
                    (r.y * s) as f32,
                    (r.z * s) as f32,
                    ((r.w - spec.world_offset_mm[a] as f64) * s) as f32,
                ];
            }
        }
        PositionMode::Grid => {
            for (a, row) in m.iter_mut().enumerate() {
                // f32 like the weight-1 models before it: `1.0 / (d - 1)`.
                row[a] = if dims[a] > 1 {
                    spec.position_weight / (dims[a] - 1) as f32
                } else {
                    0.0
                };
            }
        }
    }
    m
}

/// Clamp-to-edge neighbour indices (below, above) of `i` on an axis of `n`.
#[inline(always)]
fn clamp_pair(i: usize, n: usize) -> (usize, usize) {
    (i.saturating_sub(1), (i + 1).min(n - 1))
}

#[inline(always)]
fn gradient_vector(
    consts: &GridConstants,
    fetch: impl Fn(usize, usize, usize, usize) -> f32,
    [x, y, z]: [usize; 3],
) -> [f32; 3] {
    let [nx, ny, nz] = consts.dims;
    let h = consts.half_inv_spacing;
    let ((xm, xp), (ym, yp), (zm, zp)) = (clamp_pair(x, nx), clamp_pair(y, ny), clamp_pair(z, nz));
    [
        (fetch(xp, y, z, 0) - fetch(xm, y, z, 0)) * h[0],
        (fetch(x, yp, z, 0) - fetch(x, ym, z, 0)) * h[1],
        (fetch(x, y, zp, 0) - fetch(x, y, zm, 0)) * h[2],
    ]
}

#[inline(always)]
fn gradient_magnitude(g: [f32; 3], gradient_scale: f32) -> f32 {
    (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt() * gradient_scale
}

#[inline(always)]
fn position(m: &[f32; 4], x: f32, y: f32, z: f32) -> f32 {
    ((m[0] * x + m[1] * y) + m[2] * z) + m[3]
}

/// The one scalar implementation of the feature vector; `fetch(x, y, z, c)`
/// returns the normalised value of channel `c` at an in-range voxel.
#[inline(always)]
fn voxel_features(
    spec: &FeatureSpec,
    layout: &Layout,
    consts: &GridConstants,
    fetch: impl Fn(usize, usize, usize, usize) -> f32,
    [x, y, z]: [usize; 3],
    out: &mut [f32],
) {
    assert_eq!(out.len(), layout.len, "output length must equal spec.len()");
    let [nx, ny, nz] = consts.dims;
    assert!(x < nx && y < ny && z < nz, "voxel outside the volume");
    let ch = spec.channels;
    if let Some(s) = layout.value {
        for c in 0..ch {
            out[s + c] = fetch(x, y, z, c);
        }
    }
    if let Some(s) = layout.gradient {
        out[s] = gradient_magnitude(
            gradient_vector(consts, &fetch, [x, y, z]),
            spec.gradient_scale,
        );
    }
    if let Some(s) = layout.neighbors {
        let ((xm, xp), (ym, yp), (zm, zp)) =
            (clamp_pair(x, nx), clamp_pair(y, ny), clamp_pair(z, nz));
        let at = [
            [xm, y, z],
            [xp, y, z],
            [x, ym, z],
            [x, yp, z],
            [x, y, zm],
            [x, y, zp],
        ];
        for (j, [a, b, d]) in at.into_iter().enumerate() {
            for c in 0..ch {
                out[s + j * ch + c] = fetch(a, b, d, c);
            }
        }
    }
    if let Some(s) = layout.position {
        let (xf, yf, zf) = (x as f32, y as f32, z as f32);
        for a in 0..3 {
            out[s + a] = position(&consts.position_from_voxel[a], xf, yf, zf);
        }
    }
}

/// Writes the bank features of one voxel into its feature vector.
#[inline(always)]
fn fill_bank(layout: &Layout, bank: Option<&BankPlanes>, [x, y, z]: [usize; 3], out: &mut [f32]) {
    if let (Some(s), Some(b)) = (layout.bank, bank) {
        let [nx, ny, _] = b.dims;
        let i = (z * ny + y) * nx + x;
        for (f, plane) in b.planes.iter().enumerate() {
            out[s + f] = plane[i];
        }
    }
}

/// A bank-carrying spec needs its planes on the grid's dims.
fn check_bank_given(
    spec: &FeatureSpec,
    bank: Option<&BankPlanes>,
    dims: [usize; 3],
) -> Result<(), FeatureError> {
    match (spec.bank.is_some(), bank) {
        (false, _) => Ok(()),
        (true, Some(b)) => b.check(spec, dims),
        (true, None) => Err(FeatureError::InvalidSpec(
            "the spec has a feature bank but no bank planes were given".into(),
        )),
    }
}

/// Row assembly: everything besides the normalised source rows that the
/// structure-of-arrays paths need.
#[derive(Debug, Clone)]
struct RowPlan {
    channels: usize,
    gradient_scale: f32,
    layout: Layout,
    /// `dims` are those of the grid rows come from (clamp-to-edge applies
    /// at its faces); `position_from_voxel` is that of the whole volume.
    consts: GridConstants,
    /// Voxel index in the whole volume of this grid's voxel (0, 0, 0): zero
    /// for a whole volume, the brick's corner for a brick (positions are
    /// computed from whole-volume indices, so they agree bit for bit).
    origin: [usize; 3],
    /// origin.x, origin.x + 1, ..., origin.x + nx - 1 as f32 (usize → f32
    /// does not vectorise).
    x_f32: Vec<f32>,
}

impl RowPlan {
    fn new(spec: &FeatureSpec, consts: GridConstants) -> RowPlan {
        RowPlan::with_origin(spec, consts, [0; 3])
    }

    fn with_origin(spec: &FeatureSpec, consts: GridConstants, origin: [usize; 3]) -> RowPlan {
        RowPlan {
            channels: spec.channels,
            gradient_scale: spec.gradient_scale,
            layout: spec.layout(),
            x_f32: (0..consts.dims[0])
                .map(|x| (origin[0] + x) as f32)
                .collect(),
            consts,
            origin,
        }
    }

    fn rows(&self) -> usize {
        self.consts.dims[1] * self.consts.dims[2]
    }

    /// Checks a request for `n_rows` rows from `first_row` into `out_len`
    /// floats; returns the voxel count n.
    fn check(&self, first_row: usize, n_rows: usize, out_len: usize) -> usize {
        let n = n_rows * self.consts.dims[0];
        assert!(
            first_row
                .checked_add(n_rows)
                .is_some_and(|end| end <= self.rows()),
            "rows outside the volume"
        );
        assert_eq!(out_len, self.layout.len * n, "output length");
        n
    }

    /// (y, z) of row `r` and the first voxel index of its centre, -y, +y,
    /// -z and +z rows (clamp-to-edge).
    fn row_starts(&self, r: usize) -> (usize, usize, [usize; 5]) {
        let [nx, ny, nz] = self.consts.dims;
        let (y, z) = (r % ny, r / ny);
        let ((ym, yp), (zm, zp)) = (clamp_pair(y, ny), clamp_pair(z, nz));
        let start = |y: usize, z: usize| (z * ny + y) * nx;
        (
            y,
            z,
            [
                start(y, z),
                start(ym, z),
                start(yp, z),
                start(y, zm),
                start(y, zp),
            ],
        )
    }

    /// Writes the features of row (y, z) at voxels `i0 .. i0 + nx` of a
    /// feature-major chunk of `n` voxels, from each channel's normalised
    /// centre, -y, +y, -z, +z rows.
    #[inline(always)]
    fn assemble(
        &self,
        src: &[[&[f32]; 5]],
        y: usize,
        z: usize,
        out: &mut [f32],
        n: usize,
        i0: usize,
    ) {
        let nx = self.consts.dims[0];
        let ch = self.channels;
        // The span of feature `f` for this row.
        macro_rules! dst {
            ($f:expr) => {{
                let at = $f * n + i0;
                &mut out[at..at + nx]
            }};
        }
        for (c, rows) in src.iter().enumerate() {
            let centre = rows[0];
            if let Some(s) = self.layout.value {
                dst!(s + c).copy_from_slice(centre);
            }
            if let Some(s) = self.layout.neighbors {
                let d = dst!(s + c); // -x: clamp at x = 0
                d[0] = centre[0];
                d[1..].copy_from_slice(&centre[..nx - 1]);
                let d = dst!(s + ch + c); // +x: clamp at x = nx - 1
                d[..nx - 1].copy_from_slice(&centre[1..]);
                d[nx - 1] = centre[nx - 1];
                // -y, +y, -z, +z are source rows 1..5, neighbour slots 2..6.
                for (j, row) in rows.iter().enumerate().skip(1) {
                    dst!(s + (j + 1) * ch + c).copy_from_slice(row);
                }
            }
            if let (Some(s), 0) = (self.layout.gradient, c) {
                self.gradient_row(centre, [rows[1], rows[2], rows[3], rows[4]], dst!(s));
            }
        }
        if let Some(s) = self.layout.position {
            let (yf, zf) = ((self.origin[1] + y) as f32, (self.origin[2] + z) as f32);
            for a in 0..3 {
                let m = &self.consts.position_from_voxel[a];
                for (o, &xf) in dst!(s + a).iter_mut().zip(&self.x_f32) {
                    *o = position(m, xf, yf, zf);
                }
            }
        }
    }

    /// Gradient magnitudes of one row from the centre row and the -y, +y,
    /// -z, +z rows: the interior in a loop the compiler vectorises, the two
    /// x borders through the clamped scalar formula.
    #[inline(always)]
    fn gradient_row(&self, c: &[f32], [ym, yp, zm, zp]: [&[f32]; 4], out: &mut [f32]) {
        let nx = c.len();
        let [hx, hy, hz] = self.consts.half_inv_spacing;
        let gs = self.gradient_scale;
        let at = |i: usize| {
            let (l, r) = clamp_pair(i, nx);
            let g = [
                (c[r] - c[l]) * hx,
                (yp[i] - ym[i]) * hy,
                (zp[i] - zm[i]) * hz,
            ];
            gradient_magnitude(g, gs)
        };
        out[0] = at(0);
        out[nx - 1] = at(nx - 1);
        if nx > 2 {
            // Every slice has exactly m elements, so the loop has no bounds
            // checks and vectorises.
            let m = nx - 2;
            let (cl, cr) = (&c[..m], &c[2..2 + m]);
            let (ym, yp, zm, zp) = (&ym[1..1 + m], &yp[1..1 + m], &zm[1..1 + m], &zp[1..1 + m]);
            let o = &mut out[1..1 + m];
            for i in 0..m {
                let g = [
                    (cr[i] - cl[i]) * hx,
                    (yp[i] - ym[i]) * hy,
                    (zp[i] - zm[i]) * hz,
                ];
                o[i] = gradient_magnitude(g, gs);
            }
        }
    }
}

/// Runs `extract(first_row, n_rows, buf)` and `f` over `out` in parallel
/// chunks of `rows_per_chunk` rows with one reusable buffer per thread.
fn par_apply_rows<T, S, E, F>(
    plan: &RowPlan,
    rows_per_chunk: usize,
    out: &mut [T],
    init: impl Fn() -> S + Sync + Send,
    extract: E,
    f: F,
) where
    T: Send,
    E: Fn(&mut S, usize, usize, &mut [f32]) + Sync,
    F: Fn(&[f32], usize, &mut [T]) + Sync,
{
    let nx = plan.consts.dims[0];
    assert_eq!(out.len(), plan.rows() * nx, "one output per voxel");
    let rows = rows_per_chunk.max(1);
    let nf = plan.layout.len;
    out.par_chunks_mut(rows * nx).enumerate().for_each_init(
        || (init(), Vec::new()),
        |(state, buf): &mut (S, Vec<f32>), (i, chunk)| {
            let n = chunk.len();
            buf.resize(nf * n, 0.0);
            extract(state, i * rows, n / nx, &mut buf[..nf * n]);
            f(&buf[..nf * n], n, chunk);
        },
    );
}

/// A normalised f32 copy of a volume (one plane per channel) with the spec
/// and grid constants: neighbour fetches become plain slice reads, and rows
/// of features come out in structure-of-arrays layout for `predict_soa`.
/// Costs 4 bytes per voxel and channel; worth it when features are
/// extracted more than once (the live slice view while training, repeated
/// whole-volume classification). For a single pass, [`RowExtractor`]
/// normalises on the fly instead.
#[derive(Debug, Clone)]
pub struct NormalisedVolume {
    spec: FeatureSpec,
    plan: RowPlan,
    planes: Vec<Vec<f32>>,
    bank: Option<Arc<BankPlanes>>,
    world_from_voxel: DMat4,
}

impl NormalisedVolume {
    /// Normalises `vol` with `spec` (in parallel).
    pub fn new(spec: &FeatureSpec, vol: &Volume) -> Result<NormalisedVolume, FeatureError> {
        spec.check_volume(vol)?;
        let planes = normalised_planes(vol.data(), vol.voxel_count(), &spec.norm);
        let bank = match spec.bank {
            Some(_) => Some(BankPlanes::for_volume(spec, vol)?),
            None => None,
        };
        Ok(NormalisedVolume {
            spec: spec.clone(),
            plan: RowPlan::new(spec, spec.grid_constants(vol)),
            planes,
            bank,
            world_from_voxel: vol.world_from_voxel(),
        })
    }

    /// Switches to other inputs (e.g. the user toggled one) without
    /// normalising again: the normalisation does not depend on the inputs.
    pub fn set_inputs(&mut self, inputs: Inputs) -> Result<(), FeatureError> {
        let mut spec = self.spec.clone();
        spec.inputs = inputs;
        spec.validate()?;
        let mut consts = self.plan.consts;
        if let Some(mode) = inputs.position {
            consts.position_from_voxel =
                position_matrix(&spec, mode, consts.dims, &self.world_from_voxel);
        }
        self.plan = RowPlan::new(&spec, consts);
        self.spec = spec;
        Ok(())
    }

    pub fn spec(&self) -> &FeatureSpec {
        &self.spec
    }
    pub fn dims(&self) -> [usize; 3] {
        self.plan.consts.dims
    }
    pub fn grid_constants(&self) -> &GridConstants {
        &self.plan.consts
    }
    pub fn voxel_count(&self) -> usize {
        self.planes[0].len()
    }
    /// Number of x-rows (ny · nz); row r is (y, z) = (r % ny, r / ny).
    pub fn rows(&self) -> usize {
        self.plan.rows()
    }

    /// The normalised value of channel `c` at (x, y, z).
    ///
    /// # Panics
    /// If the voxel is outside the volume.
    pub fn value(&self, x: usize, y: usize, z: usize, c: usize) -> f32 {
        let [nx, ny, nz] = self.dims();
        assert!(x < nx && y < ny && z < nz, "voxel outside the volume");
        self.fetch(x, y, z, c)
    }

    /// `value` for voxels already known to be inside.
    #[inline(always)]
    fn fetch(&self, x: usize, y: usize, z: usize, c: usize) -> f32 {
        let [nx, ny, _] = self.plan.consts.dims;
        self.planes[c][(z * ny + y) * nx + x]
    }

    /// Features of one voxel (same numbers as [`FeatureSpec::extract_voxel`]).
    ///
    /// # Panics
    /// If the voxel is outside the volume or `out.len() != spec.len()`.
    pub fn extract_voxel(&self, x: usize, y: usize, z: usize, out: &mut [f32]) {
        let fetch = |x: usize, y: usize, z: usize, c: usize| self.fetch(x, y, z, c);
        voxel_features(
            &self.spec,
            &self.plan.layout,
            &self.plan.consts,
            fetch,
            [x, y, z],
            out,
        );
        fill_bank(&self.plan.layout, self.bank.as_deref(), [x, y, z], out);
    }

    /// Features of the x-row (y, z), feature-major: `out[f * nx + x]`.
    ///
    /// # Panics
    /// If the row is outside the volume or `out.len() != spec.len() * nx`.
    pub fn extract_row_soa(&self, y: usize, z: usize, out: &mut [f32]) {
        let [_, ny, nz] = self.dims();
        assert!(y < ny && z < nz, "row outside the volume");
        self.extract_rows_soa(z * ny + y, 1, out);
    }

    /// Features of `n_rows` consecutive x-rows starting at row `first_row`
    /// (see [`NormalisedVolume::rows`]), i.e. of the voxels
    /// `first_row * nx .. (first_row + n_rows) * nx`, feature-major:
    /// `out[f * n + i]` with `n = n_rows * nx`.
    ///
    /// # Panics
    /// If the rows are outside the volume or `out.len() != spec.len() * n`.
    pub fn extract_rows_soa(&self, first_row: usize, n_rows: usize, out: &mut [f32]) {
        let n = self.plan.check(first_row, n_rows, out.len());
        let nx = self.dims()[0];
        for k in 0..n_rows {
            let (y, z, starts) = self.plan.row_starts(first_row + k);
            let mut src: [[&[f32]; 5]; 3] = [[&[]; 5]; 3];
            for (rows, plane) in src.iter_mut().zip(&self.planes) {
                *rows = starts.map(|s| &plane[s..s + nx]);
            }
            self.plan
                .assemble(&src[..self.plan.channels], y, z, out, n, k * nx);
            if let (Some(s), Some(b)) = (self.plan.layout.bank, &self.bank) {
                b.copy_row(s, starts[0], out, n, k * nx);
            }
        }
    }

    /// Applies `f(features, n, out_chunk)` to the whole volume in parallel:
    /// `out` (one element per voxel) is cut into chunks of `rows_per_chunk`
    /// x-rows; each chunk's features are extracted feature-major into a
    /// per-thread buffer (reused, so no allocation per chunk) and handed to
    /// `f` with `n = out_chunk.len()` voxels, e.g. a classifier's `predict_soa`.
    ///
    /// # Panics
    /// If `out.len() != voxel_count()`.
    pub fn par_apply<T, F>(&self, rows_per_chunk: usize, out: &mut [T], f: F)
    where
        T: Send,
        F: Fn(&[f32], usize, &mut [T]) + Sync,
    {
        par_apply_rows(
            &self.plan,
            rows_per_chunk,
            out,
            || (),
            |_, first, n_rows, buf| self.extract_rows_soa(first, n_rows, buf),
            f,
        );
    }
}

/// Where a brick lies in the volume it was cut from (see
/// [`RowExtractor::for_brick`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BrickPlacement {
    /// Dims of the whole volume.
    pub volume_dims: [usize; 3],
    pub spacing_mm: [f32; 3],
    /// The whole volume's affine.
    pub world_from_voxel: DMat4,
    /// Whole-volume index of the brick's voxel (0, 0, 0).
    pub origin: [usize; 3],
    /// Dims of the brick (halo included).
    pub dims: [usize; 3],
}

/// Structure-of-arrays extraction straight from a [`Volume`], normalising
/// the five source rows of each output row on the fly into a reusable
/// scratch buffer: no copy of the volume, five times the normalisation work.
/// Same numbers as [`FeatureSpec::extract_voxel`].
#[derive(Debug, Clone)]
pub struct RowExtractor<'a> {
    spec: &'a FeatureSpec,
    data: &'a VoxelData,
    plan: RowPlan,
    /// Channel c, source row j (centre, -y, +y, -z, +z) at (c * 5 + j) * nx.
    scratch: Vec<f32>,
    /// The bank's planes on this extractor's grid (when the spec has one).
    bank: Option<Arc<BankPlanes>>,
}

impl<'a> RowExtractor<'a> {
    /// An extractor for `vol` (checked against `spec`).
    /// With a feature bank the planes come from [`BankPlanes::for_volume`]
    /// (the whole volume is filtered the first time, seconds for a large
    /// one; later extractors share the cached planes).
    pub fn new(spec: &'a FeatureSpec, vol: &'a Volume) -> Result<RowExtractor<'a>, FeatureError> {
        let bank = match spec.bank {
            Some(_) => Some(BankPlanes::for_volume(spec, vol)?),
            None => None,
        };
        Self::with_bank(spec, vol, bank)
    }

    /// An extractor for `vol` with its bank planes already computed
    /// (`None` for a spec without a bank).
    pub fn with_bank(
        spec: &'a FeatureSpec,
        vol: &'a Volume,
        bank: Option<Arc<BankPlanes>>,
    ) -> Result<RowExtractor<'a>, FeatureError> {
        spec.check_volume(vol)?;
        check_bank_given(spec, bank.as_deref(), vol.dims())?;
        let plan = RowPlan::new(spec, spec.grid_constants(vol));
        let scratch = vec![0.0; spec.channels * 5 * vol.dims()[0]];
        Ok(RowExtractor {
            spec,
            data: vol.data(),
            plan,
            scratch,
            bank: bank.filter(|_| spec.bank.is_some()),
        })
    }

    /// An extractor for a brick of a larger volume: `data` holds the
    /// brick's voxels (interleaved channels, x fastest) on a grid of
    /// `brick.dims` whose voxel (0, 0, 0) is voxel `brick.origin` of the
    /// whole volume. Neighbours and gradients clamp at the brick's faces, so
    /// a brick must carry a one-voxel halo wherever its face is not the
    /// volume's; rows of the brick's interior then get exactly the features
    /// of the whole-volume path (positions from whole-volume indices).
    pub fn for_brick(
        spec: &'a FeatureSpec,
        data: &'a VoxelData,
        brick: &BrickPlacement,
    ) -> Result<RowExtractor<'a>, FeatureError> {
        spec.validate()?;
        let [nx, ny, nz] = brick.dims;
        let fits = (0..3)
            .all(|a| brick.dims[a] >= 1 && brick.origin[a] + brick.dims[a] <= brick.volume_dims[a]);
        if !fits || data.len() != nx * ny * nz * spec.channels {
            return Err(FeatureError::InvalidSpec(format!(
                "brick of {:?} voxels at {:?} with {} values does not fit a {:?} volume with {} channel(s)",
                brick.dims,
                brick.origin,
                data.len(),
                brick.volume_dims,
                spec.channels
            )));
        }
        let mut consts =
            spec.grid_constants_for(brick.volume_dims, brick.spacing_mm, &brick.world_from_voxel);
        consts.dims = brick.dims;
        let bank = match spec.bank {
            Some(_) => Some(Arc::new(BankPlanes::for_brick(spec, data, brick)?)),
            None => None,
        };
        Ok(RowExtractor {
            spec,
            data,
            plan: RowPlan::with_origin(spec, consts, brick.origin),
            scratch: vec![0.0; spec.channels * 5 * nx],
            bank,
        })
    }

    /// Number of x-rows (ny · nz); row r is (y, z) = (r % ny, r / ny).
    pub fn rows(&self) -> usize {
        self.plan.rows()
    }

    /// As [`NormalisedVolume::extract_rows_soa`].
    pub fn extract_rows_soa(&mut self, first_row: usize, n_rows: usize, out: &mut [f32]) {
        let n = self.plan.check(first_row, n_rows, out.len());
        let nx = self.plan.consts.dims[0];
        let ch = self.plan.channels;
        for k in 0..n_rows {
            let (y, z, starts) = self.plan.row_starts(first_row + k);
            for (cj, dst) in self.scratch.chunks_exact_mut(nx).enumerate() {
                let (c, j) = (cj / 5, cj % 5);
                normalise_run(self.data, ch, c, starts[j], self.spec.norm[c], dst);
            }
            let mut src: [[&[f32]; 5]; 3] = [[&[]; 5]; 3];
            for (c, rows) in src.iter_mut().take(ch).enumerate() {
                for (j, row) in rows.iter_mut().enumerate() {
                    let at = (c * 5 + j) * nx;
                    *row = &self.scratch[at..at + nx];
                }
            }
            self.plan.assemble(&src[..ch], y, z, out, n, k * nx);
            if let (Some(s), Some(b)) = (self.plan.layout.bank, &self.bank) {
                b.copy_row(s, starts[0], out, n, k * nx);
            }
        }
    }
}

impl FeatureSpec {
    /// Features of the x-row (y, z) of `vol`, feature-major
    /// (`out[f * nx + x]`), normalising on the fly. For many rows keep a
    /// [`RowExtractor`] (or a [`NormalisedVolume`]) to reuse its buffers.
    ///
    /// # Panics
    /// As [`FeatureSpec::extract_voxel`], or if `out.len() != len() * nx`.
    pub fn extract_row_soa(&self, vol: &Volume, y: usize, z: usize, out: &mut [f32]) {
        let mut ex = RowExtractor::new(self, vol).expect("check_volume first");
        let [_, ny, nz] = vol.dims();
        assert!(y < ny && z < nz, "row outside the volume");
        ex.extract_rows_soa(z * ny + y, 1, out);
    }

    /// [`NormalisedVolume::par_apply`] without the normalised copy: one pass
    /// over `vol`, normalising rows on the fly.
    ///
    /// # Panics
    /// If `out.len() != vol.voxel_count()`.
    pub fn par_apply<T, F>(
        &self,
        vol: &Volume,
        rows_per_chunk: usize,
        out: &mut [T],
        f: F,
    ) -> Result<(), FeatureError>
    where
        T: Send,
        F: Fn(&[f32], usize, &mut [T]) + Sync,
    {
        let proto = RowExtractor::new(self, vol)?;
        par_apply_rows(
            &proto.plan,
            rows_per_chunk,
            out,
            || proto.clone(),
            |ex, first, n_rows, buf| ex.extract_rows_soa(first, n_rows, buf),
            f,
        );
        Ok(())
    }
}

/// Voxels per parallel task when normalising (large enough to amortise
/// rayon's overhead, small enough to balance two to many cores).
const NORMALISE_CHUNK: usize = 1 << 16;

/// One normalised f32 plane per channel of the `n` voxels of interleaved
/// `data` (in parallel).
fn normalised_planes(data: &VoxelData, n: usize, norm: &[ChannelNorm]) -> Vec<Vec<f32>> {
    let ch = norm.len();
    (0..ch)
        .map(|c| {
            let mut plane = vec![0.0f32; n];
            plane
                .par_chunks_mut(NORMALISE_CHUNK)
                .enumerate()
                .for_each(|(k, chunk)| {
                    normalise_run(data, ch, c, k * NORMALISE_CHUNK, norm[c], chunk)
                });
            plane
        })
        .collect()
}

/// Normalises `out.len()` consecutive voxels of channel `c` starting at
/// voxel `start` of interleaved `data` with `channels` channels.
#[inline(always)]
fn normalise_run(
    data: &VoxelData,
    channels: usize,
    c: usize,
    start: usize,
    norm: ChannelNorm,
    out: &mut [f32],
) {
    #[inline(always)]
    fn go<T: Copy>(
        v: &[T],
        channels: usize,
        c: usize,
        start: usize,
        out: &mut [f32],
        f: impl Fn(T) -> f32,
    ) {
        let n = out.len();
        if channels == 1 {
            for (o, &x) in out.iter_mut().zip(&v[start..start + n]) {
                *o = f(x);
            }
        } else {
            let src = &v[start * channels..(start + n) * channels];
            for (o, px) in out.iter_mut().zip(src.chunks_exact(channels)) {
                *o = f(px[c]);
            }
        }
    }
    match data {
        VoxelData::U8(v) => go(v, channels, c, start, out, |x| norm.apply(f32::from(x))),
        VoxelData::I16(v) => go(v, channels, c, start, out, |x| norm.apply(f32::from(x))),
        VoxelData::U16(v) => go(v, channels, c, start, out, |x| norm.apply(f32::from(x))),
        VoxelData::F32(v) => go(v, channels, c, start, out, |x| norm.apply(x)),
    }
}
