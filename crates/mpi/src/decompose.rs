//! The split of a volume into one box per rank ([`Decomposition`]): a kd tree over the level-0
//! voxel grid, balanced by the work the view will do in each level-0 brick, cut on a brick
//! boundary where one balances well enough (so no brick is read by two ranks) and through a
//! layer of bricks where none does, and the boxes' visibility order for a camera.
//!
//! Boxes from a kd tree are convex and separated by axis planes, so one order is valid for every
//! ray of a frame: at each cut, the side with the eye (perspective) or the side the view
//! direction leaves (orthographic) comes first.

use voxcast_render::{value_range, Camera, Projection, RenderSettings, TransferFunction, WorldMap};
use voxcast_volume::TreeVolume;

/// The weight of a level-0 brick the view does not reach (constant, empty for the TF or
/// cropped away): small, so regions without work still split by size.
const IDLE_WEIGHT: f64 = 1e-3;

/// A kd tree node: a rank's box, or a cut with the part below and above it.
#[derive(Debug, Clone, PartialEq)]
enum Kd {
    Leaf(usize),
    Cut {
        axis: usize,
        /// The cut plane in level-0 index space (voxel units).
        plane: f64,
        below: Box<Kd>,
        above: Box<Kd>,
    },
}

/// One box per rank and the kd tree that cut them.
#[derive(Debug, Clone, PartialEq)]
pub struct Decomposition {
    /// Per rank, `Some([lo, hi])` in level-0 index space (voxel units, both ends included), or
    /// `None` when there were fewer cells than ranks.
    pub boxes: Vec<Option<[[f64; 3]; 2]>>,
    /// Per rank, the work weight of its box (see [`brick_weights`]).
    pub weights: Vec<f64>,
    tree: Kd,
}

/// Per level-0 brick (x fastest), the work a frame of `camera` does there, up to a common
/// factor: for a stored brick whose value range the TF does not make empty and that the crop box
/// keeps, its share of the frame's samples (`view_share`: its voxels, times the density of rays
/// at its distance, times the part of it the image sees), scaled so such bricks average 1;
/// `IDLE_WEIGHT` for every other brick (and for one the image does not see).
pub fn brick_weights(vol: &TreeVolume, camera: &Camera, tf: &TransferFunction, settings: &RenderSettings) -> Vec<f64> {
    let g = vol.geometry();
    let h = vol.header();
    let range = value_range(settings, tf, h.dtype, (h.value_min, h.value_max));
    let key = |v: f64| (v - range[0]) / (range[1] - range[0]);
    // The world the frame traces (`--world`), so a rotated volume's bricks are seen where they are.
    let map = WorldMap::new(h, settings);
    let to_world = |i| map.to_world(i);
    let aspect = settings.width as f64 / settings.height.max(1) as f64;
    let nb = g.level(0).bricks;
    let mut w = Vec::with_capacity((nb[0] * nb[1] * nb[2]) as usize);
    for z in 0..nb[2] {
        for y in 0..nb[1] {
            for x in 0..nb[0] {
                let b = [x, y, z];
                let node = vol.node(g.node_index(0, b) as usize);
                let (lo, hi) = g.brick_box(0, b);
                let cropped = settings
                    .clip
                    .crop
                    .is_some_and(|[clo, chi]| (0..3).any(|a| (hi[a] as f64) < clo[a] || (lo[a] as f64) > chi[a]));
                let empty = settings.skip_empty && tf.max_sigma(key(node.range_min), key(node.range_max)) == 0.0;
                let idle = node.is_constant() || empty || cropped;
                let box_ = [lo.map(|v| v as f64), hi.map(|v| v as f64)];
                w.push(if idle {
                    0.0
                } else {
                    view_share(camera, aspect, &to_world, box_)
                });
            }
        }
    }
    let (sum, busy) = w
        .iter()
        .filter(|&&v| v > 0.0)
        .fold((0.0, 0usize), |(s, n), &v| (s + v, n + 1));
    let mean = sum / busy.max(1) as f64;
    w.iter()
        .map(|&v| if v > 0.0 { v / mean } else { IDLE_WEIGHT })
        .collect()
}

/// The samples a frame takes in the level-0 box `[lo, hi]` (index space), up to a factor common
/// to every box of the frame: a ray takes `chord / step` samples in it, and the rays through it
/// are its cross-section over the area a pixel covers at its depth, so the samples are its
/// volume over that area (`depth^2` for perspective, constant for orthographic), times the part
/// of its projection's bounding rectangle inside the image. Early termination is not modelled.
/// A box with a corner behind the eye counts whole, at the depth of its nearest face.
pub(crate) fn view_share(
    camera: &Camera,
    aspect: f64,
    to_world: &impl Fn([f64; 3]) -> [f64; 3],
    [lo, hi]: [[f64; 3]; 2],
) -> f64 {
    let f = camera.frame();
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let t = (camera.fov_deg.to_radians() * 0.5).tan();
    let dist = dot([0, 1, 2].map(|a| camera.target[a] - camera.eye[a]), f.forward);
    let (mut u, mut v, mut depth) = (
        [f64::INFINITY, f64::NEG_INFINITY],
        [f64::INFINITY, f64::NEG_INFINITY],
        [f64::INFINITY, 0.0f64],
    );
    for corner in 0..8 {
        let c = [0, 1, 2].map(|a| if corner >> a & 1 == 0 { lo[a] } else { hi[a] });
        let p = to_world(c);
        let d = [0, 1, 2].map(|a| p[a] - camera.eye[a]);
        let (x, y, z) = (dot(d, f.right), dot(d, f.up), dot(d, f.forward));
        depth = [depth[0].min(z), depth[1].max(z)];
        // Image coordinates in [-1, 1] at this corner's depth (the target plane's, orthographic).
        let s = match camera.projection {
            Projection::Perspective => z,
            Projection::Orthographic => dist,
        };
        if s > 1e-12 {
            u = [u[0].min(x / (s * t * aspect)), u[1].max(x / (s * t * aspect))];
            v = [v[0].min(y / (s * t)), v[1].max(y / (s * t))];
        }
    }
    // A volume one voxel thin on an axis has bricks of no thickness there: all alike.
    let voxels: f64 = (0..3).map(|a| (hi[a] - lo[a]).max(1e-6)).product();
    let behind = depth[0] <= 1e-12 && camera.projection == Projection::Perspective;
    let seen = if behind {
        1.0
    } else {
        let part = |r: [f64; 2]| (r[1].min(1.0) - r[0].max(-1.0)).max(0.0) / (r[1] - r[0]).max(1e-12);
        part(u) * part(v)
    };
    match camera.projection {
        Projection::Perspective => {
            let mid = if behind {
                depth[1].max(1e-6) * 0.5
            } else {
                (depth[0] + depth[1]) * 0.5
            };
            voxels * seen / (mid * mid)
        }
        Projection::Orthographic => voxels * seen,
    }
}

impl Decomposition {
    /// Cut a grid of `bricks` level-0 bricks of `brick` voxels (neighbours share a voxel, so a
    /// brick spans `brick - 1` cells) in a volume of `dims` voxels into `ranks` boxes, with
    /// `weights` per brick (x fastest). Each cut halves the ranks (the lower half gets
    /// `ranks / 2`) at the voxel plane that best matches the weight to the ranks on each side: a
    /// brick boundary when one comes within [`BRICK_CUT_SLACK`] of the wanted share, otherwise
    /// a plane through a layer of bricks (a brick's weight spread evenly over its cells).
    pub fn new(dims: [u64; 3], brick: u64, bricks: [u64; 3], weights: &[f64], ranks: usize) -> Decomposition {
        assert_eq!(weights.len() as u64, bricks[0] * bricks[1] * bricks[2]);
        assert!(
            brick >= 2 && bricks.iter().all(|&b| b >= 1),
            "a grid of at least one brick of at least one cell (brick {brick}, bricks {bricks:?})"
        );
        let mut boxes = vec![None; ranks.max(1)];
        let mut box_weights = vec![0.0; ranks.max(1)];
        let cut = Cutter {
            dims,
            cells: brick - 1,
            bricks,
            weights,
        };
        let end = dims.map(|d| d.saturating_sub(1));
        let tree = cut.split([0; 3], end, 0, ranks.max(1), &mut boxes, &mut box_weights);
        Decomposition {
            boxes,
            weights: box_weights,
            tree,
        }
    }

    /// The ranks front to back for `camera` (an order valid for every ray of the frame);
    /// `to_index` maps world to level-0 index coordinates.
    pub fn visibility_order(&self, camera: &Camera, to_index: impl Fn([f64; 3]) -> [f64; 3]) -> Vec<usize> {
        let eye = to_index(camera.eye);
        let target = to_index(camera.target);
        let mut order = Vec::with_capacity(self.boxes.len());
        let below_first = |axis: usize, plane: f64| match camera.projection {
            Projection::Perspective => eye[axis] <= plane,
            Projection::Orthographic => target[axis] >= eye[axis],
        };
        fn walk(kd: &Kd, below_first: &dyn Fn(usize, f64) -> bool, order: &mut Vec<usize>) {
            match kd {
                Kd::Leaf(r) => order.push(*r),
                Kd::Cut {
                    axis,
                    plane,
                    below,
                    above,
                } => {
                    let (a, b) = if below_first(*axis, *plane) {
                        (below, above)
                    } else {
                        (above, below)
                    };
                    walk(a, below_first, order);
                    walk(b, below_first, order);
                }
            }
        }
        walk(&self.tree, &below_first, &mut order);
        order
    }
}

struct Cutter<'a> {
    dims: [u64; 3],
    cells: u64,
    bricks: [u64; 3],
    weights: &'a [f64],
}

/// How far (a share of the box's weight) a cut on a brick boundary may miss the wanted split
/// and still be taken over a better plane through bricks: a boundary keeps each level-0 brick
/// in one box, so no brick is read by two ranks.
pub const BRICK_CUT_SLACK: f64 = 0.01;

impl Cutter<'_> {
    /// The cells `[a, b]` (voxel planes) that brick layer `c` spans on `axis`.
    fn span(&self, axis: usize, c: u64) -> (u64, u64) {
        let end = self.dims[axis].saturating_sub(1);
        ((c * self.cells).min(end), ((c + 1) * self.cells).min(end))
    }

    /// The bricks on `axis` that the planes `[lo, hi]` overlap, each with the part of its cells
    /// inside (a volume one voxel thin on the axis: its one brick, whole).
    fn overlaps(&self, axis: usize, lo: u64, hi: u64) -> Vec<(u64, f64)> {
        if hi <= lo {
            return vec![(0, 1.0)];
        }
        let last = ((hi - 1) / self.cells).min(self.bricks[axis] - 1);
        (lo / self.cells..=last)
            .filter_map(|c| {
                let (a, b) = self.span(axis, c);
                let inside = hi.min(b).saturating_sub(lo.max(a));
                (inside > 0).then(|| (c, inside as f64 / (b - a) as f64))
            })
            .collect()
    }

    /// The weight inside the box of voxel planes `[lo, hi]`.
    fn weight(&self, lo: [u64; 3], hi: [u64; 3]) -> f64 {
        let [xs, ys, zs] = [0, 1, 2].map(|a| self.overlaps(a, lo[a], hi[a]));
        let mut s = 0.0;
        for &(z, fz) in &zs {
            for &(y, fy) in &ys {
                let row = ((z * self.bricks[1] + y) * self.bricks[0]) as usize;
                for &(x, fx) in &xs {
                    s += self.weights[row + x as usize] * fx * fy * fz;
                }
            }
        }
        s
    }

    /// Cut the box of voxel planes `[lo, hi]` among `ranks` ranks numbered from `first`.
    fn split(
        &self,
        lo: [u64; 3],
        hi: [u64; 3],
        first: usize,
        ranks: usize,
        boxes: &mut [Option<[[f64; 3]; 2]>],
        weights: &mut [f64],
    ) -> Kd {
        if ranks == 1 {
            boxes[first] = Some([lo.map(|v| v as f64), hi.map(|v| v as f64)]);
            weights[first] = self.weight(lo, hi);
            return Kd::Leaf(first);
        }
        let below_ranks = ranks / 2;
        // Axes with two cells to cut between, longest first.
        let mut axes: Vec<usize> = (0..3).filter(|&a| hi[a] - lo[a] >= 2).collect();
        axes.sort_by(|&a, &b| (hi[b] - lo[b]).cmp(&(hi[a] - lo[a])).then(a.cmp(&b)));
        if axes.is_empty() {
            // One cell left: the first rank takes it, the others get nothing.
            let kd = self.split(lo, hi, first, 1, boxes, weights);
            weights[first + 1..first + ranks].fill(0.0);
            return (first + 1..first + ranks).fold(kd, |kd, r| Kd::Cut {
                axis: 0,
                plane: f64::INFINITY,
                below: Box::new(kd),
                above: Box::new(Kd::Leaf(r)),
            });
        }
        // On each axis, walk the layers of bricks: every brick boundary inside the box is a
        // candidate, and so is the plane inside the layer where the wanted share falls. The
        // candidate that misses the share least wins (the longest axis of equals: a coarse grid
        // cuts better across than along), a brick boundary if it is within the slack.
        let total = self.weight(lo, hi).max(1e-300);
        let want = total * below_ranks as f64 / ranks as f64;
        let mut on_boundary: Option<(f64, usize, u64)> = None;
        let mut anywhere: Option<(f64, usize, u64)> = None;
        let better = |best: &Option<(f64, usize, u64)>, miss: f64| best.is_none_or(|(m, _, _)| miss < m - 1e-9);
        for &axis in &axes {
            let mut acc = 0.0;
            for (c, _) in self.overlaps(axis, lo[axis], hi[axis]) {
                let (a, b) = self.span(axis, c);
                let (a, b) = (a.max(lo[axis]), b.min(hi[axis]));
                let (mut l, mut h) = (lo, hi);
                (l[axis], h[axis]) = (a, b);
                let slab = self.weight(l, h);
                if want >= acc && want < acc + slab {
                    let p = a + ((want - acc) / slab * (b - a) as f64).round() as u64;
                    let p = p.clamp(lo[axis] + 1, hi[axis] - 1);
                    let miss = (acc + slab * (p - a) as f64 / (b - a) as f64 - want).abs() / total;
                    if better(&anywhere, miss) {
                        anywhere = Some((miss, axis, p));
                    }
                }
                acc += slab;
                if b < hi[axis] {
                    let miss = (acc - want).abs() / total;
                    if better(&on_boundary, miss) {
                        on_boundary = Some((miss, axis, b));
                    }
                    if better(&anywhere, miss) {
                        anywhere = Some((miss, axis, b));
                    }
                }
            }
        }
        let (_, axis, p) = match (on_boundary, anywhere) {
            (Some(b), _) if b.0 <= BRICK_CUT_SLACK => b,
            (_, Some(a)) => a,
            (Some(b), None) => b,
            (None, None) => {
                // No weight at all on the box (every weight 0): halve the longest axis.
                let axis = axes[0];
                (0.0, axis, lo[axis] + (hi[axis] - lo[axis]) / 2)
            }
        };
        let (mut below_hi, mut above_lo) = (hi, lo);
        below_hi[axis] = p;
        above_lo[axis] = p;
        let below = self.split(lo, below_hi, first, below_ranks, boxes, weights);
        let above = self.split(above_lo, hi, first + below_ranks, ranks - below_ranks, boxes, weights);
        Kd::Cut {
            axis,
            plane: p as f64,
            below: Box::new(below),
            above: Box::new(above),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ranks_boxes(d: &Decomposition) -> Vec<[[f64; 3]; 2]> {
        d.boxes.iter().map(|b| b.unwrap()).collect()
    }

    #[test]
    fn boxes_partition_the_volume() {
        // 4 x 2 x 1 bricks of 16 voxels: 61 x 31 x 16 voxels (the top bricks clipped).
        let dims = [61, 31, 16];
        let w = vec![1.0; 8];
        for n in 1..=5 {
            let d = Decomposition::new(dims, 16, [4, 2, 1], &w, n);
            let boxes = ranks_boxes(&d);
            let volume: f64 = boxes
                .iter()
                .map(|b| (0..3).map(|a| b[1][a] - b[0][a]).product::<f64>())
                .sum();
            assert_eq!(volume, 60.0 * 30.0 * 15.0, "{n} ranks: {boxes:?}");
            // Even weights split evenly on brick boundaries when the ranks halve evenly.
            if n.is_power_of_two() {
                for b in &boxes {
                    for a in 0..3 {
                        for v in [b[0][a], b[1][a]] {
                            assert!(
                                (v as u64).is_multiple_of(15) || v as u64 == dims[a] - 1,
                                "{v} on axis {a}"
                            );
                        }
                    }
                }
            }
            let total: f64 = d.weights.iter().sum();
            assert!((total - 8.0).abs() < 1e-9, "{total}");
            let mean = total / n as f64;
            for w in &d.weights {
                assert!((w / mean - 1.0).abs() < 0.05, "{n} ranks: {:?}", d.weights);
            }
        }
    }

    proptest::proptest! {
        /// Any grid, weights and rank count: the boxes tile the volume without overlap (every
        /// cell centre in exactly one box), their weights add up to the grid's, and with two
        /// ranks the heavier box holds at most half the weight plus one cell layer's worth.
        #[test]
        fn boxes_tile_the_volume_and_balance(
            dims in proptest::array::uniform3(1u64..90),
            brick in proptest::sample::select(vec![16u64, 32]),
            seed in 0u64..1000,
            ranks in 1usize..9,
        ) {
            let cells = brick - 1;
            let bricks = dims.map(|d| (d.max(2) - 1).div_ceil(cells).max(1));
            let n = (bricks[0] * bricks[1] * bricks[2]) as usize;
            let w: Vec<f64> = (0..n)
                .map(|i| {
                    let h = (i as u64 ^ seed).wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 40;
                    if h.is_multiple_of(3) { IDLE_WEIGHT } else { (h % 1000) as f64 / 100.0 }
                })
                .collect();
            let d = Decomposition::new(dims, brick, bricks, &w, ranks);
            let total: f64 = w.iter().sum();
            let sum: f64 = d.weights.iter().sum();
            proptest::prop_assert!((sum - total).abs() <= 1e-9 * total.max(1.0), "{sum} vs {total}");
            let boxes: Vec<_> = d.boxes.iter().flatten().collect();
            proptest::prop_assert!(!boxes.is_empty());
            // Cell centres (a thin axis: its one plane) fall in exactly one box.
            let centres = |a: usize| -> Vec<f64> {
                if dims[a] == 1 { vec![0.0] } else { (0..dims[a] - 1).map(|c| c as f64 + 0.5).collect() }
            };
            for &z in &centres(2) {
                for &y in &centres(1) {
                    for &x in &centres(0) {
                        let p = [x, y, z];
                        let holders = boxes
                            .iter()
                            .filter(|b| (0..3).all(|a| b[0][a] <= p[a] && p[a] <= b[1][a]))
                            .count();
                        proptest::prop_assert_eq!(holders, 1, "cell {:?} in {} boxes: {:?}", p, holders, d.boxes);
                    }
                }
            }
            if ranks == 2 && d.boxes.iter().all(|b| b.is_some()) {
                // The cut misses half by at most the slack, or by one cell layer's weight on
                // some axis (it rounds to the nearest plane of the axis that misses least).
                let cut = Cutter { dims, cells, bricks, weights: &w };
                let end = dims.map(|d| d - 1);
                let layer = (0..3)
                    .filter(|&a| end[a] >= 2)
                    .map(|a| {
                        (0..end[a])
                            .map(|c| {
                                let (mut lo, mut hi) = ([0; 3], end);
                                (lo[a], hi[a]) = (c, c + 1);
                                cut.weight(lo, hi)
                            })
                            .fold(0.0, f64::max)
                    })
                    .fold(f64::INFINITY, f64::min);
                let heavy = d.weights.iter().cloned().fold(0.0, f64::max);
                let bound = total / 2.0 + layer.max(BRICK_CUT_SLACK * total) + 1e-9 * total;
                proptest::prop_assert!(heavy <= bound, "{:?} of {}: bound {}", d.weights, total, bound);
            }
        }
    }

    #[test]
    fn the_split_balances_the_weight() {
        // All the work in the first brick column: two ranks split it there, not in the middle.
        let mut w = vec![IDLE_WEIGHT; 8];
        w[0] = 1.0;
        w[1] = 1.0;
        let d = Decomposition::new([121, 16, 16], 16, [8, 1, 1], &w, 2);
        assert_eq!(d.boxes[0].unwrap()[1][0], 15.0);
        assert!(d.weights[0] > 0.99 && d.weights[1] > 0.99);
        // Three bricks of work: no brick boundary halves it, so the cut goes through the middle
        // brick, at the plane nearest half its cells (15 + 7.5, rounded).
        w[2] = 1.0;
        let d = Decomposition::new([121, 16, 16], 16, [8, 1, 1], &w, 2);
        assert_eq!(d.boxes[0].unwrap()[1][0], 23.0);
        assert_eq!(d.boxes[1].unwrap()[0][0], 23.0);
        let (a, b) = (d.weights[0], d.weights[1]);
        assert!((a - (1.0 + 8.0 / 15.0)).abs() < 1e-9, "{a}");
        assert!((a - b).abs() < 1.0 / 15.0 + 0.01, "{a} {b}");
    }

    /// A brick's share of a frame's samples (issue 18): volume over the squared depth for
    /// perspective, volume alone for orthographic, nothing outside the image.
    #[test]
    fn view_share_follows_depth_and_the_image() {
        let ident = |p: [f64; 3]| p;
        let mut cam = Camera {
            eye: [-3.0, 0.0, 0.0],
            target: [0.0; 3],
            up: [0.0, 0.0, 1.0],
            fov_deg: 35.0,
            projection: Projection::Perspective,
        };
        let near = [[-1.0, -0.05, -0.05], [-0.9, 0.05, 0.05]];
        let far = [[0.9, -0.05, -0.05], [1.0, 0.05, 0.05]];
        let aside = [[0.0, 10.0, -0.05], [0.1, 10.1, 0.05]];
        let (a, b) = (view_share(&cam, 1.0, &ident, near), view_share(&cam, 1.0, &ident, far));
        let want = (3.95f64 / 2.05).powi(2);
        assert!(
            (a / b / want - 1.0).abs() < 0.01,
            "near / far = {} (want {want})",
            a / b
        );
        assert_eq!(view_share(&cam, 1.0, &ident, aside), 0.0);
        // Twice the volume, twice the share.
        let wide = [[-1.0, -0.05, -0.05], [-0.8, 0.05, 0.05]];
        assert!(view_share(&cam, 1.0, &ident, wide) > 1.9 * a);
        // Half of a box beyond the image's right edge counts half.
        let tan = (17.5f64).to_radians().tan();
        let edge = [[-0.05, -tan * 3.0 - 0.05, -0.05], [0.05, -tan * 3.0 + 0.05, 0.05]];
        let centre = [[-0.05, -0.05, -0.05], [0.05, 0.05, 0.05]];
        let half = view_share(&cam, 1.0, &ident, edge) / view_share(&cam, 1.0, &ident, centre);
        assert!((half - 0.5).abs() < 0.05, "{half}");
        // A box around the eye counts, finitely.
        let around = view_share(&cam, 1.0, &ident, [[-3.1, -0.1, -0.1], [-2.9, 0.1, 0.1]]);
        assert!(around.is_finite() && around > 0.0);
        cam.projection = Projection::Orthographic;
        let (a, b) = (view_share(&cam, 1.0, &ident, near), view_share(&cam, 1.0, &ident, far));
        assert!((a / b - 1.0).abs() < 1e-9);
        assert_eq!(view_share(&cam, 1.0, &ident, aside), 0.0);
    }

    #[test]
    fn more_ranks_than_cells_leave_some_empty() {
        // One brick is cut among the ranks like any box.
        let d = Decomposition::new([16, 16, 16], 16, [1, 1, 1], &[1.0], 3);
        assert!(d.boxes.iter().all(|b| b.is_some()), "{:?}", d.boxes);
        // One cell cannot be.
        let d = Decomposition::new([2, 2, 2], 16, [1, 1, 1], &[1.0], 3);
        assert!(d.boxes[0].is_some() && d.boxes[1].is_none() && d.boxes[2].is_none());
        let cam = Camera::default();
        let mut order = d.visibility_order(&cam, |p| p);
        order.sort();
        assert_eq!(order, vec![0, 1, 2]);
        // A volume one voxel thin on an axis.
        let d = Decomposition::new([31, 1, 16], 16, [2, 1, 1], &[1.0, 1.0], 2);
        assert_eq!(
            ranks_boxes(&d),
            vec![[[0.0; 3], [15.0, 0.0, 15.0]], [[15.0, 0.0, 0.0], [30.0, 0.0, 15.0]]]
        );
    }

    #[test]
    fn the_order_puts_the_eye_side_first() {
        let d = Decomposition::new([31, 16, 16], 16, [2, 1, 1], &[1.0, 1.0], 2);
        let mut cam = Camera {
            eye: [-10.0, 8.0, 8.0],
            target: [15.0, 8.0, 8.0],
            ..Camera::default()
        };
        assert_eq!(d.visibility_order(&cam, |p| p), vec![0, 1]);
        cam.eye = [40.0, 8.0, 8.0];
        assert_eq!(d.visibility_order(&cam, |p| p), vec![1, 0]);
        cam.projection = Projection::Orthographic;
        // Orthographic: the view direction decides, wherever the eye is.
        cam.target = [50.0, 8.0, 8.0];
        assert_eq!(d.visibility_order(&cam, |p| p), vec![0, 1]);
    }
}
