//! Open-Meteo historical archive (`/v1/archive`) responses and the request arithmetic.
//!
//! Requests use `timezone=GMT&timeformat=unixtime&wind_speed_unit=ms` and a pinned `models=`;
//! with several comma-separated coordinates the response is a JSON array, one object per
//! location, each with column-oriented `hourly` arrays (`time` plus one array per variable,
//! `null` where missing). Responses in the default format (local ISO times with
//! `utc_offset_seconds`) are read too. Every array must have the length of `time`: a
//! response that does not is refused whole, never stored in part.

use super::HourlyWeather;

/// The hourly variables drivemeta asks for, and the label each fills.
pub const VARIABLES: [&str; 6] =
    ["temperature_2m", "relative_humidity_2m", "precipitation", "cloud_cover", "wind_speed_10m", "shortwave_radiation"];

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum OpenMeteoError {
    #[error("Open-Meteo refused the request: {0}")]
    Refused(String),
    #[error("Open-Meteo response is malformed: {0}")]
    Malformed(String),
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
    pub fn wait_before(&self, calls: &[(f64, f64)], weight: f64, now: f64) -> Result<f64, String> {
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
        .map(|(i, object)| location(object).map_err(|e| malformed(format!("location {i}: {e}"))))
        .collect()
}

fn location(object: &serde_json::Value) -> Result<LocationSeries, String> {
    let number = |key: &str| object.get(key).and_then(serde_json::Value::as_f64);
    let latitude = number("latitude").ok_or("no latitude")?;
    let longitude = number("longitude").ok_or("no longitude")?;
    let offset = number("utc_offset_seconds").unwrap_or(0.0) as i64;
    let hourly = object.get("hourly").and_then(serde_json::Value::as_object).ok_or("no hourly block")?;
    let times = hourly.get("time").and_then(serde_json::Value::as_array).ok_or("no hourly.time")?;
    let hours: Vec<i64> = times
        .iter()
        .map(|t| match t {
            serde_json::Value::Number(n) => n.as_i64().ok_or_else(|| format!("time {n} is not whole seconds")),
            serde_json::Value::String(s) => chrono::NaiveDateTime::parse_from_str(s, "%Y-%m-%dT%H:%M")
                .map(|local| local.and_utc().timestamp() - offset)
                .map_err(|_| format!("time '{s}' is not YYYY-MM-DDTHH:MM")),
            other => Err(format!("time {other} is neither a number nor text")),
        })
        .collect::<Result<_, _>>()?;
    let column = |name: &str| -> Result<Vec<Option<f64>>, String> {
        let Some(values) = hourly.get(name) else { return Ok(vec![None; hours.len()]) };
        let values = values.as_array().ok_or_else(|| format!("hourly.{name} is not an array"))?;
        if values.len() != hours.len() {
            return Err(format!("hourly.{name} has {} values for {} times", values.len(), hours.len()));
        }
        values
            .iter()
            .map(|v| match v {
                serde_json::Value::Null => Ok(None),
                v => v.as_f64().filter(|x| x.is_finite()).map(Some).ok_or_else(|| format!("hourly.{name} holds {v}")),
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
        })
        .collect();
    Ok(LocationSeries { latitude, longitude, hours: series, shortwave_w_m2: shortwave })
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
            "temperature_2m":[-2.5,null],"precipitation":[0.0,0.3],"wind_speed_10m":[3.1,2.9]}},
          {"latitude":40.5,"longitude":-79.9,"utc_offset_seconds":0,"hourly":{"time":[1483228800,1483232400],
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
        let short = r#"{"latitude":1,"longitude":2,"hourly":{"time":[0,3600],"temperature_2m":[1.0]}}"#;
        assert_eq!(
            parse(short).unwrap_err(),
            OpenMeteoError::Malformed("location 0: hourly.temperature_2m has 1 values for 2 times".into())
        );
        let truncated = r#"{"latitude":1,"longitude":2,"hourly":{"time":[0,36"#;
        assert!(matches!(parse(truncated), Err(OpenMeteoError::Malformed(m)) if m.starts_with("invalid JSON")));
        let refused = r#"{"error":true,"reason":"Parameter 'models' is invalid"}"#;
        assert_eq!(parse(refused).unwrap_err(), OpenMeteoError::Refused("Parameter 'models' is invalid".into()));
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
