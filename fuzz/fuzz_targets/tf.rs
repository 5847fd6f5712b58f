#![no_main]
//! Fuzz target `tf`: see `voxcast_fuzz::tf`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| voxcast_fuzz::tf(data));
