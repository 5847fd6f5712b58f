//! Compressed single streams (gzip NRRD and NIfTI) cannot be read at random. For a converter
//! that reads in order ([`ImportOptions::forward`]) they are decompressed as they are read;
//! otherwise they are decompressed once, at open, into an unnamed temporary file (deleted when
//! the source is dropped) in the temporary directory of [`ImportOptions`], and the volume is
//! then served from it with random access. Only the bytes the header declares are decompressed (a decompression bomb
//! stops there), and they must fit both the cap `max_temp_bytes` and the free space of the disk.

use crate::error::ImportError;
use crate::ImportOptions;
use std::ffi::CString;
use std::fs::File;
use std::io::{Read, Write};
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};

/// Bytes of compressed input read per system call: large enough that reading costs little next
/// to inflating (the default 8 KiB buffer took one call per 8 KiB).
pub const READ_BUFFER: usize = 1 << 20;

/// The directory that temporary copies go to.
pub fn temp_dir(opts: &ImportOptions) -> PathBuf {
    opts.temp_dir.clone().unwrap_or_else(std::env::temp_dir)
}

/// Free bytes for an unprivileged writer on the filesystem holding `dir`, if known.
fn free_bytes(dir: &Path) -> Option<u64> {
    let c = CString::new(dir.as_os_str().as_bytes()).ok()?;
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `c` is a valid NUL-terminated path and `st` a properly sized out-parameter.
    let rc = unsafe { libc::statvfs(c.as_ptr(), &mut st) };
    (rc == 0).then(|| (st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
}

/// Skip `skip` bytes of `reader`, then copy exactly `len` bytes into a new temporary file.
pub fn to_temp(
    path: &Path,
    mut reader: impl Read,
    skip: u64,
    len: u64,
    opts: &ImportOptions,
) -> Result<File, ImportError> {
    let dir = temp_dir(opts);
    if len > opts.max_temp_bytes {
        return Err(ImportError::limit(
            path,
            format!(
                "decompressing needs {len} bytes of temporary space, above the cap of {} (raise --max-temp)",
                opts.max_temp_bytes
            ),
        ));
    }
    if let Some(free) = free_bytes(&dir) {
        if free < len {
            return Err(ImportError::limit(
                path,
                format!(
                    "decompressing needs {len} bytes but {} has only {free} free (choose another --temp-dir)",
                    dir.display()
                ),
            ));
        }
    }
    let read_err = |e: std::io::Error| ImportError::invalid(path, format!("compressed stream: {e}"));
    let skipped = std::io::copy(&mut (&mut reader).take(skip), &mut std::io::sink()).map_err(read_err)?;
    if skipped < skip {
        return Err(ImportError::invalid(
            path,
            format!("compressed stream ends after {skipped} bytes, before the data at {skip}"),
        ));
    }
    let mut file = tempfile::tempfile_in(&dir).map_err(ImportError::io(&dir))?;
    let mut limited = reader.take(len);
    let mut buf = vec![0u8; 1 << 20];
    let mut done = 0u64;
    loop {
        let n = limited.read(&mut buf).map_err(read_err)?;
        if n == 0 {
            break;
        }
        file.write_all(&buf[..n]).map_err(ImportError::io(&dir))?;
        done += n as u64;
    }
    if done < len {
        return Err(ImportError::invalid(
            path,
            format!("compressed data holds {done} bytes but the header needs {len} (truncated?)"),
        ));
    }
    // Read on by one byte so that a stream cut off right after the data (no trailer, bad CRC)
    // is reported; trailing data after the declared bytes is ignored.
    let mut rest = limited.into_inner();
    rest.read(&mut buf[..1])
        .map_err(|e| ImportError::invalid(path, format!("compressed stream is corrupt after the data: {e}")))?;
    file.flush().map_err(ImportError::io(&dir))?;
    Ok(file)
}
