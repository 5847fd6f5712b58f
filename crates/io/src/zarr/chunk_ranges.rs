//! Per-chunk value ranges of a Zarr array read in place, learned as chunks are decoded and kept
//! in a small cache between sessions (issue 20 item 2, docs/in-place.md).
//!
//! The principal type is `ChunkRanges`: one per array and fixed indices (channel, time point),
//! a state and a `(min, max)` per chunk of the spatial chunk grid. A chunk's range is taken the
//! first time it is decoded (of the voxels as the volume sees them: after the importer's type
//! conversion, NaN left out, +-Inf as +-f32::MAX), and a chunk whose key does not exist is
//! recorded as the fill value without reading anything. A chunk known to hold one value (a
//! missing one, or one whose voxels are all the same) is never asked of the store again: reads
//! fill its part of a box directly.
//!
//! The cache is a folder ([`cache_dir`]) holding one file per array; a file names its key in
//! full (the store's identity, the array's metadata document, the fixed indices and the
//! decoding) and ends with a CRC32C, so a corrupt, truncated or foreign file is ignored. Files
//! are written whole under a temporary name and renamed, and the folder is kept under
//! [`CACHE_DIR_BYTES`] by removing the oldest files.

use super::ZarrSource;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use voxcast_format::{checksum, DType};
use voxcast_volume::{RangeCounts, VolumeError};
use zarrs::array::{ArrayBytes, CodecOptions};

/// Chunks of one array whose ranges are kept (beyond it, the array is read as without ranges).
pub(crate) const MAX_CHUNKS: u64 = 1 << 21;

/// The cache folder's size cap: past it, the files least recently written are removed.
pub const CACHE_DIR_BYTES: u64 = 256 << 20;

const MAGIC: &[u8; 8] = b"VXCRNG01";
/// The least time between two writes of a cache file while the volume is open.
const SAVE_INTERVAL: std::time::Duration = std::time::Duration::from_secs(5);

/// Entry bytes in a file: chunk index (u64), state (u8), min and max (f64 bits).
const ENTRY_BYTES: usize = 25;

/// A chunk's state.
const UNKNOWN: u8 = 0;
/// Range known; voxels differ.
const KNOWN: u8 = 1;
/// The key does not exist: every voxel is the fill value.
const FILL: u8 = 2;
/// Every voxel has one value, `min` (finite, same bits: exact as f64).
const UNIFORM: u8 = 3;

/// The range cache's folder: `$VOXCAST_CACHE_DIR` (an empty value turns the cache off), else
/// `$XDG_CACHE_HOME/voxcast`, else `~/.cache/voxcast`; its `chunk-ranges` subfolder.
pub fn cache_dir() -> Option<PathBuf> {
    let base = match std::env::var_os("VOXCAST_CACHE_DIR") {
        Some(v) if v.is_empty() => return None,
        Some(v) => PathBuf::from(v),
        None => match std::env::var_os("XDG_CACHE_HOME").filter(|v| !v.is_empty()) {
            Some(x) => PathBuf::from(x).join("voxcast"),
            None => PathBuf::from(std::env::var_os("HOME").filter(|v| !v.is_empty())?)
                .join(".cache")
                .join("voxcast"),
        },
    };
    Some(base.join("chunk-ranges"))
}

struct Entry {
    state: AtomicU8,
    min: AtomicU64,
    max: AtomicU64,
}

pub(crate) struct ChunkRanges {
    /// Chunks along x, y, z.
    grid: [u64; 3],
    entries: Vec<Entry>,
    /// The fill value as the volume sees it, and its range (`None`: not decodable; missing
    /// chunks are then read through zarrs).
    fill: Option<(Vec<u8>, (f64, f64))>,
    known_at_open: u64,
    learned: AtomicU64,
    requests: AtomicU64,
    /// The cache file and the key it must hold; `None`: no cache.
    file: Option<(PathBuf, Vec<u8>)>,
    /// `learned` at the last save, and when it was.
    saved: Mutex<(u64, Option<std::time::Instant>)>,
    /// A save failed (read-only folder, say): no more tries.
    broken: AtomicBool,
}

impl ChunkRanges {
    fn index(&self, c: [u64; 3]) -> usize {
        ((c[2] * self.grid[1] + c[1]) * self.grid[0] + c[0]) as usize
    }

    fn get(&self, i: usize) -> (u8, f64, f64) {
        let e = &self.entries[i];
        let s = e.state.load(Ordering::Acquire);
        (
            s,
            f64::from_bits(e.min.load(Ordering::Relaxed)),
            f64::from_bits(e.max.load(Ordering::Relaxed)),
        )
    }

    fn set(&self, i: usize, state: u8, (lo, hi): (f64, f64)) {
        let e = &self.entries[i];
        e.min.store(lo.to_bits(), Ordering::Relaxed);
        e.max.store(hi.to_bits(), Ordering::Relaxed);
        // Two readers may learn the same chunk at once: they store the same values.
        if e.state.swap(state, Ordering::Release) == UNKNOWN {
            self.learned.fetch_add(1, Ordering::Relaxed);
        }
    }

    pub(crate) fn counts(&self) -> RangeCounts {
        RangeCounts {
            known_at_open: self.known_at_open,
            learned: self.learned.load(Ordering::Relaxed),
            requests: self.requests.load(Ordering::Relaxed),
        }
    }

    /// The file's bytes for the entries known now.
    fn encode(&self, key: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(key.len() as u64).to_le_bytes());
        out.extend_from_slice(key);
        for g in self.grid {
            out.extend_from_slice(&g.to_le_bytes());
        }
        let at = out.len();
        out.extend_from_slice(&0u64.to_le_bytes());
        let mut n = 0u64;
        for i in 0..self.entries.len() {
            let (s, lo, hi) = self.get(i);
            if s != UNKNOWN {
                out.extend_from_slice(&(i as u64).to_le_bytes());
                out.push(s);
                out.extend_from_slice(&lo.to_bits().to_le_bytes());
                out.extend_from_slice(&hi.to_bits().to_le_bytes());
                n += 1;
            }
        }
        out[at..at + 8].copy_from_slice(&n.to_le_bytes());
        let crc = checksum(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out
    }

    /// Take the entries of a cache file's bytes, or nothing (returns 0) when any check fails:
    /// the magic, the CRC32C, the key, the grid, every entry's index, state and range.
    fn decode(&self, bytes: &[u8], key: &[u8]) -> u64 {
        let parsed = (|| -> Option<Vec<(usize, u8, f64, f64)>> {
            let (body, crc) = bytes.split_at_checked(bytes.len().checked_sub(4)?)?;
            if checksum(body).to_le_bytes() != crc || body.get(..8)? != MAGIC {
                return None;
            }
            let mut at = 8usize;
            let mut take = |n: usize| -> Option<&[u8]> {
                let s = body.get(at..at.checked_add(n)?)?;
                at += n;
                Some(s)
            };
            let u64_at = |b: &[u8]| u64::from_le_bytes(b.try_into().unwrap_or([0xff; 8]));
            let klen = u64_at(take(8)?) as usize;
            if take(klen)? != key {
                return None;
            }
            for g in self.grid {
                if u64_at(take(8)?) != g {
                    return None;
                }
            }
            let n = u64_at(take(8)?);
            if n > self.entries.len() as u64 {
                return None;
            }
            let slab = take(n as usize * ENTRY_BYTES)?;
            if at != body.len() {
                return None;
            }
            let mut v = Vec::with_capacity(n as usize);
            for e in slab.chunks_exact(ENTRY_BYTES) {
                let i = u64_at(&e[..8]);
                let (s, lo, hi) = (
                    e[8],
                    f64::from_bits(u64_at(&e[9..17])),
                    f64::from_bits(u64_at(&e[17..])),
                );
                let ok = i < self.entries.len() as u64
                    && matches!(s, KNOWN | FILL | UNIFORM)
                    && !lo.is_nan()
                    && !hi.is_nan()
                    && (lo <= hi || (lo == f64::INFINITY && hi == f64::NEG_INFINITY))
                    && (s != UNIFORM || (lo == hi && lo.is_finite()))
                    && (s != FILL || self.fill.as_ref().is_some_and(|f| f.1 == (lo, hi)));
                if !ok {
                    return None;
                }
                v.push((i as usize, s, lo, hi));
            }
            Some(v)
        })();
        let Some(v) = parsed else {
            return 0;
        };
        for &(i, s, lo, hi) in &v {
            let e = &self.entries[i];
            e.min.store(lo.to_bits(), Ordering::Relaxed);
            e.max.store(hi.to_bits(), Ordering::Relaxed);
            e.state.store(s, Ordering::Release);
        }
        v.len() as u64
    }

    /// Write the cache file if ranges were learned since the last write (temp file + rename),
    /// and, unless `now`, at least [`SAVE_INTERVAL`] after it (frames come fast in the viewer).
    /// A failure only turns saving off.
    pub(crate) fn save(&self, now: bool) {
        let Some((path, key)) = &self.file else {
            return;
        };
        let mut saved = self.saved.lock().unwrap_or_else(|e| e.into_inner());
        let learned = self.learned.load(Ordering::Relaxed);
        let early = saved.1.is_some_and(|t| t.elapsed() < SAVE_INTERVAL);
        if learned == saved.0 || (early && !now) || self.broken.load(Ordering::Relaxed) {
            return;
        }
        let bytes = self.encode(key);
        let Some(dir) = path.parent() else {
            return;
        };
        static SEQ: AtomicU64 = AtomicU64::new(0);
        let tmp = dir.join(format!(
            ".tmp-{}-{}",
            std::process::id(),
            SEQ.fetch_add(1, Ordering::Relaxed)
        ));
        let done = std::fs::create_dir_all(dir)
            .and_then(|()| std::fs::write(&tmp, &bytes))
            .and_then(|()| std::fs::rename(&tmp, path));
        if done.is_err() {
            let _ = std::fs::remove_file(&tmp);
            self.broken.store(true, Ordering::Relaxed);
            return;
        }
        *saved = (learned, Some(std::time::Instant::now()));
        trim_dir(dir, path);
    }
}

impl Drop for ChunkRanges {
    fn drop(&mut self) {
        self.save(true);
    }
}

/// Keep the cache folder under [`CACHE_DIR_BYTES`]: remove the files least recently written
/// (never `keep`, the one just written).
fn trim_dir(dir: &Path, keep: &Path) {
    let Ok(list) = std::fs::read_dir(dir) else {
        return;
    };
    let mut files: Vec<(std::time::SystemTime, u64, PathBuf)> = list
        .flatten()
        .filter_map(|e| {
            let m = e.metadata().ok()?;
            let t = m.modified().ok()?;
            m.is_file().then(|| (t, m.len(), e.path()))
        })
        .collect();
    let mut total: u64 = files.iter().map(|f| f.1).sum();
    files.sort();
    for (_, len, p) in files {
        if total <= CACHE_DIR_BYTES {
            break;
        }
        if p != keep && std::fs::remove_file(&p).is_ok() {
            total -= len;
        }
    }
}

/// The smallest and largest of `n` voxels of type `dtype` (NaN left out, +-Inf as
/// +-f32::MAX), and whether they are all one finite value with the same bits.
fn range_of(dtype: DType, bytes: &[u8]) -> ((f64, f64), bool) {
    fn fold<const S: usize>(bytes: &[u8], val: impl Fn([u8; S]) -> f64) -> ((f64, f64), bool) {
        let first = bytes.get(..S);
        let mut same = true;
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for c in bytes.chunks_exact(S) {
            same &= Some(c) == first;
            let v = val(c.try_into().unwrap_or([0; S]));
            if !v.is_nan() {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
        let uniform = same && first.is_some() && lo == hi && lo.is_finite() && lo.abs() < f32::MAX as f64;
        ((lo, hi), uniform)
    }
    match dtype {
        DType::U8 => fold(bytes, |b: [u8; 1]| b[0] as f64),
        DType::I8 => fold(bytes, |b: [u8; 1]| b[0] as i8 as f64),
        DType::U16 => fold(bytes, |b| u16::from_ne_bytes(b) as f64),
        DType::I16 => fold(bytes, |b| i16::from_ne_bytes(b) as f64),
        DType::U32 => fold(bytes, |b| u32::from_ne_bytes(b) as f64),
        DType::F32 => fold(bytes, |b| {
            let v = f32::from_ne_bytes(b);
            // The volume stores +-Inf as +-f32::MAX (as `convert` does).
            if v.is_infinite() {
                v.signum() as f64 * f32::MAX as f64
            } else {
                v as f64
            }
        }),
    }
}

/// The bytes of one voxel of `dtype` holding `v` (a value `range_of` found uniform: exact).
fn voxel_bytes(dtype: DType, v: f64) -> Vec<u8> {
    match dtype {
        DType::U8 => vec![v as u8],
        DType::I8 => vec![v as i8 as u8],
        DType::U16 => (v as u16).to_ne_bytes().to_vec(),
        DType::I16 => (v as i16).to_ne_bytes().to_vec(),
        DType::U32 => (v as u32).to_ne_bytes().to_vec(),
        DType::F32 => (v as f32).to_ne_bytes().to_vec(),
    }
}

/// Copy or fill the part `[lo, lo + n)` (volume voxels) of a box: `src` is `None` to fill with
/// `value`, else a buffer over `[slo, slo + ssize)`; `dst` is the box `[dlo, dlo + dsize)`.
#[allow(clippy::too_many_arguments)]
fn put(
    vs: usize,
    lo: [u64; 3],
    n: [u64; 3],
    src: Option<(&[u8], [u64; 3], [u64; 3])>,
    value: &[u8],
    dst: &mut [u8],
    dlo: [u64; 3],
    dsize: [u64; 3],
) {
    let row = n[0] as usize * vs;
    for z in lo[2]..lo[2] + n[2] {
        for y in lo[1]..lo[1] + n[1] {
            let d = (((z - dlo[2]) * dsize[1] + (y - dlo[1])) * dsize[0] + (lo[0] - dlo[0])) as usize * vs;
            let d = &mut dst[d..d + row];
            match src {
                Some((s, slo, ssize)) => {
                    let at = (((z - slo[2]) * ssize[1] + (y - slo[1])) * ssize[0] + (lo[0] - slo[0])) as usize * vs;
                    d.copy_from_slice(&s[at..at + row]);
                }
                None => {
                    for v in d.chunks_exact_mut(vs) {
                        v.copy_from_slice(value);
                    }
                }
            }
        }
    }
}

/// A chunk's position in the spatial chunk grid, and the first voxel and voxel counts (x, y,
/// z) of its part inside the array.
type ChunkBox = ([u64; 3], [u64; 3], [u64; 3]);

impl ZarrSource {
    /// Keep per-chunk ranges for this array, loading them from the cache in `dir` (none: no
    /// cache). An array of more than [`MAX_CHUNKS`] chunks keeps none.
    pub(crate) fn enable_ranges(&mut self, dir: Option<&Path>) {
        let cg = self.array.chunk_grid_shape().to_vec();
        let mut grid = [1u64; 3];
        for (d, s) in self.spatial.iter().enumerate() {
            if let Some(k) = s {
                grid[*k] = cg[d];
            }
        }
        let count = grid.iter().try_fold(1u64, |a, &g| a.checked_mul(g));
        if count.is_none_or(|c| c > MAX_CHUNKS) {
            return;
        }
        let fill = self.fill_voxel().map(|f| {
            let r = range_of(self.decode.out, &f).0;
            (f, r)
        });
        let mut r = ChunkRanges {
            grid,
            entries: (0..count.unwrap_or(0))
                .map(|_| Entry {
                    state: AtomicU8::new(UNKNOWN),
                    min: AtomicU64::new(0),
                    max: AtomicU64::new(0),
                })
                .collect(),
            fill,
            known_at_open: 0,
            learned: AtomicU64::new(0),
            requests: AtomicU64::new(0),
            file: None,
            saved: Mutex::new((0, None)),
            broken: AtomicBool::new(false),
        };
        if let Some((path, key)) = dir.and_then(|d| self.cache_key().map(|k| (d, k))).map(|(d, key)| {
            let name = format!(
                "{:08x}{:08x}.ranges",
                checksum(&key),
                voxcast_format::checksum_append(0x5678_9abc, &key)
            );
            (d.join(name), key)
        }) {
            let cap = (MAGIC.len() + 8 + key.len() + 32) as u64 + count.unwrap_or(0) * ENTRY_BYTES as u64 + 4;
            let bytes = std::fs::metadata(&path)
                .ok()
                .filter(|m| m.is_file() && m.len() <= cap)
                .and_then(|_| std::fs::read(&path).ok());
            if let Some(b) = bytes {
                r.known_at_open = r.decode(&b, &key);
            }
            r.file = Some((path, key));
        }
        self.ranges = Some(r);
    }

    /// The cache key: the store's identity (the array's canonical path, and its metadata file's
    /// length and modification time, so a store rewritten in place gets a new key), the metadata
    /// document, the fixed indices and the decoding.
    fn cache_key(&self) -> Option<Vec<u8>> {
        let (_, meta, _) = super::node_at(&self.store, &self.array_path).ok()?;
        let id = match self.store.local_dir() {
            Some(_) => {
                let file = ["zarr.json", ".zarray"]
                    .iter()
                    .map(|f| self.path.join(f))
                    .find(|p| p.is_file())?;
                let m = std::fs::metadata(&file).ok()?;
                let t = m.modified().ok()?.duration_since(std::time::UNIX_EPOCH).ok()?;
                format!(
                    "{}\n{}\n{}",
                    std::fs::canonicalize(&self.path).ok()?.display(),
                    m.len(),
                    t.as_nanos()
                )
            }
            // A remote store: its URL (a store rewritten there under the same metadata is not
            // seen; docs/in-place.md).
            None => format!("{}\n{}", self.store.name(), self.array_path),
        };
        let fixed = format!("{:?} {:?} {:?}", self.spatial, self.fixed, self.decode);
        Some(format!("{id}\n{meta}\n{fixed}").into_bytes())
    }

    /// The fill value as one voxel of the volume's type, when zarrs gives it in the stored type.
    pub(super) fn fill_voxel(&self) -> Option<Vec<u8>> {
        let fill = self.array.fill_value().as_ne_bytes();
        if fill.len() != self.decode.src.size() {
            return None;
        }
        let mut out = vec![0u8; self.decode.out.size()];
        // Decoded like any element (zarrs gives native byte order, which `decode` expects).
        self.decode.run(fill, 1, 1, &mut out);
        Some(out)
    }

    /// The chunk (in the spatial grid) and the volume box of its voxels of chunk `idx` (array
    /// indices), bounded by the array.
    fn chunk_box(&self, idx: &[u64]) -> Result<ChunkBox, String> {
        let sub = self.array.chunk_subset_bounded(idx).map_err(|e| e.to_string())?;
        let (mut c, mut lo, mut n) = ([0u64; 3], [0u64; 3], [1u64; 3]);
        for (d, s) in self.spatial.iter().enumerate() {
            if let Some(k) = s {
                (c[*k], lo[*k], n[*k]) = (idx[d], sub.start()[d], sub.shape()[d]);
            }
        }
        Ok((c, lo, n))
    }

    /// The voxels of chunk `c` (its box `[clo, clo + cn)` inside the array), from the image's
    /// shared cache of decoded chunks or decoded (and kept there).
    fn chunk_voxels(&self, idx: &[u64], c: [u64; 3], clo: [u64; 3], cn: [u64; 3]) -> Result<Arc<Vec<u8>>, String> {
        if let Some((cache, id)) = &self.decoded {
            if let Some(v) = cache.get((*id, c)) {
                return Ok(v);
            }
        }
        let v = Arc::new(self.retrieve_chunk(idx, clo, cn)?);
        if let Some((cache, id)) = &self.decoded {
            cache.insert((*id, c), v.clone());
        }
        Ok(v)
    }

    /// The voxels (in the volume's type) of chunk `idx` (array indices), whose part in the
    /// volume is the box `[clo, clo + cn)`: the whole chunk decoded (one read of its key, as a
    /// cache of decoded chunks must: a subset would let zarrs read byte ranges of an
    /// uncompressed chunk, one request each over HTTP), then cut to that box.
    fn retrieve_chunk(&self, idx: &[u64], clo: [u64; 3], cn: [u64; 3]) -> Result<Vec<u8>, String> {
        let ranges = self.array_ranges(clo, cn).ok_or("chunk outside the array")?;
        let whole = self.array.chunk_subset(idx).map_err(|e| e.to_string())?;
        // One thread, as in `read_box`.
        let bytes: ArrayBytes<'static> = self
            .array
            .retrieve_chunk_opt(idx, &CodecOptions::default().with_concurrent_target(1))
            .map_err(|e| e.to_string())?;
        let raw = bytes.into_fixed().map_err(|e| e.to_string())?;
        let es = self.decode.src.size();
        let shape = whole.shape();
        if raw.len() as u64 != shape.iter().product::<u64>() * es as u64 {
            return Err(format!("decoded {} bytes for a chunk of {shape:?}", raw.len()));
        }
        let count = cn.iter().product::<u64>() as usize;
        let mut part = Vec::with_capacity(count * es);
        // C order: every run along the last axis of the box, in order.
        let start: Vec<u64> = ranges.iter().zip(whole.start()).map(|(r, s)| r.start - s).collect();
        let len: Vec<u64> = ranges.iter().map(|r| r.end - r.start).collect();
        let nd = shape.len();
        let runs: u64 = len[..nd - 1].iter().product();
        let mut at = vec![0u64; nd - 1];
        for _ in 0..runs {
            let mut off = 0u64;
            for d in 0..nd {
                let i = if d < nd - 1 { start[d] + at[d] } else { start[d] };
                off = off * shape[d] + i;
            }
            let from = off as usize * es;
            part.extend_from_slice(&raw[from..from + len[nd - 1] as usize * es]);
            for d in (0..nd - 1).rev() {
                at[d] += 1;
                if at[d] < len[d] {
                    break;
                }
                at[d] = 0;
            }
        }
        let mut out = vec![0u8; count * self.decode.out.size()];
        self.decode.run(&part, 1, count, &mut out);
        Ok(out)
    }

    /// `read_box` chunk by chunk, learning each chunk's range the first time it is decoded or
    /// found missing, and filling the part of a chunk known to be one value without a request.
    pub(super) fn read_box_by_chunk(
        &self,
        r: Option<&ChunkRanges>,
        origin: [u64; 3],
        size: [u64; 3],
        out: &mut [u8],
    ) -> Result<(), VolumeError> {
        let err = |e: String| VolumeError::Invalid(format!("{}: {e}", self.path.display()));
        let ranges = self
            .array_ranges(origin, size)
            .ok_or_else(|| VolumeError::Invalid(format!("box {origin:?}+{size:?} is outside {:?}", self.dims)))?;
        let chunks = self
            .array
            .chunks_in_array_subset(&zarrs::array::ArraySubset::new_with_ranges(&ranges))
            .map_err(|e| err(e.to_string()))?
            .ok_or_else(|| err("no chunk grid for the box".into()))?;
        let (dt, vs) = (self.decode.out, self.decode.out.size());
        let end = [0, 1, 2].map(|a| origin[a] + size[a]);
        if self.store.remote().is_some() {
            self.check_remote_chunks(r, &chunks).map_err(err)?;
        }
        for idx in chunks.indices() {
            let (c, clo, cn) = self.chunk_box(&idx).map_err(err)?;
            let i = r.map_or(0, |r| r.index(c));
            // The part of the box in this chunk.
            let plo = [0, 1, 2].map(|a| clo[a].max(origin[a]));
            let pn = [0, 1, 2].map(|a| (clo[a] + cn[a]).min(end[a]) - plo[a]);
            let put_value = |v: &[u8], out: &mut [u8]| put(vs, plo, pn, None, v, out, origin, size);
            let (state, lo, _) = r.map_or((UNKNOWN, 0.0, 0.0), |r| r.get(i));
            let fill = r.and_then(|r| r.fill.as_ref());
            match (state, fill) {
                (FILL, Some((f, _))) => {
                    put_value(f, out);
                    continue;
                }
                (UNIFORM, _) => {
                    put_value(&voxel_bytes(dt, lo), out);
                    continue;
                }
                _ => {}
            }
            if let Some(r) = r {
                r.requests.fetch_add(1, Ordering::Relaxed);
            }
            let key = self.array.chunk_key(&idx);
            // A local chunk file that does not exist is the fill value, known without reading
            // (a remote one is found by the check's request: a 404 is the fill value too).
            if let (UNKNOWN, Some(r), Some((f, fr)), Some(dir)) = (state, r, fill, self.store.local_dir()) {
                let file = dir.join(key.as_str().trim_start_matches('/'));
                if matches!(std::fs::symlink_metadata(&file), Err(e) if e.kind() == std::io::ErrorKind::NotFound) {
                    r.set(i, FILL, *fr);
                    put_value(f, out);
                    continue;
                }
            }
            // Decompresses within its shape's size, checked before zarrs decodes it.
            self.guard.check(&idx, &self.store, key.as_str()).map_err(err)?;
            let v = self.chunk_voxels(&idx, c, clo, cn).map_err(err)?;
            if let (UNKNOWN, Some(r)) = (state, r) {
                // First decode: the whole chunk (its voxels in the array), for its range.
                let (range, uniform) = range_of(dt, &v);
                r.set(i, if uniform { UNIFORM } else { KNOWN }, range);
            }
            put(vs, plo, pn, Some((&v, clo, cn)), &[], out, origin, size);
        }
        Ok(())
    }

    /// Check (so fetch, and keep for the decode) together the chunks of a box of a remote store
    /// that the loop of [`read_box_by_chunk`](Self::read_box_by_chunk) will read
    /// ([`check_chunks`](ZarrSource::check_chunks)): its requests are then in flight at once,
    /// not one after the other.
    fn check_remote_chunks(&self, r: Option<&ChunkRanges>, chunks: &zarrs::array::ArraySubset) -> Result<(), String> {
        let mut wanted = Vec::new();
        for idx in chunks.indices() {
            let (c, _, _) = self.chunk_box(&idx)?;
            let state = r.map_or(UNKNOWN, |r| r.get(r.index(c)).0);
            if !matches!(state, FILL | UNIFORM) {
                wanted.push(idx);
            }
        }
        if wanted.len() < 2 {
            return Ok(());
        }
        self.check_chunks(&wanted)
    }

    /// The range of the volume box `[origin, origin + size)` when every chunk it overlaps is
    /// known.
    pub(crate) fn box_range(&self, origin: [u64; 3], size: [u64; 3]) -> Option<(f64, f64)> {
        let r = self.ranges.as_ref()?;
        let ranges = self.array_ranges(origin, size)?;
        let chunks = self
            .array
            .chunks_in_array_subset(&zarrs::array::ArraySubset::new_with_ranges(&ranges))
            .ok()??;
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for idx in chunks.indices() {
            let mut c = [0u64; 3];
            for (d, s) in self.spatial.iter().enumerate() {
                if let Some(k) = s {
                    c[*k] = idx[d];
                }
            }
            let (s, a, b) = r.get(r.index(c));
            if s == UNKNOWN {
                return None;
            }
            (lo, hi) = (lo.min(a), hi.max(b));
        }
        Some((lo, hi))
    }

    pub(crate) fn range_counts(&self) -> RangeCounts {
        self.ranges.as_ref().map(ChunkRanges::counts).unwrap_or_default()
    }

    pub(crate) fn save_ranges(&self) {
        if let Some(r) = &self.ranges {
            r.save(false);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_leave_nan_out_and_clamp_infinities() {
        let f: Vec<u8> = [1.5f32, f32::NAN, -f32::INFINITY, 2.0]
            .iter()
            .flat_map(|v| v.to_ne_bytes())
            .collect();
        assert_eq!(range_of(DType::F32, &f), ((-(f32::MAX as f64), 2.0), false));
        let nan: Vec<u8> = [f32::NAN; 3].iter().flat_map(|v| v.to_ne_bytes()).collect();
        assert_eq!(range_of(DType::F32, &nan), ((f64::INFINITY, f64::NEG_INFINITY), false));
        let same: Vec<u8> = [7i16; 4].iter().flat_map(|v| v.to_ne_bytes()).collect();
        assert_eq!(range_of(DType::I16, &same), ((7.0, 7.0), true));
        assert_eq!(voxel_bytes(DType::I16, 7.0), 7i16.to_ne_bytes());
        // -0.0 and 0.0 compare equal but are not the same bits: not uniform.
        let zeros: Vec<u8> = [0.0f32, -0.0].iter().flat_map(|v| v.to_ne_bytes()).collect();
        assert!(!range_of(DType::F32, &zeros).1);
    }
}
