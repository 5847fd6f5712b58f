//! The `voxcast` binary end to end: generate, convert, info, verify, and the one-line errors for
//! bad input. Every failing case must exit nonzero, print one line naming the problem, and leave
//! nothing at the output path.

mod common;

use common::voxcast;
use std::path::Path;
use std::process::Output;

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "voxcast failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A failure: nonzero exit and exactly one line on stderr containing `needle`.
fn fails_with(out: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "expected failure, got success: {err}");
    // clap adds a "For more information, try '--help'." hint after its one-line message.
    let lines = err
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with("For more information"))
        .count();
    assert_eq!(lines, 1, "not one line: {err}");
    assert!(err.contains(needle), "'{needle}' not in: {err}");
}

/// A fresh directory under the system temp dir, removed on drop (no dev-dependency needed).
struct TempDir(std::path::PathBuf);
impl TempDir {
    fn new(name: &str) -> TempDir {
        let p = std::env::temp_dir().join(format!("voxcast-cli-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
    fn path(&self) -> &Path {
        &self.0
    }
}
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn generate_convert_info_verify() {
    let dir = TempDir::new("flow");
    let d = dir.path();
    let out = ok(&voxcast(
        &[
            "generate", "ct", "-o", "ct.raw", "--dims", "90,70,50", "--dtype", "u16", "--seed", "2",
        ],
        d,
    ));
    assert!(out.contains("ct.raw"), "{out}");
    assert_eq!(std::fs::metadata(d.join("ct.raw")).unwrap().len(), 90 * 70 * 50 * 2);
    // Deterministic: the same seed gives the same bytes, another seed other bytes.
    ok(&voxcast(
        &[
            "generate", "ct", "-o", "ct2.raw", "--dims", "90,70,50", "--dtype", "u16", "--seed", "2",
        ],
        d,
    ));
    ok(&voxcast(
        &[
            "generate", "ct", "-o", "ct3.raw", "--dims", "90,70,50", "--dtype", "u16", "--seed", "3",
        ],
        d,
    ));
    let a = std::fs::read(d.join("ct.raw")).unwrap();
    assert_eq!(a, std::fs::read(d.join("ct2.raw")).unwrap());
    assert_ne!(a, std::fs::read(d.join("ct3.raw")).unwrap());

    let conv = ok(&voxcast(
        &[
            "convert",
            "ct.raw",
            "--dims",
            "90,70,50",
            "--dtype",
            "u16",
            "--brick",
            "16",
            "--layout",
            "linear",
            "--threads",
            "2",
            "--memory",
            "64M",
            "-o",
            "ct.vx",
        ],
        d,
    ));
    for word in ["% of raw", "homogeneous", "MB/s"] {
        assert!(conv.contains(word), "'{word}' missing from: {conv}");
    }
    let info = ok(&voxcast(&["info", "ct.vx", "--json"], d));
    let v: serde_json::Value = serde_json::from_str(&info).unwrap();
    assert_eq!(v["dims"], serde_json::json!([90, 70, 50]));
    assert_eq!(v["dtype"], "u16");
    assert_eq!(v["brick"], 16);
    assert_eq!(v["layout"], "linear");
    // 90 voxels = 89 cells over 15 cells per brick -> 6 bricks; 70 -> 5; 50 -> 4.
    assert_eq!(v["levels"][0]["bricks"], serde_json::json!([6, 5, 4]));
    // The ct phantom's corners are empty space, so the minimum is 0.
    assert_eq!(v["value_range"][0], 0.0);
    let text = ok(&voxcast(&["info", "ct.vx"], d));
    assert!(text.contains("level 0") && text.contains("90 x"), "{text}");
    let ver = ok(&voxcast(&["verify", "ct.vx"], d));
    assert!(ver.contains("ok") && ver.contains("GB/s"), "{ver}");

    // Existing output: refused without --force, replaced with it.
    fails_with(
        &voxcast(
            &[
                "convert", "ct.raw", "--dims", "90,70,50", "--dtype", "u16", "-o", "ct.vx",
            ],
            d,
        ),
        "--force",
    );
    ok(&voxcast(
        &[
            "convert", "ct.raw", "--dims", "90,70,50", "--dtype", "u16", "--force", "-o", "ct.vx",
        ],
        d,
    ));
    ok(&voxcast(&["verify", "ct.vx"], d));

    // A flipped byte in a brick: verify fails and names the brick.
    let data = d.join("ct.vx/data.vxd");
    let mut bytes = std::fs::read(&data).unwrap();
    bytes[5000] ^= 0x40;
    std::fs::write(&data, &bytes).unwrap();
    fails_with(&voxcast(&["verify", "ct.vx"], d), "brick checksum mismatch at node");
    // A flipped byte in the metadata: info and verify refuse to open it.
    bytes[5000] ^= 0x40;
    std::fs::write(&data, &bytes).unwrap();
    let meta = d.join("ct.vx/meta.vxm");
    let mut m = std::fs::read(&meta).unwrap();
    m[300] ^= 1;
    std::fs::write(&meta, &m).unwrap();
    fails_with(&voxcast(&["verify", "ct.vx"], d), "checksum");
    fails_with(&voxcast(&["info", "ct.vx"], d), "checksum");
    assert_eq!(entries(d), ["ct.raw", "ct.vx", "ct2.raw", "ct3.raw"]);
}

#[test]
fn bad_input_gives_one_line_and_writes_nothing() {
    let dir = TempDir::new("bad");
    let d = dir.path();
    std::fs::write(d.join("in.raw"), vec![0u8; 1000]).unwrap();
    let conv = |extra: &[&str]| {
        let mut args = vec!["convert", "in.raw", "-o", "out.vx"];
        args.extend_from_slice(extra);
        voxcast(&args, d)
    };
    fails_with(
        &conv(&["--dims", "10,10,6", "--dtype", "u8"]),
        "input is 1000 bytes but",
    );
    fails_with(
        &conv(&["--dims", "10,10,5", "--dtype", "u8"]),
        "input is 1000 bytes but",
    );
    fails_with(&conv(&["--dims", "10,0,10", "--dtype", "u8"]), "contain a zero");
    fails_with(
        &conv(&["--dims", "4294967296,4294967296,2", "--dtype", "u16"]),
        "overflow",
    );
    fails_with(
        &conv(&["--dims", "10,10,10", "--dtype", "u64"]),
        "unknown voxel type 'u64'",
    );
    fails_with(&conv(&["--dims", "10,10,10"]), "--dtype");
    fails_with(&conv(&[]), "--dims W,H,D and --dtype");
    fails_with(
        &conv(&["--dims", "10,10,10", "--dtype", "u8", "--brick", "48"]),
        "brick size 48",
    );
    fails_with(
        &conv(&["--dims", "10,10,10", "--dtype", "u8", "--memory", "1K"]),
        "memory budget",
    );
    let missing = voxcast(
        &[
            "convert",
            "missing.raw",
            "--dims",
            "10,10,10",
            "--dtype",
            "u8",
            "-o",
            "out.vx",
        ],
        d,
    );
    fails_with(&missing, "missing.raw");
    let err = String::from_utf8_lossy(&missing.stderr);
    assert_eq!(
        err.matches("os error 2").count(),
        1,
        "the cause is printed twice: {err}"
    );
    fails_with(
        &voxcast(
            &[
                "convert",
                "in.raw",
                "--dims",
                "10,10,10",
                "--dtype",
                "u8",
                "-o",
                "no/such/dir/out.vx",
            ],
            d,
        ),
        "does not exist",
    );
    assert_eq!(entries(d), ["in.raw"], "a failed conversion left something behind");
    fails_with(
        &voxcast(
            &["generate", "blob", "-o", "g.raw", "--dims", "4,4,4", "--dtype", "u8"],
            d,
        ),
        "unknown volume kind",
    );
    fails_with(&voxcast(&["info", "nothing.vx"], d), "nothing.vx");
    fails_with(&voxcast(&["verify", "in.raw"], d), "in.raw");
    assert_eq!(entries(d), ["in.raw"]);
}

/// `--no-space-check` lets a conversion start on a disk that may be too small; when a write then
/// fails (here the file-size limit of `ulimit -f` stands in for a full disk) the conversion must
/// stop with one line and remove its partial output.
#[test]
fn a_write_failure_mid_conversion_leaves_nothing() {
    let dir = TempDir::new("wfail");
    let d = dir.path();
    let out = std::process::Command::new("sh")
        .args([
            "-c",
            "trap '' XFSZ; ulimit -f 256; exec \"$0\" \"$@\"",
            env!("CARGO_BIN_EXE_voxcast"),
            "convert",
            "--generate",
            "em",
            "--dims",
            "160,160,160",
            "--dtype",
            "u16",
            "--no-space-check",
            "-o",
            "ds.vx",
        ])
        .current_dir(d)
        .output()
        .unwrap();
    fails_with(&out, "too large");
    assert_eq!(
        entries(d),
        Vec::<String>::new(),
        "a failed conversion left something behind"
    );
}

/// A 4 MiB tmpfs: too small for the worst case of a 128^3 u16 volume in 16^3 bricks (about 7 MiB),
/// large enough for the sparse CT-like one, too small for the dense EM-like one. Needs root (mount);
/// skipped with a note elsewhere.
#[test]
fn space_check_refuses_early_and_a_full_disk_leaves_nothing() {
    let dir = TempDir::new("tmpfs");
    let m = dir.path().join("m");
    std::fs::create_dir(&m).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=4m", "tmpfs"])
        .arg(&m)
        .output()
        .is_ok_and(|o| o.status.success());
    if !mounted {
        eprintln!("skipped: cannot mount a tmpfs (needs root)");
        return;
    }
    struct Unmount<'a>(&'a Path);
    impl Drop for Unmount<'_> {
        fn drop(&mut self) {
            let _ = std::process::Command::new("umount").arg(self.0).status();
        }
    }
    let _guard = Unmount(&m);
    let conv = |kind: &str, extra: &[&str]| {
        let mut args = vec![
            "convert",
            "--generate",
            kind,
            "--dims",
            "128,128,128",
            "--dtype",
            "u16",
            "--brick",
            "16",
            "-o",
            "ds.vx",
        ];
        args.extend_from_slice(extra);
        voxcast(&args, &m)
    };
    fails_with(&conv("ct", &[]), "not enough disk space");
    assert!(entries(&m).is_empty(), "the refused conversion wrote something");
    ok(&conv("ct", &["--no-space-check"]));
    ok(&voxcast(&["verify", "ds.vx"], &m));
    std::fs::remove_dir_all(m.join("ds.vx")).unwrap();
    fails_with(&conv("em", &["--no-space-check"]), "disk full");
    assert!(entries(&m).is_empty(), "a full disk left a partial dataset behind");
}

#[test]
fn big_endian_and_header_bytes() {
    let dir = TempDir::new("endian");
    let d = dir.path();
    // 8 bytes of header, then 4x3x2 u16 big-endian voxels with value = index.
    let mut bytes = vec![0xAAu8; 8];
    for i in 0..24u16 {
        bytes.extend_from_slice(&(i * 100).to_be_bytes());
    }
    std::fs::write(d.join("be.raw"), &bytes).unwrap();
    ok(&voxcast(
        &[
            "convert",
            "be.raw",
            "--dims",
            "4,3,2",
            "--dtype",
            "u16",
            "--endian",
            "big",
            "--header-bytes",
            "8",
            "--spacing",
            "1,1,2.5",
            "-o",
            "be.vx",
        ],
        d,
    ));
    let v: serde_json::Value = serde_json::from_str(&ok(&voxcast(&["info", "be.vx", "--json"], d))).unwrap();
    assert_eq!(v["value_range"], serde_json::json!([0.0, 2300.0]));
    assert_eq!(v["spacing"], serde_json::json!([1.0, 1.0, 2.5]));
}
