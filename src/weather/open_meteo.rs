//! Open-Meteo historical archive (`/v1/archive`) responses and the request arithmetic.
//!
//! Requests use `timezone=GMT&timeformat=unixtime&wind_speed_unit=ms` and a pinned `models=`;
//! with several comma-separated coordinates the response is a JSON array, one object per
//! location, each with column-oriented `hourly` arrays (`time` plus one array per variable,
//! `null` where missing). Responses in the default format (local ISO times with
//! `utc_offset_seconds`) are read too. Every array must have the length of `time`: a
//! response that does not is refused whole, never stored in part.
//!
//! Units: every variable's unit is read from the response's `hourly_units` and converted
//! exactly to the unit its label documents (km/h, mph and knots to m/s, °F to °C, inches to
//! mm, snowfall in inches to cm, snow depth in metres or feet to cm); `weather_code` must be a
//! whole WMO 4677 code (0-99); a variable without a stated unit, or in a unit drivemeta does not know, refuses the
//! response ([`OpenMeteoError::Unusable`]), so a value in the wrong unit is never stored.
//! Times must fall on whole UTC hours (a local-time response with a half-hour offset, such as
//! +09:30, does not): the cache holds hours by their start.

use super::HourlyWeather;
use super::conditions::CodeTable;

/// The hourly variables drivemeta asks for, and the label each fills.
pub const VARIABLES: [&str; 6] =
    ["temperature_2m", "relative_humidity_2m", "precipitation", "cloud_cover", "wind_speed_10m", "shortwave_radiation"];

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum OpenMeteoError {
    #[error("Open-Meteo refused the request: {0}")]
    Refused(String),
    #[error("Open-Meteo response is malformed: {0}")]
    Malformed(String),
    /// Well formed, but drivemeta cannot use it as it is (a unit it cannot convert, hours
    /// off the UTC hour): asking again gets the same answer.
    #[error("Open-Meteo response cannot be used: {0}")]
    Unusable(String),
}

/// How a variable's values become the label's unit: `value * scale + offset`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Conversion {
    scale: f64,
    offset: f64,
}

const SAME: Conversion = Conversion { scale: 1.0, offset: 0.0 };

/// The unit each requested variable is stored in, and the units Open-Meteo may send it in
/// (its `*_unit` request parameters), with their exact conversion.
fn conversion(variable: &str, unit: &str) -> Result<Conversion, String> {
    let (stored, known): (&str, &[(&str, Conversion)]) = match variable {
        "temperature_2m" => ("°C", &[("°C", SAME), ("°F", Conversion { scale: 5.0 / 9.0, offset: -32.0 * 5.0 / 9.0 })]),
        "relative_humidity_2m" | "cloud_cover" => ("%", &[("%", SAME)]),
        "precipitation" => ("mm", &[("mm", SAME), ("inch", Conversion { scale: 25.4, offset: 0.0 })]),
        "wind_speed_10m" => (
            "m/s",
            &[
                ("m/s", SAME),
                ("km/h", Conversion { scale: 1.0 / 3.6, offset: 0.0 }),
                // International mile (1609.344 m) and nautical mile (1852 m) per hour.
                ("mp/h", Conversion { scale: 0.447_04, offset: 0.0 }),
                ("mph", Conversion { scale: 0.447_04, offset: 0.0 }),
                ("kn", Conversion { scale: 1852.0 / 3600.0, offset: 0.0 }),
            ],
        ),
        "shortwave_radiation" => ("W/m²", &[("W/m²", SAME), ("W/m2", SAME)]),
        // WMO 4677 codes, whole numbers 0-99 (checked where they are read).
        "weather_code" => ("wmo code", &[("wmo code", SAME)]),
        // Snowfall over the preceding hour, stored in cm (`precipitation_unit=inch` makes it inches).
        "snowfall" => ("cm", &[("cm", SAME), ("inch", Conversion { scale: 2.54, offset: 0.0 })]),
        // Snow on the ground, asked in metres, stored in cm (`precipitation_unit=inch`: feet).
        "snow_depth" => {
            ("m", &[("m", Conversion { scale: 100.0, offset: 0.0 }), ("ft", Conversion { scale: 30.48, offset: 0.0 })])
        }
        _ => return Ok(SAME),
    };
    known.iter().find(|(name, _)| *name == unit).map(|(_, c)| *c).ok_or_else(|| {
        format!("hourly.{variable} is in '{unit}', which drivemeta cannot convert to {stored} (it asks for {stored})")
    })
}

/// One location's hours.
#[derive(Debug, Clone, PartialEq)]
pub struct LocationSeries {
    pub latitude: f64,
    pub longitude: f64,
    pub hours: Vec<HourlyWeather>,
    /// `shortwave_radiation` (W/m2) per hour, when asked for.
    pub shortwave_w_m2: Vec<Option<f64>>,
}

/// Which limit a 429 names, from its reason text.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RateLimit {
    Minutely,
    Hourly,
    Daily,
    Unknown,
}

pub fn classify_rate_limit(reason: &str) -> RateLimit {
    let reason = reason.to_ascii_lowercase();
    if reason.contains("minut") {
        RateLimit::Minutely
    } else if reason.contains("hour") {
        RateLimit::Hourly
    } else if reason.contains("daily") || reason.contains("day") {
        RateLimit::Daily
    } else {
        RateLimit::Unknown
    }
}

/// A `Retry-After` header's wait in seconds: a number of seconds, or an HTTP date (then the
/// time from `now_unix` until it, never negative). `None` when it is neither.
pub fn retry_after_s(header: &str, now_unix: f64) -> Option<f64> {
    let header = header.trim();
    if let Ok(seconds) = header.parse::<f64>() {
        return (seconds.is_finite() && seconds >= 0.0).then_some(seconds);
    }
    // IMF-fixdate ("Sun, 06 Nov 1994 08:49:37 GMT") is RFC 2822's form.
    let at = chrono::DateTime::parse_from_rfc2822(header).ok()?;
    Some((at.timestamp_micros() as f64 / 1e6 - now_unix).max(0.0))
}

/// The free tier's weight of one call: each location counts max(1, variables/10 x days/14).
pub fn call_weight(locations: usize, variables: usize, days: f64) -> f64 {
    locations as f64 * (variables as f64 / 10.0 * days / 14.0).max(1.0)
}

/// The calls a client may make: (window in seconds, total weight allowed in it), per
/// minute, hour and day. Counted over every call recorded in the catalogue, so the limits hold
/// for all of a catalogue's runs and workers together.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CallLimits {
    pub windows: [(f64, f64); 3],
}

impl CallLimits {
    pub const DAY_S: f64 = 86_400.0;

    pub fn new(per_minute: f64, per_hour: f64, per_day: f64) -> CallLimits {
        CallLimits { windows: [(60.0, per_minute), (3600.0, per_hour), (Self::DAY_S, per_day)] }
    }

    /// How many seconds to wait before a call of `weight` at `now`, given the calls made
    /// (`(unix seconds, weight)`, in time order, older ones ignored); `Err` when the daily
    /// budget cannot take it.
    pub(crate) fn wait_before(&self, calls: &[(f64, f64)], weight: f64, now: f64) -> Result<f64, String> {
        let mut wait: f64 = 0.0;
        for (i, &(span, limit)) in self.windows.iter().enumerate() {
            let in_window: Vec<(f64, f64)> = calls.iter().copied().filter(|(t, _)| now - t < span).collect();
            let used: f64 = in_window.iter().map(|(_, w)| w).sum();
            if used + weight <= limit {
                continue;
            }
            if i == 2 {
                return Err(format!("the daily budget of {limit} Open-Meteo calls is spent; run again in 24 hours"));
            }
            // Wait until enough of the oldest calls leave the window.
            let mut freed = 0.0;
            for (t, w) in &in_window {
                freed += w;
                if used - freed + weight <= limit {
                    wait = wait.max(t + span - now);
                    break;
                }
            }
        }
        Ok(wait.max(0.0))
    }
}

/// Parses a response body (one object, or an array of them for several locations).
pub fn parse(text: &str) -> Result<Vec<LocationSeries>, OpenMeteoError> {
    let malformed = |message: String| OpenMeteoError::Malformed(message);
    let value: serde_json::Value = serde_json::from_str(text).map_err(|e| malformed(format!("invalid JSON: {e}")))?;
    if value.get("error").and_then(serde_json::Value::as_bool) == Some(true) {
        let reason = value.get("reason").and_then(serde_json::Value::as_str).unwrap_or("no reason given");
        return Err(OpenMeteoError::Refused(reason.to_string()));
    }
    let objects = match &value {
        serde_json::Value::Array(items) => items.iter().collect::<Vec<_>>(),
        object @ serde_json::Value::Object(_) => vec![object],
        _ => return Err(malformed("neither an object nor an array".into())),
    };
    objects
        .into_iter()
        .enumerate()
        .map(|(i, object)| {
            location(object).map_err(|e| match e {
                LocationError::Malformed(message) => malformed(format!("location {i}: {message}")),
                LocationError::Unusable(message) => OpenMeteoError::Unusable(format!("location {i}: {message}")),
            })
        })
        .collect()
}

/// Why one location of a response was refused.
enum LocationError {
    Malformed(String),
    Unusable(String),
}

impl From<String> for LocationError {
    fn from(message: String) -> Self {
        LocationError::Malformed(message)
    }
}

impl From<&str> for LocationError {
    fn from(message: &str) -> Self {
        LocationError::Malformed(message.to_string())
    }
}

fn location(object: &serde_json::Value) -> Result<LocationSeries, LocationError> {
    let number = |key: &str| object.get(key).and_then(serde_json::Value::as_f64);
    let latitude = number("latitude").ok_or("no latitude")?;
    let longitude = number("longitude").ok_or("no longitude")?;
    let offset = number("utc_offset_seconds").unwrap_or(0.0);
    // UTC offsets run from -12 to +14 hours.
    if !(-64_800.0..=64_800.0).contains(&offset) || offset.fract() != 0.0 {
        return Err(format!("utc_offset_seconds {offset} is not a UTC offset").into());
    }
    let offset = offset as i64;
    let hourly = object.get("hourly").and_then(serde_json::Value::as_object).ok_or("no hourly block")?;
    let units = object.get("hourly_units").and_then(serde_json::Value::as_object);
    let times = hourly.get("time").and_then(serde_json::Value::as_array).ok_or("no hourly.time")?;
    let hours: Vec<i64> = times
        .iter()
        .map(|t| match t {
            serde_json::Value::Number(n) => {
                n.as_i64().ok_or_else(|| LocationError::from(format!("time {n} is not whole seconds")))
            }
            serde_json::Value::String(s) => chrono::NaiveDateTime::parse_from_str(s, "%Y-%m-%dT%H:%M")
                .map(|local| local.and_utc().timestamp() - offset)
                .map_err(|_| format!("time '{s}' is not YYYY-MM-DDTHH:MM").into()),
            other => Err(format!("time {other} is neither a number nor text").into()),
        })
        .collect::<Result<_, _>>()?;
    if let Some(hour) = hours.iter().find(|h| h.rem_euclid(3600) != 0) {
        return Err(LocationError::Unusable(format!(
            "its hour {hour} is not on a whole UTC hour (UTC offset {offset} s); drivemeta asks for timezone=GMT"
        )));
    }
    let column = |name: &str| -> Result<Vec<Option<f64>>, LocationError> {
        let Some(values) = hourly.get(name) else { return Ok(vec![None; hours.len()]) };
        let values = values.as_array().ok_or_else(|| format!("hourly.{name} is not an array"))?;
        if values.len() != hours.len() {
            return Err(format!("hourly.{name} has {} values for {} times", values.len(), hours.len()).into());
        }
        let unit = units
            .and_then(|u| u.get(name))
            .and_then(serde_json::Value::as_str)
            .ok_or_else(|| LocationError::Unusable(format!("hourly_units states no unit for hourly.{name}")))?;
        let Conversion { scale, offset } = conversion(name, unit).map_err(LocationError::Unusable)?;
        values
            .iter()
            .map(|v| match v {
                serde_json::Value::Null => Ok(None),
                v => v
                    .as_f64()
                    .filter(|x| x.is_finite())
                    .map(|x| Some(if scale == 1.0 && offset == 0.0 { x } else { x * scale + offset }))
                    .ok_or_else(|| format!("hourly.{name} holds {v}").into()),
            })
            .collect()
    };
    let (temperature, humidity, precipitation, cloud, wind, shortwave) = (
        column("temperature_2m")?,
        column("relative_humidity_2m")?,
        column("precipitation")?,
        column("cloud_cover")?,
        column("wind_speed_10m")?,
        column("shortwave_radiation")?,
    );
    let (snowfall, snow_depth) = (column("snowfall")?, column("snow_depth")?);
    let weather_codes = column("weather_code")?
        .into_iter()
        .map(|code| match code {
            None => Ok(None),
            Some(code) if code.fract() == 0.0 && (0.0..=99.0).contains(&code) => {
                Ok(Some((code as u8, CodeTable::Wmo4677)))
            }
            Some(code) => {
                Err(LocationError::Unusable(format!("hourly.weather_code holds {code}, not a WMO 4677 code")))
            }
        })
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(negative) = snowfall.iter().chain(&snow_depth).flatten().find(|v| **v < 0.0) {
        return Err(LocationError::Unusable(format!("a snowfall or snow depth of {negative}")));
    }
    let series = hours
        .iter()
        .enumerate()
        .map(|(i, &hour)| HourlyWeather {
            hour,
            temperature_c: temperature[i],
            humidity_pct: humidity[i],
            precipitation_mm_h: precipitation[i],
            cloud_cover_pct: cloud[i],
            wind_speed_m_s: wind[i],
            visibility_km: None,
            uv_index: None,
            weather_code: weather_codes[i],
            precip_type: None,
            snowfall_cm_h: snowfall[i],
            snow_depth_cm: snow_depth[i],
        })
        .collect();
    Ok(LocationSeries { latitude, longitude, hours: series, shortwave_w_m2: shortwave })
}

/// The variables whose values make an hour complete (those drivemeta requests).
const COMPLETE_WITH: [fn(&HourlyWeather) -> Option<f64>; 5] =
    [|h| h.temperature_c, |h| h.humidity_pct, |h| h.precipitation_mm_h, |h| h.cloud_cover_pct, |h| h.wind_speed_m_s];

/// How many of the 24 hours of UTC `day` (a Unix day number) `hours` lacks: absent, or
/// with any requested variable null. The archive's latest days come back partly null (ERA5
/// lags about five days), so a day is complete only when this is 0.
pub fn missing_hours(hours: &[HourlyWeather], day: i64) -> u32 {
    let (start, end) = (day * 86_400, (day + 1) * 86_400);
    let complete = hours
        .iter()
        .filter(|h| (start..end).contains(&h.hour) && COMPLETE_WITH.iter().all(|value| value(h).is_some()))
        .map(|h| h.hour)
        .collect::<std::collections::BTreeSet<i64>>()
        .len();
    24 - complete.min(24) as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_wait_for_the_minute_window() {
        let limits = CallLimits::new(3.0, 1e9, 100.0);
        let start = 1_000_000.0;
        let mut calls = Vec::new();
        for _ in 0..3 {
            assert_eq!(limits.wait_before(&calls, 1.0, start), Ok(0.0));
            calls.push((start, 1.0));
        }
        let wait = limits.wait_before(&calls, 1.0, start + 10.0).unwrap();
        assert!((wait - 50.0).abs() < 0.01, "{wait}");
        assert_eq!(limits.wait_before(&calls, 1.0, start + 61.0), Ok(0.0));
    }

    #[test]
    fn limits_stop_when_the_day_is_spent() {
        let limits = CallLimits::new(100.0, 1e9, 2.0);
        let calls = [(1_000_000.0, 1.5)];
        let refused = limits.wait_before(&calls, 1.0, 1_000_001.0).unwrap_err();
        assert!(refused.contains("daily budget of 2 Open-Meteo calls is spent"), "{refused}");
        // A day later the budget is back.
        assert_eq!(limits.wait_before(&calls, 1.0, 1_000_000.0 + CallLimits::DAY_S), Ok(0.0));
    }

    fn shared(name: &str) -> Option<String> {
        super::super::shared_sample(&format!("open_meteo/{name}"))
    }

    #[test]
    fn real_archive_responses_in_local_time() {
        let Some(text) = shared("archive-f5378f.json") else { return };
        let series = parse(&text).unwrap();
        assert_eq!(series.len(), 1);
        let brasilia = &series[0];
        assert_eq!(brasilia.hours.len(), 24);
        // 2022-12-29T00:00 at UTC-3 is 03:00 UTC.
        assert_eq!(brasilia.hours[0].hour, 1_672_282_800);
        assert_eq!(brasilia.hours[0].temperature_c, Some(18.7));
        assert!(brasilia.hours.iter().all(|h| h.wind_speed_m_s.is_none()));
        let Some(text) = shared("archive-43cae1.json") else { return };
        let ocean = &parse(&text).unwrap()[0];
        assert_eq!(ocean.hours[0].hour, 1_672_282_800 + 6 * 3600); // UTC-9
    }

    #[test]
    fn multi_location_unixtime_with_nulls() {
        let text = r#"[
          {"latitude":40.44,"longitude":-80.0,"utc_offset_seconds":0,"hourly":{"time":[1483228800,1483232400],
            "temperature_2m":[-2.5,null],"precipitation":[0.0,0.3],"wind_speed_10m":[3.1,2.9]},
           "hourly_units":{"time":"unixtime","temperature_2m":"°C","precipitation":"mm","wind_speed_10m":"m/s"}},
          {"latitude":40.5,"longitude":-79.9,"utc_offset_seconds":0,
           "hourly_units":{"time":"unixtime","temperature_2m":"°C","precipitation":"mm","wind_speed_10m":"m/s"},
           "hourly":{"time":[1483228800,1483232400],
            "temperature_2m":[-2.0,-2.2],"precipitation":[null,null],"wind_speed_10m":[1.0,1.5]}}]"#;
        let series = parse(text).unwrap();
        assert_eq!(series.len(), 2);
        assert_eq!(series[0].hours[1].temperature_c, None);
        assert_eq!(series[0].hours[1].precipitation_mm_h, Some(0.3));
        assert_eq!(series[1].hours[0].precipitation_mm_h, None);
        assert_eq!(series[1].longitude, -79.9);
    }

    #[test]
    fn faults_are_refused_whole() {
        let short = r#"{"latitude":1,"longitude":2,"hourly_units":{"temperature_2m":"°C"},
                       "hourly":{"time":[0,3600],"temperature_2m":[1.0]}}"#;
        assert_eq!(
            parse(short).unwrap_err(),
            OpenMeteoError::Malformed("location 0: hourly.temperature_2m has 1 values for 2 times".into())
        );
        let truncated = r#"{"latitude":1,"longitude":2,"hourly":{"time":[0,36"#;
        assert!(matches!(parse(truncated), Err(OpenMeteoError::Malformed(m)) if m.starts_with("invalid JSON")));
        let refused = r#"{"error":true,"reason":"Parameter 'models' is invalid"}"#;
        assert_eq!(parse(refused).unwrap_err(), OpenMeteoError::Refused("Parameter 'models' is invalid".into()));
    }

    /// One location with `wind` in `wind_unit` and `temperature` in `temperature_unit`.
    fn with_units(wind_unit: &str, temperature_unit: &str, extra: &str) -> String {
        format!(
            r#"{{"latitude":40.5,"longitude":-80.0,"utc_offset_seconds":0,
                "hourly_units":{{"time":"unixtime","temperature_2m":"{temperature_unit}","wind_speed_10m":"{wind_unit}",
                                 "precipitation":"{extra}"}},
                "hourly":{{"time":[1483228800],"temperature_2m":[50.0],"wind_speed_10m":[36.0],"precipitation":[0.1]}}}}"#
        )
    }

    #[test]
    fn units_are_converted_exactly_or_refused() {
        let hour = |text: &str| parse(text).map(|series| series[0].hours[0]);
        let kept = hour(&with_units("m/s", "°C", "mm")).unwrap();
        assert_eq!(
            (kept.wind_speed_m_s, kept.temperature_c, kept.precipitation_mm_h),
            (Some(36.0), Some(50.0), Some(0.1))
        );
        // The API's defaults unless asked otherwise: km/h.
        let kmh = hour(&with_units("km/h", "°C", "mm")).unwrap();
        assert!((kmh.wind_speed_m_s.unwrap() - 10.0).abs() < 1e-12, "{kmh:?}");
        let us = hour(&with_units("mp/h", "°F", "inch")).unwrap();
        assert!((us.wind_speed_m_s.unwrap() - 16.093_44).abs() < 1e-9, "{us:?}");
        assert!((us.temperature_c.unwrap() - 10.0).abs() < 1e-12, "{us:?}");
        assert!((us.precipitation_mm_h.unwrap() - 2.54).abs() < 1e-12, "{us:?}");
        let knots = hour(&with_units("kn", "°C", "mm")).unwrap();
        assert!((knots.wind_speed_m_s.unwrap() - 18.52).abs() < 1e-12, "{knots:?}");
        // An unknown unit, or none stated: refused, naming the variable and the unit.
        assert_eq!(
            parse(&with_units("furlong/fortnight", "°C", "mm")).unwrap_err(),
            OpenMeteoError::Unusable(
                "location 0: hourly.wind_speed_10m is in 'furlong/fortnight', which drivemeta cannot convert to m/s (it asks for m/s)".into()
            )
        );
        let unstated = r#"{"latitude":1,"longitude":2,"hourly":{"time":[0],"temperature_2m":[1.0]}}"#;
        assert_eq!(
            parse(unstated).unwrap_err(),
            OpenMeteoError::Unusable("location 0: hourly_units states no unit for hourly.temperature_2m".into())
        );
    }

    #[test]
    fn present_weather_and_snow_in_either_unit_system() {
        let response = |snow_units: (&str, &str), codes: &str| {
            format!(
                r#"{{"latitude":40.5,"longitude":-80.0,
                "hourly_units":{{"time":"unixtime","weather_code":"wmo code","snowfall":"{}","snow_depth":"{}"}},
                "hourly":{{"time":[1548028800,1548032400,1548036000],"weather_code":{codes},
                           "snowfall":[1.0,0.0,null],"snow_depth":[0.25,0.5,null]}}}}"#,
                snow_units.0, snow_units.1
            )
        };
        let metric = parse(&response(("cm", "m"), "[73,3,null]")).unwrap().remove(0).hours;
        let codes: Vec<_> = metric.iter().map(|h| h.weather_code).collect();
        assert_eq!(codes, [Some((73, CodeTable::Wmo4677)), Some((3, CodeTable::Wmo4677)), None]);
        let snow: Vec<_> = metric.iter().map(|h| (h.snowfall_cm_h, h.snow_depth_cm)).collect();
        assert_eq!(snow, [(Some(1.0), Some(25.0)), (Some(0.0), Some(50.0)), (None, None)]);
        // precipitation_unit=inch: snowfall in inches, snow depth in feet.
        let imperial = parse(&response(("inch", "ft"), "[73,3,null]")).unwrap().remove(0).hours;
        assert_eq!((imperial[0].snowfall_cm_h, imperial[1].snow_depth_cm), (Some(2.54), Some(15.24)));
        // A code that is not a whole 4677 code, or an unknown unit: the response is refused.
        for codes in ["[73.5,3,null]", "[100,3,null]", "[-1,3,null]"] {
            assert!(matches!(parse(&response(("cm", "m"), codes)), Err(OpenMeteoError::Unusable(_))), "{codes}");
        }
        assert!(matches!(parse(&response(("mm", "m"), "[73,3,null]")), Err(OpenMeteoError::Unusable(_))));
    }

    #[test]
    fn hours_off_the_utc_hour_are_refused() {
        // Local time at +09:30 (Adelaide): the local hours fall at :30 UTC.
        let adelaide = r#"{"latitude":-34.9,"longitude":138.6,"utc_offset_seconds":34200,
            "hourly_units":{"time":"iso8601","temperature_2m":"°C"},
            "hourly":{"time":["2023-01-01T00:00","2023-01-01T01:00"],"temperature_2m":[20.0,21.0]}}"#;
        let refused = parse(adelaide).unwrap_err();
        assert!(
            matches!(&refused, OpenMeteoError::Unusable(m) if m.contains("not on a whole UTC hour")),
            "{refused:?}"
        );
        // A whole-hour offset converts exactly.
        let brasilia = adelaide.replace("34200", "-10800");
        assert_eq!(parse(&brasilia).unwrap()[0].hours[0].hour, 1_672_542_000);
    }

    #[test]
    fn missing_hours_count_absent_and_null_hours_of_the_day() {
        let day = 17_167; // 2017-01-01
        let full = |hour: i64| HourlyWeather {
            hour,
            temperature_c: Some(1.0),
            humidity_pct: Some(80.0),
            precipitation_mm_h: Some(0.0),
            cloud_cover_pct: Some(50.0),
            wind_speed_m_s: Some(3.0),
            ..HourlyWeather::default()
        };
        let mut hours: Vec<HourlyWeather> = (0..24).map(|h| full(day * 86_400 + h * 3600)).collect();
        assert_eq!(missing_hours(&hours, day), 0);
        // The next day's hours do not count for this one.
        assert_eq!(missing_hours(&hours, day + 1), 24);
        hours[5].wind_speed_m_s = None;
        hours.remove(20);
        assert_eq!(missing_hours(&hours, day), 2);
        // Duplicate hours are counted once.
        hours.push(full(day * 86_400));
        assert_eq!(missing_hours(&hours, day), 2);
    }

    #[test]
    fn retry_after_in_seconds_or_as_a_date() {
        let now = 784_111_777.0; // Sun, 06 Nov 1994 08:49:37 GMT
        assert_eq!(retry_after_s("1", now), Some(1.0));
        assert_eq!(retry_after_s(" 120 ", now), Some(120.0));
        assert_eq!(retry_after_s("Sun, 06 Nov 1994 08:50:07 GMT", now), Some(30.0));
        assert_eq!(retry_after_s("Sun, 06 Nov 1994 08:00:00 GMT", now), Some(0.0), "a date past is no wait");
        assert_eq!(retry_after_s("-5", now), None);
        assert_eq!(retry_after_s("soon", now), None);
    }

    #[test]
    fn rate_limit_reasons_and_call_weight() {
        assert_eq!(
            classify_rate_limit("Minutely API request limit exceeded. Please try again in one minute."),
            RateLimit::Minutely
        );
        assert_eq!(
            classify_rate_limit("Hourly API request limit exceeded. Please try again in the next hour."),
            RateLimit::Hourly
        );
        assert_eq!(
            classify_rate_limit("Daily API request limit exceeded. Please try again tomorrow."),
            RateLimit::Daily
        );
        assert_eq!(classify_rate_limit("Too many requests"), RateLimit::Unknown);
        assert_eq!(call_weight(1, 6, 7.0), 1.0);
        // 6 variables over 60 days: 0.6 x 4.29 = 2.57 per location.
        assert!((call_weight(10, 6, 60.0) - 25.714_285).abs() < 1e-5);
    }
}
