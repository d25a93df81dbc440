//! The catalogue: the SQLite file (or PostgreSQL database) that holds frames, stage results,
//! failures and runs. All SQL lives under this module; the rest of drivemeta talks to
//! [`Catalogue`] and, for a stage run, to a [`StageStore`] and does not know which database
//! it is. Each database is a backend (`sqlite`, `postgres`) that implements one interface,
//! `backend::Backend`, whole; what reads the same in both is written once over it (`sql` for
//! statements, `dialect` for DDL): this module's stage configurations and runs, `status`,
//! `models`, `calibrations`, `weather_cache`, `schema`, `rollup`, `selection`, `outcomes`.
//!
//! Opening checks that the file is a drivemeta catalogue this version understands before
//! touching it, then applies the embedded migrations (`migrations/`). Connections use WAL
//! and `synchronous=NORMAL`: a commit survives a crash of the process; a power loss may
//! drop the last commits but never corrupts the file, and every write is an idempotent,
//! transactional batch, so running again finishes the work.

mod backend;
mod calibrations;
mod copy;
mod dialect;
mod error_text;
mod ingest;
mod location;
mod migrations;
mod models;
mod outcomes;
mod postgres;
mod reader;
mod rollup;
mod runs;
mod schema;
mod selection;
mod session;
mod sql;
mod sqlite;
mod stage_store;
mod status;
mod weather_cache;

pub use calibrations::{CalibrationChange, StoredCalibration};
pub use copy::CopyCounts;
pub use error_text::{error_chain_text, sql_text};
pub use ingest::{IngestRow, IngestWriter, Rejection};
pub use location::{Location, PostgresUrl};
pub use models::Registration;
pub use outcomes::WrongWidth;
pub use reader::{CatalogueReader, ReadError};
pub use schema::labels_columns;
pub use session::SessionLimits;
pub use sqlite::lock::{LockError, RunLock, lock_path};
/// A fresh SQLite catalogue of image frames, for the tests of the layers above.
#[cfg(test)]
pub(crate) use sqlite::tests::catalogue as test_catalogue_of_image_frames;
pub use stage_store::{ClaimedFrame, StageStore, StageStoreError};
pub use status::{FailureReason, Readiness, RunRecord, StageStatus, Status, WeatherCoverage, WorkerRecord};
pub use weather_cache::{WeatherCache, WeatherCacheError};

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use backend::Backend;
use sql::{Sql, params};

/// Marks a SQLite file as a drivemeta catalogue (`PRAGMA application_id`, "DRMT").
pub const APPLICATION_ID: i32 = 0x4452_4D54;

#[derive(Debug, thiserror::Error)]
pub enum CatalogueError {
    /// `--trip` names a trip the catalogue does not hold (a usage error: exit 64).
    #[error("trip(s) not in the catalogue: {0} (`drivemeta status` lists what is there; ingest the trip first)")]
    UnknownTrips(String),
    #[error(
        "{path} is not a SQLite file; drivemeta left it untouched. Use --catalogue with a new file name or an existing catalogue"
    )]
    NotSqlite { path: PathBuf },
    #[error(
        "{path} is a SQLite database but not a drivemeta catalogue (tables: {tables}); drivemeta left it untouched. Use --catalogue with a new file name"
    )]
    NotCatalogue { path: PathBuf, tables: String },
    #[error(
        "{catalogue}: schema {schema} holds tables that are not a drivemeta catalogue's ({tables}); drivemeta left them untouched. Use a new database (createdb) or another schema (add ?options=-csearch_path%3DNAME to the URL)"
    )]
    NotPgCatalogue { catalogue: Location, schema: String, tables: String },
    #[error(
        "{catalogue} was migrated by a newer drivemeta (schema version {found}; this drivemeta {version} knows up to {known}); nothing was changed. Upgrade drivemeta"
    )]
    TooNew { catalogue: Location, found: i64, known: i64, version: &'static str },
    #[error("cannot open the catalogue {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error(
        "cannot create the catalogue {path}: the folder {folder} does not exist; create it (mkdir -p {folder}) or give --catalogue a path in an existing folder"
    )]
    NoFolder { path: PathBuf, folder: PathBuf },
    #[error(
        "there is no catalogue at {path}; check --catalogue (or DRIVEMETA_CATALOGUE). A new catalogue is made by `drivemeta ingest`"
    )]
    Missing { path: PathBuf },
    #[error("catalogue {catalogue}: {}{hint}", sql_text(source), hint = sqlite::integrity::damage_hint(source, catalogue))]
    Sql { catalogue: Location, source: sqlx::Error },
    #[error(
        "catalogue {path} is damaged ({problems}); nothing was written. Restore it from a backup, or salvage what SQLite can still read: `sqlite3 {path} .recover | sqlite3 NEW.sqlite`"
    )]
    Damaged { path: PathBuf, problems: String },
    #[error(
        "catalogue {path} has {links} names (hard links); SQLite keeps its journal beside the name it is given, so two names can corrupt it. Keep one: remove the other links, or copy the file"
    )]
    HardLinked { path: PathBuf, links: u64 },
    #[error(
        "catalogue {path} cannot be written here (a read-only filesystem, or no write permission on the file or its folder). {command} writes to it; status, export, report and the list commands work read-only"
    )]
    ReadOnly { path: PathBuf, command: String },
    #[error(
        "catalogue {catalogue} is at schema version {found}{declared}, and this drivemeta (version {version}) reads version {known}; the commands that only read do not upgrade a catalogue. Upgrade it once where it can be written, with `drivemeta --catalogue {catalogue} catalogue migrate` (ingest and run upgrade it too), then read it"
    )]
    Outdated { catalogue: Location, found: i64, known: i64, declared: &'static str, version: &'static str },
    #[error("catalogue {catalogue}: {why}")]
    Unreachable { catalogue: Location, why: String },
    #[error("catalogue {catalogue}: migration failed: {source}")]
    Migrate { catalogue: Location, source: sqlx::migrate::MigrateError },
    #[error("{what} works on SQLite catalogues only so far; {hint}")]
    SqliteOnly { what: &'static str, hint: &'static str },
}

/// An open catalogue. Cheap to clone (the pool is shared).
#[derive(Debug, Clone)]
pub struct Catalogue {
    /// The database that holds it (see [`backend`]).
    backend: Arc<dyn Backend>,
    /// Opened to read only ([`Catalogue::open_for_reading`]): nothing may be written.
    read_only: bool,
}

/// The refusal of a read-only command to read a catalogue older than this binary.
fn outdated(catalogue: Location, found: i64, known: i64, columns_missing: bool) -> CatalogueError {
    CatalogueError::Outdated {
        catalogue,
        found,
        known,
        declared: if columns_missing { " without every column this drivemeta's stages declare" } else { "" },
        version: env!("CARGO_PKG_VERSION"),
    }
}

/// Now as RFC 3339 text (the bookkeeping columns' format).
pub(crate) fn now_text() -> String {
    chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Millis, true)
}

/// Whether a process with this pid exists on this machine (`kill(pid, 0)`; EPERM means it
/// exists under another user).
fn process_alive(pid: i64) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else { return false };
    if pid <= 0 {
        return false;
    }
    // SAFETY: signal 0 sends nothing; it only checks that the process exists.
    let result = unsafe { libc::kill(pid, 0) };
    result == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// A PostgreSQL ingest on another host that recorded no batch for this long is taken as dead.
const INGEST_SILENCE: Duration = Duration::from_secs(30 * 60);

impl Catalogue {
    /// A catalogue over `backend`, as a backend's opener makes it.
    fn with_backend(backend: Arc<dyn Backend>, read_only: bool) -> Catalogue {
        Catalogue { backend, read_only }
    }

    /// The same catalogue with a worker's limits on its PostgreSQL transactions, statements
    /// and reconnections (see [`SessionLimits`]); nothing changes on SQLite. Set before the
    /// stages take their clones.
    pub fn with_session_limits(mut self, limits: SessionLimits) -> Catalogue {
        self.backend = self.backend.with_session_limits(limits);
        self
    }

    /// Opens (creating if missing) and migrates the catalogue at `location`: a SQLite file, or
    /// a PostgreSQL database.
    pub async fn open(location: impl Into<Location>) -> Result<Catalogue, CatalogueError> {
        backend::opener(&location.into()).open().await
    }

    /// [`Catalogue::open`] for commands that need frames already there (`status`, `run`,
    /// `export`, `report`, listings): a SQLite path where no file is is refused, never
    /// created empty (a mistyped path would otherwise show 0 frames and leave files behind).
    pub async fn open_existing(location: impl Into<Location>) -> Result<Catalogue, CatalogueError> {
        let opener = backend::opener(&location.into());
        opener.refuse_missing()?;
        opener.open().await
    }

    /// For the commands that only read (`status`, `export`, `report`, the listings): the
    /// catalogue opened read-only, never migrated, so that they work on a read-only mount, a
    /// full disk and with a PostgreSQL role that may only SELECT. One older than this binary
    /// (migrations or stage columns it lacks) is refused with what to run; a missing SQLite
    /// file too, never created.
    pub async fn open_for_reading(location: impl Into<Location>) -> Result<Catalogue, CatalogueError> {
        backend::opener(&location.into()).open_for_reading().await
    }

    /// For `catalogue check`: a SQLite catalogue opened read-only as it is (no migrations,
    /// which would read the pages being checked); a PostgreSQL one as always.
    pub async fn open_for_checking(location: impl Into<Location>) -> Result<Catalogue, CatalogueError> {
        backend::opener(&location.into()).open_for_checking().await
    }

    /// Whether the catalogue was opened read-only ([`Catalogue::open_for_reading`]).
    pub fn is_read_only(&self) -> bool {
        self.read_only
    }

    /// Before a command writes: a SQLite catalogue small enough to check quickly (up to
    /// 256 MiB, or `DRIVEMETA_CHECK_UP_TO_MIB`) must pass `PRAGMA quick_check`, unless it is
    /// exactly as the last command that found it whole left it (its seal, `sqlite::integrity::Seal`); a larger
    /// one is checked on demand (`drivemeta catalogue check`), since its check reads every page.
    pub async fn check_before_writing(&self) -> Result<(), CatalogueError> {
        self.backend.check_before_writing().await
    }

    /// After `drivemeta catalogue check` found it whole: records so beside the file, as it is
    /// now, so that the next writing command need not check it again.
    pub fn record_found_whole(&self) {
        self.backend.record_found_whole();
    }

    /// SQLite's full check of every page and index (`quick`: without matching indexes to
    /// tables): `["ok"]`, or the problems found (at most `limit`).
    pub async fn check(&self, quick: bool, limit: u32) -> Result<Vec<String>, CatalogueError> {
        self.backend.check(quick, limit).await
    }

    /// The SQLite file or PostgreSQL database it was opened from (`Display` hides a password).
    pub fn location(&self) -> &Location {
        self.backend.location()
    }

    /// The SQLite file; `None` on PostgreSQL.
    pub fn sqlite_file(&self) -> Option<&Path> {
        self.backend.sqlite_file()
    }

    /// Whether many workers share the catalogue at once (PostgreSQL: no run lock, leased
    /// claims, workers in `status`).
    pub fn is_shared(&self) -> bool {
        self.backend.is_shared()
    }

    /// The bookkeeping SQL written once for every backend runs here (see [`sql`]).
    fn sql(&self) -> &dyn Sql {
        self.backend.sql()
    }

    fn sql_error(&self, source: sqlx::Error) -> CatalogueError {
        self.backend.saw_error(&source);
        CatalogueError::Sql { catalogue: self.location().clone(), source }
    }

    /// How the stage tables differ from the stages' declarations (empty: they match).
    pub async fn schema_differences(&self) -> Result<Vec<String>, CatalogueError> {
        self.backend.schema_differences().await.map_err(|e| self.sql_error(e))
    }

    /// The schema version: the SQLite migrations' number the catalogue is at (a PostgreSQL
    /// catalogue's single migration holds schema version 8).
    pub async fn schema_version(&self) -> Result<i64, CatalogueError> {
        self.backend.schema_version().await.map_err(|e| self.sql_error(e))
    }

    /// Records the start of a command; returns its run id.
    pub async fn begin_run(&self, command: &str, config: &serde_json::Value) -> Result<i64, CatalogueError> {
        self.runs().begin_run(command, config).await.map_err(|e| self.sql_error(e))
    }

    /// Recomputes the `label_cells` cells of the trips that writes left stale (see
    /// `rollup`); returns how many trips it recomputed. Commands that write call it before
    /// they end; until then (or after a kill) `label_cells` computes those trips' cells at
    /// query time, so its answers never depend on it.
    pub async fn refresh_cells(&self) -> Result<u64, CatalogueError> {
        let started = std::time::Instant::now();
        let trips = self.backend.refresh_cells().await.map_err(|e| self.sql_error(e))?;
        if trips > 0 {
            tracing::info!(
                trips,
                seconds = started.elapsed().as_secs_f64(),
                "label_cells: recomputed the cells of changed trips"
            );
        }
        Ok(trips)
    }

    /// Lists every trip as stale, for the next [`Catalogue::refresh_cells`]: after writes
    /// that no trigger sees (rows inserted by hand into a SQLite catalogue, a copy).
    pub async fn mark_all_cells_stale(&self) -> Result<(), CatalogueError> {
        let stale = rollup::mark_all_stale_sql(self.sql().dialect());
        self.sql().execute(&stale, &[]).await.map(drop).map_err(|e| self.sql_error(e))
    }

    /// [`Catalogue::refresh_cells`] where a failure should not fail the command (its writes
    /// are committed; the cells stay stale and exact, and the next command recomputes them).
    pub async fn refresh_cells_or_warn(&self) {
        if let Err(e) = self.refresh_cells().await {
            tracing::warn!(
                "label_cells: the changed trips' cells were not recomputed ({e}); queries compute them until the next command does"
            );
        }
    }

    /// Records the end of a command. Counts already added by batches stay; `details` is a
    /// JSON summary.
    pub async fn finish_run(
        &self,
        run_id: i64,
        status: &str,
        details: &serde_json::Value,
    ) -> Result<(), CatalogueError> {
        self.runs().finish_run(run_id, status, details).await.map_err(|e| self.sql_error(e))
    }

    /// Records that a command ended with an error, and passes the error on.
    pub async fn fail_run(&self, run_id: i64, error: anyhow::Error) -> anyhow::Error {
        let details = serde_json::json!({ "error": format!("{error:#}") });
        match self.finish_run(run_id, "failed", &details).await {
            Ok(()) => error,
            // The run's own error first: it is what went wrong, and likely why recording failed.
            Err(recording) => anyhow::anyhow!(
                "{} (and recording the failure in the catalogue failed too: {recording})",
                error_chain_text(&error)
            ),
        }
    }

    /// Marks `run` commands still recorded as running as abandoned. SQLite: only call while
    /// holding the run lock, so that none of them can be alive. PostgreSQL: the runs whose
    /// heartbeat is older than `lease` (other workers may be alive).
    pub async fn mark_abandoned_runs(&self, except_run_id: i64, lease: Duration) -> Result<u64, CatalogueError> {
        self.runs().mark_abandoned_runs(except_run_id, lease).await.map_err(|e| self.sql_error(e))
    }

    /// Marks ingests recorded as running whose process is gone (killed, or out of disk) as
    /// abandoned; an ingest takes no lock, so its liveness is its process. On SQLite (a local
    /// file) and for a PostgreSQL ingest of this host, the recorded pid: a process that is
    /// alive, or a pid reused since, keeps its row `running`, so a live ingest is never marked.
    /// A PostgreSQL ingest of another host is gone when it recorded no batch for 30 minutes.
    pub async fn mark_dead_ingests_abandoned(&self) -> Result<u64, CatalogueError> {
        let mut marked = 0;
        for run_id in self.dead_ingests().await? {
            marked += self
                .sql()
                .execute(
                    "UPDATE runs SET status = 'abandoned' WHERE run_id = ? AND status = 'running'",
                    &params![run_id],
                )
                .await
                .map_err(|e| self.sql_error(e))?;
        }
        Ok(marked)
    }

    /// The ingests recorded as running whose process is gone (see
    /// [`Catalogue::mark_dead_ingests_abandoned`]), found without writing: what `status`
    /// shows as abandoned, since it only reads.
    pub async fn dead_ingests(&self) -> Result<Vec<i64>, CatalogueError> {
        self.runs().dead_ingests(INGEST_SILENCE).await.map_err(|e| self.sql_error(e))
    }

    /// The backend's record of runs (see [`runs::Runs`]).
    fn runs(&self) -> &dyn runs::Runs {
        self.backend.runs()
    }

    /// The id of a stage configuration (version + parameters), registering it if new.
    pub async fn stage_config_id(
        &self,
        stage: &str,
        version: u32,
        params: &serde_json::Value,
    ) -> Result<i64, CatalogueError> {
        let params = params.to_string();
        self.sql()
            .execute(
                "INSERT INTO stage_configs (stage, version, params, first_used_at) VALUES (?, ?, ?, ?)
                 ON CONFLICT (stage, version, params) DO NOTHING",
                &params![stage, version, &params, &now_text()],
            )
            .await
            .map_err(|e| self.sql_error(e))?;
        self.find_stage_config(stage, version, &params).await.map(|id| id.expect("just inserted"))
    }

    /// The id of a stage configuration if it was ever used.
    pub async fn find_stage_config(
        &self,
        stage: &str,
        version: u32,
        params: &str,
    ) -> Result<Option<i64>, CatalogueError> {
        let sql = "SELECT config_id FROM stage_configs WHERE stage = ? AND version = ? AND params = ?";
        let row = self.sql().fetch_optional(sql, &params![stage, version, params]).await;
        row.and_then(|row| row.map(|row| row.integer(0)).transpose()).map_err(|e| self.sql_error(e))
    }

    /// The most recently registered configuration of a stage at `version` (what the last
    /// run used), for `status` when no configuration file is given.
    pub async fn latest_stage_config(&self, stage: &str, version: u32) -> Result<Option<i64>, CatalogueError> {
        let sql = "SELECT max(config_id) FROM stage_configs WHERE stage = ? AND version = ?";
        let row = self.sql().fetch_one(sql, &params![stage, version]).await;
        row.and_then(|row| row.optional_integer(0)).map_err(|e| self.sql_error(e))
    }

    /// Resolves trip ids to their keys; unknown trips are an error naming them.
    pub async fn trip_keys(&self, trip_ids: &[String]) -> anyhow::Result<Vec<i64>> {
        let mut keys = Vec::with_capacity(trip_ids.len());
        let mut unknown = Vec::new();
        for trip_id in trip_ids {
            let row = self.sql().fetch_optional("SELECT trip_pk FROM trips WHERE trip_id = ?", &params![trip_id]).await;
            let key = row.and_then(|row| row.map(|row| row.integer(0)).transpose()).map_err(|e| self.sql_error(e))?;
            match key {
                Some(key) => keys.push(key),
                None => unknown.push(trip_id.as_str()),
            }
        }
        if !unknown.is_empty() {
            return Err(CatalogueError::UnknownTrips(unknown.join(", ")).into());
        }
        Ok(keys)
    }

    /// Closes the connections. A SQLite file this command found whole before writing gets its
    /// seal (see [`Catalogue::check_before_writing`]): once closed, the write-ahead log is
    /// folded in, and what the file is then is what the next command compares.
    pub async fn close(&self) {
        self.backend.close(!self.read_only).await;
    }
}
