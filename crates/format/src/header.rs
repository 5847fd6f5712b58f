use crate::{checksum, DType, FormatError, Geometry, PAGE};
use std::fmt;
use std::str::FromStr;

/// First 8 bytes of every metadata file.
pub const MAGIC: [u8; 8] = *b"VOXCASTM";
/// The format version this build writes. It also reads version 2 (see [`Header::decode`]).
pub const VERSION: u32 = 3;
/// The oldest version this build still reads.
pub const OLDEST_READ_VERSION: u32 = 2;
/// Most channels a dataset may hold (each a whole pyramid; docs/format.md section 2b).
pub const MAX_CHANNELS: u32 = 256;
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
    /// Physical position of voxel (0,0,0): the translation column of `affine`, carried from
    /// importers.
    pub origin: [f64; 3],
    /// Physical position from index position: row `r` is `(m_r0, m_r1, m_r2, t_r)`, so
    /// `physical_r = m_r0 x + m_r1 y + m_r2 z + t_r` (version 3; for version 2 the diagonal of
    /// `spacing` with `origin`, see [`Header::diagonal_affine`]).
    pub affine: [[f64; 4]; 3],
    /// A label volume (segmentation): ids, not intensities. Its pyramid takes the most frequent
    /// id, its stored error counts voxels whose id changed, and renderers sample the nearest
    /// voxel (docs/format.md section 6b).
    pub labels: bool,
    /// Channels, each a whole pyramid with its own octree (docs/format.md section 2b); 1 for
    /// a single-channel dataset and for every version-2 dataset.
    pub channels: u32,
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

/// Header flag bit 0: the dataset is a label volume ([`Header::labels`]).
pub const FLAG_LABELS: u32 = 1;

impl Header {
    /// The affine of an axis-aligned volume: `spacing` on the diagonal, `origin` as translation.
    pub fn diagonal_affine(spacing: [f64; 3], origin: [f64; 3]) -> [[f64; 4]; 3] {
        std::array::from_fn(|r| {
            let mut row = [0.0; 4];
            row[r] = spacing[r];
            row[3] = origin[r];
            row
        })
    }

    /// True when the affine has no rotation or shear (every off-diagonal entry of its 3x3
    /// part is zero; the diagonal may be negative, a flip).
    pub fn affine_is_diagonal(&self) -> bool {
        affine_is_diagonal(&self.affine)
    }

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
        let flags = if self.labels { FLAG_LABELS } else { 0 };
        b[20..24].copy_from_slice(&flags.to_le_bytes());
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
        b[124..128].copy_from_slice(&self.channels.to_le_bytes());
        for (i, v) in self.affine.iter().flatten().enumerate() {
            b[152 + 8 * i..160 + 8 * i].copy_from_slice(&v.to_le_bytes());
        }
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
        if !(OLDEST_READ_VERSION..=VERSION).contains(&version) {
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
        // Version 2 defines no flags, no channel count and no affine (those bytes were reserved).
        let v3 = version >= 3;
        let flags = le_u32(b, 20);
        let known = if v3 { FLAG_LABELS } else { 0 };
        if flags & !known != 0 {
            return Err(bad("flags", format!("{flags:#x} has unknown bits")));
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
        let affine = if v3 {
            let a: [[f64; 4]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| le_f64(b, 152 + 8 * (4 * r + c))));
            check_affine(&a, origin)?;
            a
        } else {
            Header::diagonal_affine(spacing, origin)
        };
        let channels = if v3 { le_u32(b, 124) } else { 1 };
        if !(1..=MAX_CHANNELS).contains(&channels) {
            return Err(bad(
                "channel_count",
                format!("{channels} (expected 1 to {MAX_CHANNELS})"),
            ));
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
            affine,
            labels: flags & FLAG_LABELS != 0,
            channels,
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
        let all_nodes = geometry
            .node_count()
            .checked_mul(channels as u64)
            .ok_or(FormatError::Overflow("octree size"))?;
        if !header.data_bytes.is_multiple_of(PAGE)
            || header.data_bytes > max_data
            || header.stored_bricks > all_nodes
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

fn affine_is_diagonal(a: &[[f64; 4]; 3]) -> bool {
    (0..3).all(|r| (0..3).all(|c| r == c || a[r][c] == 0.0))
}

/// A version-3 affine: finite, its 3x3 part invertible, its translation `origin` bit for bit.
fn check_affine(a: &[[f64; 4]; 3], origin: [f64; 3]) -> Result<(), FormatError> {
    let bad = |why: String| FormatError::BadField { field: "affine", why };
    if a.iter().flatten().any(|v| !v.is_finite()) {
        return Err(bad(format!("{a:?} is not finite")));
    }
    let det = affine_det(a);
    if !(det.is_finite() && det != 0.0) {
        return Err(bad(format!("{a:?} is singular (determinant {det})")));
    }
    if (0..3).any(|r| a[r][3].to_bits() != origin[r].to_bits()) {
        return Err(bad(format!("translation differs from the origin {origin:?}")));
    }
    Ok(())
}

/// Determinant of the affine's 3x3 part.
pub fn affine_det(a: &[[f64; 4]; 3]) -> f64 {
    a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1]) - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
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
            affine: Header::diagonal_affine([1.0, 1.0, 2.5], [0.0; 3]),
            labels: false,
            channels: 1,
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

    #[test]
    fn version_1_datasets_are_refused_with_a_reconvert_message() {
        let (h, g, _) = sample();
        let mut b = h.encode(&g);
        b[8..12].copy_from_slice(&1u32.to_le_bytes());
        let crc = checksum(&b[..252]);
        b[252..256].copy_from_slice(&crc.to_le_bytes());
        let e = Header::decode(&b).unwrap_err();
        assert!(matches!(e, FormatError::OldVersion(1)), "{e}");
        assert!(e.to_string().contains("convert the source again"), "{e}");
    }

    /// Issue 21: a version-2 dataset (flags, channel count and affine bytes reserved as zero)
    /// still reads, as one channel of intensities with the diagonal affine of its spacing and
    /// origin.
    #[test]
    fn version_2_datasets_read_with_the_diagonal_affine() {
        let (h, g, _) = sample();
        let h = Header {
            origin: [3.0, -2.0, 0.5],
            affine: Header::diagonal_affine(h.spacing, [3.0, -2.0, 0.5]),
            ..h
        };
        let mut b = h.encode(&g);
        b[8..12].copy_from_slice(&2u32.to_le_bytes());
        b[124..128].fill(0);
        b[152..252].fill(0);
        let crc = checksum(&b[..252]);
        b[252..256].copy_from_slice(&crc.to_le_bytes());
        let (back, _) = Header::decode(&b).unwrap();
        assert_eq!(back, Header { version: 2, ..h });
        assert!(back.affine_is_diagonal() && !back.labels && back.channels == 1);
        assert_eq!(back.chunk_count(&g), 0, "version 2 has no chunk table");
        // Version 2 knows no flags: the label bit is an error there.
        b[20] = 1;
        let crc = checksum(&b[..252]);
        b[252..256].copy_from_slice(&crc.to_le_bytes());
        assert!(Header::decode(&b).is_err());
    }

    /// Issue 21: the label flag, a rotated affine and the channel count round-trip; a singular
    /// or non-finite affine, one whose translation is not the origin, or zero channels are
    /// refused.
    #[test]
    fn version_3_fields_round_trip_and_are_checked() {
        let (h, g, _) = sample();
        let (c, s) = (0.3f64.cos(), 0.3f64.sin());
        let h = Header {
            labels: true,
            origin: [1.0, 2.0, 3.0],
            affine: [[c, -s, 0.0, 1.0], [s, c, 0.1, 2.0], [0.0, 0.0, 2.5, 3.0]],
            ..h
        };
        let (back, _) = Header::decode(&h.encode(&g)).unwrap();
        assert_eq!(back, h);
        assert!(!back.affine_is_diagonal());
        let refuse = |h: Header| assert!(Header::decode(&h.encode(&g)).is_err(), "{h:?}");
        let mut singular = h.clone();
        singular.affine[2] = [0.0, 0.0, 0.0, 3.0];
        refuse(singular);
        let mut nan = h.clone();
        nan.affine[0][1] = f64::NAN;
        refuse(nan);
        let mut moved = h.clone();
        moved.affine[1][3] = 2.5;
        refuse(moved);
        refuse(Header {
            channels: 0,
            ..h.clone()
        });
        refuse(Header {
            channels: MAX_CHANNELS + 1,
            ..h.clone()
        });
    }

    #[test]
    fn truncation_is_an_error() {
        let (h, g, _) = sample();
        let bytes = h.encode(&g);
        assert!(matches!(
            Header::decode(&bytes[..100]),
            Err(FormatError::Truncated { .. })
        ));
        let e = Header::decode(&{
            let mut b = h.encode(&g);
            b[8..12].copy_from_slice(&(VERSION + 1).to_le_bytes());
            let crc = checksum(&b[..252]);
            b[252..256].copy_from_slice(&crc.to_le_bytes());
            b
        })
        .unwrap_err();
        assert!(matches!(e, FormatError::UnsupportedVersion(..)), "{e}");
    }
}
