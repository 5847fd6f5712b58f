//! `voxcast render --mpi` under `mpirun --oversubscribe` (issue 18): 1 to 4 ranks against the
//! single-process render, and the faults (a rank killed mid-frame, a rank that hangs, a rank
//! that cannot open the data). Built only with `--features mpi`; without `mpirun` on the PATH
//! every test says "skipped", and fails under CI=true.
#![cfg(feature = "mpi")]

mod common;

use common::ok;
use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};
use voxcast_render::{psnr, Image};

fn have_mpirun() -> bool {
    let found = Command::new("mpirun")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !found {
        eprintln!("skipped: mpirun not found (install openmpi-bin)");
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "mpirun is required under CI=true"
        );
    }
    found
}

/// `mpirun -np N voxcast ARGS` in `cwd`, with `env`.
fn mpirun(n: usize, args: &[&str], cwd: &Path, env: &[(&str, &str)]) -> Output {
    Command::new("mpirun")
        .args([
            "--oversubscribe",
            "--allow-run-as-root",
            "-np",
            &n.to_string(),
            env!("CARGO_BIN_EXE_voxcast"),
        ])
        .args(args)
        .envs(env.iter().copied())
        // Shared memory and loopback only: the tests need no network.
        .env("OMPI_MCA_btl", "self,vader")
        .current_dir(cwd)
        .output()
        .expect("cannot run mpirun")
}

fn dataset(d: &Path) {
    ok(
        &[
            "convert",
            "--generate",
            "ct",
            "--dims",
            "80,72,64",
            "--dtype",
            "u16",
            "--brick",
            "16",
            "-o",
            "ct.vxc",
        ],
        d,
    );
}

#[test]
fn one_to_four_ranks_match_one_process() {
    if !have_mpirun() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    dataset(d);
    for (lod, floor) in [("--lossless", 50.0), ("--quality=1", 45.0)] {
        let base = ["render", "ct.vxc", "--size", "96,64", "--threads", "1", lod];
        ok(&[&base[..], &["-o", "one.png"]].concat(), d);
        let want = Image::read_png(&d.join("one.png")).unwrap();
        for n in 1..=4 {
            let out = mpirun(
                n,
                &[&base[..], &["--mpi", "--mpi-timeout", "60", "--stats", "-o", "par.png"]].concat(),
                d,
                &[],
            );
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(
                out.status.success(),
                "{n} ranks: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            assert!(stdout.contains(&format!("ranks           {n} (")), "{stdout}");
            let got = Image::read_png(&d.join("par.png")).unwrap();
            let p = psnr(&want, &got).unwrap();
            eprintln!("{lod}, {n} ranks: {p:.1} dB against one process");
            assert!(p >= floor, "{lod} on {n} ranks: {p:.1} dB");
        }
    }
}

/// The job fails with exit status non-zero, one `voxcast: error:` line mentioning `expect`, and
/// no image, within `bound`.
fn fails(n: usize, args: &[&str], env: &[(&str, &str)], d: &Path, expect: &str, bound: Duration) {
    let _ = std::fs::remove_file(d.join("par.png"));
    let start = Instant::now();
    let out = mpirun(n, args, d, env);
    let took = start.elapsed();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{env:?}: the job succeeded");
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("voxcast: error:")).collect();
    assert_eq!(lines.len(), 1, "{env:?}: {err}");
    assert!(
        lines[0].contains(expect),
        "{env:?}: '{}' does not mention {expect}",
        lines[0]
    );
    assert!(took < bound, "{env:?}: took {took:?}");
    assert!(!d.join("par.png").exists(), "{env:?}: an image was written");
}

#[test]
fn a_rank_that_dies_hangs_or_cannot_open_the_data_fails_the_job_in_bounded_time() {
    if !have_mpirun() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    dataset(d);
    let args = [
        "render",
        "ct.vxc",
        "--size",
        "64,48",
        "--threads",
        "1",
        "--mpi",
        "--mpi-timeout",
        "5",
        "-o",
        "par.png",
    ];
    // Killed mid-frame (after its part, before compositing): the launcher ends the job.
    fails(
        3,
        &args,
        &[("VOXCAST_MPI_FAULT", "die:1")],
        d,
        "ended by its launcher",
        Duration::from_secs(30),
    );
    // Hangs: its partner's step times out and rank 0 ends the job.
    fails(
        2,
        &args,
        &[("VOXCAST_MPI_FAULT", "hang:1")],
        d,
        "did not answer within 5 s",
        Duration::from_secs(30),
    );
    // Cannot open the data (MPMD: rank 2 gets another path).
    let start = Instant::now();
    let out = Command::new("mpirun")
        .args([
            "--oversubscribe",
            "--allow-run-as-root",
            "-np",
            "2",
            env!("CARGO_BIN_EXE_voxcast"),
        ])
        .args(args)
        .args([":", "-np", "1", env!("CARGO_BIN_EXE_voxcast")])
        .args([
            "render",
            "missing.vxc",
            "--size",
            "64,48",
            "--mpi",
            "--mpi-timeout",
            "5",
            "-o",
            "par.png",
        ])
        .env("OMPI_MCA_btl", "self,vader")
        .current_dir(d)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("voxcast: error:")).collect();
    assert_eq!(lines.len(), 1, "{err}");
    assert!(
        lines[0].contains("rank 2") && lines[0].contains("missing.vxc"),
        "{}",
        lines[0]
    );
    assert!(start.elapsed() < Duration::from_secs(30));
    assert!(!d.join("par.png").exists());
}
