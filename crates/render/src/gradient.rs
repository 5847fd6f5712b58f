//! Gradients and the volume's world axes: what shading needs from the volume, shared by the
//! shaded brick loops (scalar in `shade`, vector in `kernel`) and the isosurface mode. A leaf.

use voxcast_format::Voxel;
use voxcast_volume::TreeVolume;

/// What shading needs to know about the volume's world mapping.
#[derive(Debug, Clone, Copy)]
pub(crate) struct WorldAxes {
    /// Voxel spacing (index -> world is `index * spacing / max_extent`, plus an offset).
    pub spacing: [f32; 3],
}

impl WorldAxes {
    pub fn of(vol: &TreeVolume) -> WorldAxes {
        WorldAxes {
            spacing: vol.header().spacing.map(|s| s as f32),
        }
    }
    /// World-space gradient direction (up to a common scale) from an index-space gradient.
    #[inline]
    pub fn gradient(&self, g: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|a| g[a] / self.spacing[a])
    }
    /// Unit world direction from an index-space direction.
    #[inline]
    pub fn direction(&self, d: [f32; 3]) -> [f32; 3] {
        let w: [f32; 3] = std::array::from_fn(|a| d[a] * self.spacing[a]);
        let len = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt().max(1e-30);
        w.map(|v| v / len)
    }
}

/// Index-space gradient (value per level-0 voxel) at level-0 point `p`, from level `l`, by
/// central differences one level-`l` voxel each side, through the level sampler (crosses bricks;
/// clamped at the volume's faces).
pub(crate) fn gradient_at<T: Voxel>(vol: &TreeVolume, l: usize, p: [f32; 3]) -> [f32; 3] {
    let s = (1u64 << l) as f32;
    std::array::from_fn(|a| {
        let (mut lo, mut hi) = (p, p);
        lo[a] -= s;
        hi[a] += s;
        (vol.sample::<T>(l, hi) - vol.sample::<T>(l, lo)) / (2.0 * s)
    })
}
