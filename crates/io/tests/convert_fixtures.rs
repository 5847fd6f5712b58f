//! Each fixture converted through `voxcast_volume::convert` gives the same dataset as the raw
//! conversion of the same array: equal headers (dims, type, spacing), equal octrees (ranges,
//! checksums, flags; offsets may differ) and equal level-0 samples. Skips without
//! `VOXCAST_FIXTURES`.

mod common;

use common::{cases, fixtures};
use voxcast_format::{DType, Voxel};
use voxcast_volume::convert::{convert, ConvertOptions, NoProgress};
use voxcast_volume::{Endian, RawSource, TreeVolume, VolumeSource};

fn all_samples<T: Voxel>(t: &TreeVolume) -> Vec<u32> {
    let d = t.header().dims;
    let mut out = Vec::with_capacity(d.iter().product::<u64>() as usize);
    for z in 0..d[2] {
        for y in 0..d[1] {
            for x in 0..d[0] {
                out.push(t.sample::<T>(0, [x as f32, y as f32, z as f32]).to_bits());
            }
        }
    }
    out
}

fn samples(t: &TreeVolume) -> Vec<u32> {
    match t.header().dtype {
        DType::U8 => all_samples::<u8>(t),
        DType::I8 => all_samples::<i8>(t),
        DType::U16 => all_samples::<u16>(t),
        DType::I16 => all_samples::<i16>(t),
        DType::U32 => all_samples::<u32>(t),
        DType::F32 => all_samples::<f32>(t),
    }
}

#[test]
fn converted_fixtures_equal_converted_raw() {
    let Some(dir) = fixtures() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let opts = ConvertOptions {
        brick: 16,
        threads: Some(2),
        ..Default::default()
    };
    let mut failures = vec![];
    let mut forward = 0;
    let cases = cases(&dir);
    for (i, c) in cases.iter().enumerate() {
        let src = match voxcast_io::open(&c.input, &c.opts) {
            Ok(Some(s)) => s,
            other => {
                failures.push(format!(
                    "{}: cannot open: {:?}",
                    c.name,
                    other.err().map(|e| e.to_string())
                ));
                continue;
            }
        };
        let raw = RawSource::open(&c.raw, c.dims, c.dtype, Endian::Little, 0)
            .unwrap()
            .with_spacing(src.spacing());
        let (a, b) = (
            tmp.path().join(format!("{i}-import")),
            tmp.path().join(format!("{i}-raw")),
        );
        if let Err(e) = convert(src.as_ref(), &a, &opts, &NoProgress) {
            failures.push(format!("{}: converting the import: {e}", c.name));
            continue;
        }
        // A label file converts as labels; the raw copy is told so (issue 21).
        let raw_opts = ConvertOptions {
            labels: c.labels,
            ..opts.clone()
        };
        convert(&raw as &dyn VolumeSource, &b, &raw_opts, &NoProgress).unwrap();
        let (ta, tb) = (TreeVolume::open(&a).unwrap(), TreeVolume::open(&b).unwrap());
        let (ha, hb) = (ta.header(), tb.header());
        // The importer's affine survives into the dataset (issue 21).
        if let Some(want) = c.affine {
            let close =
                (0..3).all(|r| (0..4).all(|k| (ha.affine[r][k] - want[r][k]).abs() <= 1e-5 * (1.0 + want[r][k].abs())));
            if !close {
                failures.push(format!("{}: dataset affine {:?}, expected {want:?}", c.name, ha.affine));
            }
        }
        if ha.labels != c.labels {
            failures.push(format!(
                "{}: dataset labels {}, expected {}",
                c.name, ha.labels, c.labels
            ));
        }
        if (ha.dims, ha.dtype, ha.spacing) != (hb.dims, hb.dtype, hb.spacing) {
            failures.push(format!(
                "{}: headers differ: {:?} vs {:?}",
                c.name,
                (ha.dims, ha.dtype),
                (hb.dims, hb.dtype)
            ));
            continue;
        }
        if ha
            .spacing
            .iter()
            .zip(&c.spacing)
            .any(|(x, y)| (x - y).abs() > 1e-5 * y.abs())
        {
            failures.push(format!(
                "{}: dataset spacing {:?}, expected {:?}",
                c.name, ha.spacing, c.spacing
            ));
        }
        let key = |n: &voxcast_format::Node| {
            (
                n.range_min.to_bits(),
                n.range_max.to_bits(),
                n.brick_min.to_bits(),
                n.brick_max.to_bits(),
                n.crc,
                n.flags,
            )
        };
        if ta.iter_nodes().map(key).ne(tb.iter_nodes().map(key)) {
            failures.push(format!("{}: octrees differ", c.name));
            continue;
        }
        // Real scans are large: their octree checksums already cover every stored voxel.
        if c.dims.iter().product::<u64>() <= 1 << 20 && samples(&ta) != samples(&tb) {
            failures.push(format!("{}: level-0 samples differ", c.name));
        }
        match forward_gives_the_same_dataset(c, &opts, &a, &tmp.path().join(format!("{i}-forward"))) {
            Ok(read) => forward += read as usize,
            Err(e) => failures.push(format!("{}: {e}", c.name)),
        }
    }
    eprintln!(
        "{} fixtures converted, {forward} of them also read forward",
        cases.len()
    );
    assert!(forward > 0 || cases.is_empty(), "no fixture was read forward");
    assert!(
        failures.is_empty(),
        "{} failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// An input that needs a temporary copy (a gzip NRRD or NIfTI: a one-byte cap on the copy
/// refuses it), opened for a converter that reads in order, is read as it decompresses:
/// sequential, no copy at all under the same cap, and the dataset byte for byte the one
/// converted through the copy (`via_copy`). Other inputs are left as they are.
fn forward_gives_the_same_dataset(
    c: &common::Case,
    opts: &ConvertOptions,
    via_copy: &std::path::Path,
    out: &std::path::Path,
) -> Result<bool, String> {
    let copy = voxcast_io::ImportOptions {
        max_temp_bytes: 1,
        ..c.opts.clone()
    };
    match voxcast_io::open(&c.input, &copy) {
        Err(e) if e.to_string().contains("temporary space") => {}
        _ => return Ok(false),
    }
    let forward = voxcast_io::ImportOptions {
        forward: Some(voxcast_io::SlabBudget {
            brick: opts.brick,
            budget: opts.memory_budget,
        }),
        ..copy
    };
    let src = match voxcast_io::open(&c.input, &forward) {
        Ok(Some(s)) => s,
        other => return Err(format!("read forward: {:?}", other.err().map(|e| e.to_string()))),
    };
    if !src.sequential() {
        return Err("read forward, but not sequential".into());
    }
    convert(src.as_ref(), out, opts, &NoProgress).map_err(|e| format!("converting as read forward: {e}"))?;
    for f in ["data.vxd", "meta.vxm"] {
        if std::fs::read(out.join(f)).ok() != std::fs::read(via_copy.join(f)).ok() {
            return Err(format!(
                "read forward: {f} differs from the conversion through the copy"
            ));
        }
    }
    // A budget too small for whole slabs keeps the copy (refused here by the cap).
    let small = voxcast_io::ImportOptions {
        forward: Some(voxcast_io::SlabBudget {
            brick: opts.brick,
            budget: 1,
        }),
        ..forward
    };
    match voxcast_io::open(&c.input, &small) {
        Err(e) if e.to_string().contains("temporary space") => Ok(true),
        other => Err(format!(
            "slabs over the budget must keep the copy: {:?}",
            other.map(|s| s.is_some())
        )),
    }
}
