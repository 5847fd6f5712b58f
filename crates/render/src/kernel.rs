//! The brick kernels: the inner loop of the tree integrator. Rays step through one brick on the
//! sample grid: trilinear sample, transfer-function lookup (pre-integrated or point-sampled),
//! `exp`, and front-to-back compositing.
//!
//! * [`ray`]: one ray, scalar, bounds checks hoisted to [`Sampler::new`]. The scalar renderer and
//!   the portable instruction set use it (the portable SIMD renderer runs it lane by lane: each
//!   lane's arithmetic is independent, so the picture is the same as in lockstep).
//! * `lanes`: 8 or 16 rays in lockstep, written once over the [`Lanes`] trait and instantiated
//!   for AVX-512 (16 lanes, mask registers) and AVX2 (8 lanes, vector masks) inside
//!   `#[target_feature]` entry points, so every helper inlines into straight-line vector code.
//!   Table lookups are hardware gathers from the compact tables of [`TfTables`]; live lanes are
//!   a mask, and a lane that left the brick or saturated composites zero.
//!
//! Both compute the same arithmetic (the vector code fuses multiply-adds), so every renderer
//! draws the same picture to float rounding.

use crate::trace::{composite, grid, Packet};
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_imports))]
use crate::transfer::{TfTables, COLOR_SCALE, POINT_TABLE_SIZE, PREINT_TABLE_SIZE};
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_imports))]
use voxcast_format::{BrickIndexer, DType, Layout, Voxel};
use voxcast_volume::Brick;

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

/// A brick ready for scalar trilinear sampling at brick-local coordinates.
pub(crate) enum Sampler<'a, T> {
    Stored {
        data: &'a [T],
        ix: &'a BrickIndexer,
        max: f32,
    },
    Constant(f32),
}

impl<'a, T: Voxel> Sampler<'a, T> {
    /// `fits` must be [`indexer_fits`] of the dataset's full-brick indexer (computed once per
    /// frame); an edge brick's indexer keeps the same invariant by construction.
    #[inline(always)]
    pub fn new(brick: Brick<'a, T>, edge: usize, fits: bool) -> Self {
        match brick {
            Brick::Stored(data, ix) => {
                assert!(
                    fits && ix.edge() as usize == edge && data.len() >= ix.voxels(),
                    "brick and indexer disagree"
                );
                Sampler::Stored {
                    data,
                    ix,
                    max: (edge - 2) as f32,
                }
            }
            Brick::Constant(v) => Sampler::Constant(v),
        }
    }

    /// Trilinear sample at `p`; coordinates are clamped to the brick's cells (same arithmetic
    /// as `voxcast_volume::sampler::sample_brick`).
    #[inline(always)]
    pub fn sample(&self, p: [f32; 3]) -> f32 {
        match *self {
            Sampler::Constant(v) => v,
            Sampler::Stored { data, ix, max } => {
                // Clamp, then truncate: the floor of the clamped value (no libm call where the
                // target lacks SSE4.1). A NaN coordinate clamps to NaN, which casts to cell 0.
                let c = p.map(|v| v.clamp(0.0, max) as u32 as f32);
                let f = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
                let (u, v, w) = (c[0] as usize, c[1] as usize, c[2] as usize);
                // SAFETY: u, v, w <= edge - 2, so u + 1 etc. index the tables, which hold `edge`
                // entries; every sum of one entry per table is below ix.voxels() <= data.len()
                // (the BrickIndexer invariant; the length and edge checked in `new`).
                unsafe {
                    let (x0, x1) = (*ix.x().get_unchecked(u), *ix.x().get_unchecked(u + 1));
                    let (y0, y1) = (*ix.y().get_unchecked(v), *ix.y().get_unchecked(v + 1));
                    let (z0, z1) = (*ix.z().get_unchecked(w), *ix.z().get_unchecked(w + 1));
                    let at = |i: u32| data.get_unchecked(i as usize).to_f32();
                    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
                    let c00 = lerp(at(x0 + y0 + z0), at(x1 + y0 + z0), f[0]);
                    let c10 = lerp(at(x0 + y1 + z0), at(x1 + y1 + z0), f[0]);
                    let c01 = lerp(at(x0 + y0 + z1), at(x1 + y0 + z1), f[0]);
                    let c11 = lerp(at(x0 + y1 + z1), at(x1 + y1 + z1), f[0]);
                    lerp(lerp(c00, c10, f[1]), lerp(c01, c11, f[1]), f[2])
                }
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
    let s = Sampler::new(a.brick, a.edge, fits);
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

/// A vector of `W` f32 lanes with a lane mask, over one instruction set. Every method is
/// `unsafe`: it may only run where that instruction set is present.
#[cfg(target_arch = "x86_64")]
pub(crate) trait Lanes: Copy {
    /// A lane mask.
    type M: Copy;
    /// A vector of `W` i32 lanes.
    type I: Copy;
    /// Lanes per vector.
    const W: usize;
    unsafe fn splat(v: f32) -> Self;
    unsafe fn load(p: *const f32) -> Self;
    unsafe fn store(self, p: *mut f32);
    unsafe fn add(self, o: Self) -> Self;
    unsafe fn sub(self, o: Self) -> Self;
    unsafe fn mul(self, o: Self) -> Self;
    /// `self * b + c`, fused.
    unsafe fn fma(self, b: Self, c: Self) -> Self;
    /// Minimum; `o` when either is NaN.
    unsafe fn min(self, o: Self) -> Self;
    /// Maximum; `o` when either is NaN (so `max(NaN, 0) = 0`).
    unsafe fn max(self, o: Self) -> Self;
    unsafe fn floor(self) -> Self;
    /// Round to nearest, ties to even.
    unsafe fn round(self) -> Self;
    /// `2^self` for integral `self` in the normal exponent range.
    unsafe fn pow2i(self) -> Self;
    unsafe fn ge(self, o: Self) -> Self::M;
    unsafe fn lt(self, o: Self) -> Self::M;
    /// Lanes where either is NaN.
    unsafe fn unord(self, o: Self) -> Self::M;
    /// `m ? a : b` per lane.
    unsafe fn select(m: Self::M, a: Self, b: Self) -> Self;
    /// `a & !b`.
    unsafe fn andnot(a: Self::M, b: Self::M) -> Self::M;
    unsafe fn bits(m: Self::M) -> u64;
    unsafe fn from_bits(b: u64) -> Self::M;
    /// Truncate to i32 (lanes hold small non-negative integers).
    unsafe fn to_i(self) -> Self::I;
    unsafe fn add_i(i: Self::I, k: i32) -> Self::I;
    /// `a * k + b` (wrapping).
    unsafe fn mul_add_i(a: Self::I, k: i32, b: Self::I) -> Self::I;
    /// `data[i]` per lane as f32 (every `i` below `data.len()`, byte offsets below 2^31 - 4).
    unsafe fn gather_voxels<T: Voxel>(data: &[T], i: Self::I) -> Self;
    /// Table entry `base[i]` per lane (`crate::transfer::entry`): extinction and the three
    /// unscaled colour channels, with 64-bit gathers.
    unsafe fn gather_entry(base: *const u64, i: Self::I) -> (Self, [Self; 3]);
    /// Trilinear samples of a stored brick (`ix.voxels()` voxels of `T` in `data`, edge
    /// B = `ix.edge()`) at brick-local coordinates, clamped to the brick's cells; the same
    /// arithmetic as `voxcast_volume::simd` (gathers read 32 bits, clamped so they never pass
    /// the slice end). Offsets by `addr`: a full brick's layout, or an edge brick's row-major
    /// extent (`ix.extent()`), corners clamped to its last valid voxel. `data.len() >=
    /// ix.voxels()`, `size_of_val(data) >= 4`, `edge == ix.edge()`, `16 <= edge <= 256` and
    /// `addr == Addr::of(ix)` are the caller's to check.
    #[allow(clippy::too_many_arguments)]
    unsafe fn trilinear<T: Voxel>(
        data: &[T],
        addr: Addr,
        ix: &BrickIndexer,
        edge: usize,
        x: Self,
        y: Self,
        z: Self,
    ) -> Self;
}

/// How the vector kernels form a brick's voxel offsets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Addr {
    /// A full Morton brick: bit spreading.
    Morton,
    /// A full row-major brick: strides B and B^2.
    Linear,
    /// An edge brick: row-major strides over its extent, corners clamped to its last voxel.
    Extent,
}

impl Addr {
    pub(crate) fn of(ix: &BrickIndexer) -> Addr {
        match (ix.is_full(), ix.layout()) {
            (false, _) => Addr::Extent,
            (true, Layout::Morton) => Addr::Morton,
            (true, Layout::Linear) => Addr::Linear,
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Addr, Lanes};
    use std::arch::x86_64::*;
    use voxcast_format::{BrickIndexer, DType, Voxel};

    // The trilinear gathers follow `voxcast_volume::simd` (same offsets, clamps and lerps), but
    // take and return registers so they inline into the kernels' loops.

    /// Spread the low 8 bits of each lane so that bit i lands at bit 3i.
    #[inline(always)]
    unsafe fn spread16(v: __m512i) -> __m512i {
        let v = _mm512_and_si512(
            _mm512_or_si512(v, _mm512_slli_epi32::<8>(v)),
            _mm512_set1_epi32(0x0300F00F),
        );
        let v = _mm512_and_si512(
            _mm512_or_si512(v, _mm512_slli_epi32::<4>(v)),
            _mm512_set1_epi32(0x030C30C3),
        );
        _mm512_and_si512(
            _mm512_or_si512(v, _mm512_slli_epi32::<2>(v)),
            _mm512_set1_epi32(0x09249249),
        )
    }

    #[inline(always)]
    unsafe fn spread8(v: __m256i) -> __m256i {
        let v = _mm256_and_si256(
            _mm256_or_si256(v, _mm256_slli_epi32::<8>(v)),
            _mm256_set1_epi32(0x0300F00F),
        );
        let v = _mm256_and_si256(
            _mm256_or_si256(v, _mm256_slli_epi32::<4>(v)),
            _mm256_set1_epi32(0x030C30C3),
        );
        _mm256_and_si256(
            _mm256_or_si256(v, _mm256_slli_epi32::<2>(v)),
            _mm256_set1_epi32(0x09249249),
        )
    }

    /// 16 voxels at element indices `idx` (each below `len / size`), as f32.
    #[inline(always)]
    unsafe fn gather16<T: Voxel>(base: *const u8, len: usize, idx: __m512i) -> __m512 {
        match T::DTYPE.size() {
            4 => {
                let v = _mm512_i32gather_epi32::<4>(idx, base as *const i32);
                match T::DTYPE {
                    DType::F32 => _mm512_castsi512_ps(v),
                    _ => _mm512_cvtepu32_ps(v),
                }
            }
            s => {
                // Read 32 bits at the voxel's byte offset, clamped so the read ends inside the slice.
                let off = _mm512_mullo_epi32(idx, _mm512_set1_epi32(s as i32));
                let clamped = _mm512_min_epi32(off, _mm512_set1_epi32(len as i32 - 4));
                let shift = _mm512_slli_epi32::<3>(_mm512_sub_epi32(off, clamped));
                let v = _mm512_srlv_epi32(_mm512_i32gather_epi32::<1>(clamped, base as *const i32), shift);
                let bits = (s * 8) as u32;
                let v = match T::DTYPE {
                    DType::I8 | DType::I16 => {
                        let up = _mm512_set1_epi32((32 - bits) as i32);
                        _mm512_srav_epi32(_mm512_sllv_epi32(v, up), up)
                    }
                    _ => _mm512_and_si512(v, _mm512_set1_epi32(((1u64 << bits) - 1) as i32)),
                };
                _mm512_cvtepi32_ps(v)
            }
        }
    }

    /// 8 voxels at element indices `idx`, as f32 (not for u32, which AVX2 cannot convert).
    #[inline(always)]
    unsafe fn gather8<T: Voxel>(base: *const u8, len: usize, idx: __m256i) -> __m256 {
        match T::DTYPE.size() {
            4 => _mm256_i32gather_ps::<4>(base as *const f32, idx),
            s => {
                let off = _mm256_mullo_epi32(idx, _mm256_set1_epi32(s as i32));
                let clamped = _mm256_min_epi32(off, _mm256_set1_epi32(len as i32 - 4));
                let shift = _mm256_slli_epi32::<3>(_mm256_sub_epi32(off, clamped));
                let v = _mm256_srlv_epi32(_mm256_i32gather_epi32::<1>(base as *const i32, clamped), shift);
                let bits = (s * 8) as i32;
                let v = match T::DTYPE {
                    DType::I8 | DType::I16 => {
                        let up = _mm256_set1_epi32(32 - bits);
                        _mm256_srav_epi32(_mm256_sllv_epi32(v, up), up)
                    }
                    _ => _mm256_and_si256(v, _mm256_set1_epi32(((1u64 << bits) - 1) as i32)),
                };
                _mm256_cvtepi32_ps(v)
            }
        }
    }

    /// AVX-512: 16 lanes, mask registers.
    #[derive(Clone, Copy)]
    pub(crate) struct V16(__m512);

    impl Lanes for V16 {
        type M = __mmask16;
        type I = __m512i;
        const W: usize = 16;
        #[inline(always)]
        unsafe fn splat(v: f32) -> Self {
            V16(_mm512_set1_ps(v))
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            V16(_mm512_loadu_ps(p))
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            _mm512_storeu_ps(p, self.0)
        }
        #[inline(always)]
        unsafe fn add(self, o: Self) -> Self {
            V16(_mm512_add_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn sub(self, o: Self) -> Self {
            V16(_mm512_sub_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn mul(self, o: Self) -> Self {
            V16(_mm512_mul_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn fma(self, b: Self, c: Self) -> Self {
            V16(_mm512_fmadd_ps(self.0, b.0, c.0))
        }
        #[inline(always)]
        unsafe fn min(self, o: Self) -> Self {
            V16(_mm512_min_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn max(self, o: Self) -> Self {
            V16(_mm512_max_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn floor(self) -> Self {
            V16(_mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(
                self.0,
            ))
        }
        #[inline(always)]
        unsafe fn round(self) -> Self {
            V16(_mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(self.0))
        }
        #[inline(always)]
        unsafe fn pow2i(self) -> Self {
            let e = _mm512_add_epi32(_mm512_cvtps_epi32(self.0), _mm512_set1_epi32(127));
            V16(_mm512_castsi512_ps(_mm512_slli_epi32::<23>(e)))
        }
        #[inline(always)]
        unsafe fn ge(self, o: Self) -> __mmask16 {
            _mm512_cmp_ps_mask::<_CMP_GE_OQ>(self.0, o.0)
        }
        #[inline(always)]
        unsafe fn lt(self, o: Self) -> __mmask16 {
            _mm512_cmp_ps_mask::<_CMP_LT_OQ>(self.0, o.0)
        }
        #[inline(always)]
        unsafe fn unord(self, o: Self) -> __mmask16 {
            _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(self.0, o.0)
        }
        #[inline(always)]
        unsafe fn select(m: __mmask16, a: Self, b: Self) -> Self {
            V16(_mm512_mask_blend_ps(m, b.0, a.0))
        }
        #[inline(always)]
        unsafe fn andnot(a: __mmask16, b: __mmask16) -> __mmask16 {
            a & !b
        }
        #[inline(always)]
        unsafe fn bits(m: __mmask16) -> u64 {
            m as u64
        }
        #[inline(always)]
        unsafe fn from_bits(b: u64) -> __mmask16 {
            b as __mmask16
        }
        #[inline(always)]
        unsafe fn to_i(self) -> __m512i {
            _mm512_cvttps_epi32(self.0)
        }
        #[inline(always)]
        unsafe fn add_i(i: __m512i, k: i32) -> __m512i {
            _mm512_add_epi32(i, _mm512_set1_epi32(k))
        }
        #[inline(always)]
        unsafe fn mul_add_i(a: __m512i, k: i32, b: __m512i) -> __m512i {
            _mm512_add_epi32(_mm512_mullo_epi32(a, _mm512_set1_epi32(k)), b)
        }
        #[inline(always)]
        unsafe fn gather_voxels<T: Voxel>(data: &[T], i: __m512i) -> Self {
            V16(gather16::<T>(
                data.as_ptr() as *const u8,
                std::mem::size_of_val(data),
                i,
            ))
        }
        #[inline(always)]
        unsafe fn gather_entry(base: *const u64, i: __m512i) -> (Self, [Self; 3]) {
            // Lanes 0..8 and 8..16 as 64-bit gathers, then split the (sigma, colour) pairs.
            let lo = _mm512_i32gather_epi64::<8>(_mm512_castsi512_si256(i), base as *const i64);
            let hi = _mm512_i32gather_epi64::<8>(_mm512_extracti64x4_epi64::<1>(i), base as *const i64);
            let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
            let odd = _mm512_add_epi32(even, _mm512_set1_epi32(1));
            let sigma = _mm512_castsi512_ps(_mm512_permutex2var_epi32(lo, even, hi));
            let q = _mm512_permutex2var_epi32(lo, odd, hi);
            let m = _mm512_set1_epi32(1023);
            (
                V16(sigma),
                [
                    V16(_mm512_cvtepi32_ps(_mm512_and_si512(q, m))),
                    V16(_mm512_cvtepi32_ps(_mm512_and_si512(_mm512_srli_epi32::<10>(q), m))),
                    V16(_mm512_cvtepi32_ps(_mm512_and_si512(_mm512_srli_epi32::<20>(q), m))),
                ],
            )
        }
        #[inline(always)]
        unsafe fn trilinear<T: Voxel>(
            data: &[T],
            addr: Addr,
            ix: &BrickIndexer,
            edge: usize,
            x: Self,
            y: Self,
            z: Self,
        ) -> Self {
            let (base, len) = (data.as_ptr() as *const u8, std::mem::size_of_val(data));
            let maxc = _mm512_set1_ps((edge - 2) as f32);
            let zero = _mm512_setzero_ps();
            // Cell corner (clamped to [0, B-2]; NaN becomes 0) and fraction per axis.
            // Macros, not closures, so everything inlines under the caller's target features.
            macro_rules! c {
                ($p:expr) => {{
                    let p: __m512 = $p;
                    _mm512_min_ps(_mm512_max_ps(_mm512_roundscale_ps::<0x09>(p), zero), maxc)
                }};
            }
            let (cx, cy, cz) = (c!(x.0), c!(y.0), c!(z.0));
            let (fx, fy, fz) = (_mm512_sub_ps(x.0, cx), _mm512_sub_ps(y.0, cy), _mm512_sub_ps(z.0, cz));
            let (ux, uy, uz) = (
                _mm512_cvttps_epi32(cx),
                _mm512_cvttps_epi32(cy),
                _mm512_cvttps_epi32(cz),
            );
            let one = _mm512_set1_epi32(1);
            // Array offsets of the two corner planes per axis, for the brick's layout.
            // Full Morton bricks first: the common case.
            let (x0, x1, y0, y1, z0, z1) = if addr == Addr::Morton {
                (
                    spread16(ux),
                    spread16(_mm512_add_epi32(ux, one)),
                    _mm512_slli_epi32::<1>(spread16(uy)),
                    _mm512_slli_epi32::<1>(spread16(_mm512_add_epi32(uy, one))),
                    _mm512_slli_epi32::<2>(spread16(uz)),
                    _mm512_slli_epi32::<2>(spread16(_mm512_add_epi32(uz, one))),
                )
            } else if addr == Addr::Linear {
                let b = _mm512_set1_epi32(edge as i32);
                let bb = _mm512_set1_epi32((edge * edge) as i32);
                let y0 = _mm512_mullo_epi32(uy, b);
                let z0 = _mm512_mullo_epi32(uz, bb);
                (
                    ux,
                    _mm512_add_epi32(ux, one),
                    y0,
                    _mm512_add_epi32(y0, b),
                    z0,
                    _mm512_add_epi32(z0, bb),
                )
            } else {
                // An edge brick: row-major over its extent, each corner clamped to the last
                // valid voxel (what its indexer's tables hold).
                let [ex, ey, ez] = ix.extent().map(|e| _mm512_set1_epi32(e as i32 - 1));
                let (sy, sz) = (
                    _mm512_set1_epi32(ix.extent()[0] as i32),
                    _mm512_set1_epi32((ix.extent()[0] * ix.extent()[1]) as i32),
                );
                let (uy1, uz1) = (_mm512_add_epi32(uy, one), _mm512_add_epi32(uz, one));
                (
                    _mm512_min_epi32(ux, ex),
                    _mm512_min_epi32(_mm512_add_epi32(ux, one), ex),
                    _mm512_mullo_epi32(_mm512_min_epi32(uy, ey), sy),
                    _mm512_mullo_epi32(_mm512_min_epi32(uy1, ey), sy),
                    _mm512_mullo_epi32(_mm512_min_epi32(uz, ez), sz),
                    _mm512_mullo_epi32(_mm512_min_epi32(uz1, ez), sz),
                )
            };
            let (y0z0, y1z0, y0z1, y1z1) = (
                _mm512_add_epi32(y0, z0),
                _mm512_add_epi32(y1, z0),
                _mm512_add_epi32(y0, z1),
                _mm512_add_epi32(y1, z1),
            );
            macro_rules! g {
                ($a:expr, $b:expr) => {
                    gather16::<T>(base, len, _mm512_add_epi32($a, $b))
                };
            }
            macro_rules! l {
                ($a:expr, $b:expr, $t:expr) => {{
                    let a = $a;
                    _mm512_fmadd_ps(_mm512_sub_ps($b, a), $t, a)
                }};
            }
            let c00 = l!(g!(x0, y0z0), g!(x1, y0z0), fx);
            let c10 = l!(g!(x0, y1z0), g!(x1, y1z0), fx);
            let c01 = l!(g!(x0, y0z1), g!(x1, y0z1), fx);
            let c11 = l!(g!(x0, y1z1), g!(x1, y1z1), fx);
            V16(l!(l!(c00, c10, fy), l!(c01, c11, fy), fz))
        }
    }

    /// AVX2: 8 lanes, vector masks (all ones in a live lane).
    #[derive(Clone, Copy)]
    pub(crate) struct V8(__m256);

    impl Lanes for V8 {
        type M = __m256;
        type I = __m256i;
        const W: usize = 8;
        #[inline(always)]
        unsafe fn splat(v: f32) -> Self {
            V8(_mm256_set1_ps(v))
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            V8(_mm256_loadu_ps(p))
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            _mm256_storeu_ps(p, self.0)
        }
        #[inline(always)]
        unsafe fn add(self, o: Self) -> Self {
            V8(_mm256_add_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn sub(self, o: Self) -> Self {
            V8(_mm256_sub_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn mul(self, o: Self) -> Self {
            V8(_mm256_mul_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn fma(self, b: Self, c: Self) -> Self {
            V8(_mm256_fmadd_ps(self.0, b.0, c.0))
        }
        #[inline(always)]
        unsafe fn min(self, o: Self) -> Self {
            V8(_mm256_min_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn max(self, o: Self) -> Self {
            V8(_mm256_max_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn floor(self) -> Self {
            V8(_mm256_floor_ps(self.0))
        }
        #[inline(always)]
        unsafe fn round(self) -> Self {
            V8(_mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
                self.0,
            ))
        }
        #[inline(always)]
        unsafe fn pow2i(self) -> Self {
            let e = _mm256_add_epi32(_mm256_cvtps_epi32(self.0), _mm256_set1_epi32(127));
            V8(_mm256_castsi256_ps(_mm256_slli_epi32::<23>(e)))
        }
        #[inline(always)]
        unsafe fn ge(self, o: Self) -> __m256 {
            _mm256_cmp_ps::<_CMP_GE_OQ>(self.0, o.0)
        }
        #[inline(always)]
        unsafe fn lt(self, o: Self) -> __m256 {
            _mm256_cmp_ps::<_CMP_LT_OQ>(self.0, o.0)
        }
        #[inline(always)]
        unsafe fn unord(self, o: Self) -> __m256 {
            _mm256_cmp_ps::<_CMP_UNORD_Q>(self.0, o.0)
        }
        #[inline(always)]
        unsafe fn select(m: __m256, a: Self, b: Self) -> Self {
            V8(_mm256_blendv_ps(b.0, a.0, m))
        }
        #[inline(always)]
        unsafe fn andnot(a: __m256, b: __m256) -> __m256 {
            _mm256_andnot_ps(b, a)
        }
        #[inline(always)]
        unsafe fn bits(m: __m256) -> u64 {
            _mm256_movemask_ps(m) as u32 as u64
        }
        #[inline(always)]
        unsafe fn from_bits(b: u64) -> __m256 {
            let lane = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
            let v = _mm256_and_si256(_mm256_set1_epi32((b & 0xff) as i32), lane);
            _mm256_castsi256_ps(_mm256_cmpeq_epi32(v, lane))
        }
        #[inline(always)]
        unsafe fn to_i(self) -> __m256i {
            _mm256_cvttps_epi32(self.0)
        }
        #[inline(always)]
        unsafe fn add_i(i: __m256i, k: i32) -> __m256i {
            _mm256_add_epi32(i, _mm256_set1_epi32(k))
        }
        #[inline(always)]
        unsafe fn mul_add_i(a: __m256i, k: i32, b: __m256i) -> __m256i {
            _mm256_add_epi32(_mm256_mullo_epi32(a, _mm256_set1_epi32(k)), b)
        }
        #[inline(always)]
        unsafe fn gather_voxels<T: Voxel>(data: &[T], i: __m256i) -> Self {
            V8(gather8::<T>(data.as_ptr() as *const u8, std::mem::size_of_val(data), i))
        }
        #[inline(always)]
        unsafe fn gather_entry(base: *const u64, i: __m256i) -> (Self, [Self; 3]) {
            // Lanes 0..4 and 4..8 as 64-bit gathers, then split the (sigma, colour) pairs:
            // the shuffles give [0 1 4 5 | 2 3 6 7], the permute restores lane order.
            let lo = _mm256_i32gather_epi64::<8>(base as *const i64, _mm256_castsi256_si128(i));
            let hi = _mm256_i32gather_epi64::<8>(base as *const i64, _mm256_extracti128_si256::<1>(i));
            let (lo, hi) = (_mm256_castsi256_ps(lo), _mm256_castsi256_ps(hi));
            macro_rules! fix {
                ($v:expr) => {
                    _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd($v)))
                };
            }
            let sigma = fix!(_mm256_shuffle_ps::<0b10_00_10_00>(lo, hi));
            let q = _mm256_castps_si256(fix!(_mm256_shuffle_ps::<0b11_01_11_01>(lo, hi)));
            let m = _mm256_set1_epi32(1023);
            (
                V8(sigma),
                [
                    V8(_mm256_cvtepi32_ps(_mm256_and_si256(q, m))),
                    V8(_mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srli_epi32::<10>(q), m))),
                    V8(_mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srli_epi32::<20>(q), m))),
                ],
            )
        }
        #[inline(always)]
        unsafe fn trilinear<T: Voxel>(
            data: &[T],
            addr: Addr,
            ix: &BrickIndexer,
            edge: usize,
            x: Self,
            y: Self,
            z: Self,
        ) -> Self {
            let (base, len) = (data.as_ptr() as *const u8, std::mem::size_of_val(data));
            let maxc = _mm256_set1_ps((edge - 2) as f32);
            let zero = _mm256_setzero_ps();
            // Macros, not closures, so everything inlines under the caller's target features.
            macro_rules! c {
                ($p:expr) => {{
                    let p: __m256 = $p;
                    _mm256_min_ps(_mm256_max_ps(_mm256_floor_ps(p), zero), maxc)
                }};
            }
            let (cx, cy, cz) = (c!(x.0), c!(y.0), c!(z.0));
            let (fx, fy, fz) = (_mm256_sub_ps(x.0, cx), _mm256_sub_ps(y.0, cy), _mm256_sub_ps(z.0, cz));
            let (ux, uy, uz) = (
                _mm256_cvttps_epi32(cx),
                _mm256_cvttps_epi32(cy),
                _mm256_cvttps_epi32(cz),
            );
            let one = _mm256_set1_epi32(1);
            // Full Morton bricks first: the common case.
            let (x0, x1, y0, y1, z0, z1) = if addr == Addr::Morton {
                (
                    spread8(ux),
                    spread8(_mm256_add_epi32(ux, one)),
                    _mm256_slli_epi32::<1>(spread8(uy)),
                    _mm256_slli_epi32::<1>(spread8(_mm256_add_epi32(uy, one))),
                    _mm256_slli_epi32::<2>(spread8(uz)),
                    _mm256_slli_epi32::<2>(spread8(_mm256_add_epi32(uz, one))),
                )
            } else if addr == Addr::Linear {
                let b = _mm256_set1_epi32(edge as i32);
                let bb = _mm256_set1_epi32((edge * edge) as i32);
                let y0 = _mm256_mullo_epi32(uy, b);
                let z0 = _mm256_mullo_epi32(uz, bb);
                (
                    ux,
                    _mm256_add_epi32(ux, one),
                    y0,
                    _mm256_add_epi32(y0, b),
                    z0,
                    _mm256_add_epi32(z0, bb),
                )
            } else {
                // An edge brick: as in the AVX-512 kernel.
                let [ex, ey, ez] = ix.extent().map(|e| _mm256_set1_epi32(e as i32 - 1));
                let (sy, sz) = (
                    _mm256_set1_epi32(ix.extent()[0] as i32),
                    _mm256_set1_epi32((ix.extent()[0] * ix.extent()[1]) as i32),
                );
                let (uy1, uz1) = (_mm256_add_epi32(uy, one), _mm256_add_epi32(uz, one));
                (
                    _mm256_min_epi32(ux, ex),
                    _mm256_min_epi32(_mm256_add_epi32(ux, one), ex),
                    _mm256_mullo_epi32(_mm256_min_epi32(uy, ey), sy),
                    _mm256_mullo_epi32(_mm256_min_epi32(uy1, ey), sy),
                    _mm256_mullo_epi32(_mm256_min_epi32(uz, ez), sz),
                    _mm256_mullo_epi32(_mm256_min_epi32(uz1, ez), sz),
                )
            };
            let (y0z0, y1z0, y0z1, y1z1) = (
                _mm256_add_epi32(y0, z0),
                _mm256_add_epi32(y1, z0),
                _mm256_add_epi32(y0, z1),
                _mm256_add_epi32(y1, z1),
            );
            macro_rules! g {
                ($a:expr, $b:expr) => {
                    gather8::<T>(base, len, _mm256_add_epi32($a, $b))
                };
            }
            macro_rules! l {
                ($a:expr, $b:expr, $t:expr) => {{
                    let a = $a;
                    _mm256_fmadd_ps(_mm256_sub_ps($b, a), $t, a)
                }};
            }
            let c00 = l!(g!(x0, y0z0), g!(x1, y0z0), fx);
            let c10 = l!(g!(x0, y1z0), g!(x1, y1z0), fx);
            let c01 = l!(g!(x0, y0z1), g!(x1, y0z1), fx);
            let c11 = l!(g!(x0, y1z1), g!(x1, y1z1), fx);
            V8(l!(l!(c00, c10, fy), l!(c01, c11, fy), fz))
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::{V16, V8};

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

/// Bilinear `lerp` helper: `a + (b - a) t`, fused.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn lerp<V: Lanes>(a: V, b: V, t: V) -> V {
    b.sub(a).fma(t, a)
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
    bo: [V; 3],
    bd: [V; 3],
}

#[cfg(target_arch = "x86_64")]
impl<V: Lanes, T: Voxel> VecSample<V> for BrickVec<'_, V, T> {
    #[inline(always)]
    unsafe fn at(&self, t: V) -> V {
        let (bo, bd) = (&self.bo, &self.bd);
        match self.brick {
            Brick::Stored(data, ix) => V::trilinear::<T>(
                data,
                self.addr,
                ix,
                self.edge,
                t.fma(bd[0], bo[0]),
                t.fma(bd[1], bo[1]),
                t.fma(bd[2], bo[2]),
            ),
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
unsafe fn march<V: Lanes, S: VecSample<V>, const PRE: bool>(
    s: &S,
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
        let val = s.at(pos);
        // TF lookup and compositing (dead lanes add 0).
        let (sigma, col, len) = if PRE {
            let (s, col) = preint_v(tables, sf, val);
            (s, col, pos.sub(prev))
        } else {
            let (s, col) = point_v(tables, val);
            (s, col, h)
        };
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
unsafe fn lanes<V: Lanes, T: Voxel, const N: usize, const W: usize, const PRE: bool>(
    a: &BrickArgs<'_, T>,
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
        assert!(
            std::mem::size_of_val(data) >= 4,
            "bricks under 4 bytes take the scalar kernel"
        );
        assert!(data.len() >= ix.voxels() && ix.edge() as usize == a.edge && (16..=256).contains(&a.edge));
        assert!(T::DTYPE != DType::U32 || V::W == 16, "AVX2 cannot convert u32 voxels");
        addr = Addr::of(ix);
    }
    let s = BrickVec {
        brick: a.brick,
        addr,
        edge: a.edge,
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
    let n = march::<V, _, PRE>(&s, a.tables, a.h, a.thr, next, ld!(ta), ld!(tb), mask, &mut c, &mut tr);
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
    let n = march::<V, _, PRE>(&s, tables, dt, thr, next, ta, tb, pk.live_mask(), &mut c, &mut tr);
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
    lanes::<V16, T, N, 16, PRE>(a, pk, base, ta, tb, mask)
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
    lanes::<V8, T, N, 8, PRE>(a, pk, base, ta, tb, mask)
}

/// A stored brick under 4 bytes (an edge brick of a volume one voxel thin on two axes): too short
/// for the vector kernels' 32-bit gathers, so the scalar kernel takes its lanes (its indexer
/// fits by the `BrickIndexer` invariant).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn tiny<T: Voxel>(a: &BrickArgs<'_, T>) -> bool {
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
            let fma = std::arch::is_x86_feature_detected!("fma");
            let has512 = Isa::detect() == Isa::Avx512;
            let has2 = std::arch::is_x86_feature_detected!("avx2") && fma;
            let pre = tables.preintegrated();
            for (name, present) in [("avx512", has512), ("avx2", has2)] {
                if !present {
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

    #[test]
    fn exp_neg_vector_matches_scalar() {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            #[target_feature(enable = "avx2,fma")]
            unsafe fn run(x: &[f32; 8], out: &mut [f32; 8]) {
                exp_neg_v(V8::load(x.as_ptr())).store(out.as_mut_ptr());
            }
            let mut x = 0f32;
            while x < 90.0 {
                let xs: [f32; 8] = std::array::from_fn(|i| x + i as f32 * 0.0013);
                let mut out = [0f32; 8];
                // SAFETY: AVX2 and FMA were detected above.
                unsafe { run(&xs, &mut out) };
                for i in 0..8 {
                    let (s, v) = (exp_neg(xs[i]), out[i]);
                    assert!((s - v).abs() <= 4e-7 * s + 1e-38, "x={}: {v} vs {s}", xs[i]);
                }
                x += 0.0377;
            }
        }
    }
}
