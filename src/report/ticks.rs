//! Axis ticks a reader can count in (steps of 1, 2 or 5 times a power of ten, whole numbers on
//! a count axis) and numbers written as people read them (`40k`, `2.5M`, `1,204`, `0.0312`).

/// Evenly spaced tick values from a multiple of `step` at or below `low` to one at or above
/// `high`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ticks {
    pub first: f64,
    pub step: f64,
    /// Intervals between the first and the last tick (ticks are `intervals + 1`).
    pub intervals: u32,
}

impl Ticks {
    /// About `target` intervals covering `[low, high]`. A count axis (`whole`) steps by
    /// whole numbers.
    pub fn covering(low: f64, high: f64, target: u32, whole: bool) -> Ticks {
        let (low, high) = if high > low { (low, high) } else { (low - 0.5, low + 0.5) };
        let mut step = nice_step((high - low) / f64::from(target.max(1)));
        if whole {
            step = step.max(1.0);
        }
        // Multiples are counted in whole steps so that tick values carry no rounding error
        // into their labels (0.1 * 3 is not 0.3).
        let first = (low / step + 1e-9).floor();
        let last = (high / step - 1e-9).ceil();
        Ticks { first: first * step, step, intervals: (last - first).max(1.0) as u32 }
    }

    /// About `target` intervals of ticks inside `[low, high]`, for an axis that spans exactly
    /// a fixed domain (the sun's altitude from -90 to 90 degrees).
    pub fn within(low: f64, high: f64, target: u32) -> Ticks {
        let span = high - low;
        let target = target.max(2);
        // A one-digit step that divides the domain into whole intervals reads best (30 degrees
        // of 180, 90 of 360); else the 1/2/5 step nearest to `target` intervals.
        let dividing = (target - 2..=target + 2)
            .filter(|&n| n >= 2)
            .map(|n| (n, span / f64::from(n)))
            .filter(|&(_, step)| one_digit(step) && is_whole(low / step))
            .min_by_key(|&(n, _)| n.abs_diff(target));
        let step = match dividing {
            Some((_, step)) => step,
            None => nearest_nice_step(span / f64::from(target)),
        };
        let first = (low / step - 1e-9).ceil();
        let last = (high / step + 1e-9).floor();
        Ticks { first: first * step, step, intervals: (last - first).max(0.0) as u32 }
    }

    pub fn last(&self) -> f64 {
        self.value(self.intervals)
    }

    pub fn value(&self, i: u32) -> f64 {
        let first_multiple = (self.first / self.step).round();
        (first_multiple + f64::from(i)) * self.step
    }

    pub fn values(&self) -> impl Iterator<Item = f64> + '_ {
        (0..=self.intervals).map(|i| self.value(i))
    }

    /// A tick's label, with as many decimals as the step needs and a `k` or `M` suffix
    /// where the axis runs into the ten thousands.
    pub fn label(&self, value: f64) -> String {
        let largest = self.first.abs().max(self.last().abs());
        let (divisor, suffix) = if largest >= 1e6 {
            (1e6, "M")
        } else if largest >= 1e4 {
            (1e3, "k")
        } else {
            (1.0, "")
        };
        let decimals = decimals_of(self.step / divisor);
        let shown = value / divisor;
        // Zero is "0" on every axis (not "0k", "0.0" or "-0").
        if shown.abs() < 0.5 * 10f64.powi(-(decimals as i32)) {
            return "0".to_string();
        }
        format!("{shown:.decimals$}{suffix}")
    }
}

/// The step of 1, 2 or 5 times a power of ten nearest above `raw`.
pub fn nice_step(raw: f64) -> f64 {
    if !(raw.is_finite() && raw > 0.0) {
        return 1.0;
    }
    let magnitude = 10f64.powf(raw.log10().floor());
    let mantissa = raw / magnitude;
    let nice = if mantissa <= 1.0 + 1e-9 {
        1.0
    } else if mantissa <= 2.0 + 1e-9 {
        2.0
    } else if mantissa <= 5.0 + 1e-9 {
        5.0
    } else {
        10.0
    };
    nice * magnitude
}

/// The step of 1, 2 or 5 times a power of ten nearest to `raw` (on a log scale).
fn nearest_nice_step(raw: f64) -> f64 {
    if !(raw.is_finite() && raw > 0.0) {
        return 1.0;
    }
    let magnitude = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * magnitude)
        .min_by(|a, b| (a / raw).ln().abs().total_cmp(&(b / raw).ln().abs()))
        .unwrap_or(magnitude)
}

fn is_whole(x: f64) -> bool {
    (x - x.round()).abs() < 1e-9
}

/// One significant digit: 30, 0.2, 9000.
fn one_digit(x: f64) -> bool {
    x > 0.0 && is_whole(x / 10f64.powf(x.log10().floor()))
}

/// Decimals that write every multiple of a 1/2/5 step exactly.
fn decimals_of(step: f64) -> usize {
    if step >= 1.0 - 1e-9 { 0 } else { (-(step.log10() + 1e-9).floor()) as usize }
}

/// A value in a table: whole numbers with thousands separators, others to four significant
/// digits (trailing zeros dropped).
pub fn format_value(value: f64) -> String {
    if !value.is_finite() {
        return value.to_string();
    }
    if value.abs() >= 1000.0 || (value.fract() == 0.0 && value.abs() < 1e15) {
        return thousands(value.round() as i64);
    }
    let digits = if value == 0.0 { 0 } else { (3 - value.abs().log10().floor() as i32).max(0) as usize };
    let text = format!("{value:.digits$}");
    let text = if text.contains('.') { text.trim_end_matches('0').trim_end_matches('.').to_string() } else { text };
    if text == "-0" { "0".into() } else { text }
}

/// A count with thousands separators: `1,204,332`.
pub fn thousands(value: i64) -> String {
    let digits = value.unsigned_abs().to_string();
    let mut out = String::with_capacity(digits.len() + digits.len() / 3 + 1);
    if value < 0 {
        out.push('-');
    }
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn labels(low: f64, high: f64, target: u32, whole: bool) -> Vec<String> {
        let ticks = Ticks::covering(low, high, target, whole);
        ticks.values().map(|v| ticks.label(v)).collect()
    }

    #[test]
    fn steps_are_one_two_or_five_times_a_power_of_ten() {
        for (raw, nice) in [(0.7, 1.0), (1.0, 1.0), (1.3, 2.0), (2.6, 5.0), (6.0, 10.0), (37.5, 50.0), (0.012, 0.02)] {
            assert!((nice_step(raw) - nice).abs() < 1e-12, "{raw} -> {}", nice_step(raw));
        }
        assert_eq!(nice_step(0.0), 1.0);
        assert_eq!(nice_step(f64::NAN), 1.0);
    }

    #[test]
    fn count_axes_never_read_12_5_frames_38k_or_3_8m() {
        // The old axis split the maximum in four: 50 -> 12.5, 152,000 -> 38k, 15.2M -> 3.8M.
        assert_eq!(labels(0.0, 50.0, 4, true), ["0", "20", "40", "60"]);
        assert_eq!(labels(0.0, 152_000.0, 4, true), ["0", "50k", "100k", "150k", "200k"]);
        assert_eq!(labels(0.0, 15_200_000.0, 4, true), ["0", "5M", "10M", "15M", "20M"]);
        assert_eq!(labels(0.0, 3.0, 4, true), ["0", "1", "2", "3"]);
        assert_eq!(labels(0.0, 2_500_000.0, 5, true), ["0", "0.5M", "1.0M", "1.5M", "2.0M", "2.5M"]);
        // A count axis steps by whole frames even when there are few.
        assert!(labels(0.0, 1.0, 4, true).iter().all(|l| !l.contains('.')));
    }

    #[test]
    fn value_axes_cover_the_range_with_exact_labels() {
        assert_eq!(labels(-90.0, 90.0, 4, false), ["-100", "-50", "0", "50", "100"]);
        assert_eq!(labels(0.0, 0.3, 3, false), ["0", "0.1", "0.2", "0.3"]);
        assert_eq!(labels(-12.3, 31.9, 5, false), ["-20", "-10", "0", "10", "20", "30", "40"]);
        let ticks = Ticks::covering(0.013, 0.087, 4, false);
        assert!(ticks.first <= 0.013 && ticks.last() >= 0.087);
        assert_eq!(
            ticks.values().map(|v| ticks.label(v)).collect::<Vec<_>>(),
            ["0", "0.02", "0.04", "0.06", "0.08", "0.10"]
        );
        let within = Ticks::within(-90.0, 90.0, 6);
        assert_eq!(
            within.values().map(|v| within.label(v)).collect::<Vec<_>>(),
            ["-90", "-60", "-30", "0", "30", "60", "90"]
        );
        let within = Ticks::within(0.0, 255.0, 5);
        assert_eq!(
            within.values().map(|v| within.label(v)).collect::<Vec<_>>(),
            ["0", "50", "100", "150", "200", "250"]
        );
        // One value: an axis around it, not a division by zero.
        let single = Ticks::covering(5.0, 5.0, 4, false);
        assert!(single.first <= 5.0 && single.last() >= 5.0 && single.intervals >= 1);
    }

    #[test]
    fn table_values_read_as_people_write_them() {
        assert_eq!(format_value(1_204_332.0), "1,204,332");
        assert_eq!(format_value(1234.56), "1,235");
        assert_eq!(format_value(12.3), "12.3");
        assert_eq!(format_value(12.34567), "12.35");
        assert_eq!(format_value(0.031249), "0.03125");
        assert_eq!(format_value(-0.00001), "-0.00001");
        assert_eq!(format_value(0.0), "0");
        assert_eq!(format_value(-7.0), "-7");
        assert_eq!(thousands(-1_000), "-1,000");
        assert_eq!(thousands(999), "999");
    }
}
