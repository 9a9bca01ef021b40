//! Progressive rendering (gpu::progressive) on lavapipe with validation
//! on: the full-quality level is the non-progressive frame itself, and each
//! reduced level, upscaled, keeps the structure of the full frame (SSIM ≥
//! 0.9 on the phantom, PRE and POST). `render --budget-ms` says which level
//! it used.

mod gpu_support;

use volpaint::classify::mlp::{Mlp, MlpParams};
use volpaint::classify::model::AnyClassifier;
use volpaint::features::{FeatureSpec, Inputs};
use volpaint::gpu::progressive::{upscale, LEVELS};
use volpaint::gpu::raycast::{Material, RayCaster, RenderSettings};
use volpaint::gpu::{GpuClassifyOptions, OrbitCamera, WeightSource};
use volpaint::volume::phantom::{generate, PhantomParams};

/// Brain-like tissue: the normalised value and its neighbours above 0.5.
fn model(n: usize) -> AnyClassifier {
    let mut w1 = vec![0.0f32; 2 * n];
    w1[0] = 6.0;
    w1[2..8].fill(1.0);
    let mlp = Mlp::from_weights(
        n,
        &w1,
        &[-6.0, 0.0],
        &[8.0, 0.0],
        -4.0,
        MlpParams::default(),
    )
    .expect("weights");
    AnyClassifier::Mlp(mlp)
}

#[test]
fn reduced_levels_keep_the_structure_and_full_is_the_plain_frame() {
    let ctx = gpu_support::context();
    let phantom = generate(&PhantomParams {
        size: 48,
        ..PhantomParams::default()
    })
    .unwrap();
    let vol = phantom.volume;
    let spec = FeatureSpec::for_volume(&vol, Inputs::all(1)).unwrap();
    let net = model(spec.len());
    let (mut caster, mut classifier) = gpu_support::caster_and_classifier(&ctx, &vol);
    let material = Material {
        max_opacity: 0.4,
        ..Material::new([1.0, 0.6, 0.3])
    };
    let full = RenderSettings {
        width: 192,
        height: 192,
        camera: OrbitCamera::new(30.0, 20.0, 3.0),
        ..RenderSettings::default()
    };
    let mut certainty = classifier
        .classify_to_image(&net, &spec, &GpuClassifyOptions::default())
        .unwrap();
    let pre = |caster: &mut RayCaster, s: &RenderSettings, c: &mut _| {
        caster.render_pre(&mut [c], None, &[material], s).unwrap()
    };
    let plain = pre(&mut caster, &full, &mut certainty.image);
    // Level 0 is the non-progressive frame: the same settings, the same image.
    assert_eq!(LEVELS[0].apply(&full), full);
    let refined = pre(&mut caster, &LEVELS[0].apply(&full), &mut certainty.image);
    assert_eq!(refined.rgba, plain.rgba);
    let covered = plain.rgba.chunks_exact(4).filter(|p| p[3] > 8).count();
    assert!(covered * 10 > 192 * 192, "only {covered} pixels drawn");
    for level in &LEVELS[1..] {
        let s = level.apply(&full);
        let reduced = pre(&mut caster, &s, &mut certainty.image);
        assert_eq!((reduced.width, reduced.height), (s.width, s.height));
        let d = upscale(&reduced, full.width, full.height)
            .diff(&plain, 8.0 / 255.0)
            .unwrap();
        println!(
            "PRE {}: SSIM {:.4}, mean {:.4}, max {:.3}",
            level.label(),
            d.ssim,
            d.mean,
            d.max
        );
        assert!(d.ssim >= 0.9, "{}: SSIM {}", level.label(), d.ssim);
    }
    // POST at the cheapest level against its full frame.
    let post_full = caster
        .render_post(&[&net], &spec, &[material], &full, WeightSource::Auto)
        .unwrap();
    let cheapest = LEVELS[LEVELS.len() - 1];
    let post_reduced = caster
        .render_post(
            &[&net],
            &spec,
            &[material],
            &cheapest.apply(&full),
            WeightSource::Auto,
        )
        .unwrap();
    let d = upscale(&post_reduced, full.width, full.height)
        .diff(&post_full, 8.0 / 255.0)
        .unwrap();
    println!(
        "POST {}: SSIM {:.4}, mean {:.4}",
        cheapest.label(),
        d.ssim,
        d.mean
    );
    assert!(d.ssim >= 0.9, "POST: SSIM {}", d.ssim);
    drop(certainty);
    drop(classifier);
    drop(caster);
    gpu_support::assert_no_validation_messages(ctx.validation_log());
}

/// `render --budget-ms`: the level it chose is said, the PNG has --size.
#[test]
fn render_with_a_budget_says_its_level_and_keeps_the_size() {
    gpu_support::init();
    let dir = tempfile::tempdir().unwrap();
    let bin = env!("CARGO_BIN_EXE_volpaint");
    let p = |name: &str| dir.path().join(name).to_string_lossy().into_owned();
    let run = |args: &[&str]| {
        let o = std::process::Command::new(bin).args(args).output().unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(o.status.success(), "{args:?}: {text}");
        text
    };
    run(&["phantom", "--out", &p("."), "--size", "32"]);
    run(&[
        "train",
        "--volume",
        &p("phantom.nii.gz"),
        "--labels",
        &p("labels.nii.gz"),
        "--out",
        &p("m.json"),
    ]);
    let base = [
        "render",
        "--model",
        &p("m.json"),
        "--volume",
        &p("phantom.nii.gz"),
        "--size",
        "96x80",
    ];
    // A budget no frame meets: the cheapest level, upscaled to --size.
    let (cheap, full) = (p("cheap.png"), p("full.png"));
    let mut args = base.to_vec();
    args.extend(["--budget-ms", "0.001", "--out", &cheap]);
    let text = run(&args);
    assert!(
        text.contains("budget 0 ms: level 3 (¼ res · 2× step)"),
        "{text}"
    );
    assert!(text.contains("96×80 upscaled from 24×20"), "{text}");
    let img = image::open(&cheap).unwrap();
    assert_eq!((img.width(), img.height()), (96, 80));
    // A generous one: full quality.
    let mut args = base.to_vec();
    args.extend(["--budget-ms", "100000", "--out", &full]);
    let text = run(&args);
    assert!(text.contains("level 0 (full)"), "{text}");
    // Nonsense is refused with a clear message.
    let o = std::process::Command::new(bin)
        .args(base)
        .args(["--budget-ms=-5", "--out", &p("x.png")])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--budget-ms must be"),
        "{err}"
    );
}
