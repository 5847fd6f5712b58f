//! The per-frame brick budget: never exceeded, exact when large enough, monotone in quality, and
//! reported truthfully (the report's counts against an independent count of the bricks read).

use std::path::Path;
use voxcast_format::{DType, Layout};
use voxcast_render::{
    psnr, render, Budget, Camera, Image, Lod, RenderSettings, RenderStats, RendererKind, TransferFunction,
};
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::generate::{Generator, Kind};
use voxcast_volume::{Access, TreeVolume};

/// A CT-like volume in 16^3 bricks: a few hundred bricks over four levels.
fn ct(dir: &Path) -> std::path::PathBuf {
    let out = dir.join("ct");
    let g = Generator::new(Kind::Ct, [96, 96, 96], DType::U16, 5).unwrap();
    let opts = ConvertOptions {
        brick: 16,
        layout: Layout::Morton,
        threads: Some(2),
        ..Default::default()
    };
    convert(&g, &out, &opts, &NoProgress).unwrap();
    out
}

fn settings(lod: Lod, budget: Budget, renderer: RendererKind, threads: usize) -> RenderSettings {
    RenderSettings {
        width: 64,
        height: 64,
        lod,
        budget,
        renderer,
        threads: Some(threads),
        // Plain reads count the bricks read independently of the renderer; prefetch is off so
        // nothing is read that the rays did not ask for.
        prefetch: false,
        ..Default::default()
    }
}

fn frame(path: &Path, s: &RenderSettings) -> (Image, RenderStats, u64) {
    // A fresh plain-read volume per frame: its loaded bytes are exactly the bricks read.
    let vol = TreeVolume::open_with(path, Access::Read).unwrap();
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::orbit(30.0, 20.0, 2.2, [0.0; 3], 35.0);
    let (img, stats) = render(&vol, &cam, &tf, s).unwrap();
    (img, stats, vol.resident_bytes())
}

fn brick_bytes(path: &Path) -> u64 {
    TreeVolume::open(path).unwrap().header().brick_bytes()
}

#[test]
fn a_budget_is_never_exceeded_and_the_report_counts_what_was_read() {
    let dir = tempfile::tempdir().unwrap();
    let path = ct(dir.path());
    let brick = brick_bytes(&path);
    let (_, full, _) = frame(
        &path,
        &settings(Lod::Lossless, Budget::Unlimited, RendererKind::Simd, 2),
    );
    assert!(
        full.bricks_touched > 40,
        "the scene must need many bricks: {}",
        full.bricks_touched
    );
    for lod in [Lod::Lossless, Lod::Quality(1.0)] {
        for renderer in [RendererKind::Scalar, RendererKind::Simd, RendererKind::Packlet] {
            // Issue 15: budgets at and above the lossless frame's need bind an LOD frame that
            // would read more (coarse bricks on top of fine ones) just as well.
            for frac in [0.0, 0.05, 0.2, 0.5, 0.9, 1.0, 1.05, 1.15] {
                let budget = (full.bytes_touched as f64 * frac) as u64;
                let (_, s, read) = frame(&path, &settings(lod, Budget::Bytes(budget), renderer, 2));
                assert!(
                    s.budget_limited || s.bytes_touched <= budget,
                    "{lod:?} {renderer:?} {frac}"
                );
                assert!(
                    read <= budget.max(brick),
                    "{lod:?} {renderer:?} budget {budget}: read {read} bytes (brick {brick})"
                );
                assert_eq!(
                    read,
                    s.bytes_touched + s.plan_bytes,
                    "the report must count exactly the bricks read (the rays' and the plan's)"
                );
                // Edge bricks store (and cost) only their valid voxels.
                assert!(s.bytes_touched <= s.bricks_touched * brick);
                assert!(s.budget_spent_bytes <= budget.max(brick));
            }
        }
    }
}

#[test]
fn a_large_enough_budget_gives_the_unbudgeted_image() {
    let dir = tempfile::tempdir().unwrap();
    let path = ct(dir.path());
    for lod in [Lod::Lossless, Lod::Quality(1.0), Lod::Quality(0.25)] {
        let (free, fs, _) = frame(&path, &settings(lod, Budget::Unlimited, RendererKind::Simd, 2));
        assert_eq!(fs.budget_bytes, None);
        // The frame can never need more than every stored brick.
        let all = std::fs::metadata(path.join("data.vxd")).unwrap().len();
        for budget in [Budget::Bytes(all), Budget::Auto] {
            let (img, s, _) = frame(&path, &settings(lod, budget, RendererKind::Simd, 2));
            assert!(!s.budget_limited, "{lod:?} {budget:?}");
            assert_eq!(img.pixels, free.pixels, "{lod:?} {budget:?}");
        }
    }
}

#[test]
fn a_smaller_budget_never_raises_psnr() {
    let dir = tempfile::tempdir().unwrap();
    let path = ct(dir.path());
    for lod in [Lod::Lossless, Lod::Quality(2.0)] {
        let (reference, full, _) = frame(&path, &settings(lod, Budget::Unlimited, RendererKind::Simd, 1));
        let mut last = f64::INFINITY;
        // From generous to starved; one thread so on-demand refinement is deterministic.
        for frac in [1.0, 0.7, 0.5, 0.3, 0.15, 0.05, 0.0] {
            let budget = (full.bytes_touched as f64 * frac) as u64;
            let (img, s, _) = frame(&path, &settings(lod, Budget::Bytes(budget), RendererKind::Simd, 1));
            let p = psnr(&reference, &img).unwrap_or(f64::INFINITY);
            assert!(
                p <= last,
                "{lod:?}: budget {frac} of the need gave {p:.2} dB, more than {last:.2} dB"
            );
            last = p;
            // Coarser data than lossless always comes with an error estimate.
            if p.is_finite() {
                assert!(
                    s.estimated_psnr_db.is_some(),
                    "{lod:?} {frac}: no estimate at {p:.1} dB"
                );
            }
            if frac < 1.0 {
                assert!(s.budget_limited && s.refinements_refused > 0, "{lod:?} {frac}");
            }
        }
        // Starved, the frame still shows the volume from the top brick, not the background.
        assert!(last > 10.0, "{lod:?}: {last:.1} dB with no budget at all");
    }
}

#[test]
fn the_fidelity_report_is_exact_for_lossless_and_estimates_lod() {
    let dir = tempfile::tempdir().unwrap();
    let path = ct(dir.path());
    let (_, s, _) = frame(
        &path,
        &settings(Lod::Lossless, Budget::Unlimited, RendererKind::Simd, 2),
    );
    assert_eq!(s.estimated_psnr_db, None);
    assert!(s.opacity_by_level[0] > 0.0 && s.opacity_by_level[1..].iter().all(|o| *o == 0.0));
    let (_, s, _) = frame(
        &path,
        &settings(Lod::Level(1), Budget::Unlimited, RendererKind::Simd, 2),
    );
    assert!(s.estimated_psnr_db.is_some());
    assert!(s.opacity_by_level[1] > 0.0 && s.opacity_by_level[0] == 0.0);
    let total: f64 = s.opacity_by_level.iter().sum();
    assert!(total <= 1.0 + 1e-6, "mean opacity per ray cannot exceed 1: {total}");
}

#[test]
fn planning_the_prefetch_by_level_does_not_change_the_picture() {
    let dir = tempfile::tempdir().unwrap();
    let path = ct(dir.path());
    for lod in [Lod::Quality(1.0), Lod::Quality(0.25)] {
        let off = settings(lod, Budget::Unlimited, RendererKind::Simd, 2);
        let on = RenderSettings {
            prefetch: true,
            ..off.clone()
        };
        // Plain reads start with nothing resident, so the frame plans its prefetch.
        let (a, _, _) = frame(&path, &off);
        let (b, s, _) = frame(&path, &on);
        assert!(
            s.prefetched_bricks > 0 && !s.budget_limited && s.plan_s > 0.0,
            "{lod:?}"
        );
        assert_eq!(a.pixels, b.pixels, "{lod:?}");
    }
}

/// Issue 23 item 9 / issue 15: the counts are what the frame's rays read, the same whether the
/// plan's probes found the data cold (several rounds) or resident (one round).
#[test]
fn identical_frames_report_identical_counts_cold_and_warm() {
    let dir = tempfile::tempdir().unwrap();
    let path = ct(dir.path());
    let vol = TreeVolume::open_with(&path, Access::Read).unwrap();
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::default();
    let s = RenderSettings {
        prefetch: true,
        ..settings(Lod::Quality(1.0), Budget::Unlimited, RendererKind::Simd, 1)
    };
    let (a_img, a) = render(&vol, &cam, &tf, &s).unwrap();
    let (b_img, b) = render(&vol, &cam, &tf, &s).unwrap();
    assert_eq!(a_img.pixels, b_img.pixels);
    assert_eq!(
        (a.samples, a.bricks_touched, a.bytes_touched, &a.levels),
        (b.samples, b.bricks_touched, b.bytes_touched, &b.levels)
    );
}

/// Issue 15: an LOD frame from a new view, after a frame that read the coarse bricks, asks for the
/// finer bricks the new view needs that are not in memory. Its plan stops at its first round,
/// whose coarse bricks are all resident; the rays used to fault the rest in page by page (a cold
/// 10-frame orbit took 2x the lossless orbit's time) and now ask for each such brick whole when
/// they first meet it. Everything asked for is read by the frame; the same frame again asks for
/// nothing.
#[test]
fn a_new_view_prefetches_the_bricks_the_last_frame_did_not_read() {
    let dir = tempfile::tempdir().unwrap();
    let path = ct(dir.path());
    let vol = TreeVolume::open_with(&path, Access::Read).unwrap();
    let tf = TransferFunction::preset("bone").unwrap();
    let s = RenderSettings {
        prefetch: true,
        ..settings(Lod::Quality(1.0), Budget::Unlimited, RendererKind::Simd, 2)
    };
    let view = |az: f64| Camera::orbit(az, 20.0, 2.2, [0.0; 3], 35.0);
    let (_, first) = render(&vol, &view(30.0), &tf, &s).unwrap();
    assert!(first.prefetched_bricks > 0, "{first:?}");
    let before = vol.resident_bytes();
    let (_, turned) = render(&vol, &view(210.0), &tf, &s).unwrap();
    let read = vol.resident_bytes() - before;
    assert!(read > 0, "the other side needs bricks the first view did not read");
    assert!(
        turned.prefetched_bricks > 0 && turned.prefetched_bytes <= read,
        "the plan asked for {} bytes; the frame read {read} new ones",
        turned.prefetched_bytes
    );
    let (_, again) = render(&vol, &view(210.0), &tf, &s).unwrap();
    assert_eq!(again.prefetched_bricks, 0, "{again:?}");
}
