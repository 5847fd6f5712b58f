//! Every fixture written by `fixtures/make_fixtures.py` (pynrrd, nibabel, tifffile, zarr,
//! ome-zarr, pydicom) is read through `voxcast_io::open` and compared voxel for voxel with the
//! raw file of the same array. Skips with a notice when `VOXCAST_FIXTURES` is unset;
//! `scripts/ci/io.sh` sets it.

mod common;

use common::{cases, fixtures};
use voxcast_volume::{Endian, RawSource, VolumeSource};

fn read_all(s: &dyn VolumeSource, origin: [u64; 3], size: [u64; 3]) -> Vec<u8> {
    let n = size.iter().product::<u64>() as usize * s.dtype().size();
    let mut out = vec![0u8; n];
    s.read_box(origin, size, &mut out).unwrap();
    out
}

#[test]
fn every_fixture_matches_its_raw_array() {
    let Some(dir) = fixtures() else { return };
    let cases = cases(&dir);
    assert!(!cases.is_empty(), "the manifest lists no fixtures");
    let mut failures = vec![];
    for c in &cases {
        let got = match voxcast_io::open(&c.input, &c.opts) {
            Ok(Some(s)) => s,
            Ok(None) => {
                failures.push(format!("{}: not recognised", c.name));
                continue;
            }
            Err(e) => {
                failures.push(format!("{}: {e}", c.name));
                continue;
            }
        };
        if got.dims() != c.dims || got.dtype() != c.dtype {
            failures.push(format!(
                "{}: {:?} {} but expected {:?} {}",
                c.name,
                got.dims(),
                got.dtype(),
                c.dims,
                c.dtype
            ));
            continue;
        }
        if got
            .spacing()
            .iter()
            .zip(&c.spacing)
            .any(|(a, b)| (a - b).abs() > 1e-5 * b.abs())
        {
            failures.push(format!(
                "{}: spacing {:?}, expected {:?}",
                c.name,
                got.spacing(),
                c.spacing
            ));
        }
        // Issue 21: the orientation and the label flag, as the file's own library states them.
        let kept = got
            .affine()
            .unwrap_or_else(|| voxcast_format::Header::diagonal_affine(got.spacing(), got.origin()));
        let want = c
            .affine
            .unwrap_or_else(|| voxcast_format::Header::diagonal_affine(c.spacing, got.origin()));
        let close = (0..3).all(|r| (0..4).all(|k| (kept[r][k] - want[r][k]).abs() <= 1e-5 * (1.0 + want[r][k].abs())));
        if !close {
            failures.push(format!("{}: affine {kept:?}, expected {want:?}", c.name));
        }
        if got.labels() != c.labels {
            failures.push(format!("{}: labels {}, expected {}", c.name, got.labels(), c.labels));
        }
        let raw = RawSource::open(&c.raw, c.dims, c.dtype, Endian::Little, 0).unwrap();
        // The whole volume, then boxes that cut rows, planes and chunks at odd places.
        let d = c.dims;
        let boxes = [
            ([0, 0, 0], d),
            ([1, 2, 3], [d[0] - 2, d[1] - 3, d[2] - 4]),
            ([d[0] - 1, 0, d[2] / 2], [1, d[1], 1]),
            ([0, d[1] / 2, 0], [d[0], 1, d[2]]),
        ];
        for (o, s) in boxes {
            let (a, b) = (read_all(got.as_ref(), o, s), read_all(&raw, o, s));
            if a != b {
                let vs = c.dtype.size();
                let i = a.chunks(vs).zip(b.chunks(vs)).position(|(x, y)| x != y).unwrap();
                failures.push(format!("{}: box {o:?}+{s:?} differs first at voxel {i}", c.name));
                break;
            }
        }
    }
    eprintln!("{} fixtures checked", cases.len());
    assert!(
        failures.is_empty(),
        "{} of {} fixtures failed:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
}
