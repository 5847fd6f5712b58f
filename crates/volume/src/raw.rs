//! The raw volume: a row-major raw file, memory-mapped (the thesis's baseline).

use crate::{MappedFile, VolumeError};
use std::path::Path;
use voxcast_format::{DType, Voxel};

/// A row-major raw file (x fastest, then y, then z), little-endian, memory-mapped.
pub struct RawVolume {
    map: MappedFile,
    dims: [u64; 3],
    dtype: DType,
    header_bytes: u64,
}

impl RawVolume {
    /// Map `path` holding `dims` voxels of `dtype` after `header_bytes` bytes. The file must be
    /// exactly that long; `header_bytes` must be a multiple of the voxel size so voxels stay aligned.
    pub fn open(path: &Path, dims: [u64; 3], dtype: DType, header_bytes: u64) -> Result<RawVolume, VolumeError> {
        let needed = crate::source::raw_len(dims, dtype, header_bytes)?;
        let map = MappedFile::open(path)?;
        if map.len() != needed {
            return Err(VolumeError::InputSize {
                dims,
                dtype,
                header: header_bytes,
                needed,
                actual: map.len(),
            });
        }
        if !header_bytes.is_multiple_of(dtype.size() as u64) {
            return Err(VolumeError::Invalid(format!(
                "--header-bytes {header_bytes} must be a multiple of the voxel size {} to sample the raw file directly",
                dtype.size()
            )));
        }
        Ok(RawVolume {
            map,
            dims,
            dtype,
            header_bytes,
        })
    }
    pub fn dims(&self) -> [u64; 3] {
        self.dims
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn mapped(&self) -> &MappedFile {
        &self.map
    }
    /// All voxels, typed. `T` must be the file's voxel type.
    #[inline]
    pub fn voxels<T: Voxel>(&self) -> &[T] {
        debug_assert_eq!(T::DTYPE, self.dtype);
        bytemuck::cast_slice(&self.map.bytes()[self.header_bytes as usize..])
    }
}
