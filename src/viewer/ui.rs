//! The viewer's egui layout on top of the app core: three slicers and the
//! 3-D view in a 2×2 grid, tool/material/classifier/view panels on the
//! left, file row on top, status bar at the bottom. Every user operation
//! goes through [`AppState::apply`] as an [`Action`], the same path scripts
//! take.

use std::collections::hash_map::DefaultHasher;
use std::hash::{Hash, Hasher};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use egui::{Color32, Pos2, Rect, Sense, Stroke as UiStroke, Vec2};

use super::view3d::{MaterialView, Request, View3d};
use super::{ViewerError, ViewerOptions};
use crate::app::{
    colour_bar, start_apply_model, Action, AppError, AppOptions, AppState, AxisClip, HostStep,
    InputCost, InputsArg, Job, Learner, MaterialId, Outcome, Played, ProgressSnapshot, Recovery,
    RecoveryEntry, RenderMode, Script, ScriptRunner, Tool, ViewMode, ViewState, VolumeSource,
    CERTAINTY_HIGH_RGB, CERTAINTY_LOW_RGB,
};
use crate::features::PositionMode;
use crate::gpu::progressive::{Level, LevelChooser, LEVELS};
use crate::gpu::{GpuContext, Material as GpuMaterial, RenderSettings, SlicerPlanes};
use crate::paint::Axis;
use crate::volume::phantom::PhantomParams;
use crate::volume::CuttingPlane;

/// Per-frame facts from the event loop that the panels show.
pub struct FrameInfo<'a> {
    pub adapter: &'a str,
    pub frame_ms: Option<f64>,
    /// The window's inner size in logical pixels.
    pub window_logical: [u32; 2],
}

/// Working-set budget of the full-resolution apply (the CLI's default).
const FULL_RES_MEMORY_LIMIT: u64 = 1 << 30;

/// Longest a script waits for the window to take a requested size.
const RESIZE_TIMEOUT: Duration = Duration::from_secs(5);

/// Largest side of the 3-D render on a CPU adapter (lavapipe): ray casting
/// costs per pixel, and the UI must stay responsive.
const CPU_RENDER_SIDE: u32 = 320;
const GPU_RENDER_SIDE: u32 = 1024;
/// Colour of each axis' crosshair line and slicer title (x, y, z).
const AXIS_COLOURS: [Color32; 3] = [
    Color32::from_rgb(230, 80, 80),
    Color32::from_rgb(80, 200, 90),
    Color32::from_rgb(90, 140, 255),
];
const CUE_COLOUR: Color32 = Color32::from_rgb(255, 140, 0);
/// Grey level behind the 3-D view; its frames are composited over it on
/// arrival, so they are opaque and nothing is drawn under them.
const VIEW3D_BACKGROUND: u8 = 6;

struct SliceTexture {
    texture: Option<egui::TextureHandle>,
    signature: u64,
}

/// A stroke being dragged on a slicer (applied on release, so that one
/// drag is one undo step).
struct ActiveStroke {
    axis: Axis,
    slice: usize,
    points: Vec<[f32; 2]>,
}

/// Latency of one stroke: release → slice shows it → 3-D view shows it.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct StrokeLatency {
    pub to_slice_ms: Option<f64>,
    pub to_trained_slice_ms: Option<f64>,
    pub to_3d_ms: Option<f64>,
}

struct PendingLatency {
    released: Instant,
    /// When the retrained slice showed (the 3-D view can follow only then).
    trained_at: Option<Instant>,
    paint_generation: u64,
    latency: StrokeLatency,
}

/// The first volume (and `--labels`, `--model`) being read on a worker
/// thread while the window already shows its progress; the viewer proper
/// starts when it is there.
pub struct Loading {
    job: Job<(AppState, Vec<String>)>,
    error: Option<String>,
}

/// The session options of a viewer run: scripts train synchronously
/// (`train` steps, reproducible) and write no autosaves.
fn app_options(options: &ViewerOptions) -> AppOptions {
    let scripted = options.script.is_some();
    AppOptions {
        background_training: !scripted || options.live_training,
        autosave: !scripted,
        ..AppOptions::default()
    }
}

impl Loading {
    pub fn start(options: &ViewerOptions) -> Loading {
        let app_options = app_options(options);
        let source = match &options.volume {
            Some(path) => Err(path.clone()),
            None => Ok(VolumeSource::Phantom {
                size: options.phantom_size,
                seed: PhantomParams::default().seed,
                rgb: false,
            }),
        };
        let (labels, model) = (options.labels.clone(), options.model.clone());
        let what = match &source {
            Ok(s) => format!("generating {}", s.display_name()),
            Err(path) => format!("opening {}", path.display()),
        };
        let job = Job::spawn(what, move |progress| {
            let source = match source {
                Ok(s) => s,
                Err(path) => VolumeSource::for_path(&path)?,
            };
            let mut app = AppState::open_source(source, app_options, progress)?;
            let mut warnings = Vec::new();
            if let Some(path) = labels {
                progress.set_stage(format!("reading labels {}", path.display()), 0);
                app.apply(Action::LoadLabels { path })?;
            }
            if let Some(path) = model {
                progress.set_stage(format!("reading model {}", path.display()), 0);
                warnings.extend(app.load_model(&path)?);
            }
            Ok((app, warnings))
        });
        Loading { job, error: None }
    }

    /// The session once it is read (exactly once); never blocks.
    pub fn poll(&mut self) -> Option<Result<(AppState, Vec<String>), AppError>> {
        if self.error.is_some() {
            return None;
        }
        self.job.poll()
    }

    /// Keeps a failed load's message on screen (until the window closes).
    pub fn failed(&mut self, error: &AppError) {
        self.error = Some(format!("{}: {error}", self.job.what));
    }

    pub fn is_running(&self) -> bool {
        self.error.is_none()
    }

    pub fn show(&mut self, root: &mut egui::Ui) {
        egui::CentralPanel::default().show(root, |ui| {
            ui.vertical_centered(|ui| {
                ui.add_space(ui.available_height() * 0.35);
                ui.heading("volpaint");
                match &self.error {
                    Some(e) => {
                        ui.colored_label(Color32::from_rgb(255, 120, 100), e);
                        ui.label("Close the window and try another file.");
                    }
                    None => {
                        ui.set_max_width(420.0);
                        if progress_row(
                            ui,
                            &self.job.what,
                            &self.job.progress(),
                            self.job.is_cancelled(),
                        ) {
                            self.job.cancel();
                        }
                    }
                }
            });
        });
    }
}

/// A job's progress: what, stage, a bar (animated when the stage has no
/// count) and a Cancel button; true when Cancel was clicked.
fn progress_row(ui: &mut egui::Ui, what: &str, p: &ProgressSnapshot, cancelled: bool) -> bool {
    let mut cancel = false;
    ui.horizontal(|ui| {
        ui.label(what);
        let bar = match p.fraction() {
            Some(f) => egui::ProgressBar::new(f).show_percentage(),
            None => egui::ProgressBar::new(0.0).animate(true),
        };
        ui.add(bar.desired_width(160.0).text(p.stage.clone()));
        if cancelled {
            ui.label("cancelling…");
        } else {
            cancel = ui.button("Cancel").clicked();
        }
    });
    cancel
}

pub struct ViewerUi {
    app: AppState,
    /// Another volume being read (path field, drag-and-drop).
    opening: Option<Job<(VolumeSource, crate::volume::Volume)>>,
    /// A saved classifier being applied to a whole volume.
    applying: Option<Job<Outcome>>,
    /// A session (or an autosave) being read: it replaces the current one.
    replacing: Option<Job<(AppState, Vec<String>)>>,
    /// The apply section's fields: model, volume, output.
    apply_paths: [String; 3],
    /// Output store of the full-resolution apply (a coarse Zarr level open).
    full_res_output: String,
    script: Option<ScriptRunner>,
    /// A `train`/`wait` step of the script still running (frames keep drawing).
    script_wait_until: Option<Instant>,
    /// A script's `resize`: the size for the event loop to request, then
    /// the size the script waits for (until the deadline).
    resize_request: Option<[u32; 2]>,
    resize_wait: Option<([u32; 2], Instant)>,
    window_logical: [u32; 2],
    slices: [SliceTexture; 3],
    bar: Option<egui::TextureHandle>,
    view3d: View3d,
    /// The volume the 3-D worker has; a new one (open, restore) restarts it.
    volume3d: Arc<crate::volume::Volume>,
    validation: bool,
    textures3d: Vec<(RenderMode, egui::TextureHandle)>,
    /// The feature-bank scales text while the user edits it.
    bank_scales_edit: Option<String>,
    view3d_note: Option<String>,
    render_ms: Option<f64>,
    classify3d_ms: Option<f64>,
    /// Newest 3-D frame seconds per path [PRE, POST] (the auto choice).
    frame3d_s: [Option<f64>; 2],
    /// (generation, when seen) of the selected material's newest model, and
    /// the smoothed seconds between new models while training.
    model_seen: Option<(u64, Instant)>,
    model_every_s: Option<f64>,
    gpu_bytes: usize,
    stroke: Option<ActiveStroke>,
    path_field: String,
    rename: Option<(MaterialId, String)>,
    message: Option<(String, bool)>,
    quit_prompt: bool,
    quit_confirmed: bool,
    recovery: Vec<RecoveryEntry>,
    cpu_adapter: bool,
    /// Progressive 3-D rendering: the level of each request, from the
    /// view's changes and the measured frame times.
    progressive: LevelChooser,
    /// The level of the 3-D frame shown.
    level3d: Level,
    /// A script's continuous orbit in progress, and what the last one
    /// measured (report `view3d`).
    drag: Option<ScriptedDrag>,
    drag_stats: Option<DragStats>,
    /// 3-D frames delivered per progressive level label.
    levels_used: std::collections::BTreeMap<String, u64>,
    pixels_per_point: f32,
    // Facts for the report.
    colour_bar_px: Option<[f32; 4]>,
    classified_hashes: Vec<u64>,
    latencies: Vec<StrokeLatency>,
    pending_latency: Option<PendingLatency>,
    frames_3d: u64,
    /// Slice textures rebuilt (image made and uploaded) and their UI-thread ms.
    slice_rebuilds: u64,
    slice_rebuild_ms: f64,
    errors: Vec<String>,
}

fn hash_of(value: impl Hash) -> u64 {
    let mut h = DefaultHasher::new();
    value.hash(&mut h);
    h.finish()
}

/// Fills `area` outside `hole` (up to four bands; nothing where `hole`
/// covers it all).
fn fill_around(painter: &egui::Painter, area: Rect, hole: Rect, colour: Color32) {
    let hole = hole.intersect(area);
    if !hole.is_positive() {
        painter.rect_filled(area, 0.0, colour);
        return;
    }
    let bands = [
        Rect::from_min_max(area.min, Pos2::new(area.max.x, hole.min.y)),
        Rect::from_min_max(Pos2::new(area.min.x, hole.max.y), area.max),
        Rect::from_min_max(
            Pos2::new(area.min.x, hole.min.y),
            Pos2::new(hole.min.x, hole.max.y),
        ),
        Rect::from_min_max(
            Pos2::new(hole.max.x, hole.min.y),
            Pos2::new(area.max.x, hole.max.y),
        ),
    ];
    for band in bands.into_iter().filter(|b| b.is_positive()) {
        painter.rect_filled(band, 0.0, colour);
    }
}

fn axis_name(axis: Axis) -> &'static str {
    match axis {
        Axis::X => "X",
        Axis::Y => "Y",
        Axis::Z => "Z",
    }
}

/// The paper's inputs as a `--features` list ("value,gradient,...").
fn paper_list(inputs: crate::features::Inputs) -> Vec<&'static str> {
    let mut list = Vec::new();
    for (on, name) in [
        (inputs.value, "value"),
        (inputs.gradient, "gradient"),
        (inputs.neighbors, "neighbors"),
    ] {
        if on {
            list.push(name);
        }
    }
    match inputs.position {
        Some(PositionMode::Grid) => list.push("position"),
        Some(PositionMode::WorldMm) => list.push("position-mm"),
        None => {}
    }
    list
}

/// "value+gradient (2 features)", "value+smooth+hessian @ 1/3.5 mm (9
/// features)": the input set as the cost list names it.
fn inputs_label(inputs: crate::features::Inputs, spec: &crate::features::FeatureSpec) -> String {
    // Display names ("neighbours"), as the app's own cost labels.
    let mut parts: Vec<&str> = paper_list(inputs)
        .into_iter()
        .map(|p| if p == "neighbors" { "neighbours" } else { p })
        .collect();
    if let Some(bank) = &spec.bank {
        parts.extend(bank.groups.iter().map(|g| g.name()));
    }
    let scales = spec.bank.as_ref().map_or(String::new(), |b| {
        let s: Vec<String> = b.scales_mm.iter().map(|s| s.to_string()).collect();
        format!(" @ {} mm", s.join("/"))
    });
    format!("{}{scales} ({} features)", parts.join("+"), spec.len())
}

/// Whether a picker edit is a real change: egui's picker goes through HSV
/// and back, which can move a colour by float rounding without the user
/// changing it; one 8-bit sRGB step is the least visible change.
fn picker_changed_colour(changed: bool, before: [f32; 3], after: [f32; 3]) -> bool {
    changed
        && before
            .iter()
            .zip(after)
            .any(|(&b, a)| crate::app::linear_to_srgb8(b) != crate::app::linear_to_srgb8(a))
}

/// Net mouse-wheel movement this frame (positive: away from the user),
/// from the raw events so one notch is one slice whatever the smoothing.
fn wheel_notches(input: &egui::InputState) -> f32 {
    input
        .events
        .iter()
        .map(|e| match e {
            egui::Event::MouseWheel { delta, .. } => delta.y,
            _ => 0.0,
        })
        .sum()
}

impl ViewerUi {
    /// The viewer on a session [`Loading`] read (`warnings`: about the
    /// model it loaded).
    pub fn new(
        app: AppState,
        warnings: Vec<String>,
        options: &ViewerOptions,
        ctx: &Arc<GpuContext>,
    ) -> Result<ViewerUi, ViewerError> {
        // rayon's pool (the X slice, training batches) works for the
        // background threads: it yields to the UI thread like they do.
        rayon::broadcast(|_| crate::app::priority::lower_current_thread_priority());
        let mut ui = ViewerUi {
            opening: None,
            applying: None,
            replacing: None,
            apply_paths: Default::default(),
            full_res_output: String::new(),
            view3d: View3d::start(Arc::clone(app.volume()), options.validation),
            volume3d: Arc::clone(app.volume()),
            validation: options.validation,
            app,
            script: None,
            script_wait_until: None,
            resize_request: None,
            resize_wait: None,
            window_logical: [0, 0],
            slices: std::array::from_fn(|_| SliceTexture {
                texture: None,
                signature: 0,
            }),
            bar: None,
            textures3d: Vec::new(),
            bank_scales_edit: None,
            view3d_note: None,
            render_ms: None,
            classify3d_ms: None,
            frame3d_s: [None, None],
            model_seen: None,
            model_every_s: None,
            gpu_bytes: 0,
            stroke: None,
            path_field: String::new(),
            rename: None,
            message: None,
            quit_prompt: false,
            quit_confirmed: false,
            recovery: Vec::new(),
            cpu_adapter: ctx.adapter().device_type == ash::vk::PhysicalDeviceType::CPU,
            progressive: LevelChooser::new(
                options
                    .budget_ms
                    .unwrap_or(crate::gpu::progressive::DEFAULT_BUDGET_MS),
            ),
            level3d: LEVELS[0],
            drag: None,
            drag_stats: None,
            levels_used: std::collections::BTreeMap::new(),
            pixels_per_point: 1.0,
            colour_bar_px: None,
            classified_hashes: Vec::new(),
            latencies: Vec::new(),
            pending_latency: None,
            frames_3d: 0,
            slice_rebuilds: 0,
            slice_rebuild_ms: 0.0,
            errors: Vec::new(),
        };
        if !warnings.is_empty() {
            ui.message = Some((warnings.join("; "), false));
        }
        if let Some(url) = &options.follow {
            ui.app
                .follow(url, crate::app::FOLLOW_INTERVAL)
                .map_err(|e| ViewerError::App(format!("--follow: {e}")))?;
        }
        if let Some(path) = &options.script {
            let script = Script::load(path).map_err(|e| ViewerError::App(e.to_string()))?;
            ui.script = Some(ScriptRunner::new(script));
        } else {
            ui.recovery = Recovery::find(ui.app.options().recovery_dir.as_deref());
        }
        Ok(ui)
    }

    /// Applies a user action; errors go to the message line.
    fn act(&mut self, action: Action) {
        let name = action.name();
        let painted = matches!(action, Action::Paint { .. });
        match self.app.apply(action) {
            Ok(outcome) => {
                match &outcome {
                    Outcome::Saved { path } => {
                        self.message = Some((format!("saved {}", path.display()), false))
                    }
                    Outcome::Loaded { path, warnings } => {
                        let mut text = format!("loaded {}", path.display());
                        for w in warnings {
                            text.push_str(&format!("; warning: {w}"));
                        }
                        self.message = Some((text, !warnings.is_empty()));
                        self.view3d.invalidate();
                    }
                    Outcome::Applied {
                        output, seconds, ..
                    } => {
                        self.message = Some((
                            format!("wrote {} in {seconds:.1} s", output.display()),
                            false,
                        ))
                    }
                    _ => {}
                }
                if painted {
                    self.start_latency();
                }
            }
            Err(e) => {
                let text = format!("{name}: {e}");
                self.errors.push(text.clone());
                self.message = Some((text, true));
            }
        }
    }

    /// Starts timing a stroke that was just applied.
    fn start_latency(&mut self) {
        // A stroke before the previous one showed everywhere: keep what
        // was measured of it.
        if let Some(p) = self.pending_latency.take() {
            self.latencies.push(p.latency);
        }
        self.pending_latency = Some(PendingLatency {
            released: Instant::now(),
            trained_at: None,
            paint_generation: self.app.paint_generation(),
            latency: StrokeLatency {
                to_slice_ms: None,
                to_trained_slice_ms: None,
                to_3d_ms: None,
            },
        });
    }

    /// Advances a scripted drag by the time elapsed; true while it runs.
    fn step_drag(&mut self) -> Result<bool, ViewerError> {
        let Some(d) = &mut self.drag else {
            return Ok(false);
        };
        let t = (d.start.elapsed().as_secs_f64() / d.over.as_secs_f64().max(1e-9)).min(1.0);
        let step = match &mut d.motion {
            Motion::Orbit {
                d_azimuth_deg,
                d_elevation_deg,
                applied,
            } => {
                let (az, el) = (*d_azimuth_deg * t as f32, *d_elevation_deg * t as f32);
                let step = Action::Orbit {
                    d_azimuth_deg: az - applied[0],
                    d_elevation_deg: el - applied[1],
                    over_ms: 0,
                };
                *applied = [az, el];
                Some(step)
            }
            Motion::Slice { axis, from, to } => {
                let at = *from as f64 + (*to as f64 - *from as f64) * t;
                let slice = at.round() as usize;
                (slice != self.app.view().slices[axis.index()]).then_some(Action::SetSlice {
                    axis: *axis,
                    slice,
                    over_ms: 0,
                })
            }
        };
        let done = t >= 1.0;
        let kind = d.motion.kind();
        let stats = done.then(|| DragStats {
            kind,
            frames: self.frames_3d - d.frames_at_start,
            slice_updates: self.slice_rebuilds - d.slice_updates_at_start,
            seconds: d.start.elapsed().as_secs_f64(),
            ended: Instant::now(),
            refine_ms: None,
        });
        if let Some(step) = step {
            self.app
                .apply(step)
                .map_err(|e| ViewerError::App(format!("script {kind}: {e}")))?;
        }
        if let Some(s) = stats {
            self.drag = None;
            self.drag_stats = Some(s);
        }
        Ok(!done)
    }

    /// Runs due script steps; true once the script is done (or absent).
    pub fn step_script(&mut self) -> Result<bool, ViewerError> {
        if self.step_drag()? {
            return Ok(false);
        }
        if let Some((size, deadline)) = self.resize_wait {
            if size != self.window_logical && Instant::now() < deadline {
                return Ok(false);
            }
            if size != self.window_logical {
                tracing::warn!(
                    "the window did not take the size {size:?} (it is {:?})",
                    self.window_logical
                );
            }
            self.resize_wait = None;
        }
        if let Some(until) = self.script_wait_until {
            if Instant::now() < until {
                return Ok(false);
            }
            self.script_wait_until = None;
        }
        // A script's open/session step runs as the UI's does: in the
        // background, the script waiting for it.
        if self.opening.is_some() || self.replacing.is_some() {
            return Ok(false);
        }
        let Some(runner) = &mut self.script else {
            return Ok(true);
        };
        // One step per frame, so every step is drawn; the steps a window
        // plays over frames come back to it (app::script).
        let played = runner
            .play_next(&mut self.app, true)
            .map_err(|e| ViewerError::App(e.to_string()))?;
        match played {
            None => return Ok(true),
            Some(Played::Applied { action, .. }) => {
                if matches!(action, Action::Paint { .. }) {
                    self.start_latency();
                }
            }
            // The viewer takes the final screenshot (--screenshot).
            Some(Played::Host(HostStep::Screenshot)) => {}
            Some(Played::Host(HostStep::Wait { ms })) => {
                self.script_wait_until = Some(Instant::now() + Duration::from_millis(ms));
            }
            Some(Played::Host(HostStep::Drag {
                d_azimuth_deg,
                d_elevation_deg,
                over_ms,
            })) => {
                self.drag = Some(ScriptedDrag {
                    start: Instant::now(),
                    over: Duration::from_millis(over_ms),
                    motion: Motion::Orbit {
                        d_azimuth_deg,
                        d_elevation_deg,
                        applied: [0.0, 0.0],
                    },
                    frames_at_start: self.frames_3d,
                    slice_updates_at_start: self.slice_rebuilds,
                });
            }
            Some(Played::Host(HostStep::SliceSweep { axis, to, over_ms })) => {
                self.drag = Some(ScriptedDrag {
                    start: Instant::now(),
                    over: Duration::from_millis(over_ms),
                    motion: Motion::Slice {
                        axis,
                        from: self.app.view().slices[axis.index()],
                        to,
                    },
                    frames_at_start: self.frames_3d,
                    slice_updates_at_start: self.slice_rebuilds,
                });
            }
            Some(Played::Host(HostStep::OpenVolume { path })) => self.start_open(path),
            Some(Played::Host(HostStep::LoadSession { path })) => self.start_load_session(path),
            Some(Played::Host(HostStep::Resize { width, height })) => {
                self.resize_request = Some([width, height]);
                self.resize_wait = Some(([width, height], Instant::now() + RESIZE_TIMEOUT));
            }
        }
        Ok(false)
    }

    /// A window size (logical pixels) a script asked for, once.
    pub fn take_resize_request(&mut self) -> Option<[u32; 2]> {
        self.resize_request.take()
    }

    pub fn script_steps_done(&self) -> usize {
        self.script.as_ref().map_or(0, ScriptRunner::steps_done)
    }

    /// Whether frames should keep coming (training, rendering, dragging).
    pub fn busy(&self) -> bool {
        self.app.is_busy()
            || self.opening.is_some()
            || self.applying.is_some()
            || self.replacing.is_some()
            || self.view3d.busy()
            || self.stroke.is_some()
            || self.pending_latency.is_some()
            || self.drag.is_some()
            || self.progressive.refine_pending()
    }

    /// Everything the last script step changed is on screen: the 3-D
    /// worker rendered the newest view (and its frame was picked up).
    pub fn settled(&self) -> bool {
        // Background training (--live) may never settle: not waited for.
        self.stroke.is_none() && self.view3d.idle() && !self.view3d_has_result()
    }

    fn view3d_has_result(&self) -> bool {
        self.view3d.has_result()
    }

    /// The 3-D worker's validation log (counted with the window's).
    pub fn validation_log(&self) -> Option<Arc<crate::gpu::ValidationLog>> {
        self.view3d.validation_log()
    }

    pub fn needs_redraw(&self) -> bool {
        self.busy()
    }

    /// Close button: true to close now; false shows the unsaved-changes prompt.
    pub fn request_quit(&mut self) -> bool {
        if self.app.has_unsaved_changes() && !self.quit_confirmed {
            self.quit_prompt = true;
            false
        } else {
            // An autosave still being written would recreate the file.
            if let Err(e) = self.app.finish_autosave() {
                tracing::warn!("autosave at quit: {e}");
            }
            self.app.discard_recovery();
            true
        }
    }

    pub fn quit_confirmed(&self) -> bool {
        self.quit_confirmed
    }

    /// A file dropped onto the window: opened by its kind.
    pub fn file_dropped(&mut self, path: PathBuf) {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().to_lowercase())
            .unwrap_or_default();
        let action = if name.ends_with(".json") && name.contains("session") {
            self.start_load_session(path);
            return;
        } else if name.ends_with(".json") || name.ends_with(".vpm") {
            Action::LoadModel { path }
        } else if name.contains("label") {
            Action::LoadLabels { path }
        } else {
            self.start_open(path);
            return;
        };
        self.act(action);
        self.reset_textures();
    }

    /// Reads another volume on a worker thread (the current one stays
    /// usable meanwhile); [`ViewerUi::poll_jobs`] switches when it is read.
    fn start_open(&mut self, path: PathBuf) {
        self.opening = Some(AppState::start_open_volume(path));
    }

    /// Reads a session file (and its volume) on a worker thread.
    fn start_load_session(&mut self, path: PathBuf) {
        let options = self.app.options().clone();
        let what = format!("opening session {}", path.display());
        self.replacing = Some(Job::spawn(what, move |progress| {
            progress.set_stage("reading the session and its volume", 0);
            AppState::load_session(&path, options)
        }));
    }

    /// Picks up finished background jobs (open, apply); never blocks.
    fn poll_jobs(&mut self) {
        if let Some(result) = self.replacing.as_mut().and_then(Job::poll) {
            let job = self.replacing.take();
            let what = job.as_ref().map(|j| j.what.clone()).unwrap_or_default();
            // Reading a session has no cancel points: a cancelled one is
            // dropped when it arrives.
            let cancelled = job.is_some_and(|j| j.is_cancelled());
            match result.and_then(|r| {
                if cancelled {
                    Err(AppError::Cancelled)
                } else {
                    Ok(r)
                }
            }) {
                Ok((app, warnings)) => {
                    self.app = app;
                    self.reset_textures();
                    let mut text = format!("{what}: done");
                    for w in &warnings {
                        text.push_str(&format!("; warning: {w}"));
                    }
                    self.message = Some((text, !warnings.is_empty()));
                }
                Err(e) => self.job_finished(&what, Err(e)),
            }
        }
        if let Some(result) = self.opening.as_mut().and_then(Job::poll) {
            let what = self
                .opening
                .take()
                .map(|j| j.what.clone())
                .unwrap_or_default();
            let opened = result.and_then(|(source, volume)| {
                let path = match &source {
                    VolumeSource::File { path } | VolumeSource::Zarr { path, .. } => path.clone(),
                    VolumeSource::Phantom { .. } => PathBuf::new(),
                };
                let warnings = self.app.open_loaded_volume(source, volume)?;
                Ok(Outcome::Loaded { path, warnings })
            });
            self.job_finished(&what, opened);
            self.reset_textures();
        }
        if let Some(result) = self.applying.as_mut().and_then(Job::poll) {
            let what = self
                .applying
                .take()
                .map(|j| j.what.clone())
                .unwrap_or_default();
            self.job_finished(&what, result);
        }
    }

    fn job_finished(&mut self, what: &str, result: Result<Outcome, AppError>) {
        match result {
            Ok(Outcome::Loaded { path, warnings }) => {
                let mut text = format!("opened {}", path.display());
                for w in &warnings {
                    text.push_str(&format!("; warning: {w}"));
                }
                self.message = Some((text, !warnings.is_empty()));
            }
            Ok(Outcome::Applied {
                output,
                seconds,
                warnings,
                ..
            }) => {
                let mut text = format!("wrote {} in {seconds:.1} s", output.display());
                for w in &warnings {
                    text.push_str(&format!("; warning: {w}"));
                }
                self.message = Some((text, !warnings.is_empty()));
            }
            Ok(_) => {}
            Err(AppError::Cancelled) => self.message = Some((format!("{what}: cancelled"), false)),
            Err(e) => {
                let text = format!("{what}: {e}");
                self.errors.push(text.clone());
                self.message = Some((text, true));
            }
        }
    }

    /// Progress bars of the running jobs, with Cancel.
    fn job_rows(&mut self, ui: &mut egui::Ui) {
        for job in [
            self.opening
                .as_ref()
                .map(|j| (j.what.clone(), j.progress(), j.is_cancelled(), 0)),
            self.applying
                .as_ref()
                .map(|j| (j.what.clone(), j.progress(), j.is_cancelled(), 1)),
            self.replacing
                .as_ref()
                .map(|j| (j.what.clone(), j.progress(), j.is_cancelled(), 2)),
        ]
        .into_iter()
        .flatten()
        {
            let (what, p, cancelled, which) = job;
            if progress_row(ui, &what, &p, cancelled) {
                match which {
                    0 => self.opening.as_ref().map(Job::cancel),
                    1 => self.applying.as_ref().map(Job::cancel),
                    _ => self.replacing.as_ref().map(Job::cancel),
                };
            }
        }
    }

    fn reset_textures(&mut self) {
        for s in &mut self.slices {
            s.signature = 0;
        }
        self.view3d.invalidate();
    }

    pub fn report(&self) -> serde_json::Value {
        let status = self.app.status();
        serde_json::json!({
            "painted_voxels": self.app.labels().painted_count(),
            "painted_in": status.painted_in,
            "painted_out": status.painted_out,
            "trained": self.app.selected().is_some_and(|m| m.model.is_some()),
            "training_samples": status.training.samples,
            "training_error": status.training.error,
            // Epochs (MLP) or SMO iterations (SVM) and the seconds they took.
            "training_iterations": status.training.iterations_total,
            "training_seconds": status.training.train_seconds,
            "classified_slice_hash_first": self.classified_hashes.first(),
            "classified_slice_hash_last": self.classified_hashes.last(),
            "colour_bar_px": self.colour_bar_px,
            "colour_low_rgb": CERTAINTY_LOW_RGB,
            "colour_high_rgb": CERTAINTY_HIGH_RGB,
            "frames_3d": self.frames_3d,
            "render_ms": self.render_ms,
            "classify3d_ms": self.classify3d_ms,
            "last_classify_ms": status.last_classify_ms,
            "stroke_latencies": self.latencies,
            "followed_models": self.app.following().map(|f| f.received),
            "volume_dims": self.app.volume().dims(),
            "slice_rebuilds": self.slice_rebuilds,
            "slice_rebuild_ms": self.slice_rebuild_ms,
            // Progressive 3-D: frames per second delivered during the last
            // scripted drag, ms from its end to the full-quality frame,
            // frames per level.
            "view3d": {
                "budget_ms": self.progressive.budget_ms,
                "interactive_fps": self.drag_stats.as_ref().map(|s| s.frames as f64 / s.seconds.max(1e-9)),
                "drag_frames": self.drag_stats.as_ref().map(|s| s.frames),
                "drag_kind": self.drag_stats.as_ref().map(|s| s.kind),
                // Slice images per second during the drag (a slice sweep's
                // own rate; the 3-D view follows only with slicers shown).
                "drag_slice_fps": self.drag_stats.as_ref().map(|s| s.slice_updates as f64 / s.seconds.max(1e-9)),
                "refine_ms": self.drag_stats.as_ref().and_then(|s| s.refine_ms),
                "levels": self.levels_used,
            },
            "errors": self.errors,
        })
    }

    pub fn show(&mut self, root: &mut egui::Ui, info: &FrameInfo<'_>) {
        let ctx = &root.ctx().clone();
        self.pixels_per_point = ctx.pixels_per_point();
        self.window_logical = info.window_logical;
        self.app.poll_training();
        self.record_classified_hash();
        if let Err(e) = self.app.maybe_autosave(Instant::now()) {
            self.message = Some((format!("autosave: {e}"), true));
        }
        if !Arc::ptr_eq(self.app.volume(), &self.volume3d) {
            self.volume3d = Arc::clone(self.app.volume());
            self.view3d = View3d::start(Arc::clone(&self.volume3d), self.validation);
            self.textures3d.clear();
            self.reset_textures();
        }
        self.keyboard(ctx);
        self.receive_3d(ctx);
        self.poll_jobs();
        self.app.poll_follow();

        egui::Panel::top("files").show(root, |ui| {
            self.file_row(ui);
            self.job_rows(ui);
        });
        egui::Panel::bottom("status").show(root, |ui| self.status_bar(ui, info));
        egui::Panel::left("panels")
            .resizable(true)
            .default_size(250.0)
            .show(root, |ui| {
                egui::ScrollArea::vertical().show(ui, |ui| self.side_panels(ui));
            });
        egui::CentralPanel::default().show(root, |ui| self.central(ctx, ui));
        self.dialogs(ctx);
        self.track_latency();
    }

    /// Remembers each new classified Z slice (the report shows whether
    /// scripted strokes changed it).
    fn record_classified_hash(&mut self) {
        if let Some(c) = self.app.classified_slice(Axis::Z) {
            let bits: Vec<u32> = c.certainty.iter().map(|v| v.to_bits()).collect();
            let h = hash_of((c.slice, bits));
            if self.classified_hashes.last() != Some(&h) {
                self.classified_hashes.push(h);
            }
        }
    }

    fn track_latency(&mut self) {
        let Some(p) = self.pending_latency.as_mut() else {
            return;
        };
        let elapsed = p.released.elapsed().as_secs_f64() * 1e3;
        let trained_gen = self.app.status().training.paint_generation;
        if p.latency.to_trained_slice_ms.is_none()
            && trained_gen >= p.paint_generation
            && self.app.classified_slice(Axis::Z).is_some()
        {
            p.latency.to_trained_slice_ms = Some(elapsed);
            p.trained_at = Some(Instant::now());
        }
        let done = p.latency.to_trained_slice_ms.is_some() && p.latency.to_3d_ms.is_some();
        if done || elapsed > 10_000.0 {
            self.latencies.push(p.latency);
            self.pending_latency = None;
        }
    }

    fn keyboard(&mut self, ctx: &egui::Context) {
        if ctx.egui_wants_keyboard_input() {
            return;
        }
        let (undo, redo, smaller, bigger) = ctx.input(|i| {
            let cmd = i.modifiers.command;
            (
                cmd && !i.modifiers.shift && i.key_pressed(egui::Key::Z),
                cmd && ((i.modifiers.shift && i.key_pressed(egui::Key::Z))
                    || i.key_pressed(egui::Key::Y)),
                i.key_pressed(egui::Key::OpenBracket),
                i.key_pressed(egui::Key::CloseBracket),
            )
        });
        if undo {
            self.act(Action::Undo);
        }
        if redo {
            self.act(Action::Redo);
        }
        if smaller {
            self.act(Action::ScaleBrush { factor: 0.8 });
        }
        if bigger {
            self.act(Action::ScaleBrush { factor: 1.25 });
        }
        let tool = ctx.input(|i| {
            if i.key_pressed(egui::Key::I) {
                Some(Tool::In)
            } else if i.key_pressed(egui::Key::O) {
                Some(Tool::Out)
            } else if i.key_pressed(egui::Key::E) {
                Some(Tool::Erase)
            } else {
                None
            }
        });
        if let Some(tool) = tool {
            self.act(Action::SetTool { tool });
        }
    }

    fn file_row(&mut self, ui: &mut egui::Ui) {
        ui.horizontal(|ui| {
            ui.label("File:");
            ui.add(
                egui::TextEdit::singleline(&mut self.path_field)
                    .hint_text("path (or drop a file onto the window)")
                    .desired_width(320.0),
            );
            let path = PathBuf::from(self.path_field.trim());
            let has_path = !self.path_field.trim().is_empty();
            ui.add_enabled_ui(has_path, |ui| {
                ui.menu_button("Open", |ui| {
                    if ui.button("volume").clicked() {
                        self.start_open(path.clone());
                        ui.close();
                    }
                    if ui.button("labels").clicked() {
                        self.act(Action::LoadLabels { path: path.clone() });
                        ui.close();
                    }
                    if ui.button("model").clicked() {
                        self.act(Action::LoadModel { path: path.clone() });
                        ui.close();
                    }
                    if ui.button("session").clicked() {
                        self.start_load_session(path.clone());
                        ui.close();
                    }
                });
                ui.menu_button("Save", |ui| {
                    if ui.button("labels (NIfTI)").clicked() {
                        self.act(Action::SaveLabels { path: path.clone() });
                        ui.close();
                    }
                    if ui.button("model").clicked() {
                        self.act(Action::SaveModel {
                            path: path.clone(),
                            material: None,
                        });
                        ui.close();
                    }
                    if ui.button("session").clicked() {
                        self.act(Action::SaveSession { path: path.clone() });
                        ui.close();
                    }
                });
            });
            ui.separator();
            ui.label(self.app.source().display_name());
            if let Some((text, is_error)) = &self.message {
                ui.separator();
                let colour = if *is_error {
                    Color32::from_rgb(255, 120, 100)
                } else {
                    ui.visuals().text_color()
                };
                ui.colored_label(colour, text);
            }
        });
    }

    fn status_bar(&mut self, ui: &mut egui::Ui, info: &FrameInfo<'_>) {
        let status = self.app.status();
        let t = &status.training;
        ui.horizontal_wrapped(|ui| {
            ui.label(info.adapter);
            ui.separator();
            ui.label(format!(
                "samples {} ({} in / {} out)",
                t.samples, t.samples_in, t.samples_out
            ));
            ui.separator();
            ui.label(match t.error {
                Some(e) => format!("error {e:.4}"),
                None => "error –".into(),
            });
            ui.separator();
            ui.label(format!("{:.0} it/s", t.iterations_per_s));
            if t.converged {
                ui.label("(converged)");
            }
            if let Some(note) = &t.note {
                ui.label(note);
            }
            ui.separator();
            ui.label(match status.last_classify_ms {
                Some(ms) => format!("slices {ms:.1} ms"),
                None => "slices –".into(),
            });
            ui.label(match self.classify3d_ms {
                Some(ms) => format!("volume {ms:.0} ms"),
                None => "volume –".into(),
            });
            ui.separator();
            let ui_fps = info.frame_ms.map_or(0.0, |ms| 1e3 / ms.max(1e-3));
            ui.label(format!("UI {ui_fps:.0} fps"));
            ui.label(match self.render_ms {
                Some(ms) => format!(
                    "3-D {:.1} fps · {}",
                    1e3 / ms.max(1e-3),
                    self.level3d.label()
                ),
                None => "3-D –".into(),
            });
            ui.separator();
            ui.label(format!(
                "GPU {:.1} MiB",
                self.gpu_bytes as f64 / (1024.0 * 1024.0)
            ));
            // The CPU feature bank's planes live in host memory (training and
            // the slices use them; the GPU's images are in "GPU" above).
            let bank_bytes = crate::features::BankPlanes::cached_bytes();
            if bank_bytes > 0 {
                ui.label(format!(
                    "feature bank {:.0} MiB (CPU)",
                    bank_bytes as f64 / (1024.0 * 1024.0)
                ));
            }
            if self.view3d.busy() {
                ui.add(egui::Spinner::new());
            }
            if status.unsaved {
                ui.separator();
                ui.label("unsaved");
            }
            if let Some(f) = self.app.following() {
                ui.separator();
                ui.label(format!(
                    "following {} ({} received, read-only)",
                    f.url, f.received
                ));
                if let Some(e) = &f.last_error {
                    ui.colored_label(Color32::from_rgb(255, 120, 100), e);
                }
            }
        });
    }

    fn side_panels(&mut self, ui: &mut egui::Ui) {
        ui.heading("Brush");
        let brush = self.app.view().brush;
        ui.horizontal(|ui| {
            for (tool, label) in [
                (Tool::In, "in (I)"),
                (Tool::Out, "out (O)"),
                (Tool::Erase, "erase (E)"),
            ] {
                if ui.selectable_label(brush.tool == tool, label).clicked() {
                    self.act(Action::SetTool { tool });
                }
            }
        });
        let mut radius = brush.radius_mm;
        if ui
            .add(egui::Slider::new(&mut radius, 0.5..=30.0).text("radius mm ([ ])"))
            .changed()
        {
            self.act(Action::SetBrushRadius { radius_mm: radius });
        }
        ui.horizontal(|ui| {
            let s = self.app.status();
            if ui
                .add_enabled(s.undo_len > 0, egui::Button::new("Undo"))
                .clicked()
            {
                self.act(Action::Undo);
            }
            if ui
                .add_enabled(s.redo_len > 0, egui::Button::new("Redo"))
                .clicked()
            {
                self.act(Action::Redo);
            }
        });
        ui.separator();
        self.materials_panel(ui);
        ui.separator();
        self.classifier_panel(ui);
        ui.separator();
        self.view_panel(ui);
        ui.separator();
        self.render_panel(ui);
        ui.separator();
        self.apply_panel(ui);
    }

    /// Apply a saved classifier to a whole volume (another scan) and write
    /// the certainty as NIfTI, on a worker thread with progress.
    fn apply_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Apply a saved classifier");
        for (field, hint) in
            self.apply_paths
                .iter_mut()
                .zip(["model file", "volume", "output .nii.gz"])
        {
            ui.add(egui::TextEdit::singleline(field).hint_text(hint));
        }
        let [model, volume, output] = self.apply_paths.clone().map(|p| PathBuf::from(p.trim()));
        let ready =
            self.applying.is_none() && self.apply_paths.iter().all(|p| !p.trim().is_empty());
        if ui.add_enabled(ready, egui::Button::new("Apply")).clicked() {
            self.applying = Some(start_apply_model(model, volume, output));
        }
        ui.small("the model's normalisation is checked against the volume (domain-shift warning)");
        // A pyramid opened at a coarse level: the trained classifier on the
        // full-resolution level, chunk by chunk (as `classify --memory-limit`).
        if let VolumeSource::Zarr { path, level } = self.app.source().clone() {
            if level > 0 {
                ui.add(
                    egui::TextEdit::singleline(&mut self.full_res_output)
                        .hint_text("full-resolution output .zarr"),
                );
                let output = PathBuf::from(self.full_res_output.trim());
                let ready = self.applying.is_none() && !self.full_res_output.trim().is_empty();
                if ui
                    .add_enabled(ready, egui::Button::new("Apply at full resolution"))
                    .on_hover_text(format!(
                        "level 0 of {} (painting on level {level})",
                        path.display()
                    ))
                    .clicked()
                {
                    match self.app.model_file(None) {
                        Ok(model) => {
                            self.applying = Some(crate::app::start_apply_full_resolution(
                                model,
                                path,
                                output,
                                FULL_RES_MEMORY_LIMIT,
                            ))
                        }
                        Err(e) => self.message = Some((format!("apply: {e}"), true)),
                    }
                }
            }
        }
    }

    fn materials_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Materials");
        let selected = self.app.view().selected;
        let materials: Vec<_> = self
            .app
            .materials()
            .iter()
            .map(|m| (m.id, m.name.clone(), m.colour, m.visible, m.model.is_some()))
            .collect();
        for (id, name, colour, visible, trained) in materials {
            ui.horizontal(|ui| {
                // Material colours are linear; egui's `_rgb` picker takes
                // linear RGB and shows it sRGB-encoded (as the paint overlay,
                // app::linear_to_srgb8).
                let mut c = colour;
                if picker_changed_colour(ui.color_edit_button_rgb(&mut c).changed(), colour, c) {
                    self.act(Action::RecolourMaterial {
                        material: id,
                        colour: c,
                    });
                }
                let mut v = visible;
                if ui.checkbox(&mut v, "").on_hover_text("visible").changed() {
                    self.act(Action::SetMaterialVisible {
                        material: id,
                        visible: v,
                    });
                }
                match &mut self.rename {
                    Some((rid, text)) if *rid == id => {
                        let r = ui.text_edit_singleline(text);
                        if r.lost_focus() {
                            let name = text.clone();
                            self.rename = None;
                            self.act(Action::RenameMaterial { material: id, name });
                        }
                    }
                    _ => {
                        let label = if trained {
                            format!("{name} (trained)")
                        } else {
                            name.clone()
                        };
                        let r = ui.selectable_label(selected == Some(id), label);
                        if r.clicked() {
                            self.act(Action::SelectMaterial { material: id });
                        }
                        if r.double_clicked() {
                            self.rename = Some((id, name.clone()));
                        }
                    }
                }
                if ui.small_button("🗑").on_hover_text("delete").clicked() {
                    self.act(Action::DeleteMaterial { material: id });
                }
            });
        }
        if ui.button("Add material").clicked() {
            self.act(Action::AddMaterial { name: None });
        }
        ui.small("double-click a name to rename; only the selected material trains");
    }

    fn classifier_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Classifier");
        let Some(m) = self.app.selected() else {
            ui.label("no material selected");
            return;
        };
        let (learner, inputs, bank) = (m.learner.clone(), m.inputs, m.bank.clone());
        let mut is_mlp = matches!(learner, Learner::Mlp { .. });
        ui.horizontal(|ui| {
            let was = is_mlp;
            ui.radio_value(&mut is_mlp, true, "MLP");
            ui.radio_value(&mut is_mlp, false, "SVM");
            if was != is_mlp {
                let l = if is_mlp {
                    Learner::Mlp { hidden: 8 }
                } else {
                    Learner::Svm {
                        c: 10.0,
                        gamma: None,
                    }
                };
                self.act(Action::SetLearner {
                    material: None,
                    learner: l,
                });
            }
        });
        match learner {
            Learner::Mlp { hidden } => {
                let mut h = hidden;
                if ui
                    .add(egui::Slider::new(&mut h, 1..=64).text("hidden units"))
                    .changed()
                {
                    self.act(Action::SetLearner {
                        material: None,
                        learner: Learner::Mlp { hidden: h },
                    });
                }
            }
            Learner::Svm { c, gamma } => {
                let mut c2 = c;
                let mut auto = gamma.is_none();
                let mut g = gamma.unwrap_or(0.1);
                let mut changed = ui
                    .add(
                        egui::Slider::new(&mut c2, 0.01..=1000.0)
                            .logarithmic(true)
                            .text("C"),
                    )
                    .changed();
                changed |= ui.checkbox(&mut auto, "γ = scale").changed();
                if !auto {
                    changed |= ui
                        .add(
                            egui::Slider::new(&mut g, 1e-4..=100.0)
                                .logarithmic(true)
                                .text("γ"),
                        )
                        .changed();
                }
                if changed {
                    self.act(Action::SetLearner {
                        material: None,
                        learner: Learner::Svm {
                            c: c2,
                            gamma: (!auto).then_some(g),
                        },
                    });
                }
            }
        }
        ui.label("Inputs:");
        let mut next = inputs;
        let costs = self.app.status().input_costs;
        ui.horizontal_wrapped(|ui| {
            ui.checkbox(&mut next.value, "value");
            ui.checkbox(&mut next.gradient, "gradient");
            ui.checkbox(&mut next.neighbors, "neighbours");
            let mut position = next.position.is_some();
            if ui.checkbox(&mut position, "position").changed() {
                next.position = position.then_some(PositionMode::Grid);
            }
        });
        if next != inputs {
            self.act(Action::SetInputs {
                material: None,
                inputs: InputsArg::Flags(next),
                scales: None,
            });
        }
        // The multi-scale feature bank: groups and scales (mm). Choosing it
        // filters the volume once (seconds for a large volume).
        ui.label("Feature bank (scales in mm):");
        let groups = bank.as_ref().map(|b| b.groups.clone()).unwrap_or_default();
        let mut next_groups = groups.clone();
        ui.horizontal_wrapped(|ui| {
            for g in crate::features::BankGroup::ALL {
                let mut on = next_groups.contains(&g);
                if ui.checkbox(&mut on, g.name()).changed() {
                    if on {
                        next_groups.push(g);
                    } else {
                        next_groups.retain(|x| *x != g);
                    }
                }
            }
        });
        let scales_now = bank
            .as_ref()
            .map_or(crate::features::DEFAULT_SCALES_MM.to_vec(), |b| {
                b.scales_mm.clone()
            })
            .iter()
            .map(|s| s.to_string())
            .collect::<Vec<_>>()
            .join(",");
        let text = self
            .bank_scales_edit
            .get_or_insert_with(|| scales_now.clone());
        let edit = ui.add(egui::TextEdit::singleline(text).desired_width(160.0));
        let scales_done = edit.lost_focus() && *text != scales_now && !next_groups.is_empty();
        let scales_text = text.clone();
        if !edit.has_focus() {
            self.bank_scales_edit = None;
        }
        if next_groups != groups || scales_done {
            let mut list = paper_list(inputs);
            list.extend(next_groups.iter().map(|g| g.name()));
            self.act(Action::SetInputs {
                material: None,
                inputs: InputsArg::List(list.join(",")),
                scales: (!next_groups.is_empty()).then_some(scales_text),
            });
        }
        for c in costs.iter().rev().take(4) {
            ui.small(format!(
                "{}: classify {:.1} ms{}",
                c.label,
                c.classify_ms,
                c.render_fps
                    .map_or(String::new(), |f| format!(", render {f:.1} fps"))
            ));
        }
        // Model only what the scene requires: the smallest input set within
        // one accuracy point, found off the UI thread (classify::prune).
        self.app.poll_input_suggestion();
        let (running, ready) = match self.app.input_suggestion() {
            Some(s) => (
                s.is_running(),
                matches!(
                    s.state(),
                    crate::app::SuggestionState::Ready(_)
                        | crate::app::SuggestionState::ReadyBank(_)
                ),
            ),
            None => (false, false),
        };
        ui.horizontal_wrapped(|ui| {
            if ui
                .add_enabled(!running, egui::Button::new("Suggest inputs"))
                .on_hover_text("smallest input set within 1 point of held-out accuracy")
                .clicked()
            {
                self.act(Action::SuggestInputs {
                    tolerance: Some(0.01),
                    wait: false,
                });
            }
            if ready && ui.button("Use suggestion").clicked() {
                self.act(Action::ApplySuggestedInputs);
            }
        });
        if let Some(s) = self.app.input_suggestion() {
            ui.small(s.describe());
        }
    }

    fn view_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Slices");
        let view = self.app.view().clone();
        let mode = view.modes[2];
        ui.horizontal_wrapped(|ui| {
            for (m, label) in [
                (ViewMode::Data, "data"),
                (ViewMode::Classification, "classification"),
                (ViewMode::Overlay, "overlay"),
                (ViewMode::Uncertainty, "uncertainty"),
            ] {
                if ui.selectable_label(mode == m, label).clicked() {
                    self.act(Action::SetViewMode {
                        axis: None,
                        mode: m,
                    });
                }
            }
        });
        let wl = view.window_level;
        let (mut w, mut l) = (wl.window, wl.level);
        let stats = self.app.volume().stats(0);
        let (lo, hi) = (stats.min as f32, stats.max as f32);
        let span = (hi - lo).max(f32::MIN_POSITIVE);
        let mut changed = ui
            .add(egui::Slider::new(&mut w, span * 0.01..=span * 2.0).text("window"))
            .changed();
        changed |= ui
            .add(egui::Slider::new(&mut l, lo..=hi).text("level"))
            .changed();
        if changed {
            self.act(Action::SetWindowLevel {
                window: w,
                level: l,
            });
        }
        let mut alpha = view.overlay_alpha;
        if ui
            .add(egui::Slider::new(&mut alpha, 0.0..=1.0).text("overlay opacity"))
            .changed()
        {
            self.act(Action::SetOverlayAlpha { alpha });
        }
        let mut show = view.show_paint;
        if ui.checkbox(&mut show, "show paint").changed() {
            self.act(Action::ShowPaint { show });
        }
    }

    /// PRE or POST from the measured costs (gpu::path_choice), with the
    /// reason, and a button to switch when the view uses the other one.
    fn auto_path_hint(&mut self, ui: &mut egui::Ui) {
        use crate::gpu::path_choice::{choose_path, PathCosts, RenderPath};
        let generation = self
            .app
            .selected()
            .and_then(|m| m.model.as_ref())
            .map(|t| t.generation);
        if let Some(g) = generation {
            let now = Instant::now();
            match self.model_seen {
                Some((seen, at)) if seen != g => {
                    let dt = now.duration_since(at).as_secs_f64();
                    // Smoothed: single intervals jitter with the frame loop.
                    self.model_every_s =
                        Some(self.model_every_s.map_or(dt, |e| 0.7 * e + 0.3 * dt));
                    self.model_seen = Some((g, now));
                }
                None => self.model_seen = Some((g, now)),
                _ => {}
            }
        }
        let training = self.app.status().training.active;
        let (Some(classify_ms), Some(pre_frame_s)) = (self.classify3d_ms, self.frame3d_s[0]) else {
            ui.small("auto PRE/POST: measuring (a PRE frame is needed first)");
            return;
        };
        let (post_bank_bytes, gpu_budget_bytes) = self.view3d.post_memory();
        let choice = choose_path(&PathCosts {
            pre_classify_s: classify_ms / 1e3,
            pre_frame_s,
            post_frame_s: self.frame3d_s[1],
            weights_change_every_s: if training { self.model_every_s } else { None },
            frame_every_s: None,
            post_extra_bytes: post_bank_bytes,
            gpu_budget_bytes: (gpu_budget_bytes > 0).then_some(gpu_budget_bytes),
        });
        let mode = match choice.path {
            RenderPath::Pre => RenderMode::Pre,
            RenderPath::Post => RenderMode::Post,
        };
        ui.horizontal_wrapped(|ui| {
            ui.small(format!("auto: {mode:?} — {}", choice.reason));
            if self.app.view().render_mode != mode && ui.small_button("use").clicked() {
                self.act(Action::SetRenderMode { mode });
            }
        });
    }

    fn render_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("3-D view");
        let view = self.app.view().clone();
        ui.horizontal(|ui| {
            for (m, label) in [(RenderMode::Pre, "PRE"), (RenderMode::Post, "POST")] {
                if ui
                    .selectable_label(view.render_mode == m, label)
                    .on_hover_text(match m {
                        RenderMode::Pre => {
                            "classify the volume once (compute pass), ray cast the certainty"
                        }
                        RenderMode::Post => "classify at every ray sample",
                    })
                    .clicked()
                {
                    self.act(Action::SetRenderMode { mode: m });
                }
            }
            let mut compare = view.compare;
            if ui.checkbox(&mut compare, "compare").changed() {
                self.act(Action::SetCompare { compare });
            }
        });
        let mut show = view.slices_in_3d;
        if ui
            .checkbox(&mut show, "slicer planes in 3-D")
            .on_hover_text(
                "the three slices, windowed like the slicers, drawn where they cut the volume",
            )
            .changed()
        {
            self.act(Action::SetSlicesIn3d { show });
        }
        self.auto_path_hint(ui);
        ui.label("Cutting planes:");
        for axis in Axis::ALL {
            let clip = view.clip[axis.index()];
            let mut next = clip;
            ui.horizontal(|ui| {
                ui.checkbox(&mut next.enabled, axis_name(axis));
                ui.add_enabled(
                    next.enabled,
                    egui::Slider::new(&mut next.position, 0.0..=1.0).show_value(false),
                );
                ui.add_enabled(
                    next.enabled,
                    egui::Checkbox::new(&mut next.keep_above, "above"),
                );
            });
            if next != clip {
                self.act(Action::SetClip { axis, clip: next });
            }
        }
        if let Some(note) = &self.view3d_note {
            ui.colored_label(Color32::from_rgb(255, 170, 90), note);
        }
    }

    fn central(&mut self, ctx: &egui::Context, ui: &mut egui::Ui) {
        let show_bar = self.app.view().modes.iter().any(|m| *m != ViewMode::Data);
        let full = ui.available_rect_before_wrap();
        let bar_h = if show_bar { 34.0 } else { 0.0 };
        let grid = Rect::from_min_max(full.min, Pos2::new(full.max.x, full.max.y - bar_h));
        let gap = 4.0;
        let cw = (grid.width() - gap) / 2.0;
        let ch = (grid.height() - gap) / 2.0;
        let cell = |i: usize| {
            let (cx, cy) = ((i % 2) as f32, (i / 2) as f32);
            Rect::from_min_size(
                Pos2::new(grid.min.x + cx * (cw + gap), grid.min.y + cy * (ch + gap)),
                Vec2::new(cw, ch),
            )
        };
        for (i, axis) in Axis::ALL.into_iter().enumerate() {
            let rect = cell(i);
            ui.scope_builder(egui::UiBuilder::new().max_rect(rect), |ui| {
                self.slicer(ctx, ui, axis)
            });
        }
        let rect = cell(3);
        ui.scope_builder(egui::UiBuilder::new().max_rect(rect), |ui| {
            self.view_3d(ctx, ui)
        });
        if show_bar {
            let bar_rect = Rect::from_min_max(
                Pos2::new(full.min.x + full.width() * 0.25, grid.max.y + 4.0),
                Pos2::new(full.min.x + full.width() * 0.75, grid.max.y + 16.0),
            );
            self.colour_bar(ctx, ui, bar_rect);
        } else {
            self.colour_bar_px = None;
        }
        ui.allocate_rect(full, Sense::hover());
    }

    fn colour_bar(&mut self, ctx: &egui::Context, ui: &mut egui::Ui, rect: Rect) {
        let bar = colour_bar(256, 1, false);
        let tex = self.bar.get_or_insert_with(|| {
            let img = egui::ColorImage::from_rgba_unmultiplied(
                [bar.image.width, bar.image.height],
                &bar.image.rgba,
            );
            ctx.load_texture("colour bar", img, egui::TextureOptions::LINEAR)
        });
        let painter = ui.painter();
        painter.image(
            tex.id(),
            rect,
            Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0)),
            Color32::WHITE,
        );
        painter.rect_stroke(
            rect,
            0.0,
            UiStroke::new(1.0, Color32::GRAY),
            egui::StrokeKind::Outside,
        );
        let font = egui::FontId::proportional(11.0);
        let length = (bar.image.width - 1) as f32;
        for tick in &bar.ticks {
            let x = rect.min.x + tick.pos_px / length * rect.width();
            painter.line_segment(
                [Pos2::new(x, rect.max.y), Pos2::new(x, rect.max.y + 3.0)],
                UiStroke::new(1.0, Color32::GRAY),
            );
            painter.text(
                Pos2::new(x, rect.max.y + 3.0),
                egui::Align2::CENTER_TOP,
                &tick.label,
                font.clone(),
                ui.visuals().text_color(),
            );
        }
        painter.text(
            Pos2::new(rect.min.x - 8.0, rect.center().y),
            egui::Align2::RIGHT_CENTER,
            "certainty",
            font,
            ui.visuals().text_color(),
        );
        let ppp = self.pixels_per_point;
        self.colour_bar_px = Some([
            rect.min.x * ppp,
            rect.min.y * ppp,
            rect.max.x * ppp,
            rect.max.y * ppp,
        ]);
    }

    fn slice_signature(&self, axis: Axis) -> u64 {
        let view = self.app.view();
        let a = axis.index();
        let classified = self
            .app
            .classified_slice(axis)
            .map(|c| (c.generation, c.slice));
        let materials: Vec<_> = self
            .app
            .materials()
            .iter()
            .map(|m| (m.id, m.visible, m.colour.map(f32::to_bits)))
            .collect();
        hash_of((
            view.slices[a],
            format!("{:?}", view.modes[a]),
            view.window_level.window.to_bits(),
            view.window_level.level.to_bits(),
            view.overlay_alpha.to_bits(),
            view.show_paint,
            view.selected,
            self.app.paint_generation(),
            classified,
            materials,
        ))
    }

    fn slicer(&mut self, ctx: &egui::Context, ui: &mut egui::Ui, axis: Axis) {
        let a = axis.index();
        let dims = self.app.volume().dims();
        let spacing = self.app.volume().spacing_mm();
        let (au, av) = axis.in_plane();
        let (w, h) = (dims[au], dims[av]);
        // Header: name, slice slider, mode.
        let mut slice = self.app.view().slices[a];
        ui.horizontal(|ui| {
            ui.colored_label(
                AXIS_COLOURS[a],
                egui::RichText::new(axis_name(axis)).strong(),
            );
            let r = ui.add(egui::Slider::new(&mut slice, 0..=dims[a] - 1).integer());
            if r.changed() {
                self.act(Action::SetSlice {
                    axis,
                    slice,
                    over_ms: 0,
                });
            }
            let mode = self.app.view().modes[a];
            egui::ComboBox::from_id_salt(("mode", a))
                .selected_text(format!("{mode:?}").to_lowercase())
                .show_ui(ui, |ui| {
                    for m in [
                        ViewMode::Data,
                        ViewMode::Classification,
                        ViewMode::Overlay,
                        ViewMode::Uncertainty,
                    ] {
                        if ui
                            .selectable_label(mode == m, format!("{m:?}").to_lowercase())
                            .clicked()
                        {
                            self.act(Action::SetViewMode {
                                axis: Some(axis),
                                mode: m,
                            });
                        }
                    }
                });
        });
        // Texture, re-uploaded only when what it shows changed.
        let signature = self.slice_signature(axis);
        if self.slices[a].signature != signature || self.slices[a].texture.is_none() {
            let rebuild_start = Instant::now();
            let img = self.app.slice_image(axis);
            let color =
                egui::ColorImage::from_rgba_unmultiplied([img.width, img.height], &img.rgba);
            match &mut self.slices[a].texture {
                // Same size: rewrite in place (no new image or descriptor).
                Some(t) if t.size() == [img.width, img.height] => {
                    t.set_partial([0, 0], color, egui::TextureOptions::NEAREST)
                }
                Some(t) => t.set(color, egui::TextureOptions::NEAREST),
                None => {
                    self.slices[a].texture = Some(ctx.load_texture(
                        format!("slice {}", axis_name(axis)),
                        color,
                        egui::TextureOptions::NEAREST,
                    ))
                }
            }
            self.slices[a].signature = signature;
            self.slice_rebuilds += 1;
            self.slice_rebuild_ms += rebuild_start.elapsed().as_secs_f64() * 1e3;
            if let Some(p) = self.pending_latency.as_mut() {
                if p.latency.to_slice_ms.is_none() {
                    p.latency.to_slice_ms = Some(p.released.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
        let area = ui.available_rect_before_wrap();
        let response = ui.allocate_rect(area, Sense::click_and_drag());
        // Physical aspect: the slice's extent in mm, fitted, then zoom/pan.
        let view = self.app.view().slicers[a];
        let (wmm, hmm) = (w as f32 * spacing[au], h as f32 * spacing[av]);
        let fit = (area.width() / wmm).min(area.height() / hmm);
        let scale_mm = fit * view.zoom; // points per mm
        let size = Vec2::new(wmm * scale_mm, hmm * scale_mm);
        let px = Vec2::new(size.x / w as f32, size.y / h as f32); // points per slice pixel
        let centre = area.center() + Vec2::new(view.pan[0] * px.x, view.pan[1] * px.y);
        let image_rect = Rect::from_center_size(centre, size);
        // X and Y slices have z as their v axis: drawn upwards (head up).
        let flip = axis != Axis::Z;
        let to_screen = |u: f32, v: f32| {
            let y = (v + 0.5) * px.y;
            Pos2::new(
                image_rect.min.x + (u + 0.5) * px.x,
                if flip {
                    image_rect.max.y - y
                } else {
                    image_rect.min.y + y
                },
            )
        };
        let to_slice = |p: Pos2| {
            let y = if flip {
                image_rect.max.y - p.y
            } else {
                p.y - image_rect.min.y
            };
            [(p.x - image_rect.min.x) / px.x - 0.5, y / px.y - 0.5]
        };
        let uv = if flip {
            Rect::from_min_max(Pos2::new(0.0, 1.0), Pos2::new(1.0, 0.0))
        } else {
            Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0))
        };
        let painter = ui.painter_at(area);
        // Only around the (opaque) slice: on lavapipe every covered pixel
        // is shaded, so a fill under the image costs frame time for nothing.
        fill_around(&painter, area, image_rect, Color32::from_gray(12));
        if let Some(t) = &self.slices[a].texture {
            painter.image(t.id(), image_rect, uv, Color32::WHITE);
        }
        // Crosshair: where the other two slices cut this one.
        let slices = self.app.view().slices;
        let cu = to_screen(slices[au] as f32, 0.0).x;
        let cv = to_screen(0.0, slices[av] as f32).y;
        painter.line_segment(
            [
                Pos2::new(cu, image_rect.min.y),
                Pos2::new(cu, image_rect.max.y),
            ],
            UiStroke::new(1.0, AXIS_COLOURS[au].gamma_multiply(0.7)),
        );
        painter.line_segment(
            [
                Pos2::new(image_rect.min.x, cv),
                Pos2::new(image_rect.max.x, cv),
            ],
            UiStroke::new(1.0, AXIS_COLOURS[av].gamma_multiply(0.7)),
        );
        // "Paint here next": the least certain region.
        if let Some(cue) = self.app.paint_here_next(axis) {
            let r = Rect::from_two_pos(
                to_screen(cue.u0 as f32 - 0.5, cue.v0 as f32 - 0.5),
                to_screen(
                    (cue.u0 + cue.width) as f32 - 0.5,
                    (cue.v0 + cue.height) as f32 - 0.5,
                ),
            );
            painter.rect_stroke(
                r,
                2.0,
                UiStroke::new(2.0, CUE_COLOUR),
                egui::StrokeKind::Middle,
            );
            painter.text(
                r.left_top() + Vec2::new(2.0, -2.0),
                egui::Align2::LEFT_BOTTOM,
                "paint here next",
                egui::FontId::proportional(11.0),
                CUE_COLOUR,
            );
        }
        // Brush outline and the stroke being dragged.
        let brush = self.app.view().brush;
        let radius_pts = brush.radius_mm * scale_mm;
        let tool_colour = match brush.tool {
            Tool::In => Color32::from_rgb(255, 220, 0),
            Tool::Out => Color32::from_rgb(0, 210, 110),
            Tool::Erase => Color32::WHITE,
        };
        if let Some(stroke) = self.stroke.as_ref().filter(|s| s.axis == axis) {
            let pts: Vec<Pos2> = stroke
                .points
                .iter()
                .map(|p| to_screen(p[0], p[1]))
                .collect();
            painter.add(egui::Shape::line(
                pts.clone(),
                UiStroke::new((2.0 * radius_pts).max(1.0), tool_colour.gamma_multiply(0.5)),
            ));
            if pts.len() == 1 {
                painter.circle_filled(pts[0], radius_pts, tool_colour.gamma_multiply(0.5));
            }
        }
        if let Some(pos) = response.hover_pos() {
            painter.circle_stroke(pos, radius_pts.max(1.0), UiStroke::new(1.0, tool_colour));
        }

        // Input: left drag paints, right/middle drag pans, wheel moves the
        // slice, Ctrl+wheel zooms; arrow keys / Page keys move the slice.
        let slice_now = slices[a];
        if response.drag_started_by(egui::PointerButton::Primary) {
            if let Some(pos) = response.interact_pointer_pos() {
                self.stroke = Some(ActiveStroke {
                    axis,
                    slice: slice_now,
                    points: vec![to_slice(pos)],
                });
            }
        } else if response.dragged_by(egui::PointerButton::Primary) {
            if let (Some(pos), Some(stroke)) =
                (response.interact_pointer_pos(), self.stroke.as_mut())
            {
                let p = to_slice(pos);
                if stroke
                    .points
                    .last()
                    .is_none_or(|q| (q[0] - p[0]).hypot(q[1] - p[1]) >= 0.5)
                {
                    stroke.points.push(p);
                }
            }
        }
        if response.drag_stopped_by(egui::PointerButton::Primary) {
            if let Some(stroke) = self.stroke.take().filter(|s| s.axis == axis) {
                self.act(Action::Paint {
                    axis,
                    slice: Some(stroke.slice),
                    points: stroke.points,
                    coords: Default::default(),
                    tool: None,
                    radius_mm: None,
                });
            }
        }
        if response.clicked() {
            if let Some(pos) = response.interact_pointer_pos() {
                self.act(Action::Paint {
                    axis,
                    slice: Some(slice_now),
                    points: vec![to_slice(pos)],
                    coords: Default::default(),
                    tool: None,
                    radius_mm: None,
                });
            }
        }
        if response.dragged_by(egui::PointerButton::Secondary)
            || response.dragged_by(egui::PointerButton::Middle)
        {
            // Pan is in screen-aligned slice pixels (the display offset).
            let d = response.drag_delta();
            self.act(Action::PanSlicer {
                axis,
                dx: d.x / px.x,
                dy: d.y / px.y,
            });
        }
        if response.hovered() {
            let (scroll, zoom_key, keys) = ui.input(|i| {
                let up = i.key_pressed(egui::Key::ArrowUp) || i.key_pressed(egui::Key::PageUp);
                let down =
                    i.key_pressed(egui::Key::ArrowDown) || i.key_pressed(egui::Key::PageDown);
                (
                    wheel_notches(i),
                    i.modifiers.command,
                    i64::from(up) - i64::from(down),
                )
            });
            if scroll != 0.0 {
                if zoom_key {
                    self.act(Action::ZoomSlicer {
                        axis,
                        factor: if scroll > 0.0 { 1.15 } else { 1.0 / 1.15 },
                    });
                } else {
                    self.act(Action::MoveSlice {
                        axis,
                        delta: if scroll > 0.0 { 1 } else { -1 },
                    });
                }
            }
            if keys != 0 {
                self.act(Action::MoveSlice { axis, delta: keys });
            }
            if let Some(pos) = response.hover_pos() {
                let [u, v] = to_slice(pos);
                let (ui_, vi) = (u.round(), v.round());
                if ui_ >= 0.0 && vi >= 0.0 && (ui_ as usize) < w && (vi as usize) < h {
                    let c = self
                        .app
                        .classified_slice(axis)
                        .and_then(|c| c.certainty.get(vi as usize * w + ui_ as usize).copied());
                    let text = match c {
                        Some(c) => format!("({ui_:.0}, {vi:.0})  certainty {c:.2}"),
                        None => format!("({ui_:.0}, {vi:.0})"),
                    };
                    painter.text(
                        area.left_bottom() + Vec2::new(4.0, -4.0),
                        egui::Align2::LEFT_BOTTOM,
                        text,
                        egui::FontId::monospace(11.0),
                        Color32::LIGHT_GRAY,
                    );
                }
            }
        }
    }

    fn render_request(&self, width: u32, height: u32) -> Request {
        let view = self.app.view();
        let vol = self.app.volume();
        let dims = vol.dims();
        let spacing = vol.spacing_mm();
        let planes = Axis::ALL
            .into_iter()
            .filter_map(|axis| {
                let clip: AxisClip = view.clip[axis.index()];
                clip.enabled.then(|| {
                    let a = axis.index();
                    CuttingPlane::axis(
                        a,
                        clip.position * dims[a] as f32 * spacing[a],
                        clip.keep_above,
                    )
                })
            })
            .collect();
        let materials = self
            .app
            .materials()
            .iter()
            .filter(|m| m.visible)
            .filter_map(|m| {
                let model = m.model.as_ref()?;
                Some(MaterialView {
                    key: m.id.0,
                    material: GpuMaterial::new(m.colour),
                    classifier: Arc::clone(&model.classifier),
                    spec: Arc::clone(&model.spec),
                    model_generation: model.generation,
                })
            })
            .take(crate::gpu::raycast::MAX_MATERIALS)
            .collect();
        Request {
            settings: RenderSettings {
                width,
                height,
                camera: view.camera.into(),
                planes,
                slices: slicer_planes(view, spacing),
                ..RenderSettings::default()
            },
            mode: view.render_mode,
            compare: view.compare,
            materials,
            level: LEVELS[0],
        }
    }

    fn receive_3d(&mut self, ctx: &egui::Context) {
        let Some(result) = self.view3d.take_result() else {
            return;
        };
        self.view3d_note = result.error.clone();
        self.gpu_bytes = self.view3d.gpu_info().1;
        if result.frames.is_empty() {
            return;
        }
        self.render_ms = Some(result.total_ms);
        if result.classify_ms.is_some() {
            self.classify3d_ms = result.classify_ms;
        }
        // The frames' time without the PRE pass: what the level changes.
        self.progressive.record(
            result.level,
            result.total_ms - result.classify_ms.unwrap_or(0.0),
        );
        self.level3d = result.level;
        *self.levels_used.entry(result.level.label()).or_default() += 1;
        if let Some(s) = &mut self.drag_stats {
            if s.refine_ms.is_none() && result.level.index == 0 && result.requested_at >= s.ended {
                s.refine_ms = Some(s.ended.elapsed().as_secs_f64() * 1e3);
            }
        }
        // The cost of the selected material's inputs, shown next to the
        // input checkboxes: whole-volume classify ms and 3-D frame rate.
        let render_ms = result.total_ms - result.classify_ms.unwrap_or(0.0);
        if let (Some(classify_ms), Some(m)) = (self.classify3d_ms, self.app.selected()) {
            if let Some(model) = &m.model {
                let cost = InputCost {
                    inputs: m.inputs,
                    label: inputs_label(m.inputs, &model.spec),
                    classify_ms,
                    render_fps: (render_ms > 0.0).then(|| 1e3 / render_ms),
                };
                self.app.record_input_cost(cost);
            }
        }
        self.frames_3d += 1;
        let mut textures = Vec::new();
        for (mode, frame) in &result.frames {
            self.frame3d_s[usize::from(*mode == RenderMode::Post)] = Some(frame.wall_s);
        }
        for (i, (mode, mut frame)) in result.frames.into_iter().enumerate() {
            // Premultiplied over the background: c + (1 − a)·bg, opaque.
            let bg = u16::from(VIEW3D_BACKGROUND);
            for p in frame.rgba.chunks_exact_mut(4) {
                let under = (u16::from(255 - p[3]) * bg + 127) / 255;
                for c in &mut p[..3] {
                    *c = (u16::from(*c) + under).min(255) as u8;
                }
                p[3] = 255;
            }
            let image = egui::ColorImage::from_rgba_premultiplied(
                [frame.width as usize, frame.height as usize],
                &frame.rgba,
            );
            let tex = match self.textures3d.get_mut(i) {
                Some((_, t)) if t.size() == [frame.width as usize, frame.height as usize] => {
                    t.set_partial([0, 0], image, egui::TextureOptions::LINEAR);
                    t.clone()
                }
                _ => ctx.load_texture(format!("3-D view {i}"), image, egui::TextureOptions::LINEAR),
            };
            textures.push((mode, tex));
        }
        self.textures3d = textures;
        if let Some(p) = self.pending_latency.as_mut() {
            if p.latency.to_3d_ms.is_none()
                && p.trained_at.is_some_and(|t| result.requested_at >= t)
            {
                p.latency.to_3d_ms = Some(p.released.elapsed().as_secs_f64() * 1e3);
            }
        }
    }

    fn view_3d(&mut self, _ctx: &egui::Context, ui: &mut egui::Ui) {
        let view = self.app.view().clone();
        ui.horizontal(|ui| {
            ui.strong("3-D");
            ui.label(if view.compare {
                "PRE | POST".to_string()
            } else {
                format!("{:?}", view.render_mode).to_uppercase()
            });
            ui.small("drag: orbit · right-drag: pan · wheel: zoom");
        });
        let area = ui.available_rect_before_wrap();
        let response = ui.allocate_rect(area, Sense::click_and_drag());
        let painter = ui.painter_at(area);
        let panes = if view.compare { 2 } else { 1 };
        let pane_w = area.width() / panes as f32;
        let cap = if self.cpu_adapter {
            CPU_RENDER_SIDE
        } else {
            GPU_RENDER_SIDE
        };
        let ppp = self.pixels_per_point;
        let (mut w_px, mut h_px) = ((pane_w * ppp).max(8.0), (area.height() * ppp).max(8.0));
        let shrink = (cap as f32 / w_px.max(h_px)).min(1.0);
        w_px *= shrink;
        h_px *= shrink;
        let mut request = self.render_request(w_px as u32, h_px as u32);
        // Reduced while the view changes (budget 0: never), full when still.
        let level = if self.progressive.budget_ms > 0.0 {
            self.progressive.level(&request.signature(), Instant::now())
        } else {
            LEVELS[0]
        };
        request.settings = level.apply(&request.settings);
        request.level = level;
        if self.progressive.refine_pending() {
            // Come back for the full-quality frame once the view is still.
            _ctx.request_repaint_after(crate::gpu::progressive::STILL_AFTER);
        }
        let nothing = request.materials.is_empty();
        self.view3d.request(request);
        let shown: Vec<(Rect, Rect)> = (0..panes.min(self.textures3d.len()))
            .map(|i| {
                let pane = Rect::from_min_size(
                    Pos2::new(area.min.x + i as f32 * pane_w, area.min.y),
                    Vec2::new(pane_w, area.height()),
                );
                let size = self.textures3d[i].1.size_vec2();
                let s = (pane.width() / size.x).min(pane.height() / size.y);
                (pane, Rect::from_center_size(pane.center(), size * s))
            })
            .collect();
        // The frames are opaque: the background only around them.
        let bg = Color32::from_gray(VIEW3D_BACKGROUND);
        match shown.as_slice() {
            [(_, r)] => fill_around(&painter, area, *r, bg),
            _ => {
                painter.rect_filled(area, 0.0, bg);
            }
        }
        for (&(pane, r), (mode, tex)) in shown.iter().zip(&self.textures3d) {
            painter.image(
                tex.id(),
                r,
                Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0)),
                Color32::WHITE,
            );
            painter.text(
                pane.left_top() + Vec2::new(4.0, 4.0),
                egui::Align2::LEFT_TOP,
                format!("{mode:?}").to_uppercase(),
                egui::FontId::proportional(12.0),
                Color32::LIGHT_GRAY,
            );
        }
        if nothing {
            painter.text(
                area.center(),
                egui::Align2::CENTER_CENTER,
                "paint 'in' and 'out' to train a classifier",
                egui::FontId::proportional(14.0),
                Color32::GRAY,
            );
        }
        if response.dragged_by(egui::PointerButton::Primary) {
            let d = response.drag_delta();
            self.act(Action::Orbit {
                d_azimuth_deg: -d.x * 0.5,
                d_elevation_deg: d.y * 0.5,
                over_ms: 0,
            });
        }
        if response.dragged_by(egui::PointerButton::Secondary)
            || response.dragged_by(egui::PointerButton::Middle)
        {
            let d = response.drag_delta();
            self.act(Action::PanCamera {
                dx: -d.x / area.height() * 2.0,
                dy: d.y / area.height() * 2.0,
            });
        }
        if response.hovered() {
            let scroll = ui.input(wheel_notches);
            if scroll != 0.0 {
                self.act(Action::Zoom {
                    factor: if scroll > 0.0 { 0.9 } else { 1.0 / 0.9 },
                });
            }
        }
    }

    fn dialogs(&mut self, ctx: &egui::Context) {
        if self.quit_prompt {
            egui::Window::new("Unsaved changes")
                .collapsible(false)
                .resizable(false)
                .anchor(egui::Align2::CENTER_CENTER, Vec2::ZERO)
                .show(ctx, |ui| {
                    let d = self.app.dirty();
                    ui.label(format!(
                        "Unsaved {}{}{}. Quit anyway? (An autosave stays until you quit.)",
                        if d.labels { "paint" } else { "" },
                        if d.labels && d.models { " and " } else { "" },
                        if d.models { "classifiers" } else { "" },
                    ));
                    ui.horizontal(|ui| {
                        if ui.button("Quit without saving").clicked() {
                            if let Err(e) = self.app.finish_autosave() {
                                tracing::warn!("autosave at quit: {e}");
                            }
                            self.app.discard_recovery();
                            self.quit_confirmed = true;
                        }
                        if ui.button("Cancel").clicked() {
                            self.quit_prompt = false;
                        }
                    });
                });
        }
        if !self.recovery.is_empty() {
            let mut restore = None;
            let mut dismiss = false;
            egui::Window::new("Recover unsaved work?")
                .collapsible(false)
                .anchor(egui::Align2::CENTER_CENTER, Vec2::ZERO)
                .show(ctx, |ui| {
                    ui.label("A previous session ended without saving:");
                    for (i, entry) in self.recovery.iter().enumerate() {
                        ui.horizontal(|ui| {
                            ui.label(format!(
                                "{} ({} material{})",
                                entry.volume.display_name(),
                                entry.materials.len(),
                                if entry.materials.len() == 1 { "" } else { "s" }
                            ));
                            if ui.button("Restore").clicked() {
                                restore = Some(i);
                            }
                        });
                    }
                    if ui.button("Discard").clicked() {
                        dismiss = true;
                    }
                });
            if let Some(i) = restore {
                let entry = self.recovery.remove(i);
                let options = self.app.options().clone();
                self.replacing = Some(Job::spawn("restoring the autosave", move |progress| {
                    progress.set_stage("reading the autosave and its volume", 0);
                    entry.restore(options)
                }));
                self.recovery.clear();
            }
            if dismiss {
                for entry in self.recovery.drain(..) {
                    entry.discard();
                }
            }
        }
    }
}

/// The slicer planes of the 3-D view: at the shown slices' voxel centres,
/// windowed like the 2-D slicers (off unless `slices_in_3d`).
fn slicer_planes(view: &ViewState, spacing_mm: [f32; 3]) -> SlicerPlanes {
    let wl = view.window_level;
    let half = 0.5 * wl.window.max(f32::MIN_POSITIVE);
    SlicerPlanes {
        position_mm: std::array::from_fn(|a| (view.slices[a] as f32 + 0.5) * spacing_mm[a]),
        enabled: [view.slices_in_3d; 3],
        opacity: 1.0,
        window: (wl.window.is_finite() && wl.level.is_finite())
            .then_some((wl.level - half, wl.level + half)),
    }
}

#[cfg(test)]
mod tests {
    use crate::app::{linear_to_srgb8, srgb8_to_linear};

    /// The 3-D slicer planes sit at the shown slices' voxel centres, take the
    /// slicers' window, and follow the view flag (set by its script action).
    #[test]
    fn slicer_planes_follow_the_view() {
        use crate::app::{Action, ViewState, WindowLevel};
        let mut view = ViewState {
            slices: [10, 20, 30],
            window_level: WindowLevel {
                window: 100.0,
                level: 50.0,
            },
            ..ViewState::default()
        };
        let off = super::slicer_planes(&view, [1.0, 2.0, 0.5]);
        assert!(!off.any());
        let action: Action =
            serde_json::from_str(r#"{"action": "set_slices_in3d", "show": true}"#).unwrap();
        assert!(matches!(action, Action::SetSlicesIn3d { show: true }));
        view.slices_in_3d = true;
        let on = super::slicer_planes(&view, [1.0, 2.0, 0.5]);
        assert_eq!(on.enabled, [true; 3]);
        assert_eq!(on.position_mm, [10.5, 41.0, 15.25]);
        assert_eq!(on.window, Some((0.0, 100.0)));
    }

    /// The picker (egui `color_edit_button_rgb`, linear in and out) and the
    /// paint overlay show a material's linear colour as the same sRGB bytes,
    /// and every 8-bit colour the picker can produce survives the trip
    /// linear → stored → shown unchanged.
    #[test]
    fn material_colour_round_trips_through_the_picker_space() {
        for byte in 0..=255u8 {
            let linear = srgb8_to_linear(byte);
            assert_eq!(linear_to_srgb8(linear), byte, "sRGB {byte}");
            let egui_linear = egui::Rgba::from_srgba_unmultiplied(byte, byte, byte, 255);
            assert!(
                (egui_linear.r() - linear).abs() < 1e-4,
                "sRGB {byte}: egui {} vs {linear}",
                egui_linear.r()
            );
            let shown = egui::Color32::from(egui::Rgba::from_rgb(linear, 0.0, 1.0));
            assert_eq!(
                shown.r(),
                byte,
                "egui shows linear {linear} as {}",
                shown.r()
            );
        }
        // Mid grey in linear light is sRGB 188, not 128.
        assert_eq!(linear_to_srgb8(0.5), 188);
        assert_eq!(linear_to_srgb8(f32::NAN), 0);
        assert!(!super::picker_changed_colour(true, [0.5; 3], [0.500_01; 3]));
        assert!(super::picker_changed_colour(
            true,
            [0.5; 3],
            [0.52, 0.5, 0.5]
        ));
        assert!(!super::picker_changed_colour(false, [0.5; 3], [0.9; 3]));
    }
}

/// A script's `orbit` with `over_ms`: applied in pieces, frame by frame.
#[derive(Debug, Clone)]
struct ScriptedDrag {
    start: Instant,
    over: Duration,
    motion: Motion,
    frames_at_start: u64,
    slice_updates_at_start: u64,
}

/// What a scripted drag moves.
#[derive(Debug, Clone)]
enum Motion {
    Orbit {
        d_azimuth_deg: f32,
        d_elevation_deg: f32,
        /// Degrees applied so far (azimuth, elevation).
        applied: [f32; 2],
    },
    Slice {
        axis: Axis,
        from: usize,
        to: usize,
    },
}

impl Motion {
    fn kind(&self) -> &'static str {
        match self {
            Motion::Orbit { .. } => "orbit",
            Motion::Slice { .. } => "slice_sweep",
        }
    }
}

/// What a scripted drag measured.
#[derive(Debug, Clone)]
struct DragStats {
    kind: &'static str,
    /// 3-D frames delivered during the drag, and its length.
    frames: u64,
    /// Slice images rebuilt during the drag (any of the three).
    slice_updates: u64,
    seconds: f64,
    ended: Instant,
    /// From the end of the drag to the first full-quality frame requested
    /// after it.
    refine_ms: Option<f64>,
}
