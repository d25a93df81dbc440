//! A label's distribution from one pass in bounded memory: count, mean, standard deviation,
//! minimum and maximum exactly; quantiles and histograms from buckets of relative width.
//!
//! Up to [`EXACT_VALUES`] values are also kept as they are, and quantiles and histograms of
//! a label with no more values than that are exact.
//!
//! A value's bucket is its float bits cut to the sign, the exponent and the top `bits` of
//! the mantissa, so a bucket spans at most 2^-bits of its values (0.02 % at the starting 12
//! bits), whatever their scale, with no range to know in advance. Each bucket keeps its
//! smallest and largest value: a quantile that falls in a bucket of one value (a repeated
//! 0.0, an integer column) is exact, and any other is within the bucket. Past
//! [`MAX_BUCKETS`] the buckets merge in pairs (one mantissa bit less), so memory stays
//! bounded whatever the values.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// About 8192 x 40 bytes per label at most.
pub const MAX_BUCKETS: usize = 8192;
/// Values kept one by one (800 kB per label) until there are more.
pub const EXACT_VALUES: usize = 100_000;
const START_BITS: u32 = 12;

#[derive(Debug, Clone, Copy, PartialEq)]
struct Bucket {
    count: u64,
    low: f64,
    high: f64,
}

#[derive(Debug, Clone)]
pub struct Distribution {
    count: u64,
    /// Welford's running mean and sum of squared differences: stable over 30M values.
    mean: f64,
    m2: f64,
    min: f64,
    max: f64,
    bits: u32,
    buckets: Buckets,
    /// NaN and infinities: not in the statistics, counted so that nothing is dropped silently.
    not_finite: u64,
    /// Every value while there are at most [`EXACT_VALUES`], sorted by [`Distribution::finish`].
    exact: Option<Vec<f64>>,
    sorted: bool,
}

/// A quantile and whether it is exact (its bucket holds one value).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quantile {
    pub value: f64,
    pub exact: bool,
}

/// Frames per bin over `[low, low + width * counts.len()]`, and those outside.
#[derive(Debug, Clone, PartialEq)]
pub struct Histogram {
    pub low: f64,
    pub width: f64,
    pub counts: Vec<u64>,
    pub below: u64,
    pub above: u64,
}

impl Histogram {
    pub fn high(&self) -> f64 {
        self.low + self.width * self.counts.len() as f64
    }
}

/// Bucket keys are already well spread integers: a multiply mixes them enough, at a fraction
/// of SipHash's cost (the report adds every value of every label: 600 million at 30M frames).
#[derive(Default)]
struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }
    fn write_u64(&mut self, key: u64) {
        self.0 = (key ^ (key >> 29)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

type Buckets = HashMap<u64, Bucket, BuildHasherDefault<KeyHasher>>;

/// Float bits in an order that sorts as the values do (negative values reversed).
fn ordered_bits(value: f64) -> u64 {
    let bits = value.to_bits();
    if bits >> 63 == 1 { !bits } else { bits | 1 << 63 }
}

impl Default for Distribution {
    fn default() -> Self {
        Distribution {
            count: 0,
            mean: 0.0,
            m2: 0.0,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
            bits: START_BITS,
            buckets: Buckets::default(),
            not_finite: 0,
            exact: Some(Vec::new()),
            sorted: false,
        }
    }
}

impl Distribution {
    pub fn add(&mut self, value: f64) {
        if !value.is_finite() {
            self.not_finite += 1;
            return;
        }
        // -0.0 and 0.0 are one value.
        let value = value + 0.0;
        self.count += 1;
        let delta = value - self.mean;
        self.mean += delta / self.count as f64;
        self.m2 += delta * (value - self.mean);
        self.min = self.min.min(value);
        self.max = self.max.max(value);
        match &mut self.exact {
            Some(values) if values.len() < EXACT_VALUES => {
                values.push(value);
                self.sorted = false;
            }
            Some(_) => self.exact = None,
            None => {}
        }
        let key = ordered_bits(value) >> (52 - self.bits);
        self.buckets
            .entry(key)
            .and_modify(|b| {
                b.count += 1;
                b.low = b.low.min(value);
                b.high = b.high.max(value);
            })
            .or_insert(Bucket { count: 1, low: value, high: value });
        while self.buckets.len() > MAX_BUCKETS {
            self.coarsen();
        }
    }

    /// One mantissa bit less: neighbouring buckets merge.
    fn coarsen(&mut self) {
        self.bits -= 1;
        let mut merged = Buckets::default();
        for (key, bucket) in std::mem::take(&mut self.buckets) {
            merged
                .entry(key >> 1)
                .and_modify(|b| {
                    b.count += bucket.count;
                    b.low = b.low.min(bucket.low);
                    b.high = b.high.max(bucket.high);
                })
                .or_insert(bucket);
        }
        self.buckets = merged;
    }

    /// Done adding: sorts the exact values (quantiles read them sorted).
    pub fn finish(&mut self) {
        if let Some(values) = &mut self.exact {
            values.sort_unstable_by(f64::total_cmp);
            self.sorted = true;
        }
    }

    fn exact_values(&self) -> Option<&[f64]> {
        self.exact.as_deref().filter(|_| self.sorted)
    }

    /// Whether every quantile is exact (all values kept).
    pub fn is_exact(&self) -> bool {
        self.exact_values().is_some()
    }

    /// The buckets from the smallest values to the largest.
    fn sorted(&self) -> Vec<Bucket> {
        let mut keyed: Vec<(u64, Bucket)> = self.buckets.iter().map(|(k, b)| (*k, *b)).collect();
        keyed.sort_unstable_by_key(|(key, _)| *key);
        keyed.into_iter().map(|(_, bucket)| bucket).collect()
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn not_finite(&self) -> u64 {
        self.not_finite
    }

    pub fn mean(&self) -> Option<f64> {
        (self.count > 0).then_some(self.mean)
    }

    /// The population standard deviation.
    pub fn std_dev(&self) -> Option<f64> {
        (self.count > 0).then(|| (self.m2 / self.count as f64).max(0.0).sqrt())
    }

    pub fn min(&self) -> Option<f64> {
        (self.count > 0).then_some(self.min)
    }

    pub fn max(&self) -> Option<f64> {
        (self.count > 0).then_some(self.max)
    }

    /// The largest relative error of an inexact quantile.
    pub fn relative_precision(&self) -> f64 {
        2f64.powi(-(self.bits as i32))
    }

    /// The nearest-rank `q` quantile: the smallest value with at least `q` of the values at
    /// or below it (numpy's `inverted_cdf`). Inside a bucket of several values it
    /// interpolates by rank between the bucket's smallest and largest.
    pub fn quantile(&self, q: f64) -> Option<Quantile> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).clamp(1, self.count);
        if let Some(values) = self.exact_values() {
            return Some(Quantile { value: values[rank as usize - 1], exact: true });
        }
        let mut before = 0;
        for bucket in self.sorted() {
            if before + bucket.count >= rank {
                if bucket.low == bucket.high {
                    return Some(Quantile { value: bucket.low, exact: true });
                }
                // Ranks 1..=count inside the bucket, from its smallest to its largest value.
                let position = (rank - before - 1) as f64 / (bucket.count - 1).max(1) as f64;
                let value = bucket.low + (bucket.high - bucket.low) * position;
                let exact = rank - before == 1 || rank - before == bucket.count;
                return Some(Quantile { value, exact });
            }
            before += bucket.count;
        }
        self.max().map(|value| Quantile { value, exact: true })
    }

    /// Frames per bin of `width` from `low`, `bins` of them; values at the top edge count
    /// in the last bin. A bucket of several values goes to the bin of its middle.
    pub fn histogram(&self, low: f64, width: f64, bins: usize) -> Histogram {
        let mut histogram = Histogram { low, width, counts: vec![0; bins], below: 0, above: 0 };
        let high = histogram.high();
        let mut count = |value: f64, n: u64| {
            if value < low {
                histogram.below += n;
            } else if value > high {
                histogram.above += n;
            } else {
                let bin = (((value - low) / width).floor() as usize).min(bins - 1);
                histogram.counts[bin] += n;
            }
        };
        match &self.exact {
            Some(values) => values.iter().for_each(|&v| count(v, 1)),
            None => {
                for bucket in self.buckets.values() {
                    let value = if bucket.low == bucket.high { bucket.low } else { (bucket.low + bucket.high) / 2.0 };
                    count(value, bucket.count);
                }
            }
        }
        histogram
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// numpy's `quantile(method="inverted_cdf")` on sorted values.
    fn nearest_rank(sorted: &[f64], q: f64) -> f64 {
        let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
        sorted[rank - 1]
    }

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn moments_and_extremes_are_exact() {
        let mut d = Distribution::default();
        for v in [2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0] {
            d.add(v);
        }
        assert_eq!(
            (d.count(), d.mean(), d.std_dev(), d.min(), d.max()),
            (8, Some(5.0), Some(2.0), Some(2.0), Some(9.0))
        );
        assert_eq!(Distribution::default().mean(), None);
        assert_eq!(Distribution::default().quantile(0.5), None);
        d.add(f64::NAN);
        d.add(f64::INFINITY);
        assert_eq!((d.count(), d.not_finite()), (8, 2));
    }

    #[test]
    fn quantiles_of_few_distinct_values_are_exact() {
        // Repeated values and integers: every bucket holds one value.
        let mut d = Distribution::default();
        let mut values = Vec::new();
        let mut seed = 7;
        for _ in 0..10_000 {
            let v = (lcg(&mut seed) * 50.0).floor() - 10.0;
            values.push(v);
            d.add(v);
        }
        values.sort_by(f64::total_cmp);
        d.exact = None; // the buckets alone
        for q in [0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0] {
            let found = d.quantile(q).unwrap();
            assert_eq!(found, Quantile { value: nearest_rank(&values, q), exact: true }, "q {q}");
        }
        // -0.0 is 0.0.
        let mut zeros = Distribution::default();
        zeros.add(-0.0);
        zeros.add(0.0);
        assert_eq!(zeros.quantile(0.5).unwrap(), Quantile { value: 0.0, exact: true });
    }

    #[test]
    fn quantiles_of_continuous_values_are_within_the_precision() {
        // A million values over six decades (log-uniform) and both signs: buckets coarsen
        // past MAX_BUCKETS, and every quantile stays within the stated relative precision.
        let mut d = Distribution::default();
        let mut values = Vec::new();
        let mut seed = 11;
        for i in 0..1_000_000 {
            let magnitude = 10f64.powf(lcg(&mut seed) * 6.0 - 3.0);
            let v = if i % 3 == 0 { -magnitude } else { magnitude };
            values.push(v);
            d.add(v);
        }
        assert!(d.buckets.len() <= MAX_BUCKETS && d.bits < START_BITS, "{} buckets, {} bits", d.buckets.len(), d.bits);
        d.finish();
        assert!(!d.is_exact(), "a million values are more than EXACT_VALUES");
        values.sort_by(f64::total_cmp);
        for q in [0.001, 0.05, 0.25, 0.333, 0.5, 0.75, 0.95, 0.999] {
            let expected = nearest_rank(&values, q);
            let found = d.quantile(q).unwrap().value;
            let error = ((found - expected) / expected).abs();
            assert!(error <= d.relative_precision(), "q {q}: {found} vs {expected} ({error:e})");
        }
        assert_eq!(d.quantile(0.0).unwrap().value, values[0]);
        assert_eq!(d.quantile(1.0).unwrap().value, values[values.len() - 1]);
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        assert!((d.mean().unwrap() - mean).abs() < 1e-9 * mean.abs().max(1.0));
    }

    #[test]
    fn quantiles_of_few_values_are_exact_even_within_a_bucket() {
        // Sun altitudes 10 Hz apart differ in the sixth digit: one bucket, yet exact.
        let mut d = Distribution::default();
        let values: Vec<f64> = (0..5000).map(|i| 27.05 + f64::from(i) * 1e-6).rev().collect();
        for &v in &values {
            d.add(v);
        }
        d.finish();
        assert!(d.is_exact());
        assert_eq!(d.quantile(0.25).unwrap(), Quantile { value: 27.05 + 1249.0 * 1e-6, exact: true });
        // Values added after finish() are not in the sorted list: the buckets answer.
        d.add(0.0);
        assert!(!d.is_exact());
    }

    #[test]
    fn histogram_counts_every_value_once() {
        let mut d = Distribution::default();
        for v in [0.0, 0.5, 1.0, 9.99, 10.0, 10.5, -1.0] {
            d.add(v);
        }
        for exact in [true, false] {
            if !exact {
                d.exact = None;
            }
            let h = d.histogram(0.0, 1.0, 10);
            assert_eq!(h.counts, [2, 1, 0, 0, 0, 0, 0, 0, 0, 2]);
            assert_eq!((h.below, h.above, h.high()), (1, 1, 10.0));
            assert_eq!(h.counts.iter().sum::<u64>() + h.below + h.above, d.count());
        }
    }
}
