#![no_main]
//! Fuzz target `protocol`: see `voxcast_fuzz::protocol`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| voxcast_fuzz::protocol(data));
