//! NIfTI-1 and NIfTI-2: single files (`.nii`, `.nii.gz`) and header/image pairs (`.hdr` +
//! `.img`, optionally gzipped), either byte order. The header is parsed here (not with the
//! `nifti` crate, which reads NIfTI-1 only and accepts non-finite offsets).
//!
//! Axes 1-3 are x, y, z; axis 4 is time (`--time`), axis 5 the vector component (`--channel`);
//! axes 6 and 7 must have size 1. `pixdim[1..3]` is the spacing (absolute value; 0 means unknown
//! and gives 1); the origin is the sform translation if `sform_code > 0`, else the qform offset.
//! The orientation is kept whole: the sform matrix if `sform_code > 0`, else the qform
//! (quaternion, `pixdim`, `qfac`) if `qform_code > 0`, else none (the diagonal of the spacing).
//! Intent code 1002 (`NIFTI_INTENT_LABEL`) marks a label volume.
//! `scl_slope`/`scl_inter` are applied or kept as `--rescale` says (see [`crate::element`]).

use crate::element::{Decode, SrcType};
use crate::error::ImportError;
use crate::region::RegionSource;
use crate::select::{select, Axis, AxisKind};
use crate::{gunzip, limits, ImportOptions};
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use voxcast_volume::{Endian, VolumeSource};

/// The fields of a NIfTI header that Voxcast reads.
#[derive(Debug, Clone, PartialEq)]
pub struct NiftiHeader {
    /// 1 or 2.
    pub version: u8,
    /// Data in the same file as the header (`n+1`/`n+2`), else in a `.img` file.
    pub single_file: bool,
    /// Byte order of the file.
    pub endian: Endian,
    /// `dim[1..=dim[0]]`.
    pub dims: Vec<u64>,
    /// Element type.
    pub src: SrcType,
    /// `pixdim[1..=3]`.
    pub pixdim: [f64; 3],
    /// Byte offset of the data.
    pub vox_offset: u64,
    /// `scl_slope`, `scl_inter`.
    pub scale: (f64, f64),
    /// Position of voxel (0,0,0).
    pub origin: [f64; 3],
    /// Physical step per voxel along each of the three spatial axes (the columns of the sform,
    /// or of the qform's rotation times `pixdim`), when the header gives a transform.
    pub columns: Option<[[f64; 3]; 3]>,
    /// `intent_code`.
    pub intent: i32,
}

/// `intent_code` of a label volume (`NIFTI_INTENT_LABEL`).
pub const INTENT_LABEL: i32 = 1002;

/// The columns of the qform: the rotation of quaternion (b, c, d) times `diag(dx, dy, qfac dz)`
/// (the NIfTI-1 standard's formula; `a` from the unit norm, and b, c, d renormalised when they
/// leave no room for it).
fn qform_columns(q: [f64; 3], pixdim: [f64; 3], qfac: f64) -> [[f64; 3]; 3] {
    let [mut b, mut c, mut d] = q;
    let mut a = 1.0 - (b * b + c * c + d * d);
    if a < 1e-7 {
        let n = (b * b + c * c + d * d).sqrt();
        (b, c, d) = (b / n, c / n, d / n);
        a = 0.0;
    } else {
        a = a.sqrt();
    }
    let r = [
        [
            a * a + b * b - c * c - d * d,
            2.0 * (b * c - a * d),
            2.0 * (b * d + a * c),
        ],
        [
            2.0 * (b * c + a * d),
            a * a + c * c - b * b - d * d,
            2.0 * (c * d - a * b),
        ],
        [
            2.0 * (b * d - a * c),
            2.0 * (c * d + a * b),
            a * a + d * d - c * c - b * b,
        ],
    ];
    let scale = |v: f64| if v > 0.0 { v } else { 1.0 };
    let s = [
        scale(pixdim[0]),
        scale(pixdim[1]),
        scale(pixdim[2]) * if qfac < 0.0 { -1.0 } else { 1.0 },
    ];
    std::array::from_fn(|col| std::array::from_fn(|row| r[row][col] * s[col]))
}

/// Size of the NIfTI-2 header, the larger of the two.
pub const MAX_HEADER: usize = 540;

/// Whether `b` starts like a NIfTI header (either version, either byte order).
pub fn sniff(b: &[u8]) -> bool {
    if b.len() < 4 {
        return false;
    }
    let n = [b[0], b[1], b[2], b[3]];
    let size_ok = |v: i32| v == 348 || v == 540;
    (size_ok(i32::from_le_bytes(n)) || size_ok(i32::from_be_bytes(n)))
        && (b.get(344..347) == Some(b"n+1")
            || b.get(344..347) == Some(b"ni1")
            || b.get(4..7) == Some(b"n+2")
            || b.get(4..7) == Some(b"ni2"))
}

struct Reader<'a> {
    b: &'a [u8],
    e: Endian,
}

impl Reader<'_> {
    fn arr<const N: usize>(&self, o: usize) -> [u8; N] {
        let mut a = [0u8; N];
        a.copy_from_slice(&self.b[o..o + N]);
        if self.e == Endian::Big {
            a.reverse();
        }
        a
    }
    fn i16(&self, o: usize) -> i16 {
        i16::from_le_bytes(self.arr(o))
    }
    fn i32(&self, o: usize) -> i32 {
        i32::from_le_bytes(self.arr(o))
    }
    fn i64(&self, o: usize) -> i64 {
        i64::from_le_bytes(self.arr(o))
    }
    fn f32(&self, o: usize) -> f64 {
        f32::from_le_bytes(self.arr(o)) as f64
    }
    fn f64(&self, o: usize) -> f64 {
        f64::from_le_bytes(self.arr(o))
    }
}

/// Parse a NIfTI-1 or NIfTI-2 header from the start of `b`.
pub fn parse_header(path: &Path, b: &[u8]) -> Result<NiftiHeader, ImportError> {
    let bad = |m: String| ImportError::invalid(path, m);
    if b.len() < 4 {
        return Err(bad(format!("file is {} bytes, too short for a NIfTI header", b.len())));
    }
    let first = [b[0], b[1], b[2], b[3]];
    let (size, endian) = match (i32::from_le_bytes(first), i32::from_be_bytes(first)) {
        (v @ (348 | 540), _) => (v, Endian::Little),
        (_, v @ (348 | 540)) => (v, Endian::Big),
        _ => return Err(bad("not a NIfTI header (sizeof_hdr is neither 348 nor 540)".into())),
    };
    if b.len() < size as usize {
        return Err(bad(format!("header is truncated: {} of {size} bytes", b.len())));
    }
    let r = Reader { b, e: endian };
    let (version, single_file, ndim, dims_raw, datatype, pixdim, vox_offset, scale, origin, columns, intent);
    if size == 348 {
        version = 1;
        single_file = match &b[344..348] {
            b"n+1\0" => true,
            b"ni1\0" => false,
            _ => return Err(bad("NIfTI-1 magic is neither 'n+1' nor 'ni1'".into())),
        };
        ndim = r.i16(40) as i64;
        dims_raw = (1..8).map(|i| r.i16(40 + 2 * i) as i64).collect::<Vec<_>>();
        datatype = r.i16(70) as i32;
        pixdim = [r.f32(80), r.f32(84), r.f32(88)];
        let off = r.f32(108);
        if !off.is_finite() || off < 0.0 || off.fract() != 0.0 || off > 1e15 {
            return Err(bad(format!("vox_offset {off} is not a finite non-negative integer")));
        }
        vox_offset = off as u64;
        scale = (r.f32(112), r.f32(116));
        let (qcode, scode) = (r.i16(252), r.i16(254));
        origin = if scode > 0 {
            [r.f32(280 + 12), r.f32(296 + 12), r.f32(312 + 12)]
        } else if qcode > 0 {
            [r.f32(268), r.f32(272), r.f32(276)]
        } else {
            [0.0; 3]
        };
        columns = if scode > 0 {
            Some(std::array::from_fn(|c| {
                std::array::from_fn(|row| r.f32(280 + 16 * row + 4 * c))
            }))
        } else if qcode > 0 {
            let raw = [r.f32(80), r.f32(84), r.f32(88)].map(f64::abs);
            Some(qform_columns([r.f32(256), r.f32(260), r.f32(264)], raw, r.f32(76)))
        } else {
            None
        };
        intent = r.i16(68) as i32;
    } else {
        version = 2;
        single_file = match &b[4..12] {
            b"n+2\0\r\n\x1a\n" => true,
            b"ni2\0\r\n\x1a\n" => false,
            _ => return Err(bad("NIfTI-2 magic is neither 'n+2' nor 'ni2'".into())),
        };
        datatype = r.i16(12) as i32;
        ndim = r.i64(16);
        dims_raw = (1..8).map(|i| r.i64(16 + 8 * i)).collect();
        pixdim = [r.f64(112), r.f64(120), r.f64(128)];
        let off = r.i64(168);
        if off < 0 {
            return Err(bad(format!("vox_offset {off} is negative")));
        }
        vox_offset = off as u64;
        scale = (r.f64(176), r.f64(184));
        let (qcode, scode) = (r.i32(344), r.i32(348));
        origin = if scode > 0 {
            [r.f64(400 + 24), r.f64(432 + 24), r.f64(464 + 24)]
        } else if qcode > 0 {
            [r.f64(376), r.f64(384), r.f64(392)]
        } else {
            [0.0; 3]
        };
        columns = if scode > 0 {
            Some(std::array::from_fn(|c| {
                std::array::from_fn(|row| r.f64(400 + 32 * row + 8 * c))
            }))
        } else if qcode > 0 {
            let raw = [r.f64(112), r.f64(120), r.f64(128)].map(f64::abs);
            Some(qform_columns([r.f64(352), r.f64(360), r.f64(368)], raw, r.f64(104)))
        } else {
            None
        };
        intent = r.i32(504);
    }
    if !(1..=7).contains(&ndim) {
        return Err(bad(format!("dim[0] = {ndim} is outside 1..7")));
    }
    let dims_raw = &dims_raw[..ndim as usize];
    if let Some(d) = dims_raw.iter().find(|&&d| d < 1) {
        return Err(bad(format!("dimension {d} is not positive")));
    }
    if single_file && vox_offset < size as u64 {
        return Err(bad(format!(
            "vox_offset {vox_offset} lies inside the {size}-byte header"
        )));
    }
    let src = match datatype {
        2 => SrcType::U8,
        4 => SrcType::I16,
        8 => SrcType::I32,
        16 => SrcType::F32,
        64 => SrcType::F64,
        256 => SrcType::I8,
        512 => SrcType::U16,
        768 => SrcType::U32,
        1024 => SrcType::I64,
        1280 => SrcType::U64,
        other => {
            return Err(ImportError::unsupported(
                path,
                format!("NIfTI datatype {other} (complex, RGB or unknown)"),
            ))
        }
    };
    let mut sp = [1.0; 3];
    for (k, p) in pixdim.iter().enumerate() {
        if !p.is_finite() {
            return Err(bad(format!("pixdim[{}] = {p} is not finite", k + 1)));
        }
        if *p != 0.0 {
            sp[k] = p.abs();
        }
    }
    if origin.iter().any(|o| !o.is_finite()) {
        return Err(bad(format!("origin {origin:?} is not finite")));
    }
    Ok(NiftiHeader {
        version,
        single_file,
        endian,
        dims: dims_raw.iter().map(|&d| d as u64).collect(),
        src,
        pixdim: sp,
        vox_offset,
        scale,
        origin,
        // A transform with a non-finite entry is dropped (the origin check above still applies).
        columns: columns.filter(|m: &[[f64; 3]; 3]| m.iter().flatten().all(|v| v.is_finite())),
        intent,
    })
}

fn is_gz(path: &Path) -> Result<bool, ImportError> {
    let mut m = [0u8; 2];
    let f = File::open(path).map_err(ImportError::io(path))?;
    let n = (&f).take(2).read(&mut m).map_err(ImportError::io(path))?;
    Ok(n == 2 && m == [0x1f, 0x8b])
}

/// Read the first `n` bytes of `path`, through gzip when it is compressed.
fn head(path: &Path, n: usize, gz: bool) -> Result<Vec<u8>, ImportError> {
    let f = File::open(path).map_err(ImportError::io(path))?;
    let mut out = vec![];
    let r: Box<dyn Read> = if gz {
        Box::new(flate2::read::MultiGzDecoder::new(BufReader::new(f)))
    } else {
        Box::new(f)
    };
    r.take(n as u64)
        .read_to_end(&mut out)
        .map_err(|e| ImportError::invalid(path, format!("reading the header: {e}")))?;
    Ok(out)
}

/// The `.img` file beside a `.hdr` header.
fn image_path(path: &Path) -> Result<PathBuf, ImportError> {
    let s = path.to_string_lossy();
    for (h, i) in [(".hdr.gz", ".img.gz"), (".hdr", ".img"), (".HDR", ".IMG")] {
        if let Some(stem) = s.strip_suffix(h) {
            return Ok(PathBuf::from(format!("{stem}{i}")));
        }
    }
    Err(ImportError::invalid(
        path,
        "a header-only NIfTI ('ni1'/'ni2') must be named .hdr, beside its .img",
    ))
}

/// Open a NIfTI file as a source.
pub fn open(path: &Path, opts: &ImportOptions) -> Result<Box<dyn VolumeSource>, ImportError> {
    let gz = is_gz(path)?;
    let h = parse_header(path, &head(path, MAX_HEADER, gz)?)?;
    let mut axes: Vec<Axis> = h
        .dims
        .iter()
        .map(|&size| Axis {
            size,
            kind: AxisKind::Other,
        })
        .collect();
    for (i, a) in axes.iter_mut().enumerate() {
        a.kind = match i {
            0..=2 => AxisKind::Space,
            3 => AxisKind::Time,
            4 => AxisKind::Channel,
            _ => AxisKind::Other,
        };
    }
    let sel = select(path, &axes, opts)?;
    let spacing = sel.axes.map(|a| a.map(|i| h.pixdim[i]).unwrap_or(1.0));
    limits::check_spacing(path, spacing, h.origin)?;
    let decode = Decode::new(h.src, h.endian, Some(h.scale), opts.rescale, None)
        .map_err(|e| ImportError::unsupported(path, e.0))?;
    let total = h
        .dims
        .iter()
        .try_fold(h.src.size() as u64, |a, &d| a.checked_mul(d))
        .ok_or_else(|| ImportError::invalid(path, "data size overflows 64 bits"))?;
    let data_path = if h.single_file {
        path.to_path_buf()
    } else {
        image_path(path)?
    };
    let data_gz = if h.single_file { gz } else { is_gz(&data_path)? };
    let affine = h
        .columns
        .and_then(|m| crate::oriented(&m.map(Some), h.origin, sel.axes));
    let labels = h.intent == INTENT_LABEL;
    let mut layout = sel.layout;
    if data_gz {
        let f = File::open(&data_path).map_err(ImportError::io(&data_path))?;
        let r = flate2::read::MultiGzDecoder::new(BufReader::with_capacity(gunzip::READ_BUFFER, f));
        if layout.forward() && opts.reads_forward(layout.dims, decode.out) {
            layout.offset = h.vox_offset;
            let src = RegionSource::forward(Box::new(r), &data_path, layout, decode, spacing, h.origin)?;
            return Ok(Box::new(src.with_orientation(affine, labels)));
        }
        let tmp = gunzip::to_temp(&data_path, r, h.vox_offset, total, opts)?;
        return Ok(Box::new(
            RegionSource::new(tmp, &data_path, layout, decode, spacing, h.origin)?.with_orientation(affine, labels),
        ));
    }
    layout.offset = h.vox_offset;
    let f = File::open(&data_path).map_err(ImportError::io(&data_path))?;
    Ok(Box::new(
        RegionSource::new(f, &data_path, layout, decode, spacing, h.origin)?.with_orientation(affine, labels),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A minimal little-endian NIfTI-1 header.
    fn n1(dims: &[i16], datatype: i16, vox_offset: f32) -> Vec<u8> {
        let mut b = vec![0u8; 352];
        b[0..4].copy_from_slice(&348i32.to_le_bytes());
        b[40..42].copy_from_slice(&(dims.len() as i16).to_le_bytes());
        for (i, d) in dims.iter().enumerate() {
            b[42 + 2 * i..44 + 2 * i].copy_from_slice(&d.to_le_bytes());
        }
        b[70..72].copy_from_slice(&datatype.to_le_bytes());
        for k in 0..3 {
            b[80 + 4 * k..84 + 4 * k].copy_from_slice(&(k as f32 + 1.0).to_le_bytes());
        }
        b[108..112].copy_from_slice(&vox_offset.to_le_bytes());
        b[344..348].copy_from_slice(b"n+1\0");
        b
    }

    #[test]
    fn parses_a_nifti1_header() {
        let h = parse_header(Path::new("t"), &n1(&[4, 5, 6], 512, 352.0)).unwrap();
        assert_eq!(
            (h.version, h.dims.clone(), h.src, h.vox_offset),
            (1, vec![4, 5, 6], SrcType::U16, 352)
        );
        assert_eq!(h.pixdim, [1.0, 2.0, 3.0]);
        assert!(sniff(&n1(&[4, 5, 6], 512, 352.0)));
    }

    #[test]
    fn hostile_headers_are_rejected() {
        let p = Path::new("t");
        for (b, what) in [
            (n1(&[4, -5, 6], 2, 352.0), "not positive"),
            (n1(&[4, 0, 6], 2, 352.0), "not positive"),
            (n1(&[4, 5, 6], 2, f32::NAN), "vox_offset"),
            (n1(&[4, 5, 6], 2, f32::INFINITY), "vox_offset"),
            (n1(&[4, 5, 6], 2, 10.0), "inside"),
            (n1(&[4, 5, 6], 32, 352.0), "datatype 32"),
            (n1(&[4, 5, 6, 1, 1, 1, 1, 1], 2, 352.0), "dim[0]"),
            (n1(&[4, 5, 6], 2, 352.0)[..200].to_vec(), "truncated"),
        ] {
            let e = parse_header(p, &b).unwrap_err().to_string();
            assert!(e.contains(what), "{what}: {e}");
        }
        let mut nan_pixdim = n1(&[4, 5, 6], 2, 352.0);
        nan_pixdim[84..88].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(parse_header(p, &nan_pixdim).unwrap_err().to_string().contains("pixdim"));
    }
}
