//! Bounded decompression checks for Zarr chunks, run before `zarrs` decodes a chunk.
//!
//! `zarrs` decompresses a gzip or zstd chunk whole (`read_to_end`, `decode_all`) and sizes a
//! blosc chunk's output by its header, so a 3 MB chunk could expand to gigabytes before any size
//! check. The principal type, `ChunkGuard`, reads each chunk's stored bytes once (for sharded
//! arrays: the shard index, then each inner chunk) and decodes its bytes-to-bytes codecs with
//! every stage's output capped while decoding: the innermost stage at exactly the chunk's
//! decoded size (elements times element size), outer stages at that plus the codecs' worst-case
//! overhead. The innermost output is only counted, never kept. A blosc stage is checked by its
//! header (`nbytes`, which is what blosc allocates), and a chunk whose stored bytes exceed the
//! cap is refused too. So memory per chunk check is bounded by about twice the decoded chunk
//! size, whatever the file says. The price is one extra decompression of each chunk, once per
//! chunk per open source.

use crate::store::Store;
use serde_json::Value;
use std::collections::HashMap;
use std::io::Read;
use std::sync::{Arc, Mutex, OnceLock};
use zarrs::storage::byte_range::ByteRange;
use zarrs::storage::ReadableStorageTraits;

/// One bytes-to-bytes codec, as the metadata names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Stage {
    Gzip,
    Zlib,
    Zstd,
    Blosc,
    Crc32c,
}

impl Stage {
    fn from_name(name: &str) -> Option<Stage> {
        Some(match name.trim_start_matches("numcodecs.") {
            "gzip" => Stage::Gzip,
            "zlib" => Stage::Zlib,
            "zstd" => Stage::Zstd,
            "blosc" => Stage::Blosc,
            "crc32c" => Stage::Crc32c,
            _ => return None,
        })
    }
}

/// How the stored bytes of one chunk are laid out.
#[derive(Debug, Clone)]
pub(crate) enum Layout {
    /// The chunk is one encoded unit: bytes-to-bytes stages in encoding order.
    Plain(Vec<Stage>),
    /// A shard: inner chunks encoded with `inner`, an index of `count` (offset, size) pairs at the
    /// start or the end, itself followed by a crc32c when `index_crc`.
    Shard {
        inner: Vec<Stage>,
        inner_bytes: u64,
        count: u64,
        index_at_start: bool,
        index_crc: bool,
    },
}

/// The bytes-to-bytes stages after the array-to-bytes codec of a v3 `codecs` list.
fn v3_stages(codecs: &[Value]) -> Result<Vec<Stage>, String> {
    let at = codecs
        .iter()
        .position(|c| matches!(c["name"].as_str(), Some("bytes" | "sharding_indexed")))
        .unwrap_or(codecs.len());
    codecs[at.saturating_add(1).min(codecs.len())..]
        .iter()
        .map(|c| {
            let name = c["name"].as_str().unwrap_or("");
            Stage::from_name(name).ok_or_else(|| format!("codec '{name}' is not supported"))
        })
        .collect()
}

fn shape_bytes(shape: &[Value], elem: u64) -> Option<u64> {
    shape
        .iter()
        .try_fold(elem, |a, v| v.as_u64().and_then(|v| a.checked_mul(v)))
}

/// The chunk layout from array metadata (v2 `.zarray` or v3 `zarr.json`), and the decoded bytes
/// of one chunk (the inner chunk for a shard).
pub(crate) fn layout(meta: &Value, elem: u64) -> Result<(Layout, u64), String> {
    if let Some(codecs) = meta.get("codecs").and_then(Value::as_array) {
        let chunk = meta
            .pointer("/chunk_grid/configuration/chunk_shape")
            .and_then(Value::as_array)
            .ok_or("array metadata has no regular chunk shape")?;
        if let Some(shard) = codecs.iter().find(|c| c["name"] == "sharding_indexed") {
            let conf = &shard["configuration"];
            let inner_shape = conf["chunk_shape"].as_array().ok_or("sharding has no chunk_shape")?;
            let inner_bytes = shape_bytes(inner_shape, elem).ok_or("inner chunk size overflows")?;
            if inner_shape.len() != chunk.len() {
                return Err("sharding chunk_shape has the wrong rank".into());
            }
            let mut count = 1u64;
            for (s, i) in chunk.iter().zip(inner_shape) {
                let (s, i) = (s.as_u64().unwrap_or(0), i.as_u64().unwrap_or(0));
                if i == 0 || s % i != 0 {
                    return Err("shard shape is not a multiple of the inner chunk shape".into());
                }
                count = count.checked_mul(s / i).ok_or("inner chunk count overflows")?;
            }
            let inner = v3_stages(conf["codecs"].as_array().map(Vec::as_slice).unwrap_or(&[]))?;
            let index = conf["index_codecs"].as_array().map(Vec::as_slice).unwrap_or(&[]);
            let index_stages = v3_stages(index)?;
            if index_stages.iter().any(|s| *s != Stage::Crc32c) {
                return Err("a compressed shard index is not supported".into());
            }
            if v3_stages(codecs)?.iter().any(|s| *s != Stage::Crc32c) {
                return Err("codecs after sharding are not supported".into());
            }
            let layout = Layout::Shard {
                inner,
                inner_bytes,
                count,
                index_at_start: conf["index_location"] == "start",
                index_crc: !index_stages.is_empty(),
            };
            return Ok((layout, inner_bytes));
        }
        let bytes = shape_bytes(chunk, elem).ok_or("chunk size overflows")?;
        return Ok((Layout::Plain(v3_stages(codecs)?), bytes));
    }
    let chunk = meta
        .get("chunks")
        .and_then(Value::as_array)
        .ok_or("array metadata has no chunks")?;
    let bytes = shape_bytes(chunk, elem).ok_or("chunk size overflows")?;
    if meta
        .get("filters")
        .and_then(Value::as_array)
        .is_some_and(|f| !f.is_empty())
    {
        return Err("zarr v2 filters are not supported".into());
    }
    let stages = match meta.get("compressor") {
        None | Some(Value::Null) => vec![],
        Some(c) => {
            let id = c["id"].as_str().unwrap_or("");
            vec![Stage::from_name(id).ok_or_else(|| format!("compressor '{id}' is not supported"))?]
        }
    };
    Ok((Layout::Plain(stages), bytes))
}

/// The most bytes an encoding stage may hold for a unit that decodes to `n` bytes: `n` plus the
/// worst-case expansion of any supported compressor (deflate: 5 bytes per 16 KiB block; zstd:
/// `n/256` plus a block header per 128 KiB; blosc: a 16-byte header plus 4 bytes per block) with
/// room to spare.
fn slack(n: u64) -> u64 {
    n + n / 64 + 4096
}

/// Decode `bytes` through `stages` (encoding order) with every output capped; the innermost
/// output must be at most `decoded` bytes and is only counted.
pub(crate) fn check_unit(stages: &[Stage], bytes: &[u8], decoded: u64) -> Result<(), String> {
    let cap_outer = slack(decoded);
    if bytes.len() as u64 > cap_outer.max(decoded) {
        return Err(format!(
            "a stored chunk of {} bytes is larger than its {decoded} decoded bytes allow",
            bytes.len()
        ));
    }
    let mut owned: Option<Vec<u8>> = None;
    for (depth, stage) in stages.iter().enumerate().rev() {
        let innermost = depth == 0;
        let cap = if innermost { decoded } else { cap_outer };
        let input: &[u8] = owned.as_deref().unwrap_or(bytes);
        let reader: Box<dyn Read + '_> = match stage {
            Stage::Gzip => Box::new(flate2::read::GzDecoder::new(input)),
            Stage::Zlib => Box::new(flate2::read::ZlibDecoder::new(input)),
            Stage::Zstd => Box::new(zstd::stream::read::Decoder::new(input).map_err(|e| format!("zstd: {e}"))?),
            Stage::Crc32c => {
                let n = input
                    .len()
                    .checked_sub(4)
                    .ok_or("a crc32c chunk shorter than its checksum")?;
                let rest = input[..n].to_vec();
                owned = Some(rest);
                continue;
            }
            Stage::Blosc => {
                // blosc allocates what its header's `nbytes` says (bytes 4..8, little-endian).
                if input.len() < 16 {
                    return Err("a blosc chunk shorter than its header".into());
                }
                let nbytes = u32::from_le_bytes(input[4..8].try_into().unwrap()) as u64;
                if nbytes > cap {
                    return Err(format!(
                        "a blosc chunk declares {nbytes} decoded bytes but may hold at most {cap}"
                    ));
                }
                // Stages inside blosc are decoded by zarrs from at most `nbytes`: bounded.
                return Ok(());
            }
        };
        let mut limited = reader.take(cap + 1);
        if innermost {
            let n = std::io::copy(&mut limited, &mut std::io::sink()).map_err(|e| format!("{stage:?}: {e}"))?;
            if n > cap {
                return Err(format!(
                    "a chunk decompresses to more than the {cap} bytes its shape allows ({stage:?})"
                ));
            }
        } else {
            let mut out = Vec::new();
            limited.read_to_end(&mut out).map_err(|e| format!("{stage:?}: {e}"))?;
            drop(limited);
            if out.len() as u64 > cap {
                return Err(format!(
                    "a chunk's {stage:?} stage decompresses to more than {cap} bytes"
                ));
            }
            owned = Some(out);
        }
    }
    if stages.is_empty() || stages.iter().all(|s| *s == Stage::Crc32c) {
        let n = owned.as_ref().map_or(bytes.len(), Vec::len) as u64;
        if n > decoded {
            return Err(format!(
                "an uncompressed chunk of {n} bytes is larger than its {decoded} bytes"
            ));
        }
    }
    Ok(())
}

/// Checks each chunk of one array once, before it is decoded.
pub(crate) struct ChunkGuard {
    layout: Layout,
    decoded: u64,
    /// Per chunk, its check: done (passed) or under way. A second caller waits for the first's
    /// check instead of reading the chunk again (neighbouring bricks share chunks and are filled
    /// at once); a failed check is dropped, so a later read tries again.
    checked: Mutex<HashMap<Vec<u64>, Arc<CheckCell>>>,
}

/// One chunk's check, once.
type CheckCell = OnceLock<Result<(), String>>;

impl ChunkGuard {
    pub(crate) fn new(layout: Layout, decoded: u64) -> ChunkGuard {
        ChunkGuard {
            layout,
            decoded,
            checked: Mutex::new(HashMap::new()),
        }
    }

    /// Check the chunk stored at `key` of `store` (absent: the fill value, nothing to check).
    pub(crate) fn check(&self, indices: &[u64], store: &Store, key: &str) -> Result<(), String> {
        let cell = self
            .checked
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(indices.to_vec())
            .or_default()
            .clone();
        let out = cell.get_or_init(|| self.check_now(store, key)).clone();
        if out.is_err() {
            self.checked.lock().unwrap_or_else(|e| e.into_inner()).remove(indices);
        }
        out
    }

    /// The check itself.
    fn check_now(&self, store: &Store, key: &str) -> Result<(), String> {
        let file = store.display(key);
        let file = file.display();
        let k = crate::store::store_key(key)?;
        let storage = store.storage();
        // A remote store's whole chunk is fetched without asking its size first (one request,
        // not two), its body capped at what its decoded size allows.
        if let (Layout::Plain(stages), Some(r)) = (&self.layout, store.remote()) {
            let cap = slack(self.decoded);
            let bytes = match r.get_kept(key, ByteRange::FromStart(0, None), cap) {
                Ok(Some(b)) => b,
                Ok(None) => return Ok(()),
                Err(e) => return Err(e),
            };
            return check_unit(stages, &bytes, self.decoded).map_err(|e| format!("{file}: {e}"));
        }
        let len = match storage.size_key(&k) {
            Ok(Some(n)) => n,
            Ok(None) => return Ok(()),
            Err(e) => return Err(format!("{file}: {e}")),
        };
        // A remote store keeps what the check fetched for the decode that follows.
        let read = |range: ByteRange| -> Result<Vec<u8>, String> {
            let got = match store.remote() {
                Some(r) => r.get_kept(key, range, len),
                None => storage.get_partial(&k, range).map_err(|e| e.to_string()),
            };
            match got {
                Ok(Some(b)) => Ok(b.to_vec()),
                Ok(None) => Err(format!("{file}: the chunk went away while being read")),
                Err(e) => Err(format!("{file}: {e}")),
            }
        };
        match &self.layout {
            Layout::Plain(stages) => {
                if len > slack(self.decoded) {
                    return Err(format!(
                        "{file}: a stored chunk of {len} bytes is larger than its {} decoded bytes allow",
                        self.decoded
                    ));
                }
                let bytes = read(ByteRange::FromStart(0, None))?;
                if bytes.len() as u64 != len {
                    return Err(format!("{file}: read {} bytes of a {len}-byte chunk", bytes.len()));
                }
                check_unit(stages, &bytes, self.decoded).map_err(|e| format!("{file}: {e}"))?;
            }
            Layout::Shard {
                inner,
                inner_bytes,
                count,
                index_at_start,
                index_crc,
            } => {
                let index_len = count
                    .checked_mul(16)
                    .and_then(|n| n.checked_add(if *index_crc { 4 } else { 0 }))
                    .filter(|&n| n <= len)
                    .ok_or_else(|| format!("{file}: shard is shorter than its index"))?;
                // The same ranges `zarrs` asks for, so a remote store's kept bodies serve it.
                let range = if *index_at_start {
                    ByteRange::FromStart(0, Some(index_len))
                } else {
                    ByteRange::Suffix(index_len)
                };
                let index = read(range)?;
                if index.len() as u64 != index_len {
                    return Err(format!(
                        "{file}: read {} bytes of a {index_len}-byte shard index",
                        index.len()
                    ));
                }
                for entry in index[..(*count * 16) as usize].chunks_exact(16) {
                    let off = u64::from_le_bytes(entry[..8].try_into().unwrap());
                    let n = u64::from_le_bytes(entry[8..].try_into().unwrap());
                    if off == u64::MAX && n == u64::MAX {
                        continue; // an empty inner chunk
                    }
                    if n > slack(*inner_bytes) || off.checked_add(n).is_none_or(|e| e > len) {
                        return Err(format!(
                            "{file}: an inner chunk of {n} bytes at {off} does not fit the shard or its {inner_bytes} decoded bytes"
                        ));
                    }
                    let bytes = read(ByteRange::FromStart(off, Some(n)))?;
                    if bytes.len() as u64 != n {
                        return Err(format!("{file}: read {} bytes of a {n}-byte inner chunk", bytes.len()));
                    }
                    check_unit(inner, &bytes, *inner_bytes).map_err(|e| format!("{file}: {e}"))?;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn gzip(n: usize) -> Vec<u8> {
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        let zeros = vec![0u8; 1 << 20];
        let mut left = n;
        while left > 0 {
            let k = left.min(zeros.len());
            e.write_all(&zeros[..k]).unwrap();
            left -= k;
        }
        e.finish().unwrap()
    }

    #[test]
    fn a_chunk_of_the_right_size_passes_and_a_larger_one_is_refused() {
        assert!(check_unit(&[Stage::Gzip], &gzip(8192), 8192).is_ok());
        let err = check_unit(&[Stage::Gzip], &gzip(8193), 8192).unwrap_err();
        assert!(err.contains("more than the 8192 bytes"), "{err}");
        let z = zstd::encode_all(&vec![0u8; 100_000][..], 3).unwrap();
        assert!(check_unit(&[Stage::Zstd], &z, 100_000).is_ok());
        assert!(check_unit(&[Stage::Zstd], &z, 99_999).is_err());
        // crc32c outermost: stripped, then the compressor.
        let mut g = gzip(100);
        g.extend_from_slice(&[0; 4]);
        assert!(check_unit(&[Stage::Gzip, Stage::Crc32c], &g, 100).is_ok());
        let mut blosc = vec![2u8, 1, 0, 2];
        blosc.extend_from_slice(&(1u32 << 30).to_le_bytes());
        blosc.extend_from_slice(&[0; 8]);
        assert!(check_unit(&[Stage::Blosc], &blosc, 8192)
            .unwrap_err()
            .contains("declares"));
        assert!(check_unit(&[], &[0; 10], 8).is_err());
    }

    #[test]
    fn layouts_from_v2_and_v3_metadata() {
        let v2 = serde_json::json!({"chunks": [4, 8, 5], "compressor": {"id": "blosc"}, "filters": null});
        assert!(matches!(layout(&v2, 2).unwrap(), (Layout::Plain(s), 320) if s == vec![Stage::Blosc]));
        let v3 = serde_json::json!({"chunk_grid": {"configuration": {"chunk_shape": [8, 16, 10]}},
            "codecs": [{"name": "sharding_indexed", "configuration": {"chunk_shape": [4, 8, 5],
            "codecs": [{"name": "bytes"}, {"name": "zstd"}],
            "index_codecs": [{"name": "bytes"}, {"name": "crc32c"}]}}]});
        match layout(&v3, 2).unwrap() {
            (
                Layout::Shard {
                    inner,
                    count,
                    index_crc,
                    ..
                },
                320,
            ) => {
                assert_eq!(inner, vec![Stage::Zstd]);
                assert_eq!(count, 8);
                assert!(index_crc);
            }
            other => panic!("{other:?}"),
        }
        let bad = serde_json::json!({"chunks": [4], "compressor": {"id": "lzma"}});
        assert!(layout(&bad, 1).is_err());
    }
}
