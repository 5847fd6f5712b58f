//! The HTTP and WebSocket server (axum on tokio).
//!
//! Every route goes through the guard middleware: the Host check (403), then the token (401). The page is
//! served from strings compiled into the binary; the only dataset is the one the server was
//! started with, so no request can name a file.

use crate::histogram::{histogram, histogram_level, Histogram, MAX_HISTOGRAM_VOXELS};
use crate::protocol::{parse_message, TfPoints, MAX_MESSAGE_BYTES};
use crate::schedule::Scheduler;
use crate::security::{cookie_name, cookie_value, host_allowed, origin_allowed, query_value, HostPolicy, Token};
use crate::session::{run_worker, Mailbox, Outgoing, Volumes};
use crate::{ViewError, ViewerConfig};
use axum::body::Bytes;
use axum::extract::ws::{Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;
use voxcast_render::{value_range, RenderSettings, TransferFunction, PRESETS};
use voxcast_volume::TreeVolume;

const INDEX_HTML: &str = include_str!("../web/index.html");
const APP_JS: &str = include_str!("../web/app.js");
const STYLE_CSS: &str = include_str!("../web/style.css");

/// Largest HTTP request body (transfer-function files).
pub const MAX_BODY_BYTES: usize = 1 << 20;
/// A session whose client sent nothing (not even a pong) for this long is closed.
pub const IDLE_TIMEOUT: Duration = Duration::from_secs(90);
/// Interval of the server's pings.
pub const PING_INTERVAL: Duration = Duration::from_secs(20);
/// A single WebSocket send that takes longer than this ends the session (vanished client).
pub const SEND_TIMEOUT: Duration = Duration::from_secs(30);
/// A request (headers, then body and answer) that takes longer than this is dropped: slow or
/// idle clients cannot hold connections.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);

/// What the page learns about the dataset (`GET /api/info`).
#[derive(Debug, Clone, Serialize)]
pub struct Info {
    /// The dataset directory's last path component (the page never sees a full path).
    pub name: String,
    /// Level-0 voxels per axis.
    pub dims: [u64; 3],
    /// Voxel type.
    pub dtype: String,
    /// Brick edge.
    pub brick: u64,
    /// Levels in the pyramid.
    pub levels: usize,
    /// Voxel spacing.
    pub spacing: [f64; 3],
    /// Finite level-0 value range.
    pub value_min: f64,
    /// Finite level-0 value range.
    pub value_max: f64,
    /// The value range mapped to TF keys 0..1 by default.
    pub default_range: [f64; 2],
    /// Stored bricks and data bytes.
    pub stored_bricks: u64,
    /// Bytes of the data file.
    pub data_bytes: u64,
    /// Histogram over `default_range`.
    pub histogram: Histogram,
    /// Built-in transfer functions.
    pub presets: BTreeMap<String, TfPoints>,
    /// Cores available to the renderer.
    pub cores: usize,
    /// The renderer's instruction set.
    pub isa: String,
    /// A multichannel dataset's channels (empty for one channel: the fields above describe it).
    pub channels: Vec<ChannelInfo>,
}

/// One layer of the page's channel list: a channel of the dataset, or an overlay.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelInfo {
    /// Its place in the list (the protocol's channel number): the dataset's channels first, then
    /// the overlays.
    pub index: u32,
    /// What the list shows: `channel C`, or the overlay's folder name.
    pub name: String,
    /// A label volume: coloured by id (stable colours), its TF not used.
    pub labels: bool,
    /// The channel's finite level-0 value range.
    pub value_min: f64,
    /// The channel's finite level-0 value range.
    pub value_max: f64,
    /// The value range its TF keys map to by default.
    pub default_range: [f64; 2],
    /// Histogram over `default_range`.
    pub histogram: Histogram,
    /// Its default transfer function (a ramp of the channel's default colour).
    pub tf: TfPoints,
}

/// Shared server state.
pub struct AppState {
    /// The dataset: every channel, in order (one for a single-channel dataset).
    pub volumes: Volumes,
    /// Configuration.
    pub config: ViewerConfig,
    /// The token.
    pub token: Token,
    /// The port the server listens on (names the cookie).
    pub port: u16,
    /// Dataset description, computed once.
    pub info: Info,
    /// Open WebSocket sessions (counted until their render worker ends).
    pub sessions: AtomicUsize,
    /// Admits every session's render passes, fairly.
    pub scheduler: Arc<Scheduler>,
}

impl AppState {
    /// Build the state: computes the histograms (a bounded read of one level per channel).
    /// `volumes` are the channels of one dataset in order, at least one.
    pub fn new(volumes: Vec<TreeVolume>, name: String, config: ViewerConfig, token: Token, port: u16) -> AppState {
        let volume = &volumes[0];
        let h = volume.header();
        let default_tf = TransferFunction::preset("gray").expect("built-in preset");
        let range = value_range(
            &RenderSettings::default(),
            &default_tf,
            h.dtype,
            (h.value_min, h.value_max),
        );
        let level = histogram_level(volume, MAX_HISTOGRAM_VOXELS);
        let info = Info {
            name,
            dims: h.dims,
            dtype: h.dtype.to_string(),
            brick: h.brick,
            levels: volume.geometry().level_count(),
            spacing: h.spacing,
            value_min: h.value_min,
            value_max: h.value_max,
            default_range: range,
            stored_bricks: h.stored_bricks,
            data_bytes: h.data_bytes,
            histogram: histogram(volume, level, range[0], range[1], 256),
            presets: PRESETS
                .iter()
                .filter_map(|p| Some((p.to_string(), TfPoints::from_tf(&TransferFunction::preset(p)?))))
                .collect(),
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            isa: voxcast_render::Isa::detect().name().to_string(),
            channels: if volumes.len() > 1 {
                let overlays = &config.overlays;
                let main = volumes.len() - overlays.len();
                volumes
                    .iter()
                    .enumerate()
                    .map(|(k, v)| {
                        let name = match k.checked_sub(main) {
                            None => format!("channel {k}"),
                            Some(o) => overlays[o]
                                .file_name()
                                .map_or_else(|| format!("overlay {}", o + 1), |n| n.to_string_lossy().into_owned()),
                        };
                        // One channel under overlays keeps the single-channel default TF.
                        let tf = if main == 1 && k == 0 {
                            TransferFunction::preset("bone").expect("built-in preset")
                        } else {
                            voxcast_render::channels::default_tf(k)
                        };
                        channel_info(v, k as u32, name, tf)
                    })
                    .collect()
            } else {
                Vec::new()
            },
        };
        AppState {
            volumes: Arc::new(std::sync::RwLock::new(volumes)),
            config,
            token,
            port,
            info,
            sessions: AtomicUsize::new(0),
            scheduler: Arc::new(Scheduler::default()),
        }
    }
}

fn channel_info(vol: &TreeVolume, index: u32, name: String, tf: TransferFunction) -> ChannelInfo {
    let (lo, hi) = vol.value_range();
    let range = value_range(&RenderSettings::default(), &tf, vol.header().dtype, (lo, hi));
    let level = histogram_level(vol, MAX_HISTOGRAM_VOXELS);
    ChannelInfo {
        index,
        name,
        labels: vol.header().labels,
        value_min: lo,
        value_max: hi,
        default_range: range,
        histogram: histogram(vol, level, range[0], range[1], 256),
        tf: TfPoints::from_tf(&tf),
    }
}

/// The router with every route and the guard.
pub fn router(state: Arc<AppState>) -> Router {
    Router::new()
        .route("/", get(index))
        .route(
            "/app.js",
            get(|| async { asset(APP_JS, "text/javascript; charset=utf-8") }),
        )
        .route(
            "/style.css",
            get(|| async { asset(STYLE_CSS, "text/css; charset=utf-8") }),
        )
        // The page names no icon (`data:,`), yet a browser may still ask for one (seen once in
        // the browser test, as a 404 in the console): an empty answer, not an error.
        .route("/favicon.ico", get(|| async { StatusCode::NO_CONTENT }))
        .route("/api/info", get(info))
        .route("/api/tf/parse", post(tf_parse))
        .route("/api/tf/export", post(tf_export))
        .route("/ws", get(ws))
        .layer(axum::extract::DefaultBodyLimit::max(MAX_BODY_BYTES))
        .layer(middleware::from_fn_with_state(state.clone(), guard))
        .with_state(state)
}

fn plain(status: StatusCode, text: &str) -> Response {
    (
        status,
        [(header::CONTENT_TYPE, "text/plain; charset=utf-8")],
        text.to_string(),
    )
        .into_response()
}

/// Host check, token check, body size, a time limit, and security headers on every response
/// (refusals included).
async fn guard(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let host = req
        .headers()
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .map(str::to_string);
    let mut resp = check(&st, req, next).await;
    let h = resp.headers_mut();
    let csp = format!(
        "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; \
         connect-src 'self' ws://{}; frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
        host.unwrap_or_default()
    );
    if let Ok(v) = HeaderValue::from_str(&csp) {
        h.insert(header::CONTENT_SECURITY_POLICY, v);
    }
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    h.insert(header::REFERRER_POLICY, HeaderValue::from_static("no-referrer"));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    resp
}

async fn check(st: &AppState, req: Request, next: Next) -> Response {
    let headers = req.headers();
    let host = headers
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .map(str::to_string);
    if !host_allowed(
        st.config.host_policy.unwrap_or(HostPolicy::LoopbackOnly),
        host.as_deref(),
    ) {
        return plain(
            StatusCode::FORBIDDEN,
            "403: this viewer answers only to loopback host names (start it with --bind to allow others)\n",
        );
    }
    let from_query = req
        .uri()
        .query()
        .and_then(|q| query_value(q, "token"))
        .map(str::to_string);
    let name = cookie_name(st.port);
    let from_cookie = headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .find_map(|c| cookie_value(c, &name).map(str::to_string));
    let from_header = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("token "))
        .map(str::to_string);
    let query_ok = from_query.as_deref().is_some_and(|t| st.token.matches(t));
    let ok = query_ok || [from_cookie, from_header].iter().flatten().any(|t| st.token.matches(t));
    if !ok {
        return plain(
            StatusCode::UNAUTHORIZED,
            "401: open the URL with ?token= that `voxcast view` printed\n",
        );
    }
    // First page load with the token in the URL: set the cookie and drop the token from the
    // address bar (and from history).
    if query_ok && req.method() == Method::GET && req.uri().path() == "/" {
        let cookie = format!("{name}={}; Path=/; HttpOnly; SameSite=Strict", st.token.as_str());
        let mut r = StatusCode::SEE_OTHER.into_response();
        r.headers_mut().insert(header::LOCATION, HeaderValue::from_static("/"));
        if let Ok(v) = HeaderValue::from_str(&cookie) {
            r.headers_mut().insert(header::SET_COOKIE, v);
        }
        return r;
    }
    // A declared body over the limit is refused before any of it is read.
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > MAX_BODY_BYTES as u64) {
        let mut r = plain(
            StatusCode::PAYLOAD_TOO_LARGE,
            &format!("413: request bodies are limited to {MAX_BODY_BYTES} bytes\n"),
        );
        r.headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
        return r;
    }
    // Reading the body and answering must finish in time (a WebSocket upgrade answers at once).
    match tokio::time::timeout(REQUEST_TIMEOUT, next.run(req)).await {
        Ok(r) => r,
        Err(_) => {
            let mut r = plain(StatusCode::REQUEST_TIMEOUT, "408: the request took too long\n");
            r.headers_mut()
                .insert(header::CONNECTION, HeaderValue::from_static("close"));
            r
        }
    }
}

fn asset(body: &'static str, ctype: &'static str) -> Response {
    ([(header::CONTENT_TYPE, ctype)], body).into_response()
}

async fn index() -> Response {
    asset(INDEX_HTML, "text/html; charset=utf-8")
}

async fn info(State(st): State<Arc<AppState>>) -> Response {
    axum::Json(&st.info).into_response()
}

#[derive(Serialize)]
struct ErrorBody {
    error: String,
}

fn bad_request(msg: String) -> Response {
    (StatusCode::BAD_REQUEST, axum::Json(ErrorBody { error: msg })).into_response()
}

/// Parse a transfer-function file (the thesis's text format or ParaView JSON) into points.
async fn tf_parse(body: Bytes) -> Response {
    let Ok(text) = std::str::from_utf8(&body) else {
        return bad_request("the file is not UTF-8 text".into());
    };
    let t = text.trim_start();
    let parsed = if t.starts_with('[') || t.starts_with('{') {
        TransferFunction::parse_paraview(text)
    } else {
        TransferFunction::parse_text(text)
    };
    match parsed {
        Ok(tf) => axum::Json(TfPoints::from_tf(&tf)).into_response(),
        Err(e) => bad_request(e.to_string()),
    }
}

#[derive(Deserialize)]
struct ExportQuery {
    format: String,
}

/// Write points as a file: `?format=text` (thesis) or `?format=paraview`.
async fn tf_export(State(st): State<Arc<AppState>>, Query(q): Query<ExportQuery>, body: Bytes) -> Response {
    let pts: TfPoints = match serde_json::from_slice(&body) {
        Ok(p) => p,
        Err(e) => return bad_request(format!("not a transfer function: {e}")),
    };
    if let Err(e) = pts.to_tf() {
        return bad_request(e.to_string());
    }
    match q.format.as_str() {
        "text" => asset_owned(pts.to_text(), "text/plain; charset=utf-8"),
        "paraview" => {
            let range = pts.range.unwrap_or(st.info.default_range);
            asset_owned(pts.to_paraview("voxcast", range), "application/json")
        }
        f => bad_request(format!("unknown format '{f}' (text or paraview)")),
    }
}

fn asset_owned(body: String, ctype: &'static str) -> Response {
    ([(header::CONTENT_TYPE, ctype)], body).into_response()
}

/// Counts a session while it lives.
struct SessionSlot(Arc<AppState>);

impl Drop for SessionSlot {
    fn drop(&mut self) {
        self.0.sessions.fetch_sub(1, Ordering::SeqCst);
    }
}

/// The WebSocket upgrade: Origin check, then the session cap.
async fn ws(State(st): State<Arc<AppState>>, headers: HeaderMap, upgrade: WebSocketUpgrade) -> Response {
    let origin = headers.get(header::ORIGIN).and_then(|v| v.to_str().ok());
    let host = headers.get(header::HOST).and_then(|v| v.to_str().ok());
    if !origin_allowed(origin, host) {
        return plain(StatusCode::FORBIDDEN, "403: WebSocket from another origin\n");
    }
    let max = st.config.max_sessions;
    let taken = st
        .sessions
        .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| (n < max).then_some(n + 1));
    if taken.is_err() {
        return plain(
            StatusCode::SERVICE_UNAVAILABLE,
            "503: too many viewer sessions are open\n",
        );
    }
    let slot = SessionSlot(st.clone());
    upgrade
        .max_message_size(MAX_MESSAGE_BYTES)
        .max_frame_size(MAX_MESSAGE_BYTES)
        .on_upgrade(move |socket| session(socket, slot))
}

async fn send(socket: &mut WebSocket, msg: Message) -> bool {
    matches!(tokio::time::timeout(SEND_TIMEOUT, socket.send(msg)).await, Ok(Ok(())))
}

fn error_json(message: &str) -> Utf8Bytes {
    serde_json::json!({"type": "error", "message": message})
        .to_string()
        .into()
}

/// One WebSocket session: requests in, frames out, until either side goes away.
async fn session(mut socket: WebSocket, slot: SessionSlot) {
    let st = slot.0.clone();
    let mailbox = Arc::new(Mailbox::default());
    let (tx, mut rx) = tokio::sync::watch::channel::<Option<Arc<Outgoing>>>(None);
    // The worker owns the slot: the session counts against the cap until its last pass ends.
    let worker = {
        let (vol, mb, sc) = (st.volumes.clone(), mailbox.clone(), st.scheduler.clone());
        let source = st.config.frames.clone();
        std::thread::Builder::new()
            .name("voxcast-view-session".into())
            .spawn(move || run_worker(vol, source, mb, tx, sc, slot))
    };
    if worker.is_err() {
        let _ = send(&mut socket, Message::Text(error_json("cannot start a render worker"))).await;
        return;
    }
    let (levels, channel_count) = {
        let v = st.volumes.read().unwrap_or_else(|e| e.into_inner());
        (v[0].geometry().level_count(), v.len() as u32)
    };
    let mut ping = tokio::time::interval(PING_INTERVAL);
    let mut last_heard = tokio::time::Instant::now();
    loop {
        tokio::select! {
            msg = socket.recv() => {
                last_heard = tokio::time::Instant::now();
                match msg {
                    Some(Ok(Message::Text(text))) => match parse_message(text.as_str(), levels, channel_count) {
                        Ok(job) => mailbox.post(job),
                        Err(e) => {
                            if !send(&mut socket, Message::Text(error_json(&e.to_string()))).await {
                                break;
                            }
                        }
                    },
                    Some(Ok(Message::Binary(_))) => {
                        let _ = send(&mut socket, Message::Text(error_json("binary messages are not accepted"))).await;
                        break;
                    }
                    Some(Ok(Message::Ping(_) | Message::Pong(_))) => {}
                    Some(Ok(Message::Close(_))) | Some(Err(_)) | None => break,
                }
            }
            changed = rx.changed() => {
                if changed.is_err() {
                    break;
                }
                let out = rx.borrow_and_update().clone();
                let ok = match out.as_deref() {
                    Some(Outgoing::Frame { meta, bytes, .. }) => {
                        send(&mut socket, Message::Text(meta.clone().into())).await
                            && send(&mut socket, Message::Binary(bytes.clone().into())).await
                    }
                    Some(Outgoing::Error(e)) => send(&mut socket, Message::Text(error_json(e))).await,
                    None => true,
                };
                if !ok {
                    break;
                }
            }
            _ = ping.tick() => {
                if last_heard.elapsed() > IDLE_TIMEOUT || !send(&mut socket, Message::Ping(Bytes::new())).await {
                    break;
                }
            }
        }
    }
    // Closing the mailbox ends the worker after its current pass; it then frees the slot.
    mailbox.close();
}

/// Bind the listener (the port may be 0 for any free port).
pub async fn bind(addr: SocketAddr) -> Result<tokio::net::TcpListener, ViewError> {
    tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| ViewError::Bind { addr, source: e })
}

/// A policy for a bind address: loopback binds accept only loopback Host names.
pub fn default_policy(addr: &SocketAddr) -> HostPolicy {
    if addr.ip().is_loopback() {
        HostPolicy::LoopbackOnly
    } else {
        HostPolicy::Any
    }
}

/// One open connection: requests in flight on it, and the signal that closes it.
type ConnEntry = (Arc<AtomicUsize>, Arc<tokio::sync::Notify>);

/// The open HTTP connections: how many, and which are idle (between requests, or still sending
/// their first request's headers) in the order they were accepted, so the oldest idle one can
/// make room for a new one.
#[derive(Default)]
struct Connections {
    /// id -> (requests in flight on it, its eviction signal).
    open: std::sync::Mutex<BTreeMap<u64, ConnEntry>>,
    next_id: std::sync::atomic::AtomicU64,
}

impl Connections {
    /// Register a connection when there is room, evicting the oldest idle one at the cap;
    /// `None` when every open connection is busy.
    fn admit(&self, cap: usize) -> Option<(u64, Arc<AtomicUsize>, Arc<tokio::sync::Notify>)> {
        let mut open = self.open.lock().unwrap_or_else(|e| e.into_inner());
        if open.len() >= cap {
            let oldest_idle = open
                .iter()
                .find(|(_, (busy, _))| busy.load(Ordering::SeqCst) == 0)
                .map(|(id, _)| *id)?;
            if let Some((_, evict)) = open.remove(&oldest_idle) {
                evict.notify_one();
            }
        }
        let id = self.next_id.fetch_add(1, Ordering::SeqCst);
        let entry = (Arc::new(AtomicUsize::new(0)), Arc::new(tokio::sync::Notify::new()));
        open.insert(id, entry.clone());
        Some((id, entry.0, entry.1))
    }

    fn remove(&self, id: u64) {
        self.open.lock().unwrap_or_else(|e| e.into_inner()).remove(&id);
    }
}

/// Raise the soft limit on open files to the hard one and return it.
fn raise_file_limit() -> u64 {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: plain syscalls with a valid out/in parameter.
    unsafe {
        if libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) != 0 {
            return 1024;
        }
        if lim.rlim_cur < lim.rlim_max {
            let raised = libc::rlimit {
                rlim_cur: lim.rlim_max,
                rlim_max: lim.rlim_max,
            };
            if libc::setrlimit(libc::RLIMIT_NOFILE, &raised) == 0 {
                lim = raised;
            }
        }
    }
    lim.rlim_cur
}

/// Most HTTP connections held at once: half the open-file limit less a reserve for the dataset,
/// WebSocket sessions and the runtime, between 16 and 1,024.
pub fn max_connections() -> usize {
    let limit = raise_file_limit();
    (limit.saturating_sub(128) / 2).clamp(16, 1024) as usize
}

/// Serve `app` on `listener` until `shutdown`: HTTP/1.1 with WebSocket upgrades, at most
/// `max_conns` connections (a new one evicts the oldest idle one at the cap, so idle or
/// half-sent connections cannot lock real clients out), and request headers that must arrive
/// within `header_timeout`.
pub async fn serve_connections(
    listener: tokio::net::TcpListener,
    app: Router,
    max_conns: usize,
    header_timeout: Duration,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ViewError> {
    use hyper_util::rt::{TokioIo, TokioTimer};
    use tower::ServiceExt;
    let conns = Arc::new(Connections::default());
    tokio::pin!(shutdown);
    loop {
        let accepted = tokio::select! {
            _ = &mut shutdown => return Ok(()),
            a = listener.accept() => a,
        };
        let stream = match accepted {
            Ok((s, _)) => s,
            // Out of descriptors or a connection reset before accept: wait a little, go on.
            Err(_) => {
                tokio::time::sleep(Duration::from_millis(20)).await;
                continue;
            }
        };
        let Some((id, busy, evict)) = conns.admit(max_conns) else {
            drop(stream); // every connection is mid-request: refuse this one
            continue;
        };
        let (app, conns) = (app.clone(), conns.clone());
        tokio::spawn(async move {
            let service = hyper::service::service_fn(move |req: hyper::Request<hyper::body::Incoming>| {
                let (app, busy) = (app.clone(), busy.clone());
                busy.fetch_add(1, Ordering::SeqCst);
                async move {
                    let r = app.oneshot(req.map(axum::body::Body::new)).await;
                    busy.fetch_sub(1, Ordering::SeqCst);
                    r
                }
            });
            let conn = hyper::server::conn::http1::Builder::new()
                .timer(TokioTimer::new())
                .header_read_timeout(header_timeout)
                .serve_connection(TokioIo::new(stream), service)
                .with_upgrades();
            tokio::pin!(conn);
            tokio::select! {
                _ = conn.as_mut() => {}
                _ = evict.notified() => {
                    conn.as_mut().graceful_shutdown();
                    let _ = tokio::time::timeout(Duration::from_secs(1), conn.as_mut()).await;
                }
            }
            conns.remove(id);
        });
    }
}
