//! The visual report: `index.html` with one SVG picture per panel: the distribution of every
//! label (like the Pit30M paper's label density plots), stage coverage, frames per trip and
//! per hour of day, the sun's altitude over each trip's day, where weather values came from,
//! and a map of frame positions.
//!
//! One streaming pass over `labels` fills every panel (fixed bins, a bounded sample for the
//! map and the sun curves), so the cost grows linearly and memory stays flat with the
//! catalogue. Panels without data say why (which stage to run).

pub mod svg;

use std::collections::HashMap;
use std::path::PathBuf;

use rusqlite::types::ValueRef;

use crate::catalogue::{CatalogueReader, StageStatus};

/// A label's distribution panel.
struct LabelPanel {
    column: &'static str,
    title: &'static str,
    axis: &'static str,
    low: f64,
    high: f64,
    bins: usize,
    /// The stage that fills the column (for the empty-panel message).
    stage: &'static str,
}

const LABEL_PANELS: [LabelPanel; 11] = [
    LabelPanel {
        column: "sun_altitude_deg",
        title: "Sun altitude",
        axis: "degrees above the horizon",
        low: -90.0,
        high: 90.0,
        bins: 36,
        stage: "sun",
    },
    LabelPanel {
        column: "precipitation_mm_h",
        title: "Precipitation",
        axis: "mm per hour",
        low: 0.0,
        high: 10.0,
        bins: 40,
        stage: "weather",
    },
    LabelPanel {
        column: "visibility_km",
        title: "Visibility",
        axis: "km",
        low: 0.0,
        high: 20.0,
        bins: 40,
        stage: "weather",
    },
    LabelPanel {
        column: "uv_index",
        title: "UV index",
        axis: "UV index",
        low: 0.0,
        high: 12.0,
        bins: 24,
        stage: "weather",
    },
    LabelPanel {
        column: "temperature_c",
        title: "Temperature",
        axis: "deg C",
        low: -30.0,
        high: 40.0,
        bins: 35,
        stage: "weather",
    },
    LabelPanel {
        column: "humidity_pct",
        title: "Humidity",
        axis: "percent",
        low: 0.0,
        high: 100.0,
        bins: 25,
        stage: "weather",
    },
    LabelPanel {
        column: "cloud_cover_pct",
        title: "Cloud cover",
        axis: "percent",
        low: 0.0,
        high: 100.0,
        bins: 25,
        stage: "weather",
    },
    LabelPanel {
        column: "wind_speed_m_s",
        title: "Wind speed",
        axis: "m/s",
        low: 0.0,
        high: 25.0,
        bins: 25,
        stage: "weather",
    },
    LabelPanel {
        column: "image_occlusion_pct",
        title: "Image occlusion",
        axis: "percent of pixels on dynamic objects",
        low: 0.0,
        high: 100.0,
        bins: 25,
        stage: "image",
    },
    LabelPanel {
        column: "lidar_occlusion_pct",
        title: "LiDAR occlusion",
        axis: "percent of points on dynamic objects",
        low: 0.0,
        high: 100.0,
        bins: 25,
        stage: "lidar",
    },
    LabelPanel {
        column: "construction_pct",
        title: "Construction",
        axis: "percent of pixels on construction elements",
        low: 0.0,
        high: 100.0,
        bins: 25,
        stage: "image",
    },
];

const MAP_POINTS: u64 = 20_000;
const SUN_TRIPS: usize = 8;
/// Seconds between kept points of a trip's sun curve.
const SUN_STEP_S: f64 = 60.0;

#[derive(Debug, Clone)]
pub struct ReportRequest {
    pub catalogue: PathBuf,
    pub out: PathBuf,
    pub trips: Vec<String>,
    /// Stage coverage, computed by the caller (it knows the stages and their configuration).
    pub stages: Vec<StageStatus>,
    /// Stages this drivemeta has (an empty panel says whether to run one or wait for it).
    pub known_stages: Vec<String>,
}

#[derive(Debug, Clone)]
pub struct ReportSummary {
    pub frames: u64,
    pub panels: usize,
    pub index: PathBuf,
}

struct Accumulator {
    histograms: Vec<Vec<u64>>,
    seen: Vec<u64>,
    trips: HashMap<String, u64>,
    trip_order: Vec<String>,
    hours: [u64; 24],
    weather_sources: HashMap<String, u64>,
    map: Vec<(f64, f64, usize)>,
    sun: Vec<Vec<(f64, f64)>>,
    sun_last: Vec<f64>,
    frames: u64,
}

/// Builds the report. Reads through a read-only connection; blocking (see
/// [`CatalogueReader`]).
pub fn build(request: &ReportRequest) -> anyhow::Result<ReportSummary> {
    let mut reader = CatalogueReader::open(&request.catalogue)?;
    let filter = if request.trips.is_empty() {
        String::new()
    } else {
        let quoted: Vec<String> = request.trips.iter().map(|t| format!("'{}'", t.replace('\'', "''"))).collect();
        format!("WHERE trip_id IN ({})", quoted.join(", "))
    };
    let total = reader.integer(&format!("SELECT count(*) FROM labels {filter}"))?;
    let stride = (total as u64).div_ceil(MAP_POINTS).max(1);
    let columns: Vec<&str> = LABEL_PANELS.iter().map(|p| p.column).collect();
    let sql = format!(
        "SELECT trip_id, unix_time, lat, lon, weather_source, {} FROM labels {filter} ORDER BY frame_id",
        columns.join(", ")
    );
    let mut acc = Accumulator {
        histograms: LABEL_PANELS.iter().map(|p| vec![0; p.bins]).collect(),
        seen: vec![0; LABEL_PANELS.len()],
        trips: HashMap::new(),
        trip_order: Vec::new(),
        hours: [0; 24],
        weather_sources: HashMap::new(),
        map: Vec::new(),
        sun: Vec::new(),
        sun_last: Vec::new(),
        frames: 0,
    };
    reader.for_each_row(&sql, |row| -> anyhow::Result<()> {
        let trip = match row[0] {
            ValueRef::Text(bytes) => std::str::from_utf8(bytes)?,
            _ => "",
        };
        let trip_index = match acc.trips.get_mut(trip) {
            Some(count) => {
                *count += 1;
                acc.trip_order.iter().position(|t| t == trip).unwrap_or(0)
            }
            None => {
                acc.trips.insert(trip.to_string(), 1);
                acc.trip_order.push(trip.to_string());
                acc.trip_order.len() - 1
            }
        };
        let number = |i: usize| -> Option<f64> {
            match row[i] {
                ValueRef::Real(v) => Some(v),
                ValueRef::Integer(v) => Some(v as f64),
                _ => None,
            }
        };
        let unix = number(1).unwrap_or(0.0);
        let hour_of_day = unix.rem_euclid(86_400.0) / 3600.0;
        acc.hours[(hour_of_day as usize).min(23)] += 1;
        if acc.frames.is_multiple_of(stride)
            && let (Some(lat), Some(lon)) = (number(2), number(3))
        {
            acc.map.push((lat, lon, trip_index));
        }
        if let ValueRef::Text(source) = row[4] {
            let source = std::str::from_utf8(source)?;
            *acc.weather_sources.entry(source.to_string()).or_default() += 1;
        }
        for (p, panel) in LABEL_PANELS.iter().enumerate() {
            if let Some(value) = number(5 + p) {
                let position = (value - panel.low) / (panel.high - panel.low) * panel.bins as f64;
                let bin = (position.floor().max(0.0) as usize).min(panel.bins - 1);
                acc.histograms[p][bin] += 1;
                acc.seen[p] += 1;
                if p == 0 && trip_index < SUN_TRIPS {
                    while acc.sun.len() <= trip_index {
                        acc.sun.push(Vec::new());
                        acc.sun_last.push(f64::MIN);
                    }
                    if unix - acc.sun_last[trip_index] >= SUN_STEP_S {
                        acc.sun_last[trip_index] = unix;
                        acc.sun[trip_index].push((hour_of_day, value));
                    }
                }
            }
        }
        acc.frames += 1;
        Ok(())
    })?;
    write(request, &acc)
}

fn write(request: &ReportRequest, acc: &Accumulator) -> anyhow::Result<ReportSummary> {
    std::fs::create_dir_all(&request.out)?;
    let mut panels: Vec<(String, String, String)> = Vec::new(); // (file, caption, svg)
    let why_empty = |stage: &str| -> String {
        if request.known_stages.iter().any(|s| s == stage) {
            format!("no values yet: run `drivemeta run --stages {stage}`")
        } else {
            format!("no values: the {stage} stage is not in this drivemeta yet")
        }
    };

    // Coverage per stage.
    let coverage = if request.stages.is_empty() {
        svg::empty("Coverage per stage", "no stages")
    } else {
        let rows: Vec<(String, Vec<u64>)> =
            request.stages.iter().map(|s| (s.stage.clone(), vec![s.done, s.pending, s.failed])).collect();
        svg::stacked_bars(
            "Coverage per stage",
            &rows,
            &[("done", "#009E73"), ("pending", "#E69F00"), ("failed", "#D55E00")],
        )
    };
    let coverage_caption: Vec<String> = request
        .stages
        .iter()
        .map(|s| format!("{}: {} done, {} pending, {} failed", s.stage, s.done, s.pending, s.failed))
        .collect();
    panels.push(("coverage.svg".into(), coverage_caption.join("; "), coverage));

    // Frames per trip (largest first, at most 40) and per hour of day.
    let mut trips: Vec<(String, u64)> = acc.trips.iter().map(|(t, n)| (t.clone(), *n)).collect();
    trips.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    let shown = trips.len().min(40);
    let trips_svg = if trips.is_empty() {
        svg::empty("Frames per trip", "no frames: ingest a manifest or a dataset folder")
    } else {
        svg::bars("Frames per trip", "trip (largest first)", &trips[..shown])
    };
    panels.push(("frames_per_trip.svg".into(), format!("{} trips; the {shown} largest shown", trips.len()), trips_svg));
    let hours: Vec<(String, u64)> = acc.hours.iter().enumerate().map(|(h, n)| (format!("{h:02}"), *n)).collect();
    let hours_svg = if acc.frames == 0 {
        svg::empty("Frames per hour of day", "no frames")
    } else {
        svg::bars("Frames per hour of day (UTC)", "hour of day, UTC", &hours)
    };
    panels.push(("frames_per_hour.svg".into(), "frames by the UTC hour they were captured in".into(), hours_svg));

    // The sun over each trip's day.
    let series: Vec<(String, Vec<(f64, f64)>)> = acc
        .sun
        .iter()
        .enumerate()
        .filter(|(_, points)| !points.is_empty())
        .map(|(i, points)| (acc.trip_order[i].clone(), points.clone()))
        .collect();
    let sun_svg = if series.is_empty() {
        svg::empty("Sun altitude over the day", &why_empty("sun"))
    } else {
        svg::lines(
            "Sun altitude over the day of each trip",
            "time of day, UTC (hours)",
            "sun altitude (deg)",
            (0.0, 24.0),
            (-90.0, 90.0),
            &series,
        )
    };
    panels.push(("sun_over_day.svg".into(), format!("first {} trips, one point a minute", series.len()), sun_svg));

    // Where weather values came from.
    let mut sources: Vec<(String, u64)> = acc.weather_sources.iter().map(|(s, n)| (s.clone(), *n)).collect();
    sources.sort_by_key(|source| std::cmp::Reverse(source.1));
    let sources_svg = if sources.is_empty() {
        svg::empty("Weather sources", &why_empty("weather"))
    } else {
        svg::bars("Where weather values came from", "source", &sources)
    };
    panels.push(("weather_sources.svg".into(), "frames per weather source".into(), sources_svg));

    // Map.
    let legend: Vec<String> = acc.trip_order.iter().take(svg::PALETTE.len()).cloned().collect();
    let map_svg = if acc.map.is_empty() {
        svg::empty("Frame positions", "no positioned frames")
    } else {
        svg::map("Frame positions", &acc.map, &legend)
    };
    panels.push((
        "map.svg".into(),
        format!("{} of {} frames drawn, coloured by trip", acc.map.len(), acc.frames),
        map_svg,
    ));

    // Label distributions.
    for (p, panel) in LABEL_PANELS.iter().enumerate() {
        let file = format!("label_{}.svg", panel.column);
        let picture = if acc.seen[p] == 0 {
            svg::empty(panel.title, &why_empty(panel.stage))
        } else {
            svg::histogram(
                &format!("{} ({} frames)", panel.title, acc.seen[p]),
                panel.axis,
                panel.low,
                panel.high,
                &acc.histograms[p],
            )
        };
        let caption = format!("{}: {} of {} frames have a value", panel.column, acc.seen[p], acc.frames);
        panels.push((file, caption, picture));
    }

    for (file, _, picture) in &panels {
        std::fs::write(request.out.join(file), picture)?;
    }
    let index = request.out.join("index.html");
    std::fs::write(&index, html(request, acc, &panels))?;
    Ok(ReportSummary { frames: acc.frames, panels: panels.len(), index })
}

fn html(request: &ReportRequest, acc: &Accumulator, panels: &[(String, String, String)]) -> String {
    let figures: Vec<String> = panels
        .iter()
        .map(|(file, caption, _)| {
            format!(
                "<figure><img src=\"{file}\" alt=\"{alt}\" width=\"{w}\" height=\"{h}\"><figcaption>{caption}</figcaption></figure>",
                alt = svg::escape(file),
                w = svg::WIDTH,
                h = svg::HEIGHT,
                caption = svg::escape(caption)
            )
        })
        .collect();
    let scope =
        if request.trips.is_empty() { "all trips".to_string() } else { format!("trips {}", request.trips.join(", ")) };
    format!(
        r#"<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>drivemeta report</title>
<style>
body {{ font-family: sans-serif; margin: 24px; color: #222; }}
main {{ display: grid; grid-template-columns: repeat(auto-fill, minmax(580px, 1fr)); gap: 16px; }}
figure {{ margin: 0; border: 1px solid #ddd; padding: 8px; background: #fff; }}
figcaption {{ font-size: 12px; color: #555; margin-top: 4px; }}
</style></head>
<body>
<h1>drivemeta report</h1>
<p>Catalogue <code>{catalogue}</code>, {scope}: {frames} frames in {trips} trips. Generated {now} by drivemeta {version}.</p>
<main>
{figures}
</main>
<script>
// For automated checks: how many pictures the browser actually rendered.
window.addEventListener('load', () => {{
  const images = [...document.images];
  const rendered = images.filter(i => i.complete && i.naturalWidth > 0).length;
  document.title = `drivemeta report: rendered ${{rendered}} of ${{images.length}} pictures`;
}});
</script>
</body></html>
"#,
        catalogue = svg::escape(&request.catalogue.display().to_string()),
        frames = acc.frames,
        trips = acc.trips.len(),
        now = chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
        version = env!("CARGO_PKG_VERSION"),
        figures = figures.join("\n"),
    )
}
