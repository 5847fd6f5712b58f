//! The principal function in this crate is [`open`], which recognises a volume file (or folder) by
//! its content and extension and returns a streaming [`VolumeSource`] for the converter.
//!
//! Formats: NRRD ([`nrrd`]), NIfTI-1/2 ([`nifti`]), TIFF stacks ([`mod@tiff`]), Zarr v2/v3 and
//! OME-Zarr ([`zarr`]), DICOM series ([`dicom`]). Every reader parses headers with checked
//! arithmetic and caps ([`limits`]); a hostile file gives an [`ImportError`], never a panic or a
//! huge allocation.
//!
//! ```no_run
//! let opts = voxcast_io::ImportOptions::default();
//! let src = voxcast_io::open(std::path::Path::new("scan.nii.gz"), &opts)?.expect("a known format");
//! println!("{:?} voxels of {}, spacing {:?}", src.dims(), src.dtype(), src.spacing());
//! # Ok::<(), voxcast_io::ImportError>(())
//! ```

pub mod dicom;
pub mod element;
mod error;
mod gunzip;
pub mod in_place;
pub mod limits;
pub mod nifti;
pub mod nrrd;
mod region;
pub mod select;
pub mod store;
pub mod tiff;
pub mod zarr;
pub mod zarr_guard;

pub use element::RescaleMode;

/// The 3x4 index-to-physical affine of the selected volume from the file's per-axis direction
/// columns (physical step per voxel along each input axis) and its origin: output axis `k` takes
/// the column of input axis `axes[k]`. `None` (the converter then keeps the diagonal of spacing
/// and origin) when an output axis has no column or the result is not invertible.
pub(crate) fn oriented(
    columns: &[Option<[f64; 3]>],
    origin: [f64; 3],
    axes: [Option<usize>; 3],
) -> Option<[[f64; 4]; 3]> {
    let mut m = [[0.0; 4]; 3];
    for (k, a) in axes.iter().enumerate() {
        let col = (*columns.get((*a)?)?)?;
        for r in 0..3 {
            m[r][k] = col[r];
        }
    }
    for r in 0..3 {
        m[r][3] = origin[r];
    }
    let det = voxcast_format::affine_det(&m);
    (m.iter().flatten().all(|v| v.is_finite()) && det.is_finite() && det != 0.0).then_some(m)
}
pub use error::ImportError;
pub use region::{RegionSource, Strided};

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use voxcast_volume::VolumeSource;

/// The formats [`open`] recognises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// NRRD, attached or detached.
    Nrrd,
    /// NIfTI-1 or NIfTI-2.
    Nifti,
    /// A multi-page TIFF or a folder of TIFF slices.
    Tiff,
    /// A Zarr v2/v3 array or (OME-)Zarr group.
    Zarr,
    /// A folder of DICOM slices.
    Dicom,
}

impl std::str::FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> Result<Format, String> {
        Ok(match s.to_ascii_lowercase().as_str() {
            "nrrd" | "nhdr" => Format::Nrrd,
            "nifti" | "nii" => Format::Nifti,
            "tiff" | "tif" => Format::Tiff,
            "zarr" | "ome-zarr" => Format::Zarr,
            "dicom" | "dcm" => Format::Dicom,
            other => return Err(format!("unknown format '{other}' (nrrd, nifti, tiff, zarr, dicom)")),
        })
    }
}

/// Options the user can give an importer (extra dimensions, array names, ...).
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Read this format instead of detecting one.
    pub format: Option<Format>,
    /// Zarr: the array to read (a path inside the store), instead of level 0 of the multiscale image.
    pub array: Option<String>,
    /// OME-Zarr: the multiscale level (dataset index) to read; 0, the finest, by default.
    pub level: Option<u64>,
    /// Index on the channel axis (vector components, colour samples, OME `c`).
    pub channel: Option<u64>,
    /// Index on the time axis (NIfTI dim 4, NRRD `time` kind, OME `t`).
    pub time: Option<u64>,
    /// Apply or keep value scalings (NIfTI `scl_*`, DICOM `Rescale*`).
    pub rescale: RescaleMode,
    /// Where compressed streams are decompressed to; `$TMPDIR` when `None`.
    pub temp_dir: Option<PathBuf>,
    /// Largest temporary file a decompressed stream may take.
    pub max_temp_bytes: u64,
    /// For a converter that reads whole z-slabs in order: a gzip NRRD or NIfTI whose slabs of
    /// these bricks fit this budget is decompressed as it is read, forward only
    /// ([`voxcast_volume::VolumeSource::sequential`]), with no temporary copy. `None` (or a
    /// layout that is not x-then-y-then-z in the file): the temporary copy, which reads at random.
    pub forward: Option<SlabBudget>,
}

/// The converter's brick size and memory budget, for [`ImportOptions::forward`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SlabBudget {
    pub brick: u64,
    pub budget: u64,
}

impl ImportOptions {
    /// Whether a volume of `dims` voxels of `dtype` may be read forward only (see
    /// [`ImportOptions::forward`]).
    pub fn reads_forward(&self, dims: [u64; 3], dtype: voxcast_format::DType) -> bool {
        self.forward.is_some_and(|f| {
            voxcast_volume::convert::whole_slab_bytes(dims, dtype, f.brick).is_some_and(|need| need <= f.budget)
        })
    }
}

impl Default for ImportOptions {
    fn default() -> Self {
        ImportOptions {
            format: None,
            array: None,
            level: None,
            channel: None,
            time: None,
            rescale: RescaleMode::Apply,
            temp_dir: None,
            max_temp_bytes: u64::MAX,
            forward: None,
        }
    }
}

/// The first `n` bytes of a file (fewer if it is shorter), decompressed when it is gzip.
fn peek(path: &Path, n: u64) -> Result<(Vec<u8>, bool), ImportError> {
    let f = File::open(path).map_err(ImportError::io(path))?;
    let mut b = vec![];
    (&f).take(n).read_to_end(&mut b).map_err(ImportError::io(path))?;
    if b.starts_with(&[0x1f, 0x8b]) {
        let mut d = vec![];
        let f = File::open(path).map_err(ImportError::io(path))?;
        // A corrupt stream is the reader's business: detection only needs what decodes.
        let _ = flate2::read::MultiGzDecoder::new(BufReader::new(f))
            .take(n)
            .read_to_end(&mut d);
        return Ok((d, true));
    }
    Ok((b, false))
}

/// Recognise the format of `path` from its content, then its name. `None` = not recognised.
pub fn detect(path: &Path) -> Result<Option<Format>, ImportError> {
    let meta = std::fs::metadata(path).map_err(ImportError::io(path))?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    if meta.is_dir() {
        if zarr::is_zarr(path) {
            return Ok(Some(Format::Zarr));
        }
        let mut tiffs = 0usize;
        let mut others = vec![];
        for e in std::fs::read_dir(path)
            .map_err(ImportError::io(path))?
            .take(limits::MAX_SERIES_FILES)
        {
            let e = e.map_err(ImportError::io(path))?;
            let n = e.file_name().to_string_lossy().to_ascii_lowercase();
            if n.ends_with(".tif") || n.ends_with(".tiff") {
                tiffs += 1;
            } else if e.file_type().map(|t| t.is_file()).unwrap_or(false) && others.len() < 8 {
                others.push(e.path());
            }
        }
        if tiffs > 0 {
            return Ok(Some(Format::Tiff));
        }
        for p in others {
            if dicom::sniff(&peek(&p, 132)?.0) {
                return Ok(Some(Format::Dicom));
            }
        }
        return Err(ImportError::invalid(path, "folder holds no Zarr, TIFF or DICOM data"));
    }
    if name == "zarr.json" || name == ".zarray" || name == ".zgroup" || name == ".zattrs" {
        return Ok(Some(Format::Zarr));
    }
    let (head, _) = peek(path, 600)?;
    if head.starts_with(b"NRRD000") {
        return Ok(Some(Format::Nrrd));
    }
    if nifti::sniff(&head) {
        return Ok(Some(Format::Nifti));
    }
    if tiff::sniff(&head) {
        return Ok(Some(Format::Tiff));
    }
    if dicom::sniff(&head) {
        return Ok(Some(Format::Dicom));
    }
    let ext = [".nrrd", ".nhdr", ".nii", ".nii.gz", ".hdr", ".tif", ".tiff", ".dcm"];
    if let Some(e) = ext.iter().find(|e| name.ends_with(*e)) {
        return Err(ImportError::invalid(
            path,
            format!("named {e} but its content is not that format"),
        ));
    }
    Ok(None)
}

/// Open `path` as an importable volume. `Ok(None)` means the format was not recognised (a raw
/// file, which needs `--dims` and `--dtype`).
pub fn open(path: &Path, opts: &ImportOptions) -> Result<Option<Box<dyn VolumeSource>>, ImportError> {
    let format = match opts.format {
        Some(f) => f,
        None => match detect(path)? {
            Some(f) => f,
            None => return Ok(None),
        },
    };
    let src = match format {
        Format::Nrrd => nrrd::open(path, opts)?,
        Format::Nifti => nifti::open(path, opts)?,
        Format::Tiff => tiff::open(path, opts)?,
        Format::Zarr => zarr::open(path, opts)?,
        Format::Dicom => dicom::open(path, opts)?,
    };
    Ok(Some(src))
}

/// How many channels `path` holds under `opts`: the length of its channel axis (vector
/// components, samples per pixel, OME `c`) when `opts.channel` chooses none, else 1. Opens the
/// input's header only. The converter keeps every channel of an input with several
/// (`voxcast_volume::convert_channels`), opening one source per channel with `channel` set.
pub fn channel_count(path: &Path, opts: &ImportOptions) -> Result<u64, ImportError> {
    match open(path, opts) {
        Ok(_) => Ok(1),
        Err(ImportError::Channels { count, .. }) => Ok(count),
        Err(e) => Err(e),
    }
}
