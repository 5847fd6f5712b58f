//! Where a dataset's two files live.

use std::path::{Path, PathBuf};

/// File name of the metadata file (header + octree) inside a dataset directory.
pub const META_FILE: &str = "meta.vxm";
/// File name of the data file (page-aligned bricks) inside a dataset directory.
pub const DATA_FILE: &str = "data.vxd";

/// Name of the link a dataset directory holds, instead of the two files, after a replacement on
/// a filesystem without `RENAME_EXCHANGE`: it names a generation subdirectory
/// (`.gen-ID`) that holds [`META_FILE`] and [`DATA_FILE`]. See docs/format.md, section 1.
pub const CURRENT_LINK: &str = "current";
/// Prefix of a generation subdirectory's name.
pub(crate) const GENERATION_PREFIX: &str = ".gen-";

/// A dataset is one directory holding [`META_FILE`] and [`DATA_FILE`], directly or in the
/// generation its [`CURRENT_LINK`] names; users name the directory.
#[derive(Debug, Clone)]
pub struct DatasetPaths {
    pub dir: PathBuf,
    /// Where the two files are, resolved once so both come from the same generation.
    files: PathBuf,
}

impl DatasetPaths {
    pub fn new(dir: impl AsRef<Path>) -> DatasetPaths {
        let dir = dir.as_ref().to_path_buf();
        let files = match current_generation(&dir) {
            Some(generation) => dir.join(generation),
            None => dir.clone(),
        };
        DatasetPaths { dir, files }
    }
    pub fn meta(&self) -> PathBuf {
        self.files.join(META_FILE)
    }
    pub fn data(&self) -> PathBuf {
        self.files.join(DATA_FILE)
    }
    /// True when `dir` looks like a dataset (has a metadata file).
    pub fn exists(&self) -> bool {
        self.meta().is_file()
    }
}

/// The generation `dir`'s [`CURRENT_LINK`] names, when it is a link to a plain `.gen-` name in
/// `dir` (anything else is not ours and is ignored).
pub(crate) fn current_generation(dir: &Path) -> Option<String> {
    let target = std::fs::read_link(dir.join(CURRENT_LINK)).ok()?;
    let name = target.to_str()?;
    let plain = name.starts_with(GENERATION_PREFIX) && !name.contains('/') && name.len() > GENERATION_PREFIX.len();
    plain.then(|| name.to_string())
}
