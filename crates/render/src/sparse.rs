//! Per-frame node structures whose memory follows the nodes a frame visits, not the octree.
//!
//! A frame records which nodes it touched, which the budget refined, and how much demand each
//! node had. One bit or counter per octree node, allocated and cleared every frame, would cost
//! time and memory in the whole octree's size (hundreds of MB per frame at 20 TB). Here the
//! index space is cut into pages of [`PAGE`] nodes that are allocated on first insert; a frame
//! pays one empty slot (16 bytes) per page of the octree and a page (512 bytes of bits, 32 KiB
//! of counters) per region it visits. Pages of neighbouring nodes of one level are neighbours,
//! so the nodes a view visits fill few pages.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

/// Nodes per page (a power of two).
pub const PAGE: usize = 4096;
const WORDS: usize = PAGE / 64;

/// A set of node indices that many threads insert into: one bit per node, in pages allocated
/// on first insert.
pub(crate) struct NodeSet {
    pages: Vec<OnceLock<Box<[AtomicU64; WORDS]>>>,
}

impl NodeSet {
    /// A set for node indices below `n`.
    pub fn new(n: usize) -> NodeSet {
        NodeSet {
            pages: (0..n.div_ceil(PAGE)).map(|_| OnceLock::new()).collect(),
        }
    }

    /// Insert; true when it was not there before.
    #[inline]
    pub fn insert(&self, i: usize) -> bool {
        let page = self.pages[i / PAGE].get_or_init(|| Box::new(std::array::from_fn(|_| AtomicU64::new(0))));
        let (w, b) = ((i % PAGE) / 64, 1u64 << (i % 64));
        if page[w].load(Ordering::Relaxed) & b != 0 {
            return false;
        }
        page[w].fetch_or(b, Ordering::Relaxed) & b == 0
    }

    #[inline]
    pub fn contains(&self, i: usize) -> bool {
        match self.pages[i / PAGE].get() {
            Some(page) => page[(i % PAGE) / 64].load(Ordering::Relaxed) & (1u64 << (i % 64)) != 0,
            None => false,
        }
    }

    /// The members in increasing order (only allocated pages are read).
    pub fn iter(&self) -> impl Iterator<Item = usize> + '_ {
        self.pages
            .iter()
            .enumerate()
            .filter_map(|(p, s)| s.get().map(|w| (p, w)))
            .flat_map(|(p, words)| {
                words.iter().enumerate().flat_map(move |(w, a)| {
                    let v = a.load(Ordering::Relaxed);
                    (0..64)
                        .filter(move |b| v & (1 << b) != 0)
                        .map(move |b| p * PAGE + w * 64 + b)
                })
            })
    }

    /// Bytes this set holds now.
    pub fn allocated_bytes(&self) -> u64 {
        let slots = self.pages.len() * std::mem::size_of::<OnceLock<Box<[AtomicU64; WORDS]>>>();
        let pages = self.pages.iter().filter(|s| s.get().is_some()).count() * WORDS * 8;
        (slots + pages) as u64
    }
}

/// One counter per node that many threads add to, in pages allocated on first add.
pub(crate) struct NodeCounters {
    pages: Vec<OnceLock<Box<[AtomicU64; PAGE]>>>,
}

impl NodeCounters {
    /// Counters for node indices below `n`, all 0.
    pub fn new(n: usize) -> NodeCounters {
        NodeCounters {
            pages: (0..n.div_ceil(PAGE)).map(|_| OnceLock::new()).collect(),
        }
    }

    #[inline]
    pub fn add(&self, i: usize, v: u64) {
        let page = self.pages[i / PAGE].get_or_init(|| Box::new(std::array::from_fn(|_| AtomicU64::new(0))));
        page[i % PAGE].fetch_add(v, Ordering::Relaxed);
    }

    /// Every nonzero counter as (node, value), in increasing node order, each reset to 0.
    pub fn drain(&self) -> Vec<(usize, u64)> {
        let mut out = Vec::new();
        for (p, slot) in self.pages.iter().enumerate() {
            let Some(page) = slot.get() else { continue };
            for (k, c) in page.iter().enumerate() {
                if c.load(Ordering::Relaxed) != 0 {
                    out.push((p * PAGE + k, c.swap(0, Ordering::Relaxed)));
                }
            }
        }
        out
    }

    /// Bytes these counters hold now.
    pub fn allocated_bytes(&self) -> u64 {
        let slots = self.pages.len() * std::mem::size_of::<OnceLock<Box<[AtomicU64; PAGE]>>>();
        let pages = self.pages.iter().filter(|s| s.get().is_some()).count() * PAGE * 8;
        (slots + pages) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sets_allocate_only_the_pages_they_use() {
        let s = NodeSet::new(100 * PAGE);
        let empty = s.allocated_bytes();
        assert!(s.insert(5) && !s.insert(5));
        assert!(s.insert(7 * PAGE + 3));
        assert!(s.contains(5) && s.contains(7 * PAGE + 3) && !s.contains(6) && !s.contains(50 * PAGE));
        assert_eq!(s.iter().collect::<Vec<_>>(), vec![5, 7 * PAGE + 3]);
        assert_eq!(s.allocated_bytes(), empty + 2 * (PAGE / 8) as u64);
    }

    #[test]
    fn counters_drain_in_order_and_reset() {
        let c = NodeCounters::new(10 * PAGE);
        c.add(3 * PAGE + 1, 4);
        c.add(2, 1);
        c.add(2, 2);
        assert_eq!(c.drain(), vec![(2, 3), (3 * PAGE + 1, 4)]);
        assert!(c.drain().is_empty());
        assert_eq!(c.pages.iter().filter(|p| p.get().is_some()).count(), 2);
    }
}
