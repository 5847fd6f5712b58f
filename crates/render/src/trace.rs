//! The tree integrator: recursive front-to-back octree traversal of a packet of rays
//! (1 lane = scalar, 8 or 16 = SIMD, 64 = an 8x8 packlet), with empty-space skipping,
//! analytic homogeneous regions, early ray termination and per-ray level of detail.
//!
//! Sampling along a ray follows one rule everywhere, so every path gives the same picture:
//! the ray's sample grid is `t0 + k*h` from its entry `t0` into the volume box, with `h` the
//! world step (times 2^l in a level-l brick when level steps are on). Point-sampled, each grid
//! point inside a node contributes one step of length `h`. Pre-integrated, a node's interval
//! `[ta, tb]` is cut at the grid points into segments, the first starting at `ta` and the last
//! ending at `tb`: a segment never crosses a node boundary, so it always reads one brick, and
//! skipping a node whose TF is zero on its value range is exact (the pre-integration segment
//! restarts at the next node's entry).

use crate::budget::BudgetState;
use crate::kernel::{self, BrickArgs};
use crate::lanes::{exp_neg, Isa};
use crate::transfer::TfTables;
use crate::{Lod, LodRule, RenderSettings};
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_imports))]
use voxcast_format::{DType, Voxel};
use voxcast_volume::{Brick, TreeVolume};

/// Per-thread counters, merged into [`crate::RenderStats`].
#[derive(Debug, Clone, Default)]
pub(crate) struct Counters {
    pub samples: u64,
    pub level_samples: Vec<u64>,
    pub skipped: u64,
    pub homogeneous: u64,
    /// Per level: opacity spent there, summed over rays.
    pub level_opacity: Vec<f64>,
    /// Sum over rays of the squared error estimate (see [`crate::fidelity`]).
    pub err2: f64,
}

impl Counters {
    pub fn new(levels: usize) -> Counters {
        Counters {
            level_samples: vec![0; levels],
            level_opacity: vec![0.0; levels],
            ..Default::default()
        }
    }
    pub fn merge(&mut self, o: &Counters) {
        self.samples += o.samples;
        for (a, b) in self.level_samples.iter_mut().zip(&o.level_samples) {
            *a += b;
        }
        self.skipped += o.skipped;
        self.homogeneous += o.homogeneous;
        for (a, b) in self.level_opacity.iter_mut().zip(&o.level_opacity) {
            *a += b;
        }
        self.err2 += o.err2;
    }
}

pub(crate) use crate::sparse::NodeSet;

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
    pub fn new(camera: &crate::Camera, space: &crate::Space, rays_high: u32, bias: f32) -> Footprint {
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
            crate::Projection::Perspective => Footprint {
                base: per_t.log2() as f32 - 1.0 + bias,
                perspective: true,
            },
            crate::Projection::Orthographic => {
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

/// A packet of `N` rays in index space; `t` is world length along the ray.
pub(crate) struct Packet<const N: usize> {
    pub o: [[f32; N]; 3],
    pub d: [[f32; N]; 3],
    pub inv: [[f32; N]; 3],
    /// Entry into and exit from the volume box (the grid anchor is `t0`).
    pub t0: [f32; N],
    pub t1: [f32; N],
    /// The visible part `[v0, v1]` of `[t0, t1]`: clipping narrows it, traversal reads it.
    pub v0: [f32; N],
    pub v1: [f32; N],
    pub c: [[f32; N]; 3],
    pub trans: [f32; N],
    /// The ray's error estimate: opacity spent at coarse levels times the value spread of the
    /// finer data there (see [`crate::fidelity`]).
    pub err: [f32; N],
}

impl<const N: usize> Packet<N> {
    pub fn new() -> Self {
        Packet {
            o: [[0.0; N]; 3],
            d: [[0.0; N]; 3],
            inv: [[0.0; N]; 3],
            t0: [0.0; N],
            t1: [-1.0; N],
            v0: [0.0; N],
            v1: [-1.0; N],
            c: [[0.0; N]; 3],
            trans: [1.0; N],
            err: [0.0; N],
        }
    }

    /// Set lane `i` from an index-space ray and clip it against the box `[0, hi]`.
    pub fn set(&mut self, i: usize, o: [f32; 3], d: [f32; 3], hi: [f32; 3]) {
        let mut t0 = 0f32;
        let mut t1 = f32::INFINITY;
        for a in 0..3 {
            // Nudge zero components so slabs never compute 0 * inf.
            let da = if d[a].abs() < 1e-20 {
                1e-20f32.copysign(d[a])
            } else {
                d[a]
            };
            let inv = 1.0 / da;
            self.o[a][i] = o[a];
            self.d[a][i] = da;
            self.inv[a][i] = inv;
            let (p, q) = ((0.0 - o[a]) * inv, (hi[a] - o[a]) * inv);
            t0 = t0.max(p.min(q));
            t1 = t1.min(p.max(q));
        }
        self.t0[i] = t0;
        self.t1[i] = t1;
        self.v0[i] = t0;
        self.v1[i] = t1;
    }

    /// Lane `i`'s interval inside box `[lo, hi]`, within its visible part (slab test).
    #[inline(always)]
    pub fn interval(&self, i: usize, lo: [f32; 3], hi: [f32; 3]) -> (f32, f32) {
        let (mut a, mut b) = (self.v0[i], self.v1[i]);
        for ax in 0..3 {
            let p = (lo[ax] - self.o[ax][i]) * self.inv[ax][i];
            let q = (hi[ax] - self.o[ax][i]) * self.inv[ax][i];
            a = a.max(p.min(q));
            b = b.min(p.max(q));
        }
        (a, b)
    }

    /// Lanes whose visible part is not empty.
    pub fn live_mask(&self) -> u64 {
        (0..N).filter(|&i| self.v0[i] < self.v1[i]).fold(0, |m, i| m | 1 << i)
    }

    /// The direction-sign octant of lane `i` (bit a set when component a is negative).
    pub fn sign(&self, i: usize) -> u8 {
        (0..3).fold(0, |s, a| s | (((self.d[a][i] < 0.0) as u8) << a))
    }
}

/// Interval of each lane of `mask` inside box `[lo, hi]`, clipped to the lane's visible part.
#[inline(always)]
fn intervals<const N: usize>(
    pk: &Packet<N>,
    lo: [f32; 3],
    hi: [f32; 3],
    mask: u64,
    ta: &mut [f32; N],
    tb: &mut [f32; N],
) -> u64 {
    let mut active = 0u64;
    for i in 0..N {
        let (a, b) = pk.interval(i, lo, hi);
        ta[i] = a;
        tb[i] = b;
        if mask >> i & 1 != 0 && a < b {
            active |= 1 << i;
        }
    }
    active
}

/// Composite one step of extinction/colour `e` over world length `len` into lane `i`.
#[inline(always)]
pub(crate) fn composite(c: &mut [f32; 3], trans: &mut f32, e: [f32; 4], len: f32) {
    let a = 1.0 - exp_neg(e[0] * len);
    let w = *trans * a;
    c[0] += w * e[1];
    c[1] += w * e[2];
    c[2] += w * e[3];
    *trans -= w;
}

/// The level ray `i` wants at its current transmittance (equation 4.3 with q = 1/Q).
#[inline]
fn wanted_level(f: &Frame, trans: f32) -> usize {
    match f.settings.lod {
        Lod::Lossless => 0,
        Lod::Level(l) => l.min(f.top),
        Lod::Quality(_) => {
            let l = (-trans.max(1e-30).log2() * f.lod_scale).min(f.top as f32);
            l.max(0.0) as usize
        }
    }
}

/// Whether a lane entering a level-`l` node (`l > 0`) at distance `t` with transmittance
/// `trans` integrates the node's brick; `err` is the lane's estimated pixel error there (see
/// [`node_error`]).
#[inline]
fn stays(f: &Frame, l: usize, trans: f32, t: f32, err: f32) -> bool {
    match (f.settings.lod, f.settings.lod_rule) {
        (Lod::Quality(_), LodRule::Opacity) | (Lod::Lossless | Lod::Level(_), _) => wanted_level(f, trans) >= l,
        (Lod::Quality(_), LodRule::Footprint) => f.footprint.level(t).floor() >= l as f32,
        // The coarser of the opacity and footprint levels, or coarser still where the stored
        // error seen through the TF is small.
        (Lod::Quality(_), LodRule::Both) => {
            wanted_level(f, trans) >= l || f.footprint.level(t).floor() >= l as f32 || err <= f.lod_tau
        }
    }
}

/// The extinction change per world length that a node's stored RMS error can cause through the
/// TF (0 at level 0): the TF's change rate over the node's value range times the error in key
/// units.
#[inline]
fn node_error_rate(f: &Frame, node: &voxcast_format::Node) -> f32 {
    let r = f.tables.change_rate(node.range_min, node.range_max) * node.err_rms * f.inv_range;
    if r.is_finite() {
        r
    } else {
        f32::MAX
    }
}

/// The relative error of a coarse node's optical properties: the extinction (and emitted
/// colour) change its stored error can cause, against the largest extinction there (at most 1).
#[inline]
fn relative_error(rate: f32, sigma_max: f32) -> f32 {
    if sigma_max > 0.0 {
        (rate / sigma_max).min(1.0)
    } else {
        0.0
    }
}

/// A lane's expected pixel error from integrating a coarse node over `len` world units with
/// transmittance `trans`: the opacity it can spend there (at the node's largest extinction)
/// times the node's relative error.
#[inline]
fn node_error(rel: f32, sigma_max: f32, trans: f32, len: f32) -> f32 {
    trans * (1.0 - exp_neg(sigma_max * len.max(0.0))) * rel
}

/// Number of grid points `t0 + k h` (k >= 0 integer) in `[ta, tb)`, and the first of them.
#[inline(always)]
pub(crate) fn grid(t0: f32, h: f32, ta: f32, tb: f32) -> (f32, f32) {
    let k = ((ta - t0) / h).ceil().max(0.0);
    let mut first = t0 + k * h;
    if first < ta {
        first += h;
    }
    (first, ((tb - first) / h).ceil().max(0.0))
}

/// Traverse node (level `l`, brick `b`) with the lanes in `mask` (all sharing direction octant
/// `sign`), front to back.
pub(crate) fn visit<T: Voxel, const N: usize, const W: usize>(
    f: &Frame,
    pk: &mut Packet<N>,
    l: usize,
    b: [u64; 3],
    mask: u64,
    sign: u8,
    cn: &mut Counters,
) {
    let g = f.vol.geometry();
    let node_index = g.node_index(l, b) as usize;
    let node = &f.vol.nodes()[node_index];
    let (lo, hi) = g.brick_box(l, b);
    let (lo, hi) = (lo.map(|v| v as f32), hi.map(|v| v as f32));
    let thr = f.settings.termination;
    let mut ta = [0f32; N];
    let mut tb = [0f32; N];
    let mut active = intervals(pk, lo, hi, mask, &mut ta, &mut tb);
    for i in 0..N {
        if pk.trans[i] < thr {
            active &= !(1 << i);
        }
    }
    if active == 0 {
        return;
    }
    // Skip: the TF is zero on this node's value range, so nothing here can emit or absorb.
    if f.settings.skip_empty && f.tables.max_sigma(node.range_min, node.range_max) == 0.0 {
        cn.skipped += 1;
        return;
    }
    // Homogeneous subtree: one analytic step per lane.
    if f.settings.homogeneous && node.is_homogeneous() {
        cn.homogeneous += 1;
        homogeneous(f, pk, node.brick_min as f32, &ta, &tb, active);
        return;
    }
    // Which lanes integrate this brick and which need finer data; at a coarse level the rule
    // may weigh each lane's expected error (the stored error seen through the TF).
    let mut here = 0u64;
    let (rel, sigma_max) = if l > 0 {
        let sigma = f.tables.max_sigma(node.range_min, node.range_max);
        (relative_error(node_error_rate(f, node), sigma), sigma)
    } else {
        (0.0, 0.0)
    };
    for i in 0..N {
        if active >> i & 1 == 0 {
            continue;
        }
        if l == 0 {
            here |= 1 << i;
            continue;
        }
        let err = node_error(rel, sigma_max, pk.trans[i], tb[i] - ta[i]);
        if stays(f, l, pk.trans[i], ta[i], err) {
            here |= 1 << i;
        }
    }
    let mut finer = active & !here;
    // Under a budget, lanes go below this node only when it is refined; else they use this brick.
    if finer != 0 {
        if let Some(bs) = f.budget {
            let weight = (0..N).filter(|&i| finer >> i & 1 != 0).map(|i| pk.trans[i]).sum();
            if !bs.may_descend(f.vol, f.tables, l, b, node_index, weight) {
                here |= finer;
                finer = 0;
            }
        }
    }
    if here != 0 {
        let before = pk.trans;
        if f.settings.homogeneous && node.is_constant() {
            cn.homogeneous += 1;
            homogeneous(f, pk, node.brick_min as f32, &ta, &tb, here);
        } else {
            f.touched.insert(node_index);
            let origin = lo;
            let brick = f.vol.brick::<T>(node_index);
            integrate::<T, N, W>(f, pk, brick, origin, l, &ta, &tb, here, cn);
        }
        // Fidelity: the opacity spent here, and at a coarse level that opacity times the node's
        // relative error.
        let mut spent = 0f32;
        for i in 0..N {
            if here >> i & 1 != 0 {
                let d = before[i] - pk.trans[i];
                spent += d;
                pk.err[i] += d * rel;
            }
        }
        cn.level_opacity[l] += spent as f64;
    }
    if finer != 0 {
        // Front to back: the octant nearest the ray origin first.
        for c in 0..8u8 {
            if let Some(child) = g.child(l, b, c ^ sign) {
                visit::<T, N, W>(f, pk, l - 1, child, finer, sign, cn);
            }
        }
    }
}

/// Integrate a region of one value `v` over each lane's `[ta, tb]` in one step.
fn homogeneous<const N: usize>(f: &Frame, pk: &mut Packet<N>, v: f32, ta: &[f32; N], tb: &[f32; N], mask: u64) {
    let e = f.tables.step(v, v);
    for i in 0..N {
        if mask >> i & 1 == 0 {
            continue;
        }
        // Point-sampled, the stepped integral covers the grid points inside, each of length dt.
        let len = if f.tables.preintegrated() {
            tb[i] - ta[i]
        } else {
            grid(pk.t0[i], f.dt, ta[i], tb[i]).1 * f.dt
        };
        let mut c = [pk.c[0][i], pk.c[1][i], pk.c[2][i]];
        composite(&mut c, &mut pk.trans[i], e, len);
        for a in 0..3 {
            pk.c[a][i] = c[a];
        }
    }
}

/// Step the lanes of `mask` through one brick, `W` lanes at a time.
#[allow(clippy::too_many_arguments)]
fn integrate<T: Voxel, const N: usize, const W: usize>(
    f: &Frame,
    pk: &mut Packet<N>,
    brick: Brick<'_, T>,
    origin: [f32; 3],
    l: usize,
    ta: &[f32; N],
    tb: &[f32; N],
    mask: u64,
    cn: &mut Counters,
) {
    let h = if f.settings.level_step {
        f.dt * (1u64 << l) as f32
    } else {
        f.dt
    };
    let args = BrickArgs {
        brick,
        edge: f.vol.geometry().brick() as usize,
        origin,
        inv_scale: 1.0 / (1u64 << l) as f32,
        h,
        thr: f.settings.termination,
        tables: f.tables,
    };
    let n = if f.settings.shading.is_some() {
        crate::shade::rays::<T, N>(f, &args, l, pk, ta, tb, mask)
    } else if f.tables.preintegrated() {
        brick_lanes::<T, N, W, true>(f, &args, pk, ta, tb, mask)
    } else {
        brick_lanes::<T, N, W, false>(f, &args, pk, ta, tb, mask)
    };
    cn.samples += n;
    cn.level_samples[l] += n;
}

/// Dispatch one brick's lanes to the widest kernel the frame's instruction set and `W` allow.
#[inline(always)]
fn brick_lanes<T: Voxel, const N: usize, const W: usize, const PRE: bool>(
    f: &Frame,
    args: &BrickArgs<'_, T>,
    pk: &mut Packet<N>,
    ta: &[f32; N],
    tb: &[f32; N],
    mask: u64,
) -> u64 {
    #[cfg(target_arch = "x86_64")]
    {
        let vector = |pk: &mut Packet<N>, run: &dyn Fn(&mut Packet<N>, usize, u64) -> u64| {
            let mut n = 0;
            for base in (0..N).step_by(W) {
                let m = (mask >> base) & (u64::MAX >> (64 - W));
                if m != 0 {
                    n += run(pk, base, m);
                }
            }
            n
        };
        match f.isa {
            // SAFETY (all arms): the frame picked this instruction set only after detecting it
            // at run time (a forced setting is capped by `Isa::capped`).
            Isa::Avx512 if W == 16 && N.is_multiple_of(16) => {
                return vector(pk, &|pk, base, m| unsafe {
                    kernel::lanes_avx512::<T, N, PRE>(args, pk, base, ta, tb, m)
                })
            }
            Isa::Avx512 | Isa::Avx2 if W == 8 && N.is_multiple_of(8) && T::DTYPE != DType::U32 => {
                return vector(pk, &|pk, base, m| unsafe {
                    kernel::lanes_avx2::<T, N, PRE>(args, pk, base, ta, tb, m)
                })
            }
            Isa::Avx512 => return unsafe { kernel::rays_avx512::<T, N, PRE>(args, f.ix_fits, pk, ta, tb, mask) },
            Isa::Avx2 => return unsafe { kernel::rays_avx2::<T, N, PRE>(args, f.ix_fits, pk, ta, tb, mask) },
            Isa::Portable => {}
        }
    }
    kernel::rays::<T, N, PRE>(args, f.ix_fits, pk, ta, tb, mask)
}

/// Trace one packet from the top of the octree; the lanes are split by direction octant so each
/// group sees every node's children in a valid front-to-back order.
pub(crate) fn trace<T: Voxel, const N: usize, const W: usize>(f: &Frame, pk: &mut Packet<N>, cn: &mut Counters) {
    let live = pk.live_mask();
    let mut left = live;
    while left != 0 {
        let first = left.trailing_zeros() as usize;
        let sign = pk.sign(first);
        let group = (0..N)
            .filter(|&i| left >> i & 1 != 0 && pk.sign(i) == sign)
            .fold(0u64, |m, i| m | 1 << i);
        visit::<T, N, W>(f, pk, f.top, [0, 0, 0], group, sign, cn);
        left &= !group;
    }
}

/// The collect pass: the same traversal without sampling, assuming every ray stays fully
/// transparent (so it never terminates early and, with `--quality`, wants level 0). Collects the
/// stored bricks the rays could touch into `set`: an upper bound of what the frame reads.
pub(crate) fn collect<const N: usize>(
    f: &Frame,
    pk: &Packet<N>,
    l: usize,
    b: [u64; 3],
    mask: u64,
    sign: u8,
    set: &NodeSet,
) {
    let g = f.vol.geometry();
    let node_index = g.node_index(l, b) as usize;
    let node = &f.vol.nodes()[node_index];
    let (lo, hi) = g.brick_box(l, b);
    let mut ta = [0f32; N];
    let mut tb = [0f32; N];
    let active = intervals(pk, lo.map(|v| v as f32), hi.map(|v| v as f32), mask, &mut ta, &mut tb);
    if active == 0
        || (f.settings.skip_empty && f.tables.max_sigma(node.range_min, node.range_max) == 0.0)
        || (f.settings.homogeneous && node.is_homogeneous())
    {
        return;
    }
    if l == 0 || wanted_level(f, 1.0) >= l {
        if !node.is_constant() {
            set.insert(node_index);
        }
        return;
    }
    for c in 0..8u8 {
        if let Some(child) = g.child(l, b, c ^ sign) {
            collect(f, pk, l - 1, child, active, sign, set);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Camera, Projection, Space};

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
