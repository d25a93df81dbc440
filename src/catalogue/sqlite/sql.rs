//! [`Sql`] on a SQLite catalogue's pool: SQLite's placeholders as they are; a transaction
//! that writes takes SQLite's write lock at its start (`BEGIN IMMEDIATE`), so that a read
//! turned write never fails on another connection's commit.

use sqlx::{Row as _, SqlitePool, TypeInfo, ValueRef as _};

use super::dialect::SQLITE;
use crate::catalogue::dialect::Dialect;
use crate::catalogue::sql::{Param, Row, Sql, Transaction, bind_params};
use crate::contract::Value;

/// A SQLite row as drivemeta's values, by each cell's own storage class.
fn row_values(row: &sqlx::sqlite::SqliteRow) -> Result<Row, sqlx::Error> {
    (0..row.len())
        .map(|i| {
            let raw = row.try_get_raw(i)?;
            if raw.is_null() {
                return Ok(Value::Null);
            }
            Ok(match raw.type_info().name() {
                "REAL" => Value::Real(row.try_get(i)?),
                "TEXT" => Value::Text(row.try_get::<String, _>(i)?.into()),
                "BLOB" => Value::Blob(row.try_get::<Vec<u8>, _>(i)?.into()),
                _ => Value::Integer(row.try_get(i)?),
            })
        })
        .collect::<Result<_, sqlx::Error>>()
        .map(Row)
}

#[async_trait::async_trait]
impl Sql for SqlitePool {
    fn dialect(&self) -> &'static dyn Dialect {
        &SQLITE
    }

    async fn execute(&self, sql: &str, params: &[Param<'_>]) -> Result<u64, sqlx::Error> {
        let query = bind_params(sqlx::query(sqlx::AssertSqlSafe(sql)), params);
        Ok(query.execute(self).await?.rows_affected())
    }

    async fn fetch_all(&self, sql: &str, params: &[Param<'_>]) -> Result<Vec<Row>, sqlx::Error> {
        let query = bind_params(sqlx::query(sqlx::AssertSqlSafe(sql)), params);
        query.fetch_all(self).await?.iter().map(row_values).collect()
    }

    async fn begin(&self, _lock: &str) -> Result<Box<dyn Transaction>, sqlx::Error> {
        Ok(Box::new(SqliteTransaction(self.begin_with("BEGIN IMMEDIATE").await?)))
    }

    /// SQLite bounds nothing: the same as [`Sql::begin`].
    async fn begin_unbounded(&self, lock: &str) -> Result<Box<dyn Transaction>, sqlx::Error> {
        Sql::begin(self, lock).await
    }
}

struct SqliteTransaction(sqlx::Transaction<'static, sqlx::Sqlite>);

#[async_trait::async_trait]
impl Transaction for SqliteTransaction {
    async fn execute(&mut self, sql: &str, params: &[Param<'_>]) -> Result<u64, sqlx::Error> {
        let query = bind_params(sqlx::query(sqlx::AssertSqlSafe(sql)), params);
        Ok(query.execute(&mut *self.0).await?.rows_affected())
    }

    async fn fetch_all(&mut self, sql: &str, params: &[Param<'_>]) -> Result<Vec<Row>, sqlx::Error> {
        let query = bind_params(sqlx::query(sqlx::AssertSqlSafe(sql)), params);
        query.fetch_all(&mut *self.0).await?.iter().map(row_values).collect()
    }

    async fn clock_s(&mut self) -> Result<f64, sqlx::Error> {
        Ok(chrono::Utc::now().timestamp_micros() as f64 / 1e6)
    }

    async fn commit(self: Box<Self>) -> Result<(), sqlx::Error> {
        self.0.commit().await
    }
}
