//! Lane-parallel building blocks: the exponential every kernel uses, a portable W-lane
//! trilinear brick sampler, and the instruction-set choice (AVX-512, AVX2, portable) made once
//! per frame. The brick kernels themselves live in `kernel.rs`.

use serde::Serialize;
use voxcast_format::{BrickIndexer, Voxel};

/// `exp(-x)` for `x >= 0` (larger inputs flush towards 0), written so it vectorises: range
/// reduction to `2^n * 2^f` with `|f| <= 1/2` and a degree-7 Taylor polynomial for `2^f`
/// (relative error below 1e-6 + 1e-7 x, the f32 rounding of x itself, far under the 8-bit
/// output's resolution). The vector kernels evaluate the same polynomial (with fused
/// multiply-adds), so renderers agree on the optics to float rounding.
#[inline(always)]
pub fn exp_neg(x: f32) -> f32 {
    let y = (-x.clamp(0.0, 87.0)) * std::f32::consts::LOG2_E;
    // Round to nearest even by the 1.5 * 2^23 trick (exact for |y| < 2^22; no libm call).
    const MAGIC: f32 = 12_582_912.0;
    let n = (y + MAGIC) - MAGIC;
    let f = (y - n) * std::f32::consts::LN_2;
    // e^f, |f| <= ln2/2.
    let p = 1.0
        + f * (1.0
            + f * (0.5
                + f * (1.0 / 6.0 + f * (1.0 / 24.0 + f * (1.0 / 120.0 + f * (1.0 / 720.0 + f * (1.0 / 5040.0)))))));
    let bits = ((n as i32 + 127) << 23) as u32;
    p * f32::from_bits(bits)
}

/// The vector instruction set a frame runs its lane loops with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Isa {
    /// AVX-512 (F, BW, VL, DQ) with FMA: 16-wide gathers.
    Avx512,
    /// AVX2 with FMA: 8-wide gathers.
    Avx2,
    /// Whatever the compile target allows (no run-time features).
    Portable,
}

impl Isa {
    /// The best instruction set this CPU supports.
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw")
                && std::arch::is_x86_feature_detected!("avx512vl")
                && std::arch::is_x86_feature_detected!("avx512dq")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                return Isa::Avx2;
            }
        }
        Isa::Portable
    }

    /// This instruction set if the CPU runs it, else the best one it does (so a forced setting
    /// can never run instructions the CPU lacks).
    pub fn capped(self) -> Isa {
        let rank = |i: Isa| match i {
            Isa::Portable => 0,
            Isa::Avx2 => 1,
            Isa::Avx512 => 2,
        };
        let best = Isa::detect();
        if rank(self) <= rank(best) {
            self
        } else {
            best
        }
    }

    /// Natural lane count for the SIMD renderer on this instruction set.
    pub fn width(self) -> usize {
        match self {
            Isa::Avx512 => 16,
            Isa::Avx2 | Isa::Portable => 8,
        }
    }

    /// Name for reports.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Portable => "portable",
        }
    }
}

/// Trilinear samples of `W` lanes in one stored brick, brick-local coordinates. Coordinates are
/// clamped to the brick (a NaN coordinate reads cell 0), so every lane reads inside the brick.
///
/// Same contract as `voxcast_volume::simd::sample_brick_lanes`; this portable version is written
/// as straight-line loops over lanes so the compiler emits gathers under the frame's target
/// features.
#[inline(always)]
pub fn sample_lanes<T: Voxel, const W: usize>(
    data: &[T],
    ix: &BrickIndexer,
    edge: usize,
    x: &[f32; W],
    y: &[f32; W],
    z: &[f32; W],
    out: &mut [f32; W],
) {
    assert!(edge >= 2 && ix.edge() as usize == edge && data.len() >= ix.voxels());
    let max = (edge - 2) as f32;
    let cell = |v: f32| v.floor().clamp(0.0, max);
    for i in 0..W {
        let (cx, cy, cz) = (cell(x[i]), cell(y[i]), cell(z[i]));
        let (fx, fy, fz) = (x[i] - cx, y[i] - cy, z[i] - cz);
        let (u, v, w) = (
            (cx as usize).min(edge - 2),
            (cy as usize).min(edge - 2),
            (cz as usize).min(edge - 2),
        );
        // SAFETY: u, v, w <= edge - 2, so u + 1 etc. index the length-`edge` tables (asserted
        // above), and every sum of one entry per table is below ix.voxels() <= data.len() (the
        // BrickIndexer invariant; the length asserted above).
        let at = |a: u32| unsafe { data.get_unchecked(a as usize).to_f32() };
        let (x0, x1, y0, y1, z0, z1) = unsafe {
            (
                *ix.x().get_unchecked(u),
                *ix.x().get_unchecked(u + 1),
                *ix.y().get_unchecked(v),
                *ix.y().get_unchecked(v + 1),
                *ix.z().get_unchecked(w),
                *ix.z().get_unchecked(w + 1),
            )
        };
        let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
        let c00 = lerp(at(x0 + y0 + z0), at(x1 + y0 + z0), fx);
        let c10 = lerp(at(x0 + y1 + z0), at(x1 + y1 + z0), fx);
        let c01 = lerp(at(x0 + y0 + z1), at(x1 + y0 + z1), fx);
        let c11 = lerp(at(x0 + y1 + z1), at(x1 + y1 + z1), fx);
        out[i] = lerp(lerp(c00, c10, fy), lerp(c01, c11, fy), fz);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use voxcast_format::Layout;
    use voxcast_volume::sampler::sample_brick;

    #[test]
    fn exp_neg_is_accurate() {
        let mut x = 0.0f32;
        while x < 80.0 {
            let e = (-(x as f64)).exp();
            let got = exp_neg(x) as f64;
            assert!(
                (got - e).abs() <= (1e-6 + 1e-7 * x as f64) * e + 1e-38,
                "x={x}: {got} vs {e}"
            );
            x += 0.0137;
        }
        assert_eq!(exp_neg(0.0), 1.0);
        assert!(exp_neg(1e9) < 1e-37);
    }

    #[test]
    fn lanes_match_the_scalar_sampler() {
        for layout in [Layout::Morton, Layout::Linear] {
            let b = 16usize;
            let ix = BrickIndexer::new(b as u32, layout);
            let data: Vec<u16> = (0..b * b * b).map(|i| ((i * 7919) % 65536) as u16).collect();
            let mut x = [0f32; 8];
            let mut y = [0f32; 8];
            let mut z = [0f32; 8];
            for i in 0..8 {
                x[i] = i as f32 * 1.93;
                y[i] = 15.0 - i as f32 * 1.7;
                z[i] = (i as f32 * 0.77).min(15.0);
            }
            let mut out = [0f32; 8];
            sample_lanes(&data, &ix, b, &x, &y, &z, &mut out);
            for i in 0..8 {
                assert_eq!(out[i], sample_brick(&data, &ix, b, [x[i], y[i], z[i]]), "lane {i}");
            }
        }
    }
}
