//! The split of a volume into one box per rank ([`Decomposition`]): a kd tree over the level-0
//! brick grid, cut along brick boundaries (so every octree node's level-0 bricks lie in one box)
//! and balanced by the work the view will do there, and the boxes' visibility order for a camera.
//!
//! Boxes from a kd tree are convex and separated by axis planes, so one order is valid for every
//! ray of a frame: at each cut, the side with the eye (perspective) or the side the view
//! direction leaves (orthographic) comes first.

use voxcast_render::{value_range, Camera, Projection, RenderSettings, TransferFunction};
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
    /// `None` when there were fewer bricks than ranks.
    pub boxes: Vec<Option<[[f64; 3]; 2]>>,
    /// Per rank, the work weight of its box (see [`brick_weights`]).
    pub weights: Vec<f64>,
    tree: Kd,
}

/// Per level-0 brick (x fastest), the work a frame does there: 1 for a stored brick whose value
/// range the TF does not make empty and that the crop box keeps, 0.001 otherwise.
pub fn brick_weights(vol: &TreeVolume, tf: &TransferFunction, settings: &RenderSettings) -> Vec<f64> {
    let g = vol.geometry();
    let h = vol.header();
    let range = value_range(settings, tf, h.dtype, (h.value_min, h.value_max));
    let key = |v: f64| (v - range[0]) / (range[1] - range[0]);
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
                w.push(if node.is_constant() || empty || cropped {
                    IDLE_WEIGHT
                } else {
                    1.0
                });
            }
        }
    }
    w
}

impl Decomposition {
    /// Cut a grid of `bricks` level-0 bricks of `brick` voxels (neighbours share a voxel, so a
    /// brick spans `brick - 1` cells) in a volume of `dims` voxels into `ranks` boxes, with
    /// `weights` per brick (x fastest). Each cut halves the ranks (the lower half gets
    /// `ranks / 2`), along the box's longest axis, at the brick boundary that best matches the
    /// weight to the ranks on each side.
    pub fn new(dims: [u64; 3], brick: u64, bricks: [u64; 3], weights: &[f64], ranks: usize) -> Decomposition {
        assert_eq!(weights.len() as u64, bricks[0] * bricks[1] * bricks[2]);
        let mut boxes = vec![None; ranks.max(1)];
        let mut box_weights = vec![0.0; ranks.max(1)];
        let cut = Cutter {
            dims,
            cells: brick - 1,
            bricks,
            weights,
        };
        let tree = cut.split([0; 3], bricks, 0, ranks.max(1), &mut boxes, &mut box_weights);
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

impl Cutter<'_> {
    fn weight(&self, lo: [u64; 3], hi: [u64; 3]) -> f64 {
        let mut s = 0.0;
        for z in lo[2]..hi[2] {
            for y in lo[1]..hi[1] {
                for x in lo[0]..hi[0] {
                    s += self.weights[((z * self.bricks[1] + y) * self.bricks[0] + x) as usize];
                }
            }
        }
        s
    }

    /// The voxel coordinate of brick boundary `c` on `axis`.
    fn plane(&self, axis: usize, c: u64) -> f64 {
        (c * self.cells).min(self.dims[axis] - 1) as f64
    }

    /// Cut bricks `[lo, hi)` among `ranks` ranks numbered from `first`.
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
            boxes[first] = Some([
                std::array::from_fn(|a| self.plane(a, lo[a])),
                std::array::from_fn(|a| self.plane(a, hi[a])),
            ]);
            weights[first] = self.weight(lo, hi);
            return Kd::Leaf(first);
        }
        let below_ranks = ranks / 2;
        // The longest axis (in voxels) that still has two bricks to cut between.
        let axis = (0..3).filter(|&a| hi[a] - lo[a] >= 2).max_by(|&a, &b| {
            let (ea, eb) = ((hi[a] - lo[a]) * self.cells, (hi[b] - lo[b]) * self.cells);
            ea.cmp(&eb).then(b.cmp(&a))
        });
        let Some(axis) = axis else {
            // One brick left: the first rank takes it, the others get nothing.
            let kd = self.split(lo, hi, first, 1, boxes, weights);
            weights[first + 1..first + ranks].fill(0.0);
            return (first + 1..first + ranks).fold(kd, |kd, r| Kd::Cut {
                axis: 0,
                plane: f64::INFINITY,
                below: Box::new(kd),
                above: Box::new(Kd::Leaf(r)),
            });
        };
        // Weight per slab along the axis, then the cut nearest the wanted share.
        let slabs: Vec<f64> = (lo[axis]..hi[axis])
            .map(|c| {
                let (mut a, mut b) = (lo, hi);
                a[axis] = c;
                b[axis] = c + 1;
                self.weight(a, b)
            })
            .collect();
        let total: f64 = slabs.iter().sum();
        let want = total * below_ranks as f64 / ranks as f64;
        let mut best = (f64::INFINITY, lo[axis] + 1);
        let mut acc = 0.0;
        for (i, s) in slabs.iter().enumerate().take(slabs.len() - 1) {
            acc += s;
            let miss = (acc - want).abs();
            if miss < best.0 {
                best = (miss, lo[axis] + i as u64 + 1);
            }
        }
        let c = best.1;
        let (mut below_hi, mut above_lo) = (hi, lo);
        below_hi[axis] = c;
        above_lo[axis] = c;
        let below = self.split(lo, below_hi, first, below_ranks, boxes, weights);
        let above = self.split(above_lo, hi, first + below_ranks, ranks - below_ranks, boxes, weights);
        Kd::Cut {
            axis,
            plane: self.plane(axis, c),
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
    fn boxes_partition_the_volume_along_brick_boundaries() {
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
            let total: f64 = d.weights.iter().sum();
            assert_eq!(total, 8.0);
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
    }

    #[test]
    fn more_ranks_than_bricks_leave_some_empty() {
        let d = Decomposition::new([16, 16, 16], 16, [1, 1, 1], &[1.0], 3);
        assert!(d.boxes[0].is_some() && d.boxes[1].is_none() && d.boxes[2].is_none());
        let cam = Camera::default();
        let mut order = d.visibility_order(&cam, |p| p);
        order.sort();
        assert_eq!(order, vec![0, 1, 2]);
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
