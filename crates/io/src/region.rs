//! A volume stored as elements at fixed strides in one file: raw NRRD, NIfTI, a decompressed
//! temporary copy of a gzip stream. Random access with positioned reads from any thread; or a
//! gzip stream decompressed as it is read, forward only, for a converter reading in order.

use crate::element::Decode;
use crate::error::ImportError;
use std::fs::File;
use std::io::Read;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use voxcast_format::DType;
use voxcast_volume::{PlainFile, VolumeError, VolumeSource};

/// Where the elements of a 3D volume lie in a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Strided {
    /// Voxels per axis.
    pub dims: [u64; 3],
    /// Byte offset of element 0 in the file.
    pub offset: u64,
    /// Element index of voxel (0,0,0) (a selected channel or time point).
    pub base: u64,
    /// Element stride of x, y and z.
    pub strides: [u64; 3],
}

impl Strided {
    /// The contiguous layout of `dims` (x fastest) at `offset`.
    pub fn contiguous(dims: [u64; 3], offset: u64) -> Strided {
        Strided {
            dims,
            offset,
            base: 0,
            strides: [1, dims[0], dims[0] * dims[1]],
        }
    }

    /// Byte just past the last element, checked; `None` on overflow.
    pub fn end(&self, elem: u64) -> Option<u64> {
        let mut last = self.base;
        for a in 0..3 {
            last = last.checked_add(self.dims[a].checked_sub(1)?.checked_mul(self.strides[a])?)?;
        }
        last.checked_add(1)?.checked_mul(elem)?.checked_add(self.offset)
    }

    /// Whether reading whole z-planes in increasing z (rows in increasing y) reads the file
    /// strictly forward: x, then y, then z, each axis past the end of the one before.
    pub fn forward(&self) -> bool {
        let [sx, sy, sz] = self.strides;
        let [w, h, _] = self.dims;
        let row_end = (w - 1).saturating_mul(sx).saturating_add(1);
        let plane_end = (h - 1).saturating_mul(sy).saturating_add(row_end);
        sx >= 1 && (h == 1 || sy >= row_end) && (self.dims[2] == 1 || sz >= plane_end)
    }
}

/// Where the elements are read from.
enum Backing {
    /// Positioned reads, from any thread.
    File(File),
    /// A decompressing stream at byte `pos` of the uncompressed data: reads go forward only.
    /// `end` is the byte after the last voxel.
    Stream {
        stream: Mutex<(Box<dyn Read + Send>, u64)>,
        end: u64,
    },
}

/// The byte after the last element of `layout`, once its dimensions pass the importers' limits.
fn checked_end(path: &Path, layout: &Strided, decode: &Decode) -> Result<u64, ImportError> {
    crate::limits::check_dims(path, layout.dims)?;
    layout
        .end(decode.src.size() as u64)
        .ok_or_else(|| ImportError::invalid(path, format!("data of {:?} voxels overflows 64 bits", layout.dims)))
}

/// A [`VolumeSource`] reading strided elements of one file.
pub struct RegionSource {
    file: Backing,
    path: PathBuf,
    layout: Strided,
    decode: Decode,
    spacing: [f64; 3],
    origin: [f64; 3],
    affine: Option<[[f64; 4]; 3]>,
    labels: bool,
}

impl RegionSource {
    /// The index-to-physical affine the file states (see [`VolumeSource::affine`]) and whether
    /// it says it holds labels.
    pub fn with_orientation(mut self, affine: Option<[[f64; 4]; 3]>, labels: bool) -> RegionSource {
        self.affine = affine;
        self.labels = labels;
        self
    }

    /// Check that `file` holds every element of `layout` and wrap it. `path` names the file in
    /// messages (the user's input, also when `file` is a temporary copy).
    pub fn new(
        file: File,
        path: &Path,
        layout: Strided,
        decode: Decode,
        spacing: [f64; 3],
        origin: [f64; 3],
    ) -> Result<RegionSource, ImportError> {
        let end = checked_end(path, &layout, &decode)?;
        let len = file.metadata().map_err(ImportError::io(path))?.len();
        if len < end {
            return Err(ImportError::invalid(
                path,
                format!(
                    "file is {len} bytes but {}x{}x{} {} voxels at offset {} need {end} (truncated?)",
                    layout.dims[0],
                    layout.dims[1],
                    layout.dims[2],
                    decode.src.name(),
                    layout.offset
                ),
            ));
        }
        Ok(RegionSource::with_backing(
            Backing::File(file),
            path,
            layout,
            decode,
            spacing,
            origin,
        ))
    }

    fn with_backing(
        file: Backing,
        path: &Path,
        layout: Strided,
        decode: Decode,
        spacing: [f64; 3],
        origin: [f64; 3],
    ) -> RegionSource {
        RegionSource {
            file,
            path: path.to_path_buf(),
            layout,
            decode,
            spacing,
            origin,
            affine: None,
            labels: false,
        }
    }
}

impl RegionSource {
    /// Read `stream` (the uncompressed bytes of the file, from its first byte) forward only:
    /// [`VolumeSource::sequential`], and `read_box` may only ask for z-planes after those it
    /// read. `layout` must be [`Strided::forward`] (else an error); a stream shorter than
    /// `layout` fails at the read that reaches its end.
    pub fn forward(
        stream: Box<dyn Read + Send>,
        path: &Path,
        layout: Strided,
        decode: Decode,
        spacing: [f64; 3],
        origin: [f64; 3],
    ) -> Result<RegionSource, ImportError> {
        let end = checked_end(path, &layout, &decode)?;
        if !layout.forward() {
            return Err(ImportError::unsupported(
                path,
                "its voxels are not stored x, then y, then z: it cannot be read forward",
            ));
        }
        let stream = Backing::Stream {
            stream: Mutex::new((stream, 0)),
            end,
        };
        Ok(RegionSource::with_backing(
            stream, path, layout, decode, spacing, origin,
        ))
    }

    /// `buf.len()` bytes at byte `off` of the (uncompressed) data.
    fn read_at(&self, buf: &mut [u8], off: u64) -> Result<(), VolumeError> {
        let io = |source| VolumeError::Io {
            path: self.path.clone(),
            source,
        };
        match &self.file {
            Backing::File(f) => f.read_exact_at(buf, off).map_err(io),
            Backing::Stream { stream: s, end } => {
                let mut s = s.lock().unwrap_or_else(|e| e.into_inner());
                let (stream, pos) = &mut *s;
                if off < *pos {
                    return Err(VolumeError::Invalid(format!(
                        "{}: a compressed stream read forward was asked for byte {off} after byte {pos}",
                        self.path.display()
                    )));
                }
                let short = |at: u64| {
                    VolumeError::Invalid(format!(
                        "{}: compressed stream ends after {at} bytes, before the voxels its header declares",
                        self.path.display()
                    ))
                };
                let skip = off - *pos;
                let skipped = std::io::copy(&mut (&mut *stream).take(skip), &mut std::io::sink()).map_err(io)?;
                *pos += skipped;
                if skipped < skip {
                    return Err(short(*pos));
                }
                let mut done = 0;
                while done < buf.len() {
                    match stream.read(&mut buf[done..]) {
                        Ok(0) => return Err(short(*pos + done as u64)),
                        Ok(n) => done += n,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                        Err(e) => return Err(io(e)),
                    }
                }
                *pos += done as u64;
                if *pos == *end {
                    // Read on by one byte so that a stream cut off right after the voxels (no
                    // trailer, bad CRC) is reported; trailing data is ignored.
                    stream.read(&mut [0u8; 1]).map_err(|e| {
                        VolumeError::Invalid(format!(
                            "{}: compressed stream is corrupt after the data: {e}",
                            self.path.display()
                        ))
                    })?;
                }
                Ok(())
            }
        }
    }
}

impl VolumeSource for RegionSource {
    fn sequential(&self) -> bool {
        matches!(self.file, Backing::Stream { .. })
    }
    fn dims(&self) -> [u64; 3] {
        self.layout.dims
    }
    fn dtype(&self) -> DType {
        self.decode.out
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
    fn labels(&self) -> bool {
        self.labels
    }
    fn input_bytes(&self) -> u64 {
        self.layout.dims.iter().product::<u64>() * self.decode.src.size() as u64
    }
    fn plain_file(&self) -> Option<PlainFile<'_>> {
        let Backing::File(file) = &self.file else { return None };
        let l = &self.layout;
        (self.decode.is_copy() && *l == Strided::contiguous(l.dims, l.offset)).then_some(PlainFile {
            file,
            path: &self.path,
            offset: l.offset,
        })
    }
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        let l = &self.layout;
        for a in 0..3 {
            if size[a] == 0 || origin[a].checked_add(size[a]).is_none_or(|e| e > l.dims[a]) {
                return Err(VolumeError::Invalid(format!(
                    "box {origin:?}+{size:?} is outside {:?}",
                    l.dims
                )));
            }
        }
        let es = self.decode.src.size() as u64;
        let os = self.decode.out.size();
        let [sx, sy, sz] = l.strides;
        let nx = size[0] as usize;
        let row_out = nx * os;
        // One read per z-plane when the rows of the box are contiguous in the file.
        let plane = sx == 1 && sy == size[0] && origin[0] == 0;
        let (rows_per_read, n_elems, span) = if plane {
            let n = nx * size[1] as usize;
            (size[1] as usize, n, n)
        } else {
            (1, nx, (nx - 1) * sx as usize + 1)
        };
        // Bytes the file stores as they are written (contiguous, little-endian, no scaling) are
        // read straight into `out`: no staging buffer to fill and copy.
        let direct = self.decode.is_copy() && n_elems == span;
        let mut buf = if direct {
            Vec::new()
        } else {
            vec![0u8; span * es as usize]
        };
        let mut dst = out.chunks_exact_mut(row_out * rows_per_read);
        for z in origin[2]..origin[2] + size[2] {
            for y in (origin[1]..origin[1] + size[1]).step_by(rows_per_read) {
                let first = l.base + z * sz + y * sy + origin[0] * sx;
                let off = l.offset + first * es;
                let d = dst
                    .next()
                    .ok_or_else(|| VolumeError::Invalid("output buffer too small".into()))?;
                if direct {
                    self.read_at(d, off)?;
                } else {
                    self.read_at(&mut buf, off)?;
                    self.decode.run(&buf, sx as usize, n_elems, d);
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::element::{RescaleMode, SrcType};
    use voxcast_volume::Endian;

    #[test]
    fn forward_layouts_are_x_then_y_then_z() {
        assert!(Strided::contiguous([4, 5, 6], 0).forward());
        // Interleaved channels (stride 3 in x) and a time point's volume (a base offset).
        let mut s = Strided {
            dims: [4, 5, 6],
            offset: 7,
            base: 2,
            strides: [3, 12, 60],
        };
        assert!(s.forward());
        // Axes swapped (y fastest in the file): not forward.
        s.strides = [5, 1, 20];
        assert!(!s.forward());
    }

    fn u16_stream(stream: impl Read + Send + 'static, dims: [u64; 3]) -> RegionSource {
        let decode = Decode::new(SrcType::U16, Endian::Little, None, RescaleMode::Apply, None).unwrap();
        let layout = Strided::contiguous(dims, 4);
        RegionSource::forward(
            Box::new(stream),
            Path::new("s.nii.gz"),
            layout,
            decode,
            [1.0; 3],
            [0.0; 3],
        )
        .unwrap()
    }

    /// Planes in order give the file's voxels; a plane before one read, or past the stream's
    /// end, is one clear error.
    #[test]
    fn a_forward_stream_reads_planes_in_order_only() {
        let dims = [3, 2, 4];
        let voxels: Vec<u16> = (0..24).map(|i| 1000 + i).collect();
        let mut bytes = vec![9u8; 4];
        bytes.extend(voxels.iter().flat_map(|v| v.to_le_bytes()));
        let src = u16_stream(std::io::Cursor::new(bytes.clone()), dims);
        assert!(src.sequential());
        let mut out = vec![0u8; 2 * 6 * 2];
        src.read_box([0, 0, 1], [3, 2, 2], &mut out).unwrap();
        let got: Vec<u16> = out.chunks(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect();
        assert_eq!(got, voxels[6..18]);
        let back = src
            .read_box([0, 0, 0], [3, 2, 1], &mut out[..12])
            .unwrap_err()
            .to_string();
        assert!(back.contains("forward"), "{back}");
        src.read_box([0, 0, 3], [3, 2, 1], &mut out[..12]).unwrap();
        // A gzip stream whose CRC is wrong fails at the last voxel, as the temporary copy does.
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        std::io::Write::write_all(&mut gz, &bytes).unwrap();
        let mut gz = gz.finish().unwrap();
        let crc_at = gz.len() - 8;
        gz[crc_at] ^= 1;
        let bad = u16_stream(flate2::read::MultiGzDecoder::new(std::io::Cursor::new(gz)), dims);
        bad.read_box([0, 0, 0], [3, 2, 2], &mut out).unwrap();
        bad.read_box([0, 0, 2], [3, 2, 1], &mut out[..12]).unwrap();
        let e = bad
            .read_box([0, 0, 3], [3, 2, 1], &mut out[..12])
            .unwrap_err()
            .to_string();
        assert!(e.contains("corrupt after the data"), "{e}");
        let short = u16_stream(std::io::Cursor::new(bytes[..bytes.len() - 1].to_vec()), dims);
        let e = short
            .read_box([0, 0, 0], [3, 2, 4], &mut [0u8; 48])
            .unwrap_err()
            .to_string();
        assert!(e.contains("s.nii.gz") && e.contains("ends after 51 bytes"), "{e}");
    }
}
