//! The application state: volume, paint, materials, view settings, and the
//! bookkeeping that keeps the trainer and the classified slices current.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::image::{self, PaintPalette, SliceImage, SliceRect};
use super::slice::{
    classify_slice, classify_wanted, ClassifiedSlice, SliceRequest, SliceResult, SliceWorker,
};
use super::trainer::{TrainJob, TrainStats, Trainer, TrainerConfig};
use super::{AppError, Result};
use crate::classify::mlp::MlpParams;
use crate::classify::model::AnyClassifier;
use crate::classify::svm::{Gamma, SvmParams};
use crate::classify::train::{default_colour, LearnerChoice};
use crate::features::{BankSpec, FeatureSpec, Inputs};
use crate::paint::{material_label, Axis, LabelVolume, PaintSession, Stroke, LABEL_OUT};
use crate::volume::phantom::PhantomParams;
use crate::volume::Volume;

impl Axis {
    /// The three axes in index order.
    pub const ALL: [Axis; 3] = [Axis::X, Axis::Y, Axis::Z];
}

/// A material's number: 1 to 254, painted with label `id + 1`
/// ([`material_label`]); serialised as the bare number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct MaterialId(pub u8);

impl MaterialId {
    /// Largest material number (its label, 255, is the last u8).
    pub const MAX: u8 = 254;
    /// Its paint label in the label volume.
    pub fn label(self) -> u8 {
        material_label(self.0)
    }
}

/// The user-facing learner knobs; the rest of the hyper-parameters are the
/// crate defaults ([`MlpParams::default`], [`SvmParams::default`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Learner {
    Mlp {
        /// Hidden units (the paper: 8 for scalar data, 20 for colour).
        hidden: usize,
    },
    Svm {
        /// Box constraint C.
        c: f64,
        /// RBF width γ; `None` = scikit-learn's "scale".
        #[serde(default)]
        gamma: Option<f64>,
    },
}

impl Learner {
    /// The paper's default network size for the data kind.
    pub fn default_for(channels: usize) -> Learner {
        Learner::Mlp {
            hidden: if channels == 1 { 8 } else { 20 },
        }
    }

    /// The full learner configuration (and checks the knobs).
    pub fn choice(&self) -> Result<LearnerChoice> {
        Ok(match *self {
            Learner::Mlp { hidden } => {
                let p = MlpParams {
                    hidden,
                    ..MlpParams::default()
                };
                p.validate()?;
                LearnerChoice::Mlp(p)
            }
            Learner::Svm { c, gamma } => {
                let p = SvmParams {
                    c,
                    gamma: gamma.map_or(Gamma::Scale, Gamma::Value),
                    ..SvmParams::default()
                };
                p.validate()?;
                LearnerChoice::Svm(p)
            }
        })
    }
}

/// A material's newest trained classifier, as published by the trainer.
#[derive(Debug, Clone)]
pub struct TrainedModel {
    pub classifier: Arc<AnyClassifier>,
    /// The features it takes (normalisation of the volume it was trained on).
    pub spec: Arc<FeatureSpec>,
    /// Trainer generation that produced it (0 for a model loaded from a file).
    pub generation: u64,
    pub stats: TrainStats,
}

/// One material: what the user named and chose, and its classifier.
#[derive(Debug, Clone)]
pub struct Material {
    pub id: MaterialId,
    pub name: String,
    /// Linear RGB in [0, 1] (the model file's and the renderer's convention).
    pub colour: [f32; 3],
    /// Shown in the 3-D view and the paint overlay.
    pub visible: bool,
    pub learner: Learner,
    pub inputs: Inputs,
    /// The multi-scale feature bank the material uses beside `inputs`
    /// (groups and scales; fitted to the volume when training starts).
    pub bank: Option<BankSpec>,
    pub model: Option<TrainedModel>,
}

/// Brush tools: "in" paints the selected material, "out" the background
/// label, erase clears paint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Tool {
    #[default]
    In,
    Out,
    Erase,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Brush {
    /// Disk radius in millimetres (round on screen whatever the spacing).
    pub radius_mm: f32,
    pub tool: Tool,
}

/// What a slicer shows under the paint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ViewMode {
    #[default]
    Data,
    Classification,
    Overlay,
    Uncertainty,
}

/// Greyscale mapping in the data's own units: `level ± window / 2` maps to
/// black..white (per channel for RGB data).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WindowLevel {
    pub window: f32,
    pub level: f32,
}

impl WindowLevel {
    /// The 1st–99th percentile range of channel 0 (min–max if flat).
    pub fn for_volume(volume: &Volume) -> WindowLevel {
        let s = volume.stats(0);
        let (lo, hi) = if s.p99 > s.p01 {
            (s.p01, s.p99)
        } else {
            (s.min, s.max)
        };
        let window = ((hi - lo) as f32).max(f32::MIN_POSITIVE);
        let level = ((lo + hi) / 2.0) as f32;
        if window.is_finite() && level.is_finite() {
            WindowLevel { window, level }
        } else {
            WindowLevel {
                window: 1.0,
                level: 0.5,
            }
        }
    }
}

/// Zoom and pan of one slicer (the viewer interprets them; kept here so a
/// session restores the view).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SlicerView {
    /// Screen pixels per slice pixel relative to "fit".
    pub zoom: f32,
    /// Offset of the slice centre in slice pixels.
    pub pan: [f32; 2],
}

impl Default for SlicerView {
    fn default() -> Self {
        SlicerView {
            zoom: 1.0,
            pan: [0.0, 0.0],
        }
    }
}

/// The 3-D view's orbit camera as plain numbers (see
/// [`crate::gpu::OrbitCamera`] for the conventions).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraState {
    pub azimuth_deg: f32,
    pub elevation_deg: f32,
    /// In bounding-sphere radii.
    pub distance: f32,
    /// In bounding radii along the image's right and up.
    pub pan: [f32; 2],
}

impl Default for CameraState {
    fn default() -> Self {
        let c = crate::gpu::OrbitCamera::default();
        CameraState {
            azimuth_deg: c.azimuth_deg,
            elevation_deg: c.elevation_deg,
            distance: c.distance,
            pan: [c.pan.x, c.pan.y],
        }
    }
}

impl From<CameraState> for crate::gpu::OrbitCamera {
    fn from(c: CameraState) -> Self {
        crate::gpu::OrbitCamera {
            azimuth_deg: c.azimuth_deg,
            elevation_deg: c.elevation_deg,
            distance: c.distance,
            pan: glam::Vec2::from(c.pan),
            ..crate::gpu::OrbitCamera::default()
        }
    }
}

/// PRE: classify the volume once (compute pass) and ray cast the
/// certainty; POST: classify at every ray sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum RenderMode {
    #[default]
    Pre,
    Post,
}

/// An axis-aligned cutting plane of the 3-D view.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct AxisClip {
    pub enabled: bool,
    /// Plane position as a fraction [0, 1] of the box along the axis.
    pub position: f32,
    /// Keep the part above the plane (else below).
    pub keep_above: bool,
}

/// Everything about the view a session restores.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ViewState {
    /// Slice index per axis (x, y, z).
    pub slices: [usize; 3],
    pub modes: [ViewMode; 3],
    pub slicers: [SlicerView; 3],
    pub window_level: WindowLevel,
    /// Opacity of the classification over the data in overlay mode.
    pub overlay_alpha: f32,
    pub show_paint: bool,
    pub brush: Brush,
    pub camera: CameraState,
    pub render_mode: RenderMode,
    /// Show PRE and POST side by side.
    pub compare: bool,
    /// Draw the three slicer planes (greyscale, windowed) into the 3-D view.
    pub slices_in_3d: bool,
    pub clip: [AxisClip; 3],
    pub selected: Option<MaterialId>,
}

impl Default for ViewState {
    fn default() -> Self {
        ViewState {
            slices: [0; 3],
            modes: [ViewMode::Data; 3],
            slicers: [SlicerView::default(); 3],
            window_level: WindowLevel {
                window: 1.0,
                level: 0.5,
            },
            overlay_alpha: 0.45,
            show_paint: true,
            brush: Brush {
                radius_mm: 2.0,
                tool: Tool::In,
            },
            camera: CameraState::default(),
            render_mode: RenderMode::Pre,
            compare: false,
            slices_in_3d: false,
            clip: [AxisClip::default(); 3],
            selected: None,
        }
    }
}

/// Where the volume came from (what a session file records to reopen it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum VolumeSource {
    File {
        path: PathBuf,
    },
    /// One level of a (multiscale OME-)Zarr store: large volumes are painted
    /// on a downsampled level (see [`AppState::open`]).
    Zarr {
        path: PathBuf,
        level: usize,
    },
    /// The procedural phantom (regenerated bit-identically from these).
    Phantom {
        size: usize,
        seed: u64,
        rgb: bool,
    },
}

impl VolumeSource {
    /// The source for a file the user opened: a Zarr store at the finest
    /// pyramid level of at most [`crate::volume::zarr::VIEW_MAX_VOXELS`]
    /// voxels (paint there, apply the model at full resolution with
    /// `volpaint classify --memory-limit`), any other file as it is.
    pub fn for_path(path: &Path) -> Result<VolumeSource> {
        Ok(if crate::volume::zarr::is_zarr_path(path) {
            let level =
                crate::volume::zarr::viewing_level(path, crate::volume::zarr::VIEW_MAX_VOXELS)?;
            if level > 0 {
                tracing::info!(
                    "{}: painting on pyramid level {level}; apply the model at full resolution with `volpaint classify --memory-limit`",
                    path.display()
                );
            }
            VolumeSource::Zarr {
                path: absolute(path),
                level,
            }
        } else {
            VolumeSource::File {
                path: absolute(path),
            }
        })
    }

    /// Loads or generates the volume.
    pub fn load(&self) -> Result<Volume> {
        self.load_with(&super::JobProgress::default())
    }

    /// [`VolumeSource::load`] reporting stages to `progress` (Zarr: slabs
    /// read) and stopping with `Err(Cancelled)` when it is cancelled.
    pub fn load_with(&self, progress: &super::JobProgress) -> Result<Volume> {
        let name = self.display_name();
        let zarr = match self {
            VolumeSource::Zarr { path, level } => Some((path, *level)),
            VolumeSource::File { path } if crate::volume::zarr::is_zarr_path(path) => {
                Some((path, 0))
            }
            _ => None,
        };
        if let Some((path, level)) = zarr {
            let store = crate::volume::zarr::ZarrVolume::open_level(path, level)?;
            progress.set_stage(format!("reading {name}"), 0);
            let volume = store.load_observed(&mut |done, total| {
                progress.set_stage(
                    format!("reading {name} (slab {done} of {total})"),
                    total as u64,
                );
                progress.advance(done as u64);
                !progress.cancelled()
            })?;
            return volume.ok_or(AppError::Cancelled);
        }
        progress.set_stage(
            match self {
                VolumeSource::File { path } => {
                    let mib = std::fs::metadata(path).map_or(0.0, |m| m.len() as f64 / 1048576.0);
                    format!("reading {name} ({mib:.1} MiB)")
                }
                _ => format!("generating {name}"),
            },
            0,
        );
        let volume = match self {
            // (Zarr sources were read above.)
            VolumeSource::File { path } | VolumeSource::Zarr { path, .. } => {
                crate::volume::load(path)?
            }
            VolumeSource::Phantom { size, seed, rgb } => {
                crate::volume::phantom::generate(&PhantomParams {
                    size: *size,
                    seed: *seed,
                    rgb: *rgb,
                    ..PhantomParams::default()
                })?
                .volume
            }
        };
        progress.check()?;
        Ok(volume)
    }
    /// A short name for titles and recovery file names.
    pub fn display_name(&self) -> String {
        match self {
            VolumeSource::File { path } => path.file_name().map_or_else(
                || path.display().to_string(),
                |n| n.to_string_lossy().into(),
            ),
            VolumeSource::Zarr { path, level } => {
                let name = path.file_name().map_or_else(
                    || path.display().to_string(),
                    |n| n.to_string_lossy().into(),
                );
                if *level == 0 {
                    name
                } else {
                    format!("{name} (level {level})")
                }
            }
            VolumeSource::Phantom { size, rgb, .. } => {
                format!("phantom-{size}{}", if *rgb { "-rgb" } else { "" })
            }
        }
    }
}

/// What is not saved yet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Dirty {
    /// Paint changed since the labels were last saved or loaded.
    pub labels: bool,
    /// A classifier changed since the model was last saved or loaded.
    pub models: bool,
    /// Materials or view changed since the session was last saved.
    pub session: bool,
}

/// Measured classification cost of one input subset (filled in by the
/// viewer's cost hook, [`AppState::record_input_cost`], or by
/// [`AppState::measure_input_costs`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputCost {
    pub inputs: Inputs,
    /// Names of the features, e.g. "value", "gradient".
    pub label: String,
    /// Milliseconds to classify: one Z slice on the CPU in
    /// [`AppState::measure_input_costs`]; a hook may record another
    /// measure (e.g. the GPU pass over the volume) and say so in `label`.
    pub classify_ms: f64,
    /// Render frame rate with these inputs, when the renderer measured it.
    pub render_fps: Option<f64>,
}

/// The application half of the status bar (the viewer adds render fps,
/// adapter name and GPU memory).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StatusInfo {
    pub training: TrainStats,
    /// Classification time of the three shown slices (sum of the
    /// slices' own times; the slice thread classifies them one after another).
    pub last_classify_ms: Option<f64>,
    pub painted_in: usize,
    pub painted_out: usize,
    pub undo_len: usize,
    pub redo_len: usize,
    pub unsaved: bool,
    pub input_costs: Vec<InputCost>,
}

/// Construction options.
#[derive(Debug, Clone)]
pub struct AppOptions {
    /// Train on a worker thread (the viewer); false: only [`super::Action::Train`]
    /// trains, synchronously (deterministic scripts and tests).
    pub background_training: bool,
    /// Time budget of one training step; a snapshot is published after each.
    pub step_budget: Duration,
    /// Cap on training samples per material (None: the learner's default).
    pub max_samples: Option<usize>,
    pub autosave_interval: Duration,
    /// Where autosaves go (None: [`super::default_recovery_dir`]).
    pub recovery_dir: Option<PathBuf>,
    /// Write autosaves at all.
    pub autosave: bool,
}

impl Default for AppOptions {
    fn default() -> Self {
        AppOptions {
            background_training: true,
            step_budget: Duration::from_millis(20),
            max_samples: None,
            autosave_interval: Duration::from_secs(60),
            recovery_dir: None,
            autosave: true,
        }
    }
}

/// Painted voxels per label, kept in step with every edit so a training job
/// costs the painted voxels, not a scan of the volume.
#[derive(Debug, Clone, Default)]
pub(crate) struct PaintIndex {
    by_label: Vec<BTreeSet<usize>>,
}

impl PaintIndex {
    pub(crate) fn of(labels: &LabelVolume) -> PaintIndex {
        let mut ix = PaintIndex {
            by_label: vec![BTreeSet::new(); 256],
        };
        for (i, &l) in labels.data().iter().enumerate() {
            if l != 0 {
                ix.by_label[l as usize].insert(i);
            }
        }
        ix
    }
    fn change(&mut self, index: usize, old: u8, new: u8) {
        if old != 0 {
            self.by_label[old as usize].remove(&index);
        }
        if new != 0 {
            self.by_label[new as usize].insert(index);
        }
    }
    pub(crate) fn count(&self, label: u8) -> usize {
        self.by_label[label as usize].len()
    }
    /// Painted voxels of any label (what `LabelVolume::painted_count` scans
    /// the whole volume for).
    pub(crate) fn total(&self) -> usize {
        self.by_label.iter().skip(1).map(BTreeSet::len).sum()
    }
    /// ("in", "out") voxels of the material with paint `label`: every other
    /// painted voxel is "out" (as [`crate::paint::gather_sample_indices`]).
    fn split(&self, label: u8) -> (Vec<usize>, Vec<usize>) {
        let inside: Vec<usize> = self.by_label[label as usize].iter().copied().collect();
        let mut outside: Vec<usize> = Vec::new();
        for (l, set) in self.by_label.iter().enumerate().skip(1) {
            if l != label as usize {
                outside.extend(set.iter().copied());
            }
        }
        outside.sort_unstable();
        (inside, outside)
    }
}

/// The whole application state. See the module doc for the frame loop.
pub struct AppState {
    pub(crate) volume: Arc<Volume>,
    pub(crate) source: VolumeSource,
    pub(crate) paint: PaintSession,
    pub(crate) painted: PaintIndex,
    pub(crate) materials: Vec<Material>,
    pub(crate) view: ViewState,
    pub(crate) options: AppOptions,
    pub(crate) trainer: Trainer,
    /// Classified slice per axis for the selected material's newest model.
    pub(crate) classified: [Option<ClassifiedSlice>; 3],
    pub(crate) dirty: Dirty,
    /// Bumped by every paint edit (the trainer reports which it trained on).
    pub(crate) paint_generation: u64,
    /// Paint generation of the last job sent to the trainer.
    pub(crate) submitted: Option<(MaterialId, u64)>,
    pub(crate) seen_generation: u64,
    pub(crate) last_classify_ms: Option<f64>,
    pub(crate) input_costs: Vec<InputCost>,
    pub(crate) last_autosave: Instant,
    /// Edits since the last autosave.
    pub(crate) autosave_pending: bool,
    pub(crate) session_path: Option<PathBuf>,
    /// Classifies slices off the UI thread (with background training).
    pub(crate) slice_worker: Option<SliceWorker>,
    /// An autosave being written on its own thread.
    pub(crate) autosave_job: Option<std::thread::JoinHandle<Result<PathBuf>>>,
    /// When this state was created (names the recovery file).
    pub(crate) started_unix_s: u64,
    /// The recovery file this state was restored from.
    pub(crate) restored_from: Option<PathBuf>,
    /// The newest input-pruning suggestion (its own thread while running).
    pub(crate) input_suggestion: Option<super::suggest::InputSuggestion>,
    /// Banks fitted to a volume: (volume content id, the choice, the
    /// fitted bank), so a choice is filtered and fitted once per volume.
    pub(crate) fitted_banks: Vec<(u64, BankSpec, BankSpec)>,
    /// Follow mode: the served model shown read-only.
    pub(crate) follow: Option<super::Follow>,
}

impl AppState {
    /// A fresh session on `volume`: no paint, one material ("material 1",
    /// selected), slices in the middle.
    pub fn new(volume: Volume, source: VolumeSource, options: AppOptions) -> Result<AppState> {
        let volume = Arc::new(volume);
        let paint = PaintSession::for_volume(&volume);
        let painted = PaintIndex::of(paint.labels());
        let dims = volume.dims();
        let view = ViewState {
            slices: [dims[0] / 2, dims[1] / 2, dims[2] / 2],
            window_level: WindowLevel::for_volume(&volume),
            ..ViewState::default()
        };
        let trainer = Trainer::new(
            Arc::clone(&volume),
            TrainerConfig {
                background: options.background_training,
                step_budget: options.step_budget,
                max_samples: options.max_samples,
            },
        );
        let slice_worker = if options.background_training {
            SliceWorker::new(Arc::clone(&volume))
        } else {
            None
        };
        let mut app = AppState {
            volume,
            source,
            paint,
            painted,
            materials: Vec::new(),
            view,
            options,
            trainer,
            classified: [None, None, None],
            dirty: Dirty::default(),
            paint_generation: 0,
            submitted: None,
            seen_generation: 0,
            last_classify_ms: None,
            input_costs: Vec::new(),
            last_autosave: Instant::now(),
            autosave_pending: false,
            session_path: None,
            slice_worker,
            autosave_job: None,
            started_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
            restored_from: None,
            input_suggestion: None,
            fitted_banks: Vec::new(),
            follow: None,
        };
        app.add_material(None)?;
        app.dirty = Dirty::default();
        app.autosave_pending = false;
        Ok(app)
    }

    /// Opens a volume file (NIfTI, NRRD, raw with a sidecar).
    /// A Zarr store opens at the finest pyramid level of at most
    /// [`crate::volume::zarr::VIEW_MAX_VOXELS`] voxels.
    pub fn open(path: &Path, options: AppOptions) -> Result<AppState> {
        let source = VolumeSource::for_path(path)?;
        let volume = source.load()?;
        AppState::new(volume, source, options)
    }

    /// [`AppState::open`] from a [`VolumeSource`], reporting to `progress`
    /// (on a worker thread: the viewer opens its window first).
    pub fn open_source(
        source: VolumeSource,
        options: AppOptions,
        progress: &super::JobProgress,
    ) -> Result<AppState> {
        let volume = source.load_with(progress)?;
        progress.set_stage("preparing the session", 0);
        AppState::new(volume, source, options)
    }

    /// The phantom of `params` (its built-in strokes are not painted; see
    /// [`AppState::paint_stroke`] to replay them).
    pub fn phantom(params: &PhantomParams, options: AppOptions) -> Result<AppState> {
        let source = VolumeSource::Phantom {
            size: params.size,
            seed: params.seed,
            rgb: params.rgb,
        };
        let volume = crate::volume::phantom::generate(params)?.volume;
        AppState::new(volume, source, options)
    }

    // ---- accessors -------------------------------------------------------

    pub fn volume(&self) -> &Arc<Volume> {
        &self.volume
    }
    pub fn source(&self) -> &VolumeSource {
        &self.source
    }
    pub fn labels(&self) -> &LabelVolume {
        self.paint.labels()
    }
    pub fn paint_session(&self) -> &PaintSession {
        &self.paint
    }
    pub fn materials(&self) -> &[Material] {
        &self.materials
    }
    pub fn material(&self, id: MaterialId) -> Option<&Material> {
        self.materials.iter().find(|m| m.id == id)
    }
    pub fn selected(&self) -> Option<&Material> {
        self.view.selected.and_then(|id| self.material(id))
    }
    pub fn view(&self) -> &ViewState {
        &self.view
    }
    pub fn options(&self) -> &AppOptions {
        &self.options
    }
    pub fn dirty(&self) -> Dirty {
        self.dirty
    }
    pub fn trainer(&self) -> &Trainer {
        &self.trainer
    }
    /// Bumped by every edit of the paint.
    pub fn paint_generation(&self) -> u64 {
        self.paint_generation
    }
    /// The session file this state was last saved to or loaded from.
    pub fn session_path(&self) -> Option<&Path> {
        self.session_path.as_deref()
    }
    /// The selected material's newest classified slice of the slicer's
    /// current slice on `axis` (None until it has a model, and right after a
    /// slice move until the slice thread delivers the new slice).
    pub fn classified_slice(&self, axis: Axis) -> Option<&ClassifiedSlice> {
        self.classified[axis.index()]
            .as_ref()
            .filter(|c| c.slice == self.view.slices[axis.index()])
    }

    /// Background work whose results the UI has yet to show: training
    /// that has not converged, slices being classified, an autosave being
    /// written. The viewer keeps drawing frames while true.
    pub fn is_busy(&self) -> bool {
        (self.trainer.is_background() && self.trainer.stats().active)
            || self.slice_worker.as_ref().is_some_and(|w| !w.is_idle())
            || self.autosave_job.is_some()
            || self
                .input_suggestion
                .as_ref()
                .is_some_and(|s| s.is_running())
    }

    /// Labels or models that a quit would lose (autosaves do not count).
    pub fn has_unsaved_changes(&self) -> bool {
        self.dirty.labels || self.dirty.models
    }

    pub fn status(&self) -> StatusInfo {
        // From the paint index, not a scan of the labels: the viewer asks
        // several times a frame, and a 256³ scan costs milliseconds.
        let painted = self.painted.total();
        let (painted_in, painted_out) = match self.selected() {
            Some(m) => {
                let n_in = self.painted.count(m.id.label());
                (n_in, painted - n_in)
            }
            None => (0, painted),
        };
        StatusInfo {
            training: self.trainer.stats(),
            last_classify_ms: self.last_classify_ms,
            painted_in,
            painted_out,
            undo_len: self.paint.undo_len(),
            redo_len: self.paint.redo_len(),
            unsaved: self.has_unsaved_changes(),
            input_costs: self.input_costs.clone(),
        }
    }

    /// Records a measured cost of an input subset (the viewer's hook: it
    /// knows render fps). Replaces an earlier entry for the same inputs.
    pub fn record_input_cost(&mut self, cost: InputCost) {
        self.input_costs.retain(|c| c.inputs != cost.inputs);
        self.input_costs.push(cost);
    }

    /// Measures the CPU cost of classifying the middle Z slice with each
    /// input subset (value alone, value plus each other input, all), with a
    /// fresh network of the selected material's size (the paper's default
    /// for an SVM material: an SVM's cost depends on its support vectors,
    /// not only its inputs). Best of three runs; replaces earlier entries.
    pub fn measure_input_costs(&mut self) -> Result<&[InputCost]> {
        let channels = self.volume.channels();
        let hidden = match self.selected().map(|m| &m.learner) {
            Some(Learner::Mlp { hidden }) => *hidden,
            _ => match Learner::default_for(channels) {
                Learner::Mlp { hidden } => hidden,
                Learner::Svm { .. } => 8,
            },
        };
        let value = Inputs {
            value: true,
            gradient: false,
            neighbors: false,
            position: None,
        };
        let mut subsets = vec![value];
        if channels == 1 {
            subsets.push(Inputs {
                gradient: true,
                ..value
            });
        }
        subsets.push(Inputs {
            neighbors: true,
            ..value
        });
        subsets.push(Inputs {
            position: Some(crate::features::PositionMode::Grid),
            ..value
        });
        subsets.push(Inputs::all(channels));
        let z = self.view.slices[2];
        for inputs in subsets {
            let spec = FeatureSpec::for_volume(&self.volume, inputs)?;
            let mlp = crate::classify::mlp::Mlp::new(
                spec.len(),
                MlpParams {
                    hidden,
                    ..MlpParams::default()
                },
            )?;
            let mut best = f64::INFINITY;
            for _ in 0..3 {
                let c = classify_slice(&mlp, &spec, &self.volume, Axis::Z, z)?;
                best = best.min(c.classify_ms);
            }
            let names: Vec<&str> = [
                (inputs.value, "value"),
                (inputs.gradient, "gradient"),
                (inputs.neighbors, "neighbours"),
                (inputs.position.is_some(), "position"),
            ]
            .iter()
            .filter_map(|&(on, n)| on.then_some(n))
            .collect();
            self.record_input_cost(InputCost {
                inputs,
                label: format!("{} ({} features)", names.join("+"), spec.len()),
                classify_ms: best,
                render_fps: None,
            });
        }
        Ok(&self.input_costs)
    }

    /// Starts the input-pruning suggestion for the selected material on its
    /// own thread (replacing any earlier one): the smallest input set whose
    /// held-out accuracy stays within `tolerance` (absolute, e.g. 0.01) of
    /// the material's current inputs. Poll with [`Self::poll_input_suggestion`].
    pub fn start_input_suggestion(&mut self, tolerance: f64) -> Result<()> {
        if !(tolerance.is_finite() && (0.0..=1.0).contains(&tolerance)) {
            return Err(AppError::Invalid(format!(
                "suggestion tolerance {tolerance} (must be in [0, 1])"
            )));
        }
        let m = self.selected().ok_or(AppError::NoSelection)?;
        let request = super::suggest::SuggestionRequest {
            volume: Arc::clone(&self.volume),
            labels: self.paint.labels().clone(),
            material: m.id,
            inputs: m.inputs,
            bank: m.bank.clone(),
            learner: m.learner.choice()?,
            paint_generation: self.paint_generation,
            tolerance,
        };
        self.input_suggestion = Some(super::suggest::InputSuggestion::start(request));
        Ok(())
    }

    /// Picks up a finished suggestion; never blocks. True when it changed.
    pub fn poll_input_suggestion(&mut self) -> bool {
        self.input_suggestion.as_mut().is_some_and(|s| s.poll())
    }

    /// The newest suggestion (running, ready or failed), if one was asked for.
    pub fn input_suggestion(&self) -> Option<&super::suggest::InputSuggestion> {
        self.input_suggestion.as_ref()
    }

    /// Switches the suggestion's material to the suggested inputs (this
    /// retrains it). Refused while running, after a failure, or when the
    /// material's inputs changed since the suggestion was made.
    pub fn apply_input_suggestion(&mut self) -> Result<Inputs> {
        use super::suggest::SuggestionState;
        let s = self
            .input_suggestion
            .as_ref()
            .ok_or_else(|| AppError::Invalid("no input suggestion was made yet".into()))?;
        let (inputs, bank) = match s.state() {
            SuggestionState::Ready(ready) => (ready.inputs, s.from_bank.clone()),
            SuggestionState::ReadyBank(ready) => (
                ready.inputs,
                Some(BankSpec::new(&ready.groups, &ready.scales_mm)?),
            ),
            _ => {
                return Err(AppError::Invalid(format!(
                    "the input suggestion is not ready: {}",
                    s.describe()
                )))
            }
        };
        let id = s.material;
        let from = (s.from_inputs, s.from_bank.clone());
        if self.material(id).map(|m| (m.inputs, m.bank.clone())) != Some(from) {
            return Err(AppError::Invalid(
                "the material's inputs changed since the suggestion was made: ask again".into(),
            ));
        }
        self.set_features(id, inputs, bank)?;
        Ok(inputs)
    }

    pub(crate) fn material_mut(&mut self, id: MaterialId) -> Result<&mut Material> {
        self.materials
            .iter_mut()
            .find(|m| m.id == id)
            .ok_or(AppError::NoMaterial(id.0))
    }

    fn selected_id(&self) -> Result<MaterialId> {
        self.view.selected.ok_or(AppError::NoSelection)
    }

    // ---- paint -----------------------------------------------------------

    /// The label the tool paints: the selected material, out, or 0.
    pub fn tool_label(&self, tool: Tool) -> Result<u8> {
        Ok(match tool {
            Tool::In => self.selected_id()?.label(),
            Tool::Out => LABEL_OUT,
            Tool::Erase => 0,
        })
    }

    /// Paints one stroke (voxel in-slice coordinates, see
    /// [`crate::paint::Stroke`]) and returns the number of voxels it changed.
    /// Hands the new paint to the trainer.
    pub fn paint_stroke(&mut self, stroke: &Stroke) -> Result<usize> {
        // A stroke may carry the label of a material this session does not
        // have yet (e.g. the phantom's built-in strokes): it gets created,
        // so its paint is never anonymous "out".
        let new_material = (stroke.label >= 2)
            .then(|| MaterialId(stroke.label - 1))
            .filter(|id| self.material(*id).is_none());
        let changes = self.paint.apply(stroke)?;
        let n = changes.len();
        for c in changes {
            self.painted.change(c.index, c.old, c.new);
        }
        if n > 0 {
            if let Some(id) = new_material {
                self.insert_material(id, None);
            }
            self.paint_changed();
        }
        Ok(n)
    }

    /// Paints a polyline with a tool and a radius in mm on `axis` at `slice`.
    pub fn paint_polyline(
        &mut self,
        axis: Axis,
        slice: usize,
        points_vox: Vec<[f32; 2]>,
        tool: Tool,
        radius_mm: f32,
    ) -> Result<usize> {
        if !(radius_mm.is_finite() && radius_mm >= 0.0) {
            return Err(AppError::Invalid(format!(
                "brush radius {radius_mm} mm (must be a finite number ≥ 0)"
            )));
        }
        let label = self.tool_label(tool)?;
        let spacing = self.volume.spacing_mm();
        let (u, v) = axis.in_plane();
        let radius_vox = radius_mm / spacing[u].min(spacing[v]);
        self.paint_stroke(&Stroke {
            axis,
            slice,
            points: points_vox,
            radius_vox,
            label,
        })
    }

    /// Undoes the newest stroke; the number of voxels restored (0: nothing
    /// to undo).
    pub fn undo(&mut self) -> usize {
        let Some(changes) = self.paint.undo() else {
            return 0;
        };
        let n = changes.len();
        for c in changes.iter().rev() {
            self.painted.change(c.index, c.new, c.old);
        }
        self.paint_changed();
        n
    }

    /// Redoes the newest undone stroke (0: nothing to redo).
    pub fn redo(&mut self) -> usize {
        let Some(changes) = self.paint.redo() else {
            return 0;
        };
        let n = changes.len();
        for c in changes {
            self.painted.change(c.index, c.old, c.new);
        }
        self.paint_changed();
        n
    }

    /// Replaces all paint (e.g. loaded labels); the history is cleared.
    pub fn replace_labels(&mut self, labels: LabelVolume) -> Result<()> {
        labels.check_grid(&self.volume)?;
        // A label file may carry materials this session does not have yet.
        for l in labels.materials_present() {
            if l >= 2 && self.material(MaterialId(l - 1)).is_none() {
                self.insert_material(MaterialId(l - 1), None);
            }
        }
        self.paint = PaintSession::new(labels, self.volume.spacing_mm())?;
        self.painted = PaintIndex::of(self.paint.labels());
        self.paint_changed();
        Ok(())
    }

    fn paint_changed(&mut self) {
        self.paint_generation += 1;
        self.dirty.labels = true;
        self.autosave_pending = true;
        self.submit_training();
    }

    // ---- materials -------------------------------------------------------

    /// Adds a material (default name and colour), selects it and returns its
    /// id: the newest material is the one that trains.
    pub fn add_material(&mut self, name: Option<String>) -> Result<MaterialId> {
        let id = (1..=MaterialId::MAX)
            .map(MaterialId)
            .find(|id| self.material(*id).is_none() && self.painted.count(id.label()) == 0)
            .ok_or(AppError::TooManyMaterials(MaterialId::MAX as usize))?;
        self.insert_material(id, name);
        self.select_material(id)?;
        Ok(id)
    }

    pub(crate) fn insert_material(&mut self, id: MaterialId, name: Option<String>) {
        let channels = self.volume.channels();
        let material = Material {
            id,
            name: name.unwrap_or_else(|| format!("material {}", id.0)),
            colour: default_colour(id.0),
            visible: true,
            learner: Learner::default_for(channels),
            inputs: Inputs::all(channels),
            bank: None,
            model: None,
        };
        let at = self.materials.partition_point(|m| m.id < id);
        self.materials.insert(at, material);
        self.dirty.session = true;
        self.autosave_pending = true;
    }

    /// Makes `id` the material that trains and that "in" paints.
    pub fn select_material(&mut self, id: MaterialId) -> Result<()> {
        self.material_mut(id)?;
        if self.view.selected != Some(id) {
            self.view.selected = Some(id);
            self.dirty.session = true;
            self.submit_training();
            self.reclassify_all();
        }
        Ok(())
    }

    pub fn rename_material(&mut self, id: MaterialId, name: String) -> Result<()> {
        let name = name.trim().to_string();
        if name.is_empty() {
            return Err(AppError::Invalid("a material name cannot be empty".into()));
        }
        self.material_mut(id)?.name = name;
        self.dirty.session = true;
        self.dirty.models = true;
        Ok(())
    }

    /// Sets the colour (linear RGB, each in [0, 1]).
    pub fn recolour_material(&mut self, id: MaterialId, colour: [f32; 3]) -> Result<()> {
        if !colour.iter().all(|c| (0.0..=1.0).contains(c)) {
            return Err(AppError::Invalid(format!(
                "colour {colour:?} (each component must be in [0, 1])"
            )));
        }
        self.material_mut(id)?.colour = colour;
        self.dirty.session = true;
        self.dirty.models = true;
        Ok(())
    }

    pub fn set_material_visible(&mut self, id: MaterialId, visible: bool) -> Result<()> {
        self.material_mut(id)?.visible = visible;
        self.dirty.session = true;
        Ok(())
    }

    /// Deletes a material, its classifier and its paint. Erasing paint
    /// through the history would leave undo steps that bring back labels of
    /// a material that no longer exists, so the history is cleared (the
    /// viewer should confirm first). Selects the newest remaining material.
    pub fn delete_material(&mut self, id: MaterialId) -> Result<usize> {
        self.material_mut(id)?;
        self.materials.retain(|m| m.id != id);
        self.trainer.forget(id);
        let label = id.label();
        let erased = self.painted.count(label);
        if erased > 0 {
            let mut labels = self.paint.labels().clone();
            let data: Vec<u8> = labels
                .data()
                .iter()
                .map(|&l| if l == label { 0 } else { l })
                .collect();
            labels = LabelVolume::from_data(labels.dims(), data)?;
            self.paint = PaintSession::new(labels, self.volume.spacing_mm())?;
            self.painted = PaintIndex::of(self.paint.labels());
            self.paint_generation += 1;
            self.dirty.labels = true;
        }
        if self.view.selected == Some(id) {
            self.view.selected = self.materials.last().map(|m| m.id);
            self.reclassify_all();
        }
        self.dirty.session = true;
        self.dirty.models = true;
        self.autosave_pending = true;
        self.submit_training();
        Ok(erased)
    }

    /// Changes a material's learner; its classifier restarts (a network of
    /// another size cannot continue the old one).
    pub fn set_learner(&mut self, id: MaterialId, learner: Learner) -> Result<()> {
        learner.choice()?;
        let m = self.material_mut(id)?;
        if m.learner != learner {
            m.learner = learner;
            m.model = None;
            self.trainer.forget(id);
            self.after_model_reset(id);
        }
        Ok(())
    }

    /// Changes a material's inputs (its bank stays); its classifier restarts.
    pub fn set_inputs(&mut self, id: MaterialId, inputs: Inputs) -> Result<()> {
        let bank = self.material(id).and_then(|m| m.bank.clone());
        self.set_features(id, inputs, bank)
    }

    /// Changes a material's inputs and feature bank (groups and scales; the
    /// volume is filtered here, seconds for large volumes, once per choice);
    /// its classifier restarts.
    pub fn set_features(
        &mut self,
        id: MaterialId,
        inputs: Inputs,
        bank: Option<BankSpec>,
    ) -> Result<()> {
        let bank = bank.filter(|b| !b.is_empty()).map(|mut b| {
            b.norm.clear();
            b
        });
        self.material_mut(id)?;
        self.spec_for(inputs, bank.as_ref())?;
        let m = self.material_mut(id)?;
        if m.inputs != inputs || m.bank != bank {
            m.inputs = inputs;
            m.bank = bank;
            m.model = None;
            self.trainer.forget(id);
            self.after_model_reset(id);
        }
        Ok(())
    }

    /// The feature spec for `inputs` and a bank choice on this volume; the
    /// bank is fitted (filtered, normalisation from its responses) the first
    /// time a choice is seen for this volume.
    pub(crate) fn spec_for(
        &mut self,
        inputs: Inputs,
        bank: Option<&BankSpec>,
    ) -> Result<FeatureSpec, crate::features::FeatureError> {
        let Some(choice) = bank else {
            return FeatureSpec::for_volume(&self.volume, inputs);
        };
        let vol_id = self.volume.content_id();
        if let Some((_, _, fitted)) = self
            .fitted_banks
            .iter()
            .find(|(v, c, _)| *v == vol_id && c == choice)
        {
            return FeatureSpec::for_volume_with_fitted_bank(&self.volume, inputs, fitted.clone());
        }
        let (spec, _) =
            FeatureSpec::for_volume_with_bank(&self.volume, inputs, Some(choice.clone()))?;
        let fitted = spec.bank.clone().expect("a bank was asked for");
        self.fitted_banks.retain(|(v, _, _)| *v == vol_id);
        self.fitted_banks.push((vol_id, choice.clone(), fitted));
        Ok(spec)
    }

    fn after_model_reset(&mut self, id: MaterialId) {
        self.dirty.session = true;
        self.dirty.models = true;
        self.autosave_pending = true;
        if self.view.selected == Some(id) {
            self.classified = [None, None, None];
            self.submitted = None;
            self.submit_training();
        }
    }

    // ---- view ------------------------------------------------------------

    pub fn set_slice(&mut self, axis: Axis, slice: usize) -> Result<()> {
        let size = self.volume.dims()[axis.index()];
        if slice >= size {
            return Err(crate::paint::PaintError::SliceOutOfRange { axis, slice, size }.into());
        }
        if self.view.slices[axis.index()] != slice {
            self.view.slices[axis.index()] = slice;
            self.dirty.session = true;
            self.reclassify(axis);
        }
        Ok(())
    }

    pub fn view_mut_unchecked(&mut self) -> &mut ViewState {
        self.dirty.session = true;
        &mut self.view
    }

    // ---- training --------------------------------------------------------

    /// Sends the selected material's current paint to the trainer (no-op
    /// when it already has this paint generation).
    pub(crate) fn submit_training(&mut self) {
        let Some(m) = self.selected() else {
            return;
        };
        let id = m.id;
        if self.submitted == Some((id, self.paint_generation)) {
            return;
        }
        let (learner, inputs, bank) = (m.learner.clone(), m.inputs, m.bank.clone());
        let (Ok(choice), Ok(spec)) = (learner.choice(), self.spec_for(inputs, bank.as_ref()))
        else {
            return;
        };
        let Some(m) = self.selected() else {
            return;
        };
        let (inside, outside) = self.painted.split(id.label());
        self.trainer.submit(TrainJob {
            material: id,
            learner: choice,
            learner_key: m.learner.clone(),
            spec,
            inside,
            outside,
            paint_generation: self.paint_generation,
        });
        self.submitted = Some((id, self.paint_generation));
    }

    /// Never blocks. Picks up classified slices the slice thread finished,
    /// and the trainer's newest snapshot: a new one becomes the material's
    /// model and the three slices are reclassified (on the slice thread with
    /// background training, so they arrive at a later poll; right here
    /// otherwise). True when a snapshot or slices arrived.
    pub fn poll_training(&mut self) -> bool {
        let mut fresh = false;
        if let Some(w) = &self.slice_worker {
            for r in w.take_results() {
                fresh |= self.accept_slices(r);
            }
        }
        fresh | self.poll_snapshot()
    }

    fn poll_snapshot(&mut self) -> bool {
        let Some(snap) = self.trainer.latest() else {
            return false;
        };
        if snap.generation <= self.seen_generation {
            return false;
        }
        self.seen_generation = snap.generation;
        let Ok(m) = self.material_mut(snap.material) else {
            return false;
        };
        m.model = Some(TrainedModel {
            classifier: Arc::clone(&snap.classifier),
            spec: Arc::clone(&snap.spec),
            generation: snap.generation,
            stats: snap.stats.clone(),
        });
        self.dirty.models = true;
        self.autosave_pending = true;
        if self.view.selected == Some(snap.material) {
            self.reclassify_all();
        }
        true
    }

    /// Trains the selected material synchronously for `budget` (scripts,
    /// tests), then picks up the result. Returns the trainer's stats.
    pub fn train_for(&mut self, budget: Duration) -> TrainStats {
        self.submit_training();
        let stats = self.trainer.train_for(budget);
        self.poll_training();
        stats
    }

    // ---- classified slices and images -------------------------------------

    pub(crate) fn reclassify_all(&mut self) {
        let s = self.view.slices;
        self.request_slices([Some(s[0]), Some(s[1]), Some(s[2])]);
    }

    pub(crate) fn reclassify(&mut self, axis: Axis) {
        let mut want = [None; 3];
        want[axis.index()] = Some(self.view.slices[axis.index()]);
        self.request_slices(want);
    }

    /// Classifies the wanted slices with the selected material's model: on
    /// the slice thread when training runs in the background (picked up by
    /// [`AppState::poll_training`]), else right here.
    fn request_slices(&mut self, want: [Option<usize>; 3]) {
        let Some((id, model)) = self
            .selected()
            .and_then(|m| m.model.clone().map(|t| (m.id, t)))
        else {
            self.classified = [None, None, None];
            return;
        };
        let req = SliceRequest {
            material: id,
            classifier: model.classifier,
            spec: model.spec,
            generation: model.generation,
            want,
        };
        match &self.slice_worker {
            Some(w) => w.request(req),
            None => {
                let start = Instant::now();
                let slices = classify_wanted(&req, &self.volume);
                self.accept_slices(SliceResult {
                    material: id,
                    slices,
                    wall_ms: start.elapsed().as_secs_f64() * 1e3,
                });
            }
        }
    }

    /// Keeps finished slices that still show what the slicers show.
    fn accept_slices(&mut self, result: SliceResult) -> bool {
        if self.view.selected != Some(result.material) {
            return false;
        }
        let mut any = false;
        for c in result.slices {
            let a = c.axis.index();
            let current = self.classified[a]
                .as_ref()
                .is_some_and(|old| old.slice == c.slice && old.generation > c.generation);
            if c.slice == self.view.slices[a] && !current {
                self.classified[a] = Some(c);
                any = true;
            }
        }
        if any {
            // The three slicers' current slices together.
            let total: f64 = self
                .classified
                .iter()
                .flatten()
                .map(|c| c.classify_ms)
                .sum();
            self.last_classify_ms = Some(total.max(result.wall_ms));
        }
        any
    }

    /// Waits (up to `timeout`) until the slice thread has delivered the
    /// slices for the newest model and slice positions; true when settled.
    /// For scripts and screenshots; a UI frame never needs it.
    pub fn settle(&mut self, timeout: Duration) -> bool {
        let start = Instant::now();
        loop {
            self.poll_training();
            let idle = self.slice_worker.as_ref().is_none_or(SliceWorker::is_idle);
            if idle {
                // Collect what finished between the poll and the check.
                self.poll_training();
                return true;
            }
            if start.elapsed() >= timeout {
                return false;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// The paint colours: "in" of the selected material, "out", and every
    /// other visible material's paint in its own colour.
    pub fn paint_palette(&self) -> PaintPalette {
        let mut palette = PaintPalette::default();
        for m in &self.materials {
            let rgb = if Some(m.id) == self.view.selected {
                Some(image::PAINT_IN_RGB)
            } else if m.visible {
                // Linear colour, sRGB-encoded as the picker shows it.
                Some(m.colour.map(image::linear_to_srgb8))
            } else {
                None
            };
            palette.colours[m.id.label() as usize] = rgb.map(|[r, g, b]| [r, g, b, 170]);
        }
        palette
    }

    /// The slicer's image on `axis`: its view mode over the data (data
    /// greyscale when the selected material has no model yet), plus paint.
    pub fn slice_image(&self, axis: Axis) -> SliceImage {
        let slice = self.view.slices[axis.index()];
        let data = image::data_image(&self.volume, axis, slice, self.view.window_level);
        let certainty = self.classified_slice(axis).map(|c| &c.certainty[..]);
        let mut img = match (self.view.modes[axis.index()], certainty) {
            (ViewMode::Classification, Some(c)) => {
                image::classification_image(c, data.width, data.height)
            }
            (ViewMode::Overlay, Some(c)) => image::overlay_image(&data, c, self.view.overlay_alpha),
            (ViewMode::Uncertainty, Some(c)) => image::uncertainty_image(&data, c),
            _ => data,
        };
        if self.view.show_paint {
            image::paint_overlay(&mut img, self.labels(), axis, slice, &self.paint_palette());
        }
        img
    }

    /// The slice region where the selected material's classifier is least
    /// sure (a window of about 1/6 of the slice), in slice pixels.
    pub fn paint_here_next(&self, axis: Axis) -> Option<SliceRect> {
        let c = self.classified_slice(axis)?;
        let side = (c.width.min(c.height) / 6).max(4);
        image::least_certain_region(&c.certainty, c.width, c.height, [side, side])
    }
}

/// `path` made absolute against the working directory (not canonicalised:
/// symlinks stay as the user named them).
pub(crate) fn absolute(path: &Path) -> PathBuf {
    std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf())
}
