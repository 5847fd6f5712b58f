//! Gradient shading: central-difference gradients at the level being sampled, Blinn-Phong with a
//! headlight, and the scalar shaded DVR brick loop (one ray at a time: the scalar renderer, the
//! portable instruction set and tiny bricks run it; the vector kernels shade through the same
//! gradient rule in `kernel.rs`, with fused multiply-adds, so pictures agree to float rounding).
//!
//! Gradients never need a wider brick border: a sample whose six neighbours (one level-`l` voxel
//! away) lie inside its brick reads them from that brick, and one near a brick face reads them
//! through the volume's level sampler ([`TreeVolume::sample`]), which finds the neighbouring brick
//! in O(1). Both read the same stored voxels, so the gradient is continuous across bricks.

use crate::frame::Frame;
use crate::gradient::WorldAxes;
use crate::kernel::{ray_with, BrickArgs, Ray, Sampler};
use crate::packet::{composite, Packet};
use voxcast_format::Voxel;
use voxcast_volume::TreeVolume;

pub use crate::settings::{Shading, GRADIENT_OPACITY_REF};

/// [`crate::gradient::gradient_at`] at brick-local point `q` (level-0 `p`) of the brick `s`:
/// per component, [`gradient_axis`] with the neighbours inside the brick sampled from it.
#[inline]
fn gradient_in<T: Voxel>(
    vol: &TreeVolume,
    s: &Sampler<'_, T>,
    edge: f32,
    l: usize,
    q: [f32; 3],
    p: [f32; 3],
) -> [f32; 3] {
    std::array::from_fn(|a| {
        gradient_axis::<T>(vol, edge, l, q, p, a, |k| {
            let mut qn = q;
            qn[a] += if k == 0 { -1.0 } else { 1.0 };
            s.sample(qn)
        })
    })
}

/// Gradient component `a` by central differences at brick-local point `q` (level-0 `p`): each
/// neighbour inside the brick from `inside(side)` (0: the lower neighbour, 1: the upper), one
/// across a brick face (or both, in a brick of under three voxels, or at a NaN position) through
/// the level sampler, which finds the next brick.
#[inline]
pub(crate) fn gradient_axis<T: Voxel>(
    vol: &TreeVolume,
    edge: f32,
    l: usize,
    q: [f32; 3],
    p: [f32; 3],
    a: usize,
    inside: impl Fn(usize) -> f32,
) -> f32 {
    let step = (1u64 << l) as f32;
    let at = |k: usize| {
        let side = if k == 0 { -1.0 } else { 1.0 };
        let qn = q[a] + side;
        if qn >= 0.0 && qn <= edge - 1.0 {
            inside(k)
        } else {
            let mut pn = p;
            pn[a] += side * step;
            vol.sample::<T>(l, pn)
        }
    };
    (at(1) - at(0)) / (2.0 * step)
}

/// The shaded DVR brick loop for the lanes of `mask`: the scalar kernel's grid and compositing,
/// with each sample's colour shaded by its gradient and (optionally) its extinction scaled by
/// the gradient magnitude. Returns the samples taken (gradient reads not counted).
#[allow(clippy::too_many_arguments)]
pub(crate) fn rays<T: Voxel, const N: usize>(
    f: &Frame,
    a: &BrickArgs<'_, T>,
    l: usize,
    pk: &mut Packet<N>,
    ta: &[f32; N],
    tb: &[f32; N],
    mut mask: u64,
) -> u64 {
    let Some(shading) = f.settings.shading else {
        return 0;
    };
    let s = Sampler::new(a.brick, a.edge, f.ix_fits, a.tables.nearest());
    let axes = WorldAxes::of(f.vol);
    let tables = a.tables;
    let pre = tables.preintegrated();
    let g_ref = (GRADIENT_OPACITY_REF as f64 * (tables.hi - tables.lo)) as f32;
    let edge = a.edge as f32;
    let mut samples = 0u64;
    while mask != 0 {
        let i = mask.trailing_zeros() as usize;
        mask &= mask - 1;
        let o: [f32; 3] = std::array::from_fn(|ax| pk.o[ax][i]);
        let d: [f32; 3] = std::array::from_fn(|ax| pk.d[ax][i]);
        let view = axes.direction(d);
        // One shaded step ending at `t` (brick-local `q`) with TF entry `e` over length `len`.
        let step = |t: f32, q: [f32; 3], e: [f32; 4], len: f32, c: &mut [f32; 3], trans: &mut f32| {
            // A step without extinction composites nothing, whatever its colour: no gradient.
            let lit = e[0] > 0.0;
            if !lit {
                return composite(c, trans, e, len);
            }
            let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
            let g = gradient_in::<T>(f.vol, &s, edge, l, q, p);
            let mut sigma = e[0];
            if shading.gradient_opacity {
                let m = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
                sigma *= (m / g_ref).min(1.0);
            }
            let col = shading.apply([e[1], e[2], e[3]], axes.gradient(g), view);
            composite(c, trans, [sigma, col[0], col[1], col[2]], len);
        };
        let mut c = [pk.c[0][i], pk.c[1][i], pk.c[2][i]];
        let r = Ray {
            o,
            d,
            t0: pk.t0[i],
            ta: ta[i],
            tb: tb[i],
            c: &mut c,
            trans: &mut pk.trans[i],
        };
        samples += if pre {
            ray_with::<T, true>(a, &s, r, step)
        } else {
            ray_with::<T, false>(a, &s, r, step)
        };
        for ax in 0..3 {
            pk.c[ax][i] = c[ax];
        }
    }
    samples
}
