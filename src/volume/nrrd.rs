//! NRRD reader (raw and gzip encodings, attached or detached data). (To be written.)
use std::path::Path;

use super::{Result, Volume};

/// Reads an NRRD file.
pub fn read(path: &Path) -> Result<Volume> {
    let _ = path;
    todo!("nrrd::read")
}
