//! The tree volume: a converted dataset, memory-mapped, with its octree in memory.

use crate::{DatasetPaths, MappedFile, VolumeError};
use rayon::prelude::*;
use std::path::Path;
use voxcast_format::{checksum, BrickIndexer, Geometry, Header, Node, Voxel, HEADER_BYTES};

/// One brick's voxels, as the samplers see them.
#[derive(Debug, Clone, Copy)]
pub enum Brick<'a, T> {
    /// B^3 voxels in the dataset's layout.
    Stored(&'a [T]),
    /// Not stored: every voxel has this value.
    Constant(f32),
}

/// An opened dataset. Cheap to share between threads (`&TreeVolume` is `Sync`).
pub struct TreeVolume {
    header: Header,
    geometry: Geometry,
    nodes: Vec<Node>,
    data: MappedFile,
    indexer: BrickIndexer,
    paths: DatasetPaths,
}

impl TreeVolume {
    /// Open and validate a dataset directory: header and octree checksums, every field, every
    /// brick address, and the data file's length. Brick checksums are checked by [`verify`](Self::verify).
    pub fn open(dir: impl AsRef<Path>) -> Result<TreeVolume, VolumeError> {
        let paths = DatasetPaths::new(dir);
        let meta_path = paths.meta();
        let meta = std::fs::read(&meta_path).map_err(VolumeError::io(&meta_path))?;
        let (header, geometry) = Header::decode(&meta).map_err(VolumeError::format(&meta_path))?;
        let expected = header.meta_bytes(&geometry);
        if meta.len() as u64 != expected {
            return Err(VolumeError::Invalid(format!(
                "{}: metadata file is {} bytes but its header requires {expected}",
                meta_path.display(),
                meta.len()
            )));
        }
        let nodes = header
            .decode_octree(&geometry, &meta[HEADER_BYTES..])
            .map_err(VolumeError::format(&meta_path))?;
        let data_path = paths.data();
        let data = MappedFile::open(&data_path)?;
        if data.len() < header.data_bytes {
            return Err(VolumeError::DataTooShort {
                path: data_path,
                needed: header.data_bytes,
                actual: data.len(),
            });
        }
        data.advise_random();
        let indexer = BrickIndexer::new(header.brick as u32, header.layout);
        Ok(TreeVolume {
            header,
            geometry,
            nodes,
            data,
            indexer,
            paths,
        })
    }

    pub fn header(&self) -> &Header {
        &self.header
    }
    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }
    pub fn nodes(&self) -> &[Node] {
        &self.nodes
    }
    pub fn paths(&self) -> &DatasetPaths {
        &self.paths
    }
    pub fn data_file(&self) -> &MappedFile {
        &self.data
    }
    pub fn indexer(&self) -> &BrickIndexer {
        &self.indexer
    }
    /// Index of the top (coarsest) level.
    pub fn top_level(&self) -> usize {
        self.geometry.level_count() - 1
    }

    /// The node of brick `b` at level `l` (O(1)).
    #[inline]
    pub fn node(&self, l: usize, b: [u64; 3]) -> &Node {
        &self.nodes[self.geometry.node_index(l, b) as usize]
    }

    /// The stored bytes of a node's brick, or `None` when it is not stored.
    #[inline]
    pub fn brick_bytes(&self, node: &Node) -> Option<&[u8]> {
        if node.is_constant() {
            return None;
        }
        let start = node.offset as usize;
        Some(&self.data.bytes()[start..start + self.header.brick_bytes() as usize])
    }

    /// A node's brick typed as `T`. `T` must be the dataset's voxel type.
    #[inline]
    pub fn brick<T: Voxel>(&self, node: &Node) -> Brick<'_, T> {
        debug_assert_eq!(T::DTYPE, self.header.dtype);
        match self.brick_bytes(node) {
            // Bricks are page-aligned in a page-aligned mapping, so the cast cannot fail.
            Some(b) => Brick::Stored(bytemuck::cast_slice(b)),
            None => Brick::Constant(node.brick_min as f32),
        }
    }

    /// Ask the kernel to read a node's brick now (whole brick, asynchronously).
    pub fn prefetch(&self, node: &Node) {
        if !node.is_constant() {
            self.data.will_need(node.offset, self.header.brick_bytes());
        }
    }

    /// Check every stored brick's checksum, in parallel. Returns the bytes checked, or the first
    /// bad brick (lowest node index).
    pub fn verify(&self, progress: &(dyn Fn(u64) + Sync)) -> Result<u64, VolumeError> {
        let bad = self
            .nodes
            .par_iter()
            .enumerate()
            .filter_map(|(i, n)| {
                let bytes = self.brick_bytes(n)?;
                let computed = checksum(bytes);
                progress(bytes.len() as u64);
                (computed != n.crc).then_some((i, computed))
            })
            .min_by_key(|(i, _)| *i);
        match bad {
            None => Ok(self.header.data_bytes),
            Some((i, computed)) => {
                let n = &self.nodes[i];
                let (level, brick) = self.geometry.node_position(i as u64).unwrap_or((0, [0; 3]));
                Err(VolumeError::BrickChecksum {
                    path: self.paths.data(),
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
