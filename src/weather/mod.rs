//! Weather: the pure parts of the weather stage (issue #3), each unit-tested on real-format
//! samples: provider response parsers (Open-Meteo, NOAA ISD, Dark Sky), the clear-sky UV
//! index, and how hourly values attach to a frame's time; the providers over HTTP and files
//! ([`providers`], [`open_meteo_provider`]), and the weather cache as they see it
//! ([`store::WeatherStore`], which the catalogue implements: nothing here imports it). The
//! stage (`run --stages weather`) builds on these.

pub mod attach;
pub mod conditions;
pub mod darksky;
pub mod isd;
pub mod isd_archive;
pub mod open_meteo;
pub mod open_meteo_provider;
pub mod providers;
pub mod store;
pub mod unanswered;
pub mod uv;

/// One hour of weather at one place, SI units; `None` where the source has no value.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct HourlyWeather {
    /// Start of the hour, Unix seconds (a multiple of 3600).
    pub hour: i64,
    pub precipitation_mm_h: Option<f64>,
    pub visibility_km: Option<f64>,
    pub uv_index: Option<f64>,
    pub temperature_c: Option<f64>,
    pub humidity_pct: Option<f64>,
    pub cloud_cover_pct: Option<f64>,
    pub wind_speed_m_s: Option<f64>,
    /// The source's present-weather code for the hour and its code table.
    pub weather_code: Option<(u8, conditions::CodeTable)>,
    /// The source's own precipitation type where it gives one without a code (Dark Sky).
    pub precip_type: Option<conditions::PrecipType>,
    /// Snowfall over the hour, cm of snow.
    pub snowfall_cm_h: Option<f64>,
    /// Snow on the ground, cm.
    pub snow_depth_cm: Option<f64>,
}

/// Relative humidity (percent) from air temperature and dew point (deg C), by the Magnus
/// formula with Alduchov & Eskridge (1996) coefficients; within 0.4% of the exact
/// Clausius-Clapeyron form for -40..50 C.
pub fn relative_humidity_pct(temperature_c: f64, dew_point_c: f64) -> f64 {
    const B: f64 = 17.625;
    const C: f64 = 243.04;
    let ratio = ((B * dew_point_c) / (C + dew_point_c) - (B * temperature_c) / (C + temperature_c)).exp();
    (100.0 * ratio).clamp(0.0, 100.0)
}

/// A real weather sample from `../shared/datasets/weather`; `None` (with a message) where the
/// folder is absent, unless `DRIVEMETA_REQUIRE_SHARED` is set (`.ci/run` sets it when
/// `../shared` is there, so that a missing sample fails instead of skipping).
#[cfg(test)]
pub(crate) fn shared_sample(relative: &str) -> Option<String> {
    let path = format!("{}/../shared/datasets/weather/{relative}", env!("CARGO_MANIFEST_DIR"));
    match std::fs::read_to_string(&path) {
        Ok(text) => Some(text),
        Err(_) if std::env::var_os("DRIVEMETA_REQUIRE_SHARED").is_some() => panic!("{path} is missing"),
        Err(_) => {
            crate::test_skips::skip(format!("{path} is absent (../shared/datasets)"));
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn humidity_from_dew_point() {
        assert!((relative_humidity_pct(20.0, 20.0) - 100.0).abs() < 1e-9);
        // 26.0 C with dew point 21.0 C (the first ISD sample row): about 74%.
        let rh = relative_humidity_pct(26.0, 21.0);
        assert!((rh - 74.0).abs() < 1.0, "{rh}");
        assert!(relative_humidity_pct(30.0, 0.0) < 20.0);
    }
}
