//! DICOM series: a folder of single-frame DICOM Part 10 files (one slice each) with uncompressed
//! pixel data, in the Implicit VR Little Endian, Explicit VR Little Endian or Explicit VR Big
//! Endian transfer syntaxes. Compressed syntaxes (JPEG, JPEG-LS, JPEG 2000, RLE, deflate) are
//! refused with an error naming the syntax. The parser is written here: it reads only the header
//! elements Voxcast needs, skips the rest (nested sequences included, to a depth of 16) by
//! seeking, and never holds more than a few bytes of any value.
//!
//! Slices are ordered by their position along the slice normal (ImagePositionPatient projected
//! on the cross product of ImageOrientationPatient's row and column directions); without
//! positions by InstanceNumber. Spacing: PixelSpacing (row spacing = y, column spacing = x) and
//! the distance between consecutive slice positions (it must be uniform within 1 %), else
//! SpacingBetweenSlices or SliceThickness. RescaleSlope/RescaleIntercept are applied or kept as
//! `--rescale` says; with BitsStored < BitsAllocated the stored range picks the output type (CT's
//! 12 stored bits with intercept -1024 give i16). Multi-frame files and colour images are not read.

use crate::element::{Decode, SrcType};
use crate::error::ImportError;
use crate::{limits, ImportOptions};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use voxcast_format::DType;
use voxcast_volume::{Endian, VolumeError, VolumeSource};

/// Whether `b` starts like a DICOM Part 10 file (a 128-byte preamble, then `DICM`).
pub fn sniff(b: &[u8]) -> bool {
    b.get(128..132) == Some(b"DICM")
}

/// The header fields of one slice that Voxcast reads.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SliceHeader {
    /// Transfer syntax UID.
    pub transfer_syntax: String,
    /// Series Instance UID.
    pub series: String,
    /// Rows (y) and columns (x).
    pub rows: u16,
    /// Columns (x).
    pub cols: u16,
    /// Bits allocated per sample.
    pub bits_allocated: u16,
    /// Bits stored per sample.
    pub bits_stored: u16,
    /// 1 = signed.
    pub pixel_representation: u16,
    /// Samples per pixel.
    pub samples: u16,
    /// Number of frames (1 when absent).
    pub frames: u64,
    /// Photometric interpretation.
    pub photometric: String,
    /// (row spacing, column spacing).
    pub pixel_spacing: Option<[f64; 2]>,
    /// Slice thickness.
    pub thickness: Option<f64>,
    /// Spacing between slices.
    pub spacing_between: Option<f64>,
    /// Image position (patient).
    pub position: Option<[f64; 3]>,
    /// Image orientation (patient): row direction, then column direction.
    pub orientation: Option<[f64; 6]>,
    /// Instance number.
    pub instance: Option<i64>,
    /// Rescale slope and intercept.
    pub rescale: (f64, f64),
    /// Byte offset and length of the pixel data.
    pub pixel_data: (u64, u64),
    /// Byte order of the data set.
    pub endian: Endian,
}

const MAX_DEPTH: u32 = 16;

/// Name of a transfer syntax, for messages.
fn syntax_name(uid: &str) -> &'static str {
    match uid {
        "1.2.840.10008.1.2" => "Implicit VR Little Endian",
        "1.2.840.10008.1.2.1" => "Explicit VR Little Endian",
        "1.2.840.10008.1.2.2" => "Explicit VR Big Endian",
        "1.2.840.10008.1.2.1.99" => "Deflated Explicit VR Little Endian",
        "1.2.840.10008.1.2.5" => "RLE Lossless",
        u if u.starts_with("1.2.840.10008.1.2.4.5") || u == "1.2.840.10008.1.2.4.70" => "JPEG",
        u if u.starts_with("1.2.840.10008.1.2.4.8") => "JPEG-LS",
        u if u.starts_with("1.2.840.10008.1.2.4.9") => "JPEG 2000",
        u if u.starts_with("1.2.840.10008.1.2.4.10") => "MPEG",
        u if u.starts_with("1.2.840.10008.1.2.4.20") => "HTJ2K",
        _ => "unknown",
    }
}

struct Parser<'a, R: Read + Seek> {
    r: R,
    path: &'a Path,
    pos: u64,
    len: u64,
    explicit: bool,
    endian: Endian,
}

impl<R: Read + Seek> Parser<'_, R> {
    fn bad(&self, m: impl Into<String>) -> ImportError {
        ImportError::invalid(self.path, m)
    }
    fn bytes<const N: usize>(&mut self) -> Result<[u8; N], ImportError> {
        let mut b = [0u8; N];
        self.r
            .read_exact(&mut b)
            .map_err(|_| self.bad(format!("truncated at byte {}", self.pos)))?;
        self.pos += N as u64;
        Ok(b)
    }
    fn u16(&mut self) -> Result<u16, ImportError> {
        let b = self.bytes::<2>()?;
        Ok(match self.endian {
            Endian::Little => u16::from_le_bytes(b),
            Endian::Big => u16::from_be_bytes(b),
        })
    }
    fn u32(&mut self) -> Result<u32, ImportError> {
        let b = self.bytes::<4>()?;
        Ok(match self.endian {
            Endian::Little => u32::from_le_bytes(b),
            Endian::Big => u32::from_be_bytes(b),
        })
    }
    fn skip(&mut self, n: u64) -> Result<(), ImportError> {
        let to = self.pos.checked_add(n).filter(|&t| t <= self.len).ok_or_else(|| {
            self.bad(format!(
                "an element of {n} bytes at byte {} runs past the end of the file",
                self.pos
            ))
        })?;
        self.r.seek(SeekFrom::Start(to)).map_err(ImportError::io(self.path))?;
        self.pos = to;
        Ok(())
    }
    fn value(&mut self, n: u32) -> Result<Vec<u8>, ImportError> {
        if n > 4096 {
            return Err(self.bad(format!("a header value of {n} bytes is too long")));
        }
        let mut b = vec![0u8; n as usize];
        self.r
            .read_exact(&mut b)
            .map_err(|_| self.bad("truncated header value"))?;
        self.pos += n as u64;
        Ok(b)
    }
    /// Read one element header: (group, element, VR, length).
    fn element(&mut self) -> Result<(u16, u16, [u8; 2], u32), ImportError> {
        let g = self.u16()?;
        let e = self.u16()?;
        if g == 0xFFFE || !self.explicit {
            return Ok((g, e, *b"UN", self.u32()?));
        }
        let vr = self.bytes::<2>()?;
        let long = matches!(
            &vr,
            b"OB" | b"OD" | b"OF" | b"OL" | b"OV" | b"OW" | b"SQ" | b"SV" | b"UC" | b"UN" | b"UR" | b"UT" | b"UV"
        );
        let len = if long {
            self.bytes::<2>()?;
            self.u32()?
        } else {
            self.u16()? as u32
        };
        Ok((g, e, vr, len))
    }
    /// Skip a sequence of undefined length (items until the sequence delimiter).
    fn skip_undefined(&mut self, depth: u32) -> Result<(), ImportError> {
        if depth > MAX_DEPTH {
            return Err(self.bad(format!("sequences nested deeper than {MAX_DEPTH}")));
        }
        loop {
            let (g, e, _, len) = self.element()?;
            match (g, e) {
                (0xFFFE, 0xE0DD) => return Ok(()),
                (0xFFFE, 0xE000) if len == u32::MAX => self.skip_item(depth + 1)?,
                (0xFFFE, 0xE000) => self.skip(len as u64)?,
                _ => return Err(self.bad(format!("unexpected element ({g:04X},{e:04X}) inside a sequence"))),
            }
        }
    }
    /// Skip an item of undefined length (elements until the item delimiter).
    fn skip_item(&mut self, depth: u32) -> Result<(), ImportError> {
        if depth > MAX_DEPTH {
            return Err(self.bad(format!("sequences nested deeper than {MAX_DEPTH}")));
        }
        loop {
            let (g, e, _, len) = self.element()?;
            if (g, e) == (0xFFFE, 0xE00D) {
                return Ok(());
            }
            if len == u32::MAX {
                self.skip_undefined(depth + 1)?;
            } else {
                self.skip(len as u64)?;
            }
        }
    }
}

fn text(v: &[u8]) -> String {
    String::from_utf8_lossy(v)
        .trim_matches(|c: char| c == '\0' || c.is_whitespace())
        .to_string()
}

fn numbers(path: &Path, what: &str, v: &[u8]) -> Result<Vec<f64>, ImportError> {
    let t = text(v);
    let nums = t
        .split('\\')
        .map(|s| s.trim().parse::<f64>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|_| ImportError::invalid(path, format!("{what} '{t}' is not a list of numbers")))?;
    if nums.iter().any(|x| !x.is_finite()) {
        return Err(ImportError::invalid(path, format!("{what} '{t}' is not finite")));
    }
    Ok(nums)
}

fn fixed<const N: usize>(path: &Path, what: &str, v: &[u8]) -> Result<[f64; N], ImportError> {
    let n = numbers(path, what, v)?;
    n.try_into()
        .map_err(|n: Vec<f64>| ImportError::invalid(path, format!("{what} has {} values, not {N}", n.len())))
}

/// Parse the header of one DICOM file up to its pixel data.
pub fn parse_slice(path: &Path) -> Result<SliceHeader, ImportError> {
    let f = File::open(path).map_err(ImportError::io(path))?;
    let len = f.metadata().map_err(ImportError::io(path))?.len();
    let mut p = Parser {
        r: BufReader::new(f),
        path,
        pos: 0,
        len,
        explicit: true,
        endian: Endian::Little,
    };
    let pre = p.bytes::<132>()?;
    if !sniff(&pre) {
        return Err(p.bad("not a DICOM file (no DICM signature at byte 128)"));
    }
    let mut h = SliceHeader {
        frames: 1,
        samples: 1,
        rescale: (1.0, 0.0),
        ..Default::default()
    };
    // File meta information: group 0002, always Explicit VR Little Endian.
    let mut ts = None;
    loop {
        let save = p.pos;
        let (g, e, _, l) = p.element()?;
        if g != 0x0002 {
            p.r.seek(SeekFrom::Start(save)).map_err(ImportError::io(path))?;
            p.pos = save;
            break;
        }
        if l == u32::MAX {
            return Err(p.bad("undefined length in the file meta information"));
        }
        if e == 0x0010 {
            ts = Some(text(&p.value(l)?));
        } else {
            p.skip(l as u64)?;
        }
    }
    let ts = ts.ok_or_else(|| p.bad("no TransferSyntaxUID in the file meta information"))?;
    match ts.as_str() {
        "1.2.840.10008.1.2" => p.explicit = false,
        "1.2.840.10008.1.2.1" => {}
        "1.2.840.10008.1.2.2" => p.endian = Endian::Big,
        other => {
            return Err(ImportError::unsupported(
                path,
                format!(
                    "DICOM transfer syntax {other} ({}); uncompressed Implicit/Explicit VR syntaxes are read (decompress with e.g. 'gdcmconv --raw')",
                    syntax_name(other)
                ),
            ))
        }
    }
    h.endian = p.endian;
    h.transfer_syntax = ts;
    loop {
        if p.pos >= len {
            return Err(p.bad("no pixel data"));
        }
        let (g, e, _, l) = p.element()?;
        if (g, e) == (0x7FE0, 0x0010) {
            if l == u32::MAX {
                return Err(ImportError::unsupported(path, "encapsulated (compressed) pixel data"));
            }
            h.pixel_data = (p.pos, l as u64);
            break;
        }
        if l == u32::MAX {
            p.skip_undefined(0)?;
            continue;
        }
        let wanted = matches!(
            (g, e),
            (0x0018, 0x0050 | 0x0088)
                | (0x0020, 0x000E | 0x0013 | 0x0032 | 0x0037)
                | (
                    0x0028,
                    0x0002 | 0x0004 | 0x0008 | 0x0010 | 0x0011 | 0x0030 | 0x0100 | 0x0101 | 0x0103 | 0x1052 | 0x1053
                )
        );
        if !wanted {
            p.skip(l as u64)?;
            continue;
        }
        let v = p.value(l)?;
        let us = |v: &[u8]| -> Result<u16, ImportError> {
            let b: [u8; 2] = v
                .get(..2)
                .and_then(|s| s.try_into().ok())
                .ok_or_else(|| ImportError::invalid(path, format!("({g:04X},{e:04X}) is not a 16-bit value")))?;
            Ok(match h.endian {
                Endian::Little => u16::from_le_bytes(b),
                Endian::Big => u16::from_be_bytes(b),
            })
        };
        match (g, e) {
            (0x0018, 0x0050) => h.thickness = numbers(path, "SliceThickness", &v)?.first().copied(),
            (0x0018, 0x0088) => h.spacing_between = numbers(path, "SpacingBetweenSlices", &v)?.first().copied(),
            (0x0020, 0x000E) => h.series = text(&v),
            (0x0020, 0x0013) => h.instance = text(&v).parse().ok(),
            (0x0020, 0x0032) => h.position = Some(fixed(path, "ImagePositionPatient", &v)?),
            (0x0020, 0x0037) => h.orientation = Some(fixed(path, "ImageOrientationPatient", &v)?),
            (0x0028, 0x0002) => h.samples = us(&v)?,
            (0x0028, 0x0004) => h.photometric = text(&v),
            (0x0028, 0x0008) => {
                h.frames = text(&v)
                    .parse()
                    .map_err(|_| p.bad("NumberOfFrames is not an integer"))?
            }
            (0x0028, 0x0010) => h.rows = us(&v)?,
            (0x0028, 0x0011) => h.cols = us(&v)?,
            (0x0028, 0x0030) => h.pixel_spacing = Some(fixed(path, "PixelSpacing", &v)?),
            (0x0028, 0x0100) => h.bits_allocated = us(&v)?,
            (0x0028, 0x0101) => h.bits_stored = us(&v)?,
            (0x0028, 0x0103) => h.pixel_representation = us(&v)?,
            (0x0028, 0x1052) => h.rescale.1 = numbers(path, "RescaleIntercept", &v)?.first().copied().unwrap_or(0.0),
            (0x0028, 0x1053) => h.rescale.0 = numbers(path, "RescaleSlope", &v)?.first().copied().unwrap_or(1.0),
            _ => {}
        }
    }
    if h.rows == 0 || h.cols == 0 {
        return Err(p.bad("Rows or Columns missing or zero"));
    }
    if h.samples != 1 || !(h.photometric.is_empty() || h.photometric.starts_with("MONOCHROME")) {
        return Err(ImportError::unsupported(
            path,
            format!("DICOM colour images ({} samples, {})", h.samples, h.photometric),
        ));
    }
    if h.frames != 1 {
        return Err(ImportError::unsupported(
            path,
            format!("multi-frame DICOM ({} frames)", h.frames),
        ));
    }
    Ok(h)
}

/// One slice of the series.
struct Slice {
    path: PathBuf,
    offset: u64,
    decode: Decode,
}

/// A DICOM series as a [`VolumeSource`]: positioned reads into each slice's pixel data.
pub struct DicomSource {
    slices: Vec<Slice>,
    dims: [u64; 3],
    src: SrcType,
    out: DType,
    spacing: [f64; 3],
    origin: [f64; 3],
    affine: Option<[[f64; 4]; 3]>,
}

impl VolumeSource for DicomSource {
    fn dims(&self) -> [u64; 3] {
        self.dims
    }
    fn dtype(&self) -> DType {
        self.out
    }
    fn spacing(&self) -> [f64; 3] {
        self.spacing
    }
    fn origin(&self) -> [f64; 3] {
        self.origin
    }
    fn affine(&self) -> Option<[[f64; 4]; 3]> {
        self.affine
    }
    fn input_bytes(&self) -> u64 {
        self.dims.iter().product::<u64>() * self.src.size() as u64
    }
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        let d = self.dims;
        if (0..3).any(|a| size[a] == 0 || origin[a].checked_add(size[a]).is_none_or(|e| e > d[a])) {
            return Err(VolumeError::Invalid(format!(
                "box {origin:?}+{size:?} is outside {d:?}"
            )));
        }
        let es = self.src.size() as u64;
        let nx = size[0] as usize;
        let row = nx * self.out.size();
        let mut buf = vec![0u8; nx * es as usize];
        let mut dst = out.chunks_exact_mut(row);
        for z in origin[2]..origin[2] + size[2] {
            let s = &self.slices[z as usize];
            let f = File::open(&s.path).map_err(|source| VolumeError::Io {
                path: s.path.clone(),
                source,
            })?;
            for y in origin[1]..origin[1] + size[1] {
                let off = s.offset + (y * d[0] + origin[0]) * es;
                f.read_exact_at(&mut buf, off).map_err(|source| VolumeError::Io {
                    path: s.path.clone(),
                    source,
                })?;
                let o = dst
                    .next()
                    .ok_or_else(|| VolumeError::Invalid("output buffer too small".into()))?;
                s.decode.run(&buf, 1, nx, o);
            }
        }
        Ok(())
    }
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Open a DICOM series: a folder, or one file of it (its folder is read).
pub fn open(path: &Path, opts: &ImportOptions) -> Result<Box<dyn VolumeSource>, ImportError> {
    let dir = if path.is_dir() {
        path.to_path_buf()
    } else {
        path.parent().unwrap_or(Path::new(".")).to_path_buf()
    };
    if opts.time.is_some() || opts.channel.is_some() {
        return Err(ImportError::options(&dir, "a DICOM series has no time or channel axis"));
    }
    let mut files = vec![];
    for e in std::fs::read_dir(&dir).map_err(ImportError::io(&dir))? {
        let e = e.map_err(ImportError::io(&dir))?;
        if !e.file_type().map_err(ImportError::io(&dir))?.is_file() {
            continue;
        }
        let mut head = [0u8; 132];
        let f = File::open(e.path()).map_err(ImportError::io(&e.path()))?;
        if f.read_exact_at(&mut head, 0).is_ok() && sniff(&head) {
            files.push(e.path());
        }
        if files.len() > limits::MAX_SERIES_FILES {
            return Err(ImportError::limit(
                &dir,
                format!("more than {} files", limits::MAX_SERIES_FILES),
            ));
        }
    }
    if files.is_empty() {
        return Err(ImportError::invalid(&dir, "folder holds no DICOM files"));
    }
    let mut slices = files
        .into_iter()
        .map(|f| parse_slice(&f).map(|h| (f, h)))
        .collect::<Result<Vec<_>, _>>()?;
    let first = slices[0].1.clone();
    let mut series: Vec<&str> = slices.iter().map(|(_, h)| h.series.as_str()).collect();
    series.sort_unstable();
    series.dedup();
    if series.len() > 1 {
        return Err(ImportError::options(
            &dir,
            format!(
                "folder holds {} series ({}): put each series in its own folder",
                series.len(),
                series.join(", ")
            ),
        ));
    }
    for (f, h) in &slices {
        if (h.rows, h.cols, h.bits_allocated, h.pixel_representation, h.endian)
            != (
                first.rows,
                first.cols,
                first.bits_allocated,
                first.pixel_representation,
                first.endian,
            )
        {
            return Err(ImportError::invalid(
                f,
                "slice differs from the first in size, bits or byte order",
            ));
        }
    }
    let src = match (first.bits_allocated, first.pixel_representation) {
        (8, 0) => SrcType::U8,
        (8, _) => SrcType::I8,
        (16, 0) => SrcType::U16,
        (16, _) => SrcType::I16,
        (32, 0) => SrcType::U32,
        (32, _) => SrcType::I32,
        (b, _) => return Err(ImportError::unsupported(&slices[0].0, format!("BitsAllocated {b}"))),
    };
    let (w, h) = (first.cols as u64, first.rows as u64);
    let need = w * h * src.size() as u64;
    for (f, s) in &slices {
        if s.pixel_data.1 < need {
            return Err(ImportError::invalid(
                f,
                format!(
                    "pixel data is {} bytes but {w}x{h} {} needs {need}",
                    s.pixel_data.1,
                    src.name()
                ),
            ));
        }
    }
    // Order by position along the slice normal; by instance number without positions.
    let normal = first.orientation.map(|o| cross([o[0], o[1], o[2]], [o[3], o[4], o[5]]));
    let key = |s: &SliceHeader| -> Option<f64> {
        let (p, n) = (s.position?, normal?);
        Some((0..3).map(|i| p[i] * n[i]).sum())
    };
    let positioned = slices.iter().all(|(_, s)| key(s).is_some());
    let mut zs = vec![];
    if positioned {
        slices.sort_by(|a, b| key(&a.1).unwrap_or(0.0).total_cmp(&key(&b.1).unwrap_or(0.0)));
        zs = slices.iter().map(|(_, s)| key(s).unwrap_or(0.0)).collect();
    } else {
        // Without positions the order comes from InstanceNumber alone: every slice needs one,
        // and no two may share it (file order would be a guess).
        if slices.len() > 1 {
            let mut seen = std::collections::HashSet::new();
            for (_, s) in &slices {
                match s.instance {
                    None => {
                        return Err(ImportError::invalid(
                            &dir,
                            "slices have no ImagePositionPatient and one has no InstanceNumber: their order is unknown",
                        ))
                    }
                    Some(n) if !seen.insert(n) => {
                        return Err(ImportError::invalid(
                            &dir,
                            format!("slices have no ImagePositionPatient and two share InstanceNumber {n}: their order is unknown"),
                        ))
                    }
                    Some(_) => {}
                }
            }
        }
        slices.sort_by_key(|(_, s)| s.instance.unwrap_or(0));
    }
    let mut dz = first.spacing_between.or(first.thickness).unwrap_or(1.0).abs();
    if zs.len() > 1 {
        let gaps: Vec<f64> = zs.windows(2).map(|w| w[1] - w[0]).collect();
        let (lo, hi) = gaps
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), &g| (a.min(g), b.max(g)));
        if lo <= 1e-6 * hi.abs().max(1.0) {
            return Err(ImportError::invalid(&dir, "two slices lie at the same position"));
        }
        if hi - lo > 0.01 * lo {
            return Err(ImportError::unsupported(
                &dir,
                format!("slice spacing varies from {lo} to {hi} (missing slices?)"),
            ));
        }
        dz = (zs[zs.len() - 1] - zs[0]) / (zs.len() - 1) as f64;
    }
    let [sy, sx] = first.pixel_spacing.unwrap_or([1.0, 1.0]).map(f64::abs);
    let spacing = [sx, sy, dz];
    let origin = slices[0].1.position.unwrap_or([0.0; 3]);
    limits::check_spacing(&dir, spacing, origin)?;
    // The orientation: x along the row direction, y along the column direction (each times its
    // pixel spacing), z the step from one slice position to the next (which keeps a gantry
    // tilt's shear), or the normal times the slice spacing for a single slice.
    let affine = first.orientation.and_then(|o| {
        let z = match (
            slices.first().and_then(|s| s.1.position),
            slices.last().and_then(|s| s.1.position),
        ) {
            (Some(a), Some(b)) if slices.len() > 1 => {
                std::array::from_fn(|i| (b[i] - a[i]) / (slices.len() - 1) as f64)
            }
            _ => {
                let n = cross([o[0], o[1], o[2]], [o[3], o[4], o[5]]);
                n.map(|v| v * dz)
            }
        };
        let columns = [
            Some([o[0] * sx, o[1] * sx, o[2] * sx]),
            Some([o[3] * sy, o[4] * sy, o[5] * sy]),
            Some(z),
        ];
        crate::oriented(&columns, origin, [Some(0), Some(1), Some(2)])
    });
    let stored_range = (first.bits_stored > 0 && first.bits_stored < first.bits_allocated).then(|| {
        let b = first.bits_stored as i32;
        if first.pixel_representation == 0 {
            (0.0, 2f64.powi(b) - 1.0)
        } else {
            (-(2f64.powi(b - 1)), 2f64.powi(b - 1) - 1.0)
        }
    });
    let mk = |s: &SliceHeader| {
        Decode::new(src, s.endian, Some(s.rescale), opts.rescale, stored_range)
            .map_err(|e| ImportError::unsupported(&dir, e.0))
    };
    let mut decodes = slices.iter().map(|(_, s)| mk(s)).collect::<Result<Vec<_>, _>>()?;
    let out = decodes[0].out;
    if decodes.iter().any(|d| d.out != out) {
        // Slopes differ between slices: scale every slice to f32.
        for d in &mut decodes {
            d.out = DType::F32;
        }
    }
    let out = decodes[0].out;
    let dims = [w, h, slices.len() as u64];
    limits::check_dims(&dir, dims)?;
    Ok(Box::new(DicomSource {
        slices: slices
            .into_iter()
            .zip(decodes)
            .map(|((path, s), decode)| Slice {
                path,
                offset: s.pixel_data.0,
                decode,
            })
            .collect(),
        dims,
        src,
        out,
        spacing,
        origin,
        affine,
    }))
}
