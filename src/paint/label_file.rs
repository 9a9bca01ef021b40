//! Label files: the paint saved as a u8 NIfTI on the data's grid, with the
//! data's affine, so ITK-SNAP, 3D Slicer and nibabel open it aligned.

use std::path::Path;

use super::{LabelVolume, PaintError};
use crate::volume::{nifti, Volume, VoxelData};

impl LabelVolume {
    /// Saves the labels atomically as NIfTI (`.nii` or `.nii.gz`) with
    /// `volume`'s spacing and `world_from_voxel`.
    pub fn save_nifti(&self, path: &Path, volume: &Volume) -> Result<(), PaintError> {
        self.check_grid(volume)?;
        nifti::write_u8_labels(
            path,
            self.dims(),
            volume.spacing_mm(),
            volume.world_from_voxel(),
            self.data(),
        )
        .map_err(|e| PaintError::File(e.to_string()))
    }

    /// Loads a label file and checks that it lies on `volume`'s grid (dims
    /// and affine); integer-valued labels of other stored types are accepted.
    pub fn load_nifti(path: &Path, volume: &Volume) -> Result<LabelVolume, PaintError> {
        let shown = path.display();
        let lv = nifti::read(path).map_err(|e| PaintError::File(e.to_string()))?;
        if lv.channels() != 1 {
            return Err(PaintError::File(format!(
                "{shown}: a label volume has one channel"
            )));
        }
        if !volume.same_grid(lv.dims(), lv.world_from_voxel()) {
            return Err(PaintError::File(format!(
                "{shown}: label volume is on a different grid ({:?} voxels) than the data ({:?} voxels, or a different affine)",
                lv.dims(),
                volume.dims()
            )));
        }
        let data: Vec<u8> = match lv.data() {
            VoxelData::U8(v) => v.clone(),
            other => (0..other.len())
                .map(|i| {
                    let v = other.get_f32(i);
                    if (0.0..=255.0).contains(&v) && v.fract() == 0.0 {
                        Ok(v as u8)
                    } else {
                        Err(PaintError::File(format!(
                            "{shown}: label value {v} is not an integer in 0..=255"
                        )))
                    }
                })
                .collect::<Result<_, _>>()?,
        };
        LabelVolume::from_data(lv.dims(), data)
    }
}
