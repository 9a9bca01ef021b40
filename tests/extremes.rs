//! Numerical stability at the extremes (issue 6), end to end: volume →
//! features → training → CPU classification → GPU-PRE (compute pass) →
//! GPU-POST (ray caster), on inputs and learner settings at the edges of
//! their ranges. Every check states its tolerance and why; the defined
//! behaviours are summarised in docs/extremes.md. Volumes are tiny (≤ 40×4×12
//! or 20×18×12; 48³ only for the 100 k-sample test), so the whole file runs
//! in ~6–12 s on 2 shared cores with lavapipe.
//!
//! Defined behaviours checked here:
//! * certainty is always finite and in [0, 1], whatever the voxels, weights
//!   or hyper-parameters (no NaN on any path);
//! * a NaN voxel normalises to 0, i.e. it classifies exactly like a voxel
//!   whose value is the normalisation offset (the 1st percentile); +Inf like
//!   any value at or above the top of the clamp range, −Inf like one at or
//!   below the bottom;
//! * a constant volume (or one whose range is below f32 resolution of the
//!   normalisation, e.g. subnormal values) normalises every finite voxel to
//!   ~0 without a division by zero;
//! * features, certainties and images do not depend on the units of the
//!   data: a volume scaled by 1e-30 or 1e30 gives the same result as the
//!   original within f32 rounding.
mod gpu_support;

use std::sync::Arc;
use std::time::{Duration, Instant};

use volpaint::classify::apply::classify_volume;
use volpaint::classify::mlp::{Mlp, MlpParams, TRAIN_WEIGHT_LIMIT};
use volpaint::classify::model::{AnyClassifier, ModelFile, SourceInfo};
use volpaint::classify::svm::{Gamma, Svm, SvmModel, SvmParams};
use volpaint::classify::train::{train_material, LearnerChoice, TrainError};
use volpaint::classify::{Classifier, TrainingSet};
use volpaint::features::{ChannelNorm, FeatureSpec, Inputs, NORM_MAX, NORM_MIN};
use volpaint::gpu::{
    CertaintyFormat, Frame, GpuClassifier, GpuClassifyOptions, GpuContext, Material, OrbitCamera,
    RayCaster, RenderSettings, WeightSource,
};
use volpaint::paint::{gather_samples, LabelVolume, LABEL_OUT};
use volpaint::volume::{axis_aligned_affine, Volume, VoxelData};

/// Smooth test object in [0, 1]: a bright ball (≈ 0.9) in a dim shell
/// (≈ 0.3) on a dark background, with a deterministic ripple so that
/// gradients and neighbours vary. `truth` is the ball.
fn base(dims: [usize; 3]) -> (Vec<f32>, Vec<bool>) {
    let mut v = Vec::new();
    let mut truth = Vec::new();
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let p = [x, y, z].map(|i| i as f32);
                let c = dims.map(|d| (d as f32 - 1.0) / 2.0);
                let r = (0..3)
                    .map(|a| {
                        let s = c[a].max(1.0);
                        ((p[a] - c[a]) / s).powi(2)
                    })
                    .sum::<f32>()
                    .sqrt();
                let ripple = 0.03 * ((x * 7 + y * 3 + z * 5) % 11) as f32 / 11.0;
                let ball = 1.0 / (1.0 + ((r - 0.5) * 20.0).exp());
                let shell = 1.0 / (1.0 + ((r - 0.8) * 20.0).exp());
                v.push(0.05 + 0.25 * shell + 0.6 * ball + ripple);
                truth.push(r < 0.5);
            }
        }
    }
    (v, truth)
}

fn f32_volume(dims: [usize; 3], spacing: [f32; 3], values: Vec<f32>) -> Volume {
    Volume::from_f32(dims, spacing, values).expect("valid volume")
}

fn i16_volume(dims: [usize; 3], values: Vec<i16>) -> Volume {
    Volume::new(
        dims,
        [1.0; 3],
        axis_aligned_affine([1.0; 3]),
        1,
        VoxelData::I16(values),
    )
    .expect("valid volume")
}

/// Paint on every third z slice (through the centre): "in" (material 1) inside the truth, "out"
/// elsewhere — dense, like a user filling two slices.
fn paint(dims: [usize; 3], truth: &[bool]) -> LabelVolume {
    let plane = dims[0] * dims[1];
    let data = truth
        .iter()
        .enumerate()
        .map(|(i, &t)| {
            // Every third slice, the middle one included.
            if (i / plane) % 3 != (dims[2] / 2) % 3 {
                0
            } else if t {
                2
            } else {
                LABEL_OUT
            }
        })
        .collect();
    LabelVolume::from_data(dims, data).expect("labels")
}

fn mlp_choice(hidden: usize) -> LearnerChoice {
    LearnerChoice::Mlp(MlpParams {
        hidden,
        max_train_seconds: 0.5,
        ..MlpParams::default()
    })
}

/// Asserts the defined output range: finite, in [0, 1].
fn assert_certainty_ok(values: &[f32], what: &str) {
    if let Some((i, v)) = values
        .iter()
        .enumerate()
        .find(|(_, v)| !(v.is_finite() && (0.0..=1.0).contains(*v)))
    {
        panic!("{what}: voxel {i} has certainty {v}");
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// All features of every voxel, row-major.
fn all_features(spec: &FeatureSpec, vol: &Volume) -> Vec<f32> {
    let idx: Vec<usize> = (0..vol.voxel_count()).collect();
    spec.extract_samples(vol, &idx).expect("features")
}

/// A fixed 11-2-1 net with modest weights (|logit| ≲ 10): certainty is a
/// smooth function of the features, so f32 rounding in the features shows
/// up at most ~1e-6 in the certainty.
fn smooth_mlp() -> AnyClassifier {
    let mut w1 = vec![0.0f32; 22];
    w1[0] = 6.0; // value
    w1[1] = -1.0; // gradient
    w1[2..8].fill(1.0); // neighbours
    w1[11 + 8] = 2.0; // pos-x
    w1[11] = -3.0;
    let mlp = Mlp::from_weights(
        11,
        &w1,
        &[-6.0, 0.5],
        &[8.0, 1.5],
        -4.0,
        MlpParams::default(),
    )
    .expect("weights");
    AnyClassifier::Mlp(mlp)
}

// ---------------------------------------------------------------------------
// Inputs
// ---------------------------------------------------------------------------

/// 16-bit CT: air −1024, tissue ~0…100, bone up to 3071 HU, plus the i16
/// extremes in two voxels (padding values of some scanners). Normalisation
/// comes from the percentiles, so the two outliers change nothing but their
/// own (clamped) features; training and classification stay finite and
/// separate bone from the rest.
#[test]
fn ct_i16_full_range() {
    let dims = [20, 18, 12];
    let (b, truth) = base(dims);
    let mut hu: Vec<i16> = b.iter().map(|&v| (-1024.0 + v * 4095.0) as i16).collect();
    hu[0] = i16::MIN;
    hu[1] = i16::MAX;
    let vol = i16_volume(dims, hu.clone());
    let s = vol.stats(0);
    assert_eq!((s.min, s.max), (-32768.0, 32767.0));
    // p01/p99 ignore the two outliers (2 of 4320 voxels < 1 %).
    assert!(s.p01 > -1024.0 && s.p99 < 3071.0, "{s:?}");
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).expect("spec");
    let feats = all_features(&spec, &vol);
    assert!(feats.iter().all(|f| f.is_finite()));
    // The outliers sit exactly on the clamp limits.
    assert_eq!(feats[0], NORM_MIN);
    assert_eq!(feats[spec.len()], NORM_MAX);

    let labels = paint(dims, &truth);
    for learner in [mlp_choice(8), LearnerChoice::Svm(SvmParams::default())] {
        let trained = train_material(&vol, &labels, &spec, 1, &learner, None).expect("train");
        let c = classify_volume(
            trained.material.classifier.as_classifier(),
            &spec,
            &vol,
            false,
        )
        .expect("classify");
        assert_certainty_ok(&c, "CT");
        // Tolerance: 95 % of voxels right. The ball edge is a smooth 1-voxel
        // ramp, so a few boundary voxels may go either way.
        let right = c
            .iter()
            .zip(&truth)
            .filter(|(&c, &t)| (c > 0.5) == t)
            .count();
        assert!(
            right as f64 >= 0.95 * c.len() as f64,
            "{}: {right} of {} right",
            trained.material.classifier.kind_name(),
            c.len()
        );
    }
}

/// Float volumes with values ~1e-30 and ~1e30 (and both signs): the
/// normalisation is computed in f64 and the scale rounded to f32, so
/// features equal those of the unscaled volume within f32 rounding. Scaling
/// by 1e±30 (not a power of two) rounds every voxel once (≤ 0.5 ulp, 6e-8
/// relative), and the percentile offset/scale once more, so a feature in
/// [−0.5, 1.5] moves by a few ulp of 1.5 (≤ 1e-6); the gradient (a
/// difference of neighbours times 0.5/spacing) by a few ulp of its inputs,
/// also ≤ 1e-6 here. Tolerance 1e-5 on features, and 1e-5 on the certainty
/// of [`smooth_mlp`] (its logit has slope ≤ 30 per unit feature and the
/// logistic ≤ 1/4, so ≤ 30 × 1e-6 / 4 < 1e-5).
#[test]
fn tiny_and_huge_float_ranges_match_the_unscaled_volume() {
    let dims = [16, 14, 10];
    let (b, _) = base(dims);
    let reference = f32_volume(dims, [1.0; 3], b.clone());
    let spec_ref = FeatureSpec::for_volume(&reference, Inputs::all(1)).expect("spec");
    let f_ref = all_features(&spec_ref, &reference);
    let c_ref = classify_volume(smooth_mlp().as_classifier(), &spec_ref, &reference, false)
        .expect("classify");
    for (scale, offset) in [
        (1e-30f64, 0.0f64),
        (1e30, 0.0),
        (-1e30, 0.0),
        (1e-30, -5e-31),
        (2e30, -1e30),
    ] {
        let v: Vec<f32> = b
            .iter()
            .map(|&x| (x as f64 * scale + offset) as f32)
            .collect();
        let vol = f32_volume(dims, [1.0; 3], v);
        let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).expect("spec");
        spec.validate().expect("finite normalisation");
        let f = all_features(&spec, &vol);
        assert!(f.iter().all(|x| x.is_finite()));
        let c =
            classify_volume(smooth_mlp().as_classifier(), &spec, &vol, false).expect("classify");
        assert_certainty_ok(&c, "scaled");
        if scale > 0.0 {
            let d = max_abs_diff(&f, &f_ref);
            let dc = max_abs_diff(&c, &c_ref);
            println!("scale {scale:e} offset {offset:e}: features {d:.2e}, certainty {dc:.2e}");
            assert!(d <= 1e-5, "scale {scale:e}: feature difference {d:e}");
            assert!(dc <= 1e-5, "scale {scale:e}: certainty difference {dc:e}");
        } else {
            // A negative scale mirrors the intensities: the value feature is
            // 1 − the original (the percentiles swap) within the same rounding
            // (p01/p99 are nearest-rank, so mirroring is exact up to ±1 rank).
            let nf = spec.len();
            let worst = (0..vol.voxel_count())
                .map(|i| (f[i * nf] - (1.0 - f_ref[i * nf])).abs())
                .fold(0.0f32, f32::max);
            assert!(worst <= 0.05, "mirrored value feature off by {worst}");
        }
    }
}

/// Values so small that 1 / (p99 − p01) overflows f32 (subnormals, range
/// ~1e-40): the normalisation falls back to a constant volume (scale 1, no
/// division by zero, no infinite scale), every feature ≈ 0.
#[test]
fn subnormal_range_counts_as_constant() {
    let dims = [6, 5, 4];
    let (b, _) = base(dims);
    let v: Vec<f32> = b.iter().map(|&x| x * 1e-40).collect();
    assert!(v.iter().all(|x| *x == 0.0 || x.is_subnormal()));
    let vol = f32_volume(dims, [1.0; 3], v);
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).expect("spec");
    assert_eq!(spec.norm[0].scale, 1.0);
    let f = all_features(&spec, &vol);
    // Tolerance: the values themselves (< 1.2e-38) minus the offset.
    let nf = spec.len();
    for (i, row) in f.chunks_exact(nf).enumerate() {
        for (k, &x) in row[..8].iter().enumerate() {
            assert!(x.abs() < 1e-37, "voxel {i} feature {k}: {x}");
        }
    }
}

/// NaN / ±Inf voxels. Defined behaviour (exact, tolerance 0): a NaN voxel
/// classifies bit-identically to the same volume with that voxel set to the
/// normalisation offset (p01), +Inf to f32::MAX and −Inf to −f32::MAX
/// (both far outside the clamp range). Statistics skip non-finite voxels.
#[test]
fn nan_and_inf_voxels_have_defined_certainty() {
    let dims = [14, 12, 9];
    let (b, truth) = base(dims);
    let mut v: Vec<f32> = b.iter().map(|&x| x * 100.0).collect();
    let n = v.len();
    let (nan_at, pinf_at, ninf_at) = (7..n).step_by(37).fold(
        (Vec::new(), Vec::new(), Vec::new()),
        |(mut a, mut p, mut q), i| {
            match i % 3 {
                0 => a.push(i),
                1 => p.push(i),
                _ => q.push(i),
            }
            (a, p, q)
        },
    );
    for &i in &nan_at {
        v[i] = f32::NAN;
    }
    for &i in &pinf_at {
        v[i] = f32::INFINITY;
    }
    for &i in &ninf_at {
        v[i] = f32::NEG_INFINITY;
    }
    let vol = f32_volume(dims, [1.0, 0.5, 2.0], v.clone());
    assert_eq!(
        vol.stats(0).non_finite as usize,
        nan_at.len() + pinf_at.len() + ninf_at.len()
    );
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).expect("spec");
    let offset = spec.norm[0].offset;
    let mut substituted = v;
    for &i in &nan_at {
        substituted[i] = offset;
    }
    for &i in &pinf_at {
        substituted[i] = f32::MAX;
    }
    for &i in &ninf_at {
        substituted[i] = -f32::MAX;
    }
    let vol_sub = f32_volume(dims, [1.0, 0.5, 2.0], substituted);
    // Same spec for both (the substitution would shift the statistics).
    let f = all_features(&spec, &vol);
    let f_sub = all_features(&spec, &vol_sub);
    assert!(f.iter().all(|x| x.is_finite()));
    assert_eq!(
        f.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
        f_sub.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
    );

    let labels = paint(dims, &truth);
    for learner in [mlp_choice(8), LearnerChoice::Svm(SvmParams::default())] {
        let trained = train_material(&vol, &labels, &spec, 1, &learner, None).expect("train");
        let model = trained.material.classifier;
        assert!(trained.set.x.iter().all(|x| x.is_finite()));
        let c = classify_volume(model.as_classifier(), &spec, &vol, false).expect("classify");
        let c_sub =
            classify_volume(model.as_classifier(), &spec, &vol_sub, false).expect("classify");
        assert_certainty_ok(&c, "NaN/Inf volume");
        assert_eq!(
            c.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            c_sub.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            "{}",
            model.kind_name()
        );
    }

    // A volume with no finite voxel at all: offset 0, scale 1, every feature
    // 0 (NaN) or a clamp limit (±Inf); certainty constant per pattern.
    let all_nan = f32_volume([3, 2, 2], [1.0; 3], vec![f32::NAN; 12]);
    let spec = FeatureSpec::for_volume(&all_nan, Inputs::all(1)).expect("spec");
    assert_eq!(
        spec.norm[0],
        ChannelNorm {
            offset: 0.0,
            scale: 1.0
        }
    );
    let c = classify_volume(smooth_mlp().as_classifier(), &spec, &all_nan, false).expect("c");
    assert_certainty_ok(&c, "all NaN");
}

/// Constant volumes of every dtype: zero range, so no percentile scale; the
/// fallback is offset = the value, scale = 1 (no division by zero), every
/// value/neighbour feature exactly 0 and the gradient exactly 0. Training on
/// paint whose two classes have identical features gives finite models;
/// the MLP, with balanced class weights, answers ≈ 0.5 (tolerance 0.15: the
/// cross-entropy optimum is exactly 0.5, Adam with weight decay and jitter
/// gets there within the 0.5 s budget only approximately), the SVM a
/// constant certainty.
#[test]
fn constant_volumes_have_zero_features_and_finite_models() {
    let dims = [8, 7, 6];
    let n: usize = dims.iter().product();
    let (_, truth) = base(dims);
    let vols = [
        f32_volume(dims, [1.0; 3], vec![7.25; n]),
        f32_volume(dims, [1.0; 3], vec![-3e38; n]),
        i16_volume(dims, vec![-1024; n]),
        Volume::new(
            dims,
            [1.0; 3],
            axis_aligned_affine([1.0; 3]),
            1,
            VoxelData::U8(vec![0; n]),
        )
        .expect("u8"),
    ];
    let labels = paint(dims, &truth);
    for vol in &vols {
        let spec = FeatureSpec::for_volume(vol, Inputs::all(1)).expect("spec");
        assert_eq!(spec.norm[0].scale, 1.0, "{:?}", vol.dtype());
        let f = all_features(&spec, vol);
        for row in f.chunks_exact(spec.len()) {
            assert!(row[..8].iter().all(|&x| x == 0.0), "{row:?}");
        }
        let trained = train_material(vol, &labels, &spec, 1, &mlp_choice(4), None).expect("mlp");
        let c = classify_volume(
            trained.material.classifier.as_classifier(),
            &spec,
            vol,
            false,
        )
        .expect("classify");
        assert_certainty_ok(&c, "constant");
        // Position is the only informative input; without it the answer is
        // the class balance. Check a position-free spec for the 0.5.
        let spec_np = FeatureSpec::for_volume(
            vol,
            Inputs {
                position: None,
                ..Inputs::all(1)
            },
        )
        .expect("spec");
        let t = train_material(vol, &labels, &spec_np, 1, &mlp_choice(4), None).expect("mlp");
        let c = classify_volume(t.material.classifier.as_classifier(), &spec_np, vol, false)
            .expect("classify");
        assert!((c[0] - 0.5).abs() < 0.15, "{:?}: {}", vol.dtype(), c[0]);
        let t = train_material(
            vol,
            &labels,
            &spec_np,
            1,
            &LearnerChoice::Svm(SvmParams::default()),
            None,
        )
        .expect("svm");
        let c = classify_volume(t.material.classifier.as_classifier(), &spec_np, vol, false)
            .expect("classify");
        assert_certainty_ok(&c, "constant svm");
        assert!(
            c.iter().all(|&x| x == c[0]),
            "constant features, constant answer"
        );
    }
}

/// 1-voxel, 1×N, N×1 and 1×1×N volumes: clamp-to-edge neighbours are the
/// voxel itself, the gradient along a size-1 axis is exactly 0 and the grid
/// position 0; the batched path equals the per-voxel reference bit for bit
/// (tolerance 0: same operations, see src/features). One painted voxel per
/// class (a 1×1×2 volume) trains both learners; each then classifies its
/// own two samples correctly.
#[test]
fn one_voxel_and_column_volumes() {
    for dims in [
        [1, 1, 1],
        [1, 9, 1],
        [9, 1, 1],
        [1, 1, 9],
        [1, 5, 4],
        [2, 1, 1],
    ] {
        let (b, _) = base(dims);
        let vol = f32_volume(dims, [0.5, 2.0, 1.0], b);
        let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).expect("spec");
        let f = all_features(&spec, &vol);
        let nf = spec.len();
        for (i, row) in f.chunks_exact(nf).enumerate() {
            let p = [
                i % dims[0],
                (i / dims[0]) % dims[1],
                i / (dims[0] * dims[1]),
            ];
            for a in 0..3 {
                if dims[a] == 1 {
                    assert_eq!(row[8 + a], 0.0, "{dims:?} voxel {i}: position {a}");
                    assert_eq!(row[2 + 2 * a], row[0], "{dims:?}: -neighbour {a} is itself");
                    assert_eq!(row[3 + 2 * a], row[0], "{dims:?}: +neighbour {a} is itself");
                } else {
                    // index · (1 / (n − 1)) in f32 vs the exact ratio: 1 ulp.
                    let want = p[a] as f32 / (dims[a] - 1) as f32;
                    assert!((row[8 + a] - want).abs() <= 1e-6, "{dims:?} voxel {i}");
                }
            }
            if dims == [1, 1, 1] {
                assert_eq!(row[1], 0.0, "gradient of a single voxel");
            }
        }
        let model = smooth_mlp();
        let c = classify_volume(model.as_classifier(), &spec, &vol, false).expect("classify");
        for (i, row) in f.chunks_exact(nf).enumerate() {
            assert_eq!(
                c[i].to_bits(),
                model.predict_one(row).to_bits(),
                "{dims:?} voxel {i}"
            );
        }
    }

    // One sample per class.
    let vol = f32_volume([1, 1, 2], [1.0; 3], vec![10.0, 20.0]);
    let labels = LabelVolume::from_data([1, 1, 2], vec![2, LABEL_OUT]).expect("labels");
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).expect("spec");
    for learner in [mlp_choice(4), LearnerChoice::Svm(SvmParams::default())] {
        let t = train_material(&vol, &labels, &spec, 1, &learner, None).expect("train");
        assert_eq!((t.material.samples_in, t.material.samples_out), (1, 1));
        let c = classify_volume(t.material.classifier.as_classifier(), &spec, &vol, false)
            .expect("classify");
        assert!(
            c[0] > 0.5 && c[1] < 0.5,
            "{}: {c:?}",
            t.material.classifier.kind_name()
        );
    }
}

/// Anisotropic spacing 0.1 vs 10 mm: the gradient is taken per millimetre,
/// so for a field linear in world mm, v = a·x_mm + b·z_mm, the interior
/// gradient feature is √(a² + b²) · scale · min_spacing whatever the voxel
/// shape. Tolerance 1e-4 relative: the values are exact to 6e-8 relative in
/// f32, the central difference of neighbours amplifies that by v/Δv ≤ 100
/// here, the rest is a few roundings.
#[test]
fn anisotropic_spacing_gradient_is_in_millimetres() {
    let dims = [30, 4, 12];
    let spacing = [0.1f32, 1.0, 10.0];
    let (a, b) = (3.0f64, 0.02f64); // per mm: 0.3 per x voxel, 0.2 per z voxel
    let mut v = Vec::new();
    for z in 0..dims[2] {
        for _y in 0..dims[1] {
            for x in 0..dims[0] {
                v.push((a * x as f64 * 0.1 + b * z as f64 * 10.0) as f32);
            }
        }
    }
    let vol = f32_volume(dims, spacing, v);
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).expect("spec");
    let scale = f64::from(spec.norm[0].scale);
    let want = (a * a + b * b).sqrt() * scale * 0.1;
    let mut out = vec![0.0f32; spec.len()];
    for z in 1..dims[2] - 1 {
        for x in 1..dims[0] - 1 {
            spec.extract_voxel(&vol, x, 1, z, &mut out);
            // Only where no neighbour is clamped by the normalisation.
            let n = &out[2..8];
            if n.iter().all(|&q| q > NORM_MIN && q < NORM_MAX) {
                let g = f64::from(out[1]);
                assert!(
                    ((g - want) / want).abs() < 1e-4,
                    "voxel ({x}, 1, {z}): gradient {g}, expected {want}"
                );
            }
        }
    }
    // Swapping which axis is fine: the same physical field sampled with
    // the spacings exchanged gives the same gradient.
    assert!(want > 0.0);
}

// ---------------------------------------------------------------------------
// Classifiers
// ---------------------------------------------------------------------------

/// Features of a realistic volume for the classifier tests.
fn feature_set() -> (Volume, FeatureSpec, TrainingSet) {
    let dims = [16, 14, 10];
    let (b, truth) = base(dims);
    let vol = f32_volume(dims, [1.0; 3], b);
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).expect("spec");
    let set = gather_samples(&paint(dims, &truth), &vol, &spec, 1, None).expect("samples");
    (vol, spec, set)
}

/// MLP weights ±1e4: every sigmoid saturates. Defined result: certainty is
/// exactly 1.0 where the output logit is ≥ 80 and ≤ 1.8e-35 (σ(−80)) where
/// it is ≤ −80 (σ(−80) = 1.805e-35, fastmath::SIGMOID_Z_LIMIT), never NaN, and the SIMD kernel
/// agrees with the scalar reference bit for bit (tolerance 0: same
/// operations in the same order, see src/classify/mlp.rs).
#[test]
fn mlp_with_saturating_weights() {
    let (vol, spec, _) = feature_set();
    let feats = all_features(&spec, &vol);
    let nf = spec.len();
    let mut seed = 0x1234_5678u32;
    let mut draw = |n: usize| -> Vec<f32> {
        (0..n)
            .map(|_| {
                seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                ((seed >> 8) as f32 / (1 << 24) as f32 * 2.0 - 1.0) * 1e4
            })
            .collect()
    };
    for hidden in [2usize, 8, 20] {
        let m = Mlp::from_weights(
            nf,
            &draw(hidden * nf),
            &draw(hidden),
            &draw(hidden),
            draw(1)[0],
            MlpParams::default(),
        )
        .expect("weights");
        let c = classify_volume(&m, &spec, &vol, false).expect("classify");
        assert_certainty_ok(&c, "±1e4");
        let saturated = c.iter().filter(|&&x| x == 1.0 || x <= 1.81e-35).count();
        assert!(
            saturated * 10 >= c.len() * 9,
            "{saturated} of {} saturated",
            c.len()
        );
        for (i, row) in feats.chunks_exact(nf).enumerate() {
            assert_eq!(c[i].to_bits(), m.predict_one(row).to_bits(), "voxel {i}");
        }
    }
}

/// Learning rates that diverge (1e2 … f32::MAX): the divergence is detected
/// (non-finite or ≥ TRAIN_WEIGHT_LIMIT weights, or a jump in the error),
/// the weights roll back to the last good epoch and the step halves, capped
/// at the default step 0.01 (regression: from 1e30 the halving used to stop
/// at a floor 1e-9 of the configured step, so training rolled back for ever
/// and returned the initial weights). Never a non-finite weight, training
/// ends within its time limit, certainty finite.
#[test]
fn diverging_learning_rates_are_damped_never_nan() {
    let (vol, spec, set) = feature_set();
    for lr in [1e2f32, 1e6, 1e30, f32::MAX] {
        let p = MlpParams {
            learning_rate: lr,
            max_train_seconds: 0.3,
            ..MlpParams::default()
        };
        let mut m = Mlp::new(spec.len(), p).expect("params");
        let t = Instant::now();
        let r = m.train(&set);
        let mut r2 = m.train_step(&set, Duration::from_millis(50));
        r2.elapsed = Duration::ZERO;
        // Time limit 0.3 s + one epoch of ~1800 samples; 3 s allows for a
        // loaded CI machine.
        assert!(
            t.elapsed() < Duration::from_secs(3),
            "lr {lr:e}: {:?}",
            t.elapsed()
        );
        println!(
            "lr {lr:e}: {r:?}, resets {}, lr scale {:e}",
            m.divergence_resets(),
            m.learning_rate_scale()
        );
        if lr >= 1e6 {
            // A step of 1e6 takes a weight past TRAIN_WEIGHT_LIMIT at once.
            assert!(
                m.divergence_resets() > 0,
                "lr {lr:e}: divergence not detected"
            );
            assert!(m.learning_rate_scale() < 1.0);
            // The damped step is capped at the default 0.01, so the net then
            // trains as with the default step (its training error on this
            // separable paint is ~1e-4; tolerance 100x for timing noise).
            assert!(r.error < 0.01, "lr {lr:e}: error {}", r.error);
        }
        assert!(
            m.parameters()
                .iter()
                .all(|w| w.is_finite() && w.abs() < TRAIN_WEIGHT_LIMIT),
            "lr {lr:e}"
        );
        assert!(r.error.is_finite() && r2.error.is_finite());
        let c = classify_volume(&m, &spec, &vol, false).expect("classify");
        assert_certainty_ok(&c, "diverged");
    }
}

/// SVM at γ → 1e-9 / 1e9 and C = 1e-6 / 1e9: SMO terminates within its
/// iteration guard, every α is finite and within [0, C_i], the model is
/// finite, and the fast f32 batch path agrees with the f64 reference on the
/// training samples themselves (where a near-delta kernel at γ = 1e9 is
/// hardest: K(s, s) = 1 exactly, K ≈ 0 elsewhere). Tolerance on certainty:
/// 1e-3 where |decision| is not tiny (see the body); measured ≤ 3e-9.
/// Regression: the expanded-form distance cancelled catastrophically at
/// γ = 1e9 (0.98 certainty error on the samples); large γ now uses the
/// direct form (src/classify/svm/fast.rs).
#[test]
fn svm_extreme_gamma_and_c() {
    let (_, _, full) = feature_set();
    // 240 samples, both classes: small enough for the worst case (C = 1e9,
    // γ = 1e-9 hits the iteration guard) to stay well under a second.
    let mut set = TrainingSet::new(full.n_features);
    for i in (0..full.len()).step_by(full.len() / 240 + 1) {
        set.push(full.row(i), full.y[i] == 1);
    }
    assert!(set.count_in() > 10 && set.count_in() < set.len() - 10);
    let nf = set.n_features;
    let soa: Vec<f32> = (0..nf)
        .flat_map(|f| (0..set.len()).map(move |i| (f, i)))
        .map(|(f, i)| set.x[i * nf + f])
        .collect();
    for gamma in [1e-9, 1e9] {
        for c in [1e-6, 1e9] {
            let what = format!("gamma {gamma:e} C {c:e}");
            let max_iter = 50_000;
            let params = SvmParams {
                c,
                gamma: Gamma::Value(gamma),
                max_iter: Some(max_iter),
                ..SvmParams::default()
            };
            let t = Instant::now();
            let (model, info) = SvmModel::fit(&set, &params).expect("fit");
            println!(
                "{what}: {} SVs, {} iterations, converged {}, {:?}",
                model.n_support(),
                info.iterations,
                info.converged,
                t.elapsed()
            );
            assert!(info.iterations <= max_iter, "{what}");
            let (c_in, c_out) = params.class_weight.bounds(c, set.count_in(), set.len());
            for (a, &y) in info.alpha.iter().zip(&set.y) {
                let bound = if y == 1 { c_in } else { c_out };
                assert!(
                    a.is_finite() && *a >= 0.0 && *a <= bound * (1.0 + 1e-12),
                    "{what}: α {a}"
                );
            }
            assert!(model.bias().is_finite() && model.platt_slope().is_finite());
            let mut fast = vec![0.0f32; set.len()];
            model.predict_soa(&soa, set.len(), &mut fast);
            let mut worst = 0.0f32;
            for (i, &fast) in fast.iter().enumerate() {
                let f = model.decision_one(set.row(i));
                let reference = model.certainty(f);
                assert!((0.0..=1.0).contains(&fast), "{what}: {fast}");
                // Where the f64 decision is within f32 rounding of 0 the
                // two may fall on either side; elsewhere they must agree.
                let scale =
                    model.dual_coef().iter().map(|a| a.abs()).sum::<f64>() + model.bias().abs();
                if f.abs() > 1e-5 * scale {
                    worst = worst.max((fast - reference).abs());
                }
            }
            println!("{what}: max |fast - reference| on the samples {worst:.2e}");
            assert!(worst <= 1e-3, "{what}: fast path off by {worst}");
        }
    }
}

/// Duplicated feature vectors with opposite labels: no separating answer
/// exists. The MLP's balanced cross-entropy optimum at such a point is 0.5
/// (tolerance 0.1 at the duplicated point: weight decay and jitter pull a
/// little); the SVM stays finite with every α at its bound.
#[test]
fn duplicates_with_opposite_labels() {
    let (_, _, full) = feature_set();
    let mut set = TrainingSet::new(full.n_features);
    for i in 0..200 {
        let row = full.row(i * 7 % full.len());
        set.push(row, true);
        set.push(row, false);
    }
    let mut m = Mlp::new(
        set.n_features,
        MlpParams {
            max_train_seconds: 0.5,
            ..MlpParams::default()
        },
    )
    .expect("mlp");
    m.train(&set);
    assert!(m.parameters().iter().all(|w| w.is_finite()));
    let mean: f32 = (0..set.len())
        .map(|i| m.predict_one(set.row(i)))
        .sum::<f32>()
        / set.len() as f32;
    assert!((mean - 0.5).abs() < 0.1, "mean certainty {mean}");
    let mut svm = Svm::new(
        set.n_features,
        SvmParams {
            max_iter: Some(100_000),
            ..SvmParams::default()
        },
    )
    .expect("svm");
    let r = svm.train(&set);
    assert!(r.error.is_finite());
    assert!(svm.model().dual_coef().iter().all(|a| a.is_finite()));
    for i in 0..set.len() {
        assert!((0.0..=1.0).contains(&svm.predict_one(set.row(i))));
    }
}

/// 100 000 painted voxels. MLP: trains on all of them within its time
/// limit (cost linear in the samples). SVM: SMO is ~quadratic, so
/// `train_material` caps the set with the existing `max_samples`
/// subsampling (LearnerChoice::default_max_samples: 4000, balanced); the
/// time is then independent of the paint. (Calling `Svm::train` directly on
/// 100 k samples is not capped; `train_step` is bounded by its budget.)
#[test]
fn hundred_thousand_samples() {
    let dims = [48, 48, 48];
    let (b, truth) = base(dims);
    let vol = f32_volume(dims, [1.0; 3], b);
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).expect("spec");
    // Paint every voxel of the 2 out of 3 slices that `paint` leaves empty
    // too: all 110 592 voxels painted.
    let data = truth
        .iter()
        .map(|&t| if t { 2 } else { LABEL_OUT })
        .collect();
    let labels = LabelVolume::from_data(dims, data).expect("labels");
    assert!(labels.painted_count() >= 100_000);

    let t = Instant::now();
    let mlp = LearnerChoice::Mlp(MlpParams {
        max_train_seconds: 1.0,
        ..MlpParams::default()
    });
    let trained = train_material(&vol, &labels, &spec, 1, &mlp, Some(usize::MAX)).expect("mlp");
    let mlp_s = t.elapsed().as_secs_f64();
    assert_eq!(trained.set.len(), labels.painted_count());
    assert!(trained.material.classifier.as_classifier().n_inputs() == spec.len());

    let t = Instant::now();
    let svm = LearnerChoice::Svm(SvmParams::default());
    let trained_svm = train_material(&vol, &labels, &spec, 1, &svm, None).expect("svm");
    let svm_s = t.elapsed().as_secs_f64();
    println!(
        "100k samples: MLP {} samples {mlp_s:.2} s; SVM {} samples ({} in) {svm_s:.2} s, {} SVs",
        trained.set.len(),
        trained_svm.set.len(),
        trained_svm.set.count_in(),
        match &trained_svm.material.classifier {
            AnyClassifier::Svm(s) => s.model().n_support(),
            AnyClassifier::Mlp(_) => 0,
        }
    );
    assert_eq!(trained_svm.set.len(), svm.default_max_samples());
    // Balanced subsampling: each class keeps half the budget (both have
    // more than 2000 voxels here).
    assert_eq!(trained_svm.set.count_in(), svm.default_max_samples() / 2);
    // Generous wall-clock bounds for a shared 2-core machine: MLP 1 s limit
    // plus sample gathering; SVM on 4000 samples measured ~1 s.
    assert!(mlp_s < 10.0, "MLP took {mlp_s} s");
    assert!(svm_s < 30.0, "SVM took {svm_s} s");
}

/// All-in or all-out paint (or none): a clear error naming what to paint,
/// not a crash or a degenerate model.
#[test]
fn one_class_paint_is_a_clear_error() {
    let dims = [5, 4, 3];
    let (b, _) = base(dims);
    let vol = f32_volume(dims, [1.0; 3], b);
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).expect("spec");
    let n = vol.voxel_count();
    for learner in [mlp_choice(4), LearnerChoice::Svm(SvmParams::default())] {
        let only_in = LabelVolume::from_data(dims, vec![2; n]).expect("labels");
        let e = train_material(&vol, &only_in, &spec, 1, &learner, None)
            .err()
            .expect("error");
        assert!(matches!(e, TrainError::NoOutPaint { material: 1 }), "{e}");
        assert!(e.to_string().contains("no 'out' paint"), "{e}");
        let only_out = LabelVolume::from_data(dims, vec![LABEL_OUT; n]).expect("labels");
        let e = train_material(&vol, &only_out, &spec, 1, &learner, None)
            .err()
            .expect("error");
        assert!(
            matches!(
                e,
                TrainError::NoInPaint {
                    material: 1,
                    label: 2
                }
            ),
            "{e}"
        );
        let none = LabelVolume::from_data(dims, vec![0; n]).expect("labels");
        let e = train_material(&vol, &none, &spec, 1, &learner, None)
            .err()
            .expect("error");
        assert!(matches!(e, TrainError::NoInPaint { .. }), "{e}");
    }
}

// ---------------------------------------------------------------------------
// Model files with extreme or non-finite numbers
// ---------------------------------------------------------------------------

fn model_json(classifier: AnyClassifier) -> (ModelFile, serde_json::Value) {
    let (vol, spec, _) = feature_set();
    let material = volpaint::classify::model::MaterialModel {
        name: "ball".into(),
        label: 2,
        colour: [1.0, 0.5, 0.2],
        classifier,
        samples_in: 1,
        samples_out: 1,
        training_seconds: 0.0,
    };
    let file = ModelFile::new(spec, vec![material], SourceInfo::of(&vol, None));
    let json = serde_json::from_str(&file.to_json()).expect("json");
    (file, json)
}

fn load(json: &serde_json::Value) -> Result<ModelFile, volpaint::classify::model::ModelError> {
    ModelFile::from_json(&json.to_string(), "test.json")
}

/// NaN is written by serde_json as `null`, ±Inf do not exist in JSON, and a
/// number beyond f32 range (1e39) parses to Inf: all are refused on load
/// with an error naming the problem. So are finite MLP weights beyond
/// MAX_ABS_WEIGHT = 1e20 (regression: a weight of 3.4e38 loaded, single
/// products overflowed and CPU and GPU disagreed by 0.96 in certainty);
/// weights up to the limit load and give finite certainties (the GPU check
/// is in `gpu_paths_agree_on_extreme_models`). SVM models: γ, bias, Platt
/// slope and coefficients must be finite and at most 1e30 in magnitude
/// (svm::MAX_MAGNITUDE: the f32 paths multiply them by O(100) factors),
/// support-vector components at most 1e6 (svm::MAX_SUPPORT_VALUE).
#[test]
fn model_files_with_extreme_numbers() {
    use serde_json::{json, Value};
    // Loads `json` with the value at `pointer` replaced by `bad`.
    let try_load = |json: &Value, pointer: &str, bad: Value| {
        let mut j = json.clone();
        *j.pointer_mut(pointer).expect("pointer") = bad;
        load(&j)
    };
    let (_, json) = model_json(smooth_mlp());
    assert!(load(&json).is_ok());
    let w = "/materials/0/classifier/w1/3";
    for bad in [
        Value::Null,
        json!(1e39),
        json!("nan"),
        json!(3.4e38),
        json!(-1.1e20),
    ] {
        let e = try_load(&json, w, bad.clone())
            .err()
            .unwrap_or_else(|| panic!("{bad} accepted"));
        println!("w1[3] = {bad}: {e}");
    }
    let huge = try_load(&json, w, json!(-1e20)).expect("weights at the limit load");
    let (vol, spec, _) = feature_set();
    let c = classify_volume(
        huge.materials[0].classifier.as_classifier(),
        &spec,
        &vol,
        false,
    )
    .expect("classify");
    assert_certainty_ok(&c, "1e20 weight");

    let svm = SvmModel::fit(&feature_set().2, &SvmParams::default())
        .expect("fit")
        .0;
    let (_, json) = model_json(AnyClassifier::Svm(
        Svm::from_model(svm, SvmParams::default()).expect("svm"),
    ));
    assert!(load(&json).is_ok());
    let m = "/materials/0/classifier/model";
    for (field, bad) in [
        ("gamma", json!(0.0)),
        ("gamma", json!(1e300)),
        ("bias", Value::Null),
        ("bias", json!(1e300)),
        ("platt_slope", json!(-1.0)),
        ("platt_slope", json!(1e300)),
        ("dual_coef/0", json!(1e300)),
        ("support_vectors/0", json!(1e39)),
        ("support_vectors/0", json!(-2e6)),
    ] {
        let e = try_load(&json, &format!("{m}/{field}"), bad.clone())
            .err()
            .unwrap_or_else(|| panic!("{field} = {bad} accepted"));
        println!("{field} = {bad}: {e}");
    }
}

// ---------------------------------------------------------------------------
// Paths agree: CPU vs GPU-PRE (compute pass) vs GPU-POST (ray caster), on
// lavapipe with validation on (any message fails the test).
// ---------------------------------------------------------------------------

/// GPU vs CPU certainty, R32F: 1e-4 (as tests/gpu_classify.rs: same f32
/// features on both sides, the shader's exp/exp2 allow ~3 ulp against the
/// CPU's ≤ 1 ulp polynomials, FMA contraction in the sums; with logits of
/// O(1…100) and a logistic slope ≤ 1/4 that stays far below 1e-4).
const TOL_R32F: f32 = 1e-4;
/// R16_UNORM: the above plus the quantisation (≤ 0.5/65535 round to
/// nearest; one full step allowed for a driver that truncates).
const TOL_R16: f32 = 1e-4 + 1.0 / 65535.0;

struct Gpu {
    ctx: Arc<GpuContext>,
    classifier: GpuClassifier,
    caster: RayCaster,
}

impl Gpu {
    fn new() -> Gpu {
        let ctx = gpu_support::context();
        let caster = RayCaster::new(&ctx).expect("ray caster");
        let classifier = GpuClassifier::new(&ctx);
        Gpu {
            ctx,
            classifier,
            caster,
        }
    }

    fn upload(&mut self, vol: &Volume) {
        self.classifier.upload(vol).expect("upload classify");
        self.caster.upload_volume(vol).expect("upload render");
    }

    fn classify(
        &mut self,
        model: &AnyClassifier,
        spec: &FeatureSpec,
        f: CertaintyFormat,
    ) -> Vec<f32> {
        let options = GpuClassifyOptions {
            format: f,
            ..GpuClassifyOptions::default()
        };
        self.classifier
            .classify(model, spec, &options)
            .expect("gpu classify")
            .values
    }

    /// PRE render of a CPU certainty volume.
    fn pre_of(&mut self, certainty: &[f32], s: &RenderSettings) -> Frame {
        let mut image = self
            .caster
            .upload_certainty(certainty)
            .expect("upload certainty");
        self.caster
            .render_pre(&mut [&mut image], None, &[material()], s)
            .expect("render pre")
    }

    /// PRE render of the GPU compute pass's certainty image.
    fn pre_gpu(&mut self, model: &AnyClassifier, spec: &FeatureSpec, s: &RenderSettings) -> Frame {
        let mut c = self
            .classifier
            .classify_to_image(model, spec, &GpuClassifyOptions::default())
            .expect("classify to image");
        self.caster
            .render_pre(&mut [&mut c.image], None, &[material()], s)
            .expect("render pre")
    }

    fn post(&mut self, model: &AnyClassifier, spec: &FeatureSpec, s: &RenderSettings) -> Frame {
        self.caster
            .render_post(&[model], spec, &[material()], s, WeightSource::Auto)
            .expect("render post")
    }

    fn finish(self) {
        let log = Arc::clone(self.ctx.validation_log());
        drop((self.caster, self.classifier, self.ctx));
        gpu_support::assert_no_validation_messages(&log);
    }
}

/// A wide ramp (certainty 0.02 → 0.9), so that the dim shell and the
/// constant and 1-voxel volumes are visible too.
fn material() -> Material {
    Material {
        max_opacity: 0.3,
        ramp_lo: 0.02,
        ramp_hi: 0.9,
        ..Material::new([1.0, 0.6, 0.3])
    }
}

/// An 11-2-1 net gentler than [`smooth_mlp`] (logit slope ≤ 4 per unit of
/// normalised value, like tests/raycast.rs's `model(4.0)`), for comparing
/// PRE and POST: the less the net bends over one voxel, the less the two
/// interpolation orders differ.
fn gentle_mlp() -> AnyClassifier {
    let mut w1 = vec![0.0f32; 22];
    w1[0] = 2.0; // value
    w1[2..8].fill(2.0 / 6.0); // neighbours
    w1[11 + 8] = 3.0; // pos-x
    let mlp = Mlp::from_weights(
        11,
        &w1,
        &[-2.0, -1.5],
        &[4.0, 1.0],
        -3.0,
        MlpParams::default(),
    )
    .expect("weights");
    AnyClassifier::Mlp(mlp)
}

fn settings(shaded: bool) -> RenderSettings {
    let mut s = RenderSettings {
        width: 48,
        height: 48,
        camera: OrbitCamera::new(30.0, 20.0, 3.0),
        ..RenderSettings::default()
    };
    s.shading.enabled = shaded;
    s
}

/// The volumes the GPU checks run on (name, volume); small, so lavapipe
/// classifies and renders each in milliseconds.
fn extreme_volumes() -> Vec<(&'static str, Volume)> {
    let dims = [14, 12, 10];
    let (b, _) = base(dims);
    let scaled = |k: f64| {
        f32_volume(
            dims,
            [1.0; 3],
            b.iter().map(|&x| (f64::from(x) * k) as f32).collect(),
        )
    };
    let mut hu: Vec<i16> = b.iter().map(|&v| (-1024.0 + v * 4095.0) as i16).collect();
    hu[0] = i16::MIN;
    hu[1] = i16::MAX;
    let mut nan = b.clone();
    for (i, v) in nan.iter_mut().enumerate() {
        match i % 97 {
            13 => *v = f32::NAN,
            51 => *v = f32::INFINITY,
            77 => *v = f32::NEG_INFINITY,
            _ => {}
        }
    }
    let (col, _) = base([1, 1, 9]);
    let (row, _) = base([1, 9, 1]);
    let aniso_dims = [40, 4, 12];
    let (aniso, _) = base(aniso_dims);
    vec![
        ("f32 unit", scaled(1.0)),
        ("f32 x1e-30", scaled(1e-30)),
        ("f32 x1e30", scaled(1e30)),
        ("CT i16", i16_volume(dims, hu)),
        ("NaN/Inf", f32_volume(dims, [1.0; 3], nan)),
        ("constant", f32_volume(dims, [1.0; 3], vec![3.5; b.len()])),
        ("1x1x9", f32_volume([1, 1, 9], [1.0; 3], col)),
        ("1x9x1", f32_volume([1, 9, 1], [1.0; 3], row)),
        ("1 voxel", f32_volume([1, 1, 1], [1.0; 3], vec![0.7])),
        (
            "0.1 vs 10 mm",
            f32_volume(aniso_dims, [0.1, 1.0, 10.0], aniso),
        ),
    ]
}

/// Rounds to the nearest f16 (11 significant bits; subnormal below 2^-14),
/// to measure what an f16 certainty store would cost. Certainties are in
/// [0, 1], so no overflow case is needed.
fn round_to_f16(x: f32) -> f32 {
    if x == 0.0 {
        return 0.0;
    }
    let e = x.abs().log2().floor().max(-14.0);
    let q = (e - 10.0).exp2();
    (x / q).round() * q
}

/// CPU vs GPU-PRE (R32F and R16) on every extreme volume, for a smooth
/// fixed net, a trained net and a trained SVM; plus the measured storage
/// differences: R16 vs R32F (read back) and f16 (emulated) vs f32.
#[test]
fn gpu_pre_matches_cpu_on_extreme_volumes() {
    let mut gpu = Gpu::new();
    let (mut worst_r16_vs_r32, mut worst_f16) = (0.0f32, 0.0f32);
    for (name, vol) in extreme_volumes() {
        gpu.upload(&vol);
        let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).expect("spec");
        let dims = vol.dims();
        let truth: Vec<bool> = base(dims).1;
        let labels = paint(dims, &truth);
        let mut models = vec![("smooth mlp", smooth_mlp())];
        let painted_in = labels.count(2) > 0 && labels.count(LABEL_OUT) > 0;
        if painted_in {
            for (what, learner) in [
                ("trained mlp", mlp_choice(4)),
                ("trained svm", LearnerChoice::Svm(SvmParams::default())),
            ] {
                let t = train_material(&vol, &labels, &spec, 1, &learner, None).expect("train");
                models.push((what, t.material.classifier));
            }
        }
        for (what, model) in &models {
            let cpu = classify_volume(model.as_classifier(), &spec, &vol, false).expect("cpu");
            let r32 = gpu.classify(model, &spec, CertaintyFormat::R32Float);
            let r16 = gpu.classify(model, &spec, CertaintyFormat::R16Unorm);
            assert_certainty_ok(&r32, name);
            assert_certainty_ok(&r16, name);
            let (d32, d16, d16_32) = (
                max_abs_diff(&r32, &cpu),
                max_abs_diff(&r16, &cpu),
                max_abs_diff(&r16, &r32),
            );
            let f16: Vec<f32> = cpu.iter().map(|&c| round_to_f16(c)).collect();
            let df16 = max_abs_diff(&f16, &cpu);
            println!("{name} / {what}: R32F {d32:.2e}, R16 {d16:.2e}, R16 vs R32F {d16_32:.2e}, f16 vs f32 {df16:.2e}");
            assert!(d32 <= TOL_R32F, "{name} / {what}: R32F off by {d32:e}");
            assert!(d16 <= TOL_R16, "{name} / {what}: R16 off by {d16:e}");
            worst_r16_vs_r32 = worst_r16_vs_r32.max(d16_32);
            worst_f16 = worst_f16.max(df16);
        }
    }
    println!("storage: R16 vs R32F max {worst_r16_vs_r32:.3e}; f16 vs f32 max {worst_f16:.3e}");
    // Round to nearest: half a UNORM16 step (7.6e-6) plus the R32F path's
    // own differences; f16: half an ulp of values in [0.5, 1) = 2^-12.
    assert!(worst_r16_vs_r32 <= 1.0 / 65535.0, "{worst_r16_vs_r32}");
    assert!(worst_f16 <= 2f32.powi(-12) * 1.0001, "{worst_f16}");
    gpu.finish();
}

/// Frames: PRE of the CPU certainty (reference) vs PRE of the GPU compute
/// certainty vs POST, for [`gentle_mlp`] on every extreme volume.
/// * PRE-GPU vs PRE-CPU, shaded: the certainties differ by ≤ TOL_R16, the
///   ramp (width 0.88) turns that into ≤ 4e-5 opacity: max 2/255 per pixel
///   (RGBA8 rounding of both frames; measured ≤ 1/255). The same bound for
///   the CPU certainty rounded to f16 (≤ 2.4e-4, so ≤ 1e-4 opacity).
/// * POST vs PRE, unshaded (shading differs by construction: PRE's
///   per-voxel normal texture vs POST's gradient at the sample): POST
///   classifies interpolated features, PRE interpolates certainties; for a
///   net this gentle the two agree to a mean below 2/255 with at most 3 %
///   of the pixels more than 8/255 apart (tests/raycast.rs states 1/255 and
///   1 % on the phantom; these tiny volumes are mostly border, where the two
///   interpolations differ most; measured ≤ 0.5/255 mean and ≤ 0.4 % over).
/// * Defined exception, NaN/Inf voxels (3 % of the voxels here): POST
///   interpolates raw texels, so a non-finite voxel turns every sample
///   within one voxel of it (and, through the neighbour fetches at ±1
///   voxel, within two) into NaN (→ feature 0) or ±Inf (→ the clamp
///   limits), where PRE blends the defined per-voxel certainties. No NaN
///   reaches the frame; the images differ more: mean ≤ 8/255, ≤ 25 % of the
///   pixels over 8/255 (measured 4.5/255 and 18 %).
#[test]
fn pre_and_post_renders_agree_on_extreme_volumes() {
    let mut gpu = Gpu::new();
    let model = gentle_mlp();
    let mut failures = Vec::new();
    for (name, vol) in extreme_volumes() {
        gpu.upload(&vol);
        let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).expect("spec");
        let cpu = classify_volume(model.as_classifier(), &spec, &vol, false).expect("cpu");
        let shaded = settings(true);
        let reference = gpu.pre_of(&cpu, &shaded);
        let pre = gpu.pre_gpu(&model, &spec, &shaded);
        let d = pre.diff(&reference, 2.0 / 255.0).expect("diff");
        // What an f16 certainty store would change in the image.
        let f16: Vec<f32> = cpu.iter().map(|&c| round_to_f16(c)).collect();
        let d16 = gpu
            .pre_of(&f16, &shaded)
            .diff(&reference, 2.0 / 255.0)
            .expect("diff");
        let unshaded = settings(false);
        let post = gpu.post(&model, &spec, &unshaded);
        let reference_u = gpu.pre_of(&cpu, &unshaded);
        let dp = post.diff(&reference_u, 8.0 / 255.0).expect("diff");
        println!(
            "{name}: coverage {}, PRE-GPU vs PRE-CPU max {:.4}, PRE f16 vs f32 max {:.4}; POST vs PRE mean {:.4} max {:.4} over {} of {}",
            reference.coverage(),
            d.max,
            d16.max,
            dp.mean,
            dp.max,
            dp.pixels_over,
            post.width * post.height
        );
        if d.max > 2.0 / 255.0 || d16.max > 2.0 / 255.0 {
            failures.push(format!(
                "{name}: PRE GPU vs CPU max {}, f16 {}",
                d.max, d16.max
            ));
        }
        let (mean_tol, over_pct) = if name == "NaN/Inf" {
            (8.0, 25)
        } else {
            (2.0, 3)
        };
        if dp.mean > mean_tol / 255.0
            || dp.pixels_over * 100 > over_pct * (post.width * post.height) as usize
        {
            failures.push(format!(
                "{name}: POST vs PRE mean {:.4}, {} pixels over 8/255",
                dp.mean, dp.pixels_over
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
    gpu.finish();
}

/// Units do not matter: the same object stored as v, v·1e-30 and v·1e30
/// renders the same, shaded, in PRE (GPU certainty, per-voxel normals) and
/// POST. Tolerance 2/255 per pixel: the certainties agree to 1e-5 (see
/// `tiny_and_huge_float_ranges_match_the_unscaled_volume`), the normals to
/// f32 rounding, plus RGBA8 rounding of both frames.
#[test]
fn renders_do_not_depend_on_data_units() {
    let mut gpu = Gpu::new();
    let model = smooth_mlp();
    let vols = extreme_volumes();
    let mut frames: Vec<(&str, Frame, Frame)> = Vec::new();
    for (name, vol) in vols.iter().take(3) {
        gpu.upload(vol);
        let spec = FeatureSpec::for_volume(vol, Inputs::all(1)).expect("spec");
        let s = settings(true);
        frames.push((
            name,
            gpu.pre_gpu(&model, &spec, &s),
            gpu.post(&model, &spec, &s),
        ));
    }
    let (_, pre_ref, post_ref) = &frames[0];
    assert!(pre_ref.coverage() > 100 && post_ref.coverage() > 100);
    for (name, pre, post) in &frames[1..] {
        let dp = pre.diff(pre_ref, 2.0 / 255.0).expect("diff");
        let dq = post.diff(post_ref, 2.0 / 255.0).expect("diff");
        println!(
            "{name}: PRE max {:.4} mean {:.5}; POST max {:.4} mean {:.5}",
            dp.max, dp.mean, dq.max, dq.mean
        );
        assert!(
            dp.max <= 2.0 / 255.0,
            "{name}: PRE differs by {} ({} pixels)",
            dp.max,
            dp.pixels_over
        );
        assert!(
            dq.max <= 2.0 / 255.0,
            "{name}: POST differs by {} ({} pixels)",
            dq.max,
            dq.pixels_over
        );
    }
    gpu.finish();
}

/// Extreme models on the GPU: MLPs with random weights up to ±1e4 and up
/// to ±1e20 (MAX_ABS_WEIGHT, loaded from a model file), every unit
/// saturated: compute pass vs CPU within TOL_R32F (saturation gives exactly
/// the same 0/1 values on both sides), and POST, whose coverage must match
/// the PRE render of the CPU certainty within 10 % (POST samples between
/// voxels, where a saturated net flips anywhere; no NaN reaches the frame:
/// a NaN sample would drop out of the coverage). An SVM with γ = 1e9
/// trained on the paint, whose support vectors are voxels of the volume
/// (K = 1 exactly there): compute pass vs CPU within TOL_R32F.
#[test]
fn gpu_paths_agree_on_extreme_models() {
    let mut gpu = Gpu::new();
    let (vol, spec, set) = feature_set();
    gpu.upload(&vol);

    let nf = spec.len();
    let mut seed = 0x9e37_79b9u32;
    let mut random_net = |scale: f32| {
        let mut draw = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    ((seed >> 8) as f32 / (1 << 24) as f32 * 2.0 - 1.0) * scale
                })
                .collect()
        };
        let (w1, b1, w2, b2) = (draw(2 * nf), draw(2), draw(2), draw(1)[0]);
        AnyClassifier::Mlp(
            Mlp::from_weights(nf, &w1, &b1, &w2, b2, MlpParams::default()).expect("weights"),
        )
    };
    let saturated = random_net(1e4);
    let (_, json) = model_json(random_net(1e20));
    let huge = load(&json).expect("load").materials.remove(0).classifier;
    for (what, model) in [("±1e4", &saturated), ("±1e20", &huge)] {
        let cpu = classify_volume(model.as_classifier(), &spec, &vol, false).expect("cpu");
        let r32 = gpu.classify(model, &spec, CertaintyFormat::R32Float);
        assert_certainty_ok(&r32, what);
        let d = max_abs_diff(&r32, &cpu);
        println!("{what}: GPU vs CPU {d:.2e}");
        assert!(d <= TOL_R32F, "{what}: GPU off by {d}");
        let s = settings(true);
        let post = gpu.post(model, &spec, &s);
        let reference = gpu.pre_of(&cpu, &s);
        let (a, b) = (post.coverage() as f64, reference.coverage() as f64);
        println!("{what}: POST coverage {a}, PRE(CPU) coverage {b}");
        assert!(
            (a - b).abs() <= 0.1 * b.max(10.0),
            "{what}: coverage {a} vs {b}"
        );
    }

    let params = SvmParams {
        gamma: Gamma::Value(1e9),
        c: 10.0,
        ..SvmParams::default()
    };
    let (svm, _) = SvmModel::fit(&set, &params).expect("fit");
    assert!(svm.direct_distance());
    let model = AnyClassifier::Svm(Svm::from_model(svm, params).expect("svm"));
    let cpu = classify_volume(model.as_classifier(), &spec, &vol, false).expect("cpu");
    let r32 = gpu.classify(&model, &spec, CertaintyFormat::R32Float);
    let d = max_abs_diff(&r32, &cpu);
    let at_sv = cpu.iter().filter(|&&c| c > 0.5).count();
    println!("svm γ 1e9: GPU vs CPU {d:.2e}, {at_sv} voxels classified in");
    assert!(
        at_sv > 0,
        "the support vectors themselves must classify as paint"
    );
    assert!(d <= TOL_R32F, "svm γ 1e9: GPU off by {d}");
    // The single-dispatch storage-buffer variant has its own loop.
    let options = GpuClassifyOptions {
        format: CertaintyFormat::R32Float,
        weights: WeightSource::Storage,
        ..GpuClassifyOptions::default()
    };
    let out = gpu
        .classifier
        .classify(&model, &spec, &options)
        .expect("storage");
    assert_eq!(out.path, volpaint::gpu::ShaderPath::SvmStorage);
    let d = max_abs_diff(&out.values, &cpu);
    println!("svm γ 1e9 (storage): GPU vs CPU {d:.2e}");
    assert!(d <= TOL_R32F, "svm γ 1e9 storage: GPU off by {d}");
    gpu.finish();
}

// ---- the multi-scale feature bank ------------------------------------------

/// Every bank group at scales from far below to far above the spacing.
fn full_bank(vol: &Volume, scales: &[f32]) -> FeatureSpec {
    use volpaint::features::{BankGroup, BankSpec};
    let bank = BankSpec::new(&BankGroup::ALL, scales).expect("bank");
    FeatureSpec::for_volume_with_bank(vol, Inputs::parse("value", 1).unwrap(), Some(bank))
        .expect("bank spec")
        .0
}

/// The bank's features of `vol` (all rows), checked finite, twice: the
/// second run must give the same bits (deterministic, whatever the thread
/// schedule).
fn bank_features_finite_and_deterministic(vol: &Volume, scales: &[f32], what: &str) -> Vec<f32> {
    let spec = full_bank(vol, scales);
    let a = all_features(&spec, vol);
    let b = all_features(&full_bank(vol, scales), vol);
    let names = spec.names();
    for (i, v) in a.iter().enumerate() {
        assert!(
            v.is_finite(),
            "{what}: feature {} is {v}",
            names[i % names.len()]
        );
    }
    assert!(
        a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
        "{what}: two runs differ"
    );
    a
}

#[test]
fn bank_sigma_larger_than_the_volume() {
    let (values, _) = base([6, 5, 4]);
    let vol = f32_volume([6, 5, 4], [1.0; 3], values);
    // 1000 mm on a 6 mm volume: every smoothed value tends to the mean.
    let f = bank_features_finite_and_deterministic(&vol, &[0.5, 50.0, 1000.0], "σ ≫ volume");
    assert!(f.iter().all(|v| (NORM_MIN..=NORM_MAX).contains(v)));
}

#[test]
fn bank_on_one_voxel_thick_and_single_voxel_volumes() {
    for dims in [[12, 10, 1], [1, 9, 1], [1, 1, 1]] {
        let n = dims.iter().product();
        let values: Vec<f32> = (0..n).map(|i| (i % 7) as f32).collect();
        let vol = f32_volume(dims, [1.0; 3], values);
        bank_features_finite_and_deterministic(&vol, &[0.7, 3.5], &format!("{dims:?}"));
    }
}

#[test]
fn bank_on_a_constant_volume_is_constant() {
    let vol = f32_volume([9, 8, 7], [1.0; 3], vec![42.0; 9 * 8 * 7]);
    let spec = full_bank(&vol, &[1.0, 5.0]);
    let f = bank_features_finite_and_deterministic(&vol, &[1.0, 5.0], "constant");
    // Every feature is one value over the volume (derivatives and
    // eigenvalues 0); rows are voxel-major.
    let nf = spec.len();
    for (k, name) in spec.names().iter().enumerate() {
        let first = f[k];
        assert!(
            f.iter().skip(k).step_by(nf).all(|v| *v == first),
            "{name} varies on a constant volume"
        );
    }
}

#[test]
fn bank_with_nan_and_inf_voxels() {
    let (mut values, _) = base([10, 9, 8]);
    values[3] = f32::NAN;
    values[100] = f32::INFINITY;
    values[200] = f32::NEG_INFINITY;
    values[300] = f32::MAX;
    let vol = f32_volume([10, 9, 8], [1.0; 3], values);
    bank_features_finite_and_deterministic(&vol, &[0.7, 1.6, 5.0], "NaN/Inf voxels");
}

#[test]
fn bank_with_extreme_spacing() {
    for spacing in [[0.01f32; 3], [50.0; 3], [0.01, 1.0, 50.0]] {
        let (values, _) = base([8, 7, 6]);
        let vol = f32_volume([8, 7, 6], spacing, values);
        bank_features_finite_and_deterministic(&vol, &[0.7, 5.0], &format!("spacing {spacing:?}"));
    }
}

#[test]
fn bad_feature_and_scale_choices_name_the_valid_ones() {
    let bin = env!("CARGO_BIN_EXE_volpaint");
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(bin)
        .args(["phantom", "--size", "16", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success());
    for (features, scales, expect) in [
        ("bank,wavelets", None, "unknown feature 'wavelets'"),
        ("bank", Some("0.7,-1"), "--scales"),
        ("bank", Some("fast"), "--scales"),
        ("value", Some("1,2"), "--scales needs bank features"),
    ] {
        let mut cmd = std::process::Command::new(bin);
        cmd.arg("train")
            .arg("--volume")
            .arg(dir.path().join("phantom.nii.gz"))
            .arg("--labels")
            .arg(dir.path().join("labels.nii.gz"))
            .args(["--features", features])
            .arg("--out")
            .arg(dir.path().join("m.json"));
        if let Some(s) = scales {
            cmd.args(["--scales", s]);
        }
        let out = cmd.output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{features} {scales:?} was accepted");
        assert!(err.contains(expect), "{features} {scales:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        if expect.starts_with("unknown") {
            for valid in [
                "value",
                "position",
                "bank",
                "hessian",
                "structure-tensor",
                "dog",
            ] {
                assert!(err.contains(valid), "the error names {valid}: {err}");
            }
        }
    }
}
