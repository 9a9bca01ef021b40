//! Work only where the scene needs it: classify a subset of bricks of the
//! volume (those a cutting plane keeps, or those whose features a volume
//! edit changed) into an existing certainty volume, leaving the rest as is.
//!
//! Bricks are cubes of `brick` voxels (the last ones clipped at the volume's
//! edge). A voxel's features read its six face neighbours, so a changed
//! voxel touches the bricks of its neighbours too; a ray sample near a
//! cutting plane interpolates voxels up to one voxel on the far side, so a
//! brick is kept when its box grown by one voxel reaches the kept side.

use rayon::prelude::*;

use super::Classifier;
use crate::features::{FeatureError, FeatureSpec, RowExtractor};
use crate::volume::{CuttingPlane, Volume};

/// A grid of `brick`³ voxel bricks over a volume of `dims` voxels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BrickGrid {
    pub dims: [usize; 3],
    pub brick: usize,
}

impl BrickGrid {
    /// `brick` is clamped to at least 1 voxel.
    pub fn new(dims: [usize; 3], brick: usize) -> BrickGrid {
        BrickGrid {
            dims,
            brick: brick.max(1),
        }
    }

    /// Bricks along each axis.
    pub fn counts(&self) -> [usize; 3] {
        self.dims.map(|d| d.div_ceil(self.brick))
    }

    pub fn len(&self) -> usize {
        self.counts().iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Brick index (x fastest) of voxel (x, y, z).
    pub fn brick_of(&self, x: usize, y: usize, z: usize) -> usize {
        let [cx, cy, _] = self.counts();
        let b = self.brick;
        ((z / b) * cy + y / b) * cx + x / b
    }

    /// Bricks on the kept side of every plane (planes in box millimetres,
    /// voxel i's centre at (i + 0.5) · spacing, as the ray caster uses them).
    pub fn kept_by_planes(&self, spacing_mm: [f32; 3], planes: &[CuttingPlane]) -> Vec<bool> {
        let [cx, cy, cz] = self.counts();
        let b = self.brick;
        let mut kept = Vec::with_capacity(self.len());
        for bz in 0..cz {
            for by in 0..cy {
                for bx in 0..cx {
                    let lo_hi = |a: usize, bi: usize| {
                        let first = (bi * b) as f32;
                        let last = ((bi + 1) * b).min(self.dims[a]) as f32;
                        // Voxel centres first+0.5 .. last-0.5, grown by one voxel.
                        ((first - 0.5) * spacing_mm[a], (last + 0.5) * spacing_mm[a])
                    };
                    let ranges = [lo_hi(0, bx), lo_hi(1, by), lo_hi(2, bz)];
                    let keep = planes.iter().all(|p| {
                        // The box corner farthest along the normal.
                        let best: f32 = (0..3)
                            .map(|a| {
                                let (lo, hi) = ranges[a];
                                (p.normal[a] * lo).max(p.normal[a] * hi)
                            })
                            .sum();
                        best + p.offset_mm >= 0.0
                    });
                    kept.push(keep);
                }
            }
        }
        kept
    }

    /// Bricks whose features read any of `changed_voxels` (voxel indices,
    /// x fastest): each voxel and its six face neighbours.
    pub fn touched_by(&self, changed_voxels: &[usize]) -> Vec<bool> {
        let mut touched = vec![false; self.len()];
        let [nx, ny, nz] = self.dims;
        for &i in changed_voxels {
            if i >= nx * ny * nz {
                continue;
            }
            let (x, y, z) = (i % nx, (i / nx) % ny, i / (nx * ny));
            let mut mark = |x: usize, y: usize, z: usize| touched[self.brick_of(x, y, z)] = true;
            mark(x, y, z);
            mark(x.saturating_sub(1), y, z);
            mark((x + 1).min(nx - 1), y, z);
            mark(x, y.saturating_sub(1), z);
            mark(x, (y + 1).min(ny - 1), z);
            mark(x, y, z.saturating_sub(1));
            mark(x, y, (z + 1).min(nz - 1));
        }
        touched
    }
}

/// Classifies the voxels of the `active` bricks of `grid` into `out` (one
/// certainty per voxel, x fastest; other voxels are left untouched) and
/// returns how many voxels were classified. Same numbers as
/// [`super::apply::classify_volume`] for those voxels.
pub fn classify_bricks(
    classifier: &dyn Classifier,
    spec: &FeatureSpec,
    volume: &Volume,
    grid: &BrickGrid,
    active: &[bool],
    out: &mut [f32],
) -> Result<usize, FeatureError> {
    let bad = |why: String| Err(FeatureError::InvalidSpec(why));
    if classifier.n_inputs() != spec.len() {
        return bad(format!(
            "the classifier takes {} inputs, the feature spec defines {}",
            classifier.n_inputs(),
            spec.len()
        ));
    }
    if grid.dims != volume.dims() || active.len() != grid.len() {
        return bad(format!(
            "brick grid {:?} ({} flags) for a {:?} volume",
            grid.dims,
            active.len(),
            volume.dims()
        ));
    }
    if out.len() != volume.voxel_count() {
        return bad(format!(
            "{} certainty values for {} voxels",
            out.len(),
            volume.voxel_count()
        ));
    }
    let proto = RowExtractor::new(spec, volume)?;
    let [nx, ny, _] = volume.dims();
    let [cx, cy, _] = grid.counts();
    let (b, nf) = (grid.brick, spec.len());
    // Several rows per task; the active runs of all of them are packed into
    // one feature-major batch, so the classifier sees long batches (its
    // kernels work in blocks of 64 voxels) whatever the run lengths.
    let rows_per_task = (8192 / nx.max(1)).max(1);
    let classified = out
        .par_chunks_mut(nx * rows_per_task)
        .enumerate()
        .map_init(
            || {
                (
                    proto.clone(),
                    vec![0.0f32; nf * nx],
                    vec![0.0f32; nf * nx * rows_per_task],
                    vec![0.0f32; nx * rows_per_task],
                    Vec::new(),
                )
            },
            |(ex, row, batch, result, runs), (task, rows)| {
                // (row within the task, first x, end x)
                runs.clear();
                for k in 0..rows.len() / nx {
                    let r = task * rows_per_task + k;
                    let (y, z) = (r % ny, r / ny);
                    let first_brick = ((z / b) * cy + y / b) * cx;
                    let flags = &active[first_brick..first_brick + cx];
                    let mut bx = 0;
                    while bx < cx {
                        if !flags[bx] {
                            bx += 1;
                            continue;
                        }
                        let start = bx;
                        while bx < cx && flags[bx] {
                            bx += 1;
                        }
                        runs.push((k, start * b, (bx * b).min(nx)));
                    }
                }
                let total: usize = runs.iter().map(|&(_, x0, x1)| x1 - x0).sum();
                if total == 0 {
                    return 0;
                }
                if total == rows.len() {
                    // Every voxel of the task: the whole-volume path, no packing.
                    let n_rows = rows.len() / nx;
                    let first = task * rows_per_task;
                    ex.extract_rows_soa(first, n_rows, &mut batch[..nf * total]);
                    classifier.predict_soa(&batch[..nf * total], total, rows);
                    return total;
                }
                let mut at = 0;
                let mut extracted = usize::MAX;
                for &(k, x0, x1) in runs.iter() {
                    if extracted != k {
                        ex.extract_rows_soa(task * rows_per_task + k, 1, row);
                        extracted = k;
                    }
                    let n = x1 - x0;
                    for f in 0..nf {
                        batch[f * total + at..f * total + at + n]
                            .copy_from_slice(&row[f * nx + x0..f * nx + x1]);
                    }
                    at += n;
                }
                classifier.predict_soa(&batch[..nf * total], total, &mut result[..total]);
                let mut at = 0;
                for &(k, x0, x1) in runs.iter() {
                    let n = x1 - x0;
                    rows[k * nx + x0..k * nx + x1].copy_from_slice(&result[at..at + n]);
                    at += n;
                }
                total
            },
        )
        .sum();
    Ok(classified)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    #[test]
    fn planes_keep_the_right_bricks() {
        let grid = BrickGrid::new([32, 16, 8], 8);
        assert_eq!(grid.counts(), [4, 2, 1]);
        // Keep x ≥ 16 mm at 1 mm spacing: bricks 2 and 3 along x, plus
        // brick 1 whose box grown by a voxel reaches 16.5 mm.
        let plane = CuttingPlane::axis(0, 16.0, true);
        let kept = grid.kept_by_planes([1.0; 3], &[plane]);
        let along_x: Vec<bool> = (0..4).map(|bx| kept[bx]).collect();
        assert_eq!(along_x, [false, true, true, true]);
        let plane = CuttingPlane::axis(0, 20.0, true);
        let kept = grid.kept_by_planes([1.0; 3], &[plane]);
        assert_eq!(
            (0..4).map(|bx| kept[bx]).collect::<Vec<_>>(),
            [false, false, true, true]
        );
        // No plane: everything; a plane keeping nothing of the box: nothing.
        assert!(grid.kept_by_planes([1.0; 3], &[]).iter().all(|&k| k));
        let away = CuttingPlane::through(Vec3::new(100.0, 0.0, 0.0), Vec3::X);
        assert!(grid.kept_by_planes([1.0; 3], &[away]).iter().all(|&k| !k));
    }

    #[test]
    fn touched_bricks_include_neighbours() {
        let grid = BrickGrid::new([16, 16, 16], 8);
        // Voxel (7, 0, 0): its +x neighbour is in brick 1.
        let touched = grid.touched_by(&[7]);
        assert_eq!(touched.iter().filter(|&&t| t).count(), 2);
        assert!(touched[0] && touched[1]);
        let touched = grid.touched_by(&[3 + 3 * 16 + 3 * 256]);
        assert_eq!(touched.iter().filter(|&&t| t).count(), 1);
    }
}
