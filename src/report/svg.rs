//! Small SVG charts (bar charts, histograms, scatter maps, line plots), written by hand: no
//! plotting dependency, pictures that open in any browser.

use std::fmt::Write;

pub const WIDTH: f64 = 560.0;
pub const HEIGHT: f64 = 300.0;
const LEFT: f64 = 56.0;
const RIGHT: f64 = 16.0;
const TOP: f64 = 34.0;
const BOTTOM: f64 = 46.0;
/// Colours for series (trips, stages): distinguishable, colour-blind friendly (Okabe-Ito).
pub const PALETTE: [&str; 8] = ["#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442", "#000000"];

pub fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn open(title: &str) -> String {
    let mut svg = String::new();
    let _ = write!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" viewBox="0 0 {WIDTH} {HEIGHT}" font-family="sans-serif" font-size="11">"#
    );
    let _ = write!(svg, r##"<rect width="100%" height="100%" fill="#ffffff"/>"##);
    let _ = write!(
        svg,
        r#"<text x="{}" y="20" font-size="14" font-weight="bold" text-anchor="middle">{}</text>"#,
        WIDTH / 2.0,
        escape(title)
    );
    svg
}

/// A panel with only a message (no data yet, and why).
pub fn empty(title: &str, message: &str) -> String {
    let mut svg = open(title);
    let _ = write!(
        svg,
        r##"<rect x="{LEFT}" y="{TOP}" width="{}" height="{}" fill="#f4f4f4" stroke="#cccccc"/>"##,
        WIDTH - LEFT - RIGHT,
        HEIGHT - TOP - BOTTOM
    );
    let _ = write!(
        svg,
        r##"<text x="{}" y="{}" text-anchor="middle" fill="#555555" font-size="13">{}</text>"##,
        WIDTH / 2.0,
        HEIGHT / 2.0,
        escape(message)
    );
    svg.push_str("</svg>");
    svg
}

fn nice_max(value: f64) -> f64 {
    if value <= 0.0 {
        return 1.0;
    }
    let magnitude = 10_f64.powf(value.log10().floor());
    [1.0, 2.0, 2.5, 5.0, 10.0].iter().map(|m| m * magnitude).find(|&m| m >= value).unwrap_or(10.0 * magnitude)
}

fn format_number(value: f64) -> String {
    if value.abs() >= 1e6 {
        format!("{:.1}M", value / 1e6)
    } else if value.abs() >= 1e4 {
        format!("{:.0}k", value / 1e3)
    } else if value.fract() == 0.0 {
        format!("{value:.0}")
    } else {
        format!("{value:.1}")
    }
}

/// The x label under the plot and the y label rotated along its left side.
fn axis_labels(svg: &mut String, (x0, y0, w, h): (f64, f64, f64, f64), x_label: &str, y_label: &str) {
    let _ = write!(
        svg,
        r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
        x0 + w / 2.0,
        HEIGHT - 8.0,
        escape(x_label)
    );
    let _ = write!(
        svg,
        r#"<text x="14" y="{}" text-anchor="middle" transform="rotate(-90 14 {})">{}</text>"#,
        y0 + h / 2.0,
        y0 + h / 2.0,
        escape(y_label)
    );
}

/// Axes with `ticks` horizontal grid lines up to `y_max`; returns the plot rectangle.
fn axes(svg: &mut String, y_max: f64, y_label: &str, x_label: &str) -> (f64, f64, f64, f64) {
    let (x0, y0, w, h) = (LEFT, TOP, WIDTH - LEFT - RIGHT, HEIGHT - TOP - BOTTOM);
    for i in 0..=4 {
        let y = y0 + h - h * f64::from(i) / 4.0;
        let _ = write!(svg, r##"<line x1="{x0}" y1="{y}" x2="{}" y2="{y}" stroke="#e3e3e3"/>"##, x0 + w);
        let _ = write!(
            svg,
            r#"<text x="{}" y="{}" text-anchor="end">{}</text>"#,
            x0 - 4.0,
            y + 4.0,
            format_number(y_max * f64::from(i) / 4.0)
        );
    }
    let _ = write!(svg, r##"<line x1="{x0}" y1="{}" x2="{}" y2="{}" stroke="#333333"/>"##, y0 + h, x0 + w, y0 + h);
    axis_labels(svg, (x0, y0, w, h), x_label, y_label);
    (x0, y0, w, h)
}

/// A histogram over `[low, high)` with equal bins (`counts`).
pub fn histogram(title: &str, x_label: &str, low: f64, high: f64, counts: &[u64]) -> String {
    let mut svg = open(title);
    let y_max = nice_max(counts.iter().copied().max().unwrap_or(0) as f64);
    let (x0, y0, w, h) = axes(&mut svg, y_max, "frames", x_label);
    let bar = w / counts.len() as f64;
    for (i, &count) in counts.iter().enumerate() {
        let height = h * count as f64 / y_max;
        let _ = write!(
            svg,
            r##"<rect x="{:.2}" y="{:.2}" width="{:.2}" height="{:.2}" fill="#0072B2"/>"##,
            x0 + bar * i as f64 + 0.5,
            y0 + h - height,
            (bar - 1.0).max(0.5),
            height
        );
    }
    for i in 0..=4 {
        let value = low + (high - low) * f64::from(i) / 4.0;
        let _ = write!(
            svg,
            r#"<text x="{:.1}" y="{}" text-anchor="middle">{}</text>"#,
            x0 + w * f64::from(i) / 4.0,
            y0 + h + 14.0,
            format_number(value)
        );
    }
    svg.push_str("</svg>");
    svg
}

/// Stacked horizontal bars: one row per label, one segment per (name, colour) part.
pub fn stacked_bars(title: &str, rows: &[(String, Vec<u64>)], parts: &[(&str, &str)]) -> String {
    let mut svg = open(title);
    let (x0, w) = (LEFT + 60.0, WIDTH - LEFT - 60.0 - RIGHT);
    let row_height = ((HEIGHT - TOP - BOTTOM) / rows.len().max(1) as f64).min(40.0);
    for (r, (label, values)) in rows.iter().enumerate() {
        let total: u64 = values.iter().sum::<u64>().max(1);
        let y = TOP + 10.0 + row_height * r as f64;
        let _ = write!(
            svg,
            r#"<text x="{}" y="{}" text-anchor="end">{}</text>"#,
            x0 - 6.0,
            y + row_height / 2.0,
            escape(label)
        );
        let mut x = x0;
        for (value, (_, colour)) in values.iter().zip(parts) {
            let width = w * *value as f64 / total as f64;
            let _ = write!(
                svg,
                r#"<rect x="{x:.2}" y="{y:.2}" width="{width:.2}" height="{:.2}" fill="{colour}"/>"#,
                row_height * 0.7
            );
            x += width;
        }
    }
    for (i, (name, colour)) in parts.iter().enumerate() {
        let x = x0 + 120.0 * i as f64;
        let _ = write!(
            svg,
            r#"<rect x="{x}" y="{}" width="10" height="10" fill="{colour}"/><text x="{}" y="{}">{}</text>"#,
            HEIGHT - 20.0,
            x + 14.0,
            HEIGHT - 11.0,
            escape(name)
        );
    }
    svg.push_str("</svg>");
    svg
}

/// Vertical bars for categories (labels under the bars, rotated when many).
pub fn bars(title: &str, x_label: &str, categories: &[(String, u64)]) -> String {
    let mut svg = open(title);
    let y_max = nice_max(categories.iter().map(|(_, v)| *v).max().unwrap_or(0) as f64);
    let (x0, y0, w, h) = axes(&mut svg, y_max, "frames", x_label);
    let bar = w / categories.len().max(1) as f64;
    let every = (categories.len() / 12).max(1);
    for (i, (name, value)) in categories.iter().enumerate() {
        let height = h * *value as f64 / y_max;
        let x = x0 + bar * i as f64;
        let _ = write!(
            svg,
            r##"<rect x="{:.2}" y="{:.2}" width="{:.2}" height="{height:.2}" fill="#009E73"><title>{}: {value}</title></rect>"##,
            x + 0.5,
            y0 + h - height,
            (bar - 1.0).max(0.5),
            escape(name)
        );
        if i % every == 0 {
            let short: String = name.chars().take(10).collect();
            let _ = write!(
                svg,
                r#"<text x="{:.1}" y="{}" text-anchor="middle" font-size="9">{}</text>"#,
                x + bar / 2.0,
                y0 + h + 12.0,
                escape(&short)
            );
        }
    }
    svg.push_str("</svg>");
    svg
}

/// Series of (x, y) points as lines (one colour per series) over fixed axes.
pub fn lines(
    title: &str,
    x_label: &str,
    y_label: &str,
    x_range: (f64, f64),
    y_range: (f64, f64),
    series: &[(String, Vec<(f64, f64)>)],
) -> String {
    let mut svg = open(title);
    let (x0, y0, w, h) = (LEFT, TOP, WIDTH - LEFT - RIGHT - 110.0, HEIGHT - TOP - BOTTOM);
    let sx = |x: f64| x0 + w * (x - x_range.0) / (x_range.1 - x_range.0);
    let sy = |y: f64| y0 + h - h * (y - y_range.0) / (y_range.1 - y_range.0);
    for i in 0..=4 {
        let yv = y_range.0 + (y_range.1 - y_range.0) * f64::from(i) / 4.0;
        let _ = write!(
            svg,
            r##"<line x1="{x0}" y1="{:.1}" x2="{}" y2="{:.1}" stroke="#e3e3e3"/><text x="{}" y="{:.1}" text-anchor="end">{}</text>"##,
            sy(yv),
            x0 + w,
            sy(yv),
            x0 - 4.0,
            sy(yv) + 4.0,
            format_number(yv)
        );
        let xv = x_range.0 + (x_range.1 - x_range.0) * f64::from(i) / 4.0;
        let _ = write!(
            svg,
            r#"<text x="{:.1}" y="{}" text-anchor="middle">{}</text>"#,
            sx(xv),
            y0 + h + 14.0,
            format_number(xv)
        );
    }
    if y_range.0 < 0.0 && y_range.1 > 0.0 {
        let _ = write!(
            svg,
            r##"<line x1="{x0}" y1="{:.1}" x2="{}" y2="{:.1}" stroke="#999999" stroke-dasharray="4 3"/>"##,
            sy(0.0),
            x0 + w,
            sy(0.0)
        );
    }
    axis_labels(&mut svg, (x0, y0, w, h), x_label, y_label);
    for (i, (name, points)) in series.iter().enumerate() {
        let colour = PALETTE[i % PALETTE.len()];
        let path: Vec<String> = points.iter().map(|(x, y)| format!("{:.1},{:.1}", sx(*x), sy(*y))).collect();
        if path.len() > 1 {
            let _ = write!(
                svg,
                r#"<polyline points="{}" fill="none" stroke="{colour}" stroke-width="1.5"/>"#,
                path.join(" ")
            );
        } else if let Some((x, y)) = points.first() {
            let _ = write!(svg, r#"<circle cx="{:.1}" cy="{:.1}" r="2.5" fill="{colour}"/>"#, sx(*x), sy(*y));
        }
        let short: String = name.chars().take(16).collect();
        let ly = TOP + 12.0 + 14.0 * i as f64;
        let _ = write!(
            svg,
            r#"<rect x="{}" y="{}" width="10" height="3" fill="{colour}"/><text x="{}" y="{}" font-size="9">{}</text>"#,
            x0 + w + 8.0,
            ly - 4.0,
            x0 + w + 22.0,
            ly,
            escape(&short)
        );
    }
    svg.push_str("</svg>");
    svg
}

/// Points on an equirectangular map of their bounding box (longitude scaled by cos(lat)).
pub fn map(title: &str, points: &[(f64, f64, usize)], legend: &[String]) -> String {
    let mut svg = open(title);
    let (lat_min, lat_max) = points.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (lon_min, lon_max) = points.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let mid = ((lat_min + lat_max) / 2.0).to_radians().cos();
    let (x0, y0, w, h) = (LEFT, TOP, WIDTH - LEFT - RIGHT - 110.0, HEIGHT - TOP - BOTTOM);
    let span_x = ((lon_max - lon_min) * mid).max(1e-6);
    let span_y = (lat_max - lat_min).max(1e-6);
    let scale = (w / span_x).min(h / span_y);
    let _ = write!(svg, r##"<rect x="{x0}" y="{y0}" width="{w}" height="{h}" fill="#f7f7f2" stroke="#cccccc"/>"##);
    for &(lat, lon, series) in points {
        let x = x0 + (w - span_x * scale) / 2.0 + (lon - lon_min) * mid * scale;
        let y = y0 + h - (h - span_y * scale) / 2.0 - (lat - lat_min) * scale;
        let _ = write!(svg, r#"<circle cx="{x:.1}" cy="{y:.1}" r="1.6" fill="{}"/>"#, PALETTE[series % PALETTE.len()]);
    }
    let _ = write!(
        svg,
        r#"<text x="{x0}" y="{}">{:.4}, {:.4} to {:.4}, {:.4} (lat, lon)</text>"#,
        HEIGHT - 10.0,
        lat_min,
        lon_min,
        lat_max,
        lon_max
    );
    for (i, name) in legend.iter().enumerate() {
        let short: String = name.chars().take(16).collect();
        let ly = TOP + 12.0 + 14.0 * i as f64;
        let _ = write!(
            svg,
            r#"<circle cx="{}" cy="{}" r="4" fill="{}"/><text x="{}" y="{}" font-size="9">{}</text>"#,
            x0 + w + 12.0,
            ly - 3.0,
            PALETTE[i % PALETTE.len()],
            x0 + w + 22.0,
            ly,
            escape(&short)
        );
    }
    svg.push_str("</svg>");
    svg
}
