//! Issue 22 item 5: idle and half-sent connections cannot lock the viewer out, and an oversized
//! body is refused at once. The viewer runs in a child process (this binary, re-run with
//! `VOXCAST_VIEW_CHILD` set) whose open-file limit is 1,024, as in the report; this process
//! holds 1,100 connections that send only part of a request line, then asks with the token.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use voxcast_view::security::Token;
use voxcast_view::{Viewer, ViewerConfig};
use voxcast_volume::format::DType;
use voxcast_volume::generate::{Generator, Kind};

const TOKEN: &str = "0123456789abcdef0123456789abcdef0123456789abcdef";
const CHILD: &str = "VOXCAST_VIEW_CHILD";

/// The child's side: a viewer with at most 1,024 open files, until stdin closes.
#[test]
fn child_viewer() {
    if std::env::var(CHILD).is_err() {
        return;
    }
    let lim = libc::rlimit {
        rlim_cur: 1024,
        rlim_max: 1024,
    };
    // SAFETY: plain syscall with a valid in parameter.
    assert_eq!(unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &lim) }, 0);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ct");
    let source = Generator::new(Kind::Ct, [32, 32, 32], DType::U16, 3).unwrap();
    let opts = voxcast_volume::ConvertOptions {
        brick: 16,
        ..Default::default()
    };
    voxcast_volume::convert(&source, &out, &opts, &voxcast_volume::NoProgress).unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let config = ViewerConfig {
            token: Some(Token::from_string(TOKEN).unwrap()),
            ..Default::default()
        };
        let viewer = Viewer::start(&out, config).await.unwrap();
        println!("port {}", viewer.local_addr().port());
        std::io::stdout().flush().unwrap();
        viewer
            .serve(async {
                let _ = tokio::task::spawn_blocking(|| {
                    let mut s = String::new();
                    let _ = std::io::stdin().read_line(&mut s);
                })
                .await;
            })
            .await
            .unwrap();
    });
}

/// One request on a fresh connection; the status, or `None` without an answer in `wait`.
fn status(addr: SocketAddr, head: &str, body: &[u8], wait: Duration) -> Option<u16> {
    let mut s = TcpStream::connect_timeout(&addr, wait).ok()?;
    s.set_read_timeout(Some(wait)).unwrap();
    s.write_all(head.as_bytes()).ok()?;
    let _ = s.write_all(body);
    let mut buf = [0u8; 12];
    s.read_exact(&mut buf).ok()?;
    std::str::from_utf8(&buf[9..12]).ok()?.parse().ok()
}

#[test]
fn idle_connections_do_not_lock_out_an_authenticated_request() {
    let exe = std::env::current_exe().unwrap();
    let mut child = Command::new(exe)
        .args(["--exact", "child_viewer", "--nocapture", "--test-threads=1"])
        .env(CHILD, "1")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let port = BufReader::new(child.stdout.take().unwrap())
        .lines()
        .map_while(Result::ok)
        .find_map(|l| l.split("port ").nth(1).and_then(|p| p.trim().parse::<u16>().ok()))
        .expect("the child viewer did not start");
    let addr = SocketAddr::from(([127, 0, 0, 1], port));
    eprintln!("viewer on {addr}");
    // 1,100 connections that send part of a request line and then nothing.
    let mut idle = Vec::new();
    for _ in 0..1100 {
        if let Ok(mut s) = TcpStream::connect_timeout(&addr, Duration::from_secs(2)) {
            let _ = s.write_all(b"GET / HT");
            idle.push(s);
        }
    }
    eprintln!("{} idle connections open", idle.len());
    std::thread::sleep(Duration::from_millis(500));
    let t0 = Instant::now();
    let info = status(
        addr,
        &format!("GET /api/info HTTP/1.1\r\nHost: {addr}\r\nAuthorization: token {TOKEN}\r\nConnection: close\r\n\r\n"),
        b"",
        Duration::from_secs(5),
    );
    let answered_in = t0.elapsed();
    // A body declared as 100 GB with 3 bytes sent is refused at once, not waited for.
    let t1 = Instant::now();
    let huge = status(
        addr,
        &format!("POST /api/tf/parse HTTP/1.1\r\nHost: {addr}\r\nAuthorization: token {TOKEN}\r\nContent-Length: 100000000000\r\n\r\n"),
        b"abc",
        Duration::from_secs(5),
    );
    let refused_in = t1.elapsed();
    drop(child.stdin.take());
    let _ = child.kill();
    let _ = child.wait();
    drop(idle);
    assert_eq!(info, Some(200), "no answer within 5 s behind 1,100 idle connections");
    assert!(answered_in < Duration::from_secs(5), "{answered_in:?}");
    assert_eq!(huge, Some(413), "an oversized body was not refused ({refused_in:?})");
    assert!(refused_in < Duration::from_secs(2), "{refused_in:?}");
}
