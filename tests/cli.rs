//! The command line end to end on a small phantom: phantom → train → classify
//! → info, for both learners, and clear failures on bad input.

use std::path::Path;
use std::process::{Command, Output};

fn volpaint(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_volpaint"))
        .args(args)
        .output()
        .expect("volpaint runs")
}

fn ok(args: &[&str]) -> String {
    let out = volpaint(args);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "volpaint {args:?} failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn fails(args: &[&str]) -> String {
    let out = volpaint(args);
    assert!(!out.status.success(), "volpaint {args:?} should fail");
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        stderr.starts_with("error: "),
        "one clear message expected, got:\n{stderr}"
    );
    assert!(!stderr.contains("panicked"), "must not panic:\n{stderr}");
    stderr
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn dice_of(stdout: &str) -> f64 {
    stdout
        .lines()
        .find_map(|l| l.strip_prefix("dice vs truth: "))
        .and_then(|d| d.trim().parse().ok())
        .unwrap_or_else(|| panic!("no Dice line in:\n{stdout}"))
}

#[test]
fn phantom_train_classify_info_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let ph = dir.path().join("ph");
    ok(&["phantom", "--out", s(&ph), "--size", "64"]);
    let volume = ph.join("phantom.nii.gz");
    let labels = ph.join("labels.nii.gz");
    let truth = ph.join("truth.nii.gz");
    let info = ok(&["info", s(&volume)]);
    assert!(info.contains("64 x 64 x 64"), "{info}");

    for kind in ["mlp", "svm"] {
        let model = dir.path().join(format!("{kind}.json"));
        let out = ok(&[
            "train",
            "--volume",
            s(&volume),
            "--labels",
            s(&labels),
            "--classifier",
            kind,
            "--material",
            "1",
            "--out",
            s(&model),
        ]);
        assert!(out.contains("wrote"), "{out}");
        let bytes = std::fs::metadata(&model).unwrap().len();
        if kind == "mlp" {
            assert!(
                bytes < 30_000,
                "an 11-8-1 model file must stay under 30 KB, is {bytes}"
            );
        }
        let info = ok(&["info", s(&model)]);
        assert!(info.contains("inputs     11"), "{info}");
        let cert = dir.path().join(format!("{kind}.nii.gz"));
        let out = ok(&[
            "classify",
            "--model",
            s(&model),
            "--volume",
            s(&volume),
            "--out",
            s(&cert),
            "--device",
            "cpu",
            "--truth",
            s(&truth),
            "--truth-label",
            "1",
        ]);
        let d = dice_of(&out);
        // The 64³ phantom is coarse; the 128³ demo and tests/phantom_learners.rs hold the
        // stricter bound. 0.8 is far above what a wrong pipeline (~0.3-0.6) reaches.
        assert!(d > 0.8, "{kind}: Dice {d} on the small phantom");
        assert!(cert.exists());
    }

    // A second material on top of the first: the base's material stays
    // fixed, only the new one (the lesion, label 3 in the built-in strokes)
    // trains; the certainty volume gets one channel per material.
    let base = dir.path().join("mlp.json");
    let both = dir.path().join("both.json");
    let out = ok(&[
        "train",
        "--volume",
        s(&volume),
        "--labels",
        s(&labels),
        "--base",
        s(&base),
        "--out",
        s(&both),
    ]);
    assert!(out.contains("kept fixed"), "{out}");
    let info = ok(&["info", s(&both)]);
    assert_eq!(info.matches("material   ").count(), 2, "{info}");
    let e = fails(&[
        "train",
        "--volume",
        s(&volume),
        "--labels",
        s(&labels),
        "--base",
        s(&base),
        "--material",
        "1",
        "--out",
        s(&both),
    ]);
    assert!(e.contains("stays fixed"), "{e}");
}

#[test]
fn bad_input_gives_one_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.nii");
    std::fs::write(&junk, b"definitely not a nifti file").unwrap();
    let e = fails(&["info", s(&junk)]);
    assert!(e.contains("junk.nii"), "error names the file: {e}");
    fails(&["info", s(&dir.path().join("missing.nii.gz"))]);
    fails(&["info", s(&dir.path().join("volume.xyz"))]);
    let raw = dir.path().join("v.raw");
    std::fs::write(&raw, vec![0u8; 100]).unwrap();
    let e = fails(&[
        "info",
        s(&raw),
        "--raw-dims",
        "10x10x10",
        "--raw-dtype",
        "u8",
    ]);
    assert!(
        e.contains("1000") && e.contains("100"),
        "says expected vs found bytes: {e}"
    );
    fails(&[
        "info",
        s(&raw),
        "--raw-dims",
        "0x10x10",
        "--raw-dtype",
        "u8",
    ]);
    let model = dir.path().join("m.json");
    std::fs::write(&model, br#"{"format":"volpaint-model","version":99}"#).unwrap();
    let e = fails(&["info", s(&model)]);
    assert!(e.contains("version"), "{e}");
    std::fs::write(&model, b"{ not json").unwrap();
    fails(&["info", s(&model)]);
}

#[test]
fn labels_on_another_grid_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a");
    let b = dir.path().join("b");
    ok(&["phantom", "--out", s(&a), "--size", "32"]);
    ok(&["phantom", "--out", s(&b), "--size", "40"]);
    let e = fails(&[
        "train",
        "--volume",
        s(&a.join("phantom.nii.gz")),
        "--labels",
        s(&b.join("labels.nii.gz")),
        "--out",
        s(&dir.path().join("m.json")),
    ]);
    assert!(e.contains("different grid"), "{e}");
}
