//! Issue 21: label volumes. The pyramid by weighted mode, recomputed here by brute force from
//! the rule in docs/format.md section 6b (never from the converter's code); no level holds an
//! id the source lacks; the stored label error is the share of changed voxels; version-2
//! datasets still open.

use std::collections::{BTreeMap, BTreeSet};
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::format::{Geometry, Header, Voxel};
use voxcast_volume::{Brick, MemorySource, TreeVolume};

/// Blobs of a few ids with ragged borders, so coarse levels must choose between neighbours.
fn label_volume<T: Voxel>(dims: [u64; 3], seed: u64, ids: &[f64]) -> Vec<T> {
    let mut s = seed;
    let mut next = move || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        s >> 33
    };
    let centres: Vec<([f64; 3], f64)> = (0..6)
        .map(|i| {
            let c = [0, 1, 2].map(|a| (next() % dims[a]) as f64);
            (c, ids[i % ids.len()])
        })
        .collect();
    let mut out = Vec::new();
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                // Nearest centre wins, with noise on the border (ties by id order).
                let p = [x as f64, y as f64, z as f64];
                let jitter = (next() % 5) as f64;
                let best = centres
                    .iter()
                    .map(|(c, id)| ((0..3).map(|a| (p[a] - c[a]).powi(2)).sum::<f64>() + jitter * 3.0, *id))
                    .fold((f64::MAX, 0.0), |b, e| if e.0 < b.0 { e } else { b });
                out.push(T::from_f64(best.1));
            }
        }
    }
    out
}

/// The label pyramid by the documented rule: the id with the largest weight among the 27 fine
/// voxels around 2j (clamped), weights (1, 2, 1) per axis multiplied; ties to the smallest id.
fn brute_modes(g: &Geometry, v0: &[f64]) -> Vec<Vec<f64>> {
    let mut levels = vec![v0.to_vec()];
    for l in 1..g.level_count() {
        let (fd, cd) = (g.level(l - 1).dims, g.level(l).dims);
        let fine = &levels[l - 1];
        let at = |x: i64, y: i64, z: i64| {
            let c = |v: i64, n: u64| v.clamp(0, n as i64 - 1) as u64;
            fine[(c(x, fd[0]) + fd[0] * (c(y, fd[1]) + fd[1] * c(z, fd[2]))) as usize]
        };
        let w = [1u32, 2, 1];
        let mut out = Vec::new();
        for z in 0..cd[2] as i64 {
            for y in 0..cd[1] as i64 {
                for x in 0..cd[0] as i64 {
                    // Ids as integers (exact for every integer type) in a sorted map.
                    let mut votes: BTreeMap<i64, u32> = BTreeMap::new();
                    for (tz, wz) in w.iter().enumerate() {
                        for (ty, wy) in w.iter().enumerate() {
                            for (tx, wx) in w.iter().enumerate() {
                                let v = at(2 * x + tx as i64 - 1, 2 * y + ty as i64 - 1, 2 * z + tz as i64 - 1);
                                *votes.entry(v as i64).or_default() += wx * wy * wz;
                            }
                        }
                    }
                    let top = *votes.values().max().unwrap();
                    // The map is sorted, so the first id with the top weight is the smallest.
                    let id = votes.iter().find(|(_, &w)| w == top).unwrap().0;
                    out.push(*id as f64);
                }
            }
        }
        levels.push(out);
    }
    levels
}

/// Level-`l` voxel (x, y, z) as the dataset stores it.
fn stored(tv: &TreeVolume, l: usize, p: [u64; 3]) -> f64 {
    let g = tv.geometry();
    let c = g.brick() - 1;
    let lg = g.level(l);
    let b = [0, 1, 2].map(|a| (p[a] / c).min(lg.bricks[a] - 1));
    let node = g.node_index(l, b) as usize;
    let [u, v, w] = [0, 1, 2].map(|a| (p[a] - b[a] * c) as usize);
    match tv.brick::<u16>(node) {
        Brick::Stored(d, ix) => d[ix.index(u, v, w)].to_f64(),
        Brick::Constant(v) => v as f64,
    }
}

fn convert_labels(dims: [u64; 3], v: &[u16], brick: u64, labels: bool) -> (tempfile::TempDir, TreeVolume) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    let report = convert(
        &MemorySource::from_voxels(dims, v),
        &out,
        &ConvertOptions {
            brick,
            labels,
            threads: Some(2),
            ..Default::default()
        },
        &NoProgress,
    )
    .unwrap();
    assert_eq!(report.labels, labels);
    let tv = TreeVolume::open(&out).unwrap();
    (dir, tv)
}

#[test]
fn label_pyramid_is_the_weighted_mode_and_invents_no_id() {
    let ids = [0.0, 3.0, 7.0, 200.0, 65535.0];
    for (dims, brick, seed) in [([37, 29, 23], 16, 1), ([70, 41, 9], 16, 2), ([40, 36, 34], 32, 3)] {
        let v: Vec<u16> = label_volume(dims, seed, &ids);
        let source: BTreeSet<u16> = v.iter().copied().collect();
        let (_d, tv) = convert_labels(dims, &v, brick, true);
        assert!(tv.header().labels);
        let g = tv.geometry().clone();
        let v0: Vec<f64> = v.iter().map(|x| *x as f64).collect();
        let want = brute_modes(&g, &v0);
        for (l, level) in want.iter().enumerate() {
            let d = g.level(l).dims;
            for z in 0..d[2] {
                for y in 0..d[1] {
                    for x in 0..d[0] {
                        let got = stored(&tv, l, [x, y, z]);
                        let i = (x + d[0] * (y + d[1] * z)) as usize;
                        assert_eq!(got, level[i], "{dims:?} level {l} voxel {:?}", [x, y, z]);
                        assert!(source.contains(&(got as u16)), "level {l} invents id {got}");
                    }
                }
            }
        }
        // The filter would blend ids: the intensity pyramid of the same voxels does invent ids.
        let (_d2, tv2) = convert_labels(dims, &v, brick, false);
        let l1 = g.level(1).dims;
        let invented = (0..l1[2])
            .flat_map(|z| (0..l1[1]).flat_map(move |y| (0..l1[0]).map(move |x| [x, y, z])))
            .any(|p| !source.contains(&(stored(&tv2, 1, p) as u16)));
        assert!(invented, "the test volume must be one a filter spoils");
    }
}

/// Ties go to the smallest id: a 3-voxel line 5, 9, 5 ... has weights that tie exactly.
#[test]
fn mode_ties_go_to_the_smallest_id() {
    // Coarse voxel 1 reads fine voxels 1, 2, 3 with weights 1, 2, 1 (times 4 for y and z,
    // clamped in a one-voxel-thick volume): (a, b, a) weighs a and b the same.
    let dims = [40, 1, 1];
    let mut v: Vec<u16> = vec![0; 40];
    v[1..4].copy_from_slice(&[8, 5, 8]);
    let (_d, tv) = convert_labels(dims, &v, 16, true);
    // Coarse voxel 1: ids 8 (weight 1 + 1) and 5 (weight 2): a tie, so 5.
    assert_eq!(stored(&tv, 1, [1, 0, 0]), 5.0);
    v[1..4].copy_from_slice(&[3, 5, 3]);
    let (_d, tv) = convert_labels(dims, &v, 16, true);
    assert_eq!(stored(&tv, 1, [1, 0, 0]), 3.0);
}

/// The stored error of a label brick is the share of changed voxels: at level 1 (children
/// exact) `err_rms^2` is exactly the share of level-0 voxels whose nearest level-1 id differs,
/// and `err_max` is 1 when any differs. A uniform region has no error.
#[test]
fn label_error_is_the_share_of_changed_voxels() {
    let dims = [40, 33, 21];
    let v: Vec<u16> = label_volume(dims, 9, &[1.0, 2.0, 5.0]);
    let (_d, tv) = convert_labels(dims, &v, 16, true);
    let g = tv.geometry().clone();
    let c = g.brick() - 1;
    let (fd, l1) = (g.level(0).dims, *g.level(1));
    let mut any = false;
    for bz in 0..l1.bricks[2] {
        for by in 0..l1.bricks[1] {
            for bx in 0..l1.bricks[0] {
                let b = [bx, by, bz];
                let lo = b.map(|i| i * c);
                let hi: [u64; 3] = std::array::from_fn(|a| (lo[a] + c).min(l1.dims[a] - 1));
                let (mut changed, mut n) = (0u64, 0u64);
                for z in 2 * lo[2]..=(2 * hi[2]).min(fd[2] - 1) {
                    for y in 2 * lo[1]..=(2 * hi[1]).min(fd[1] - 1) {
                        for x in 2 * lo[0]..=(2 * hi[0]).min(fd[0] - 1) {
                            let f = v[(x + fd[0] * (y + fd[1] * z)) as usize] as f64;
                            let q = stored(&tv, 1, [x.div_ceil(2), y.div_ceil(2), z.div_ceil(2)]);
                            changed += (f != q) as u64;
                            n += 1;
                        }
                    }
                }
                let node = *tv.node(g.node_index(1, b) as usize);
                let share = changed as f64 / n as f64;
                assert!(
                    ((node.err_rms as f64).powi(2) - share).abs() < 1e-6,
                    "brick {b:?}: rms^2 {} vs share {share}",
                    node.err_rms.powi(2)
                );
                assert_eq!(node.err_max, if changed > 0 { 1.0 } else { 0.0 });
                any |= changed > 0;
            }
        }
    }
    assert!(any);
    for n in tv.iter_nodes() {
        assert!(n.err_max <= 1.0 && n.err_rms <= 1.0);
    }
    let uniform = vec![4u16; 30 * 30 * 30];
    let (_d, tv) = convert_labels([30, 30, 30], &uniform, 16, true);
    assert!(tv.iter_nodes().all(|n| n.err_max == 0.0 && n.err_rms == 0.0));
}

#[test]
fn float_labels_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let v = vec![1.0f32; 8 * 8 * 8];
    let e = convert(
        &MemorySource::from_voxels([8, 8, 8], &v),
        &dir.path().join("ds"),
        &ConvertOptions {
            brick: 16,
            labels: true,
            ..Default::default()
        },
        &NoProgress,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("label") && e.contains("integer"), "{e}");
}

fn tv_nodes(dir: &tempfile::TempDir) -> usize {
    TreeVolume::open(dir.path().join("ds")).unwrap().node_count()
}

/// Issue 21: datasets users converted with the previous release (format version 2) still open,
/// as intensities with the diagonal affine of their spacing and origin.
#[test]
fn version_2_datasets_still_open() {
    let dims = [20, 20, 20];
    let v: Vec<u16> = (0..8000).map(|i| (i % 251) as u16).collect();
    let (dir, tv) = convert_labels(dims, &v, 16, false);
    drop(tv);
    let meta = dir.path().join("ds").join("meta.vxm");
    let mut b = std::fs::read(&meta).unwrap();
    // Version 2: no chunk table after the records, and octree_crc over the records.
    let records = 256 + 56 * tv_nodes(&dir);
    b.truncate(records);
    let octree_crc = voxcast_volume::format::checksum(&b[256..]);
    b[120..124].copy_from_slice(&octree_crc.to_le_bytes());
    b[8..12].copy_from_slice(&2u32.to_le_bytes());
    b[124..128].fill(0);
    b[152..252].fill(0);
    let crc = voxcast_volume::format::checksum(&b[..252]);
    b[252..256].copy_from_slice(&crc.to_le_bytes());
    std::fs::write(&meta, &b).unwrap();
    let tv = TreeVolume::open(dir.path().join("ds")).unwrap();
    let h = tv.header();
    assert!(!h.labels && h.channels == 1);
    assert_eq!(h.affine, Header::diagonal_affine(h.spacing, h.origin));
    assert_eq!(stored(&tv, 0, [3, 4, 5]), v[3 + 20 * (4 + 20 * 5)] as f64);
}
