//! The procedural phantom: determinism, speed, that a 1-D transfer function
//! cannot classify it while spatial context can, and that its built-in
//! strokes paint only their own tissue.

use std::sync::OnceLock;
use std::time::{Duration, Instant};
use volpaint::paint::phantom_strokes;

use volpaint::classify::metrics::{best_interval_dice, dice};
use volpaint::paint::{material_label, Axis, Stroke, LABEL_OUT};
use volpaint::volume::phantom::{generate, Phantom, PhantomParams, Tissue};
use volpaint::volume::{Volume, VoxelData};

/// The default 128³ phantom, generated once for the tests that need it,
/// with its generation time.
fn default_phantom() -> &'static (Phantom, Duration) {
    static PHANTOM: OnceLock<(Phantom, Duration)> = OnceLock::new();
    PHANTOM.get_or_init(|| {
        let t = Instant::now();
        let p = generate(&PhantomParams::default()).expect("default phantom");
        (p, t.elapsed())
    })
}

fn small(seed: u64, rgb: bool) -> Phantom {
    generate(&PhantomParams {
        size: 64,
        seed,
        rgb,
        ..PhantomParams::default()
    })
    .expect("64³ phantom")
}

fn bytes(v: &Volume) -> &[u8] {
    match v.data() {
        VoxelData::U8(b) => b,
        other => panic!("phantom is u8, got {:?}", other.dtype()),
    }
}

fn channel(v: &Volume, c: usize) -> Vec<f32> {
    let ch = v.channels();
    bytes(v)
        .iter()
        .skip(c)
        .step_by(ch)
        .map(|&b| b as f32)
        .collect()
}

fn mean_where(values: &[f32], mask: &[bool]) -> f64 {
    let (s, n) = values
        .iter()
        .zip(mask)
        .filter(|(_, &m)| m)
        .fold((0.0f64, 0usize), |(s, n), (&v, _)| (s + v as f64, n + 1));
    s / n as f64
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let a = small(7, false);
    let b = small(7, false);
    assert_eq!(bytes(&a.volume), bytes(&b.volume));
    assert_eq!(a.truth, b.truth);
    assert_eq!(phantom_strokes(&a), phantom_strokes(&b));

    let c = small(8, false);
    let differing = bytes(&a.volume)
        .iter()
        .zip(bytes(&c.volume))
        .filter(|(x, y)| x != y)
        .count();
    // Noise alone (σ = 7) makes nearly every voxel differ; demand a majority.
    assert!(
        differing > bytes(&a.volume).len() / 2,
        "only {differing} voxels differ between seeds"
    );
    assert_ne!(phantom_strokes(&a), phantom_strokes(&c));
}

#[test]
fn default_phantom_is_fast_and_well_formed() {
    let (p, elapsed) = default_phantom();
    println!("128³ phantom generated in {:.3} s", elapsed.as_secs_f64());
    // About 1 s on two cores; 60 s allows for a heavily loaded CI machine.
    assert!(*elapsed < Duration::from_secs(60), "took {elapsed:?}");
    assert_eq!(p.volume.dims(), [128, 128, 128]);
    assert_eq!(p.volume.channels(), 1);
    assert_eq!(p.truth.len(), p.volume.voxel_count());
    let counts = p.tissue_counts();
    println!("tissue voxel counts (by label): {counts:?}");
    for t in Tissue::ALL {
        assert!(counts[t as usize] > 0, "no {t:?}");
    }
    // Brain and scalp have the same mean intensity: within 5 % of each other
    // (their textures average out; the bias field is nearly symmetric).
    let values = channel(&p.volume, 0);
    let brain = mean_where(&values, &p.truth_mask(Tissue::Brain));
    let scalp = mean_where(&values, &p.truth_mask(Tissue::Scalp));
    println!("mean brain {brain:.1}, mean scalp {scalp:.1}");
    assert!((brain - scalp).abs() < 0.05 * brain);
    // The documented tissue means, within 10 %: bias and texture average out
    // over a tissue; partial-volume rims pull thin layers towards their
    // neighbours by a few percent.
    for (tissue, documented) in [
        (Tissue::Brain, 105.0),
        (Tissue::Lesion, 160.0),
        (Tissue::Skull, 215.0),
        (Tissue::Scalp, 105.0),
        (Tissue::Background, 12.0),
    ] {
        let m = mean_where(&values, &p.truth_mask(tissue));
        println!("{tissue:?}: mean {m:.1} (documented {documented})");
        assert!(
            (m - documented).abs() <= 0.1 * documented,
            "{tissue:?} mean {m}"
        );
    }
}

#[test]
fn a_single_intensity_interval_cannot_classify_the_brain() {
    let (p, _) = default_phantom();
    let values = channel(&p.volume, 0);
    let (d, lo, hi) = best_interval_dice(&values, &p.truth_mask(Tissue::Brain));
    println!("best 1-D interval for brain: Dice {d:.3} on [{lo}, {hi}]");
    assert!(d <= 0.85, "brain is separable by intensity alone: {d}");
    let (d, lo, hi) = best_interval_dice(&values, &p.truth_mask(Tissue::Lesion));
    println!("best 1-D interval for lesion: Dice {d:.3} on [{lo}, {hi}]");
    assert!(d <= 0.85, "lesion is separable by intensity alone: {d}");
}

#[test]
fn spatial_context_does_classify_the_brain() {
    // The information is there: flood-filling from the centre through
    // everything darker than bone stops at the closed skull, and the brain's
    // intensity interval inside that region recovers the brain.
    let (p, _) = default_phantom();
    let [nx, ny, nz] = p.volume.dims();
    let values = channel(&p.volume, 0);
    let below_bone: Vec<bool> = values.iter().map(|&v| v < 170.0).collect();
    let mut inside = vec![false; values.len()];
    let start = p.volume.index(nx / 2, ny / 2, nz / 2);
    assert!(below_bone[start]);
    let mut stack = vec![start];
    inside[start] = true;
    while let Some(i) = stack.pop() {
        let (x, y, z) = (i % nx, (i / nx) % ny, i / (nx * ny));
        let mut visit = |j: usize| {
            if below_bone[j] && !inside[j] {
                inside[j] = true;
                stack.push(j);
            }
        };
        if x > 0 {
            visit(i - 1);
        }
        if x + 1 < nx {
            visit(i + 1);
        }
        if y > 0 {
            visit(i - nx);
        }
        if y + 1 < ny {
            visit(i + nx);
        }
        if z > 0 {
            visit(i - nx * ny);
        }
        if z + 1 < nz {
            visit(i + nx * ny);
        }
    }
    let brain = p.truth_mask(Tissue::Brain);
    let (_, lo, hi) = best_interval_dice(&values, &brain);
    let pred: Vec<bool> = values
        .iter()
        .zip(&inside)
        .map(|(&v, &ins)| ins && lo <= v && v <= hi)
        .collect();
    let d = dice(&pred, &brain);
    println!("flood fill ∧ interval: brain Dice {d:.3}");
    // Loses only partial-volume rim voxels and texture tails: ≥ 0.9.
    assert!(d >= 0.9, "spatial context should separate brain: {d}");
}

#[test]
fn lesion_is_small_and_inside_the_brain() {
    let (p, _) = default_phantom();
    let counts = p.tissue_counts();
    let (lesion, brain) = (
        counts[Tissue::Lesion as usize],
        counts[Tissue::Brain as usize],
    );
    println!("lesion {lesion} voxels, brain {brain}");
    // Radius ≈ 6 voxels → ~900 voxels; a few hundred to 2 % of the brain.
    assert!(lesion > 200 && lesion * 50 < brain, "lesion {lesion}");
    let [nx, ny, _] = p.volume.dims();
    for (i, &t) in p.truth.iter().enumerate() {
        if t == Tissue::Lesion.label() {
            for j in [i - 1, i + 1, i - nx, i + nx, i - nx * ny, i + nx * ny] {
                let n = p.truth[j];
                assert!(
                    n == Tissue::Lesion.label() || n == Tissue::Brain.label(),
                    "lesion voxel {i} touches tissue {n}"
                );
            }
        }
    }
}

/// A private brush (the paint module is independent): every voxel whose
/// centre lies within (radius + 0.5) × the smaller in-plane spacing, in mm,
/// of a point sampled every 0.1 voxel along the polyline. The extra half
/// voxel makes it at least as generous as any reasonable disk convention.
fn rasterise(stroke: &Stroke, dims: [usize; 3], spacing_mm: [f32; 3]) -> Vec<usize> {
    let (ua, va) = match stroke.axis {
        Axis::Z => (0, 1),
        Axis::Y => (0, 2),
        Axis::X => (1, 2),
    };
    let (su, sv) = (spacing_mm[ua], spacing_mm[va]);
    let reach_mm = (stroke.radius_vox + 0.5) * su.min(sv);
    let mut samples = vec![stroke.points[0]];
    for w in stroke.points.windows(2) {
        let (a, b) = (w[0], w[1]);
        let n = ((b[0] - a[0]).hypot(b[1] - a[1]) / 0.1).ceil().max(1.0) as usize;
        samples.extend((1..=n).map(|i| {
            let t = i as f32 / n as f32;
            [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
        }));
    }
    let mut painted = Vec::new();
    for u in 0..dims[ua] {
        for v in 0..dims[va] {
            let hit = samples.iter().any(|s| {
                let (du, dv) = ((u as f32 - s[0]) * su, (v as f32 - s[1]) * sv);
                du * du + dv * dv <= reach_mm * reach_mm
            });
            if hit {
                let mut c = [0usize; 3];
                c[ua] = u;
                c[va] = v;
                c[3 - ua - va] = stroke.slice;
                painted.push((c[2] * dims[1] + c[1]) * dims[0] + c[0]);
            }
        }
    }
    painted
}

fn check_strokes(p: &Phantom) -> [usize; 5] {
    let dims = p.volume.dims();
    let spacing = p.volume.spacing_mm();
    let mut painted_per_tissue = [0usize; 5];
    for s in &phantom_strokes(p) {
        let axis_index = match s.axis {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        };
        assert_eq!(s.slice, dims[axis_index] / 2, "stroke off the mid slice");
        assert!(
            (1.0..=3.0).contains(&s.radius_vox),
            "radius {}",
            s.radius_vox
        );
        assert!(!s.points.is_empty());
        let painted = rasterise(s, dims, spacing);
        assert!(!painted.is_empty());
        let t0 = p.truth[painted[0]];
        for &i in &painted {
            assert_eq!(
                p.truth[i], t0,
                "stroke {s:?} crosses a boundary at voxel {i}"
            );
        }
        let expected_label = match t0 {
            1 => material_label(1),
            2 => material_label(2),
            _ => LABEL_OUT,
        };
        assert_eq!(s.label, expected_label, "stroke on tissue {t0}");
        painted_per_tissue[t0 as usize] += painted.len();
    }
    painted_per_tissue
}

#[test]
fn strokes_paint_only_their_own_tissue() {
    let (p, _) = default_phantom();
    let painted = check_strokes(p);
    let strokes = phantom_strokes(p);
    println!(
        "{} strokes; painted voxels by tissue {painted:?}",
        strokes.len()
    );
    assert!(strokes.len() >= 30, "only {} strokes", strokes.len());
    for t in Tissue::ALL {
        assert!(painted[t as usize] > 0, "no stroke on {t:?}");
    }
    for axis in [Axis::X, Axis::Y, Axis::Z] {
        assert!(strokes.iter().any(|s| s.axis == axis && s.label == 2));
    }
    // Smaller and anisotropic grids keep the guarantee (the lesion may be
    // too small for a stroke there, the rest must be painted).
    for spacing_mm in [[1.0, 1.0, 1.0], [1.0, 1.0, 1.5]] {
        let q = generate(&PhantomParams {
            size: 64,
            spacing_mm,
            ..PhantomParams::default()
        })
        .expect("64³ phantom");
        let painted = check_strokes(&q);
        for t in [
            Tissue::Brain,
            Tissue::Scalp,
            Tissue::Skull,
            Tissue::Background,
        ] {
            assert!(
                painted[t as usize] > 0,
                "no stroke on {t:?} at {spacing_mm:?}"
            );
        }
    }
}

#[test]
fn anisotropic_grid_keeps_the_anatomy_in_mm() {
    let iso = small(3, false);
    let aniso = generate(&PhantomParams {
        size: 64,
        seed: 3,
        spacing_mm: [1.0, 1.0, 1.5],
        rgb: false,
    })
    .expect("anisotropic phantom");
    assert_eq!(aniso.volume.dims(), [64, 64, 43]);
    assert_eq!(aniso.volume.spacing_mm(), [1.0, 1.0, 1.5]);
    // Brain volume in mm³ agrees within 5 % (sampling of a 40-mm-wide
    // ellipsoid on 1.5 mm slices changes the count by a few percent at most).
    let mm3 = |p: &Phantom| {
        let s = p.volume.spacing_mm();
        p.tissue_counts()[Tissue::Brain as usize] as f64 * (s[0] * s[1] * s[2]) as f64
    };
    let (a, b) = (mm3(&iso), mm3(&aniso));
    assert!((a - b).abs() < 0.05 * a, "brain {a} mm³ vs {b} mm³");
}

#[test]
fn rgb_variant_is_sane() {
    let grey = small(11, false);
    let rgb = small(11, true);
    assert_eq!(rgb.volume.channels(), 3);
    assert_eq!(bytes(&rgb.volume).len(), 3 * rgb.volume.voxel_count());
    assert_eq!(rgb.truth, grey.truth, "same anatomy as the scalar phantom");
    let brain = rgb.truth_mask(Tissue::Brain);
    let scalp = rgb.truth_mask(Tissue::Scalp);
    let mut colour_gap = 0.0f64;
    for c in 0..3 {
        let values = channel(&rgb.volume, c);
        let (d, lo, hi) = best_interval_dice(&values, &brain);
        let (mb, ms) = (mean_where(&values, &brain), mean_where(&values, &scalp));
        println!("channel {c}: brain mean {mb:.1}, scalp {ms:.1}, best interval Dice {d:.3} [{lo}, {hi}]");
        // No single channel separates the brain.
        assert!(d <= 0.85, "channel {c} separates brain: {d}");
        colour_gap += (mb - ms).powi(2);
    }
    // ...but brain and scalp differ in colour (means defined 25 units apart
    // in green and blue; ≥ 15 allows for texture and bias).
    assert!(colour_gap.sqrt() > 15.0, "colour gap {}", colour_gap.sqrt());
    check_strokes(&rgb);
}
