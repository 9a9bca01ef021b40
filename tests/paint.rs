//! Paint: brush geometry, axes, clipping, eraser, undo/redo, training samples.

use std::collections::VecDeque;
use std::f64::consts::{FRAC_1_SQRT_2, PI};

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use volpaint::features::{FeatureSpec, Inputs};
use volpaint::paint::{
    gather_sample_indices, gather_samples, paint_stroke, Axis, LabelVolume, PaintError,
    PaintSession, Stroke, LABEL_OUT,
};
use volpaint::volume::Volume;

fn stroke(axis: Axis, slice: usize, points: &[[f32; 2]], radius_vox: f32, label: u8) -> Stroke {
    Stroke {
        axis,
        slice,
        points: points.to_vec(),
        radius_vox,
        label,
    }
}

/// Painted voxels of a Z slice as (x, y).
fn painted_xy(labels: &LabelVolume, z: usize, label: u8) -> Vec<(usize, usize)> {
    let [nx, ny, _] = labels.dims();
    let mut out = Vec::new();
    for y in 0..ny {
        for x in 0..nx {
            if labels.get(x, y, z) == Some(label) {
                out.push((x, y));
            }
        }
    }
    out
}

#[test]
fn disk_area_is_pi_r_squared() {
    let mut rng = Pcg64Mcg::seed_from_u64(1);
    for _ in 0..40 {
        let r: f64 = rng.random_range(FRAC_1_SQRT_2..20.0);
        let c = [
            rng.random_range(25.0f32..39.0),
            rng.random_range(25.0f32..39.0),
        ];
        let mut labels = LabelVolume::new([64, 64, 3]).unwrap();
        let s = stroke(Axis::Z, 1, &[c], r as f32, 2);
        let diff = paint_stroke(&mut labels, &s, [1.0; 3]).unwrap();
        let n = labels.count(2) as f64;
        assert_eq!(diff.len() as f64, n);
        // Lattice points within r: their unit squares lie inside the disk of
        // radius r + √2/2 and cover the disk of radius r − √2/2.
        let (lo, hi) = (
            PI * (r - FRAC_1_SQRT_2).powi(2),
            PI * (r + FRAC_1_SQRT_2).powi(2),
        );
        assert!(
            lo <= n && n <= hi,
            "r {r}: {n} voxels, expected [{lo}, {hi}]"
        );
        // Nothing outside the slice.
        assert_eq!(labels.count(0), 64 * 64 * 3 - n as usize);
    }
}

#[test]
fn radius_zero_paints_the_nearest_voxel() {
    let mut labels = LabelVolume::new([10, 10, 10]).unwrap();
    for p in [[3.0, 4.0], [3.4, 4.49], [2.6, 3.51]] {
        let diff = paint_stroke(&mut labels, &stroke(Axis::Z, 5, &[p], 0.0, 2), [1.0; 3]).unwrap();
        assert!(diff.len() <= 1);
        assert_eq!(labels.count(2), 1, "{p:?}");
        assert_eq!(labels.get(3, 4, 5), Some(2));
    }
}

#[test]
fn anisotropic_spacing_gives_an_ellipse_in_voxels() {
    // In-plane spacing 0.5 mm (x) and 2 mm (y): radius 8 in units of the
    // smaller spacing is 4 mm, i.e. 8 voxels along x and 2 along y.
    let mut labels = LabelVolume::new([40, 40, 1]).unwrap();
    let s = stroke(Axis::Z, 0, &[[20.0, 20.0]], 8.0, 3);
    paint_stroke(&mut labels, &s, [0.5, 2.0, 7.0]).unwrap();
    let px = painted_xy(&labels, 0, 3);
    let (xmin, xmax) = (px.iter().map(|p| p.0).min(), px.iter().map(|p| p.0).max());
    let (ymin, ymax) = (px.iter().map(|p| p.1).min(), px.iter().map(|p| p.1).max());
    assert_eq!(
        (xmin, xmax, ymin, ymax),
        (Some(12), Some(28), Some(18), Some(22))
    );
    // Area in mm² against π r² with the cell's half-diagonal as slack.
    let area_mm2 = px.len() as f64 * 0.5 * 2.0;
    let h = (0.25f64.powi(2) + 1.0f64.powi(2)).sqrt();
    assert!(PI * (4.0 - h).powi(2) <= area_mm2 && area_mm2 <= PI * (4.0 + h).powi(2));
    // Every painted voxel is within 4 mm of the centre, measured in mm.
    for &(x, y) in &px {
        let d = (((x as f64 - 20.0) * 0.5).powi(2) + ((y as f64 - 20.0) * 2.0).powi(2)).sqrt();
        assert!(d <= 4.0 + 1e-9);
    }
}

#[test]
fn strokes_on_each_axis_land_on_the_right_voxels() {
    let dims = [5, 6, 7];
    for (axis, slice, want) in [
        (Axis::X, 3, [3, 1, 2]),
        (Axis::Y, 4, [1, 4, 2]),
        (Axis::Z, 6, [1, 2, 6]),
    ] {
        let mut labels = LabelVolume::new(dims).unwrap();
        paint_stroke(
            &mut labels,
            &stroke(axis, slice, &[[1.0, 2.0]], 0.0, 9),
            [1.0; 3],
        )
        .unwrap();
        assert_eq!(labels.count(9), 1, "{axis:?}");
        assert_eq!(labels.get(want[0], want[1], want[2]), Some(9), "{axis:?}");
    }
    // In-plane spacing comes from the slice's axes: an X slice of a volume
    // with spacing (9, 1, 4) has (u, v) = (y, z) spacing (1, 4).
    let mut labels = LabelVolume::new([3, 30, 30]).unwrap();
    paint_stroke(
        &mut labels,
        &stroke(Axis::X, 1, &[[15.0, 15.0]], 8.0, 2),
        [9.0, 1.0, 4.0],
    )
    .unwrap();
    let mut extent = [usize::MAX, 0, usize::MAX, 0];
    for z in 0..30 {
        for y in 0..30 {
            if labels.get(1, y, z) == Some(2) {
                extent = [
                    extent[0].min(y),
                    extent[1].max(y),
                    extent[2].min(z),
                    extent[3].max(z),
                ];
            }
        }
    }
    assert_eq!(extent, [7, 23, 13, 17]);
    assert_eq!(labels.count(2), painted_count_on_x_slice(&labels, 1));
}

fn painted_count_on_x_slice(labels: &LabelVolume, x: usize) -> usize {
    let [_, ny, nz] = labels.dims();
    (0..nz)
        .flat_map(|z| (0..ny).map(move |y| (y, z)))
        .filter(|&(y, z)| labels.get(x, y, z).is_some_and(|l| l != 0))
        .count()
}

#[test]
fn strokes_are_clipped_to_the_volume() {
    let mut labels = LabelVolume::new([20, 20, 2]).unwrap();
    paint_stroke(
        &mut labels,
        &stroke(Axis::Z, 0, &[[0.0, 0.0]], 5.0, 2),
        [1.0; 3],
    )
    .unwrap();
    // Quarter disk: lattice points i, j ≥ 0 with i² + j² ≤ 25.
    let want = (0..20)
        .flat_map(|i| (0..20).map(move |j| (i, j)))
        .filter(|&(i, j)| i * i + j * j <= 25)
        .count();
    assert_eq!(labels.count(2), want);
    assert_eq!(painted_xy(&labels, 1, 2).len(), 0, "other slice untouched");

    // Far outside, huge and mixed coordinates: nothing painted, no panic.
    for pts in [
        vec![[-1000.0, -1000.0]],
        vec![[1e30, -1e30], [3e38, 3e38]],
        vec![[-50.0, 100.0], [-50.0, -100.0]],
    ] {
        let d = paint_stroke(&mut labels, &stroke(Axis::Z, 1, &pts, 2.0, 3), [1.0; 3]).unwrap();
        assert!(d.is_empty(), "{pts:?}");
    }
    // A line through the whole slice paints exactly one row.
    let d = paint_stroke(
        &mut labels,
        &stroke(Axis::Z, 1, &[[-100.0, 5.0], [100.0, 5.0]], 0.0, 4),
        [1.0; 3],
    )
    .unwrap();
    assert_eq!(d.len(), 20);
    assert!(painted_xy(&labels, 1, 4).iter().all(|&(_, y)| y == 5));
}

#[test]
fn fast_drags_leave_no_gaps() {
    // A thin stroke with two far-apart points is a connected line.
    let mut labels = LabelVolume::new([64, 64, 1]).unwrap();
    paint_stroke(
        &mut labels,
        &stroke(Axis::Z, 0, &[[2.0, 3.0], [55.0, 41.0]], 0.0, 2),
        [1.0; 3],
    )
    .unwrap();
    let painted = painted_xy(&labels, 0, 2);
    let is_painted = |x: i64, y: i64| painted.contains(&(x as usize, y as usize));
    // Breadth-first search over 4-neighbours from one end reaches the other.
    let mut seen = vec![(2i64, 3i64)];
    let mut queue = VecDeque::from([(2i64, 3i64)]);
    while let Some((x, y)) = queue.pop_front() {
        for (dx, dy) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
            let q = (x + dx, y + dy);
            if is_painted(q.0, q.1) && !seen.contains(&q) {
                seen.push(q);
                queue.push_back(q);
            }
        }
    }
    assert!(seen.contains(&(55, 41)), "line is not connected");
    assert_eq!(seen.len(), painted.len(), "no stray voxels");
    // Thin lines stay thin: at most 2 voxels per column for slope < 1.
    for x in 2..=55 {
        let n = painted.iter().filter(|p| p.0 == x).count();
        assert!((1..=2).contains(&n), "column {x}: {n}");
    }

    // A thick drag covers every voxel within the radius of the segment.
    let mut labels = LabelVolume::new([64, 64, 1]).unwrap();
    let (a, b, r) = ([5.0f64, 50.0], [60.0f64, 8.0], 3.0f64);
    paint_stroke(
        &mut labels,
        &stroke(Axis::Z, 0, &[[5.0, 50.0], [60.0, 8.0]], r as f32, 2),
        [1.0; 3],
    )
    .unwrap();
    for y in 0..64 {
        for x in 0..64 {
            let p = [x as f64, y as f64];
            let d = [b[0] - a[0], b[1] - a[1]];
            let t = (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / (d[0] * d[0] + d[1] * d[1]))
                .clamp(0.0, 1.0);
            let dist = ((a[0] + t * d[0] - p[0]).powi(2) + (a[1] + t * d[1] - p[1]).powi(2)).sqrt();
            let painted = labels.get(x, y, 0) == Some(2);
            // Inside the capsule → painted; painted → inside the capsule or
            // on the line's own voxel squares (within r + √2/2 of it).
            if dist <= r - 1e-9 {
                assert!(painted, "gap at ({x},{y}), distance {dist}");
            }
            if painted {
                assert!(
                    dist <= r + FRAC_1_SQRT_2,
                    "stray ({x},{y}), distance {dist}"
                );
            }
        }
    }
}

#[test]
fn eraser_removes_paint() {
    let mut labels = LabelVolume::new([30, 30, 1]).unwrap();
    paint_stroke(
        &mut labels,
        &stroke(Axis::Z, 0, &[[15.0, 15.0]], 8.0, 2),
        [1.0; 3],
    )
    .unwrap();
    let big = labels.count(2);
    let mut probe = LabelVolume::new([30, 30, 1]).unwrap();
    paint_stroke(
        &mut probe,
        &stroke(Axis::Z, 0, &[[15.0, 15.0]], 3.0, 2),
        [1.0; 3],
    )
    .unwrap();
    let small = probe.count(2);
    let d = paint_stroke(
        &mut labels,
        &stroke(Axis::Z, 0, &[[15.0, 15.0]], 3.0, 0),
        [1.0; 3],
    )
    .unwrap();
    assert_eq!(d.len(), small);
    assert!(d.changes.iter().all(|c| c.old == 2 && c.new == 0));
    assert_eq!(labels.count(2), big - small);
    assert_eq!(labels.get(15, 15, 0), Some(0));
    assert_eq!(labels.get(15, 22, 0), Some(2));
}

#[test]
fn undo_redo_restore_exact_bytes_over_random_strokes() {
    let dims = [17, 13, 11];
    let spacing = [0.8f32, 1.0, 2.5];
    let mut labels = LabelVolume::new(dims).unwrap();
    labels.set(3, 3, 3, 7).unwrap(); // pre-existing paint
    let mut session = PaintSession::new(labels.clone(), spacing).unwrap();
    // Reference model: every state, and the index of the current one.
    let mut states = vec![labels.data().to_vec()];
    let mut cursor = 0usize;
    let mut total_changes: Vec<usize> = vec![0];
    let mut rng = Pcg64Mcg::seed_from_u64(99);
    for _ in 0..400 {
        match rng.random_range(0..10) {
            0..=5 => {
                let axis = [Axis::X, Axis::Y, Axis::Z][rng.random_range(0..3)];
                let slice = rng.random_range(0..dims[axis.index()]);
                let points: Vec<[f32; 2]> = (0..rng.random_range(1..5))
                    .map(|_| [rng.random_range(-3.0..20.0), rng.random_range(-3.0..16.0)])
                    .collect();
                let s = Stroke {
                    axis,
                    slice,
                    points,
                    radius_vox: rng.random_range(0.0..5.0),
                    label: rng.random_range(0..4),
                };
                let before = session.labels().data().to_vec();
                let changed = session.apply(&s).unwrap().len();
                let after = session.labels().data().to_vec();
                assert_eq!(
                    changed,
                    before.iter().zip(&after).filter(|(a, b)| a != b).count()
                );
                if changed > 0 {
                    states.truncate(cursor + 1);
                    total_changes.truncate(cursor + 1);
                    states.push(after);
                    total_changes.push(changed);
                    cursor += 1;
                    assert!(!session.can_redo(), "a new stroke clears redo");
                }
            }
            6..=7 => {
                let undone = session.undo();
                assert_eq!(undone.is_some(), cursor > 0);
                cursor = cursor.saturating_sub(1);
            }
            _ => {
                let redone = session.redo();
                assert_eq!(redone.is_some(), cursor + 1 < states.len());
                if cursor + 1 < states.len() {
                    cursor += 1;
                }
            }
        }
        assert_eq!(session.labels().data(), &states[cursor][..]);
        // History memory: 16 bytes per changed voxel of every kept stroke.
        let kept: usize = total_changes.iter().sum();
        assert_eq!(session.history_bytes(), kept * 16);
    }
    while session.undo().is_some() {}
    assert_eq!(session.labels(), &labels, "undo all restores the start");
    while session.redo().is_some() {}
    assert_eq!(session.labels().data(), &states.last().unwrap()[..]);
}

#[test]
fn bad_strokes_and_grids_are_clear_errors() {
    let mut labels = LabelVolume::new([4, 4, 4]).unwrap();
    let cases = [
        stroke(Axis::Y, 4, &[[1.0, 1.0]], 1.0, 2),
        stroke(Axis::Z, 0, &[[f32::NAN, 1.0]], 1.0, 2),
        stroke(Axis::Z, 0, &[[1.0, 1.0]], -1.0, 2),
        stroke(Axis::Z, 0, &[[1.0, 1.0]], f32::INFINITY, 2),
    ];
    for s in &cases {
        let e = paint_stroke(&mut labels, s, [1.0; 3]).unwrap_err();
        assert!(
            matches!(
                e,
                PaintError::SliceOutOfRange { .. } | PaintError::BadStroke(_)
            ),
            "{e}"
        );
    }
    assert!(matches!(
        paint_stroke(
            &mut labels,
            &stroke(Axis::Z, 0, &[[1.0, 1.0]], 1.0, 2),
            [1.0, 0.0, 1.0]
        ),
        Err(PaintError::BadSpacing(_))
    ));
    assert_eq!(labels.count(0), 64, "failed strokes change nothing");
    assert!(
        paint_stroke(&mut labels, &stroke(Axis::Z, 0, &[], 1.0, 2), [1.0; 3])
            .unwrap()
            .is_empty()
    );

    assert!(LabelVolume::new([0, 4, 4]).is_err());
    assert!(LabelVolume::new([usize::MAX, 2, 2]).is_err());
    assert!(LabelVolume::from_data([2, 2, 2], vec![0; 7]).is_err());
    assert!(matches!(
        labels.set(4, 0, 0, 1),
        Err(PaintError::OutOfBounds { .. })
    ));
    assert_eq!(labels.get(0, 4, 0), None);
    let vol = Volume::from_f32([4, 4, 5], [1.0; 3], vec![0.0; 80]).unwrap();
    let e = labels.check_grid(&vol).unwrap_err();
    assert!(
        e.to_string().contains("[4, 4, 4]") && e.to_string().contains("[4, 4, 5]"),
        "{e}"
    );
}

fn sample_volume() -> (Volume, FeatureSpec) {
    let values: Vec<f32> = (0..8 * 8 * 4).map(|i| (i as f32 * 0.37).sin()).collect();
    let vol = Volume::from_f32([8, 8, 4], [1.0, 1.0, 2.0], values).unwrap();
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    (vol, spec)
}

#[test]
fn gather_samples_labels_in_out_and_other_materials() {
    let (vol, spec) = sample_volume();
    let mut rng = Pcg64Mcg::seed_from_u64(5);
    let data = (0..vol.voxel_count())
        .map(|_| [0, 0, LABEL_OUT, 2, 3, 4][rng.random_range(0..6)])
        .collect();
    let labels = LabelVolume::from_data(vol.dims(), data).unwrap();
    for material in 1..=3u8 {
        let set = gather_samples(&labels, &vol, &spec, material, None).unwrap();
        let data = labels.data();
        let painted: Vec<usize> = (0..data.len()).filter(|&i| data[i] != 0).collect();
        assert_eq!(set.len(), painted.len());
        assert_eq!(set.n_features, 11);
        let x = spec.extract_samples(&vol, &painted).unwrap();
        assert_eq!(set.x, x, "rows in voxel order");
        for (k, &i) in painted.iter().enumerate() {
            assert_eq!(
                set.y[k] == 1,
                data[i] == material + 1,
                "voxel {i} label {}",
                data[i]
            );
        }
        assert_eq!(set.count_in(), labels.count(material + 1));
    }
    assert!(matches!(
        gather_sample_indices(&labels, 0, None),
        Err(PaintError::BadMaterial(0))
    ));
    assert!(matches!(
        gather_sample_indices(&labels, 255, None),
        Err(PaintError::BadMaterial(255))
    ));
    let other = LabelVolume::new([8, 8, 3]).unwrap();
    assert!(matches!(
        gather_samples(&other, &vol, &spec, 1, None),
        Err(PaintError::GridMismatch { .. })
    ));
}

#[test]
fn subsampling_is_deterministic_and_balanced() {
    let dims = [40, 40, 10];
    let mut rng = Pcg64Mcg::seed_from_u64(8);
    let data = (0..16_000)
        .map(|_| match rng.random_range(0..100) {
            0..=9 => 2,   // in: ~1600
            10..=29 => 1, // out: ~3200
            30..=34 => 5, // other material: out, ~800
            _ => 0,
        })
        .collect();
    let labels = LabelVolume::from_data(dims, data).unwrap();
    let all = gather_sample_indices(&labels, 1, None).unwrap();
    let (n_in, n_out) = (all.inside.len(), all.outside.len());
    assert!(n_in > 500 && n_out > 500);

    let a = gather_sample_indices(&labels, 1, Some(501)).unwrap();
    let b = gather_sample_indices(&labels, 1, Some(501)).unwrap();
    assert_eq!(a, b, "deterministic");
    assert_eq!((a.inside.len(), a.outside.len()), (250, 251));
    for (sub, full) in [(&a.inside, &all.inside), (&a.outside, &all.outside)] {
        assert!(
            sub.windows(2).all(|w| w[0] < w[1]),
            "ascending, no duplicates"
        );
        assert!(sub.iter().all(|i| full.binary_search(i).is_ok()), "subset");
        // Spread over the whole volume, not the first voxels: the largest
        // pick lies in the last tenth of the class (chance of failure for a
        // uniform pick of 250 is (0.9)^250 ≈ 4e-12).
        assert!(*sub.last().unwrap() >= full[full.len() * 9 / 10]);
    }
    // A small class keeps everything; the other fills the budget.
    let c = gather_sample_indices(&labels, 1, Some(n_in * 2 + 100)).unwrap();
    assert_eq!(c.inside.len(), n_in);
    assert_eq!(c.outside.len(), n_in + 100);
    // A budget above the total keeps all.
    assert_eq!(
        gather_sample_indices(&labels, 1, Some(n_in + n_out)).unwrap(),
        all
    );
}
