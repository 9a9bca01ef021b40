//! Branch-free `exp` and logistic sigmoid in plain `f32` arithmetic, written
//! so LLVM vectorises them inside the batched classifier loops (no libm call,
//! no table lookup, no data-dependent branch).
//!
//! `exp` uses Cody–Waite range reduction, x = n·ln2 + r with |r| ≤ ln2/2,
//! a degree-7 minimax-style polynomial for e^r (Cephes `expf` coefficients)
//! and 2^n assembled in the exponent bits. Only `+`, `*`, `/`, `min`/`max`,
//! integer bit operations and (in the `_fused` variants) `mul_add` are used.
//! Rust never contracts `a * b + c` into an FMA on its own, so each variant
//! rounds identically at every vector width (SSE2, AVX2, AVX-512, NEON) and
//! in scalar code: results are bit-identical across paths on one machine.
//! The plain and fused variants differ from each other in the last bits.
//!
//! Accuracy (checked by `tests/mlp.rs` against f64 over a dense sweep; the
//! same bounds hold for the plain and the fused variants):
//! * [`exp`]: relative error ≤ [`EXP_MAX_REL_ERROR`] on [`EXP_MIN_ARG`,
//!   `EXP_MAX_ARG`]; outside it the argument is clamped, so the result is
//!   always finite and normal (`exp(-inf) = exp(EXP_MIN_ARG) ≈ 1.6e-38`,
//!   `exp(+inf) = exp(EXP_MAX_ARG) ≈ 1.7e38`); NaN maps to `exp(EXP_MIN_ARG)`.
//! * [`sigmoid`]: absolute error ≤ [`SIGMOID_MAX_ABS_ERROR`] for every input;
//!   output always in [0, 1]; `sigmoid(NaN) = sigmoid(-SIGMOID_Z_LIMIT) ≈ 0`.

/// Lower clamp of the `exp` argument: e^-87 ≈ 1.65e-38 is still a normal f32
/// and 2^n stays constructible (n ≥ -126).
pub const EXP_MIN_ARG: f32 = -87.0;
/// Upper clamp: e^88 ≈ 1.65e38 < f32::MAX, and n = round(88·log2 e) = 127.
pub const EXP_MAX_ARG: f32 = 88.0;
/// Measured maximum relative error of [`exp`] on the unclamped range is
/// 8.1e-8 (0.68 ulp at 1.19e-7); the bound stated and tested is 1 ulp.
pub const EXP_MAX_REL_ERROR: f64 = 1.2e-7;
/// The sigmoid clamps its argument to ±80: σ(80) rounds to 1 in f32 and
/// σ(-80) ≈ 1.8e-35 is still normal (subnormal products would take the slow
/// microcode path on x86), so the clamp costs at most 1.8e-35 absolute error.
pub const SIGMOID_Z_LIMIT: f32 = 80.0;
/// σ = 1/(1+e) with e = exp(-z): |dσ/de|·e ≤ 1/4 turns the exp error into
/// ≤ 0.3e-7, plus two roundings of a value ≤ 1 (≤ 1.2e-7 together); measured
/// 8.9e-8.
pub const SIGMOID_MAX_ABS_ERROR: f64 = 1.5e-7;

const LOG2_E: f32 = std::f32::consts::LOG2_E;
// ln 2 split so n·LN2_HI is exact for |n| ≤ 2^15 (LN2_HI has 9 significant bits).
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
// 1.5·2^23: adding it rounds a float with |t| < 2^22 to the nearest integer
// (ties to even) without a `round` instruction, which SSE2 lacks, and leaves
// that integer in the low mantissa bits.
const ROUND_MAGIC: f32 = 12_582_912.0;

/// e^x, finite for every input; see the module doc for the error bound.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    exp_with::<false>(x)
}

/// [`exp`] with fused multiply-adds (one rounding per step instead of two).
/// Exact wherever it runs, but without hardware FMA each `mul_add` is a slow
/// libm call: use it only where [`fma_available`] (the `Mlp` kernels do).
#[inline(always)]
pub fn exp_fused(x: f32) -> f32 {
    exp_with::<true>(x)
}

/// Logistic sigmoid 1/(1+e^-z), in [0, 1] for every input.
#[inline(always)]
pub fn sigmoid(z: f32) -> f32 {
    sigmoid_with::<false>(z)
}

/// [`sigmoid`] with fused multiply-adds; see [`exp_fused`].
#[inline(always)]
pub fn sigmoid_fused(z: f32) -> f32 {
    sigmoid_with::<true>(z)
}

/// Whether this CPU has hardware FMA (cached by `std` after the first call).
pub fn fma_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(target_arch = "aarch64")]
    {
        true // FMA is part of the AArch64 base ISA.
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        false
    }
}

/// `a * b + c`, fused (one rounding) when `FUSED`.
#[inline(always)]
pub fn madd<const FUSED: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FUSED {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

// `clamp` would propagate NaN; `max`/`min` map it to a bound.
#[allow(clippy::manual_clamp)]
#[inline(always)]
pub fn exp_with<const FUSED: bool>(x: f32) -> f32 {
    // `max`/`min` return the non-NaN operand, so NaN becomes EXP_MIN_ARG.
    exp_in_range::<FUSED>(x.max(EXP_MIN_ARG).min(EXP_MAX_ARG))
}

/// e^x for x already in [`EXP_MIN_ARG`, `EXP_MAX_ARG`] (not checked).
#[inline(always)]
fn exp_in_range<const FUSED: bool>(x: f32) -> f32 {
    let k = madd::<FUSED>(x, LOG2_E, ROUND_MAGIC);
    let n = k - ROUND_MAGIC;
    // The low mantissa bits of k hold n as an integer (offset by the magic).
    let n_int = (k.to_bits() as i32).wrapping_sub(ROUND_MAGIC.to_bits() as i32);
    let r = madd::<FUSED>(-n, LN2_LO, madd::<FUSED>(-n, LN2_HI, x));
    let r2 = r * r;
    let mut p = 1.987_569_1e-4_f32;
    p = madd::<FUSED>(p, r, 1.398_199_9e-3);
    p = madd::<FUSED>(p, r, 8.333_452e-3);
    p = madd::<FUSED>(p, r, 4.166_579_6e-2);
    p = madd::<FUSED>(p, r, 1.666_666_5e-1);
    p = madd::<FUSED>(p, r, 0.5); // Cephes: 5.0000001201e-1, which is 0.5 in f32
    let er = madd::<FUSED>(p, r2, r) + 1.0;
    // n ∈ [-126, 127] after the clamp, so the biased exponent is in [1, 254].
    let scale = f32::from_bits(((n_int + 127) as u32) << 23);
    er * scale
}

#[allow(clippy::manual_clamp)] // NaN handling, as in `exp_with`
#[inline(always)]
pub fn sigmoid_with<const FUSED: bool>(z: f32) -> f32 {
    // NaN → -SIGMOID_Z_LIMIT (max returns the non-NaN operand) → ≈ 0.
    let z = z.max(-SIGMOID_Z_LIMIT).min(SIGMOID_Z_LIMIT);
    1.0 / (1.0 + exp_in_range::<FUSED>(-z))
}

// ------------------------------------------- exp2 for the RBF kernel --

// ---------------------------------------------------------------------------

/// Below this the result is flushed to exactly 0: 2⁻¹⁰⁰ ≈ 7.9e-31 is
/// negligible in any kernel sum, and the margin above f32's smallest normal
/// (2⁻¹²⁶) keeps products with coefficients down to ~1e-8 out of the
/// subnormal range, which costs ~100 cycles per operation on x86.
const EXP2_MIN_ARG: f32 = -100.0;

/// 2^x for x ≤ 0 (positive x is not supported; callers clamp). Maximum
/// relative error 3e-7 over [−100, 0] (measured in `svm::fast`'s test against
/// f64, with and without FMA); exactly 0 for x < −100; NaN in, NaN out.
/// Range reduction x = n + r with n = round(x), |r| ≤ ½, then 2^r from the
/// degree-6 minimax polynomial of Moshier's Cephes `exp2f` (in fused
/// multiply-adds when `FMA`), and 2^n built from the exponent bits.
// Coefficients quoted as published (Cephes), rounded to f32 by the compiler.
#[allow(clippy::excessive_precision)]
#[inline(always)]
pub fn exp2_nonpos_with<const FMA: bool>(x: f32) -> f32 {
    let xc = if x < EXP2_MIN_ARG { EXP2_MIN_ARG } else { x };
    let t = xc + ROUND_MAGIC;
    let n_int = (t.to_bits() as i32).wrapping_sub(ROUND_MAGIC.to_bits() as i32);
    let r = xc - (t - ROUND_MAGIC);
    let p = 1.535_336_2e-4_f32;
    let p = madd::<FMA>(p, r, 1.339_887_4e-3);
    let p = madd::<FMA>(p, r, 9.618_437_4e-3);
    let p = madd::<FMA>(p, r, 5.550_332_5e-2);
    let p = madd::<FMA>(p, r, 2.402_264_8e-1);
    let p = madd::<FMA>(p, r, 6.931_472e-1);
    let p = madd::<FMA>(p, r, 1.0);
    let scale = f32::from_bits((n_int.wrapping_add(127) as u32) << 23);
    if x < EXP2_MIN_ARG {
        0.0
    } else {
        p * scale
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_at_simple_points() {
        // 1 ulp of 1.0 is 1.19e-7: exp(0) must be exact, exp(1) within 2 ulp.
        assert_eq!(exp(0.0), 1.0);
        assert!((exp(1.0) as f64 - std::f64::consts::E).abs() < 2.0 * 2.4e-7);
    }

    #[test]
    fn non_finite_arguments_stay_finite() {
        for x in [
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN,
        ] {
            assert!(exp(x).is_finite() && exp(x) > 0.0, "exp({x})");
            let s = sigmoid(x);
            assert!((0.0..=1.0).contains(&s), "sigmoid({x}) = {s}");
        }
    }
}
