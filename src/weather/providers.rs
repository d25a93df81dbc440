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
use super::attach::{Bracket, last_observation, latest_report};
use super::conditions::{CodeTable, PrecipType, ROAD_LOOKBACK_H, RoadHour};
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

/// The road-surface hours a provider gives a frame: index k is the hour k hours before the
/// frame's (0: the frame's own), up to [`ROAD_LOOKBACK_H`].
pub const ROAD_HOURS: usize = ROAD_LOOKBACK_H as usize + 1;

/// What a provider says of the weather's kind at a place and time, besides [`FieldValues`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conditions {
    /// Its present-weather code and the code's table.
    pub weather_code: Option<(u8, CodeTable)>,
    /// Its own precipitation type where it gives one without a code (Dark Sky's `precipType`).
    pub precip_type: Option<PrecipType>,
    pub snowfall_cm_h: Option<f64>,
    pub snow_depth_cm: Option<f64>,
    /// The hours up to the frame's, for the road surface ([`ROAD_HOURS`]); an hour the
    /// provider has nothing for has every value `None`.
    pub road: [RoadHour; ROAD_HOURS],
}

impl Default for Conditions {
    fn default() -> Self {
        Conditions {
            weather_code: None,
            precip_type: None,
            snowfall_cm_h: None,
            snow_depth_cm: None,
            road: std::array::from_fn(|k| RoadHour { hours_before: k as u32, ..RoadHour::default() }),
        }
    }
}

impl Conditions {
    /// Whether it says anything of the frame's own time (the road hours aside).
    pub fn is_empty(&self) -> bool {
        self.weather_code.is_none()
            && self.precip_type.is_none()
            && self.snowfall_cm_h.is_none()
            && self.snow_depth_cm.is_none()
    }
}

/// Everything a provider knows at a place and time.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Answer {
    pub values: FieldValues,
    pub conditions: Conditions,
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
    fn weather_at(&self, lat: f64, lon: f64, unix_time: f64) -> Result<Answer, NoWeather>;
    /// Whether it ever has a value for field `f` (an index of [`FIELDS`]): Open-Meteo has no
    /// visibility or UV index.
    fn supplies(&self, _field: usize) -> bool {
        true
    }
    /// Whether it ever gives [`Conditions`] (a present-weather code or type, snow, the road
    /// hours).
    fn supplies_conditions(&self) -> bool {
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
    precip_types: Vec<Option<PrecipType>>,
    snowfall_cm_h: Vec<Option<f64>>,
}

impl Place {
    fn from_hours(lat: f64, lon: f64, by_hour: BTreeMap<i64, HourlyWeather>) -> Place {
        let hours: Vec<i64> = by_hour.keys().copied().collect();
        let columns = std::array::from_fn(|f| by_hour.values().map(|h| field_values(h)[f]).collect());
        let precip_types = by_hour.values().map(|h| h.precip_type).collect();
        let snowfall_cm_h = by_hour.values().map(|h| h.snowfall_cm_h).collect();
        Place { lat, lon, hours, columns, precip_types, snowfall_cm_h }
    }

    /// The road hours before `time`: Dark Sky's hourly points are instants at the start of
    /// each hour, so hour k is the point k hours before the frame's hour's start. `bracket`
    /// is `time`'s in the hours; the points before it are searched from there, which are
    /// those hours where the series has no gap.
    fn road_hours(&self, time: f64, bracket: Bracket) -> [RoadHour; ROAD_HOURS] {
        const PRECIPITATION: usize = 0;
        const TEMPERATURE: usize = 3;
        let frame_hour = (time / 3600.0).floor() as i64 * 3600;
        let last = bracket.at_or_before();
        std::array::from_fn(|k| {
            let mut hour = RoadHour { hours_before: k as u32, ..RoadHour::default() };
            let wanted = frame_hour - k as i64 * 3600;
            // The point of hour k is at most k + (hours between it and `last`) places back.
            let first = last.saturating_sub(k + 1);
            let index = (first..=last).rev().find(|&i| self.hours[i] <= wanted).filter(|&i| self.hours[i] == wanted);
            if let Some(i) = index {
                hour.precipitation_mm_h = self.columns[PRECIPITATION][i];
                hour.temperature_c = self.columns[TEMPERATURE][i];
                hour.precip_type = self.precip_types[i];
            }
            hour
        })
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
    pub fn load(path: &Path, max_distance_km: f64) -> Result<DarkSkyCache, String> {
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

    fn weather_at(&self, lat: f64, lon: f64, unix_time: f64) -> Result<Answer, NoWeather> {
        let (place, km) = nearest(&self.places, (lat, lon), |p| (p.lat, p.lon))
            .ok_or_else(|| NoWeather::TooFar("empty cache".into()))?;
        if km > self.max_distance_km {
            return Err(NoWeather::TooFar(format!(
                "nearest Dark Sky location is {km:.1} km away (max {} km)",
                self.max_distance_km
            )));
        }
        let no_hours = || NoWeather::NoReport("no Dark Sky hours around this time".into());
        let bracket = Bracket::find(&place.hours, unix_time).ok_or_else(no_hours)?;
        let values: FieldValues = std::array::from_fn(|f| bracket.interpolate(&place.columns[f]));
        if values.iter().all(Option::is_none) {
            return Err(no_hours());
        }
        let nearest = bracket.nearest();
        let conditions = Conditions {
            // Dark Sky sets precipType only where precipIntensity > 0: an hour without it
            // but with an intensity of 0 has nothing falling.
            precip_type: place.precip_types[nearest]
                .or_else(|| (place.columns[0][nearest] == Some(0.0)).then_some(PrecipType::None)),
            snowfall_cm_h: bracket.interpolate(&place.snowfall_cm_h),
            road: place.road_hours(unix_time, bracket),
            ..Conditions::default()
        };
        Ok(Answer { values, conditions })
    }
}

/// One station's reports, sorted by time.
struct Station {
    id: String,
    lat: f64,
    lon: f64,
    times: Vec<i64>,
    columns: [Vec<Option<f64>>; 7],
    weather_codes: Vec<Option<(u8, CodeTable)>>,
    snowfall_cm_h: Vec<Option<f64>>,
    snow_depth_cm: Vec<Option<f64>>,
}

/// How long a station's snow depth holds: most stations report it once a day (the 06 or 12
/// UTC synoptic report), and it changes slowly.
const SNOW_DEPTH_HOLDS_S: f64 = 86_400.0;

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
        Some(Station {
            id,
            lat,
            lon,
            times: reports.iter().map(|r| r.time).collect(),
            columns,
            weather_codes: reports.iter().map(|r| r.weather_code).collect(),
            snowfall_cm_h: reports.iter().map(|r| r.snowfall_cm_h).collect(),
            snow_depth_cm: reports.iter().map(|r| r.snow_depth_cm).collect(),
        })
    }

    /// What the station says of the weather's kind at `time`. A present-weather code is the
    /// latest report's only (an older report's "rain" does not hold through a newer report
    /// without a group); snowfall holds like the other fields, snow depth for a day.
    fn conditions_at(&self, time: f64, max_age_s: f64) -> Conditions {
        const PRECIPITATION: usize = 0;
        const TEMPERATURE: usize = 3;
        let road: [RoadHour; ROAD_HOURS] = std::array::from_fn(|k| {
            // Hour k: the reports of the hour that ends k hours before the frame.
            let end = time - k as f64 * 3600.0;
            let code = latest_report(&self.times, &self.weather_codes, end, 3600.0);
            RoadHour {
                hours_before: k as u32,
                precipitation_mm_h: last_observation(&self.times, &self.columns[PRECIPITATION], end, 3600.0),
                precip_type: code.and_then(|(code, table)| table.decode(code)?.precip),
                temperature_c: last_observation(&self.times, &self.columns[TEMPERATURE], end, max_age_s),
                snow_depth_cm: last_observation(&self.times, &self.snow_depth_cm, end, SNOW_DEPTH_HOLDS_S),
            }
        });
        Conditions {
            weather_code: latest_report(&self.times, &self.weather_codes, time, max_age_s),
            precip_type: None,
            snowfall_cm_h: last_observation(&self.times, &self.snowfall_cm_h, time, max_age_s),
            // The road's hour 0 is read at the frame's time too.
            snow_depth_cm: road[0].snow_depth_cm,
            road,
        }
    }
}

impl WeatherProvider for IsdFiles {
    fn name(&self) -> &'static str {
        "isd"
    }

    fn weather_at(&self, lat: f64, lon: f64, unix_time: f64) -> Result<Answer, NoWeather> {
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
        let conditions = station.conditions_at(unix_time, self.max_age_s);
        if values.iter().all(Option::is_none) && conditions.is_empty() {
            return Err(NoWeather::NoReport(format!(
                "no report of station {} within {} minutes before",
                station.id,
                self.max_age_s / 60.0
            )));
        }
        Ok(Answer { values, conditions })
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

    use crate::weather::conditions::{self, Condition, ConditionInputs, RoadSurface};

    const JAN_1_2019: i64 = 1_546_300_800;

    /// One station's hourly METARs (FM-15 at :51 past each hour from 2019-01-01 00 UTC): per
    /// hour `(TMP, AA1, MW1, AJ1)` as ISD writes them, "" for an absent group.
    fn isd_station(hours: &[(&str, &str, &str, &str)]) -> IsdFiles {
        let mut text = String::from(
            "\"STATION\",\"DATE\",\"REPORT_TYPE\",\"LATITUDE\",\"LONGITUDE\",\"TMP\",\"AA1\",\"MW1\",\"AJ1\"\n",
        );
        for (h, (tmp, aa1, mw1, aj1)) in hours.iter().enumerate() {
            let time = chrono::DateTime::from_timestamp(JAN_1_2019 + h as i64 * 3600 + 51 * 60, 0).unwrap();
            let date = time.format("%Y-%m-%dT%H:%M:%S");
            text.push_str(&format!(
                "\"72520\",\"{date}\",\"FM-15\",\"40.35\",\"-79.92\",\"{tmp}\",\"{aa1}\",\"{mw1}\",\"{aj1}\"\n"
            ));
        }
        let reports = isd::parse_csv(&text).unwrap();
        assert_eq!(reports.len(), hours.len());
        IsdFiles::from_reports(BTreeMap::from([("72520".to_string(), reports)]), 30.0, 90.0)
    }

    /// A frame at :55 past hour `h`.
    fn at(h: usize) -> f64 {
        (JAN_1_2019 + h as i64 * 3600 + 55 * 60) as f64
    }

    fn condition_of(answer: &Answer) -> Option<Condition> {
        conditions::condition(&ConditionInputs {
            present: answer.conditions.weather_code.and_then(|(code, table)| table.decode(code)),
            precip_type: answer.conditions.precip_type,
            precipitation_mm_h: answer.values[0],
            cloud_cover_pct: answer.values[5],
            visibility_km: answer.values[1],
        })
    }

    #[test]
    fn isd_snow_sleet_fog_and_thunderstorm_hours() {
        let dry = "01,0000,9,1";
        let station = isd_station(&[
            ("-0050,1", "01,0010,9,1", "71,1", "0012,1,1,000000,9,9"),
            ("-0010,1", "01,0008,9,1", "79,1", ""),
            ("+0020,1", dry, "45,1", ""),
            ("+0220,1", "01,0120,9,1", "95,1", ""),
            ("+0200,1", dry, "", ""),
        ]);
        let answers: Vec<Answer> = (0..5).map(|h| station.weather_at(40.35, -79.92, at(h)).unwrap()).collect();
        let codes: Vec<_> = answers.iter().map(|a| a.conditions.weather_code.map(|(code, _)| code)).collect();
        assert_eq!(codes, [Some(71), Some(79), Some(45), Some(95), None]);
        assert!(answers[..4].iter().all(|a| a.conditions.weather_code.unwrap().1 == CodeTable::Wmo4677));
        let classes: Vec<_> = answers.iter().map(condition_of).collect();
        // The last hour: no code, nothing measured, no cloud cover: no class.
        let expected =
            [Some(Condition::Snow), Some(Condition::Sleet), Some(Condition::Fog), Some(Condition::Thunderstorm), None];
        assert_eq!(classes, expected);
        // The snow depth holds for a day after its report (synoptic stations give it daily).
        assert_eq!(answers[4].conditions.snow_depth_cm, Some(12.0));
        let day_later = station.weather_at(40.35, -79.92, at(0) + 86_400.0 - 60.0);
        assert!(day_later.is_err(), "no report within 90 minutes: the station knows nothing then");
    }

    /// The road at :55 past each hour of `station`'s series.
    fn road_by_hour(station: &IsdFiles, hours: usize) -> Vec<Option<RoadSurface>> {
        (0..hours)
            .map(|h| conditions::road_surface(&station.weather_at(40.35, -79.92, at(h)).unwrap().conditions.road))
            .collect()
    }

    #[test]
    fn isd_road_after_rain_at_15_c_dries_in_three_hours() {
        let rain = ("+0150,1", "01,0020,9,1", "61,1", "");
        let dry = ("+0150,1", "01,0000,9,1", "", "");
        let station = isd_station(&[rain, rain, dry, dry, dry, dry, dry, dry]);
        use RoadSurface::{Dry, Wet};
        // Rain in hours 0 and 1; wet up to three hours after the last (hour 4), then dry.
        assert_eq!(road_by_hour(&station, 8), [Wet, Wet, Wet, Wet, Wet, Dry, Dry, Dry].map(Some));
    }

    #[test]
    fn isd_road_under_snow_at_minus_5_c_for_days_and_after_freezing_rain() {
        // Snow falls for three hours, then three days dry at -5 C, the depth reported daily
        // at 12 UTC (as synoptic stations do).
        let mut hours = vec![("-0050,1", "01,0010,9,1", "71,1", "0002,1,1,000000,9,9"); 3];
        for h in 3..72 {
            let depth = if h % 24 == 12 { "0015,1,1,000000,9,9" } else { "" };
            hours.push(("-0050,1", "01,0000,9,1", "", depth));
        }
        let station = isd_station(&hours);
        assert!(road_by_hour(&station, 72).iter().all(|r| *r == Some(RoadSurface::Snow)));
        // Freezing rain for two hours at -1 C: ice then, and for three hours after.
        let freezing = ("-0010,1", "01,0005,9,1", "66,1", "");
        let dry = ("-0010,1", "01,0000,9,1", "", "");
        let station = isd_station(&[freezing, freezing, dry, dry, dry, dry, dry]);
        use RoadSurface::{Dry, Ice};
        assert_eq!(road_by_hour(&station, 7), [Ice, Ice, Ice, Ice, Ice, Dry, Dry].map(Some));
    }

    /// A Dark Sky place with hourly points from 2019-01-01 00 UTC: (precipIntensity mm/h,
    /// precipType, temperature).
    fn darksky_place(hours: &[(f64, Option<PrecipType>, f64)]) -> DarkSkyCache {
        let by_hour = hours
            .iter()
            .enumerate()
            .map(|(h, &(mm_h, precip_type, temperature))| {
                let hour = JAN_1_2019 + h as i64 * 3600;
                let weather = HourlyWeather {
                    hour,
                    precipitation_mm_h: Some(mm_h),
                    temperature_c: Some(temperature),
                    cloud_cover_pct: Some(100.0),
                    visibility_km: Some(if mm_h > 0.0 { 3.0 } else { 16.0 }),
                    precip_type,
                    ..HourlyWeather::default()
                };
                (hour, weather)
            })
            .collect();
        DarkSkyCache { places: vec![Place::from_hours(40.44, -79.99, by_hour)], max_distance_km: 10.0 }
    }

    #[test]
    fn darksky_types_by_the_nearest_hour_and_the_road_from_its_hours() {
        let (snow, sleet, rain) = (Some(PrecipType::Snow), Some(PrecipType::Sleet), Some(PrecipType::Rain));
        let cache = darksky_place(&[
            (1.2, snow, -5.0),
            (0.6, sleet, -1.0),
            (2.0, rain, 15.0),
            (0.0, None, 15.0),
            (0.0, None, 15.0),
            (0.0, None, 15.0),
            (0.0, None, 15.0),
            (0.0, None, 15.0),
            (0.0, None, 15.0),
        ]);
        let answer = |seconds: f64| cache.weather_at(40.44, -79.99, JAN_1_2019 as f64 + seconds).unwrap();
        // The type of the nearest hourly point: not interpolated.
        assert_eq!(answer(1200.0).conditions.precip_type, snow);
        assert_eq!(answer(2400.0).conditions.precip_type, sleet);
        assert_eq!(condition_of(&answer(2400.0)), Some(Condition::Sleet));
        assert_eq!(condition_of(&answer(7200.0)), Some(Condition::Rain));
        // An hour with an intensity of 0 and no type: nothing falls.
        assert_eq!(answer(3.0 * 3600.0).conditions.precip_type, Some(PrecipType::None));
        assert_eq!(condition_of(&answer(3.0 * 3600.0)), Some(Condition::Overcast));
        // The road: snow while snowing at -5 C; rain at 02 wets it until 05, then it dries.
        let road = |h: i64| conditions::road_surface(&answer(h as f64 * 3600.0 + 1800.0).conditions.road);
        use RoadSurface::{Dry, Snow, Wet};
        let roads: Vec<_> = (0..8).map(road).collect();
        // 01: sleet falling now at -1 C is snow on the road.
        assert_eq!(roads, [Snow, Snow, Wet, Wet, Wet, Wet, Dry, Dry].map(Some));
    }
}
