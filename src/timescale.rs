//! Instants and time scales: UTC nanoseconds, RFC 3339 text, GPS time, and the TT and UT1
//! offsets that solar geometry needs.
//!
//! Everything in the catalogue is a [`UtcNanos`]: nanoseconds since 1970-01-01T00:00:00Z
//! that, like POSIX time, do not count leap seconds. GPS time (Pit30M's clock) counts them, so
//! converting needs the leap-second table below. Solar geometry needs two more scales:
//! TT (uniform, for the ephemeris) and UT1 (the Earth's rotation angle); `TT - UT1` comes from
//! the IERS EOP C04 series in `delta_t_table`.

mod delta_t_table;

use std::fmt;

const NANOS_PER_SECOND: i64 = 1_000_000_000;
/// Unix time of the GPS epoch, 1980-01-06T00:00:00Z.
const GPS_EPOCH_UNIX: i64 = 315_964_800;
/// Julian Date of the Unix epoch.
const UNIX_EPOCH_JD: f64 = 2_440_587.5;
/// Modified Julian Date of the Unix epoch.
const UNIX_EPOCH_MJD: f64 = 40_587.0;
/// TT - TAI, exact by definition.
const TT_MINUS_TAI: f64 = 32.184;

/// TAI - UTC from each leap second on, as (Unix time it takes effect, seconds). From IERS
/// `Leap_Second.dat`; no leap second has been announced after 2017-01-01.
const LEAP_SECONDS: [(i64, i32); 28] = [
    (63_072_000, 10),    // 1972-01-01
    (78_796_800, 11),    // 1972-07-01
    (94_694_400, 12),    // 1973-01-01
    (126_230_400, 13),   // 1974-01-01
    (157_766_400, 14),   // 1975-01-01
    (189_302_400, 15),   // 1976-01-01
    (220_924_800, 16),   // 1977-01-01
    (252_460_800, 17),   // 1978-01-01
    (283_996_800, 18),   // 1979-01-01
    (315_532_800, 19),   // 1980-01-01
    (362_793_600, 20),   // 1981-07-01
    (394_329_600, 21),   // 1982-07-01
    (425_865_600, 22),   // 1983-07-01
    (489_024_000, 23),   // 1985-07-01
    (567_993_600, 24),   // 1988-01-01
    (631_152_000, 25),   // 1990-01-01
    (662_688_000, 26),   // 1991-01-01
    (709_948_800, 27),   // 1992-07-01
    (741_484_800, 28),   // 1993-07-01
    (773_020_800, 29),   // 1994-07-01
    (820_454_400, 30),   // 1996-01-01
    (867_715_200, 31),   // 1997-07-01
    (915_148_800, 32),   // 1999-01-01
    (1_136_073_600, 33), // 2006-01-01
    (1_230_768_000, 34), // 2009-01-01
    (1_341_100_800, 35), // 2012-07-01
    (1_435_708_800, 36), // 2015-07-01
    (1_483_228_800, 37), // 2017-01-01
];
/// TAI - GPS, constant since the GPS epoch.
const TAI_MINUS_GPS: i32 = 19;

/// Why a time could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TimeError {
    #[error(
        "unparsable time '{0}': expected RFC 3339 with an offset or Z (2017-03-04T12:00:00Z) or a number of seconds"
    )]
    Unparsable(String),
    #[error("time '{0}' has no UTC offset: add Z or +hh:mm (local times are ambiguous)")]
    NoOffset(String),
    #[error("time '{0}' is a leap second (23:59:60), which UTC nanoseconds cannot represent")]
    LeapSecond(String),
    #[error("time '{0}' is out of range (years 1678 to 2261 are representable)")]
    OutOfRange(String),
}

/// How a bare number of seconds in a manifest is to be read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum TimeBase {
    /// Seconds since 1970-01-01T00:00:00Z, leap seconds not counted.
    #[default]
    Unix,
    /// Seconds since 1980-01-06T00:00:00 GPS, leap seconds counted (Pit30M's clock).
    Gps,
}

/// A UTC instant: nanoseconds since the Unix epoch, leap seconds not counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct UtcNanos(pub i64);

impl UtcNanos {
    /// Parses a manifest time: RFC 3339 text with an offset, or a decimal number of seconds
    /// in `base`.
    pub fn parse(text: &str, base: TimeBase) -> Result<Self, TimeError> {
        let text = text.trim();
        let looks_numeric = text.bytes().all(|b| b.is_ascii_digit() || matches!(b, b'.' | b'-' | b'+' | b'e' | b'E'));
        if looks_numeric && !text.is_empty() {
            let nanos = parse_decimal_seconds(text)?;
            match base {
                TimeBase::Unix => Ok(UtcNanos(nanos)),
                TimeBase::Gps => gps_to_utc(nanos).ok_or_else(|| TimeError::OutOfRange(text.into())),
            }
        } else {
            Self::parse_rfc3339(text)
        }
    }

    /// Parses RFC 3339 text (`2017-03-04T12:00:00.25Z`, `...+01:00`; a space may replace `T`).
    pub fn parse_rfc3339(text: &str) -> Result<Self, TimeError> {
        match chrono::DateTime::parse_from_rfc3339(text) {
            Ok(time) => {
                if time.timestamp_subsec_nanos() >= 1_000_000_000 {
                    return Err(TimeError::LeapSecond(text.into()));
                }
                time.timestamp_nanos_opt().map(UtcNanos).ok_or_else(|| TimeError::OutOfRange(text.into()))
            }
            Err(_)
                if chrono::NaiveDateTime::parse_from_str(text, "%Y-%m-%dT%H:%M:%S%.f").is_ok()
                    || chrono::NaiveDateTime::parse_from_str(text, "%Y-%m-%d %H:%M:%S%.f").is_ok() =>
            {
                Err(TimeError::NoOffset(text.into()))
            }
            Err(_) => Err(TimeError::Unparsable(text.into())),
        }
    }

    /// Seconds since the Unix epoch as a float (sub-microsecond precision is lost).
    pub fn unix_seconds(self) -> f64 {
        let seconds = self.0.div_euclid(NANOS_PER_SECOND);
        let nanos = self.0.rem_euclid(NANOS_PER_SECOND);
        seconds as f64 + nanos as f64 * 1e-9
    }

    /// Whole seconds since the Unix epoch, rounded down.
    pub fn unix_floor_seconds(self) -> i64 {
        self.0.div_euclid(NANOS_PER_SECOND)
    }

    /// Modified Julian Date in UTC (days; leap seconds are not days' worth of anything).
    pub fn mjd_utc(self) -> f64 {
        UNIX_EPOCH_MJD + self.unix_seconds() / 86_400.0
    }
}

impl fmt::Display for UtcNanos {
    /// RFC 3339 with nanoseconds and `Z`, the same text the `labels` view produces.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let seconds = self.0.div_euclid(NANOS_PER_SECOND);
        let nanos = self.0.rem_euclid(NANOS_PER_SECOND) as u32;
        match chrono::DateTime::from_timestamp(seconds, nanos) {
            Some(time) => write!(f, "{}", time.format("%Y-%m-%dT%H:%M:%S%.9fZ")),
            None => write!(f, "{}ns", self.0),
        }
    }
}

/// Parses `[-+]digits[.digits][e[-+]digits]` seconds into nanoseconds, exactly for plain
/// decimals (no float rounding: `1487000000.123456789` stays exact).
fn parse_decimal_seconds(text: &str) -> Result<i64, TimeError> {
    let unparsable = || TimeError::Unparsable(text.into());
    let out_of_range = || TimeError::OutOfRange(text.into());
    if text.contains(['e', 'E']) {
        let value: f64 = text.parse().map_err(|_| unparsable())?;
        if !value.is_finite() {
            return Err(unparsable());
        }
        let nanos = (value * 1e9).round();
        if nanos.abs() >= i64::MAX as f64 {
            return Err(out_of_range());
        }
        return Ok(nanos as i64);
    }
    let (negative, unsigned) = match text.as_bytes().first() {
        Some(b'-') => (true, &text[1..]),
        Some(b'+') => (false, &text[1..]),
        _ => (false, text),
    };
    let (whole, fraction) = unsigned.split_once('.').unwrap_or((unsigned, ""));
    if whole.is_empty() && fraction.is_empty()
        || !whole.bytes().all(|b| b.is_ascii_digit())
        || !fraction.bytes().all(|b| b.is_ascii_digit())
    {
        return Err(unparsable());
    }
    let whole: i64 = if whole.is_empty() { 0 } else { whole.parse().map_err(|_| out_of_range())? };
    let mut fraction_nanos: i64 = 0;
    for (i, digit) in fraction.bytes().enumerate() {
        let digit = i64::from(digit - b'0');
        if i < 9 {
            fraction_nanos = fraction_nanos * 10 + digit;
        } else if i == 9 {
            // Round half up on the tenth digit; later digits cannot change a tie's side enough
            // to matter at one nanosecond.
            if digit >= 5 {
                fraction_nanos += 1;
            }
            break;
        }
    }
    for _ in fraction.len()..9 {
        fraction_nanos *= 10;
    }
    let magnitude =
        whole.checked_mul(NANOS_PER_SECOND).and_then(|n| n.checked_add(fraction_nanos)).ok_or_else(out_of_range)?;
    Ok(if negative { -magnitude } else { magnitude })
}

/// TAI - UTC in seconds at a UTC instant (10 s before 1972, where UTC was not leap-second based).
pub fn tai_minus_utc(time: UtcNanos) -> i32 {
    let seconds = time.unix_floor_seconds();
    LEAP_SECONDS.iter().rev().find(|(start, _)| seconds >= *start).map_or(LEAP_SECONDS[0].1, |&(_, offset)| offset)
}

/// Converts GPS nanoseconds (since 1980-01-06, leap seconds counted) to UTC.
///
/// The inserted leap second itself (23:59:60) has no POSIX representation and lands on the
/// following 00:00:00, as it does for every POSIX clock. `None` if out of range.
pub fn gps_to_utc(gps_nanos: i64) -> Option<UtcNanos> {
    let gps_seconds = gps_nanos.div_euclid(NANOS_PER_SECOND);
    // GPS second at which each leap second's new offset takes effect.
    let offset = LEAP_SECONDS
        .iter()
        .rev()
        .find(|&&(start, tai_utc)| gps_seconds >= start - GPS_EPOCH_UNIX + i64::from(tai_utc - TAI_MINUS_GPS))
        .map_or(0, |&(_, tai_utc)| i64::from(tai_utc - TAI_MINUS_GPS));
    gps_nanos.checked_add((GPS_EPOCH_UNIX - offset).checked_mul(NANOS_PER_SECOND)?).map(UtcNanos)
}

/// Converts UTC to GPS nanoseconds (the inverse of [`gps_to_utc`]).
pub fn utc_to_gps(time: UtcNanos) -> Option<i64> {
    let gps_minus_utc = i64::from(tai_minus_utc(time) - TAI_MINUS_GPS).max(0);
    time.0.checked_sub(GPS_EPOCH_UNIX * NANOS_PER_SECOND)?.checked_add(gps_minus_utc * NANOS_PER_SECOND)
}

/// TT - UT1 (delta T, seconds): interpolated from IERS EOP C04 between 1972 and the table's
/// end, held at the last value after it, and from the Espenak-Meeus fit before 1972.
pub fn tt_minus_ut1(time: UtcNanos) -> f64 {
    use delta_t_table::{FIRST_MJD, STEP_DAYS, TT_MINUS_UT1};
    let position = (time.mjd_utc() - FIRST_MJD) / STEP_DAYS;
    if position < 0.0 {
        let decimal_year = 1970.0 + time.unix_seconds() / (365.2425 * 86_400.0);
        return solar_positioning::delta_t::estimate(decimal_year).unwrap_or(TT_MINUS_UT1[0]);
    }
    let index = position.floor() as usize;
    if index + 1 >= TT_MINUS_UT1.len() {
        return TT_MINUS_UT1[TT_MINUS_UT1.len() - 1];
    }
    let weight = position - index as f64;
    TT_MINUS_UT1[index] + weight * (TT_MINUS_UT1[index + 1] - TT_MINUS_UT1[index])
}

/// The pair solar geometry is given: the UT1 Julian Date and delta T = TT - UT1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ut1JulianDate {
    pub jd_ut1: f64,
    pub delta_t: f64,
}

impl Ut1JulianDate {
    pub fn from_utc(time: UtcNanos) -> Self {
        let delta_t = tt_minus_ut1(time);
        let tt_minus_utc = TT_MINUS_TAI + f64::from(tai_minus_utc(time));
        // UT1 = UTC + (TT - UTC) - (TT - UT1).
        let ut1_minus_utc = tt_minus_utc - delta_t;
        let seconds = time.0.div_euclid(NANOS_PER_SECOND);
        let nanos = time.0.rem_euclid(NANOS_PER_SECOND);
        // Split the day count so that the fraction keeps its precision.
        let days = seconds.div_euclid(86_400);
        let second_of_day = seconds.rem_euclid(86_400) as f64 + nanos as f64 * 1e-9 + ut1_minus_utc;
        Ut1JulianDate { jd_ut1: UNIX_EPOCH_JD + days as f64 + second_of_day / 86_400.0, delta_t }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn utc(text: &str) -> UtcNanos {
        UtcNanos::parse_rfc3339(text).unwrap()
    }

    #[test]
    fn rfc3339_with_offsets_and_fractions() {
        assert_eq!(utc("1970-01-01T00:00:00Z"), UtcNanos(0));
        assert_eq!(utc("2017-01-01T00:00:00.123456789Z"), UtcNanos(1_483_228_800_123_456_789));
        assert_eq!(utc("2017-01-01T01:00:00+01:00"), UtcNanos(1_483_228_800_000_000_000));
        assert_eq!(utc("2016-12-31T19:00:00-05:00"), UtcNanos(1_483_228_800_000_000_000));
        assert_eq!(utc("1969-12-31T23:59:59.5Z"), UtcNanos(-500_000_000));
    }

    #[test]
    fn rfc3339_errors_say_what_is_wrong() {
        assert!(matches!(UtcNanos::parse_rfc3339("2017-01-01T00:00:00"), Err(TimeError::NoOffset(_))));
        assert!(matches!(UtcNanos::parse_rfc3339("yesterday"), Err(TimeError::Unparsable(_))));
        assert!(matches!(UtcNanos::parse_rfc3339("2016-12-31T23:59:60Z"), Err(TimeError::LeapSecond(_))));
        assert!(matches!(UtcNanos::parse_rfc3339("2017-02-30T00:00:00Z"), Err(TimeError::Unparsable(_))));
        assert!(matches!(UtcNanos::parse_rfc3339("2300-01-01T00:00:00Z"), Err(TimeError::OutOfRange(_))));
    }

    #[test]
    fn decimal_seconds_are_exact() {
        let parse = |s| UtcNanos::parse(s, TimeBase::Unix);
        assert_eq!(parse("1487000000.123456789"), Ok(UtcNanos(1_487_000_000_123_456_789)));
        assert_eq!(parse("1487000000"), Ok(UtcNanos(1_487_000_000_000_000_000)));
        assert_eq!(parse("1487000000.5"), Ok(UtcNanos(1_487_000_000_500_000_000)));
        assert_eq!(parse("-1.25"), Ok(UtcNanos(-1_250_000_000)));
        assert_eq!(parse(".5"), Ok(UtcNanos(500_000_000)));
        assert_eq!(parse("1.0000000004"), Ok(UtcNanos(1_000_000_000)));
        assert_eq!(parse("1.0000000005"), Ok(UtcNanos(1_000_000_001)));
        assert_eq!(parse("1.487e9"), Ok(UtcNanos(1_487_000_000_000_000_000)));
        assert!(parse("12.3.4").is_err());
        assert!(parse("-").is_err());
        assert!(parse(".").is_err());
        assert!(parse("nan").is_err());
        assert!(parse("1e300").is_err());
        assert!(parse("99999999999999999999").is_err());
    }

    #[test]
    fn display_matches_labels_view_format() {
        assert_eq!(UtcNanos(1_483_228_800_123_456_789).to_string(), "2017-01-01T00:00:00.123456789Z");
        assert_eq!(UtcNanos(-500_000_000).to_string(), "1969-12-31T23:59:59.500000000Z");
    }

    #[test]
    fn gps_to_utc_across_the_2017_leap_second() {
        // 2017-01-01T00:00:00Z is GPS 1167264018 (GPS - UTC = 18 s from then on).
        let second = 1_000_000_000;
        assert_eq!(gps_to_utc(1_167_264_018 * second), Some(utc("2017-01-01T00:00:00Z")));
        assert_eq!(gps_to_utc(1_167_264_016 * second), Some(utc("2016-12-31T23:59:59Z")));
        // The inserted second 23:59:60 (GPS ...017) folds onto the next POSIX second.
        assert_eq!(gps_to_utc(1_167_264_017 * second), Some(utc("2017-01-01T00:00:00Z")));
        assert_eq!(gps_to_utc(1_167_264_016 * second + second / 2), Some(utc("2016-12-31T23:59:59.5Z")));
        // The GPS epoch and the first leap second after it (1981-07-01, GPS - UTC = 1 s).
        assert_eq!(gps_to_utc(0), Some(utc("1980-01-06T00:00:00Z")));
        assert_eq!(gps_to_utc(46_828_799 * second), Some(utc("1981-06-30T23:59:59Z")));
        assert_eq!(gps_to_utc(46_828_800 * second), Some(utc("1981-07-01T00:00:00Z")));
        assert_eq!(gps_to_utc(46_828_801 * second), Some(utc("1981-07-01T00:00:00Z")));
        // 2015-07-01: GPS - UTC goes from 16 to 17 s.
        let july_2015 = utc("2015-07-01T00:00:00Z");
        assert_eq!(utc_to_gps(july_2015), Some((1_435_708_800 - 315_964_800 + 17) * second));
    }

    #[test]
    fn gps_round_trips_away_from_leap_seconds() {
        for unix in [315_964_800_i64, 1_000_000_000, 1_483_228_799, 1_483_228_800, 1_500_000_000] {
            let time = UtcNanos(unix * 1_000_000_000 + 123);
            assert_eq!(gps_to_utc(utc_to_gps(time).unwrap()), Some(time));
        }
        let gps = UtcNanos::parse("1167264018", TimeBase::Gps).unwrap();
        assert_eq!(gps, utc("2017-01-01T00:00:00Z"));
    }

    #[test]
    fn tai_minus_utc_steps_at_leap_seconds() {
        assert_eq!(tai_minus_utc(utc("2016-12-31T23:59:59.999Z")), 36);
        assert_eq!(tai_minus_utc(utc("2017-01-01T00:00:00Z")), 37);
        assert_eq!(tai_minus_utc(utc("1960-01-01T00:00:00Z")), 10);
    }

    #[test]
    fn delta_t_matches_iers_values() {
        // IERS Bulletin values: UT1-UTC = 0.5926 s on 2017-01-01, TAI-UTC = 37 s,
        // so TT - UT1 = 32.184 + 37 - 0.5926 = 68.5914 s.
        assert!((tt_minus_ut1(utc("2017-01-01T00:00:00Z")) - 68.5914).abs() < 0.005);
        // Continuous across the leap second even though UT1 - UTC jumps by 1 s.
        let before = tt_minus_ut1(utc("2016-12-31T23:59:59Z"));
        let after = tt_minus_ut1(utc("2017-01-01T00:00:01Z"));
        assert!((before - after).abs() < 0.001);
        // Before the table: Espenak-Meeus (about 40 s in 1970).
        let early = tt_minus_ut1(utc("1965-01-01T00:00:00Z"));
        assert!((30.0..40.0).contains(&early), "{early}");
    }

    #[test]
    fn ut1_julian_date_applies_ut1_minus_utc() {
        let jd = Ut1JulianDate::from_utc(utc("2017-01-01T00:00:00Z"));
        // UT1 was 0.5926 s ahead of UTC.
        let expected = 2_457_754.5 + 0.5926 / 86_400.0;
        assert!((jd.jd_ut1 - expected).abs() * 86_400.0 < 0.005, "{}", (jd.jd_ut1 - expected) * 86_400.0);
    }
}
