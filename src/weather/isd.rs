//! NOAA ISD global-hourly CSV (`/data/global-hourly/access/YEAR/STATION.csv`): one row per
//! report, the mandatory and additional data sections packed in comma-separated fields.
//!
//! Decoded: `TMP`/`DEW` (deg C x10, +9999 missing), `WND` (direction, quality, type, speed m/s
//! x10, quality; 9999 missing), `VIS` (metres, 999999 missing; US stations cap at 16,093 m),
//! `AA1`-`AA4` (precipitation: period hours, depth mm x10, condition, quality), `GF1` (total
//! sky cover in oktas), `GA1`-`GA6` (layer cover in oktas), `MW1`-`MW7` (manual present
//! weather, WMO code table 4677), `AW1`-`AW4` (automated present weather, WMO 4680), `AJ1`
//! (snow depth, cm) and `AL1`-`AL4` (snow accumulation: period hours, depth cm). A value whose
//! quality code is suspect or erroneous (2, 3, 6, 7) is dropped. Relative humidity comes from temperature and
//! dew point. Only observations are kept: synoptic (FM-12), routine METAR (FM-15) and special
//! METAR (FM-16) reports, not daily or monthly summaries (SOD, SOM, ...).

use std::collections::HashMap;

use crate::timescale::UtcNanos;

use super::conditions::CodeTable;
use super::relative_humidity_pct;

/// Report types that are single observations.
pub const OBSERVATION_TYPES: [&str; 4] = ["FM-12", "FM-15", "FM-16", "SY-MT"];

/// One decoded report.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct IsdReport {
    pub station: String,
    /// Unix seconds (UTC).
    pub time: i64,
    pub report_type: String,
    pub latitude: Option<f64>,
    pub longitude: Option<f64>,
    pub temperature_c: Option<f64>,
    pub dew_point_c: Option<f64>,
    pub humidity_pct: Option<f64>,
    pub wind_speed_m_s: Option<f64>,
    pub visibility_km: Option<f64>,
    /// Average rate over the shortest precipitation period reported, and that period.
    pub precipitation_mm_h: Option<f64>,
    pub precipitation_period_h: Option<f64>,
    pub cloud_cover_pct: Option<f64>,
    /// The most significant present-weather code of the report and its table: a manual
    /// `MW` group's (WMO 4677) where there is one, else an automated `AW` group's (WMO 4680).
    pub weather_code: Option<(u8, CodeTable)>,
    pub snow_depth_cm: Option<f64>,
    /// Average snowfall rate over the shortest `AL1`-`AL4` period reported (cm/h).
    pub snowfall_cm_h: Option<f64>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum IsdError {
    #[error("ISD CSV: {0}")]
    Format(String),
}

/// Quality codes that mark a value unusable (suspect or erroneous).
fn quality_ok(code: &str) -> bool {
    !matches!(code.trim(), "2" | "3" | "6" | "7")
}

/// A signed scaled value like `+0260` with its quality code, `missing` being the sentinel.
fn scaled(value: &str, quality: &str, missing: i64, scale: f64) -> Option<f64> {
    let raw: i64 = value.trim().trim_start_matches('+').parse().ok()?;
    (raw.abs() != missing && quality_ok(quality)).then(|| raw as f64 / scale)
}

/// `TMP`/`DEW`: "+0260,1" -> 26.0.
pub fn temperature(field: &str) -> Option<f64> {
    let (value, quality) = field.split_once(',')?;
    scaled(value, quality, 9999, 10.0)
}

/// `WND`: "050,1,N,0010,1" -> 1.0 m/s (type 9 or speed 9999 is missing; calm "C" is 0).
pub fn wind_speed(field: &str) -> Option<f64> {
    let parts: Vec<&str> = field.split(',').collect();
    let [_, _, kind, speed, quality] = parts.as_slice() else { return None };
    if *kind == "C" {
        return Some(0.0);
    }
    scaled(speed, quality, 9999, 10.0)
}

/// `VIS`: "025000,1,9,9" -> 25.0 km.
pub fn visibility(field: &str) -> Option<f64> {
    let parts: Vec<&str> = field.split(',').collect();
    let [distance, quality, ..] = parts.as_slice() else { return None };
    scaled(distance, quality, 999_999, 1000.0)
}

/// `AA1`: "01,0005,9,1" -> (0.5 mm over 1 h).
pub fn precipitation(field: &str) -> Option<(f64, f64)> {
    let parts: Vec<&str> = field.split(',').collect();
    let [period, depth, _condition, quality] = parts.as_slice() else { return None };
    let period: f64 = period.trim().parse().ok().filter(|p: &f64| *p > 0.0 && *p < 99.0)?;
    let depth = scaled(depth, quality, 9999, 10.0)?;
    Some((period, depth))
}

/// `MW1` / `AW1`: "51,1" -> 51 (a present-weather code, 00-99, with its quality code).
pub fn present_weather_code(field: &str) -> Option<u8> {
    let (code, quality) = field.split_once(',')?;
    let code = code.trim();
    (code.len() == 2 && quality_ok(quality)).then(|| code.parse::<u8>().ok()).flatten()
}

/// The most significant of a report's present-weather codes: the highest. Both WMO tables
/// are ordered so that a higher code reports weather that takes precedence (the Manual on
/// Codes asks an observer for the highest applicable one).
fn most_significant(codes: impl Iterator<Item = u8>) -> Option<u8> {
    codes.max()
}

/// `AJ1` snow depth: "0015,1,1,000000,9,9" -> 15 cm (depth, condition, quality, then the
/// water equivalent, unused; 9999 missing). A trace is a depth of 0000 (condition 2): 0 cm.
pub fn snow_depth(field: &str) -> Option<f64> {
    let parts: Vec<&str> = field.split(',').collect();
    let [depth, _condition, quality, ..] = parts.as_slice() else { return None };
    scaled(depth, quality, 9999, 1.0)
}

/// `AL1`-`AL4` snow accumulation: "06,003,9,1" -> (6 h, 3 cm). The period is 01-72 hours
/// (99 missing; 00 says nothing of a rate), the depth 000-500 cm, scaling factor 1 (999
/// missing). Not `AN1`: that is the day's or month's total (usually 24 or 744 hours, in
/// tenths of cm), no rate for an hour.
pub fn snow_accumulation(field: &str) -> Option<(f64, f64)> {
    let parts: Vec<&str> = field.split(',').collect();
    let [period, depth, _condition, quality] = parts.as_slice() else { return None };
    let period: f64 = period.trim().parse().ok().filter(|p: &f64| (1.0..=72.0).contains(p))?;
    let depth = scaled(depth, quality, 999, 1.0).filter(|d| (0.0..=500.0).contains(d))?;
    Some((period, depth))
}

/// Oktas (0-8) to percent; 9 (obscured) counts as overcast, 10 and 99 are unknown.
fn oktas_pct(code: &str) -> Option<f64> {
    match code.trim().parse::<u32>().ok()? {
        oktas @ 0..=8 => Some(f64::from(oktas) * 12.5),
        9 => Some(100.0),
        _ => None,
    }
}

/// `GF1` total coverage: "04,99,1,..." -> 50%.
pub fn total_cloud_cover(field: &str) -> Option<f64> {
    let parts: Vec<&str> = field.split(',').collect();
    let (coverage, quality) = (parts.first()?, parts.get(2).copied().unwrap_or("1"));
    if !quality_ok(quality) {
        return None;
    }
    oktas_pct(coverage)
}

/// `GA1`: layer coverage "07,1,+00600,1,99,9" -> 87.5%.
pub fn layer_cloud_cover(field: &str) -> Option<f64> {
    let parts: Vec<&str> = field.split(',').collect();
    let (coverage, quality) = (parts.first()?, parts.get(1).copied().unwrap_or("1"));
    if !quality_ok(quality) {
        return None;
    }
    oktas_pct(coverage)
}

/// Parses a global-hourly CSV (with its header), keeping observation reports only.
pub fn parse_csv(text: &str) -> Result<Vec<IsdReport>, IsdError> {
    let mut reader = csv::ReaderBuilder::new().flexible(true).from_reader(text.as_bytes());
    let header: Vec<String> =
        reader.headers().map_err(|e| IsdError::Format(e.to_string()))?.iter().map(str::to_string).collect();
    let column: HashMap<&str, usize> = header.iter().enumerate().map(|(i, h)| (h.as_str(), i)).collect();
    for required in ["STATION", "DATE", "REPORT_TYPE"] {
        if !column.contains_key(required) {
            return Err(IsdError::Format(format!("no {required} column (not a global-hourly file?)")));
        }
    }
    let mut reports = Vec::new();
    for (row, record) in reader.records().enumerate() {
        let record = record.map_err(|e| IsdError::Format(format!("row {}: {e}", row + 2)))?;
        let get = |name: &str| column.get(name).and_then(|&i| record.get(i)).map(str::trim).filter(|v| !v.is_empty());
        let report_type = get("REPORT_TYPE").unwrap_or_default().to_string();
        if !OBSERVATION_TYPES.contains(&report_type.as_str()) {
            continue;
        }
        let date = get("DATE").ok_or_else(|| IsdError::Format(format!("row {}: no DATE", row + 2)))?;
        let time = UtcNanos::parse_rfc3339(&format!("{date}Z"))
            .map_err(|e| IsdError::Format(format!("row {}: {e}", row + 2)))?
            .unix_floor_seconds();
        let temperature_c = get("TMP").and_then(temperature);
        let dew_point_c = get("DEW").and_then(temperature);
        // The shortest precipitation period among AA1-AA4 is the best hourly estimate.
        let precipitation = ["AA1", "AA2", "AA3", "AA4"]
            .iter()
            .filter_map(|name| get(name).and_then(precipitation))
            .min_by(|a, b| a.0.total_cmp(&b.0));
        let layers =
            ["GA1", "GA2", "GA3", "GA4", "GA5", "GA6"].iter().filter_map(|name| get(name).and_then(layer_cloud_cover));
        let cloud_cover_pct = get("GF1").and_then(total_cloud_cover).or_else(|| layers.reduce(f64::max));
        // A manual observer's report outranks the automated sensor's where a station has both.
        let manual = ["MW1", "MW2", "MW3", "MW4", "MW5", "MW6", "MW7"]
            .iter()
            .filter_map(|n| get(n).and_then(present_weather_code));
        let automated = ["AW1", "AW2", "AW3", "AW4"].iter().filter_map(|n| get(n).and_then(present_weather_code));
        let weather_code = most_significant(manual)
            .map(|code| (code, CodeTable::Wmo4677))
            .or_else(|| most_significant(automated).map(|code| (code, CodeTable::Wmo4680)));
        // The shortest snow-accumulation period among AL1-AL4 is the best hourly rate.
        let snowfall = ["AL1", "AL2", "AL3", "AL4"]
            .iter()
            .filter_map(|name| get(name).and_then(snow_accumulation))
            .min_by(|a, b| a.0.total_cmp(&b.0));
        reports.push(IsdReport {
            station: get("STATION").unwrap_or_default().to_string(),
            time,
            report_type,
            latitude: get("LATITUDE").and_then(|v| v.parse().ok()),
            longitude: get("LONGITUDE").and_then(|v| v.parse().ok()),
            temperature_c,
            dew_point_c,
            humidity_pct: temperature_c.zip(dew_point_c).map(|(t, d)| relative_humidity_pct(t, d)),
            wind_speed_m_s: get("WND").and_then(wind_speed),
            visibility_km: get("VIS").and_then(visibility),
            precipitation_mm_h: precipitation.map(|(period, depth)| depth / period),
            precipitation_period_h: precipitation.map(|(period, _)| period),
            cloud_cover_pct,
            weather_code,
            snow_depth_cm: get("AJ1").and_then(snow_depth),
            snowfall_cm_h: snowfall.map(|(period, depth)| depth / period),
        });
    }
    Ok(reports)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packed_fields_sentinels_and_quality() {
        assert_eq!(temperature("+0260,1"), Some(26.0));
        assert_eq!(temperature("-0015,5"), Some(-1.5));
        assert_eq!(temperature("+9999,9"), None);
        assert_eq!(temperature("+0260,3"), None, "erroneous");
        assert_eq!(temperature("+0260,7"), None, "suspect");
        assert_eq!(wind_speed("050,1,N,0010,1"), Some(1.0));
        assert_eq!(wind_speed("999,9,C,0000,1"), Some(0.0));
        assert_eq!(wind_speed("999,9,9,9999,9"), None);
        assert_eq!(visibility("025000,1,9,9"), Some(25.0));
        assert_eq!(visibility("016093,1,N,1"), Some(16.093));
        assert_eq!(visibility("999999,9,9,9"), None);
        assert_eq!(visibility("000100,2,9,9"), None);
        assert_eq!(precipitation("01,0005,9,1"), Some((1.0, 0.5)));
        assert_eq!(precipitation("24,0000,9,1"), Some((24.0, 0.0)));
        assert_eq!(precipitation("01,9999,9,9"), None);
        assert_eq!(total_cloud_cover("04,99,1,99,9,99,9,99999,9,99,9,99,9"), Some(50.0));
        assert_eq!(total_cloud_cover("99,99,9,99,9,99,9,99999,9,99,9,99,9"), None);
        assert_eq!(layer_cloud_cover("07,1,+00600,1,99,9"), Some(87.5));
    }

    #[test]
    fn real_singleton_excerpt() {
        let Some(text) = super::super::shared_sample("noaa_isd/global-hourly_94733099999_2019_excerpt.csv") else {
            return;
        };
        let reports = parse_csv(&text).unwrap();
        assert_eq!(reports.len(), 5);
        let first = &reports[0];
        assert_eq!(first.station, "94733099999");
        assert_eq!(first.time, 1_546_552_800); // 2019-01-03T22:00:00Z
        assert_eq!(first.report_type, "FM-12");
        assert_eq!((first.temperature_c, first.dew_point_c), (Some(26.0), Some(21.0)));
        assert!((first.humidity_pct.unwrap() - 74.0).abs() < 1.0);
        assert_eq!(first.wind_speed_m_s, Some(1.0));
        assert_eq!(first.visibility_km, Some(25.0));
        // AA1 "24,0000,9,1": nothing over 24 h.
        assert_eq!((first.precipitation_mm_h, first.precipitation_period_h), (Some(0.0), Some(24.0)));
        assert_eq!(first.cloud_cover_pct, Some(12.5));
        // 2019-01-05 22:00: fog (100 m visibility), AA1 "24,0004,3,1": 0.4 mm over 24 h
        // (condition code 3, quality 1: kept), overcast (GF1 08 oktas).
        assert_eq!(reports[3].visibility_km, Some(0.1));
        assert!((reports[3].precipitation_mm_h.unwrap() - 0.4 / 24.0).abs() < 1e-12);
        assert_eq!(reports[3].cloud_cover_pct, Some(100.0));
        // MW1: 01, 03, 02, 51 (continuous slight drizzle: the fog-thin visibility is drizzle's), 02.
        let codes: Vec<_> = reports.iter().map(|r| r.weather_code).collect();
        let manual = |code| Some((code, CodeTable::Wmo4677));
        assert_eq!(codes, [manual(1), manual(3), manual(2), manual(51), manual(2)]);
        assert!(reports.iter().all(|r| r.snow_depth_cm.is_none() && r.snowfall_cm_h.is_none()));
    }

    #[test]
    fn present_weather_and_snow_groups() {
        assert_eq!(present_weather_code("71,1"), Some(71));
        assert_eq!(present_weather_code("05,5"), Some(5));
        assert_eq!(present_weather_code("71,3"), None, "erroneous");
        assert_eq!(present_weather_code("7,1"), None, "two digits");
        assert_eq!(present_weather_code("xx,1"), None);
        assert_eq!(snow_depth("0015,1,1,000000,9,9"), Some(15.0));
        assert_eq!(snow_depth("9999,9,9,999999,9,9"), None);
        assert_eq!(snow_depth("0015,1,7,000000,9,9"), None, "suspect");
        assert_eq!(snow_accumulation("06,003,9,1"), Some((6.0, 3.0)));
        assert_eq!(snow_accumulation("99,999,9,9"), None);
        assert_eq!(snow_accumulation("00,003,9,1"), None, "no period, no rate");
        assert_eq!(snow_accumulation("06,003,9,3"), None, "erroneous");
        assert_eq!(snow_accumulation("06,501,9,1"), None, "above the documented maximum");
        // Several groups: the highest code; a manual one before any automated one.
        let header = "\"STATION\",\"DATE\",\"REPORT_TYPE\",\"LATITUDE\",\"LONGITUDE\",\"MW1\",\"MW2\",\"AW1\",\"AW2\",\"AJ1\",\"AL1\",\"AL2\"\n";
        let rows = [
            "\"1\",\"2019-01-01T00:00:00\",\"FM-15\",\"40\",\"-80\",\"10,1\",\"71,1\",\"95,1\",,\"0020,1,1,000000,9,9\",\"06,006,9,1\",\"01,002,9,1\"\n",
            "\"1\",\"2019-01-01T01:00:00\",\"FM-15\",\"40\",\"-80\",,,\"30,1\",\"72,1\",,,\n",
        ];
        let reports = parse_csv(&format!("{header}{}{}", rows[0], rows[1])).unwrap();
        assert_eq!(reports[0].weather_code, Some((71, CodeTable::Wmo4677)));
        assert_eq!((reports[0].snow_depth_cm, reports[0].snowfall_cm_h), (Some(20.0), Some(2.0)));
        assert_eq!(reports[1].weather_code, Some((72, CodeTable::Wmo4680)));
    }

    #[test]
    fn summaries_are_skipped_and_bad_files_named() {
        let text = "\"STATION\",\"DATE\",\"REPORT_TYPE\",\"TMP\"\n\"1\",\"2019-01-01T00:00:00\",\"SOD  \",\"+0100,1\"\n\"1\",\"2019-01-01T00:51:00\",\"FM-15\",\"+0100,1\"\n";
        let reports = parse_csv(text).unwrap();
        assert_eq!(reports.len(), 1);
        assert_eq!(reports[0].temperature_c, Some(10.0));
        assert!(parse_csv("a,b\n1,2\n").unwrap_err().to_string().contains("no STATION column"));
    }
}
