//! Caps on what a header may ask for. A small hostile file must never cause a huge allocation.

use crate::error::ImportError;
use std::path::Path;

/// Largest header (text or binary) any importer reads into memory.
pub const MAX_HEADER_BYTES: u64 = 1 << 20;

/// Largest number of voxels per axis accepted (2^32; a volume's voxel count must also fit 64 bits).
pub const MAX_AXIS: u64 = 1 << 32;

/// Largest single decoded unit (a TIFF page, a zarr chunk, a DICOM frame) held in memory.
pub const MAX_DECODED_UNIT: u64 = 2 << 30;

/// Largest number of files in a folder series.
pub const MAX_SERIES_FILES: usize = 1 << 20;

/// Check that `dims` are all positive, each at most [`MAX_AXIS`], and that their product fits 64
/// bits with room for 8-byte elements.
pub fn check_dims(path: &Path, dims: [u64; 3]) -> Result<(), ImportError> {
    if dims.contains(&0) {
        return Err(ImportError::invalid(
            path,
            format!("dimensions {dims:?} contain a zero"),
        ));
    }
    if dims.iter().any(|&d| d > MAX_AXIS) {
        return Err(ImportError::limit(
            path,
            format!("dimensions {dims:?} exceed {MAX_AXIS} voxels per axis"),
        ));
    }
    dims.iter()
        .try_fold(8u64, |a, &d| a.checked_mul(d))
        .ok_or_else(|| ImportError::invalid(path, format!("dimensions {dims:?} overflow 64 bits")))?;
    Ok(())
}

/// Check a spacing (finite and positive) or an origin (finite).
pub fn check_spacing(path: &Path, spacing: [f64; 3], origin: [f64; 3]) -> Result<(), ImportError> {
    if spacing.iter().any(|s| !s.is_finite() || *s <= 0.0) {
        return Err(ImportError::invalid(
            path,
            format!("voxel spacing {spacing:?} is not finite and positive"),
        ));
    }
    if origin.iter().any(|s| !s.is_finite()) {
        return Err(ImportError::invalid(path, format!("origin {origin:?} is not finite")));
    }
    Ok(())
}
