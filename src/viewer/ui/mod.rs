//! The viewer's egui layout on top of the app core: three slicers and the
//! 3-D view in a 2×2 grid, tool/material/classifier/view panels on the
//! left, file row on top, status bar at the bottom. Every user operation
//! goes through [`AppState::apply`] as an [`Action`], the same path scripts
//! take.
//!
//! Files: this one holds the state and the frame's top level; `panels` (side
//! panels, file row, status bar, dialogs), `slicers`, `view3d_panel`,
//! `jobs` (background opens), `script_play` (a script's host steps) and
//! `report` (`--report`).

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

mod jobs;
mod panels;
mod report;
mod script_play;
mod slicers;
mod view3d_panel;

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
    /// Ray-casting pipelines the 3-D worker builds in the background.
    pipelines_building3d: usize,
    /// The untrained model [`Request::warm_only`] renders, by material,
    /// inputs and hidden units.
    post_stand_in: Option<((u8, crate::features::Inputs, usize), MaterialView)>,
    /// A script's continuous orbit in progress, and what the last one
    /// measured (report `view3d`).
    drag: Option<ScriptedDrag>,
    /// Every scripted drag so far, in order.
    drags: Vec<DragStats>,
    /// 3-D frames delivered per progressive level label.
    levels_used: std::collections::BTreeMap<String, u64>,
    pixels_per_point: f32,
    // Facts for the report.
    colour_bar_px: Option<[f32; 4]>,
    classified_hashes: Vec<u64>,
    latencies: Vec<StrokeLatency>,
    pending_latency: Option<PendingLatency>,
    frames_3d: u64,
    /// Of those, frames lacking a mode asked for ([`super::view3d::Rendered::partial`]).
    frames_3d_partial: u64,
    /// Whether the newest 3-D frame lacked one.
    last_partial_3d: bool,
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
            cpu_adapter: ctx.adapter().is_cpu(),
            progressive: LevelChooser::new(
                options
                    .budget_ms
                    .unwrap_or(crate::gpu::progressive::DEFAULT_BUDGET_MS),
            ),
            level3d: LEVELS[0],
            pipelines_building3d: 0,
            post_stand_in: None,
            drag: None,
            drags: Vec::new(),
            levels_used: std::collections::BTreeMap::new(),
            pixels_per_point: 1.0,
            colour_bar_px: None,
            classified_hashes: Vec::new(),
            latencies: Vec::new(),
            pending_latency: None,
            frames_3d: 0,
            frames_3d_partial: 0,
            last_partial_3d: false,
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

    fn reset_textures(&mut self) {
        for s in &mut self.slices {
            s.signature = 0;
        }
        self.view3d.invalidate();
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
    partial_at_start: u64,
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
    /// Of those, frames lacking a mode (a compare's POST while it builds).
    partial_frames: u64,
    /// Slice images rebuilt during the drag (any of the three).
    slice_updates: u64,
    seconds: f64,
    ended: Instant,
    /// From the end of the drag to the first full-quality frame requested
    /// after it.
    refine_ms: Option<f64>,
}

impl DragStats {
    fn fps(&self) -> f64 {
        self.frames as f64 / self.seconds.max(1e-9)
    }

    /// Frames with every mode asked for (a compare's both halves).
    fn complete_fps(&self) -> f64 {
        (self.frames - self.partial_frames) as f64 / self.seconds.max(1e-9)
    }

    /// Slice images per second during the drag (a slice sweep's own rate;
    /// the 3-D view follows only with slicers shown).
    fn slice_fps(&self) -> f64 {
        self.slice_updates as f64 / self.seconds.max(1e-9)
    }

    fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "kind": self.kind,
            "seconds": self.seconds,
            "frames": self.frames,
            "interactive_fps": self.fps(),
            "complete_fps": self.complete_fps(),
            "partial_frames": self.partial_frames,
            "slice_fps": self.slice_fps(),
            "refine_ms": self.refine_ms,
        })
    }
}
