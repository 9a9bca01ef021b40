//! Paint: the label volume the user paints on slices, brush and eraser
//! strokes, and the undo/redo history. Label values: 0 unpainted, 1 "out"
//! (background), k ≥ 2 material k − 1.

mod brush;
mod history;
mod label_file;
mod labels;
mod phantom_strokes;
mod samples;

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use brush::{paint_stroke, StrokeDiff, VoxelChange};
pub use history::PaintSession;
pub use labels::LabelVolume;
pub use phantom_strokes::{phantom_strokes, tissue_paint_label};
pub use samples::{gather_sample_indices, gather_samples, SampleIndices};

use crate::features::FeatureError;

/// Label value for "out" paint.
pub const LABEL_OUT: u8 = 1;
/// Label value of material `m` (1-based): m + 1.
pub const fn material_label(material: u8) -> u8 {
    material + 1
}

#[derive(Debug, Error)]
pub enum PaintError {
    #[error("label volume dimensions {labels:?} differ from the volume's {volume:?}")]
    GridMismatch {
        labels: [usize; 3],
        volume: [usize; 3],
    },
    #[error("invalid label volume: {0}")]
    BadLabels(String),
    #[error("voxel ({x}, {y}, {z}) is outside the label volume {dims:?}")]
    OutOfBounds {
        x: usize,
        y: usize,
        z: usize,
        dims: [usize; 3],
    },
    #[error("slice {slice} on axis {axis:?} is outside the volume (size {size})")]
    SliceOutOfRange {
        axis: Axis,
        slice: usize,
        size: usize,
    },
    #[error("invalid stroke: {0}")]
    BadStroke(String),
    #[error("invalid voxel spacing {0:?}: every spacing must be a finite number > 0 mm")]
    BadSpacing([f32; 3]),
    #[error("material {0} is not valid (materials are 1 to 254)")]
    BadMaterial(u8),
    #[error(transparent)]
    Features(#[from] FeatureError),
    #[error("{0}")]
    File(String),
}

/// The axis a slice is normal to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    X,
    Y,
    Z,
}

impl Axis {
    /// Index of the axis (x 0, y 1, z 2).
    pub fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }
    }
    /// The grid axes of the in-slice coordinates (u, v), in increasing order.
    pub fn in_plane(self) -> (usize, usize) {
        match self {
            Axis::X => (1, 2),
            Axis::Y => (0, 2),
            Axis::Z => (0, 1),
        }
    }
}

/// One brush stroke on one axis slice. In-slice coordinates (u, v) are voxel
/// coordinates of the two other axes in increasing order: Z slice → (x, y),
/// Y slice → (x, z), X slice → (y, z); voxel i's centre is at coordinate i.
/// The brush is a disk that is round in millimetres; `radius_vox` is in
/// units of the smaller in-plane spacing. `label` 0 erases.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stroke {
    pub axis: Axis,
    pub slice: usize,
    pub points: Vec<[f32; 2]>,
    pub radius_vox: f32,
    pub label: u8,
}
