//! Issue 17: a Zarr chunk that does not exist holds the fill value. The converter learns that
//! from `constant_box` and never reads or decodes it, and the dataset is byte for byte the one a
//! dense volume with the fill value there gives. The store is written here by hand, as the other
//! Zarr tests do: version 2, uncompressed chunks (the format is only the JSON and the raw bytes).

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use voxcast_format::DType;
use voxcast_io::ImportOptions;
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::{MemorySource, VolumeError, VolumeSource};

const SHAPE: [u64; 3] = [70, 52, 90]; // x, y, z
const CHUNK: u64 = 16;
const FILL: u16 = 7;

/// Which chunks exist: two of the 5 x 4 x 6 (one inside, one at the far corner, whose chunk is
/// cut by the array's edge); the rest is missing.
fn present(c: [u64; 3]) -> bool {
    c == [1, 1, 2] || c == [4, 3, 5]
}

/// Counts every box read and records those lying wholly inside missing chunks.
struct Counted<'a> {
    inner: &'a dyn VolumeSource,
    voxels: AtomicU64,
    in_missing: Mutex<Vec<([u64; 3], [u64; 3])>>,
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
        self.voxels.fetch_add(size.iter().product(), Ordering::Relaxed);
        let lo = origin.map(|o| o / CHUNK);
        let hi = [0, 1, 2].map(|a| (origin[a] + size[a] - 1) / CHUNK);
        let mut any = false;
        for cz in lo[2]..=hi[2] {
            for cy in lo[1]..=hi[1] {
                for cx in lo[0]..=hi[0] {
                    any |= present([cx, cy, cz]);
                }
            }
        }
        if !any {
            self.in_missing.lock().unwrap().push((origin, size));
        }
        self.inner.read_box(origin, size, out)
    }
    fn constant_box(&self, origin: [u64; 3], size: [u64; 3]) -> Option<Vec<u8>> {
        self.inner.constant_box(origin, size)
    }
}

/// Write the store and return the dense voxels it stands for (x fastest).
fn write_store(dir: &Path) -> Vec<u16> {
    std::fs::create_dir_all(dir).unwrap();
    let meta = serde_json::json!({
        "zarr_format": 2, "shape": [SHAPE[2], SHAPE[1], SHAPE[0]], "chunks": [CHUNK, CHUNK, CHUNK],
        "dtype": "<u2", "compressor": null, "fill_value": FILL, "order": "C", "filters": null
    });
    std::fs::write(dir.join(".zarray"), meta.to_string()).unwrap();
    let value = |x: u64, y: u64, z: u64| ((x * 31 + y * 17 + z * 7) % 1000 + 100) as u16;
    let mut dense = vec![FILL; SHAPE.iter().product::<u64>() as usize];
    let n = SHAPE.map(|d| d.div_ceil(CHUNK));
    for cz in 0..n[2] {
        for cy in 0..n[1] {
            for cx in 0..n[0] {
                if !present([cx, cy, cz]) {
                    continue;
                }
                // A version-2 chunk is always whole (C order, z slowest), also at the edges.
                let mut bytes = Vec::with_capacity((CHUNK * CHUNK * CHUNK * 2) as usize);
                for k in 0..CHUNK {
                    for j in 0..CHUNK {
                        for i in 0..CHUNK {
                            let (x, y, z) = (cx * CHUNK + i, cy * CHUNK + j, cz * CHUNK + k);
                            let v = value(x, y, z);
                            bytes.extend_from_slice(&v.to_le_bytes());
                            if x < SHAPE[0] && y < SHAPE[1] && z < SHAPE[2] {
                                dense[((z * SHAPE[1] + y) * SHAPE[0] + x) as usize] = v;
                            }
                        }
                    }
                }
                std::fs::write(dir.join(format!("{cz}.{cy}.{cx}")), bytes).unwrap();
            }
        }
    }
    dense
}

#[test]
fn missing_chunks_are_never_read_and_convert_like_the_fill_value() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("a.zarr");
    let dense = write_store(&store);
    let src = voxcast_io::open(&store, &ImportOptions::default()).unwrap().unwrap();
    assert_eq!(src.dims(), SHAPE);
    let counted = Counted {
        inner: src.as_ref(),
        voxels: AtomicU64::new(0),
        in_missing: Mutex::new(Vec::new()),
    };
    let opts = ConvertOptions {
        brick: 16,
        threads: Some(2),
        ..Default::default()
    };
    let (a, b) = (tmp.path().join("zarr.vxc"), tmp.path().join("dense.vxc"));
    convert(&counted, &a, &opts, &NoProgress).unwrap();
    convert(&MemorySource::from_voxels(SHAPE, &dense), &b, &opts, &NoProgress).unwrap();
    let missing = counted.in_missing.lock().unwrap().clone();
    assert!(missing.is_empty(), "boxes read inside missing chunks only: {missing:?}");
    let total: u64 = SHAPE.iter().product();
    let read = counted.voxels.load(Ordering::Relaxed);
    assert!(read * 4 < total, "read {read} of {total} voxels");
    for f in ["meta.vxm", "data.vxd"] {
        assert!(
            std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(),
            "{f} differs from the dense conversion"
        );
    }
}
