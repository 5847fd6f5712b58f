//! Issue 20 item 2: per-chunk value ranges of an OME-Zarr image read in place, learned the first
//! time a chunk is decoded, kept in a range cache between sessions, and turned into node ranges
//! that bound every level below a node. Stores are written here with zarrs (Zarr v3, gzip):
//! a large region of zeros and a noisy blob, two store levels and computed ones above.

use serde_json::json;
use std::path::Path;
use std::sync::Arc;
use voxcast_io::in_place::{open_in_place_with, InPlace, Ranges};
use voxcast_io::ImportOptions;
use voxcast_volume::{Brick, TreeVolume};
use zarrs::array::{Array, ArraySubset};
use zarrs::filesystem::FilesystemStore;

const DIMS: [u64; 3] = [50, 41, 36];
const CHUNK: u64 = 8;
const BRICK: u64 = 16;

/// Level-0 voxel (x, y, z): zero for x < 30, else noise in 1..=250 (never one value in a chunk)
/// times `scale`.
fn value(p: [u64; 3], scale: u16) -> u16 {
    if p[0] < 30 {
        0
    } else {
        ((((p[0] * 7 + p[1] * 131 + p[2] * 1031) * 2654435761) >> 7) % 250 + 1) as u16 * scale
    }
}

fn write_json(path: &Path, v: serde_json::Value) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
}

/// A v3 OME-Zarr image with 2 store levels (level 1: level 0 every second voxel, halved), u16,
/// fill 0.
fn write_store(root: &Path, scale: u16) {
    let axes = json!([{"name": "z", "type": "space"}, {"name": "y", "type": "space"}, {"name": "x", "type": "space"}]);
    let datasets: Vec<_> = (0..2)
        .map(|k| {
            let s = (1u64 << k) as f64;
            json!({"path": k.to_string(), "coordinateTransformations": [{"type": "scale", "scale": [s, s, s]}]})
        })
        .collect();
    write_json(
        &root.join("zarr.json"),
        json!({"zarr_format": 3, "node_type": "group", "attributes": {"ome": {"version": "0.5",
            "multiscales": [{"axes": axes, "datasets": datasets}]}}}),
    );
    let store = Arc::new(FilesystemStore::new(root).unwrap());
    for k in 0..2u32 {
        let f = 1u64 << k;
        let d = DIMS.map(|n| n.div_ceil(f));
        let mut data = Vec::new();
        for z in 0..d[2] {
            for y in 0..d[1] {
                for x in 0..d[0] {
                    // Level 1 halves the values: a coarse store level need not bound the finer.
                    data.push(value([x * f, y * f, z * f], scale) >> k);
                }
            }
        }
        write_json(
            &root.join(k.to_string()).join("zarr.json"),
            json!({"zarr_format": 3, "node_type": "array", "shape": [d[2], d[1], d[0]], "data_type": "uint16",
                "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [CHUNK, CHUNK, CHUNK]}},
                "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
                "fill_value": 0, "codecs": [{"name": "bytes", "configuration": {"endian": "little"}},
                    {"name": "gzip", "configuration": {"level": 1}}]}),
        );
        let array = Array::open(store.clone(), &format!("/{k}")).unwrap();
        let subset = ArraySubset::new_with_ranges(&[0..d[2], 0..d[1], 0..d[0]]);
        array.store_array_subset(&subset, &data).unwrap();
    }
}

fn open(root: &Path, cache: &Path) -> InPlace {
    open_in_place_with(root, &ImportOptions::default(), BRICK, Ranges::Cached(cache)).unwrap()
}

/// Every node's brick, in node order (fills every brick of every level).
fn all_bricks(vol: &TreeVolume) -> Vec<Vec<u8>> {
    (0..vol.node_count())
        .map(|i| vol.brick_bytes(i).unwrap().to_vec())
        .collect()
}

/// The true range of each node's own brick and subtree, from its voxels.
fn true_ranges(vol: &TreeVolume) -> Vec<((f64, f64), (f64, f64))> {
    let g = vol.geometry();
    let mut own = vec![(f64::INFINITY, f64::NEG_INFINITY); vol.node_count()];
    for (i, r) in own.iter_mut().enumerate() {
        if let Brick::Stored(v, _) = vol.brick::<u16>(i) {
            for &x in v {
                *r = (r.0.min(x as f64), r.1.max(x as f64));
            }
        }
    }
    let mut sub = own.clone();
    for (l, lg) in g.levels().iter().enumerate().skip(1) {
        for bz in 0..lg.bricks[2] {
            for by in 0..lg.bricks[1] {
                for bx in 0..lg.bricks[0] {
                    let b = [bx, by, bz];
                    let ni = g.node_index(l, b) as usize;
                    for c in g.children(l, b) {
                        let ci = g.node_index(l - 1, c) as usize;
                        sub[ni] = (sub[ni].0.min(sub[ci].0), sub[ni].1.max(sub[ci].1));
                    }
                }
            }
        }
    }
    own.into_iter().zip(sub).collect()
}

/// Every node with a measured range bounds its brick and its subtree; every other node keeps
/// the voxel type's range. How many have a measured one.
fn check_bounds(vol: &TreeVolume) -> usize {
    let truth = true_ranges(vol);
    let mut known = 0;
    for (i, &((blo, bhi), (slo, shi))) in truth.iter().enumerate() {
        let n = vol.node(i);
        if (n.range_min, n.range_max) == (0.0, 65535.0) && (n.brick_min, n.brick_max) == (0.0, 65535.0) {
            continue;
        }
        known += 1;
        assert!(
            n.range_min <= slo && n.range_max >= shi,
            "node {i}: {n:?} vs subtree {slo}..{shi}"
        );
        assert!(
            n.brick_min <= blo && n.brick_max >= bhi,
            "node {i}: {n:?} vs brick {blo}..{bhi}"
        );
        assert!(
            n.range_min <= n.brick_min && n.range_max >= n.brick_max,
            "node {i}: {n:?}"
        );
    }
    known
}

/// First session: nothing known; reading every brick learns every chunk of both store levels,
/// every node then has a measured range that bounds its subtree, the zero region's is exactly
/// 0..0, and the cache file is written. Second session: the ranges apply at open, nothing is
/// learned again, and the bricks are the same.
#[test]
fn ranges_are_learned_once_bound_every_level_and_apply_at_the_next_open() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, cache) = (tmp.path().join("img.zarr"), tmp.path().join("cache"));
    write_store(&root, 1);
    let cold = open(&root, &cache);
    let vol = &cold.volume;
    let (c, nodes) = vol.range_counts().unwrap();
    assert_eq!((c.known_at_open, c.learned, nodes), (0, 0, 0));
    assert_eq!(check_bounds(vol), 0);
    let bricks = all_bricks(vol);
    assert!(vol.refresh_ranges());
    let (c, nodes) = vol.range_counts().unwrap();
    // Level 0 has 7 x 6 x 5 chunks, level 1 4 x 3 x 3.
    assert_eq!(c.learned, 7 * 6 * 5 + 4 * 3 * 3);
    assert_eq!(nodes, vol.node_count());
    assert_eq!(check_bounds(vol), vol.node_count());
    // Level-0 brick (0, 0, 0) covers x 0..=15: zeros only, and so do its chunks.
    let n = vol.node(0);
    assert_eq!((n.range_min, n.range_max), (0.0, 0.0));
    assert!(!vol.refresh_ranges(), "nothing new");
    drop(cold);
    let files: Vec<_> = std::fs::read_dir(&cache).unwrap().collect();
    assert_eq!(files.len(), 2, "one file per store level");

    let warm = open(&root, &cache);
    let (c, nodes) = warm.volume.range_counts().unwrap();
    assert_eq!((c.known_at_open, c.learned), (7 * 6 * 5 + 4 * 3 * 3, 0));
    assert_eq!(nodes, warm.volume.node_count());
    assert_eq!(all_bricks(&warm.volume), bricks);
    assert_eq!(warm.volume.range_counts().unwrap().0.learned, 0);
    assert_eq!(check_bounds(&warm.volume), warm.volume.node_count());
    assert_eq!(warm.volume.read_error(), None);
}

/// A chunk that does not exist is recorded as the fill value when first met and never asked of
/// the store again: the second of two identical reads (cold, then warm) asks exactly that many
/// chunks fewer; the voxels are the same.
#[test]
fn missing_chunks_are_asked_at_most_once() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, cache) = (tmp.path().join("img.zarr"), tmp.path().join("cache"));
    write_store(&root, 1);
    // Remove the level-0 chunks with cx 4..7 (x 32..) and cy 0..3: 3 x 3 x 5 = 45 chunks.
    let mut removed = 0;
    for cz in 0..5 {
        for cy in 0..3 {
            for cx in 4..7 {
                std::fs::remove_file(root.join(format!("0/c/{cz}/{cy}/{cx}"))).unwrap();
                removed += 1;
            }
        }
    }
    // zarrs writes no chunk that is all fill value: the zero region's are missing too.
    let missing = (0..5u64)
        .flat_map(|z| (0..6u64).flat_map(move |y| (0..7u64).map(move |x| (x, y, z))))
        .filter(|(x, y, z)| !root.join(format!("0/c/{z}/{y}/{x}")).exists())
        .count() as u64;
    assert!(missing > removed);
    let read = |s: &InPlace| {
        let d = s.volume.geometry().level(0).dims;
        let mut v = vec![0u16; d.iter().product::<u64>() as usize];
        s.volume.read_box(0, [0; 3], d, &mut v).unwrap();
        (v, s.volume.range_counts().unwrap().0)
    };
    let cold = open(&root, &cache);
    let (v1, c1) = read(&cold);
    drop(cold);
    let warm = open(&root, &cache);
    let (v2, c2) = read(&warm);
    assert_eq!(v1, v2);
    assert!(c1.requests > removed);
    // The warm read asks only for existing chunks, as the cold one did after its first
    // meeting with each missing one (bricks share chunks, so many are met several times).
    assert_eq!(c1.requests - c2.requests, missing, "{c1:?} {c2:?}");
    assert_eq!(c2.learned, 0);
    // The missing ones read as the fill value.
    let d = warm.volume.geometry().level(0).dims;
    assert_eq!(v2[((3 * d[1] + 2) * d[0] + 40) as usize], 0);
    assert_ne!(v2[((3 * d[1] + 30) * d[0] + 40) as usize], 0);
}

/// A cache file that is corrupt, truncated, empty or another array's is ignored (the ranges
/// are learned again), never trusted or a panic; the voxels are the same.
#[test]
fn a_bad_cache_file_is_ignored() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, cache) = (tmp.path().join("img.zarr"), tmp.path().join("cache"));
    write_store(&root, 1);
    let first = open(&root, &cache);
    let bricks = all_bricks(&first.volume);
    drop(first);
    let mut files: Vec<_> = std::fs::read_dir(&cache).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort_by_key(|p| std::fs::metadata(p).unwrap().len());
    let (small, big) = (files[0].clone(), files[1].clone());
    let good = std::fs::read(&big).unwrap();
    let small_bytes = std::fs::read(&small).unwrap();
    let mut flipped = good.clone();
    flipped[good.len() / 2] ^= 0x10;
    let foreign = small_bytes.clone();
    for bad in [flipped, good[..good.len() - 7].to_vec(), Vec::new(), foreign] {
        std::fs::write(&big, &bad).unwrap();
        let s = open(&root, &cache);
        let (c, _) = s.volume.range_counts().unwrap();
        // Only the other level's file is taken.
        assert_eq!(c.known_at_open, 4 * 3 * 3, "{c:?}");
        assert_eq!(all_bricks(&s.volume), bricks);
        assert!(s.volume.refresh_ranges());
        assert_eq!(check_bounds(&s.volume), s.volume.node_count());
        drop(s);
        // Rewritten whole by the session that learned its ranges again.
        assert_eq!(std::fs::read(&big).unwrap(), good);
    }
}

/// A store rewritten with other data (the array metadata rewritten too) gets new ranges: the
/// old ones are not used, and the new ones bound the new voxels.
#[test]
fn a_rewritten_store_does_not_use_the_old_ranges() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, cache) = (tmp.path().join("img.zarr"), tmp.path().join("cache"));
    write_store(&root, 1);
    let first = open(&root, &cache);
    all_bricks(&first.volume);
    drop(first);
    std::fs::remove_dir_all(&root).unwrap();
    write_store(&root, 200);
    let s = open(&root, &cache);
    assert_eq!(s.volume.range_counts().unwrap().0.known_at_open, 0);
    all_bricks(&s.volume);
    s.volume.refresh_ranges();
    assert_eq!(check_bounds(&s.volume), s.volume.node_count());
    let top = s.volume.node(s.volume.node_count() - 1);
    assert!(top.range_max > 250.0, "{top:?}");
}

/// No cache folder (or one that cannot be written) only means nothing is kept: ranges are
/// still learned for the session.
#[test]
fn an_unwritable_cache_only_disables_the_cache() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("img.zarr");
    write_store(&root, 1);
    // A file where the folder should be: nothing can be created under it.
    let blocker = tmp.path().join("blocker");
    std::fs::write(&blocker, b"x").unwrap();
    let cache = blocker.join("cache");
    let s = open(&root, &cache);
    all_bricks(&s.volume);
    assert!(s.volume.refresh_ranges());
    assert_eq!(check_bounds(&s.volume), s.volume.node_count());
    drop(s);
    let again = open(&root, &cache);
    assert_eq!(again.volume.range_counts().unwrap().0.known_at_open, 0);
    let none = open_in_place_with(&root, &ImportOptions::default(), BRICK, Ranges::Session).unwrap();
    all_bricks(&none.volume);
    assert!(none.volume.refresh_ranges());
}
