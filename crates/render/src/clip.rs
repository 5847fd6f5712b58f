//! Clipping: an axis-aligned crop box in level-0 index space and up to [`MAX_CLIP_PLANES`]
//! half-spaces in world space. Both are convex, so the visible part of each ray is one interval
//! `[v0, v1]` inside its volume interval `[t0, t1]`; it is set once per ray (`Packet::v0/v1`)
//! and the traversal reads it, so a node outside it is never visited, sampled or counted. The
//! sample grid stays anchored at `t0`: clipping removes samples, it never moves them.

use crate::error::RenderError;
use crate::packet::Packet;
use crate::space::Space;
use serde::Serialize;

/// The most clip planes a frame takes.
pub const MAX_CLIP_PLANES: usize = 6;

/// What of the volume a frame shows (default: all of it).
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Clip {
    /// Keep only `lo <= p <= hi` per axis, `p` in level-0 index space (voxel units, voxel
    /// (x, y, z) at the integer point): `[[x0, y0, z0], [x1, y1, z1]]`.
    pub crop: Option<[[f64; 3]; 2]>,
    /// Half-spaces `n . p + d >= 0` that are kept, `[nx, ny, nz, d]` with `p` in world space
    /// (DESIGN.md: the volume centred at the origin, longest edge 1), so `d = 0` cuts through
    /// the centre. The normal need not be unit length.
    pub planes: Vec<[f64; 4]>,
}

impl Clip {
    /// True when nothing is clipped.
    pub fn is_none(&self) -> bool {
        self.crop.is_none() && self.planes.is_empty()
    }

    /// Check the values: a crop box with `lo < hi` on every axis, at most
    /// [`MAX_CLIP_PLANES`] planes with a finite non-zero normal.
    pub fn check(&self) -> Result<(), RenderError> {
        let bad = |s: String| Err(RenderError::Invalid(s));
        if let Some([lo, hi]) = self.crop {
            if lo.iter().chain(&hi).any(|v| !v.is_finite()) {
                return bad(format!("crop box {lo:?}..{hi:?} must be finite"));
            }
            if (0..3).any(|a| lo[a] >= hi[a]) {
                return bad(format!(
                    "crop box {lo:?}..{hi:?} is empty: each low corner must be below its high corner"
                ));
            }
        }
        if self.planes.len() > MAX_CLIP_PLANES {
            return bad(format!(
                "{} clip planes given, at most {MAX_CLIP_PLANES} are allowed",
                self.planes.len()
            ));
        }
        for p in &self.planes {
            if p.iter().any(|v| !v.is_finite()) || p[..3].iter().all(|&v| v == 0.0) {
                return bad(format!(
                    "clip plane {p:?} needs a finite, non-zero normal and a finite d"
                ));
            }
        }
        Ok(())
    }
}

/// A frame's clip in index space: the crop box and the planes `n . p + d >= 0` with `p` in
/// level-0 index space.
#[derive(Debug, Clone)]
pub(crate) struct IndexClip {
    crop: Option<([f32; 3], [f32; 3])>,
    planes: Vec<([f32; 3], f32)>,
}

impl IndexClip {
    /// Resolve `clip` for a volume of world/index mapping `space`.
    pub fn new(clip: &Clip, space: &Space) -> IndexClip {
        // world = (index * spacing - half) / max_extent, so n . world + d is linear in index.
        let planes = clip
            .planes
            .iter()
            .map(|p| {
                if let Some(ob) = &space.oblique {
                    // world = lin * index + off: n . world + d = (lin^T n) . index + n . off + d.
                    let (lin, off) = &ob.world_from_index;
                    let n: [f64; 3] = std::array::from_fn(|k| (0..3).map(|r| lin[r][k] * p[r]).sum());
                    let d = p[3] + (0..3).map(|r| p[r] * off[r]).sum::<f64>();
                    return (n.map(|v| v as f32), d as f32);
                }
                let n: [f64; 3] = std::array::from_fn(|a| p[a] * space.spacing[a] / space.max_extent.max(1e-300));
                let d = p[3]
                    - (0..3)
                        .map(|a| p[a] * space.half[a] / space.max_extent.max(1e-300))
                        .sum::<f64>();
                (n.map(|v| v as f32), d as f32)
            })
            .collect();
        IndexClip {
            crop: clip.crop.map(|[lo, hi]| (lo.map(|v| v as f32), hi.map(|v| v as f32))),
            planes,
        }
    }

    /// True when nothing is clipped.
    pub fn is_none(&self) -> bool {
        self.crop.is_none() && self.planes.is_empty()
    }

    /// Whether the clip keeps some of the index-space box `[lo, hi]` (false only when the crop
    /// box or a plane removes all of it).
    pub fn keeps_some_of(&self, lo: [f64; 3], hi: [f64; 3]) -> bool {
        if let Some((clo, chi)) = self.crop {
            if (0..3).any(|a| hi[a] < clo[a] as f64 || lo[a] > chi[a] as f64) {
                return false;
            }
        }
        self.planes.iter().all(|&(n, c)| {
            // The box's corner furthest along the plane's normal.
            let far: f64 = (0..3)
                .map(|a| n[a] as f64 * if n[a] > 0.0 { hi[a] } else { lo[a] })
                .sum();
            far + c as f64 >= -1e-6 * (1.0 + (c as f64).abs())
        })
    }

    /// Narrow lane `i`'s visible interval `[v0, v1]`.
    pub fn apply<const N: usize>(&self, pk: &mut Packet<N>, i: usize) {
        let o: [f32; 3] = std::array::from_fn(|a| pk.o[a][i]);
        let d: [f32; 3] = std::array::from_fn(|a| pk.d[a][i]);
        let (mut v0, mut v1) = (pk.v0[i], pk.v1[i]);
        if let Some((lo, hi)) = self.crop {
            // Slabs, as for the volume box (`Packet::set` nudged zero direction components).
            for a in 0..3 {
                let (p, q) = ((lo[a] - o[a]) * pk.inv[a][i], (hi[a] - o[a]) * pk.inv[a][i]);
                v0 = v0.max(p.min(q));
                v1 = v1.min(p.max(q));
            }
        }
        for &(n, c) in &self.planes {
            // n . (o + t d) + c = s0 + t ds >= 0.
            let s0 = n[0] * o[0] + n[1] * o[1] + n[2] * o[2] + c;
            let ds = n[0] * d[0] + n[1] * d[1] + n[2] * d[2];
            if ds > 0.0 {
                v0 = v0.max(-s0 / ds);
            } else if ds < 0.0 {
                v1 = v1.min(-s0 / ds);
            } else if s0 < 0.0 {
                v1 = v0;
            }
        }
        if v1 <= v0 {
            v1 = v0;
        }
        pk.v0[i] = v0;
        pk.v1[i] = v1;
    }
}
