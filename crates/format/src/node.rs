/// Size of one octree node record in the metadata file.
pub const NODE_BYTES: usize = 56;

/// `Node::offset` of a brick that is not stored because all its voxels are identical.
pub const NOT_STORED: u64 = u64::MAX;

/// One node of the implicit min/max octree: the brick of one level at one position.
///
/// The value ranges ignore NaN; a range with `min > max` (`+inf, -inf`) covers no finite value.
///
/// In memory the fields are in the record's order with no padding (`repr(C)`, 56 bytes), so on
/// a little-endian machine a record in the metadata file *is* a `Node` and a memory-mapped
/// octree is read in place.
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Node {
    /// Minimum over this node's brick and every brick below it in the octree.
    pub range_min: f64,
    /// Maximum over this node's brick and every brick below it.
    pub range_max: f64,
    /// Minimum over this node's own brick (valid voxels).
    pub brick_min: f64,
    /// Maximum over this node's own brick. When the brick is not stored, its single value.
    pub brick_max: f64,
    /// Byte offset of the brick in the data file, or [`NOT_STORED`].
    pub offset: u64,
    /// CRC32C of the brick's stored bytes (0 when not stored).
    pub crc: u32,
    /// Bit 0: [`Node::SUBTREE_HOMOGENEOUS`].
    pub flags: u32,
    /// Stored error of this brick against level 0 (0 at level 0): an upper bound of the largest
    /// |coarse trilinear reconstruction - level-0 voxel| over the brick's region, in value units.
    pub err_max: f32,
    /// The root-mean-square of the same difference over the brick's region (an estimate).
    pub err_rms: f32,
}

const _: () = assert!(std::mem::size_of::<Node>() == NODE_BYTES);

impl Node {
    /// Every brick in this node's subtree is not stored and holds the same value, `brick_min`.
    pub const SUBTREE_HOMOGENEOUS: u32 = 1;
    pub const KNOWN_FLAGS: u32 = Self::SUBTREE_HOMOGENEOUS;

    /// True when this node's brick is not stored (all voxels identical).
    #[inline]
    pub fn is_constant(&self) -> bool {
        self.offset == NOT_STORED
    }

    /// True when the whole subtree is one value, so the region integrates in one step.
    #[inline]
    pub fn is_homogeneous(&self) -> bool {
        self.flags & Self::SUBTREE_HOMOGENEOUS != 0
    }

    pub fn encode(&self, out: &mut [u8]) {
        out[0..8].copy_from_slice(&self.range_min.to_le_bytes());
        out[8..16].copy_from_slice(&self.range_max.to_le_bytes());
        out[16..24].copy_from_slice(&self.brick_min.to_le_bytes());
        out[24..32].copy_from_slice(&self.brick_max.to_le_bytes());
        out[32..40].copy_from_slice(&self.offset.to_le_bytes());
        out[40..44].copy_from_slice(&self.crc.to_le_bytes());
        out[44..48].copy_from_slice(&self.flags.to_le_bytes());
        out[48..52].copy_from_slice(&self.err_max.to_le_bytes());
        out[52..56].copy_from_slice(&self.err_rms.to_le_bytes());
    }

    pub fn decode(b: &[u8]) -> Node {
        let f = |o: usize| f64::from_le_bytes(b[o..o + 8].try_into().unwrap());
        Node {
            range_min: f(0),
            range_max: f(8),
            brick_min: f(16),
            brick_max: f(24),
            offset: u64::from_le_bytes(b[32..40].try_into().unwrap()),
            crc: u32::from_le_bytes(b[40..44].try_into().unwrap()),
            flags: u32::from_le_bytes(b[44..48].try_into().unwrap()),
            err_max: f32::from_le_bytes(b[48..52].try_into().unwrap()),
            err_rms: f32::from_le_bytes(b[52..56].try_into().unwrap()),
        }
    }
}
