//! The `render`, `compare` and `demo` commands, run as a user would.

mod common;

use common::{ok, voxcast};

/// `ct.raw` (the CT-like generator at `dims`, `seed`) and its dataset `ct` in 16^3 bricks, in `d`.
fn ct_dataset(d: &std::path::Path, dims: &str, seed: &str) {
    ok(
        &[
            "generate", "ct", "-o", "ct.raw", "--dims", dims, "--dtype", "u16", "--seed", seed,
        ],
        d,
    );
    ok(
        &[
            "convert", "ct.raw", "-o", "ct", "--dims", dims, "--dtype", "u16", "--brick", "16",
        ],
        d,
    );
}

fn psnr_of(compare_output: &str) -> f64 {
    let line = compare_output
        .lines()
        .find(|l| l.starts_with("PSNR"))
        .expect("no PSNR line");
    let v = line.split_whitespace().nth(1).unwrap();
    if v == "inf" {
        f64::INFINITY
    } else {
        v.parse().unwrap()
    }
}

#[test]
fn raw_and_tree_renders_agree_and_compare_reports_psnr() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ct_dataset(d, "48,40,32", "2");
    let common = [
        "--size",
        "40x32",
        "--lossless",
        "--azimuth",
        "-60",
        "--elevation",
        "25",
        "--tf",
        "bone",
    ];
    let mut tree = vec!["render", "ct", "-o", "tree.png", "--stats"];
    tree.extend(common);
    let stats = ok(&tree, d);
    for key in ["samples/s", "us per ray", "level 0", "nodes skipped", "homogeneous"] {
        assert!(stats.contains(key), "--stats lacks '{key}':\n{stats}");
    }
    let mut raw = vec![
        "render", "ct.raw", "-o", "raw.png", "--dims", "48,40,32", "--dtype", "u16",
    ];
    raw.extend(common);
    ok(&raw, d);
    let p = psnr_of(&ok(&["compare", "tree.png", "raw.png"], d));
    assert!(p >= 50.0, "tree vs raw: {p} dB");
    // A coarse uniform level is clearly worse than lossless.
    let mut coarse = vec!["render", "ct", "-o", "coarse.png", "--level", "2", "--size", "40x32"];
    coarse.extend(&common[3..]);
    ok(&coarse, d);
    let q = psnr_of(&ok(&["compare", "tree.png", "coarse.png", "--diff", "diff.png"], d));
    assert!(q < p && q.is_finite(), "level 2 gave {q} dB");
    assert!(d.join("diff.png").exists());
    // JSON stats parse and carry the counters.
    let json = ok(&["render", "ct", "-o", "j.png", "--size", "16x16", "--stats-json"], d);
    assert!(
        json.trim_start().starts_with('{') && json.contains("\"samples_per_s\""),
        "{json}"
    );
}

#[test]
fn mistakes_get_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("x.raw"), vec![0u8; 1000]).unwrap();
    for (args, expect) in [
        (vec!["render", "x.raw", "-o", "a.png"], "--dims"),
        (
            vec!["render", "x.raw", "-o", "a.png", "--dims", "10,10,11", "--dtype", "u8"],
            "bytes",
        ),
        (
            vec![
                "render", "x.raw", "-o", "a.png", "--dims", "10,10,10", "--dtype", "u8", "--tf", "nope",
            ],
            "preset",
        ),
        (
            vec![
                "render",
                "x.raw",
                "-o",
                "a.png",
                "--dims",
                "10,10,10",
                "--dtype",
                "u8",
                "--integrator",
                "tree",
            ],
            "dataset",
        ),
        (
            vec![
                "render", "x.raw", "-o", "a.png", "--dims", "10,10,10", "--dtype", "u8", "--step", "0",
            ],
            "step",
        ),
    ] {
        let out = voxcast(&args, d);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(err.contains(expect), "{args:?}: '{err}' does not mention {expect}");
    }
    // An all-zero raw volume renders as the background.
    ok(
        &[
            "render",
            "x.raw",
            "-o",
            "bg.png",
            "--dims",
            "10,10,10",
            "--dtype",
            "u8",
            "--background",
            "0,1,0",
            "--size",
            "8x8",
        ],
        d,
    );
    let img = voxcast_render::Image::read_png(&d.join("bg.png")).unwrap();
    assert!(img.pixels.chunks(3).all(|p| p == [0, 255, 0]));
}

#[test]
fn demo_writes_demo_png_in_the_current_directory() {
    let dir = tempfile::tempdir().unwrap();
    let out = ok(&["demo", "--voxels", "48", "--size", "64x48"], dir.path());
    let png = dir.path().join("demo.png");
    assert!(png.exists(), "{out}");
    assert!(out.contains("demo.png"), "demo does not say where the file is:\n{out}");
    let img = voxcast_render::Image::read_png(&png).unwrap();
    assert_eq!((img.width, img.height), (64, 48));
    assert!(img.pixels.iter().any(|&p| p > 50), "the demo image is black");
}

#[test]
fn no_mmap_renders_the_same_and_refuses_a_corrupt_brick() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(
        &["generate", "em", "-o", "em.raw", "--dims", "40,36,30", "--dtype", "u8"],
        d,
    );
    ok(
        &[
            "convert", "em.raw", "-o", "em", "--dims", "40,36,30", "--dtype", "u8", "--brick", "16",
        ],
        d,
    );
    let view = ["--size", "32x32", "--tf", "em", "--lossless"];
    ok(&[&["render", "em", "-o", "mapped.png"][..], &view].concat(), d);
    ok(
        &[&["render", "em", "-o", "read.png", "--no-mmap"][..], &view].concat(),
        d,
    );
    assert_eq!(
        std::fs::read(d.join("mapped.png")).unwrap(),
        std::fs::read(d.join("read.png")).unwrap()
    );
    // Flip a byte in the first stored brick: plain reads check it and refuse to write an image.
    let data = d.join("em").join("data.vxd");
    let mut bytes = std::fs::read(&data).unwrap();
    bytes[17] ^= 0xff;
    std::fs::write(&data, bytes).unwrap();
    let out = voxcast(
        &[&["render", "em", "-o", "bad.png", "--no-mmap"][..], &view].concat(),
        d,
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("checksum"), "{err}");
    assert!(!d.join("bad.png").exists());
}

/// Issue #9: `--mode`, `--iso`, `--shading`, `--gradient-opacity`, `--crop`, `--clip-plane`.
#[test]
fn modes_shading_and_clipping_from_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ct_dataset(d, "40,36,32", "4");
    let render = |name: &str, extra: &[&str]| {
        let out = format!("{name}.png");
        let mut args = vec![
            "render",
            "ct",
            "-o",
            out.as_str(),
            "--size",
            "32x32",
            "--range",
            "0,40000",
        ];
        args.extend_from_slice(extra);
        ok(&args, d);
        voxcast_render::Image::read_png(&d.join(out)).unwrap()
    };
    let dvr = render("dvr", &[]);
    let lit = |img: &voxcast_render::Image| img.pixels.iter().filter(|&&p| p > 10).count();
    for (name, extra) in [
        ("mip", vec!["--mode", "mip"]),
        // Air surrounds the phantom, so MinIP shows something only inside it.
        ("minip", vec!["--mode", "minip", "--crop", "12,12,10,28,24,22"]),
        ("iso", vec!["--mode", "iso", "--iso", "15000"]),
        ("shaded", vec!["--shading"]),
        ("gradient", vec!["--shading", "--gradient-opacity"]),
        ("crop", vec!["--crop", "5,5,5,30,30,25"]),
        (
            "planes",
            vec!["--clip-plane", "1,0,0,0", "--clip-plane", "0,-1,0.5,-0.05"],
        ),
    ] {
        let img = render(name, &extra);
        assert_ne!(img.pixels, dvr.pixels, "{name} drew the DVR picture");
        assert!(lit(&img) > 30, "{name}: only {} lit channels", lit(&img));
    }
    for (extra, expect) in [
        // The shared wording of voxcast_render::SettingsBuilder (issue 19), as in Python and the viewer.
        (vec!["--iso", "100"], "only used with mode iso"),
        (vec!["--mode", "iso"], "needs an iso value"),
        (vec!["--gradient-opacity"], "gradient opacity needs shading"),
        (vec!["--level", "9"], "level 9 does not exist"),
        (vec!["--crop", "10,10,10,5,20,20"], "empty"),
        (vec!["--crop", "1,2,3"], "x0,y0,z0,x1,y1,z1"),
        (vec!["--clip-plane", "0,0,0,1"], "non-zero normal"),
        (vec!["--clip-plane", "1,0,0"], "nx,ny,nz,d"),
        (
            [0; 7].iter().flat_map(|_| ["--clip-plane", "1,0,0,0"]).collect(),
            "at most 6",
        ),
    ] {
        let mut args = vec!["render", "ct", "-o", "bad.png", "--size", "8x8"];
        args.extend_from_slice(&extra);
        let out = voxcast(&args, d);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(err.contains(expect), "{args:?}: '{err}' does not mention {expect}");
        // One line (clap adds its usual pointer to --help after a parse error).
        let lines = err
            .lines()
            .filter(|l| !l.trim().is_empty() && !l.starts_with("For more information"));
        assert_eq!(lines.count(), 1, "{args:?}: '{err}' is not one line");
    }
    // The raw integrator draws plain DVR only, and says so.
    let out = voxcast(
        &[
            "render", "ct.raw", "-o", "raw.png", "--dims", "40,36,32", "--dtype", "u16", "--mode", "mip",
        ],
        d,
    );
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("convert the volume"));
}

/// Issue 15: the LOD rule, bias and supersampling options, and their one-line errors.
#[test]
fn lod_rules_and_supersampling_from_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ct_dataset(d, "64,64,64", "3");
    for rule in ["both", "opacity", "footprint"] {
        ok(
            &[
                "render",
                "ct",
                "-o",
                "r.png",
                "--size",
                "32x32",
                "--lod-rule",
                rule,
                "--lod-bias",
                "-0.5",
            ],
            d,
        );
    }
    let json = ok(
        &[
            "render",
            "ct",
            "-o",
            "ss.png",
            "--size",
            "32x32",
            "--lossless",
            "--supersample",
            "2",
            "--stats-json",
        ],
        d,
    );
    assert!(json.contains("\"rays\": 4096"), "2x2 rays per pixel of 32x32:\n{json}");
    assert!(json.contains("\"plan_bytes\""), "{json}");
    for (bad, says) in [
        (["--lod-rule", "nearest"], "nearest"),
        (["--supersample", "3"], "supersample 3"),
        (["--lod-bias", "40"], "LOD bias"),
    ] {
        let mut args = vec!["render", "ct", "-o", "bad.png", "--size", "16x16"];
        args.extend(bad);
        let out = voxcast(&args, d);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{bad:?} must fail");
        assert!(err.contains(says), "{bad:?}: {err}");
        assert!(!d.join("bad.png").exists(), "{bad:?} left an image");
    }
}
