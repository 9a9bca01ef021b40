//! The viewer's application core, without a window: everything a user can
//! do in `volpaint view`, as plain data and functions that tests drive
//! directly. No winit, egui or Vulkan here; the viewer (`src/viewer`) draws
//! what this module computes and turns input events into [`Action`]s.
//!
//! # How a UI drives it
//! ```text
//! let mut app = AppState::open(path, AppOptions::default())?;   // or ::phantom, ::load_session
//! loop {                                           // one frame
//!     for event in input { app.apply(Action::...)?; }  // paint, undo, slices, materials, files
//!     app.poll_training();     // never blocks: picks up the trainer's newest snapshot and
//!                              // reclassifies the three shown slices (CPU, slice rows only)
//!     for axis in Axis::ALL { let img = app.slice_image(axis); /* upload, draw */ }
//!     let bar = colour_bar(256, 16, false);                    // draw bar.image and bar.ticks' text
//!     let cue = app.paint_here_next(axis);              // rectangle to outline, if any
//!     app.maybe_autosave(Instant::now())?;              // every minute by default
//!     status bar: app.status() (+ fps, adapter, GPU memory from the renderer)
//!     3-D view: app.model_file() / app.materials() / app.view().camera
//! }
//! on quit: if app.has_unsaved_changes() { prompt }, then app.discard_recovery()
//! ```
//! At start, [`Recovery::find`] lists autosaves a crashed session left
//! behind; [`RecoveryEntry::restore`] reopens one.
//!
//! Training runs on a worker thread ([`Trainer`]): the UI thread only sends
//! it the painted voxel indices after each edit (a short, uncontended lock)
//! and reads its published snapshot (an `Arc` swap), so painting never waits
//! on a training step. A second thread classifies the three shown slices
//! for each new snapshot or slice move; [`AppState::poll_training`] collects
//! them without waiting. Scripts and tests use [`AppOptions`] with
//! `background_training: false` and [`Action::Train`] (train for N ms
//! synchronously, slices classified in place), which is reproducible; with
//! background training, [`Action::Wait`] / [`AppState::settle`] wait for the
//! threads.
//!
//! Slice images follow [`crate::paint::Stroke`]'s in-slice coordinates: the
//! image column is `u`, the row is `v` (the two other grid axes in increasing
//! order; Z slice → (x, y)), row 0 first. The viewer may flip for display.

mod action;
mod follow;
mod image;
mod job;
pub mod priority;
mod script;
mod session;
mod slice;
mod state;
mod suggest;
mod trainer;

use std::path::PathBuf;

use thiserror::Error;

pub use action::{start_apply_model, Action, Coords, InputsArg, Outcome};
pub use follow::{Follow, FOLLOW_INTERVAL};
pub use image::{
    classification_image, colour_bar, colour_map, data_image, least_certain_region,
    linear_to_srgb8, overlay_image, paint_overlay, srgb8_to_linear, uncertainty_image, ColourBar,
    PaintPalette, SliceImage, SliceRect, Tick, CERTAINTY_HIGH_RGB, CERTAINTY_LOW_RGB,
    MIN_CUE_UNCERTAINTY, PAINT_IN_RGB, PAINT_OUT_RGB, UNCERTAIN_RGB,
};
pub use job::{start_apply_full_resolution, Job, JobProgress, ProgressSnapshot};
pub use script::{HostStep, Played, Script, ScriptError, ScriptRunner};
pub use session::{
    default_recovery_dir, EmbeddedModel, MaterialRecord, Recovery, RecoveryEntry, SessionFile,
    SESSION_FORMAT, SESSION_VERSION,
};
pub use slice::{classify_slice, slice_dims, slice_voxel_index, ClassifiedSlice};
pub use state::{
    AppOptions, AppState, AxisClip, Brush, CameraState, Dirty, InputCost, Learner, Material,
    MaterialId, RenderMode, SlicerView, StatusInfo, Tool, TrainedModel, ViewMode, ViewState,
    VolumeSource, WindowLevel,
};
pub use suggest::{InputSuggestion, SuggestionState};
pub use trainer::{Snapshot, TrainJob, TrainStats, Trainer, TrainerConfig};

/// Everything that can go wrong in an [`Action`] or a file operation of
/// the application. Each message is meant for the status line as it is.
#[derive(Debug, Error)]
pub enum AppError {
    #[error(transparent)]
    Paint(#[from] crate::paint::PaintError),
    #[error(transparent)]
    Volume(#[from] crate::volume::VolumeError),
    #[error(transparent)]
    Model(#[from] crate::classify::model::ModelError),
    #[error(transparent)]
    Features(#[from] crate::features::FeatureError),
    #[error(transparent)]
    Mlp(#[from] crate::classify::mlp::MlpError),
    #[error(transparent)]
    Svm(#[from] crate::classify::svm::SvmError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a volpaint session file: {reason}")]
    Session { path: PathBuf, reason: String },
    #[error("there is no material {0}")]
    NoMaterial(u8),
    #[error("no material is selected: add one first")]
    NoSelection,
    #[error("all {0} material slots are in use")]
    TooManyMaterials(usize),
    #[error("no material has a trained classifier yet: paint 'in' and 'out' and let it train")]
    NothingTrained,
    #[error("materials {0} use different inputs; a model file holds one input set: save them one at a time")]
    MixedInputs(String),
    #[error("invalid value: {0}")]
    Invalid(String),
    #[error("cancelled")]
    Cancelled,
    #[error("{0}")]
    Job(String),
}

pub type Result<T, E = AppError> = std::result::Result<T, E>;
