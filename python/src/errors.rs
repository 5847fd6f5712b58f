//! Rust errors become Python exceptions carrying the Rust message.

use crate::VoxcastError;
use pyo3::exceptions::PyKeyboardInterrupt;
use pyo3::PyErr;
use voxcast_volume::VolumeError;

/// A [`VoxcastError`] with `e`'s message.
pub fn vx(e: impl std::fmt::Display) -> PyErr {
    VoxcastError::new_err(e.to_string())
}

/// A volume-layer error: a cancellation becomes `KeyboardInterrupt`, anything else [`VoxcastError`].
pub fn volume(e: VolumeError) -> PyErr {
    match e {
        VolumeError::Cancelled => PyKeyboardInterrupt::new_err("cancelled"),
        e => vx(e),
    }
}
