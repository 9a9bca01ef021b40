//! Separable Gaussian-derivative filtering of f32 grids (x fastest), the
//! building block of the multi-scale feature bank.
//!
//! Kernels are sampled Gaussians in voxels (σ_vox = σ_mm / spacing_mm on
//! each axis, so anisotropic spacing gets anisotropic kernels) with radius
//! `min(⌈4 σ_vox⌉, n_axis − 1)` taps, where `n_axis` is the whole volume's
//! size along the axis: a brick with that halo sees exactly the taps a
//! whole volume does. Borders clamp to the edge voxel, as the paper's
//! neighbour features do.
//!
//! * order 0: weights normalised to sum 1 (a constant stays constant);
//! * order 1: `-x/σ² g(x)`, normalised so that `Σ_k k·w_k = -1` (the
//!   derivative of a ramp of slope 1 is exactly 1 per voxel);
//! * order 2: `(x²/σ⁴ − 1/σ²) g(x)`, made zero-sum and normalised so that
//!   `Σ_k k²/2·w_k = 1` (a parabola x²/2 has second derivative 1).
//!
//! When σ_vox is so small that the sampled kernel degenerates (spacing far
//! coarser than σ), the derivative kernels fall back to the central
//! differences `[-½, 0, ½]` and `[1, -2, 1]`; on an axis of one voxel every
//! derivative is 0. Every output is a sum over taps in one fixed order, so
//! a voxel's result does not depend on where the grid starts (bricks are
//! bit-identical to the whole volume) or on the thread count.

use rayon::prelude::*;

/// A 1-D kernel in correlation form, stored as its centre tap and one
/// side: `out[i] = centre·in[i] + Σ_{k≥1} side[k−1]·(in[i+k] ± in[i−k])`
/// with `+` for symmetric kernels (orders 0 and 2) and `−` for
/// antisymmetric ones (order 1).
#[derive(Debug, Clone, PartialEq)]
pub struct Kernel {
    pub centre: f32,
    pub side: Vec<f32>,
    pub antisymmetric: bool,
}

impl Kernel {
    pub fn radius(&self) -> usize {
        self.side.len()
    }

    /// The Gaussian derivative of `order` (0, 1 or 2) at `sigma_vox` voxels,
    /// for an axis whose whole-volume size is `axis_len`.
    pub fn gaussian(order: u8, sigma_vox: f64, axis_len: usize) -> Kernel {
        assert!(order <= 2, "orders 0..=2");
        let radius = kernel_radius(sigma_vox, axis_len);
        let antisymmetric = order == 1;
        if radius == 0 {
            // One voxel along this axis: values pass through, derivatives are 0.
            let centre = if order == 0 { 1.0 } else { 0.0 };
            return Kernel {
                centre,
                side: Vec::new(),
                antisymmetric,
            };
        }
        let s2 = sigma_vox * sigma_vox;
        let g = |k: f64| (-k * k / (2.0 * s2)).exp();
        let offsets: Vec<f64> = (0..=radius).map(|k| k as f64).collect();
        let gauss: Vec<f64> = offsets.iter().map(|&k| g(k)).collect();
        // Sum over both sides of a symmetric kernel given taps 0..=r.
        let two_sided = |w: &[f64]| w[0] + 2.0 * w[1..].iter().sum::<f64>();
        let w: Vec<f64> = match order {
            0 => {
                let sum = two_sided(&gauss);
                gauss.iter().map(|v| v / sum).collect()
            }
            1 => {
                // Correlation taps of d/dx: +k·g(k) at offset +k.
                let w: Vec<f64> = offsets.iter().zip(&gauss).map(|(k, gk)| k * gk).collect();
                // A ramp of slope 1 gives Σ_{k≥1} 2k·w_k.
                let moment: f64 = offsets.iter().zip(&w).map(|(k, v)| 2.0 * k * v).sum();
                if moment.is_finite() && moment > 1e-9 {
                    w.iter().map(|v| v / moment).collect()
                } else {
                    degenerate(radius, 1)
                }
            }
            _ => {
                let w: Vec<f64> = offsets
                    .iter()
                    .zip(&gauss)
                    .map(|(k, gk)| (k * k / (s2 * s2) - 1.0 / s2) * gk)
                    .collect();
                // Zero sum: subtract the matching multiple of the Gaussian.
                let shift = two_sided(&w) / two_sided(&gauss);
                let w: Vec<f64> = w.iter().zip(&gauss).map(|(v, gk)| v - shift * gk).collect();
                // x²/2 gives Σ_{k≥1} k²·w_k.
                let moment: f64 = offsets.iter().zip(&w).map(|(k, v)| k * k * v).sum();
                if moment.is_finite() && moment > 1e-9 {
                    w.iter().map(|v| v / moment).collect()
                } else {
                    degenerate(radius, 2)
                }
            }
        };
        Kernel {
            centre: w[0] as f32,
            side: w[1..].iter().map(|&v| v as f32).collect(),
            antisymmetric,
        }
    }

    /// The kernel as correlation taps from offset −radius to +radius.
    pub fn taps(&self) -> Vec<f32> {
        let sign = if self.antisymmetric { -1.0 } else { 1.0 };
        let mut t: Vec<f32> = self.side.iter().rev().map(|&w| sign * w).collect();
        t.push(self.centre);
        t.extend_from_slice(&self.side);
        t
    }
}

/// Central differences (`[-½, 0, ½]`, `[1, -2, 1]`) padded with zero taps to
/// `radius`, for kernels whose sampled Gaussian is degenerate.
fn degenerate(radius: usize, order: u8) -> Vec<f64> {
    let mut w = vec![0.0; radius + 1];
    if order == 1 {
        w[1] = 0.5;
    } else {
        w[0] = -2.0;
        w[1] = 1.0;
    }
    w
}

/// The tap radius for σ in voxels on an axis of `axis_len` voxels: ⌈4σ⌉, at
/// least 1, at most `axis_len − 1` (farther taps would only repeat the edge
/// voxel under clamp-to-edge addressing).
pub fn kernel_radius(sigma_vox: f64, axis_len: usize) -> usize {
    let want = (4.0 * sigma_vox).ceil();
    // NaN and tiny σ get one tap; +∞ is capped by the axis below.
    let want = if want >= 1.0 {
        want.min(1e9) as usize
    } else {
        1
    };
    want.min(axis_len.saturating_sub(1))
}

/// Rows (x-lines) per parallel task: enough to amortise rayon, few enough
/// that the taps' source rows stay in L2.
const ROWS_PER_TASK: usize = 4;

/// Convolves the grid `src` (x fastest, `dims`) along `axis` (0 = x, 1 = y,
/// 2 = z) with `k`, clamping at the grid's faces, into `out`, in parallel.
/// Along y and z each output row is a weighted sum of whole source rows
/// (a vectorised axpy per tap); along x each row is first padded with its
/// edge values.
pub fn convolve_axis(src: &[f32], dims: [usize; 3], k: &Kernel, axis: usize, out: &mut [f32]) {
    let [nx, ny, nz] = dims;
    assert_eq!(src.len(), nx * ny * nz, "source size");
    assert_eq!(out.len(), src.len(), "output size");
    assert!(axis < 3, "axis 0..3");
    if src.is_empty() {
        return;
    }
    let r = k.radius();
    if axis == 2 {
        // A task is a slab of output planes walked y outer, z inner: each
        // output row shares all but one source row with the one before, so
        // the 2r + 1 rows stay in L2. (Tasks of consecutive rows in y read
        // 2r + 1 rows from memory per output row: at σ = 5 voxels, 41.)
        let slab = (nz / (4 * rayon::current_num_threads())).clamp(1, 16);
        out.par_chunks_mut(nx * ny * slab)
            .enumerate()
            .for_each_init(
                || (vec![0usize; r], vec![0usize; r]),
                |(plus, minus), (task, chunk)| {
                    for y in 0..ny {
                        for dz in 0..chunk.len() / (nx * ny) {
                            let z = task * slab + dz;
                            let o = &mut chunk[(dz * ny + y) * nx..(dz * ny + y + 1) * nx];
                            conv_rows_at(o, src, k, plus, minus, |d| {
                                let zz = (z as isize + d).clamp(0, nz as isize - 1) as usize;
                                (zz * ny + y) * nx
                            });
                        }
                    }
                },
            );
        return;
    }
    out.par_chunks_mut(nx * ROWS_PER_TASK)
        .enumerate()
        .for_each_init(
            || (vec![0.0f32; nx + 2 * r], vec![0usize; r], vec![0usize; r]),
            |(pad, plus, minus), (task, chunk)| {
                for (j, o) in chunk.chunks_exact_mut(nx).enumerate() {
                    let row = task * ROWS_PER_TASK + j;
                    let (y, z) = (row % ny, row / ny);
                    if axis == 0 {
                        pad_row(pad, &src[row * nx..(row + 1) * nx], r);
                        // The padded row's taps: r ± d.
                        conv_rows_at(o, pad, k, plus, minus, |d| (r as isize + d) as usize);
                    } else {
                        // The row `d` voxels away along y (clamped).
                        conv_rows_at(o, src, k, plus, minus, |d| {
                            let yy = (y as isize + d).clamp(0, ny as isize - 1) as usize;
                            (z * ny + yy) * nx
                        });
                    }
                }
            },
        );
}

/// `o` from the rows of `src` that start at `start(d)` for d in −r..=r (r
/// = `plus.len()`, the kernel's radius; clamping is the caller's): fills
/// the tap offsets and runs [`conv_row`].
fn conv_rows_at(
    o: &mut [f32],
    src: &[f32],
    k: &Kernel,
    plus: &mut [usize],
    minus: &mut [usize],
    start: impl Fn(isize) -> usize,
) {
    for d in 1..=plus.len() {
        plus[d - 1] = start(d as isize);
        minus[d - 1] = start(-(d as isize));
    }
    conv_row(o, src, start(0), k, plus, minus);
}

/// `line` into `pad` with `r` copies of its edge values on either side
/// (clamp to edge); `pad.len() == line.len() + 2r`.
pub(crate) fn pad_row(pad: &mut [f32], line: &[f32], r: usize) {
    let n = line.len();
    pad[..r].fill(line[0]);
    pad[r..r + n].copy_from_slice(line);
    pad[r + n..].fill(line[n - 1]);
}

/// One output row: `o[i] = centre·src[c + i] + Σ_k side[k]·(src[plus[k] + i]
/// ± src[minus[k] + i])`, taps in order. Multiply then add (no FMA), so
/// every target gives the same bits.
#[multiversion::multiversion(targets("x86_64+avx2+avx", "x86_64+avx", "aarch64+neon"))]
pub(crate) fn conv_row(
    o: &mut [f32],
    src: &[f32],
    c: usize,
    k: &Kernel,
    plus: &[usize],
    minus: &[usize],
) {
    let n = o.len();
    let centre = &src[c..c + n];
    for i in 0..n {
        o[i] = k.centre * centre[i];
    }
    for ((&w, &p), &m) in k.side.iter().zip(plus).zip(minus) {
        let (a, b) = (&src[p..p + n], &src[m..m + n]);
        if k.antisymmetric {
            for i in 0..n {
                o[i] += w * (a[i] - b[i]);
            }
        } else {
            for i in 0..n {
                o[i] += w * (a[i] + b[i]);
            }
        }
    }
}

/// Convolves `src` with one kernel per axis, applied z, then y, then x
/// (`None` leaves an axis alone), into a new grid.
pub fn separable(src: &[f32], dims: [usize; 3], kernels: [Option<&Kernel>; 3]) -> Vec<f32> {
    let mut cur: Option<Vec<f32>> = None;
    for axis in [2, 1, 0] {
        if let Some(k) = kernels[axis] {
            let mut out = vec![0.0f32; src.len()];
            convolve_axis(cur.as_deref().unwrap_or(src), dims, k, axis, &mut out);
            cur = Some(out);
        }
    }
    cur.unwrap_or_else(|| src.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_have_their_moments() {
        for sigma in [0.01, 0.3, 0.7, 1.0, 2.5, 6.0] {
            let g = Kernel::gaussian(0, sigma, 1000).taps();
            let d = Kernel::gaussian(1, sigma, 1000).taps();
            let dd = Kernel::gaussian(2, sigma, 1000).taps();
            let r = (g.len() / 2) as f64;
            let m = |t: &[f32], p: i32| -> f64 {
                t.iter()
                    .enumerate()
                    .map(|(i, &w)| (i as f64 - r).powi(p) * f64::from(w))
                    .sum()
            };
            assert!((m(&g, 0) - 1.0).abs() < 1e-6, "σ {sigma}: Σ g");
            assert!(
                m(&d, 0).abs() < 1e-6 && (m(&d, 1) - 1.0).abs() < 1e-6,
                "σ {sigma}: d"
            );
            assert!(m(&dd, 0).abs() < 1e-5, "σ {sigma}: Σ dd = {}", m(&dd, 0));
            assert!((m(&dd, 2) / 2.0 - 1.0).abs() < 1e-5, "σ {sigma}: dd moment");
        }
    }

    #[test]
    fn radius_is_capped_by_the_axis() {
        assert_eq!(kernel_radius(5.0, 1000), 20);
        assert_eq!(kernel_radius(5.0, 7), 6);
        assert_eq!(kernel_radius(5.0, 1), 0);
        assert_eq!(kernel_radius(0.001, 10), 1);
        assert_eq!(kernel_radius(f64::INFINITY, 10), 9);
        let k = Kernel::gaussian(1, 3.0, 1);
        assert_eq!((k.centre, k.radius()), (0.0, 0));
    }
}
