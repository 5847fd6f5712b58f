//! The brick kernels: the inner loop of the tree integrator. Rays step through one brick on the
//! sample grid: trilinear sample, transfer-function lookup (pre-integrated or point-sampled),
//! `exp`, and front-to-back compositing.
//!
//! * [`ray`]: one ray, scalar, bounds checks hoisted to [`Sampler::new`]. The scalar renderer and
//!   the portable instruction set use it (the portable SIMD renderer runs it lane by lane: each
//!   lane's arithmetic is independent, so the picture is the same as in lockstep).
//! * `lanes`: 8 or 16 rays in lockstep, written once over `voxcast_volume::lanes::Lanes` (the
//!   one SIMD layer, which also holds the trilinear sample) and instantiated
//!   for AVX-512 (16 lanes, mask registers) and AVX2 (8 lanes, vector masks) inside
//!   `#[target_feature]` entry points, so every helper inlines into straight-line vector code.
//!   Table lookups are hardware gathers from the compact tables of [`TfTables`]; live lanes are
//!   a mask, and a lane that left the brick or saturated composites zero.
//!
//! Both compute the same arithmetic (the vector code fuses multiply-adds), so every renderer
//! draws the same picture to float rounding.

use crate::gradient::WorldAxes;
use crate::packet::{composite, grid, Packet};
use crate::settings::Shading;
use crate::shade::gradient_axis;
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_imports))]
use crate::transfer::{TfTables, COLOR_SCALE, POINT_TABLE_SIZE, PREINT_TABLE_SIZE};
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_imports))]
use voxcast_format::{BrickIndexer, DType, Voxel};
#[cfg(target_arch = "x86_64")]
use voxcast_volume::lanes::{brick_fits, lerp, trilinear, Addr, Cell, Lanes, V16, V8};
use voxcast_volume::sampler::sample_brick_unchecked;
use voxcast_volume::{Brick, TreeVolume};

/// What every ray integrating one brick shares.
pub(crate) struct BrickArgs<'a, T> {
    /// The brick, with its own indexer when stored (an edge brick holds only its valid voxels).
    pub brick: Brick<'a, T>,
    /// Brick edge B.
    pub edge: usize,
    /// Index-space position of the brick's voxel (0, 0, 0).
    pub origin: [f32; 3],
    /// 2^-l: index space to brick-local coordinates.
    pub inv_scale: f32,
    /// World step.
    pub h: f32,
    /// Early-termination transmittance.
    pub thr: f32,
    pub tables: &'a TfTables,
}

/// True when every index the tables of `ix` can form is below `ix.voxels()` and the tables
/// cover `edge` entries: what [`Sampler`]'s unchecked reads rely on. `BrickIndexer` keeps this
/// by construction; checked once per frame for the dataset's full-brick indexer all the same.
pub(crate) fn indexer_fits(ix: &BrickIndexer, edge: usize) -> bool {
    let max = |t: &[u32]| t.iter().take(edge).copied().max().unwrap_or(0) as usize;
    edge >= 2
        && ix.edge() as usize == edge
        && ix.x().len() >= edge
        && ix.y().len() >= edge
        && ix.z().len() >= edge
        && max(ix.x()) + max(ix.y()) + max(ix.z()) < ix.voxels()
}

/// A brick ready for scalar trilinear sampling at brick-local coordinates (or nearest-voxel
/// sampling, for a label volume: `nearest`).
pub(crate) enum Sampler<'a, T> {
    Stored {
        data: &'a [T],
        ix: &'a BrickIndexer,
        nearest: bool,
    },
    Constant(f32),
}

impl<'a, T: Voxel> Sampler<'a, T> {
    /// `fits` must be [`indexer_fits`] of the dataset's full-brick indexer (computed once per
    /// frame); an edge brick's indexer keeps the same invariant by construction. `nearest`
    /// samples the nearest voxel ([`TfTables::nearest`]).
    #[inline(always)]
    pub fn new(brick: Brick<'a, T>, edge: usize, fits: bool, nearest: bool) -> Self {
        match brick {
            Brick::Stored(data, ix) => {
                assert!(
                    fits && ix.edge() as usize == edge && data.len() >= ix.voxels(),
                    "brick and indexer disagree"
                );
                Sampler::Stored { data, ix, nearest }
            }
            Brick::Constant(v) => Sampler::Constant(v),
        }
    }

    /// Trilinear sample at `p`; coordinates are clamped to the brick's cells
    /// (`voxcast_volume::sampler::sample_brick`). Nearest: the trilinear sample at the nearest
    /// voxel `floor(p + 1/2)`, where every weight is 0 or 1, so the voxel's value itself (for
    /// integers below 2^24, every id an f32 holds exactly).
    #[inline(always)]
    pub fn sample(&self, p: [f32; 3]) -> f32 {
        match *self {
            Sampler::Constant(v) => v,
            Sampler::Stored { data, ix, nearest } => {
                // Clamped to the brick's voxels: a fraction outside [0, 1] would extrapolate.
                let top = (ix.edge() - 1) as f32;
                let p = if nearest {
                    p.map(|v| (v + 0.5).floor().clamp(0.0, top))
                } else {
                    p
                };
                // SAFETY: `data.len() >= ix.voxels()`, checked in `new`.
                unsafe { sample_brick_unchecked(data, ix, p) }
            }
        }
    }
}

/// One lane of a packet, as the scalar kernel reads and writes it.
pub(crate) struct Ray<'a> {
    /// Index-space origin and direction.
    pub o: [f32; 3],
    pub d: [f32; 3],
    /// Grid anchor, and the interval inside this brick.
    pub t0: f32,
    pub ta: f32,
    pub tb: f32,
    pub c: &'a mut [f32; 3],
    pub trans: &'a mut f32,
}

/// One ray through one brick. Returns the samples taken.
#[inline(always)]
pub(crate) fn ray<T: Voxel, const PRE: bool>(a: &BrickArgs<'_, T>, s: &Sampler<'_, T>, r: Ray<'_>) -> u64 {
    ray_with::<T, PRE>(a, s, r, |_, _, e, len, c, trans| composite(c, trans, e, len))
}

/// [`ray`] with the compositing of each step given: `step(t, q, e, len, c, trans)` gets the
/// step's end `t` on the ray, its brick-local position `q`, the TF entry `e` (pre-integrated or
/// point-sampled) and the step's length (the shaded kernel shades `e` first).
#[inline(always)]
pub(crate) fn ray_with<T: Voxel, const PRE: bool>(
    a: &BrickArgs<'_, T>,
    s: &Sampler<'_, T>,
    r: Ray<'_>,
    mut step: impl FnMut(f32, [f32; 3], [f32; 4], f32, &mut [f32; 3], &mut f32),
) -> u64 {
    // Brick-local position = bo + t * bd.
    let bo: [f32; 3] = std::array::from_fn(|i| (r.o[i] - a.origin[i]) * a.inv_scale);
    let bd = r.d.map(|v| v * a.inv_scale);
    let local = |t: f32| [bo[0] + t * bd[0], bo[1] + t * bd[1], bo[2] + t * bd[2]];
    let (mut next, _) = grid(r.t0, a.h, r.ta, r.tb);
    let (c, trans, tables) = (r.c, r.trans, a.tables);
    let mut samples = 0u64;
    if PRE {
        // The segment starts at the brick entry; the last one ends at the exit.
        let mut prev = r.ta;
        let mut sf = s.sample(local(r.ta));
        samples += 1;
        loop {
            let exit = next >= r.tb;
            let pos = if exit { r.tb } else { next };
            let q = local(pos);
            let v = s.sample(q);
            samples += 1;
            step(pos, q, tables.preint(sf, v), pos - prev, c, trans);
            if exit || *trans < a.thr {
                break;
            }
            sf = v;
            prev = pos;
            next += a.h;
        }
    } else {
        while next < r.tb {
            let q = local(next);
            let v = s.sample(q);
            samples += 1;
            step(next, q, tables.point(v), a.h, c, trans);
            if *trans < a.thr {
                break;
            }
            next += a.h;
        }
    }
    samples
}

/// The lane lanes of `mask` of a packet, one at a time through [`ray`].
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn rays<T: Voxel, const N: usize, const PRE: bool>(
    a: &BrickArgs<'_, T>,
    fits: bool,
    pk: &mut Packet<N>,
    ta: &[f32; N],
    tb: &[f32; N],
    mut mask: u64,
) -> u64 {
    let s = Sampler::new(a.brick, a.edge, fits, a.tables.nearest);
    let mut samples = 0;
    while mask != 0 {
        let i = mask.trailing_zeros() as usize;
        mask &= mask - 1;
        let mut c = [pk.c[0][i], pk.c[1][i], pk.c[2][i]];
        let r = Ray {
            o: [pk.o[0][i], pk.o[1][i], pk.o[2][i]],
            d: [pk.d[0][i], pk.d[1][i], pk.d[2][i]],
            t0: pk.t0[i],
            ta: ta[i],
            tb: tb[i],
            c: &mut c,
            trans: &mut pk.trans[i],
        };
        samples += ray::<T, PRE>(a, &s, r);
        for ax in 0..3 {
            pk.c[ax][i] = c[ax];
        }
    }
    samples
}

/// The scalar kernel compiled for AVX-512 hosts (single-instruction floor and round).
///
/// # Safety
/// The CPU must support the enabled features.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma,bmi1,bmi2")]
pub(crate) unsafe fn rays_avx512<T: Voxel, const N: usize, const PRE: bool>(
    a: &BrickArgs<'_, T>,
    fits: bool,
    pk: &mut Packet<N>,
    ta: &[f32; N],
    tb: &[f32; N],
    mask: u64,
) -> u64 {
    rays::<T, N, PRE>(a, fits, pk, ta, tb, mask)
}

/// The scalar kernel compiled for AVX2 hosts.
///
/// # Safety
/// The CPU must support the enabled features.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,bmi1,bmi2")]
pub(crate) unsafe fn rays_avx2<T: Voxel, const N: usize, const PRE: bool>(
    a: &BrickArgs<'_, T>,
    fits: bool,
    pk: &mut Packet<N>,
    ta: &[f32; N],
    tb: &[f32; N],
    mask: u64,
) -> u64 {
    rays::<T, N, PRE>(a, fits, pk, ta, tb, mask)
}

/// `exp(-x)`, the vector twin of [`crate::lanes::exp_neg`] (same reduction and polynomial).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn exp_neg_v<V: Lanes>(x: V) -> V {
    let y = x
        .max(V::splat(0.0))
        .min(V::splat(87.0))
        .mul(V::splat(-std::f32::consts::LOG2_E));
    let n = y.round();
    let f = y.sub(n).mul(V::splat(std::f32::consts::LN_2));
    let mut p = V::splat(1.0 / 5040.0);
    for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = p.fma(f, V::splat(c));
    }
    p.mul(n.pow2i())
}

/// Pre-integrated `(sigma, colour)` for steps from `sf` to `sb` (NaN at either end: zero
/// extinction), as [`TfTables::preint`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn preint_v<V: Lanes>(t: &TfTables, sf: V, sb: V) -> (V, [V; 3]) {
    let n = PREINT_TABLE_SIZE;
    let (off, scale) = (V::splat(t.offset), V::splat(t.preint_scale));
    let (zero, top, top1) = (V::splat(0.0), V::splat((n - 1) as f32), V::splat((n - 2) as f32));
    // max first: a NaN value becomes 0, so every index stays inside the table.
    let xf = sf.sub(off).mul(scale).max(zero).min(top);
    let xb = sb.sub(off).mul(scale).max(zero).min(top);
    let (ci, cj) = (xf.floor().min(top1), xb.floor().min(top1));
    let (fi, fj) = (xf.sub(ci), xb.sub(cj));
    // ci * n + cj is an integer below n^2 = 65536, exact in f32.
    let k = ci.fma(V::splat(n as f32), cj).to_i();
    let (k10, k01, k11) = (V::add_i(k, n as i32), V::add_i(k, 1), V::add_i(k, n as i32 + 1));
    // Plain code, no closures: a closure would not inherit the caller's target features.
    macro_rules! bil {
        ($e00:expr, $e10:expr, $e01:expr, $e11:expr) => {
            lerp(lerp($e00, $e10, fi), lerp($e01, $e11, fi), fj)
        };
    }
    let p = t.preint.as_ptr();
    let ((s00, q00), (s10, q10), (s01, q01), (s11, q11)) = (
        V::gather_entry(p, k),
        V::gather_entry(p, k10),
        V::gather_entry(p, k01),
        V::gather_entry(p, k11),
    );
    let sigma = bil!(s00, s10, s01, s11);
    let cs = V::splat(COLOR_SCALE);
    let col = [
        bil!(q00[0], q10[0], q01[0], q11[0]).mul(cs),
        bil!(q00[1], q10[1], q01[1], q11[1]).mul(cs),
        bil!(q00[2], q10[2], q01[2], q11[2]).mul(cs),
    ];
    (V::select(sf.unord(sb), zero, sigma), col)
}

/// Point-sampled `(sigma, colour)` at `s` (NaN: zero extinction), as [`TfTables::point`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn point_v<V: Lanes>(t: &TfTables, s: V) -> (V, [V; 3]) {
    let n = POINT_TABLE_SIZE;
    let (zero, top, top1) = (V::splat(0.0), V::splat((n - 1) as f32), V::splat((n - 2) as f32));
    let x = s
        .sub(V::splat(t.offset))
        .mul(V::splat(t.point_scale))
        .max(zero)
        .min(top);
    let c = x.floor().min(top1);
    let f = x.sub(c);
    let k = c.to_i();
    let k1 = V::add_i(k, 1);
    let p = t.point.as_ptr();
    let ((s0, q0), (s1, q1)) = (V::gather_entry(p, k), V::gather_entry(p, k1));
    let sigma = lerp(s0, s1, f);
    let cs = V::splat(COLOR_SCALE);
    let col = [
        lerp(q0[0], q1[0], f).mul(cs),
        lerp(q0[1], q1[1], f).mul(cs),
        lerp(q0[2], q1[2], f).mul(cs),
    ];
    (V::select(s.unord(s), zero, sigma), col)
}

/// Where the vector kernels read their samples: a brick, or a whole raw volume.
#[cfg(target_arch = "x86_64")]
trait VecSample<V: Lanes> {
    /// The samples of every lane at ray parameter `t`.
    unsafe fn at(&self, t: V) -> V;
}

/// A brick, with the lanes' rays in brick-local coordinates (`bo + t bd`).
#[cfg(target_arch = "x86_64")]
struct BrickVec<'a, V, T> {
    brick: Brick<'a, T>,
    addr: Addr,
    edge: usize,
    /// Sample the nearest voxel (a label volume), as [`Sampler::sample`].
    nearest: bool,
    bo: [V; 3],
    bd: [V; 3],
}

#[cfg(target_arch = "x86_64")]
impl<V: Lanes, T: Voxel> VecSample<V> for BrickVec<'_, V, T> {
    #[inline(always)]
    unsafe fn at(&self, t: V) -> V {
        let (bo, bd) = (&self.bo, &self.bd);
        match self.brick {
            Brick::Stored(data, ix) => {
                let mut p = [t.fma(bd[0], bo[0]), t.fma(bd[1], bo[1]), t.fma(bd[2], bo[2])];
                if self.nearest {
                    // Written out: a closure would not inherit the caller's target features.
                    // Clamped to the brick's voxels: a fraction outside [0, 1] would extrapolate.
                    let (half, zero, top) = (V::splat(0.5), V::splat(0.0), V::splat((self.edge - 1) as f32));
                    p = [
                        p[0].add(half).floor().max(zero).min(top),
                        p[1].add(half).floor().max(zero).min(top),
                        p[2].add(half).floor().max(zero).min(top),
                    ];
                }
                trilinear::<V, T>(data, self.addr, ix, self.edge, p[0], p[1], p[2])
            }
            Brick::Constant(v) => V::splat(v),
        }
    }
}

/// A row-major raw volume (every axis at least 2 voxels, under 2 GiB so 32-bit gather offsets
/// reach every byte), with the lanes' rays in index space (`o + t d`).
#[cfg(target_arch = "x86_64")]
struct RawVec<'a, V, T> {
    data: &'a [T],
    dims: [i32; 3],
    o: [V; 3],
    d: [V; 3],
}

#[cfg(target_arch = "x86_64")]
impl<V: Lanes, T: Voxel> VecSample<V> for RawVec<'_, V, T> {
    /// Same arithmetic as `RawVolume::sample`: clamp to the volume, cell = min(floor, n - 2).
    #[inline(always)]
    unsafe fn at(&self, t: V) -> V {
        let zero = V::splat(0.0);
        let (o, d, n) = (&self.o, &self.d, &self.dims);
        let (mut c, mut f) = ([zero; 3], [zero; 3]);
        for a in 0..3 {
            let q = t.fma(d[a], o[a]).max(zero).min(V::splat((n[a] - 1) as f32));
            c[a] = q.floor().min(V::splat((n[a] - 2) as f32));
            f[a] = q.sub(c[a]);
        }
        let (sy, sz) = (n[0], n[0] * n[1]);
        // base = x + nx (y + ny z): below nx ny nz, which fits i32 (checked by the caller).
        let base = V::mul_add_i(V::mul_add_i(c[2].to_i(), n[1], c[1].to_i()), n[0], c[0].to_i());
        macro_rules! g {
            ($k:expr) => {
                V::gather_voxels::<T>(self.data, V::add_i(base, $k))
            };
        }
        let (c000, c100, c010, c110) = (g!(0), g!(1), g!(sy), g!(sy + 1));
        let (c001, c101, c011, c111) = (g!(sz), g!(sz + 1), g!(sz + sy), g!(sz + sy + 1));
        let c00 = lerp(c000, c100, f[0]);
        let c10 = lerp(c010, c110, f[0]);
        let c01 = lerp(c001, c101, f[0]);
        let c11 = lerp(c011, c111, f[0]);
        lerp(lerp(c00, c10, f[1]), lerp(c01, c11, f[1]), f[2])
    }
}

/// March the lanes of `live` from their first grid point `next` over `[ta, tb]`: sample, TF
/// lookup, `a = 1 - exp(-sigma len)`, `C += T a c`, `T -= T a`. Returns the samples taken.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn march<V: Lanes, S: VecSample<V>, H: StepHook<V, S>, const PRE: bool>(
    s: &S,
    hook: &mut H,
    tables: &TfTables,
    h: f32,
    thr: f32,
    mut next: V,
    ta: V,
    tb: V,
    live: u64,
    c: &mut [V; 3],
    tr: &mut V,
) -> u64 {
    if PRE {
        let n = PREINT_TABLE_SIZE;
        assert!(tables.preint.len() == n * n);
    }
    assert!(tables.point.len() == POINT_TABLE_SIZE);
    let (h, thr, zero, one) = (V::splat(h), V::splat(thr), V::splat(0.0), V::splat(1.0));
    let mut live = V::from_bits(live);
    let mut samples = 0u64;
    let mut prev = ta;
    let mut sf = zero;
    if PRE {
        // The segment of every lane starts at its entry.
        sf = s.at(ta);
        samples += V::bits(live).count_ones() as u64;
    }
    loop {
        // Where each lane samples next; a pre-integrated lane ends its last segment at the exit.
        let (pos, exit) = if PRE {
            let exit = next.ge(tb);
            (V::select(exit, tb, next), exit)
        } else {
            live = V::andnot(live, next.ge(tb));
            (next, live)
        };
        let bits = V::bits(live);
        if bits == 0 {
            break;
        }
        samples += bits.count_ones() as u64;
        let val = hook.sample(s, pos);
        // TF lookup and compositing (dead lanes add 0).
        let (sigma, col, len) = if PRE {
            let (s, col) = preint_v(tables, sf, val);
            (s, col, pos.sub(prev))
        } else {
            let (s, col) = point_v(tables, val);
            (s, col, h)
        };
        // Shading (when on) changes the step's extinction and colour.
        let (sigma, col) = hook.step(s, pos, bits, sigma, col);
        let alpha = one.sub(exp_neg_v(sigma.mul(len)));
        let w = V::select(live, tr.mul(alpha), zero);
        for ch in 0..3 {
            c[ch] = w.fma(col[ch], c[ch]);
        }
        *tr = tr.sub(w);
        sf = val;
        prev = pos;
        next = next.add(h);
        if PRE {
            live = V::andnot(live, exit);
        }
        live = V::andnot(live, tr.lt(thr));
    }
    samples
}

/// `W` lanes of a packet from lane `base` in lockstep through one brick. Returns the samples.
///
/// # Safety
/// The instruction set of `V` must be present; `V::W == W`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn lanes<V: Lanes, T: Voxel, const N: usize, const W: usize, const PRE: bool>(
    a: &BrickArgs<'_, T>,
    shade: Option<&ShadeArgs<'_>>,
    pk: &mut Packet<N>,
    base: usize,
    ta: &[f32; N],
    tb: &[f32; N],
    mask: u64,
) -> u64 {
    assert!(V::W == W && base + W <= N);
    // Loads of W lanes from `base`: in bounds by the assert above. (Macros, not closures: a
    // closure would not inherit the caller's target features.)
    macro_rules! ld {
        ($v:expr) => {
            V::load($v.as_ptr().add(base))
        };
    }
    let inv = V::splat(a.inv_scale);
    let mut addr = Addr::Morton;
    if let Brick::Stored(data, ix) = a.brick {
        // Bricks under 4 bytes take the scalar kernel (`tiny`).
        assert!(brick_fits(data, ix, a.edge), "brick and indexer disagree");
        assert!(T::DTYPE != DType::U32 || V::W == 16, "AVX2 cannot convert u32 voxels");
        addr = Addr::of(ix);
    }
    let s = BrickVec {
        brick: a.brick,
        addr,
        edge: a.edge,
        nearest: a.tables.nearest,
        // Brick-local position = bo + t * bd.
        bo: [
            ld!(pk.o[0]).sub(V::splat(a.origin[0])).mul(inv),
            ld!(pk.o[1]).sub(V::splat(a.origin[1])).mul(inv),
            ld!(pk.o[2]).sub(V::splat(a.origin[2])).mul(inv),
        ],
        bd: [ld!(pk.d[0]).mul(inv), ld!(pk.d[1]).mul(inv), ld!(pk.d[2]).mul(inv)],
    };
    let mut first = [0f32; W];
    for (i, f) in first.iter_mut().enumerate() {
        *f = grid(pk.t0[base + i], a.h, ta[base + i], tb[base + i]).0;
    }
    let mut c = [ld!(pk.c[0]), ld!(pk.c[1]), ld!(pk.c[2])];
    let mut tr = ld!(pk.trans);
    let next = V::load(first.as_ptr());
    let n = match shade {
        None => march::<V, _, _, PRE>(
            &s,
            &mut NoShade,
            a.tables,
            a.h,
            a.thr,
            next,
            ld!(ta),
            ld!(tb),
            mask,
            &mut c,
            &mut tr,
        ),
        Some(sa) => {
            let mut hook = Shade::<V, W>::new(sa, pk, base);
            march::<V, _, _, PRE>(
                &s,
                &mut hook,
                a.tables,
                a.h,
                a.thr,
                next,
                ld!(ta),
                ld!(tb),
                mask,
                &mut c,
                &mut tr,
            )
        }
    };
    for ch in 0..3 {
        c[ch].store(pk.c[ch].as_mut_ptr().add(base));
    }
    tr.store(pk.trans.as_mut_ptr().add(base));
    n
}

/// Whether [`raw_lanes_avx512`] / [`raw_lanes_avx2`] can sample a raw volume of `dims` voxels
/// of `T`: every axis at least 2 voxels, and every byte offset below 2^31 - 4.
pub(crate) fn raw_fits<T: Voxel>(dims: [u64; 3]) -> bool {
    let bytes = dims.iter().try_fold(T::DTYPE.size() as u64, |a, &d| a.checked_mul(d));
    dims.iter().all(|&d| d >= 2) && bytes.is_some_and(|b| b < (1 << 31) - 4)
}

/// All `W` lanes of a packet (rays already clipped to the volume box: `[t0, t1]`, lanes with
/// `t0 >= t1` stay untouched) straight through a raw volume. Returns the samples.
///
/// # Safety
/// The instruction set of `V` must be present; `V::W == W`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn raw_lanes<V: Lanes, T: Voxel, const W: usize, const PRE: bool>(
    data: &[T],
    dims: [u64; 3],
    tables: &TfTables,
    dt: f32,
    thr: f32,
    pk: &mut Packet<W>,
) -> u64 {
    assert!(V::W == W && raw_fits::<T>(dims));
    assert!(data.len() as u64 >= dims[0] * dims[1] * dims[2]);
    assert!(T::DTYPE != DType::U32 || V::W == 16, "AVX2 cannot convert u32 voxels");
    let ld = |v: &[f32; W]| V::load(v.as_ptr());
    let s = RawVec {
        data,
        dims: dims.map(|d| d as i32),
        o: [ld(&pk.o[0]), ld(&pk.o[1]), ld(&pk.o[2])],
        d: [ld(&pk.d[0]), ld(&pk.d[1]), ld(&pk.d[2])],
    };
    let mut first = [0f32; W];
    for i in 0..W {
        first[i] = grid(pk.t0[i], dt, pk.t0[i], pk.t1[i]).0;
    }
    let mut c = [ld(&pk.c[0]), ld(&pk.c[1]), ld(&pk.c[2])];
    let mut tr = ld(&pk.trans);
    let (next, ta, tb) = (V::load(first.as_ptr()), ld(&pk.t0), ld(&pk.t1));
    let n = march::<V, _, _, PRE>(
        &s,
        &mut NoShade,
        tables,
        dt,
        thr,
        next,
        ta,
        tb,
        pk.live_mask(),
        &mut c,
        &mut tr,
    );
    for ch in 0..3 {
        c[ch].store(pk.c[ch].as_mut_ptr());
    }
    tr.store(pk.trans.as_mut_ptr());
    n
}

/// 16 rays through a raw volume with AVX-512.
///
/// # Safety
/// The CPU must support the enabled features.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma,bmi1,bmi2")]
pub(crate) unsafe fn raw_lanes_avx512<T: Voxel, const PRE: bool>(
    data: &[T],
    dims: [u64; 3],
    tables: &TfTables,
    dt: f32,
    thr: f32,
    pk: &mut Packet<16>,
) -> u64 {
    raw_lanes::<V16, T, 16, PRE>(data, dims, tables, dt, thr, pk)
}

/// 8 rays through a raw volume with AVX2 (not for u32 voxels).
///
/// # Safety
/// The CPU must support the enabled features.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,bmi1,bmi2")]
pub(crate) unsafe fn raw_lanes_avx2<T: Voxel, const PRE: bool>(
    data: &[T],
    dims: [u64; 3],
    tables: &TfTables,
    dt: f32,
    thr: f32,
    pk: &mut Packet<8>,
) -> u64 {
    raw_lanes::<V8, T, 8, PRE>(data, dims, tables, dt, thr, pk)
}

/// 16 lanes with AVX-512.
///
/// # Safety
/// The CPU must support the enabled features.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma,bmi1,bmi2")]
pub(crate) unsafe fn lanes_avx512<T: Voxel, const N: usize, const PRE: bool>(
    a: &BrickArgs<'_, T>,
    pk: &mut Packet<N>,
    base: usize,
    ta: &[f32; N],
    tb: &[f32; N],
    mask: u64,
) -> u64 {
    if tiny(a) {
        return rays_avx512::<T, N, PRE>(a, true, pk, ta, tb, mask << base);
    }
    lanes::<V16, T, N, 16, PRE>(a, None, pk, base, ta, tb, mask)
}

/// 8 lanes with AVX2.
///
/// # Safety
/// The CPU must support the enabled features.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,bmi1,bmi2")]
pub(crate) unsafe fn lanes_avx2<T: Voxel, const N: usize, const PRE: bool>(
    a: &BrickArgs<'_, T>,
    pk: &mut Packet<N>,
    base: usize,
    ta: &[f32; N],
    tb: &[f32; N],
    mask: u64,
) -> u64 {
    if tiny(a) {
        return rays_avx2::<T, N, PRE>(a, true, pk, ta, tb, mask << base);
    }
    lanes::<V8, T, N, 8, PRE>(a, None, pk, base, ta, tb, mask)
}

/// 16 lanes with AVX-512, gradient-shaded: the unshaded kernel with [`Shade`] as its step hook.
/// `a.brick` is not under 4 bytes (see [`tiny`]: such a brick takes `shade::rays`).
///
/// # Safety
/// The CPU must support the enabled features.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma,bmi1,bmi2")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn shaded_lanes_avx512<T: Voxel, const N: usize, const PRE: bool>(
    a: &BrickArgs<'_, T>,
    sa: &ShadeArgs<'_>,
    pk: &mut Packet<N>,
    base: usize,
    ta: &[f32; N],
    tb: &[f32; N],
    mask: u64,
) -> u64 {
    lanes::<V16, T, N, 16, PRE>(a, Some(sa), pk, base, ta, tb, mask)
}

/// 8 lanes with AVX2, gradient-shaded (as [`shaded_lanes_avx512`]; not for u32 voxels).
///
/// # Safety
/// The CPU must support the enabled features.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,bmi1,bmi2")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn shaded_lanes_avx2<T: Voxel, const N: usize, const PRE: bool>(
    a: &BrickArgs<'_, T>,
    sa: &ShadeArgs<'_>,
    pk: &mut Packet<N>,
    base: usize,
    ta: &[f32; N],
    tb: &[f32; N],
    mask: u64,
) -> u64 {
    lanes::<V8, T, N, 8, PRE>(a, Some(sa), pk, base, ta, tb, mask)
}

/// What the shaded vector kernels need besides the brick (the frame's shading, once per brick).
pub(crate) struct ShadeArgs<'a> {
    pub vol: &'a TreeVolume,
    /// The brick's level.
    pub level: usize,
    pub shading: Shading,
    pub axes: WorldAxes,
    /// Gradient magnitude of full extinction (`GRADIENT_OPACITY_REF` of the value range).
    pub g_ref: f32,
}

/// What `march` does to each step's sample and TF entry before compositing it.
#[cfg(target_arch = "x86_64")]
trait StepHook<V: Lanes, S> {
    /// The samples at `pos` (`s.at(pos)`; the shaded kernel keeps the cell for its gradient).
    unsafe fn sample(&mut self, s: &S, pos: V) -> V;
    /// The extinction and colour to composite for the step ending at `pos` (lanes `live`).
    unsafe fn step(&mut self, s: &S, pos: V, live: u64, sigma: V, col: [V; 3]) -> (V, [V; 3]);
}

/// Unshaded: the TF entry as it is.
#[cfg(target_arch = "x86_64")]
struct NoShade;

#[cfg(target_arch = "x86_64")]
impl<V: Lanes, S: VecSample<V>> StepHook<V, S> for NoShade {
    #[inline(always)]
    unsafe fn sample(&mut self, s: &S, pos: V) -> V {
        s.at(pos)
    }
    #[inline(always)]
    unsafe fn step(&mut self, _: &S, _: V, _: u64, sigma: V, col: [V; 3]) -> (V, [V; 3]) {
        (sigma, col)
    }
}

/// Gradient shading of `W` lanes, as `shade::rays` does it one ray at a time: the gradient by
/// central differences one level-`l` voxel each side, each component from the brick (the
/// sample's [`Cell`] and [`Cell::sides`]) where both its neighbours lie inside it, else
/// through the level sampler lane by lane; then gradient-magnitude opacity (optionally) and
/// Blinn-Phong on whole vectors, with the scalar code's operations in its order (no fused
/// multiply-adds), so they match it bit for bit.
#[cfg(target_arch = "x86_64")]
struct Shade<'a, V: Lanes, const W: usize> {
    args: &'a ShadeArgs<'a>,
    /// Index-space origin and direction of each lane's ray, and its unit world direction.
    o: [[f32; W]; 3],
    d: [[f32; W]; 3],
    view: [[f32; W]; 3],
    /// The last sample's cell (a stored brick sampled trilinearly), for its gradient.
    cell: Option<Cell<V>>,
}

#[cfg(target_arch = "x86_64")]
impl<'a, V: Lanes, const W: usize> Shade<'a, V, W> {
    #[inline(always)]
    fn new<const N: usize>(args: &'a ShadeArgs<'a>, pk: &Packet<N>, base: usize) -> Self {
        let o = std::array::from_fn(|a| std::array::from_fn(|i| pk.o[a][base + i]));
        let d: [[f32; W]; 3] = std::array::from_fn(|a| std::array::from_fn(|i| pk.d[a][base + i]));
        let lanes: [[f32; 3]; W] = std::array::from_fn(|i| args.axes.direction([d[0][i], d[1][i], d[2][i]]));
        let view = std::array::from_fn(|a| std::array::from_fn(|i| lanes[i][a]));
        Shade {
            args,
            o,
            d,
            view,
            cell: None,
        }
    }
}

#[cfg(target_arch = "x86_64")]
impl<V: Lanes, T: Voxel, const W: usize> StepHook<V, BrickVec<'_, V, T>> for Shade<'_, V, W> {
    #[inline(always)]
    unsafe fn sample(&mut self, s: &BrickVec<'_, V, T>, pos: V) -> V {
        match s.brick {
            Brick::Stored(data, ix) if !s.nearest => {
                let q = [
                    pos.fma(s.bd[0], s.bo[0]),
                    pos.fma(s.bd[1], s.bo[1]),
                    pos.fma(s.bd[2], s.bo[2]),
                ];
                let cell = Cell::at::<T>(data, s.addr, ix, s.edge, q);
                let v = cell.value();
                self.cell = Some(cell);
                v
            }
            _ => s.at(pos),
        }
    }

    #[inline(always)]
    unsafe fn step(&mut self, s: &BrickVec<'_, V, T>, pos: V, live: u64, sigma: V, col: [V; 3]) -> (V, [V; 3]) {
        let sa = self.args;
        let (zero, one) = (V::splat(0.0), V::splat(1.0));
        // A step without extinction composites nothing, whatever its colour: no gradient.
        let lit = live & V::bits(zero.lt(sigma));
        if lit == 0 {
            return (sigma, col);
        }
        // Brick-local position, and the gradient from the brick (valid per component where both
        // neighbours lie inside it; the other components of lit lanes are redone below).
        let q = [
            pos.fma(s.bd[0], s.bo[0]),
            pos.fma(s.bd[1], s.bo[1]),
            pos.fma(s.bd[2], s.bo[2]),
        ];
        let inv = V::splat(1.0 / (2 * (1u64 << sa.level)) as f32);
        // The two neighbours per axis: from the sample's own cell, or (nearest-voxel sampling)
        // the cell at `q`; a constant brick's are its value.
        let sides = match s.brick {
            Brick::Stored(data, ix) => {
                let cell = match self.cell.take() {
                    Some(c) => c,
                    None => Cell::at::<T>(data, s.addr, ix, s.edge, q),
                };
                cell.sides::<T>(data, s.addr, ix, s.edge)
            }
            Brick::Constant(v) => [[V::splat(v); 2]; 3],
        };
        let mut g = [zero; 3];
        for a in 0..3 {
            g[a] = sides[a][1].sub(sides[a][0]).mul(inv);
        }
        // Components of lit lanes whose neighbours leave the brick (or of a NaN position):
        // `gradient_axis`, one lane and axis at a time.
        let top = V::splat(s.edge as f32 - 2.0);
        let mut near = [0u64; 3];
        for a in 0..3 {
            near[a] = lit & !(V::bits(q[a].ge(one)) & V::bits(top.ge(q[a])));
        }
        if near.iter().any(|&m| m != 0) {
            let (mut ts, mut qa) = ([0f32; W], [[0f32; W]; 3]);
            let (mut ga, mut lo, mut hi) = ([[0f32; W]; 3], [[0f32; W]; 3], [[0f32; W]; 3]);
            pos.store(ts.as_mut_ptr());
            for a in 0..3 {
                q[a].store(qa[a].as_mut_ptr());
                g[a].store(ga[a].as_mut_ptr());
                sides[a][0].store(lo[a].as_mut_ptr());
                sides[a][1].store(hi[a].as_mut_ptr());
            }
            for (a, &m) in near.iter().enumerate() {
                let mut m = m;
                while m != 0 {
                    let i = m.trailing_zeros() as usize;
                    m &= m - 1;
                    let p = std::array::from_fn(|b| self.o[b][i] + ts[i] * self.d[b][i]);
                    let qi = [qa[0][i], qa[1][i], qa[2][i]];
                    let inside = [lo[a][i], hi[a][i]];
                    ga[a][i] = gradient_axis::<T>(sa.vol, s.edge as f32, sa.level, qi, p, a, |k| inside[k]);
                }
            }
            g = [
                V::load(ga[0].as_ptr()),
                V::load(ga[1].as_ptr()),
                V::load(ga[2].as_ptr()),
            ];
        }
        // Macros, not closures (target features). Squared length, in the scalar code's order.
        macro_rules! sq {
            ($v:expr) => {
                $v[0].mul($v[0]).add($v[1].mul($v[1])).add($v[2].mul($v[2]))
            };
        }
        let mut sigma = sigma;
        if sa.shading.gradient_opacity {
            let m = sq!(g).sqrt();
            sigma = sigma.mul(m.div(V::splat(sa.g_ref)).min(one));
        }
        // Blinn-Phong (`Shading::apply`) on the world gradient; no normal: the colour as it is.
        let sp = sa.axes.spacing;
        let wg = [
            g[0].div(V::splat(sp[0])),
            g[1].div(V::splat(sp[1])),
            g[2].div(V::splat(sp[2])),
        ];
        let len = sq!(wg).sqrt();
        let v = [
            V::load(self.view[0].as_ptr()),
            V::load(self.view[1].as_ptr()),
            V::load(self.view[2].as_ptr()),
        ];
        let dot = wg[0].mul(v[0]).add(wg[1].mul(v[1])).add(wg[2].mul(v[2]));
        let cos = dot.div(len);
        let ndv = cos.max(zero.sub(cos)).min(one);
        let sh = sa.shading;
        let k = V::splat(sh.ambient).add(V::splat(sh.diffuse).mul(ndv));
        let pw = match sh.whole_shininess() {
            Some(mut n) => {
                let (mut r, mut b) = (one, ndv);
                while n > 0 {
                    if n & 1 == 1 {
                        r = r.mul(b);
                    }
                    b = b.mul(b);
                    n >>= 1;
                }
                r
            }
            None => {
                let mut x = [0f32; W];
                ndv.store(x.as_mut_ptr());
                for xi in x.iter_mut() {
                    *xi = xi.powf(sh.shininess);
                }
                V::load(x.as_ptr())
            }
        };
        let spec = V::splat(sh.specular).mul(pw);
        let has_normal = V::splat(1e-20).lt(len);
        let mut out = col;
        for ch in 0..3 {
            out[ch] = V::select(has_normal, col[ch].mul(k).add(spec), col[ch]);
        }
        (sigma, out)
    }
}

/// A stored brick under 4 bytes (an edge brick of a volume one voxel thin on two axes): too short
/// for the vector kernels' 32-bit gathers, so the scalar kernel takes its lanes (its indexer
/// fits by the `BrickIndexer` invariant).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn tiny<T: Voxel>(a: &BrickArgs<'_, T>) -> bool {
    matches!(a.brick, Brick::Stored(data, _) if std::mem::size_of_val(data) < 4)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lanes::{exp_neg, Isa};
    use crate::transfer::TransferFunction;
    use proptest::prelude::*;

    /// The vector TF lookups of both instruction sets against the scalar ones, lane by lane.
    fn check_lookups(tables: &TfTables, sf: [f32; 16], sb: [f32; 16]) -> Result<(), TestCaseError> {
        #[cfg(target_arch = "x86_64")]
        {
            type Out = ([f32; 16], [[f32; 16]; 3]);
            /// # Safety
            /// Only from the feature-enabled wrappers below; `base + V::W <= 16`.
            unsafe fn unpack<V: Lanes>(s: V, c: [V; 3], base: usize, out: &mut Out) {
                s.store(out.0.as_mut_ptr().add(base));
                for ch in 0..3 {
                    c[ch].store(out.1[ch].as_mut_ptr().add(base));
                }
            }
            #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma")]
            unsafe fn run16(t: &TfTables, sf: &[f32; 16], sb: &[f32; 16], pre: bool, out: &mut Out) {
                let (a, b) = (V16::load(sf.as_ptr()), V16::load(sb.as_ptr()));
                let (s, c) = if pre { preint_v(t, a, b) } else { point_v(t, b) };
                unpack(s, c, 0, out);
            }
            #[target_feature(enable = "avx2,fma")]
            unsafe fn run8(t: &TfTables, sf: &[f32; 16], sb: &[f32; 16], pre: bool, out: &mut Out) {
                for base in [0, 8] {
                    let (a, b) = (V8::load(sf.as_ptr().add(base)), V8::load(sb.as_ptr().add(base)));
                    let (s, c) = if pre { preint_v(t, a, b) } else { point_v(t, b) };
                    unpack(s, c, base, out);
                }
            }
            let (has512, has2) = (Isa::Avx512.supported(), Isa::Avx2.supported());
            let pre = tables.preintegrated();
            for (name, present) in [("avx512", has512), ("avx2", has2)] {
                if !present {
                    skipped(name);
                    continue;
                }
                let mut out: Out = ([0.0; 16], [[0.0; 16]; 3]);
                // SAFETY: the features were detected just above.
                unsafe {
                    if name == "avx512" {
                        run16(tables, &sf, &sb, pre, &mut out)
                    } else {
                        run8(tables, &sf, &sb, pre, &mut out)
                    }
                }
                for i in 0..16 {
                    let e = tables.step(sf[i], sb[i]);
                    let got = [out.0[i], out.1[0][i], out.1[1][i], out.1[2][i]];
                    // Colour is irrelevant where the extinction is 0 (NaN lanes).
                    let n = if e[0] == 0.0 { 1 } else { 4 };
                    for c in 0..n {
                        prop_assert!(
                            (got[c] - e[c]).abs() <= 1e-5 * e[c].abs().max(1.0),
                            "{} lane {} channel {}: {} vs {} (sf {}, sb {})",
                            name,
                            i,
                            c,
                            got[c],
                            e[c],
                            sf[i],
                            sb[i]
                        );
                    }
                }
            }
        }
        let _ = (tables, sf, sb);
        Ok(())
    }

    proptest! {
        #[test]
        fn vector_lookups_match_scalar(
            vals in proptest::collection::vec(-2000f32..70000.0, 32),
            nan in 0usize..40,
            pre in any::<bool>(),
        ) {
            let tf = TransferFunction::preset("bone").unwrap();
            let tables = TfTables::new(&tf, 0.0, 65535.0, pre);
            let mut sf: [f32; 16] = std::array::from_fn(|i| vals[i]);
            let sb: [f32; 16] = std::array::from_fn(|i| vals[16 + i]);
            if nan < 16 {
                sf[nan] = f32::NAN;
            }
            check_lookups(&tables, sf, sb)?;
        }
    }

    /// Say once per test process that an instruction set's cases did not run (this CPU lacks it).
    fn skipped(name: &str) {
        use std::sync::Mutex;
        static SAID: Mutex<Vec<String>> = Mutex::new(Vec::new());
        let mut said = SAID.lock().unwrap();
        if !said.iter().any(|s| s == name) {
            eprintln!("skipped: the {name} cases (this CPU lacks it)");
            said.push(name.to_string());
        }
    }

    #[test]
    fn exp_neg_vector_matches_scalar() {
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2,fma")]
            unsafe fn run8(x: &[f32; 16], out: &mut [f32; 16]) {
                for base in [0, 8] {
                    exp_neg_v(V8::load(x.as_ptr().add(base))).store(out.as_mut_ptr().add(base));
                }
            }
            #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma")]
            unsafe fn run16(x: &[f32; 16], out: &mut [f32; 16]) {
                exp_neg_v(V16::load(x.as_ptr())).store(out.as_mut_ptr());
            }
            for isa in [Isa::Avx2, Isa::Avx512] {
                if !isa.supported() {
                    skipped(isa.name());
                    continue;
                }
                let mut x = 0f32;
                while x < 90.0 {
                    let xs: [f32; 16] = std::array::from_fn(|i| x + i as f32 * 0.0013);
                    let mut out = [0f32; 16];
                    // SAFETY: the instruction set's features were detected just above.
                    unsafe {
                        if isa == Isa::Avx2 {
                            run8(&xs, &mut out)
                        } else {
                            run16(&xs, &mut out)
                        }
                    };
                    for i in 0..16 {
                        let (s, v) = (exp_neg(xs[i]), out[i]);
                        assert!((s - v).abs() <= 4e-7 * s + 1e-38, "{isa:?} x={}: {v} vs {s}", xs[i]);
                    }
                    x += 0.0377;
                }
            }
        }
    }
}
