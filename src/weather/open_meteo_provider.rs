//! The Open-Meteo provider: hourly history from the archive API (`/v1/archive`) over HTTP,
//! fetched for the model grid points and UTC days a batch of frames needs, kept in the
//! catalogue's weather cache, and answered from there. A re-run or a backfill requests
//! nothing already cached.
//!
//! Requests: `timezone=GMT&timeformat=unixtime&wind_speed_unit=ms`, a pinned `models=`, several
//! grid points per request (comma-separated), the day range they need. A client-side limiter
//! keeps under the configured calls per minute / hour / day, counted with Open-Meteo's call
//! weight over every call in the catalogue's ledger: on PostgreSQL, every worker's. Workers
//! claim the (grid point, day) pairs they fetch, and one needing pairs another is fetching
//! waits for that response, so the fleet asks for each hour once.
//!
//! Responses: 429 with a minutely or hourly reason waits and goes on; a daily one stops the
//! stage (frames stay pending) and says when to resume; 5xx, timeouts and malformed bodies are
//! retried with backoff and jitter, then left for the next run; a 400 is an error naming the
//! request, not retried. An API key (commercial endpoint) is read from
//! the environment variable the config names, and never logged or stored.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::PathBuf;
use std::sync::{Arc, RwLock};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::attach::{Hourly, instantaneous, preceding_hour_accumulation};
use super::open_meteo::{self, CallLimits, OpenMeteoError, RateLimit};
use super::providers::{FieldValues, WeatherProvider, field_values};
use crate::catalogue::{Catalogue, WeatherCache};
use crate::retry::jittered_backoff;

pub const NAME: &str = "open-meteo";
const HOURLY: [&str; 5] = ["temperature_2m", "relative_humidity_2m", "precipitation", "cloud_cover", "wind_speed_10m"];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OpenMeteoConfig {
    /// `https://archive-api.open-meteo.com`, a self-hosted instance, or the commercial endpoint.
    pub base_url: String,
    /// The model, pinned so that results do not change under you (`era5`, `era5_land`, ...).
    pub model: String,
    /// Grid spacing frames are snapped to (degrees): one location per grid point.
    pub grid_deg: f64,
    /// Name of the environment variable holding an API key (commercial endpoint), if any.
    pub api_key_env: Option<String>,
    pub timeout_s: f64,
    pub max_locations_per_request: usize,
    pub calls_per_minute: f64,
    pub calls_per_hour: f64,
    pub calls_per_day: f64,
    /// Attempts per request for 5xx, timeouts and malformed bodies.
    pub attempts: u32,
    pub backoff_s: f64,
    /// How long to wait after a 429 naming the minutely or the hourly limit.
    pub minutely_wait_s: f64,
    pub hourly_wait_s: f64,
    /// PostgreSQL: how long a worker's claim on the hours it is fetching lasts without
    /// renewal (it renews every quarter of this while its fetch runs). Another worker takes
    /// over the claim of one killed mid-fetch once it has expired.
    pub claim_ttl_s: f64,
}

impl Default for OpenMeteoConfig {
    fn default() -> Self {
        OpenMeteoConfig {
            base_url: "https://archive-api.open-meteo.com".into(),
            model: "era5".into(),
            grid_deg: 0.25,
            api_key_env: None,
            timeout_s: 30.0,
            max_locations_per_request: 20,
            calls_per_minute: 600.0,
            calls_per_hour: 5000.0,
            calls_per_day: 10_000.0,
            attempts: 4,
            backoff_s: 2.0,
            minutely_wait_s: 60.0,
            hourly_wait_s: 3600.0,
            claim_ttl_s: 60.0,
        }
    }
}

/// Why a batch could not get its weather.
#[derive(Debug, Clone, PartialEq)]
pub enum FetchError {
    /// Worth retrying later (server errors, timeouts, malformed bodies).
    Transient(String),
    /// The daily budget is spent: stop the stage, frames stay pending.
    Stop(String),
    /// The request itself is wrong (HTTP 400): no retry.
    Refused(String),
}

/// A grid point to fetch: its key, coordinates and the UTC days it lacks.
pub type Wanted = (String, f64, f64, Vec<i64>);

/// Grid points (key -> coordinates and UTC days) that readings need.
pub type Needed = BTreeMap<String, (f64, f64, BTreeSet<i64>)>;

/// One archive request drivemeta would send.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedRequest {
    pub first_day: i64,
    pub last_day: i64,
    pub locations: Vec<Wanted>,
    /// Open-Meteo's call weight.
    pub weight: f64,
}

impl PlannedRequest {
    pub fn describe(&self) -> String {
        let keys: Vec<&str> = self.locations.iter().map(|(k, _, _, _)| k.as_str()).collect();
        format!(
            "{} to {}: {} ({} locations, weight {:.2})",
            day_text(self.first_day),
            day_text(self.last_day),
            keys.join(" "),
            keys.len(),
            self.weight
        )
    }
}

/// One grid point's cached hours, as columns.
struct Series {
    hours: Vec<i64>,
    columns: [Vec<Option<f64>>; 7],
}

pub struct OpenMeteo {
    config: OpenMeteoConfig,
    client: reqwest::Client,
    cache: Arc<WeatherCache>,
    limits: CallLimits,
    /// One fetch at a time in this process, so that two batches needing the same hours make
    /// one request (other processes are kept out by the cache's claims).
    fetching: tokio::sync::Mutex<()>,
    loaded: RwLock<HashMap<String, Series>>,
    catalogue: PathBuf,
}

/// The first wait for another worker's fetch; it doubles up to [`CLAIM_POLL_MAX`].
const CLAIM_POLL_FIRST: Duration = Duration::from_millis(100);
const CLAIM_POLL_MAX: Duration = Duration::from_secs(2);

fn transient(error: impl std::fmt::Display) -> FetchError {
    FetchError::Transient(error.to_string())
}

fn day_text(day: i64) -> String {
    chrono::DateTime::from_timestamp(day * 86_400, 0).map(|t| t.format("%Y-%m-%d").to_string()).unwrap_or_default()
}

impl OpenMeteo {
    pub fn new(config: &OpenMeteoConfig, catalogue: &Catalogue) -> Result<OpenMeteo, String> {
        let client = reqwest::Client::builder()
            .timeout(Duration::from_secs_f64(config.timeout_s))
            .user_agent(concat!("drivemeta/", env!("CARGO_PKG_VERSION")))
            .build()
            .map_err(|e| format!("cannot build the HTTP client: {e}"))?;
        let cache = catalogue.weather_cache();
        Ok(OpenMeteo {
            config: config.clone(),
            client,
            cache: Arc::new(cache),
            limits: CallLimits::new(config.calls_per_minute, config.calls_per_hour, config.calls_per_day),
            fetching: tokio::sync::Mutex::new(()),
            loaded: RwLock::new(HashMap::new()),
            catalogue: catalogue.path().to_path_buf(),
        })
    }

    /// The grid point a place belongs to: its key and coordinates.
    pub fn grid_point(&self, lat: f64, lon: f64) -> (String, f64, f64) {
        let step = self.config.grid_deg;
        let (glat, glon) = ((lat / step).round() * step, (lon / step).round() * step);
        (format!("{glat:.4},{glon:.4}"), glat, glon)
    }

    /// The grid points and UTC days readings need (an hour either side, for interpolation),
    /// added to `needed`. `points`: (lat, lon, unix time).
    pub fn add_needed(&self, needed: &mut Needed, points: &[(f64, f64, f64)]) {
        for &(lat, lon, time) in points {
            let (key, glat, glon) = self.grid_point(lat, lon);
            let entry = needed.entry(key).or_insert((glat, glon, BTreeSet::new()));
            for t in [time - 3600.0, time + 3600.0] {
                entry.2.insert((t / 86_400.0).floor() as i64);
            }
        }
    }

    /// The requests that would fetch what `needed` lacks in the cache: one per run of
    /// consecutive days, several grid points per request.
    pub async fn requests_for(&self, needed: &Needed) -> Result<Vec<PlannedRequest>, FetchError> {
        Ok(self.plan(&self.missing(needed).await?))
    }

    /// The grid points and days of `needed` not in the cache.
    async fn missing(&self, needed: &Needed) -> Result<Needed, FetchError> {
        let mut missing = Needed::new();
        for (key, (lat, lon, days)) in needed {
            let days: Vec<i64> = days.iter().copied().collect();
            let fetched = self.cache.fetched_days(NAME, key, &days).await.map_err(transient)?;
            let todo: BTreeSet<i64> = days.into_iter().filter(|d| !fetched.contains(d)).collect();
            if !todo.is_empty() {
                missing.insert(key.clone(), (*lat, *lon, todo));
            }
        }
        Ok(missing)
    }

    /// The requests for `missing`.
    fn plan(&self, missing: &Needed) -> Vec<PlannedRequest> {
        let mut by_days: BTreeMap<(i64, i64), Vec<Wanted>> = BTreeMap::new();
        for (key, (lat, lon, days)) in missing {
            let days: Vec<i64> = days.iter().copied().collect();
            // One request per run of consecutive days: trips months apart fetch their own days.
            for run in days.chunk_by(|a, b| b - a == 1) {
                let (first, last) = (run[0], run[run.len() - 1]);
                by_days.entry((first, last)).or_default().push((key.clone(), *lat, *lon, run.to_vec()));
            }
        }
        let mut requests = Vec::new();
        for ((first, last), locations) in by_days {
            for group in locations.chunks(self.config.max_locations_per_request.max(1)) {
                let weight = open_meteo::call_weight(group.len(), HOURLY.len(), (last - first + 1) as f64);
                requests.push(PlannedRequest { first_day: first, last_day: last, locations: group.to_vec(), weight });
            }
        }
        requests
    }

    /// Makes sure every (grid point, UTC day) the readings need is cached, then loads those
    /// hours for [`WeatherProvider::weather_at`]. `points`: (lat, lon, unix time).
    ///
    /// What is missing is claimed first: the pairs this process got it fetches (keeping the
    /// claims alive meanwhile); pairs another worker is fetching it waits for, polling the
    /// cache, and takes over if that worker's claim expires.
    pub async fn prepare(&self, points: &[(f64, f64, f64)]) -> Result<(), FetchError> {
        let _one_at_a_time = self.fetching.lock().await;
        let mut needed = Needed::new();
        self.add_needed(&mut needed, points);
        let mut poll = CLAIM_POLL_FIRST;
        loop {
            let missing = self.missing(&needed).await?;
            if missing.is_empty() {
                break;
            }
            let pairs: Vec<(String, i64)> =
                missing.iter().flat_map(|(key, (_, _, days))| days.iter().map(|d| (key.clone(), *d))).collect();
            let claim = self.cache.claim(NAME, &pairs, self.claim_ttl()).await.map_err(transient)?;
            if claim.mine.is_empty() {
                if claim.held_elsewhere > 0 {
                    tracing::debug!(
                        "{} grid-point days are being fetched by another worker; waiting",
                        claim.held_elsewhere
                    );
                    tokio::time::sleep(poll).await;
                    poll = (poll * 2).min(CLAIM_POLL_MAX);
                }
                continue;
            }
            let mut mine = Needed::new();
            for (key, day) in &claim.mine {
                let (lat, lon, _) = missing[key];
                mine.entry(key.clone()).or_insert((lat, lon, BTreeSet::new())).2.insert(*day);
            }
            let _keeper = self.cache.keep_claims(self.claim_ttl());
            for request in self.plan(&mine) {
                if let Err(error) = self.fetch(request.first_day, request.last_day, &request.locations).await {
                    if let Err(release) = self.cache.release_claims(NAME).await {
                        // They expire on their own.
                        tracing::warn!("giving back weather claims failed: {release}");
                    }
                    return Err(error);
                }
            }
        }
        self.load(&needed).await
    }

    async fn load(&self, needed: &Needed) -> Result<(), FetchError> {
        let mut loaded = HashMap::new();
        for (key, (_, _, days)) in needed {
            let (Some(first), Some(last)) = (days.first(), days.last()) else { continue };
            let hours = self.cache.hours(NAME, key, first * 86_400, (last + 1) * 86_400).await.map_err(transient)?;
            let columns = std::array::from_fn(|f| hours.iter().map(|h| field_values(&h.weather)[f]).collect());
            loaded.insert(key.clone(), Series { hours: hours.iter().map(|h| h.weather.hour).collect(), columns });
        }
        *self.loaded.write().expect("not poisoned") = loaded;
        Ok(())
    }

    /// One request for `group` over days `first..=last`, retried as the status says, stored whole.
    async fn fetch(&self, first: i64, last: i64, group: &[Wanted]) -> Result<(), FetchError> {
        let latitudes: Vec<String> = group.iter().map(|(_, lat, _, _)| format!("{lat:.4}")).collect();
        let longitudes: Vec<String> = group.iter().map(|(_, _, lon, _)| format!("{lon:.4}")).collect();
        let url = format!("{}/v1/archive", self.config.base_url.trim_end_matches('/'));
        let mut query: Vec<(&str, String)> = vec![
            ("latitude", latitudes.join(",")),
            ("longitude", longitudes.join(",")),
            ("start_date", day_text(first)),
            ("end_date", day_text(last)),
            ("hourly", HOURLY.join(",")),
            ("timezone", "GMT".into()),
            ("timeformat", "unixtime".into()),
            ("wind_speed_unit", "ms".into()),
            ("models", self.config.model.clone()),
        ];
        // What logs and errors show: never the key.
        let shown = format!(
            "{url}?latitude={}&longitude={}&start_date={}&end_date={}",
            query[0].1, query[1].1, query[2].1, query[3].1
        );
        if let Some(key) = self.config.api_key_env.as_ref().and_then(|name| std::env::var(name).ok()) {
            query.push(("apikey", key));
        }
        let days = (last - first + 1) as f64;
        let weight = open_meteo::call_weight(group.len(), HOURLY.len(), days);
        let mut attempt = 0;
        loop {
            // Reserved in the catalogue's ledger: the limits count every worker's calls.
            loop {
                let wait = self
                    .cache
                    .reserve_call(NAME, weight, self.limits)
                    .await
                    .map_err(transient)?
                    .map_err(FetchError::Stop)?;
                if wait.is_zero() {
                    break;
                }
                tracing::info!("Open-Meteo rate limit: waiting {:.0}s before {shown}", wait.as_secs_f64());
                tokio::time::sleep(wait).await;
            }
            attempt += 1;
            let outcome = self.client.get(&url).query(&query).send().await;
            let transient = |message: String| -> Result<(), FetchError> {
                if attempt >= self.config.attempts {
                    Err(FetchError::Transient(format!("{message} (after {attempt} attempts: {shown})")))
                } else {
                    tracing::warn!("Open-Meteo: {message}; retrying ({shown})");
                    Ok(())
                }
            };
            let response = match outcome {
                Ok(response) => response,
                Err(error) => {
                    transient(if error.is_timeout() {
                        "timed out".into()
                    } else {
                        format!("request failed: {error}")
                    })?;
                    self.backoff(attempt).await;
                    continue;
                }
            };
            let status = response.status();
            let body = match response.text().await {
                Ok(body) => body,
                Err(error) => {
                    transient(format!("reading the response failed: {error}"))?;
                    self.backoff(attempt).await;
                    continue;
                }
            };
            if status.as_u16() == 429 {
                let reason = serde_json::from_str::<serde_json::Value>(&body)
                    .ok()
                    .and_then(|v| v.get("reason").and_then(|r| r.as_str()).map(str::to_string))
                    .unwrap_or_else(|| body.chars().take(200).collect());
                match open_meteo::classify_rate_limit(&reason) {
                    RateLimit::Daily => {
                        return Err(FetchError::Stop(format!(
                            "Open-Meteo's daily limit is reached ({reason}); the frames stay pending: run again after 00:00 UTC"
                        )));
                    }
                    RateLimit::Hourly => self.wait_limit("hourly", self.config.hourly_wait_s, &reason).await,
                    RateLimit::Minutely | RateLimit::Unknown => {
                        self.wait_limit("minutely", self.config.minutely_wait_s, &reason).await
                    }
                }
                attempt -= 1; // waiting out a limit is not a failed attempt
                continue;
            }
            if status.is_server_error() {
                transient(format!("HTTP {status}"))?;
                self.backoff(attempt).await;
                continue;
            }
            if status.as_u16() == 400 || status.is_client_error() {
                let reason = match open_meteo::parse(&body) {
                    Err(OpenMeteoError::Refused(reason)) => reason,
                    _ => body.chars().take(200).collect(),
                };
                return Err(FetchError::Refused(format!("Open-Meteo refused {shown}: HTTP {status}: {reason}")));
            }
            let series = match open_meteo::parse(&body) {
                Ok(series) if series.len() == group.len() => series,
                Ok(series) => {
                    transient(format!("{} locations in the response for {} asked", series.len(), group.len()))?;
                    self.backoff(attempt).await;
                    continue;
                }
                Err(error) => {
                    transient(error.to_string())?;
                    self.backoff(attempt).await;
                    continue;
                }
            };
            for ((key, lat, lon, days), location) in group.iter().zip(series) {
                self.cache.store(NAME, key, (*lat, *lon), days, &location.hours).await.map_err(self::transient)?;
            }
            return Ok(());
        }
    }

    async fn backoff(&self, attempt: u32) {
        let base = Duration::from_secs_f64(self.config.backoff_s);
        // At most 1024 x base (ten doublings), and two minutes.
        let cap = base.saturating_mul(1024).min(Duration::from_secs(120));
        tokio::time::sleep(jittered_backoff(base, attempt, cap)).await;
    }

    async fn wait_limit(&self, which: &str, seconds: f64, reason: &str) {
        tracing::warn!("Open-Meteo {which} limit ({reason}): waiting {seconds:.0}s, then going on");
        tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
    }

    fn claim_ttl(&self) -> Duration {
        Duration::from_secs_f64(self.config.claim_ttl_s.max(0.1))
    }

    /// The catalogue the cache lives in (for messages).
    pub fn catalogue(&self) -> &std::path::Path {
        &self.catalogue
    }
}

impl WeatherProvider for OpenMeteo {
    fn name(&self) -> &'static str {
        NAME
    }

    fn weather_at(&self, lat: f64, lon: f64, unix_time: f64) -> Result<FieldValues, String> {
        let (key, _, _) = self.grid_point(lat, lon);
        let loaded = self.loaded.read().expect("not poisoned");
        let series = loaded.get(&key).ok_or_else(|| format!("grid point {key} not fetched"))?;
        const PRECIPITATION: usize = 0;
        let values: FieldValues = std::array::from_fn(|f| {
            let hourly = Hourly { hours: &series.hours, values: &series.columns[f] };
            if f == PRECIPITATION {
                preceding_hour_accumulation(hourly, unix_time)
            } else {
                instantaneous(hourly, unix_time)
            }
        });
        if values.iter().all(Option::is_none) {
            return Err(format!("Open-Meteo has no values at grid point {key} for this hour"));
        }
        Ok(values)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn days_as_dates() {
        assert_eq!(day_text(17_167), "2017-01-01");
    }
}
