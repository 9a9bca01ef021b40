//! Fast batched RBF decision over feature-major (SoA) voxels, plus the small
//! vectorisable `exp2` it needs.
//!
//! Layout: lanes are voxels (16 per block, contiguous in the SoA input), and
//! each pass over the features updates 8 support vectors at once, so one load
//! of a voxel row feeds 8 FMAs (register blocking; 8 accumulators of 16 lanes
//! fill 8 AVX-512 or 16 AVX2 registers). The distance uses the
//! expanded form with everything folded into base-2 exponents:
//! log2 K(x, s) = −γ log2(e) (‖x'‖² + ‖s'‖² − 2 x'·s') where x' = x − c and
//! s' = s − c are taken relative to the support-vector centroid c (smaller
//! norms, less cancellation in f32). The exponent is clamped at 0 so a
//! rounding-negative distance can never give K > 1.
//!
//! Accuracy: f32 throughout; the exponent carries an absolute rounding error of
//! about 4 ε_f32 · γ · log2(e) · (‖x'‖² + ‖s'‖²), so for normalised features and
//! moderate γ the decision agrees with the f64 reference to ~1e-5 relative.
//! Where that bound exceeds [`MAX_EXPANDED_EXPONENT_ERROR`] near a support
//! vector (x' ≈ s', i.e. 8 ε γ log2(e) max‖s'‖², so γ ≳ 3e3 for 11 normalised
//! features) the expanded form is useless — at γ = 1e9 K(s, s) came out
//! anywhere in [0, 1] instead of 1 — and the direct form
//! log2 K = −γ log2(e) ‖x' − s'‖² is used instead ([`FastDecision::direct`]):
//! one subtraction more per feature, a relative error of a few ε in the
//! exponent, and exactly K = 1 where x equals a support vector (x' and s'
//! are then rounded identically). The f64
//! [`super::SvmModel::decision_one`] is the reference.

use multiversion::multiversion;
use multiversion::target::target_cfg_f;
use rayon::prelude::*;

use crate::classify::fastmath::{exp2_nonpos_with, madd};

/// Voxels per register block.
const W: usize = 16;
/// Support vectors per register block (8 measured faster than 4 at 800 SVs).
const SB: usize = 8;
/// Voxels per rayon task (a multiple of `W`).
const CHUNK: usize = 4096;

/// Next f32 above 0.5 and next below it: a positive decision must map to a
/// certainty strictly above 0.5 even when the logistic rounds to 0.5.
/// (ulp(0.5) = ε/2 above, ε/4 below, with ε = `f32::EPSILON` = 2⁻²³.)
pub(crate) const HALF_UP: f32 = 0.5 + f32::EPSILON / 2.0;
pub(crate) const HALF_DOWN: f32 = 0.5 - f32::EPSILON / 4.0;

/// Largest absolute error of the log2 K exponent that the expanded form may
/// have near a support vector before the direct form takes over: 1e-2
/// (K off by at most 0.7 %).
pub(crate) const MAX_EXPANDED_EXPONENT_ERROR: f64 = 1e-2;

/// Whether the direct distance form is needed for kernel width `gamma` and
/// support vectors whose largest squared distance from their centroid is
/// `max_sq_norm` (see the module doc). Shared with the GPU preparation.
pub(crate) fn use_direct_distance(gamma: f64, max_sq_norm: f64) -> bool {
    let eps = f64::from(f32::EPSILON);
    8.0 * eps * gamma * std::f64::consts::LOG2_E * max_sq_norm > MAX_EXPANDED_EXPONENT_ERROR
}

/// Logistic certainty 1/(1 + exp(−slope·f)) in f32 with the sign guarantee
/// (certainty > 0.5 ⇔ f > 0, = 0.5 ⇔ f = 0) and NaN mapped to 0.
#[cfg(test)]
#[inline(always)]
fn certainty_f32(f: f32, slope_log2e: f32) -> f32 {
    certainty_impl::<false>(f, slope_log2e)
}

#[inline(always)]
fn certainty_impl<const FMA: bool>(f: f32, slope_log2e: f32) -> f32 {
    let t = f * slope_log2e;
    let neg_abs = if t > 0.0 { -t } else { t };
    let e = exp2_nonpos_with::<FMA>(neg_abs);
    let inv = 1.0 / (1.0 + e);
    let pos = if inv > HALF_UP { inv } else { HALF_UP };
    let neg_v = e * inv;
    let neg = if neg_v < HALF_DOWN { neg_v } else { HALF_DOWN };
    if f > 0.0 {
        pos
    } else if f < 0.0 {
        neg
    } else if f == 0.0 {
        0.5
    } else {
        0.0
    }
}

/// Support vectors pre-scaled and blocked for [`decide_chunk`].
#[derive(Debug, Clone, Default)]
pub(crate) struct FastDecision {
    n_features: usize,
    n_blocks: usize,
    /// Support-vector centroid, `n_features`.
    center: Vec<f32>,
    /// Block-major: block b, feature f, lane k at `(b·nf + f)·SB + k`; holds
    /// 2γ log2(e) (s − c), zero for padding; in the direct form s − c itself
    /// (computed in f32 from the f32 centroid, exactly as for the voxels).
    sv: Vec<f32>,
    /// −γ log2(e) ‖s − c‖² per (padded) support vector (unused by the
    /// direct form).
    sv_const: Vec<f32>,
    /// α_i y_i per (padded) support vector; 0 for padding.
    coef: Vec<f32>,
    neg_gamma_log2e: f32,
    bias: f32,
    /// Direct distances ‖x' − s'‖² instead of the expanded form (extreme γ).
    direct: bool,
}

impl FastDecision {
    pub(crate) fn new(
        n_features: usize,
        support_vectors: &[f32],
        dual_coef: &[f64],
        gamma: f64,
        bias: f64,
    ) -> FastDecision {
        let nf = n_features;
        let n_sv = dual_coef.len();
        let n_blocks = n_sv.div_ceil(SB);
        let mut center = vec![0.0f64; nf];
        for row in support_vectors.chunks_exact(nf.max(1)) {
            for (c, &v) in center.iter_mut().zip(row) {
                *c += f64::from(v);
            }
        }
        for c in &mut center {
            *c /= n_sv.max(1) as f64;
        }
        let log2e = std::f64::consts::LOG2_E;
        let center_f32: Vec<f32> = center.iter().map(|&c| c as f32).collect();
        let direct = use_direct_distance(gamma, max_sq_norm(support_vectors, nf, &center));
        let mut sv = vec![0.0f32; n_blocks * nf * SB];
        let mut sv_const = vec![0.0f32; n_blocks * SB];
        let mut coef = vec![0.0f32; n_blocks * SB];
        for (i, row) in support_vectors.chunks_exact(nf.max(1)).enumerate() {
            let (b, k) = (i / SB, i % SB);
            let mut sq = 0.0f64;
            for (f, (&v, &c)) in row.iter().zip(&center).enumerate() {
                let d = f64::from(v) - c;
                sq += d * d;
                sv[(b * nf + f) * SB + k] = if direct {
                    v - center_f32[f]
                } else {
                    (2.0 * gamma * log2e * d) as f32
                };
            }
            sv_const[i] = (-gamma * log2e * sq) as f32;
            coef[i] = dual_coef[i] as f32;
        }
        FastDecision {
            n_features: nf,
            n_blocks,
            center: center_f32,
            sv,
            sv_const,
            coef,
            neg_gamma_log2e: (-gamma * log2e) as f32,
            bias: bias as f32,
            direct,
        }
    }

    /// Whether the direct distance form is in use (see the module doc).
    pub(crate) fn direct(&self) -> bool {
        self.direct
    }

    /// Decision values (`slope = None`) or certainties for `n` SoA voxels.
    /// Callers check `x.len() ≥ n_features · n` and `out.len() ≥ n`.
    pub(crate) fn run(&self, x: &[f32], n: usize, out: &mut [f32], slope: Option<f64>) {
        let map = slope.map(|s| (s * std::f64::consts::LOG2_E) as f32);
        out[..n]
            .par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(c, o)| decide_chunk(self, x, n, c * CHUNK, o, map));
    }
}

/// Sum over all support vectors for one block of `W` centred voxels
/// (`xb[f·W + l]`), starting from the per-voxel exponent term `kx`.
///
/// Multiversioned on its own (dispatch once per block of 16 voxels, i.e. per
/// 16 × n_SV kernel evaluations): inlined into a larger caller, LLVM's
/// vectoriser gave up on it.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl+avx2+fma+bmi1+bmi2+lzcnt+popcnt",
    "x86_64+avx2+fma+bmi1+bmi2+lzcnt+popcnt",
    "aarch64+neon",
))]
fn block_sum(fd: &FastDecision, xb: &[[f32; W]], kx: &[f32; W]) -> [f32; W] {
    const FMA: bool = target_cfg_f!(target_feature = "fma") || cfg!(target_arch = "aarch64");
    // 8 SVs × 16 lanes = 8 accumulators on AVX-512 (32 registers); with 16
    // registers (AVX2, NEON's 128-bit lanes) 8 would spill, so use halves.
    const WIDE: bool = target_cfg_f!(target_feature = "avx512f");
    match (WIDE, fd.direct) {
        (true, false) => block_sum_impl::<FMA, SB, false>(fd, xb, kx),
        (false, false) => block_sum_impl::<FMA, { SB / 2 }, false>(fd, xb, kx),
        (true, true) => block_sum_impl::<FMA, SB, true>(fd, xb, kx),
        (false, true) => block_sum_impl::<FMA, { SB / 2 }, true>(fd, xb, kx),
    }
}

/// Largest ‖s − c‖² over the support vectors (rows of `nf` features).
fn max_sq_norm(support_vectors: &[f32], nf: usize, center: &[f64]) -> f64 {
    support_vectors
        .chunks_exact(nf.max(1))
        .map(|row| {
            row.iter()
                .zip(center)
                .map(|(&v, &c)| (f64::from(v) - c).powi(2))
                .sum::<f64>()
        })
        .fold(0.0, f64::max)
}

/// [`block_sum`] processing `SUB` (dividing `SB`) support vectors per pass
/// over the features; `DIRECT`: ‖x' − s'‖² scaled by −γ log2(e) instead of
/// the expanded form.
#[inline(always)]
fn block_sum_impl<const FMA: bool, const SUB: usize, const DIRECT: bool>(
    fd: &FastDecision,
    xb: &[[f32; W]],
    kx: &[f32; W],
) -> [f32; W] {
    let nf = fd.n_features;
    // One accumulator per SV lane: no serial FMA dependency chain.
    let mut sums = [[0.0f32; W]; SUB];
    let (sv_blocks, _) = fd.sv.as_chunks::<SB>();
    let (ks_blocks, _) = fd.sv_const.as_chunks::<SB>();
    let (cf_blocks, _) = fd.coef.as_chunks::<SB>();
    for b in 0..fd.n_blocks {
        let svb = &sv_blocks[b * nf..(b + 1) * nf];
        for h in (0..SB).step_by(SUB) {
            let ks = &ks_blocks[b][h..h + SUB];
            let mut acc = [[0.0f32; W]; SUB];
            if !DIRECT {
                for k in 0..SUB {
                    for l in 0..W {
                        acc[k][l] = kx[l] + ks[k];
                    }
                }
            }
            for (xf, s) in xb.iter().zip(svb) {
                let s = &s[h..h + SUB];
                for k in 0..SUB {
                    for l in 0..W {
                        acc[k][l] = if DIRECT {
                            let d = xf[l] - s[k];
                            madd::<FMA>(d, d, acc[k][l])
                        } else {
                            madd::<FMA>(xf[l], s[k], acc[k][l])
                        };
                    }
                }
            }
            let cf = &cf_blocks[b][h..h + SUB];
            for k in 0..SUB {
                for l in 0..W {
                    // Guard: a distance that rounds negative must not give K
                    // > 1 (the direct form's exponent is never positive).
                    let a = if DIRECT {
                        acc[k][l] * fd.neg_gamma_log2e
                    } else if acc[k][l] > 0.0 {
                        0.0
                    } else {
                        acc[k][l]
                    };
                    sums[k][l] = madd::<FMA>(cf[k], exp2_nonpos_with::<FMA>(a), sums[k][l]);
                }
            }
        }
    }
    let mut sum = [0.0f32; W];
    for part in &sums {
        for l in 0..W {
            sum[l] += part[l];
        }
    }
    sum
}

fn decide_chunk(
    fd: &FastDecision,
    x: &[f32],
    n: usize,
    start: usize,
    out: &mut [f32],
    slope_log2e: Option<f32>,
) {
    let mut xb = vec![[0.0f32; W]; fd.n_features];
    for (blk, ob) in out.chunks_mut(W).enumerate() {
        let kx = load_block(fd, x, n, start + blk * W, ob.len(), &mut xb);
        let sum = block_sum(fd, &xb, &kx);
        finish_block(&sum, fd.bias, slope_log2e, ob);
    }
}

/// Copies `m ≤ W` voxels starting at `i0` into `xb`, centred (padding lanes
/// 0), and returns −γ log2(e) ‖x − c‖² per lane.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl+avx2+fma+bmi1+bmi2+lzcnt+popcnt",
    "x86_64+avx2+fma+bmi1+bmi2+lzcnt+popcnt",
    "aarch64+neon",
))]
fn load_block(
    fd: &FastDecision,
    x: &[f32],
    n: usize,
    i0: usize,
    m: usize,
    xb: &mut [[f32; W]],
) -> [f32; W] {
    let mut kx = [0.0f32; W];
    for (f, xf) in xb.iter_mut().enumerate() {
        let c = fd.center[f];
        if m == W {
            let src: &[f32; W] = x[f * n + i0..][..W].try_into().unwrap_or(&[0.0; W]);
            for l in 0..W {
                xf[l] = src[l] - c;
            }
        } else {
            *xf = [0.0; W];
            for (d, &v) in xf.iter_mut().zip(&x[f * n + i0..f * n + i0 + m]) {
                *d = v - c;
            }
        }
        for l in 0..W {
            kx[l] += xf[l] * xf[l];
        }
    }
    for v in &mut kx {
        *v *= fd.neg_gamma_log2e;
    }
    kx
}

/// Adds the bias and writes decisions or certainties for one block.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl+avx2+fma+bmi1+bmi2+lzcnt+popcnt",
    "x86_64+avx2+fma+bmi1+bmi2+lzcnt+popcnt",
    "aarch64+neon",
))]
fn finish_block(sum: &[f32; W], bias: f32, slope_log2e: Option<f32>, out: &mut [f32]) {
    const FMA: bool = target_cfg_f!(target_feature = "fma") || cfg!(target_arch = "aarch64");
    let mut v = [0.0f32; W];
    match slope_log2e {
        Some(s) => {
            for l in 0..W {
                v[l] = certainty_impl::<FMA>(sum[l] + bias, s);
            }
        }
        None => {
            for l in 0..W {
                v[l] = sum[l] + bias;
            }
        }
    }
    let m = out.len().min(W);
    out[..m].copy_from_slice(&v[..m]);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp2_relative_error_bound() {
        check_exp2(exp2_nonpos_with::<false>);
        check_exp2(exp2_nonpos_with::<true>);
    }

    fn check_exp2(exp2_nonpos: fn(f32) -> f32) {
        // Dense sweep of [−100, 0] plus the reduction boundaries ±½ around
        // every integer; the documented bound is 3e-7 (≈ 2.5 ulp).
        let mut worst = 0.0f64;
        let mut k = 0u32;
        while k <= 2_000_000 {
            let x = -100.0 * (k as f32) / 2_000_000.0;
            let got = f64::from(exp2_nonpos(x));
            let want = f64::from(x).exp2();
            worst = worst.max(((got - want) / want).abs());
            k += 1;
        }
        for n in 0..100 {
            for d in [-0.5f32, -0.499_999_97, 0.499_999_97, 0.5] {
                let x = -(n as f32) + d;
                if (-100.0..=0.0).contains(&x) {
                    let want = f64::from(x).exp2();
                    let got = f64::from(exp2_nonpos(x));
                    worst = worst.max(((got - want) / want).abs());
                }
            }
        }
        assert!(worst < 3e-7, "max relative error {worst:e}");
        assert_eq!(exp2_nonpos(0.0), 1.0);
        assert_eq!(exp2_nonpos(-100.5), 0.0);
        assert!(exp2_nonpos(-100.0) > 0.0);
        assert_eq!(exp2_nonpos(f32::NEG_INFINITY), 0.0);
        assert!(exp2_nonpos(f32::NAN).is_nan());
    }

    /// The direct form is for extreme γ only: the default γ (`scale`, ~1 for
    /// normalised features) keeps the faster expanded form.
    #[test]
    fn direct_distance_only_for_extreme_gamma() {
        // 11 normalised features, support vectors up to ‖s − c‖² ≈ 3.
        assert!(!use_direct_distance(1.0, 3.0));
        assert!(!use_direct_distance(1e3, 3.0));
        assert!(use_direct_distance(1e4, 3.0));
        assert!(use_direct_distance(1e9, 3.0));
        // Exactly K = 1 at a support vector in the direct form (and 0 at
        // the other one, 1.7 apart), so the decision is exactly its αy.
        let sv = [0.3f32, -0.2, 1.1, -0.4, 0.9, 0.0];
        let fd = FastDecision::new(3, &sv, &[1.0, -1.0], 1e9, 0.0);
        assert!(fd.direct());
        let mut out = [0.0f32; 2];
        // Feature-major: x = (0.3, -0.2, 1.1) and (-0.4, 0.9, 0.0).
        fd.run(&[0.3, -0.4, -0.2, 0.9, 1.1, 0.0], 2, &mut out, None);
        assert_eq!(out, [1.0, -1.0]);
    }

    #[test]
    fn certainty_sign_and_saturation() {
        for &f in &[1e-30f32, 1e-8, 0.3, 50.0, 1e30, f32::INFINITY] {
            assert!(certainty_f32(f, 1.0) > 0.5, "f={f}");
            assert!(certainty_f32(-f, 1.0) < 0.5, "f={f}");
            assert!((0.0..=1.0).contains(&certainty_f32(f, 1.0)));
        }
        assert_eq!(certainty_f32(0.0, 1.0), 0.5);
        assert_eq!(certainty_f32(f32::NAN, 1.0), 0.0);
        assert_eq!(certainty_f32(1e30, 1.0), 1.0);
        assert_eq!(certainty_f32(-1e30, 1.0), 0.0);
        // Matches the f64 logistic to 1e-6 absolute.
        for i in -100..=100 {
            let f = i as f32 * 0.1;
            let want = 1.0 / (1.0 + (-(f64::from(f)) * 1.7).exp());
            let got = certainty_f32(f, (1.7 * std::f64::consts::LOG2_E) as f32);
            assert!((f64::from(got) - want).abs() < 1e-6, "f={f}");
        }
    }
}
