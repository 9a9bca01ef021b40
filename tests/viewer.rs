//! The desktop viewer in a real window: under Xvfb (started here when
//! DISPLAY is unset), on lavapipe, with the validation layer on; any
//! validation message fails. Skips, loudly, only when Xvfb is not installed
//! and no display exists.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use volpaint::paint::phantom_strokes;

const LAVAPIPE_ICD: &str = "/usr/share/vulkan/icd.d/lvp_icd.x86_64.json";

/// An Xvfb server this test started; killed on drop.
struct Xvfb {
    child: Child,
    display: String,
}

impl Drop for Xvfb {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The display to use: $DISPLAY, or a fresh Xvfb. None: neither available.
fn display() -> Option<(String, Option<Xvfb>)> {
    if let Ok(d) = std::env::var("DISPLAY") {
        if !d.is_empty() {
            return Some((d, None));
        }
    }
    let xvfb = ["/usr/bin/Xvfb", "/usr/local/bin/Xvfb"]
        .into_iter()
        .find(|p| Path::new(p).exists())?;
    // A display number no other server (or parallel test run) holds; tests
    // of this process run in parallel and each takes numbers of its own
    // (two servers racing for one number could both seem to start).
    static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let base = 90 + std::process::id() % 500;
    loop {
        let n = base + NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        if n >= base + 100 {
            return None;
        }
        if Path::new(&format!("/tmp/.X11-unix/X{n}")).exists()
            || Path::new(&format!("/tmp/.X{n}-lock")).exists()
        {
            continue;
        }
        let display = format!(":{n}");
        let Ok(child) = Command::new(xvfb)
            .args([&display, "-screen", "0", "1600x1000x24", "-nolisten", "tcp"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
        else {
            continue;
        };
        let mut server = Xvfb { child, display };
        let socket = format!("/tmp/.X11-unix/X{n}");
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(10) {
            if Path::new(&socket).exists() {
                return Some((server.display.clone(), Some(server)));
            }
            if let Ok(Some(_)) = server.child.try_wait() {
                break; // lost a race for this number: try the next
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = server.child.kill();
    }
}

fn volpaint() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_volpaint"));
    if std::env::var_os("VOLPAINT_REAL_GPU").is_none() {
        cmd.env("VK_DRIVER_FILES", LAVAPIPE_ICD);
    }
    // Autosaves of test runs go to a private folder, never the user's.
    cmd.env("VOLPAINT_LOG", "warn");
    cmd
}

fn temp_dir() -> tempfile::TempDir {
    tempfile::tempdir().expect("temp dir")
}

#[test]
fn view_without_display_says_so() {
    let out = volpaint()
        .args(["view"])
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY")
        .output()
        .expect("run volpaint");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("no display") && stderr.contains("DISPLAY"),
        "unclear error: {stderr}"
    );
}

#[test]
fn demo_without_display_runs_headless() {
    let dir = temp_dir();
    let out = volpaint()
        .args(["demo", "--size", "24", "--out"])
        .arg(dir.path())
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY")
        .output()
        .expect("run volpaint demo");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("no display"), "{stdout}");
    assert!(stdout.contains("Dice"), "{stdout}");
    assert!(dir.path().join("certainty_mlp.nii.gz").exists());
}

struct Run {
    report: serde_json::Value,
    screenshot: image::RgbaImage,
}

fn run_script(display: &str, dir: &Path, script: &str, extra: &[&str]) -> Run {
    let script_path = dir.join("steps.json");
    std::fs::write(&script_path, script).expect("write script");
    let shot = dir.join("shot.png");
    let report = dir.join("report.json");
    let mut cmd = volpaint();
    cmd.env("DISPLAY", display)
        .env_remove("WAYLAND_DISPLAY")
        .env("XDG_RUNTIME_DIR", dir)
        .env("HOME", dir)
        .args(["view", "--validation", "--window", "1200x760", "--script"])
        .arg(&script_path)
        .arg("--screenshot")
        .arg(&shot)
        .arg("--report")
        .arg(&report)
        .args(extra);
    let out = cmd.output().expect("run volpaint view");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let report: serde_json::Value = std::fs::read_to_string(&report)
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or_else(|| panic!("no report; exit {:?}, stderr:\n{stderr}", out.status));
    assert!(
        out.status.success(),
        "viewer failed ({:?}):\n{stderr}\nreport: {report:#}",
        out.status
    );
    assert_eq!(
        report["validation_count"], 0,
        "validation messages: {:#}",
        report["validation_messages"]
    );
    assert_eq!(
        report["validation_enabled"], true,
        "validation layer missing"
    );
    let screenshot = image::open(&shot)
        .unwrap_or_else(|e| panic!("screenshot {}: {e}", shot.display()))
        .to_rgba8();
    Run { report, screenshot }
}

fn colour_distance(a: &image::Rgba<u8>, b: [u8; 3]) -> u32 {
    (0..3).map(|i| u32::from(a[i].abs_diff(b[i]))).sum()
}

#[test]
fn scripted_stroke_paints_trains_and_shows_the_colour_bar() {
    let Some((display, _xvfb)) = display() else {
        eprintln!("SKIPPED: no DISPLAY and no Xvfb (tools/setup.sh installs xvfb)");
        return;
    };
    let dir = temp_dir();
    // Train on one stroke pair, then a second "in" stroke retrains: the
    // classified slice must change between the two.
    let script = r#"[
        {"action": "set_slice", "axis": "z", "slice": 24},
        {"action": "paint", "axis": "z", "points": [[20, 24], [28, 24]], "tool": "in", "radius_mm": 2.0},
        {"action": "paint", "axis": "z", "points": [[3, 3], [10, 3]], "tool": "out", "radius_mm": 2.0},
        {"action": "train", "ms": 300},
        {"action": "paint", "axis": "z", "points": [[24, 16], [24, 30]], "tool": "in", "radius_mm": 2.0},
        {"action": "train", "ms": 300},
        {"action": "set_view_mode", "axis": "z", "mode": "classification"},
        {"action": "wait", "ms": 300}
    ]"#;
    let run = run_script(&display, dir.path(), script, &["--size", "48"]);
    let ui = &run.report["ui"];
    assert!(
        run.report["frames"].as_u64().unwrap_or(0) >= 5,
        "{:#}",
        run.report
    );
    // Slice textures are rebuilt when what they show changes, not every
    // frame: at most the three slicers at start and after each step.
    let rebuilds = ui["slice_rebuilds"].as_u64().expect("slice_rebuilds");
    assert!(
        (3..=3 * 9).contains(&rebuilds),
        "{rebuilds} rebuilds: {ui:#}"
    );
    // Frames that only show background work (the script) are capped at
    // 30 Hz, and the report says where the frame time went.
    let frame_ms = run.report["frame_ms_mean"].as_f64().expect("frame_ms_mean");
    assert!(frame_ms >= 30.0, "frames every {frame_ms} ms: no cap?");
    let parts = &run.report["frame_parts_ms"];
    assert!(
        parts["present_ms"].as_f64().is_some_and(|ms| ms > 0.0)
            && parts["ui_ms"].as_f64().is_some_and(|ms| ms > 0.0),
        "{parts:#}"
    );
    // The stroke changed the label volume, and training changed the slice.
    assert!(ui["painted_voxels"].as_u64().unwrap_or(0) > 0, "{ui:#}");
    assert_ne!(
        ui["classified_slice_hash_first"], ui["classified_slice_hash_last"],
        "the classified slice did not change: {ui:#}"
    );
    assert!(ui["trained"].as_bool().unwrap_or(false), "{ui:#}");

    // Non-trivial screenshot: many distinct colours, not one flat fill.
    let img = &run.screenshot;
    let mut colours = std::collections::HashSet::new();
    for p in img.pixels().step_by(7) {
        colours.insert([p[0], p[1], p[2]]);
    }
    assert!(colours.len() > 50, "only {} colours: blank?", colours.len());
    // The colour bar where the UI says it drew it: blue at the left end,
    // pink at the right.
    let bar = &ui["colour_bar_px"];
    let (x0, y0, x1, y1) = (
        bar[0].as_f64().expect("bar rect") as u32,
        bar[1].as_f64().expect("bar rect") as u32,
        bar[2].as_f64().expect("bar rect") as u32,
        bar[3].as_f64().expect("bar rect") as u32,
    );
    assert!(
        x1 > x0 + 20 && y1 > y0 && x1 <= img.width() && y1 <= img.height(),
        "{bar}"
    );
    let y = (y0 + y1) / 2;
    let low = img.get_pixel(x0 + 2, y);
    let high = img.get_pixel(x1 - 3, y);
    let low_rgb: Vec<u8> = serde_json::from_value(ui["colour_low_rgb"].clone()).expect("low");
    let high_rgb: Vec<u8> = serde_json::from_value(ui["colour_high_rgb"].clone()).expect("high");
    assert!(
        colour_distance(low, [low_rgb[0], low_rgb[1], low_rgb[2]]) < 40,
        "bar left end {low:?}, expected {low_rgb:?}"
    );
    assert!(
        colour_distance(high, [high_rgb[0], high_rgb[1], high_rgb[2]]) < 40,
        "bar right end {high:?}, expected {high_rgb:?}"
    );
}

#[test]
fn resize_rebuilds_the_swapchain_and_the_screenshot_has_the_new_size() {
    let Some((display, _xvfb)) = display() else {
        eprintln!("SKIPPED: no DISPLAY and no Xvfb (tools/setup.sh installs xvfb)");
        return;
    };
    let dir = temp_dir();
    let script = r#"[
        {"action": "paint", "axis": "z", "points": [[10, 12], [18, 12]], "tool": "in"},
        {"action": "resize", "width": 900, "height": 620},
        {"action": "set_view_mode", "mode": "overlay"}
    ]"#;
    let run = run_script(&display, dir.path(), script, &["--size", "32"]);
    // Xvfb has scale factor 1: logical = physical pixels.
    let img = &run.screenshot;
    assert_eq!(
        [img.width(), img.height()],
        [900, 620],
        "report: {:#}",
        run.report
    );
    let extents = run.report["swapchain_extents"]
        .as_array()
        .expect("swapchain_extents");
    assert!(
        extents.len() >= 2 && extents[0] == serde_json::json!([1200, 760]),
        "no swapchain rebuild: {extents:?}"
    );
    assert_eq!(extents.last(), Some(&serde_json::json!([900, 620])));
    let mut colours = std::collections::HashSet::new();
    for p in img.pixels().step_by(7) {
        colours.insert([p[0], p[1], p[2]]);
    }
    assert!(colours.len() > 50, "only {} colours: blank?", colours.len());
}

#[test]
fn a_volume_that_cannot_be_read_fails_with_its_path() {
    let Some((display, _xvfb)) = display() else {
        eprintln!("SKIPPED: no DISPLAY and no Xvfb (tools/setup.sh installs xvfb)");
        return;
    };
    let dir = temp_dir();
    let script_path = dir.path().join("steps.json");
    std::fs::write(&script_path, "[]").expect("write script");
    let missing = dir.path().join("missing.nii.gz");
    let out = volpaint()
        .env("DISPLAY", &display)
        .env_remove("WAYLAND_DISPLAY")
        .env("XDG_RUNTIME_DIR", dir.path())
        .env("HOME", dir.path())
        .args(["view", "--validation", "--script"])
        .arg(&script_path)
        .arg(&missing)
        .output()
        .expect("run volpaint view");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("missing.nii.gz"), "{stderr}");
}

#[test]
fn follow_shows_a_served_model() {
    use volpaint::app::{AppOptions, AppState};
    use volpaint::volume::phantom::PhantomParams;
    let Some((display, _xvfb)) = display() else {
        eprintln!("SKIPPED: no DISPLAY and no Xvfb (tools/setup.sh installs xvfb)");
        return;
    };
    let dir = temp_dir();
    // A model trained elsewhere on the same phantom, served over loopback.
    let params = PhantomParams {
        size: 32,
        ..PhantomParams::default()
    };
    let ph = volpaint::volume::phantom::generate(&params).expect("phantom");
    let options = AppOptions {
        background_training: false,
        autosave: false,
        ..AppOptions::default()
    };
    let mut trainer = AppState::phantom(&params, options).expect("app");
    for s in &phantom_strokes(&ph) {
        trainer.paint_stroke(s).expect("stroke");
    }
    trainer.train_for(Duration::from_millis(100));
    let model = dir.path().join("served.json");
    trainer.save_model(&model, None).expect("save model");
    let server = volpaint::remote::ModelServer::bind(&model, "127.0.0.1:0".parse().unwrap())
        .expect("bind")
        .spawn();
    let script = r#"[
        {"action": "wait", "ms": 1500},
        {"action": "set_view_mode", "mode": "classification"}
    ]"#;
    let url = server.url().to_string();
    let run = run_script(
        &display,
        dir.path(),
        script,
        &["--size", "32", "--follow", &url],
    );
    let ui = &run.report["ui"];
    assert!(ui["followed_models"].as_u64().unwrap_or(0) >= 1, "{ui:#}");
    assert!(ui["trained"].as_bool().unwrap_or(false), "{ui:#}");
    assert_eq!(ui["painted_voxels"], 0, "{ui:#}");
    server.stop();
}

#[test]
fn a_script_opens_another_volume_through_the_background_reader() {
    use volpaint::volume::phantom::PhantomParams;
    let Some((display, _xvfb)) = display() else {
        eprintln!("SKIPPED: no DISPLAY and no Xvfb (tools/setup.sh installs xvfb)");
        return;
    };
    let dir = temp_dir();
    let other = volpaint::volume::phantom::generate(&PhantomParams {
        size: 40,
        ..PhantomParams::default()
    })
    .expect("phantom");
    let path = dir.path().join("other.nii.gz");
    volpaint::volume::nifti::write(&path, &other.volume).expect("write volume");
    let script = format!(
        r#"[
        {{"action": "paint", "axis": "z", "points": [[10, 12], [18, 12]], "tool": "in"}},
        {{"action": "paint", "axis": "z", "points": [[2, 2], [6, 2]], "tool": "out"}},
        {{"action": "train", "ms": 100}},
        {{"action": "open_volume", "path": {}}},
        {{"action": "set_view_mode", "mode": "classification"}}
    ]"#,
        serde_json::to_string(&path).expect("path")
    );
    let run = run_script(&display, dir.path(), &script, &["--size", "32"]);
    let ui = &run.report["ui"];
    assert_eq!(ui["volume_dims"], serde_json::json!([40, 40, 40]), "{ui:#}");
    assert_eq!(ui["errors"], serde_json::json!([]), "{ui:#}");
    // The paint starts empty on the new volume; the classifier stays.
    assert_eq!(ui["painted_voxels"], 0, "{ui:#}");
    assert!(ui["trained"].as_bool().unwrap_or(false), "{ui:#}");
}

/// A scripted slice sweep with the slicers shown in 3-D: the slice images
/// and the 3-D view follow during the sweep, and the report says so.
#[test]
fn a_scripted_slice_sweep_is_measured() {
    let Some((display, _xvfb)) = display() else {
        eprintln!("SKIPPED: no DISPLAY and no Xvfb (tools/setup.sh installs xvfb)");
        return;
    };
    let dir = temp_dir();
    let script = r#"[
        {"action": "paint", "axis": "z", "points": [[10, 12], [18, 12]], "tool": "in"},
        {"action": "paint", "axis": "z", "points": [[1, 1], [30, 1]], "tool": "out"},
        {"action": "train", "ms": 300},
        {"action": "set_slices_in3d", "show": true},
        {"action": "set_slice", "axis": "z", "slice": 0},
        {"action": "wait", "ms": 500},
        {"action": "set_slice", "axis": "z", "slice": 31, "over_ms": 1500},
        {"action": "wait", "ms": 1000}
    ]"#;
    let run = run_script(&display, dir.path(), script, &["--size", "32"]);
    let v = &run.report["ui"]["view3d"];
    assert_eq!(v["drag_kind"], "slice_sweep", "{v:#}");
    let slice_fps = v["drag_slice_fps"]
        .as_f64()
        .unwrap_or_else(|| panic!("{v:#}"));
    assert!(slice_fps > 0.0, "{v:#}");
    assert!(
        v["drag_frames"].as_u64().unwrap() >= 1,
        "3-D followed: {v:#}"
    );
}

/// A scripted continuous orbit: frames keep coming during the drag, the
/// report says how many per second and at which progressive levels, and
/// the full-quality frame follows once the view is still.
#[test]
fn a_scripted_orbit_is_measured_with_its_progressive_levels() {
    let Some((display, _xvfb)) = display() else {
        eprintln!("SKIPPED: no DISPLAY and no Xvfb (tools/setup.sh installs xvfb)");
        return;
    };
    let dir = temp_dir();
    let script = r#"[
        {"action": "paint", "axis": "z", "points": [[10, 12], [18, 12]], "tool": "in"},
        {"action": "paint", "axis": "z", "points": [[1, 1], [30, 1]], "tool": "out"},
        {"action": "train", "ms": 300},
        {"action": "wait", "ms": 1500},
        {"action": "orbit", "d_azimuth_deg": 90, "d_elevation_deg": 10, "over_ms": 1500},
        {"action": "wait", "ms": 1500}
    ]"#;
    // A budget of 1 ms: every interactive frame is reduced.
    let run = run_script(
        &display,
        dir.path(),
        script,
        &["--size", "32", "--budget-ms", "1"],
    );
    let v = &run.report["ui"]["view3d"];
    let fps = v["interactive_fps"]
        .as_f64()
        .unwrap_or_else(|| panic!("{v:#}"));
    assert!(
        fps > 0.0 && v["drag_frames"].as_u64().unwrap() >= 1,
        "{v:#}"
    );
    let levels = v["levels"].as_object().expect("levels");
    assert!(
        levels.keys().any(|k| k != "full"),
        "no reduced frame during the drag: {v:#}"
    );
    assert!(levels.contains_key("full"), "{v:#}");
    assert!(v["refine_ms"].as_f64().is_some(), "never refined: {v:#}");
}

/// PRE|POST compare while POST's first pipeline builds (seconds on
/// lavapipe): the drag keeps delivering frames (PRE alone until POST's
/// pipeline is ready, built on the ray caster's own thread), and once the
/// view is still both halves are drawn.
#[test]
fn a_compare_orbit_keeps_drawing_while_post_builds() {
    let Some((display, _xvfb)) = display() else {
        eprintln!("SKIPPED: no DISPLAY and no Xvfb (tools/setup.sh installs xvfb)");
        return;
    };
    let dir = temp_dir();
    let script = r#"[
        {"action": "set_compare", "compare": true},
        {"action": "paint", "axis": "z", "points": [[10, 12], [18, 12]], "tool": "in"},
        {"action": "paint", "axis": "z", "points": [[1, 1], [30, 1]], "tool": "out"},
        {"action": "train", "ms": 300},
        {"action": "orbit", "d_azimuth_deg": 90, "d_elevation_deg": 10, "over_ms": 1500},
        {"action": "wait", "ms": 300}
    ]"#;
    let run = run_script(&display, dir.path(), script, &["--size", "32"]);
    let v = &run.report["ui"]["view3d"];
    let drag = &v["drags"][0];
    assert!(drag["frames"].as_u64().unwrap_or(0) >= 3, "{v:#}");
    assert!(drag["partial_frames"].as_u64().is_some(), "{v:#}");
    assert_eq!(v["last_partial"], false, "POST never followed: {v:#}");
}
