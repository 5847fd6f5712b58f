//! Issue 17: the constant-region fast path. A source that knows a box is constant
//! (`VolumeSource::constant_box`) is converted without reading that box, into exactly the bytes
//! a dense conversion (every voxel read) gives.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::format::{DType, Layout};
use voxcast_volume::generate::{Generator, Kind};
use voxcast_volume::{MemorySource, TreeVolume, VolumeError, VolumeSource};

/// Wraps a source and counts the voxels read; `hints` false hides its constant boxes, which
/// makes the converter read every voxel (the dense path).
struct Counted<'a> {
    inner: &'a dyn VolumeSource,
    hints: bool,
    voxels_read: AtomicU64,
}

impl<'a> Counted<'a> {
    fn new(inner: &'a dyn VolumeSource, hints: bool) -> Counted<'a> {
        Counted {
            inner,
            hints,
            voxels_read: AtomicU64::new(0),
        }
    }
}

impl VolumeSource for Counted<'_> {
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
        self.voxels_read.fetch_add(size.iter().product(), Ordering::Relaxed);
        self.inner.read_box(origin, size, out)
    }
    fn constant_box(&self, origin: [u64; 3], size: [u64; 3]) -> Option<Vec<u8>> {
        self.hints.then(|| self.inner.constant_box(origin, size)).flatten()
    }
}

/// A memory volume that answers `constant_box` truthfully by looking (tests only).
struct Looked(MemorySource);

impl VolumeSource for Looked {
    fn dims(&self) -> [u64; 3] {
        self.0.dims
    }
    fn dtype(&self) -> DType {
        self.0.dtype
    }
    fn input_bytes(&self) -> u64 {
        self.0.bytes.len() as u64
    }
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        self.0.read_box(origin, size, out)
    }
    fn constant_box(&self, origin: [u64; 3], size: [u64; 3]) -> Option<Vec<u8>> {
        let vs = self.0.dtype.size();
        let mut buf = vec![0u8; (size.iter().product::<u64>() as usize) * vs];
        self.0.read_box(origin, size, &mut buf).ok()?;
        let first = buf[..vs].to_vec();
        buf.chunks_exact(vs).all(|v| v == first.as_slice()).then_some(first)
    }
}

fn files(dir: &Path) -> (Vec<u8>, Vec<u8>) {
    (
        std::fs::read(dir.join("meta.vxm")).unwrap(),
        std::fs::read(dir.join("data.vxd")).unwrap(),
    )
}

fn convert_both(src: &dyn VolumeSource, opts: &ConvertOptions, tmp: &Path, name: &str) -> (u64, u64) {
    let hinted = Counted::new(src, true);
    let dense = Counted::new(src, false);
    let (a, b) = (
        tmp.join(format!("{name}-fast.vxc")),
        tmp.join(format!("{name}-dense.vxc")),
    );
    convert(&hinted, &a, opts, &NoProgress).unwrap();
    convert(&dense, &b, opts, &NoProgress).unwrap();
    let (fa, fb) = (files(&a), files(&b));
    assert!(fa.0 == fb.0, "{name}: metadata differs from the dense conversion");
    assert!(fa.1 == fb.1, "{name}: data differs from the dense conversion");
    TreeVolume::open(&a).unwrap().verify(&|_| {}).unwrap();
    (
        hinted.voxels_read.load(Ordering::Relaxed),
        dense.voxels_read.load(Ordering::Relaxed),
    )
}

#[test]
fn sparse_generator_converts_like_a_dense_read_of_the_same_volume() {
    let tmp = tempfile::tempdir().unwrap();
    let dims = [300, 260, 240];
    for (dtype, brick, layout) in [(DType::U8, 16, Layout::Morton), (DType::U16, 32, Layout::Linear)] {
        let g = Generator::new(Kind::Sparse, dims, dtype, 11).unwrap();
        let opts = ConvertOptions {
            brick,
            layout,
            threads: Some(2),
            memory_budget: 8 << 20,
            ..Default::default()
        };
        let (fast, dense) = convert_both(&g, &opts, tmp.path(), &format!("sparse-{dtype}-{brick}"));
        let total: u64 = dims.iter().product();
        assert!(dense >= total, "the dense path read {dense} of {total} voxels");
        // Four phantoms of at most 1/16 of the edge: a few percent of the volume.
        assert!(fast * 10 < total, "the fast path read {fast} of {total} voxels");
    }
    // The ct kind knows its background too (a large share of it is objects, so the reads are
    // about the same).
    let g = Generator::new(Kind::Ct, [120, 100, 90], DType::U16, 2).unwrap();
    let opts = ConvertOptions {
        brick: 16,
        ..Default::default()
    };
    convert_both(&g, &opts, tmp.path(), "ct");
}

#[test]
fn known_constant_regions_of_any_value_give_the_dense_bytes() {
    // Blocks of constant values (NaN, a negative value, zero) and noisy blocks, f32 and i16, so
    // coarse levels meet constant children of different values and NaN.
    let tmp = tempfile::tempdir().unwrap();
    let dims = [100u64, 57, 130];
    let n = dims.iter().product::<u64>() as usize;
    let f: Vec<f32> = (0..n)
        .map(|i| {
            let (x, z) = (i as u64 % dims[0], i as u64 / (dims[0] * dims[1]));
            // Slabs of three bricks (15 cells each) and two halves in x: most bricks lie
            // inside one region (a brick holds its neighbour's first voxel too).
            match (z / 45 + 2 * (x >= 60) as u64) % 4 {
                0 => f32::NAN,
                1 => -3.5,
                2 => ((i * 7919) % 1000) as f32 * 0.25,
                _ => 0.0,
            }
        })
        .collect();
    let i16s: Vec<i16> = f.iter().map(|v| if v.is_nan() { -7 } else { *v as i16 }).collect();
    for (name, src) in [
        ("f32", Looked(MemorySource::from_voxels(dims, &f))),
        ("i16", Looked(MemorySource::from_voxels(dims, &i16s))),
    ] {
        let opts = ConvertOptions {
            brick: 16,
            threads: Some(2),
            memory_budget: 1 << 20,
            ..Default::default()
        };
        let (fast, dense) = convert_both(&src, &opts, tmp.path(), name);
        assert!(fast < dense, "{name}: {fast} voxels read with hints, {dense} without");
    }
}
