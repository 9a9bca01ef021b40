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

/// A model's certainty kept where cutting planes show it: after a weight
/// update only the bricks the planes keep are classified, and a plane that
/// uncovers bricks has those classified for the current model then. The
/// viewer's PRE under a CPU Vulkan driver keeps one per material.
#[derive(Debug, Clone)]
pub struct ClippedCertainty {
    grid: BrickGrid,
    /// The model generation `values` hold in the `fresh` bricks.
    generation: Option<u64>,
    /// One certainty per voxel, x fastest; bricks not fresh hold an older
    /// model's values (or 0), never shown: the planes cut them away.
    values: Vec<f32>,
    fresh: Vec<bool>,
}

impl ClippedCertainty {
    /// Nothing classified yet, for a volume of `dims` in `brick`³ bricks.
    pub fn new(dims: [usize; 3], brick: usize) -> ClippedCertainty {
        let grid = BrickGrid::new(dims, brick);
        ClippedCertainty {
            grid,
            generation: None,
            values: vec![0.0; dims.iter().product()],
            fresh: vec![false; grid.len()],
        }
    }

    /// Whether [`ClippedCertainty::update`] has work for model
    /// `generation` under `planes` (box millimetres).
    pub fn needs_update(
        &self,
        generation: u64,
        spacing_mm: [f32; 3],
        planes: &[CuttingPlane],
    ) -> bool {
        self.generation != Some(generation)
            || self
                .grid
                .kept_by_planes(spacing_mm, planes)
                .iter()
                .zip(&self.fresh)
                .any(|(&kept, &fresh)| kept && !fresh)
    }

    /// Classifies, with `classifier` of model `generation`, the bricks
    /// `planes` keep that do not hold it yet; returns the voxels classified.
    /// The values of kept bricks are then [`super::apply::classify_volume`]'s.
    pub fn update(
        &mut self,
        classifier: &dyn Classifier,
        spec: &FeatureSpec,
        volume: &Volume,
        generation: u64,
        planes: &[CuttingPlane],
    ) -> Result<usize, FeatureError> {
        if self.grid.dims != volume.dims() {
            return Err(FeatureError::InvalidSpec(format!(
                "certainty kept for {:?} voxels, the volume has {:?}",
                self.grid.dims,
                volume.dims()
            )));
        }
        if self.generation != Some(generation) {
            self.fresh.fill(false);
            self.generation = Some(generation);
        }
        let active: Vec<bool> = self
            .grid
            .kept_by_planes(volume.spacing_mm(), planes)
            .iter()
            .zip(&self.fresh)
            .map(|(&kept, &fresh)| kept && !fresh)
            .collect();
        let classified = classify_bricks(
            classifier,
            spec,
            volume,
            &self.grid,
            &active,
            &mut self.values,
        )?;
        for (fresh, active) in self.fresh.iter_mut().zip(active) {
            *fresh |= active;
        }
        Ok(classified)
    }

    pub fn values(&self) -> &[f32] {
        &self.values
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    /// Only what the planes show is classified, and it is the whole-volume
    /// classification there; a moved plane classifies only what it
    /// uncovers; a new model reclassifies only what is shown.
    #[test]
    fn clipped_certainty_classifies_what_the_planes_show() {
        use crate::classify::mlp::{Mlp, MlpParams};
        use crate::features::Inputs;
        use crate::volume::phantom::{generate, PhantomParams};
        let volume = generate(&PhantomParams {
            size: 32,
            ..PhantomParams::default()
        })
        .expect("phantom")
        .volume;
        let spec = FeatureSpec::for_volume(&volume, Inputs::all(1)).expect("spec");
        let mlp = |seed| {
            Mlp::new(
                spec.len(),
                MlpParams {
                    seed,
                    ..MlpParams::default()
                },
            )
            .expect("mlp")
        };
        let (first, second) = (mlp(1), mlp(2));
        let whole = |m: &Mlp| {
            crate::classify::apply::classify_volume(m, &spec, &volume, false).expect("classify")
        };
        let (whole1, whole2) = (whole(&first), whole(&second));
        let spacing = volume.spacing_mm();
        let half = |mm: f32| vec![CuttingPlane::axis(0, mm * spacing[0], true)];
        let kept_equal = |c: &ClippedCertainty, planes: &[CuttingPlane], truth: &[f32]| {
            let kept = c.grid.kept_by_planes(spacing, planes);
            let [nx, ny, _] = volume.dims();
            c.values().iter().zip(truth).enumerate().all(|(i, (a, b))| {
                let (x, y, z) = (i % nx, (i / nx) % ny, i / (nx * ny));
                !kept[c.grid.brick_of(x, y, z)] || a == b
            })
        };
        let mut c = ClippedCertainty::new(volume.dims(), 8);
        let planes = half(16.0);
        assert!(c.needs_update(1, spacing, &planes));
        let n = c
            .update(&first, &spec, &volume, 1, &planes)
            .expect("update");
        // Bricks 1..4 along x of 4 (brick 1 reaches the plane's voxel).
        assert_eq!(n, 32 * 32 * 24);
        assert!(kept_equal(&c, &planes, &whole1));
        assert!(!c.needs_update(1, spacing, &planes));
        // Nothing new to show: nothing classified.
        assert_eq!(
            c.update(&first, &spec, &volume, 1, &planes)
                .expect("update"),
            0
        );
        // The plane moves left by one brick: that brick only.
        let wider = half(8.0);
        assert!(c.needs_update(1, spacing, &wider));
        let n = c.update(&first, &spec, &volume, 1, &wider).expect("update");
        assert_eq!(n, 32 * 32 * 8);
        assert!(kept_equal(&c, &wider, &whole1));
        // A new model: what the planes show, not the rest.
        let n = c
            .update(&second, &spec, &volume, 2, &planes)
            .expect("update");
        assert_eq!(n, 32 * 32 * 24);
        assert!(kept_equal(&c, &planes, &whole2));
        // No plane: the whole volume, equal to classify_volume.
        c.update(&second, &spec, &volume, 2, &[]).expect("update");
        assert_eq!(c.values(), whole2.as_slice());
    }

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
