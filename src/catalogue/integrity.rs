//! What a SQLite catalogue file is fit for before drivemeta writes to it: whole (SQLite's own
//! page checks), reachable through one name only, and writable where it lies.
//!
//! - **Damage.** A damaged page is not noticed until something reads it, so a writing command
//!   runs `PRAGMA quick_check` first on a catalogue small enough for it to be quick
//!   ([`QUICK_CHECK_MAX_BYTES`], 256 MiB: about 800 k frames, 1.2 s when cached;
//!   `DRIVEMETA_CHECK_UP_TO_MIB` changes it); larger ones are checked on demand (`drivemeta
//!   catalogue check`), since the check reads every page. Wherever SQLite reports damage later
//!   (`SQLITE_CORRUPT`, `SQLITE_NOTADB`), the error says what to do next.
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

/// The size up to which writing commands check a catalogue first.
pub(crate) fn quick_check_up_to() -> u64 {
    std::env::var("DRIVEMETA_CHECK_UP_TO_MIB")
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok())
        .map_or(QUICK_CHECK_MAX_BYTES, |mib| mib.saturating_mul(1024 * 1024))
}

/// What to do about a damaged SQLite catalogue, for an error whose SQLite code says damage;
/// empty for any other error, and on PostgreSQL (whose error codes are not SQLite's).
pub(crate) fn damage_hint(error: &sqlx::Error, catalogue: &super::Location) -> String {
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
fn is_damage(error: &sqlx::Error) -> bool {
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
    let mut wal = path.as_os_str().to_os_string();
    wal.push("-wal");
    std::fs::metadata(wal).is_ok_and(|m| m.len() > 0)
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
