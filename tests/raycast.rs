//! Ray caster on lavapipe with validation (any message fails): transparency
//! of an empty classification, cutting planes, PRE vs POST, weight sources,
//! reference images. `VOLPAINT_UPDATE_REFERENCE=1` rewrites the references
//! under tests/reference/ (commit them); on a mismatch the actual frame and
//! a diff image are written under target/tmp/raycast/.
mod gpu_support;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use volpaint::classify::mlp::{Mlp, MlpParams};
use volpaint::classify::model::AnyClassifier;
use volpaint::features::{FeatureSpec, Inputs};
use volpaint::gpu::{
    Frame, FullBricks, GpuClassifier, GpuClassifyOptions, GpuContext, Material, OrbitCamera,
    PipelineWait, PostFetch, RayCaster, RenderError, RenderSettings, Shading, SlicerPlanes,
    Staging, WeightSource, DEFAULT_STAGING_BYTES,
};
use volpaint::volume::phantom::{generate, PhantomParams};
use volpaint::volume::CuttingPlane;
use volpaint::volume::{Volume, VoxelData};

const N_FEATURES: usize = 11; // value, gradient, 6 neighbours, 3 position

/// An 11-2-1 MLP (27 weights: fits push constants). Hidden unit 0 is a
/// logistic of `sharpness × (mean of value and neighbour mean − 0.55)`;
/// hidden unit 1 a gentle ramp along pos-x, so position matters too.
/// Certainty ≈ σ(6 h0 + 2 h1 − 4): high inside bright tissue.
fn model(sharpness: f32) -> AnyClassifier {
    model_at(sharpness, 0.55)
}

/// [`model`] with hidden unit 0's threshold at `threshold` (normalised
/// value; 0.15 takes in all tissue but the background).
fn model_at(sharpness: f32, threshold: f32) -> AnyClassifier {
    let mut w1 = vec![0.0f32; 2 * N_FEATURES];
    w1[0] = 0.5 * sharpness; // value
                             // The six neighbours n-x .. n+z.
    w1[2..8].fill(0.5 * sharpness / 6.0);
    w1[N_FEATURES + 8] = 6.0; // pos-x
    let b1 = [-threshold * sharpness, -3.0];
    let mlp = Mlp::from_weights(
        N_FEATURES,
        &w1,
        &b1,
        &[6.0, 2.0],
        -4.0,
        MlpParams::default(),
    )
    .expect("valid weights");
    AnyClassifier::Mlp(mlp)
}

/// Certainty σ(−20) ≈ 2e-9 everywhere: below every ramp.
fn empty_model() -> AnyClassifier {
    let mlp = Mlp::from_weights(
        N_FEATURES,
        &[0.0; 2 * N_FEATURES],
        &[0.0, 0.0],
        &[0.0, 0.0],
        -20.0,
        MlpParams::default(),
    )
    .expect("valid weights");
    AnyClassifier::Mlp(mlp)
}

fn phantom(size: usize) -> (Volume, FeatureSpec) {
    let phantom = generate(&PhantomParams {
        size,
        ..PhantomParams::default()
    })
    .expect("phantom");
    let spec = FeatureSpec::for_volume(&phantom.volume, Inputs::all(1)).expect("spec");
    assert_eq!(spec.len(), N_FEATURES);
    (phantom.volume, spec)
}

fn material() -> Material {
    Material {
        max_opacity: 0.3,
        ..Material::new([1.0, 0.6, 0.3])
    }
}

fn settings(size: u32) -> RenderSettings {
    RenderSettings {
        width: size,
        height: size,
        camera: OrbitCamera::new(30.0, 20.0, 3.0),
        ..RenderSettings::default()
    }
}

struct Scene {
    ctx: Arc<GpuContext>,
    volume: Volume,
    spec: FeatureSpec,
    caster: RayCaster,
    classifier: GpuClassifier,
}

impl Scene {
    /// `model`'s certainty of the scene's volume, classified on the CPU
    /// (the values the viewer uploads under a CPU Vulkan driver).
    fn cpu_certainty(&self, model: &AnyClassifier) -> Vec<f32> {
        volpaint::classify::apply::classify_volume(
            model.as_classifier(),
            &self.spec,
            &self.volume,
            false,
        )
        .expect("classify")
    }

    fn new(size: usize) -> Scene {
        let ctx = gpu_support::context();
        let (volume, spec) = phantom(size);
        let mut caster = RayCaster::new(&ctx).expect("ray caster");
        caster.upload_volume(&volume).expect("upload");
        let mut classifier = GpuClassifier::new(&ctx);
        classifier.upload(&volume).expect("upload");
        Scene {
            ctx,
            volume,
            spec,
            caster,
            classifier,
        }
    }

    fn pre(&mut self, model: &AnyClassifier, settings: &RenderSettings) -> Frame {
        let mut certainty = self
            .classifier
            .classify_to_image(model, &self.spec, &GpuClassifyOptions::default())
            .expect("classify");
        self.caster
            .render_pre(&mut [&mut certainty.image], None, &[material()], settings)
            .expect("render pre")
    }

    fn post(&mut self, model: &AnyClassifier, settings: &RenderSettings, w: WeightSource) -> Frame {
        self.caster
            .render_post(&[model], &self.spec, &[material()], settings, w)
            .expect("render post")
    }

    fn finish(self) {
        drop(self.caster);
        drop(self.classifier);
        gpu_support::assert_no_validation_messages(self.ctx.validation_log());
    }
}

#[test]
fn empty_classification_is_fully_transparent() {
    let mut scene = Scene::new(32);
    let s = settings(64);
    let empty = empty_model();
    for frame in [
        scene.pre(&empty, &s),
        scene.post(&empty, &s, WeightSource::Auto),
    ] {
        assert!(frame.rgba.iter().all(|&b| b == 0), "non-zero pixels");
    }
    // The same view with a real model is not empty (the test can fail).
    assert!(scene.pre(&model(4.0), &s).coverage() > 100);
    // A CPU certainty volume of zeros, uploaded, renders transparent too.
    let zeros = vec![0.0f32; scene.volume.voxel_count()];
    let mut image = scene.caster.upload_certainty(&zeros).expect("upload");
    let frame = scene
        .caster
        .render_pre(&mut [&mut image], None, &[material()], &s)
        .expect("render");
    assert!(frame.rgba.iter().all(|&b| b == 0));
    drop(image);
    scene.finish();
}

/// Shaded PRE reads material 0's certainty from the shading texture's
/// alpha (packed once per certainty contents): rewriting the same image,
/// or rendering another one, must show the new values, not stale ones.
#[test]
fn pre_shading_texture_follows_the_certainty() {
    let mut scene = Scene::new(32);
    let s = settings(64);
    assert!(s.shading.enabled);
    let options = GpuClassifyOptions::default();
    let mut a = scene
        .classifier
        .classify_to_image(&model(4.0), &scene.spec, &options)
        .expect("classify");
    let first = scene
        .caster
        .render_pre(&mut [&mut a.image], None, &[material()], &s)
        .expect("render");
    assert!(first.coverage() > 100);
    // The same image overwritten with zeros (R16: 2 bytes per voxel).
    let version = a.image.contents_version();
    let zeros = vec![0u8; a.image.byte_len()];
    Staging::new(&scene.ctx, DEFAULT_STAGING_BYTES)
        .upload_image_3d(&mut a.image, &zeros)
        .expect("upload zeros");
    assert_ne!(a.image.contents_version(), version);
    let cleared = scene
        .caster
        .render_pre(&mut [&mut a.image], None, &[material()], &s)
        .expect("render");
    assert!(cleared.rgba.iter().all(|&b| b == 0), "stale certainty");
    // Another image with the first values: the first frame again.
    let mut b = scene
        .classifier
        .classify_to_image(&model(4.0), &scene.spec, &options)
        .expect("classify");
    let again = scene
        .caster
        .render_pre(&mut [&mut b.image], None, &[material()], &s)
        .expect("render");
    assert_eq!(again.rgba, first.rgba);
    drop((a, b));
    scene.finish();
}

/// Front view (azimuth 0, elevation 0): the eye lies on the plane x =
/// centre, which projects onto the image's vertical centre line; keeping
/// x ≥ centre must leave the right half (even width: no pixel centre on the
/// line) bit-identical and the left half empty.
#[test]
fn cutting_plane_removes_exactly_its_half() {
    let mut scene = Scene::new(32);
    let size = 64u32;
    let mut s = settings(size);
    s.camera = OrbitCamera::new(0.0, 0.0, 3.0);
    let m = model(4.0);
    let box_x = scene.volume.dims()[0] as f32 * scene.volume.spacing_mm()[0];
    let mut clipped_settings = s.clone();
    clipped_settings.planes = vec![CuttingPlane::axis(0, 0.5 * box_x, true)];
    let full_pre = scene.pre(&m, &s);
    let clipped_pre = scene.pre(&m, &clipped_settings);
    let full_post = scene.post(&m, &s, WeightSource::Auto);
    let clipped_post = scene.post(&m, &clipped_settings, WeightSource::Auto);
    for (full, clipped) in [(full_pre, clipped_pre), (full_post, clipped_post)] {
        let mut left_full = 0;
        for (i, (a, b)) in full
            .rgba
            .chunks_exact(4)
            .zip(clipped.rgba.chunks_exact(4))
            .enumerate()
        {
            let x = i as u32 % size;
            if x < size / 2 {
                left_full += usize::from(a[3] > 0);
                assert_eq!(b, [0, 0, 0, 0], "pixel {i} on the removed side");
            } else {
                assert_eq!(a, b, "pixel {i} on the kept side changed");
            }
        }
        assert!(left_full > 100, "the removed half had content");
    }
    scene.finish();
}

/// Skipped bricks hold no sample with opacity > 0 (their maximum
/// certainty, apron included, is at or below the ramp start), so empty-space
/// skipping must not change a single pixel, with one material or two.
/// Frames in flight: three frames (PRE and POST, two views) submitted
/// before any is read back, then finished out of order, equal the frames
/// rendered one at a time; the certainty image they read is dropped while
/// they are pending (its destruction is deferred, and validation with
/// synchronisation stays silent). A fourth pending frame
/// takes the oldest's slot, and finishing that one is then a clear error.
#[test]
fn frames_in_flight_match_frames_rendered_one_at_a_time() {
    let mut scene = Scene::new(32);
    let near = settings(64);
    let far = RenderSettings {
        camera: OrbitCamera::new(-60.0, 10.0, 4.0),
        ..settings(64)
    };
    let mlp = model(4.0);
    let expected = [
        scene.pre(&mlp, &near),
        scene.pre(&mlp, &far),
        scene.post(&mlp, &near, WeightSource::Storage),
    ];
    let mut certainty = scene
        .classifier
        .classify_to_image(&mlp, &scene.spec, &GpuClassifyOptions::default())
        .expect("classify");
    let caster = &mut scene.caster;
    let first = caster
        .submit_pre(&mut [&mut certainty.image], None, &[material()], &near)
        .expect("submit");
    let second = caster
        .submit_pre(&mut [&mut certainty.image], None, &[material()], &far)
        .expect("submit");
    let third = caster
        .submit_post_with(
            &[&mlp],
            &scene.spec,
            &[material()],
            &near,
            WeightSource::Storage,
            None,
        )
        .expect("submit");
    assert!(first.submission() < second.submission() && second.submission() < third.submission());
    drop(certainty);
    let got_second = caster.finish(second).expect("finish");
    let got_third = caster.finish(third).expect("finish");
    let got_first = caster.finish(first).expect("finish");
    for (name, got, want) in [
        ("PRE near", &got_first, &expected[0]),
        ("PRE far", &got_second, &expected[1]),
        ("POST near", &got_third, &expected[2]),
    ] {
        assert!(want.coverage() > 100, "{name}: the view shows the phantom");
        assert_eq!(got.rgba, want.rgba, "{name}: in flight vs one at a time");
    }
    assert_ne!(got_first.rgba, got_second.rgba, "the two views differ");

    // Four pending frames with three slots: the oldest slot is reused.
    let mut certainty = scene
        .classifier
        .classify_to_image(&mlp, &scene.spec, &GpuClassifyOptions::default())
        .expect("classify");
    let caster = &mut scene.caster;
    let mut pending: Vec<_> = (0..4)
        .map(|_| {
            caster
                .submit_pre(&mut [&mut certainty.image], None, &[material()], &near)
                .expect("submit")
        })
        .collect();
    let newest = pending.split_off(1);
    let oldest = pending.pop().expect("oldest");
    let stale = caster.finish(oldest);
    assert!(stale.is_err(), "the overwritten frame is refused");
    for frame in newest {
        assert_eq!(caster.finish(frame).expect("finish").rgba, expected[0].rgba);
    }
    drop(certainty);
    scene.finish();
}

#[test]
fn empty_space_skipping_leaves_the_image_unchanged() {
    let mut scene = Scene::new(48);
    let mut s = settings(96);
    s.planes = vec![CuttingPlane::axis(2, 20.0, false)];
    let options = GpuClassifyOptions::default();
    let mut a = scene
        .classifier
        .classify_to_image(&model(4.0), &scene.spec, &options)
        .expect("classify");
    let mut b = scene
        .classifier
        .classify_to_image(&model(400.0), &scene.spec, &options)
        .expect("classify");
    let second = Material {
        ramp_lo: 0.6,
        ..Material::new([0.2, 0.4, 1.0])
    };
    let one = [material()];
    let two = [material(), second];
    for materials in [&one[..], &two[..]] {
        let mut images: Vec<&mut volpaint::gpu::Image3d> = vec![&mut a.image, &mut b.image];
        images.truncate(materials.len());
        let occupancy = scene.caster.build_occupancy(&mut images).expect("grid");
        let plain = scene
            .caster
            .render_pre(&mut images, None, materials, &s)
            .expect("render");
        let skipped = scene
            .caster
            .render_pre(&mut images, Some(&occupancy), materials, &s)
            .expect("render");
        assert!(plain.coverage() > 1000);
        assert_eq!(plain.rgba, skipped.rgba, "{} material(s)", materials.len());
    }
    drop((a, b));
    scene.finish();
}

/// The occupancy grid assembled from per-material brick bounds of host
/// certainty values (the viewer's path when it classifies on the CPU)
/// equals the compute pass's grid from the same values uploaded, for one
/// and two materials, and renders the same image. A 45³ phantom: bricks
/// clipped at the far faces.
#[test]
fn occupancy_from_host_bounds_equals_the_compute_pass() {
    let mut scene = Scene::new(45);
    let s = settings(80);
    let values = [
        scene.cpu_certainty(&model(4.0)),
        scene.cpu_certainty(&model_at(40.0, 0.3)),
    ];
    let mut a = scene.caster.upload_certainty(&values[0]).expect("upload");
    let mut b = scene.caster.upload_certainty(&values[1]).expect("upload");
    let two = [
        material(),
        Material {
            ramp_lo: 0.6,
            ..Material::new([0.2, 0.4, 1.0])
        },
    ];
    for n in [1, 2] {
        let mut images: Vec<&mut volpaint::gpu::Image3d> = vec![&mut a, &mut b];
        images.truncate(n);
        let gpu = scene.caster.build_occupancy(&mut images).expect("grid");
        let bounds: Vec<Vec<u8>> = values[..n]
            .iter()
            .map(|v| scene.caster.certainty_brick_bounds(v).expect("bounds"))
            .collect();
        let refs: Vec<&[u8]> = bounds.iter().map(Vec::as_slice).collect();
        let host = scene.caster.occupancy_from_bounds(&refs).expect("grid");
        assert_eq!(host.bricks(), gpu.bricks());
        assert_eq!(host.bounds(), gpu.bounds(), "{n} material(s)");
        // Both empty-looking and occupied bricks, so the grid is a test.
        let low = gpu.bounds().iter().filter(|b| b[0] <= 25).count();
        let high = gpu.bounds().iter().filter(|b| b[0] >= 200).count();
        assert!(low > 0 && high > 0, "{low} low, {high} high bricks");
        let with_gpu = scene
            .caster
            .render_pre(&mut images, Some(&gpu), &two[..n], &s)
            .expect("render");
        let with_host = scene
            .caster
            .render_pre(&mut images, Some(&host), &two[..n], &s)
            .expect("render");
        assert!(with_gpu.coverage() > 500);
        assert_eq!(with_gpu.rgba, with_host.rgba);
    }
    // Wrong sizes are refused with the reason.
    let e = scene
        .caster
        .certainty_brick_bounds(&values[0][1..])
        .unwrap_err();
    assert!(e.to_string().contains("certainty values"), "{e}");
    let e = scene
        .caster
        .occupancy_from_bounds(&[&[0u8; 3]])
        .unwrap_err();
    assert!(e.to_string().contains("brick bounds"), "{e}");
    drop((a, b));
    scene.finish();
}

/// Packing host certainty into the shading texture on the CPU (the
/// viewer's path when it classifies on the CPU) draws what the compute
/// pass's packing of the same values draws. The image packed is given other
/// values than the host ones, so the frame shows which packing was drawn.
#[test]
fn certainty_packed_on_the_host_draws_as_the_compute_pass() {
    let mut scene = Scene::new(40);
    let s = settings(72);
    assert!(s.shading.enabled, "the packed texture is the shaded path's");
    let soft = scene.cpu_certainty(&model(4.0));
    let sharp = scene.cpu_certainty(&model_at(40.0, 0.3));
    let mat = [material()];
    let render = |image: &mut volpaint::gpu::Image3d, scene: &mut Scene| {
        scene
            .caster
            .render_pre(&mut [image], None, &mat, &s)
            .expect("render")
    };
    let mut a = scene.caster.upload_certainty(&sharp).expect("upload");
    let by_gpu = render(&mut a, &mut scene);
    let mut b = scene.caster.upload_certainty(&soft).expect("upload");
    let soft_frame = render(&mut b, &mut scene);
    let mut c = scene.caster.upload_certainty(&soft).expect("upload");
    scene
        .caster
        .pack_certainty_from_host(&c, &sharp)
        .expect("pack");
    let by_host = render(&mut c, &mut scene);
    assert!(by_gpu.coverage() > 300);
    let same = by_host.diff(&by_gpu, 2.0 / 255.0).expect("diff");
    let other = by_host.diff(&soft_frame, 2.0 / 255.0).expect("diff");
    eprintln!(
        "host vs GPU packing: max {} (mean {}); vs the image's own values: max {}",
        same.max, same.mean, other.max
    );
    // UNORM ties may round the other way: one step of 1/255 in alpha
    // (lavapipe: identical).
    assert!(same.max <= 2.0 / 255.0 + 1e-9, "max {}", same.max);
    assert!(
        other.max > 0.05,
        "max {}: the host packing was not drawn",
        other.max
    );
    // Wrong sizes are refused.
    let d = scene.caster.upload_certainty(&soft).expect("upload");
    let e = scene
        .caster
        .pack_certainty_from_host(&d, &soft[1..])
        .unwrap_err();
    assert!(e.to_string().contains("values for a volume"), "{e}");
    drop((a, b, c, d));
    scene.finish();
}

/// POST skipping with certified per-brick MLP bounds: skipped bricks are
/// exactly transparent and full bricks exactly saturated (their lower bound
/// is at or past the ramp end, so the MLP path would clamp to the same
/// opacity), so the image must equal POST without skipping. Both shaders
/// compute colour and shading from the same source, but they are compiled
/// separately, so one 8-bit step is allowed (it has not been needed).
#[test]
fn post_skipping_leaves_the_image_unchanged() {
    let mut scene = Scene::new(48);
    let ranges =
        volpaint::gpu::BrickRanges::new(&scene.volume, volpaint::gpu::raycast::BRICK_VOXELS)
            .expect("brick ranges");
    let mut s = settings(96);
    s.planes = vec![CuttingPlane::axis(2, 20.0, false)];
    let (soft, sharp) = (model(4.0), model_at(40.0, 0.15));
    let second = Material {
        ramp_lo: 0.6,
        ..Material::new([0.2, 0.4, 1.0])
    };
    let opaque = Material {
        max_opacity: 1.0,
        ..material()
    };
    // The soft model's certainty sits inside its ramp throughout the head,
    // so with it no brick is full (every enabled material must be decided).
    let cases: [(&[&AnyClassifier], Vec<Material>, bool); 3] = [
        (&[&sharp], vec![material()], true),
        (&[&sharp], vec![opaque], true),
        (&[&sharp, &soft], vec![material(), second], false),
    ];
    for (classifiers, materials, expect_full) in &cases {
        let plain = scene
            .caster
            .render_post(classifiers, &scene.spec, materials, &s, WeightSource::Auto)
            .expect("render");
        assert!(plain.coverage() > 1000);
        for full in [FullBricks::Off, FullBricks::NeighbourShading] {
            let full_bricks = full != FullBricks::Off;
            let occ = scene
                .caster
                .build_post_occupancy(&ranges, classifiers, &scene.spec, full)
                .expect("bounds");
            let counts = occ.brick_counts(materials);
            assert!(counts.empty > 0, "{counts:?}");
            assert_eq!(counts.full > 0, full_bricks && *expect_full, "{counts:?}");
            let skipped = scene
                .caster
                .render_post_with(
                    classifiers,
                    &scene.spec,
                    materials,
                    &s,
                    WeightSource::Auto,
                    Some(&occ),
                )
                .expect("render");
            let worst = plain
                .rgba
                .iter()
                .zip(&skipped.rgba)
                .map(|(a, b)| a.abs_diff(*b))
                .max();
            let differing = plain
                .rgba
                .iter()
                .zip(&skipped.rgba)
                .filter(|(a, b)| a != b)
                .count();
            assert!(
                worst <= Some(1),
                "{} material(s), full bricks {full_bricks}: {differing} channels differ, by up to {worst:?}",
                materials.len()
            );
        }
    }
    // A finer POST grid (4³ bricks) follows the same rules.
    let fine = volpaint::gpu::BrickRanges::new(&scene.volume, 4).expect("brick ranges");
    let (classifiers, materials, _) = &cases[0];
    let plain = scene
        .caster
        .render_post(classifiers, &scene.spec, materials, &s, WeightSource::Auto)
        .expect("render");
    let occ = scene
        .caster
        .build_post_occupancy(
            &fine,
            classifiers,
            &scene.spec,
            FullBricks::NeighbourShading,
        )
        .expect("bounds");
    assert_eq!(occ.bricks(), [12; 3]);
    let skipped = scene
        .caster
        .render_post_with(
            classifiers,
            &scene.spec,
            materials,
            &s,
            WeightSource::Auto,
            Some(&occ),
        )
        .expect("render");
    assert!(
        plain
            .rgba
            .iter()
            .zip(&skipped.rgba)
            .all(|(a, b)| a.abs_diff(*b) <= 1),
        "4³ bricks change the image"
    );
    // Full bricks shaded from the per-voxel normals texture: only the
    // shading of full-brick samples changes (8-bit normals, interpolated,
    // vs the gradient at the sample), so the images stay close. Measured
    // here: see the assertion message; the bounds leave a margin.
    let (classifiers, materials, _) = &cases[0];
    let plain = scene
        .caster
        .render_post(classifiers, &scene.spec, materials, &s, WeightSource::Auto)
        .expect("render");
    let occ = scene
        .caster
        .build_post_occupancy(&ranges, classifiers, &scene.spec, FullBricks::NormalShading)
        .expect("bounds");
    let normals = scene
        .caster
        .render_post_with(
            classifiers,
            &scene.spec,
            materials,
            &s,
            WeightSource::Auto,
            Some(&occ),
        )
        .expect("render");
    let d = plain.diff(&normals, 8.0 / 255.0).expect("diff");
    assert!(
        d.mean < 0.01 && d.ssim > 0.97 && d.mean > 0.0,
        "normal shading in full bricks: mean {:.4}, max {:.3}, SSIM {:.4}",
        d.mean,
        d.max,
        d.ssim
    );
    eprintln!(
        "normal shading in full bricks: mean {:.4}, max {:.3}, SSIM {:.4}",
        d.mean, d.max, d.ssim
    );
    scene.finish();
}

/// Front view (eye on +z): an opaque z slicer plane through the box centre
/// over an empty classification covers exactly the box's projection and
/// shows the data there in grey (window = the u8 range); planes configured
/// but all off give the very image of no planes; with the volume visible,
/// a plane behind it shows through only where the volume is translucent.
#[test]
fn slicer_planes_appear_where_expected() {
    let mut scene = Scene::new(32);
    let size = 64u32;
    let mut s = settings(size);
    s.camera = OrbitCamera::new(0.0, 0.0, 3.0);
    s.shading.enabled = false;
    let box_mm = 32.0f32; // 32 voxels of 1 mm
    let mut sliced = s.clone();
    sliced.slices = SlicerPlanes {
        position_mm: [0.0, 0.0, 0.5 * box_mm],
        enabled: [false, false, true],
        ..SlicerPlanes::default()
    };
    let empty = empty_model();
    let frame = scene.pre(&empty, &sliced);
    let post = scene.post(&empty, &sliced, WeightSource::Auto);
    assert_eq!(
        frame.rgba, post.rgba,
        "the plane is the same in PRE and POST"
    );
    // Where the plane projects: eye at distance 3 bounding radii from the
    // centre, so the plane (at the centre) spans ±16 mm at that depth.
    let radius = 0.5 * box_mm * 3f32.sqrt();
    let half_fov = (15.0f32).to_radians().tan();
    let half_extent_px = 16.0 / (3.0 * radius * half_fov) * size as f32 / 2.0;
    let mut inside = 0;
    for y in 0..size {
        for x in 0..size {
            let p = &frame.rgba[((y * size + x) * 4) as usize..][..4];
            let dx = (x as f32 + 0.5 - size as f32 / 2.0).abs();
            let dy = (y as f32 + 0.5 - size as f32 / 2.0).abs();
            if dx < half_extent_px - 1.0 && dy < half_extent_px - 1.0 {
                assert_eq!(p[3], 255, "pixel {x},{y} inside the plane");
                assert!(p[0] == p[1] && p[1] == p[2], "grey at {x},{y}: {p:?}");
                inside += 1;
            } else if dx > half_extent_px + 1.0 || dy > half_extent_px + 1.0 {
                assert_eq!(p, [0, 0, 0, 0], "pixel {x},{y} outside the plane");
            }
        }
    }
    assert!(inside > 200, "{inside}");
    // The centre pixel's grey is the data at the box centre (the mean of
    // the 8 voxels around it; ±3 for the interpolation position and rounding).
    let v = |x: usize, y: usize, z: usize| -> f32 {
        match scene.volume.data() {
            volpaint::volume::VoxelData::U8(d) => f32::from(d[(z * 32 + y) * 32 + x]),
            _ => unreachable!("the phantom is u8"),
        }
    };
    let mut mean = 0.0;
    for z in 15..17 {
        for y in 15..17 {
            for x in 15..17 {
                mean += v(x, y, z) / 8.0;
            }
        }
    }
    let c = ((size / 2) * size + size / 2) as usize * 4;
    assert!(
        (f32::from(frame.rgba[c]) - mean).abs() <= 3.0 + 0.25 * 255.0 / 32.0,
        "centre grey {} vs data {mean}",
        frame.rgba[c]
    );
    // Off: configured positions but nothing enabled = no planes at all.
    let mut off = sliced.clone();
    off.slices.enabled = [false; 3];
    let m = model(4.0);
    assert_eq!(scene.pre(&m, &off).rgba, scene.pre(&m, &s).rgba);
    // With the volume: the plane adds coverage and changes the picture.
    let with_volume = scene.pre(&m, &sliced);
    let without = scene.pre(&m, &s);
    assert!(with_volume.coverage() > without.coverage());
    assert_ne!(with_volume.rgba, without.rgba);
    scene.finish();
}

/// A smooth RBF-SVM (γ = 0.3 over the normalised features, Platt slope 2,
/// 3 support vectors): bright tissue (value and neighbours 0.85) in, background
/// (0.05) and brain-like (0.41) out.
fn svm_model() -> AnyClassifier {
    use volpaint::classify::svm::{Svm, SvmModel, SvmParams};
    let sv = |v: f32| {
        let mut f = vec![v; N_FEATURES];
        f[1] = 0.0; // gradient
        f[8..].fill(0.5); // position
        f
    };
    let support_vectors: Vec<f32> = [sv(0.85), sv(0.05), sv(0.41)].concat();
    let json = serde_json::json!({
        "n_features": N_FEATURES,
        "gamma": 0.3,
        "support_vectors": support_vectors,
        "dual_coef": [2.0, -1.0, -1.0],
        "bias": -0.1,
        "platt_slope": 2.0,
    });
    let model: SvmModel = serde_json::from_value(json).expect("svm json");
    AnyClassifier::Svm(Svm::from_model(model, SvmParams::default()).expect("svm"))
}

/// POST evaluates the SVM per ray sample (shaders/lib/raycast_main.glsl,
/// CLASSIFIER_SVM) with the compute pass's prepared numbers; PRE classifies
/// voxels with the compute pass and interpolates. For this smooth model the
/// two must agree as closely as the smooth MLP does (mean < 1/255, ≤ 1 %
/// of pixels over 8/255, unshaded; measured on lavapipe: mean 0.0025, 75 of
/// 9216 pixels over, SSIM 0.999; with γ = 0.5 and slope 4 the model is
/// sharper and 2 % of the pixels exceed 8/255, as for a sharp MLP).
#[test]
fn svm_per_sample_matches_pre() {
    let mut scene = Scene::new(48);
    let mut s = settings(96);
    s.shading.enabled = false;
    let svm = svm_model();
    let pre = scene.pre(&svm, &s);
    let post = scene.post(&svm, &s, WeightSource::Auto);
    assert_eq!(
        post.weights,
        Some(volpaint::gpu::ShaderPath::SvmStorage),
        "SVM path"
    );
    assert!(pre.coverage() > 1000, "{}", pre.coverage());
    let d = pre.diff(&post, 8.0 / 255.0).expect("diff");
    eprintln!(
        "SVM PRE vs POST: mean {:.4} max {:.4} over {} SSIM {:.4}",
        d.mean, d.max, d.pixels_over, d.ssim
    );
    assert!(d.mean < 1.0 / 255.0, "{}", d.mean);
    assert!(d.pixels_over * 100 <= (s.width * s.height) as usize);
    // The same SVM in two materials (different colours) renders too.
    let two = scene
        .caster
        .render_post(
            &[&svm, &svm],
            &scene.spec,
            &[material(), Material::new([0.2, 0.4, 1.0])],
            &s,
            WeightSource::Auto,
        )
        .expect("two SVM materials");
    assert!(two.coverage() >= post.coverage());
    // Mixed kinds are refused.
    let mlp = model(4.0);
    assert!(scene
        .caster
        .render_post(
            &[&svm, &mlp],
            &scene.spec,
            &[material(), material()],
            &s,
            WeightSource::Auto
        )
        .is_err());
    scene.finish();
}

/// One uploaded volume for classifier and ray caster: a caster rendering
/// the classifier's image gives the very frames of one with its own upload,
/// and the classifier can use a caster's image the same way.
#[test]
fn shared_volume_renders_like_an_own_upload() {
    let mut scene = Scene::new(32);
    let s = settings(64);
    let m = model(4.0);
    let shared = scene.classifier.shared_volume().expect("uploaded");
    assert_eq!(shared.dims(), scene.volume.dims());
    let mut caster = RayCaster::new(&scene.ctx).expect("caster");
    caster.use_volume(&shared, &scene.volume).expect("share");
    assert_eq!(caster.volume_bytes(), shared.byte_len());
    let own = scene.post(&m, &s, WeightSource::Auto);
    let borrowed = caster
        .render_post(&[&m], &scene.spec, &[material()], &s, WeightSource::Auto)
        .expect("render");
    assert!(own.coverage() > 100);
    assert_eq!(own.rgba, borrowed.rgba);
    // And the other way round: the classifier on the caster's image.
    let mut classifier = GpuClassifier::new(&scene.ctx);
    classifier
        .use_volume(&scene.caster.shared_volume().expect("uploaded"))
        .expect("share");
    let options = GpuClassifyOptions::default();
    let a = classifier
        .classify(&m, &scene.spec, &options)
        .expect("classify");
    let b = scene
        .classifier
        .classify(&m, &scene.spec, &options)
        .expect("classify");
    assert_eq!(a.values, b.values);
    // A context's image is refused by a caster of another context.
    let other = gpu_support::context();
    let mut foreign = RayCaster::new(&other).expect("caster");
    assert!(foreign.use_volume(&shared, &scene.volume).is_err());
    drop((caster, classifier, foreign, shared));
    gpu_support::assert_no_validation_messages(other.validation_log());
    scene.finish();
}

#[test]
fn weight_sources_give_the_same_image() {
    let mut scene = Scene::new(32);
    let s = settings(64);
    let m = model(4.0);
    let push = scene.post(&m, &s, WeightSource::PushConstants);
    let uniform = scene.post(&m, &s, WeightSource::Uniform);
    let storage = scene.post(&m, &s, WeightSource::Storage);
    assert!(push.coverage() > 100);
    // Identical arithmetic, only the weight load differs: bit-identical.
    assert_eq!(push.rgba, uniform.rgba);
    assert_eq!(push.rgba, storage.rgba);
    scene.finish();
}

/// A render that may not wait queues its missing pipeline on the caster's
/// builder thread and says so at once, while pipelines at hand still draw;
/// a render that waits joins the pending build instead of building again;
/// the pipeline built there draws what a fresh caster that waited draws
/// (the same pipeline: bit-identical); a caster dropped mid-build is clean
/// (validation counts every message).
#[test]
fn background_pipeline_builds_draw_what_waiting_draws() {
    let mut scene = Scene::new(24);
    let m = model(4.0);
    let s = settings(32);
    let at_hand = scene.post(&m, &s, WeightSource::Uniform);
    assert!(at_hand.coverage() > 50);
    // Another ray step: another specialization of the opacity correction.
    let longer = RenderSettings {
        step_voxels: 1.0,
        ..s.clone()
    };
    let built_before = scene.ctx.pipeline_cache_stats().pipelines_built;
    scene.caster.set_pipeline_wait(PipelineWait::Background);
    let queued = scene.caster.render_post(
        &[&m],
        &scene.spec,
        &[material()],
        &longer,
        WeightSource::Uniform,
    );
    assert!(
        matches!(queued, Err(RenderError::PipelineBuilding { .. })),
        "{queued:?}"
    );
    assert_eq!(scene.caster.pipelines_building(), 1);
    let again = scene.post(&m, &s, WeightSource::Uniform);
    assert_eq!(
        again.rgba, at_hand.rgba,
        "the pipeline at hand draws meanwhile"
    );
    scene.caster.set_pipeline_wait(PipelineWait::Build);
    let background = scene.post(&m, &longer, WeightSource::Uniform);
    assert_eq!(scene.caster.pipelines_building(), 0);
    assert_eq!(
        scene.ctx.pipeline_cache_stats().pipelines_built - built_before,
        1,
        "waiting joined the background build"
    );
    let mut fresh = RayCaster::new(&scene.ctx).expect("ray caster");
    fresh.upload_volume(&scene.volume).expect("upload");
    let waited = fresh
        .render_post(
            &[&m],
            &scene.spec,
            &[material()],
            &longer,
            WeightSource::Uniform,
        )
        .expect("render post");
    assert!(waited.coverage() > 50);
    assert_eq!(background.rgba, waited.rgba);
    drop(fresh);
    // Unshaded: one more pipeline, still building when the caster goes.
    let unshaded = RenderSettings {
        shading: Shading {
            enabled: false,
            ..longer.shading
        },
        ..longer
    };
    scene.caster.set_pipeline_wait(PipelineWait::Background);
    let queued = scene.caster.render_post(
        &[&m],
        &scene.spec,
        &[material()],
        &unshaded,
        WeightSource::Uniform,
    );
    assert!(matches!(queued, Err(RenderError::PipelineBuilding { .. })));
    scene.finish();
}

/// PRE interpolates certainties classified at voxel centres; POST classifies
/// interpolated features. For an MLP that is nearly linear over a voxel's
/// feature range (sharpness 4: slope ≤ 1 per unit of normalised value) the
/// two agree closely. For a step-like MLP (sharpness 400) PRE's certainty is
/// a trilinear blend of 0s and 1s, so the surface sits wherever the blend
/// crosses the ramp (a voxel-staircase, softened), while POST thresholds the
/// interpolated value (a smooth isosurface): many edge pixels differ.
#[test]
fn pre_and_post_agree_when_smooth_and_differ_when_sharp() {
    let mut scene = Scene::new(48);
    let mut s = settings(96);
    // Unshaded: PRE shades with precomputed voxel normals, POST with the
    // gradient at the sample; only the classification order is compared.
    s.shading.enabled = false;
    let smooth = model(4.0);
    let sharp = model(400.0);
    let d_smooth = scene
        .pre(&smooth, &s)
        .diff(&scene.post(&smooth, &s, WeightSource::Auto), 8.0 / 255.0)
        .expect("diff");
    let d_sharp = scene
        .pre(&sharp, &s)
        .diff(&scene.post(&sharp, &s, WeightSource::Auto), 8.0 / 255.0)
        .expect("diff");
    eprintln!(
        "PRE vs POST: smooth mean {:.4} max {:.4} over {} SSIM {:.4}; sharp mean {:.4} max {:.4} over {} SSIM {:.4}",
        d_smooth.mean,
        d_smooth.max,
        d_smooth.pixels_over,
        d_smooth.ssim,
        d_sharp.mean,
        d_sharp.max,
        d_sharp.pixels_over,
        d_sharp.ssim
    );
    // Measured on lavapipe (Mesa 22.3), unshaded: smooth mean 0.0021, 49 of
    // 9216 pixels over 8/255; sharp mean 0.0112, max 0.80, 835 pixels over.
    // Smooth: mean per-pixel difference below 1/255 and at most 1 % of the
    // pixels more than 8/255 apart.
    assert!(d_smooth.mean < 1.0 / 255.0, "{}", d_smooth.mean);
    assert!(d_smooth.pixels_over * 100 <= (s.width * s.height) as usize);
    // Sharp: at least 3× the smooth mean difference and clearly visible.
    assert!(d_sharp.mean > 3.0 * d_smooth.mean, "{}", d_sharp.mean);
    assert!(d_sharp.max > 32.0 / 255.0, "{}", d_sharp.max);
    // Structure: the smooth pair is more similar than the sharp pair.
    assert!(
        d_smooth.ssim > d_sharp.ssim,
        "{} {}",
        d_smooth.ssim,
        d_sharp.ssim
    );
    scene.finish();
}

fn reference_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/reference")
}

/// Compares with tests/reference/<name>.png. Tolerance: per pixel, the
/// largest premultiplied channel difference ≤ 3/255 (PNG stores straight
/// alpha: the round trip costs up to 1/255; the rest covers different
/// Mesa/LLVM versions rounding trilinear weights differently) on ≥ 99.5 % of
/// pixels, and no pixel beyond 48/255.
fn check_reference(name: &str, frame: &Frame) {
    let path = reference_dir().join(format!("{name}.png"));
    if std::env::var_os("VOLPAINT_UPDATE_REFERENCE").is_some() {
        std::fs::create_dir_all(reference_dir()).expect("mkdir");
        frame.save_png(&path).expect("write reference");
        eprintln!("wrote {}", path.display());
        return;
    }
    let reference = image::open(&path)
        .unwrap_or_else(|e| {
            panic!(
                "{}: {e} (generate with VOLPAINT_UPDATE_REFERENCE=1)",
                path.display()
            )
        })
        .to_rgba8();
    let reference =
        Frame::from_straight_rgba(reference.width(), reference.height(), reference.as_raw());
    let diff = frame.diff(&reference, 3.0 / 255.0).expect("same size");
    let n = (frame.width * frame.height) as usize;
    let ok = diff.pixels_over * 1000 <= 5 * n && diff.max <= 48.0 / 255.0;
    if !ok {
        let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("raycast");
        std::fs::create_dir_all(&out).expect("mkdir");
        frame
            .save_png(&out.join(format!("{name}.actual.png")))
            .expect("write");
        diff.image
            .save_png(&out.join(format!("{name}.diff.png")))
            .expect("write");
        panic!(
            "{name}: {} of {n} pixels differ by > 3/255, max {:.4}; actual and diff in {}",
            diff.pixels_over,
            diff.max,
            out.display()
        );
    }
}

#[test]
fn reference_images_pre_and_post() {
    let mut scene = Scene::new(48);
    let s = settings(128);
    let m = model(4.0);
    let pre = scene.pre(&m, &s);
    let post = scene.post(&m, &s, WeightSource::Auto);
    assert!(pre.coverage() > 1000 && post.coverage() > 1000);
    check_reference("phantom48_pre", &pre);
    check_reference("phantom48_post", &post);
    scene.finish();
}

/// CPU seconds this process has used (user + system, all threads), from
/// /proc/self/stat; lavapipe renders on the process's own threads, so on a
/// shared machine this measures the work of a frame where wall time also
/// counts the other processes. 0 where /proc is absent.
fn process_cpu_s() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the parenthesised command name; utime and stime are the
    // 14th and 15th fields overall (clock ticks, 100 per second on Linux).
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| {
        fields
            .get(i)
            .and_then(|f| f.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (ticks(11) + ticks(12)) / 100.0
}

/// An 11-8-1 "brain" net (the paper's network size) for the POST benchmark,
/// shaped like a trained classifier: saturated inside the tissue it selects,
/// near 0 in the background. Hidden units: tissue vs background and bright
/// skull (value + neighbour mean), gradient, and position ramps; every
/// input has a non-zero weight, so the per-sample cost is the general one.
fn model_11_8_1() -> AnyClassifier {
    let n = N_FEATURES;
    let mut w1 = vec![0.0f32; 8 * n];
    let mut b1 = [0.0f32; 8];
    let mut intensity = |h: usize, sharpness: f32, threshold: f32| {
        w1[h * n] = 0.5 * sharpness;
        w1[h * n + 2..h * n + 8].fill(0.5 * sharpness / 6.0);
        b1[h] = -threshold * sharpness;
    };
    intensity(0, 60.0, 0.23); // tissue
    intensity(1, 20.0, 0.85); // skull
    intensity(7, 2.0, 0.5);
    w1[4 * n + 1] = 4.0; // gradient
    b1[4] = -2.0;
    for (h, axis, sign) in [(2, 8, 1.0f32), (3, 9, -1.0), (5, 10, 1.0), (6, 10, -1.0)] {
        w1[h * n + axis] = 6.0 * sign;
        b1[h] = -3.0 * sign;
    }
    let w2 = [8.0, -6.0, 1.0, 0.5, -2.0, 0.5, 0.5, 0.5];
    let mlp = Mlp::from_weights(n, &w1, &b1, &w2, -4.0, MlpParams::default()).expect("weights");
    AnyClassifier::Mlp(mlp)
}

/// Frame rates at 256³ → 512² on lavapipe: `cargo test --release --test raycast -- --ignored
/// --nocapture bench_render`. Environment: `VOLPAINT_BENCH_SIZE` (volume
/// side, 256), `VOLPAINT_BENCH_MODES` (comma-separated subset of pre,
/// pre+skip, pre+skip step1, post, post step1, post+empty, post+skip,
/// post+skip step1, post+normals, post+normals step1: "+empty" skips empty
/// bricks only, "+skip" also composites full bricks without the MLP,
/// "+normals" shades those from the normals texture), `VOLPAINT_BENCH_NETS` (POST
/// networks: 11-2-1 (the PRE model), 11-8-1; both), `VOLPAINT_BENCH_FRAMES`
/// (frames per mode, best reported; 2), `VOLPAINT_BENCH_OPACITIES` (maximum
/// opacities, comma-separated; 0.05,1), `VOLPAINT_BENCH_OUT` (folder: one
/// PNG per mode and opacity, plus certainty.raw, the certainty as u16 LE
/// x fastest, for tools/bench_vtk.py).
#[test]
#[ignore]
fn bench_render() {
    let env = |k: &str| std::env::var(k).ok();
    let size: usize = env("VOLPAINT_BENCH_SIZE")
        .and_then(|s| s.parse().ok())
        .unwrap_or(256);
    let frames: usize = env("VOLPAINT_BENCH_FRAMES")
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let out = env("VOLPAINT_BENCH_OUT").map(PathBuf::from);
    let all = "pre,pre+skip,pre+skip step1,post,post step1,post+empty,post+skip,post+skip step1,post+normals,post+normals step1";
    let modes_env = env("VOLPAINT_BENCH_MODES").unwrap_or_else(|| all.into());
    let modes: Vec<&str> = modes_env.split(',').map(str::trim).collect();
    let nets_env = env("VOLPAINT_BENCH_NETS").unwrap_or_else(|| "11-2-1,11-8-1".into());
    let mut scene = Scene::new(size);
    let mut s = settings(512);
    s.shading.enabled = env("VOLPAINT_BENCH_SHADING").is_none_or(|v| v != "0");
    s.post_fetch = match env("VOLPAINT_BENCH_POST_FETCH").as_deref() {
        None | Some("auto") => PostFetch::Auto,
        Some("packed") => PostFetch::Packed,
        Some("trilinear") => PostFetch::Trilinear,
        Some(other) => panic!("VOLPAINT_BENCH_POST_FETCH={other:?}: auto, packed or trilinear"),
    };
    let m = model(4.0);
    let mut certainty = scene
        .classifier
        .classify_to_image(&m, &scene.spec, &GpuClassifyOptions::default())
        .expect("classify");
    eprintln!(
        "adapter {}; classify {size}³: {:?} s",
        scene.ctx.adapter().name,
        certainty.timing.dispatch_gpu_s
    );
    if let Some(dir) = &out {
        std::fs::create_dir_all(dir).expect("mkdir");
        let values = scene
            .classifier
            .classify(&m, &scene.spec, &GpuClassifyOptions::default())
            .expect("classify")
            .values;
        let raw: Vec<u8> = values
            .iter()
            .flat_map(|&c| ((c.clamp(0.0, 1.0) * 65535.0).round() as u16).to_le_bytes())
            .collect();
        std::fs::write(dir.join("certainty.raw"), raw).expect("write certainty");
    }
    let occupancy = scene
        .caster
        .build_occupancy(&mut [&mut certainty.image])
        .expect("occupancy");
    eprintln!("occupancy grid build: {:?} s", occupancy.build_s);
    let cpu0 = process_cpu_s();
    // POST bricks: VOLPAINT_BENCH_POST_BRICK voxels a side (8, as PRE).
    let post_brick = env("VOLPAINT_BENCH_POST_BRICK")
        .and_then(|s| s.parse().ok())
        .unwrap_or(volpaint::gpu::raycast::BRICK_VOXELS);
    let ranges = volpaint::gpu::BrickRanges::new(&scene.volume, post_brick).expect("brick ranges");
    eprintln!(
        "POST brick ranges ({post_brick}³ bricks, once per volume): CPU {:.2} s",
        process_cpu_s() - cpu0
    );
    let nets: Vec<(&str, AnyClassifier)> = nets_env
        .split(',')
        .map(str::trim)
        .map(|name| match name {
            "11-2-1" => (name, model(4.0)),
            "11-8-1" => (name, model_11_8_1()),
            other => panic!("unknown bench net {other:?} (11-2-1 or 11-8-1)"),
        })
        .collect();
    let post_bounds: Vec<_> = nets
        .iter()
        .map(|(name, net)| {
            let cpu0 = process_cpu_s();
            let full = scene
                .caster
                .build_post_occupancy(&ranges, &[net], &scene.spec, FullBricks::NeighbourShading)
                .expect("bounds");
            let cpu = process_cpu_s() - cpu0;
            let empty_only = scene
                .caster
                .build_post_occupancy(&ranges, &[net], &scene.spec, FullBricks::Off)
                .expect("bounds");
            eprintln!(
                "POST bounds MLP {name} (per weight update): CPU {cpu:.3} s; bricks {:?}",
                full.brick_counts(&[material()])
            );
            let normals = scene
                .caster
                .build_post_occupancy(&ranges, &[net], &scene.spec, FullBricks::NormalShading)
                .expect("bounds");
            (full, empty_only, normals)
        })
        .collect();
    let opacities: Vec<f32> = env("VOLPAINT_BENCH_OPACITIES")
        .map(|v| {
            v.split(',')
                .map(|o| o.trim().parse().expect("opacity"))
                .collect()
        })
        .unwrap_or_else(|| vec![0.05, 1.0]);
    for &max_opacity in &opacities {
        let mat = Material {
            max_opacity,
            ..material()
        };
        // "step1": one sample per voxel (VTK's default sample distance).
        for &mode in &modes {
            let s = RenderSettings {
                step_voxels: if mode.ends_with("step1") { 1.0 } else { 0.5 },
                ..s.clone()
            };
            let post = mode.starts_with("post");
            for (k, (net_name, net)) in nets.iter().enumerate() {
                if !post && k > 0 {
                    break;
                }
                let mut best = f64::INFINITY;
                let mut cpu = Vec::with_capacity(frames);
                let mut last = None;
                for _ in 0..frames {
                    let cpu0 = process_cpu_s();
                    let frame = match mode {
                        "pre" => scene
                            .caster
                            .render_pre(&mut [&mut certainty.image], None, &[mat], &s)
                            .expect("render"),
                        "pre+skip" | "pre+skip step1" => scene
                            .caster
                            .render_pre(&mut [&mut certainty.image], Some(&occupancy), &[mat], &s)
                            .expect("render"),
                        "post" | "post step1" | "post+empty" | "post+skip" | "post+skip step1"
                        | "post+normals" | "post+normals step1" => {
                            let occ = match mode {
                                "post+empty" => Some(&post_bounds[k].1),
                                "post+skip" | "post+skip step1" => Some(&post_bounds[k].0),
                                "post+normals" | "post+normals step1" => Some(&post_bounds[k].2),
                                _ => None,
                            };
                            scene
                                .caster
                                .render_post_with(
                                    &[net],
                                    &scene.spec,
                                    &[mat],
                                    &s,
                                    WeightSource::Auto,
                                    occ,
                                )
                                .expect("render")
                        }
                        other => panic!("unknown bench mode {other:?} (one of {all})"),
                    };
                    best = best.min(frame.gpu_s.unwrap_or(frame.wall_s));
                    cpu.push(process_cpu_s() - cpu0);
                    last = Some(frame);
                }
                let label = if post {
                    format!("{mode} MLP {net_name}")
                } else {
                    mode.to_string()
                };
                if let (Some(dir), Some(frame)) = (&out, &last) {
                    let name = format!("{}_{max_opacity}.png", label.replace([' ', '+'], "_"));
                    frame.save_png(&dir.join(name)).expect("write png");
                }
                cpu.sort_by(f64::total_cmp);
                eprintln!(
                    "bench_render {size}³ → 512² {label} max_opacity {max_opacity}: {:.3} s/frame = {:.2} fps; CPU {:.2} s/frame (median {:.2})",
                    best,
                    1.0 / best,
                    cpu.first().copied().unwrap_or(f64::NAN),
                    cpu.get(cpu.len() / 2).copied().unwrap_or(f64::NAN)
                );
            }
        }
    }
    drop(post_bounds);
    drop(occupancy);
    drop(certainty);
    scene.finish();
}

/// `volpaint render` and `volpaint compare` end to end on a small phantom
/// and a hand-made model file.
#[test]
fn cli_render_and_compare() {
    use volpaint::classify::model::{MaterialModel, ModelFile, SourceInfo};
    gpu_support::init();
    let dir = tempfile::tempdir().expect("tempdir");
    let (volume, spec) = phantom(32);
    let volume_path = dir.path().join("phantom.nii.gz");
    volpaint::volume::nifti::write(&volume_path, &volume).expect("write volume");
    let material = MaterialModel {
        name: "bright".into(),
        label: 2,
        colour: [1.0, 0.5, 0.2],
        classifier: model(4.0),
        samples_in: 0,
        samples_out: 0,
        training_seconds: 0.0,
    };
    let model_file = ModelFile::new(spec, vec![material], SourceInfo::of(&volume, None));
    let model_path = dir.path().join("model.json");
    model_file.save(&model_path).expect("write model");
    let run = |args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_volpaint"))
            .args(args)
            .output()
            .expect("run volpaint");
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(
            out.status.success(),
            "volpaint {args:?} failed:\n{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        stdout
    };
    let v = volume_path.to_str().expect("utf-8 path");
    let m = model_path.to_str().expect("utf-8 path");
    let png = dir.path().join("frame.png");
    run(&[
        "render",
        "--volume",
        v,
        "--model",
        m,
        "--mode",
        "post",
        "--size",
        "48x32",
        "--camera",
        "-30,-10,3",
        "--step",
        "0.75",
        "--plane",
        "0,0,1,-16",
        "--out",
        png.to_str().expect("utf-8 path"),
    ]);
    let image = image::open(&png).expect("png").to_rgba8();
    assert_eq!((image.width(), image.height()), (48, 32));
    assert!(image.pixels().any(|p| p[3] > 0), "empty frame");
    // The slicer planes drawn in 3-D: opaque greyscale planes through the
    // middle (x) and near the front (z) replace part of the frame, and an
    // index outside the grid is refused with a clear message.
    let sliced_png = dir.path().join("sliced.png");
    let common = [
        "render",
        "--volume",
        v,
        "--model",
        m,
        "--size",
        "48x32",
        "--camera",
        "-30,-10,3",
    ];
    run(&[
        &common[..],
        &[
            "--slices",
            "16,-,4",
            "--out",
            sliced_png.to_str().expect("utf-8 path"),
        ],
    ]
    .concat());
    let plain_png = dir.path().join("plain.png");
    run(&[
        &common[..],
        &["--out", plain_png.to_str().expect("utf-8 path")],
    ]
    .concat());
    let sliced = image::open(&sliced_png).expect("png").to_rgba8();
    let plain = image::open(&plain_png).expect("png").to_rgba8();
    let grey_opaque = |p: &image::Rgba<u8>| p[3] == 255 && p[0] == p[1] && p[1] == p[2];
    let changed = sliced
        .pixels()
        .zip(plain.pixels())
        .filter(|(s, p)| s != p && grey_opaque(s))
        .count();
    assert!(
        changed > 48 * 32 / 10,
        "the slicer planes changed only {changed} pixels to opaque grey"
    );
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_volpaint"))
        .args([&common[..], &["--slices", "16,32,4", "--out", "x.png"]].concat())
        .output()
        .expect("run volpaint");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("outside the volume"),
        "{stderr}"
    );
    // An SVM model in POST: warns about the cost, renders anyway.
    let mut svm_file = ModelFile::load(&model_path).expect("reload model");
    svm_file.materials[0].classifier = svm_model();
    let svm_path = dir.path().join("svm.json");
    svm_file.save(&svm_path).expect("write svm model");
    let svm_png = dir.path().join("svm.png");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_volpaint"))
        .args([
            "render",
            "--volume",
            v,
            "--model",
            svm_path.to_str().expect("utf-8 path"),
            "--mode",
            "post",
            "--size",
            "32x32",
            "--out",
            svm_png.to_str().expect("utf-8 path"),
        ])
        .output()
        .expect("run volpaint");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("warning") && stderr.contains("support vectors"),
        "{stderr}"
    );
    assert!(svm_png.is_file());
    let stdout = run(&[
        "compare",
        "--volume",
        v,
        "--model",
        m,
        "--size",
        "40x40",
        "--out-dir",
        dir.path().to_str().expect("utf-8 path"),
    ]);
    assert!(
        stdout.contains("difference") && stdout.contains("mean"),
        "{stdout}"
    );
    for name in ["pre.png", "post.png", "diff.png"] {
        assert!(dir.path().join(name).is_file(), "{name} missing");
    }
}

/// POST from the packed neighbourhood image (8 texel fetches of each
/// voxel's value and six face neighbours) draws what seven trilinear lookups
/// of the volume draw, for 8-bit (RG32UI) and 16-bit (RGBA32UI) data, with
/// and without certified skipping, and shading included. Tolerance: the
/// packed path interpolates with f32 weights, lavapipe's sampler with 8-bit
/// sub-texel weights (an error of up to 1/512 of the step between two
/// neighbouring texels). The 11-8-1 net's tissue unit has a gain of 30 per
/// normalised unit, so at its threshold that error moves the certainty by
/// up to ~0.03: a few silhouette pixels change by up to ~10/255 (measured
/// 10/255 at most), the mean stays below 0.5/255 (measured 0.18/255).
#[test]
fn packed_and_trilinear_post_draw_the_same() {
    let ctx = gpu_support::context();
    let (u8_volume, _) = phantom(40);
    let VoxelData::U8(bytes) = u8_volume.data() else {
        panic!("the phantom is u8")
    };
    // The same values, 16-bit: ×257 maps u8 onto u16 exactly (v/255 = 257v/65535).
    let u16_volume = Volume::new(
        u8_volume.dims(),
        u8_volume.spacing_mm(),
        u8_volume.world_from_voxel(),
        1,
        VoxelData::U16(bytes.iter().map(|&b| u16::from(b) * 257).collect()),
    )
    .expect("u16 volume");
    let net = model_11_8_1();
    let mut s = settings(96);
    s.planes = vec![CuttingPlane::axis(2, 18.0, false)];
    // One caster: the trilinear pipelines are compiled once for both.
    let mut caster = RayCaster::new(&ctx).expect("ray caster");
    for volume in [&u8_volume, &u16_volume] {
        let spec = FeatureSpec::for_volume(volume, Inputs::all(1)).expect("spec");
        caster.upload_volume(volume).expect("upload");
        let ranges = volpaint::gpu::BrickRanges::new(volume, volpaint::gpu::raycast::BRICK_VOXELS)
            .expect("ranges");
        let occ = caster
            .build_post_occupancy(&ranges, &[&net], &spec, FullBricks::NeighbourShading)
            .expect("bounds");
        // Without skipping for 8-bit data only (each combination is a
        // pipeline lavapipe compiles for seconds).
        let skips = if volume.data().dtype() == volpaint::volume::DType::U8 {
            vec![None, Some(&occ)]
        } else {
            vec![Some(&occ)]
        };
        for skip in skips {
            let mut render = |fetch| {
                let settings = RenderSettings {
                    post_fetch: fetch,
                    ..s.clone()
                };
                caster
                    .render_post_with(
                        &[&net],
                        &spec,
                        &[material()],
                        &settings,
                        WeightSource::Auto,
                        skip,
                    )
                    .expect("render")
            };
            let packed = render(PostFetch::Packed);
            let trilinear = render(PostFetch::Trilinear);
            assert_eq!(packed.post_fetch, Some(PostFetch::Packed));
            assert_eq!(trilinear.post_fetch, Some(PostFetch::Trilinear));
            assert!(packed.coverage() > 1000, "{}", packed.coverage());
            let d = packed.diff(&trilinear, 4.0 / 255.0).expect("diff");
            eprintln!(
                "{:?} skip={}: packed vs trilinear mean {:.5} max {:.4} over {} ssim {:.5}",
                volume.data().dtype(),
                skip.is_some(),
                d.mean,
                d.max,
                d.pixels_over,
                d.ssim
            );
            assert!(d.mean < 0.5 / 255.0, "mean {}", d.mean);
            assert!(d.max <= 16.0 / 255.0, "max {}", d.max);
            assert!(
                d.pixels_over * 100 <= packed.coverage(),
                "{} of {} pixels differ by more than 4/255",
                d.pixels_over,
                packed.coverage()
            );
            assert!(d.ssim > 0.999, "ssim {}", d.ssim);
        }
        assert_eq!(caster.neighbourhood_bytes(), {
            let [x, y, z] = volume.dims().map(|d| d + 2);
            x * y
                * z
                * if volume.data().dtype() == volpaint::volume::DType::U8 {
                    8
                } else {
                    16
                }
        });
    }
    drop(caster);
    gpu_support::assert_no_validation_messages(ctx.validation_log());
}

/// The RGB path: 24 features (r, g, b, 18 neighbour channels, 3 positions),
/// luminance shading, colour from the data. PRE and POST must agree as
/// closely as for scalar data with a smooth model, and taking the colour
/// from the data must change the picture but not the coverage.
#[test]
fn rgb_volume_renders_in_both_modes() {
    let ctx = gpu_support::context();
    let phantom = generate(&PhantomParams {
        size: 32,
        rgb: true,
        ..PhantomParams::default()
    })
    .expect("phantom");
    let volume = phantom.volume;
    let spec = FeatureSpec::for_volume(&volume, Inputs::all(3)).expect("spec");
    let n = spec.len();
    assert_eq!(n, 24);
    // One hidden unit on the mean of the red value and red neighbours
    // (sharpness 4, as the smooth scalar model), output σ(6 h − 3).
    let mut w1 = vec![0.0f32; n];
    w1[0] = 2.0;
    for j in 0..6 {
        w1[3 + 3 * j] = 2.0 / 6.0;
    }
    let mlp =
        Mlp::from_weights(n, &w1, &[-3.2], &[6.0], -3.0, MlpParams::default()).expect("weights");
    let model = AnyClassifier::Mlp(mlp);
    let mut caster = RayCaster::new(&ctx).expect("caster");
    caster.upload_volume(&volume).expect("upload");
    let mut classifier = GpuClassifier::new(&ctx);
    classifier.upload(&volume).expect("upload");
    let mut s = settings(64);
    s.shading.enabled = false;
    let mut certainty = classifier
        .classify_to_image(&model, &spec, &GpuClassifyOptions::default())
        .expect("classify");
    let pre = caster
        .render_pre(&mut [&mut certainty.image], None, &[material()], &s)
        .expect("pre");
    let post = caster
        .render_post(&[&model], &spec, &[material()], &s, WeightSource::Auto)
        .expect("post");
    assert!(pre.coverage() > 200, "{}", pre.coverage());
    let d = pre.diff(&post, 8.0 / 255.0).expect("diff");
    eprintln!(
        "RGB PRE vs POST: mean {:.4} max {:.4} SSIM {:.4}",
        d.mean, d.max, d.ssim
    );
    // As the scalar smooth case (mean < 1/255), with 2× room for the
    // coarser 32³ grid (a voxel spans more pixels).
    assert!(d.mean < 2.0 / 255.0, "{}", d.mean);
    s.colour_from_data = true;
    s.shading.enabled = true;
    let data_colour = caster
        .render_pre(&mut [&mut certainty.image], None, &[material()], &s)
        .expect("pre");
    assert_eq!(data_colour.coverage(), pre.coverage());
    assert_ne!(data_colour.rgba, pre.rgba);
    drop((certainty, caster, classifier));
    gpu_support::assert_no_validation_messages(ctx.validation_log());
}

/// An RBF-SVM whose γ·|s − c|² is extreme takes the direct-distance form
/// (svm.glsl, SVM_DIRECT; `svm::fast::use_direct_distance`): the POST loop
/// must use it exactly as the compute pass does, or it reads direct-form
/// records as expanded ones (garbage). The smooth [`svm_model`] plus one
/// far-away support vector (features 100, coefficient 1e-6: K = 0 at every
/// voxel) moves the SVM into direct form without changing its decision, so
/// PRE and POST must agree as closely as for the smooth model (mean < 1/255,
/// ≤ 1 % of pixels over 8/255, unshaded).
#[test]
fn svm_in_direct_distance_form_per_sample_matches_pre() {
    use volpaint::classify::svm::{Svm, SvmModel, SvmParams};
    let mut scene = Scene::new(48);
    let mut s = settings(96);
    s.shading.enabled = false;
    let AnyClassifier::Svm(smooth) = svm_model() else {
        unreachable!()
    };
    let mut json = serde_json::to_value(smooth.model()).expect("json");
    let mut svs: Vec<f64> = serde_json::from_value(json["support_vectors"].clone()).expect("svs");
    svs.extend(std::iter::repeat_n(100.0, N_FEATURES));
    json["support_vectors"] = serde_json::json!(svs);
    let mut coef: Vec<f64> = serde_json::from_value(json["dual_coef"].clone()).expect("coef");
    coef.push(1e-6);
    json["dual_coef"] = serde_json::json!(coef);
    let model: SvmModel = serde_json::from_value(json).expect("svm json");
    assert!(model.direct_distance(), "precondition: direct form");
    let svm = AnyClassifier::Svm(Svm::from_model(model, SvmParams::default()).expect("svm"));
    let pre = scene.pre(&svm, &s);
    let post = scene.post(&svm, &s, WeightSource::Auto);
    let reference = scene.pre(&svm_model(), &s);
    let d = pre.diff(&post, 8.0 / 255.0).expect("diff");
    eprintln!(
        "direct-form SVM PRE vs POST: coverage {} / {} (smooth model {}), mean {:.4} max {:.4} over {}",
        pre.coverage(),
        post.coverage(),
        reference.coverage(),
        d.mean,
        d.max,
        d.pixels_over
    );
    assert!(pre.coverage() > 1000, "{}", pre.coverage());
    // The far vector changes nothing: PRE equals the smooth model's PRE.
    assert!(pre.diff(&reference, 2.0 / 255.0).expect("diff").pixels_over == 0);
    assert!(d.mean < 1.0 / 255.0, "{}", d.mean);
    assert!(d.pixels_over * 100 <= (s.width * s.height) as usize);
    scene.finish();
}

/// Frames in flight against one frame at a time, PRE at 256³ → 512² on
/// lavapipe: `cargo test --release --test raycast -- --ignored --nocapture
/// bench_frames_in_flight`. Both loops render the same orbit; "in flight"
/// submits frame i + 1 before reading back frame i, so the host's readback
/// copy and the next frame's setup overlap the draw. Rounds alternate;
/// `VOLPAINT_BENCH_SIZE` (256), `VOLPAINT_BENCH_FRAMES` (24 per loop).
#[test]
#[ignore]
fn bench_frames_in_flight() {
    let env = |k: &str| std::env::var(k).ok().and_then(|s| s.parse().ok());
    let size: usize = env("VOLPAINT_BENCH_SIZE").unwrap_or(256);
    let frames: usize = env("VOLPAINT_BENCH_FRAMES").unwrap_or(24);
    let mut scene = Scene::new(size);
    let m = model(4.0);
    let mut certainty = scene
        .classifier
        .classify_to_image(&m, &scene.spec, &GpuClassifyOptions::default())
        .expect("classify");
    let view = |i: usize| RenderSettings {
        camera: OrbitCamera::new(30.0 + 3.0 * i as f32, 20.0, 3.0),
        ..settings(512)
    };
    let caster = &mut scene.caster;
    // Warm-up: the pipeline and both slots' targets exist before timing.
    for i in 0..2 {
        let _ = caster.render_pre(&mut [&mut certainty.image], None, &[material()], &view(i));
    }
    let mut one_at_a_time = Vec::new();
    let mut in_flight = Vec::new();
    for _round in 0..3 {
        let started = Instant::now();
        for i in 0..frames {
            let frame = caster
                .render_pre(&mut [&mut certainty.image], None, &[material()], &view(i))
                .expect("render");
            assert!(frame.coverage() > 0);
        }
        one_at_a_time.push(started.elapsed().as_secs_f64() / frames as f64);
        let started = Instant::now();
        let mut pending = std::collections::VecDeque::new();
        for i in 0..frames {
            pending.push_back(
                caster
                    .submit_pre(&mut [&mut certainty.image], None, &[material()], &view(i))
                    .expect("submit"),
            );
            if pending.len() == 2 {
                let frame = caster
                    .finish(pending.pop_front().expect("pending"))
                    .expect("finish");
                assert!(frame.coverage() > 0);
            }
        }
        for frame in pending {
            assert!(caster.finish(frame).expect("finish").coverage() > 0);
        }
        in_flight.push(started.elapsed().as_secs_f64() / frames as f64);
    }
    let best = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    eprintln!(
        "adapter {}; PRE {size}³ → 512², {frames} frames per loop, 3 rounds\n\
         one at a time: {:?} ms/frame (best {:.1})\n\
         two in flight: {:?} ms/frame (best {:.1})\n\
         ratio (one at a time / in flight, best): {:.2}",
        scene.ctx.adapter().name,
        one_at_a_time
            .iter()
            .map(|s| (s * 1e4).round() / 10.0)
            .collect::<Vec<_>>(),
        best(&one_at_a_time) * 1e3,
        in_flight
            .iter()
            .map(|s| (s * 1e4).round() / 10.0)
            .collect::<Vec<_>>(),
        best(&in_flight) * 1e3,
        best(&one_at_a_time) / best(&in_flight),
    );
    drop(certainty);
    scene.finish();
}
