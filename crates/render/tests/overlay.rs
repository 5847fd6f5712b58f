//! Issue 21 item 2: a label volume over an intensity image "works like any two channels": layers
//! from two datasets on one grid, of different voxel types and layouts, composite in one pass
//! (docs/rendering.md, "Several channels"). A hidden overlay changes nothing; an intensity layer
//! with a zero TF leaves the labels exactly as alone; the overlay's ids are never blended.

use std::collections::BTreeMap;
use std::path::Path;
use voxcast_format::{Layout, Voxel};
use voxcast_render::{
    render_channels, Camera, Image, LabelTable, Layer, Lod, Mode, RenderSettings, RendererKind, TransferFunction,
};
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::{MemorySource, TreeVolume};

const DIMS: [u64; 3] = [44, 40, 36];

fn dataset<T: Voxel>(dir: &Path, name: &str, v: &[T], layout: Layout, labels: bool) -> TreeVolume {
    let out = dir.join(name);
    let opts = ConvertOptions {
        brick: 16,
        layout,
        threads: Some(2),
        labels,
        ..Default::default()
    };
    convert(&MemorySource::from_voxels(DIMS, v), &out, &opts, &NoProgress).unwrap();
    TreeVolume::open(&out).unwrap()
}

fn voxels<T>(f: impl Fn(f64, f64, f64) -> T) -> Vec<T> {
    (0..DIMS[2])
        .flat_map(|z| (0..DIMS[1]).flat_map(move |y| (0..DIMS[0]).map(move |x| (x, y, z))))
        .map(|(x, y, z)| f(x as f64, y as f64, z as f64))
        .collect()
}

/// A u16 "scan" (a smooth ball) and a u8 segmentation in linear layout: id 2 a ball inside the
/// scan's, id 5 a slab partly outside it, 0 elsewhere.
fn scan_and_labels(dir: &Path) -> (TreeVolume, TreeVolume) {
    let scan = voxels(|x, y, z| {
        let r = ((x - 22.0).powi(2) + (y - 20.0).powi(2) + (z - 18.0).powi(2)).sqrt();
        if r < 16.0 {
            (20000.0 + 15000.0 * (x / 5.0).sin() * (z / 7.0).cos()) as u16
        } else {
            0
        }
    });
    let seg = voxels(|x, y, z| {
        let r = ((x - 18.0).powi(2) + (y - 20.0).powi(2) + (z - 18.0).powi(2)).sqrt();
        if r < 7.0 {
            2u8
        } else if x > 28.0 && y < 14.0 {
            5
        } else {
            0
        }
    });
    (
        dataset(dir, "scan.vxc", &scan, Layout::Morton, false),
        dataset(dir, "seg.vxc", &seg, Layout::Linear, true),
    )
}

fn settings() -> RenderSettings {
    RenderSettings {
        width: 44,
        height: 40,
        threads: Some(2),
        renderer: RendererKind::Scalar,
        ..Default::default()
    }
}

fn layer<'a>(vol: &'a TreeVolume, tf: &'a TransferFunction, labels: Option<&'a LabelTable>, dataset: u32) -> Layer<'a> {
    Layer {
        labels,
        dataset,
        ..Layer::new(vol, tf)
    }
}

fn table(entries: &[(i64, [f64; 4])], visible: Option<&[i64]>) -> LabelTable {
    LabelTable {
        entries: entries.iter().copied().collect::<BTreeMap<_, _>>(),
        visible: visible.map(|v| v.iter().copied().collect()),
    }
}

/// Hiding every id of the overlay gives the scan alone, bit for bit, and reads none of the
/// overlay's bricks; an intensity layer with a zero TF gives the labels alone, bit for bit.
/// In DVR, point-sampled and pre-integrated, lossless and LOD.
#[test]
fn a_hidden_layer_changes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let (scan, seg) = scan_and_labels(tmp.path());
    let bone = TransferFunction::preset("bone").unwrap();
    let zero = TransferFunction::new(
        vec![(0.0, [1.0; 3]), (1.0, [1.0; 3])],
        vec![(0.0, 0.0), (1.0, 0.0)],
        None,
    )
    .unwrap();
    let hidden = table(&[], Some(&[]));
    let shown = table(&[(5, [1.0, 0.2, 0.1, 2.0])], None);
    let cam = Camera::orbit(30.0, 20.0, 2.0, [0.0; 3], 35.0);
    for preintegration in [false, true] {
        for lod in [Lod::Lossless, Lod::Quality(1.0)] {
            let s = RenderSettings {
                preintegration,
                lod,
                ..settings()
            };
            let what = format!("pre {preintegration} {lod:?}");
            let (alone, sa) = render_channels(&[layer(&scan, &bone, None, 0)], &cam, &s).unwrap();
            let (over, so) = render_channels(
                &[layer(&scan, &bone, None, 0), layer(&seg, &bone, Some(&hidden), 1)],
                &cam,
                &s,
            )
            .unwrap();
            assert_eq!(alone.pixels, over.pixels, "{what}");
            assert!(sa.samples > 0, "{what}");
            assert_eq!(so.channels[1].bricks, 0, "{what}: hidden labels read nothing");
            assert_eq!(so.channels[1].dataset, 1);

            let (labels, sl) = render_channels(&[layer(&seg, &bone, Some(&shown), 0)], &cam, &s).unwrap();
            let (with_zero, _) = render_channels(
                &[layer(&scan, &zero, None, 0), layer(&seg, &bone, Some(&shown), 1)],
                &cam,
                &s,
            )
            .unwrap();
            assert!(sl.samples > 0, "{what}");
            assert_eq!(labels.pixels, with_zero.pixels, "{what}: the labels alone");
        }
    }
}

/// Every overlay pixel of an opaque label table over a transparent scan is the background or
/// exactly one id's colour (to the table's 10-bit colour packing): nearest sampling, no id
/// blended with another or with 0, at every LOD.
#[test]
fn overlay_ids_are_never_blended() {
    let tmp = tempfile::tempdir().unwrap();
    let (scan, seg) = scan_and_labels(tmp.path());
    let zero = TransferFunction::new(
        vec![(0.0, [1.0; 3]), (1.0, [1.0; 3])],
        vec![(0.0, 0.0), (1.0, 0.0)],
        None,
    )
    .unwrap();
    let (c2, c5) = ([0.0, 0.0, 1.0], [1.0, 1.0, 0.0]);
    let opaque = table(
        &[(2, [c2[0], c2[1], c2[2], 1e6]), (5, [c5[0], c5[1], c5[2], 1e6])],
        None,
    );
    let cam = Camera::orbit(50.0, 30.0, 2.2, [0.0; 3], 35.0);
    for lod in [Lod::Lossless, Lod::Quality(1.0), Lod::Level(1), Lod::Level(2)] {
        let s = RenderSettings {
            lod,
            preintegration: true,
            background: [0.0; 3],
            ..settings()
        };
        let (img, _) = render_channels(
            &[layer(&scan, &zero, None, 0), layer(&seg, &zero, Some(&opaque), 1)],
            &cam,
            &s,
        )
        .unwrap();
        let mut seen = [0usize; 3];
        for p in rgb(&img) {
            let near = |c: [f64; 3]| (0..3).all(|a| (p[a] - c[a]).abs() <= 2.0 / 255.0);
            let k = [[0.0; 3], c2, c5].iter().position(|&c| near(c));
            assert!(k.is_some(), "{lod:?}: pixel {p:?} blends ids");
            seen[k.unwrap()] += 1;
        }
        assert!(seen.iter().all(|&n| n > 0), "{lod:?}: {seen:?}");
    }
}

/// Layers must share the grid, labels do not composite in MIP, and a byte budget does not bind
/// several layers yet: one error each.
#[test]
fn layers_of_other_grids_and_label_mip_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let (scan, seg) = scan_and_labels(tmp.path());
    let other = {
        let out = tmp.path().join("other.vxc");
        let v = vec![1u16; 20 * 20 * 20];
        let opts = ConvertOptions {
            brick: 16,
            ..Default::default()
        };
        convert(&MemorySource::from_voxels([20, 20, 20], &v), &out, &opts, &NoProgress).unwrap();
        TreeVolume::open(&out).unwrap()
    };
    let bone = TransferFunction::preset("bone").unwrap();
    let cam = Camera::default();
    let err = render_channels(
        &[layer(&scan, &bone, None, 0), layer(&other, &bone, None, 1)],
        &cam,
        &settings(),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("share the grid") && !err.contains('\n'), "{err}");
    let mip = RenderSettings {
        mode: Mode::Mip,
        ..settings()
    };
    let err = render_channels(&[layer(&scan, &bone, None, 0), layer(&seg, &bone, None, 1)], &cam, &mip)
        .unwrap_err()
        .to_string();
    assert!(err.contains("DVR only"), "{err}");
    let budget = RenderSettings {
        budget: voxcast_render::Budget::Bytes(1 << 20),
        ..settings()
    };
    let err = render_channels(
        &[layer(&scan, &bone, None, 0), layer(&seg, &bone, None, 1)],
        &cam,
        &budget,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("does not bind"), "{err}");
}

fn rgb(img: &Image) -> impl Iterator<Item = [f64; 3]> + '_ {
    img.pixels
        .chunks_exact(3)
        .map(|p| [p[0], p[1], p[2]].map(|v| v as f64 / 255.0))
}
