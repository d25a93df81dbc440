//! `drivemeta catalogue copy SRC DST`: every table of one catalogue into another, empty one,
//! between SQLite and PostgreSQL in either direction. Keys are kept (so every reference still
//! holds, and results stay attached to their frames); rows stream in chunks, so memory stays
//! bounded whatever the catalogue's size. Each table is copied in one transaction.

use futures_util::TryStreamExt;
use sqlx::{Column, Row, TypeInfo};

use super::{Backend, Catalogue, CatalogueError, sqlite::open_connection};
// A copied cell is drivemeta's own value, the one the stages write.
use crate::contract::Value as Cell;

/// Tables other than the stages' in an order that satisfies their references, with the
/// columns both schemas share. Not copied: the weather call ledger and PostgreSQL's leases and
/// claims, which are about the source's recent calls and running workers, not its contents.
const TABLES: &[(&str, &[&str])] = &[
    ("trips", &["trip_pk", "trip_id", "ingested_at"]),
    ("sensors", &["sensor_pk", "name"]),
    ("frames", &["frame_id", "trip_pk", "sensor_pk", "time_ns", "lat", "lon", "alt_m", "heading_deg", "path", "kind"]),
    (
        "runs",
        &[
            "run_id",
            "command",
            "status",
            "started_at",
            "finished_at",
            "drivemeta_version",
            "pid",
            "config",
            "processed",
            "failed",
            "details",
        ],
    ),
    ("rejected_rows", &["run_id", "file", "line", "reason"]),
    ("stage_configs", &["config_id", "stage", "version", "params", "first_used_at"]),
    (
        "failures",
        &[
            "frame_id",
            "stage",
            "config_id",
            "attempts",
            "retryable",
            "last_error",
            "first_failed_at",
            "last_failed_at",
            "last_run_id",
        ],
    ),
    ("weather_fetches", &["provider", "location_key", "day", "fetched_at", "missing_hours", "fetched_at_s"]),
    (
        "weather_hours",
        &[
            "provider",
            "location_key",
            "hour",
            "latitude",
            "longitude",
            "precipitation_mm_h",
            "visibility_km",
            "uv_index",
            "temperature_c",
            "humidity_pct",
            "cloud_cover_pct",
            "wind_speed_m_s",
        ],
    ),
    ("models", &["model_pk", "name", "path", "sha256", "card", "added_at"]),
    (
        "calibrations",
        &["calibration_pk", "trip_id", "lidar_sensor", "camera_sensor", "calibration", "source", "added_at"],
    ),
];

/// Every table to copy with its columns: [`TABLES`], then the stages' (which reference
/// frames, configurations and runs) as they declare them.
fn tables_to_copy() -> Vec<(&'static str, Vec<&'static str>)> {
    let stages = crate::stage::tables().map(|table| {
        let columns = ["frame_id", "config_id", "run_id"].into_iter().chain(table.column_names()).collect();
        (table.name, columns)
    });
    TABLES.iter().map(|(table, columns)| (*table, columns.to_vec())).chain(stages).collect()
}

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

/// Rows per chunk read and written.
const CHUNK: usize = 2000;

/// Rows copied per table.
pub type CopyCounts = Vec<(&'static str, u64)>;

impl Catalogue {
    /// Copies every table into `destination`, which must hold no frames and no runs.
    /// `progress` hears each table's name and rows copied so far.
    pub async fn copy_into(
        &self,
        destination: &Catalogue,
        mut progress: impl FnMut(&str, u64),
    ) -> anyhow::Result<CopyCounts> {
        for table in ["frames", "runs"] {
            let rows = destination.count_rows(table).await?;
            anyhow::ensure!(
                rows == 0,
                "{} already holds {rows} {table} rows; copy into a new, empty catalogue",
                destination.location()
            );
        }
        let mut counts = Vec::new();
        for (table, columns) in tables_to_copy() {
            let columns = columns.as_slice();
            let (sender, mut receiver) = tokio::sync::mpsc::channel::<Vec<Vec<Cell>>>(2);
            let reader = self.read_table(table, columns, sender);
            let writer = async {
                let mut copied = 0_u64;
                let mut writing = destination.begin_table_copy().await?;
                while let Some(chunk) = receiver.recv().await {
                    writing.write(table, columns, &chunk).await?;
                    copied += chunk.len() as u64;
                    progress(table, copied);
                }
                writing.commit().await?;
                anyhow::Ok(copied)
            };
            let (read, copied) = tokio::join!(reader, writer);
            read?;
            counts.push((table, copied?));
        }
        if let Backend::Postgres(pg) = &destination.backend {
            for (table, column) in IDENTITIES {
                sqlx::query(sqlx::AssertSqlSafe(format!(
                    "SELECT setval(pg_get_serial_sequence('{table}', '{column}'), coalesce(max({column}), 0) + 1, false) FROM {table}"
                )))
                .execute(&pg.pool)
                .await
                .map_err(|e| destination.sql_error(e))?;
            }
        }
        // The copy's inserts went past the writers that keep the rollup (on SQLite no
        // trigger sees an insert): every trip is recomputed.
        destination.mark_all_cells_stale().await?;
        destination.refresh_cells().await?;
        Ok(counts)
    }

    async fn count_rows(&self, table: &str) -> Result<i64, CatalogueError> {
        let sql = format!("SELECT count(*) FROM {table}");
        on_either_pool!(self, |pool| sqlx::query_scalar(sqlx::AssertSqlSafe(sql)).fetch_one(pool).await)
            .map_err(|e| self.sql_error(e))
    }

    /// Streams a table's rows in chunks to `sender`.
    async fn read_table(
        &self,
        table: &str,
        columns: &[&str],
        sender: tokio::sync::mpsc::Sender<Vec<Vec<Cell>>>,
    ) -> anyhow::Result<()> {
        let sql = format!("SELECT {} FROM {table}", columns.join(", "));
        match &self.backend {
            Backend::Sqlite { file, .. } => {
                let path = file.clone();
                tokio::task::spawn_blocking(move || -> anyhow::Result<()> {
                    let connection = open_connection(&path)?;
                    let mut statement = connection.prepare(&sql)?;
                    let width = statement.column_count();
                    let mut rows = statement.query([])?;
                    let mut chunk = Vec::with_capacity(CHUNK);
                    while let Some(row) = rows.next()? {
                        let cells = (0..width)
                            .map(|i| {
                                Ok(match row.get_ref(i)? {
                                    rusqlite::types::ValueRef::Null => Cell::Null,
                                    rusqlite::types::ValueRef::Integer(v) => Cell::Integer(v),
                                    rusqlite::types::ValueRef::Real(v) => Cell::Real(v),
                                    rusqlite::types::ValueRef::Text(v) => Cell::Text(String::from_utf8_lossy(v).into()),
                                    rusqlite::types::ValueRef::Blob(v) => Cell::Blob(v.into()),
                                })
                            })
                            .collect::<rusqlite::Result<Vec<Cell>>>()?;
                        chunk.push(cells);
                        if chunk.len() == CHUNK && sender.blocking_send(std::mem::take(&mut chunk)).is_err() {
                            return Ok(()); // the writer failed; its error is the one reported
                        }
                    }
                    if !chunk.is_empty() {
                        let _ = sender.blocking_send(chunk);
                    }
                    Ok(())
                })
                .await?
            }
            Backend::Postgres(pg) => {
                let mut rows = sqlx::query(sqlx::AssertSqlSafe(sql)).fetch(&pg.pool);
                let mut chunk = Vec::with_capacity(CHUNK);
                while let Some(row) = rows.try_next().await.map_err(|e| self.sql_error(e))? {
                    let cells = row
                        .columns()
                        .iter()
                        .enumerate()
                        .map(|(i, column)| {
                            let cell = match column.type_info().name() {
                                "INT8" | "INT4" | "INT2" => row.try_get::<Option<i64>, _>(i)?.map(Cell::Integer),
                                "FLOAT8" | "FLOAT4" => row.try_get::<Option<f64>, _>(i)?.map(Cell::Real),
                                "BYTEA" => row.try_get::<Option<Vec<u8>>, _>(i)?.map(|v| Cell::Blob(v.into())),
                                _ => row.try_get::<Option<String>, _>(i)?.map(|v| Cell::Text(v.into())),
                            };
                            Ok(cell.unwrap_or(Cell::Null))
                        })
                        .collect::<Result<Vec<Cell>, sqlx::Error>>()
                        .map_err(|e| self.sql_error(e))?;
                    chunk.push(cells);
                    if chunk.len() == CHUNK && sender.send(std::mem::take(&mut chunk)).await.is_err() {
                        return Ok(());
                    }
                }
                if !chunk.is_empty() {
                    let _ = sender.send(chunk).await;
                }
                Ok(())
            }
        }
    }

    async fn begin_table_copy(&self) -> anyhow::Result<TableCopy> {
        Ok(match &self.backend {
            Backend::Sqlite { file, .. } => {
                let path = file.clone();
                let connection = tokio::task::spawn_blocking(move || -> rusqlite::Result<_> {
                    let connection = open_connection(&path)?;
                    connection.execute_batch("BEGIN IMMEDIATE")?;
                    Ok(connection)
                })
                .await??;
                TableCopy::Sqlite(Some(connection))
            }
            Backend::Postgres(pg) => {
                TableCopy::Postgres(pg.pool.begin().await.map_err(|e| self.sql_error(e))?, Vec::new())
            }
        })
    }
}

/// One table's copy into the destination, in one transaction.
enum TableCopy {
    Sqlite(Option<rusqlite::Connection>),
    /// The transaction, and the destination columns' types once looked up.
    Postgres(sqlx::Transaction<'static, sqlx::Postgres>, Vec<String>),
}

impl TableCopy {
    async fn write(&mut self, table: &str, columns: &[&str], rows: &[Vec<Cell>]) -> anyhow::Result<()> {
        match self {
            TableCopy::Sqlite(slot) => {
                let connection = slot.take().expect("a connection between chunks");
                let sql = format!(
                    "INSERT INTO {table} ({}) VALUES ({})",
                    columns.join(", "),
                    vec!["?"; columns.len()].join(", ")
                );
                let rows = rows.to_vec();
                let (connection, result) = tokio::task::spawn_blocking(move || {
                    let result = (|| -> rusqlite::Result<()> {
                        let mut statement = connection.prepare_cached(&sql)?;
                        for row in &rows {
                            let values = row.iter().map(|cell| match cell {
                                Cell::Null => rusqlite::types::Value::Null,
                                Cell::Integer(v) => rusqlite::types::Value::Integer(*v),
                                Cell::Real(v) => rusqlite::types::Value::Real(*v),
                                Cell::Text(v) => rusqlite::types::Value::Text(v.to_string()),
                                Cell::Blob(v) => rusqlite::types::Value::Blob(v.to_vec()),
                            });
                            statement.execute(rusqlite::params_from_iter(values))?;
                        }
                        Ok(())
                    })();
                    (connection, result)
                })
                .await?;
                *slot = Some(connection);
                Ok(result?)
            }
            TableCopy::Postgres(transaction, types) => {
                if types.is_empty() {
                    let found: Vec<(String, String)> = sqlx::query_as(
                        "SELECT column_name::text, data_type::text FROM information_schema.columns
                         WHERE table_schema = current_schema() AND table_name = $1",
                    )
                    .bind(table)
                    .fetch_all(&mut **transaction)
                    .await?;
                    *types = columns
                        .iter()
                        .map(|c| found.iter().find(|(name, _)| name == c).map(|(_, t)| t.clone()).unwrap_or_default())
                        .collect();
                }
                let per_statement = (60_000 / columns.len()).max(1);
                for chunk in rows.chunks(per_statement) {
                    let values: Vec<String> = (0..chunk.len())
                        .map(|r| {
                            let cells: Vec<String> = types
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
                        for (cell, t) in row.iter().zip(types.iter()) {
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
                    query.execute(&mut **transaction).await?;
                }
                Ok(())
            }
        }
    }

    async fn commit(self) -> anyhow::Result<()> {
        match self {
            TableCopy::Sqlite(slot) => {
                let connection = slot.expect("a connection");
                tokio::task::spawn_blocking(move || connection.execute_batch("COMMIT")).await??;
            }
            TableCopy::Postgres(transaction, _) => transaction.commit().await?,
        }
        Ok(())
    }
}
