//! Issue 20: `voxcast render` and `voxcast info` read an OME-Zarr image in place.

mod common;
#[path = "../../io/tests/http_server/mod.rs"]
mod http_server;

use common::{ok, voxcast};
use std::path::{Path, PathBuf};

/// A Zarr v2 OME-Zarr 0.4 image written by hand (uncompressed chunks: the format is the JSON
/// and the raw bytes), level 0 only: 70 x 40 x 30 u16 in 16^3 chunks.
fn write_v2_store(root: &Path) {
    let (dims, c) = ([70u64, 40, 30], 16u64);
    std::fs::create_dir_all(root.join("0")).unwrap();
    std::fs::write(root.join(".zgroup"), r#"{"zarr_format": 2}"#).unwrap();
    std::fs::write(
        root.join(".zattrs"),
        r#"{"multiscales": [{"version": "0.4", "axes": ["z", "y", "x"],
            "datasets": [{"path": "0", "coordinateTransformations": [{"type": "scale", "scale": [1, 1, 1]}]}]}]}"#,
    )
    .unwrap();
    let meta = format!(
        r#"{{"zarr_format": 2, "shape": [{}, {}, {}], "chunks": [{c}, {c}, {c}], "dtype": "<u2",
            "compressor": null, "fill_value": 0, "order": "C", "filters": null}}"#,
        dims[2], dims[1], dims[0]
    );
    std::fs::write(root.join("0/.zarray"), meta).unwrap();
    let n = dims.map(|d| d.div_ceil(c));
    for cz in 0..n[2] {
        for cy in 0..n[1] {
            for cx in 0..n[0] {
                // A v2 chunk is always whole (C order), also at the edges.
                let mut bytes = Vec::with_capacity((c * c * c * 2) as usize);
                for z in cz * c..(cz + 1) * c {
                    for y in cy * c..(cy + 1) * c {
                        for x in cx * c..(cx + 1) * c {
                            let v = (((x as i64 - 35).pow(2) + (y as i64 - 20).pow(2) + (z as i64 - 15).pow(2)) * 40)
                                .min(65535) as u16;
                            bytes.extend_from_slice(&(65535 - v).to_le_bytes());
                        }
                    }
                }
                std::fs::write(root.join(format!("0/{cz}.{cy}.{cx}")), bytes).unwrap();
            }
        }
    }
}

#[test]
fn info_says_what_is_read_and_what_is_computed() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("img.zarr");
    write_v2_store(&store);
    let out = ok(&["info", store.to_str().unwrap()], tmp.path());
    assert!(out.contains("read in place"), "{out}");
    assert!(
        out.contains("store '0'") && out.contains("computed from level 0"),
        "{out}"
    );
    let json = ok(&["info", store.to_str().unwrap(), "--json"], tmp.path());
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["in_place"], true);
    assert_eq!(v["levels"][1]["from"], "computed");
}

#[test]
fn a_missing_chunk_renders_and_a_short_one_fails_in_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("img.zarr");
    write_v2_store(&store);
    std::fs::remove_file(store.join("0/0.0.0")).unwrap();
    let png = tmp.path().join("a.png");
    ok(
        &[
            "render",
            store.to_str().unwrap(),
            "-o",
            png.to_str().unwrap(),
            "--lossless",
        ],
        tmp.path(),
    );
    assert!(png.is_file());
    // The chunk at the volume's centre, cut short: the frame that reads it fails.
    let chunk = store.join("0/0.1.2");
    let bytes = std::fs::read(&chunk).unwrap();
    std::fs::write(&chunk, &bytes[..bytes.len() / 3]).unwrap();
    let bad = tmp.path().join("b.png");
    let out = voxcast(
        &[
            "render",
            store.to_str().unwrap(),
            "-o",
            bad.to_str().unwrap(),
            "--lossless",
        ],
        tmp.path(),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("img.zarr") && err.contains("no image written"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(!bad.exists());
}

#[test]
fn a_plain_array_still_needs_converting() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("img.zarr");
    write_v2_store(&store);
    let array = store.join("0");
    let out = voxcast(
        &[
            "render",
            array.to_str().unwrap(),
            "-o",
            tmp.path().join("a.png").to_str().unwrap(),
        ],
        tmp.path(),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("convert it first"), "{err}");
}

/// The fixtures of `crates/io/fixtures/make_fixtures.py` (section `inplace`), or `None` with a
/// notice; under CI=true a missing fixture folder fails, unless the suite runs this test again
/// with the fixtures later (`VOXCAST_FIXTURES_LATER=1`, set by scripts/test.sh for its first
/// `cargo test`; scripts/ci/io.sh makes the fixtures and runs it).
fn fixtures() -> Option<PathBuf> {
    match std::env::var_os("VOXCAST_FIXTURES") {
        Some(d) => Some(PathBuf::from(d)),
        None => {
            let why = "VOXCAST_FIXTURES is unset: skipped the zarr-python in-place test (scripts/ci/io.sh runs it)";
            assert!(
                std::env::var("CI").as_deref() != Ok("true")
                    || std::env::var("VOXCAST_FIXTURES_LATER").as_deref() == Ok("1"),
                "not skipped under CI=true: {why}"
            );
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "{why}");
            None
        }
    }
}

fn psnr(a: &Path, b: &Path, cwd: &Path) -> f64 {
    let out = ok(&["compare", a.to_str().unwrap(), b.to_str().unwrap()], cwd);
    let word = out.split_whitespace().nth(1).unwrap_or_default();
    if word == "inf" {
        f64::INFINITY
    } else {
        word.parse()
            .unwrap_or_else(|_| panic!("cannot read a PSNR from {out:?}"))
    }
}

/// The issue's test: an OME-Zarr image with a real pyramid, written by zarr-python and
/// ome-zarr-py, rendered lossless in place is within 60 dB of rendering it converted (same
/// camera and transfer function).
#[test]
fn a_zarr_python_pyramid_renders_lossless_like_its_conversion() {
    let Some(dir) = fixtures() else { return };
    let list = std::fs::read_to_string(dir.join("in_place.json")).expect("in_place.json (make_fixtures.py inplace)");
    let cases: serde_json::Value = serde_json::from_str(&list).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let cases = cases.as_array().unwrap();
    assert!(!cases.is_empty());
    for c in cases {
        let (name, store) = (c["name"].as_str().unwrap(), dir.join(c["store"].as_str().unwrap()));
        let info = ok(&["info", store.to_str().unwrap()], tmp.path());
        assert!(info.contains("read in place"), "{name}: {info}");
        if c["halved_in_z"].as_bool() == Some(true) {
            // Levels 1 and 2 (factors 1, 2, 2 and 2, 4, 4) come from the store, halved along z.
            let halved = info
                .lines()
                .filter(|l| l.contains("store 's") && l.contains("halved along z"));
            assert_eq!(halved.count(), 2, "{name}: {info}");
            assert!(!info.contains("not used"), "{name}: {info}");
        }
        let ds = tmp.path().join(format!("{name}.vxc"));
        ok(
            &["convert", store.to_str().unwrap(), "-o", ds.to_str().unwrap()],
            tmp.path(),
        );
        let (direct, converted) = (
            tmp.path().join(format!("{name}-d.png")),
            tmp.path().join(format!("{name}-c.png")),
        );
        let args = ["--lossless", "--size", "160x120"];
        let render = |input: &Path, out: &Path| {
            let mut a = vec!["render", input.to_str().unwrap(), "-o", out.to_str().unwrap()];
            a.extend(args);
            ok(&a, tmp.path());
        };
        render(&store, &direct);
        render(&ds, &converted);
        let p = psnr(&converted, &direct, tmp.path());
        assert!(p >= 60.0, "{name}: in place vs converted {p} dB");
        // The same store from a real HTTP server: the identical image.
        let server = http_server::serve(store.parent().unwrap());
        let url = format!("{}/{}", server.url, store.file_name().unwrap().to_str().unwrap());
        let remote = tmp.path().join(format!("{name}-r.png"));
        let mut a = vec!["render", url.as_str(), "-o", remote.to_str().unwrap()];
        a.extend(args);
        ok(&a, tmp.path());
        assert_eq!(
            std::fs::read(&remote).unwrap(),
            std::fs::read(&direct).unwrap(),
            "{name}: over HTTP differs from the folder"
        );
    }
}

/// `voxcast view STORE` serves the image read in place: it opens the store, computes the
/// page's histogram from it (a read of one level), binds and prints its URL; the page's info
/// names the store and its grid.
#[test]
fn view_serves_a_store_in_place() {
    use std::io::{BufRead, BufReader, Read, Write};
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("img.zarr");
    write_v2_store(&store);
    // Stopped when the test ends, however it ends.
    struct Server(std::process::Child);
    impl Drop for Server {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut server = Server(
        std::process::Command::new(env!("CARGO_BIN_EXE_voxcast"))
            .args(["view", store.to_str().unwrap(), "--no-browser"])
            // The range cache off: never the real home's.
            .env("VOXCAST_CACHE_DIR", "")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let mut lines = BufReader::new(server.0.stdout.take().unwrap()).lines();
    let url = loop {
        let line = lines.next().expect("voxcast view ended before printing a URL").unwrap();
        if let Some(at) = line.find("http://") {
            break line[at..].trim().to_string();
        }
    };
    // http://127.0.0.1:PORT/?token=T: ask for /api/info with the token's cookie.
    let rest = &url["http://".len()..];
    let (addr, query) = rest.split_once('/').unwrap();
    let token = query.split("token=").nth(1).unwrap();
    let port = addr.rsplit(':').next().unwrap();
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(std::time::Duration::from_secs(20))).unwrap();
    write!(
        s,
        "GET /api/info HTTP/1.1\r\nHost: {addr}\r\nCookie: voxcast-token-{port}={token}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut reply = String::new();
    let _ = s.read_to_string(&mut reply);
    assert!(reply.starts_with("HTTP/1.1 200"), "{reply}");
    assert!(reply.contains(r#""name":"img.zarr""#), "{reply}");
    assert!(reply.contains(r#""dims":[70,40,30]"#), "{reply}");
}

/// `render URL` over a real HTTP server: the folder's image byte for byte, the requests in
/// `--stats`; a server that fails every chunk gives one line naming the URL, a nonzero exit
/// and no image, in bounded time; a URL with nothing there says so in one line.
#[test]
fn render_over_http_and_a_dead_server() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("img.zarr");
    write_v2_store(&store);
    let server = http_server::serve(tmp.path());
    let url = format!("{}/img.zarr", server.url);
    let (local, remote) = (tmp.path().join("l.png"), tmp.path().join("r.png"));
    ok(
        &[
            "render",
            store.to_str().unwrap(),
            "-o",
            local.to_str().unwrap(),
            "--size",
            "96x64",
        ],
        tmp.path(),
    );
    let out = voxcast(
        &[
            "render",
            &url,
            "-o",
            remote.to_str().unwrap(),
            "--size",
            "96x64",
            "--stats",
        ],
        tmp.path(),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert_eq!(std::fs::read(&remote).unwrap(), std::fs::read(&local).unwrap());
    assert!(err.contains("remote store:") && err.contains("requests"), "{err}");
    let info = ok(&["info", &url], tmp.path());
    assert!(info.contains("read in place"), "{info}");

    // Every request fails from now on: retried, then one line and no image.
    server.faults.fail_from.store(1, std::sync::atomic::Ordering::SeqCst);
    let dead = tmp.path().join("dead.png");
    let start = std::time::Instant::now();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_voxcast"))
        .args(["render", &url, "-o", dead.to_str().unwrap(), "--size", "96x64"])
        .env("VOXCAST_REMOTE_TRIES", "3")
        .env("VOXCAST_REMOTE_BACKOFF_MS", "10")
        .env("VOXCAST_CACHE_DIR", "")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && !dead.exists(), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("HTTP 500") && err.contains("3 tries"), "{err}");
    assert!(start.elapsed().as_secs() < 20, "{:?}", start.elapsed());

    // Nothing there.
    server.faults.fail_from.store(0, std::sync::atomic::Ordering::SeqCst);
    let out = voxcast(
        &[
            "render",
            &format!("{}/nothing.zarr", server.url),
            "-o",
            dead.to_str().unwrap(),
        ],
        tmp.path(),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && !dead.exists(), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}

/// A v2 image of 190 x 64 x 40 u16 in 16^3 uncompressed chunks: zeros for x < 140 (two of the
/// three 64^3 bricks across, and the computed level-1 brick over them), a noisy ramp beyond.
fn write_sparse_store(root: &Path) {
    let (dims, c) = ([190u64, 64, 40], 16u64);
    std::fs::create_dir_all(root.join("0")).unwrap();
    std::fs::write(root.join(".zgroup"), r#"{"zarr_format": 2}"#).unwrap();
    std::fs::write(
        root.join(".zattrs"),
        r#"{"multiscales": [{"version": "0.4", "axes": ["z", "y", "x"],
            "datasets": [{"path": "0", "coordinateTransformations": [{"type": "scale", "scale": [1, 1, 1]}]}]}]}"#,
    )
    .unwrap();
    let meta = format!(
        r#"{{"zarr_format": 2, "shape": [{}, {}, {}], "chunks": [{c}, {c}, {c}], "dtype": "<u2",
            "compressor": null, "fill_value": 0, "order": "C", "filters": null}}"#,
        dims[2], dims[1], dims[0]
    );
    std::fs::write(root.join("0/.zarray"), meta).unwrap();
    let n = dims.map(|d| d.div_ceil(c));
    for cz in 0..n[2] {
        for cy in 0..n[1] {
            for cx in 0..n[0] {
                let mut bytes = Vec::with_capacity((c * c * c * 2) as usize);
                for z in cz * c..(cz + 1) * c {
                    for y in cy * c..(cy + 1) * c {
                        for x in cx * c..(cx + 1) * c {
                            let v = if x < 140 {
                                0
                            } else {
                                ((x - 140) * 900 + (x * 31 + y * 17 + z * 7) % 97 * 40) as u16
                            };
                            bytes.extend_from_slice(&v.to_le_bytes());
                        }
                    }
                }
                std::fs::write(root.join(format!("0/{cz}.{cy}.{cx}")), bytes).unwrap();
            }
        }
    }
}

/// The number before `what` in the line of `text` that starts with `line`.
fn number_in(text: &str, line: &str, what: &str) -> u64 {
    let l = text
        .lines()
        .find(|l| l.starts_with(line))
        .unwrap_or_else(|| panic!("no line '{line}' in {text}"));
    let at = l.find(what).unwrap_or_else(|| panic!("no '{what}' in {l}"));
    let n = l[..at].split_whitespace().last().unwrap_or_default();
    n.parse().unwrap_or_else(|_| panic!("no number before '{what}' in {l}"))
}

/// Issue 20 item 2: with a transfer function transparent at 0, the first render of a store
/// learns its chunk ranges; a second render (a new process) takes them from the range cache,
/// skips the empty bricks and reads clearly fewer bytes, and its lossless image is the first's
/// and the converted dataset's, bit for bit. A range cache turned off (empty
/// VOXCAST_CACHE_DIR) learns nothing for the next run.
#[test]
fn a_second_render_skips_what_the_first_found_empty() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("img.zarr");
    write_sparse_store(&store);
    let tf = tmp.path().join("tf.txt");
    std::fs::write(&tf, "2\n0 1 1 1\n1 1 0.5 0\n3\n0 0\n0.05 0\n1 40\n").unwrap();
    let cache = tmp.path().join("cache");
    let env = [("VOXCAST_CACHE_DIR", cache.to_str().unwrap())];
    let render = |input: &Path, png: &str, env: &[(&str, &str)]| {
        let out = common::voxcast_env(
            &[
                "render",
                input.to_str().unwrap(),
                "-o",
                png,
                "--lossless",
                "--size",
                "96x72",
                "--tf",
                tf.to_str().unwrap(),
                "--stats",
            ],
            tmp.path(),
            env,
        );
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let (o, e) = (
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
        );
        format!("{o}{e}")
    };
    let cold = render(&store, "cold.png", &env);
    let warm = render(&store, "warm.png", &env);
    let read = |s: &str| number_in(s, "store read in place", "bytes of voxels read");
    let (r1, r2) = (read(&cold), read(&warm));
    assert_eq!(number_in(&cold, "chunk ranges", "known at open"), 0, "{cold}");
    assert!(number_in(&cold, "chunk ranges", "learned") > 0, "{cold}");
    assert!(number_in(&warm, "chunk ranges", "known at open") > 0, "{warm}");
    assert_eq!(number_in(&cold, "nodes skipped", "(empty"), 0, "{cold}");
    assert!(number_in(&warm, "nodes skipped", "(empty") > 0, "{warm}");
    assert!(r2 * 2 < r1, "warm read {r2} bytes, cold {r1}");
    let png = |n: &str| std::fs::read(tmp.path().join(n)).unwrap();
    assert_eq!(png("cold.png"), png("warm.png"));
    let ds = tmp.path().join("c.vxc");
    ok(
        &[
            "convert",
            store.to_str().unwrap(),
            "-o",
            ds.to_str().unwrap(),
            "--brick",
            "64",
        ],
        tmp.path(),
    );
    render(&ds, "converted.png", &[]);
    assert_eq!(png("cold.png"), png("converted.png"));
    // No cache: the next run knows nothing at open.
    let off = [("VOXCAST_CACHE_DIR", "")];
    let a = render(&store, "off1.png", &off);
    assert_eq!(number_in(&a, "chunk ranges", "known at open"), 0, "{a}");
    let b = render(&store, "off2.png", &off);
    assert_eq!(number_in(&b, "chunk ranges", "known at open"), 0, "{b}");
    assert_eq!(png("off2.png"), png("cold.png"));
}
