//! Paint: the label volume the user paints on slices, brush and eraser
//! strokes, and the undo/redo history. Label values: 0 unpainted, 1 "out"
//! (background), k ≥ 2 material k − 1.

use serde::{Deserialize, Serialize};

/// Label value for "out" paint.
pub const LABEL_OUT: u8 = 1;
/// Label value of material `m` (1-based): m + 1.
pub const fn material_label(material: u8) -> u8 {
    material + 1
}

/// The axis a slice is normal to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    X,
    Y,
    Z,
}

/// One brush stroke on one axis slice. In-slice coordinates (u, v) are voxel
/// coordinates of the two other axes in increasing order: Z slice → (x, y),
/// Y slice → (x, z), X slice → (y, z). The brush is a disk that is round in
/// millimetres; `radius_vox` is in units of the smaller in-plane spacing.
/// `label` 0 erases.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stroke {
    pub axis: Axis,
    pub slice: usize,
    pub points: Vec<[f32; 2]>,
    pub radius_vox: f32,
    pub label: u8,
}
