//! Dark Sky responses, as Pit30M caches them (`darksky_api_cache.zip`: one Time Machine JSON
//! per small grid cell and day): `hourly.data[]` with `time, precipIntensity, visibility,
//! uvIndex, temperature, humidity (0-1), cloudCover (0-1), windSpeed, precipType,
//! precipAccumulation`, in the units that `flags.units` names (`si`, `us`, `ca`, `uk2`; SI when
//! absent). Converted to SI, humidity and cloud cover to percent, the snowfall accumulation
//! (inches in `us`, centimetres in the others) to cm. `precipType` is `rain`, `snow` or
//! `sleet`, given only where something falls. `icon` is not read: Dark Sky derives it from
//! these same fields (and from the precipitation probability, which says what may fall, not
//! what does). Missing fields are `None`; a response of the wrong shape is an error naming
//! what is wrong.

use std::io::Read;
use std::path::Path;

use super::HourlyWeather;
use super::conditions::darksky_precip_type;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DarkSkyError {
    #[error("{origin}: not a Dark Sky response: {message}")]
    Shape { origin: String, message: String },
    #[error("{origin}: unsafe zip entry '{entry}' (its path leaves the archive); rejected")]
    UnsafeEntry { origin: String, entry: String },
    #[error("{origin}: {message}")]
    Io { origin: String, message: String },
}

/// Where a response was fetched for, and its hours.
#[derive(Debug, Clone, PartialEq)]
pub struct DarkSkyResponse {
    pub latitude: f64,
    pub longitude: f64,
    pub hours: Vec<HourlyWeather>,
}

#[derive(Debug, Clone, Copy)]
struct Units {
    /// Temperatures in Fahrenheit (else Celsius); the rest are factors to SI.
    fahrenheit: bool,
    wind_to_m_s: f64,
    visibility_to_km: f64,
    precipitation_to_mm: f64,
    snow_to_cm: f64,
}

fn units(name: &str) -> Option<Units> {
    const MPH: f64 = 0.447_04;
    const MILE_KM: f64 = 1.609_344;
    Some(match name {
        "si" => Units {
            fahrenheit: false,
            wind_to_m_s: 1.0,
            visibility_to_km: 1.0,
            precipitation_to_mm: 1.0,
            snow_to_cm: 1.0,
        },
        "ca" => Units { wind_to_m_s: 1.0 / 3.6, ..units("si")? },
        "uk2" => Units { wind_to_m_s: MPH, visibility_to_km: MILE_KM, ..units("si")? },
        "us" => Units {
            fahrenheit: true,
            wind_to_m_s: MPH,
            visibility_to_km: MILE_KM,
            precipitation_to_mm: 25.4,
            snow_to_cm: 2.54,
        },
        _ => return None,
    })
}

/// Parses one response.
pub fn parse(text: &str, origin: &str) -> Result<DarkSkyResponse, DarkSkyError> {
    let shape = |message: String| DarkSkyError::Shape { origin: origin.to_string(), message };
    let value: serde_json::Value = serde_json::from_str(text).map_err(|e| shape(format!("invalid JSON: {e}")))?;
    let number = |v: &serde_json::Value, key: &str| v.get(key).and_then(serde_json::Value::as_f64);
    let latitude = number(&value, "latitude").ok_or_else(|| shape("no latitude".into()))?;
    let longitude = number(&value, "longitude").ok_or_else(|| shape("no longitude".into()))?;
    let unit_name = value.pointer("/flags/units").and_then(serde_json::Value::as_str).unwrap_or("si");
    let units = units(unit_name).ok_or_else(|| shape(format!("unknown units '{unit_name}'")))?;
    let data = value
        .pointer("/hourly/data")
        .and_then(serde_json::Value::as_array)
        .ok_or_else(|| shape("no hourly.data array".into()))?;
    let mut hours = Vec::with_capacity(data.len());
    for (i, hour) in data.iter().enumerate() {
        let time = hour
            .get("time")
            .and_then(serde_json::Value::as_i64)
            .ok_or_else(|| shape(format!("hourly.data[{i}] has no integer time")))?;
        let get = |key: &str| number(hour, key).filter(|v| v.is_finite());
        hours.push(HourlyWeather {
            hour: time - time.rem_euclid(3600),
            precipitation_mm_h: get("precipIntensity").map(|v| v * units.precipitation_to_mm),
            visibility_km: get("visibility").map(|v| v * units.visibility_to_km),
            uv_index: get("uvIndex"),
            temperature_c: get("temperature").map(|t| if units.fahrenheit { (t - 32.0) * 5.0 / 9.0 } else { t }),
            humidity_pct: get("humidity").map(|h| h * 100.0),
            cloud_cover_pct: get("cloudCover").map(|c| c * 100.0),
            wind_speed_m_s: get("windSpeed").map(|w| w * units.wind_to_m_s),
            weather_code: None,
            precip_type: hour.get("precipType").and_then(serde_json::Value::as_str).and_then(darksky_precip_type),
            snowfall_cm_h: get("precipAccumulation").filter(|v| *v >= 0.0).map(|v| v * units.snow_to_cm),
            snow_depth_cm: None,
        });
    }
    Ok(DarkSkyResponse { latitude, longitude, hours })
}

/// Reads every `.json` response of a cache zip (entries whose path would escape are refused).
pub fn read_zip(path: &Path) -> Result<Vec<DarkSkyResponse>, DarkSkyError> {
    let origin = path.display().to_string();
    let io = |message: String| DarkSkyError::Io { origin: origin.clone(), message };
    let file = std::fs::File::open(path).map_err(|e| io(e.to_string()))?;
    let mut archive = zip::ZipArchive::new(file).map_err(|e| io(format!("not a readable zip: {e}")))?;
    let mut responses = Vec::new();
    for i in 0..archive.len() {
        let mut entry = archive.by_index(i).map_err(|e| io(e.to_string()))?;
        let name = entry.name().map_err(|e| io(format!("entry {i}: undecodable name: {e}")))?.into_owned();
        if entry.enclosed_name().is_none() {
            return Err(DarkSkyError::UnsafeEntry { origin, entry: name });
        }
        if entry.is_dir() || !name.ends_with(".json") {
            continue;
        }
        let mut text = String::new();
        entry.read_to_string(&mut text).map_err(|e| io(format!("{name}: {e}")))?;
        responses.push(parse(&text, &format!("{origin}:{name}"))?);
    }
    Ok(responses)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn si_response_with_missing_fields() {
        let text = r#"{"latitude":40.44,"longitude":-79.99,"flags":{"units":"si"},"hourly":{"data":[
            {"time":1483228800,"temperature":-2.5,"humidity":0.81,"cloudCover":0.5,"windSpeed":3.2,"visibility":16.09,"precipIntensity":0.1,"uvIndex":0},
            {"time":1483232400,"temperature":-3.0}]}}"#;
        let response = parse(text, "t").unwrap();
        assert_eq!(response.hours.len(), 2);
        let first = response.hours[0];
        assert_eq!(first.hour, 1_483_228_800);
        assert_eq!((first.humidity_pct, first.cloud_cover_pct), (Some(81.0), Some(50.0)));
        assert_eq!(first.visibility_km, Some(16.09));
        assert_eq!(response.hours[1].humidity_pct, None);
    }

    #[test]
    fn real_us_units_response_is_converted() {
        let Some(text) = super::super::shared_sample("darksky/darksky_forecast_sf_2016-06-02.json") else { return };
        let response = parse(&text, "darksky_forecast_sf_2016-06-02.json").unwrap();
        assert_eq!(response.hours.len(), 49);
        let first = response.hours[0];
        // 67.42 F, 8.38 mph, 9 miles, humidity 0.58, cloud cover 0.19.
        assert!((first.temperature_c.unwrap() - 19.678).abs() < 0.001);
        assert!((first.wind_speed_m_s.unwrap() - 3.746).abs() < 0.001);
        assert!((first.visibility_km.unwrap() - 14.484).abs() < 0.001);
        assert!(
            (first.humidity_pct.unwrap() - 58.0).abs() < 1e-9 && (first.cloud_cover_pct.unwrap() - 19.0).abs() < 1e-9
        );
        assert_eq!(first.hour, 1_464_912_000);
    }

    #[test]
    fn precipitation_type_and_snowfall_in_the_responses_units() {
        use crate::weather::conditions::PrecipType;
        let hours = r#""hourly":{"data":[
            {"time":1483228800,"precipIntensity":0.04,"precipType":"snow","precipAccumulation":0.5},
            {"time":1483232400,"precipIntensity":0.01,"precipType":"sleet"},
            {"time":1483236000,"precipIntensity":0.02,"precipType":"rain"},
            {"time":1483239600,"precipIntensity":0},
            {"time":1483243200,"precipIntensity":0.02,"precipType":"hail","precipAccumulation":-1}]}"#;
        let us = parse(&format!(r#"{{"latitude":1,"longitude":2,"flags":{{"units":"us"}},{hours}}}"#), "t").unwrap();
        let types: Vec<_> = us.hours.iter().map(|h| h.precip_type).collect();
        let (snow, sleet, rain) = (Some(PrecipType::Snow), Some(PrecipType::Sleet), Some(PrecipType::Rain));
        assert_eq!(types, [snow, sleet, rain, None, None], "a type Dark Sky does not document is not read");
        // 0.5 inches of snow in the hour; a negative accumulation is no value.
        let snowfall: Vec<_> = us.hours.iter().map(|h| h.snowfall_cm_h).collect();
        assert_eq!(snowfall, [Some(1.27), None, None, None, None]);
        for units in ["si", "ca", "uk2"] {
            let text = format!(r#"{{"latitude":1,"longitude":2,"flags":{{"units":"{units}"}},{hours}}}"#);
            assert_eq!(parse(&text, "t").unwrap().hours[0].snowfall_cm_h, Some(0.5), "{units}: centimetres");
        }
        assert!(us.hours.iter().all(|h| h.weather_code.is_none() && h.snow_depth_cm.is_none()));
    }

    #[test]
    fn wrong_shapes_are_named() {
        assert!(parse("[]", "t").unwrap_err().to_string().contains("no latitude"));
        let no_hours = r#"{"latitude":1,"longitude":2}"#;
        assert!(parse(no_hours, "t").unwrap_err().to_string().contains("no hourly.data array"));
        let bad_time = r#"{"latitude":1,"longitude":2,"hourly":{"data":[{"time":"noon"}]}}"#;
        assert!(parse(bad_time, "t").unwrap_err().to_string().contains("hourly.data[0] has no integer time"));
        assert!(parse("{", "t").unwrap_err().to_string().contains("invalid JSON"));
    }

    #[test]
    fn a_zip_entry_escaping_the_archive_is_rejected() {
        use std::io::Write;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cache.zip");
        let mut writer = zip::ZipWriter::new(std::fs::File::create(&path).unwrap());
        let options = zip::write::SimpleFileOptions::default();
        writer.start_file("40.44_-79.99/2017-01-01.json", options).unwrap();
        writer.write_all(br#"{"latitude":40.44,"longitude":-79.99,"hourly":{"data":[{"time":1483228800}]}}"#).unwrap();
        writer.start_file("../../etc/evil.json", options).unwrap();
        writer.write_all(b"{}").unwrap();
        writer.finish().unwrap();
        let error = read_zip(&path).unwrap_err();
        assert!(matches!(&error, DarkSkyError::UnsafeEntry { entry, .. } if entry == "../../etc/evil.json"), "{error}");
    }
}
