#![no_main]
//! Fuzz target `meta`: see `voxcast_fuzz::meta`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| voxcast_fuzz::meta(data));
