//! The one SIMD layer: a lane trait over vector width, with each primitive a one-to-one map onto
//! an intrinsic, and the trilinear brick sample written once over it.
//!
//! [`Lanes`] is implemented for AVX-512 ([`V16`]: 16 lanes, mask registers) and AVX2 ([`V8`]: 8
//! lanes, vector masks). Generic code over it ([`trilinear`] here; TF lookup, `exp` and
//! compositing in `voxcast-render`) is `#[inline(always)]` and instantiated inside one
//! `#[target_feature]` entry point per instruction set (enabling exactly
//! [`crate::isa::AVX512_FEATURES`] or [`crate::isa::AVX2_FEATURES`]), so it compiles to
//! straight-line vector code. The scalar reference every instance is tested against is
//! [`crate::sampler::sample_brick`].
//!
//! The trait is sealed: the generic code's memory safety rests on every implementation's gathers
//! reading only the bytes their contract names.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code, unused_imports))]

use voxcast_format::{BrickIndexer, Layout, Voxel};

mod sealed {
    pub trait Sealed {}
}
use sealed::Sealed;

/// A vector of `W` f32 lanes with a lane mask and an i32 twin, over one instruction set.
///
/// # Safety
/// Every method is `unsafe` for one reason: it may only run where the implementation's
/// instruction set is present (see [`crate::isa::Isa::detect`]). The pointer and gather methods
/// state their bounds besides.
// The contract above is each method's `# Safety` section.
#[allow(clippy::missing_safety_doc)]
pub trait Lanes: Copy + Sealed {
    /// A lane mask.
    type M: Copy;
    /// A vector of `W` i32 lanes.
    type I: Copy;
    /// Lanes per vector.
    const W: usize;
    unsafe fn splat(v: f32) -> Self;
    /// Load `W` floats from `p` (unaligned; `p..p + W` readable).
    unsafe fn load(p: *const f32) -> Self;
    /// Store `W` floats to `p` (unaligned; `p..p + W` writable).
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
    unsafe fn splat_i(k: i32) -> Self::I;
    unsafe fn add_i(i: Self::I, k: i32) -> Self::I;
    /// `a * k + b` (wrapping).
    unsafe fn mul_add_i(a: Self::I, k: i32, b: Self::I) -> Self::I;
    unsafe fn add_ii(a: Self::I, b: Self::I) -> Self::I;
    /// Low 32 bits of the product.
    unsafe fn mul_ii(a: Self::I, b: Self::I) -> Self::I;
    /// Signed minimum.
    unsafe fn min_ii(a: Self::I, b: Self::I) -> Self::I;
    unsafe fn and_ii(a: Self::I, b: Self::I) -> Self::I;
    unsafe fn or_ii(a: Self::I, b: Self::I) -> Self::I;
    /// Shift each lane left by `K` bits (`K` in 1, 2, 4 or 8: what the Morton spread needs).
    unsafe fn shl_i<const K: i32>(a: Self::I) -> Self::I;
    /// `data[i]` per lane as f32. Every `i` must be below `data.len()`, the byte offsets below
    /// 2^31 - 4, and `size_of_val(data) >= 4` (1- and 2-byte voxels are read as 32 bits at an
    /// offset clamped to end inside the slice). AVX2 cannot convert u32 voxels ([`V8`] reads
    /// them as f32 bits): callers keep u32 data off [`V8`].
    unsafe fn gather_voxels<T: Voxel>(data: &[T], i: Self::I) -> Self;
    /// Table entry `base[i]` per lane (a packed `u64`: extinction as f32 bits in the low half,
    /// three 10-bit colour channels above), with 64-bit gathers; every `base + i` readable.
    unsafe fn gather_entry(base: *const u64, i: Self::I) -> (Self, [Self; 3]);
}

/// How the vector kernels form a brick's voxel offsets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Addr {
    /// A full Morton brick (edge a power of two): bit spreading.
    Morton,
    /// A full row-major brick: strides B and B^2.
    Linear,
    /// An edge brick: row-major strides over its extent, corners clamped to its last voxel.
    Extent,
}

impl Addr {
    /// How the offsets of `ix`'s brick are formed: what its tables hold.
    pub fn of(ix: &BrickIndexer) -> Addr {
        match (ix.is_full(), ix.layout()) {
            (false, _) => Addr::Extent,
            (true, Layout::Morton) => Addr::Morton,
            (true, Layout::Linear) => Addr::Linear,
        }
    }
}

/// Whether [`trilinear`] may sample a brick of `ix` held in `data`: `ix`'s edge is `edge`, in
/// `16..=256` (a power of two for Morton, which [`voxcast_format::BrickIndexer::new`] enforces),
/// `data` holds its `ix.voxels()` voxels and at least 4 bytes. Then every offset the vector
/// code forms equals a table sum of `ix`, below `ix.voxels()` (the indexer's invariant).
pub fn brick_fits<T: Voxel>(data: &[T], ix: &BrickIndexer, edge: usize) -> bool {
    (16..=256).contains(&edge)
        && ix.edge() as usize == edge
        && (ix.layout() == Layout::Linear || edge.is_power_of_two())
        && data.len() >= ix.voxels()
        && std::mem::size_of_val(data) >= 4
}

/// Spread the low 8 bits of each lane so that bit i lands at bit 3i.
#[inline(always)]
unsafe fn spread<V: Lanes>(v: V::I) -> V::I {
    let v = V::and_ii(V::or_ii(v, V::shl_i::<8>(v)), V::splat_i(0x0300F00F));
    let v = V::and_ii(V::or_ii(v, V::shl_i::<4>(v)), V::splat_i(0x030C30C3));
    V::and_ii(V::or_ii(v, V::shl_i::<2>(v)), V::splat_i(0x09249249))
}

/// `a + (b - a) t`, fused.
///
/// # Safety
/// `V`'s instruction set is present.
#[inline(always)]
pub unsafe fn lerp<V: Lanes>(a: V, b: V, t: V) -> V {
    b.sub(a).fma(t, a)
}

/// Trilinear samples of a stored brick at brick-local coordinates `x, y, z`, each clamped to the
/// brick's cells `[0, B-2]` (a NaN coordinate reads cell 0): the arithmetic of
/// [`crate::sampler::sample_brick`] with fused lerps. Offsets by `addr`: a full brick's layout,
/// or an edge brick's row-major extent, corners clamped to its last valid voxel.
///
/// # Safety
/// `V`'s instruction set is present, [`brick_fits`]`(data, ix, edge)` holds, `addr` is
/// [`Addr::of`]`(ix)`, and `T` is not u32 when `V` is [`V8`].
#[inline(always)]
pub unsafe fn trilinear<V: Lanes, T: Voxel>(
    data: &[T],
    addr: Addr,
    ix: &BrickIndexer,
    edge: usize,
    x: V,
    y: V,
    z: V,
) -> V {
    let (zero, maxc) = (V::splat(0.0), V::splat((edge - 2) as f32));
    // Cell corner (clamped to [0, B-2]; NaN becomes 0) and fraction per axis.
    let (cx, cy, cz) = (
        x.floor().max(zero).min(maxc),
        y.floor().max(zero).min(maxc),
        z.floor().max(zero).min(maxc),
    );
    let (fx, fy, fz) = (x.sub(cx), y.sub(cy), z.sub(cz));
    let (ux, uy, uz) = (cx.to_i(), cy.to_i(), cz.to_i());
    let one = V::splat_i(1);
    let (ux1, uy1, uz1) = (V::add_ii(ux, one), V::add_ii(uy, one), V::add_ii(uz, one));
    // Array offsets of the two corner planes per axis, for the brick's layout.
    // Full Morton bricks first: the common case.
    let (x0, x1, y0, y1, z0, z1) = if addr == Addr::Morton {
        (
            spread::<V>(ux),
            spread::<V>(ux1),
            V::shl_i::<1>(spread::<V>(uy)),
            V::shl_i::<1>(spread::<V>(uy1)),
            V::shl_i::<2>(spread::<V>(uz)),
            V::shl_i::<2>(spread::<V>(uz1)),
        )
    } else if addr == Addr::Linear {
        let (b, bb) = (V::splat_i(edge as i32), V::splat_i((edge * edge) as i32));
        let (y0, z0) = (V::mul_ii(uy, b), V::mul_ii(uz, bb));
        (ux, ux1, y0, V::add_ii(y0, b), z0, V::add_ii(z0, bb))
    } else {
        // An edge brick: row-major over its extent, each corner clamped to the last valid voxel
        // (what its indexer's tables hold).
        let [ex, ey, ez] = ix.extent().map(|e| V::splat_i(e as i32 - 1));
        let (sy, sz) = (
            V::splat_i(ix.extent()[0] as i32),
            V::splat_i((ix.extent()[0] * ix.extent()[1]) as i32),
        );
        (
            V::min_ii(ux, ex),
            V::min_ii(ux1, ex),
            V::mul_ii(V::min_ii(uy, ey), sy),
            V::mul_ii(V::min_ii(uy1, ey), sy),
            V::mul_ii(V::min_ii(uz, ez), sz),
            V::mul_ii(V::min_ii(uz1, ez), sz),
        )
    };
    let (y0z0, y1z0, y0z1, y1z1) = (
        V::add_ii(y0, z0),
        V::add_ii(y1, z0),
        V::add_ii(y0, z1),
        V::add_ii(y1, z1),
    );
    // Macros, not closures: a closure would not inherit the caller's target features.
    macro_rules! g {
        ($a:expr, $b:expr) => {
            V::gather_voxels::<T>(data, V::add_ii($a, $b))
        };
    }
    let c00 = lerp(g!(x0, y0z0), g!(x1, y0z0), fx);
    let c10 = lerp(g!(x0, y1z0), g!(x1, y1z0), fx);
    let c01 = lerp(g!(x0, y0z1), g!(x1, y0z1), fx);
    let c11 = lerp(g!(x0, y1z1), g!(x1, y1z1), fx);
    lerp(lerp(c00, c10, fy), lerp(c01, c11, fy), fz)
}

mod x86 {
    use super::{Lanes, Sealed};
    use std::arch::x86_64::*;
    use voxcast_format::{DType, Voxel};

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
    pub struct V16(__m512);

    impl Sealed for V16 {}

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
        unsafe fn splat_i(k: i32) -> __m512i {
            _mm512_set1_epi32(k)
        }
        #[inline(always)]
        unsafe fn add_ii(a: __m512i, b: __m512i) -> __m512i {
            _mm512_add_epi32(a, b)
        }
        #[inline(always)]
        unsafe fn mul_ii(a: __m512i, b: __m512i) -> __m512i {
            _mm512_mullo_epi32(a, b)
        }
        #[inline(always)]
        unsafe fn min_ii(a: __m512i, b: __m512i) -> __m512i {
            _mm512_min_epi32(a, b)
        }
        #[inline(always)]
        unsafe fn and_ii(a: __m512i, b: __m512i) -> __m512i {
            _mm512_and_si512(a, b)
        }
        #[inline(always)]
        unsafe fn or_ii(a: __m512i, b: __m512i) -> __m512i {
            _mm512_or_si512(a, b)
        }
        #[inline(always)]
        unsafe fn shl_i<const K: i32>(a: __m512i) -> __m512i {
            // AVX-512's immediate is a u32 and AVX2's an i32: a match on the constant (folded at
            // compile time) bridges them without generic const expressions.
            match K {
                1 => _mm512_slli_epi32::<1>(a),
                2 => _mm512_slli_epi32::<2>(a),
                4 => _mm512_slli_epi32::<4>(a),
                8 => _mm512_slli_epi32::<8>(a),
                _ => unreachable!("shift by {K}"),
            }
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
    }

    /// AVX2: 8 lanes, vector masks (all ones in a live lane).
    #[derive(Clone, Copy)]
    pub struct V8(__m256);

    impl Sealed for V8 {}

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
        unsafe fn splat_i(k: i32) -> __m256i {
            _mm256_set1_epi32(k)
        }
        #[inline(always)]
        unsafe fn add_ii(a: __m256i, b: __m256i) -> __m256i {
            _mm256_add_epi32(a, b)
        }
        #[inline(always)]
        unsafe fn mul_ii(a: __m256i, b: __m256i) -> __m256i {
            _mm256_mullo_epi32(a, b)
        }
        #[inline(always)]
        unsafe fn min_ii(a: __m256i, b: __m256i) -> __m256i {
            _mm256_min_epi32(a, b)
        }
        #[inline(always)]
        unsafe fn and_ii(a: __m256i, b: __m256i) -> __m256i {
            _mm256_and_si256(a, b)
        }
        #[inline(always)]
        unsafe fn or_ii(a: __m256i, b: __m256i) -> __m256i {
            _mm256_or_si256(a, b)
        }
        #[inline(always)]
        unsafe fn shl_i<const K: i32>(a: __m256i) -> __m256i {
            _mm256_slli_epi32::<K>(a)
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
    }
}
#[cfg(target_arch = "x86_64")]
pub use x86::{V16, V8};
