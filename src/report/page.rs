//! The report's HTML: sections of charts, the label summary and per-trip tables, the
//! thumbnails, a JSON copy of the summary for scripts, and a little script that sorts the
//! tables and measures the page's layout (read by the browser test). A Content Security
//! Policy forbids every load but `data:` images: the file is self-contained by construction.

use std::fmt::Write;
use std::path::Path;

use chrono::{DateTime, Utc};

use super::distribution::Distribution;
use super::extremes::{Candidate, EXTREMES, thumbnail};
use super::svg::{self, Entry, PointGroup, Series, escape};
use super::ticks::{format_value, thousands};
use super::{Findings, LabelTally, ReportRequest, SHOWN_CATEGORIES, SHOWN_TRIPS, TRIP_COLUMNS, Tally, histogram_of};
use crate::catalogue::{CatalogueReader, Readiness, StageStatus};
use crate::contract::{LabelType, ValueRef};
use crate::limits::InputLimits;
use crate::stage::tables;

/// The quantiles of the summary table.
const QUANTILES: [(f64, &str); 5] = [(0.05, "p5"), (0.25, "p25"), (0.5, "median"), (0.75, "p75"), (0.95, "p95")];
/// A sun curve breaks where a trip has no frame for this many minutes.
const SUN_GAP_MIN: usize = 10;

/// A frame at an extreme, with its file and thumbnail (or why there is none).
pub struct Thumbnail {
    pub candidate: Candidate,
    pub path: Option<String>,
    pub picture: Result<String, String>,
}

/// Thumbnails of every extreme's frames, in [`EXTREMES`] order.
pub fn thumbnails(
    reader: &mut CatalogueReader,
    findings: &Findings,
    limits: &InputLimits,
) -> anyhow::Result<Vec<Vec<Thumbnail>>> {
    let ids: Vec<String> =
        findings.extremes.iter().flat_map(|l| l.best.iter().map(|c| c.frame_id.to_string())).collect();
    let mut paths = std::collections::HashMap::new();
    if !ids.is_empty() {
        let sql = format!("SELECT frame_id, path FROM frames WHERE frame_id IN ({})", ids.join(", "));
        reader.for_each_row(&sql, |row| {
            if let (ValueRef::Integer(id), ValueRef::Text(path)) = (row[0], row[1]) {
                paths.insert(id, String::from_utf8_lossy(path).into_owned());
            }
            Ok::<_, anyhow::Error>(())
        })?;
    }
    let mut made = std::collections::HashMap::new();
    Ok(findings
        .extremes
        .iter()
        .map(|leaders| {
            leaders
                .best
                .iter()
                .map(|candidate| {
                    let path = paths.get(&candidate.frame_id).cloned();
                    // One frame can lead several extremes: decode it once.
                    let picture = made
                        .entry(candidate.frame_id)
                        .or_insert_with(|| match &path {
                            Some(path) => thumbnail(Path::new(path), limits),
                            None => Err("the frame has no file path in the catalogue".to_string()),
                        })
                        .clone();
                    Thumbnail { candidate: candidate.clone(), path, picture }
                })
                .collect()
        })
        .collect())
}

/// One stage's coverage in words: its counts, or why nothing runs it and what would, and
/// the frames it does not apply to.
fn coverage_text(s: &StageStatus) -> String {
    let mut text = match &s.setup {
        Some(setup) if s.readiness != Readiness::Ready => format!(
            "{}: {} done, {} failed, {} {} ({setup})",
            s.stage,
            thousands(s.done as i64),
            thousands(s.failed as i64),
            thousands(s.idle as i64),
            s.readiness.as_text(),
        ),
        _ => format!(
            "{}: {} done, {} pending, {} failed",
            s.stage,
            thousands(s.done as i64),
            thousands(s.pending as i64),
            thousands(s.failed as i64)
        ),
    };
    if s.other_kinds > 0 {
        text.push_str(&format!(", {} of other kinds ({} only)", thousands(s.other_kinds as i64), s.kinds.join(", ")));
    }
    text
}

fn utc(unix: f64) -> String {
    DateTime::<Utc>::from_timestamp(unix.floor() as i64, 0)
        .map(|t| t.format("%Y-%m-%d %H:%M:%S").to_string())
        .unwrap_or_else(|| format!("{unix}"))
}

fn duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// A `file://` link to a frame's file.
fn file_link(path: &str) -> Option<String> {
    url::Url::from_file_path(path).ok().map(|u| u.to_string())
}

struct Page<'a> {
    request: &'a ReportRequest,
    findings: &'a Findings,
    charts: usize,
}

impl Page<'_> {
    fn figure(&mut self, out: &mut String, picture: String, caption: &str) {
        self.charts += 1;
        let _ = writeln!(out, "<figure>{picture}<figcaption>{}</figcaption></figure>", escape(caption));
    }

    fn why_empty(&self, stage: &str) -> String {
        let status = self.request.stages.iter().find(|s| s.stage == stage);
        // Short: it is drawn inside the chart (the coverage caption says what would set it up).
        if let Some(StageStatus { setup: Some(_), readiness, .. }) = status {
            return format!("no values: the {stage} stage is {} (see the coverage)", readiness.as_text());
        }
        if self.request.known_stages.iter().any(|s| s == stage) {
            format!("no values yet: run `drivemeta run --stages {stage}`")
        } else {
            format!("no values: the {stage} stage is not in this drivemeta yet")
        }
    }

    /// The trips that get a colour, and the legend entries (the others grouped in grey).
    fn trip_legend(&self) -> Vec<Entry> {
        let trips = &self.findings.trips;
        let coloured = self.findings.coloured;
        let mut entries: Vec<Entry> = trips
            .iter()
            .take(coloured)
            .zip(svg::PALETTE)
            .map(|((name, _), colour)| Entry { name: name.clone(), colour })
            .collect();
        if trips.len() > coloured {
            let others = trips.len() - coloured;
            entries.push(Entry {
                name: format!("{others} other trip{}", if others == 1 { "" } else { "s" }),
                colour: svg::OTHERS,
            });
        }
        entries
    }

    fn overview(&mut self, out: &mut String) {
        let findings = self.findings;
        out.push_str("<section id=\"overview\"><h2>Overview</h2><div class=\"grid\">\n");
        let stages = &self.request.stages;
        let coverage = if stages.is_empty() {
            svg::empty("Coverage per stage", "no stages")
        } else {
            let rows: Vec<(String, Vec<u64>)> = stages
                .iter()
                .map(|s| {
                    let idle = |readiness| if s.readiness == readiness { s.idle } else { 0 };
                    let parts = [s.done, s.pending, s.failed];
                    let idle = [idle(Readiness::NotConfigured), idle(Readiness::NotRequested)];
                    (s.stage.clone(), parts.into_iter().chain(idle).chain([s.other_kinds]).collect())
                })
                .collect();
            svg::stacked_bars(
                "Coverage per stage",
                &rows,
                &[
                    ("done", "#009E73"),
                    ("pending", "#E69F00"),
                    ("failed", "#D55E00"),
                    ("not configured", "#8C8C8C"),
                    ("not asked for", "#B4B4B4"),
                    ("of other kinds", "#E4E4E4"),
                ],
            )
        };
        let caption: Vec<String> = stages.iter().map(coverage_text).collect();
        self.figure(out, coverage, &caption.join("; "));

        let trips: Vec<(String, u64)> = findings.trips.iter().map(|(t, s)| (t.clone(), s.frames)).collect();
        let shown = trips.len().min(SHOWN_TRIPS);
        let picture = if trips.is_empty() {
            svg::empty("Frames per trip", "no frames: ingest a manifest or a dataset folder")
        } else {
            svg::named_bars("Frames per trip", "frames", &trips[..shown], "#009E73", false)
        };
        let caption = if shown < trips.len() {
            format!("the {shown} largest of {} trips; every trip is in the table below", trips.len())
        } else {
            format!("{} trips", trips.len())
        };
        self.figure(out, picture, &caption);

        let hours: Vec<(String, u64)> =
            findings.hours.iter().enumerate().map(|(h, n)| (format!("{h:02}"), *n)).collect();
        let picture = if findings.frames == 0 {
            svg::empty("Frames per hour of day", "no frames")
        } else {
            svg::bars("Frames per hour of day (UTC)", "hour of day, UTC", &hours)
        };
        self.figure(out, picture, "frames by the UTC hour they were captured in");

        let legend = self.trip_legend();
        let coloured = findings.coloured;
        // Grey first, so that the coloured trips are drawn over the others.
        let mut groups = vec![PointGroup { name: "other trips".into(), colour: svg::OTHERS, points: Vec::new() }];
        for (i, points) in findings.map.iter().enumerate() {
            if i < coloured {
                groups.push(PointGroup {
                    name: findings.trips[i].0.clone(),
                    colour: svg::PALETTE[i],
                    points: points.clone(),
                });
            } else {
                groups[0].points.extend_from_slice(points);
            }
        }
        let picture = if findings.map_points == 0 {
            svg::empty("Frame positions", "no positioned frames")
        } else {
            svg::map("Frame positions", &groups, &legend)
        };
        let stride = findings.map_stride;
        let sampled = if stride > 1 { format!(" (one frame id in {stride})") } else { String::new() };
        let caption = format!(
            "{} of {} frames drawn{sampled}, the {} largest trips in colour",
            thousands(findings.map_points as i64),
            thousands(findings.frames as i64),
            coloured
        );
        self.figure(out, picture, &caption);

        let series: Vec<Series> = findings
            .sun_minutes
            .iter()
            .enumerate()
            .map(|(i, minutes)| {
                let mut runs: Vec<Vec<(f64, f64)>> = Vec::new();
                let mut last: Option<usize> = None;
                for (minute, &(sum, n)) in minutes.iter().enumerate() {
                    if n == 0 {
                        continue;
                    }
                    let point = (minute as f64 / 60.0, sum / f64::from(n));
                    match (last, runs.last_mut()) {
                        (Some(previous), Some(run)) if minute - previous <= SUN_GAP_MIN => run.push(point),
                        _ => runs.push(vec![point]),
                    }
                    last = Some(minute);
                }
                Series { name: findings.trips[i].0.clone(), colour: svg::PALETTE[i], runs }
            })
            .filter(|s| !s.runs.is_empty())
            .collect();
        let picture = if series.is_empty() {
            svg::empty("Sun altitude over the day", &self.why_empty("sun"))
        } else {
            let entries: Vec<Entry> = series.iter().map(|s| Entry { name: s.name.clone(), colour: s.colour }).collect();
            svg::lines(
                "Sun altitude over the day of each trip",
                ("time of day, UTC (hours)", (0.0, 24.0)),
                ("sun altitude (deg)", (-90.0, 90.0)),
                &series,
                &entries,
            )
        };
        self.figure(out, picture, &format!("the {} largest trips, each minute's mean", series.len()));
        out.push_str("</div></section>\n");
    }

    fn summary_table(&self, out: &mut String) {
        out.push_str("<section id=\"labels\"><h2>Labels</h2>\n<table class=\"sortable summary\"><thead><tr>");
        for header in ["label", "stage", "frames with a value", "missing %", "mean", "std", "min"]
            .into_iter()
            .chain(QUANTILES.iter().map(|q| q.1))
            .chain(["max"])
        {
            let _ = write!(out, "<th>{header}</th>");
        }
        out.push_str("</tr></thead><tbody>\n");
        let frames = self.findings.frames;
        // The coarsest precision of a quantile shown as approximate.
        let mut inexact: Option<f64> = None;
        for label in &self.findings.labels {
            let values = label.tally.values();
            let stage = self.request.stages.iter().find(|s| s.stage == label.stage);
            // Of the frames the stage annotates: a LiDAR sweep is not missing a camera label.
            let frames = stage.map_or(frames, |s| {
                s.kinds.iter().map(|kind| self.findings.frames_by_kind.get(kind).copied().unwrap_or(0)).sum()
            });
            let missing = if frames == 0 { 0.0 } else { 100.0 * (frames - values.min(frames)) as f64 / frames as f64 };
            let status = stage.map(coverage_text).unwrap_or_default();
            let _ = write!(
                out,
                "<tr id=\"label-{name}\"><td><a href=\"#chart-{name}\">{name}</a></td><td>{stage}</td>{count}<td data-sort=\"{missing}\" title=\"{status}\">{shown}</td>",
                name = escape(label.label.name),
                stage = label.stage,
                count = number_cell(values as f64),
                shown = format_value(missing),
                status = escape(&status),
            );
            match &label.tally {
                Tally::Numbers(d) => {
                    // Angles: their circular mean and spread, marked.
                    match &label.circular {
                        Some(circular) => {
                            out.push_str(&circular_cell(circular.mean()));
                            out.push_str(&circular_cell(circular.std_dev()));
                        }
                        None => {
                            out.push_str(&cell(d.mean()));
                            out.push_str(&cell(d.std_dev()));
                        }
                    }
                    out.push_str(&cell(d.min()));
                    for (q, _) in QUANTILES {
                        match d.quantile(q) {
                            Some(found) => {
                                if !found.exact {
                                    inexact = Some(inexact.unwrap_or(0.0).max(d.relative_precision()));
                                }
                                let mark = if found.exact { "" } else { "\u{2248}" };
                                let _ = write!(
                                    out,
                                    "<td data-sort=\"{}\">{mark}{}</td>",
                                    found.value,
                                    format_value(found.value)
                                );
                            }
                            None => out.push_str(&cell(None)),
                        }
                    }
                    out.push_str(&cell(d.max()));
                }
                Tally::Flags { yes, no } => {
                    let share = (yes + no > 0).then(|| 100.0 * *yes as f64 / (yes + no) as f64);
                    let _ = write!(
                        out,
                        "<td colspan=\"9\">{}</td>",
                        share
                            .map(|s| format!(
                                "{} % true ({} of {})",
                                format_value(s),
                                thousands(*yes as i64),
                                thousands((yes + no) as i64)
                            ))
                            .unwrap_or_default()
                    );
                }
                Tally::Texts { counts, others } => {
                    let distinct =
                        if *others > 0 { format!("over {}", counts.len()) } else { counts.len().to_string() };
                    let common = ranked(counts)
                        .first()
                        .map(|(v, n)| format!("; most common {} ({})", escape(v), thousands(*n as i64)))
                        .unwrap_or_default();
                    let _ = write!(out, "<td colspan=\"9\">{distinct} distinct values{common}</td>");
                }
            }
            out.push_str("</tr>\n");
        }
        out.push_str("</tbody></table>\n<p class=\"note\">Missing: of the frames of the kinds the label's stage annotates, those without a value (hover for the stage's coverage; a stage's own notes say why a value is NULL). Count, mean, std (population), min and max are exact. Quantiles are nearest-rank");
        match inexact {
            Some(precision) => {
                let _ = write!(
                    out,
                    "; those marked \u{2248} are within {} % of the exact value (more values than the report keeps one by one; see docs/cli.md, report)",
                    format_value(100.0 * precision)
                );
            }
            None => out.push_str(", all exact here"),
        }
        out.push_str(".</p></section>\n");
    }

    fn stage_sections(&mut self, out: &mut String) {
        let findings = self.findings;
        for table in tables() {
            let labels: Vec<&LabelTally> = findings.labels.iter().filter(|l| l.stage == table.name).collect();
            if labels.is_empty() {
                continue;
            }
            let _ = writeln!(out, "<section id=\"stage-{0}\"><h2>Stage {0}</h2><div class=\"grid\">", table.name);
            for label in labels {
                let (picture, caption) = self.label_chart(label);
                let _ = write!(out, "<div id=\"chart-{}\" class=\"anchor\"></div>", escape(label.label.name));
                self.figure(out, picture, &caption);
            }
            out.push_str("</div></section>\n");
        }
    }

    fn label_chart(&self, label: &LabelTally) -> (String, String) {
        let shown = label.label.shown;
        let name = label.label.name;
        let title = shown.title.unwrap_or(name);
        let unit = shown.unit.unwrap_or(name);
        let frames = self.findings.frames;
        let values = label.tally.values();
        let caption =
            format!("{name}: {} of {} frames have a value", thousands(values as i64), thousands(frames as i64));
        if values == 0 {
            return (svg::empty(title, &self.why_empty(label.stage)), caption);
        }
        let heading = format!("{title} ({} frames)", thousands(values as i64));
        match &label.tally {
            Tally::Numbers(d) => match histogram_of(&label.label, d) {
                Some(h) => {
                    let outside = h.below + h.above;
                    let caption = if outside > 0 {
                        format!(
                            "{caption}; {} outside the axis (from {} to {}) not drawn",
                            thousands(outside as i64),
                            format_value(d.min().unwrap_or(0.0)),
                            format_value(d.max().unwrap_or(0.0))
                        )
                    } else {
                        caption
                    };
                    let whole = label.label.ty == LabelType::Integer;
                    (svg::histogram(&heading, unit, &h, whole, shown.domain.is_some()), caption)
                }
                None => (svg::empty(title, "only values that are not finite"), caption),
            },
            Tally::Flags { yes, no } => {
                let rows = vec![("true".to_string(), *yes), ("false".to_string(), *no)];
                (svg::named_bars(&heading, "frames", &rows, "#0072B2", true), caption)
            }
            Tally::Texts { counts, others } => {
                let mut rows: Vec<(String, u64)> = ranked(counts).into_iter().map(|(v, n)| (v.clone(), n)).collect();
                let rest: u64 = rows.iter().skip(SHOWN_CATEGORIES).map(|r| r.1).sum::<u64>() + others;
                rows.truncate(SHOWN_CATEGORIES);
                if rest > 0 {
                    rows.push(("(all other values)".into(), rest));
                }
                (svg::named_bars(&heading, "frames", &rows, "#0072B2", true), caption)
            }
        }
    }

    fn extremes(&self, out: &mut String, thumbnails: &[Vec<Thumbnail>]) {
        out.push_str("<section id=\"extremes\"><h2>Camera frames at the extremes</h2>\n");
        for (extreme, frames) in EXTREMES.iter().zip(thumbnails) {
            let _ = write!(out, "<h3>{} <small>({})</small></h3>", escape(extreme.title), escape(extreme.label));
            if frames.is_empty() {
                out.push_str("<p class=\"note\">No camera frame has this label yet.</p>\n");
                continue;
            }
            out.push_str("<div class=\"thumbs\">");
            for frame in frames {
                let c = &frame.candidate;
                let trip = self.findings.trips.get(c.trip).map(|t| t.0.as_str()).unwrap_or_default();
                let picture = match &frame.picture {
                    Ok(url) => format!("<img src=\"{url}\" alt=\"frame {}\">", c.frame_id),
                    Err(why) => format!("<div class=\"missing\">no picture: {}</div>", escape(why)),
                };
                let link = match frame.path.as_deref() {
                    Some(path) => match file_link(path) {
                        Some(href) => {
                            format!("<a href=\"{}\" title=\"{}\">open the file</a>", escape(&href), escape(path))
                        }
                        None => format!("<span title=\"{0}\">{0}</span>", escape(path)),
                    },
                    None => String::new(),
                };
                let _ = write!(
                    out,
                    "<figure class=\"thumb\">{picture}<figcaption><b>{}</b> = {}<br>frame {} of {}<br>{} UTC<br>{link}</figcaption></figure>",
                    escape(extreme.label),
                    format_value(c.value),
                    c.frame_id,
                    escape(trip),
                    utc(c.unix_time)
                );
            }
            out.push_str("</div>\n");
        }
        out.push_str("</section>\n");
    }

    fn trip_table(&self, out: &mut String) {
        out.push_str("<section id=\"trips\"><h2>Trips</h2><p class=\"note\">Click a heading to sort.</p>\n<table class=\"sortable trips\"><thead><tr>");
        for header in ["trip", "frames", "camera", "LiDAR", "start (UTC)", "duration"]
            .into_iter()
            .chain(TRIP_COLUMNS.iter().map(|c| c.0))
        {
            let _ = write!(out, "<th>{}</th>", escape(header));
        }
        out.push_str("</tr></thead><tbody>\n");
        for (trip, stats) in &self.findings.trips {
            let _ = write!(out, "<tr><td>{}</td>", escape(trip));
            for count in [stats.frames, stats.images, stats.sweeps] {
                out.push_str(&number_cell(count as f64));
            }
            if stats.first.is_finite() {
                let _ = write!(
                    out,
                    "<td data-sort=\"{}\">{}</td><td data-sort=\"{}\">{}</td>",
                    stats.first,
                    utc(stats.first),
                    stats.last - stats.first,
                    duration(stats.last - stats.first)
                );
            } else {
                out.push_str(&cell(None));
                out.push_str(&cell(None));
            }
            for ((_, _, measure), (sum, n)) in TRIP_COLUMNS.iter().zip(&stats.measures) {
                let value = (*n > 0).then(|| match measure {
                    super::TripMeasure::Mean => sum / *n as f64,
                    _ => 100.0 * sum / *n as f64,
                });
                out.push_str(&cell(value));
            }
            out.push_str("</tr>\n");
        }
        out.push_str("</tbody></table></section>\n");
    }
}

/// A text label's values, the most frequent first (then by value).
fn ranked(counts: &std::collections::HashMap<String, u64>) -> Vec<(&String, u64)> {
    let mut values: Vec<(&String, u64)> = counts.iter().map(|(v, n)| (v, *n)).collect();
    values.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(b.0)));
    values
}

/// A numeric table cell: sorted by its exact value, shown rounded; empty where `None`.
fn cell(value: Option<f64>) -> String {
    match value {
        Some(v) => number_cell(v),
        None => "<td data-sort=\"\" class=\"none\">\u{2013}</td>".to_string(),
    }
}

/// A circular mean or spread (angles): marked as such.
fn circular_cell(value: Option<f64>) -> String {
    match value {
        Some(v) => format!(
            "<td data-sort=\"{v}\" title=\"circular: the mean direction of the angles, and their spread\">{}\u{00b0}</td>",
            format_value(v)
        ),
        None => cell(None),
    }
}

fn number_cell(value: f64) -> String {
    format!("<td data-sort=\"{value}\">{}</td>", format_value(value))
}

/// The summary as JSON, for scripts that read the report (full precision).
fn summary_json(findings: &Findings) -> String {
    let labels: serde_json::Map<String, serde_json::Value> = findings
        .labels
        .iter()
        .map(|label| {
            let mut entry = serde_json::json!({ "stage": label.stage, "values": label.tally.values() });
            match &label.tally {
                Tally::Numbers(d) => {
                    numbers_json(&mut entry, d);
                    if let Some(circular) = &label.circular {
                        let number = |v: Option<f64>| v.map_or(serde_json::Value::Null, serde_json::Value::from);
                        entry["mean"] = number(circular.mean());
                        entry["std"] = number(circular.std_dev());
                        entry["circular"] = true.into();
                    }
                }
                Tally::Flags { yes, no } => {
                    entry["true"] = (*yes).into();
                    entry["false"] = (*no).into();
                }
                Tally::Texts { counts, others } => {
                    entry["distinct"] = counts.len().into();
                    entry["others"] = (*others).into();
                }
            }
            (label.label.name.to_string(), entry)
        })
        .collect();
    let trips: Vec<serde_json::Value> =
        findings.trips.iter().map(|(trip, s)| serde_json::json!({ "trip_id": trip, "frames": s.frames })).collect();
    let json = serde_json::json!({ "frames": findings.frames, "trips": trips, "labels": labels });
    // `</` cannot end the script element early.
    json.to_string().replace("</", "<\\/")
}

fn numbers_json(entry: &mut serde_json::Value, d: &Distribution) {
    let number = |v: Option<f64>| v.map_or(serde_json::Value::Null, serde_json::Value::from);
    entry["mean"] = number(d.mean());
    entry["std"] = number(d.std_dev());
    entry["min"] = number(d.min());
    entry["max"] = number(d.max());
    for (q, name) in QUANTILES {
        let found = d.quantile(q);
        entry[name] = number(found.map(|found| found.value));
        entry[format!("{name}_exact")] = found.map(|found| found.exact).into();
    }
    entry["not_finite"] = d.not_finite().into();
}

/// The whole page and how many charts it holds.
pub fn render(request: &ReportRequest, findings: &Findings, thumbnails: &[Vec<Thumbnail>]) -> (String, usize) {
    let mut page = Page { request, findings, charts: 0 };
    let mut body = String::new();
    page.overview(&mut body);
    page.summary_table(&mut body);
    page.stage_sections(&mut body);
    page.extremes(&mut body, thumbnails);
    page.trip_table(&mut body);
    let scope =
        if request.trips.is_empty() { "all trips".to_string() } else { format!("trips {}", request.trips.join(", ")) };
    let catalogue = request.catalogue.to_string();
    let stage_links: String = tables()
        .filter(|t| findings.labels.iter().any(|l| l.stage == t.name))
        .map(|t| format!(" <a href=\"#stage-{0}\">{0}</a>", t.name))
        .collect();
    let html = format!(
        r##"<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>drivemeta report</title>
<style>
body {{ font-family: sans-serif; margin: 24px; color: #222; }}
nav a {{ margin-right: 10px; }}
.grid {{ display: grid; grid-template-columns: repeat(auto-fill, minmax(600px, 1fr)); gap: 16px; align-items: start; }}
figure {{ margin: 0; border: 1px solid #ddd; padding: 8px; background: #fff; }}
svg.chart {{ max-width: 100%; height: auto; display: block; }}
figcaption, .note {{ font-size: 12px; color: #555; margin-top: 4px; }}
table {{ border-collapse: collapse; font-size: 12px; margin: 8px 0; }}
th, td {{ border: 1px solid #ddd; padding: 3px 6px; text-align: right; }}
th {{ background: #f4f4f4; cursor: pointer; position: sticky; top: 0; }}
td:first-child, th:first-child {{ text-align: left; }}
td.none {{ color: #999; }}
.thumbs {{ display: flex; flex-wrap: wrap; gap: 12px; }}
figure.thumb {{ max-width: 336px; }}
figure.thumb img {{ display: block; max-width: 100%; }}
.missing {{ width: 300px; min-height: 120px; padding: 10px; background: #f4f4f4; color: #555; font-size: 12px; overflow-wrap: anywhere; }}
.anchor {{ display: none; }}
</style></head>
<body>
<header><h1>drivemeta report</h1>
<p>Catalogue <code>{catalogue}</code>, {scope}: {frames} frames in {trips} trips. Generated {now} by drivemeta {version}.</p>
<nav><a href="#overview">overview</a> <a href="#labels">labels</a>{stage_links} <a href="#extremes">extremes</a> <a href="#trips">trips</a></nav></header>
{body}<script type="application/json" id="drivemeta-summary">{json}</script>
<script>
// Sort a table by a clicked heading (numbers by their exact value, empty cells last).
for (const table of document.querySelectorAll('table.sortable')) {{
  table.querySelectorAll('th').forEach((th, column) => th.addEventListener('click', () => {{
    const body = table.tBodies[0];
    const down = th.dataset.order !== 'down';
    th.dataset.order = down ? 'down' : 'up';
    const key = row => {{ const c = row.cells[column]; return c && c.dataset.sort !== undefined ? c.dataset.sort : (c ? c.textContent : ''); }};
    const rows = [...body.rows].sort((a, b) => {{
      const x = key(a), y = key(b);
      if (x === '' || y === '') return (x === '') - (y === '');
      const nx = Number(x), ny = Number(y);
      const order = !isNaN(nx) && !isNaN(ny) ? nx - ny : x.localeCompare(y);
      return down ? -order : order;
    }});
    rows.forEach(r => body.appendChild(r));
  }}));
}}
// The page's layout, measured (drivemeta's browser test reads it): texts of a chart that
// overlap or leave it, map points outside the map, pictures that did not render, loads.
window.addEventListener('load', () => {{
  const charts = [...document.querySelectorAll('svg.chart')];
  const overlaps = [], outside = [];
  let blank = 0, offMap = 0;
  const inside = (a, b) => a.left >= b.left - 0.5 && a.right <= b.right + 0.5 && a.top >= b.top - 0.5 && a.bottom <= b.bottom + 0.5;
  for (const chart of charts) {{
    const box = chart.getBoundingClientRect();
    if (box.width === 0 || box.height === 0) blank++;
    const texts = [...chart.querySelectorAll('text')];
    const boxes = texts.map(t => t.getBoundingClientRect());
    const name = chart.getAttribute('aria-label');
    boxes.forEach((a, i) => {{
      if (!inside(a, box)) outside.push(name + ': ' + texts[i].textContent);
      for (let j = i + 1; j < boxes.length; j++) {{
        const b = boxes[j];
        if (a.left < b.right - 0.5 && b.left < a.right - 0.5 && a.top < b.bottom - 0.5 && b.top < a.bottom - 0.5)
          overlaps.push(name + ': ' + texts[i].textContent + ' / ' + texts[j].textContent);
      }}
    }});
    const frame = chart.querySelector('rect.frame');
    if (frame) {{
      const f = frame.getBoundingClientRect();
      for (const c of chart.querySelectorAll('circle')) if (!inside(c.getBoundingClientRect(), f)) offMap++;
    }}
  }}
  const images = [...document.images];
  document.body.dataset.layout = JSON.stringify({{
    charts: charts.length, blank, overlaps, outside, offMap,
    images: images.length, rendered: images.filter(i => i.complete && i.naturalWidth > 0).length,
    tooltips: document.querySelectorAll('svg.chart title').length,
    loads: performance.getEntriesByType('resource').length,
  }});
}});
</script>
</body></html>
"##,
        catalogue = escape(&catalogue),
        scope = escape(&scope),
        frames = thousands(findings.frames as i64),
        trips = thousands(findings.trips.len() as i64),
        now = Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
        version = env!("CARGO_PKG_VERSION"),
        json = summary_json(findings),
    );
    (html, page.charts)
}
