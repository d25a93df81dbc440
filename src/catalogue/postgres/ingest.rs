//! [`IngestConnection`] on a PostgreSQL catalogue: multi-row inserts (the rollup's cells
//! follow by its triggers), and the rows that were not inserted compared with the frames
//! already there in one statement over their `VALUES`.

use sqlx::pool::PoolConnection;
use sqlx::{PgConnection, Postgres, Row};

use super::dialect::POSTGRES;
use crate::catalogue::ingest::{
    IngestConnection, IngestRow, NameTable, Progress, Rejection, bind_frame, record_progress, upsert_name,
};

pub(super) struct PgIngest(pub(super) PoolConnection<Postgres>);

#[async_trait::async_trait]
impl IngestConnection for PgIngest {
    async fn begin(&mut self) -> Result<(), sqlx::Error> {
        sqlx::query("BEGIN").execute(&mut *self.0).await.map(drop)
    }

    async fn commit(&mut self) -> Result<(), sqlx::Error> {
        sqlx::query("COMMIT").execute(&mut *self.0).await.map(drop)
    }

    async fn rollback(&mut self) -> Result<(), sqlx::Error> {
        sqlx::query("ROLLBACK").execute(&mut *self.0).await.map(drop)
    }

    async fn upsert_name(&mut self, table: NameTable, name: &str) -> Result<i64, sqlx::Error> {
        upsert_name::<Postgres>(&mut self.0, &POSTGRES, table, name).await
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
        record_progress::<Postgres>(&mut self.0, &POSTGRES, progress, true).await
    }
}

/// Rows per multi-row INSERT (PostgreSQL allows 65,535 parameters).
const ROWS_PER_STATEMENT: usize = 1000;

/// `($1, $2, ...), (...)` for `rows` rows of `columns` parameters, numbered from `first`.
fn numbered(rows: usize, columns: usize, first: usize) -> String {
    (0..rows)
        .map(|r| {
            let row: Vec<String> = (0..columns).map(|c| format!("${}", first + r * columns + c)).collect();
            format!("({})", row.join(", "))
        })
        .collect::<Vec<_>>()
        .join(", ")
}

async fn insert_frames(
    connection: &mut PgConnection,
    rows: &[IngestRow],
    keys: &[(i64, i64)],
) -> Result<u64, sqlx::Error> {
    let mut inserted = 0;
    for (chunk, chunk_keys) in rows.chunks(ROWS_PER_STATEMENT).zip(keys.chunks(ROWS_PER_STATEMENT)) {
        let sql = format!(
            "INSERT INTO frames (trip_pk, sensor_pk, time_ns, lat, lon, alt_m, heading_deg, path, kind) VALUES {}
             ON CONFLICT (trip_pk, sensor_pk, time_ns) DO NOTHING",
            numbered(chunk.len(), 9, 1)
        );
        let mut query = sqlx::query(sqlx::AssertSqlSafe(sql));
        for (row, &key) in chunk.iter().zip(chunk_keys) {
            query = bind_frame(query, row, key);
        }
        inserted += query.execute(&mut *connection).await?.rows_affected();
    }
    Ok(inserted)
}

/// Rows of the batch whose frame exists with other values.
async fn find_conflicts(
    connection: &mut PgConnection,
    file: &str,
    rows: &[IngestRow],
    keys: &[(i64, i64)],
) -> Result<Vec<Rejection>, sqlx::Error> {
    const FIELDS: [&str; 6] = ["lat", "lon", "alt_m", "heading_deg", "path", "kind"];
    let mut conflicts = Vec::new();
    for (chunk, chunk_keys) in rows.chunks(ROWS_PER_STATEMENT).zip(keys.chunks(ROWS_PER_STATEMENT)) {
        let sql = format!(
            "SELECT s.line, f.frame_id,
                    f.lat IS NOT DISTINCT FROM s.lat, f.lon IS NOT DISTINCT FROM s.lon,
                    f.alt_m IS NOT DISTINCT FROM s.alt_m, f.heading_deg IS NOT DISTINCT FROM s.heading_deg,
                    f.path IS NOT DISTINCT FROM s.path, f.kind IS NOT DISTINCT FROM s.kind
             FROM (VALUES {}) AS s (line, trip_pk, sensor_pk, time_ns, lat, lon, alt_m, heading_deg, path, kind)
             JOIN frames f ON f.trip_pk = s.trip_pk AND f.sensor_pk = s.sensor_pk AND f.time_ns = s.time_ns
             WHERE NOT (f.lat IS NOT DISTINCT FROM s.lat AND f.lon IS NOT DISTINCT FROM s.lon
                        AND f.alt_m IS NOT DISTINCT FROM s.alt_m AND f.heading_deg IS NOT DISTINCT FROM s.heading_deg
                        AND f.path IS NOT DISTINCT FROM s.path AND f.kind IS NOT DISTINCT FROM s.kind)
             ORDER BY s.line",
            numbered(chunk.len(), 10, 1)
        );
        let mut query = sqlx::query(sqlx::AssertSqlSafe(sql));
        for (row, &key) in chunk.iter().zip(chunk_keys) {
            query = bind_frame(query.bind(row.line as i64), row, key);
        }
        for row in query.fetch_all(&mut *connection).await? {
            let fields: Vec<&str> =
                FIELDS.iter().enumerate().filter(|(i, _)| !row.get::<bool, _>(i + 2)).map(|(_, f)| *f).collect();
            conflicts.push(Rejection {
                file: file.to_string(),
                line: row.get::<i64, _>(0) as u64,
                reason: format!(
                    "duplicate of frame {} (same trip_id, sensor and time) with different {}",
                    row.get::<i64, _>(1),
                    fields.join(", ")
                ),
            });
        }
    }
    Ok(conflicts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_are_numbered_row_by_row() {
        assert_eq!(numbered(2, 2, 1), "($1, $2), ($3, $4)");
    }
}
