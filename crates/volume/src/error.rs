use std::path::PathBuf;
use thiserror::Error;
use voxcast_format::FormatError;

/// Errors of the volume layer: opening, validating, reading and writing datasets.
#[derive(Debug, Error)]
pub enum VolumeError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {source}")]
    Format { path: PathBuf, source: FormatError },
    #[error("{path}: data file is {actual} bytes but the metadata requires {needed}")]
    DataTooShort { path: PathBuf, needed: u64, actual: u64 },
    #[error("{path}: brick checksum mismatch at node {node} (level {level}, brick {brick:?}, offset {offset}): stored {stored:#010x}, computed {computed:#010x}")]
    BrickChecksum {
        path: PathBuf,
        node: u64,
        level: usize,
        brick: [u64; 3],
        offset: u64,
        stored: u32,
        computed: u32,
    },
    #[error("input is {actual} bytes but {dims:?} {dtype} after a {header} byte header needs {needed}")]
    InputSize {
        dims: [u64; 3],
        dtype: voxcast_format::DType,
        header: u64,
        needed: u64,
        actual: u64,
    },
    #[error("{0}")]
    Invalid(String),
    #[error("{0}")]
    Format0(#[from] FormatError),
    #[error("cancelled")]
    Cancelled,
    /// Another rank of a parallel conversion failed and said why (see `convert::Group`).
    #[error("rank {rank}: {message}")]
    Rank { rank: usize, message: String },
}

impl VolumeError {
    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> VolumeError {
        let path = path.into();
        move |source| VolumeError::Io { path, source }
    }
    pub(crate) fn format(path: impl Into<PathBuf>) -> impl FnOnce(FormatError) -> VolumeError {
        let path = path.into();
        move |source| VolumeError::Format { path, source }
    }
}
