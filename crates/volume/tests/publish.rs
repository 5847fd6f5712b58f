//! Issue 22, items 1 and 2: replacing a dataset is atomic under kills at every rename, and
//! cleanup decides a writer is dead by its lock, not by looking its PID up in this namespace.
//!
//! The kills are real: the conversion runs in a child process (this test binary, re-run with
//! `VOXCAST_PUBLISH_CHILD` set) under `strace`, which delivers SIGKILL at a chosen syscall.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use voxcast_volume::{convert, ConvertOptions, MemorySource, NoProgress, Progress, TreeVolume};

const CHILD: &str = "VOXCAST_PUBLISH_CHILD";
const DIMS: [u64; 3] = [40, 36, 20];

/// A tool the test needs: present, or "skipped" out loud (and a failure under CI=true).
fn have(tool: &str) -> bool {
    let ok = Command::new(tool)
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "{tool} is required under CI"
        );
        eprintln!("skipped: {tool} is not installed");
    }
    ok
}

fn volume(value: u16) -> MemorySource {
    let voxels: Vec<u16> = (0..DIMS.iter().product::<u64>())
        .map(|i| value.wrapping_add((i % 97) as u16))
        .collect();
    MemorySource::from_voxels(DIMS, &voxels)
}

fn opts() -> ConvertOptions {
    ConvertOptions {
        brick: 16,
        force: true,
        threads: Some(2),
        ..Default::default()
    }
}

/// The value the dataset at `dir` was made from, after checking every checksum.
fn verified_value(dir: &Path) -> Option<u16> {
    let vol = TreeVolume::open(dir).ok()?;
    vol.verify(&|_| {}).ok()?;
    Some(vol.sample::<u16>(0, [0.0, 0.0, 0.0]) as u16)
}

/// Blocks in the first poll until stdin closes, so a parent can act while the conversion runs.
struct Pause(std::sync::Once);
impl Progress for Pause {
    fn cancelled(&self) -> bool {
        self.0.call_once(|| {
            println!("ready");
            std::io::stdout().flush().unwrap();
            let mut line = String::new();
            let _ = std::io::stdin().read_line(&mut line);
        });
        false
    }
}

/// The child's side: `convert DIR VALUE` or `pause DIR VALUE` (waits for the parent mid-way).
#[test]
fn child() {
    let Ok(spec) = std::env::var(CHILD) else { return };
    let mut it = spec.split(' ');
    let (mode, dir, value) = (it.next().unwrap(), it.next().unwrap(), it.next().unwrap());
    let src = volume(value.parse().unwrap());
    let result = match mode {
        "pause" => convert(&src, Path::new(dir), &opts(), &Pause(std::sync::Once::new())),
        _ => convert(&src, Path::new(dir), &opts(), &NoProgress),
    };
    if let Err(e) = result {
        println!("failed: {e}");
        std::process::exit(3);
    }
    println!("done");
}

fn child_command(prefix: &[&str], spec: &str) -> Command {
    let exe = std::env::current_exe().unwrap();
    let mut cmd = Command::new(prefix.first().copied().unwrap_or(exe.to_str().unwrap()));
    if !prefix.is_empty() {
        cmd.args(&prefix[1..]).arg(&exe);
    }
    cmd.args(["--exact", "child", "--nocapture", "--test-threads=1"])
        .env(CHILD, spec);
    cmd
}

fn hidden_entries(parent: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(parent)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    v.sort();
    v
}

/// What a dataset directory holds: its two files, or a `current` link and one generation.
fn layout(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            if n.starts_with(".gen-") {
                ".gen-*".to_string()
            } else {
                n
            }
        })
        .collect();
    v.sort();
    v
}

const NO_EXCHANGE: &str = "inject=renameat2:error=EINVAL";

/// Run the child conversion of `value` into `out` under strace with `injections`.
fn convert_under_strace(injections: &[&str], out: &Path, value: u16) -> bool {
    let mut prefix = vec!["strace", "-f", "-qq", "-o", "/dev/null"];
    for inj in injections {
        prefix.extend(["-e", inj]);
    }
    child_command(&prefix, &format!("convert {} {value}", out.display()))
        .stdout(Stdio::null())
        .status()
        .unwrap()
        .success()
}

/// Kill the replacing conversion at the exchange, after it, and (on a filesystem without
/// exchange, simulated by failing renameat2 with EINVAL) at each step of the generation switch:
/// the move of the new dataset into the old one's folder, the link, its rename into place, the
/// deletion of the old files, an fsync. The name holds a verifying dataset (old or new) at every
/// instant, and the next cleanup leaves nothing hidden behind, in the parent or in the dataset.
#[test]
fn kills_at_every_rename_never_leave_the_name_without_a_dataset() {
    if !have("strace") {
        return;
    }
    // (injections, the dataset the name must hold right after the kill: None = old or new)
    let cases: [(&[&str], Option<u16>); 7] = [
        (&["inject=renameat2:signal=SIGKILL:when=1"], Some(1000)),
        (&["inject=fsync:signal=SIGKILL:when=4"], None),
        (&[NO_EXCHANGE, "inject=rename:signal=SIGKILL:when=1"], Some(1000)),
        (
            &[NO_EXCHANGE, "inject=symlink,symlinkat:signal=SIGKILL:when=1"],
            Some(1000),
        ),
        (&[NO_EXCHANGE, "inject=rename:signal=SIGKILL:when=2"], Some(1000)),
        (
            &[NO_EXCHANGE, "inject=unlink,unlinkat:signal=SIGKILL:when=1"],
            Some(2000),
        ),
        (&[NO_EXCHANGE, "inject=fsync:signal=SIGKILL:when=4"], None),
    ];
    let two_files = vec!["data.vxd".to_string(), "meta.vxm".to_string()];
    let generation = vec![".gen-*".to_string(), "current".to_string()];
    for (injections, expected) in cases {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("d.vxc");
        convert(&volume(1000), &out, &opts(), &NoProgress).unwrap();
        assert!(
            !convert_under_strace(injections, &out, 2000),
            "{injections:?}: the child was not killed"
        );
        let before = verified_value(&out);
        assert!(
            matches!(before, Some(1000 | 2000)) && (expected.is_none() || before == expected),
            "{injections:?}: {before:?} at the name right after the kill, not {expected:?} ({:?}, {:?})",
            hidden_entries(tmp.path()),
            layout(&out)
        );
        // The next conversion in the same folder, under another name, cleans up.
        convert(&volume(7), &tmp.path().join("other.vxc"), &opts(), &NoProgress).unwrap();
        let after = verified_value(&out);
        assert_eq!(after, before, "{injections:?}: cleanup changed the dataset");
        assert_eq!(
            hidden_entries(tmp.path()),
            Vec::<String>::new(),
            "{injections:?}: leftovers"
        );
        let inside = layout(&out);
        assert!(
            inside == two_files || inside == generation,
            "{injections:?}: leftovers in the dataset: {inside:?}"
        );
    }
}

/// Without exchange, replacing twice leaves the newest dataset behind one `current` link and one
/// generation, and a replacement with exchange afterwards goes back to the two plain files.
#[test]
fn replacing_without_exchange_keeps_one_generation() {
    if !have("strace") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("g.vxc");
    convert(&volume(1000), &out, &opts(), &NoProgress).unwrap();
    for value in [2000, 3000] {
        assert!(convert_under_strace(&[NO_EXCHANGE], &out, value), "conversion failed");
        assert_eq!(verified_value(&out), Some(value));
        assert_eq!(layout(&out), vec![".gen-*".to_string(), "current".to_string()]);
        assert_eq!(hidden_entries(tmp.path()), Vec::<String>::new());
    }
    convert(&volume(4000), &out, &opts(), &NoProgress).unwrap();
    assert_eq!(verified_value(&out), Some(4000));
    assert_eq!(layout(&out), vec!["data.vxd".to_string(), "meta.vxm".to_string()]);
}

/// A conversion running in another PID namespace (as in a container) keeps its staging folder
/// while a conversion here cleans up the same parent, and then completes.
#[test]
fn cleanup_spares_a_live_writer_in_another_pid_namespace() {
    if !have("unshare") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ns.vxc");
    // Inside the namespace, burn PIDs until the writer gets one that names no process out here
    // (so a PID lookup from here would call it dead).
    let free_pid = (500u32..).find(|p| !Path::new(&format!("/proc/{p}")).exists()).unwrap();
    let exe = std::env::current_exe().unwrap();
    let mut cmd = Command::new("unshare");
    cmd.args(["--user", "--map-root-user", "--pid", "--fork", "sh", "-c"])
        .arg(format!(
            r#"while :; do /bin/true & p=$!; wait; [ "$p" -ge {} ] && break; done; "$@""#,
            free_pid - 1
        ))
        .arg("sh")
        .arg(&exe)
        .args(["--exact", "child", "--nocapture", "--test-threads=1"])
        .env(CHILD, format!("pause {} 3000", out.display()))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped());
    let mut child = match cmd.spawn() {
        Ok(c) => c,
        Err(e) => panic!("unshare: {e}"),
    };
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    // The test harness prints its own lines first.
    let mut seen = Vec::new();
    for line in lines.by_ref().map_while(Result::ok) {
        let ready = line.contains("ready");
        seen.push(line);
        if ready {
            break;
        }
    }
    let first = seen.join(" | ");
    if !first.contains("ready") {
        let _ = child.wait();
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "unshare gave no namespace: {first}"
        );
        eprintln!("skipped: no user+PID namespace here ({first})");
        return;
    }
    let staging: Vec<PathBuf> = hidden_entries(tmp.path())
        .into_iter()
        .filter(|n| n.contains("voxcast-tmp"))
        .map(|n| tmp.path().join(n))
        .collect();
    assert_eq!(staging.len(), 1, "{:?}", hidden_entries(tmp.path()));
    let name = staging[0].file_name().unwrap().to_string_lossy().into_owned();
    assert!(
        name.contains(&format!("-{free_pid}-")),
        "the writer did not get PID {free_pid} in its namespace: {name}"
    );
    assert!(
        !Path::new(&format!("/proc/{free_pid}")).exists(),
        "PID {free_pid} appeared here"
    );
    // Clean up from here: another conversion into the same folder.
    convert(&volume(5), &tmp.path().join("here.vxc"), &opts(), &NoProgress).unwrap();
    assert!(staging[0].is_dir(), "the live writer's staging folder was deleted");
    drop(child.stdin.take());
    let rest: Vec<String> = lines.map_while(Result::ok).collect();
    let status = child.wait().unwrap();
    assert!(status.success(), "the writer in the other namespace failed: {rest:?}");
    assert_eq!(verified_value(&out), Some(3000));
}
