//! The data's histogram, drawn under the transfer-function editor.
//!
//! Computed once when the viewer starts, from the finest level that has at most
//! [`MAX_HISTOGRAM_VOXELS`] voxels (every voxel of that level, read through the tree sampler at
//! its grid points, so no interpolation happens). On a large dataset that is a coarse level: its
//! values are filtered averages, which is what a histogram for choosing a TF needs.

use serde::Serialize;
use voxcast_format::{DType, Voxel};
use voxcast_volume::TreeVolume;

/// Upper bound on voxels read for the histogram.
pub const MAX_HISTOGRAM_VOXELS: u64 = 1 << 21;

/// A histogram of voxel values over `[lo, hi]` in equal bins.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Histogram {
    /// Low end of the first bin.
    pub lo: f64,
    /// High end of the last bin.
    pub hi: f64,
    /// Voxels per bin; values outside `[lo, hi]` go to the end bins, NaN is not counted.
    pub counts: Vec<u64>,
    /// The level the voxels were read from.
    pub level: usize,
}

/// The finest level with at most `max_voxels` voxels (the top level if none has).
pub fn histogram_level(vol: &TreeVolume, max_voxels: u64) -> usize {
    let g = vol.geometry();
    (0..g.level_count())
        .find(|&l| g.level(l).dims.iter().product::<u64>() <= max_voxels)
        .unwrap_or(vol.top_level())
}

/// The histogram of level `level` over `[lo, hi]` with `bins` bins (`bins >= 1`, `lo < hi`).
pub fn histogram(vol: &TreeVolume, level: usize, lo: f64, hi: f64, bins: usize) -> Histogram {
    let counts = match vol.header().dtype {
        DType::U8 => count::<u8>(vol, level, lo, hi, bins),
        DType::I8 => count::<i8>(vol, level, lo, hi, bins),
        DType::U16 => count::<u16>(vol, level, lo, hi, bins),
        DType::I16 => count::<i16>(vol, level, lo, hi, bins),
        DType::U32 => count::<u32>(vol, level, lo, hi, bins),
        DType::F32 => count::<f32>(vol, level, lo, hi, bins),
    };
    Histogram { lo, hi, counts, level }
}

fn count<T: Voxel>(vol: &TreeVolume, level: usize, lo: f64, hi: f64, bins: usize) -> Vec<u64> {
    let bins = bins.max(1);
    let mut counts = vec![0u64; bins];
    let dims = vol.geometry().level(level).dims;
    let step = (1u64 << level) as f32;
    let scale = bins as f64 / if hi > lo { hi - lo } else { 1.0 };
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let p = [x as f32 * step, y as f32 * step, z as f32 * step];
                let v = vol.sample::<T>(level, p) as f64;
                if v.is_nan() {
                    continue;
                }
                let b = ((v - lo) * scale).floor().clamp(0.0, (bins - 1) as f64) as usize;
                counts[b] += 1;
            }
        }
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;
    use voxcast_volume::{convert, ConvertOptions, MemorySource, NoProgress};

    fn dataset(dims: [u64; 3], voxels: &[u16]) -> (tempfile::TempDir, TreeVolume) {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("ds");
        let opts = ConvertOptions {
            brick: 16,
            ..Default::default()
        };
        convert(&MemorySource::from_voxels(dims, voxels), &out, &opts, &NoProgress).unwrap();
        let vol = TreeVolume::open(&out).unwrap();
        (dir, vol)
    }

    #[test]
    fn counts_every_voxel_of_level_zero_in_its_bin() {
        // 20x10x5 voxels: x < 10 hold 100, the rest 900.
        let dims = [20, 10, 5];
        let voxels: Vec<u16> = (0..1000).map(|i| if i % 20 < 10 { 100 } else { 900 }).collect();
        let (_d, vol) = dataset(dims, &voxels);
        assert_eq!(histogram_level(&vol, MAX_HISTOGRAM_VOXELS), 0);
        let h = histogram(&vol, 0, 0.0, 1000.0, 10);
        let mut expected = vec![0; 10];
        expected[1] = 500;
        expected[9] = 500;
        assert_eq!(h.counts, expected);
        // Out-of-range values go to the end bins.
        let h = histogram(&vol, 0, 200.0, 300.0, 4);
        assert_eq!(h.counts, vec![500, 0, 0, 500]);
    }

    #[test]
    fn a_small_budget_picks_a_coarser_level() {
        let dims = [40, 40, 40];
        let voxels = vec![7u16; 64000];
        let (_d, vol) = dataset(dims, &voxels);
        // Levels of 40^3 with 16^3 bricks: 40, 21, 11 voxels per axis.
        let l = histogram_level(&vol, 2000);
        assert_eq!(l, 2);
        let n: u64 = vol.geometry().level(l).dims.iter().product();
        assert_eq!(n, 11 * 11 * 11);
        let h = histogram(&vol, l, 0.0, 16.0, 16);
        assert_eq!(h.counts[7], n);
        assert_eq!(h.counts.iter().sum::<u64>(), n);
    }
}
