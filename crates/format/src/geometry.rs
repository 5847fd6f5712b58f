use crate::FormatError;

/// Brick edges the format accepts (voxels per axis, shared border included).
pub const BRICK_SIZES: [u64; 5] = [16, 32, 64, 128, 256];

/// Levels are capped so that `1 << level` always fits; 2^40 voxels per axis is far beyond any dataset.
pub const MAX_LEVELS: usize = 40;

/// One level of the pyramid: its voxel grid and its brick grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LevelGeometry {
    /// Voxels per axis at this level. Level-l voxel j sits at index-space position j * 2^l.
    pub dims: [u64; 3],
    /// Bricks per axis at this level.
    pub bricks: [u64; 3],
    /// Index of this level's first node in the level-major octree array.
    pub first_node: u64,
}

impl LevelGeometry {
    /// Number of bricks (and octree nodes) at this level.
    pub fn brick_count(&self) -> u64 {
        self.bricks[0] * self.bricks[1] * self.bricks[2]
    }
}

/// The pyramid implied by the level-0 dimensions and the brick edge B.
///
/// A brick holds B^3 voxels covering (B-1)^3 cells: brick i along an axis covers voxels
/// i(B-1) ..= i(B-1)+B-1, sharing its last layer with brick i+1. Level l+1 has
/// `ceil((n_l - 1) / 2) + 1` voxels per axis, so that one level-(l+1) brick covers the space of
/// 2x2x2 level-l bricks; the top level is a single brick.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Geometry {
    brick: u64,
    levels: Vec<LevelGeometry>,
    node_count: u64,
}

fn bricks_for(n: u64, cells_per_brick: u64) -> u64 {
    (n - 1).div_ceil(cells_per_brick).max(1)
}

impl Geometry {
    pub fn new(dims: [u64; 3], brick: u64) -> Result<Geometry, FormatError> {
        if !BRICK_SIZES.contains(&brick) {
            return Err(FormatError::BadBrickSize(brick));
        }
        if dims.contains(&0)
            || dims[0]
                .checked_mul(dims[1])
                .and_then(|p| p.checked_mul(dims[2]))
                .is_none()
        {
            return Err(FormatError::BadDims(dims));
        }
        let cells = brick - 1;
        let mut levels = Vec::new();
        let mut d = dims;
        let mut first_node: u64 = 0;
        loop {
            let bricks = d.map(|n| bricks_for(n, cells));
            let level = LevelGeometry {
                dims: d,
                bricks,
                first_node,
            };
            first_node = first_node
                .checked_add(level.brick_count())
                .ok_or(FormatError::Overflow("node count"))?;
            levels.push(level);
            if bricks == [1, 1, 1] {
                break;
            }
            if levels.len() >= MAX_LEVELS {
                return Err(FormatError::BadDims(dims));
            }
            d = d.map(|n| (n - 1).div_ceil(2) + 1);
        }
        Ok(Geometry {
            brick,
            levels,
            node_count: first_node,
        })
    }

    /// Brick edge B in voxels.
    pub fn brick(&self) -> u64 {
        self.brick
    }
    /// Voxels per brick, B^3.
    pub fn brick_voxels(&self) -> u64 {
        self.brick * self.brick * self.brick
    }
    /// Number of levels; level 0 is the finest, `level_count() - 1` the single top brick.
    pub fn level_count(&self) -> usize {
        self.levels.len()
    }
    pub fn level(&self, l: usize) -> &LevelGeometry {
        &self.levels[l]
    }
    pub fn levels(&self) -> &[LevelGeometry] {
        &self.levels
    }
    /// Total nodes in the octree (one per brick of every level).
    pub fn node_count(&self) -> u64 {
        self.node_count
    }
    /// Level-0 dimensions.
    pub fn dims(&self) -> [u64; 3] {
        self.levels[0].dims
    }

    /// Index of the node of brick `b` at level `l` in the level-major array (O(1)).
    #[inline]
    pub fn node_index(&self, l: usize, b: [u64; 3]) -> u64 {
        let g = &self.levels[l];
        g.first_node + b[0] + g.bricks[0] * (b[1] + g.bricks[1] * b[2])
    }

    /// Inverse of [`Geometry::node_index`].
    pub fn node_position(&self, index: u64) -> Option<(usize, [u64; 3])> {
        let l = self.levels.iter().rposition(|g| g.first_node <= index)?;
        let g = &self.levels[l];
        let mut r = index - g.first_node;
        if r >= g.brick_count() {
            return None;
        }
        let x = r % g.bricks[0];
        r /= g.bricks[0];
        Some((l, [x, r % g.bricks[1], r / g.bricks[1]]))
    }

    /// First voxel (at level `l`) covered by brick `b`.
    #[inline]
    pub fn brick_origin(&self, b: [u64; 3]) -> [u64; 3] {
        b.map(|i| i * (self.brick - 1))
    }

    /// The bricks of level `l` along axis `a` that own the voxels `lo ..= hi` (inside the
    /// level). Brick `i` owns voxels `i(B-1) ..= i(B-1)+B-2`, the last brick through the level's
    /// end, so the owned parts partition the axis: reading a box brick by brick through
    /// [`Geometry::owned_part`] writes each voxel once.
    pub fn owning_bricks(&self, l: usize, a: usize, lo: u64, hi: u64) -> std::ops::RangeInclusive<u64> {
        let (c, last) = (self.brick - 1, self.levels[l].bricks[a] - 1);
        (lo / c).min(last)..=(hi / c).min(last)
    }

    /// The part of `lo ..= hi` that brick `i` of level `l` owns along axis `a` (see
    /// [`Geometry::owning_bricks`]).
    pub fn owned_part(&self, l: usize, a: usize, i: u64, lo: u64, hi: u64) -> (u64, u64) {
        let (c, lg) = (self.brick - 1, &self.levels[l]);
        let start = i * c;
        let end = if i + 1 == lg.bricks[a] {
            lg.dims[a] - 1
        } else {
            start + c - 1
        };
        (start.max(lo), end.min(hi))
    }

    /// Valid voxels of brick `b` at level `l` per axis, `min(n - origin, B)`: what the brick
    /// stores (B on every axis for a full brick, fewer for an edge brick).
    pub fn brick_valid(&self, l: usize, b: [u64; 3]) -> [u64; 3] {
        let o = self.brick_origin(b);
        let d = self.levels[l].dims;
        [0, 1, 2].map(|a| (d[a] - o[a]).min(self.brick))
    }

    /// Voxels brick `b` of level `l` stores: the product of [`Geometry::brick_valid`].
    pub fn brick_stored_voxels(&self, l: usize, b: [u64; 3]) -> u64 {
        self.brick_valid(l, b).iter().product()
    }

    /// The existing children of brick `b` at level `l` (bricks at level `l - 1`).
    pub fn children(&self, l: usize, b: [u64; 3]) -> impl Iterator<Item = [u64; 3]> + '_ {
        (0..8u8).filter_map(move |c| self.child(l, b, c))
    }

    /// Child `c` (octant bits: x in bit 0, y in bit 1, z in bit 2) of brick `b` at level `l`, if
    /// it exists (`None` at level 0 and past the far edges).
    #[inline]
    pub fn child(&self, l: usize, b: [u64; 3], c: u8) -> Option<[u64; 3]> {
        let fine = self.levels[l.checked_sub(1)?].bricks;
        let c = c as u64;
        let child = [2 * b[0] + (c & 1), 2 * b[1] + ((c >> 1) & 1), 2 * b[2] + ((c >> 2) & 1)];
        (child[0] < fine[0] && child[1] < fine[1] && child[2] < fine[2]).then_some(child)
    }

    /// Level-0 index-space box covered by brick `b` of level `l`: `[lo, hi]` per axis, clamped
    /// to the volume (`hi` inclusive).
    pub fn brick_box(&self, l: usize, b: [u64; 3]) -> ([u64; 3], [u64; 3]) {
        let s = 1u64 << l;
        let d = self.levels[0].dims;
        let lo = self.brick_origin(b).map(|o| o * s);
        let hi = [0, 1, 2].map(|a| (lo[a] + (self.brick - 1) * s).min(d[a] - 1));
        (lo, hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The owned parts partition every axis of every level: each voxel is owned by exactly one
    /// brick, which holds it, and a box's owning bricks are exactly those owning one of its voxels.
    #[test]
    fn owned_parts_partition_each_axis() {
        for (dims, brick) in [([100u64, 33, 16], 16u64), ([17, 1, 2], 16), ([300, 64, 65], 32)] {
            let g = Geometry::new(dims, brick).unwrap();
            for l in 0..g.level_count() {
                let lg = *g.level(l);
                for a in 0..3 {
                    for v in 0..lg.dims[a] {
                        let owners: Vec<u64> = (0..lg.bricks[a])
                            .filter(|&i| {
                                let (lo, hi) = g.owned_part(l, a, i, v, v);
                                lo <= hi
                            })
                            .collect();
                        assert_eq!(owners.len(), 1, "{dims:?} level {l} axis {a} voxel {v}");
                        let i = owners[0];
                        assert!(v >= i * (brick - 1) && v < i * (brick - 1) + brick);
                        assert_eq!(g.owning_bricks(l, a, v, v), i..=i);
                    }
                    let hi = lg.dims[a] - 1;
                    assert_eq!(g.owning_bricks(l, a, 0, hi), 0..=lg.bricks[a] - 1);
                }
            }
        }
    }

    #[test]
    fn small_volume_is_one_brick() {
        let g = Geometry::new([64, 64, 64], 64).unwrap();
        assert_eq!(g.level_count(), 1);
        assert_eq!(g.node_count(), 1);
        let g = Geometry::new([65, 64, 64], 64).unwrap();
        assert_eq!(g.level_count(), 2);
        assert_eq!(g.level(0).bricks, [2, 1, 1]);
        assert_eq!(g.level(1).dims, [33, 33, 33]);
    }

    #[test]
    fn rejects_bad_input() {
        assert!(Geometry::new([0, 5, 5], 64).is_err());
        assert!(Geometry::new([5, 5, 5], 48).is_err());
        assert!(Geometry::new([u64::MAX, 2, 2], 64).is_err());
    }

    proptest! {
        #[test]
        fn parents_cover_children(w in 1u64..3000, h in 1u64..3000, d in 1u64..3000, bi in 0usize..5) {
            let g = Geometry::new([w, h, d], BRICK_SIZES[bi]).unwrap();
            for l in 1..g.level_count() {
                let fine = g.level(l - 1);
                let coarse = g.level(l);
                for a in 0..3 {
                    prop_assert_eq!(fine.bricks[a].div_ceil(2), coarse.bricks[a]);
                    // The last coarse voxel reaches at least the last fine voxel's position.
                    prop_assert!(2 * (coarse.dims[a] - 1) >= fine.dims[a] - 1);
                }
            }
            prop_assert_eq!(g.level(g.level_count() - 1).bricks, [1, 1, 1]);
            // node_index and node_position are inverse.
            for i in [0, g.node_count() / 2, g.node_count() - 1] {
                let (l, b) = g.node_position(i).unwrap();
                prop_assert_eq!(g.node_index(l, b), i);
            }
            prop_assert!(g.node_position(g.node_count()).is_none());
        }
    }
}
