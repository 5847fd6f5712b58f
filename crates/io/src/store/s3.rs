//! `s3://bucket/prefix` locations: the endpoint, the credentials, and AWS signature version 4.
//!
//! The endpoint is the option's, else `AWS_ENDPOINT_URL_S3`, else `AWS_ENDPOINT_URL` (an
//! S3-compatible server: MinIO, Ceph, moto; addressed path-style, `endpoint/bucket/key`), else
//! AWS's own for the region (`https://bucket.s3.REGION.amazonaws.com`). The region is
//! `AWS_REGION`, else `AWS_DEFAULT_REGION`, else `us-east-1`. Credentials are
//! `AWS_ACCESS_KEY_ID` and `AWS_SECRET_ACCESS_KEY` (with `AWS_SESSION_TOKEN` when set), else the
//! profile `AWS_PROFILE` (or `default`) of the shared credentials file
//! (`AWS_SHARED_CREDENTIALS_FILE`, else `~/.aws/credentials`); without any, or with
//! `AWS_NO_SIGN_REQUEST=true`, requests go unsigned (a public bucket).

use hmac::{Hmac, Mac};
use sha2::{Digest, Sha256};
use std::time::{SystemTime, UNIX_EPOCH};

/// The SHA-256 of an empty body (a GET's or HEAD's payload).
const EMPTY_SHA256: &str = "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855";

/// Access key, secret and the optional session token.
#[derive(Clone)]
struct Credentials {
    key: String,
    secret: String,
    token: Option<String>,
}

/// Signs requests with AWS signature version 4 (or not at all, anonymous).
#[derive(Clone)]
pub struct Signer {
    credentials: Option<Credentials>,
    region: String,
}

impl std::fmt::Debug for Signer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the secret.
        f.debug_struct("Signer")
            .field("signed", &self.credentials.is_some())
            .field("region", &self.region)
            .finish()
    }
}

/// Where an `s3://` location's keys are, and how to sign for them.
#[derive(Debug, Clone)]
pub struct S3Target {
    /// `http(s)://host[:port]/[bucket/]prefix/`.
    pub base_url: String,
    pub signer: Signer,
}

fn env(k: &str) -> Option<String> {
    std::env::var(k)
        .ok()
        .map(|v| v.trim().to_string())
        .filter(|v| !v.is_empty())
}

impl S3Target {
    /// Resolve `s3://bucket/prefix` with `endpoint` (or the environment, see the module).
    pub fn resolve(location: &str, endpoint: Option<&str>) -> Result<S3Target, String> {
        let rest = &location[5..];
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        let valid = |c: char| c.is_ascii_lowercase() || c.is_ascii_digit() || ".-".contains(c);
        if bucket.len() < 3 || bucket.len() > 63 || !bucket.chars().all(valid) {
            return Err(format!("{location}: '{bucket}' is not an S3 bucket name"));
        }
        crate::zarr::validate_key(prefix)?;
        let region = env("AWS_REGION")
            .or_else(|| env("AWS_DEFAULT_REGION"))
            .unwrap_or_else(|| "us-east-1".into());
        let prefix = prefix.trim_matches('/');
        let tail = if prefix.is_empty() {
            String::new()
        } else {
            format!("{prefix}/")
        };
        let endpoint = endpoint
            .map(str::to_string)
            .or_else(|| env("AWS_ENDPOINT_URL_S3"))
            .or_else(|| env("AWS_ENDPOINT_URL"));
        let base_url = match endpoint {
            Some(e) => {
                if !(e.starts_with("http://") || e.starts_with("https://")) {
                    return Err(format!("the S3 endpoint '{e}' is not an http:// or https:// URL"));
                }
                format!("{}/{bucket}/{tail}", e.trim_end_matches('/'))
            }
            // Virtual-hosted addressing; a bucket with dots cannot match the certificate so.
            None if bucket.contains('.') => format!("https://s3.{region}.amazonaws.com/{bucket}/{tail}"),
            None => format!("https://{bucket}.s3.{region}.amazonaws.com/{tail}"),
        };
        let anonymous = env("AWS_NO_SIGN_REQUEST").is_some_and(|v| ["true", "1", "yes"].contains(&v.as_str()));
        let credentials = if anonymous { None } else { credentials()? };
        Ok(S3Target {
            base_url,
            signer: Signer { credentials, region },
        })
    }
}

/// The standard credentials, or none (unsigned requests).
fn credentials() -> Result<Option<Credentials>, String> {
    if let (Some(key), Some(secret)) = (env("AWS_ACCESS_KEY_ID"), env("AWS_SECRET_ACCESS_KEY")) {
        return Ok(Some(Credentials {
            key,
            secret,
            token: env("AWS_SESSION_TOKEN"),
        }));
    }
    let file = match env("AWS_SHARED_CREDENTIALS_FILE") {
        Some(f) => std::path::PathBuf::from(f),
        None => match env("HOME") {
            Some(h) => std::path::Path::new(&h).join(".aws/credentials"),
            None => return Ok(None),
        },
    };
    let Ok(text) = std::fs::read_to_string(&file) else {
        return Ok(None);
    };
    let profile = env("AWS_PROFILE").unwrap_or_else(|| "default".into());
    let found = profile_entries(&text, &profile);
    match (found.get("aws_access_key_id"), found.get("aws_secret_access_key")) {
        (Some(k), Some(s)) => Ok(Some(Credentials {
            key: k.clone(),
            secret: s.clone(),
            token: found.get("aws_session_token").cloned(),
        })),
        _ if env("AWS_PROFILE").is_some() => Err(format!(
            "{}: profile '{profile}' has no aws_access_key_id and aws_secret_access_key",
            file.display()
        )),
        _ => Ok(None),
    }
}

/// The `key = value` lines of section `[profile]` of an INI file.
fn profile_entries(text: &str, profile: &str) -> std::collections::HashMap<String, String> {
    let mut out = std::collections::HashMap::new();
    let mut inside = false;
    for line in text.lines().map(str::trim) {
        if let Some(name) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            inside = name.trim() == profile;
        } else if inside {
            if let Some((k, v)) = line.split_once('=') {
                out.insert(k.trim().to_ascii_lowercase(), v.trim().to_string());
            }
        }
    }
    out
}

fn hmac(key: &[u8], msg: &str) -> Vec<u8> {
    // HMAC takes a key of any length.
    let mut m = Hmac::<Sha256>::new_from_slice(key).expect("HMAC accepts any key length");
    m.update(msg.as_bytes());
    m.finalize().into_bytes().to_vec()
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|b| format!("{b:02x}")).collect()
}

/// `YYYYMMDDTHHMMSSZ` for seconds since the epoch (UTC).
fn amz_date(t: SystemTime) -> String {
    let s = t.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let (days, rem) = ((s / 86_400) as i64, s % 86_400);
    // Civil date from days since 1970-01-01 (Gregorian, proleptic).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1_460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

impl Signer {
    /// The headers that sign a `method` request (no body) of `path` (already URI-encoded) on
    /// `host`, with the `Range` header `range`, made at `now`: none when anonymous.
    pub fn headers(
        &self,
        method: &str,
        host: &str,
        path: &str,
        range: Option<&str>,
        now: SystemTime,
    ) -> Vec<(String, String)> {
        let Some(c) = &self.credentials else {
            return Vec::new();
        };
        let date = amz_date(now);
        let day = &date[..8];
        // Canonical headers, sorted by name.
        let mut signed: Vec<(&str, &str)> = vec![("host", host)];
        if let Some(r) = range {
            signed.push(("range", r));
        }
        signed.push(("x-amz-content-sha256", EMPTY_SHA256));
        signed.push(("x-amz-date", &date));
        if let Some(t) = &c.token {
            signed.push(("x-amz-security-token", t));
        }
        let names: Vec<&str> = signed.iter().map(|(k, _)| *k).collect();
        let names = names.join(";");
        let canonical_headers: String = signed.iter().map(|(k, v)| format!("{k}:{}\n", v.trim())).collect();
        let canonical = format!("{method}\n{path}\n\n{canonical_headers}\n{names}\n{EMPTY_SHA256}");
        let scope = format!("{day}/{}/s3/aws4_request", self.region);
        let to_sign = format!(
            "AWS4-HMAC-SHA256\n{date}\n{scope}\n{}",
            hex(&Sha256::digest(canonical.as_bytes()))
        );
        let k = hmac(format!("AWS4{}", c.secret).as_bytes(), day);
        let k = hmac(&k, &self.region);
        let k = hmac(&k, "s3");
        let k = hmac(&k, "aws4_request");
        let signature = hex(&hmac(&k, &to_sign));
        let mut out = vec![
            (
                "Authorization".to_string(),
                format!(
                    "AWS4-HMAC-SHA256 Credential={}/{scope}, SignedHeaders={names}, Signature={signature}",
                    c.key
                ),
            ),
            ("x-amz-content-sha256".to_string(), EMPTY_SHA256.to_string()),
            ("x-amz-date".to_string(), date.clone()),
        ];
        if let Some(t) = &c.token {
            out.push(("x-amz-security-token".to_string(), t.clone()));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    /// AWS's published example of a signed GET with a range (the S3 API reference, "Signature
    /// calculations for the Authorization header", GET object example).
    #[test]
    fn the_published_get_object_example_signs_alike() {
        let s = Signer {
            credentials: Some(Credentials {
                key: "AKIAIOSFODNN7EXAMPLE".into(),
                secret: "wJalrXUtnFEMI/K7MDENG/bPxRfiCYEXAMPLEKEY".into(),
                token: None,
            }),
            region: "us-east-1".into(),
        };
        // 2013-05-24T00:00:00Z.
        let when = UNIX_EPOCH + Duration::from_secs(1_369_353_600);
        let h = s.headers(
            "GET",
            "examplebucket.s3.amazonaws.com",
            "/test.txt",
            Some("bytes=0-9"),
            when,
        );
        let auth = &h.iter().find(|(k, _)| k == "Authorization").unwrap().1;
        assert_eq!(
            auth,
            "AWS4-HMAC-SHA256 Credential=AKIAIOSFODNN7EXAMPLE/20130524/us-east-1/s3/aws4_request, \
             SignedHeaders=host;range;x-amz-content-sha256;x-amz-date, \
             Signature=f0e8bdb87c964420e857bd35b5d6ed310bd44f0170aba48dd91039c6036bdb41"
        );
    }

    #[test]
    fn dates_are_civil_utc() {
        assert_eq!(amz_date(UNIX_EPOCH), "19700101T000000Z");
        let t = UNIX_EPOCH + Duration::from_secs(951_782_400 + 3_723); // 2000-02-29 01:02:03
        assert_eq!(amz_date(t), "20000229T010203Z");
    }

    #[test]
    fn anonymous_requests_carry_no_signature() {
        let s = Signer {
            credentials: None,
            region: "us-east-1".into(),
        };
        assert!(s.headers("GET", "h", "/k", None, SystemTime::now()).is_empty());
    }

    #[test]
    fn profiles_are_read_from_their_section_only() {
        let t = "[default]\naws_access_key_id = A\n[other]\naws_access_key_id=B\naws_secret_access_key = S\n";
        assert_eq!(profile_entries(t, "other")["aws_access_key_id"], "B");
        assert!(!profile_entries(t, "default").contains_key("aws_secret_access_key"));
    }
}
