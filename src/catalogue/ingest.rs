//! Writing validated manifest rows into `frames`, idempotently.
//!
//! A frame is identified by (trip, sensor, time). A batch is inserted with
//! `ON CONFLICT DO NOTHING`; only when some rows were not inserted is the batch staged in a
//! temporary table and compared with what the catalogue holds, to tell identical re-ingests
//! (counted as unchanged) from rows that contradict an existing frame (rejected).

use std::collections::HashMap;

use super::dialect::Dialect;
use super::{Catalogue, CatalogueError, now_text};
use crate::contract::FrameKind;
use crate::timescale::UtcNanos;

/// A validated manifest row.
#[derive(Debug, Clone, PartialEq)]
pub struct IngestRow {
    pub line: u64,
    pub trip_id: String,
    pub sensor: String,
    pub time: UtcNanos,
    pub lat: f64,
    pub lon: f64,
    pub alt_m: Option<f64>,
    pub heading_deg: Option<f64>,
    pub path: Option<String>,
    pub kind: FrameKind,
}

/// A manifest row that was not ingested, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rejection {
    pub file: String,
    pub line: u64,
    pub reason: String,
}

/// What one batch did.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct BatchCounts {
    pub inserted: u64,
    pub unchanged: u64,
    /// Rows contradicting a frame already in the catalogue (or earlier in the manifest).
    pub conflicts: Vec<Rejection>,
}

/// In `--strict` mode at most this many rejections are kept in memory for the record.
const STRICT_KEPT_REJECTIONS: usize = 10_000;
/// Rows per multi-row INSERT (9 or 10 parameters each; SQLite allows 32,766).
pub(super) const ROWS_PER_STATEMENT: usize = 1000;

/// Streams batches of rows into the catalogue over one connection. Without `strict`, each
/// batch commits on its own (an interrupted ingest keeps what it did; running it again adds
/// the rest). With `strict`, everything is one transaction, committed only if no row at all
/// was rejected.
pub struct IngestWriter {
    connection: Box<dyn IngestConnection>,
    catalogue: Catalogue,
    run_id: i64,
    strict: bool,
    in_transaction: bool,
    trips: HashMap<String, i64>,
    sensors: HashMap<String, i64>,
    kept_rejections: Vec<Rejection>,
    rejected: u64,
    inserted: u64,
}

impl IngestWriter {
    pub async fn new(catalogue: &Catalogue, run_id: i64, strict: bool) -> Result<Self, CatalogueError> {
        let error = |e| catalogue.sql_error(e);
        let connection = catalogue.backend.ingest_connection().await.map_err(error)?;
        Ok(IngestWriter {
            connection,
            catalogue: catalogue.clone(),
            run_id,
            strict,
            in_transaction: false,
            trips: HashMap::new(),
            sensors: HashMap::new(),
            kept_rejections: Vec::new(),
            rejected: 0,
            inserted: 0,
        })
    }

    /// Writes a batch of valid rows of `file` together with the rows of the same stretch of
    /// the file that failed validation. Returns what happened to the valid rows.
    pub async fn write_batch(
        &mut self,
        file: &str,
        rows: &[IngestRow],
        invalid: Vec<Rejection>,
    ) -> Result<BatchCounts, CatalogueError> {
        let result = self.write_batch_inner(file, rows, invalid).await;
        if result.is_err() && self.in_transaction {
            // Give the write lock back at once: the command records its failure on another
            // connection, which would otherwise wait out the busy timeout behind this one.
            // (A strict ingest keeps nothing either way.)
            if let Err(e) = self.connection.rollback().await {
                tracing::debug!("rolling back the failed ingest batch: {e}");
            }
            self.in_transaction = false;
        }
        result.map_err(|e| self.catalogue.sql_error(e))
    }

    async fn write_batch_inner(
        &mut self,
        file: &str,
        rows: &[IngestRow],
        invalid: Vec<Rejection>,
    ) -> Result<BatchCounts, sqlx::Error> {
        if !self.in_transaction {
            self.connection.begin().await?;
            self.in_transaction = true;
        }
        let keys = self.resolve_keys(rows).await?;
        let inserted = self.connection.insert_frames(rows, &keys).await?;
        let conflicts = if inserted < rows.len() as u64 {
            self.connection.find_conflicts(file, rows, &keys).await?
        } else {
            Vec::new()
        };
        let counts =
            BatchCounts { inserted, unchanged: rows.len() as u64 - inserted - conflicts.len() as u64, conflicts };
        let mut rejections = invalid;
        rejections.extend(counts.conflicts.iter().cloned());
        let batch_rejected = rejections.len() as i64;
        self.rejected += batch_rejected as u64;
        self.inserted += inserted;
        if self.strict {
            let room = STRICT_KEPT_REJECTIONS.saturating_sub(self.kept_rejections.len());
            self.kept_rejections.extend(rejections.into_iter().take(room));
        } else {
            let progress = Progress {
                run_id: self.run_id,
                rejections: &rejections,
                processed: inserted as i64,
                failed: batch_rejected,
                absolute: false,
            };
            self.connection.record(progress).await?;
            self.connection.commit().await?;
            self.in_transaction = false;
        }
        Ok(counts)
    }

    /// Ends the ingest. Without `strict` everything is committed already. With `strict`,
    /// commits if no row was rejected, else rolls everything back. Rejections are recorded in
    /// `rejected_rows` either way. Returns whether the rows were kept.
    pub async fn finish(self) -> Result<bool, CatalogueError> {
        let keep = !self.strict || self.rejected == 0;
        self.end(keep).await
    }

    /// Ends a strict ingest that was interrupted: nothing is kept.
    pub async fn abandon(self) -> Result<bool, CatalogueError> {
        self.end(false).await
    }

    async fn end(mut self, keep: bool) -> Result<bool, CatalogueError> {
        let result = async {
            if self.in_transaction {
                if keep { self.connection.commit().await? } else { self.connection.rollback().await? }
            }
            if self.strict {
                self.connection.begin().await?;
                let processed = if keep { self.inserted } else { 0 };
                let kept = std::mem::take(&mut self.kept_rejections);
                let progress = Progress {
                    run_id: self.run_id,
                    rejections: &kept,
                    processed: processed as i64,
                    failed: self.rejected as i64,
                    absolute: true,
                };
                self.connection.record(progress).await?;
                self.connection.commit().await?;
            }
            Ok::<bool, sqlx::Error>(keep)
        }
        .await;
        result.map_err(|e| self.catalogue.sql_error(e))
    }

    /// (trip_pk, sensor_pk) per row, creating trips and sensors on first sight.
    async fn resolve_keys(&mut self, rows: &[IngestRow]) -> Result<Vec<(i64, i64)>, sqlx::Error> {
        let mut keys = Vec::with_capacity(rows.len());
        for row in rows {
            let trip = match self.trips.get(&row.trip_id) {
                Some(&key) => key,
                None => {
                    let key = self.connection.upsert_name(NameTable::Trips, &row.trip_id).await?;
                    self.trips.insert(row.trip_id.clone(), key);
                    key
                }
            };
            let sensor = match self.sensors.get(&row.sensor) {
                Some(&key) => key,
                None => {
                    let key = self.connection.upsert_name(NameTable::Sensors, &row.sensor).await?;
                    self.sensors.insert(row.sensor.clone(), key);
                    key
                }
            };
            keys.push((trip, sensor));
        }
        Ok(keys)
    }
}

pub(super) enum NameTable {
    Trips,
    Sensors,
}

/// The ingest's one connection, implemented by each backend: a transaction at a time, the
/// names' keys, the frames' multi-row inserts, and the comparison of rows that were not
/// inserted with the frames already there.
#[async_trait::async_trait]
pub(super) trait IngestConnection: Send {
    async fn begin(&mut self) -> Result<(), sqlx::Error>;

    async fn commit(&mut self) -> Result<(), sqlx::Error>;

    async fn rollback(&mut self) -> Result<(), sqlx::Error>;

    /// A trip's or sensor's key, made on first sight.
    async fn upsert_name(&mut self, table: NameTable, name: &str) -> Result<i64, sqlx::Error>;

    /// Inserts the rows whose frame (trip, sensor, time) is new, with their keys; returns
    /// how many it inserted. The rollup's cells follow.
    async fn insert_frames(&mut self, rows: &[IngestRow], keys: &[(i64, i64)]) -> Result<u64, sqlx::Error>;

    /// Rows of the batch whose frame exists with other values.
    async fn find_conflicts(
        &mut self,
        file: &str,
        rows: &[IngestRow],
        keys: &[(i64, i64)],
    ) -> Result<Vec<Rejection>, sqlx::Error>;

    /// Records rejections and the run's counts.
    async fn record(&mut self, progress: Progress<'_>) -> Result<(), sqlx::Error>;
}

/// What a batch (or a strict ingest's end) records of its run.
pub(super) struct Progress<'a> {
    pub(super) run_id: i64,
    pub(super) rejections: &'a [Rejection],
    pub(super) processed: i64,
    pub(super) failed: i64,
    /// Set the run's counts to these, else add them.
    pub(super) absolute: bool,
}

/// Records rejections and the run's counts on either database: the same statements in
/// `dialect`'s placeholders. `heartbeat`: the counts also renew the run's heartbeat (on a
/// shared catalogue, by which `status` tells a live worker from a dead one).
pub(super) async fn record_progress<DB: sqlx::Database>(
    connection: &mut DB::Connection,
    dialect: &dyn Dialect,
    Progress { run_id, rejections, processed, failed, absolute }: Progress<'_>,
    heartbeat: bool,
) -> Result<(), sqlx::Error>
where
    for<'e> &'e mut DB::Connection: sqlx::Executor<'e, Database = DB>,
    DB::Arguments: sqlx::IntoArguments<DB>,
    for<'q> i64: sqlx::Encode<'q, DB> + sqlx::Type<DB>,
    for<'q> String: sqlx::Encode<'q, DB> + sqlx::Type<DB>,
{
    for chunk in rejections.chunks(ROWS_PER_STATEMENT) {
        let sql =
            format!("INSERT INTO rejected_rows (run_id, file, line, reason) VALUES {}", placeholders(chunk.len(), 4));
        let mut query = sqlx::query(dialect.sql(&sql));
        for rejection in chunk {
            query = query
                .bind(run_id)
                .bind(rejection.file.clone())
                .bind(rejection.line as i64)
                .bind(rejection.reason.clone());
        }
        query.execute(&mut *connection).await?;
    }
    let heartbeat = if heartbeat { ", heartbeat_at = now()" } else { "" };
    let counts = if absolute { "processed = ?, failed = ?" } else { "processed = processed + ?, failed = failed + ?" };
    let sql = format!("UPDATE runs SET {counts}{heartbeat} WHERE run_id = ?");
    sqlx::query(dialect.sql(&sql)).bind(processed).bind(failed).bind(run_id).execute(&mut *connection).await?;
    Ok(())
}

/// A trip's or sensor's key by its name, made on first sight (the same statements in both
/// dialects, `dialect`'s placeholders).
pub(super) async fn upsert_name<DB: sqlx::Database>(
    connection: &mut DB::Connection,
    dialect: &dyn Dialect,
    table: NameTable,
    name: &str,
) -> Result<i64, sqlx::Error>
where
    for<'e> &'e mut DB::Connection: sqlx::Executor<'e, Database = DB>,
    DB::Arguments: sqlx::IntoArguments<DB>,
    for<'q> &'q str: sqlx::Encode<'q, DB> + sqlx::Type<DB>,
    for<'q> String: sqlx::Encode<'q, DB> + sqlx::Type<DB>,
    (i64,): for<'r> sqlx::FromRow<'r, DB::Row>,
{
    let (insert, select) = match table {
        NameTable::Trips => (
            "INSERT INTO trips (trip_id, ingested_at) VALUES (?, ?) ON CONFLICT (trip_id) DO NOTHING",
            "SELECT trip_pk FROM trips WHERE trip_id = ?",
        ),
        NameTable::Sensors => (
            "INSERT INTO sensors (name) VALUES (?) ON CONFLICT (name) DO NOTHING",
            "SELECT sensor_pk FROM sensors WHERE name = ?",
        ),
    };
    let query = sqlx::query(dialect.sql(insert)).bind(name);
    let query = match table {
        NameTable::Trips => query.bind(now_text()),
        NameTable::Sensors => query,
    };
    query.execute(&mut *connection).await?;
    sqlx::query_scalar(dialect.sql(select)).bind(name).fetch_one(&mut *connection).await
}

/// `(?, ?, ...), (?, ?, ...)` for `rows` rows of `columns` placeholders.
pub(super) fn placeholders(rows: usize, columns: usize) -> String {
    let one = format!("({})", vec!["?"; columns].join(", "));
    vec![one; rows].join(", ")
}

/// Binds a frame's columns (its trip and sensor keys first), on either database.
pub(super) fn bind_frame<'q, DB: sqlx::Database>(
    query: sqlx::query::Query<'q, DB, DB::Arguments>,
    row: &IngestRow,
    (trip, sensor): (i64, i64),
) -> sqlx::query::Query<'q, DB, DB::Arguments>
where
    i64: sqlx::Encode<'q, DB> + sqlx::Type<DB>,
    f64: sqlx::Encode<'q, DB> + sqlx::Type<DB>,
    Option<f64>: sqlx::Encode<'q, DB> + sqlx::Type<DB>,
    Option<String>: sqlx::Encode<'q, DB> + sqlx::Type<DB>,
    &'static str: sqlx::Encode<'q, DB> + sqlx::Type<DB>,
{
    query
        .bind(trip)
        .bind(sensor)
        .bind(row.time.0)
        .bind(row.lat)
        .bind(row.lon)
        .bind(row.alt_m)
        .bind(row.heading_deg)
        .bind(row.path.clone())
        .bind(row.kind.as_str())
}
