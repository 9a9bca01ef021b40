//! Session files (volume + labels + materials with their models + view)
//! and the autosave / recovery that makes sure nothing painted or trained
//! is lost.
//!
//! A session is two files written atomically, labels first: the paint as
//! NIfTI next to the session (`NAME.labels.nii.gz` for `NAME.json`), then the
//! JSON document, which names the labels file relative to its own folder:
//! ```json
//! { "format": "volpaint-session", "version": 1, "saved_unix_s": 1765000000,
//!   "volume": { "kind": "file", "path": "/data/head.nii.gz" },
//!   "labels": "head.session.labels.nii.gz",
//!   "materials": [ { "id": 1, "name": "brain", "colour": [1, 0.171, 0.448], "visible": true,
//!                    "learner": { "kind": "mlp", "hidden": 8 }, "inputs": { ... },
//!                    "model": { "features": { ... }, "classifier": { "kind": "mlp", ... } } } ],
//!   "view": { "slices": [64, 64, 64], ... } }
//! ```
//! Models are embedded (a session is one self-contained document plus the
//! labels); `volpaint classify` takes model files, which [`super::Action::SaveModel`] writes.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use super::action::learner_of;
use super::state::{
    absolute, AppOptions, AppState, Learner, Material, MaterialId, TrainedModel, ViewState,
    VolumeSource,
};
use super::trainer::{weights_only, TrainStats};
use super::{AppError, Result};
use crate::classify::model::AnyClassifier;
use crate::features::{FeatureSpec, Inputs};
use crate::paint::LabelVolume;
use crate::volume::Volume;

pub const SESSION_FORMAT: &str = "volpaint-session";
pub const SESSION_VERSION: u32 = 1;
/// Session files larger than this are refused before parsing (models are
/// embedded; the model file's own limit is 64 MiB per file).
const MAX_SESSION_BYTES: u64 = 256 << 20;

/// A material's trained classifier inside a session.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EmbeddedModel {
    pub features: FeatureSpec,
    pub classifier: AnyClassifier,
    #[serde(default)]
    pub samples_in: usize,
    #[serde(default)]
    pub samples_out: usize,
    #[serde(default)]
    pub training_seconds: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MaterialRecord {
    pub id: MaterialId,
    pub name: String,
    pub colour: [f32; 3],
    pub visible: bool,
    pub learner: Learner,
    pub inputs: Inputs,
    /// The material's feature-bank choice (groups and scales).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bank: Option<crate::features::BankSpec>,
    #[serde(default)]
    pub model: Option<EmbeddedModel>,
}

/// The session document.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SessionFile {
    pub format: String,
    pub version: u32,
    pub saved_unix_s: u64,
    pub volume: VolumeSource,
    /// Labels NIfTI, relative to the session file's folder (or absolute).
    pub labels: Option<PathBuf>,
    pub materials: Vec<MaterialRecord>,
    #[serde(default)]
    pub view: ViewState,
}

fn unix_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

fn session_err(path: &Path, reason: impl Into<String>) -> AppError {
    AppError::Session {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// `dir/NAME.labels.nii.gz` for `dir/NAME.json` (or `dir/NAME`).
fn labels_path_for(session: &Path) -> PathBuf {
    let name = session
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "session".into());
    let stem = name.strip_suffix(".json").unwrap_or(&name);
    session.with_file_name(format!("{stem}.labels.nii.gz"))
}

impl SessionFile {
    pub fn from_json(text: &str, path: &Path) -> Result<SessionFile> {
        #[derive(Deserialize)]
        struct Header {
            format: String,
            version: u32,
        }
        let header: Header =
            serde_json::from_str(text).map_err(|e| session_err(path, e.to_string()))?;
        if header.format != SESSION_FORMAT {
            return Err(session_err(
                path,
                format!("format is '{}', expected '{SESSION_FORMAT}'", header.format),
            ));
        }
        if header.version > SESSION_VERSION {
            return Err(session_err(
                path,
                format!(
                    "session version {} is newer than this volpaint understands ({SESSION_VERSION})",
                    header.version
                ),
            ));
        }
        serde_json::from_str(text).map_err(|e| session_err(path, e.to_string()))
    }

    pub fn load(path: &Path) -> Result<SessionFile> {
        let io = |source| AppError::Io {
            path: path.to_path_buf(),
            source,
        };
        let bytes = std::fs::metadata(path).map_err(io)?.len();
        if bytes > MAX_SESSION_BYTES {
            return Err(session_err(
                path,
                format!("{bytes} bytes, over the {MAX_SESSION_BYTES}-byte limit"),
            ));
        }
        let text = std::fs::read_to_string(path).map_err(io)?;
        SessionFile::from_json(&text, path)
    }

    /// The labels file's path, resolved against the session's folder.
    pub fn labels_path(&self, session_path: &Path) -> Option<PathBuf> {
        self.labels.as_ref().map(|l| {
            if l.is_absolute() {
                l.clone()
            } else {
                session_path.parent().unwrap_or(Path::new(".")).join(l)
            }
        })
    }
}

impl AppState {
    /// The session document of the current state (labels file named
    /// `labels`, relative to the session's folder).
    pub fn session_file(&self, labels: Option<PathBuf>) -> SessionFile {
        SessionFile {
            format: SESSION_FORMAT.into(),
            version: SESSION_VERSION,
            saved_unix_s: unix_now(),
            volume: self.source.clone(),
            labels,
            materials: self
                .materials
                .iter()
                .map(|m| MaterialRecord {
                    id: m.id,
                    name: m.name.clone(),
                    colour: m.colour,
                    visible: m.visible,
                    learner: m.learner.clone(),
                    inputs: m.inputs,
                    bank: m.bank.clone(),
                    model: m.model.as_ref().map(|t| EmbeddedModel {
                        features: (*t.spec).clone(),
                        classifier: (*t.classifier).clone(),
                        samples_in: t.stats.samples_in,
                        samples_out: t.stats.samples_out,
                        training_seconds: t.stats.train_seconds,
                    }),
                })
                .collect(),
            view: self.view.clone(),
        }
    }

    /// Writes labels, then the session document, each atomically.
    fn write_session_files(&self, path: &Path) -> Result<()> {
        let labels_path = labels_path_for(path);
        let doc = self.session_file(labels_path.file_name().map(PathBuf::from));
        write_session(path, self.labels(), &self.volume, &doc)
    }

    /// Saves the session (and its labels next to it); everything counts
    /// as saved afterwards.
    pub fn save_session(&mut self, path: &Path) -> Result<()> {
        self.write_session_files(path)?;
        self.dirty = Default::default();
        self.session_path = Some(absolute(path));
        Ok(())
    }

    /// Opens a session: reloads (or regenerates) the volume, the paint,
    /// the materials with their models (training continues from them) and
    /// the view. Warnings are for the user (e.g. a missing labels file).
    pub fn load_session(path: &Path, options: AppOptions) -> Result<(AppState, Vec<String>)> {
        let doc = SessionFile::load(path)?;
        let mut warnings = Vec::new();
        let source = match &doc.volume {
            VolumeSource::File { path: p } if p.is_relative() => VolumeSource::File {
                path: path.parent().unwrap_or(Path::new(".")).join(p),
            },
            VolumeSource::Zarr { path: p, level } if p.is_relative() => VolumeSource::Zarr {
                path: path.parent().unwrap_or(Path::new(".")).join(p),
                level: *level,
            },
            other => other.clone(),
        };
        let volume = source.load()?;
        let mut app = AppState::new(volume, source, options)?;
        app.materials.clear();
        app.view.selected = None;
        for r in &doc.materials {
            if r.id.0 == 0 || r.id.0 > MaterialId::MAX || app.material(r.id).is_some() {
                return Err(session_err(
                    path,
                    format!("invalid or repeated material id {}", r.id.0),
                ));
            }
            let model = match &r.model {
                Some(em) => match em.features.check_volume(&app.volume) {
                    Ok(()) if em.classifier.as_classifier().n_inputs() == em.features.len() => {
                        app.trainer.seed(
                            r.id,
                            em.classifier.clone(),
                            em.features.clone(),
                            learner_of(&em.classifier),
                        );
                        Some(TrainedModel {
                            classifier: Arc::new(weights_only(&em.classifier)),
                            spec: Arc::new(em.features.clone()),
                            generation: 0,
                            stats: TrainStats {
                                material: Some(r.id),
                                samples: em.samples_in + em.samples_out,
                                samples_in: em.samples_in,
                                samples_out: em.samples_out,
                                train_seconds: em.training_seconds,
                                ..TrainStats::default()
                            },
                        })
                    }
                    Ok(()) => {
                        warnings.push(format!(
                            "material '{}': its classifier does not match its features; dropped",
                            r.name
                        ));
                        None
                    }
                    Err(e) => {
                        warnings.push(format!("material '{}': {e}; model dropped", r.name));
                        None
                    }
                },
                None => None,
            };
            // A bank choice from the file is re-checked (groups, scales).
            let bank = match &r.bank {
                Some(b) => match crate::features::BankSpec::new(&b.groups, &b.scales_mm) {
                    Ok(b) => Some(b),
                    Err(e) => {
                        warnings.push(format!(
                            "material '{}': its feature bank is not usable ({e}); using the paper's inputs",
                            r.name
                        ));
                        None
                    }
                },
                None => None,
            };
            // An embedded model's fitted bank serves later training too.
            if let (Some(choice), Some(m)) = (&bank, &model) {
                if let Some(fitted) = &m.spec.bank {
                    let vol_id = app.volume.content_id();
                    app.fitted_banks
                        .retain(|(v, c, _)| *v == vol_id && c != choice);
                    app.fitted_banks
                        .push((vol_id, choice.clone(), fitted.clone()));
                }
            }
            let at = app.materials.partition_point(|m| m.id < r.id);
            app.materials.insert(
                at,
                Material {
                    id: r.id,
                    name: r.name.clone(),
                    colour: r.colour.map(|c| {
                        if c.is_finite() {
                            c.clamp(0.0, 1.0)
                        } else {
                            0.5
                        }
                    }),
                    visible: r.visible,
                    learner: r.learner.clone(),
                    inputs: r.inputs,
                    bank,
                    model,
                },
            );
        }
        if let Some(lp) = doc.labels_path(path) {
            if lp.exists() {
                let labels = LabelVolume::load_nifti(&lp, &app.volume)?;
                app.replace_labels(labels)?;
            } else {
                warnings.push(format!(
                    "labels file {} is missing: the session opens without paint",
                    lp.display()
                ));
            }
        }
        let dims = app.volume.dims();
        let mut view = doc.view.clone();
        for (s, d) in view.slices.iter_mut().zip(dims) {
            *s = (*s).min(d - 1);
        }
        view.selected = view
            .selected
            .filter(|id| app.material(*id).is_some())
            .or_else(|| app.materials.last().map(|m| m.id));
        app.view = view;
        if app.materials.is_empty() {
            app.add_material(None)?;
        }
        app.dirty = Default::default();
        app.autosave_pending = false;
        app.session_path = Some(absolute(path));
        app.submitted = None;
        app.submit_training();
        app.reclassify_all();
        Ok((app, warnings))
    }

    // ---- autosave and recovery ---------------------------------------------

    /// The folder autosaves go to.
    pub fn recovery_dir(&self) -> PathBuf {
        self.options
            .recovery_dir
            .clone()
            .unwrap_or_else(default_recovery_dir)
    }

    /// This process's autosave file (one per process and volume, so two
    /// viewers never overwrite each other's recovery).
    pub fn recovery_path(&self) -> PathBuf {
        let name: String = self
            .source
            .display_name()
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' {
                    c
                } else {
                    '_'
                }
            })
            .take(48)
            .collect();
        self.recovery_dir().join(format!(
            "{name}-{}-{}{RECOVERY_SUFFIX}",
            std::process::id(),
            self.started_unix_s
        ))
    }

    /// Writes paint, materials and models to the recovery file when
    /// something changed and the interval has passed since the last
    /// autosave; returns the file, if one is written. With background
    /// training (the viewer) the file is written on a thread from a copy of
    /// the paint, so the frame only pays for the copy; an error of that
    /// write is returned by the next call (which then retries).
    pub fn maybe_autosave(&mut self, now: Instant) -> Result<Option<PathBuf>> {
        if self.autosave_job.as_ref().is_some_and(|j| j.is_finished()) {
            self.finish_autosave()?;
        }
        if !self.options.autosave
            || !self.autosave_pending
            || self.autosave_job.is_some()
            || now.saturating_duration_since(self.last_autosave) < self.options.autosave_interval
        {
            return Ok(None);
        }
        if !self.options.background_training {
            return self.autosave_now().map(Some);
        }
        let path = self.recovery_path();
        let dir = self.recovery_dir();
        let labels = self.labels().clone();
        let volume = Arc::clone(&self.volume);
        let doc = self.session_file(labels_path_for(&path).file_name().map(PathBuf::from));
        let target = path.clone();
        let job = std::thread::Builder::new()
            .name("volpaint-autosave".into())
            .spawn(move || {
                super::priority::lower_current_thread_priority();
                std::fs::create_dir_all(&dir).map_err(|source| AppError::Io {
                    path: dir.clone(),
                    source,
                })?;
                write_session(&target, &labels, &volume, &doc).map(|()| target)
            })
            .map_err(|source| AppError::Io {
                path: path.clone(),
                source,
            })?;
        self.autosave_job = Some(job);
        self.last_autosave = now;
        self.autosave_pending = false;
        Ok(Some(path))
    }

    /// Waits for an autosave in progress; its file, or its error (the
    /// changes then count as not autosaved, so the next call retries).
    pub fn finish_autosave(&mut self) -> Result<Option<PathBuf>> {
        let Some(job) = self.autosave_job.take() else {
            return Ok(None);
        };
        let result = job
            .join()
            .unwrap_or_else(|_| Err(AppError::Invalid("the autosave thread panicked".into())));
        if result.is_err() {
            self.autosave_pending = true;
        }
        result.map(Some)
    }

    /// Writes the recovery file now, on this thread.
    pub fn autosave_now(&mut self) -> Result<PathBuf> {
        // An older write in flight must not land after this one.
        let _ = self.finish_autosave();
        let path = self.recovery_path();
        let dir = self.recovery_dir();
        std::fs::create_dir_all(&dir).map_err(|source| AppError::Io {
            path: dir.clone(),
            source,
        })?;
        self.write_session_files(&path)?;
        self.last_autosave = Instant::now();
        self.autosave_pending = false;
        Ok(path)
    }

    /// Deletes this process's recovery files and the one this state was
    /// restored from (call after a clean save-and-quit).
    pub fn discard_recovery(&mut self) {
        // A write in flight would bring the file back after the removal.
        if let Err(e) = self.finish_autosave() {
            tracing::warn!("autosave failed: {e}");
        }
        let mut paths = vec![self.recovery_path()];
        paths.extend(self.restored_from.take());
        for p in paths {
            remove_session_files(&p);
        }
    }
}

const RECOVERY_SUFFIX: &str = ".autosave.json";

/// Writes `labels` next to `path` (see [`labels_path_for`]), then `doc` to
/// `path`, each atomically: a crash between the two leaves the previous
/// session document, which names a labels file that is complete.
fn write_session(
    path: &Path,
    labels: &LabelVolume,
    volume: &Volume,
    doc: &SessionFile,
) -> Result<()> {
    labels.save_nifti(&labels_path_for(path), volume)?;
    let json = serde_json::to_string_pretty(doc)
        .map_err(|e| session_err(path, format!("cannot serialise: {e}")))?;
    crate::volume::write_atomic(path, json.as_bytes()).map_err(|source| AppError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn remove_session_files(session: &Path) {
    for p in [labels_path_for(session), session.to_path_buf()] {
        match std::fs::remove_file(&p) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => tracing::warn!("cannot remove {}: {e}", p.display()),
        }
    }
}

/// `$VOLPAINT_RECOVERY_DIR`, else `$XDG_STATE_HOME/volpaint/recovery`, else
/// `~/.local/state/volpaint/recovery`, else the temporary folder's
/// `volpaint-recovery`.
pub fn default_recovery_dir() -> PathBuf {
    let env = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    if let Some(d) = env("VOLPAINT_RECOVERY_DIR") {
        return d;
    }
    if let Some(d) = env("XDG_STATE_HOME") {
        return d.join("volpaint").join("recovery");
    }
    if let Some(h) = env("HOME") {
        return h.join(".local/state/volpaint/recovery");
    }
    std::env::temp_dir().join("volpaint-recovery")
}

/// An autosave left behind by a session that did not quit cleanly.
#[derive(Debug, Clone, PartialEq)]
pub struct RecoveryEntry {
    pub session_path: PathBuf,
    pub volume: VolumeSource,
    pub saved_unix_s: u64,
    pub materials: Vec<String>,
}

impl RecoveryEntry {
    /// Reopens it. The restored state counts as unsaved (it only lives in
    /// the recovery folder); its file is removed by
    /// [`AppState::discard_recovery`].
    pub fn restore(&self, options: AppOptions) -> Result<(AppState, Vec<String>)> {
        let (mut app, warnings) = AppState::load_session(&self.session_path, options)?;
        app.dirty.labels = app.labels().painted_count() > 0;
        app.dirty.models = app.materials.iter().any(|m| m.model.is_some());
        app.dirty.session = true;
        app.autosave_pending = true;
        app.session_path = None;
        app.restored_from = Some(self.session_path.clone());
        Ok((app, warnings))
    }

    /// Deletes it (the user declined to restore).
    pub fn discard(&self) {
        remove_session_files(&self.session_path);
    }
}

/// Finding autosaves at start.
pub struct Recovery;

impl Recovery {
    /// Autosaves in `dir` (None: [`default_recovery_dir`]), newest first.
    /// Unreadable entries are skipped (logged).
    pub fn find(dir: Option<&Path>) -> Vec<RecoveryEntry> {
        let dir = dir.map_or_else(default_recovery_dir, Path::to_path_buf);
        let Ok(entries) = std::fs::read_dir(&dir) else {
            return Vec::new();
        };
        let mut found: Vec<RecoveryEntry> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .is_some_and(|n| n.to_string_lossy().ends_with(RECOVERY_SUFFIX))
            })
            .filter_map(|p| match SessionFile::load(&p) {
                Ok(doc) => Some(RecoveryEntry {
                    volume: doc.volume,
                    saved_unix_s: doc.saved_unix_s,
                    materials: doc.materials.iter().map(|m| m.name.clone()).collect(),
                    session_path: p,
                }),
                Err(e) => {
                    tracing::warn!("skipping recovery file: {e}");
                    None
                }
            })
            .collect();
        found.sort_by_key(|e| std::cmp::Reverse(e.saved_unix_s));
        found
    }
}
