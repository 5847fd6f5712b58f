//! `render --budget` and `convert --generate`, run as a user would.

mod common;

use common::{ok, voxcast};
use std::path::Path;

fn one_line_error(args: &[&str], cwd: &Path, expect: &str) {
    let out = voxcast(args, cwd);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} succeeded");
    assert!(err.contains(expect), "{args:?}: '{err}' does not mention {expect}");
    assert_eq!(err.lines().filter(|l| l.contains("error:")).count(), 1, "{err}");
}

#[test]
fn a_generated_volume_converts_without_a_raw_file_and_renders_under_a_budget() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = ok(
        &[
            "convert",
            "--generate",
            "ct",
            "--dims",
            "96,96,96",
            "--dtype",
            "u16",
            "--brick",
            "16",
            "-o",
            "ct.vxc",
        ],
        d,
    );
    assert!(out.contains("generated ct"), "{out}");
    assert_eq!(std::fs::read_dir(d).unwrap().count(), 1, "only the dataset is written");
    let full = ok(
        &[
            "render",
            "ct.vxc",
            "-o",
            "a.png",
            "--size",
            "64x64",
            "--lossless",
            "--budget",
            "none",
            "--stats-json",
        ],
        d,
    );
    let full: serde_json::Value = serde_json::from_str(&full).unwrap();
    assert_eq!(full["budget_bytes"], serde_json::Value::Null);
    let need = full["bytes_touched"].as_u64().unwrap();
    let budget = (need / 4).to_string();
    let s = ok(
        &[
            "render",
            "ct.vxc",
            "-o",
            "b.png",
            "--size",
            "64x64",
            "--lossless",
            "--budget",
            &budget,
            "--stats-json",
        ],
        d,
    );
    let s: serde_json::Value = serde_json::from_str(&s).unwrap();
    assert_eq!(s["budget_limited"], true);
    assert!(s["bytes_touched"].as_u64().unwrap() <= need / 4);
    assert!(s["estimated_psnr_db"].as_f64().is_some());
    let text = ok(
        &[
            "render",
            "ct.vxc",
            "-o",
            "c.png",
            "--size",
            "64x64",
            "--lossless",
            "--budget",
            &budget,
            "--stats",
        ],
        d,
    );
    assert!(
        text.contains("budget") && text.contains("bound") && text.contains("estimated PSNR"),
        "{text}"
    );
}

#[test]
fn bad_budgets_and_generate_options_get_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(
        &[
            "convert",
            "--generate",
            "em",
            "--dims",
            "20,20,20",
            "--dtype",
            "u8",
            "--brick",
            "16",
            "-o",
            "e.vxc",
        ],
        d,
    );
    one_line_error(&["render", "e.vxc", "-o", "a.png", "--budget", "12X"], d, "budget");
    one_line_error(&["render", "e.vxc", "-o", "a.png", "--budget", "lots"], d, "budget");
    one_line_error(&["convert", "--generate", "ct", "-o", "x.vxc"], d, "--dims");
    let generate = |extra: &[&'static str]| {
        let mut a = vec!["convert"];
        a.extend_from_slice(extra);
        a.extend_from_slice(&["--dims", "8,8,8", "--dtype", "u8", "-o", "x.vxc"]);
        a
    };
    one_line_error(&generate(&["--generate", "xyz"]), d, "xyz");
    one_line_error(&generate(&["in.raw", "--generate", "ct"]), d, "cannot be used");
    assert!(!d.join("x.vxc").exists());
}
