//! What a path given on the command line is, and the one-line answers when it is not what the
//! command needs: inputs are classified before any work (a dataset, a volume to convert, a raw
//! file, a folder, nothing), and outputs are checked before any work (the folder exists, the name
//! is one voxcast can write), so a mistake costs milliseconds, not a render or a conversion.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use voxcast_io::Format;
use voxcast_render::Image;
use voxcast_volume::{Access, DatasetPaths, TreeVolume};

/// What an input path holds.
#[derive(Debug)]
pub enum Input {
    /// A Voxcast dataset directory (it has `meta.vxm`).
    Dataset,
    /// Nothing at this path.
    Missing,
    /// A file or folder the importers read: convert it first.
    Importable(Format, bool),
    /// A folder that is neither a dataset nor a volume the importers recognise.
    Folder,
    /// A regular file the importers do not recognise: a raw volume (needs `--dims` and `--dtype`).
    Raw,
    /// A file named like an importable format whose content is not that format (the importer's line).
    Unreadable(String),
    /// A device, socket or pipe.
    Special,
}

/// Decide what `path` is, reading at most a few hundred bytes of it.
pub fn classify(path: &Path) -> Input {
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(_) => return Input::Missing,
    };
    if meta.is_dir() && DatasetPaths::new(path).exists() {
        return Input::Dataset;
    }
    if !meta.is_dir() && !meta.is_file() {
        return Input::Special;
    }
    match voxcast_io::detect(path) {
        Ok(Some(f)) => Input::Importable(f, meta.is_dir()),
        Ok(None) => Input::Raw,
        Err(_) if meta.is_dir() => Input::Folder,
        Err(e) => Input::Unreadable(e.to_string()),
    }
}

/// `a NIfTI file`, `a Zarr store`, ...
fn format_name(f: Format, dir: bool) -> &'static str {
    match (f, dir) {
        (Format::Nrrd, _) => "an NRRD file",
        (Format::Nifti, _) => "a NIfTI file",
        (Format::Tiff, false) => "a TIFF file",
        (Format::Tiff, true) => "a folder of TIFF slices",
        (Format::Zarr, _) => "a Zarr store",
        (Format::Dicom, false) => "a DICOM file",
        (Format::Dicom, true) => "a folder of DICOM slices",
    }
}

/// A dataset name for the `voxcast convert` hint: `scan.nii.gz` -> `scan.vxc`.
fn dataset_name(path: &Path) -> String {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "volume".into());
    let stem = name.split('.').find(|s| !s.is_empty()).unwrap_or("volume");
    format!("{stem}.vxc")
}

/// The line for an input that is not a dataset, for a command that needs one. `raw_renders`:
/// the command can also render a raw file directly (`render` with `--dims` and `--dtype`).
pub fn not_a_dataset(path: &Path, what: &Input, raw_renders: bool) -> String {
    let p = path.display();
    let out = dataset_name(path);
    match what {
        Input::Dataset => format!("{p} is a dataset"),
        Input::Missing => format!("{p}: no such file or directory"),
        Input::Importable(f, dir) => format!(
            "{p} is {}, not a Voxcast dataset; convert it first: voxcast convert {p} -o {out}",
            format_name(*f, *dir)
        ),
        Input::Folder => format!(
            "{p} is a folder but not a Voxcast dataset (no meta.vxm) nor a Zarr, TIFF or DICOM folder; \
             give a dataset made by voxcast convert"
        ),
        Input::Raw if raw_renders => format!(
            "{p} is not a Voxcast dataset; render it as a raw file with --dims W,H,D and --dtype TYPE, \
             or convert it first: voxcast convert {p} --dims W,H,D --dtype TYPE -o {out}"
        ),
        Input::Raw => format!(
            "{p} is a file, not a Voxcast dataset; if it is a raw volume convert it first: \
             voxcast convert {p} --dims W,H,D --dtype TYPE -o {out}"
        ),
        Input::Unreadable(e) => format!("{e}; not a Voxcast dataset either"),
        Input::Special => format!("{p} is not a regular file or folder"),
    }
}

/// Open the dataset at `path`, or say in one line what `path` is and what to do with it.
pub fn open_dataset(path: &Path, access: Access) -> Result<TreeVolume> {
    match classify(path) {
        Input::Dataset => {
            TreeVolume::open_with(path, access).with_context(|| format!("{} is not a valid dataset", path.display()))
        }
        other => bail!("{}", not_a_dataset(path, &other, false)),
    }
}

/// Brick edge of an OME-Zarr image read in place (the thesis's choice for large data; a store
/// has no brick size of its own, and `render` has no option for it).
pub const IN_PLACE_BRICK: u64 = 64;

/// The `--s3-endpoint` of this run, set once by the command that parsed it.
static S3_ENDPOINT: std::sync::OnceLock<Option<String>> = std::sync::OnceLock::new();

/// Record `--s3-endpoint` (the first call wins; a command runs once per process).
pub fn set_s3_endpoint(endpoint: Option<String>) {
    let _ = S3_ENDPOINT.set(endpoint);
}

/// Whether `path` is a remote store's URL (`http(s)://`, `s3://`), read in place.
pub fn is_remote(path: &Path) -> bool {
    path.to_str().is_some_and(voxcast_io::store::is_remote)
}

/// Whether `path`, classified as `what`, is an OME-Zarr multiscale image that `render` and
/// `info` read in place (docs/in-place.md): a local one, or any remote store URL (what it holds
/// is checked when it is opened).
pub fn is_store(path: &Path, what: &Input) -> bool {
    is_remote(path)
        || matches!(what, Input::Importable(Format::Zarr, true)) && voxcast_io::in_place::is_multiscale(path)
}

/// Open the OME-Zarr image at `path` (a folder or a remote store's URL) in place.
pub fn open_store(path: &Path) -> Result<voxcast_io::in_place::InPlace> {
    let opts = voxcast_io::ImportOptions::default();
    match path.to_str().filter(|p| voxcast_io::store::is_remote(p)) {
        Some(url) => {
            let remote = voxcast_io::store::RemoteOptions {
                s3_endpoint: S3_ENDPOINT.get().cloned().flatten(),
                ..voxcast_io::store::RemoteOptions::from_env()
            };
            voxcast_io::in_place::open_location_in_place(url, &remote, &opts, IN_PLACE_BRICK)
        }
        None => voxcast_io::in_place::open_in_place(path, &opts, IN_PLACE_BRICK),
    }
    .with_context(|| format!("cannot read {} in place", path.display()))
}

/// Channel `channel` of the dataset at `dir`, or the OME-Zarr image there read in place (one
/// channel).
pub fn open_volume(dir: &Path, access: Access, channel: u32) -> Result<TreeVolume> {
    if is_store(dir, &classify(dir)) {
        if channel != 0 {
            bail!(
                "channel {channel} does not exist: {} is read in place as one channel (0)",
                dir.display()
            );
        }
        return Ok(open_store(dir)?.volume);
    }
    TreeVolume::open_channel(dir, access, channel).with_context(|| format!("cannot open dataset {}", dir.display()))
}

/// Check, before any work, that a file can be written at `path`: its folder exists and is a
/// folder, and `path` itself is not a folder. `what` names the file in the message.
pub fn check_output_file(path: &Path, what: &str) -> Result<()> {
    let p = path.display();
    if path.as_os_str().is_empty() {
        bail!("the {what} path is empty");
    }
    if path.is_dir() {
        bail!("{p} is a folder; give a file name for the {what}");
    }
    check_parent(path, what)
}

/// Check, before any work, that the folder `path` would be written into exists and is a folder.
pub fn check_parent(path: &Path, what: &str) -> Result<()> {
    let p = path.display();
    let parent = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    match std::fs::metadata(&parent) {
        Err(_) => bail!(
            "cannot write the {what} {p}: the folder {} does not exist",
            parent.display()
        ),
        Ok(m) if !m.is_dir() => bail!("cannot write the {what} {p}: {} is not a folder", parent.display()),
        Ok(m) if m.permissions().readonly() && !is_root() => {
            bail!("cannot write the {what} {p}: {} is read-only", parent.display())
        }
        Ok(_) => Ok(()),
    }
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() == 0 }
}

/// [`check_output_file`] for an image: also the name must end in `.png`, the only format
/// voxcast writes (a `.jpg` name would otherwise get PNG bytes).
pub fn check_output_png(path: &Path, what: &str) -> Result<()> {
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase());
    if ext.as_deref() != Some("png") {
        bail!(
            "{}: voxcast writes PNG images only; give the {what} a name ending in .png",
            path.display()
        );
    }
    check_output_file(path, what)
}

/// Write `img` to `path` through a temporary file in the same folder, renamed into place, so a
/// failed write leaves nothing behind and never half an image.
pub fn write_png(img: &Image, path: &Path) -> Result<()> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.voxcast-tmp-{}", std::process::id()));
    let written = img
        .write_png(&tmp)
        .map_err(anyhow::Error::from)
        .and_then(|()| std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display())));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}
