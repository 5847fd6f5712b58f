//! Issue 20: an OME-Zarr image read in place. Stores are written here (metadata as JSON, every
//! chunk and shard encoded by zarrs itself): Zarr v2 and v3, sharded or not, shapes that are
//! multiples of neither the chunk nor the brick, u8, u16 and f32. Every brick of every level the
//! store has equals the store's voxels bit for bit (shared borders included); every computed
//! level equals what `convert` writes from the same level 0; a missing chunk reads as the fill
//! value and a corrupt or short chunk fails the read with a line naming it.

use serde_json::json;
use std::path::Path;
use std::sync::Arc;
use voxcast_format::Voxel;
use voxcast_io::in_place::{open_in_place_with, LevelOrigin, Ranges};
use voxcast_io::ImportOptions;
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::{Brick, MemorySource, TreeVolume};
use zarrs::array::{Array, ArraySubset, Element};
use zarrs::filesystem::FilesystemStore;

/// x, y, z: a multiple of neither the chunk (10) nor the brick's cells (15).
const DIMS: [u64; 3] = [45, 38, 29];
const CHUNK: u64 = 10;
const BRICK: u64 = 16;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    V2,
    V3,
    V3Sharded,
}

trait Sample: Voxel + Element + Copy {
    const V2: &'static str;
    const V3: &'static str;
    fn make(i: u64) -> Self;
}
impl Sample for u8 {
    const V2: &'static str = "|u1";
    const V3: &'static str = "uint8";
    fn make(i: u64) -> u8 {
        (i * 37 % 251) as u8
    }
}
impl Sample for u16 {
    const V2: &'static str = "<u2";
    const V3: &'static str = "uint16";
    fn make(i: u64) -> u16 {
        (i * 7919 % 65521) as u16
    }
}
impl Sample for f32 {
    const V2: &'static str = "<f4";
    const V3: &'static str = "float32";
    fn make(i: u64) -> f32 {
        ((i * 7919 % 10007) as f32 - 5000.0) * 0.37
    }
}

/// Level `k` of the store: level 0 sampled every 2^k voxels (`ceil(n / 2^k)` per axis, the
/// shape `[::2^k]` gives), with its dims.
fn level_data<T: Sample>(k: u32) -> (Vec<T>, [u64; 3]) {
    level_data_axes([k; 3])
}

/// A store level with per-axis factors `2^e` (x, y, z): level 0 sampled every `2^e[a]` voxels
/// along axis `a`.
fn level_data_axes<T: Sample>(e: [u32; 3]) -> (Vec<T>, [u64; 3]) {
    let f = e.map(|e| 1u64 << e);
    let d = [0, 1, 2].map(|a| DIMS[a].div_ceil(f[a]));
    let mut v = Vec::with_capacity(d.iter().product::<u64>() as usize);
    for z in 0..d[2] {
        for y in 0..d[1] {
            for x in 0..d[0] {
                v.push(T::make((z * f[2] * DIMS[1] + y * f[1]) * DIMS[0] + x * f[0]));
            }
        }
    }
    (v, d)
}

fn write_json(path: &Path, v: serde_json::Value) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
}

/// Write a store with `levels` store levels (datasets "0", "1", ...), the fill value 0.
fn write_store<T: Sample>(root: &Path, kind: Kind, levels: u32) {
    write_store_axes::<T>(root, kind, &(0..levels).map(|k| [k; 3]).collect::<Vec<_>>());
}

/// Write a store whose dataset `k` has the per-axis factors `2^exps[k][a]` (x, y, z) against
/// dataset 0 (exps[0] is [0, 0, 0]).
fn write_store_axes<T: Sample>(root: &Path, kind: Kind, exps: &[[u32; 3]]) {
    let axes = json!([{"name": "z", "type": "space"}, {"name": "y", "type": "space"}, {"name": "x", "type": "space"}]);
    let datasets: Vec<_> = exps
        .iter()
        .enumerate()
        .map(|(k, e)| {
            let s = e.map(|e| (1u64 << e) as f64 * 0.5);
            json!({"path": k.to_string(), "coordinateTransformations": [{"type": "scale", "scale": [s[2], s[1], s[0]]}]})
        })
        .collect();
    match kind {
        Kind::V2 => {
            write_json(&root.join(".zgroup"), json!({"zarr_format": 2}));
            write_json(
                &root.join(".zattrs"),
                json!({"multiscales": [{"version": "0.4", "axes": axes, "datasets": datasets}]}),
            );
        }
        _ => write_json(
            &root.join("zarr.json"),
            json!({"zarr_format": 3, "node_type": "group", "attributes": {"ome": {"version": "0.5",
                "multiscales": [{"axes": axes, "datasets": datasets}]}}}),
        ),
    }
    let store = Arc::new(FilesystemStore::new(root).unwrap());
    for (k, &e) in exps.iter().enumerate() {
        let (data, d) = level_data_axes::<T>(e);
        let shape = json!([d[2], d[1], d[0]]);
        let c = json!([CHUNK, CHUNK, CHUNK]);
        let bytes = json!({"name": "bytes", "configuration": {"endian": "little"}});
        let gzip = json!({"name": "gzip", "configuration": {"level": 1}});
        let meta = match kind {
            Kind::V2 => json!({"zarr_format": 2, "shape": shape, "chunks": c, "dtype": T::V2,
                "compressor": null, "fill_value": 0, "order": "C", "filters": null}),
            Kind::V3 => json!({"zarr_format": 3, "node_type": "array", "shape": shape, "data_type": T::V3,
                "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": c}},
                "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
                "fill_value": 0, "codecs": [bytes, gzip]}),
            Kind::V3Sharded => json!({"zarr_format": 3, "node_type": "array", "shape": shape, "data_type": T::V3,
                "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [2 * CHUNK, 2 * CHUNK, 2 * CHUNK]}},
                "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
                "fill_value": 0, "codecs": [{"name": "sharding_indexed", "configuration": {
                    "chunk_shape": c, "codecs": [bytes, gzip],
                    "index_codecs": [bytes, {"name": "crc32c"}], "index_location": "end"}}]}),
        };
        let file = if kind == Kind::V2 { ".zarray" } else { "zarr.json" };
        write_json(&root.join(k.to_string()).join(file), meta);
        let array = Array::open(store.clone(), &format!("/{k}")).unwrap();
        let subset = ArraySubset::new_with_ranges(&[0..d[2], 0..d[1], 0..d[0]]);
        array.store_array_subset(&subset, &data).unwrap();
    }
}

/// Level `l` of the geometry as the store defines it: the store's level with its far layers
/// (the ones `[::2^l]` lacks against the geometry) repeating its last.
fn expected_level<T: Sample>(vol: &TreeVolume, l: usize) -> Vec<T> {
    let (have, d) = level_data::<T>(l as u32);
    let want = vol.geometry().level(l).dims;
    let mut v = Vec::with_capacity(want.iter().product::<u64>() as usize);
    for z in 0..want[2] {
        for y in 0..want[1] {
            for x in 0..want[0] {
                let (x, y, z) = (x.min(d[0] - 1), y.min(d[1] - 1), z.min(d[2] - 1));
                v.push(have[((z * d[1] + y) * d[0] + x) as usize]);
            }
        }
    }
    v
}

/// Every brick of level `l`, every voxel it stores (borders included), against `want` (the
/// whole level, x fastest). The first mismatch, if any.
fn check_bricks<T: Sample>(vol: &TreeVolume, l: usize, want: &[T]) -> Result<(), String> {
    let g = vol.geometry();
    let lg = g.level(l);
    for bz in 0..lg.bricks[2] {
        for by in 0..lg.bricks[1] {
            for bx in 0..lg.bricks[0] {
                let b = [bx, by, bz];
                let ni = g.node_index(l, b) as usize;
                let (o, v) = (g.brick_origin(b), g.brick_valid(l, b));
                let Brick::Stored(vals, ix) = vol.brick::<T>(ni) else {
                    return Err(format!("level {l} brick {b:?} is not stored"));
                };
                for z in 0..v[2] as usize {
                    for y in 0..v[1] as usize {
                        for x in 0..v[0] as usize {
                            let got = vals[(ix.z()[z] + ix.y()[y] + ix.x()[x]) as usize];
                            let p = [o[0] + x as u64, o[1] + y as u64, o[2] + z as u64];
                            let w = want[((p[2] * lg.dims[1] + p[1]) * lg.dims[0] + p[0]) as usize];
                            if got.bits() != w.bits() {
                                return Err(format!(
                                    "level {l} brick {b:?} voxel {p:?}: {got:?} but the store has {w:?}"
                                ));
                            }
                        }
                    }
                }
            }
        }
    }
    Ok(())
}

fn open(root: &Path) -> voxcast_io::in_place::InPlace {
    // No range cache (tests never write the real home's; tests/range_cache.rs tests it).
    open_in_place_with(root, &ImportOptions::default(), BRICK, Ranges::Session).unwrap()
}

/// Stores with a level per halving: every level the store has is read bit for bit.
fn store_levels_are_the_store<T: Sample>(kind: Kind) {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("img.zarr");
    write_store::<T>(&root, kind, 3);
    let s = open(&root);
    let vol = &s.volume;
    assert_eq!(vol.geometry().level_count(), 3, "{kind:?}");
    assert!(s.unused.is_empty(), "{:?}", s.unused);
    for l in 0..3 {
        assert!(matches!(s.levels[l], LevelOrigin::Store { .. }), "{kind:?} level {l}");
        check_bricks(vol, l, &expected_level::<T>(vol, l)).unwrap_or_else(|e| panic!("{kind:?}: {e}"));
    }
    assert_eq!(vol.read_error(), None);
    assert!(vol.source_read_bytes() > 0);
    // Without chunk ranges (whole boxes through zarrs), the same voxels.
    let off = open_in_place_with(&root, &ImportOptions::default(), BRICK, Ranges::Off).unwrap();
    for l in 0..3 {
        check_bricks(&off.volume, l, &expected_level::<T>(&off.volume, l)).unwrap_or_else(|e| panic!("{kind:?}: {e}"));
    }
    assert_eq!(off.volume.range_counts().unwrap().0, Default::default());
}

#[test]
fn v2_u8_levels_are_the_store() {
    store_levels_are_the_store::<u8>(Kind::V2);
}

#[test]
fn v3_u16_levels_are_the_store() {
    store_levels_are_the_store::<u16>(Kind::V3);
}

#[test]
fn v3_sharded_f32_levels_are_the_store() {
    store_levels_are_the_store::<f32>(Kind::V3Sharded);
}

/// A store with level 0 only: the computed levels are, byte for byte, what `convert` writes.
fn computed_levels_are_converted<T: Sample>(kind: Kind) {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("img.zarr");
    write_store::<T>(&root, kind, 1);
    let s = open(&root);
    assert_eq!(s.levels[1], LevelOrigin::Computed);
    let (level0, _) = level_data::<T>(0);
    let out = tmp.path().join("c.vxc");
    let opts = ConvertOptions {
        brick: BRICK,
        threads: Some(2),
        ..Default::default()
    };
    convert(&MemorySource::from_voxels(DIMS, &level0), &out, &opts, &NoProgress).unwrap();
    let conv = TreeVolume::open(&out).unwrap();
    assert_eq!(conv.geometry(), s.volume.geometry());
    check_bricks(&s.volume, 0, &level0).unwrap();
    for l in 1..conv.geometry().level_count() {
        let d = conv.geometry().level(l).dims;
        let mut want = vec![T::default(); d.iter().product::<u64>() as usize];
        conv.read_box(l, [0; 3], d, &mut want).unwrap();
        check_bricks(&s.volume, l, &want).unwrap_or_else(|e| panic!("{kind:?}: {e}"));
    }
    assert_eq!(s.volume.read_error(), None);
}

#[test]
fn v2_u16_computed_levels_are_converted() {
    computed_levels_are_converted::<u16>(Kind::V2);
}

#[test]
fn v3_sharded_u8_computed_levels_are_converted() {
    computed_levels_are_converted::<u8>(Kind::V3Sharded);
}

#[test]
fn v3_f32_computed_levels_are_converted() {
    computed_levels_are_converted::<f32>(Kind::V3);
}

/// The store level `e` (x, y, z powers of two) on the volume's grid for those per-axis levels
/// (far layers repeating its last), then halved along z, with the converter's filter and its
/// rounding, until z is as coarse as x and y: what level `e[0]` of the volume must hold.
fn halved_in_z<T: Sample>(vol: &TreeVolume, e: [u32; 3]) -> Vec<T> {
    let (have, hd) = level_data_axes::<T>(e);
    let g = vol.geometry();
    let mut d = [0, 1, 2].map(|a| g.level(e[a] as usize).dims[a]);
    let mut v = Vec::new();
    for z in 0..d[2] {
        for y in 0..d[1] {
            for x in 0..d[0] {
                let (x, y, z) = (x.min(hd[0] - 1), y.min(hd[1] - 1), z.min(hd[2] - 1));
                v.push(have[((z * hd[1] + y) * hd[0] + x) as usize]);
            }
        }
    }
    for level in e[2] + 1..=e[0] {
        let nz = g.level(level as usize).dims[2];
        let plane = (d[0] * d[1]) as usize;
        let at = |k: i64| k.clamp(0, d[2] as i64 - 1) as usize * plane;
        let mut out = Vec::with_capacity(plane * nz as usize);
        for k in 0..nz as i64 {
            for i in 0..plane {
                let f = |dk: i64| v[at(2 * k + dk) + i].to_f64();
                out.push(T::from_f64((0.25 * f(-1) + 0.5 * f(0)) + 0.25 * f(1)));
            }
        }
        (v, d[2]) = (out, nz);
    }
    v
}

/// Levels with per-axis factors (1, 2, 2 and 2, 4, 4 in z, y, x, as anisotropic microscopy
/// writes; or z never halved) serve the levels of their coarsest axes: read from the store and
/// halved along z, exactly as the converter's filter halves an axis, and the volume's finer
/// levels are not read for them.
fn anisotropic_levels<T: Sample>(kind: Kind, exps: &[[u32; 3]]) {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("img.zarr");
    write_store_axes::<T>(&root, kind, exps);
    let s = open(&root);
    let vol = &s.volume;
    assert_eq!(vol.geometry().level_count(), 3);
    assert!(s.unused.is_empty(), "{:?}", s.unused);
    for &e in &exps[1..] {
        let l = e[0] as usize;
        match &s.levels[l] {
            LevelOrigin::Store { halvings, shift, .. } => {
                assert_eq!(*halvings, [0, 0, e[0] - e[2]], "{kind:?} level {l}");
                assert_eq!(*shift, [0.0; 3]);
            }
            o => panic!("{kind:?} level {l}: {o:?}"),
        }
    }
    // The coarse levels first, so their reads are counted before level 0 is.
    for l in (1..3).rev() {
        let e = exps.iter().find(|e| e[0] == l as u32).unwrap();
        check_bricks(vol, l, &halved_in_z::<T>(vol, *e)).unwrap_or_else(|e| panic!("{kind:?}: {e}"));
    }
    let level0 = DIMS.iter().product::<u64>() * T::DTYPE.size() as u64;
    let read = vol.source_read_bytes();
    assert!(
        read < level0 / 2,
        "{kind:?}: the coarse levels read {read} bytes, level 0 is {level0}"
    );
    check_bricks(vol, 0, &expected_level::<T>(vol, 0)).unwrap();
    assert_eq!(vol.read_error(), None);
}

#[test]
fn v3_u16_levels_of_1_2_2_are_halved_in_z() {
    anisotropic_levels::<u16>(Kind::V3, &[[0, 0, 0], [1, 1, 0], [2, 2, 1]]);
}

#[test]
fn v2_f32_levels_that_keep_z_are_halved_twice() {
    anisotropic_levels::<f32>(Kind::V2, &[[0, 0, 0], [1, 1, 0], [2, 2, 0]]);
}

/// A level finer than level 0 on an axis, or a grid that does not cover what its factors say,
/// is not used: it is computed, and `unused` says why.
#[test]
fn levels_that_do_not_fit_are_computed() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("img.zarr");
    write_store::<u16>(&root, Kind::V3, 3);
    let meta = root.join("zarr.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&meta).unwrap()).unwrap();
    let ds = &mut v["attributes"]["ome"]["multiscales"][0]["datasets"];
    // Level 1 finer than level 0 in z; level 2's grid (halved in z) labelled as z kept.
    ds[1]["coordinateTransformations"][0]["scale"] = json!([0.25, 1.0, 1.0]);
    ds[2]["coordinateTransformations"][0]["scale"] = json!([0.5, 2.0, 2.0]);
    write_json(&meta, v);
    let s = open(&root);
    assert_eq!(s.levels[1], LevelOrigin::Computed);
    assert_eq!(s.levels[2], LevelOrigin::Computed);
    assert_eq!(s.unused.len(), 2, "{:?}", s.unused);
    assert!(s.unused[0].contains("powers of two"), "{:?}", s.unused);
    assert!(s.unused[1].contains("does not cover"), "{:?}", s.unused);
}

/// A chunk that does not exist is the fill value, never an error.
#[test]
fn a_missing_chunk_is_the_fill_value() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("img.zarr");
    write_store::<u16>(&root, Kind::V2, 1);
    // Chunk (z, y, x) = (1, 2, 3) of level 0: voxels z 10..20, y 20..30, x 30..40.
    std::fs::remove_file(root.join("0").join("1.2.3")).unwrap();
    let s = open(&root);
    let (mut want, _) = level_data::<u16>(0);
    for z in 10..20 {
        for y in 20..30 {
            for x in 30..40 {
                want[((z * DIMS[1] + y) * DIMS[0] + x) as usize] = 0;
            }
        }
    }
    check_bricks(&s.volume, 0, &want).unwrap();
    assert_eq!(s.volume.read_error(), None);
}

/// A chunk whose bytes are short, or garbage under gzip, fails the read of every brick over it
/// with one line naming the store; the brick reads as zeros (the frame is then refused).
#[test]
fn a_short_or_corrupt_chunk_is_an_error() {
    for (kind, chunk) in [(Kind::V2, "1.2.3"), (Kind::V3, "c/1/2/3")] {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().join("img.zarr");
        write_store::<u16>(&root, kind, 1);
        let file = root.join("0").join(chunk);
        let bytes = std::fs::read(&file).unwrap();
        match kind {
            Kind::V2 => std::fs::write(&file, &bytes[..bytes.len() / 2]).unwrap(),
            _ => std::fs::write(&file, vec![0x5a; bytes.len()]).unwrap(),
        }
        let s = open(&root);
        let vol = &s.volume;
        // Brick (2, 1, 0) of level 0 (x 30..46, y 15..31, z 0..16) overlaps the chunk.
        let ni = vol.geometry().node_index(0, [2, 1, 0]) as usize;
        let Brick::Stored(v, _) = vol.brick::<u16>(ni) else {
            panic!()
        };
        assert!(v.iter().all(|&x| x == 0), "{kind:?}");
        let e = vol.read_error().unwrap_or_else(|| panic!("{kind:?}: no error"));
        assert!(e.contains("img.zarr") && !e.contains('\n'), "{kind:?}: {e}");
    }
}

/// Bricks asked for from many rayon threads at once, coarse first (each computed brick fills
/// its finer bricks while other threads wait on them): every brick comes out as when asked for
/// one by one, and nothing waits for itself (a deadlock fails the test after 180 s).
#[test]
fn many_threads_fill_computed_levels_at_once() {
    // A deadlock fails this test in bounded time instead of hanging the suite (one was found
    // here: zarrs' chunk cache decoding under an entry's lock while rayon stole a wait for it).
    let (done, finished) = std::sync::mpsc::channel();
    let run = std::thread::spawn(move || {
        fill_concurrently();
        let _ = done.send(());
    });
    match finished.recv_timeout(std::time::Duration::from_secs(180)) {
        Ok(()) => run.join().unwrap(),
        // The filling thread panicked: report its panic.
        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => run.join().unwrap(),
        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
            panic!("filling bricks from 8 threads did not finish in 180 s: a deadlock")
        }
    }
}

fn fill_concurrently() {
    use rayon::prelude::*;
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("img.zarr");
    write_store::<u16>(&root, Kind::V3Sharded, 1);
    let b = open(&root);
    let n = b.volume.node_count();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(8).build().unwrap();
    // Several fresh volumes, for several interleavings.
    for _ in 0..10 {
        let a = open(&root);
        let together: Vec<(usize, Vec<u8>)> = pool.install(|| {
            (0..n)
                .into_par_iter()
                .rev()
                .map(|i| (i, a.volume.brick_bytes(i).unwrap().to_vec()))
                .collect()
        });
        assert_eq!(together.len(), n);
        for (i, bytes) in &together {
            assert!(bytes.as_slice() == b.volume.brick_bytes(*i).unwrap(), "node {i}");
        }
        assert_eq!(a.volume.read_error(), None);
    }
}

mod http_server;

/// Remote options for tests: few, quick retries.
fn quick(tries: u32, timeout_s: f64) -> voxcast_io::store::RemoteOptions {
    voxcast_io::store::RemoteOptions {
        tries,
        backoff: std::time::Duration::from_millis(5),
        timeout: std::time::Duration::from_secs_f64(timeout_s),
        ..Default::default()
    }
}

/// Ranges for the session only: a test never writes the real home's range cache.
fn open_url(url: &str, remote: &voxcast_io::store::RemoteOptions) -> voxcast_io::in_place::InPlace {
    let store = voxcast_io::store::Store::open(url, remote).unwrap();
    let ranges = voxcast_io::in_place::Ranges::Session;
    voxcast_io::in_place::open_store_in_place(&store, &ImportOptions::default(), BRICK, ranges).unwrap()
}

/// Every level of every kind of store, served over a real HTTP server, reads bit for bit
/// what the folder reads, through ranged GETs for the shards; the volume counts its requests.
#[test]
fn a_store_over_http_reads_like_its_folder() {
    for kind in [Kind::V2, Kind::V3, Kind::V3Sharded] {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().join("img.zarr");
        write_store::<u16>(&root, kind, 2);
        let server = http_server::serve(tmp.path());
        let s = open_url(&format!("{}/img.zarr", server.url), &quick(2, 10.0));
        let local = open(&root);
        assert_eq!(s.levels, local.levels, "{kind:?}");
        for l in 0..2 {
            check_bricks(&s.volume, l, &expected_level::<u16>(&s.volume, l))
                .unwrap_or_else(|e| panic!("{kind:?}: {e}"));
        }
        // The computed level too, brick for brick.
        for i in 0..s.volume.node_count() {
            assert_eq!(
                s.volume.brick_bytes(i),
                local.volume.brick_bytes(i),
                "{kind:?} node {i}"
            );
        }
        assert_eq!(s.volume.read_error(), None, "{kind:?}");
        let r = s.volume.request_stats().unwrap();
        assert_eq!(
            r.requests,
            server.requests.load(std::sync::atomic::Ordering::SeqCst),
            "{kind:?}"
        );
        assert!(r.bytes > 0 && r.retries == 0 && r.failures == 0, "{kind:?}: {r:?}");
        // Each chunk (or shard range) was fetched once: the check's fetch serves the decode.
        let gets = server.gets.lock().unwrap().clone();
        let chunks: Vec<_> = gets
            .iter()
            .filter(|p| !p.ends_with("json") && !p.contains("/.z"))
            .collect();
        let mut distinct = chunks.clone();
        distinct.sort();
        distinct.dedup();
        if kind != Kind::V3Sharded {
            assert_eq!(chunks.len(), distinct.len(), "{kind:?}: a chunk fetched twice");
        }
    }
}

/// 500s and dropped connections mid-read are retried: the bricks are still exact, and the
/// stats count the retries.
#[test]
fn failed_and_dropped_requests_are_retried() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("img.zarr");
    write_store::<u16>(&root, Kind::V3, 1);
    let server = http_server::serve(tmp.path());
    let s = open_url(&format!("{}/img.zarr", server.url), &quick(4, 10.0));
    use std::sync::atomic::Ordering::SeqCst;
    server.faults.fail_first.store(3, SeqCst);
    server.faults.drop_first.store(2, SeqCst);
    check_bricks(&s.volume, 0, &expected_level::<u16>(&s.volume, 0)).unwrap();
    assert_eq!(s.volume.read_error(), None);
    let r = s.volume.request_stats().unwrap();
    assert!(r.retries >= 5 && r.failures == 0, "{r:?}");
}

/// A server that answers 500 from some request on, or stops answering, fails the read with one
/// line naming the URL and the tries, in bounded time (later requests fail at once), and the
/// bricks it could not give read as zeros (the frame is refused, never silently wrong).
#[test]
fn a_dead_server_fails_in_one_line_in_bounded_time() {
    use std::sync::atomic::Ordering::SeqCst;
    for hang in [false, true] {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().join("img.zarr");
        write_store::<u16>(&root, Kind::V3, 1);
        let server = http_server::serve(tmp.path());
        let s = open_url(&format!("{}/img.zarr", server.url), &quick(3, 0.5));
        if hang {
            server.faults.hang.store(true, SeqCst);
        } else {
            let n = server.requests.load(SeqCst);
            server.faults.fail_from.store(n + 4, SeqCst);
        }
        let start = std::time::Instant::now();
        let n = s.volume.node_count();
        for i in 0..n {
            let _ = s.volume.brick_bytes(i);
        }
        let took = start.elapsed();
        let e = s.volume.read_error().expect("no error from a dead server");
        assert!(
            !e.contains('\n') && e.contains(&server.url) && e.contains("3 tries"),
            "{e}"
        );
        assert!(
            if hang {
                e.contains("imeout") || e.contains("timed out")
            } else {
                e.contains("HTTP 500")
            },
            "{e}"
        );
        // One request's tries (3 x 0.5 s at most when hanging), not one per brick.
        assert!(took.as_secs_f64() < 8.0, "hang {hang}: {took:?} for {n} bricks");
        let r = s.volume.request_stats().unwrap();
        assert!(r.failures > 0, "{r:?}");
    }
}

/// A chunk that does not exist is the fill value over HTTP too, and is asked for once: the
/// check's 404 serves the decode.
#[test]
fn a_missing_chunk_over_http_is_asked_for_once() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("img.zarr");
    write_store::<u16>(&root, Kind::V2, 1);
    std::fs::remove_file(root.join("0").join("1.2.3")).unwrap();
    let server = http_server::serve(tmp.path());
    let s = open_url(&format!("{}/img.zarr", server.url), &quick(2, 10.0));
    let local = open(&root);
    for i in 0..s.volume.node_count() {
        assert_eq!(s.volume.brick_bytes(i), local.volume.brick_bytes(i), "node {i}");
    }
    assert_eq!(s.volume.read_error(), None);
    let asked = server.asked.lock().unwrap().clone();
    let missing = asked.iter().filter(|a| a.ends_with("img.zarr/0/1.2.3")).count();
    assert_eq!(missing, 1, "{asked:?}");
}

/// Over HTTP, the range cache works as for a folder: a second open of the same URL knows the
/// missing chunk without asking for it, and reads the same bricks.
#[test]
fn a_remote_store_uses_the_range_cache() {
    use voxcast_io::in_place::{open_store_in_place, Ranges};
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("img.zarr");
    write_store::<u16>(&root, Kind::V2, 1);
    std::fs::remove_file(root.join("0").join("1.2.3")).unwrap();
    let cache = tmp.path().join("cache");
    let server = http_server::serve(tmp.path());
    let url = format!("{}/img.zarr", server.url);
    let asked_missing = || {
        let asked = server.asked.lock().unwrap();
        asked.iter().filter(|a| a.ends_with("img.zarr/0/1.2.3")).count()
    };
    let mut bricks = Vec::new();
    for round in 0..2 {
        let store = voxcast_io::store::Store::open(&url, &quick(2, 10.0)).unwrap();
        let s = open_store_in_place(&store, &ImportOptions::default(), BRICK, Ranges::Cached(&cache)).unwrap();
        let got: Vec<Option<Vec<u8>>> = (0..s.volume.node_count())
            .map(|i| s.volume.brick_bytes(i).map(<[u8]>::to_vec))
            .collect();
        assert_eq!(s.volume.read_error(), None);
        bricks.push(got);
        drop(s); // writes the cache
        assert_eq!(asked_missing(), 1, "round {round}");
    }
    assert_eq!(bricks[0], bricks[1]);
}

/// Decoded chunks are shared by the bricks over them (each decoded once while the cap holds
/// them), and their cap follows the frame's budget: a quarter of it, at least 32 MiB; 256 MiB
/// with no budget.
#[test]
fn decoded_chunks_are_shared_and_follow_the_budget() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("img.zarr");
    write_store::<u16>(&root, Kind::V3, 1);
    let s = open(&root);
    let vol = &s.volume;
    assert_eq!(vol.cache_stats().unwrap().cap_bytes, 256 << 20);
    vol.set_budget(Some(4 << 30));
    assert_eq!(vol.cache_stats().unwrap().cap_bytes, 1 << 30);
    check_bricks(vol, 0, &expected_level::<u16>(vol, 0)).unwrap();
    let c = vol.cache_stats().unwrap();
    let chunks = DIMS.iter().map(|d| d.div_ceil(CHUNK)).product::<u64>();
    assert_eq!(c.misses, chunks, "{c:?}");
    assert!(c.hits > 0, "{c:?}");
    assert_eq!(c.held_bytes, DIMS.iter().product::<u64>() * 2, "{c:?}");
    vol.set_budget(Some(1 << 20));
    assert_eq!(vol.cache_stats().unwrap().cap_bytes, 32 << 20);
    vol.set_budget(None);
    assert_eq!(vol.cache_stats().unwrap().cap_bytes, 256 << 20);
    // Nothing above depended on the cache for the voxels: a second volume with the smallest
    // cap reads the same.
    let small = open(&root);
    small.volume.set_budget(Some(0));
    check_bricks(&small.volume, 0, &expected_level::<u16>(&small.volume, 0)).unwrap();
}

/// Filled bricks can be dropped (the viewer does so between frames, under its memory cap):
/// memory goes back, and a dropped brick is filled again from the store, bit for bit.
#[test]
fn evicted_bricks_fill_again_from_the_store() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("img.zarr");
    write_store::<u16>(&root, Kind::V3, 3);
    let mut s = open(&root);
    let want: Vec<Vec<u16>> = (0..3).map(|l| expected_level::<u16>(&s.volume, l)).collect();
    for (l, w) in want.iter().enumerate() {
        check_bricks(&s.volume, l, w).unwrap();
    }
    let (filled, read) = (s.volume.resident_bytes(), s.volume.source_read_bytes());
    assert!(filled > 0);
    // Level 2 asked for since the last eviction: kept, the rest goes first.
    assert_eq!(s.volume.evict_filled(filled), 0);
    check_bricks(&s.volume, 2, &want[2]).unwrap();
    let g = s.volume.geometry().clone();
    let nodes = |l: usize| {
        let b = g.level(l).bricks;
        let g = &g;
        (0..b[2])
            .flat_map(move |z| (0..b[1]).flat_map(move |y| (0..b[0]).map(move |x| g.node_index(l, [x, y, z]) as usize)))
    };
    let top: u64 = nodes(2).map(|n| s.volume.stored_bytes(n)).sum();
    assert_eq!(s.volume.evict_filled(top), filled - top);
    assert!(nodes(2).all(|n| s.volume.is_resident(n)));
    assert!(nodes(0).all(|n| !s.volume.is_resident(n)));
    assert_eq!(s.volume.evict_filled(0), top);
    assert_eq!(s.volume.resident_bytes(), 0);
    for (l, w) in want.iter().enumerate() {
        check_bricks(&s.volume, l, w).unwrap();
    }
    assert_eq!(s.volume.resident_bytes(), filled);
    assert!(s.volume.source_read_bytes() > read);
    assert_eq!(s.volume.read_error(), None);
}
