//! Issue 21 item 1: inputs with a channel axis, written by the ecosystem's own libraries
//! (`fixtures/make_fixtures.py`: pynrrd vectors, nibabel dim-5 vectors, tifffile RGB, OME-Zarr
//! `c`), keep every channel: `channel_count` reads the axis, and the multichannel dataset's
//! channel c equals, voxel for voxel, what the writer stored in it. Skips without
//! `VOXCAST_FIXTURES`.

// Only `fixtures` is used here; the manifest reader serves the single-channel tests.
#[allow(dead_code)]
mod common;

use common::fixtures;
use voxcast_format::{DType, Voxel};
use voxcast_io::{ImportOptions, RescaleMode};
use voxcast_volume::convert::{convert_channels, ConvertOptions, NoProgress};
use voxcast_volume::{Access, TreeVolume, VolumeSource};

fn level0<T: Voxel>(t: &TreeVolume) -> Vec<f32> {
    let d = t.header().dims;
    let mut out = Vec::new();
    for z in 0..d[2] {
        for y in 0..d[1] {
            for x in 0..d[0] {
                out.push(t.sample::<T>(0, [x as f32, y as f32, z as f32]));
            }
        }
    }
    out
}

fn raw<T: Voxel>(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(T::DTYPE.size())
        .map(|b| T::from_le_slice(b).to_f64() as f32)
        .collect()
}

fn compare(t: &TreeVolume, bytes: &[u8]) -> bool {
    let (a, b) = match t.header().dtype {
        DType::U8 => (level0::<u8>(t), raw::<u8>(bytes)),
        DType::I8 => (level0::<i8>(t), raw::<i8>(bytes)),
        DType::U16 => (level0::<u16>(t), raw::<u16>(bytes)),
        DType::I16 => (level0::<i16>(t), raw::<i16>(bytes)),
        DType::U32 => (level0::<u32>(t), raw::<u32>(bytes)),
        DType::F32 => (level0::<f32>(t), raw::<f32>(bytes)),
    };
    a.len() == b.len() && a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits())
}

#[test]
fn every_channel_of_a_multichannel_input_is_kept() {
    let Some(dir) = fixtures() else { return };
    let text = std::fs::read_to_string(dir.join("channels.json")).expect("channels.json");
    let cases: serde_json::Value = serde_json::from_str(&text).unwrap();
    let cases = cases.as_array().unwrap();
    assert!(cases.len() >= 4, "{} multichannel fixtures", cases.len());
    let tmp = tempfile::tempdir().unwrap();
    let opts = ConvertOptions {
        brick: 16,
        threads: Some(2),
        ..Default::default()
    };
    let mut failures = vec![];
    for (i, c) in cases.iter().enumerate() {
        let name = c["name"].as_str().unwrap();
        let input = dir.join(c["input"].as_str().unwrap());
        let raws: Vec<_> = c["raws"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| dir.join(r.as_str().unwrap()))
            .collect();
        let base = ImportOptions {
            time: c["options"]["time"].as_u64(),
            rescale: RescaleMode::Apply,
            ..Default::default()
        };
        match voxcast_io::channel_count(&input, &base) {
            Ok(n) if n == raws.len() as u64 => {}
            other => {
                failures.push(format!("{name}: channel_count {other:?}, expected {}", raws.len()));
                continue;
            }
        }
        let sources: Vec<Box<dyn VolumeSource>> = (0..raws.len() as u64)
            .map(|ch| {
                let o = ImportOptions {
                    channel: Some(ch),
                    ..base.clone()
                };
                voxcast_io::open(&input, &o).unwrap().unwrap()
            })
            .collect();
        let refs: Vec<&dyn VolumeSource> = sources.iter().map(|s| s.as_ref()).collect();
        let out = tmp.path().join(format!("{i}.vxc"));
        if let Err(e) = convert_channels(&refs, &out, &opts, &NoProgress) {
            failures.push(format!("{name}: {e}"));
            continue;
        }
        let chans = TreeVolume::open_channels(&out, Access::Mmap).unwrap();
        assert_eq!(chans.len(), raws.len(), "{name}");
        for (ch, (t, r)) in chans.iter().zip(&raws).enumerate() {
            if !compare(t, &std::fs::read(r).unwrap()) {
                failures.push(format!("{name}: channel {ch} differs from what the writer stored"));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
