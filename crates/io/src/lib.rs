//! The principal function in this crate is [`open`], which recognises a volume file (or folder) by
//! its content and extension and returns a streaming [`VolumeSource`] for the converter.

use std::path::Path;
use voxcast_volume::VolumeSource;

/// Options the user can give an importer (extra dimensions, array names, ...).
#[derive(Debug, Clone, Default)]
pub struct ImportOptions {}

/// Errors of the importers.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error("{0}")]
    Invalid(String),
}

/// Open `path` as an importable volume. `Ok(None)` means the format was not recognised (a raw
/// file, which needs `--dims` and `--dtype`).
pub fn open(_path: &Path, _opts: &ImportOptions) -> Result<Option<Box<dyn VolumeSource>>, ImportError> {
    Ok(None)
}
