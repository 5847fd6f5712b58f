//! What one frame shares between all its packets ([`Frame`]) and the pixel footprint's level
//! along a ray ([`Footprint`]). A leaf below the traversal, shading and the modes.

use crate::budget::BudgetState;
use crate::camera::{Camera, Projection};
use crate::lanes::Isa;
use crate::packet::NodeSet;
use crate::settings::{Lod, RenderSettings, World};
use crate::space::Space;
use crate::transfer::TfTables;
use voxcast_volume::TreeVolume;

/// What one frame shares between all its packets.
pub(crate) struct Frame<'a> {
    pub vol: &'a TreeVolume,
    pub tables: &'a TfTables,
    pub settings: &'a RenderSettings,
    pub isa: Isa,
    /// World length of one level-0 step.
    pub dt: f32,
    pub touched: &'a NodeSet,
    pub top: usize,
    pub lod_scale: f32,
    /// The pixel footprint's level along a ray.
    pub footprint: Footprint,
    /// The error allowance of [`LodRule::Both`] (see [`crate::LOD_ERROR_ALLOWANCE`]).
    pub lod_tau: f32,
    /// [`kernel::indexer_fits`] for the volume's brick indexer (checked once per frame).
    pub ix_fits: bool,
    /// The brick budget, when it binds (`None`: descend wherever a ray wants).
    pub budget: Option<&'a BudgetState>,
    /// `1 / (hi - lo)` of the value range mapped to TF keys (for the error estimate).
    pub inv_range: f32,
    /// Where a ray records the bricks it asks the kernel for, whole, on first meeting them out of
    /// memory (an LOD frame, whose plan prefetches only what it saw; `None`: no asking).
    pub ask: Option<&'a NodeSet>,
}

/// The index space a frame of a volume with header `h` traces: the voxel grid scaled by its
/// spacing, or through its affine for [`World::Physical`].
pub(crate) fn frame_space(h: &voxcast_format::Header, settings: &RenderSettings) -> Space {
    match settings.world {
        World::Index => Space::new(h.dims, h.spacing, settings.step),
        World::Physical => Space::physical(h.dims, &h.affine, settings.step),
    }
}

impl<'a> Frame<'a> {
    /// A frame of `vol` with `tables` (whose keys map `range`), unbudgeted: what a single-channel
    /// frame and each layer of a several-layer frame share. `rays_high` is the traced height.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        vol: &'a TreeVolume,
        tables: &'a TfTables,
        range: [f64; 2],
        settings: &'a RenderSettings,
        isa: Isa,
        space: &Space,
        camera: &Camera,
        rays_high: u32,
        touched: &'a NodeSet,
    ) -> Frame<'a> {
        let (lod_scale, lod_tau) = match settings.lod {
            Lod::Quality(q) => (1.0 / q, crate::LOD_ERROR_ALLOWANCE / q),
            _ => (0.0, 0.0),
        };
        Frame {
            vol,
            tables,
            settings,
            isa,
            dt: space.dt,
            touched,
            top: vol.top_level(),
            lod_scale,
            footprint: Footprint::new(camera, space, rays_high, settings.lod_bias),
            lod_tau,
            ix_fits: crate::kernel::indexer_fits(vol.indexer(), vol.geometry().brick() as usize),
            budget: None,
            inv_range: (1.0 / (range[1] - range[0])) as f32,
            ask: None,
        }
    }

    /// A ray is about to read node `i`'s brick: count it, and on the frame's first read of a
    /// brick not in memory ask the kernel for all of it, so it arrives in one request and not
    /// page by page as the ray's loads fault.
    #[inline]
    pub fn touch(&self, i: usize) {
        if self.touched.insert(i) {
            if let Some(ask) = self.ask {
                if !self.vol.is_resident(i) && ask.insert(i) {
                    self.vol.prefetch(i);
                }
            }
        }
    }
}

/// The level whose voxel matches a pixel's footprint: at ray distance `t` (world units) a pixel
/// covers `w = 2 t tan(fov/2) / h` (perspective) or the pixel's world size (orthographic), and
/// level `l`'s voxel is `2^l` finest voxels `v`; the footprint level is
/// `log2(w / v) - 1 + bias`, the coarsest level with at least two voxels across the pixel
/// (Nyquist): a ray may integrate level `floor` of it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Footprint {
    /// Perspective: log2 of the pixel's size per unit of distance, in finest voxels, plus the
    /// bias. Orthographic: the (constant) level itself.
    base: f32,
    perspective: bool,
}

impl Footprint {
    pub fn new(camera: &Camera, space: &Space, rays_high: u32, bias: f32) -> Footprint {
        let smin = space.spacing.iter().cloned().fold(f64::INFINITY, f64::min);
        // The finest voxel's smallest edge in world units.
        let voxel = if space.max_extent > 0.0 {
            smin / space.max_extent
        } else {
            1.0
        };
        let tan = (camera.fov_deg.to_radians() * 0.5).tan();
        let per_t = 2.0 * tan / rays_high.max(1) as f64 / voxel;
        match camera.projection {
            Projection::Perspective => Footprint {
                base: per_t.log2() as f32 - 1.0 + bias,
                perspective: true,
            },
            Projection::Orthographic => {
                let d = (0..3)
                    .map(|a| (camera.target[a] - camera.eye[a]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                Footprint {
                    base: (per_t * d).log2() as f32 - 1.0 + bias,
                    perspective: false,
                }
            }
        }
    }

    /// The footprint level (fractional) at world distance `t` along a ray.
    #[inline]
    pub fn level(&self, t: f32) -> f32 {
        if self.perspective {
            t.max(1e-6).log2() + self.base
        } else {
            self.base
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn space() -> Space {
        Space::new([257, 129, 65], [1.0, 1.0, 2.0], 0.5)
    }

    #[test]
    fn the_footprint_level_follows_the_pixel_cone() {
        // 256 x 128 x 128 extent: the finest voxel is 1/256 of a world unit.
        let cam = Camera::default();
        let f = Footprint::new(&cam, &space(), 512, 0.0);
        let pixel_at = |t: f64| 2.0 * t * (35f64.to_radians() / 2.0).tan() / 512.0;
        for t in [0.5f32, 1.0, 2.2, 3.7] {
            let want = (pixel_at(t as f64) * 256.0).log2() - 1.0;
            assert!(
                (f.level(t) as f64 - want).abs() < 1e-4,
                "t {t}: {} vs {want}",
                f.level(t)
            );
        }
        // Twice as far, one level coarser; a bias shifts it.
        assert!((f.level(4.0) - f.level(2.0) - 1.0).abs() < 1e-5);
        let b = Footprint::new(&cam, &space(), 512, -1.5);
        assert!((b.level(2.0) - f.level(2.0) + 1.5).abs() < 1e-5);
        // Half the rays per side: one level coarser.
        let h = Footprint::new(&cam, &space(), 256, 0.0);
        assert!((h.level(2.0) - f.level(2.0) - 1.0).abs() < 1e-5);
    }

    #[test]
    fn the_orthographic_footprint_is_constant() {
        let cam = Camera {
            projection: Projection::Orthographic,
            ..Camera::default()
        };
        let f = Footprint::new(&cam, &space(), 512, 0.0);
        // The view's half height at the target is distance * tan(fov/2).
        let pixel = 2.0 * 2.2 * (35f64.to_radians() / 2.0).tan() / 512.0;
        for t in [0.1f32, 1.0, 5.0] {
            assert!((f.level(t) as f64 - (pixel * 256.0).log2() + 1.0).abs() < 1e-4);
        }
    }
}
