//! The procedural phantom's built-in strokes
//! ([`crate::volume::phantom`]), placed on its truth.
//!
//! [`phantom_strokes`] gives short polylines on the three mid slices (index
//! `dims / 2` of each axis): "in" strokes of material 1 (label 2) in the
//! brain, "out" strokes (label 1) on scalp, skull and background, and, on the
//! axial slice through the lesion centre (which is the mid Z slice), strokes
//! of material 2 (label 3) on the lesion when the lesion is big enough at this
//! size. Strokes on the thin shells (scalp, skull) are longer (4–10 segments
//! instead of 2–5) and may start in any direction, so they trace the shell as
//! a user would instead of ending at its edge after one step; the shells
//! otherwise get too few samples for position to tell scalp from brain.
//! Every stroke is kept away from tissue boundaries by its brush radius
//! plus a rasterisation margin, so whatever the brush's exact disk convention
//! it only paints voxels of its own tissue.
//!

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use super::{material_label, Axis, Stroke, LABEL_OUT};
use crate::volume::phantom::{mix64, Phantom, Tissue};

/// The phantom's built-in strokes: a pure function of its truth and
/// parameters (seed, size, spacing), so every call gives the same strokes.
pub fn phantom_strokes(phantom: &Phantom) -> Vec<Stroke> {
    let p = &phantom.params;
    place_strokes(
        &phantom.truth,
        phantom.volume.dims(),
        phantom.volume.spacing_mm(),
        p.seed,
        p.size,
    )
}

/// The paint label the built-in strokes of `tissue` use.
pub const fn tissue_paint_label(tissue: Tissue) -> u8 {
    match tissue {
        Tissue::Brain => material_label(1),
        Tissue::Lesion => material_label(2),
        Tissue::Background | Tissue::Skull | Tissue::Scalp => LABEL_OUT,
    }
}

/// One axis slice of the truth in stroke coordinates (u, v).
struct TruthSlice {
    nu: usize,
    nv: usize,
    /// In-plane spacing (mm) of u and v.
    su: f32,
    sv: f32,
    labels: Vec<u8>,
}

impl TruthSlice {
    fn extract(truth: &[u8], dims: [usize; 3], spacing_mm: [f32; 3], axis: Axis, k: usize) -> Self {
        let (ua, va) = match axis {
            Axis::Z => (0, 1),
            Axis::Y => (0, 2),
            Axis::X => (1, 2),
        };
        let (nu, nv) = (dims[ua], dims[va]);
        let mut labels = Vec::with_capacity(nu * nv);
        for v in 0..nv {
            for u in 0..nu {
                let mut c = [0usize; 3];
                c[ua] = u;
                c[va] = v;
                c[3 - ua - va] = k;
                labels.push(truth[(c[2] * dims[1] + c[1]) * dims[0] + c[0]]);
            }
        }
        TruthSlice {
            nu,
            nv,
            su: spacing_mm[ua],
            sv: spacing_mm[va],
            labels,
        }
    }

    /// (u, v) of in-slice linear index `i`.
    fn uv(&self, i: usize) -> [f32; 2] {
        [(i % self.nu) as f32, (i / self.nu) as f32]
    }

    /// Voxels from which a brush of `radius_vox` (in units of the smaller
    /// in-plane spacing) centred anywhere within half a voxel paints only
    /// `tissue`, even for a rasteriser that includes voxels up to half a voxel
    /// beyond the radius. Also keeps the brush inside the slice.
    fn safe_mask(&self, tissue: Tissue, radius_vox: f32) -> Vec<bool> {
        let s_min = self.su.min(self.sv);
        let reach_mm = (radius_vox + 0.5) * s_min + 0.5 * self.su.hypot(self.sv) + 1e-3;
        let ru = (reach_mm / self.su).floor() as isize;
        let rv = (reach_mm / self.sv).floor() as isize;
        let offsets: Vec<(isize, isize)> = (-rv..=rv)
            .flat_map(|dv| (-ru..=ru).map(move |du| (du, dv)))
            .filter(|&(du, dv)| {
                let (a, b) = (du as f32 * self.su, dv as f32 * self.sv);
                a * a + b * b <= reach_mm * reach_mm
            })
            .collect();
        let target = tissue.label();
        let mut safe = vec![false; self.labels.len()];
        for v in 0..self.nv {
            for u in 0..self.nu {
                if self.labels[v * self.nu + u] != target {
                    continue;
                }
                safe[v * self.nu + u] = offsets.iter().all(|&(du, dv)| {
                    let (uu, vv) = (u as isize + du, v as isize + dv);
                    uu >= 0
                        && vv >= 0
                        && (uu as usize) < self.nu
                        && (vv as usize) < self.nv
                        && self.labels[vv as usize * self.nu + uu as usize] == target
                });
            }
        }
        safe
    }
}

/// How many strokes of each tissue go on each mid slice, and the brush radii
/// to try (largest first; smaller ones only where the tissue is too thin).
const STROKE_PLAN: [(Tissue, usize, &[f32]); 5] = [
    (Tissue::Brain, 6, &[3.0, 2.5, 2.0, 1.5, 1.0]),
    (Tissue::Scalp, 3, &[2.0, 1.5, 1.0]),
    (Tissue::Skull, 2, &[2.0, 1.5, 1.0]),
    (Tissue::Background, 3, &[3.0, 2.5, 2.0]),
    (Tissue::Lesion, 2, &[2.0, 1.5, 1.0]),
];

fn place_strokes(
    truth: &[u8],
    dims: [usize; 3],
    spacing_mm: [f32; 3],
    seed: u64,
    size: usize,
) -> Vec<Stroke> {
    let step_vox = (0.04 * size as f32).max(2.0);
    let mut strokes = Vec::new();
    for (ai, axis) in [Axis::Z, Axis::Y, Axis::X].into_iter().enumerate() {
        let k = dims[match axis {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }] / 2;
        let slice = TruthSlice::extract(truth, dims, spacing_mm, axis, k);
        for (ti, &(tissue, count, radii)) in STROKE_PLAN.iter().enumerate() {
            // The lesion sits on the axial mid slice only.
            if tissue == Tissue::Lesion && axis != Axis::Z {
                continue;
            }
            let Some((radius, safe)) = radii.iter().find_map(|&r| {
                let safe = slice.safe_mask(tissue, r);
                safe.iter().any(|&s| s).then_some((r, safe))
            }) else {
                continue;
            };
            let mut rng = Pcg64::seed_from_u64(mix64(seed ^ ((ai as u64) << 8 | ti as u64)));
            let candidates: Vec<usize> = (0..safe.len()).filter(|&i| safe[i]).collect();
            let mut placed: Vec<[f32; 2]> = Vec::new();
            for _ in 0..count {
                // Best of a few random starts, farthest from the strokes
                // already placed, spreads the samples over the tissue.
                let start = (0..8)
                    .map(|_| candidates[rng.random_range(0..candidates.len())])
                    .max_by(|&a, &b| {
                        let da = nearest_sq(&placed, slice.uv(a));
                        let db = nearest_sq(&placed, slice.uv(b));
                        da.total_cmp(&db).then(b.cmp(&a))
                    })
                    .unwrap_or(candidates[0]);
                // Thin shells get longer strokes along them, as a user traces
                // the scalp or skull; compact tissues get short dabs.
                let segments = match tissue {
                    Tissue::Scalp | Tissue::Skull => (4, 10),
                    _ => (2, 5),
                };
                let points = walk(&slice, &safe, start, step_vox, segments, &mut rng);
                placed.extend_from_slice(&points);
                strokes.push(Stroke {
                    axis,
                    slice: k,
                    points,
                    radius_vox: radius,
                    label: tissue_paint_label(tissue),
                });
            }
        }
    }
    strokes
}

/// Squared distance (voxels²) from `p` to the nearest of `points` (∞ if none).
fn nearest_sq(points: &[[f32; 2]], p: [f32; 2]) -> f32 {
    points
        .iter()
        .map(|q| (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2))
        .fold(f32::INFINITY, f32::min)
}

/// A random polyline of `segments.0..=segments.1` segments (fewer where the
/// tissue ends) from `start` that stays on `safe`.
fn walk(
    slice: &TruthSlice,
    safe: &[bool],
    start: usize,
    step_vox: f32,
    segments: (usize, usize),
    rng: &mut Pcg64,
) -> Vec<[f32; 2]> {
    let is_safe = |p: [f32; 2]| {
        let (u, v) = (p[0].round(), p[1].round());
        u >= 0.0
            && v >= 0.0
            && (u as usize) < slice.nu
            && (v as usize) < slice.nv
            && safe[v as usize * slice.nu + u as usize]
    };
    let segment_safe = |a: [f32; 2], b: [f32; 2]| {
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        let n = (len / 0.25).ceil().max(1.0) as usize;
        (0..=n).all(|i| {
            let t = i as f32 / n as f32;
            is_safe([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])])
        })
    };
    let mut points = vec![slice.uv(start)];
    let mut heading = rng.random_range(0.0..std::f32::consts::TAU);
    let segments = rng.random_range(segments.0..=segments.1);
    for s in 0..segments {
        let last = points[points.len() - 1];
        // The first segment may go any way (on a thin tissue only the two
        // directions along it fit); later ones turn gently.
        let turn = if s == 0 { std::f32::consts::PI } else { 1.0 };
        let next = (0..24).find_map(|_| {
            let h = heading + rng.random_range(-turn..turn);
            let len = step_vox * rng.random_range(0.6f32..1.2);
            let p = [
                (last[0] + len * h.cos()).round(),
                (last[1] + len * h.sin()).round(),
            ];
            (segment_safe(last, p) && p != last).then_some((p, h))
        });
        match next {
            Some((p, h)) => {
                points.push(p);
                heading = h;
            }
            None => break,
        }
    }
    points
}
