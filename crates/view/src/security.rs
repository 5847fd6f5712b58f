//! The viewer's security checks, as pure functions (Jupyter's lessons, DESIGN.md section 4): a
//! random token of 256 bits, a Host-header check against DNS rebinding, and an Origin check for
//! the WebSocket upgrade.

use crate::ViewError;
use std::net::IpAddr;

/// Random bytes in a token (256 bits; the issue asks for at least 128).
pub const TOKEN_BYTES: usize = 32;

/// The secret a client must present: `?token=` on the first page load, then a cookie.
#[derive(Clone)]
pub struct Token(String);

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the secret by accident.
        f.write_str("Token(..)")
    }
}

impl Token {
    /// A fresh token from the operating system's random source, as lowercase hex.
    pub fn generate() -> Result<Token, ViewError> {
        let mut bytes = [0u8; TOKEN_BYTES];
        getrandom::fill(&mut bytes).map_err(|e| ViewError::Random(e.to_string()))?;
        Ok(Token(bytes.iter().map(|b| format!("{b:02x}")).collect()))
    }

    /// A token with a given value (tests, or a user who sets one). It must be at least 32
    /// characters of `[0-9A-Za-z_-]` (128 bits as hex).
    pub fn from_string(s: &str) -> Result<Token, ViewError> {
        if s.len() < 32 || s.len() > 256 || !s.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_') {
            return Err(ViewError::Config(
                "a token must be 32 to 256 characters of letters, digits, '-' or '_'".into(),
            ));
        }
        Ok(Token(s.to_string()))
    }

    /// The token's text.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// Compare in time independent of where the strings differ.
    pub fn matches(&self, candidate: &str) -> bool {
        let (a, b) = (self.0.as_bytes(), candidate.as_bytes());
        if a.len() != b.len() {
            return false;
        }
        a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
    }
}

/// Which Host headers the server accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HostPolicy {
    /// Only loopback names: `localhost`, `*.localhost`, `127.0.0.0/8`, `[::1]` (the default).
    LoopbackOnly,
    /// Any host (the user bound a non-loopback address with `--bind`).
    Any,
}

/// Split `host[:port]` (IPv6 in brackets) into the host part, lowercased.
fn host_part(authority: &str) -> Option<String> {
    let a = authority.trim();
    let allowed = |b: u8| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'-' | b':' | b'[' | b']');
    if a.is_empty() || a.len() > 255 || !a.bytes().all(allowed) {
        return None;
    }
    let host = if let Some(rest) = a.strip_prefix('[') {
        let end = rest.find(']')?;
        let after = &rest[end + 1..];
        if !(after.is_empty() || (after.starts_with(':') && after[1..].bytes().all(|b| b.is_ascii_digit()))) {
            return None;
        }
        &a[..end + 2]
    } else {
        match a.rsplit_once(':') {
            Some((h, p)) if p.bytes().all(|b| b.is_ascii_digit()) && !h.contains(':') => h,
            Some(_) => return None,
            None => a,
        }
    };
    Some(host.to_ascii_lowercase())
}

/// True when `authority` (a Host header value, `host[:port]`) names this machine's loopback.
pub fn is_loopback_authority(authority: &str) -> bool {
    let Some(host) = host_part(authority) else {
        return false;
    };
    if host == "localhost" || host.ends_with(".localhost") {
        return true;
    }
    let bare = host.trim_start_matches('[').trim_end_matches(']');
    bare.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// The Host check: `None` (no Host header) is refused under [`HostPolicy::LoopbackOnly`].
pub fn host_allowed(policy: HostPolicy, host: Option<&str>) -> bool {
    match policy {
        HostPolicy::Any => host.is_none_or(|h| host_part(h).is_some()),
        HostPolicy::LoopbackOnly => host.is_some_and(is_loopback_authority),
    }
}

/// The WebSocket Origin check: a browser always sends `Origin`, and it must be this page's own
/// origin, `http://` followed by the request's Host. A request without `Origin` comes from a
/// program, not a web page (no page can suppress the header), and has passed the token check.
pub fn origin_allowed(origin: Option<&str>, host: Option<&str>) -> bool {
    match (origin, host) {
        (None, _) => true,
        (Some(_), None) => false,
        (Some(o), Some(h)) => {
            let Some(rest) = o.strip_prefix("http://") else {
                return false;
            };
            rest.eq_ignore_ascii_case(h.trim())
        }
    }
}

/// The cookie that carries the token after the first page load. The port is in the name because
/// browsers share cookies between ports of one host, and two viewers may run side by side.
pub fn cookie_name(port: u16) -> String {
    format!("voxcast-token-{port}")
}

/// The value of cookie `name` in a `Cookie` header.
pub fn cookie_value<'a>(header: &'a str, name: &str) -> Option<&'a str> {
    header.split(';').find_map(|kv| {
        let (k, v) = kv.trim().split_once('=')?;
        (k == name).then_some(v.trim())
    })
}

/// The value of `key` in a URL query string (no percent-decoding: tokens are URL-safe).
pub fn query_value<'a>(query: &'a str, key: &str) -> Option<&'a str> {
    query.split('&').find_map(|kv| {
        let (k, v) = kv.split_once('=')?;
        (k == key).then_some(v)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn tokens_are_256_bit_hex_and_differ() {
        let a = Token::generate().unwrap();
        let b = Token::generate().unwrap();
        assert_eq!(a.as_str().len(), 2 * TOKEN_BYTES);
        assert!(a.as_str().bytes().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(a.as_str(), b.as_str());
        assert!(a.matches(a.as_str()));
        assert!(!a.matches(b.as_str()));
        assert!(!a.matches(&a.as_str()[1..]));
        assert!(!a.matches(""));
        assert_eq!(format!("{a:?}"), "Token(..)");
    }

    #[test]
    fn chosen_tokens_must_be_long_and_url_safe() {
        assert!(Token::from_string("short").is_err());
        assert!(Token::from_string(&"a".repeat(31)).is_err());
        assert!(Token::from_string(&format!("{}&x", "a".repeat(40))).is_err());
        assert!(Token::from_string(&"a".repeat(32)).is_ok());
    }

    #[test]
    fn loopback_names() {
        for ok in [
            "localhost",
            "LOCALHOST:8080",
            "127.0.0.1",
            "127.0.0.1:80",
            "127.9.9.9:1",
            "[::1]",
            "[::1]:5000",
            "app.localhost:3",
        ] {
            assert!(is_loopback_authority(ok), "{ok}");
        }
        for bad in [
            "evil.com",
            "evil.com:8080",
            "127.0.0.1.evil.com",
            "localhost.evil.com",
            "10.0.0.1",
            "[::2]:80",
            "0.0.0.0",
            "",
            "localhost:80:80",
            "localhost/x",
            "user@localhost",
            "[::1]x",
            "::1",
        ] {
            assert!(!is_loopback_authority(bad), "{bad}");
        }
    }

    #[test]
    fn host_policy() {
        assert!(!host_allowed(HostPolicy::LoopbackOnly, None));
        assert!(!host_allowed(HostPolicy::LoopbackOnly, Some("example.org")));
        assert!(host_allowed(HostPolicy::LoopbackOnly, Some("localhost:1")));
        assert!(host_allowed(HostPolicy::Any, Some("example.org:8080")));
        assert!(host_allowed(HostPolicy::Any, None));
        assert!(!host_allowed(HostPolicy::Any, Some("a b")));
    }

    #[test]
    fn origin_must_be_the_page_itself() {
        assert!(origin_allowed(Some("http://127.0.0.1:8000"), Some("127.0.0.1:8000")));
        assert!(origin_allowed(None, Some("127.0.0.1:8000")));
        assert!(!origin_allowed(Some("http://127.0.0.1:8001"), Some("127.0.0.1:8000")));
        assert!(!origin_allowed(Some("http://evil.com"), Some("127.0.0.1:8000")));
        assert!(!origin_allowed(Some("https://127.0.0.1:8000"), Some("127.0.0.1:8000")));
        assert!(!origin_allowed(Some("null"), Some("127.0.0.1:8000")));
        assert!(!origin_allowed(Some("http://127.0.0.1:8000"), None));
    }

    #[test]
    fn cookie_and_query_parsing() {
        let name = cookie_name(8000);
        assert_eq!(cookie_value("a=1; voxcast-token-8000=xyz; b=2", &name), Some("xyz"));
        assert_eq!(cookie_value("voxcast-token-8001=xyz", &name), None);
        assert_eq!(query_value("a=1&token=abc", "token"), Some("abc"));
        assert_eq!(query_value("xtoken=abc", "token"), None);
    }

    proptest! {
        #[test]
        fn matches_is_equality(a in "[a-f0-9]{0,70}", b in "[a-f0-9]{0,70}") {
            let t = Token(a.clone());
            prop_assert_eq!(t.matches(&b), a == b);
        }

        #[test]
        fn no_non_loopback_dns_name_passes(name in "[a-z]{1,10}\\.(com|org|net)", port in proptest::option::of(1u16..)) {
            let auth = match port { Some(p) => format!("{name}:{p}"), None => name };
            prop_assert!(!host_allowed(HostPolicy::LoopbackOnly, Some(&auth)));
        }
    }
}
