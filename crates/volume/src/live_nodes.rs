//! The octree of a volume read in place ([`TreeVolume::from_source`](crate::TreeVolume::from_source)),
//! whose value ranges improve as the source learns its chunks' ranges (docs/in-place.md).
//!
//! Rays read nodes through `&Node` while a frame runs, so a node is never changed in place:
//! [`LiveNodes::refresh`] builds a new snapshot of the whole octree with the newly known ranges
//! and publishes it with one atomic store. Earlier snapshots stay alive (a ray of a running
//! frame may hold a reference into one) until the volume is dropped, so their memory is bounded
//! by [`MAX_RETAINED_BYTES`]: past it, ranges learned later still reach the range cache (the
//! next session) but not this one's octree.

use crate::brick_source::SourceStore;
use std::sync::atomic::{AtomicPtr, Ordering};
use std::sync::Mutex;
use std::time::Instant;
use voxcast_format::{Geometry, Node};

/// Memory all snapshots of one octree may take together (at least two are always allowed:
/// the synthesized one and one with the ranges known at open).
pub const MAX_RETAINED_BYTES: usize = 256 << 20;

/// A value range `(min, max)`; `None` while unknown.
type Range = Option<(f64, f64)>;

pub(crate) struct LiveNodes {
    /// The newest snapshot's first node; `len` nodes, owned by `state.snapshots`.
    current: AtomicPtr<Node>,
    len: usize,
    state: Mutex<State>,
}

struct State {
    /// Every snapshot published, oldest first; never freed or changed before drop.
    snapshots: Vec<Box<[Node]>>,
    /// Per node, its own brick's range, once known.
    brick: Vec<Range>,
    /// Per node, whether its subtree range (in the newest snapshot) is known.
    known: Vec<bool>,
    /// The source's count of known chunk ranges at the last refresh.
    seen: u64,
    /// No refresh before this: a refresh walks every node not yet known, so on a large octree
    /// it waits ten times its own duration (at most a tenth of the time goes to refreshing).
    not_before: Option<Instant>,
}

impl LiveNodes {
    pub(crate) fn new(nodes: Vec<Node>) -> LiveNodes {
        let mut first = nodes.into_boxed_slice();
        let len = first.len();
        let current = AtomicPtr::new(first.as_mut_ptr());
        LiveNodes {
            current,
            len,
            state: Mutex::new(State {
                snapshots: vec![first],
                brick: vec![None; len],
                known: vec![false; len],
                seen: 0,
                not_before: None,
            }),
        }
    }

    /// Node `i` of the newest snapshot.
    #[inline]
    pub(crate) fn get(&self, i: usize) -> &Node {
        assert!(i < self.len, "node {i} out of range");
        let p = self.current.load(Ordering::Acquire);
        // SAFETY: `p` is the first element of a published snapshot of `len` nodes (`i < len` is
        // checked above); snapshots are owned by `state`, never freed, moved (a boxed slice's heap
        // block stays put when the Vec holding the box grows) or written after publication until
        // `self` is dropped, which the returned borrow of `self` outlives not.
        unsafe { &*p.add(i) }
    }

    /// The newest snapshot, whole.
    pub(crate) fn all(&self) -> &[Node] {
        let p = self.current.load(Ordering::Acquire);
        // SAFETY: as in `get`: a published snapshot of `len` nodes, alive and unchanged while
        // `self` is borrowed.
        unsafe { std::slice::from_raw_parts(p, self.len) }
    }

    /// Nodes whose subtree range is known.
    pub(crate) fn known_count(&self) -> usize {
        self.lock().known.iter().filter(|&&k| k).count()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Take the ranges `store` knows now: publish a snapshot where every node whose own brick
    /// and whole subtree are known has its measured range. Whether a new snapshot was published.
    pub(crate) fn refresh(&self, g: &Geometry, store: &SourceStore) -> bool {
        let counts = store.range_counts();
        let generation = counts.known_at_open + counts.learned;
        let mut st = self.lock();
        if generation == st.seen || st.not_before.is_some_and(|t| Instant::now() < t) {
            return false;
        }
        let start = Instant::now();
        let bytes = self.len * std::mem::size_of::<Node>();
        if st.snapshots.len() >= 2 && (st.snapshots.len() + 1) * bytes > MAX_RETAINED_BYTES {
            return false;
        }
        st.seen = generation;
        let published = self.rebuild(g, store, &mut st);
        st.not_before = Some(Instant::now() + start.elapsed() * 10);
        published
    }

    fn rebuild(&self, g: &Geometry, store: &SourceStore, st: &mut State) -> bool {
        let State { brick, known, .. } = st;
        // Own bricks, finest level first: a computed level is bounded by the finer bricks its
        // filter reads (a weighted mean, or the mode for labels, stays within its inputs).
        for (l, lg) in g.levels().iter().enumerate() {
            for i in 0..lg.brick_count() {
                let ni = (lg.first_node + i) as usize;
                if brick[ni].is_some() {
                    continue;
                }
                let b = [
                    i % lg.bricks[0],
                    i / lg.bricks[0] % lg.bricks[1],
                    i / lg.bricks[0] / lg.bricks[1],
                ];
                let (origin, size) = (g.brick_origin(b), g.brick_valid(l, b));
                brick[ni] = if store.has_level(l) {
                    store.box_range(l, origin, size)
                } else {
                    let (flo, fsize) = crate::convert::fine_box(origin, size, g.level(l - 1).dims);
                    let fhi = [0, 1, 2].map(|a| flo[a] + fsize[a] - 1);
                    let mut r = Some((f64::INFINITY, f64::NEG_INFINITY));
                    'fine: for z in g.owning_bricks(l - 1, 2, flo[2], fhi[2]) {
                        for y in g.owning_bricks(l - 1, 1, flo[1], fhi[1]) {
                            for x in g.owning_bricks(l - 1, 0, flo[0], fhi[0]) {
                                r = union(r, brick[g.node_index(l - 1, [x, y, z]) as usize]);
                                if r.is_none() {
                                    break 'fine;
                                }
                            }
                        }
                    }
                    r
                };
            }
        }
        // Subtrees, finest level first: known once the brick and every child are.
        let mut next: Option<Box<[Node]>> = None;
        for (l, lg) in g.levels().iter().enumerate() {
            for i in 0..lg.brick_count() {
                let ni = (lg.first_node + i) as usize;
                if known[ni] {
                    continue;
                }
                let b = [
                    i % lg.bricks[0],
                    i / lg.bricks[0] % lg.bricks[1],
                    i / lg.bricks[0] / lg.bricks[1],
                ];
                let mut r = brick[ni];
                for child in g.children(l, b) {
                    let ci = g.node_index(l - 1, child) as usize;
                    r = if known[ci] {
                        let c = next.as_ref().map_or_else(|| self.all()[ci], |n| n[ci]);
                        union(r, Some((c.range_min, c.range_max)))
                    } else {
                        None
                    };
                }
                if let (Some((lo, hi)), Some((blo, bhi))) = (r, brick[ni]) {
                    let nodes = next.get_or_insert_with(|| self.all().into());
                    let n = &mut nodes[ni];
                    (n.range_min, n.range_max, n.brick_min, n.brick_max) = (lo, hi, blo, bhi);
                    known[ni] = true;
                }
            }
        }
        let Some(mut nodes) = next else {
            return false;
        };
        let first = nodes.as_mut_ptr();
        st.snapshots.push(nodes);
        self.current.store(first, Ordering::Release);
        true
    }
}

/// The union of two ranges, unknown when either is.
fn union(a: Range, b: Range) -> Range {
    let ((a0, a1), (b0, b1)) = (a?, b?);
    Some((a0.min(b0), a1.max(b1)))
}
