#![no_main]
//! Fuzz target `nifti`: see `voxcast_fuzz::nifti`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| voxcast_fuzz::nifti(data));
