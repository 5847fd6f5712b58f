//! The one place where files are memory-mapped.

use crate::VolumeError;
use memmap2::{Advice, Mmap, MmapOptions};
use std::fs::File;
use std::path::{Path, PathBuf};

/// A read-only memory map of a whole file, or an empty slice for an empty file.
pub struct MappedFile {
    map: Option<Mmap>,
    path: PathBuf,
}

impl MappedFile {
    /// Map `path` read-only.
    ///
    /// # Safety (why this is sound in practice, and what it cannot guarantee)
    /// A memory map is only defined while no one else modifies or truncates the file. Voxcast
    /// never writes a dataset in place (the converter writes under a temporary name and renames),
    /// and every caller checks the file's length against what its metadata requires before any
    /// read, so a file that was short when opened is an error, not a SIGBUS. A file truncated by
    /// another process *while mapped* will still kill the reader with SIGBUS: that is undefined
    /// behaviour we document (docs/format.md, "Changing a dataset while it is open") and cannot
    /// prevent.
    pub fn open(path: &Path) -> Result<MappedFile, VolumeError> {
        let file = File::open(path).map_err(VolumeError::io(path))?;
        let len = file.metadata().map_err(VolumeError::io(path))?.len();
        let map = if len == 0 {
            None
        } else {
            // SAFETY: see the function's documentation above.
            Some(unsafe { MmapOptions::new().map(&file) }.map_err(VolumeError::io(path))?)
        };
        Ok(MappedFile {
            map,
            path: path.to_path_buf(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    #[inline]
    pub fn bytes(&self) -> &[u8] {
        self.map.as_deref().unwrap_or(&[])
    }

    pub fn len(&self) -> u64 {
        self.bytes().len() as u64
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Tell the kernel that accesses are random, so faults do not trigger readahead.
    pub fn advise_random(&self) {
        if let Some(m) = &self.map {
            let _ = m.advise(Advice::Random);
        }
    }

    /// Tell the kernel to start reading `[offset, offset+len)` now (asynchronous).
    pub fn will_need(&self, offset: u64, len: u64) {
        if let Some(m) = &self.map {
            let end = (offset + len).min(m.len() as u64);
            if offset < end {
                let _ = m.advise_range(Advice::WillNeed, offset as usize, (end - offset) as usize);
            }
        }
    }

    /// Bytes of `[offset, offset+len)` currently resident in the page cache (mincore).
    pub fn resident_bytes(&self, offset: u64, len: u64) -> u64 {
        let Some(m) = &self.map else { return 0 };
        let page = 4096u64;
        let start = offset / page * page;
        let end = (offset + len).min(m.len() as u64);
        if start >= end {
            return 0;
        }
        let pages = (end - start).div_ceil(page) as usize;
        let mut vec = vec![0u8; pages];
        // SAFETY: the range lies inside our live mapping and `vec` has one byte per page.
        let rc = unsafe {
            libc::mincore(
                m.as_ptr().add(start as usize) as *mut libc::c_void,
                (end - start) as usize,
                vec.as_mut_ptr(),
            )
        };
        if rc != 0 {
            return 0;
        }
        vec.iter().filter(|v| *v & 1 != 0).count() as u64 * page
    }
}
