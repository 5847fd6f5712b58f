//! Vectorised trilinear brick samplers: N lanes (8 or 16) at once, with hardware gathers.
//!
//! [`sample_brick_lanes`] runs the widest kernel the CPU runs ([`Isa::from_env`]): AVX-512 (16
//! lanes per instruction), AVX2 (8 lanes), or the portable scalar loop. The choice can be forced
//! with the environment variable `VOXCAST_SIMD=portable|avx2|avx512` (for comparisons and tests).
//! The vector kernels are [`crate::lanes::trilinear`], the code the renderer's brick loops run.
//!
//! Gathers read 32 bits per lane. For 1- and 2-byte voxels the read offset is clamped so that it
//! never passes the brick's last byte (the value is then shifted out of the high bytes), so a
//! brick that ends a mapping is never over-read. A brick of under 4 bytes (an edge brick of a
//! volume one voxel thin on two axes) takes the scalar loop.

use crate::isa::Isa;
use crate::lanes::{brick_fits, Addr};
use crate::sampler::sample_brick;
use voxcast_format::{BrickIndexer, DType, Voxel};

/// Trilinear samples of one stored brick at N brick-local positions (each in `[0, B-1]^3`).
/// `data` holds the brick's voxels (`ix.voxels()` of them); `ix` is its indexer; `edge` is B.
///
/// # Panics
/// When `edge` is not `ix.edge()` or outside `16..=256`, or `data` holds fewer than
/// `ix.voxels()` voxels.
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
    sample_brick_lanes_with(Isa::from_env(), data, ix, edge, x, y, z, out)
}

/// [`sample_brick_lanes`] with an explicit instruction set (capped at what the CPU supports).
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn sample_brick_lanes_with<T: Voxel, const N: usize>(
    isa: Isa,
    data: &[T],
    ix: &BrickIndexer,
    edge: usize,
    x: &[f32; N],
    y: &[f32; N],
    z: &[f32; N],
    out: &mut [f32; N],
) {
    assert!(
        data.len() >= ix.voxels() && (16..=256).contains(&edge) && ix.edge() as usize == edge,
        "brick of {} voxels, edge {edge}, does not match its indexer (edge {}, {} voxels)",
        data.len(),
        ix.edge(),
        ix.voxels()
    );
    #[cfg(target_arch = "x86_64")]
    {
        let isa = isa.capped();
        // Below 4 bytes the 32-bit gathers cannot run; the scalar loop takes the brick.
        if brick_fits(data, ix, edge) {
            let addr = Addr::of(ix);
            if isa == Isa::Avx512 && N.is_multiple_of(16) {
                for c in (0..N).step_by(16) {
                    // SAFETY: every AVX-512 feature the entry enables was detected (`capped`);
                    // `brick_fits` and `addr` were checked just above; c + 16 <= N.
                    unsafe { x86::sample16::<T>(data, ix, addr, &x[c..], &y[c..], &z[c..], &mut out[c..]) };
                }
                return;
            }
            if isa >= Isa::Avx2 && N.is_multiple_of(8) && T::DTYPE != DType::U32 {
                for c in (0..N).step_by(8) {
                    // SAFETY: as above, for AVX2 (u32 voxels excluded: AVX2 cannot convert them).
                    unsafe { x86::sample8::<T>(data, ix, addr, &x[c..], &y[c..], &z[c..], &mut out[c..]) };
                }
                return;
            }
        }
    }
    let _ = isa;
    for i in 0..N {
        out[i] = sample_brick(data, ix, edge, [x[i], y[i], z[i]]);
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use crate::lanes::{trilinear, Addr, Lanes, V16, V8};
    use voxcast_format::{BrickIndexer, Voxel};

    /// 16 samples of [`trilinear`] with AVX-512.
    ///
    /// # Safety
    /// The CPU has [`crate::isa::AVX512_FEATURES`]; `brick_fits(data, ix, B)`, `addr ==
    /// Addr::of(ix)`; the four slices hold at least 16 values.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma,bmi1,bmi2")]
    pub(super) unsafe fn sample16<T: Voxel>(
        data: &[T],
        ix: &BrickIndexer,
        addr: Addr,
        x: &[f32],
        y: &[f32],
        z: &[f32],
        out: &mut [f32],
    ) {
        assert!(x.len() >= 16 && y.len() >= 16 && z.len() >= 16 && out.len() >= 16);
        let (x, y, z) = (V16::load(x.as_ptr()), V16::load(y.as_ptr()), V16::load(z.as_ptr()));
        trilinear::<V16, T>(data, addr, ix, ix.edge() as usize, x, y, z).store(out.as_mut_ptr());
    }

    /// 8 samples of [`trilinear`] with AVX2 (not for u32 voxels).
    ///
    /// # Safety
    /// The CPU has [`crate::isa::AVX2_FEATURES`]; as [`sample16`] with 8 values, and `T` not u32.
    #[target_feature(enable = "avx2,fma,bmi1,bmi2")]
    pub(super) unsafe fn sample8<T: Voxel>(
        data: &[T],
        ix: &BrickIndexer,
        addr: Addr,
        x: &[f32],
        y: &[f32],
        z: &[f32],
        out: &mut [f32],
    ) {
        assert!(x.len() >= 8 && y.len() >= 8 && z.len() >= 8 && out.len() >= 8);
        let (x, y, z) = (V8::load(x.as_ptr()), V8::load(y.as_ptr()), V8::load(z.as_ptr()));
        trilinear::<V8, T>(data, addr, ix, ix.edge() as usize, x, y, z).store(out.as_mut_ptr());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use voxcast_format::Layout;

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
            for level in Isa::ALL {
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

    /// Say which kernels this CPU cannot run: their cases run capped (on the narrower kernel),
    /// so they prove nothing about the missing one.
    fn report_missing() {
        for isa in Isa::ALL {
            if !isa.supported() {
                eprintln!("skipped: the {} kernel (this CPU lacks it)", isa.name());
            }
        }
    }

    /// Issue 19: a mismatched indexer or a short brick is refused before any read.
    #[test]
    fn mismatched_bricks_are_refused() {
        let ix = BrickIndexer::new(32, Layout::Morton);
        let data = vec![0u16; 32 * 32 * 32];
        let p = [1.0f32; 16];
        for (edge, len) in [
            (16, data.len()),
            (64, data.len()),
            (32, data.len() - 1),
            (300, data.len()),
        ] {
            let r = std::panic::catch_unwind(|| {
                let mut out = [0f32; 16];
                sample_brick_lanes(&data[..len], &ix, edge, &p, &p, &p, &mut out);
            });
            assert!(r.is_err(), "edge {edge}, {len} voxels accepted");
        }
        assert!(!brick_fits(&data[..10], &ix, 32));
        assert!(brick_fits(&data, &ix, 32));
        assert!(!brick_fits(
            &[0u8; 3],
            &BrickIndexer::with_extent(32, Layout::Morton, [1, 1, 3]),
            32
        ));
    }

    #[test]
    fn every_kernel_matches_scalar_for_every_type_and_layout() {
        report_missing();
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
        report_missing();
        for layout in [Layout::Morton, Layout::Linear] {
            for extent in [[32, 32, 3], [1, 7, 32], [2, 2, 2], [1, 1, 2], [31, 2, 17]] {
                check_extent::<u8>(32, extent, layout, 1, |v| v as u8);
                check_extent::<i16>(32, extent, layout, 4, |v| v as i16);
                check_extent::<u32>(32, extent, layout, 5, |v| v as u32);
                check_extent::<f32>(32, extent, layout, 6, |v| (v as f32 / 1000.0) - 3000.0);
            }
        }
    }

    /// [`crate::lanes::Cell`] at 16 positions with AVX-512 or (lanes 0..8, then 8..16) AVX2:
    /// `out[0]` the sample, `out[1 + 2a + k]` side `k` of axis `a`.
    #[cfg(target_arch = "x86_64")]
    fn cell_lanes<T: Voxel>(isa: Isa, data: &[T], ix: &BrickIndexer, p: &[[f32; 16]; 3]) -> [[f32; 16]; 7] {
        use crate::lanes::{Cell, Lanes, V16, V8};
        #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma,bmi1,bmi2")]
        unsafe fn run16<T: Voxel>(data: &[T], ix: &BrickIndexer, p: &[[f32; 16]; 3], out: &mut [[f32; 16]; 7]) {
            let e = ix.edge() as usize;
            let q = [
                V16::load(p[0].as_ptr()),
                V16::load(p[1].as_ptr()),
                V16::load(p[2].as_ptr()),
            ];
            let c = Cell::<V16>::at::<T>(data, Addr::of(ix), ix, e, q);
            c.value().store(out[0].as_mut_ptr());
            for (a, sides) in c.sides::<T>(data, Addr::of(ix), ix, e).iter().enumerate() {
                sides[0].store(out[1 + 2 * a].as_mut_ptr());
                sides[1].store(out[2 + 2 * a].as_mut_ptr());
            }
        }
        #[target_feature(enable = "avx2,fma,bmi1,bmi2")]
        unsafe fn run8<T: Voxel>(data: &[T], ix: &BrickIndexer, p: &[[f32; 16]; 3], out: &mut [[f32; 16]; 7]) {
            let e = ix.edge() as usize;
            for b in [0, 8] {
                let q = [
                    V8::load(p[0].as_ptr().add(b)),
                    V8::load(p[1].as_ptr().add(b)),
                    V8::load(p[2].as_ptr().add(b)),
                ];
                let c = Cell::<V8>::at::<T>(data, Addr::of(ix), ix, e, q);
                c.value().store(out[0].as_mut_ptr().add(b));
                for (a, sides) in c.sides::<T>(data, Addr::of(ix), ix, e).iter().enumerate() {
                    sides[0].store(out[1 + 2 * a].as_mut_ptr().add(b));
                    sides[1].store(out[2 + 2 * a].as_mut_ptr().add(b));
                }
            }
        }
        let mut out = [[0f32; 16]; 7];
        assert!(isa.supported() && brick_fits(data, ix, ix.edge() as usize));
        // SAFETY: the instruction set was detected and the brick fits (asserted just above);
        // AVX2 only for voxels other than u32 (the match guard).
        unsafe {
            match isa {
                Isa::Avx512 => run16::<T>(data, ix, p, &mut out),
                Isa::Avx2 if T::DTYPE != DType::U32 => run8::<T>(data, ix, p, &mut out),
                _ => panic!("no {isa:?} cell kernel for {:?}", T::DTYPE),
            }
        }
        out
    }

    /// Issue 19: the shaded kernel's cell (sample and gradient sides) against scalar samples,
    /// on full and edge bricks of every layout, wherever a side is meaningful.
    #[cfg(target_arch = "x86_64")]
    fn check_cell<T: Voxel>(edge: usize, extent: [u32; 3], layout: Layout, seed: u64, make: impl Fn(u64) -> T) {
        let ix = BrickIndexer::with_extent(edge as u32, layout, extent);
        let mut s = seed;
        let data: Vec<T> = (0..ix.voxels())
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                make(s >> 33)
            })
            .collect();
        if std::mem::size_of_val(data.as_slice()) < 4 {
            return;
        }
        let scale = data.iter().map(|v| v.to_f32().abs()).fold(1.0f32, f32::max);
        let m = (edge - 1) as f32;
        for isa in [Isa::Avx2, Isa::Avx512] {
            if !isa.supported() || (isa == Isa::Avx2 && T::DTYPE == DType::U32) {
                continue;
            }
            for _ in 0..32 {
                let mut p = [[0f32; 16]; 3];
                for lane in 0..16 {
                    for pa in p.iter_mut() {
                        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                        // Whole coordinates too (the clamped planes at 0, 1, B-2 and B-1).
                        pa[lane] = if (s >> 60) < 3 {
                            [0.0, 1.0, m - 1.0, m][(s >> 20) as usize % 4]
                        } else {
                            ((s >> 24) & 0xffff) as f32 / 65535.0 * m
                        };
                    }
                }
                let out = cell_lanes::<T>(isa, &data, &ix, &p);
                for i in 0..16 {
                    let q = [p[0][i], p[1][i], p[2][i]];
                    let want = sample_brick(&data, &ix, edge, q);
                    let tol = 2e-6 * scale;
                    assert!(
                        (out[0][i] - want).abs() <= tol,
                        "{isa:?} value at {q:?}: {} vs {want}",
                        out[0][i]
                    );
                    for a in 0..3 {
                        for (k, side) in [-1.0f32, 1.0].into_iter().enumerate() {
                            let mut qn = q;
                            qn[a] += side;
                            if !(0.0..=m).contains(&qn[a]) {
                                continue;
                            }
                            let want = sample_brick(&data, &ix, edge, qn);
                            let got = out[1 + 2 * a + k][i];
                            assert!(
                                (got - want).abs() <= tol,
                                "{isa:?} {:?} {extent:?} {layout:?} axis {a} side {side} at {q:?}: {got} vs {want}",
                                T::DTYPE
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn cell_sides_match_scalar_samples() {
        report_missing();
        for layout in [Layout::Morton, Layout::Linear] {
            for extent in [[32, 32, 32], [32, 32, 3], [1, 7, 32], [2, 2, 2], [31, 2, 17]] {
                check_cell::<u8>(32, extent, layout, 1, |v| v as u8);
                check_cell::<u16>(32, extent, layout, 3, |v| v as u16);
                check_cell::<i16>(32, extent, layout, 4, |v| v as i16);
                check_cell::<u32>(32, extent, layout, 5, |v| v as u32);
                check_cell::<f32>(32, extent, layout, 6, |v| (v as f32 / 1000.0) - 3000.0);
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
