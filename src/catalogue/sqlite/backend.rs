//! [`Backend`] for a SQLite file: the pool the bookkeeping uses, the file's integrity (checked
//! before writing, sealed at close), the rollup's refresh under SQLite's write lock, and the
//! stage runs, ingest and copy over connections of their own.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use sqlx::SqlitePool;

use super::SqliteStageStore;
use super::dialect::SQLITE;
use super::integrity;
use crate::catalogue::backend::Backend;
use crate::catalogue::copy::TableCopy;
use crate::catalogue::ingest::IngestConnection;
use crate::catalogue::rollup::{self, STALE, TRIPS_PER_REFRESH};
use crate::catalogue::runs::Runs;
use crate::catalogue::session::SessionLimits;
use crate::catalogue::sql::Sql;
use crate::catalogue::stage_store::{StageStore, StageStoreError};
use crate::catalogue::{CatalogueError, Location, schema};
use crate::contract::{PendingScan, Selection, Value};

/// A SQLite catalogue. `found_whole`: this command found the file whole before writing
/// (checked, or unchanged since it last was), so closing it records its [`integrity::Seal`].
#[derive(Debug, Clone)]
pub(in crate::catalogue) struct SqliteBackend {
    pub(super) pool: SqlitePool,
    pub(super) file: PathBuf,
    pub(super) location: Location,
    found_whole: Arc<AtomicBool>,
}

impl SqliteBackend {
    pub(super) fn new(pool: SqlitePool, file: PathBuf) -> SqliteBackend {
        SqliteBackend { pool, location: Location::Sqlite(file.clone()), file, found_whole: Arc::default() }
    }

    fn error(&self, source: sqlx::Error) -> CatalogueError {
        self.saw_error(&source);
        CatalogueError::Sql { catalogue: self.location.clone(), source }
    }
}

#[async_trait::async_trait]
impl Backend for SqliteBackend {
    fn location(&self) -> &Location {
        &self.location
    }

    fn sqlite_file(&self) -> Option<&Path> {
        Some(&self.file)
    }

    /// One run writes it at a time (the run lock).
    fn is_shared(&self) -> bool {
        false
    }

    /// One local writer, which the limits do not constrain.
    fn with_session_limits(&self, _limits: SessionLimits) -> Arc<dyn Backend> {
        Arc::new(self.clone())
    }

    fn sql(&self) -> &dyn Sql {
        &self.pool
    }

    fn runs(&self) -> &dyn Runs {
        &self.pool
    }

    async fn schema_version(&self) -> Result<i64, sqlx::Error> {
        sqlx::query_scalar("SELECT coalesce(max(version), 0) FROM _sqlx_migrations").fetch_one(&self.pool).await
    }

    async fn schema_differences(&self) -> Result<Vec<String>, sqlx::Error> {
        schema::differences(&self.pool).await
    }

    /// A file small enough to check quickly (up to 256 MiB, or `DRIVEMETA_CHECK_UP_TO_MIB`)
    /// must pass `PRAGMA quick_check`, unless it is exactly as the last command that found it
    /// whole left it ([`integrity::Seal`]); a larger one is checked on demand (`drivemeta
    /// catalogue check`), since its check reads every page.
    async fn check_before_writing(&self) -> Result<(), CatalogueError> {
        let file = &self.file;
        let size = std::fs::metadata(file).map(|m| m.len()).unwrap_or(0);
        if size > integrity::quick_check_up_to() {
            tracing::debug!(
                "{} is {} MiB: its integrity is checked by `drivemeta catalogue check`, not at every start",
                file.display(),
                size >> 20
            );
            return Ok(());
        }
        if integrity::Seal::now(file).is_some_and(|now| integrity::Seal::recorded(file) == Some(now)) {
            tracing::debug!("{} is as the last command that found it whole left it: not checked again", file.display());
            self.found_whole.store(true, Ordering::Relaxed);
            return Ok(());
        }
        tracing::debug!("{}: quick_check before writing (changed since it was last found whole)", file.display());
        let problems = integrity::check(&self.pool, true, 5).await.map_err(|e| self.error(e))?;
        if problems != ["ok"] {
            return Err(CatalogueError::Damaged { path: file.clone(), problems: problems.join("; ") });
        }
        self.found_whole.store(true, Ordering::Relaxed);
        Ok(())
    }

    fn record_found_whole(&self) {
        if let Some(seal) = integrity::Seal::now(&self.file) {
            seal.record(&self.file);
        }
    }

    async fn check(&self, quick: bool, limit: u32) -> Result<Vec<String>, CatalogueError> {
        integrity::check(&self.pool, quick, limit).await.map_err(|e| self.error(e))
    }

    /// A file SQLite finds damaged is not recorded whole at close, whatever it was at open.
    fn saw_error(&self, error: &sqlx::Error) {
        if integrity::is_damage(error) {
            self.found_whole.store(false, Ordering::Relaxed);
        }
    }

    /// Once closed, the write-ahead log is folded in, and what the file is then is what the
    /// next command compares with its seal.
    async fn close(&self, wrote: bool) {
        self.pool.close().await;
        if self.found_whole.load(Ordering::Relaxed)
            && wrote
            && let Some(seal) = integrity::Seal::now(&self.file)
        {
            seal.record(&self.file);
        }
    }

    async fn refresh_cells(&self) -> Result<u64, sqlx::Error> {
        let [delete, insert] = rollup::refresh_sql(&SQLITE);
        let mut refreshed = 0;
        loop {
            // Immediate: the writers' deltas wait until the trips are recomputed.
            let mut transaction = self.pool.begin_with("BEGIN IMMEDIATE").await?;
            let trips: Vec<i64> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
                "SELECT trip_pk FROM {STALE} ORDER BY trip_pk LIMIT {TRIPS_PER_REFRESH}"
            )))
            .fetch_all(&mut *transaction)
            .await?;
            if !trips.is_empty() {
                let list = serde_json::to_string(&trips).expect("integers serialise");
                let forget = format!("DELETE FROM {STALE} WHERE trip_pk IN (SELECT value FROM json_each(?1))");
                for sql in [&delete, &insert, &forget] {
                    sqlx::query(sqlx::AssertSqlSafe(sql.clone())).bind(&list).execute(&mut *transaction).await?;
                }
            }
            transaction.commit().await?;
            refreshed += trips.len() as u64;
            if trips.len() < TRIPS_PER_REFRESH {
                return Ok(refreshed);
            }
        }
    }

    async fn stage_store(
        &self,
        selection: Selection,
        _run_id: i64,
        _lease: Duration,
    ) -> Result<Arc<dyn StageStore>, StageStoreError> {
        Ok(Arc::new(SqliteStageStore::open(self.file.clone(), selection)?))
    }

    fn pending_scan(&self, selection: Selection) -> Result<Box<dyn PendingScan>, StageStoreError> {
        Ok(Box::new(SqliteStageStore::open(self.file.clone(), selection)?))
    }

    async fn ingest_connection(&self) -> Result<Box<dyn IngestConnection>, sqlx::Error> {
        Ok(Box::new(super::ingest::SqliteIngest(self.pool.acquire().await?)))
    }

    async fn read_table(&self, sql: String, sender: tokio::sync::mpsc::Sender<Vec<Vec<Value>>>) -> anyhow::Result<()> {
        super::copy::read_table(self.file.clone(), sql, sender).await
    }

    async fn begin_table_copy(&self) -> anyhow::Result<Box<dyn TableCopy>> {
        super::copy::begin_table_copy(self.file.clone()).await
    }
}
