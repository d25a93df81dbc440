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
//! the dialects agree (placeholders aside, see [`super::sql`]).

use std::time::Duration;

use super::sql::{Param, Row, params};
use super::{Catalogue, now_text};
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
        let holder = format!("{}/{}/{started}", super::runs::host_name(), std::process::id());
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
                    catalogue: self.catalogue.location().clone(),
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
        self.catalogue.backend.session_limits()
    }

    fn error(&self, error: sqlx::Error) -> WeatherCacheError {
        WeatherCacheError {
            catalogue: self.catalogue.location().clone(),
            connection_lost: super::session::is_connection_loss(&error),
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
        let rows = self
            .catalogue
            .sql()
            .fetch_all(
                "SELECT day, missing_hours, fetched_at_s, variables FROM weather_fetches
                 WHERE provider = ? AND location_key = ? AND day BETWEEN ? AND ? ORDER BY day",
                &params![provider, location, first, last],
            )
            .await
            .map_err(|e| self.error(e))?;
        let fetched = rows
            .iter()
            .map(|row| Ok((row.integer(0)?, row.integer(1)?, row.optional_real(2)?, row.integer(3)?)))
            .collect::<Result<Vec<_>, sqlx::Error>>()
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
        self.catalogue
            .backend
            .claim_weather_days(provider, pairs, &self.holder, ttl, since_s)
            .await
            .map_err(|e| self.error(e))
    }

    /// Keeps this process's claims alive (for `ttl` from each renewal) until the returned
    /// keeper is dropped.
    fn claim_keeper(&self, ttl: Duration) -> ClaimKeeper {
        ClaimKeeper { task: self.catalogue.backend.keep_weather_claims(&self.holder, ttl) }
    }

    /// Gives back this process's claims of `provider` (its fetch failed): others may take them.
    async fn release_claims_once(&self, provider: &str) -> Result<(), WeatherCacheError> {
        // Claims are kept where workers share the catalogue (see the module's doc).
        if !self.catalogue.is_shared() {
            return Ok(());
        }
        self.catalogue
            .sql()
            .execute("DELETE FROM weather_claims WHERE provider = ? AND holder = ?", &params![provider, &self.holder])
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
        let result: Result<Result<f64, String>, sqlx::Error> = async {
            // One reservation at a time, by the clock every writer shares (the server's, on
            // PostgreSQL, the same for all hosts).
            let mut transaction = self.catalogue.sql().begin(&format!("drivemeta weather calls {provider}")).await?;
            let now = transaction.clock_s().await?;
            transaction
                .execute(
                    "DELETE FROM weather_calls WHERE provider = ? AND at_s < ?",
                    &params![provider, now - CallLimits::DAY_S],
                )
                .await?;
            let calls = transaction
                .fetch_all(
                    "SELECT at_s, weight FROM weather_calls WHERE provider = ? ORDER BY at_s",
                    &params![provider],
                )
                .await?
                .iter()
                .map(|row| Ok((row.real(0)?, row.real(1)?)))
                .collect::<Result<Vec<(f64, f64)>, sqlx::Error>>()?;
            let wait = limits.wait_before(&calls, weight, now);
            if wait == Ok(0.0) {
                transaction
                    .execute(
                        "INSERT INTO weather_calls (provider, at_s, weight) VALUES (?, ?, ?)",
                        &params![provider, now, weight],
                    )
                    .await?;
            }
            transaction.commit().await?;
            Ok(wait)
        }
        .await;
        let wait = result.map_err(|e| self.error(e))?;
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
        let result: Result<(), sqlx::Error> = async {
            // Serialised with the claims: see `claim`.
            let mut transaction = self.catalogue.sql().begin(&claims_lock(provider)).await?;
            for chunk in hours.chunks(ROWS_PER_INSERT) {
                let mut values: Vec<Param<'_>> = Vec::with_capacity(chunk.len() * (3 + HOUR_COLUMNS.len()));
                for hour in chunk {
                    values.extend(params![provider, location, hour.hour, latitude, longitude]);
                    values.extend(hour_values(hour).map(Param::from));
                    let code = hour.weather_code.map(|(code, _)| i64::from(code));
                    values.extend(params![code, hour.snowfall_cm_h, hour.snow_depth_cm]);
                }
                transaction.execute(&insert_hours(chunk.len()), &values).await?;
            }
            for chunk in days.chunks(ROWS_PER_INSERT) {
                let mut values: Vec<Param<'_>> = Vec::with_capacity(chunk.len() * 7);
                for (day, missing) in chunk {
                    values.extend(params![
                        provider,
                        location,
                        *day,
                        &fetched_at,
                        *missing,
                        fetched_at_s,
                        CACHE_VARIABLES
                    ]);
                }
                transaction.execute(&insert_fetches(chunk.len()), &values).await?;
            }
            // This process's claims of the stored days go with them (claims are kept where
            // workers share the catalogue).
            if self.catalogue.is_shared() && !days.is_empty() {
                let sql = format!(
                    "DELETE FROM weather_claims WHERE provider = ? AND location_key = ? AND holder = ? AND day IN ({})",
                    vec!["?"; days.len()].join(", ")
                );
                let mut values: Vec<Param<'_>> = params![provider, location, &self.holder].to_vec();
                values.extend(days.iter().map(|(day, _)| Param::from(*day)));
                transaction.execute(&sql, &values).await?;
            }
            transaction.commit().await
        }
        .await;
        result.map_err(|e| self.error(e))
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
        let rows = self
            .catalogue
            .sql()
            .fetch_all(&sql, &params![provider, location, from_hour, to_hour])
            .await
            .map_err(|e| self.error(e))?;
        rows.iter().map(cached_hour).collect::<Result<_, _>>().map_err(|e| self.error(e))
    }
}

/// A row of [`WeatherCache::hours_once`]: the hour, then [`HOUR_COLUMNS`].
fn cached_hour(row: &Row) -> Result<CachedHour, sqlx::Error> {
    Ok(CachedHour {
        latitude: row.real(1)?,
        longitude: row.real(2)?,
        weather: HourlyWeather {
            hour: row.integer(0)?,
            precipitation_mm_h: row.optional_real(3)?,
            visibility_km: row.optional_real(4)?,
            uv_index: row.optional_real(5)?,
            temperature_c: row.optional_real(6)?,
            humidity_pct: row.optional_real(7)?,
            cloud_cover_pct: row.optional_real(8)?,
            wind_speed_m_s: row.optional_real(9)?,
            // The cache holds Open-Meteo's codes: WMO 4677.
            weather_code: row
                .optional_integer(10)?
                .and_then(|code| u8::try_from(code).ok())
                .filter(|code| *code <= 99)
                .map(|code| (code, CodeTable::Wmo4677)),
            precip_type: None,
            snowfall_cm_h: row.optional_real(11)?,
            snow_depth_cm: row.optional_real(12)?,
        },
    })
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

/// The lock that serialises the claims and stores of `provider`.
pub(super) fn claims_lock(provider: &str) -> String {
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
