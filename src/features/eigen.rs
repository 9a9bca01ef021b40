//! Eigenvalues of symmetric 3×3 matrices (Hessian and structure tensor
//! features): the closed trigonometric form, evaluated in f64 so that
//! near-repeated and tiny eigenvalues keep f32 precision. Tested against
//! a cyclic Jacobi reference on random and degenerate matrices.

/// A symmetric matrix as `[xx, yy, zz, xy, xz, yz]`.
pub type Sym3 = [f64; 6];

/// Eigenvalues in descending order. Finite for finite input; a matrix
/// with a non-finite entry gives `[0, 0, 0]` (features must stay finite).
pub fn eigenvalues_sym3(m: Sym3) -> [f64; 3] {
    if !m.iter().all(|v| v.is_finite()) {
        return [0.0; 3];
    }
    let [a, b, c, d, e, f] = m;
    // Scale to O(1) so that squares and cubes neither overflow nor underflow.
    let scale = m.iter().fold(0.0f64, |s, v| s.max(v.abs()));
    if scale == 0.0 {
        return [0.0; 3];
    }
    let (a, b, c, d, e, f) = (
        a / scale,
        b / scale,
        c / scale,
        d / scale,
        e / scale,
        f / scale,
    );
    let p1 = d * d + e * e + f * f;
    let q = (a + b + c) / 3.0;
    let (a0, b0, c0) = (a - q, b - q, c - q);
    let p2 = a0 * a0 + b0 * b0 + c0 * c0 + 2.0 * p1;
    if p2 <= 1e-30 {
        // A multiple of the identity.
        return [q * scale; 3];
    }
    let p = (p2 / 6.0).sqrt();
    // det((A - qI) / p) / 2, clamped against rounding.
    let (ba, bb, bc, bd, be, bf) = (a0 / p, b0 / p, c0 / p, d / p, e / p, f / p);
    let det = ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be);
    let r = (det / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let l1 = q + 2.0 * p * phi.cos();
    let l3 = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let l2 = 3.0 * q - l1 - l3;
    let mut l = [l1 * scale, l2 * scale, l3 * scale];
    l.sort_by(|x, y| y.total_cmp(x));
    l
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Cyclic Jacobi rotations to convergence: slow, accurate reference.
    fn jacobi(m: Sym3) -> [f64; 3] {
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
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut rnd = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        let mut cases: Vec<Sym3> = (0..2000)
            .map(|_| [rnd(), rnd(), rnd(), rnd(), rnd(), rnd()])
            .collect();
        // Degenerate: zero, identity multiples, repeated pairs, rank one,
        // tiny and huge magnitudes.
        cases.extend([
            [0.0; 6],
            [2.0, 2.0, 2.0, 0.0, 0.0, 0.0],
            [1.0, 1.0, 3.0, 0.0, 0.0, 0.0],
            [1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
            [1e-30, 1e-30, 1e-30, 1e-31, 0.0, 0.0],
            [1e30, -1e30, 0.0, 1e29, 0.0, 0.0],
            [1.0, 1.0 + 1e-12, 1.0, 1e-13, 0.0, 0.0],
        ]);
        for m in cases {
            let (got, want) = (eigenvalues_sym3(m), jacobi(m));
            let scale = m
                .iter()
                .fold(0.0f64, |s, v| s.max(v.abs()))
                .max(f64::MIN_POSITIVE);
            for k in 0..3 {
                assert!(
                    (got[k] - want[k]).abs() <= 1e-7 * scale,
                    "{m:?}: {got:?} vs {want:?}"
                );
            }
        }
    }

    #[test]
    fn non_finite_gives_zeros() {
        assert_eq!(
            eigenvalues_sym3([f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0]),
            [0.0; 3]
        );
        assert_eq!(
            eigenvalues_sym3([f64::INFINITY, 0.0, 0.0, 0.0, 0.0, 0.0]),
            [0.0; 3]
        );
    }
}
