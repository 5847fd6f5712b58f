//! Issue 23 (a newcomer's first hour): a path that is not what the command needs gets one line
//! saying what it is and what to do; output paths are checked before any work; messages name
//! the interface the user is in. Every case: nonzero exit, one line, nothing left behind.

mod common;

use common::{ok, voxcast};
use std::path::Path;
use std::process::Output;
use std::time::Instant;

/// Nonzero exit, exactly one line on stderr (clap's "For more information" hint aside), and
/// every needle in it.
fn fails_with(out: &Output, needles: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "expected failure, got success: {err}");
    let lines = err
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with("For more information"))
        .count();
    assert_eq!(lines, 1, "not one line: {err}");
    for n in needles {
        assert!(err.contains(n), "'{n}' not in: {err}");
    }
    assert!(
        !err.contains("os error"),
        "an OS error instead of an explanation: {err}"
    );
}

fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// A minimal NIfTI-1 header (348 bytes, magic `n+1` at 344) followed by 4 bytes of padding.
fn nifti_header() -> Vec<u8> {
    let mut b = vec![0u8; 352];
    b[0..4].copy_from_slice(&348i32.to_le_bytes());
    b[344..348].copy_from_slice(b"n+1\0");
    b
}

/// The inputs of the list: a plain folder, a missing path, an importable file, a file
/// named like one but holding something else, a raw file; for render, info, verify and view.
#[test]
fn a_path_that_is_not_a_dataset_gets_one_line_saying_what_it_is() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::create_dir(d.join("notads")).unwrap();
    std::fs::write(d.join("notads/readme.txt"), "not a volume").unwrap();
    std::fs::write(d.join("scan.nii"), nifti_header()).unwrap();
    std::fs::write(d.join("fake.nii.gz"), b"definitely not gzip").unwrap();
    std::fs::write(d.join("x.raw"), vec![0u8; 1000]).unwrap();
    let before = entries(d);
    let render = |input: &str, extra: &[&str]| {
        let mut args = vec!["render", input, "-o", "out.png", "--size", "8x8"];
        args.extend_from_slice(extra);
        voxcast(&args, d)
    };
    let dims = ["--dims", "10,10,10", "--dtype", "u8"];
    for extra in [&[][..], &dims[..]] {
        fails_with(
            &render("notads", extra),
            &["notads is a folder but not a Voxcast dataset"],
        );
        fails_with(
            &render("nonexist.vxc", extra),
            &["nonexist.vxc: no such file or directory"],
        );
        fails_with(
            &render("scan.nii", extra),
            &["scan.nii is a NIfTI file", "voxcast convert scan.nii -o scan.vxc"],
        );
        fails_with(
            &render("fake.nii.gz", extra),
            &["named .nii.gz", "not a Voxcast dataset"],
        );
    }
    fails_with(
        &render("x.raw", &[]),
        &["x.raw is not a Voxcast dataset", "--dims W,H,D and --dtype TYPE"],
    );
    fails_with(&render("x.raw", &["--dtype", "u8"]), &["give --dims W,H,D ("]);
    fails_with(
        &render("x.raw", &["--integrator", "tree"]),
        &["x.raw is not a Voxcast dataset", "voxcast convert x.raw"],
    );
    for cmd in ["info", "verify", "view"] {
        let run = |input: &str| voxcast(&[cmd, input, "--no-browser"][..if cmd == "view" { 3 } else { 2 }], d);
        fails_with(&run("notads"), &["notads is a folder but not a Voxcast dataset"]);
        fails_with(&run("nonexist.vxc"), &["no such file or directory"]);
        fails_with(&run("scan.nii"), &["scan.nii is a NIfTI file", "convert it first"]);
        fails_with(&run("fake.nii.gz"), &["named .nii.gz"]);
        fails_with(
            &run("x.raw"),
            &["x.raw is a file, not a Voxcast dataset", "--dims W,H,D"],
        );
    }
    fails_with(
        &voxcast(&["convert", "notads", "-o", "out.vxc"], d),
        &["notads", "no Zarr, TIFF or DICOM"],
    );
    assert_eq!(entries(d), before, "a refused command left something behind");
}

/// A 64^3 CT-like dataset `ct` in 16^3 bricks, in `d`.
fn small_dataset(d: &Path) {
    ok(
        &["generate", "ct", "-o", "ct.raw", "--dims", "64,64,64", "--dtype", "u16"],
        d,
    );
    ok(
        &[
            "convert", "ct.raw", "-o", "ct", "--dims", "64,64,64", "--dtype", "u16", "--brick", "16",
        ],
        d,
    );
}

/// The output path is checked before any rendering: a frame 16 times the pixels of a
/// reference frame fails faster than the reference renders (it took 7 s to fail before).
#[test]
fn output_paths_are_checked_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    small_dataset(d);
    std::fs::create_dir(d.join("adir")).unwrap();
    std::fs::create_dir(d.join("bdir.png")).unwrap();
    let before = entries(d);
    let frame = |out: &str, size: &str| {
        let t = Instant::now();
        let o = voxcast(&["render", "ct", "-o", out, "--size", size, "--shading"], d);
        (o, t.elapsed().as_secs_f64())
    };
    let (o, reference_s) = frame("ref.png", "256x256");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::remove_file(d.join("ref.png")).unwrap();
    for (out, needles) in [
        ("no/such/dir/out.png", &["the folder no/such/dir does not exist"][..]),
        ("t.jpg", &["t.jpg: voxcast writes PNG images only", ".png"][..]),
        ("adir", &["voxcast writes PNG images only"][..]),
        ("bdir.png", &["bdir.png is a folder; give a file name"][..]),
        ("ct.raw/x.png", &["ct.raw is not a folder"][..]),
    ] {
        let (o, s) = frame(out, "1024x1024");
        fails_with(&o, needles);
        assert!(
            s < reference_s,
            "-o {out} failed after {s:.2} s, a 16x smaller frame renders in {reference_s:.2} s: checked after rendering?"
        );
    }
    // Every other command that writes: before generating, converting or measuring.
    let t = Instant::now();
    fails_with(
        &voxcast(&["demo", "-o", "demo.jpg", "--voxels", "128"], d),
        &["PNG images only"],
    );
    fails_with(
        &voxcast(&["demo", "-o", "none/demo.png", "--voxels", "128"], d),
        &["none does not exist"],
    );
    fails_with(
        &voxcast(
            &[
                "generate",
                "em",
                "-o",
                "none/em.raw",
                "--dims",
                "512,512,512",
                "--dtype",
                "u16",
            ],
            d,
        ),
        &["none does not exist"],
    );
    fails_with(
        &voxcast(&["compare", "ct.raw", "ct.raw", "--diff", "d.jpg"], d),
        &["PNG images only"],
    );
    fails_with(
        &voxcast(&["bench", "limits", "--json", "none/limits.json"], d),
        &["none does not exist"],
    );
    fails_with(
        &voxcast(
            &[
                "convert",
                "--generate",
                "em",
                "--dims",
                "256,256,256",
                "--dtype",
                "u16",
                "-o",
                "ct",
            ],
            d,
        ),
        &["ct already exists (use --force to replace it)"],
    );
    fails_with(
        &voxcast(
            &[
                "convert",
                "--generate",
                "em",
                "--dims",
                "256,256,256",
                "--dtype",
                "u16",
                "-o",
                "ct.raw",
            ],
            d,
        ),
        &["ct.raw exists and is not a Voxcast dataset"],
    );
    assert!(
        t.elapsed().as_secs_f64() < reference_s * 7.0,
        "seven refusals took {:.2} s, one small frame {reference_s:.2} s",
        t.elapsed().as_secs_f64()
    );
    assert_eq!(entries(d), before, "a refused command left something behind");
}

/// Negative numbers reach the option's own check (not clap's "use '-- -1'"), the help gives
/// the defaults, the stats name the TF range as such, bench limits says what it skipped.
#[test]
fn numbers_help_and_reports_say_what_they_mean() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    small_dataset(d);
    let before = entries(d);
    let render = |extra: &[&str]| {
        let mut args = vec!["render", "ct", "-o", "o.png", "--size", "8x8"];
        args.extend_from_slice(extra);
        voxcast(&args, d)
    };
    for (extra, needles) in [
        (&["--quality", "-1"][..], &["'-1' is not a quality", "above 0"][..]),
        (&["--quality", "0"][..], &["above 0"][..]),
        (&["--step", "-1"][..], &["step -1 must be"][..]),
        (
            &["--termination", "-0.5"][..],
            &["termination -0.5 must be in [0, 1)"][..],
        ),
        (&["--fov", "-10"][..], &["--fov -10 must be between 0 and 180"][..]),
        (
            &["--distance", "-2"][..],
            &["--distance -2 must be a positive number"][..],
        ),
        (&["--level", "-1"][..], &["'-1'", "--level"][..]),
        (&["--threads", "-2"][..], &["'-2'", "--threads"][..]),
    ] {
        let out = render(extra);
        fails_with(&out, needles);
        assert!(
            !String::from_utf8_lossy(&out.stderr).contains("-- -"),
            "{extra:?}: clap's negative-number hint"
        );
    }
    assert_eq!(entries(d), before, "a refused render left something behind");
    let help = ok(&["render", "--help"], d);
    let quality = help.split("--quality").nth(1).unwrap_or_default();
    assert!(
        quality[..quality.find("--lossless").unwrap()].contains("default: 1"),
        "{help}"
    );
    let shading = help.split("--shading").nth(1).unwrap_or_default();
    assert!(shading[..300.min(shading.len())].contains("slower"), "{help}");
    let stats = ok(&["render", "ct", "-o", "s.png", "--size", "8x8", "--stats"], d);
    assert!(stats.contains("TF range") && !stats.contains("value range"), "{stats}");
    let info = ok(&["info", "ct"], d);
    assert!(info.contains("(data min .. max)"), "{info}");
    let limits = ok(&["bench", "limits", "--runs", "1"], d);
    assert!(
        limits.contains("cold sequential read: skipped (give --file"),
        "{limits}"
    );
}
