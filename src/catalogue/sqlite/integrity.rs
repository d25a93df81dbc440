//! What a SQLite catalogue file is fit for before drivemeta writes to it: whole (SQLite's own
//! page checks), reachable through one name only, and writable where it lies.
//!
//! - **Damage.** A damaged page is not noticed until something reads it, so a writing command
//!   runs `PRAGMA quick_check` first on a catalogue small enough for it to be quick
//!   ([`QUICK_CHECK_MAX_BYTES`], 256 MiB: about 800 k frames, 1.2 s when cached;
//!   `DRIVEMETA_CHECK_UP_TO_MIB` changes it); larger ones are checked on demand (`drivemeta
//!   catalogue check`), since the check reads every page. Wherever SQLite reports damage later
//!   (`SQLITE_CORRUPT`, `SQLITE_NOTADB`), the error says what to do next.
//! - **Checked once per change from outside.** A command that found the file whole (checked,
//!   or unchanged since) records, once it has closed the file, what the file is then: its
//!   inode, size, modification and change times, and its WAL's ([`Seal`], in
//!   `<catalogue>.checked`). The next writing command skips the check where the file is still
//!   exactly that: only drivemeta's own transactions touched it since it was last found
//!   whole. Anything else that writes it (a copy over it, a restore, another program, a
//!   command killed mid-way, which records nothing) changes the change time at least, and
//!   the check runs again. Damage that no write made (a failing disk) is what `drivemeta
//!   catalogue check` is for.
//! - **Hard links.** SQLite names its journal and WAL after the path it was given: a database
//!   reached through two hard links has two WALs, and two writers corrupt it. Such a file is
//!   refused.
//! - **Read-only places** (a read-only mount, a file or folder without write permission): the
//!   commands that only read open the catalogue read-only (immutable where no WAL is waiting,
//!   since no `-shm` can be made there); the others are refused with what works instead.

use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::MetadataExt;
use std::path::Path;

/// Catalogues up to this size are checked before a writing command touches them, unless
/// `DRIVEMETA_CHECK_UP_TO_MIB` says another size (0: never).
pub const QUICK_CHECK_MAX_BYTES: u64 = 256 * 1024 * 1024;

/// What a file is at one moment, as the kernel keeps it: any write, rename over it or copy
/// onto it changes one of these (the change time cannot be set back by a program).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub(crate) struct FileState {
    dev: u64,
    ino: u64,
    size: u64,
    mtime_ns: i128,
    ctime_ns: i128,
}

impl FileState {
    fn of(path: &Path) -> Option<FileState> {
        let meta = std::fs::metadata(path).ok()?;
        let ns = |seconds: i64, nanos: i64| i128::from(seconds) * 1_000_000_000 + i128::from(nanos);
        Some(FileState {
            dev: meta.dev(),
            ino: meta.ino(),
            size: meta.len(),
            mtime_ns: ns(meta.mtime(), meta.mtime_nsec()),
            ctime_ns: ns(meta.ctime(), meta.ctime_nsec()),
        })
    }
}

/// A catalogue file and its write-ahead log as they were when last known whole.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub(crate) struct Seal {
    main: FileState,
    wal: Option<FileState>,
}

impl Seal {
    /// The catalogue's files as they are now (`None`: it cannot be read).
    pub(crate) fn now(catalogue: &Path) -> Option<Seal> {
        // An empty log holds nothing (SQLite makes one, empty, when it opens the file).
        let wal = FileState::of(&sibling(catalogue, "-wal")).filter(|wal| wal.size > 0);
        Some(Seal { main: FileState::of(catalogue)?, wal })
    }

    /// The seal recorded beside the catalogue, if any and readable.
    pub(crate) fn recorded(catalogue: &Path) -> Option<Seal> {
        let text = std::fs::read_to_string(seal_path(catalogue)).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// Records this seal beside the catalogue (written whole under another name, then
    /// renamed: a reader never sees half of one). A failure only means the next command checks.
    pub(crate) fn record(&self, catalogue: &Path) {
        let path = seal_path(catalogue);
        // Named by process: two commands closing at once each rename a whole seal of their own.
        let temporary = sibling(&path, &format!(".{}.tmp", std::process::id()));
        let written = serde_json::to_string(self)
            .map_err(std::io::Error::other)
            .and_then(|text| std::fs::write(&temporary, text))
            .and_then(|()| std::fs::rename(&temporary, &path));
        if let Err(error) = written {
            tracing::debug!("could not record that {} is whole ({error}); the next command checks it", path.display());
            let _ = std::fs::remove_file(&temporary);
        }
    }
}

/// `<catalogue>.checked`, named after the catalogue's canonical path like its lock.
pub(crate) fn seal_path(catalogue: &Path) -> std::path::PathBuf {
    super::lock::sidecar_path(catalogue, ".checked")
}

fn sibling(path: &Path, suffix: &str) -> std::path::PathBuf {
    let mut name = path.as_os_str().to_os_string();
    name.push(suffix);
    name.into()
}

/// The size up to which writing commands check a catalogue first.
pub(crate) fn quick_check_up_to() -> u64 {
    std::env::var("DRIVEMETA_CHECK_UP_TO_MIB")
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok())
        .map_or(QUICK_CHECK_MAX_BYTES, |mib| mib.saturating_mul(1024 * 1024))
}

/// What to do about a damaged SQLite catalogue, for an error whose SQLite code says damage;
/// empty for any other error, and on PostgreSQL (whose error codes are not SQLite's).
pub(crate) fn damage_hint(error: &sqlx::Error, catalogue: &crate::catalogue::Location) -> String {
    match catalogue.sqlite_file() {
        Some(path) if is_damage(error) => format!(
            " (the catalogue file is damaged; this command's changes were not kept. Restore it from a backup, or \
             salvage what SQLite can still read: `sqlite3 {} .recover | sqlite3 NEW.sqlite`; `drivemeta catalogue \
             check` lists the damage)",
            path.display()
        ),
        _ => String::new(),
    }
}

/// Whether SQLite's error says the file is damaged.
pub(crate) fn is_damage(error: &sqlx::Error) -> bool {
    let code = error.as_database_error().and_then(|e| e.code()).unwrap_or_default();
    // 11: SQLITE_CORRUPT, 26: SQLITE_NOTADB (extended codes keep the primary one's low byte).
    let primary = code.parse::<i64>().map(|c| c & 0xff).unwrap_or(0);
    primary == 11 || primary == 26
}

/// How many names (hard links) the file has; 1 where it does not exist yet.
pub(crate) fn links(path: &Path) -> u64 {
    std::fs::metadata(path).map(|m| m.nlink()).unwrap_or(1)
}

/// Whether the process may write `path` (and create files beside it: the journal, `-wal`,
/// `-shm`). `access(2)` answers for a read-only filesystem too, even for root.
pub(crate) fn writable(path: &Path) -> bool {
    let folder = match path.parent() {
        Some(folder) if !folder.as_os_str().is_empty() => folder,
        _ => Path::new("."),
    };
    let may_write = |p: &Path| {
        std::ffi::CString::new(p.as_os_str().as_bytes())
            // SAFETY: a valid NUL-terminated path; access(2) only reads it.
            .is_ok_and(|c| unsafe { libc::access(c.as_ptr(), libc::W_OK) } == 0)
    };
    may_write(folder) && (!path.exists() || may_write(path))
}

/// Whether a write-ahead log with content waits beside the catalogue (then it cannot be
/// opened immutable: the log's commits would be missed).
pub(crate) fn wal_waiting(path: &Path) -> bool {
    std::fs::metadata(sibling(path, "-wal")).is_ok_and(|m| m.len() > 0)
}

/// The result lines of `PRAGMA quick_check` / `integrity_check`: `["ok"]` for a whole file.
/// Where the damage stops SQLite's check itself, the lines so far and why it stopped.
pub(crate) async fn check(pool: &sqlx::SqlitePool, quick: bool, limit: u32) -> Result<Vec<String>, sqlx::Error> {
    use futures_util::TryStreamExt;
    let pragma = if quick { "quick_check" } else { "integrity_check" };
    let sql = format!("PRAGMA {pragma}({limit})");
    let mut lines = Vec::new();
    let mut rows = sqlx::query_scalar::<_, String>(sqlx::AssertSqlSafe(sql)).fetch(pool);
    loop {
        match rows.try_next().await {
            // SQLite puts several findings in one row at times.
            Ok(Some(line)) => lines.extend(line.lines().map(str::to_string)),
            Ok(None) => return Ok(lines),
            Err(error) if is_damage(&error) => {
                lines.push(format!(
                    "the check stopped: {}",
                    error.as_database_error().map_or(error.to_string(), |e| e.message().to_string())
                ));
                return Ok(lines);
            }
            Err(error) => return Err(error),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn links_and_write_access_are_read_from_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.sqlite");
        assert_eq!(links(&file), 1, "not there yet");
        assert!(writable(&file), "a new file in a writable folder");
        std::fs::write(&file, b"x").unwrap();
        std::fs::hard_link(&file, dir.path().join("other.sqlite")).unwrap();
        assert_eq!(links(&file), 2);
        assert!(!wal_waiting(&file));
        std::fs::write(dir.path().join("c.sqlite-wal"), b"frames").unwrap();
        assert!(wal_waiting(&file));
        // A read-only mount is tested end to end (tests/integration/catalogue_file.rs).
    }
}
