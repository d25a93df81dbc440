//! Attaching hourly values to a frame's time, in UTC throughout (no time zones, so no DST).
//!
//! - Instantaneous fields (temperature, humidity, cloud cover, wind, visibility from
//!   gridded models) are interpolated linearly between the hours around the reading.
//! - Accumulations over the preceding hour (Open-Meteo's `precipitation` at hour H covers
//!   H-1h..H) come from the first hour stamp at or after the reading, not interpolated.
//! - Step-like observations (an ISD report's visibility) hold from the last report at or
//!   before the reading, up to a maximum age.

/// Values of one field at whole UTC hours (`hours[i]` Unix seconds, ascending).
#[derive(Debug, Clone, Copy)]
pub struct Hourly<'a> {
    pub hours: &'a [i64],
    pub values: &'a [Option<f64>],
}

/// Linear interpolation at `time` (Unix seconds) between the hours around it; `None` when
/// either neighbour is missing or `time` lies outside the series.
pub fn instantaneous(series: Hourly<'_>, time: f64) -> Option<f64> {
    Bracket::find(series.hours, time)?.interpolate(series.values)
}

/// Where `time` falls in an hourly series: its hour, or the two hours around it and how far
/// along it is. Found once, it serves every field that shares the hours.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Bracket {
    At(usize),
    Between { before: usize, weight: f64 },
}

impl Bracket {
    /// `None` outside the series or across a gap of more than an hour (missing hours are
    /// not bridged).
    pub fn find(hours: &[i64], time: f64) -> Option<Bracket> {
        let i = hours.partition_point(|&h| (h as f64) <= time);
        if i == 0 {
            return None;
        }
        let h0 = hours[i - 1] as f64;
        if h0 == time {
            return Some(Bracket::At(i - 1));
        }
        let h1 = *hours.get(i)? as f64;
        if h1 - h0 > 3600.0 {
            return None;
        }
        Some(Bracket::Between { before: i - 1, weight: (time - h0) / (h1 - h0) })
    }

    /// The hour at or before the time.
    pub fn at_or_before(self) -> usize {
        match self {
            Bracket::At(i) | Bracket::Between { before: i, .. } => i,
        }
    }

    /// The nearer of the hours around the time (for a category, which is not interpolated).
    pub fn nearest(self) -> usize {
        match self {
            Bracket::At(i) => i,
            Bracket::Between { before, weight } => before + usize::from(weight >= 0.5),
        }
    }

    pub fn interpolate(self, values: &[Option<f64>]) -> Option<f64> {
        match self {
            Bracket::At(i) => values[i],
            Bracket::Between { before, weight } => {
                let (v0, v1) = (values[before]?, values[before + 1]?);
                Some(v0 + (v1 - v0) * weight)
            }
        }
    }
}

/// The accumulation over the hour that contains `time`: the value stamped at the end of it.
pub fn preceding_hour_accumulation(series: Hourly<'_>, time: f64) -> Option<f64> {
    series.values[covering_hour(series.hours, time)?]
}

/// The index of the hour stamp whose preceding hour contains `time` (its end, at or after
/// `time`), where the series has it.
pub fn covering_hour(hours: &[i64], time: f64) -> Option<usize> {
    let end = (time / 3600.0).ceil() as i64 * 3600;
    hours.binary_search(&end).ok()
}

/// The last observation at or before `time` (observation times need not be on the hour),
/// if it is at most `max_age_s` old.
pub fn last_observation<T: Copy>(times: &[i64], values: &[Option<T>], time: f64, max_age_s: f64) -> Option<T> {
    let i = times.partition_point(|&t| (t as f64) <= time);
    (0..i).rev().find_map(|j| {
        let age = time - times[j] as f64;
        if age > max_age_s {
            return Some(None);
        }
        values[j].map(Some)
    })?
}

/// The value of the last report at or before `time`, if that report is at most `max_age_s`
/// old: unlike [`last_observation`], a newer report without the value does not fall back to
/// an older one (a report's present weather describes that moment only).
pub fn latest_report<T: Copy>(times: &[i64], values: &[Option<T>], time: f64, max_age_s: f64) -> Option<T> {
    let i = times.partition_point(|&t| (t as f64) <= time);
    let last = i.checked_sub(1)?;
    // Reports stamped at the same second (a station's SYNOP and METAR): the first with a value.
    let first_of_instant = times[..=last].partition_point(|&t| t < times[last]);
    if time - times[last] as f64 > max_age_s {
        return None;
    }
    values[first_of_instant..=last].iter().find_map(|v| *v)
}

#[cfg(test)]
mod tests {
    use super::*;

    const MIDNIGHT: i64 = 1_483_228_800; // 2017-01-01T00:00:00Z

    #[test]
    fn interpolates_across_a_day_boundary_in_utc() {
        let hours = [MIDNIGHT - 3600, MIDNIGHT, MIDNIGHT + 3600];
        let values = [Some(-1.0), Some(1.0), Some(3.0)];
        let series = Hourly { hours: &hours, values: &values };
        // 23:30 on 31 December is halfway between 23:00 and 00:00.
        assert_eq!(instantaneous(series, (MIDNIGHT - 1800) as f64), Some(0.0));
        assert_eq!(instantaneous(series, MIDNIGHT as f64), Some(1.0));
        assert_eq!(instantaneous(series, (MIDNIGHT + 900) as f64), Some(1.5));
        assert_eq!(instantaneous(series, (MIDNIGHT + 3600) as f64), Some(3.0));
        assert_eq!(instantaneous(series, (MIDNIGHT + 3601) as f64), None);
        assert_eq!(instantaneous(series, (MIDNIGHT - 7200) as f64), None);
    }

    #[test]
    fn missing_neighbours_and_gaps_give_none() {
        let hours = [MIDNIGHT, MIDNIGHT + 3600, MIDNIGHT + 3 * 3600];
        let values = [Some(1.0), None, Some(5.0)];
        let series = Hourly { hours: &hours, values: &values };
        assert_eq!(instantaneous(series, (MIDNIGHT + 60) as f64), None);
        assert_eq!(instantaneous(series, (MIDNIGHT + 2 * 3600) as f64), None);
    }

    #[test]
    fn accumulation_comes_from_the_hour_ending_after_the_reading() {
        let hours = [MIDNIGHT, MIDNIGHT + 3600, MIDNIGHT + 7200];
        let values = [Some(0.0), Some(1.2), Some(0.4)];
        let series = Hourly { hours: &hours, values: &values };
        // 00:10 falls in 00:00-01:00, reported at 01:00.
        assert_eq!(preceding_hour_accumulation(series, (MIDNIGHT + 600) as f64), Some(1.2));
        // Exactly on the hour belongs to the hour that just ended.
        assert_eq!(preceding_hour_accumulation(series, (MIDNIGHT + 3600) as f64), Some(1.2));
        assert_eq!(preceding_hour_accumulation(series, (MIDNIGHT + 3601) as f64), Some(0.4));
        assert_eq!(preceding_hour_accumulation(series, (MIDNIGHT + 7201) as f64), None);
    }

    #[test]
    fn observations_hold_until_too_old() {
        let times = [MIDNIGHT + 51 * 60, MIDNIGHT + 3600 + 51 * 60];
        let values = [Some(16.1), None];
        let at = |minutes: i64| last_observation(&times, &values, (MIDNIGHT + minutes * 60) as f64, 5400.0);
        assert_eq!(at(50), None, "before the first report");
        assert_eq!(at(52), Some(16.1));
        // The later report lacks visibility: the earlier one still holds while young enough.
        assert_eq!(at(120), Some(16.1));
        assert_eq!(at(51 + 91), None, "older than 90 minutes");
    }

    #[test]
    fn the_latest_report_alone_says_what_happens_now() {
        let times = [MIDNIGHT, MIDNIGHT + 1800, MIDNIGHT + 1800, MIDNIGHT + 3600];
        let values = [Some(61), None, Some(51), None];
        let at = |seconds: i64| latest_report(&times, &values, (MIDNIGHT + seconds) as f64, 5400.0);
        assert_eq!(at(-1), None, "before the first report");
        assert_eq!(at(60), Some(61));
        assert_eq!(at(1800), Some(51), "two reports at one instant: the one with a value");
        assert_eq!(at(3600), None, "the newest report has no code: nothing older holds");
        assert_eq!(latest_report(&times, &values, (MIDNIGHT + 1800 + 5401) as f64, 5400.0), None::<i32>);
    }
}
