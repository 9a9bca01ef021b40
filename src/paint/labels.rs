//! The label volume: one u8 per voxel on the data's grid.
// NIfTI save/load: label_file.rs.

use super::PaintError;
use crate::volume::{checked_len, DType, Volume};

/// Paint labels on the grid of a volume, x fastest then y then z (the same
/// linear index as [`Volume::index`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelVolume {
    dims: [usize; 3],
    data: Vec<u8>,
}

impl LabelVolume {
    /// An unpainted label volume (all 0).
    pub fn new(dims: [usize; 3]) -> Result<LabelVolume, PaintError> {
        let n =
            checked_len(dims, 1, DType::U8).map_err(|e| PaintError::BadLabels(e.to_string()))?;
        Ok(LabelVolume {
            dims,
            data: vec![0; n],
        })
    }

    /// An unpainted label volume on `vol`'s grid.
    pub fn for_volume(vol: &Volume) -> LabelVolume {
        LabelVolume {
            dims: vol.dims(),
            data: vec![0; vol.voxel_count()],
        }
    }

    /// Labels read from a file: `data.len()` must match `dims`.
    pub fn from_data(dims: [usize; 3], data: Vec<u8>) -> Result<LabelVolume, PaintError> {
        let n =
            checked_len(dims, 1, DType::U8).map_err(|e| PaintError::BadLabels(e.to_string()))?;
        if data.len() != n {
            return Err(PaintError::BadLabels(format!(
                "{} labels for dimensions {dims:?} ({n} voxels)",
                data.len()
            )));
        }
        Ok(LabelVolume { dims, data })
    }

    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }
    pub fn data(&self) -> &[u8] {
        &self.data
    }
    pub fn into_data(self) -> Vec<u8> {
        self.data
    }
    pub(crate) fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }
    pub fn voxel_count(&self) -> usize {
        self.data.len()
    }

    /// Linear index of (x, y, z), or None outside the grid.
    pub fn index(&self, x: usize, y: usize, z: usize) -> Option<usize> {
        let [nx, ny, nz] = self.dims;
        (x < nx && y < ny && z < nz).then(|| (z * ny + y) * nx + x)
    }

    /// The label at (x, y, z), or None outside the grid.
    pub fn get(&self, x: usize, y: usize, z: usize) -> Option<u8> {
        self.index(x, y, z).map(|i| self.data[i])
    }

    /// Sets the label at (x, y, z), returning the previous one. Bypasses the
    /// undo history: use [`super::PaintSession`] for user edits.
    pub fn set(&mut self, x: usize, y: usize, z: usize, label: u8) -> Result<u8, PaintError> {
        let i = self.index(x, y, z).ok_or(PaintError::OutOfBounds {
            x,
            y,
            z,
            dims: self.dims,
        })?;
        Ok(std::mem::replace(&mut self.data[i], label))
    }

    /// Number of voxels with `label`.
    pub fn count(&self, label: u8) -> usize {
        self.data.iter().filter(|&&l| l == label).count()
    }

    /// Number of painted voxels (any label but 0).
    pub fn painted_count(&self) -> usize {
        self.data.iter().filter(|&&l| l != 0).count()
    }

    /// Materials (1-based) that have at least one painted voxel, ascending.
    pub fn materials_present(&self) -> Vec<u8> {
        let mut seen = [false; 256];
        for &l in &self.data {
            seen[l as usize] = true;
        }
        (2..=255u8)
            .filter(|&l| seen[l as usize])
            .map(|l| l - 1)
            .collect()
    }

    /// Checks that the labels lie on `vol`'s grid.
    pub fn check_grid(&self, vol: &Volume) -> Result<(), PaintError> {
        if self.dims != vol.dims() {
            return Err(PaintError::GridMismatch {
                labels: self.dims,
                volume: vol.dims(),
            });
        }
        Ok(())
    }
}
