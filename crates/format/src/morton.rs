use crate::Layout;

/// Spread the low 10 bits of `v` so that bit i lands at bit 3i.
#[inline]
fn spread(v: u32) -> u32 {
    let mut x = v & 0x3ff;
    x = (x | (x << 16)) & 0x030000ff;
    x = (x | (x << 8)) & 0x0300f00f;
    x = (x | (x << 4)) & 0x030c30c3;
    x = (x | (x << 2)) & 0x09249249;
    x
}

#[inline]
fn compact(v: u32) -> u32 {
    let mut x = v & 0x09249249;
    x = (x | (x >> 2)) & 0x030c30c3;
    x = (x | (x >> 4)) & 0x0300f00f;
    x = (x | (x >> 8)) & 0x030000ff;
    x = (x | (x >> 16)) & 0x3ff;
    x
}

/// Morton (Z-order) index of a voxel inside a brick: bit i of x goes to bit 3i, of y to 3i+1,
/// of z to 3i+2. Coordinates must be below 1024.
#[inline]
pub fn morton_encode(x: u32, y: u32, z: u32) -> u32 {
    spread(x) | (spread(y) << 1) | (spread(z) << 2)
}

/// Inverse of [`morton_encode`].
#[inline]
pub fn morton_decode(m: u32) -> [u32; 3] {
    [compact(m), compact(m >> 1), compact(m >> 2)]
}

/// Maps a voxel's coordinates inside a brick to its position in the brick's voxel array, for
/// either layout, with one table lookup per axis: `index = x[u] + y[v] + z[w]`.
///
/// A full brick (B voxels on every axis) is laid out in the dataset's layout. An edge brick,
/// whose valid extent `e = min(n - origin, B)` is below B on some axis, stores only its
/// `e.x * e.y * e.z` valid voxels, row-major over that extent (`u + e.x * (v + e.y * w)`) in
/// either layout. Its tables still have B entries: entries past the extent repeat the last
/// valid one (`x[u] = x[min(u, e.x - 1)]`), so a read past the last valid voxel returns it, as
/// the replicated padding of format version 1 did.
///
/// Invariant (every constructor keeps it, the fields are private): each table has `edge`
/// entries and every sum `x[u] + y[v] + z[w]` is below [`BrickIndexer::voxels`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BrickIndexer {
    layout: Layout,
    edge: u32,
    extent: [u32; 3],
    x: Vec<u32>,
    y: Vec<u32>,
    z: Vec<u32>,
}

/// The edges whose tables keep the [`BrickIndexer`] invariant (see [`BrickIndexer::new`]).
fn check_edge(brick: u32, layout: Layout) {
    assert!((2..=1024).contains(&brick), "brick edge {brick} outside 2..=1024");
    assert!(
        layout == Layout::Linear || brick.is_power_of_two(),
        "a Morton brick edge must be a power of two, not {brick}"
    );
}

impl BrickIndexer {
    /// The indexer of a full brick of edge `brick` in `layout`.
    ///
    /// # Panics
    /// When `brick` is outside `2..=1024`, or not a power of two in [`Layout::Morton`]: the
    /// Morton code of a non-power-of-two edge passes `brick^3`, so the invariant would break
    /// and samplers trusting it would read past the brick. ([`crate::Geometry::new`] admits
    /// only powers of two from 16 to 256.)
    pub fn new(brick: u32, layout: Layout) -> BrickIndexer {
        check_edge(brick, layout);
        let r = 0..brick;
        let (x, y, z) = match layout {
            Layout::Morton => (
                r.clone().map(|i| morton_encode(i, 0, 0)).collect(),
                r.clone().map(|i| morton_encode(0, i, 0)).collect(),
                r.map(|i| morton_encode(0, 0, i)).collect(),
            ),
            Layout::Linear => (
                r.clone().collect(),
                r.clone().map(|i| i * brick).collect(),
                r.map(|i| i * brick * brick).collect(),
            ),
        };
        BrickIndexer {
            layout,
            edge: brick,
            extent: [brick; 3],
            x,
            y,
            z,
        }
    }

    /// The indexer of a brick with `extent` valid voxels per axis (each in `1..=brick`): the
    /// full brick's when the extent is B on every axis, else row-major over the extent.
    ///
    /// # Panics
    /// As [`BrickIndexer::new`], and when an extent is outside `1..=brick`.
    pub fn with_extent(brick: u32, layout: Layout, extent: [u32; 3]) -> BrickIndexer {
        check_edge(brick, layout);
        assert!(
            extent.iter().all(|&e| (1..=brick).contains(&e)),
            "brick extent {extent:?} outside 1..={brick}"
        );
        if extent == [brick; 3] {
            return BrickIndexer::new(brick, layout);
        }
        let [ex, ey, ez] = extent;
        let table = |e: u32, stride: u32| (0..brick).map(|i| i.min(e - 1) * stride).collect();
        BrickIndexer {
            layout,
            edge: brick,
            extent,
            x: table(ex, 1),
            y: table(ey, ex),
            z: table(ez, ex * ey),
        }
    }

    /// The dataset's layout (the layout of its full bricks).
    pub fn layout(&self) -> Layout {
        self.layout
    }
    /// Brick edge B: the length of each table.
    pub fn edge(&self) -> u32 {
        self.edge
    }
    /// Valid voxels per axis.
    pub fn extent(&self) -> [u32; 3] {
        self.extent
    }
    /// True for a full brick (B valid voxels on every axis, stored in the dataset's layout).
    pub fn is_full(&self) -> bool {
        self.extent == [self.edge; 3]
    }
    /// Voxels the brick stores: `extent.x * extent.y * extent.z`.
    pub fn voxels(&self) -> usize {
        self.extent.iter().map(|&e| e as usize).product()
    }
    /// The x table (B entries).
    #[inline(always)]
    pub fn x(&self) -> &[u32] {
        &self.x
    }
    /// The y table (B entries).
    #[inline(always)]
    pub fn y(&self) -> &[u32] {
        &self.y
    }
    /// The z table (B entries).
    #[inline(always)]
    pub fn z(&self) -> &[u32] {
        &self.z
    }

    /// Position of voxel (u, v, w) in the brick's array.
    #[inline(always)]
    pub fn index(&self, u: usize, v: usize, w: usize) -> usize {
        (self.x[u] + self.y[v] + self.z[w]) as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn first_cells() {
        assert_eq!(morton_encode(1, 0, 0), 1);
        assert_eq!(morton_encode(0, 1, 0), 2);
        assert_eq!(morton_encode(0, 0, 1), 4);
        assert_eq!(morton_encode(2, 0, 0), 8);
        assert_eq!(morton_encode(255, 255, 255), (1 << 24) - 1);
    }

    proptest! {
        #[test]
        fn round_trip(x in 0u32..1024, y in 0u32..1024, z in 0u32..1024) {
            prop_assert_eq!(morton_decode(morton_encode(x, y, z)), [x, y, z]);
        }
    }

    #[test]
    fn indexer_is_a_permutation() {
        for layout in [Layout::Morton, Layout::Linear] {
            let b = 16usize;
            let ix = BrickIndexer::new(b as u32, layout);
            let mut seen = vec![false; b * b * b];
            for w in 0..b {
                for v in 0..b {
                    for u in 0..b {
                        let i = ix.index(u, v, w);
                        assert!(!seen[i]);
                        seen[i] = true;
                    }
                }
            }
        }
    }

    /// Issue 19: a Morton edge that is not a power of two would give table sums past the
    /// brick; the constructors refuse it, and every edge they accept keeps the invariant.
    #[test]
    fn indexers_refuse_edges_that_break_the_invariant() {
        for (brick, layout) in [
            (24, Layout::Morton),
            (1, Layout::Linear),
            (0, Layout::Morton),
            (2048, Layout::Linear),
        ] {
            let r = std::panic::catch_unwind(|| BrickIndexer::new(brick, layout));
            assert!(r.is_err(), "edge {brick} {layout:?} accepted");
            let r = std::panic::catch_unwind(|| BrickIndexer::with_extent(brick, layout, [1, 1, 1]));
            assert!(r.is_err(), "edge {brick} {layout:?} accepted with an extent");
        }
        for layout in [Layout::Morton, Layout::Linear] {
            for brick in [2u32, 4, 16, 64, 256] {
                let ix = BrickIndexer::new(brick, layout);
                let max = |t: &[u32]| *t.iter().max().unwrap() as usize;
                assert_eq!(ix.x().len(), brick as usize);
                assert!(max(ix.x()) + max(ix.y()) + max(ix.z()) < ix.voxels());
            }
        }
        // Row-major bricks need no power of two.
        let ix = BrickIndexer::new(24, Layout::Linear);
        assert_eq!(ix.index(23, 23, 23), 24 * 24 * 24 - 1);
    }

    proptest! {
        /// The valid voxels of an edge brick fill its array exactly once; reads past the extent
        /// return the last valid voxel.
        #[test]
        fn edge_indexer_is_compact(ex in 1u32..=16, ey in 1u32..=16, ez in 1u32..=16, linear in any::<bool>()) {
            let layout = if linear { Layout::Linear } else { Layout::Morton };
            let ix = BrickIndexer::with_extent(16, layout, [ex, ey, ez]);
            prop_assert_eq!(ix.voxels(), (ex * ey * ez) as usize);
            let mut seen = vec![false; ix.voxels()];
            for w in 0..16usize {
                for v in 0..16usize {
                    for u in 0..16usize {
                        let i = ix.index(u, v, w);
                        prop_assert!(i < ix.voxels());
                        let inside = u < ex as usize && v < ey as usize && w < ez as usize;
                        if inside {
                            prop_assert!(!seen[i]);
                            seen[i] = true;
                        } else {
                            let c = |a: usize, e: u32| a.min(e as usize - 1);
                            prop_assert_eq!(i, ix.index(c(u, ex), c(v, ey), c(w, ez)));
                        }
                    }
                }
            }
            prop_assert!(seen.iter().all(|&s| s));
        }
    }
}
