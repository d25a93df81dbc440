//! The interface a catalogue backend implements whole ([`Backend`]): SQLite (`sqlite`) and
//! PostgreSQL (`postgres`) each implement it in their own module, and [`super::Catalogue`]
//! holds one as `Arc<dyn Backend>`. Everything above this trait (status, stage
//! configurations, models, calibrations, the weather cache, the rollup's upkeep) is written
//! once, over [`Sql`] where the statements read the same in both dialects.
//!
//! A catalogue is opened through the other half, [`Opener`], which exists before any
//! catalogue does: [`opener`] is the one place that knows which backends there are.
//!
//! A third backend (DuckDB, ClickHouse) is one new module that implements these two traits
//! and the ones they hand out ([`Sql`], [`Runs`], [`StageStore`], [`PendingScan`],
//! [`IngestConnection`], [`TableCopy`], the reader's [`ReadConnection`], and
//! [`super::dialect::Dialect`] for its DDL), plus its arm in [`Location`] and in [`opener`].

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use super::copy::TableCopy;
use super::ingest::IngestConnection;
use super::reader::{ReadConnection, ReadError};
use super::runs::Runs;
use super::session::SessionLimits;
use super::sql::Sql;
use super::stage_store::{StageStore, StageStoreError};
use super::status::WorkerRecord;
use super::{Catalogue, CatalogueError, Location};
use crate::contract::{PendingScan, Selection, Value};
use crate::weather::store::Claim;

/// How the catalogues of one backend are opened, for the place a [`Location`] names.
#[async_trait::async_trait]
pub(super) trait Opener: Send + Sync {
    /// Opens (creating if missing) and migrates the catalogue, for the commands that write.
    async fn open(&self) -> Result<Catalogue, CatalogueError>;

    /// Refuses a catalogue that is not there yet, where opening would make it (a SQLite file):
    /// for the commands that need frames already there.
    fn refuse_missing(&self) -> Result<(), CatalogueError> {
        Ok(())
    }

    /// For the commands that only read: opened read-only, never migrated; one older than this
    /// binary is refused with what to run.
    async fn open_for_reading(&self) -> Result<Catalogue, CatalogueError>;

    /// For `catalogue check`: opened so that the check reads it as it is (as
    /// [`Opener::open`] where opening changes nothing it checks).
    async fn open_for_checking(&self) -> Result<Catalogue, CatalogueError> {
        self.open().await
    }

    /// The read-only connection of export and the report (blocking; a backend that awaits its
    /// rows does so on the current Tokio runtime).
    fn open_reader(&self) -> Result<Box<dyn ReadConnection>, ReadError>;
}

/// The opener of the backend that `location` names.
pub(super) fn opener(location: &Location) -> Box<dyn Opener> {
    match location {
        Location::Sqlite(path) => Box::new(super::sqlite::open::SqliteOpener(path.clone())),
        Location::Postgres(url) => Box::new(super::postgres::PgOpener(url.clone())),
    }
}

/// A catalogue's database: what a backend implements whole (see the module's doc).
#[async_trait::async_trait]
pub(super) trait Backend: Send + Sync + std::fmt::Debug {
    // ---- what it is ---------------------------------------------------------------------

    /// The SQLite file or PostgreSQL database it was opened from.
    fn location(&self) -> &Location;

    /// The catalogue's file, where it is one: the run lock and the integrity seal lie beside
    /// it. `None` for a server.
    fn sqlite_file(&self) -> Option<&Path> {
        None
    }

    /// Whether many workers write it at once (a server): then there is no run lock, claims
    /// are leased, and status shows the workers.
    fn is_shared(&self) -> bool;

    /// The same backend with a worker's limits on its transactions, statements and
    /// reconnections; a backend without a server ignores them.
    fn with_session_limits(&self, limits: SessionLimits) -> Arc<dyn Backend>;

    /// Its limits (the defaults where it has none).
    fn session_limits(&self) -> SessionLimits {
        SessionLimits::default()
    }

    // ---- SQL written once, runs ---------------------------------------------------------

    /// The bookkeeping SQL that reads the same in every dialect runs here.
    fn sql(&self) -> &dyn Sql;

    /// The record of commands' runs.
    fn runs(&self) -> &dyn Runs;

    // ---- schema and integrity -----------------------------------------------------------

    /// The schema version (the SQLite migrations' number it matches).
    async fn schema_version(&self) -> Result<i64, sqlx::Error>;

    /// How its stage tables differ from the stages' declarations (empty: they match).
    async fn schema_differences(&self) -> Result<Vec<String>, sqlx::Error>;

    /// Before a command writes: refuses a damaged catalogue (see
    /// [`super::Catalogue::check_before_writing`]).
    async fn check_before_writing(&self) -> Result<(), CatalogueError> {
        Ok(())
    }

    /// Records that the catalogue was found whole, as it is now.
    fn record_found_whole(&self) {}

    /// The database's full check of its pages and indexes: `["ok"]`, or the problems found.
    async fn check(&self, _quick: bool, _limit: u32) -> Result<Vec<String>, CatalogueError> {
        Err(CatalogueError::SqliteOnly {
            what: "`catalogue check`",
            hint: "run it on a SQLite catalogue (`drivemeta catalogue copy` moves one between the two)",
        })
    }

    /// Hears every SQL error the catalogue reports (a damaged file is not sealed at close).
    fn saw_error(&self, _error: &sqlx::Error) {}

    /// Closes its connections; `wrote`: the command could write (not opened read-only).
    async fn close(&self, wrote: bool);

    // ---- the parts with their own SQL per backend ---------------------------------------

    /// Recomputes the rollup cells of the trips that writes left stale; returns how many.
    async fn refresh_cells(&self) -> Result<u64, sqlx::Error>;

    /// The workers running now (a shared catalogue's; none elsewhere).
    async fn workers(&self) -> Result<Vec<WorkerRecord>, sqlx::Error> {
        Ok(Vec::new())
    }

    /// The claims and the writer of one stage run.
    async fn stage_store(
        &self,
        selection: Selection,
        run_id: i64,
        lease: Duration,
    ) -> Result<Arc<dyn StageStore>, StageStoreError>;

    /// A read-only walk over a stage's pending frames.
    fn pending_scan(&self, selection: Selection) -> Result<Box<dyn PendingScan>, StageStoreError>;

    /// The one connection an ingest writes its batches over.
    async fn ingest_connection(&self) -> Result<Box<dyn IngestConnection>, sqlx::Error>;

    /// Streams the rows of `sql` (a table's columns) to `sender` in chunks, for a copy.
    async fn read_table(&self, sql: String, sender: tokio::sync::mpsc::Sender<Vec<Vec<Value>>>) -> anyhow::Result<()>;

    /// One table's copy into this catalogue, in one transaction.
    async fn begin_table_copy(&self) -> anyhow::Result<Box<dyn TableCopy>>;

    /// After a copy wrote every table with its keys: whatever makes new keys continue after
    /// them.
    async fn after_copy(&self) -> Result<(), sqlx::Error> {
        Ok(())
    }

    // ---- the weather cache's claims -----------------------------------------------------
    // Where one run works at a time (the run lock), every claim is granted and nothing needs
    // keeping or giving back: the defaults.

    /// Claims the (location, day) pairs of `provider` this process (`holder`) is about to
    /// fetch, for `ttl`; pairs fetched meanwhile (whole, or at all since `since_s`) are left
    /// out, pairs another live worker holds are counted.
    async fn claim_weather_days(
        &self,
        _provider: &str,
        pairs: &[(String, i64)],
        _holder: &str,
        _ttl: Duration,
        _since_s: f64,
    ) -> Result<Claim, sqlx::Error> {
        Ok(Claim { mine: pairs.to_vec(), held_elsewhere: 0 })
    }

    /// Renews `holder`'s weather claims every quarter of `ttl` until the task is aborted.
    fn keep_weather_claims(&self, _holder: &str, _ttl: Duration) -> Option<tokio::task::JoinHandle<()>> {
        None
    }
}
