//! The rays of a tile of the image as one convex region of level-0 index space: a pyramid from
//! the eye (perspective) or a prism (orthographic), bounded by the rays through the tile's
//! corners. A pass that needs the nodes a tile's rays can reach, not the rays themselves (the
//! prefetch collect), tests node boxes against it once per tile instead of once per ray; and
//! the pixels whose rays may meet a box ([`pixel_rect`]), so a frame of part of a volume sets up
//! no ray that misses it. A leaf module.

use crate::camera::{cross, dot, sub, Camera, Projection};
use crate::space::Space;

/// A tile's rays as the intersection of half-spaces `n . p + c >= 0` (index space).
#[derive(Debug, Clone)]
pub(crate) struct TileCone {
    planes: Vec<([f64; 3], f64)>,
}

impl TileCone {
    /// The region of the rays of pixels `[x0, x1) x [y0, y1)` of a `w` x `h` ray grid (the
    /// tile's outer corners, so every pixel centre's ray lies inside it).
    pub fn new(camera: &Camera, space: &Space, [x0, y0, x1, y1]: [u32; 4], w: u32, h: u32) -> TileCone {
        let f = camera.frame();
        let corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
            .map(|(x, y)| space.index_ray_f64(&camera.ray_through(&f, x as f64, y as f64, w, h)));
        let mut planes = Vec::with_capacity(5);
        match camera.projection {
            Projection::Perspective => {
                // Four planes through the eye, each spanned by two neighbouring corner rays.
                let eye = corners[0].0;
                let centre = corners
                    .iter()
                    .fold([0.0; 3], |s, c| [s[0] + c.1[0], s[1] + c.1[1], s[2] + c.1[2]]);
                for i in 0..4 {
                    let n = cross(corners[i].1, corners[(i + 1) % 4].1);
                    let n = if dot(n, centre) < 0.0 { n.map(|v| -v) } else { n };
                    planes.push((n, -dot(n, eye)));
                }
            }
            Projection::Orthographic => {
                // Four planes along the rays through the tile's edges, and the plane of the
                // rays' origins (no ray goes back from it).
                let d = corners[0].1;
                let centre = corners.iter().fold([0.0; 3], |s, c| {
                    [s[0] + c.0[0] / 4.0, s[1] + c.0[1] / 4.0, s[2] + c.0[2] / 4.0]
                });
                for i in 0..4 {
                    let (o, next) = (corners[i].0, corners[(i + 1) % 4].0);
                    let n = cross(sub(next, o), d);
                    let n = if dot(n, sub(centre, o)) < 0.0 { n.map(|v| -v) } else { n };
                    planes.push((n, -dot(n, o)));
                }
                let n = cross(sub(corners[1].0, corners[0].0), sub(corners[3].0, corners[0].0));
                let n = if dot(n, d) < 0.0 { n.map(|v| -v) } else { n };
                planes.push((n, -dot(n, corners[0].0)));
            }
        }
        TileCone { planes }
    }

    /// Whether the box `[lo, hi]` may meet the region: false only when one plane has the whole
    /// box outside (so a box near an edge of the region may be kept though no ray meets it).
    pub fn may_meet(&self, lo: [f64; 3], hi: [f64; 3]) -> bool {
        self.planes.iter().all(|&(n, c)| {
            let far: [f64; 3] = std::array::from_fn(|a| if n[a] > 0.0 { hi[a] } else { lo[a] });
            // A little slack for rounding: a box the rays graze is kept.
            let scale =
                n.iter().map(|v| v.abs()).sum::<f64>() * (1.0 + far.iter().map(|v| v.abs()).fold(0.0, f64::max));
            dot(n, far) + c >= -1e-9 * scale
        })
    }
}

/// The pixels `[x0, x1) x [y0, y1)` of a `w` x `h` ray grid whose rays may meet the index-space
/// box `[lo, hi]`: the bounding rectangle of its corners' projections, one pixel wider on each
/// side; the whole grid when a corner lies at or behind the eye.
pub(crate) fn pixel_rect(camera: &Camera, space: &Space, [lo, hi]: [[f64; 3]; 2], w: u32, h: u32) -> [u32; 4] {
    let whole = [0, 0, w, h];
    let f = camera.frame();
    let (mut xs, mut ys) = ([f64::INFINITY, f64::NEG_INFINITY], [f64::INFINITY, f64::NEG_INFINITY]);
    for corner in 0..8 {
        let c = std::array::from_fn(|a| if corner >> a & 1 == 0 { lo[a] } else { hi[a] });
        let Some([x, y]) = camera.image_point(&f, space.world_point(c), w, h) else {
            return whole;
        };
        xs = [xs[0].min(x), xs[1].max(x)];
        ys = [ys[0].min(y), ys[1].max(y)];
    }
    if !(xs[0].is_finite() && xs[1].is_finite() && ys[0].is_finite() && ys[1].is_finite()) {
        return whole;
    }
    // Pixel p's ray passes through image point p + 0.5.
    let first = |v: f64, n: u32| (v - 0.5).floor().clamp(-1.0, n as f64) as i64 - 1;
    let end = |v: f64, n: u32| (v - 0.5).ceil().clamp(-1.0, n as f64) as i64 + 2;
    let clamp = |v: i64, n: u32| v.clamp(0, n as i64) as u32;
    [
        clamp(first(xs[0], w), w),
        clamp(first(ys[0], h), h),
        clamp(end(xs[1], w), w),
        clamp(end(ys[1], h), h),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every pixel centre's ray of the tile passes inside the region at every depth; a box
    /// around a point of such a ray is met, and boxes well beside the tile, or behind the
    /// eye, are not.
    #[test]
    fn the_region_holds_the_tiles_rays_and_not_the_rest() {
        let space = Space::new([64, 48, 40], [1.0, 1.5, 2.0], 0.5);
        for projection in [Projection::Perspective, Projection::Orthographic] {
            let camera = Camera {
                eye: [1.2, -1.6, 0.7],
                target: [0.05, 0.0, -0.02],
                up: [0.0, 0.0, 1.0],
                fov_deg: 35.0,
                projection,
            };
            let f = camera.frame();
            let (w, h) = (96, 64);
            let tile = [32, 16, 64, 48];
            let cone = TileCone::new(&camera, &space, tile, w, h);
            for py in tile[1]..tile[3] {
                for px in tile[0]..tile[2] {
                    let (o, d) = space.index_ray_f64(&camera.ray_with(&f, px, py, w, h));
                    for t in [0.0, 0.3, 1.0, 2.5] {
                        let p: [f64; 3] = std::array::from_fn(|a| o[a] + t * d[a]);
                        assert!(cone.may_meet(p, p), "{projection:?} pixel {px},{py} t {t}");
                    }
                }
            }
            // A pixel well outside the tile, far along its ray.
            for (px, py) in [(5, 5), (90, 30), (48, 60)] {
                let (o, d) = space.index_ray_f64(&camera.ray_with(&f, px, py, w, h));
                let p: [f64; 3] = std::array::from_fn(|a| o[a] + 2.0 * d[a]);
                assert!(
                    !cone.may_meet(p, p),
                    "{projection:?} pixel {px},{py} is outside the tile"
                );
                let lo = p.map(|v| v - 0.1);
                let hi = p.map(|v| v + 0.1);
                assert!(!cone.may_meet(lo, hi), "{projection:?} box at pixel {px},{py}");
            }
            // Behind the eye (perspective) or behind the origins' plane (orthographic).
            let (o, d) = space.index_ray_f64(&camera.ray_with(&f, 48, 32, w, h));
            let p: [f64; 3] = std::array::from_fn(|a| o[a] - 1.0 * d[a]);
            assert!(!cone.may_meet(p, p), "{projection:?} behind");
            // The pixel rectangle of a box holds every pixel whose ray meets the box.
            let (blo, bhi) = ([10.0, 5.0, 8.0], [40.0, 30.0, 33.0]);
            let r = pixel_rect(&camera, &space, [blo, bhi], w, h);
            let mut meets = 0;
            for py in 0..h {
                for px in 0..w {
                    let (o, d) = space.index_ray_f64(&camera.ray_with(&f, px, py, w, h));
                    let (mut a, mut b) = (0.0f64, f64::INFINITY);
                    for k in 0..3 {
                        let (p, q) = ((blo[k] - o[k]) / d[k], (bhi[k] - o[k]) / d[k]);
                        a = a.max(p.min(q));
                        b = b.min(p.max(q));
                    }
                    let inside = px >= r[0] && px < r[2] && py >= r[1] && py < r[3];
                    if a < b {
                        meets += 1;
                        assert!(inside, "{projection:?} pixel {px},{py} meets the box outside {r:?}");
                    }
                }
            }
            assert!(
                meets > 0 && (r[2] - r[0]) * (r[3] - r[1]) < w * h,
                "{projection:?}: {r:?}"
            );
            // A box around the eye: every pixel.
            let eye = space.index_ray_f64(&camera.ray_with(&f, 0, 0, w, h)).0;
            if projection == Projection::Perspective {
                let around = [eye.map(|v| v - 1.0), eye.map(|v| v + 1.0)];
                assert_eq!(pixel_rect(&camera, &space, around, w, h), [0, 0, w, h]);
            }
            // A box that holds the whole tile's rays' start is met.
            let big_lo = o.map(|v| v - 100.0);
            let big_hi = o.map(|v| v + 100.0);
            assert!(cone.may_meet(big_lo, big_hi));
        }
    }
}
