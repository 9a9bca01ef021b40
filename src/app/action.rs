//! Every user operation as data: the viewer maps input events to
//! [`Action`]s, scripts are lists of them ([`Script`]), and
//! [`AppState::apply`] performs them.
//!
//! JSON form: an object with an `"action"` tag in snake_case and the
//! variant's fields, e.g.
//! ```json
//! [ {"action": "set_slice", "axis": "z", "slice": 64},
//!   {"action": "paint", "axis": "z", "points": [[40, 60], [52, 64]], "tool": "in"},
//!   {"action": "paint", "axis": "z", "points": [[10, 10]], "tool": "out", "radius_mm": 3},
//!   {"action": "train", "ms": 500},
//!   {"action": "set_view_mode", "mode": "overlay"},
//!   {"action": "set_slice", "axis": "z", "slice": 120, "over_ms": 2000},
//!   {"action": "screenshot", "path": "out.png"} ]
//! ```
//! Unknown actions and unknown or missing fields are errors naming the step.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::job::{Job, JobProgress};
use super::state::{
    AppState, AxisClip, CameraState, Learner, MaterialId, RenderMode, TrainedModel, ViewMode,
};
use super::trainer::{weights_only, TrainStats};
use super::{AppError, Result, Tool};
use crate::classify::apply::classify_volume_observed;
use crate::classify::model::{AnyClassifier, MaterialModel, ModelFile, SourceInfo};
use crate::classify::svm::Gamma;
use crate::features::Inputs;
use crate::paint::{Axis, LabelVolume};
use crate::volume::Volume;

/// Units of stroke points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Coords {
    /// In-slice voxel coordinates; voxel i's centre is at i.
    #[default]
    Voxel,
    /// Millimetres from voxel 0's centre along the slice's two axes (the
    /// grid frame, not the scanner's world frame).
    Mm,
}

/// Inputs either as flags or as a list such as `"value,gradient"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum InputsArg {
    List(String),
    Flags(Inputs),
}

/// One user operation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "action", rename_all = "snake_case", deny_unknown_fields)]
pub enum Action {
    /// Show slice `slice` of `axis`. With `over_ms` (scripts), the viewer
    /// sweeps there from the current slice, slice by slice, over that time
    /// (measured like an orbit drag: `ui.view3d` in the report); the core
    /// applies it at once.
    SetSlice {
        axis: Axis,
        slice: usize,
        #[serde(default, skip_serializing_if = "is_zero")]
        over_ms: u64,
    },
    /// Scroll wheel / keys: move by `delta` slices, clamped to the volume.
    MoveSlice {
        axis: Axis,
        delta: i64,
    },
    /// One brush stroke. `slice` defaults to the axis's current slice,
    /// `tool` and `radius_mm` to the brush's.
    Paint {
        axis: Axis,
        #[serde(default)]
        slice: Option<usize>,
        points: Vec<[f32; 2]>,
        #[serde(default)]
        coords: Coords,
        #[serde(default)]
        tool: Option<Tool>,
        #[serde(default)]
        radius_mm: Option<f32>,
    },
    Undo,
    Redo,
    SetBrushRadius {
        radius_mm: f32,
    },
    /// `[` and `]`: multiply the radius (e.g. 0.8 / 1.25).
    ScaleBrush {
        factor: f32,
    },
    SetTool {
        tool: Tool,
    },
    AddMaterial {
        #[serde(default)]
        name: Option<String>,
    },
    SelectMaterial {
        material: MaterialId,
    },
    RenameMaterial {
        material: MaterialId,
        name: String,
    },
    /// Linear RGB in [0, 1].
    RecolourMaterial {
        material: MaterialId,
        colour: [f32; 3],
    },
    SetMaterialVisible {
        material: MaterialId,
        visible: bool,
    },
    DeleteMaterial {
        material: MaterialId,
    },
    /// `material` defaults to the selected one.
    SetLearner {
        #[serde(default)]
        material: Option<MaterialId>,
        learner: Learner,
    },
    /// `inputs`: flags, or a list as `train --features` takes (paper
    /// inputs and bank groups, e.g. "bank,position"); `scales` (mm, e.g.
    /// "0.7,1,1.6,3.5,5") go with a list that names bank groups.
    SetInputs {
        #[serde(default)]
        material: Option<MaterialId>,
        inputs: InputsArg,
        #[serde(default)]
        scales: Option<String>,
    },
    /// Find the smallest input set for the selected material within
    /// `tolerance` (default 0.01) of its accuracy, on a background thread;
    /// `wait` blocks until it is done (scripts).
    SuggestInputs {
        #[serde(default)]
        tolerance: Option<f64>,
        #[serde(default)]
        wait: bool,
    },
    /// Switch the material to the suggested inputs.
    ApplySuggestedInputs,
    /// `axis` None: all three slicers.
    SetViewMode {
        #[serde(default)]
        axis: Option<Axis>,
        mode: ViewMode,
    },
    SetWindowLevel {
        window: f32,
        level: f32,
    },
    SetOverlayAlpha {
        alpha: f32,
    },
    ShowPaint {
        show: bool,
    },
    /// Train the selected material synchronously for `ms` milliseconds.
    Train {
        ms: u64,
    },
    /// Let the background trainer run for `ms`, then pick up its newest
    /// model and wait for its classified slices.
    Wait {
        ms: u64,
    },
    SaveLabels {
        path: PathBuf,
    },
    LoadLabels {
        path: PathBuf,
    },
    /// All trained materials (they must share inputs), or one.
    SaveModel {
        path: PathBuf,
        #[serde(default)]
        material: Option<MaterialId>,
    },
    /// Loads a model file's materials onto this volume (training continues
    /// from them); warns about intensity or grid differences.
    LoadModel {
        path: PathBuf,
    },
    SaveSession {
        path: PathBuf,
    },
    LoadSession {
        path: PathBuf,
    },
    /// Opens another volume; materials and their models are kept (their
    /// domain-shift warnings are reported), the paint starts empty.
    OpenVolume {
        path: PathBuf,
    },
    /// Classifies another volume with a saved model and writes the certainty
    /// (one f32 channel per material) as NIfTI.
    ApplyModel {
        model: PathBuf,
        volume: PathBuf,
        output: PathBuf,
    },
    SetRenderMode {
        mode: RenderMode,
    },
    TogglePrePost,
    SetCompare {
        compare: bool,
    },
    /// Show the slicer planes in the 3-D view.
    SetSlicesIn3d {
        show: bool,
    },
    /// Turn the camera by these angles; with `over_ms` the viewer replays
    /// it as a continuous drag over that time (progressive rendering is
    /// measured on it: `ui.view3d` in the report). The core applies it at
    /// once.
    Orbit {
        d_azimuth_deg: f32,
        d_elevation_deg: f32,
        #[serde(default, skip_serializing_if = "is_zero")]
        over_ms: u64,
    },
    /// Multiply the camera distance (< 1 zooms in).
    Zoom {
        factor: f32,
    },
    PanCamera {
        dx: f32,
        dy: f32,
    },
    SetCamera {
        camera: CameraState,
    },
    SetClip {
        axis: Axis,
        clip: AxisClip,
    },
    ZoomSlicer {
        axis: Axis,
        factor: f32,
    },
    PanSlicer {
        axis: Axis,
        dx: f32,
        dy: f32,
    },
    /// Handled by the viewer (the core only reports it back).
    Screenshot {
        path: PathBuf,
    },
    /// Resize the window to `width`×`height` logical pixels (the viewer;
    /// the core does nothing). A script waits until the window has the size.
    Resize {
        width: u32,
        height: u32,
    },
}

impl Action {
    /// The JSON tag, e.g. "set_slice".
    pub fn name(&self) -> String {
        serde_json::to_value(self)
            .ok()
            .and_then(|v| v.get("action").and_then(|a| a.as_str()).map(String::from))
            .unwrap_or_else(|| "?".into())
    }
}

/// What an action did.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Done,
    /// Voxels whose label changed (0: the stroke changed nothing).
    Painted {
        voxels: usize,
    },
    Undone {
        voxels: usize,
    },
    Redone {
        voxels: usize,
    },
    MaterialAdded(MaterialId),
    MaterialDeleted {
        material: MaterialId,
        paint_erased: usize,
    },
    Trained(TrainStats),
    Saved {
        path: PathBuf,
    },
    /// A file was loaded; `warnings` are for the user (domain shift etc.).
    Loaded {
        path: PathBuf,
        warnings: Vec<String>,
    },
    Applied {
        output: PathBuf,
        voxels: usize,
        seconds: f64,
        warnings: Vec<String>,
    },
    Screenshot {
        path: PathBuf,
    },
}

fn finite(what: &str, v: f32) -> Result<f32> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(AppError::Invalid(format!("{what} {v} (must be finite)")))
    }
}

fn positive(what: &str, v: f32) -> Result<f32> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(AppError::Invalid(format!(
            "{what} {v} (must be a finite number > 0)"
        )))
    }
}

/// The learner knobs of a trained classifier.
pub(crate) fn learner_of(c: &AnyClassifier) -> Learner {
    match c {
        AnyClassifier::Mlp(m) => Learner::Mlp { hidden: m.hidden() },
        AnyClassifier::Svm(s) => Learner::Svm {
            c: s.params().c,
            gamma: match s.params().gamma {
                Gamma::Scale => None,
                Gamma::Value(g) => Some(g),
            },
        },
    }
}

impl AppState {
    /// Performs one user operation.
    pub fn apply(&mut self, action: Action) -> Result<Outcome> {
        use Action as A;
        self.check_follow_allows(&action)?;
        let outcome = match action {
            A::SetSlice { axis, slice, .. } => {
                self.set_slice(axis, slice)?;
                Outcome::Done
            }
            A::MoveSlice { axis, delta } => {
                let size = self.volume.dims()[axis.index()] as i64;
                let now = self.view.slices[axis.index()] as i64;
                self.set_slice(
                    axis,
                    (now.saturating_add(delta)).clamp(0, size - 1) as usize,
                )?;
                Outcome::Done
            }
            A::Paint {
                axis,
                slice,
                points,
                coords,
                tool,
                radius_mm,
            } => {
                let slice = slice.unwrap_or(self.view.slices[axis.index()]);
                let tool = tool.unwrap_or(self.view.brush.tool);
                let radius_mm = radius_mm.unwrap_or(self.view.brush.radius_mm);
                let points = match coords {
                    Coords::Voxel => points,
                    Coords::Mm => {
                        let s = self.volume.spacing_mm();
                        let (u, v) = axis.in_plane();
                        points.iter().map(|p| [p[0] / s[u], p[1] / s[v]]).collect()
                    }
                };
                let voxels = self.paint_polyline(axis, slice, points, tool, radius_mm)?;
                Outcome::Painted { voxels }
            }
            A::Undo => Outcome::Undone {
                voxels: self.undo(),
            },
            A::Redo => Outcome::Redone {
                voxels: self.redo(),
            },
            A::SetBrushRadius { radius_mm } => {
                if !(radius_mm.is_finite() && radius_mm >= 0.0) {
                    return Err(AppError::Invalid(format!(
                        "brush radius {radius_mm} mm (must be a finite number ≥ 0)"
                    )));
                }
                self.view.brush.radius_mm = radius_mm;
                self.dirty.session = true;
                Outcome::Done
            }
            A::ScaleBrush { factor } => {
                let f = positive("brush scale factor", factor)?;
                let r = self.view.brush.radius_mm * f;
                // Keep the radius within a voxel and the volume's extent.
                let s = self.volume.spacing_mm();
                let lo = s[0].min(s[1]).min(s[2]) * 0.5;
                let dims = self.volume.dims();
                let hi = (0..3).map(|a| dims[a] as f32 * s[a]).fold(lo, f32::max);
                self.view.brush.radius_mm = r.clamp(lo, hi);
                self.dirty.session = true;
                Outcome::Done
            }
            A::SetTool { tool } => {
                self.view.brush.tool = tool;
                Outcome::Done
            }
            A::AddMaterial { name } => Outcome::MaterialAdded(self.add_material(name)?),
            A::SelectMaterial { material } => {
                self.select_material(material)?;
                Outcome::Done
            }
            A::RenameMaterial { material, name } => {
                self.rename_material(material, name)?;
                Outcome::Done
            }
            A::RecolourMaterial { material, colour } => {
                self.recolour_material(material, colour)?;
                Outcome::Done
            }
            A::SetMaterialVisible { material, visible } => {
                self.set_material_visible(material, visible)?;
                Outcome::Done
            }
            A::DeleteMaterial { material } => {
                let paint_erased = self.delete_material(material)?;
                Outcome::MaterialDeleted {
                    material,
                    paint_erased,
                }
            }
            A::SetLearner { material, learner } => {
                let id = self.target(material)?;
                self.set_learner(id, learner)?;
                Outcome::Done
            }
            A::SetInputs {
                material,
                inputs,
                scales,
            } => {
                let id = self.target(material)?;
                let inputs = match inputs {
                    InputsArg::Flags(i) => i,
                    InputsArg::List(list) => {
                        let c = crate::features::FeatureChoice::parse(
                            &list,
                            scales.as_deref(),
                            self.volume.channels(),
                        )?;
                        self.set_features(id, c.inputs, c.bank)?;
                        return Ok(Outcome::Done);
                    }
                };
                if scales.is_some() {
                    return Err(crate::features::FeatureError::InvalidSpec(
                        "scales go with an input list naming bank groups (e.g. \"bank\")".into(),
                    )
                    .into());
                }
                self.set_inputs(id, inputs)?;
                Outcome::Done
            }
            A::SuggestInputs { tolerance, wait } => {
                self.start_input_suggestion(tolerance.unwrap_or(0.01))?;
                if wait {
                    if let Some(s) = self.input_suggestion.as_mut() {
                        s.wait();
                    }
                }
                Outcome::Done
            }
            A::ApplySuggestedInputs => {
                self.apply_input_suggestion()?;
                Outcome::Done
            }
            A::SetViewMode { axis, mode } => {
                match axis {
                    Some(a) => self.view.modes[a.index()] = mode,
                    None => self.view.modes = [mode; 3],
                }
                self.dirty.session = true;
                Outcome::Done
            }
            A::SetWindowLevel { window, level } => {
                self.view.window_level.window = positive("window", window)?;
                self.view.window_level.level = finite("level", level)?;
                self.dirty.session = true;
                Outcome::Done
            }
            A::SetOverlayAlpha { alpha } => {
                if !(0.0..=1.0).contains(&alpha) {
                    return Err(AppError::Invalid(format!(
                        "overlay alpha {alpha} (must be in [0, 1])"
                    )));
                }
                self.view.overlay_alpha = alpha;
                self.dirty.session = true;
                Outcome::Done
            }
            A::ShowPaint { show } => {
                self.view.show_paint = show;
                Outcome::Done
            }
            A::Train { ms } => Outcome::Trained(self.train_for(Duration::from_millis(ms))),
            A::Wait { ms } => {
                std::thread::sleep(Duration::from_millis(ms));
                // Then the slices for what it trained (bounded: a slice of a
                // 512² grid takes well under a second).
                self.settle(Duration::from_secs(5));
                Outcome::Trained(self.trainer.stats())
            }
            A::SaveLabels { path } => {
                self.save_labels(&path)?;
                Outcome::Saved { path }
            }
            A::LoadLabels { path } => {
                let labels = LabelVolume::load_nifti(&path, &self.volume)?;
                self.replace_labels(labels)?;
                self.dirty.labels = false;
                Outcome::Loaded {
                    path,
                    warnings: Vec::new(),
                }
            }
            A::SaveModel { path, material } => {
                self.save_model(&path, material)?;
                Outcome::Saved { path }
            }
            A::LoadModel { path } => {
                let warnings = self.load_model(&path)?;
                Outcome::Loaded { path, warnings }
            }
            A::SaveSession { path } => {
                self.save_session(&path)?;
                Outcome::Saved { path }
            }
            A::LoadSession { path } => {
                let (loaded, warnings) = AppState::load_session(&path, self.options.clone())?;
                *self = loaded;
                Outcome::Loaded { path, warnings }
            }
            A::OpenVolume { path } => {
                let warnings = self.open_volume(&path)?;
                Outcome::Loaded { path, warnings }
            }
            A::ApplyModel {
                model,
                volume,
                output,
            } => apply_model_file(&model, &volume, &output, &JobProgress::default())?,
            A::SetRenderMode { mode } => {
                self.view.render_mode = mode;
                self.dirty.session = true;
                Outcome::Done
            }
            A::TogglePrePost => {
                self.view.render_mode = match self.view.render_mode {
                    RenderMode::Pre => RenderMode::Post,
                    RenderMode::Post => RenderMode::Pre,
                };
                self.dirty.session = true;
                Outcome::Done
            }
            A::SetCompare { compare } => {
                self.view.compare = compare;
                Outcome::Done
            }
            A::SetSlicesIn3d { show } => {
                self.view.slices_in_3d = show;
                Outcome::Done
            }
            A::Orbit {
                d_azimuth_deg,
                d_elevation_deg,
                ..
            } => {
                let c = &mut self.view.camera;
                c.azimuth_deg =
                    (c.azimuth_deg + finite("azimuth", d_azimuth_deg)?).rem_euclid(360.0);
                c.elevation_deg = (c.elevation_deg + finite("elevation", d_elevation_deg)?).clamp(
                    -crate::gpu::camera::MAX_ELEVATION_DEG,
                    crate::gpu::camera::MAX_ELEVATION_DEG,
                );
                self.dirty.session = true;
                Outcome::Done
            }
            A::Zoom { factor } => {
                let f = positive("zoom factor", factor)?;
                // Inside distance 1 the eye enters the bounding sphere.
                self.view.camera.distance = (self.view.camera.distance * f).clamp(1.05, 100.0);
                self.dirty.session = true;
                Outcome::Done
            }
            A::PanCamera { dx, dy } => {
                let p = &mut self.view.camera.pan;
                p[0] += finite("pan", dx)?;
                p[1] += finite("pan", dy)?;
                self.dirty.session = true;
                Outcome::Done
            }
            A::SetCamera { camera } => {
                positive("camera distance", camera.distance)?;
                for v in [
                    camera.azimuth_deg,
                    camera.elevation_deg,
                    camera.pan[0],
                    camera.pan[1],
                ] {
                    finite("camera value", v)?;
                }
                self.view.camera = camera;
                self.dirty.session = true;
                Outcome::Done
            }
            A::SetClip { axis, clip } => {
                if !(0.0..=1.0).contains(&clip.position) {
                    return Err(AppError::Invalid(format!(
                        "cutting plane position {} (must be in [0, 1])",
                        clip.position
                    )));
                }
                self.view.clip[axis.index()] = clip;
                self.dirty.session = true;
                Outcome::Done
            }
            A::ZoomSlicer { axis, factor } => {
                let f = positive("slicer zoom factor", factor)?;
                let s = &mut self.view.slicers[axis.index()];
                s.zoom = (s.zoom * f).clamp(0.1, 64.0);
                Outcome::Done
            }
            A::PanSlicer { axis, dx, dy } => {
                let s = &mut self.view.slicers[axis.index()];
                s.pan[0] += finite("pan", dx)?;
                s.pan[1] += finite("pan", dy)?;
                Outcome::Done
            }
            A::Screenshot { path } => Outcome::Screenshot { path },
            A::Resize { width, height } => {
                if width == 0 || height == 0 || width > 16384 || height > 16384 {
                    return Err(AppError::Invalid(format!(
                        "window size {width}x{height} (each side must be 1 to 16384)"
                    )));
                }
                Outcome::Done
            }
        };
        Ok(outcome)
    }

    fn target(&self, material: Option<MaterialId>) -> Result<MaterialId> {
        match material {
            Some(id) => self
                .material(id)
                .map(|m| m.id)
                .ok_or(AppError::NoMaterial(id.0)),
            None => self.view.selected.ok_or(AppError::NoSelection),
        }
    }

    /// Saves the paint as NIfTI (atomically) on the volume's grid.
    pub fn save_labels(&mut self, path: &Path) -> Result<()> {
        self.labels().save_nifti(path, &self.volume)?;
        self.dirty.labels = false;
        Ok(())
    }

    /// The model file of all trained materials (`only`: of that one).
    pub fn model_file(&self, only: Option<MaterialId>) -> Result<ModelFile> {
        let chosen: Vec<(&super::Material, &TrainedModel)> = self
            .materials
            .iter()
            .filter(|m| only.is_none_or(|id| m.id == id))
            .filter_map(|m| m.model.as_ref().map(|t| (m, t)))
            .collect();
        if let Some(id) = only {
            self.material(id).ok_or(AppError::NoMaterial(id.0))?;
        }
        let Some(&(_, first)) = chosen.first() else {
            return Err(AppError::NothingTrained);
        };
        if chosen.iter().any(|(_, t)| *t.spec != *first.spec) {
            let names: Vec<String> = chosen
                .iter()
                .map(|(m, _)| format!("'{}'", m.name))
                .collect();
            return Err(AppError::MixedInputs(names.join(", ")));
        }
        let materials = chosen
            .iter()
            .map(|(m, t)| MaterialModel {
                name: m.name.clone(),
                label: m.id.label(),
                colour: m.colour,
                classifier: (*t.classifier).clone(),
                samples_in: t.stats.samples_in,
                samples_out: t.stats.samples_out,
                training_seconds: t.stats.train_seconds,
            })
            .collect();
        let path = match &self.source {
            super::VolumeSource::File { path } | super::VolumeSource::Zarr { path, .. } => {
                Some(path.as_path())
            }
            super::VolumeSource::Phantom { .. } => None,
        };
        let file = ModelFile::new(
            (*first.spec).clone(),
            materials,
            SourceInfo::of(&self.volume, path),
        );
        file.validate()?;
        Ok(file)
    }

    /// What the 3-D view composites: the visible trained materials whose
    /// features match the selected material's (or, without a trained
    /// selection, the first visible trained one's); None when nothing
    /// visible is trained. Materials with other inputs are left out (one
    /// model file, one feature set).
    pub fn render_model(&self) -> Option<ModelFile> {
        let trained = |m: &&super::Material| m.visible && m.model.is_some();
        let anchor = self
            .selected()
            .filter(trained)
            .or_else(|| self.materials.iter().find(trained))?;
        let spec = &anchor.model.as_ref()?.spec;
        let mut file = self.model_file(Some(anchor.id)).ok()?;
        file.materials = self
            .materials
            .iter()
            .filter(trained)
            .filter(|m| m.model.as_ref().is_some_and(|t| *t.spec == **spec))
            .filter_map(|m| self.model_file(Some(m.id)).ok())
            .flat_map(|f| f.materials)
            .collect();
        file.validate().ok()?;
        Some(file)
    }

    /// Writes the model file atomically.
    pub fn save_model(&mut self, path: &Path, only: Option<MaterialId>) -> Result<()> {
        self.model_file(only)?.save(path)?;
        if only.is_none() || self.materials.iter().filter(|m| m.model.is_some()).count() == 1 {
            self.dirty.models = false;
        }
        Ok(())
    }

    /// Loads a model file's materials (replacing materials with the same
    /// label), seeds the trainer with them, and returns the warnings about
    /// applying it to this volume.
    /// Normalisation as `classify --normalise auto`: percentile when this
    /// volume's intensities differ from the training volume's.
    pub fn load_model(&mut self, path: &Path) -> Result<Vec<String>> {
        let mut file = ModelFile::load(path)?;
        let mut warnings: Vec<String> = file
            .check_volume(&self.volume)?
            .iter()
            .map(ToString::to_string)
            .collect();
        let (spec, percentile) = file.spec_for_stats(
            self.volume.all_stats(),
            crate::classify::model::NormaliseMode::Auto,
        );
        if percentile {
            warnings.push(AUTO_PERCENTILE_NOTE.to_string());
            file.features = spec;
        }
        self.install_models(&file);
        self.dirty.models = false;
        Ok(warnings)
    }

    pub(crate) fn install_models(&mut self, file: &ModelFile) {
        let spec = Arc::new(file.features.clone());
        // The model's bank stays fitted as trained: later training on this
        // volume with the same choice keeps its normalisation.
        if let Some(fitted) = &file.features.bank {
            let mut choice = fitted.clone();
            choice.norm.clear();
            let vol_id = self.volume.content_id();
            self.fitted_banks
                .retain(|(v, c, _)| *v == vol_id && *c != choice);
            self.fitted_banks.push((vol_id, choice, fitted.clone()));
        }
        let mut last = None;
        for mm in &file.materials {
            let id = MaterialId(mm.label - 1);
            if self.material(id).is_none() {
                self.insert_material(id, Some(mm.name.clone()));
            }
            let learner = learner_of(&mm.classifier);
            if let Ok(m) = self.material_mut(id) {
                m.name = mm.name.clone();
                m.colour = mm.colour;
                m.learner = learner.clone();
                m.inputs = file.features.inputs;
                m.bank = file.features.bank.clone().map(|mut b| {
                    b.norm.clear();
                    b
                });
                m.model = Some(TrainedModel {
                    classifier: Arc::new(weights_only(&mm.classifier)),
                    spec: Arc::clone(&spec),
                    generation: 0,
                    stats: TrainStats {
                        material: Some(id),
                        samples_in: mm.samples_in,
                        samples_out: mm.samples_out,
                        samples: mm.samples_in + mm.samples_out,
                        train_seconds: mm.training_seconds,
                        ..TrainStats::default()
                    },
                });
            }
            self.trainer
                .seed(id, mm.classifier.clone(), file.features.clone(), learner);
            last = Some(id);
        }
        if self.view.selected.is_none() {
            self.view.selected = last;
        }
        self.submitted = None;
        self.dirty.session = true;
        self.submit_training();
        self.reclassify_all();
    }

    /// Switches to another volume: the paint starts empty, materials and
    /// their models stay (with domain-shift warnings per model).
    pub fn open_volume(&mut self, path: &Path) -> Result<Vec<String>> {
        let source = super::VolumeSource::for_path(path)?;
        let volume = source.load()?;
        self.open_loaded_volume(source, volume)
    }

    /// Reads the volume at `path` on a worker thread with progress; hand
    /// the result to [`AppState::open_loaded_volume`] (the viewer's open).
    pub fn start_open_volume(path: PathBuf) -> Job<(super::VolumeSource, Volume)> {
        let what = format!("opening {}", path.display());
        Job::spawn(what, move |progress| {
            progress.set_stage("looking at the file", 0);
            let source = super::VolumeSource::for_path(&path)?;
            let volume = source.load_with(progress)?;
            Ok((source, volume))
        })
    }

    /// [`AppState::open_volume`] for a volume already read.
    pub fn open_loaded_volume(
        &mut self,
        source: super::VolumeSource,
        volume: Volume,
    ) -> Result<Vec<String>> {
        let mut warnings = Vec::new();
        let mut next = AppState::new(volume, source, self.options.clone())?;
        next.materials.clear();
        next.view.selected = None;
        for m in &self.materials {
            let mut m = m.clone();
            if let Some(t) = &m.model {
                if let Err(e) = t.spec.check_volume(&next.volume) {
                    warnings.push(format!("material '{}': {e} (its model is dropped)", m.name));
                    m.model = None;
                } else if let Ok(file) = self.model_file(Some(m.id)) {
                    warnings.extend(
                        file.check_volume(&next.volume)
                            .unwrap_or_default()
                            .iter()
                            .map(|w| format!("material '{}': {w}", m.name)),
                    );
                    next.trainer.seed(
                        m.id,
                        (*t.classifier).clone(),
                        (*t.spec).clone(),
                        m.learner.clone(),
                    );
                }
            }
            if inputs_fit(&next.volume, m.inputs) {
                next.materials.push(m);
            } else {
                warnings.push(format!(
                    "material '{}': its inputs do not fit this volume's channels; reset to all inputs",
                    m.name
                ));
                m.inputs = Inputs::all(next.volume.channels());
                m.model = None;
                next.materials.push(m);
            }
        }
        next.view.selected = self.view.selected.filter(|id| next.material(*id).is_some());
        if next.view.selected.is_none() {
            next.view.selected = next.materials.last().map(|m| m.id);
        }
        if next.materials.is_empty() {
            next.add_material(None)?;
        }
        next.dirty.session = true;
        next.dirty.models = self.dirty.models;
        next.submit_training();
        next.reclassify_all();
        *self = next;
        Ok(warnings)
    }
}

fn inputs_fit(volume: &Volume, inputs: Inputs) -> bool {
    crate::features::FeatureSpec::for_volume(volume, inputs).is_ok()
}

/// Classifies `volume_path` with the model at `model_path` on a worker
/// thread, with progress (voxels classified per material) and cancel; the
/// outcome is [`Outcome::Applied`] with the model's domain-shift warnings.
pub fn start_apply_model(model: PathBuf, volume: PathBuf, output: PathBuf) -> Job<Outcome> {
    let what = format!("applying {} to {}", model.display(), volume.display());
    Job::spawn(what, move |progress| {
        apply_model_file(&model, &volume, &output, progress)
    })
}

/// What the app says when `auto` normalisation switched to percentiles.
const AUTO_PERCENTILE_NOTE: &str = "normalise auto: applied this volume's own percentile normalisation (its intensities differ from the training volume's by more than 10 % of its range)";

/// Classifies `volume_path` with the model at `model_path`; writes one f32
/// certainty channel per material to `output` (NIfTI).
fn apply_model_file(
    model_path: &Path,
    volume_path: &Path,
    output: &Path,
    progress: &JobProgress,
) -> Result<Outcome> {
    let start = Instant::now();
    progress.set_stage("reading the model", 0);
    let file = ModelFile::load(model_path)?;
    let volume = super::VolumeSource::File {
        path: volume_path.to_path_buf(),
    }
    .load_with(progress)?;
    let mut warnings: Vec<String> = file
        .check_volume(&volume)?
        .iter()
        .map(ToString::to_string)
        .collect();
    let (spec, percentile) = file.spec_for_stats(
        volume.all_stats(),
        crate::classify::model::NormaliseMode::Auto,
    );
    if percentile {
        warnings.push(AUTO_PERCENTILE_NOTE.to_string());
    }
    if spec.bank.is_some() {
        // Filtered once; every material reads the cached planes.
        progress.set_stage("computing the feature bank", 0);
        crate::features::BankPlanes::for_volume(&spec, &volume)?;
    }
    progress.check()?;
    let n = file.materials.len();
    let mut channels = Vec::with_capacity(n);
    for (i, m) in file.materials.iter().enumerate() {
        progress.set_stage(
            format!("classifying '{}' ({} of {n})", m.name, i + 1),
            volume.voxel_count() as u64,
        );
        let certainty =
            classify_volume_observed(m.classifier.as_classifier(), &spec, &volume, &|v| {
                progress.advance(v as u64);
                !progress.cancelled()
            })?;
        progress.check()?;
        channels.push(certainty);
    }
    progress.set_stage(format!("writing {}", output.display()), 0);
    let refs: Vec<&[f32]> = channels.iter().map(Vec::as_slice).collect();
    crate::volume::nifti::write_certainty(
        output,
        volume.dims(),
        volume.spacing_mm(),
        volume.world_from_voxel(),
        &refs,
        crate::volume::nifti::CertaintyDtype::for_path(output),
    )?;
    Ok(Outcome::Applied {
        output: output.to_path_buf(),
        voxels: volume.voxel_count(),
        seconds: start.elapsed().as_secs_f64(),
        warnings,
    })
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}
