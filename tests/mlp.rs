//! MLP classifier: learning, incremental training, serialisation, batched vs
//! scalar inference, numerical extremes and the fastmath error bounds.

use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use volpaint::classify::fastmath::{self, EXP_MAX_REL_ERROR, SIGMOID_MAX_ABS_ERROR};
use volpaint::classify::mlp::{Mlp, MlpError, MlpParams, TRAIN_WEIGHT_LIMIT};
use volpaint::classify::{Classifier, TrainingSet};

fn params(hidden: usize) -> MlpParams {
    MlpParams {
        hidden,
        ..MlpParams::default()
    }
}

/// Standard normal by Box–Muller (keeps the dependency list to rand).
fn normal(rng: &mut Pcg64) -> f32 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// Quadrant XOR on [0,1]², keeping a 0.05 margin around the class borders so
/// the accuracy threshold measures learning, not label noise at the border.
fn xor_set(n: usize, seed: u64) -> TrainingSet {
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut set = TrainingSet::new(2);
    while set.len() < n {
        let (a, b): (f32, f32) = (rng.random(), rng.random());
        if (a - 0.5).abs() < 0.05 || (b - 0.5).abs() < 0.05 {
            continue;
        }
        set.push(&[a, b], (a > 0.5) != (b > 0.5));
    }
    set
}

/// Two 11-D Gaussians (σ = 0.3, means 0.2 and 0.8 in every dimension, like
/// normalised features), `ratio` "out" samples per "in" sample.
fn gaussian_set(n_in: usize, ratio: usize, seed: u64) -> TrainingSet {
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut set = TrainingSet::new(11);
    for i in 0..n_in * (ratio + 1) {
        let label_in = i % (ratio + 1) == 0;
        let mean = if label_in { 0.8 } else { 0.2 };
        let x: Vec<f32> = (0..11).map(|_| mean + 0.3 * normal(&mut rng)).collect();
        set.push(&x, label_in);
    }
    set
}

/// (recall on "in", recall on "out") at threshold 0.5.
fn recalls(m: &Mlp, set: &TrainingSet) -> (f64, f64) {
    let (mut tp, mut n_in, mut tn, mut n_out) = (0usize, 0usize, 0usize, 0usize);
    for i in 0..set.len() {
        let p = m.predict_one(set.row(i)) > 0.5;
        if set.y[i] == 1 {
            n_in += 1;
            tp += p as usize;
        } else {
            n_out += 1;
            tn += (!p) as usize;
        }
    }
    (tp as f64 / n_in as f64, tn as f64 / n_out as f64)
}

fn random_net(n_inputs: usize, hidden: usize, scale: f32, seed: u64) -> Mlp {
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut draw = |k: usize| -> Vec<f32> {
        (0..k)
            .map(|_| rng.random_range(-1.0f32..1.0) * scale)
            .collect()
    };
    let w1 = draw(hidden * n_inputs);
    let b1 = draw(hidden);
    let w2 = draw(hidden);
    let b2 = draw(1)[0];
    Mlp::from_weights(n_inputs, &w1, &b1, &w2, b2, MlpParams::default()).unwrap()
}

// ---------------------------------------------------------------- fastmath

type Variant = (&'static str, fn(f32) -> f32);
const EXP_VARIANTS: [Variant; 2] = [("plain", fastmath::exp), ("fused", fastmath::exp_fused)];
const SIGMOID_VARIANTS: [Variant; 2] = [
    ("plain", fastmath::sigmoid),
    ("fused", fastmath::sigmoid_fused),
];

#[test]
fn exp_relative_error_is_within_the_stated_bound() {
    for (name, exp) in EXP_VARIANTS {
        exp_error_sweep(name, exp);
    }
}

fn exp_error_sweep(name: &str, exp: fn(f32) -> f32) {
    let (lo, hi) = (fastmath::EXP_MIN_ARG, fastmath::EXP_MAX_ARG);
    let mut worst = (0.0f64, 0.0f32);
    let mut check = |x: f32| {
        let want = (x as f64).exp();
        let got = exp(x) as f64;
        let rel = ((got - want) / want).abs();
        if rel > worst.0 {
            worst = (rel, x);
        }
    };
    // 4 M evenly spaced points over the whole unclamped range ...
    let steps = 1 << 22;
    for i in 0..=steps {
        check(lo + (hi - lo) * (i as f32 / steps as f32));
    }
    // ... every f32 in [-1, 1] with a stride of 97 ulp (tiny arguments and
    // both sides of every range-reduction boundary near 0) ...
    let mut b = 0u32;
    while b < 0x3F80_0000 {
        check(f32::from_bits(b));
        check(-f32::from_bits(b));
        b += 97;
    }
    // ... and the range-reduction boundaries (n + 1/2)·ln 2 where r = ±ln2/2.
    for n in -126..127 {
        let x = (n as f32 + 0.5) * std::f32::consts::LN_2;
        for k in -4i32..=4 {
            check(f32::from_bits((x.to_bits() as i32 + k) as u32));
        }
    }
    println!(
        "exp ({name}): max relative error {:.3e} at x = {}",
        worst.0, worst.1
    );
    assert!(worst.0 <= EXP_MAX_REL_ERROR, "{worst:?}");
}

#[test]
fn exp_is_finite_and_clamped_outside_its_range() {
    for (name, exp) in EXP_VARIANTS {
        let lo = exp(fastmath::EXP_MIN_ARG);
        let hi = exp(fastmath::EXP_MAX_ARG);
        for x in [-1e30f32, -88.5, f32::NEG_INFINITY, f32::MIN, f32::NAN] {
            assert_eq!(exp(x), lo, "{name} exp({x})");
        }
        for x in [1e30f32, 88.5, f32::INFINITY, f32::MAX] {
            assert_eq!(exp(x), hi, "{name} exp({x})");
        }
        assert!(lo.is_normal() && hi.is_finite());
    }
}

#[test]
fn sigmoid_absolute_error_is_within_the_stated_bound() {
    for (name, sigmoid) in SIGMOID_VARIANTS {
        sigmoid_error_sweep(name, sigmoid);
    }
}

fn sigmoid_error_sweep(name: &str, sigmoid: fn(f32) -> f32) {
    let mut worst = (0.0f64, 0.0f32);
    let steps = 1 << 22;
    for i in 0..=steps {
        // [-120, 120] covers both clamps (±80) and well beyond.
        let z = -120.0 + 240.0 * (i as f32 / steps as f32);
        let want = 1.0 / (1.0 + (-(z as f64)).exp());
        let got = sigmoid(z) as f64;
        let err = (got - want).abs();
        if err > worst.0 {
            worst = (err, z);
        }
        assert!((0.0..=1.0).contains(&got));
    }
    println!(
        "sigmoid ({name}): max absolute error {:.3e} at z = {}",
        worst.0, worst.1
    );
    assert!(worst.0 <= SIGMOID_MAX_ABS_ERROR, "{worst:?}");
    for z in [f32::INFINITY, f32::MAX, 1e30, 89.0] {
        assert_eq!(fastmath::sigmoid(z), 1.0);
    }
    for z in [f32::NEG_INFINITY, f32::MIN, -1e30, -89.0, f32::NAN] {
        let s = fastmath::sigmoid(z);
        assert!((0.0..1e-30).contains(&s), "sigmoid({z}) = {s}");
    }
}

// ---------------------------------------------------------------- learning

#[test]
fn learns_xor() {
    let train = xor_set(800, 1);
    let test = xor_set(2000, 2);
    let mut m = Mlp::new(2, params(8)).unwrap();
    let r = m.train(&train);
    let (a, b) = recalls(&m, &test);
    println!("xor: {r:?}, recall in {a:.3} out {b:.3}");
    // Margin-separated quadrants are learnable exactly; 0.95 leaves room for
    // the smoothness of an 8-unit sigmoid net at the corners.
    assert!(a > 0.95 && b > 0.95, "{a} {b} {r:?}");
}

#[test]
fn learns_gaussians_despite_a_ten_to_one_imbalance() {
    let train = gaussian_set(400, 10, 3);
    let test = gaussian_set(400, 10, 4);
    let mut m = Mlp::new(11, params(8)).unwrap();
    let r = m.train(&train);
    let (a, b) = recalls(&m, &test);
    println!("gaussians: {r:?}, recall in {a:.3} out {b:.3}");
    // Means 0.6·√11 ≈ 2.0 apart, σ 0.3: the Bayes error is ~2e-4 per class.
    assert!(a > 0.98 && b > 0.98, "{a} {b} {r:?}");
    assert!(r.error < 0.02, "{r:?}");
}

#[test]
fn class_weights_protect_the_minority_class() {
    // 1-D overlapping classes (means 0.3 and 0.7, σ 0.2) at 10:1. The balanced
    // optimum thresholds at 0.5: recall Φ(1) ≈ 0.84 for both classes. Without
    // balancing the threshold moves to ≈ 0.73 and the minority recall drops
    // to ≈ 0.45, so 0.75 separates the two behaviours.
    let mut rng = Pcg64::seed_from_u64(5);
    let mut set = TrainingSet::new(1);
    for i in 0..4400 {
        let label_in = i % 11 == 0;
        let mean = if label_in { 0.7 } else { 0.3 };
        set.push(&[mean + 0.2 * normal(&mut rng)], label_in);
    }
    let mut m = Mlp::new(1, params(4)).unwrap();
    m.train(&set);
    let (a, b) = recalls(&m, &set);
    println!("imbalanced overlap: recall in {a:.3} out {b:.3}");
    assert!(a > 0.75 && b > 0.75, "{a} {b}");
}

#[test]
fn train_step_lowers_the_error_and_new_samples_refine() {
    // XOR needs hundreds of epochs; with a small step (0.002) even a fast,
    // idle machine has not converged after the first 20 ms calls.
    let set = xor_set(4000, 6);
    // No input jitter or decoupled decay: they put a floor under the training
    // error on purpose (about 7e-3 and 1e-3 on this set), and this test
    // measures the optimiser's descent down to the ~3e-4 plateau.
    let slow = MlpParams {
        learning_rate: 0.002,
        input_noise: 0.0,
        decoupled_weight_decay: 0.0,
        ..params(8)
    };
    let mut m = Mlp::new(2, slow).unwrap();
    let mut errors = Vec::new();
    for _ in 0..6 {
        let r = m.train_step(&set, Duration::from_millis(20));
        assert!(r.iterations >= 1 && r.samples == set.len(), "{r:?}");
        // One 4000-sample epoch takes well under 1 ms, so overrunning the
        // 20 ms budget tenfold means it was ignored (slack for a loaded box).
        assert!(r.elapsed < Duration::from_millis(200), "{r:?}");
        errors.push(r.error);
    }
    println!("train_step errors: {errors:?}");
    // Resumed training keeps descending while it makes progress (the first
    // calls); at a plateau (~3e-4 for this set) Adam's mini-batch noise moves the
    // error by ~10 %, so later calls only must not lose ground (25 %).
    assert!(errors[1] < errors[0] && errors[2] < errors[1], "{errors:?}");
    let mut best = errors[0];
    for &e in &errors[1..] {
        assert!(e <= 1.25 * best, "{errors:?}");
        best = best.min(e);
    }
    assert!(errors[5] < 0.1 * errors[0], "{errors:?}");

    // New paint: more samples of the same problem. The weights carry over: a
    // mini-batch of Adam (step ≤ ~0.01) moves them little, a restart would
    // redraw them (typical |Δw| ≈ 0.5) and bring back a fresh net's error.
    let before = m.parameters().to_vec();
    let mut bigger = set.clone();
    let extra = xor_set(1000, 7);
    bigger.x.extend_from_slice(&extra.x);
    bigger.y.extend_from_slice(&extra.y);
    let r = m.train_step(&bigger, Duration::ZERO);
    let max_change = m
        .parameters()
        .iter()
        .zip(&before)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    let fresh = Mlp::new(2, params(8))
        .unwrap()
        .train_step(&bigger, Duration::ZERO);
    println!(
        "after adding samples: {r:?}, max |dw| {max_change:.2e}, fresh net error {:.3}",
        fresh.error
    );
    assert!(max_change < 0.05, "{max_change}");
    assert!(r.error < 0.25 * fresh.error, "{r:?} vs fresh {fresh:?}");
    let r2 = m.train_step(&bigger, Duration::from_millis(20));
    // At the plateau mini-batch noise moves the error by ~10 % (see above;
    // input-noise augmentation adds to it), so "keeps refining" means staying
    // within the same 25 % band, far below a restarted net's error.
    assert!(r2.error <= r.error * 1.25, "{r2:?} vs {r:?}");
    assert!(r2.error < 0.25 * fresh.error, "{r2:?} vs fresh {fresh:?}");
}

#[test]
fn same_seed_same_weights() {
    let set = gaussian_set(50, 3, 8);
    let p = MlpParams {
        max_epochs: 5,
        max_train_seconds: 60.0,
        ..MlpParams::default()
    };
    let mut a = Mlp::new(11, p.clone()).unwrap();
    let mut b = Mlp::new(11, p.clone()).unwrap();
    assert_eq!(a.train(&set).iterations, 5);
    b.train(&set);
    assert_eq!(a.parameters(), b.parameters());
    let c = Mlp::new(11, MlpParams { seed: 1, ..p }).unwrap();
    assert_ne!(
        Mlp::new(11, MlpParams::default()).unwrap().parameters(),
        c.parameters()
    );
}

#[test]
fn train_stops_at_a_plateau_within_its_time_limit() {
    let set = gaussian_set(100, 1, 9);
    let mut m = Mlp::new(11, params(8)).unwrap();
    let r = m.train(&set);
    println!("train: {r:?}");
    // The default limit is 2 s; 3 s allows for a loaded machine.
    assert!(r.elapsed < Duration::from_secs(3), "{r:?}");
    assert!(r.converged, "an easy problem should plateau: {r:?}");
}

#[test]
fn training_epoch_time_for_8000_samples() {
    let set = gaussian_set(800, 9, 10); // 8000 samples, 11 features
    let p = MlpParams {
        max_epochs: 20,
        patience: usize::MAX,
        max_train_seconds: 60.0,
        ..MlpParams::default()
    };
    let mut m = Mlp::new(11, p).unwrap();
    let t = Instant::now();
    let r = m.train(&set);
    let per_epoch = t.elapsed().as_secs_f64() / r.iterations as f64;
    println!(
        "training: {} epochs over 8000 samples (11-8-1), {:.3} ms/epoch, error {:.4}",
        r.iterations,
        per_epoch * 1e3,
        r.error
    );
    assert_eq!(r.iterations, 20);
}

// ---------------------------------------------------------------- serialisation

#[test]
fn json_round_trip_predicts_bit_identically() {
    let set = gaussian_set(100, 2, 11);
    let mut m = Mlp::new(11, params(8)).unwrap();
    m.train_step(&set, Duration::from_millis(30));
    let json = serde_json::to_string(&m).unwrap();
    let back: Mlp = serde_json::from_str(&json).unwrap();
    assert_eq!(m.parameters(), back.parameters());
    assert_eq!(m.params(), back.params());
    let mut rng = Pcg64::seed_from_u64(12);
    for _ in 0..10_000 {
        let x: Vec<f32> = (0..11).map(|_| rng.random_range(-0.5f32..1.5)).collect();
        assert_eq!(m.predict_one(&x).to_bits(), back.predict_one(&x).to_bits());
    }
}

#[test]
fn json_sizes() {
    let small = serde_json::to_string(&Mlp::new(11, params(8)).unwrap()).unwrap();
    let colour = serde_json::to_string(&Mlp::new(24, params(20)).unwrap()).unwrap();
    println!("JSON: 11-8-1 {} B, 24-20-1 {} B", small.len(), colour.len());
    assert!(small.len() < 30_000);
}

#[test]
fn malformed_json_is_rejected() {
    let m = Mlp::new(3, params(2)).unwrap();
    let mut v: serde_json::Value = serde_json::to_value(&m).unwrap();
    v["w1"].as_array_mut().unwrap().pop();
    assert!(serde_json::from_value::<Mlp>(v.clone()).is_err());
    let mut v = serde_json::to_value(&m).unwrap();
    v["hidden"] = 3.into();
    assert!(serde_json::from_value::<Mlp>(v).is_err());
    let mut v = serde_json::to_value(&m).unwrap();
    v["n_inputs"] = 0.into();
    assert!(serde_json::from_value::<Mlp>(v).is_err());
    let mut v = serde_json::to_value(&m).unwrap();
    v["b2"] = serde_json::Value::Null; // how serde_json writes NaN
    assert!(serde_json::from_value::<Mlp>(v).is_err());
}

// ---------------------------------------------------------------- batched inference

/// Inputs for `n` voxels feature-major, with NaN, ±Inf and huge values mixed in.
fn soa_inputs(n_inputs: usize, n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Pcg64::seed_from_u64(seed);
    (0..n_inputs * n)
        .map(|_| match rng.random_range(0..100) {
            0 => f32::NAN,
            1 => f32::INFINITY,
            2 => f32::NEG_INFINITY,
            3 => rng.random_range(-1e30f32..1e30),
            _ => rng.random_range(-0.5f32..1.5),
        })
        .collect()
}

fn voxel(x: &[f32], n_inputs: usize, n: usize, i: usize) -> Vec<f32> {
    (0..n_inputs).map(|f| x[f * n + i]).collect()
}

#[test]
fn predict_soa_equals_predict_one_exactly() {
    // Tolerance 0: both paths do the same IEEE operations in the same order
    // with no FMA contraction, so any difference is a bug (module doc).
    for (n_inputs, hidden, n) in [(11, 8, 64 * 20 + 37), (24, 20, 300), (1, 1, 5), (3, 2, 64)] {
        let m = random_net(n_inputs, hidden, 3.0, n as u64);
        let x = soa_inputs(n_inputs, n, 13);
        let mut out = vec![-1.0; n];
        m.predict_soa(&x, n, &mut out);
        let mut par = vec![-1.0; n];
        m.predict_soa_par(&x, n, &mut par);
        for i in 0..n {
            let one = m.predict_one(&voxel(&x, n_inputs, n, i));
            assert_eq!(
                out[i].to_bits(),
                one.to_bits(),
                "voxel {i} of {n_inputs}-{hidden}-1"
            );
            assert_eq!(par[i].to_bits(), one.to_bits(), "par voxel {i}");
        }
    }
}

#[test]
fn predict_soa_par_over_many_tasks() {
    // More than one rayon task (16 Ki voxels each) with a ragged last task.
    let n = 3 * 16 * 1024 + 100;
    let m = random_net(11, 8, 1.0, 14);
    let x = soa_inputs(11, n, 15);
    let mut a = vec![0.0; n];
    let mut b = vec![0.0; n];
    m.predict_soa(&x, n, &mut a);
    m.predict_soa_par(&x, n, &mut b);
    assert_eq!(a, b);
    let i = n - 1;
    assert_eq!(a[i], m.predict_one(&voxel(&x, 11, n, i)));
}

// ---------------------------------------------------------------- extremes

#[test]
fn non_finite_inputs_give_finite_outputs_and_nan_counts_as_zero() {
    let m = random_net(11, 8, 1.0, 16);
    let mut x = vec![0.3f32; 11];
    let base = m.predict_one(&x);
    x[4] = 0.0;
    let zero = m.predict_one(&x);
    x[4] = f32::NAN;
    assert_eq!(m.predict_one(&x), zero);
    assert_ne!(base.to_bits(), 0); // sanity: not a degenerate net
    for v in [f32::INFINITY, f32::NEG_INFINITY, f32::MAX, f32::MIN, 1e-45] {
        x[4] = v;
        let p = m.predict_one(&x);
        assert!((0.0..=1.0).contains(&p), "{v}: {p}");
    }
    // Short and long slices do not panic.
    assert!((0.0..=1.0).contains(&m.predict_one(&[0.5])));
    assert!((0.0..=1.0).contains(&m.predict_one(&[0.5; 20])));
}

#[test]
fn huge_weights_saturate_without_nan() {
    // 1e20 is MAX_ABS_WEIGHT (random_range(-1..1) stays below it).
    for scale in [1e4f32, 1e20] {
        let m = random_net(11, 8, scale, 17);
        let n = 1000;
        let x = soa_inputs(11, n, 18);
        let mut out = vec![0.0; n];
        m.predict_soa(&x, n, &mut out);
        for (i, &p) in out.iter().enumerate() {
            assert!((0.0..=1.0).contains(&p), "scale {scale}, voxel {i}: {p}");
        }
    }
    // |z| far past the exp overflow point (88) in both directions.
    let pos = Mlp::from_weights(1, &[1e4], &[0.0], &[1e4], 0.0, MlpParams::default()).unwrap();
    assert_eq!(pos.predict_one(&[1.0]), 1.0);
    let neg = Mlp::from_weights(1, &[1e4], &[0.0], &[-1e4], 0.0, MlpParams::default()).unwrap();
    assert!(neg.predict_one(&[1.0]) < 1e-30);
    // Beyond MAX_ABS_WEIGHT single products can overflow: refused.
    let e = Mlp::from_weights(1, &[f32::MAX], &[0.0], &[1.0], 0.0, MlpParams::default());
    assert!(
        matches!(e, Err(MlpError::WeightTooLarge { index: 0, .. })),
        "{e:?}"
    );
}

#[test]
fn non_finite_weights_are_rejected() {
    let e = Mlp::from_weights(1, &[f32::NAN], &[0.0], &[1.0], 0.0, MlpParams::default());
    assert_eq!(e.unwrap_err(), MlpError::NonFiniteWeight { index: 0 });
    let e = Mlp::from_weights(
        1,
        &[1.0],
        &[0.0],
        &[1.0],
        f32::INFINITY,
        MlpParams::default(),
    );
    assert!(matches!(e, Err(MlpError::NonFiniteWeight { index: 3 })));
}

#[test]
fn a_diverging_learning_rate_is_damped() {
    let set = gaussian_set(100, 3, 19);
    // No input jitter: the noisy error would mask the recovery being checked.
    let p = MlpParams {
        learning_rate: 1e4,
        input_noise: 0.0,
        ..MlpParams::default()
    };
    let mut m = Mlp::new(11, p).unwrap();
    let r = m.train(&set);
    println!(
        "lr 1e4: {r:?}, resets {}, lr scale {:.3e}",
        m.divergence_resets(),
        m.learning_rate_scale()
    );
    assert!(m.divergence_resets() > 0);
    assert!(m.learning_rate_scale() < 1.0);
    assert!(m
        .parameters()
        .iter()
        .all(|w| w.is_finite() && w.abs() < TRAIN_WEIGHT_LIMIT));
    // Once the step has been halved to a workable size it learns after all.
    assert!(r.error < 0.05, "{r:?}");
    let (a, b) = recalls(&m, &set);
    assert!(a > 0.95 && b > 0.95, "{a} {b}");
}

#[test]
fn degenerate_sets_stay_finite() {
    // Duplicate samples with opposite labels: the best answer is 0.5.
    let mut dup = TrainingSet::new(3);
    for i in 0..200 {
        dup.push(&[0.5, 0.5, 0.5], i % 2 == 0);
    }
    let mut m = Mlp::new(3, params(4)).unwrap();
    let r = m.train(&dup);
    let p = m.predict_one(&[0.5, 0.5, 0.5]);
    // Balanced cross-entropy is minimised at exactly 0.5; 0.05 allows for the
    // plateau stopping early.
    assert!((p - 0.5).abs() < 0.05 && r.error.is_finite(), "{p} {r:?}");

    // One-class paint and constant / non-finite features.
    let mut one = TrainingSet::new(3);
    for i in 0..100 {
        one.push(
            &[
                1.0,
                f32::NAN,
                if i % 2 == 0 { f32::INFINITY } else { -1e38 },
            ],
            true,
        );
    }
    let mut m = Mlp::new(3, params(4)).unwrap();
    let r = m.train(&one);
    assert!(r.error.is_finite() && r.error < 0.01, "{r:?}");
    assert!(m.parameters().iter().all(|w| w.is_finite()));
    assert!(m.predict_one(&[1.0, 0.0, 0.0]) > 0.9);
}

#[test]
fn bad_sets_and_params_are_errors_not_panics() {
    let mut m = Mlp::new(3, params(4)).unwrap();
    let wrong = TrainingSet::new(2);
    assert_eq!(
        m.try_train_step(&wrong, Duration::from_millis(1)),
        Err(MlpError::FeatureMismatch {
            expected: 3,
            found: 2
        })
    );
    // Through the trait: logged and skipped.
    assert_eq!(m.train_step(&wrong, Duration::from_millis(1)).samples, 0);
    let mut broken = TrainingSet::new(3);
    broken.x = vec![0.0; 5];
    broken.y = vec![1, 0];
    assert!(matches!(m.try_train(&broken), Err(MlpError::BadSet(_))));
    let empty = TrainingSet::new(3);
    let r = m.try_train(&empty).unwrap();
    assert_eq!((r.samples, r.iterations), (0, 0));

    assert!(Mlp::new(0, params(4)).is_err());
    assert!(Mlp::new(3, params(0)).is_err());
    for bad in [
        MlpParams {
            learning_rate: f32::NAN,
            ..MlpParams::default()
        },
        MlpParams {
            learning_rate: -1.0,
            ..MlpParams::default()
        },
        MlpParams {
            beta2: 1.0,
            ..MlpParams::default()
        },
        MlpParams {
            batch_size: 0,
            ..MlpParams::default()
        },
        MlpParams {
            max_train_seconds: f64::INFINITY,
            ..MlpParams::default()
        },
    ] {
        assert!(Mlp::new(3, bad.clone()).is_err(), "{bad:?}");
    }
}

#[test]
#[should_panic(expected = "predict_soa")]
fn predict_soa_rejects_short_buffers() {
    let m = random_net(11, 8, 1.0, 20);
    let mut out = vec![0.0; 10];
    m.predict_soa(&[0.0; 11 * 9], 10, &mut out);
}
