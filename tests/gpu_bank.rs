//! The feature bank filtered on the GPU (gpu::bank) against the CPU's
//! (features::bank), and bank models preclassified on the GPU against
//! `classify_volume`, on lavapipe with validation (synchronisation
//! included where the layer has it) on: any message fails the test.
//!
//! Tolerances, in normalised feature units (features lie in [−0.5, 1.5]):
//! * smooth, gradient magnitude, Laplacian, DoG in R32F: 1e-6. The shaders
//!   use the CPU's kernels, tap order and separate roundings, so these are
//!   the CPU's bits up to `sqrt` (gradient magnitude: Vulkan allows a few
//!   ulp) times the normalisation's scale;
//! * Hessian and structure-tensor eigenvalues: 2e-4. The GPU rotates
//!   (cyclic Jacobi, f32) where the CPU uses the closed form in f64; both
//!   are within a few 1e-7 of the largest matrix entry, which the
//!   normalisation (scale ≈ 1 / the feature's 1–99 % range) enlarges:
//!   near-degenerate structure tensors have small ranges (measured: ~2e-5);
//! * storage: + 1/65535 for RGBA16 UNORM (half a step of 2/65535), + 2⁻¹⁰
//!   for RGBA16F (one ulp at |v| < 2: lavapipe's conversion truncates).
//!
//! Certainty (random MLPs on the paper's inputs + bank): 1e-4 in R32F, as
//! for the paper's inputs (tests/gpu_classify.rs): the feature errors
//! above enter through the first layer (|w| ≤ 1 over ≤ 40 inputs, only
//! eigenvalue features carry errors above 1e-6, and each logistic has a
//! slope ≤ 1/4). An SVM (γ = 0.05, Σ|α| ≤ 300, Platt slope 2.5) on bank
//! features stored in 16 bits: 1e-4 (RGBA16 UNORM, feature error ≤ 1.5e-5)
//! and 2e-3 (RGBA16F, ≤ 9.8e-4), about twice the feature error: the
//! certainty's slope in any feature stays below 1 for this model (measured
//! 4.6e-7 and 2.1e-5).

mod common;
mod gpu_support;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use volpaint::classify::apply::classify_volume;
use volpaint::classify::model::AnyClassifier;
use volpaint::features::{BankGroup, BankPlanes, BankSpec, FeatureSpec, Inputs, PositionMode};
use volpaint::gpu::bank::{BankFormat, BankMemory, BankOptions, BankPacking};
use volpaint::gpu::classify::GpuClassifyError;
use volpaint::gpu::{CertaintyFormat, GpuClassifier, GpuClassifyOptions, ShaderPath, WeightSource};
use volpaint::volume::{axis_aligned_affine, Volume, VoxelData};

use gpu_support::{assert_no_validation_messages, context};

const TOL_EXACT: f32 = 1e-6;
const TOL_EIGEN: f32 = 2e-4;
const TOL_CERTAINTY: f32 = 1e-4;
const TOL_SVM_R16: f32 = 1e-4;
const TOL_SVM_R16F: f32 = 2e-3;

fn storage_tolerance(format: BankFormat) -> f32 {
    match format {
        BankFormat::R32Float => 0.0,
        BankFormat::R16Unorm => 1.0 / 65535.0,
        BankFormat::R16Float => 1.0 / 1024.0,
    }
}

/// A smooth blob, a ramp and noise, so every filter has something to see.
fn volume(dims: [usize; 3], spacing: [f32; 3], channels: usize, seed: u64) -> Volume {
    let mut r = Pcg64::seed_from_u64(seed);
    let c = dims.map(|d| (d as f64 - 1.0) / 2.0);
    let mut data = Vec::with_capacity(dims.iter().product::<usize>() * channels);
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let d2: f64 = [x, y, z]
                    .iter()
                    .zip(c)
                    .zip(dims)
                    .map(|((&p, c), d)| ((p as f64 - c) / d as f64).powi(2))
                    .sum();
                for ch in 0..channels {
                    let v = (-5.0 * d2).exp() * 0.7
                        + 0.1 * (x as f64 / dims[0] as f64) * (ch + 1) as f64
                        + r.random_range(0.0..0.15);
                    data.push((v * 250.0).clamp(0.0, 255.0) as u8);
                }
            }
        }
    }
    Volume::new(
        dims,
        spacing,
        axis_aligned_affine(spacing),
        channels,
        VoxelData::U8(data),
    )
    .unwrap()
}

fn bank_spec(vol: &Volume, groups: &[BankGroup], scales: &[f32], inputs: Inputs) -> FeatureSpec {
    let bank = BankSpec::new(groups, scales).unwrap();
    FeatureSpec::for_volume_with_bank(vol, inputs, Some(bank))
        .unwrap()
        .0
}

/// Max |a − b| over two equally long value lists.
fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

fn no_inputs() -> Inputs {
    Inputs {
        value: false,
        gradient: false,
        neighbors: false,
        position: None,
    }
}

/// Max |GPU − CPU| per feature, checked against the tolerances; returns
/// (max over exact features, max over eigenvalue features).
fn compare_bank(
    gpu: &mut GpuClassifier,
    spec: &FeatureSpec,
    vol: &Volume,
    format: BankFormat,
) -> (f32, f32) {
    compare_bank_with(
        gpu,
        spec,
        vol,
        BankOptions {
            format,
            tiled: None,
        },
    )
}

fn compare_bank_with(
    gpu: &mut GpuClassifier,
    spec: &FeatureSpec,
    vol: &Volume,
    options: BankOptions,
) -> (f32, f32) {
    let format = options.format;
    let (features, images) = gpu.bank_features(spec, options).expect("GPU bank");
    let cpu = BankPlanes::for_volume(spec, vol).expect("CPU bank");
    let names = spec.bank.as_ref().unwrap().names(spec.channels);
    assert_eq!(features.len(), names.len());
    assert_eq!(cpu.len(), names.len());
    let planned = BankMemory::plan(
        spec.bank.as_ref().unwrap(),
        spec.channels,
        vol.dims(),
        format,
    );
    assert_eq!(images.memory, planned);
    let (mut exact, mut eigen) = (0.0f32, 0.0f32);
    for (f, name) in names.iter().enumerate() {
        let diff = features[f]
            .iter()
            .zip(cpu.plane(f))
            .map(|(g, c)| {
                assert!(g.is_finite(), "{name}: GPU value {g}");
                (g - c).abs()
            })
            .fold(0.0f32, f32::max);
        let is_eigen = name.starts_with("hess") || name.starts_with("st");
        let tol = if is_eigen { TOL_EIGEN } else { TOL_EXACT } + storage_tolerance(format);
        assert!(
            diff <= tol,
            "{name} ({format:?}): max |GPU - CPU| {diff} > {tol}"
        );
        if is_eigen {
            eigen = eigen.max(diff);
        } else {
            exact = exact.max(diff);
        }
    }
    (exact, eigen)
}

#[test]
fn every_group_matches_the_cpu_on_an_anisotropic_grid() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    // 70 voxels along y: 20 mm there has a radius of 69 taps, past the
    // shared-memory apron, so both conv paths run; x and z clamp theirs.
    let vol = volume([37, 70, 21], [0.8, 1.0, 2.5], 1, 1);
    gpu.upload(&vol).unwrap();
    let spec = bank_spec(&vol, &BankGroup::ALL, &[0.7, 1.6, 3.5, 20.0], no_inputs());
    for format in BankFormat::ALL {
        let (exact, eigen) = compare_bank(&mut gpu, &spec, &vol, format);
        println!(
            "{}: max |GPU - CPU| {exact:.2e} (filters), {eigen:.2e} (eigenvalues)",
            format.name()
        );
    }
    // Both z/y pass variants, whatever the adapter picks by default.
    for tiled in [true, false] {
        let options = BankOptions {
            format: BankFormat::R32Float,
            tiled: Some(tiled),
        };
        compare_bank_with(&mut gpu, &spec, &vol, options);
    }
    assert_no_validation_messages(ctx.validation_log());
}

#[test]
fn rgb_banks_smooth_each_channel_and_filter_the_luminance() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    let vol = volume([24, 19, 17], [1.0, 1.0, 1.0], 3, 2);
    gpu.upload(&vol).unwrap();
    let spec = bank_spec(&vol, &BankGroup::ALL, &[1.0, 2.5], no_inputs());
    // 3 smoothed channels + 9 luminance features per scale: 3 images each.
    let packing = BankPacking::new(spec.bank.as_ref().unwrap(), 3);
    assert_eq!((packing.slots_per_scale, packing.images_per_scale), (12, 3));
    compare_bank(&mut gpu, &spec, &vol, BankFormat::R32Float);
    assert_no_validation_messages(ctx.validation_log());
}

/// Weights in [-1, 1) (the certainty tolerance above assumes |w| ≤ 1).
fn random_mlp(n_inputs: usize, hidden: usize, seed: u64) -> AnyClassifier {
    common::random_mlp_scaled(n_inputs, hidden, 1.0, seed)
}

#[test]
fn bank_mlps_classify_as_the_cpu() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    let vol = volume([33, 29, 23], [0.9, 0.9, 1.8], 1, 3);
    gpu.upload(&vol).unwrap();
    let cases = [
        // The default bank with the paper's value (`bank`).
        (
            crate_default_groups(),
            vec![0.7, 1.0, 1.6, 3.5, 5.0],
            Inputs {
                value: true,
                gradient: false,
                neighbors: false,
                position: None,
            },
            8,
            WeightSource::Auto,
        ),
        // Every paper input beside two groups, storage weights.
        (
            vec![BankGroup::StructureTensor, BankGroup::Dog],
            vec![1.2, 4.0],
            Inputs::all(1),
            12,
            WeightSource::Storage,
        ),
        // The bank alone with position (grid), a uniform block.
        (
            vec![BankGroup::Smooth, BankGroup::Laplacian],
            vec![2.0],
            Inputs {
                value: false,
                gradient: false,
                neighbors: false,
                position: Some(PositionMode::Grid),
            },
            4,
            WeightSource::Uniform,
        ),
    ];
    for (i, (groups, scales, inputs, hidden, weights)) in cases.into_iter().enumerate() {
        let spec = bank_spec(&vol, &groups, &scales, inputs);
        let model = random_mlp(spec.len(), hidden, 10 + i as u64);
        let cpu = classify_volume(model.as_classifier(), &spec, &vol, false).unwrap();
        let options = GpuClassifyOptions {
            format: CertaintyFormat::R32Float,
            weights,
            bank: BankOptions {
                format: BankFormat::R32Float,
                tiled: None,
            },
            ..GpuClassifyOptions::default()
        };
        let out = gpu.classify(&model, &spec, &options).expect("GPU classify");
        let diff = max_diff(&out.values, &cpu);
        println!(
            "case {i}: {} inputs, {:?}: max |GPU - CPU| certainty {diff:.2e}, bank {:.1} ms wall",
            spec.len(),
            out.path,
            out.timing.bank_wall_s * 1e3
        );
        assert!(diff <= TOL_CERTAINTY, "case {i}: {diff}");
        assert!(out.bank_memory.is_some() && out.timing.bank_wall_s > 0.0);
    }
    assert_no_validation_messages(ctx.validation_log());
}

#[test]
fn bank_svms_classify_as_the_cpu_in_every_format() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    let vol = volume([29, 26, 21], [1.0, 1.0, 1.5], 1, 5);
    gpu.upload(&vol).unwrap();
    let inputs = Inputs {
        value: true,
        gradient: false,
        neighbors: false,
        position: None,
    };
    let spec = bank_spec(&vol, &crate_default_groups(), &[0.7, 1.6, 3.5], inputs);
    // 300 support vectors of 19 inputs: several uniform chunks.
    let model = common::random_svm(spec.len(), 300, 0.05, 7);
    let cpu = classify_volume(model.as_classifier(), &spec, &vol, false).unwrap();
    for (format, tol) in [
        (BankFormat::R32Float, TOL_CERTAINTY),
        (BankFormat::R16Unorm, TOL_SVM_R16),
        (BankFormat::R16Float, TOL_SVM_R16F),
    ] {
        let options = GpuClassifyOptions {
            format: CertaintyFormat::R32Float,
            bank: BankOptions {
                format,
                tiled: None,
            },
            ..GpuClassifyOptions::default()
        };
        let out = gpu.classify(&model, &spec, &options).expect("GPU classify");
        assert_eq!(out.path, ShaderPath::SvmUniform);
        let diff = max_diff(&out.values, &cpu);
        println!(
            "SVM, bank in {}: max |GPU - CPU| certainty {diff:.2e}",
            format.name()
        );
        assert!(diff <= tol, "{format:?}: {diff} > {tol}");
    }
    assert_no_validation_messages(ctx.validation_log());
}

fn crate_default_groups() -> Vec<BankGroup> {
    volpaint::features::DEFAULT_GROUPS.to_vec()
}

#[test]
fn banks_past_the_binding_limit_are_refused_clearly() {
    let ctx = context();
    let mut gpu = GpuClassifier::new(&ctx);
    let vol = volume([12, 10, 9], [1.0; 3], 1, 4);
    gpu.upload(&vol).unwrap();
    // 10 features per scale → 3 images per scale; 6 scales need 18 > 16.
    let spec = bank_spec(
        &vol,
        &BankGroup::ALL,
        &[1.0, 1.5, 2.0, 3.0, 4.0, 5.0],
        no_inputs(),
    );
    let model = random_mlp(spec.len(), 4, 1);
    match gpu.classify(&model, &spec, &GpuClassifyOptions::default()) {
        Err(GpuClassifyError::Unsupported(why)) => {
            assert!(
                why.contains("18 feature images") && why.contains("--device cpu"),
                "{why}"
            )
        }
        other => panic!("expected a clear refusal, got {other:?}"),
    }
    assert_no_validation_messages(ctx.validation_log());
}

/// POST of a bank MLP samples the bank's images trilinearly per ray
/// sample; PRE interpolates the certainty of the voxels. For a model that
/// varies smoothly with its (smooth, Gaussian-filtered) inputs the two
/// images agree closely, as for the paper's inputs (tests/raycast.rs).
/// The 40³ phantom and a bank of `groups` at 1.5 and 3 mm beside the value
/// (the POST tests' scene).
fn phantom_with_bank(groups: &[BankGroup]) -> (Volume, FeatureSpec) {
    use volpaint::volume::phantom::{generate, PhantomParams};
    let vol = generate(&PhantomParams {
        size: 40,
        ..PhantomParams::default()
    })
    .unwrap()
    .volume;
    let inputs = Inputs {
        value: true,
        ..no_inputs()
    };
    let spec = bank_spec(&vol, groups, &[1.5, 3.0], inputs);
    (vol, spec)
}

#[test]
fn post_samples_the_bank_per_ray_sample() {
    use volpaint::gpu::raycast::{Material, RenderSettings};
    use volpaint::gpu::OrbitCamera;
    let ctx = context();
    let (vol, spec) =
        phantom_with_bank(&[BankGroup::Smooth, BankGroup::Laplacian, BankGroup::Hessian]);
    let model = random_mlp(spec.len(), 6, 21);
    let (mut caster, mut classifier) = gpu_support::caster_and_classifier(&ctx, &vol);
    let material = Material {
        max_opacity: 0.3,
        ..Material::new([1.0, 0.6, 0.3])
    };
    let mut settings = RenderSettings {
        width: 96,
        height: 96,
        camera: OrbitCamera::new(30.0, 20.0, 3.0),
        ..RenderSettings::default()
    };
    settings.shading.enabled = false;
    let mut certainty = classifier
        .classify_to_image(&model, &spec, &GpuClassifyOptions::default())
        .unwrap();
    let pre = caster
        .render_pre(&mut [&mut certainty.image], None, &[material], &settings)
        .unwrap();
    assert_eq!(caster.planned_bank_bytes(&spec) as u64, {
        let b = spec.bank.as_ref().unwrap();
        BankMemory::plan(b, 1, vol.dims(), BankFormat::default()).images_bytes
    });
    let post = caster
        .render_post(&[&model], &spec, &[material], &settings, WeightSource::Auto)
        .unwrap();
    let bank_bytes = caster.bank_bytes();
    assert_eq!(bank_bytes, caster.planned_bank_bytes(&spec));
    // Rendering again reuses the filtered images (and the pipeline; each
    // POST pipeline takes lavapipe ~30 s to build): the same frame.
    let again = caster
        .render_post(&[&model], &spec, &[material], &settings, WeightSource::Auto)
        .unwrap();
    let covered = post.rgba.chunks_exact(4).filter(|p| p[3] > 8).count();
    assert!(covered * 5 > 96 * 96, "only {covered} pixels drawn");
    assert_eq!(caster.bank_bytes(), bank_bytes);
    let d = pre.diff(&post, 8.0 / 255.0).unwrap();
    let same = post.diff(&again, 1.0 / 255.0).unwrap();
    println!(
        "bank PRE vs POST: mean {:.4} max {:.4}, {} of {} pixels over 8/255, SSIM {:.4}; {covered} pixels drawn",
        d.mean,
        d.max,
        d.pixels_over,
        96 * 96,
        d.ssim,
    );
    assert_eq!(same.max, 0.0);
    assert!(d.mean < 2.0 / 255.0 && d.ssim > 0.9, "{d:?}");
    // An SVM on bank inputs has no POST shader: a clear refusal.
    let svm = common::random_svm(spec.len(), 10, 0.1, 3);
    match caster.render_post(&[&svm], &spec, &[material], &settings, WeightSource::Auto) {
        Err(e) => assert!(e.to_string().contains("--mode pre"), "{e}"),
        Ok(_) => panic!("POST of a bank SVM should be refused"),
    }
    drop(certainty);
    drop(classifier);
    drop(caster);
    assert_no_validation_messages(ctx.validation_log());
}

/// POST skipping for a bank MLP: the per-brick bounds take the bank's
/// slots from its images as the GPU stored them (read back once), so the
/// skipped bricks are certified empty and the frame is the plain frame to
/// within one step of 1/255; the background's bricks are skipped.
#[test]
fn post_skipping_with_a_bank_leaves_the_image_unchanged() {
    use volpaint::classify::mlp::{Mlp, MlpParams};
    use volpaint::gpu::raycast::{Material, RenderSettings, BRICK_VOXELS};
    use volpaint::gpu::{BrickRanges, FullBricks, OrbitCamera};
    let ctx = context();
    let (vol, spec) = phantom_with_bank(&[BankGroup::Smooth, BankGroup::Laplacian]);
    // Certainty high where the value and its 1.5 mm smoothing are bright:
    // σ(8 σ(20 (value + smooth) − 12) − 4), under 0.02 in the background.
    let names = spec.names();
    let smooth = names
        .iter()
        .position(|n| n.contains("smooth"))
        .expect("a smooth feature");
    let value = names
        .iter()
        .position(|n| n == "value")
        .expect("the value input");
    let n = spec.len();
    let mut w1 = vec![0.0f32; 2 * n];
    w1[value] = 20.0;
    w1[smooth] = 20.0;
    w1[n + smooth] = 0.5;
    let mlp = Mlp::from_weights(
        n,
        &w1,
        &[-12.0, 0.0],
        &[8.0, 0.5],
        -4.25,
        MlpParams::default(),
    )
    .unwrap();
    let model = AnyClassifier::Mlp(mlp);
    let (mut caster, classifier) = gpu_support::caster_and_classifier(&ctx, &vol);
    drop(classifier);
    let material = Material {
        max_opacity: 0.3,
        ..Material::new([1.0, 0.6, 0.3])
    };
    let settings = RenderSettings {
        width: 80,
        height: 80,
        camera: OrbitCamera::new(30.0, 20.0, 3.0),
        ..RenderSettings::default()
    };
    let ranges = BrickRanges::new(&vol, BRICK_VOXELS).unwrap();
    // Built before any POST frame: the bounds filter the bank themselves.
    let occ = caster
        .build_post_occupancy(&ranges, &[&model], &spec, FullBricks::NeighbourShading)
        .unwrap();
    let counts = occ.brick_counts(&[material]);
    assert!(counts.empty > 0 && counts.mixed > 0, "{counts:?}");
    assert_eq!(counts.full, 0, "a bank model marks no full bricks");
    let plain = caster
        .render_post(&[&model], &spec, &[material], &settings, WeightSource::Auto)
        .unwrap();
    assert!(
        plain.coverage() > 200,
        "only {} pixels drawn",
        plain.coverage()
    );
    let skipped = caster
        .render_post_with(
            &[&model],
            &spec,
            &[material],
            &settings,
            WeightSource::Auto,
            Some(&occ),
        )
        .unwrap();
    // Frame::diff's max is the worst channel difference over 255.
    let worst = plain.diff(&skipped, 1.0 / 255.0).unwrap().max * 255.0;
    println!("bank POST skipping: {counts:?}, worst channel difference {worst:.0}/255");
    assert!(worst <= 1.0 + 1e-9, "{worst}");
    // The ranges are read back once per bank: a second build reuses them.
    let again = caster
        .build_post_occupancy(&ranges, &[&model], &spec, FullBricks::Off)
        .unwrap();
    assert_eq!(again.brick_counts(&[material]), counts);
    drop(occ);
    drop(again);
    drop(caster);
    assert_no_validation_messages(ctx.validation_log());
}
