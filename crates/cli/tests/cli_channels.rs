//! Issue 21 item 1 end to end: a NIfTI vector image (dim 5) converts with every component as a
//! channel; `info` shows each channel's range, `verify` checks them, `render --channels`
//! composites them, and one channel of it renders bit for bit as the same channel converted
//! alone with `--channel`.

mod common;

use common::{ok, voxcast};
use std::path::Path;

/// A NIfTI-1 file of u8 voxels `dims` with `comps` vector components (dim 5, intent vector);
/// `voxels` holds component 0's volume, then component 1's, ...
fn nifti_vector(path: &Path, dims: [u16; 3], comps: u16, voxels: &[u8]) {
    let mut b = vec![0u8; 352];
    b[0..4].copy_from_slice(&348i32.to_le_bytes());
    let dim = [
        5i16,
        dims[0] as i16,
        dims[1] as i16,
        dims[2] as i16,
        1,
        comps as i16,
        1,
        1,
    ];
    for (i, d) in dim.iter().enumerate() {
        b[40 + 2 * i..42 + 2 * i].copy_from_slice(&d.to_le_bytes());
    }
    b[68..70].copy_from_slice(&1007i16.to_le_bytes());
    b[70..72].copy_from_slice(&2i16.to_le_bytes());
    b[72..74].copy_from_slice(&8i16.to_le_bytes());
    for k in 0..8 {
        b[76 + 4 * k..80 + 4 * k].copy_from_slice(&1f32.to_le_bytes());
    }
    b[108..112].copy_from_slice(&352f32.to_le_bytes());
    b[344..348].copy_from_slice(b"n+1\0");
    b.extend_from_slice(voxels);
    std::fs::write(path, b).unwrap();
}

#[test]
fn vector_components_become_channels_and_render_together() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let dims = [24u16, 22, 20];
    let n = dims.iter().map(|&v| v as usize).product::<usize>();
    // Component 0: a ball; component 1: a slab on the other side; component 2: a ramp.
    let mut v = Vec::with_capacity(3 * n);
    for c in 0..3 {
        for z in 0..dims[2] as i32 {
            for y in 0..dims[1] as i32 {
                for x in 0..dims[0] as i32 {
                    v.push(match c {
                        0 => ((x - 8).pow(2) + (y - 10).pow(2) + (z - 10).pow(2) < 36) as u8 * 220,
                        1 => (x > 16) as u8 * 180,
                        _ => (x * 10) as u8,
                    });
                }
            }
        }
    }
    nifti_vector(&d.join("vec.nii"), dims, 3, &v);
    let out = ok(&["convert", "vec.nii", "--brick", "16", "-o", "all"], d);
    assert!(out.contains("3 channels"), "{out}");
    let info = ok(&["info", "all"], d);
    assert!(info.contains("channels   3"), "{info}");
    assert!(info.contains("channel 0   values 0 .. 220"), "{info}");
    assert!(info.contains("channel 1   values 0 .. 180"), "{info}");
    let json: serde_json::Value = serde_json::from_str(&ok(&["info", "all", "--json"], d)).unwrap();
    assert_eq!(json["channels"], 3);
    assert_eq!(json["channel_info"][2]["value_range"][1], 230.0);
    assert!(ok(&["verify", "all"], d).contains("ok"));

    // One channel of the multichannel dataset is that channel converted alone.
    ok(
        &["convert", "vec.nii", "--channel", "1", "--brick", "16", "-o", "one"],
        d,
    );
    let r = ["--size", "40x32", "--tf", "gray"];
    ok(
        &[&["render", "all", "--channels", "1", "-o", "a.png"][..], &r[..]].concat(),
        d,
    );
    ok(&[&["render", "one", "-o", "b.png"][..], &r[..]].concat(), d);
    assert_eq!(
        std::fs::read(d.join("a.png")).unwrap(),
        std::fs::read(d.join("b.png")).unwrap()
    );

    // Two channels in one pass, default colours and given TFs; the stats name both channels.
    let s = ok(
        &[
            "render",
            "all",
            "--channels",
            "0,1",
            "-o",
            "c.png",
            "--size",
            "40x32",
            "--stats-json",
        ],
        d,
    );
    let stats: serde_json::Value = serde_json::from_str(&s).unwrap();
    assert_eq!(stats["channels"].as_array().unwrap().len(), 2);
    assert!(stats["channels"][0]["bricks"].as_u64().unwrap() > 0);
    ok(
        &[
            "render",
            "all",
            "--channels",
            "0,2",
            "--tf",
            "hot,gray",
            "-o",
            "d.png",
            "--size",
            "40x32",
            "--mode",
            "mip",
        ],
        d,
    );
    ok(&["render", "all", "-o", "e.png", "--size", "40x32"], d);

    // Bad channel lists: one line, nonzero exit, no image.
    for (args, says) in [
        (&["--channels", "0,3"][..], "channel 3 does not exist"),
        (&["--channels", "1,1"][..], "listed twice"),
        (&["--channels", "0,1", "--tf", "gray"][..], "one per channel"),
        (&["--channels", "0,1", "--shading"][..], "shading"),
    ] {
        let bad = voxcast(&[&["render", "all", "-o", "bad.png"][..], args].concat(), d);
        let err = String::from_utf8_lossy(&bad.stderr);
        assert!(!bad.status.success() && err.contains(says), "{args:?}: {err}");
        assert!(!d.join("bad.png").exists());
    }
}

/// Issue 21 item 2 end to end: a segmentation converted with `--labels` draws over its scan with
/// `--overlay`, coloured by `--label-colors` and filtered by `--labels-visible`; an overlay of
/// another grid, a multichannel overlay and a miscounted `--overlay-tf` each give one line.
#[test]
fn a_label_overlay_draws_over_its_scan() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let dims = [24usize, 22, 20];
    let mut scan = Vec::new();
    let mut seg = Vec::new();
    for z in 0..dims[2] as i32 {
        for y in 0..dims[1] as i32 {
            for x in 0..dims[0] as i32 {
                let r2 = (x - 12).pow(2) + (y - 11).pow(2) + (z - 10).pow(2);
                scan.extend_from_slice(&(if r2 < 81 { 30000u16 + 300 * x as u16 } else { 0 }).to_le_bytes());
                seg.push(if r2 < 16 { 4u8 } else { 0 });
            }
        }
    }
    std::fs::write(d.join("scan.raw"), &scan).unwrap();
    std::fs::write(d.join("seg.raw"), &seg).unwrap();
    let grid = ["--dims", "24,22,20", "--brick", "16"];
    ok(
        &[&["convert", "scan.raw", "--dtype", "u16", "-o", "scan"][..], &grid[..]].concat(),
        d,
    );
    ok(
        &[
            &["convert", "seg.raw", "--dtype", "u8", "--labels", "-o", "seg"][..],
            &grid[..],
        ]
        .concat(),
        d,
    );
    std::fs::write(d.join("colors.txt"), "4 1 0 0 50\n").unwrap();
    let r = ["--size", "40x32", "--tf", "gray"];
    ok(&[&["render", "scan", "-o", "alone.png"][..], &r[..]].concat(), d);
    let s = ok(
        &[
            &[
                "render",
                "scan",
                "--overlay",
                "seg",
                "--label-colors",
                "colors.txt",
                "-o",
                "over.png",
                "--stats-json",
            ][..],
            &r[..],
        ]
        .concat(),
        d,
    );
    let stats: serde_json::Value = serde_json::from_str(&s).unwrap();
    assert_eq!(stats["channels"][1]["dataset"], 1);
    assert!(stats["channels"][1]["bricks"].as_u64().unwrap() > 0);
    ok(
        &[
            &[
                "render",
                "scan",
                "--overlay",
                "seg",
                "--labels-visible",
                "7",
                "-o",
                "hidden.png",
            ][..],
            &r[..],
        ]
        .concat(),
        d,
    );
    let png = |n: &str| std::fs::read(d.join(n)).unwrap();
    assert_ne!(png("over.png"), png("alone.png"), "the overlay shows");
    assert_ne!(png("over.png"), png("hidden.png"), "--labels-visible hides id 4");

    // Bad overlays: one line, nonzero exit, no image.
    std::fs::write(d.join("half.raw"), &scan[..scan.len() / 2]).unwrap();
    ok(
        &[
            "convert", "half.raw", "--dtype", "u16", "--dims", "24,22,10", "-o", "half",
        ],
        d,
    );
    for (args, says) in [
        (&["--overlay", "half"][..], "share the grid"),
        (&["--overlay", "scan.raw"][..], "--overlay:"),
        (
            &["--overlay", "seg", "--overlay-tf", "hot"][..],
            "no --overlay names one",
        ),
        (
            &["--overlay", "scan", "--overlay-tf", "hot,gray"][..],
            "2 transfer functions for 1",
        ),
        (&["--overlay", "seg", "--mode", "mip"][..], "DVR only"),
        (&["--overlay", "seg", "--budget", "10M"][..], "does not bind"),
    ] {
        let bad = voxcast(&[&["render", "scan", "-o", "bad.png"][..], args].concat(), d);
        let err = String::from_utf8_lossy(&bad.stderr);
        assert!(!bad.status.success() && err.contains(says), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(!d.join("bad.png").exists());
    }
}
