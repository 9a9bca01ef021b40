//! The viewer's application core without a window: paint, undo, materials,
//! training (synchronous and on the worker thread), classified slices and
//! images, sessions, autosave/recovery and scripts.

use std::path::Path;
use std::time::{Duration, Instant};
use volpaint::paint::{phantom_strokes, tissue_paint_label};

use volpaint::app::{
    classify_slice, colour_bar, colour_map, least_certain_region, slice_voxel_index, Action,
    AppError, AppOptions, AppState, HostStep, Learner, MaterialId, Outcome, Played, Recovery,
    RenderMode, Script, ScriptError, ScriptRunner, Tool, ViewMode, CERTAINTY_HIGH_RGB,
    CERTAINTY_LOW_RGB, PAINT_IN_RGB,
};
use volpaint::classify::mlp::{Mlp, MlpParams};
use volpaint::classify::model::AnyClassifier;
use volpaint::paint::{Axis, Stroke, LABEL_OUT};
use volpaint::volume::phantom::{self, Phantom, PhantomParams, Tissue};
use volpaint::volume::Volume;

/// Small enough for a fast suite, large enough that the phantom has every
/// tissue and its built-in strokes.
const SIZE: usize = 48;

fn options() -> AppOptions {
    AppOptions {
        background_training: false,
        autosave: false,
        ..AppOptions::default()
    }
}

fn phantom(size: usize) -> Phantom {
    phantom::generate(&PhantomParams {
        size,
        ..PhantomParams::default()
    })
    .expect("phantom")
}

fn app_with(ph: &Phantom, opts: AppOptions) -> AppState {
    let source = volpaint::app::VolumeSource::Phantom {
        size: SIZE,
        seed: PhantomParams::default().seed,
        rgb: false,
    };
    AppState::new(ph.volume.clone(), source, opts).expect("app")
}

/// The phantom's brain ("in" for material 1) and "out" strokes.
fn paint_brain(app: &mut AppState, ph: &Phantom) -> usize {
    phantom_strokes(ph)
        .iter()
        .filter(|s| s.label == tissue_paint_label(Tissue::Brain) || s.label == LABEL_OUT)
        .map(|s| app.paint_stroke(s).expect("stroke"))
        .sum()
}

/// Writes `ph`'s volume as a Zarr pyramid of at most `max_levels` levels
/// with `chunk`-sized chunks; returns the number of levels written.
fn write_phantom_pyramid(
    ph: &Phantom,
    store: &Path,
    chunk: [usize; 3],
    max_levels: usize,
) -> usize {
    use volpaint::volume::chunks::VolumeChunks;
    use volpaint::volume::zarr::{self, Compression, PyramidOptions};
    zarr::write_pyramid(
        &VolumeChunks {
            volume: &ph.volume,
            chunk,
        },
        store,
        "phantom",
        &PyramidOptions {
            chunk,
            compression: Compression::default(),
            max_levels,
            show_progress: false,
        },
    )
    .expect("pyramid")
}

fn mlp_weights(app: &AppState, id: MaterialId) -> Vec<f32> {
    match app.material(id).and_then(|m| m.model.as_ref()) {
        Some(t) => match t.classifier.as_ref() {
            AnyClassifier::Mlp(m) => m.parameters().to_vec(),
            AnyClassifier::Svm(_) => panic!("expected an MLP"),
        },
        None => panic!("material {} has no model", id.0),
    }
}

fn dist(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| f64::from(x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// Mean certainty of the classified Z slice over voxels of `tissue`.
fn mean_on(app: &AppState, ph: &Phantom, tissue: Tissue) -> f64 {
    let c = app.classified_slice(Axis::Z).expect("classified slice");
    let dims = ph.volume.dims();
    let (mut sum, mut n) = (0.0, 0usize);
    for v in 0..c.height {
        for u in 0..c.width {
            let i = slice_voxel_index(dims, Axis::Z, c.slice, u, v);
            if ph.truth[i] == tissue.label() {
                sum += f64::from(c.certainty[v * c.width + u]);
                n += 1;
            }
        }
    }
    assert!(n > 0, "no {tissue:?} on the slice");
    sum / n as f64
}

#[test]
fn stroke_changes_labels_and_after_training_the_classified_slice() {
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    assert_eq!(app.labels().painted_count(), 0);
    assert!(app.classified_slice(Axis::Z).is_none());
    let painted = paint_brain(&mut app, &ph);
    assert!(painted > 0);
    assert_eq!(app.labels().painted_count(), painted);
    assert!(app.has_unsaved_changes());

    let stats = app.train_for(Duration::from_millis(400));
    assert!(stats.steps_total > 0 && stats.samples > 0, "{stats:?}");
    assert!(stats.error.is_some_and(|e| e < 0.2), "{stats:?}");
    // The classified slice separates brain from background (mid Z slice,
    // where the built-in strokes are).
    let brain = mean_on(&app, &ph, Tissue::Brain);
    let background = mean_on(&app, &ph, Tissue::Background);
    assert!(
        brain > 0.7 && background < 0.3,
        "brain {brain}, background {background}"
    );
    let before = app.classified_slice(Axis::Z).unwrap().clone();

    // An "out" stroke across the brain on this slice must change both the
    // labels and, after training, the classified slice.
    let z = app.view().slices[2];
    let c = (SIZE / 2) as f32;
    let outcome = app
        .apply(Action::Paint {
            axis: Axis::Z,
            slice: Some(z),
            points: vec![[c - 3.0, c], [c + 3.0, c]],
            coords: Default::default(),
            tool: Some(Tool::Out),
            radius_mm: Some(1.5),
        })
        .unwrap();
    assert!(matches!(outcome, Outcome::Painted { voxels } if voxels > 0));
    app.train_for(Duration::from_millis(200));
    let after = app.classified_slice(Axis::Z).unwrap();
    assert!(after.generation > before.generation);
    let changed = dist(&before.certainty, &after.certainty);
    assert!(changed > 0.1, "classified slice did not change ({changed})");
    assert!(app.status().last_classify_ms.is_some());
}

#[test]
fn undo_redo_through_actions() {
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    let z = app.view().slices[2];
    let stroke = |tool| Action::Paint {
        axis: Axis::Z,
        slice: Some(z),
        points: vec![[10.0, 10.0], [20.0, 12.0]],
        coords: Default::default(),
        tool: Some(tool),
        radius_mm: Some(2.0),
    };
    let Outcome::Painted { voxels: n1 } = app.apply(stroke(Tool::In)).unwrap() else {
        panic!()
    };
    assert!(n1 > 0);
    assert_eq!(app.labels().count(MaterialId(1).label()), n1);
    assert_eq!(app.status().painted_in, n1);
    // Erase half of it.
    let erase = Action::Paint {
        axis: Axis::Z,
        slice: Some(z),
        points: vec![[10.0, 10.0]],
        coords: Default::default(),
        tool: Some(Tool::Erase),
        radius_mm: Some(2.0),
    };
    let Outcome::Painted { voxels: n2 } = app.apply(erase).unwrap() else {
        panic!()
    };
    assert!(n2 > 0 && n2 < n1);
    assert_eq!(app.labels().count(2), n1 - n2);
    assert_eq!(
        app.apply(Action::Undo).unwrap(),
        Outcome::Undone { voxels: n2 }
    );
    assert_eq!(app.labels().count(2), n1);
    assert_eq!(
        app.apply(Action::Undo).unwrap(),
        Outcome::Undone { voxels: n1 }
    );
    assert_eq!(app.labels().painted_count(), 0);
    assert_eq!(app.status().painted_in, 0);
    assert_eq!(
        app.apply(Action::Undo).unwrap(),
        Outcome::Undone { voxels: 0 }
    );
    assert_eq!(
        app.apply(Action::Redo).unwrap(),
        Outcome::Redone { voxels: n1 }
    );
    assert_eq!(app.status().painted_in, n1);
    // A new stroke clears redo.
    app.apply(stroke(Tool::Out)).unwrap();
    // The status counts come from the paint index: they match a scan.
    let s = app.status();
    assert!(s.painted_out > 0);
    assert_eq!(s.painted_in + s.painted_out, app.labels().painted_count());
    assert_eq!(
        app.apply(Action::Redo).unwrap(),
        Outcome::Redone { voxels: 0 }
    );
    assert_eq!(app.status().redo_len, 0);

    // A stroke with the label of a material the session lacks creates it.
    app.paint_stroke(&Stroke {
        axis: Axis::Z,
        slice: z,
        points: vec![[30.0, 30.0]],
        radius_vox: 1.0,
        label: MaterialId(3).label(),
    })
    .unwrap();
    assert!(app.material(MaterialId(3)).is_some());
    assert_eq!(
        app.view().selected,
        Some(MaterialId(1)),
        "selection unchanged"
    );

    // Millimetre coordinates: the same points in mm on a 1 mm grid paint
    // the same voxels.
    let mut other = app_with(&ph, options());
    other
        .apply(Action::Paint {
            axis: Axis::Z,
            slice: Some(z),
            points: vec![[10.0, 10.0], [20.0, 12.0]],
            coords: volpaint::app::Coords::Mm,
            tool: Some(Tool::In),
            radius_mm: Some(2.0),
        })
        .unwrap();
    assert_eq!(other.labels().count(2), n1);
}

#[test]
fn materials_add_rename_recolour_hide_delete() {
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    assert_eq!(app.materials().len(), 1);
    assert_eq!(app.view().selected, Some(MaterialId(1)));
    let Outcome::MaterialAdded(id2) = app
        .apply(Action::AddMaterial {
            name: Some("lesion".into()),
        })
        .unwrap()
    else {
        panic!()
    };
    assert_eq!(id2, MaterialId(2));
    assert_eq!(
        app.view().selected,
        Some(id2),
        "the newest material is selected"
    );
    assert_eq!(app.material(id2).unwrap().name, "lesion");

    app.apply(Action::RenameMaterial {
        material: id2,
        name: "tumour".into(),
    })
    .unwrap();
    assert_eq!(app.material(id2).unwrap().name, "tumour");
    assert!(app
        .apply(Action::RenameMaterial {
            material: id2,
            name: "  ".into()
        })
        .is_err());
    app.apply(Action::RecolourMaterial {
        material: id2,
        colour: [0.2, 0.4, 0.6],
    })
    .unwrap();
    assert_eq!(app.material(id2).unwrap().colour, [0.2, 0.4, 0.6]);
    assert!(matches!(
        app.apply(Action::RecolourMaterial {
            material: id2,
            colour: [2.0, 0.0, 0.0]
        }),
        Err(AppError::Invalid(_))
    ));
    assert!(matches!(
        app.apply(Action::SelectMaterial {
            material: MaterialId(9)
        }),
        Err(AppError::NoMaterial(9))
    ));

    // Paint material 2 and material 1; hiding material 1 (not selected)
    // removes its paint colour from the palette; the selected one's "in"
    // paint is always shown.
    let z = app.view().slices[2];
    app.paint_polyline(Axis::Z, z, vec![[5.0, 5.0]], Tool::In, 1.0)
        .unwrap();
    app.apply(Action::SelectMaterial {
        material: MaterialId(1),
    })
    .unwrap();
    app.paint_polyline(Axis::Z, z, vec![[30.0, 30.0]], Tool::In, 1.0)
        .unwrap();
    let palette = app.paint_palette();
    let [r, g, b] = PAINT_IN_RGB;
    assert_eq!(palette.colours[2], Some([r, g, b, 170]));
    assert!(palette.colours[3].is_some());
    app.apply(Action::SetMaterialVisible {
        material: id2,
        visible: false,
    })
    .unwrap();
    assert!(app.paint_palette().colours[3].is_none());

    // Delete material 2: its paint goes, material 1's stays.
    let n2 = app.labels().count(3);
    let n1 = app.labels().count(2);
    assert!(n1 > 0 && n2 > 0);
    let out = app.apply(Action::DeleteMaterial { material: id2 }).unwrap();
    assert_eq!(
        out,
        Outcome::MaterialDeleted {
            material: id2,
            paint_erased: n2
        }
    );
    assert!(app.material(id2).is_none());
    assert_eq!(app.labels().count(3), 0);
    assert_eq!(app.labels().count(2), n1);
    // Deleting the selected material selects the newest remaining one.
    app.apply(Action::AddMaterial { name: None }).unwrap();
    app.apply(Action::DeleteMaterial {
        material: MaterialId(2),
    })
    .unwrap();
    assert_eq!(app.view().selected, Some(MaterialId(1)));
}

#[test]
fn only_the_selected_material_trains() {
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    // Material 1 (brain) and material 2 (lesion) with the built-in strokes.
    app.apply(Action::AddMaterial {
        name: Some("lesion".into()),
    })
    .unwrap();
    for s in &phantom_strokes(&ph) {
        app.paint_stroke(s).unwrap();
    }
    assert!(
        app.labels().count(3) > 0,
        "the phantom has lesion strokes at this size"
    );
    // Material 2 is selected (newest): only it trains.
    app.apply(Action::Train { ms: 150 }).unwrap();
    assert!(app.material(MaterialId(2)).unwrap().model.is_some());
    assert!(app.material(MaterialId(1)).unwrap().model.is_none());
    assert_eq!(app.status().training.material, Some(MaterialId(2)));
    let w2 = mlp_weights(&app, MaterialId(2));
    // Selecting material 1 trains it and leaves material 2 alone.
    app.apply(Action::SelectMaterial {
        material: MaterialId(1),
    })
    .unwrap();
    app.apply(Action::Train { ms: 150 }).unwrap();
    assert!(app.material(MaterialId(1)).unwrap().model.is_some());
    assert_eq!(mlp_weights(&app, MaterialId(2)), w2);
}

#[test]
fn new_paint_refines_the_network_instead_of_restarting() {
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    paint_brain(&mut app, &ph);
    let s1 = app.train_for(Duration::from_millis(300));
    let w1 = mlp_weights(&app, MaterialId(1));
    let n_inputs = app
        .material(MaterialId(1))
        .unwrap()
        .model
        .as_ref()
        .unwrap()
        .spec
        .len();
    let init = Mlp::new(n_inputs, MlpParams::default()).unwrap();
    let w0 = init.parameters().to_vec();
    assert!(dist(&w1, &w0) > 0.1, "training moved the weights");

    // More paint: an "out" stroke on the scalp side of a slice.
    let y = app.view().slices[1];
    app.paint_polyline(Axis::Y, y, vec![[2.0, 2.0], [6.0, 2.0]], Tool::Out, 1.0)
        .unwrap();
    let s2 = app.train_for(Duration::from_millis(60));
    let w2 = mlp_weights(&app, MaterialId(1));
    assert_ne!(w2, w1, "the new paint trained");
    // Continued, not restarted: the iteration count keeps growing and the
    // weights stay near the refined ones, not near a fresh initialisation.
    assert!(
        s2.iterations_total > s1.iterations_total,
        "{s1:?} -> {s2:?}"
    );
    assert!(s2.steps_total > s1.steps_total);
    assert!(s2.samples > s1.samples);
    assert!(
        dist(&w2, &w1) < dist(&w2, &w0),
        "w2-w1 {} vs w2-w0 {}",
        dist(&w2, &w1),
        dist(&w2, &w0)
    );

    // Changing the learner restarts it (a network of another size).
    app.apply(Action::SetLearner {
        material: None,
        learner: Learner::Mlp { hidden: 4 },
    })
    .unwrap();
    assert!(app.material(MaterialId(1)).unwrap().model.is_none());
    let s3 = app.train_for(Duration::from_millis(60));
    assert!(s3.iterations_total < s2.iterations_total);
    assert_eq!(
        mlp_weights(&app, MaterialId(1)).len(),
        n_inputs * 4 + 4 + 4 + 1
    );
}

#[test]
fn svm_learner_trains_and_classifies() {
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    app.apply(Action::SetLearner {
        material: None,
        learner: Learner::Svm {
            c: 1.0,
            gamma: None,
        },
    })
    .unwrap();
    paint_brain(&mut app, &ph);
    // Returns as soon as SMO converges; the budget is slack for a loaded CI.
    let stats = app.train_for(Duration::from_millis(5000));
    assert!(stats.converged, "{stats:?}");
    let brain = mean_on(&app, &ph, Tissue::Brain);
    let background = mean_on(&app, &ph, Tissue::Background);
    assert!(
        brain > 0.6 && background < 0.3,
        "brain {brain}, background {background}"
    );
}

#[test]
fn session_save_load_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    paint_brain(&mut app, &ph);
    app.train_for(Duration::from_millis(150));
    app.apply(Action::AddMaterial {
        name: Some("second".into()),
    })
    .unwrap();
    app.apply(Action::RecolourMaterial {
        material: MaterialId(2),
        colour: [0.1, 0.9, 0.3],
    })
    .unwrap();
    app.apply(Action::SetSlice {
        axis: Axis::X,
        slice: 7,
        over_ms: 0,
    })
    .unwrap();
    app.apply(Action::SetViewMode {
        axis: Some(Axis::Y),
        mode: ViewMode::Overlay,
    })
    .unwrap();
    app.apply(Action::TogglePrePost).unwrap();
    app.apply(Action::Orbit {
        d_azimuth_deg: 15.0,
        d_elevation_deg: -5.0,
        over_ms: 0,
    })
    .unwrap();
    app.apply(Action::SelectMaterial {
        material: MaterialId(1),
    })
    .unwrap();
    assert!(app.has_unsaved_changes());
    let path = dir.path().join("s.json");
    app.apply(Action::SaveSession { path: path.clone() })
        .unwrap();
    assert!(!app.has_unsaved_changes());
    assert!(dir.path().join("s.labels.nii.gz").exists());

    let (back, warnings) = AppState::load_session(&path, options()).unwrap();
    assert!(warnings.is_empty(), "{warnings:?}");
    assert_eq!(back.labels(), app.labels());
    assert_eq!(back.view(), app.view());
    assert_eq!(back.view().render_mode, RenderMode::Post);
    assert_eq!(back.materials().len(), 2);
    for (a, b) in app.materials().iter().zip(back.materials()) {
        assert_eq!(
            (a.id, &a.name, a.colour, a.visible),
            (b.id, &b.name, b.colour, b.visible)
        );
        assert_eq!((&a.learner, a.inputs), (&b.learner, b.inputs));
        assert_eq!(a.model.is_some(), b.model.is_some());
    }
    assert_eq!(
        mlp_weights(&back, MaterialId(1)),
        mlp_weights(&app, MaterialId(1))
    );
    // The restored model gives the same classified slice.
    let (a, b) = (
        app.classified_slice(Axis::Z).unwrap(),
        back.classified_slice(Axis::Z).unwrap(),
    );
    assert_eq!(a.certainty, b.certainty);
    assert!(!back.has_unsaved_changes());

    // A session that is not one is refused with a clear message.
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, r#"{"format": "volpaint-model", "version": 1}"#).unwrap();
    let err = AppState::load_session(&bad, options())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("volpaint-session"), "{err}");
}

#[test]
fn autosave_and_recovery_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let ph = phantom(SIZE);
    let opts = AppOptions {
        autosave: true,
        autosave_interval: Duration::from_secs(60),
        recovery_dir: Some(dir.path().to_path_buf()),
        ..options()
    };
    let mut app = app_with(&ph, opts.clone());
    let t0 = Instant::now();
    // Nothing to save yet.
    assert_eq!(
        app.maybe_autosave(t0 + Duration::from_secs(120)).unwrap(),
        None
    );
    paint_brain(&mut app, &ph);
    app.train_for(Duration::from_millis(100));
    // Within the interval: no write.
    assert_eq!(app.maybe_autosave(Instant::now()).unwrap(), None);
    let later = Instant::now() + Duration::from_secs(61);
    let path = app
        .maybe_autosave(later)
        .unwrap()
        .expect("autosave written");
    assert!(path.starts_with(dir.path()));
    // Nothing changed since: no second write.
    assert_eq!(
        app.maybe_autosave(later + Duration::from_secs(61)).unwrap(),
        None
    );
    // The quit prompt still knows nothing was saved by the user.
    assert!(app.has_unsaved_changes());

    let found = Recovery::find(Some(dir.path()));
    assert_eq!(found.len(), 1, "{found:?}");
    let (restored, warnings) = found[0].restore(opts.clone()).unwrap();
    assert!(warnings.is_empty(), "{warnings:?}");
    assert_eq!(restored.labels(), app.labels());
    assert_eq!(
        mlp_weights(&restored, MaterialId(1)),
        mlp_weights(&app, MaterialId(1))
    );
    assert!(
        restored.has_unsaved_changes(),
        "a restored state is not saved yet"
    );
    drop(restored);

    // A clean quit removes the recovery files.
    app.discard_recovery();
    assert!(Recovery::find(Some(dir.path())).is_empty());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

#[test]
fn script_parse_errors_are_clear() {
    let err = |text: &str| Script::from_json(text).expect_err("error").to_string();

    let e = err(r#"[{"action": "undo"}, {"action": "paintt", "axis": "z"}]"#);
    assert!(e.contains("step 2") && e.contains("paintt"), "{e}");
    let e = err(r#"[{"action": "set_slice", "axis": "z"}]"#);
    assert!(e.contains("step 1") && e.contains("slice"), "{e}");
    let e = err(r#"[{"action": "set_slice", "axis": "z", "slice": 3, "slcie": 4}]"#);
    assert!(e.contains("slcie"), "unknown fields are errors: {e}");
    let e = err(r#"[{"action": "set_slice", "axis": "w", "slice": 3}]"#);
    assert!(e.contains("step 1") && e.contains('w'), "{e}");
    let e = err("[{\"action\": \"undo\"},\n {\"action\": ");
    assert!(matches!(
        Script::from_json("[1,"),
        Err(ScriptError::Json { .. })
    ));
    assert!(e.contains("line 2"), "{e}");
    assert!(matches!(Script::from_json("42"), Err(ScriptError::Shape)));
    assert!(matches!(
        Script::from_json(r#"{"stepz": []}"#),
        Err(ScriptError::Shape)
    ));
    let e = err(r#"[{"slice": 3}]"#);
    assert!(e.contains("action"), "{e}");

    // A valid script in both shapes, round-tripping through to_json.
    let text = r#"{"steps": [
        {"action": "set_slice", "axis": "z", "slice": 20},
        {"action": "paint", "axis": "z", "points": [[10, 10], [14, 12]], "tool": "in"},
        {"action": "set_view_mode", "mode": "classification"},
        {"action": "set_inputs", "inputs": "value,neighbors"},
        {"action": "set_learner", "learner": {"kind": "svm", "c": 2.0}},
        {"action": "screenshot", "path": "out.png"}
    ]}"#;
    let script = Script::from_json(text).unwrap();
    assert_eq!(script.steps.len(), 6);
    assert_eq!(Script::from_json(&script.to_json()).unwrap(), script);

    // Running it: a failing step names itself.
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    let outcomes = script.run(&mut app).unwrap();
    assert!(matches!(outcomes[1], Outcome::Painted { voxels } if voxels > 0));
    assert!(matches!(&outcomes[5], Outcome::Screenshot { path } if path == Path::new("out.png")));
    assert_eq!(app.view().modes, [ViewMode::Classification; 3]);
    let bad = Script::from_json(
        r#"[{"action": "undo"}, {"action": "set_slice", "axis": "x", "slice": 999}]"#,
    )
    .unwrap();
    let e = bad.run(&mut app).err().unwrap().to_string();
    assert!(
        e.contains("step 2") && e.contains("set_slice") && e.contains("999"),
        "{e}"
    );
}

/// The viewer plays scripts through the same runner in hosted mode: its own
/// steps come back (validated by the core first), everything else is
/// applied exactly as headless, and errors read the same.
#[test]
fn hosted_runner_returns_the_window_steps_and_applies_the_rest() {
    let text = r#"[
        {"action": "set_slice", "axis": "z", "slice": 20},
        {"action": "wait", "ms": 5},
        {"action": "orbit", "d_azimuth_deg": 30, "d_elevation_deg": 0, "over_ms": 400},
        {"action": "orbit", "d_azimuth_deg": 10, "d_elevation_deg": 0},
        {"action": "resize", "width": 800, "height": 600},
        {"action": "open_volume", "path": "other.nii.gz"},
        {"action": "screenshot", "path": "out.png"},
        {"action": "resize", "width": 0, "height": 600}
    ]"#;
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    let azimuth = app.view().camera.azimuth_deg;
    let mut runner = ScriptRunner::new(Script::from_json(text).unwrap());
    let mut played = Vec::new();
    let err = loop {
        match runner.play_next(&mut app, true) {
            Ok(Some(p)) => played.push(p),
            Ok(None) => panic!("the last step must fail"),
            Err(e) => break e.to_string(),
        }
    };
    assert!(matches!(
        &played[0],
        Played::Applied {
            outcome: Outcome::Done,
            ..
        }
    ));
    assert_eq!(app.view().slices[2], 20);
    let hosts: Vec<_> = played
        .iter()
        .filter_map(|p| match p {
            Played::Host(h) => Some(h.clone()),
            Played::Applied { .. } => None,
        })
        .collect();
    assert_eq!(
        hosts,
        [
            HostStep::Wait { ms: 5 },
            HostStep::Drag {
                d_azimuth_deg: 30.0,
                d_elevation_deg: 0.0,
                over_ms: 400
            },
            HostStep::Resize {
                width: 800,
                height: 600
            },
            HostStep::OpenVolume {
                path: "other.nii.gz".into()
            },
            HostStep::Screenshot,
        ]
    );
    // The instant orbit went to the core; the drag is the host's to play.
    assert!(matches!(&played[3], Played::Applied { .. }));
    assert!((app.view().camera.azimuth_deg - (azimuth + 10.0).rem_euclid(360.0)).abs() < 1e-4);
    assert_eq!(runner.steps_done(), 8);
    assert!(runner.is_done());
    // The core checks the host's resize: the same message as headless.
    assert!(
        err.contains("step 8") && err.contains("resize") && err.contains("0x600"),
        "{err}"
    );
    let headless = Script::from_json(r#"[{"action": "resize", "width": 0, "height": 600}]"#)
        .unwrap()
        .run(&mut app)
        .unwrap_err()
        .to_string();
    assert_eq!(err.replace("step 8", "step 1"), headless);
}

/// A slice sweep (`set_slice` with `over_ms`): headless it moves at once;
/// hosted it is the window's to play, its end checked by the core first.
#[test]
fn a_slice_sweep_is_the_hosts_to_play_and_checked_first() {
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    let sweep = r#"[{"action": "set_slice", "axis": "y", "slice": 3, "over_ms": 500}]"#;
    Script::from_json(sweep).unwrap().run(&mut app).unwrap();
    assert_eq!(app.view().slices[1], 3, "headless: at once");
    let sweep = r#"[{"action": "set_slice", "axis": "y", "slice": 9, "over_ms": 500}]"#;
    let mut runner = ScriptRunner::new(Script::from_json(sweep).unwrap());
    let played = runner.play_next(&mut app, true).unwrap();
    assert!(
        matches!(
            played,
            Some(Played::Host(HostStep::SliceSweep {
                axis: Axis::Y,
                to: 9,
                over_ms: 500
            }))
        ),
        "{played:?}"
    );
    assert_eq!(app.view().slices[1], 3, "hosted: the window moves it");
    let past_end = format!(
        r#"[{{"action": "set_slice", "axis": "y", "slice": {}, "over_ms": 500}}]"#,
        SIZE
    );
    let mut runner = ScriptRunner::new(Script::from_json(&past_end).unwrap());
    let e = runner.play_next(&mut app, true).unwrap_err().to_string();
    assert!(e.contains("step 1") && e.contains("set_slice"), "{e}");
    assert_eq!(app.view().slices[1], 3);
}

/// The worker thread trains in steps of `step_budget`; apply() must never
/// wait for one. With 200 ms steps, an apply() that waited would take ~100
/// ms on average; the bound is a tenth of that for the median and half a
/// step for the worst case (slack for a loaded 2-core CI machine).
#[test]
fn training_thread_does_not_block_apply() {
    let ph = phantom(SIZE);
    let opts = AppOptions {
        background_training: true,
        step_budget: Duration::from_millis(200),
        ..options()
    };
    let mut app = app_with(&ph, opts);
    assert!(app.trainer().is_background());
    assert!(!app.is_busy(), "nothing to do without paint");
    // "In" paint alone cannot train: the trainer says why and goes idle.
    let z = app.view().slices[2];
    app.paint_polyline(Axis::Z, z, vec![[24.0, 24.0]], Tool::In, 1.0)
        .unwrap();
    // The note about this paint (an older one, from before it reached the
    // worker, may still be shown for a moment).
    let start = Instant::now();
    loop {
        let stats = app.status().training;
        if stats.note.as_deref().is_some_and(|n| n.contains("'out'")) {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "no note asking for 'out' paint: {stats:?}"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    let stats = app.status().training;
    assert!(!stats.active && !app.is_busy());
    paint_brain(&mut app, &ph);
    // Wait for the first snapshot (the worker is running).
    let start = Instant::now();
    while !app.poll_training() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "no snapshot from the worker"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut latencies = Vec::new();
    for k in 0..40 {
        let x = 4.0 + (k % 20) as f32;
        let action = Action::Paint {
            axis: Axis::Z,
            slice: Some(z),
            points: vec![[x, 4.0], [x, 8.0]],
            coords: Default::default(),
            tool: Some(if k % 2 == 0 { Tool::Out } else { Tool::Erase }),
            radius_mm: Some(1.0),
        };
        let t = Instant::now();
        app.apply(action).unwrap();
        latencies.push(t.elapsed());
        app.poll_training();
        std::thread::sleep(Duration::from_millis(7));
    }
    latencies.sort();
    let median = latencies[latencies.len() / 2];
    let max = *latencies.last().unwrap();
    eprintln!("apply() while training: median {median:?}, max {max:?}");
    assert!(median < Duration::from_millis(10), "median {median:?}");
    assert!(max < Duration::from_millis(100), "max {max:?}");
    // The worker kept training meanwhile, and the slice thread delivers
    // the classified slices of its newest model.
    assert!(app.settle(Duration::from_secs(10)));
    let g = app
        .material(MaterialId(1))
        .unwrap()
        .model
        .as_ref()
        .unwrap()
        .generation;
    for axis in Axis::ALL {
        let c = app.classified_slice(axis).expect("classified slice");
        assert_eq!(c.slice, app.view().slices[axis.index()]);
        assert!(
            c.generation + 20 >= g,
            "slices keep up: {} vs {g}",
            c.generation
        );
    }
    let stats = app.status().training;
    assert!(stats.steps_total >= 2, "{stats:?}");
    assert!(stats.active || stats.converged, "{stats:?}");
    assert!(stats.iterations_per_s > 0.0, "{stats:?}");
}

#[test]
fn slice_images_colour_bar_and_cue() {
    assert_eq!(&colour_map(0.0)[..3], &CERTAINTY_LOW_RGB);
    assert_eq!(&colour_map(1.0)[..3], &CERTAINTY_HIGH_RGB);
    assert_eq!(colour_map(f32::NAN), colour_map(0.0));
    let bar = colour_bar(101, 8, false);
    assert_eq!((bar.image.width, bar.image.height), (101, 8));
    assert_eq!(bar.image.pixel(0, 3), colour_map(0.0));
    assert_eq!(bar.image.pixel(100, 3), colour_map(1.0));
    let ticks: Vec<(f32, f32)> = bar.ticks.iter().map(|t| (t.value, t.pos_px)).collect();
    assert_eq!(
        ticks,
        vec![
            (0.0, 0.0),
            (0.25, 25.0),
            (0.5, 50.0),
            (0.75, 75.0),
            (1.0, 100.0)
        ]
    );
    assert_eq!(bar.ticks[2].label, "0.50");
    let vbar = colour_bar(101, 8, true);
    assert_eq!(vbar.image.pixel(3, 0), colour_map(1.0));
    assert_eq!(vbar.ticks[0].pos_px, 100.0);

    // The cue finds a planted uncertain block.
    let (w, h) = (40, 30);
    let mut c = vec![0.02f32; w * h];
    for v in 12..20 {
        for u in 25..33 {
            c[v * w + u] = 0.5;
        }
    }
    let r = least_certain_region(&c, w, h, [8, 8]).unwrap();
    assert!(
        (23..=27).contains(&r.u0) && (10..=14).contains(&r.v0),
        "{r:?}"
    );
    assert!(r.mean_uncertainty > 0.5);
    assert!(least_certain_region(&vec![0.0; w * h], w, h, [8, 8]).is_none());

    // Paint on a Z slice shows on the X and Y slicers where they cross it.
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    let z = app.view().slices[2];
    app.paint_stroke(&Stroke {
        axis: Axis::Z,
        slice: z,
        points: vec![[10.0, 14.0]],
        radius_vox: 0.0,
        label: MaterialId(1).label(),
    })
    .unwrap();
    app.apply(Action::SetSlice {
        axis: Axis::X,
        slice: 10,
        over_ms: 0,
    })
    .unwrap();
    app.apply(Action::SetSlice {
        axis: Axis::Y,
        slice: 14,
        over_ms: 0,
    })
    .unwrap();
    let in_rgb = PAINT_IN_RGB;
    let painted = |img: &volpaint::app::SliceImage, u, v| {
        let p = img.pixel(u, v).map(i32::from);
        // Yellow over grey: red and green well above blue.
        p[0] > p[2] + 60 && p[1] > p[2] + 60 && in_rgb[2] == 0
    };
    let zi = app.slice_image(Axis::Z);
    assert_eq!((zi.width, zi.height), (SIZE, SIZE));
    assert!(painted(&zi, 10, 14));
    assert!(!painted(&zi, 30, 30));
    assert!(painted(&app.slice_image(Axis::X), 14, z)); // X slice: (y, z)
    assert!(painted(&app.slice_image(Axis::Y), 10, z)); // Y slice: (x, z)
    app.apply(Action::ShowPaint { show: false }).unwrap();
    assert!(!painted(&app.slice_image(Axis::Z), 10, 14));

    // Window/level: a narrow window around the background makes the brain white.
    app.apply(Action::SetWindowLevel {
        window: 10.0,
        level: 12.0,
    })
    .unwrap();
    let img = app.slice_image(Axis::Z);
    let c = SIZE / 2;
    assert_eq!(img.pixel(c, c)[..3], [255, 255, 255]);
    assert!(app
        .apply(Action::SetWindowLevel {
            window: 0.0,
            level: 1.0
        })
        .is_err());

    // After training: classification and overlay views differ from the
    // data view, and the classified slice matches classify_slice.
    paint_brain(&mut app, &ph);
    app.train_for(Duration::from_millis(150));
    let data = app.slice_image(Axis::Z);
    for mode in [
        ViewMode::Classification,
        ViewMode::Overlay,
        ViewMode::Uncertainty,
    ] {
        app.apply(Action::SetViewMode { axis: None, mode }).unwrap();
        assert_ne!(app.slice_image(Axis::Z), data, "{mode:?}");
    }
    let m = app.material(MaterialId(1)).unwrap().model.clone().unwrap();
    let direct = classify_slice(m.classifier.as_ref(), &m.spec, &ph.volume, Axis::X, 10).unwrap();
    assert_eq!(
        direct.certainty,
        app.classified_slice(Axis::X).unwrap().certainty
    );
    // A slice move reclassifies that slice.
    app.apply(Action::SetSlice {
        axis: Axis::X,
        slice: 20,
        over_ms: 0,
    })
    .unwrap();
    assert_eq!(app.classified_slice(Axis::X).unwrap().slice, 20);
    // The cue on a trained slice: inside the slice, over voxels the
    // classifier is less sure of than the slice on average.
    let cue = app
        .paint_here_next(Axis::Z)
        .expect("some boundary is uncertain");
    let c = app.classified_slice(Axis::Z).unwrap();
    assert!(cue.u0 + cue.width <= c.width && cue.v0 + cue.height <= c.height);
    let mean_u = c
        .certainty
        .iter()
        .map(|&x| 1.0 - (2.0 * x - 1.0).abs())
        .sum::<f32>()
        / c.certainty.len() as f32;
    assert!(
        cue.mean_uncertainty > mean_u,
        "{cue:?} vs slice mean {mean_u}"
    );
}

#[test]
fn model_save_load_and_apply_to_another_volume_warns() {
    let dir = tempfile::tempdir().unwrap();
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    paint_brain(&mut app, &ph);
    app.train_for(Duration::from_millis(150));
    let model = dir.path().join("m.json");
    app.apply(Action::SaveModel {
        path: model.clone(),
        material: None,
    })
    .unwrap();
    assert!(!app.dirty().models);

    // The same model loaded into a fresh session on the same volume: no
    // warnings, identical classification.
    let mut other = app_with(&ph, options());
    let out = other
        .apply(Action::LoadModel {
            path: model.clone(),
        })
        .unwrap();
    assert!(
        matches!(&out, Outcome::Loaded { warnings, .. } if warnings.is_empty()),
        "{out:?}"
    );
    assert_eq!(
        other.classified_slice(Axis::Z).unwrap().certainty,
        app.classified_slice(Axis::Z).unwrap().certainty
    );

    // A brighter scan: the intensity-shift warning comes through.
    let dims = ph.volume.dims();
    let values: Vec<f32> = (0..ph.volume.voxel_count())
        .map(|i| ph.volume.data().get_f32(i) * 1.6 + 20.0)
        .collect();
    let bright = Volume::from_f32(dims, ph.volume.spacing_mm(), values).unwrap();
    let vpath = dir.path().join("bright.nii");
    volpaint::volume::nifti::write(&vpath, &bright).unwrap();
    let output = dir.path().join("certainty.nii.gz");
    let out = app
        .apply(Action::ApplyModel {
            model: model.clone(),
            volume: vpath.clone(),
            output: output.clone(),
        })
        .unwrap();
    let Outcome::Applied {
        voxels, warnings, ..
    } = out
    else {
        panic!("{out:?}")
    };
    assert_eq!(voxels, ph.volume.voxel_count());
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("intensity statistics differ")),
        "{warnings:?}"
    );
    let certainty = volpaint::volume::load(&output).unwrap();
    assert_eq!(certainty.dims(), dims);

    // Opening the bright volume keeps the model and reports the shift.
    let out = app.apply(Action::OpenVolume { path: vpath }).unwrap();
    assert!(
        matches!(&out, Outcome::Loaded { warnings, .. } if warnings.iter().any(|w| w.contains("intensity"))),
        "{out:?}"
    );
    assert_eq!(app.labels().painted_count(), 0);
    assert!(app.material(MaterialId(1)).unwrap().model.is_some());
    assert!(app.classified_slice(Axis::Z).is_some());
}

/// Measurements for BENCHMARKS.md (not part of the default suite):
/// `cargo test --release --test app -- --ignored --nocapture app_latency`.
/// Stroke-to-slice: from apply(Paint) until poll_training() has a classified
/// slice trained on that stroke's paint, with the worker thread training.
#[test]
#[ignore]
fn app_latency() {
    for size in [128usize, 256] {
        let ph = phantom(size);
        let opts = AppOptions {
            background_training: true,
            ..options()
        };
        let source = volpaint::app::VolumeSource::Phantom {
            size,
            seed: PhantomParams::default().seed,
            rgb: false,
        };
        let mut app = AppState::new(ph.volume.clone(), source, opts).unwrap();
        paint_brain(&mut app, &ph);
        let t = Instant::now();
        while !app.poll_training() {
            std::thread::sleep(Duration::from_millis(1));
        }
        eprintln!("size {size}: first snapshot after {:?}", t.elapsed());
        std::thread::sleep(Duration::from_millis(500));
        app.poll_training();
        // Slice classification alone.
        let m = app.material(MaterialId(1)).unwrap().model.clone().unwrap();
        for axis in Axis::ALL {
            let t = Instant::now();
            let n = 5;
            for _ in 0..n {
                classify_slice(m.classifier.as_ref(), &m.spec, &ph.volume, axis, size / 2).unwrap();
            }
            eprintln!(
                "size {size}: classify_slice {axis:?} {:.2} ms",
                t.elapsed().as_secs_f64() * 1e3 / n as f64
            );
        }
        let mut s2s = Vec::new();
        let mut apply_ms = Vec::new();
        let mut poll_ms = Vec::new();
        let z = app.view().slices[2];
        for k in 0..10 {
            let x = 10.0 + 3.0 * k as f32;
            let t = Instant::now();
            app.apply(Action::Paint {
                axis: Axis::Z,
                slice: Some(z),
                points: vec![[x, 6.0], [x, 9.0]],
                coords: Default::default(),
                tool: Some(Tool::Out),
                radius_mm: Some(1.0),
            })
            .unwrap();
            apply_ms.push(t.elapsed().as_secs_f64() * 1e3);
            let gen = app.paint_generation();
            // The first model trained on this paint, then its three slices.
            let mut model_gen = None;
            loop {
                let tp = Instant::now();
                if app.poll_training() {
                    poll_ms.push(tp.elapsed().as_secs_f64() * 1e3);
                }
                let m = app.material(MaterialId(1)).unwrap().model.as_ref().unwrap();
                if model_gen.is_none() && m.stats.paint_generation >= gen {
                    model_gen = Some(m.generation);
                }
                if let Some(g) = model_gen {
                    if Axis::ALL
                        .iter()
                        .all(|&a| app.classified_slice(a).is_some_and(|c| c.generation >= g))
                    {
                        break;
                    }
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            s2s.push(t.elapsed().as_secs_f64() * 1e3);
            std::thread::sleep(Duration::from_millis(100));
        }
        let dir = tempfile::tempdir().unwrap();
        let mut saver = AppState::new(
            ph.volume.clone(),
            volpaint::app::VolumeSource::Phantom {
                size,
                seed: PhantomParams::default().seed,
                rgb: false,
            },
            AppOptions {
                recovery_dir: Some(dir.path().to_path_buf()),
                autosave: true,
                ..options()
            },
        )
        .unwrap();
        paint_brain(&mut saver, &ph);
        saver.train_for(Duration::from_millis(100));
        let t = Instant::now();
        saver.autosave_now().unwrap();
        eprintln!(
            "size {size}: autosave (labels NIfTI + session JSON) {:.1} ms",
            t.elapsed().as_secs_f64() * 1e3
        );
        let stats = app.status().training;
        let med = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            (v[v.len() / 2], v[v.len() - 1])
        };
        eprintln!(
            "size {size}: apply(paint) median/max {:?} ms, poll_training median/max {:?} ms, stroke-to-slice median/max {:?} ms, {:.0} epochs/s, {} samples",
            med(&mut apply_ms),
            med(&mut poll_ms),
            med(&mut s2s),
            stats.iterations_per_s,
            stats.samples
        );
    }
}

#[test]
fn rgb_volume_render_model_and_input_costs() {
    let mut app = AppState::phantom(
        &PhantomParams {
            size: 32,
            rgb: true,
            ..PhantomParams::default()
        },
        options(),
    )
    .unwrap();
    let ph = phantom::generate(&PhantomParams {
        size: 32,
        rgb: true,
        ..PhantomParams::default()
    })
    .unwrap();
    // RGB: colour slices, the paper's 20 hidden units, no gradient input.
    let m = app.selected().unwrap();
    assert_eq!(m.learner, Learner::Mlp { hidden: 20 });
    assert!(!m.inputs.gradient);
    let img = app.slice_image(Axis::Z);
    let c = 16;
    let p = img.pixel(c, c);
    assert!(p[0] != p[2], "colour data shows in colour: {p:?}");
    assert!(app.render_model().is_none(), "nothing trained yet");
    paint_brain(&mut app, &ph);
    app.train_for(Duration::from_millis(150));
    let brain = mean_on(&app, &ph, Tissue::Brain);
    let background = mean_on(&app, &ph, Tissue::Background);
    assert!(
        brain > background + 0.3,
        "brain {brain}, background {background}"
    );

    // The 3-D view's model: visible trained materials with the same inputs.
    let file = app.render_model().unwrap();
    assert_eq!(file.materials.len(), 1);
    assert_eq!(file.materials[0].label, 2);
    app.apply(Action::SetMaterialVisible {
        material: MaterialId(1),
        visible: false,
    })
    .unwrap();
    assert!(app.render_model().is_none());

    // Input costs: one entry per subset, all inputs the most features.
    let costs = app.measure_input_costs().unwrap().to_vec();
    assert_eq!(
        costs.len(),
        4,
        "value, +neighbours, +position, all (no gradient for RGB)"
    );
    assert!(costs
        .iter()
        .all(|c| c.classify_ms > 0.0 && c.classify_ms.is_finite()));
    assert!(
        costs.last().unwrap().label.contains("(24 features)"),
        "{costs:?}"
    );
    assert_eq!(app.status().input_costs, costs);

    // Deleting the last material stops its training; a new one can start.
    let steps_before = app.status().training.steps_total;
    app.apply(Action::DeleteMaterial {
        material: MaterialId(1),
    })
    .unwrap();
    assert!(app.materials().is_empty());
    assert!(matches!(
        app.apply(Action::Paint {
            axis: Axis::Z,
            slice: None,
            points: vec![[3.0, 3.0]],
            coords: Default::default(),
            tool: Some(Tool::In),
            radius_mm: None,
        }),
        Err(AppError::NoSelection)
    ));
    let t = Instant::now();
    let stats = app.train_for(Duration::from_millis(300));
    assert_eq!(stats.steps_total, steps_before, "nothing trains");
    assert!(t.elapsed() < Duration::from_millis(250), "returns at once");
    app.apply(Action::AddMaterial { name: None }).unwrap();
    assert_eq!(app.view().selected, Some(MaterialId(1)));
}

#[test]
fn background_autosave_writes_on_a_thread() {
    let dir = tempfile::tempdir().unwrap();
    let ph = phantom(SIZE);
    let opts = AppOptions {
        background_training: true,
        autosave: true,
        recovery_dir: Some(dir.path().join("nested")),
        ..options()
    };
    let mut app = app_with(&ph, opts.clone());
    paint_brain(&mut app, &ph);
    let later = Instant::now() + Duration::from_secs(61);
    let path = app
        .maybe_autosave(later)
        .unwrap()
        .expect("autosave started");
    assert_eq!(app.finish_autosave().unwrap(), Some(path.clone()));
    assert!(path.exists());
    let found = Recovery::find(Some(&dir.path().join("nested")));
    assert_eq!(found.len(), 1);
    let (restored, _) = found[0].restore(opts).unwrap();
    assert_eq!(restored.labels(), app.labels());
    app.discard_recovery();
    assert!(Recovery::find(Some(&dir.path().join("nested"))).is_empty());
}

#[test]
fn input_suggestion_runs_off_the_ui_thread_and_applies() {
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    paint_brain(&mut app, &ph);
    let id = app.selected().expect("selected").id;
    let full = app.material(id).expect("material").inputs;

    // Nothing to apply before a suggestion exists: a clear refusal.
    assert!(matches!(
        app.apply(Action::ApplySuggestedInputs),
        Err(AppError::Invalid(_))
    ));
    // Starting is only a snapshot of the paint and a thread spawn; the
    // search itself retrains once per candidate and takes seconds. 200 ms
    // leaves room for a loaded CI machine.
    let t = Instant::now();
    app.apply(Action::SuggestInputs {
        tolerance: Some(0.02),
        wait: false,
    })
    .expect("start");
    assert!(
        t.elapsed() < Duration::from_millis(200),
        "{:?}",
        t.elapsed()
    );
    let s = app.input_suggestion().expect("suggestion");
    assert!(s.is_running() || !s.describe().is_empty());

    // Scripts can wait for it.
    app.apply(Action::SuggestInputs {
        tolerance: Some(0.02),
        wait: true,
    })
    .expect("suggest");
    let s = app.input_suggestion().expect("suggestion");
    let ready = match s.state() {
        volpaint::app::SuggestionState::Ready(r) => r.clone(),
        other => panic!("expected a suggestion, got {other:?}"),
    };
    assert_eq!(ready.baseline_inputs, full);
    // Backward elimination only removes groups, and keeps accuracy within
    // the tolerance asked for (its own acceptance rule, checked here from
    // the reported numbers).
    assert!(ready.features <= ready.baseline_features);
    assert!(ready.accuracy >= ready.baseline_accuracy - 0.02 - 1e-12);
    assert!(!s.describe().is_empty());

    app.apply(Action::ApplySuggestedInputs).expect("apply");
    assert_eq!(app.material(id).expect("material").inputs, ready.inputs);

    // A suggestion made for other inputs is not applied over a later change.
    app.apply(Action::SuggestInputs {
        tolerance: Some(0.02),
        wait: true,
    })
    .expect("suggest again");
    let value_only = volpaint::features::Inputs::parse("value", 1).expect("inputs");
    let other = if ready.inputs == value_only {
        "value,gradient"
    } else {
        "value"
    };
    app.apply(Action::SetInputs {
        material: None,
        inputs: volpaint::app::InputsArg::List(other.into()),
        scales: None,
    })
    .expect("set inputs");
    assert_ne!(app.material(id).expect("material").inputs, ready.inputs);
    assert!(matches!(
        app.apply(Action::ApplySuggestedInputs),
        Err(AppError::Invalid(_))
    ));
}

/// A multiscale Zarr store opens at the finest level within the viewer's
/// voxel budget (paint there; apply at full resolution through the bricked
/// path), and a session reopens the same level.
#[test]
fn zarr_pyramid_opens_at_a_viewing_level_and_sessions_keep_it() {
    use volpaint::volume::zarr;
    let ph = phantom(SIZE);
    let dir = tempfile::tempdir().expect("dir");
    let store = dir.path().join("ph.zarr");
    let levels = write_phantom_pyramid(&ph, &store, [16, 16, 16], 3);
    assert_eq!(levels, 3);
    // 48³ = 110 592 voxels: level 0 fits the default budget, level 1 (24³)
    // is the finest under 20 000.
    assert_eq!(
        zarr::viewing_level(&store, zarr::VIEW_MAX_VOXELS).expect("level"),
        0
    );
    assert_eq!(zarr::viewing_level(&store, 20_000).expect("level"), 1);
    assert_eq!(zarr::viewing_level(&store, 1).expect("level"), 2);

    let app = AppState::open(&store, options()).expect("open store");
    assert_eq!(app.volume().dims(), [SIZE; 3]);
    // A session on level 1 reopens level 1 (the source records it).
    let source = volpaint::app::VolumeSource::Zarr {
        path: store.clone(),
        level: 1,
    };
    let mut app = AppState::new(source.load().expect("level 1"), source, options()).expect("app");
    assert_eq!(app.volume().dims(), [SIZE / 2; 3]);
    let session = dir.path().join("s.volpaint.json");
    app.save_session(&session).expect("save session");
    let (back, _) = AppState::load_session(&session, options()).expect("load session");
    assert_eq!(back.volume().dims(), [SIZE / 2; 3]);
    assert!(back.source().display_name().contains("level 1"));
}

/// Opening a Zarr store on a worker reports slabs read and ends with the
/// same voxels as a direct read; applying a model as a job reports the
/// voxels classified, keeps the domain-shift warning, and can be cancelled.
#[test]
fn background_open_and_apply_report_progress_and_cancel() {
    use volpaint::app::{start_apply_model, JobProgress, VolumeSource};
    let ph = phantom(SIZE);
    let dir = tempfile::tempdir().expect("dir");
    let store = dir.path().join("ph.zarr");
    write_phantom_pyramid(&ph, &store, [16, 16, 8], 1);

    // The slab count is the progress total: 48 / 8 = 6 slabs, all done.
    let progress = JobProgress::default();
    let source = VolumeSource::Zarr {
        path: store.clone(),
        level: 0,
    };
    let read = source.load_with(&progress).expect("read with progress");
    let p = progress.snapshot();
    assert_eq!((p.done, p.total), (6, 6), "{p:?}");
    assert_eq!(p.fraction(), Some(1.0));
    assert!(p.stage.contains("slab 6 of 6"), "{p:?}");
    for i in (0..read.voxel_count()).step_by(97) {
        assert_eq!(
            read.data().get_f32(i),
            ph.volume.data().get_f32(i),
            "voxel {i}"
        );
    }
    // Cancelled before it starts: nothing is returned.
    let cancelled = JobProgress::default();
    cancelled.request_cancel();
    assert!(matches!(
        source.load_with(&cancelled),
        Err(AppError::Cancelled)
    ));

    // The viewer's open: read on a worker, then switched to.
    let mut app = app_with(&ph, options());
    paint_brain(&mut app, &ph);
    app.train_for(Duration::from_millis(150));
    let job = AppState::start_open_volume(store.clone());
    let (source, volume) = job.wait().expect("open job");
    let warnings = app.open_loaded_volume(source, volume).expect("switch");
    assert!(warnings.is_empty(), "{warnings:?}");
    assert!(matches!(app.source(), VolumeSource::Zarr { level: 0, .. }));
    assert!(app.material(MaterialId(1)).unwrap().model.is_some());

    // Apply as a job on a brighter scan: voxels counted, warning kept.
    let model = dir.path().join("m.json");
    app.save_model(&model, None).expect("save model");
    let values: Vec<f32> = (0..ph.volume.voxel_count())
        .map(|i| ph.volume.data().get_f32(i) * 1.6 + 20.0)
        .collect();
    let bright = Volume::from_f32(ph.volume.dims(), ph.volume.spacing_mm(), values).unwrap();
    let vpath = dir.path().join("bright.nii");
    volpaint::volume::nifti::write(&vpath, &bright).unwrap();
    let output = dir.path().join("certainty.nii.gz");
    let mut job = start_apply_model(model.clone(), vpath.clone(), output.clone());
    let start = Instant::now();
    let outcome = loop {
        if let Some(r) = job.poll() {
            break r.expect("apply job");
        }
        assert!(start.elapsed() < Duration::from_secs(60), "apply job hangs");
        std::thread::sleep(Duration::from_millis(2));
    };
    let p = job.progress();
    assert_eq!((p.done, p.total), (0, 0), "ends in the write stage: {p:?}");
    let Outcome::Applied {
        warnings, voxels, ..
    } = outcome
    else {
        panic!("{outcome:?}")
    };
    assert_eq!(voxels, ph.volume.voxel_count());
    assert!(
        warnings.iter().any(|w| w.contains("intensity")),
        "{warnings:?}"
    );
    assert!(output.exists());

    // Cancelled at once: Err(Cancelled), no output written.
    let output2 = dir.path().join("never.nii.gz");
    let job = start_apply_model(model, vpath, output2.clone());
    job.cancel();
    assert!(matches!(job.wait(), Err(AppError::Cancelled)));
    assert!(!output2.exists());
}

/// `view --follow`: a session shows the model `serve-model` publishes,
/// picks up a new version when the file changes, and refuses paint.
#[test]
fn follow_mode_shows_the_served_model_and_its_updates() {
    use volpaint::remote::ModelServer;
    let dir = tempfile::tempdir().expect("dir");
    let ph = phantom(SIZE);
    let mut trainer_app = app_with(&ph, options());
    paint_brain(&mut trainer_app, &ph);
    trainer_app.train_for(Duration::from_millis(100));
    let model = dir.path().join("served.json");
    trainer_app.save_model(&model, None).expect("save");
    let first = mlp_weights(&trainer_app, MaterialId(1));
    let server = ModelServer::bind(&model, "127.0.0.1:0".parse().unwrap())
        .expect("bind")
        .spawn();

    let mut viewer = app_with(&ph, options());
    viewer
        .follow(server.url(), Duration::from_millis(20))
        .expect("follow");
    let wait_for = |viewer: &mut AppState, n: u64| {
        let start = Instant::now();
        while viewer.following().unwrap().received < n {
            viewer.poll_follow();
            assert!(
                start.elapsed() < Duration::from_secs(20),
                "no model {n} from the server: {:?}",
                viewer.following().unwrap().last_error
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    };
    wait_for(&mut viewer, 1);
    assert_eq!(mlp_weights(&viewer, MaterialId(1)), first);
    assert!(viewer.classified_slice(Axis::Z).is_some());
    assert!(!viewer.has_unsaved_changes());
    let err = viewer
        .apply(Action::Paint {
            axis: Axis::Z,
            slice: None,
            points: vec![[4.0, 4.0]],
            coords: Default::default(),
            tool: None,
            radius_mm: None,
        })
        .unwrap_err();
    assert!(err.to_string().contains("read-only"), "{err}");

    // The trainer goes on and saves again: the viewer follows.
    // New paint first: a trainer that has converged on the old paint
    // rightly stops changing its weights. Then train until it publishes.
    let extra = phantom_strokes(&ph)
        .iter()
        .find(|s| s.label != tissue_paint_label(Tissue::Brain) && s.label != LABEL_OUT)
        .map(|s| Stroke {
            label: LABEL_OUT,
            ..s.clone()
        })
        .expect("a stroke on another tissue");
    trainer_app.paint_stroke(&extra).expect("extra stroke");
    let start = Instant::now();
    let second = loop {
        trainer_app.train_for(Duration::from_millis(100));
        let w = mlp_weights(&trainer_app, MaterialId(1));
        if w != first {
            break w;
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "training published no new weights in 10 s"
        );
    };
    trainer_app.save_model(&model, None).expect("save again");
    wait_for(&mut viewer, 2);
    assert_eq!(mlp_weights(&viewer, MaterialId(1)), second);
    server.stop();
}

/// A model trained on a coarse pyramid level, applied from the session at
/// full resolution through the bricked path as a job with progress.
#[test]
fn full_resolution_apply_of_a_coarse_level_session() {
    use volpaint::app::{start_apply_full_resolution, VolumeSource};
    let ph = phantom(SIZE);
    let dir = tempfile::tempdir().expect("dir");
    let store = dir.path().join("ph.zarr");
    write_phantom_pyramid(&ph, &store, [16, 16, 16], 2);
    let source = VolumeSource::Zarr {
        path: store.clone(),
        level: 1,
    };
    let mut app = AppState::new(source.load().expect("level 1"), source, options()).expect("app");
    // The half-size phantom's strokes fit the level-1 grid.
    let small = phantom(SIZE / 2);
    paint_brain(&mut app, &small);
    app.train_for(Duration::from_millis(150));
    let model = app.model_file(None).expect("model");

    let out = dir.path().join("certainty.zarr");
    let job = start_apply_full_resolution(model.clone(), store.clone(), out.clone(), 64 << 20);
    let outcome = job.wait().expect("full-resolution apply");
    let Outcome::Applied { voxels, .. } = outcome else {
        panic!("{outcome:?}")
    };
    assert_eq!(voxels, SIZE * SIZE * SIZE);
    assert!(out.join("zarr.json").exists() || out.join(".zgroup").exists() || out.is_dir());

    let cancelled = start_apply_full_resolution(
        model.clone(),
        store.clone(),
        dir.path().join("c.zarr"),
        64 << 20,
    );
    cancelled.cancel();
    assert!(matches!(cancelled.wait(), Err(AppError::Cancelled)));
    // A NIfTI output is refused: level 0 may not fit in memory.
    let nifti = start_apply_full_resolution(model, store, dir.path().join("c.nii.gz"), 64 << 20);
    assert!(matches!(nifti.wait(), Err(AppError::Invalid(_))));
}

/// The feature bank from the viewer's Inputs panel (the `set_inputs` action
/// with a list and scales): training, slices, the session and a saved model
/// all carry it, and the brain comes out.
#[test]
fn feature_bank_trains_classifies_and_round_trips_in_the_app() {
    let dir = tempfile::tempdir().unwrap();
    let ph = phantom(SIZE);
    let mut app = app_with(&ph, options());
    app.apply(Action::SetInputs {
        material: None,
        inputs: volpaint::app::InputsArg::List("value,smooth,hessian".into()),
        scales: Some("1,3".into()),
    })
    .unwrap();
    let m = app.material(MaterialId(1)).unwrap();
    let bank = m.bank.clone().expect("the bank is set");
    assert_eq!(bank.scales_mm, vec![1.0, 3.0]);
    assert!(m.inputs.value && !m.inputs.gradient);
    paint_brain(&mut app, &ph);
    app.train_for(Duration::from_millis(1500));
    let model = app
        .material(MaterialId(1))
        .unwrap()
        .model
        .clone()
        .expect("trained");
    assert_eq!(model.spec.len(), 1 + 2 * (1 + 3));
    assert!(model.spec.bank.as_ref().is_some_and(|b| b.norm.len() == 8));
    let brain = mean_on(&app, &ph, Tissue::Brain);
    let background = mean_on(&app, &ph, Tissue::Background);
    assert!(
        brain > 0.6 && background < 0.3,
        "brain {brain}, background {background}"
    );
    // X slices go through the per-voxel path: the same bank features.
    app.apply(Action::SetSlice {
        axis: Axis::X,
        slice: SIZE / 2,
        over_ms: 0,
    })
    .unwrap();
    assert!(app.classified_slice(Axis::X).is_some());

    // Session round trip keeps the choice and the model.
    let path = dir.path().join("s.json");
    app.apply(Action::SaveSession { path: path.clone() })
        .unwrap();
    let (back, warnings) = AppState::load_session(&path, options()).unwrap();
    assert!(warnings.is_empty(), "{warnings:?}");
    let b = back.material(MaterialId(1)).unwrap();
    assert_eq!(b.bank.as_ref().map(|x| &x.scales_mm), Some(&bank.scales_mm));
    assert_eq!(
        back.classified_slice(Axis::Z).unwrap().certainty,
        app.classified_slice(Axis::Z).unwrap().certainty
    );

    // A saved model records the bank; applying it to a file gives the same
    // certainty as the CLI path would (the bank fitted on the training volume).
    let model_path = dir.path().join("m.json");
    app.apply(Action::SaveModel {
        path: model_path.clone(),
        material: None,
    })
    .unwrap();
    let file = volpaint::classify::model::ModelFile::load(&model_path).unwrap();
    assert_eq!(file.features.bank, model.spec.bank);

    // "Suggest inputs" on a bank material prunes its groups and scales,
    // off the UI thread; applying it keeps the paper's inputs.
    app.apply(Action::SuggestInputs {
        tolerance: Some(0.02),
        wait: true,
    })
    .unwrap();
    let described = app.input_suggestion().unwrap().describe();
    assert!(described.starts_with("suggested bank:"), "{described}");
    app.apply(Action::ApplySuggestedInputs).unwrap();
    let m = app.material(MaterialId(1)).unwrap();
    let suggested = m.bank.clone().expect("still a bank");
    assert!(suggested.groups.iter().all(|g| bank.groups.contains(g)));
    assert!(suggested
        .scales_mm
        .iter()
        .all(|s| bank.scales_mm.contains(s)));
    assert!(m.inputs.value);

    // Switching the bank off returns to the paper's inputs.
    app.apply(Action::SetInputs {
        material: None,
        inputs: volpaint::app::InputsArg::List("all".into()),
        scales: None,
    })
    .unwrap();
    assert!(app.material(MaterialId(1)).unwrap().bank.is_none());
    // Scales without bank groups are refused with a clear message.
    let err = app
        .apply(Action::SetInputs {
            material: None,
            inputs: volpaint::app::InputsArg::List("value".into()),
            scales: Some("1".into()),
        })
        .unwrap_err()
        .to_string();
    assert!(err.contains("--scales needs bank features"), "{err}");
}
