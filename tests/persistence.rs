//! What users save: model files (versioned JSON, atomic, validated, with
//! domain-shift warnings) and label files (NIfTI on the data's grid).

use volpaint::classify::apply::classify_volume;
use volpaint::classify::mlp::MlpParams;
use volpaint::classify::model::{ApplyWarning, ModelFile, SourceInfo};
use volpaint::classify::svm::SvmParams;
use volpaint::classify::train::{train_material, LearnerChoice};
use volpaint::features::{FeatureSpec, Inputs, PositionMode};
use volpaint::paint::phantom_strokes;
use volpaint::paint::{LabelVolume, PaintSession};
use volpaint::volume::phantom::{generate, PhantomParams};
use volpaint::volume::{Volume, VoxelData};

fn painted(size: usize) -> (Volume, LabelVolume) {
    let ph = generate(&PhantomParams {
        size,
        ..PhantomParams::default()
    })
    .unwrap();
    let mut paint = PaintSession::for_volume(&ph.volume);
    for s in &phantom_strokes(&ph) {
        paint.apply(s).unwrap();
    }
    (ph.volume, paint.into_labels())
}

fn model_for(
    volume: &Volume,
    labels: &LabelVolume,
    inputs: Inputs,
    learner: LearnerChoice,
) -> ModelFile {
    let spec = FeatureSpec::for_volume(volume, inputs).unwrap();
    let trained = train_material(volume, labels, &spec, 1, &learner, None).unwrap();
    ModelFile::new(spec, vec![trained.material], SourceInfo::of(volume, None))
}

#[test]
fn model_round_trip_predicts_identically_and_stays_small() {
    let (volume, labels) = painted(40);
    let dir = tempfile::tempdir().unwrap();
    for learner in [
        LearnerChoice::Mlp(MlpParams::default()),
        LearnerChoice::Svm(SvmParams::default()),
    ] {
        let model = model_for(&volume, &labels, Inputs::all(1), learner);
        let path = dir.path().join("m.json");
        model.save(&path).unwrap();
        let bytes = std::fs::metadata(&path).unwrap().len();
        let loaded = ModelFile::load(&path).unwrap();
        assert_eq!(loaded.features, model.features);
        let a = classify_volume(
            model.materials[0].classifier.as_classifier(),
            &model.features,
            &volume,
            false,
        )
        .unwrap();
        let b = classify_volume(
            loaded.materials[0].classifier.as_classifier(),
            &loaded.features,
            &volume,
            false,
        )
        .unwrap();
        // Floats are written with round-trip precision: bit-identical certainty.
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
        if model.materials[0].classifier.kind_name() == "mlp" {
            assert!(bytes < 30_000, "11-8-1 model is {bytes} bytes");
        }
        // No temporary file left beside it.
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }
}

#[test]
fn bad_model_files_are_refused_with_reasons() {
    let (volume, labels) = painted(32);
    let model = model_for(
        &volume,
        &labels,
        Inputs::all(1),
        LearnerChoice::Mlp(MlpParams::default()),
    );
    let json = model.to_json();
    let err = |text: &str| {
        ModelFile::from_json(text, "m.json")
            .unwrap_err()
            .to_string()
    };
    let current = format!("\"version\": {}", volpaint::classify::model::VERSION);
    assert!(
        json.contains(&current),
        "the file records the current version"
    );
    assert!(err(&json.replace(&current, "\"version\": 7")).contains("version 7"));
    assert!(err(&json.replace("volpaint-model", "other-model")).contains("format"));
    assert!(err(&json[..json.len() / 2]).contains("m.json"));
    // A classifier whose input count disagrees with the feature spec.
    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    v["features"]["inputs"]["neighbors"] = serde_json::Value::Bool(false);
    let e = err(&v.to_string());
    assert!(e.contains("inputs"), "{e}");
}

#[test]
fn applying_to_a_shifted_or_other_grid_volume_warns() {
    let (volume, labels) = painted(32);
    let model = model_for(
        &volume,
        &labels,
        Inputs::all(1),
        LearnerChoice::Mlp(MlpParams::default()),
    );
    assert!(
        model.check_volume(&volume).unwrap().is_empty(),
        "no warning on its own volume"
    );

    // The same scan with intensities doubled: a domain shift.
    let doubled: Vec<f32> = (0..volume.voxel_count())
        .map(|i| 2.0 * volume.data().get_f32(i))
        .collect();
    let shifted = Volume::new(
        volume.dims(),
        volume.spacing_mm(),
        volume.world_from_voxel(),
        1,
        VoxelData::F32(doubled),
    )
    .unwrap();
    let w = model.check_volume(&shifted).unwrap();
    assert!(
        matches!(w.as_slice(), [ApplyWarning::IntensityShift { .. }]),
        "{w:?}"
    );
    // Percentile normalisation maps the doubled scan back onto the trained features.
    let spec = model.spec_with_percentile_normalisation(&shifted);
    let clf = model.materials[0].classifier.as_classifier();
    let a = classify_volume(clf, &model.features, &volume, false).unwrap();
    let b = classify_volume(clf, &spec, &shifted, false).unwrap();
    let max_diff = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    // Doubling is exact in f32 and the percentiles double exactly, so the
    // normalised features agree to rounding (~1e-7); 1e-4 leaves room for
    // the sigmoid's slope.
    assert!(max_diff < 1e-4, "max certainty difference {max_diff}");

    // Grid position on another grid warns; without position it does not.
    let (other, _) = painted(40);
    let w = model.check_volume(&other).unwrap();
    assert!(
        w.iter()
            .any(|w| matches!(w, ApplyWarning::PositionOnOtherGrid { .. })),
        "{w:?}"
    );
    let no_pos = Inputs {
        position: None,
        ..Inputs::all(1)
    };
    let portable = model_for(
        &volume,
        &labels,
        no_pos,
        LearnerChoice::Mlp(MlpParams::default()),
    );
    assert!(!portable
        .check_volume(&other)
        .unwrap()
        .iter()
        .any(|w| matches!(w, ApplyWarning::PositionOnOtherGrid { .. })));
    let world = Inputs {
        position: Some(PositionMode::WorldMm),
        ..Inputs::all(1)
    };
    let world_model = model_for(
        &volume,
        &labels,
        world,
        LearnerChoice::Mlp(MlpParams::default()),
    );
    assert!(!world_model
        .check_volume(&other)
        .unwrap()
        .iter()
        .any(|w| matches!(w, ApplyWarning::PositionOnOtherGrid { .. })));
    // RGB data cannot take a scalar model.
    let rgb = generate(&PhantomParams {
        size: 32,
        rgb: true,
        ..PhantomParams::default()
    })
    .unwrap();
    assert!(model.check_volume(&rgb.volume).is_err());
}

#[test]
fn label_files_round_trip_and_refuse_other_grids() {
    let (volume, labels) = painted(32);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("labels.nii.gz");
    labels.save_nifti(&path, &volume).unwrap();
    let back = LabelVolume::load_nifti(&path, &volume).unwrap();
    assert_eq!(back, labels);
    let (other, _) = painted(40);
    let e = LabelVolume::load_nifti(&path, &other)
        .unwrap_err()
        .to_string();
    assert!(e.contains("different grid"), "{e}");
    assert!(labels.save_nifti(&path, &other).is_err());
}

/// Saved files get the usual permissions of a new file (0666 less the
/// umask), not tempfile's private 0600.
#[cfg(target_os = "linux")]
#[test]
fn atomic_writes_get_the_umask_permissions() {
    use std::os::unix::fs::PermissionsExt;
    let status = std::fs::read_to_string("/proc/self/status").expect("status");
    let umask = status
        .lines()
        .find_map(|l| l.strip_prefix("Umask:"))
        .map(|v| u32::from_str_radix(v.trim(), 8).expect("octal umask"))
        .expect("Umask line");
    let dir = tempfile::tempdir().expect("dir");
    let path = dir.path().join("model.json");
    volpaint::volume::write_atomic(&path, b"{}").expect("write");
    let mode = std::fs::metadata(&path).expect("meta").permissions().mode() & 0o777;
    assert_eq!(mode, 0o666 & !umask, "mode {mode:o}, umask {umask:o}");
}
