//! The frame's error estimate against the lossless image, without rendering that image.
//!
//! Every coarse brick stores its error against level 0 (format version 2: `err_rms`, in value
//! units). Seen through the transfer function, an RMS value error `e` changes a step's
//! extinction and emitted colour by about `e r` (`r` the TF's largest rate of change over the
//! node's value range, [`crate::TfTables::change_rate`]); against the node's largest extinction
//! that is a relative error `min(1, e r / sigma_max)`. Every ray adds, for each brick it
//! integrates at a level `l > 0`, the opacity it spent there times that relative error. Level 0
//! and homogeneous regions add nothing (they are exact). With `e` the ray's sum, the frame's
//! *error proxy* is `P = -10 log10(mean over rays of e^2)` (a PSNR if `e` were the pixel error),
//! and the estimate is the affine map `PSNR = A + B P` fitted against measured PSNR on the
//! benchmark datasets (`python3 bench/run.py fidelity`; data, fit and accuracy in
//! docs/benchmarks.md). The level-of-detail rule uses the same relative error (see
//! docs/rendering.md).

/// `A` and `B` of the calibration (see the module documentation).
pub const CALIBRATION: (f64, f64) = (14.6, 0.83);

/// The error proxy `P` in dB from the sum of the rays' squared errors, `None` when it is zero
/// (the frame used only exact data).
pub fn error_proxy_db(err2_sum: f64, rays: u64) -> Option<f64> {
    if rays == 0 || err2_sum <= 0.0 {
        return None;
    }
    Some(-10.0 * (err2_sum / rays as f64).log10())
}

/// Estimated PSNR in dB against the lossless image, `None` when the frame is exact.
pub fn estimate_psnr(err2_sum: f64, rays: u64) -> Option<f64> {
    error_proxy_db(err2_sum, rays).map(|p| CALIBRATION.0 + CALIBRATION.1 * p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_frames_have_no_estimate_and_more_error_means_lower_psnr() {
        assert_eq!(estimate_psnr(0.0, 100), None);
        assert_eq!(error_proxy_db(1e-4, 100), Some(60.0));
        let a = estimate_psnr(1e-4, 100).unwrap();
        let b = estimate_psnr(1e-2, 100).unwrap();
        assert!(b < a);
        assert!((a - (CALIBRATION.0 + CALIBRATION.1 * 60.0)).abs() < 1e-9);
    }
}
