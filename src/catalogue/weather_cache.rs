//! The weather cache: hourly values fetched from remote providers, keyed by provider,
//! location and UTC hour, with the (location, day) pairs already fetched, so that re-runs and
//! backfills request nothing twice. Used by the weather stage through blocking calls on its own
//! connection.

use std::path::PathBuf;
use std::sync::Mutex;

use rusqlite::{Connection, TransactionBehavior, params};

use super::stage_io::open_connection;
use super::{Catalogue, now_text};
use crate::weather::HourlyWeather;

#[derive(Debug, thiserror::Error)]
#[error("weather cache in {path}: {source}")]
pub struct WeatherCacheError {
    path: PathBuf,
    source: rusqlite::Error,
}

pub struct WeatherCache {
    connection: Mutex<Connection>,
    path: PathBuf,
}

/// A cached hour with the position it was fetched for.
#[derive(Debug, Clone, PartialEq)]
pub struct CachedHour {
    pub latitude: f64,
    pub longitude: f64,
    pub weather: HourlyWeather,
}

impl Catalogue {
    pub fn weather_cache(&self) -> Result<WeatherCache, WeatherCacheError> {
        let path = self.path().to_path_buf();
        if self.is_postgres() {
            return Err(WeatherCacheError {
                path,
                source: rusqlite::Error::InvalidParameterName(
                    "the Open-Meteo cache is kept in SQLite catalogues only so far; on PostgreSQL use the \
                     darksky and isd providers (files), or annotate weather on a SQLite catalogue and copy it"
                        .into(),
                ),
            });
        }
        let connection = open_connection(&path).map_err(|source| WeatherCacheError { path: path.clone(), source })?;
        Ok(WeatherCache { connection: Mutex::new(connection), path })
    }
}

impl WeatherCache {
    fn error(&self, source: rusqlite::Error) -> WeatherCacheError {
        WeatherCacheError { path: self.path.clone(), source }
    }

    /// Which of `days` (Unix day numbers) were fetched for this provider and location.
    pub fn fetched_days(&self, provider: &str, location: &str, days: &[i64]) -> Result<Vec<i64>, WeatherCacheError> {
        let connection = self.connection.lock().expect("not poisoned");
        let mut statement = connection
            .prepare_cached("SELECT 1 FROM weather_fetches WHERE provider = ? AND location_key = ? AND day = ?")
            .map_err(|e| self.error(e))?;
        let mut fetched = Vec::new();
        for &day in days {
            if statement.exists(params![provider, location, day]).map_err(|e| self.error(e))? {
                fetched.push(day);
            }
        }
        Ok(fetched)
    }

    /// Stores fetched hours and marks `days` fetched, in one transaction (a response is kept
    /// whole or not at all).
    pub fn store(
        &self,
        provider: &str,
        location: &str,
        (latitude, longitude): (f64, f64),
        days: &[i64],
        hours: &[HourlyWeather],
    ) -> Result<(), WeatherCacheError> {
        let mut connection = self.connection.lock().expect("not poisoned");
        let result = (|| {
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
                for hour in hours {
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
                for day in days {
                    fetched.execute(params![provider, location, day, now])?;
                }
            }
            transaction.commit()
        })();
        result.map_err(|e| self.error(e))
    }

    /// The cached hours of a location in `[from_hour, to_hour]`, in time order.
    pub fn hours(
        &self,
        provider: &str,
        location: &str,
        from_hour: i64,
        to_hour: i64,
    ) -> Result<Vec<CachedHour>, WeatherCacheError> {
        let connection = self.connection.lock().expect("not poisoned");
        let mut statement = connection
            .prepare_cached(
                "SELECT hour, latitude, longitude, precipitation_mm_h, visibility_km, uv_index, temperature_c,
                        humidity_pct, cloud_cover_pct, wind_speed_m_s
                 FROM weather_hours WHERE provider = ? AND location_key = ? AND hour BETWEEN ? AND ? ORDER BY hour",
            )
            .map_err(|e| self.error(e))?;
        let rows = statement
            .query_map(params![provider, location, from_hour, to_hour], |row| {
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
            })
            .map_err(|e| self.error(e))?;
        rows.collect::<Result<_, _>>().map_err(|e| self.error(e))
    }
}
