use thiserror::Error;

/// Everything that can be wrong with a header, an octree or a geometry request.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum FormatError {
    #[error("not a Voxcast metadata file (bad magic)")]
    BadMagic,
    #[error(
        "dataset format version {0} is no longer read (this build reads versions 2 and 3, which store each coarse brick's error): convert the source again with `voxcast convert`"
    )]
    OldVersion(u32),
    #[error("unsupported format version {0} (this build reads versions 2 to {1})")]
    UnsupportedVersion(u32, u32),
    #[error("metadata checksum mismatch in {what}: stored {stored:#010x}, computed {computed:#010x}")]
    Checksum {
        what: &'static str,
        stored: u32,
        computed: u32,
    },
    #[error("metadata is truncated: {what} needs {needed} bytes, file has {actual}")]
    Truncated {
        what: &'static str,
        needed: u64,
        actual: u64,
    },
    #[error("invalid dimensions {0:?}: every dimension must be at least 1 and the voxel count must fit in 64 bits")]
    BadDims([u64; 3]),
    #[error("unknown voxel type code {0}")]
    BadDType(u8),
    #[error("unknown voxel type '{0}' (expected u8, i8, u16, i16, u32 or f32)")]
    UnknownDType(String),
    #[error("unknown layout code {0}")]
    BadLayout(u8),
    #[error("unsupported brick size {0} (expected 16, 32, 64, 128 or 256)")]
    BadBrickSize(u64),
    #[error("invalid spacing {0:?}: every component must be finite and positive")]
    BadSpacing([f64; 3]),
    #[error("invalid header field {field}: {why}")]
    BadField { field: &'static str, why: String },
    #[error("node {index} (level {level}, brick {brick:?}): {why}")]
    BadNode {
        index: u64,
        level: u32,
        brick: [u64; 3],
        why: String,
    },
    #[error("size overflow computing {0}")]
    Overflow(&'static str),
}
