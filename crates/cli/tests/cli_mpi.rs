//! `voxcast render --mpi` and `voxcast convert --mpi` under `mpirun --oversubscribe` (issue 18):
//! 1 to 4 ranks against the single-process render and conversion, and the faults (a rank killed
//! mid-frame or mid-conversion, a rank that hangs, a rank that cannot open the data or read the
//! input). Built only with `--features mpi`; without `mpirun` on the PATH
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
    // When a killed rank makes mpirun end the job, OpenMPI 4.1's output forwarding sometimes
    // drops what rank 0 wrote as it was ended (once in four CI runs in session 10: no voxcast
    // line at all, only mpirun's report; the conversion test below meets the same). Such a run
    // must still fail in bounded time with no image; it is retried, at most twice, and says so,
    // and one of the three must show the line.
    let mut tries = 0;
    let (out, took) = loop {
        let start = Instant::now();
        let out = mpirun(n, args, d, env);
        let took = start.elapsed();
        let err = String::from_utf8_lossy(&out.stderr);
        let lost = !err.lines().any(|l| l.starts_with("voxcast: error:")) && err.contains("exited on signal 9");
        tries += 1;
        if !lost || tries == 3 {
            break (out, took);
        }
        assert!(!out.status.success() && took < bound, "{env:?}: {err}");
        assert!(!d.join("par.png").exists(), "{env:?}: an image was written");
        eprintln!("{env:?}: mpirun kept no line of rank 0 (OpenMPI output forwarding); retrying");
    };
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

/// Every file of two dataset directories, byte for byte.
fn same_files(a: &Path, b: &Path) {
    let names = |d: &Path| {
        let mut v: Vec<_> = std::fs::read_dir(d).unwrap().map(|e| e.unwrap().file_name()).collect();
        v.sort();
        v
    };
    assert_eq!(names(a), names(b), "{} against {}", a.display(), b.display());
    for n in names(a) {
        let (x, y) = (std::fs::read(a.join(&n)).unwrap(), std::fs::read(b.join(&n)).unwrap());
        assert!(
            x == y,
            "{}: {n:?} differs ({} and {} bytes)",
            b.display(),
            x.len(),
            y.len()
        );
    }
}

#[test]
fn convert_on_one_to_four_ranks_writes_the_single_process_dataset() {
    if !have_mpirun() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(
        &["generate", "em", "--dims", "45,38,70", "--dtype", "u16", "-o", "em.raw"],
        d,
    );
    let inputs: [&[&str]; 2] = [
        &[
            "--generate",
            "ct",
            "--dims",
            "80,72,64",
            "--dtype",
            "u16",
            "--brick",
            "16",
        ],
        &["em.raw", "--dims", "45,38,70", "--dtype", "u16", "--brick", "16"],
    ];
    for (i, input) in inputs.iter().enumerate() {
        let one = format!("one{i}.vxc");
        ok(&[&["convert"], *input, &["-o", &one]].concat(), d);
        for n in 1..=4 {
            let par = format!("par{i}-{n}.vxc");
            let out = mpirun(
                n,
                &[
                    &["convert"],
                    *input,
                    &["--threads", "1", "--mpi", "--mpi-timeout", "60", "-o", &par],
                ]
                .concat(),
                d,
                &[],
            );
            assert!(
                out.status.success(),
                "{input:?} on {n} ranks: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(stdout.contains(&format!("ranks {n}")), "{stdout}");
            same_files(&d.join(&one), &d.join(&par));
        }
    }
}

#[test]
fn a_conversion_rank_that_dies_or_cannot_read_the_input_publishes_nothing() {
    if !have_mpirun() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(
        &["generate", "ct", "--dims", "60,50,40", "--dtype", "u8", "-o", "ct.raw"],
        d,
    );
    std::fs::write(d.join("short.raw"), vec![0u8; 1000]).unwrap();
    // An old dataset at the name, which every failed job must leave as it was.
    ok(
        &[
            "convert",
            "ct.raw",
            "--dims",
            "60,50,30",
            "--dtype",
            "u8",
            "--header-bytes",
            "30000",
            "-o",
            "out.vxc",
        ],
        d,
    );
    let snapshot = || -> Vec<Vec<u8>> {
        ["meta.vxm", "data.vxd"]
            .iter()
            .map(|f| std::fs::read(d.join("out.vxc").join(f)).unwrap())
            .collect()
    };
    let before = snapshot();
    let args = |input: &'static str| {
        [
            "convert",
            input,
            "--dims",
            "60,50,40",
            "--dtype",
            "u8",
            "--brick",
            "16",
            "--threads",
            "1",
            "--force",
            "--mpi",
            "--mpi-timeout",
            "5",
            "-o",
            "out.vxc",
        ]
    };
    let one_line = |out: &Output, expect: &[&str], took: Duration| {
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "the job succeeded");
        let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("voxcast: error:")).collect();
        assert_eq!(lines.len(), 1, "{err}");
        for e in expect {
            assert!(lines[0].contains(e), "'{}' does not mention {e}", lines[0]);
        }
        assert!(took < Duration::from_secs(30), "took {took:?}");
        assert!(snapshot() == before, "the old dataset changed");
    };
    // Killed after building its part of level 0: the launcher ends the job. OpenMPI 4.1's mpirun
    // now and then tears its output forwarding down before rank 0's line reaches it (about 1 run
    // in 8 on a loaded machine; render --mpi shows the same): every run must fail in bounded time
    // with at most that line and publish nothing, and one of three must show it.
    let mut shown = false;
    for _ in 0..3 {
        let start = Instant::now();
        let out = mpirun(3, &args("ct.raw"), d, &[("VOXCAST_MPI_FAULT", "die:1")]);
        let err = String::from_utf8_lossy(&out.stderr);
        if err.lines().any(|l| l.starts_with("voxcast: error:")) {
            one_line(&out, &["ended by its launcher", "nothing published"], start.elapsed());
            shown = true;
            break;
        }
        assert!(!out.status.success(), "the job succeeded");
        assert!(start.elapsed() < Duration::from_secs(30));
        assert!(snapshot() == before, "the old dataset changed");
    }
    assert!(shown, "rank 0 printed no line in three runs");
    // Rank 2 cannot read its input (MPMD: it gets a file too short for the dimensions).
    let start = Instant::now();
    let out = Command::new("mpirun")
        .args([
            "--oversubscribe",
            "--allow-run-as-root",
            "-np",
            "2",
            env!("CARGO_BIN_EXE_voxcast"),
        ])
        .args(args("ct.raw"))
        .args([":", "-np", "1", env!("CARGO_BIN_EXE_voxcast")])
        .args(args("short.raw"))
        .env("OMPI_MCA_btl", "self,vader")
        .current_dir(d)
        .output()
        .unwrap();
    one_line(&out, &["rank 2", "input is 1000 bytes"], start.elapsed());
    // What the killed job left (its staging directory) is cleaned by the next conversion there.
    ok(
        &[
            "convert", "ct.raw", "--dims", "60,50,40", "--dtype", "u8", "-o", "next.vxc",
        ],
        d,
    );
    let left: Vec<_> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

/// A `voxcast view` job started by `mpirun` (or alone with `n == 0`), its address and token read
/// from its first lines.
struct ViewJob {
    child: std::process::Child,
    addr: std::net::SocketAddr,
    token: String,
    stderr: std::thread::JoinHandle<String>,
}

fn view_job(n: usize, extra: &[&str], env: &[(&str, &str)], d: &Path) -> ViewJob {
    use std::io::{BufRead, BufReader, Read};
    use std::process::Stdio;
    let mut cmd = if n == 0 {
        Command::new(env!("CARGO_BIN_EXE_voxcast"))
    } else {
        let mut c = Command::new("mpirun");
        c.args(["--oversubscribe", "--allow-run-as-root", "-np", &n.to_string()])
            .arg(env!("CARGO_BIN_EXE_voxcast"))
            .env("OMPI_MCA_btl", "self,vader");
        c
    };
    let mut child = cmd
        .args(["view", "ct.vxc", "--no-browser", "--port", "0"])
        .args(extra)
        .envs(env.iter().copied())
        .env_remove("BROWSER")
        .current_dir(d)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cannot start the viewer");
    let mut err = child.stderr.take().unwrap();
    let stderr = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err.read_to_string(&mut s);
        s
    });
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let url = lines
        .by_ref()
        .map_while(Result::ok)
        .find_map(|l| l.trim().strip_prefix("http://").map(str::to_string))
        .expect("the viewer printed no URL");
    // Keep draining stdout so the viewer never blocks on a full pipe.
    std::thread::spawn(move || lines.for_each(drop));
    let (host, query) = url.split_once("/?token=").expect("URL with a token");
    ViewJob {
        child,
        addr: host.parse().unwrap(),
        token: query.to_string(),
        stderr,
    }
}

/// The final PNG frame a viewer client gets for one lossless request of `w` x `h`.
fn view_frame(job: &ViewJob, w: u32, h: u32) -> Result<Vec<u8>, String> {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    use tokio_tungstenite::tungstenite::http::HeaderValue;
    use tokio_tungstenite::tungstenite::Message;
    use voxcast_view::protocol::{ClientMessage, Controls, LodChoice, RenderRequest, TfPoints, View};
    let msg = ClientMessage::Render(RenderRequest {
        seq: 1,
        interactive: false,
        width: w,
        height: h,
        view: View::default(),
        settings: Controls {
            lod: LodChoice::Lossless,
            ..Controls::default()
        },
        tf: TfPoints::from_tf(&voxcast_render::TransferFunction::preset("bone").unwrap()),
        channels: Vec::new(),
    });
    let text = serde_json::to_string(&msg).unwrap();
    let addr = job.addr;
    let cookie = format!("{}={}", voxcast_view::security::cookie_name(addr.port()), job.token);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async move {
        let mut req = format!("ws://{addr}/ws").into_client_request().unwrap();
        req.headers_mut()
            .insert("Cookie", HeaderValue::from_str(&cookie).unwrap());
        req.headers_mut()
            .insert("Origin", HeaderValue::from_str(&format!("http://{addr}")).unwrap());
        let stream = tokio::net::TcpStream::connect(addr).await.map_err(|e| e.to_string())?;
        let (mut s, _) = tokio_tungstenite::client_async(req, stream)
            .await
            .map_err(|e| e.to_string())?;
        s.send(Message::text(text)).await.map_err(|e| e.to_string())?;
        let mut meta: Option<serde_json::Value> = None;
        loop {
            let m = tokio::time::timeout(Duration::from_secs(60), s.next())
                .await
                .map_err(|_| "no message in 60 s".to_string())?
                .ok_or("the viewer closed the socket")?
                .map_err(|e| e.to_string())?;
            match m {
                Message::Text(t) => {
                    let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                    if v["type"] != "frame" {
                        return Err(format!("the viewer answered {v}"));
                    }
                    meta = Some(v);
                }
                Message::Binary(b) if meta.as_ref().is_some_and(|v| v["final"] == true) => return Ok(b.to_vec()),
                Message::Binary(_) => meta = None,
                _ => {}
            }
        }
    })
}

/// Stop a viewer as Ctrl-C would, and return its exit status and stderr (within `bound`).
fn stop(mut job: ViewJob, bound: Duration) -> (std::process::ExitStatus, String) {
    // SAFETY: kill(2) on our own child's pid, which has not been waited for yet.
    unsafe { libc::kill(job.child.id() as libc::pid_t, libc::SIGINT) };
    let start = Instant::now();
    let status = loop {
        if let Some(s) = job.child.try_wait().unwrap() {
            break s;
        }
        if start.elapsed() > bound {
            let _ = job.child.kill();
            panic!("the viewer did not stop within {bound:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    (status, job.stderr.join().unwrap())
}

/// Issue 18 item 4: `voxcast view --mpi`. Two and three ranks draw the single-process viewer's
/// lossless frame (at the `render --mpi` threshold), after an idle spell longer than the timeout
/// (the keep-alives hold the job together); a rank killed, or hanging, mid-frame ends the job
/// with one line from rank 0 in bounded time.
#[test]
fn view_on_several_ranks_draws_the_single_process_frame_and_fails_cleanly() {
    if !have_mpirun() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    dataset(d);
    let alone = view_job(0, &[], &[], d);
    std::fs::write(d.join("one.png"), view_frame(&alone, 96, 64).unwrap()).unwrap();
    stop(alone, Duration::from_secs(20));
    let want = Image::read_png(&d.join("one.png")).unwrap();
    for n in [2, 3] {
        let job = view_job(n, &["--mpi", "--mpi-timeout", "2"], &[], d);
        std::thread::sleep(Duration::from_secs(5));
        std::fs::write(d.join("par.png"), view_frame(&job, 96, 64).unwrap()).unwrap();
        let got = Image::read_png(&d.join("par.png")).unwrap();
        let p = psnr(&want, &got).unwrap();
        eprintln!("view --mpi, {n} ranks: {p:.1} dB against one process");
        assert!(p >= 50.0, "view --mpi on {n} ranks: {p:.1} dB");
        let (status, err) = stop(job, Duration::from_secs(20));
        assert!(!status.success(), "{err}");
        let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("voxcast: error:")).collect();
        assert!(
            lines.len() <= 1 && lines.iter().all(|l| l.contains("viewer stopped")),
            "{err}"
        );
    }
    for (fault, expect) in [
        ("die:1", "ended by its launcher"),
        ("hang:1", "did not answer within 3 s"),
    ] {
        let start = Instant::now();
        let mut job = view_job(2, &["--mpi", "--mpi-timeout", "3"], &[("VOXCAST_MPI_FAULT", fault)], d);
        assert!(view_frame(&job, 64, 48).is_err(), "{fault}: a frame came back");
        let status = loop {
            if let Some(s) = job.child.try_wait().unwrap() {
                break s;
            }
            assert!(
                start.elapsed() < Duration::from_secs(40),
                "{fault}: the job is still up"
            );
            std::thread::sleep(Duration::from_millis(50));
        };
        let err = job.stderr.join().unwrap();
        assert!(!status.success(), "{fault}: {err}");
        let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("voxcast: error:")).collect();
        // OpenMPI 4.1 sometimes drops rank 0's last line when the launcher ends the job (see
        // `fails`): at most one line, and when there is one it names the cause.
        assert!(lines.len() <= 1, "{fault}: {err}");
        assert!(lines.iter().all(|l| l.contains(expect)), "{fault}: {err}");
        if fault == "hang:1" {
            assert_eq!(lines.len(), 1, "{fault}: {err}");
        }
    }
}
