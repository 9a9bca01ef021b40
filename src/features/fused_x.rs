//! The bank's last filter pass (along x) fused with the per-voxel products
//! that combine a scale's derivatives (gradient magnitude, Laplacian,
//! Hessian eigenvalues).
//!
//! Unfused, each of a scale's derivatives was written as a whole plane
//! (ten for the default bank), then read back by the products: per scale
//! ten planes of traffic, ten fresh planes' page faults, and a copy for the
//! smoothed value. Here one output row at a time computes every wanted
//! derivative of that row into row buffers that stay in L1, applies the
//! products, and writes only the bank's outputs. The arithmetic is that of
//! [`super::filters::convolve_axis`] along x and of the unfused products,
//! operation for operation, so the results are the same bits (tested
//! against the plane-by-plane path in `bank`'s tests).

use rayon::prelude::*;

use super::eigen::eigenvalues_sym3_f32;
use super::filters::{conv_row, pad_row, Kernel};

/// A per-voxel output of one scale, from derivatives given by their index in
/// the scale's list of derivative orders.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Product {
    /// The derivative itself (the smoothed value for order 0).
    Derivative(usize),
    /// `sqrt((kx·gx)² + (ky·gy)² + (kz·gz)²)` of the first derivatives.
    GradientMagnitude([usize; 3]),
    /// `kx²·gxx + ky²·gyy + kz²·gzz`.
    Laplacian([usize; 3]),
    /// The three descending eigenvalues of the scaled Hessian (xx, yy, zz,
    /// xy, xz, yz): three planes.
    HessianEigen([usize; 6]),
}

impl Product {
    pub(crate) fn planes(self) -> usize {
        match self {
            Product::HessianEigen(_) => 3,
            _ => 1,
        }
    }
}

/// Rows per parallel task: a few rows amortise rayon's scheduling while the
/// row buffers stay in L1.
const ROWS_PER_TASK: usize = 8;

/// The x pass and the products for a grid of `dims` (x fastest).
/// `sources[s]` is a plane filtered along z and y already; derivative `d`
/// is `sources[source_of[d]]` convolved along x with `x_kernels[d]`.
/// `k` is the per-axis scale factor σ/spacing. `outputs` receives the
/// products' planes in order (each `dims` voxels; their previous contents
/// are overwritten).
pub(crate) fn x_pass_with_products(
    dims: [usize; 3],
    sources: &[&[f32]],
    source_of: &[usize],
    x_kernels: &[&Kernel],
    k: [f32; 3],
    products: &[Product],
    outputs: &mut [Vec<f32>],
) {
    let [nx, ny, nz] = dims;
    let n = nx * ny * nz;
    assert_eq!(
        source_of.len(),
        x_kernels.len(),
        "one source per derivative"
    );
    assert!(sources.iter().all(|s| s.len() == n), "source sizes");
    let planes: usize = products.iter().map(|p| p.planes()).sum();
    assert_eq!(outputs.len(), planes, "one output per product plane");
    assert!(outputs.iter().all(|o| o.len() == n), "output sizes");
    if n == 0 || planes == 0 {
        return;
    }
    let r = x_kernels.iter().map(|k| k.radius()).max().unwrap_or(0);
    let task_len = nx * ROWS_PER_TASK;
    // Each task gets its rows of every output plane.
    let mut tasks: Vec<Vec<&mut [f32]>> = (0..n.div_ceil(task_len))
        .map(|_| Vec::with_capacity(planes))
        .collect();
    for plane in outputs.iter_mut() {
        for (t, rows) in plane.chunks_mut(task_len).enumerate() {
            tasks[t].push(rows);
        }
    }
    let plus: Vec<usize> = (1..=r).map(|d| r + d).collect();
    let minus: Vec<usize> = (1..=r).map(|d| r - d).collect();
    tasks.into_par_iter().enumerate().for_each_init(
        || {
            (
                vec![0.0f32; nx + 2 * r],
                vec![vec![0.0f32; nx]; x_kernels.len()],
            )
        },
        |(pad, d), (t, mut out)| {
            let rows_here = out[0].len() / nx;
            for j in 0..rows_here {
                let row = t * ROWS_PER_TASK + j;
                for (s, plane) in sources.iter().enumerate() {
                    if !source_of.contains(&s) {
                        continue;
                    }
                    pad_row(pad, &plane[row * nx..(row + 1) * nx], r);
                    for (i, kernel) in x_kernels.iter().enumerate() {
                        if source_of[i] == s {
                            conv_row(&mut d[i], pad, r, kernel, &plus, &minus);
                        }
                    }
                }
                let at = j * nx..(j + 1) * nx;
                let mut p = 0;
                for &product in products {
                    match product {
                        Product::Derivative(i) => out[p][at.clone()].copy_from_slice(&d[i]),
                        Product::GradientMagnitude(g) => {
                            let o = &mut out[p][at.clone()];
                            let (gx, gy, gz) = (&d[g[0]], &d[g[1]], &d[g[2]]);
                            for i in 0..nx {
                                let (x, y, z) = (k[0] * gx[i], k[1] * gy[i], k[2] * gz[i]);
                                o[i] = ((x * x + y * y) + z * z).sqrt();
                            }
                        }
                        Product::Laplacian(h) => {
                            let o = &mut out[p][at.clone()];
                            let kk = k.map(|v| v * v);
                            let (hx, hy, hz) = (&d[h[0]], &d[h[1]], &d[h[2]]);
                            for i in 0..nx {
                                o[i] = (kk[0] * hx[i] + kk[1] * hy[i]) + kk[2] * hz[i];
                            }
                        }
                        Product::HessianEigen(h) => {
                            let fac = [
                                k[0] * k[0],
                                k[1] * k[1],
                                k[2] * k[2],
                                k[0] * k[1],
                                k[0] * k[2],
                                k[1] * k[2],
                            ];
                            let m: [&[f32]; 6] = std::array::from_fn(|c| d[h[c]].as_slice());
                            let [a, b, c] = &mut out[p..p + 3] else {
                                unreachable!("three planes")
                            };
                            eigenvalues_sym3_f32(
                                m,
                                fac,
                                [&mut a[at.clone()], &mut b[at.clone()], &mut c[at.clone()]],
                            );
                        }
                    }
                    p += product.planes();
                }
            }
        },
    );
}
