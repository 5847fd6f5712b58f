//! Where a Zarr store's keys are read from: a local folder, an `http(s)://` URL or an
//! `s3://bucket/prefix` (docs/in-place.md, "Remote stores").
//!
//! The principal type, [`Store`], names a store's root and reads its keys through `zarrs`'s
//! storage trait, so the importer's reader ([`crate::zarr`]) and its chunk checks
//! ([`crate::zarr_guard`]) work the same on every kind. Remote reads go through [`http`]: a
//! bounded number in flight, retries with backoff, and counts of requests, bytes and time
//! waited ([`RequestStats`]).

pub mod http;
pub mod s3;

use crate::{limits, ImportError};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use zarrs::filesystem::FilesystemStore;
use zarrs::storage::{ReadableStorageTraits, StoreKey};

pub use http::HttpStore;
pub use voxcast_volume::RequestStats;

/// Whether `location` names a remote store (`http://`, `https://` or `s3://`).
pub fn is_remote(location: &str) -> bool {
    ["http://", "https://", "s3://"]
        .iter()
        .any(|p| location.len() > p.len() && location[..p.len()].eq_ignore_ascii_case(p))
}

/// How remote stores are reached.
#[derive(Debug, Clone)]
pub struct RemoteOptions {
    /// The S3-compatible endpoint for `s3://` locations (`http://host:port`); `None` takes
    /// `AWS_ENDPOINT_URL_S3`, then `AWS_ENDPOINT_URL`, then AWS's own for the region.
    pub s3_endpoint: Option<String>,
    /// Requests in flight at once, per store.
    pub parallel: usize,
    /// Tries per request (the first and the retries) on a timeout, a dropped connection, a 429
    /// or a 5xx answer.
    pub tries: u32,
    /// The wait before the first retry; it doubles for each next one.
    pub backoff: Duration,
    /// The longest one request may take, connecting included.
    pub timeout: Duration,
}

impl Default for RemoteOptions {
    fn default() -> RemoteOptions {
        RemoteOptions {
            s3_endpoint: None,
            parallel: 16,
            tries: 5,
            backoff: Duration::from_millis(200),
            timeout: Duration::from_secs(30),
        }
    }
}

impl RemoteOptions {
    /// The defaults, with `VOXCAST_REMOTE_TRIES`, `VOXCAST_REMOTE_TIMEOUT_S`,
    /// `VOXCAST_REMOTE_BACKOFF_MS` and `VOXCAST_REMOTE_PARALLEL` applied where set to a number.
    pub fn from_env() -> RemoteOptions {
        let d = RemoteOptions::default();
        let num = |k: &str| std::env::var(k).ok().and_then(|v| v.trim().parse::<f64>().ok());
        RemoteOptions {
            s3_endpoint: None,
            parallel: num("VOXCAST_REMOTE_PARALLEL").map_or(d.parallel, |v| (v as usize).clamp(1, 256)),
            tries: num("VOXCAST_REMOTE_TRIES").map_or(d.tries, |v| (v as u32).clamp(1, 20)),
            backoff: num("VOXCAST_REMOTE_BACKOFF_MS")
                .map_or(d.backoff, |v| Duration::from_secs_f64(v.clamp(0.0, 60e3) / 1e3)),
            timeout: num("VOXCAST_REMOTE_TIMEOUT_S")
                .map_or(d.timeout, |v| Duration::from_secs_f64(v.clamp(0.05, 3600.0))),
        }
    }
}

/// A Zarr store's root: the storage its keys are read from, and how errors name it.
#[derive(Clone)]
pub struct Store {
    storage: Arc<dyn ReadableStorageTraits>,
    /// The folder or URL, as given (errors name keys under it).
    name: String,
    /// The folder, for a local store.
    local: Option<PathBuf>,
    /// The client, for a remote store.
    remote: Option<Arc<HttpStore>>,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store").field("name", &self.name).finish()
    }
}

impl Store {
    /// The store in the folder `dir`.
    pub fn local(dir: &Path) -> Result<Store, ImportError> {
        let fs = FilesystemStore::new(dir).map_err(|e| ImportError::invalid(dir, e.to_string()))?;
        Ok(Store {
            storage: Arc::new(fs),
            name: dir.display().to_string(),
            local: Some(dir.to_path_buf()),
            remote: None,
        })
    }

    /// The store at `location`: a folder, an `http(s)://` URL or an `s3://bucket/prefix`.
    pub fn open(location: &str, opts: &RemoteOptions) -> Result<Store, ImportError> {
        if !is_remote(location) {
            return Store::local(Path::new(location));
        }
        let client = if location[..5].eq_ignore_ascii_case("s3://") {
            let target = s3::S3Target::resolve(location, opts.s3_endpoint.as_deref())
                .map_err(|m| ImportError::options(Path::new(location), m))?;
            HttpStore::new(&target.base_url, Some(target.signer), opts)
        } else {
            HttpStore::new(location, None, opts)
        }
        .map_err(|m| ImportError::options(Path::new(location), m))?;
        let client = Arc::new(client);
        Ok(Store {
            storage: client.clone(),
            name: location.trim_end_matches('/').to_string(),
            local: None,
            remote: Some(client),
        })
    }

    /// The storage, for `zarrs`.
    pub fn storage(&self) -> Arc<dyn ReadableStorageTraits> {
        self.storage.clone()
    }

    /// The folder or URL.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The folder, for a local store.
    pub fn local_dir(&self) -> Option<&Path> {
        self.local.as_deref()
    }

    /// The remote client (its counts), for a remote store.
    pub fn remote(&self) -> Option<&Arc<HttpStore>> {
        self.remote.as_ref()
    }

    /// How errors name `key` (a path under the folder, or a URL).
    pub fn display(&self, key: &str) -> PathBuf {
        let key = key.trim_start_matches('/');
        match &self.local {
            Some(d) if key.is_empty() => d.clone(),
            Some(d) => d.join(key),
            None if key.is_empty() => PathBuf::from(&self.name),
            None => PathBuf::from(format!("{}/{key}", self.name)),
        }
    }

    /// The value at `key`, or `None` when it does not exist.
    pub fn get(&self, key: &str) -> Result<Option<Vec<u8>>, ImportError> {
        let k = store_key(key).map_err(|m| ImportError::invalid(&self.display(key), m))?;
        self.storage
            .get(&k)
            .map(|b| b.map(|b| b.to_vec()))
            .map_err(|e| self.error(key, e))
    }

    /// A storage error for `key`: a remote one names its URL already.
    fn error(&self, key: &str, e: zarrs::storage::StorageError) -> ImportError {
        match self.remote {
            Some(_) => ImportError::Remote { msg: e.to_string() },
            None => ImportError::invalid(&self.display(key), e.to_string()),
        }
    }

    /// A JSON metadata document at `key` (capped at [`limits::MAX_HEADER_BYTES`]), or `None`.
    pub fn get_json(&self, key: &str) -> Result<Option<Value>, ImportError> {
        let k = store_key(key).map_err(|m| ImportError::invalid(&self.display(key), m))?;
        let at = self.display(key);
        match self.storage.size_key(&k) {
            Ok(Some(n)) if n > limits::MAX_HEADER_BYTES => {
                return Err(ImportError::limit(
                    &at,
                    format!("metadata of {n} bytes exceeds the cap"),
                ))
            }
            Ok(Some(_)) => {}
            // A local folder where a file was expected, or a key that does not exist.
            Ok(None) => return Ok(None),
            Err(_) if self.local.is_some() => return Ok(None),
            Err(e) => return Err(self.error(key, e)),
        }
        let Some(text) = self.get(key)? else {
            return Ok(None);
        };
        serde_json::from_slice(&text)
            .map(Some)
            .map_err(|e| ImportError::invalid(&at, format!("metadata is not JSON: {e}")))
    }
}

/// A `zarrs` store key from a `/`-separated key (a leading `/` is dropped).
pub(crate) fn store_key(key: &str) -> Result<StoreKey, String> {
    StoreKey::new(key.trim_start_matches('/')).map_err(|e| e.to_string())
}

/// `prefix/name` for keys (no leading `/`; an empty prefix is the root).
pub(crate) fn join_key(prefix: &str, name: &str) -> String {
    let p = prefix.trim_matches('/');
    if p.is_empty() {
        name.to_string()
    } else {
        format!("{p}/{name}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn remote_locations_are_told_apart_from_folders() {
        for r in ["http://h/x", "HTTPS://h/x.zarr", "s3://bucket/p"] {
            assert!(is_remote(r), "{r}");
        }
        for l in ["data/x.zarr", "/abs/http://x", "s3:/x", "http://", "s3://"] {
            assert!(!is_remote(l), "{l}");
        }
    }

    #[test]
    fn keys_join_without_a_leading_slash() {
        assert_eq!(join_key("", "zarr.json"), "zarr.json");
        assert_eq!(join_key("/0/", ".zarray"), "0/.zarray");
    }
}
