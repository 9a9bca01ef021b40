//! The speed/accuracy sweep and "model only what the scene requires":
//! `volpaint bench --quick` writes valid JSON/CSV/PNG with the expected rows
//! (CPU and, on lavapipe, GPU-PRE/POST), input pruning drops inputs that
//! carry no information and keeps the informative ones, support-vector
//! pruning keeps Dice, and brick-restricted classification gives the same
//! numbers as the whole-volume pass.

mod gpu_support;

use std::process::Command;
use volpaint::paint::phantom_strokes;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use volpaint::bench::sweep::{run_sweep, SweepGrid, SweepInput, SweepOptions, SweepRow};
use volpaint::classify::apply::classify_volume;
use volpaint::classify::metrics::{certainty_to_mask, dice};
use volpaint::classify::mlp::MlpParams;
use volpaint::classify::model::AnyClassifier;
use volpaint::classify::prune::{self, InputGroup, PaintSplit, PruneOptions};
use volpaint::classify::region::{classify_bricks, BrickGrid};
use volpaint::classify::svm::{Svm, SvmParams};
use volpaint::classify::train::LearnerChoice;
use volpaint::features::{FeatureSpec, Inputs};
use volpaint::paint::{LabelVolume, PaintSession, LABEL_OUT};
use volpaint::volume::phantom::{self, PhantomParams, Tissue};
use volpaint::volume::CuttingPlane;
use volpaint::volume::{axis_aligned_affine, Volume, VoxelData};

fn painted_phantom(size: usize) -> (Volume, LabelVolume, Vec<bool>) {
    let ph = phantom::generate(&PhantomParams {
        size,
        ..PhantomParams::default()
    })
    .expect("phantom");
    let mut paint = PaintSession::for_volume(&ph.volume);
    for s in &phantom_strokes(&ph) {
        paint.apply(s).expect("stroke");
    }
    let truth = ph.truth_mask(Tissue::Brain);
    (ph.volume, paint.into_labels(), truth)
}

#[test]
fn quick_bench_writes_json_csv_and_png() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (json, csv, png) = (
        dir.path().join("sweep.json"),
        dir.path().join("sweep.csv"),
        dir.path().join("pareto.png"),
    );
    let out = Command::new(env!("CARGO_BIN_EXE_volpaint"))
        .args(["bench", "--quick", "--repeats", "1", "--json"])
        .arg(&json)
        .arg("--csv")
        .arg(&csv)
        .arg("--plot")
        .arg(&png)
        .output()
        .expect("run volpaint");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "bench failed: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The quick grid: MLP hidden 2 and 8 on all inputs, MLP and SVM on value
    // only, MLP and SVM on a small feature bank, one SVM (C 1, γ scale) on
    // all inputs and that SVM cut to half its support vectors.
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&json).expect("json")).expect("valid JSON");
    let rows = report["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 8, "{stdout}");
    let count = |f: &dyn Fn(&serde_json::Value) -> bool| rows.iter().filter(|r| f(r)).count();
    assert_eq!(count(&|r| r["learner"] == "mlp"), 4);
    assert_eq!(count(&|r| r["learner"] == "svm"), 4);
    assert_eq!(count(&|r| r["inputs"] == "value"), 2);
    // The bank rows: value plus smooth and LoG at 1 and 3 mm, 5 inputs,
    // labelled by their configuration, filtering included in the cost.
    let bank = |r: &serde_json::Value| r["inputs"] == "value+smooth+laplacian @ 1/3 mm";
    assert_eq!(count(&bank), 2, "{stdout}");
    assert!(rows.iter().filter(|r| bank(r)).all(|r| r["features"] == 5));
    assert!(
        stdout.contains("value+smooth+laplacian @ 1/3 mm"),
        "{stdout}"
    );
    assert!(rows.iter().all(|r| r["path"] == "cpu"));
    for r in rows {
        let acc = r["accuracy"].as_f64().expect("accuracy");
        assert!((0.0..=1.0).contains(&acc), "{r}");
        assert_eq!(r["accuracy_kind"], "dice");
        assert!(r["cost_s"].as_f64().expect("cost") > 0.0);
    }
    assert!(rows.iter().any(|r| r["pareto"] == true));
    for key in [
        "learners",
        "prune_mlp",
        "prune_svm",
        "smallest_hidden",
        "sv_prune",
        "region",
    ] {
        assert!(!report[key].is_null(), "{key} missing");
    }
    let points = report["learners"]["points"].as_array().expect("points");
    assert!(points.iter().any(|p| p["learner"] == "mlp"));
    assert!(points.iter().any(|p| p["learner"] == "svm"));

    let csv = std::fs::read_to_string(&csv).expect("csv");
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 1 + rows.len());
    let columns = lines[0].split(',').count();
    assert_eq!(columns, 23);
    // Every quoted field is free of commas, so a plain split counts fields.
    assert!(
        lines.iter().all(|l| l.split(',').count() == columns),
        "{csv}"
    );

    let img = image::open(&png).expect("PNG decodes").to_rgb8();
    assert_eq!(img.dimensions(), (960, 640));
    // Something besides the white background was drawn.
    let non_white = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
    assert!(non_white > 1000, "{non_white} drawn pixels");
}

#[test]
fn quick_sweep_with_gpu_paths_on_lavapipe() {
    let ctx = gpu_support::context();
    let (volume, labels, truth) = painted_phantom(32);
    let input = SweepInput {
        name: "phantom 32".into(),
        volume: &volume,
        labels: &labels,
        truth: Some(&truth),
        material: 1,
    };
    let options = SweepOptions {
        grid: SweepGrid::quick(1),
        repeats: 1,
        gpu: Some(ctx.clone()),
        tolerance: 0.01,
        target: None,
        verbose: false,
    };
    let report = run_sweep(&input, &options).expect("sweep");
    gpu_support::assert_no_validation_messages(ctx.validation_log());
    let is_bank = |r: &&SweepRow| r.inputs.contains('@');
    // The bank's MLP and SVM, GPU-PRE (the bank filtered on the GPU): the
    // same Dice as their CPU rows to well under 1 % (RGBA16 UNORM features
    // ≤ 1.5e-5 and R16 certainty from the CPU's, tests/gpu_bank.rs).
    let bank_gpu: Vec<_> = report
        .rows
        .iter()
        .filter(|r| r.path == "gpu-pre" && is_bank(r))
        .collect();
    assert_eq!(bank_gpu.len(), 2, "{bank_gpu:#?}");
    for r in &bank_gpu {
        let cpu = report
            .rows
            .iter()
            .find(|c| c.path == "cpu" && c.inputs == r.inputs && c.learner == r.learner)
            .expect("the CPU row of the bank model");
        assert!((r.accuracy - cpu.accuracy).abs() < 0.01, "{r:?} vs {cpu:?}");
        assert!(r.classify_s.expect("classify time") > 0.0 && r.render_ms.is_none());
        assert!(r.gpu_bytes.expect("GPU bytes") > volume.voxel_count());
    }
    // The bank's MLP, GPU-POST: the bank's images sampled per ray sample,
    // the CPU row's Dice, the bank's images counted in its memory, and an
    // image close to PRE's (same structure; POST classifies interpolated
    // features).
    let bank_post: Vec<_> = report
        .rows
        .iter()
        .filter(|r| r.path == "gpu-post" && is_bank(r))
        .collect();
    assert_eq!(bank_post.len(), 1, "{bank_post:#?}");
    let r = bank_post[0];
    let cpu = report
        .rows
        .iter()
        .find(|c| c.path == "cpu" && c.inputs == r.inputs && c.learner == r.learner)
        .expect("the CPU row of the bank MLP");
    assert_eq!(r.accuracy, cpu.accuracy);
    assert!(r.render_ms.expect("frame time") > 0.0 && r.classify_s.is_none());
    let pre_bytes = bank_gpu
        .iter()
        .find(|p| p.learner == r.learner)
        .and_then(|p| p.gpu_bytes)
        .expect("PRE bytes");
    // The quick grid's bank (value, smooth, Laplacian at 1 and 3 mm): one
    // RGBA16 image, 8 bytes a voxel, beside the volume and its normals.
    let post_bytes = r.gpu_bytes.expect("GPU bytes");
    eprintln!("GPU-POST bank row: {post_bytes} bytes (PRE {pre_bytes})");
    assert!(post_bytes >= 8 * volume.voxel_count() + volume.voxel_count());
    assert!(r.pre_post_diff_mean.expect("diff") < 0.1, "{r:?}");
    let gpu: Vec<_> = report
        .rows
        .iter()
        .filter(|r| r.path != "cpu" && !is_bank(r))
        .collect();
    // MLP hidden 8: PRE R16, PRE R32F, POST; the SVM: PRE R16.
    assert_eq!(gpu.len(), 4, "{gpu:#?}");
    let cpu_mlp8 = report
        .rows
        .iter()
        .find(|r| r.path == "cpu" && r.hidden == Some(8) && r.features == 11)
        .expect("CPU MLP 8");
    for r in &gpu {
        assert!(r.render_ms.expect("render time") > 0.0);
        assert!(r.gpu_bytes.expect("GPU bytes") > volume.voxel_count());
    }
    for r in gpu
        .iter()
        .filter(|r| r.path == "gpu-pre" && r.hidden == Some(8))
    {
        // R16 certainty differs from the CPU's by ≤ 1/65535 + 1e-4 (see
        // BENCHMARKS.md), which flips at most voxels within that distance of
        // the 0.5 threshold: Dice agrees to well under 1 %.
        assert!(
            (r.accuracy - cpu_mlp8.accuracy).abs() < 0.01,
            "{} vs {}",
            r.accuracy,
            cpu_mlp8.accuracy
        );
    }
    let r32 = gpu
        .iter()
        .find(|r| r.certainty_format.as_deref() == Some("r32_float") && r.hidden == Some(8))
        .expect("R32F row");
    // R16 vs R32F storage: certainty differs by ≤ 0.5/65535, far below one
    // 8-bit step of the frame; allow 2/255 for rounding at the steps.
    assert!(r32.pre_post_diff_max.expect("diff") <= 2.0 / 255.0 + 1e-9);
    let post = gpu.iter().find(|r| r.path == "gpu-post").expect("POST row");
    // PRE interpolates certainty, POST classifies interpolated features:
    // different images by design, but the same structure.
    assert!(post.pre_post_diff_mean.expect("diff") < 0.1);
    assert_eq!(report.auto_path.len(), 3);
}

/// A 24³ volume of 2³-voxel cells, each randomly "in" (value ≈ 180) or
/// "out" (≈ 80), and paint on random voxels of both classes everywhere.
/// Value and neighbours are informative; position carries nothing (the
/// classes are spread uniformly) and neither does the gradient (every voxel
/// is on a cell border and the next cell's class is random for both).
fn cell_volume(position_informative: bool) -> (Volume, LabelVolume) {
    let n = 24;
    let mut rng = Pcg64::seed_from_u64(7);
    let cells: Vec<bool> = (0..(n / 2) * (n / 2) * (n / 2))
        .map(|_| rng.random_bool(0.5))
        .collect();
    let mut data = Vec::with_capacity(n * n * n);
    let mut labels = vec![0u8; n * n * n];
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let i = (z * n + y) * n + x;
                let is_in = if position_informative {
                    x < n / 2
                } else {
                    cells[((z / 2) * (n / 2) + y / 2) * (n / 2) + x / 2]
                };
                let v: f32 = if position_informative {
                    // Value is pure noise; only the position tells.
                    rng.random_range(0.0..255.0)
                } else {
                    (if is_in { 180.0 } else { 80.0 }) + rng.random_range(-20.0..20.0)
                };
                data.push(v as u8);
                if rng.random_bool(0.15) {
                    labels[i] = if is_in { 2 } else { LABEL_OUT };
                }
            }
        }
    }
    let spacing = [1.0; 3];
    let volume = Volume::new(
        [n; 3],
        spacing,
        axis_aligned_affine(spacing),
        1,
        VoxelData::U8(data),
    )
    .expect("volume");
    (
        volume,
        LabelVolume::from_data([n; 3], labels).expect("labels"),
    )
}

#[test]
fn pruning_drops_noise_inputs_and_keeps_informative_ones() {
    let options = PruneOptions {
        tolerance: 0.02,
        time_classify: false,
        ..PruneOptions::default()
    };
    let mlp = LearnerChoice::Mlp(MlpParams::default());
    let (volume, labels) = cell_volume(false);
    for learner in [&mlp, &LearnerChoice::Svm(SvmParams::default())] {
        let s = prune::suggest_inputs(&volume, &labels, 1, Inputs::all(1), learner, &options)
            .expect("suggestion");
        println!("{}", s.summary());
        assert!(s.inputs.position.is_none(), "{}", s.summary());
        assert!(!s.inputs.gradient, "{}", s.summary());
        assert!(s.inputs.value || s.inputs.neighbors, "{}", s.summary());
        assert!(s.accuracy >= s.baseline_accuracy - s.tolerance);
        assert!(s.baseline_accuracy > 0.9, "{}", s.summary());
        // Value alone separates the classes: shuffling it (or, if the net
        // leans on the correlated neighbours, them) must hurt; shuffling
        // position must not matter much.
        let drop = |g: InputGroup| {
            s.importance
                .iter()
                .find(|i| i.group == g)
                .map(|i| i.accuracy_drop)
                .expect("importance")
        };
        assert!(drop(InputGroup::Value).max(drop(InputGroup::Neighbours)) > 0.05);
        assert!(drop(InputGroup::Position) < 0.05);
    }
    // The reverse scene: only position is informative, and it is kept.
    let (volume, labels) = cell_volume(true);
    let s = prune::suggest_inputs(&volume, &labels, 1, Inputs::all(1), &mlp, &options)
        .expect("suggestion");
    println!("{}", s.summary());
    assert!(s.inputs.position.is_some(), "{}", s.summary());
    assert!(s.accuracy > 0.9, "{}", s.summary());
}

#[test]
fn support_vector_pruning_keeps_dice_within_tolerance() {
    let (volume, labels, truth) = painted_phantom(48);
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(1)).expect("spec");
    let split = PaintSplit::new(&labels, 1, Some(4000), 0.3, 11).expect("split");
    let train = prune::training_set(&spec, &volume, &split.train).expect("train");
    let held = prune::training_set(&spec, &volume, &split.held_out).expect("held out");
    let (svm, _) = prune::fit(&LearnerChoice::Svm(SvmParams::default()), &train).expect("fit");
    let AnyClassifier::Svm(svm) = svm else {
        panic!("not an SVM")
    };
    let _ = held;
    let tolerance = 0.01;
    let r = prune::prune_support_vectors(
        svm.model(),
        &prune::voxel_sample(&spec, &volume, 3000, 1).expect("fit sample"),
        &prune::voxel_sample(&spec, &volume, 10_000, 2).expect("reference sample"),
        tolerance,
    )
    .expect("prune");
    println!(
        "kept {} of {} SVs: agreement {:.4}; {:?}",
        r.kept, r.original, r.agreement, r.candidates
    );
    assert!(r.agreement >= 1.0 - tolerance);
    assert!(r.kept < r.original, "nothing pruned");
    let dice_of = |svm: &Svm| {
        let c = classify_volume(svm, &spec, &volume, false).expect("classify");
        dice(&certainty_to_mask(&c, 0.5), &truth)
    };
    let full = dice_of(&svm);
    let pruned = dice_of(&Svm::from_model(r.model.clone(), SvmParams::default()).expect("svm"));
    println!("Dice full {full:.4}, pruned {pruned:.4}");
    // The reduced model's "in" voxels agree with the full model's to Dice
    // ≥ 1 − tolerance on a voxel sample; on the whole volume (sampling
    // error) against the truth that moves Dice by about the tolerance:
    // allow twice it.
    assert!(pruned >= full - 2.0 * tolerance, "{pruned} vs {full}");
}

#[test]
fn brick_classification_matches_the_whole_volume() {
    let (volume, labels, _) = painted_phantom(40);
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(1)).expect("spec");
    let set =
        volpaint::paint::gather_samples(&labels, &volume, &spec, 1, Some(2000)).expect("samples");
    let (mlp, _) = prune::fit(&LearnerChoice::Mlp(MlpParams::default()), &set).expect("fit");
    let reference = classify_volume(mlp.as_classifier(), &spec, &volume, false).expect("ref");
    // Bricks of 12 do not divide 40: the last bricks are clipped.
    let grid = BrickGrid::new(volume.dims(), 12);
    let spacing = volume.spacing_mm();
    let plane = CuttingPlane::axis(0, 17.0 * spacing[0], true);
    let kept = grid.kept_by_planes(spacing, &[plane]);
    let mut out = vec![-1.0f32; volume.voxel_count()];
    let n = classify_bricks(mlp.as_classifier(), &spec, &volume, &grid, &kept, &mut out)
        .expect("bricks");
    let [nx, ny, _] = volume.dims();
    let mut expected = 0;
    for (i, (&o, &r)) in out.iter().zip(&reference).enumerate() {
        let (x, y, z) = (i % nx, (i / nx) % ny, i / (nx * ny));
        if kept[grid.brick_of(x, y, z)] {
            expected += 1;
            // Same features, same batched code path: identical bits.
            assert_eq!(o.to_bits(), r.to_bits(), "voxel {i}");
        } else {
            assert_eq!(o, -1.0, "voxel {i} outside the kept bricks was written");
        }
        // Every voxel on the kept side of the plane is in a kept brick.
        if (x as f32 + 0.5) >= 17.0 {
            assert!(kept[grid.brick_of(x, y, z)]);
        }
    }
    assert_eq!(n, expected);
    assert!(n < volume.voxel_count());
}

#[test]
fn prune_cli_prints_a_suggestion() {
    let dir = tempfile::tempdir().expect("tempdir");
    let json = dir.path().join("prune.json");
    let out = Command::new(env!("CARGO_BIN_EXE_volpaint"))
        .args(["prune", "--size", "32", "--classifier", "svm", "--json"])
        .arg(&json)
        .output()
        .expect("run volpaint");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("RBF-SVM") && stdout.contains("support vectors"),
        "{stdout}"
    );
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&json).expect("json")).expect("valid JSON");
    assert!(v["inputs"]["features"].as_u64().expect("features") >= 1);
    assert!(v["support_vectors"]["kept"].as_u64().expect("kept") >= 1);
    let bad = Command::new(env!("CARGO_BIN_EXE_volpaint"))
        .args(["prune", "--size", "32", "--tolerance=-1"])
        .output()
        .expect("run volpaint");
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--tolerance"));
}
