//! Bricks read in place from a foreign multiscale store (an OME-Zarr image), lazily.
//!
//! A [`BrickSource`] serves boxes of voxels of some levels of a pyramid whose geometry is the
//! dataset's ([`voxcast_format::Geometry`]); [`TreeVolume::from_source`](crate::TreeVolume::from_source)
//! wraps it as a tree volume whose bricks are filled the first time a ray asks for them (the
//! lazily filled region behind plain reads, `--no-mmap`), and whose missing levels are
//! filtered from the next finer level with the converter's own filter, one brick at a time,
//! memoized by the same region.

use crate::mapped::LazyRegion;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// Voxels of a multiscale store, level by level, in the dataset's geometry.
///
/// Level `l` of the source must have exactly the voxel grid of the geometry's level `l`
/// (`Geometry::level(l).dims`), level-`l` voxel `j` sitting at level-0 index position
/// `j * 2^l`. Levels the source does not have are computed by the volume.
///
/// `read_box` may use rayon: the volume runs it on a pool of its own, never on the pool of the
/// rays that wait for the brick.
pub trait BrickSource: Send + Sync {
    /// Whether level `level` is read from the source (level 0 always is); otherwise the volume
    /// filters it from level `level - 1`.
    fn has_level(&self, level: usize) -> bool;

    /// The voxels of the box `[origin, origin + size)` of level `level` into `out`: x fastest,
    /// then y, then z, native byte order, the header's voxel type (`out.len()` is the box's
    /// voxel count times the voxel size). An error is one line naming what failed (the chunk,
    /// the file); it fails the frame that asked.
    fn read_box(&self, level: usize, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), String>;

    /// Bricks worth filling at once when a frame prefetches (a remote store, whose requests
    /// wait on the network, wants many); 1, the default, means prefetching fills nothing and
    /// the rays fill what they reach.
    fn parallel_fills(&self) -> usize {
        1
    }

    /// The source's requests so far, for a remote one.
    fn requests(&self) -> Option<RequestStats> {
        None
    }

    /// The frame's brick budget in bytes (`None`: no cap), set as each frame starts: a source
    /// keeps its caches (decoded chunks) within a share of it.
    fn set_budget(&self, _bytes: Option<u64>) {}

    /// The source's cache of decoded data, if it has one.
    fn cache_stats(&self) -> Option<CacheStats> {
        None
    }

    /// The smallest and largest value of the box `[origin, origin + size)` of level `level` (as
    /// `read_box` gives them, NaN left out, +-Inf as +-f32::MAX), when the source knows them
    /// without reading anything; `None` otherwise. A bound is enough: the volume skips a node
    /// as empty only where the transfer function is zero over the whole range.
    fn box_range(&self, _level: usize, _origin: [u64; 3], _size: [u64; 3]) -> Option<(f64, f64)> {
        None
    }

    /// How many ranges the source knows and how it learned them. `known_at_open + learned` only
    /// grows; the volume looks at `box_range` again when it does.
    fn range_counts(&self) -> RangeCounts {
        RangeCounts::default()
    }

    /// Keep what was learned for the next session (the range cache), if the source has one.
    fn save_ranges(&self) {}
}

/// A source's cache of decoded data (an in-place store's decoded chunks).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct CacheStats {
    /// Bytes held now, and the cap.
    pub held_bytes: u64,
    pub cap_bytes: u64,
    /// Lookups found in the cache, and those that had to decode, so far.
    pub hits: u64,
    pub misses: u64,
}

/// Counts of a remote source's requests so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct RequestStats {
    /// Requests sent, retries included.
    pub requests: u64,
    /// Of those, retries (a try after a timeout, a dropped connection or a 5xx).
    pub retries: u64,
    /// Requests that failed after their last try.
    pub failures: u64,
    /// Body bytes received.
    pub bytes: u64,
    /// Seconds callers spent waiting for answers (queueing, the requests, the waits between
    /// tries), summed over the threads that waited.
    pub waited_s: f64,
}

impl RequestStats {
    /// What happened between `before` and `self`.
    pub fn since(&self, before: &RequestStats) -> RequestStats {
        RequestStats {
            requests: self.requests - before.requests,
            retries: self.retries - before.retries,
            failures: self.failures - before.failures,
            bytes: self.bytes - before.bytes,
            waited_s: self.waited_s - before.waited_s,
        }
    }
}

/// What a [`BrickSource`] knows about its values without reading them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RangeCounts {
    /// Chunk ranges known when the source was opened (from the range cache).
    pub known_at_open: u64,
    /// Chunk ranges learned since, each the first time its chunk was decoded or found missing.
    pub learned: u64,
    /// Chunks asked of the store: read (or taken from its decoded-chunk cache) or found missing.
    /// A chunk known to be one value (a missing one is the fill value) is never asked again.
    pub requests: u64,
}

/// The bricks of a volume read in place: the lazily filled region, the source, and the pool its
/// reads run on.
pub(crate) struct SourceStore {
    pub(crate) region: LazyRegion,
    source: Arc<dyn BrickSource>,
    /// The source's reads run here: a rayon task that waits for a brick being filled must never
    /// be stolen by the thread filling it (which would wait for itself), so the filling thread
    /// blocks on a plain thread that runs the read on this pool, whose workers never wait for
    /// a brick.
    pool: rayon::ThreadPool,
    /// Voxel bytes read from the source so far.
    read: AtomicU64,
    /// Names the store in errors.
    pub(crate) name: PathBuf,
}

impl SourceStore {
    pub(crate) fn new(
        region: LazyRegion,
        source: Arc<dyn BrickSource>,
        name: PathBuf,
    ) -> Result<SourceStore, crate::VolumeError> {
        let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("voxcast-store-{i}"))
            .build()
            .map_err(|e| crate::VolumeError::Invalid(format!("cannot start the store readers: {e}")))?;
        Ok(SourceStore {
            region,
            source,
            pool,
            read: AtomicU64::new(0),
            name,
        })
    }

    pub(crate) fn has_level(&self, level: usize) -> bool {
        level == 0 || self.source.has_level(level)
    }

    /// The source's box, read on the store's own pool (see [`SourceStore::pool`]).
    pub(crate) fn read_box(
        &self,
        level: usize,
        origin: [u64; 3],
        size: [u64; 3],
        out: &mut [u8],
    ) -> Result<(), String> {
        self.read.fetch_add(out.len() as u64, Ordering::Relaxed);
        let read = move || {
            self.pool
                .install(move || self.source.read_box(level, origin, size, out))
        };
        if rayon::current_thread_index().is_none() {
            // Not a rayon worker: `install` blocks this thread without running other tasks.
            return read();
        }
        std::thread::scope(|s| {
            s.spawn(read)
                .join()
                .unwrap_or_else(|_| Err(format!("{}: the store reader panicked", self.name.display())))
        })
    }

    pub(crate) fn box_range(&self, level: usize, origin: [u64; 3], size: [u64; 3]) -> Option<(f64, f64)> {
        self.source.box_range(level, origin, size)
    }

    pub(crate) fn range_counts(&self) -> RangeCounts {
        self.source.range_counts()
    }

    pub(crate) fn save_ranges(&self) {
        self.source.save_ranges()
    }

    pub(crate) fn source(&self) -> &dyn BrickSource {
        self.source.as_ref()
    }

    pub(crate) fn read_bytes(&self) -> u64 {
        self.read.load(Ordering::Relaxed)
    }
}
