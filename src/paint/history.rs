//! The paint session: labels plus an undo/redo history of stroke diffs.

use super::{paint_stroke, LabelVolume, PaintError, Stroke, StrokeDiff, VoxelChange};
use crate::volume::Volume;

/// Owns the labels of one volume and the history of strokes applied to them.
/// Memory of the history is proportional to the voxels the strokes changed
/// (16 bytes per changed voxel), not to the volume size.
#[derive(Debug, Clone)]
pub struct PaintSession {
    labels: LabelVolume,
    spacing_mm: [f32; 3],
    undo: Vec<StrokeDiff>,
    redo: Vec<StrokeDiff>,
}

impl PaintSession {
    /// A session on existing labels with the grid's voxel spacing.
    pub fn new(labels: LabelVolume, spacing_mm: [f32; 3]) -> Result<PaintSession, PaintError> {
        if !spacing_mm.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(PaintError::BadSpacing(spacing_mm));
        }
        Ok(PaintSession {
            labels,
            spacing_mm,
            undo: Vec::new(),
            redo: Vec::new(),
        })
    }

    /// An unpainted session on `vol`'s grid.
    pub fn for_volume(vol: &Volume) -> PaintSession {
        PaintSession {
            labels: LabelVolume::for_volume(vol),
            spacing_mm: vol.spacing_mm(),
            undo: Vec::new(),
            redo: Vec::new(),
        }
    }

    pub fn labels(&self) -> &LabelVolume {
        &self.labels
    }
    pub fn into_labels(self) -> LabelVolume {
        self.labels
    }
    pub fn spacing_mm(&self) -> [f32; 3] {
        self.spacing_mm
    }

    /// Paints `stroke` and returns the voxels it changed. A stroke that
    /// changes nothing leaves the history (including redo) untouched;
    /// otherwise it becomes the newest undo step and clears redo.
    pub fn apply(&mut self, stroke: &Stroke) -> Result<&[VoxelChange], PaintError> {
        let diff = paint_stroke(&mut self.labels, stroke, self.spacing_mm)?;
        if diff.is_empty() {
            return Ok(&[]);
        }
        self.redo.clear();
        self.undo.push(diff);
        Ok(self.undo.last().map_or(&[], |d| &d.changes[..]))
    }

    /// Undoes the newest stroke; returns the voxels it restored, or None when
    /// there is nothing to undo.
    pub fn undo(&mut self) -> Option<&[VoxelChange]> {
        let diff = self.undo.pop()?;
        diff.revert(&mut self.labels);
        self.redo.push(diff);
        self.redo.last().map(|d| &d.changes[..])
    }

    /// Redoes the newest undone stroke; None when there is nothing to redo.
    pub fn redo(&mut self) -> Option<&[VoxelChange]> {
        let diff = self.redo.pop()?;
        diff.reapply(&mut self.labels);
        self.undo.push(diff);
        self.undo.last().map(|d| &d.changes[..])
    }

    pub fn can_undo(&self) -> bool {
        !self.undo.is_empty()
    }
    pub fn can_redo(&self) -> bool {
        !self.redo.is_empty()
    }
    pub fn undo_len(&self) -> usize {
        self.undo.len()
    }
    pub fn redo_len(&self) -> usize {
        self.redo.len()
    }

    /// Heap bytes held by the undo and redo stacks.
    pub fn history_bytes(&self) -> usize {
        self.undo
            .iter()
            .chain(&self.redo)
            .map(StrokeDiff::memory_bytes)
            .sum()
    }

    /// Forgets the history, keeping the labels.
    pub fn clear_history(&mut self) {
        self.undo.clear();
        self.redo.clear();
    }
}
