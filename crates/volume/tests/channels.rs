//! Issue 21 item 1: multichannel datasets (docs/format.md section 2b). Each channel of a
//! converted dataset equals its source channel voxel for voxel at level 0 and equals that
//! channel converted alone at every level; the files are the channels' files laid end to end;
//! every channel opens, verifies, and reads the same through plain reads.

use voxcast_volume::convert::{convert, convert_channels, ConvertOptions, NoProgress};
use voxcast_volume::format::{Header, HEADER_BYTES};
use voxcast_volume::{Access, DatasetPaths, MemorySource, TreeVolume, VolumeError, VolumeSource};

const DIMS: [u64; 3] = [40, 33, 21];

/// Three different channels: a hash, a ramp with a constant corner (constant bricks), and a
/// constant (no stored brick at all).
fn channels() -> Vec<Vec<u16>> {
    let n = DIMS.iter().product::<u64>();
    let at = |i: u64| (i % DIMS[0], i / DIMS[0] % DIMS[1], i / (DIMS[0] * DIMS[1]));
    vec![
        (0..n).map(|i| (i * 7919 % 65521) as u16).collect(),
        (0..n)
            .map(|i| {
                let (x, y, z) = at(i);
                if x < 20 && y < 20 {
                    500
                } else {
                    (x * 100 + y * 10 + z) as u16
                }
            })
            .collect(),
        vec![77; n as usize],
    ]
}

fn opts() -> ConvertOptions {
    ConvertOptions {
        brick: 16,
        ..Default::default()
    }
}

#[test]
fn each_channel_equals_its_source_and_its_own_conversion() {
    let tmp = tempfile::tempdir().unwrap();
    let voxels = channels();
    let sources: Vec<MemorySource> = voxels.iter().map(|v| MemorySource::from_voxels(DIMS, v)).collect();
    let refs: Vec<&dyn VolumeSource> = sources.iter().map(|s| s as &dyn VolumeSource).collect();
    let dir = tmp.path().join("multi.vxc");
    let report = convert_channels(&refs, &dir, &opts(), &NoProgress).unwrap();
    assert_eq!(report.channels, 3);

    let all = TreeVolume::open_channels(&dir, Access::Mmap).unwrap();
    assert_eq!(all.len(), 3);
    let h = all[0].header();
    assert_eq!(h.channels, 3);
    // Level 0, brute force: every voxel of every channel is its source's.
    for (c, vol) in all.iter().enumerate() {
        assert_eq!(vol.channel(), c as u32);
        for z in 0..DIMS[2] {
            for y in 0..DIMS[1] {
                for x in 0..DIMS[0] {
                    let want = voxels[c][(x + DIMS[0] * (y + DIMS[1] * z)) as usize] as f32;
                    let got = vol.sample::<u16>(0, [x as f32, y as f32, z as f32]);
                    assert_eq!(got, want, "channel {c} voxel {x},{y},{z}");
                }
            }
        }
        let (lo, hi) = vol.value_range();
        let min = *voxels[c].iter().min().unwrap() as f64;
        let max = *voxels[c].iter().max().unwrap() as f64;
        assert_eq!((lo, hi), (min, max), "channel {c}'s own range");
    }
    // The header's range covers every channel.
    let every = voxels.iter().flatten();
    assert_eq!(h.value_min, *every.clone().min().unwrap() as f64);
    assert_eq!(h.value_max, *every.max().unwrap() as f64);

    // Every level: each channel's nodes and bricks are those of the channel converted alone,
    // its offsets moved by the data of the channels before it.
    let mut base = 0u64;
    for (c, v) in voxels.iter().enumerate() {
        let one = tmp.path().join(format!("one-{c}.vxc"));
        convert(&MemorySource::from_voxels(DIMS, v), &one, &opts(), &NoProgress).unwrap();
        let alone = TreeVolume::open(&one).unwrap();
        assert_eq!(alone.node_count(), all[c].node_count());
        for i in 0..alone.node_count() {
            let (a, m) = (*alone.node(i), *all[c].node(i));
            let moved = if a.is_constant() { a.offset } else { a.offset + base };
            assert_eq!(m.offset, moved, "channel {c} node {i}");
            assert_eq!((m.range_min, m.range_max, m.crc), (a.range_min, a.range_max, a.crc));
            assert_eq!(all[c].brick_bytes(i), alone.brick_bytes(i), "channel {c} node {i}");
        }
        base += alone.header().data_bytes;
    }
    assert_eq!(h.data_bytes, base, "the data file is the channels' data end to end");
    assert_eq!(std::fs::metadata(DatasetPaths::new(&dir).data()).unwrap().len(), base);

    // Verify checks every channel's bricks; plain reads give the same samples.
    assert_eq!(all[0].verify(&|_| {}).unwrap(), base);
    for c in 0..3u32 {
        let read = TreeVolume::open_channel(&dir, Access::Read, c).unwrap();
        for p in [[0.0, 0.0, 0.0], [13.3, 7.9, 4.2], [39.0, 32.0, 20.0]] {
            for l in 0..read.geometry().level_count() {
                assert_eq!(read.sample::<u16>(l, p), all[c as usize].sample::<u16>(l, p));
            }
        }
    }
    let e = TreeVolume::open_channel(&dir, Access::Mmap, 3)
        .err()
        .expect("no channel 3");
    assert!(e.to_string().contains("channel 3 does not exist"), "{e}");
}

/// A flipped byte in the last channel's brick is found by `verify` and by the first read.
#[test]
fn a_flipped_brick_of_a_later_channel_is_caught() {
    let tmp = tempfile::tempdir().unwrap();
    let voxels = channels();
    let sources: Vec<MemorySource> = voxels[..2].iter().map(|v| MemorySource::from_voxels(DIMS, v)).collect();
    let refs: Vec<&dyn VolumeSource> = sources.iter().map(|s| s as &dyn VolumeSource).collect();
    let dir = tmp.path().join("m.vxc");
    convert_channels(&refs, &dir, &opts(), &NoProgress).unwrap();
    let ch1 = TreeVolume::open_channel(&dir, Access::Mmap, 1).unwrap();
    let stored = (0..ch1.node_count()).find(|&i| !ch1.node(i).is_constant()).unwrap();
    let offset = ch1.node(stored).offset;
    drop(ch1);
    let data = DatasetPaths::new(&dir).data();
    let mut bytes = std::fs::read(&data).unwrap();
    bytes[offset as usize + 3] ^= 0x10;
    std::fs::write(&data, &bytes).unwrap();
    let ch1 = TreeVolume::open_channel(&dir, Access::Mmap, 1).unwrap();
    assert!(matches!(ch1.verify(&|_| {}), Err(VolumeError::BrickChecksum { .. })));
    let _ = ch1.brick_bytes(stored);
    assert!(ch1.read_error().unwrap_or_default().contains("checksum"));
    // Channel 0's bricks are untouched.
    let ch0 = TreeVolume::open_channel(&dir, Access::Mmap, 0).unwrap();
    for i in (0..ch0.node_count()).filter(|&i| !ch0.node(i).is_constant()) {
        let _ = ch0.brick_bytes(i);
    }
    assert_eq!(ch0.read_error(), None);
}

/// Channels must agree in shape and type; a flipped octree record of channel 1 fails its
/// chunk, not channel 0's reads.
#[test]
fn mismatched_channels_are_refused_and_records_are_checked_per_channel() {
    let tmp = tempfile::tempdir().unwrap();
    let a = MemorySource::from_voxels([4, 4, 4], &[1u8; 64]);
    let b = MemorySource::from_voxels([4, 4, 5], &[1u8; 80]);
    let e = convert_channels(&[&a, &b], &tmp.path().join("x"), &opts(), &NoProgress).unwrap_err();
    assert!(e.to_string().contains("channels share dims"), "{e}");
    assert!(!tmp.path().join("x").exists());

    // Big enough that the channels' records lie in different chunks (4096 records each).
    let dims = [300u64, 300, 200];
    let n = dims.iter().product::<u64>() as usize;
    let v0: Vec<u8> = (0..n).map(|i| (i % 251) as u8).collect();
    let v1: Vec<u8> = (0..n).map(|i| (i % 13) as u8).collect();
    let (s0, s1) = (
        MemorySource::from_voxels(dims, &v0),
        MemorySource::from_voxels(dims, &v1),
    );
    let dir = tmp.path().join("big.vxc");
    convert_channels(&[&s0, &s1], &dir, &opts(), &NoProgress).unwrap();
    let meta = DatasetPaths::new(&dir).meta();
    let mut m = std::fs::read(&meta).unwrap();
    let (_, g) = Header::decode(&m).unwrap();
    let last = HEADER_BYTES + 56 * (2 * g.node_count() as usize - 1);
    m[last + 2] ^= 1;
    std::fs::write(&meta, &m).unwrap();
    let ch0 = TreeVolume::open_channel(&dir, Access::Mmap, 0).unwrap();
    let _ = ch0.node(0);
    assert_eq!(ch0.read_error(), None);
    let ch1 = TreeVolume::open_channel(&dir, Access::Mmap, 1).unwrap();
    let _ = ch1.node(ch1.node_count() - 1);
    assert!(ch1.read_error().is_some());
    assert!(TreeVolume::open_channel(&dir, Access::Read, 1).is_err());
}
