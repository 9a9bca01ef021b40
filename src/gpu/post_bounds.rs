//! Certified per-brick certainty bounds for POST empty-space skipping.
//!
//! POST evaluates the MLP at every ray sample, so there is no certainty
//! image to take a per-brick maximum of (PRE's [`super::Occupancy`]).
//! Instead, per volume ([`BrickRanges::new`], once), each brick gets the
//! interval of every raw quantity a ray sample inside it can see through the
//! shader's fetches (shaders/lib/raycast_main.glsl, MODE_POST):
//!
//! * the value: trilinear interpolation is a convex combination of the 8
//!   voxels around the sample, all within the brick plus a 1-voxel apron
//!   (clamp-to-edge only repeats voxels of that window);
//! * the six neighbours at ±1 voxel: the brick plus a 2-voxel apron;
//! * the gradient's central differences: `interp(v + e) − interp(v − e)` is
//!   the same trilinear combination of voxel differences
//!   `f(i + e) − f(i − e)` (index clamping), so its size is at most the
//!   largest such difference over the 1-voxel apron (and at most the
//!   neighbours' range);
//! * the position: the brick's box of voxel coordinates.
//!
//! Per weight update ([`mlp_certainty_bounds`], bricks × MLP size) those
//! intervals go through the same normalisation as features.glsl and through
//! the MLP by interval arithmetic (the logistic is monotone), giving `[lo,
//! hi]` of the certainty a sample in the brick can have. The shader's own
//! arithmetic (f32 sums in another order, its `exp`, the driver's texture
//! filtering weights) is covered by stated outward margins; the unit tests
//! check the bound against brute-force sampling of the shader's feature
//! computation. SVMs get no bound (their RBF sums would need kernel-distance
//! intervals per support vector): POST with SVMs does not skip.
//!
//! A feature-bank model's bank inputs are sampled trilinearly from the
//! bank's images, so a sample sees a convex combination of the texels in
//! its brick plus a 1-voxel apron: [`BankBrickRanges`] takes each slot's
//! range over that window from the images as the GPU stored them (read
//! back once per bank), decoded as features.glsl decodes them.

use rayon::prelude::*;

use super::gpu_data::FeatureParams;
use crate::classify::mlp::Mlp;
use crate::features::{FeatureSpec, NORM_MAX, NORM_MIN};
use crate::volume::Volume;

#[derive(Debug, thiserror::Error)]
pub enum PostBoundsError {
    #[error("brick side {0} voxels (must be 1..=64)")]
    BrickSide(u32),
    #[error("{0}")]
    Mismatch(String),
}

/// Outward margin on normalised features: covers the f32 rounding of the
/// shader's decode (texel × scale + offset) and normalisation of values
/// O(1) after normalisation, with a relative part for large raw values.
const NORM_MARGIN: f64 = 1e-5;
/// Relative f32 error allowance (32 ulps) on raw values before normalising.
const RAW_REL_MARGIN: f64 = 32.0 * f32::EPSILON as f64;
/// The gradient bound from voxel differences assumes the samples at v + e
/// and v − e get the same trilinear weights; the driver's filtering (e.g.
/// fixed-point weights) may differ slightly. This fraction of the
/// neighbours' raw range covers a weight mismatch of up to 2 % in all.
const GRADIENT_WEIGHT_MISMATCH: f64 = 0.02;
/// Samples may sit a rounding error outside their brick (the ray marcher
/// picks the brick from the sample's own position); voxels.
const POSITION_MARGIN_VOXELS: f64 = 0.05;
/// Relative allowance on each pre-activation for the shader's f32 fma sums
/// (another order than this f64 evaluation), on top of NORM_MARGIN.
const SUM_REL_MARGIN: f64 = 1e-5;
/// Absolute allowance on each logistic output for the shader's f32 `exp`
/// and division (a few ulps of a value ≤ 1).
const SIGMOID_MARGIN: f64 = 1e-5;
/// `fastmath::SIGMOID_Z_LIMIT`: sigmoid_safe clamps its argument here.
const SIGMOID_Z_LIMIT: f64 = 80.0;

/// A closed interval; `lo > hi` never happens for a brick with voxels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
}

impl Interval {
    fn point(v: f64) -> Interval {
        Interval { lo: v, hi: v }
    }

    fn widen(self, by: f64) -> Interval {
        Interval {
            lo: self.lo - by,
            hi: self.hi + by,
        }
    }

    fn clamp(self, lo: f64, hi: f64) -> Interval {
        Interval {
            lo: self.lo.clamp(lo, hi),
            hi: self.hi.clamp(lo, hi),
        }
    }

    /// `self × w`, exact in f64 up to rounding.
    fn scale(self, w: f64) -> Interval {
        if w >= 0.0 {
            Interval {
                lo: self.lo * w,
                hi: self.hi * w,
            }
        } else {
            Interval {
                lo: self.hi * w,
                hi: self.lo * w,
            }
        }
    }

    fn add(self, o: Interval) -> Interval {
        Interval {
            lo: self.lo + o.lo,
            hi: self.hi + o.hi,
        }
    }

    fn max_abs(self) -> f64 {
        self.lo.abs().max(self.hi.abs())
    }
}

/// Per-brick ranges of the raw data, independent of the model and the
/// feature spec: built once per volume.
#[derive(Clone, Debug)]
pub struct BrickRanges {
    dims: [usize; 3],
    side: usize,
    bricks: [usize; 3],
    channels: usize,
    /// Per brick and channel (channel fastest): min / max over the 1-voxel
    /// apron (what the value fetch can interpolate).
    value: Vec<[f32; 2]>,
    /// Same over the 2-voxel apron (the ±1-voxel neighbour fetches).
    neighbour: Vec<[f32; 2]>,
    /// Per brick, channel 0: the largest |f(i + e_a) − f(i − e_a)| (indices
    /// clamped) per axis a over the 1-voxel apron; +inf where not finite.
    diff: Vec<[f32; 3]>,
    /// Per brick: a NaN or infinity within the 2-voxel apron (the shader
    /// maps NaN to 0 and Inf − Inf can appear: no useful bound).
    non_finite: Vec<bool>,
}

impl BrickRanges {
    /// Ranges of `volume` per brick of `side`³ voxels (x fastest, like the
    /// brick grid of the ray caster).
    pub fn new(volume: &Volume, side: u32) -> Result<BrickRanges, PostBoundsError> {
        if !(1..=64).contains(&side) {
            return Err(PostBoundsError::BrickSide(side));
        }
        let side = side as usize;
        let dims = volume.dims();
        let channels = volume.channels();
        let bricks = dims.map(|d| d.div_ceil(side));
        let n_bricks = bricks.iter().product::<usize>();
        let n = volume.voxel_count();
        let data = volume.data();
        let mut value = vec![[0.0f32; 2]; n_bricks * channels];
        let mut neighbour = vec![[0.0f32; 2]; n_bricks * channels];
        let mut non_finite = vec![false; n_bricks];
        let mut field = vec![0.0f32; n];
        for c in 0..channels {
            field
                .par_iter_mut()
                .enumerate()
                .for_each(|(i, v)| *v = data.get_f32(i * channels + c));
            let any_bad = field.par_iter().any(|v| !v.is_finite());
            let reduce = |apron, max: bool| {
                let op = if max { f32::max } else { f32::min };
                let init = if max {
                    f32::NEG_INFINITY
                } else {
                    f32::INFINITY
                };
                brick_reduce(&field, dims, side, apron, init, op)
            };
            let (lo1, hi1) = (reduce(1, false), reduce(1, true));
            let (lo2, hi2) = (reduce(2, false), reduce(2, true));
            for b in 0..n_bricks {
                value[b * channels + c] = [lo1[b], hi1[b]];
                neighbour[b * channels + c] = [lo2[b], hi2[b]];
            }
            if any_bad {
                let bad: Vec<f32> = field
                    .par_iter()
                    .map(|v| f32::from(u8::from(!v.is_finite())))
                    .collect();
                let flags = brick_reduce(&bad, dims, side, 2, 0.0, f32::max);
                for (f, b) in non_finite.iter_mut().zip(flags) {
                    *f |= b > 0.0;
                }
            }
        }
        // Channel 0 differences (the gradient is a scalar-data input).
        field
            .par_iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = data.get_f32(i * channels));
        let mut diff = vec![[0.0f32; 3]; n_bricks];
        let mut d = vec![0.0f32; n];
        let [nx, ny, _] = dims;
        for axis in 0..3 {
            let stride = [1, nx, nx * ny][axis];
            let len = dims[axis];
            d.par_chunks_mut(nx).enumerate().for_each(|(row, out)| {
                let (y, z) = (row % ny, row / ny);
                for (x, o) in out.iter_mut().enumerate() {
                    let i = (z * ny + y) * nx + x;
                    let k = [x, y, z][axis];
                    let up = if k + 1 < len { i + stride } else { i };
                    let down = if k > 0 { i - stride } else { i };
                    let delta = (field[up] - field[down]).abs();
                    *o = if delta.is_finite() {
                        delta
                    } else {
                        f32::INFINITY
                    };
                }
            });
            let m = brick_reduce(&d, dims, side, 1, 0.0, f32::max);
            for (slot, v) in diff.iter_mut().zip(m) {
                slot[axis] = v;
            }
        }
        Ok(BrickRanges {
            dims,
            side,
            bricks,
            channels,
            value,
            neighbour,
            diff,
            non_finite,
        })
    }

    pub fn bricks(&self) -> [usize; 3] {
        self.bricks
    }

    pub fn brick_side(&self) -> usize {
        self.side
    }

    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }
}

/// Per brick (x fastest), `op` over `field` on the brick's voxels plus
/// `apron` voxels each side (clipped to the volume), separably along x, y, z.
fn brick_reduce(
    field: &[f32],
    dims: [usize; 3],
    side: usize,
    apron: usize,
    init: f32,
    op: fn(f32, f32) -> f32,
) -> Vec<f32> {
    let [nx, ny, nz] = dims;
    let [bx, by, bz] = dims.map(|d| d.div_ceil(side));
    let window = |b: usize, len: usize| {
        let lo = (b * side).saturating_sub(apron);
        let hi = (b * side + side + apron).min(len);
        lo..hi
    };
    // x: one row of bricks per (y, z) row of voxels.
    let mut rows = vec![init; bx * ny * nz];
    rows.par_chunks_mut(bx).enumerate().for_each(|(row, out)| {
        let src = &field[row * nx..(row + 1) * nx];
        for (b, o) in out.iter_mut().enumerate() {
            *o = src[window(b, nx)].iter().copied().fold(init, op);
        }
    });
    // y: per z slice, [by][bx].
    let mut slabs = vec![init; bx * by * nz];
    slabs
        .par_chunks_mut(bx * by)
        .enumerate()
        .for_each(|(z, out)| {
            for b in 0..by {
                for y in window(b, ny) {
                    for x in 0..bx {
                        let o = &mut out[b * bx + x];
                        *o = op(*o, rows[(z * ny + y) * bx + x]);
                    }
                }
            }
        });
    // z.
    let mut grid = vec![init; bx * by * bz];
    grid.par_chunks_mut(bx * by)
        .enumerate()
        .for_each(|(b, out)| {
            for z in window(b, nz) {
                for (o, &v) in out.iter_mut().zip(&slabs[z * bx * by..(z + 1) * bx * by]) {
                    *o = op(*o, v);
                }
            }
        });
    grid
}

/// Outward margin on a bank slot's range, relative to its magnitude: the
/// driver's filtering weights (fixed point on some GPUs) and the f32 decode
/// of 16-bit texels.
const BANK_REL_MARGIN: f64 = 1e-4;

/// Per-brick ranges of the feature bank's slots as the POST shader samples
/// them ([`BankBrickRanges::add_image`], one image of four slots at a time,
/// in the bank's packing order).
#[derive(Clone, Debug)]
pub struct BankBrickRanges {
    dims: [usize; 3],
    side: usize,
    /// Per slot, per brick (x fastest): min / max over the 1-voxel apron.
    slots: Vec<Vec<[f32; 2]>>,
    /// Per brick: a non-finite texel within the apron (no useful bound).
    non_finite: Vec<bool>,
}

impl BankBrickRanges {
    pub fn new(dims: [usize; 3], side: u32) -> Result<BankBrickRanges, PostBoundsError> {
        if !(1..=64).contains(&side) {
            return Err(PostBoundsError::BrickSide(side));
        }
        let side = side as usize;
        let n_bricks = dims.map(|d| d.div_ceil(side)).iter().product();
        Ok(BankBrickRanges {
            dims,
            side,
            slots: Vec::new(),
            non_finite: vec![false; n_bricks],
        })
    }

    /// Adds the four slots of one bank image: `texels` as read back (RGBA,
    /// x fastest) in `format`.
    pub fn add_image(
        &mut self,
        texels: &[u8],
        format: super::bank::BankFormat,
    ) -> Result<(), PostBoundsError> {
        let n = self.dims.iter().product::<usize>();
        let bytes = format.bytes_per_slot() as usize;
        if texels.len() != n * 4 * bytes {
            return Err(PostBoundsError::Mismatch(format!(
                "a bank image of {} bytes for {n} RGBA texels of {bytes} bytes each",
                texels.len()
            )));
        }
        let mut field = vec![0.0f32; n];
        for c in 0..4 {
            field.par_iter_mut().enumerate().for_each(|(i, v)| {
                let at = (i * 4 + c) * bytes;
                *v = format.decode(&texels[at..at + bytes]);
            });
            if field.par_iter().any(|v| !v.is_finite()) {
                let bad: Vec<f32> = field
                    .par_iter()
                    .map(|v| f32::from(u8::from(!v.is_finite())))
                    .collect();
                let flags = brick_reduce(&bad, self.dims, self.side, 1, 0.0, f32::max);
                for (f, b) in self.non_finite.iter_mut().zip(flags) {
                    *f |= b > 0.0;
                }
            }
            let lo = brick_reduce(&field, self.dims, self.side, 1, f32::INFINITY, f32::min);
            let hi = brick_reduce(&field, self.dims, self.side, 1, f32::NEG_INFINITY, f32::max);
            self.slots
                .push(lo.into_iter().zip(hi).map(|(l, h)| [l, h]).collect());
        }
        Ok(())
    }

    /// Slots added so far (four per image).
    pub fn slots(&self) -> usize {
        self.slots.len()
    }

    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    pub fn brick_side(&self) -> usize {
        self.side
    }

    fn push_intervals(&self, b: usize, out: &mut Vec<Interval>) {
        for slot in &self.slots {
            let [lo, hi] = slot[b];
            let (lo, hi) = (f64::from(lo), f64::from(hi));
            let by = BANK_REL_MARGIN * lo.abs().max(hi.abs()) + NORM_MARGIN;
            out.push(Interval { lo, hi }.widen(by));
        }
    }
}

/// features.glsl's `normalise` over a raw interval (monotone: clamp of an
/// affine map), widened for the shader's f32 rounding.
fn normalise(raw: [f32; 2], offset: f32, scale: f32) -> Interval {
    let (o, s) = (f64::from(offset), f64::from(scale));
    if !(o.is_finite() && s.is_finite()) {
        return Interval {
            lo: f64::from(NORM_MIN),
            hi: f64::from(NORM_MAX),
        };
    }
    let r = Interval {
        lo: f64::from(raw[0]),
        hi: f64::from(raw[1]),
    };
    let raw_err = RAW_REL_MARGIN * r.max_abs().max(o.abs());
    r.widen(raw_err)
        .add(Interval::point(-o))
        .scale(s)
        .widen(NORM_MARGIN)
        .clamp(f64::from(NORM_MIN), f64::from(NORM_MAX))
}

fn sigmoid(z: f64) -> f64 {
    let z = z.clamp(-SIGMOID_Z_LIMIT, SIGMOID_Z_LIMIT);
    1.0 / (1.0 + (-z).exp())
}

/// `b + Σ w_f x_f` over intervals, widened for f32 summation, then the
/// logistic (monotone), widened for the shader's exp.
fn unit(bias: f32, weights: &[f32], x: &[Interval]) -> Interval {
    let mut z = Interval::point(f64::from(bias));
    let mut magnitude = f64::from(bias).abs();
    for (&w, xi) in weights.iter().zip(x) {
        let w = f64::from(w);
        z = z.add(xi.scale(w));
        magnitude += w.abs() * xi.max_abs();
    }
    let z = z.widen(SUM_REL_MARGIN * (1.0 + magnitude));
    Interval {
        lo: sigmoid(z.lo),
        hi: sigmoid(z.hi),
    }
    .widen(SIGMOID_MARGIN)
    .clamp(0.0, 1.0)
}

/// The feature intervals of brick `b` in `spec`'s order (features.glsl).
fn feature_intervals(
    r: &BrickRanges,
    b: usize,
    spec: &FeatureSpec,
    params: &FeatureParams,
    out: &mut Vec<Interval>,
) {
    out.clear();
    let full = Interval {
        lo: f64::from(NORM_MIN),
        hi: f64::from(NORM_MAX),
    };
    let bad = r.non_finite[b];
    let norm = |raw: [f32; 2], c: usize| {
        if bad {
            full
        } else {
            normalise(raw, params.norm_offset[c], params.norm_scale[c])
        }
    };
    let cs = r.channels;
    if spec.inputs.value {
        for c in 0..cs {
            out.push(norm(r.value[b * cs + c], c));
        }
    }
    let nb0 = norm(r.neighbour[b * cs], 0);
    if spec.inputs.gradient {
        // sqrt(Σ_a (Δ_a h_a)²) × gradient_scale, Δ_a ∈ [−d_a, d_a].
        let scale = f64::from(params.norm_scale[0]).abs();
        let raw = r.neighbour[b * cs];
        let raw_range = f64::from(raw[1]) - f64::from(raw[0]);
        let mut sq = 0.0;
        for a in 0..3 {
            let by_range = nb0.hi - nb0.lo;
            let by_diff = scale * (f64::from(r.diff[b][a]) + GRADIENT_WEIGHT_MISMATCH * raw_range)
                + 2.0 * NORM_MARGIN;
            let d = if bad || !by_diff.is_finite() {
                by_range
            } else {
                by_range.min(by_diff)
            };
            let g = d * f64::from(params.half_inv_spacing[a]).abs();
            sq += g * g;
        }
        let g = sq.sqrt() * f64::from(params.half_inv_spacing[3]).abs();
        out.push(Interval {
            lo: 0.0,
            hi: g * (1.0 + SUM_REL_MARGIN) + NORM_MARGIN,
        });
    }
    if spec.inputs.neighbors {
        for _ in 0..6 {
            for c in 0..cs {
                out.push(norm(r.neighbour[b * cs + c], c));
            }
        }
    }
    if spec.inputs.position.is_some() {
        let [bx, by, _] = r.bricks;
        let brick = [b % bx, (b / bx) % by, b / (bx * by)];
        // Continuous voxel coordinate of a sample in the brick, clamped like
        // the shader: v = clamp(tc × dims − 0.5, 0, dims − 1).
        let v: [Interval; 3] = std::array::from_fn(|a| {
            let lo = (brick[a] * r.side) as f64 - 0.5;
            let hi = ((brick[a] + 1) * r.side) as f64 - 0.5;
            Interval { lo, hi }
                .widen(POSITION_MARGIN_VOXELS)
                .clamp(0.0, (r.dims[a] - 1) as f64)
        });
        for row in &params.position_from_voxel {
            let mut p = Interval::point(f64::from(row[3]));
            let mut magnitude = f64::from(row[3]).abs();
            for (a, va) in v.iter().enumerate() {
                p = p.add(va.scale(f64::from(row[a])));
                magnitude += f64::from(row[a]).abs() * va.max_abs();
            }
            out.push(p.widen(SUM_REL_MARGIN * (1.0 + magnitude)));
        }
    }
}

/// Per brick (x fastest), `[lo, hi]` of the certainty `mlp` gives any POST
/// ray sample in it (as f32, clamped to [0, 1]). `params` are the feature
/// constants the shader gets (`gpu::classify::feature_params_for`).
///
/// With `bank` (a bank model), `mlp` takes the shader's inputs: the
/// paper's inputs of `spec`, then the bank's slots in packing order
/// (`gpu::bank::gpu_input_order`, padding slots with weight 0).
pub fn mlp_certainty_bounds(
    ranges: &BrickRanges,
    bank: Option<&BankBrickRanges>,
    spec: &FeatureSpec,
    params: &FeatureParams,
    mlp: &Mlp,
) -> Result<Vec<[f32; 2]>, PostBoundsError> {
    if spec.channels != ranges.channels {
        return Err(PostBoundsError::Mismatch(format!(
            "the feature spec has {} channel(s), the brick ranges {}",
            spec.channels, ranges.channels
        )));
    }
    let n_features = match bank {
        Some(bank) => {
            if bank.dims != ranges.dims || bank.side != ranges.side {
                return Err(PostBoundsError::Mismatch(format!(
                    "bank ranges for {:?} voxels in {}³ bricks, volume ranges for {:?} in {}³",
                    bank.dims, bank.side, ranges.dims, ranges.side
                )));
            }
            let i = spec.inputs;
            let c = spec.channels;
            usize::from(i.value) * c
                + usize::from(i.gradient)
                + usize::from(i.neighbors) * 6 * c
                + usize::from(i.position.is_some()) * 3
                + bank.slots()
        }
        None => spec.len(),
    };
    if mlp.n_inputs() != n_features {
        return Err(PostBoundsError::Mismatch(format!(
            "the MLP takes {} inputs, the shader has {n_features}",
            mlp.n_inputs()
        )));
    }
    let params_dims = params.dims.map(|d| d as usize);
    if params_dims[..3] != ranges.dims {
        return Err(PostBoundsError::Mismatch(format!(
            "feature params for {:?} voxels, brick ranges for {:?}",
            &params_dims[..3],
            ranges.dims
        )));
    }
    let n_bricks = ranges.non_finite.len();
    let (w1, b1, w2, b2) = (mlp.w1(), mlp.b1(), mlp.w2(), mlp.b2());
    let finite = mlp.parameters().iter().all(|w| w.is_finite());
    let bounds = (0..n_bricks)
        .into_par_iter()
        .map_init(
            || (Vec::with_capacity(n_features), Vec::with_capacity(w2.len())),
            |(x, hidden), b| {
                if !finite || bank.is_some_and(|k| k.non_finite[b]) {
                    // Inf − Inf sums are NaN, which the shader maps to 0.
                    return [0.0, 1.0];
                }
                feature_intervals(ranges, b, spec, params, x);
                if let Some(bank) = bank {
                    bank.push_intervals(b, x);
                }
                hidden.clear();
                for (h, &bias) in b1.iter().enumerate() {
                    let row = &w1[h * n_features..(h + 1) * n_features];
                    hidden.push(unit(bias, row, x));
                }
                let c = unit(b2, w2, hidden);
                // f32 outward: lo rounds down, hi up.
                [next_down(c.lo), next_up(c.hi)]
            },
        )
        .collect();
    Ok(bounds)
}

fn next_down(v: f64) -> f32 {
    let f = v as f32;
    if f64::from(f) > v {
        f.next_down().max(0.0)
    } else {
        f
    }
}

fn next_up(v: f64) -> f32 {
    let f = v as f32;
    if f64::from(f) < v {
        f.next_up().min(1.0)
    } else {
        f
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classify::mlp::MlpParams;
    use crate::features::Inputs;
    use crate::volume::phantom::{generate, PhantomParams};

    /// features.glsl / raycast_main.glsl (MODE_POST) at continuous voxel
    /// coordinate `v` (voxel i's centre at i), on the CPU in f32.
    fn shader_features(
        volume: &Volume,
        spec: &FeatureSpec,
        p: &FeatureParams,
        v: [f32; 3],
    ) -> Vec<f32> {
        let dims = volume.dims();
        let sample = |q: [f32; 3]| {
            // Clamp-to-edge trilinear: coordinates clamp to [0, n − 1].
            let q: [f32; 3] = std::array::from_fn(|a| q[a].clamp(0.0, (dims[a] - 1) as f32));
            let i0: [usize; 3] = std::array::from_fn(|a| q[a].floor() as usize);
            let t: [f32; 3] = std::array::from_fn(|a| q[a] - i0[a] as f32);
            let mut acc = 0.0f32;
            for corner in 0..8 {
                let mut w = 1.0f32;
                let mut idx = [0usize; 3];
                for a in 0..3 {
                    let up = corner >> a & 1 == 1;
                    idx[a] = (i0[a] + usize::from(up)).min(dims[a] - 1);
                    w *= if up { t[a] } else { 1.0 - t[a] };
                }
                acc += w * volume.get(idx[0], idx[1], idx[2], 0);
            }
            let s = (acc - p.norm_offset[0]) * p.norm_scale[0];
            if s.is_nan() {
                0.0
            } else {
                s.clamp(NORM_MIN, NORM_MAX)
            }
        };
        let centre = sample(v);
        let nb: Vec<f32> = (0..6)
            .map(|j| {
                let mut q = v;
                q[j / 2] += if j % 2 == 0 { -1.0 } else { 1.0 };
                sample(q)
            })
            .collect();
        let mut f = Vec::new();
        if spec.inputs.value {
            f.push(centre);
        }
        if spec.inputs.gradient {
            let h = p.half_inv_spacing;
            let g: [f32; 3] = std::array::from_fn(|a| (nb[2 * a + 1] - nb[2 * a]) * h[a]);
            f.push((g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt() * h[3]);
        }
        if spec.inputs.neighbors {
            f.extend_from_slice(&nb);
        }
        if spec.inputs.position.is_some() {
            let vc: [f32; 3] = std::array::from_fn(|a| v[a].clamp(0.0, (dims[a] - 1) as f32));
            for m in &p.position_from_voxel {
                f.push(m[0] * vc[0] + m[1] * vc[1] + m[2] * vc[2] + m[3]);
            }
        }
        f
    }

    /// An 11-3-1 net reading value, neighbours, gradient and position.
    fn net() -> Mlp {
        let n = 11;
        let mut w1 = vec![0.0f32; 3 * n];
        w1[0] = 8.0;
        w1[2..8].fill(8.0 / 6.0);
        w1[n + 1] = 3.0; // gradient
        w1[n + 8] = 2.0; // pos-x
        w1[2 * n + 10] = -2.0; // pos-z
        w1[2 * n] = 1.5;
        Mlp::from_weights(
            n,
            &w1,
            &[-3.0, -1.0, 0.5],
            &[9.0, 1.5, -1.0],
            -4.5,
            MlpParams::default(),
        )
        .expect("weights")
    }

    #[test]
    fn bounds_hold_at_random_samples_and_decide_many_bricks() {
        let size = 68; // not a multiple of the brick side: partial bricks
        let phantom = generate(&PhantomParams {
            size,
            ..PhantomParams::default()
        })
        .expect("phantom");
        let volume = phantom.volume;
        let spec = FeatureSpec::for_volume(&volume, Inputs::all(1)).expect("spec");
        let params = crate::gpu::classify::feature_params_for(
            &spec,
            volume.dims(),
            volume.spacing_mm(),
            &volume.world_from_voxel(),
            [1.0, 0.0],
        );
        let ranges = BrickRanges::new(&volume, 8).expect("ranges");
        let mlp = net();
        let bounds = mlp_certainty_bounds(&ranges, None, &spec, &params, &mlp).expect("bounds");
        let [bx, by, bz] = ranges.bricks();
        assert_eq!(bounds.len(), bx * by * bz);
        // A fixed LCG: reproducible without a dependency.
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut uniform = || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1);
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        let mut worst = 0.0f32;
        for (b, bound) in bounds.iter().enumerate() {
            let brick = [b % bx, (b / bx) % by, b / (bx * by)];
            for _ in 0..48 {
                // The brick's box in voxel coordinates: [8b − ½, 8b + 8 − ½).
                let v: [f32; 3] =
                    std::array::from_fn(|a| (brick[a] * 8) as f32 - 0.5 + 8.0 * uniform());
                let c = mlp.predict_one(&shader_features(&volume, &spec, &params, v));
                assert!(
                    c >= bound[0] && c <= bound[1],
                    "brick {brick:?} at {v:?}: certainty {c} outside {bound:?}"
                );
                worst = worst.max(bound[1] - bound[0]);
            }
        }
        // Not a vacuous [0, 1] everywhere: the phantom's background and
        // bright interior are decided per brick.
        let empty = bounds.iter().filter(|b| b[1] <= 0.4).count();
        let full = bounds.iter().filter(|b| b[0] >= 0.8).count();
        eprintln!("{empty} empty, {full} full of {}", bounds.len());

        assert!(
            empty * 4 >= bounds.len(),
            "{empty} of {} bricks below 0.4",
            bounds.len()
        );
        assert!(
            full * 20 >= bounds.len(),
            "{full} of {} bricks above 0.8",
            bounds.len()
        );
        assert!(worst > 0.0);
    }

    #[test]
    fn non_finite_voxels_widen_their_bricks_only() {
        let mut values = vec![0.2f32; 16 * 16 * 16];
        values[3] = f32::NAN;
        let volume = Volume::from_f32([16, 16, 16], [1.0; 3], values).expect("volume");
        let ranges = BrickRanges::new(&volume, 8).expect("ranges");
        assert!(ranges.non_finite[0]);
        assert!(!ranges.non_finite[7]);
        assert_eq!(ranges.value[7], [0.2, 0.2]);
        assert_eq!(ranges.diff[7], [0.0; 3]);
        assert!(matches!(
            BrickRanges::new(&volume, 0),
            Err(PostBoundsError::BrickSide(0))
        ));
    }
}
