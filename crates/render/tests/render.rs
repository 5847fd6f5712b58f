//! End-to-end rendering tests: analytic scenes first, then every code path against every other.

use std::path::{Path, PathBuf};
use voxcast_format::{DType, Layout, Voxel, BRICK_SIZES};
use voxcast_render::{
    psnr, render, render_raw, Camera, Cancel, Image, Isa, Lod, Projection, RenderError, RenderSettings, RendererKind,
    TransferFunction,
};
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::generate::{generate, Generator, Kind};
use voxcast_volume::{MemorySource, RawVolume, TreeVolume};

fn dataset<T: Voxel>(dir: &Path, name: &str, dims: [u64; 3], voxels: &[T], brick: u64, layout: Layout) -> TreeVolume {
    let out = dir.join(name);
    let opts = ConvertOptions {
        brick,
        layout,
        threads: Some(2),
        ..Default::default()
    };
    convert(&MemorySource::from_voxels(dims, voxels), &out, &opts, &NoProgress).unwrap();
    TreeVolume::open(&out).unwrap()
}

fn ct_dataset(dir: &Path, dims: [u64; 3], brick: u64, layout: Layout) -> (TreeVolume, PathBuf) {
    let raw = dir.join(format!("ct-{}.raw", dims[0]));
    if !raw.exists() {
        generate(Kind::Ct, dims, DType::U16, 3, &raw).unwrap();
    }
    let out = dir.join(format!("ct-{}-{brick}-{layout}", dims[0]));
    if !out.exists() {
        let g = Generator::new(Kind::Ct, dims, DType::U16, 3).unwrap();
        let opts = ConvertOptions {
            brick,
            layout,
            threads: Some(2),
            ..Default::default()
        };
        convert(&g, &out, &opts, &NoProgress).unwrap();
    }
    (TreeVolume::open(&out).unwrap(), raw)
}

fn settings(w: u32, h: u32) -> RenderSettings {
    RenderSettings {
        width: w,
        height: h,
        threads: Some(2),
        ..Default::default()
    }
}

fn constant_tf(sigma: f64, c: [f64; 3]) -> TransferFunction {
    TransferFunction::new(vec![(0.0, c)], vec![(0.0, sigma)], None).unwrap()
}

fn db(a: &Image, b: &Image) -> f64 {
    psnr(a, b).unwrap()
}

/// Looking down -x with an orthographic camera, every ray through a cube crosses world length 1.
fn ortho_x() -> Camera {
    let mut c = Camera::orbit(0.0, 0.0, 2.0, [0.0; 3], 35.0);
    c.projection = Projection::Orthographic;
    c
}

#[test]
fn constant_volume_matches_beer_lambert_on_every_path() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [40, 40, 40];
    let vol = dataset(dir.path(), "c", dims, &vec![1000u16; 64000], 16, Layout::Morton);
    let (sigma, colour, bg) = (2.0f64, [0.9, 0.5, 0.2], [0.1f32, 0.2, 0.3]);
    let tf = constant_tf(sigma, colour);
    let trans = (-sigma).exp();
    let expect: [u8; 3] =
        std::array::from_fn(|a| ((colour[a] * (1.0 - trans) + bg[a] as f64 * trans) * 255.0).round() as u8);
    let background: [u8; 3] = bg.map(|v| (v * 255.0).round() as u8);
    let top = vol.top_level();
    for lod in [Lod::Lossless, Lod::Quality(1.0), Lod::Level(1), Lod::Level(top)] {
        for (homogeneous, preintegration) in [(true, true), (false, true), (false, false), (true, false)] {
            let s = RenderSettings {
                lod,
                homogeneous,
                preintegration,
                termination: 0.0,
                background: bg,
                ..settings(32, 32)
            };
            let (img, stats) = render(&vol, &ortho_x(), &tf, &s).unwrap();
            // Half height at the target is 2 tan(17.5 deg) = 0.63: the centre pixels see the box.
            for (x, y) in [(16, 16), (12, 20), (20, 12)] {
                let got = img.get(x, y);
                for a in 0..3 {
                    assert!(
                        got[a].abs_diff(expect[a]) <= 1,
                        "{lod:?} h={homogeneous} p={preintegration}: {got:?} vs {expect:?}"
                    );
                }
            }
            // The corners miss the box (|u| = 0.61 > 0.5).
            assert_eq!(img.get(0, 0), background);
            if homogeneous {
                assert_eq!(stats.samples, 0, "a homogeneous volume needs no samples");
            }
        }
    }
}

#[test]
fn empty_volume_gives_the_background() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [30, 20, 10];
    let voxels: Vec<u8> = (0..6000).map(|i| (i % 7) as u8).collect();
    let vol = dataset(dir.path(), "e", dims, &voxels, 16, Layout::Morton);
    // Zero extinction below key 0.5, so values 0..6 are empty; the background shows through.
    let tf = TransferFunction::preset("hot").unwrap();
    for skip in [true, false] {
        let s = RenderSettings {
            background: [0.25, 0.5, 0.75],
            skip_empty: skip,
            ..settings(24, 16)
        };
        let (img, stats) = render(&vol, &Camera::default(), &tf, &s).unwrap();
        assert!(img.pixels.chunks(3).all(|p| p == [64, 128, 191]), "skip={skip}");
        if skip {
            assert_eq!(stats.samples, 0);
            assert!(stats.nodes_skipped > 0);
        }
    }
}

#[test]
fn lossless_tree_equals_raw_and_all_paths_agree() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [72, 64, 56];
    let (vol, raw_path) = ct_dataset(dir.path(), dims, 16, Layout::Morton);
    let raw = RawVolume::open(&raw_path, dims, DType::U16, 0).unwrap();
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::default();
    for preintegration in [true, false] {
        let base = RenderSettings {
            lod: Lod::Lossless,
            preintegration,
            ..settings(64, 48)
        };
        let (reference, _) = render_raw(&raw, [1.0; 3], &cam, &tf, &base).unwrap();
        // The picture must not be trivial for these comparisons to mean anything.
        let lit = reference.pixels.iter().filter(|&&p| p > 20).count();
        assert!(lit > reference.pixels.len() / 10, "only {lit} lit channels");
        for renderer in [RendererKind::Scalar, RendererKind::Simd, RendererKind::Packlet] {
            // Every instruction set this CPU runs (AVX-512 hosts also run the AVX2 kernels).
            for isa in [Isa::detect(), Isa::Avx2.capped(), Isa::Portable] {
                let s = RenderSettings {
                    renderer,
                    isa: Some(isa),
                    ..base.clone()
                };
                let (img, stats) = render(&vol, &cam, &tf, &s).unwrap();
                let p = db(&img, &reference);
                assert!(
                    p >= 50.0,
                    "{renderer:?} {isa:?} preint={preintegration}: {p:.1} dB against raw"
                );
                assert_eq!(stats.max_level, 0);
            }
        }
    }
    // With LOD the renderers still agree with each other.
    let s = settings(64, 48);
    let (scalar, st) = render(
        &vol,
        &cam,
        &tf,
        &RenderSettings {
            renderer: RendererKind::Scalar,
            ..s.clone()
        },
    )
    .unwrap();
    assert!(st.max_level > 0, "quality 1 should reach coarse levels");
    for renderer in [RendererKind::Simd, RendererKind::Packlet] {
        let (img, _) = render(&vol, &cam, &tf, &RenderSettings { renderer, ..s.clone() }).unwrap();
        let p = db(&img, &scalar);
        assert!(p >= 50.0, "{renderer:?} with LOD: {p:.1} dB against scalar");
    }
}

#[test]
fn raw_integrator_agrees_on_every_path() {
    // The raw integrator shades one ray at a time (scalar) or vectors of rays (SIMD, packlet).
    let dir = tempfile::tempdir().unwrap();
    let dims = [72, 64, 56];
    let (_, raw_path) = ct_dataset(dir.path(), dims, 16, Layout::Morton);
    let raw = RawVolume::open(&raw_path, dims, DType::U16, 0).unwrap();
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::orbit(75.0, 35.0, 2.0, [0.0; 3], 35.0);
    for preintegration in [true, false] {
        let base = RenderSettings {
            preintegration,
            renderer: RendererKind::Scalar,
            ..settings(64, 48)
        };
        let (reference, st) = render_raw(&raw, [1.0; 3], &cam, &tf, &base).unwrap();
        let lit = reference.pixels.iter().filter(|&&p| p > 20).count();
        assert!(lit > reference.pixels.len() / 10, "only {lit} lit channels");
        for renderer in [RendererKind::Simd, RendererKind::Packlet] {
            for isa in [Isa::detect(), Isa::Avx2.capped(), Isa::Portable] {
                let s = RenderSettings {
                    renderer,
                    isa: Some(isa),
                    ..base.clone()
                };
                let (img, sv) = render_raw(&raw, [1.0; 3], &cam, &tf, &s).unwrap();
                let p = db(&img, &reference);
                assert!(
                    p >= 50.0,
                    "{renderer:?} {isa:?} preint={preintegration}: {p:.1} dB against scalar"
                );
                let ratio = sv.samples as f64 / st.samples as f64;
                assert!(
                    (ratio - 1.0).abs() < 0.01,
                    "{renderer:?} {isa:?}: {} vs {} samples",
                    sv.samples,
                    st.samples
                );
            }
        }
    }
}

/// Every voxel type through every tree path and the raw integrator's paths: the vector kernels
/// convert each type with their own gathers (sign extension, unsigned 32-bit, f32 with NaN).
fn all_paths_agree_for<T: Voxel>(dir: &Path, map: impl Fn(f64) -> f64, nan_slab: bool) {
    let dims = [40u64, 36, 34];
    let g = Generator::new(Kind::Ct, dims, DType::U16, 9).unwrap();
    let voxels: Vec<T> = (0..dims[2])
        .flat_map(|z| (0..dims[1]).flat_map(move |y| (0..dims[0]).map(move |x| (x, y, z))))
        .map(|(x, y, z)| {
            if nan_slab && (10..13).contains(&x) {
                T::from_f64(f64::NAN)
            } else {
                T::from_f64(map(g.value(x, y, z)))
            }
        })
        .collect();
    let name = format!("{:?}", T::DTYPE);
    let vol = dataset(dir, &name, dims, &voxels, 16, Layout::Morton);
    let raw_path = dir.join(format!("{name}.raw"));
    let mut bytes = vec![0u8; voxels.len() * T::DTYPE.size()];
    for (v, o) in voxels.iter().zip(bytes.chunks_exact_mut(T::DTYPE.size())) {
        v.write_le(o);
    }
    std::fs::write(&raw_path, &bytes).unwrap();
    let raw = RawVolume::open(&raw_path, dims, T::DTYPE, 0).unwrap();
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::orbit(40.0, 25.0, 2.0, [0.0; 3], 35.0);
    // f32 data maps its finite min..max; give the raw integrator the same range as the tree.
    let range = T::DTYPE
        .is_float()
        .then(|| [vol.header().value_min, vol.header().value_max]);
    let base = RenderSettings {
        lod: Lod::Lossless,
        renderer: RendererKind::Scalar,
        range,
        ..settings(40, 40)
    };
    let (reference, _) = render(&vol, &cam, &tf, &base).unwrap();
    let lit = reference.pixels.iter().filter(|&&p| p > 20).count();
    assert!(lit > reference.pixels.len() / 20, "{name}: only {lit} lit channels");
    for renderer in [RendererKind::Scalar, RendererKind::Simd, RendererKind::Packlet] {
        for isa in [Isa::detect(), Isa::Avx2.capped(), Isa::Portable] {
            let s = RenderSettings {
                renderer,
                isa: Some(isa),
                ..base.clone()
            };
            let (img, _) = render(&vol, &cam, &tf, &s).unwrap();
            let p = db(&img, &reference);
            assert!(p >= 50.0, "{name} tree {renderer:?} {isa:?}: {p:.1} dB against scalar");
            let (img, _) = render_raw(&raw, [1.0; 3], &cam, &tf, &s).unwrap();
            let p = db(&img, &reference);
            assert!(p >= 50.0, "{name} raw {renderer:?} {isa:?}: {p:.1} dB against the tree");
        }
    }
}

#[test]
fn every_voxel_type_agrees_on_every_path() {
    let dir = tempfile::tempdir().unwrap();
    all_paths_agree_for::<u8>(dir.path(), |v| v * 255.0, false);
    all_paths_agree_for::<i8>(dir.path(), |v| v * 255.0 - 128.0, false);
    all_paths_agree_for::<u16>(dir.path(), |v| v * 65535.0, false);
    all_paths_agree_for::<i16>(dir.path(), |v| v * 65535.0 - 32768.0, false);
    all_paths_agree_for::<u32>(dir.path(), |v| v * 4.0e9, false);
    all_paths_agree_for::<f32>(dir.path(), |v| v * 3.0 - 1.0, true);
}

#[test]
fn optimizations_do_not_change_the_picture() {
    let dir = tempfile::tempdir().unwrap();
    let (vol, _) = ct_dataset(dir.path(), [64, 64, 64], 16, Layout::Morton);
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::orbit(120.0, -15.0, 2.0, [0.0; 3], 35.0);
    for lod in [Lod::Lossless, Lod::Quality(1.0)] {
        let on = RenderSettings {
            lod,
            ..settings(64, 64)
        };
        let off = RenderSettings {
            skip_empty: false,
            homogeneous: false,
            prefetch: false,
            ..on.clone()
        };
        let (a, sa) = render(&vol, &cam, &tf, &on).unwrap();
        let (b, sb) = render(&vol, &cam, &tf, &off).unwrap();
        let p = db(&a, &b);
        assert!(p >= 50.0, "{lod:?}: skipping on vs off {p:.1} dB");
        assert!(sa.nodes_skipped + sa.nodes_homogeneous > 0 && sb.nodes_skipped == 0);
        assert!(sa.samples < sb.samples, "skipping should save samples");
        // One thread and many give the same image.
        let (c, _) = render(
            &vol,
            &cam,
            &tf,
            &RenderSettings {
                threads: Some(1),
                ..on.clone()
            },
        )
        .unwrap();
        assert_eq!(a, c);
    }
}

#[test]
fn quality_falls_with_q_and_uniform_levels_work() {
    let dir = tempfile::tempdir().unwrap();
    let (vol, _) = ct_dataset(dir.path(), [64, 64, 64], 16, Layout::Morton);
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::default();
    let (lossless, _) = render(
        &vol,
        &cam,
        &tf,
        &RenderSettings {
            lod: Lod::Lossless,
            ..settings(64, 64)
        },
    )
    .unwrap();
    let mut last = f64::INFINITY;
    let mut last_level = 0.0;
    for q in [64.0, 4.0, 1.0, 0.25, 0.05] {
        let (img, st) = render(
            &vol,
            &cam,
            &tf,
            &RenderSettings {
                lod: Lod::Quality(q),
                ..settings(64, 64)
            },
        )
        .unwrap();
        let p = db(&img, &lossless);
        assert!(p <= last + 0.05, "quality {q}: {p:.2} dB rose above {last:.2}");
        assert!(st.mean_level >= last_level, "mean level fell at quality {q}");
        last = p;
        last_level = st.mean_level;
    }
    assert!(last < 40.0, "the coarsest quality should lose detail ({last:.1} dB)");
    for l in 0..=vol.top_level() {
        let (_, st) = render(
            &vol,
            &cam,
            &tf,
            &RenderSettings {
                lod: Lod::Level(l),
                ..settings(32, 32)
            },
        )
        .unwrap();
        assert_eq!(st.max_level, l);
    }
}

#[test]
fn every_brick_size_and_layout_gives_the_same_lossless_image() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [48u64, 40, 36];
    let g = Generator::new(Kind::Ct, dims, DType::U8, 5).unwrap();
    let voxels: Vec<u8> = (0..dims[2])
        .flat_map(|z| (0..dims[1]).flat_map(move |y| (0..dims[0]).map(move |x| (x, y, z))))
        .map(|(x, y, z)| g.voxel(x, y, z) as u8)
        .collect();
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::orbit(200.0, 30.0, 2.0, [0.0; 3], 35.0);
    let s = RenderSettings {
        lod: Lod::Lossless,
        ..settings(48, 48)
    };
    let mut reference: Option<Image> = None;
    for brick in BRICK_SIZES.into_iter().filter(|&b| b <= 64) {
        for layout in [Layout::Morton, Layout::Linear] {
            let vol = dataset(dir.path(), &format!("b{brick}{layout}"), dims, &voxels, brick, layout);
            let (img, _) = render(&vol, &cam, &tf, &s).unwrap();
            match &reference {
                None => reference = Some(img),
                Some(r) => {
                    let p = db(&img, r);
                    assert!(p >= 50.0, "brick {brick} {layout}: {p:.1} dB");
                }
            }
        }
    }
}

/// Golden image: compared with a PSNR floor; a failing run writes the actual image and a diff
/// next to the reference. `VOXCAST_BLESS=1` promotes the actual image to the reference.
#[test]
fn golden_ct_view() {
    let dir = tempfile::tempdir().unwrap();
    let (vol, _) = ct_dataset(dir.path(), [64, 64, 64], 32, Layout::Morton);
    let tf = TransferFunction::preset("bone").unwrap();
    let (img, _) = render(&vol, &Camera::default(), &tf, &settings(64, 64)).unwrap();
    let golden = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/golden/ct64-bone.png");
    if std::env::var_os("VOXCAST_BLESS").is_some() {
        std::fs::create_dir_all(golden.parent().unwrap()).unwrap();
        img.write_png(&golden).unwrap();
        return;
    }
    let reference = Image::read_png(&golden).expect("golden image missing: run with VOXCAST_BLESS=1");
    let p = db(&img, &reference);
    if p < 45.0 {
        let actual = golden.with_file_name("ct64-bone.actual.png");
        img.write_png(&actual).unwrap();
        img.diff(&reference)
            .unwrap()
            .write_png(&golden.with_file_name("ct64-bone.diff.png"))
            .unwrap();
        panic!("golden image differs: {p:.1} dB < 45 dB; wrote {}", actual.display());
    }
}

#[test]
fn a_cancelled_frame_stops_with_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let (vol, raw) = ct_dataset(tmp.path(), [48, 48, 48], 16, Layout::Morton);
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::default();
    let cancel = Cancel::new();
    let mut s = settings(64, 64);
    s.cancel = Some(cancel.clone());
    // Not yet cancelled: a normal frame.
    assert!(render(&vol, &cam, &tf, &s).is_ok());
    cancel.cancel();
    assert!(matches!(render(&vol, &cam, &tf, &s), Err(RenderError::Cancelled)));
    let rv = RawVolume::open(&raw, [48, 48, 48], DType::U16, 0).unwrap();
    assert!(matches!(
        render_raw(&rv, [1.0; 3], &cam, &tf, &s),
        Err(RenderError::Cancelled)
    ));
}

#[test]
fn cancelling_from_another_thread_ends_a_long_frame_early() {
    let tmp = tempfile::tempdir().unwrap();
    let (vol, _) = ct_dataset(tmp.path(), [96, 96, 96], 32, Layout::Morton);
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::default();
    let mut s = settings(1024, 1024);
    s.lod = Lod::Lossless;
    s.threads = Some(1);
    s.prefetch = false;
    let t0 = std::time::Instant::now();
    render(&vol, &cam, &tf, &s).unwrap();
    let full = t0.elapsed();
    let cancel = Cancel::new();
    s.cancel = Some(cancel.clone());
    let r = std::thread::scope(|sc| {
        sc.spawn(|| {
            std::thread::sleep(full / 10);
            cancel.cancel();
        });
        render(&vol, &cam, &tf, &s)
    });
    // Set a tenth of the way through, the flag stops the frame (no timing is asserted).
    assert!(
        matches!(r, Err(RenderError::Cancelled)),
        "{:?}",
        r.map(|(_, st)| st.time_s)
    );
}
