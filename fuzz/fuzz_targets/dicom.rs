#![no_main]
//! Fuzz the DICOM reader: the input is one slice file of a series folder.
use libfuzzer_sys::fuzz_target;

#[path = "common.rs"]
mod common;

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().unwrap();
    let series = dir.path().join("series");
    std::fs::create_dir(&series).unwrap();
    // The reader only looks at files with a DICM signature: give every input one.
    let mut file = vec![0u8; 128];
    file.extend_from_slice(b"DICM");
    file.extend_from_slice(data);
    std::fs::write(series.join("IM1"), file).unwrap();
    common::run(voxcast_io::Format::Dicom, dir.path(), &series);
});
