//! [`Backend`] for a PostgreSQL catalogue that many workers share: bounded sessions, the
//! rollup's refresh one at a time (an advisory lock), leased stage claims, the workers that
//! status shows, and the weather cache's claims (`weather_claims`).

use std::sync::Arc;
use std::time::Duration;

use super::PgBackend;
use super::dialect::POSTGRES;
use super::stage_store::{PgPendingScan, PgStageStore};
use crate::catalogue::backend::Backend;
use crate::catalogue::copy::TableCopy;
use crate::catalogue::ingest::IngestConnection;
use crate::catalogue::rollup::{self, STALE, TRIPS_PER_REFRESH};
use crate::catalogue::runs::Runs;
use crate::catalogue::session::SessionLimits;
use crate::catalogue::sql::Sql;
use crate::catalogue::stage_store::{StageStore, StageStoreError};
use crate::catalogue::status::WorkerRecord;
use crate::catalogue::{CatalogueError, Location, schema};
use crate::contract::{PendingScan, Selection, Value};
use crate::weather::store::Claim;

#[async_trait::async_trait]
impl Backend for PgBackend {
    fn location(&self) -> &Location {
        &self.location
    }

    fn is_shared(&self) -> bool {
        true
    }

    fn with_session_limits(&self, limits: SessionLimits) -> Arc<dyn Backend> {
        Arc::new(PgBackend { limits, ..self.clone() })
    }

    fn session_limits(&self) -> SessionLimits {
        self.limits.clone()
    }

    fn sql(&self) -> &dyn Sql {
        self
    }

    fn runs(&self) -> &dyn Runs {
        self
    }

    async fn schema_version(&self) -> Result<i64, sqlx::Error> {
        PgBackend::schema_version(self).await
    }

    async fn schema_differences(&self) -> Result<Vec<String>, sqlx::Error> {
        schema::differences(self).await
    }

    async fn close(&self, _wrote: bool) {
        self.pool.close().await;
    }

    async fn refresh_cells(&self) -> Result<u64, sqlx::Error> {
        let [delete, insert] = rollup::refresh_sql(&POSTGRES);
        let mut refreshed = 0;
        loop {
            // Bounded: it holds its trips' lock alone, which delta writers wait for, so a
            // refresh stopped inside it must free them within about a lease.
            let mut transaction = super::begin_bounded(&self.pool, &self.limits).await?;
            // One refresh at a time: a second one would compute from an older snapshot and
            // could store it over the first's.
            super::advisory_xact_lock(&mut transaction, "drivemeta rollup refresh").await?;
            // Only entries committed before this statement go; a writer committing later keeps
            // its trip stale, and the next refresh sees its rows.
            let trips: Vec<i64> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
                "WITH taken AS (
                     DELETE FROM {STALE} WHERE trip_pk IN (
                         SELECT DISTINCT trip_pk FROM {STALE} ORDER BY trip_pk LIMIT {TRIPS_PER_REFRESH})
                     RETURNING trip_pk)
                 SELECT DISTINCT trip_pk FROM taken ORDER BY trip_pk"
            )))
            .fetch_all(&mut *transaction)
            .await?;
            if !trips.is_empty() {
                // Alone on these trips: writers adding deltas to them have committed, and
                // those after wait, then add theirs to the cells computed here.
                super::lock_rollup_trips(&mut transaction, &trips, false).await?;
                for sql in [&delete, &insert] {
                    sqlx::query(sqlx::AssertSqlSafe(sql.clone())).bind(&trips).execute(&mut *transaction).await?;
                }
            }
            transaction.commit().await?;
            refreshed += trips.len() as u64;
            if trips.len() < TRIPS_PER_REFRESH {
                return Ok(refreshed);
            }
        }
    }

    async fn workers(&self) -> Result<Vec<WorkerRecord>, sqlx::Error> {
        PgBackend::workers(self).await
    }

    async fn stage_store(
        &self,
        selection: Selection,
        run_id: i64,
        lease: Duration,
    ) -> Result<Arc<dyn StageStore>, StageStoreError> {
        let store =
            PgStageStore::new(self.pool.clone(), self.limits.clone(), self.location.clone(), selection, run_id, lease)
                .await?;
        Ok(Arc::new(store))
    }

    fn pending_scan(&self, selection: Selection) -> Result<Box<dyn PendingScan>, StageStoreError> {
        Ok(Box::new(PgPendingScan { pool: self.pool.clone(), selection, catalogue: self.location.clone() }))
    }

    async fn ingest_connection(&self) -> Result<Box<dyn IngestConnection>, sqlx::Error> {
        Ok(Box::new(super::ingest::PgIngest(self.pool.acquire().await?)))
    }

    async fn read_table(&self, sql: String, sender: tokio::sync::mpsc::Sender<Vec<Vec<Value>>>) -> anyhow::Result<()> {
        super::copy::read_table(&self.pool, &self.location, sql, sender).await
    }

    async fn begin_table_copy(&self) -> anyhow::Result<Box<dyn TableCopy>> {
        let transaction = self
            .pool
            .begin()
            .await
            .map_err(|source| CatalogueError::Sql { catalogue: self.location.clone(), source })?;
        Ok(Box::new(super::copy::PgTableCopy { transaction, types: Vec::new() }))
    }

    async fn after_copy(&self) -> Result<(), sqlx::Error> {
        super::copy::continue_identities(&self.pool).await
    }

    async fn claim_weather_days(
        &self,
        provider: &str,
        pairs: &[(String, i64)],
        holder: &str,
        ttl: Duration,
        since_s: f64,
    ) -> Result<Claim, sqlx::Error> {
        super::weather_claims::claim(self, provider, pairs, holder, ttl, since_s).await
    }

    fn keep_weather_claims(&self, holder: &str, ttl: Duration) -> Option<tokio::task::JoinHandle<()>> {
        Some(super::weather_claims::keep(self.pool.clone(), holder.to_string(), ttl))
    }
}
