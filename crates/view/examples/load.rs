//! Fairness measurement (issue 22 item 6): N clients against one viewer, each dragging (a moving
//! request every 50 ms for 2 s, each waited for) then standing still (a still request waited for
//! until its final frame), for a given time. Prints the median and p95 latency of moving and final
//! frames and the width moving frames were rendered at, first for one client alone (for SECONDS
//! / 3, the reference the goals are stated against), then for all of them, side by side in one
//! run, with the load average.
//! `cargo run --release -p voxcast-view --example load -- CLIENTS SECONDS [SIZE] [--staggered]`
//! [--dataset PATH] (`--staggered`: client k starts its first drag k/CLIENTS of a drag later, so
//! the clients do not all stop dragging at the same moment; by default they start together;
//! `--dataset`: an existing dataset instead of the generated CT).
//! (the viewer runs in this process on a generated 192^3 CT).

use futures_util::{SinkExt, StreamExt};
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;
use voxcast_render::TransferFunction;
use voxcast_view::protocol::{ClientMessage, Controls, RenderRequest, TfPoints, View};
use voxcast_view::security::Token;
use voxcast_view::{Viewer, ViewerConfig};

/// How long each drag lasts.
const DRAG: Duration = Duration::from_secs(2);

const TOKEN: &str = "0123456789abcdef0123456789abcdef0123456789abcdef";

fn request(seq: u64, interactive: bool, size: u32, azimuth: f64) -> String {
    serde_json::to_string(&ClientMessage::Render(RenderRequest {
        seq,
        interactive,
        width: size,
        height: size,
        view: View {
            azimuth,
            ..View::default()
        },
        settings: Controls::default(),
        tf: TfPoints::from_tf(&TransferFunction::preset("bone").unwrap()),
        channels: Vec::new(),
    }))
    .unwrap()
}

type Ws = tokio_tungstenite::WebSocketStream<tokio::net::TcpStream>;

/// Wait for the frame answering `seq` (final when `want_final`); its latency and width.
async fn wait(s: &mut Ws, seq: u64, want_final: bool, t0: Instant) -> Option<(f64, u64)> {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(120), s.next())
            .await
            .ok()??
            .ok()?;
        if let Message::Text(t) = m {
            let v: serde_json::Value = serde_json::from_str(t.as_str()).ok()?;
            if v["type"] == "frame" && v["seq"] == seq && (!want_final || v["final"] == true) {
                return Some((t0.elapsed().as_secs_f64(), v["width"].as_u64().unwrap_or(0)));
            }
        }
    }
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(((v.len() as f64 - 1.0) * p).round() as usize)
        .copied()
        .unwrap_or(f64::NAN)
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let args: Vec<String> = std::env::args().collect();
    let clients: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(8);
    let seconds: f64 = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(30.0);
    let size: u32 = args.get(3).and_then(|a| a.parse().ok()).unwrap_or(384);
    let staggered = args.iter().any(|a| a == "--staggered");
    let dir = tempfile::tempdir().unwrap();
    // `--dataset PATH`: an existing dataset instead of the generated CT.
    let out = match args.iter().position(|a| a == "--dataset") {
        Some(i) => std::path::PathBuf::from(&args[i + 1]),
        None => {
            let out = dir.path().join("ct");
            let src = voxcast_volume::generate::Generator::new(
                voxcast_volume::generate::Kind::Ct,
                [192, 192, 192],
                voxcast_volume::format::DType::U16,
                3,
            )
            .unwrap();
            voxcast_volume::convert(&src, &out, &Default::default(), &voxcast_volume::NoProgress).unwrap();
            out
        }
    };
    let config = ViewerConfig {
        token: Some(Token::from_string(TOKEN).unwrap()),
        max_sessions: clients + 1,
        ..Default::default()
    };
    let viewer = Viewer::start(&out, config).await.unwrap();
    let addr = viewer.local_addr();
    tokio::spawn(viewer.serve(std::future::pending()));
    println!("load average at start: {}", loadavg());
    for n in [1, clients] {
        let secs = if n == 1 { seconds / 3.0 } else { seconds };
        run(addr, n, secs, size, staggered).await;
    }
    println!("load average at end: {}", loadavg());
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .trim()
        .to_string()
}

/// `clients` clients for `seconds`; prints their latencies.
async fn run(addr: std::net::SocketAddr, clients: usize, seconds: f64, size: u32, staggered: bool) {
    let start = Instant::now();
    let end = start + Duration::from_secs_f64(seconds);
    let mut tasks = Vec::new();
    for c in 0..clients {
        tasks.push(tokio::spawn(async move {
            let mut req = format!("ws://{addr}/ws?token={TOKEN}").into_client_request().unwrap();
            req.headers_mut()
                .insert("Origin", format!("http://{addr}").parse().unwrap());
            let stream = tokio::net::TcpStream::connect(addr).await.unwrap();
            let (mut s, _) = tokio_tungstenite::client_async(req, stream).await.unwrap();
            let (mut moving, mut finals, mut widths) = (Vec::new(), Vec::new(), Vec::new());
            let mut seq = 0u64;
            let mut az = 10.0 * c as f64;
            if staggered {
                tokio::time::sleep(DRAG.mul_f64(c as f64 / clients as f64)).await;
            }
            while Instant::now() < end {
                let drag_end = Instant::now() + DRAG;
                while Instant::now() < drag_end {
                    seq += 1;
                    az += 2.0;
                    let t0 = Instant::now();
                    s.send(Message::Text(request(seq, true, size, az).into()))
                        .await
                        .unwrap();
                    if let Some((l, w)) = wait(&mut s, seq, false, t0).await {
                        moving.push(l);
                        widths.push(w as f64);
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                seq += 1;
                let t0 = Instant::now();
                s.send(Message::Text(request(seq, false, size, az).into()))
                    .await
                    .unwrap();
                if let Some((l, _)) = wait(&mut s, seq, true, t0).await {
                    finals.push((l, (t0 - start).as_secs_f64()));
                }
            }
            (moving, finals, widths)
        }));
    }
    let (mut moving, mut timed, mut widths) = (Vec::new(), Vec::new(), Vec::new());
    for t in tasks {
        let (m, f, w) = t.await.unwrap();
        moving.extend(m);
        timed.extend(f);
        widths.extend(w);
    }
    let mut finals: Vec<f64> = timed.iter().map(|(l, _)| *l).collect();
    // The slowest finals and when they were asked for (a burst shows as equal times).
    timed.sort_by(|a, b| b.0.total_cmp(&a.0));
    let slowest: Vec<String> = timed
        .iter()
        .take(6)
        .map(|(l, at)| format!("{:.0} ms at {at:.1} s", l * 1e3))
        .collect();
    println!(
        "{clients} clients{}, {size}^2, {seconds} s: moving frames n={} median {:.0} ms p95 {:.0} ms; final frames n={} median {:.0} ms p95 {:.0} ms max {:.0} ms",
        if staggered && clients > 1 { " (staggered)" } else { "" },
        moving.len(),
        pct(&mut moving, 0.5) * 1e3,
        pct(&mut moving, 0.95) * 1e3,
        finals.len(),
        pct(&mut finals, 0.5) * 1e3,
        pct(&mut finals, 0.95) * 1e3,
        pct(&mut finals, 1.0) * 1e3,
    );
    println!("  slowest finals: {}", slowest.join(", "));
    // What the moving latency costs in resolution: the width moving frames were rendered at.
    println!(
        "  moving frame width: median {:.0} px, 5th percentile {:.0} px (of {size})",
        pct(&mut widths, 0.5),
        pct(&mut widths, 0.05)
    );
}
