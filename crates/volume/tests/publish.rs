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

/// Kill the replacing conversion at the exchange, after it, and (on a filesystem without
/// exchange, simulated by failing renameat2 with EINVAL) at each of the two renames and after
/// them: the name always holds a verifying dataset (old or new), at once with the exchange and
/// after the next cleanup with the fallback, and that cleanup leaves nothing hidden behind.
#[test]
fn kills_at_every_rename_never_leave_the_name_without_a_dataset() {
    if !have("strace") {
        return;
    }
    let no_exchange = "inject=renameat2:error=EINVAL";
    // (strace injections, whether the name must verify before any cleanup)
    let cases: [(&[&str], bool); 5] = [
        (&["inject=renameat2:signal=SIGKILL:when=1"], true),
        (&["inject=fsync:signal=SIGKILL:when=4"], true),
        (&[no_exchange, "inject=rename:signal=SIGKILL:when=1"], true),
        (&[no_exchange, "inject=rename:signal=SIGKILL:when=2"], false),
        (&[no_exchange, "inject=fsync:signal=SIGKILL:when=4"], true),
    ];
    for (injections, at_once) in cases {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("d.vxc");
        convert(&volume(1000), &out, &opts(), &NoProgress).unwrap();
        let mut prefix = vec!["strace", "-f", "-qq", "-o", "/dev/null"];
        for inj in injections {
            prefix.extend(["-e", inj]);
        }
        let status = child_command(&prefix, &format!("convert {} 2000", out.display()))
            .stdout(Stdio::null())
            .status()
            .unwrap();
        assert!(!status.success(), "{injections:?}: the child was not killed");
        let before = verified_value(&out);
        if at_once {
            assert!(
                matches!(before, Some(1000 | 2000)),
                "{injections:?}: no verifying dataset at the name right after the kill ({:?})",
                hidden_entries(tmp.path())
            );
        }
        // The next conversion in the same folder, under another name, cleans up.
        convert(&volume(7), &tmp.path().join("other.vxc"), &opts(), &NoProgress).unwrap();
        let after = verified_value(&out);
        assert!(
            matches!(after, Some(1000 | 2000)),
            "{injections:?}: no verifying dataset at the name after cleanup ({:?})",
            hidden_entries(tmp.path())
        );
        if let Some(b) = before {
            assert_eq!(after, Some(b), "{injections:?}: cleanup changed the dataset");
        }
        assert_eq!(
            hidden_entries(tmp.path()),
            Vec::<String>::new(),
            "{injections:?}: leftovers"
        );
    }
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
