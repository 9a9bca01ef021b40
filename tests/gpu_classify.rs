//! GPU preclassification on lavapipe against the CPU reference
//! (`classify::apply::classify_volume`): MLP with weights from push
//! constants, a uniform block and a storage buffer; RBF-SVM with 0 to 5000
//! support vectors; scalar and RGB volumes of every dtype; input subsets,
//! anisotropic spacing, odd dims, 1×1×N columns, NaN/Inf voxels, saturated
//! weights and extreme γ. Validation is on and any message fails the test.
//!
//! Tolerances (max abs certainty difference, GPU vs CPU):
//! * R32F: 1e-4. Both sides compute the same f32 features (the shader marks
//!   the CPU's separate roundings `precise`); the differences left are the
//!   shader's `exp`/`exp2` (Vulkan allows ~3 ulp relative) against the CPU's
//!   polynomials (≤ 1 ulp) and FMA contraction in the dot products, i.e.
//!   relative errors of a few 1e-7 in the logits. For nets and SVMs with
//!   O(1..100) logits and a logistic slope ≤ 1/4 that stays far below 1e-4;
//!   the measured maxima are printed (typically ~1e-6).
//! * R16: 1e-4 + 1/65535: the above plus UNORM16 quantisation (round to
//!   nearest, ≤ 0.5/65535; one full step allowed for a driver that
//!   truncates).

mod common;
mod gpu_support;

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use volpaint::classify::apply::classify_volume;
use volpaint::classify::mlp::{Mlp, MlpParams};
use volpaint::classify::model::AnyClassifier;
use volpaint::features::{FeatureSpec, Inputs, PositionMode};
use volpaint::gpu::classify::GpuClassifyError;
use volpaint::gpu::{
    CertaintyFormat, GpuClassifier, GpuClassifyOptions, GpuContext, ShaderPath, WeightSource,
};
use volpaint::volume::{axis_aligned_affine, Volume, VoxelData};

use gpu_support::{assert_no_validation_messages, context};

const TOL_R32F: f32 = 1e-4;
const TOL_R16: f32 = 1e-4 + 1.0 / 65535.0;

fn rng(seed: u64) -> Pcg64 {
    Pcg64::seed_from_u64(seed)
}

/// A smooth blob plus noise, so gradients and neighbours vary.
fn pattern(dims: [usize; 3], seed: u64) -> Vec<f64> {
    let mut r = rng(seed);
    let c = dims.map(|d| (d as f64 - 1.0) / 2.0);
    let mut out = Vec::with_capacity(dims.iter().product());
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let d2 = [x, y, z]
                    .iter()
                    .zip(c)
                    .zip(dims)
                    .map(|((&p, c), d)| ((p as f64 - c) / d as f64).powi(2))
                    .sum::<f64>();
                out.push((-4.0 * d2).exp() * 0.8 + r.random_range(0.0..0.2));
            }
        }
    }
    out
}

fn volume_u16(dims: [usize; 3], spacing: [f32; 3], seed: u64) -> Volume {
    let v = pattern(dims, seed)
        .iter()
        .map(|&p| (p * 4000.0) as u16)
        .collect();
    Volume::new(
        dims,
        spacing,
        axis_aligned_affine(spacing),
        1,
        VoxelData::U16(v),
    )
    .unwrap()
}

fn volume_u8(dims: [usize; 3], seed: u64) -> Volume {
    let v = pattern(dims, seed)
        .iter()
        .map(|&p| (p * 255.0) as u8)
        .collect();
    Volume::new(
        dims,
        [1.0; 3],
        axis_aligned_affine([1.0; 3]),
        1,
        VoxelData::U8(v),
    )
    .unwrap()
}

fn mlp(n_inputs: usize, hidden: usize, scale: f32, seed: u64) -> AnyClassifier {
    let mut r = rng(seed);
    let mut draw = |n: usize| -> Vec<f32> {
        (0..n)
            .map(|_| r.random_range(-1.0f32..1.0) * scale)
            .collect()
    };
    let w1 = draw(hidden * n_inputs);
    let b1 = draw(hidden);
    let w2 = draw(hidden);
    let b2 = draw(1)[0];
    AnyClassifier::Mlp(
        Mlp::from_weights(n_inputs, &w1, &b1, &w2, b2, MlpParams::default()).unwrap(),
    )
}

/// An SVM with `n_sv` random support vectors in the normalised feature box.
fn svm(n_features: usize, n_sv: usize, gamma: f64, seed: u64) -> AnyClassifier {
    common::random_svm(n_features, n_sv, gamma, seed)
}

fn options(format: CertaintyFormat, weights: WeightSource) -> GpuClassifyOptions {
    GpuClassifyOptions {
        format,
        weights,
        ..GpuClassifyOptions::default()
    }
}

/// Classifies on both devices and checks the difference; returns it.
fn check(
    gpu: &mut GpuClassifier,
    volume: &Volume,
    classifier: &AnyClassifier,
    spec: &FeatureSpec,
    options: &GpuClassifyOptions,
    expected_path: ShaderPath,
    label: &str,
) -> f32 {
    let cpu = classify_volume(classifier.as_classifier(), spec, volume, false).unwrap();
    let out = gpu
        .classify(classifier, spec, options)
        .unwrap_or_else(|e| panic!("{label}: {e}"));
    assert_eq!(out.path, expected_path, "{label}");
    assert_eq!(out.values.len(), cpu.len(), "{label}");
    let mut max = 0.0f32;
    let mut at = 0;
    for (i, (&g, &c)) in out.values.iter().zip(&cpu).enumerate() {
        assert!((0.0..=1.0).contains(&g), "{label}: voxel {i} certainty {g}");
        let d = (g - c).abs();
        if d > max {
            max = d;
            at = i;
        }
    }
    let tol = match options.format {
        CertaintyFormat::R16Unorm => TOL_R16,
        CertaintyFormat::R32Float => TOL_R32F,
    };
    eprintln!(
        "{label}: {:?} {:?}, max |gpu - cpu| = {max:.3e} (voxel {at}), dispatch {:.2} ms",
        out.path,
        options.format,
        out.timing.dispatch_gpu_s.unwrap_or(f64::NAN) * 1e3
    );
    assert!(
        max <= tol,
        "{label}: max diff {max:e} > {tol:e} at voxel {at} (gpu {}, cpu {})",
        out.values[at],
        cpu[at]
    );
    max
}

fn finish(ctx: Arc<GpuContext>, gpu: GpuClassifier) {
    let log = Arc::clone(ctx.validation_log());
    drop((gpu, ctx));
    assert_no_validation_messages(&log);
}

const FORMATS: [CertaintyFormat; 2] = [CertaintyFormat::R32Float, CertaintyFormat::R16Unorm];

#[test]
fn mlp_every_weight_source_matches_cpu() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    // Anisotropic spacing, odd dims.
    let volume = volume_u16([37, 23, 11], [0.7, 1.3, 2.1], 1);
    gpu.upload(&volume).unwrap();
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(1)).unwrap();
    assert_eq!(spec.len(), 11);
    let small = mlp(11, 2, 2.0, 10); // 27 parameters: push constants
    let medium = mlp(11, 8, 2.0, 11); // 105: uniform block
    let large = mlp(11, 64, 1.0, 12); // 833
    for format in FORMATS {
        let auto = options(format, WeightSource::Auto);
        let storage = options(format, WeightSource::Storage);
        check(
            &mut gpu,
            &volume,
            &small,
            &spec,
            &auto,
            ShaderPath::MlpPushConstants,
            "11-2-1 auto",
        );
        check(
            &mut gpu,
            &volume,
            &small,
            &spec,
            &storage,
            ShaderPath::MlpStorage,
            "11-2-1 storage",
        );
        check(
            &mut gpu,
            &volume,
            &medium,
            &spec,
            &auto,
            ShaderPath::MlpUniform,
            "11-8-1 auto",
        );
        check(
            &mut gpu,
            &volume,
            &medium,
            &spec,
            &storage,
            ShaderPath::MlpStorage,
            "11-8-1 storage",
        );
        check(
            &mut gpu,
            &volume,
            &large,
            &spec,
            &auto,
            ShaderPath::MlpUniform,
            "11-64-1 auto",
        );
        check(
            &mut gpu,
            &volume,
            &large,
            &spec,
            &storage,
            ShaderPath::MlpStorage,
            "11-64-1 storage",
        );
    }
    // 5201 parameters: more than the uniform block holds, so auto picks the
    // storage buffer (any hidden size works there).
    let huge = mlp(11, 400, 0.5, 13);
    let auto = options(CertaintyFormat::R32Float, WeightSource::Auto);
    check(
        &mut gpu,
        &volume,
        &huge,
        &spec,
        &auto,
        ShaderPath::MlpStorage,
        "11-400-1 auto",
    );
    let uniform = options(CertaintyFormat::R32Float, WeightSource::Uniform);
    check(
        &mut gpu,
        &volume,
        &small,
        &spec,
        &uniform,
        ShaderPath::MlpUniform,
        "11-2-1 uniform",
    );
    // Forcing push constants for a net that does not fit is an error, not a truncation.
    let push = options(CertaintyFormat::R32Float, WeightSource::PushConstants);
    match gpu.classify(&medium, &spec, &push) {
        Err(GpuClassifyError::Unsupported(m)) => assert!(m.contains("105"), "{m}"),
        other => panic!("expected Unsupported, got {other:?}"),
    }
    finish(ctx, gpu);
}

#[test]
fn mlp_input_subsets_and_world_position() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    let volume = volume_u16([21, 17, 13], [1.5, 0.5, 3.0], 2);
    gpu.upload(&volume).unwrap();
    let r32 = options(CertaintyFormat::R32Float, WeightSource::Auto);
    let cases: [(&str, Inputs); 4] = [
        (
            "value,gradient",
            Inputs::parse("value,gradient", 1).unwrap(),
        ),
        ("neighbors", Inputs::parse("neighbors", 1).unwrap()),
        (
            "gradient,position-mm",
            Inputs::parse("gradient,position-mm", 1).unwrap(),
        ),
        (
            "value,neighbors,position",
            Inputs::parse("value,neighbors,position", 1).unwrap(),
        ),
    ];
    for (k, (name, inputs)) in cases.into_iter().enumerate() {
        let spec = FeatureSpec::for_volume(&volume, inputs).unwrap();
        let net = mlp(spec.len(), 6, 3.0, 20 + k as u64);
        let expected = if spec.len() * 6 + 13 <= 32 {
            ShaderPath::MlpPushConstants
        } else {
            ShaderPath::MlpUniform
        };
        check(&mut gpu, &volume, &net, &spec, &r32, expected, name);
    }
    // All 11 inputs with world-millimetre position.
    let spec =
        FeatureSpec::for_volume(&volume, Inputs::parse("all,position-mm", 1).unwrap()).unwrap();
    assert_eq!(spec.inputs.position, Some(PositionMode::WorldMm));
    let net = mlp(11, 8, 3.0, 29);
    check(
        &mut gpu,
        &volume,
        &net,
        &spec,
        &r32,
        ShaderPath::MlpUniform,
        "all,position-mm",
    );
    finish(ctx, gpu);
}

#[test]
fn rgb_24_features() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    let dims = [19, 13, 7];
    let mut r = rng(3);
    let data: Vec<u8> = pattern(dims, 3)
        .iter()
        .flat_map(|&p| {
            let base = (p * 200.0) as u8;
            [base, base / 2 + r.random_range(0..50u8), 255 - base]
        })
        .collect();
    let volume = Volume::new(
        dims,
        [0.9, 1.0, 1.8],
        axis_aligned_affine([0.9, 1.0, 1.8]),
        3,
        VoxelData::U8(data),
    )
    .unwrap();
    gpu.upload(&volume).unwrap();
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(3)).unwrap();
    assert_eq!(spec.len(), 24);
    let net = mlp(24, 20, 1.0, 30);
    for format in FORMATS {
        check(
            &mut gpu,
            &volume,
            &net,
            &spec,
            &options(format, WeightSource::Auto),
            ShaderPath::MlpUniform,
            "rgb 24-20-1",
        );
        check(
            &mut gpu,
            &volume,
            &net,
            &spec,
            &options(format, WeightSource::Storage),
            ShaderPath::MlpStorage,
            "rgb 24-20-1 storage",
        );
    }
    // Uniform chunks hold 145 records of 7 vec4s: 300 SVs take 3 dispatches.
    let svm24 = svm(24, 300, 0.2, 31);
    check(
        &mut gpu,
        &volume,
        &svm24,
        &spec,
        &options(CertaintyFormat::R32Float, WeightSource::Auto),
        ShaderPath::SvmUniform,
        "rgb svm 300",
    );
    check(
        &mut gpu,
        &volume,
        &svm24,
        &spec,
        &options(CertaintyFormat::R32Float, WeightSource::Storage),
        ShaderPath::SvmStorage,
        "rgb svm 300 storage",
    );
    let subset =
        FeatureSpec::for_volume(&volume, Inputs::parse("neighbors,position", 3).unwrap()).unwrap();
    assert_eq!(subset.len(), 21);
    let net = mlp(21, 5, 2.0, 32);
    check(
        &mut gpu,
        &volume,
        &net,
        &subset,
        &options(CertaintyFormat::R32Float, WeightSource::Auto),
        ShaderPath::MlpUniform,
        "rgb neighbors,position",
    );
    finish(ctx, gpu);
}

#[test]
fn svm_from_one_to_thousands_of_support_vectors() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    let volume = volume_u8([24, 20, 9], 4);
    gpu.upload(&volume).unwrap();
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(1)).unwrap();
    for format in FORMATS {
        let o = options(format, WeightSource::Auto);
        for (n_sv, gamma) in [
            (0usize, 1.0),
            (1, 1.0),
            (10, 1.0),
            (129, 0.5),
            (255, 0.5),
            (5000, 1.0),
        ] {
            let model = svm(11, n_sv, gamma, 40 + n_sv as u64);
            let storage = options(format, WeightSource::Storage);
            check(
                &mut gpu,
                &volume,
                &model,
                &spec,
                &storage,
                ShaderPath::SvmStorage,
                &format!("svm {n_sv} SVs storage"),
            );
            check(
                &mut gpu,
                &volume,
                &model,
                &spec,
                &o,
                ShaderPath::SvmUniform,
                &format!("svm {n_sv} SVs"),
            );
        }
    }
    let subset =
        FeatureSpec::for_volume(&volume, Inputs::parse("value,gradient", 1).unwrap()).unwrap();
    let model = svm(2, 50, 3.0, 49);
    check(
        &mut gpu,
        &volume,
        &model,
        &subset,
        &options(CertaintyFormat::R32Float, WeightSource::Auto),
        ShaderPath::SvmUniform,
        "svm value,gradient",
    );
    finish(ctx, gpu);
}

#[test]
fn svm_extreme_gamma_stays_finite_and_matches() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    let volume = volume_u16([15, 11, 6], [1.0, 1.0, 1.0], 5);
    gpu.upload(&volume).unwrap();
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(1)).unwrap();
    for gamma in [1e-9, 1e9] {
        let model = svm(11, 40, gamma, 50);
        for format in FORMATS {
            check(
                &mut gpu,
                &volume,
                &model,
                &spec,
                &options(format, WeightSource::Auto),
                ShaderPath::SvmUniform,
                &format!("svm gamma {gamma:e}"),
            );
        }
    }
    finish(ctx, gpu);
}

#[test]
fn odd_shapes_and_columns() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    let net = mlp(11, 8, 2.0, 60);
    let o = options(CertaintyFormat::R32Float, WeightSource::Auto);
    for dims in [[181, 217, 9], [1, 1, 37], [1, 29, 1], [5, 1, 1], [1, 1, 1]] {
        let volume = volume_u8(dims, 6);
        gpu.upload(&volume).unwrap();
        let spec = FeatureSpec::for_volume(&volume, Inputs::all(1)).unwrap();
        check(
            &mut gpu,
            &volume,
            &net,
            &spec,
            &o,
            ShaderPath::MlpUniform,
            &format!("{dims:?}"),
        );
        if dims[0] * dims[1] * dims[2] < 100 {
            let model = svm(11, 20, 1.0, 61);
            check(
                &mut gpu,
                &volume,
                &model,
                &spec,
                &o,
                ShaderPath::SvmUniform,
                &format!("{dims:?} svm"),
            );
        }
    }
    finish(ctx, gpu);
}

#[test]
fn f32_nan_inf_and_i16_volumes() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    let dims = [17, 9, 5];
    let mut values: Vec<f32> = pattern(dims, 7)
        .iter()
        .map(|&p| (p * 300.0 - 100.0) as f32)
        .collect();
    for (i, v) in values.iter_mut().enumerate() {
        *v = match i % 23 {
            0 => f32::NAN,
            5 => f32::INFINITY,
            11 => f32::NEG_INFINITY,
            17 => 3e38,
            19 => -3e38,
            _ => *v,
        };
    }
    let volume = Volume::from_f32(dims, [1.0, 2.0, 0.5], values).unwrap();
    gpu.upload(&volume).unwrap();
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(1)).unwrap();
    let o = options(CertaintyFormat::R32Float, WeightSource::Auto);
    check(
        &mut gpu,
        &volume,
        &mlp(11, 8, 2.0, 70),
        &spec,
        &o,
        ShaderPath::MlpUniform,
        "f32 nan/inf mlp",
    );
    check(
        &mut gpu,
        &volume,
        &svm(11, 30, 1.0, 71),
        &spec,
        &o,
        ShaderPath::SvmUniform,
        "f32 nan/inf svm",
    );

    let i16s: Vec<i16> = pattern(dims, 8)
        .iter()
        .map(|&p| (p * 60000.0 - 30000.0) as i16)
        .collect();
    let volume = Volume::new(
        dims,
        [1.0; 3],
        axis_aligned_affine([1.0; 3]),
        1,
        VoxelData::I16(i16s),
    )
    .unwrap();
    gpu.upload(&volume).unwrap();
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(1)).unwrap();
    check(
        &mut gpu,
        &volume,
        &mlp(11, 8, 2.0, 72),
        &spec,
        &o,
        ShaderPath::MlpUniform,
        "i16 mlp",
    );
    finish(ctx, gpu);
}

#[test]
fn saturated_weights_never_give_nan() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    let volume = volume_u8([23, 19, 7], 9);
    gpu.upload(&volume).unwrap();
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(1)).unwrap();
    for (k, hidden) in [2usize, 8].into_iter().enumerate() {
        let net = mlp(11, hidden, 1e4, 80 + k as u64);
        for format in FORMATS {
            let path = if hidden == 2 {
                ShaderPath::MlpPushConstants
            } else {
                ShaderPath::MlpUniform
            };
            check(
                &mut gpu,
                &volume,
                &net,
                &spec,
                &options(format, WeightSource::Auto),
                path,
                &format!("11-{hidden}-1 weights ±1e4"),
            );
        }
    }
    finish(ctx, gpu);
}

#[test]
fn misuse_is_a_clear_error() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    let volume = volume_u8([4, 4, 4], 10);
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(1)).unwrap();
    let net = mlp(11, 2, 1.0, 90);
    let o = GpuClassifyOptions::default();
    assert!(matches!(
        gpu.classify(&net, &spec, &o),
        Err(GpuClassifyError::NoVolume)
    ));
    gpu.upload(&volume).unwrap();
    let wrong = mlp(10, 2, 1.0, 91);
    assert!(matches!(
        gpu.classify(&wrong, &spec, &o),
        Err(GpuClassifyError::Features(_))
    ));
    let big_group = GpuClassifyOptions {
        local_size: [64, 64, 64],
        ..o
    };
    assert!(gpu.classify(&net, &spec, &big_group).is_err());
    finish(ctx, gpu);
}

/// Not a pass/fail test: GPU vs CPU timings.
/// `VOLPAINT_BENCH_DIMS=256 cargo test --release --test gpu_classify bench -- --ignored --nocapture`
#[test]
#[ignore = "timing report, run explicitly"]
fn bench_report() {
    let ctx = context();
    let side: usize = std::env::var("VOLPAINT_BENCH_DIMS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(128);
    let models: Vec<volpaint::gpu::bench::BenchModel> = match std::env::var("VOLPAINT_BENCH_MODELS")
    {
        Ok(s) if s == "mlp" => volpaint::gpu::bench::STANDARD_MODELS[..3].to_vec(),
        Ok(s) if s == "svm" => volpaint::gpu::bench::STANDARD_MODELS[3..].to_vec(),
        Ok(s) if s.starts_with("hidden=") => s["hidden=".len()..]
            .split(',')
            .filter_map(|h| h.parse().ok())
            .map(|hidden| volpaint::gpu::bench::BenchModel::Mlp {
                hidden,
                weights: WeightSource::Auto,
            })
            .collect(),
        _ => volpaint::gpu::bench::STANDARD_MODELS.to_vec(),
    };
    let with_cpu = std::env::var_os("VOLPAINT_BENCH_NO_CPU").is_none();
    let rows = volpaint::gpu::bench::bench_gpu(
        &ctx,
        [side; 3],
        std::env::var("VOLPAINT_BENCH_INPUTS")
            .ok()
            .and_then(|s| Inputs::parse(&s, 1).ok())
            .unwrap_or(Inputs::all(1)),
        &models,
        &bench_options(),
        with_cpu,
    )
    .unwrap();
    eprintln!(
        "{}",
        volpaint::gpu::bench::format_rows(&ctx.adapter().name, &rows)
    );
    let log = Arc::clone(ctx.validation_log());
    drop(ctx);
    assert_no_validation_messages(&log);
}

/// `VOLPAINT_BENCH_LOCAL=x,y,z` overrides the workgroup size.
fn bench_options() -> GpuClassifyOptions {
    let mut o = GpuClassifyOptions::default();
    if let Ok(s) = std::env::var("VOLPAINT_BENCH_LOCAL") {
        let v: Vec<u32> = s.split(',').filter_map(|t| t.trim().parse().ok()).collect();
        if let [x, y, z] = v[..] {
            o.local_size = [x, y, z];
        }
    }
    o
}

/// `volpaint classify --device gpu` end to end on lavapipe: the same
/// certainties as `--device cpu` (R32F: within TOL_R32F), and the device that
/// ran is named.
#[test]
fn cli_classify_on_the_gpu_matches_cpu() {
    gpu_support::init(); // pins lavapipe in this process's environment
    let exe = env!("CARGO_BIN_EXE_volpaint");
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name);
    let run = |args: &[&std::ffi::OsStr]| {
        let out = std::process::Command::new(exe).args(args).output().unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(out.status.success(), "volpaint {args:?} failed:\n{text}");
        text
    };
    let os = |s: &str| std::ffi::OsString::from(s);
    let p = |s: &str| path(s).into_os_string();
    run(&[
        &os("phantom"),
        &os("--out"),
        &p("ph"),
        &os("--size"),
        &os("24"),
    ]);
    run(&[
        &os("train"),
        &os("--volume"),
        &p("ph/phantom.nii.gz"),
        &os("--labels"),
        &p("ph/labels.nii.gz"),
        &os("--classifier"),
        &os("mlp"),
        &os("--out"),
        &p("model.json"),
    ]);
    let classify = |device: &str, out: &str| {
        run(&[
            &os("classify"),
            &os("--model"),
            &p("model.json"),
            &os("--volume"),
            &p("ph/phantom.nii.gz"),
            &os("--out"),
            &p(out),
            &os("--device"),
            &os(device),
            &os("--certainty-format"),
            &os("r32f"),
        ])
    };
    let gpu_text = classify("gpu", "gpu.nii");
    assert!(gpu_text.contains("device: gpu (llvmpipe"), "{gpu_text}");
    let cpu_text = classify("cpu", "cpu.nii");
    assert!(cpu_text.contains("device: cpu"), "{cpu_text}");
    let auto_text = classify("auto", "auto.nii");
    // Only a CPU Vulkan driver here: auto keeps the faster CPU path and says why.
    assert!(auto_text.contains("device: cpu (auto"), "{auto_text}");
    let floats = |name: &str| -> Vec<f32> {
        let bytes = std::fs::read(path(name)).unwrap();
        // Single-file NIfTI-1: the float32 payload starts at vox_offset.
        let vox_offset = f32::from_le_bytes(bytes[108..112].try_into().unwrap()) as usize;
        bytes[vox_offset..]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    };
    let (g, c) = (floats("gpu.nii"), floats("cpu.nii"));
    assert_eq!(g.len(), c.len());
    assert!(!g.is_empty());
    let max = g
        .iter()
        .zip(&c)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    eprintln!("cli: max |gpu - cpu| = {max:.3e} over {} values", g.len());
    assert!(max <= TOL_R32F, "cli gpu vs cpu: {max:e}");
}

/// GPU time may exceed the wall time it lies within only through the two
/// clocks disagreeing: timestampPeriod is nominal (1% covers any real
/// oscillator's drift many times over) and each timestamp is quantised to one
/// tick (a few per step; 0.1 ms covers it).
const GPU_WITHIN_WALL_REL: f64 = 0.01;
const GPU_WITHIN_WALL_ABS_S: f64 = 1e-4;

/// Upload, dispatch and readback each report GPU timestamp seconds
/// (lavapipe has timestamps) that are positive and within the wall time.
#[test]
fn timing_reports_gpu_timestamps_within_wall_time() {
    let ctx = context();
    let has_timestamps = ctx.adapter().timestamp_valid_bits > 0;
    if std::env::var_os("VOLPAINT_REAL_GPU").is_none() {
        assert!(has_timestamps, "lavapipe reports timestamps");
    }
    let mut gpu = GpuClassifier::new(&ctx);
    let volume = volume_u16([37, 23, 11], [1.0, 1.0, 1.0], 40);
    let wall_upload_s = {
        let start = std::time::Instant::now();
        let reported = gpu.upload(&volume).unwrap();
        let outer = start.elapsed().as_secs_f64();
        assert!(reported > 0.0 && reported <= outer, "{reported} vs {outer}");
        reported
    };
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(1)).unwrap();
    let net = mlp(11, 8, 2.0, 41);
    let out = gpu
        .classify(
            &net,
            &spec,
            &options(CertaintyFormat::R32Float, WeightSource::Auto),
        )
        .unwrap();
    let t = out.timing;
    eprintln!("{t:?}");
    assert_eq!(t.upload_wall_s, wall_upload_s);
    for (what, gpu_s, wall_s) in [
        ("upload", t.upload_gpu_s, t.upload_wall_s),
        ("dispatch", t.dispatch_gpu_s, t.dispatch_wall_s),
        ("readback", t.readback_gpu_s, t.readback_wall_s),
    ] {
        assert!(wall_s > 0.0, "{what}: {t:?}");
        match gpu_s {
            None => assert!(!has_timestamps, "{what}: no GPU time: {t:?}"),
            Some(gpu_s) => {
                assert!(gpu_s > 0.0, "{what}: {t:?}");
                assert!(
                    gpu_s <= wall_s * (1.0 + GPU_WITHIN_WALL_REL) + GPU_WITHIN_WALL_ABS_S,
                    "{what}: GPU time above wall time: {t:?}"
                );
            }
        }
    }
    finish(ctx, gpu);
}
