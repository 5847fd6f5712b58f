#![no_main]
//! Fuzz target `nrrd`: see `voxcast_fuzz::nrrd`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| voxcast_fuzz::nrrd(data));
