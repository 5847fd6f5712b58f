//! Where the converter's voxels come from: any [`VolumeSource`] (a raw file here; the importers
//! crate adds NRRD, NIfTI, TIFF, Zarr and DICOM).

use crate::VolumeError;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use voxcast_format::DType;

/// Byte order of voxels in a source file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Endian {
    #[default]
    Little,
    Big,
}

/// A volume the converter can read box by box, from any thread.
///
/// `read_box` fills `out` with the voxels of `[origin, origin+size)` in row-major order (x
/// fastest), as little-endian values of `dtype()`. Sources that can only be read in order
/// (compressed streams) report `sequential() == true`; the converter then reads whole z-slabs in
/// increasing z.
pub trait VolumeSource: Send + Sync {
    fn dims(&self) -> [u64; 3];
    fn dtype(&self) -> DType;
    /// Physical voxel size; `[1,1,1]` when the source does not say.
    fn spacing(&self) -> [f64; 3] {
        [1.0; 3]
    }
    /// Physical position of voxel (0,0,0).
    fn origin(&self) -> [f64; 3] {
        [0.0; 3]
    }
    /// Physical position from index position as a 3x4 affine (rows `(m_r0, m_r1, m_r2, t_r)`),
    /// when the source states one (rotation or shear included); `None` gives the diagonal of
    /// [`spacing`](Self::spacing) with [`origin`](Self::origin). Its translation replaces
    /// `origin`, and `spacing` should be its column lengths.
    fn affine(&self) -> Option<[[f64; 4]; 3]> {
        None
    }
    /// True when the file says it holds labels (a segmentation): the converter then builds a
    /// label volume (docs/format.md section 6b).
    fn labels(&self) -> bool {
        false
    }
    fn sequential(&self) -> bool {
        false
    }
    /// Bytes of input this source reads in total (for throughput reports).
    fn input_bytes(&self) -> u64;
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError>;
    /// The value every voxel of `[origin, origin+size)` is known to hold without reading it (its
    /// `dtype().size()` little-endian bytes, exactly what `read_box` would give), or `None` when
    /// that is not known (the default). The converter produces the bricks of a known-constant
    /// box without reading or generating its voxels, so a source must answer `Some` only when it
    /// is certain: a Zarr chunk that does not exist (its fill value), or a generator's
    /// background far from every object. Sequential sources are never asked.
    fn constant_box(&self, _origin: [u64; 3], _size: [u64; 3]) -> Option<Vec<u8>> {
        None
    }
    /// Where the voxels lie in one file exactly as `read_box` gives them: little-endian
    /// elements of `dtype()`, x fastest, then y, then z, nothing between them, from a byte
    /// offset. The converter then maps whole z-slabs of the file instead of reading them into
    /// a buffer. `None` (the default): read with `read_box`.
    fn plain_file(&self) -> Option<PlainFile<'_>> {
        None
    }
}

/// A file that holds a source's voxels as they are (see [`VolumeSource::plain_file`]).
pub struct PlainFile<'a> {
    pub file: &'a File,
    /// The file's name in messages.
    pub path: &'a Path,
    /// The byte of voxel (0, 0, 0).
    pub offset: u64,
}

/// Bytes of a raw file holding `dims` voxels of `dtype` after `header` bytes, checked.
pub fn raw_len(dims: [u64; 3], dtype: DType, header: u64) -> Result<u64, VolumeError> {
    let overflow = || VolumeError::Invalid(format!("dimensions {dims:?} of {dtype} overflow 64 bits"));
    if dims.contains(&0) {
        return Err(VolumeError::Invalid(format!("dimensions {dims:?} contain a zero")));
    }
    dims.iter()
        .try_fold(dtype.size() as u64, |acc, &d| acc.checked_mul(d))
        .and_then(|v| v.checked_add(header))
        .ok_or_else(overflow)
}

/// A raw file: `dims` voxels of `dtype`, x fastest, after `header_bytes` bytes.
pub struct RawSource {
    file: File,
    path: PathBuf,
    dims: [u64; 3],
    dtype: DType,
    endian: Endian,
    header_bytes: u64,
    spacing: [f64; 3],
}

impl RawSource {
    /// Open a raw file, checking that its length is exactly what `dims`, `dtype` and
    /// `header_bytes` require.
    pub fn open(
        path: &Path,
        dims: [u64; 3],
        dtype: DType,
        endian: Endian,
        header_bytes: u64,
    ) -> Result<RawSource, VolumeError> {
        let needed = raw_len(dims, dtype, header_bytes)?;
        let file = File::open(path).map_err(VolumeError::io(path))?;
        let meta = file.metadata().map_err(VolumeError::io(path))?;
        if !meta.is_file() {
            return Err(VolumeError::Invalid(format!(
                "{} is not a regular file",
                path.display()
            )));
        }
        if meta.len() != needed {
            return Err(VolumeError::InputSize {
                dims,
                dtype,
                header: header_bytes,
                needed,
                actual: meta.len(),
            });
        }
        Ok(RawSource {
            file,
            path: path.to_path_buf(),
            dims,
            dtype,
            endian,
            header_bytes,
            spacing: [1.0; 3],
        })
    }

    pub fn with_spacing(mut self, spacing: [f64; 3]) -> RawSource {
        self.spacing = spacing;
        self
    }
}

impl VolumeSource for RawSource {
    fn dims(&self) -> [u64; 3] {
        self.dims
    }
    fn dtype(&self) -> DType {
        self.dtype
    }
    fn spacing(&self) -> [f64; 3] {
        self.spacing
    }
    fn input_bytes(&self) -> u64 {
        self.dims.iter().product::<u64>() * self.dtype.size() as u64
    }
    fn plain_file(&self) -> Option<PlainFile<'_>> {
        (self.endian == Endian::Little || self.dtype.size() == 1).then_some(PlainFile {
            file: &self.file,
            path: &self.path,
            offset: self.header_bytes,
        })
    }
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        let vs = self.dtype.size() as u64;
        let [w, h, _] = self.dims;
        let row = (size[0] * vs) as usize;
        debug_assert_eq!(out.len(), row * (size[1] * size[2]) as usize);
        let full_rows = origin[0] == 0 && size[0] == w;
        let mut chunks = out.chunks_exact_mut(if full_rows { row * size[1] as usize } else { row });
        for z in origin[2]..origin[2] + size[2] {
            if full_rows {
                // Whole rows of a whole y-range are contiguous: one read per z-plane.
                let off = self.header_bytes + ((z * h + origin[1]) * w) * vs;
                let dst = chunks.next().unwrap();
                self.file.read_exact_at(dst, off).map_err(VolumeError::io(&self.path))?;
            } else {
                for y in origin[1]..origin[1] + size[1] {
                    let off = self.header_bytes + ((z * h + y) * w + origin[0]) * vs;
                    let dst = chunks.next().unwrap();
                    self.file.read_exact_at(dst, off).map_err(VolumeError::io(&self.path))?;
                }
            }
        }
        if self.endian == Endian::Big && vs > 1 {
            for v in out.chunks_exact_mut(vs as usize) {
                v.reverse();
            }
        }
        Ok(())
    }
}

/// An in-memory volume (tests, Python arrays that fit in memory).
pub struct MemorySource {
    pub dims: [u64; 3],
    pub dtype: DType,
    pub spacing: [f64; 3],
    /// Row-major little-endian voxels, exactly `dims` product times the voxel size.
    pub bytes: Vec<u8>,
}

impl MemorySource {
    /// Wrap typed voxels (x fastest). Panics if `voxels.len()` is not the product of `dims`.
    pub fn from_voxels<T: voxcast_format::Voxel>(dims: [u64; 3], voxels: &[T]) -> MemorySource {
        assert_eq!(
            voxels.len() as u64,
            dims.iter().product::<u64>(),
            "voxel count does not match dims"
        );
        let mut bytes = vec![0u8; std::mem::size_of_val(voxels)];
        for (v, out) in voxels.iter().zip(bytes.chunks_exact_mut(T::DTYPE.size())) {
            v.write_le(out);
        }
        MemorySource {
            dims,
            dtype: T::DTYPE,
            spacing: [1.0; 3],
            bytes,
        }
    }
}

impl VolumeSource for MemorySource {
    fn dims(&self) -> [u64; 3] {
        self.dims
    }
    fn dtype(&self) -> DType {
        self.dtype
    }
    fn spacing(&self) -> [f64; 3] {
        self.spacing
    }
    fn input_bytes(&self) -> u64 {
        self.bytes.len() as u64
    }
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        let vs = self.dtype.size();
        let [w, h, _] = self.dims.map(|d| d as usize);
        let row = size[0] as usize * vs;
        let mut dst = out.chunks_exact_mut(row);
        for z in origin[2] as usize..(origin[2] + size[2]) as usize {
            for y in origin[1] as usize..(origin[1] + size[1]) as usize {
                let off = ((z * h + y) * w + origin[0] as usize) * vs;
                dst.next().unwrap().copy_from_slice(&self.bytes[off..off + row]);
            }
        }
        Ok(())
    }
}
