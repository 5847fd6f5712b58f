//! Rust errors become Python exceptions carrying the Rust message.

use crate::VoxcastError;
use pyo3::exceptions::PyKeyboardInterrupt;
use pyo3::PyErr;
use voxcast_volume::VolumeError;

/// A [`VoxcastError`] with `e`'s message, in Python's words (see [`python_words`]).
pub fn vx(e: impl std::fmt::Display) -> PyErr {
    VoxcastError::new_err(python_words(&e.to_string()))
}

/// The command line's option names in a library message, as this package's keywords:
/// `--force` -> `force=True`, `--max-temp` -> `max_temp=`, ... (the libraries below speak the
/// CLI's language; a Python user has no `--force`).
pub fn python_words(msg: &str) -> String {
    const WORDS: [(&str, &str); 8] = [
        ("--force", "force=True"),
        ("--header-bytes", "header_bytes="),
        ("--max-temp", "max_temp="),
        ("--temp-dir", "temp_dir="),
        ("--array", "array="),
        ("--level", "level="),
        ("--channel", "channel="),
        ("--time", "time="),
    ];
    let mut out = String::with_capacity(msg.len());
    let mut rest = msg;
    'scan: while let Some(i) = rest.find("--") {
        out.push_str(&rest[..i]);
        rest = &rest[i..];
        for (cli, py) in WORDS {
            let whole = rest
                .strip_prefix(cli)
                .is_some_and(|t| !t.starts_with(|c: char| c.is_ascii_alphanumeric() || c == '-'));
            if whole {
                out.push_str(py);
                rest = &rest[cli.len()..];
                continue 'scan;
            }
        }
        out.push_str("--");
        rest = &rest[2..];
    }
    out.push_str(rest);
    out
}

/// A volume-layer error: a cancellation becomes `KeyboardInterrupt`, anything else [`VoxcastError`].
pub fn volume(e: VolumeError) -> PyErr {
    match e {
        VolumeError::Cancelled => PyKeyboardInterrupt::new_err("cancelled"),
        e => vx(e),
    }
}
