//! The converter against brute force: random volumes of odd sizes, every voxel type, every brick
//! size and both layouts. The expected pyramid, octree and samples are computed here directly
//! from the documented rules (docs/format.md), never from the converter's own code.

use proptest::prelude::*;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::format::{DType, Geometry, Layout, Voxel, NOT_STORED};
use voxcast_volume::{Brick, Endian, MemorySource, RawSource, TreeVolume, VolumeError, VolumeSource};

/// A deterministic pseudo-random generator (SplitMix64).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e3779b97f4a7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
        z ^ (z >> 31)
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Voxels of a test volume: blocks of constant value (so constant bricks occur) with noise in
/// some of them, values spread over the type's range.
fn make_volume<T: Voxel>(dims: [u64; 3], seed: u64, nan: bool) -> Vec<T> {
    let mut rng = Rng(seed);
    let n = (dims[0] * dims[1] * dims[2]) as usize;
    let (lo, hi) = T::DTYPE.type_range().unwrap_or((-1000.0, 1000.0));
    let block = 8 + (rng.next() % 24);
    let noisy = rng.next();
    let mut out = Vec::with_capacity(n);
    for i in 0..n as u64 {
        let x = i % dims[0];
        let y = (i / dims[0]) % dims[1];
        let z = i / (dims[0] * dims[1]);
        let b = (x / block) + 7 * (y / block) + 31 * (z / block);
        let mut h = Rng(seed ^ b.wrapping_mul(0x51ed27));
        let base = h.unit();
        let v = if (noisy >> (b % 64)) & 1 == 1 && !b.is_multiple_of(3) {
            rng.unit()
        } else if b.is_multiple_of(5) {
            0.0
        } else {
            base
        };
        let mut val = T::from_f64(lo + v * (hi - lo));
        if nan && rng.next().is_multiple_of(97) {
            val = T::from_f64(f64::NAN);
        }
        out.push(val);
    }
    out
}

/// The pyramid by the documented rules: level l+1 voxel j = sum over t of w(t) * level-l voxel
/// clamp(2j+t), w = (1/4, 1/2, 1/4) per axis, in f64, then T::from_f64. The sum is done as the
/// 27-term triple sum (not the converter's separable passes).
fn brute_pyramid<T: Voxel>(g: &Geometry, v0: &[T]) -> Vec<Vec<T>> {
    let mut levels = vec![v0.to_vec()];
    for l in 1..g.level_count() {
        let fd = g.level(l - 1).dims;
        let cd = g.level(l).dims;
        let fine = &levels[l - 1];
        let at = |x: i64, y: i64, z: i64| {
            let c = |v: i64, n: u64| v.clamp(0, n as i64 - 1) as u64;
            fine[(c(x, fd[0]) + fd[0] * (c(y, fd[1]) + fd[1] * c(z, fd[2]))) as usize].to_f64()
        };
        let w = [0.25, 0.5, 0.25];
        let mut out = Vec::with_capacity((cd[0] * cd[1] * cd[2]) as usize);
        for z in 0..cd[2] as i64 {
            for y in 0..cd[1] as i64 {
                for x in 0..cd[0] as i64 {
                    let mut s = 0.0;
                    for (tz, wz) in w.iter().enumerate() {
                        for (ty, wy) in w.iter().enumerate() {
                            for (tx, wx) in w.iter().enumerate() {
                                s += wx
                                    * wy
                                    * wz
                                    * at(2 * x + tx as i64 - 1, 2 * y + ty as i64 - 1, 2 * z + tz as i64 - 1);
                            }
                        }
                    }
                    out.push(T::from_f64(s));
                }
            }
        }
        levels.push(out);
    }
    levels
}

/// Trilinear interpolation of a row-major array at index-space point p (clamped), in f64.
fn trilinear<T: Voxel>(v: &[T], d: [u64; 3], p: [f32; 3]) -> f64 {
    let mut c = [0u64; 3];
    let mut f = [0f64; 3];
    for a in 0..3 {
        let q = (p[a] as f64).clamp(0.0, (d[a] - 1) as f64);
        let i = (q.floor() as u64).min(d[a].saturating_sub(2));
        c[a] = i;
        f[a] = q - i as f64;
    }
    let at = |dx: u64, dy: u64, dz: u64| {
        let x = (c[0] + dx).min(d[0] - 1);
        let y = (c[1] + dy).min(d[1] - 1);
        let z = (c[2] + dz).min(d[2] - 1);
        v[(x + d[0] * (y + d[1] * z)) as usize].to_f64()
    };
    let mut s = 0.0;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let w = (if dx == 1 { f[0] } else { 1.0 - f[0] })
                    * (if dy == 1 { f[1] } else { 1.0 - f[1] })
                    * (if dz == 1 { f[2] } else { 1.0 - f[2] });
                if w != 0.0 {
                    s += w * at(dx, dy, dz);
                }
            }
        }
    }
    s
}

/// The stored voxel (u, v, w) of a node's brick.
fn brick_voxel<T: Voxel>(tv: &TreeVolume, node: usize, u: usize, v: usize, w: usize) -> T {
    match tv.brick::<T>(node) {
        Brick::Stored(d, ix) => d[ix.index(u, v, w)],
        Brick::Constant(_) => T::from_f64(tv.node(node).brick_min),
    }
}

fn same<T: Voxel>(a: T, b: T) -> bool {
    a.bits() == b.bits() || (T::DTYPE.is_float() && a.to_f64().is_nan() && b.to_f64().is_nan())
}

/// Convert `voxels` and check everything against brute force.
fn check_volume<T: Voxel>(dims: [u64; 3], voxels: &[T], brick: u64, layout: Layout, threads: usize, budget: u64) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    let src = MemorySource::from_voxels(dims, voxels);
    let opts = ConvertOptions {
        brick,
        layout,
        threads: Some(threads),
        memory_budget: budget,
        ..Default::default()
    };
    let report = convert(&src, &out, &opts, &NoProgress).unwrap();
    let tv = TreeVolume::open(&out).unwrap();
    tv.verify(&|_| {}).unwrap();
    let g = tv.geometry().clone();
    assert_eq!(report.levels.len(), g.level_count());
    let pyramid = brute_pyramid(&g, voxels);
    let b = brick as usize;
    let mut node_min = vec![f64::INFINITY; g.node_count() as usize];
    let mut node_max = vec![f64::NEG_INFINITY; g.node_count() as usize];
    for (l, lv) in pyramid.iter().enumerate() {
        let lg = *g.level(l);
        let at = |x: u64, y: u64, z: u64| lv[(x + lg.dims[0] * (y + lg.dims[1] * z)) as usize];
        for i in 0..lg.brick_count() {
            let ni = (lg.first_node + i) as usize;
            let (_, pos) = g.node_position(ni as u64).unwrap();
            let o = g.brick_origin(pos);
            let n = *tv.node(ni);
            // Every voxel of the brick, padding by replication included.
            let first = at(
                o[0].min(lg.dims[0] - 1),
                o[1].min(lg.dims[1] - 1),
                o[2].min(lg.dims[2] - 1),
            );
            let mut constant = true;
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for w in 0..b {
                for v in 0..b {
                    for u in 0..b {
                        let p = [o[0] + u as u64, o[1] + v as u64, o[2] + w as u64];
                        let want = at(
                            p[0].min(lg.dims[0] - 1),
                            p[1].min(lg.dims[1] - 1),
                            p[2].min(lg.dims[2] - 1),
                        );
                        constant &= want.bits() == first.bits();
                        let f = want.to_f64();
                        if !f.is_nan() {
                            lo = lo.min(f);
                            hi = hi.max(f);
                        }
                        let got: T = brick_voxel(&tv, ni, u, v, w);
                        if T::DTYPE.is_float() && l > 0 {
                            // The filter's summation order may differ from ours by an ulp.
                            let (gf, wf) = (got.to_f64(), want.to_f64());
                            assert!(
                                (gf.is_nan() && wf.is_nan()) || (gf - wf).abs() <= 1e-6 * wf.abs() + 1e-10,
                                "level {l} brick {pos:?} voxel {u},{v},{w}: {gf} vs {wf}"
                            );
                        } else {
                            assert!(
                                same(got, want),
                                "level {l} brick {pos:?} voxel {u},{v},{w}: {got:?} vs {want:?}"
                            );
                        }
                    }
                }
            }
            if !(T::DTYPE.is_float() && l > 0) {
                assert_eq!(
                    n.offset == NOT_STORED,
                    constant,
                    "level {l} brick {pos:?}: stored iff not constant"
                );
                if !constant {
                    assert_eq!((n.brick_min, n.brick_max), (lo, hi), "level {l} brick {pos:?} range");
                } else if !first.to_f64().is_nan() {
                    assert_eq!((n.brick_min, n.brick_max), (first.to_f64(), first.to_f64()));
                }
            }
            node_min[ni] = lo;
            node_max[ni] = hi;
        }
    }
    // Subtree ranges: union over the node's brick and all its descendants.
    for l in 0..g.level_count() {
        let lg = *g.level(l);
        for i in 0..lg.brick_count() {
            let ni = (lg.first_node + i) as usize;
            let (_, pos) = g.node_position(ni as u64).unwrap();
            let (mut lo, mut hi) = (node_min[ni], node_max[ni]);
            let mut stack: Vec<(usize, [u64; 3])> = g.children(l, pos).map(|c| (l - 1, c)).collect();
            let mut homogeneous = tv.node(ni).offset == NOT_STORED;
            let bits = brick_voxel::<T>(&tv, ni, 0, 0, 0).bits();
            while let Some((cl, c)) = stack.pop() {
                let ci = g.node_index(cl, c) as usize;
                lo = lo.min(node_min[ci]);
                hi = hi.max(node_max[ci]);
                homogeneous &= tv.node(ci).offset == NOT_STORED && brick_voxel::<T>(&tv, ci, 0, 0, 0).bits() == bits;
                stack.extend(g.children(cl, c).map(|cc| (cl - 1, cc)));
            }
            let n = *tv.node(ni);
            if !T::DTYPE.is_float() {
                assert_eq!(
                    (n.range_min, n.range_max),
                    (lo, hi),
                    "level {l} node {ni} subtree range"
                );
            }
            assert_eq!(
                n.is_homogeneous(),
                homogeneous,
                "level {l} node {ni} SUBTREE_HOMOGENEOUS"
            );
        }
    }
    // Level-0 samples equal trilinear interpolation of the raw array.
    let mut rng = Rng(dims[0] * 31 + dims[1] * 7 + dims[2]);
    let vmax = voxels
        .iter()
        .map(|v| v.to_f64().abs())
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max);
    for _ in 0..300 {
        let p = [0, 1, 2].map(|a| (rng.unit() * (dims[a] - 1) as f64) as f32);
        let got = tv.sample::<T>(0, p) as f64;
        let want = trilinear(voxels, dims, p);
        if want.is_nan() || got.is_nan() {
            continue;
        }
        assert!(
            (got - want).abs() <= 2e-5 * vmax + 1e-3,
            "sample at {p:?}: {got} vs {want}"
        );
    }
    check_stored_errors(&tv, &g, &pyramid);
    // Header value range: finite min/max of level 0.
    let finite: Vec<f64> = voxels.iter().map(|v| v.to_f64()).filter(|v| !v.is_nan()).collect();
    if !finite.is_empty() {
        let lo = finite.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = finite.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        assert_eq!((tv.header().value_min, tv.header().value_max), (lo, hi));
    }
    assert_eq!(
        report.output_bytes(),
        std::fs::metadata(out.join("meta.vxm")).unwrap().len() + tv.header().data_bytes
    );
}

/// Stored brick errors (issue 15) against brute force from the documented rule: a level-l brick's
/// direct error is |trilinear(level l at x/2) - level (l-1) voxel x| over the level-(l-1) voxels
/// of its region; `err_max` adds the children's `err_max`, `err_rms` adds mean squares. And the
/// bound it promises: no level-0 voxel of the region is further than `err_max` from the level-l
/// reconstruction.
fn check_stored_errors<T: Voxel>(tv: &TreeVolume, g: &Geometry, pyramid: &[Vec<T>]) {
    let c = g.brick() - 1;
    let n = g.node_count() as usize;
    let (mut emax, mut erms) = (vec![0f64; n], vec![0f64; n]);
    for l in 0..g.level_count() {
        let lg = *g.level(l);
        for i in 0..lg.brick_count() {
            let ni = (lg.first_node + i) as usize;
            let node = *tv.node(ni);
            if l == 0 {
                assert_eq!((node.err_max, node.err_rms), (0.0, 0.0), "level 0 node {ni} error");
                continue;
            }
            let (_, pos) = g.node_position(ni as u64).unwrap();
            let fd = g.level(l - 1).dims;
            let hi = |a: usize| ((pos[a] * c + c).min(lg.dims[a] - 1) * 2).min(fd[a] - 1);
            let fine = &pyramid[l - 1];
            let (mut m, mut s2, mut k) = (0f64, 0f64, 0u64);
            for z in 2 * pos[2] * c..=hi(2) {
                for y in 2 * pos[1] * c..=hi(1) {
                    for x in 2 * pos[0] * c..=hi(0) {
                        let p = [x as f32 / 2.0, y as f32 / 2.0, z as f32 / 2.0];
                        let e = (trilinear(&pyramid[l], lg.dims, p)
                            - fine[(x + fd[0] * (y + fd[1] * z)) as usize].to_f64())
                        .abs();
                        if e.is_nan() {
                            continue;
                        }
                        m = m.max(e);
                        s2 += e * e;
                        k += 1;
                    }
                }
            }
            let direct_rms = if k > 0 { (s2 / k as f64).sqrt() } else { 0.0 };
            let kids: Vec<usize> = g.children(l, pos).map(|ch| g.node_index(l - 1, ch) as usize).collect();
            emax[ni] = m + kids.iter().map(|&ci| emax[ci]).fold(0.0, f64::max);
            erms[ni] =
                (direct_rms.powi(2) + kids.iter().map(|&ci| erms[ci].powi(2)).sum::<f64>() / kids.len() as f64).sqrt();
            let tol = |v: f64| 1e-4 * v + 1e-3 * (1.0 + v.abs().sqrt());
            assert!(
                (node.err_max as f64 - emax[ni]).abs() <= tol(emax[ni]),
                "level {l} brick {pos:?}: err_max {} vs brute force {}",
                node.err_max,
                emax[ni]
            );
            assert!(
                (node.err_rms as f64 - erms[ni]).abs() <= tol(erms[ni]),
                "level {l} brick {pos:?}: err_rms {} vs brute force {}",
                node.err_rms,
                erms[ni]
            );
            // The bound against level 0 itself.
            let d0 = g.level(0).dims;
            let s = (1u64 << l) as f32;
            let hi0 = |a: usize| ((pos[a] * c + c).min(lg.dims[a] - 1) << l).min(d0[a] - 1);
            for z in (pos[2] * c) << l..=hi0(2) {
                for y in (pos[1] * c) << l..=hi0(1) {
                    for x in (pos[0] * c) << l..=hi0(0) {
                        let p = [x as f32 / s, y as f32 / s, z as f32 / s];
                        let e = (trilinear(&pyramid[l], lg.dims, p)
                            - pyramid[0][(x + d0[0] * (y + d0[1] * z)) as usize].to_f64())
                        .abs();
                        assert!(
                            e.is_nan() || e <= node.err_max as f64 * (1.0 + 1e-5) + 1e-3,
                            "level {l} brick {pos:?}: level-0 voxel {x},{y},{z} is {e} away, above err_max {}",
                            node.err_max
                        );
                    }
                }
            }
        }
    }
}

fn check_dtype(dt: DType, dims: [u64; 3], seed: u64, brick: u64, layout: Layout, threads: usize, budget: u64) {
    match dt {
        DType::U8 => check_volume::<u8>(dims, &make_volume(dims, seed, false), brick, layout, threads, budget),
        DType::I8 => check_volume::<i8>(dims, &make_volume(dims, seed, false), brick, layout, threads, budget),
        DType::U16 => check_volume::<u16>(dims, &make_volume(dims, seed, false), brick, layout, threads, budget),
        DType::I16 => check_volume::<i16>(dims, &make_volume(dims, seed, false), brick, layout, threads, budget),
        DType::U32 => check_volume::<u32>(dims, &make_volume(dims, seed, false), brick, layout, threads, budget),
        DType::F32 => check_volume::<f32>(
            dims,
            &make_volume(dims, seed, seed.is_multiple_of(2)),
            brick,
            layout,
            threads,
            budget,
        ),
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]
    #[test]
    fn random_volumes_match_brute_force(
        w in 1u64..70, h in 1u64..50, d in 1u64..40,
        dt in 0usize..6, big in any::<bool>(), linear in any::<bool>(),
        seed in any::<u64>(), threads in 1usize..4, small_budget in any::<bool>(),
    ) {
        let brick = if big { 32 } else { 16 };
        let layout = if linear { Layout::Linear } else { Layout::Morton };
        // A small budget (a few coarse-level tiles of one brick) forces small tiles.
        let budget = if small_budget { 40 * brick * brick * brick * 4 } else { 1 << 30 };
        check_dtype(DType::ALL[dt], [w, h, d], seed, brick, layout, threads, budget);
    }
}

#[test]
fn every_brick_size_and_layout() {
    for (brick, dims) in [
        (16, [40, 33, 17]),
        (32, [70, 31, 40]),
        (64, [130, 64, 20]),
        (128, [200, 9, 5]),
        (256, [300, 3, 2]),
    ] {
        for layout in [Layout::Morton, Layout::Linear] {
            check_dtype(DType::U16, dims, brick, brick, layout, 2, 1 << 30);
        }
    }
}

/// A worker makes the full Morton bricks of a run side by side together (at most 8 MiB of
/// bricks: two of 128^3 u16), so a row of three bricks is made as a run of two full bricks and a
/// run of one edge brick; either way every voxel is the source's.
#[test]
fn bricks_made_in_runs_along_x() {
    check_dtype(DType::U16, [260, 128, 128], 3, 128, Layout::Morton, 2, 1 << 30);
}

#[test]
fn small_budget_tiles_match_whole_slabs() {
    // Level-0 slabs of this volume need about 1 MB; 300 kB forces tiles of a few rows of bricks,
    // and 100 kB tiles shorter than a row.
    for (dt, budget) in [(DType::U8, 300_000), (DType::F32, 300_000), (DType::U8, 100_000)] {
        check_dtype(dt, [200, 150, 20], 5, 16, Layout::Morton, 2, budget);
    }
}

#[test]
fn constant_volume_is_one_homogeneous_tree() {
    let dims = [100, 80, 60];
    let src = MemorySource::from_voxels(dims, &vec![7u16; 100 * 80 * 60]);
    let dir = tempfile::tempdir().unwrap();
    let r = convert(
        &src,
        &dir.path().join("c"),
        &ConvertOptions {
            brick: 32,
            ..Default::default()
        },
        &NoProgress,
    )
    .unwrap();
    assert_eq!(r.data_bytes, 0);
    assert_eq!(r.constant_bricks(), r.total_bricks());
    let tv = TreeVolume::open(dir.path().join("c")).unwrap();
    assert!(tv
        .iter_nodes()
        .all(|n| n.is_homogeneous() && n.brick_min == 7.0 && n.range_max == 7.0));
    assert_eq!(tv.sample::<u16>(0, [50.5, 3.2, 59.0]), 7.0);
}

#[test]
fn float_infinities_are_clamped_and_nan_is_kept() {
    let dims = [20, 20, 20];
    let mut v = vec![1.5f32; 8000];
    v[0] = f32::INFINITY;
    v[1] = f32::NEG_INFINITY;
    v[8000 - 1] = f32::NAN;
    let src = MemorySource::from_voxels(dims, &v);
    let dir = tempfile::tempdir().unwrap();
    convert(
        &src,
        &dir.path().join("f"),
        &ConvertOptions {
            brick: 16,
            ..Default::default()
        },
        &NoProgress,
    )
    .unwrap();
    let tv = TreeVolume::open(dir.path().join("f")).unwrap();
    assert_eq!(
        (tv.header().value_min, tv.header().value_max),
        (-(f32::MAX as f64), f32::MAX as f64)
    );
    assert_eq!(brick_voxel::<f32>(&tv, 0, 0, 0, 0), f32::MAX);
    assert_eq!(brick_voxel::<f32>(&tv, 0, 1, 0, 0), -f32::MAX);
    let last = tv.geometry().node_index(0, [1, 1, 1]) as usize;
    assert!(brick_voxel::<f32>(&tv, last, 4, 4, 4).is_nan());
    assert!(tv.sample::<f32>(0, [19.0, 19.0, 19.0]).is_nan());
    // An all-NaN volume: every brick constant NaN, no finite value anywhere.
    let src = MemorySource::from_voxels(dims, &vec![f32::NAN; 8000]);
    convert(
        &src,
        &dir.path().join("n"),
        &ConvertOptions {
            brick: 16,
            ..Default::default()
        },
        &NoProgress,
    )
    .unwrap();
    let tv = TreeVolume::open(dir.path().join("n")).unwrap();
    assert!(tv
        .iter_nodes()
        .all(|n| n.offset == NOT_STORED && n.brick_min.is_nan() && n.range_min == f64::INFINITY));
    assert_eq!(tv.header().value_min, f64::INFINITY);
}

/// Issue 16: a raw file's level-0 slabs are mapped, not read into buffers, where its voxels lie
/// as they are, and level 1 is filtered from the file (mapped, or read where a slab does not fit
/// the budget) instead of the level-0 bricks read back; the dataset is byte for byte the one made
/// from the same voxels in memory (read path), with +-Inf clamped in the private map only, and a
/// header that leaves the voxels misaligned falls back to reading level 0 and reading back.
#[test]
fn mapped_raw_files_give_the_datasets_of_read_ones() {
    /// A source that counts the bytes read from it, and says its voxels lie in `file` where
    /// one is given (else where `inner` says).
    struct Counted<S> {
        inner: S,
        file: Option<(std::fs::File, std::path::PathBuf)>,
        read: AtomicU64,
    }
    impl<S: VolumeSource> Counted<S> {
        fn new(inner: S, file: Option<(std::fs::File, std::path::PathBuf)>) -> Self {
            Counted {
                inner,
                file,
                read: AtomicU64::new(0),
            }
        }
    }
    impl<S: VolumeSource> VolumeSource for Counted<S> {
        fn dims(&self) -> [u64; 3] {
            self.inner.dims()
        }
        fn dtype(&self) -> DType {
            self.inner.dtype()
        }
        fn input_bytes(&self) -> u64 {
            self.inner.input_bytes()
        }
        fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
            self.read.fetch_add(out.len() as u64, Ordering::Relaxed);
            self.inner.read_box(origin, size, out)
        }
        fn plain_file(&self) -> Option<voxcast_volume::PlainFile<'_>> {
            match &self.file {
                Some((file, path)) => Some(voxcast_volume::PlainFile { file, path, offset: 0 }),
                None => self.inner.plain_file(),
            }
        }
    }
    enum Expect {
        /// Levels 0 and 1 mapped.
        Mapped,
        /// Level 1 read from the file (level 0 mapped or read).
        Read,
        /// Level 0 read, level 1 read back (a misaligned file, or single bricks).
        ReadBack,
    }
    fn case<T: Voxel>(voxels: &[T], dims: [u64; 3], header: usize, budget: u64, expect: Expect) {
        let dir = tempfile::tempdir().unwrap();
        let bytes: &[u8] = bytemuck::cast_slice(voxels);
        let mut file = vec![0xA5u8; header];
        file.extend_from_slice(bytes);
        let raw = dir.path().join("in.raw");
        std::fs::write(&raw, &file).unwrap();
        let opts = ConvertOptions {
            brick: 16,
            threads: Some(2),
            memory_budget: budget,
            ..Default::default()
        };
        let src = Counted::new(
            RawSource::open(&raw, dims, T::DTYPE, Endian::Little, header as u64).unwrap(),
            None,
        );
        let mapped = convert(&src, &dir.path().join("m"), &opts, &NoProgress).unwrap();
        let read_bytes = src.read.load(Ordering::Relaxed);
        let mem = MemorySource::from_voxels(dims, voxels);
        let read = convert(&mem, &dir.path().join("r"), &opts, &NoProgress).unwrap();
        let what = format!("{} header {header} budget {budget}", T::DTYPE.name());
        assert_eq!(read.mapped_bytes, 0, "{what}");
        // Level 0 takes every voxel from the file once, and level 1's finer boxes every voxel
        // again; reading back instead, level 1 takes none.
        let twice = 2 * bytes.len() as u64;
        match expect {
            Expect::Mapped => assert!(
                mapped.mapped_bytes >= twice,
                "{what}: {} bytes mapped, levels 0 and 1 not all mapped",
                mapped.mapped_bytes
            ),
            Expect::Read => assert!(
                mapped.mapped_bytes < twice && mapped.mapped_bytes + read_bytes >= twice,
                "{what}: {} bytes mapped and {read_bytes} read, level 1 not all read",
                mapped.mapped_bytes
            ),
            Expect::ReadBack => assert!(
                mapped.mapped_bytes == 0 && read_bytes < twice,
                "{what}: {} bytes mapped and {read_bytes} read, level 1 not read back",
                mapped.mapped_bytes
            ),
        }
        for f in ["data.vxd", "meta.vxm"] {
            let a = std::fs::read(dir.path().join("m").join(f)).unwrap();
            let b = std::fs::read(dir.path().join("r").join(f)).unwrap();
            assert!(a == b, "{what}: {f} differs between the mapped and the read conversion");
        }
        // The clamp wrote to this process's pages only: the user's file is as it was.
        assert!(std::fs::read(&raw).unwrap() == file, "{what}: the input file changed");
    }
    let dims = [90, 61, 47];
    let v: Vec<u16> = make_volume(dims, 5, false);
    // Whole slabs (1 GiB) and tiles of single bricks (300 kB: read, and level 1 read back).
    case(&v, dims, 0, 1 << 30, Expect::Mapped);
    case(&v, dims, 6, 1 << 30, Expect::Mapped);
    case(&v, dims, 1, 1 << 30, Expect::ReadBack);
    case(&v, dims, 6, 300_000, Expect::ReadBack);
    // A slab of level 0 fits, a slab of level 1 and its finer box do not: rows of slabs.
    case(&v, dims, 6, 800_000, Expect::Read);
    let mut f: Vec<f32> = make_volume(dims, 9, true);
    f[0] = f32::INFINITY;
    f[12345] = f32::NEG_INFINITY;
    case(&f, dims, 4100, 1 << 30, Expect::Mapped);
    case(&f, dims, 4100, 1_600_000, Expect::Read);
    let b: Vec<u8> = make_volume(dims, 3, false);
    case(&b, dims, 3, 1 << 30, Expect::Mapped);

    // A source whose file is shorter than it says: nothing past the file's end is mapped (its
    // pages would kill the converter), the voxels are read, and the dataset is the same.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("short.raw");
    std::fs::write(&path, &bytemuck::cast_slice::<u16, u8>(&v)[..4096]).unwrap();
    let short = Counted::new(
        MemorySource::from_voxels(dims, &v),
        Some((std::fs::File::open(&path).unwrap(), path)),
    );
    let opts = ConvertOptions {
        brick: 16,
        ..Default::default()
    };
    let got = convert(&short, &dir.path().join("s"), &opts, &NoProgress).unwrap();
    let want = convert(&short.inner, &dir.path().join("w"), &opts, &NoProgress).unwrap();
    assert!(
        got.mapped_bytes < 4096,
        "mapped {} bytes of a 4096-byte file",
        got.mapped_bytes
    );
    assert_eq!(want.mapped_bytes, 0);
    for f in ["data.vxd", "meta.vxm"] {
        let a = std::fs::read(dir.path().join("s").join(f)).unwrap();
        let b = std::fs::read(dir.path().join("w").join(f)).unwrap();
        assert!(a == b, "{f} differs");
    }
}

/// A source that must be read forward in whole slabs, and records every read.
struct Sequential {
    inner: MemorySource,
    reads: Mutex<Vec<([u64; 3], [u64; 3])>>,
    next_z: AtomicU64,
}

impl VolumeSource for Sequential {
    fn dims(&self) -> [u64; 3] {
        self.inner.dims()
    }
    fn dtype(&self) -> DType {
        self.inner.dtype()
    }
    fn sequential(&self) -> bool {
        true
    }
    fn input_bytes(&self) -> u64 {
        self.inner.input_bytes()
    }
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        let d = self.dims();
        if origin[0] != 0 || origin[1] != 0 || size[0] != d[0] || size[1] != d[1] {
            return Err(VolumeError::Invalid(format!("partial slab read {origin:?} {size:?}")));
        }
        if self.next_z.swap(origin[2] + size[2], Ordering::SeqCst) != origin[2] {
            return Err(VolumeError::Invalid(format!("read at z={} out of order", origin[2])));
        }
        self.reads.lock().unwrap().push((origin, size));
        self.inner.read_box(origin, size, out)
    }
}

#[test]
fn sequential_sources_are_read_forward_once() {
    let dims = [50, 40, 100];
    let voxels: Vec<u8> = make_volume(dims, 9, false);
    let src = Sequential {
        inner: MemorySource::from_voxels(dims, &voxels),
        reads: Mutex::new(Vec::new()),
        next_z: AtomicU64::new(0),
    };
    let dir = tempfile::tempdir().unwrap();
    let opts = ConvertOptions {
        brick: 16,
        memory_budget: 200_000,
        ..Default::default()
    };
    convert(&src, &dir.path().join("s"), &opts, &NoProgress).unwrap();
    let total: u64 = src.reads.lock().unwrap().iter().map(|r| r.1[2]).sum();
    assert_eq!(total, dims[2], "every z-plane read exactly once");
    let tv = TreeVolume::open(dir.path().join("s")).unwrap();
    assert_eq!(
        tv.sample::<u8>(0, [3.0, 4.0, 77.0]),
        voxels[3 + 50 * (4 + 40 * 77)] as f32
    );
    // Too small a budget for a whole slab is refused, with nothing written.
    let small = ConvertOptions {
        brick: 16,
        memory_budget: 20_000,
        ..Default::default()
    };
    src.next_z.store(0, Ordering::SeqCst);
    let err = convert(&src, &dir.path().join("t"), &small, &NoProgress).unwrap_err();
    assert!(err.to_string().contains("memory budget"), "{err}");
    assert_no_leftovers(dir.path(), &["s"]);
}

fn assert_no_leftovers(dir: &Path, expect: &[&str]) {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, expect, "unexpected entries in {}", dir.display());
}

#[test]
fn corruption_and_truncation_are_detected() {
    let dims = [40, 40, 40];
    let voxels: Vec<u16> = make_volume(dims, 3, false);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x");
    let r = convert(
        &MemorySource::from_voxels(dims, &voxels),
        &out,
        &ConvertOptions {
            brick: 16,
            ..Default::default()
        },
        &NoProgress,
    )
    .unwrap();
    assert!(r.data_bytes > 0);
    let data = out.join("data.vxd");
    let meta = out.join("meta.vxm");
    let good_data = std::fs::read(&data).unwrap();
    let good_meta = std::fs::read(&meta).unwrap();
    // A flipped byte in a brick: verify names that brick.
    let tv = TreeVolume::open(&out).unwrap();
    let (victim, node) = tv
        .iter_nodes()
        .enumerate()
        .find(|(_, n)| n.offset != NOT_STORED)
        .map(|(i, n)| (i, *n))
        .unwrap();
    drop(tv);
    let mut bad = good_data.clone();
    bad[node.offset as usize + 1234] ^= 0x10;
    std::fs::write(&data, &bad).unwrap();
    let tv = TreeVolume::open(&out).unwrap();
    match tv.verify(&|_| {}) {
        Err(VolumeError::BrickChecksum { node, .. }) => assert_eq!(node, victim as u64),
        other => panic!("expected a brick checksum error, got {other:?}"),
    }
    drop(tv);
    std::fs::write(&data, &good_data).unwrap();
    // A flipped byte anywhere in the metadata: in the header or the chunk table, open fails; in
    // the records, the first use of its chunk fails (the node reads as empty and `read_error`
    // says why), and so do `verify` and a scan.
    let node_count = TreeVolume::open(&out).unwrap().node_count();
    let records = 256..256 + 56 * node_count;
    assert_eq!(good_meta.len(), records.end + 16 * node_count.div_ceil(4096));
    for i in (0..good_meta.len()).step_by(13) {
        let mut m = good_meta.clone();
        m[i] ^= 0x01;
        std::fs::write(&meta, &m).unwrap();
        match TreeVolume::open(&out) {
            Err(_) => assert!(!records.contains(&i), "record byte {i}: open read the records"),
            Ok(tv) => {
                assert!(records.contains(&i), "metadata byte {i} flip not detected at open");
                let node = (i - 256) / 56;
                assert_eq!(tv.read_error(), None);
                let _ = tv.node(node);
                let err = tv
                    .read_error()
                    .unwrap_or_else(|| panic!("record byte {i} flip not detected"));
                assert!(err.contains("checksum"), "{err}");
                assert!(tv.verify(&|_| {}).is_err());
                assert!(tv.for_each_node(|_, _| {}).is_err());
            }
        }
    }
    std::fs::write(&meta, &good_meta).unwrap();
    // Truncated files: open fails.
    std::fs::write(&data, &good_data[..good_data.len() - 4096]).unwrap();
    assert!(matches!(TreeVolume::open(&out), Err(VolumeError::DataTooShort { .. })));
    std::fs::write(&data, &good_data).unwrap();
    std::fs::write(&meta, &good_meta[..good_meta.len() - 1]).unwrap();
    assert!(TreeVolume::open(&out).is_err());
    std::fs::write(&meta, &good_meta).unwrap();
    TreeVolume::open(&out).unwrap().verify(&|_| {}).unwrap();
}

#[test]
fn output_is_atomic_and_not_clobbered() {
    let dims = [30, 30, 30];
    let voxels: Vec<u8> = make_volume(dims, 4, false);
    let src = MemorySource::from_voxels(dims, &voxels);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    let opts = ConvertOptions {
        brick: 16,
        ..Default::default()
    };
    convert(&src, &out, &opts, &NoProgress).unwrap();
    // Exists: refused without force, replaced with it.
    let err = convert(&src, &out, &opts, &NoProgress).unwrap_err();
    assert!(err.to_string().contains("--force"), "{err}");
    let other: Vec<u8> = vec![9; 27000];
    convert(
        &MemorySource::from_voxels(dims, &other),
        &out,
        &ConvertOptions {
            force: true,
            ..opts.clone()
        },
        &NoProgress,
    )
    .unwrap();
    assert_eq!(TreeVolume::open(&out).unwrap().sample::<u8>(0, [1.0, 2.0, 3.0]), 9.0);
    // Something that is not a dataset is never replaced, even with force.
    let file = dir.path().join("notes.txt");
    std::fs::write(&file, b"keep me").unwrap();
    assert!(convert(
        &src,
        &file,
        &ConvertOptions {
            force: true,
            ..opts.clone()
        },
        &NoProgress
    )
    .is_err());
    assert_eq!(std::fs::read(&file).unwrap(), b"keep me");
    // A failing source leaves nothing behind.
    struct Failing;
    impl VolumeSource for Failing {
        fn dims(&self) -> [u64; 3] {
            [40, 40, 40]
        }
        fn dtype(&self) -> DType {
            DType::U8
        }
        fn input_bytes(&self) -> u64 {
            64000
        }
        fn read_box(&self, origin: [u64; 3], _: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
            if origin[2] > 0 {
                return Err(VolumeError::Invalid("device on fire".into()));
            }
            out.fill(1);
            Ok(())
        }
    }
    let err = convert(
        &Failing,
        &dir.path().join("f"),
        &ConvertOptions {
            brick: 16,
            ..Default::default()
        },
        &NoProgress,
    )
    .unwrap_err();
    assert!(err.to_string().contains("device on fire"));
    // A stale staging folder of a dead writer (its lock file not locked) is cleaned up by the
    // next conversion; a folder without a lock file (another tool's, or an older version's) is
    // left alone, since nothing says its writer is gone (issue 22).
    std::fs::create_dir(dir.path().join(".old.voxcast-tmp-elsewhere-4000000000-0")).unwrap();
    std::fs::write(dir.path().join(".old.voxcast-lock-elsewhere-4000000000-0"), b"").unwrap();
    std::fs::create_dir(dir.path().join(".older.voxcast-tmp-4000000000-0")).unwrap();
    convert(&src, &dir.path().join("g"), &opts, &NoProgress).unwrap();
    assert_no_leftovers(dir.path(), &[".older.voxcast-tmp-4000000000-0", "ds", "g", "notes.txt"]);
}

#[test]
fn thread_count_does_not_change_the_dataset() {
    let dims = [90, 61, 47];
    let voxels: Vec<i16> = make_volume(dims, 11, false);
    let src = MemorySource::from_voxels(dims, &voxels);
    let dir = tempfile::tempdir().unwrap();
    let mut trees = Vec::new();
    for (i, threads) in [1usize, 4].into_iter().enumerate() {
        let out = dir.path().join(format!("t{i}"));
        let opts = ConvertOptions {
            brick: 16,
            threads: Some(threads),
            ..Default::default()
        };
        convert(&src, &out, &opts, &NoProgress).unwrap();
        trees.push(TreeVolume::open(&out).unwrap());
    }
    let (a, b) = (&trees[0], &trees[1]);
    for (i, (na, nb)) in a.iter_nodes().zip(b.iter_nodes()).enumerate() {
        assert_eq!(
            (na.range_min, na.range_max, na.brick_min, na.brick_max, na.crc, na.flags),
            (nb.range_min, nb.range_max, nb.brick_min, nb.brick_max, nb.crc, nb.flags),
            "node {i}"
        );
        assert_eq!(a.brick_bytes(i), b.brick_bytes(i));
    }
}

/// Issue 16: the same input and options give byte-identical `data.vxd` and `meta.vxm` for any
/// thread count and any memory budget (bricks are written in node order, each at the
/// page-rounded end of the one before).
#[test]
fn output_is_byte_identical_for_any_threads_and_memory() {
    let dims = [90, 61, 47];
    let voxels: Vec<i16> = make_volume(dims, 11, false);
    let src = MemorySource::from_voxels(dims, &voxels);
    let dir = tempfile::tempdir().unwrap();
    let mut first: Option<(Vec<u8>, Vec<u8>)> = None;
    let mut tilings = Vec::new();
    for threads in [1usize, 2, 3] {
        // 1 GiB holds whole slabs; 300 kB forces level-0 tiles of a few rows of bricks.
        for budget in [1u64 << 30, 300_000] {
            let out = dir.path().join(format!("t{threads}-{budget}"));
            let opts = ConvertOptions {
                brick: 16,
                threads: Some(threads),
                memory_budget: budget,
                ..Default::default()
            };
            let report = convert(&src, &out, &opts, &NoProgress).unwrap();
            tilings.push(report.tile_bricks);
            let files = (
                std::fs::read(out.join("data.vxd")).unwrap(),
                std::fs::read(out.join("meta.vxm")).unwrap(),
            );
            match &first {
                None => first = Some(files),
                Some(f) => {
                    assert!(
                        f.0 == files.0,
                        "data.vxd differs with {threads} threads, budget {budget}"
                    );
                    assert!(
                        f.1 == files.1,
                        "meta.vxm differs with {threads} threads, budget {budget}"
                    );
                }
            }
        }
    }
    assert!(
        tilings.iter().any(|t| *t != tilings[0]),
        "the budgets gave one tiling: {tilings:?}"
    );
}

/// Issue 16: edge bricks store only their valid voxels, yet every sample at every level is the
/// same, bit for bit, as from a brick padded by replication (format version 1), for sizes 2..300
/// on each axis. The reference builds the padded B^3 brick from the level's voxels and samples it
/// with the full-brick indexer, the version-1 reader's code path.
#[test]
fn padding_free_edge_bricks_sample_like_padded_ones() {
    use voxcast_volume::format::BrickIndexer;
    use voxcast_volume::sampler::sample_brick;
    let dir = tempfile::tempdir().unwrap();
    for n in 2u64..=300 {
        let axis = (n % 3) as usize;
        let mut dims = [2 + n % 7, 3 + n % 5, 2 + n % 4];
        dims[axis] = n;
        let brick = if n % 2 == 0 { 16 } else { 32 };
        let layout = if n % 4 < 2 { Layout::Morton } else { Layout::Linear };
        let voxels: Vec<u16> = make_volume(dims, n, false);
        let out = dir.path().join(format!("n{n}"));
        let opts = ConvertOptions {
            brick,
            layout,
            threads: Some(1),
            ..Default::default()
        };
        convert(&MemorySource::from_voxels(dims, &voxels), &out, &opts, &NoProgress).unwrap();
        let tv = TreeVolume::open(&out).unwrap();
        let g = tv.geometry().clone();
        let full = BrickIndexer::new(brick as u32, layout);
        let b = brick as usize;
        let mut rng = Rng(n);
        for l in 0..g.level_count() {
            let lg = *g.level(l);
            // The level's voxels, read from the valid part of each brick.
            let d = lg.dims;
            let mut grid = vec![0u16; (d[0] * d[1] * d[2]) as usize];
            for z in 0..d[2] {
                for y in 0..d[1] {
                    for x in 0..d[0] {
                        let p = [x, y, z];
                        let bi = [0, 1, 2].map(|a| (p[a] / (brick - 1)).min(lg.bricks[a] - 1));
                        let o = g.brick_origin(bi);
                        let ni = g.node_index(l, bi) as usize;
                        let (u, v, w) = ((x - o[0]) as usize, (y - o[1]) as usize, (z - o[2]) as usize);
                        grid[(x + d[0] * (y + d[1] * z)) as usize] = brick_voxel(&tv, ni, u, v, w);
                    }
                }
            }
            if l == 0 {
                assert!(grid == voxels, "n {n}: level 0 differs from the input");
            }
            // Samples: at lattice points and random points, edges and corners included.
            let mut padded_bricks = std::collections::HashMap::new();
            for k in 0..400 {
                let p: [f32; 3] = std::array::from_fn(|a| {
                    let m = (dims[a] - 1) as f32;
                    match k % 4 {
                        0 => m,
                        1 => (rng.next() % dims[a]) as f32,
                        _ => (rng.unit() as f32 * m).min(m),
                    }
                });
                let (node, local) = tv.locate(l, p);
                let (_, bi) = g.node_position(node as u64).unwrap();
                let padded = padded_bricks.entry(node).or_insert_with(|| {
                    let o = g.brick_origin(bi);
                    let mut padded = vec![0u16; b * b * b];
                    for w in 0..b {
                        for v in 0..b {
                            for u in 0..b {
                                let q = [u, v, w].map(|i| i as u64);
                                let c = [0, 1, 2].map(|a| (o[a] + q[a]).min(d[a] - 1));
                                padded[full.index(u, v, w)] = grid[(c[0] + d[0] * (c[1] + d[1] * c[2])) as usize];
                            }
                        }
                    }
                    padded
                });
                let want = sample_brick(padded, &full, b, local);
                let got = tv.sample::<u16>(l, p);
                assert_eq!(got.to_bits(), want.to_bits(), "n {n} dims {dims:?} level {l} at {p:?}");
            }
        }
    }
}

/// Issue 15: a version-1 dataset (48-byte nodes, no stored error) is refused at open with the
/// one line docs/format.md promises, never reinterpreted.
#[test]
fn version_1_datasets_are_refused_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    let v: Vec<u8> = (0..20 * 20 * 20).map(|i| (i % 251) as u8).collect();
    convert(
        &MemorySource::from_voxels([20, 20, 20], &v),
        &out,
        &ConvertOptions {
            brick: 16,
            ..Default::default()
        },
        &NoProgress,
    )
    .unwrap();
    let meta = out.join("meta.vxm");
    let mut b = std::fs::read(&meta).unwrap();
    b[8..12].copy_from_slice(&1u32.to_le_bytes());
    let crc = voxcast_volume::format::checksum(&b[..252]);
    b[252..256].copy_from_slice(&crc.to_le_bytes());
    std::fs::write(&meta, &b).unwrap();
    let e = TreeVolume::open(&out)
        .err()
        .expect("a version-1 dataset must not open")
        .to_string();
    assert!(e.contains("version 1") && e.contains("convert the source again"), "{e}");
    assert!(!e.contains('\n'), "one line: {e}");
}
