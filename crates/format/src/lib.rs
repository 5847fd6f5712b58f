//! The principal type in this crate is a [`Header`], which together with the [`Geometry`] it
//! implies describes a Voxcast dataset completely: the pyramid of levels, the bricks of each
//! level, the implicit min/max octree of [`Node`]s and where each brick lives in the data file.
//!
//! This crate does no I/O. It encodes and decodes the metadata file byte for byte as specified in
//! `docs/format.md`, and answers geometric questions in O(1): which brick holds a voxel, where a
//! node's record is, which voxel of a brick sits at a Morton index.
//!
//! ```
//! use voxcast_format::{Geometry, DType};
//! let g = Geometry::new([300, 200, 100], 64).unwrap();
//! assert_eq!(g.level_count(), 4);
//! assert_eq!(g.level(0).bricks, [5, 4, 2]);
//! assert_eq!(g.level(3).bricks, [1, 1, 1]);
//! assert_eq!(DType::U16.size(), 2);
//! ```

mod dtype;
mod error;
mod geometry;
mod header;
mod morton;
mod node;
mod octree;

pub use dtype::{DType, Voxel};
pub use error::FormatError;
pub use geometry::{Geometry, LevelGeometry, BRICK_SIZES, MAX_LEVELS};
pub use header::{
    affine_det, Header, Layout, FLAG_LABELS, HEADER_BYTES, MAGIC, MAX_CHANNELS, OLDEST_READ_VERSION, VERSION,
};
pub use morton::{morton_decode, morton_encode, BrickIndexer};
pub use node::{Node, NODE_BYTES, NOT_STORED};
pub use octree::{
    chunk_count, chunk_nodes, meta_bytes_v3, ChunkTableBuilder, OctreeCheck, OctreeChunk, CHUNK_ENTRY_BYTES,
    CHUNK_NODES,
};

/// Alignment of every brick in the data file, in bytes.
pub const PAGE: u64 = 4096;

/// `bytes` rounded up to a multiple of [`PAGE`]: where the brick after one ending at `bytes`
/// starts in the data file.
#[inline]
pub const fn page_round(bytes: u64) -> u64 {
    bytes.div_ceil(PAGE) * PAGE
}

/// CRC32C (Castagnoli) of `bytes`, the checksum used for every brick and the metadata.
pub fn checksum(bytes: &[u8]) -> u32 {
    crc32c::crc32c(bytes)
}

/// A [`checksum`] computed piece by piece: `checksum_append(checksum(a), b)` is the checksum of
/// `a` followed by `b` (and `checksum_append(0, a) == checksum(a)`).
pub fn checksum_append(crc: u32, bytes: &[u8]) -> u32 {
    crc32c::crc32c_append(crc, bytes)
}
