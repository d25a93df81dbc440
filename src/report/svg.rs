//! The report's charts as inline SVG, written by hand (no plotting dependency): histograms,
//! bar charts with names in full, stacked coverage bars, line plots and a map. Inline, so
//! that the browser shows each mark's `<title>` as a tooltip; sized in a viewBox, so that a
//! chart scales with the page and keeps its aspect ratio.
//!
//! Layout is computed from the text it holds (names are measured, not cut to a fixed
//! length), and the report's browser test checks the result: no two texts of a chart
//! overlap, none leaves its chart, no point leaves the map.

use std::fmt::Write;

use super::distribution::Histogram;
use super::ticks::{Ticks, format_value, thousands};

/// Series colours, colour-blind friendly (Okabe-Ito); the trips past them share [`OTHERS`].
pub const PALETTE: [&str; 8] = ["#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#000000", "#F0E442"];
/// The colour of every trip past the palette, drawn under the coloured ones.
pub const OTHERS: &str = "#b8b8b8";

const WIDTH: f64 = 560.0;
const HEIGHT: f64 = 300.0;
const LEFT: f64 = 64.0;
const RIGHT: f64 = 18.0;
const TOP: f64 = 36.0;
const BOTTOM: f64 = 48.0;
/// A name's width in pixels per character at font size 10 (sans-serif, a little generous).
const CHAR_WIDTH: f64 = 6.4;
/// Names longer than this lose their middle to an ellipsis (the full name is the tooltip).
pub const NAME_CHARS: usize = 40;

pub fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// `name` in at most `chars` characters, its middle replaced by an ellipsis: trips often
/// share a prefix (`synthetic-city-...`) and differ at the end.
pub fn fit(name: &str, chars: usize) -> String {
    let count = name.chars().count();
    if count <= chars {
        return name.to_string();
    }
    let keep = chars.saturating_sub(1);
    let head = keep.div_ceil(2);
    let tail = keep - head;
    let start: String = name.chars().take(head).collect();
    let end: String = name.chars().skip(count - tail).collect();
    format!("{start}\u{2026}{end}")
}

fn text_width(text: &str, font_size: f64) -> f64 {
    text.chars().count() as f64 * CHAR_WIDTH * font_size / 10.0
}

fn open(width: f64, height: f64, title: &str) -> String {
    let mut svg = String::new();
    let _ = write!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" class="chart" width="{width:.0}" height="{height:.0}" viewBox="0 0 {width:.0} {height:.0}" font-family="sans-serif" font-size="11" role="img" aria-label="{}">"#,
        escape(title)
    );
    let _ = write!(
        svg,
        r#"<text x="{:.1}" y="20" font-size="14" font-weight="bold" text-anchor="middle">{}</text>"#,
        width / 2.0,
        escape(title)
    );
    svg
}

/// A panel with only a message (no data yet, and why).
pub fn empty(title: &str, message: &str) -> String {
    let mut svg = open(WIDTH, 120.0, title);
    let _ = write!(
        svg,
        r##"<rect x="{LEFT}" y="{TOP}" width="{}" height="60" fill="#f4f4f4" stroke="#cccccc"/>"##,
        WIDTH - LEFT - RIGHT
    );
    let _ = write!(
        svg,
        r##"<text x="{}" y="{}" text-anchor="middle" fill="#555555" font-size="12">{}</text>"##,
        WIDTH / 2.0,
        TOP + 34.0,
        escape(message)
    );
    svg.push_str("</svg>");
    svg
}

/// The plot rectangle: x, y of its top left corner, width, height.
#[derive(Clone, Copy)]
struct Plot {
    x: f64,
    y: f64,
    w: f64,
    h: f64,
}

impl Plot {
    fn bottom(&self) -> f64 {
        self.y + self.h
    }
    fn right(&self) -> f64 {
        self.x + self.w
    }
}

/// Horizontal grid lines and labels of a y axis, from 0 (or the first tick) at the bottom.
fn y_axis(svg: &mut String, plot: Plot, ticks: &Ticks) {
    let span = ticks.last() - ticks.first;
    for value in ticks.values() {
        let y = plot.bottom() - plot.h * (value - ticks.first) / span;
        let _ = write!(
            svg,
            r##"<line x1="{:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#e3e3e3"/>"##,
            plot.x,
            plot.right()
        );
        let _ = write!(
            svg,
            r#"<text class="tick" x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"#,
            plot.x - 5.0,
            y + 4.0,
            ticks.label(value)
        );
    }
}

/// The line along the plot's bottom.
fn baseline(svg: &mut String, plot: Plot) {
    let _ = write!(
        svg,
        r##"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#333333"/>"##,
        plot.x,
        plot.bottom(),
        plot.right(),
        plot.bottom()
    );
}

/// Tick labels under the plot for x values mapped by `x_of`.
fn x_axis(svg: &mut String, plot: Plot, ticks: &Ticks, x_of: impl Fn(f64) -> f64) {
    baseline(svg, plot);
    for value in ticks.values() {
        let x = x_of(value);
        let _ = write!(
            svg,
            r##"<line x1="{x:.1}" y1="{:.1}" x2="{x:.1}" y2="{:.1}" stroke="#333333"/><text class="tick" x="{x:.1}" y="{:.1}" text-anchor="middle">{}</text>"##,
            plot.bottom(),
            plot.bottom() + 4.0,
            plot.bottom() + 16.0,
            ticks.label(value)
        );
    }
}

/// The x label under the plot, at the chart's bottom.
fn x_label(svg: &mut String, plot: Plot, height: f64, label: &str) {
    let _ = write!(
        svg,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
        plot.x + plot.w / 2.0,
        height - 9.0,
        escape(label)
    );
}

/// The x label under the plot and the y label rotated along its left side.
fn axis_labels(svg: &mut String, plot: Plot, height: f64, x_text: &str, y_label: &str) {
    x_label(svg, plot, height, x_text);
    let middle = plot.y + plot.h / 2.0;
    let _ = write!(
        svg,
        r#"<text x="14" y="{middle:.1}" text-anchor="middle" transform="rotate(-90 14 {middle:.1})">{}</text>"#,
        escape(y_label)
    );
}

/// A histogram: bars of `counts` over the x range, each with its range and count as tooltip.
/// A `domain` axis (a label's fixed range) gets ticks that divide it (30 degrees of 180);
/// others 1/2/5 steps.
pub fn histogram(title: &str, x_label: &str, histogram: &Histogram, whole_bins: bool, domain: bool) -> String {
    let mut svg = open(WIDTH, HEIGHT, title);
    let plot = Plot { x: LEFT, y: TOP, w: WIDTH - LEFT - RIGHT, h: HEIGHT - TOP - BOTTOM };
    let top = histogram.counts.iter().copied().max().unwrap_or(0) as f64;
    let y_ticks = Ticks::covering(0.0, top, 4, true);
    y_axis(&mut svg, plot, &y_ticks);
    let (low, high) = (histogram.low, histogram.high());
    let x_of = |v: f64| plot.x + plot.w * (v - low) / (high - low);
    let bar = plot.w / histogram.counts.len().max(1) as f64;
    for (i, &count) in histogram.counts.iter().enumerate() {
        if count == 0 {
            continue;
        }
        let height = plot.h * count as f64 / y_ticks.last();
        let from = low + histogram.width * i as f64;
        let range = if whole_bins && histogram.width == 1.0 {
            format_value(from)
        } else {
            format!("{} to {}", format_value(from), format_value(from + histogram.width))
        };
        let _ = write!(
            svg,
            r##"<rect x="{:.2}" y="{:.2}" width="{:.2}" height="{height:.2}" fill="#0072B2"><title>{}: {} frames</title></rect>"##,
            plot.x + bar * i as f64 + 0.5,
            plot.bottom() - height,
            (bar - 1.0).max(0.6),
            escape(&range),
            thousands(count as i64)
        );
    }
    let x_ticks = if domain { Ticks::within(low, high, 6) } else { Ticks::covering(low, high, 6, whole_bins) };
    let x_ticks =
        if x_ticks.first < low - 1e-9 || x_ticks.last() > high + 1e-9 { Ticks::within(low, high, 6) } else { x_ticks };
    x_axis(&mut svg, plot, &x_ticks, x_of);
    axis_labels(&mut svg, plot, HEIGHT, x_label, "frames");
    svg.push_str("</svg>");
    svg
}

/// Horizontal bars, one row per named value (largest first as given), names in full up to
/// [`NAME_CHARS`], the value at each bar's end. The chart grows with the rows.
/// Horizontal bars, one per named count; with `shares`, each also shows its share of the
/// counts' total (a category's share of the frames with a value).
pub fn named_bars(title: &str, value_label: &str, rows: &[(String, u64)], colour: &str, shares: bool) -> String {
    const ROW: f64 = 18.0;
    let total: u64 = rows.iter().map(|(_, v)| v).sum();
    let shown_value = |value: u64| -> (String, String) {
        let count = thousands(value as i64);
        if shares && total > 0 {
            let share = format!("{:.1} %", 100.0 * value as f64 / total as f64);
            (format!("{count} frames, {share} of those with a value"), format!("{count} ({share})"))
        } else {
            (format!("{count} frames"), count)
        }
    };
    let names: Vec<String> = rows.iter().map(|(name, _)| fit(name, NAME_CHARS)).collect();
    let name_width = names.iter().map(|n| text_width(n, 10.0)).fold(40.0, f64::max);
    let width = (name_width + 380.0).max(WIDTH);
    let height = TOP + ROW * rows.len() as f64 + 44.0;
    let mut svg = open(width, height, title);
    let plot =
        Plot { x: 10.0 + name_width + 8.0, y: TOP, w: width - name_width - 18.0 - 70.0, h: ROW * rows.len() as f64 };
    let top = rows.iter().map(|(_, v)| *v).max().unwrap_or(0) as f64;
    let ticks = Ticks::covering(0.0, top, 4, true);
    let x_of = |v: f64| plot.x + plot.w * v / ticks.last();
    for value in ticks.values() {
        let x = x_of(value);
        let _ = write!(
            svg,
            r##"<line x1="{x:.1}" y1="{:.1}" x2="{x:.1}" y2="{:.1}" stroke="#e3e3e3"/>"##,
            plot.y,
            plot.bottom()
        );
    }
    for (i, ((name, value), shown)) in rows.iter().zip(&names).enumerate() {
        let y = plot.y + ROW * i as f64;
        let end = x_of(*value as f64);
        let (tooltip, value_text) = shown_value(*value);
        let _ = write!(
            svg,
            r##"<g><title>{}: {}</title><text class="name" x="{:.1}" y="{:.1}" text-anchor="end" font-size="10">{}</text><rect x="{:.1}" y="{:.1}" width="{:.2}" height="{:.1}" fill="{colour}"/><text class="value" x="{:.1}" y="{:.1}" font-size="9" fill="#444444">{}</text></g>"##,
            escape(name),
            tooltip,
            plot.x - 6.0,
            y + ROW / 2.0 + 3.5,
            escape(shown),
            plot.x,
            y + 3.0,
            (end - plot.x).max(0.5),
            ROW - 6.0,
            end + 4.0,
            y + ROW / 2.0 + 3.0,
            value_text
        );
    }
    x_axis(&mut svg, plot, &ticks, x_of);
    x_label(&mut svg, plot, height, value_label);
    svg.push_str("</svg>");
    svg
}

/// Vertical bars for a few short categories (hours of the day).
pub fn bars(title: &str, x_label: &str, categories: &[(String, u64)]) -> String {
    let mut svg = open(WIDTH, HEIGHT, title);
    let plot = Plot { x: LEFT, y: TOP, w: WIDTH - LEFT - RIGHT, h: HEIGHT - TOP - BOTTOM };
    let top = categories.iter().map(|(_, v)| *v).max().unwrap_or(0) as f64;
    let ticks = Ticks::covering(0.0, top, 4, true);
    y_axis(&mut svg, plot, &ticks);
    let bar = plot.w / categories.len().max(1) as f64;
    // Every label if they fit side by side, else every second or more.
    let widest = categories.iter().map(|(n, _)| text_width(n, 9.0)).fold(0.0, f64::max);
    let every = ((widest + 4.0) / bar).ceil().max(1.0) as usize;
    for (i, (name, value)) in categories.iter().enumerate() {
        let height = plot.h * *value as f64 / ticks.last();
        let x = plot.x + bar * i as f64;
        let _ = write!(
            svg,
            r##"<rect x="{:.2}" y="{:.2}" width="{:.2}" height="{height:.2}" fill="#009E73"><title>{}: {} frames</title></rect>"##,
            x + 0.5,
            plot.bottom() - height,
            (bar - 1.0).max(0.6),
            escape(name),
            thousands(*value as i64)
        );
        if i % every == 0 {
            let _ = write!(
                svg,
                r#"<text class="tick" x="{:.1}" y="{:.1}" text-anchor="middle" font-size="9">{}</text>"#,
                x + bar / 2.0,
                plot.bottom() + 13.0,
                escape(name)
            );
        }
    }
    baseline(&mut svg, plot);
    axis_labels(&mut svg, plot, HEIGHT, x_label, "frames");
    svg.push_str("</svg>");
    svg
}

/// Stacked horizontal bars: one row per name, one segment per (part, colour), as shares of
/// the row's total, each with its count as tooltip.
pub fn stacked_bars(title: &str, rows: &[(String, Vec<u64>)], parts: &[(&str, &str)]) -> String {
    const ROW: f64 = 26.0;
    const LEGEND_LINE: f64 = 16.0;
    let name_width = rows.iter().map(|(n, _)| text_width(&fit(n, NAME_CHARS), 11.0)).fold(30.0, f64::max);
    let plot = Plot {
        x: 12.0 + name_width + 8.0,
        y: TOP + 4.0,
        w: WIDTH - name_width - 20.0 - RIGHT,
        h: ROW * rows.len() as f64,
    };
    // The legend's entries in lines that fit the width: (x, line) each.
    let mut places = Vec::with_capacity(parts.len());
    let (mut x, mut line) = (plot.x, 0);
    for (name, _) in parts {
        let width = 24.0 + text_width(name, 11.0);
        if x > plot.x && x + width > WIDTH - RIGHT {
            (x, line) = (plot.x, line + 1);
        }
        places.push((x, line));
        x += width;
    }
    let height = TOP + ROW * rows.len() as f64 + 56.0 + LEGEND_LINE * line as f64;
    let mut svg = open(WIDTH, height, title);
    for (r, (name, values)) in rows.iter().enumerate() {
        let total: u64 = values.iter().sum();
        let y = plot.y + ROW * r as f64;
        let _ = write!(
            svg,
            r#"<text class="name" x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"#,
            plot.x - 6.0,
            y + ROW / 2.0 + 1.0,
            escape(&fit(name, NAME_CHARS))
        );
        if total == 0 {
            let _ = write!(
                svg,
                r##"<text x="{:.1}" y="{:.1}" fill="#777777" font-size="10">no frames of the kinds it annotates</text>"##,
                plot.x + 4.0,
                y + ROW / 2.0 + 1.0
            );
        }
        let mut x = plot.x;
        for (value, (part, colour)) in values.iter().zip(parts) {
            let width = if total == 0 { 0.0 } else { plot.w * *value as f64 / total as f64 };
            if width > 0.0 {
                let _ = write!(
                    svg,
                    r#"<rect x="{x:.2}" y="{:.2}" width="{width:.2}" height="{:.1}" fill="{colour}"><title>{}: {} {part}</title></rect>"#,
                    y + 3.0,
                    ROW - 10.0,
                    escape(name),
                    thousands(*value as i64)
                );
            }
            x += width;
        }
    }
    for ((name, colour), (x, line)) in parts.iter().zip(places) {
        let legend_y = plot.bottom() + 20.0 + LEGEND_LINE * line as f64;
        let _ = write!(
            svg,
            r#"<rect x="{x:.1}" y="{:.1}" width="10" height="10" fill="{colour}"/><text x="{:.1}" y="{:.1}">{}</text>"#,
            legend_y - 9.0,
            x + 14.0,
            legend_y,
            escape(name)
        );
    }
    svg.push_str("</svg>");
    svg
}

/// A legend entry: a name and its colour.
pub struct Entry {
    pub name: String,
    pub colour: &'static str,
}

/// A vertical legend from (x, y), one entry per 14 pixels.
fn legend(svg: &mut String, x: f64, y: f64, entries: &[Entry]) {
    for (i, entry) in entries.iter().enumerate() {
        let line = y + 14.0 * i as f64;
        let _ = write!(
            svg,
            r#"<g><title>{}</title><rect x="{x:.1}" y="{:.1}" width="10" height="10" fill="{}"/><text class="name" x="{:.1}" y="{:.1}" font-size="10">{}</text></g>"#,
            escape(&entry.name),
            line - 9.0,
            entry.colour,
            x + 14.0,
            line,
            escape(&fit(&entry.name, NAME_CHARS))
        );
    }
}

fn legend_width(entries: &[Entry]) -> f64 {
    entries.iter().map(|e| text_width(&fit(&e.name, NAME_CHARS), 10.0)).fold(0.0, f64::max) + 24.0
}

/// A series of a line plot: runs of points (a gap between runs is not drawn across).
pub struct Series {
    pub name: String,
    pub colour: &'static str,
    pub runs: Vec<Vec<(f64, f64)>>,
}

/// Series as lines over fixed axes, each with its name as tooltip, and a legend.
pub fn lines(
    title: &str,
    (x_label, x_range): (&str, (f64, f64)),
    (y_label, y_range): (&str, (f64, f64)),
    series: &[Series],
    legend_entries: &[Entry],
) -> String {
    let legend_w = legend_width(legend_entries);
    let plot_w = 440.0;
    let width = LEFT + plot_w + 16.0 + legend_w + 8.0;
    let height = HEIGHT.max(TOP + 14.0 * legend_entries.len() as f64 + 20.0);
    let mut svg = open(width, height, title);
    let plot = Plot { x: LEFT, y: TOP, w: plot_w, h: height - TOP - BOTTOM };
    let x_of = |x: f64| plot.x + plot.w * (x - x_range.0) / (x_range.1 - x_range.0);
    let y_of = |y: f64| plot.bottom() - plot.h * (y - y_range.0) / (y_range.1 - y_range.0);
    let y_ticks = Ticks::within(y_range.0, y_range.1, 6);
    for value in y_ticks.values() {
        let y = y_of(value);
        let _ = write!(
            svg,
            r##"<line x1="{:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="{}"{}/><text class="tick" x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"##,
            plot.x,
            plot.right(),
            if value == 0.0 { "#999999" } else { "#e3e3e3" },
            if value == 0.0 { r#" stroke-dasharray="4 3""# } else { "" },
            plot.x - 5.0,
            y + 4.0,
            y_ticks.label(value)
        );
    }
    x_axis(&mut svg, plot, &Ticks::within(x_range.0, x_range.1, 6), x_of);
    axis_labels(&mut svg, plot, height, x_label, y_label);
    for line in series {
        let mut path = String::new();
        for run in &line.runs {
            for (i, (x, y)) in run.iter().enumerate() {
                let _ = write!(path, "{}{:.1},{:.1} ", if i == 0 { "M" } else { "L" }, x_of(*x), y_of(*y));
            }
        }
        let width = if line.colour == OTHERS { 1.0 } else { 1.8 };
        let _ = write!(
            svg,
            r#"<path d="{}" fill="none" stroke="{}" stroke-width="{width}"><title>{}</title></path>"#,
            path.trim_end(),
            line.colour,
            escape(&line.name)
        );
        for run in line.runs.iter().filter(|run| run.len() == 1) {
            let _ = write!(
                svg,
                r#"<circle cx="{:.1}" cy="{:.1}" r="2" fill="{}"><title>{}</title></circle>"#,
                x_of(run[0].0),
                y_of(run[0].1),
                line.colour,
                escape(&line.name)
            );
        }
    }
    legend(&mut svg, plot.right() + 16.0, TOP + 10.0, legend_entries);
    svg.push_str("</svg>");
    svg
}

/// Points of one trip (or of all the others) on the map.
pub struct PointGroup {
    pub name: String,
    pub colour: &'static str,
    /// (lat, lon)
    pub points: Vec<(f64, f64)>,
}

/// Points on an equirectangular map of their bounding box: longitude scaled by the cosine
/// of the middle latitude, so a kilometre is as long east as north; the plot takes the
/// box's shape (within limits) and keeps a margin, so no point is cut at the border. A
/// scale bar in kilometres; groups drawn in order (the grey others first).
pub fn map(title: &str, groups: &[PointGroup], legend_entries: &[Entry]) -> String {
    const RADIUS: f64 = 1.8;
    const MARGIN: f64 = 8.0;
    let all = groups.iter().flat_map(|g| g.points.iter());
    let (mut lat_min, mut lat_max, mut lon_min, mut lon_max) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(lat, lon) in all {
        (lat_min, lat_max, lon_min, lon_max) = (lat_min.min(lat), lat_max.max(lat), lon_min.min(lon), lon_max.max(lon));
    }
    let cos_lat = ((lat_min + lat_max) / 2.0).to_radians().cos().max(0.01);
    // Degrees of latitude across the plot; a single place still gets a small square.
    let span_x = ((lon_max - lon_min) * cos_lat).max(1e-4);
    let span_y = (lat_max - lat_min).max(1e-4);
    let (max_w, max_h, min_side) = (440.0, 420.0, 160.0);
    let scale = (max_w / span_x).min(max_h / span_y);
    let inner_w = (span_x * scale).max(min_side);
    let inner_h = (span_y * scale).max(min_side);
    let plot = Plot { x: 16.0, y: TOP, w: inner_w + 2.0 * MARGIN, h: inner_h + 2.0 * MARGIN };
    let legend_w = legend_width(legend_entries);
    let width = (plot.right() + 16.0 + legend_w + 8.0).max(360.0);
    let height = (plot.bottom() + 44.0).max(TOP + 14.0 * legend_entries.len() as f64 + 20.0);
    let mut svg = open(width, height, title);
    let _ = write!(
        svg,
        r##"<rect class="frame" x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="#f7f7f2" stroke="#cccccc"/>"##,
        plot.x, plot.y, plot.w, plot.h
    );
    // The data's box centred in the plot.
    let x0 = plot.x + MARGIN + (inner_w - span_x * scale) / 2.0;
    let y0 = plot.bottom() - MARGIN - (inner_h - span_y * scale) / 2.0;
    for group in groups {
        let _ = write!(svg, r#"<g fill="{}"><title>{}</title>"#, group.colour, escape(&group.name));
        for &(lat, lon) in &group.points {
            let x = x0 + (lon - lon_min) * cos_lat * scale;
            let y = y0 - (lat - lat_min) * scale;
            let _ = write!(svg, r#"<circle cx="{x:.1}" cy="{y:.1}" r="{RADIUS}"/>"#);
        }
        svg.push_str("</g>");
    }
    // A scale bar of a 1/2/5 number of kilometres near a fifth of the plot.
    let km_per_pixel = 111.32 / scale;
    let bar_km = super::ticks::nice_step(plot.w / 5.0 * km_per_pixel);
    let bar_px = bar_km / km_per_pixel;
    let bar_y = plot.bottom() + 14.0;
    let bar_label = if bar_km >= 1.0 {
        format!("{} km", format_value(bar_km))
    } else {
        format!("{} m", format_value(bar_km * 1000.0))
    };
    let _ = write!(
        svg,
        r##"<line x1="{:.1}" y1="{bar_y:.1}" x2="{:.1}" y2="{bar_y:.1}" stroke="#333333" stroke-width="2"/><text x="{:.1}" y="{:.1}" font-size="10">{}</text>"##,
        plot.x,
        plot.x + bar_px,
        plot.x + bar_px + 6.0,
        bar_y + 4.0,
        bar_label
    );
    let _ = write!(
        svg,
        r#"<text x="{:.1}" y="{:.1}" font-size="10">{:.4}, {:.4} to {:.4}, {:.4} (lat, lon)</text>"#,
        plot.x,
        bar_y + 20.0,
        lat_min,
        lon_min,
        lat_max,
        lon_max
    );
    legend(&mut svg, plot.right() + 16.0, TOP + 10.0, legend_entries);
    svg.push_str("</svg>");
    svg
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_keep_their_distinct_ends() {
        assert_eq!(fit("short", 40), "short");
        let long = "synthetic-city-2019-07-04-route-number-0042-evening";
        let shown = fit(long, 20);
        assert_eq!(shown.chars().count(), 20);
        assert!(shown.starts_with("synthetic") && shown.ends_with("evening"), "{shown}");
        assert_ne!(
            fit("synthetic-city-2019-07-04-route-number-0042-evening", 20),
            fit("synthetic-city-2019-07-04-route-number-0043-evening", 20)
        );
    }

    #[test]
    fn charts_escape_names_and_carry_tooltips() {
        let rows = [("a<b>&\"c".into(), 3), ("d".into(), 1)];
        let svg = named_bars("Frames per trip", "frames", &rows, "#009E73", false);
        assert!(svg.contains("a&lt;b&gt;&amp;&quot;c: 3 frames<") && !svg.contains("a<b>"), "{svg}");
        assert_eq!(svg.matches("<title>").count(), 2);
        // A category's bars: each with its share of the frames with a value.
        let svg = named_bars("Condition", "frames", &rows, "#0072B2", true);
        assert!(svg.contains(": 3 frames, 75.0 % of those with a value</title>"), "{svg}");
        assert!(svg.contains(">3 (75.0 %)</text>") && svg.contains(">1 (25.0 %)</text>"), "{svg}");
        let h = Histogram { low: 0.0, width: 10.0, counts: vec![5, 0, 7], below: 0, above: 0 };
        let svg = histogram("T", "x", &h, false, false);
        assert!(svg.contains("<title>20 to 30: 7 frames</title>"), "{svg}");
        // Empty bins draw nothing.
        assert_eq!(svg.matches("<rect").count(), 2);
    }

    #[test]
    fn the_map_keeps_a_kilometre_as_long_east_as_north() {
        // A square of 0.01 degrees of latitude by 0.01 / cos(lat) of longitude is square on the ground.
        let lat: f64 = 60.0;
        let d = 0.01;
        let points = vec![(lat, 10.0), (lat + d, 10.0 + d / lat.to_radians().cos())];
        let svg = map("m", &[PointGroup { name: "t".into(), colour: PALETTE[0], points }], &[]);
        let circles: Vec<(f64, f64)> = svg
            .split("<circle ")
            .skip(1)
            .map(|c| {
                let attr = |name: &str| -> f64 {
                    let start = c.find(&format!("{name}=\"")).unwrap() + name.len() + 2;
                    c[start..].split('"').next().unwrap().parse().unwrap()
                };
                (attr("cx"), attr("cy"))
            })
            .collect();
        let (dx, dy) = ((circles[1].0 - circles[0].0).abs(), (circles[1].1 - circles[0].1).abs());
        assert!((dx - dy).abs() < 0.2 && dx > 100.0, "{dx} x {dy}");
    }
}
