//! Issue 20 item 3: a frame of a volume read in place tells its source the frame's budget and
//! reports what the source did meanwhile (requests; decoded chunks), for one layer and for a
//! frame of several layers, where a volume drawn twice counts once.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use voxcast_format::{DType, Header, Layout};
use voxcast_render::{render, render_channels, Budget, Camera, Layer, Lod, RenderSettings, TransferFunction};
use voxcast_volume::{BrickSource, CacheStats, RequestStats, TreeVolume};

/// What the source did: box reads, and the last budget it was told.
#[derive(Default)]
struct Counts {
    reads: AtomicU64,
    budget: Mutex<Option<Option<u64>>>,
}

/// A source that counts one request and one decoded chunk per box read.
struct Counting(Arc<Counts>);

impl std::ops::Deref for Counting {
    type Target = Counts;
    fn deref(&self) -> &Counts {
        &self.0
    }
}

const DIMS: [u64; 3] = [40, 36, 30];

impl BrickSource for Counting {
    fn has_level(&self, level: usize) -> bool {
        level == 0
    }
    fn read_box(&self, _level: usize, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), String> {
        self.reads.fetch_add(1, Ordering::Relaxed);
        let mut at = 0;
        for z in origin[2]..origin[2] + size[2] {
            for y in origin[1]..origin[1] + size[1] {
                for x in origin[0]..origin[0] + size[0] {
                    let v = ((x * 7 + y * 13 + z * 29) * 97 % 60000) as u16;
                    out[at..at + 2].copy_from_slice(&v.to_ne_bytes());
                    at += 2;
                }
            }
        }
        Ok(())
    }
    fn requests(&self) -> Option<RequestStats> {
        let n = self.reads.load(Ordering::Relaxed);
        Some(RequestStats {
            requests: n,
            bytes: 100 * n,
            ..Default::default()
        })
    }
    fn set_budget(&self, bytes: Option<u64>) {
        *self.budget.lock().unwrap() = Some(bytes);
    }
    fn cache_stats(&self) -> Option<CacheStats> {
        let n = self.reads.load(Ordering::Relaxed);
        Some(CacheStats {
            held_bytes: 10,
            cap_bytes: 1000,
            hits: 2 * n,
            misses: n,
        })
    }
}

fn volume(src: &Arc<Counts>) -> TreeVolume {
    let header = Header {
        version: voxcast_format::VERSION,
        dtype: DType::U16,
        layout: Layout::Morton,
        brick: 16,
        dims: DIMS,
        spacing: [1.0; 3],
        origin: [0.0; 3],
        affine: Header::diagonal_affine([1.0; 3], [0.0; 3]),
        labels: false,
        channels: 1,
        value_min: 0.0,
        value_max: 65535.0,
        stored_bricks: 0,
        data_bytes: 0,
        octree_crc: 0,
    };
    TreeVolume::from_source(header, Arc::new(Counting(src.clone())), Path::new("counting")).unwrap()
}

#[test]
fn frames_report_their_store_work_and_pass_the_budget() {
    let src = Arc::new(Counts::default());
    let vol = volume(&src);
    let tf = TransferFunction::new(
        vec![(0.0, [1.0, 0.8, 0.2]), (1.0, [0.2, 0.5, 1.0])],
        vec![(0.0, 0.0), (1.0, 5.0)],
        None,
    )
    .unwrap();
    let camera = Camera::orbit(30.0, 20.0, 2.2, [0.0; 3], 35.0);
    let settings = RenderSettings {
        width: 24,
        height: 20,
        threads: Some(2),
        lod: Lod::Lossless,
        budget: Budget::Bytes(8 << 20),
        ..Default::default()
    };
    let (_, first) = render(&vol, &camera, &tf, &settings).unwrap();
    assert_eq!(*src.budget.lock().unwrap(), Some(Some(8 << 20)));
    let n = src.reads.load(Ordering::Relaxed);
    assert!(n > 0);
    let r = first.requests.unwrap();
    assert_eq!((r.requests, r.bytes), (n, 100 * n));
    let c = first.decoded_chunks.unwrap();
    assert_eq!((c.held_bytes, c.cap_bytes, c.hits, c.misses), (10, 1000, 2 * n, n));
    // Bricks are filled now: the next frame reads nothing, and says so.
    let (_, again) = render(&vol, &camera, &tf, &settings).unwrap();
    assert_eq!(again.requests.unwrap().requests, 0);
    assert_eq!(again.decoded_chunks.unwrap().misses, 0);
    // Several layers of one volume read in place: counted once; the budget reaches it too.
    let evicted = {
        let mut v = vol;
        let dropped = v.evict_filled(0);
        assert!(dropped > 0);
        v
    };
    let before = src.reads.load(Ordering::Relaxed);
    let layers = [Layer::new(&evicted, &tf), Layer::new(&evicted, &tf)];
    let auto = RenderSettings {
        budget: Budget::Unlimited,
        ..settings
    };
    let (_, both) = render_channels(&layers, &camera, &auto).unwrap();
    assert_eq!(*src.budget.lock().unwrap(), Some(None));
    let d = src.reads.load(Ordering::Relaxed) - before;
    assert!(d > 0, "the evicted bricks are read again");
    assert_eq!(both.requests.unwrap().requests, d);
    assert_eq!(both.decoded_chunks.unwrap().misses, d);
    assert_eq!(both.decoded_chunks.unwrap().held_bytes, 10);
}
