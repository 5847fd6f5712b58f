#![no_main]
//! Fuzz target `dicom`: see `voxcast_fuzz::dicom`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| voxcast_fuzz::dicom(data));
