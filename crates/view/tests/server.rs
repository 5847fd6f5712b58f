//! Server tests: authentication, Host and Origin checks, limits, and the frame protocol, against
//! a real server on a loopback port serving a small generated dataset.

use futures_util::{SinkExt, StreamExt};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::Duration;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::http::HeaderValue;
use tokio_tungstenite::tungstenite::Message;
use voxcast_render::TransferFunction;
use voxcast_view::protocol::{ClientMessage, Controls, RenderRequest, TfPoints, View};
use voxcast_view::security::{cookie_name, HostPolicy, Token};
use voxcast_view::{Viewer, ViewerConfig};
use voxcast_volume::format::DType;
use voxcast_volume::generate::{Generator, Kind};

const TOKEN: &str = "0123456789abcdef0123456789abcdef0123456789abcdef";

/// A 48^3 CT-like dataset with 16^3 bricks, made once per test binary.
fn dataset() -> PathBuf {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("ct");
        let source = Generator::new(Kind::Ct, [48, 48, 48], DType::U16, 3).unwrap();
        let opts = voxcast_volume::ConvertOptions {
            brick: 16,
            ..Default::default()
        };
        voxcast_volume::convert(&source, &out, &opts, &voxcast_volume::NoProgress).unwrap();
        (dir, out)
    })
    .1
    .clone()
}

/// The 48^3 CT and a 48^3 EM volume as the two channels of one dataset, made once.
fn two_channel_dataset() -> PathBuf {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("two");
        let ct = Generator::new(Kind::Ct, [48, 48, 48], DType::U16, 3).unwrap();
        let em = Generator::new(Kind::Em, [48, 48, 48], DType::U16, 5).unwrap();
        let opts = voxcast_volume::ConvertOptions {
            brick: 16,
            ..Default::default()
        };
        voxcast_volume::convert::convert_channels(&[&ct, &em], &out, &opts, &voxcast_volume::NoProgress).unwrap();
        (dir, out)
    })
    .1
    .clone()
}

/// Start a server on a free loopback port; returns its address and a shutdown handle.
async fn start(config: ViewerConfig) -> (SocketAddr, tokio::sync::oneshot::Sender<()>) {
    start_on(dataset(), config).await
}

/// [`start`] on the dataset at `path`.
async fn start_on(path: PathBuf, config: ViewerConfig) -> (SocketAddr, tokio::sync::oneshot::Sender<()>) {
    let config = ViewerConfig {
        token: Some(Token::from_string(TOKEN).unwrap()),
        ..config
    };
    let viewer = Viewer::start(path, config).await.unwrap();
    let addr = viewer.local_addr();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(viewer.serve(async {
        let _ = rx.await;
    }));
    (addr, tx)
}

struct Reply {
    status: u16,
    head: String,
    body: Vec<u8>,
}

/// One HTTP/1.1 request with exactly the given headers (so Host can be forged), read to close.
fn http(addr: SocketAddr, method: &str, path: &str, headers: &[(&str, String)], body: &[u8]) -> Reply {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    for (k, v) in headers {
        req += &format!("{k}: {v}\r\n");
    }
    req += "\r\n";
    s.write_all(req.as_bytes()).unwrap();
    // The server may answer (413) before reading the whole body and close; ignore write errors.
    let _ = s.write_all(body);
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    let split = raw.windows(4).position(|w| w == b"\r\n\r\n").expect("no HTTP header") + 4;
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let status = head[9..12].parse().unwrap();
    Reply {
        status,
        head,
        body: raw[split..].to_vec(),
    }
}

fn host(addr: SocketAddr) -> (&'static str, String) {
    ("Host", addr.to_string())
}

fn cookie(addr: SocketAddr) -> (&'static str, String) {
    ("Cookie", format!("{}={TOKEN}", cookie_name(addr.port())))
}

fn request(seq: u64, interactive: bool, w: u32, h: u32) -> String {
    let msg = ClientMessage::Render(RenderRequest {
        seq,
        interactive,
        width: w,
        height: h,
        view: View::default(),
        settings: Controls::default(),
        tf: TfPoints::from_tf(&TransferFunction::preset("bone").unwrap()),
        channels: Vec::new(),
    });
    serde_json::to_string(&msg).unwrap()
}

type Ws = tokio_tungstenite::WebSocketStream<tokio::net::TcpStream>;

/// Open a WebSocket with the given extra headers; `Err(status)` when the upgrade is refused.
async fn ws(addr: SocketAddr, path: &str, headers: &[(&str, String)]) -> Result<Ws, u16> {
    let mut req = format!("ws://{addr}{path}").into_client_request().unwrap();
    for (k, v) in headers {
        let name = tokio_tungstenite::tungstenite::http::HeaderName::from_bytes(k.as_bytes()).unwrap();
        req.headers_mut().insert(name, HeaderValue::from_str(v).unwrap());
    }
    let stream = tokio::net::TcpStream::connect(addr).await.unwrap();
    match tokio_tungstenite::client_async(req, stream).await {
        Ok((s, _)) => Ok(s),
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => Err(r.status().as_u16()),
        Err(e) => panic!("unexpected WebSocket error: {e}"),
    }
}

fn origin(addr: SocketAddr) -> (&'static str, String) {
    ("Origin", format!("http://{addr}"))
}

/// The next frame: its JSON description and image bytes.
async fn next_frame(s: &mut Ws) -> (serde_json::Value, Vec<u8>) {
    async fn next(s: &mut Ws) -> Option<Result<Message, tokio_tungstenite::tungstenite::Error>> {
        tokio::time::timeout(Duration::from_secs(60), s.next())
            .await
            .expect("no message in 60 s")
    }
    loop {
        match next(s).await.unwrap().unwrap() {
            Message::Text(t) => {
                let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                assert_eq!(v["type"], "frame", "unexpected message {v}");
                match next(s).await.unwrap().unwrap() {
                    Message::Binary(b) => return (v, b.to_vec()),
                    m => panic!("expected the frame's bytes, got {m:?}"),
                }
            }
            Message::Ping(_) | Message::Pong(_) => continue,
            m => panic!("unexpected message {m:?}"),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_without_the_token_get_401() {
    let (addr, _stop) = start(ViewerConfig::default()).await;
    tokio::task::spawn_blocking(move || {
        for path in ["/", "/app.js", "/style.css", "/api/info", "/ws", "/nonexistent"] {
            assert_eq!(http(addr, "GET", path, &[host(addr)], b"").status, 401, "{path}");
            let wrong = ("Cookie", format!("{}={}", cookie_name(addr.port()), "f".repeat(48)));
            assert_eq!(http(addr, "GET", path, &[host(addr), wrong], b"").status, 401, "{path}");
            let q = format!("{path}?token={}", &TOKEN[1..]);
            assert_eq!(http(addr, "GET", &q, &[host(addr)], b"").status, 401, "{path}");
        }
        // The cookie of another port's viewer does not open this one.
        let other = (
            "Cookie",
            format!("{}={TOKEN}", cookie_name(addr.port().wrapping_add(1))),
        );
        assert_eq!(http(addr, "GET", "/", &[host(addr), other], b"").status, 401);
    })
    .await
    .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_token_in_the_url_sets_a_cookie_that_opens_the_page() {
    let (addr, _stop) = start(ViewerConfig::default()).await;
    tokio::task::spawn_blocking(move || {
        let r = http(addr, "GET", &format!("/?token={TOKEN}"), &[host(addr)], b"");
        assert_eq!(r.status, 303);
        let head = r.head.to_ascii_lowercase();
        assert!(head.contains("location: /\r\n"), "{}", r.head);
        let expected = format!(
            "set-cookie: {}={TOKEN}; path=/; httponly; samesite=strict",
            cookie_name(addr.port())
        );
        assert!(head.contains(&expected), "{}", r.head);
        let page = http(addr, "GET", "/", &[host(addr), cookie(addr)], b"");
        assert_eq!(page.status, 200);
        let html = String::from_utf8(page.body).unwrap();
        assert!(html.contains("<title>Voxcast viewer</title>") && html.contains("/app.js"));
        assert!(page
            .head
            .to_ascii_lowercase()
            .contains("content-security-policy: default-src 'none'"));
        let js = http(addr, "GET", "/app.js", &[host(addr), cookie(addr)], b"");
        assert_eq!(js.status, 200);
        assert!(js.head.contains("text/javascript"));
        // The Authorization header works too, for programs.
        let auth = ("Authorization", format!("token {TOKEN}"));
        let info = http(addr, "GET", "/api/info", &[host(addr), auth], b"");
        assert_eq!(info.status, 200);
        let v: serde_json::Value = serde_json::from_slice(&info.body).unwrap();
        assert_eq!(v["dims"], serde_json::json!([48, 48, 48]));
        assert_eq!(v["dtype"], "u16");
        assert_eq!(v["name"], "ct");
        assert_eq!(v["histogram"]["counts"].as_array().unwrap().len(), 256);
        let total: u64 = v["histogram"]["counts"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c.as_u64().unwrap())
            .sum();
        assert_eq!(total, 48 * 48 * 48);
        assert!(v["presets"]["bone"]["sigma"].is_array());
    })
    .await
    .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foreign_host_names_get_403_unless_bound_elsewhere() {
    let (addr, _stop) = start(ViewerConfig::default()).await;
    let port = addr.port();
    tokio::task::spawn_blocking(move || {
        for bad in [
            format!("evil.example:{port}"),
            format!("127.0.0.1.nip.io:{port}"),
            "0.0.0.0".into(),
        ] {
            let r = http(
                addr,
                "GET",
                &format!("/?token={TOKEN}"),
                &[("Host", bad.clone()), cookie(addr)],
                b"",
            );
            assert_eq!(r.status, 403, "{bad}");
        }
        // No Host header at all.
        assert_eq!(http(addr, "GET", "/", &[cookie(addr)], b"").status, 403);
        for good in [
            format!("localhost:{port}"),
            format!("127.0.0.1:{port}"),
            format!("[::1]:{port}"),
        ] {
            assert_eq!(
                http(addr, "GET", "/", &[("Host", good.clone()), cookie(addr)], b"").status,
                200,
                "{good}"
            );
        }
    })
    .await
    .unwrap();
    // A server that was told to accept any host (what --bind 0.0.0.0 implies).
    let any = ViewerConfig {
        host_policy: Some(HostPolicy::Any),
        ..Default::default()
    };
    let (addr2, _stop2) = start(any).await;
    tokio::task::spawn_blocking(move || {
        let r = http(
            addr2,
            "GET",
            "/",
            &[("Host", "viewer.lab.example:8000".into()), cookie(addr2)],
            b"",
        );
        assert_eq!(r.status, 200);
        // ...but still not without the token.
        let r = http(addr2, "GET", "/", &[("Host", "viewer.lab.example:8000".into())], b"");
        assert_eq!(r.status, 401);
    })
    .await
    .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_upgrade_checks_token_and_origin() {
    let (addr, _stop) = start(ViewerConfig::default()).await;
    assert_eq!(ws(addr, "/ws", &[origin(addr)]).await.err(), Some(401));
    let evil = ("Origin", "http://evil.example".to_string());
    assert_eq!(ws(addr, "/ws", &[cookie(addr), evil]).await.err(), Some(403));
    let other_port = ("Origin", format!("http://127.0.0.1:{}", addr.port().wrapping_add(1)));
    assert_eq!(ws(addr, "/ws", &[cookie(addr), other_port]).await.err(), Some(403));
    let https = ("Origin", format!("https://{addr}"));
    assert_eq!(ws(addr, "/ws", &[cookie(addr), https]).await.err(), Some(403));
    // The right origin with the cookie, and the token in the URL, both work.
    let mut s = ws(addr, "/ws", &[cookie(addr), origin(addr)]).await.unwrap();
    s.close(None).await.unwrap();
    let s = ws(addr, &format!("/ws?token={TOKEN}"), &[origin(addr)]).await;
    assert!(s.is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_answer_requests_jpeg_while_moving_png_when_final() {
    let (addr, _stop) = start(ViewerConfig::default()).await;
    let mut s = ws(addr, "/ws", &[cookie(addr), origin(addr)]).await.unwrap();
    s.send(Message::text(request(1, false, 96, 64))).await.unwrap();
    let (meta, bytes) = next_frame(&mut s).await;
    assert_eq!(meta["seq"], 1);
    assert_eq!(meta["final"], true);
    assert_eq!(meta["format"], "png");
    assert_eq!((meta["width"].as_u64(), meta["height"].as_u64()), (Some(96), Some(64)));
    let img = image::load_from_memory(&bytes).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (96, 64));
    // The CT phantom is in view with the bone preset: not every pixel is background.
    assert!(img.pixels().any(|p| p.0 != [0, 0, 0]));
    assert!(meta["stats"]["samples"].as_u64().unwrap() > 0);
    assert!(meta["stats"]["levels"].as_array().is_some());
    assert_eq!(meta["bytes"].as_u64(), Some(bytes.len() as u64));

    s.send(Message::text(request(2, true, 96, 64))).await.unwrap();
    let (meta, bytes) = next_frame(&mut s).await;
    assert_eq!(meta["seq"], 2);
    assert_eq!(meta["final"], false);
    assert_eq!(meta["format"], "jpeg");
    assert_eq!(&bytes[..2], &[0xFF, 0xD8]);
    let w = meta["width"].as_u64().unwrap();
    assert!((1..=96).contains(&w));
}

/// The final frame answering `seq`, skipping previews.
async fn final_frame(s: &mut Ws, seq: u64) -> (serde_json::Value, Vec<u8>) {
    loop {
        let (meta, bytes) = next_frame(s).await;
        if meta["seq"] == seq && meta["final"] == true {
            return (meta, bytes);
        }
    }
}

/// Issue 21: a multichannel dataset lists its channels, and the page's channel controls reach
/// the renderer: the viewer's final frame equals `render_channels` (two visible channels) or
/// `render` of the one visible channel, pixel for pixel.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn channels_are_listed_and_composited_as_the_renderer_does() {
    use voxcast_view::protocol::{parse_message, ChannelControls};
    let path = two_channel_dataset();
    let (addr, _stop) = start_on(path.clone(), ViewerConfig::default()).await;
    let info = http(addr, "GET", "/api/info", &[host(addr), cookie(addr)], b"");
    assert_eq!(info.status, 200);
    let info: serde_json::Value = serde_json::from_slice(&info.body).unwrap();
    let channels = info["channels"].as_array().unwrap();
    assert_eq!(channels.len(), 2);
    for (i, c) in channels.iter().enumerate() {
        assert_eq!(c["index"], i);
        assert_eq!(c["histogram"]["counts"].as_array().unwrap().len(), 256);
        assert!(c["value_min"].as_f64().unwrap() <= c["value_max"].as_f64().unwrap());
    }
    let vols = voxcast_volume::TreeVolume::open_channels(&path, voxcast_volume::Access::Mmap).unwrap();
    let mut s = ws(addr, "/ws", &[cookie(addr), origin(addr)]).await.unwrap();
    let layer = |index: u32, visible: bool, preset: &str| ChannelControls {
        index,
        visible,
        tf: TfPoints::from_tf(&TransferFunction::preset(preset).unwrap()),
        range: None,
    };
    let cases = [
        vec![layer(0, true, "bone"), layer(1, true, "em")],
        vec![layer(0, false, "bone"), layer(1, true, "em")],
    ];
    let mut images = Vec::new();
    for (k, channels) in cases.into_iter().enumerate() {
        let seq = 10 + k as u64;
        let ClientMessage::Render(mut r) = serde_json::from_str(&request(seq, false, 64, 48)).unwrap();
        r.channels = channels;
        let text = serde_json::to_string(&ClientMessage::Render(r)).unwrap();
        s.send(Message::text(text.clone())).await.unwrap();
        let (meta, bytes) = final_frame(&mut s, seq).await;
        let got = image::load_from_memory(&bytes).unwrap().to_rgb8();
        // The same job straight through the renderer.
        let job = parse_message(&text, vols[0].geometry().level_count(), 2).unwrap();
        let want = if job.layers.len() > 1 {
            let layers: Vec<voxcast_render::Layer<'_>> = job
                .layers
                .iter()
                .map(|l| voxcast_render::Layer {
                    range: l.range,
                    ..voxcast_render::Layer::new(&vols[l.channel as usize], &l.tf)
                })
                .collect();
            voxcast_render::render_channels(&layers, &job.camera, &job.settings)
                .unwrap()
                .0
        } else {
            let c = job.layers[0].channel as usize;
            voxcast_render::render(&vols[c], &job.camera, &job.tf, &job.settings)
                .unwrap()
                .0
        };
        assert_eq!(got.as_raw(), &want.pixels, "case {k}: {meta}");
        assert!(got.pixels().any(|p| p.0 != [0, 0, 0]), "case {k} is empty");
        images.push(want.pixels);
    }
    assert_ne!(images[0], images[1], "hiding channel 0 changed nothing");
    // Every channel hidden: one clear error, and the session goes on.
    let ClientMessage::Render(mut r) = serde_json::from_str(&request(20, false, 64, 48)).unwrap();
    r.channels = vec![layer(0, false, "bone"), layer(1, false, "em")];
    s.send(Message::text(serde_json::to_string(&ClientMessage::Render(r)).unwrap()))
        .await
        .unwrap();
    let m = tokio::time::timeout(Duration::from_secs(30), s.next())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert!(m.to_text().unwrap().contains("no channel is visible"), "{m:?}");
    s.send(Message::text(request(21, false, 32, 32))).await.unwrap();
    final_frame(&mut s, 21).await;
}

/// Issue 21 item 2: `--overlay` adds a label dataset as one more layer of the list (named, marked
/// as labels), and the viewer's frame equals `render_channels` of the scan and the labels; an
/// overlay of another grid is refused before the server starts, in one line.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_label_overlay_is_a_layer_of_the_list() {
    use voxcast_view::protocol::{parse_message, ChannelControls};
    let dir = tempfile::tempdir().unwrap();
    let seg = dir.path().join("seg");
    let ids = Generator::new(Kind::Ct, [48, 48, 48], DType::U8, 9).unwrap();
    let opts = voxcast_volume::ConvertOptions {
        brick: 16,
        labels: true,
        ..Default::default()
    };
    voxcast_volume::convert(&ids, &seg, &opts, &voxcast_volume::NoProgress).unwrap();
    let config = ViewerConfig {
        overlays: vec![seg.clone()],
        ..Default::default()
    };
    let (addr, _stop) = start_on(dataset(), config).await;
    let info = http(addr, "GET", "/api/info", &[host(addr), cookie(addr)], b"");
    let info: serde_json::Value = serde_json::from_slice(&info.body).unwrap();
    let list = info["channels"].as_array().unwrap();
    assert_eq!(list.len(), 2, "{info}");
    assert_eq!(
        (list[0]["name"].as_str(), list[0]["labels"].as_bool()),
        (Some("channel 0"), Some(false))
    );
    assert_eq!(
        (list[1]["name"].as_str(), list[1]["labels"].as_bool()),
        (Some("seg"), Some(true))
    );

    let scan = voxcast_volume::TreeVolume::open(dataset()).unwrap();
    let labels = voxcast_volume::TreeVolume::open(&seg).unwrap();
    let mut s = ws(addr, "/ws", &[cookie(addr), origin(addr)]).await.unwrap();
    let ClientMessage::Render(mut r) = serde_json::from_str(&request(30, false, 64, 48)).unwrap();
    let bone = TfPoints::from_tf(&TransferFunction::preset("bone").unwrap());
    r.channels = (0..2)
        .map(|index| ChannelControls {
            index,
            visible: true,
            tf: bone.clone(),
            range: None,
        })
        .collect();
    let text = serde_json::to_string(&ClientMessage::Render(r)).unwrap();
    s.send(Message::text(text.clone())).await.unwrap();
    let (meta, bytes) = final_frame(&mut s, 30).await;
    let got = image::load_from_memory(&bytes).unwrap().to_rgb8();
    let job = parse_message(&text, scan.geometry().level_count(), 2).unwrap();
    let tf = &job.layers[0].tf;
    let want = voxcast_render::render_channels(
        &[
            voxcast_render::Layer::new(&scan, tf),
            voxcast_render::Layer::new(&labels, tf),
        ],
        &job.camera,
        &job.settings,
    )
    .unwrap()
    .0;
    assert_eq!(got.as_raw(), &want.pixels, "{meta}");
    let alone = voxcast_render::render_channels(&[voxcast_render::Layer::new(&scan, tf)], &job.camera, &job.settings)
        .unwrap()
        .0;
    assert_ne!(alone.pixels, want.pixels, "the labels show");

    // An overlay of another grid: one line, no server.
    let other = dir.path().join("other");
    let small = Generator::new(Kind::Ct, [32, 32, 32], DType::U8, 1).unwrap();
    voxcast_volume::convert(&small, &other, &opts, &voxcast_volume::NoProgress).unwrap();
    let config = ViewerConfig {
        overlays: vec![other],
        ..Default::default()
    };
    let err = Viewer::start(dataset(), config)
        .await
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("share the grid") && !err.contains('\n'), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_latest_request_wins_and_ends_in_its_final_frame() {
    let (addr, _stop) = start(ViewerConfig::default()).await;
    let mut s = ws(addr, "/ws", &[cookie(addr), origin(addr)]).await.unwrap();
    for seq in 1..=30 {
        s.send(Message::text(request(seq, seq < 30, 128, 96))).await.unwrap();
    }
    let mut seen = Vec::new();
    loop {
        let (meta, _) = next_frame(&mut s).await;
        let seq = meta["seq"].as_u64().unwrap();
        seen.push(seq);
        if meta["final"] == true {
            assert_eq!(seq, 30);
            break;
        }
    }
    // Sequence numbers never go backwards, and most stale requests were never rendered.
    assert!(seen.windows(2).all(|w| w[0] <= w[1]), "{seen:?}");
    assert!(seen.len() < 30, "{seen:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_messages_get_an_error_and_the_session_goes_on() {
    let (addr, _stop) = start(ViewerConfig::default()).await;
    let mut s = ws(addr, "/ws", &[cookie(addr), origin(addr)]).await.unwrap();
    s.send(Message::text(r#"{"type":"open","path":"/etc/passwd"}"#))
        .await
        .unwrap();
    // The server's first ping may arrive before the reply: skip pings.
    let m = loop {
        let m = tokio::time::timeout(Duration::from_secs(20), s.next())
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        if !matches!(m, Message::Ping(_) | Message::Pong(_)) {
            break m;
        }
    };
    let v: serde_json::Value = serde_json::from_str(m.to_text().unwrap()).unwrap();
    assert_eq!(v["type"], "error");
    s.send(Message::text(request(5, false, 32, 32))).await.unwrap();
    let (meta, _) = next_frame(&mut s).await;
    assert_eq!(meta["seq"], 5);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_messages_close_the_session() {
    let (addr, _stop) = start(ViewerConfig::default()).await;
    let mut s = ws(addr, "/ws", &[cookie(addr), origin(addr)]).await.unwrap();
    let huge = format!("{{\"type\":\"render\",\"pad\":\"{}\"}}", "x".repeat(200 * 1024));
    let _ = s.send(Message::text(huge)).await;
    let end = tokio::time::timeout(Duration::from_secs(20), async {
        loop {
            match s.next().await {
                None | Some(Err(_)) | Some(Ok(Message::Close(_))) => return,
                Some(Ok(_)) => continue,
            }
        }
    })
    .await;
    assert!(end.is_ok(), "the session stayed open after a 200 KiB message");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_are_capped_and_freed_on_close() {
    let config = ViewerConfig {
        max_sessions: 2,
        ..Default::default()
    };
    let (addr, _stop) = start(config).await;
    let h = [cookie(addr), origin(addr)];
    let a = ws(addr, "/ws", &h).await.unwrap();
    let mut b = ws(addr, "/ws", &h).await.unwrap();
    assert_eq!(ws(addr, "/ws", &h).await.err(), Some(503));
    drop(a); // vanishes without a close handshake
    b.close(None).await.unwrap();
    // Both slots come back once the server notices.
    let mut reopened = 0;
    for _ in 0..100 {
        tokio::time::sleep(Duration::from_millis(50)).await;
        if let Ok(s) = ws(addr, "/ws", &h).await {
            reopened += 1;
            std::mem::forget(s); // keep it open
            if reopened == 2 {
                break;
            }
        }
    }
    assert_eq!(reopened, 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_stops_reading_does_not_block_another() {
    let (addr, _stop) = start(ViewerConfig::default()).await;
    let h = [cookie(addr), origin(addr)];
    // The stalled client asks for many large final frames and never reads a byte.
    let mut stalled = ws(addr, "/ws", &h).await.unwrap();
    for seq in 1..=20 {
        stalled
            .send(Message::text(request(seq, false, 512, 512)))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut other = ws(addr, "/ws", &h).await.unwrap();
    for seq in 1..=3 {
        other.send(Message::text(request(seq, false, 64, 64))).await.unwrap();
        // A preview may come first; the final frame of this request ends it.
        loop {
            let (meta, _) = next_frame(&mut other).await;
            assert_eq!(meta["seq"], seq);
            if meta["final"] == true {
                break;
            }
        }
    }
    drop(stalled);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn transfer_function_files_round_trip_and_bodies_are_capped() {
    let (addr, _stop) = start(ViewerConfig::default()).await;
    tokio::task::spawn_blocking(move || {
        let h = [host(addr), cookie(addr)];
        let text = "2\n0 0 0 0\n1 1 0.5 0.25\n3\n0 0\n0.5 10\n1 20\n";
        let r = http(addr, "POST", "/api/tf/parse", &h, text.as_bytes());
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
        let pts: TfPoints = serde_json::from_slice(&r.body).unwrap();
        assert_eq!(pts.colors, vec![[0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.5, 0.25]]);
        assert_eq!(pts.sigma, vec![[0.0, 0.0], [0.5, 10.0], [1.0, 20.0]]);
        let body = serde_json::to_vec(&pts).unwrap();
        let r = http(addr, "POST", "/api/tf/export?format=text", &h, &body);
        assert_eq!(r.status, 200);
        let back = TransferFunction::parse_text(std::str::from_utf8(&r.body).unwrap()).unwrap();
        assert_eq!(TfPoints::from_tf(&back), pts);
        let r = http(addr, "POST", "/api/tf/export?format=paraview", &h, &body);
        assert_eq!(r.status, 200);
        let r2 = http(addr, "POST", "/api/tf/parse", &h, &r.body);
        assert_eq!(r2.status, 200);
        let pv: TfPoints = serde_json::from_slice(&r2.body).unwrap();
        assert_eq!(pv.range, Some([0.0, 65535.0]));
        assert_eq!(pv.colors, pts.colors);
        // Errors are reported, not crashed on.
        let r = http(addr, "POST", "/api/tf/parse", &h, b"3\n0 0 0");
        assert_eq!(r.status, 400);
        assert!(String::from_utf8_lossy(&r.body).contains("error"));
        assert_eq!(http(addr, "POST", "/api/tf/export?format=exe", &h, &body).status, 400);
        // Bodies over 1 MiB are refused.
        let big = vec![b' '; 2 << 20];
        assert_eq!(http(addr, "POST", "/api/tf/parse", &h, &big).status, 413);
    })
    .await
    .unwrap();
}

/// Issue 22 item 9: refusals (401, 403, 413) carry the same security headers as the page.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refusals_carry_the_security_headers() {
    let (addr, _stop) = start(ViewerConfig::default()).await;
    tokio::task::spawn_blocking(move || {
        let auth = ("Authorization", format!("token {TOKEN}"));
        let replies = [
            http(addr, "GET", "/", &[host(addr)], b""),
            http(addr, "GET", "/", &[("Host", "evil.example".to_string())], b""),
            http(
                addr,
                "POST",
                "/api/tf/parse",
                &[host(addr), auth],
                &vec![b'x'; (1 << 20) + 1],
            ),
        ];
        for (r, want) in replies.iter().zip([401, 403, 413]) {
            assert_eq!(r.status, want);
            let head = r.head.to_ascii_lowercase();
            for h in [
                "content-security-policy",
                "x-content-type-options: nosniff",
                "x-frame-options: deny",
                "referrer-policy",
            ] {
                assert!(head.contains(h), "{want} lacks {h}: {}", r.head);
            }
        }
    })
    .await
    .unwrap();
}
