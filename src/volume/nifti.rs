//! NIfTI-1 reader and writer (.nii, .nii.gz). (To be written.)
use std::path::Path;

use super::{Result, Volume};

/// Reads a NIfTI-1 file.
pub fn read(path: &Path) -> Result<Volume> {
    let _ = path;
    todo!("nifti::read")
}
