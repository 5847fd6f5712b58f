//! The one place where files are memory-mapped.

use crate::VolumeError;
use memmap2::{Advice, Mmap, MmapOptions};
use std::fs::File;
use std::path::{Path, PathBuf};

/// The largest range given to one `MADV_WILLNEED`: the smallest readahead window Linux uses by
/// default (128 KiB), so no advised byte is dropped on any device.
const WILL_NEED_CHUNK: u64 = 128 << 10;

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
    ///
    /// One advice reads at most the device's readahead window (Linux caps `MADV_WILLNEED` at
    /// max(read_ahead_kb, max_sectors_kb) per call: 8 MiB here, 128 KiB by default), so a larger
    /// range is advised in 128 KiB pieces: a 32 MiB brick advised whole was a quarter read, and
    /// the rest came in by 4 KiB faults.
    pub fn will_need(&self, offset: u64, len: u64) {
        if let Some(m) = &self.map {
            let end = (offset + len).min(m.len() as u64);
            let mut at = offset;
            while at < end {
                let n = (end - at).min(WILL_NEED_CHUNK);
                let _ = m.advise_range(Advice::WillNeed, at as usize, n as usize);
                at += n;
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

/// The plain-read store for a data file: no file mapping. Bricks are read with `pread` into
/// private anonymous memory the first time they are asked for, and their checksum is checked
/// then. A file that changes or shrinks after opening gives zeroed bricks and a recorded error,
/// never SIGBUS. Memory grows with the bricks touched (at most the data file's size).
pub struct ReadStore {
    file: File,
    path: PathBuf,
    buf: Option<memmap2::MmapMut>,
    /// Per page of the file (bricks start on pages): 0 not loaded, 1 loading, 2 ready.
    state: Vec<std::sync::atomic::AtomicU8>,
    loaded: std::sync::atomic::AtomicU64,
    error: std::sync::Mutex<Option<String>>,
}

impl ReadStore {
    pub fn open(path: &Path, len: u64) -> Result<ReadStore, VolumeError> {
        let file = File::open(path).map_err(VolumeError::io(path))?;
        let actual = file.metadata().map_err(VolumeError::io(path))?.len();
        if actual < len {
            return Err(VolumeError::DataTooShort {
                path: path.to_path_buf(),
                needed: len,
                actual,
            });
        }
        let buf = if len == 0 {
            None
        } else {
            Some(
                MmapOptions::new()
                    .len(len as usize)
                    .map_anon()
                    .map_err(VolumeError::io(path))?,
            )
        };
        let pages = len.div_ceil(voxcast_format::PAGE) as usize;
        Ok(ReadStore {
            file,
            path: path.to_path_buf(),
            buf,
            state: (0..pages).map(|_| std::sync::atomic::AtomicU8::new(0)).collect(),
            loaded: 0.into(),
            error: std::sync::Mutex::new(None),
        })
    }

    /// The `len` bytes of the brick at byte `offset` (page-aligned, inside the store; the
    /// octree's validation guarantees both), read and checked against `crc` on first use.
    pub fn brick(&self, offset: u64, len: u64, crc: u32) -> &[u8] {
        use std::os::unix::fs::FileExt;
        use std::sync::atomic::Ordering;
        let buf = self.buf.as_ref().expect("a stored brick implies a non-empty data file");
        let (start, len) = (offset as usize, len as usize);
        assert!(start.is_multiple_of(voxcast_format::PAGE as usize) && start + len <= buf.len());
        let state = &self.state[start / voxcast_format::PAGE as usize];
        if state.load(Ordering::Acquire) != 2 {
            if state
                .compare_exchange(0, 1, Ordering::AcqRel, Ordering::Acquire)
                .is_ok()
            {
                // SAFETY: state 1 makes this thread the only writer of this brick's range (bricks
                // do not overlap), and no reader looks at it before it becomes 2; the range lies
                // inside `buf` (asserted above).
                let dst = unsafe { std::slice::from_raw_parts_mut(buf.as_ptr().add(start) as *mut u8, len) };
                let result = self.file.read_exact_at(dst, offset);
                let problem = match result {
                    Err(e) => Some(format!(
                        "{}: reading brick at offset {offset}: {e}",
                        self.path.display()
                    )),
                    Ok(()) if voxcast_format::checksum(dst) != crc => Some(format!(
                        "{}: brick at offset {offset} fails its checksum",
                        self.path.display()
                    )),
                    Ok(()) => None,
                };
                if let Some(p) = problem {
                    dst.fill(0);
                    self.error.lock().unwrap_or_else(|e| e.into_inner()).get_or_insert(p);
                }
                self.loaded.fetch_add(len as u64, Ordering::Relaxed);
                state.store(2, Ordering::Release);
            } else {
                while state.load(Ordering::Acquire) != 2 {
                    std::thread::yield_now();
                }
            }
        }
        &buf[start..start + len]
    }

    /// The first read or checksum error since opening, if any.
    pub fn error(&self) -> Option<String> {
        self.error.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Whether the brick at byte `offset` has been read already.
    pub fn is_loaded(&self, offset: u64) -> bool {
        let page = (offset / voxcast_format::PAGE) as usize;
        self.state
            .get(page)
            .is_some_and(|s| s.load(std::sync::atomic::Ordering::Relaxed) == 2)
    }

    /// Bytes of bricks loaded so far.
    pub fn loaded_bytes(&self) -> u64 {
        self.loaded.load(std::sync::atomic::Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;
    use std::os::unix::io::AsRawFd;

    /// A 32 MiB range advised once must come in whole, not just the kernel's per-call window.
    #[test]
    fn will_need_reads_a_range_larger_than_the_readahead_window() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f");
        let len = 32u64 << 20;
        let mut f = File::create(&path).unwrap();
        f.write_all(&vec![7u8; len as usize]).unwrap();
        f.sync_all().unwrap();
        // SAFETY: plain syscall on a file we own.
        unsafe { libc::posix_fadvise(f.as_raw_fd(), 0, 0, libc::POSIX_FADV_DONTNEED) };
        let m = MappedFile::open(&path).unwrap();
        if m.resident_bytes(0, len) != 0 {
            eprintln!("skipped: this filesystem keeps the file in memory (tmpfs?)");
            return;
        }
        m.will_need(0, len);
        let start = std::time::Instant::now();
        while m.resident_bytes(0, len) < len && start.elapsed().as_secs() < 10 {
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        assert_eq!(m.resident_bytes(0, len), len, "advised bytes were not read");
    }
}
