//! The reader's connection to a SQLite catalogue ([`ReadConnection`]): read-only, immutable
//! where the file cannot be written and no WAL waits.

use std::path::Path;

use crate::catalogue::Location;
use crate::catalogue::reader::{ReadConnection, ReadError};
use crate::contract::ValueRef;

/// A read-only connection to a SQLite catalogue; where the file cannot be written (a
/// read-only mount) and no WAL waits, immutable, since SQLite could not make its `-shm` there.
pub(in crate::catalogue) fn open_sqlite_read_only(path: &Path) -> rusqlite::Result<rusqlite::Connection> {
    use rusqlite::OpenFlags;
    let flags = OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX;
    if super::integrity::writable(path) || super::integrity::wal_waiting(path) {
        let connection = rusqlite::Connection::open_with_flags(path, flags)?;
        // Reading the WAL's index may need its `-shm` made first, which a full disk refuses:
        // where no WAL waits, nothing has the file open in WAL mode, and immutable reads it.
        match connection.query_row("SELECT count(*) FROM sqlite_master", [], |_| Ok(())) {
            Ok(()) => return Ok(connection),
            Err(error) if super::integrity::wal_waiting(path) => return Err(error),
            Err(_) => drop(connection),
        }
    }
    let absolute = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
    // A URI: the path's reserved characters escaped.
    let mut uri = String::from("file:");
    for byte in absolute.as_os_str().as_encoded_bytes() {
        match byte {
            b'%' | b'?' | b'#' => uri.push_str(&format!("%{byte:02X}")),
            b if b.is_ascii() => uri.push(*b as char),
            _ => uri.push_str(&format!("%{byte:02X}")),
        }
    }
    uri.push_str("?immutable=1");
    rusqlite::Connection::open_with_flags(uri, flags | OpenFlags::SQLITE_OPEN_URI)
}

/// Opens the file at `path` for the reader.
pub(in crate::catalogue) fn open(path: &Path, location: &Location) -> Result<Box<dyn ReadConnection>, ReadError> {
    let connection = open_sqlite_read_only(path).map_err(|source| read_error(location.clone(), source))?;
    Ok(Box::new(SqliteReader { connection, location: location.clone() }))
}

struct SqliteReader {
    connection: rusqlite::Connection,
    location: Location,
}

impl ReadConnection for SqliteReader {
    fn is_shared(&self) -> bool {
        false
    }

    fn check(&mut self, sql: &str) -> Result<(), ReadError> {
        let catalogue = self.location.clone();
        self.connection.prepare(sql).map(drop).map_err(|source| read_error(catalogue, source))
    }

    fn for_each_row(&mut self, sql: &str, each: &mut dyn FnMut(&[ValueRef<'_>]) -> bool) -> Result<(), ReadError> {
        let catalogue = self.location.clone();
        let connection = &mut self.connection;
        let sqlite = |source| read_error(catalogue.clone(), source);
        let mut statement = connection.prepare(sql).map_err(sqlite)?;
        let columns = statement.column_count();
        let mut rows = statement.query([]).map_err(sqlite)?;
        while let Some(row) = rows.next().map_err(sqlite)? {
            let cells =
                (0..columns).map(|i| row.get_ref(i).map(from_sqlite)).collect::<Result<Vec<_>, _>>().map_err(sqlite)?;
            if !each(&cells) {
                break;
            }
        }
        Ok(())
    }
}

/// The reader's error for SQLite's: the database's own message kept apart (a refused query's,
/// without the statement).
fn read_error(catalogue: Location, source: rusqlite::Error) -> ReadError {
    let message = match &source {
        rusqlite::Error::SqlInputError { msg, .. } => msg.clone(),
        other => other.to_string(),
    };
    ReadError::Sqlite { catalogue, message, source: source.into() }
}

/// A SQLite cell as drivemeta's value reference (the same five kinds).
fn from_sqlite(value: rusqlite::types::ValueRef<'_>) -> ValueRef<'_> {
    use rusqlite::types::ValueRef as Sqlite;
    match value {
        Sqlite::Null => ValueRef::Null,
        Sqlite::Integer(v) => ValueRef::Integer(v),
        Sqlite::Real(v) => ValueRef::Real(v),
        Sqlite::Text(bytes) => ValueRef::Text(bytes),
        Sqlite::Blob(bytes) => ValueRef::Blob(bytes),
    }
}
