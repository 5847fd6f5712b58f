//! TIFF: one multi-page file (classic or BigTIFF; page k is slice z = k) or a folder of
//! single-page files in natural sort order (`slice2.tif` before `slice10.tif`). 8-, 16- and
//! 32-bit integers and 32/64-bit floats, any compression the `tiff` crate decodes, strips or tiles.
//! Multi-sample pixels (RGB, multiband) need `--channel`.
//!
//! Pages are decoded whole, the pages of one box in parallel on the caller's rayon pool (one
//! decoder per worker; a multi-page file's decoders walk forward from where they stopped), so
//! memory is about two pages (each capped at [`limits::MAX_DECODED_UNIT`]) per worker plus the
//! converter's slab; the source reports `sequential() == true` so the converter reads whole
//! z-slabs in increasing z and each page is decoded once. Spacing is not read from TIFF tags (they
//! rarely hold a z spacing): it is 1.

use crate::element::{Decode, SrcType};
use crate::error::{to_volume, ImportError};
use crate::select::{select, Axis, AxisKind};
use crate::{limits, ImportOptions};
use rayon::prelude::*;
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
        ($v:expr, $t:expr) => {{
            // A plain loop over fixed-size chunks: it compiles to a copy (or a byte swap).
            let n = std::mem::size_of_val(&$v[0]);
            let mut out = vec![0u8; $v.len() * n];
            for (o, x) in out.chunks_exact_mut(n).zip($v.iter()) {
                o.copy_from_slice(&x.to_le_bytes());
            }
            ($t, out)
        }};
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
    /// Idle multi-page decoders and the page each is on (at most one per worker that used one).
    decs: Vec<(u64, Dec)>,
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
    /// Several threads may decode different pages at once.
    fn page(&self, z: u64) -> Result<Arc<Vec<u8>>, ImportError> {
        let lock = || self.state.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((pz, p)) = &lock().page {
            if *pz == z {
                return Ok(p.clone());
            }
        }
        let path = self.page_path(z).to_path_buf();
        let mut dec = match &self.pages {
            Pages::Files(_) => open_decoder(&path)?,
            Pages::Multi(..) => {
                // Walk forward from the idle decoder nearest below z; start over when none is.
                let taken = {
                    let mut st = lock();
                    let best = (0..st.decs.len())
                        .filter(|&i| st.decs[i].0 <= z)
                        .max_by_key(|&i| st.decs[i].0);
                    best.map(|i| st.decs.swap_remove(i))
                };
                let (mut at, mut d) = match taken {
                    Some(t) => t,
                    None => (0, open_decoder(&path)?),
                };
                while at < z {
                    d.next_image()
                        .map_err(|e| ImportError::invalid(&path, format!("TIFF page {}: {e}", at + 1)))?;
                    at += 1;
                }
                d
            }
        };
        let p = self.decode_checked(z, &path, &mut dec)?;
        let mut st = lock();
        // Keep at most one idle decoder per worker (a reader going backwards opens new ones).
        if matches!(self.pages, Pages::Multi(..)) && st.decs.len() < rayon::current_num_threads() {
            st.decs.push((z, dec));
        }
        st.page = Some((z, p.clone()));
        Ok(p)
    }

    /// Decode the page `dec` is on (page `z`) and check it matches page 0.
    fn decode_checked(&self, z: u64, path: &Path, dec: &mut Dec) -> Result<Arc<Vec<u8>>, ImportError> {
        let path = path.to_path_buf();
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
        Ok(Arc::new(bytes))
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
        let plane = row * size[1] as usize;
        if out.len() < plane * size[2] as usize {
            return Err(VolumeError::Invalid("output buffer too small".into()));
        }
        // One page per task: the caller's pool decodes the box's pages in parallel.
        out[..plane * size[2] as usize]
            .par_chunks_mut(plane)
            .enumerate()
            .try_for_each(|(k, dst)| {
                let page = self.page(origin[2] + k as u64).map_err(to_volume)?;
                for (j, d) in dst.chunks_exact_mut(row).enumerate() {
                    let y = origin[1] as usize + j;
                    let first = (y * w + origin[0] as usize) * spp + self.channel as usize;
                    self.decode.run(&page[first * es..], spp, size[0] as usize, d);
                }
                Ok(())
            })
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
        state: Mutex::new(State {
            decs: Vec::new(),
            page: None,
        }),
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
