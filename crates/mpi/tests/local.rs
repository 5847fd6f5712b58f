//! Parallel frames on a group of in-process ranks (threads) against the single-process render
//! (issue 18): the decomposition, the parts and the compositing, without an MPI library.

use std::path::{Path, PathBuf};
use std::time::Duration;
use voxcast_format::{DType, Layout};
use voxcast_mpi::{render, LocalGroup, MpiError, Transport};
use voxcast_render::{
    psnr, Camera, Clip, Image, Lod, Mode, RenderSettings, RenderStats, Shading, TransferFunction, World,
};
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::generate::{Generator, Kind};
use voxcast_volume::{TreeVolume, VolumeError, VolumeSource};

/// A CT-like volume in 16^3 bricks.
fn ct(dir: &Path) -> PathBuf {
    let out = dir.join("ct");
    let g = Generator::new(Kind::Ct, [80, 72, 64], DType::U16, 5).unwrap();
    let opts = ConvertOptions {
        brick: 16,
        layout: Layout::Morton,
        threads: Some(2),
        ..Default::default()
    };
    convert(&g, &out, &opts, &NoProgress).unwrap();
    out
}

fn single(dir: &Path, cam: &Camera, tf: &TransferFunction, s: &RenderSettings) -> (Image, RenderStats) {
    voxcast_render::render(&TreeVolume::open(dir).unwrap(), cam, tf, s).unwrap()
}

/// Render on `n` in-process ranks; rank 0's result.
fn parallel(n: usize, dir: &Path, cam: &Camera, tf: &TransferFunction, s: &RenderSettings) -> (Image, RenderStats) {
    let group = LocalGroup::new(n, Duration::from_secs(60));
    let results: Vec<_> = std::thread::scope(|sc| {
        let hs: Vec<_> = group
            .iter()
            .map(|t| sc.spawn(move || render(t, || TreeVolume::open(dir).map_err(|e| e.to_string()), cam, tf, s)))
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let mut it = results.into_iter();
    let (img, stats, mpi) = it.next().unwrap().unwrap().unwrap();
    for r in it {
        assert!(r.unwrap().is_none());
    }
    assert_eq!(mpi.ranks, n);
    (img, stats)
}

fn settings(lod: Lod) -> RenderSettings {
    RenderSettings {
        width: 64,
        height: 48,
        lod,
        threads: Some(1),
        ..Default::default()
    }
}

#[test]
fn one_to_four_ranks_match_one_process() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = ct(tmp.path());
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::default();
    let (lossless, _) = single(&dir, &cam, &tf, &settings(Lod::Lossless));
    for (lod, floor) in [(Lod::Lossless, 50.0), (Lod::Quality(1.0), 45.0)] {
        let s = settings(lod);
        let (want, want_stats) = single(&dir, &cam, &tf, &s);
        for n in 1..=4 {
            let (got, stats) = parallel(n, &dir, &cam, &tf, &s);
            let p = psnr(&want, &got).unwrap();
            // Against lossless too: whether the parts' LOD (opacity restarting per box) is
            // nearer to lossless than one process's.
            eprintln!(
                "{lod:?}, {n} ranks: {p:.1} dB against one process; against lossless {:.1} dB (one process {:.1} dB)",
                psnr(&lossless, &got).unwrap(),
                psnr(&lossless, &want).unwrap()
            );
            assert!(p >= floor, "{lod:?} on {n} ranks: {p:.1} dB");
            if n == 1 {
                assert_eq!(got.pixels, want.pixels, "one rank draws the single-process bytes");
                assert_eq!(stats.samples, want_stats.samples);
            }
        }
    }
}

/// Without early termination, lossless parts add up to one process's frame but for rounding
/// and the pre-integration segments cut at the box faces.
#[test]
fn without_early_termination_lossless_parts_are_nearly_exact() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = ct(tmp.path());
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::default();
    let s = RenderSettings {
        termination: 0.0,
        ..settings(Lod::Lossless)
    };
    let (want, _) = single(&dir, &cam, &tf, &s);
    for n in [2, 4] {
        let (got, _) = parallel(n, &dir, &cam, &tf, &s);
        let p = psnr(&want, &got).unwrap();
        eprintln!("lossless without early termination, {n} ranks: {p:.1} dB against one process");
        assert!(p >= 50.0, "{n} ranks: {p:.1} dB");
    }
}

#[test]
fn options_survive_the_split() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = ct(tmp.path());
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera {
        eye: [0.3, -1.9, 0.9],
        ..Camera::default()
    };
    let cases = [
        RenderSettings {
            supersample: 2,
            background: [0.2, 0.3, 0.4],
            ..settings(Lod::Lossless)
        },
        RenderSettings {
            clip: Clip {
                crop: Some([[5.0, 0.0, 3.0], [60.0, 50.0, 63.0]]),
                planes: vec![[1.0, 0.5, 0.0, 0.1]],
            },
            ..settings(Lod::Lossless)
        },
        RenderSettings {
            mode: Mode::Iso(0.3),
            ..settings(Lod::Lossless)
        },
        // Gradients next to a box face read the neighbour's voxels, which every rank has.
        RenderSettings {
            shading: Some(Shading {
                ambient: 0.2,
                diffuse: 0.7,
                specular: 0.2,
                shininess: 20.0,
                gradient_opacity: false,
            }),
            ..settings(Lod::Lossless)
        },
    ];
    for s in &cases {
        let (want, _) = single(&dir, &cam, &tf, s);
        for n in [2, 3] {
            let (got, _) = parallel(n, &dir, &cam, &tf, s);
            let p = psnr(&want, &got).unwrap();
            let floor = if matches!(s.lod, Lod::Lossless) { 50.0 } else { 45.0 };
            assert!(p >= floor, "{s:?} on {n} ranks: {p:.1} dB");
        }
    }
}

/// The generator's voxels with an affine that turns the volume (a quarter turn about z, z
/// flipped, anisotropic), so `--world physical` draws it differently from the index world.
struct Turned(Generator);

impl VolumeSource for Turned {
    fn dims(&self) -> [u64; 3] {
        self.0.dims()
    }
    fn dtype(&self) -> DType {
        self.0.dtype()
    }
    fn affine(&self) -> Option<[[f64; 4]; 3]> {
        Some([[0.0, -1.2, 0.0, 4.0], [0.8, 0.0, 0.0, -2.0], [0.0, 0.0, -1.0, 9.0]])
    }
    fn input_bytes(&self) -> u64 {
        self.0.input_bytes()
    }
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        self.0.read_box(origin, size, out)
    }
}

/// With `--world physical` the ranks' boxes are ordered in the world the frame traces: a turned
/// volume seen from every side composites like one process (the index world's order put the
/// boxes back to front from some of these eyes).
#[test]
fn a_turned_volume_in_the_physical_world_composites_in_order() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("turned");
    let g = Generator::new(Kind::Ct, [80, 72, 64], DType::U16, 5).unwrap();
    let opts = ConvertOptions {
        brick: 16,
        threads: Some(2),
        ..Default::default()
    };
    convert(&Turned(g), &dir, &opts, &NoProgress).unwrap();
    let tf = TransferFunction::preset("gray").unwrap();
    let s = RenderSettings {
        world: World::Physical,
        termination: 0.0,
        ..settings(Lod::Lossless)
    };
    let mut worst = f64::INFINITY;
    for (az, el) in [(30.0, 20.0), (120.0, -35.0), (210.0, 60.0), (300.0, 5.0)] {
        let cam = Camera::orbit(az, el, 2.2, [0.0; 3], 35.0);
        let (want, _) = single(&dir, &cam, &tf, &s);
        let drawn = want.pixels.chunks(3).filter(|p| p.iter().any(|&c| c > 8)).count();
        assert!(
            drawn * 20 > want.pixels.len() / 3,
            "eye at {az}/{el}: only {drawn} pixels drawn"
        );
        for n in [2, 4] {
            let (got, _) = parallel(n, &dir, &cam, &tf, &s);
            let p = psnr(&want, &got).unwrap();
            eprintln!("physical world, eye at {az}/{el} degrees, {n} ranks: {p:.1} dB against one process ({drawn} pixels drawn)");
            worst = worst.min(p);
        }
    }
    assert!(worst >= 50.0, "worst {worst:.1} dB");
}

#[test]
fn a_rank_that_cannot_open_the_data_fails_the_frame_at_rank_0() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = ct(tmp.path());
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::default();
    let s = settings(Lod::Lossless);
    let group = LocalGroup::new(3, Duration::from_secs(20));
    let missing = tmp.path().join("missing");
    let results: Vec<_> = std::thread::scope(|sc| {
        let hs: Vec<_> = group
            .iter()
            .map(|t| {
                let path = if t.rank() == 2 {
                    missing.as_path()
                } else {
                    dir.as_path()
                };
                let (cam, tf, s) = (&cam, &tf, &s);
                sc.spawn(move || render(t, || TreeVolume::open(path).map_err(|e| e.to_string()), cam, tf, s))
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    match &results[0] {
        Err(MpiError::Remote { rank: 2, message }) => assert!(message.contains("missing"), "{message}"),
        other => panic!("rank 0: {other:?}"),
    }
    assert!(matches!(results[1], Err(MpiError::CalledOff)));
    assert!(matches!(results[2], Err(MpiError::Local(_))));
}

/// Shaded LOD: the parts' levels differ from one process's (opacity restarts per box), and
/// shading makes the level's difference visible; measured, see docs/mpi.md.
#[test]
fn shaded_lod_stays_near_lossless() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = ct(tmp.path());
    let tf = TransferFunction::preset("bone").unwrap();
    let shaded = |lod| RenderSettings {
        shading: Some(Shading {
            ambient: 0.2,
            diffuse: 0.7,
            specular: 0.2,
            shininess: 20.0,
            gradient_opacity: false,
        }),
        ..settings(lod)
    };
    let other = Camera {
        eye: [0.3, -1.9, 0.9],
        ..Camera::default()
    };
    for cam in [Camera::default(), other] {
        let (lossless, _) = single(&dir, &cam, &tf, &shaded(Lod::Lossless));
        let (want, _) = single(&dir, &cam, &tf, &shaded(Lod::Quality(1.0)));
        let one = psnr(&lossless, &want).unwrap();
        for n in 2..=4 {
            let (got, _) = parallel(n, &dir, &cam, &tf, &shaded(Lod::Quality(1.0)));
            let (vs_one, vs_lossless) = (psnr(&want, &got).unwrap(), psnr(&lossless, &got).unwrap());
            eprintln!(
                "shaded --quality 1, eye {:?}, {n} ranks: {vs_one:.1} dB against one process, {vs_lossless:.1} dB against lossless (one process {one:.1} dB)",
                cam.eye
            );
            assert!(
                vs_lossless >= one - 1.0,
                "{n} ranks: {vs_lossless:.1} dB against lossless, one process {one:.1} dB"
            );
        }
    }
}
