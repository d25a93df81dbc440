//! The weather cache: hourly values fetched from remote providers, keyed by provider,
//! location and UTC hour, with the (location, day) pairs already fetched, so that re-runs and
//! backfills request nothing twice; and the ledger of calls made, which the rate limits count.
//!
//! On PostgreSQL the cache is shared by every worker of the fleet. A worker claims the
//! (location, day) pairs it is about to fetch (`weather_claims`); another worker needing the
//! same days waits for that response instead of asking again, so two workers needing the same
//! hours make one request between them. A claim expires unless its holder keeps it alive
//! ([`ClaimKeeper`] renews it every quarter of its time to live), so a worker killed mid-fetch leaves nothing stuck. The rate limits count
//! every worker's calls (`weather_calls`, timed by the server's clock), so they hold
//! fleet-wide. On SQLite one run works at a time (the run lock), so every claim is granted;
//! the ledger still holds the limits across the runs of a day.
//!
//! SQLite is reached through a blocking connection on the blocking thread pool; PostgreSQL
//! through the catalogue's pool.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rusqlite::{Connection, TransactionBehavior, params};
use sqlx::postgres::PgPool;
use sqlx::{Postgres, Row};

use super::stage_io::open_connection;
use super::{Backend, Catalogue, now_text};
use crate::weather::HourlyWeather;
use crate::weather::open_meteo::CallLimits;

#[derive(Debug, thiserror::Error)]
#[error("weather cache in {path}: {message}")]
pub struct WeatherCacheError {
    path: PathBuf,
    message: String,
}

/// The catalogue's weather cache. Share it with `Arc`.
pub struct WeatherCache {
    store: Store,
    path: PathBuf,
    /// Who this process is in `weather_claims`: host, pid and start time.
    holder: String,
}

enum Store {
    Sqlite(Arc<Mutex<Connection>>),
    Postgres(PgPool),
}

/// A cached hour with the position it was fetched for.
#[derive(Debug, Clone, PartialEq)]
pub struct CachedHour {
    pub latitude: f64,
    pub longitude: f64,
    pub weather: HourlyWeather,
}

/// What a claim got: the pairs this worker is to fetch, and how many another one is fetching.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Claim {
    pub mine: Vec<(String, i64)>,
    pub held_elsewhere: usize,
}

impl Catalogue {
    pub fn weather_cache(&self) -> Result<WeatherCache, WeatherCacheError> {
        let path = self.path().to_path_buf();
        let store = match &self.backend {
            Backend::Sqlite(_) => {
                let connection = open_connection(&path)
                    .map_err(|e| WeatherCacheError { path: path.clone(), message: e.to_string() })?;
                Store::Sqlite(Arc::new(Mutex::new(connection)))
            }
            Backend::Postgres(pg) => Store::Postgres(pg.pool.clone()),
        };
        let started = chrono::Utc::now().timestamp_micros();
        let holder = format!("{}/{}/{started}", super::postgres::host_name(), std::process::id());
        Ok(WeatherCache { store, path, holder })
    }
}

/// Renews this process's claims until dropped (the fetch ended, or its task was cancelled).
pub struct ClaimKeeper {
    task: Option<tokio::task::JoinHandle<()>>,
}

impl Drop for ClaimKeeper {
    fn drop(&mut self) {
        if let Some(task) = self.task.take() {
            task.abort();
        }
    }
}

impl WeatherCache {
    fn error(&self, error: impl std::fmt::Display) -> WeatherCacheError {
        WeatherCacheError { path: self.path.clone(), message: error.to_string() }
    }

    /// Runs `work` on the SQLite connection, off the async threads.
    async fn on_sqlite<T: Send + 'static>(
        &self,
        connection: &Arc<Mutex<Connection>>,
        work: impl FnOnce(&mut Connection) -> rusqlite::Result<T> + Send + 'static,
    ) -> Result<T, WeatherCacheError> {
        let connection = Arc::clone(connection);
        tokio::task::spawn_blocking(move || work(&mut connection.lock().expect("not poisoned")))
            .await
            .map_err(|e| self.error(e))?
            .map_err(|e| self.error(e))
    }

    /// Which of `days` (Unix day numbers) were fetched for this provider and location.
    pub async fn fetched_days(
        &self,
        provider: &str,
        location: &str,
        days: &[i64],
    ) -> Result<Vec<i64>, WeatherCacheError> {
        match &self.store {
            Store::Sqlite(connection) => {
                let (provider, location, days) = (provider.to_string(), location.to_string(), days.to_vec());
                self.on_sqlite(connection, move |connection| {
                    let mut statement = connection.prepare_cached(
                        "SELECT 1 FROM weather_fetches WHERE provider = ? AND location_key = ? AND day = ?",
                    )?;
                    let mut fetched = Vec::new();
                    for day in days {
                        if statement.exists(params![provider, location, day])? {
                            fetched.push(day);
                        }
                    }
                    Ok(fetched)
                })
                .await
            }
            Store::Postgres(pool) => sqlx::query_scalar(
                "SELECT day FROM weather_fetches WHERE provider = $1 AND location_key = $2 AND day = ANY($3) ORDER BY day",
            )
            .bind(provider)
            .bind(location)
            .bind(days)
            .fetch_all(pool)
            .await
            .map_err(|e| self.error(e)),
        }
    }

    /// Claims the (location, day) pairs not fetched yet, for this process to fetch. Pairs
    /// another live worker claimed are counted in `held_elsewhere`: wait for its response.
    /// Pairs fetched meanwhile are in neither.
    /// A claim lasts `ttl` unless renewed.
    pub async fn claim(
        &self,
        provider: &str,
        pairs: &[(String, i64)],
        ttl: Duration,
    ) -> Result<Claim, WeatherCacheError> {
        let Store::Postgres(pool) = &self.store else {
            // One run at a time (the run lock), whose fetches are one at a time.
            return Ok(Claim { mine: pairs.to_vec(), held_elsewhere: 0 });
        };
        let (locations, days): (Vec<&str>, Vec<i64>) = pairs.iter().map(|(l, d)| (l.as_str(), *d)).unzip();
        let result: Result<Vec<(String, i64, bool)>, sqlx::Error> = async {
            let mut transaction = pool.begin().await?;
            // Claims and stores of a provider are serialised, so that this claim's statement
            // sees every fetch stored before it: a pair whose claim was just released with
            // its results is seen fetched, never claimed again.
            lock_claims(&mut transaction, provider).await?;
            let rows = sqlx::query(
                "WITH wanted AS (
                     SELECT w.location_key, w.day FROM unnest($2::text[], $3::bigint[]) AS w(location_key, day)
                     WHERE NOT EXISTS (SELECT 1 FROM weather_fetches f
                                       WHERE f.provider = $1 AND f.location_key = w.location_key AND f.day = w.day)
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
    pub fn keep_claims(&self, ttl: Duration) -> ClaimKeeper {
        let Store::Postgres(pool) = &self.store else { return ClaimKeeper { task: None } };
        let (pool, holder) = (pool.clone(), self.holder.clone());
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
    pub async fn release_claims(&self, provider: &str) -> Result<(), WeatherCacheError> {
        let Store::Postgres(pool) = &self.store else { return Ok(()) };
        sqlx::query("DELETE FROM weather_claims WHERE provider = $1 AND holder = $2")
            .bind(provider)
            .bind(&self.holder)
            .execute(pool)
            .await
            .map_err(|e| self.error(e))?;
        Ok(())
    }

    /// Records a call of `weight` if `limits` allow it now, counting every call in the
    /// catalogue. Returns how long to wait first (nothing recorded; ask again then), or
    /// `Err` with the reason when the daily budget is spent.
    pub async fn reserve_call(
        &self,
        provider: &str,
        weight: f64,
        limits: CallLimits,
    ) -> Result<Result<Duration, String>, WeatherCacheError> {
        let wait = match &self.store {
            Store::Sqlite(connection) => {
                let provider = provider.to_string();
                self.on_sqlite(connection, move |connection| {
                    let transaction = connection.transaction_with_behavior(TransactionBehavior::Immediate)?;
                    let now = chrono::Utc::now().timestamp_micros() as f64 / 1e6;
                    transaction.execute(
                        "DELETE FROM weather_calls WHERE provider = ? AND at_s < ?",
                        params![provider, now - CallLimits::DAY_S],
                    )?;
                    let calls: Vec<(f64, f64)> = transaction
                        .prepare("SELECT at_s, weight FROM weather_calls WHERE provider = ? ORDER BY at_s")?
                        .query_map(params![provider], |row| Ok((row.get(0)?, row.get(1)?)))?
                        .collect::<Result<_, _>>()?;
                    let wait = limits.wait_before(&calls, weight, now);
                    if wait == Ok(0.0) {
                        transaction.execute(
                            "INSERT INTO weather_calls (provider, at_s, weight) VALUES (?, ?, ?)",
                            params![provider, now, weight],
                        )?;
                    }
                    transaction.commit()?;
                    Ok(wait)
                })
                .await?
            }
            Store::Postgres(pool) => {
                let result: Result<Result<f64, String>, sqlx::Error> = async {
                    let mut transaction = pool.begin().await?;
                    sqlx::query("SELECT pg_advisory_xact_lock(hashtext('drivemeta weather calls ' || $1))")
                        .bind(provider)
                        .execute(&mut *transaction)
                        .await?;
                    let now: f64 = sqlx::query_scalar("SELECT extract(epoch FROM clock_timestamp())::float8")
                        .fetch_one(&mut *transaction)
                        .await?;
                    sqlx::query("DELETE FROM weather_calls WHERE provider = $1 AND at_s < $2")
                        .bind(provider)
                        .bind(now - CallLimits::DAY_S)
                        .execute(&mut *transaction)
                        .await?;
                    let calls: Vec<(f64, f64)> =
                        sqlx::query_as("SELECT at_s, weight FROM weather_calls WHERE provider = $1 ORDER BY at_s")
                            .bind(provider)
                            .fetch_all(&mut *transaction)
                            .await?;
                    let wait = limits.wait_before(&calls, weight, now);
                    if wait == Ok(0.0) {
                        sqlx::query("INSERT INTO weather_calls (provider, at_s, weight) VALUES ($1, $2, $3)")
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
            }
        };
        Ok(wait.map(Duration::from_secs_f64))
    }

    /// Stores fetched hours and marks `days` fetched, in one transaction (a response is kept
    /// whole or not at all); this process's claims of those days go with it.
    pub async fn store(
        &self,
        provider: &str,
        location: &str,
        (latitude, longitude): (f64, f64),
        days: &[i64],
        hours: &[HourlyWeather],
    ) -> Result<(), WeatherCacheError> {
        match &self.store {
            Store::Sqlite(connection) => {
                let (provider, location, days, hours) =
                    (provider.to_string(), location.to_string(), days.to_vec(), hours.to_vec());
                self.on_sqlite(connection, move |connection| {
                    let transaction = connection.transaction_with_behavior(TransactionBehavior::Immediate)?;
                    {
                        let mut insert = transaction.prepare_cached(
                            "INSERT INTO weather_hours (provider, location_key, hour, latitude, longitude, precipitation_mm_h,
                                 visibility_km, uv_index, temperature_c, humidity_pct, cloud_cover_pct, wind_speed_m_s)
                             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
                             ON CONFLICT (provider, location_key, hour) DO UPDATE SET
                                 precipitation_mm_h = excluded.precipitation_mm_h, visibility_km = excluded.visibility_km,
                                 uv_index = excluded.uv_index, temperature_c = excluded.temperature_c,
                                 humidity_pct = excluded.humidity_pct, cloud_cover_pct = excluded.cloud_cover_pct,
                                 wind_speed_m_s = excluded.wind_speed_m_s",
                        )?;
                        for hour in &hours {
                            insert.execute(params![
                                provider,
                                location,
                                hour.hour,
                                latitude,
                                longitude,
                                hour.precipitation_mm_h,
                                hour.visibility_km,
                                hour.uv_index,
                                hour.temperature_c,
                                hour.humidity_pct,
                                hour.cloud_cover_pct,
                                hour.wind_speed_m_s
                            ])?;
                        }
                        let mut fetched = transaction.prepare_cached(
                            "INSERT INTO weather_fetches (provider, location_key, day, fetched_at) VALUES (?, ?, ?, ?)
                             ON CONFLICT DO NOTHING",
                        )?;
                        let now = now_text();
                        for day in &days {
                            fetched.execute(params![provider, location, day, now])?;
                        }
                    }
                    transaction.commit()
                })
                .await
            }
            Store::Postgres(pool) => {
                let result: Result<(), sqlx::Error> = async {
                    let mut transaction = pool.begin().await?;
                    lock_claims(&mut transaction, provider).await?;
                    let column = |f: fn(&HourlyWeather) -> Option<f64>| hours.iter().map(f).collect::<Vec<_>>();
                    sqlx::query(
                        "INSERT INTO weather_hours (provider, location_key, hour, latitude, longitude, precipitation_mm_h,
                             visibility_km, uv_index, temperature_c, humidity_pct, cloud_cover_pct, wind_speed_m_s)
                         SELECT $1, $2, h.hour, $3, $4, h.p, h.v, h.u, h.t, h.rh, h.c, h.w
                         FROM unnest($5::bigint[], $6::float8[], $7::float8[], $8::float8[], $9::float8[],
                                     $10::float8[], $11::float8[], $12::float8[]) AS h(hour, p, v, u, t, rh, c, w)
                         ON CONFLICT (provider, location_key, hour) DO UPDATE SET
                             precipitation_mm_h = excluded.precipitation_mm_h, visibility_km = excluded.visibility_km,
                             uv_index = excluded.uv_index, temperature_c = excluded.temperature_c,
                             humidity_pct = excluded.humidity_pct, cloud_cover_pct = excluded.cloud_cover_pct,
                             wind_speed_m_s = excluded.wind_speed_m_s",
                    )
                    .bind(provider)
                    .bind(location)
                    .bind(latitude)
                    .bind(longitude)
                    .bind(hours.iter().map(|h| h.hour).collect::<Vec<i64>>())
                    .bind(column(|h| h.precipitation_mm_h))
                    .bind(column(|h| h.visibility_km))
                    .bind(column(|h| h.uv_index))
                    .bind(column(|h| h.temperature_c))
                    .bind(column(|h| h.humidity_pct))
                    .bind(column(|h| h.cloud_cover_pct))
                    .bind(column(|h| h.wind_speed_m_s))
                    .execute(&mut *transaction)
                    .await?;
                    sqlx::query(
                        "INSERT INTO weather_fetches (provider, location_key, day, fetched_at)
                         SELECT $1, $2, d, $4 FROM unnest($3::bigint[]) AS d ON CONFLICT DO NOTHING",
                    )
                    .bind(provider)
                    .bind(location)
                    .bind(days)
                    .bind(now_text())
                    .execute(&mut *transaction)
                    .await?;
                    sqlx::query(
                        "DELETE FROM weather_claims
                         WHERE provider = $1 AND location_key = $2 AND day = ANY($3) AND holder = $4",
                    )
                    .bind(provider)
                    .bind(location)
                    .bind(days)
                    .bind(&self.holder)
                    .execute(&mut *transaction)
                    .await?;
                    transaction.commit().await
                }
                .await;
                result.map_err(|e| self.error(e))
            }
        }
    }

    /// The cached hours of a location in `[from_hour, to_hour]`, in time order.
    pub async fn hours(
        &self,
        provider: &str,
        location: &str,
        from_hour: i64,
        to_hour: i64,
    ) -> Result<Vec<CachedHour>, WeatherCacheError> {
        const SELECT: &str =
            "SELECT hour, latitude, longitude, precipitation_mm_h, visibility_km, uv_index, temperature_c,
                                     humidity_pct, cloud_cover_pct, wind_speed_m_s
                              FROM weather_hours";
        match &self.store {
            Store::Sqlite(connection) => {
                let (provider, location) = (provider.to_string(), location.to_string());
                self.on_sqlite(connection, move |connection| {
                    let mut statement = connection.prepare_cached(&format!(
                        "{SELECT} WHERE provider = ? AND location_key = ? AND hour BETWEEN ? AND ? ORDER BY hour"
                    ))?;
                    let rows = statement.query_map(params![provider, location, from_hour, to_hour], |row| {
                        Ok(CachedHour {
                            latitude: row.get(1)?,
                            longitude: row.get(2)?,
                            weather: HourlyWeather {
                                hour: row.get(0)?,
                                precipitation_mm_h: row.get(3)?,
                                visibility_km: row.get(4)?,
                                uv_index: row.get(5)?,
                                temperature_c: row.get(6)?,
                                humidity_pct: row.get(7)?,
                                cloud_cover_pct: row.get(8)?,
                                wind_speed_m_s: row.get(9)?,
                            },
                        })
                    })?;
                    rows.collect()
                })
                .await
            }
            Store::Postgres(pool) => {
                let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
                    "{SELECT} WHERE provider = $1 AND location_key = $2 AND hour BETWEEN $3 AND $4 ORDER BY hour"
                )))
                .bind(provider)
                .bind(location)
                .bind(from_hour)
                .bind(to_hour)
                .fetch_all(pool)
                .await
                .map_err(|e| self.error(e))?;
                let hour = |row: &sqlx::postgres::PgRow| -> Result<CachedHour, sqlx::Error> {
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
                        },
                    })
                };
                rows.iter().map(hour).collect::<Result<_, _>>().map_err(|e| self.error(e))
            }
        }
    }
}

/// Serialises claims and stores of `provider` on PostgreSQL, for the rest of the transaction.
async fn lock_claims(transaction: &mut sqlx::Transaction<'_, Postgres>, provider: &str) -> Result<(), sqlx::Error> {
    sqlx::query("SELECT pg_advisory_xact_lock(hashtext('drivemeta weather claims ' || $1))")
        .bind(provider)
        .execute(&mut **transaction)
        .await?;
    Ok(())
}
