//! A real HTTP/1.1 server over a folder, for the remote-store tests (std only): GET with
//! `Range` (206), HEAD, 404, one request per connection. It can fail on purpose: answer 500,
//! drop the connection unanswered, or stop answering, for the first few requests or from some
//! request on, and it counts what it was asked.
#![allow(dead_code)]

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// What the server does wrong, and when.
#[derive(Default)]
pub struct Faults {
    /// Answer 500 to this many requests, then serve normally.
    pub fail_first: AtomicU64,
    /// Close this many connections without an answer, then serve normally.
    pub drop_first: AtomicU64,
    /// From the request with this number on (counting from 1), answer 500 (0: never).
    pub fail_from: AtomicU64,
    /// Accept connections and never answer.
    pub hang: AtomicBool,
    /// Wait this long before each answer (added latency), in milliseconds.
    pub delay_ms: AtomicU64,
}

/// A running server; it stops when dropped.
pub struct Server {
    pub url: String,
    pub faults: Arc<Faults>,
    /// Requests received (every method, every answer).
    pub requests: Arc<AtomicU64>,
    /// The paths of the GETs answered 200 or 206, in order.
    pub gets: Arc<Mutex<Vec<String>>>,
    /// Every request's method and path (`GET img.zarr/0/1.2.3`), in order, whatever the answer.
    pub asked: Arc<Mutex<Vec<String>>>,
    stop: Arc<AtomicBool>,
    addr: std::net::SocketAddr,
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        // Wake the accept loop.
        let _ = TcpStream::connect(self.addr);
    }
}

/// Serve `root` at `http://127.0.0.1:PORT/`.
pub fn serve(root: &Path) -> Server {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let (faults, requests, gets, asked, stop) = (
        Arc::new(Faults::default()),
        Arc::new(AtomicU64::new(0)),
        Arc::new(Mutex::new(Vec::new())),
        Arc::new(Mutex::new(Vec::new())),
        Arc::new(AtomicBool::new(false)),
    );
    let root = root.to_path_buf();
    let (f, r, g, a, s) = (
        faults.clone(),
        requests.clone(),
        gets.clone(),
        asked.clone(),
        stop.clone(),
    );
    std::thread::spawn(move || {
        for conn in listener.incoming() {
            if s.load(Ordering::SeqCst) {
                break;
            }
            let Ok(conn) = conn else { continue };
            let (root, f, r, g, a) = (root.clone(), f.clone(), r.clone(), g.clone(), a.clone());
            std::thread::spawn(move || answer(conn, &root, &f, &r, (&g, &a)));
        }
    });
    Server {
        url: format!("http://{addr}"),
        faults,
        requests,
        gets,
        asked,
        stop,
        addr,
    }
}

fn take_one(n: &AtomicU64) -> bool {
    n.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |v| v.checked_sub(1))
        .is_ok()
}

type Log<'a> = (&'a Mutex<Vec<String>>, &'a Mutex<Vec<String>>);

fn answer(mut conn: TcpStream, root: &Path, f: &Faults, count: &AtomicU64, (gets, asked): Log<'_>) {
    let _ = conn.set_read_timeout(Some(Duration::from_secs(10)));
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") && head.len() < 16 << 10 {
        match conn.read(&mut b) {
            Ok(1) => head.push(b[0]),
            _ => return,
        }
    }
    let n = count.fetch_add(1, Ordering::SeqCst) + 1;
    if f.hang.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_secs(60));
        return;
    }
    if take_one(&f.drop_first) {
        return; // closed unanswered
    }
    let delay = f.delay_ms.load(Ordering::SeqCst);
    if delay > 0 {
        std::thread::sleep(Duration::from_millis(delay));
    }
    let text = String::from_utf8_lossy(&head).into_owned();
    let mut lines = text.split("\r\n");
    let mut first = lines.next().unwrap_or("").split(' ');
    let (method, target) = (first.next().unwrap_or(""), first.next().unwrap_or("/"));
    asked
        .lock()
        .unwrap()
        .push(format!("{method} {}", target.trim_start_matches('/')));
    let range = lines
        .filter_map(|l| l.split_once(':'))
        .find(|(k, _)| k.trim().eq_ignore_ascii_case("range"))
        .map(|(_, v)| v.trim().to_string());
    let fail_from = f.fail_from.load(Ordering::SeqCst);
    if take_one(&f.fail_first) || (fail_from > 0 && n >= fail_from) {
        let _ = conn.write_all(b"HTTP/1.1 500 Internal Server Error\r\nContent-Length: 0\r\nConnection: close\r\n\r\n");
        return;
    }
    let path = target.trim_start_matches('/');
    let file = (!path.split('/').any(|c| c == ".." || c.is_empty() && !path.is_empty()))
        .then(|| root.join(path))
        .filter(|p| p.is_file());
    let Some(file) = file else {
        let _ = conn.write_all(b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n");
        return;
    };
    let body = std::fs::read(&file).unwrap_or_default();
    let len = body.len() as u64;
    let (status, part) = match range
        .as_deref()
        .and_then(|r| r.strip_prefix("bytes="))
        .and_then(|r| r.split_once('-'))
    {
        Some((a, b)) => {
            let (from, to) = match (a.parse::<u64>().ok(), b.parse::<u64>().ok()) {
                (Some(a), Some(b)) => (a, (b + 1).min(len)),
                (Some(a), None) => (a, len),
                (None, Some(k)) => (len.saturating_sub(k), len),
                _ => (0, len),
            };
            ("206 Partial Content", body[from.min(to) as usize..to as usize].to_vec())
        }
        None => ("200 OK", body),
    };
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        part.len()
    );
    if method == "HEAD" {
        let _ =
            conn.write_all(format!("HTTP/1.1 200 OK\r\nContent-Length: {len}\r\nConnection: close\r\n\r\n").as_bytes());
        return;
    }
    gets.lock().unwrap().push(path.to_string());
    let _ = conn.write_all(head.as_bytes());
    let _ = conn.write_all(&part);
}
