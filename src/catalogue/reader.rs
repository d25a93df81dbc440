//! A read-only, streamed reader of a catalogue on either database, for `export` and `report`:
//! rows arrive one at a time as drivemeta's own value references ([`ValueRef`]) on both, so
//! their consumers are written once, know no database's types, and memory stays flat however
//! many rows a query returns.
//!
//! Nothing can be written through it: SQLite is opened read-only, and a PostgreSQL session
//! runs every statement in a read-only transaction (`default_transaction_read_only`), so a
//! user's `--where` expression cannot change the catalogue. Blocking: call it off the async
//! threads (`spawn_blocking`); PostgreSQL's rows are awaited on the caller's runtime.

use std::path::Path;

use futures_util::TryStreamExt;
use sqlx::{Column, ConnectOptions, Executor, Row, TypeInfo};

use super::Location;
use crate::contract::{Value, ValueRef};

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("catalogue {catalogue}: {source}")]
    Sqlite { catalogue: Location, source: rusqlite::Error },
    #[error("catalogue {catalogue}: {}", super::sql_text(source))]
    Postgres { catalogue: Location, source: sqlx::Error },
    #[error("catalogue {catalogue}: {why}")]
    Unreachable { catalogue: Location, why: String },
    #[error("catalogue {catalogue}: column {column} has type {type_name}, which drivemeta does not read")]
    UnknownType { catalogue: Location, column: String, type_name: String },
}

impl ReadError {
    /// The database's own message (for a query it refused).
    pub fn database_message(&self) -> String {
        match self {
            ReadError::Sqlite { source: rusqlite::Error::SqlInputError { msg, .. }, .. } => msg.clone(),
            ReadError::Sqlite { source, .. } => source.to_string(),
            ReadError::Postgres { source: sqlx::Error::Database(error), .. } => error.message().to_string(),
            ReadError::Postgres { source, .. } => source.to_string(),
            other => other.to_string(),
        }
    }
}

/// A read-only connection to a SQLite catalogue; where the file cannot be written (a
/// read-only mount) and no WAL waits, immutable, since SQLite could not make its `-shm` there.
pub(crate) fn open_sqlite_read_only(path: &Path) -> rusqlite::Result<rusqlite::Connection> {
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

pub struct CatalogueReader {
    connection: ReaderConnection,
    location: Location,
}

enum ReaderConnection {
    Sqlite(rusqlite::Connection),
    Postgres { runtime: tokio::runtime::Handle, connection: Box<sqlx::PgConnection> },
}

impl CatalogueReader {
    /// Opens the catalogue at `location` (a SQLite file or a PostgreSQL database) for reading.
    /// PostgreSQL needs a Tokio runtime: the current one.
    pub fn open(location: &Location) -> Result<CatalogueReader, ReadError> {
        let connection = match location {
            Location::Postgres(url) => {
                let url = url.connect_to();
                let url = url.as_ref();
                let runtime = tokio::runtime::Handle::current();
                let error = |source| ReadError::Postgres { catalogue: location.clone(), source };
                let options = url
                    .parse::<sqlx::postgres::PgConnectOptions>()
                    .map_err(error)?
                    .disable_statement_logging()
                    .options([("default_transaction_read_only", "on"), ("jit", "off")]);
                let connection = runtime
                    .block_on(super::postgres::connect_once(url, &options))
                    .map_err(|why| ReadError::Unreachable { catalogue: location.clone(), why })?;
                ReaderConnection::Postgres { runtime, connection: Box::new(connection) }
            }
            Location::Sqlite(path) => ReaderConnection::Sqlite(
                open_sqlite_read_only(path)
                    .map_err(|source| ReadError::Sqlite { catalogue: location.clone(), source })?,
            ),
        };
        Ok(CatalogueReader { connection, location: location.clone() })
    }

    pub fn is_postgres(&self) -> bool {
        matches!(self.connection, ReaderConnection::Postgres { .. })
    }

    /// Compiles `sql` without running it: an error says why the database refuses it.
    pub fn check(&mut self, sql: &str) -> Result<(), ReadError> {
        let catalogue = self.location.clone();
        match &mut self.connection {
            ReaderConnection::Sqlite(connection) => {
                connection.prepare(sql).map(drop).map_err(|source| ReadError::Sqlite { catalogue, source })
            }
            ReaderConnection::Postgres { runtime, connection } => runtime
                .block_on(connection.prepare(sqlx::SqlSafeStr::into_sql_str(sqlx::AssertSqlSafe(sql.to_string()))))
                .map(drop)
                .map_err(|source| ReadError::Postgres { catalogue, source }),
        }
    }

    /// A query's single integer (a count).
    pub fn integer(&mut self, sql: &str) -> Result<i64, ReadError> {
        let mut found = None;
        self.for_each_row(sql, |row| {
            if let Some(ValueRef::Integer(value)) = row.first() {
                found = Some(*value);
            }
            Ok::<_, ReadError>(())
        })?;
        Ok(found.unwrap_or(0))
    }

    /// Calls `each` with every row of `sql`, in order, until it returns an error (which is
    /// passed on).
    pub fn for_each_row<E: From<ReadError>>(
        &mut self,
        sql: &str,
        mut each: impl FnMut(&[ValueRef<'_>]) -> Result<(), E>,
    ) -> Result<(), E> {
        let catalogue = self.location.clone();
        match &mut self.connection {
            ReaderConnection::Sqlite(connection) => {
                let sqlite = |source| ReadError::Sqlite { catalogue: catalogue.clone(), source };
                let mut statement = connection.prepare(sql).map_err(sqlite)?;
                let columns = statement.column_count();
                let mut rows = statement.query([]).map_err(sqlite)?;
                while let Some(row) = rows.next().map_err(sqlite)? {
                    let cells = (0..columns)
                        .map(|i| row.get_ref(i).map(from_sqlite))
                        .collect::<Result<Vec<_>, _>>()
                        .map_err(sqlite)?;
                    each(&cells)?;
                }
                Ok(())
            }
            ReaderConnection::Postgres { runtime, connection } => {
                let postgres = |source| ReadError::Postgres { catalogue: catalogue.clone(), source };
                let mut rows = sqlx::query(sqlx::AssertSqlSafe(sql)).fetch(connection.as_mut());
                let mut values: Vec<Value> = Vec::new();
                while let Some(row) = runtime.block_on(rows.try_next()).map_err(postgres)? {
                    values.clear();
                    for (i, column) in row.columns().iter().enumerate() {
                        values.push(postgres_value(&row, i, column.type_info().name()).map_err(|e| match e {
                            Some(source) => postgres(source),
                            None => ReadError::UnknownType {
                                catalogue: catalogue.clone(),
                                column: column.name().to_string(),
                                type_name: column.type_info().name().to_string(),
                            },
                        })?);
                    }
                    let cells: Vec<ValueRef<'_>> = values.iter().map(ValueRef::from).collect();
                    each(&cells)?;
                }
                Ok(())
            }
        }
    }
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

/// A PostgreSQL cell as drivemeta's value (booleans as 0/1, as SQLite stores them);
/// `Err(None)`: a type drivemeta does not read.
fn postgres_value(row: &sqlx::postgres::PgRow, i: usize, type_name: &str) -> Result<Value, Option<sqlx::Error>> {
    let value = match type_name {
        "INT8" => row.try_get::<Option<i64>, _>(i).map_err(Some)?.map(Value::Integer),
        "INT4" => row.try_get::<Option<i32>, _>(i).map_err(Some)?.map(|v| Value::Integer(v.into())),
        "INT2" => row.try_get::<Option<i16>, _>(i).map_err(Some)?.map(|v| Value::Integer(v.into())),
        "BOOL" => row.try_get::<Option<bool>, _>(i).map_err(Some)?.map(|v| Value::Integer(v.into())),
        "FLOAT8" => row.try_get::<Option<f64>, _>(i).map_err(Some)?.map(Value::Real),
        "FLOAT4" => row.try_get::<Option<f32>, _>(i).map_err(Some)?.map(|v| Value::Real(v.into())),
        "TEXT" | "VARCHAR" | "NAME" | "BPCHAR" => {
            row.try_get::<Option<String>, _>(i).map_err(Some)?.map(|v| Value::Text(v.into()))
        }
        "BYTEA" => row.try_get::<Option<Vec<u8>>, _>(i)?.map(|v| Value::Blob(v.into())),
        _ => return Err(None),
    };
    Ok(value.unwrap_or(Value::Null))
}
