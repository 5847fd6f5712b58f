//! Issue 21 item 1: several channels composited in one pass (docs/rendering.md, "Several
//! channels"). A channel whose TF is zero changes nothing; equal and constant channels give the
//! closed forms of the model; skipping is per channel (a node empty in every visible channel is
//! not sampled), and a channel's bricks are read only where it is visible.

use std::path::Path;
use voxcast_format::{Layout, Voxel};
use voxcast_render::{
    render, render_channels, Camera, Image, Layer, Lod, Mode, Projection, RenderSettings, RendererKind,
    TransferFunction,
};
use voxcast_volume::convert::{convert_channels, ConvertOptions, NoProgress};
use voxcast_volume::{Access, MemorySource, TreeVolume, VolumeSource};

/// A multichannel dataset from one voxel vector per channel.
fn dataset<T: Voxel>(dir: &Path, name: &str, dims: [u64; 3], channels: &[Vec<T>]) -> Vec<TreeVolume> {
    let out = dir.join(name);
    let opts = ConvertOptions {
        brick: 16,
        layout: Layout::Morton,
        threads: Some(2),
        ..Default::default()
    };
    let sources: Vec<MemorySource> = channels.iter().map(|v| MemorySource::from_voxels(dims, v)).collect();
    let refs: Vec<&dyn VolumeSource> = sources.iter().map(|s| s as &dyn VolumeSource).collect();
    convert_channels(&refs, &out, &opts, &NoProgress).unwrap();
    TreeVolume::open_channels(&out, Access::Mmap).unwrap()
}

fn voxels<T>(dims: [u64; 3], f: impl Fn(f64, f64, f64) -> T) -> Vec<T> {
    (0..dims[2])
        .flat_map(|z| (0..dims[1]).flat_map(move |y| (0..dims[0]).map(move |x| (x, y, z))))
        .map(|(x, y, z)| f(x as f64, y as f64, z as f64))
        .collect()
}

fn tf(color: [f64; 3], sigma: &[(f64, f64)]) -> TransferFunction {
    TransferFunction::new(vec![(0.0, color), (1.0, color)], sigma.to_vec(), None).unwrap()
}

fn settings(w: u32, h: u32) -> RenderSettings {
    RenderSettings {
        width: w,
        height: h,
        threads: Some(2),
        renderer: RendererKind::Scalar,
        ..Default::default()
    }
}

fn layer<'a>(vol: &'a TreeVolume, tf: &'a TransferFunction) -> Layer<'a> {
    Layer::new(vol, tf)
}

/// Two smooth, different u16 channels with empty space around them.
fn two_channels(dir: &Path) -> Vec<TreeVolume> {
    let dims = [48u64, 40, 36];
    let a = voxels(dims, |x, y, z| {
        let r = ((x - 20.0).powi(2) + (y - 18.0).powi(2) + (z - 16.0).powi(2)).sqrt();
        if r < 14.0 {
            (30000.0 + 20000.0 * (x / 6.0).sin() * (y / 5.0).cos()) as u16
        } else {
            0
        }
    });
    let b = voxels(
        dims,
        |x, y, z| if x > 30.0 && z < 20.0 { (1000.0 * y) as u16 } else { 0 },
    );
    dataset(dir, "two.vxc", dims, &[a, b])
}

/// Rendering channel A with channel B's TF all zero is rendering A alone: bit for bit through
/// the several-channel path, in DVR and MIP, point-sampled and pre-integrated, lossless and
/// LOD; and the same bits as the single-channel scalar renderer (`render`), which runs the same
/// arithmetic (the SIMD kernels fuse multiply-adds, so they agree only to float rounding).
#[test]
fn a_channel_with_a_zero_tf_changes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let ch = two_channels(tmp.path());
    let gray = tf([0.9, 0.8, 0.7], &[(0.0, 0.0), (0.1, 0.0), (1.0, 30.0)]);
    let zero = tf([1.0, 0.0, 1.0], &[(0.0, 0.0), (1.0, 0.0)]);
    for mode in [Mode::Dvr, Mode::Mip] {
        for preintegration in [false, true] {
            for lod in [Lod::Lossless, Lod::Quality(1.0)] {
                let s = RenderSettings {
                    mode,
                    preintegration,
                    lod,
                    ..settings(48, 40)
                };
                let (alone, sa) = render_channels(&[layer(&ch[0], &gray)], &Camera::default(), &s).unwrap();
                let (both, sb) =
                    render_channels(&[layer(&ch[0], &gray), layer(&ch[1], &zero)], &Camera::default(), &s).unwrap();
                let what = format!("{mode:?} pre {preintegration} {lod:?}");
                assert_eq!(alone.pixels, both.pixels, "{what}");
                assert_eq!(sa.samples, sb.samples, "{what}");
                assert!(sa.samples > 0, "{what}");
                // Channel B's bricks are never read: its TF is zero everywhere.
                assert_eq!(sb.channels[1].bricks, 0, "{what}");
                assert_eq!(sb.channels[0].bytes, sa.bytes_touched, "{what}");
                let (single, _) = render(&ch[0], &Camera::default(), &gray, &s).unwrap();
                assert_eq!(
                    single.pixels, alone.pixels,
                    "{what}: the single-channel scalar renderer"
                );
            }
        }
    }
}

/// Orthographic rays along +x through a constant cube: each crosses world length 1 (the cube is
/// the unit box), so with constant TFs `sigma_c`, colours `c_c` and black background a pixel is
/// `(sum sigma_c c_c / sum sigma_c) (1 - exp(-sum sigma_c))` in DVR, and `min(1, sum (1 -
/// exp(-sigma_c)) c_c)` in MIP. Equal channels with equal TFs are one channel of twice the
/// extinction.
#[test]
fn constant_channels_follow_the_closed_form() {
    let tmp = tempfile::tempdir().unwrap();
    let dims = [17u64; 3];
    let v = vec![100u8; 17 * 17 * 17];
    let ch = dataset(tmp.path(), "cube.vxc", dims, &[v.clone(), v]);
    let camera = Camera {
        projection: Projection::Orthographic,
        fov_deg: 10.0,
        ..Camera::orbit(0.0, 0.0, 3.0, [0.0; 3], 10.0)
    };
    let (s1, s2) = (1.5f64, 0.7f64);
    let (c1, c2) = ([0.0, 1.0, 0.0], [1.0, 0.0, 1.0]);
    let t1 = tf(c1, &[(0.0, s1), (1.0, s1)]);
    let t2 = tf(c2, &[(0.0, s2), (1.0, s2)]);
    let center = |img: &Image| {
        let i = ((img.height / 2) * img.width + img.width / 2) as usize * 3;
        [img.pixels[i], img.pixels[i + 1], img.pixels[i + 2]]
    };
    let to8 = |x: f64| (x.clamp(0.0, 1.0) * 255.0).round() as i32;
    let close = |got: [u8; 3], want: [f64; 3], what: &str| {
        for k in 0..3 {
            assert!(
                (got[k] as i32 - to8(want[k])).abs() <= 1,
                "{what}: {got:?} vs {want:?} (channel {k})"
            );
        }
    };
    for preintegration in [false, true] {
        for homogeneous in [true, false] {
            let s = RenderSettings {
                preintegration,
                homogeneous,
                ..settings(9, 9)
            };
            let what = format!("pre {preintegration} homogeneous {homogeneous}");
            // Equal channels, equal TFs: one channel of twice the extinction.
            let (img, _) = render_channels(&[layer(&ch[0], &t1), layer(&ch[1], &t1)], &camera, &s).unwrap();
            let a = 1.0 - (-2.0 * s1).exp();
            close(center(&img), c1.map(|c| c * a), &format!("equal, {what}"));
            // Different TFs: extinctions add, colour by extinction.
            let (img, _) = render_channels(&[layer(&ch[0], &t1), layer(&ch[1], &t2)], &camera, &s).unwrap();
            let a = 1.0 - (-(s1 + s2)).exp();
            let want: [f64; 3] = std::array::from_fn(|k| (s1 * c1[k] + s2 * c2[k]) / (s1 + s2) * a);
            close(center(&img), want, &format!("mixed, {what}"));
        }
    }
    // MIP: each channel's TF at its maximum as a slab of length 1, colours added.
    let s = RenderSettings {
        mode: Mode::Mip,
        ..settings(9, 9)
    };
    let (img, _) = render_channels(&[layer(&ch[0], &t1), layer(&ch[1], &t2)], &camera, &s).unwrap();
    let (a1, a2) = (1.0 - (-s1).exp(), 1.0 - (-s2).exp());
    let want: [f64; 3] = std::array::from_fn(|k| (a1 * c1[k] + a2 * c2[k]).min(1.0));
    close(center(&img), want, "MIP");
}

/// Skipping per channel: channel A fills one corner, channel B the opposite one. Showing A
/// samples only A's corner; showing both samples both corners; hiding A (zero TF) makes B's
/// frame sample exactly as B alone, and no frame reads a brick of a channel where it is empty.
#[test]
fn a_node_empty_in_every_visible_channel_is_skipped() {
    let tmp = tempfile::tempdir().unwrap();
    let dims = [64u64; 3];
    let a = voxels(dims, |x, y, z| if x < 16.0 && y < 16.0 && z < 16.0 { 200u8 } else { 0 });
    let b = voxels(
        dims,
        |x, y, z| if x >= 48.0 && y >= 48.0 && z >= 48.0 { 200u8 } else { 0 },
    );
    let ch = dataset(tmp.path(), "corners.vxc", dims, &[a, b]);
    let ramp = tf([1.0; 3], &[(0.0, 0.0), (0.1, 0.0), (1.0, 20.0)]);
    let zero = tf([1.0; 3], &[(0.0, 0.0), (1.0, 0.0)]);
    // No early termination: a ray through both corners samples all of each.
    let s = RenderSettings {
        lod: Lod::Lossless,
        termination: 0.0,
        ..settings(64, 64)
    };
    let cam = Camera::default();
    let run = |layers: &[Layer<'_>]| render_channels(layers, &cam, &s).unwrap().1;
    let only_a = run(&[layer(&ch[0], &ramp)]);
    let only_b = run(&[layer(&ch[1], &ramp)]);
    let both = run(&[layer(&ch[0], &ramp), layer(&ch[1], &ramp)]);
    let b_of_both = run(&[layer(&ch[0], &zero), layer(&ch[1], &ramp)]);
    assert!(only_a.samples > 0 && only_b.samples > 0);
    assert!(both.nodes_skipped > 0);
    // The corners' bricks are disjoint, and in a brick of one corner the other channel is 0,
    // where its TF is zero: it is dropped there, so the pair samples what each alone samples.
    assert_eq!(both.samples, only_a.samples + only_b.samples);
    assert_eq!(b_of_both.samples, only_b.samples);
    // Bricks read: each channel's stored bricks lie in its own corner only.
    assert_eq!(both.channels[0].bytes, only_a.bytes_touched);
    assert_eq!(both.channels[1].bytes, only_b.bytes_touched);
    assert_eq!(b_of_both.channels[0].bricks, 0);
    // Without skipping every node is sampled in both channels.
    let all = render_channels(
        &[layer(&ch[0], &ramp), layer(&ch[1], &ramp)],
        &cam,
        &RenderSettings {
            skip_empty: false,
            homogeneous: false,
            ..s.clone()
        },
    )
    .unwrap()
    .1;
    assert!(all.samples > 4 * both.samples, "{} vs {}", all.samples, both.samples);
}
