//! `drivemeta catalogue copy SRC DST`: every table of one catalogue into another, empty one,
//! between SQLite and PostgreSQL in either direction. Keys are kept (so every reference still
//! holds, and results stay attached to their frames); rows stream in chunks, so memory stays
//! bounded whatever the catalogue's size. Each table is copied in one transaction.

use super::{Catalogue, CatalogueError};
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

/// Rows per chunk read and written.
pub(super) const CHUNK: usize = 2000;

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
        destination.backend.after_copy().await.map_err(|e| destination.sql_error(e))?;
        // The copy's inserts went past the writers that keep the rollup (on SQLite no
        // trigger sees an insert): every trip is recomputed.
        destination.mark_all_cells_stale().await?;
        destination.refresh_cells().await?;
        Ok(counts)
    }

    async fn count_rows(&self, table: &str) -> Result<u64, CatalogueError> {
        let sql = format!("SELECT count(*) FROM {table}");
        self.sql().fetch_one(&sql, &[]).await.and_then(|row| row.count(0)).map_err(|e| self.sql_error(e))
    }

    /// Streams a table's rows in chunks to `sender`.
    async fn read_table(
        &self,
        table: &str,
        columns: &[&str],
        sender: tokio::sync::mpsc::Sender<Vec<Vec<Cell>>>,
    ) -> anyhow::Result<()> {
        let sql = format!("SELECT {} FROM {table}", columns.join(", "));
        self.backend.read_table(sql, sender).await
    }

    async fn begin_table_copy(&self) -> anyhow::Result<Box<dyn TableCopy>> {
        self.backend.begin_table_copy().await
    }
}

/// One table's copy into the destination, in one transaction; each backend writes its own.
#[async_trait::async_trait]
pub(super) trait TableCopy: Send {
    /// Inserts `rows` of `columns` into `table`.
    async fn write(&mut self, table: &str, columns: &[&str], rows: &[Vec<Cell>]) -> anyhow::Result<()>;

    async fn commit(self: Box<Self>) -> anyhow::Result<()>;
}
