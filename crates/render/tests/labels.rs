//! Issue 21: label volumes render by nearest sampling with a label table, on every renderer,
//! instruction set and level; no frame shows an id the data lacks.

use std::path::Path;
use voxcast_format::Layout;
use voxcast_render::{render, Camera, Isa, LabelTable, Lod, RenderSettings, RendererKind, TransferFunction};
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::{MemorySource, TreeVolume};

/// Two ids, 1 and 9, in interleaved slabs and a ball: a filter or trilinear sample would make
/// every id in between at their borders.
fn two_ids(dims: [u64; 3]) -> Vec<u16> {
    let c = dims.map(|d| d as f64 / 2.0);
    let mut v = Vec::new();
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let r2: f64 = [x, y, z].iter().zip(c).map(|(&p, c)| (p as f64 - c).powi(2)).sum();
                let slab = (x / 3 + y / 5) % 2 == 0;
                v.push(if r2 < (dims[0] as f64 / 3.0).powi(2) || slab {
                    9
                } else {
                    1
                });
            }
        }
    }
    v
}

fn dataset(dir: &Path, name: &str, dims: [u64; 3], v: &[u16], labels: bool) -> TreeVolume {
    let out = dir.join(name);
    let opts = ConvertOptions {
        brick: 16,
        layout: Layout::Morton,
        threads: Some(2),
        labels,
        ..Default::default()
    };
    convert(&MemorySource::from_voxels(dims, v), &out, &opts, &NoProgress).unwrap();
    TreeVolume::open(&out).unwrap()
}

fn only(ids: &[i64]) -> LabelTable {
    LabelTable {
        visible: Some(ids.iter().copied().collect()),
        ..Default::default()
    }
}

#[test]
fn no_renderer_at_any_level_shows_an_id_the_data_lacks() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [50, 44, 40];
    let v = two_ids(dims);
    let vol = dataset(dir.path(), "labels", dims, &v, true);
    assert!(vol.top_level() >= 2);
    let tf = TransferFunction::preset("gray").unwrap();
    let cam = Camera::orbit(35.0, 20.0, 2.0, [0.0; 3], 35.0);
    let base = RenderSettings {
        width: 48,
        height: 48,
        threads: Some(2),
        ..Default::default()
    };
    let mut lods = vec![Lod::Lossless, Lod::Quality(1.0), Lod::Quality(4.0)];
    lods.extend((1..=vol.top_level()).map(Lod::Level));
    for lod in lods {
        let mut reference = None;
        for renderer in [RendererKind::Scalar, RendererKind::Simd, RendererKind::Packlet] {
            for isa in [Isa::detect(), Isa::Avx2.capped(), Isa::Portable] {
                for preintegration in [true, false] {
                    let s = RenderSettings {
                        lod,
                        renderer,
                        isa: Some(isa),
                        preintegration,
                        ..base.clone()
                    };
                    // Only ids that do not exist are visible: the frame must stay black.
                    let hidden = RenderSettings {
                        labels: Some(only(&[2, 3, 4, 5, 6, 7, 8])),
                        ..s.clone()
                    };
                    let (img, _) = render(&vol, &cam, &tf, &hidden).unwrap();
                    let lit = img.pixels.iter().filter(|&&p| p > 0).count();
                    assert_eq!(lit, 0, "{lod:?} {renderer:?} {isa:?}: {lit} channels show invented ids");
                    // Id 9 alone: the same picture on every path.
                    let shown = RenderSettings {
                        labels: Some(only(&[9])),
                        ..s
                    };
                    let (img, _) = render(&vol, &cam, &tf, &shown).unwrap();
                    let r = reference.get_or_insert_with(|| img.clone());
                    let p = voxcast_render::psnr(&img, r).unwrap_or(f64::INFINITY);
                    assert!(
                        p >= 45.0,
                        "{lod:?} {renderer:?} {isa:?}: {p:.1} dB against the first path"
                    );
                }
            }
        }
        let r = reference.unwrap();
        assert!(
            r.pixels.iter().filter(|&&p| p > 30).count() > 200,
            "{lod:?}: id 9 barely shows"
        );
    }
    // The same voxels as intensities, trilinear and filtered, do show the ids in between: the
    // test above can fail.
    let plain = dataset(dir.path(), "plain", dims, &v, false);
    let middle = TransferFunction::new(
        vec![(0.0, [1.0, 1.0, 1.0])],
        vec![
            (0.0, 0.0),
            (2.0 / 65535.0, 0.0),
            (3.0 / 65535.0, 200.0),
            (7.0 / 65535.0, 200.0),
            (8.0 / 65535.0, 0.0),
        ],
        None,
    )
    .unwrap();
    let s = RenderSettings {
        lod: Lod::Level(1),
        ..base.clone()
    };
    let (img, _) = render(&plain, &cam, &middle, &s).unwrap();
    assert!(img.pixels.iter().any(|&p| p > 0), "trilinear sampling should blend ids");
}

/// The default table: stable colours (the same image twice, and the same colour for an id in
/// another dataset), id 0 transparent.
#[test]
fn default_colours_are_stable_and_zero_is_background() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [30, 30, 30];
    let v: Vec<u16> = (0..27000u32).map(|i| if (i % 30) < 15 { 0 } else { 5 }).collect();
    let vol = dataset(dir.path(), "a", dims, &v, true);
    let tf = TransferFunction::preset("gray").unwrap();
    let cam = Camera::orbit(0.0, 0.0, 2.0, [0.0; 3], 35.0);
    let s = RenderSettings {
        width: 32,
        height: 32,
        threads: Some(2),
        lod: Lod::Lossless,
        ..Default::default()
    };
    let (a, _) = render(&vol, &cam, &tf, &s).unwrap();
    let (b, _) = render(&vol, &cam, &tf, &s).unwrap();
    assert_eq!(a.pixels, b.pixels);
    let colour = voxcast_render::labels::hashed_color(5);
    // The centre pixel looks down -x through 15 voxels of id 5: nearly opaque in its colour.
    let i = (16 * 32 + 16) * 3;
    for c in 0..3 {
        assert!(
            (a.pixels[i + c] as f64 - colour[c] * 255.0).abs() < 12.0,
            "{:?} vs {colour:?}",
            &a.pixels[i..i + 3]
        );
    }
    let none = RenderSettings {
        labels: Some(only(&[0])),
        ..s
    };
    let (img, _) = render(&vol, &cam, &tf, &none).unwrap();
    assert!(img.pixels.iter().all(|&p| p == 0), "id 0 has no entry: transparent");
}

/// Issue 21: the fidelity estimate notices label loss. Coarse label bricks carry the share of
/// changed ids, so a coarse frame of a ragged label volume is not reported exact, and coarser
/// levels are estimated worse; a label volume with no change (one id) is exact at every level.
#[test]
fn the_fidelity_estimate_sees_changed_labels() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [50, 44, 40];
    let vol = dataset(dir.path(), "ragged", dims, &two_ids(dims), true);
    let tf = TransferFunction::preset("gray").unwrap();
    let cam = Camera::orbit(35.0, 20.0, 2.0, [0.0; 3], 35.0);
    let at = |vol: &TreeVolume, l: usize| {
        let s = RenderSettings {
            width: 48,
            height: 48,
            threads: Some(2),
            lod: Lod::Level(l),
            labels: Some(only(&[9])),
            ..Default::default()
        };
        render(vol, &cam, &tf, &s).unwrap().1.estimated_psnr_db
    };
    let (e1, e2) = (
        at(&vol, 1).expect("level 1 is not exact"),
        at(&vol, 2).expect("level 2"),
    );
    assert!(
        e2 < e1,
        "level 2 ({e2:.1} dB) should be estimated worse than level 1 ({e1:.1} dB)"
    );
    let one = dataset(dir.path(), "one", dims, &vec![9u16; 50 * 44 * 40], true);
    assert_eq!(
        at(&one, 1),
        None,
        "one id everywhere: nothing changed, the frame is exact"
    );
}
