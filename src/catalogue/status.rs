//! What the catalogue holds and how far each stage has got: the numbers behind `status`.

use super::sql::params;
use super::{Catalogue, CatalogueError};
use crate::contract::Selection;

#[derive(Debug, Clone, serde::Serialize)]
pub struct FailureReason {
    pub reason: String,
    pub frames: u64,
}

/// Whether a stage's frames without an up-to-date row are work for the next run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Readiness {
    /// The next run does them: they count as `pending`.
    Ready,
    /// The configuration cannot set the stage up (no weather provider, no model): they count
    /// as `idle`, and `setup` says what would set it up.
    NotConfigured,
    /// The stage needs nothing but runs only when named (the quality stage), and no run of
    /// this version has: they count as `idle`, and `setup` says how to ask for it.
    NotRequested,
}

impl Readiness {
    /// In words, as `status` and the report say it.
    pub fn as_text(self) -> &'static str {
        match self {
            Readiness::Ready => "ready",
            Readiness::NotConfigured => "not configured",
            Readiness::NotRequested => "not asked for",
        }
    }
}

/// One stage's progress over the frames it applies to.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StageStatus {
    pub stage: String,
    /// The kinds of frame the stage annotates (`image`, `lidar`, `other`).
    pub kinds: Vec<String>,
    /// Frames of those kinds.
    pub applicable: u64,
    /// Frames of the other kinds: the stage never annotates them (LiDAR sweeps for the image
    /// stage), so they are neither pending nor missing.
    pub other_kinds: u64,
    /// Rows of the current version and configuration.
    pub done: u64,
    /// Work left for the next run: no row, an outdated row, or a failure that will be retried.
    pub pending: u64,
    /// Of `pending` (or `idle`), rows from an older version or configuration.
    pub outdated: u64,
    /// Failures the next run will not retry (permanent or out of attempts; see `--retry-failed`).
    pub failed: u64,
    pub readiness: Readiness,
    /// What would set the stage up or ask for it, unless it is ready.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub setup: Option<String>,
    /// What would be `pending` if the stage were set up or asked for: no run does them now.
    pub idle: u64,
    pub top_failures: Vec<FailureReason>,
    /// The weather stage: how many of its rows have values.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub coverage: Option<WeatherCoverage>,
}

impl StageStatus {
    /// The stage is not configured or not asked for (`readiness`): its work left is idle,
    /// not pending, and `setup` says what to do.
    pub fn not_ready(&mut self, readiness: Readiness, setup: String) {
        debug_assert!(readiness != Readiness::Ready);
        self.readiness = readiness;
        self.setup = Some(setup);
        self.idle = std::mem::take(&mut self.pending);
    }
}

/// Of a set of weather rows, how many have no provider's value (NULL but for a computed UV
/// index; the note says why) and how many lack each field.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct WeatherCoverage {
    pub rows: u64,
    pub without_provider_value: u64,
    pub null_per_field: Vec<(String, u64)>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct RunRecord {
    pub run_id: i64,
    pub command: String,
    pub status: String,
    pub started_at: String,
    pub finished_at: Option<String>,
    pub drivemeta_version: String,
    pub pid: i64,
    pub processed: i64,
    pub failed: i64,
}

/// A worker as `status` shows it: a `run` that is running, where, and how far it got.
#[derive(Debug, Clone, serde::Serialize)]
pub struct WorkerRecord {
    pub run_id: i64,
    pub host: Option<String>,
    pub pid: i64,
    pub stage: Option<String>,
    pub started_at: String,
    /// Seconds since its last heartbeat.
    pub heartbeat_age_s: Option<f64>,
    pub processed: i64,
    pub failed: i64,
    /// Batches (leases) it holds now.
    pub leased: i64,
    /// Its lease (`run.lease_s` of its configuration, recorded by its heartbeats): a live
    /// worker beats every third of it.
    pub lease_s: Option<f64>,
    /// Whether its heartbeat is within its lease: otherwise it is gone (killed, or cut off),
    /// and the others take its batches when its leases run out.
    pub alive: bool,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Status {
    pub catalogue: String,
    pub schema_version: i64,
    pub trips: u64,
    pub frames: u64,
    pub frames_by_kind: Vec<(String, u64)>,
    pub stages: Vec<StageStatus>,
    pub recent_runs: Vec<RunRecord>,
    /// PostgreSQL: the runs working now (SQLite has at most one, see the run lock).
    pub workers: Vec<WorkerRecord>,
}

impl Catalogue {
    /// Counts for one stage; `selection.config_id` is the configuration a run would use now.
    pub async fn stage_status(&self, selection: &Selection) -> Result<StageStatus, CatalogueError> {
        let kinds: Vec<String> = selection.kinds.iter().map(|k| format!("'{}'", k.as_str())).collect();
        // `IS NOT DISTINCT FROM` and `FILTER` read the same in both dialects.
        let counts = format!(
            "SELECT count(*),
                    count(*) FILTER (WHERE o.frame_id IS NOT NULL AND o.config_id IS NOT DISTINCT FROM ?1),
                    count(*) FILTER (WHERE o.frame_id IS NOT NULL AND o.config_id IS DISTINCT FROM ?1),
                    count(*) FILTER (WHERE x.frame_id IS NOT NULL AND x.config_id IS NOT DISTINCT FROM ?1
                                     AND NOT (x.retryable = 1 AND x.attempts < ?3))
             FROM frames f
             LEFT JOIN {table} o ON o.frame_id = f.frame_id
             LEFT JOIN failures x ON x.frame_id = f.frame_id AND x.stage = ?2
             WHERE f.kind IN ({kinds}) {trips}",
            table = selection.table.name,
            kinds = kinds.join(", "),
            trips = selection.trips_sql("f.trip_pk"),
        );
        let sql = |e| self.sql_error(e);
        let counts = self
            .sql()
            .fetch_one(&counts, &params![selection.config_id, selection.stage, selection.max_attempts])
            .await
            .map_err(sql)?;
        let counts = (0..4).map(|i| counts.count(i)).collect::<Result<Vec<u64>, _>>().map_err(sql)?;
        let top_failures = self
            .sql()
            .fetch_all(
                "SELECT last_error, count(*) FROM failures WHERE stage = ?
                 GROUP BY last_error ORDER BY count(*) DESC, last_error LIMIT 5",
                &params![selection.stage],
            )
            .await
            .map_err(sql)?
            .iter()
            .map(|row| Ok(FailureReason { reason: row.text(0)?, frames: row.count(1)? }))
            .collect::<Result<Vec<_>, sqlx::Error>>()
            .map_err(sql)?;
        let &[applicable, done, outdated, failed] = counts.as_slice() else { unreachable!("four counts") };
        Ok(StageStatus {
            stage: selection.stage.to_string(),
            kinds: selection.kinds.iter().map(|k| k.as_str().to_string()).collect(),
            applicable,
            other_kinds: 0,
            done,
            pending: applicable - done - failed,
            outdated,
            failed,
            readiness: Readiness::Ready,
            setup: None,
            idle: 0,
            top_failures,
            coverage: None,
        })
    }

    /// How well the weather rows of configuration `config_id` are covered (`None`: a
    /// configuration never run, no rows). `fields`: the weather columns.
    pub async fn weather_coverage(
        &self,
        config_id: Option<i64>,
        fields: &[&str],
    ) -> Result<WeatherCoverage, CatalogueError> {
        let nulls: Vec<String> = fields.iter().map(|f| format!("count(*) FILTER (WHERE {f} IS NULL)")).collect();
        // `source` names the providers and methods that gave values, '+'-joined: rows whose
        // only source is the computed UV index have nothing from a provider.
        let sql = format!(
            "SELECT count(*), count(*) FILTER (WHERE source IS NULL OR source = 'computed'), {}
             FROM weather WHERE config_id IS NOT DISTINCT FROM ?",
            nulls.join(", ")
        );
        let row = self.sql().fetch_one(&sql, &params![config_id]).await.map_err(|e| self.sql_error(e))?;
        let counts = (0..fields.len() + 2)
            .map(|i| row.count(i))
            .collect::<Result<Vec<u64>, _>>()
            .map_err(|e| self.sql_error(e))?;
        Ok(WeatherCoverage {
            rows: counts[0],
            without_provider_value: counts[1],
            null_per_field: fields.iter().zip(&counts[2..]).map(|(f, n)| (f.to_string(), *n)).collect(),
        })
    }

    /// How many frames of each kind, by kind's name.
    pub async fn frames_by_kind(&self) -> Result<Vec<(String, u64)>, CatalogueError> {
        let rows = self
            .sql()
            .fetch_all("SELECT kind, count(*) FROM frames GROUP BY kind ORDER BY kind", &[])
            .await
            .map_err(|e| self.sql_error(e))?;
        rows.iter()
            .map(|row| Ok((row.text(0)?, row.count(1)?)))
            .collect::<Result<_, _>>()
            .map_err(|e| self.sql_error(e))
    }

    /// Totals and recent runs (stage counts are added by the caller, which knows the stages),
    /// and on PostgreSQL the workers running now. The queries read the same in both dialects.
    pub async fn overview(&self) -> Result<Status, CatalogueError> {
        let sql = |e| self.sql_error(e);
        let trips =
            self.sql().fetch_one("SELECT count(*) FROM trips", &[]).await.and_then(|row| row.count(0)).map_err(sql)?;
        let frames_by_kind = self.frames_by_kind().await?;
        let recent_runs = self
            .sql()
            .fetch_all(
                "SELECT run_id, command, status, started_at, finished_at, drivemeta_version, pid, processed, failed
                 FROM runs ORDER BY run_id DESC LIMIT 5",
                &[],
            )
            .await
            .map_err(sql)?
            .iter()
            .map(|row| {
                Ok(RunRecord {
                    run_id: row.integer(0)?,
                    command: row.text(1)?,
                    status: row.text(2)?,
                    started_at: row.text(3)?,
                    finished_at: row.optional_text(4)?,
                    drivemeta_version: row.text(5)?,
                    pid: row.integer(6)?,
                    processed: row.integer(7)?,
                    failed: row.integer(8)?,
                })
            })
            .collect::<Result<Vec<_>, sqlx::Error>>()
            .map_err(sql)?;
        let workers = self.backend.workers().await.map_err(sql)?;
        Ok(Status {
            catalogue: self.location().to_string(),
            schema_version: self.schema_version().await?,
            trips,
            frames: frames_by_kind.iter().map(|(_, n)| n).sum(),
            frames_by_kind,
            stages: Vec::new(),
            recent_runs,
            workers,
        })
    }
}
