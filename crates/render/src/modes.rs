//! The projection modes beside DVR: maximum and minimum intensity projection and isosurfaces.
//!
//! Each ray runs alone (one lane at a time: every renderer shares this code, so they draw the
//! same picture) through the octree front to back, down to the mode's level (0, or `Lod::Level`),
//! sampling on the same grid `t0 + k*h` as DVR. The octree's min/max make skipping exact:
//!
//! * MIP skips a node whose `range_max` is at most the ray's maximum so far, or whose values
//!   and everything below them are invisible for the TF; MinIP is symmetric.
//! * Iso skips a node whose `[range_min, range_max]` excludes the iso value. A node is sampled
//!   at its interval's end points as well as at the grid points inside, so a crossing inside a
//!   node is found inside that node; it is then refined by bisection and shaded.

use crate::frame::Frame;
use crate::gradient::{gradient_at, WorldAxes};
use crate::kernel::Sampler;
use crate::packet::{grid, Counters, Packet};
use crate::settings::Lod;
pub use crate::settings::Mode;
use voxcast_format::Voxel;

/// Bisection steps refining an isosurface crossing (the bracket shrinks 2^-10 of a step).
const ISO_REFINE: usize = 10;

/// The state of one ray.
enum Lane {
    /// The extreme so far (`None`: no sample yet).
    Extreme(Option<f32>),
    /// The first crossing found (`t` along the ray).
    Iso(Option<f32>),
}

/// Trace the live lanes of a packet in the frame's (non-DVR) mode, one lane at a time, leaving
/// colour and transmittance in the packet so the caller composites the background as in DVR.
pub(crate) fn trace<T: Voxel, const N: usize>(f: &Frame, pk: &mut Packet<N>, cn: &mut Counters) {
    let level = match f.settings.lod {
        Lod::Level(l) => l.min(f.top),
        _ => 0,
    };
    let mut live = pk.live_mask();
    while live != 0 {
        let i = live.trailing_zeros() as usize;
        live &= live - 1;
        let mut lane = match f.settings.mode {
            Mode::Iso(_) => Lane::Iso(None),
            _ => Lane::Extreme(None),
        };
        let cx = Cx { f, level, lane: i };
        cx.visit::<T, N>(pk, f.top, [0; 3], pk.sign(i), &mut lane, cn);
        finish::<T, N>(f, pk, i, level, &lane);
    }
}

struct Cx<'a, 'b> {
    f: &'a Frame<'b>,
    level: usize,
    lane: usize,
}

impl Cx<'_, '_> {
    /// True when the node with subtree range `[lo, hi]` cannot change the lane's result.
    fn can_skip(&self, lane: &Lane, lo: f64, hi: f64) -> bool {
        let t = self.f.tables;
        match (self.f.settings.mode, lane) {
            (_, Lane::Iso(Some(_))) => true,
            (Mode::Iso(v), _) => (v as f64) < lo || (v as f64) > hi,
            // Below its maximum nothing here can raise the ray's maximum; and when the TF is zero
            // at and below this node's maximum, the ray's maximum is either elsewhere or
            // invisible either way.
            (Mode::Mip, Lane::Extreme(m)) => m.is_some_and(|m| hi <= m as f64) || t.max_sigma(f64::MIN, hi) == 0.0,
            (Mode::MinIp, Lane::Extreme(m)) => m.is_some_and(|m| lo >= m as f64) || t.max_sigma(lo, f64::MAX) == 0.0,
            _ => false,
        }
    }

    fn visit<T: Voxel, const N: usize>(
        &self,
        pk: &Packet<N>,
        l: usize,
        b: [u64; 3],
        sign: u8,
        lane: &mut Lane,
        cn: &mut Counters,
    ) {
        let f = self.f;
        let g = f.vol.geometry();
        let node_index = g.node_index(l, b) as usize;
        let node = f.vol.node(node_index);
        let (lo, hi) = g.brick_box(l, b);
        let (lo, hi) = (lo.map(|v| v as f32), hi.map(|v| v as f32));
        let (ta, tb) = pk.interval(self.lane, lo, hi);
        if ta >= tb || ta.is_nan() || tb.is_nan() || matches!(lane, Lane::Iso(Some(_))) {
            return;
        }
        if f.settings.skip_empty && self.can_skip(lane, node.range_min, node.range_max) {
            cn.skipped += 1;
            return;
        }
        if l > self.level {
            // Front to back: the octant nearest the ray origin first.
            for c in 0..8u8 {
                if let Some(child) = g.child(l, b, c ^ sign) {
                    self.visit::<T, N>(pk, l - 1, child, sign, lane, cn);
                }
            }
            return;
        }
        // Sample this node's brick.
        if !node.is_constant() {
            f.touch(node_index);
        }
        let s = Sampler::new(
            f.vol.brick::<T>(node_index),
            g.brick() as usize,
            f.ix_fits,
            f.tables.nearest(),
        );
        let i = self.lane;
        let inv_scale = 1.0 / (1u64 << l) as f32;
        let bo: [f32; 3] = std::array::from_fn(|ax| (pk.o[ax][i] - lo[ax]) * inv_scale);
        let bd: [f32; 3] = std::array::from_fn(|ax| pk.d[ax][i] * inv_scale);
        let at = |t: f32| s.sample([bo[0] + t * bd[0], bo[1] + t * bd[1], bo[2] + t * bd[2]]);
        let h = if f.settings.level_step {
            f.dt * (1u64 << l) as f32
        } else {
            f.dt
        };
        let (first, n) = grid(pk.t0[i], h, ta, tb);
        let mut samples = 0u64;
        match (f.settings.mode, lane) {
            (Mode::Iso(iso), Lane::Iso(hit)) => {
                // The node's end points and the grid points between them.
                let mut tp = ta;
                let mut fp = at(ta) - iso;
                samples += 1;
                if fp == 0.0 {
                    *hit = Some(ta);
                }
                let mut k = 0.0;
                while hit.is_none() {
                    let t = if k < n { first + k * h } else { tb };
                    k += 1.0;
                    if t <= tp && t < tb {
                        continue;
                    }
                    let fc = at(t) - iso;
                    samples += 1;
                    if fc == 0.0 || (fc < 0.0) != (fp < 0.0) {
                        *hit = Some(refine(&at, iso, (tp, fp), t, &mut samples));
                    }
                    if t >= tb {
                        break;
                    }
                    (tp, fp) = (t, fc);
                }
            }
            (mode, Lane::Extreme(m)) => {
                let max = mode == Mode::Mip;
                for k in 0..n as u64 {
                    let v = at(first + k as f32 * h);
                    // NaN samples never win.
                    if v.is_nan() {
                        continue;
                    }
                    *m = Some(match *m {
                        None => v,
                        Some(x) if max => x.max(v),
                        Some(x) => x.min(v),
                    });
                }
                samples += n as u64;
            }
            _ => {}
        }
        cn.samples += samples;
        cn.level_samples[l] += samples;
    }
}

/// Bisect the bracket `[tp, t]` (values `fp` at `tp`, opposite sign or zero at `t`) of
/// `at(t) - iso`.
fn refine(at: &impl Fn(f32) -> f32, iso: f32, (mut a, fa): (f32, f32), mut b: f32, samples: &mut u64) -> f32 {
    for _ in 0..ISO_REFINE {
        let m = 0.5 * (a + b);
        let fm = at(m) - iso;
        *samples += 1;
        if fm != 0.0 && (fm < 0.0) == (fa < 0.0) {
            a = m;
        } else {
            b = m;
        }
    }
    0.5 * (a + b)
}

/// Write lane `i`'s colour and transmittance for its result.
fn finish<T: Voxel, const N: usize>(f: &Frame, pk: &mut Packet<N>, i: usize, level: usize, lane: &Lane) {
    let (c, trans) = match *lane {
        // The TF at the extreme value, as a slab of world length 1 (the volume's longest edge).
        Lane::Extreme(Some(v)) => {
            let e = f.tables.point(v);
            let a = 1.0 - (-e[0]).exp();
            ([a * e[1], a * e[2], a * e[3]], 1.0 - a)
        }
        Lane::Iso(Some(t)) => {
            let Mode::Iso(iso) = f.settings.mode else {
                return;
            };
            let e = f.tables.point(iso);
            let mut col = [e[1], e[2], e[3]];
            if col.iter().all(|&v| v < 1e-3) {
                col = [1.0; 3];
            }
            let p: [f32; 3] = std::array::from_fn(|a| pk.o[a][i] + t * pk.d[a][i]);
            let d: [f32; 3] = std::array::from_fn(|a| pk.d[a][i]);
            let axes = WorldAxes::of(f.vol);
            let g = gradient_at::<T>(f.vol, level, p);
            let shading = f.settings.shading.unwrap_or_default();
            (shading.apply(col, axes.gradient(g), axes.direction(d)), 0.0)
        }
        _ => ([0.0; 3], 1.0),
    };
    for a in 0..3 {
        pk.c[a][i] = c[a];
    }
    pk.trans[i] = trans;
}
