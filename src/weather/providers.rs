//! Weather providers behind one trait: given a place and a time, the seven weather labels
//! (those the provider has). The offline ones load their files once and answer from memory:
//!
//! - [`DarkSkyCache`]: Dark Sky Time Machine responses (a folder of `.json` or a `.zip`, as
//!   Pit30M ships `darksky_api_cache.zip`); a frame takes the nearest response location within
//!   `max_distance_km`, values interpolated between its hours.
//! - [`IsdFiles`]: NOAA ISD global-hourly CSVs (a folder or files); a frame takes the nearest
//!   station within `max_distance_km`, each field from the last report at or before it,
//!   at most `max_age_minutes` old. The source of real visibility observations.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::HourlyWeather;
use super::attach::{Bracket, last_observation};
use super::darksky::{self, DarkSkyResponse};
use super::isd::{self, IsdReport};

/// The weather labels, in `labels` order.
pub const FIELDS: [&str; 7] = [
    "precipitation_mm_h",
    "visibility_km",
    "uv_index",
    "temperature_c",
    "humidity_pct",
    "cloud_cover_pct",
    "wind_speed_m_s",
];

/// Values for [`FIELDS`], in order.
pub type FieldValues = [Option<f64>; 7];

/// An hour's values in [`FIELDS`] order.
pub(crate) fn field_values(hour: &HourlyWeather) -> FieldValues {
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

/// Why a provider has no final answer yet at a place and time.
#[derive(Debug, Clone, PartialEq)]
pub enum Unsettled {
    /// Its data could not be had in this run (a request failed).
    Failed { reason: String, retryable: bool },
    /// Its source has not got the data yet (the archive's latest days): later runs ask again.
    Waiting(String),
}

/// Why a provider knows nothing at a place and time (the frame's fields stay NULL with it).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NoWeather {
    /// Its nearest place or station is farther than the configured distance, or it has none.
    #[error("{0}")]
    TooFar(String),
    /// Its nearest place or station has no value near the time.
    #[error("{0}")]
    NoReport(String),
    /// The data for the place was not fetched (its request failed or was not sent).
    #[error("{0}")]
    NotFetched(String),
}

/// A source of weather for places and times.
pub trait WeatherProvider: Send + Sync {
    /// The name recorded per field (`darksky`, `isd`).
    fn name(&self) -> &'static str;
    /// What the provider knows at this place and time; `Err` says why it knows nothing.
    fn weather_at(&self, lat: f64, lon: f64, unix_time: f64) -> Result<FieldValues, NoWeather>;
    /// Whether it ever has a value for field `f` (an index of [`FIELDS`]): Open-Meteo has no
    /// visibility or UV index.
    fn supplies(&self, _field: usize) -> bool {
        true
    }
    /// Where it lacks a value at this place and time: whether that is not final (asked
    /// only for fields it supplies and had no value for). Offline files are always final.
    fn unsettled_at(&self, _lat: f64, _lon: f64, _unix_time: f64) -> Option<Unsettled> {
        None
    }
}

/// Great-circle distance in km (haversine).
pub fn distance_km(a: (f64, f64), b: (f64, f64)) -> f64 {
    let (lat1, lat2) = (a.0.to_radians(), b.0.to_radians());
    let dlat = lat2 - lat1;
    let dlon = (b.1 - a.1).to_radians();
    let h = (dlat / 2.0).sin().powi(2) + lat1.cos() * lat2.cos() * (dlon / 2.0).sin().powi(2);
    2.0 * 6371.0 * h.sqrt().asin()
}

/// The files under `path` (itself if a file) whose names end with `extension`, sorted.
fn files(path: &Path, extension: &str) -> Result<Vec<PathBuf>, String> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let entries = std::fs::read_dir(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut found: Vec<PathBuf> = entries
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.is_file() && p.to_string_lossy().to_ascii_lowercase().ends_with(extension))
        .collect();
    found.sort();
    Ok(found)
}

/// `parse` over `files` on every core (a city's cache is thousands of small JSON files, read
/// before the first frame), results in the order of `files`; the first error wins.
fn parse_files_in_parallel<T: Send>(
    files: &[PathBuf],
    parse: impl Fn(&Path) -> Result<T, String> + Sync,
) -> Result<Vec<T>, String> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(files.len().max(1));
    let chunk = files.len().div_ceil(threads).max(1);
    std::thread::scope(|scope| {
        let parse = &parse;
        let workers: Vec<_> = files
            .chunks(chunk)
            .map(|chunk| scope.spawn(move || chunk.iter().map(|file| parse(file)).collect::<Result<Vec<T>, String>>()))
            .collect();
        let mut parsed = Vec::with_capacity(files.len());
        for worker in workers {
            parsed.extend(worker.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic))?);
        }
        Ok(parsed)
    })
}

/// One place's hourly series.
struct Place {
    lat: f64,
    lon: f64,
    hours: Vec<i64>,
    columns: [Vec<Option<f64>>; 7],
}

impl Place {
    fn from_hours(lat: f64, lon: f64, by_hour: BTreeMap<i64, HourlyWeather>) -> Place {
        let hours: Vec<i64> = by_hour.keys().copied().collect();
        let columns = std::array::from_fn(|f| by_hour.values().map(|h| field_values(h)[f]).collect());
        Place { lat, lon, hours, columns }
    }
}

/// A cell's position and its hours, merged from the responses of every day.
type MergedCell = (f64, f64, BTreeMap<i64, HourlyWeather>);

/// Dark Sky responses, merged per location.
pub struct DarkSkyCache {
    places: Vec<Place>,
    max_distance_km: f64,
}

impl DarkSkyCache {
    pub(crate) fn load(path: &Path, max_distance_km: f64) -> Result<DarkSkyCache, String> {
        let responses: Vec<DarkSkyResponse> = if path.is_file() && path.extension().is_some_and(|e| e == "zip") {
            darksky::read_zip(path).map_err(|e| e.to_string())?
        } else {
            parse_files_in_parallel(&files(path, ".json")?, |file| {
                let text = std::fs::read_to_string(file).map_err(|e| format!("{}: {e}", file.display()))?;
                darksky::parse(&text, &file.display().to_string()).map_err(|e| e.to_string())
            })?
        };
        if responses.is_empty() {
            return Err(format!("{}: no Dark Sky responses (.json) found", path.display()));
        }
        // Responses for the same cell (one per day) merge into one series.
        let mut merged: BTreeMap<(i64, i64), MergedCell> = BTreeMap::new();
        for response in responses {
            let key = ((response.latitude * 1e5).round() as i64, (response.longitude * 1e5).round() as i64);
            let entry = merged.entry(key).or_insert((response.latitude, response.longitude, BTreeMap::new()));
            for hour in response.hours {
                entry.2.insert(hour.hour, hour);
            }
        }
        let places = merged.into_values().map(|(lat, lon, hours)| Place::from_hours(lat, lon, hours)).collect();
        Ok(DarkSkyCache { places, max_distance_km })
    }
}

/// The item nearest `at` and its great-circle distance. The search ranks by a local
/// equirectangular distance (exact enough to rank points a few hundred km apart), and only the
/// winner's distance is computed exactly.
pub(crate) fn nearest<T>(items: &[T], at: (f64, f64), position: impl Fn(&T) -> (f64, f64)) -> Option<(&T, f64)> {
    let scale = at.0.to_radians().cos();
    let planar = |p: (f64, f64)| {
        let mut dlon = (p.1 - at.1).abs();
        if dlon > 180.0 {
            dlon = 360.0 - dlon; // across the antimeridian
        }
        (p.0 - at.0).powi(2) + (dlon * scale).powi(2)
    };
    let best = items.iter().min_by(|a, b| planar(position(a)).total_cmp(&planar(position(b))))?;
    Some((best, distance_km(at, position(best))))
}

impl WeatherProvider for DarkSkyCache {
    fn name(&self) -> &'static str {
        "darksky"
    }

    fn weather_at(&self, lat: f64, lon: f64, unix_time: f64) -> Result<FieldValues, NoWeather> {
        let (place, km) = nearest(&self.places, (lat, lon), |p| (p.lat, p.lon))
            .ok_or_else(|| NoWeather::TooFar("empty cache".into()))?;
        if km > self.max_distance_km {
            return Err(NoWeather::TooFar(format!(
                "nearest Dark Sky location is {km:.1} km away (max {} km)",
                self.max_distance_km
            )));
        }
        let bracket = Bracket::find(&place.hours, unix_time);
        let values: FieldValues = std::array::from_fn(|f| bracket.and_then(|b| b.interpolate(&place.columns[f])));
        if values.iter().all(Option::is_none) {
            return Err(NoWeather::NoReport("no Dark Sky hours around this time".into()));
        }
        Ok(values)
    }
}

/// One station's reports, sorted by time.
struct Station {
    id: String,
    lat: f64,
    lon: f64,
    times: Vec<i64>,
    columns: [Vec<Option<f64>>; 7],
}

/// NOAA ISD reports, grouped by station.
pub struct IsdFiles {
    stations: Vec<Station>,
    max_distance_km: f64,
    max_age_s: f64,
}

impl IsdFiles {
    pub(crate) fn load(path: &Path, max_distance_km: f64, max_age_minutes: f64) -> Result<IsdFiles, String> {
        let mut by_station: BTreeMap<String, Vec<IsdReport>> = BTreeMap::new();
        for file in files(path, ".csv")? {
            let text = std::fs::read_to_string(&file).map_err(|e| format!("{}: {e}", file.display()))?;
            for report in isd::parse_csv(&text).map_err(|e| format!("{}: {e}", file.display()))? {
                by_station.entry(report.station.clone()).or_default().push(report);
            }
        }
        let files = IsdFiles::from_reports(by_station, max_distance_km, max_age_minutes);
        if files.stations.is_empty() {
            return Err(format!("{}: no ISD observation reports with a station position", path.display()));
        }
        Ok(files)
    }

    /// Stations from their reports (any order; duplicates of a station's report time are kept
    /// once).
    pub fn from_reports(
        by_station: BTreeMap<String, Vec<IsdReport>>,
        max_distance_km: f64,
        max_age_minutes: f64,
    ) -> IsdFiles {
        let stations =
            by_station.into_iter().filter_map(|(id, mut reports)| Station::from_reports(id, &mut reports)).collect();
        IsdFiles { stations, max_distance_km, max_age_s: max_age_minutes * 60.0 }
    }

    /// Adds or replaces one station's series, keeping the stations in id order (the HTTP
    /// source, as its station-year files arrive).
    pub fn set_station(&mut self, id: &str, reports: &mut [IsdReport]) {
        let Some(station) = Station::from_reports(id.to_string(), reports) else { return };
        match self.stations.binary_search_by(|s| s.id.as_str().cmp(id)) {
            Ok(i) => self.stations[i] = station,
            Err(i) => self.stations.insert(i, station),
        }
    }
}

impl Station {
    /// A station's series from its reports (sorted here by time); `None` without a position.
    fn from_reports(id: String, reports: &mut [IsdReport]) -> Option<Station> {
        let (lat, lon) = reports.iter().find_map(|r| r.latitude.zip(r.longitude))?;
        reports.sort_by_key(|r| r.time);
        let columns = std::array::from_fn(|f| {
            reports
                .iter()
                .map(|r| {
                    [
                        r.precipitation_mm_h,
                        r.visibility_km,
                        None,
                        r.temperature_c,
                        r.humidity_pct,
                        r.cloud_cover_pct,
                        r.wind_speed_m_s,
                    ][f]
                })
                .collect()
        });
        Some(Station { id, lat, lon, times: reports.iter().map(|r| r.time).collect(), columns })
    }
}

impl WeatherProvider for IsdFiles {
    fn name(&self) -> &'static str {
        "isd"
    }

    fn weather_at(&self, lat: f64, lon: f64, unix_time: f64) -> Result<FieldValues, NoWeather> {
        let (station, km) = nearest(&self.stations, (lat, lon), |s| (s.lat, s.lon))
            .ok_or_else(|| NoWeather::TooFar("no ISD station with reports near the frame".into()))?;
        if km > self.max_distance_km {
            return Err(NoWeather::TooFar(format!(
                "nearest ISD station {} is {km:.1} km away (max {} km)",
                station.id, self.max_distance_km
            )));
        }
        let values: FieldValues =
            std::array::from_fn(|f| last_observation(&station.times, &station.columns[f], unix_time, self.max_age_s));
        if values.iter().all(Option::is_none) {
            return Err(NoWeather::NoReport(format!(
                "no report of station {} within {} minutes before",
                station.id,
                self.max_age_s / 60.0
            )));
        }
        Ok(values)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn haversine() {
        assert!(distance_km((40.0, -80.0), (40.0, -80.0)) < 1e-12);
        // One degree of latitude is about 111.2 km.
        assert!((distance_km((40.0, -80.0), (41.0, -80.0)) - 111.19).abs() < 0.05);
    }

    #[test]
    fn why_a_provider_knows_nothing_is_told_by_kind() {
        let place = Place::from_hours(40.44, -79.99, BTreeMap::new());
        let cache = DarkSkyCache { places: vec![place], max_distance_km: 10.0 };
        let far = cache.weather_at(41.44, -79.99, 0.0).unwrap_err();
        assert_eq!(far, NoWeather::TooFar("nearest Dark Sky location is 111.2 km away (max 10 km)".into()));
        let no_hours = cache.weather_at(40.44, -79.99, 0.0).unwrap_err();
        assert_eq!(no_hours, NoWeather::NoReport("no Dark Sky hours around this time".into()));
        let empty = DarkSkyCache { places: Vec::new(), max_distance_km: 10.0 };
        assert!(matches!(empty.weather_at(40.44, -79.99, 0.0), Err(NoWeather::TooFar(_))));
    }
}
