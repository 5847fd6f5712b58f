//! Lane-parallel building blocks: the exponential every kernel uses, and the instruction set
//! (AVX-512, AVX2, portable) a frame picks once. The lane trait and the trilinear sample are
//! `voxcast_volume::lanes`; the brick kernels live in `kernel.rs`.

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

/// The vector instruction set a frame runs its lane loops with: the one detection of
/// `voxcast_volume::isa`, which checks every target feature the kernels enable.
pub use voxcast_volume::isa::Isa;

#[cfg(test)]
mod tests {
    use super::*;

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
}
