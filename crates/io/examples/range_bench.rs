//! What learning chunk ranges costs a store read in place (issue 20 item 2): fill every level-0
//! brick of an OME-Zarr image (Zarr v3, gzip, u16, 64^3 chunks, half zeros) with the reads of
//! the first step (whole boxes through zarrs, `Ranges::Off`) and chunk by chunk with ranges
//! learned (`Ranges::Session`), alternately, each in a fresh volume; medians of the runs.
//!
//! `cargo run --release -p voxcast-io --example range_bench -- SCRATCH_DIR [EDGE] [RUNS] [dense]`

use rayon::prelude::*;
use serde_json::json;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;
use voxcast_io::in_place::{open_in_place_with, Ranges};
use voxcast_io::ImportOptions;
use zarrs::array::{Array, ArraySubset};
use zarrs::filesystem::FilesystemStore;

fn write_store(root: &Path, n: u64, dense: bool) {
    let _ = std::fs::remove_dir_all(root);
    std::fs::create_dir_all(root.join("0")).unwrap();
    let axes = json!([{"name": "z", "type": "space"}, {"name": "y", "type": "space"}, {"name": "x", "type": "space"}]);
    let group = json!({"zarr_format": 3, "node_type": "group", "attributes": {"ome": {"version": "0.5",
        "multiscales": [{"axes": axes, "datasets": [{"path": "0",
            "coordinateTransformations": [{"type": "scale", "scale": [1.0, 1.0, 1.0]}]}]}]}}});
    std::fs::write(root.join("zarr.json"), group.to_string()).unwrap();
    let meta = json!({"zarr_format": 3, "node_type": "array", "shape": [n, n, n], "data_type": "uint16",
        "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [64, 64, 64]}},
        "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
        "fill_value": 0, "codecs": [{"name": "bytes", "configuration": {"endian": "little"}},
            {"name": "gzip", "configuration": {"level": 1}}]});
    std::fs::write(root.join("0/zarr.json"), meta.to_string()).unwrap();
    let data: Vec<u16> = (0..n * n * n)
        .map(|i| {
            let x = i % n;
            if x < n / 2 && !dense {
                0
            } else {
                ((x * 200) as u16).wrapping_add(((i * 2654435761) >> 9) as u16 % 512)
            }
        })
        .collect();
    let store = Arc::new(FilesystemStore::new(root).unwrap());
    let array = Array::open(store, "/0").unwrap();
    array
        .store_array_subset(&ArraySubset::new_with_ranges(&[0..n, 0..n, 0..n]), &data)
        .unwrap();
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(scratch) = args.first() else {
        eprintln!("usage: range_bench SCRATCH_DIR [EDGE] [RUNS] [dense]");
        std::process::exit(2);
    };
    let n: u64 = args.get(1).and_then(|v| v.parse().ok()).unwrap_or(256);
    let runs: usize = args.get(2).and_then(|v| v.parse().ok()).unwrap_or(5);
    let root = Path::new(scratch).join("range-bench.zarr");
    // `dense`: no zero half (every chunk stored and varied: the ranges' pure overhead).
    let dense = args.get(3).is_some_and(|a| a == "dense");
    write_store(&root, n, dense);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let mut times = [Vec::new(), Vec::new()];
    let mut bytes = [0u64; 2];
    for _ in 0..runs {
        for (k, ranges) in [Ranges::Off, Ranges::Session].into_iter().enumerate() {
            let s = open_in_place_with(&root, &ImportOptions::default(), 64, ranges).unwrap();
            let vol = &s.volume;
            let lg = *vol.geometry().level(0);
            let t = Instant::now();
            pool.install(|| {
                (0..lg.brick_count() as usize).into_par_iter().for_each(|i| {
                    let _ = vol.brick_bytes(lg.first_node as usize + i);
                })
            });
            times[k].push(t.elapsed().as_secs_f64());
            bytes[k] = vol.source_read_bytes();
            assert_eq!(vol.read_error(), None);
        }
    }
    let (off, on) = (median(&mut times[0]), median(&mut times[1]));
    println!(
        "{{\"edge\": {n}, \"dense\": {dense}, \"runs\": {runs}, \"bricks_off_s\": {off:.4}, \"bricks_ranges_s\": {on:.4}, \"ratio\": {:.3}, \"bytes\": [{}, {}], \"all_off_s\": {:?}, \"all_ranges_s\": {:?}}}",
        on / off,
        bytes[0],
        bytes[1],
        times[0],
        times[1]
    );
}
