//! A read-only, streamed reader of a catalogue on either database, for `export` and `report`:
//! rows arrive one at a time as drivemeta's own value references ([`ValueRef`]) on both, so
//! their consumers are written once, know no database's types, and memory stays flat however
//! many rows a query returns.
//!
//! Nothing can be written through it: SQLite is opened read-only, and a PostgreSQL session
//! runs every statement in a read-only transaction (`default_transaction_read_only`), so a
//! user's `--where` expression cannot change the catalogue. Blocking: call it off the async
//! threads (`spawn_blocking`); PostgreSQL's rows are awaited on the caller's runtime.

use super::Location;
use crate::contract::ValueRef;

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// A SQLite file's error: `message` is the database's own words (for a query it refused,
    /// without the statement), `source` the SQLite library's error, which only `sqlite` knows.
    #[error("catalogue {catalogue}: {source}")]
    Sqlite { catalogue: Location, message: String, source: Box<dyn std::error::Error + Send + Sync> },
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
            ReadError::Sqlite { message, .. } => message.clone(),
            ReadError::Postgres { source: sqlx::Error::Database(error), .. } => error.message().to_string(),
            ReadError::Postgres { source, .. } => source.to_string(),
            other => other.to_string(),
        }
    }
}

pub struct CatalogueReader {
    connection: Box<dyn ReadConnection>,
}

/// A backend's read-only connection (see the module's doc).
pub(super) trait ReadConnection: Send {
    /// Whether it is to a server that many workers share.
    fn is_shared(&self) -> bool;

    /// Compiles `sql` without running it.
    fn check(&mut self, sql: &str) -> Result<(), ReadError>;

    /// Calls `each` with every row of `sql`, in order, until it returns `false`.
    fn for_each_row(&mut self, sql: &str, each: &mut dyn FnMut(&[ValueRef<'_>]) -> bool) -> Result<(), ReadError>;
}

impl CatalogueReader {
    /// Opens the catalogue at `location` (a SQLite file or a PostgreSQL database) for reading.
    /// PostgreSQL needs a Tokio runtime: the current one.
    pub fn open(location: &Location) -> Result<CatalogueReader, ReadError> {
        Ok(CatalogueReader { connection: super::backend::opener(location).open_reader()? })
    }

    pub fn is_postgres(&self) -> bool {
        self.connection.is_shared()
    }

    /// Compiles `sql` without running it: an error says why the database refuses it.
    pub fn check(&mut self, sql: &str) -> Result<(), ReadError> {
        self.connection.check(sql)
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
        let mut stopped = None;
        self.connection.for_each_row(sql, &mut |row| match each(row) {
            Ok(()) => true,
            Err(error) => {
                stopped = Some(error);
                false
            }
        })?;
        stopped.map_or(Ok(()), Err)
    }
}
