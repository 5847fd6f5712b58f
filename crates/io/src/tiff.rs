//! TIFF: one multi-page file (classic or BigTIFF; page k is slice z = k) or a folder of
//! single-page files in natural sort order (`slice2.tif` before `slice10.tif`). 8-, 16- and
//! 32-bit integers and 32/64-bit floats, any compression the `tiff` crate decodes, strips or tiles.
//! Multi-sample pixels (RGB, multiband) need `--channel`.
//!
//! Pages are decoded whole, one at a time, so memory is one page (capped at
//! [`limits::MAX_DECODED_UNIT`]) plus the converter's slab; the source reports
//! `sequential() == true` so the converter reads whole z-slabs in increasing z and each page is
//! decoded once. Spacing is not read from TIFF tags (they rarely hold a z spacing): it is 1.

use crate::element::{Decode, SrcType};
use crate::error::{to_volume, ImportError};
use crate::select::{select, Axis, AxisKind};
use crate::{limits, ImportOptions};
use std::cmp::Ordering;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use tiff::decoder::{Decoder, DecodingResult, Limits};
use voxcast_format::DType;
use voxcast_volume::{Endian, VolumeError, VolumeSource};

type Dec = Decoder<BufReader<File>>;

/// Whether `b` starts with a TIFF or BigTIFF signature.
pub fn sniff(b: &[u8]) -> bool {
    matches!(b.get(..4), Some(b"II*\0" | b"MM\0*" | b"II+\0" | b"MM\0+"))
}

/// Compare file names the way people count: digit runs by value.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    fn runs(s: &str) -> Vec<(bool, &str)> {
        let mut out = vec![];
        let mut start = 0;
        let bytes = s.as_bytes();
        for i in 1..=bytes.len() {
            if i == bytes.len() || bytes[i].is_ascii_digit() != bytes[start].is_ascii_digit() {
                out.push((bytes[start].is_ascii_digit(), &s[start..i]));
                start = i;
            }
        }
        out
    }
    let (ra, rb) = (runs(a), runs(b));
    for (x, y) in ra.iter().zip(&rb) {
        let o = match (x.0, y.0) {
            (true, true) => {
                let (tx, ty) = (x.1.trim_start_matches('0'), y.1.trim_start_matches('0'));
                tx.len()
                    .cmp(&ty.len())
                    .then_with(|| tx.cmp(ty))
                    .then_with(|| x.1.len().cmp(&y.1.len()))
            }
            _ => x.1.cmp(y.1),
        };
        if o != Ordering::Equal {
            return o;
        }
    }
    ra.len().cmp(&rb.len())
}

fn open_decoder(path: &Path) -> Result<Dec, ImportError> {
    let f = File::open(path).map_err(ImportError::io(path))?;
    let mut lim = Limits::default();
    lim.decoding_buffer_size = limits::MAX_DECODED_UNIT as usize;
    Decoder::new(BufReader::new(f))
        .map(|d| d.with_limits(lim))
        .map_err(|e| ImportError::invalid(path, format!("TIFF: {e}")))
}

/// What one page holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct PageInfo {
    width: u32,
    height: u32,
    samples: u16,
}

fn page_info(path: &Path, d: &mut Dec) -> Result<PageInfo, ImportError> {
    let terr = |e: tiff::TiffError| ImportError::invalid(path, format!("TIFF: {e}"));
    let (width, height) = d.dimensions().map_err(terr)?;
    use tiff::ColorType as C;
    let (bits, samples) = match d.colortype().map_err(terr)? {
        C::Gray(b) => (b, 1),
        C::GrayA(b) => (b, 2),
        C::RGB(b) => (b, 3),
        C::RGBA(b) => (b, 4),
        C::Multiband { bit_depth, num_samples } => (bit_depth, num_samples),
        other => return Err(ImportError::unsupported(path, format!("TIFF colour type {other:?}"))),
    };
    if !matches!(bits, 8 | 16 | 32 | 64) {
        return Err(ImportError::unsupported(
            path,
            format!("TIFF with {bits}-bit samples (8, 16, 32, 64 are read)"),
        ));
    }
    if width == 0 || height == 0 || samples == 0 {
        return Err(ImportError::invalid(path, "TIFF page with no pixels"));
    }
    // Checked: 2^32 x 2^32 x 65535 samples x 8 bytes overflows 64 bits (found by fuzzing).
    let bytes = [height as u64, samples as u64, bits as u64 / 8]
        .iter()
        .try_fold(width as u64, |a, &b| a.checked_mul(b))
        .unwrap_or(u64::MAX);
    if bytes > limits::MAX_DECODED_UNIT {
        return Err(ImportError::limit(
            path,
            format!(
                "a TIFF page of {bytes} bytes exceeds the {} byte cap",
                limits::MAX_DECODED_UNIT
            ),
        ));
    }
    Ok(PageInfo { width, height, samples })
}

/// Decode the current page to little-endian bytes of its element type.
fn decode_page(path: &Path, d: &mut Dec) -> Result<(SrcType, Vec<u8>), ImportError> {
    let r = d
        .read_image()
        .map_err(|e| ImportError::invalid(path, format!("TIFF: {e}")))?;
    macro_rules! le {
        ($v:expr, $t:expr) => {
            ($t, $v.iter().flat_map(|x| x.to_le_bytes()).collect())
        };
    }
    Ok(match r {
        DecodingResult::U8(v) => (SrcType::U8, v),
        DecodingResult::I8(v) => le!(v, SrcType::I8),
        DecodingResult::U16(v) => le!(v, SrcType::U16),
        DecodingResult::I16(v) => le!(v, SrcType::I16),
        DecodingResult::U32(v) => le!(v, SrcType::U32),
        DecodingResult::I32(v) => le!(v, SrcType::I32),
        DecodingResult::U64(v) => le!(v, SrcType::U64),
        DecodingResult::I64(v) => le!(v, SrcType::I64),
        DecodingResult::F32(v) => le!(v, SrcType::F32),
        DecodingResult::F64(v) => le!(v, SrcType::F64),
        DecodingResult::F16(_) => return Err(ImportError::unsupported(path, "16-bit float TIFF")),
    })
}

enum Pages {
    /// One file, `n` pages.
    Multi(PathBuf, u64),
    /// One page per file.
    Files(Vec<PathBuf>),
}

struct State {
    /// The open multi-page decoder and the page it is on.
    dec: Option<(u64, Dec)>,
    /// The last decoded page.
    page: Option<(u64, Arc<Vec<u8>>)>,
}

/// A TIFF stack as a [`VolumeSource`].
pub struct TiffSource {
    pages: Pages,
    info: PageInfo,
    src: SrcType,
    decode: Decode,
    channel: u64,
    state: Mutex<State>,
}

impl TiffSource {
    fn page_path(&self, z: u64) -> &Path {
        match &self.pages {
            Pages::Multi(p, _) => p,
            Pages::Files(f) => &f[z as usize],
        }
    }

    /// Decode page `z` (or return it from the one-page cache) and check it matches page 0.
    fn page(&self, z: u64) -> Result<Arc<Vec<u8>>, ImportError> {
        let mut st = self.state.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((pz, p)) = &st.page {
            if *pz == z {
                return Ok(p.clone());
            }
        }
        let path = self.page_path(z).to_path_buf();
        let mut fresh;
        let dec: &mut Dec = match &self.pages {
            Pages::Files(_) => {
                fresh = open_decoder(&path)?;
                &mut fresh
            }
            Pages::Multi(..) => {
                // Walk forward from the open decoder when we can; start over otherwise.
                let reuse = matches!(&st.dec, Some((at, _)) if *at <= z);
                if !reuse {
                    st.dec = Some((0, open_decoder(&path)?));
                }
                let (at, d) = st.dec.as_mut().expect("decoder was just set");
                while *at < z {
                    d.next_image()
                        .map_err(|e| ImportError::invalid(&path, format!("TIFF page {}: {e}", *at + 1)))?;
                    *at += 1;
                }
                d
            }
        };
        let info = page_info(&path, dec)?;
        if info != self.info {
            return Err(ImportError::invalid(
                &path,
                format!(
                    "page {z} is {}x{}x{} but page 0 is {}x{}x{}",
                    info.width, info.height, info.samples, self.info.width, self.info.height, self.info.samples
                ),
            ));
        }
        let (t, bytes) = decode_page(&path, dec)?;
        if t != self.src {
            return Err(ImportError::invalid(
                &path,
                format!("page {z} holds {} but page 0 holds {}", t.name(), self.src.name()),
            ));
        }
        let expect = self.info.width as usize * self.info.height as usize * self.info.samples as usize * t.size();
        if bytes.len() != expect {
            return Err(ImportError::invalid(
                &path,
                format!("page {z} decoded to {} bytes, expected {expect}", bytes.len()),
            ));
        }
        let p = Arc::new(bytes);
        st.page = Some((z, p.clone()));
        Ok(p)
    }
}

impl VolumeSource for TiffSource {
    fn dims(&self) -> [u64; 3] {
        let n = match &self.pages {
            Pages::Multi(_, n) => *n,
            Pages::Files(f) => f.len() as u64,
        };
        [self.info.width as u64, self.info.height as u64, n]
    }
    fn dtype(&self) -> DType {
        self.decode.out
    }
    fn sequential(&self) -> bool {
        true
    }
    fn input_bytes(&self) -> u64 {
        let elems = self
            .dims()
            .iter()
            .product::<u64>()
            .saturating_mul(self.info.samples as u64);
        elems.saturating_mul(self.src.size() as u64)
    }
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        let dims = self.dims();
        if (0..3).any(|a| origin[a].checked_add(size[a]).is_none_or(|e| e > dims[a])) {
            return Err(VolumeError::Invalid(format!(
                "box {origin:?}+{size:?} is outside {dims:?}"
            )));
        }
        let es = self.src.size();
        let spp = self.info.samples as usize;
        let w = self.info.width as usize;
        let row = size[0] as usize * self.decode.out.size();
        let mut dst = out.chunks_exact_mut(row);
        for z in origin[2]..origin[2] + size[2] {
            let page = self.page(z).map_err(to_volume)?;
            for y in origin[1]..origin[1] + size[1] {
                let first = (y as usize * w + origin[0] as usize) * spp + self.channel as usize;
                let d = dst
                    .next()
                    .ok_or_else(|| VolumeError::Invalid("output buffer too small".into()))?;
                self.decode.run(&page[first * es..], spp, size[0] as usize, d);
            }
        }
        Ok(())
    }
}

/// Open a multi-page TIFF file or a folder of TIFF slices.
pub fn open(path: &Path, opts: &ImportOptions) -> Result<Box<dyn VolumeSource>, ImportError> {
    let (pages, first) = if path.is_dir() {
        let mut files = vec![];
        for e in std::fs::read_dir(path).map_err(ImportError::io(path))? {
            let e = e.map_err(ImportError::io(path))?;
            let name = e.file_name().to_string_lossy().to_string();
            let lower = name.to_ascii_lowercase();
            if (lower.ends_with(".tif") || lower.ends_with(".tiff")) && !name.starts_with('.') {
                files.push(name);
            }
            if files.len() > limits::MAX_SERIES_FILES {
                return Err(ImportError::limit(
                    path,
                    format!("more than {} files", limits::MAX_SERIES_FILES),
                ));
            }
        }
        if files.is_empty() {
            return Err(ImportError::invalid(path, "folder holds no .tif/.tiff files"));
        }
        files.sort_by(|a, b| natural_cmp(a, b));
        let files: Vec<PathBuf> = files.into_iter().map(|f| path.join(f)).collect();
        let first = files[0].clone();
        (Pages::Files(files), first)
    } else {
        (Pages::Multi(path.to_path_buf(), 0), path.to_path_buf())
    };
    let mut d = open_decoder(&first)?;
    let info = page_info(&first, &mut d)?;
    let (src, _) = decode_page(&first, &mut d)?;
    let pages = match pages {
        Pages::Multi(p, _) => {
            let mut n = 1u64;
            while d.more_images() {
                d.next_image()
                    .map_err(|e| ImportError::invalid(&p, format!("TIFF page {n}: {e}")))?;
                n += 1;
                if n > limits::MAX_AXIS {
                    return Err(ImportError::limit(&p, "too many TIFF pages"));
                }
            }
            Pages::Multi(p, n)
        }
        f => f,
    };
    let n = match &pages {
        Pages::Multi(_, n) => *n,
        Pages::Files(f) => f.len() as u64,
    };
    let axes = [
        Axis {
            size: info.samples as u64,
            kind: AxisKind::Channel,
        },
        Axis {
            size: info.width as u64,
            kind: AxisKind::Space,
        },
        Axis {
            size: info.height as u64,
            kind: AxisKind::Space,
        },
        Axis {
            size: n,
            kind: AxisKind::Space,
        },
    ];
    let sel = select(path, &axes, opts)?;
    limits::check_dims(path, sel.layout.dims)?;
    let decode =
        Decode::new(src, Endian::Little, None, opts.rescale, None).map_err(|e| ImportError::unsupported(path, e.0))?;
    Ok(Box::new(TiffSource {
        pages,
        info,
        src,
        decode,
        channel: sel.layout.base,
        state: Mutex::new(State { dec: None, page: None }),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order_counts_digits() {
        let mut v = vec!["s10.tif", "s2.tif", "s1.tif", "s010b.tif", "a.tif"];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(v, vec!["a.tif", "s1.tif", "s2.tif", "s10.tif", "s010b.tif"]);
    }
}
