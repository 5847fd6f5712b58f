//! Issue #9: MIP / MinIP / isosurface modes, gradient shading, clipping and cropping. Analytic
//! checks against brute force first, then every renderer and skipping on vs off.

use std::path::Path;
use voxcast_format::{Layout, Voxel};
use voxcast_render::{
    psnr, render, Camera, Clip, Image, Lod, Mode, Projection, RenderSettings, RendererKind, Shading, TransferFunction,
};
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::{MemorySource, TreeVolume};

const RENDERERS: [RendererKind; 3] = [RendererKind::Scalar, RendererKind::Simd, RendererKind::Packlet];

fn dataset<T: Voxel>(dir: &Path, name: &str, dims: [u64; 3], voxels: &[T], brick: u64) -> TreeVolume {
    let out = dir.join(name);
    let opts = ConvertOptions {
        brick,
        layout: Layout::Morton,
        threads: Some(2),
        ..Default::default()
    };
    convert(&MemorySource::from_voxels(dims, voxels), &out, &opts, &NoProgress).unwrap();
    TreeVolume::open(&out).unwrap()
}

fn voxels<T>(dims: [u64; 3], f: impl Fn(f64, f64, f64) -> T) -> Vec<T> {
    (0..dims[2])
        .flat_map(|z| (0..dims[1]).flat_map(move |y| (0..dims[0]).map(move |x| (x, y, z))))
        .map(|(x, y, z)| f(x as f64, y as f64, z as f64))
        .collect()
}

/// A smooth u16 field with a clear maximum and minimum along most rays.
fn smooth(dir: &Path, brick: u64) -> (TreeVolume, [u64; 3]) {
    let dims = [40u64, 36, 30];
    let v = voxels(dims, |x, y, z| {
        (1200.0 + 700.0 * (x / 5.0).sin() * (y / 7.0).cos() + 15.0 * z).round() as u16
    });
    (dataset(dir, &format!("smooth-{brick}"), dims, &v, brick), dims)
}

/// Gray ramp over `[0, 3000]`, extinction 4 * key.
fn ramp() -> TransferFunction {
    TransferFunction::new(
        vec![(0.0, [0.0; 3]), (1.0, [1.0; 3])],
        vec![(0.0, 0.0), (1.0, 4.0)],
        None,
    )
    .unwrap()
}
const RAMP_RANGE: [f64; 2] = [0.0, 3000.0];

fn settings(w: u32, h: u32) -> RenderSettings {
    RenderSettings {
        width: w,
        height: h,
        threads: Some(2),
        ..Default::default()
    }
}

fn ortho(az: f64, el: f64) -> Camera {
    let mut c = Camera::orbit(az, el, 2.0, [0.0; 3], 35.0);
    c.projection = Projection::Orthographic;
    c
}

/// The renderer's index-space ray of pixel (x, y) and its volume interval, computed the way
/// DESIGN.md section 2 defines them (world = (index * spacing - E/2) / max(E), spacing 1).
fn index_ray(cam: &Camera, dims: [u64; 3], x: u32, y: u32, w: u32, h: u32) -> ([f32; 3], [f32; 3], f32, f32) {
    let r = cam.ray(x, y, w, h);
    let e: [f64; 3] = dims.map(|d| (d - 1) as f64);
    let m = e.iter().cloned().fold(0.0, f64::max);
    let o: [f32; 3] = std::array::from_fn(|a| (r.origin[a] * m + e[a] / 2.0) as f32);
    let d: [f32; 3] = std::array::from_fn(|a| (r.dir[a] * m) as f32);
    let (mut t0, mut t1) = (0f32, f32::INFINITY);
    for a in 0..3 {
        let da = if d[a].abs() < 1e-20 {
            1e-20f32.copysign(d[a])
        } else {
            d[a]
        };
        let (p, q) = ((0.0 - o[a]) / da, (e[a] as f32 - o[a]) / da);
        t0 = t0.max(p.min(q));
        t1 = t1.min(p.max(q));
    }
    (o, d, t0, t1)
}

/// Brute force: every level-0 sample on the ray's grid `t0 + k*dt` (step 0.5 voxel) that `keep`
/// accepts, folded by `pick`.
fn extreme_along(
    vol: &TreeVolume,
    cam: &Camera,
    dims: [u64; 3],
    (x, y, w, h): (u32, u32, u32, u32),
    keep: &dyn Fn([f32; 3]) -> bool,
    pick: fn(f32, f32) -> f32,
) -> Option<f32> {
    let (o, d, t0, t1) = index_ray(cam, dims, x, y, w, h);
    let m = dims.iter().map(|&v| (v - 1) as f32).fold(0.0, f32::max);
    let dt = 0.5 / m;
    let mut best = None;
    let mut k = 0.0;
    loop {
        let t = t0 + k * dt;
        if t >= t1 {
            break;
        }
        let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
        if keep(p) {
            let v = vol.sample::<u16>(0, p);
            best = Some(best.map_or(v, |b| pick(b, v)));
        }
        k += 1.0;
    }
    best
}

/// The pixel MIP / MinIP draws for extreme value `v` under [`ramp`] on a black background: the
/// TF at `v` as a slab of world length 1.
fn ramp_pixel(v: Option<f32>) -> u8 {
    let Some(v) = v else { return 0 };
    let k = ((v as f64 - RAMP_RANGE[0]) / (RAMP_RANGE[1] - RAMP_RANGE[0])).clamp(0.0, 1.0);
    let a = 1.0 - (-4.0 * k).exp();
    (a * k * 255.0).round() as u8
}

fn assert_close(img: &Image, expect: &dyn Fn(u32, u32) -> u8, tol: u8, what: &str) {
    let mut worst = (0u8, 0, 0);
    for y in 0..img.height {
        for x in 0..img.width {
            let want = expect(x, y);
            for c in img.get(x, y) {
                let diff = c.abs_diff(want);
                if diff > worst.0 {
                    worst = (diff, x, y);
                }
            }
        }
    }
    assert!(
        worst.0 <= tol,
        "{what}: pixel ({}, {}) is off by {}",
        worst.1,
        worst.2,
        worst.0
    );
}

#[test]
fn mip_and_minip_equal_the_brute_force_extreme_along_each_ray() {
    let dir = tempfile::tempdir().unwrap();
    let (vol, dims) = smooth(dir.path(), 16);
    let tf = ramp();
    let cam = Camera::orbit(35.0, 25.0, 2.0, [0.0; 3], 35.0);
    let (w, h) = (40, 32);
    for (mode, pick) in [(Mode::Mip, f32::max as fn(f32, f32) -> f32), (Mode::MinIp, f32::min)] {
        let expect: Vec<u8> = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .map(|(x, y)| ramp_pixel(extreme_along(&vol, &cam, dims, (x, y, w, h), &|_| true, pick)))
            .collect();
        assert!(
            expect.iter().filter(|&&p| p > 5).count() > expect.len() / 4,
            "{mode:?}: picture too dark"
        );
        let mut reference = None;
        for renderer in RENDERERS {
            for skip_empty in [true, false] {
                let s = RenderSettings {
                    mode,
                    renderer,
                    skip_empty,
                    range: Some(RAMP_RANGE),
                    ..settings(w, h)
                };
                let (img, stats) = render(&vol, &cam, &tf, &s).unwrap();
                let what = format!("{mode:?} {renderer:?} skip={skip_empty}");
                assert_close(&img, &|x, y| expect[(y * w + x) as usize], 2, &what);
                assert_eq!(stats.max_level, 0, "{what}");
                if skip_empty {
                    assert!(stats.nodes_skipped > 0, "{what}: no node skipped");
                } else {
                    assert_eq!(stats.nodes_skipped, 0, "{what}");
                }
                // Every renderer and both skipping settings give the very same picture.
                match &reference {
                    None => reference = Some(img),
                    Some(r) => assert_eq!(r.pixels, img.pixels, "{what}"),
                }
            }
        }
    }
}

#[test]
fn mip_at_a_coarse_level_samples_that_level() {
    let dir = tempfile::tempdir().unwrap();
    let (vol, _) = smooth(dir.path(), 16);
    let s = RenderSettings {
        mode: Mode::Mip,
        lod: Lod::Level(1),
        range: Some(RAMP_RANGE),
        ..settings(24, 24)
    };
    let (_, stats) = render(&vol, &Camera::default(), &ramp(), &s).unwrap();
    assert!(stats.samples > 0);
    assert_eq!(stats.max_level, 1);
    assert_eq!(stats.levels.iter().find(|l| l.level == 0).map_or(0, |l| l.samples), 0);
}

/// A sphere of radius `r` voxels as a distance field (f32), centred in a cube of edge `n`.
fn sphere(dir: &Path, n: u64, brick: u64) -> TreeVolume {
    let c = (n - 1) as f64 / 2.0;
    let v = voxels([n; 3], |x, y, z| {
        (((x - c).powi(2) + (y - c).powi(2) + (z - c).powi(2)).sqrt()) as f32
    });
    dataset(dir, &format!("sphere-{brick}"), [n; 3], &v, brick)
}

/// Lambert only, white.
fn lambert() -> Shading {
    Shading {
        ambient: 0.0,
        diffuse: 1.0,
        specular: 0.0,
        ..Shading::default()
    }
}

#[test]
fn sphere_isosurface_normal_is_the_radial_direction() {
    let dir = tempfile::tempdir().unwrap();
    let n = 48u64;
    let vol = sphere(dir.path(), n, 16);
    let white = TransferFunction::new(vec![(0.0, [1.0; 3])], vec![(0.0, 1.0)], None).unwrap();
    let radius_vox = 15.0;
    let radius = radius_vox / (n - 1) as f64;
    let (w, h) = (48, 48);
    for cam in [ortho(0.0, 0.0), ortho(37.0, 21.0)] {
        let frame = cam.frame();
        // Analytic: with a headlight and Lambert shading the pixel is |cos| between the view
        // direction and the sphere's radial normal at the first hit.
        let analytic = |x: u32, y: u32| -> Option<f64> {
            let r = cam.ray_with(&frame, x, y, w, h);
            let b: f64 = (0..3).map(|a| r.origin[a] * r.dir[a]).sum();
            let c: f64 = (0..3).map(|a| r.origin[a] * r.origin[a]).sum::<f64>() - radius * radius;
            let disc = b * b - c;
            (disc > 0.0).then(|| {
                let t = -b - disc.sqrt();
                let p: [f64; 3] = std::array::from_fn(|a| r.origin[a] + t * r.dir[a]);
                ((0..3).map(|a| p[a] * r.dir[a]).sum::<f64>() / radius).abs()
            })
        };
        let mut reference: Option<Image> = None;
        for renderer in RENDERERS {
            for skip_empty in [true, false] {
                let s = RenderSettings {
                    mode: Mode::Iso(radius_vox as f32),
                    shading: Some(lambert()),
                    renderer,
                    skip_empty,
                    ..settings(w, h)
                };
                let (img, stats) = render(&vol, &cam, &white, &s).unwrap();
                let what = format!("{renderer:?} skip={skip_empty}");
                let (mut checked, mut worst) = (0, 0.0f64);
                for y in 0..h {
                    for x in 0..w {
                        let got = img.get(x, y)[0] as f64 / 255.0;
                        match analytic(x, y) {
                            // Away from the silhouette (where the normal turns fast) the shade
                            // must be the radial cosine.
                            Some(cos) if cos > 0.3 => {
                                checked += 1;
                                worst = worst.max((got - cos).abs());
                            }
                            None => assert_eq!(img.get(x, y), [0, 0, 0], "{what}: ({x}, {y}) misses the sphere"),
                            _ => {}
                        }
                    }
                }
                assert!(checked > 300, "{what}: only {checked} pixels on the sphere");
                assert!(worst < 0.02, "{what}: shade off by {worst:.4} from the radial normal");
                if skip_empty {
                    assert!(stats.nodes_skipped > 0, "{what}");
                }
                match &reference {
                    None => reference = Some(img),
                    Some(r) => assert_eq!(r.pixels, img.pixels, "{what}"),
                }
            }
        }
    }
}

#[test]
fn clip_plane_removes_exactly_the_half_space() {
    let dir = tempfile::tempdir().unwrap();
    let (vol, dims) = smooth(dir.path(), 16);
    let tf = TransferFunction::preset("bone").unwrap();
    // Looking down -x: image right is +y. Keep y >= 0 (world; the plane through the centre).
    let cam = ortho(0.0, 0.0);
    let (w, h) = (32, 32);
    let keep_y = Clip {
        planes: vec![[0.0, 1.0, 0.0, 0.0]],
        ..Clip::default()
    };
    for renderer in RENDERERS {
        for preintegration in [true, false] {
            let base = RenderSettings {
                renderer,
                preintegration,
                range: Some(RAMP_RANGE),
                lod: Lod::Lossless,
                background: [0.2, 0.4, 0.6],
                ..settings(w, h)
            };
            let (full, _) = render(&vol, &cam, &tf, &base).unwrap();
            let clipped = RenderSettings {
                clip: keep_y.clone(),
                ..base.clone()
            };
            let (img, _) = render(&vol, &cam, &tf, &clipped).unwrap();
            let what = format!("{renderer:?} preint={preintegration}");
            let bg = [51, 102, 153];
            let mut lit = 0;
            for y in 0..h {
                for x in 0..w {
                    if x < w / 2 {
                        // The ray lies wholly in the removed half-space: background.
                        assert_eq!(img.get(x, y), bg, "{what}: ({x}, {y})");
                    } else {
                        // Wholly in the kept half: untouched.
                        assert_eq!(img.get(x, y), full.get(x, y), "{what}: ({x}, {y})");
                        lit += (full.get(x, y) != bg) as usize;
                    }
                }
            }
            assert!(lit > 100, "{what}: only {lit} lit pixels");
            // Nothing of the removed half is sampled: with no skipping and no early termination,
            // the mirror-symmetric rays take half the samples.
            let exhaustive = |clip: Clip| RenderSettings {
                clip,
                skip_empty: false,
                homogeneous: false,
                termination: 0.0,
                ..base.clone()
            };
            let (_, half) = render(&vol, &cam, &tf, &exhaustive(keep_y.clone())).unwrap();
            let (_, all) = render(&vol, &cam, &tf, &exhaustive(Clip::default())).unwrap();
            let ratio = half.samples as f64 / all.samples as f64;
            assert!(
                (ratio - 0.5).abs() < 0.01,
                "{what}: {} of {} samples",
                half.samples,
                all.samples
            );
        }
    }
    // A plane across the rays (keep x <= 0, the far half) for MIP, against brute force.
    let keep_far = Clip {
        planes: vec![[-1.0, 0.0, 0.0, 0.0]],
        ..Clip::default()
    };
    let cam = Camera::orbit(20.0, 15.0, 2.0, [0.0; 3], 35.0);
    let cx = (dims[0] - 1) as f32 / 2.0;
    let s = RenderSettings {
        mode: Mode::Mip,
        clip: keep_far,
        range: Some(RAMP_RANGE),
        ..settings(w, h)
    };
    let (img, _) = render(&vol, &cam, &ramp(), &s).unwrap();
    // Samples right at the plane may fall either side; the smooth field keeps that within 2.
    let expect = |x, y| ramp_pixel(extreme_along(&vol, &cam, dims, (x, y, w, h), &|p| p[0] <= cx, f32::max));
    assert_close(&img, &expect, 2, "MIP clipped");
}

#[test]
fn crop_box_equals_rendering_a_cropped_copy() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [48u64, 32, 32];
    let f = |x: f64, y: f64, z: f64| (1000.0 + 600.0 * (x / 6.0).sin() * (y / 5.0).cos() + 20.0 * z) as u16;
    let vol = dataset(dir.path(), "full", dims, &voxels(dims, f), 16);
    // A crop symmetric about the centre that keeps the longest axis (x) whole keeps the world
    // mapping; looking down -x, both volumes are entered at the same face, so the sample grids
    // coincide too.
    let (lo, hi) = ([0u64, 8, 2], [47u64, 23, 29]);
    let cdims: [u64; 3] = std::array::from_fn(|a| hi[a] - lo[a] + 1);
    let cropped = dataset(
        dir.path(),
        "cropped",
        cdims,
        &voxels(cdims, |x, y, z| f(x + lo[0] as f64, y + lo[1] as f64, z + lo[2] as f64)),
        16,
    );
    let tf = ramp();
    let cam = ortho(0.0, 0.0);
    for renderer in RENDERERS {
        let base = RenderSettings {
            renderer,
            lod: Lod::Lossless,
            range: Some(RAMP_RANGE),
            ..settings(40, 40)
        };
        let (want, _) = render(&cropped, &cam, &tf, &base).unwrap();
        let s = RenderSettings {
            clip: Clip {
                crop: Some([lo.map(|v| v as f64), hi.map(|v| v as f64)]),
                ..Clip::default()
            },
            ..base.clone()
        };
        let (got, _) = render(&vol, &cam, &tf, &s).unwrap();
        let lit = want.pixels.iter().filter(|&&p| p > 20).count();
        assert!(lit > want.pixels.len() / 20, "only {lit} lit channels");
        let p = psnr(&got, &want).unwrap();
        assert!(p >= 45.0, "{renderer:?}: {p:.1} dB against the cropped copy");
    }
}

#[test]
fn shaded_dvr_agrees_across_renderers_and_brick_sizes() {
    let dir = tempfile::tempdir().unwrap();
    let (v16, _) = smooth(dir.path(), 16);
    let (v32, _) = smooth(dir.path(), 32);
    let tf = TransferFunction::preset("bone").unwrap();
    let cam = Camera::orbit(50.0, 30.0, 2.0, [0.0; 3], 35.0);
    for gradient_opacity in [false, true] {
        for preintegration in [true, false] {
            let base = RenderSettings {
                shading: Some(Shading {
                    gradient_opacity,
                    ..Shading::default()
                }),
                preintegration,
                lod: Lod::Lossless,
                range: Some(RAMP_RANGE),
                ..settings(40, 32)
            };
            let what = format!("gradient_opacity={gradient_opacity} preint={preintegration}");
            let (reference, _) = render(&v16, &cam, &tf, &base).unwrap();
            let (unshaded, _) = render(
                &v16,
                &cam,
                &tf,
                &RenderSettings {
                    shading: None,
                    ..base.clone()
                },
            )
            .unwrap();
            let lit = reference.pixels.iter().filter(|&&p| p > 20).count();
            assert!(lit > reference.pixels.len() / 10, "{what}: only {lit} lit channels");
            assert!(
                psnr(&reference, &unshaded).unwrap() < 40.0,
                "{what}: shading changed nothing"
            );
            for renderer in RENDERERS {
                let s = RenderSettings {
                    renderer,
                    ..base.clone()
                };
                let (img, _) = render(&v16, &cam, &tf, &s).unwrap();
                if renderer == RendererKind::Scalar {
                    // Issue 19: the vector renderers shade in the vector kernel, which fuses
                    // multiply-adds; the scalar loop agrees to float rounding, as unshaded.
                    let p = psnr(&img, &reference).unwrap();
                    assert!(p >= 50.0, "{what} {renderer:?}: {p:.1} dB from the SIMD picture");
                } else {
                    assert_eq!(img.pixels, reference.pixels, "{what} {renderer:?}");
                }
            }
            // Gradients cross brick faces through the level sampler: other bricks, same picture.
            let (img, _) = render(&v32, &cam, &tf, &base).unwrap();
            let p = psnr(&img, &reference).unwrap();
            assert!(p >= 45.0, "{what}: {p:.1} dB between 16^3 and 32^3 bricks");
        }
    }
}

#[test]
fn gradient_opacity_makes_a_constant_volume_transparent() {
    let dir = tempfile::tempdir().unwrap();
    let vol = dataset(dir.path(), "c", [24, 24, 24], &vec![1000u16; 24 * 24 * 24], 16);
    let tf = TransferFunction::new(vec![(0.0, [1.0; 3])], vec![(0.0, 5.0)], None).unwrap();
    let shading = Shading {
        gradient_opacity: true,
        ..Shading::default()
    };
    let s = RenderSettings {
        shading: Some(shading),
        background: [0.0, 0.0, 1.0],
        ..settings(16, 16)
    };
    let (img, _) = render(&vol, &Camera::default(), &tf, &s).unwrap();
    assert!(img.pixels.chunks(3).all(|p| p == [0, 0, 255]));
    // Without the modulation the same volume is opaque white where the rays cross it.
    let (img, _) = render(&vol, &Camera::default(), &tf, &RenderSettings { shading: None, ..s }).unwrap();
    assert!(img.get(8, 8).iter().all(|&c| c >= 250), "{:?}", img.get(8, 8));
}

#[test]
fn bad_mode_shading_and_clip_values_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let (vol, _) = smooth(dir.path(), 16);
    let tf = ramp();
    let bad = [
        RenderSettings {
            mode: Mode::Iso(f32::NAN),
            ..settings(8, 8)
        },
        RenderSettings {
            clip: Clip {
                crop: Some([[5.0, 0.0, 0.0], [5.0, 10.0, 10.0]]),
                ..Clip::default()
            },
            ..settings(8, 8)
        },
        RenderSettings {
            clip: Clip {
                planes: vec![[1.0, 0.0, 0.0, 0.0]; 7],
                ..Clip::default()
            },
            ..settings(8, 8)
        },
        RenderSettings {
            clip: Clip {
                planes: vec![[0.0, 0.0, 0.0, 1.0]],
                ..Clip::default()
            },
            ..settings(8, 8)
        },
        RenderSettings {
            shading: Some(Shading {
                shininess: 0.0,
                ..Shading::default()
            }),
            ..settings(8, 8)
        },
    ];
    for s in bad {
        let e = render(&vol, &Camera::default(), &tf, &s).unwrap_err();
        assert!(matches!(e, voxcast_render::RenderError::Invalid(_)), "{e}");
    }
}
