//! The weather stage: the seven Pit30M weather labels per frame from the configured providers,
//! each field from the first provider (in its priority order) that has it, the provider
//! recorded per field. The UV index, where no provider has it, is computed from the sun's
//! altitude at the frame and the cloud cover (Madronich 2007 with Kasten-Czeplak clouds),
//! recorded as computed. `field_sources` holds one letter per field (d darksky, i isd,
//! c computed with clouds, s computed clear-sky, - none). A frame no provider covers gets a
//! row of NULLs with the reasons, not a failure; the run summary and `status` count them.
//!
//! A field's value comes from the first provider in its order that has one; a provider whose
//! answer there is not final (its request failed in this run, or its archive has not got the
//! hour yet) settles the frame instead: it fails (retryable or not, as the request did) or
//! waits for a later run. A lower provider's value is never stored in its place, so a run
//! after a fault gives the rows an undisturbed run would.
//!
//! Providers: `darksky` (Pit30M's cached responses) and `isd` (NOAA ISD files), offline, and
//! `open-meteo` (the historical archive over HTTP, cached in the catalogue).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};

use serde::{Deserialize, Serialize};

use crate::catalogue::{Catalogue, Selection};
use crate::frame::Frame;
use crate::solar::{self, Atmosphere};
use crate::stage::{BatchError, Column, FrameOutcome, Measure, Need, Stage, StageTable, Test, Value};
use crate::timescale::Ut1JulianDate;
use crate::weather::isd_archive::{IsdArchive, IsdArchiveConfig};
use crate::weather::open_meteo_provider::{self, FetchError, OpenMeteo, OpenMeteoConfig};
use crate::weather::providers::{DarkSkyCache, FIELDS, FieldValues, IsdFiles, Unsettled, WeatherProvider};
use crate::weather::uv;

/// Version 1: Dark Sky cache and ISD files, per-field priority, computed UV.
pub const WEATHER_STAGE_VERSION: u32 = 1;

/// The seven Pit30M weather labels per frame, and where each came from.
pub(crate) static WEATHER_TABLE: StageTable = StageTable {
    name: "weather",
    columns: &[
        Column::real("precipitation_mm_h").label("precipitation_mm_h").titled("Precipitation", "mm per hour"),
        Column::real("visibility_km").label("visibility_km").titled("Visibility", "km"),
        Column::real("uv_index").label("uv_index").titled("UV index", "UV index"),
        Column::real("temperature_c").label("temperature_c").titled("Temperature", "deg C"),
        Column::real("humidity_pct").label("humidity_pct").titled("Humidity", "percent").domain(0.0, 100.0),
        Column::real("cloud_cover_pct").label("cloud_cover_pct").titled("Cloud cover", "percent").domain(0.0, 100.0),
        Column::real("wind_speed_m_s").label("wind_speed_m_s").titled("Wind speed", "m/s"),
        // Providers used, e.g. 'darksky+isd+computed'; NULL: none covers the frame.
        Column::text("source").label("weather_source").titled("Weather source", "providers"),
        // One letter per field, in the order above: d = darksky, i = isd, o = open-meteo,
        // c = computed (clear sky x cloud factor), s = computed (clear sky, cloud cover
        // unknown), - = none. Compact: 30M frames x 7 bytes.
        Column::text("field_sources").required().check("length(field_sources) = 7"),
        // Why fields are NULL (provider coverage).
        Column::text("note"),
    ],
    // The computed UV index needs the sun's geometric altitude.
    needs: &[Need { table: "sun", column: "altitude_deg" }],
    // Rain: above 0.1 mm/h. Night (need 0, the sun's altitude): below -6 degrees.
    measures: &[
        Measure::count("precipitation_frames", "precipitation_mm_h"),
        Measure::count("rain_frames", "precipitation_mm_h").above(0.1),
        Measure::count("temperature_frames", "temperature_c"),
        Measure::sum("temperature_sum", "temperature_c"),
        Measure::count("precipitation_sun_frames", "precipitation_mm_h").with_upstream(0, Test::NotNull),
        Measure::count("rainy_night_frames", "precipitation_mm_h").above(0.1).with_upstream(0, Test::Below(-6.0)),
    ],
};

/// The provider names the configuration accepts.
pub const PROVIDERS: [&str; 3] = ["darksky", "isd", "open-meteo"];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DarkSkyConfig {
    /// A folder of Dark Sky `.json` responses, or a `.zip` of them.
    pub path: PathBuf,
    #[serde(default = "default_darksky_km")]
    pub max_distance_km: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IsdConfig {
    /// A folder of ISD global-hourly `.csv` files, or one file.
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// Or a server with NOAA's layout (`https://www.ncei.noaa.gov`): the station list and the
    /// station-year files are downloaded into `cache` as frames need them.
    #[serde(default)]
    pub base_url: Option<String>,
    /// Where downloads are kept (default `isd-cache/` beside the configuration file).
    #[serde(default)]
    pub cache: Option<PathBuf>,
    #[serde(default = "default_isd_km")]
    pub max_distance_km: f64,
    #[serde(default = "default_isd_age")]
    pub max_age_minutes: f64,
    /// Downloads: per-request timeout, attempts, first backoff.
    #[serde(default = "default_isd_timeout")]
    pub timeout_s: f64,
    #[serde(default = "default_isd_attempts")]
    pub attempts: u32,
    #[serde(default = "default_isd_backoff")]
    pub backoff_s: f64,
}

impl IsdConfig {
    /// The HTTP source's settings, when `base_url` is set.
    fn archive(&self) -> Option<IsdArchiveConfig> {
        Some(IsdArchiveConfig {
            base_url: self.base_url.clone()?,
            cache: self.cache.clone().unwrap_or_else(|| PathBuf::from("isd-cache")),
            max_distance_km: self.max_distance_km,
            max_age_minutes: self.max_age_minutes,
            timeout_s: self.timeout_s,
            attempts: self.attempts,
            backoff_s: self.backoff_s,
        })
    }
}

fn default_isd_timeout() -> f64 {
    60.0
}
fn default_isd_attempts() -> u32 {
    4
}
fn default_isd_backoff() -> f64 {
    2.0
}

fn default_darksky_km() -> f64 {
    10.0
}
fn default_isd_km() -> f64 {
    30.0
}
fn default_isd_age() -> f64 {
    90.0
}

/// `[weather]` in the configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WeatherConfig {
    /// Providers in priority order; empty means the stage is not configured.
    pub providers: Vec<String>,
    /// Per-field priority, overriding `providers` (e.g. `visibility_km = ["isd", "darksky"]`).
    pub fields: BTreeMap<String, Vec<String>>,
    pub darksky: Option<DarkSkyConfig>,
    pub isd: Option<IsdConfig>,
    /// Open-Meteo's settings (defaults: the public archive, `era5`, the free tier's limits).
    pub open_meteo: Option<OpenMeteoConfig>,
    /// Compute the UV index where no provider has it.
    pub compute_uv: bool,
    pub ozone_du: f64,
}

impl Default for WeatherConfig {
    fn default() -> Self {
        WeatherConfig {
            providers: Vec::new(),
            fields: BTreeMap::new(),
            darksky: None,
            isd: None,
            open_meteo: None,
            compute_uv: true,
            ozone_du: uv::DEFAULT_OZONE_DU,
        }
    }
}

impl WeatherConfig {
    pub fn is_configured(&self) -> bool {
        !self.providers.is_empty()
    }

    /// Relative data paths are relative to the configuration file's folder.
    pub fn resolve_paths(&mut self, base: &Path) {
        if let Some(darksky) = &mut self.darksky {
            darksky.path = base.join(&darksky.path);
        }
        if let Some(isd) = &mut self.isd {
            isd.path = isd.path.as_ref().map(|p| base.join(p));
            if isd.base_url.is_some() {
                isd.cache = Some(base.join(isd.cache.as_deref().unwrap_or(Path::new("isd-cache"))));
            }
        }
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        // A provider's section without any order to use it in is a half-made configuration:
        // said now, once, rather than a stage that quietly does nothing.
        // (section, provider name)
        let sections: Vec<(&str, &str)> = [
            (("darksky", "darksky"), self.darksky.is_some()),
            (("isd", "isd"), self.isd.is_some()),
            (("open_meteo", open_meteo_provider::NAME), self.open_meteo.is_some()),
        ]
        .into_iter()
        .filter_map(|(names, set)| set.then_some(names))
        .collect();
        anyhow::ensure!(
            sections.is_empty() || !self.providers.is_empty() || !self.fields.is_empty(),
            "weather: [weather.{}] is set, but [weather] lists no providers: add providers = [{}] (their priority \
             order) to [weather], or remove the section",
            sections[0].0,
            sections.iter().map(|(_, name)| format!("\"{name}\"")).collect::<Vec<_>>().join(", ")
        );
        let known = |name: &String| PROVIDERS.contains(&name.as_str());
        for name in self.providers.iter().chain(self.fields.values().flatten()) {
            anyhow::ensure!(known(name), "weather: unknown provider '{name}' (known: {})", PROVIDERS.join(", "));
        }
        for field in self.fields.keys() {
            anyhow::ensure!(
                FIELDS.contains(&field.as_str()),
                "weather.fields: unknown field '{field}' (fields: {})",
                FIELDS.join(", ")
            );
        }
        let used = |name: &str| self.providers.iter().chain(self.fields.values().flatten()).any(|p| p == name);
        anyhow::ensure!(
            !used("darksky") || self.darksky.is_some(),
            "weather: provider darksky needs [weather.darksky] path = ..."
        );
        anyhow::ensure!(
            !used("isd") || self.isd.is_some(),
            "weather: provider isd needs [weather.isd] path = ... (files) or base_url = ... (a server)"
        );
        if let Some(isd) = &self.isd {
            anyhow::ensure!(
                isd.path.is_some() != isd.base_url.is_some(),
                "weather.isd: set path (ISD files) or base_url (a server with NOAA's layout), one of them"
            );
            anyhow::ensure!(isd.attempts > 0, "weather.isd.attempts must be at least 1");
            anyhow::ensure!(
                isd.timeout_s > 0.0 && isd.backoff_s >= 0.0,
                "weather.isd: timeout_s and backoff_s must be positive"
            );
        }
        anyhow::ensure!(self.ozone_du > 0.0, "weather.ozone_du must be positive");
        if let Some(open_meteo) = &self.open_meteo {
            open_meteo.validate()?;
        }
        Ok(())
    }

    /// Whether a provider appears in the default order or any field's.
    pub fn uses(&self, name: &str) -> bool {
        self.providers.iter().chain(self.fields.values().flatten()).any(|p| p == name)
    }

    /// The provider order for each field.
    fn priorities(&self) -> [Vec<&'static str>; 7] {
        let known = |names: &Vec<String>| -> Vec<&'static str> {
            names.iter().filter_map(|n| PROVIDERS.iter().copied().find(|p| p == n)).collect()
        };
        std::array::from_fn(|f| known(self.fields.get(FIELDS[f]).unwrap_or(&self.providers)))
    }
}

/// Size and count of a data path's files, so that new data outdates rows.
fn fingerprint(path: &Path) -> serde_json::Value {
    let mut bytes = 0_u64;
    let mut files = 0_u64;
    let mut add = |p: &Path| {
        if let Ok(meta) = std::fs::metadata(p) {
            bytes += meta.len();
            files += 1;
        }
    };
    if path.is_dir() {
        for entry in std::fs::read_dir(path).into_iter().flatten().flatten() {
            add(&entry.path());
        }
    } else {
        add(path);
    }
    serde_json::json!({ "path": path, "files": files, "bytes": bytes })
}

struct Loaded {
    providers: Vec<(&'static str, Arc<dyn WeatherProvider>)>,
    /// Also in `providers`; fetch what a batch needs before it is annotated.
    open_meteo: Option<Arc<OpenMeteo>>,
    isd_archive: Option<Arc<IsdArchive>>,
}

pub struct WeatherStage {
    config: Arc<WeatherConfig>,
    catalogue: Catalogue,
    /// Providers load their files on the first batch (not for `status`).
    loaded: Arc<OnceLock<Result<Arc<Loaded>, String>>>,
    /// Rows written by this process with no provider's value (for the run summary).
    uncovered: Arc<AtomicU64>,
}

impl WeatherStage {
    pub fn new(config: &WeatherConfig, catalogue: &Catalogue) -> anyhow::Result<Self> {
        config.validate()?;
        Ok(WeatherStage {
            config: Arc::new(config.clone()),
            catalogue: catalogue.clone(),
            loaded: Arc::new(OnceLock::new()),
            uncovered: Arc::default(),
        })
    }
}

fn load(config: &WeatherConfig, catalogue: &Catalogue) -> Result<Loaded, String> {
    if !config.is_configured() {
        return Err("no weather providers configured: add [weather] providers = [\"darksky\", \"isd\"] with their paths to the config (see docs/weather.md)".into());
    }
    let mut providers: Vec<(&'static str, Arc<dyn WeatherProvider>)> = Vec::new();
    if let Some(darksky) = &config.darksky {
        providers.push(("darksky", Arc::new(DarkSkyCache::load(&darksky.path, darksky.max_distance_km)?)));
    }
    let mut isd_archive = None;
    if let Some(isd) = &config.isd {
        if let Some(archive) = isd.archive() {
            let provider = Arc::new(IsdArchive::new(&archive)?);
            providers.push(("isd", Arc::clone(&provider) as Arc<dyn WeatherProvider>));
            isd_archive = Some(provider);
        } else if let Some(path) = &isd.path {
            providers.push(("isd", Arc::new(IsdFiles::load(path, isd.max_distance_km, isd.max_age_minutes)?)));
        }
    }
    let mut open_meteo = None;
    if config.uses("open-meteo") {
        let provider = Arc::new(OpenMeteo::new(&config.open_meteo.clone().unwrap_or_default(), catalogue)?);
        providers.push((open_meteo_provider::NAME, Arc::clone(&provider) as Arc<dyn WeatherProvider>));
        open_meteo = Some(provider);
    }
    Ok(Loaded { providers, open_meteo, isd_archive })
}

/// One letter per provider or method in `weather.field_sources` (see migrations/0003).
fn source_letter(source: &str) -> char {
    match source {
        "darksky" => 'd',
        "isd" => 'i',
        open_meteo_provider::NAME => 'o',
        COMPUTED_WITH_CLOUDS => 'c',
        COMPUTED_CLEAR_SKY => 's',
        _ => '?',
    }
}

/// Where each field came from, as text; few distinct combinations occur, so they are built
/// once per batch and shared.
#[derive(Default)]
struct SourceTexts {
    built: HashMap<FieldSources, (Value, Value)>,
    /// The last combination asked for: neighbouring frames nearly always repeat it.
    last: Option<(FieldSources, (Value, Value))>,
}

/// The provider or method of each field, `None` where none had a value.
type FieldSources = [Option<&'static str>; 7];

const COMPUTED_WITH_CLOUDS: &str = "computed:madronich2007+kasten-czeplak1980";
const COMPUTED_CLEAR_SKY: &str = "computed:madronich2007-clear-sky";

impl SourceTexts {
    /// (`source` summary, `field_sources` letters) for per-field sources.
    fn get(&mut self, sources: FieldSources) -> (Value, Value) {
        if let Some((last, texts)) = &self.last
            && *last == sources
        {
            return texts.clone();
        }
        let texts = self
            .built
            .entry(sources)
            .or_insert_with(|| {
                let mut summary: Vec<&str> = Vec::new();
                for source in sources.iter().flatten() {
                    let short = if source.starts_with("computed") { "computed" } else { source };
                    if !summary.contains(&short) {
                        summary.push(short);
                    }
                }
                let letters: String = sources.iter().map(|s| s.map_or('-', source_letter)).collect();
                let summary = if summary.is_empty() { Value::Null } else { Value::Text(summary.join("+").into()) };
                (summary, Value::Text(letters.into()))
            })
            .clone();
        self.last = Some((sources, texts.clone()));
        texts
    }
}

fn annotate(
    frame: &Frame,
    config: &WeatherConfig,
    loaded: &Loaded,
    priorities: &[Vec<&'static str>; 7],
    texts: &mut SourceTexts,
    uncovered: &AtomicU64,
) -> FrameOutcome {
    let (Some(lat), Some(lon)) = (frame.lat, frame.lon) else {
        return FrameOutcome::Failed {
            frame_id: frame.frame_id,
            error: "frame has no position (lat/lon)".into(),
            retryable: false,
        };
    };
    let time = frame.time.unix_seconds();
    let mut answers: Vec<(&'static str, FieldValues)> = Vec::with_capacity(loaded.providers.len());
    let mut notes = Vec::new();
    for (name, provider) in &loaded.providers {
        match provider.weather_at(lat, lon, time) {
            Ok(values) => answers.push((name, values)),
            Err(reason) => notes.push(format!("{name}: {reason}")),
        }
    }
    let mut values: FieldValues = [None; 7];
    let mut sources: [Option<&'static str>; 7] = [None; 7];
    // Asked once per provider and frame, only where it has no value.
    let mut unsettled: Vec<(&'static str, Option<Unsettled>)> = Vec::new();
    for (f, order) in priorities.iter().enumerate() {
        for wanted in order {
            let value = answers.iter().find(|(name, _)| name == wanted).and_then(|(_, v)| v[f]);
            if let Some(value) = value {
                values[f] = Some(value);
                sources[f] = Some(wanted);
                break;
            }
            let Some((_, provider)) = loaded.providers.iter().find(|(name, _)| name == wanted) else { continue };
            if !provider.supplies(f) {
                continue;
            }
            let state = match unsettled.iter().find(|(name, _)| name == wanted) {
                Some((_, state)) => state.clone(),
                None => {
                    let state = provider.unsettled_at(lat, lon, time);
                    unsettled.push((wanted, state.clone()));
                    state
                }
            };
            match state {
                None => continue, // final: the next provider may have it
                Some(Unsettled::Failed { reason, retryable }) => {
                    return FrameOutcome::Failed { frame_id: frame.frame_id, error: reason, retryable };
                }
                Some(Unsettled::Waiting(reason)) => {
                    // A failure elsewhere in the frame outranks waiting.
                    if let Some(Unsettled::Failed { reason, retryable }) = loaded.providers.iter().find_map(|(_, p)| {
                        p.unsettled_at(lat, lon, time).filter(|u| matches!(u, Unsettled::Failed { .. }))
                    }) {
                        return FrameOutcome::Failed { frame_id: frame.frame_id, error: reason, retryable };
                    }
                    return FrameOutcome::Waiting { frame_id: frame.frame_id, reason };
                }
            }
        }
    }
    const UV: usize = 2;
    const CLOUD: usize = 5;
    if values[UV].is_none() && config.compute_uv {
        // The sun stage's altitude when it ran (it runs first), else computed here.
        // Needed column 0: the sun's altitude (WEATHER_TABLE.needs).
        let altitude = frame.upstream_real(0).map(Ok).unwrap_or_else(|| {
            let time = Ut1JulianDate::from_utc(frame.time);
            solar::sun_position(time, lat, lon, frame.alt_m.unwrap_or(0.0), Atmosphere::default())
                .map(|sun| sun.altitude_deg)
        });
        if let Ok(altitude) = altitude {
            values[UV] = Some(uv::uv_index(altitude, values[CLOUD], config.ozone_du));
            sources[UV] = Some(if values[CLOUD].is_some() { COMPUTED_WITH_CLOUDS } else { COMPUTED_CLEAR_SKY });
        }
    }
    if values.iter().any(Option::is_none) {
        let missing: Vec<&str> = FIELDS.iter().zip(&values).filter(|(_, v)| v.is_none()).map(|(n, _)| *n).collect();
        notes.insert(0, format!("no value for {}", missing.join(", ")));
    }
    let covered = sources.iter().flatten().any(|s| !s.starts_with("computed"));
    if !covered {
        uncovered.fetch_add(1, Ordering::Relaxed);
    }
    let (summary, field_sources) = texts.get(sources);
    let mut row: Vec<Value> = values.iter().map(|v| (*v).into()).collect();
    row.push(summary);
    row.push(field_sources);
    row.push(if notes.is_empty() { Value::Null } else { Value::Text(notes.join("; ").into()) });
    FrameOutcome::Done { frame_id: frame.frame_id, values: row }
}

impl WeatherStage {
    /// The providers, loaded on first use (off the async threads: files are read).
    async fn providers(&self) -> Result<Arc<Loaded>, BatchError> {
        let loaded = match self.loaded.get() {
            Some(loaded) => loaded.clone(),
            None => {
                let (config, catalogue, cell) =
                    (Arc::clone(&self.config), self.catalogue.clone(), Arc::clone(&self.loaded));
                tokio::task::spawn_blocking(move || {
                    cell.get_or_init(|| load(&config, &catalogue).map(Arc::new)).clone()
                })
                .await
                .map_err(|e| BatchError::Fail(format!("weather worker panicked: {e}")))?
            }
        };
        loaded.map_err(|e| BatchError::Stop(format!("weather: {e}")))
    }
}

#[async_trait::async_trait]
impl Stage for WeatherStage {
    fn table(&self) -> &'static StageTable {
        &WEATHER_TABLE
    }

    fn version(&self) -> u32 {
        WEATHER_STAGE_VERSION
    }

    fn reads_files(&self) -> bool {
        false
    }

    fn params(&self) -> serde_json::Value {
        let config = &self.config;
        serde_json::json!({
            "priorities": config.priorities(),
            "darksky": config.darksky.as_ref().map(|d| (fingerprint(&d.path), d.max_distance_km)),
            "isd": config.isd.as_ref().map(|i| match (&i.path, &i.base_url) {
                (Some(path), _) => serde_json::json!((fingerprint(path), i.max_distance_km, i.max_age_minutes)),
                (None, base_url) => serde_json::json!((base_url, i.max_distance_km, i.max_age_minutes)),
            }),
            "open_meteo": config.uses("open-meteo").then(|| {
                let om = config.open_meteo.clone().unwrap_or_default();
                (om.base_url, om.model, om.grid_deg)
            }),
            "compute_uv": config.compute_uv,
            "ozone_du": config.ozone_du,
        })
    }

    /// Open-Meteo's requests for every pending frame, decided and sent before the first
    /// batch (the same whatever the batch size, and what `run --plan` prints).
    async fn before_batches(&self, pending: &Selection) -> Result<(), String> {
        if !self.config.uses(open_meteo_provider::NAME) {
            return Ok(());
        }
        let loaded = self.providers().await.map_err(|e| e.to_string())?;
        let Some(open_meteo) = &loaded.open_meteo else { return Ok(()) };
        let scan = self.catalogue.pending_scan(pending.clone()).map_err(|e| e.to_string())?;
        match open_meteo.prepare_selection(&*scan).await {
            Ok(()) => Ok(()),
            Err(FetchError::Stop(reason)) => Err(reason),
            // Failed requests are recorded per grid-point day and fail their frames; this is
            // the catalogue failing to answer: the batches try again.
            Err(FetchError::Transient(reason) | FetchError::Refused(reason)) => {
                tracing::warn!("weather: preparing the run's Open-Meteo requests failed: {reason}");
                Ok(())
            }
        }
    }

    fn summary_note(&self) -> Option<String> {
        let uncovered = self.uncovered.load(Ordering::Relaxed);
        (uncovered > 0).then(|| format!("{uncovered} without any provider's value: NULL, the note says why"))
    }

    async fn process(&self, frames: Arc<[Frame]>) -> Result<Vec<FrameOutcome>, BatchError> {
        let config = Arc::clone(&self.config);
        let loaded = self.providers().await?;
        let points: Vec<(f64, f64, f64)> =
            frames.iter().filter_map(|f| Some((f.lat?, f.lon?, f.time.unix_seconds()))).collect();
        let batch_error = |error| match error {
            FetchError::Transient(message) => BatchError::Retry(message),
            FetchError::Stop(message) => BatchError::Stop(message),
            FetchError::Refused(message) => BatchError::Fail(message),
        };
        if let Some(open_meteo) = &loaded.open_meteo {
            open_meteo.prepare(&points).await.map_err(batch_error)?;
        }
        if let Some(isd) = &loaded.isd_archive {
            isd.prepare(&points).await.map_err(batch_error)?;
        }
        let uncovered = Arc::clone(&self.uncovered);
        tokio::task::spawn_blocking(move || {
            let priorities = config.priorities();
            let mut texts = SourceTexts::default();
            frames.iter().map(|frame| annotate(frame, &config, &loaded, &priorities, &mut texts, &uncovered)).collect()
        })
        .await
        .map_err(|e| BatchError::Fail(format!("weather worker panicked: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_columns_start_with_the_fields_in_order() {
        let names: Vec<&str> = WEATHER_TABLE.column_names().take(FIELDS.len()).collect();
        assert_eq!(names, FIELDS.as_slice());
    }

    #[test]
    fn source_letters_and_summary() {
        let mut texts = SourceTexts::default();
        let sources =
            [Some("isd"), Some("isd"), Some(COMPUTED_WITH_CLOUDS), Some("darksky"), None, Some("darksky"), Some("isd")];
        let (summary, letters) = texts.get(sources);
        assert_eq!(summary, Value::Text("isd+computed+darksky".into()));
        assert_eq!(letters, Value::Text("iicd-di".into()));
        assert_eq!(texts.get([None; 7]), (Value::Null, Value::Text("-------".into())));
    }

    #[test]
    fn priorities_follow_overrides() {
        let mut config = WeatherConfig { providers: vec!["darksky".into(), "isd".into()], ..WeatherConfig::default() };
        config.fields.insert("visibility_km".into(), vec!["isd".into()]);
        let priorities = config.priorities();
        assert_eq!(priorities[0], vec!["darksky", "isd"]);
        assert_eq!(priorities[1], vec!["isd"]);
    }
}
