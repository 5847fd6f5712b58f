//! An OME-Zarr multiscale image read in place: its levels serve as the pyramid of a
//! [`TreeVolume`] ([`TreeVolume::from_source`]), without converting (docs/in-place.md).
//!
//! Level `l` of the volume is the store's dataset whose scale is exactly `2^l` times level 0's
//! on every spatial axis, whose translation is level 0's or the pixel-centred `(2^l - 1) / 2`
//! level-0 voxels more, and whose grid reaches the far edge of the volume to within one of its
//! voxels. The geometry's level `l` has `ceil((n - 1) / 2) + 1` voxels per halving, so a store
//! that halves by `floor` or `ceil` lacks a far layer or two; they repeat the store's last one
//! (the converter's filter clamps at the edges the same way). Any other dataset (a factor of 1
//! on an axis, as anisotropic microscopy has, a scale of 2.07 from halving an odd extent, or a
//! shorter grid) is not used, and the volume filters that level from the finer one. Every dataset used goes through the importer's own
//! reader ([`crate::zarr`]): the same axis choice, decoding, key checks and decompression caps
//! as `voxcast convert`.

use crate::store::{is_remote, RemoteOptions, Store};
use crate::zarr::{multiscales, node, node_at, ZarrSource};
use crate::{ImportError, ImportOptions};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use voxcast_format::{Geometry, Header, Layout};
use voxcast_volume::{BrickSource, RangeCounts, RequestStats, TreeVolume, VolumeSource};

/// Decoded chunks kept per store level: a brick shares its chunks with its neighbours (up to 8
/// chunks a brick when both are 64^3, since bricks share a border), so without a cache each chunk
/// would be decoded once per brick over it.
pub const CHUNK_CACHE_BYTES: u64 = 128 << 20;

/// Where one level of an in-place volume comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum LevelOrigin {
    /// Read from the store's dataset at this path: its shape (x, y, z; a layer or two short of
    /// the level's where the store halves by floor or ceil, and those layers repeat its last)
    /// and how far its voxels sit from where the level places them, in level-0 voxels (0, or
    /// `(2^l - 1) / 2` for a store whose translations put voxels at pixel centres).
    Store { path: String, shape: [u64; 3], shift: f64 },
    /// Filtered from the next finer level, brick by brick, on first use.
    Computed,
}

/// An OME-Zarr image opened in place.
pub struct InPlace {
    pub volume: TreeVolume,
    /// Per level of the volume, where its voxels come from.
    pub levels: Vec<LevelOrigin>,
    /// Store datasets not used, and why (one line each).
    pub unused: Vec<String>,
    /// Entries along the store's channel axis (1 without one); the volume reads the one
    /// `ImportOptions::channel` names, channel 0 by default.
    pub channels: u64,
}

/// Whether `dir` is a Zarr group with OME `multiscales` metadata (an image to read in place).
pub fn is_multiscale(dir: &Path) -> bool {
    dir.is_dir() && node(dir).is_ok_and(|(is_array, _, attrs)| !is_array && multiscales(&attrs).is_some())
}

/// Bricks filled at once by a frame's prefetch from a remote store: with up to 8 chunks a
/// brick, enough to keep [`RemoteOptions::parallel`] requests in flight.
const REMOTE_FILLS: usize = 8;

/// The store's levels, in the volume's geometry.
struct Levels {
    /// Per volume level: the store's reader, or `None` (computed).
    readers: Vec<Option<ZarrSource>>,
    /// Per volume level, its dimensions.
    dims: Vec<[u64; 3]>,
    voxel: usize,
    /// The store, for its request counts.
    store: Store,
}

impl BrickSource for Levels {
    fn parallel_fills(&self) -> usize {
        if self.store.remote().is_some() {
            REMOTE_FILLS
        } else {
            1
        }
    }

    fn requests(&self) -> Option<RequestStats> {
        self.store.remote().map(|r| r.stats())
    }

    fn has_level(&self, level: usize) -> bool {
        self.readers.get(level).is_some_and(Option::is_some)
    }

    fn box_range(&self, level: usize, origin: [u64; 3], size: [u64; 3]) -> Option<(f64, f64)> {
        let src = self.readers.get(level)?.as_ref()?;
        // The far layers the store lacks repeat its last (as `read_box` reads them).
        let have = src.dims();
        let lo = [0, 1, 2].map(|a| origin[a].min(have[a] - 1));
        let n = [0, 1, 2].map(|a| (origin[a] + size[a]).min(have[a]) - lo[a]);
        src.box_range(lo, n)
    }

    fn range_counts(&self) -> RangeCounts {
        self.readers
            .iter()
            .flatten()
            .map(ZarrSource::range_counts)
            .fold(RangeCounts::default(), |a, c| RangeCounts {
                known_at_open: a.known_at_open + c.known_at_open,
                learned: a.learned + c.learned,
                requests: a.requests + c.requests,
            })
    }

    fn save_ranges(&self) {
        self.readers.iter().flatten().for_each(ZarrSource::save_ranges);
    }

    fn read_box(&self, level: usize, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), String> {
        let src = self.readers[level]
            .as_ref()
            .ok_or_else(|| format!("level {level} is not in the store"))?;
        let have = src.dims();
        let want = self.dims[level];
        if (0..3).all(|a| origin[a] + size[a] <= have[a]) {
            return src.read_box(origin, size, out).map_err(|e| e.to_string());
        }
        // The box reaches the far layers the store lacks (at most one of its voxels' spacing,
        // checked at open): read what it has, then repeat its last layer outwards.
        if (0..3).any(|a| origin[a] + size[a] > want[a]) {
            return Err(format!("box {origin:?}+{size:?} is outside level {level} ({want:?})"));
        }
        let lo = [0, 1, 2].map(|a| origin[a].min(have[a] - 1));
        let part = [0, 1, 2].map(|a| (origin[a] + size[a]).min(have[a]) - lo[a]);
        let mut got = vec![0u8; part.iter().product::<u64>() as usize * self.voxel];
        src.read_box(lo, part, &mut got).map_err(|e| e.to_string())?;
        let vs = self.voxel;
        // Output index i along an axis reads the store's voxel origin + i, clamped.
        let at = |a: usize, i: usize| ((origin[a] + i as u64).min(have[a] - 1) - lo[a]) as usize;
        let (s, p) = (size.map(|v| v as usize), part.map(|v| v as usize));
        for z in 0..s[2] {
            for y in 0..s[1] {
                let from = (at(2, z) * p[1] + at(1, y)) * p[0];
                let to = (z * s[1] + y) * s[0];
                for x in 0..s[0] {
                    let (f, t) = ((from + at(0, x)) * vs, (to + x) * vs);
                    out[t..t + vs].copy_from_slice(&got[f..f + vs]);
                }
            }
        }
        Ok(())
    }
}

/// Open the OME-Zarr image at `dir` in place with bricks of `brick` voxels. `opts` chooses the
/// time point and channel as for `voxcast convert` (`--array` and `--level` do not apply).
/// Chunk ranges are cached in [`crate::zarr::cache_dir`] (the environment's choice).
pub fn open_in_place(dir: &Path, opts: &ImportOptions, brick: u64) -> Result<InPlace, ImportError> {
    let cache = crate::zarr::cache_dir();
    open_in_place_with(dir, opts, brick, ranges_in(&cache))
}

/// Chunk ranges kept in the range cache `cache` ([`crate::zarr::cache_dir`]), or for the
/// session only without one.
fn ranges_in(cache: &Option<PathBuf>) -> Ranges<'_> {
    cache.as_deref().map_or(Ranges::Session, Ranges::Cached)
}

/// Where an in-place volume keeps the per-chunk value ranges it learns (docs/in-place.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ranges<'a> {
    /// Learned, and kept in the range cache in this folder for the next sessions.
    Cached(&'a Path),
    /// Learned for this session only.
    Session,
    /// Not kept: boxes are read whole through zarrs, nothing is ever skipped as empty (the
    /// reads of the first step of issue 20, kept for comparisons).
    Off,
}

/// [`open_in_place`] with the chunk ranges kept as `ranges` says.
pub fn open_in_place_with(
    dir: &Path,
    opts: &ImportOptions,
    brick: u64,
    ranges: Ranges<'_>,
) -> Result<InPlace, ImportError> {
    open_store_in_place(&Store::local(dir)?, opts, brick, ranges)
}

/// [`open_in_place`] for a folder or a remote store (`http(s)://`, `s3://`; see
/// [`Store::open`]).
pub fn open_location_in_place(
    location: &str,
    remote: &RemoteOptions,
    opts: &ImportOptions,
    brick: u64,
) -> Result<InPlace, ImportError> {
    if !is_remote(location) && !is_multiscale(Path::new(location)) {
        return Err(ImportError::unsupported(
            Path::new(location),
            "reading in place needs an OME-Zarr multiscale image (a group with 'multiscales' metadata)",
        ));
    }
    let cache = crate::zarr::cache_dir();
    open_store_in_place(&Store::open(location, remote)?, opts, brick, ranges_in(&cache))
}

/// [`open_in_place_with`] for the store `store`.
pub fn open_store_in_place(
    store: &Store,
    opts: &ImportOptions,
    brick: u64,
    ranges: Ranges<'_>,
) -> Result<InPlace, ImportError> {
    let enable = |src: &mut ZarrSource| match ranges {
        Ranges::Cached(d) => src.enable_ranges(Some(d)),
        Ranges::Session => src.enable_ranges(None),
        Ranges::Off => {}
    };
    let dir = &store.display("");
    let (is_array, meta, attrs) = node_at(store, "")?;
    if !is_array && meta.is_null() && attrs.is_null() {
        return Err(ImportError::invalid(
            dir,
            "no Zarr metadata here (no zarr.json, .zattrs or .zarray): not a Zarr store",
        ));
    }
    let ms = match (is_array, multiscales(&attrs).and_then(|m| m.get(0))) {
        (false, Some(m)) => m.clone(),
        _ => {
            return Err(ImportError::unsupported(
                dir,
                "reading in place needs an OME-Zarr multiscale image (a group with 'multiscales' metadata); \
                 convert a plain array first with voxcast convert",
            ))
        }
    };
    if opts.array.is_some() || opts.level.is_some() {
        return Err(ImportError::options(
            dir,
            "--array and --level choose what to convert; reading in place uses every level",
        ));
    }
    let datasets = ms
        .get("datasets")
        .and_then(Value::as_array)
        .ok_or_else(|| ImportError::invalid(dir, "OME multiscales has no 'datasets' list"))?;
    let path_of = |k: usize| -> String {
        datasets[k]
            .get("path")
            .and_then(Value::as_str)
            .unwrap_or("?")
            .to_string()
    };
    let open_level = |k: usize| {
        let o = ImportOptions {
            level: Some(k as u64),
            ..opts.clone()
        };
        crate::zarr::open_at(store, &o, CHUNK_CACHE_BYTES)
    };
    // A channel axis with several entries: channel 0 unless one is chosen (one channel a volume).
    let (first, opts, channels) = match open_level(0) {
        Err(ImportError::Channels { count, .. }) if opts.channel.is_none() => {
            let o = ImportOptions {
                channel: Some(0),
                ..opts.clone()
            };
            let zero = ImportOptions {
                level: Some(0),
                ..o.clone()
            };
            let first = crate::zarr::open_at(store, &zero, CHUNK_CACHE_BYTES)?;
            (first, o, count)
        }
        other => (other?, opts.clone(), 1),
    };
    let open_level = |k: usize| {
        let o = ImportOptions {
            level: Some(k as u64),
            ..opts.clone()
        };
        crate::zarr::open_at(store, &o, CHUNK_CACHE_BYTES)
    };
    let geometry = Geometry::new(first.dims(), brick).map_err(|e| ImportError::invalid(dir, e.to_string()))?;
    // Spacing is the dataset's scale times the multiscale's (the importer composes them).
    let s0 = first.spacing();
    let mut readers: Vec<Option<ZarrSource>> = (0..geometry.level_count()).map(|_| None).collect();
    let mut levels = vec![LevelOrigin::Computed; geometry.level_count()];
    let mut unused = Vec::new();
    levels[0] = LevelOrigin::Store {
        path: path_of(0),
        shape: first.dims(),
        shift: 0.0,
    };
    let (n0, o0) = (first.dims(), first.origin());
    for k in 1..datasets.len() {
        let mut src = open_level(k)?;
        let (path, shape, s) = (path_of(k), src.dims(), src.spacing());
        let ratio = [0, 1, 2].map(|a| s[a] / s0[a]);
        let l = ratio[0].log2().round();
        let exact = l >= 1.0 && ratio.iter().all(|&r| (r - l.exp2()).abs() <= 1e-9 * l.exp2());
        if !exact {
            unused.push(format!(
                "{path}: scale factors {:?} against level 0 are not one power of two on every axis",
                ratio
            ));
            continue;
        }
        let l = l as usize;
        let Some(want) = geometry.levels().get(l).map(|g| g.dims) else {
            unused.push(format!("{path}: level {l} is coarser than the pyramid's top"));
            continue;
        };
        // The store's grid must reach the volume's far edge to within one of its voxels (what
        // floor or ceil halving gives); the layers it lacks repeat its last.
        let f = 1u64 << l;
        if (0..3).any(|a| shape[a] > want[a] || shape[a].saturating_mul(f) + 1 < n0[a]) {
            unused.push(format!(
                "{path}: shape {shape:?} (x, y, z) does not cover level {l}'s {want:?} to within one voxel"
            ));
            continue;
        }
        // Translation against level 0, in level-0 voxels: 0 (voxel j at j * 2^l, our
        // convention) or (2^l - 1) / 2 (pixel centres, what mean downsampling writes); the
        // latter is read as the former, shifted by that much (reported).
        let shift = [0, 1, 2].map(|a| (src.origin()[a] - o0[a]) / s0[a]);
        let centred = (f as f64 - 1.0) / 2.0;
        let near = |v: f64, w: f64| (v - w).abs() <= 1e-6 * f as f64;
        let shift = if shift.iter().all(|&t| near(t, 0.0)) {
            0.0
        } else if shift.iter().all(|&t| near(t, centred)) {
            centred
        } else {
            unused.push(format!(
                "{path}: translation {shift:?} (level-0 voxels) is neither 0 nor the pixel-centred {centred}"
            ));
            continue;
        };
        if src.dtype() != first.dtype() {
            unused.push(format!(
                "{path}: voxel type {} is not level 0's {}",
                src.dtype(),
                first.dtype()
            ));
            continue;
        }
        if readers[l].is_some() {
            unused.push(format!("{path}: level {l} is given twice"));
            continue;
        }
        levels[l] = LevelOrigin::Store { path, shape, shift };
        enable(&mut src);
        readers[l] = Some(src);
    }
    let mut first = first;
    enable(&mut first);
    let dtype = first.dtype();
    let (spacing, origin) = (first.spacing(), first.origin());
    let (value_min, value_max) = match dtype.type_range() {
        Some(r) => r,
        None => float_range(&readers, &first),
    };
    let header = Header {
        version: voxcast_format::VERSION,
        dtype,
        layout: Layout::Morton,
        brick,
        dims: geometry.dims(),
        spacing,
        origin,
        affine: Header::diagonal_affine(spacing, origin),
        labels: first.labels(),
        channels: 1,
        value_min,
        value_max,
        stored_bricks: 0,
        data_bytes: 0,
        octree_crc: 0,
    };
    readers[0] = Some(first);
    let source = Levels {
        readers,
        dims: geometry.levels().iter().map(|g| g.dims).collect(),
        voxel: dtype.size(),
        store: store.clone(),
    };
    let volume = TreeVolume::from_source(header, Arc::new(source), &PathBuf::from(dir))?;
    Ok(InPlace {
        volume,
        levels,
        unused,
        channels,
    })
}

/// Voxels of the coarsest store level read whole to estimate a float image's value range.
const RANGE_SCAN_VOXELS: u64 = 1 << 24;

/// A float image's value range for the transfer function's default mapping: the finite values
/// of the coarsest level the store has, when it is small enough to read whole (an estimate:
/// a coarse level can miss the extremes; `--range` sets it exactly), else `(+inf, -inf)` (none).
fn float_range(readers: &[Option<ZarrSource>], first: &ZarrSource) -> (f64, f64) {
    let coarsest = readers.iter().rev().flatten().next().unwrap_or(first);
    let d = coarsest.dims();
    let n = d.iter().product::<u64>();
    if n > RANGE_SCAN_VOXELS {
        return (f64::INFINITY, f64::NEG_INFINITY);
    }
    let mut bytes = vec![0u8; n as usize * 4];
    if coarsest.read_box([0; 3], d, &mut bytes).is_err() {
        return (f64::INFINITY, f64::NEG_INFINITY);
    }
    bytemuck_f32(&bytes)
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v as f64), hi.max(v as f64))
        })
}

fn bytemuck_f32(b: &[u8]) -> impl Iterator<Item = f32> + '_ {
    b.chunks_exact(4).map(|c| f32::from_ne_bytes([c[0], c[1], c[2], c[3]]))
}
