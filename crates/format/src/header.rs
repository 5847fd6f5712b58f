use crate::{checksum, DType, FormatError, Geometry, PAGE};
use std::fmt;
use std::str::FromStr;

/// First 8 bytes of every metadata file.
pub const MAGIC: [u8; 8] = *b"VOXCASTM";
/// The format version this build writes (it also reads version 2).
pub const VERSION: u32 = 3;
/// The oldest version this build reads.
pub const OLDEST_READ: u32 = 2;
/// Size of the fixed header at the start of the metadata file.
pub const HEADER_BYTES: usize = 256;

/// Order of the voxels inside a brick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Layout {
    /// 3D Morton (Z-order) curve (the default).
    #[default]
    Morton,
    /// Row-major: x fastest, then y, then z (kept for comparison).
    Linear,
}

impl Layout {
    pub const fn code(self) -> u8 {
        match self {
            Layout::Morton => 0,
            Layout::Linear => 1,
        }
    }
    pub fn from_code(c: u8) -> Result<Layout, FormatError> {
        match c {
            0 => Ok(Layout::Morton),
            1 => Ok(Layout::Linear),
            _ => Err(FormatError::BadLayout(c)),
        }
    }
    pub const fn name(self) -> &'static str {
        match self {
            Layout::Morton => "morton",
            Layout::Linear => "linear",
        }
    }
}

impl fmt::Display for Layout {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Layout {
    type Err = FormatError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "morton" => Ok(Layout::Morton),
            "linear" | "row-major" => Ok(Layout::Linear),
            _ => Err(FormatError::BadField {
                field: "layout",
                why: format!("'{s}' is not morton or linear"),
            }),
        }
    }
}

/// The fixed-size header of the metadata file (see docs/format.md for every byte).
#[derive(Debug, Clone, PartialEq)]
pub struct Header {
    /// The format version the header was read with; [`VERSION`] for one made to be written
    /// ([`encode`](Header::encode) always writes [`VERSION`]).
    pub version: u32,
    pub dtype: DType,
    pub layout: Layout,
    /// Brick edge B in voxels (a power of two in 16..=256).
    pub brick: u64,
    /// Level-0 voxels per axis.
    pub dims: [u64; 3],
    /// Physical size of a voxel per axis (finite, positive).
    pub spacing: [f64; 3],
    /// Physical position of voxel (0,0,0); informational, carried from importers.
    pub origin: [f64; 3],
    /// Smallest and largest finite level-0 value (`min > max` when there is none).
    pub value_min: f64,
    pub value_max: f64,
    /// Bricks present in the data file.
    pub stored_bricks: u64,
    /// Required length of the data file in bytes.
    pub data_bytes: u64,
    /// CRC32C over the octree chunk table (version 2: over the octree records).
    pub octree_crc: u32,
}

fn le_u64(b: &[u8], o: usize) -> u64 {
    u64::from_le_bytes(b[o..o + 8].try_into().unwrap())
}
fn le_f64(b: &[u8], o: usize) -> f64 {
    f64::from_le_bytes(b[o..o + 8].try_into().unwrap())
}
fn le_u32(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes(b[o..o + 4].try_into().unwrap())
}

impl Header {
    pub fn geometry(&self) -> Result<Geometry, FormatError> {
        Geometry::new(self.dims, self.brick)
    }

    /// Bytes of one stored brick: B^3 voxels.
    pub fn brick_bytes(&self) -> u64 {
        self.brick * self.brick * self.brick * self.dtype.size() as u64
    }

    /// Bytes of brick `b` of level `l` in the data file: its valid voxels only
    /// (`brick_valid` per axis multiplied, times the voxel size). At most [`Header::brick_bytes`].
    pub fn stored_bytes(&self, geometry: &Geometry, l: usize, b: [u64; 3]) -> u64 {
        geometry.brick_stored_voxels(l, b) * self.dtype.size() as u64
    }

    /// Bytes of the level-0 volume as a raw file (W*H*D*size).
    pub fn raw_bytes(&self) -> u64 {
        self.dims.iter().product::<u64>() * self.dtype.size() as u64
    }

    /// Encode into the 256-byte header block, checksum included.
    pub fn encode(&self, geometry: &Geometry) -> [u8; HEADER_BYTES] {
        let mut b = [0u8; HEADER_BYTES];
        b[0..8].copy_from_slice(&MAGIC);
        b[8..12].copy_from_slice(&VERSION.to_le_bytes());
        b[12..16].copy_from_slice(&(HEADER_BYTES as u32).to_le_bytes());
        b[16] = self.dtype.code();
        b[17] = self.layout.code();
        b[18] = self.brick.trailing_zeros() as u8;
        b[19] = geometry.level_count() as u8;
        // 20..24: flags, zero.
        for a in 0..3 {
            b[24 + 8 * a..32 + 8 * a].copy_from_slice(&self.dims[a].to_le_bytes());
            b[48 + 8 * a..56 + 8 * a].copy_from_slice(&self.spacing[a].to_le_bytes());
            b[128 + 8 * a..136 + 8 * a].copy_from_slice(&self.origin[a].to_le_bytes());
        }
        b[72..80].copy_from_slice(&self.value_min.to_le_bytes());
        b[80..88].copy_from_slice(&self.value_max.to_le_bytes());
        b[88..96].copy_from_slice(&geometry.node_count().to_le_bytes());
        b[96..104].copy_from_slice(&self.stored_bricks.to_le_bytes());
        b[104..112].copy_from_slice(&self.data_bytes.to_le_bytes());
        b[112..120].copy_from_slice(&self.raw_bytes().to_le_bytes());
        b[120..124].copy_from_slice(&self.octree_crc.to_le_bytes());
        let crc = checksum(&b[..HEADER_BYTES - 4]);
        b[HEADER_BYTES - 4..].copy_from_slice(&crc.to_le_bytes());
        b
    }

    /// Decode and validate a header; `meta_len` is the metadata file's length.
    pub fn decode(b: &[u8]) -> Result<(Header, Geometry), FormatError> {
        if b.len() < HEADER_BYTES {
            return Err(FormatError::Truncated {
                what: "header",
                needed: HEADER_BYTES as u64,
                actual: b.len() as u64,
            });
        }
        if b[0..8] != MAGIC {
            return Err(FormatError::BadMagic);
        }
        let version = le_u32(b, 8);
        if version == 1 {
            return Err(FormatError::OldVersion(version));
        }
        if !(OLDEST_READ..=VERSION).contains(&version) {
            return Err(FormatError::UnsupportedVersion(version, VERSION));
        }
        let stored = le_u32(b, HEADER_BYTES - 4);
        let computed = checksum(&b[..HEADER_BYTES - 4]);
        if stored != computed {
            return Err(FormatError::Checksum {
                what: "header",
                stored,
                computed,
            });
        }
        let bad = |field: &'static str, why: String| FormatError::BadField { field, why };
        if le_u32(b, 12) != HEADER_BYTES as u32 {
            return Err(bad(
                "header_bytes",
                format!("{} (expected {HEADER_BYTES})", le_u32(b, 12)),
            ));
        }
        let dtype = DType::from_code(b[16])?;
        let layout = Layout::from_code(b[17])?;
        if b[18] >= 64 {
            return Err(FormatError::BadBrickSize(u64::MAX));
        }
        let brick = 1u64 << b[18];
        if le_u32(b, 20) != 0 {
            return Err(bad("flags", format!("{:#x} has unknown bits", le_u32(b, 20))));
        }
        let dims = [le_u64(b, 24), le_u64(b, 32), le_u64(b, 40)];
        let spacing = [le_f64(b, 48), le_f64(b, 56), le_f64(b, 64)];
        let origin = [le_f64(b, 128), le_f64(b, 136), le_f64(b, 144)];
        if spacing.iter().any(|s| !s.is_finite() || *s <= 0.0) {
            return Err(FormatError::BadSpacing(spacing));
        }
        if origin.iter().any(|o| !o.is_finite()) {
            return Err(bad("origin", format!("{origin:?} is not finite")));
        }
        let geometry = Geometry::new(dims, brick)?;
        if b[19] as usize != geometry.level_count() {
            return Err(bad(
                "level_count",
                format!("{} but the dimensions imply {}", b[19], geometry.level_count()),
            ));
        }
        let node_count = le_u64(b, 88);
        if node_count != geometry.node_count() {
            return Err(bad(
                "node_count",
                format!("{node_count} but the dimensions imply {}", geometry.node_count()),
            ));
        }
        let (value_min, value_max) = (le_f64(b, 72), le_f64(b, 80));
        let empty = value_min == f64::INFINITY && value_max == f64::NEG_INFINITY;
        let finite = value_min.is_finite() && value_max.is_finite() && value_min <= value_max;
        if !empty && !finite {
            return Err(bad("value range", format!("[{value_min}, {value_max}]")));
        }
        let header = Header {
            version,
            dtype,
            layout,
            brick,
            dims,
            spacing,
            origin,
            value_min,
            value_max,
            stored_bricks: le_u64(b, 96),
            data_bytes: le_u64(b, 104),
            octree_crc: le_u32(b, 120),
        };
        if le_u64(b, 112) != header.raw_bytes() {
            return Err(bad(
                "raw_bytes",
                format!("{} but the dimensions imply {}", le_u64(b, 112), header.raw_bytes()),
            ));
        }
        // Every stored brick takes at most `brick_bytes` (a multiple of the page) in the file.
        let max_data = header
            .stored_bricks
            .checked_mul(header.brick_bytes())
            .ok_or(FormatError::Overflow("data size"))?;
        if !header.data_bytes.is_multiple_of(PAGE)
            || header.data_bytes > max_data
            || header.stored_bricks > geometry.node_count()
            || (header.stored_bricks > 0) != (header.data_bytes > 0)
        {
            return Err(bad(
                "data_bytes",
                format!(
                    "{} for {} stored bricks of at most {} bytes, page-rounded",
                    header.data_bytes,
                    header.stored_bricks,
                    header.brick_bytes()
                ),
            ));
        }
        Ok((header, geometry))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::{page_round, Node, NOT_STORED};

    /// A header and octree of `dims` with B = `brick`: every third node stored, 2-byte voxels.
    pub(crate) fn sample_of(dims: [u64; 3], brick: u64) -> (Header, Geometry, Vec<Node>) {
        let g = Geometry::new(dims, brick).unwrap();
        let mut nodes = Vec::new();
        let (mut stored, mut end) = (0, 0);
        for i in 0..g.node_count() {
            let keep = i % 3 == 0;
            let (l, b) = g.node_position(i).unwrap();
            nodes.push(Node {
                range_min: 0.0,
                range_max: 10.0,
                brick_min: if keep { 1.0 } else { 5.0 },
                brick_max: 5.0,
                offset: if keep { end } else { NOT_STORED },
                crc: if keep { 7 } else { 0 },
                flags: 0,
                err_max: if i > 30 { 2.5 } else { 0.0 },
                err_rms: if i > 30 { 0.75 } else { 0.0 },
            });
            if keep {
                stored += 1;
                end = page_round(end + 2 * g.brick_stored_voxels(l, b));
            }
        }
        let (_, crc) = Header::encode_octree(&nodes, end);
        let h = Header {
            version: VERSION,
            dtype: DType::U16,
            layout: Layout::Morton,
            brick,
            dims,
            spacing: [1.0, 1.0, 2.5],
            origin: [0.0; 3],
            value_min: 0.0,
            value_max: 10.0,
            stored_bricks: stored,
            data_bytes: end,
            octree_crc: crc,
        };
        (h, g, nodes)
    }

    fn sample() -> (Header, Geometry, Vec<Node>) {
        sample_of([100, 70, 40], 32)
    }

    #[test]
    fn header_round_trip() {
        let (h, g, _) = sample();
        let bytes = h.encode(&g);
        let (back, g2) = Header::decode(&bytes).unwrap();
        assert_eq!(back, h);
        assert_eq!(g2, g);
    }

    #[test]
    fn every_flipped_bit_is_caught() {
        let (h, g, _) = sample();
        let bytes = h.encode(&g);
        for i in 0..HEADER_BYTES * 8 {
            let mut b = bytes;
            b[i / 8] ^= 1 << (i % 8);
            assert!(Header::decode(&b).is_err(), "bit {i} flip not detected");
        }
    }

    fn with_version(h: &Header, g: &Geometry, version: u32) -> [u8; HEADER_BYTES] {
        let mut b = h.encode(g);
        b[8..12].copy_from_slice(&version.to_le_bytes());
        let crc = checksum(&b[..252]);
        b[252..256].copy_from_slice(&crc.to_le_bytes());
        b
    }

    #[test]
    fn version_1_datasets_are_refused_with_a_reconvert_message() {
        let (h, g, _) = sample();
        let e = Header::decode(&with_version(&h, &g, 1)).unwrap_err();
        assert!(matches!(e, FormatError::OldVersion(1)), "{e}");
        assert!(e.to_string().contains("convert the source again"), "{e}");
        let e = Header::decode(&with_version(&h, &g, VERSION + 1)).unwrap_err();
        assert!(matches!(e, FormatError::UnsupportedVersion(..)), "{e}");
    }

    #[test]
    fn version_2_headers_are_read_and_say_so() {
        let (h, g, _) = sample();
        let (back, _) = Header::decode(&with_version(&h, &g, 2)).unwrap();
        assert_eq!(back.version, 2);
        assert_eq!(back.chunk_count(&g), 0, "version 2 has no chunk table");
        assert!(h.chunk_count(&g) > 0);
    }

    #[test]
    fn truncation_is_an_error() {
        let (h, g, _) = sample();
        let bytes = h.encode(&g);
        assert!(matches!(
            Header::decode(&bytes[..100]),
            Err(FormatError::Truncated { .. })
        ));
    }
}
