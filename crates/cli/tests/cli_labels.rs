//! Issue 21 end to end: `convert --labels`, a NIfTI label intent and a rotated sform, what
//! `info` and the conversion report say, and `render` with label options and `--world physical`.

mod common;

use common::{ok, voxcast};
use std::path::Path;

/// A NIfTI-1 file of u8 voxels with an sform (rows of `srow`) and an intent code.
fn nifti(path: &Path, dims: [u16; 3], voxels: &[u8], srow: [[f32; 4]; 3], intent: i16) {
    let mut b = vec![0u8; 352];
    b[0..4].copy_from_slice(&348i32.to_le_bytes());
    b[40..42].copy_from_slice(&3i16.to_le_bytes());
    for (i, d) in dims.iter().enumerate() {
        b[42 + 2 * i..44 + 2 * i].copy_from_slice(&d.to_le_bytes());
    }
    b[68..70].copy_from_slice(&intent.to_le_bytes());
    b[70..72].copy_from_slice(&2i16.to_le_bytes());
    b[72..74].copy_from_slice(&8i16.to_le_bytes());
    for k in 0..4 {
        b[76 + 4 * k..80 + 4 * k].copy_from_slice(&1f32.to_le_bytes());
    }
    b[108..112].copy_from_slice(&352f32.to_le_bytes());
    b[254..256].copy_from_slice(&1i16.to_le_bytes());
    for (r, row) in srow.iter().enumerate() {
        for (k, v) in row.iter().enumerate() {
            b[280 + 16 * r + 4 * k..284 + 16 * r + 4 * k].copy_from_slice(&v.to_le_bytes());
        }
    }
    b[344..348].copy_from_slice(b"n+1\0");
    b.extend_from_slice(voxels);
    std::fs::write(path, b).unwrap();
}

fn blob(dims: [u16; 3]) -> Vec<u8> {
    let mut v = Vec::new();
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let r2 = [x, y, z]
                    .iter()
                    .zip(dims)
                    .map(|(&p, d)| (p as f64 - d as f64 / 2.0).powi(2))
                    .sum::<f64>();
                v.push(if r2 < 64.0 {
                    9
                } else if x < 5 {
                    3
                } else {
                    0
                });
            }
        }
    }
    v
}

#[test]
fn label_volumes_and_orientation_through_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let dims = [24u16, 22, 20];
    let v = blob(dims);
    std::fs::write(d.join("seg.raw"), &v).unwrap();
    let out = ok(
        &[
            "convert", "seg.raw", "--dims", "24,22,20", "--dtype", "u8", "--brick", "16", "--labels", "-o", "seg",
        ],
        d,
    );
    assert!(out.contains("label volume"), "{out}");
    let info = ok(&["info", "seg"], d);
    assert!(
        info.contains("labels     yes") && info.contains("axis-aligned"),
        "{info}"
    );
    let json: serde_json::Value = serde_json::from_str(&ok(&["info", "seg", "--json"], d)).unwrap();
    assert_eq!(json["labels"], true);
    assert_eq!(json["oblique"], false);
    std::fs::write(d.join("colors.txt"), "9 1 0 0 50\n3 0 1 0 50\n").unwrap();
    ok(
        &[
            "render",
            "seg",
            "-o",
            "a.png",
            "--size",
            "32x32",
            "--label-colors",
            "colors.txt",
            "--labels-visible",
            "9",
        ],
        d,
    );
    assert!(d.join("a.png").exists());
    let bad = voxcast(&["render", "seg", "-o", "b.png", "--labels-visible", "1,x"], d);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("not an integer"));
    let bad = voxcast(&["render", "seg", "-o", "b.png", "--world", "scanner"], d);
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("index or physical"));

    // A NIfTI label file with a 3-degree rotation: labels by its intent, the rotation kept and
    // reported.
    let (c, s) = (3f32.to_radians().cos(), 3f32.to_radians().sin());
    let srow = [[c, -s, 0.0, -12.0], [s, c, 0.0, 4.0], [0.0, 0.0, 1.0, 30.0]];
    nifti(&d.join("seg.nii"), dims, &v, srow, 1002);
    let out = ok(&["convert", "seg.nii", "--brick", "16", "-o", "nii"], d);
    assert!(
        out.contains("label volume") && out.contains("rotates or shears"),
        "{out}"
    );
    let json: serde_json::Value = serde_json::from_str(&ok(&["info", "nii", "--json"], d)).unwrap();
    assert_eq!(json["labels"], true);
    assert_eq!(json["oblique"], true);
    let a = &json["affine"];
    assert!(
        (a[0][1].as_f64().unwrap() + s as f64).abs() < 1e-6 && a[1][3] == 4.0,
        "{a}"
    );
    ok(
        &["render", "nii", "-o", "p.png", "--size", "32x32", "--world", "physical"],
        d,
    );
    assert!(d.join("p.png").exists());
}
