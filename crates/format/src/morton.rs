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
#[derive(Debug, Clone)]
pub struct BrickIndexer {
    /// The layout the tables encode.
    pub layout: Layout,
    /// Brick edge B.
    pub edge: u32,
    pub x: Vec<u32>,
    pub y: Vec<u32>,
    pub z: Vec<u32>,
}

impl BrickIndexer {
    pub fn new(brick: u32, layout: Layout) -> BrickIndexer {
        let r = 0..brick;
        match layout {
            Layout::Morton => BrickIndexer {
                layout,
                edge: brick,
                x: r.clone().map(|i| morton_encode(i, 0, 0)).collect(),
                y: r.clone().map(|i| morton_encode(0, i, 0)).collect(),
                z: r.map(|i| morton_encode(0, 0, i)).collect(),
            },
            Layout::Linear => BrickIndexer {
                layout,
                edge: brick,
                x: r.clone().collect(),
                y: r.clone().map(|i| i * brick).collect(),
                z: r.map(|i| i * brick * brick).collect(),
            },
        }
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
}
