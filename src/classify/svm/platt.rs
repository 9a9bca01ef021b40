//! Platt scaling restricted to a zero offset: P(in | f) = 1 / (1 + exp(−s·f)).
//!
//! Platt's sigmoid is 1 / (1 + exp(A f + B)); we fix B = 0 so that the
//! certainty crosses 0.5 exactly where the SVM decision changes sign (the
//! classifier's hard decision and its certainty never disagree). The slope
//! s = −A is fitted by the Newton method with backtracking line search of
//! Lin, Lin & Weng (2007), reduced to one variable, with Platt's prior-based
//! targets t₊ = (N₊ + 1)/(N₊ + 2), t₋ = 1/(N₋ + 2). The fit uses the training
//! decision values (libsvm uses 5-fold cross-validation instead); training
//! decisions are over-confident, and the regularised targets are what keeps the
//! slope finite when the training set is separated.

const MAX_ITER: usize = 100;
const MIN_STEP: f64 = 1e-10;
/// Lin, Lin & Weng's Hessian regulariser.
const SIGMA: f64 = 1e-12;
/// Stop when the gradient is this small (Lin, Lin & Weng use 1e-5).
const GRAD_TOL: f64 = 1e-5;

/// Negative log-likelihood for slope `a` (Platt's A, expected negative),
/// computed without overflow.
fn objective(a: f64, dec: &[f64], target: &[f64]) -> f64 {
    dec.iter()
        .zip(target)
        .map(|(&f, &t)| {
            let z = a * f;
            if z >= 0.0 {
                t * z + (-z).exp().ln_1p()
            } else {
                (t - 1.0) * z + z.exp().ln_1p()
            }
        })
        .sum()
}

/// Fits the slope s > 0 of P(in | f) = 1/(1 + exp(−s f)). Returns a finite,
/// positive slope for any finite input (falls back to 1/mean|f|, or 1, when
/// the fit is degenerate, e.g. all decisions zero or anti-correlated).
pub(crate) fn fit_slope(dec: &[f64], positive: &[bool]) -> f64 {
    let n_pos = positive.iter().filter(|&&p| p).count() as f64;
    let n_neg = positive.len() as f64 - n_pos;
    let hi = (n_pos + 1.0) / (n_pos + 2.0);
    let lo = 1.0 / (n_neg + 2.0);
    let target: Vec<f64> = positive.iter().map(|&p| if p { hi } else { lo }).collect();

    let mut a = 0.0f64;
    let mut fval = objective(a, dec, &target);
    for _ in 0..MAX_ITER {
        let (mut g, mut h) = (0.0f64, SIGMA);
        for (&f, &t) in dec.iter().zip(&target) {
            let z = a * f;
            // p = 1/(1 + e^z) (model probability of "in"), q = 1 − p.
            let (p, q) = if z >= 0.0 {
                let e = (-z).exp();
                (e / (1.0 + e), 1.0 / (1.0 + e))
            } else {
                let e = z.exp();
                (1.0 / (1.0 + e), e / (1.0 + e))
            };
            h += f * f * p * q;
            g += f * (t - p);
        }
        if g.abs() < GRAD_TOL {
            break;
        }
        let step_dir = -g / h;
        let gd = g * step_dir;
        let mut step = 1.0;
        let mut accepted = false;
        while step >= MIN_STEP {
            let new_a = a + step * step_dir;
            let new_f = objective(new_a, dec, &target);
            if new_f < fval + 1e-4 * step * gd {
                a = new_a;
                fval = new_f;
                accepted = true;
                break;
            }
            step /= 2.0;
        }
        if !accepted {
            break;
        }
    }
    // At most MAX_MAGNITUDE (decisions ~1e-35 would fit ~1e35, which the
    // f32 paths cannot hold and a model file may not contain).
    let slope = (-a).min(super::MAX_MAGNITUDE);
    if slope.is_finite() && slope > 0.0 {
        return slope;
    }
    let mean_abs = dec.iter().map(|f| f.abs()).sum::<f64>() / dec.len().max(1) as f64;
    let fallback = 1.0 / mean_abs;
    if fallback.is_finite() && fallback > 0.0 {
        fallback.min(super::MAX_MAGNITUDE)
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_slope_of_sampled_logistic() {
        // Labels drawn (deterministically, by quantiles) from a logistic with
        // slope 2: the maximum-likelihood slope must come out near 2. With 4000
        // samples and regularised targets, 10 % covers the finite-sample bias.
        let n = 4000;
        let mut dec = Vec::new();
        let mut pos = Vec::new();
        for i in 0..n {
            let f = -3.0 + 6.0 * (i as f64 + 0.5) / n as f64;
            let p = 1.0 / (1.0 + (-2.0 * f).exp());
            // Low-discrepancy uniform: golden-ratio sequence.
            let u = (i as f64 * 0.618_033_988_749_895).fract();
            dec.push(f);
            pos.push(u < p);
        }
        let s = fit_slope(&dec, &pos);
        assert!((s - 2.0).abs() < 0.2, "slope {s}");
    }

    #[test]
    fn separable_data_gives_finite_slope_and_degenerate_falls_back() {
        let dec = [-2.0, -1.0, 1.0, 2.0];
        let pos = [false, false, true, true];
        let s = fit_slope(&dec, &pos);
        assert!(s.is_finite() && s > 0.0, "slope {s}");
        // All-zero decisions carry no information.
        let s0 = fit_slope(&[0.0; 4], &pos);
        assert!(s0.is_finite() && s0 > 0.0);
        // Anti-correlated decisions: the fitted slope would be negative.
        let s1 = fit_slope(&dec, &[true, true, false, false]);
        assert!(s1.is_finite() && s1 > 0.0);
    }
}
