//! Zarr v2 and v3 arrays and OME-Zarr 0.4/0.5 multiscale images, read chunk by chunk with
//! `zarrs` (blosc, zstd, gzip, sharding, crc32c).
//!
//! A store folder that is an array is read as is. A group is read through its OME `multiscales`
//! metadata: level 0 (the finest dataset) unless `--level N` is given, or any array named with
//! `--array PATH`. Every path taken from the user or from metadata is checked here before it
//! reaches the store: relative, `/`-separated, no empty, `.` or `..` components, no backslashes
//! (the `zarrs` filesystem store does not check). Metadata files are capped at
//! [`limits::MAX_HEADER_BYTES`]; an uncompressed chunk (or, for sharded arrays, an inner chunk)
//! may hold at most [`limits::MAX_DECODED_UNIT`] bytes, and each chunk is checked to decompress
//! to no more than its shape allows, with bounded memory, before `zarrs` decodes it
//! ([`zarr_guard`]).
//!
//! Axes: OME `axes` (type or name), else zarr v3 `dimension_names` (`t`, `c`, `z`, `y`, `x`), else
//! all spatial. The three spatial axes are x, y, z from fastest to slowest; `t` is chosen with
//! `--time`, `c` with `--channel`. Spacing and origin come from the dataset's `scale` and
//! `translation` transformations (times the multiscale's own, when present).

use crate::element::{Decode, SrcType};
use crate::error::ImportError;
use crate::select::{select, Axis, AxisKind};
use crate::store::{join_key, Store};
use crate::zarr_guard::{self, ChunkGuard};
use crate::{limits, ImportOptions};
use rayon::prelude::*;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use voxcast_format::DType;
use voxcast_volume::{Endian, VolumeError, VolumeSource};
use zarrs::array::chunk_cache::{ChunkCache, ChunkCacheDecodedLruSizeLimit};
use zarrs::array::{Array, ArrayBytes, ArraySubset, CodecOptions};
use zarrs::storage::ReadableStorageTraits;

mod chunk_ranges;
pub mod decoded;
pub use chunk_ranges::{cache_dir, CACHE_DIR_BYTES};

/// Whether `dir` is a Zarr store (array or group, v2 or v3).
pub fn is_zarr(dir: &Path) -> bool {
    ["zarr.json", ".zarray", ".zgroup", ".zattrs"]
        .iter()
        .any(|f| dir.join(f).is_file())
}

/// Check a store key or array path: relative, `/`-separated, no empty, `.` or `..` components.
pub fn validate_key(key: &str) -> Result<(), String> {
    let k = key.trim_end_matches('/');
    if k.is_empty() {
        return Ok(());
    }
    if k.starts_with('/') || k.contains('\\') || k.contains('\0') || k.contains(':') {
        return Err(format!(
            "array path '{key}' must be relative, '/'-separated and without ':' or '\\'"
        ));
    }
    if k.split('/').any(|c| c.is_empty() || c == "." || c == "..") {
        return Err(format!("array path '{key}' has an empty, '.' or '..' component"));
    }
    Ok(())
}

/// A node's metadata: (is an array, array metadata, attributes), for the folder `dir`.
pub(crate) fn node(dir: &Path) -> Result<(bool, Value, Value), ImportError> {
    node_at(&Store::local(dir)?, "")
}

/// The metadata of the node at `prefix` of `store`: (is an array, array metadata, attributes).
pub(crate) fn node_at(store: &Store, prefix: &str) -> Result<(bool, Value, Value), ImportError> {
    if let Some(v) = store.get_json(&join_key(prefix, "zarr.json"))? {
        let is_array = v["node_type"] == "array";
        let attrs = v.get("attributes").cloned().unwrap_or(Value::Null);
        return Ok((is_array, v, attrs));
    }
    let attrs = store.get_json(&join_key(prefix, ".zattrs"))?.unwrap_or(Value::Null);
    match store.get_json(&join_key(prefix, ".zarray"))? {
        Some(a) => Ok((true, a, attrs)),
        None => Ok((false, Value::Null, attrs)),
    }
}

/// The OME multiscales list of a group's attributes (0.4: top level; 0.5: under `ome`).
pub(crate) fn multiscales(attrs: &Value) -> Option<&Value> {
    attrs
        .get("multiscales")
        .or_else(|| attrs.get("ome").and_then(|o| o.get("multiscales")))
}

/// Element type from array metadata (v3 `data_type` name or v2 `dtype` string).
fn src_type(path: &Path, meta: &Value) -> Result<SrcType, ImportError> {
    let name = meta
        .get("data_type")
        .or_else(|| meta.get("dtype"))
        .and_then(Value::as_str)
        .ok_or_else(|| ImportError::invalid(path, "array metadata has no string data_type/dtype"))?;
    let n = name.trim_start_matches(['<', '>', '|', '=']);
    Ok(match n {
        "uint8" | "u1" => SrcType::U8,
        "int8" | "i1" => SrcType::I8,
        "uint16" | "u2" => SrcType::U16,
        "int16" | "i2" => SrcType::I16,
        "uint32" | "u4" => SrcType::U32,
        "int32" | "i4" => SrcType::I32,
        "uint64" | "u8" => SrcType::U64,
        "int64" | "i8" => SrcType::I64,
        "float32" | "f4" => SrcType::F32,
        "float64" | "f8" => SrcType::F64,
        other => return Err(ImportError::unsupported(path, format!("zarr data type '{other}'"))),
    })
}

fn axis_kind(name: &str, typ: Option<&str>) -> AxisKind {
    match typ {
        Some("time") => return AxisKind::Time,
        Some("channel") => return AxisKind::Channel,
        Some("space") => return AxisKind::Space,
        _ => {}
    }
    match name.to_ascii_lowercase().as_str() {
        "t" | "time" => AxisKind::Time,
        "c" | "channel" | "ch" => AxisKind::Channel,
        "x" | "y" | "z" => AxisKind::Space,
        _ => AxisKind::Other,
    }
}

/// Scale and translation of a list of coordinate transformations.
fn transforms(v: Option<&Value>, n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut scale = vec![1.0; n];
    let mut trans = vec![0.0; n];
    for t in v.and_then(Value::as_array).into_iter().flatten() {
        let nums = |k: &str| -> Option<Vec<f64>> {
            let a = t.get(k)?.as_array()?;
            (a.len() == n).then(|| a.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect())
        };
        match t.get("type").and_then(Value::as_str) {
            Some("scale") => {
                if let Some(s) = nums("scale") {
                    for i in 0..n {
                        scale[i] *= s[i];
                        trans[i] *= s[i];
                    }
                }
            }
            Some("translation") => {
                if let Some(s) = nums("translation") {
                    for i in 0..n {
                        trans[i] += s[i];
                    }
                }
            }
            _ => {}
        }
    }
    (scale, trans)
}

/// A Zarr array as a [`VolumeSource`].
pub struct ZarrSource {
    array: Array<dyn ReadableStorageTraits>,
    path: PathBuf,
    /// The store (chunk keys are relative to its root).
    store: Store,
    /// The array's path in the store (`""`: the store's root is the array).
    array_path: String,
    /// Bounds each chunk's decompression before zarrs decodes it.
    guard: ChunkGuard,
    /// Per array dimension (C order): `Some(k)` = spatial axis k (0 = x), `None` = fixed at `fixed[d]`.
    spatial: Vec<Option<usize>>,
    fixed: Vec<u64>,
    dims: [u64; 3],
    decode: Decode,
    spacing: [f64; 3],
    origin: [f64; 3],
    /// The group is an OME-Zarr `image-label`.
    labels: bool,
    /// Decoded chunks kept for the next boxes (reading in place: neighbouring bricks share
    /// chunks), or none (converting reads each chunk about once).
    cache: Option<ChunkCacheDecodedLruSizeLimit>,
    /// Per-chunk value ranges, when reading in place keeps them ([`chunk_ranges`]).
    ranges: Option<chunk_ranges::ChunkRanges>,
    /// Reading in place with chunk ranges: the image's decoded chunks, shared by its levels,
    /// and this level's index among them.
    decoded: Option<(Arc<decoded::DecodedChunks>, u32)>,
}

impl ZarrSource {
    /// Keep decoded chunks in `cache`, shared with the image's other levels (`id` tells this
    /// one's apart). Used with chunk ranges only: the whole-box reads keep their own cache.
    pub(crate) fn share_decoded(&mut self, cache: Arc<decoded::DecodedChunks>, id: u32) {
        self.decoded = Some((cache, id));
    }

    /// Check the chunks `indices` (each decompresses within its shape's size) before zarrs
    /// decodes them: in parallel on the caller's rayon pool, or for a remote store one thread a
    /// chunk, so their requests are in flight together (the store bounds how many) and the
    /// bodies fetched are kept for the decode that follows.
    fn check_chunks<I: AsRef<[u64]> + Sync>(&self, indices: &[I]) -> Result<(), String> {
        let check = |idx: &[u64]| {
            let key = self.array.chunk_key(idx);
            self.guard.check(idx, &self.store, key.as_str())
        };
        if self.store.remote().is_none() {
            return indices.par_iter().try_for_each(|idx| check(idx.as_ref()));
        }
        std::thread::scope(|s| {
            let checks: Vec<_> = indices.iter().map(|idx| s.spawn(move || check(idx.as_ref()))).collect();
            checks
                .into_iter()
                .try_for_each(|c| c.join().unwrap_or_else(|_| Err("a chunk check panicked".to_string())))
        })
    }

    /// The array's index ranges for the volume box `[origin, origin + size)` (the fixed index on
    /// non-spatial axes); `None` when the box is empty or leaves the volume.
    fn array_ranges(&self, origin: [u64; 3], size: [u64; 3]) -> Option<Vec<std::ops::Range<u64>>> {
        let d = self.dims;
        if (0..3).any(|a| size[a] == 0 || origin[a].checked_add(size[a]).is_none_or(|e| e > d[a])) {
            return None;
        }
        Some(
            self.spatial
                .iter()
                .zip(&self.fixed)
                .map(|(s, &f)| match s {
                    Some(k) => origin[*k]..origin[*k] + size[*k],
                    None => f..f + 1,
                })
                .collect(),
        )
    }
}

impl VolumeSource for ZarrSource {
    fn dims(&self) -> [u64; 3] {
        self.dims
    }
    fn dtype(&self) -> DType {
        self.decode.out
    }
    fn spacing(&self) -> [f64; 3] {
        self.spacing
    }
    fn origin(&self) -> [f64; 3] {
        self.origin
    }
    fn labels(&self) -> bool {
        self.labels
    }
    fn input_bytes(&self) -> u64 {
        self.dims.iter().product::<u64>() * self.decode.src.size() as u64
    }
    /// A box whose every chunk (or shard) file is absent holds the fill value: known without
    /// reading or decoding anything.
    fn constant_box(&self, origin: [u64; 3], size: [u64; 3]) -> Option<Vec<u8>> {
        let ranges = self.array_ranges(origin, size)?;
        let chunks = self
            .array
            .chunks_in_array_subset(&ArraySubset::new_with_ranges(&ranges))
            .ok()??;
        for idx in chunks.indices() {
            let key = self.array.chunk_key(&idx);
            match self.store.storage().size_key(&key) {
                Ok(None) => {}
                _ => return None,
            }
        }
        self.fill_voxel()
    }
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        // Reading in place (chunk ranges, or an array too large to keep them): chunk by chunk,
        // through the image's shared cache of decoded chunks.
        if self.ranges.is_some() || self.decoded.is_some() {
            return self.read_box_by_chunk(self.ranges.as_ref(), origin, size, out);
        }
        let d = self.dims;
        let ranges = self
            .array_ranges(origin, size)
            .ok_or_else(|| VolumeError::Invalid(format!("box {origin:?}+{size:?} is outside {d:?}")))?;
        let err = |e: String| VolumeError::Invalid(format!("{}: {e}", self.path.display()));
        let subset = ArraySubset::new_with_ranges(&ranges);
        // Every chunk the box touches decompresses within its shape's size, checked first.
        let chunks = self
            .array
            .chunks_in_array_subset(&subset)
            .map_err(|e| err(e.to_string()))?;
        // Checked in parallel on the caller's rayon pool (as zarrs then decodes them): each check
        // holds at most about twice one decoded chunk, so memory stays threads x that bound.
        let indices: Vec<_> = chunks.iter().flat_map(|c| c.indices()).collect();
        self.check_chunks(&indices).map_err(err)?;
        let bytes: ArrayBytes<'static> = match &self.cache {
            // One thread per retrieval: the cache decodes a chunk under its entry's lock, and a
            // decode that forked rayon tasks could steal another retrieval's wait for that same
            // entry and deadlock (seen with 8 threads filling an in-place volume at once).
            // Concurrency comes from the callers, each filling its own brick.
            Some(c) => c.retrieve_array_subset(&subset, &CodecOptions::default().with_concurrent_target(1)),
            None => self.array.retrieve_array_subset(&subset),
        }
        .map_err(|e| err(e.to_string()))?;
        let raw = bytes.into_fixed().map_err(|e| err(e.to_string()))?;
        let n = size.iter().product::<u64>() as usize;
        if raw.len() != n * self.decode.src.size() {
            return Err(err(format!("decoded {} bytes for {n} elements", raw.len())));
        }
        // zarrs decodes to native byte order, which `decode` was built for.
        self.decode.run(&raw, 1, n, out);
        Ok(())
    }
}

/// Open a Zarr array or OME-Zarr image.
pub fn open(path: &Path, opts: &ImportOptions) -> Result<Box<dyn VolumeSource>, ImportError> {
    Ok(Box::new(open_cached(path, opts, 0)?))
}

/// [`open`] with a cache of up to `cache_bytes` of decoded chunks (none for 0).
pub(crate) fn open_cached(path: &Path, opts: &ImportOptions, cache_bytes: u64) -> Result<ZarrSource, ImportError> {
    let root = if path.is_file() {
        path.parent().unwrap_or(Path::new(".")).to_path_buf()
    } else {
        path.to_path_buf()
    };
    open_at(&Store::local(&root)?, opts, cache_bytes)
}

/// [`open_cached`] for the store `store` (a folder, or a remote one).
pub(crate) fn open_at(store: &Store, opts: &ImportOptions, cache_bytes: u64) -> Result<ZarrSource, ImportError> {
    let root = store.display("");
    let (root_is_array, _, root_attrs) = node_at(store, "")?;
    let ms = multiscales(&root_attrs).and_then(|m| m.get(0)).cloned();
    let array_path = match (&opts.array, &ms) {
        (Some(a), _) => {
            if opts.level.is_some() {
                return Err(ImportError::options(&root, "give --array or --level, not both"));
            }
            a.trim_matches('/').to_string()
        }
        (None, Some(m)) => {
            let datasets = m
                .get("datasets")
                .and_then(Value::as_array)
                .ok_or_else(|| ImportError::invalid(&root, "OME multiscales has no 'datasets' list"))?;
            let level = opts.level.unwrap_or(0);
            let ds = datasets.get(level as usize).ok_or_else(|| {
                ImportError::options(
                    &root,
                    format!("--level {level} is out of range: {} levels", datasets.len()),
                )
            })?;
            ds.get("path")
                .and_then(Value::as_str)
                .ok_or_else(|| ImportError::invalid(&root, "OME dataset has no 'path'"))?
                .to_string()
        }
        (None, None) if root_is_array => {
            if opts.level.is_some() {
                return Err(ImportError::options(
                    &root,
                    "--level given but the store is a single array",
                ));
            }
            String::new()
        }
        (None, None) => {
            return Err(ImportError::options(
                &root,
                "the Zarr group has no OME multiscales metadata: name an array with --array PATH",
            ))
        }
    };
    validate_key(&array_path).map_err(|m| ImportError::invalid(&root, m))?;
    let array_dir = store.display(&array_path);
    let (is_array, meta, _) = node_at(store, &array_path)?;
    if !is_array {
        return Err(ImportError::invalid(&array_dir, "is not a Zarr array"));
    }
    let src = src_type(&array_dir, &meta)?;
    let key = format!("/{array_path}");
    let array = Array::open(store.storage(), &key).map_err(|e| ImportError::invalid(&array_dir, e.to_string()))?;
    let cache = if cache_bytes == 0 {
        None
    } else {
        let a = Array::open(store.storage(), &key).map_err(|e| ImportError::invalid(&array_dir, e.to_string()))?;
        Some(ChunkCacheDecodedLruSizeLimit::new(Arc::new(a), cache_bytes))
    };
    let shape = array.shape().to_vec();
    let nd = shape.len();
    if nd == 0 {
        return Err(ImportError::invalid(&array_dir, "a zero-dimensional array"));
    }
    // Cap the decoded size of one chunk (the inner chunk for sharded arrays).
    let chunk = meta
        .get("chunks")
        .or_else(|| meta.pointer("/chunk_grid/configuration/chunk_shape"))
        .and_then(Value::as_array)
        .cloned()
        .unwrap_or_default();
    let inner = meta
        .get("codecs")
        .and_then(Value::as_array)
        .and_then(|c| c.iter().find(|c| c["name"] == "sharding_indexed"))
        .and_then(|c| c.pointer("/configuration/chunk_shape"))
        .and_then(Value::as_array)
        .cloned();
    let unit = inner.unwrap_or(chunk);
    let unit_bytes = unit
        .iter()
        .try_fold(src.size() as u64, |a, v| v.as_u64().and_then(|v| a.checked_mul(v)));
    match unit_bytes {
        Some(b) if b <= limits::MAX_DECODED_UNIT => {}
        _ => {
            return Err(ImportError::limit(
                &array_dir,
                format!(
                    "a chunk of {unit:?} {} elements exceeds the {} byte cap",
                    src.name(),
                    limits::MAX_DECODED_UNIT
                ),
            ))
        }
    }
    let (chunk_layout, chunk_bytes) =
        zarr_guard::layout(&meta, src.size() as u64).map_err(|m| ImportError::unsupported(&array_dir, m))?;
    // Axis meanings, C order.
    let mut kinds = vec![AxisKind::Space; nd];
    let ome_axes = ms
        .as_ref()
        .and_then(|m| m.get("axes"))
        .and_then(Value::as_array)
        .filter(|a| a.len() == nd);
    let names = meta
        .get("dimension_names")
        .and_then(Value::as_array)
        .filter(|a| a.len() == nd);
    if let Some(axes) = ome_axes {
        for (k, a) in kinds.iter_mut().zip(axes) {
            *k = match a {
                Value::String(s) => axis_kind(s, None),
                o => axis_kind(
                    o.get("name").and_then(Value::as_str).unwrap_or(""),
                    o.get("type").and_then(Value::as_str),
                ),
            };
        }
    } else if let Some(names) = names {
        for (k, n) in kinds.iter_mut().zip(names) {
            if let Some(s) = n.as_str() {
                *k = axis_kind(s, None);
            }
        }
    }
    // Fastest first for `select`.
    let axes: Vec<Axis> = (0..nd)
        .rev()
        .map(|d| Axis {
            size: shape[d],
            kind: kinds[d],
        })
        .collect();
    let sel = select(&array_dir, &axes, opts)?;
    limits::check_dims(&array_dir, sel.layout.dims)?;
    let mut spatial = vec![None; nd];
    for (k, a) in sel.axes.iter().enumerate() {
        if let Some(i) = a {
            spatial[nd - 1 - i] = Some(k);
        }
    }
    // The fixed index of each other axis, from the element offset `select` computed.
    let mut fixed = vec![0u64; nd];
    let mut rest = sel.layout.base;
    for i in 0..nd {
        let stride: u64 = shape[i + 1..].iter().product();
        fixed[i] = rest / stride;
        rest %= stride;
    }
    // Spacing and origin: the dataset's transformations, then the multiscale's.
    let (mut spacing, mut origin) = ([1.0; 3], [0.0; 3]);
    if let Some(m) = &ms {
        let ds = m.get("datasets").and_then(Value::as_array).and_then(|d| {
            d.iter()
                .find(|d| d.get("path").and_then(Value::as_str) == Some(array_path.as_str()))
        });
        if let Some(ds) = ds {
            let (s1, t1) = transforms(ds.get("coordinateTransformations"), nd);
            let (s2, t2) = transforms(m.get("coordinateTransformations"), nd);
            for (d, sp) in spatial.iter().enumerate() {
                if let Some(k) = sp {
                    spacing[*k] = s1[d] * s2[d];
                    origin[*k] = t1[d] * s2[d] + t2[d];
                }
            }
        }
    }
    limits::check_spacing(&array_dir, spacing, origin)?;
    let native = if cfg!(target_endian = "big") {
        Endian::Big
    } else {
        Endian::Little
    };
    let decode =
        Decode::new(src, native, None, opts.rescale, None).map_err(|e| ImportError::unsupported(&array_dir, e.0))?;
    Ok(ZarrSource {
        array,
        path: array_dir,
        store: store.clone(),
        array_path: array_path.clone(),
        guard: ChunkGuard::new(chunk_layout, chunk_bytes),
        spatial,
        fixed,
        dims: sel.layout.dims,
        decode,
        spacing,
        origin,
        labels: image_label(&root_attrs),
        cache,
        ranges: None,
        decoded: None,
    })
}

/// Whether a group's attributes mark an OME-Zarr label image (`image-label`; 0.4: top level,
/// 0.5: under `ome`).
fn image_label(attrs: &Value) -> bool {
    attrs.get("image-label").is_some() || attrs.get("ome").and_then(|o| o.get("image-label")).is_some()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_that_leave_the_store_are_refused() {
        for bad in ["../x", "a/../b", "/abs", "a//b", "./a", "a\\b", "c:/x"] {
            assert!(validate_key(bad).is_err(), "{bad}");
        }
        for good in ["", "0", "inner/vol", "s0/"] {
            assert!(validate_key(good).is_ok(), "{good}");
        }
    }

    #[test]
    fn scale_and_translation_compose() {
        let t = serde_json::json!([{"type": "scale", "scale": [2.0, 3.0]}, {"type": "translation", "translation": [1.0, 1.0]}]);
        assert_eq!(transforms(Some(&t), 2), (vec![2.0, 3.0], vec![1.0, 1.0]));
    }
}
