//! The desktop viewer: one winit window, egui drawn by egui-ash-renderer into
//! our own Vulkan swapchain ([`present`]), the three slicers and panels
//! (`ui`) on top of the windowless application core ([`crate::app`]), and
//! the 3-D view rendered offscreen by [`crate::gpu::RayCaster`] on a worker
//! thread ([`view3d`]).
//!
//! `--script` replays the app core's [`crate::app::Action`]s in the real
//! window, one per frame, and `--screenshot` reads the last frame back from
//! the swapchain; tests drive the viewer under Xvfb that way.

pub mod present;
mod run;
mod ui;
pub mod view3d;

use std::path::PathBuf;

pub use present::{PresentError, Screenshot};
pub use run::{run, ViewerOutcome};

/// What to open and how.
#[derive(Clone, Debug, Default)]
pub struct ViewerOptions {
    /// A volume file; `None` opens the built-in phantom (`volpaint demo`).
    pub volume: Option<PathBuf>,
    pub labels: Option<PathBuf>,
    pub model: Option<PathBuf>,
    /// Phantom edge in voxels when no volume is given.
    pub phantom_size: usize,
    /// A JSON list of app actions to replay, one per frame.
    pub script: Option<PathBuf>,
    /// Write the final frame here (after the script) and exit.
    pub screenshot: Option<PathBuf>,
    /// Write a JSON report of the run here (validation count, frames, timings).
    pub report: Option<PathBuf>,
    /// Enable the Vulkan validation layer; messages are counted in the report.
    pub validation: bool,
    /// Window size in logical pixels.
    pub window_size: [u32; 2],
    /// With a script: train on the background thread as in interactive
    /// use (scripts' `wait` steps give it time) instead of only in `train`
    /// steps. For benchmarks; results then depend on timing.
    pub live_training: bool,
    /// 3-D frame budget while the view changes, ms (None: the default 66;
    /// 0: always full quality). See gpu::progressive.
    pub budget_ms: Option<f64>,
    /// Follow the model `volpaint serve-model` publishes at this URL
    /// (read-only: shown, updated when it changes, never trained here).
    pub follow: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum ViewerError {
    #[error("no display: DISPLAY is not set (this build opens X11 windows; on Wayland that needs XWayland). `volpaint view` needs a desktop session (or Xvfb: `Xvfb :99 & DISPLAY=:99 volpaint view ...`); `volpaint demo` runs headless without one")]
    NoDisplay,
    #[error("could not open a window: {0}")]
    Window(String),
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
    #[error(transparent)]
    Present(#[from] PresentError),
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
    #[error("{0}")]
    App(String),
}

/// Whether a window can be opened: this build talks X11 only (Wayland
/// desktops run it through XWayland, which sets DISPLAY), so a session with
/// only WAYLAND_DISPLAY counts as no display and `demo` runs headless.
pub fn display_available() -> bool {
    std::env::var_os("DISPLAY").is_some_and(|v| !v.is_empty())
}
