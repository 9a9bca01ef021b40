//! Bricks through the Vulkan compute classifier (lavapipe, validation on):
//! each brick is uploaded with its halo and its interior read back; the
//! result must match the in-memory GPU path and the CPU within the GPU
//! tolerance (R32F: 1e-4, as tests/gpu_classify.rs; the brick's position
//! offset is folded into the position matrix in f64 and rounded once, so
//! positions may differ from the whole-volume upload in the last f32 bit).

mod gpu_support;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use volpaint::bricks::{self, gpu::GpuBricks, Block, BrickOptions, Engine};
use volpaint::classify::apply::classify_volume;
use volpaint::classify::mlp::{Mlp, MlpParams};
use volpaint::classify::model::AnyClassifier;
use volpaint::classify::Classifier;
use volpaint::features::{BankSpec, FeatureSpec, Inputs, PositionMode};
use volpaint::gpu::bank::{BankFormat, BankOptions};
use volpaint::gpu::{CertaintyFormat, GpuClassifier, GpuClassifyOptions, WeightSource};
use volpaint::volume::chunks::{MemorySink, VolumeChunks};
use volpaint::volume::{Volume, VoxelData};

use gpu_support::{assert_no_validation_messages, context};

const TOL_R32F: f32 = 1e-4;

fn volume(dims: [usize; 3]) -> Volume {
    let mut r = Pcg64::seed_from_u64(3);
    let n: usize = dims.iter().product();
    let v: Vec<u16> = (0..n)
        .map(|i| ((i % 97) as f32 * 20.0 + r.random_range(0.0f32..300.0)) as u16)
        .collect();
    let spacing = [0.9f32, 1.0, 1.7];
    Volume::new(
        dims,
        spacing,
        volpaint::volume::axis_aligned_affine(spacing),
        1,
        VoxelData::U16(v),
    )
    .unwrap()
}

fn mlp(n_inputs: usize) -> AnyClassifier {
    let mut r = Pcg64::seed_from_u64(5);
    let mut draw =
        |n: usize| -> Vec<f32> { (0..n).map(|_| r.random_range(-2.0f32..2.0)).collect() };
    let (w1, b1, w2) = (draw(8 * n_inputs), draw(8), draw(8));
    AnyClassifier::Mlp(
        Mlp::from_weights(n_inputs, &w1, &b1, &w2, 0.1, MlpParams::default()).unwrap(),
    )
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// `net` on `vol` through GPU bricks of 8³ chunks (several bricks, each
/// with the spec's halo), the certainty of the whole volume.
fn bricked_on_gpu(
    ctx: &std::sync::Arc<volpaint::gpu::GpuContext>,
    vol: &Volume,
    spec: &FeatureSpec,
    net: &AnyClassifier,
    options: GpuClassifyOptions,
) -> Vec<f32> {
    let chunk = [8, 8, 8];
    let source = VolumeChunks { volume: vol, chunk };
    let sink = MemorySink::new(vol.dims(), chunk, 1);
    let mut engine = GpuBricks::new(ctx, vec![net.clone()], options);
    let refs: Vec<&dyn Classifier> = vec![net.as_classifier()];
    let opts = BrickOptions {
        memory_limit_bytes: 64 << 20,
        block: Block::ALL,
        show_progress: false,
    };
    let report =
        bricks::classify_chunked(&source, spec, &refs, &sink, &opts, Engine::Gpu(&mut engine))
            .unwrap();
    assert!(report.bricks > 1, "several bricks: {report:?}");
    sink.into_inner().remove(0)
}

#[test]
fn gpu_bricks_match_the_whole_volume_gpu_and_cpu_paths() {
    let ctx = context();
    let vol = volume([30, 21, 17]);
    let options = GpuClassifyOptions {
        format: CertaintyFormat::R32Float,
        weights: WeightSource::Auto,
        ..GpuClassifyOptions::default()
    };
    for position in [Some(PositionMode::Grid), Some(PositionMode::WorldMm)] {
        let spec = FeatureSpec::for_volume(
            &vol,
            Inputs {
                position,
                ..Inputs::all(1)
            },
        )
        .unwrap();
        let net = mlp(spec.len());
        let cpu = classify_volume(net.as_classifier(), &spec, &vol, false).unwrap();
        let mut whole = GpuClassifier::new(&ctx);
        whole.upload(&vol).unwrap();
        let gpu_whole = whole.classify(&net, &spec, &options).unwrap().values;
        let bricked = bricked_on_gpu(&ctx, &vol, &spec, &net, options);
        let (vs_whole, vs_cpu) = (max_diff(&bricked, &gpu_whole), max_diff(&bricked, &cpu));
        eprintln!(
            "{position:?}: |bricked - whole GPU| {vs_whole:.2e}, |bricked - CPU| {vs_cpu:.2e}"
        );
        assert!(
            vs_whole <= TOL_R32F && vs_cpu <= TOL_R32F,
            "{vs_whole} {vs_cpu}"
        );
    }
    assert_no_validation_messages(ctx.validation_log());
}

/// Bank models through GPU bricks: each brick carries the bank's halo and
/// filters with the whole volume's kernel radii, so its interior gets the
/// whole volume's features (R32F: the CPU's bits, eigenvalues aside).
#[test]
fn gpu_bricks_of_a_bank_model_match_the_whole_volume() {
    let ctx = context();
    let vol = volume([30, 21, 17]);
    let bank = BankSpec::new(&volpaint::features::DEFAULT_GROUPS, &[1.0, 2.5]).unwrap();
    let inputs = Inputs {
        value: true,
        gradient: false,
        neighbors: false,
        position: Some(PositionMode::Grid),
    };
    let spec = FeatureSpec::for_volume_with_bank(&vol, inputs, Some(bank))
        .unwrap()
        .0;
    let options = GpuClassifyOptions {
        format: CertaintyFormat::R32Float,
        bank: BankOptions {
            format: BankFormat::R32Float,
            tiled: None,
        },
        ..GpuClassifyOptions::default()
    };
    let net = mlp(spec.len());
    let cpu = classify_volume(net.as_classifier(), &spec, &vol, false).unwrap();
    let mut whole = GpuClassifier::new(&ctx);
    whole.upload(&vol).unwrap();
    let first = whole.classify(&net, &spec, &options).unwrap();
    // The same bank again: its images are reused, the result is the same.
    let again = whole.classify(&net, &spec, &options).unwrap();
    assert!(first.timing.bank_wall_s > 0.0 && again.timing.bank_wall_s == 0.0);
    assert_eq!(first.values, again.values);
    assert!(whole.bank_bytes() > 0);
    let bricked = bricked_on_gpu(&ctx, &vol, &spec, &net, options);
    let (vs_whole, vs_cpu) = (max_diff(&bricked, &first.values), max_diff(&bricked, &cpu));
    eprintln!("bank: |bricked - whole GPU| {vs_whole:.2e}, |bricked - CPU| {vs_cpu:.2e}");
    assert!(
        vs_whole <= TOL_R32F && vs_cpu <= TOL_R32F,
        "{vs_whole} {vs_cpu}"
    );
    assert_no_validation_messages(ctx.validation_log());
}
