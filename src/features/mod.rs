//! Per-voxel feature vectors: which inputs the classifier sees, in which
//! order, and how they are normalised. The same definition is implemented
//! once more in `shaders/lib/features.glsl`; both must agree exactly.
//!
//! Order (scalar, up to 11): value, gradient magnitude, the six face
//! neighbours (-x, +x, -y, +y, -z, +z), position (x, y, z).
//! Order (RGB, up to 24): r, g, b of the voxel, then r, g, b of each of the
//! six neighbours in the same order, then position (x, y, z). For RGB data
//! the gradient (used for shading) comes from luminance and is not an input.
//!
//! Normalisation: n = clamp((v - offset) * scale, NORM_MIN, NORM_MAX), with
//! offset/scale per channel from the training volume's 1st/99th percentiles
//! and recorded in the spec. NaN voxels normalise to 0, ±Inf to the clamp
//! limits, so no feature is ever non-finite. Edges clamp to the border voxel.
//! Gradient: central differences of n in world units (per mm, using the real
//! spacing; one-sided at the borders through the clamp), magnitude times
//! `gradient_scale` (the training volume's smallest spacing, so a unit step
//! between neighbours gives ~0.5 whatever the units).

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::volume::Volume;

/// Normalised values are clamped to this range (robust to outliers and to
/// models applied to volumes with other statistics).
pub const NORM_MIN: f32 = -0.5;
pub const NORM_MAX: f32 = 1.5;

#[derive(Debug, Error)]
pub enum FeatureError {
    #[error("no inputs selected: choose at least one of value, gradient, neighbors, position")]
    Empty,
    #[error("the gradient is not a classifier input for RGB data (it is used for shading only)")]
    GradientOnRgb,
    #[error("the model expects {expected}-channel data, the volume has {found} channel(s)")]
    ChannelMismatch { expected: usize, found: usize },
    #[error("unknown input '{0}' (expected value, gradient, neighbors, position or position-mm)")]
    UnknownInput(String),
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

/// Affine normalisation of one channel: n = (v - offset) * scale.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ChannelNorm {
    pub offset: f32,
    pub scale: f32,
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
}

pub mod extract;
