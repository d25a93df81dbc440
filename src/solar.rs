//! Solar geometry, pure computation: the sun's topocentric position (NREL SPA through the
//! `solar-positioning` crate) and where it stands relative to a sensor's optical axis.
//!
//! Conventions: altitude is the angle of the sun's centre above the horizon (negative below),
//! azimuth is clockwise from north, both in degrees. "Geometric" altitude has no refraction
//! (Pit30M's definition, skyfield's `altaz()`); "refracted" (apparent) altitude is SPA's
//! standard refraction for a given pressure and temperature, applied down to -0.83337 deg as
//! SPA does. Camera angles use the apparent direction: that is where the camera sees the sun.

use solar_positioning::{Location, RefractionCorrection, SolarPositions, time::JulianDate};

use crate::timescale::{Ut1JulianDate, UtcNanos};

/// Pressure and temperature for the refraction correction.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Atmosphere {
    pub pressure_hpa: f64,
    pub temperature_c: f64,
}

impl Default for Atmosphere {
    /// The standard atmosphere SPA and most tools assume: 1013.25 hPa, 10 C.
    fn default() -> Self {
        Atmosphere { pressure_hpa: 1013.25, temperature_c: 10.0 }
    }
}

/// The sun as seen from one place at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SunPosition {
    /// Geometric topocentric altitude of the sun's centre, no refraction.
    pub altitude_deg: f64,
    /// Clockwise from north, 0..360.
    pub azimuth_deg: f64,
    /// Apparent altitude with refraction for the given atmosphere.
    pub altitude_refracted_deg: f64,
}

/// Why the sun could not be placed (bad coordinates, a time outside SPA's years -2000..6000).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("solar position: {0}")]
pub struct SolarError(String);

/// The sun's topocentric position by NREL SPA for a UT1 time with its delta T.
pub fn sun_position(
    time: Ut1JulianDate,
    latitude_deg: f64,
    longitude_deg: f64,
    height_m: f64,
    atmosphere: Atmosphere,
) -> Result<SunPosition, SolarError> {
    let error = |e: solar_positioning::Error| SolarError(e.to_string());
    let refraction = RefractionCorrection::new(atmosphere.pressure_hpa, atmosphere.temperature_c).map_err(error)?;
    let julian = JulianDate::new(time.jd_ut1, time.delta_t).map_err(error)?;
    // The time-dependent part of SPA (heliocentric series, nutation) is most of the cost;
    // prepare it once and finish both the geometric and the refracted position from it.
    let prepared = SolarPositions::new().for_time_from_julian(julian).map_err(error)?;
    let location = Location { latitude: latitude_deg, longitude: longitude_deg };
    let geometric = prepared.at(location, height_m, None).map_err(error)?;
    let refracted = prepared.at(location, height_m, Some(refraction)).map_err(error)?;
    Ok(SunPosition {
        altitude_deg: geometric.elevation_angle(),
        azimuth_deg: geometric.azimuth(),
        altitude_refracted_deg: refracted.elevation_angle(),
    })
}

/// SPA's time-dependent part at one instant (its steps 1-11, the costly ones: the heliocentric
/// series and nutation): the sun's geocentric right ascension and declination, the Earth-Sun
/// distance, and Greenwich apparent sidereal time.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Geocentric {
    alpha_deg: f64,
    delta_deg: f64,
    r_au: f64,
    nu_deg: f64,
}

impl Geocentric {
    fn at(jd_ut1: f64, delta_t: f64) -> Result<Geocentric, SolarError> {
        let error = |e: solar_positioning::Error| SolarError(e.to_string());
        let julian = JulianDate::new(jd_ut1, delta_t).map_err(error)?;
        let prepared = SolarPositions::new().for_time_from_julian(julian).map_err(error)?;
        let alpha_deg = prepared.right_ascension();
        // The crate keeps sidereal time to itself; at the north pole the observer's position
        // has no parallax in right ascension, so its azimuth is the hour angle plus 180 deg,
        // and the hour angle at longitude 0 is sidereal time minus right ascension.
        let pole = prepared.at(Location { latitude: 90.0, longitude: 0.0 }, 0.0, None).map_err(error)?;
        Ok(Geocentric {
            alpha_deg,
            delta_deg: prepared.declination(),
            r_au: prepared.earth_radius_vector().ok_or_else(|| SolarError("SPA gave no Earth-Sun distance".into()))?,
            nu_deg: (pole.azimuth() - 180.0 + alpha_deg).rem_euclid(360.0),
        })
    }

    /// The values a fraction `t` (0..1) of the way from `self` to `next`, the angles along
    /// their shorter way round.
    fn towards(&self, next: &Geocentric, t: f64) -> Geocentric {
        let angle = |a: f64, b: f64| {
            let step = (b - a + 180.0).rem_euclid(360.0) - 180.0;
            (a + t * step).rem_euclid(360.0)
        };
        Geocentric {
            alpha_deg: angle(self.alpha_deg, next.alpha_deg),
            delta_deg: self.delta_deg + t * (next.delta_deg - self.delta_deg),
            r_au: self.r_au + t * (next.r_au - self.r_au),
            nu_deg: angle(self.nu_deg, next.nu_deg),
        }
    }

    /// SPA's topocentric part (steps 12-17), as `solar_positioning`'s `spa::solar_position`
    /// computes it, for the geometric and the refracted position at once.
    fn topocentric(
        &self,
        latitude_deg: f64,
        longitude_deg: f64,
        height_m: f64,
        refraction: RefractionCorrection,
    ) -> SunPosition {
        const FLATTENING: f64 = 0.99664719;
        const EARTH_RADIUS_M: f64 = 6378140.0;
        let h_deg = (self.nu_deg + longitude_deg - self.alpha_deg).rem_euclid(360.0);
        let h = h_deg.to_radians();
        let sin_xi = (8.794 / (3600.0 * self.r_au)).to_radians().sin();
        let phi = latitude_deg.to_radians();
        let (sin_phi, cos_phi) = phi.sin_cos();
        let (sin_delta, cos_delta) = self.delta_deg.to_radians().sin_cos();
        let (sin_h, cos_h) = h.sin_cos();
        let (sin_u, cos_u) = (FLATTENING * phi.tan()).atan().sin_cos();
        let y = FLATTENING.mul_add(sin_u, (height_m / EARTH_RADIUS_M) * sin_phi);
        let x = (height_m / EARTH_RADIUS_M).mul_add(cos_phi, cos_u);
        let denominator = (x * sin_xi).mul_add(-cos_h, cos_delta);
        let delta_alpha_deg = (-x * sin_xi * sin_h).atan2(denominator).to_degrees();
        let delta_prime_deg =
            (y.mul_add(-sin_xi, sin_delta) * delta_alpha_deg.to_radians().cos()).atan2(denominator).to_degrees();
        let h_prime = (h_deg - delta_alpha_deg).to_radians();
        let (sin_dp, cos_dp) = delta_prime_deg.to_radians().sin_cos();
        let (sin_hp, cos_hp) = h_prime.sin_cos();
        let cos_zenith = sin_phi.mul_add(sin_dp, cos_phi * cos_dp * cos_hp);
        let zenith = cos_zenith.clamp(-1.0, 1.0).acos().to_degrees();
        let azimuth = (180.0 + sin_hp.atan2((sin_dp / cos_dp).mul_add(-cos_phi, cos_hp * sin_phi)).to_degrees())
            .rem_euclid(360.0);
        let altitude = 90.0 - zenith;
        let refracted = if altitude > REFRACTION_CUTOFF_DEG {
            let phase = (altitude + 10.3 / (altitude + 5.11)).to_radians();
            let correction = (refraction.pressure() / 1010.0) * (283.0 / (273.0 + refraction.temperature())) * 1.02
                / (60.0 * phase.tan());
            90.0 - (zenith - correction)
        } else {
            altitude
        };
        SunPosition { altitude_deg: altitude, azimuth_deg: azimuth, altitude_refracted_deg: refracted }
    }
}

/// SPA applies refraction down to this geometric altitude (its own constant).
const REFRACTION_CUTOFF_DEG: f64 = -0.83337;

/// [`sun_position`] for many frames: SPA's time-dependent part (most of its cost) is computed
/// at whole minutes of UT1 and interpolated between them; the part that depends on the place
/// (hour angle, parallax, refraction) is SPA's own for each frame. Over a minute the
/// interpolated values depart from SPA's by under 1e-9 deg (the sun's right ascension and
/// declination curve by that little; sidereal time is linear), so positions agree with
/// [`sun_position`] to 1e-6 deg, the precision of a Julian Date in a double (tested over
/// every latitude, 1990-2035). Keeps the last few minutes: frames in time order reuse them.
#[derive(Debug, Default)]
pub struct Ephemeris {
    /// (minute of UT1 since the Julian Date epoch, SPA's time-dependent part then), most
    /// recent first.
    minutes: Vec<(i64, Geocentric)>,
}

impl Ephemeris {
    const MINUTES_KEPT: usize = 4;
    const MINUTE_DAYS: f64 = 1.0 / 1440.0;

    pub fn new() -> Ephemeris {
        Ephemeris::default()
    }

    /// SPA's time-dependent part at a whole minute, with that minute's own delta T: a pure
    /// function of the minute, so that a frame's position never depends on which frames
    /// shared its batch (a fleet's workers split batches their own way).
    fn minute(&mut self, minute: i64) -> Result<Geocentric, SolarError> {
        if let Some(&(_, found)) = self.minutes.iter().find(|(m, _)| *m == minute) {
            return Ok(found);
        }
        let jd_ut1 = minute as f64 * Self::MINUTE_DAYS;
        // Delta T for the minute taken as UTC (within 0.9 s of UT1: delta T moves by 3e-8 s).
        let unix_ns = ((jd_ut1 - 2_440_587.5) * 86_400e9).round().clamp(i64::MIN as f64, i64::MAX as f64) as i64;
        let found = Geocentric::at(jd_ut1, crate::timescale::tt_minus_ut1(UtcNanos(unix_ns)))?;
        self.minutes.insert(0, (minute, found));
        self.minutes.truncate(Self::MINUTES_KEPT);
        Ok(found)
    }

    /// The sun's position, as [`sun_position`] gives it (errors included).
    pub fn sun_position(
        &mut self,
        time: Ut1JulianDate,
        latitude_deg: f64,
        longitude_deg: f64,
        height_m: f64,
        atmosphere: Atmosphere,
    ) -> Result<SunPosition, SolarError> {
        let valid = (-90.0..=90.0).contains(&latitude_deg)
            && (-180.0..=180.0).contains(&longitude_deg)
            && height_m.is_finite()
            && time.jd_ut1.is_finite();
        let refraction = RefractionCorrection::new(atmosphere.pressure_hpa, atmosphere.temperature_c);
        let (true, Ok(refraction)) = (valid, refraction) else {
            // What is wrong, in SPA's words.
            return sun_position(time, latitude_deg, longitude_deg, height_m, atmosphere);
        };
        let minutes = time.jd_ut1 / Self::MINUTE_DAYS;
        let minute = minutes.floor();
        let before = self.minute(minute as i64)?;
        let after = self.minute(minute as i64 + 1)?;
        Ok(before.towards(&after, minutes - minute).topocentric(latitude_deg, longitude_deg, height_m, refraction))
    }
}

/// The geometric altitude of the sun's centre at sunrise and sunset, as almanacs and
/// skyfield's `dark_twilight_day` define them: the upper limb on a sea-level horizon, the
/// centre 16' (semidiameter) plus 34' (standard refraction) below it.
pub const HORIZON_DEG: f64 = -0.8333;
/// The lower edges of civil, nautical and astronomical twilight (geometric altitude).
pub const CIVIL_DEG: f64 = -6.0;
pub const NAUTICAL_DEG: f64 = -12.0;
pub const ASTRONOMICAL_DEG: f64 = -18.0;

/// Whether any of the sun's disc stands above the horizon: its upper limb has risen
/// ([`HORIZON_DEG`]). Below it the Earth hides the sun from every camera, whatever the
/// camera's pitch.
pub fn sun_is_up(altitude_deg: f64) -> bool {
    altitude_deg >= HORIZON_DEG
}

/// Whether the sun's altitude is growing. Altitude follows the hour angle H as
/// sin(alt) = sin(lat) sin(dec) + cos(lat) cos(dec) cos(H), so it grows exactly while
/// sin(H) < 0, i.e. while the sun is east of the meridian (azimuth between 0 and 180). The
/// declination's own drift (under 0.4 degrees a day) decides only within minutes of the
/// lower culmination in polar summer or winter, where the sun neither rises nor sets.
pub fn sun_is_rising(azimuth_deg: f64) -> bool {
    azimuth_deg.rem_euclid(360.0) < 180.0
}

/// The part of the day by the sun, as BDD100K's and ZOD's time-of-day tags name it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimeOfDay {
    /// The upper limb above the horizon ([`HORIZON_DEG`] and up).
    Day,
    /// Civil twilight (down to [`CIVIL_DEG`]) with the sun rising.
    Dawn,
    /// Civil twilight with the sun setting.
    Dusk,
    /// Below [`CIVIL_DEG`].
    Night,
}

impl TimeOfDay {
    pub fn of(altitude_deg: f64, azimuth_deg: f64) -> TimeOfDay {
        if sun_is_up(altitude_deg) {
            TimeOfDay::Day
        } else if altitude_deg >= CIVIL_DEG {
            if sun_is_rising(azimuth_deg) { TimeOfDay::Dawn } else { TimeOfDay::Dusk }
        } else {
            TimeOfDay::Night
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            TimeOfDay::Day => "day",
            TimeOfDay::Dawn => "dawn",
            TimeOfDay::Dusk => "dusk",
            TimeOfDay::Night => "night",
        }
    }
}

/// The phase of twilight: the sun below the horizon by at most 18 degrees.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Twilight {
    /// From [`HORIZON_DEG`] down to [`CIVIL_DEG`].
    Civil,
    /// Down to [`NAUTICAL_DEG`].
    Nautical,
    /// Down to [`ASTRONOMICAL_DEG`].
    Astronomical,
}

impl Twilight {
    /// `None` by day and in full night (below -18 degrees).
    pub fn of(altitude_deg: f64) -> Option<Twilight> {
        if sun_is_up(altitude_deg) || altitude_deg < ASTRONOMICAL_DEG {
            None
        } else if altitude_deg >= CIVIL_DEG {
            Some(Twilight::Civil)
        } else if altitude_deg >= NAUTICAL_DEG {
            Some(Twilight::Nautical)
        } else {
            Some(Twilight::Astronomical)
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Twilight::Civil => "civil",
            Twilight::Nautical => "nautical",
            Twilight::Astronomical => "astronomical",
        }
    }
}

/// Which way a sensor looks: heading clockwise from north, pitch up from the horizon.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Orientation {
    pub heading_deg: f64,
    pub pitch_deg: f64,
}

/// A rectilinear (pinhole) camera's full field of view, each below 180 degrees.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FieldOfView {
    pub horizontal_deg: f64,
    pub vertical_deg: f64,
}

impl FieldOfView {
    /// Pit30M's front camera (`hdcam_12_middle_front_roof_wide`): 78.6 x 52.5 degrees.
    pub const PIT30M_FRONT: FieldOfView = FieldOfView { horizontal_deg: 78.6, vertical_deg: 52.5 };

    pub fn is_valid(&self) -> bool {
        let valid = |angle: f64| angle.is_finite() && angle > 0.0 && angle < 180.0;
        valid(self.horizontal_deg) && valid(self.vertical_deg)
    }
}

/// Unit vector in east-north-up coordinates for an altitude and azimuth.
fn enu_direction(altitude_deg: f64, azimuth_deg: f64) -> [f64; 3] {
    let (sin_alt, cos_alt) = altitude_deg.to_radians().sin_cos();
    let (sin_az, cos_az) = azimuth_deg.to_radians().sin_cos();
    [cos_alt * sin_az, cos_alt * cos_az, sin_alt]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The camera's forward, right and up axes in east-north-up coordinates (no roll).
fn camera_axes(orientation: Orientation) -> ([f64; 3], [f64; 3], [f64; 3]) {
    let (sin_h, cos_h) = orientation.heading_deg.to_radians().sin_cos();
    let (sin_p, cos_p) = orientation.pitch_deg.to_radians().sin_cos();
    let forward = [cos_p * sin_h, cos_p * cos_h, sin_p];
    let right = [cos_h, -sin_h, 0.0];
    let up = [-sin_p * sin_h, -sin_p * cos_h, cos_p];
    (forward, right, up)
}

/// Angle in degrees (0..180) between the sun's direction and the sensor's optical axis.
pub fn angle_from_axis_deg(altitude_deg: f64, azimuth_deg: f64, orientation: Orientation) -> f64 {
    let (forward, _, _) = camera_axes(orientation);
    dot(enu_direction(altitude_deg, azimuth_deg), forward).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Whether the sun's centre projects inside the image of a rectilinear camera.
pub fn in_field_of_view(altitude_deg: f64, azimuth_deg: f64, orientation: Orientation, fov: FieldOfView) -> bool {
    let (forward, right, up) = camera_axes(orientation);
    let sun = enu_direction(altitude_deg, azimuth_deg);
    let depth = dot(sun, forward);
    if depth <= 0.0 {
        return false;
    }
    let x = dot(sun, right) / depth;
    let y = dot(sun, up) / depth;
    x.abs() <= (fov.horizontal_deg / 2.0).to_radians().tan() && y.abs() <= (fov.vertical_deg / 2.0).to_radians().tan()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic stream of numbers in [0, 1).
    fn uniform(state: &mut u64) -> f64 {
        *state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (*state >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn the_ephemeris_gives_spas_position_everywhere_to_1e_6_degrees() {
        let mut state = 7;
        let mut ephemeris = Ephemeris::new();
        let mut worst = [0.0f64; 3];
        let mut last = 0;
        for i in 0..20_000 {
            // 1990-2035 UTC; seven in eight samples up to three minutes after the one before
            // (reusing its minutes, crossing their edges), the others anywhere.
            let utc_ns = if i % 8 == 0 {
                631_152_000_000_000_000 + (uniform(&mut state) * 1.42e18) as i64
            } else {
                last + (uniform(&mut state) * 180e9) as i64
            };
            last = utc_ns;
            let time = Ut1JulianDate::from_utc(UtcNanos(utc_ns));
            let latitude = -89.9 + uniform(&mut state) * 179.8;
            let longitude = -180.0 + uniform(&mut state) * 360.0;
            let height = -100.0 + uniform(&mut state) * 5100.0;
            let atmosphere = if i % 3 == 0 {
                Atmosphere {
                    pressure_hpa: 600.0 + uniform(&mut state) * 450.0,
                    temperature_c: -40.0 + uniform(&mut state) * 80.0,
                }
            } else {
                Atmosphere::default()
            };
            let exact = sun_position(time, latitude, longitude, height, atmosphere).unwrap();
            let fast = ephemeris.sun_position(time, latitude, longitude, height, atmosphere).unwrap();
            let azimuth = (fast.azimuth_deg - exact.azimuth_deg + 180.0).rem_euclid(360.0) - 180.0;
            // As an arc on the sky: near the zenith a tiny step is a large change of azimuth.
            let azimuth = azimuth.abs() * exact.altitude_deg.to_radians().cos();
            for (slot, error) in worst.iter_mut().zip([
                (fast.altitude_deg - exact.altitude_deg).abs(),
                azimuth,
                (fast.altitude_refracted_deg - exact.altitude_refracted_deg).abs(),
            ]) {
                *slot = slot.max(error);
            }
        }
        // A Julian Date in a double is good to 47 us (2e-7 deg of hour angle): SPA's own input
        // is no finer than this.
        assert!(worst.iter().all(|w| *w < 1e-6), "worst altitude, azimuth (arc), refracted altitude: {worst:?}");
    }

    #[test]
    fn a_frames_position_is_the_same_whatever_frames_came_before_it() {
        // Frames 50 ms apart over four minutes, through one ephemeris and each through its own:
        // the same bits (a fleet's workers split batches as they like).
        let mut shared = Ephemeris::new();
        for k in 0..4_800i64 {
            let time = Ut1JulianDate::from_utc(UtcNanos(1_498_039_200_000_000_000 + k * 50_000_000));
            let (lat, lon) = (40.44 + k as f64 * 1e-6, -79.99);
            let together = shared.sun_position(time, lat, lon, 260.0, Atmosphere::default()).unwrap();
            let alone = Ephemeris::new().sun_position(time, lat, lon, 260.0, Atmosphere::default()).unwrap();
            assert_eq!(together, alone, "frame {k}");
        }
    }

    #[test]
    fn the_ephemeris_refuses_what_spa_refuses_in_its_words() {
        let time = Ut1JulianDate { jd_ut1: 2_458_000.5, delta_t: 69.0 };
        let mut ephemeris = Ephemeris::new();
        for (lat, lon, height) in [(91.0, 0.0, 0.0), (0.0, 181.0, 0.0), (0.0, 0.0, f64::NAN)] {
            let spa = sun_position(time, lat, lon, height, Atmosphere::default()).unwrap_err();
            assert_eq!(ephemeris.sun_position(time, lat, lon, height, Atmosphere::default()).unwrap_err(), spa);
        }
        let thin = Atmosphere { pressure_hpa: -1.0, temperature_c: 10.0 };
        let spa = sun_position(time, 10.0, 10.0, 0.0, thin).unwrap_err();
        assert_eq!(ephemeris.sun_position(time, 10.0, 10.0, 0.0, thin).unwrap_err(), spa);
    }

    /// NREL/TP-560-34302's published example: 2003-10-17 12:30:30 at UTC-7 (19:30:30 UT),
    /// delta T 67 s, delta UT1 0, 39.742476 N 105.1786 W, 1830.14 m, 820 mbar, 11 C.
    #[test]
    fn nrel_spa_test_case_to_a_millionth_of_a_degree() {
        let jd_ut = 2_452_929.5 + (19.0 * 3600.0 + 30.0 * 60.0 + 30.0) / 86_400.0; // 2003-10-17T19:30:30 UT
        let time = Ut1JulianDate { jd_ut1: jd_ut, delta_t: 67.0 };
        let atmosphere = Atmosphere { pressure_hpa: 820.0, temperature_c: 11.0 };
        let sun = sun_position(time, 39.742476, -105.1786, 1830.14, atmosphere).unwrap();
        assert!((90.0 - sun.altitude_refracted_deg - 50.111622).abs() < 1e-6, "{sun:?}");
        assert!((sun.azimuth_deg - 194.340241).abs() < 1e-6, "{sun:?}");
        assert!((sun.altitude_deg - 39.872046).abs() < 1e-6, "{sun:?}");
    }

    #[test]
    fn refraction_lifts_the_sun_and_vanishes_overhead() {
        let time = Ut1JulianDate { jd_ut1: 2_457_754.5, delta_t: 69.0 };
        let sun = sun_position(time, 40.44, -79.99, 300.0, Atmosphere::default()).unwrap();
        // Night in Pittsburgh at 00:00 UTC in January: below the refraction cut-off.
        assert!(sun.altitude_deg < -0.9);
        assert_eq!(sun.altitude_deg, sun.altitude_refracted_deg);
        // Noon-ish: refraction is positive and small.
        let noon = Ut1JulianDate { jd_ut1: 2_457_755.2, ..time };
        let sun = sun_position(noon, 40.44, -79.99, 300.0, Atmosphere::default()).unwrap();
        let lift = sun.altitude_refracted_deg - sun.altitude_deg;
        assert!(sun.altitude_deg > 20.0 && (0.01..0.05).contains(&lift), "{sun:?}");
    }

    #[test]
    fn rejects_bad_coordinates() {
        let time = Ut1JulianDate { jd_ut1: 2_457_754.5, delta_t: 69.0 };
        assert!(sun_position(time, 91.0, 0.0, 0.0, Atmosphere::default()).is_err());
        assert!(sun_position(time, f64::NAN, 0.0, 0.0, Atmosphere::default()).is_err());
    }

    #[test]
    fn angle_from_axis_simple_cases() {
        let level_north = Orientation { heading_deg: 0.0, pitch_deg: 0.0 };
        assert!((angle_from_axis_deg(0.0, 0.0, level_north)).abs() < 1e-9);
        assert!((angle_from_axis_deg(0.0, 90.0, level_north) - 90.0).abs() < 1e-9);
        assert!((angle_from_axis_deg(0.0, 180.0, level_north) - 180.0).abs() < 1e-9);
        assert!((angle_from_axis_deg(90.0, 123.0, level_north) - 90.0).abs() < 1e-9);
        assert!((angle_from_axis_deg(30.0, 0.0, level_north) - 30.0).abs() < 1e-9);
        // Heading wraps: 350 deg looking, sun at 10 deg azimuth is 20 deg off.
        let nw = Orientation { heading_deg: 350.0, pitch_deg: 0.0 };
        assert!((angle_from_axis_deg(0.0, 10.0, nw) - 20.0).abs() < 1e-9);
        // Pitched up 30 deg: the sun at 30 deg altitude straight ahead is on the axis.
        let up = Orientation { heading_deg: 90.0, pitch_deg: 30.0 };
        assert!(angle_from_axis_deg(30.0, 90.0, up).abs() < 1e-6);
    }

    #[test]
    fn field_of_view_edges() {
        let fov = FieldOfView::PIT30M_FRONT;
        let east = Orientation { heading_deg: 90.0, pitch_deg: 0.0 };
        assert!(in_field_of_view(10.0, 90.0, east, fov));
        assert!(in_field_of_view(0.0, 90.0 + 39.2, east, fov));
        assert!(!in_field_of_view(0.0, 90.0 + 39.4, east, fov));
        assert!(in_field_of_view(26.1, 90.0, east, fov));
        assert!(!in_field_of_view(26.4, 90.0, east, fov));
        // Behind the camera never counts, even if the projection would fall inside.
        assert!(!in_field_of_view(0.0, 270.0, east, fov));
        // A corner: 30 deg off horizontally at 20 deg altitude. On a rectilinear image the
        // vertical coordinate is tan(20)/cos(30)-ish, so check against the exact projection.
        let (alt, az) = (20.0_f64, 120.0_f64);
        let d = enu_direction(alt, az);
        let y = d[2] / d[0];
        let expected = y.abs() <= (52.5_f64 / 2.0).to_radians().tan();
        assert_eq!(in_field_of_view(alt, az, east, fov), expected);
    }

    #[test]
    fn the_horizon_and_twilight_edges() {
        assert!(sun_is_up(HORIZON_DEG) && !sun_is_up(HORIZON_DEG - 1e-9));
        assert_eq!(TimeOfDay::of(HORIZON_DEG, 100.0), TimeOfDay::Day);
        assert_eq!(TimeOfDay::of(HORIZON_DEG - 1e-9, 100.0), TimeOfDay::Dawn);
        assert_eq!(TimeOfDay::of(HORIZON_DEG - 1e-9, 260.0), TimeOfDay::Dusk);
        assert_eq!(TimeOfDay::of(CIVIL_DEG, 260.0), TimeOfDay::Dusk);
        assert_eq!(TimeOfDay::of(CIVIL_DEG - 1e-9, 260.0), TimeOfDay::Night);
        assert_eq!(TimeOfDay::of(-50.0, 100.0), TimeOfDay::Night);
        assert_eq!(Twilight::of(HORIZON_DEG), None);
        assert_eq!(Twilight::of(-3.0), Some(Twilight::Civil));
        assert_eq!(Twilight::of(CIVIL_DEG), Some(Twilight::Civil));
        assert_eq!(Twilight::of(CIVIL_DEG - 1e-9), Some(Twilight::Nautical));
        assert_eq!(Twilight::of(NAUTICAL_DEG), Some(Twilight::Nautical));
        assert_eq!(Twilight::of(NAUTICAL_DEG - 1e-9), Some(Twilight::Astronomical));
        assert_eq!(Twilight::of(ASTRONOMICAL_DEG), Some(Twilight::Astronomical));
        assert_eq!(Twilight::of(ASTRONOMICAL_DEG - 1e-9), None);
    }

    #[test]
    fn rising_means_east_of_the_meridian() {
        // Altitude from hour angle at 40 N, declination 10 N: east (rising) while H < 0.
        let (lat, dec) = (40f64.to_radians(), 10f64.to_radians());
        let altitude = |h: f64| (lat.sin() * dec.sin() + lat.cos() * dec.cos() * h.to_radians().cos()).asin();
        let azimuth = |h: f64| {
            let h = h.to_radians();
            let az = (-h.sin()).atan2(lat.cos() * dec.tan() - lat.sin() * h.cos()).to_degrees();
            az.rem_euclid(360.0)
        };
        for h in [-170.0, -120.0, -60.0, -5.0, 5.0, 60.0, 120.0, 170.0] {
            let growing = altitude(h + 0.01) > altitude(h);
            assert_eq!(sun_is_rising(azimuth(h)), growing, "H = {h}");
        }
        assert!(sun_is_rising(0.0) && sun_is_rising(179.9) && !sun_is_rising(180.0) && !sun_is_rising(359.9));
    }

    #[test]
    fn field_of_view_validation() {
        assert!(FieldOfView::PIT30M_FRONT.is_valid());
        assert!(!FieldOfView { horizontal_deg: 180.0, vertical_deg: 40.0 }.is_valid());
        assert!(!FieldOfView { horizontal_deg: 0.0, vertical_deg: 40.0 }.is_valid());
    }
}
