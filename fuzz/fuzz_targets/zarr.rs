#![no_main]
//! Fuzz target `zarr`: see `voxcast_fuzz::zarr`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| voxcast_fuzz::zarr(data));
