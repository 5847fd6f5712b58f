//! Property tests: a NRRD file of random size, element type, byte order and channel count, written
//! here, read back through `voxcast_io::open` box by box, equals the values computed directly.

use proptest::prelude::*;
use voxcast_io::ImportOptions;

/// (NRRD type name, bytes, Voxcast type name) of the element types that are stored unchanged.
const TYPES: [(&str, usize, &str); 6] = [
    ("uint8", 1, "u8"),
    ("int8", 1, "i8"),
    ("uint16", 2, "u16"),
    ("int16", 2, "i16"),
    ("uint32", 4, "u32"),
    ("float", 4, "f32"),
];

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn nrrd_boxes_equal_direct_indexing(
        dims in prop::array::uniform3(1u64..9),
        channels in 1u64..4,
        channel_pick in 0u64..4,
        ty in 0usize..6,
        big in any::<bool>(),
        gzip in any::<bool>(),
        seed in any::<u64>(),
        o in prop::array::uniform3(0u64..9),
        s in prop::array::uniform3(1u64..9),
    ) {
        let channel = channel_pick % channels;
        let (tname, es, dname) = TYPES[ty];
        let n = (dims.iter().product::<u64>() * channels) as usize;
        // Element bytes, little-endian as generated; the file holds them in the chosen order.
        let mut state = seed | 1;
        let mut le = vec![0u8; n * es];
        for b in le.iter_mut() {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            *b = state as u8;
        }
        if tname == "float" {
            // Keep floats finite (Inf is clamped and NaN payloads are not compared here).
            for v in le.chunks_exact_mut(4) {
                let f = (u32::from_le_bytes([v[0], v[1], v[2], v[3]]) % 100_000) as f32 - 50_000.0;
                v.copy_from_slice(&f.to_le_bytes());
            }
        }
        let mut body = le.clone();
        if big {
            for v in body.chunks_exact_mut(es) {
                v.reverse();
            }
        }
        let (sizes, kinds) = if channels > 1 {
            (format!("{channels} {} {} {}", dims[0], dims[1], dims[2]), "kinds: vector domain domain domain\n")
        } else {
            (format!("{} {} {}", dims[0], dims[1], dims[2]), "")
        };
        let dim = if channels > 1 { 4 } else { 3 };
        let header = format!(
            "NRRD0004\ntype: {tname}\ndimension: {dim}\nsizes: {sizes}\n{kinds}endian: {}\nencoding: {}\n\n",
            if big { "big" } else { "little" },
            if gzip { "gzip" } else { "raw" },
        );
        let mut file = header.into_bytes();
        if gzip {
            use std::io::Write;
            let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
            e.write_all(&body).unwrap();
            file.extend(e.finish().unwrap());
        } else {
            file.extend(&body);
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.nrrd");
        std::fs::write(&path, &file).unwrap();
        let opts = ImportOptions { channel: (channels > 1).then_some(channel), ..Default::default() };
        let src = voxcast_io::open(&path, &opts).unwrap().unwrap();
        prop_assert_eq!(src.dims(), dims);
        prop_assert_eq!(src.dtype().name(), dname);
        let origin = [0, 1, 2].map(|a| o[a] % dims[a]);
        let size = [0, 1, 2].map(|a| 1 + (s[a] - 1) % (dims[a] - origin[a]));
        let mut got = vec![0u8; size.iter().product::<u64>() as usize * es];
        src.read_box(origin, size, &mut got).unwrap();
        let mut want = Vec::with_capacity(got.len());
        for z in origin[2]..origin[2] + size[2] {
            for y in origin[1]..origin[1] + size[1] {
                for x in origin[0]..origin[0] + size[0] {
                    let e = (((z * dims[1] + y) * dims[0] + x) * channels + channel) as usize;
                    want.extend_from_slice(&le[e * es..(e + 1) * es]);
                }
            }
        }
        prop_assert_eq!(got, want);
    }
}
