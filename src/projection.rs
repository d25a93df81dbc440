//! UTM on WGS84, pure computation: Krüger's series to sixth order in the third flattening
//! (Karney 2011, "Transverse Mercator with an accuracy of a few nanometers"), accurate to
//! well under a millimetre within a zone. Pit30M stores positions in UTM zone 17N
//! (EPSG:32617); the adapters turn them into latitude and longitude with [`utm_to_wgs84`].

/// WGS84 semi-major axis (m) and flattening.
const A: f64 = 6_378_137.0;
const F: f64 = 1.0 / 298.257_223_563;
/// UTM scale on the central meridian, false easting and (southern) false northing.
const K0: f64 = 0.9996;
const FALSE_EASTING: f64 = 500_000.0;
const FALSE_NORTHING_SOUTH: f64 = 10_000_000.0;

/// A UTM zone: number 1..=60 and hemisphere.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UtmZone {
    pub number: u8,
    pub north: bool,
}

impl UtmZone {
    /// Pit30M's zone, EPSG:32617.
    pub const PIT30M: UtmZone = UtmZone { number: 17, north: true };

    fn central_meridian_deg(self) -> f64 {
        f64::from(self.number) * 6.0 - 183.0
    }
}

struct Series {
    /// Rectifying radius times k0.
    scale: f64,
    eccentricity: f64,
    alpha: [f64; 6],
    beta: [f64; 6],
}

fn series() -> Series {
    let n = F / (2.0 - F);
    let n2 = n * n;
    let n3 = n2 * n;
    let n4 = n3 * n;
    let n5 = n4 * n;
    let n6 = n5 * n;
    let rectifying = A / (1.0 + n) * (1.0 + n2 / 4.0 + n4 / 64.0 + n6 / 256.0);
    Series {
        scale: K0 * rectifying,
        eccentricity: (F * (2.0 - F)).sqrt(),
        alpha: [
            n / 2.0 - 2.0 * n2 / 3.0 + 5.0 * n3 / 16.0 + 41.0 * n4 / 180.0 - 127.0 * n5 / 288.0 + 7891.0 * n6 / 37800.0,
            13.0 * n2 / 48.0 - 3.0 * n3 / 5.0 + 557.0 * n4 / 1440.0 + 281.0 * n5 / 630.0
                - 1_983_433.0 * n6 / 1_935_360.0,
            61.0 * n3 / 240.0 - 103.0 * n4 / 140.0 + 15061.0 * n5 / 26880.0 + 167_603.0 * n6 / 181_440.0,
            49561.0 * n4 / 161_280.0 - 179.0 * n5 / 168.0 + 6_601_661.0 * n6 / 7_257_600.0,
            34729.0 * n5 / 80640.0 - 3_418_889.0 * n6 / 1_995_840.0,
            212_378_941.0 * n6 / 319_334_400.0,
        ],
        beta: [
            n / 2.0 - 2.0 * n2 / 3.0 + 37.0 * n3 / 96.0 - n4 / 360.0 - 81.0 * n5 / 512.0 + 96199.0 * n6 / 604_800.0,
            n2 / 48.0 + n3 / 15.0 - 437.0 * n4 / 1440.0 + 46.0 * n5 / 105.0 - 1_118_711.0 * n6 / 3_870_720.0,
            17.0 * n3 / 480.0 - 37.0 * n4 / 840.0 - 209.0 * n5 / 4480.0 + 5569.0 * n6 / 90720.0,
            4397.0 * n4 / 161_280.0 - 11.0 * n5 / 504.0 - 830_251.0 * n6 / 7_257_600.0,
            4583.0 * n5 / 161_280.0 - 108_847.0 * n6 / 3_991_680.0,
            20_648_693.0 * n6 / 638_668_800.0,
        ],
    }
}

/// tan(conformal latitude) from tan(geodetic latitude).
fn conformal_tan(tau: f64, e: f64) -> f64 {
    let sigma = (e * (e * tau / (1.0 + tau * tau).sqrt()).atanh()).sinh();
    tau * (1.0 + sigma * sigma).sqrt() - sigma * (1.0 + tau * tau).sqrt()
}

/// Easting and northing (m) to latitude and longitude (degrees). `None` if the input is not
/// finite.
pub fn utm_to_wgs84(easting: f64, northing: f64, zone: UtmZone) -> Option<(f64, f64)> {
    if !easting.is_finite() || !northing.is_finite() {
        return None;
    }
    let s = series();
    let y = if zone.north { northing } else { northing - FALSE_NORTHING_SOUTH };
    let xi = y / s.scale;
    let eta = (easting - FALSE_EASTING) / s.scale;
    let (mut xi_p, mut eta_p) = (xi, eta);
    for (j, beta) in s.beta.iter().enumerate() {
        let k = 2.0 * (j + 1) as f64;
        xi_p -= beta * (k * xi).sin() * (k * eta).cosh();
        eta_p -= beta * (k * xi).cos() * (k * eta).sinh();
    }
    let tau_p = xi_p.sin() / (eta_p.sinh().powi(2) + xi_p.cos().powi(2)).sqrt();
    let longitude = zone.central_meridian_deg() + eta_p.sinh().atan2(xi_p.cos()).to_degrees();
    // Newton's method for tan(latitude) from tan(conformal latitude); converges in 2-3 steps.
    let e = s.eccentricity;
    let e2 = e * e;
    let mut tau = tau_p;
    for _ in 0..6 {
        let tau_i = conformal_tan(tau, e);
        let step = (tau_p - tau_i)
            / ((1.0 - e2) * (1.0 + tau_i * tau_i).sqrt() * (1.0 + tau * tau).sqrt() / (1.0 + (1.0 - e2) * tau * tau));
        tau += step;
        if step.abs() < 1e-14 * tau.abs().max(1.0) {
            break;
        }
    }
    Some((tau.atan().to_degrees(), longitude))
}

/// Latitude and longitude (degrees) to easting and northing (m) in `zone`.
pub fn wgs84_to_utm(latitude: f64, longitude: f64, zone: UtmZone) -> (f64, f64) {
    let s = series();
    let tau = latitude.to_radians().tan();
    let lambda = (longitude - zone.central_meridian_deg()).to_radians();
    let tau_p = conformal_tan(tau, s.eccentricity);
    let xi_p = tau_p.atan2(lambda.cos());
    let eta_p = (lambda.sin() / (tau_p * tau_p + lambda.cos().powi(2)).sqrt()).asinh();
    let (mut xi, mut eta) = (xi_p, eta_p);
    for (j, alpha) in s.alpha.iter().enumerate() {
        let k = 2.0 * (j + 1) as f64;
        xi += alpha * (k * xi_p).sin() * (k * eta_p).cosh();
        eta += alpha * (k * xi_p).cos() * (k * eta_p).sinh();
    }
    let northing = s.scale * xi + if zone.north { 0.0 } else { FALSE_NORTHING_SOUTH };
    (FALSE_EASTING + s.scale * eta, northing)
}

/// Metres between two nearby points (equirectangular; for test tolerances).
pub fn approx_distance_m(a: (f64, f64), b: (f64, f64)) -> f64 {
    let mean_lat = ((a.0 + b.0) / 2.0).to_radians();
    let dy = (a.0 - b.0).to_radians() * A;
    let dx = (a.1 - b.1).to_radians() * A * mean_lat.cos();
    (dx * dx + dy * dy).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn central_meridian_on_the_equator() {
        let (lat, lon) = utm_to_wgs84(500_000.0, 0.0, UtmZone::PIT30M).unwrap();
        assert!(lat.abs() < 1e-12 && (lon + 81.0).abs() < 1e-12, "{lat} {lon}");
    }

    #[test]
    fn round_trips_to_a_tenth_of_a_millimetre() {
        for &(lat, lon) in &[(40.4406, -79.9959), (40.3, -80.3), (40.6, -79.7), (0.5, -83.9), (70.0, -78.0)] {
            let (e, n) = wgs84_to_utm(lat, lon, UtmZone::PIT30M);
            let back = utm_to_wgs84(e, n, UtmZone::PIT30M).unwrap();
            assert!(approx_distance_m((lat, lon), back) < 1e-4, "{lat},{lon} -> {e},{n} -> {back:?}");
        }
    }

    #[test]
    fn known_point_downtown_pittsburgh() {
        // Point State Park; PROJ 9 (pyproj): EPSG:4326 (40.4416, -80.0106) -> EPSG:32617.
        let (e, n) = wgs84_to_utm(40.4416, -80.0106, UtmZone::PIT30M);
        assert!((e - 583_909.002_866).abs() < 1e-3 && (n - 4_477_242.351_413).abs() < 1e-3, "{e} {n}");
    }

    #[test]
    fn non_finite_input_is_none() {
        assert_eq!(utm_to_wgs84(f64::NAN, 4.4e6, UtmZone::PIT30M), None);
    }
}
