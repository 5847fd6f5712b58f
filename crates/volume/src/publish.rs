//! Publishing a converted dataset: the staging directory it is written into, the atomic
//! replacement of the final name, and the cleanup of what a killed writer left behind.
//!
//! The principal type is [`Staging`]. A writer first creates and `flock`s a lock file
//! `.NAME.voxcast-lock-ID`, then creates its staging directory `.NAME.voxcast-tmp-ID` next to it
//! (`ID` = `HOST-PID-N`: host name, process id, a per-process counter). The lock is held until
//! the writer has finished or given up, and the kernel releases it when the process dies, in any
//! PID namespace (and, through the NFS lock manager, on any host). So liveness is decided by the
//! lock alone, never by looking a process id up locally.
//!
//! Publishing exchanges the staging directory with the final name in one `renameat2(..,
//! RENAME_EXCHANGE)`: the name holds the old dataset before that call and the new one after, at
//! every instant. On a filesystem without exchange (NFS, for one), the new dataset is moved into
//! the old one's directory as a generation `.gen-ID` and a `current` link is renamed into place
//! over the old state (one atomic rename), so the name holds a complete dataset at every instant
//! there too; the old generation is deleted afterwards, by the writer or, if it was killed, by
//! the next cleanup. Cleanup never deletes the last complete copy of a dataset.

use crate::dataset::{current_generation, GENERATION_PREFIX};
use crate::{DatasetPaths, TreeVolume, VolumeError, CURRENT_LINK, DATA_FILE, META_FILE};
use std::fs::{File, OpenOptions};
use std::os::unix::ffi::OsStrExt;
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

const TMP_TAG: &str = ".voxcast-tmp-";
const OLD_TAG: &str = ".voxcast-old-";
const LOCK_TAG: &str = ".voxcast-lock-";
/// A `current` link being made, inside a dataset directory.
const LINK_TMP_PREFIX: &str = ".current-";

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// This host's name, reduced to `[A-Za-z0-9]` and at most 32 characters (so it can sit in a
/// file name and be split on `-`).
fn host_id() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: `buf` is writable for its whole length; gethostname NUL-terminates within it or
    // truncates, and we stop at the first NUL or the end.
    let rc = unsafe { libc::gethostname(buf.as_mut_ptr() as *mut libc::c_char, buf.len()) };
    let name: String = if rc == 0 {
        buf.iter()
            .take_while(|&&b| b != 0)
            .filter(|b| b.is_ascii_alphanumeric())
            .take(32)
            .map(|&b| b as char)
            .collect()
    } else {
        String::new()
    };
    if name.is_empty() {
        "host".to_string()
    } else {
        name
    }
}

/// Try to take an exclusive `flock` on `file` without waiting. `Ok(true)`: taken; `Ok(false)`:
/// someone holds it.
fn try_lock(file: &File) -> std::io::Result<bool> {
    // SAFETY: plain syscall on a descriptor we own.
    let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if rc == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Ok(false)
    } else {
        Err(e)
    }
}

fn fsync_dir(path: &Path) -> Result<(), VolumeError> {
    File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(VolumeError::io(path))
}

/// `renameat2(from, to, RENAME_EXCHANGE)`: swap two existing entries atomically.
fn exchange(from: &Path, to: &Path) -> std::io::Result<()> {
    let a = std::ffi::CString::new(from.as_os_str().as_bytes())?;
    let b = std::ffi::CString::new(to.as_os_str().as_bytes())?;
    // SAFETY: both are valid NUL-terminated paths that live across the call.
    let rc = unsafe {
        libc::syscall(
            libc::SYS_renameat2,
            libc::AT_FDCWD,
            a.as_ptr(),
            libc::AT_FDCWD,
            b.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Whether `err` says the filesystem (or kernel) has no `RENAME_EXCHANGE`.
fn exchange_unsupported(err: &std::io::Error) -> bool {
    matches!(
        err.raw_os_error(),
        Some(libc::EINVAL) | Some(libc::ENOSYS) | Some(libc::EOPNOTSUPP)
    )
}

/// Whether `dir` holds a dataset that opens (header, octree and lengths valid).
fn is_complete(dir: &Path) -> bool {
    DatasetPaths::new(dir).exists() && TreeVolume::open(dir).is_ok()
}

/// The final directory's parent (`.` for a bare name) and file name.
pub(crate) fn parent_and_name(out_dir: &Path) -> Result<(PathBuf, String), VolumeError> {
    let name = out_dir
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| VolumeError::Invalid(format!("output path {} has no usable file name", out_dir.display())))?
        .to_string();
    let parent = match out_dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    Ok((parent, name))
}

/// A locked staging directory for one dataset; removed (with its lock) on drop unless published.
pub struct Staging {
    parent: PathBuf,
    out_dir: PathBuf,
    path: PathBuf,
    lock_path: PathBuf,
    /// This writer's `HOST-PID-N`.
    id: String,
    /// The dataset's file name in `parent`.
    name: String,
    /// Holds the `flock` for as long as this writer lives.
    _lock: File,
    done: bool,
}

impl Staging {
    /// Create the lock file and the staging directory next to `out_dir`.
    pub fn create(out_dir: &Path) -> Result<Staging, VolumeError> {
        let (parent, name) = parent_and_name(out_dir)?;
        let id = format!(
            "{}-{}-{}",
            host_id(),
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed)
        );
        let lock_path = parent.join(format!(".{name}{LOCK_TAG}{id}"));
        let lock = OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(&lock_path)
            .map_err(|e| {
                VolumeError::Invalid(format!("cannot create the output next to {}: {e}", out_dir.display()))
            })?;
        // A cleaner may have taken the fresh, still unlocked file for a dead writer's and
        // removed it: then the lock would guard nothing, so check it is still the file there.
        let ours = |lock: &File| {
            use std::os::unix::fs::MetadataExt;
            match (lock.metadata(), std::fs::metadata(&lock_path)) {
                (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
                _ => false,
            }
        };
        if !matches!(try_lock(&lock), Ok(true)) || !ours(&lock) {
            let _ = std::fs::remove_file(&lock_path);
            return Err(VolumeError::Invalid(format!(
                "cannot lock {} (does the output folder's filesystem support file locks?)",
                lock_path.display()
            )));
        }
        let path = parent.join(format!(".{name}{TMP_TAG}{id}"));
        if let Err(e) = std::fs::create_dir(&path) {
            let _ = std::fs::remove_file(&lock_path);
            return Err(VolumeError::Invalid(format!(
                "cannot create the output next to {}: {e}",
                out_dir.display()
            )));
        }
        Ok(Staging {
            parent,
            out_dir: out_dir.to_path_buf(),
            path,
            lock_path,
            id,
            name,
            _lock: lock,
            done: false,
        })
    }

    /// The staging directory to write the dataset into.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Move the complete, fsynced dataset in the staging directory to the final name, replacing
    /// the dataset there when `replace` (the caller has checked it is one), then fsync the parent
    /// and delete the old dataset.
    pub fn publish(mut self, replace: bool) -> Result<(), VolumeError> {
        let out = self.out_dir.clone();
        if replace {
            match exchange(&self.path, &out) {
                Ok(()) => {
                    self.done = true;
                    fsync_dir(&self.parent)?;
                    // The staging path now holds the old dataset. Delete it only if it is one
                    // (someone could have swapped something else in under the name meanwhile).
                    if DatasetPaths::new(&self.path).exists() {
                        let _ = std::fs::remove_dir_all(&self.path);
                    }
                    return Ok(());
                }
                Err(e) if exchange_unsupported(&e) => {}
                Err(e) => return Err(VolumeError::io(&out)(e)),
            }
            self.publish_as_generation()?;
        } else {
            // Nothing there, or an empty directory: rename() over it is atomic.
            std::fs::rename(&self.path, &out).map_err(VolumeError::io(&out))?;
            self.done = true;
            fsync_dir(&self.parent)?;
        }
        Ok(())
    }

    /// Replacement without `RENAME_EXCHANGE`: the new dataset moves into the old one's directory
    /// as a generation `.gen-ID`, and a `current` link switches to it with one rename, so the name
    /// holds a complete dataset at every instant. Then the old generation is deleted.
    fn publish_as_generation(&mut self) -> Result<(), VolumeError> {
        let out = self.out_dir.clone();
        let generation = format!("{GENERATION_PREFIX}{}", self.id);
        let gen_path = out.join(&generation);
        let link_tmp = out.join(format!("{LINK_TMP_PREFIX}{}", self.id));
        std::fs::rename(&self.path, &gen_path).map_err(VolumeError::io(&out))?;
        // From here the staging folder is the generation (Drop removes it unless switched to).
        self.path = gen_path;
        std::os::unix::fs::symlink(&generation, &link_tmp).map_err(VolumeError::io(&link_tmp))?;
        if let Err(e) = std::fs::rename(&link_tmp, out.join(CURRENT_LINK)) {
            let _ = std::fs::remove_file(&link_tmp);
            return Err(VolumeError::io(&out)(e));
        }
        self.done = true;
        fsync_dir(&out)?;
        collect_generations(&self.parent, &self.name, &self.id);
        Ok(())
    }
}

/// Delete what is dead inside the dataset directory `parent/name`: once its `current` link names a
/// complete generation, the top-level files and every other generation or half-made link whose
/// writer is `done_id` (a writer past its switch, or a dead one) or has no lock file left (a
/// writer that has one is still live, or is collected when its own lock is).
fn collect_generations(parent: &Path, name: &str, done_id: &str) {
    let out = parent.join(name);
    let current = current_generation(&out);
    let Ok(entries) = std::fs::read_dir(&out) else {
        return;
    };
    let current_ok = current.as_ref().is_some_and(|g| is_complete(&out.join(g)));
    let writer_gone =
        |id: &str| id == done_id || std::fs::symlink_metadata(parent.join(format!(".{name}{LOCK_TAG}{id}"))).is_err();
    for entry in entries.flatten() {
        let file = entry.file_name();
        let Some(file) = file.to_str() else { continue };
        let path = entry.path();
        if let Some(id) = file.strip_prefix(GENERATION_PREFIX) {
            if current.as_deref() != Some(file) && writer_gone(id) {
                let _ = std::fs::remove_dir_all(&path);
            }
        } else if let Some(id) = file.strip_prefix(LINK_TMP_PREFIX) {
            if writer_gone(id) {
                let _ = std::fs::remove_file(&path);
            }
        } else if current_ok && (file == META_FILE || file == DATA_FILE) {
            let _ = std::fs::remove_file(&path);
        }
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.path);
        }
        // The lock goes last: until it is gone, no cleaner touches what this writer owns.
        let _ = std::fs::remove_file(&self.lock_path);
    }
}

/// One entry a writer leaves next to its dataset.
struct Leftover {
    name: String,
    id: String,
}

/// Split `.NAME<TAG>ID` into NAME and ID for one of the tags.
fn parse(entry: &str, tag: &str) -> Option<Leftover> {
    let rest = entry.strip_prefix('.')?;
    let at = rest.rfind(tag)?;
    let (name, id) = (&rest[..at], &rest[at + tag.len()..]);
    let mut parts = id.split('-');
    let ok = parts.next().is_some_and(|h| !h.is_empty())
        && parts.next().is_some_and(|p| p.parse::<u32>().is_ok())
        && parts.next().is_some_and(|n| n.parse::<u64>().is_ok())
        && parts.next().is_none();
    (ok && !name.is_empty()).then(|| Leftover {
        name: name.to_string(),
        id: id.to_string(),
    })
}

/// Clean up after dead writers in `parent`: for every lock file whose lock can be taken (its
/// writer is gone), restore the old dataset if the name it belongs to holds none, delete the
/// staging and old directories unless one is the last complete copy, and remove the lock file.
/// Entries of live writers (in this process or any other, any PID namespace) are never touched.
/// Returns the datasets restored.
pub fn recover(parent: &Path) -> Vec<PathBuf> {
    let mut restored = Vec::new();
    let Ok(entries) = std::fs::read_dir(parent) else {
        return restored;
    };
    let locks: Vec<Leftover> = entries
        .flatten()
        .filter_map(|e| e.file_name().to_str().and_then(|n| parse(n, LOCK_TAG)))
        .collect();
    for w in locks {
        let lock_path = parent.join(format!(".{}{LOCK_TAG}{}", w.name, w.id));
        let Ok(lock) = OpenOptions::new().read(true).write(true).open(&lock_path) else {
            continue;
        };
        if !matches!(try_lock(&lock), Ok(true)) {
            continue; // a live writer, or a filesystem that cannot tell: leave it
        }
        let out = parent.join(&w.name);
        let tmp = parent.join(format!(".{}{TMP_TAG}{}", w.name, w.id));
        let old = parent.join(format!(".{}{OLD_TAG}{}", w.name, w.id));
        if !is_complete(&out) && std::fs::symlink_metadata(&out).is_err() {
            // The name is empty: a kill between the two renames of an older build's fallback
            // (old aside, new in). Put the old one back
            // (the conversion did not finish, so the name keeps what it had), else the new one.
            for candidate in [&old, &tmp] {
                if is_complete(candidate) && std::fs::rename(candidate, &out).is_ok() {
                    let _ = fsync_dir(parent);
                    restored.push(out.clone());
                    break;
                }
            }
        }
        let keep_complete = !is_complete(&out);
        for dir in [&tmp, &old] {
            if std::fs::symlink_metadata(dir).is_ok() && !(keep_complete && is_complete(dir)) {
                let _ = std::fs::remove_dir_all(dir);
            }
        }
        collect_generations(parent, &w.name, &w.id);
        if std::fs::symlink_metadata(&tmp).is_err() && std::fs::symlink_metadata(&old).is_err() {
            let _ = std::fs::remove_file(&lock_path);
        }
    }
    restored
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leftover_names_parse() {
        let w = parse(".ct.vxc.voxcast-tmp-vm-123-4", TMP_TAG).unwrap();
        assert_eq!((w.name.as_str(), w.id.as_str()), ("ct.vxc", "vm-123-4"));
        assert!(
            parse(".ct.vxc.voxcast-tmp-123-4", TMP_TAG).is_none(),
            "old, lockless naming"
        );
        assert!(parse("ct.vxc", TMP_TAG).is_none());
        assert!(parse(".x.voxcast-lock-h-1-2", LOCK_TAG).is_some());
    }

    /// A lock held through another open file description (as another process would) keeps
    /// the writer's folder; once released, the folder goes.
    #[test]
    fn a_held_lock_keeps_the_folder_and_a_released_one_frees_it() {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("d.vxc");
        let staging = Staging::create(&out).unwrap();
        let dir = staging.path().to_path_buf();
        std::fs::write(dir.join("partial"), b"x").unwrap();
        assert!(recover(tmp.path()).is_empty());
        assert!(dir.is_dir(), "a live writer's folder was removed");
        // Simulate a killed writer: forget the guard (no drop), then release the lock.
        let lock_path = staging.lock_path.clone();
        let lock = staging._lock.try_clone().unwrap();
        std::mem::forget(staging);
        // SAFETY: plain syscall on a descriptor we own.
        unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_UN) };
        drop(lock);
        recover(tmp.path());
        assert!(!dir.exists(), "a dead writer's folder stayed");
        assert!(!lock_path.exists(), "a dead writer's lock file stayed");
    }
}
