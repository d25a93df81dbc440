//! The sun stage: altitude, azimuth and refracted altitude of the sun for every frame with a
//! position, and for frames with a heading the angle to the sensor's axis and whether the
//! sun is in its field of view.

use std::collections::BTreeMap;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::frame::Frame;
use crate::solar::{self, Atmosphere, FieldOfView, Orientation};
use crate::stage::{BatchError, Column, FrameOutcome, Measure, Stage, StageTable, Value};
use crate::timescale::Ut1JulianDate;

/// Version 1: NREL SPA (solar-positioning 0.7.2) with UT1 - UTC and delta T from IERS EOP C04.
pub const SUN_STAGE_VERSION: u32 = 1;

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
            .domain(0.0, 360.0),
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
        // 0/1; NULL without heading.
        Column::integer("in_fov")
            .check("in_fov IN (0, 1)")
            .flag_label("sun_in_fov")
            .titled("Sun in the field of view", "share of frames"),
    ],
    needs: &[],
    // Night: after civil dusk. Low sun: glare-prone.
    measures: &[
        Measure::count("sun_frames", "altitude_deg"),
        Measure::sum("sun_altitude_sum", "altitude_deg"),
        Measure::count("sun_night_frames", "altitude_deg").below(-6.0),
        Measure::count("sun_low_frames", "altitude_deg").below(10.0),
    ],
};

/// What the computation needs, shared by the workers.
#[derive(Debug)]
struct SunParams {
    atmosphere: Atmosphere,
    default_optics: SensorOptics,
    sensors: BTreeMap<String, SensorOptics>,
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
            }),
        })
    }
}

/// The row for one frame, or why there is none.
fn annotate(frame: &Frame, params: &SunParams) -> FrameOutcome {
    let (Some(lat), Some(lon)) = (frame.lat, frame.lon) else {
        return FrameOutcome::Failed {
            frame_id: frame.frame_id,
            error: "frame has no position (lat/lon)".into(),
            retryable: false,
        };
    };
    let time = Ut1JulianDate::from_utc(frame.time);
    let sun = match solar::sun_position(time, lat, lon, frame.alt_m.unwrap_or(0.0), params.atmosphere) {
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
            (
                Some(solar::angle_from_axis_deg(altitude, azimuth, orientation)),
                Some(solar::in_field_of_view(altitude, azimuth, orientation, fov)),
            )
        }
        None => (None, None),
    };
    FrameOutcome::Done {
        frame_id: frame.frame_id,
        values: vec![
            Value::Real(sun.altitude_deg),
            Value::Real(sun.azimuth_deg),
            Value::Real(sun.altitude_refracted_deg),
            camera_angle.into(),
            in_fov.into(),
        ],
    }
}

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
        tokio::task::spawn_blocking(move || frames.iter().map(|frame| annotate(frame, &params)).collect())
            .await
            .map_err(|e| BatchError::Fail(format!("sun worker panicked: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::FrameKind;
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
        let FrameOutcome::Done { values, .. } = annotate(&frame(None), &stage().params) else { panic!() };
        assert_eq!(values[3], Value::Null);
        assert_eq!(values[4], Value::Null);
        let Value::Real(altitude) = values[0] else { panic!() };
        // Pittsburgh, noon local summer time around the solstice: high sun.
        assert!((60.0..75.0).contains(&altitude), "{altitude}");
    }

    #[test]
    fn camera_facing_the_sun_sees_it() {
        let FrameOutcome::Done { values, .. } = annotate(&frame(None), &stage().params) else { panic!() };
        let Value::Real(azimuth) = values[1] else { panic!() };
        let FrameOutcome::Done { values, .. } = annotate(&frame(Some(azimuth)), &stage().params) else { panic!() };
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
        let FrameOutcome::Done { values, .. } = annotate(&frame(Some(azimuth)), &pitched.params) else { panic!() };
        assert_eq!(values[4], Value::Integer(1));
    }

    #[test]
    fn missing_position_is_a_permanent_failure() {
        let mut frame = frame(None);
        frame.lat = None;
        let outcome = annotate(&frame, &stage().params);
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
