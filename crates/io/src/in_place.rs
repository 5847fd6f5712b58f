//! An OME-Zarr multiscale image read in place: its levels serve as the pyramid of a
//! [`TreeVolume`] ([`TreeVolume::from_source`]), without converting (docs/in-place.md).
//!
//! A store dataset whose scale is `2^e` times level 0's on each spatial axis (`e` per axis, at
//! least one of them 1 or more) serves level `l = max(e)` of the volume: read through the
//! importer's own reader ([`crate::zarr`]: the same axis choice, decoding, key checks and
//! decompression caps as `voxcast convert`), then halved `l - e` times along each axis it keeps
//! finer (factors 1, 2, 2 in z, y, x, as anisotropic microscopy writes, serve level 1, halved
//! once along z), with the converter's filter along those axes only. Its
//! translation must be level 0's or the pixel-centred `(2^e - 1) / 2` level-0 voxels more on
//! every axis, and its grid must reach the volume's far edge to within one of its voxels on a
//! halved axis (the geometry's level has `ceil((n - 1) / 2) + 1` voxels per halving, so a store
//! that halves by `floor` or `ceil` lacks a far layer or two; they repeat the store's last one,
//! as the converter's filter clamps at the edges), exactly on a kept one. Of two datasets for one
//! level the one with fewer halvings serves it. Any other dataset (a scale of 2.07 from halving
//! an odd extent, a shorter grid) is not used, and a level without a dataset is filtered from
//! the finer one.

use crate::store::{is_remote, RemoteOptions, Store};
use crate::zarr::decoded::{DecodedChunks, DecodedStats, DEFAULT_CAP};
use crate::zarr::{multiscales, node, node_at, ZarrSource};
use crate::{ImportError, ImportOptions};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use voxcast_format::{DType, Geometry, Header, Layout};
use voxcast_volume::{BrickSource, CacheStats, RangeCounts, RequestStats, TreeVolume, VolumeSource};

/// Decoded chunks kept per store level by the whole-box reads of [`Ranges::Off`] (the other
/// reads share [`DecodedChunks`], whose cap follows the frame's budget): a brick shares its
/// chunks with its neighbours (up to 8 chunks a brick when both are 64^3, since bricks share a
/// border), so without a cache each chunk would be decoded once per brick over it.
pub const CHUNK_CACHE_BYTES: u64 = 128 << 20;

/// The share of the frame's brick budget that decoded chunks may hold, and the least they may.
const DECODED_SHARE: u64 = 4;
const DECODED_MIN: u64 = 32 << 20;

/// Where one level of an in-place volume comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum LevelOrigin {
    /// Read from the store's dataset at this path: its shape (x, y, z; a layer or two short of
    /// the grid it stands for where the store halves by floor or ceil, and those layers repeat
    /// its last), how far its voxels sit from where the volume places them, per axis in level-0
    /// voxels (0, or `(f - 1) / 2` for a store whose translations put voxels at pixel centres,
    /// `f` the axis's factor), and how many times each axis is halved after reading: 0 on every
    /// axis for a dataset that halves every axis as often as the level does, more on the axes a
    /// dataset with per-axis factors (1, 2, 2) keeps finer.
    Store {
        path: String,
        shape: [u64; 3],
        shift: [f64; 3],
        halvings: [u32; 3],
    },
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

/// One store dataset serving a level of the volume: its reader and its factor per axis as powers
/// of two (x, y, z); the level is the largest, and the axes with smaller ones are halved.
struct StoreLevel {
    src: ZarrSource,
    exps: [u32; 3],
}

/// The store's levels, in the volume's geometry.
struct Levels {
    /// Per volume level: the store's dataset, or `None` (computed).
    readers: Vec<Option<StoreLevel>>,
    /// Per volume level, its dimensions.
    dims: Vec<[u64; 3]>,
    dtype: DType,
    labels: bool,
    /// The store, for its request counts.
    store: Store,
    /// The decoded chunks all levels share.
    decoded: Arc<DecodedChunks>,
}

impl Levels {
    /// The grid whose axis `a` is volume level `exps[a]`'s (the volume's levels halve each axis
    /// on its own, so any mix of them is a grid).
    fn dims_at(&self, exps: [u32; 3]) -> [u64; 3] {
        [0, 1, 2].map(|a| self.dims[exps[a] as usize][a])
    }

    /// One halving step below `cur` towards the dataset's `exps`: the finer grid and the axes
    /// halved from it (every axis still coarser than the dataset's).
    fn finer(exps: [u32; 3], cur: [u32; 3]) -> ([u32; 3], [bool; 3]) {
        let halve = [0, 1, 2].map(|a| cur[a] > exps[a]);
        ([0, 1, 2].map(|a| cur[a] - halve[a] as u32), halve)
    }

    /// The dataset's box that the box `[origin, origin + size)` of grid `cur` is filtered from,
    /// clamped to the dataset's shape (its far layers repeat its last).
    fn store_box(
        &self,
        sl: &StoreLevel,
        mut cur: [u32; 3],
        mut origin: [u64; 3],
        mut size: [u64; 3],
    ) -> ([u64; 3], [u64; 3]) {
        while cur != sl.exps {
            let (prev, halve) = Self::finer(sl.exps, cur);
            (origin, size) = voxcast_volume::convert::fine_box_axes(origin, size, self.dims_at(prev), halve);
            cur = prev;
        }
        let have = sl.src.dims();
        let lo = [0, 1, 2].map(|a| origin[a].min(have[a] - 1));
        (lo, [0, 1, 2].map(|a| (origin[a] + size[a]).min(have[a]) - lo[a]))
    }

    /// The box `[origin, origin + size)` of grid `cur` (row-major, x fastest): read from the
    /// dataset at its own grid, else filtered from the next finer grid.
    fn read_grid(
        &self,
        sl: &StoreLevel,
        cur: [u32; 3],
        origin: [u64; 3],
        size: [u64; 3],
        out: &mut [u8],
    ) -> Result<(), String> {
        if cur == sl.exps {
            return self.read_store(sl, self.dims_at(cur), origin, size, out);
        }
        let (prev, halve) = Self::finer(sl.exps, cur);
        let prev_dims = self.dims_at(prev);
        let (flo, fsize) = voxcast_volume::convert::fine_box_axes(origin, size, prev_dims, halve);
        let mut fine = vec![0u8; fsize.iter().product::<u64>() as usize * self.dtype.size()];
        self.read_grid(sl, prev, flo, fsize, &mut fine)?;
        // Saturates +-Inf before it filters, as the converter does.
        voxcast_volume::convert::halve_axes_box(self.dtype, self.labels, &fine, prev_dims, origin, size, halve, out);
        Ok(())
    }

    /// The box `[origin, origin + size)` of a grid of `want` voxels from the dataset, whose
    /// shape may lack a far layer or two (at most one of its voxels' spacing, checked at open):
    /// those repeat its last.
    fn read_store(
        &self,
        sl: &StoreLevel,
        want: [u64; 3],
        origin: [u64; 3],
        size: [u64; 3],
        out: &mut [u8],
    ) -> Result<(), String> {
        let src = &sl.src;
        let have = src.dims();
        if (0..3).all(|a| origin[a] + size[a] <= have[a]) {
            return src.read_box(origin, size, out).map_err(|e| e.to_string());
        }
        if (0..3).any(|a| origin[a] + size[a] > want[a]) {
            return Err(format!("box {origin:?}+{size:?} is outside the grid {want:?}"));
        }
        let lo = [0, 1, 2].map(|a| origin[a].min(have[a] - 1));
        let part = [0, 1, 2].map(|a| (origin[a] + size[a]).min(have[a]) - lo[a]);
        let vs = self.dtype.size();
        let mut got = vec![0u8; part.iter().product::<u64>() as usize * vs];
        src.read_box(lo, part, &mut got).map_err(|e| e.to_string())?;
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

    /// Decoded chunks may hold a quarter of the frame's brick budget (at least 32 MiB); with no
    /// cap, the cap before any frame.
    fn set_budget(&self, bytes: Option<u64>) {
        let cap = bytes.map_or(DEFAULT_CAP, |b| (b / DECODED_SHARE).max(DECODED_MIN));
        self.decoded.set_cap(cap);
    }

    fn cache_stats(&self) -> Option<CacheStats> {
        let DecodedStats {
            held_bytes,
            cap_bytes,
            hits,
            misses,
        } = self.decoded.stats();
        Some(CacheStats {
            held_bytes,
            cap_bytes,
            hits,
            misses,
        })
    }

    fn has_level(&self, level: usize) -> bool {
        self.readers.get(level).is_some_and(Option::is_some)
    }

    /// The dataset's range over the box the level's box is read or filtered from: a bound for
    /// the filtered voxels too (a weighted mean, or the mode, of the voxels it reads).
    fn box_range(&self, level: usize, origin: [u64; 3], size: [u64; 3]) -> Option<(f64, f64)> {
        let sl = self.readers.get(level)?.as_ref()?;
        let (lo, n) = self.store_box(sl, [level as u32; 3], origin, size);
        sl.src.box_range(lo, n)
    }

    fn range_counts(&self) -> RangeCounts {
        self.readers
            .iter()
            .flatten()
            .map(|sl| sl.src.range_counts())
            .fold(RangeCounts::default(), |a, c| RangeCounts {
                known_at_open: a.known_at_open + c.known_at_open,
                learned: a.learned + c.learned,
                requests: a.requests + c.requests,
            })
    }

    fn save_ranges(&self) {
        self.readers.iter().flatten().for_each(|sl| sl.src.save_ranges());
    }

    fn read_box(&self, level: usize, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), String> {
        let sl = self.readers[level]
            .as_ref()
            .ok_or_else(|| format!("level {level} is not in the store"))?;
        let want = self.dims[level];
        if (0..3).any(|a| origin[a] + size[a] > want[a]) {
            return Err(format!("box {origin:?}+{size:?} is outside level {level} ({want:?})"));
        }
        self.read_grid(sl, [level as u32; 3], origin, size, out)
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
    let decoded = DecodedChunks::new(DEFAULT_CAP);
    let mut next_id = 0u32;
    let mut enable = |src: &mut ZarrSource| {
        match ranges {
            Ranges::Cached(d) => src.enable_ranges(Some(d)),
            Ranges::Session => src.enable_ranges(None),
            Ranges::Off => return,
        }
        src.share_decoded(decoded.clone(), next_id);
        next_id += 1;
    };
    // The whole-box reads of `Off` keep zarrs' cache per level; the others share `decoded`.
    let level_cache = if ranges == Ranges::Off { CHUNK_CACHE_BYTES } else { 0 };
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
        crate::zarr::open_at(store, &o, level_cache)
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
            let first = crate::zarr::open_at(store, &zero, level_cache)?;
            (first, o, count)
        }
        other => (other?, opts.clone(), 1),
    };
    let open_level = |k: usize| {
        let o = ImportOptions {
            level: Some(k as u64),
            ..opts.clone()
        };
        crate::zarr::open_at(store, &o, level_cache)
    };
    let geometry = Geometry::new(first.dims(), brick).map_err(|e| ImportError::invalid(dir, e.to_string()))?;
    // Spacing is the dataset's scale times the multiscale's (the importer composes them).
    let s0 = first.spacing();
    let mut readers: Vec<Option<StoreLevel>> = (0..geometry.level_count()).map(|_| None).collect();
    let mut levels = vec![LevelOrigin::Computed; geometry.level_count()];
    let mut unused = Vec::new();
    levels[0] = LevelOrigin::Store {
        path: path_of(0),
        shape: first.dims(),
        shift: [0.0; 3],
        halvings: [0; 3],
    };
    let (n0, o0) = (first.dims(), first.origin());
    // Per axis, the volume level `e`'s extent (each axis halves on its own).
    let axis_dims = |e: u32, a: usize| geometry.levels().get(e as usize).map(|g| g.dims[a]);
    for k in 1..datasets.len() {
        let mut src = open_level(k)?;
        let (path, shape, s) = (path_of(k), src.dims(), src.spacing());
        let ratio = [0, 1, 2].map(|a| s[a] / s0[a]);
        let exps = ratio.map(|r| r.log2().round());
        let exact = (0..3).all(|a| exps[a] >= 0.0 && (ratio[a] - exps[a].exp2()).abs() <= 1e-9 * exps[a].exp2());
        if !exact || exps.iter().all(|&e| e == 0.0) {
            unused.push(format!(
                "{path}: scale factors {ratio:?} against level 0 are not powers of two of at least 1, one of them 2 or more"
            ));
            continue;
        }
        let exps = exps.map(|e| e as u32);
        // The level it serves: its coarsest axis; the finer axes are halved to it.
        let l = *exps.iter().max().expect("three axes");
        let Some(want) = [0, 1, 2]
            .map(|a| axis_dims(exps[a], a))
            .into_iter()
            .collect::<Option<Vec<u64>>>()
            .filter(|_| (l as usize) < geometry.level_count())
        else {
            unused.push(format!("{path}: level {l} is coarser than the pyramid's top"));
            continue;
        };
        // The store's grid must reach the volume's far edge to within one of its voxels (what
        // floor or ceil halving gives) on a halved axis, exactly on a kept one; the layers it
        // lacks repeat its last.
        let short = |a: usize| {
            let f = 1u64 << exps[a];
            shape[a] > want[a] || shape[a].saturating_mul(f) + u64::from(f > 1) < n0[a]
        };
        if (0..3).any(short) {
            unused.push(format!(
                "{path}: shape {shape:?} (x, y, z) does not cover the grid {want:?} it stands for to within one voxel"
            ));
            continue;
        }
        // Translation against level 0, in level-0 voxels: 0 on every axis (voxel j at j * f,
        // our convention) or (f - 1) / 2 on every axis (pixel centres, what mean downsampling
        // writes); the latter is read as the former, shifted by that much (reported).
        let t = [0, 1, 2].map(|a| (src.origin()[a] - o0[a]) / s0[a]);
        let centred = exps.map(|e| ((1u64 << e) as f64 - 1.0) / 2.0);
        let near = |v: f64, w: f64| (v - w).abs() <= 1e-6 * (1u64 << l) as f64;
        let shift = if (0..3).all(|a| near(t[a], 0.0)) {
            [0.0; 3]
        } else if (0..3).all(|a| near(t[a], centred[a])) {
            centred
        } else {
            unused.push(format!(
                "{path}: translation {t:?} (level-0 voxels) is neither 0 nor the pixel-centred {centred:?}"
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
        let halvings = exps.map(|e| l - e);
        // Of two datasets for one level, the one with the fewest voxels to read (fewest halvings).
        let cost = |h: [u32; 3]| h.iter().sum::<u32>();
        if let LevelOrigin::Store {
            path: had, halvings: h, ..
        } = &levels[l as usize]
        {
            if cost(*h) <= cost(halvings) {
                unused.push(format!(
                    "{path}: level {l} is given by '{had}' with fewer voxels to read"
                ));
                continue;
            }
            unused.push(format!(
                "{had}: level {l} is given by '{path}' with fewer voxels to read"
            ));
        }
        levels[l as usize] = LevelOrigin::Store {
            path,
            shape,
            shift,
            halvings,
        };
        enable(&mut src);
        readers[l as usize] = Some(StoreLevel { src, exps });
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
    let labels = first.labels();
    readers[0] = Some(StoreLevel {
        src: first,
        exps: [0; 3],
    });
    let source = Levels {
        readers,
        dims: geometry.levels().iter().map(|g| g.dims).collect(),
        dtype,
        labels,
        store: store.clone(),
        decoded,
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
fn float_range(readers: &[Option<StoreLevel>], first: &ZarrSource) -> (f64, f64) {
    let coarsest = readers.iter().rev().flatten().next().map_or(first, |sl| &sl.src);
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
