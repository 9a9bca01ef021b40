//! Per-voxel feature vectors: which inputs the classifier sees, in which
//! order, and how they are normalised. The same definition is implemented
//! once more in `shaders/lib/features.glsl`; both must agree exactly. All
//! arithmetic below is f32 in the order written (no fused multiply-add).
//!
//! Order (scalar, up to 11): value, gradient magnitude, the six face
//! neighbours (-x, +x, -y, +y, -z, +z), position (x, y, z).
//! Order (RGB, up to 24): r, g, b of the voxel, then r, g, b of each of the
//! six neighbours in the same order (neighbour-major: `n-x.r, n-x.g, n-x.b,
//! n+x.r, ...`), then position (x, y, z). For RGB data the gradient (used
//! for shading) comes from luminance and is not an input. Inputs that are
//! switched off are left out; the others keep this relative order.
//!
//! Normalisation: t = (v - offset) * scale, n = clamp(t, NORM_MIN, NORM_MAX),
//! with offset/scale per channel recorded in the spec. From the training
//! volume's statistics (finite voxels only): offset = p01 and
//! scale = 1 / (p99 - p01) (computed in f64, then rounded to f32); when
//! p99 == p01 (or the f32 scale would be 0 or infinite) the same from
//! min/max; when the volume is constant, offset = min and scale = 1, so every
//! finite voxel normalises to 0. NaN voxels normalise to 0, +Inf to NORM_MAX
//! and -Inf to NORM_MIN (as do finite values so large that t overflows), so
//! no feature is ever non-finite.
//!
//! Neighbours: the six face neighbours with clamp-to-edge addressing (a
//! neighbour outside the grid is the border voxel itself).
//!
//! Gradient: central differences of n in world units per axis,
//! `g_a = (n[a+1] - n[a-1]) * (0.5 / spacing_a)` with the factor
//! `0.5 / spacing_a` computed in f32 from the volume's spacing in mm and the
//! same clamp-to-edge addressing. At the border this makes
//! `g = (n[1] - n[0]) * (0.5 / spacing)`: half the one-sided difference; along
//! an axis of size 1 it is 0. The feature is
//! sqrt((g_x * g_x + g_y * g_y) + g_z * g_z) * gradient_scale, where
//! `gradient_scale` is the training volume's smallest spacing in mm: a step
//! of 1 between two neighbours along the finest axis gives 0.5 at the voxel
//! beside it, whatever the units.
//!
//! Position: one affine from voxel indices per axis a, applied in f32 as
//! `pos_a = ((m[a][0] * x + m[a][1] * y) + m[a][2] * z) + m[a][3]` (see
//! [`GridConstants::position_from_voxel`]). `Grid`: m = diag(w / (dim - 1))
//! with the quotient rounded to f32 (0 when dim is 1), i.e. w · index / (dim - 1)
//! in [0, w]. `WorldMm`: m = w · world_scale_per_mm · (world_from_voxel − world_offset_mm),
//! composed in f64 from the volume's affine and rounded to f32. The weight w
//! is [`FeatureSpec::position_weight`]: 1 for the paper's inputs, larger
//! beside a feature bank ([`position_weight_for`]).
//! `world_offset_mm` is the world position of the centre of the training
//! grid (voxel ((nx-1)/2, (ny-1)/2, (nz-1)/2)) and `world_scale_per_mm` =
//! 1 / (largest field of view in mm, i.e. the maximum over grid axes a of
//! dims_a · |column a of world_from_voxel|), so an axis-aligned training
//! volume maps into [-0.5, 0.5].
//!
//! Code: [`FeatureSpec::extract_voxel`] is the scalar reference;
//! [`NormalisedVolume`] (a normalised f32 copy of the volume) extracts rows
//! feature-major for `Classifier::predict_soa` and whole volumes in
//! parallel ([`NormalisedVolume::par_apply`]); both give identical bits.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::volume::{IntensityStats, Volume};

pub use bank::{BankGroup, BankSpec, DEFAULT_GROUPS, DEFAULT_SCALES_MM};
pub use extract::{
    BankPlanes, BrickPlacement, GridConstants, NormalisedVolume, RowExtractor, DEFAULT_CHUNK_ROWS,
};

/// Normalised values are clamped to this range (robust to outliers and to
/// models applied to volumes with other statistics).
pub const NORM_MIN: f32 = -0.5;
pub const NORM_MAX: f32 = 1.5;

/// Luminance weights (ITU-R BT.601) for the RGB shading gradient.
pub const LUMINANCE: [f32; 3] = [0.299, 0.587, 0.114];

#[derive(Debug, Error)]
pub enum FeatureError {
    #[error("no inputs selected: choose at least one of value, gradient, neighbors, position")]
    Empty,
    #[error("the gradient is not a classifier input for RGB data (it is used for shading only)")]
    GradientOnRgb,
    #[error("the model expects {expected}-channel data, the volume has {found} channel(s)")]
    ChannelMismatch { expected: usize, found: usize },
    #[error("unknown input '{0}' (expected value, gradient, neighbors, position or position-mm; or all)")]
    UnknownInput(String),
    #[error("unknown feature '{0}' (the paper's inputs: value, gradient, neighbors, position, position-mm, all; the bank: bank (= value,smooth,gradient-magnitude,laplacian,hessian), smooth, gradient-magnitude, laplacian, hessian, structure-tensor, dog)")]
    UnknownFeature(String),
    #[error("bad --scales '{0}': give scales in mm, comma-separated, each > 0 and <= {max}, at most {count} (e.g. 0.7,1,1.6,3.5,5)", max = bank::MAX_SCALE_MM, count = bank::MAX_SCALES)]
    BadScales(String),
    #[error("invalid feature specification: {0}")]
    InvalidSpec(String),
    #[error("voxel index {index} is outside the volume ({count} voxels)")]
    VoxelOutOfRange { index: usize, count: usize },
}

/// Where the position inputs come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PositionMode {
    /// Voxel index / (dim - 1), in [0, 1] (0 for a dimension of 1).
    Grid,
    /// World millimetres through `world_from_voxel`, then
    /// (p - world_offset_mm) * world_scale_per_mm: reusable across scans of
    /// one subject in the same scanner frame.
    WorldMm,
}

/// Which inputs the user chose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Inputs {
    pub value: bool,
    pub gradient: bool,
    pub neighbors: bool,
    pub position: Option<PositionMode>,
}

impl Inputs {
    /// All inputs for the data kind (the paper's 11 for scalar, 24 for RGB).
    pub fn all(channels: usize) -> Inputs {
        Inputs {
            value: true,
            gradient: channels == 1,
            neighbors: true,
            position: Some(PositionMode::Grid),
        }
    }

    /// Parses a comma-separated list such as `value,gradient,neighbors,position`
    /// (`position-mm` for world position; `all` for everything).
    pub fn parse(list: &str, channels: usize) -> Result<Inputs, FeatureError> {
        let mut inputs = Inputs {
            value: false,
            gradient: false,
            neighbors: false,
            position: None,
        };
        for item in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            match item.to_ascii_lowercase().as_str() {
                "all" => inputs = Inputs::all(channels),
                "value" | "values" => inputs.value = true,
                "gradient" | "grad" => inputs.gradient = true,
                "neighbors" | "neighbours" | "neighbor" | "neighbour" => inputs.neighbors = true,
                "position" | "pos" | "position-grid" => inputs.position = Some(PositionMode::Grid),
                "position-mm" | "world" => inputs.position = Some(PositionMode::WorldMm),
                other => return Err(FeatureError::UnknownInput(other.to_string())),
            }
        }
        Ok(inputs)
    }
}

/// What the user asked for on the command line or in the viewer: the
/// paper's inputs and, optionally, bank groups at some scales.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureChoice {
    pub inputs: Inputs,
    /// Not yet normalised (see [`FeatureSpec::for_volume_with_bank`]).
    pub bank: Option<BankSpec>,
}

impl FeatureChoice {
    /// Parses `--features` (paper input names, bank group names, `bank`
    /// for the default bank) and `--scales` (mm, comma-separated; default
    /// [`DEFAULT_SCALES_MM`]). Scales without bank groups are an error.
    pub fn parse(
        list: &str,
        scales: Option<&str>,
        channels: usize,
    ) -> Result<FeatureChoice, FeatureError> {
        let mut paper = Vec::new();
        let mut groups = Vec::new();
        for item in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let lower = item.to_ascii_lowercase();
            if lower == "bank" {
                paper.push("value".to_string());
                groups.extend(DEFAULT_GROUPS);
            } else if let Some(g) = BankGroup::parse(&lower) {
                groups.push(g);
            } else {
                paper.push(lower);
            }
        }
        let inputs = Inputs::parse(&paper.join(","), channels).map_err(|e| match e {
            FeatureError::UnknownInput(s) => FeatureError::UnknownFeature(s),
            e => e,
        })?;
        let scales_mm = match scales {
            None => DEFAULT_SCALES_MM.to_vec(),
            Some(text) => parse_scales(text)?,
        };
        if groups.is_empty() {
            if scales.is_some() {
                return Err(FeatureError::InvalidSpec(
                    "--scales needs bank features (e.g. --features bank)".into(),
                ));
            }
            return Ok(FeatureChoice { inputs, bank: None });
        }
        let bank = BankSpec::new(&groups, &scales_mm)
            .map_err(|_| FeatureError::BadScales(scales.unwrap_or_default().to_string()))?;
        Ok(FeatureChoice {
            inputs,
            bank: Some(bank),
        })
    }
}

fn parse_scales(text: &str) -> Result<Vec<f32>, FeatureError> {
    let bad = || FeatureError::BadScales(text.to_string());
    let scales: Vec<f32> = text
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.trim_end_matches("mm").parse::<f32>().map_err(|_| bad()))
        .collect::<Result<_, _>>()?;
    if scales.is_empty()
        || scales.len() > bank::MAX_SCALES
        || scales
            .iter()
            .any(|s| !(s.is_finite() && *s > 0.0 && *s <= bank::MAX_SCALE_MM))
    {
        return Err(bad());
    }
    Ok(scales)
}

impl Inputs {
    /// True when no input is selected.
    pub fn is_empty(&self) -> bool {
        !self.value && !self.gradient && !self.neighbors && self.position.is_none()
    }
}

/// Affine normalisation of one channel: n = (v - offset) * scale, clamped.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ChannelNorm {
    pub offset: f32,
    pub scale: f32,
}

impl ChannelNorm {
    /// The robust normalisation of a channel with these statistics (see the
    /// module doc for the fallbacks).
    pub fn from_stats(stats: &IntensityStats) -> ChannelNorm {
        for (lo, hi) in [(stats.p01, stats.p99), (stats.min, stats.max)] {
            if hi > lo {
                let offset = lo as f32;
                let scale = (1.0 / (hi - lo)) as f32;
                if offset.is_finite() && scale.is_finite() && scale > 0.0 {
                    return ChannelNorm { offset, scale };
                }
            }
        }
        // Constant channel (or no finite voxel): every finite value maps to 0.
        let offset = stats.min as f32;
        ChannelNorm {
            offset: if offset.is_finite() { offset } else { 0.0 },
            scale: 1.0,
        }
    }

    /// Normalises one value: never NaN or infinite (NaN → 0, ±Inf → the
    /// clamp limits).
    #[inline(always)]
    pub fn apply(self, v: f32) -> f32 {
        let t = (v - self.offset) * self.scale;
        if t.is_nan() {
            0.0
        } else {
            t.clamp(NORM_MIN, NORM_MAX)
        }
    }
}

/// Everything needed to reproduce the feature vectors exactly (CPU, GPU,
/// and a model file applied later). Built from the training volume.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureSpec {
    pub inputs: Inputs,
    pub channels: usize,
    pub norm: Vec<ChannelNorm>,
    pub gradient_scale: f32,
    pub world_offset_mm: [f32; 3],
    pub world_scale_per_mm: f32,
    /// The multi-scale filter bank (absent in models of format version 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bank: Option<BankSpec>,
    /// Multiplies the three position features (folded into
    /// [`GridConstants::position_from_voxel`]): 1 for the paper's inputs and
    /// in models before format version 3; see [`position_weight_for`].
    ///
    /// [`GridConstants::position_from_voxel`]: extract::GridConstants::position_from_voxel
    #[serde(default = "unit_weight", skip_serializing_if = "is_unit_weight")]
    pub position_weight: f32,
}

fn unit_weight() -> f32 {
    1.0
}

fn is_unit_weight(w: &f32) -> bool {
    *w == 1.0
}

/// Largest position weight a spec may hold (a model file may be edited).
pub const MAX_POSITION_WEIGHT: f32 = 100.0;

/// The position weight for a spec with `other_inputs` non-position features
/// on `channels` channels: `sqrt(other_inputs / paper)`, at least 1, where
/// `paper` is the count of the paper's non-position inputs (8 scalar, 21 RGB).
///
/// Why: every feature is normalised to a unit range, so in the RBF distance
/// (and in the MLP's first layer under weight decay) three position inputs
/// beside 31 bank features carry a tenth of the weight they carry beside the
/// paper's 8. Scaling them by this factor gives the position group the
/// paper's share of the squared distance again. On Colin27 with the tests'
/// strokes (BENCHMARKS.md, "Position beside the bank") `bank,position` went
/// from below the paper's 11 inputs to about level with them; the paper's
/// inputs themselves keep weight 1, unchanged.
pub fn position_weight_for(other_inputs: usize, channels: usize) -> f32 {
    let paper = if channels == 1 { 8.0 } else { 21.0 };
    ((other_inputs as f64 / paper).sqrt().max(1.0) as f32).min(MAX_POSITION_WEIGHT)
}

/// Where each input group starts in the feature vector (None when off).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Layout {
    pub value: Option<usize>,
    pub gradient: Option<usize>,
    pub neighbors: Option<usize>,
    /// The bank's features, contiguous, in [`BankSpec::names`] order.
    pub bank: Option<usize>,
    pub position: Option<usize>,
    pub len: usize,
}

impl FeatureSpec {
    /// The spec for a training volume: normalisation from its percentiles,
    /// gradient scale and world frame from its geometry.
    pub fn for_volume(volume: &Volume, inputs: Inputs) -> Result<FeatureSpec, FeatureError> {
        if inputs.is_empty() {
            return Err(FeatureError::Empty);
        }
        Self::for_volume_with_bank(volume, inputs, None).map(|(spec, _)| spec)
    }

    /// [`FeatureSpec::for_volume`] with a feature bank (groups and scales;
    /// its normalisation is fitted here to `volume`'s responses). Returns
    /// the bank's normalised planes too, so that a caller extracting from
    /// the same volume need not filter it again.
    pub fn for_volume_with_bank(
        volume: &Volume,
        inputs: Inputs,
        bank: Option<BankSpec>,
    ) -> Result<(FeatureSpec, Option<std::sync::Arc<BankPlanes>>), FeatureError> {
        let channels = volume.channels();
        let bank = bank.filter(|b| !b.is_empty());
        if inputs.is_empty() && bank.is_none() {
            return Err(FeatureError::Empty);
        }
        if inputs.gradient && channels != 1 {
            return Err(FeatureError::GradientOnRgb);
        }
        let norm = volume
            .all_stats()
            .iter()
            .map(ChannelNorm::from_stats)
            .collect();
        let spacing = volume.spacing_mm();
        let gradient_scale = spacing[0].min(spacing[1]).min(spacing[2]);
        let dims = volume.dims();
        let m = volume.world_from_voxel();
        let centre = glam::DVec3::new(
            (dims[0] - 1) as f64 / 2.0,
            (dims[1] - 1) as f64 / 2.0,
            (dims[2] - 1) as f64 / 2.0,
        );
        let c = m.transform_point3(centre);
        let fov_mm = (0..3)
            .map(|a| dims[a] as f64 * m.col(a).truncate().length())
            .fold(0.0f64, f64::max);
        // The affine is invertible, so every column is non-zero and fov_mm > 0.
        let world_scale_per_mm = (1.0 / fov_mm) as f32;
        let mut spec = FeatureSpec {
            inputs,
            channels,
            norm,
            gradient_scale,
            world_offset_mm: [c.x as f32, c.y as f32, c.z as f32],
            world_scale_per_mm,
            bank: None,
            position_weight: 1.0,
        };
        let Some(mut bank) = bank else {
            spec.validate()?;
            return Ok((spec, None));
        };
        let mut raw = BankPlanes::raw_for_volume(&spec, &bank, volume)?;
        bank.fit_norm(&raw);
        bank.normalise(&mut raw);
        spec.bank = Some(bank);
        spec.weigh_position_beside_bank();
        spec.validate()?;
        let planes = std::sync::Arc::new(BankPlanes::from_planes(volume.dims(), raw));
        BankPlanes::remember_for(&spec, volume, &planes);
        Ok((spec, Some(planes)))
    }

    /// [`FeatureSpec::for_volume`] with a bank already fitted (e.g. to this
    /// volume earlier): nothing is filtered here.
    pub fn for_volume_with_fitted_bank(
        volume: &Volume,
        inputs: Inputs,
        fitted: BankSpec,
    ) -> Result<FeatureSpec, FeatureError> {
        // Build the geometry and normalisation for some non-empty input set,
        // then put the requested inputs and the bank in place.
        let probe = Inputs {
            value: true,
            ..inputs
        };
        let (mut spec, _) = Self::for_volume_with_bank(volume, probe, None)?;
        spec.inputs = inputs;
        spec.bank = Some(fitted);
        spec.weigh_position_beside_bank();
        spec.validate()?;
        Ok(spec)
    }

    /// Sets [`FeatureSpec::position_weight`]: [`position_weight_for`] when
    /// the bank and position are both on, 1 otherwise (the paper's inputs).
    fn weigh_position_beside_bank(&mut self) {
        self.position_weight = if self.bank.is_some() && self.inputs.position.is_some() {
            position_weight_for(self.len() - 3, self.channels)
        } else {
            1.0
        };
    }

    /// Number of bank features (0 without a bank).
    pub fn bank_len(&self) -> usize {
        self.bank.as_ref().map_or(0, |b| b.len(self.channels))
    }

    pub(crate) fn layout(&self) -> Layout {
        let mut k = 0;
        let mut take = |on: bool, n: usize| {
            on.then(|| {
                k += n;
                k - n
            })
        };
        let value = take(self.inputs.value, self.channels);
        let gradient = take(self.inputs.gradient, 1);
        let neighbors = take(self.inputs.neighbors, 6 * self.channels);
        let bank_len = self.bank_len();
        let bank = take(bank_len > 0, bank_len);
        let position = take(self.inputs.position.is_some(), 3);
        Layout {
            value,
            gradient,
            neighbors,
            bank,
            position,
            len: k,
        }
    }

    /// Number of features per voxel.
    pub fn len(&self) -> usize {
        self.layout().len
    }

    /// True when the spec selects no input (never for a validated spec).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Feature names in order, e.g. `value, gradient, n-x, ..., pos-z`;
    /// RGB: `r, g, b, n-x.r, n-x.g, ...`.
    pub fn names(&self) -> Vec<String> {
        const NEIGHBOURS: [&str; 6] = ["n-x", "n+x", "n-y", "n+y", "n-z", "n+z"];
        const RGB: [&str; 3] = ["r", "g", "b"];
        let mut names = Vec::with_capacity(self.len());
        if self.inputs.value {
            if self.channels == 1 {
                names.push("value".to_string());
            } else {
                names.extend(RGB.iter().take(self.channels).map(|c| c.to_string()));
            }
        }
        if self.inputs.gradient {
            names.push("gradient".to_string());
        }
        if self.inputs.neighbors {
            for n in NEIGHBOURS {
                if self.channels == 1 {
                    names.push(n.to_string());
                } else {
                    names.extend(RGB.iter().take(self.channels).map(|c| format!("{n}.{c}")));
                }
            }
        }
        if let Some(bank) = &self.bank {
            names.extend(bank.names(self.channels));
        }
        if self.inputs.position.is_some() {
            names.extend(["pos-x", "pos-y", "pos-z"].map(String::from));
        }
        names
    }

    /// Checks the spec itself (a model file may have been edited or corrupted).
    pub fn validate(&self) -> Result<(), FeatureError> {
        let bad = |why: String| Err(FeatureError::InvalidSpec(why));
        if self.inputs.is_empty() && self.bank.is_none() {
            return Err(FeatureError::Empty);
        }
        if self.channels != 1 && self.channels != 3 {
            return bad(format!("{} channels (expected 1 or 3)", self.channels));
        }
        if self.inputs.gradient && self.channels != 1 {
            return Err(FeatureError::GradientOnRgb);
        }
        if self.norm.len() != self.channels {
            return bad(format!(
                "{} normalisations for {} channel(s)",
                self.norm.len(),
                self.channels
            ));
        }
        if let Some(n) = self
            .norm
            .iter()
            .find(|n| !(n.offset.is_finite() && n.scale.is_finite() && n.scale > 0.0))
        {
            return bad(format!(
                "normalisation offset {} / scale {} (need finite, scale > 0)",
                n.offset, n.scale
            ));
        }
        if !(self.gradient_scale.is_finite() && self.gradient_scale > 0.0) {
            return bad(format!("gradient scale {}", self.gradient_scale));
        }
        if !(self.world_offset_mm.iter().all(|v| v.is_finite())
            && self.world_scale_per_mm.is_finite()
            && self.world_scale_per_mm > 0.0)
        {
            return bad(format!(
                "world offset {:?} mm / scale {} per mm",
                self.world_offset_mm, self.world_scale_per_mm
            ));
        }
        if !(self.position_weight.is_finite()
            && self.position_weight > 0.0
            && self.position_weight <= MAX_POSITION_WEIGHT)
        {
            return bad(format!(
                "position weight {} (need finite, in (0, {MAX_POSITION_WEIGHT}])",
                self.position_weight
            ));
        }
        if let Some(bank) = &self.bank {
            bank.validate(self.channels)?;
        }
        Ok(())
    }

    /// Checks that features can be extracted from `volume` with this spec
    /// (a valid spec and the same channel count).
    pub fn check_volume(&self, volume: &Volume) -> Result<(), FeatureError> {
        self.validate()?;
        if volume.channels() != self.channels {
            return Err(FeatureError::ChannelMismatch {
                expected: self.channels,
                found: volume.channels(),
            });
        }
        Ok(())
    }
}

pub mod bank;
pub mod eigen;
pub mod extract;
pub mod filters;
mod fused_x;
