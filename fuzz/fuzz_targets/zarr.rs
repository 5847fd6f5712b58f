#![no_main]
//! Fuzz the Zarr reader: the input is split at the first NUL into the root `zarr.json` (or
//! `.zattrs` when it starts with 'v2') and the array's `zarr.json`; one chunk of zeros exists.
use libfuzzer_sys::fuzz_target;

#[path = "common.rs"]
mod common;

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("s.zarr");
    std::fs::create_dir_all(root.join("0/c/0/0")).unwrap();
    let (a, b) = match data.iter().position(|&c| c == 0) {
        Some(i) => (&data[..i], &data[i + 1..]),
        None => (data, &[][..]),
    };
    if a.starts_with(b"v2") {
        std::fs::write(root.join(".zattrs"), &a[2..]).unwrap();
        std::fs::write(root.join(".zgroup"), br#"{"zarr_format":2}"#).unwrap();
        std::fs::write(root.join("0/.zarray"), b).unwrap();
    } else {
        std::fs::write(root.join("zarr.json"), a).unwrap();
        std::fs::write(root.join("0/zarr.json"), b).unwrap();
    }
    std::fs::write(root.join("0/c/0/0/0"), [0u8; 64]).unwrap();
    common::run(voxcast_io::Format::Zarr, dir.path(), &root);
});
