//! The principal type in this crate is a [`TreeVolume`]: a converted dataset (the brick pyramid
//! and its min/max octree), memory-mapped so the OS page cache holds the working set. A
//! [`RawVolume`] maps a plain row-major raw file, the thesis's baseline. Both have trilinear
//! samplers ([`sampler`], and vectorised ones in [`simd`]).
//!
//! The converter ([`convert`](mod@convert)) turns any [`VolumeSource`] into a dataset in one streaming pass
//! with bounded memory; [`generate`] writes deterministic synthetic volumes for tests and benchmarks.

pub mod brick_source;
pub mod convert;
mod dataset;
mod error;
pub mod generate;
pub mod isa;
pub mod lanes;
mod live_nodes;
mod mapped;
pub mod publish;
mod raw;
pub mod sampler;
pub mod simd;
pub mod source;
mod tree;

pub use brick_source::{BrickSource, CacheStats, RangeCounts, RequestStats};
pub use convert::{convert, convert_channels, ConvertOptions, ConvertReport, NoProgress, Progress};
pub use dataset::{DatasetPaths, CURRENT_LINK, DATA_FILE, META_FILE};
pub use error::VolumeError;
pub use mapped::MappedFile;
pub use raw::RawVolume;
pub use source::{Endian, MemorySource, PlainFile, RawSource, VolumeSource};
pub use tree::{Access, Brick, TreeVolume};
pub use voxcast_format as format;
