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

/// Parse a byte count with an optional K, M, G or T suffix (powers of 1024).
fn parse_bytes(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let (num, mul) = match t.char_indices().last() {
        Some((i, c)) if c.is_ascii_alphabetic() => {
            let m = match c.to_ascii_uppercase() {
                'K' => 1u64 << 10,
                'M' => 1 << 20,
                'G' => 1 << 30,
                'T' => 1 << 40,
                _ => return Err(format!("unknown size suffix in '{s}' (K, M, G, T)")),
            };
            (&t[..i], m)
        }
        _ => (t, 1),
    };
    num.trim()
        .parse::<u64>()
        .ok()
        .and_then(|n| n.checked_mul(mul))
        .ok_or_else(|| format!("'{s}' is not a byte count"))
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
    /// Folder for the temporary copy of a gzip-compressed NRRD/NIfTI (default: $TMPDIR).
    #[arg(long, value_name = "DIR")]
    pub temp_dir: Option<PathBuf>,
    /// Largest temporary copy allowed, in bytes (K/M/G/T suffixes).
    #[arg(long, value_name = "BYTES", value_parser = parse_bytes)]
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
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_counts_take_suffixes() {
        assert_eq!(parse_bytes("123"), Ok(123));
        assert_eq!(parse_bytes("4K"), Ok(4096));
        assert_eq!(parse_bytes("2g"), Ok(2 << 30));
        assert!(parse_bytes("3X").is_err());
        assert!(parse_bytes("99999999999T").is_err());
    }
}
