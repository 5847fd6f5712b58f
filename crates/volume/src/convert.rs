//! The streaming converter: any [`VolumeSource`] to a dataset (brick pyramid + min/max octree) in
//! one pass with bounded memory.
//!
//! The principal function is [`convert`]. Level 0 is read tile by tile (a box of bricks plus the
//! shared border layer, full-width x-y slabs when they fit the memory budget) by a reader thread
//! while a pool of workers turns the previous tile into bricks: reorder to the dataset's layout,
//! min/max, constant check, CRC32C, and a positioned write. An edge brick holds only its valid
//! voxels. Offsets are assigned in node order (each brick at the page-rounded end of the one
//! before; constant bricks take no space), so the output is byte for byte the same for every
//! thread count and memory budget. Each coarser level is then filtered
//! from the finer level's bricks, read back from the temporary data file, the same way; level 1
//! of a source that lies in a file as it is (a raw file) is filtered from that file instead,
//! mapped again (whole slabs) or read by rows, wherever the page cache holds the part it needs:
//! level 0 is the source, and no brick then needs to be read back and un-Mortoned. The
//! octree stays in memory and is written last. One worker writes a batch of bricks while the
//! others make the next, and the writes of each tile are handed to the disk at once
//! (`sync_file_range`), so it writes while the converter computes.
//!
//! The per-voxel loops of 8- and 16-bit volumes (filter, stored error, Morton reorder) are in
//! integers in `kernels`, compiled for the portable target and for AVX2, with the same bits on
//! both; the stored error walks a whole row of bricks per finer row, in memory order.
//!
//! # Memory
//! With `t` worker threads, brick edge `B`, voxel size `s` bytes and a tile of `X*Y*Z` voxels
//! (border included), the converter holds at most
//!
//! * level 0: `2*X*Y*Z*s` (two tile buffers: one being read, one being bricked) + `X*Y*s` (the
//!   shared z-plane carried between full slabs) + `2*t*K*B^3*s` (per worker a run of `K` bricks
//!   being made and one being written; a worker makes up to `K` bricks side by side along x
//!   together, `K*B^3*s` at most 8 MiB or one brick);
//! * coarser levels: `2*(X*Y*Z*s + F)` where `F` is the finer box behind the tile
//!   (about `8*X*Y*Z*s`) + `t*(4*X*Y*8 + B^3*s)` (filter planes in f64, or i32 for 8- and
//!   16-bit types, and a read-back brick per worker) + the waiting runs as for level 0;
//! * level 1 of a mapped source: `2*X*Y*Z*s + F` (one finer box mapped at a time, by the reader)
//!   + `(t+1)*(2B+1)^3*s` (single bricks' finer boxes, still read back) + the rest as above;
//!
//! and the tile is chosen as large as this fits in [`ConvertOptions::memory_budget`] (whole
//! slabs first, then fewer rows, then fewer columns). The tile buffers and the finer box are
//! kept from one level to the next, which cuts them to its sizes as it takes them, so their pages
//! are not touched afresh; one the next level does not take is freed when that level ends, so
//! until then it counts within the bound of the level that used it. The octree adds 56 bytes per brick while
//! converting and 56 more while its bytes are encoded; that part grows with the volume (1/7 of
//! a brick count) and is not counted against the budget. When even a one-brick tile does not
//! fit, the thread count is reduced, and then [`convert`] refuses with the numbers.
//!
//! # Atomicity
//! The dataset is written into a locked sibling staging directory, data file first (fsynced),
//! then metadata (fsynced), then the directory is fsynced and exchanged with (or renamed to) its
//! final name and the parent fsynced: see [`publish`] for the replacement and
//! for how what a killed writer left behind is cleaned up. Any error, or a cancellation, removes
//! the staging directory.
//!
//! # Several processes
//! [`convert_group`] makes the same dataset with the ranks of a [`Group`] (an MPI job): each
//! level's brick z-layers are split into one run per rank, the ranks exchange what they wrote so
//! every brick lands at the offset [`convert`] gives it, and rank 0 writes the metadata and
//! publishes (docs/mpi.md).

mod kernels;

use crate::isa::Isa;
use crate::mapped::{MappedFile, MappedRange};
use crate::publish::{self, parent_and_name, Staging};
use crate::{DatasetPaths, VolumeError, VolumeSource, DATA_FILE, META_FILE};
use kernels::{ErrorFrame, ErrorSums, SmallInt, XTaps};
use rayon::prelude::*;
use std::fs::{File, OpenOptions};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::Instant;
use voxcast_format::{
    checksum, page_round, BrickIndexer, DType, Geometry, Header, Layout, Node, Voxel, BRICK_SIZES, NODE_BYTES,
    NOT_STORED,
};

/// Receives the converter's progress, from any thread. Every method has a no-op default.
pub trait Progress: Sync {
    /// The total amount of work, in voxel bytes over all levels.
    fn set_total(&self, _bytes: u64) {}
    /// `bytes` more of the total are done.
    fn advance(&self, _bytes: u64) {}
    /// Polled between tiles; returning true stops the conversion (the output is removed).
    fn cancelled(&self) -> bool {
        false
    }
}

/// A [`Progress`] that ignores everything.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;

impl Progress for NoProgress {}

/// How to convert.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvertOptions {
    /// Brick edge B in voxels: 16, 32, 64, 128 or 256 (default 64).
    pub brick: u64,
    /// Order of voxels inside a brick (default Morton).
    pub layout: Layout,
    /// Worker threads; `None` uses every core.
    pub threads: Option<usize>,
    /// Bytes the converter may hold for tiles and scratch (default 1 GiB); see the module docs.
    pub memory_budget: u64,
    /// Replace an existing dataset at the output path.
    pub force: bool,
    /// Refuse to start when the worst case exceeds the free disk space (default true): every
    /// brick stored, or, when that does not fit, every brick whose region the source cannot say
    /// is constant ([`VolumeSource::constant_box`]). Without the check a full disk stops the
    /// conversion with an error and its partial output is removed.
    pub space_check: bool,
    /// Build a label volume (docs/format.md section 6b): the pyramid by mode, the stored error
    /// as the share of voxels whose id changed, the header's label flag. Also on whenever the
    /// source says it holds labels ([`VolumeSource::labels`]). Integer voxel types only.
    pub labels: bool,
}

impl Default for ConvertOptions {
    fn default() -> Self {
        ConvertOptions {
            brick: 64,
            layout: Layout::Morton,
            threads: None,
            memory_budget: 1 << 30,
            force: false,
            space_check: true,
            labels: false,
        }
    }
}

/// Brick counts of one level of a finished conversion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LevelReport {
    /// Voxels per axis.
    pub dims: [u64; 3],
    /// Bricks at this level.
    pub bricks: u64,
    /// Bricks written to the data file.
    pub stored: u64,
    /// Bricks not stored because all their voxels are identical.
    pub constant: u64,
}

/// What [`convert`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvertReport {
    /// Where the dataset now is.
    pub out_dir: PathBuf,
    /// Bytes of voxels read from the source (its level-0 size).
    pub input_bytes: u64,
    /// Length of the metadata file.
    pub meta_bytes: u64,
    /// Length of the data file.
    pub data_bytes: u64,
    /// Per level, finest first.
    pub levels: Vec<LevelReport>,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Worker threads used.
    pub threads: usize,
    /// Level-0 tile, in bricks per axis.
    pub tile_bricks: [u64; 3],
    /// Bytes of the source's file mapped instead of read into buffers (a raw file, or a NIfTI
    /// or NRRD one stored as it is: docs/importers.md): level 0's slabs, and the finer boxes
    /// level 1 is filtered from (each voxel about twice where every slab of both was mapped).
    pub mapped_bytes: u64,
    /// Peak resident memory of this process so far (VmHWM), when the OS tells.
    pub peak_rss: Option<u64>,
    /// Whether the dataset is a label volume (asked for, or said by the source).
    pub labels: bool,
    /// The index-to-physical affine kept in the dataset (docs/format.md section 2).
    pub affine: [[f64; 4]; 3],
    /// Channels in the dataset (each its own pyramid: docs/format.md section 2b). Levels,
    /// bytes and times above are summed over them.
    pub channels: u32,
}

impl ConvertReport {
    /// True when the kept affine rotates or shears (not only scales and translates): renders
    /// in index space (the default) show the volume axis-aligned, `--world physical` follows it.
    pub fn affine_is_oblique(&self) -> bool {
        (0..3).any(|r| (0..3).any(|c| r != c && self.affine[r][c] != 0.0))
    }

    /// Metadata plus data bytes.
    pub fn output_bytes(&self) -> u64 {
        self.meta_bytes + self.data_bytes
    }
    /// Output size as a percentage of the raw input.
    pub fn percent_of_raw(&self) -> f64 {
        100.0 * self.output_bytes() as f64 / self.input_bytes.max(1) as f64
    }
    /// Bricks over all levels.
    pub fn total_bricks(&self) -> u64 {
        self.levels.iter().map(|l| l.bricks).sum()
    }
    /// Bricks (all levels) not stored because they are constant.
    pub fn constant_bricks(&self) -> u64 {
        self.levels.iter().map(|l| l.constant).sum()
    }
    /// Percentage of bricks that are constant (homogeneous).
    pub fn constant_percent(&self) -> f64 {
        100.0 * self.constant_bricks() as f64 / self.total_bricks().max(1) as f64
    }
    /// Input megabytes (10^6) per second.
    pub fn mb_per_s(&self) -> f64 {
        self.input_bytes as f64 / 1e6 / self.seconds.max(1e-9)
    }
}

/// Nodes encoded per write of the metadata file.
const OCTREE_CHUNK_NODES: usize = 1 << 16;

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_interrupt(_sig: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Make SIGINT and SIGTERM cancel a running [`convert`] cleanly (its temporary output is removed
/// and it returns [`VolumeError::Cancelled`]) instead of killing the process. For command-line
/// tools; call once before converting.
pub fn cancel_on_interrupt() {
    let handler = on_interrupt as extern "C" fn(libc::c_int);
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, handler as libc::sighandler_t);
        libc::signal(libc::SIGTERM, handler as libc::sighandler_t);
    }
}

/// Peak resident set size of this process in bytes (Linux `VmHWM`), if readable.
pub fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Convert `source` into a dataset directory `out_dir`. See the module docs for the streaming,
/// memory and atomicity guarantees. Fails without leaving anything at `out_dir` (an existing
/// dataset there is kept unless `opts.force`, and replaced only when the new one is complete).
pub fn convert(
    source: &dyn VolumeSource,
    out_dir: &Path,
    opts: &ConvertOptions,
    progress: &dyn Progress,
) -> Result<ConvertReport, VolumeError> {
    match source.dtype() {
        DType::U8 => convert_typed::<u8>(source, out_dir, opts, progress, None),
        DType::I8 => convert_typed::<i8>(source, out_dir, opts, progress, None),
        DType::U16 => convert_typed::<u16>(source, out_dir, opts, progress, None),
        DType::I16 => convert_typed::<i16>(source, out_dir, opts, progress, None),
        DType::U32 => convert_typed::<u32>(source, out_dir, opts, progress, None),
        DType::F32 => convert_typed::<f32>(source, out_dir, opts, progress, None),
    }
}

/// The ranks of a parallel conversion ([`convert_group`]), as the converter needs them: one
/// collective step, every rank's message to every rank. The MPI front end implements it over
/// its transport (crate `voxcast-mpi`); its steps wait for a peer at most a timeout.
pub trait Group {
    /// This rank (rank 0 writes the metadata and publishes).
    fn rank(&self) -> usize;
    /// Ranks in the conversion.
    fn size(&self) -> usize;
    /// Send `mine` to every rank and return every rank's message in rank order, this rank's
    /// included. Fails when a peer did not answer in time (then no rank publishes).
    fn all_gather(&self, mine: Vec<u8>) -> Result<Vec<Vec<u8>>, VolumeError>;
}

/// Convert `source` into `out_dir` with every rank of `group`, each rank with its own copy of
/// the same input (`Err`: this rank could not open it, with the reason). Each level's bricks
/// are split into runs of whole brick z-layers, one run per rank in rank order; each rank
/// builds its run into a part file, then the ranks exchange what they wrote, so every brick's
/// offset is what [`convert`] gives it, and each copies its part to its place in the one data
/// file. Rank 0 writes the metadata and publishes; the dataset is byte for byte the one
/// [`convert`] makes of the same input and options, whatever the rank and thread counts
/// (docs/mpi.md). A rank that fails makes every rank return an error at the next step
/// ([`VolumeError::Rank`] naming the first one that failed) and nothing is published.
pub fn convert_group(
    source: Result<&dyn VolumeSource, String>,
    out_dir: &Path,
    opts: &ConvertOptions,
    progress: &dyn Progress,
    group: &dyn Group,
) -> Result<ConvertReport, VolumeError> {
    let source = match source {
        Ok(s) => s,
        Err(m) => return collect(group, Err(VolumeError::Invalid(m))).map(|_| unreachable!("this rank's error")),
    };
    let g = Some(group);
    match source.dtype() {
        DType::U8 => convert_typed::<u8>(source, out_dir, opts, progress, g),
        DType::I8 => convert_typed::<i8>(source, out_dir, opts, progress, g),
        DType::U16 => convert_typed::<u16>(source, out_dir, opts, progress, g),
        DType::I16 => convert_typed::<i16>(source, out_dir, opts, progress, g),
        DType::U32 => convert_typed::<u32>(source, out_dir, opts, progress, g),
        DType::F32 => convert_typed::<f32>(source, out_dir, opts, progress, g),
    }
}

/// One collective step: this rank's result to every rank. Returns every rank's payload, or
/// this rank's error, or the first other rank's (every rank sees the same messages, so every
/// rank stops at the same step).
fn collect(group: &dyn Group, mine: Result<Vec<u8>, VolumeError>) -> Result<Vec<Vec<u8>>, VolumeError> {
    let (msg, own_error) = match mine {
        Ok(b) => ([&[0u8][..], &b].concat(), None),
        Err(e) => ([&[1u8][..], e.to_string().as_bytes()].concat(), Some(e)),
    };
    let all = group.all_gather(msg)?;
    if let Some(e) = own_error {
        return Err(e);
    }
    all.into_iter()
        .enumerate()
        .map(|(rank, m)| match m.split_first() {
            Some((0, rest)) => Ok(rest.to_vec()),
            Some((1, rest)) => Err(VolumeError::Rank {
                rank,
                message: String::from_utf8_lossy(rest).into_owned(),
            }),
            _ => Err(VolumeError::Invalid(format!("malformed message from rank {rank}"))),
        })
        .collect()
}

/// The brick z-layers `[from, to)` each of `ranks` ranks builds at one level, from the work
/// each layer holds (`weights`, one per layer): contiguous runs in rank order (so the ranks' nodes
/// follow each other in node order), each cut at the layer boundary nearest its share of the
/// total. Every rank computes the same split from the same weights.
fn split_layers(weights: &[f64], ranks: usize) -> Vec<(u64, u64)> {
    let total: f64 = weights.iter().sum();
    let mut bounds = vec![0u64; ranks + 1];
    bounds[ranks] = weights.len() as u64;
    let (mut acc, mut i) = (0.0, 0usize);
    for (r, b) in bounds.iter_mut().enumerate().take(ranks).skip(1) {
        let target = total * r as f64 / ranks as f64;
        // Take the next layer while most of it lies below this rank's boundary.
        while i < weights.len() && acc + weights[i] / 2.0 < target {
            acc += weights[i];
            i += 1;
        }
        *b = i as u64;
    }
    bounds.windows(2).map(|w| (w[0], w[1])).collect()
}

/// Most bricks of a level weighed one by one for [`split_layers`]; a larger level is split by
/// equal layers.
const MAX_WEIGHED_BRICKS: u64 = 1 << 20;

/// Weight of a brick whose work is small (known constant): a layer of them still counts a
/// little, so empty regions split by size.
const LIGHT: f64 = 0.001;

/// The work in each brick z-layer of `level`: per brick its share of a full brick's voxels (edge
/// bricks hold fewer), times [`LIGHT`] when it is known constant without reading (level 0: the
/// source says so; a coarser level: no child is stored). Known to every rank alike (the source
/// is the same volume, and the finer level's nodes have been exchanged).
fn layer_weights(g: &Geometry, level: usize, source: &dyn VolumeSource, nodes: &[Node]) -> Vec<f64> {
    let lg = g.level(level);
    let mut w = vec![0.0; lg.bricks[2] as usize];
    let weigh = lg.brick_count() <= MAX_WEIGHED_BRICKS && (level > 0 || !source.sequential());
    let full = g.brick_voxels() as f64;
    for (z, wz) in w.iter_mut().enumerate() {
        if !weigh {
            // Only the thickness of the layer.
            *wz = brick_box(g, level, [0, 0, z as u64]).1[2] as f64;
            continue;
        }
        for y in 0..lg.bricks[1] {
            for x in 0..lg.bricks[0] {
                let b = [x, y, z as u64];
                let (o, e) = brick_box(g, level, b);
                let light = if level == 0 {
                    source.constant_box(o, e).is_some()
                } else {
                    g.children(level, b)
                        .all(|c| nodes[g.node_index(level - 1, c) as usize].offset == NOT_STORED)
                };
                let share = (e[0] * e[1] * e[2]) as f64 / full;
                *wz += if light { LIGHT * share } else { share };
            }
        }
    }
    w
}

/// The global node indices of brick z-layers `[from, to)` of a level.
fn layer_nodes(lg: &voxcast_format::LevelGeometry, (from, to): (u64, u64)) -> std::ops::Range<usize> {
    let per_layer = lg.bricks[0] * lg.bricks[1];
    (lg.first_node + from * per_layer) as usize..(lg.first_node + to * per_layer) as usize
}

/// A rank's message after a level: the bytes its part holds (page-rounded), then its nodes and
/// their constant values.
fn encode_part<T: Voxel>(written: u64, nodes: &[Node], consts: &[T]) -> Vec<u8> {
    let vs = T::DTYPE.size();
    let mut out = vec![0u8; 8 + nodes.len() * (NODE_BYTES + vs)];
    out[..8].copy_from_slice(&written.to_le_bytes());
    let (recs, values) = out[8..].split_at_mut(nodes.len() * NODE_BYTES);
    for (n, rec) in nodes.iter().zip(recs.chunks_exact_mut(NODE_BYTES)) {
        n.encode(rec);
    }
    for (v, b) in consts.iter().zip(values.chunks_exact_mut(vs)) {
        v.write_le(b);
    }
    out
}

/// Read a rank's [`encode_part`] into its nodes, moving its stored bricks by `base` (where its
/// part begins in the data file). Returns the bytes its part holds; `None` when malformed.
fn decode_part<T: Voxel>(m: &[u8], nodes: &mut [Node], consts: &mut [T], base: u64) -> Option<u64> {
    let vs = T::DTYPE.size();
    if m.len() != 8 + nodes.len() * (NODE_BYTES + vs) {
        return None;
    }
    let written = u64::from_le_bytes(m[..8].try_into().ok()?);
    let (recs, values) = m[8..].split_at(nodes.len() * NODE_BYTES);
    for (n, rec) in nodes.iter_mut().zip(recs.chunks_exact(NODE_BYTES)) {
        *n = Node::decode(rec);
        if n.offset != NOT_STORED {
            n.offset = n.offset.checked_add(base)?;
        }
    }
    for (v, b) in consts.iter_mut().zip(values.chunks_exact(vs)) {
        *v = T::from_le_slice(b);
    }
    Some(written)
}

/// Copy a rank's part file (its bricks at offsets from 0, `written` bytes with the last page's
/// padding, which the file need not hold) to `at` in the data file, and make it durable.
fn copy_part(
    part: &File,
    part_path: &Path,
    data: &File,
    data_path: &Path,
    at: u64,
    written: u64,
) -> Result<(), VolumeError> {
    let len = part.metadata().map_err(VolumeError::io(part_path))?.len().min(written);
    let mut buf = vec![0u8; (len as usize).min(8 << 20)];
    let mut pos = 0u64;
    while pos < len {
        let n = ((len - pos) as usize).min(buf.len());
        part.read_exact_at(&mut buf[..n], pos)
            .map_err(VolumeError::io(part_path))?;
        data.write_all_at(&buf[..n], at + pos)
            .map_err(|e| write_error(data_path, e))?;
        pos += n as u64;
    }
    data.sync_data().map_err(|e| write_error(data_path, e))
}

fn fsync_dir(path: &Path) -> Result<(), VolumeError> {
    File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(VolumeError::io(path))
}

/// Free bytes for unprivileged users on the filesystem holding `dir`.
fn free_space(dir: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    // SAFETY: `c` is a valid NUL-terminated path and `st` is a plain-data out parameter.
    unsafe {
        let mut st: libc::statvfs = std::mem::zeroed();
        if libc::statvfs(c.as_ptr(), &mut st) != 0 {
            return None;
        }
        Some((st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
    }
}

fn writable(dir: &Path) -> bool {
    use std::os::unix::ffi::OsStrExt;
    let Ok(c) = std::ffi::CString::new(dir.as_os_str().as_bytes()) else {
        return false;
    };
    // SAFETY: `c` is a valid NUL-terminated path.
    unsafe { libc::access(c.as_ptr(), libc::W_OK) == 0 }
}

fn is_empty_dir(p: &Path) -> bool {
    std::fs::read_dir(p).map(|mut d| d.next().is_none()).unwrap_or(false)
}

/// Per-node results the converter keeps while running.
struct Octree<T> {
    nodes: Vec<Node>,
    /// The value of a constant brick (unused for stored ones).
    consts: Vec<T>,
}

/// What a worker learned about one brick.
struct BrickResult<T> {
    node: usize,
    node_rec: Node,
    value: T,
}

/// Everything the level builders share.
struct Ctx<'a> {
    geometry: &'a Geometry,
    /// The indexer of every brick shape, and each node's shape (see `tree::brick_shapes`).
    indexers: &'a [BrickIndexer],
    shapes: &'a [u16],
    brick: u64,
    /// Where this level's bricks are written (a rank's part file in a parallel conversion).
    data: &'a File,
    /// The data file the finer levels are read back from.
    read: &'a File,
    data_path: &'a Path,
    /// Where the next stored brick goes: bricks are written in node order, each at the
    /// page-rounded end of the one before, so the file does not depend on threads or tiles.
    next_offset: AtomicU64,
    brick_bytes: u64,
    progress: &'a dyn Progress,
    threads: usize,
    budget: u64,
    /// Source bytes mapped instead of read, counted for the report.
    mapped_bytes: AtomicU64,
}

impl Ctx<'_> {
    /// The indexer of node `node`'s brick shape.
    fn indexer(&self, node: usize) -> &BrickIndexer {
        &self.indexers[self.shapes[node] as usize]
    }

    fn check_cancel(&self) -> Result<(), VolumeError> {
        if INTERRUPTED.load(Ordering::Relaxed) || self.progress.cancelled() {
            Err(VolumeError::Cancelled)
        } else {
            Ok(())
        }
    }
}

/// Reads a box of one level's voxels into a row-major (x fastest) typed buffer.
trait BoxReader<T>: Sync {
    fn read(&self, origin: [u64; 3], size: [u64; 3], out: &mut [T]) -> Result<(), VolumeError>;
    /// The value every voxel of the box holds, when that is known without reading it (then
    /// `read` would give exactly that value everywhere).
    fn constant(&self, _origin: [u64; 3], _size: [u64; 3]) -> Option<T> {
        None
    }
    /// The box's voxels mapped from the file instead of read (`read` would give the same
    /// values), where the reader can: whole z-planes of a source that lies in a file as it is.
    /// `None` also where the map fails: `read` then reads the box, or reports why it cannot.
    fn map(&self, _origin: [u64; 3], _size: [u64; 3]) -> Option<MappedRange> {
        None
    }
}

/// Level 0: the user's source, with the f32 policy applied (+-Inf clamped to +-f32::MAX).
struct SourceReader<'a> {
    source: &'a dyn VolumeSource,
}

/// Little-endian voxels (as files and sources hold them) to native byte order, in place.
fn native_order<T: Voxel>(out: &mut [T]) {
    if cfg!(target_endian = "big") {
        for v in out.iter_mut() {
            *v = T::from_le_slice(bytemuck::bytes_of(v));
        }
    }
}

/// Level-0 voxels as the converter takes them: native byte order, +-Inf clamped.
fn native_saturated<T: Voxel>(out: &mut [T]) {
    native_order(out);
    saturate_infinite(out);
}

impl<T: Voxel> BoxReader<T> for SourceReader<'_> {
    /// A box of a plain file is read by the workers, a few z-planes each: the page-cache copies
    /// of one thread ran at about 6 GB/s here, so the other workers waited on level 1's reads
    /// (whose tiles are brick rows, not mapped, where planes are large). Other sources read
    /// their box as a whole: they may be sequential, or decode chunks that span z.
    fn read(&self, origin: [u64; 3], size: [u64; 3], out: &mut [T]) -> Result<(), VolumeError> {
        let plane = (size[0] * size[1]) as usize;
        let parts = 4 * rayon::current_num_threads() as u64;
        if self.source.plain_file().is_none() || size[2] < 2 || parts < 8 {
            self.source.read_box(origin, size, bytemuck::cast_slice_mut(out))?;
            native_saturated(out);
            return Ok(());
        }
        let per = size[2].div_ceil(parts);
        out.par_chunks_mut(plane * per as usize)
            .enumerate()
            .try_for_each(|(i, part)| {
                let z = origin[2] + i as u64 * per;
                let n = (part.len() / plane) as u64;
                self.source.read_box(
                    [origin[0], origin[1], z],
                    [size[0], size[1], n],
                    bytemuck::cast_slice_mut(part),
                )?;
                native_saturated(part);
                Ok(())
            })
    }

    fn map(&self, origin: [u64; 3], size: [u64; 3]) -> Option<MappedRange> {
        let plain = self.source.plain_file()?;
        let [w, h, d] = self.source.dims();
        let vs = T::DTYPE.size() as u64;
        // Whole planes only (a map of some rows of each plane would, on Linux 6.18's large
        // page-cache folios, map up to a folio more at each end: +55 % resident at 2048^2, see
        // docs/benchmarks.md), and voxels aligned for `T` (the map starts on a page).
        if origin[..2] != [0, 0] || size[..2] != [w, h] || origin[2] + size[2] > d || plain.offset % vs != 0 {
            return None;
        }
        let start = plain.offset + origin[2] * w * h * vs;
        let len = usize::try_from(w * h * size[2] * vs).ok()?;
        let mut m = MappedRange::new(plain.file, plain.path, start, len).ok()?;
        native_saturated(bytemuck::cast_slice_mut::<u8, T>(m.bytes_mut()));
        Some(m)
    }

    fn constant(&self, origin: [u64; 3], size: [u64; 3]) -> Option<T> {
        // A sequential source is read strictly in order: no hints.
        if self.source.sequential() {
            return None;
        }
        let bytes = self.source.constant_box(origin, size)?;
        if bytes.len() != T::DTYPE.size() {
            return None;
        }
        let mut v = [T::from_le_slice(&bytes)];
        saturate_infinite(&mut v);
        Some(v[0])
    }
}

/// An already written level, read back brick by brick from the temporary data file.
struct LevelReader<'a, T> {
    ctx: &'a Ctx<'a>,
    level: usize,
    /// The nodes (and constant values) of every level up to `level`, by global node index.
    nodes: &'a [Node],
    consts: &'a [T],
}

impl<T: Voxel> LevelReader<'_, T> {
    /// The value of every voxel of `[origin, origin+size)` when all the bricks holding them are
    /// constant with the same bits: read from the octree, no voxel touched.
    fn constant(&self, origin: [u64; 3], size: [u64; 3]) -> Option<T> {
        let g = self.ctx.geometry;
        // The bricks owning the box's voxels hold the whole box.
        let range = |a: usize| g.owning_bricks(self.level, a, origin[a], origin[a] + size[a] - 1);
        let mut value: Option<T> = None;
        for bz in range(2) {
            for by in range(1) {
                for bx in range(0) {
                    let ni = g.node_index(self.level, [bx, by, bz]) as usize;
                    if self.nodes[ni].offset != NOT_STORED {
                        return None;
                    }
                    let v = self.consts[ni];
                    match value {
                        Some(w) if w.bits() != v.bits() => return None,
                        _ => value = Some(v),
                    }
                }
            }
        }
        value
    }
}

impl<T: Voxel> BoxReader<T> for LevelReader<'_, T> {
    fn read(&self, origin: [u64; 3], size: [u64; 3], out: &mut [T]) -> Result<(), VolumeError> {
        let g = self.ctx.geometry;
        let hi = [0, 1, 2].map(|a| origin[a] + size[a] - 1);
        // The owned parts partition each axis, so every output voxel is written exactly once.
        let owned = |a: usize, i: u64| g.owned_part(self.level, a, i, origin[a], hi[a]);
        let range = |a: usize| g.owning_bricks(self.level, a, origin[a], hi[a]);
        let plane = (size[0] * size[1]) as usize;
        // Split the output into the z-ranges owned by each brick layer: contiguous chunks.
        let mut chunks: Vec<(u64, &mut [T])> = Vec::new();
        let mut rest = out;
        for bz in range(2) {
            let (z0, z1) = owned(2, bz);
            let (head, tail) = rest.split_at_mut(((z1 - z0 + 1) as usize) * plane);
            chunks.push((bz, head));
            rest = tail;
        }
        let isa = Isa::from_env();
        chunks.into_par_iter().try_for_each(|(bz, chunk)| {
            let (z0, z1) = owned(2, bz);
            let (mut scratch, mut rows): (Vec<T>, Vec<T>) = (Vec::new(), Vec::new());
            for by in range(1) {
                let (y0, y1) = owned(1, by);
                for bx in range(0) {
                    let (x0, x1) = owned(0, bx);
                    let ni = g.node_index(self.level, [bx, by, bz]) as usize;
                    let node = &self.nodes[ni];
                    let bo = g.brick_origin([bx, by, bz]);
                    if node.offset == NOT_STORED {
                        let v = self.consts[ni];
                        for z in z0..=z1 {
                            for y in y0..=y1 {
                                let row = ((z - z0) * size[1] + (y - origin[1])) * size[0];
                                let s = (row + x0 - origin[0]) as usize;
                                chunk[s..s + (x1 - x0 + 1) as usize].fill(v);
                            }
                        }
                        continue;
                    }
                    // An edge brick stores only its valid voxels, so its length and layout
                    // come from its shape.
                    let ix = self.ctx.indexer(ni);
                    // The read fills it: cleared only when its length changes.
                    if scratch.len() != ix.voxels() {
                        scratch.clear();
                        scratch.resize(ix.voxels(), T::default());
                    }
                    self.ctx
                        .read
                        .read_exact_at(bytemuck::cast_slice_mut(&mut scratch), node.offset)
                        .map_err(VolumeError::io(self.ctx.data_path))?;
                    native_order(&mut scratch);
                    let (n, u0) = ((x1 - x0 + 1) as usize, (x0 - bo[0]) as usize);
                    // Row-major in the brick (an edge brick, or the linear layout), or made so:
                    // then every row is a slice of it.
                    let [ex, ey, _] = ix.extent().map(|e| e as usize);
                    let (bricked, row_at): (&[T], &dyn Fn(usize, usize) -> usize) =
                        if !ix.is_full() || ix.layout() == Layout::Linear {
                            (&scratch, &|y, z| (ix.z()[z] + ix.y()[y]) as usize)
                        } else {
                            rows.resize(ix.voxels(), T::default());
                            kernels::rows_from_morton(isa, &scratch, ix, &mut rows);
                            (&rows, &|y, z| (z * ey + y) * ex)
                        };
                    for z in z0..=z1 {
                        for y in y0..=y1 {
                            let src = row_at((y - bo[1]) as usize, (z - bo[2]) as usize);
                            let row = (((z - z0) * size[1] + (y - origin[1])) * size[0]) as usize;
                            let dst = &mut chunk[row + (x0 - origin[0]) as usize..][..n];
                            dst.copy_from_slice(&bricked[src + u0..][..n]);
                        }
                    }
                }
            }
            Ok::<(), VolumeError>(())
        })
    }
}

/// Level l+1 from level l: the separable (1/4, 1/2, 1/4) filter, clamped at the edges, in f64.
/// It also measures each coarse brick's direct error (see [`brick_errors`]).
struct CoarseReader<'a, T> {
    fine: LevelReader<'a, T>,
    /// Level 1 of a source that lies in a file as it is: the finer boxes of tiles are mapped
    /// (whole slabs) or read (whole rows) from the file, level 0 itself, instead of read back
    /// from the written bricks, where the page cache holds them ([`Self::cached_in_file`]).
    source: Option<FileLevel0<'a>>,
    fine_dims: [u64; 3],
    /// The coarse level's geometry.
    coarse: voxcast_format::LevelGeometry,
    /// Per coarse brick read so far: (node index, max and RMS of the direct error).
    errors: std::sync::Mutex<Vec<(usize, f32, f32)>>,
    /// Finer boxes' buffers kept for the next read: a fresh one each time costs a page fault
    /// and a zeroed page per 4 KiB (a quarter of the converter's time once its loops were fast).
    spare: std::sync::Mutex<Spare<T>>,
    /// Where a tile's first finer box comes from, and its buffer goes when the level ends.
    buffers: &'a Buffers<T>,
    /// A label volume: the mode instead of the filter, and the label error.
    labels: bool,
}

/// Level 0 as a source's file holds it, for level 1 (see [`CoarseReader`]).
struct FileLevel0<'a> {
    reader: SourceReader<'a>,
    /// The whole file mapped, nothing read in: which of its pages the page cache holds.
    pages: MappedFile,
    /// The byte of voxel (0, 0, 0).
    offset: u64,
}

/// The buffers a [`CoarseReader`] keeps: one for the tiles' finer boxes (one tile is read at a
/// time) and at most one per thread plus one for single bricks' (read by the workers), so what
/// it holds stays within the memory bound of the module docs.
struct Spare<T> {
    tile: Option<Vec<T>>,
    bricks: Vec<Vec<T>>,
}

impl<T> Default for Spare<T> {
    fn default() -> Self {
        Spare {
            tile: None,
            bricks: Vec::new(),
        }
    }
}

/// Tile buffers and finer boxes kept from one level to the next and cut to its sizes: a page
/// touched for the first time cost about ten times one written again here (600 MB: 0.33 s
/// against 0.035 s), and each level used to fault in its buffers afresh. Whatever a level does
/// not take is dropped when it ends.
struct Buffers<T> {
    /// Given back during this level.
    kept: std::sync::Mutex<Vec<Vec<T>>>,
    /// Left from the level before, for this level to take.
    left: std::sync::Mutex<Vec<Vec<T>>>,
}

impl<T: Voxel> Buffers<T> {
    fn new() -> Self {
        Buffers {
            kept: Default::default(),
            left: Default::default(),
        }
    }

    /// Hand what the level that ended kept to the next one, dropping what it did not take.
    fn next_level(&self) {
        let kept = std::mem::take(&mut *self.kept.lock().unwrap_or_else(|e| e.into_inner()));
        *self.left.lock().unwrap_or_else(|e| e.into_inner()) = kept;
    }

    /// A buffer of `len` voxels whose values are unspecified (the caller writes them all): the
    /// smallest left buffer that holds them, else the largest one grown, else a new one. Its
    /// pages beyond `len` are given back.
    fn take(&self, len: usize) -> Vec<T> {
        let mut left = self.left.lock().unwrap_or_else(|e| e.into_inner());
        let fits = (0..left.len())
            .filter(|&i| left[i].capacity() >= len)
            .min_by_key(|&i| left[i].capacity());
        let largest = (0..left.len()).max_by_key(|&i| left[i].capacity());
        let mut v = fits.or(largest).map(|i| left.swap_remove(i)).unwrap_or_default();
        drop(left);
        v.resize(len, T::default());
        v.shrink_to(len);
        v
    }

    fn give(&self, v: Vec<T>) {
        self.kept.lock().unwrap_or_else(|e| e.into_inner()).push(v);
    }
}

/// Local fine taps (2j-1, 2j, 2j+1 clamped) for coarse indices `o .. o+n`, relative to `fine_lo`.
fn taps(o: u64, n: u64, fine_n: u64, fine_lo: u64) -> Vec<[usize; 3]> {
    (o..o + n)
        .map(|j| {
            let t = |d: i64| ((2 * j as i64 + d).clamp(0, fine_n as i64 - 1) as u64 - fine_lo) as usize;
            [t(-1), t(0), t(1)]
        })
        .collect()
}

/// The filter along one axis, in the order every implementation uses: (a/4 + b/2) + c/4.
#[inline(always)]
fn tap3(a: f64, b: f64, c: f64) -> f64 {
    (0.25 * a + 0.5 * b) + 0.25 * c
}

/// Where the filter reads and writes: per-axis taps (from [`taps`]), the coarse box's x and y size
/// and the fine box's x and y size (both row-major, x fastest).
struct FilterShape<'a> {
    taps: [&'a [[usize; 3]]; 3],
    coarse: [usize; 2],
    fine: [usize; 2],
    /// One task per coarse z-plane on the rayon pool, or all on the caller's thread.
    parallel: bool,
    /// The instruction set of the integer loops ([`Isa::from_env`] but in tests).
    isa: Isa,
}

/// `body(state, (k, plane k of out))` for every plane of `plane` elements of `out`: on the rayon
/// pool (one `init()` per task) or serially on the caller's thread.
fn planes<T: Send, S>(
    out: &mut [T],
    plane: usize,
    parallel: bool,
    init: impl Fn() -> S + Sync + Send,
    body: impl Fn(&mut S, (usize, &mut [T])) + Sync + Send,
) {
    if parallel {
        out.par_chunks_mut(plane).enumerate().for_each_init(init, body);
    } else {
        let mut state = init();
        out.chunks_mut(plane)
            .enumerate()
            .for_each(|item| body(&mut state, item));
    }
}

/// Level l+1's box `[origin, origin + size)` into `out` (row-major, x fastest) from `fine`, the
/// level-l box that [`fine_box`] names for it (row-major), with the converter's filter (the
/// mode for `labels`): the same voxels [`convert`] writes there. Serial, on the caller's thread,
/// for callers inside a lazily filled brick (`TreeVolume::from_source`), where rayon's work
/// stealing could run a task that waits on the brick being filled.
pub(crate) fn filter_level_box<T: Voxel>(
    fine: &[T],
    fine_dims: [u64; 3],
    origin: [u64; 3],
    size: [u64; 3],
    out: &mut [T],
    labels: bool,
) {
    filter_axes_box(fine, fine_dims, origin, size, out, labels, [true; 3]);
}

/// [`filter_level_box`] halving only the axes `halve` names: along the others a coarse voxel
/// is its fine voxel (the filter's three taps all read it, which the filter keeps exactly), and
/// `fine` is the box [`fine_box_axes`] names.
fn filter_axes_box<T: Voxel>(
    fine: &[T],
    fine_dims: [u64; 3],
    origin: [u64; 3],
    size: [u64; 3],
    out: &mut [T],
    labels: bool,
    halve: [bool; 3],
) {
    let (flo, fsize) = fine_box_axes(origin, size, fine_dims, halve);
    let axis = |a: usize| {
        if halve[a] {
            taps(origin[a], size[a], fine_dims[a], flo[a])
        } else {
            (origin[a]..origin[a] + size[a])
                .map(|j| [(j - flo[a]) as usize; 3])
                .collect()
        }
    };
    let (tx, ty, tz) = (axis(0), axis(1), axis(2));
    let shape = FilterShape {
        taps: [&tx, &ty, &tz],
        coarse: [size[0] as usize, size[1] as usize],
        fine: [fsize[0] as usize, fsize[1] as usize],
        parallel: false,
        isa: Isa::from_env(),
    };
    if labels {
        mode_box(fine, out, &shape);
    } else {
        filter_box(fine, out, &shape);
    }
}

/// Level l+1 from a box of level l: the (1/4, 1/2, 1/4) filter along x, then y, then z, each
/// coarse z-plane on its own task. 8- and 16-bit types run in `i32` (weights 1, 2, 1, one
/// rounding at the end), the others in f64 as [`tap3`] orders it; both give the f64 27-tap
/// triple sum's value rounded once: exactly for every integer type (u32's partial sums are exact
/// in f64 as well); for f32 (the f64 code of before, unchanged) within one f32 unit in the last
/// place plus `8 * f64::EPSILON` times the largest input magnitude (the separable order rounds
/// its f64 sums differently from the triple sum, which shows when terms cancel; see the test).
fn filter_box<T: Voxel>(fine: &[T], out: &mut [T], shape: &FilterShape<'_>) {
    use bytemuck::{cast_slice, cast_slice_mut};
    match T::DTYPE {
        DType::U8 => filter_int::<u8>(cast_slice(fine), cast_slice_mut(out), shape),
        DType::I8 => filter_int::<i8>(cast_slice(fine), cast_slice_mut(out), shape),
        DType::U16 => filter_int::<u16>(cast_slice(fine), cast_slice_mut(out), shape),
        DType::I16 => filter_int::<i16>(cast_slice(fine), cast_slice_mut(out), shape),
        DType::U32 | DType::F32 => filter_f64(fine, out, shape),
    }
}

fn filter_int<P: SmallInt>(fine: &[P], out: &mut [P], shape: &FilterShape<'_>) {
    let [tx, ty, tz] = shape.taps;
    let [cx, cy] = shape.coarse;
    let [fx, fy] = shape.fine;
    let x = XTaps::new(tx);
    let isa = shape.isa;
    planes(
        out,
        cx * cy,
        shape.parallel,
        // One scratch per task: a task filters consecutive coarse planes, which share fine planes.
        || kernels::FilterScratch::new(fy, cx, cy),
        |scratch, (k, dst)| {
            kernels::filter_plane(isa, fine, &tz[k], &x, ty, [fx, fy], scratch, dst);
        },
    );
}

fn filter_f64<T: Voxel>(fine: &[T], out: &mut [T], shape: &FilterShape<'_>) {
    let [tx, ty, tz] = shape.taps;
    let [cx, cy] = shape.coarse;
    let [fx, fy] = shape.fine;
    planes(
        out,
        cx * cy,
        shape.parallel,
        // `held`: the fine plane whose x and y passes `plane` holds, reused by the next coarse
        // plane (as in the integer filter).
        || (vec![0f64; fy * cx], vec![0f64; cx * cy], vec![0f64; cx * cy], None),
        |(xpass, plane, acc, held), (k, dst)| {
            for (t, &fz) in tz[k].iter().enumerate() {
                if *held != Some(fz) {
                    let fplane = &fine[fz * fx * fy..(fz + 1) * fx * fy];
                    // Filter along x every fine row of this fine plane.
                    for y in 0..fy {
                        let row = &fplane[y * fx..(y + 1) * fx];
                        for (i, tp) in tx.iter().enumerate() {
                            xpass[y * cx + i] = tap3(row[tp[0]].to_f64(), row[tp[1]].to_f64(), row[tp[2]].to_f64());
                        }
                    }
                    // Then along y.
                    for (j, tp) in ty.iter().enumerate() {
                        for i in 0..cx {
                            plane[j * cx + i] =
                                tap3(xpass[tp[0] * cx + i], xpass[tp[1] * cx + i], xpass[tp[2] * cx + i]);
                        }
                    }
                    *held = Some(fz);
                }
                // Then along z, accumulated in the same order as `tap3`.
                match t {
                    0 => acc.iter_mut().zip(plane.iter()).for_each(|(a, p)| *a = 0.25 * p),
                    1 => acc.iter_mut().zip(plane.iter()).for_each(|(a, p)| *a += 0.5 * p),
                    _ => acc.iter_mut().zip(plane.iter()).for_each(|(a, p)| *a += 0.25 * p),
                }
            }
            for (d, a) in dst.iter_mut().zip(acc.iter()) {
                *d = T::from_f64(*a);
            }
        },
    );
}

/// What the filter makes of a region where every input is `v`, in the same operations as
/// [`filter_f64`] (so the bits are the same: `v` itself for every finite value; the integer
/// filter of [`filter_int`] gives `v` exactly too).
fn filter_constant<T: Voxel>(v: T) -> T {
    let f = v.to_f64();
    let x = tap3(f, f, f);
    let y = tap3(x, x, x);
    let mut acc = 0.25 * y;
    acc += 0.5 * y;
    acc += 0.25 * y;
    T::from_f64(acc)
}

/// The fine box (level l) that the coarse box `[origin, origin + size)` (level l + 1) is filtered
/// from, along the axes `halve` names; along the others the fine box is the coarse one.
pub fn fine_box_axes(origin: [u64; 3], size: [u64; 3], fine_dims: [u64; 3], halve: [bool; 3]) -> ([u64; 3], [u64; 3]) {
    let (lo, n) = fine_box(origin, size, fine_dims);
    (
        [0, 1, 2].map(|a| if halve[a] { lo[a] } else { origin[a] }),
        [0, 1, 2].map(|a| if halve[a] { n[a] } else { size[a] }),
    )
}

/// The converter's policy for float voxels: +-Inf becomes +-f32::MAX (nothing for integer types).
pub(crate) fn saturate_infinite<T: Voxel>(voxels: &mut [T]) {
    if T::DTYPE.is_float() {
        for v in bytemuck::cast_slice_mut::<T, f32>(voxels) {
            if v.is_infinite() {
                *v = v.signum() * f32::MAX;
            }
        }
    }
}

/// Halve the axes `halve` names of a box of voxels of type `dtype` (native byte order): `fine`
/// is the box [`fine_box_axes`] names in a grid of `fine_dims`, `out` gets the box
/// `[origin, origin + size)` of the halved grid, filtered as the converter filters a level from
/// the one below it (the mode for `labels`; +-Inf first becomes +-f32::MAX, as the converter
/// makes it at level 0), identity along the other axes. An OME-Zarr level
/// with per-axis factors (1, 2, 2) becomes the pyramid's isotropic level this way
/// (docs/in-place.md). Panics unless both byte counts match their boxes.
#[allow(clippy::too_many_arguments)]
pub fn halve_axes_box(
    dtype: DType,
    labels: bool,
    fine: &[u8],
    fine_dims: [u64; 3],
    origin: [u64; 3],
    size: [u64; 3],
    halve: [bool; 3],
    out: &mut [u8],
) {
    fn run<T: Voxel>(
        labels: bool,
        fine: &[u8],
        fine_dims: [u64; 3],
        origin: [u64; 3],
        size: [u64; 3],
        halve: [bool; 3],
        out: &mut [u8],
    ) {
        let (_, fsize) = fine_box_axes(origin, size, fine_dims, halve);
        let n = |s: [u64; 3]| s.iter().product::<u64>() as usize * std::mem::size_of::<T>();
        assert!(
            fine.len() == n(fsize) && out.len() == n(size),
            "halve_axes_box: byte counts"
        );
        // Copies: the byte buffers need not be aligned for T.
        let mut typed = vec![T::default(); fsize.iter().product::<u64>() as usize];
        bytemuck::cast_slice_mut::<T, u8>(&mut typed).copy_from_slice(fine);
        saturate_infinite(&mut typed);
        let fine = typed;
        let mut coarse = vec![T::default(); size.iter().product::<u64>() as usize];
        filter_axes_box(&fine, fine_dims, origin, size, &mut coarse, labels, halve);
        out.copy_from_slice(bytemuck::cast_slice(&coarse));
    }
    match dtype {
        DType::U8 => run::<u8>(labels, fine, fine_dims, origin, size, halve, out),
        DType::I8 => run::<i8>(labels, fine, fine_dims, origin, size, halve, out),
        DType::U16 => run::<u16>(labels, fine, fine_dims, origin, size, halve, out),
        DType::I16 => run::<i16>(labels, fine, fine_dims, origin, size, halve, out),
        DType::U32 => run::<u32>(labels, fine, fine_dims, origin, size, halve, out),
        DType::F32 => run::<f32>(labels, fine, fine_dims, origin, size, halve, out),
    }
}

/// The fine box (level l) needed for the coarse box `[origin, origin+size)` at level l+1.
pub(crate) fn fine_box(origin: [u64; 3], size: [u64; 3], fine_dims: [u64; 3]) -> ([u64; 3], [u64; 3]) {
    let lo = [0, 1, 2].map(|a| (2 * origin[a]).saturating_sub(1).min(fine_dims[a] - 1));
    let hi = [0, 1, 2].map(|a| (2 * (origin[a] + size[a] - 1) + 1).min(fine_dims[a] - 1));
    (lo, [0, 1, 2].map(|a| hi[a] - lo[a] + 1))
}

impl<T: Voxel> BoxReader<T> for CoarseReader<'_, T> {
    fn read(&self, origin: [u64; 3], size: [u64; 3], out: &mut [T]) -> Result<(), VolumeError> {
        let (flo, fsize) = fine_box(origin, size, self.fine_dims);
        let need = (fsize[0] * fsize[1] * fsize[2]) as usize;
        // A box larger than one brick's is a tile's (read one at a time, by the reader thread).
        let brick = 2 * self.fine.ctx.brick + 1;
        let tile = need as u64 > brick * brick * brick;
        let take = |spare: &mut Spare<T>| {
            if tile {
                spare.tile.take()
            } else {
                spare.bricks.pop()
            }
        };
        // Whole rows of the file are one read per plane (or one map); a single brick's box is
        // read back.
        let rows = tile && flo[0] == 0 && fsize[0] == self.fine_dims[0];
        let file = self
            .source
            .as_ref()
            .filter(|f| rows && self.cached_in_file(f, flo, fsize));
        let planes = flo[..2] == [0, 0] && fsize[..2] == self.fine_dims[..2];
        let mapped = file.filter(|_| planes).and_then(|f| {
            // The map takes the place of the finer box's buffer in the memory bound: freed first.
            self.spare.lock().unwrap_or_else(|e| e.into_inner()).tile = None;
            BoxReader::<T>::map(&f.reader, flo, fsize)
        });
        if let Some(m) = mapped {
            self.fine
                .ctx
                .mapped_bytes
                .fetch_add(m.bytes().len() as u64, Ordering::Relaxed);
            self.fine.ctx.check_cancel()?;
            self.filter_fine(bytemuck::cast_slice(m.bytes()), (flo, fsize), origin, size, out);
            return Ok(());
        }
        let kept = take(&mut self.spare.lock().unwrap_or_else(|e| e.into_inner()));
        // Not cleared first: `LevelReader::read` writes every voxel.
        let mut fine = match kept {
            Some(mut f) => {
                f.resize(need, T::default());
                f
            }
            None if tile => self.buffers.take(need),
            None => vec![T::default(); need],
        };
        let r = self.filter_from(file.map(|f| &f.reader), &mut fine, (flo, fsize), origin, size, out);
        let mut spare = self.spare.lock().unwrap_or_else(|e| e.into_inner());
        if tile {
            spare.tile = Some(fine);
        } else if spare.bricks.len() <= self.fine.ctx.threads {
            spare.bricks.push(fine);
        }
        r
    }

    /// A coarse box is constant when the fine voxels its filter reads are all one value that the
    /// filter keeps (every finite value; a NaN may change its bits). Its direct error is then 0,
    /// exactly what `read` would measure.
    fn constant(&self, origin: [u64; 3], size: [u64; 3]) -> Option<T> {
        let (flo, fsize) = fine_box(origin, size, self.fine_dims);
        let v = self.fine.constant(flo, fsize)?;
        // The mode of one id is that id.
        (self.labels || filter_constant(v).bits() == v.bits()).then_some(v)
    }
}

impl<T: Voxel> CoarseReader<'_, T> {
    /// Whether the finer box of whole rows `(flo, fsize)` is read from the file rather than back
    /// from level 0's bricks: where the page cache holds all of it. A file larger than memory
    /// reads back where it was evicted: read again from the disk, a sparse scan's file cost
    /// 12-15 % more time than its bricks (docs/benchmarks.md).
    fn cached_in_file(&self, f: &FileLevel0<'_>, flo: [u64; 3], fsize: [u64; 3]) -> bool {
        let [w, h, _] = self.fine_dims;
        let vs = T::DTYPE.size() as u64;
        let len = fsize[1] * w * vs;
        (flo[2]..flo[2] + fsize[2]).all(|z| {
            let at = f.offset + (z * h + flo[1]) * w * vs;
            f.pages.resident_bytes(at, len) >= len
        })
    }

    /// [`BoxReader::read`] with the finer box's buffer `fine` given, read from `source` or back
    /// from the finer level's bricks.
    fn filter_from(
        &self,
        source: Option<&SourceReader<'_>>,
        fine: &mut [T],
        (flo, fsize): ([u64; 3], [u64; 3]),
        origin: [u64; 3],
        size: [u64; 3],
        out: &mut [T],
    ) -> Result<(), VolumeError> {
        match source {
            Some(s) => s.read(flo, fsize, fine)?,
            None => self.fine.read(flo, fsize, fine)?,
        }
        self.fine.ctx.check_cancel()?;
        self.filter_fine(fine, (flo, fsize), origin, size, out);
        Ok(())
    }

    /// Filters the finer box `fine` into `out` and records the coarse bricks' direct errors.
    fn filter_fine(
        &self,
        fine: &[T],
        (flo, fsize): ([u64; 3], [u64; 3]),
        origin: [u64; 3],
        size: [u64; 3],
        out: &mut [T],
    ) {
        let tx = taps(origin[0], size[0], self.fine_dims[0], flo[0]);
        let ty = taps(origin[1], size[1], self.fine_dims[1], flo[1]);
        let tz = taps(origin[2], size[2], self.fine_dims[2], flo[2]);
        let shape = FilterShape {
            taps: [&tx, &ty, &tz],
            coarse: [size[0] as usize, size[1] as usize],
            fine: [fsize[0] as usize, fsize[1] as usize],
            parallel: true,
            isa: Isa::from_env(),
        };
        if self.labels {
            mode_box(fine, out, &shape);
            let errs = label_errors(
                (fine, flo, fsize),
                (out, origin, size),
                self.fine_dims,
                &self.coarse,
                self.fine.ctx.brick - 1,
                self.fine.ctx.geometry,
                self.fine.level + 1,
            );
            self.errors.lock().unwrap_or_else(|e| e.into_inner()).extend(errs);
            return;
        }
        filter_box(fine, out, &shape);
        let errs = brick_errors(
            (fine, flo, fsize),
            (out, origin, size),
            self.fine_dims,
            &self.coarse,
            self.fine.ctx.brick - 1,
            self.fine.ctx.geometry,
            self.fine.level + 1,
        );
        self.errors.lock().unwrap_or_else(|e| e.into_inner()).extend(errs);
    }
}

/// Level l+1 of a label volume from a box of level l: each coarse voxel takes the id with the
/// largest weight among the 27 fine voxels the filter of section 6 reads, weighted as the
/// filter weighs them (1, 2, 1 per axis: 8 for the centre voxel, 1 for a corner, out of 64;
/// a clamped tap counts again). Ties go to the smallest id. An id of the result is always one
/// of its inputs, so no level invents a label.
fn mode_box<T: Voxel>(fine: &[T], out: &mut [T], shape: &FilterShape<'_>) {
    let [tx, ty, tz] = shape.taps;
    let [cx, cy] = shape.coarse;
    let [fx, fy] = shape.fine;
    const W: [u32; 3] = [1, 2, 1];
    planes(
        out,
        cx * cy,
        shape.parallel,
        || Vec::<(f64, T, u32)>::with_capacity(27),
        |votes, (k, dst)| {
            for (j, tpy) in ty.iter().enumerate() {
                for (i, tpx) in tx.iter().enumerate() {
                    votes.clear();
                    for (a, &fz) in tz[k].iter().enumerate() {
                        for (b, &fyy) in tpy.iter().enumerate() {
                            let row = &fine[(fz * fy + fyy) * fx..][..fx];
                            for (c, &fxx) in tpx.iter().enumerate() {
                                let v = row[fxx];
                                let w = W[a] * W[b] * W[c];
                                let key = v.to_f64();
                                match votes.iter_mut().find(|e| e.0 == key) {
                                    Some(e) => e.2 += w,
                                    None => votes.push((key, v, w)),
                                }
                            }
                        }
                    }
                    // Largest weight; among equal weights the smallest id.
                    let best = votes
                        .iter()
                        .copied()
                        .reduce(|b, e| if e.2 > b.2 || (e.2 == b.2 && e.0 < b.0) { e } else { b })
                        .expect("27 votes");
                    dst[j * cx + i] = best.1;
                }
            }
        },
    );
}

/// The bricks of a coarse level (`lg`, `c` cells a brick) whose first voxel is in the box
/// `[co, co + csize)`; one starting on the box's last plane belongs to the next box (unless the
/// level is one voxel thick there).
fn bricks_starting_in(co: [u64; 3], csize: [u64; 3], lg: &voxcast_format::LevelGeometry, c: u64) -> Vec<[u64; 3]> {
    let chi = [0, 1, 2].map(|a| co[a] + csize[a] - 1);
    let bricks = |a: usize| {
        (co[a].div_ceil(c)..lg.bricks[a]).take_while(move |&i| i * c < chi[a] || (lg.dims[a] == 1 && i == 0))
    };
    let mut list = Vec::new();
    for bz in bricks(2) {
        for by in bricks(1) {
            for bx in bricks(0) {
                list.push([bx, by, bz]);
            }
        }
    }
    list
}

/// The direct error of every label brick that starts inside a coarse box (the bricks of
/// [`brick_errors`]): at each finer voxel `x` of the brick's region, `d(x) = 1` when the coarse
/// level's nearest voxel (coarse index `ceil(x / 2)` per axis, what a renderer's nearest sample
/// at the finer voxel's position reads) holds another id, else 0. Returns (node index, max d,
/// sqrt(mean d)): the RMS of an indicator is the square root of the share of changed voxels.
fn label_errors<T: Voxel>(
    (fine, flo, fsize): (&[T], [u64; 3], [u64; 3]),
    (coarse, co, csize): (&[T], [u64; 3], [u64; 3]),
    fine_dims: [u64; 3],
    lg: &voxcast_format::LevelGeometry,
    c: u64,
    g: &Geometry,
    level: usize,
) -> Vec<(usize, f32, f32)> {
    let list = bricks_starting_in(co, csize, lg, c);
    let (cx, cy) = (csize[0] as usize, csize[1] as usize);
    let (fx, fy) = (fsize[0] as usize, fsize[1] as usize);
    list.par_iter()
        .map(|&bi| {
            let clo = [0, 1, 2].map(|a| bi[a] * c);
            let chi_b = [0, 1, 2].map(|a| (clo[a] + c).min(lg.dims[a] - 1));
            let fhi = [0, 1, 2].map(|a| (2 * chi_b[a]).min(fine_dims[a] - 1));
            let (mut changed, mut n) = (0u64, 0u64);
            for z in 2 * clo[2]..=fhi[2] {
                let cz = (z.div_ceil(2) - co[2]) as usize;
                for y in 2 * clo[1]..=fhi[1] {
                    let cyy = (y.div_ceil(2) - co[1]) as usize;
                    let frow = &fine[((z - flo[2]) as usize * fy + (y - flo[1]) as usize) * fx..][..fx];
                    let crow = &coarse[(cz * cy + cyy) * cx..][..cx];
                    for x in 2 * clo[0]..=fhi[0] {
                        let f = frow[(x - flo[0]) as usize];
                        let q = crow[(x.div_ceil(2) - co[0]) as usize];
                        changed += (f.bits() != q.bits()) as u64;
                        n += 1;
                    }
                }
            }
            let share = if n > 0 { changed as f64 / n as f64 } else { 0.0 };
            let dmax = if changed > 0 { 1.0 } else { 0.0 };
            (g.node_index(level, bi) as usize, dmax, share.sqrt() as f32)
        })
        .collect()
}

/// The direct error of every coarse brick that starts inside a coarse box: over the brick's
/// region, the difference between the coarse level's trilinear reconstruction and the finer
/// level's voxels, at the finer voxels (where the difference of the two trilinear functions has
/// its extremes, so the maximum is exact over the continuous region). Returns (node index, max,
/// RMS) per brick; NaN voxels are left out.
fn brick_errors<T: Voxel>(
    (fine, flo, fsize): (&[T], [u64; 3], [u64; 3]),
    (coarse, co, csize): (&[T], [u64; 3], [u64; 3]),
    fine_dims: [u64; 3],
    lg: &voxcast_format::LevelGeometry,
    c: u64,
    g: &Geometry,
    level: usize,
) -> Vec<(usize, f32, f32)> {
    let list = bricks_starting_in(co, csize, lg, c);
    let frame = |bi: [u64; 3]| error_frame(bi, c, lg.dims, fine_dims, (flo, fsize), (co, csize));
    // 8- and 16-bit types: exact integers, a row of bricks (along x) at a time so the finer
    // rows stream through once; `None` where the f64 loop must decide. A row's finer planes are
    // shared among workers where there are few rows (a tile of one brick row left one worker
    // with all of a level's error loop).
    let isa = Isa::from_env();
    let rows: Vec<&[[u64; 3]]> = list.chunk_by(|a, b| a[1] == b[1] && a[2] == b[2]).collect();
    let exact: Vec<Option<(f64, f64, u64)>> = if T::DTYPE.size() > 2 {
        vec![None; list.len()]
    } else {
        let frames: Vec<Vec<ErrorFrame>> = rows
            .iter()
            .map(|row| row.iter().map(|&bi| frame(bi)).collect())
            .collect();
        let pieces = (4 * rayon::current_num_threads() as u64).div_ceil(rows.len().max(1) as u64);
        let parts: Vec<(usize, (u64, u64))> = frames
            .iter()
            .enumerate()
            .flat_map(|(i, fr)| {
                let (z0, z1) = (2 * fr[0].clo[2], fr[0].fhi[2]);
                let per = (z1 - z0 + 1).div_ceil(pieces);
                (z0..=z1)
                    .step_by(per as usize)
                    .map(move |z| (i, (z, (z + per - 1).min(z1))))
            })
            .collect();
        let sums: Vec<(usize, Vec<ErrorSums>)> = parts
            .par_iter()
            .map(|&(i, planes)| {
                use bytemuck::cast_slice;
                let f = &frames[i];
                let sums = match T::DTYPE {
                    DType::U8 => kernels::int_errors::<u8>(isa, cast_slice(fine), cast_slice(coarse), f, planes),
                    DType::I8 => kernels::int_errors::<i8>(isa, cast_slice(fine), cast_slice(coarse), f, planes),
                    DType::U16 => kernels::int_errors::<u16>(isa, cast_slice(fine), cast_slice(coarse), f, planes),
                    DType::I16 => kernels::int_errors::<i16>(isa, cast_slice(fine), cast_slice(coarse), f, planes),
                    DType::U32 | DType::F32 => unreachable!("wider types take the f64 loop"),
                };
                (i, sums)
            })
            .collect();
        let mut per_row: Vec<Vec<ErrorSums>> = frames.iter().map(|f| vec![ErrorSums::default(); f.len()]).collect();
        for (i, part) in sums {
            for (acc, s) in per_row[i].iter_mut().zip(part) {
                *acc = acc.add(s);
            }
        }
        per_row.into_iter().flatten().map(ErrorSums::exact).collect()
    };
    list.par_iter()
        .zip(exact)
        .map(|(&bi, exact)| {
            let (emax, sum2, n) = exact.unwrap_or_else(|| f64_errors(fine, coarse, &frame(bi)));
            let rms = if n > 0 { (sum2 / n as f64).sqrt() } else { 0.0 };
            // Saturate: f32 data spanning +-f32::MAX has an error f32 cannot hold.
            let sat = |v: f64| v.min(f32::MAX as f64) as f32;
            (g.node_index(level, bi) as usize, sat(emax), sat(rms))
        })
        .collect()
}

/// Where coarse brick `bi` (edge `c + 1`, shared borders) lies in the boxes of [`brick_errors`]:
/// its coarse voxels and the finer voxels under them, per axis.
fn error_frame(
    bi: [u64; 3],
    c: u64,
    coarse_dims: [u64; 3],
    fine_dims: [u64; 3],
    (flo, fsize): ([u64; 3], [u64; 3]),
    (co, csize): ([u64; 3], [u64; 3]),
) -> ErrorFrame {
    let clo = [0, 1, 2].map(|a| bi[a] * c);
    let chi = [0, 1, 2].map(|a| (clo[a] + c).min(coarse_dims[a] - 1));
    let fhi = [0, 1, 2].map(|a| (2 * chi[a]).min(fine_dims[a] - 1));
    ErrorFrame {
        flo,
        fsize,
        co,
        csize,
        clo,
        chi,
        fhi,
    }
}

/// One brick's (max, sum of squares, count) of [`brick_errors`] in f64, every term in a fixed
/// order (so the sums are the same bits on every run).
fn f64_errors<T: Voxel>(fine: &[T], coarse: &[T], f: &ErrorFrame) -> (f64, f64, u64) {
    let (cx, cy) = (f.csize[0] as usize, f.csize[1] as usize);
    let (fx, fy) = (f.fsize[0] as usize, f.fsize[1] as usize);
    let (clo, chi, fhi, co, flo) = (f.clo, f.chi, f.fhi, f.co, f.flo);
    // Coarse taps (box-relative) and weight of the second tap for a finer voxel f.
    let tap = |a: usize, f: u64| -> (usize, usize, f64) {
        let j = (f / 2 - co[a]) as usize;
        if f.is_multiple_of(2) {
            (j, j, 0.0)
        } else {
            (j, j + 1, 0.5)
        }
    };
    let (mut emax, mut sum2, mut n) = (0f64, 0f64, 0u64);
    let mut row = vec![0f64; (chi[0] - clo[0] + 1) as usize];
    let mut recon: Vec<f64> = Vec::with_capacity(2 * row.len());
    for z in 2 * clo[2]..=fhi[2] {
        let (z0, z1, wz) = tap(2, z);
        for y in 2 * clo[1]..=fhi[1] {
            let (y0, y1, wy) = tap(1, y);
            // The coarse row at this (y, z): bilinear in y and z.
            let at = |zz: usize, yy: usize, i: usize| coarse[(zz * cy + yy) * cx + i].to_f64();
            for (k, r) in row.iter_mut().enumerate() {
                let i = (clo[0] - co[0]) as usize + k;
                let a = at(z0, y0, i) * (1.0 - wy) + at(z0, y1, i) * wy;
                let b = at(z1, y0, i) * (1.0 - wy) + at(z1, y1, i) * wy;
                *r = a * (1.0 - wz) + b * wz;
            }
            let frow = ((z - flo[2]) as usize * fy + (y - flo[1]) as usize) * fx;
            let fr = &fine[frow + (2 * clo[0] - flo[0]) as usize..=frow + (fhi[0] - flo[0]) as usize];
            // The reconstruction at each finer x: a coarse voxel (even) or the mean of two.
            recon.clear();
            recon.extend((0..fr.len()).map(|d| {
                if d % 2 == 0 {
                    row[d / 2]
                } else {
                    0.5 * (row[d / 2] + row[d / 2 + 1])
                }
            }));
            for (f, r) in fr.iter().zip(&recon) {
                let e = (f.to_f64() - r).abs();
                // Only floats can be NaN; the test folds away for integers.
                if T::DTYPE.is_float() && e.is_nan() {
                    continue;
                }
                emax = emax.max(e);
                sum2 += e * e;
                n += 1;
            }
        }
    }
    (emax, sum2, n)
}

/// A tile: a box of bricks at one level.
#[derive(Debug, Clone, Copy)]
struct Tile {
    b0: [u64; 3],
    b1: [u64; 3],
}

/// The voxel box a tile needs: from its first brick's origin to its last brick's last voxel.
fn tile_box(t: &Tile, dims: [u64; 3], c: u64) -> ([u64; 3], [u64; 3]) {
    let lo = t.b0.map(|b| b * c);
    let hi = [0, 1, 2].map(|a| ((t.b1[a] - 1) * c + c).min(dims[a] - 1));
    (lo, [0, 1, 2].map(|a| hi[a] - lo[a] + 1))
}

/// Where a level's tiles come from, which sets what a tile costs (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TileFrom {
    /// Level 0: the source.
    Source,
    /// A coarser level filtered from the finer level's bricks, read back into a buffer.
    FinerRead,
    /// Level 1 filtered from the source's file mapped, one finer box at a time and no buffer.
    FinerMapped,
}

/// Bytes a tile of `tb` bricks per axis costs (see the module docs).
fn tile_cost(from: TileFrom, tb: [u64; 3], dims: [u64; 3], brick: u64, vs: u64, threads: u64) -> u64 {
    let c = brick - 1;
    let s = [0, 1, 2].map(|a| (tb[a] * c + 1).min(dims[a]));
    let vox = s[0] * s[1] * s[2];
    let brick_scratch = brick * brick * brick * vs;
    // Bricks being made and being written: two runs per worker (`write_bricks`).
    let waiting = 2 * threads * run_length(tb[0], brick, vs) * brick_scratch;
    let fine = [0, 1, 2].map(|a| 2 * s[a] + 1);
    let fvox = fine[0] * fine[1] * fine[2];
    let filter = threads * (4 * s[0] * (2 * s[1] + 1) * 8 + brick_scratch);
    match from {
        TileFrom::Source => 2 * vox * vs + s[0] * s[1] * vs + waiting,
        TileFrom::FinerRead => 2 * (vox + fvox) * vs + filter + waiting,
        // The workers' single bricks (tiles known constant in part) are still read back.
        TileFrom::FinerMapped => (2 * vox + fvox + (threads + 1) * (2 * brick + 1).pow(3)) * vs + filter + waiting,
    }
}

/// Bricks a worker makes together along x (`write_bricks`): as many as fit in [`RUN_BYTES`],
/// at most the `row` bricks of a tile's row, at least one.
fn run_length(row: u64, brick: u64, vs: u64) -> u64 {
    (RUN_BYTES / (brick * brick * brick * vs)).clamp(1, row.max(1))
}

/// The bytes of a run of bricks ([`run_length`]): 16 bricks of 64^3 u16. A microbenchmark of the
/// Morton scatter from a 1024-voxel-wide slab on this project's 2-vCPU VM took 0.79 ns a voxel
/// brick by brick, 0.71 with 4 bricks together, 0.57 with 8 and 0.43 with 16.
const RUN_BYTES: u64 = 8 << 20;

/// The least memory a conversion of a sequential source (read in whole z-slabs, in order) of
/// `dims` voxels of `dtype` with `brick`-voxel bricks needs for level 0: one slab of bricks, one
/// thread (see the module docs). `None` for dimensions or a brick size the format refuses.
/// An importer uses it to choose a forward-only reader only where the converter can use one.
pub fn whole_slab_bytes(dims: [u64; 3], dtype: DType, brick: u64) -> Option<u64> {
    let lg = *Geometry::new(dims, brick).ok()?.level(0);
    Some(tile_cost(
        TileFrom::Source,
        [lg.bricks[0], lg.bricks[1], 1],
        lg.dims,
        brick,
        dtype.size() as u64,
        1,
    ))
}

/// Choose a tile (bricks per axis) for `level` within the budget: whole slabs first, then fewer
/// rows, then fewer columns; several brick layers when slabs are small.
fn plan_tile(ctx: &Ctx<'_>, level: usize, from: TileFrom, threads: u64, whole_slabs: bool) -> Option<[u64; 3]> {
    let lg = ctx.geometry.level(level);
    let vs = (ctx.brick_bytes / (ctx.brick * ctx.brick * ctx.brick)).max(1);
    let cost = |tb: [u64; 3]| tile_cost(from, tb, lg.dims, ctx.brick, vs, threads);
    let mut tb = [lg.bricks[0], lg.bricks[1], 1];
    while cost(tb) > ctx.budget {
        if whole_slabs {
            return None;
        } else if tb[1] > 1 {
            tb[1] = tb[1].div_ceil(2);
        } else if tb[0] > 1 {
            tb[0] = tb[0].div_ceil(2);
        } else {
            return None;
        }
    }
    // Grow in z while the tile is small, so small volumes still give every worker bricks.
    while tb[0] == lg.bricks[0] && tb[1] == lg.bricks[1] && tb[2] < lg.bricks[2] {
        let next = [tb[0], tb[1], (tb[2] * 2).min(lg.bricks[2])];
        if tb[0] * tb[1] * tb[2] >= 8 * threads || cost(next) > ctx.budget / 4 {
            break;
        }
        tb = next;
    }
    Some(tb)
}

/// Turn a row-major box of a level's voxels into bricks: brick `i` (origin `bricks[i].0`,
/// indexer `bricks[i].1`) gets its valid voxels (`ix.extent()` per axis) in its layout,
/// `ix.voxels()` of them in `outs[i]`. The full Morton bricks are made together, a pair of rows of
/// each at a time ([`kernels::morton_from_rows`]), so a row of bricks reads the box in long runs.
fn make_bricks<T: Voxel>(
    (data, box_lo, box_size): (&[T], [u64; 3], [u64; 3]),
    bricks: &[([u64; 3], &BrickIndexer)],
    outs: &mut [Vec<T>],
) {
    let (sx, sy) = (box_size[0] as usize, box_size[1] as usize);
    // Offset in the box of brick `lo`'s voxel (0, 0, 0).
    let start = |lo: [u64; 3]| {
        let at = |a: usize| (lo[a] - box_lo[a]) as usize;
        (at(2) * sy + at(1)) * sx + at(0)
    };
    let mut starts = Vec::new();
    let mut morton: Vec<&mut [T]> = Vec::new();
    let mut ix_m: Option<&BrickIndexer> = None;
    for (&(lo, ix), out) in bricks.iter().zip(outs.iter_mut()) {
        // Every voxel is written below, so a buffer of the right length is not cleared first.
        if out.len() != ix.voxels() {
            out.clear();
            out.resize(ix.voxels(), T::default());
        }
        let [ex, ey, _] = ix.extent().map(|e| e as usize);
        if !ix.is_full() || ix.layout() == Layout::Linear {
            // Row-major in the brick (an edge brick, or the linear layout): rows are contiguous.
            let s0 = start(lo);
            for (i, dst) in out.chunks_exact_mut(ex).enumerate() {
                let s = s0 + (i / ey) * sx * sy + (i % ey) * sx;
                dst.copy_from_slice(&data[s..][..ex]);
            }
        } else {
            // Every full Morton brick of a dataset has the same indexer.
            ix_m = Some(ix);
            starts.push(start(lo));
            morton.push(out.as_mut_slice());
        }
    }
    if let Some(ix) = ix_m {
        let src = kernels::RowBox {
            data,
            row: sx,
            plane: sx * sy,
            starts: &starts,
        };
        kernels::morton_from_rows(Isa::from_env(), &src, ix, &mut morton);
    }
}

/// Min/max/constant test and CRC of a finished brick (over its valid voxels, which are all it
/// holds); for a stored brick, its bytes are left little-endian in `brick` for [`write_bricks`],
/// which sets the offset.
fn finish_brick<T: Voxel>(node: usize, brick: &mut [T]) -> BrickResult<T> {
    let first = brick[0];
    if all_bits_equal(brick, first.bits()) {
        return constant_brick(node, first);
    }
    let (lo, hi) = value_range(brick);
    if cfg!(target_endian = "big") {
        for v in brick.iter_mut() {
            let mut le = [0u8; 4];
            v.write_le(&mut le);
            *v = bytemuck::pod_read_unaligned(&le[..T::DTYPE.size()]);
        }
    }
    let crc = checksum(bytemuck::cast_slice(brick));
    BrickResult {
        node,
        node_rec: Node {
            range_min: f64::INFINITY,
            range_max: f64::NEG_INFINITY,
            brick_min: lo,
            brick_max: hi,
            // Set by `write_bricks`; anything but NOT_STORED marks the brick as stored.
            offset: 0,
            crc,
            flags: 0,
            err_max: 0.0,
            err_rms: 0.0,
        },
        value: T::default(),
    }
}

/// Whether every voxel has the bits `fb`: blocks of 64 voxels with no branch inside, so the test
/// vectorizes (an early exit at every voxel did not, and took a tenth of a sparse scan's
/// conversion), and a brick that is not constant usually stops in its first block.
fn all_bits_equal<T: Voxel>(brick: &[T], fb: u32) -> bool {
    let differs = |block: &[T]| block.iter().fold(0, |acc, v| acc | (v.bits() ^ fb)) != 0;
    let blocks = brick.chunks_exact(64);
    let rest = blocks.remainder();
    !(blocks.into_iter().any(differs) || differs(rest))
}

/// The smallest and largest value of a brick that is not constant; NaN is ignored. Integers are
/// compared in their own type (which the compiler vectorizes), floats in f64.
fn value_range<T: Voxel>(brick: &[T]) -> (f64, f64) {
    fn int<P: Copy + Ord + Into<f64>>(v: &[P]) -> (f64, f64) {
        let (lo, hi) = v.iter().fold((v[0], v[0]), |(lo, hi), &x| (lo.min(x), hi.max(x)));
        (lo.into(), hi.into())
    }
    use bytemuck::cast_slice;
    match T::DTYPE {
        DType::U8 => int::<u8>(cast_slice(brick)),
        DType::I8 => int::<i8>(cast_slice(brick)),
        DType::U16 => int::<u16>(cast_slice(brick)),
        DType::I16 => int::<i16>(cast_slice(brick)),
        DType::U32 => int::<u32>(cast_slice(brick)),
        DType::F32 => {
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for v in brick.iter() {
                let f = v.to_f64();
                // NaN fails both comparisons and so is ignored.
                if f < lo {
                    lo = f;
                }
                if f > hi {
                    hi = f;
                }
            }
            (lo, hi)
        }
    }
}

/// The result of a brick whose every voxel is `value` (not stored).
fn constant_brick<T: Voxel>(node: usize, value: T) -> BrickResult<T> {
    let v = value.to_f64();
    BrickResult {
        node,
        node_rec: Node {
            range_min: f64::INFINITY,
            range_max: f64::NEG_INFINITY,
            brick_min: v,
            brick_max: v,
            offset: NOT_STORED,
            crc: 0,
            flags: 0,
            err_max: 0.0,
            err_rms: 0.0,
        },
        value,
    }
}

/// Make, check and write `bricks` (of `level`, in node order): workers build and check a batch
/// of up to half of `scratch` at once, each worker a run of up to `run` bricks side by side
/// along x (`make` gets the run's bricks with their indexers and a buffer per brick), then their
/// offsets are assigned in node order. So the data file is the same for any thread count, any
/// tiling and any run length. One thread writes a batch while the others make the next one in
/// the other half of `scratch`: writes to one file take its inode lock, so two threads writing
/// at once only spin on it (8 % of a 2-thread conversion's CPU in perf), and writing between
/// batches left the other workers idle (a third of level 0's time at 2048^2 planes).
#[allow(clippy::too_many_arguments)]
fn write_bricks<T: Voxel>(
    ctx: &Ctx<'_>,
    pool: &rayon::ThreadPool,
    level: usize,
    bricks: &[[u64; 3]],
    run: usize,
    scratch: &mut [Vec<T>],
    make: impl Fn(&[([u64; 3], &BrickIndexer)], &mut [Vec<T>]) -> Result<Vec<Option<T>>, VolumeError> + Sync,
    sink: &mut dyn FnMut(BrickResult<T>),
) -> Result<(), VolumeError> {
    let g = ctx.geometry;
    let (mut making, mut writing) = scratch.split_at_mut(scratch.len() / 2);
    assert!(run.max(1) <= making.len(), "a run of bricks needs a buffer per brick");
    // Runs of at most `run` bricks side by side along x, made by one worker; a row is split into
    // runs of about equal length, so no worker waits on a long run beside a short one.
    let runs: Vec<&[[u64; 3]]> = bricks
        .chunk_by(|a, b| (a[1], a[2], a[0] + 1) == (b[1], b[2], b[0]))
        .flat_map(|row| row.chunks(row.len().div_ceil(row.len().div_ceil(run.max(1)))))
        .collect();
    let mut rest = &runs[..];
    // The batch made last: its results, with offsets, and its bricks in `writing`.
    let mut made: Vec<BrickResult<T>> = Vec::new();
    loop {
        // As many runs as half the scratch holds (at least the first: no run is longer).
        let mut n = 0;
        let take = rest
            .iter()
            .take_while(|r| {
                n += r.len();
                n <= making.len()
            })
            .count();
        let (batch, tail) = rest.split_at(take);
        rest = tail;
        let total: usize = batch.iter().map(|r| r.len()).sum();
        let mut parts: Vec<&mut [Vec<T>]> = Vec::with_capacity(batch.len());
        let mut free = &mut making[..total];
        for r in batch {
            let (head, tail) = free.split_at_mut(r.len());
            parts.push(head);
            free = tail;
        }
        let make_batch = || {
            batch
                .par_iter()
                .zip(parts.into_par_iter())
                .map(|(&r, bufs)| {
                    let list: Vec<([u64; 3], &BrickIndexer)> = r
                        .iter()
                        .map(|&bi| (bi, ctx.indexer(g.node_index(level, bi) as usize)))
                        .collect();
                    // `Some`: the brick is known constant, and its buffer was left alone.
                    let known = make(&list, bufs)?;
                    Ok(r.iter()
                        .zip(known)
                        .zip(bufs.iter_mut())
                        .map(|((&bi, k), buf)| {
                            let node = g.node_index(level, bi) as usize;
                            match k {
                                Some(v) => constant_brick(node, v),
                                None => finish_brick(node, buf),
                            }
                        })
                        .collect::<Vec<_>>())
                })
                .collect::<Result<Vec<Vec<_>>, VolumeError>>()
        };
        let written = &writing[..];
        let write_made = || -> Result<(), VolumeError> {
            for (r, buf) in made
                .iter()
                .zip(written)
                .filter(|(r, _)| r.node_rec.offset != NOT_STORED)
            {
                ctx.data
                    .write_all_at(bytemuck::cast_slice(buf), r.node_rec.offset)
                    .map_err(|e| write_error(ctx.data_path, e))?;
            }
            Ok(())
        };
        // The write first: it runs on this worker at once, the batch on the others (and on this
        // one when its write is done).
        let (w, m) = pool.install(|| rayon::join(write_made, make_batch));
        w?;
        std::mem::take(&mut made).into_iter().for_each(&mut *sink);
        if batch.is_empty() {
            return Ok(());
        }
        made = m?.into_iter().flatten().collect();
        for r in made.iter_mut().filter(|r| r.node_rec.offset != NOT_STORED) {
            let len = (ctx.indexer(r.node).voxels() * T::DTYPE.size()) as u64;
            let offset = ctx.next_offset.load(Ordering::Relaxed);
            r.node_rec.offset = offset;
            ctx.next_offset.store(page_round(offset + len), Ordering::Relaxed);
        }
        std::mem::swap(&mut making, &mut writing);
    }
}

/// Start writing `[from, to)` of `file` to the disk now, so the disk works while the converter
/// computes instead of all at the final fsync (which waited 0.4 s of a 1.2 s conversion of
/// 268 MB). Linux only; a hint: its errors are left to that fsync, which reports them.
fn start_writeback(file: &File, from: u64, to: u64) {
    #[cfg(target_os = "linux")]
    if to > from {
        use std::os::fd::AsRawFd;
        // SAFETY: a system call on a descriptor `file` keeps open; no memory is passed.
        unsafe {
            libc::sync_file_range(
                file.as_raw_fd(),
                from as i64,
                (to - from) as i64,
                libc::SYNC_FILE_RANGE_WRITE,
            )
        };
    }
    #[cfg(not(target_os = "linux"))]
    let _ = (file, from, to);
}

fn write_error(path: &Path, e: std::io::Error) -> VolumeError {
    if e.raw_os_error() == Some(libc::ENOSPC) {
        VolumeError::Invalid(format!("{}: disk full while writing the dataset", path.display()))
    } else {
        VolumeError::Io {
            path: path.to_path_buf(),
            source: e,
        }
    }
}

/// What the reader hands the workers for one tile.
enum TileData<T> {
    /// Every voxel of the tile is this value: its bricks are made without any voxel.
    Constant(T),
    /// Some bricks are known constant (`Some`, in the tile's brick order): those are made
    /// without voxels and the others read one by one.
    Bricks(Vec<Option<T>>),
    /// The tile's voxels, row-major over its box.
    Full(TileVoxels<T>),
}

/// A tile's voxels: read into a buffer, or mapped from the source's file (the buffer, unused,
/// then rides along to be reused: two tiles in flight at most either way).
struct TileVoxels<T> {
    buf: Vec<T>,
    map: Option<MappedRange>,
}

impl<T: Voxel> TileVoxels<T> {
    fn get(&self) -> &[T] {
        match &self.map {
            Some(m) => bytemuck::cast_slice(m.bytes()),
            None => &self.buf,
        }
    }
}

/// The bricks of a tile, in node order.
fn tile_bricks(t: &Tile) -> Vec<[u64; 3]> {
    let mut bricks = Vec::new();
    for z in t.b0[2]..t.b1[2] {
        for y in t.b0[1]..t.b1[1] {
            for x in t.b0[0]..t.b1[0] {
                bricks.push([x, y, z]);
            }
        }
    }
    bricks
}

/// The voxel box of one brick: its origin and valid extent.
fn brick_box(g: &Geometry, level: usize, bi: [u64; 3]) -> ([u64; 3], [u64; 3]) {
    (g.brick_origin(bi), g.brick_valid(level, bi))
}

/// Build every brick of `level` in the brick z-layers `layers.0 .. layers.1`, reading its voxels
/// through `reader` tile by tile, on `pool`,
/// into `out` (the level's nodes and constant values, indexed from the level's first node).
/// A tile or brick the reader knows to be constant is made without reading its voxels; the
/// result is the same bytes. Returns the nodes made that way (their direct error is 0).
#[allow(clippy::too_many_arguments)]
fn build_level<T: Voxel>(
    ctx: &Ctx<'_>,
    pool: &rayon::ThreadPool,
    level: usize,
    reader: &dyn BoxReader<T>,
    buffers: &Buffers<T>,
    tb: [u64; 3],
    carry_planes: bool,
    layers: (u64, u64),
    out: (&mut [Node], &mut [T]),
) -> Result<Vec<usize>, VolumeError> {
    let g = ctx.geometry;
    let lg = *g.level(level);
    let c = ctx.brick - 1;
    let vs = T::DTYPE.size() as u64;
    let first = lg.first_node as usize;
    let (out_nodes, out_consts) = out;
    let mut known = Vec::new();
    let mut store = |r: BrickResult<T>| {
        out_nodes[r.node - first] = r.node_rec;
        out_consts[r.node - first] = r.value;
    };
    let mut tiles = Vec::new();
    for z in (layers.0..layers.1).step_by(tb[2] as usize) {
        for y in (0..lg.bricks[1]).step_by(tb[1] as usize) {
            for x in (0..lg.bricks[0]).step_by(tb[0] as usize) {
                let b0 = [x, y, z];
                let end = [lg.bricks[0], lg.bricks[1], layers.1];
                let b1 = [0, 1, 2].map(|a| (b0[a] + tb[a]).min(end[a]));
                tiles.push(Tile { b0, b1 });
            }
        }
    }
    let whole_slabs = tb[0] == lg.bricks[0] && tb[1] == lg.bricks[1];
    let carry = carry_planes && whole_slabs;
    let stop = AtomicBool::new(false);
    let mut written_back = ctx.next_offset.load(Ordering::Relaxed);
    std::thread::scope(|s| -> Result<(), VolumeError> {
        type Full<T> = Result<(Tile, TileData<T>), VolumeError>;
        let (full_tx, full_rx) = mpsc::sync_channel::<Full<T>>(2);
        let (empty_tx, empty_rx) = mpsc::channel::<Vec<T>>();
        // Empty until a tile is read into them (a level of constant tiles needs none).
        for _ in 0..2 {
            let _ = empty_tx.send(Vec::new());
        }
        let tiles_r = &tiles;
        let stop_r = &stop;
        // The reader: fills tile buffers in order, at most two ahead of the workers (two buffers).
        // It returns the channel of empty buffers, for the next level to take them.
        let reader_thread = s.spawn(move || {
            let empty_rx = empty_rx;
            (|| {
                let mut last_plane: Option<(u64, Vec<T>)> = None;
                for t in tiles_r {
                    if stop_r.load(Ordering::Relaxed) {
                        return;
                    }
                    let (lo, size) = tile_box(t, lg.dims, c);
                    // Known constant, whole or in part: nothing to read here.
                    let hint = match reader.constant(lo, size) {
                        Some(v) => Some(TileData::Constant(v)),
                        None => {
                            let per_brick: Vec<Option<T>> = tile_bricks(t)
                                .into_iter()
                                .map(|bi| {
                                    let (o, e) = brick_box(g, level, bi);
                                    reader.constant(o, e)
                                })
                                .collect();
                            // Brick by brick reads each shared border twice: worth it only when
                            // most of the tile need not be read.
                            let known = per_brick.iter().filter(|h| h.is_some()).count();
                            (2 * known >= per_brick.len()).then_some(TileData::Bricks(per_brick))
                        }
                    };
                    if let Some(data) = hint {
                        last_plane = None;
                        if full_tx.send(Ok((*t, data))).is_err() {
                            return;
                        }
                        continue;
                    }
                    let Ok(mut buf) = empty_rx.recv() else { return };
                    // A slab of a file that holds the voxels as they are is mapped, not copied into
                    // `buf` (which still travels with it: two tiles in flight at most).
                    if let Some(m) = reader.map(lo, size) {
                        last_plane = None;
                        ctx.mapped_bytes.fetch_add(m.bytes().len() as u64, Ordering::Relaxed);
                        if full_tx
                            .send(Ok((*t, TileData::Full(TileVoxels { buf, map: Some(m) }))))
                            .is_err()
                        {
                            return;
                        }
                        continue;
                    }
                    let plane = (size[0] * size[1]) as usize;
                    // Not cleared first: the read writes every voxel (clearing was a memset of every
                    // tile, 3 % of a conversion at 2048^2 planes).
                    if buf.capacity() == 0 {
                        buf = buffers.take(plane * size[2] as usize);
                    }
                    buf.resize(plane * size[2] as usize, T::default());
                    let r = (|| {
                        ctx.check_cancel()?;
                        match &last_plane {
                            Some((z, p)) if carry && *z == lo[2] && size[2] > 1 => {
                                // The slab shares its first plane with the previous one: reuse it, so a
                                // sequential source is read strictly forward and nothing is read twice.
                                buf[..plane].copy_from_slice(p);
                                let rest = &mut buf[plane..];
                                pool.install(|| {
                                    reader.read([lo[0], lo[1], lo[2] + 1], [size[0], size[1], size[2] - 1], rest)
                                })?;
                            }
                            _ => pool.install(|| reader.read(lo, size, &mut buf))?,
                        }
                        if carry {
                            let z = lo[2] + size[2] - 1;
                            let src = &buf[buf.len() - plane..];
                            match &mut last_plane {
                                Some((lz, p)) => {
                                    *lz = z;
                                    p.clear();
                                    p.extend_from_slice(src);
                                }
                                None => last_plane = Some((z, src.to_vec())),
                            }
                        }
                        Ok(())
                    })();
                    let failed = r.is_err();
                    if full_tx
                        .send(r.map(|()| (*t, TileData::Full(TileVoxels { buf, map: None }))))
                        .is_err()
                        || failed
                    {
                        return;
                    }
                }
            })();
            empty_rx
        });
        // Two runs of bricks per worker: one batch being made while the one before is written.
        let run = run_length(tb[0], ctx.brick, vs);
        let mut scratch: Vec<Vec<T>> = (0..2 * pool.current_num_threads() * run as usize)
            .map(|_| Vec::new())
            .collect();
        let result = (|| {
            for _ in 0..tiles.len() {
                let msg = full_rx.recv().map_err(|_| VolumeError::Cancelled)?;
                let (t, data) = msg?;
                ctx.check_cancel()?;
                let (lo, size) = tile_box(&t, lg.dims, c);
                let bricks = tile_bricks(&t);
                // Tiles cover consecutive runs of the level's node order (`plan_tile` shrinks
                // y before x and grows z only for whole slabs), so bricks in tile order are in
                // node order.
                debug_assert!(bricks
                    .iter()
                    .enumerate()
                    .all(|(i, &bi)| { g.node_index(level, bi) == g.node_index(level, bricks[0]) + i as u64 }));
                match data {
                    TileData::Constant(v) => {
                        for &bi in &bricks {
                            let node = g.node_index(level, bi) as usize;
                            store(constant_brick(node, v));
                            // Level 0 has no errors to set: no list of its (many) nodes.
                            if level > 0 {
                                known.push(node);
                            }
                        }
                    }
                    TileData::Bricks(hints) => {
                        for (&bi, h) in bricks.iter().zip(&hints) {
                            if h.is_some() && level > 0 {
                                known.push(g.node_index(level, bi) as usize);
                            }
                        }
                        let index_of =
                            |bi: [u64; 3]| (g.node_index(level, bi) - g.node_index(level, bricks[0])) as usize;
                        // One brick per worker: each reads its own voxels.
                        write_bricks(
                            ctx,
                            pool,
                            level,
                            &bricks,
                            1,
                            &mut scratch,
                            |run, outs| {
                                let (bi, ix) = run[0];
                                if let Some(v) = hints[index_of(bi)] {
                                    return Ok(vec![Some(v)]);
                                }
                                // Read only this brick's voxels.
                                let (o, e) = brick_box(g, level, bi);
                                let mut vox = vec![T::default(); (e[0] * e[1] * e[2]) as usize];
                                reader.read(o, e, &mut vox)?;
                                make_bricks((&vox, o, e), &[(o, ix)], outs);
                                Ok(vec![None])
                            },
                            &mut store,
                        )?;
                    }
                    TileData::Full(voxels) => {
                        write_bricks(
                            ctx,
                            pool,
                            level,
                            &bricks,
                            run as usize,
                            &mut scratch,
                            |run, outs| {
                                let at: Vec<([u64; 3], &BrickIndexer)> =
                                    run.iter().map(|&(bi, ix)| (g.brick_origin(bi), ix)).collect();
                                make_bricks((voxels.get(), lo, size), &at, outs);
                                Ok(vec![None; run.len()])
                            },
                            &mut store,
                        )?;
                        let _ = empty_tx.send(voxels.buf);
                    }
                }
                // Progress in voxels this tile owns (the shared border counted once overall).
                let own = [0, 1, 2].map(|a| {
                    let start = t.b0[a] * c;
                    let end = if t.b1[a] == lg.bricks[a] {
                        lg.dims[a]
                    } else {
                        t.b1[a] * c
                    };
                    end - start
                });
                ctx.progress.advance(own[0] * own[1] * own[2] * vs);
                let end = ctx.next_offset.load(Ordering::Relaxed);
                start_writeback(ctx.data, written_back, end);
                written_back = end;
            }
            Ok(())
        })();
        if result.is_err() {
            stop.store(true, Ordering::Relaxed);
        }
        drop(empty_tx);
        drop(full_rx);
        match reader_thread.join() {
            Ok(empty) => empty
                .try_iter()
                .filter(|b| b.capacity() > 0)
                .for_each(|b| buffers.give(b)),
            Err(panic) => std::panic::resume_unwind(panic),
        }
        result
    })?;
    Ok(known)
}

/// Each level-`level` brick's stored error against level 0, from its direct error against the
/// finer level and its children's stored errors: the maxima add (the triangle inequality, so
/// `err_max` bounds the true maximum), the mean squares add (RMS as if the two were
/// uncorrelated, an estimate).
///
/// For a label volume (`labels`) the errors are shares of voxels, so both are capped at 1:
/// `err_rms^2` then estimates the share of the region's level-0 voxels whose id differs at this
/// level (docs/format.md section 6b).
fn set_errors(g: &Geometry, level: usize, nodes: &mut [Node], direct: &[(usize, f32, f32)], labels: bool) {
    let cap = if labels { 1.0 } else { f32::MAX as f64 };
    for &(ni, dmax, drms) in direct {
        let Some((_, pos)) = g.node_position(ni as u64) else {
            continue;
        };
        let (mut cmax, mut c2, mut k) = (0f64, 0f64, 0u32);
        for ch in g.children(level, pos) {
            let cn = &nodes[g.node_index(level - 1, ch) as usize];
            cmax = cmax.max(cn.err_max as f64);
            c2 += (cn.err_rms as f64).powi(2);
            k += 1;
        }
        let n = &mut nodes[ni];
        // Saturated at f32::MAX (only f32 data near +-f32::MAX gets there).
        n.err_max = (dmax as f64 + cmax).min(cap) as f32;
        n.err_rms = ((drms as f64).powi(2) + c2 / k.max(1) as f64).sqrt().min(cap) as f32;
    }
}

/// Fill ranges and SUBTREE_HOMOGENEOUS bottom-up.
fn finish_octree<T: Voxel>(g: &Geometry, tree: &mut Octree<T>) {
    for l in 0..g.level_count() {
        let lg = *g.level(l);
        for i in 0..lg.brick_count() {
            let ni = (lg.first_node + i) as usize;
            let pos = g.node_position(ni as u64).map(|p| p.1).unwrap_or([0; 3]);
            let n = tree.nodes[ni];
            let (mut lo, mut hi) = if n.brick_min.is_nan() {
                (f64::INFINITY, f64::NEG_INFINITY)
            } else {
                (n.brick_min, n.brick_max)
            };
            let mut homogeneous = n.offset == NOT_STORED;
            let bits = tree.consts[ni].bits();
            for ch in g.children(l, pos) {
                let ci = g.node_index(l - 1, ch) as usize;
                let cn = &tree.nodes[ci];
                lo = lo.min(cn.range_min);
                hi = hi.max(cn.range_max);
                homogeneous &= cn.is_homogeneous() && tree.consts[ci].bits() == bits;
            }
            let n = &mut tree.nodes[ni];
            n.range_min = lo;
            n.range_max = hi;
            n.flags = if homogeneous { Node::SUBTREE_HOMOGENEOUS } else { 0 };
        }
    }
}

/// Most octree nodes [`possibly_stored`] asks the source about before giving up.
const MAX_SPACE_PROBES: u64 = 1 << 20;

/// An upper bound on the bricks a conversion stores: the nodes whose region (the brick's level-0
/// box, widened by the filter's reach at its level) the source cannot say is constant, found
/// top-down (a constant region's whole subtree is constant, so it is not searched). `None` when
/// the source is sequential (it is never asked) or the search would pass
/// [`MAX_SPACE_PROBES`] nodes.
fn possibly_stored(source: &dyn VolumeSource, g: &Geometry) -> Option<u64> {
    if source.sequential() {
        return None;
    }
    let d = g.level(0).dims;
    let (mut stack, mut stored, mut probes) = (vec![(g.level_count() - 1, [0u64; 3])], 0u64, 0u64);
    while let Some((l, b)) = stack.pop() {
        probes += 1;
        if probes > MAX_SPACE_PROBES {
            return None;
        }
        let (lo, hi) = g.brick_box(l, b);
        // Each level's filter reads one voxel beyond a brick: 2^l level-0 voxels at level l.
        let reach = 1u64 << l;
        let lo = lo.map(|v| v.saturating_sub(reach));
        let hi = [0, 1, 2].map(|a| (hi[a] + reach).min(d[a] - 1));
        let size = [0, 1, 2].map(|a| hi[a] - lo[a] + 1);
        if source.constant_box(lo, size).is_some() {
            continue;
        }
        stored += 1;
        if l > 0 {
            stack.extend(g.children(l, b).map(|c| (l - 1, c)));
        }
    }
    Some(stored)
}

/// What every conversion settles before writing: the geometry and placement kept in the header,
/// the worker count, and (on the writer, `check_output`) that the output may be written.
struct Prepared {
    dims: [u64; 3],
    geometry: Geometry,
    spacing: [f64; 3],
    origin: [f64; 3],
    affine: [[f64; 4]; 3],
    labels: bool,
    threads: usize,
    replace_old: bool,
    brick_bytes: u64,
    meta_bytes: u64,
}

impl Prepared {
    /// What the ranks of a parallel conversion must agree on (their inputs must be the same
    /// volume), as text.
    fn fingerprint<T: Voxel>(&self, opts: &ConvertOptions) -> String {
        format!(
            "{:?} {} voxels, labels {}, affine {:?}, {}^3 {:?} bricks",
            self.dims,
            T::DTYPE,
            self.labels,
            self.affine,
            opts.brick,
            opts.layout
        )
    }
}

fn prepare<T: Voxel>(
    source: &dyn VolumeSource,
    out_dir: &Path,
    opts: &ConvertOptions,
    check_output: bool,
) -> Result<Prepared, VolumeError> {
    if !BRICK_SIZES.contains(&opts.brick) {
        return Err(voxcast_format::FormatError::BadBrickSize(opts.brick).into());
    }
    let dims = source.dims();
    let geometry = Geometry::new(dims, opts.brick)?;
    let spacing = source.spacing();
    if spacing.iter().any(|s| !s.is_finite() || *s <= 0.0) {
        return Err(voxcast_format::FormatError::BadSpacing(spacing).into());
    }
    let origin = source.origin();
    if origin.iter().any(|o| !o.is_finite()) {
        return Err(VolumeError::Invalid(format!("source origin {origin:?} is not finite")));
    }
    let mut affine = source
        .affine()
        .unwrap_or_else(|| Header::diagonal_affine(spacing, origin));
    let det = voxcast_format::affine_det(&affine);
    if affine.iter().flatten().any(|v| !v.is_finite()) || !(det.is_finite() && det != 0.0) {
        return Err(VolumeError::Invalid(format!(
            "source orientation {affine:?} is not an invertible finite affine"
        )));
    }
    // The header keeps the origin and the affine's translation as one value (the affine's).
    let origin = [affine[0][3], affine[1][3], affine[2][3]];
    for (r, row) in affine.iter_mut().enumerate() {
        row[3] = origin[r];
    }
    let labels = opts.labels || source.labels();
    if labels && T::DTYPE.is_float() {
        return Err(VolumeError::Invalid(format!(
            "a label volume needs integer ids, but the source holds {}",
            T::DTYPE
        )));
    }
    let threads = opts
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
        .max(1);
    let brick_bytes = geometry.brick_voxels() * T::DTYPE.size() as u64;
    let meta_bytes = voxcast_format::meta_bytes_v3(geometry.node_count());
    let mut prepared = Prepared {
        dims,
        geometry,
        spacing,
        origin,
        affine,
        labels,
        threads,
        replace_old: false,
        brick_bytes,
        meta_bytes,
    };
    if !check_output {
        return Ok(prepared);
    }
    let geometry = &prepared.geometry;

    // Output location: refuse to clobber, check space, clean stale temporaries.
    let (parent, _name) = parent_and_name(out_dir)?;
    if !parent.is_dir() {
        return Err(VolumeError::Invalid(format!(
            "output directory's parent {} does not exist",
            parent.display()
        )));
    }
    // First clean up after dead writers here (which may put a dataset back under its name).
    publish::recover(&parent);
    let exists = std::fs::symlink_metadata(out_dir).is_ok();
    let replace_old = if exists {
        let is_dataset = DatasetPaths::new(out_dir).exists();
        if is_empty_dir(out_dir) {
            false
        } else if !is_dataset {
            return Err(VolumeError::Invalid(format!(
                "{} exists and is not a Voxcast dataset; not replacing it",
                out_dir.display()
            )));
        } else if !opts.force {
            return Err(VolumeError::Invalid(format!(
                "{} already exists (use --force to replace it)",
                out_dir.display()
            )));
        } else {
            true
        }
    } else {
        false
    };
    if !writable(&parent) {
        return Err(VolumeError::Invalid(format!(
            "cannot write to {}: {}",
            parent.display(),
            std::io::Error::last_os_error()
        )));
    }
    let worst_of = |bricks: u64| {
        bricks
            .checked_mul(brick_bytes)
            .and_then(|d| d.checked_add(meta_bytes))
            .ok_or(voxcast_format::FormatError::Overflow("output size"))
    };
    if let Some(free) = free_space(&parent).filter(|_| opts.space_check) {
        // Every brick stored, or, when that does not fit, every brick whose region the source
        // cannot say is constant (a sparse generator, a Zarr store with missing chunks).
        let mut worst = worst_of(geometry.node_count())?;
        if worst > free {
            if let Some(n) = possibly_stored(source, geometry) {
                worst = worst_of(n)?;
            }
        }
        if worst > free {
            return Err(VolumeError::Invalid(format!(
                "not enough disk space in {}: the dataset may need up to {worst} bytes (every brick the source does not know to be constant) but only {free} are free (--no-space-check skips this check)",
                parent.display()
            )));
        }
    }
    prepared.replace_old = replace_old;
    Ok(prepared)
}

/// Plan the tile of `level`, build the level's bricks in `layers` (brick z-layers) into `tree`
/// and set their errors, with the buffers the level before left in `buffers`. Returns the
/// level-0 tile.
#[allow(clippy::too_many_arguments)]
fn run_level<T: Voxel>(
    ctx: &Ctx<'_>,
    pool: &rayon::ThreadPool,
    level: usize,
    layers: (u64, u64),
    source: &dyn VolumeSource,
    tree: &mut Octree<T>,
    labels: bool,
    buffers: &Buffers<T>,
) -> Result<[u64; 3], VolumeError> {
    buffers.next_level();
    let geometry = ctx.geometry;
    let whole_slabs = level == 0 && source.sequential();
    let vs = T::DTYPE.size() as u64;
    // Level 1 is level 0, which a plain file holds as it is: mapped again where a slab's finer
    // box fits the budget, else read from the file, instead of read back from the bricks.
    let level0_file = (level == 1)
        .then(|| source.plain_file())
        .flatten()
        .filter(|p| p.offset % vs == 0)
        .and_then(|p| {
            Some(FileLevel0 {
                reader: SourceReader { source },
                pages: MappedFile::open_file(p.file, p.path).ok()?,
                offset: p.offset,
            })
        });
    let lg = geometry.level(level);
    let slab = [lg.bricks[0], lg.bricks[1], 1];
    let from = match level {
        0 => TileFrom::Source,
        _ if level0_file.is_some()
            && tile_cost(TileFrom::FinerMapped, slab, lg.dims, ctx.brick, vs, ctx.threads as u64) <= ctx.budget =>
        {
            TileFrom::FinerMapped
        }
        _ => TileFrom::FinerRead,
    };
    // Reduce the thread count when the budget cannot hold a one-brick tile per thread.
    let mut plan = None;
    let mut t = ctx.threads as u64;
    while plan.is_none() && t >= 1 {
        plan = plan_tile(ctx, level, from, t, whole_slabs);
        if plan.is_none() {
            t /= 2;
        }
    }
    let Some(tb) = plan else {
        let need = tile_cost(
            from,
            if whole_slabs { slab } else { [1, 1, 1] },
            lg.dims,
            ctx.brick,
            vs,
            1,
        );
        return Err(VolumeError::Invalid(format!(
            "memory budget of {} bytes is too small: level {level} needs at least {need}{}",
            ctx.budget,
            if whole_slabs {
                " (this input can only be read in whole slabs)"
            } else {
                ""
            }
        )));
    };
    if layers.0 >= layers.1 {
        // A rank with no layers at this level (more ranks than layers).
        return Ok(tb);
    }
    let run_threads = (t as usize).max(1);
    let local_pool;
    let pool_ref = if run_threads < ctx.threads {
        local_pool = rayon::ThreadPoolBuilder::new()
            .num_threads(run_threads)
            .build()
            .map_err(|e| VolumeError::Invalid(format!("cannot start worker threads: {e}")))?;
        &local_pool
    } else {
        pool
    };
    // This level's nodes are written while the finer ones are read.
    let (first, end) = (lg.first_node as usize, (lg.first_node + lg.brick_count()) as usize);
    let (finer_nodes, rest_nodes) = tree.nodes.split_at_mut(first);
    let (finer_consts, rest_consts) = tree.consts.split_at_mut(first);
    let out = (&mut rest_nodes[..end - first], &mut rest_consts[..end - first]);
    let errors = if level == 0 {
        build_level::<T>(
            ctx,
            pool_ref,
            0,
            &SourceReader { source },
            buffers,
            tb,
            true,
            layers,
            out,
        )?;
        Vec::new()
    } else {
        let reader = CoarseReader {
            fine: LevelReader {
                ctx,
                level: level - 1,
                nodes: finer_nodes,
                consts: finer_consts,
            },
            source: level0_file,
            fine_dims: geometry.level(level - 1).dims,
            coarse: *geometry.level(level),
            errors: Default::default(),
            spare: Default::default(),
            buffers,
            labels,
        };
        let known = build_level::<T>(ctx, pool_ref, level, &reader, buffers, tb, false, layers, out)?;
        if let Some(fine) = reader.spare.lock().unwrap_or_else(|e| e.into_inner()).tile.take() {
            buffers.give(fine);
        }
        let mut errors = reader.errors.into_inner().unwrap_or_else(|e| e.into_inner());
        // A brick known constant from below has direct error 0 (what `read` measures there).
        errors.extend(known.into_iter().map(|ni| (ni, 0.0, 0.0)));
        errors
    };
    set_errors(geometry, level, &mut tree.nodes, &errors, labels);
    Ok(tb)
}

fn convert_typed<T: Voxel>(
    source: &dyn VolumeSource,
    out_dir: &Path,
    opts: &ConvertOptions,
    progress: &dyn Progress,
    group: Option<&dyn Group>,
) -> Result<ConvertReport, VolumeError> {
    let start = Instant::now();
    let (rank, ranks) = group.map_or((0, 1), |g| (g.rank(), g.size()));
    let prepared = prepare::<T>(source, out_dir, opts, rank == 0);
    // The writer (rank 0) makes the staging directory and the data file.
    let made = prepared.and_then(|p| {
        if rank != 0 {
            return Ok((p, None));
        }
        let staging = Staging::create(out_dir)?;
        let data_path = staging.path().join(DATA_FILE);
        let data = OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(&data_path)
            .map_err(VolumeError::io(&data_path))?;
        Ok((p, Some((staging, data))))
    });
    let (prepared, staging, data, tmp_path, part) = match group {
        None => {
            let (p, made) = made?;
            let (staging, data) = made.expect("the single writer is rank 0");
            let tmp = staging.path().to_path_buf();
            (p, Some(staging), data, tmp, None)
        }
        Some(g) => {
            // Step 1: rank 0 says where the staging directory is; every rank says what its input
            // is, and all must be the same volume.
            let msg = made.as_ref().map(|(p, s)| {
                let fp = p.fingerprint::<T>(opts);
                let path = s
                    .as_ref()
                    .map(|(st, _)| st.path().as_os_str().to_string_lossy().into_owned());
                format!("{}\n{fp}", path.unwrap_or_default()).into_bytes()
            });
            let msg = match msg {
                Ok(m) => Ok(m),
                Err(_) => Err(made
                    .as_ref()
                    .err()
                    .map(|e| VolumeError::Invalid(e.to_string()))
                    .expect("an error")),
            };
            let all = collect(g, msg)?;
            let (p, made) = made?;
            let text = |q: usize| String::from_utf8_lossy(&all[q]).into_owned();
            let zero = text(0);
            let (path, fp0) = zero.split_once('\n').unwrap_or(("", ""));
            for q in 1..all.len() {
                let t = text(q);
                let fp = t.split_once('\n').map_or("", |x| x.1);
                if fp != fp0 {
                    return Err(VolumeError::Invalid(format!(
                        "rank {q}'s input is not rank 0's: {fp} against {fp0}"
                    )));
                }
            }
            let tmp = PathBuf::from(path);
            let (staging, data) = match made {
                Some((s, d)) => (Some(s), Ok(d)),
                None => {
                    let p = tmp.join(DATA_FILE);
                    (
                        None,
                        OpenOptions::new()
                            .read(true)
                            .write(true)
                            .open(&p)
                            .map_err(VolumeError::io(&p)),
                    )
                }
            };
            // Each rank writes a level's bricks into its own part file first: their place in the
            // data file is known only once every rank has said how much it wrote.
            let part_path = tmp.join(format!(".part-{rank}"));
            let opened = data.and_then(|d| {
                let part = OpenOptions::new()
                    .read(true)
                    .write(true)
                    .create_new(true)
                    .open(&part_path)
                    .map_err(VolumeError::io(&part_path))?;
                Ok((d, part))
            });
            match opened {
                Ok((d, part)) => (p, staging, d, tmp, Some((part, part_path))),
                Err(e) => {
                    // The others learn it at their next step (level 0's exchange).
                    return collect(g, Err(e)).map(|_| unreachable!("collect returns this rank's error"));
                }
            }
        }
    };
    let Prepared {
        dims,
        geometry,
        spacing,
        origin,
        affine,
        labels,
        threads,
        replace_old,
        brick_bytes,
        meta_bytes,
    } = prepared;
    let data_path = tmp_path.join(DATA_FILE);

    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| VolumeError::Invalid(format!("cannot start {threads} worker threads: {e}")))?;
    let (indexers, shapes) = crate::tree::brick_shapes(opts.layout, &geometry);
    let total: u64 = geometry
        .levels()
        .iter()
        .map(|l| l.dims.iter().product::<u64>() * T::DTYPE.size() as u64)
        .sum();
    progress.set_total(total);
    let node_count = geometry.node_count() as usize;
    let buffers = Buffers::new();
    let mut tree = Octree {
        nodes: vec![
            Node {
                range_min: f64::INFINITY,
                range_max: f64::NEG_INFINITY,
                brick_min: f64::INFINITY,
                brick_max: f64::NEG_INFINITY,
                offset: NOT_STORED,
                crc: 0,
                flags: 0,
                err_max: 0.0,
                err_rms: 0.0,
            };
            node_count
        ],
        consts: vec![T::default(); node_count],
    };

    let mut tile0 = [1, 1, 1];
    let mut mapped_bytes = 0;
    // Where the next level starts in the data file.
    let mut offset = 0u64;
    for level in 0..geometry.level_count() {
        let lg = *geometry.level(level);
        let splits = if ranks > 1 {
            split_layers(&layer_weights(&geometry, level, source, &tree.nodes), ranks)
        } else {
            vec![(0, lg.bricks[2])]
        };
        let layers = splits[rank];
        // A rank reads the finer level through a handle opened after every rank wrote it (so a
        // network file system shows it the others' writes).
        let reopened =
            (part.is_some() && level > 0).then(|| File::open(&data_path).map_err(VolumeError::io(&data_path)));
        let body = (|| -> Result<u64, VolumeError> {
            let read = match &reopened {
                Some(Ok(f)) => f,
                Some(Err(e)) => return Err(VolumeError::Invalid(e.to_string())),
                None => &data,
            };
            let write = match &part {
                Some((f, p)) => {
                    f.set_len(0).map_err(|e| write_error(p, e))?;
                    f
                }
                None => &data,
            };
            let ctx = Ctx {
                geometry: &geometry,
                indexers: &indexers,
                shapes: &shapes,
                brick: opts.brick,
                data: write,
                read,
                data_path: part.as_ref().map_or(&data_path, |(_, p)| p),
                // A rank's part file starts at 0; its place in the data file comes later.
                next_offset: AtomicU64::new(if part.is_some() { 0 } else { offset }),
                brick_bytes,
                progress,
                threads,
                budget: opts.memory_budget,
                mapped_bytes: AtomicU64::new(0),
            };
            let tb = run_level::<T>(&ctx, &pool, level, layers, source, &mut tree, labels, &buffers)?;
            if level == 0 {
                tile0 = tb;
            }
            mapped_bytes += ctx.mapped_bytes.load(Ordering::Relaxed);
            Ok(ctx.next_offset.load(Ordering::Relaxed))
        })();
        let (Some(g), Some((part_file, part_path))) = (group, &part) else {
            offset = body?;
            continue;
        };
        // Step 2 of each level: every rank's bytes written and its nodes, to every rank.
        let range = layer_nodes(&lg, layers);
        let msg = body.map(|written| encode_part(written, &tree.nodes[range.clone()], &tree.consts[range]));
        let all = collect(g, msg)?;
        let mut base = offset;
        let mut mine = (0, 0);
        for (q, m) in all.iter().enumerate() {
            let range = layer_nodes(&lg, splits[q]);
            let written = decode_part(m, &mut tree.nodes[range.clone()], &mut tree.consts[range], base)
                .ok_or_else(|| VolumeError::Invalid(format!("malformed message from rank {q}")))?;
            if q == rank {
                mine = (base, written);
            }
            base = base
                .checked_add(written)
                .ok_or(voxcast_format::FormatError::Overflow("data size"))?;
        }
        // Step 3: this rank's bricks copied to their place, durable, before anyone reads them.
        let copied = copy_part(part_file, part_path, &data, &data_path, mine.0, mine.1);
        collect(g, copied.map(|()| Vec::new()))?;
        offset = base;
    }
    if let (Some(g), Some((part_file, part_path))) = (group, part) {
        drop(part_file);
        let removed = std::fs::remove_file(&part_path).map_err(VolumeError::io(&part_path));
        // The last step: every rank is done; rank 0 writes the metadata and publishes.
        collect(g, removed.map(|()| Vec::new()))?;
    }
    let data_bytes = offset;
    if let Some(staging) = staging {
        finish_octree(&geometry, &mut tree);
        let header = Header {
            version: voxcast_format::VERSION,
            dtype: T::DTYPE,
            layout: opts.layout,
            brick: opts.brick,
            dims,
            spacing,
            origin,
            affine,
            labels,
            channels: 1,
            // Set by `write_metadata`.
            value_min: 0.0,
            value_max: 0.0,
            stored_bricks: 0,
            data_bytes,
            octree_crc: 0,
        };
        write_metadata::<T>(&data, &data_path, &tmp_path, &geometry, &tree, header)?;
        drop(data);
        // Publish: exchange with the old dataset (or rename into place), fsync the parent.
        staging.publish(replace_old)?;
    }

    let levels = geometry
        .levels()
        .iter()
        .map(|lg| {
            let nodes = &tree.nodes[lg.first_node as usize..(lg.first_node + lg.brick_count()) as usize];
            let constant = nodes.iter().filter(|n| n.offset == NOT_STORED).count() as u64;
            LevelReport {
                dims: lg.dims,
                bricks: lg.brick_count(),
                stored: lg.brick_count() - constant,
                constant,
            }
        })
        .collect();
    Ok(ConvertReport {
        out_dir: out_dir.to_path_buf(),
        input_bytes: source.input_bytes(),
        meta_bytes,
        data_bytes,
        levels,
        seconds: start.elapsed().as_secs_f64(),
        threads,
        tile_bricks: tile0,
        mapped_bytes,
        peak_rss: peak_rss(),
        labels,
        affine,
        channels: 1,
    })
}

/// Spreads one channel's progress over all of them: the total is announced once, for every
/// channel, and the bar does not restart per channel.
struct ChannelProgress<'a> {
    inner: &'a dyn Progress,
    channels: u64,
    announced: AtomicBool,
}

impl Progress for ChannelProgress<'_> {
    fn set_total(&self, bytes: u64) {
        if !self.announced.swap(true, Ordering::Relaxed) {
            self.inner.set_total(bytes.saturating_mul(self.channels));
        }
    }
    fn advance(&self, bytes: u64) {
        self.inner.advance(bytes)
    }
    fn cancelled(&self) -> bool {
        self.inner.cancelled()
    }
}

/// Convert one source per channel (the same dims and voxel type: the channels of one input)
/// into a multichannel dataset `out_dir` (docs/format.md section 2b): each channel is converted
/// as by [`convert`], streaming with the same memory bound, one after the other into the staging
/// directory; then the channels' data files are concatenated (each ends on a page, so channel
/// `c + 1`'s bricks follow channel `c`'s under the density rule) and their octrees written
/// channel after channel with the offsets moved, one chunk table over all records. The staging
/// directory holds each channel's part and the merged files at once, so the disk needs the
/// output twice over while it runs. One source converts exactly as [`convert`].
pub fn convert_channels(
    sources: &[&dyn VolumeSource],
    out_dir: &Path,
    opts: &ConvertOptions,
    progress: &dyn Progress,
) -> Result<ConvertReport, VolumeError> {
    let start = Instant::now();
    let Some(first) = sources.first() else {
        return Err(VolumeError::Invalid("no channel to convert".into()));
    };
    if sources.len() == 1 {
        return convert(*first, out_dir, opts, progress);
    }
    if sources.len() > voxcast_format::MAX_CHANNELS as usize {
        return Err(VolumeError::Invalid(format!(
            "{} channels, but a dataset holds at most {}",
            sources.len(),
            voxcast_format::MAX_CHANNELS
        )));
    }
    for (c, s) in sources.iter().enumerate() {
        if s.dims() != first.dims() || s.dtype() != first.dtype() {
            return Err(VolumeError::Invalid(format!(
                "channel {c} is {:?} {} but channel 0 is {:?} {}: channels share dims and voxel type",
                s.dims(),
                s.dtype(),
                first.dims(),
                first.dtype()
            )));
        }
    }
    let (parent, _name) = parent_and_name(out_dir)?;
    if !parent.is_dir() {
        return Err(VolumeError::Invalid(format!(
            "output directory's parent {} does not exist",
            parent.display()
        )));
    }
    publish::recover(&parent);
    let replace_old = if std::fs::symlink_metadata(out_dir).is_ok() && !is_empty_dir(out_dir) {
        if !DatasetPaths::new(out_dir).exists() {
            return Err(VolumeError::Invalid(format!(
                "{} exists and is not a Voxcast dataset; not replacing it",
                out_dir.display()
            )));
        }
        if !opts.force {
            return Err(VolumeError::Invalid(format!(
                "{} already exists (use --force to replace it)",
                out_dir.display()
            )));
        }
        true
    } else {
        false
    };
    let staging = Staging::create(out_dir)?;
    let tmp = staging.path().to_path_buf();
    let part_opts = ConvertOptions {
        force: false,
        ..opts.clone()
    };
    let spread = ChannelProgress {
        inner: progress,
        channels: sources.len() as u64,
        announced: AtomicBool::new(false),
    };
    let mut parts = Vec::with_capacity(sources.len());
    for (c, s) in sources.iter().enumerate() {
        let dir = tmp.join(format!("channel-{c}"));
        parts.push((convert(*s, &dir, &part_opts, &spread)?, dir));
    }
    let merged = merge_channels(&tmp, &parts)?;
    for (_, dir) in &parts {
        std::fs::remove_dir_all(dir).map_err(VolumeError::io(dir))?;
    }
    fsync_dir(&tmp)?;
    staging.publish(replace_old)?;
    let mut report = parts[0].0.clone();
    report.out_dir = out_dir.to_path_buf();
    report.input_bytes = parts.iter().map(|(r, _)| r.input_bytes).sum();
    report.mapped_bytes = parts.iter().map(|(r, _)| r.mapped_bytes).sum();
    report.meta_bytes = merged.0;
    report.data_bytes = merged.1;
    for (r, _) in &parts[1..] {
        for (a, b) in report.levels.iter_mut().zip(&r.levels) {
            a.bricks += b.bricks;
            a.stored += b.stored;
            a.constant += b.constant;
        }
        report.labels |= r.labels;
    }
    report.seconds = start.elapsed().as_secs_f64();
    report.peak_rss = peak_rss();
    report.channels = sources.len() as u32;
    Ok(report)
}

/// Write `dir/data.vxd` and `dir/meta.vxm` of the channels converted into `parts`, in order.
/// Returns the metadata and data lengths.
fn merge_channels(dir: &Path, parts: &[(ConvertReport, PathBuf)]) -> Result<(u64, u64), VolumeError> {
    let mut heads = Vec::with_capacity(parts.len());
    for (_, p) in parts {
        let meta = DatasetPaths::new(p).meta();
        let f = File::open(&meta).map_err(VolumeError::io(&meta))?;
        let mut b = vec![0u8; voxcast_format::HEADER_BYTES];
        f.read_exact_at(&mut b, 0).map_err(VolumeError::io(&meta))?;
        let (h, g) = Header::decode(&b).map_err(VolumeError::format(&meta))?;
        if let Some((h0, _, _)) = heads.first() {
            let h0: &Header = h0;
            if h.labels != h0.labels || h.affine != h0.affine || h.spacing != h0.spacing {
                return Err(VolumeError::Invalid(format!(
                    "{}: channels differ in label flag or orientation",
                    p.display()
                )));
            }
        }
        heads.push((h, g, f));
    }
    // Data: each channel's file after the one before (each a whole number of pages).
    let data_path = dir.join(DATA_FILE);
    let mut data = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&data_path)
        .map_err(VolumeError::io(&data_path))?;
    let mut bases = Vec::with_capacity(parts.len());
    let mut end = 0u64;
    for ((_, p), (h, _, _)) in parts.iter().zip(&heads) {
        let part = DatasetPaths::new(p).data();
        let mut src = File::open(&part).map_err(VolumeError::io(&part))?;
        let copied = std::io::copy(&mut src, &mut data).map_err(|e| write_error(&data_path, e))?;
        if copied != h.data_bytes {
            return Err(VolumeError::Invalid(format!(
                "{}: {copied} bytes but its header says {}",
                part.display(),
                h.data_bytes
            )));
        }
        bases.push(end);
        end += copied;
    }
    data.sync_all().map_err(|e| write_error(&data_path, e))?;
    drop(data);
    // Metadata: the octrees channel after channel, offsets moved by the channel's base.
    let (h0, g0) = (heads[0].0.clone(), heads[0].1.clone());
    let mut meta = MetaWriter::create(dir.join(META_FILE))?;
    let mut nodes = Vec::with_capacity(OCTREE_CHUNK_NODES);
    let mut buf = vec![0u8; OCTREE_CHUNK_NODES * NODE_BYTES];
    let node_count = g0.node_count();
    let (mut vmin, mut vmax, mut stored) = (f64::INFINITY, f64::NEG_INFINITY, 0u64);
    for (c, (h, _, f)) in heads.iter().enumerate() {
        let path = DatasetPaths::new(&parts[c].1).meta();
        vmin = vmin.min(h.value_min);
        vmax = vmax.max(h.value_max);
        stored += h.stored_bricks;
        let mut i = 0u64;
        while i < node_count {
            let n = (node_count - i).min(OCTREE_CHUNK_NODES as u64) as usize;
            let bytes = &mut buf[..n * NODE_BYTES];
            f.read_exact_at(bytes, voxcast_format::HEADER_BYTES as u64 + i * NODE_BYTES as u64)
                .map_err(VolumeError::io(&path))?;
            nodes.clear();
            nodes.extend(bytes.chunks_exact(NODE_BYTES).map(|rec| {
                let mut node = Node::decode(rec);
                if node.offset != NOT_STORED {
                    node.offset += bases[c];
                }
                node
            }));
            meta.push(&nodes)?;
            i += n as u64;
        }
    }
    let header = Header {
        channels: parts.len() as u32,
        value_min: vmin,
        value_max: vmax,
        stored_bricks: stored,
        data_bytes: end,
        ..h0
    };
    let meta_len = meta.finish(header, &g0)?;
    Ok((meta_len, end))
}

/// A `meta.vxm` written front to back (docs/format.md sections 2 and 3a): the node records in
/// record order, piece by piece, then the chunk table, then the header with the table's
/// checksum. Shared by the single-channel writer and the channel merge.
struct MetaWriter {
    file: File,
    path: PathBuf,
    table: voxcast_format::ChunkTableBuilder,
    pos: u64,
    buf: Vec<u8>,
}

impl MetaWriter {
    fn create(path: PathBuf) -> Result<MetaWriter, VolumeError> {
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(VolumeError::io(&path))?;
        Ok(MetaWriter {
            file,
            path,
            table: voxcast_format::ChunkTableBuilder::new(),
            pos: voxcast_format::HEADER_BYTES as u64,
            buf: Vec::new(),
        })
    }

    /// Append the next records.
    fn push(&mut self, nodes: &[Node]) -> Result<(), VolumeError> {
        self.buf.resize(nodes.len() * NODE_BYTES, 0);
        for (n, rec) in nodes.iter().zip(self.buf.chunks_exact_mut(NODE_BYTES)) {
            n.encode(rec);
            self.table.add(n, rec);
        }
        self.file
            .write_all_at(&self.buf, self.pos)
            .map_err(|e| write_error(&self.path, e))?;
        self.pos += self.buf.len() as u64;
        Ok(())
    }

    /// Write the chunk table and `header` (its `octree_crc` set here), durably; the file's length.
    fn finish(self, header: Header, geometry: &Geometry) -> Result<u64, VolumeError> {
        let (table, crc) = self.table.finish(header.data_bytes);
        self.file
            .write_all_at(&table, self.pos)
            .map_err(|e| write_error(&self.path, e))?;
        let header = Header {
            octree_crc: crc,
            ..header
        };
        self.file
            .write_all_at(&header.encode(geometry), 0)
            .map_err(|e| write_error(&self.path, e))?;
        self.file.sync_all().map_err(|e| write_error(&self.path, e))?;
        Ok(self.pos + table.len() as u64)
    }
}

/// Data first, durable; then the metadata (`header` with the value range, stored count and
/// checksum from `tree`); then the staging directory.
fn write_metadata<T: Voxel>(
    data: &File,
    data_path: &Path,
    tmp_path: &Path,
    geometry: &Geometry,
    tree: &Octree<T>,
    header: Header,
) -> Result<(), VolumeError> {
    let data_bytes = header.data_bytes;
    // The last brick's page is completed with zeros: the file is exactly `data_bytes` long.
    data.set_len(data_bytes).map_err(|e| write_error(data_path, e))?;
    data.sync_all().map_err(|e| write_error(data_path, e))?;
    let l0 = geometry.level(0);
    let (mut vmin, mut vmax) = (f64::INFINITY, f64::NEG_INFINITY);
    for n in &tree.nodes[..l0.brick_count() as usize] {
        vmin = vmin.min(n.range_min);
        vmax = vmax.max(n.range_max);
    }
    let stored = tree.nodes.iter().filter(|n| n.offset != NOT_STORED).count() as u64;
    let header = Header {
        value_min: vmin,
        value_max: vmax,
        stored_bricks: stored,
        ..header
    };
    let mut meta = MetaWriter::create(tmp_path.join(META_FILE))?;
    // The octree in pieces (its bytes would double the octree's memory).
    for nodes in tree.nodes.chunks(OCTREE_CHUNK_NODES) {
        meta.push(nodes)?;
    }
    meta.finish(header, geometry)?;
    fsync_dir(tmp_path)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The blocked constant test against the per-voxel one: one differing voxel anywhere, in
    /// lengths around the 64-voxel block, and bits, not values (-0.0 is not 0.0, NaN is NaN).
    #[test]
    fn all_bits_equal_finds_any_differing_voxel() {
        for n in [1usize, 2, 63, 64, 65, 127, 128, 129, 4096] {
            let v = vec![7u16; n];
            assert!(all_bits_equal(&v, 7u16.bits()));
            for at in 0..n {
                let mut w = v.clone();
                w[at] = 8;
                assert!(!all_bits_equal(&w, 7u16.bits()), "n {n}, voxel {at}");
            }
        }
        let f = [0.0f32; 100];
        assert!(all_bits_equal(&f, 0.0f32.bits()));
        let mut g = f;
        g[99] = -0.0;
        assert!(!all_bits_equal(&g, 0.0f32.bits()));
        assert!(all_bits_equal(&[f32::NAN; 70], f32::NAN.bits()));
    }

    /// The space check's bound: every brick a sparse conversion stores is among the nodes whose
    /// region the source cannot say is constant, and those are a small part of the octree; a
    /// source that says nothing bounds nothing.
    #[test]
    fn the_space_bound_covers_the_stored_bricks_of_a_sparse_source() {
        let g = crate::generate::Generator::new(crate::generate::Kind::Sparse, [1024; 3], DType::U8, 1).unwrap();
        let geometry = Geometry::new([1024; 3], 16).unwrap();
        let bound = possibly_stored(&g, &geometry).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let opts = ConvertOptions {
            brick: 16,
            ..Default::default()
        };
        let report = convert(&g, &dir.path().join("s"), &opts, &NoProgress).unwrap();
        let stored = report.total_bricks() - report.constant_bricks();
        assert!(stored <= bound, "{stored} stored, bound {bound}");
        assert!(
            bound * 20 < geometry.node_count(),
            "bound {bound} of {} nodes",
            geometry.node_count()
        );
        let dense = crate::MemorySource::from_voxels([40, 40, 40], &vec![1u8; 64000]);
        let small = Geometry::new([40; 3], 16).unwrap();
        assert_eq!(possibly_stored(&dense, &small), Some(small.node_count()));
    }
    use proptest::prelude::*;

    /// The ranks' runs of layers partition the level in order, and each run's work is its share
    /// of the total to within one layer.
    #[test]
    fn layers_split_in_order_by_their_work() {
        let cases: [&[f64]; 5] = [
            &[1.0; 9],
            &[0.001, 0.001, 5.0, 5.0, 0.001, 0.001, 0.001, 5.0, 5.0, 0.001],
            &[1.0, 2.0],
            &[3.0],
            &[0.001; 4],
        ];
        for w in cases {
            for ranks in 1..=5 {
                let s = split_layers(w, ranks);
                assert_eq!(s.len(), ranks);
                assert_eq!(s[0].0, 0);
                assert_eq!(s[ranks - 1].1, w.len() as u64);
                assert!(s.windows(2).all(|p| p[0].1 == p[1].0 && p[0].0 <= p[0].1), "{s:?}");
                let total: f64 = w.iter().sum();
                let heaviest = w.iter().cloned().fold(0.0, f64::max);
                for &(a, b) in &s {
                    let work: f64 = w[a as usize..b as usize].iter().sum();
                    assert!(work <= total / ranks as f64 + heaviest, "{w:?} on {ranks}: {s:?}");
                }
            }
        }
        // Two heavy pairs of layers in a light level: one pair each.
        assert_eq!(
            split_layers(&[0.001, 0.001, 5.0, 5.0, 0.001, 0.001, 0.001, 5.0, 5.0, 0.001], 2),
            vec![(0, 5), (5, 10)]
        );
    }

    /// The filter by its definition: the 27-term triple sum in f64, edges clamped, rounded once.
    fn brute<T: Voxel>(fine: &[T], fd: [u64; 3], origin: [u64; 3], size: [u64; 3]) -> Vec<T> {
        let w = [0.25, 0.5, 0.25];
        let at = |x: i64, y: i64, z: i64| {
            let c = |v: i64, n: u64| v.clamp(0, n as i64 - 1) as u64;
            fine[(c(x, fd[0]) + fd[0] * (c(y, fd[1]) + fd[1] * c(z, fd[2]))) as usize].to_f64()
        };
        let mut out = Vec::new();
        for z in origin[2]..origin[2] + size[2] {
            for y in origin[1]..origin[1] + size[1] {
                for x in origin[0]..origin[0] + size[0] {
                    let (x, y, z) = (2 * x as i64, 2 * y as i64, 2 * z as i64);
                    let mut s = 0.0;
                    for (tz, wz) in w.iter().enumerate() {
                        for (ty, wy) in w.iter().enumerate() {
                            for (tx, wx) in w.iter().enumerate() {
                                s += wx * wy * wz * at(x + tx as i64 - 1, y + ty as i64 - 1, z + tz as i64 - 1);
                            }
                        }
                    }
                    out.push(T::from_f64(s));
                }
            }
        }
        out
    }

    /// `filter_box` on the fine box behind a coarse box against [`brute`]: bit for bit for the
    /// integer types; for f32 within one f32 unit in the last place of the result plus
    /// `8 * f64::EPSILON` times the largest input magnitude.
    fn check<T: Voxel>(fd: [u64; 3], pick: [u64; 6], seed: u64, gen: impl Fn(u64) -> T) {
        let cd = fd.map(|n| n.div_ceil(2));
        let origin = [0, 1, 2].map(|a| pick[a] % cd[a]);
        let size = [0, 1, 2].map(|a| 1 + pick[a + 3] % (cd[a] - origin[a]));
        let mut state = seed | 1;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let all: Vec<T> = (0..fd.iter().product::<u64>()).map(|_| gen(next())).collect();
        let (flo, fsize) = fine_box(origin, size, fd);
        let mut fine = Vec::new();
        for z in flo[2]..flo[2] + fsize[2] {
            for y in flo[1]..flo[1] + fsize[1] {
                let row = ((z * fd[1] + y) * fd[0] + flo[0]) as usize;
                fine.extend_from_slice(&all[row..row + fsize[0] as usize]);
            }
        }
        let t = [0, 1, 2].map(|a| taps(origin[a], size[a], fd[a], flo[a]));
        let want = brute(&all, fd, origin, size);
        for isa in kernels::tests::runnable_isas() {
            let shape = FilterShape {
                taps: [&t[0], &t[1], &t[2]],
                coarse: [size[0] as usize, size[1] as usize],
                fine: [fsize[0] as usize, fsize[1] as usize],
                parallel: true,
                isa,
            };
            let mut got = vec![T::default(); size.iter().product::<u64>() as usize];
            filter_box(&fine, &mut got, &shape);
            compare(&fine, &got, &want, isa, (fd, origin, size));
        }
    }

    fn compare<T: Voxel>(
        fine: &[T],
        got: &[T],
        want: &[T],
        isa: Isa,
        (fd, origin, size): ([u64; 3], [u64; 3], [u64; 3]),
    ) {
        // f32: both sums are f64 with different orders, so they differ by a few f64 roundings of
        // the largest term (which matters when terms cancel), then by one rounding to f32.
        let big = fine.iter().map(|v| v.to_f64().abs()).fold(0.0, f64::max);
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            let ok = if T::DTYPE.is_float() {
                let (g, w) = (g.to_f64(), w.to_f64());
                let ulp = (w.abs() as f32).max(f32::MIN_POSITIVE) as f64 * f32::EPSILON as f64;
                (g - w).abs() <= ulp + big * 8.0 * f64::EPSILON
            } else {
                g == w
            };
            assert!(
                ok,
                "{:?} on {isa:?}, voxel {i}: got {g:?}, want {w:?} (fine {fd:?}, box {origin:?}+{size:?})",
                T::DTYPE
            );
        }
    }

    #[test]
    fn kept_buffers_go_to_the_next_level_cut_to_size_and_the_rest_is_freed() {
        let b = Buffers::<u16>::new();
        for (value, len) in [(1, 100), (2, 50), (3, 10)] {
            b.give(vec![value; len]);
        }
        // Nothing is left for the level that gave them back, only for the next.
        assert_eq!(b.take(5), vec![0; 5]);
        b.next_level();
        // The smallest that holds 40, cut to 40; the largest, grown, for more than any holds.
        let fit = b.take(40);
        assert_eq!((fit.len(), fit.capacity(), fit[0]), (40, 40, 2));
        let grown = b.take(200);
        assert_eq!((grown.len(), grown[0], grown[150]), (200, 1, 0));
        b.give(grown);
        // The 10-voxel buffer was not taken in this level: freed when it ends.
        b.next_level();
        assert_eq!(b.take(8)[0], 1);
        assert_eq!(b.take(8), vec![0; 8]);
    }

    /// The integer stored-error loop (a row of bricks at a time, on every instruction set this
    /// CPU runs) against the f64 loop brick by brick: the same max, sum of squares and count.
    fn check_errors<P: Voxel + SmallInt>(fd: [u64; 3], c: u64, seed: u64, gen: impl Fn(u64) -> P) {
        let mut state = seed | 1;
        let fine: Vec<P> = (0..fd.iter().product::<u64>())
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                gen(state)
            })
            .collect();
        let cd = fd.map(|n| n.div_ceil(2));
        let (flo, fsize) = fine_box([0; 3], cd, fd);
        assert_eq!((flo, fsize), ([0; 3], fd));
        let coarse = brute(&fine, fd, [0; 3], cd);
        let bricks = |a: usize| {
            (0u64..)
                .take_while(|&i| i * c < cd[a] - 1 || (cd[a] == 1 && i == 0))
                .count() as u64
        };
        for isa in kernels::tests::runnable_isas() {
            for bz in 0..bricks(2) {
                for by in 0..bricks(1) {
                    let frames: Vec<ErrorFrame> = (0..bricks(0))
                        .map(|bx| error_frame([bx, by, bz], c, cd, fd, (flo, fsize), ([0; 3], cd)))
                        .collect();
                    // The finer planes in two parts (as workers share a row), added up.
                    let (z0, z1) = (2 * frames[0].clo[2], frames[0].fhi[2]);
                    let cut = z0 + (seed >> 40) % (z1 - z0 + 1);
                    let mut got = kernels::int_errors::<P>(isa, &fine, &coarse, &frames, (z0, cut));
                    if cut < z1 {
                        let rest = kernels::int_errors::<P>(isa, &fine, &coarse, &frames, (cut + 1, z1));
                        got.iter_mut().zip(rest).for_each(|(g, r)| *g = g.add(r));
                    }
                    for (bx, (g, f)) in got.iter().zip(&frames).enumerate() {
                        let want = f64_errors(&fine, &coarse, f);
                        assert_eq!(
                            g.exact(),
                            Some(want),
                            "{:?} on {isa:?}: brick {bx},{by},{bz} of fine {fd:?}, c {c}",
                            P::DTYPE
                        );
                    }
                }
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]
        #[test]
        fn integer_errors_match_the_f64_loop(
            fd in prop::array::uniform3(1u64..40), c in prop::sample::select(vec![1u64, 3, 7, 15]),
            seed in any::<u64>(), narrow in any::<bool>(),
        ) {
            let m = |r: u64| if narrow { r % 8 } else { r };
            check_errors::<u8>(fd, c, seed, |r| m(r) as u8);
            check_errors::<i8>(fd, c, seed, |r| m(r) as i8);
            check_errors::<u16>(fd, c, seed, |r| m(r) as u16);
            check_errors::<i16>(fd, c, seed, |r| m(r) as i16);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]
        #[test]
        fn filter_matches_the_triple_sum(
            half in prop::array::uniform3(0u64..9), odd in prop::array::uniform3(any::<bool>()),
            pick in prop::array::uniform6(any::<u64>()), seed in any::<u64>(), narrow in any::<bool>(),
        ) {
            // Odd and even sizes 1..=18, values over the full range or a narrow one (ties).
            let fd = [0, 1, 2].map(|a| (2 * half[a] + odd[a] as u64).max(1));
            let m = |r: u64| if narrow { r % 8 } else { r };
            check::<u8>(fd, pick, seed, |r| m(r) as u8);
            check::<i8>(fd, pick, seed, |r| m(r) as i8);
            check::<u16>(fd, pick, seed, |r| m(r) as u16);
            check::<i16>(fd, pick, seed, |r| m(r) as i16);
            check::<u32>(fd, pick, seed, |r| m(r) as u32);
            check::<f32>(fd, pick, seed, |r| {
                let f = f32::from_bits((r >> 32) as u32);
                if narrow { (r % 8) as f32 * 0.3 } else if f.is_finite() { f.clamp(-1e30, 1e30) } else { 1.5 }
            });
        }
    }
}
