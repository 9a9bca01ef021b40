//! The multi-scale feature bank: ilastik-style filter responses at scales
//! given in millimetres, beside (or instead of) the paper's local inputs.
//!
//! Groups, each evaluated at every scale σ (mm) of the spec, on the
//! normalised value n (scalar data) or on the luminance of the normalised
//! channels (RGB; the smoothed value is per channel there):
//!
//! | group | features per scale | definition |
//! |---|---|---|
//! | `smooth` | 1 (RGB: 3) | G_σ ∗ n |
//! | `gradient-magnitude` | 1 | σ·‖∇(G_σ ∗ n)‖ (per mm) |
//! | `laplacian` | 1 | σ²·Δ(G_σ ∗ n) |
//! | `hessian` | 3 | σ²·eigenvalues of ∇∇ᵀ(G_σ ∗ n), descending |
//! | `structure-tensor` | 3 | σ²·eigenvalues of G_{σ/2} ∗ (∇G_σ ∗ n)(∇G_σ ∗ n)ᵀ, descending |
//! | `dog` | 1 | G_{0.66σ} ∗ n − G_σ ∗ n |
//!
//! Derivatives are Gaussian-derivative kernels (see [`super::filters`]),
//! converted to per-mm with the spacing of each axis, and scale-normalised
//! (σ^order) so that responses are comparable across scales. The inner and
//! outer scales of the structure tensor follow ilastik (σ and σ/2).
//!
//! Order in the feature vector: group by group in the order above, scale by
//! scale within a group, component by component within a scale. Each bank
//! feature is then normalised with its own affine from the training
//! volume's 1st/99th percentiles (clamped as the channel normalisation is),
//! recorded in the spec, so learners see comparable ranges.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::eigen::eigenvalues_sym3_f32;
use super::filters::{convolve_axis, kernel_radius, Kernel};
use super::fused_x::{x_pass_with_products, Product};
use super::{ChannelNorm, FeatureError, LUMINANCE};
use crate::volume::IntensityStats;

/// One family of filter responses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BankGroup {
    Smooth,
    GradientMagnitude,
    Laplacian,
    Hessian,
    StructureTensor,
    Dog,
}

impl BankGroup {
    pub const ALL: [BankGroup; 6] = [
        BankGroup::Smooth,
        BankGroup::GradientMagnitude,
        BankGroup::Laplacian,
        BankGroup::Hessian,
        BankGroup::StructureTensor,
        BankGroup::Dog,
    ];

    /// The name used on the command line and in model files.
    pub fn name(self) -> &'static str {
        match self {
            BankGroup::Smooth => "smooth",
            BankGroup::GradientMagnitude => "gradient-magnitude",
            BankGroup::Laplacian => "laplacian",
            BankGroup::Hessian => "hessian",
            BankGroup::StructureTensor => "structure-tensor",
            BankGroup::Dog => "dog",
        }
    }

    /// Short name for feature names (`log@1.6`).
    fn short(self) -> &'static str {
        match self {
            BankGroup::Smooth => "smooth",
            BankGroup::GradientMagnitude => "gradmag",
            BankGroup::Laplacian => "log",
            BankGroup::Hessian => "hess",
            BankGroup::StructureTensor => "st",
            BankGroup::Dog => "dog",
        }
    }

    /// Parses a group name or one of its aliases.
    pub fn parse(name: &str) -> Option<BankGroup> {
        Some(match name {
            "smooth" | "smoothed" | "gaussian" => BankGroup::Smooth,
            "gradient-magnitude" | "gradmag" | "gaussian-gradient" => BankGroup::GradientMagnitude,
            "laplacian" | "log" => BankGroup::Laplacian,
            "hessian" | "hessian-eigenvalues" => BankGroup::Hessian,
            "structure-tensor" | "st" | "structure-tensor-eigenvalues" => {
                BankGroup::StructureTensor
            }
            "dog" | "difference-of-gaussians" => BankGroup::Dog,
            _ => return None,
        })
    }

    /// Features this group contributes per scale.
    pub fn per_scale(self, channels: usize) -> usize {
        match self {
            BankGroup::Smooth => channels,
            BankGroup::Hessian | BankGroup::StructureTensor => 3,
            _ => 1,
        }
    }
}

/// The groups `bank` stands for on the command line: smoothed value,
/// gradient magnitude, Laplacian of Gaussian and Hessian eigenvalues (with
/// the paper's value: 31 inputs for scalar data at the default scales).
pub const DEFAULT_GROUPS: [BankGroup; 4] = [
    BankGroup::Smooth,
    BankGroup::GradientMagnitude,
    BankGroup::Laplacian,
    BankGroup::Hessian,
];

/// Default scales in mm (ilastik's default set from 0.7 up, in mm).
pub const DEFAULT_SCALES_MM: [f32; 5] = [0.7, 1.0, 1.6, 3.5, 5.0];

/// Largest scale accepted (mm): beyond it every feature is the volume mean.
pub const MAX_SCALE_MM: f32 = 1000.0;
/// Most scales in one spec.
pub const MAX_SCALES: usize = 16;

/// DoG's inner scale as a fraction of σ (ilastik's 0.66).
pub(crate) const DOG_INNER: f64 = 0.66;
/// The structure tensor's outer (integration) scale as a fraction of σ.
pub(crate) const ST_OUTER: f64 = 0.5;

/// Which bank features a spec holds, and their normalisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BankSpec {
    /// Sorted, without repeats.
    pub groups: Vec<BankGroup>,
    /// Ascending, without repeats, each in (0, MAX_SCALE_MM].
    pub scales_mm: Vec<f32>,
    /// One per bank feature (empty until fitted to a training volume).
    pub norm: Vec<ChannelNorm>,
}

impl BankSpec {
    /// A bank of `groups` at `scales_mm` (sorted and de-duplicated here),
    /// not yet normalised.
    pub fn new(groups: &[BankGroup], scales_mm: &[f32]) -> Result<BankSpec, FeatureError> {
        let mut groups = groups.to_vec();
        groups.sort();
        groups.dedup();
        let mut scales_mm = scales_mm.to_vec();
        check_scales(&scales_mm)?;
        scales_mm.sort_by(f32::total_cmp);
        scales_mm.dedup();
        Ok(BankSpec {
            groups,
            scales_mm,
            norm: Vec::new(),
        })
    }

    /// Number of bank features for data with `channels` channels.
    pub fn len(&self, channels: usize) -> usize {
        self.groups
            .iter()
            .map(|g| g.per_scale(channels))
            .sum::<usize>()
            * self.scales_mm.len()
    }

    pub fn is_empty(&self) -> bool {
        self.groups.is_empty() || self.scales_mm.is_empty()
    }

    /// Feature names in order, e.g. `smooth@0.7`, `hess2@1.6`, `smooth.g@1`.
    pub fn names(&self, channels: usize) -> Vec<String> {
        const RGB: [&str; 3] = ["r", "g", "b"];
        let mut names = Vec::new();
        for &g in &self.groups {
            for &s in &self.scales_mm {
                let n = g.per_scale(channels);
                let base = g.short();
                names.extend((0..n).map(|c| match (g, n) {
                    (_, 1) => format!("{base}@{s}"),
                    (BankGroup::Smooth, _) => format!("{base}.{}@{s}", RGB[c % 3]),
                    _ => format!("{base}{}@{s}", c + 1),
                }));
            }
        }
        names
    }

    /// Checks a bank read from a model file.
    pub fn validate(&self, channels: usize) -> Result<(), FeatureError> {
        let bad = |why: String| Err(FeatureError::InvalidSpec(format!("feature bank: {why}")));
        if self.is_empty() {
            return bad("no groups or no scales".into());
        }
        check_scales(&self.scales_mm)?;
        if self.scales_mm.windows(2).any(|w| w[0] >= w[1]) {
            return bad(format!("scales {:?} are not ascending", self.scales_mm));
        }
        if self.groups.windows(2).any(|w| w[0] >= w[1]) {
            return bad("groups are not sorted or repeat".into());
        }
        if self.norm.len() != self.len(channels) {
            return bad(format!(
                "{} normalisations for {} features",
                self.norm.len(),
                self.len(channels)
            ));
        }
        if self
            .norm
            .iter()
            .any(|n| !(n.offset.is_finite() && n.scale.is_finite() && n.scale > 0.0))
        {
            return bad("a normalisation is not finite".into());
        }
        Ok(())
    }

    /// Voxels of halo a brick needs on each axis for its interior to get
    /// exactly the whole volume's features.
    pub fn halo_voxels(&self, spacing_mm: [f32; 3], volume_dims: [usize; 3]) -> [usize; 3] {
        let mut halo = [0usize; 3];
        for &s in &self.scales_mm {
            for a in 0..3 {
                let sv = f64::from(s) / f64::from(spacing_mm[a]);
                let mut r = kernel_radius(sv, volume_dims[a]);
                if self.groups.contains(&BankGroup::StructureTensor) {
                    r += kernel_radius(sv * ST_OUTER, volume_dims[a]);
                }
                halo[a] = halo[a].max(r);
            }
        }
        halo
    }

    /// Fits the per-feature normalisation to raw responses of the training
    /// volume (as [`BankSpec::compute_raw`] returns them).
    pub fn fit_norm(&mut self, raw: &[Vec<f32>]) {
        self.norm = raw.par_iter().map(|plane| norm_of(plane)).collect();
    }

    /// Raw (not yet normalised) responses on a grid of `dims` voxels
    /// (x fastest) from the normalised channel planes `channels` (one for
    /// scalar data, three for RGB). `volume_dims` are those of the whole
    /// volume the grid belongs to (they fix the kernel radii).
    pub fn compute_raw(
        &self,
        channels: &[&[f32]],
        dims: [usize; 3],
        spacing_mm: [f32; 3],
        volume_dims: [usize; 3],
    ) -> Vec<Vec<f32>> {
        let n: usize = dims.iter().product();
        assert!(channels.iter().all(|c| c.len() == n), "plane sizes");
        let lum_owned;
        let lum: &[f32] = if channels.len() == 1 {
            channels[0]
        } else {
            lum_owned = luminance(channels);
            &lum_owned
        };
        // Per scale, every derivative the groups need is filtered once
        // (shared z and y passes), then each group combines them pointwise.
        let mut per_group: Vec<Vec<Vec<f32>>> = vec![Vec::new(); self.groups.len()];
        let mut pool = Pool::default();
        let has = |g: BankGroup| self.groups.contains(&g);
        for &s in &self.scales_mm {
            let f = Filters::new(dims, spacing_mm, volume_dims, f64::from(s));
            let mut orders: Vec<[usize; 3]> = Vec::new();
            if has(BankGroup::Dog) || (has(BankGroup::Smooth) && channels.len() == 1) {
                orders.push([0, 0, 0]);
            }
            if has(BankGroup::GradientMagnitude) || has(BankGroup::StructureTensor) {
                orders.extend([[1, 0, 0], [0, 1, 0], [0, 0, 1]]);
            }
            if has(BankGroup::Laplacian) || has(BankGroup::Hessian) {
                orders.extend([[2, 0, 0], [0, 2, 0], [0, 0, 2]]);
            }
            if has(BankGroup::Hessian) {
                orders.extend([[1, 1, 0], [1, 0, 1], [0, 1, 1]]);
            }
            let idx = |o: [usize; 3]| -> usize {
                orders
                    .iter()
                    .position(|&x| x == o)
                    .expect("derivative filtered")
            };
            // What the fused x pass writes: the groups' outputs, and the
            // derivative planes that the structure tensor and the DoG filter
            // further (each derivative once).
            let mut products: Vec<Product> = Vec::new();
            let mut product = |p: Product| -> usize {
                products.iter().position(|&q| q == p).unwrap_or_else(|| {
                    products.push(p);
                    products.len() - 1
                })
            };
            let g1 = || [[1, 0, 0], [0, 1, 0], [0, 0, 1]].map(idx);
            let at_of: Vec<Vec<usize>> = self
                .groups
                .iter()
                .map(|&g| match g {
                    BankGroup::Smooth if channels.len() == 1 => {
                        vec![product(Product::Derivative(idx([0, 0, 0])))]
                    }
                    BankGroup::Smooth => Vec::new(),
                    BankGroup::GradientMagnitude => {
                        vec![product(Product::GradientMagnitude(g1()))]
                    }
                    BankGroup::Laplacian => vec![product(Product::Laplacian(
                        [[2, 0, 0], [0, 2, 0], [0, 0, 2]].map(idx),
                    ))],
                    BankGroup::Hessian => vec![product(Product::HessianEigen(
                        [
                            [2, 0, 0],
                            [0, 2, 0],
                            [0, 0, 2],
                            [1, 1, 0],
                            [1, 0, 1],
                            [0, 1, 1],
                        ]
                        .map(idx),
                    ))],
                    BankGroup::StructureTensor => g1()
                        .iter()
                        .map(|&i| product(Product::Derivative(i)))
                        .collect(),
                    BankGroup::Dog => vec![product(Product::Derivative(idx([0, 0, 0])))],
                })
                .collect();
            let first_plane: Vec<usize> = products
                .iter()
                .scan(0, |at, p| {
                    let first = *at;
                    *at += p.planes();
                    Some(first)
                })
                .collect();
            let mut planes = f.derivative_products(lum, &orders, &products, &mut pool);
            let k = f.sigma_per_spacing;
            // Groups that filter the derivatives further read them first;
            // the others then move their planes out.
            for (gi, &g) in self.groups.iter().enumerate() {
                let plane = |j: usize| -> &[f32] { &planes[first_plane[at_of[gi][j]]] };
                let out = &mut per_group[gi];
                match g {
                    BankGroup::Smooth if channels.len() == 1 => {}
                    BankGroup::Smooth => {
                        for c in channels {
                            out.push(f.apply(c, [0, 0, 0]));
                        }
                    }
                    BankGroup::StructureTensor => {
                        let g3 = [plane(0), plane(1), plane(2)];
                        let outer =
                            Filters::new(dims, spacing_mm, volume_dims, f64::from(s) * ST_OUTER);
                        let pairs = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)];
                        let t: Vec<Vec<f32>> = pairs
                            .iter()
                            .map(|&(p, q)| {
                                let prod = pointwise(n, |j| (k[p] * g3[p][j]) * (k[q] * g3[q][j]));
                                outer.apply(&prod, [0, 0, 0])
                            })
                            .collect();
                        let t6: [&[f32]; 6] = std::array::from_fn(|p| t[p].as_slice());
                        out.extend(eigen_planes(t6, [1.0; 6]));
                    }
                    BankGroup::Dog => {
                        let inner =
                            Filters::new(dims, spacing_mm, volume_dims, f64::from(s) * DOG_INNER);
                        let a = inner.apply(lum, [0, 0, 0]);
                        let b = plane(0);
                        out.push(pointwise(n, |j| a[j] - b[j]));
                    }
                    BankGroup::GradientMagnitude | BankGroup::Laplacian | BankGroup::Hessian => {}
                }
            }
            for (gi, &g) in self.groups.iter().enumerate() {
                let moved = match g {
                    BankGroup::Smooth if channels.len() == 1 => 1,
                    BankGroup::GradientMagnitude | BankGroup::Laplacian => 1,
                    BankGroup::Hessian => 3,
                    _ => 0,
                };
                if moved > 0 {
                    let first = first_plane[at_of[gi][0]];
                    for plane in &mut planes[first..first + moved] {
                        per_group[gi].push(std::mem::take(plane));
                    }
                }
            }
            pool.give(planes.into_iter().filter(|p| !p.is_empty()));
        }
        per_group.into_iter().flatten().collect()
    }

    /// Applies the fitted normalisation to raw responses, in place.
    pub fn normalise(&self, raw: &mut [Vec<f32>]) {
        assert_eq!(raw.len(), self.norm.len(), "one normalisation per feature");
        raw.par_iter_mut().zip(&self.norm).for_each(|(plane, &nm)| {
            plane.iter_mut().for_each(|v| *v = nm.apply(*v));
        });
    }
}

fn check_scales(scales_mm: &[f32]) -> Result<(), FeatureError> {
    if scales_mm.is_empty() || scales_mm.len() > MAX_SCALES {
        return Err(FeatureError::InvalidSpec(format!(
            "{} scales (1 to {MAX_SCALES})",
            scales_mm.len()
        )));
    }
    if let Some(s) = scales_mm
        .iter()
        .find(|s| !(s.is_finite() && **s > 0.0 && **s <= MAX_SCALE_MM))
    {
        return Err(FeatureError::InvalidSpec(format!(
            "scale {s} mm (scales are in mm, > 0 and ≤ {MAX_SCALE_MM})"
        )));
    }
    Ok(())
}

/// Normalisation of one feature plane from its percentiles (a strided
/// subsample of at most 2^18 values: deterministic, and the percentiles of
/// smooth responses barely move with more).
fn norm_of(plane: &[f32]) -> ChannelNorm {
    let step = plane.len().div_ceil(1 << 18).max(1);
    let mut v: Vec<f32> = plane
        .iter()
        .step_by(step)
        .copied()
        .filter(|x| x.is_finite())
        .collect();
    if v.is_empty() {
        return ChannelNorm {
            offset: 0.0,
            scale: 1.0,
        };
    }
    let at = |v: &mut Vec<f32>, q: f64| -> f64 {
        let k = ((v.len() - 1) as f64 * q).round() as usize;
        f64::from(*v.select_nth_unstable_by(k, f32::total_cmp).1)
    };
    let stats = IntensityStats {
        min: at(&mut v, 0.0),
        max: at(&mut v, 1.0),
        p01: at(&mut v, 0.01),
        p99: at(&mut v, 0.99),
        mean: 0.0,
        std: 0.0,
        non_finite: 0,
    };
    ChannelNorm::from_stats(&stats)
}

fn luminance(ch: &[&[f32]]) -> Vec<f32> {
    let mut out = vec![0.0f32; ch[0].len()];
    out.par_chunks_mut(1 << 14).enumerate().for_each(|(k, o)| {
        let s = k << 14;
        for (i, o) in o.iter_mut().enumerate() {
            let j = s + i;
            *o = (LUMINANCE[0] * ch[0][j] + LUMINANCE[1] * ch[1][j]) + LUMINANCE[2] * ch[2][j];
        }
    });
    out
}

/// Gaussian-derivative kernels of one scale on one grid.
struct Filters {
    dims: [usize; 3],
    /// kernels[axis][order]
    kernels: [[Kernel; 3]; 3],
    /// Per-axis factor turning a per-voxel derivative into per-mm and
    /// scale-normalising it: σ_mm / spacing_a.
    sigma_per_spacing: [f32; 3],
}

impl Filters {
    fn new(
        dims: [usize; 3],
        spacing_mm: [f32; 3],
        volume_dims: [usize; 3],
        sigma_mm: f64,
    ) -> Filters {
        let k = |a: usize| {
            let sv = sigma_mm / f64::from(spacing_mm[a]);
            [0, 1, 2].map(|o| Kernel::gaussian(o, sv, volume_dims[a]))
        };
        Filters {
            dims,
            kernels: [k(0), k(1), k(2)],
            sigma_per_spacing: spacing_mm.map(|s| (sigma_mm / f64::from(s)) as f32),
        }
    }

    /// The response to derivative orders `[ox, oy, oz]`, in voxel units.
    fn apply(&self, src: &[f32], orders: [usize; 3]) -> Vec<f32> {
        let mut a = vec![0.0f32; src.len()];
        let mut b = vec![0.0f32; src.len()];
        convolve_axis(src, self.dims, &self.kernels[2][orders[2]], 2, &mut a);
        convolve_axis(&a, self.dims, &self.kernels[1][orders[1]], 1, &mut b);
        convolve_axis(&b, self.dims, &self.kernels[0][orders[0]], 0, &mut a);
        a
    }

    /// The z and y passes once per distinct (z, y) order pair, then the x
    /// pass fused with `products` (see [`super::fused_x`]): the products'
    /// planes, in order. Buffers come from and go back to `pool` (every
    /// element of a pass's output is written, so recycled buffers need no
    /// clearing): fresh planes cost a page fault per 4 KiB.
    fn derivative_products(
        &self,
        src: &[f32],
        wanted: &[[usize; 3]],
        products: &[Product],
        pool: &mut Pool,
    ) -> Vec<Vec<f32>> {
        let mut z_pass: Vec<(usize, Vec<f32>)> = Vec::new();
        for o in wanted {
            if !z_pass.iter().any(|(k, _)| *k == o[2]) {
                let mut t = pool.take(src.len());
                convolve_axis(src, self.dims, &self.kernels[2][o[2]], 2, &mut t);
                z_pass.push((o[2], t));
            }
        }
        let mut zy_pass: Vec<((usize, usize), Vec<f32>)> = Vec::new();
        for o in wanted {
            if !zy_pass.iter().any(|(k, _)| *k == (o[2], o[1])) {
                let z = &z_pass.iter().find(|(k, _)| *k == o[2]).expect("z pass").1;
                let mut t = pool.take(src.len());
                convolve_axis(z, self.dims, &self.kernels[1][o[1]], 1, &mut t);
                zy_pass.push(((o[2], o[1]), t));
            }
        }
        pool.give(z_pass.into_iter().map(|(_, v)| v));
        let source_of: Vec<usize> = wanted
            .iter()
            .map(|o| {
                zy_pass
                    .iter()
                    .position(|(k, _)| *k == (o[2], o[1]))
                    .expect("zy pass")
            })
            .collect();
        let sources: Vec<&[f32]> = zy_pass.iter().map(|(_, v)| v.as_slice()).collect();
        let x_kernels: Vec<&Kernel> = wanted.iter().map(|o| &self.kernels[0][o[0]]).collect();
        let count: usize = products.iter().map(|p| p.planes()).sum();
        let mut out: Vec<Vec<f32>> = (0..count).map(|_| pool.take(src.len())).collect();
        x_pass_with_products(
            self.dims,
            &sources,
            &source_of,
            &x_kernels,
            self.sigma_per_spacing,
            products,
            &mut out,
        );
        pool.give(zy_pass.into_iter().map(|(_, v)| v));
        out
    }
}

/// Reusable plane buffers for the filter passes.
#[derive(Default)]
struct Pool(Vec<Vec<f32>>);

impl Pool {
    /// A buffer of `n` values with unspecified contents.
    fn take(&mut self, n: usize) -> Vec<f32> {
        match self.0.iter().position(|v| v.len() == n) {
            Some(i) => self.0.swap_remove(i),
            None => vec![0.0f32; n],
        }
    }

    fn give(&mut self, bufs: impl IntoIterator<Item = Vec<f32>>) {
        self.0.extend(bufs);
    }
}

/// Descending eigenvalues of every voxel's symmetric matrix, given as six
/// planes (xx, yy, zz, xy, xz, yz) scaled by `factor`, as three planes.
fn eigen_planes(m: [&[f32]; 6], factor: [f32; 6]) -> Vec<Vec<f32>> {
    let n = m[0].len();
    let mut out = vec![vec![0.0f32; n]; 3];
    let [l0, l1, l2] = &mut out[..] else {
        unreachable!("three planes")
    };
    const CHUNK: usize = 1 << 12;
    l0.par_chunks_mut(CHUNK)
        .zip(l1.par_chunks_mut(CHUNK))
        .zip(l2.par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(|(k, ((a, b), c))| {
            let s = k * CHUNK;
            let part = m.map(|p| &p[s..s + a.len()]);
            eigenvalues_sym3_f32(part, factor, [a, b, c]);
        });
    out
}

/// `f(j)` for every voxel j < n, in parallel.
fn pointwise(n: usize, f: impl Fn(usize) -> f32 + Sync) -> Vec<f32> {
    let mut out = vec![0.0f32; n];
    out.par_chunks_mut(1 << 14).enumerate().for_each(|(k, o)| {
        let s = k << 14;
        for (i, o) in o.iter_mut().enumerate() {
            *o = f(s + i);
        }
    });
    out
}
