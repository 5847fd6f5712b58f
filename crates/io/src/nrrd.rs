//! NRRD (teem's "nearly raw raster data"): attached (`.nrrd`) and detached (`.nhdr` + data file)
//! headers, raw and gzip encodings, either endianness, `spacings` or `space directions`.
//!
//! Axes are taken in file order (the first, fastest axis is x); `space directions` give the
//! spacing as the length of each axis vector, and in a 3D space the vectors are kept as the
//! dataset's affine (with `space origin`). A non-spatial axis
//! (`kinds` other than domain/space/time, or a `none` direction) is a channel axis chosen with
//! `--channel`; a `time` axis is chosen with `--time`. Data files must be relative paths without
//! `..`; `LIST` and formatted multi-file data are not supported.

use crate::element::{Decode, SrcType};
use crate::error::ImportError;
use crate::region::RegionSource;
use crate::select::{select, Axis, AxisKind};
use crate::{gunzip, limits, ImportOptions};
use std::fs::File;
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom};
use std::path::{Component, Path, PathBuf};
use voxcast_volume::{Endian, VolumeSource};

/// The fields of a NRRD header that Voxcast reads.
#[derive(Debug, Clone, PartialEq)]
pub struct NrrdHeader {
    /// Element type.
    pub src: SrcType,
    /// Sizes, fastest axis first.
    pub sizes: Vec<u64>,
    /// Encoding is gzip (else raw).
    pub gzip: bool,
    /// Byte order.
    pub endian: Endian,
    /// Detached data file, as written.
    pub data_file: Option<String>,
    /// Lines to skip at the start of the data file.
    pub line_skip: u64,
    /// Bytes to skip (after the lines; -1 = the data is at the end of a raw file).
    pub byte_skip: i64,
    /// Per axis: spacing (from `space directions` or `spacings`), `None` when not given.
    pub spacing: Vec<Option<f64>>,
    /// `space origin`, when given.
    pub origin: Option<Vec<f64>>,
    /// Per axis: its `space directions` vector when the space is 3D, `None` otherwise.
    pub directions: Vec<Option<[f64; 3]>>,
    /// Axis meanings.
    pub kinds: Vec<AxisKind>,
    /// Bytes of the header including its blank line (where attached data starts).
    pub header_len: u64,
}

fn parse_type(path: &Path, t: &str) -> Result<SrcType, ImportError> {
    let t = t.trim().to_ascii_lowercase();
    Ok(match t.as_str() {
        "signed char" | "int8" | "int8_t" => SrcType::I8,
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => SrcType::U8,
        "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => SrcType::I16,
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => SrcType::U16,
        "int" | "signed int" | "int32" | "int32_t" => SrcType::I32,
        "uint" | "unsigned int" | "uint32" | "uint32_t" => SrcType::U32,
        "longlong"
        | "long long"
        | "long long int"
        | "signed long long"
        | "signed long long int"
        | "int64"
        | "int64_t" => SrcType::I64,
        "ulonglong" | "unsigned long long" | "unsigned long long int" | "uint64" | "uint64_t" => SrcType::U64,
        "float" => SrcType::F32,
        "double" => SrcType::F64,
        other => return Err(ImportError::unsupported(path, format!("NRRD type '{other}'"))),
    })
}

/// Parse `(a,b,c)` into numbers; `none` gives `None`.
fn parse_vector(path: &Path, s: &str) -> Result<Option<Vec<f64>>, ImportError> {
    let s = s.trim();
    if s.eq_ignore_ascii_case("none") {
        return Ok(None);
    }
    let inner = s
        .strip_prefix('(')
        .and_then(|r| r.strip_suffix(')'))
        .ok_or_else(|| ImportError::invalid(path, format!("malformed vector '{s}'")))?;
    let v = inner
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|_| ImportError::invalid(path, format!("malformed vector '{s}'")))?;
    if v.is_empty() || v.len() > 16 || v.iter().any(|x| !x.is_finite()) {
        return Err(ImportError::invalid(
            path,
            format!("vector '{s}' is empty or not finite"),
        ));
    }
    Ok(Some(v))
}

/// Split a `space directions` value into its per-axis vectors (`(..)` or `none`).
fn split_vectors(s: &str) -> Vec<&str> {
    let mut out = vec![];
    let mut rest = s.trim();
    while !rest.is_empty() {
        if rest.starts_with('(') {
            let end = rest.find(')').map(|e| e + 1).unwrap_or(rest.len());
            out.push(&rest[..end]);
            rest = rest[end..].trim_start();
        } else {
            let end = rest.find(char::is_whitespace).unwrap_or(rest.len());
            out.push(&rest[..end]);
            rest = rest[end..].trim_start();
        }
    }
    out
}

/// Parse a NRRD header from the start of `bytes` (at most [`limits::MAX_HEADER_BYTES`]).
/// `complete` says `bytes` is the whole file (a detached header need not end in a blank line).
pub fn parse_header(path: &Path, bytes: &[u8], complete: bool) -> Result<NrrdHeader, ImportError> {
    let bad = |m: String| ImportError::invalid(path, m);
    if !bytes.starts_with(b"NRRD000") {
        return Err(bad("not a NRRD file (no NRRD000x magic)".into()));
    }
    let mut pos = 0usize;
    let mut lines = vec![];
    let mut ended = false;
    while pos < bytes.len() {
        let Some(nl) = bytes[pos..].iter().position(|&b| b == b'\n') else {
            if complete {
                lines.push(&bytes[pos..]);
                pos = bytes.len();
            }
            break;
        };
        let mut line = &bytes[pos..pos + nl];
        pos += nl + 1;
        if line.last() == Some(&b'\r') {
            line = &line[..line.len() - 1];
        }
        if line.is_empty() {
            ended = true;
            break;
        }
        lines.push(line);
    }
    if !ended && !complete {
        return Err(bad(format!(
            "header has no blank line within its first {} bytes",
            bytes.len()
        )));
    }
    let mut dimension = None;
    let mut fields = std::collections::HashMap::new();
    for line in lines.iter().skip(1) {
        let line = std::str::from_utf8(line).map_err(|_| bad("header line is not text".into()))?;
        // Control characters (NUL included) are never echoed into a message: refuse the line.
        if line.chars().any(|c| c.is_control() && c != '\t') {
            return Err(bad(
                "header line is not text (it holds a NUL or control character)".into()
            ));
        }
        if line.starts_with('#') || line.contains(":=") {
            continue;
        }
        let Some((k, v)) = line.split_once(": ") else {
            return Err(bad(format!(
                "malformed header line '{}'",
                line.chars().take(80).collect::<String>()
            )));
        };
        let key = k.trim().to_ascii_lowercase().replace(' ', "");
        if key == "dimension" {
            let d: i64 = v
                .trim()
                .parse()
                .map_err(|_| bad(format!("dimension '{v}' is not a number")))?;
            if !(1..=16).contains(&d) {
                return Err(bad(format!("dimension {d} is outside 1..16")));
            }
            dimension = Some(d as usize);
        }
        fields.insert(key, v.trim().to_string());
    }
    let dim = dimension.ok_or_else(|| bad("header has no 'dimension'".into()))?;
    let get = |k: &str| fields.get(k).map(String::as_str);
    let src = parse_type(path, get("type").ok_or_else(|| bad("header has no 'type'".into()))?)?;
    let sizes_s = get("sizes").ok_or_else(|| bad("header has no 'sizes'".into()))?;
    let sizes = sizes_s
        .split_whitespace()
        .map(|s| {
            s.parse::<i64>()
                .map_err(|_| bad(format!("size '{s}' is not an integer")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    if sizes.len() != dim {
        return Err(bad(format!(
            "'sizes' has {} entries but dimension is {dim}",
            sizes.len()
        )));
    }
    if let Some(s) = sizes.iter().find(|&&s| s <= 0) {
        return Err(bad(format!("size {s} is not positive")));
    }
    let sizes: Vec<u64> = sizes.into_iter().map(|s| s as u64).collect();
    let encoding = get("encoding")
        .ok_or_else(|| bad("header has no 'encoding'".into()))?
        .to_ascii_lowercase();
    let gzip = match encoding.as_str() {
        "raw" => false,
        "gzip" | "gz" => true,
        other => {
            return Err(ImportError::unsupported(
                path,
                format!("NRRD encoding '{other}' (raw and gzip are read)"),
            ))
        }
    };
    let endian = match get("endian").map(str::to_ascii_lowercase).as_deref() {
        Some("little") => Endian::Little,
        Some("big") => Endian::Big,
        None if src.size() == 1 => Endian::Little,
        None => return Err(bad("header has no 'endian' for a multi-byte type".into())),
        Some(e) => return Err(bad(format!("endian '{e}' is neither little nor big"))),
    };
    let data_file = get("datafile").map(str::to_string);
    let parse_u = |k: &str| -> Result<i64, ImportError> {
        match get(k) {
            None => Ok(0),
            Some(v) => v
                .parse::<i64>()
                .map_err(|_| bad(format!("'{k}' value '{v}' is not an integer"))),
        }
    };
    let line_skip = parse_u("lineskip")?;
    let byte_skip = parse_u("byteskip")?;
    if line_skip < 0 || byte_skip < -1 {
        return Err(bad("negative 'line skip' or 'byte skip'".into()));
    }
    let mut spacing = vec![None; dim];
    let mut directions = vec![None; dim];
    let mut kinds = vec![AxisKind::Space; dim];
    let mut has_dirs = false;
    if let Some(k) = get("kinds") {
        let ks: Vec<&str> = k.split_whitespace().collect();
        if ks.len() != dim {
            return Err(bad(format!("'kinds' has {} entries but dimension is {dim}", ks.len())));
        }
        for (i, k) in ks.iter().enumerate() {
            kinds[i] = match k.to_ascii_lowercase().as_str() {
                "domain" | "space" | "none" | "???" => AxisKind::Space,
                "time" => AxisKind::Time,
                _ => AxisKind::Channel,
            };
        }
    }
    if let Some(d) = get("spacedirections") {
        let vs = split_vectors(d);
        if vs.len() != dim {
            return Err(bad(format!(
                "'space directions' has {} entries but dimension is {dim}",
                vs.len()
            )));
        }
        for (i, v) in vs.iter().enumerate() {
            match parse_vector(path, v)? {
                Some(v) => {
                    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
                    if !(n.is_finite() && n > 0.0) {
                        return Err(bad(format!("space direction {i} has length {n}")));
                    }
                    spacing[i] = Some(n);
                    if let [x, y, z] = v[..] {
                        directions[i] = Some([x, y, z]);
                    }
                    has_dirs = true;
                }
                None if kinds[i] == AxisKind::Space && get("kinds").is_none() => kinds[i] = AxisKind::Channel,
                None => {}
            }
        }
    }
    if !has_dirs {
        if let Some(s) = get("spacings") {
            let ss: Vec<&str> = s.split_whitespace().collect();
            if ss.len() != dim {
                return Err(bad(format!(
                    "'spacings' has {} entries but dimension is {dim}",
                    ss.len()
                )));
            }
            for (i, s) in ss.iter().enumerate() {
                let v: f64 = s.parse().map_err(|_| bad(format!("spacing '{s}' is not a number")))?;
                if v.is_nan() && kinds[i] != AxisKind::Space {
                    continue;
                }
                if !v.is_finite() || v == 0.0 {
                    return Err(bad(format!("spacing {v} of axis {i} is not finite and non-zero")));
                }
                spacing[i] = Some(v.abs());
            }
        }
    }
    let origin = match get("spaceorigin") {
        Some(o) => parse_vector(path, o)?,
        None => None,
    };
    Ok(NrrdHeader {
        src,
        sizes,
        gzip,
        endian,
        data_file,
        line_skip: line_skip as u64,
        byte_skip,
        spacing,
        origin,
        directions,
        kinds,
        header_len: pos as u64,
    })
}

/// Resolve a detached data file against the header's folder, refusing absolute paths and `..`.
fn data_path(path: &Path, name: &str) -> Result<PathBuf, ImportError> {
    if name.eq_ignore_ascii_case("LIST") || name.contains('%') || name.contains(' ') {
        return Err(ImportError::unsupported(path, format!("multi-file NRRD data '{name}'")));
    }
    let p = Path::new(name);
    if p.components()
        .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(ImportError::invalid(
            path,
            format!("data file '{name}' must be a relative path inside the header's folder"),
        ));
    }
    Ok(path.parent().unwrap_or(Path::new(".")).join(p))
}

/// Byte offset just past `lines` newlines from `start`.
fn skip_lines(path: &Path, file: &File, start: u64, lines: u64) -> Result<u64, ImportError> {
    let mut r = BufReader::new(file);
    r.seek(SeekFrom::Start(start)).map_err(ImportError::io(path))?;
    let mut pos = start;
    let mut buf = vec![];
    for _ in 0..lines {
        buf.clear();
        let n = (&mut r)
            .take(limits::MAX_HEADER_BYTES)
            .read_until(b'\n', &mut buf)
            .map_err(ImportError::io(path))?;
        if n == 0 || buf.last() != Some(&b'\n') {
            return Err(ImportError::invalid(path, "data ends inside 'line skip' lines"));
        }
        pos += n as u64;
    }
    Ok(pos)
}

/// Open a NRRD file (attached or detached) as a source.
pub fn open(path: &Path, opts: &ImportOptions) -> Result<Box<dyn VolumeSource>, ImportError> {
    let mut head = vec![];
    let file = File::open(path).map_err(ImportError::io(path))?;
    let total = file.metadata().map_err(ImportError::io(path))?.len();
    (&file)
        .take(limits::MAX_HEADER_BYTES)
        .read_to_end(&mut head)
        .map_err(ImportError::io(path))?;
    let h = parse_header(path, &head, total <= limits::MAX_HEADER_BYTES)?;
    let axes: Vec<Axis> = h
        .sizes
        .iter()
        .zip(&h.kinds)
        .map(|(&size, &kind)| Axis { size, kind })
        .collect();
    let sel = select(path, &axes, opts)?;
    let spacing = sel.axes.map(|a| a.and_then(|i| h.spacing[i]).unwrap_or(1.0));
    let mut origin = [0.0; 3];
    if let Some(o) = &h.origin {
        for (k, v) in o.iter().take(3).enumerate() {
            origin[k] = *v;
        }
    }
    limits::check_spacing(path, spacing, origin)?;
    let affine = crate::oriented(&h.directions, origin, sel.axes);
    let decode =
        Decode::new(h.src, h.endian, None, opts.rescale, None).map_err(|e| ImportError::unsupported(path, e.0))?;
    let es = h.src.size() as u64;
    let total_elems = h
        .sizes
        .iter()
        .try_fold(1u64, |a, &s| a.checked_mul(s))
        .and_then(|n| n.checked_mul(es))
        .ok_or_else(|| ImportError::invalid(path, "data size overflows 64 bits"))?;
    let (data_path, data_start) = match &h.data_file {
        Some(name) => (data_path(path, name)?, 0),
        None => (path.to_path_buf(), h.header_len),
    };
    let data = if h.data_file.is_some() {
        File::open(&data_path).map_err(ImportError::io(&data_path))?
    } else {
        file
    };
    let data_len = data.metadata().map_err(ImportError::io(&data_path))?.len();
    let start = skip_lines(&data_path, &data, data_start, h.line_skip)?;
    let mut layout = sel.layout;
    if !h.gzip {
        layout.offset = if h.byte_skip == -1 {
            data_len.checked_sub(total_elems).ok_or_else(|| {
                ImportError::invalid(
                    &data_path,
                    format!("file is {data_len} bytes, shorter than its {total_elems} data bytes"),
                )
            })?
        } else {
            start + h.byte_skip as u64
        };
        let src = RegionSource::new(data, &data_path, layout, decode, spacing, origin)?.with_orientation(affine, false);
        return Ok(Box::new(src));
    }
    if h.byte_skip == -1 {
        return Err(ImportError::unsupported(path, "'byte skip: -1' with gzip encoding"));
    }
    let mut raw = BufReader::with_capacity(gunzip::READ_BUFFER, data);
    raw.seek(SeekFrom::Start(start)).map_err(ImportError::io(&data_path))?;
    let gz = flate2::bufread::MultiGzDecoder::new(raw);
    if layout.forward() && opts.reads_forward(layout.dims, decode.out) {
        layout.offset = h.byte_skip as u64;
        let src = RegionSource::forward(Box::new(gz), &data_path, layout, decode, spacing, origin)?;
        return Ok(Box::new(src.with_orientation(affine, false)));
    }
    let tmp = gunzip::to_temp(&data_path, gz, h.byte_skip as u64, total_elems, opts)?;
    Ok(Box::new(
        RegionSource::new(tmp, &data_path, layout, decode, spacing, origin)?.with_orientation(affine, false),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<NrrdHeader, ImportError> {
        // Test headers end in a blank line or are refused as incomplete.
        parse_header(Path::new("t.nrrd"), s.as_bytes(), false)
    }

    #[test]
    fn reads_the_fields_voxcast_needs() {
        let text = "NRRD0004\n# c\ntype: short\ndimension: 3\nsizes: 4 5 6\nendian: big\nencoding: gzip\n\
             space: left-posterior-superior\nspace directions: (0,0.5,0) (2,0,0) (0,0,3)\nspace origin: (1,2,3)\n\ndata";
        let h = parse(text).unwrap();
        assert_eq!(h.src, SrcType::I16);
        assert_eq!(h.sizes, vec![4, 5, 6]);
        assert!(h.gzip);
        assert_eq!(h.endian, Endian::Big);
        assert_eq!(h.spacing, vec![Some(0.5), Some(2.0), Some(3.0)]);
        assert_eq!(h.origin, Some(vec![1.0, 2.0, 3.0]));
        assert_eq!(h.header_len as usize, text.len() - "data".len());
    }

    #[test]
    fn none_direction_marks_a_channel_axis() {
        let h = parse(
            "NRRD0005\ntype: uchar\ndimension: 4\nsizes: 3 4 5 6\nencoding: raw\n\
             space directions: none (1,0,0) (0,1,0) (0,0,1)\n\n",
        )
        .unwrap();
        assert_eq!(h.kinds[0], AxisKind::Channel);
        assert_eq!(h.kinds[1], AxisKind::Space);
    }

    #[test]
    fn hostile_headers_are_rejected() {
        for (text, what) in [
            (
                "NRRD0004\ntype: short\ndimension: 3\nsizes: 4 -5 6\nendian: little\nencoding: raw\n\n",
                "not positive",
            ),
            (
                "NRRD0004\ntype: short\ndimension: 3\nsizes: 4 0 6\nendian: little\nencoding: raw\n\n",
                "not positive",
            ),
            (
                "NRRD0004\ntype: short\ndimension: 3\nsizes: 4 5\nendian: little\nencoding: raw\n\n",
                "entries",
            ),
            (
                "NRRD0004\ntype: short\ndimension: 99\nsizes: 4\nendian: little\nencoding: raw\n\n",
                "outside",
            ),
            (
                "NRRD0004\ntype: short\ndimension: 3\nsizes: 4 5 6\nencoding: raw\n\n",
                "endian",
            ),
            (
                "NRRD0004\ntype: block\ndimension: 3\nsizes: 4 5 6\nencoding: raw\n\n",
                "block",
            ),
            (
                "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 5 6\nencoding: bzip2\n\n",
                "bzip2",
            ),
            (
                "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 5 6\nencoding: raw\nspacings: 1 nan 1\n\n",
                "spacing",
            ),
            (
                "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 5 6\nencoding: raw\nspacings: 1 inf 1\n\n",
                "spacing",
            ),
            (
                "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 5 6\nencoding: raw\n",
                "blank line",
            ),
            (
                "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 5 6\nencoding: raw\nspace origin: (nan,0,0)\n\n",
                "finite",
            ),
        ] {
            let e = parse(text).unwrap_err().to_string();
            assert!(e.contains(what), "{text:?}: {e}");
        }
    }

    #[test]
    fn data_files_stay_inside_the_folder() {
        let p = Path::new("/d/a.nhdr");
        assert_eq!(data_path(p, "a.raw").unwrap(), Path::new("/d/a.raw"));
        assert!(data_path(p, "../etc/passwd").is_err());
        assert!(data_path(p, "/etc/passwd").is_err());
        assert!(data_path(p, "LIST").is_err());
    }

    /// Issue 22 item 9: NUL and control bytes of a header line are not echoed into the message.
    #[test]
    fn control_bytes_of_a_header_are_not_echoed() {
        for line in [&b"type: uint8\0\0evil"[..], b"bogus\0line", b"sizes: 1 1\x1b[2J"] {
            let mut h = b"NRRD0004\n".to_vec();
            h.extend_from_slice(line);
            h.extend_from_slice(b"\n\n");
            let err = parse_header(Path::new("x.nrrd"), &h, true).unwrap_err().to_string();
            assert!(!err.chars().any(|c| c.is_control()), "{err:?}");
            assert!(err.contains("control character"), "{err:?}");
        }
    }
}
