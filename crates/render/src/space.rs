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
        }
    }
    /// The ray in index space (`t` stays world length).
    pub(crate) fn index_ray(&self, r: &Ray) -> ([f32; 3], [f32; 3]) {
        let o = std::array::from_fn(|a| ((r.origin[a] * self.max_extent + self.half[a]) / self.spacing[a]) as f32);
        let d = std::array::from_fn(|a| (r.dir[a] * self.max_extent / self.spacing[a]) as f32);
        (o, d)
    }
}
