//! RBF C-SVC: agreement with scikit-learn (libsvm) on stored fixtures, fast
//! vs reference decision, serde, certainty/sign consistency, edge cases, the
//! Classifier contract, and (ignored by default) timings.
//!
//! Fixtures: `python3 tools/gen_svm_fixtures.py` (scikit-learn SVC, tol 1e-3,
//! no shrinking).

use std::path::Path;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::Deserialize;
use volpaint::classify::svm::{
    gamma_scale, ClassWeight, Gamma, Svm, SvmError, SvmModel, SvmParams,
};
use volpaint::classify::{Classifier, TrainingSet};

#[derive(Deserialize)]
struct Fixture {
    n_features: usize,
    c: f64,
    gamma_param: serde_json::Value,
    gamma: f64,
    x: Vec<f32>,
    y: Vec<u8>,
    support: Vec<usize>,
    dual_coef: Vec<f64>,
    intercept: f64,
    train_decision: Vec<f64>,
    test_x: Vec<f32>,
    test_decision: Vec<f64>,
}

const FIXTURES: &[&str] = &["xor2d", "xor2d_c100", "blobs11", "duplicates"];

fn load(name: &str) -> Fixture {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/svm")
        .join(format!("{name}.json"));
    let text = std::fs::read_to_string(&path).expect("fixture readable");
    serde_json::from_str(&text).expect("fixture parses")
}

fn set_from(nf: usize, x: &[f32], y: &[u8]) -> TrainingSet {
    let mut set = TrainingSet::new(nf);
    for (row, &label) in x.chunks_exact(nf).zip(y) {
        set.push(row, label == 1);
    }
    set
}

fn fit_fixture(fx: &Fixture) -> (SvmModel, volpaint::classify::svm::FitInfo) {
    fit_fixture_with(fx, true)
}

fn fit_fixture_with(fx: &Fixture, shrinking: bool) -> (SvmModel, volpaint::classify::svm::FitInfo) {
    // The fixtures come from scikit-learn's SVC with class_weight=None.
    let params = SvmParams {
        c: fx.c,
        class_weight: ClassWeight::Unweighted,
        gamma: Gamma::Value(fx.gamma),
        shrinking,
        ..SvmParams::default()
    };
    SvmModel::fit(&set_from(fx.n_features, &fx.x, &fx.y), &params).expect("fit")
}

/// Row-major rows → feature-major SoA.
fn to_soa(rows: &[f32], nf: usize) -> Vec<f32> {
    let n = rows.len() / nf;
    let mut soa = vec![0.0; rows.len()];
    for i in 0..n {
        for f in 0..nf {
            soa[f * n + i] = rows[i * nf + f];
        }
    }
    soa
}

#[test]
fn gamma_scale_matches_sklearn() {
    for name in FIXTURES {
        let fx = load(name);
        if fx.gamma_param == "scale" {
            let g = gamma_scale(&fx.x, fx.n_features);
            // Same two-pass f64 variance of the same values: rounding only.
            assert!(
                (g - fx.gamma).abs() <= 1e-12 * fx.gamma,
                "{name}: {g} vs {}",
                fx.gamma
            );
        }
    }
    // Zero variance falls back to 1 / n_features.
    assert_eq!(gamma_scale(&[0.5; 12], 3), 1.0 / 3.0);
}

#[test]
fn agrees_with_sklearn_fixtures() {
    for (name, shrinking) in FIXTURES.iter().flat_map(|n| [(n, false), (n, true)]) {
        let fx = load(name);
        let (model, info) = fit_fixture_with(&fx, shrinking);
        let name = format!("{name} (shrinking {shrinking})");
        assert!(info.converged, "{name}: not converged");
        let nf = fx.n_features;
        let range = {
            let (lo, hi) = fx
                .train_decision
                .iter()
                .chain(&fx.test_decision)
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
                    (l.min(v), h.max(v))
                });
            hi - lo
        };
        // Both solvers stop once the maximal KKT violation is below eps = 1e-3
        // (in units of the decision value, since |y f − 1| measures it), but
        // at different points along different paths (libsvm groups samples by
        // class, so ties break differently): decisions then differ by O(eps).
        // 1e-3 of the decision range (≈ 4e-3 here; observed ≤ 8e-4) allows
        // that and still catches any real error (a wrong sign, γ or offset
        // moves decisions by O(range)).
        let tol = 1e-3 * range;
        let mut worst = 0.0f64;
        for (row, &want) in fx.test_x.chunks_exact(nf).zip(&fx.test_decision) {
            let got = model.decision_one(row);
            worst = worst.max((got - want).abs());
        }
        for (row, &want) in fx.x.chunks_exact(nf).zip(&fx.train_decision) {
            worst = worst.max((model.decision_one(row) - want).abs());
        }
        println!(
            "{name}: {} SVs (sklearn {}), worst |Δf| = {worst:.3e} (range {range:.3}), \
             b = {:.6} (sklearn {:.6}), {} iterations",
            model.n_support(),
            fx.support.len(),
            model.bias(),
            fx.intercept,
            info.iterations
        );
        assert!(worst <= tol, "{name}: decision off by {worst} > {tol}");
        assert!(
            (model.bias() - fx.intercept).abs() <= tol,
            "{name}: intercept"
        );

        // Support sets: a sample may be a support vector in one solution and
        // not the other only if it lies on the margin (|y f − 1| small), where
        // α = 0 and a tiny α > 0 are both within the stopping tolerance.
        let ours: Vec<usize> = (0..fx.y.len()).filter(|&i| info.alpha[i] > 0.0).collect();
        let sk: std::collections::BTreeSet<usize> = fx.support.iter().copied().collect();
        let ours_set: std::collections::BTreeSet<usize> = ours.iter().copied().collect();
        for &i in sk.symmetric_difference(&ours_set) {
            let yi = if fx.y[i] == 1 { 1.0 } else { -1.0 };
            let margin = yi * fx.train_decision[i];
            // 1e-2: a margin sample's y f is within the eps-scale agreement
            // above of 1.
            assert!(
                (margin - 1.0).abs() <= 1e-2,
                "{name}: sample {i} SV in only one solution, y f = {margin}"
            );
        }
        // Coefficients of common support vectors. α is less well determined
        // than f (a direction of near-zero curvature in the dual moves α but
        // barely f), so compare on the scale of the largest |α| with 2e-2
        // (observed ≤ 6e-3 relative); a wrong sign or a wrong C fails this.
        let alpha_scale = fx.dual_coef.iter().fold(0.0f64, |m, c| m.max(c.abs()));
        let mut worst_alpha = 0.0f64;
        for (k, &i) in fx.support.iter().enumerate() {
            if ours_set.contains(&i) {
                let yi = if fx.y[i] == 1 { 1.0 } else { -1.0 };
                let d = (info.alpha[i] * yi - fx.dual_coef[k]).abs();
                worst_alpha = worst_alpha.max(d / alpha_scale);
            }
        }
        println!("{name}: worst relative |Δα| = {worst_alpha:.3e}");
        assert!(
            worst_alpha <= 2e-2,
            "{name}: α differs by {worst_alpha} of max |α|"
        );
    }
}

#[test]
fn fast_soa_matches_reference() {
    let mut rng = Pcg64::seed_from_u64(7);
    for name in FIXTURES {
        let fx = load(name);
        let (model, _) = fit_fixture(&fx);
        let nf = fx.n_features;
        // Not a multiple of the 16-lane block (tails) and more than one
        // 4096-voxel parallel chunk (offsets).
        let n = 2 * 4096 + 1037;
        let (lo, hi) =
            fx.x.iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| {
                    (l.min(v), h.max(v))
                });
        let rows: Vec<f32> = (0..n * nf)
            .map(|_| rng.random_range(lo - 0.2..hi + 0.2))
            .collect();
        let soa = to_soa(&rows, nf);
        let mut dec = vec![0.0; n];
        let mut cert = vec![0.0; n];
        model.decision_soa(&soa, n, &mut dec);
        model.predict_soa(&soa, n, &mut cert);
        let scale = model.dual_coef().iter().map(|c| c.abs()).sum::<f64>() + model.bias().abs();
        // f32 path: ~11-term dot products and a sum over SVs in f32 (relative
        // rounding ~1e-6 each) and exp2 with relative error 3e-7 → 1e-5 of
        // the coefficient mass is a safe bound.
        let tol_f = 1e-5 * scale;
        // The logistic has slope ≤ s/4, plus f32 rounding of the certainty.
        let tol_c = model.platt_slope() / 4.0 * tol_f + 1e-6;
        for i in 0..n {
            let row = &rows[i * nf..(i + 1) * nf];
            let f_ref = model.decision_one(row);
            let c_ref = model.certainty(f_ref);
            assert!(
                (f64::from(dec[i]) - f_ref).abs() <= tol_f,
                "{name} voxel {i}: fast {} vs {f_ref}",
                dec[i]
            );
            assert!(
                (f64::from(cert[i]) - f64::from(c_ref)).abs() <= tol_c,
                "{name} voxel {i}: certainty {} vs {c_ref}",
                cert[i]
            );
            // Sign consistency within each path.
            assert_eq!(cert[i] > 0.5, dec[i] > 0.0, "{name} voxel {i} fast path");
            assert_eq!(c_ref > 0.5, f_ref > 0.0, "{name} voxel {i} reference path");
            assert!((0.0..=1.0).contains(&cert[i]));
        }
    }
}

#[test]
fn serde_round_trip_is_exact_and_validated() {
    let fx = load("blobs11");
    let (model, _) = fit_fixture(&fx);
    let text = serde_json::to_string(&model).expect("serialise");
    let back: SvmModel = serde_json::from_str(&text).expect("deserialise");
    assert_eq!(back, model);
    assert_eq!(back.dual_coef(), model.dual_coef());
    assert_eq!(back.support_vectors(), model.support_vectors());
    assert_eq!(back.bias().to_bits(), model.bias().to_bits());
    assert_eq!(back.gamma().to_bits(), model.gamma().to_bits());
    let n = fx.test_x.len() / fx.n_features;
    let soa = to_soa(&fx.test_x, fx.n_features);
    let (mut a, mut b) = (vec![0.0f32; n], vec![0.0f32; n]);
    model.predict_soa(&soa, n, &mut a);
    back.predict_soa(&soa, n, &mut b);
    assert_eq!(a, b);

    // Inconsistent lengths and non-finite values are rejected on load.
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["dual_coef"].as_array_mut().unwrap().pop();
    assert!(serde_json::from_value::<SvmModel>(v).is_err());
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["gamma"] = serde_json::json!(-1.0);
    assert!(serde_json::from_value::<SvmModel>(v).is_err());
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["platt_slope"] = serde_json::json!(0.0);
    assert!(serde_json::from_value::<SvmModel>(v).is_err());

    // Zero features cannot be trained.
    assert!(matches!(
        SvmModel::fit(&TrainingSet::new(0), &SvmParams::default()),
        Err(SvmError::NoFeatures)
    ));
    assert!(Svm::new(0, SvmParams::default()).is_err());
}

#[test]
fn params_serde_and_validation() {
    let p = SvmParams {
        c: 3.5,
        gamma: Gamma::Value(0.25),
        ..SvmParams::default()
    };
    let back: SvmParams = serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
    assert_eq!(back, p);
    let d: SvmParams = serde_json::from_str("{}").unwrap();
    assert_eq!(d, SvmParams::default());
    for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let p = SvmParams {
            c: bad,
            ..SvmParams::default()
        };
        assert!(matches!(p.validate(), Err(SvmError::InvalidParam { .. })));
        assert!(Svm::new(2, p).is_err());
    }
}

/// Trains and checks the model is finite and usable on a probe grid.
fn check_finite(set: &TrainingSet, params: &SvmParams, what: &str) -> SvmModel {
    let t = Instant::now();
    let (model, info) = SvmModel::fit(set, params).unwrap_or_else(|e| panic!("{what}: {e}"));
    let max_iter = params.max_iter.unwrap_or(10_000_000);
    assert!(info.iterations <= max_iter, "{what}: iteration guard");
    assert!(model.bias().is_finite(), "{what}: bias");
    assert!(
        model.dual_coef().iter().all(|c| c.is_finite()),
        "{what}: coef"
    );
    assert!(model.platt_slope().is_finite() && model.platt_slope() > 0.0);
    let nf = set.n_features;
    let mut rng = Pcg64::seed_from_u64(3);
    let n = 257;
    let rows: Vec<f32> = (0..n * nf).map(|_| rng.random_range(-2.0..2.0)).collect();
    let soa = to_soa(&rows, nf);
    let (mut dec, mut cert) = (vec![0.0; n], vec![0.0; n]);
    model.decision_soa(&soa, n, &mut dec);
    model.predict_soa(&soa, n, &mut cert);
    for i in 0..n {
        let f = model.decision_one(&rows[i * nf..(i + 1) * nf]);
        let c = model.certainty(f);
        assert!(f.is_finite() && dec[i].is_finite(), "{what}: decision");
        assert!(
            (0.0..=1.0).contains(&c) && (0.0..=1.0).contains(&cert[i]),
            "{what}"
        );
        assert_eq!(c > 0.5, f > 0.0, "{what}");
        assert_eq!(cert[i] > 0.5, dec[i] > 0.0, "{what}");
    }
    println!(
        "{what}: {} SVs, {} iterations, converged {}, {:?}",
        model.n_support(),
        info.iterations,
        info.converged,
        t.elapsed()
    );
    model
}

fn two_blobs(n: usize, nf: usize, sep: f32, seed: u64) -> TrainingSet {
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut set = TrainingSet::new(nf);
    for i in 0..n {
        let label = i % 2 == 1;
        let c = if label {
            0.5 + sep / 2.0
        } else {
            0.5 - sep / 2.0
        };
        let row: Vec<f32> = (0..nf)
            .map(|_| {
                // Sum of uniforms: cheap, bounded, roughly Gaussian (σ ≈ 0.12).
                let u: f32 = (0..3).map(|_| rng.random::<f32>()).sum::<f32>() / 3.0 - 0.5;
                c + 0.7 * u
            })
            .collect();
        set.push(&row, label);
    }
    set
}

#[test]
fn shrinking_reaches_the_same_solution() {
    // Overlapping classes, C = 10: several thousand iterations, so shrinking
    // (every 1000) and the final gradient rebuild are both exercised.
    let set = two_blobs(1500, 5, 0.1, 9);
    let fit = |shrinking| {
        let p = SvmParams {
            c: 10.0,
            shrinking,
            ..SvmParams::default()
        };
        SvmModel::fit(&set, &p).unwrap()
    };
    let (plain, info_plain) = fit(false);
    let (shrunk, info_shrunk) = fit(true);
    assert!(info_plain.converged && info_shrunk.converged);
    assert!(
        info_shrunk.iterations > 2000,
        "{} iterations",
        info_shrunk.iterations
    );
    // The paths differ (the stopping test and ties see only the active
    // set), so the two solutions agree to the stopping tolerance: the same
    // 1e-3 of the decision range as against scikit-learn.
    let (mut worst, mut lo, mut hi) = (0.0f64, f64::INFINITY, f64::NEG_INFINITY);
    for i in 0..set.len() {
        let f = plain.decision_one(set.row(i));
        worst = worst.max((f - shrunk.decision_one(set.row(i))).abs());
        lo = lo.min(f);
        hi = hi.max(f);
    }
    println!(
        "shrinking: {} vs {} iterations, worst |Δf| {worst:.2e}",
        info_shrunk.iterations, info_plain.iterations
    );
    assert!(
        worst <= 1e-3 * (hi - lo),
        "decisions differ by {worst} (range {})",
        hi - lo
    );
}

#[test]
fn one_class_gives_constant_model() {
    let mut set = TrainingSet::new(2);
    for i in 0..5 {
        set.push(&[i as f32, 1.0], true);
    }
    let model = check_finite(&set, &SvmParams::default(), "all in");
    assert_eq!(model.n_support(), 0);
    assert_eq!(model.certainty(model.decision_one(&[9.0, -3.0])), 1.0);
    let mut out = [0.0f32; 3];
    model.predict_soa(&[0.0, 1.0, 2.0, 0.0, 1.0, 2.0], 3, &mut out);
    assert_eq!(out, [1.0; 3]);

    let mut set = TrainingSet::new(2);
    set.push(&[0.0, 0.0], false);
    let model = check_finite(&set, &SvmParams::default(), "all out");
    assert_eq!(model.certainty(model.decision_one(&[0.0, 0.0])), 0.0);

    // An untrained classifier answers "out"; an empty set keeps it so.
    let mut svm = Svm::new(2, SvmParams::default()).unwrap();
    assert_eq!(svm.predict_one(&[0.3, 0.3]), 0.0);
    let report = svm.train(&TrainingSet::new(2));
    assert!(report.converged);
    assert_eq!(svm.predict_one(&[0.3, 0.3]), 0.0);
}

#[test]
fn degenerate_data_stays_finite() {
    let p = SvmParams::default();
    // Every sample duplicated with the opposite label.
    let mut set = TrainingSet::new(2);
    for i in 0..10 {
        let row = [(i as f32) * 0.1, 1.0 - (i as f32) * 0.07];
        set.push(&row, true);
        set.push(&row, false);
    }
    check_finite(&set, &p, "all duplicates, opposite labels");
    // All samples identical (zero variance → γ = 1/n_features).
    let mut set = TrainingSet::new(3);
    for i in 0..8 {
        set.push(&[0.25, 0.25, 0.25], i % 3 == 0);
    }
    let m = check_finite(&set, &p, "identical samples");
    assert_eq!(m.gamma(), 1.0 / 3.0);
    // One constant feature among informative ones.
    let mut set = two_blobs(60, 3, 0.4, 1);
    for i in 0..set.len() {
        set.x[i * 3 + 1] = 7.0;
    }
    check_finite(&set, &p, "constant feature");
    // One sample per class.
    let mut set = TrainingSet::new(2);
    set.push(&[0.0, 0.0], false);
    set.push(&[1.0, 1.0], true);
    let m = check_finite(&set, &p, "1 sample per class");
    assert!(m.decision_one(&[1.0, 1.0]) > 0.0 && m.decision_one(&[0.0, 0.0]) < 0.0);
}

#[test]
fn extreme_parameters_stay_finite_and_terminate() {
    let set = two_blobs(120, 4, 0.1, 2); // heavily overlapping
    for &gamma in &[1e-9, 1e9] {
        for &c in &[1e-6, 1.0, 1e9] {
            let p = SvmParams {
                c,
                gamma: Gamma::Value(gamma),
                max_iter: Some(200_000),
                ..SvmParams::default()
            };
            check_finite(&set, &p, &format!("gamma {gamma:e}, C {c:e}"));
        }
    }
    for &c in &[1e-6, 1e9] {
        let p = SvmParams {
            c,
            max_iter: Some(200_000),
            ..SvmParams::default()
        };
        check_finite(&set, &p, &format!("gamma scale, C {c:e}"));
    }
}

#[test]
fn nan_inputs_give_finite_certainty() {
    let fx = load("xor2d");
    let (model, _) = fit_fixture(&fx);
    let x = [
        f32::NAN,
        0.0,
        f32::INFINITY,
        0.5,
        f32::NEG_INFINITY,
        0.1,
        0.0,
        0.2,
    ];
    let mut out = [0.5f32; 4];
    model.predict_soa(&x, 4, &mut out);
    assert!(out.iter().all(|c| (0.0..=1.0).contains(c)), "{out:?}");
    let c = model.certainty(model.decision_one(&[f32::NAN, 0.0]));
    assert!((0.0..=1.0).contains(&c));
}

#[test]
fn classifier_resumes_and_warm_starts() {
    let full = two_blobs(400, 5, 0.25, 4);
    let params = SvmParams {
        gamma: Gamma::Value(2.0),
        ..SvmParams::default()
    };
    let (cold, _) = SvmModel::fit(&full, &params).unwrap();

    // A zero budget stops at once; the next steps resume to convergence.
    let mut svm = Svm::new(5, params.clone()).unwrap();
    let r = svm.train_step(&full, Duration::ZERO);
    assert!(!r.converged);
    let r = svm.train_step(&full, Duration::from_secs(60));
    assert!(r.converged && r.iterations > 0);
    let again = svm.train_step(&full, Duration::from_secs(60));
    assert!(again.converged);
    assert_eq!(again.iterations, 0, "unchanged converged set needs no work");

    // Train on a prefix, then append: the warm start must reach the cold
    // solution (same KKT tolerance, so decisions agree to ~eps; 1e-2 as in
    // the fixture comparison).
    let mut half = TrainingSet::new(5);
    for i in 0..200 {
        half.push(full.row(i), full.y[i] == 1);
    }
    let mut svm = Svm::new(5, params).unwrap();
    let r1 = svm.train(&half);
    let r2 = svm.train(&full);
    assert!(r1.converged && r2.converged);
    assert_eq!(r2.samples, 400);
    for i in 0..full.len() {
        let (a, b) = (
            svm.model().decision_one(full.row(i)),
            cold.decision_one(full.row(i)),
        );
        assert!((a - b).abs() < 1e-2, "sample {i}: warm {a} vs cold {b}");
    }
    println!(
        "train error {:.3}, {} warm iterations",
        r2.error, r2.iterations
    );

    // An infeasible warm start (yᵀα ≠ 0) is ignored, not trusted.
    let bad_alpha: Vec<f64> = full
        .y
        .iter()
        .map(|&y| if y == 1 { 0.5 } else { 0.0 })
        .collect();
    let (m, info) = SvmModel::fit_warm(&full, svm.params(), Some(&bad_alpha), None).unwrap();
    assert!(info.converged);
    let sum: f64 = info
        .alpha
        .iter()
        .zip(&full.y)
        .map(|(a, &y)| if y == 1 { *a } else { -*a })
        .sum();
    assert!(sum.abs() < 1e-9, "yᵀα = {sum}");
    assert!((m.bias() - cold.bias()).abs() < 1e-2);

    // Non-finite samples are skipped, mismatched sets rejected.
    let mut dirty = full.clone();
    dirty.push(&[f32::NAN, 0.0, 0.0, 0.0, 0.0], true);
    assert_eq!(svm.train(&dirty).samples, 400);
    let r = svm.train(&TrainingSet::new(3));
    assert!(!r.converged);
}

// ---------------------------------------------------------------------------
// Timings (print only):
//   cargo test --test svm -- --ignored --nocapture --test-threads=1
// (one at a time: run in parallel they compete for the cores)
// ---------------------------------------------------------------------------

/// CPU time (user + system) of this process in seconds, from
/// /proc/self/stat (Linux; None elsewhere). On a shared machine wall time
/// includes waiting for a core; CPU time / threads is what dedicated cores
/// would take.
fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are the
    // 14th and 15th fields overall, in clock ticks (USER_HZ = 100 on Linux).
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

#[test]
#[ignore = "timing; run with --ignored --nocapture"]
fn timing_smo_8000() {
    // Well separated (few SVs) and heavily overlapping (thousands of SVs,
    // many at the bound C: the slow case for SMO).
    for (sep, shrinking) in [(0.3f32, true), (0.08, false), (0.08, true)] {
        let set = two_blobs(8000, 11, sep, 5);
        let params = SvmParams {
            shrinking,
            ..SvmParams::default()
        };
        let c0 = process_cpu_s();
        let t = Instant::now();
        let (model, info) = SvmModel::fit(&set, &params).unwrap();
        let cpu = match (c0, process_cpu_s()) {
            (Some(a), Some(b)) => b - a,
            _ => f64::NAN,
        };
        println!(
            "SMO 8000 × 11 (blob separation {sep}, shrinking {shrinking}): wall {:.3} s, CPU {cpu:.2} s \
             (single-threaded), {} iterations, {} SVs, converged {}, train error {:.3}, \
             cache hits/misses {}/{}",
            t.elapsed().as_secs_f64(),
            info.iterations,
            model.n_support(),
            info.converged,
            info.train_error,
            info.cache_hits,
            info.cache_misses
        );
    }
}

#[test]
#[ignore = "timing; run with --ignored --nocapture"]
fn timing_predict_soa_256_cubed() {
    let nf = 11;
    let n = 256 * 256 * 256;
    let mut rng = Pcg64::seed_from_u64(6);
    let x: Vec<f32> = (0..n * nf).map(|_| rng.random::<f32>()).collect();
    let mut out = vec![0.0f32; n];
    for &n_sv in &[100usize, 800] {
        // Decision cost depends only on the SV count: build a model with
        // exactly n_sv random SVs (through serde, which validates it).
        let sv: Vec<f32> = (0..n_sv * nf).map(|_| rng.random::<f32>()).collect();
        let coef: Vec<f64> = (0..n_sv)
            .map(|i| if i % 2 == 0 { 0.5 } else { -0.5 })
            .collect();
        let model: SvmModel = serde_json::from_value(serde_json::json!({
            "n_features": nf,
            "gamma": 12.0 / nf as f64,
            "support_vectors": sv,
            "dual_coef": coef,
            "bias": 0.1,
            "platt_slope": 2.0,
        }))
        .expect("valid model");
        model.predict_soa(&x[..nf * 4096], 4096, &mut out[..4096]); // warm-up

        // Best of 3: the build machine is shared, the minimum is the least
        // disturbed run; CPU time is printed alongside.
        let (mut wall, mut cpu) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..3 {
            let c0 = process_cpu_s();
            let t = Instant::now();
            model.predict_soa(&x, n, &mut out);
            wall = wall.min(t.elapsed().as_secs_f64());
            if let (Some(c0), Some(c1)) = (c0, process_cpu_s()) {
                cpu = cpu.min(c1 - c0);
            }
        }
        let threads = rayon::current_num_threads();
        println!(
            "predict_soa 256³ × {nf} features, {} SVs, {threads} threads: wall {wall:.3} s \
             ({:.2} ns/voxel/SV), CPU {cpu:.2} s (CPU/threads {:.3} s)",
            model.n_support(),
            wall * 1e9 / (n as f64 * model.n_support() as f64),
            cpu / threads as f64
        );
    }
}

#[test]
fn balanced_class_weights_protect_the_minority_class() {
    // 1-D overlapping classes (means 0.3 and 0.7, σ 0.2) at 10:1, as in the
    // MLP's test. Balanced bounds (C·n/(2·n_class)) put the threshold near
    // 0.5, recall Φ(1) ≈ 0.84 for both classes; with one C for all the
    // majority's many margin violations dominate and the minority recall
    // falls to about half. 0.75 separates the two behaviours.
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut uniform = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let mut set = TrainingSet::new(1);
    for i in 0..1100 {
        let label_in = i % 11 == 0;
        let mean = if label_in { 0.7 } else { 0.3 };
        let (u1, u2) = (uniform(), uniform());
        let z = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
        set.push(&[(mean + 0.2 * z) as f32], label_in);
    }
    let recall = |class_weight| {
        let p = SvmParams {
            class_weight,
            ..SvmParams::default()
        };
        let (model, info) = SvmModel::fit(&set, &p).expect("fit");
        assert!(info.converged);
        let (mut hit, mut n) = ([0usize; 2], [0usize; 2]);
        for i in 0..set.len() {
            let c = usize::from(set.y[i] == 1);
            n[c] += 1;
            hit[c] += usize::from((model.decision_one(set.row(i)) > 0.0) == (c == 1));
        }
        (hit[1] as f64 / n[1] as f64, hit[0] as f64 / n[0] as f64)
    };
    let (bal_in, bal_out) = recall(ClassWeight::Balanced);
    let (unw_in, unw_out) = recall(ClassWeight::Unweighted);
    println!(
        "balanced: in {bal_in:.3} out {bal_out:.3}; unweighted: in {unw_in:.3} out {unw_out:.3}"
    );
    assert!(bal_in > 0.75 && bal_out > 0.75, "{bal_in} {bal_out}");
    assert!(unw_in < bal_in, "{unw_in} vs {bal_in}");
}
