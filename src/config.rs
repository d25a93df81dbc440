//! The configuration file (TOML): what a nightly job sets once. Command-line flags override it.
//!
//! ```toml
//! [run]
//! stages = ["sun"]        # default: the sun and every configured stage
//! workers = 2             # default: the number of CPUs
//! batch_size = 4096       # frames per claimed batch
//! max_attempts = 3        # retryable failures are retried by later runs this many times
//! lease_s = 15            # PostgreSQL: a killed worker's frames go to others after this
//! reconnect_s = 120       # PostgreSQL: how long lost connections are retried before giving up
//! log_interval_s = 10     # progress line period when stderr is not a terminal
//!
//! [sun]
//! pressure_hpa = 1013.25  # atmosphere for sun_altitude_refracted_deg
//! temperature_c = 10.0
//! default_fov = { horizontal_deg = 78.6, vertical_deg = 52.5 }
//!
//! [sun.sensors.hdcam_12_middle_front_roof_wide]
//! horizontal_deg = 78.6
//! vertical_deg = 52.5
//! pitch_deg = 0.0          # optical axis above the horizon
//!
//! [weather]
//! providers = ["darksky", "isd"]            # priority order for every field
//! fields = { visibility_km = ["isd", "darksky"] }   # per-field overrides
//! darksky = { path = "darksky_api_cache.zip", max_distance_km = 10 }  # relative to this file
//! isd = { path = "isd/", max_distance_km = 30, max_age_minutes = 90 }
//!
//! [limits]                 # what one frame file may make drivemeta read or allocate
//! max_file_bytes = 536870912
//! max_decompressed_bytes = 536870912
//! max_points = 10000000
//! max_pixels = 100000000
//! ```

use std::path::Path;

use anyhow::Context;
use serde::{Deserialize, Serialize};

pub use crate::limits::InputLimits;
pub use crate::stage::image::ImageConfig;
pub use crate::stage::lidar::LidarConfig;
pub use crate::stage::sun::{SensorOptics, SunConfig};
pub use crate::stage::weather::WeatherConfig;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub run: RunSection,
    pub sun: SunConfig,
    pub weather: WeatherConfig,
    pub image: ImageConfig,
    pub lidar: LidarConfig,
    pub limits: InputLimits,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    pub stages: Option<Vec<String>>,
    pub workers: Option<usize>,
    pub batch_size: usize,
    pub max_attempts: u32,
    pub log_interval_s: f64,
    /// PostgreSQL catalogues: how long claimed frames stay with a worker that stopped
    /// sending heartbeats (killed) before other workers take them over.
    pub lease_s: f64,
    /// PostgreSQL catalogues: how long a worker retries lost connections (a restart, a
    /// failover, a network partition) before it gives up with exit code 1.
    pub reconnect_s: f64,
    /// Transient batch errors (a provider's 5xx): attempts within one run, and the first backoff.
    pub batch_attempts: u32,
    pub retry_backoff_s: f64,
}

impl Default for RunSection {
    fn default() -> Self {
        RunSection {
            stages: None,
            workers: None,
            batch_size: 4096,
            max_attempts: 3,
            log_interval_s: 10.0,
            // A heartbeat every 5 s: a killed worker's batches are taken over within 15 s. A
            // worker whose heartbeats stall longer has its batches done twice (idempotent
            // writes: the same rows), never lost.
            lease_s: 15.0,
            // A managed server's failover takes 30-60 s.
            reconnect_s: 120.0,
            batch_attempts: 5,
            retry_backoff_s: 1.0,
        }
    }
}

impl Config {
    /// Reads a configuration file; unknown keys are errors (a typo must not be ignored).
    pub fn load(path: &Path) -> anyhow::Result<Config> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the configuration file {}", path.display()))?;
        let mut config: Config =
            toml::from_str(&text).with_context(|| format!("invalid configuration file {}", path.display()))?;
        config.weather.resolve_paths(path.parent().unwrap_or(Path::new(".")));
        config.image.resolve_paths(path.parent().unwrap_or(Path::new(".")));
        config.lidar.resolve_paths(path.parent().unwrap_or(Path::new(".")));
        config.validate().with_context(|| format!("invalid configuration file {}", path.display()))?;
        Ok(config)
    }

    /// The file if given, else the defaults.
    pub fn load_or_default(path: Option<&Path>) -> anyhow::Result<Config> {
        path.map_or_else(|| Ok(Config::default()), Config::load)
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.run.batch_size > 0, "run.batch_size must be at least 1");
        anyhow::ensure!(self.run.max_attempts > 0, "run.max_attempts must be at least 1");
        anyhow::ensure!(
            self.run.lease_s.is_finite() && self.run.lease_s >= 0.3,
            "run.lease_s must be at least 0.3 seconds"
        );
        anyhow::ensure!(
            self.run.reconnect_s.is_finite() && self.run.reconnect_s >= 0.0,
            "run.reconnect_s must be a number of seconds"
        );
        anyhow::ensure!(self.run.batch_attempts > 0, "run.batch_attempts must be at least 1");
        anyhow::ensure!(
            self.run.retry_backoff_s.is_finite() && self.run.retry_backoff_s >= 0.0,
            "run.retry_backoff_s must be a number of seconds"
        );
        anyhow::ensure!(self.run.workers != Some(0), "run.workers must be at least 1");
        self.limits.validate()?;
        anyhow::ensure!(
            self.run.log_interval_s.is_finite() && self.run.log_interval_s > 0.0,
            "run.log_interval_s must be a positive number of seconds"
        );
        self.weather.validate()?;
        self.image.validate()?;
        self.lidar.validate()?;
        self.sun.validate()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_pit30m_and_standard_atmosphere() {
        let config = Config::default();
        assert_eq!(config.sun.default_fov, crate::solar::FieldOfView::PIT30M_FRONT);
        assert_eq!(config.sun.pressure_hpa, 1013.25);
        assert_eq!(config.sun.temperature_c, 10.0);
        config.validate().unwrap();
    }

    #[test]
    fn parses_the_documented_example() {
        let text = r#"
            [run]
            stages = ["sun"]
            workers = 2
            [sun]
            pressure_hpa = 980.0
            [sun.sensors.cam_left]
            horizontal_deg = 60.0
            vertical_deg = 40.0
            pitch_deg = -5.0
        "#;
        let config: Config = toml::from_str(text).unwrap();
        config.validate().unwrap();
        assert_eq!(config.run.workers, Some(2));
        assert_eq!(config.run.batch_size, 4096);
        assert_eq!(config.sun.pressure_hpa, 980.0);
        assert_eq!(config.sun.temperature_c, 10.0);
        assert_eq!(config.sun.sensors["cam_left"].pitch_deg, -5.0);
    }

    #[test]
    fn unknown_keys_and_bad_values_are_errors() {
        assert!(toml::from_str::<Config>("[sun]\npresure_hpa = 1000.0").is_err());
        let bad: Config = toml::from_str("[sun.sensors.x]\nhorizontal_deg = 200.0\nvertical_deg = 10.0").unwrap();
        assert!(bad.validate().unwrap_err().to_string().contains("sun.sensors.x"));
    }
}
