//! The importers' error type: one line a person can act on, naming the file.

use std::path::{Path, PathBuf};
use voxcast_volume::VolumeError;

/// Errors of the importers. Every variant names the file it is about.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The file is malformed: a header field is missing, out of range or inconsistent with the data.
    #[error("{path}: {msg}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// The file is well formed but uses a feature Voxcast does not read (an encoding, a type).
    #[error("{path}: unsupported: {msg}")]
    Unsupported {
        /// The file.
        path: PathBuf,
        /// What is not supported.
        msg: String,
    },
    /// Reading the file would exceed a limit (memory, temporary disk space, decoded size).
    #[error("{path}: {msg}")]
    Limit {
        /// The file.
        path: PathBuf,
        /// Which limit, and by how much.
        msg: String,
    },
    /// The options do not fit the input (a missing or out-of-range `--time`, `--channel`, ...).
    #[error("{path}: {msg}")]
    Options {
        /// The file.
        path: PathBuf,
        /// What to change.
        msg: String,
    },
    /// The input has several channels and none was chosen (`--channel`); `count` of them
    /// (`voxcast_io::channel_count` answers with it).
    #[error("{path}: the input has {count} entries along a Channel axis: choose one with --channel")]
    Channels {
        /// The file.
        path: PathBuf,
        /// Entries along the channel axis.
        count: u64,
    },
    /// A remote store did not answer as it should (the message names the URL and what went
    /// wrong, after the retries).
    #[error("{msg}")]
    Remote {
        /// The URL and the failure.
        msg: String,
    },
    /// An error of the volume layer.
    #[error(transparent)]
    Volume(#[from] VolumeError),
}

impl ImportError {
    pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ImportError + '_ {
        move |source| ImportError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
    pub(crate) fn invalid(path: &Path, msg: impl Into<String>) -> ImportError {
        ImportError::Invalid {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }
    pub(crate) fn unsupported(path: &Path, msg: impl Into<String>) -> ImportError {
        ImportError::Unsupported {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }
    pub(crate) fn limit(path: &Path, msg: impl Into<String>) -> ImportError {
        ImportError::Limit {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }
    pub(crate) fn options(path: &Path, msg: impl Into<String>) -> ImportError {
        ImportError::Options {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }
}

/// Turn an importer error met while reading voxels into the volume layer's error type.
pub(crate) fn to_volume(e: ImportError) -> VolumeError {
    match e {
        ImportError::Volume(v) => v,
        ImportError::Io { path, source } => VolumeError::Io { path, source },
        other => VolumeError::Invalid(other.to_string()),
    }
}
