#![no_main]
//! Fuzz the Tiff reader: the input is one file.
use libfuzzer_sys::fuzz_target;

#[path = "common.rs"]
mod common;

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.tif");
    std::fs::write(&path, data).unwrap();
    common::run(voxcast_io::Format::Tiff, dir.path(), &path);
});
