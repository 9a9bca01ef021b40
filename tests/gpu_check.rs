//! tools/gpu-check.sh end to end on lavapipe: the smoke run (`--quick`: a
//! small volume, one frame size, the gpu_context tests) writes a report
//! with the adapter, the test results, classification and frame times.

mod gpu_support;

use std::path::Path;
use std::process::Command;

#[test]
fn gpu_check_writes_a_report_on_lavapipe() {
    gpu_support::init();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("gpu");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // This binary's folder holds the other test binaries, built already.
    let deps = std::env::current_exe().unwrap();
    let deps = deps.parent().unwrap();
    let o = Command::new(root.join("tools/gpu-check.sh"))
        .args(["--quick", "--lavapipe", "--out"])
        .arg(&out)
        .env("VOLPAINT", env!("CARGO_BIN_EXE_volpaint"))
        .env("VOLPAINT_TEST_BINS", deps)
        .output()
        .unwrap();
    let log = format!(
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "gpu-check failed:\n{log}");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let adapter = &report["adapter"];
    assert!(
        adapter["name"].as_str().unwrap().contains("llvmpipe"),
        "{adapter}"
    );
    assert!(adapter["vulkan_version"]
        .as_str()
        .unwrap()
        .starts_with("1."));
    let classify = report["classify_ms"].as_array().unwrap();
    assert_eq!(
        classify.len(),
        5,
        "MLP 11-8-1 ×2, 11-32-1, SVM 100, SVM 800"
    );
    for c in classify {
        let ms = c["dispatch_wall_ms"].as_f64().unwrap();
        assert!(ms > 0.0 && ms.is_finite(), "{c}");
    }
    let names: Vec<&str> = classify
        .iter()
        .map(|c| c["model"].as_str().unwrap())
        .collect();
    assert!(names.iter().any(|n| n.contains("11-32-1")), "{names:?}");
    assert!(names.iter().any(|n| n.contains("800")), "{names:?}");
    // The default bank filtered both ways, and classified from its images.
    let bank = report["bank_ms"].as_array().unwrap();
    assert_eq!(bank.len(), 2, "shared-memory tile and image loads");
    for b in bank {
        assert_eq!(b["features"], 30, "{b}");
        let ms = b["extract_wall_ms"].as_f64().unwrap();
        assert!(ms > 0.0 && ms.is_finite(), "{b}");
        assert!(b["images_mib"].as_f64().unwrap() > 0.0, "{b}");
    }
    let render = report["render"].as_array().unwrap();
    // One frame size × translucent/opaque × PRE/POST.
    assert_eq!(render.len(), 4, "{render:?}");
    for r in render {
        let best = r["best_ms"].as_f64().unwrap();
        assert!(best > 0.0 && best.is_finite(), "{r}");
        assert_eq!(r["width"], 128);
        assert!(r["model"].as_str().unwrap().contains("11-8-1"), "{r}");
    }
    let tests = report["tests"].as_array().unwrap();
    assert_eq!(tests.len(), 1, "{tests:?}");
    assert_eq!(tests[0]["binary"], "gpu_context");
    assert_eq!(tests[0]["failed"], 0, "{log}");
    assert!(tests[0]["passed"].as_u64().unwrap() > 0, "{log}");
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    for want in [
        "llvmpipe",
        "| pre+skip |",
        "| post+skip |",
        "| gpu_context |",
    ] {
        assert!(md.contains(want), "report.md lacks {want:?}:\n{md}");
    }
}
