//! The model file: a versioned JSON document holding, per material, a trained
//! classifier, plus the FeatureSpec (inputs, order, normalisation) and the
//! provenance needed to judge whether it applies to another volume.
//!
//! ```json
//! { "format": "volpaint-model", "version": 1,
//!   "features": { ...FeatureSpec... },
//!   "materials": [ { "name": "brain", "label": 2, "colour": [1.0, 0.4, 0.7],
//!                    "classifier": { "kind": "mlp", ... } } ],
//!   "provenance": { "crate_version": "0.1.0", "source": { "dims": [...], ... } } }
//! ```
//! Floats are written with round-trip precision (serde_json `float_roundtrip`).

use std::path::Path;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::mlp::Mlp;
use super::svm::Svm;
use super::{Classifier, TrainReport, TrainingSet};
use crate::features::{ChannelNorm, FeatureSpec};
use crate::volume::{IntensityStats, Volume};

pub const FORMAT: &str = "volpaint-model";
/// 2: the feature spec may carry a multi-scale `bank`. 3: it may carry a
/// `position_weight` (written only when it is not 1). Files of versions 1
/// and 2 load unchanged and classify as before (weight 1).
pub const VERSION: u32 = 3;

/// A model file larger than this is refused before parsing (a corrupt or
/// hostile file must not exhaust memory). 64 MiB holds ~1M SVs of 11 floats.
pub const MAX_MODEL_BYTES: u64 = 64 << 20;

#[derive(Debug, Error)]
pub enum ModelError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a volpaint model file: {reason}")]
    Parse { path: String, reason: String },
    #[error(
        "{path}: model format version {found} is newer than this volpaint understands ({VERSION})"
    )]
    Version { path: String, found: u32 },
    #[error("{path}: model file is {bytes} bytes, over the {MAX_MODEL_BYTES}-byte limit")]
    TooLarge { path: String, bytes: u64 },
    #[error("inconsistent model: {0}")]
    Inconsistent(String),
    #[error("{0}")]
    Unsupported(String),
    #[error(transparent)]
    Features(#[from] crate::features::FeatureError),
}

/// Either learner, so one file format and one renderer serve both.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum AnyClassifier {
    Mlp(Mlp),
    Svm(Svm),
}

impl AnyClassifier {
    pub fn kind_name(&self) -> &'static str {
        match self {
            AnyClassifier::Mlp(_) => "mlp",
            AnyClassifier::Svm(_) => "svm",
        }
    }
    pub fn as_classifier(&self) -> &dyn Classifier {
        match self {
            AnyClassifier::Mlp(m) => m,
            AnyClassifier::Svm(s) => s,
        }
    }
    pub fn as_classifier_mut(&mut self) -> &mut dyn Classifier {
        match self {
            AnyClassifier::Mlp(m) => m,
            AnyClassifier::Svm(s) => s,
        }
    }
    /// One line describing the learner's size.
    pub fn summary(&self) -> String {
        match self {
            AnyClassifier::Mlp(m) => format!("MLP {}-{}-1", m.n_inputs(), m.hidden()),
            AnyClassifier::Svm(s) => format!(
                "RBF-SVM, {} support vectors, gamma {:.4e}",
                s.model().n_support(),
                s.model().gamma()
            ),
        }
    }
}

impl Classifier for AnyClassifier {
    fn n_inputs(&self) -> usize {
        self.as_classifier().n_inputs()
    }
    fn predict_one(&self, x: &[f32]) -> f32 {
        self.as_classifier().predict_one(x)
    }
    fn predict_soa(&self, x: &[f32], n: usize, out: &mut [f32]) {
        self.as_classifier().predict_soa(x, n, out)
    }
    fn train_step(&mut self, set: &TrainingSet, budget: Duration) -> TrainReport {
        self.as_classifier_mut().train_step(set, budget)
    }
    fn train(&mut self, set: &TrainingSet) -> TrainReport {
        self.as_classifier_mut().train(set)
    }
}

/// One material: its paint label, display name/colour, and its classifier.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MaterialModel {
    pub name: String,
    /// Paint label of this material in the label volume (≥ 2).
    pub label: u8,
    /// Linear RGB in [0, 1] used by the renderer.
    pub colour: [f32; 3],
    pub classifier: AnyClassifier,
    pub samples_in: usize,
    pub samples_out: usize,
    pub training_seconds: f64,
}

/// Geometry and statistics of the volume the model was trained on.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SourceInfo {
    pub path: Option<String>,
    pub dims: [usize; 3],
    pub spacing_mm: [f32; 3],
    /// Column-major 4×4.
    pub world_from_voxel: [f64; 16],
    pub stats: Vec<IntensityStats>,
}

impl SourceInfo {
    pub fn of(volume: &Volume, path: Option<&Path>) -> SourceInfo {
        SourceInfo {
            path: path.map(|p| p.display().to_string()),
            dims: volume.dims(),
            spacing_mm: volume.spacing_mm(),
            world_from_voxel: volume.world_from_voxel().to_cols_array(),
            stats: volume.all_stats().to_vec(),
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Provenance {
    pub crate_version: String,
    /// Seconds since the Unix epoch when the file was written.
    pub created_unix_s: u64,
    pub source: SourceInfo,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelFile {
    pub format: String,
    pub version: u32,
    pub features: FeatureSpec,
    pub materials: Vec<MaterialModel>,
    pub provenance: Provenance,
}

/// How a model's intensity normalisation meets a new volume.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum NormaliseMode {
    /// The training volume's normalisation, as recorded.
    Trained,
    /// The new volume's own 1st/99th percentiles.
    Percentile,
    /// Percentile where the statistics differ from the training volume's
    /// by more than [`AUTO_SHIFT_FRACTION`] of its range, else trained.
    #[default]
    Auto,
}

/// A percentile shift beyond this fraction of the trained 1st–99th
/// percentile range counts as a different intensity scale.
pub const AUTO_SHIFT_FRACTION: f64 = 0.1;

/// Something the user should know before applying a model to a volume.
#[derive(Debug, Clone, PartialEq)]
pub enum ApplyWarning {
    /// The volume's 1st–99th percentile range differs from the training
    /// volume's by more than 10 % of the training range.
    IntensityShift {
        channel: usize,
        trained: (f64, f64),
        found: (f64, f64),
    },
    /// Position inputs in grid coordinates on a grid of other dims.
    PositionOnOtherGrid {
        trained: [usize; 3],
        found: [usize; 3],
    },
}

impl std::fmt::Display for ApplyWarning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ApplyWarning::IntensityShift { channel, trained, found } => write!(
                f,
                "intensity statistics differ from the training volume (channel {channel}: 1st-99th percentile {:.4}..{:.4} here, {:.4}..{:.4} when trained); percentile normalisation (classify --normalise percentile) maps this volume's range onto the trained one",
                found.0, found.1, trained.0, trained.1
            ),
            ApplyWarning::PositionOnOtherGrid { trained, found } => write!(
                f,
                "the model uses position inputs and was trained on a {}x{}x{} grid, this volume is {}x{}x{}: positions will not correspond (train without position for reuse across scans)",
                trained[0], trained[1], trained[2], found[0], found[1], found[2]
            ),
        }
    }
}

/// The checks every set of materials must pass, wherever it came from (a
/// model file, or weights received over the network): at least one material,
/// every classifier takes the spec's inputs, labels >= 2 and strictly
/// increasing, valid SVM parameters, and a valid spec.
pub fn validate_materials(
    features: &FeatureSpec,
    materials: &[MaterialModel],
) -> Result<(), ModelError> {
    if materials.is_empty() {
        return Err(ModelError::Inconsistent("no materials".into()));
    }
    let n = features.len();
    for m in materials {
        if m.classifier.n_inputs() != n {
            return Err(ModelError::Inconsistent(format!(
                "material '{}' has a classifier with {} inputs, the feature spec defines {}",
                m.name,
                m.classifier.n_inputs(),
                n
            )));
        }
        if m.label < 2 {
            return Err(ModelError::Inconsistent(format!(
                "material '{}' has paint label {}, materials use labels >= 2",
                m.name, m.label
            )));
        }
    }
    if materials.windows(2).any(|w| w[0].label >= w[1].label) {
        return Err(ModelError::Inconsistent(
            "material labels must be distinct and in increasing order".into(),
        ));
    }
    for m in materials {
        if let AnyClassifier::Svm(s) = &m.classifier {
            s.params()
                .validate()
                .map_err(|e| ModelError::Inconsistent(format!("material '{}': {e}", m.name)))?;
        }
    }
    features.validate()?;
    Ok(())
}

impl ModelFile {
    pub fn new(
        features: FeatureSpec,
        materials: Vec<MaterialModel>,
        source: SourceInfo,
    ) -> ModelFile {
        let created_unix_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        ModelFile {
            format: FORMAT.to_string(),
            version: VERSION,
            features,
            materials,
            provenance: Provenance {
                crate_version: env!("CARGO_PKG_VERSION").to_string(),
                created_unix_s,
                source,
            },
        }
    }

    /// Checks internal consistency (every classifier takes the spec's inputs).
    pub fn validate(&self) -> Result<(), ModelError> {
        validate_materials(&self.features, &self.materials)?;
        if self.provenance.source.stats.len() != self.features.channels {
            return Err(ModelError::Inconsistent(format!(
                "the training-volume record has statistics for {} channel(s), the features use {}",
                self.provenance.source.stats.len(),
                self.features.channels
            )));
        }
        Ok(())
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("model serialises (no maps with non-string keys)")
    }

    /// Writes the model atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        crate::volume::write_atomic(path, self.to_json().as_bytes()).map_err(|source| {
            ModelError::Io {
                path: path.display().to_string(),
                source,
            }
        })
    }

    pub fn from_json(text: &str, path: &str) -> Result<ModelFile, ModelError> {
        // Read the header first so a newer version gets a clear message
        // instead of a field error.
        #[derive(Deserialize)]
        struct Header {
            format: String,
            version: u32,
        }
        let header: Header = serde_json::from_str(text).map_err(|e| ModelError::Parse {
            path: path.to_string(),
            reason: e.to_string(),
        })?;
        if header.format != FORMAT {
            return Err(ModelError::Parse {
                path: path.to_string(),
                reason: format!("format is '{}', expected '{FORMAT}'", header.format),
            });
        }
        if header.version > VERSION {
            return Err(ModelError::Version {
                path: path.to_string(),
                found: header.version,
            });
        }
        let model: ModelFile = serde_json::from_str(text).map_err(|e| ModelError::Parse {
            path: path.to_string(),
            reason: e.to_string(),
        })?;
        model.validate()?;
        Ok(model)
    }

    pub fn load(path: &Path) -> Result<ModelFile, ModelError> {
        let shown = path.display().to_string();
        let io = |source| ModelError::Io {
            path: shown.clone(),
            source,
        };
        let bytes = std::fs::metadata(path).map_err(io)?.len();
        if bytes > MAX_MODEL_BYTES {
            return Err(ModelError::TooLarge { path: shown, bytes });
        }
        let text = std::fs::read_to_string(path).map_err(io)?;
        ModelFile::from_json(&text, &shown)
    }

    /// What the user should be told before applying this model to `volume`.
    pub fn check_volume(&self, volume: &Volume) -> Result<Vec<ApplyWarning>, ModelError> {
        self.features.check_volume(volume)?;
        let mut warnings = self.intensity_shifts(volume.all_stats());
        if self.features.inputs.position == Some(crate::features::PositionMode::Grid)
            && self.provenance.source.dims != volume.dims()
        {
            warnings.push(ApplyWarning::PositionOnOtherGrid {
                trained: self.provenance.source.dims,
                found: volume.dims(),
            });
        }
        Ok(warnings)
    }

    /// Channels whose 1st–99th percentile range (`found`, per channel)
    /// differs from the training volume's by more than 10 % of the trained
    /// range ([`AUTO_SHIFT_FRACTION`]).
    pub fn intensity_shifts(&self, found: &[IntensityStats]) -> Vec<ApplyWarning> {
        intensity_shifts(&self.provenance.source.stats, found)
    }

    /// The spec to apply to a volume with statistics `found` under `mode`,
    /// and whether percentile normalisation was chosen. `Auto` chooses it
    /// exactly when [`ModelFile::intensity_shifts`] reports a shift.
    pub fn spec_for_stats(
        &self,
        found: &[IntensityStats],
        mode: NormaliseMode,
    ) -> (FeatureSpec, bool) {
        let percentile = match mode {
            NormaliseMode::Trained => false,
            NormaliseMode::Percentile => true,
            NormaliseMode::Auto => !self.intensity_shifts(found).is_empty(),
        };
        let spec = if percentile {
            normalised_to(&self.features, found)
        } else {
            self.features.clone()
        };
        (spec, percentile)
    }

    /// The feature spec with its intensity normalisation re-derived from
    /// `volume`'s own 1st/99th percentiles (for scans whose intensities are
    /// scaled differently from the training scan). Gradient and position
    /// scaling stay as trained.
    pub fn spec_with_percentile_normalisation(&self, volume: &Volume) -> FeatureSpec {
        percentile_normalised(&self.features, volume)
    }
}

/// Channels whose 1st–99th percentile range differs between `trained` and
/// `found` by more than [`AUTO_SHIFT_FRACTION`] of the trained range.
pub fn intensity_shifts(trained: &[IntensityStats], found: &[IntensityStats]) -> Vec<ApplyWarning> {
    let mut warnings = Vec::new();
    for (c, (trained, found)) in trained.iter().zip(found).enumerate() {
        let range = (trained.p99 - trained.p01).abs().max(f64::MIN_POSITIVE);
        let shift = (found.p01 - trained.p01)
            .abs()
            .max((found.p99 - trained.p99).abs());
        // NaN shift (non-finite statistics) also counts.
        if shift.is_nan() || shift > AUTO_SHIFT_FRACTION * range {
            warnings.push(ApplyWarning::IntensityShift {
                channel: c,
                trained: (trained.p01, trained.p99),
                found: (found.p01, found.p99),
            });
        }
    }
    warnings
}

/// `spec` with its intensity normalisation re-derived from `volume`'s own
/// 1st/99th percentiles (see [`ModelFile::spec_with_percentile_normalisation`]).
pub fn percentile_normalised(spec: &FeatureSpec, volume: &Volume) -> FeatureSpec {
    normalised_to(spec, volume.all_stats())
}

/// `spec` with its intensity normalisation from the per-channel `stats`.
fn normalised_to(spec: &FeatureSpec, stats: &[IntensityStats]) -> FeatureSpec {
    let mut spec = spec.clone();
    spec.norm = stats
        .iter()
        .take(spec.channels)
        .map(ChannelNorm::from_stats)
        .collect();
    spec
}
