//! Where a dataset's two files live.

use std::path::{Path, PathBuf};

/// File name of the metadata file (header + octree) inside a dataset directory.
pub const META_FILE: &str = "meta.vxm";
/// File name of the data file (page-aligned bricks) inside a dataset directory.
pub const DATA_FILE: &str = "data.vxd";

/// A dataset is one directory holding [`META_FILE`] and [`DATA_FILE`]; users name the directory.
#[derive(Debug, Clone)]
pub struct DatasetPaths {
    pub dir: PathBuf,
}

impl DatasetPaths {
    pub fn new(dir: impl AsRef<Path>) -> DatasetPaths {
        DatasetPaths {
            dir: dir.as_ref().to_path_buf(),
        }
    }
    pub fn meta(&self) -> PathBuf {
        self.dir.join(META_FILE)
    }
    pub fn data(&self) -> PathBuf {
        self.dir.join(DATA_FILE)
    }
    /// True when `dir` looks like a dataset (has a metadata file).
    pub fn exists(&self) -> bool {
        self.meta().is_file()
    }
}
