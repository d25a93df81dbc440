//! The weather cache: hourly values fetched from remote providers, keyed by provider,
//! location and UTC hour, with the (location, day) pairs already fetched, so that re-runs and
//! backfills request nothing twice; and the ledger of calls made, which the rate limits count.
//!
//! On PostgreSQL the cache is shared by every worker of the fleet. A worker claims the
//! (location, day) pairs it is about to fetch (`weather_claims`); another worker needing the
//! same days waits for that response instead of asking again, so two workers needing the same
//! hours make one request between them. A claim expires unless its holder keeps it alive
//! ([`ClaimKeeper`] renews it every quarter of its time to live), so a worker killed
//! mid-fetch leaves nothing stuck. The rate limits count every worker's calls
//! (`weather_calls`, timed by the server's clock), so they hold fleet-wide. On SQLite one run works at a time (the run lock), so every claim is granted;
//! the ledger still holds the limits across the runs of a day.
//!
//! Both databases are reached through the catalogue's pool, with the SQL written once where
//! the dialects agree (placeholders aside, see [`super::Dialect`]).

use std::time::Duration;

use sqlx::Row;

use super::{Backend, Catalogue, Dialect, now_text};
use crate::contract::StoreError;
use crate::weather::HourlyWeather;
use crate::weather::conditions::CodeTable;
use crate::weather::open_meteo::CallLimits;
use crate::weather::store::{CACHE_VARIABLES, CachedHour, Claim, FetchedDay, WeatherStore};

#[derive(Debug, thiserror::Error)]
#[error("weather cache in {catalogue}: {message}")]
pub struct WeatherCacheError {
    /// Where the cache is: a SQLite file or a PostgreSQL catalogue (its URL without password).
    catalogue: super::Location,
    message: String,
    /// Whether the connection to the catalogue was lost (worth retrying), not a refused query.
    pub connection_lost: bool,
}

/// The catalogue's weather cache. Share it with `Arc`.
pub struct WeatherCache {
    catalogue: Catalogue,
    /// Who this process is in `weather_claims`: host, pid and start time.
    holder: String,
}

impl Catalogue {
    pub fn weather_cache(&self) -> WeatherCache {
        let started = chrono::Utc::now().timestamp_micros();
        let holder = format!("{}/{}/{started}", super::postgres::host_name(), std::process::id());
        WeatherCache { catalogue: self.clone(), holder }
    }
}

/// Renews this process's claims until dropped (the fetch ended, or its task was cancelled).
struct ClaimKeeper {
    task: Option<tokio::task::JoinHandle<()>>,
}

impl Drop for ClaimKeeper {
    fn drop(&mut self) {
        if let Some(task) = self.task.take() {
            task.abort();
        }
    }
}

/// `weather_hours`' columns after the key: the position, [`hour_values`]' seven, then the
/// present weather and snow (migrations/0012).
const HOUR_COLUMNS: [&str; 12] = [
    "latitude",
    "longitude",
    "precipitation_mm_h",
    "visibility_km",
    "uv_index",
    "temperature_c",
    "humidity_pct",
    "cloud_cover_pct",
    "wind_speed_m_s",
    "weather_code",
    "snowfall_cm_h",
    "snow_depth_cm",
];

/// Rows per insert statement (at most 15 parameters each).
const ROWS_PER_INSERT: usize = 32;

impl WeatherCache {
    /// Runs `attempt` again while it fails because the connection was lost, or has no answer
    /// within the statement limit, until the limits' reconnection time has passed.
    async fn outlasting<T, F, Fut>(&self, what: &str, mut attempt: F) -> Result<T, WeatherCacheError>
    where
        F: FnMut() -> Fut,
        Fut: std::future::Future<Output = Result<T, WeatherCacheError>>,
    {
        let limits = self.limits();
        let mut delay = Duration::from_millis(200);
        loop {
            let deadline = limits.attempt_deadline();
            let result = tokio::time::timeout(deadline, attempt()).await.unwrap_or_else(|_| {
                Err(WeatherCacheError {
                    catalogue: self.catalogue.location.clone(),
                    message: format!("no answer from the catalogue within {} s", deadline.as_secs()),
                    connection_lost: true,
                })
            });
            match result {
                Ok(value) => {
                    limits.connection_works();
                    return Ok(value);
                }
                Err(e) if e.connection_lost && limits.connection_failed() => {
                    tracing::warn!("{what}: {e}; retrying in {delay:?}");
                    tokio::time::sleep(delay).await;
                    delay = (delay * 2).min(Duration::from_secs(5));
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// The catalogue's limits on transactions and reconnections (PostgreSQL's; SQLite has one
    /// local writer, which the defaults do not constrain).
    fn limits(&self) -> super::SessionLimits {
        match &self.catalogue.backend {
            Backend::Postgres(pg) => pg.limits.clone(),
            Backend::Sqlite { .. } => super::SessionLimits::default(),
        }
    }

    fn error(&self, error: sqlx::Error) -> WeatherCacheError {
        WeatherCacheError {
            catalogue: self.catalogue.location.clone(),
            connection_lost: super::postgres::is_connection_loss(&error),
            message: super::sql_text(&error),
        }
    }

    /// What the cache holds of `days` (Unix day numbers) for this provider and location:
    /// the days fetched, in day order, with how many hours each lacks.
    async fn fetched_days_once(
        &self,
        provider: &str,
        location: &str,
        days: &[i64],
    ) -> Result<Vec<FetchedDay>, WeatherCacheError> {
        let (Some(&first), Some(&last)) = (days.iter().min(), days.iter().max()) else { return Ok(Vec::new()) };
        let fetched: Vec<(i64, i64, Option<f64>, i64)> =
            on_either_pool!(self.catalogue, |pool, dialect| sqlx::query_as(dialect.sql(
                "SELECT day, missing_hours, fetched_at_s, variables FROM weather_fetches
                 WHERE provider = ? AND location_key = ? AND day BETWEEN ? AND ? ORDER BY day"
            ))
            .bind(provider)
            .bind(location)
            .bind(first)
            .bind(last)
            .fetch_all(pool)
            .await)
            .map_err(|e| self.error(e))?;
        Ok(fetched
            .into_iter()
            .filter(|(day, _, _, _)| days.contains(day))
            .map(|(day, missing_hours, fetched_at_s, variables)| FetchedDay {
                day,
                missing_hours: missing_hours.clamp(0, 24) as u32,
                fetched_at_s,
                variables: variables.clamp(0, i64::from(u32::MAX)) as u32,
            })
            .collect())
    }

    /// Claims the (location, day) pairs to fetch, for this process. Pairs another live
    /// worker claimed are counted in `held_elsewhere`: wait for its response. Pairs fetched
    /// meanwhile (complete, or at all since `since_s`, this run's start) are in neither.
    /// A claim lasts `ttl` unless renewed.
    async fn claim_once(
        &self,
        provider: &str,
        pairs: &[(String, i64)],
        ttl: Duration,
        since_s: f64,
    ) -> Result<Claim, WeatherCacheError> {
        let Backend::Postgres(pg) = &self.catalogue.backend else {
            // One run at a time (the run lock), whose fetches are one at a time.
            return Ok(Claim { mine: pairs.to_vec(), held_elsewhere: 0 });
        };
        let (locations, days): (Vec<&str>, Vec<i64>) = pairs.iter().map(|(l, d)| (l.as_str(), *d)).unzip();
        let result: Result<Vec<(String, i64, bool)>, sqlx::Error> = async {
            let mut transaction = super::postgres::begin_bounded(&pg.pool, &pg.limits).await?;
            // Claims and stores of a provider are serialised, so that this claim's statement
            // sees every fetch stored before it: a pair whose claim was just released with
            // its results is seen fetched, never claimed again.
            super::postgres::advisory_xact_lock(&mut transaction, &claims_lock(provider)).await?;
            let rows = sqlx::query(
                "WITH wanted AS (
                     SELECT w.location_key, w.day FROM unnest($2::text[], $3::bigint[]) AS w(location_key, day)
                     WHERE NOT EXISTS (SELECT 1 FROM weather_fetches f
                                       WHERE f.provider = $1 AND f.location_key = w.location_key AND f.day = w.day
                                         AND ((f.missing_hours = 0 AND f.variables >= $7) OR f.fetched_at_s >= $6))
                 ), taken AS (
                     INSERT INTO weather_claims AS c (provider, location_key, day, holder, expires_at)
                     SELECT $1, location_key, day, $4, clock_timestamp() + make_interval(secs => $5) FROM wanted
                     ON CONFLICT (provider, location_key, day) DO UPDATE
                         SET holder = excluded.holder, expires_at = excluded.expires_at
                         WHERE c.expires_at < clock_timestamp() OR c.holder = excluded.holder
                     RETURNING location_key, day
                 )
                 SELECT location_key, day, true FROM taken
                 UNION ALL
                 SELECT w.location_key, w.day, false FROM wanted w
                 WHERE NOT EXISTS (SELECT 1 FROM taken t WHERE t.location_key = w.location_key AND t.day = w.day)",
            )
            .bind(provider)
            .bind(&locations)
            .bind(&days)
            .bind(&self.holder)
            .bind(ttl.as_secs_f64())
            .bind(since_s)
            .bind(i64::from(CACHE_VARIABLES))
            .fetch_all(&mut *transaction)
            .await?;
            transaction.commit().await?;
            rows.iter().map(|row| Ok((row.try_get(0)?, row.try_get(1)?, row.try_get(2)?))).collect()
        }
        .await;
        let mut claim = Claim::default();
        for (location, day, mine) in result.map_err(|e| self.error(e))? {
            if mine {
                claim.mine.push((location, day));
            } else {
                claim.held_elsewhere += 1;
            }
        }
        claim.mine.sort();
        Ok(claim)
    }

    /// Keeps this process's claims alive (for `ttl` from each renewal) until the returned
    /// keeper is dropped.
    fn claim_keeper(&self, ttl: Duration) -> ClaimKeeper {
        let Backend::Postgres(pg) = &self.catalogue.backend else { return ClaimKeeper { task: None } };
        let (pool, holder) = (pg.pool.clone(), self.holder.clone());
        let task = tokio::spawn(async move {
            loop {
                tokio::time::sleep(ttl / 4).await;
                let renewed = sqlx::query(
                    "UPDATE weather_claims SET expires_at = clock_timestamp() + make_interval(secs => $2)
                     WHERE holder = $1",
                )
                .bind(&holder)
                .bind(ttl.as_secs_f64())
                .execute(&pool)
                .await;
                if let Err(error) = renewed {
                    // The next renewal may succeed; until the claim expires nobody takes it.
                    tracing::warn!("renewing weather claims failed: {error}");
                }
            }
        });
        ClaimKeeper { task: Some(task) }
    }

    /// Gives back this process's claims of `provider` (its fetch failed): others may take them.
    async fn release_claims_once(&self, provider: &str) -> Result<(), WeatherCacheError> {
        let Backend::Postgres(pg) = &self.catalogue.backend else { return Ok(()) };
        sqlx::query("DELETE FROM weather_claims WHERE provider = $1 AND holder = $2")
            .bind(provider)
            .bind(&self.holder)
            .execute(&pg.pool)
            .await
            .map_err(|e| self.error(e))?;
        Ok(())
    }

    /// Records a call of `weight` if `limits` allow it now, counting every call in the
    /// catalogue. Returns how long to wait first (nothing recorded; ask again then), or
    /// `Err` with the reason when the daily budget is spent.
    async fn reserve_call_once(
        &self,
        provider: &str,
        weight: f64,
        limits: CallLimits,
    ) -> Result<Result<Duration, String>, WeatherCacheError> {
        let wait: Result<f64, String> = on_either_pool!(self.catalogue, |pool, dialect| {
            let result: Result<_, sqlx::Error> = async {
                // One reservation at a time: on SQLite the write lock from the start (a read
                // turned write could fail on another connection's commit); on PostgreSQL
                // the provider's advisory lock, and the server's clock, the same for all hosts.
                let (mut transaction, now) = if dialect == Dialect::Postgres {
                    let mut transaction = pool.begin().await?;
                    sqlx::query(dialect.sql(ADVISORY_XACT_LOCK))
                        .bind(format!("{}ms", self.limits().idle_in_transaction.as_millis()))
                        .bind(format!("{}ms", self.limits().statement.as_millis()))
                        .bind(format!("drivemeta weather calls {provider}"))
                        .execute(&mut *transaction)
                        .await?;
                    let now: f64 = sqlx::query_scalar("SELECT extract(epoch FROM clock_timestamp())::float8")
                        .fetch_one(&mut *transaction)
                        .await?;
                    (transaction, now)
                } else {
                    let transaction = pool.begin_with("BEGIN IMMEDIATE").await?;
                    (transaction, chrono::Utc::now().timestamp_micros() as f64 / 1e6)
                };
                sqlx::query(dialect.sql("DELETE FROM weather_calls WHERE provider = ? AND at_s < ?"))
                    .bind(provider)
                    .bind(now - CallLimits::DAY_S)
                    .execute(&mut *transaction)
                    .await?;
                let calls: Vec<(f64, f64)> = sqlx::query_as(
                    dialect.sql("SELECT at_s, weight FROM weather_calls WHERE provider = ? ORDER BY at_s"),
                )
                .bind(provider)
                .fetch_all(&mut *transaction)
                .await?;
                let wait = limits.wait_before(&calls, weight, now);
                if wait == Ok(0.0) {
                    sqlx::query(dialect.sql("INSERT INTO weather_calls (provider, at_s, weight) VALUES (?, ?, ?)"))
                        .bind(provider)
                        .bind(now)
                        .bind(weight)
                        .execute(&mut *transaction)
                        .await?;
                }
                transaction.commit().await?;
                Ok(wait)
            }
            .await;
            result.map_err(|e| self.error(e))?
        });
        Ok(wait.map(Duration::from_secs_f64))
    }

    /// Stores fetched hours and marks `days` fetched with the hours each lacks, in one
    /// transaction (a response is kept whole or not at all); this process's claims of those
    /// days go with it. A value the cache has is not replaced by a null (a later response
    /// that lacks an hour does not erase it).
    async fn store_once(
        &self,
        provider: &str,
        location: &str,
        (latitude, longitude): (f64, f64),
        days: &[(i64, u32)],
        hours: &[HourlyWeather],
    ) -> Result<(), WeatherCacheError> {
        let updates: Vec<String> =
            HOUR_COLUMNS[2..].iter().map(|c| format!("{c} = coalesce(excluded.{c}, weather_hours.{c})")).collect();
        let insert_hours = |rows: usize| {
            format!(
                "INSERT INTO weather_hours (provider, location_key, hour, {columns}) VALUES {values}
                 ON CONFLICT (provider, location_key, hour) DO UPDATE SET {updates}",
                columns = HOUR_COLUMNS.join(", "),
                values = super::ingest::placeholders(rows, 3 + HOUR_COLUMNS.len()),
                updates = updates.join(", "),
            )
        };
        let insert_fetches = |rows: usize| {
            format!(
                "INSERT INTO weather_fetches (provider, location_key, day, fetched_at, missing_hours, fetched_at_s,
                     variables)
                 VALUES {}
                 ON CONFLICT (provider, location_key, day) DO UPDATE SET fetched_at = excluded.fetched_at,
                     missing_hours = excluded.missing_hours, fetched_at_s = excluded.fetched_at_s,
                     variables = excluded.variables",
                super::ingest::placeholders(rows, 7)
            )
        };
        let fetched_at = now_text();
        let fetched_at_s = chrono::Utc::now().timestamp_micros() as f64 / 1e6;
        on_either_pool!(self.catalogue, |pool, dialect| {
            let result: Result<(), sqlx::Error> = async {
                let mut transaction = if dialect == Dialect::Postgres {
                    let mut transaction = pool.begin().await?;
                    // Serialised with the claims: see `claim`.
                    sqlx::query(dialect.sql(ADVISORY_XACT_LOCK))
                        .bind(format!("{}ms", self.limits().idle_in_transaction.as_millis()))
                        .bind(format!("{}ms", self.limits().statement.as_millis()))
                        .bind(claims_lock(provider))
                        .execute(&mut *transaction)
                        .await?;
                    transaction
                } else {
                    pool.begin_with("BEGIN IMMEDIATE").await?
                };
                for chunk in hours.chunks(ROWS_PER_INSERT) {
                    let sql = insert_hours(chunk.len());
                    let mut insert = sqlx::query(dialect.sql(&sql));
                    for hour in chunk {
                        insert = insert.bind(provider).bind(location).bind(hour.hour).bind(latitude).bind(longitude);
                        for value in hour_values(hour) {
                            insert = insert.bind(value);
                        }
                        let code = hour.weather_code.map(|(code, _)| i64::from(code));
                        insert = insert.bind(code).bind(hour.snowfall_cm_h).bind(hour.snow_depth_cm);
                    }
                    insert.execute(&mut *transaction).await?;
                }
                for chunk in days.chunks(ROWS_PER_INSERT) {
                    let sql = insert_fetches(chunk.len());
                    let mut insert = sqlx::query(dialect.sql(&sql));
                    for (day, missing) in chunk {
                        insert = insert
                            .bind(provider)
                            .bind(location)
                            .bind(*day)
                            .bind(&fetched_at)
                            .bind(i64::from(*missing))
                            .bind(fetched_at_s)
                            .bind(i64::from(CACHE_VARIABLES));
                    }
                    insert.execute(&mut *transaction).await?;
                }
                if dialect == Dialect::Postgres && !days.is_empty() {
                    let sql = format!(
                        "DELETE FROM weather_claims WHERE provider = ? AND location_key = ? AND holder = ? AND day IN ({})",
                        vec!["?"; days.len()].join(", ")
                    );
                    let mut delete = sqlx::query(dialect.sql(&sql)).bind(provider).bind(location).bind(&self.holder);
                    for (day, _) in days {
                        delete = delete.bind(*day);
                    }
                    delete.execute(&mut *transaction).await?;
                }
                transaction.commit().await
            }
            .await;
            result.map_err(|e| self.error(e))
        })
    }

    /// The cached hours of a location in `[from_hour, to_hour]`, in time order.
    async fn hours_once(
        &self,
        provider: &str,
        location: &str,
        from_hour: i64,
        to_hour: i64,
    ) -> Result<Vec<CachedHour>, WeatherCacheError> {
        let sql = format!(
            "SELECT hour, {} FROM weather_hours
             WHERE provider = ? AND location_key = ? AND hour BETWEEN ? AND ? ORDER BY hour",
            HOUR_COLUMNS.join(", ")
        );
        on_either_pool!(self.catalogue, |pool, dialect| {
            let rows = sqlx::query(dialect.sql(&sql))
                .bind(provider)
                .bind(location)
                .bind(from_hour)
                .bind(to_hour)
                .fetch_all(pool)
                .await
                .map_err(|e| self.error(e))?;
            rows.iter()
                .map(|row| -> Result<CachedHour, sqlx::Error> {
                    Ok(CachedHour {
                        latitude: row.try_get(1)?,
                        longitude: row.try_get(2)?,
                        weather: HourlyWeather {
                            hour: row.try_get(0)?,
                            precipitation_mm_h: row.try_get(3)?,
                            visibility_km: row.try_get(4)?,
                            uv_index: row.try_get(5)?,
                            temperature_c: row.try_get(6)?,
                            humidity_pct: row.try_get(7)?,
                            cloud_cover_pct: row.try_get(8)?,
                            wind_speed_m_s: row.try_get(9)?,
                            // The cache holds Open-Meteo's codes: WMO 4677.
                            weather_code: row
                                .try_get::<Option<i64>, _>(10)?
                                .and_then(|code| u8::try_from(code).ok())
                                .filter(|code| *code <= 99)
                                .map(|code| (code, CodeTable::Wmo4677)),
                            precip_type: None,
                            snowfall_cm_h: row.try_get(11)?,
                            snow_depth_cm: row.try_get(12)?,
                        },
                    })
                })
                .collect::<Result<_, _>>()
                .map_err(|e| self.error(e))
        })
    }
}

/// An hour's values after its position, in [`HOUR_COLUMNS`]' order.
fn hour_values(hour: &HourlyWeather) -> [Option<f64>; 7] {
    [
        hour.precipitation_mm_h,
        hour.visibility_km,
        hour.uv_index,
        hour.temperature_c,
        hour.humidity_pct,
        hour.cloud_cover_pct,
        hour.wind_speed_m_s,
    ]
}

/// PostgreSQL: [`super::postgres::advisory_xact_lock`] as a plain statement, for code
/// written once for both databases (which runs it on PostgreSQL only).
/// The provider's advisory lock for the rest of the transaction, which the server ends if it
/// is left idle longer than the first parameter, with statements bounded by the second (see
/// [`super::SessionLimits`]): a worker stopped inside it cannot hold up the fleet's fetches.
const ADVISORY_XACT_LOCK: &str = "SELECT set_config('idle_in_transaction_session_timeout', ?, true),
                                         set_config('statement_timeout', ?, true), pg_advisory_xact_lock(hashtext(?))";

/// The lock that serialises the claims and stores of `provider`.
fn claims_lock(provider: &str) -> String {
    format!("drivemeta weather claims {provider}")
}

/// The cache's operations, each riding out a lost connection to the catalogue (a restart or
/// an outage of PostgreSQL) for as long as the stages' writes do (`run.reconnect_s`): an
/// Open-Meteo response fetched during an outage is stored once the server is back, not
/// thrown away, and a worker cut off gives up instead of hanging. Each is the `_once`
/// operation of the same name, whose documentation says what it does, its error told as
/// the contract's [`StoreError`]: Open-Meteo's provider reads and fills the cache through
/// this trait (the stage holds no catalogue).
#[async_trait::async_trait]
impl WeatherStore for WeatherCache {
    async fn fetched_days(&self, provider: &str, location: &str, days: &[i64]) -> Result<Vec<FetchedDay>, StoreError> {
        Ok(self.outlasting("reading the weather cache", || self.fetched_days_once(provider, location, days)).await?)
    }

    async fn claim(
        &self,
        provider: &str,
        pairs: &[(String, i64)],
        ttl: Duration,
        since_s: f64,
    ) -> Result<Claim, StoreError> {
        Ok(self.outlasting("claiming weather days", || self.claim_once(provider, pairs, ttl, since_s)).await?)
    }

    async fn release_claims(&self, provider: &str) -> Result<(), StoreError> {
        Ok(self.outlasting("releasing weather claims", || self.release_claims_once(provider)).await?)
    }

    async fn reserve_call(
        &self,
        provider: &str,
        weight: f64,
        limits: CallLimits,
    ) -> Result<Result<Duration, String>, StoreError> {
        Ok(self.outlasting("reserving a weather call", || self.reserve_call_once(provider, weight, limits)).await?)
    }

    async fn store(
        &self,
        provider: &str,
        location: &str,
        position: (f64, f64),
        days: &[(i64, u32)],
        hours: &[HourlyWeather],
    ) -> Result<(), StoreError> {
        Ok(self
            .outlasting("storing weather hours", || self.store_once(provider, location, position, days, hours))
            .await?)
    }

    async fn hours(
        &self,
        provider: &str,
        location: &str,
        from_hour: i64,
        to_hour: i64,
    ) -> Result<Vec<CachedHour>, StoreError> {
        Ok(self.outlasting("reading weather hours", || self.hours_once(provider, location, from_hour, to_hour)).await?)
    }

    fn keep_claims(&self, ttl: Duration) -> Box<dyn Send> {
        Box::new(self.claim_keeper(ttl))
    }
}

impl From<WeatherCacheError> for StoreError {
    fn from(error: WeatherCacheError) -> StoreError {
        StoreError { connection_lost: error.connection_lost, message: error.to_string() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn which_fetched_days_are_requested_again() {
        let day = 20_000; // 2024-10-04; it ends at 20_001 x 86,400 s
        let end = (day + 1) as f64 * 86_400.0;
        let week = 7.0 * 86_400.0;
        let fetched = |missing_hours, at: f64| FetchedDay {
            day,
            missing_hours,
            fetched_at_s: Some(at),
            variables: CACHE_VARIABLES,
        };
        // Complete: never again.
        assert!(fetched(0, end + 3600.0).settled(f64::INFINITY, week));
        // Gaps fetched two days after the day: provisional, asked again by a later run,
        // but not by the run that fetched them.
        let young = fetched(5, end + 2.0 * 86_400.0);
        assert!(!young.gaps_final(week));
        assert!(!young.settled(end + 3.0 * 86_400.0, week));
        assert!(young.settled(end + 2.0 * 86_400.0 - 60.0, week));
        // Gaps fetched eight days after: final.
        let old = fetched(5, end + 8.0 * 86_400.0);
        assert!(old.gaps_final(week) && old.settled(f64::INFINITY, week));
        // Unknown fetch time (a row from before fetch times were kept): asked again.
        let unknown = FetchedDay { day, missing_hours: 3, fetched_at_s: None, variables: CACHE_VARIABLES };
        assert!(!unknown.settled(f64::INFINITY, week));
        // Fetched complete, but before drivemeta asked for the present weather and snow: asked
        // again, once (a day fetched in this run is settled).
        let before = FetchedDay { variables: 1, ..fetched(0, end + 3600.0) };
        assert!(before.outdated() && !before.settled(f64::INFINITY, week));
        assert!(before.settled(end, week));
        assert!(!FetchedDay { variables: 1, ..old }.settled(f64::INFINITY, week));
    }
}
