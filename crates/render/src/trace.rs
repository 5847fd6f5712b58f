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

use crate::clip::IndexClip;
use crate::cone::TileCone;
use crate::frame::Frame;
use crate::kernel::{self, BrickArgs};
use crate::lanes::{exp_neg, Isa};
use crate::packet::{composite, grid, Counters, NodeSet, Packet};
use crate::settings::{Lod, LodRule};
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_imports))]
use voxcast_format::{DType, Voxel};
use voxcast_volume::Brick;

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
pub(crate) fn stays(f: &Frame, l: usize, trans: f32, t: f32, err: f32) -> bool {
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

/// The extinction change per world length that a value error `e` (a node's stored RMS or maximum
/// error) can cause through the TF over the node's value range: the TF's change rate there times
/// the error in key units.
#[inline]
pub(crate) fn node_error_rate(f: &Frame, node: &voxcast_format::Node, e: f32) -> f32 {
    if f.tables.nearest() {
        // A label brick's errors are shares of voxels whose id changed (err_rms^2 the share,
        // err_max 1 when any did): that share of its optics is wrong (docs/format.md section 6b).
        return e * e * f.tables.max_sigma(node.range_min, node.range_max);
    }
    let r = f.tables.change_rate(node.range_min, node.range_max) * e * f.inv_range;
    if r.is_finite() {
        r
    } else {
        f32::MAX
    }
}

/// The relative error of a coarse node's optical properties: the extinction (and emitted
/// colour) change its stored error can cause, against the largest extinction there (at most 1).
#[inline]
pub(crate) fn relative_error(rate: f32, sigma_max: f32) -> f32 {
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
pub(crate) fn node_error(rel: f32, sigma_max: f32, trans: f32, len: f32) -> f32 {
    trans * (1.0 - exp_neg(sigma_max * len.max(0.0))) * rel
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
    let node = f.vol.node(node_index);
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
    // may weigh each lane's expected error (the stored error seen through the TF). Staying
    // coarser than the opacity and footprint rules ask is decided on the maximum error, a bound:
    // the RMS over a coarse brick is small when small objects are lost in it, and would let a
    // ray skip them. The fidelity estimate keeps the RMS (its calibration is on it).
    let mut here = 0u64;
    let (rel, rel_max, sigma_max) = if l > 0 {
        let sigma = f.tables.max_sigma(node.range_min, node.range_max);
        (
            relative_error(node_error_rate(f, node, node.err_rms), sigma),
            relative_error(node_error_rate(f, node, node.err_max), sigma),
            sigma,
        )
    } else {
        (0.0, 0.0, 0.0)
    };
    for i in 0..N {
        if active >> i & 1 == 0 {
            continue;
        }
        if l == 0 {
            here |= 1 << i;
            continue;
        }
        let err = node_error(rel_max, sigma_max, pk.trans[i], tb[i] - ta[i]);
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
            f.touch(node_index);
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
    let n = if let Some(shading) = f.settings.shading {
        if f.tables.preintegrated() {
            shaded_lanes::<T, N, W, true>(f, &args, shading, l, pk, ta, tb, mask)
        } else {
            shaded_lanes::<T, N, W, false>(f, &args, shading, l, pk, ta, tb, mask)
        }
    } else if f.tables.preintegrated() {
        brick_lanes::<T, N, W, true>(f, &args, pk, ta, tb, mask)
    } else {
        brick_lanes::<T, N, W, false>(f, &args, pk, ta, tb, mask)
    };
    cn.samples += n;
    cn.level_samples[l] += n;
}

/// Dispatch one brick's shaded lanes to the vector kernels where the frame's instruction set and
/// `W` allow them (as [`brick_lanes`]), else to `shade::rays` one ray at a time.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn shaded_lanes<T: Voxel, const N: usize, const W: usize, const PRE: bool>(
    f: &Frame,
    args: &BrickArgs<'_, T>,
    shading: crate::settings::Shading,
    l: usize,
    pk: &mut Packet<N>,
    ta: &[f32; N],
    tb: &[f32; N],
    mask: u64,
) -> u64 {
    #[cfg(target_arch = "x86_64")]
    if !kernel::tiny(args) {
        let sa = kernel::ShadeArgs {
            vol: f.vol,
            level: l,
            shading,
            axes: crate::gradient::WorldAxes::of(f.vol),
            g_ref: (crate::settings::GRADIENT_OPACITY_REF as f64 * (f.tables.hi - f.tables.lo)) as f32,
        };
        let vector =
            |pk: &mut Packet<N>, run: &dyn Fn(&mut Packet<N>, usize, u64) -> u64| by_vector::<N, W>(pk, mask, run);
        match f.isa {
            // SAFETY (both arms): the frame picked this instruction set only after detecting it
            // at run time (a forced setting is capped by `Isa::capped`); the brick is not tiny.
            Isa::Avx512 if W == 16 && N.is_multiple_of(16) => {
                return vector(pk, &|pk, base, m| unsafe {
                    kernel::shaded_lanes_avx512::<T, N, PRE>(args, &sa, pk, base, ta, tb, m)
                })
            }
            Isa::Avx512 | Isa::Avx2 if W == 8 && N.is_multiple_of(8) && T::DTYPE != DType::U32 => {
                return vector(pk, &|pk, base, m| unsafe {
                    kernel::shaded_lanes_avx2::<T, N, PRE>(args, &sa, pk, base, ta, tb, m)
                })
            }
            _ => {}
        }
    }
    let _ = shading;
    crate::shade::rays::<T, N>(f, args, l, pk, ta, tb, mask)
}

/// Run `run` on each `W`-lane group of the packet's `N` lanes that has a lane set in `mask`
/// (with the group's base lane and its part of the mask); the sum of what it returns.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn by_vector<const N: usize, const W: usize>(
    pk: &mut Packet<N>,
    mask: u64,
    run: &dyn Fn(&mut Packet<N>, usize, u64) -> u64,
) -> u64 {
    let mut n = 0;
    for base in (0..N).step_by(W) {
        let m = (mask >> base) & (u64::MAX >> (64 - W));
        if m != 0 {
            n += run(pk, base, m);
        }
    }
    n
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
        let vector =
            |pk: &mut Packet<N>, run: &dyn Fn(&mut Packet<N>, usize, u64) -> u64| by_vector::<N, W>(pk, mask, run);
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

/// The collect pass: the traversal without rays, for a tile of them at once, assuming every ray
/// stays fully transparent (so it never terminates early and, with `--quality`, wants level 0).
/// Collects into `set` the stored bricks of nodes that meet the tile's `cone` and that `clip`
/// keeps some of: every brick the tile's rays could touch (and some beside them, at the tile's
/// edges), an upper bound of what the frame reads.
pub(crate) fn collect(f: &Frame, cone: &TileCone, clip: &IndexClip, l: usize, b: [u64; 3], set: &NodeSet) {
    let g = f.vol.geometry();
    let node_index = g.node_index(l, b) as usize;
    let node = f.vol.node(node_index);
    let (lo, hi) = g.brick_box(l, b);
    let (lo, hi) = (lo.map(|v| v as f64), hi.map(|v| v as f64));
    if !cone.may_meet(lo, hi)
        || !clip.keeps_some_of(lo, hi)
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
        if let Some(child) = g.child(l, b, c) {
            collect(f, cone, clip, l - 1, child, set);
        }
    }
}
