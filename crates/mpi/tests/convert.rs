//! Parallel conversion on in-process ranks (threads) against one process (issue 18): the
//! dataset is byte for byte the same for any rank count, and a rank that fails makes every rank
//! fail with nothing published.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use voxcast_format::{DType, Layout};
use voxcast_mpi::LocalGroup;
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::generate::{Generator, Kind};
use voxcast_volume::{MemorySource, VolumeError, VolumeSource};

/// A source read in whole x-y slabs, forward (as a TIFF stack is read): each rank's copy
/// starts at its own first slab.
struct Slabs {
    inner: Generator,
    next_z: AtomicU64,
}

impl VolumeSource for Slabs {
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
        if self.next_z.swap(origin[2] + size[2], Ordering::SeqCst) > origin[2] {
            return Err(VolumeError::Invalid(format!("read at z={} backwards", origin[2])));
        }
        self.inner.read_box(origin, size, out)
    }
}

/// Every file of two dataset directories, byte for byte.
fn same_files(a: &Path, b: &Path) {
    let names = |d: &Path| {
        let mut v: Vec<_> = std::fs::read_dir(d).unwrap().map(|e| e.unwrap().file_name()).collect();
        v.sort();
        v
    };
    assert_eq!(names(a), names(b), "{} against {}", a.display(), b.display());
    for n in names(a) {
        let (x, y) = (std::fs::read(a.join(&n)).unwrap(), std::fs::read(b.join(&n)).unwrap());
        assert!(x == y, "{:?} differs ({} and {} bytes)", n, x.len(), y.len());
    }
}

/// Convert on `n` in-process ranks, each with its own source from `make(rank)`; every rank's
/// result.
fn parallel<'a>(
    n: usize,
    make: &(dyn Fn(usize) -> Result<Box<dyn VolumeSource + 'a>, String> + Sync),
    out: &Path,
    opts: &ConvertOptions,
) -> Vec<Result<voxcast_volume::ConvertReport, VolumeError>> {
    let group = LocalGroup::new(n, Duration::from_secs(60));
    std::thread::scope(|sc| {
        let hs: Vec<_> = group
            .iter()
            .enumerate()
            .map(|(r, t)| {
                sc.spawn(move || {
                    let src = make(r);
                    voxcast_mpi::convert(t, src.as_deref().map_err(|e| e.clone()), out, opts, &NoProgress)
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

#[test]
fn one_to_four_ranks_write_the_single_process_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // (kind, dims, type, brick, layout, labels, slab reads, memory budget)
    #[rustfmt::skip]
    let cases = [
        (Kind::Ct, [80, 72, 64], DType::U16, 16, Layout::Morton, false, false, 1 << 30),
        (Kind::Em, [37, 50, 70], DType::F32, 16, Layout::Linear, false, true, 1 << 30),
        (Kind::Ct, [60, 40, 90], DType::U8, 16, Layout::Morton, true, false, 1 << 30),
        (Kind::Ml, [50, 50, 50], DType::I16, 16, Layout::Morton, false, false, 1 << 19),
        // Mostly known-constant bricks: the split weighs the layers unevenly.
        (Kind::Sparse, [160, 96, 128], DType::U16, 16, Layout::Morton, false, false, 1 << 30),
    ];
    for (i, &(kind, dims, dtype, brick, layout, labels, slabs, memory_budget)) in cases.iter().enumerate() {
        let opts = ConvertOptions {
            brick,
            layout,
            labels,
            threads: Some(1),
            memory_budget,
            ..Default::default()
        };
        let make = |_: usize| -> Result<Box<dyn VolumeSource>, String> {
            let g = Generator::new(kind, dims, dtype, 3).unwrap();
            Ok(if slabs {
                Box::new(Slabs {
                    inner: g,
                    next_z: AtomicU64::new(0),
                })
            } else {
                Box::new(g)
            })
        };
        let one = d.join(format!("one{i}"));
        let want = convert(make(0).unwrap().as_ref(), &one, &opts, &NoProgress).unwrap();
        for n in 1..=4 {
            let out = d.join(format!("par{i}-{n}"));
            for (r, got) in parallel(n, &make, &out, &opts).into_iter().enumerate() {
                let got = got.unwrap_or_else(|e| panic!("case {i}, {n} ranks, rank {r}: {e}"));
                assert_eq!(got.levels, want.levels, "case {i}, {n} ranks, rank {r}");
                assert_eq!(got.data_bytes, want.data_bytes);
            }
            same_files(&one, &out);
        }
    }
}

#[test]
fn a_rank_that_cannot_read_its_input_fails_every_rank_and_publishes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let opts = ConvertOptions {
        brick: 16,
        threads: Some(1),
        force: true,
        ..Default::default()
    };
    let dims = [40, 40, 40];
    let good: Vec<u8> = (0..64000u32).map(|i| (i % 251) as u8).collect();
    // An old dataset at the name stays as it was.
    let out = d.join("out");
    let old = MemorySource::from_voxels(dims, &vec![7u8; 64000]);
    convert(&old, &out, &opts, &NoProgress).unwrap();
    let before: Vec<_> = ["meta.vxm", "data.vxd"]
        .iter()
        .map(|f| std::fs::read(out.join(f)).unwrap())
        .collect();
    let listing = |d: &Path| {
        let mut v: Vec<_> = std::fs::read_dir(d).unwrap().map(|e| e.unwrap().file_name()).collect();
        v.sort();
        v
    };
    let names = listing(d);
    // Rank 2 cannot open it; rank 1 reads a volume of other dimensions.
    for (bad, expect) in [(2, "rank 2: no such file"), (1, "rank 1's input is not rank 0's")] {
        let make = |r: usize| -> Result<Box<dyn VolumeSource>, String> {
            match r {
                2 if bad == 2 => Err("no such file".into()),
                1 if bad == 1 => Ok(Box::new(MemorySource::from_voxels([40, 40, 20], &good[..32000]))),
                _ => Ok(Box::new(MemorySource::from_voxels(dims, &good))),
            }
        };
        let results = parallel(3, &make, &out, &opts);
        for (r, res) in results.iter().enumerate() {
            assert!(res.is_err(), "rank {r} succeeded");
        }
        let e0 = results[0].as_ref().unwrap_err().to_string();
        assert!(e0.contains(expect), "rank 0: {e0}");
        let after: Vec<_> = ["meta.vxm", "data.vxd"]
            .iter()
            .map(|f| std::fs::read(out.join(f)).unwrap())
            .collect();
        assert!(after == before, "the old dataset changed");
        assert_eq!(listing(d), names, "something was left next to the output");
    }
}
