//! The octree records and the chunk table that lets a reader check them a piece at a time.
//!
//! The records are cut into chunks of [`CHUNK_NODES`] nodes. Version 3 stores, after the records,
//! one [`OctreeChunk`] per chunk (its checksum, its stored bricks and where its first stored brick
//! starts), and the header's `octree_crc` covers that table. So a reader checks the small table
//! when it opens a dataset and each chunk of records the first time it uses one: opening costs
//! the table, not the octree (docs/format.md section 6b). Version 2 has no table: its checksum
//! covers every record, so it is checked whole ([`OctreeCheck`]).

use crate::{checksum, checksum_append, page_round, FormatError, Geometry, Header, Node, NODE_BYTES, NOT_STORED};

/// Nodes per chunk of the octree (the last chunk may hold fewer).
pub const CHUNK_NODES: u64 = 4096;
/// Bytes of one chunk table entry.
pub const CHUNK_ENTRY_BYTES: usize = 16;

/// One entry of the chunk table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct OctreeChunk {
    /// CRC32C of the chunk's records.
    pub crc: u32,
    /// Stored bricks among the chunk's nodes.
    pub stored: u32,
    /// Where the chunk's first stored brick starts in the data file: the page-rounded end of
    /// every stored brick before the chunk (0 for the first chunk).
    pub first_offset: u64,
}

impl OctreeChunk {
    pub fn encode(&self, out: &mut [u8]) {
        out[0..4].copy_from_slice(&self.crc.to_le_bytes());
        out[4..8].copy_from_slice(&self.stored.to_le_bytes());
        out[8..16].copy_from_slice(&self.first_offset.to_le_bytes());
    }
    pub fn decode(b: &[u8]) -> OctreeChunk {
        OctreeChunk {
            crc: u32::from_le_bytes(b[0..4].try_into().unwrap()),
            stored: u32::from_le_bytes(b[4..8].try_into().unwrap()),
            first_offset: u64::from_le_bytes(b[8..16].try_into().unwrap()),
        }
    }
}

/// Chunks of an octree of `node_count` nodes.
pub fn chunk_count(node_count: u64) -> u64 {
    node_count.div_ceil(CHUNK_NODES)
}

/// The node indices of chunk `k`.
pub fn chunk_nodes(node_count: u64, k: u64) -> std::ops::Range<u64> {
    let first = k * CHUNK_NODES;
    first..(first + CHUNK_NODES).min(node_count)
}

/// Builds the chunk table while a writer encodes the records in node order.
#[derive(Default)]
pub struct ChunkTableBuilder {
    chunks: Vec<OctreeChunk>,
    /// Records of the current chunk so far.
    in_chunk: u64,
    crc: u32,
    stored: u32,
    first: Option<u64>,
}

impl ChunkTableBuilder {
    pub fn new() -> ChunkTableBuilder {
        ChunkTableBuilder::default()
    }

    /// The next node in order and its encoded record.
    pub fn add(&mut self, node: &Node, record: &[u8]) {
        self.crc = checksum_append(self.crc, record);
        if node.offset != NOT_STORED {
            self.stored += 1;
            self.first.get_or_insert(node.offset);
        }
        self.in_chunk += 1;
        if self.in_chunk == CHUNK_NODES {
            self.close_chunk();
        }
    }

    fn close_chunk(&mut self) {
        self.chunks.push(OctreeChunk {
            crc: self.crc,
            stored: self.stored,
            // A chunk without stored bricks takes the next stored brick's start (filled below).
            first_offset: self.first.unwrap_or(NOT_STORED),
        });
        (self.in_chunk, self.crc, self.stored, self.first) = (0, 0, 0, None);
    }

    /// The table's bytes and their checksum (the header's `octree_crc`), for a data file of
    /// `data_bytes`.
    pub fn finish(mut self, data_bytes: u64) -> (Vec<u8>, u32) {
        if self.in_chunk > 0 {
            self.close_chunk();
        }
        let mut next = data_bytes;
        for c in self.chunks.iter_mut().rev() {
            if c.first_offset == NOT_STORED {
                c.first_offset = next;
            }
            next = c.first_offset;
        }
        let mut out = vec![0u8; self.chunks.len() * CHUNK_ENTRY_BYTES];
        for (c, b) in self.chunks.iter().zip(out.chunks_exact_mut(CHUNK_ENTRY_BYTES)) {
            c.encode(b);
        }
        let crc = checksum(&out);
        (out, crc)
    }
}

/// The per-record checks, with the running position of the next stored brick.
struct RecordCheck<'a> {
    header: &'a Header,
    geometry: &'a Geometry,
    /// Where the next stored brick must start: stored bricks in node order are dense (each
    /// starts at the page-rounded end of the one before it, the first at 0), so no two overlap
    /// and the data file has no gaps.
    next: u64,
    stored: u64,
}

impl RecordCheck<'_> {
    fn check(&mut self, i: u64, n: &Node) -> Result<(), FormatError> {
        // Channel-major: channel c's octree is records c * node_count .. (c + 1) * node_count.
        let per_channel = self.geometry.node_count();
        let (level, brick) = self.geometry.node_position(i % per_channel).unwrap_or((0, [0; 3]));
        let fail = |why: String| FormatError::BadNode {
            index: i,
            level: level as u32,
            brick,
            why,
        };
        if n.offset != NOT_STORED {
            if n.offset != self.next {
                return Err(fail(format!(
                    "brick offset {} but the bricks before it end at byte {} (rounded to a page)",
                    n.offset, self.next
                )));
            }
            let end = n
                .offset
                .checked_add(self.header.stored_bytes(self.geometry, level, brick))
                .ok_or(FormatError::Overflow("brick end"))?;
            if end > self.header.data_bytes {
                return Err(fail(format!(
                    "brick ends at byte {end}, past the data size {}",
                    self.header.data_bytes
                )));
            }
            self.next = page_round(end);
            self.stored += 1;
        } else if n.crc != 0 {
            return Err(fail("a brick that is not stored has a checksum".into()));
        }
        if n.flags & !Node::KNOWN_FLAGS != 0 {
            return Err(fail(format!("unknown flags {:#x}", n.flags)));
        }
        let range_ok = |lo: f64, hi: f64| {
            (lo == f64::INFINITY && hi == f64::NEG_INFINITY) || (lo.is_finite() && hi.is_finite() && lo <= hi)
        };
        if !(n.err_max.is_finite() && n.err_max >= 0.0 && n.err_rms.is_finite() && n.err_rms >= 0.0) {
            return Err(fail(format!("bad stored error (max {}, rms {})", n.err_max, n.err_rms)));
        }
        if !range_ok(n.range_min, n.range_max) {
            return Err(fail(format!("bad subtree range [{}, {}]", n.range_min, n.range_max)));
        }
        let brick_ok = range_ok(n.brick_min, n.brick_max)
            || (n.offset == NOT_STORED && n.brick_min.is_nan() && n.brick_max.is_nan());
        if !brick_ok {
            return Err(fail(format!("bad brick range [{}, {}]", n.brick_min, n.brick_max)));
        }
        if n.offset == NOT_STORED && !(n.brick_min == n.brick_max || n.brick_min.is_nan()) {
            return Err(fail("a brick that is not stored must have one value".into()));
        }
        Ok(())
    }
}

/// That `b` is `needed` bytes long with checksum `crc`; `what` names it in the length and in the
/// checksum error.
fn check_bytes(b: &[u8], needed: u64, crc: u32, what: (&'static str, &'static str)) -> Result<(), FormatError> {
    if b.len() as u64 != needed {
        return Err(FormatError::Truncated {
            what: what.0,
            needed,
            actual: b.len() as u64,
        });
    }
    let computed = checksum(b);
    if computed != crc {
        return Err(FormatError::Checksum {
            what: what.1,
            stored: crc,
            computed,
        });
    }
    Ok(())
}

/// Length of a version-3 metadata file holding `records` node records: the header, the
/// records, their chunk table.
pub fn meta_bytes_v3(records: u64) -> u64 {
    crate::HEADER_BYTES as u64 + records * NODE_BYTES as u64 + chunk_count(records) * CHUNK_ENTRY_BYTES as u64
}

impl Header {
    /// Node records of all channels (one octree per channel, channel after channel).
    pub fn record_count(&self, geometry: &Geometry) -> u64 {
        geometry.node_count().saturating_mul(self.channels as u64)
    }

    /// Entries of the chunk table (none before version 3): chunks of every channel's records.
    pub fn chunk_count(&self, geometry: &Geometry) -> u64 {
        if self.version >= 3 {
            chunk_count(self.record_count(geometry))
        } else {
            0
        }
    }

    /// Length of the metadata file this header describes: header, records, chunk table.
    pub fn meta_bytes(&self, geometry: &Geometry) -> u64 {
        let records = self.record_count(geometry);
        if self.version >= 3 {
            meta_bytes_v3(records)
        } else {
            crate::HEADER_BYTES as u64 + records * NODE_BYTES as u64
        }
    }

    /// Decode and check the chunk table (the bytes after the records): its checksum against
    /// `octree_crc`, and that its offsets and counts agree with the header. Version 3 only.
    pub fn decode_chunk_table(&self, geometry: &Geometry, b: &[u8]) -> Result<Vec<OctreeChunk>, FormatError> {
        let needed = self.chunk_count(geometry) * CHUNK_ENTRY_BYTES as u64;
        check_bytes(b, needed, self.octree_crc, ("octree chunk table", "octree chunk table"))?;
        let table: Vec<OctreeChunk> = b.chunks_exact(CHUNK_ENTRY_BYTES).map(OctreeChunk::decode).collect();
        let bad = |why: String| FormatError::BadField {
            field: "octree chunk table",
            why,
        };
        let mut stored = 0u64;
        let mut prev = 0u64;
        for (k, c) in table.iter().enumerate() {
            let nodes = chunk_nodes(self.record_count(geometry), k as u64);
            if c.first_offset < prev || !c.first_offset.is_multiple_of(crate::PAGE) || c.first_offset > self.data_bytes
            {
                return Err(bad(format!(
                    "chunk {k} starts at byte {} (after {prev}, data size {})",
                    c.first_offset, self.data_bytes
                )));
            }
            if (k == 0 && c.first_offset != 0) || c.stored as u64 > nodes.end - nodes.start {
                return Err(bad(format!(
                    "chunk {k}: {} stored bricks from byte {}",
                    c.stored, c.first_offset
                )));
            }
            prev = c.first_offset;
            stored += c.stored as u64;
        }
        if stored != self.stored_bricks {
            return Err(FormatError::BadField {
                field: "stored_bricks",
                why: format!("header says {} but the chunk table counts {stored}", self.stored_bricks),
            });
        }
        Ok(table)
    }

    /// Check chunk `k`'s records against its `table` entry: checksum, every record, bricks dense
    /// from the chunk's first offset to the next chunk's (or the data file's end).
    pub fn check_chunk(
        &self,
        geometry: &Geometry,
        table: &[OctreeChunk],
        k: usize,
        records: &[u8],
    ) -> Result<(), FormatError> {
        let nodes = chunk_nodes(self.record_count(geometry), k as u64);
        let needed = (nodes.end - nodes.start) * NODE_BYTES as u64;
        let entry = table.get(k).ok_or(FormatError::Overflow("chunk index"))?;
        check_bytes(records, needed, entry.crc, ("octree chunk", "octree"))?;
        let mut check = RecordCheck {
            header: self,
            geometry,
            next: entry.first_offset,
            stored: 0,
        };
        for (i, rec) in nodes.clone().zip(records.chunks_exact(NODE_BYTES)) {
            check.check(i, &Node::decode(rec))?;
        }
        let end = table.get(k + 1).map_or(self.data_bytes, |c| c.first_offset);
        if check.stored != entry.stored as u64 || check.next != end {
            return Err(FormatError::BadField {
                field: "octree chunk table",
                why: format!(
                    "chunk {k} holds {} stored bricks ending at byte {}, its entry says {} ending at {end}",
                    check.stored, check.next, entry.stored
                ),
            });
        }
        Ok(())
    }

    /// Encode the octree records (level-major) followed by their chunk table, and return them
    /// with the checksum the header stores (`octree_crc`) for a data file of `data_bytes`.
    pub fn encode_octree(nodes: &[Node], data_bytes: u64) -> (Vec<u8>, u32) {
        let mut out = vec![0u8; nodes.len() * NODE_BYTES];
        let mut table = ChunkTableBuilder::new();
        for (n, rec) in nodes.iter().zip(out.chunks_exact_mut(NODE_BYTES)) {
            n.encode(rec);
            table.add(n, rec);
        }
        let (t, crc) = table.finish(data_bytes);
        out.extend_from_slice(&t);
        (out, crc)
    }

    /// Decode and validate everything after the header (records, and the chunk table from
    /// version 3): checksums, every address page-aligned, dense and inside the data file, ranges
    /// well formed.
    pub fn decode_octree(&self, geometry: &Geometry, b: &[u8]) -> Result<Vec<Node>, FormatError> {
        let count = geometry
            .node_count()
            .checked_mul(self.channels as u64)
            .ok_or(FormatError::Overflow("octree size"))?;
        let records = count
            .checked_mul(NODE_BYTES as u64)
            .ok_or(FormatError::Overflow("octree size"))?;
        let needed = self.meta_bytes(geometry) - crate::HEADER_BYTES as u64;
        if (b.len() as u64) < needed {
            return Err(FormatError::Truncated {
                what: "octree",
                needed,
                actual: b.len() as u64,
            });
        }
        let (recs, rest) = b.split_at(records as usize);
        if self.version >= 3 {
            let table = self.decode_chunk_table(geometry, &rest[..(needed - records) as usize])?;
            for (k, piece) in recs.chunks(CHUNK_NODES as usize * NODE_BYTES).enumerate() {
                self.check_chunk(geometry, &table, k, piece)?;
            }
        } else {
            let mut check = OctreeCheck::new(self, geometry);
            check.feed(recs);
            check.finish()?;
        }
        Ok(recs.chunks_exact(NODE_BYTES).map(Node::decode).collect())
    }
}

/// Validates a version-2 octree piece by piece, so a reader need not hold the whole octree:
/// one checksum over every record, dense in-bounds brick addresses, flags, ranges, errors.
/// Feed every record in order, then [`finish`](Self::finish).
pub struct OctreeCheck<'a> {
    records: RecordCheck<'a>,
    /// Records seen so far.
    index: u64,
    crc: u32,
    /// The first bad record; reported only when the checksum matches (a flipped bit is a
    /// checksum error, as when the whole octree is checked at once).
    first_error: Option<FormatError>,
}

impl<'a> OctreeCheck<'a> {
    pub fn new(header: &'a Header, geometry: &'a Geometry) -> OctreeCheck<'a> {
        OctreeCheck {
            records: RecordCheck {
                header,
                geometry,
                next: 0,
                stored: 0,
            },
            index: 0,
            crc: 0,
            first_error: None,
        }
    }

    /// The next records, a whole number of them (`bytes.len()` a multiple of [`NODE_BYTES`]).
    pub fn feed(&mut self, bytes: &[u8]) {
        self.crc = checksum_append(self.crc, bytes);
        for chunk in bytes.chunks_exact(NODE_BYTES) {
            let i = self.index;
            self.index += 1;
            if self.first_error.is_some() {
                continue;
            }
            if let Err(e) = self.records.check(i, &Node::decode(chunk)) {
                self.first_error = Some(e);
            }
        }
    }

    /// The verdict once every record was fed.
    pub fn finish(self) -> Result<(), FormatError> {
        let header = self.records.header;
        let needed = header.record_count(self.records.geometry);
        if self.index != needed {
            return Err(FormatError::Truncated {
                what: "octree",
                needed: needed.saturating_mul(NODE_BYTES as u64),
                actual: self.index * NODE_BYTES as u64,
            });
        }
        if self.crc != header.octree_crc {
            return Err(FormatError::Checksum {
                what: "octree",
                stored: header.octree_crc,
                computed: self.crc,
            });
        }
        if let Some(e) = self.first_error {
            return Err(e);
        }
        if self.records.next != header.data_bytes {
            return Err(FormatError::BadField {
                field: "data_bytes",
                why: format!(
                    "header says {} but the stored bricks end at {}",
                    header.data_bytes, self.records.next
                ),
            });
        }
        if self.records.stored != header.stored_bricks {
            return Err(FormatError::BadField {
                field: "stored_bricks",
                why: format!(
                    "header says {} but the octree addresses {}",
                    header.stored_bricks, self.records.stored
                ),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::header::tests::sample_of;
    use crate::PAGE;

    /// 63 x 63 x 13 level-0 bricks and the levels above: 14 chunks, the last one partial.
    fn big() -> (Header, Geometry, Vec<Node>) {
        sample_of([1000, 1000, 200], 16)
    }

    fn octree_of(h: &Header, nodes: &[Node]) -> (Header, Vec<u8>) {
        let (oct, crc) = Header::encode_octree(nodes, h.data_bytes);
        let h = Header {
            octree_crc: crc,
            ..h.clone()
        };
        (h, oct)
    }

    #[test]
    fn records_and_table_round_trip() {
        let (h, g, nodes) = big();
        assert!(g.node_count() > 13 * CHUNK_NODES && g.node_count() % CHUNK_NODES != 0);
        let (h, oct) = octree_of(&h, &nodes);
        assert_eq!(oct.len() as u64 + crate::HEADER_BYTES as u64, h.meta_bytes(&g));
        assert_eq!(h.decode_octree(&g, &oct).unwrap(), nodes);
        // The table agrees with the records: first offsets are the first stored brick's.
        let table = h.decode_chunk_table(&g, &oct[nodes.len() * NODE_BYTES..]).unwrap();
        assert_eq!(table.len() as u64, chunk_count(g.node_count()));
        for (k, c) in table.iter().enumerate() {
            let r = chunk_nodes(g.node_count(), k as u64);
            let first = r.clone().map(|i| nodes[i as usize].offset).find(|&o| o != NOT_STORED);
            if let Some(f) = first {
                assert_eq!(c.first_offset, f, "chunk {k}");
            }
            let stored = r.filter(|&i| nodes[i as usize].offset != NOT_STORED).count();
            assert_eq!(c.stored as usize, stored);
        }
    }

    /// A damaged chunk fails its own check only: the others still check alone, which is what
    /// lets a reader check chunks as it first uses them.
    #[test]
    fn a_flipped_bit_fails_its_chunk_and_only_it() {
        let (h, g, nodes) = big();
        let (h, oct) = octree_of(&h, &nodes);
        let records = nodes.len() * NODE_BYTES;
        let table = h.decode_chunk_table(&g, &oct[records..]).unwrap();
        let piece = CHUNK_NODES as usize * NODE_BYTES;
        for bit in (0..records * 8).step_by(40961) {
            let mut o = oct.clone();
            o[bit / 8] ^= 1 << (bit % 8);
            let bad = bit / 8 / piece;
            for (k, p) in o[..records].chunks(piece).enumerate() {
                assert_eq!(
                    h.check_chunk(&g, &table, k, p).is_err(),
                    k == bad,
                    "bit {bit}, chunk {k}"
                );
            }
            assert!(h.decode_octree(&g, &o).is_err(), "bit {bit}");
        }
        // Every bit of the table is covered by octree_crc.
        for bit in 0..(oct.len() - records) * 8 {
            let mut o = oct.clone();
            o[records + bit / 8] ^= 1 << (bit % 8);
            assert!(h.decode_chunk_table(&g, &o[records..]).is_err(), "table bit {bit}");
        }
    }

    /// Issue 16: bricks are dense in node order with page rounding; a gap, an overlap or a
    /// data size that disagrees is an error, also when the table is rebuilt to match.
    #[test]
    fn brick_offsets_must_be_dense() {
        let (h, g, nodes) = big();
        let check = |h: &Header, nodes: &[Node]| {
            let (h, oct) = octree_of(h, nodes);
            h.decode_octree(&g, &oct).map(|_| ())
        };
        check(&h, &nodes).unwrap();
        let stored: Vec<usize> = (0..nodes.len()).filter(|&i| !nodes[i].is_constant()).collect();
        // An edge brick takes less than a full one.
        assert!(stored
            .windows(2)
            .any(|w| nodes[w[1]].offset - nodes[w[0]].offset < h.brick_bytes()));
        // In the first chunk, in a later one, and at a chunk's first stored brick.
        let at_chunk = stored.iter().position(|&i| i as u64 >= 5 * CHUNK_NODES).unwrap();
        for s in [1, stored.len() / 2, at_chunk] {
            for (what, delta) in [("gap", PAGE as i64), ("overlap", -(PAGE as i64))] {
                let mut bad = nodes.clone();
                bad[stored[s]].offset = (bad[stored[s]].offset as i64 + delta) as u64;
                assert!(check(&h, &bad).is_err(), "{what} at stored brick {s} not detected");
            }
        }
        let short = Header {
            data_bytes: h.data_bytes - PAGE,
            ..h.clone()
        };
        assert!(check(&short, &nodes).is_err());
        let fewer = Header {
            stored_bricks: h.stored_bricks - 1,
            ..h.clone()
        };
        assert!(check(&fewer, &nodes).is_err());
    }

    /// Channel-major octrees: two channels need twice the records (and their chunks), each
    /// channel's stored bricks continue the dense sequence of the one before.
    #[test]
    fn two_channels_take_two_octrees() {
        let (h, g, nodes) = big();
        let per = h.data_bytes;
        let mut two = nodes.clone();
        two.extend(nodes.iter().map(|n| Node {
            offset: if n.offset == NOT_STORED {
                NOT_STORED
            } else {
                n.offset + per
            },
            ..*n
        }));
        let h2 = Header {
            channels: 2,
            stored_bricks: 2 * h.stored_bricks,
            data_bytes: 2 * per,
            ..h.clone()
        };
        let (h2, oct) = octree_of(&h2, &two);
        assert_eq!(
            h2.meta_bytes(&g),
            (crate::HEADER_BYTES + 2 * nodes.len() * NODE_BYTES) as u64
                + chunk_count(2 * g.node_count()) * CHUNK_ENTRY_BYTES as u64
        );
        assert_eq!(h2.decode_octree(&g, &oct).unwrap(), two);
        // One channel's octree is not a two-channel dataset.
        let (_, one) = octree_of(&h2, &nodes);
        assert!(h2.decode_octree(&g, &one).is_err());
    }

    #[test]
    fn version_2_octrees_are_checked_whole() {
        let (h, g, nodes) = big();
        let mut recs = vec![0u8; nodes.len() * NODE_BYTES];
        for (n, r) in nodes.iter().zip(recs.chunks_exact_mut(NODE_BYTES)) {
            n.encode(r);
        }
        let h2 = Header {
            version: 2,
            octree_crc: checksum(&recs),
            ..h
        };
        assert_eq!(h2.meta_bytes(&g), (crate::HEADER_BYTES + recs.len()) as u64);
        assert_eq!(h2.decode_octree(&g, &recs).unwrap(), nodes);
        recs[12345] ^= 4;
        assert!(h2.decode_octree(&g, &recs).is_err());
    }

    #[test]
    fn truncation_is_an_error() {
        let (h, g, nodes) = big();
        let (h, oct) = octree_of(&h, &nodes);
        for cut in [1, CHUNK_ENTRY_BYTES, oct.len() - nodes.len() * NODE_BYTES + 1] {
            assert!(matches!(
                h.decode_octree(&g, &oct[..oct.len() - cut]),
                Err(FormatError::Truncated { .. })
            ));
        }
    }
}
