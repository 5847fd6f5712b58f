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
    /// Correctly rounded, as scalar `/`.
    unsafe fn div(self, o: Self) -> Self;
    /// Correctly rounded, as scalar `sqrt`.
    unsafe fn sqrt(self) -> Self;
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
    /// Signed maximum.
    unsafe fn max_ii(a: Self::I, b: Self::I) -> Self::I;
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
    Cell::at(data, addr, ix, edge, [x, y, z]).value()
}

/// The cell of a [`trilinear`] sample: fractions, corner index and plane offsets per axis, and its
/// eight corner voxels. Kept by the shaded kernel, whose gradient ([`Cell::sides`]) reuses the
/// corners.
pub struct Cell<V: Lanes> {
    f: [V; 3],
    /// The cell's corner index per axis, in `[0, B-2]`.
    u: [V::I; 3],
    /// Offsets of the planes `u` and `u + 1` per axis.
    o: [[V::I; 2]; 3],
    /// Corner voxels, `c[x][y][z]`.
    c: [[[V; 2]; 2]; 2],
}

impl<V: Lanes> Cell<V> {
    /// The cell of brick-local `p`, each coordinate clamped to the brick's cells `[0, B-2]` (a
    /// NaN coordinate reads cell 0), with its corners read. Offsets by `addr`: a full brick's
    /// layout, or an edge brick's row-major extent, corners clamped to its last valid voxel.
    ///
    /// # Safety
    /// As [`trilinear`].
    #[inline(always)]
    pub unsafe fn at<T: Voxel>(data: &[T], addr: Addr, ix: &BrickIndexer, edge: usize, p: [V; 3]) -> Cell<V> {
        let (zero, maxc) = (V::splat(0.0), V::splat((edge - 2) as f32));
        let pl = Planes::of(addr, ix, edge);
        let mut f = [zero; 3];
        let mut u = [V::splat_i(0); 3];
        let mut o = [[V::splat_i(0); 2]; 3];
        // Written per axis: `Planes::at` takes its axis as a constant.
        macro_rules! axis {
            ($a:expr) => {{
                let c = p[$a].floor().max(zero).min(maxc);
                f[$a] = p[$a].sub(c);
                u[$a] = c.to_i();
                o[$a] = [pl.at::<V, $a>(u[$a]), pl.at::<V, $a>(V::add_i(u[$a], 1))];
            }};
        }
        axis!(0);
        axis!(1);
        axis!(2);
        macro_rules! g {
            ($x:expr, $y:expr, $z:expr) => {
                V::gather_voxels::<T>(data, V::add_ii(o[0][$x], V::add_ii(o[1][$y], o[2][$z])))
            };
        }
        let c = [
            [[g!(0, 0, 0), g!(0, 0, 1)], [g!(0, 1, 0), g!(0, 1, 1)]],
            [[g!(1, 0, 0), g!(1, 0, 1)], [g!(1, 1, 0), g!(1, 1, 1)]],
        ];
        Cell { f, u, o, c }
    }

    /// The trilinear sample: lerps along x, then y, then z, fused.
    ///
    /// # Safety
    /// `V`'s instruction set is present.
    #[inline(always)]
    pub unsafe fn value(&self) -> V {
        let (c, [fx, fy, fz]) = (&self.c, self.f);
        let c00 = lerp(c[0][0][0], c[1][0][0], fx);
        let c10 = lerp(c[0][1][0], c[1][1][0], fx);
        let c01 = lerp(c[0][0][1], c[1][0][1], fx);
        let c11 = lerp(c[0][1][1], c[1][1][1], fx);
        lerp(lerp(c00, c10, fy), lerp(c01, c11, fy), fz)
    }

    /// The interpolant one voxel each side of the sample along each axis `a`: `[T(p - e_a),
    /// T(p + e_a)]` (`T` as [`Cell::value`], up to rounding: the six samples share this cell's
    /// fractions), from the 24 voxels of the planes `u - 1` and `u + 2` around the cell and its
    /// corners, instead of six samples' 48. The central difference is their difference. Side
    /// `T(p - e_a)` is meaningful where `p[a] >= 1`, `T(p + e_a)` where `p[a] <= B - 2` (the
    /// neighbour inside the brick); elsewhere it is some value of the brick's voxels (the planes
    /// clamp to `[0, B-1]`, so every read stays inside it).
    ///
    /// # Safety
    /// As [`trilinear`], with the `data`, `addr`, `ix` and `edge` of [`Cell::at`].
    #[inline(always)]
    pub unsafe fn sides<T: Voxel>(&self, data: &[T], addr: Addr, ix: &BrickIndexer, edge: usize) -> [[V; 2]; 3] {
        let pl = Planes::of(addr, ix, edge);
        let (zero_i, top) = (V::splat_i(0), V::splat_i(edge as i32 - 1));
        let [fx, fy, fz] = self.f;
        // The outer planes u - 1 and u + 2 per axis, clamped to [0, B-1] (u is in [0, B-2]).
        let mut out = [[zero_i; 2]; 3];
        macro_rules! axis {
            ($a:expr) => {{
                let u = self.u[$a];
                out[$a] = [
                    pl.at::<V, $a>(V::max_ii(V::add_i(u, -1), zero_i)),
                    pl.at::<V, $a>(V::min_ii(V::add_i(u, 2), top)),
                ];
            }};
        }
        axis!(0);
        axis!(1);
        axis!(2);
        let (o, c) = (&self.o, &self.c);
        macro_rules! g {
            ($x:expr, $y:expr, $z:expr) => {
                V::gather_voxels::<T>(data, V::add_ii($x, V::add_ii($y, $z)))
            };
        }
        // Along one axis, the lerps at the planes (u - 1, u) and (u + 1, u + 2): the two sides.
        macro_rules! sides {
            ($v0:expr, $v1:expr, $v2:expr, $v3:expr, $t:expr) => {
                [lerp($v0, $v1, $t), lerp($v2, $v3, $t)]
            };
        }
        // Bilinear over the other two axes, both sides.
        macro_rules! bil {
            ($s00:expr, $s10:expr, $s01:expr, $s11:expr, $u:expr, $v:expr) => {{
                let (a, b, c, d) = ($s00, $s10, $s01, $s11);
                [
                    lerp(lerp(a[0], b[0], $u), lerp(c[0], d[0], $u), $v),
                    lerp(lerp(a[1], b[1], $u), lerp(c[1], d[1], $u), $v),
                ]
            }};
        }
        macro_rules! sx {
            ($j:expr, $k:expr) => {
                sides!(
                    g!(out[0][0], o[1][$j], o[2][$k]),
                    c[0][$j][$k],
                    c[1][$j][$k],
                    g!(out[0][1], o[1][$j], o[2][$k]),
                    fx
                )
            };
        }
        macro_rules! sy {
            ($i:expr, $k:expr) => {
                sides!(
                    g!(o[0][$i], out[1][0], o[2][$k]),
                    c[$i][0][$k],
                    c[$i][1][$k],
                    g!(o[0][$i], out[1][1], o[2][$k]),
                    fy
                )
            };
        }
        macro_rules! sz {
            ($i:expr, $j:expr) => {
                sides!(
                    g!(o[0][$i], o[1][$j], out[2][0]),
                    c[$i][$j][0],
                    c[$i][$j][1],
                    g!(o[0][$i], o[1][$j], out[2][1]),
                    fz
                )
            };
        }
        [
            bil!(sx!(0, 0), sx!(1, 0), sx!(0, 1), sx!(1, 1), fy, fz),
            bil!(sy!(0, 0), sy!(1, 0), sy!(0, 1), sy!(1, 1), fx, fz),
            bil!(sz!(0, 0), sz!(1, 0), sz!(0, 1), sz!(1, 1), fx, fy),
        ]
    }
}

/// The array offset of a voxel plane of a brick, per axis: the one place the vector code forms
/// offsets from a layout.
#[derive(Clone, Copy)]
struct Planes {
    morton: bool,
    /// Last index per axis (an edge brick's corners clamp to its last valid voxel), and stride.
    last: [i32; 3],
    stride: [i32; 3],
}

impl Planes {
    #[inline(always)]
    fn of(addr: Addr, ix: &BrickIndexer, edge: usize) -> Planes {
        let e = match addr {
            Addr::Extent => ix.extent().map(|v| v as i32),
            Addr::Morton | Addr::Linear => [edge as i32; 3],
        };
        Planes {
            morton: addr == Addr::Morton,
            last: e.map(|v| v - 1),
            stride: [1, e[0], e[0] * e[1]],
        }
    }

    /// Offset of plane `u` (each lane in `[0, B-1]`) along axis `A`. Morton: the index's bits
    /// spread to every third bit; row-major: the index (clamped to the extent) times the stride.
    #[inline(always)]
    unsafe fn at<V: Lanes, const A: usize>(&self, u: V::I) -> V::I {
        if self.morton {
            let s = spread::<V>(u);
            match A {
                0 => s,
                1 => V::shl_i::<1>(s),
                _ => V::shl_i::<2>(s),
            }
        } else {
            let u = V::min_ii(u, V::splat_i(self.last[A]));
            if A == 0 {
                u
            } else {
                V::mul_ii(u, V::splat_i(self.stride[A]))
            }
        }
    }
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
        unsafe fn div(self, o: Self) -> Self {
            V16(_mm512_div_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn sqrt(self) -> Self {
            V16(_mm512_sqrt_ps(self.0))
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
        unsafe fn max_ii(a: __m512i, b: __m512i) -> __m512i {
            _mm512_max_epi32(a, b)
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
        unsafe fn div(self, o: Self) -> Self {
            V8(_mm256_div_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn sqrt(self) -> Self {
            V8(_mm256_sqrt_ps(self.0))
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
        unsafe fn max_ii(a: __m256i, b: __m256i) -> __m256i {
            _mm256_max_epi32(a, b)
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
