//! Headerless raw volumes: geometry and type given by the user. (To be written.)
use std::path::Path;

use super::{RawParams, Result, Volume};

/// Reads a raw file described by `params`.
pub fn read(path: &Path, params: &RawParams) -> Result<Volume> {
    let _ = (path, params);
    todo!("raw::read")
}
