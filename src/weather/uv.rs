//! UV index where no source has one: the clear-sky estimate of Madronich (2007),
//! UVI = 12.5 mu0^2.42 (ozone / 300 DU)^-1.23 with mu0 the cosine of the solar zenith angle,
//! times a cloud modification factor; zero with the sun at or below the horizon.
//!
//! The cloud factor is Kasten & Czeplak's (1980) for global irradiance,
//! CMF = 1 - 0.75 (cloud fraction)^3.4, a standard and conservative choice (clouds attenuate UV
//! somewhat less than visible light, so overcast UV is, if anything, underestimated).

/// Total ozone column assumed when none is known (Dobson units).
pub const DEFAULT_OZONE_DU: f64 = 300.0;

/// Clear-sky UV index for a sun altitude (degrees) and ozone column.
pub fn clear_sky_uv_index(sun_altitude_deg: f64, ozone_du: f64) -> f64 {
    // NaN compares false, so it lands here too.
    if sun_altitude_deg.is_nan() || ozone_du.is_nan() || sun_altitude_deg <= 0.0 || ozone_du <= 0.0 {
        return 0.0;
    }
    let mu0 = sun_altitude_deg.to_radians().sin();
    12.5 * mu0.powf(2.42) * (ozone_du / 300.0).powf(-1.23)
}

/// Kasten-Czeplak cloud modification factor for cloud cover in percent.
pub fn cloud_modification_factor(cloud_cover_pct: f64) -> f64 {
    let fraction = (cloud_cover_pct / 100.0).clamp(0.0, 1.0);
    1.0 - 0.75 * fraction.powf(3.4)
}

/// The computed UV index: clear sky times the cloud factor (clear sky if cloud cover is unknown).
pub fn uv_index(sun_altitude_deg: f64, cloud_cover_pct: Option<f64>, ozone_du: f64) -> f64 {
    clear_sky_uv_index(sun_altitude_deg, ozone_du) * cloud_cover_pct.map_or(1.0, cloud_modification_factor)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overhead_sun_is_12_5() {
        assert!((clear_sky_uv_index(90.0, 300.0) - 12.5).abs() < 1e-12);
    }

    #[test]
    fn low_and_set_sun() {
        assert_eq!(clear_sky_uv_index(-5.0, 300.0), 0.0);
        assert_eq!(clear_sky_uv_index(0.0, 300.0), 0.0);
        assert_eq!(clear_sky_uv_index(f64::NAN, 300.0), 0.0);
        // Pittsburgh summer noon, ~72 degrees: about 11 (measured summer UVI there: 8-10 with
        // typical ozone and haze; the clear-sky estimate is an upper bound).
        let uvi = clear_sky_uv_index(72.0, 300.0);
        assert!((10.5..11.5).contains(&uvi), "{uvi}");
    }

    #[test]
    fn more_ozone_less_uv_and_clouds_attenuate() {
        assert!(clear_sky_uv_index(60.0, 350.0) < clear_sky_uv_index(60.0, 300.0));
        assert_eq!(cloud_modification_factor(0.0), 1.0);
        assert!((cloud_modification_factor(100.0) - 0.25).abs() < 1e-12);
        assert!(cloud_modification_factor(50.0) > 0.9);
        assert_eq!(uv_index(60.0, None, 300.0), clear_sky_uv_index(60.0, 300.0));
    }
}
