//! NOAA ISD global-hourly over HTTP: the station list (`isd-history.csv`) and one CSV per
//! station and year (`/data/global-hourly/access/YEAR/STATION.csv`), downloaded on demand
//! into a cache folder and then read like [`super::providers::IsdFiles`].
//!
//! For each batch the stage calls [`IsdArchive::prepare`] with the frames' places and times:
//! for each, the stations active then within `max_distance_km` are tried nearest first until
//! one has a file for the year (a 404 is remembered, so it is not asked again). A file is
//! stored only once it parses as a global-hourly CSV, written beside its name and renamed, so
//! an interrupted download never leaves half a file. 5xx, 429 and timeouts are retried with
//! exponential backoff and jitter, then the batch is retried later; other 4xx stop with the
//! request named.

use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, RwLock};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::isd::{self, IsdReport};
use super::open_meteo_provider::FetchError;
use super::providers::{Answer, IsdFiles, NoWeather, WeatherProvider, distance_km};
use crate::retry::jittered_backoff;

/// The station list, relative to the base URL.
pub const HISTORY_PATH: &str = "pub/data/noaa/isd-history.csv";

/// `[weather.isd]` when it reads from a server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IsdArchiveConfig {
    /// `https://www.ncei.noaa.gov` or a mirror with the same layout.
    pub base_url: String,
    /// Where downloaded files are kept (and read from on later runs).
    pub cache: PathBuf,
    pub max_distance_km: f64,
    pub max_age_minutes: f64,
    pub timeout_s: f64,
    pub attempts: u32,
    pub backoff_s: f64,
}

/// A station of the list: id (USAF + WBAN), position, and the dates it reported.
#[derive(Debug, Clone, PartialEq)]
pub struct ListedStation {
    pub id: String,
    pub lat: f64,
    pub lon: f64,
    /// `YYYYMMDD`, inclusive.
    pub begin: u32,
    pub end: u32,
}

/// Why `isd-history.csv` gave no station list.
#[derive(Debug, thiserror::Error)]
pub enum HistoryError {
    /// Not CSV (a record the reader cannot read).
    #[error("isd-history.csv: {0}")]
    Csv(csv::Error),
    /// A column the list needs is not in the header.
    #[error("isd-history.csv: no {0} column")]
    MissingColumn(&'static str),
    #[error("isd-history.csv lists no station with a position")]
    NoStations,
}

/// Parses `isd-history.csv` ("USAF","WBAN","STATION NAME","CTRY","STATE","ICAO","LAT","LON",
/// "ELEV(M)","BEGIN","END"); stations without a position are skipped. A station listed at
/// (0, 0) is kept: moored buoys report from there (PIRATA's 0N 0E), and a file's own reports
/// give each station's position once it is read.
pub fn parse_history(text: &str) -> Result<Vec<ListedStation>, HistoryError> {
    let mut reader = csv::ReaderBuilder::new().flexible(true).from_reader(text.as_bytes());
    let header: Vec<String> = reader.headers().map_err(HistoryError::Csv)?.iter().map(str::to_string).collect();
    let index = |name: &'static str| header.iter().position(|h| h == name).ok_or(HistoryError::MissingColumn(name));
    let (usaf, wban, lat, lon, begin, end) =
        (index("USAF")?, index("WBAN")?, index("LAT")?, index("LON")?, index("BEGIN")?, index("END")?);
    let mut stations = Vec::new();
    for record in reader.records() {
        let record = record.map_err(HistoryError::Csv)?;
        let field = |i: usize| record.get(i).map(str::trim).unwrap_or("");
        let (Ok(lat), Ok(lon)) = (field(lat).parse::<f64>(), field(lon).parse::<f64>()) else { continue };
        if !(lat.is_finite() && lon.is_finite()) {
            continue;
        }
        stations.push(ListedStation {
            id: format!("{}{}", field(usaf), field(wban)),
            lat,
            lon,
            begin: field(begin).parse().unwrap_or(0),
            end: field(end).parse().unwrap_or(u32::MAX),
        });
    }
    if stations.is_empty() {
        return Err(HistoryError::NoStations);
    }
    Ok(stations)
}

/// `YYYYMMDD` and the year of a Unix time.
fn date_of(unix_time: f64) -> (u32, i32) {
    let t = chrono::DateTime::from_timestamp(unix_time.floor() as i64, 0).unwrap_or_default();
    let (y, m, d) = (chrono::Datelike::year(&t), chrono::Datelike::month(&t), chrono::Datelike::day(&t));
    ((y.max(0) as u32) * 10_000 + m * 100 + d, y)
}

/// How many of the nearest active stations are tried for a place before giving up.
const CANDIDATES: usize = 3;

pub struct IsdArchive {
    config: IsdArchiveConfig,
    client: reqwest::Client,
    listed: tokio::sync::OnceCell<Vec<ListedStation>>,
    /// One download at a time: two workers needing the same file make one request.
    fetching: tokio::sync::Mutex<()>,
    /// The (station, year) files read into `loaded`.
    read: Mutex<HashSet<(String, i32)>>,
    reports: Mutex<BTreeMap<String, Vec<IsdReport>>>,
    loaded: RwLock<IsdFiles>,
}

impl IsdArchive {
    pub(crate) fn new(config: &IsdArchiveConfig) -> Result<IsdArchive, String> {
        std::fs::create_dir_all(&config.cache).map_err(|e| format!("ISD cache {}: {e}", config.cache.display()))?;
        let client = reqwest::Client::builder()
            .timeout(Duration::from_secs_f64(config.timeout_s))
            .user_agent(concat!("drivemeta/", env!("CARGO_PKG_VERSION")))
            .build()
            .map_err(|e| format!("cannot build the HTTP client: {e}"))?;
        Ok(IsdArchive {
            config: config.clone(),
            client,
            listed: tokio::sync::OnceCell::new(),
            fetching: tokio::sync::Mutex::new(()),
            read: Mutex::new(HashSet::new()),
            reports: Mutex::new(BTreeMap::new()),
            loaded: RwLock::new(IsdFiles::from_reports(
                BTreeMap::new(),
                config.max_distance_km,
                config.max_age_minutes,
            )),
        })
    }

    fn url(&self, path: &str) -> String {
        format!("{}/{path}", self.config.base_url.trim_end_matches('/'))
    }

    fn file(&self, station: &str, year: i32) -> PathBuf {
        self.config.cache.join(year.to_string()).join(format!("{station}.csv"))
    }

    /// Makes sure the files the readings need are downloaded and read. `points`: (lat, lon,
    /// unix time).
    pub async fn prepare(&self, points: &[(f64, f64, f64)]) -> Result<(), FetchError> {
        let listed = self.listed.get_or_try_init(|| self.station_list()).await?;
        let max_age_s = self.config.max_age_minutes * 60.0;
        // Per place and year: the candidate stations, nearest first.
        let mut wanted: BTreeMap<(i64, i64, i32), Vec<&ListedStation>> = BTreeMap::new();
        for &(lat, lon, time) in points {
            let (date, _) = date_of(time);
            let mut near: Vec<(&ListedStation, f64)> = listed
                .iter()
                .filter(|s| s.begin <= date && date <= s.end)
                .map(|s| (s, distance_km((lat, lon), (s.lat, s.lon))))
                .filter(|(_, km)| *km <= self.config.max_distance_km)
                .collect();
            near.sort_by(|a, b| a.1.total_cmp(&b.1));
            let stations: Vec<&ListedStation> = near.into_iter().take(CANDIDATES).map(|(s, _)| s).collect();
            // The last report may be from the year before (just after New Year).
            let years: BTreeSet<i32> = [date_of(time - max_age_s).1, date_of(time).1].into();
            for year in years {
                // Places to 0.01 degree: nearby frames share the candidates.
                let key = ((lat * 100.0).round() as i64, (lon * 100.0).round() as i64, year);
                wanted.entry(key).or_insert_with(|| stations.clone());
            }
        }
        let mut fresh = Vec::new();
        for ((_, _, year), stations) in wanted {
            for station in stations {
                match self.ensure_file(&station.id, year).await? {
                    Some(path) => {
                        fresh.push((station.id.clone(), year, path));
                        break;
                    }
                    None => continue, // no file for that year: the next nearest station
                }
            }
        }
        self.read_files(fresh)
    }

    /// Reads newly needed files into memory.
    fn read_files(&self, files: Vec<(String, i32, PathBuf)>) -> Result<(), FetchError> {
        let mut read = self.read.lock().expect("not poisoned");
        let mut changed = BTreeSet::new();
        for (station, year, path) in files {
            if read.contains(&(station.clone(), year)) {
                continue;
            }
            let text = std::fs::read_to_string(&path)
                .map_err(|e| FetchError::Transient(format!("{}: {e}", path.display())))?;
            let parsed = isd::parse_csv(&text).map_err(|e| FetchError::Refused(format!("{}: {e}", path.display())))?;
            let mut reports = self.reports.lock().expect("not poisoned");
            for report in parsed {
                changed.insert(report.station.clone());
                reports.entry(report.station.clone()).or_default().push(report);
            }
            read.insert((station, year));
        }
        // Only the stations that got reports are rebuilt.
        let mut reports = self.reports.lock().expect("not poisoned");
        let mut loaded = self.loaded.write().expect("not poisoned");
        for id in changed {
            loaded.set_station(&id, reports.get_mut(&id).expect("just added"));
        }
        Ok(())
    }

    /// The station list: from the cache, else downloaded (and kept).
    async fn station_list(&self) -> Result<Vec<ListedStation>, FetchError> {
        let path = self.config.cache.join("isd-history.csv");
        if !path.exists() {
            let _guard = self.fetching.lock().await;
            if !path.exists() {
                let text = self
                    .download(HISTORY_PATH, |text| parse_history(text).map(|_| ()).map_err(|e| e.to_string()))
                    .await?
                    .ok_or_else(|| FetchError::Refused(format!("{}: not found (404)", self.url(HISTORY_PATH))))?;
                store(&path, &text)?;
            }
        }
        let text =
            std::fs::read_to_string(&path).map_err(|e| FetchError::Transient(format!("{}: {e}", path.display())))?;
        parse_history(&text).map_err(|e| FetchError::Refused(format!("{}: {e}", path.display())))
    }

    /// The cached file of a station-year, downloading it first if needed; `None` when the
    /// archive has none (remembered in a `.missing` marker).
    async fn ensure_file(&self, station: &str, year: i32) -> Result<Option<PathBuf>, FetchError> {
        let path = self.file(station, year);
        let missing = path.with_extension("missing");
        if path.exists() {
            return Ok(Some(path));
        }
        if missing.exists() {
            return Ok(None);
        }
        let _guard = self.fetching.lock().await;
        if path.exists() {
            return Ok(Some(path));
        }
        let relative = format!("data/global-hourly/access/{year}/{station}.csv");
        match self.download(&relative, |text| isd::parse_csv(text).map(|_| ()).map_err(|e| e.to_string())).await? {
            Some(text) => {
                store(&path, &text)?;
                Ok(Some(path))
            }
            None => {
                // The current year's files grow and appear during the year: only past years
                // are remembered as missing.
                let this_year = chrono::Datelike::year(&chrono::Utc::now());
                if year < this_year {
                    store(&missing, "")?;
                }
                Ok(None)
            }
        }
    }

    /// GETs `relative`; `Ok(None)` on 404. A body is accepted only if `valid` says so.
    async fn download(
        &self,
        relative: &str,
        valid: impl Fn(&str) -> Result<(), String>,
    ) -> Result<Option<String>, FetchError> {
        let url = self.url(relative);
        let mut attempt = 0;
        loop {
            attempt += 1;
            let retry = |message: String| -> Result<(), FetchError> {
                if attempt >= self.config.attempts {
                    Err(FetchError::Transient(format!("ISD {url}: {message} (after {attempt} attempts)")))
                } else {
                    tracing::debug!("ISD {url}: {message}; retrying");
                    Ok(())
                }
            };
            match self.client.get(&url).send().await {
                Err(error) => {
                    let said = super::unanswered::unanswered(&error, error.is_timeout());
                    let message = said.told();
                    if !said.worth_retrying {
                        return Err(FetchError::Transient(format!("ISD {url}: {message}; not retried in this run")));
                    }
                    retry(message)?
                }
                Ok(response) => {
                    let status = response.status();
                    if status == reqwest::StatusCode::NOT_FOUND {
                        return Ok(None);
                    }
                    if status.is_server_error() || status == reqwest::StatusCode::TOO_MANY_REQUESTS {
                        retry(format!("HTTP {status}"))?;
                    } else if !status.is_success() {
                        return Err(FetchError::Refused(format!("ISD {url}: HTTP {status}")));
                    } else {
                        match response.text().await {
                            Err(error) => retry(format!("reading the body failed: {error}"))?,
                            Ok(text) => match valid(&text) {
                                Ok(()) => return Ok(Some(text)),
                                Err(problem) => retry(format!("malformed response ({problem})"))?,
                            },
                        }
                    }
                }
            }
            let base = Duration::from_secs_f64(self.config.backoff_s);
            // At most ten doublings.
            tokio::time::sleep(jittered_backoff(base, attempt, base.saturating_mul(1024))).await;
        }
    }
}

/// Writes a file whole: beside its name, then renamed.
fn store(path: &Path, text: &str) -> Result<(), FetchError> {
    let fail = |e: std::io::Error| FetchError::Transient(format!("{}: {e}", path.display()));
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(fail)?;
    }
    let partial = path.with_extension(format!("partial-{}", std::process::id()));
    std::fs::write(&partial, text).map_err(fail)?;
    std::fs::rename(&partial, path).map_err(fail)
}

impl WeatherProvider for IsdArchive {
    fn name(&self) -> &'static str {
        "isd"
    }

    fn weather_at(&self, lat: f64, lon: f64, unix_time: f64) -> Result<Answer, NoWeather> {
        self.loaded.read().expect("not poisoned").weather_at(lat, lon, unix_time)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn history_rows_become_stations() {
        let text = "\"USAF\",\"WBAN\",\"STATION NAME\",\"CTRY\",\"STATE\",\"ICAO\",\"LAT\",\"LON\",\"ELEV(M)\",\"BEGIN\",\"END\"\n\
                    \"725200\",\"94823\",\"PITTSBURGH INTL AIRPORT\",\"US\",\"PA\",\"KPIT\",\"+40.485\",\"-080.214\",\"+0366.7\",\"19420101\",\"20250831\"\n\
                    \"999999\",\"99999\",\"NOWHERE\",\"\",\"\",\"\",\"\",\"\",\"\",\"19000101\",\"19010101\"\n";
        let stations = parse_history(text).unwrap();
        assert_eq!(
            stations,
            vec![ListedStation {
                id: "72520094823".into(),
                lat: 40.485,
                lon: -80.214,
                begin: 19_420_101,
                end: 20_250_831
            }]
        );
        assert!(matches!(parse_history("a,b\n1,2\n"), Err(HistoryError::MissingColumn("USAF"))));
        let no_position = "\"USAF\",\"WBAN\",\"LAT\",\"LON\",\"BEGIN\",\"END\"\n\"1\",\"2\",\"\",\"\",\"3\",\"4\"\n";
        assert!(matches!(parse_history(no_position), Err(HistoryError::NoStations)));
    }

    #[test]
    fn dates_and_years() {
        assert_eq!(date_of(1_498_039_200.0), (20_170_621, 2017));
        // 2017-01-01T00:30Z: an hour's reports reach back into 2016.
        assert_eq!(date_of(1_483_230_600.0 - 3600.0).1, 2016);
    }
}
