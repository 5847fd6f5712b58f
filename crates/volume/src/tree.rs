//! The tree volume: a converted dataset, memory-mapped, octree included.
//!
//! Opening streams the metadata file through a small buffer to validate it (checksum and every
//! node), then maps it: the octree is read in place, so a frame pages in only the nodes it
//! visits and memory does not grow with the node count. In [`Access::Read`] mode (no maps) the
//! octree is decoded into memory instead.

use crate::mapped::{CheckedMap, ReadStore};
use crate::{DatasetPaths, MappedFile, VolumeError};
use rayon::prelude::*;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::Path;
use voxcast_format::{
    checksum, BrickIndexer, Geometry, Header, Layout, Node, OctreeCheck, Voxel, HEADER_BYTES, NODE_BYTES,
};

/// Octree records validated (or verified) per read of the metadata file: 3.5 MiB.
const RECORDS_PER_READ: usize = 1 << 16;

/// Where the octree's nodes are.
enum Nodes {
    /// The metadata file, mapped; the records after the header are the nodes.
    Mapped(MappedFile),
    /// Decoded into memory (plain-read mode, or a big-endian machine).
    Owned(Vec<Node>),
}

impl Nodes {
    #[inline]
    fn get(&self) -> &[Node] {
        match self {
            // `open` checked the length, the alignment and every record.
            Nodes::Mapped(m) => bytemuck::cast_slice(&m.bytes()[HEADER_BYTES..]),
            Nodes::Owned(v) => v,
        }
    }
}

/// Stream the octree records of `file` (after the header) in pieces of [`RECORDS_PER_READ`],
/// in order: `each(first_index, records)`, until it returns `false`.
fn for_each_records(
    file: &File,
    path: &Path,
    count: u64,
    mut each: impl FnMut(u64, &[u8]) -> Result<bool, VolumeError>,
) -> Result<(), VolumeError> {
    let mut buf = vec![0u8; RECORDS_PER_READ * NODE_BYTES];
    let mut first = 0u64;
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
}

/// An opened dataset. Cheap to share between threads (`&TreeVolume` is `Sync`).
pub struct TreeVolume {
    header: Header,
    geometry: Geometry,
    nodes: Nodes,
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

    /// [`open`](Self::open) with a choice of how bricks are read.
    pub fn open_with(dir: impl AsRef<Path>, access: Access) -> Result<TreeVolume, VolumeError> {
        let paths = DatasetPaths::new(dir);
        let meta_path = paths.meta();
        let meta = File::open(&meta_path).map_err(VolumeError::io(&meta_path))?;
        let meta_len = meta.metadata().map_err(VolumeError::io(&meta_path))?.len();
        let mut head = vec![0u8; (meta_len as usize).min(HEADER_BYTES)];
        meta.read_exact_at(&mut head, 0).map_err(VolumeError::io(&meta_path))?;
        let (header, geometry) = Header::decode(&head).map_err(VolumeError::format(&meta_path))?;
        if header.channels != 1 {
            // The format holds one octree per channel (docs/format.md section 2b); reading them
            // is not built yet.
            return Err(VolumeError::Invalid(format!(
                "{}: the dataset has {} channels; this build renders single-channel datasets only",
                meta_path.display(),
                header.channels
            )));
        }
        let expected = header.meta_bytes(&geometry);
        if meta_len != expected {
            return Err(VolumeError::Invalid(format!(
                "{}: metadata file is {meta_len} bytes but its header requires {expected}",
                meta_path.display()
            )));
        }
        // Validate every record through a small buffer; keep them only where they cannot be
        // read in place.
        let in_place = access == Access::Mmap && cfg!(target_endian = "little");
        let mut check = OctreeCheck::new(&header, &geometry);
        let mut owned = Vec::new();
        for_each_records(&meta, &meta_path, geometry.node_count(), |_, bytes| {
            check.feed(bytes);
            if !in_place {
                owned.extend(bytes.chunks_exact(NODE_BYTES).map(Node::decode));
            }
            Ok(true)
        })?;
        check.finish().map_err(VolumeError::format(&meta_path))?;
        let nodes = if in_place {
            let map = MappedFile::open_file(&meta, &meta_path)?;
            if map.len() != expected || bytemuck::try_cast_slice::<u8, Node>(&map.bytes()[HEADER_BYTES..]).is_err() {
                return Err(VolumeError::Invalid(format!(
                    "{}: changed while it was opened",
                    meta_path.display()
                )));
            }
            map.advise_random();
            Nodes::Mapped(map)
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
                Store::Mapped(CheckedMap::new(data, header.brick_bytes()))
            }
            Access::Read => Store::Read(ReadStore::open(&data_path, header.data_bytes)?),
        };
        let (indexers, shapes) = brick_shapes(header.layout, &geometry);
        Ok(TreeVolume {
            header,
            geometry,
            nodes,
            data,
            indexers,
            shapes,
            paths,
        })
    }

    pub fn header(&self) -> &Header {
        &self.header
    }
    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }
    /// Every node, level-major (docs/format.md section 3). Read in place from the mapped
    /// metadata: touching a node pages in its 4 KiB, so iterate all of them only when needed.
    #[inline]
    pub fn nodes(&self) -> &[Node] {
        self.nodes.get()
    }
    pub fn paths(&self) -> &DatasetPaths {
        &self.paths
    }
    /// The memory map of the data file (`None` in [`Access::Read`] mode).
    pub fn data_file(&self) -> Option<&MappedFile> {
        match &self.data {
            Store::Mapped(m) => Some(m.map()),
            Store::Read(_) => None,
        }
    }

    /// How bricks are read.
    pub fn access(&self) -> Access {
        match &self.data {
            Store::Mapped(_) => Access::Mmap,
            Store::Read(_) => Access::Read,
        }
    }

    /// The first read or checksum error met since opening (that brick reads as zeros): a frame
    /// rendered after this returns `Some` must not be shown as data.
    pub fn read_error(&self) -> Option<String> {
        match &self.data {
            Store::Mapped(m) => m.error(),
            Store::Read(r) => r.error(),
        }
    }

    /// Bytes of the data file in memory: resident pages of the map (mincore), or bricks read.
    pub fn resident_bytes(&self) -> u64 {
        match &self.data {
            Store::Mapped(m) => m.map().resident_bytes(0, m.map().len()),
            Store::Read(r) => r.loaded_bytes(),
        }
    }
    /// Whether node `node`'s brick is in memory now: every page of it resident in the page
    /// cache (mincore), or already read in [`Access::Read`] mode. Bricks that are not stored are
    /// always "resident" (reading them costs nothing).
    pub fn is_resident(&self, node: usize) -> bool {
        let n = &self.nodes()[node];
        if n.is_constant() {
            return true;
        }
        let len = self.stored_bytes(node);
        match &self.data {
            Store::Mapped(m) => m.map().resident_bytes(n.offset, len) >= len,
            Store::Read(r) => r.is_loaded(n.offset),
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
        if self.nodes()[node].is_constant() {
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
    pub fn node(&self, l: usize, b: [u64; 3]) -> &Node {
        &self.nodes()[self.geometry.node_index(l, b) as usize]
    }

    /// The stored bytes of node `node`'s brick, or `None` when it is not stored.
    #[inline]
    pub fn brick_bytes(&self, node: usize) -> Option<&[u8]> {
        let n = &self.nodes()[node];
        if n.is_constant() {
            return None;
        }
        let len = self.stored_bytes(node);
        match &self.data {
            Store::Mapped(m) => Some(m.brick(n.offset, len, n.crc)),
            Store::Read(r) => Some(r.brick(n.offset, len, n.crc)),
        }
    }

    /// Node `node`'s brick typed as `T`. `T` must be the dataset's voxel type.
    #[inline]
    pub fn brick<T: Voxel>(&self, node: usize) -> Brick<'_, T> {
        debug_assert_eq!(T::DTYPE, self.header.dtype);
        match self.brick_bytes(node) {
            // Bricks are page-aligned in a page-aligned mapping, so the cast cannot fail.
            Some(b) => Brick::Stored(bytemuck::cast_slice(b), self.brick_indexer(node)),
            None => Brick::Constant(self.nodes()[node].brick_min as f32),
        }
    }

    /// Ask the kernel to read node `node`'s brick now (whole brick, asynchronously).
    pub fn prefetch(&self, node: usize) {
        let n = &self.nodes()[node];
        match &self.data {
            Store::Mapped(m) if !n.is_constant() => m.map().will_need(n.offset, self.stored_bytes(node)),
            _ => {}
        }
    }

    /// Call `each(index, node)` for every node in order, reading the records from the metadata
    /// file through a small buffer: memory stays bounded whatever the octree's size (walking
    /// [`nodes`](Self::nodes) would page the whole mapped octree in).
    pub fn for_each_node(&self, mut each: impl FnMut(usize, &Node)) -> Result<(), VolumeError> {
        let meta_path = self.paths.meta();
        let meta = File::open(&meta_path).map_err(VolumeError::io(&meta_path))?;
        for_each_records(&meta, &meta_path, self.geometry.node_count(), |first, bytes| {
            for (k, rec) in bytes.chunks_exact(NODE_BYTES).enumerate() {
                each(first as usize + k, &Node::decode(rec));
            }
            Ok(true)
        })
    }

    /// Check every stored brick's checksum, in parallel. Returns the bytes checked, or the first
    /// bad brick (lowest node index).
    ///
    /// Memory stays bounded whatever the dataset's size: the octree records are streamed from the
    /// metadata file and each brick is read with `pread` into a per-thread buffer (a mapped
    /// dataset's pages would otherwise all stay resident), so it holds one piece of records plus
    /// a brick per thread.
    pub fn verify(&self, progress: &(dyn Fn(u64) + Sync)) -> Result<u64, VolumeError> {
        let (meta_path, data_path) = (self.paths.meta(), self.paths.data());
        let meta = File::open(&meta_path).map_err(VolumeError::io(&meta_path))?;
        let data = File::open(&data_path).map_err(VolumeError::io(&data_path))?;
        let mut bad = None;
        for_each_records(&meta, &meta_path, self.geometry.node_count(), |first, bytes| {
            let nodes: Vec<Node> = bytes.chunks_exact(NODE_BYTES).map(Node::decode).collect();
            let found = nodes
                .par_iter()
                .enumerate()
                .filter(|(_, n)| !n.is_constant())
                .map_init(Vec::new, |buf, (k, n)| {
                    let i = first as usize + k;
                    buf.resize(self.stored_bytes(i) as usize, 0);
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
                let (level, brick) = self.geometry.node_position(i as u64).unwrap_or((0, [0; 3]));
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
        let first = vol.nodes().iter().position(|n| n.offset == 0).unwrap();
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
        for i in (0..vol.nodes().len()).filter(|&i| !vol.nodes()[i].is_constant()) {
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
            let n = vol.nodes();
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
}
