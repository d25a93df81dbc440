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
//!
//! The conditions (version 2): what falls (`precip_type`), the source's present-weather code
//! and its WMO table, one `condition` class for filtering, snowfall, snow depth and the road's
//! surface, each from the first provider in `precipitation_mm_h`'s order that has it
//! (`condition_sources`: present weather, snowfall, snow depth, road), the classes by the pure
//! rules of [`crate::weather::conditions`] over the merged values.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};

use serde::{Deserialize, Serialize};

use crate::contract::{
    BatchError, Column, ColumnRef, Frame, FrameOutcome, Index, Measure, Need, PendingFrames, Selection, StageTable,
    Test, Value,
};
use crate::solar::{self, Atmosphere};
use crate::stage::Stage;
use crate::timescale::Ut1JulianDate;
use crate::weather::conditions::{
    self, CodeTable, Condition, ConditionInputs, PrecipType, ROAD_LOOKBACK_H, RoadHour, RoadSurface,
};
use crate::weather::isd_archive::{IsdArchive, IsdArchiveConfig};
use crate::weather::open_meteo_provider::{self, FetchError, OpenMeteo, OpenMeteoConfig};
use crate::weather::providers::{
    Answer, DarkSkyCache, FIELDS, FieldValues, IsdFiles, NoWeather, ROAD_HOURS, Unsettled, WeatherProvider,
};
use crate::weather::store::WeatherStore;
use crate::weather::uv;

/// Version 1: Dark Sky cache and ISD files, per-field priority, computed UV. Version 2: the
/// conditions (precipitation type, present weather, condition, snow, road surface).
pub const WEATHER_STAGE_VERSION: u32 = 2;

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
        // What falls now (weather::conditions::precip_type); NULL: the sources cannot tell.
        Column::text("precip_type")
            .check(
                "precip_type = 'none' OR precip_type = 'drizzle' OR precip_type = 'rain' \
                 OR precip_type = 'freezing_rain' OR precip_type = 'sleet' OR precip_type = 'snow' \
                 OR precip_type = 'hail'",
            )
            .label("precip_type")
            .category()
            .since(1)
            .titled("Precipitation type", "what falls now"),
        // The source's present-weather code as given, and its WMO code table.
        Column::integer("weather_code")
            .check("weather_code BETWEEN 0 AND 99")
            .label("weather_code")
            .since(1)
            .titled("Present weather code", "WMO code"),
        Column::text("weather_code_table")
            .check("weather_code_table IN ('wmo4677', 'wmo4680')")
            .label("weather_code_table")
            .category()
            .since(1)
            .titled("Present weather code table", "WMO table"),
        // One class for filtering (weather::conditions::condition).
        Column::text("condition")
            .check(
                "condition = 'clear' OR condition = 'partly_cloudy' OR condition = 'overcast' OR condition = 'fog' \
                 OR condition = 'drizzle' OR condition = 'rain' OR condition = 'freezing_rain' \
                 OR condition = 'sleet' OR condition = 'snow' OR condition = 'thunderstorm'",
            )
            .label("condition")
            .category()
            .since(1)
            .titled("Condition", "one class"),
        Column::real("snowfall_cm_h")
            .check("snowfall_cm_h >= 0")
            .label("snowfall_cm_h")
            .since(1)
            .titled("Snowfall", "cm per hour"),
        Column::real("snow_depth_cm")
            .check("snow_depth_cm >= 0")
            .label("snow_depth_cm")
            .since(1)
            .titled("Snow depth", "cm"),
        // weather::conditions::road_surface over the hours before the frame.
        Column::text("road_surface")
            .check("road_surface = 'dry' OR road_surface = 'wet' OR road_surface = 'snow' OR road_surface = 'ice'")
            .label("road_surface")
            .category()
            .since(1)
            .titled("Road surface", "dry, wet, snow, ice"),
        // One letter per condition input, in this order: present weather (code or type),
        // snowfall, snow depth, road surface; letters as in field_sources. NULL on rows of
        // version 1.
        Column::text("condition_sources").check("length(condition_sources) = 4"),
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
        // The conditions' shares: of the frames with a class.
        Measure::count("condition_frames", "condition"),
        Measure::count("snow_frames", "condition").is("snow"),
        Measure::count("fog_frames", "condition").is("fog"),
        Measure::count("snowy_night_frames", "condition").is("snow").with_upstream(0, Test::Below(-6.0)),
        Measure::count("road_surface_frames", "road_surface"),
        Measure::count("wet_road_frames", "road_surface").is("wet"),
        Measure::count("snowy_road_frames", "road_surface").is("snow"),
        Measure::count("icy_road_frames", "road_surface").is("ice"),
    ],
    indexes: &[
        // The snowy listings (docs/queries.sql: snowy_night_frames) page through these.
        Index::partial("weather_snowy", "frame_id", "condition = 'snow'"),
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

    /// Whether a provider the stage uses asks a server as frames need it: Open-Meteo, or
    /// ISD with a `base_url`.
    pub fn asks_servers(&self) -> bool {
        self.uses(open_meteo_provider::NAME)
            || (self.uses("isd") && self.isd.as_ref().is_some_and(|isd| isd.base_url.is_some()))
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
    /// The catalogue's weather cache (Open-Meteo's hours, claims and call ledger).
    cache: Arc<dyn WeatherStore>,
    /// The catalogue's pending frames, which Open-Meteo's requests are planned from.
    pending: Arc<dyn PendingFrames>,
    /// Providers load their files on the first batch (not for `status`).
    loaded: Arc<OnceLock<Result<Arc<Loaded>, String>>>,
    /// Rows written by this process with no provider's value (for the run summary).
    uncovered: Arc<AtomicU64>,
}

impl WeatherStage {
    pub fn new(
        config: &WeatherConfig,
        cache: Arc<dyn WeatherStore>,
        pending: Arc<dyn PendingFrames>,
    ) -> anyhow::Result<Self> {
        config.validate()?;
        Ok(WeatherStage {
            config: Arc::new(config.clone()),
            cache,
            pending,
            loaded: Arc::new(OnceLock::new()),
            uncovered: Arc::default(),
        })
    }
}

/// What a configuration without weather providers needs (the README's provider first).
pub const NOT_CONFIGURED: &str = "add [weather] providers = [\"open-meteo\"] to the configuration file (--config), or \
     \"darksky\" / \"isd\" with their paths (docs/weather.md)";

fn load(config: &WeatherConfig, cache: Arc<dyn WeatherStore>) -> Result<Loaded, String> {
    if !config.is_configured() {
        return Err(format!("no weather providers configured: {NOT_CONFIGURED}"));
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
        let provider = Arc::new(OpenMeteo::new(&config.open_meteo.clone().unwrap_or_default(), cache)?);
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

/// Texts built once per distinct key and shared: few distinct combinations of sources occur.
struct BuiltTexts<K, V> {
    built: HashMap<K, V>,
    /// The last key asked for: neighbouring frames nearly always repeat it.
    last: Option<(K, V)>,
}

impl<K, V> Default for BuiltTexts<K, V> {
    fn default() -> Self {
        BuiltTexts { built: HashMap::new(), last: None }
    }
}

impl<const N: usize, V: Clone> BuiltTexts<[Option<&'static str>; N], V> {
    fn get(&mut self, key: [Option<&'static str>; N], build: impl FnOnce([Option<&'static str>; N]) -> V) -> V {
        // The names are the providers' constants: the same names are the same pointers, so
        // the repeat is recognised without comparing the texts (a name compared by content
        // costs a `memcmp` per source per frame).
        let identical = |a: &Option<&'static str>, b: &Option<&'static str>| match (a, b) {
            (Some(a), Some(b)) => std::ptr::eq(*a, *b) || a == b,
            (None, None) => true,
            _ => false,
        };
        if let Some((last, value)) = &self.last
            && last.iter().zip(&key).all(|(a, b)| identical(a, b))
        {
            return value.clone();
        }
        let value = self.built.entry(key).or_insert_with(|| build(key)).clone();
        self.last = Some((key, value.clone()));
        value
    }
}

/// Where each field and condition came from, as text, built once per batch and shared.
#[derive(Default)]
struct SourceTexts {
    fields: BuiltTexts<FieldSources, (Value, Value)>,
    /// `condition_sources`.
    conditions: BuiltTexts<ConditionSources, Value>,
    categories: CategoryTexts,
}

/// The provider of each condition input (present weather, snowfall, snow depth, road).
type ConditionSources = [Option<&'static str>; 4];

/// The category columns' texts, made once: every row shares them (a clone is a reference
/// count, not an allocation per frame).
struct CategoryTexts {
    precip_type: [Value; 7],
    code_table: [Value; 2],
    condition: [Value; 10],
    road_surface: [Value; 4],
}

impl Default for CategoryTexts {
    fn default() -> Self {
        let text = |s: &str| Value::Text(s.into());
        CategoryTexts {
            precip_type: PrecipType::ALL.map(|t| text(t.as_str())),
            code_table: CodeTable::ALL.map(|t| text(t.as_str())),
            condition: Condition::ALL.map(|c| text(c.as_str())),
            road_surface: RoadSurface::ALL.map(|r| text(r.as_str())),
        }
    }
}

impl CategoryTexts {
    // The enums are listed in `ALL` in declaration order (tested), so `as usize` indexes it.
    fn precip_type(&self, value: Option<PrecipType>) -> Value {
        value.map_or(Value::Null, |v| self.precip_type[v as usize].clone())
    }
    fn code_table(&self, value: Option<CodeTable>) -> Value {
        value.map_or(Value::Null, |v| self.code_table[v as usize].clone())
    }
    fn condition(&self, value: Option<Condition>) -> Value {
        value.map_or(Value::Null, |v| self.condition[v as usize].clone())
    }
    fn road_surface(&self, value: Option<RoadSurface>) -> Value {
        value.map_or(Value::Null, |v| self.road_surface[v as usize].clone())
    }
}

/// The provider or method of each field, `None` where none had a value.
type FieldSources = [Option<&'static str>; 7];

const COMPUTED_WITH_CLOUDS: &str = "computed:madronich2007+kasten-czeplak1980";
const COMPUTED_CLEAR_SKY: &str = "computed:madronich2007-clear-sky";

impl SourceTexts {
    /// (`source` summary, `field_sources` letters) for per-field sources.
    fn get(&mut self, sources: FieldSources) -> (Value, Value) {
        self.fields.get(sources, |sources| {
            let mut summary: Vec<&str> = Vec::new();
            for source in sources.iter().flatten() {
                let short = if source.starts_with("computed") { "computed" } else { source };
                if !summary.contains(&short) {
                    summary.push(short);
                }
            }
            let summary = if summary.is_empty() { Value::Null } else { Value::Text(summary.join("+").into()) };
            (summary, letters(&sources))
        })
    }

    /// `condition_sources`' letters.
    fn condition_letters(&mut self, sources: ConditionSources) -> Value {
        self.conditions.get(sources, |sources| letters(&sources))
    }
}

/// One letter per source ([`source_letter`]), `-` for none.
fn letters(sources: &[Option<&'static str>]) -> Value {
    let letters: String = sources.iter().map(|s| s.map_or('-', source_letter)).collect();
    Value::Text(letters.into())
}

/// Asks each provider at most once per frame whether its answer there is final.
struct Settling<'a> {
    loaded: &'a Loaded,
    at: (f64, f64, f64),
    /// The answers so far, one slot per provider (no allocation per frame).
    asked: [Option<(&'static str, Option<Unsettled>)>; PROVIDERS.len()],
}

impl<'a> Settling<'a> {
    fn new(loaded: &'a Loaded, at: (f64, f64, f64)) -> Self {
        Settling { loaded, at, asked: Default::default() }
    }

    fn state(&mut self, name: &'static str, provider: &dyn WeatherProvider) -> Option<Unsettled> {
        if let Some((_, state)) = self.asked.iter().flatten().find(|(asked, _)| *asked == name) {
            return state.clone();
        }
        let (lat, lon, time) = self.at;
        let state = provider.unsettled_at(lat, lon, time);
        if let Some(slot) = self.asked.iter_mut().find(|slot| slot.is_none()) {
            *slot = Some((name, state.clone()));
        }
        state
    }

    /// The frame's outcome where a provider's answer is not final: it fails as the request
    /// did, or waits; a failure anywhere in the frame outranks waiting.
    fn outcome(&self, frame: &Frame, state: Unsettled) -> FrameOutcome {
        let (lat, lon, time) = self.at;
        match state {
            Unsettled::Failed { reason, retryable } => {
                FrameOutcome::Failed { frame_id: frame.frame_id, error: reason, retryable }
            }
            Unsettled::Waiting(reason) => {
                if let Some(Unsettled::Failed { reason, retryable }) =
                    self.loaded.providers.iter().find_map(|(_, p)| {
                        p.unsettled_at(lat, lon, time).filter(|u| matches!(u, Unsettled::Failed { .. }))
                    })
                {
                    return FrameOutcome::Failed { frame_id: frame.frame_id, error: reason, retryable };
                }
                FrameOutcome::Waiting { frame_id: frame.frame_id, reason }
            }
        }
    }
}

/// A present-weather code and its table.
type WeatherCode = (u8, CodeTable);

/// The condition inputs picked from the providers' answers, each with its provider.
#[derive(Default)]
struct PickedConditions {
    /// The code (with its table) and the source's own type, from one provider.
    present: Option<(&'static str, Option<WeatherCode>, Option<PrecipType>)>,
    snowfall_cm_h: Option<(&'static str, f64)>,
    snow_depth_cm: Option<(&'static str, f64)>,
    /// The answers (indices into the frame's answers) that give conditions, the road's hours
    /// among them, in precipitation's order; at most one per provider.
    with_conditions: [Option<usize>; PROVIDERS.len()],
}

/// What [`annotate`] keeps between the frames of a batch: the texts, built once; the room
/// for the providers' answers, their refusals and the frame's note, allocated once; the last
/// road decision, which neighbouring frames (the same place and hour) share.
#[derive(Default)]
struct Scratch {
    texts: SourceTexts,
    answers: Vec<(&'static str, Answer)>,
    refusals: Vec<(&'static str, NoWeather)>,
    note: String,
    last_road: Option<([RoadHour; ROAD_HOURS], Option<RoadSurface>)>,
}

/// Appends one note to a frame's `notes`, `; ` between them: written in place, where a
/// vector of formatted notes joined cost a few allocations a frame (a quarter to two fifths
/// of the benchmark city's frames have notes: its trips leave the weather cache's grid).
fn add_note(notes: &mut String, note: std::fmt::Arguments<'_>) {
    use std::fmt::Write;
    if !notes.is_empty() {
        notes.push_str("; ");
    }
    notes.write_fmt(note).expect("a String takes any text");
}

impl Scratch {
    /// [`conditions::road_surface`] of `hours`, or the last frame's where its hours were these.
    fn road_surface(
        last: &mut Option<([RoadHour; ROAD_HOURS], Option<RoadSurface>)>,
        hours: [RoadHour; ROAD_HOURS],
    ) -> Option<RoadSurface> {
        match last {
            Some((seen, surface)) if *seen == hours => *surface,
            _ => {
                let surface = conditions::road_surface(&hours);
                *last = Some((hours, surface));
                surface
            }
        }
    }
}

fn annotate(
    frame: &Frame,
    config: &WeatherConfig,
    loaded: &Loaded,
    priorities: &[Vec<&'static str>; 7],
    scratch: &mut Scratch,
    uncovered: &AtomicU64,
) -> FrameOutcome {
    let Scratch { texts, answers, refusals, note, last_road } = scratch;
    let (Some(lat), Some(lon)) = (frame.lat, frame.lon) else {
        return FrameOutcome::Failed {
            frame_id: frame.frame_id,
            error: "frame has no position (lat/lon)".into(),
            retryable: false,
        };
    };
    let time = frame.time.unix_seconds();
    answers.clear();
    refusals.clear();
    for (name, provider) in &loaded.providers {
        match provider.weather_at(lat, lon, time) {
            Ok(answer) => answers.push((name, answer)),
            Err(reason) => refusals.push((name, reason)),
        }
    }
    let mut values: FieldValues = [None; 7];
    let mut sources: [Option<&'static str>; 7] = [None; 7];
    let mut settling = Settling::new(loaded, (lat, lon, time));
    for (f, order) in priorities.iter().enumerate() {
        for wanted in order {
            let value = answers.iter().find(|(name, _)| name == wanted).and_then(|(_, a)| a.values[f]);
            if let Some(value) = value {
                values[f] = Some(value);
                sources[f] = Some(wanted);
                break;
            }
            let Some((_, provider)) = loaded.providers.iter().find(|(name, _)| name == wanted) else { continue };
            if !provider.supplies(f) {
                continue;
            }
            // Final: the next provider may have it.
            if let Some(state) = settling.state(wanted, provider.as_ref()) {
                return settling.outcome(frame, state);
            }
        }
    }
    const PRECIPITATION: usize = 0;
    const VISIBILITY: usize = 1;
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
    // The conditions: each input from the first provider in precipitation's order that has
    // it, with the same rule for answers that are not final as the fields'.
    let mut picked = PickedConditions::default();
    for &wanted in &priorities[PRECIPITATION] {
        let Some((_, provider)) = loaded.providers.iter().find(|(name, _)| *name == wanted) else { continue };
        if !provider.supplies_conditions() {
            continue;
        }
        let Some(index) = answers.iter().position(|(name, _)| *name == wanted) else {
            if let Some(state) = settling.state(wanted, provider.as_ref()) {
                return settling.outcome(frame, state);
            }
            continue;
        };
        let given = &answers[index].1.conditions;
        if picked.present.is_none() && (given.weather_code.is_some() || given.precip_type.is_some()) {
            picked.present = Some((wanted, given.weather_code, given.precip_type));
        }
        if picked.snowfall_cm_h.is_none() {
            picked.snowfall_cm_h = given.snowfall_cm_h.map(|v| (wanted, v));
        }
        if picked.snow_depth_cm.is_none() {
            picked.snow_depth_cm = given.snow_depth_cm.map(|v| (wanted, v));
        }
        if let Some(slot) = picked.with_conditions.iter_mut().find(|slot| slot.is_none()) {
            *slot = Some(index);
        }
    }
    let (weather_code, source_type) = picked.present.map_or((None, None), |(_, code, t)| (code, t));
    let inputs = ConditionInputs {
        present: weather_code.and_then(|(code, table)| table.decode(code)),
        precip_type: source_type,
        precipitation_mm_h: values[PRECIPITATION],
        cloud_cover_pct: values[CLOUD],
        visibility_km: values[VISIBILITY],
    };
    let precip_type = conditions::precip_type(&inputs);
    let condition = conditions::condition(&inputs);
    let snow_depth = picked.snow_depth_cm.map(|(_, v)| v);
    // The first provider (in the same order) whose hours decide the road; snow lying from
    // wherever it came.
    let road = picked.with_conditions.iter().flatten().find_map(|&index| {
        let (name, answer) = &answers[index];
        let mut hours = answer.conditions.road;
        hours[0].snow_depth_cm = hours[0].snow_depth_cm.or(snow_depth);
        Scratch::road_surface(last_road, hours).map(|surface| (*name, surface))
    });
    // The note: the fields without a value, why each provider without an answer had none,
    // then what the conditions could not decide.
    note.clear();
    let mut missing = FIELDS.iter().zip(&values).filter(|(_, v)| v.is_none()).map(|(name, _)| *name);
    if let Some(first) = missing.next() {
        add_note(note, format_args!("no value for {first}"));
        missing.for_each(|name| {
            note.push_str(", ");
            note.push_str(name);
        });
    }
    for (name, reason) in refusals.iter() {
        add_note(note, format_args!("{name}: {reason}"));
    }
    if let Some((code, table)) = weather_code
        && inputs.present.is_none()
    {
        add_note(note, format_args!("weather code {code:02} is not in {}", table.as_str()));
    }
    if precip_type.is_none() && (inputs.present.is_some() || values[PRECIPITATION].is_some()) {
        add_note(note, format_args!("precipitation of a type no source gives: no precip_type or condition"));
    }
    if road.is_none() && picked.with_conditions[0].is_some() {
        add_note(
            note,
            format_args!("road_surface: the {ROAD_LOOKBACK_H} hours before the frame are too incomplete to decide"),
        );
    }
    let covered = sources.iter().flatten().any(|s| !s.starts_with("computed"));
    if !covered {
        uncovered.fetch_add(1, Ordering::Relaxed);
    }
    let (summary, field_sources) = texts.get(sources);
    let condition_sources = texts.condition_letters([
        picked.present.map(|(name, _, _)| name),
        picked.snowfall_cm_h.map(|(name, _)| name),
        picked.snow_depth_cm.map(|(name, _)| name),
        road.map(|(name, _)| name),
    ]);
    let categories = &texts.categories;
    let mut row = WEATHER_TABLE.row();
    for (column, value) in FIELD_COLUMNS.into_iter().zip(values) {
        row.set(column, value);
    }
    row.set(SOURCE, summary)
        .set(FIELD_SOURCES, field_sources)
        .set(NOTE, if note.is_empty() { Value::Null } else { Value::Text(note.as_str().into()) })
        .set(PRECIP_TYPE, categories.precip_type(precip_type))
        .set(WEATHER_CODE, weather_code.map_or(Value::Null, |(code, _)| Value::Integer(i64::from(code))))
        .set(WEATHER_CODE_TABLE, categories.code_table(weather_code.map(|(_, table)| table)))
        .set(CONDITION, categories.condition(condition))
        .set(SNOWFALL, picked.snowfall_cm_h.map(|(_, v)| v))
        .set(SNOW_DEPTH, snow_depth)
        .set(ROAD_SURFACE, categories.road_surface(road.map(|(_, surface)| surface)))
        .set(CONDITION_SOURCES, condition_sources);
    FrameOutcome::Done { frame_id: frame.frame_id, values: row.finish() }
}

// The weather table's columns, by name.
/// The columns of the seven fields, in [`FIELDS`] order (named by it).
const FIELD_COLUMNS: [ColumnRef; 7] = [
    WEATHER_TABLE.column(FIELDS[0]),
    WEATHER_TABLE.column(FIELDS[1]),
    WEATHER_TABLE.column(FIELDS[2]),
    WEATHER_TABLE.column(FIELDS[3]),
    WEATHER_TABLE.column(FIELDS[4]),
    WEATHER_TABLE.column(FIELDS[5]),
    WEATHER_TABLE.column(FIELDS[6]),
];
const SOURCE: ColumnRef = WEATHER_TABLE.column("source");
const FIELD_SOURCES: ColumnRef = WEATHER_TABLE.column("field_sources");
const NOTE: ColumnRef = WEATHER_TABLE.column("note");
const PRECIP_TYPE: ColumnRef = WEATHER_TABLE.column("precip_type");
const WEATHER_CODE: ColumnRef = WEATHER_TABLE.column("weather_code");
const WEATHER_CODE_TABLE: ColumnRef = WEATHER_TABLE.column("weather_code_table");
const CONDITION: ColumnRef = WEATHER_TABLE.column("condition");
const SNOWFALL: ColumnRef = WEATHER_TABLE.column("snowfall_cm_h");
const SNOW_DEPTH: ColumnRef = WEATHER_TABLE.column("snow_depth_cm");
const ROAD_SURFACE: ColumnRef = WEATHER_TABLE.column("road_surface");
const CONDITION_SOURCES: ColumnRef = WEATHER_TABLE.column("condition_sources");

impl WeatherStage {
    /// The providers, loaded on first use (off the async threads: files are read).
    async fn providers(&self) -> Result<Arc<Loaded>, BatchError> {
        let loaded = match self.loaded.get() {
            Some(loaded) => loaded.clone(),
            None => {
                let (config, cache, cell) =
                    (Arc::clone(&self.config), Arc::clone(&self.cache), Arc::clone(&self.loaded));
                tokio::task::spawn_blocking(move || cell.get_or_init(|| load(&config, cache).map(Arc::new)).clone())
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

    /// One batch at a time where every provider answers from memory: a frame's lookup takes
    /// about a microsecond, far less than its claim and write on their own threads. Where a
    /// provider asks a server (Open-Meteo, ISD over HTTP), batches wait on it, and as many
    /// as the run's workers overlap their requests.
    fn batches_at_once(&self) -> Option<usize> {
        (!self.config.asks_servers()).then_some(1)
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
            // The road-surface rule's hours (weather::conditions).
            "road_lookback_h": ROAD_LOOKBACK_H,
            "road_wet_hours_after": conditions::WET_HOURS_AFTER,
        })
    }

    fn not_configured(&self) -> Option<String> {
        (!self.config.is_configured()).then(|| NOT_CONFIGURED.to_string())
    }

    /// Open-Meteo's requests for every pending frame, decided and sent before the first
    /// batch (the same whatever the batch size, and what `run --plan` prints).
    async fn before_batches(&self, pending: &Selection) -> Result<(), String> {
        if !self.config.uses(open_meteo_provider::NAME) {
            return Ok(());
        }
        let loaded = self.providers().await.map_err(|e| e.to_string())?;
        let Some(open_meteo) = &loaded.open_meteo else { return Ok(()) };
        let scan = self.pending.pending_scan(pending.clone()).map_err(|e| e.to_string())?;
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
            let mut scratch = Scratch::default();
            frames
                .iter()
                .map(|frame| annotate(frame, &config, &loaded, &priorities, &mut scratch, &uncovered))
                .collect()
        })
        .await
        .map_err(|e| BatchError::Fail(format!("weather worker panicked: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::FrameKind;
    use crate::timescale::UtcNanos;
    use crate::weather::conditions::RoadHour;
    use crate::weather::providers::{Conditions, NoWeather, ROAD_HOURS};

    /// A provider that answers every frame alike, or knows nothing and says whether that is
    /// final.
    struct Fixed {
        name: &'static str,
        answer: Option<Answer>,
        unsettled: Option<Unsettled>,
    }

    impl WeatherProvider for Fixed {
        fn name(&self) -> &'static str {
            self.name
        }
        fn weather_at(&self, _lat: f64, _lon: f64, _time: f64) -> Result<Answer, NoWeather> {
            self.answer.ok_or_else(|| NoWeather::NoReport("nothing here".into()))
        }
        fn unsettled_at(&self, _lat: f64, _lon: f64, _time: f64) -> Option<Unsettled> {
            self.unsettled.clone()
        }
    }

    fn frame() -> Frame {
        Frame {
            frame_id: 7,
            trip_pk: 1,
            trip_id: "trip".into(),
            sensor: "cam".into(),
            kind: FrameKind::Image,
            time: UtcNanos::parse_rfc3339("2019-01-21T16:30:00Z").unwrap(),
            lat: Some(40.44),
            lon: Some(-79.99),
            alt_m: Some(300.0),
            heading_deg: None,
            path: None,
            upstream: vec![Value::Real(20.0)],
        }
    }

    /// Hours 0..=6 before the frame, all at `temperature_c` with `mm_h` of `precip_type`.
    fn road(mm_h: f64, precip_type: Option<PrecipType>, temperature_c: f64) -> [RoadHour; ROAD_HOURS] {
        std::array::from_fn(|k| RoadHour {
            hours_before: k as u32,
            precipitation_mm_h: Some(mm_h),
            precip_type,
            temperature_c: Some(temperature_c),
            snow_depth_cm: None,
        })
    }

    /// Dark Sky-like: rain by its own type now, no code, no snow depth; dry in the hours
    /// before at +1 C (synthetic: the road rule reads the hours, the condition the frame's).
    fn darksky_rain() -> Fixed {
        let rain = Some(PrecipType::Rain);
        let dry = road(0.0, Some(PrecipType::None), 1.0);
        let conditions = Conditions { precip_type: rain, road: dry, ..Conditions::default() };
        let values = [Some(0.5), Some(10.0), Some(1.0), Some(3.0), Some(90.0), Some(100.0), Some(4.0)];
        Fixed { name: "darksky", answer: Some(Answer { values, conditions }), unsettled: None }
    }

    /// ISD-like: a manual snow code (4677 71), 20 cm of snow lying, 1 cm/h falling, at -4 C.
    fn isd_snow() -> Fixed {
        let conditions = Conditions {
            weather_code: Some((71, CodeTable::Wmo4677)),
            snowfall_cm_h: Some(1.0),
            snow_depth_cm: Some(20.0),
            road: road(0.8, Some(PrecipType::Snow), -4.0),
            ..Conditions::default()
        };
        let values = [Some(0.8), Some(2.0), None, Some(-4.0), Some(85.0), Some(100.0), Some(3.0)];
        Fixed { name: "isd", answer: Some(Answer { values, conditions }), unsettled: None }
    }

    fn run(providers: Vec<Fixed>) -> FrameOutcome {
        run_with(providers, &mut Scratch::default())
    }

    /// [`run`], with what a batch's frames before this one left in `scratch`.
    fn run_with(providers: Vec<Fixed>, scratch: &mut Scratch) -> FrameOutcome {
        let order: Vec<&'static str> = providers.iter().map(|p| p.name).collect();
        let config =
            WeatherConfig { providers: order.iter().map(|n| n.to_string()).collect(), ..WeatherConfig::default() };
        let loaded = Loaded {
            providers: providers.into_iter().map(|p| (p.name, Arc::new(p) as Arc<dyn WeatherProvider>)).collect(),
            open_meteo: None,
            isd_archive: None,
        };
        let priorities = config.priorities();
        annotate(&frame(), &config, &loaded, &priorities, scratch, &AtomicU64::new(0))
    }

    /// A provider whose hours before the frame change with the frame's time: rain until
    /// 16:00 at +15 C, then dry, its road wet, then dry (by the road rule's own answer).
    struct Drying;

    impl WeatherProvider for Drying {
        fn name(&self) -> &'static str {
            "darksky"
        }
        fn weather_at(&self, _lat: f64, _lon: f64, time: f64) -> Result<Answer, NoWeather> {
            let hour = (time / 3600.0).floor() as i64;
            let rain_until = UtcNanos::parse_rfc3339("2019-01-21T16:00:00Z").unwrap().unix_seconds() as i64 / 3600;
            let road = std::array::from_fn(|k| {
                let raining = hour - k as i64 <= rain_until;
                RoadHour {
                    hours_before: k as u32,
                    precipitation_mm_h: Some(if raining { 2.0 } else { 0.0 }),
                    precip_type: Some(if raining { PrecipType::Rain } else { PrecipType::None }),
                    temperature_c: Some(15.0),
                    snow_depth_cm: None,
                }
            });
            let values = [Some(0.0), Some(10.0), Some(1.0), Some(15.0), Some(80.0), Some(50.0), Some(2.0)];
            Ok(Answer { values, conditions: Conditions { road, ..Conditions::default() } })
        }
    }

    #[test]
    fn each_frame_of_a_batch_gets_its_own_road_though_neighbours_share_the_decision() {
        let config = WeatherConfig { providers: vec!["darksky".into()], ..WeatherConfig::default() };
        let loaded = Loaded {
            providers: vec![("darksky", Arc::new(Drying) as Arc<dyn WeatherProvider>)],
            open_meteo: None,
            isd_archive: None,
        };
        let priorities = config.priorities();
        let road_column = WEATHER_TABLE.column_index("road_surface").unwrap();
        // One batch, one scratch: frames every 20 minutes from 15:00 to 22:00, two per time.
        let mut scratch = Scratch::default();
        let mut roads = Vec::new();
        for step in 0..42 {
            let time = UtcNanos::parse_rfc3339("2019-01-21T15:00:00Z").unwrap().0 + (step / 2) * 1_200_000_000_000;
            let frame = Frame { frame_id: step, time: UtcNanos(time), ..frame() };
            let outcome = annotate(&frame, &config, &loaded, &priorities, &mut scratch, &AtomicU64::new(0));
            let FrameOutcome::Done { values, .. } = outcome else { panic!("{outcome:?}") };
            let alone = Drying.weather_at(0.0, 0.0, frame.time.unix_seconds()).unwrap().conditions.road;
            let expected = conditions::road_surface(&alone).map_or(Value::Null, |r| text(r.as_str()));
            assert_eq!(values[road_column], expected, "frame {step} at {}", frame.time.unix_seconds());
            roads.push(values[road_column].clone());
        }
        // Wet while it rains and three hours after, then dry: both within the batch.
        assert_eq!(roads.first(), Some(&text("wet")));
        assert_eq!(roads.last(), Some(&text("dry")));
    }

    /// The conditions' columns of a row, by name.
    fn conditions_of(outcome: &FrameOutcome) -> Vec<(&'static str, Value)> {
        let FrameOutcome::Done { values, .. } = outcome else { panic!("{outcome:?}") };
        assert_eq!(values.len(), WEATHER_TABLE.columns.len());
        let first = WEATHER_TABLE.column_index("precip_type").unwrap();
        WEATHER_TABLE.column_names().zip(values).skip(first).map(|(name, value)| (name, value.clone())).collect()
    }

    fn text(s: &str) -> Value {
        Value::Text(s.into())
    }

    #[test]
    fn conditions_come_from_the_first_provider_in_precipitations_order() {
        let conditions = conditions_of(&run(vec![darksky_rain(), isd_snow()]));
        let expected = [
            ("precip_type", text("rain")),
            ("weather_code", Value::Null),
            ("weather_code_table", Value::Null),
            ("condition", text("rain")),
            ("snowfall_cm_h", Value::Real(1.0)),
            ("snow_depth_cm", Value::Real(20.0)),
            // Dry hours at +1 C by Dark Sky, with 20 cm lying by ISD: snow.
            ("road_surface", text("snow")),
            ("condition_sources", text("diid")),
        ];
        assert_eq!(conditions, expected);
        let conditions = conditions_of(&run(vec![isd_snow(), darksky_rain()]));
        let expected = [
            ("precip_type", text("snow")),
            ("weather_code", Value::Integer(71)),
            ("weather_code_table", text("wmo4677")),
            ("condition", text("snow")),
            ("snowfall_cm_h", Value::Real(1.0)),
            ("snow_depth_cm", Value::Real(20.0)),
            ("road_surface", text("snow")),
            ("condition_sources", text("iiii")),
        ];
        assert_eq!(conditions, expected);
    }

    #[test]
    fn a_provider_whose_answer_is_not_final_settles_the_conditions_too() {
        // Dark Sky has every field, so the fields never ask ISD; the conditions lack a snow
        // depth and do: its failed request fails the frame rather than store a row a later
        // run would give otherwise.
        let failed = Unsettled::Failed { reason: "isd download failed".into(), retryable: true };
        let isd = Fixed { name: "isd", answer: None, unsettled: Some(failed) };
        let outcome = run(vec![darksky_rain(), isd]);
        assert!(
            matches!(&outcome, FrameOutcome::Failed { error, retryable: true, .. } if error == "isd download failed")
        );
        let waiting = Fixed { name: "isd", answer: None, unsettled: Some(Unsettled::Waiting("not yet".into())) };
        assert!(matches!(run(vec![darksky_rain(), waiting]), FrameOutcome::Waiting { .. }));
        // Final: the row is written without it.
        let isd = Fixed { name: "isd", answer: None, unsettled: None };
        let conditions = conditions_of(&run(vec![darksky_rain(), isd]));
        assert_eq!(conditions[5], ("snow_depth_cm", Value::Null));
        assert_eq!(conditions[7], ("condition_sources", text("d--d")));
    }

    #[test]
    fn classes_no_source_can_tell_are_null_with_the_reason() {
        // Precipitation without any type or code: no precip_type, no condition; hours missing
        // before the frame: no road surface.
        let mut answer = darksky_rain().answer.unwrap();
        answer.conditions = Conditions::default();
        answer.conditions.road[0].precipitation_mm_h = Some(2.0);
        let provider = Fixed { name: "darksky", answer: Some(answer), unsettled: None };
        let outcome = run(vec![provider]);
        let conditions = conditions_of(&outcome);
        assert_eq!(conditions[0], ("precip_type", Value::Null));
        assert_eq!(conditions[3], ("condition", Value::Null));
        assert_eq!(conditions[6], ("road_surface", Value::Null));
        assert_eq!(conditions[7], ("condition_sources", text("----")));
        let FrameOutcome::Done { values, .. } = outcome else { unreachable!() };
        let Value::Text(note) = &values[WEATHER_TABLE.column_index("note").unwrap()] else { panic!() };
        assert!(note.contains("precipitation of a type no source gives"), "{note}");
        assert!(note.contains("road_surface: the 6 hours before the frame are too incomplete"), "{note}");
    }

    #[test]
    fn the_note_names_the_missing_fields_then_each_refusal_then_what_is_undecided() {
        let note_of = |outcome: &FrameOutcome| {
            let FrameOutcome::Done { values, .. } = outcome else { panic!("{outcome:?}") };
            values[WEATHER_TABLE.column_index("note").unwrap()].clone()
        };
        let mut answer = darksky_rain().answer.unwrap();
        answer.values[1] = None;
        answer.values[6] = None;
        answer.conditions = Conditions::default();
        answer.conditions.road[0].precipitation_mm_h = Some(2.0);
        let darksky = Fixed { name: "darksky", answer: Some(answer), unsettled: None };
        let isd = Fixed { name: "isd", answer: None, unsettled: None };
        let mut scratch = Scratch::default();
        assert_eq!(
            note_of(&run_with(vec![darksky, isd], &mut scratch)),
            text(
                "no value for visibility_km, wind_speed_m_s; isd: nothing here; precipitation of a type no source \
                 gives: no precip_type or condition; road_surface: the 6 hours before the frame are too \
                 incomplete to decide"
            )
        );
        // The next frame of the batch, with nothing to say: no note, none of the last frame's.
        assert_eq!(note_of(&run_with(vec![darksky_rain()], &mut scratch)), Value::Null);
    }

    #[test]
    fn category_texts_are_indexed_by_declaration_order() {
        let texts = CategoryTexts::default();
        for t in PrecipType::ALL {
            assert_eq!(texts.precip_type(Some(t)), text(t.as_str()));
        }
        for c in Condition::ALL {
            assert_eq!(texts.condition(Some(c)), text(c.as_str()));
        }
        for r in RoadSurface::ALL {
            assert_eq!(texts.road_surface(Some(r)), text(r.as_str()));
        }
        for t in CodeTable::ALL {
            assert_eq!(texts.code_table(Some(t)), text(t.as_str()));
        }
        assert_eq!(texts.condition(None), Value::Null);
    }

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

    #[test]
    fn only_open_meteo_and_isd_over_http_ask_servers() {
        let with = |providers: &[&str], fields: &[&str], isd_url: Option<&str>| WeatherConfig {
            providers: providers.iter().map(|p| p.to_string()).collect(),
            fields: [("visibility_km".to_string(), fields.iter().map(|p| p.to_string()).collect())]
                .into_iter()
                .filter(|(_, order): &(String, Vec<String>)| !order.is_empty())
                .collect(),
            isd: Some(IsdConfig {
                path: isd_url.is_none().then(|| PathBuf::from("isd")),
                base_url: isd_url.map(str::to_string),
                cache: None,
                max_distance_km: default_isd_km(),
                max_age_minutes: default_isd_age(),
                timeout_s: default_isd_timeout(),
                attempts: default_isd_attempts(),
                backoff_s: default_isd_backoff(),
            }),
            ..WeatherConfig::default()
        };
        assert!(!with(&["darksky"], &[], None).asks_servers());
        assert!(!with(&["darksky", "isd"], &[], None).asks_servers());
        assert!(with(&["darksky", "isd"], &[], Some("https://www.ncei.noaa.gov")).asks_servers());
        assert!(with(&["darksky", "open-meteo"], &[], None).asks_servers());
        // A provider named for one field only counts too.
        assert!(with(&["darksky"], &["open-meteo", "darksky"], None).asks_servers());
    }
}
