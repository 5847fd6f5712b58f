//! The one place where files are memory-mapped.

use crate::VolumeError;
use memmap2::{Advice, Mmap, MmapOptions};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};
use std::sync::{Condvar, Mutex, OnceLock};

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
        Self::open_file(&file, path)
    }

    /// Map an already open `file` (named `path` in errors) read-only: the same file a caller
    /// just validated through `pread`, not whatever the path names now. The safety argument
    /// of [`open`](Self::open) applies.
    pub fn open_file(file: &File, path: &Path) -> Result<MappedFile, VolumeError> {
        let len = file.metadata().map_err(VolumeError::io(path))?.len();
        let map = if len == 0 {
            None
        } else {
            // SAFETY: see the function's documentation above.
            Some(unsafe { MmapOptions::new().map(file) }.map_err(VolumeError::io(path))?)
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

/// A private (copy-on-write) map of `len` bytes of a file from byte `offset`, its pages read in
/// when it is made: the converter reads a raw input's level-0 slabs this way, so their bytes go
/// from the page cache to the bricks without a copy into a buffer (which took a fifth of a
/// conversion's CPU). Writes (the converter's +-Inf clamp) change only this process's pages.
pub(crate) struct MappedRange {
    map: memmap2::MmapMut,
    /// Bytes from the page-aligned start of the map to `offset`.
    skip: usize,
}

impl MappedRange {
    /// Map `[offset, offset + len)` of `file` (named `path` in errors); `len > 0`. A range past
    /// the file's end is an error (its pages would kill the reader with SIGBUS).
    ///
    /// # Safety argument
    /// As for [`MappedFile::open`]: the range is checked against the file's length here; a file
    /// truncated by another process while mapped kills the reader with SIGBUS, and one modified
    /// in place may show the new bytes in pages not yet copied. Both are documented
    /// (docs/importers.md) and cannot be prevented.
    pub(crate) fn new(file: &File, path: &Path, offset: u64, len: usize) -> Result<MappedRange, VolumeError> {
        let file_len = file.metadata().map_err(VolumeError::io(path))?.len();
        if offset.checked_add(len as u64).is_none_or(|end| end > file_len) {
            return Err(VolumeError::Invalid(format!(
                "{}: bytes {offset}..+{len} lie past its end ({file_len} bytes)",
                path.display()
            )));
        }
        let page = page_size();
        let start = offset / page * page;
        let skip = (offset - start) as usize;
        let io = VolumeError::io(path);
        // Start reading the whole range from the disk at once (asynchronous), so the faults of
        // the populate below find it in flight instead of reading one window at a time.
        #[cfg(target_os = "linux")]
        {
            use std::os::fd::AsRawFd;
            // SAFETY: a system call on a descriptor `file` keeps open; no memory is passed.
            unsafe { libc::posix_fadvise(file.as_raw_fd(), offset as i64, len as i64, libc::POSIX_FADV_WILLNEED) };
        }
        // SAFETY: see the function's documentation above.
        let map = unsafe { MmapOptions::new().offset(start).len(skip + len).map_copy(file) }.map_err(io)?;
        // Fault every page in now, for reading (MAP_POPULATE on a private writable map would
        // copy each page as if written). Before Linux 5.14 this fails and pages fault on use.
        #[cfg(target_os = "linux")]
        let _ = map.advise(Advice::PopulateRead);
        Ok(MappedRange { map, skip })
    }

    pub fn bytes(&self) -> &[u8] {
        &self.map[self.skip..]
    }

    pub fn bytes_mut(&mut self) -> &mut [u8] {
        &mut self.map[self.skip..]
    }
}

/// The page size, which a mapping's file offset must be a multiple of.
fn page_size() -> u64 {
    // SAFETY: sysconf reads a constant of the system; no memory is passed.
    let p = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    if p > 0 {
        p as u64
    } else {
        4096
    }
}

/// The first error a store met, kept for the caller to report (a frame that touched a bad
/// brick fails instead of showing it).
#[derive(Default)]
pub(crate) struct FirstError(Mutex<Option<String>>);

impl FirstError {
    pub(crate) fn set(&self, problem: String) {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).get_or_insert(problem);
    }
    pub(crate) fn get(&self) -> Option<String> {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

/// Atomic integers whose all-zero bytes are the value 0 (sealed: only these two).
pub(crate) trait ZeroAtomic: Sized {}
impl ZeroAtomic for AtomicU8 {}
impl ZeroAtomic for AtomicU64 {}

/// `n` atomics holding 0, allocated zeroed: the allocator hands a large zeroed block out as
/// untouched pages, so a per-page table of a 20 TB data file (610 MB of bits, 5 GB of states)
/// costs memory only where it is used, not at open.
pub(crate) fn zeroed_atomics<A: ZeroAtomic>(n: usize) -> Result<Box<[A]>, VolumeError> {
    if n == 0 {
        return Ok(Box::new([]));
    }
    let layout = std::alloc::Layout::array::<A>(n)
        .map_err(|_| VolumeError::Invalid(format!("a table of {n} entries does not fit in memory")))?;
    // SAFETY: `layout` has a non-zero size. `A` is AtomicU8 or AtomicU64 (the trait is
    // implemented for nothing else), which have the size, alignment and bit validity of u8 and
    // u64, so the zeroed block holds `n` valid atomics of value 0. The block comes from the
    // global allocator with exactly the layout a `Box<[A]>` of `n` elements frees.
    unsafe {
        let p = std::alloc::alloc_zeroed(layout).cast::<A>();
        if p.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        Ok(Box::from_raw(std::ptr::slice_from_raw_parts_mut(p, n)))
    }
}

/// A zeroed, page-aligned brick handed out in place of one that failed its check (page
/// alignment keeps the cast to any voxel type valid). It holds a full brick; an edge brick gets
/// its first `len` bytes.
struct Zeros(OnceLock<Option<memmap2::Mmap>>);

impl Zeros {
    fn get(&self, full: usize, len: usize) -> &[u8] {
        let map = self.0.get_or_init(|| {
            MmapOptions::new()
                .len(full.max(1))
                .map_anon()
                .ok()
                .and_then(|m| m.make_read_only().ok())
        });
        map.as_deref().map_or(&[], |z| &z[..len.min(z.len())])
    }
}

/// The memory map of a data file with each brick's checksum checked the first time this
/// process hands the brick out: a flipped bit on disk fails the frame that reads it (the brick
/// reads as zeros and [`error`](Self::error) says which), as with plain reads. Checking costs one
/// CRC32C pass over a brick once (hardware CRC32C runs at several GB/s, faster than the disk
/// that brings the brick in); afterwards a brick costs one relaxed atomic load.
pub struct CheckedMap {
    map: MappedFile,
    /// A full brick's bytes (edge bricks store fewer).
    brick_bytes: usize,
    /// One bit per page of the data file (every brick starts on its own page): the brick that
    /// starts there was checked and is good.
    good: Box<[AtomicU64]>,
    zeros: Zeros,
    error: FirstError,
}

impl CheckedMap {
    pub fn new(map: MappedFile, brick_bytes: u64) -> Result<CheckedMap, VolumeError> {
        let slots = map.len().div_ceil(voxcast_format::PAGE) as usize;
        Ok(CheckedMap {
            good: zeroed_atomics(slots.div_ceil(64))?,
            map,
            brick_bytes: brick_bytes as usize,
            zeros: Zeros(OnceLock::new()),
            error: FirstError::default(),
        })
    }

    pub fn map(&self) -> &MappedFile {
        &self.map
    }

    /// The `len` bytes of the brick at byte `offset` without any check (for `verify`, which
    /// reports the bytes). In bounds: opening checked every brick's end against the file.
    #[inline]
    pub fn raw(&self, offset: u64, len: u64) -> &[u8] {
        let start = offset as usize;
        &self.map.bytes()[start..start + len as usize]
    }

    /// The `len` bytes of the brick at byte `offset` (page-aligned), checked against `crc` on
    /// first use; zeros if it fails.
    #[inline]
    pub fn brick(&self, offset: u64, len: u64, crc: u32) -> &[u8] {
        let slot = (offset / voxcast_format::PAGE) as usize;
        let (word, bit) = (&self.good[slot / 64], 1u64 << (slot % 64));
        // The mapped bytes never change under us (a dataset is immutable), so once a brick has
        // been seen good it stays good: no ordering is needed beyond the bit itself.
        if word.load(Ordering::Relaxed) & bit != 0 {
            return self.raw(offset, len);
        }
        self.check(offset, len, crc, word, bit)
    }

    #[cold]
    fn check(&self, offset: u64, len: u64, crc: u32, word: &AtomicU64, bit: u64) -> &[u8] {
        let bytes = self.raw(offset, len);
        // Two threads may check the same brick at once; both get the same answer.
        if voxcast_format::checksum(bytes) == crc {
            word.fetch_or(bit, Ordering::Relaxed);
            bytes
        } else {
            self.error.set(format!(
                "{}: brick at offset {offset} fails its checksum",
                self.map.path().display()
            ));
            self.zeros.get(self.brick_bytes, len as usize)
        }
    }

    /// The first checksum error since opening, if any.
    pub fn error(&self) -> Option<String> {
        self.error.get()
    }
}

/// An anonymous, lazily filled region of bricks: the machinery behind [`ReadStore`] and the
/// in-place stores of [`TreeVolume::from_source`](crate::TreeVolume::from_source). Each brick
/// (starting on its own page) is filled by a caller-given filler the first time it is asked for,
/// by exactly one thread, through a lock-free per-brick state machine; a filler's error zeroes
/// the brick and is kept for the caller. The region is reserved without swap accounting
/// (`MAP_NORESERVE`) and costs memory only for the bricks filled.
pub(crate) struct LazyRegion {
    /// Owns the anonymous region; never touched through a reference after construction.
    _buf: Option<memmap2::MmapMut>,
    /// The region's base, taken once from the owning `MmapMut`: every access goes through it,
    /// so writers and readers of different bricks never meet in one Rust borrow.
    base: *mut u8,
    len: usize,
    /// Per page of the region (every brick starts on its own page): 0 not loaded, 1 loading,
    /// 2 ready, 3 ready and asked for since the last [`evict`](Self::evict), for the brick that
    /// starts there.
    state: Box<[AtomicU8]>,
    /// Woken when any brick becomes ready, for threads waiting on one another thread loads.
    ready: (Mutex<()>, Condvar),
    /// Bytes of bricks loaded now (filled and not evicted).
    loaded: AtomicU64,
    /// The bricks loaded now, (offset, length), in the order they were filled.
    filled: Mutex<Vec<(u64, u64)>>,
    error: FirstError,
}

// SAFETY: `base` points into the anonymous region owned by `_buf`, which lives as long as the
// region and is never moved or unmapped before it. Each brick's bytes are written by exactly one
// thread (the one that moved its state 0 -> 1) and read only after its state became 2
// (Release/Acquire); bricks never overlap (their owners lay them out dense and disjoint: the
// octree's validation checks a dataset's, `from_source` assigns its own), so sharing the region
// between threads never races on a byte.
unsafe impl Send for LazyRegion {}
// SAFETY: as for Send.
unsafe impl Sync for LazyRegion {}

impl LazyRegion {
    /// A region of `len` bytes (`name` for errors).
    pub(crate) fn new(len: u64, name: &Path) -> Result<LazyRegion, VolumeError> {
        let size = usize::try_from(len)
            .map_err(|_| VolumeError::Invalid(format!("{}: {len} bytes do not fit in memory", name.display())))?;
        let mut buf = if len == 0 {
            None
        } else {
            Some(
                MmapOptions::new()
                    .len(size)
                    .no_reserve_swap()
                    .map_anon()
                    .map_err(VolumeError::io(name))?,
            )
        };
        let base = buf.as_mut().map_or(std::ptr::null_mut(), |b| b.as_mut_ptr());
        let pages = len.div_ceil(voxcast_format::PAGE) as usize;
        Ok(LazyRegion {
            _buf: buf,
            base,
            len: size,
            state: zeroed_atomics(pages)?,
            ready: (Mutex::new(()), Condvar::new()),
            loaded: AtomicU64::new(0),
            filled: Mutex::new(Vec::new()),
            error: FirstError::default(),
        })
    }

    /// The `len` bytes of the brick at byte `offset` (page-aligned, inside the region: asserted),
    /// filled by `fill` on first use. `fill` returns a problem to record (the brick then reads
    /// as zeros). It runs with the brick marked loading: it may ask for *other* bricks of the
    /// region (a coarse brick filtered from finer ones), never for this one.
    pub(crate) fn brick(&self, offset: u64, len: u64, fill: impl FnOnce(&mut [u8]) -> Option<String>) -> &[u8] {
        assert!(!self.base.is_null(), "a stored brick implies a non-empty region");
        let (start, len) = (offset as usize, len as usize);
        assert!(start.is_multiple_of(voxcast_format::PAGE as usize) && start + len <= self.len);
        let state = &self.state[start / voxcast_format::PAGE as usize];
        let now = state.load(Ordering::Acquire);
        if now == 2 {
            // First use since the last eviction: marked used. An RMW, so a later Acquire load of
            // 3 still synchronizes with the filler's Release store (a release sequence).
            let _ = state.compare_exchange(2, 3, Ordering::Relaxed, Ordering::Relaxed);
        } else if now < 2 {
            if state
                .compare_exchange(0, 1, Ordering::AcqRel, Ordering::Acquire)
                .is_ok()
            {
                // SAFETY: state 1 makes this thread the only one touching this brick's bytes (no
                // reader looks at them before it becomes 2, bricks do not overlap), and the range
                // lies inside the region (asserted above).
                let dst = unsafe { std::slice::from_raw_parts_mut(self.base.add(start), len) };
                if let Some(p) = fill(&mut *dst) {
                    dst.fill(0);
                    self.error.set(p);
                }
                self.loaded.fetch_add(len as u64, Ordering::Relaxed);
                self.filled
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .push((offset, len as u64));
                let _guard = self.ready.0.lock().unwrap_or_else(|e| e.into_inner());
                state.store(3, Ordering::Release);
                self.ready.1.notify_all();
            } else {
                // Another thread is filling this brick: sleep until it is ready.
                let mut guard = self.ready.0.lock().unwrap_or_else(|e| e.into_inner());
                while state.load(Ordering::Acquire) < 2 {
                    guard = self.ready.1.wait(guard).unwrap_or_else(|e| e.into_inner());
                }
            }
        }
        // SAFETY: the brick is ready (state 2 or 3, acquired above): it is not written again
        // while `&self` lives (only `evict`, through `&mut self`, drops it), and it lies inside
        // the region (asserted above), which outlives `&self`.
        unsafe { std::slice::from_raw_parts(self.base.add(start), len) }
    }

    pub(crate) fn error(&self) -> Option<String> {
        self.error.get()
    }

    pub(crate) fn is_loaded(&self, offset: u64) -> bool {
        let page = (offset / voxcast_format::PAGE) as usize;
        self.state.get(page).is_some_and(|s| s.load(Ordering::Relaxed) >= 2)
    }

    /// Drop loaded bricks until at most `keep` bytes stay loaded: first those not asked for
    /// since the last call, then the others, each group in the order they were filled; a
    /// dropped brick's pages go back to the kernel and it is filled again when next asked for.
    /// Every brick kept counts as not asked for from now on. Returns the bytes dropped.
    pub(crate) fn evict(&mut self, keep: u64) -> u64 {
        let mut filled = std::mem::take(self.filled.get_mut().unwrap_or_else(|e| e.into_inner()));
        let mut left = *self.loaded.get_mut();
        let mut dropped = 0;
        let mut kept = Vec::with_capacity(filled.len());
        for used in [false, true] {
            // Both passes keep the fill order: the second walks what the first kept.
            let group = std::mem::take(if used { &mut kept } else { &mut filled });
            for (offset, len) in group {
                let page = (offset / voxcast_format::PAGE) as usize;
                let state = self.state[page].get_mut();
                let in_group = (*state == 3) == used;
                if !in_group || left <= keep {
                    kept.push((offset, len));
                    continue;
                }
                // SAFETY: `&mut self` means no slice of this region is borrowed and no brick is
                // being filled. `[offset, offset + len)` was filled by `brick`, which asserted
                // that it lies inside the region and starts on a page; the next brick starts on
                // a later page, so the kernel's rounding up to a page stays in this brick's.
                // MADV_DONTNEED on private anonymous memory makes its pages read as zeros again.
                let r =
                    unsafe { libc::madvise(self.base.add(offset as usize).cast(), len as usize, libc::MADV_DONTNEED) };
                if r != 0 {
                    kept.push((offset, len));
                    continue;
                }
                *state = 0;
                left -= len;
                dropped += len;
            }
        }
        for &(offset, _) in &kept {
            *self.state[(offset / voxcast_format::PAGE) as usize].get_mut() = 2;
        }
        *self.loaded.get_mut() = left;
        *self.filled.get_mut().unwrap_or_else(|e| e.into_inner()) = kept;
        dropped
    }

    pub(crate) fn loaded_bytes(&self) -> u64 {
        self.loaded.load(Ordering::Relaxed)
    }
}

/// The plain-read store for a data file: no file mapping. Bricks are read with `pread` into
/// private anonymous memory (a [`LazyRegion`]) the first time they are asked for, and their
/// checksum is checked then. A file that changes or shrinks after opening gives zeroed bricks
/// and a recorded error, never SIGBUS. Memory grows with the bricks touched (at most the data
/// file's size); the anonymous region is reserved without swap accounting (`MAP_NORESERVE`), so
/// a dataset larger than memory plus swap opens.
pub struct ReadStore {
    file: File,
    path: PathBuf,
    region: LazyRegion,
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
        Ok(ReadStore {
            file,
            path: path.to_path_buf(),
            region: LazyRegion::new(len, path)?,
        })
    }

    /// Drop loaded bricks until at most `keep` bytes stay loaded ([`LazyRegion::evict`]).
    pub(crate) fn evict(&mut self, keep: u64) -> u64 {
        self.region.evict(keep)
    }

    /// The `len` bytes of the brick at byte `offset` (page-aligned, inside the store; the
    /// octree's validation guarantees both, and this checks them), read and checked against
    /// `crc` on first use.
    pub fn brick(&self, offset: u64, len: u64, crc: u32) -> &[u8] {
        use std::os::unix::fs::FileExt;
        self.region
            .brick(offset, len, |dst| match self.file.read_exact_at(dst, offset) {
                Err(e) => Some(format!(
                    "{}: reading brick at offset {offset}: {e}",
                    self.path.display()
                )),
                Ok(()) if voxcast_format::checksum(dst) != crc => Some(format!(
                    "{}: brick at offset {offset} fails its checksum",
                    self.path.display()
                )),
                Ok(()) => None,
            })
    }

    /// The first read or checksum error since opening, if any.
    pub fn error(&self) -> Option<String> {
        self.region.error()
    }

    /// Whether the brick at byte `offset` has been read already.
    pub fn is_loaded(&self, offset: u64) -> bool {
        self.region.is_loaded(offset)
    }

    /// Bytes of bricks loaded so far.
    pub fn loaded_bytes(&self) -> u64 {
        self.region.loaded_bytes()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;
    use std::os::unix::io::AsRawFd;

    fn rss_bytes() -> u64 {
        let status = std::fs::read_to_string("/proc/self/status").unwrap();
        let line = status.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
        line.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() * 1024
    }

    /// The per-page tables of a large data file cost memory only where they are used: 1 GiB
    /// of states, one touched, adds far less than 1 GiB to the resident set.
    #[test]
    fn zeroed_tables_take_memory_only_where_used() {
        let before = rss_bytes();
        let t: Box<[AtomicU8]> = zeroed_atomics(1 << 30).unwrap();
        t[123_456_789].store(2, Ordering::Relaxed);
        assert!(t[..4096].iter().all(|a| a.load(Ordering::Relaxed) == 0));
        assert_eq!(t[123_456_789].load(Ordering::Relaxed), 2);
        let grown = rss_bytes().saturating_sub(before);
        assert!(grown < 64 << 20, "1 GiB zeroed table made {grown} bytes resident");
        let empty: Box<[AtomicU64]> = zeroed_atomics(0).unwrap();
        assert!(empty.is_empty());
    }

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

    fn meminfo_bytes(key: &str) -> u64 {
        let s = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
        let line = s.lines().find(|l| l.starts_with(key)).unwrap_or("");
        line.split_whitespace()
            .nth(1)
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0)
            * 1024
    }

    /// Issue 22 item 8: plain reads of a dataset larger than memory plus swap open (the private
    /// region is reserved without swap accounting); a sparse file stands in for the dataset.
    #[test]
    fn plain_reads_open_a_data_file_larger_than_memory_plus_swap() {
        let overcommit = std::fs::read_to_string("/proc/sys/vm/overcommit_memory").unwrap_or_default();
        if overcommit.trim() != "0" {
            let why = format!(
                "vm.overcommit_memory is {} (only 0 refuses without MAP_NORESERVE)",
                overcommit.trim()
            );
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "not skipped under CI=true: {why}"
            );
            eprintln!("skipped: {why}");
            return;
        }
        let brick = 1u64 << 20;
        let len = (2 * (meminfo_bytes("MemTotal:") + meminfo_bytes("SwapTotal:"))).div_ceil(brick) * brick;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big");
        if File::create(&path).and_then(|f| f.set_len(len)).is_err() {
            let why = format!("this filesystem cannot hold a sparse file of {len} bytes");
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "not skipped under CI=true: {why}"
            );
            eprintln!("skipped: {why}");
            return;
        }
        let store = ReadStore::open(&path, len).unwrap();
        // A brick near the end reads: zeros, as a sparse file holds, matching their checksum.
        let last = len - brick;
        assert!(store
            .brick(last, brick, voxcast_format::checksum(&vec![0u8; brick as usize]))
            .iter()
            .all(|&b| b == 0));
        assert_eq!(store.error(), None);
        assert_eq!(store.loaded_bytes(), brick);
    }

    /// Eviction drops the bricks not asked for since the last call first, then the others,
    /// each in fill order, down to what is kept; a dropped brick is filled again, with what its
    /// filler gives, and the memory it held goes back (the resident set shrinks).
    #[test]
    fn evicted_bricks_go_least_recent_first_and_fill_again() {
        let page = voxcast_format::PAGE;
        let brick = 16 * page; // 64 KiB
        let mut r = LazyRegion::new(8 * brick, Path::new("test")).unwrap();
        let fills = std::sync::atomic::AtomicU64::new(0);
        let get = |r: &LazyRegion, i: u64| {
            r.brick(i * brick, brick, |dst| {
                fills.fetch_add(1, Ordering::Relaxed);
                dst.fill(i as u8 + 1);
                None
            })[0]
        };
        for i in 0..6 {
            assert_eq!(get(&r, i), i as u8 + 1);
        }
        assert_eq!(r.evict(6 * brick), 0); // nothing over; every brick now counts as unused
        for i in [4, 1] {
            get(&r, i);
        }
        // Over by three bricks: the unused 0, 2, 3 go, in fill order; 5, 4 and 1 stay.
        assert_eq!(r.evict(3 * brick), 3 * brick);
        assert_eq!(r.loaded_bytes(), 3 * brick);
        assert!([1, 4, 5].iter().all(|&i| r.is_loaded(i * brick)));
        assert!([0, 2, 3].iter().all(|&i| !r.is_loaded(i * brick)));
        // None used since: down to one brick keeps the last filled (5 was filled after 1 and 4).
        assert_eq!(r.evict(brick), 2 * brick);
        assert!(r.is_loaded(5 * brick) && !r.is_loaded(brick) && !r.is_loaded(4 * brick));
        let before = fills.load(Ordering::Relaxed);
        assert_eq!(get(&r, 2), 3);
        assert_eq!(get(&r, 5), 6);
        assert_eq!(
            fills.load(Ordering::Relaxed),
            before + 1,
            "only the evicted brick is filled again"
        );
        // Memory comes back: 64 MiB filled, then evicted.
        let mut big = LazyRegion::new(64 << 20, Path::new("big")).unwrap();
        let rss0 = rss_bytes();
        for i in 0..64u64 {
            big.brick(i << 20, 1 << 20, |dst| {
                dst.fill(1);
                None
            });
        }
        let filled = rss_bytes();
        assert_eq!(big.evict(0), 64 << 20);
        let after = rss_bytes();
        assert!(
            filled > rss0 + (48 << 20) && after + (48 << 20) < filled,
            "rss {rss0} -> {filled} -> {after}"
        );
    }
}
