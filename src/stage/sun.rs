//! The sun stage: altitude, azimuth and refracted altitude of the sun for every frame with a
//! position, the time of day and twilight phase they make, and for frames with a heading the
//! angle to the sensor's axis and whether the sun is in its field of view (and above the
//! horizon).

use std::collections::BTreeMap;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::contract::{BatchError, Column, ColumnRef, Frame, FrameOutcome, Measure, StageTable, Value};
use crate::solar::{self, Atmosphere, Ephemeris, FieldOfView, Orientation, TimeOfDay, Twilight};
use crate::stage::Stage;
use crate::timescale::Ut1JulianDate;

/// Version 1: NREL SPA (solar-positioning 0.7.2) with UT1 - UTC and delta T from IERS EOP C04.
/// Version 2: `in_fov` only while the sun's upper limb is above the horizon (version 1 said
/// "in view" for a sun below it whose centre projected into the image); `time_of_day` and
/// `twilight`.
/// Version 3: SPA's time-dependent part interpolated between whole minutes
/// ([`solar::Ephemeris`]): positions within 1.4e-7 deg of version 2's, in a fifth of the time.
pub const SUN_STAGE_VERSION: u32 = 3;

/// A sensor's field of view and pitch, for `sun_in_fov` and `sun_camera_angle_deg`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorOptics {
    pub horizontal_deg: f64,
    pub vertical_deg: f64,
    #[serde(default)]
    pub pitch_deg: f64,
}

/// The `[sun]` section of the configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SunConfig {
    pub pressure_hpa: f64,
    pub temperature_c: f64,
    pub default_fov: FieldOfView,
    pub sensors: BTreeMap<String, SensorOptics>,
}

impl Default for SunConfig {
    fn default() -> Self {
        let atmosphere = Atmosphere::default();
        SunConfig {
            pressure_hpa: atmosphere.pressure_hpa,
            temperature_c: atmosphere.temperature_c,
            default_fov: FieldOfView::PIT30M_FRONT,
            sensors: BTreeMap::new(),
        }
    }
}

impl SunConfig {
    /// Refuses values the solar computation cannot use, naming the key.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.pressure_hpa.is_finite() && (0.0..5000.0).contains(&self.pressure_hpa) && self.pressure_hpa > 0.0,
            "self.pressure_hpa must be between 0 and 5000 hPa"
        );
        anyhow::ensure!(
            self.temperature_c.is_finite() && (-273.0..100.0).contains(&self.temperature_c),
            "self.temperature_c must be between -273 and 100 C"
        );
        anyhow::ensure!(self.default_fov.is_valid(), "sun.default_fov angles must be between 0 and 180 degrees");
        for (name, optics) in &self.sensors {
            let fov = FieldOfView { horizontal_deg: optics.horizontal_deg, vertical_deg: optics.vertical_deg };
            anyhow::ensure!(fov.is_valid(), "sun.sensors.{name}: angles must be between 0 and 180 degrees");
            anyhow::ensure!(
                optics.pitch_deg.is_finite() && optics.pitch_deg.abs() <= 90.0,
                "sun.sensors.{name}.pitch_deg must be between -90 and 90"
            );
        }
        Ok(())
    }
}

/// NREL SPA, topocentric, for the frame's time and place.
pub(crate) static SUN_TABLE: StageTable = StageTable {
    name: "sun",
    columns: &[
        // Geometric (no refraction): Pit30M's sun altitude.
        Column::real("altitude_deg")
            .required()
            .label("sun_altitude_deg")
            .titled("Sun altitude", "degrees above the horizon")
            .domain(-90.0, 90.0),
        // Clockwise from north.
        Column::real("azimuth_deg")
            .required()
            .label("sun_azimuth_deg")
            .titled("Sun azimuth", "degrees clockwise from north")
            .domain(0.0, 360.0)
            .circular(),
        // Apparent, for the configured atmosphere.
        Column::real("altitude_refracted_deg")
            .required()
            .label("sun_altitude_refracted_deg")
            .titled("Apparent sun altitude", "degrees, with refraction")
            .domain(-90.0, 90.0),
        // Sun vs optical axis; NULL without heading.
        Column::real("camera_angle_deg")
            .label("sun_camera_angle_deg")
            .titled("Sun to camera axis", "degrees")
            .domain(0.0, 180.0),
        // 0/1, 1 only with the upper limb above the horizon; NULL without heading.
        Column::integer("in_fov")
            .check("in_fov IN (0, 1)")
            .flag_label("sun_in_fov")
            .titled("Sun in the field of view", "share of frames"),
        // day, dawn, dusk, night (solar::TimeOfDay); NULL on rows of version 1.
        Column::text("time_of_day")
            .check("time_of_day = 'day' OR time_of_day = 'dawn' OR time_of_day = 'dusk' OR time_of_day = 'night'")
            .label("time_of_day")
            .category()
            .since(1)
            .titled("Time of day", "by the sun: day, dawn, dusk (civil twilight), night"),
        // civil, nautical, astronomical; NULL by day and below -18 degrees.
        Column::text("twilight")
            .check("twilight = 'civil' OR twilight = 'nautical' OR twilight = 'astronomical'")
            .label("twilight")
            .category()
            .since(1)
            .titled("Twilight", "phase, by the sun's altitude"),
    ],
    needs: &[],
    // Night: after civil dusk. Low sun: glare-prone.
    measures: &[
        Measure::count("sun_frames", "altitude_deg"),
        Measure::sum("sun_altitude_sum", "altitude_deg"),
        Measure::count("sun_night_frames", "altitude_deg").below(solar::CIVIL_DEG),
        Measure::count("sun_low_frames", "altitude_deg").below(10.0),
        Measure::count("sun_day_frames", "time_of_day").is("day"),
        Measure::count("sun_dawn_frames", "time_of_day").is("dawn"),
        Measure::count("sun_dusk_frames", "time_of_day").is("dusk"),
    ],
    indexes: &[],
};

/// What the computation needs, shared by the workers.
#[derive(Debug)]
struct SunParams {
    atmosphere: Atmosphere,
    default_optics: SensorOptics,
    sensors: BTreeMap<String, SensorOptics>,
    category_texts: CategoryTexts,
}

/// The category columns' texts, made once: every row shares them (a clone is a reference
/// count, not an allocation per frame).
#[derive(Debug)]
struct CategoryTexts {
    time_of_day: [Value; 4],
    twilight: [Value; 3],
}

impl CategoryTexts {
    fn new() -> CategoryTexts {
        let text = |s: &str| Value::Text(s.into());
        CategoryTexts {
            time_of_day: [TimeOfDay::Day, TimeOfDay::Dawn, TimeOfDay::Dusk, TimeOfDay::Night].map(|t| text(t.as_str())),
            twilight: [Twilight::Civil, Twilight::Nautical, Twilight::Astronomical].map(|t| text(t.as_str())),
        }
    }

    fn time_of_day(&self, time_of_day: TimeOfDay) -> Value {
        self.time_of_day[time_of_day as usize].clone()
    }

    fn twilight(&self, twilight: Twilight) -> Value {
        self.twilight[twilight as usize].clone()
    }
}

pub struct SunStage {
    params: Arc<SunParams>,
}

impl SunStage {
    pub fn new(config: &SunConfig) -> anyhow::Result<Self> {
        let default_optics = SensorOptics {
            horizontal_deg: config.default_fov.horizontal_deg,
            vertical_deg: config.default_fov.vertical_deg,
            pitch_deg: 0.0,
        };
        Ok(SunStage {
            params: Arc::new(SunParams {
                atmosphere: Atmosphere { pressure_hpa: config.pressure_hpa, temperature_c: config.temperature_c },
                default_optics,
                sensors: config.sensors.clone(),
                category_texts: CategoryTexts::new(),
            }),
        })
    }
}

/// The row for one frame, or why there is none. `ephemeris`: the batch's, so that frames of
/// the same minutes share SPA's time-dependent part.
fn annotate(frame: &Frame, params: &SunParams, ephemeris: &mut Ephemeris) -> FrameOutcome {
    let (Some(lat), Some(lon)) = (frame.lat, frame.lon) else {
        return FrameOutcome::Failed {
            frame_id: frame.frame_id,
            error: "frame has no position (lat/lon)".into(),
            retryable: false,
        };
    };
    let time = Ut1JulianDate::from_utc(frame.time);
    let sun = match ephemeris.sun_position(time, lat, lon, frame.alt_m.unwrap_or(0.0), params.atmosphere) {
        Ok(sun) => sun,
        Err(error) => {
            return FrameOutcome::Failed { frame_id: frame.frame_id, error: error.to_string(), retryable: false };
        }
    };
    let (camera_angle, in_fov) = match frame.heading_deg {
        Some(heading_deg) => {
            let optics = params.sensors.get(frame.sensor.as_ref()).unwrap_or(&params.default_optics);
            let orientation = Orientation { heading_deg, pitch_deg: optics.pitch_deg };
            let fov = FieldOfView { horizontal_deg: optics.horizontal_deg, vertical_deg: optics.vertical_deg };
            let (altitude, azimuth) = (sun.altitude_refracted_deg, sun.azimuth_deg);
            // The centre can project into a pitched-down image while the Earth hides the disc.
            let visible = solar::sun_is_up(sun.altitude_deg);
            (
                Some(solar::angle_from_axis_deg(altitude, azimuth, orientation)),
                Some(visible && solar::in_field_of_view(altitude, azimuth, orientation, fov)),
            )
        }
        None => (None, None),
    };
    let time_of_day = TimeOfDay::of(sun.altitude_deg, sun.azimuth_deg);
    let twilight = Twilight::of(sun.altitude_deg);
    let mut row = SUN_TABLE.row();
    row.set(ALTITUDE, Value::Real(sun.altitude_deg))
        .set(AZIMUTH, Value::Real(sun.azimuth_deg))
        .set(ALTITUDE_REFRACTED, Value::Real(sun.altitude_refracted_deg))
        .set(CAMERA_ANGLE, camera_angle)
        .set(IN_FOV, in_fov)
        .set(TIME_OF_DAY, params.category_texts.time_of_day(time_of_day))
        .set(TWILIGHT, twilight.map_or(Value::Null, |phase| params.category_texts.twilight(phase)));
    FrameOutcome::Done { frame_id: frame.frame_id, values: row.finish() }
}

// The sun table's columns, by name.
const ALTITUDE: ColumnRef = SUN_TABLE.column("altitude_deg");
const AZIMUTH: ColumnRef = SUN_TABLE.column("azimuth_deg");
const ALTITUDE_REFRACTED: ColumnRef = SUN_TABLE.column("altitude_refracted_deg");
const CAMERA_ANGLE: ColumnRef = SUN_TABLE.column("camera_angle_deg");
const IN_FOV: ColumnRef = SUN_TABLE.column("in_fov");
const TIME_OF_DAY: ColumnRef = SUN_TABLE.column("time_of_day");
const TWILIGHT: ColumnRef = SUN_TABLE.column("twilight");

#[async_trait::async_trait]
impl Stage for SunStage {
    fn table(&self) -> &'static StageTable {
        &SUN_TABLE
    }

    fn version(&self) -> u32 {
        SUN_STAGE_VERSION
    }

    fn reads_files(&self) -> bool {
        false
    }

    fn params(&self) -> serde_json::Value {
        let p = &self.params;
        serde_json::json!({
            "pressure_hpa": p.atmosphere.pressure_hpa,
            "temperature_c": p.atmosphere.temperature_c,
            "default_fov": [p.default_optics.horizontal_deg, p.default_optics.vertical_deg],
            "sensors": p.sensors,
        })
    }

    async fn process(&self, frames: Arc<[Frame]>) -> Result<Vec<FrameOutcome>, BatchError> {
        let params = Arc::clone(&self.params);
        tokio::task::spawn_blocking(move || {
            let mut ephemeris = Ephemeris::new();
            frames.iter().map(|frame| annotate(frame, &params, &mut ephemeris)).collect()
        })
        .await
        .map_err(|e| BatchError::Fail(format!("sun worker panicked: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::FrameKind;
    use crate::timescale::UtcNanos;

    fn frame(heading_deg: Option<f64>) -> Frame {
        Frame {
            frame_id: 7,
            trip_pk: 1,
            trip_id: "trip".into(),
            sensor: "cam".into(),
            kind: FrameKind::Image,
            time: UtcNanos::parse_rfc3339("2017-06-21T16:00:00Z").unwrap(),
            lat: Some(40.44),
            lon: Some(-79.99),
            alt_m: Some(300.0),
            heading_deg,
            path: None,
            upstream: Vec::new(),
        }
    }

    fn stage() -> SunStage {
        SunStage::new(&SunConfig::default()).unwrap()
    }

    #[test]
    fn no_heading_means_null_camera_columns() {
        let FrameOutcome::Done { values, .. } = annotate(&frame(None), &stage().params, &mut Ephemeris::new()) else {
            panic!()
        };
        assert_eq!(values[3], Value::Null);
        assert_eq!(values[4], Value::Null);
        let Value::Real(altitude) = values[0] else { panic!() };
        // Pittsburgh, noon local summer time around the solstice: high sun.
        assert!((60.0..75.0).contains(&altitude), "{altitude}");
    }

    #[test]
    fn camera_facing_the_sun_sees_it() {
        let FrameOutcome::Done { values, .. } = annotate(&frame(None), &stage().params, &mut Ephemeris::new()) else {
            panic!()
        };
        let Value::Real(azimuth) = values[1] else { panic!() };
        let FrameOutcome::Done { values, .. } = annotate(&frame(Some(azimuth)), &stage().params, &mut Ephemeris::new())
        else {
            panic!()
        };
        // The sun is high (> 60 deg): outside a 52.5 deg-tall view, at its altitude off-axis.
        assert_eq!(values[4], Value::Integer(0));
        let (Value::Real(angle), Value::Real(altitude)) = (&values[3], &values[2]) else { panic!() };
        assert!((angle - altitude).abs() < 1e-9);
        // A camera pitched up to the sun does see it.
        let mut config = SunConfig::default();
        config
            .sensors
            .insert("cam".into(), SensorOptics { horizontal_deg: 60.0, vertical_deg: 40.0, pitch_deg: *altitude });
        let pitched = SunStage::new(&config).unwrap();
        let FrameOutcome::Done { values, .. } = annotate(&frame(Some(azimuth)), &pitched.params, &mut Ephemeris::new())
        else {
            panic!()
        };
        assert_eq!(values[4], Value::Integer(1));
    }

    #[test]
    fn a_sun_below_the_horizon_is_never_in_view() {
        // Pittsburgh before dawn on the summer solstice (sunrise 09:50 UTC), a camera facing
        // the sun and pitched down so that the sun's centre projects into the image.
        let mut frame = frame(None);
        frame.time = UtcNanos::parse_rfc3339("2017-06-21T09:35:00Z").unwrap();
        let FrameOutcome::Done { values, .. } = annotate(&frame, &stage().params, &mut Ephemeris::new()) else {
            panic!()
        };
        let (Value::Real(altitude), Value::Real(azimuth)) = (&values[0], &values[1]) else { panic!() };
        assert!((-4.0..solar::HORIZON_DEG).contains(altitude), "{altitude}");
        assert_eq!(values[5], Value::Text("dawn".into()));
        assert_eq!(values[6], Value::Text("civil".into()));
        let mut config = SunConfig::default();
        config
            .sensors
            .insert("cam".into(), SensorOptics { horizontal_deg: 90.0, vertical_deg: 60.0, pitch_deg: -10.0 });
        let pitched_down = SunStage::new(&config).unwrap();
        frame.heading_deg = Some(*azimuth);
        let FrameOutcome::Done { values, .. } = annotate(&frame, &pitched_down.params, &mut Ephemeris::new()) else {
            panic!()
        };
        let optics = config.sensors["cam"];
        let orientation = Orientation { heading_deg: *azimuth, pitch_deg: optics.pitch_deg };
        let fov = FieldOfView { horizontal_deg: optics.horizontal_deg, vertical_deg: optics.vertical_deg };
        let Value::Real(refracted) = values[2] else { panic!() };
        assert!(solar::in_field_of_view(refracted, *azimuth, orientation, fov), "the centre projects into the image");
        assert_eq!(values[4], Value::Integer(0), "but the sun is below the horizon");
        // Twenty minutes later the sun is up, and in view.
        frame.time = UtcNanos::parse_rfc3339("2017-06-21T09:55:00Z").unwrap();
        let FrameOutcome::Done { values, .. } = annotate(&frame, &pitched_down.params, &mut Ephemeris::new()) else {
            panic!()
        };
        assert_eq!(values[4], Value::Integer(1));
        assert_eq!(values[5], Value::Text("day".into()));
        assert_eq!(values[6], Value::Null);
    }

    #[test]
    fn evening_twilight_is_dusk() {
        let mut frame = frame(None);
        // 35 minutes after sunset (00:53 UTC on 2017-06-22), then two and a half hours after.
        frame.time = UtcNanos::parse_rfc3339("2017-06-22T01:15:00Z").unwrap();
        let FrameOutcome::Done { values, .. } = annotate(&frame, &stage().params, &mut Ephemeris::new()) else {
            panic!()
        };
        assert_eq!((&values[5], &values[6]), (&Value::Text("dusk".into()), &Value::Text("civil".into())));
        frame.time = UtcNanos::parse_rfc3339("2017-06-22T03:20:00Z").unwrap();
        let FrameOutcome::Done { values, .. } = annotate(&frame, &stage().params, &mut Ephemeris::new()) else {
            panic!()
        };
        assert_eq!(values[5], Value::Text("night".into()));
    }

    #[test]
    fn missing_position_is_a_permanent_failure() {
        let mut frame = frame(None);
        frame.lat = None;
        let outcome = annotate(&frame, &stage().params, &mut Ephemeris::new());
        assert!(matches!(outcome, FrameOutcome::Failed { retryable: false, .. }), "{outcome:?}");
    }

    #[test]
    fn params_change_with_configuration() {
        let mut config = SunConfig::default();
        let before = SunStage::new(&config).unwrap().params();
        config.pressure_hpa = 900.0;
        assert_ne!(before, SunStage::new(&config).unwrap().params());
    }
}
