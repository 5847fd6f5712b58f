//! Issue 22 item 3: Zarr decompression bombs of every codec zarrs reads here (gzip, zstd, blosc, crc32c
//! around gzip, and a sharded array's inner chunk) are refused while decoding, and the whole
//! test's peak memory (VmHWM) grows by less than [`BOUND`] although each bomb expands to
//! [`BOMB`] bytes. One test in its own binary, so no other test shares the peak.

use std::io::Write;
use std::path::Path;
use voxcast_io::{Format, ImportOptions};

/// What each bomb decompresses to.
const BOMB: usize = 256 << 20;
/// The stated bound on the peak memory the reads may add.
const BOUND: u64 = 48 << 20;

fn peak_rss() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = s.lines().find(|l| l.starts_with("VmHWM:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() * 1024
}

/// `n` zero bytes through `w`, 1 MiB at a time (the test itself must not hold the bomb).
fn zeros_into(mut w: impl Write, n: usize) {
    let buf = vec![0u8; 1 << 20];
    let mut left = n;
    while left > 0 {
        let k = left.min(buf.len());
        w.write_all(&buf[..k]).unwrap();
        left -= k;
    }
}

fn gzip_bomb() -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    zeros_into(&mut e, BOMB);
    e.finish().unwrap()
}

fn zstd_bomb() -> Vec<u8> {
    let mut e = zstd::stream::write::Encoder::new(Vec::new(), 3).unwrap();
    zeros_into(&mut e, BOMB);
    e.finish().unwrap()
}

/// A blosc buffer whose header declares BOMB decoded bytes (what blosc would allocate).
fn blosc_bomb() -> Vec<u8> {
    let mut b = vec![2u8, 1, 0x1, 2];
    b.extend_from_slice(&(BOMB as u32).to_le_bytes());
    b.extend_from_slice(&(1u32 << 16).to_le_bytes());
    b.extend_from_slice(&64u32.to_le_bytes());
    b.resize(64, 0);
    b
}

fn v3(dir: &Path, codecs: serde_json::Value, chunk_key: &str, chunk: &[u8]) {
    std::fs::create_dir_all(dir).unwrap();
    let meta = serde_json::json!({
        "zarr_format": 3, "node_type": "array", "shape": [16, 16, 16], "data_type": "uint16",
        "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [16, 16, 16]}},
        "chunk_key_encoding": {"name": "default"}, "fill_value": 0, "codecs": codecs
    });
    std::fs::write(dir.join("zarr.json"), meta.to_string()).unwrap();
    let path = dir.join(chunk_key);
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, chunk).unwrap();
}

fn v2(dir: &Path, compressor: serde_json::Value, chunk: &[u8]) {
    std::fs::create_dir_all(dir).unwrap();
    let meta = serde_json::json!({
        "zarr_format": 2, "shape": [16, 16, 16], "chunks": [16, 16, 16], "dtype": "<u2",
        "compressor": compressor, "fill_value": 0, "order": "C", "filters": null
    });
    std::fs::write(dir.join(".zarray"), meta.to_string()).unwrap();
    std::fs::write(dir.join("0.0.0"), chunk).unwrap();
}

/// A shard of one 16^3 shard holding 2x2x2 inner chunks of 8^3; inner chunk 0 is `inner`.
fn shard(inner: &[u8]) -> Vec<u8> {
    let mut s = inner.to_vec();
    let mut index = Vec::new();
    index.extend_from_slice(&0u64.to_le_bytes());
    index.extend_from_slice(&(inner.len() as u64).to_le_bytes());
    for _ in 1..8 {
        index.extend_from_slice(&u64::MAX.to_le_bytes());
        index.extend_from_slice(&u64::MAX.to_le_bytes());
    }
    s.extend_from_slice(&index);
    s.extend_from_slice(&crc32c::crc32c(&index).to_le_bytes());
    s
}

#[test]
fn zarr_decompression_bombs_of_every_codec_stay_under_the_memory_bound() {
    let tmp = tempfile::tempdir().unwrap();
    let (gz, zs) = (gzip_bomb(), zstd_bomb());
    let bytes = serde_json::json!({"name": "bytes", "configuration": {"endian": "little"}});
    let named = |n: &str| serde_json::json!({"name": n, "configuration": {}});
    let mut gz_crc = gz.clone();
    gz_crc.extend_from_slice(&crc32c::crc32c(&gz).to_le_bytes());
    let sharding = serde_json::json!([{"name": "sharding_indexed", "configuration": {
        "chunk_shape": [8, 8, 8],
        "codecs": [bytes, {"name": "gzip", "configuration": {"level": 1}}],
        "index_codecs": [bytes, {"name": "crc32c"}], "index_location": "end"}}]);
    type Make<'a> = Box<dyn Fn(&Path) + 'a>;
    let cases: Vec<(&str, Make)> = vec![
        (
            "v3 gzip",
            Box::new(|d| {
                v3(
                    d,
                    serde_json::json!([bytes, {"name": "gzip", "configuration": {"level": 1}}]),
                    "c/0/0/0",
                    &gz,
                )
            }),
        ),
        (
            "v3 zstd",
            Box::new(|d| {
                v3(
                    d,
                    serde_json::json!([bytes, {"name": "zstd", "configuration": {"level": 3, "checksum": false}}]),
                    "c/0/0/0",
                    &zs,
                )
            }),
        ),
        (
            "v3 blosc",
            Box::new(|d| {
                v3(
                    d,
                    serde_json::json!([bytes, {"name": "blosc", "configuration": {"cname": "lz4", "clevel": 5, "shuffle": "noshuffle", "typesize": 2, "blocksize": 0}}]),
                    "c/0/0/0",
                    &blosc_bomb(),
                )
            }),
        ),
        (
            "v3 gzip+crc32c",
            Box::new(|d| {
                v3(
                    d,
                    serde_json::json!([bytes, {"name": "gzip", "configuration": {"level": 1}}, named("crc32c")]),
                    "c/0/0/0",
                    &gz_crc,
                )
            }),
        ),
        (
            "v3 sharded gzip",
            Box::new(|d| v3(d, sharding.clone(), "c/0/0/0", &shard(&gz))),
        ),
        (
            "v2 gzip",
            Box::new(|d| v2(d, serde_json::json!({"id": "gzip", "level": 1}), &gz)),
        ),
        (
            "v2 zstd",
            Box::new(|d| v2(d, serde_json::json!({"id": "zstd", "level": 3}), &zs)),
        ),
        (
            "v2 blosc",
            Box::new(|d| {
                v2(
                    d,
                    serde_json::json!({"id": "blosc", "cname": "lz4", "clevel": 5, "shuffle": 0, "blocksize": 0}),
                    &blosc_bomb(),
                )
            }),
        ),
    ];
    let before = peak_rss();
    for (i, (name, make)) in cases.iter().enumerate() {
        let dir = tmp.path().join(format!("a{i}.zarr"));
        make(&dir);
        let opts = ImportOptions {
            format: Some(Format::Zarr),
            ..Default::default()
        };
        let src = voxcast_io::open(&dir, &opts)
            .unwrap_or_else(|e| panic!("{name}: {e}"))
            .unwrap();
        let mut out = vec![0u8; 16 * 16 * 16 * 2];
        let err = src
            .read_box([0; 3], [16, 16, 16], &mut out)
            .expect_err(&format!("{name}: the bomb was decoded"));
        let msg = err.to_string();
        assert!(
            msg.contains("decompresses to more")
                || msg.contains("larger than")
                || msg.contains("declares")
                || msg.contains("does not fit"),
            "{name}: {msg}"
        );
    }
    let grown = peak_rss().saturating_sub(before);
    eprintln!(
        "peak memory grew by {} KiB over {} bombs of {} MiB",
        grown >> 10,
        cases.len(),
        BOMB >> 20
    );
    assert!(grown < BOUND, "peak memory grew by {grown} bytes (bound {BOUND})");
}
