//! The reader's connection to a PostgreSQL catalogue ([`ReadConnection`]): one session whose
//! every statement runs in a read-only transaction, so that a user's `--where` expression
//! cannot change the catalogue; rows awaited on the caller's runtime.

use futures_util::TryStreamExt;
use sqlx::{Column, ConnectOptions, Executor, Row, TypeInfo};

use super::PostgresUrl;
use super::sql::postgres_value;
use crate::catalogue::Location;
use crate::catalogue::reader::{ReadConnection, ReadError};
use crate::contract::{Value, ValueRef};

/// Opens a read-only session to the database at `url` for the reader.
pub(in crate::catalogue) fn open(url: &PostgresUrl, location: &Location) -> Result<Box<dyn ReadConnection>, ReadError> {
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
        .block_on(super::connect_once(url, &options))
        .map_err(|why| ReadError::Unreachable { catalogue: location.clone(), why })?;
    Ok(Box::new(PgReader { runtime, connection: Box::new(connection), location: location.clone() }))
}

struct PgReader {
    runtime: tokio::runtime::Handle,
    connection: Box<sqlx::PgConnection>,
    location: Location,
}

impl ReadConnection for PgReader {
    fn is_shared(&self) -> bool {
        true
    }

    fn check(&mut self, sql: &str) -> Result<(), ReadError> {
        let catalogue = self.location.clone();
        self.runtime
            .block_on(self.connection.prepare(sqlx::SqlSafeStr::into_sql_str(sqlx::AssertSqlSafe(sql.to_string()))))
            .map(drop)
            .map_err(|source| ReadError::Postgres { catalogue, source })
    }

    fn for_each_row(&mut self, sql: &str, each: &mut dyn FnMut(&[ValueRef<'_>]) -> bool) -> Result<(), ReadError> {
        let catalogue = self.location.clone();
        let (runtime, connection) = (&self.runtime, &mut self.connection);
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
            if !each(&cells) {
                break;
            }
        }
        Ok(())
    }
}
