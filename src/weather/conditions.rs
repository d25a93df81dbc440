//! Weather conditions for filtering: pure, table-driven functions (no I/O) that turn the
//! sources' present-weather codes into the categories analysts filter on ([`Condition`],
//! [`PrecipType`]), and the road-surface rule ([`road_surface`]).
//!
//! Code tables:
//! - WMO Manual on Codes (WMO-No. 306), Volume I.1, code table 4677, `ww`, present weather
//!   reported from a manned station ([`wmo_4677`]), and code table 4680, `wawa`, present
//!   weather reported from an automatic station ([`wmo_4680`]).
//! - NOAA's ISD format document (`isd-format-document.pdf`) uses 4677 for the manual groups
//!   `MW1`-`MW7` and 4680 for the automated groups `AW1`-`AW4`; its AW list also carries code
//!   07 (dust or sand raised by wind), which the WMO table leaves reserved: accepted here,
//!   because ISD files contain what ISD documents.
//! - Open-Meteo's `weather_code` is a subset of 4677 (0, 1, 2, 3, 45, 48, 51, 53, 55, 56, 57,
//!   61, 63, 65, 66, 67, 71, 73, 75, 77, 80, 81, 82, 85, 86, 95, 96, 99), so it goes through
//!   [`wmo_4677`] too.
//! - Dark Sky has no code, only `precipType` ([`darksky_precip_type`]).
//!
//! Where a code is ambiguous (one code for several kinds of precipitation, a heading such as
//! 4680's 40 "precipitation"), the choice and the reason are written at the code.

/// What falls (or fell). Where several kinds fall together the code tables already encode
/// one, and the tables here keep the precedence freezing rain > sleet > snow > rain >
/// drizzle (4677's 58 "drizzle and rain" is rain, 68 "rain or drizzle and snow" sleet).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PrecipType {
    None,
    Drizzle,
    Rain,
    FreezingRain,
    Sleet,
    Snow,
    Hail,
}

impl PrecipType {
    pub const ALL: [PrecipType; 7] = [
        PrecipType::None,
        PrecipType::Drizzle,
        PrecipType::Rain,
        PrecipType::FreezingRain,
        PrecipType::Sleet,
        PrecipType::Snow,
        PrecipType::Hail,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            PrecipType::None => "none",
            PrecipType::Drizzle => "drizzle",
            PrecipType::Rain => "rain",
            PrecipType::FreezingRain => "freezing_rain",
            PrecipType::Sleet => "sleet",
            PrecipType::Snow => "snow",
            PrecipType::Hail => "hail",
        }
    }

    /// The inverse of [`PrecipType::as_str`] (exact, lower case).
    pub fn parse(text: &str) -> Option<PrecipType> {
        PrecipType::ALL.into_iter().find(|t| t.as_str() == text)
    }

    /// Liquid: drizzle and rain, and freezing rain (or drizzle) too: it falls as liquid
    /// (supercooled) and freezes only on contact with the ground, which is why the road rule
    /// treats it apart, as ice, and does not ask this.
    pub fn is_liquid(self) -> bool {
        matches!(self, PrecipType::Drizzle | PrecipType::Rain | PrecipType::FreezingRain)
    }
}

/// The one class a frame is filtered on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Condition {
    Clear,
    PartlyCloudy,
    Overcast,
    Fog,
    Drizzle,
    Rain,
    FreezingRain,
    Sleet,
    Snow,
    Thunderstorm,
}

impl Condition {
    pub const ALL: [Condition; 10] = [
        Condition::Clear,
        Condition::PartlyCloudy,
        Condition::Overcast,
        Condition::Fog,
        Condition::Drizzle,
        Condition::Rain,
        Condition::FreezingRain,
        Condition::Sleet,
        Condition::Snow,
        Condition::Thunderstorm,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Condition::Clear => "clear",
            Condition::PartlyCloudy => "partly_cloudy",
            Condition::Overcast => "overcast",
            Condition::Fog => "fog",
            Condition::Drizzle => "drizzle",
            Condition::Rain => "rain",
            Condition::FreezingRain => "freezing_rain",
            Condition::Sleet => "sleet",
            Condition::Snow => "snow",
            Condition::Thunderstorm => "thunderstorm",
        }
    }

    /// The inverse of [`Condition::as_str`] (exact, lower case).
    pub fn parse(text: &str) -> Option<Condition> {
        Condition::ALL.into_iter().find(|c| c.as_str() == text)
    }
}

/// Which WMO table a present-weather code is from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CodeTable {
    Wmo4677,
    Wmo4680,
}

impl CodeTable {
    pub const ALL: [CodeTable; 2] = [CodeTable::Wmo4677, CodeTable::Wmo4680];

    pub fn as_str(self) -> &'static str {
        match self {
            CodeTable::Wmo4677 => "wmo4677",
            CodeTable::Wmo4680 => "wmo4680",
        }
    }

    /// The inverse of [`CodeTable::as_str`].
    pub fn parse(text: &str) -> Option<CodeTable> {
        CodeTable::ALL.into_iter().find(|t| t.as_str() == text)
    }

    /// A code of this table: [`wmo_4677`] or [`wmo_4680`].
    pub fn decode(self, code: u8) -> Option<PresentWeather> {
        match self {
            CodeTable::Wmo4677 => wmo_4677(code),
            CodeTable::Wmo4680 => wmo_4680(code),
        }
    }
}

/// What one present-weather code says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PresentWeather {
    /// What falls at the time of observation: `Some(PrecipType::None)` when nothing falls,
    /// `None` when precipitation of a type the code does not say falls (4680's 40-42 and 80,
    /// "precipitation", as an automatic sensor reports what it cannot classify; 4677's 95 and
    /// 97, thunderstorm "with rain and/or snow"). An `Option` rather than an `Unknown`
    /// variant, so that [`PrecipType`] stays a list of what can actually fall.
    pub precip: Option<PrecipType>,
    /// What fell during the preceding hour but not at the time of observation (4677 20-27,
    /// 4680 22-25), else `None`; also `None` for 4680 21, precipitation of unknown type in the
    /// preceding hour (the hourly amount says that something fell).
    pub recent: Option<PrecipType>,
    /// Fog or ice fog at the station at the time of observation: visibility below 1 km by the
    /// tables' definition. Not mist or haze (1 km and more), not shallow fog (below eye level),
    /// not fog at a distance or in the preceding hour only.
    pub fog: bool,
    /// Thunderstorm at the time of observation, with or without precipitation. Not for
    /// "thunderstorm during the preceding hour but not at the time of observation" (4677 29
    /// and 91-94, 4680 26): a class for filtering describes the moment of the frame, and those
    /// codes do not carry it into `recent` either, which is only for precipitation. Not for
    /// lightning without thunder (4677 13, 4680 12).
    pub thunder: bool,
}

/// Nothing falls, no fog, no thunder.
const NOTHING: PresentWeather =
    PresentWeather { precip: Some(PrecipType::None), recent: None, fog: false, thunder: false };
const FOG: PresentWeather = PresentWeather { fog: true, ..NOTHING };
/// Precipitation of unknown type falls.
const UNKNOWN: PresentWeather = PresentWeather { precip: None, ..NOTHING };

const fn falls(precip: PrecipType) -> PresentWeather {
    PresentWeather { precip: Some(precip), ..NOTHING }
}

const fn fell(recent: PrecipType) -> PresentWeather {
    PresentWeather { recent: Some(recent), ..NOTHING }
}

const fn thunder(precip: Option<PrecipType>) -> PresentWeather {
    PresentWeather { precip, thunder: true, ..NOTHING }
}

/// A WMO 4677 `ww` code (0-99); `None` for a code outside the table (100 and above).
///
/// The decisions where the table leaves room:
/// - 00-19 say no precipitation at the station at the time of observation. 17 (thunderstorm,
///   but no precipitation) is `thunder`; 13 (lightning visible, no thunder heard) is not.
///   10 (mist) and 11-12 (shallow fog, below about 2 m on land, under eye level) are not fog.
/// - 20-29, the preceding hour but not now: 20 "drizzle or snow grains" is drizzle (the
///   common reading); 23 "rain and snow or ice pellets" sleet; 26 "showers of snow, or of rain
///   and snow" snow; 27 "showers of hail, or of rain and hail" hail; 28 (fog) and 29
///   (thunderstorm) set nothing.
/// - 36-39, drifting and blowing snow: snow lifted by the wind, not falling: nothing falls.
/// - 40 (fog at a distance, not at the station) is not fog; 41 (fog in patches) is: patches
///   at the station put the camera in fog at times, and 41-49 all report fog at the station.
/// - 76 (diamond dust), 77 (snow grains), 78 (isolated star-like snow crystals) are snow: ice
///   crystals falling, precipitation by WMO's definition, in the solid-precipitation decade.
///   79 (ice pellets) is sleet, as "sleet" means in the US.
/// - 87-88, showers of snow pellets or small hail, are hail: small hail is hail, and the
///   table groups them with 89-90 rather than with ice pellets.
/// - 91-92 (rain now, thunderstorm in the preceding hour) are rain without `thunder`; 93-94
///   ("snow, or rain and snow mixed or hail") snow, the first named. Not sure this is right
///   for hail, but every choice among the three is frozen precipitation.
/// - 95 and 97, thunderstorm "with rain and/or snow": the type is unknown (`precip: None`);
///   96 and 99 hail; 98 (with duststorm) nothing falls.
pub fn wmo_4677(code: u8) -> Option<PresentWeather> {
    use PrecipType as P;
    Some(match code {
        0..=16 | 18 | 19 => NOTHING,
        17 => thunder(Some(P::None)),
        20 => fell(P::Drizzle),
        21 | 25 => fell(P::Rain),
        22 | 26 => fell(P::Snow),
        23 => fell(P::Sleet),
        24 => fell(P::FreezingRain),
        27 => fell(P::Hail),
        28..=40 => NOTHING,
        41..=49 => FOG,
        50..=55 => falls(P::Drizzle),
        56 | 57 | 66 | 67 => falls(P::FreezingRain),
        58 | 59 | 60..=65 | 80..=82 | 91 | 92 => falls(P::Rain),
        68 | 69 | 79 | 83 | 84 => falls(P::Sleet),
        70..=78 | 85 | 86 | 93 | 94 => falls(P::Snow),
        87..=90 => falls(P::Hail),
        95 | 97 => thunder(None),
        96 | 99 => thunder(Some(P::Hail)),
        98 => thunder(Some(P::None)),
        _ => return None,
    })
}

/// A WMO 4680 `wawa` code (0-99); `None` for a code outside the table or a reserved one
/// (06, 08, 09, 13-17, 19, 36-39, 49, 59, 69, 79, 88, 97, 98, and 100 and above).
///
/// The decisions where the table leaves room:
/// - 07 (dust or sand raised by wind) is reserved in the WMO table but listed for ISD's AW
///   groups: nothing falls. 05 (haze, smoke or dust, visibility below 1 km; "smoke" in ISD)
///   is not fog. 12 (distant lightning) is not `thunder`. 11 (diamond dust) is snow, as 78
///   (ice crystals) and 4677's 76 are.
/// - 20-26, the preceding hour but not now: 21 "precipitation" has no type, so `recent` stays
///   `None`; 22 "drizzle or snow grains" is drizzle, as 4677's 20; 20 (fog) and 26
///   (thunderstorm) set nothing.
/// - 27-29, blowing or drifting snow or sand: nothing falls, not fog (29's visibility below
///   1 km shows in the visibility field).
/// - 30-35 are fog, 31 (in patches) included, as 4677's 41.
/// - The headings 40 "precipitation" and 80 "showers or intermittent precipitation", and 41-42:
///   the type is unknown (`precip: None`). 43-44, liquid precipitation, are rain (drizzle is
///   the lighter case; rain the safer class for a filter); 45-46, solid, snow; 47-48,
///   freezing, freezing rain.
/// - 50, 60, 70 (the headings drizzle, rain, snow) are their types; 57-58 (drizzle and rain)
///   rain; 67-68 (rain or drizzle and snow) and 74-76 (ice pellets) sleet; 77 (snow grains)
///   snow.
/// - 90 (the heading "thunderstorm") and 92, 95 (with rain showers and/or snow showers):
///   `thunder`, type unknown; 91, 94 (no precipitation) nothing falls; 93, 96 hail.
/// - 99 (tornado): no `thunder` (the code does not say), and the type is unknown: the
///   highest applicable code is reported, so a tornado code hides whatever falls with it.
pub fn wmo_4680(code: u8) -> Option<PresentWeather> {
    use PrecipType as P;
    Some(match code {
        0..=5 | 7 | 10 | 12 | 18 | 20 | 21 | 26..=29 => NOTHING,
        22 => fell(P::Drizzle),
        23 => fell(P::Rain),
        24 => fell(P::Snow),
        25 => fell(P::FreezingRain),
        30..=35 => FOG,
        40..=42 | 80 | 99 => UNKNOWN,
        50..=53 => falls(P::Drizzle),
        43 | 44 | 57 | 58 | 60..=63 | 81..=84 => falls(P::Rain),
        47 | 48 | 54..=56 | 64..=66 => falls(P::FreezingRain),
        67 | 68 | 74..=76 => falls(P::Sleet),
        11 | 45 | 46 | 70..=73 | 77 | 78 | 85..=87 => falls(P::Snow),
        89 => falls(P::Hail),
        90 | 92 | 95 => thunder(None),
        91 | 94 => thunder(Some(P::None)),
        93 | 96 => thunder(Some(P::Hail)),
        _ => return None,
    })
}

/// Dark Sky's `precipType` ("rain", "snow", "sleet", exactly as the API writes them); `None`
/// for anything else. Dark Sky only sets it where `precipIntensity` > 0, and then down to
/// traces, which is why [`condition`] counts it only from [`PRECIPITATING_MIN_MM_H`].
pub fn darksky_precip_type(text: &str) -> Option<PrecipType> {
    match text {
        "rain" => Some(PrecipType::Rain),
        "snow" => Some(PrecipType::Snow),
        "sleet" => Some(PrecipType::Sleet),
        _ => None,
    }
}

/// Precipitation from this rate on counts as precipitating for [`condition`] (mm/h).
pub const PRECIPITATING_MIN_MM_H: f64 = 0.1;
/// Visibility below this is fog for [`condition`] (km), the WMO definition of fog.
pub const FOG_BELOW_KM: f64 = 1.0;
/// Cloud cover from this on is overcast (7 oktas of 8: 87.5%).
pub const OVERCAST_MIN_PCT: f64 = 87.5;
/// Cloud cover from this on (and below [`OVERCAST_MIN_PCT`]) is partly cloudy (2 oktas: 25%).
pub const PARTLY_CLOUDY_MIN_PCT: f64 = 25.0;

/// Inputs of the one filtering class. A NaN counts as missing.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ConditionInputs {
    pub present: Option<PresentWeather>,
    /// The source's own precipitation type where it gives one without a code (Dark Sky).
    /// `Some(PrecipType::None)` says that nothing falls.
    pub precip_type: Option<PrecipType>,
    pub precipitation_mm_h: Option<f64>,
    pub cloud_cover_pct: Option<f64>,
    pub visibility_km: Option<f64>,
}

/// What falls now, as the `precip_type` label gives it: `Some(PrecipType::None)` when nothing
/// (counted) falls, `None` when the inputs cannot tell.
///
/// With a code, the code's type: a code that says nothing falls means nothing falls whatever
/// the amount (an observer's or a present-weather sensor's word over a rain gauge's trace or
/// a model's drizzle); a code of unknown type takes `precip_type` if that counts (below) and
/// names a type, else `None`. Without a code, `precip_type` counts when `precipitation_mm_h`
/// is missing (the type is trusted) or at least [`PRECIPITATING_MIN_MM_H`] (Dark Sky gives a
/// type down to traces of 0.002 mm/h, which wet nothing a camera sees); below that, nothing
/// falls. Without a code and a type: nothing falls below [`PRECIPITATING_MIN_MM_H`], and from
/// there on (or with no amount at all) the type is unknown.
pub fn precip_type(inputs: &ConditionInputs) -> Option<PrecipType> {
    let amount = known(inputs.precipitation_mm_h);
    let source_type = inputs.precip_type.filter(|_| amount.is_none_or(|a| a >= PRECIPITATING_MIN_MM_H));
    match inputs.present {
        Some(PresentWeather { precip: Some(precip), .. }) => Some(precip),
        Some(PresentWeather { precip: None, .. }) => source_type.filter(|t| *t != PrecipType::None),
        None => match (source_type, amount) {
            (Some(precip), _) => Some(precip),
            (None, Some(amount)) if amount < PRECIPITATING_MIN_MM_H => Some(PrecipType::None),
            (None, _) => None,
        },
    }
}

/// The one class for filtering, or `None` when the inputs cannot decide it. The first rule
/// that holds wins:
///
/// 1. `thunderstorm`: the code says thunderstorm at the time of observation.
/// 2. The precipitation falling now ([`precip_type`]), by type: freezing rain
///    `freezing_rain`, sleet `sleet`, hail `sleet` too ([`Condition`] has no hail class: hail
///    is ice falling, which BDD100K and ZOD do not separate; the precipitation type keeps
///    `hail`), snow `snow`, rain `rain`, drizzle `drizzle`. A code already encodes one type
///    where several fall together, so nothing is combined here.
/// 3. `None` where [`precip_type`] cannot tell what falls: a class of "clear" or "fog" for a
///    frame in which something of unknown kind may be falling would be a wrong value.
/// 4. `fog`: the code says fog, or `visibility_km` is below [`FOG_BELOW_KM`].
/// 5. Clouds from `cloud_cover_pct` alone: `overcast` from [`OVERCAST_MIN_PCT`], `partly_cloudy`
///    from [`PARTLY_CLOUDY_MIN_PCT`], `clear` below. Codes are never read for clouds: 4677's
///    00-03 describe how clouds developed during the past hour, not how much sky they cover,
///    and Open-Meteo's 0-3 (clear sky, mainly clear, partly cloudy, overcast) are derived from
///    its cloud cover, which we receive separately anyway.
/// 6. Otherwise `None` (no cloud cover).
pub fn condition(inputs: &ConditionInputs) -> Option<Condition> {
    if inputs.present.is_some_and(|p| p.thunder) {
        return Some(Condition::Thunderstorm);
    }
    let by_type = match precip_type(inputs)? {
        PrecipType::None => None,
        PrecipType::Drizzle => Some(Condition::Drizzle),
        PrecipType::Rain => Some(Condition::Rain),
        PrecipType::FreezingRain => Some(Condition::FreezingRain),
        PrecipType::Sleet | PrecipType::Hail => Some(Condition::Sleet),
        PrecipType::Snow => Some(Condition::Snow),
    };
    if by_type.is_some() {
        return by_type;
    }
    if inputs.present.is_some_and(|p| p.fog) || known(inputs.visibility_km).is_some_and(|v| v < FOG_BELOW_KM) {
        return Some(Condition::Fog);
    }
    let cloud = known(inputs.cloud_cover_pct)?;
    Some(if cloud >= OVERCAST_MIN_PCT {
        Condition::Overcast
    } else if cloud >= PARTLY_CLOUDY_MIN_PCT {
        Condition::PartlyCloudy
    } else {
        Condition::Clear
    })
}

/// The road's surface at a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RoadSurface {
    Dry,
    Wet,
    Snow,
    Ice,
}

impl RoadSurface {
    pub const ALL: [RoadSurface; 4] = [RoadSurface::Dry, RoadSurface::Wet, RoadSurface::Snow, RoadSurface::Ice];

    pub fn as_str(self) -> &'static str {
        match self {
            RoadSurface::Dry => "dry",
            RoadSurface::Wet => "wet",
            RoadSurface::Snow => "snow",
            RoadSurface::Ice => "ice",
        }
    }

    /// The inverse of [`RoadSurface::as_str`] (exact, lower case).
    pub fn parse(text: &str) -> Option<RoadSurface> {
        RoadSurface::ALL.into_iter().find(|s| s.as_str() == text)
    }
}

/// One hour of the series before a frame. A NaN counts as missing.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RoadHour {
    /// Hours before the frame's hour: 0 = the hour of the frame, 1 = the hour before, ...
    pub hours_before: u32,
    pub precipitation_mm_h: Option<f64>,
    /// `Some(PrecipType::None)` says that nothing falls, whatever the amount.
    pub precip_type: Option<PrecipType>,
    pub temperature_c: Option<f64>,
    pub snow_depth_cm: Option<f64>,
}

/// How many hours before the frame the rule looks at (recorded in the stage's parameters).
pub const ROAD_LOOKBACK_H: u32 = 6;
/// Liquid precipitation keeps a road wet this many hours after it stops.
pub const WET_HOURS_AFTER: u32 = 3;
/// Precipitation from this rate on counts for the road (mm/h).
pub const WET_MIN_MM_H: f64 = 0.1;
/// Snow on the ground lies (rather than melts) below this temperature (deg C); precipitation
/// of unknown type is rain from here on.
pub const SNOW_LIES_BELOW_C: f64 = 2.0;
/// Snow on the ground counts from this depth on (cm).
pub const SNOW_DEPTH_MIN_CM: f64 = 1.0;
/// A wet road at or below this temperature now is ice (deg C); precipitation of unknown type
/// at or below it is snow.
const FREEZING_C: f64 = 0.0;

/// The hours the rule reads: 0 ..= [`WET_HOURS_AFTER`], within [`ROAD_LOOKBACK_H`].
const ROAD_WINDOW: usize =
    (if WET_HOURS_AFTER < ROAD_LOOKBACK_H { WET_HOURS_AFTER } else { ROAD_LOOKBACK_H }) as usize + 1;

/// What one hour contributes to the road rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fall {
    /// Nothing counted falls (none, or less than [`WET_MIN_MM_H`]).
    Nothing,
    /// Drizzle or rain.
    Liquid,
    /// Freezing rain or freezing drizzle.
    Freezing,
    /// Snow, sleet or hail.
    Frozen,
    /// At least [`WET_MIN_MM_H`] of unknown type at an unknown temperature: liquid or frozen.
    Either,
    /// Neither an amount nor a type: unknown whether anything fell.
    Missing,
}

fn classify(hour: &RoadHour) -> Fall {
    match (hour.precip_type, known(hour.precipitation_mm_h)) {
        (Some(PrecipType::None), _) => Fall::Nothing,
        (_, Some(amount)) if amount < WET_MIN_MM_H => Fall::Nothing,
        (Some(PrecipType::Drizzle | PrecipType::Rain), _) => Fall::Liquid,
        (Some(PrecipType::FreezingRain), _) => Fall::Freezing,
        (Some(PrecipType::Sleet | PrecipType::Snow | PrecipType::Hail), _) => Fall::Frozen,
        // Unknown type: rain where snow would melt, snow at or below freezing, sleet between
        // (which the rule counts as frozen: for `snow` in the frame's hour, not for `wet`).
        (None, Some(_)) => match known(hour.temperature_c) {
            Some(t) if t >= SNOW_LIES_BELOW_C => Fall::Liquid,
            Some(_) => Fall::Frozen,
            None => Fall::Either,
        },
        (None, None) => Fall::Missing,
    }
}

/// The road's surface at a frame from the hours up to it, in any order; where several share
/// `hours_before`, the first is used; hours with `hours_before` > [`ROAD_LOOKBACK_H`] are
/// ignored. `None` when the inputs cannot decide it. "Now" is the hour with `hours_before`
/// 0, and its temperature the frame's. An hour's precipitation counts when its amount is at
/// least [`WET_MIN_MM_H`], or its amount is unknown and it has a type; `Some(PrecipType::None)`
/// as the type counts as nothing. Of unknown type, it counts as liquid at its hour's
/// temperature >= [`SNOW_LIES_BELOW_C`], as snow at <= 0 °C, and as sleet between; at an
/// unknown temperature the rule is worked out both ways (liquid and frozen, for each such
/// hour) and answers only where they agree. An unknown snow depth counts as no snow lying.
/// The first rule that holds wins:
///
/// 1. `ice`: freezing rain counts in any hour up to [`WET_HOURS_AFTER`] before the frame (at
///    any temperature); or the road would be wet from liquid precipitation (rule 5, first
///    part) and the temperature now is <= 0 °C.
/// 2. `snow`: snow, sleet or hail counts now.
/// 3. `snow`: at least [`SNOW_DEPTH_MIN_CM`] of snow lies now and the temperature now is below
///    [`SNOW_LIES_BELOW_C`].
/// 4. `wet` (and then not ice, since the temperature now is above 0 °C by rule 1): drizzle or
///    rain counts in any hour up to [`WET_HOURS_AFTER`] before the frame; or snow lies now
///    and the temperature now is at least [`SNOW_LIES_BELOW_C`] (melting).
/// 5. `dry`: every hour from now to [`WET_HOURS_AFTER`] before has an amount or a type.
///
/// `None` where the hour now has neither an amount nor a type, where a rule needs the
/// temperature now (liquid precipitation in the window, or snow lying) and it is missing, or
/// where no rule holds and an hour of the window has neither an amount nor a type.
///
/// With the present constants the window (3 hours) is shorter than [`ROAD_LOOKBACK_H`]: the
/// hours 4 to 6 are accepted but change nothing.
pub fn road_surface(hours: &[RoadHour]) -> Option<RoadSurface> {
    let mut window: [Option<RoadHour>; ROAD_WINDOW] = [None; ROAD_WINDOW];
    for hour in hours {
        if let Some(slot @ None) = usize::try_from(hour.hours_before).ok().and_then(|i| window.get_mut(i)) {
            *slot = Some(*hour);
        }
    }
    let now = window[0]?;
    let falls = window.map(|hour| hour.map_or(Fall::Missing, |hour| classify(&hour)));
    if falls[0] == Fall::Missing {
        return None;
    }
    // Every way of reading the hours of unknown type at unknown temperature must agree.
    let either: Vec<usize> = (0..ROAD_WINDOW).filter(|&i| falls[i] == Fall::Either).collect();
    let mut answer = None;
    for way in 0..(1u32 << either.len()) {
        let mut resolved = falls;
        for (bit, &i) in either.iter().enumerate() {
            resolved[i] = if way & (1 << bit) != 0 { Fall::Liquid } else { Fall::Frozen };
        }
        let this = decide(&resolved, &now)?;
        if answer.is_some_and(|a| a != this) {
            return None;
        }
        answer = Some(this);
    }
    answer
}

/// The rule of [`road_surface`] over the window's hours, each of them resolved.
fn decide(falls: &[Fall; ROAD_WINDOW], now: &RoadHour) -> Option<RoadSurface> {
    if falls.contains(&Fall::Freezing) {
        return Some(RoadSurface::Ice);
    }
    let temperature_now = known(now.temperature_c);
    let liquid = falls.contains(&Fall::Liquid);
    if liquid && temperature_now? <= FREEZING_C {
        return Some(RoadSurface::Ice);
    }
    if falls[0] == Fall::Frozen {
        return Some(RoadSurface::Snow);
    }
    let snow_lies = known(now.snow_depth_cm).is_some_and(|depth| depth >= SNOW_DEPTH_MIN_CM);
    if snow_lies && temperature_now? < SNOW_LIES_BELOW_C {
        return Some(RoadSurface::Snow);
    }
    if liquid || snow_lies {
        return Some(RoadSurface::Wet);
    }
    if falls.contains(&Fall::Missing) {
        return None;
    }
    Some(RoadSurface::Dry)
}

/// A value, with NaN as missing.
fn known(value: Option<f64>) -> Option<f64> {
    value.filter(|v| !v.is_nan())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Parses the expected tables' shorthand: a type name, "?" for an unknown type, "-" for
    /// no recent type.
    fn precip(text: &str) -> Option<PrecipType> {
        match text {
            "?" | "-" => None,
            _ => Some(PrecipType::parse(text).unwrap_or_else(|| panic!("bad type '{text}'"))),
        }
    }

    /// (first code, last code, None for reserved, or (now, recent, fog, thunder)), written
    /// from the code table's wording, not from the implementation.
    type Expected = (u8, u8, Option<(&'static str, &'static str, bool, bool)>);

    fn check_table(name: &str, table: &[Expected], decode: fn(u8) -> Option<PresentWeather>) {
        for code in 0..=u8::MAX {
            let rows: Vec<&Expected> = table.iter().filter(|(lo, hi, _)| (*lo..=*hi).contains(&code)).collect();
            let expected = match rows.as_slice() {
                [] => None,
                [(_, _, row)] => row.map(|(now, recent, fog, thunder)| PresentWeather {
                    precip: precip(now),
                    recent: precip(recent),
                    fog,
                    thunder,
                }),
                _ => panic!("{name}: code {code} is in {} rows of the expected table", rows.len()),
            };
            if code <= 99 {
                assert!(!rows.is_empty(), "{name}: code {code} is missing from the expected table");
            }
            assert_eq!(decode(code), expected, "{name} code {code}");
        }
    }

    #[test]
    fn wmo_4677_every_code() {
        let table: &[Expected] = &[
            // 00-03: cloud development; 04-09 smoke, haze, dust; no precipitation now.
            (0, 9, Some(("none", "-", false, false))),
            (10, 10, Some(("none", "-", false, false))), // mist
            (11, 12, Some(("none", "-", false, false))), // shallow fog, below eye level
            (13, 13, Some(("none", "-", false, false))), // lightning, no thunder heard
            (14, 16, Some(("none", "-", false, false))), // precipitation within sight, not here
            (17, 17, Some(("none", "-", false, true))),  // thunderstorm, no precipitation
            (18, 19, Some(("none", "-", false, false))), // squalls, funnel clouds
            (20, 20, Some(("none", "drizzle", false, false))),
            (21, 21, Some(("none", "rain", false, false))),
            (22, 22, Some(("none", "snow", false, false))),
            (23, 23, Some(("none", "sleet", false, false))),
            (24, 24, Some(("none", "freezing_rain", false, false))),
            (25, 25, Some(("none", "rain", false, false))),
            (26, 26, Some(("none", "snow", false, false))),
            (27, 27, Some(("none", "hail", false, false))),
            (28, 28, Some(("none", "-", false, false))), // fog in the preceding hour
            (29, 29, Some(("none", "-", false, false))), // thunderstorm in the preceding hour
            (30, 35, Some(("none", "-", false, false))), // duststorm, sandstorm
            (36, 39, Some(("none", "-", false, false))), // drifting, blowing snow
            (40, 40, Some(("none", "-", false, false))), // fog at a distance
            (41, 41, Some(("none", "-", true, false))),  // fog in patches
            (42, 49, Some(("none", "-", true, false))),
            (50, 55, Some(("drizzle", "-", false, false))),
            (56, 57, Some(("freezing_rain", "-", false, false))),
            (58, 59, Some(("rain", "-", false, false))),
            (60, 65, Some(("rain", "-", false, false))),
            (66, 67, Some(("freezing_rain", "-", false, false))),
            (68, 69, Some(("sleet", "-", false, false))),
            (70, 75, Some(("snow", "-", false, false))),
            (76, 78, Some(("snow", "-", false, false))), // diamond dust, snow grains, star crystals
            (79, 79, Some(("sleet", "-", false, false))), // ice pellets
            (80, 82, Some(("rain", "-", false, false))),
            (83, 84, Some(("sleet", "-", false, false))),
            (85, 86, Some(("snow", "-", false, false))),
            (87, 88, Some(("hail", "-", false, false))), // snow pellets or small hail
            (89, 90, Some(("hail", "-", false, false))),
            (91, 92, Some(("rain", "-", false, false))), // thunder in the preceding hour only
            (93, 94, Some(("snow", "-", false, false))),
            (95, 95, Some(("?", "-", false, true))),
            (96, 96, Some(("hail", "-", false, true))),
            (97, 97, Some(("?", "-", false, true))),
            (98, 98, Some(("none", "-", false, true))),
            (99, 99, Some(("hail", "-", false, true))),
        ];
        check_table("4677", table, wmo_4677);
    }

    #[test]
    fn wmo_4680_every_code() {
        let table: &[Expected] = &[
            (0, 4, Some(("none", "-", false, false))),
            (5, 5, Some(("none", "-", false, false))), // haze, smoke or dust below 1 km
            (6, 6, None),
            (7, 7, Some(("none", "-", false, false))), // ISD's AW list only
            (8, 9, None),
            (10, 10, Some(("none", "-", false, false))), // mist
            (11, 11, Some(("snow", "-", false, false))), // diamond dust
            (12, 12, Some(("none", "-", false, false))), // distant lightning
            (13, 17, None),
            (18, 18, Some(("none", "-", false, false))), // squalls
            (19, 19, None),
            (20, 20, Some(("none", "-", false, false))), // fog in the preceding hour
            (21, 21, Some(("none", "-", false, false))), // precipitation, type unknown
            (22, 22, Some(("none", "drizzle", false, false))),
            (23, 23, Some(("none", "rain", false, false))),
            (24, 24, Some(("none", "snow", false, false))),
            (25, 25, Some(("none", "freezing_rain", false, false))),
            (26, 26, Some(("none", "-", false, false))), // thunderstorm in the preceding hour
            (27, 29, Some(("none", "-", false, false))), // blowing or drifting snow or sand
            (30, 35, Some(("none", "-", true, false))),
            (36, 39, None),
            (40, 42, Some(("?", "-", false, false))),
            (43, 44, Some(("rain", "-", false, false))),
            (45, 46, Some(("snow", "-", false, false))),
            (47, 48, Some(("freezing_rain", "-", false, false))),
            (49, 49, None),
            (50, 53, Some(("drizzle", "-", false, false))),
            (54, 56, Some(("freezing_rain", "-", false, false))),
            (57, 58, Some(("rain", "-", false, false))),
            (59, 59, None),
            (60, 63, Some(("rain", "-", false, false))),
            (64, 66, Some(("freezing_rain", "-", false, false))),
            (67, 68, Some(("sleet", "-", false, false))),
            (69, 69, None),
            (70, 73, Some(("snow", "-", false, false))),
            (74, 76, Some(("sleet", "-", false, false))), // ice pellets
            (77, 78, Some(("snow", "-", false, false))),  // snow grains, ice crystals
            (79, 79, None),
            (80, 80, Some(("?", "-", false, false))),
            (81, 84, Some(("rain", "-", false, false))),
            (85, 87, Some(("snow", "-", false, false))),
            (88, 88, None),
            (89, 89, Some(("hail", "-", false, false))),
            (90, 90, Some(("?", "-", false, true))),
            (91, 91, Some(("none", "-", false, true))),
            (92, 92, Some(("?", "-", false, true))),
            (93, 93, Some(("hail", "-", false, true))),
            (94, 94, Some(("none", "-", false, true))),
            (95, 95, Some(("?", "-", false, true))),
            (96, 96, Some(("hail", "-", false, true))),
            (97, 98, None),
            (99, 99, Some(("?", "-", false, false))), // tornado
        ];
        check_table("4680", table, wmo_4680);
    }

    #[test]
    fn open_meteo_codes_are_all_in_4677() {
        let codes = [
            0, 1, 2, 3, 45, 48, 51, 53, 55, 56, 57, 61, 63, 65, 66, 67, 71, 73, 75, 77, 80, 81, 82, 85, 86, 95, 96, 99,
        ];
        for code in codes {
            assert!(wmo_4677(code).is_some(), "{code}");
        }
        // Open-Meteo's 0-3 say nothing about clouds here: cloud cover decides.
        for code in 0..=3 {
            let present = wmo_4677(code);
            assert_eq!(condition(&ConditionInputs { present, ..Default::default() }), None);
            let inputs = ConditionInputs { present, cloud_cover_pct: Some(10.0), ..Default::default() };
            assert_eq!(condition(&inputs), Some(Condition::Clear), "{code}");
        }
        assert_eq!(CodeTable::Wmo4677.decode(45), wmo_4677(45));
        assert_eq!(CodeTable::Wmo4680.decode(45), wmo_4680(45));
    }

    #[test]
    fn names_round_trip() {
        let names: Vec<&str> = PrecipType::ALL.iter().map(|t| t.as_str()).collect();
        assert_eq!(names, ["none", "drizzle", "rain", "freezing_rain", "sleet", "snow", "hail"]);
        let names: Vec<&str> = Condition::ALL.iter().map(|c| c.as_str()).collect();
        let expected = [
            "clear",
            "partly_cloudy",
            "overcast",
            "fog",
            "drizzle",
            "rain",
            "freezing_rain",
            "sleet",
            "snow",
            "thunderstorm",
        ];
        assert_eq!(names, expected);
        let names: Vec<&str> = RoadSurface::ALL.iter().map(|s| s.as_str()).collect();
        assert_eq!(names, ["dry", "wet", "snow", "ice"]);
        assert_eq!((CodeTable::Wmo4677.as_str(), CodeTable::Wmo4680.as_str()), ("wmo4677", "wmo4680"));
        for t in PrecipType::ALL {
            assert_eq!(PrecipType::parse(t.as_str()), Some(t));
        }
        for c in Condition::ALL {
            assert_eq!(Condition::parse(c.as_str()), Some(c));
        }
        for s in RoadSurface::ALL {
            assert_eq!(RoadSurface::parse(s.as_str()), Some(s));
        }
        for t in CodeTable::ALL {
            assert_eq!(CodeTable::parse(t.as_str()), Some(t));
        }
        assert_eq!((PrecipType::parse("Rain"), Condition::parse("")), (None, None));
        assert_eq!((RoadSurface::parse("icy"), CodeTable::parse("4677")), (None, None));
    }

    #[test]
    fn what_falls_as_the_precip_type_label_gives_it() {
        use PrecipType as P;
        let p = |inputs: ConditionInputs| precip_type(&inputs);
        // A code's type, whatever the amount; nothing falls where the code says so.
        assert_eq!(p(ConditionInputs { present: code(71), ..DRY }), Some(P::Snow));
        assert_eq!(p(ConditionInputs { present: code(2), precipitation_mm_h: Some(3.0), ..NONE }), Some(P::None));
        assert_eq!(p(ConditionInputs { present: code(96), ..NONE }), Some(P::Hail));
        // Thunderstorm "with rain and/or snow": the source's type where it counts, else unknown.
        assert_eq!(p(ConditionInputs { present: code(95), ..NONE }), None);
        let typed = ConditionInputs { present: code(95), precip_type: Some(P::Rain), ..NONE };
        assert_eq!(p(typed), Some(P::Rain));
        assert_eq!(p(ConditionInputs { precipitation_mm_h: Some(0.05), ..typed }), None, "a trace does not count");
        // Dark Sky's type from 0.1 mm/h on; a trace is nothing.
        let snow = ConditionInputs { precip_type: Some(P::Snow), ..NONE };
        assert_eq!(p(ConditionInputs { precipitation_mm_h: Some(0.5), ..snow }), Some(P::Snow));
        assert_eq!(p(ConditionInputs { precipitation_mm_h: Some(0.05), ..snow }), Some(P::None));
        assert_eq!(p(snow), Some(P::Snow));
        // The amount alone: nothing below 0.1 mm/h, unknown from there on and without one.
        assert_eq!(p(DRY), Some(P::None));
        assert_eq!(p(ConditionInputs { precipitation_mm_h: Some(0.0999), ..NONE }), Some(P::None));
        assert_eq!(p(ConditionInputs { precipitation_mm_h: Some(0.1), ..NONE }), None);
        assert_eq!(p(ConditionInputs { precipitation_mm_h: Some(f64::NAN), ..NONE }), None);
        assert_eq!(p(NONE), None);
    }

    #[test]
    fn liquid_types() {
        let liquid: Vec<PrecipType> = PrecipType::ALL.into_iter().filter(|t| t.is_liquid()).collect();
        assert_eq!(liquid, [PrecipType::Drizzle, PrecipType::Rain, PrecipType::FreezingRain]);
    }

    #[test]
    fn darksky_types() {
        assert_eq!(darksky_precip_type("rain"), Some(PrecipType::Rain));
        assert_eq!(darksky_precip_type("snow"), Some(PrecipType::Snow));
        assert_eq!(darksky_precip_type("sleet"), Some(PrecipType::Sleet));
        for other in ["", "hail", "Rain", "none", "drizzle"] {
            assert_eq!(darksky_precip_type(other), None, "{other}");
        }
    }

    fn code(code: u8) -> Option<PresentWeather> {
        Some(wmo_4677(code).unwrap())
    }

    fn cond(inputs: ConditionInputs) -> Option<Condition> {
        condition(&inputs)
    }

    const NONE: ConditionInputs = ConditionInputs {
        present: None,
        precip_type: None,
        precipitation_mm_h: None,
        cloud_cover_pct: None,
        visibility_km: None,
    };
    /// Nothing falls by the amount.
    const DRY: ConditionInputs = ConditionInputs { precipitation_mm_h: Some(0.0), ..NONE };

    #[test]
    fn condition_precedence() {
        use Condition as C;
        let overcast_fog = ConditionInputs { cloud_cover_pct: Some(100.0), visibility_km: Some(0.2), ..NONE };
        // 1. Thunder beats precipitation, fog and clouds, with or without rain falling.
        let thunder = ConditionInputs { present: code(95), precipitation_mm_h: Some(5.0), ..overcast_fog };
        assert_eq!(cond(thunder), Some(C::Thunderstorm));
        assert_eq!(cond(ConditionInputs { present: code(17), ..NONE }), Some(C::Thunderstorm));
        // ... but not thunder in the preceding hour only: the rain falling now.
        assert_eq!(cond(ConditionInputs { present: code(91), ..overcast_fog }), Some(C::Rain));
        assert_eq!(cond(ConditionInputs { present: code(29), ..overcast_fog }), Some(C::Fog));
        // 2. A code's type beats fog, clouds and the source's type.
        let types =
            [(66, C::FreezingRain), (79, C::Sleet), (89, C::Sleet), (71, C::Snow), (61, C::Rain), (51, C::Drizzle)];
        for (ww, expected) in types {
            let other = if expected == C::Snow { PrecipType::Rain } else { PrecipType::Snow };
            let inputs = ConditionInputs { present: code(ww), precip_type: Some(other), ..overcast_fog };
            assert_eq!(cond(inputs), Some(expected), "{ww}");
        }
        // A code saying nothing falls wins over a measured amount.
        let nothing =
            ConditionInputs { present: code(2), precipitation_mm_h: Some(3.0), cloud_cover_pct: Some(50.0), ..NONE };
        assert_eq!(cond(nothing), Some(C::PartlyCloudy));
        // A code of unknown type takes the source's type, else cannot decide.
        let unknown = ConditionInputs { present: wmo_4680(41), ..overcast_fog };
        assert_eq!(cond(unknown), None);
        assert_eq!(cond(ConditionInputs { precip_type: Some(PrecipType::Snow), ..unknown }), Some(C::Snow));
        assert_eq!(cond(ConditionInputs { precip_type: Some(PrecipType::None), ..unknown }), None);
        // Without a code, the source's type, hail as sleet.
        for (t, expected) in [
            (PrecipType::FreezingRain, C::FreezingRain),
            (PrecipType::Sleet, C::Sleet),
            (PrecipType::Hail, C::Sleet),
            (PrecipType::Snow, C::Snow),
            (PrecipType::Rain, C::Rain),
            (PrecipType::Drizzle, C::Drizzle),
        ] {
            let inputs = ConditionInputs { precip_type: Some(t), precipitation_mm_h: Some(1.0), ..overcast_fog };
            assert_eq!(cond(inputs), Some(expected), "{t:?}");
            // Trusted without an amount.
            assert_eq!(cond(ConditionInputs { precip_type: Some(t), ..overcast_fog }), Some(expected), "{t:?}");
        }
        // Below 0.1 mm/h the source's type does not count; 0.1 exactly does.
        let trace = ConditionInputs { precip_type: Some(PrecipType::Rain), precipitation_mm_h: Some(0.099), ..NONE };
        assert_eq!(cond(ConditionInputs { cloud_cover_pct: Some(0.0), ..trace }), Some(C::Clear));
        assert_eq!(cond(ConditionInputs { precipitation_mm_h: Some(0.1), ..trace }), Some(C::Rain));
        // The source saying nothing falls: nothing, whatever the amount.
        let none = ConditionInputs { precip_type: Some(PrecipType::None), precipitation_mm_h: Some(2.0), ..NONE };
        assert_eq!(cond(ConditionInputs { cloud_cover_pct: Some(90.0), ..none }), Some(C::Overcast));
        // 3. An amount without a type cannot decide, even in fog; 0.1 exactly counts.
        assert_eq!(cond(ConditionInputs { precipitation_mm_h: Some(0.1), ..overcast_fog }), None);
        let dry = ConditionInputs { precipitation_mm_h: Some(0.0999), ..overcast_fog };
        assert_eq!(cond(dry), Some(C::Fog));
        // 4. Fog from the code, or from visibility below 1 km (1.0 exactly is not fog).
        let cloudy = ConditionInputs { cloud_cover_pct: Some(100.0), ..DRY };
        assert_eq!(cond(ConditionInputs { present: code(45), ..cloudy }), Some(C::Fog));
        assert_eq!(cond(ConditionInputs { present: wmo_4680(31), ..cloudy }), Some(C::Fog));
        assert_eq!(cond(ConditionInputs { present: code(10), ..cloudy }), Some(C::Overcast));
        assert_eq!(cond(ConditionInputs { present: code(40), ..cloudy }), Some(C::Overcast));
        assert_eq!(cond(ConditionInputs { visibility_km: Some(0.999), ..cloudy }), Some(C::Fog));
        assert_eq!(cond(ConditionInputs { visibility_km: Some(1.0), ..cloudy }), Some(C::Overcast));
        assert_eq!(cond(ConditionInputs { present: code(45), ..NONE }), Some(C::Fog));
        // 5. Clouds, at the edges.
        for (pct, expected) in [
            (0.0, C::Clear),
            (24.999, C::Clear),
            (25.0, C::PartlyCloudy),
            (87.499, C::PartlyCloudy),
            (87.5, C::Overcast),
            (100.0, C::Overcast),
        ] {
            assert_eq!(cond(ConditionInputs { cloud_cover_pct: Some(pct), ..DRY }), Some(expected), "{pct}");
        }
        // Clouds alone do not say that nothing falls.
        assert_eq!(cond(ConditionInputs { cloud_cover_pct: Some(10.0), ..NONE }), None);
        // 6. Nothing to go on; NaN is missing.
        assert_eq!(cond(NONE), None);
        assert_eq!(cond(ConditionInputs { precipitation_mm_h: Some(0.0), visibility_km: Some(20.0), ..NONE }), None);
        assert_eq!(cond(ConditionInputs { cloud_cover_pct: Some(f64::NAN), ..NONE }), None);
        assert_eq!(
            cond(ConditionInputs { visibility_km: Some(f64::NAN), cloud_cover_pct: Some(0.0), ..DRY }),
            Some(C::Clear)
        );
    }

    /// An hour `hours_before` the frame's with these values.
    fn hour(
        hours_before: u32,
        mm_h: Option<f64>,
        precip_type: Option<PrecipType>,
        temperature: Option<f64>,
    ) -> RoadHour {
        RoadHour {
            hours_before,
            precipitation_mm_h: mm_h,
            precip_type,
            temperature_c: temperature,
            snow_depth_cm: None,
        }
    }

    /// Hours 0..=6 dry at `temperature`, with `wet` (mm/h, type, temperature) at `at` hours before.
    fn series_with(at: u32, mm_h: f64, precip_type: Option<PrecipType>, temperature: f64, now_c: f64) -> Vec<RoadHour> {
        (0..=ROAD_LOOKBACK_H)
            .map(|h| {
                if h == at {
                    hour(h, Some(mm_h), precip_type, Some(if h == 0 { now_c } else { temperature }))
                } else {
                    hour(h, Some(0.0), None, Some(if h == 0 { now_c } else { temperature }))
                }
            })
            .collect()
    }

    #[test]
    fn road_rain_keeps_wet_three_hours() {
        for at in 0..=ROAD_LOOKBACK_H {
            let expected = if at <= 3 { RoadSurface::Wet } else { RoadSurface::Dry };
            let hours = series_with(at, 2.0, Some(PrecipType::Rain), 15.0, 15.0);
            assert_eq!(road_surface(&hours), Some(expected), "rain {at} h before");
            // Order does not matter.
            let reversed: Vec<RoadHour> = hours.iter().rev().copied().collect();
            assert_eq!(road_surface(&reversed), Some(expected), "rain {at} h before, reversed");
        }
        // 0.1 mm/h exactly counts; just below does not.
        assert_eq!(road_surface(&series_with(1, 0.1, Some(PrecipType::Drizzle), 15.0, 15.0)), Some(RoadSurface::Wet));
        assert_eq!(road_surface(&series_with(1, 0.0999, Some(PrecipType::Rain), 15.0, 15.0)), Some(RoadSurface::Dry));
        // A type with an unknown amount counts.
        let mut hours = series_with(2, 0.0, None, 15.0, 15.0);
        hours[2] = hour(2, None, Some(PrecipType::Rain), Some(15.0));
        assert_eq!(road_surface(&hours), Some(RoadSurface::Wet));
        // The source saying nothing falls: dry, whatever the amount.
        assert_eq!(road_surface(&series_with(0, 3.0, Some(PrecipType::None), 15.0, 15.0)), Some(RoadSurface::Dry));
    }

    #[test]
    fn road_snow() {
        // Snow falling now at -5 C; sleet and hail too; but snow an hour ago is not snow now.
        for t in [PrecipType::Snow, PrecipType::Sleet, PrecipType::Hail] {
            assert_eq!(road_surface(&series_with(0, 1.0, Some(t), -5.0, -5.0)), Some(RoadSurface::Snow), "{t:?}");
            let mut hours = series_with(0, 0.0, None, -5.0, -5.0);
            hours[0] = hour(0, None, Some(t), None);
            assert_eq!(road_surface(&hours), Some(RoadSurface::Snow), "{t:?}, no amount, no temperature");
        }
        assert_eq!(road_surface(&series_with(1, 1.0, Some(PrecipType::Snow), -5.0, -5.0)), Some(RoadSurface::Dry));
        // Snow lying, no precipitation for days: snow at -5 C, wet (melting) at +5 C; the edge at 2 C.
        let lying = |depth: f64, now_c: Option<f64>| {
            let mut hours = series_with(0, 0.0, None, -5.0, 0.0);
            hours[0] = RoadHour { snow_depth_cm: Some(depth), temperature_c: now_c, ..hours[0] };
            road_surface(&hours)
        };
        assert_eq!(lying(10.0, Some(-5.0)), Some(RoadSurface::Snow));
        assert_eq!(lying(10.0, Some(5.0)), Some(RoadSurface::Wet));
        assert_eq!(lying(1.0, Some(1.99)), Some(RoadSurface::Snow));
        assert_eq!(lying(1.0, Some(2.0)), Some(RoadSurface::Wet));
        assert_eq!(lying(0.99, Some(-5.0)), Some(RoadSurface::Dry));
        // The depth needs the temperature now.
        assert_eq!(lying(10.0, None), None);
        assert_eq!(lying(0.0, None), Some(RoadSurface::Dry));
    }

    #[test]
    fn road_ice() {
        // Freezing rain at -1 C: ice, and for three hours after; at any temperature.
        for at in 0..=ROAD_LOOKBACK_H {
            let hours = series_with(at, 0.5, Some(PrecipType::FreezingRain), -1.0, -1.0);
            let expected = if at <= 3 { RoadSurface::Ice } else { RoadSurface::Dry };
            assert_eq!(road_surface(&hours), Some(expected), "freezing rain {at} h before");
        }
        assert_eq!(
            road_surface(&series_with(0, 0.5, Some(PrecipType::FreezingRain), 3.0, 3.0)),
            Some(RoadSurface::Ice)
        );
        let mut hours = series_with(1, 0.0, None, -1.0, -1.0);
        hours[1] = hour(1, None, Some(PrecipType::FreezingRain), None);
        assert_eq!(road_surface(&hours), Some(RoadSurface::Ice), "freezing rain, amount unknown");
        assert_eq!(
            road_surface(&series_with(1, 0.05, Some(PrecipType::FreezingRain), -1.0, -1.0)),
            Some(RoadSurface::Dry)
        );
        // Rain at +1 C, then -1 C now within three hours: ice; 0.0 C exactly: ice; above: wet.
        for at in 1..=3 {
            assert_eq!(road_surface(&series_with(at, 1.0, Some(PrecipType::Rain), 1.0, -1.0)), Some(RoadSurface::Ice));
        }
        assert_eq!(road_surface(&series_with(4, 1.0, Some(PrecipType::Rain), 1.0, -1.0)), Some(RoadSurface::Dry));
        assert_eq!(road_surface(&series_with(2, 1.0, Some(PrecipType::Rain), 1.0, 0.0)), Some(RoadSurface::Ice));
        assert_eq!(road_surface(&series_with(2, 1.0, Some(PrecipType::Rain), 1.0, 0.01)), Some(RoadSurface::Wet));
        // Ice beats snow: rain two hours ago, snow falling now at -1 C.
        let mut hours = series_with(2, 1.0, Some(PrecipType::Rain), 1.0, -1.0);
        hours[0] = hour(0, Some(1.0), Some(PrecipType::Snow), Some(-1.0));
        assert_eq!(road_surface(&hours), Some(RoadSurface::Ice));
        hours[0].temperature_c = Some(0.5);
        assert_eq!(road_surface(&hours), Some(RoadSurface::Snow));
    }

    #[test]
    fn road_unknown_type() {
        // By the hour's own temperature: rain from 2 C, snow at or below 0 C, sleet between.
        assert_eq!(road_surface(&series_with(0, 1.0, None, 5.0, 2.0)), Some(RoadSurface::Wet));
        assert_eq!(road_surface(&series_with(0, 1.0, None, 5.0, 1.0)), Some(RoadSurface::Snow));
        assert_eq!(road_surface(&series_with(0, 1.0, None, 5.0, 0.0)), Some(RoadSurface::Snow));
        assert_eq!(road_surface(&series_with(2, 1.0, None, 2.0, 5.0)), Some(RoadSurface::Wet));
        // Sleet in an earlier hour does not wet the road (only drizzle and rain do).
        assert_eq!(road_surface(&series_with(2, 1.0, None, 1.0, 5.0)), Some(RoadSurface::Dry));
        // At an unknown temperature: answered only where liquid and frozen agree.
        let mut hours = series_with(2, 1.0, None, 5.0, 5.0);
        hours[2].temperature_c = None;
        assert_eq!(road_surface(&hours), None, "wet or dry");
        hours[1] = hour(1, Some(1.0), Some(PrecipType::FreezingRain), Some(5.0));
        assert_eq!(road_surface(&hours), Some(RoadSurface::Ice), "ice either way");
        let mut hours = series_with(3, 1.0, Some(PrecipType::Rain), 5.0, 5.0);
        hours[1] = hour(1, Some(1.0), None, None);
        assert_eq!(road_surface(&hours), Some(RoadSurface::Wet), "wet either way");
    }

    #[test]
    fn road_missing_inputs() {
        // No precipitation value in the frame's hour, or no frame's hour at all.
        let mut hours = series_with(2, 1.0, Some(PrecipType::Rain), 5.0, 5.0);
        hours[0].precipitation_mm_h = None;
        assert_eq!(road_surface(&hours), None);
        hours[0].precipitation_mm_h = Some(f64::NAN);
        assert_eq!(road_surface(&hours), None);
        assert_eq!(road_surface(&hours[1..]), None);
        assert_eq!(road_surface(&[]), None);
        // A missing hour in the window: wet still decides, dry does not.
        let mut hours = series_with(2, 1.0, Some(PrecipType::Rain), 5.0, 5.0);
        hours[3].precipitation_mm_h = None;
        assert_eq!(road_surface(&hours), Some(RoadSurface::Wet));
        let mut hours = series_with(5, 1.0, Some(PrecipType::Rain), 5.0, 5.0);
        hours[3].precipitation_mm_h = None;
        assert_eq!(road_surface(&hours), None);
        hours.remove(3);
        assert_eq!(road_surface(&hours), None, "hour 3 absent");
        // Missing hours beyond the window do not matter.
        let hours = series_with(0, 0.0, None, 5.0, 5.0);
        assert_eq!(road_surface(&hours[..4]), Some(RoadSurface::Dry));
        // The temperature now, where liquid precipitation needs it (ice or wet).
        let mut hours = series_with(1, 1.0, Some(PrecipType::Rain), 5.0, 5.0);
        hours[0].temperature_c = None;
        assert_eq!(road_surface(&hours), None);
        // ... and not where nothing fell.
        let mut hours = series_with(0, 0.0, None, 5.0, 5.0);
        hours[0].temperature_c = None;
        assert_eq!(road_surface(&hours), Some(RoadSurface::Dry));
    }

    #[test]
    fn road_ignores_hours_beyond_lookback_and_duplicates() {
        let mut hours = series_with(0, 0.0, None, 5.0, 5.0);
        for h in [ROAD_LOOKBACK_H + 1, 100, u32::MAX] {
            hours.push(hour(h, Some(5.0), Some(PrecipType::FreezingRain), Some(-5.0)));
        }
        assert_eq!(road_surface(&hours), Some(RoadSurface::Dry));
        // Where two entries share an hour, the first is used.
        let mut first = series_with(1, 1.0, Some(PrecipType::Rain), 5.0, 5.0);
        first.push(hour(1, Some(0.0), None, Some(5.0)));
        assert_eq!(road_surface(&first), Some(RoadSurface::Wet));
        first.insert(0, hour(1, Some(0.0), None, Some(5.0)));
        assert_eq!(road_surface(&first), Some(RoadSurface::Dry));
    }
}
