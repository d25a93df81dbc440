//! The visual report: one self-contained HTML file (inline SVG charts, inline styles,
//! thumbnails as `data:` URLs; it loads nothing, so it opens offline and can be mailed). It
//! holds what an analyst looks at first: stage coverage, frames per trip and hour, a map,
//! the sun over each trip's day, a summary table of every label (count, missing, mean,
//! quantiles), each label's distribution (like the Pit30M paper's density plots), a table
//! per trip, and thumbnails of the camera frames at the labels' extremes.
//!
//! Labels come from the stages' declarations ([`crate::stage::tables`]): a new stage's
//! labels appear without touching the report. One streaming pass over `labels` fills
//! everything in bounded memory (a [`distribution::Distribution`] per label,
//! a bounded map sample, a few extreme frames per kind), so the cost grows linearly and
//! memory stays flat with the catalogue.

pub mod distribution;
mod extremes;
mod page;
pub mod svg;
pub mod ticks;

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use crate::catalogue::{CatalogueReader, StageStatus};
use crate::contract::{Label, LabelType, ValueRef};
use crate::limits::InputLimits;
use crate::stage::tables;
use distribution::{Distribution, Histogram};
use extremes::{Candidate, EXTREMES, Leaders};
use ticks::{Ticks, nice_step};

/// Frames drawn on the map at most (every n-th frame id).
const MAP_POINTS: u64 = 20_000;
/// Distinct values of a text label counted one by one; the rest count as "others".
const MAX_CATEGORIES: usize = 1000;
/// Text label values shown as bars.
const SHOWN_CATEGORIES: usize = 12;
/// Trips shown as bars in "Frames per trip" (all are in the per-trip table).
const SHOWN_TRIPS: usize = 40;
/// Bins a histogram aims for.
const BINS: f64 = 40.0;
/// The sun more than 6 degrees below the horizon: night, as `docs/queries.sql` counts it.
const NIGHT_BELOW_DEG: f64 = -6.0;
/// Rain, as `docs/queries.sql` counts it.
const RAIN_ABOVE_MM_H: f64 = 0.1;

#[derive(Debug, Clone)]
pub struct ReportRequest {
    pub catalogue: crate::catalogue::Location,
    /// The HTML file to write.
    pub out: PathBuf,
    /// Replace `out` if it exists.
    pub force: bool,
    pub trips: Vec<String>,
    /// Stage coverage, computed by the caller (it knows the stages and their configuration).
    pub stages: Vec<StageStatus>,
    /// Stages this drivemeta has (an empty panel says whether to run one or wait for it).
    pub known_stages: Vec<String>,
    /// What reading a frame file for a thumbnail may take.
    pub limits: InputLimits,
}

#[derive(Debug, Clone)]
pub struct ReportSummary {
    pub frames: u64,
    pub charts: usize,
    pub thumbnails: usize,
    pub out: PathBuf,
}

/// Refuses an `out` the report must not write: a folder, or a file that exists without
/// `force`. Checked before any work, and again before the file is replaced.
pub fn check_out(out: &Path, force: bool) -> anyhow::Result<()> {
    if out.is_dir() {
        anyhow::bail!(
            "{} is a folder; the report is one HTML file now: give its name, e.g. --out {}",
            out.display(),
            out.join("report.html").display()
        );
    }
    if out.exists() && !force {
        anyhow::bail!("{} exists; pass --force to replace it", out.display());
    }
    Ok(())
}

/// What the pass keeps of one label.
enum Tally {
    Numbers(Distribution),
    Flags { yes: u64, no: u64 },
    Texts { counts: HashMap<String, u64>, others: u64 },
}

impl Tally {
    fn values(&self) -> u64 {
        match self {
            Tally::Numbers(d) => d.count() + d.not_finite(),
            Tally::Flags { yes, no } => yes + no,
            Tally::Texts { counts, others } => counts.values().sum::<u64>() + others,
        }
    }
}

/// A stage's label, where the pass finds it and what it has seen.
struct LabelTally {
    label: Label,
    stage: &'static str,
    tally: Tally,
    /// For angles ([`crate::contract::Shown::circular`]): their directions summed.
    circular: Option<Circular>,
}

/// Angles in degrees summed as unit vectors: their circular mean and spread.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Circular {
    sin: f64,
    cos: f64,
    count: u64,
}

impl Circular {
    pub(crate) fn add(&mut self, degrees: f64) {
        if degrees.is_finite() {
            let (sin, cos) = degrees.to_radians().sin_cos();
            self.sin += sin;
            self.cos += cos;
            self.count += 1;
        }
    }

    /// The mean direction in [0, 360); none where the directions cancel out (a mean of 0 and
    /// 180 is no direction).
    pub(crate) fn mean(&self) -> Option<f64> {
        let length = self.sin.hypot(self.cos);
        (self.count > 0 && length > 1e-9 * self.count as f64)
            .then(|| self.sin.atan2(self.cos).to_degrees().rem_euclid(360.0))
    }

    /// The circular standard deviation, degrees: sqrt(-2 ln R), R the mean resultant length.
    pub(crate) fn std_dev(&self) -> Option<f64> {
        (self.count > 0).then(|| {
            let r = (self.sin.hypot(self.cos) / self.count as f64).clamp(f64::MIN_POSITIVE, 1.0);
            (-2.0 * r.ln()).max(0.0).sqrt().to_degrees()
        })
    }
}

/// A per-trip table column: the share of frames past a threshold, or a mean.
#[derive(Clone, Copy)]
enum TripMeasure {
    ShareBelow(f64),
    ShareAbove(f64),
    Mean,
}

const TRIP_COLUMNS: &[(&str, &str, TripMeasure)] = &[
    ("night %", "sun_altitude_deg", TripMeasure::ShareBelow(NIGHT_BELOW_DEG)),
    ("sun in view %", "sun_in_fov", TripMeasure::ShareAbove(0.5)),
    ("rain %", "precipitation_mm_h", TripMeasure::ShareAbove(RAIN_ABOVE_MM_H)),
    ("mean temperature (deg C)", "temperature_c", TripMeasure::Mean),
    ("mean image occlusion %", "image_occlusion_pct", TripMeasure::Mean),
    ("mean LiDAR occlusion %", "lidar_occlusion_pct", TripMeasure::Mean),
    ("mean construction %", "construction_pct", TripMeasure::Mean),
];

#[derive(Clone, Default)]
struct TripStats {
    frames: u64,
    images: u64,
    sweeps: u64,
    first: f64,
    last: f64,
    /// Per [`TRIP_COLUMNS`] entry: (sum or count past the threshold, values seen).
    measures: Vec<(f64, u64)>,
}

impl TripStats {
    fn empty() -> TripStats {
        TripStats {
            first: f64::INFINITY,
            last: f64::NEG_INFINITY,
            measures: vec![(0.0, 0); TRIP_COLUMNS.len()],
            ..TripStats::default()
        }
    }
}

/// Everything the page shows, computed from the pass.
struct Findings {
    frames: u64,
    /// Frames by kind's name (`image`, `lidar`, `other`).
    frames_by_kind: BTreeMap<String, u64>,
    /// Trips by frames, largest first.
    trips: Vec<(String, TripStats)>,
    hours: [u64; 24],
    labels: Vec<LabelTally>,
    /// Per coloured trip: (sum of altitudes, frames) per minute of the UTC day.
    sun_minutes: Vec<Vec<(f64, u32)>>,
    /// Per trip: sampled (lat, lon).
    map: Vec<Vec<(f64, f64)>>,
    map_points: usize,
    /// The map keeps frames whose id is a multiple of this.
    map_stride: u64,
    /// Trips with a colour of their own: the first this many (the largest).
    coloured: usize,
    extremes: Vec<Leaders>,
}

/// Builds the report. Reads through a read-only connection; blocking (see
/// [`CatalogueReader`]).
pub fn build(request: &ReportRequest) -> anyhow::Result<ReportSummary> {
    check_out(&request.out, request.force)?;
    let mut reader = CatalogueReader::open(&request.catalogue)?;
    let filter = if request.trips.is_empty() {
        String::new()
    } else {
        let quoted: Vec<String> = request.trips.iter().map(|t| format!("'{}'", t.replace('\'', "''"))).collect();
        format!("WHERE trip_id IN ({})", quoted.join(", "))
    };
    let findings = read(&mut reader, &filter)?;
    let thumbnails = page::thumbnails(&mut reader, &findings, &request.limits)?;
    let (html, charts) = page::render(request, &findings, &thumbnails);
    let shown = thumbnails.iter().flatten().filter(|t| t.picture.is_ok()).count();
    write_atomically(&request.out, request.force, html.as_bytes())?;
    Ok(ReportSummary { frames: findings.frames, charts, thumbnails: shown, out: request.out.clone() })
}

/// Writes under a temporary name beside `out` and renames it over `out`, so that a report
/// that fails half-way leaves no half file (and an old report stays whole).
fn write_atomically(out: &Path, force: bool, bytes: &[u8]) -> anyhow::Result<()> {
    check_out(out, force)?;
    let temporary = crate::export::temporary_path(out);
    let written = std::fs::write(&temporary, bytes).and_then(|()| std::fs::rename(&temporary, out));
    if let Err(error) = written {
        let _ = std::fs::remove_file(&temporary);
        anyhow::bail!("cannot write {}: {error}", out.display());
    }
    Ok(())
}

fn number(value: ValueRef<'_>) -> Option<f64> {
    match value {
        ValueRef::Real(v) => Some(v),
        ValueRef::Integer(v) => Some(v as f64),
        _ => None,
    }
}

fn text(value: ValueRef<'_>) -> anyhow::Result<Option<&str>> {
    Ok(match value {
        ValueRef::Text(bytes) => Some(std::str::from_utf8(bytes)?),
        _ => None,
    })
}

/// The one pass over `labels`.
fn read(reader: &mut CatalogueReader, filter: &str) -> anyhow::Result<Findings> {
    // Trips by size first: the largest get the colours, and the map's stride needs the total.
    // From `frames` and `trips`, not `labels`: the view's joins would make this a second
    // full pass (1.7 s of 4.9 at 1M frames); the frames' (trip, sensor, time) index counts.
    let mut sizes: Vec<(String, u64)> = Vec::new();
    let count_filter = filter.replacen("WHERE trip_id", "WHERE t.trip_id", 1);
    let count_sql = format!(
        "SELECT t.trip_id, count(*) FROM frames f JOIN trips t ON t.trip_pk = f.trip_pk {count_filter} GROUP BY t.trip_id"
    );
    reader.for_each_row(&count_sql, |row| {
        sizes.push((text(row[0])?.unwrap_or_default().to_string(), number(row[1]).unwrap_or(0.0) as u64));
        Ok::<_, anyhow::Error>(())
    })?;
    sizes.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    let total: u64 = sizes.iter().map(|(_, n)| n).sum();
    let mut trip_index: HashMap<String, usize> = sizes.iter().enumerate().map(|(i, (t, _))| (t.clone(), i)).collect();
    let coloured = sizes.len().min(svg::PALETTE.len());
    // The pass counts again from nothing (a trip may gain frames meanwhile on PostgreSQL).
    let mut trips: Vec<(String, TripStats)> = sizes.into_iter().map(|(trip, _)| (trip, TripStats::empty())).collect();

    let mut labels: Vec<LabelTally> = tables()
        .flat_map(|table| table.labels().map(move |(_, label)| (table.name, label)))
        .filter(|(_, label)| label.ty != LabelType::Timestamp)
        .map(|(stage, label)| {
            let tally = match label.ty {
                LabelType::Boolean => Tally::Flags { yes: 0, no: 0 },
                LabelType::Text | LabelType::Category => Tally::Texts { counts: HashMap::new(), others: 0 },
                _ => Tally::Numbers(Distribution::default()),
            };
            let circular = label.shown.circular.then(Circular::default);
            LabelTally { label, stage, tally, circular }
        })
        .collect();
    let position = |name: &str| labels.iter().position(|l| l.label.name == name);
    let trip_columns: Vec<Option<usize>> = TRIP_COLUMNS.iter().map(|(_, name, _)| position(name)).collect();
    let sun_altitude = position("sun_altitude_deg");
    let extreme_columns: Vec<(Option<usize>, Option<usize>)> =
        EXTREMES.iter().map(|e| (position(e.label), e.when.and_then(|(name, _)| position(name)))).collect();

    const FIRST_LABEL: usize = 6;
    let columns: Vec<&str> = labels.iter().map(|l| l.label.name).collect();
    let sql =
        format!("SELECT frame_id, trip_id, kind, unix_time, lat, lon, {} FROM labels {filter}", columns.join(", "));
    let stride = total.div_ceil(MAP_POINTS).max(1);
    let mut findings = Findings {
        frames: 0,
        frames_by_kind: BTreeMap::new(),
        trips: Vec::new(),
        hours: [0; 24],
        labels: Vec::new(),
        sun_minutes: vec![vec![(0.0, 0); 1440]; coloured],
        map: vec![Vec::new(); trips.len()],
        map_points: 0,
        map_stride: stride,
        coloured,
        extremes: vec![Leaders::default(); EXTREMES.len()],
    };
    reader.for_each_row(&sql, |row| -> anyhow::Result<()> {
        let frame_id = number(row[0]).unwrap_or(0.0) as i64;
        let trip_name = text(row[1])?.unwrap_or_default();
        let trip = match trip_index.get(trip_name) {
            Some(&i) => i,
            None => {
                // A trip ingested since the count (PostgreSQL, another worker): one more row.
                trip_index.insert(trip_name.to_string(), trips.len());
                let stats = TripStats::empty();
                trips.push((trip_name.to_string(), stats));
                findings.map.push(Vec::new());
                trips.len() - 1
            }
        };
        let kind = text(row[2])?;
        let unix = number(row[3]);
        findings.frames += 1;
        if let Some(kind) = kind {
            match findings.frames_by_kind.get_mut(kind) {
                Some(frames) => *frames += 1,
                None => {
                    findings.frames_by_kind.insert(kind.to_string(), 1);
                }
            }
        }
        let stats = &mut trips[trip].1;
        stats.frames += 1;
        match kind {
            Some("image") => stats.images += 1,
            Some("lidar") => stats.sweeps += 1,
            _ => {}
        }
        if let Some(unix) = unix {
            stats.first = stats.first.min(unix);
            stats.last = stats.last.max(unix);
            findings.hours[(unix.rem_euclid(86_400.0) / 3600.0) as usize % 24] += 1;
        }
        if frame_id.rem_euclid(stride as i64) == 0
            && let (Some(lat), Some(lon)) = (number(row[4]), number(row[5]))
        {
            findings.map[trip].push((lat, lon));
            findings.map_points += 1;
        }
        for (l, tally) in labels.iter_mut().enumerate() {
            let cell = row[FIRST_LABEL + l];
            match &mut tally.tally {
                Tally::Numbers(d) => {
                    if let Some(v) = number(cell) {
                        d.add(v);
                        if let Some(circular) = &mut tally.circular {
                            circular.add(v);
                        }
                    }
                }
                Tally::Flags { yes, no } => match number(cell) {
                    Some(v) if v != 0.0 => *yes += 1,
                    Some(_) => *no += 1,
                    None => {}
                },
                Tally::Texts { counts, others } => {
                    if let Some(value) = text(cell)? {
                        let full = counts.len() >= MAX_CATEGORIES;
                        match counts.get_mut(value) {
                            Some(count) => *count += 1,
                            None if full => *others += 1,
                            None => {
                                counts.insert(value.to_string(), 1);
                            }
                        }
                    }
                }
            }
        }
        for ((column, measure), slot) in
            trip_columns.iter().zip(TRIP_COLUMNS.iter().map(|c| c.2)).zip(&mut stats.measures)
        {
            if let Some(v) = column.and_then(|c| number(row[FIRST_LABEL + c])) {
                slot.1 += 1;
                slot.0 += match measure {
                    TripMeasure::ShareBelow(limit) => f64::from(u8::from(v < limit)),
                    TripMeasure::ShareAbove(limit) => f64::from(u8::from(v > limit)),
                    TripMeasure::Mean => v,
                };
            }
        }
        if trip < coloured
            && let (Some(unix), Some(altitude)) = (unix, sun_altitude.and_then(|c| number(row[FIRST_LABEL + c])))
        {
            let minute = (unix.rem_euclid(86_400.0) / 60.0) as usize % 1440;
            let slot = &mut findings.sun_minutes[trip][minute];
            slot.0 += altitude;
            slot.1 += 1;
        }
        if kind == Some("image") {
            for ((extreme, leaders), (column, when)) in
                EXTREMES.iter().zip(&mut findings.extremes).zip(&extreme_columns)
            {
                let Some(value) = column.and_then(|c| number(row[FIRST_LABEL + c])) else { continue };
                if extreme.above.is_some_and(|above| value <= above) {
                    continue;
                }
                if let Some((_, wanted)) = extreme.when
                    && when.and_then(|c| number(row[FIRST_LABEL + c])) != Some(wanted)
                {
                    continue;
                }
                leaders.offer(extreme.highest, Candidate { value, frame_id, trip, unix_time: unix.unwrap_or(0.0) });
            }
        }
        Ok(())
    })?;
    for tally in &mut labels {
        if let Tally::Numbers(d) = &mut tally.tally {
            d.finish();
        }
    }
    findings.trips = trips;
    findings.labels = labels;
    Ok(findings)
}

/// The histogram a label's distribution is drawn with: over the declared domain, else over
/// the values (their central 99 % where a few outliers would squash the rest into one bar);
/// bins of a 1/2/5 width, whole for integer labels.
fn histogram_of(label: &Label, d: &Distribution) -> Option<Histogram> {
    let (min, max) = (d.min()?, d.max()?);
    let whole = label.ty == LabelType::Integer;
    let (low, high) = match label.shown.domain {
        Some((low, high)) => (low.min(min), high.max(max)),
        None => {
            let (p_low, p_high) = (d.quantile(0.005)?.value, d.quantile(0.995)?.value);
            let (low, high) =
                if (max - min) > 4.0 * (p_high - p_low) && p_high > p_low { (p_low, p_high) } else { (min, max) };
            let ticks = Ticks::covering(low, high, 5, whole);
            (ticks.first, ticks.last())
        }
    };
    let mut width = nice_step((high - low) / BINS);
    if whole {
        width = width.max(1.0).round();
    }
    let first = (low / width + 1e-9).floor() * width;
    // Whole bins hold one value each from `first`: the largest needs a bin of its own.
    let bins = if whole {
        ((high - first) / width).floor() as usize + 1
    } else {
        (((high - first) / width - 1e-9).ceil() as usize).max(1)
    };
    Some(d.histogram(first, width, bins))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::Shown;

    #[test]
    fn angles_average_as_directions() {
        let of = |angles: &[f64]| {
            let mut c = Circular::default();
            angles.iter().for_each(|&a| c.add(a));
            c
        };
        // North either side: north, not south (the arithmetic mean says 180).
        let north = of(&[350.0, 10.0]);
        assert!(north.mean().unwrap().min(360.0 - north.mean().unwrap()) < 1e-9, "{:?}", north.mean());
        assert!((of(&[80.0, 100.0]).mean().unwrap() - 90.0).abs() < 1e-9);
        assert_eq!(of(&[0.0, 180.0]).mean(), None, "opposite directions cancel");
        assert!(of(&[42.0, 42.0, 42.0]).std_dev().unwrap() < 1e-6);
        assert!((of(&[350.0, 10.0]).std_dev().unwrap() - 10.0).abs() < 0.1, "about the angles' spread");
        assert_eq!(of(&[]).mean(), None);
        assert_eq!(of(&[f64::NAN]).mean(), None, "not-finite values are not angles");
    }

    fn label(ty: LabelType, domain: Option<(f64, f64)>) -> Label {
        Label { name: "x", ty, shown: Shown { title: None, unit: None, domain, circular: false }, since: 0 }
    }

    #[test]
    fn histograms_span_the_domain_or_the_values() {
        let mut d = Distribution::default();
        for v in 0..=80 {
            d.add(f64::from(v) - 30.0);
        }
        let h = histogram_of(&label(LabelType::Real, Some((-90.0, 90.0))), &d).unwrap();
        assert_eq!((h.low, h.width, h.counts.len()), (-90.0, 5.0, 36));
        let h = histogram_of(&label(LabelType::Real, None), &d).unwrap();
        assert!(h.low <= -30.0 && h.high() >= 50.0 && h.high() <= 60.0, "{h:?}");
        assert_eq!(h.counts.iter().sum::<u64>(), 81);
        // Outliers: the central values get the bins, the outliers are counted outside.
        let mut skewed = Distribution::default();
        for i in 0..10_000 {
            skewed.add(f64::from(i % 100) / 10.0);
        }
        skewed.add(1e6);
        let h = histogram_of(&label(LabelType::Real, None), &skewed).unwrap();
        assert!(h.high() <= 20.0 && h.above == 1, "{h:?}");
        // Integer labels get whole bins.
        let mut counts = Distribution::default();
        for v in [0.0, 1.0, 2.0, 3.0] {
            counts.add(v);
        }
        let h = histogram_of(&label(LabelType::Integer, None), &counts).unwrap();
        assert_eq!((h.low, h.width, h.counts.as_slice()), (0.0, 1.0, [1, 1, 1, 1].as_slice()));
        assert_eq!(h.counts.iter().sum::<u64>(), 4);
    }
}
