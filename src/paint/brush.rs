//! Brush and eraser: which voxels a stroke covers, and the diff it makes.

use super::{LabelVolume, PaintError, Stroke};

/// One voxel a stroke changed (linear index as in [`LabelVolume::index`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VoxelChange {
    pub index: usize,
    pub old: u8,
    pub new: u8,
}

/// The voxels one stroke changed, each once: enough to undo and redo it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct StrokeDiff {
    pub changes: Vec<VoxelChange>,
}

impl StrokeDiff {
    pub fn is_empty(&self) -> bool {
        self.changes.is_empty()
    }
    pub fn len(&self) -> usize {
        self.changes.len()
    }
    /// Heap bytes held by this diff.
    pub fn memory_bytes(&self) -> usize {
        self.changes.capacity() * std::mem::size_of::<VoxelChange>()
    }
    /// Restores the old values (in reverse order, so the result is exact).
    pub(crate) fn revert(&self, labels: &mut LabelVolume) {
        let data = labels.data_mut();
        for c in self.changes.iter().rev() {
            data[c.index] = c.old;
        }
    }
    /// Writes the new values again.
    pub(crate) fn reapply(&self, labels: &mut LabelVolume) {
        let data = labels.data_mut();
        for c in &self.changes {
            data[c.index] = c.new;
        }
    }
}

/// Relative slack on the disk boundary test, so a voxel centre exactly on the
/// brush rim (e.g. distance 2 for radius 2) is inside despite rounding.
const RIM_SLACK: f64 = 1e-9;

/// Paints `stroke` into `labels` (voxel spacing `spacing_mm` of the grid) and
/// returns the voxels it changed.
///
/// A voxel of the slice is covered when its centre lies within
/// `radius_vox × min(in-plane spacing)` millimetres of the stroke's polyline
/// (distance measured in mm, so the disk is round on screen and elliptic in
/// voxels for anisotropic spacing; the rim counts as inside), or when a
/// polyline segment passes through its closed voxel square (so thin brushes
/// and fast drags leave no gaps), or — for a single-point stroke — when it
/// is the voxel nearest the point (so radius 0 paints exactly one voxel).
/// Points may lie outside the slice; only voxels inside the volume change.
pub fn paint_stroke(
    labels: &mut LabelVolume,
    stroke: &Stroke,
    spacing_mm: [f32; 3],
) -> Result<StrokeDiff, PaintError> {
    if !spacing_mm.iter().all(|s| s.is_finite() && *s > 0.0) {
        return Err(PaintError::BadSpacing(spacing_mm));
    }
    let dims = labels.dims();
    let axis = stroke.axis.index();
    if stroke.slice >= dims[axis] {
        return Err(PaintError::SliceOutOfRange {
            axis: stroke.axis,
            slice: stroke.slice,
            size: dims[axis],
        });
    }
    if !(stroke.radius_vox.is_finite() && stroke.radius_vox >= 0.0) {
        return Err(PaintError::BadStroke(format!(
            "radius {} (must be a finite number ≥ 0)",
            stroke.radius_vox
        )));
    }
    if let Some(p) = stroke
        .points
        .iter()
        .find(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Err(PaintError::BadStroke(format!("non-finite point {p:?}")));
    }

    let (au, av) = stroke.axis.in_plane();
    let (nu, nv) = (dims[au], dims[av]);
    let (su, sv) = (spacing_mm[au] as f64, spacing_mm[av] as f64);
    let radius_mm = stroke.radius_vox as f64 * su.min(sv);
    let r2 = radius_mm * radius_mm * (1.0 + RIM_SLACK);
    // Half-extent of the brush in voxels along u and v.
    let (ru, rv) = (radius_mm / su, radius_mm / sv);

    let mut coords = [0usize; 3];
    coords[axis] = stroke.slice;
    let mut diff = StrokeDiff::default();
    let mut paint = |iu: usize, iv: usize, diff: &mut StrokeDiff| {
        coords[au] = iu;
        coords[av] = iv;
        let [x, y, z] = coords;
        if let Some(index) = labels.index(x, y, z) {
            let old = labels.data()[index];
            if old != stroke.label {
                labels.data_mut()[index] = stroke.label;
                diff.changes.push(VoxelChange {
                    index,
                    old,
                    new: stroke.label,
                });
            }
        }
    };

    let pts: Vec<[f64; 2]> = stroke
        .points
        .iter()
        .map(|p| [p[0] as f64, p[1] as f64])
        .collect();
    if let [p] = pts[..] {
        // Nearest voxel of a single click, clipped to the slice.
        let (u, v) = (p[0].round(), p[1].round());
        if (0.0..nu as f64).contains(&u) && (0.0..nv as f64).contains(&v) {
            paint(u as usize, v as usize, &mut diff);
        }
    }
    let segments: Vec<([f64; 2], [f64; 2])> = match pts.len() {
        0 => Vec::new(),
        1 => vec![(pts[0], pts[0])],
        _ => pts.windows(2).map(|w| (w[0], w[1])).collect(),
    };
    for (a, b) in segments {
        let single = a == b && pts.len() == 1;
        // Candidate box: the capsule plus half a voxel for the square test.
        let Some((u0, u1)) = clip_range(a[0].min(b[0]) - ru - 0.5, a[0].max(b[0]) + ru + 0.5, nu)
        else {
            continue;
        };
        let Some((v0, v1)) = clip_range(a[1].min(b[1]) - rv - 0.5, a[1].max(b[1]) + rv + 0.5, nv)
        else {
            continue;
        };
        // Segment in mm for the distance test.
        let (am, bm) = ([a[0] * su, a[1] * sv], [b[0] * su, b[1] * sv]);
        for iv in v0..=v1 {
            for iu in u0..=u1 {
                let c = [iu as f64, iv as f64];
                let inside = dist2_point_segment([c[0] * su, c[1] * sv], am, bm) <= r2
                    || (!single
                        && segment_hits_box(
                            a,
                            b,
                            [c[0] - 0.5, c[1] - 0.5],
                            [c[0] + 0.5, c[1] + 0.5],
                        ));
                if inside {
                    paint(iu, iv, &mut diff);
                }
            }
        }
    }
    // History memory is exactly proportional to the changed voxels.
    diff.changes.shrink_to_fit();
    Ok(diff)
}

/// The voxel indices in [floor(lo), ceil(hi)] ∩ [0, n - 1], or None if empty.
fn clip_range(lo: f64, hi: f64, n: usize) -> Option<(usize, usize)> {
    let lo = lo.floor().max(0.0);
    let hi = hi.ceil().min(n as f64 - 1.0);
    (lo <= hi).then_some((lo as usize, hi as usize))
}

/// Squared distance from `p` to the segment `a`–`b`.
fn dist2_point_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len2 = d[0] * d[0] + d[1] * d[1];
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let q = [a[0] + t * d[0] - p[0], a[1] + t * d[1] - p[1]];
    q[0] * q[0] + q[1] * q[1]
}

/// Whether the segment `a`–`b` meets the closed box [lo, hi] (Liang–Barsky).
fn segment_hits_box(a: [f64; 2], b: [f64; 2], lo: [f64; 2], hi: [f64; 2]) -> bool {
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for k in 0..2 {
        let d = b[k] - a[k];
        if d == 0.0 {
            if a[k] < lo[k] || a[k] > hi[k] {
                return false;
            }
        } else {
            let (ta, tb) = ((lo[k] - a[k]) / d, (hi[k] - a[k]) / d);
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
            if t0 > t1 {
                return false;
            }
        }
    }
    true
}
