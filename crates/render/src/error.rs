//! The rendering layer's error type. A leaf module.

use std::path::PathBuf;
use thiserror::Error;
use voxcast_volume::VolumeError;

/// Errors of the rendering layer.
#[derive(Debug, Error)]
pub enum RenderError {
    /// A transfer function file or preset could not be used.
    #[error("transfer function: {0}")]
    TransferFunction(String),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// PNG encoding or decoding failed.
    #[error("png: {0}")]
    Png(String),
    /// A setting is out of range.
    #[error("{0}")]
    Invalid(String),
    /// The volume layer failed.
    #[error(transparent)]
    Volume(#[from] VolumeError),
    /// The frame was cancelled through [`crate::RenderSettings::cancel`].
    #[error("render cancelled")]
    Cancelled,
}
