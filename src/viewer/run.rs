//! The event loop: window, GPU context, presenter, egui, and the frame.

use std::sync::Arc;
use std::time::{Duration, Instant};

use raw_window_handle::{HasDisplayHandle, HasWindowHandle};
use winit::application::ApplicationHandler;
use winit::dpi::LogicalSize;
use winit::event::WindowEvent;
use winit::event_loop::{ActiveEventLoop, ControlFlow, EventLoop};
use winit::window::{Window, WindowId};

use super::present::{DrawStats, Drawn, Presenter};
use super::ui::{FrameInfo, Loading, ViewerUi};
use super::{display_available, ViewerError, ViewerOptions};
use crate::gpu::{GpuContext, GpuOptions};

/// What a viewer run did (for `--report` and tests).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ViewerOutcome {
    pub adapter: String,
    pub frames: u64,
    pub script_steps: usize,
    pub screenshot: Option<std::path::PathBuf>,
    pub validation_enabled: bool,
    pub validation_count: usize,
    pub validation_messages: Vec<String>,
    /// Each swapchain extent the window presented with, in order (a
    /// resize adds one).
    pub swapchain_extents: Vec<[u32; 2]>,
    /// UI frame time over the run after the first `WARMUP_FRAMES`
    /// (window creation, first uploads), in milliseconds.
    /// Frame times (start to start) while the script runs (or, without a
    /// script, the whole session), after the first few frames.
    pub frame_ms_mean: f64,
    pub frame_ms_p95: f64,
    pub frame_ms_max: f64,
    /// Mean time per frame of each part of the frame (same frames as
    /// `frame_ms_mean`): where the UI thread's time goes.
    pub frame_parts_ms: FrameParts,
    /// Facts the UI reports about its state at exit (see ViewerUi::report).
    pub ui: serde_json::Value,
}

/// One frame's parts on the UI thread, in milliseconds (means in the
/// report). What the frame time leaves over is the event loop and the
/// wait for the next redraw.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct FrameParts {
    /// The app step and the egui layout (`ViewerUi::show`, slice images).
    pub ui_ms: f64,
    pub tessellate_ms: f64,
    /// Texture uploads, their number and KiB per frame.
    pub upload_ms: f64,
    pub uploads: f64,
    pub upload_kib: f64,
    /// Frame-slot fence and swapchain acquire.
    pub wait_ms: f64,
    /// Draw recording, submit and present; of that, the present.
    pub submit_ms: f64,
    pub present_ms: f64,
}

impl FrameParts {
    fn of(ui_ms: f64, tessellate_ms: f64, draw: DrawStats) -> FrameParts {
        FrameParts {
            ui_ms,
            tessellate_ms,
            upload_ms: draw.upload_ms,
            uploads: draw.uploads as f64,
            upload_kib: draw.upload_bytes as f64 / 1024.0,
            wait_ms: draw.wait_ms,
            submit_ms: draw.submit_ms,
            present_ms: draw.present_ms,
        }
    }

    /// `self + other * scale`, field by field (sums and means).
    fn add_scaled(self, other: FrameParts, scale: f64) -> FrameParts {
        FrameParts {
            ui_ms: self.ui_ms + other.ui_ms * scale,
            tessellate_ms: self.tessellate_ms + other.tessellate_ms * scale,
            upload_ms: self.upload_ms + other.upload_ms * scale,
            uploads: self.uploads + other.uploads * scale,
            upload_kib: self.upload_kib + other.upload_kib * scale,
            wait_ms: self.wait_ms + other.wait_ms * scale,
            submit_ms: self.submit_ms + other.submit_ms * scale,
            present_ms: self.present_ms + other.present_ms * scale,
        }
    }
}

/// Frames drawn after the script ends before the screenshot, so that the
/// last action's results (textures, layout) have settled.
const SETTLE_FRAMES: u32 = 3;
/// Frames left out of the frame-time statistics.
pub const WARMUP_FRAMES: usize = 5;
/// Shortest frame interval while frames come only for background work
/// (training, 3-D renders, a script): 30 Hz shows training live, and the
/// time left between frames goes to the workers instead of redrawing an
/// unchanged window. Input still redraws at once.
const BUSY_FRAME_INTERVAL: Duration = Duration::from_millis(33);
/// Longest wait for the 3-D view before the screenshot is taken anyway.
const SETTLE_TIMEOUT: Duration = Duration::from_secs(120);

struct Gpu {
    // Field order matters: the presenter (surface, swapchain) goes before
    // the context it was made from.
    presenter: Presenter,
    ctx: Arc<GpuContext>,
}

struct App {
    options: ViewerOptions,
    // Drop order: ui (its GPU worker), gpu, then the window the surface
    // belongs to.
    ui: Option<ViewerUi>,
    /// The session being read until `ui` exists.
    loading: Option<Loading>,
    egui_state: Option<egui_winit::State>,
    gpu: Option<Gpu>,
    window: Option<Arc<Window>>,
    egui_ctx: egui::Context,
    error: Option<ViewerError>,
    outcome: ViewerOutcome,
    settle: u32,
    script_done_at: Option<Instant>,
    frame_times_ms: Vec<f64>,
    /// Sum of the frame parts after the warm-up, and frames drawn so far.
    frame_parts_sum: FrameParts,
    frame_parts_frames: usize,
    last_frame: Option<Instant>,
    /// When the next frame is due without new input (busy: the frame cap;
    /// idle: the 10 Hz poll of the workers); about_to_wait asks for it.
    next_frame_at: Option<Instant>,
    /// egui's panel colour per theme (dark, light): the frame is cleared to
    /// it and the panels draw no fill of their own (see `start`).
    panel_fill: [egui::Color32; 2],
}

/// Opens the window and runs until it is closed, the script finished (with
/// `--screenshot`), or an error occurs.
pub fn run(options: ViewerOptions) -> Result<ViewerOutcome, ViewerError> {
    if !display_available() {
        return Err(ViewerError::NoDisplay);
    }
    let event_loop = EventLoop::new().map_err(|e| ViewerError::Window(e.to_string()))?;
    let mut app = App {
        options,
        ui: None,
        loading: None,
        egui_state: None,
        gpu: None,
        window: None,
        egui_ctx: egui::Context::default(),
        error: None,
        outcome: ViewerOutcome::default(),
        settle: 0,
        script_done_at: None,
        frame_times_ms: Vec::new(),
        frame_parts_sum: FrameParts::default(),
        frame_parts_frames: 0,
        last_frame: None,
        next_frame_at: None,
        panel_fill: [egui::Color32::from_gray(27); 2],
    };
    event_loop
        .run_app(&mut app)
        .map_err(|e| ViewerError::Window(e.to_string()))?;
    app.finish()
}

impl App {
    fn start(&mut self, event_loop: &ActiveEventLoop) -> Result<(), ViewerError> {
        let [w, h] = self.options.window_size;
        let attributes = Window::default_attributes()
            .with_title("volpaint")
            .with_inner_size(LogicalSize::new(f64::from(w), f64::from(h)));
        let window = Arc::new(
            event_loop
                .create_window(attributes)
                .map_err(|e| ViewerError::Window(e.to_string()))?,
        );
        let display = window
            .display_handle()
            .map_err(|e| ViewerError::Window(e.to_string()))?
            .as_raw();
        let window_handle = window
            .window_handle()
            .map_err(|e| ViewerError::Window(e.to_string()))?
            .as_raw();
        let extensions = ash_window::enumerate_required_extensions(display)
            .map_err(|e| ViewerError::Window(format!("no Vulkan surface support: {e}")))?;
        let ctx = GpuContext::new_with_presentation(
            &GpuOptions {
                validation: self.options.validation,
                adapter: None,
                ..Default::default()
            },
            extensions,
        )?;
        let size = window.inner_size();
        let presenter = Presenter::new(&ctx, display, window_handle, [size.width, size.height])?;
        self.outcome.adapter = ctx.adapter().name.clone();
        self.outcome.validation_enabled = ctx.validation_enabled();
        let egui_state = egui_winit::State::new(
            self.egui_ctx.clone(),
            egui::ViewportId::ROOT,
            &window,
            Some(window.scale_factor() as f32),
            None,
            None,
        );
        // The panels cover the whole window, so their fills equal a clear
        // of the frame to their colour; on lavapipe each filled pixel is
        // shaded (a texture fetch and a pow per pixel), the clear is not.
        self.panel_fill = [egui::Theme::Dark, egui::Theme::Light]
            .map(|t| self.egui_ctx.style_of(t).visuals.panel_fill);
        self.egui_ctx
            .all_styles_mut(|s| s.visuals.panel_fill = egui::Color32::TRANSPARENT);
        // The window shows the reading's progress; the UI starts after it.
        self.loading = Some(Loading::start(&self.options));
        self.egui_state = Some(egui_state);
        self.gpu = Some(Gpu { presenter, ctx });
        window.request_redraw();
        self.window = Some(window);
        Ok(())
    }

    /// Starts the UI once the session is read; a failed read stays on
    /// screen (a script fails at once).
    fn poll_loading(&mut self) -> Result<(), ViewerError> {
        let (Some(loading), Some(gpu)) = (self.loading.as_mut(), self.gpu.as_ref()) else {
            return Ok(());
        };
        match loading.poll() {
            None => Ok(()),
            Some(Ok((app, warnings))) => {
                self.ui = Some(ViewerUi::new(app, warnings, &self.options, &gpu.ctx)?);
                self.loading = None;
                Ok(())
            }
            Some(Err(e)) => {
                loading.failed(&e);
                let error = ViewerError::App(e.to_string());
                if self.options.script.is_some() {
                    return Err(error);
                }
                // Reported when the window closes.
                self.error.get_or_insert(error);
                Ok(())
            }
        }
    }

    fn frame(&mut self, event_loop: &ActiveEventLoop) -> Result<(), ViewerError> {
        self.poll_loading()?;
        if let (Some(loading), Some(window), Some(state), Some(gpu)) = (
            self.loading.as_mut(),
            self.window.as_ref(),
            self.egui_state.as_mut(),
            self.gpu.as_mut(),
        ) {
            let raw_input = state.take_egui_input(window);
            let output = self.egui_ctx.run_ui(raw_input, |root| loading.show(root));
            state.handle_platform_output(window, output.platform_output);
            let primitives = self
                .egui_ctx
                .tessellate(output.shapes, output.pixels_per_point);
            let size = window.inner_size();
            gpu.presenter.draw(
                [size.width, size.height],
                &output.textures_delta,
                &primitives,
                output.pixels_per_point,
                false,
            )?;
            // Progress: redraw at 20 Hz while reading; a failure waits for input.
            let wait = if loading.is_running() { 50 } else { 500 };
            event_loop.set_control_flow(ControlFlow::WaitUntil(
                Instant::now() + Duration::from_millis(wait),
            ));
            return Ok(());
        }
        let (Some(window), Some(state), Some(gpu), Some(ui)) = (
            self.window.as_ref(),
            self.egui_state.as_mut(),
            self.gpu.as_mut(),
            self.ui.as_mut(),
        ) else {
            return Ok(());
        };
        let now = Instant::now();
        // Frames after the script's last step only wait for the screenshot
        // (settling, the swapchain readback): not the UI's frame rate.
        let settling = self.options.script.is_some() && self.script_done_at.is_some();
        if let (Some(last), false) = (self.last_frame.replace(now), settling) {
            self.frame_times_ms
                .push(now.duration_since(last).as_secs_f64() * 1e3);
        }
        let script_done = ui.step_script()?;
        // The screenshot waits for the 3-D view to catch up (bounded).
        let settled = ui.settled()
            || self
                .script_done_at
                .is_some_and(|t| t.elapsed() > SETTLE_TIMEOUT);
        if script_done && self.script_done_at.is_none() {
            self.script_done_at = Some(now);
        }
        if !settled {
            self.settle = 0;
        }
        let want_screenshot =
            script_done && self.options.screenshot.is_some() && self.settle >= SETTLE_FRAMES;
        let raw_input = state.take_egui_input(window);
        if let Some([w, h]) = ui.take_resize_request() {
            let _ = window.request_inner_size(LogicalSize::new(f64::from(w), f64::from(h)));
        }
        let logical = window.inner_size().to_logical::<f64>(window.scale_factor());
        let info = FrameInfo {
            adapter: &gpu.ctx.adapter().name,
            frame_ms: self.frame_times_ms.last().copied(),
            window_logical: [logical.width.round() as u32, logical.height.round() as u32],
        };
        let ui_start = Instant::now();
        let output = self.egui_ctx.run_ui(raw_input, |root| ui.show(root, &info));
        let ui_ms = ui_start.elapsed().as_secs_f64() * 1e3;
        state.handle_platform_output(window, output.platform_output);
        let tessellate_start = Instant::now();
        let primitives = self
            .egui_ctx
            .tessellate(output.shapes, output.pixels_per_point);
        let tessellate_ms = tessellate_start.elapsed().as_secs_f64() * 1e3;
        let size = window.inner_size();
        gpu.presenter.set_clear_colour(
            self.panel_fill[usize::from(self.egui_ctx.theme() == egui::Theme::Light)],
        );
        let (drawn, shot) = gpu.presenter.draw(
            [size.width, size.height],
            &output.textures_delta,
            &primitives,
            output.pixels_per_point,
            want_screenshot,
        )?;
        if drawn == Drawn::Presented {
            self.outcome.frames += 1;
            if let Some(extent) = gpu.presenter.extent() {
                if self.outcome.swapchain_extents.last() != Some(&extent) {
                    self.outcome.swapchain_extents.push(extent);
                }
            }
        }
        // Frame i's time (frame_times_ms[i]) runs from its start to the
        // next frame's: the same frames are left out of both.
        if self.frame_parts_frames >= WARMUP_FRAMES {
            let parts = FrameParts::of(ui_ms, tessellate_ms, gpu.presenter.last_stats());
            self.frame_parts_sum = self.frame_parts_sum.add_scaled(parts, 1.0);
        }
        self.frame_parts_frames += 1;
        if let (Some(shot), Some(path)) = (shot, self.options.screenshot.as_ref()) {
            shot.save_png(path).map_err(|e| ViewerError::File {
                path: path.clone(),
                reason: e.to_string(),
            })?;
            self.outcome.screenshot = Some(path.clone());
            event_loop.exit();
        } else if script_done && self.options.screenshot.is_some() {
            // Only frames that were shown count towards settling.
            if drawn == Drawn::Presented {
                self.settle += 1;
            }
        }
        if ui.quit_confirmed() {
            event_loop.exit();
        }
        let busy = ui.busy() || !script_done;
        let repaint = output
            .viewport_output
            .get(&egui::ViewportId::ROOT)
            .map_or(Duration::ZERO, |v| v.repaint_delay);
        if drawn == Drawn::Skipped && size.width.min(size.height) == 0 {
            // Minimised: nothing to show; poll the workers at 10 Hz only.
            let at = Instant::now() + Duration::from_millis(100);
            self.next_frame_at = Some(at);
            event_loop.set_control_flow(ControlFlow::WaitUntil(at));
        } else if busy || repaint.is_zero() {
            let at = now + BUSY_FRAME_INTERVAL;
            self.next_frame_at = Some(at);
            event_loop.set_control_flow(ControlFlow::WaitUntil(at));
        } else {
            // Idle: wake for egui's next animation or at 10 Hz for the
            // trainer and the 3-D worker, whichever is sooner.
            let at = Instant::now() + repaint.min(Duration::from_millis(100));
            self.next_frame_at = Some(at);
            event_loop.set_control_flow(ControlFlow::WaitUntil(at));
        }
        Ok(())
    }

    fn fail(&mut self, event_loop: &ActiveEventLoop, error: ViewerError) {
        if self.error.is_none() {
            self.error = Some(error);
        }
        event_loop.exit();
    }

    fn finish(mut self) -> Result<ViewerOutcome, ViewerError> {
        let mut logs = Vec::new();
        if let Some(ui) = self.ui.as_mut() {
            self.outcome.script_steps = ui.script_steps_done();
            self.outcome.ui = ui.report();
            logs.extend(ui.validation_log());
        }
        // Tear down in order: UI (and its 3-D worker), presenter, context.
        self.ui = None;
        self.loading = None;
        self.egui_state = None;
        let ctx = self.gpu.take().map(|gpu| {
            let Gpu { presenter, ctx } = gpu;
            drop(presenter);
            ctx
        });
        logs.extend(ctx.as_ref().map(|c| Arc::clone(c.validation_log())));
        drop(ctx);
        // Both contexts are gone now: their destruction is validated too.
        for log in logs {
            self.outcome.validation_count += log.count();
            self.outcome.validation_messages.extend(log.messages());
        }
        self.window = None;
        let mut times: Vec<f64> = self
            .frame_times_ms
            .iter()
            .skip(WARMUP_FRAMES)
            .copied()
            .collect();
        let counted = self.frame_parts_frames.saturating_sub(WARMUP_FRAMES).max(1);
        self.outcome.frame_parts_ms =
            FrameParts::default().add_scaled(self.frame_parts_sum, 1.0 / counted as f64);
        if !times.is_empty() {
            let n = times.len() as f64;
            self.outcome.frame_ms_mean = times.iter().sum::<f64>() / n;
            times.sort_by(f64::total_cmp);
            self.outcome.frame_ms_p95 = times[((n * 0.95) as usize).min(times.len() - 1)];
            self.outcome.frame_ms_max = times[times.len() - 1];
        }
        match self.error.take() {
            Some(e) => Err(e),
            None => Ok(self.outcome),
        }
    }
}

impl ApplicationHandler for App {
    fn resumed(&mut self, event_loop: &ActiveEventLoop) {
        if self.window.is_some() {
            return;
        }
        if let Err(e) = self.start(event_loop) {
            self.fail(event_loop, e);
        }
    }

    fn window_event(&mut self, event_loop: &ActiveEventLoop, _id: WindowId, event: WindowEvent) {
        if let (Some(state), Some(window)) = (self.egui_state.as_mut(), self.window.as_ref()) {
            let response = state.on_window_event(window, &event);
            // egui asks for a repaint on every RedrawRequested; following
            // that would redraw flat out forever. frame() schedules the
            // next frame itself (frame cap, egui's repaint delay).
            if response.repaint && !matches!(event, WindowEvent::RedrawRequested) {
                window.request_redraw();
            }
        }
        match event {
            WindowEvent::CloseRequested => {
                let can_close = self.ui.as_mut().is_none_or(|ui| ui.request_quit());
                if can_close {
                    event_loop.exit();
                } else if let Some(window) = &self.window {
                    window.request_redraw();
                }
            }
            WindowEvent::Resized(_) | WindowEvent::ScaleFactorChanged { .. } => {
                if let Some(gpu) = self.gpu.as_mut() {
                    gpu.presenter.request_rebuild();
                }
                if let Some(window) = &self.window {
                    window.request_redraw();
                }
            }
            WindowEvent::DroppedFile(path) => {
                if let Some(ui) = self.ui.as_mut() {
                    ui.file_dropped(path);
                }
            }
            WindowEvent::RedrawRequested => {
                if let Err(e) = self.frame(event_loop) {
                    self.fail(event_loop, e);
                }
            }
            _ => {}
        }
    }

    fn about_to_wait(&mut self, _event_loop: &ActiveEventLoop) {
        if let (Some(loading), Some(window)) = (self.loading.as_ref(), self.window.as_ref()) {
            if loading.is_running() {
                window.request_redraw();
            }
        }
        if let (Some(ui), Some(window)) = (self.ui.as_ref(), self.window.as_ref()) {
            let size = window.inner_size();
            let now = Instant::now();
            // The frame scheduled by the last one (frame cap, 10 Hz poll),
            // or one for work that started since (never sooner than the
            // cap). Minimised windows are redrawn on the 10 Hz timer only.
            let scheduled = self.next_frame_at.is_some_and(|t| now >= t);
            let due = self
                .last_frame
                .is_none_or(|t| now.duration_since(t) >= BUSY_FRAME_INTERVAL);
            let minimised = size.width.min(size.height) == 0;
            if scheduled || (due && ui.needs_redraw() && !minimised) {
                self.next_frame_at = None;
                window.request_redraw();
            }
        }
    }
}
