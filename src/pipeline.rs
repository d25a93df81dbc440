//! The configured pipeline: which stages a run runs, and each stage built from its section of
//! the configuration with the services it needs from the catalogue, handed to it as the narrow
//! traits it declares (registered models, camera views, the weather cache, its pending
//! frames). This is the one place that knows both the stages and the catalogue: below it the
//! stages import no catalogue and the catalogue no stage's insides (docs/architecture.md,
//! "Layers").

use std::sync::Arc;

use futures_util::future::BoxFuture;

use crate::catalogue::Catalogue;
use crate::config::Config;
use crate::contract::StageTable;
use crate::stage::{NotConfigured, Stage, check_known, image, lidar, quality, sun, weather};

/// Builds a stage from the configuration and the catalogue's services.
pub type BuildStage = for<'a> fn(&'a Config, &'a Catalogue) -> BoxFuture<'a, anyhow::Result<Arc<dyn Stage>>>;

/// A stage as the pipeline knows it before any configuration is read.
pub struct StageEntry {
    /// The stage's table; its name is the stage's name (`--stages`, `failures.stage`).
    pub table: &'static StageTable,
    /// Whether a plain `run` (no `--stages`, no `[run] stages`) runs it.
    pub runs_by_default: fn(&Config) -> bool,
    pub build: BuildStage,
}

/// How every stage of [`crate::stage::TABLES`] is built, in the same order.
pub static STAGES: &[StageEntry] = &[
    StageEntry {
        table: &sun::SUN_TABLE,
        runs_by_default: |_| true,
        build: |config, _| Box::pin(async { Ok(Arc::new(sun::SunStage::new(&config.sun)?) as Arc<dyn Stage>) }),
    },
    StageEntry {
        table: &weather::WEATHER_TABLE,
        // It needs its providers.
        runs_by_default: |config| config.weather.is_configured(),
        build: |config, catalogue| {
            Box::pin(async {
                let stage = weather::WeatherStage::new(
                    &config.weather,
                    Arc::new(catalogue.weather_cache()),
                    Arc::new(catalogue.clone()),
                )?;
                Ok(Arc::new(stage) as Arc<dyn Stage>)
            })
        },
    },
    StageEntry {
        table: &image::IMAGE_TABLE,
        // It needs a model.
        runs_by_default: |config| config.image.is_configured(),
        build: |config, catalogue| {
            Box::pin(async {
                Ok(Arc::new(image::ImageStage::new(&config.image, &config.limits, catalogue).await?) as Arc<dyn Stage>)
            })
        },
    },
    StageEntry {
        table: &lidar::LIDAR_TABLE,
        // It needs a model, or calibrations and the image stage's class maps.
        runs_by_default: |config| config.lidar.is_configured(),
        build: |config, catalogue| {
            Box::pin(async {
                let views = Arc::new(catalogue.clone());
                let stage =
                    lidar::LidarStage::new(&config.lidar, &config.image, &config.limits, catalogue, views).await?;
                Ok(Arc::new(stage) as Arc<dyn Stage>)
            })
        },
    },
    StageEntry {
        table: &quality::QUALITY_TABLE,
        // It decodes every camera frame: asked for by name.
        runs_by_default: |_| false,
        build: |config, _| {
            Box::pin(async { Ok(Arc::new(quality::QualityStage::new(&config.limits)) as Arc<dyn Stage>) })
        },
    },
];

/// The stages a plain `run` runs: every stage that needs no configuration, and the others
/// once configured (weather needs its providers, image and LiDAR a model).
pub fn default_stage_names(config: &Config) -> Vec<String> {
    STAGES.iter().filter(|entry| (entry.runs_by_default)(config)).map(|entry| entry.table.name.to_string()).collect()
}

/// The stages a `run` without `--stages` runs: `[run] stages`, else [`default_stage_names`].
pub fn requested_stage_names(config: &Config) -> Vec<String> {
    config.run.stages.clone().unwrap_or_else(|| default_stage_names(config))
}

/// Stages named to run (`--stages`, `[run] stages`) that do not exist, or that their
/// configuration cannot set up as far as it tells (a model registered in the catalogue is
/// checked when the stage prepares): the weather stage without providers.
/// Unknown names first ([`crate::stage::UnknownStage`]).
pub fn check_requested(names: &[String], config: &Config) -> anyhow::Result<()> {
    check_known(names)?;
    if names.iter().any(|n| n == weather::WEATHER_TABLE.name) && !config.weather.is_configured() {
        return Err(NotConfigured { stage: "weather", what: weather::NOT_CONFIGURED.into() }.into());
    }
    Ok(())
}

/// Builds the named stages from the configuration, in pipeline order.
pub async fn registry(names: &[String], config: &Config, catalogue: &Catalogue) -> anyhow::Result<Vec<Arc<dyn Stage>>> {
    check_known(names)?;
    let mut stages: Vec<Arc<dyn Stage>> = Vec::new();
    for entry in STAGES {
        if names.iter().any(|n| n == entry.table.name) {
            stages.push((entry.build)(config, catalogue).await?);
        }
    }
    Ok(stages)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_declared_stage_is_built_in_its_order() {
        let built: Vec<&str> = STAGES.iter().map(|entry| entry.table.name).collect();
        assert_eq!(built, crate::stage::stage_names());
        for (entry, table) in STAGES.iter().zip(crate::stage::TABLES) {
            assert!(std::ptr::eq(entry.table, *table), "{}", table.name);
        }
    }
}
