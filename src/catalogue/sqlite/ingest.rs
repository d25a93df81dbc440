//! [`IngestConnection`] on a SQLite catalogue: multi-row inserts whose whole chunks add their
//! frames to the rollup's cells (no trigger does it on SQLite), and the rows that were not
//! inserted staged in a temporary table to compare with the frames already there.

use sqlx::pool::PoolConnection;
use sqlx::{Row, Sqlite, SqliteConnection};

use super::dialect::SQLITE;
use crate::catalogue::ingest::{
    IngestConnection, IngestRow, NameTable, Progress, ROWS_PER_STATEMENT, Rejection, bind_frame, placeholders,
    record_progress, upsert_name,
};
use crate::catalogue::rollup::{self, CellKey, FrameDeltas};

pub(super) struct SqliteIngest(pub(super) PoolConnection<Sqlite>);

#[async_trait::async_trait]
impl IngestConnection for SqliteIngest {
    async fn begin(&mut self) -> Result<(), sqlx::Error> {
        sqlx::query("BEGIN IMMEDIATE").execute(&mut *self.0).await.map(drop)
    }

    async fn commit(&mut self) -> Result<(), sqlx::Error> {
        sqlx::query("COMMIT").execute(&mut *self.0).await.map(drop)
    }

    async fn rollback(&mut self) -> Result<(), sqlx::Error> {
        sqlx::query("ROLLBACK").execute(&mut *self.0).await.map(drop)
    }

    async fn upsert_name(&mut self, table: NameTable, name: &str) -> Result<i64, sqlx::Error> {
        upsert_name::<Sqlite>(&mut self.0, &SQLITE, table, name).await
    }

    async fn insert_frames(&mut self, rows: &[IngestRow], keys: &[(i64, i64)]) -> Result<u64, sqlx::Error> {
        insert_frames(&mut self.0, rows, keys).await
    }

    async fn find_conflicts(
        &mut self,
        file: &str,
        rows: &[IngestRow],
        keys: &[(i64, i64)],
    ) -> Result<Vec<Rejection>, sqlx::Error> {
        find_conflicts(&mut self.0, file, rows, keys).await
    }

    async fn record(&mut self, progress: Progress<'_>) -> Result<(), sqlx::Error> {
        record_progress::<Sqlite>(&mut self.0, &SQLITE, progress, false).await
    }
}

async fn insert_frames(
    connection: &mut SqliteConnection,
    rows: &[IngestRow],
    keys: &[(i64, i64)],
) -> Result<u64, sqlx::Error> {
    let mut inserted = 0;
    let mut cells = FrameDeltas::default();
    let mut stale_trips = Vec::new();
    for (chunk, chunk_keys) in rows.chunks(ROWS_PER_STATEMENT).zip(keys.chunks(ROWS_PER_STATEMENT)) {
        let sql = format!(
            "INSERT INTO frames (trip_pk, sensor_pk, time_ns, lat, lon, alt_m, heading_deg, path, kind) VALUES {}
             ON CONFLICT (trip_pk, sensor_pk, time_ns) DO NOTHING",
            placeholders(chunk.len(), 9)
        );
        let mut query = sqlx::query(sqlx::AssertSqlSafe(sql));
        for (row, &key) in chunk.iter().zip(chunk_keys) {
            query = bind_frame(query, row, key);
        }
        let chunk_inserted = query.execute(&mut *connection).await?.rows_affected();
        inserted += chunk_inserted;
        // A chunk inserted whole adds its frames to the rollup's cells; one whose frames
        // partly existed (a re-ingest with new rows) has its trips recomputed instead; one
        // that added nothing changes no cell.
        if chunk_inserted == chunk.len() as u64 {
            for (row, &(trip_pk, _)) in chunk.iter().zip(chunk_keys) {
                cells.add_frame(CellKey::of(trip_pk, row.time.0, row.kind), row.time.0);
            }
        } else if chunk_inserted > 0 {
            stale_trips.extend(chunk_keys.iter().map(|&(trip_pk, _)| trip_pk));
        }
    }
    add_to_rollup(connection, &cells, stale_trips).await?;
    Ok(inserted)
}

/// Writes a batch's [`FrameDeltas`] and lists its `stale_trips` (see [`insert_frames`]).
async fn add_to_rollup(
    connection: &mut SqliteConnection,
    cells: &FrameDeltas,
    mut stale_trips: Vec<i64>,
) -> Result<(), sqlx::Error> {
    stale_trips.sort_unstable();
    stale_trips.dedup();
    for trip_pk in stale_trips {
        sqlx::query(sqlx::AssertSqlSafe(format!("INSERT OR IGNORE INTO {} (trip_pk) VALUES (?)", rollup::STALE)))
            .bind(trip_pk)
            .execute(&mut *connection)
            .await?;
    }
    let sql = rollup::add_frames_sql();
    for (key, &(frames, first_ns, last_ns)) in &cells.cells {
        sqlx::query(sqlx::AssertSqlSafe(sql.clone()))
            .bind(key.trip_pk)
            .bind(key.hour_start)
            .bind(key.kind.as_str())
            .bind(frames)
            .bind(first_ns)
            .bind(last_ns)
            .execute(&mut *connection)
            .await?;
    }
    Ok(())
}

/// Rows of the batch whose frame exists with other values.
async fn find_conflicts(
    connection: &mut SqliteConnection,
    file: &str,
    rows: &[IngestRow],
    keys: &[(i64, i64)],
) -> Result<Vec<Rejection>, sqlx::Error> {
    sqlx::query(
        "CREATE TEMP TABLE IF NOT EXISTS ingest_staging (
             line INTEGER NOT NULL, trip_pk INTEGER, sensor_pk INTEGER, time_ns INTEGER,
             lat REAL, lon REAL, alt_m REAL, heading_deg REAL, path TEXT, kind TEXT)",
    )
    .execute(&mut *connection)
    .await?;
    sqlx::query("DELETE FROM ingest_staging").execute(&mut *connection).await?;
    for (chunk, chunk_keys) in rows.chunks(ROWS_PER_STATEMENT).zip(keys.chunks(ROWS_PER_STATEMENT)) {
        let sql = format!("INSERT INTO ingest_staging VALUES {}", placeholders(chunk.len(), 10));
        let mut query = sqlx::query(sqlx::AssertSqlSafe(sql));
        for (row, &key) in chunk.iter().zip(chunk_keys) {
            query = bind_frame(query.bind(row.line as i64), row, key);
        }
        query.execute(&mut *connection).await?;
    }
    let differing = sqlx::query(
        "SELECT s.line, f.frame_id,
                f.lat IS s.lat, f.lon IS s.lon, f.alt_m IS s.alt_m, f.heading_deg IS s.heading_deg,
                f.path IS s.path, f.kind IS s.kind
         FROM ingest_staging s
         JOIN frames f ON f.trip_pk = s.trip_pk AND f.sensor_pk = s.sensor_pk AND f.time_ns = s.time_ns
         WHERE NOT (f.lat IS s.lat AND f.lon IS s.lon AND f.alt_m IS s.alt_m
                    AND f.heading_deg IS s.heading_deg AND f.path IS s.path AND f.kind IS s.kind)
         ORDER BY s.line",
    )
    .fetch_all(&mut *connection)
    .await?;
    const FIELDS: [&str; 6] = ["lat", "lon", "alt_m", "heading_deg", "path", "kind"];
    Ok(differing
        .iter()
        .map(|row| {
            let fields: Vec<&str> =
                FIELDS.iter().enumerate().filter(|(i, _)| !row.get::<bool, _>(i + 2)).map(|(_, f)| *f).collect();
            Rejection {
                file: file.to_string(),
                line: row.get::<i64, _>(0) as u64,
                reason: format!(
                    "duplicate of frame {} (same trip_id, sensor and time) with different {}",
                    row.get::<i64, _>(1),
                    fields.join(", ")
                ),
            }
        })
        .collect())
}
