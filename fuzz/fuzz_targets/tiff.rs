#![no_main]
//! Fuzz target `tiff`: see `voxcast_fuzz::tiff`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| voxcast_fuzz::tiff(data));
