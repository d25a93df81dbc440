//! The run lock: one `drivemeta run` per catalogue at a time.
//!
//! SQLite transactions already keep concurrent writers from corrupting the file; the lock
//! keeps two runs from doing the same work twice. It is an OS file lock on
//! `<catalogue>.lock`, released by the kernel when the process ends however it ends
//! (kill -9 included), so it can never go stale. The file records the holder for messages.
//! Ingest and status do not take it.
//!
//! The lock file is named after the catalogue's canonical path (symbolic links and `..`
//! resolved), so that two runs reaching one file through different names (a symlink, a
//! relative and an absolute path) take the same lock.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error(
        "another `drivemeta run` is working on {catalogue} ({holder}); it was refused so that no frame is annotated twice. Wait for it to finish (`drivemeta status` shows its progress), or pass --wait to queue behind it"
    )]
    Busy { catalogue: PathBuf, holder: String },
    #[error("cannot use the lock file {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

/// Held while a run works; dropping it releases the lock.
#[derive(Debug)]
pub struct RunLock {
    _file: File,
}

pub fn lock_path(catalogue: &Path) -> PathBuf {
    sidecar_path(catalogue, ".lock")
}

/// A file of drivemeta's beside the catalogue (its lock, its integrity seal): the catalogue's
/// canonical path with `suffix` appended.
pub(crate) fn sidecar_path(catalogue: &Path, suffix: &str) -> PathBuf {
    // What the file is, not what it is called: a catalogue not created yet has its folder
    // resolved instead.
    let canonical = std::fs::canonicalize(catalogue).unwrap_or_else(|_| {
        match (catalogue.parent().and_then(|p| std::fs::canonicalize(p).ok()), catalogue.file_name()) {
            (Some(folder), Some(name)) => folder.join(name),
            _ => catalogue.to_path_buf(),
        }
    });
    let mut name = canonical.into_os_string();
    name.push(suffix);
    PathBuf::from(name)
}

impl RunLock {
    /// Takes the lock, or fails at once with who holds it (`wait`: blocks until free).
    pub fn acquire(catalogue: &Path, wait: bool) -> Result<RunLock, LockError> {
        let path = lock_path(catalogue);
        let io = |source| LockError::Io { path: path.clone(), source };
        let mut file =
            OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path).map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) if wait => {
                tracing::info!(
                    "waiting for the run holding {} to finish ({})",
                    catalogue.display(),
                    read_holder(&mut file)
                );
                file.lock().map_err(io)?;
            }
            Err(TryLockError::WouldBlock) => {
                return Err(LockError::Busy { catalogue: catalogue.to_path_buf(), holder: read_holder(&mut file) });
            }
            Err(TryLockError::Error(error)) => return Err(io(error)),
        }
        let holder = format!(
            "pid {} since {}",
            std::process::id(),
            chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true)
        );
        file.set_len(0).map_err(io)?;
        file.rewind().map_err(io)?;
        file.write_all(holder.as_bytes()).map_err(io)?;
        Ok(RunLock { _file: file })
    }

    /// Who holds the lock, if anyone (for `status`).
    pub fn holder(catalogue: &Path) -> Option<String> {
        let mut file = File::open(lock_path(catalogue)).ok()?;
        match file.try_lock_shared() {
            Ok(()) => None,
            Err(_) => Some(read_holder(&mut file)),
        }
    }
}

/// Held while a process opens (checks, creates, migrates) a SQLite catalogue, so that
/// processes opening one catalogue at once take turns. A POSIX record lock (`fcntl`) on the
/// first byte of the lock file: on Linux independent of the run lock's `flock` on the same
/// file, so a run in progress does not hold up another command's opening. Released when
/// dropped (the descriptor closes) or when the process ends.
pub(crate) struct OpeningLock {
    _file: File,
}

impl OpeningLock {
    pub(crate) fn acquire(catalogue: &Path) -> std::io::Result<OpeningLock> {
        use std::os::fd::AsRawFd;
        let file = OpenOptions::new().read(true).write(true).create(true).truncate(false).open(lock_path(catalogue))?;
        // SAFETY: a zeroed `flock` is a valid value; the fields set describe byte 0.
        let mut region: libc::flock = unsafe { std::mem::zeroed() };
        region.l_type = libc::F_WRLCK as libc::c_short;
        region.l_whence = libc::SEEK_SET as libc::c_short;
        region.l_start = 0;
        region.l_len = 1;
        loop {
            // SAFETY: a valid descriptor and a valid `flock`; F_SETLKW waits for the lock.
            if unsafe { libc::fcntl(file.as_raw_fd(), libc::F_SETLKW, &region) } == 0 {
                return Ok(OpeningLock { _file: file });
            }
            let error = std::io::Error::last_os_error();
            if error.kind() != std::io::ErrorKind::Interrupted {
                return Err(error);
            }
        }
    }
}

fn read_holder(file: &mut File) -> String {
    let mut text = String::new();
    let _ = file.rewind();
    let _ = file.read_to_string(&mut text);
    if text.trim().is_empty() { "holder unknown".into() } else { text.trim().to_string() }
}
