//! Decoded chunks of an image read in place, shared by all its store levels under one byte cap
//! that follows the frame's brick budget (docs/in-place.md, "What it costs").
//!
//! Neighbouring bricks share chunks (a 64^3 brick over 64^3 chunks overlaps 8 of them), so a
//! chunk decoded for one brick is kept for the next. The least recently used chunks go first
//! when the cap is reached or lowered. Two bricks filled at the same moment may both decode a
//! chunk neither finds here; the second copy replaces the first.

use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// A chunk: the store level's index among the image's readers, and its position in the spatial
/// chunk grid.
pub type ChunkKey = (u32, [u64; 3]);

/// The cap before any frame sets one (the volume's open, the viewer's histogram).
pub const DEFAULT_CAP: u64 = 256 << 20;

/// The shared cache. Values are the chunk's voxels inside the array, in the volume's type.
pub struct DecodedChunks {
    lru: Mutex<Lru>,
    cap: AtomicU64,
    hits: AtomicU64,
    misses: AtomicU64,
}

#[derive(Default)]
struct Lru {
    map: HashMap<ChunkKey, (Arc<Vec<u8>>, u64)>,
    /// Last use -> key, oldest first.
    by_use: BTreeMap<u64, ChunkKey>,
    bytes: u64,
    clock: u64,
}

impl Lru {
    fn touch(&mut self, key: ChunkKey) -> Option<Arc<Vec<u8>>> {
        self.clock += 1;
        let now = self.clock;
        let (v, used) = self.map.get_mut(&key)?;
        self.by_use.remove(used);
        *used = now;
        self.by_use.insert(now, key);
        Some(v.clone())
    }

    fn remove(&mut self, key: &ChunkKey) {
        if let Some((v, used)) = self.map.remove(key) {
            self.by_use.remove(&used);
            self.bytes -= v.len() as u64;
        }
    }

    fn shrink_to(&mut self, cap: u64) {
        while self.bytes > cap {
            let Some((_, key)) = self.by_use.pop_first() else { break };
            if let Some((v, _)) = self.map.remove(&key) {
                self.bytes -= v.len() as u64;
            }
        }
    }
}

/// What the cache holds and did, for `render --stats`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecodedStats {
    pub held_bytes: u64,
    pub cap_bytes: u64,
    /// Chunks found here.
    pub hits: u64,
    /// Chunks decoded (not found here).
    pub misses: u64,
}

impl DecodedChunks {
    pub fn new(cap: u64) -> Arc<DecodedChunks> {
        Arc::new(DecodedChunks {
            lru: Mutex::new(Lru::default()),
            cap: AtomicU64::new(cap),
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Lru> {
        // A panic while holding the lock leaves a consistent map (every update is one step).
        self.lru.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Set the cap, dropping the least recently used chunks past it.
    pub fn set_cap(&self, bytes: u64) {
        self.cap.store(bytes, Ordering::Relaxed);
        self.lock().shrink_to(bytes);
    }

    pub fn get(&self, key: ChunkKey) -> Option<Arc<Vec<u8>>> {
        let v = self.lock().touch(key);
        let n = if v.is_some() { &self.hits } else { &self.misses };
        n.fetch_add(1, Ordering::Relaxed);
        v
    }

    /// Keep `v` as `key`'s voxels (a chunk larger than the cap is not kept).
    pub fn insert(&self, key: ChunkKey, v: Arc<Vec<u8>>) {
        let cap = self.cap.load(Ordering::Relaxed);
        if v.len() as u64 > cap {
            return;
        }
        let mut lru = self.lock();
        lru.remove(&key);
        lru.clock += 1;
        let now = lru.clock;
        lru.bytes += v.len() as u64;
        lru.map.insert(key, (v, now));
        lru.by_use.insert(now, key);
        lru.shrink_to(cap);
    }

    pub fn stats(&self) -> DecodedStats {
        DecodedStats {
            held_bytes: self.lock().bytes,
            cap_bytes: self.cap.load(Ordering::Relaxed),
            hits: self.hits.load(Ordering::Relaxed),
            misses: self.misses.load(Ordering::Relaxed),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_least_recently_used_go_first_and_the_cap_holds() {
        let c = DecodedChunks::new(300);
        let v = |n: usize| Arc::new(vec![0u8; n]);
        c.insert((0, [0; 3]), v(100));
        c.insert((0, [1, 0, 0]), v(100));
        c.insert((1, [0; 3]), v(100));
        assert!(c.get((0, [0; 3])).is_some()); // now the most recent
        c.insert((1, [1, 0, 0]), v(100)); // drops (0, [1, 0, 0])
        assert!(c.get((0, [1, 0, 0])).is_none());
        assert!(c.get((0, [0; 3])).is_some());
        assert_eq!(c.stats().held_bytes, 300);
        c.set_cap(150); // keeps only the most recent, (0, [0; 3])
        assert_eq!(c.stats().held_bytes, 100);
        assert!(c.get((0, [0; 3])).is_some());
        assert!(c.get((1, [1, 0, 0])).is_none());
        c.insert((2, [0; 3]), v(200)); // larger than the cap: not kept
        assert!(c.get((2, [0; 3])).is_none());
        c.insert((0, [0; 3]), v(120)); // replacing counts the new size only
        let s = c.stats();
        assert_eq!((s.held_bytes, s.cap_bytes, s.hits, s.misses), (120, 150, 3, 3));
    }
}
