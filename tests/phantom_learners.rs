//! Both learners, trained from the phantom's built-in strokes with all 11
//! inputs, beat the best single intensity interval (the best any 1-D
//! transfer function can do) by a clear margin in Dice against the truth.

use volpaint::classify::apply::classify_volume;
use volpaint::classify::metrics::{best_interval_dice, certainty_to_mask, dice};
use volpaint::classify::mlp::MlpParams;
use volpaint::classify::svm::SvmParams;
use volpaint::classify::train::{train_material, LearnerChoice};
use volpaint::features::{FeatureSpec, Inputs};
use volpaint::paint::phantom_strokes;
use volpaint::paint::PaintSession;
use volpaint::volume::phantom::{generate, PhantomParams, Tissue};

fn check(rgb: bool) {
    let ph = generate(&PhantomParams {
        size: 128,
        rgb,
        ..PhantomParams::default()
    })
    .unwrap();
    let v = &ph.volume;
    let mut paint = PaintSession::for_volume(v);
    for s in &phantom_strokes(&ph) {
        paint.apply(s).unwrap();
    }
    let truth = ph.truth_mask(Tissue::Brain);
    let spec = FeatureSpec::for_volume(v, Inputs::all(v.channels())).unwrap();
    assert_eq!(spec.len(), if rgb { 24 } else { 11 });
    // The baseline sees the value (scalar) or each colour channel (RGB; the best of the three).
    let baseline = (0..v.channels())
        .map(|c| {
            let values: Vec<f32> = (0..v.voxel_count())
                .map(|i| v.data().get_f32(i * v.channels() + c))
                .collect();
            best_interval_dice(&values, &truth).0
        })
        .fold(0.0, f64::max);
    for learner in [
        LearnerChoice::Mlp(MlpParams::default()),
        LearnerChoice::Svm(SvmParams::default()),
    ] {
        let trained = train_material(v, paint.labels(), &spec, 1, &learner, None).unwrap();
        let certainty =
            classify_volume(trained.material.classifier.as_classifier(), &spec, v, false).unwrap();
        assert!(certainty.iter().all(|c| (0.0..=1.0).contains(c)));
        let d = dice(&certainty_to_mask(&certainty, 0.5), &truth);
        println!(
            "{} phantom, {}: Dice {d:.4} vs best interval {baseline:.4}",
            if rgb { "RGB" } else { "scalar" },
            trained.material.classifier.summary()
        );
        // "A clear margin": 0.1 Dice. The baseline is ~0.71; the learners
        // reach ~0.9+ because neighbourhood and position separate brain from scalp.
        assert!(
            d > baseline + 0.1,
            "Dice {d:.4} does not clearly beat the interval {baseline:.4}"
        );
    }
}

#[test]
fn scalar_phantom_learners_beat_best_interval() {
    check(false);
}

#[test]
fn rgb_phantom_learners_beat_best_interval() {
    check(true);
}
