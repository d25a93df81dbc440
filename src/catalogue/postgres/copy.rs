//! A copy's reading and writing on a PostgreSQL catalogue (see [`crate::catalogue::copy`]):
//! rows streamed from the pool, inserted many to a statement with each parameter cast to its
//! destination column's type; afterwards the identity columns' sequences continue after the
//! copied keys.

use futures_util::TryStreamExt;
use sqlx::PgPool;

use super::sql::row_values;

use crate::catalogue::copy::{CHUNK, TableCopy};
use crate::catalogue::{CatalogueError, Location};
use crate::contract::Value as Cell;

/// PostgreSQL identity columns whose sequences must continue after the copied keys.
const IDENTITIES: &[(&str, &str)] = &[
    ("trips", "trip_pk"),
    ("sensors", "sensor_pk"),
    ("frames", "frame_id"),
    ("runs", "run_id"),
    ("stage_configs", "config_id"),
    ("models", "model_pk"),
    ("calibrations", "calibration_pk"),
];

/// Streams the rows of `sql` to `sender` in chunks of [`CHUNK`].
pub(super) async fn read_table(
    pool: &PgPool,
    location: &Location,
    sql: String,
    sender: tokio::sync::mpsc::Sender<Vec<Vec<Cell>>>,
) -> anyhow::Result<()> {
    let error = |source| CatalogueError::Sql { catalogue: location.clone(), source };
    let mut rows = sqlx::query(sqlx::AssertSqlSafe(sql)).fetch(pool);
    let mut chunk = Vec::with_capacity(CHUNK);
    while let Some(row) = rows.try_next().await.map_err(error)? {
        // A cell as the reader and the SQL port read it.
        chunk.push(row_values(&row).map_err(error)?.0);
        if chunk.len() == CHUNK && sender.send(std::mem::take(&mut chunk)).await.is_err() {
            return Ok(());
        }
    }
    if !chunk.is_empty() {
        let _ = sender.send(chunk).await;
    }
    Ok(())
}

/// After the copy: each identity's next key follows the largest copied one.
pub(super) async fn continue_identities(pool: &PgPool) -> Result<(), sqlx::Error> {
    for (table, column) in IDENTITIES {
        sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT setval(pg_get_serial_sequence('{table}', '{column}'), coalesce(max({column}), 0) + 1, false) FROM {table}"
        )))
        .execute(pool)
        .await?;
    }
    Ok(())
}

/// One table's copy: the transaction, and the destination columns' types once looked up.
pub(super) struct PgTableCopy {
    pub(super) transaction: sqlx::Transaction<'static, sqlx::Postgres>,
    pub(super) types: Vec<String>,
}

#[async_trait::async_trait]
impl TableCopy for PgTableCopy {
    async fn write(&mut self, table: &str, columns: &[&str], rows: &[Vec<Cell>]) -> anyhow::Result<()> {
        if self.types.is_empty() {
            let found: Vec<(String, String)> = sqlx::query_as(
                "SELECT column_name::text, data_type::text FROM information_schema.columns
                     WHERE table_schema = current_schema() AND table_name = $1",
            )
            .bind(table)
            .fetch_all(&mut *self.transaction)
            .await?;
            self.types = columns
                .iter()
                .map(|c| found.iter().find(|(name, _)| name == c).map(|(_, t)| t.clone()).unwrap_or_default())
                .collect();
        }
        let per_statement = (60_000 / columns.len()).max(1);
        for chunk in rows.chunks(per_statement) {
            let values: Vec<String> = (0..chunk.len())
                .map(|r| {
                    let cells: Vec<String> = self
                        .types
                        .iter()
                        .enumerate()
                        .map(|(c, t)| format!("${}::{t}", r * columns.len() + c + 1))
                        .collect();
                    format!("({})", cells.join(", "))
                })
                .collect();
            let sql = format!("INSERT INTO {table} ({}) VALUES {}", columns.join(", "), values.join(", "));
            let mut query = sqlx::query(sqlx::AssertSqlSafe(sql));
            for row in chunk {
                for (cell, t) in row.iter().zip(self.types.iter()) {
                    query = match (t.as_str(), cell) {
                        ("bigint", Cell::Null) => query.bind(None::<i64>),
                        ("bigint", Cell::Integer(v)) => query.bind(Some(*v)),
                        ("bigint", Cell::Real(v)) if v.fract() == 0.0 => query.bind(Some(*v as i64)),
                        ("double precision", Cell::Null) => query.bind(None::<f64>),
                        ("double precision", Cell::Real(v)) => query.bind(Some(*v)),
                        ("double precision", Cell::Integer(v)) => query.bind(Some(*v as f64)),
                        ("bytea", Cell::Null) => query.bind(None::<Vec<u8>>),
                        ("bytea", Cell::Blob(v)) => query.bind(Some(v.to_vec())),
                        ("text", Cell::Null) => query.bind(None::<String>),
                        ("text", Cell::Text(v)) => query.bind(Some(v.to_string())),
                        ("text", Cell::Integer(v)) => query.bind(Some(v.to_string())),
                        ("text", Cell::Real(v)) => query.bind(Some(v.to_string())),
                        (t, cell) => anyhow::bail!("{table}: a {cell:?} cannot go into a {t} column"),
                    };
                }
            }
            query.execute(&mut *self.transaction).await?;
        }
        Ok(())
    }

    async fn commit(self: Box<Self>) -> anyhow::Result<()> {
        Ok(self.transaction.commit().await?)
    }
}
