//! Vectorised trilinear brick samplers: N lanes (8 or 16) at once, with hardware gathers.
//!
//! [`sample_brick_lanes`] picks, once per process, the widest kernel the CPU runs: AVX-512 (16
//! lanes per instruction), AVX2 (8 lanes), or the portable scalar loop. The choice can be forced
//! with the environment variable `VOXCAST_SIMD=scalar|avx2|avx512` (for comparisons and tests).
//!
//! Gathers read 32 bits per lane. For 1- and 2-byte voxels the read offset is clamped so that it
//! never passes the brick's last byte (the value is then shifted out of the high bytes), so a
//! brick that ends a mapping is never over-read. A brick of under 4 bytes (an edge brick of a
//! volume one voxel thin on two axes) takes the scalar loop.
//!
//! A full brick's offsets are computed from its layout (Morton bit spreading or row-major
//! strides); an edge brick's are row-major strides over its extent, each corner clamped to the
//! last valid voxel (the same offsets its indexer's tables hold).

use crate::sampler::sample_brick;
use std::sync::OnceLock;
use voxcast_format::{BrickIndexer, DType, Layout, Voxel};

/// Which kernel family runs the vectorised samplers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum SimdLevel {
    Scalar,
    Avx2,
    Avx512,
}

impl SimdLevel {
    /// The widest level this CPU supports.
    pub fn detect() -> SimdLevel {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return SimdLevel::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                return SimdLevel::Avx2;
            }
        }
        SimdLevel::Scalar
    }

    pub fn name(self) -> &'static str {
        match self {
            SimdLevel::Scalar => "scalar",
            SimdLevel::Avx2 => "avx2",
            SimdLevel::Avx512 => "avx512",
        }
    }

    /// Lanes per instruction of this level.
    pub fn lanes(self) -> usize {
        match self {
            SimdLevel::Scalar => 1,
            SimdLevel::Avx2 => 8,
            SimdLevel::Avx512 => 16,
        }
    }
}

/// The level in use: `VOXCAST_SIMD` if set (capped at what the CPU supports), else [`SimdLevel::detect`].
pub fn simd_level() -> SimdLevel {
    static LEVEL: OnceLock<SimdLevel> = OnceLock::new();
    *LEVEL.get_or_init(|| {
        let best = SimdLevel::detect();
        let asked = match std::env::var("VOXCAST_SIMD").as_deref() {
            Ok("scalar") => SimdLevel::Scalar,
            Ok("avx2") => SimdLevel::Avx2,
            Ok("avx512") => SimdLevel::Avx512,
            _ => best,
        };
        asked.min(best)
    })
}

/// Trilinear samples of one stored brick at N brick-local positions (each in `[0, B-1]^3`).
/// `data` holds the brick's voxels (`ix.voxels()` of them); `ix` is its indexer; `edge` is B.
#[inline]
pub fn sample_brick_lanes<T: Voxel, const N: usize>(
    data: &[T],
    ix: &BrickIndexer,
    edge: usize,
    x: &[f32; N],
    y: &[f32; N],
    z: &[f32; N],
    out: &mut [f32; N],
) {
    sample_brick_lanes_with(simd_level(), data, ix, edge, x, y, z, out)
}

/// [`sample_brick_lanes`] with an explicit kernel level (capped at what the CPU supports).
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn sample_brick_lanes_with<T: Voxel, const N: usize>(
    level: SimdLevel,
    data: &[T],
    ix: &BrickIndexer,
    edge: usize,
    x: &[f32; N],
    y: &[f32; N],
    z: &[f32; N],
    out: &mut [f32; N],
) {
    assert!(data.len() >= ix.voxels() && (16..=256).contains(&edge) && ix.edge() as usize == edge);
    #[cfg(target_arch = "x86_64")]
    {
        let level = level.min(SimdLevel::detect());
        let bytes: &[u8] = bytemuck::cast_slice(data);
        if level == SimdLevel::Avx512 && N.is_multiple_of(16) && bytes.len() >= 4 {
            for c in (0..N).step_by(16) {
                // SAFETY: AVX-512F is present (checked above); indices stay inside `bytes` because
                // coordinates are clamped to [0, B-2] + 1, every index the indexer forms is below
                // `ix.voxels()` <= data.len() (its invariant), the tables have B entries, and
                // reads are clamped to the slice end (which is at least 4 bytes long).
                unsafe { x86::sample16::<T>(bytes, ix, &x[c..], &y[c..], &z[c..], &mut out[c..]) };
            }
            return;
        }
        if level >= SimdLevel::Avx2 && N.is_multiple_of(8) && T::DTYPE != DType::U32 && bytes.len() >= 4 {
            for c in (0..N).step_by(8) {
                // SAFETY: AVX2 and FMA are present (checked above); same bounds argument.
                unsafe { x86::sample8::<T>(bytes, ix, &x[c..], &y[c..], &z[c..], &mut out[c..]) };
            }
            return;
        }
    }
    let _ = level;
    for i in 0..N {
        out[i] = sample_brick(data, ix, edge, [x[i], y[i], z[i]]);
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use std::arch::x86_64::*;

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

    /// Gather 16 voxels at element indices `idx` and convert them to f32.
    #[inline(always)]
    unsafe fn gather16<T: Voxel>(bytes: &[u8], idx: __m512i) -> __m512 {
        let base = bytes.as_ptr();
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
                let last = _mm512_set1_epi32(bytes.len() as i32 - 4);
                let clamped = _mm512_min_epi32(off, last);
                let shift = _mm512_slli_epi32::<3>(_mm512_sub_epi32(off, clamped));
                let raw = _mm512_i32gather_epi32::<1>(clamped, base as *const i32);
                let v = _mm512_srlv_epi32(raw, shift);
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

    #[inline(always)]
    unsafe fn gather8<T: Voxel>(bytes: &[u8], idx: __m256i) -> __m256 {
        let base = bytes.as_ptr();
        match T::DTYPE.size() {
            4 => _mm256_i32gather_ps::<4>(base as *const f32, idx),
            s => {
                let off = _mm256_mullo_epi32(idx, _mm256_set1_epi32(s as i32));
                let last = _mm256_set1_epi32(bytes.len() as i32 - 4);
                let clamped = _mm256_min_epi32(off, last);
                let shift = _mm256_slli_epi32::<3>(_mm256_sub_epi32(off, clamped));
                let raw = _mm256_i32gather_epi32::<1>(base as *const i32, clamped);
                let v = _mm256_srlv_epi32(raw, shift);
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

    #[inline(always)]
    unsafe fn lerp16(a: __m512, b: __m512, t: __m512) -> __m512 {
        _mm512_fmadd_ps(_mm512_sub_ps(b, a), t, a)
    }

    #[inline(always)]
    unsafe fn lerp8(a: __m256, b: __m256, t: __m256) -> __m256 {
        _mm256_fmadd_ps(_mm256_sub_ps(b, a), t, a)
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn sample16<T: Voxel>(
        bytes: &[u8],
        ix: &BrickIndexer,
        x: &[f32],
        y: &[f32],
        z: &[f32],
        out: &mut [f32],
    ) {
        let edge = ix.edge() as usize;
        let maxc = _mm512_set1_ps((edge - 2) as f32);
        let zero = _mm512_setzero_ps();
        // Cell corner (clamped to [0, B-2]) and fraction per axis.
        let split = |p: *const f32| {
            let p = _mm512_loadu_ps(p);
            let c = _mm512_min_ps(_mm512_max_ps(_mm512_roundscale_ps::<0x09>(p), zero), maxc);
            (_mm512_cvttps_epi32(c), _mm512_sub_ps(p, c))
        };
        let (ux, fx) = split(x.as_ptr());
        let (uy, fy) = split(y.as_ptr());
        let (uz, fz) = split(z.as_ptr());
        let one = _mm512_set1_epi32(1);
        // Array offsets of the two corner planes per axis, for the brick's layout.
        let layout = if ix.is_full() { Some(ix.layout()) } else { None };
        let (x0, x1, y0, y1, z0, z1) = match layout {
            None => {
                // An edge brick: row-major over its extent, each corner clamped to the last
                // valid voxel (what its indexer's tables hold).
                let e = ix.extent().map(|e| _mm512_set1_epi32(e as i32 - 1));
                let (sy, sz) = (ix.extent()[0] as i32, (ix.extent()[0] * ix.extent()[1]) as i32);
                let at =
                    |u: __m512i, a: usize, k: i32| _mm512_mullo_epi32(_mm512_min_epi32(u, e[a]), _mm512_set1_epi32(k));
                (
                    _mm512_min_epi32(ux, e[0]),
                    _mm512_min_epi32(_mm512_add_epi32(ux, one), e[0]),
                    at(uy, 1, sy),
                    at(_mm512_add_epi32(uy, one), 1, sy),
                    at(uz, 2, sz),
                    at(_mm512_add_epi32(uz, one), 2, sz),
                )
            }
            Some(Layout::Morton) => (
                spread16(ux),
                spread16(_mm512_add_epi32(ux, one)),
                _mm512_slli_epi32::<1>(spread16(uy)),
                _mm512_slli_epi32::<1>(spread16(_mm512_add_epi32(uy, one))),
                _mm512_slli_epi32::<2>(spread16(uz)),
                _mm512_slli_epi32::<2>(spread16(_mm512_add_epi32(uz, one))),
            ),
            Some(Layout::Linear) => {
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
            }
        };
        let g = |a: __m512i, b: __m512i, c: __m512i| gather16::<T>(bytes, _mm512_add_epi32(_mm512_add_epi32(a, b), c));
        let c00 = lerp16(g(x0, y0, z0), g(x1, y0, z0), fx);
        let c10 = lerp16(g(x0, y1, z0), g(x1, y1, z0), fx);
        let c01 = lerp16(g(x0, y0, z1), g(x1, y0, z1), fx);
        let c11 = lerp16(g(x0, y1, z1), g(x1, y1, z1), fx);
        let r = lerp16(lerp16(c00, c10, fy), lerp16(c01, c11, fy), fz);
        _mm512_storeu_ps(out.as_mut_ptr(), r);
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn sample8<T: Voxel>(
        bytes: &[u8],
        ix: &BrickIndexer,
        x: &[f32],
        y: &[f32],
        z: &[f32],
        out: &mut [f32],
    ) {
        let edge = ix.edge() as usize;
        let maxc = _mm256_set1_ps((edge - 2) as f32);
        let zero = _mm256_setzero_ps();
        let split = |p: *const f32| {
            let p = _mm256_loadu_ps(p);
            let c = _mm256_min_ps(_mm256_max_ps(_mm256_floor_ps(p), zero), maxc);
            (_mm256_cvttps_epi32(c), _mm256_sub_ps(p, c))
        };
        let (ux, fx) = split(x.as_ptr());
        let (uy, fy) = split(y.as_ptr());
        let (uz, fz) = split(z.as_ptr());
        let one = _mm256_set1_epi32(1);
        let layout = if ix.is_full() { Some(ix.layout()) } else { None };
        let (x0, x1, y0, y1, z0, z1) = match layout {
            None => {
                // An edge brick: as in `sample16`.
                let e = ix.extent().map(|e| _mm256_set1_epi32(e as i32 - 1));
                let (sy, sz) = (ix.extent()[0] as i32, (ix.extent()[0] * ix.extent()[1]) as i32);
                let at =
                    |u: __m256i, a: usize, k: i32| _mm256_mullo_epi32(_mm256_min_epi32(u, e[a]), _mm256_set1_epi32(k));
                (
                    _mm256_min_epi32(ux, e[0]),
                    _mm256_min_epi32(_mm256_add_epi32(ux, one), e[0]),
                    at(uy, 1, sy),
                    at(_mm256_add_epi32(uy, one), 1, sy),
                    at(uz, 2, sz),
                    at(_mm256_add_epi32(uz, one), 2, sz),
                )
            }
            Some(Layout::Morton) => (
                spread8(ux),
                spread8(_mm256_add_epi32(ux, one)),
                _mm256_slli_epi32::<1>(spread8(uy)),
                _mm256_slli_epi32::<1>(spread8(_mm256_add_epi32(uy, one))),
                _mm256_slli_epi32::<2>(spread8(uz)),
                _mm256_slli_epi32::<2>(spread8(_mm256_add_epi32(uz, one))),
            ),
            Some(Layout::Linear) => {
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
            }
        };
        let g = |a: __m256i, b: __m256i, c: __m256i| gather8::<T>(bytes, _mm256_add_epi32(_mm256_add_epi32(a, b), c));
        let c00 = lerp8(g(x0, y0, z0), g(x1, y0, z0), fx);
        let c10 = lerp8(g(x0, y1, z0), g(x1, y1, z0), fx);
        let c01 = lerp8(g(x0, y0, z1), g(x1, y0, z1), fx);
        let c11 = lerp8(g(x0, y1, z1), g(x1, y1, z1), fx);
        let r = lerp8(lerp8(c00, c10, fy), lerp8(c01, c11, fy), fz);
        _mm256_storeu_ps(out.as_mut_ptr(), r);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A brick of `edge^3` voxels placed so that its last byte ends a readable page and the next
    /// page is unmapped: any over-read faults.
    struct Guarded {
        ptr: *mut u8,
        total: usize,
        offset: usize,
        len: usize,
    }

    impl Guarded {
        fn new(len: usize) -> Guarded {
            let page = 4096;
            let body = len.div_ceil(page) * page;
            let total = body + page;
            // SAFETY: plain anonymous mapping; the last page is made inaccessible.
            unsafe {
                let ptr = libc::mmap(
                    std::ptr::null_mut(),
                    total,
                    libc::PROT_READ | libc::PROT_WRITE,
                    libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                    -1,
                    0,
                ) as *mut u8;
                assert!(!ptr.is_null() && ptr as isize != -1);
                assert_eq!(
                    libc::mprotect(ptr.add(body) as *mut libc::c_void, page, libc::PROT_NONE),
                    0
                );
                Guarded {
                    ptr,
                    total,
                    offset: body - len,
                    len,
                }
            }
        }
        fn bytes(&mut self) -> &mut [u8] {
            // SAFETY: inside the readable part of our mapping.
            unsafe { std::slice::from_raw_parts_mut(self.ptr.add(self.offset), self.len) }
        }
    }

    impl Drop for Guarded {
        fn drop(&mut self) {
            // SAFETY: unmapping what `new` mapped.
            unsafe { libc::munmap(self.ptr as *mut libc::c_void, self.total) };
        }
    }

    fn check<T: Voxel>(edge: usize, layout: Layout, seed: u64, make: impl Fn(u64) -> T) {
        check_extent(edge, [edge as u32; 3], layout, seed, make)
    }

    /// Every kernel against the scalar sampler on a brick of `extent` valid voxels, at positions
    /// over the whole `[0, B-1]^3` (past the extent too, where reads clamp to the last voxel).
    fn check_extent<T: Voxel>(edge: usize, extent: [u32; 3], layout: Layout, seed: u64, make: impl Fn(u64) -> T) {
        let ix = BrickIndexer::with_extent(edge as u32, layout, extent);
        let n = ix.voxels();
        let mut g = Guarded::new(n * T::DTYPE.size());
        let mut s = seed;
        for chunk in g.bytes().chunks_exact_mut(T::DTYPE.size()) {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            make(s >> 33).write_le(chunk);
        }
        let bytes = g.bytes().to_vec();
        let data: &[T] = bytemuck::cast_slice(&bytes);
        let guarded: &[T] = bytemuck::cast_slice(g.bytes());
        // FMA and plain lerps round differently; bound the difference by the data's magnitude.
        let scale = data.iter().map(|v| v.to_f32().abs()).fold(1.0f32, f32::max);
        let m = (edge - 1) as f32;
        let mut x = [0f32; 16];
        let mut y = [0f32; 16];
        let mut z = [0f32; 16];
        for round in 0..64u64 {
            for i in 0..16 {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let r = |k: u64| ((s >> k) & 0xffff) as f32 / 65535.0 * m;
                // Include the exact far corner (the read that would pass the brick's end).
                (x[i], y[i], z[i]) = if (i as u64 + round).is_multiple_of(5) {
                    (m, m, m)
                } else {
                    (r(10), r(26), r(42))
                };
            }
            let mut want = [0f32; 16];
            for i in 0..16 {
                want[i] = sample_brick(data, &ix, edge, [x[i], y[i], z[i]]);
            }
            for level in [SimdLevel::Scalar, SimdLevel::Avx2, SimdLevel::Avx512] {
                let mut got = [0f32; 16];
                sample_brick_lanes_with(level, guarded, &ix, edge, &x, &y, &z, &mut got);
                for i in 0..16 {
                    let tol = 4e-7 * scale;
                    assert!(
                        (got[i] - want[i]).abs() <= tol,
                        "{level:?} {:?} edge {edge} {extent:?} {layout:?} lane {i} at ({},{},{}): {} vs {}",
                        T::DTYPE,
                        x[i],
                        y[i],
                        z[i],
                        got[i],
                        want[i]
                    );
                }
                let mut got8 = [0f32; 8];
                let (x8, y8, z8) = (
                    x[..8].try_into().unwrap(),
                    y[..8].try_into().unwrap(),
                    z[..8].try_into().unwrap(),
                );
                sample_brick_lanes_with(level, guarded, &ix, edge, x8, y8, z8, &mut got8);
                for i in 0..8 {
                    assert!((got8[i] - want[i]).abs() <= 4e-7 * scale);
                }
            }
        }
    }

    #[test]
    fn every_kernel_matches_scalar_for_every_type_and_layout() {
        for layout in [Layout::Morton, Layout::Linear] {
            for edge in [16, 32, 64] {
                check::<u8>(edge, layout, 1, |v| v as u8);
                check::<i8>(edge, layout, 2, |v| v as i8);
                check::<u16>(edge, layout, 3, |v| v as u16);
                check::<i16>(edge, layout, 4, |v| v as i16);
                check::<u32>(edge, layout, 5, |v| v as u32);
                check::<f32>(edge, layout, 6, |v| (v as f32 / 1000.0) - 3000.0);
            }
        }
    }

    /// Issue 16: edge bricks (only their valid voxels stored) through every kernel, including
    /// bricks of under 4 bytes and reads past the extent.
    #[test]
    fn every_kernel_matches_scalar_on_edge_bricks() {
        for layout in [Layout::Morton, Layout::Linear] {
            for extent in [[32, 32, 3], [1, 7, 32], [2, 2, 2], [1, 1, 2], [31, 2, 17]] {
                check_extent::<u8>(32, extent, layout, 1, |v| v as u8);
                check_extent::<i16>(32, extent, layout, 4, |v| v as i16);
                check_extent::<u32>(32, extent, layout, 5, |v| v as u32);
                check_extent::<f32>(32, extent, layout, 6, |v| (v as f32 / 1000.0) - 3000.0);
            }
        }
    }

    proptest! {
        #[test]
        fn u16_lanes_match_scalar(seed in any::<u64>(), big in any::<bool>()) {
            check::<u16>(if big { 128 } else { 16 }, Layout::Morton, seed, |v| v as u16);
        }
    }
}
