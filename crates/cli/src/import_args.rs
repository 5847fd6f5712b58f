//! Command-line options for the importers, flattened into `voxcast convert`.

use std::path::PathBuf;

/// `--rescale`: apply or keep a file's value scaling.
#[derive(clap::ValueEnum, Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum RescaleArg {
    /// Store `stored * slope + intercept` (NIfTI scl_*, DICOM Rescale*): physical values.
    #[default]
    Apply,
    /// Store the values as the file holds them.
    Keep,
}

/// Options that select what to read from a structured input (owned by the importers).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ImportArgs {
    /// Input format, instead of detecting it (nrrd, nifti, tiff, zarr, dicom).
    #[arg(long, value_parser = |s: &str| s.parse::<voxcast_io::Format>())]
    pub format: Option<voxcast_io::Format>,
    /// Zarr: the array to read (path inside the store) instead of OME level 0.
    #[arg(long, value_name = "PATH")]
    pub array: Option<String>,
    /// OME-Zarr: the multiscale level to read (0 = finest).
    #[arg(long, value_name = "N")]
    pub level: Option<u64>,
    /// Index on the channel axis (vector component, colour sample, OME 'c').
    #[arg(long, value_name = "C")]
    pub channel: Option<u64>,
    /// Index on the time axis (NIfTI dim 4, NRRD 'time' axis, OME 't').
    #[arg(long, value_name = "T")]
    pub time: Option<u64>,
    /// Apply or keep value scaling (slope/intercept).
    #[arg(long, value_enum, default_value_t = RescaleArg::Apply)]
    pub rescale: RescaleArg,
    /// Folder for the temporary copy of a gzip-compressed NRRD/NIfTI (default: $TMPDIR); none is
    /// made when `convert` can read the stream as it decompresses (whole slabs fit --memory).
    #[arg(long, value_name = "DIR")]
    pub temp_dir: Option<PathBuf>,
    /// Largest temporary copy allowed, in bytes (K/M/G/T suffixes).
    #[arg(long, value_name = "BYTES", value_parser = crate::progress::parse_size)]
    pub max_temp: Option<u64>,
}

impl ImportArgs {
    /// The importer options these flags ask for.
    pub fn options(&self) -> voxcast_io::ImportOptions {
        voxcast_io::ImportOptions {
            format: self.format,
            array: self.array.clone(),
            level: self.level,
            channel: self.channel,
            time: self.time,
            rescale: match self.rescale {
                RescaleArg::Apply => voxcast_io::RescaleMode::Apply,
                RescaleArg::Keep => voxcast_io::RescaleMode::Keep,
            },
            temp_dir: self.temp_dir.clone(),
            max_temp_bytes: self.max_temp.unwrap_or(u64::MAX),
            forward: None,
        }
    }
}
