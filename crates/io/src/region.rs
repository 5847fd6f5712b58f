//! A volume stored as elements at fixed strides in one file: raw NRRD, NIfTI, a decompressed
//! temporary copy of a gzip stream. Random access with positioned reads from any thread.

use crate::element::Decode;
use crate::error::ImportError;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use voxcast_format::DType;
use voxcast_volume::{VolumeError, VolumeSource};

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
}

/// A [`VolumeSource`] reading strided elements of one file.
pub struct RegionSource {
    file: File,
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
        crate::limits::check_dims(path, layout.dims)?;
        let es = decode.src.size() as u64;
        let end = layout
            .end(es)
            .ok_or_else(|| ImportError::invalid(path, format!("data of {:?} voxels overflows 64 bits", layout.dims)))?;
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
        Ok(RegionSource {
            file,
            path: path.to_path_buf(),
            layout,
            decode,
            spacing,
            origin,
            affine: None,
            labels: false,
        })
    }
}

impl VolumeSource for RegionSource {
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
        let mut buf = vec![0u8; span * es as usize];
        let mut dst = out.chunks_exact_mut(row_out * rows_per_read);
        for z in origin[2]..origin[2] + size[2] {
            for y in (origin[1]..origin[1] + size[1]).step_by(rows_per_read) {
                let first = l.base + z * sz + y * sy + origin[0] * sx;
                let off = l.offset + first * es;
                self.file
                    .read_exact_at(&mut buf, off)
                    .map_err(|source| VolumeError::Io {
                        path: self.path.clone(),
                        source,
                    })?;
                let d = dst
                    .next()
                    .ok_or_else(|| VolumeError::Invalid("output buffer too small".into()))?;
                self.decode.run(&buf, sx as usize, n_elems, d);
            }
        }
        Ok(())
    }
}
