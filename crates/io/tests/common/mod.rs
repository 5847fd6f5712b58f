//! The manifest written by `fixtures/make_fixtures.py`, shared by the fixture tests.

use std::path::{Path, PathBuf};
use voxcast_io::{ImportOptions, RescaleMode};

/// The fixture folder, or `None` (with a notice) when `VOXCAST_FIXTURES` is unset.
pub fn fixtures() -> Option<PathBuf> {
    match std::env::var_os("VOXCAST_FIXTURES") {
        Some(d) => Some(PathBuf::from(d)),
        None => {
            // Written to the stream itself, not eprintln!, so the test harness does not capture it.
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr(),
                "VOXCAST_FIXTURES is unset: skipping the importer fixture tests (scripts/ci/io.sh runs them)"
            );
            None
        }
    }
}

/// One fixture: an input, the raw file of the voxels it must give, and how to read it.
pub struct Case {
    pub name: String,
    pub input: PathBuf,
    pub raw: PathBuf,
    pub dims: [u64; 3],
    pub dtype: voxcast_format::DType,
    pub spacing: [f64; 3],
    /// The index-to-physical affine the importer must keep (issue 21), when the fixture says.
    pub affine: Option<[[f64; 4]; 3]>,
    /// The file says it holds labels.
    pub labels: bool,
    pub opts: ImportOptions,
}

/// Every fixture of the manifest in `dir`.
pub fn cases(dir: &Path) -> Vec<Case> {
    let text = std::fs::read_to_string(dir.join("manifest.json")).expect("manifest.json");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let arr3 = |x: &serde_json::Value| -> [f64; 3] { [0, 1, 2].map(|i| x[i].as_f64().unwrap()) };
    v.as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let o = &c["options"];
            let opts = ImportOptions {
                time: o["time"].as_u64(),
                channel: o["channel"].as_u64(),
                array: o["array"].as_str().map(str::to_string),
                level: o["level"].as_u64(),
                rescale: if o["rescale"].as_str() == Some("keep") {
                    RescaleMode::Keep
                } else {
                    RescaleMode::Apply
                },
                ..Default::default()
            };
            Case {
                name: c["name"].as_str().unwrap().to_string(),
                input: dir.join(c["input"].as_str().unwrap()),
                raw: dir.join(c["raw"].as_str().unwrap()),
                dims: arr3(&c["dims"]).map(|d| d as u64),
                dtype: c["dtype"].as_str().unwrap().parse().unwrap(),
                spacing: arr3(&c["spacing"]),
                affine: c["affine"]
                    .as_array()
                    .map(|rows| std::array::from_fn(|r| std::array::from_fn(|k| rows[r][k].as_f64().unwrap()))),
                labels: c["labels"].as_bool().unwrap_or(false),
                opts,
            }
        })
        .collect()
}
