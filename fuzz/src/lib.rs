//! The fuzz targets' bodies, one function per target: the `fuzz_targets/` binaries call them
//! under libFuzzer (`scripts/fuzz.sh`), and `tests/replay.rs` replays every corpus and crash
//! file through them on stable. Any error is fine; a panic, a hang or a huge allocation is a bug.

use std::path::Path;
use voxcast_io::{Format, ImportOptions};

/// Every target, by the name of its binary and corpus folder.
pub const TARGETS: &[(&str, fn(&[u8]))] = &[
    ("nrrd", nrrd),
    ("nifti", nifti),
    ("tiff", tiff),
    ("zarr", zarr),
    ("dicom", dicom),
    ("meta", meta),
    ("protocol", protocol),
    ("tf", tf),
];

/// Open `input` with the format forced and read a few voxels.
fn import(format: Format, dir: &Path, input: &Path) {
    let opts = ImportOptions {
        format: Some(format),
        temp_dir: Some(dir.to_path_buf()),
        max_temp_bytes: 16 << 20,
        ..Default::default()
    };
    if let Ok(Some(src)) = voxcast_io::open(input, &opts) {
        let d = src.dims();
        let size = [d[0].min(3), d[1].min(3), d[2].min(3)];
        let mut out = vec![0u8; size.iter().product::<u64>() as usize * src.dtype().size()];
        let _ = src.read_box([0; 3], size, &mut out);
    }
}

fn one_file(format: Format, name: &str, data: &[u8]) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    std::fs::write(&path, data).unwrap();
    import(format, dir.path(), &path);
}

/// The NRRD reader: the input is one file.
pub fn nrrd(data: &[u8]) {
    one_file(Format::Nrrd, "a.nrrd", data);
}

/// The NIfTI reader: the input is one file.
pub fn nifti(data: &[u8]) {
    one_file(Format::Nifti, "a.nii", data);
}

/// The TIFF reader: the input is one file.
pub fn tiff(data: &[u8]) {
    one_file(Format::Tiff, "a.tif", data);
}

/// The Zarr reader: the input is split at the first NUL into the root `zarr.json` (or `.zattrs`
/// when it starts with 'v2') and the array's `zarr.json`; then at the second NUL, the rest is
/// the bytes of chunk 0 (64 zero bytes when there is no second NUL).
pub fn zarr(data: &[u8]) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("s.zarr");
    std::fs::create_dir_all(root.join("0/c/0/0")).unwrap();
    let split = |d: &[u8]| -> (Vec<u8>, Option<Vec<u8>>) {
        match d.iter().position(|&c| c == 0) {
            Some(i) => (d[..i].to_vec(), Some(d[i + 1..].to_vec())),
            None => (d.to_vec(), None),
        }
    };
    let (a, rest) = split(data);
    let (b, chunk) = match rest {
        Some(r) => split(&r),
        None => (Vec::new(), None),
    };
    let chunk = chunk.unwrap_or_else(|| vec![0u8; 64]);
    if a.starts_with(b"v2") {
        std::fs::write(root.join(".zattrs"), &a[2..]).unwrap();
        std::fs::write(root.join(".zgroup"), br#"{"zarr_format":2}"#).unwrap();
        std::fs::write(root.join("0/.zarray"), &b).unwrap();
        std::fs::write(root.join("0/0.0.0"), &chunk).unwrap();
    } else {
        std::fs::write(root.join("zarr.json"), &a).unwrap();
        std::fs::write(root.join("0/zarr.json"), &b).unwrap();
    }
    std::fs::write(root.join("0/c/0/0/0"), &chunk).unwrap();
    import(Format::Zarr, dir.path(), &root);
}

/// The DICOM reader: one file of a series, given the DICM signature.
pub fn dicom(data: &[u8]) {
    let dir = tempfile::tempdir().unwrap();
    let series = dir.path().join("series");
    std::fs::create_dir(&series).unwrap();
    let mut file = vec![0u8; 128];
    file.extend_from_slice(b"DICM");
    file.extend_from_slice(data);
    std::fs::write(series.join("IM1"), file).unwrap();
    import(Format::Dicom, dir.path(), &series);
}

/// A dataset's metadata file (header and octree), decoded the way `TreeVolume::open` does.
pub fn meta(data: &[u8]) {
    use voxcast_format::{Header, HEADER_BYTES};
    if let Ok((header, geometry)) = Header::decode(data) {
        if data.len() as u64 == header.meta_bytes(&geometry) {
            let _ = header.decode_octree(&geometry, &data[HEADER_BYTES..]);
        }
    }
}

/// One WebSocket message of the viewer's protocol.
pub fn protocol(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let levels = 1 + data.first().map_or(0, |b| (*b % 8) as usize);
        let channels = 1 + data.get(1).map_or(0, |b| (*b % 4) as u32);
        let _ = voxcast_view::protocol::parse_message(text, levels, channels);
    }
}

/// The transfer-function parsers (the thesis's text format and ParaView JSON), and the
/// viewer's point exchange format.
pub fn tf(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = voxcast_render::TransferFunction::parse_text(text);
        let _ = voxcast_render::TransferFunction::parse_paraview(text);
        if let Ok(p) = serde_json::from_str::<voxcast_view::protocol::TfPoints>(text) {
            let _ = p.to_tf();
        }
    }
}
