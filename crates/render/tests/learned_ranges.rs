//! Issue 20 item 2: skipping with value ranges a volume read in place has learned is never
//! wrong. Random volumes (a region of zeros, a noisy rest), random transfer functions transparent
//! below a random value, random views: the image of a volume whose source knows every box's
//! range equals, bit for bit, the image of the same source knowing none, lossless and with LOD.

use proptest::prelude::*;
use std::path::Path;
use std::sync::Arc;
use voxcast_format::{DType, Header, Layout};
use voxcast_render::{render, Camera, Lod, RenderSettings, TransferFunction};
use voxcast_volume::{BrickSource, RangeCounts, TreeVolume};

/// Level 0 of a volume in memory; knows the exact range of any box when `ranges` is set.
struct Memory {
    dims: [u64; 3],
    voxels: Vec<u16>,
    ranges: bool,
}

impl Memory {
    fn each(&self, origin: [u64; 3], size: [u64; 3], mut f: impl FnMut(u16)) {
        for z in origin[2]..origin[2] + size[2] {
            for y in origin[1]..origin[1] + size[1] {
                for x in origin[0]..origin[0] + size[0] {
                    f(self.voxels[((z * self.dims[1] + y) * self.dims[0] + x) as usize]);
                }
            }
        }
    }
}

impl BrickSource for Memory {
    fn has_level(&self, level: usize) -> bool {
        level == 0
    }
    fn read_box(&self, _level: usize, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), String> {
        let mut at = 0;
        self.each(origin, size, |v| {
            out[at..at + 2].copy_from_slice(&v.to_ne_bytes());
            at += 2;
        });
        Ok(())
    }
    fn box_range(&self, _level: usize, origin: [u64; 3], size: [u64; 3]) -> Option<(f64, f64)> {
        if !self.ranges {
            return None;
        }
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        self.each(origin, size, |v| (lo, hi) = (lo.min(v as f64), hi.max(v as f64)));
        Some((lo, hi))
    }
    fn range_counts(&self) -> RangeCounts {
        RangeCounts {
            known_at_open: self.ranges as u64,
            ..Default::default()
        }
    }
}

fn volume(dims: [u64; 3], voxels: Vec<u16>, ranges: bool) -> TreeVolume {
    let header = Header {
        version: voxcast_format::VERSION,
        dtype: DType::U16,
        layout: Layout::Morton,
        brick: 16,
        dims,
        spacing: [1.0; 3],
        origin: [0.0; 3],
        affine: Header::diagonal_affine([1.0; 3], [0.0; 3]),
        labels: false,
        channels: 1,
        value_min: 0.0,
        value_max: 65535.0,
        stored_bricks: 0,
        data_bytes: 0,
        octree_crc: 0,
    };
    let src = Memory { dims, voxels, ranges };
    TreeVolume::from_source(header, Arc::new(src), Path::new("memory")).unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

    #[test]
    fn learned_ranges_never_change_the_image(
        dims in (20u64..60, 16u64..50, 16u64..40),
        cut in 0.2f64..0.8,
        seed in 0u64..1000,
        zero_below in 0.0f64..0.5,
        az in 0.0f64..360.0,
        el in -60.0f64..60.0,
        lossless in any::<bool>(),
    ) {
        let dims = [dims.0, dims.1, dims.2];
        let n = dims.iter().product::<u64>();
        // Zeros where x < cut * width; else values spread over the type's range.
        let voxels: Vec<u16> = (0..n)
            .map(|i| {
                let x = i % dims[0];
                if (x as f64) < cut * dims[0] as f64 {
                    0
                } else {
                    ((i * 2654435761 + seed * 97) >> 5) as u16
                }
            })
            .collect();
        let tf = TransferFunction::new(
            vec![(0.0, [1.0, 0.8, 0.2]), (1.0, [0.2, 0.5, 1.0])],
            vec![(0.0, 0.0), (zero_below, 0.0), (1.0, 30.0)],
            None,
        )
        .unwrap();
        let camera = Camera::orbit(az, el, 2.2, [0.0; 3], 35.0);
        let settings = RenderSettings {
            width: 40,
            height: 32,
            threads: Some(2),
            lod: if lossless { Lod::Lossless } else { Lod::Quality(1.0) },
            ..Default::default()
        };
        let knowing = volume(dims, voxels.clone(), true);
        let blind = volume(dims, voxels, false);
        // Every node of the knowing volume has its range at open; none of the blind one's.
        prop_assert_eq!(knowing.range_counts().unwrap().1, knowing.node_count());
        prop_assert_eq!(blind.range_counts().unwrap().1, 0);
        let (a, sa) = render(&knowing, &camera, &tf, &settings).unwrap();
        let (b, sb) = render(&blind, &camera, &tf, &settings).unwrap();
        prop_assert_eq!(sb.nodes_skipped, 0);
        prop_assert!(a.pixels == b.pixels, "images differ ({} nodes skipped)", sa.nodes_skipped);
    }
}

/// The case the property leans on: seen from the side of the zeros, the knowing volume skips
/// nodes (so the property compares skipping against none) and the images are the same.
#[test]
fn the_zeros_are_skipped_and_the_image_is_the_same() {
    let dims = [48u64, 30, 30];
    let voxels: Vec<u16> = (0..dims.iter().product::<u64>())
        .map(|i| if i % 48 < 31 { 0 } else { ((i * 2654435761) >> 5) as u16 })
        .collect();
    let tf = TransferFunction::new(vec![(0.0, [1.0; 3])], vec![(0.0, 0.0), (0.1, 0.0), (1.0, 20.0)], None).unwrap();
    let camera = Camera::orbit(180.0, 10.0, 2.2, [0.0; 3], 35.0);
    let settings = RenderSettings {
        width: 40,
        height: 32,
        threads: Some(2),
        lod: Lod::Lossless,
        ..Default::default()
    };
    let (a, sa) = render(&volume(dims, voxels.clone(), true), &camera, &tf, &settings).unwrap();
    let (b, sb) = render(&volume(dims, voxels, false), &camera, &tf, &settings).unwrap();
    assert!(
        sa.nodes_skipped > 0 && sb.nodes_skipped == 0,
        "{} {}",
        sa.nodes_skipped,
        sb.nodes_skipped
    );
    assert!(a.pixels == b.pixels);
    assert!(a.pixels.iter().any(|&p| p > 0), "something is drawn");
}
