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

/// One hour of a response as Dark Sky writes it, before the conversion to SI.
#[derive(serde::Deserialize)]
#[serde(rename_all = "camelCase")]
struct RawHour {
    time: i64,
    precip_intensity: Option<f64>,
    visibility: Option<f64>,
    uv_index: Option<f64>,
    temperature: Option<f64>,
    humidity: Option<f64>,
    cloud_cover: Option<f64>,
    wind_speed: Option<f64>,
    precip_type: Option<String>,
    precip_accumulation: Option<f64>,
}

/// A response in the shape Dark Sky writes, read straight into these fields: 0.42x the
/// instructions of building a `serde_json::Value` tree first, for the thousands of files a
/// cache holds (docs/performance.md, *Dark Sky responses read directly*). Anything else in
/// it (a field of another type, a repeated key, a missing one) fails this strict reading,
/// and [`parse`] reads the text again as a tree, which decides what such a response means
/// or names what is wrong with it.
#[derive(serde::Deserialize)]
struct RawResponse {
    latitude: f64,
    longitude: f64,
    flags: Option<RawFlags>,
    hourly: RawHourly,
}

#[derive(serde::Deserialize)]
struct RawFlags {
    units: Option<String>,
}

#[derive(serde::Deserialize)]
struct RawHourly {
    data: Vec<RawHour>,
}

impl RawHour {
    /// The hour in SI; values that are not finite are none.
    fn converted(&self, units: Units) -> HourlyWeather {
        let finite = |v: Option<f64>| v.filter(|v| v.is_finite());
        HourlyWeather {
            hour: self.time - self.time.rem_euclid(3600),
            precipitation_mm_h: finite(self.precip_intensity).map(|v| v * units.precipitation_to_mm),
            visibility_km: finite(self.visibility).map(|v| v * units.visibility_to_km),
            uv_index: finite(self.uv_index),
            temperature_c: finite(self.temperature).map(|t| if units.fahrenheit { (t - 32.0) * 5.0 / 9.0 } else { t }),
            humidity_pct: finite(self.humidity).map(|h| h * 100.0),
            cloud_cover_pct: finite(self.cloud_cover).map(|c| c * 100.0),
            wind_speed_m_s: finite(self.wind_speed).map(|w| w * units.wind_to_m_s),
            weather_code: None,
            precip_type: self.precip_type.as_deref().and_then(darksky_precip_type),
            snowfall_cm_h: finite(self.precip_accumulation).filter(|v| *v >= 0.0).map(|v| v * units.snow_to_cm),
            snow_depth_cm: None,
        }
    }
}

/// Parses one response.
pub fn parse(text: &str, origin: &str) -> Result<DarkSkyResponse, DarkSkyError> {
    if let Ok(raw) = serde_json::from_str::<RawResponse>(text)
        && let Some(units) = units(raw.flags.as_ref().and_then(|f| f.units.as_deref()).unwrap_or("si"))
    {
        let hours = raw.hourly.data.iter().map(|hour| hour.converted(units)).collect();
        return Ok(DarkSkyResponse { latitude: raw.latitude, longitude: raw.longitude, hours });
    }
    parse_tree(text, origin)
}

/// Parses one response through a `serde_json::Value` tree: any shape, and the error names
/// what is wrong.
fn parse_tree(text: &str, origin: &str) -> Result<DarkSkyResponse, DarkSkyError> {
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
        let get = |key: &str| number(hour, key);
        let raw = RawHour {
            time,
            precip_intensity: get("precipIntensity"),
            visibility: get("visibility"),
            uv_index: get("uvIndex"),
            temperature: get("temperature"),
            humidity: get("humidity"),
            cloud_cover: get("cloudCover"),
            wind_speed: get("windSpeed"),
            precip_type: hour.get("precipType").and_then(serde_json::Value::as_str).map(str::to_string),
            precip_accumulation: get("precipAccumulation"),
        };
        hours.push(raw.converted(units));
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
    fn the_direct_reading_agrees_with_the_tree() {
        // Each response read straight into its fields (the path the cache's files take) gives
        // what the tree gives; the odd shapes fall to the tree and give its answer, not an error.
        let mut texts = vec![
            r#"{"latitude":40.44,"longitude":-79.99,"flags":{"units":"si"},"hourly":{"data":[
                {"time":1483228800,"temperature":-2.5,"humidity":0.81,"cloudCover":0.5,"windSpeed":3.2,
                 "visibility":16.09,"precipIntensity":0.1,"uvIndex":0,"precipType":"snow","precipAccumulation":0.2},
                {"time":1483232401,"temperature":null,"summary":"Clear","ozone":301.2}]}}"#
                .to_string(),
            r#"{"latitude":1,"longitude":2,"flags":{"units":"us","sources":["a"]},"hourly":{"data":[{"time":-7}]}}"#
                .into(),
            r#"{"latitude":1,"longitude":2,"hourly":{"summary":"x","data":[]}}"#.into(),
            r#"{"latitude":1,"longitude":2,"flags":null,"hourly":{"data":[{"time":0,"precipType":null}]}}"#.into(),
            r#"{"latitude":1,"longitude":2,"flags":{"units":null},"hourly":{"data":[{"time":0}]}}"#.into(),
            // Shapes the direct reading refuses, which the tree reads.
            r#"{"latitude":1,"longitude":2,"hourly":{"data":[{"time":0,"visibility":"10"}]}}"#.into(),
            r#"{"latitude":1,"longitude":2,"hourly":{"data":[{"time":0,"precipType":7}]}}"#.into(),
            r#"{"latitude":1,"longitude":2,"flags":{"units":5},"hourly":{"data":[{"time":0,"windSpeed":3}]}}"#.into(),
            r#"{"latitude":1,"latitude":3,"longitude":2,"hourly":{"data":[{"time":0,"humidity":0.5}]}}"#.into(),
        ];
        texts.extend(super::super::shared_sample("darksky/darksky_forecast_sf_2016-06-02.json"));
        let mut read_directly = 0;
        for text in &texts {
            let direct = serde_json::from_str::<RawResponse>(text).is_ok();
            read_directly += usize::from(direct);
            assert_eq!(parse(text, "t").unwrap(), parse_tree(text, "t").unwrap(), "direct reading {direct}: {text}");
        }
        assert_eq!(read_directly, texts.len() - 4, "the plain responses are read directly");
        assert_eq!(parse(&texts[8], "t").unwrap().latitude, 3.0, "a repeated key: the last, as the tree reads it");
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
