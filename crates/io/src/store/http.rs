//! Keys read over HTTP(S), for stores at an `http(s)://` URL and, signed, for S3.
//!
//! The principal type, [`HttpStore`], is a `zarrs` readable store: `GET` with a `Range` header
//! for byte ranges (a server that ignores it answers the whole value, which is then cut), `HEAD`
//! for sizes, 404 for a key that does not exist. At most [`RemoteOptions::parallel`] requests
//! are in flight at once. A timeout, a dropped connection, a 408, a 429 or a 5xx is retried
//! with doubling waits; after the last try the request fails with one line naming the URL and
//! what went wrong, and for the next [`DEAD_FOR`] every request of the store fails at once with
//! that line, so a frame over a dead server ends in about one request's retries, not one per
//! brick (and a viewer tries again after that).

use super::s3::Signer;
use super::RemoteOptions;
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};
use voxcast_volume::RequestStats;
use zarrs::storage::{
    byte_range::{ByteRange, ByteRangeIterator},
    Bytes, MaybeBytes, MaybeBytesIterator, ReadableStorageTraits, StorageError, StoreKey,
};

/// The largest body one request may bring back: a chunk, a shard's index or inner chunk, or a
/// whole shard from a server that ignores `Range`.
const MAX_BODY: u64 = crate::limits::MAX_DECODED_UNIT + (64 << 20);

/// Bytes fetched for a chunk check and kept for the decode that follows it (see
/// [`HttpStore::get_kept`]); past this the oldest are dropped (and fetched again if asked).
const KEPT_BYTES: usize = 64 << 20;

/// At most this many kept answers (missing keys weigh nothing).
const KEPT_ENTRIES: usize = 1 << 16;

/// How long a store whose request failed after its last try fails every request at once.
pub const DEAD_FOR: Duration = Duration::from_secs(30);

/// A counting semaphore: requests in flight.
struct Slots {
    free: Mutex<usize>,
    freed: Condvar,
}

impl Slots {
    fn take(&self) -> SlotGuard<'_> {
        let mut n = self.free.lock().unwrap_or_else(|e| e.into_inner());
        while *n == 0 {
            n = self.freed.wait(n).unwrap_or_else(|e| e.into_inner());
        }
        *n -= 1;
        SlotGuard(self)
    }
}

struct SlotGuard<'a>(&'a Slots);

impl Drop for SlotGuard<'_> {
    fn drop(&mut self) {
        *self.0.free.lock().unwrap_or_else(|e| e.into_inner()) += 1;
        self.0.freed.notify_one();
    }
}

/// Bodies kept between a chunk check and the decode of the same chunk, oldest dropped first
/// (`None`: the key does not exist, so the decode does not ask again).
#[derive(Default)]
struct Kept {
    bodies: HashMap<(String, RangeId), Option<Bytes>>,
    order: VecDeque<(String, RangeId)>,
    bytes: usize,
}

/// A byte range as a map key: (from the end, offset or suffix length, length or `u64::MAX`).
type RangeId = (bool, u64, u64);

fn range_id(r: ByteRange) -> RangeId {
    match r {
        ByteRange::FromStart(o, n) => (false, o, n.unwrap_or(u64::MAX)),
        ByteRange::Suffix(n) => (true, n, u64::MAX),
    }
}

/// What one request got.
enum Answer {
    Missing,
    Body(Vec<u8>),
    Size(u64),
}

/// A store read over HTTP(S).
pub struct HttpStore {
    /// The store's root URL, ending in `/`.
    base: String,
    /// `host[:port]` of `base`, and its path (for signing).
    host: String,
    path: String,
    agent: ureq::Agent,
    signer: Option<Signer>,
    slots: Slots,
    tries: u32,
    backoff: Duration,
    /// Set when a request failed after its last try: requests fail with it until [`DEAD_FOR`]
    /// has passed.
    dead: Mutex<Option<(String, Instant)>>,
    kept: Mutex<Kept>,
    requests: AtomicU64,
    retries: AtomicU64,
    failures: AtomicU64,
    bytes: AtomicU64,
    waited_ns: AtomicU64,
}

impl HttpStore {
    /// The store at `url` (`http://` or `https://`); `signer` signs each request (S3).
    pub fn new(url: &str, signer: Option<Signer>, opts: &RemoteOptions) -> Result<HttpStore, String> {
        let (scheme, rest) = url
            .split_once("://")
            .filter(|(s, _)| s.eq_ignore_ascii_case("http") || s.eq_ignore_ascii_case("https"))
            .ok_or_else(|| format!("{url}: not an http:// or https:// URL"))?;
        if url.contains(['?', '#']) {
            return Err(format!("{url}: a store URL takes no query or fragment"));
        }
        let (host, path) = match rest.find('/') {
            Some(i) => (&rest[..i], &rest[i..]),
            None => (rest, "/"),
        };
        if host.is_empty() || host.contains('@') {
            return Err(format!("{url}: the URL has no host (or has credentials in it)"));
        }
        let path = format!("{}/", path.trim_end_matches('/'));
        // ring, not aws-lc-rs: a much lighter build. rustls deprecates ring's provider for
        // lacking post-quantum key exchange, which reading image chunks can do without.
        #[allow(deprecated)]
        let provider = rustls::crypto::ring::default_provider();
        let tls = ureq::tls::TlsConfig::builder()
            .provider(ureq::tls::TlsProvider::Rustls)
            .unversioned_rustls_crypto_provider(Arc::new(provider))
            .build();
        let agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(opts.timeout))
            .timeout_connect(Some(opts.timeout.min(Duration::from_secs(10))))
            .max_idle_connections_per_host(opts.parallel.max(1))
            .tls_config(tls)
            .user_agent(concat!("voxcast/", env!("CARGO_PKG_VERSION")))
            .build()
            .new_agent();
        Ok(HttpStore {
            base: format!("{}://{host}{path}", scheme.to_ascii_lowercase()),
            host: host.to_string(),
            path,
            agent,
            signer,
            slots: Slots {
                free: Mutex::new(opts.parallel.max(1)),
                freed: Condvar::new(),
            },
            tries: opts.tries.max(1),
            backoff: opts.backoff,
            dead: Mutex::new(None),
            kept: Mutex::new(Kept::default()),
            requests: AtomicU64::new(0),
            retries: AtomicU64::new(0),
            failures: AtomicU64::new(0),
            bytes: AtomicU64::new(0),
            waited_ns: AtomicU64::new(0),
        })
    }

    /// The root URL, ending in `/`.
    pub fn base(&self) -> &str {
        &self.base
    }

    /// The counts so far.
    pub fn stats(&self) -> RequestStats {
        RequestStats {
            requests: self.requests.load(Ordering::Relaxed),
            retries: self.retries.load(Ordering::Relaxed),
            failures: self.failures.load(Ordering::Relaxed),
            bytes: self.bytes.load(Ordering::Relaxed),
            waited_s: self.waited_ns.load(Ordering::Relaxed) as f64 * 1e-9,
        }
    }

    /// The value of `key` in `range`, also kept for the next read of the same key and range
    /// (the chunk checks read a chunk just before `zarrs` decodes it: one request serves both).
    /// A body over `cap` bytes fails the read (a chunk larger than its decoded size allows).
    pub(crate) fn get_kept(&self, key: &str, range: ByteRange, cap: u64) -> Result<Option<Bytes>, String> {
        let got = self.get_capped(key, range, cap)?;
        let len = got.as_ref().map_or(0, Bytes::len);
        if len <= KEPT_BYTES / 4 {
            let mut k = self.kept.lock().unwrap_or_else(|e| e.into_inner());
            let id = (key.to_string(), range_id(range));
            if k.bodies.insert(id.clone(), got.clone()).is_none() {
                k.order.push_back(id);
                k.bytes += len;
            }
            while k.bytes > KEPT_BYTES || k.order.len() > KEPT_ENTRIES {
                let Some(old) = k.order.pop_front() else { break };
                if let Some(b) = k.bodies.remove(&old) {
                    k.bytes -= b.map_or(0, |b| b.len());
                }
            }
        }
        Ok(got)
    }

    /// A kept answer for `key` and `range`, taken (each is used once): `Some(None)` is a key
    /// known not to exist.
    fn take_kept(&self, key: &str, range: ByteRange) -> Option<Option<Bytes>> {
        let mut k = self.kept.lock().unwrap_or_else(|e| e.into_inner());
        let b = k.bodies.remove(&(key.to_string(), range_id(range)))?;
        k.bytes -= b.as_ref().map_or(0, Bytes::len);
        Some(b)
    }

    /// The value of `key` in `range` (`None`: no such key).
    pub(crate) fn get_range(&self, key: &str, range: ByteRange) -> Result<Option<Bytes>, String> {
        self.get_capped(key, range, MAX_BODY)
    }

    /// [`get_range`](Self::get_range) with bodies over `cap` bytes refused.
    fn get_capped(&self, key: &str, range: ByteRange, cap: u64) -> Result<Option<Bytes>, String> {
        let header = match range {
            ByteRange::FromStart(0, None) => None,
            ByteRange::FromStart(o, None) => Some(format!("bytes={o}-")),
            ByteRange::FromStart(_, Some(0)) => return Ok(Some(Bytes::new())),
            ByteRange::FromStart(o, Some(n)) => Some(format!("bytes={o}-{}", o + n - 1)),
            ByteRange::Suffix(0) => return Ok(Some(Bytes::new())),
            ByteRange::Suffix(n) => Some(format!("bytes=-{n}")),
        };
        match self.request(key, header.as_deref(), Some(cap.min(MAX_BODY)))? {
            Answer::Missing => Ok(None),
            Answer::Size(_) => Err(format!("{}{key}: no body", self.base)),
            Answer::Body(b) => Ok(Some(Bytes::from(b))),
        }
    }

    /// The size of `key` (`None`: no such key).
    fn size(&self, key: &str) -> Result<Option<u64>, String> {
        match self.request(key, None, None)? {
            Answer::Missing => Ok(None),
            Answer::Size(n) => Ok(Some(n)),
            Answer::Body(_) => Err(format!("{}{key}: HEAD answered a body", self.base)),
        }
    }

    /// One GET (with `range`, its body capped at `body`) or, with no `body`, a HEAD of `key`,
    /// with retries.
    fn request(&self, key: &str, range: Option<&str>, body: Option<u64>) -> Result<Answer, String> {
        let start = Instant::now();
        let out = self.request_tries(key, range, body);
        self.waited_ns
            .fetch_add(start.elapsed().as_nanos() as u64, Ordering::Relaxed);
        if out.is_err() {
            self.failures.fetch_add(1, Ordering::Relaxed);
        }
        out
    }

    fn request_tries(&self, key: &str, range: Option<&str>, body: Option<u64>) -> Result<Answer, String> {
        if let Some((e, at)) = self.dead.lock().unwrap_or_else(|e| e.into_inner()).clone() {
            if at.elapsed() < DEAD_FOR {
                return Err(e);
            }
        }
        let encoded = encode_path(key.trim_start_matches('/'));
        let url = format!("{}{encoded}", self.base);
        let mut last = String::new();
        for attempt in 0..self.tries {
            if attempt > 0 {
                self.retries.fetch_add(1, Ordering::Relaxed);
                std::thread::sleep(self.backoff.saturating_mul(1 << (attempt - 1).min(10)));
            }
            self.requests.fetch_add(1, Ordering::Relaxed);
            match self.once(&url, &encoded, range, body) {
                Ok(a) => return Ok(a),
                Err(Failure::Final(e)) => return Err(e),
                Err(Failure::Retry(e)) => last = e,
            }
        }
        let e = format!(
            "{}: {last} (after {} tr{})",
            url,
            self.tries,
            if self.tries == 1 { "y" } else { "ies" }
        );
        *self.dead.lock().unwrap_or_else(|e| e.into_inner()) = Some((e.clone(), Instant::now()));
        Err(e)
    }

    /// One try.
    fn once(&self, url: &str, encoded: &str, range: Option<&str>, body: Option<u64>) -> Result<Answer, Failure> {
        let _slot = self.slots.take();
        let head = body.is_none();
        let method = if head { "HEAD" } else { "GET" };
        let mut req = if head {
            self.agent.head(url)
        } else {
            self.agent.get(url)
        };
        if let Some(r) = range {
            req = req.header("Range", r);
        }
        if let Some(s) = &self.signer {
            let path = format!("{}{encoded}", self.path);
            for (k, v) in s.headers(method, &self.host, &path, range, std::time::SystemTime::now()) {
                req = req.header(k, v);
            }
        }
        let mut resp = match req.call() {
            Ok(r) => r,
            Err(e) => return Err(classify(e)),
        };
        let status = resp.status().as_u16();
        match status {
            404 => return Ok(Answer::Missing),
            200 | 206 => {}
            408 | 429 | 500..=599 => return Err(Failure::Retry(format!("HTTP {status}"))),
            403 => {
                return Err(Failure::Final(format!(
                    "{url}: HTTP 403 (access denied; check the credentials)"
                )))
            }
            s => return Err(Failure::Final(format!("{url}: HTTP {s}"))),
        }
        if head {
            let n = resp
                .headers()
                .get("content-length")
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.trim().parse::<u64>().ok())
                .ok_or_else(|| Failure::Final(format!("{url}: HEAD gave no Content-Length")))?;
            return Ok(Answer::Size(n));
        }
        let body = resp
            .body_mut()
            .with_config()
            .limit(body.unwrap_or(MAX_BODY))
            .read_to_vec()
            .map_err(|e| match e {
                ureq::Error::BodyExceedsLimit(n) => Failure::Final(format!(
                    "{url}: a body larger than {n} bytes, the most this read allows"
                )),
                e => classify(e),
            })?;
        self.bytes.fetch_add(body.len() as u64, Ordering::Relaxed);
        match (status, range) {
            // A server that ignores `Range` sends the whole value: cut the part asked for.
            (200, Some(r)) => cut(body, r)
                .map(Answer::Body)
                .map_err(|e| Failure::Final(format!("{url}: {e}"))),
            (206, None) => Err(Failure::Final(format!("{url}: a partial answer to a whole read"))),
            (206, Some(r)) => match expected_len(r) {
                Some(n) if n != body.len() as u64 => Err(Failure::Retry(format!(
                    "a partial answer of {} bytes for {n} asked",
                    body.len()
                ))),
                _ => Ok(Answer::Body(body)),
            },
            _ => Ok(Answer::Body(body)),
        }
    }
}

enum Failure {
    /// Worth another try: a timeout, a dropped connection, a 5xx.
    Retry(String),
    /// Not: a 4xx, a bad URL, a body over the cap.
    Final(String),
}

fn classify(e: ureq::Error) -> Failure {
    match e {
        ureq::Error::Io(_)
        | ureq::Error::Timeout(_)
        | ureq::Error::ConnectionFailed
        | ureq::Error::HostNotFound
        | ureq::Error::Protocol(_) => Failure::Retry(e.to_string()),
        e => Failure::Final(e.to_string()),
    }
}

/// The length a `bytes=a-b` range asks for (`None` for open or suffix ranges).
fn expected_len(range: &str) -> Option<u64> {
    let (a, b) = range.strip_prefix("bytes=")?.split_once('-')?;
    let (a, b) = (a.parse::<u64>().ok()?, b.parse::<u64>().ok()?);
    Some(b + 1 - a)
}

/// The part of a whole value that the `Range` header `range` asks for.
fn cut(mut body: Vec<u8>, range: &str) -> Result<Vec<u8>, String> {
    let spec = range.strip_prefix("bytes=").ok_or("bad range")?;
    let (a, b) = spec.split_once('-').ok_or("bad range")?;
    let len = body.len() as u64;
    let (from, to) = match (a.parse::<u64>().ok(), b.parse::<u64>().ok()) {
        (Some(a), Some(b)) => (a, b + 1),
        (Some(a), None) => (a, len),
        (None, Some(n)) => (len.saturating_sub(n), len),
        _ => return Err("bad range".into()),
    };
    if from > to || to > len {
        return Err(format!("bytes {from}..{to} asked of a value of {len}"));
    }
    body.truncate(to as usize);
    Ok(body.split_off(from as usize))
}

/// A key as a URL path: every byte but unreserved characters and `/` percent-encoded (the
/// form S3's signature wants too).
pub(crate) fn encode_path(key: &str) -> String {
    let mut out = String::with_capacity(key.len());
    for &b in key.as_bytes() {
        if b.is_ascii_alphanumeric() || b"-._~/".contains(&b) {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

impl ReadableStorageTraits for HttpStore {
    fn get_partial_many<'a>(
        &'a self,
        key: &StoreKey,
        byte_ranges: ByteRangeIterator<'a>,
    ) -> Result<MaybeBytesIterator<'a>, StorageError> {
        let mut out = Vec::new();
        for r in byte_ranges {
            let got = match self.take_kept(key.as_str(), r) {
                Some(b) => b,
                None => self.get_range(key.as_str(), r).map_err(StorageError::Other)?,
            };
            match got {
                Some(b) => out.push(Ok(b)),
                None => return Ok(None),
            }
        }
        Ok(Some(Box::new(out.into_iter())))
    }

    fn get(&self, key: &StoreKey) -> Result<MaybeBytes, StorageError> {
        let r = ByteRange::FromStart(0, None);
        if let Some(b) = self.take_kept(key.as_str(), r) {
            return Ok(b);
        }
        self.get_range(key.as_str(), r).map_err(StorageError::Other)
    }

    fn size_key(&self, key: &StoreKey) -> Result<Option<u64>, StorageError> {
        self.size(key.as_str()).map_err(StorageError::Other)
    }

    fn supports_get_partial(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_whole_answer_is_cut_to_the_range_asked() {
        let v: Vec<u8> = (0..10).collect();
        assert_eq!(cut(v.clone(), "bytes=2-4").unwrap(), vec![2, 3, 4]);
        assert_eq!(cut(v.clone(), "bytes=7-").unwrap(), vec![7, 8, 9]);
        assert_eq!(cut(v.clone(), "bytes=-2").unwrap(), vec![8, 9]);
        assert!(cut(v, "bytes=8-12").is_err());
    }

    #[test]
    fn keys_are_percent_encoded_but_slashes() {
        assert_eq!(encode_path("0/c/1/2"), "0/c/1/2");
        assert_eq!(encode_path("a b/é"), "a%20b/%C3%A9");
    }

    #[test]
    fn urls_without_a_host_or_with_a_query_are_refused() {
        let o = RemoteOptions::default();
        for bad in ["http:///x", "http://h/x?y=1", "ftp://h/x", "http://u:p@h/x"] {
            assert!(HttpStore::new(bad, None, &o).is_err(), "{bad}");
        }
        let s = HttpStore::new("http://h:8/a/b.zarr", None, &o).unwrap();
        assert_eq!(s.base(), "http://h:8/a/b.zarr/");
    }
}
