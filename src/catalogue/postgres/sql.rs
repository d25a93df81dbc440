//! [`Sql`] on a PostgreSQL catalogue: SQLite's placeholders turned into `$N`; a transaction
//! that writes is bounded by the session's limits and holds its lock's advisory lock, since
//! workers on many hosts write at once.

use sqlx::{Column as _, Row as _, TypeInfo as _};

use super::PgBackend;
use super::dialect::POSTGRES;
use crate::catalogue::dialect::Dialect;
use crate::catalogue::sql::{Param, Row, Sql, Transaction, bind_params};
use crate::contract::Value;

/// A PostgreSQL cell as drivemeta's value (booleans as 0/1, as SQLite stores them);
/// `Err(None)`: a type drivemeta does not read.
pub(in crate::catalogue) fn postgres_value(
    row: &sqlx::postgres::PgRow,
    i: usize,
    type_name: &str,
) -> Result<Value, Option<sqlx::Error>> {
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

/// A row as drivemeta's values, each cell by its column's type (see [`postgres_value`]).
pub(super) fn row_values(row: &sqlx::postgres::PgRow) -> Result<Row, sqlx::Error> {
    row.columns()
        .iter()
        .enumerate()
        .map(|(i, column)| {
            let type_name = column.type_info().name();
            postgres_value(row, i, type_name).map_err(|error| {
                error.unwrap_or_else(|| sqlx::Error::ColumnDecode {
                    index: column.name().to_string(),
                    source: format!("a {type_name}, which drivemeta does not read (cast it in the query)").into(),
                })
            })
        })
        .collect::<Result<_, _>>()
        .map(Row)
}

/// `sql` as PostgreSQL runs it: SQLite's placeholders as `$N` where it has parameters; as
/// written where it has none (DDL, a function's body, a recorded definition), which no
/// rewriting could then touch by mistake.
fn statement(sql: &str, params: &[Param<'_>]) -> sqlx::AssertSqlSafe<String> {
    if params.is_empty() { sqlx::AssertSqlSafe(sql.to_string()) } else { POSTGRES.sql(sql) }
}

/// Bounds the transaction by the session's limits and takes the lock, in one round trip.
const BOUNDED_AND_LOCKED: &str = "SELECT set_config('idle_in_transaction_session_timeout', $1, true),
                                         set_config('statement_timeout', $2, true), pg_advisory_xact_lock(hashtext($3))";

#[async_trait::async_trait]
impl Sql for PgBackend {
    fn dialect(&self) -> &'static dyn Dialect {
        &POSTGRES
    }

    async fn execute(&self, sql: &str, params: &[Param<'_>]) -> Result<u64, sqlx::Error> {
        let query = bind_params(sqlx::query(statement(sql, params)), params);
        Ok(query.execute(&self.pool).await?.rows_affected())
    }

    async fn fetch_all(&self, sql: &str, params: &[Param<'_>]) -> Result<Vec<Row>, sqlx::Error> {
        let query = bind_params(sqlx::query(statement(sql, params)), params);
        query.fetch_all(&self.pool).await?.iter().map(row_values).collect()
    }

    async fn begin_unbounded(&self, lock: &str) -> Result<Box<dyn Transaction>, sqlx::Error> {
        let mut transaction = self.pool.begin().await?;
        super::advisory_xact_lock(&mut transaction, lock).await?;
        Ok(Box::new(PgTransaction(transaction)))
    }

    async fn begin(&self, lock: &str) -> Result<Box<dyn Transaction>, sqlx::Error> {
        let mut transaction = self.pool.begin().await?;
        sqlx::query(BOUNDED_AND_LOCKED)
            .bind(format!("{}ms", self.limits.idle_in_transaction.as_millis()))
            .bind(format!("{}ms", self.limits.statement.as_millis()))
            .bind(lock)
            .execute(&mut *transaction)
            .await?;
        Ok(Box::new(PgTransaction(transaction)))
    }
}

struct PgTransaction(sqlx::Transaction<'static, sqlx::Postgres>);

#[async_trait::async_trait]
impl Transaction for PgTransaction {
    async fn execute(&mut self, sql: &str, params: &[Param<'_>]) -> Result<u64, sqlx::Error> {
        let query = bind_params(sqlx::query(statement(sql, params)), params);
        Ok(query.execute(&mut *self.0).await?.rows_affected())
    }

    async fn fetch_all(&mut self, sql: &str, params: &[Param<'_>]) -> Result<Vec<Row>, sqlx::Error> {
        let query = bind_params(sqlx::query(statement(sql, params)), params);
        query.fetch_all(&mut *self.0).await?.iter().map(row_values).collect()
    }

    async fn clock_s(&mut self) -> Result<f64, sqlx::Error> {
        sqlx::query_scalar("SELECT extract(epoch FROM clock_timestamp())::float8").fetch_one(&mut *self.0).await
    }

    async fn commit(self: Box<Self>) -> Result<(), sqlx::Error> {
        self.0.commit().await
    }
}
