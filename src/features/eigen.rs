//! Eigenvalues of symmetric 3×3 matrices (Hessian and structure tensor
//! features): the closed trigonometric form, scaled to the largest entry and
//! evaluated in f64 so that near-repeated and tiny eigenvalues keep f32
//! precision, with polynomial acos and cos so that the loop over voxels
//! vectorises. Tested against a cyclic Jacobi reference on random and
//! degenerate matrices.

/// Descending eigenvalues of n symmetric matrices given as six planes
/// (xx, yy, zz, xy, xz, yz), each entry multiplied by its factor first, into
/// three planes: within 1e-5 of the matrix's largest entry of Jacobi's
/// (tested); a non-finite matrix gives zeros (features stay finite).
#[multiversion::multiversion(targets("x86_64+avx2+avx", "x86_64+avx", "aarch64+neon"))]
pub fn eigenvalues_sym3_f32(m: [&[f32]; 6], factor: [f32; 6], out: [&mut [f32]; 3]) {
    let n = out[0].len();
    let m = m.map(|p| &p[..n]);
    let [o0, o1, o2] = out;
    let (o1, o2) = (&mut o1[..n], &mut o2[..n]);
    for i in 0..n {
        let e = eigen_one_f32(std::array::from_fn(|k| m[k][i] * factor[k]));
        o0[i] = e[0];
        o1[i] = e[1];
        o2[i] = e[2];
    }
}

/// One matrix of [`eigenvalues_sym3_f32`]. The arithmetic is f64: in f32,
/// the rounding of det/2 near ±1 (a repeated pair) costs ~4e-4 of the
/// largest entry through acos's square-root singularity; in f64 it is far
/// below f32's resolution, and the polynomials still vectorise.
#[inline(always)]
pub fn eigen_one_f32(m: [f32; 6]) -> [f32; 3] {
    let m = m.map(f64::from);
    let scale = m.iter().fold(0.0f64, |s, v| s.max(v.abs()));
    let inv = 1.0 / scale.max(f64::MIN_POSITIVE);
    let [a, b, c, d, e, f] = m.map(|v| v * inv);
    let q = (a + b + c) * (1.0 / 3.0);
    let (a0, b0, c0) = (a - q, b - q, c - q);
    let p2 = (a0 * a0 + b0 * b0) + c0 * c0 + 2.0 * ((d * d + e * e) + f * f);
    let p = (p2 * (1.0 / 6.0)).sqrt();
    let ip = 1.0 / p.max(1e-300);
    let (ba, bb, bc, bd, be, bf) = (a0 * ip, b0 * ip, c0 * ip, d * ip, e * ip, f * ip);
    let det = ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be);
    let r = (det * 0.5).clamp(-1.0, 1.0);
    // φ in [0, π/3]: cos φ gives the largest root, cos(φ + 2π/3) =
    // −cos φ / 2 − (√3/2) sin φ the smallest, the trace the middle one.
    let phi = acos_poly(r) * (1.0 / 3.0);
    let cs = cos_poly(phi);
    let sn = (1.0 - cs * cs).max(0.0).sqrt();
    let l1 = q + 2.0 * p * cs;
    let l3 = q + 2.0 * p * (-0.5 * cs - 0.866_025_403_784_438_6 * sn);
    let l2 = 3.0 * q - l1 - l3;
    let (hi, lo) = (l1.max(l3), l1.min(l3));
    let mid = l2.max(lo).min(hi);
    let l = [hi, mid, lo].map(|v| (v * scale) as f32);
    // NaN or ±Inf anywhere (input or overflow) gives zeros.
    let finite = l[0].is_finite() && l[1].is_finite() && l[2].is_finite();
    l.map(|v| if finite { v } else { 0.0 })
}

/// acos on [-1, 1] (Abramowitz & Stegun 4.4.46, |error| ≤ 2e-8).
#[inline(always)]
fn acos_poly(x: f64) -> f64 {
    let t = x.abs();
    // Horner form of a0 + a1 t + ... + a7 t^7 (A&S's coefficients).
    const A: [f64; 8] = [
        1.570_796_305_0,
        -0.214_598_801_6,
        0.088_978_987_4,
        -0.050_174_304_6,
        0.030_891_881_0,
        -0.017_088_125_6,
        0.006_670_090_1,
        -0.001_262_491_1,
    ];
    let poly = A.iter().rev().fold(0.0, |acc, &a| acc * t + a);
    let r = (1.0 - t).max(0.0).sqrt() * poly;
    if x < 0.0 {
        std::f64::consts::PI - r
    } else {
        r
    }
}

/// cos on [0, π/3] (Taylor to x¹⁰, error < 4e-9 there).
#[inline(always)]
fn cos_poly(x: f64) -> f64 {
    let x2 = x * x;
    1.0 + x2
        * (-0.5
            + x2 * (1.0 / 24.0
                + x2 * (-1.0 / 720.0 + x2 * (1.0 / 40320.0 - x2 * (1.0 / 3_628_800.0)))))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Cyclic Jacobi rotations to convergence: slow, accurate reference.
    fn jacobi(m: [f64; 6]) -> [f64; 3] {
        let [a, b, c, d, e, f] = m;
        let mut s = [[a, d, e], [d, b, f], [e, f, c]];
        for _ in 0..100 {
            let off: f64 = s[0][1].powi(2) + s[0][2].powi(2) + s[1][2].powi(2);
            if off < 1e-300 {
                break;
            }
            for (p, q) in [(0, 1), (0, 2), (1, 2)] {
                if s[p][q] == 0.0 {
                    continue;
                }
                let theta = (s[q][q] - s[p][p]) / (2.0 * s[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let (cs, sn) = (1.0 / (t * t + 1.0).sqrt(), t / (t * t + 1.0).sqrt());
                let mut r = [[0.0; 3]; 3];
                for (i, row) in r.iter_mut().enumerate() {
                    row[i] = 1.0;
                }
                r[p][p] = cs;
                r[q][q] = cs;
                r[p][q] = sn;
                r[q][p] = -sn;
                // s = rᵀ s r
                let mut tmp = [[0.0; 3]; 3];
                for i in 0..3 {
                    for j in 0..3 {
                        tmp[i][j] = (0..3).map(|k| s[i][k] * r[k][j]).sum();
                    }
                }
                for i in 0..3 {
                    for j in 0..3 {
                        s[i][j] = (0..3).map(|k| r[k][i] * tmp[k][j]).sum();
                    }
                }
            }
        }
        let mut l = [s[0][0], s[1][1], s[2][2]];
        l.sort_by(|x, y| y.total_cmp(x));
        l
    }

    #[test]
    fn closed_form_matches_jacobi() {
        let mut state = 0x1234_5678_9abc_def1u64;
        let mut rnd = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            ((state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) as f32
        };
        let mut cases: Vec<[f32; 6]> = (0..5000)
            .map(|_| [rnd(), rnd(), rnd(), rnd(), rnd(), rnd()])
            .collect();
        cases.extend([
            [0.0; 6],
            [2.0, 2.0, 2.0, 0.0, 0.0, 0.0],
            [1.0, 1.0, 3.0, 0.0, 0.0, 0.0],
            [1.0, 3.0, 3.0, 0.0, 0.0, 0.0],
            [1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
            [1e-30, 1e-30, 1e-30, 1e-31, 0.0, 0.0],
            [1e30, -1e30, 0.0, 1e29, 0.0, 0.0],
            [1.0, 1.0 + 1e-6, 1.0, 1e-7, 0.0, 0.0],
            [-4.0, -4.0, 0.5, 0.0, 0.0, 0.0],
        ]);
        for m in cases {
            let got = eigen_one_f32(m);
            let want = jacobi(m.map(f64::from));
            let scale = m.iter().fold(0.0f32, |s, v| s.max(v.abs())) as f64;
            for k in 0..3 {
                assert!(
                    (f64::from(got[k]) - want[k]).abs() <= 1e-5 * scale.max(f64::MIN_POSITIVE),
                    "{m:?}: {got:?} vs {want:?}"
                );
            }
        }
        assert_eq!(eigen_one_f32([f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0]), [0.0; 3]);
        assert_eq!(
            eigen_one_f32([f32::INFINITY, 1.0, 0.0, 0.0, 0.0, 0.0]),
            [0.0; 3]
        );
        assert_eq!(
            eigen_one_f32([f32::MAX, f32::MAX, 0.0, f32::MAX, 0.0, 0.0]).map(f32::is_finite),
            [true; 3]
        );
    }
}
