//! World <-> index space of a volume (DESIGN.md section 2). A leaf module.

use crate::camera::Ray;

/// World <-> index space of a volume (DESIGN.md section 2).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Space {
    pub max_extent: f64,
    pub half: [f64; 3],
    pub spacing: [f64; 3],
    pub hi: [f32; 3],
    /// World length of one step.
    pub dt: f32,
    /// `--world physical`: the world follows the dataset's affine ([`Space::physical`]).
    pub oblique: Option<Oblique>,
}

/// The world of `--world physical`: physical coordinates centred on the box that bounds the
/// transformed volume and scaled so that box's longest edge is 1 (the convention of DESIGN.md
/// section 2, with the affine in place of the spacing).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Oblique {
    /// world = lin * index + off.
    pub world_from_index: ([[f64; 3]; 3], [f64; 3]),
    /// index = lin * world + off.
    pub index_from_world: ([[f64; 3]; 3], [f64; 3]),
}

fn mat_vec(m: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|r| m[r][0] * v[0] + m[r][1] * v[1] + m[r][2] * v[2])
}

/// The inverse of an invertible 3x3 matrix (the format checks the affine's determinant).
fn invert(m: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let c = |r: usize, k: usize| {
        let (r1, r2, k1, k2) = ((r + 1) % 3, (r + 2) % 3, (k + 1) % 3, (k + 2) % 3);
        m[r1][k1] * m[r2][k2] - m[r1][k2] * m[r2][k1]
    };
    let det = m[0][0] * c(0, 0) + m[0][1] * c(0, 1) + m[0][2] * c(0, 2);
    // Cofactor c(k, r) over the determinant: the adjugate is the transposed cofactor matrix.
    std::array::from_fn(|r| std::array::from_fn(|k| c(k, r) / det))
}

impl Space {
    pub(crate) fn new(dims: [u64; 3], spacing: [f64; 3], step: f32) -> Space {
        let e: [f64; 3] = std::array::from_fn(|a| (dims[a] - 1) as f64 * spacing[a]);
        let max_extent = e.iter().cloned().fold(0.0, f64::max);
        let smin = spacing.iter().cloned().fold(f64::INFINITY, f64::min);
        Space {
            max_extent,
            half: e.map(|v| v / 2.0),
            spacing,
            hi: dims.map(|d| (d - 1) as f32),
            dt: if max_extent > 0.0 {
                (step as f64 * smin / max_extent) as f32
            } else {
                1.0
            },
            oblique: None,
        }
    }

    /// The world of `--world physical` for a volume of `dims` voxels whose index -> physical
    /// map is `affine` (rows `(m_r0, m_r1, m_r2, t_r)`). The step unit is the smallest column
    /// length (the finest voxel edge). `spacing` and `max_extent` then describe that world for
    /// the footprint (column lengths, the bounding box's longest edge).
    pub(crate) fn physical(dims: [u64; 3], affine: &[[f64; 4]; 3], step: f32) -> Space {
        let lin: [[f64; 3]; 3] = std::array::from_fn(|r| [affine[r][0], affine[r][1], affine[r][2]]);
        let t = [affine[0][3], affine[1][3], affine[2][3]];
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for corner in 0..8 {
            let i: [f64; 3] = std::array::from_fn(|a| {
                if corner >> a & 1 == 1 {
                    (dims[a] - 1) as f64
                } else {
                    0.0
                }
            });
            let p = mat_vec(&lin, i);
            for a in 0..3 {
                lo[a] = lo[a].min(p[a] + t[a]);
                hi[a] = hi[a].max(p[a] + t[a]);
            }
        }
        let centre: [f64; 3] = std::array::from_fn(|a| 0.5 * (lo[a] + hi[a]));
        let size = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
        let columns: [f64; 3] = std::array::from_fn(|k| (0..3).map(|r| lin[r][k].powi(2)).sum::<f64>().sqrt());
        let smin = columns.iter().cloned().fold(f64::INFINITY, f64::min);
        let mut space = Space::new(dims, columns, step);
        if size <= 0.0 {
            return space;
        }
        space.max_extent = size;
        space.dt = (step as f64 * smin / size) as f32;
        // world = (lin * index + t - centre) / size; index = inv * (world * size + centre - t).
        let inv = invert(&lin);
        let w_lin = lin.map(|row| row.map(|v| v / size));
        let w_off: [f64; 3] = std::array::from_fn(|a| (t[a] - centre[a]) / size);
        let i_lin = inv.map(|row| row.map(|v| v * size));
        let i_off = mat_vec(&inv, std::array::from_fn(|a| centre[a] - t[a]));
        space.oblique = Some(Oblique {
            world_from_index: (w_lin, w_off),
            index_from_world: (i_lin, i_off),
        });
        space
    }
    /// The level-0 index point at world point `w`.
    pub(crate) fn index_point(&self, w: [f64; 3]) -> [f64; 3] {
        if let Some(ob) = &self.oblique {
            let (lin, off) = &ob.index_from_world;
            let i = mat_vec(lin, w);
            return std::array::from_fn(|a| i[a] + off[a]);
        }
        std::array::from_fn(|a| (w[a] * self.max_extent + self.half[a]) / self.spacing[a])
    }

    /// The world point at level-0 index point `i` (the inverse of [`Space::index_point`]).
    pub(crate) fn world_point(&self, i: [f64; 3]) -> [f64; 3] {
        if let Some(ob) = &self.oblique {
            let (lin, off) = &ob.world_from_index;
            let w = mat_vec(lin, i);
            return std::array::from_fn(|a| w[a] + off[a]);
        }
        // A volume of one voxel has no extent: its one point is the world's centre.
        let m = if self.max_extent > 0.0 { self.max_extent } else { 1.0 };
        std::array::from_fn(|a| (i[a] * self.spacing[a] - self.half[a]) / m)
    }

    /// The ray in index space (`t` stays world length).
    pub(crate) fn index_ray(&self, r: &Ray) -> ([f32; 3], [f32; 3]) {
        let (o, d) = self.index_ray_f64(r);
        (o.map(|v| v as f32), d.map(|v| v as f32))
    }

    /// [`Space::index_ray`] before rounding to `f32`.
    pub(crate) fn index_ray_f64(&self, r: &Ray) -> ([f64; 3], [f64; 3]) {
        if let Some(ob) = &self.oblique {
            let (lin, off) = &ob.index_from_world;
            let o = mat_vec(lin, r.origin);
            let d = mat_vec(lin, r.dir);
            return (std::array::from_fn(|a| o[a] + off[a]), d);
        }
        let o = std::array::from_fn(|a| (r.origin[a] * self.max_extent + self.half[a]) / self.spacing[a]);
        let d = std::array::from_fn(|a| r.dir[a] * self.max_extent / self.spacing[a]);
        (o, d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Physical world: a rotated volume's index -> world -> index round trip is the identity,
    /// and the bounding box of its corners is centred with longest edge 1.
    #[test]
    fn physical_world_round_trips() {
        let (c, s) = (0.5f64.cos(), 0.5f64.sin());
        let affine = [[2.0 * c, -s, 0.1, 5.0], [2.0 * s, c, 0.0, -3.0], [0.0, 0.0, 1.5, 7.0]];
        let sp = Space::physical([40, 30, 20], &affine, 0.5);
        let ob = sp.oblique.unwrap();
        let (wl, wo) = ob.world_from_index;
        let (il, io) = ob.index_from_world;
        for p in [[0.0, 0.0, 0.0], [39.0, 29.0, 19.0], [3.5, 20.0, 1.0]] {
            let w = mat_vec(&wl, p).map(|v| v);
            let w: [f64; 3] = std::array::from_fn(|a| w[a] + wo[a]);
            assert!(w.iter().all(|v| v.abs() <= 0.5 + 1e-12), "{w:?}");
            let back = mat_vec(&il, w);
            for a in 0..3 {
                assert!((back[a] + io[a] - p[a]).abs() < 1e-9);
            }
        }
        // The diagonal affine gives the default world's rays.
        let diag = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0]];
        let a = Space::physical([33, 17, 9], &diag, 0.5);
        let b = Space::new([33, 17, 9], [1.0, 1.0, 2.0], 0.5);
        let ray = Ray {
            origin: [0.3, -1.2, 0.7],
            dir: [0.6, 0.64, -0.48],
        };
        let (oa, da) = a.index_ray(&ray);
        let (ob2, db) = b.index_ray(&ray);
        for k in 0..3 {
            assert!((oa[k] - ob2[k]).abs() < 1e-4 && (da[k] - db[k]).abs() < 1e-4);
        }
        assert!((a.dt - b.dt).abs() < 1e-9);
    }

    /// The point maps (what MPI orders its boxes by) agree with the rays and invert each other,
    /// in both worlds.
    #[test]
    fn point_maps_follow_the_rays_and_round_trip() {
        let (c, s) = (0.5f64.cos(), 0.5f64.sin());
        let affine = [[2.0 * c, -s, 0.1, 5.0], [2.0 * s, c, 0.0, -3.0], [0.0, 0.0, -1.5, 7.0]];
        let ray = Ray {
            origin: [0.3, -1.2, 0.7],
            dir: [0.6, 0.64, -0.48],
        };
        for sp in [
            Space::physical([40, 30, 20], &affine, 0.5),
            Space::new([40, 30, 20], [1.0, 0.5, 2.0], 0.5),
        ] {
            let (o, _) = sp.index_ray(&ray);
            let i = sp.index_point(ray.origin);
            let back = sp.world_point(i);
            for a in 0..3 {
                assert!((i[a] - o[a] as f64).abs() < 1e-4, "{i:?} vs {o:?}");
                assert!((back[a] - ray.origin[a]).abs() < 1e-12, "{back:?}");
            }
        }
    }
}
