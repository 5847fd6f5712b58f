//! The tree volume: a converted dataset, memory-mapped, octree included.
//!
//! Opening reads the header and the octree's chunk table (16 bytes per 4096 nodes) and maps the
//! metadata file: the octree is read in place, and each chunk of 4096 records is checked
//! (checksum and every record) the first time a node of it is used. So opening costs the table,
//! not the octree, a frame pages in and checks only the nodes it visits, and memory does not grow
//! with the node count. In [`Access::Read`] mode (no maps), and for a version-2 dataset (which
//! has no chunk table), every record is checked while opening, through a small buffer.

use crate::brick_source::{BrickSource, RangeCounts, SourceStore};
use crate::live_nodes::LiveNodes;
use crate::mapped::{CheckedMap, FirstError, LazyRegion, ReadStore};
use crate::{DatasetPaths, MappedFile, VolumeError};
use rayon::prelude::*;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::Path;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;
use voxcast_format::{
    checksum, BrickIndexer, Geometry, Header, Layout, Node, OctreeCheck, OctreeChunk, Voxel, CHUNK_NODES, HEADER_BYTES,
    NODE_BYTES, NOT_STORED,
};

/// Octree records validated (or verified) per read of the metadata file: 3.5 MiB, a whole
/// number of chunks.
const RECORDS_PER_READ: usize = 1 << 16;
const _: () = assert!(RECORDS_PER_READ.is_multiple_of(CHUNK_NODES as usize));

/// What a node of a chunk that failed its check reads as: empty (no value, so every transfer
/// function skips it), not stored, with nothing below it. The frame then reports the error.
const FAILED_NODE: Node = Node {
    range_min: f64::INFINITY,
    range_max: f64::NEG_INFINITY,
    brick_min: 0.0,
    brick_max: 0.0,
    offset: NOT_STORED,
    crc: 0,
    flags: Node::SUBTREE_HOMOGENEOUS,
    err_max: 0.0,
    err_rms: 0.0,
};

/// A chunk's state: not checked yet, checked and good, or failed.
const UNCHECKED: u8 = 0;
const GOOD: u8 = 1;
const FAILED: u8 = 2;

/// Where the octree's nodes are.
enum Nodes {
    /// The metadata file, mapped; the records after the header are the nodes, each chunk
    /// checked on first use.
    Mapped {
        map: MappedFile,
        /// Per chunk of the octree: unchecked, good or failed.
        state: Vec<AtomicU8>,
        error: FirstError,
    },
    /// Decoded into memory and checked (plain-read mode, or a big-endian machine).
    Owned(Vec<Node>),
    /// Synthesized for a volume read in place, its ranges measured as the source learns them.
    Live(LiveNodes),
}

/// Stream the octree records `records` of `file` (after the header; the range starts on a chunk
/// boundary) in pieces of [`RECORDS_PER_READ`], in order: `each(first_index, records)`, until
/// it returns `false`.
fn for_each_records(
    file: &File,
    path: &Path,
    records: std::ops::Range<u64>,
    mut each: impl FnMut(u64, &[u8]) -> Result<bool, VolumeError>,
) -> Result<(), VolumeError> {
    let mut buf = vec![0u8; RECORDS_PER_READ * NODE_BYTES];
    let (mut first, count) = (records.start, records.end);
    while first < count {
        let n = (count - first).min(RECORDS_PER_READ as u64) as usize;
        let bytes = &mut buf[..n * NODE_BYTES];
        file.read_exact_at(bytes, HEADER_BYTES as u64 + first * NODE_BYTES as u64)
            .map_err(VolumeError::io(path))?;
        if !each(first, bytes)? {
            break;
        }
        first += n as u64;
    }
    Ok(())
}

/// Check the whole chunks of records `bytes` (which start at node `first`, a chunk boundary)
/// against the chunk table.
fn check_chunks(
    header: &Header,
    geometry: &Geometry,
    table: &[OctreeChunk],
    first: u64,
    bytes: &[u8],
) -> Result<(), voxcast_format::FormatError> {
    let k0 = (first / CHUNK_NODES) as usize;
    for (k, piece) in bytes.chunks(CHUNK_NODES as usize * NODE_BYTES).enumerate() {
        header.check_chunk(geometry, table, k0 + k, piece)?;
    }
    Ok(())
}

/// The part of `bytes` (records from `first` on) that is channel records `base .. base + count`,
/// and the channel-local index of its first record.
fn in_channel(first: u64, bytes: &[u8], base: u64, count: u64) -> (u64, &[u8]) {
    let n = (bytes.len() / NODE_BYTES) as u64;
    let (a, b) = (first.max(base), (first + n).min(base + count));
    if a >= b {
        return (0, &[]);
    }
    let r = (a - first) as usize * NODE_BYTES..(b - first) as usize * NODE_BYTES;
    (a - base, &bytes[r])
}

/// One brick's voxels, as the samplers see them.
#[derive(Debug, Clone, Copy)]
pub enum Brick<'a, T> {
    /// The brick's stored voxels (B^3 in the dataset's layout for a full brick, only the valid
    /// ones for an edge brick) and the indexer of its shape, which addresses them.
    Stored(&'a [T], &'a BrickIndexer),
    /// Not stored: every voxel has this value.
    Constant(f32),
}

/// How a dataset's bricks are read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Access {
    /// Memory-map the data file (the default): the page cache is the brick cache. Each brick's
    /// checksum is checked the first time this process hands it out.
    #[default]
    Mmap,
    /// Plain reads into private memory, each brick checksummed when first read: for network
    /// filesystems and untrusted files (no SIGBUS if the file changes). Memory grows with the
    /// bricks touched.
    Read,
}

enum Store {
    Mapped(CheckedMap),
    Read(ReadStore),
    /// Read in place from a foreign store ([`TreeVolume::from_source`]).
    Source(SourceStore),
}

/// An opened dataset, one channel of it (docs/format.md section 2b): node `i` is the channel's
/// record `channel * node_count + i`. Cheap to share between threads (`&TreeVolume` is `Sync`).
pub struct TreeVolume {
    header: Header,
    geometry: Geometry,
    /// The channel read, and its first record.
    channel: u32,
    base: usize,
    nodes: Nodes,
    /// The octree's chunk table (empty for version 2).
    chunk_table: Vec<OctreeChunk>,
    data: Store,
    /// The indexers of every brick shape (index 0 the full brick), at most 8 per level.
    indexers: Vec<BrickIndexer>,
    /// Per node, its shape: an index into `indexers`.
    shapes: Vec<u16>,
    paths: DatasetPaths,
}

/// The indexers of every brick shape of a dataset and each node's shape. A level has at most 8
/// shapes: full or the level's last extent, per axis.
pub(crate) fn brick_shapes(layout: Layout, geometry: &Geometry) -> (Vec<BrickIndexer>, Vec<u16>) {
    let edge = geometry.brick() as u32;
    let mut indexers = vec![BrickIndexer::new(edge, layout)];
    let mut shapes = Vec::with_capacity(geometry.node_count() as usize);
    for (l, lg) in geometry.levels().iter().enumerate() {
        let mut of_mask = [0u16; 8];
        for (mask, slot) in of_mask.iter_mut().enumerate() {
            let b = [0, 1, 2].map(|a| if mask >> a & 1 != 0 { lg.bricks[a] - 1 } else { 0 });
            let extent = geometry.brick_valid(l, b).map(|e| e as u32);
            let extent = [0, 1, 2].map(|a| if mask >> a & 1 != 0 { extent[a] } else { edge });
            *slot = match indexers.iter().position(|ix| ix.extent() == extent) {
                Some(i) => i as u16,
                None => {
                    indexers.push(BrickIndexer::with_extent(edge, layout, extent));
                    (indexers.len() - 1) as u16
                }
            };
        }
        for bz in 0..lg.bricks[2] {
            for by in 0..lg.bricks[1] {
                for bx in 0..lg.bricks[0] {
                    let last = |a: usize, i: u64| ((i + 1 == lg.bricks[a]) as usize) << a;
                    shapes.push(of_mask[last(0, bx) | last(1, by) | last(2, bz)]);
                }
            }
        }
    }
    (indexers, shapes)
}

impl TreeVolume {
    /// Open and validate a dataset directory: header and octree checksums, every field, every
    /// brick address, and the data file's length. Brick checksums are checked by [`verify`](Self::verify).
    pub fn open(dir: impl AsRef<Path>) -> Result<TreeVolume, VolumeError> {
        Self::open_with(dir, Access::Mmap)
    }

    /// [`open`](Self::open) with a choice of how bricks are read. A multichannel dataset opens as
    /// its channel 0 ([`channel_count`](Self::channel_count) says how many it holds; see
    /// [`open_channels`](Self::open_channels)).
    pub fn open_with(dir: impl AsRef<Path>, access: Access) -> Result<TreeVolume, VolumeError> {
        Self::open_channel(dir, access, 0)
    }

    /// Every channel of a dataset, in order (one for a single-channel dataset).
    pub fn open_channels(dir: impl AsRef<Path>, access: Access) -> Result<Vec<TreeVolume>, VolumeError> {
        let first = Self::open_channel(dir.as_ref(), access, 0)?;
        let count = first.channel_count();
        let mut all = vec![first];
        for c in 1..count {
            all.push(Self::open_channel(dir.as_ref(), access, c)?);
        }
        Ok(all)
    }

    /// Channel `channel` of a dataset (docs/format.md section 2b). Each channel opened maps the
    /// files again (address space only) and checks its own chunks of the octree.
    pub fn open_channel(dir: impl AsRef<Path>, access: Access, channel: u32) -> Result<TreeVolume, VolumeError> {
        let paths = DatasetPaths::new(dir);
        let meta_path = paths.meta();
        let meta = File::open(&meta_path).map_err(VolumeError::io(&meta_path))?;
        let meta_len = meta.metadata().map_err(VolumeError::io(&meta_path))?.len();
        let mut head = vec![0u8; (meta_len as usize).min(HEADER_BYTES)];
        meta.read_exact_at(&mut head, 0).map_err(VolumeError::io(&meta_path))?;
        let (header, geometry) = Header::decode(&head).map_err(VolumeError::format(&meta_path))?;
        if channel >= header.channels {
            return Err(VolumeError::Invalid(format!(
                "{}: channel {channel} does not exist: the dataset has {} (0 to {})",
                meta_path.display(),
                header.channels,
                header.channels - 1
            )));
        }
        let expected = header.meta_bytes(&geometry);
        if meta_len != expected {
            return Err(VolumeError::Invalid(format!(
                "{}: metadata file is {meta_len} bytes but its header requires {expected}",
                meta_path.display()
            )));
        }
        let node_count = geometry.node_count();
        let record_count = header.record_count(&geometry);
        let base = channel as u64 * node_count;
        // This channel's records, widened to whole chunks (the unit of the checks).
        let span = base / CHUNK_NODES * CHUNK_NODES
            ..((base + node_count).div_ceil(CHUNK_NODES) * CHUNK_NODES).min(record_count);
        let records_end = HEADER_BYTES as u64 + record_count * NODE_BYTES as u64;
        // Version 3: the chunk table, checked now; the chunks are checked as they are used.
        let table = {
            let mut t = vec![0u8; (expected - records_end) as usize];
            meta.read_exact_at(&mut t, records_end)
                .map_err(VolumeError::io(&meta_path))?;
            if header.version >= 3 {
                header
                    .decode_chunk_table(&geometry, &t)
                    .map_err(VolumeError::format(&meta_path))?
            } else {
                Vec::new()
            }
        };
        let in_place = access == Access::Mmap && cfg!(target_endian = "little");
        let checked_at_open = !in_place || header.version < 3;
        let mut owned = Vec::new();
        if checked_at_open {
            // Every record through a small buffer; kept only where they cannot be read in place.
            let mut v2 = OctreeCheck::new(&header, &geometry);
            // Version 2 has one channel and one checksum over every record.
            let span = if header.version >= 3 {
                span.clone()
            } else {
                0..record_count
            };
            for_each_records(&meta, &meta_path, span, |first, bytes| {
                if header.version >= 3 {
                    check_chunks(&header, &geometry, &table, first, bytes).map_err(VolumeError::format(&meta_path))?;
                } else {
                    v2.feed(bytes);
                }
                if !in_place {
                    let mine = in_channel(first, bytes, base, node_count).1;
                    owned.extend(mine.chunks_exact(NODE_BYTES).map(Node::decode));
                }
                Ok(true)
            })?;
            if header.version < 3 {
                v2.finish().map_err(VolumeError::format(&meta_path))?;
            }
        }
        let nodes = if in_place {
            let map = MappedFile::open_file(&meta, &meta_path)?;
            let records = map.bytes().get(HEADER_BYTES..records_end as usize);
            if map.len() != expected || records.is_none_or(|r| bytemuck::try_cast_slice::<u8, Node>(r).is_err()) {
                return Err(VolumeError::Invalid(format!(
                    "{}: changed while it was opened",
                    meta_path.display()
                )));
            }
            map.advise_random();
            let first = if checked_at_open { GOOD } else { UNCHECKED };
            let chunks = voxcast_format::chunk_count(record_count) as usize;
            Nodes::Mapped {
                map,
                state: (0..chunks).map(|_| AtomicU8::new(first)).collect(),
                error: FirstError::default(),
            }
        } else {
            Nodes::Owned(owned)
        };
        let data_path = paths.data();
        let data = match access {
            Access::Mmap => {
                let data = MappedFile::open(&data_path)?;
                if data.len() < header.data_bytes {
                    return Err(VolumeError::DataTooShort {
                        path: data_path,
                        needed: header.data_bytes,
                        actual: data.len(),
                    });
                }
                data.advise_random();
                Store::Mapped(CheckedMap::new(data, header.brick_bytes())?)
            }
            Access::Read => Store::Read(ReadStore::open(&data_path, header.data_bytes)?),
        };
        let (indexers, shapes) = brick_shapes(header.layout, &geometry);
        Ok(TreeVolume {
            header,
            geometry,
            channel,
            base: base as usize,
            nodes,
            chunk_table: table,
            data,
            indexers,
            shapes,
            paths,
        })
    }

    /// A volume whose bricks are read in place from `source` (an OME-Zarr image, say) the first
    /// time a ray asks for them, into private anonymous memory that grows with the bricks
    /// touched (docs/in-place.md). `header` gives the voxel type, layout, brick size, level-0
    /// dimensions, spacing, affine, labels flag and value range; the rest is derived. `name`
    /// names the store in errors.
    ///
    /// The octree is synthesized: every brick is stored, and a coarse brick's stored error is
    /// the largest (so the error-aware level rule never stays coarse on a guess; the opacity and
    /// footprint rules work as on a dataset). A node's value range is the voxel type's whole
    /// range (never skipped as empty) until the source knows the range of every chunk under its
    /// brick and every brick below it ([`BrickSource::box_range`]); then it is that measured
    /// bound, taken at open (ranges the source had cached) and by
    /// [`refresh_ranges`](Self::refresh_ranges). Levels the source lacks are filtered, brick by brick, from
    /// the next finer level (read through this same volume) with the converter's filter, so they
    /// hold what [`convert`](crate::convert::convert) writes from the same finer level.
    pub fn from_source(header: Header, source: Arc<dyn BrickSource>, name: &Path) -> Result<TreeVolume, VolumeError> {
        let geometry = Geometry::new(header.dims, header.brick).map_err(VolumeError::format(name))?;
        let (indexers, shapes) = brick_shapes(header.layout, &geometry);
        let (lo, hi) = header.dtype.type_range().unwrap_or((-f32::MAX as f64, f32::MAX as f64));
        let size = header.dtype.size() as u64;
        let mut offset = 0u64;
        let mut nodes = Vec::with_capacity(geometry.node_count() as usize);
        for (l, lg) in geometry.levels().iter().enumerate() {
            let err = if l == 0 { 0.0 } else { f32::MAX };
            for i in 0..lg.brick_count() {
                let bytes = indexers[shapes[(lg.first_node + i) as usize] as usize].voxels() as u64 * size;
                nodes.push(Node {
                    range_min: lo,
                    range_max: hi,
                    brick_min: lo,
                    brick_max: hi,
                    offset,
                    crc: 0,
                    flags: 0,
                    err_max: err,
                    err_rms: err,
                });
                offset = offset
                    .checked_add(voxcast_format::page_round(bytes))
                    .ok_or(voxcast_format::FormatError::Overflow("data size"))
                    .map_err(VolumeError::format(name))?;
            }
        }
        let header = Header {
            version: voxcast_format::VERSION,
            channels: 1,
            stored_bricks: geometry.node_count(),
            data_bytes: offset,
            octree_crc: 0,
            ..header
        };
        let region = LazyRegion::new(offset, name)?;
        let vol = TreeVolume {
            header,
            geometry,
            channel: 0,
            base: 0,
            nodes: Nodes::Live(LiveNodes::new(nodes)),
            chunk_table: Vec::new(),
            data: Store::Source(SourceStore::new(region, source, name.to_path_buf())?),
            indexers,
            shapes,
            paths: DatasetPaths::new(name),
        };
        vol.refresh_ranges();
        Ok(vol)
    }

    /// Of a volume read in place: take the value ranges its source has learned since the last
    /// call (chunks decoded by the frames before), so the frames after skip what is now known
    /// to be empty, and save them to the source's range cache. The renderers call it at the
    /// start of each frame; a frame already running keeps the octree it started with or sees
    /// the new one (both are right). Whether the octree changed; `false` for a dataset.
    pub fn refresh_ranges(&self) -> bool {
        let (Store::Source(s), Nodes::Live(live)) = (&self.data, &self.nodes) else {
            return false;
        };
        let changed = live.refresh(&self.geometry, s);
        if changed {
            s.save_ranges();
        }
        changed
    }

    /// Of a volume read in place: the chunk ranges its source knew at open and has learned,
    /// the chunks asked of the store, and the nodes whose measured range the octree holds
    /// (the others keep the voxel type's whole range). `None` for a dataset.
    pub fn range_counts(&self) -> Option<(RangeCounts, usize)> {
        match (&self.data, &self.nodes) {
            (Store::Source(s), Nodes::Live(live)) => Some((s.range_counts(), live.known_count())),
            _ => None,
        }
    }

    /// Whether this volume reads its bricks in place from a foreign store
    /// ([`from_source`](Self::from_source)).
    pub fn is_in_place(&self) -> bool {
        matches!(self.data, Store::Source(_))
    }

    /// Voxel bytes read from the store so far ([`from_source`](Self::from_source); 0 for a
    /// dataset): the levels read from it, not the ones computed.
    pub fn source_read_bytes(&self) -> u64 {
        match &self.data {
            Store::Source(s) => s.read_bytes(),
            _ => 0,
        }
    }

    /// Bricks worth filling at once: more than 1 for a volume read in place from a source that
    /// waits on the network ([`BrickSource::parallel_fills`](crate::BrickSource::parallel_fills)),
    /// 1 otherwise.
    pub fn parallel_fills(&self) -> usize {
        match &self.data {
            Store::Source(s) => s.source().parallel_fills().max(1),
            _ => 1,
        }
    }

    /// The store's requests so far, for a volume read in place from a remote store.
    pub fn request_stats(&self) -> Option<crate::RequestStats> {
        match &self.data {
            Store::Source(s) => s.source().requests(),
            _ => None,
        }
    }

    /// Tell a volume read in place the frame's brick budget (`None`: no cap), which its caches
    /// of decoded data stay within a share of ([`BrickSource::set_budget`](crate::BrickSource::set_budget));
    /// nothing for a dataset.
    pub fn set_budget(&self, bytes: Option<u64>) {
        if let Store::Source(s) = &self.data {
            s.source().set_budget(bytes);
        }
    }

    /// Keep at most `keep` bytes of bricks in memory, for a volume whose bricks are filled into
    /// memory (read in place, or opened with [`Access::Read`]): the bricks not asked for since
    /// the last call go first, then the others, each in the order they were filled; a dropped
    /// brick is filled again when next asked for (read from the store or file again). `&mut`,
    /// so no frame is reading any brick. A mapped dataset (the page cache holds its bricks)
    /// drops nothing. Returns the bytes dropped.
    pub fn evict_filled(&mut self, keep: u64) -> u64 {
        match &mut self.data {
            Store::Mapped(_) => 0,
            Store::Read(r) => r.evict(keep),
            Store::Source(s) => s.region.evict(keep),
        }
    }

    /// A volume read in place: its source's cache of decoded data.
    pub fn cache_stats(&self) -> Option<crate::CacheStats> {
        match &self.data {
            Store::Source(s) => s.source().cache_stats(),
            _ => None,
        }
    }

    /// Fill node `node`'s brick (`dst`, its stored bytes) from the source, or filtered from the
    /// finer level; a problem to record, if any.
    fn fill_from_source(&self, s: &SourceStore, node: usize, dst: &mut [u8]) -> Option<String> {
        let Some((l, b)) = self.geometry.node_position(node as u64) else {
            return Some(format!("{}: node {node} out of range", s.name.display()));
        };
        let done = match self.header.dtype {
            voxcast_format::DType::U8 => self.fill_typed::<u8>(s, l, b, node, dst),
            voxcast_format::DType::I8 => self.fill_typed::<i8>(s, l, b, node, dst),
            voxcast_format::DType::U16 => self.fill_typed::<u16>(s, l, b, node, dst),
            voxcast_format::DType::I16 => self.fill_typed::<i16>(s, l, b, node, dst),
            voxcast_format::DType::U32 => self.fill_typed::<u32>(s, l, b, node, dst),
            voxcast_format::DType::F32 => self.fill_typed::<f32>(s, l, b, node, dst),
        };
        done.err()
    }

    fn fill_typed<T: Voxel>(
        &self,
        s: &SourceStore,
        l: usize,
        b: [u64; 3],
        node: usize,
        dst: &mut [u8],
    ) -> Result<(), String> {
        let (origin, size) = (self.geometry.brick_origin(b), self.geometry.brick_valid(l, b));
        let mut rows = vec![T::default(); size.iter().product::<u64>() as usize];
        let n = *self.node(node);
        if !T::DTYPE.is_float() && n.brick_min == n.brick_max {
            // A measured integer range of one value: every voxel is it (the filter of equal
            // values is that value too), so nothing is read. A float range leaves NaN out.
            rows.fill(T::from_f64(n.brick_min));
        } else if s.has_level(l) {
            s.read_box(l, origin, size, bytemuck::cast_slice_mut(&mut rows))?;
            crate::convert::saturate_infinite(&mut rows);
        } else {
            let fine_dims = self.geometry.level(l - 1).dims;
            let (flo, fsize) = crate::convert::fine_box(origin, size, fine_dims);
            let mut fine = vec![T::default(); fsize.iter().product::<u64>() as usize];
            self.read_box(l - 1, flo, fsize, &mut fine).map_err(|e| e.to_string())?;
            crate::convert::filter_level_box(&fine, fine_dims, origin, size, &mut rows, self.header.labels);
        }
        // Row-major to the brick's layout (an edge brick's shape addresses only its valid voxels).
        let ix = self.brick_indexer(node);
        let out: &mut [T] = bytemuck::cast_slice_mut(dst);
        let (nx, ny) = (size[0] as usize, size[1] as usize);
        for (z, &iz) in ix.z()[..size[2] as usize].iter().enumerate() {
            for (y, &iy) in ix.y()[..ny].iter().enumerate() {
                let row = &rows[(z * ny + y) * nx..][..nx];
                for (v, &ixx) in row.iter().zip(&ix.x()[..nx]) {
                    out[(iz + iy + ixx) as usize] = *v;
                }
            }
        }
        Ok(())
    }

    /// The voxels of the box `[origin, origin + size)` of level `level` into `out` (x fastest,
    /// then y, then z), read through the bricks (shared borders make any brick holding a voxel
    /// hold the same value). `T` must be the voxel type. A brick that fails to read gives zeros
    /// and [`read_error`](Self::read_error) says why.
    pub fn read_box<T: Voxel>(
        &self,
        level: usize,
        origin: [u64; 3],
        size: [u64; 3],
        out: &mut [T],
    ) -> Result<(), VolumeError> {
        if T::DTYPE != self.header.dtype {
            return Err(VolumeError::Invalid(format!(
                "read_box as {} of a {} volume",
                T::DTYPE,
                self.header.dtype
            )));
        }
        let lg = *self
            .geometry
            .levels()
            .get(level)
            .ok_or_else(|| VolumeError::Invalid(format!("level {level} does not exist")))?;
        let n = size.iter().try_fold(1u64, |a, &v| a.checked_mul(v));
        if (0..3).any(|a| size[a] == 0 || origin[a].checked_add(size[a]).is_none_or(|e| e > lg.dims[a]))
            || n != Some(out.len() as u64)
        {
            return Err(VolumeError::Invalid(format!(
                "box {origin:?}+{size:?} does not fit level {level} ({:?}) or a buffer of {}",
                lg.dims,
                out.len()
            )));
        }
        let hi = [0, 1, 2].map(|a| origin[a] + size[a] - 1);
        // Every output voxel is written once, by the brick that owns it.
        let g = &self.geometry;
        let owned = |a: usize, i: u64| g.owned_part(level, a, i, origin[a], hi[a]);
        let range = |a: usize| g.owning_bricks(level, a, origin[a], hi[a]);
        let (sx, sy) = (size[0] as usize, size[1] as usize);
        for bz in range(2) {
            let (z0, z1) = owned(2, bz);
            for by in range(1) {
                let (y0, y1) = owned(1, by);
                for bx in range(0) {
                    let (x0, x1) = owned(0, bx);
                    let ni = self.geometry.node_index(level, [bx, by, bz]) as usize;
                    let bo = self.geometry.brick_origin([bx, by, bz]);
                    let brick = self.brick::<T>(ni);
                    for z in z0..=z1 {
                        for y in y0..=y1 {
                            let at = ((z - origin[2]) as usize * sy + (y - origin[1]) as usize) * sx;
                            let dst = &mut out[at + (x0 - origin[0]) as usize..][..(x1 - x0 + 1) as usize];
                            match brick {
                                Brick::Stored(v, ix) => {
                                    let iyz = ix.z()[(z - bo[2]) as usize] + ix.y()[(y - bo[1]) as usize];
                                    let tx = &ix.x()[(x0 - bo[0]) as usize..][..dst.len()];
                                    for (d, &t) in dst.iter_mut().zip(tx) {
                                        *d = v[(iyz + t) as usize];
                                    }
                                }
                                Brick::Constant(_) => dst.fill(T::from_f64(self.node(ni).brick_min)),
                            }
                        }
                    }
                }
            }
        }
        Ok(())
    }

    pub fn header(&self) -> &Header {
        &self.header
    }
    /// The channel this volume reads (0 for a single-channel dataset).
    pub fn channel(&self) -> u32 {
        self.channel
    }
    /// Channels in the dataset (docs/format.md section 2b).
    pub fn channel_count(&self) -> u32 {
        self.header.channels
    }
    /// This channel's smallest and largest finite level-0 value: the header's range for a
    /// single-channel dataset, the top node's for a channel of several (`(+inf, -inf)` when
    /// there is none).
    pub fn value_range(&self) -> (f64, f64) {
        if self.header.channels == 1 {
            return (self.header.value_min, self.header.value_max);
        }
        let top = self.node(self.node_count() - 1);
        (top.range_min, top.range_max)
    }
    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }
    /// Nodes in the octree (`geometry().node_count()`).
    #[inline]
    pub fn node_count(&self) -> usize {
        self.geometry.node_count() as usize
    }

    /// Node records of every channel.
    fn record_count(&self) -> usize {
        self.header.record_count(&self.geometry) as usize
    }

    /// This channel's records, widened to whole chunks.
    fn span(&self) -> std::ops::Range<u64> {
        let (base, n, c) = (self.base as u64, self.geometry.node_count(), CHUNK_NODES);
        base / c * c..((base + n).div_ceil(c) * c).min(self.record_count() as u64)
    }

    /// Node `i`, level-major (docs/format.md section 3). Read in place from the mapped
    /// metadata; the first use of a node of a chunk checks that chunk's 4096 records (checksum and
    /// every field, docs/format.md section 6b). A node of a chunk that fails its check reads as
    /// empty, and [`read_error`](Self::read_error) says why.
    #[inline]
    pub fn node(&self, i: usize) -> &Node {
        match &self.nodes {
            Nodes::Owned(v) => &v[i],
            Nodes::Live(v) => v.get(i),
            Nodes::Mapped { map, state, .. } => {
                assert!(i < self.node_count(), "node {i} out of range");
                let r = self.base + i;
                let k = r / CHUNK_NODES as usize;
                if state[k].load(Ordering::Acquire) != GOOD && !self.check_chunk(k) {
                    return &FAILED_NODE;
                }
                // `open` checked the map's length (every channel's records) and their alignment.
                let records = &map.bytes()[HEADER_BYTES..HEADER_BYTES + self.record_count() * NODE_BYTES];
                &bytemuck::cast_slice::<u8, Node>(records)[r]
            }
        }
    }

    /// Check chunk `k` of a mapped octree once; whether it is good.
    #[cold]
    fn check_chunk(&self, k: usize) -> bool {
        let Nodes::Mapped { map, state, error } = &self.nodes else {
            return true;
        };
        match state[k].load(Ordering::Acquire) {
            GOOD => return true,
            FAILED => return false,
            _ => {}
        }
        let r = voxcast_format::chunk_nodes(self.record_count() as u64, k as u64);
        let bytes =
            &map.bytes()[HEADER_BYTES + r.start as usize * NODE_BYTES..HEADER_BYTES + r.end as usize * NODE_BYTES];
        // Two threads may check the same chunk at once; both reach the same verdict.
        match self.header.check_chunk(&self.geometry, &self.chunk_table, k, bytes) {
            Ok(()) => {
                state[k].store(GOOD, Ordering::Release);
                true
            }
            Err(e) => {
                error.set(format!("{}: {e}", self.paths.meta().display()));
                state[k].store(FAILED, Ordering::Release);
                false
            }
        }
    }

    /// Chunks of the octree checked so far, and all of them (a scan or a version-2 dataset
    /// checks every chunk; a frame only those of the nodes it visits).
    pub fn checked_chunks(&self) -> (usize, usize) {
        let total = voxcast_format::chunk_count(self.record_count() as u64) as usize;
        match &self.nodes {
            Nodes::Mapped { state, .. } => (
                state.iter().filter(|s| s.load(Ordering::Relaxed) != UNCHECKED).count(),
                total,
            ),
            Nodes::Owned(_) | Nodes::Live(_) => (total, total),
        }
    }

    /// Every node in order, through [`node`](Self::node): touching all of them pages in and
    /// checks the whole octree, so prefer [`for_each_node`](Self::for_each_node) for a scan.
    pub fn iter_nodes(&self) -> impl ExactSizeIterator<Item = &Node> + '_ {
        (0..self.node_count()).map(move |i| self.node(i))
    }
    pub fn paths(&self) -> &DatasetPaths {
        &self.paths
    }
    /// The memory map of the data file (`None` in [`Access::Read`] mode).
    pub fn data_file(&self) -> Option<&MappedFile> {
        match &self.data {
            Store::Mapped(m) => Some(m.map()),
            Store::Read(_) | Store::Source(_) => None,
        }
    }

    /// How bricks are read.
    pub fn access(&self) -> Access {
        match &self.data {
            Store::Mapped(_) => Access::Mmap,
            Store::Read(_) | Store::Source(_) => Access::Read,
        }
    }

    /// The first read or checksum error met since opening (that brick reads as zeros): a frame
    /// rendered after this returns `Some` must not be shown as data.
    pub fn read_error(&self) -> Option<String> {
        if let Nodes::Mapped { error, .. } = &self.nodes {
            if let Some(e) = error.get() {
                return Some(e);
            }
        }
        match &self.data {
            Store::Mapped(m) => m.error(),
            Store::Read(r) => r.error(),
            Store::Source(s) => s.region.error(),
        }
    }

    /// Bytes of the data file in memory: resident pages of the map (mincore), or bricks read.
    pub fn resident_bytes(&self) -> u64 {
        match &self.data {
            Store::Mapped(m) => m.map().resident_bytes(0, m.map().len()),
            Store::Read(r) => r.loaded_bytes(),
            Store::Source(s) => s.region.loaded_bytes(),
        }
    }
    /// Whether node `node`'s brick is in memory now: every page of it resident in the page
    /// cache (mincore), or already read in [`Access::Read`] mode. Bricks that are not stored are
    /// always "resident" (reading them costs nothing).
    pub fn is_resident(&self, node: usize) -> bool {
        let n = self.node(node);
        if n.is_constant() {
            return true;
        }
        let len = self.stored_bytes(node);
        match &self.data {
            Store::Mapped(m) => m.map().resident_bytes(n.offset, len) >= len,
            Store::Read(r) => r.is_loaded(n.offset),
            Store::Source(s) => s.region.is_loaded(n.offset),
        }
    }

    /// The indexer of a full brick (B^3 voxels in the dataset's layout).
    pub fn indexer(&self) -> &BrickIndexer {
        &self.indexers[0]
    }

    /// The indexer of node `node`'s brick shape (the full one, or its edge brick's extent).
    #[inline]
    pub fn brick_indexer(&self, node: usize) -> &BrickIndexer {
        &self.indexers[self.shapes[node] as usize]
    }

    /// The indexers of every brick shape in the dataset (the full brick's first).
    pub fn indexers(&self) -> &[BrickIndexer] {
        &self.indexers
    }

    /// Bytes node `node`'s brick takes in the data file (its valid voxels; 0 when not stored).
    #[inline]
    pub fn stored_bytes(&self, node: usize) -> u64 {
        if self.node(node).is_constant() {
            0
        } else {
            (self.brick_indexer(node).voxels() * self.header.dtype.size()) as u64
        }
    }

    /// Index of the top (coarsest) level.
    pub fn top_level(&self) -> usize {
        self.geometry.level_count() - 1
    }

    /// The node of brick `b` at level `l` (O(1)).
    #[inline]
    pub fn node_at(&self, l: usize, b: [u64; 3]) -> &Node {
        self.node(self.geometry.node_index(l, b) as usize)
    }

    /// The stored bytes of node `node`'s brick, or `None` when it is not stored.
    #[inline]
    pub fn brick_bytes(&self, node: usize) -> Option<&[u8]> {
        let n = self.node(node);
        if n.is_constant() {
            return None;
        }
        let len = self.stored_bytes(node);
        match &self.data {
            Store::Mapped(m) => Some(m.brick(n.offset, len, n.crc)),
            Store::Read(r) => Some(r.brick(n.offset, len, n.crc)),
            Store::Source(s) => Some(s.region.brick(n.offset, len, |dst| self.fill_from_source(s, node, dst))),
        }
    }

    /// Node `node`'s brick typed as `T`. `T` must be the dataset's voxel type.
    #[inline]
    pub fn brick<T: Voxel>(&self, node: usize) -> Brick<'_, T> {
        debug_assert_eq!(T::DTYPE, self.header.dtype);
        match self.brick_bytes(node) {
            // Bricks are page-aligned in a page-aligned mapping, so the cast cannot fail.
            Some(b) => Brick::Stored(bytemuck::cast_slice(b), self.brick_indexer(node)),
            None => Brick::Constant(self.node(node).brick_min as f32),
        }
    }

    /// Ask the kernel to read node `node`'s brick now (whole brick, asynchronously).
    pub fn prefetch(&self, node: usize) {
        let n = self.node(node);
        match &self.data {
            Store::Mapped(m) if !n.is_constant() => m.map().will_need(n.offset, self.stored_bytes(node)),
            _ => {}
        }
    }

    /// Prefetch these nodes' bricks: ask the kernel for them (a dataset, in parallel on the
    /// caller's rayon pool), or, for a volume read in place from a source that waits on the
    /// network ([`BrickSource::parallel_fills`](crate::BrickSource::parallel_fills) > 1), fill
    /// them now with that many threads, so their requests are in flight together.
    pub fn prefetch_nodes(&self, nodes: &[usize]) {
        use rayon::prelude::*;
        let fills = self.parallel_fills().min(nodes.len());
        if fills <= 1 {
            nodes.par_iter().for_each(|&i| self.prefetch(i));
            return;
        }
        let next = std::sync::atomic::AtomicUsize::new(0);
        std::thread::scope(|sc| {
            for _ in 0..fills {
                sc.spawn(|| loop {
                    let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(&i) = nodes.get(k) else { break };
                    // A brick that fails records its problem in the region, as on a ray.
                    let _ = self.brick_bytes(i);
                });
            }
        });
    }

    /// Call `each(index, node)` for every node in order, reading the records from the metadata
    /// file through a small buffer: memory stays bounded whatever the octree's size (walking
    /// [`iter_nodes`](Self::iter_nodes) would page the whole mapped octree in).
    pub fn for_each_node(&self, mut each: impl FnMut(usize, &Node)) -> Result<(), VolumeError> {
        if let Nodes::Live(nodes) = &self.nodes {
            // Synthesized records: in memory, no file.
            nodes.all().iter().enumerate().for_each(|(i, n)| each(i, n));
            return Ok(());
        }
        let meta_path = self.paths.meta();
        let meta = File::open(&meta_path).map_err(VolumeError::io(&meta_path))?;
        let (base, n) = (self.base as u64, self.geometry.node_count());
        for_each_records(&meta, &meta_path, self.span(), |first, bytes| {
            self.check_records(first, bytes)?;
            let (local, mine) = in_channel(first, bytes, base, n);
            for (k, rec) in mine.chunks_exact(NODE_BYTES).enumerate() {
                each(local as usize + k, &Node::decode(rec));
            }
            Ok(true)
        })
    }

    /// Check records read again from the file (a scan's, not the map's) against the chunk table;
    /// a version-2 octree was checked whole at open.
    fn check_records(&self, first: u64, bytes: &[u8]) -> Result<(), VolumeError> {
        if self.header.version < 3 {
            return Ok(());
        }
        check_chunks(&self.header, &self.geometry, &self.chunk_table, first, bytes)
            .map_err(VolumeError::format(&self.paths.meta()))
    }

    /// Check every stored brick's checksum, of every channel, in parallel. Returns the bytes
    /// checked, or the first bad brick (lowest record index: `channel * node_count + node`).
    ///
    /// Memory stays bounded whatever the dataset's size: the octree records are streamed from the
    /// metadata file and each brick is read with `pread` into a per-thread buffer (a mapped
    /// dataset's pages would otherwise all stay resident), so it holds one piece of records plus
    /// a brick per thread.
    pub fn verify(&self, progress: &(dyn Fn(u64) + Sync)) -> Result<u64, VolumeError> {
        if let Store::Source(s) = &self.data {
            return Err(VolumeError::Invalid(format!(
                "{} is a store read in place: it has no Voxcast checksums to verify (convert it first)",
                s.name.display()
            )));
        }
        let (meta_path, data_path) = (self.paths.meta(), self.paths.data());
        let meta = File::open(&meta_path).map_err(VolumeError::io(&meta_path))?;
        let data = File::open(&data_path).map_err(VolumeError::io(&data_path))?;
        let mut bad = None;
        let node_count = self.geometry.node_count();
        for_each_records(&meta, &meta_path, 0..self.record_count() as u64, |first, bytes| {
            self.check_records(first, bytes)?;
            let nodes: Vec<Node> = bytes.chunks_exact(NODE_BYTES).map(Node::decode).collect();
            let found = nodes
                .par_iter()
                .enumerate()
                .filter(|(_, n)| !n.is_constant())
                .map_init(Vec::new, |buf, (k, n)| {
                    let i = first as usize + k;
                    let len = self.brick_indexer(i % node_count as usize).voxels() * self.header.dtype.size();
                    buf.resize(len, 0);
                    data.read_exact_at(buf, n.offset).map_err(VolumeError::io(&data_path))?;
                    let computed = checksum(buf);
                    progress(buf.len() as u64);
                    Ok((computed != n.crc).then_some((i, *n, computed)))
                })
                .collect::<Result<Vec<_>, VolumeError>>()?
                .into_iter()
                .flatten()
                .min_by_key(|(i, _, _)| *i);
            // The lowest bad node is in the first piece that has one.
            bad = found;
            Ok(bad.is_none())
        })?;
        match bad {
            None => Ok(self.header.data_bytes),
            Some((i, n, computed)) => {
                let (level, brick) = self
                    .geometry
                    .node_position(i as u64 % node_count)
                    .unwrap_or((0, [0; 3]));
                Err(VolumeError::BrickChecksum {
                    path: data_path,
                    node: i as u64,
                    level,
                    brick,
                    offset: n.offset,
                    stored: n.crc,
                    computed,
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::convert::{convert, ConvertOptions, NoProgress};
    use crate::MemorySource;

    fn dataset(dir: &Path) -> Vec<u16> {
        let dims = [40u64, 33, 21];
        let voxels: Vec<u16> = (0..dims.iter().product::<u64>())
            .map(|i| (i * 7919 % 65521) as u16)
            .collect();
        let src = MemorySource::from_voxels(dims, &voxels);
        let opts = ConvertOptions {
            brick: 16,
            ..Default::default()
        };
        convert(&src, dir, &opts, &NoProgress).unwrap();
        voxels
    }

    #[test]
    fn plain_reads_sample_like_the_map() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("d.vxc");
        dataset(&dir);
        let mapped = TreeVolume::open(&dir).unwrap();
        let read = TreeVolume::open_with(&dir, Access::Read).unwrap();
        assert_eq!(read.access(), Access::Read);
        assert_eq!(read.resident_bytes(), 0);
        for l in 0..mapped.geometry().level_count() {
            for p in [
                [0.0, 0.0, 0.0],
                [13.3, 7.9, 4.2],
                [39.0, 32.0, 20.0],
                [21.5, 16.25, 10.75],
            ] {
                assert_eq!(mapped.sample::<u16>(l, p), read.sample::<u16>(l, p));
            }
        }
        assert!(read.resident_bytes() > 0);
        assert_eq!(read.read_error(), None);
    }

    #[test]
    fn plain_reads_survive_a_corrupted_and_truncated_file() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("d.vxc");
        dataset(&dir);
        let data = DatasetPaths::new(&dir).data();
        // Flip one byte of the first brick: its first read reports the checksum, samples are zeros.
        let mut bytes = std::fs::read(&data).unwrap();
        bytes[100] ^= 0x40;
        std::fs::write(&data, &bytes).unwrap();
        let vol = TreeVolume::open_with(&dir, Access::Read).unwrap();
        let first = vol.iter_nodes().position(|n| n.offset == 0).unwrap();
        let (l, b) = vol.geometry().node_position(first as u64).unwrap();
        let (lo, _) = vol.geometry().brick_box(l, b);
        let p = lo.map(|v| v as f32 + 1.0);
        assert_eq!(vol.sample::<u16>(l, p), 0.0);
        assert!(vol.read_error().unwrap().contains("checksum"), "{:?}", vol.read_error());
        // Shrink the file while it is open: reads fail cleanly (a map would SIGBUS here).
        let vol = TreeVolume::open_with(&dir, Access::Read).unwrap();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&data)
            .unwrap()
            .set_len(0)
            .unwrap();
        for i in (0..vol.node_count()).filter(|&i| !vol.node(i).is_constant()) {
            assert!(vol.brick_bytes(i).unwrap().iter().all(|&b| b == 0));
        }
        assert!(vol.read_error().is_some());
    }

    /// Issue 22 item 7: a flipped byte in a brick the view reads fails the frame under the
    /// memory map too (it reads as zeros and `read_error` names it), the way plain reads do.
    #[test]
    fn a_flipped_brick_is_caught_on_first_touch_under_mmap_and_plain_reads() {
        for access in [Access::Mmap, Access::Read] {
            let tmp = tempfile::tempdir().unwrap();
            let dir = tmp.path().join("d.vxc");
            dataset(&dir);
            let data = DatasetPaths::new(&dir).data();
            let mut bytes = std::fs::read(&data).unwrap();
            bytes[4097] ^= 0x01;
            std::fs::write(&data, &bytes).unwrap();
            let vol = TreeVolume::open_with(&dir, access).unwrap();
            // A good brick first: no error, real data.
            let n: Vec<Node> = vol.iter_nodes().copied().collect();
            let good = (0..n.len()).find(|&i| !n[i].is_constant() && n[i].offset != 0).unwrap();
            assert!(vol.brick_bytes(good).unwrap().iter().any(|&b| b != 0));
            assert_eq!(vol.read_error(), None, "{access:?}");
            let bad = (0..n.len()).find(|&i| n[i].offset == 0).unwrap();
            assert!(vol.brick_bytes(bad).unwrap().iter().all(|&b| b == 0), "{access:?}");
            let err = vol.read_error().unwrap_or_default();
            assert!(err.contains("checksum"), "{access:?}: {err:?}");
            // `verify` still reports the stored and computed checksums of the real bytes.
            assert!(matches!(
                vol.verify(&|_| {}),
                Err(VolumeError::BrickChecksum { offset: 0, .. })
            ));
        }
    }

    /// Rewrite a dataset's metadata as format version 2 (no chunk table; the checksum over
    /// every record), the way a version-2 build wrote it.
    fn downgrade_to_v2(dir: &Path) {
        let meta = DatasetPaths::new(dir).meta();
        let m = std::fs::read(&meta).unwrap();
        let (h, g) = Header::decode(&m).unwrap();
        let records = &m[HEADER_BYTES..HEADER_BYTES + g.node_count() as usize * NODE_BYTES];
        let mut head = Header {
            octree_crc: checksum(records),
            ..h
        }
        .encode(&g);
        head[8..12].copy_from_slice(&2u32.to_le_bytes());
        let crc = checksum(&head[..252]);
        head[252..].copy_from_slice(&crc.to_le_bytes());
        std::fs::write(&meta, [&head[..], records].concat()).unwrap();
    }

    /// Issue 17 item 1: opening reads the chunk table, not the octree; a node's first use checks
    /// its chunk only. A version-2 dataset (no table) is checked whole at open and reads the same.
    #[test]
    fn opening_checks_no_chunk_and_a_node_checks_its_own() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s.vxc");
        let g = crate::generate::Generator::new(
            crate::generate::Kind::Sparse,
            [600, 600, 600],
            voxcast_format::DType::U8,
            1,
        )
        .unwrap();
        let opts = ConvertOptions {
            brick: 16,
            ..Default::default()
        };
        convert(&g, &dir, &opts, &NoProgress).unwrap();
        let vol = TreeVolume::open(&dir).unwrap();
        let (checked, total) = vol.checked_chunks();
        assert!(total >= 10, "{total} chunks");
        assert_eq!(checked, 0);
        let i = vol.node_count() / 2;
        let n = *vol.node(i);
        assert_eq!(vol.checked_chunks(), (1, total));
        let p = [300.5, 300.5, 300.5];
        let sample = vol.sample::<u8>(0, p);
        assert!(vol.checked_chunks().0 < total);
        assert_eq!(vol.read_error(), None);
        // A scan checks every chunk.
        vol.verify(&|_| {}).unwrap();
        drop(vol);
        downgrade_to_v2(&dir);
        let v2 = TreeVolume::open(&dir).unwrap();
        assert_eq!(v2.header().version, 2);
        assert_eq!(v2.checked_chunks(), (total, total));
        assert_eq!(*v2.node(i), n);
        assert_eq!(v2.sample::<u8>(0, p), sample);
        v2.verify(&|_| {}).unwrap();
        // Its records are still covered by its one checksum.
        let meta = DatasetPaths::new(&dir).meta();
        let mut m = std::fs::read(&meta).unwrap();
        m[HEADER_BYTES + 56 * i + 3] ^= 1;
        std::fs::write(&meta, &m).unwrap();
        let e = TreeVolume::open(&dir).err().expect("a flipped version-2 record");
        assert!(e.to_string().contains("checksum"), "{e}");
    }
}
