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
//! The requests of a run are decided once, for every pending frame of the selection
//! ([`OpenMeteo::prepare_selection`]), so they do not depend on how frames fall into batches
//! or workers, and `run --plan` prints exactly what the run then sends.
//!
//! Responses are checked before anything is cached: units (converted exactly, or refused),
//! hours on the UTC hour, arrays as long as `time`, and each location's coordinates within
//! `location_tolerance_deg` of the grid point asked for. Each (grid point, day) is cached
//! with the number of its hours that came back absent or null: a day with gaps fetched while
//! younger than `recheck_days` (ERA5 lags about five days) is asked for again by later runs,
//! and its frames wait for it (no row, no attempt counted); once fetched when older, its gaps
//! are final and the frames say so in their note.
//!
//! Faults: 429 with a minutely or hourly reason waits (`Retry-After` when the server sends
//! it) and goes on, up to `max_rate_limit_wait_s` per run, then stops the stage with its
//! frames pending and says when to resume; a daily one stops at once. 5xx, timeouts,
//! malformed bodies and answers for another place are retried with backoff and jitter, then
//! their frames fail as retryable; a 400 or a unit drivemeta cannot convert fails the frames
//! of that request only, not retried. An API key (commercial endpoint) is read from the
//! environment variable the config names, and never logged or stored.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::{Arc, Mutex, RwLock};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::attach::{Hourly, covering_hour, instantaneous, preceding_hour_accumulation};
use super::conditions::{CodeTable, ROAD_LOOKBACK_H, RoadHour};
use super::open_meteo::{self, CallLimits, OpenMeteoError, RateLimit};
use super::providers::{Answer, Conditions, FieldValues, NoWeather, Unsettled, WeatherProvider, field_values};
use super::store::{FetchedDay, WeatherStore};
use super::unanswered::unanswered;
use crate::contract::PendingScan;
use crate::retry::jittered_backoff;
use crate::setting::InvalidSetting;

pub const NAME: &str = "open-meteo";
/// The hourly variables asked for: the five fields, then the present weather and snow
/// ([`CACHE_VARIABLES`](super::store::CACHE_VARIABLES) names the set).
const HOURLY: [&str; 8] = [
    "temperature_2m",
    "relative_humidity_2m",
    "precipitation",
    "cloud_cover",
    "wind_speed_10m",
    "weather_code",
    "snowfall",
    "snow_depth",
];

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
    /// How far (degrees of latitude or longitude) a response's location may lie from the grid
    /// point asked for: Open-Meteo answers with its model cell, within a cell or two (ERA5:
    /// 0.25 degrees). A response farther away is for another place and is refused.
    pub location_tolerance_deg: f64,
    /// A day with missing hours fetched while younger than this (days since it ended) is
    /// asked for again by later runs, its frames waiting; fetched when older, its gaps are
    /// final. ERA5 lags about five days, its preliminary ERA5T a few.
    pub recheck_days: f64,
    /// The most a run waits on 429 answers (minutely or hourly limits) in all; then the
    /// stage stops with its frames pending and says when to resume.
    pub max_rate_limit_wait_s: f64,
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
            location_tolerance_deg: 0.5,
            recheck_days: 7.0,
            max_rate_limit_wait_s: 7200.0,
        }
    }
}

impl OpenMeteoConfig {
    pub fn validate(&self) -> Result<(), InvalidSetting> {
        let invalid = |name: &str, rule: String| InvalidSetting::new(format!("weather.open_meteo.{name}"), rule);
        let positive = [
            ("grid_deg", self.grid_deg),
            ("timeout_s", self.timeout_s),
            ("location_tolerance_deg", self.location_tolerance_deg),
            ("claim_ttl_s", self.claim_ttl_s),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(invalid(name, format!("must be a positive number, not {value}")));
            }
        }
        let not_negative = [
            ("recheck_days", self.recheck_days),
            ("max_rate_limit_wait_s", self.max_rate_limit_wait_s),
            ("backoff_s", self.backoff_s),
            ("minutely_wait_s", self.minutely_wait_s),
            ("hourly_wait_s", self.hourly_wait_s),
        ];
        for (name, value) in not_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(invalid(name, format!("must be 0 or more, not {value}")));
            }
        }
        for (name, value) in
            [("attempts", self.attempts as usize), ("max_locations_per_request", self.max_locations_per_request)]
        {
            if value == 0 {
                return Err(invalid(name, "must be at least 1".into()));
            }
        }
        Ok(())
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
            "{} to {}: {} ({}, weight {:.2})",
            day_text(self.first_day),
            day_text(self.last_day),
            keys.join(" "),
            crate::progress::counted(keys.len() as u64, "location", "locations"),
            self.weight
        )
    }
}

/// One grid point's cached hours, as columns, and what the cache says of its days.
#[derive(Default)]
struct Series {
    hours: Vec<i64>,
    columns: [Vec<Option<f64>>; 7],
    /// The present weather (WMO 4677) and snow per hour.
    codes: Vec<Option<(u8, CodeTable)>>,
    snowfall_cm_h: Vec<Option<f64>>,
    snow_depth_cm: Vec<Option<f64>>,
    /// The days loaded, with their fetch record.
    days: BTreeMap<i64, FetchedDay>,
}

/// Why this run could not fetch a (grid point, day): the reason, and whether a later run can.
type FetchFailure = (Arc<str>, bool);

pub struct OpenMeteo {
    config: OpenMeteoConfig,
    client: reqwest::Client,
    cache: Arc<dyn WeatherStore>,
    limits: CallLimits,
    /// One fetch at a time in this process, so that two batches needing the same hours make
    /// one request (other processes are kept out by the cache's claims).
    fetching: tokio::sync::Mutex<()>,
    loaded: RwLock<HashMap<String, Series>>,
    /// When this provider (this run) started, Unix seconds: a day fetched since then needs
    /// no second request in this run, whatever it lacks.
    started_s: f64,
    /// The (grid point, day) pairs whose request failed in this run: their frames fail with
    /// the reason, and nothing asks for them again in this run.
    failed: RwLock<HashMap<(String, i64), FetchFailure>>,
    /// Seconds this run waited on 429 answers.
    rate_limit_waited_s: Mutex<f64>,
    /// Why the archive cannot be reached in this run, once a cause retrying will not fix
    /// (DNS, no route, TLS) has been seen: every later request fails at once with it.
    unreachable: Mutex<Option<String>>,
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
    pub(crate) fn new(config: &OpenMeteoConfig, cache: Arc<dyn WeatherStore>) -> Result<OpenMeteo, String> {
        let client = reqwest::Client::builder()
            .timeout(Duration::from_secs_f64(config.timeout_s))
            .user_agent(concat!("drivemeta/", env!("CARGO_PKG_VERSION")))
            .build()
            .map_err(|e| format!("cannot build the HTTP client: {e}"))?;
        Ok(OpenMeteo {
            config: config.clone(),
            client,
            cache,
            limits: CallLimits::new(config.calls_per_minute, config.calls_per_hour, config.calls_per_day),
            fetching: tokio::sync::Mutex::new(()),
            loaded: RwLock::new(HashMap::new()),
            started_s: unix_now(),
            failed: RwLock::new(HashMap::new()),
            rate_limit_waited_s: Mutex::new(0.0),
            unreachable: Mutex::new(None),
        })
    }

    fn recheck_s(&self) -> f64 {
        self.config.recheck_days * 86_400.0
    }

    /// The grid point a place belongs to: its key and coordinates.
    pub fn grid_point(&self, lat: f64, lon: f64) -> (String, f64, f64) {
        grid_point(self.config.grid_deg, lat, lon)
    }

    /// The grid points and UTC days readings need (an hour either side, for interpolation),
    /// added to `needed`. `points`: (lat, lon, unix time).
    pub fn add_needed(&self, needed: &mut Needed, points: &[(f64, f64, f64)]) {
        add_needed(self.config.grid_deg, needed, points);
    }

    /// The requests that would fetch what `needed` lacks in the cache: one per run of
    /// consecutive days, several grid points per request.
    pub async fn requests_for(&self, needed: &Needed) -> Result<Vec<PlannedRequest>, FetchError> {
        Ok(self.plan(&self.missing(needed).await?))
    }

    /// Of the grid-point days `needed` names, how many the cache holds from before drivemeta
    /// asked for the present weather and snow: the requests fetch them again.
    pub async fn outdated_days(&self, needed: &Needed) -> Result<usize, FetchError> {
        let mut outdated = 0;
        for (key, (_, _, days)) in needed {
            let days: Vec<i64> = days.iter().copied().collect();
            let fetched = self.cache.fetched_days(NAME, key, &days).await.map_err(transient)?;
            outdated += fetched.iter().filter(|f| f.outdated()).count();
        }
        Ok(outdated)
    }

    /// The grid points and days of `needed` to request: not in the cache, or cached with
    /// gaps that may since have been filled (see [`FetchedDay::settled`]), and not failed
    /// already in this run.
    async fn missing(&self, needed: &Needed) -> Result<Needed, FetchError> {
        let mut missing = Needed::new();
        for (key, (lat, lon, days)) in needed {
            let days: Vec<i64> = days.iter().copied().collect();
            let fetched = self.cache.fetched_days(NAME, key, &days).await.map_err(transient)?;
            let settled: BTreeSet<i64> =
                fetched.iter().filter(|f| f.settled(self.started_s, self.recheck_s())).map(|f| f.day).collect();
            let failed = self.failed.read().expect("not poisoned");
            let todo: BTreeSet<i64> =
                days.into_iter().filter(|d| !settled.contains(d) && !failed.contains_key(&(key.clone(), *d))).collect();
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

    /// Decides and sends the requests for every pending frame of a run's selection, before
    /// its first batch, so that they are the same whatever the batch size and the number of
    /// workers (and what `run --plan` printed). A request that fails marks its grid-point days
    /// failed for this run; `Err` only to stop the stage (a daily quota, a rate limit that
    /// outlasted its cap) or when the catalogue cannot be read.
    pub async fn prepare_selection(&self, pending: &dyn PendingScan) -> Result<(), FetchError> {
        let needed = needed_by_pending(self, pending).await.map_err(transient)?;
        let _one_at_a_time = self.fetching.lock().await;
        self.fetch_missing(&needed).await
    }

    /// Makes sure every (grid point, UTC day) the readings need is cached or failed, then
    /// loads those hours for [`WeatherProvider::weather_at`]. `points`: (lat, lon, unix
    /// time). After [`Self::prepare_selection`] nothing is left to fetch but the days of
    /// frames added since.
    pub async fn prepare(&self, points: &[(f64, f64, f64)]) -> Result<(), FetchError> {
        let _one_at_a_time = self.fetching.lock().await;
        let mut needed = Needed::new();
        self.add_needed(&mut needed, points);
        self.fetch_missing(&needed).await?;
        self.load(&needed).await
    }

    /// Fetches what `needed` lacks, in the requests [`Self::plan`] makes of it.
    ///
    /// What is missing is claimed first: the pairs this process got it fetches (keeping the
    /// claims alive meanwhile); pairs another worker is fetching it waits for, polling the
    /// cache, and takes over if that worker's claim expires.
    async fn fetch_missing(&self, needed: &Needed) -> Result<(), FetchError> {
        let mut poll = CLAIM_POLL_FIRST;
        loop {
            let missing = self.missing(needed).await?;
            if missing.is_empty() {
                return Ok(());
            }
            let pairs: Vec<(String, i64)> =
                missing.iter().flat_map(|(key, (_, _, days))| days.iter().map(|d| (key.clone(), *d))).collect();
            let claim = self.cache.claim(NAME, &pairs, self.claim_ttl(), self.started_s).await.map_err(transient)?;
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
            let mut any_failed = false;
            for request in self.plan(&mine) {
                let failure = match self.fetch(request.first_day, request.last_day, &request.locations).await {
                    Ok(()) => continue,
                    Err(FetchError::Stop(reason)) => {
                        self.give_back_claims().await;
                        return Err(FetchError::Stop(reason));
                    }
                    Err(FetchError::Transient(reason)) => (reason, true),
                    Err(FetchError::Refused(reason)) => (reason, false),
                };
                // This request's frames fail; the others' requests still go out.
                tracing::warn!("Open-Meteo: {}", failure.0);
                any_failed = true;
                let (reason, retryable): FetchFailure = (failure.0.into(), failure.1);
                let mut failed = self.failed.write().expect("not poisoned");
                for (key, _, _, days) in &request.locations {
                    for day in days {
                        failed.insert((key.clone(), *day), (Arc::clone(&reason), retryable));
                    }
                }
            }
            if any_failed {
                self.give_back_claims().await;
            }
        }
    }

    async fn give_back_claims(&self) {
        if let Err(release) = self.cache.release_claims(NAME).await {
            // They expire on their own.
            tracing::warn!("giving back weather claims failed: {release}");
        }
    }

    /// Adds the cached hours of `needed` to those loaded (batches in flight read theirs
    /// while another loads), with the fetch record of each day.
    async fn load(&self, needed: &Needed) -> Result<(), FetchError> {
        for (key, (_, _, days)) in needed {
            let new_days: Vec<i64> = {
                let loaded = self.loaded.read().expect("not poisoned");
                let known = loaded.get(key).map(|s| &s.days);
                days.iter().copied().filter(|d| known.is_none_or(|k| !k.contains_key(d))).collect()
            };
            let (Some(first), Some(last)) = (new_days.first(), new_days.last()) else { continue };
            let fetched = self.cache.fetched_days(NAME, key, &new_days).await.map_err(transient)?;
            let hours = self.cache.hours(NAME, key, first * 86_400, (last + 1) * 86_400).await.map_err(transient)?;
            let mut loaded = self.loaded.write().expect("not poisoned");
            let series = loaded.entry(key.clone()).or_default();
            type Row = (FieldValues, Option<(u8, CodeTable)>, Option<f64>, Option<f64>);
            let mut by_hour: BTreeMap<i64, Row> = series
                .hours
                .iter()
                .enumerate()
                .map(|(i, &hour)| {
                    let values = std::array::from_fn(|f| series.columns[f][i]);
                    (hour, (values, series.codes[i], series.snowfall_cm_h[i], series.snow_depth_cm[i]))
                })
                .collect();
            for hour in &hours {
                let weather = &hour.weather;
                by_hour.insert(
                    weather.hour,
                    (field_values(weather), weather.weather_code, weather.snowfall_cm_h, weather.snow_depth_cm),
                );
            }
            series.hours = by_hour.keys().copied().collect();
            series.columns = std::array::from_fn(|f| by_hour.values().map(|v| v.0[f]).collect());
            series.codes = by_hour.values().map(|v| v.1).collect();
            series.snowfall_cm_h = by_hour.values().map(|v| v.2).collect();
            series.snow_depth_cm = by_hour.values().map(|v| v.3).collect();
            for day in fetched {
                series.days.insert(day.day, day);
            }
        }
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
        if let Some(cause) = self.unreachable.lock().expect("unreachable lock").clone() {
            return Err(FetchError::Transient(format!(
                "{cause}; not asked in this run ({shown}), the next run tries again"
            )));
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
            // Said once per request, when it gives up (the stage's warning); retries at -v.
            let transient = |message: String| -> Result<(), FetchError> {
                if attempt >= self.config.attempts {
                    Err(FetchError::Transient(format!("{message} (after {attempt} attempts: {shown})")))
                } else {
                    let left = self.config.attempts - attempt;
                    tracing::debug!("Open-Meteo: {message}; retrying up to {left} more time(s) ({shown})");
                    Ok(())
                }
            };
            let response = match outcome {
                Ok(response) => response,
                Err(error) => {
                    let said = unanswered(&error, error.is_timeout());
                    let host = reqwest::Url::parse(&url).ok().and_then(|u| u.host_str().map(str::to_string));
                    let message = format!("{}: {}", host.as_deref().unwrap_or("the archive"), said.told());
                    if !said.worth_retrying {
                        // Retrying in seconds will not fix it: this run asks no more; the next tries again.
                        *self.unreachable.lock().expect("unreachable lock") = Some(message.clone());
                        return Err(FetchError::Transient(format!(
                            "{message} ({shown}); not retried in this run, the next run tries again"
                        )));
                    }
                    transient(message)?;
                    self.backoff(attempt).await;
                    continue;
                }
            };
            let status = response.status();
            let retry_after = response
                .headers()
                .get(reqwest::header::RETRY_AFTER)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| open_meteo::retry_after_s(v, unix_now()));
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
                let (which, configured) = match open_meteo::classify_rate_limit(&reason) {
                    RateLimit::Daily => {
                        return Err(FetchError::Stop(format!(
                            "Open-Meteo's daily limit is reached ({reason}); the frames stay pending: run again after 00:00 UTC"
                        )));
                    }
                    RateLimit::Hourly => ("hourly", self.config.hourly_wait_s),
                    RateLimit::Minutely | RateLimit::Unknown => ("minutely", self.config.minutely_wait_s),
                };
                self.wait_limit(which, retry_after.unwrap_or(configured), &reason).await?;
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
                Err(OpenMeteoError::Unusable(reason)) => {
                    return Err(FetchError::Refused(format!("{reason} ({shown})")));
                }
                Err(error) => {
                    transient(error.to_string())?;
                    self.backoff(attempt).await;
                    continue;
                }
            };
            if let Some(wrong) = group.iter().zip(&series).find_map(|((key, lat, lon, _), location)| {
                let tolerance = self.config.location_tolerance_deg;
                (!within(location.latitude, location.longitude, *lat, *lon, tolerance)).then(|| {
                    format!(
                        "the response for grid point {key} is for ({}, {}), more than {tolerance} degrees away",
                        location.latitude, location.longitude
                    )
                })
            }) {
                transient(wrong)?;
                self.backoff(attempt).await;
                continue;
            }
            // Checked whole before anything is cached.
            for ((key, lat, lon, days), location) in group.iter().zip(series) {
                let coverage: Vec<(i64, u32)> =
                    days.iter().map(|&day| (day, open_meteo::missing_hours(&location.hours, day))).collect();
                let gaps: u32 = coverage.iter().map(|(_, missing)| missing).sum();
                if gaps > 0 {
                    tracing::info!("Open-Meteo: grid point {key} lacks {gaps} of {} hours asked for", days.len() * 24);
                }
                self.cache.store(NAME, key, (*lat, *lon), &coverage, &location.hours).await.map_err(self::transient)?;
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

    /// Waits out a 429, unless that would take this run's waits past
    /// `max_rate_limit_wait_s`: then the stage stops, saying when to resume.
    async fn wait_limit(&self, which: &str, seconds: f64, reason: &str) -> Result<(), FetchError> {
        let cap = self.config.max_rate_limit_wait_s;
        let waited = {
            let mut waited = self.rate_limit_waited_s.lock().expect("not poisoned");
            if *waited + seconds > cap {
                let resume = chrono::Utc::now() + chrono::Duration::milliseconds((seconds * 1000.0) as i64);
                return Err(FetchError::Stop(format!(
                    "Open-Meteo keeps answering 429 ({reason}); this run has waited {:.0}s for it, and the next wait \
                     ({seconds:.0}s) would pass max_rate_limit_wait_s = {cap:.0}; the frames stay pending: run again \
                     after {} UTC",
                    *waited,
                    resume.format("%Y-%m-%d %H:%M")
                )));
            }
            *waited += seconds;
            *waited
        };
        tracing::warn!(
            "Open-Meteo {which} limit ({reason}): waiting {seconds:.1}s, then going on ({waited:.0}s waited in this run)"
        );
        tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
        Ok(())
    }

    fn claim_ttl(&self) -> Duration {
        Duration::from_secs_f64(self.config.claim_ttl_s.max(0.1))
    }
}

impl WeatherProvider for OpenMeteo {
    fn name(&self) -> &'static str {
        NAME
    }

    fn weather_at(&self, lat: f64, lon: f64, unix_time: f64) -> Result<Answer, NoWeather> {
        let (key, _, _) = self.grid_point(lat, lon);
        let loaded = self.loaded.read().expect("not poisoned");
        let series = loaded.get(&key).ok_or_else(|| NoWeather::NotFetched(format!("grid point {key} not fetched")))?;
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
            let final_gaps =
                frame_days(unix_time).iter().any(|d| series.days.get(d).is_some_and(|f| f.missing_hours > 0));
            return Err(NoWeather::NoReport(if final_gaps {
                format!("Open-Meteo's archive has no values at grid point {key} for this hour (final)")
            } else {
                format!("Open-Meteo has no values at grid point {key} for this hour")
            }));
        }
        Ok(Answer { values, conditions: series.conditions_at(unix_time) })
    }

    fn supplies(&self, field: usize) -> bool {
        // precipitation_mm_h, temperature_c, humidity_pct, cloud_cover_pct, wind_speed_m_s
        matches!(field, 0 | 3..=6)
    }

    fn unsettled_at(&self, lat: f64, lon: f64, unix_time: f64) -> Option<Unsettled> {
        let (key, _, _) = self.grid_point(lat, lon);
        let days = frame_days(unix_time);
        {
            let failed = self.failed.read().expect("not poisoned");
            if let Some((reason, retryable)) = days.iter().find_map(|d| failed.get(&(key.clone(), *d))) {
                return Some(Unsettled::Failed { reason: reason.to_string(), retryable: *retryable });
            }
        }
        let loaded = self.loaded.read().expect("not poisoned");
        let series = loaded.get(&key)?;
        let recheck_s = self.recheck_s();
        let young = days.iter().filter_map(|d| series.days.get(d)).find(|f| !f.gaps_final(recheck_s))?;
        Some(Unsettled::Waiting(format!(
            "Open-Meteo's archive lacks {} of the 24 hours of {} at grid point {key} (its latest days come in over \
             about five days); later runs ask again until the day is {} days old",
            young.missing_hours,
            day_text(young.day),
            self.config.recheck_days
        )))
    }
}
/// The grid point of `step` degrees a place belongs to: its key and coordinates.
fn grid_point(step: f64, lat: f64, lon: f64) -> (String, f64, f64) {
    let (glat, glon) = ((lat / step).round() * step, (lon / step).round() * step);
    (format!("{glat:.4},{glon:.4}"), glat, glon)
}

/// Adds to `needed` the grid points of `step` degrees and the UTC days `points` (lat, lon,
/// unix time) need.
fn add_needed(step: f64, needed: &mut Needed, points: &[(f64, f64, f64)]) {
    // Neighbouring readings nearly always share their grid cell and days: the key is
    // made (a string) only when the cell changes, and a repeated day is not inserted.
    let mut last: Option<((i64, i64), String, [i64; 2])> = None;
    for &(lat, lon, time) in points {
        let cell = ((lat / step).round() as i64, (lon / step).round() as i64);
        let days = frame_days(time);
        if let Some((last_cell, _, last_days)) = &last
            && *last_cell == cell
            && *last_days == days
        {
            continue;
        }
        let (glat, glon) = (cell.0 as f64 * step, cell.1 as f64 * step);
        let key = match &last {
            Some((last_cell, key, _)) if *last_cell == cell => key.clone(),
            _ => grid_point(step, lat, lon).0,
        };
        let entry = needed.entry(key.clone()).or_insert((glat, glon, BTreeSet::new()));
        entry.2.extend(days);
        last = Some((cell, key, days));
    }
}

impl Series {
    /// The present weather, snow and road hours at `time`. The code is Open-Meteo's for the
    /// hour that holds the frame's precipitation (it derives the code from that hour's
    /// precipitation, snowfall and clouds), so that class and amount agree; snowfall is that
    /// hour's too; snow depth is interpolated, as the other instantaneous fields.
    fn conditions_at(&self, time: f64) -> Conditions {
        const PRECIPITATION: usize = 0;
        const TEMPERATURE: usize = 3;
        let hour = covering_hour(&self.hours, time);
        let depth = |at: f64| instantaneous(Hourly { hours: &self.hours, values: &self.snow_depth_cm }, at);
        // Road hour k: the hour that holds the instant k hours before the frame.
        let road = std::array::from_fn(|k| {
            let at = time - k as f64 * 3600.0;
            let covering = covering_hour(&self.hours, at);
            RoadHour {
                hours_before: k as u32,
                precipitation_mm_h: covering.and_then(|i| self.columns[PRECIPITATION][i]),
                precip_type: covering
                    .and_then(|i| self.codes[i])
                    .and_then(|(code, table)| table.decode(code))
                    .and_then(|present| present.precip),
                temperature_c: instantaneous(Hourly { hours: &self.hours, values: &self.columns[TEMPERATURE] }, at),
                snow_depth_cm: depth(at),
            }
        });
        Conditions {
            weather_code: hour.and_then(|i| self.codes[i]),
            precip_type: None,
            snowfall_cm_h: hour.and_then(|i| self.snowfall_cm_h[i]),
            snow_depth_cm: depth(time),
            road,
        }
    }
}

/// The UTC days whose hours a reading at `unix_time` may use: an hour after it (for
/// interpolation and the hour that holds it), and the road surface's hours before it
/// (`ROAD_LOOKBACK_H`, and the hour before that for the temperature's interpolation).
fn frame_days(unix_time: f64) -> [i64; 2] {
    let before = f64::from(ROAD_LOOKBACK_H + 1) * 3600.0;
    [((unix_time - before) / 86_400.0).floor() as i64, ((unix_time + 3600.0) / 86_400.0).floor() as i64]
}

/// Whether (lat, lon) lies within `tolerance` degrees of (want_lat, want_lon), in each
/// coordinate (longitudes across the antimeridian too).
fn within(lat: f64, lon: f64, want_lat: f64, want_lon: f64, tolerance: f64) -> bool {
    let dlon = (lon - want_lon).rem_euclid(360.0);
    (lat - want_lat).abs() <= tolerance && dlon.min(360.0 - dlon) <= tolerance
}

fn unix_now() -> f64 {
    chrono::Utc::now().timestamp_micros() as f64 / 1e6
}

/// Rows of the pending scan read at a time.
const SCAN_PAGE: usize = 65_536;

/// The grid points and days every pending frame of a selection needs.
async fn needed_by_pending(open_meteo: &OpenMeteo, pending: &dyn PendingScan) -> Result<Needed, String> {
    let (mut needed, mut cursor) = (Needed::new(), 0_i64);
    loop {
        let page = pending.positions(cursor, SCAN_PAGE).await.map_err(|e| e.to_string())?;
        let Some(last) = page.last() else { break };
        cursor = last.frame_id;
        let points: Vec<(f64, f64, f64)> = page.iter().filter_map(|p| Some((p.lat?, p.lon?, p.unix_seconds))).collect();
        open_meteo.add_needed(&mut needed, &points);
    }
    Ok(needed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn days_as_dates() {
        assert_eq!(day_text(17_167), "2017-01-01");
    }

    #[test]
    fn response_locations_within_tolerance() {
        assert!(within(40.499_995, -80.0, 40.5, -80.0, 0.5));
        assert!(within(40.25, -80.25, 40.5, -80.0, 0.25));
        // The same grid point's latitude with another city's longitude, 1,100 km away.
        assert!(!within(40.5, -67.0, 40.5, -80.0, 0.5));
        assert!(!within(41.1, -80.0, 40.5, -80.0, 0.5));
        // Across the antimeridian.
        assert!(within(-16.0, 179.9, -16.0, -179.9, 0.5));
    }

    #[test]
    fn needed_grid_days_as_a_plain_loop_finds_them() {
        // Readings that cross cells and midnights, back and forth.
        let points: Vec<(f64, f64, f64)> = (0..5_000)
            .map(|i| {
                let i = f64::from(i);
                (40.3 + (i * 0.37).sin() * 0.4, -80.0 + (i * 0.11).cos() * 0.5, 1_498_000_000.0 + i * 97.0)
            })
            .collect();
        let mut fast = Needed::new();
        add_needed(0.25, &mut fast, &points);
        let mut plain = Needed::new();
        for &(lat, lon, time) in &points {
            let (key, glat, glon) = grid_point(0.25, lat, lon);
            plain.entry(key).or_insert((glat, glon, BTreeSet::new())).2.extend(frame_days(time));
        }
        assert_eq!(fast, plain);
        assert!(fast.len() > 5 && fast.values().any(|(_, _, days)| days.len() > 3), "{fast:?}");
    }

    #[test]
    fn a_reading_uses_the_days_of_the_hour_after_it_and_the_road_hours_before() {
        let midnight = 17_167.0 * 86_400.0;
        assert_eq!(frame_days(midnight + 1800.0), [17_166, 17_167]);
        assert_eq!(frame_days(midnight + 43_200.0), [17_167, 17_167]);
        // 06:59: its road hours reach back to 23:59 (with the temperature's hour before).
        assert_eq!(frame_days(midnight + 6.0 * 3600.0 + 3540.0), [17_166, 17_167]);
        assert_eq!(frame_days(midnight + 7.0 * 3600.0 + 60.0), [17_167, 17_167]);
        assert_eq!(frame_days(midnight + 86_400.0 - 1800.0), [17_167, 17_168]);
    }

    /// Hours 00..=08 of 2019-01-21: snow (4677 73) at -4 C until 03:00, then dry at -2 C,
    /// 12 cm of snow on the ground falling to 10.
    fn winter_series() -> Series {
        let start = 1_548_028_800_i64;
        let hours: Vec<i64> = (0..9).map(|h| start + h * 3600).collect();
        let snowing = |h: usize| (1..=3).contains(&h);
        let columns = std::array::from_fn(|f| match f {
            0 => (0..9).map(|h| Some(if snowing(h) { 0.8 } else { 0.0 })).collect(),
            3 => (0..9).map(|h| Some(if h <= 3 { -4.0 } else { -2.0 })).collect(),
            _ => vec![None; 9],
        });
        Series {
            hours,
            columns,
            codes: (0..9).map(|h| Some((if snowing(h) { 73 } else { 3 }, CodeTable::Wmo4677))).collect(),
            snowfall_cm_h: (0..9).map(|h| Some(if snowing(h) { 0.6 } else { 0.0 })).collect(),
            snow_depth_cm: (0..9).map(|h| Some(12.0 - (h as f64 / 4.0))).collect(),
            days: BTreeMap::new(),
        }
    }

    #[test]
    fn conditions_are_read_from_the_hour_that_holds_the_frame() {
        use crate::weather::conditions::{PrecipType, RoadSurface, road_surface};
        let series = winter_series();
        let at = |hhmm: f64| series.conditions_at(1_548_028_800.0 + hhmm * 3600.0);
        // 02:30 is in the hour stamped 03:00: snow, that hour's snowfall; depth interpolated.
        let snowing = at(2.5);
        assert_eq!(snowing.weather_code, Some((73, CodeTable::Wmo4677)));
        assert_eq!(snowing.snowfall_cm_h, Some(0.6));
        assert_eq!(snowing.snow_depth_cm, Some(12.0 - 2.5 / 4.0));
        // 03:30 is in the hour stamped 04:00: dry, overcast (3).
        assert_eq!(at(3.5).weather_code, Some((3, CodeTable::Wmo4677)));
        assert_eq!(at(3.5).snowfall_cm_h, Some(0.0));
        // The road hours: snow falling in the hour of 02:30, none in the hour of 03:30.
        assert_eq!(snowing.road[0].precip_type, Some(PrecipType::Snow));
        assert_eq!(snowing.road[0].precipitation_mm_h, Some(0.8));
        assert_eq!(at(3.5).road[0].precip_type, Some(PrecipType::None));
        assert_eq!(at(3.5).road[1].precip_type, Some(PrecipType::Snow));
        // Snow lies at -2 C: a snowy road all along; the hours before the series: unknown.
        for hhmm in [2.5, 3.5, 6.0, 7.9] {
            assert_eq!(road_surface(&at(hhmm).road), Some(RoadSurface::Snow), "{hhmm}");
        }
        // 00:30 - 1 h is in the hour stamped 00:00 (the series' first); 00:30 - 2 h is not.
        assert_eq!(at(0.5).road[1].precipitation_mm_h, Some(0.0));
        assert_eq!(at(0.5).road[2].precipitation_mm_h, None, "before the first hour");
        // Past the series: nothing.
        assert_eq!(at(8.5).weather_code, None);
    }

    #[test]
    fn open_meteo_hours_of_fog_thunderstorm_freezing_rain_and_snow_get_their_class() {
        use crate::weather::conditions::{Condition, ConditionInputs, condition};
        // Hours stamped 01:00..=05:00 (each the hour before its stamp): fog (45), a
        // thunderstorm (95), freezing rain (66), snow (73), then overcast (3).
        let codes = [3, 45, 95, 66, 73, 3];
        let start = 1_548_028_800_i64;
        let series = Series {
            hours: (0..6).map(|h| start + h * 3600).collect(),
            columns: std::array::from_fn(|f| match f {
                0 => vec![Some(0.0), Some(0.0), Some(4.0), Some(0.6), Some(0.8), Some(0.0)],
                5 => vec![Some(100.0); 6],
                _ => vec![None; 6],
            }),
            codes: codes.iter().map(|&c| Some((c, CodeTable::Wmo4677))).collect(),
            snowfall_cm_h: vec![None; 6],
            snow_depth_cm: vec![None; 6],
            days: BTreeMap::new(),
        };
        let class_at = |h: i64| {
            let time = (start + h * 3600 - 1800) as f64;
            let conditions = series.conditions_at(time);
            let values = Hourly { hours: &series.hours, values: &series.columns[0] };
            condition(&ConditionInputs {
                present: conditions.weather_code.and_then(|(code, table)| table.decode(code)),
                precip_type: None,
                precipitation_mm_h: preceding_hour_accumulation(values, time),
                cloud_cover_pct: Some(100.0),
                visibility_km: None,
            })
        };
        let classes: Vec<Option<Condition>> = (1..=5).map(class_at).collect();
        use Condition::*;
        assert_eq!(classes, [Some(Fog), Some(Thunderstorm), Some(FreezingRain), Some(Snow), Some(Overcast)]);
    }
}
