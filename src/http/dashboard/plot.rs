//! Plots for the dashboard as inline SVG drawn on the server: line charts (one or two y-axes), bar charts and sparklines.

// No script and no `style=` attributes (the CSP is `default-src 'self'`): colours are SVG
// presentation attributes, sizes come from `viewBox` so a plot scales to its container.

use askama::filters::HtmlSafe;
use std::fmt::{self, Write};

/// Finished SVG markup. Every piece of text inside was escaped when it was drawn, so
/// templates may print it as it is (it is `HtmlSafe`, no `|safe` needed).
#[derive(Debug, Clone, Default)]
pub struct Svg(String);

impl fmt::Display for Svg {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl HtmlSafe for Svg {}

#[cfg(test)]
impl Svg {
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

/// Which y-axis a series is read against.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Axis {
    Left,
    Right,
}

/// One line of a chart.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    /// An SVG colour, e.g. `#2b56b8`.
    pub color: &'static str,
    pub axis: Axis,
    /// Dashed lines tell apart two series of one quantity measured differently.
    pub dashed: bool,
    /// (x, y), in increasing x.
    pub points: Vec<(f64, f64)>,
}

impl Series {
    pub fn new(name: impl Into<String>, color: &'static str, points: Vec<(f64, f64)>) -> Series {
        Series {
            name: name.into(),
            color,
            axis: Axis::Left,
            dashed: false,
            points,
        }
    }

    pub fn on_right(mut self) -> Series {
        self.axis = Axis::Right;
        self
    }

    pub fn dashed(mut self) -> Series {
        self.dashed = true;
        self
    }
}

/// How x values print under the axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum XTicks {
    /// Plain numbers (environment steps: 12k, 1.5M).
    Number,
    /// Hours relative to now (x ≤ 0): "−6 h", "now".
    HoursAgo,
}

/// A line chart: the series, the axes' titles, optionally fixed y ranges.
#[derive(Debug, Clone)]
pub struct LineChart {
    /// Read out by screen readers.
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// Title of the right y-axis; drawn only when a series uses it.
    pub y2_label: String,
    pub x_ticks: XTicks,
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
}

// A narrow canvas keeps the text legible when a plot is scaled down to a phone's width.
const WIDTH: f64 = 480.0;
const HEIGHT: f64 = 250.0;
const LEGEND_ROW: f64 = 20.0;
const TOP: f64 = 14.0;
const PLOT_BOTTOM: f64 = 200.0;
const INK: &str = "#1d2330";
const MUTED: &str = "#5d6475";
const GRID: &str = "#e3e6ee";

/// Escapes text for SVG/HTML content and attribute values.
fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '&' => out.push_str("&amp;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// A short label for an axis value: 0.85, 12, 4.5k, 1.2M.
pub fn short_number(v: f64) -> String {
    let a = v.abs();
    let (scaled, suffix) = if a >= 1e6 {
        (v / 1e6, "M")
    } else if a >= 1e4 {
        (v / 1e3, "k")
    } else {
        (v, "")
    };
    let text = if scaled.fract().abs() < 1e-9 || scaled.abs() >= 100.0 {
        format!("{scaled:.0}")
    } else if scaled.abs() >= 10.0 {
        format!("{scaled:.1}")
    } else {
        format!("{scaled:.2}")
    };
    let text = if text.contains('.') {
        text.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        text
    };
    let text = if text == "-0" { "0".to_string() } else { text };
    format!("{text}{suffix}")
}

/// Round tick positions covering [lo, hi], about `n` of them.
fn nice_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let span = hi - lo;
    if !(span.is_finite() && span > 0.0) {
        return vec![lo];
    }
    let raw = span / n.max(1) as f64;
    let magnitude = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * magnitude)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * magnitude);
    // Multiples of the step, each computed afresh so no rounding error accumulates.
    let first = (lo / step - 1e-9).ceil() as i64;
    (first..first + 20)
        .map(|k| k as f64 * step)
        .take_while(|t| *t <= hi + step * 1e-9)
        .collect()
}

/// The range of some values, widened when flat so a constant still draws a line.
fn range_of(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        return None;
    }
    if hi - lo < 1e-12 {
        let pad = if lo.abs() > 1e-9 { lo.abs() * 0.1 } else { 1.0 };
        return Some((lo - pad, hi + pad));
    }
    Some((lo, hi))
}

/// A linear map of [d0, d1] onto [r0, r1].
#[derive(Clone, Copy)]
struct Scale {
    d0: f64,
    d1: f64,
    r0: f64,
    r1: f64,
}

impl Scale {
    fn at(&self, v: f64) -> f64 {
        let t = if self.d1 > self.d0 {
            (v - self.d0) / (self.d1 - self.d0)
        } else {
            0.5
        };
        self.r0 + t * (self.r1 - self.r0)
    }
}

fn open_svg(out: &mut String, title: &str, height: f64, class: &str) {
    let _ = write!(
        out,
        r#"<svg xmlns="http://www.w3.org/2000/svg" class="{class}" viewBox="0 0 {WIDTH} {height}" preserveAspectRatio="xMidYMid meet" role="img" aria-label="{t}"><title>{t}</title>"#,
        t = escape(title)
    );
}

fn empty_plot(title: &str, height: f64) -> Svg {
    let mut out = String::new();
    open_svg(&mut out, title, height, "plot plot-empty");
    let _ = write!(
        out,
        r##"<rect x="1" y="1" width="{w}" height="{h}" fill="#f6f7fb" stroke="{GRID}"/><text x="{cx}" y="{cy}" text-anchor="middle" font-size="16" fill="{MUTED}">no data yet</text></svg>"##,
        w = WIDTH - 2.0,
        h = height - 2.0,
        cx = WIDTH / 2.0,
        cy = height / 2.0,
    );
    Svg(out)
}

fn x_tick_label(kind: XTicks, v: f64) -> String {
    match kind {
        XTicks::Number => short_number(v),
        XTicks::HoursAgo if v.abs() < 1e-9 => "now".into(),
        XTicks::HoursAgo => format!("{} h", short_number(v).replace('-', "−")),
    }
}

/// Draws a line chart; series without points appear in the legend as "no data yet".
pub fn line_chart(chart: &LineChart) -> Svg {
    let has = |axis: Axis| {
        chart
            .series
            .iter()
            .any(|s| s.axis == axis && !s.points.is_empty())
    };
    if !has(Axis::Left) && !has(Axis::Right) {
        return empty_plot(&chart.title, HEIGHT);
    }
    let right_axis = has(Axis::Right);
    let left = 52.0;
    let right = if right_axis {
        WIDTH - 52.0
    } else {
        WIDTH - 24.0
    };
    let points = |axis: Axis| {
        chart
            .series
            .iter()
            .filter(move |s| s.axis == axis)
            .flat_map(|s| s.points.iter().copied())
    };
    let all = || chart.series.iter().flat_map(|s| s.points.iter().copied());
    let (x0, x1) = range_of(all().map(|p| p.0)).unwrap_or((0.0, 1.0));
    let y_left = chart
        .y_range
        .or_else(|| range_of(points(Axis::Left).map(|p| p.1)))
        .unwrap_or((0.0, 1.0));
    let y_right = chart
        .y_range
        .or_else(|| range_of(points(Axis::Right).map(|p| p.1)))
        .unwrap_or((0.0, 1.0));
    let xs = Scale {
        d0: x0,
        d1: x1,
        r0: left,
        r1: right,
    };
    let ys = |(d0, d1): (f64, f64)| Scale {
        d0,
        d1,
        r0: PLOT_BOTTOM,
        r1: TOP,
    };
    let (yl, yr) = (ys(y_left), ys(y_right));

    let mut out = String::new();
    let height = PLOT_BOTTOM + 52.0 + LEGEND_ROW * chart.series.len() as f64;
    open_svg(&mut out, &chart.title, height, "plot");
    // Grid and left ticks.
    for t in nice_ticks(y_left.0, y_left.1, 5) {
        let y = yl.at(t);
        let _ = write!(
            out,
            r#"<line x1="{left}" y1="{y:.1}" x2="{right}" y2="{y:.1}" stroke="{GRID}"/><text x="{tx}" y="{ty:.1}" text-anchor="end" font-size="14" fill="{MUTED}">{label}</text>"#,
            tx = left - 6.0,
            ty = y + 4.0,
            label = escape(&short_number(t)),
        );
    }
    if right_axis {
        let color = chart
            .series
            .iter()
            .find(|s| s.axis == Axis::Right)
            .map_or(MUTED, |s| s.color);
        for t in nice_ticks(y_right.0, y_right.1, 5) {
            let _ = write!(
                out,
                r#"<text x="{tx}" y="{ty:.1}" font-size="14" fill="{color}">{label}</text>"#,
                tx = right + 6.0,
                ty = yr.at(t) + 4.0,
                label = escape(&short_number(t)),
            );
        }
        let _ = write!(
            out,
            r#"<text transform="translate({x} {y}) rotate(90)" text-anchor="middle" font-size="14" fill="{color}">{label}</text>"#,
            x = WIDTH - 6.0,
            y = (TOP + PLOT_BOTTOM) / 2.0,
            label = escape(&chart.y2_label),
        );
    }
    for t in nice_ticks(x0, x1, 5) {
        let x = xs.at(t);
        let _ = write!(
            out,
            r#"<line x1="{x:.1}" y1="{PLOT_BOTTOM}" x2="{x:.1}" y2="{y2}" stroke="{MUTED}"/><text x="{x:.1}" y="{ty}" text-anchor="middle" font-size="14" fill="{MUTED}">{label}</text>"#,
            y2 = PLOT_BOTTOM + 4.0,
            ty = PLOT_BOTTOM + 18.0,
            label = escape(&x_tick_label(chart.x_ticks, t)),
        );
    }
    let _ = write!(
        out,
        r#"<line x1="{left}" y1="{PLOT_BOTTOM}" x2="{right}" y2="{PLOT_BOTTOM}" stroke="{MUTED}"/><line x1="{left}" y1="{TOP}" x2="{left}" y2="{PLOT_BOTTOM}" stroke="{MUTED}"/>"#
    );
    let _ = write!(
        out,
        r#"<text x="{x}" y="{y}" text-anchor="middle" font-size="14" fill="{INK}">{label}</text><text transform="translate(12 {ym}) rotate(-90)" text-anchor="middle" font-size="14" fill="{INK}">{yl_label}</text>"#,
        x = (left + right) / 2.0,
        y = PLOT_BOTTOM + 38.0,
        label = escape(&chart.x_label),
        ym = (TOP + PLOT_BOTTOM) / 2.0,
        yl_label = escape(&chart.y_label),
    );
    for s in &chart.series {
        let scale = if s.axis == Axis::Left { yl } else { yr };
        let drawn: Vec<(f64, f64)> = s
            .points
            .iter()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .map(|&(x, y)| (xs.at(x), scale.at(y)))
            .collect();
        let coords: Vec<String> = if drawn.len() <= 40 {
            drawn
                .iter()
                .map(|&(x, y)| format!("{x:.1},{y:.1}"))
                .collect()
        } else {
            column_extremes(&drawn)
                .into_iter()
                .map(|(x, y)| format!("{x:.1},{y:.1}"))
                .collect()
        };
        let dash = if s.dashed {
            r#" stroke-dasharray="6 4""#
        } else {
            ""
        };
        if coords.len() > 1 {
            let _ = write!(
                out,
                r#"<polyline fill="none" stroke="{c}" stroke-width="2"{dash} points="{pts}"/>"#,
                c = s.color,
                pts = coords.join(" "),
            );
        }
        if drawn.len() <= 40 {
            for xy in &coords {
                if let Some((x, y)) = xy.split_once(',') {
                    let _ = write!(
                        out,
                        r#"<circle cx="{x}" cy="{y}" r="3" fill="{c}"/>"#,
                        c = s.color
                    );
                }
            }
        }
    }
    legend(&mut out, &chart.series, PLOT_BOTTOM + 62.0);
    out.push_str("</svg>");
    Svg(out)
}

/// The points a line needs at the plot's resolution: in each pixel column the lowest and
/// the highest, in the order they came. A series of 2,000 points drew 2,000 vertices in 400
/// columns, 24 KB a series in every refresh of the dashboard, for the same picture.
fn column_extremes(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut kept = Vec::with_capacity(points.len().min(1024));
    let mut column: Option<(i64, usize, usize)> = None;
    let flush = |kept: &mut Vec<(f64, f64)>, (_, lo, hi): (i64, usize, usize)| {
        kept.push(points[lo.min(hi)]);
        if lo != hi {
            kept.push(points[lo.max(hi)]);
        }
    };
    for (i, p) in points.iter().enumerate() {
        let x = p.0.floor() as i64;
        column = match column {
            Some((cx, lo, hi)) if cx == x => {
                // SVG's y grows downwards; "lowest" and "highest" are on screen, either way.
                let lo = if p.1 < points[lo].1 { i } else { lo };
                let hi = if p.1 > points[hi].1 { i } else { hi };
                Some((cx, lo, hi))
            }
            Some(done) => {
                flush(&mut kept, done);
                Some((x, i, i))
            }
            None => Some((x, i, i)),
        };
    }
    if let Some(done) = column {
        flush(&mut kept, done);
    }
    kept
}

fn legend(out: &mut String, series: &[Series], y: f64) {
    // One entry per row: long names never run into each other or off the edge.
    for (i, s) in series.iter().enumerate() {
        let x = 20.0;
        let y = y + i as f64 * LEGEND_ROW;
        let suffix = match (s.points.is_empty(), s.axis) {
            (true, _) => " — no data yet",
            (false, Axis::Right) => " (right axis)",
            (false, Axis::Left) => "",
        };
        let dash = if s.dashed {
            r#" stroke-dasharray="6 4""#
        } else {
            ""
        };
        let _ = write!(
            out,
            r#"<line x1="{x}" y1="{ly}" x2="{x2}" y2="{ly}" stroke="{c}" stroke-width="3"{dash}/><text x="{tx}" y="{ty}" font-size="15" fill="{INK}">{name}{suffix}</text>"#,
            ly = y - 4.0,
            x2 = x + 22.0,
            c = s.color,
            tx = x + 28.0,
            ty = y,
            name = escape(&s.name),
        );
    }
}

/// A bar chart: one bar of `width` x-units per (x, value), starting at x.
pub fn bar_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    x_ticks: XTicks,
    x_range: (f64, f64),
    width: f64,
    bars: &[(f64, f64)],
) -> Svg {
    if bars.is_empty() {
        return empty_plot(title, HEIGHT);
    }
    let (left, right) = (52.0, WIDTH - 24.0);
    let top_value = bars.iter().map(|b| b.1).fold(0.0, f64::max).max(1.0);
    let xs = Scale {
        d0: x_range.0,
        d1: x_range.1,
        r0: left,
        r1: right,
    };
    let ys = Scale {
        d0: 0.0,
        d1: top_value,
        r0: PLOT_BOTTOM,
        r1: TOP,
    };
    let mut out = String::new();
    open_svg(&mut out, title, PLOT_BOTTOM + 46.0, "plot");
    for t in nice_ticks(0.0, top_value, 4) {
        let y = ys.at(t);
        let _ = write!(
            out,
            r#"<line x1="{left}" y1="{y:.1}" x2="{right}" y2="{y:.1}" stroke="{GRID}"/><text x="{tx}" y="{ty:.1}" text-anchor="end" font-size="14" fill="{MUTED}">{label}</text>"#,
            tx = left - 6.0,
            ty = y + 4.0,
            label = escape(&short_number(t)),
        );
    }
    for &(x, v) in bars {
        let (bx0, bx1) = (xs.at(x), xs.at(x + width));
        let y = ys.at(v);
        let _ = write!(
            out,
            r##"<rect x="{bx:.1}" y="{y:.1}" width="{bw:.1}" height="{bh:.1}" fill="#2b56b8"><title>{label}</title></rect>"##,
            bx = bx0 + 0.5,
            bw = (bx1 - bx0 - 1.0).max(1.0),
            bh = (PLOT_BOTTOM - y).max(0.0),
            label = escape(&short_number(v)),
        );
    }
    for t in nice_ticks(x_range.0, x_range.1, 5) {
        let x = xs.at(t);
        let _ = write!(
            out,
            r#"<text x="{x:.1}" y="{ty}" text-anchor="middle" font-size="14" fill="{MUTED}">{label}</text>"#,
            ty = PLOT_BOTTOM + 18.0,
            label = escape(&x_tick_label(x_ticks, t)),
        );
    }
    let _ = write!(
        out,
        r#"<line x1="{left}" y1="{PLOT_BOTTOM}" x2="{right}" y2="{PLOT_BOTTOM}" stroke="{MUTED}"/><text x="{x}" y="{y}" text-anchor="middle" font-size="14" fill="{INK}">{xl}</text><text transform="translate(12 {ym}) rotate(-90)" text-anchor="middle" font-size="14" fill="{INK}">{yl}</text></svg>"#,
        x = (left + right) / 2.0,
        y = PLOT_BOTTOM + 38.0,
        xl = escape(x_label),
        ym = (TOP + PLOT_BOTTOM) / 2.0,
        yl = escape(y_label),
    );
    Svg(out)
}

/// A small line without axes, for a table cell; `values` are equally spaced.
pub fn sparkline(title: &str, values: &[f64]) -> Svg {
    let (w, h) = (120.0, 28.0);
    let mut out = String::new();
    let _ = write!(
        out,
        r#"<svg xmlns="http://www.w3.org/2000/svg" class="spark" viewBox="0 0 {w} {h}" role="img" aria-label="{t}"><title>{t}</title>"#,
        t = escape(title)
    );
    let top = values.iter().copied().fold(0.0, f64::max);
    if values.len() > 1 && top > 0.0 {
        let step = w / (values.len() - 1) as f64;
        let pts: Vec<String> = values
            .iter()
            .enumerate()
            .map(|(i, v)| {
                format!(
                    "{:.1},{:.1}",
                    i as f64 * step,
                    h - 2.0 - v / top * (h - 4.0)
                )
            })
            .collect();
        let _ = write!(
            out,
            r##"<polyline fill="none" stroke="#2b56b8" stroke-width="1.5" points="{}"/>"##,
            pts.join(" ")
        );
    } else {
        let _ = write!(
            out,
            r#"<line x1="0" y1="{y}" x2="{w}" y2="{y}" stroke="{GRID}" stroke-width="1.5"/>"#,
            y = h - 2.0
        );
    }
    out.push_str("</svg>");
    Svg(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_in_a_plot_is_escaped() {
        let chart = LineChart {
            title: "<script>".into(),
            x_label: "a&b".into(),
            y_label: "\"y\"".into(),
            y2_label: String::new(),
            x_ticks: XTicks::Number,
            y_range: None,
            series: vec![Series::new("<b>", "#000", vec![(0.0, 1.0), (1.0, 2.0)])],
        };
        let svg = line_chart(&chart);
        assert!(!svg.as_str().contains("<script>"));
        assert!(!svg.as_str().contains("<b>"));
        assert!(svg.as_str().contains("&lt;b&gt;"));
        assert!(svg.as_str().contains("a&amp;b"));
    }

    /// A chart of one series, "s", without titles.
    fn one_series(points: Vec<(f64, f64)>) -> LineChart {
        LineChart {
            title: "t".into(),
            x_label: String::new(),
            y_label: String::new(),
            y2_label: String::new(),
            x_ticks: XTicks::Number,
            y_range: None,
            series: vec![Series::new("s", "#000", points)],
        }
    }

    /// 2,000 points in a plot 400-odd pixels wide draw as at most two vertices a column,
    /// and a one-point spike and dip are still drawn.
    #[test]
    fn a_long_series_draws_each_pixel_columns_extremes_only() {
        let points: Vec<(f64, f64)> = (0..2000)
            .map(|i| {
                let y = match i {
                    777 => -50.0,
                    1234 => 100.0,
                    _ => (i as f64 / 50.0).sin(),
                };
                (i as f64, y)
            })
            .collect();
        let svg = line_chart(&one_series(points));
        let svg = svg.as_str();
        let (_, rest) = svg.split_once(r#"points=""#).expect("a polyline");
        let (vertices, _) = rest.split_once('"').expect("closed");
        let vertices: Vec<(f64, f64)> = vertices
            .split(' ')
            .map(|xy| {
                let (x, y) = xy.split_once(',').expect("x,y");
                (x.parse().expect("x"), y.parse().expect("y"))
            })
            .collect();
        assert!(vertices.len() <= 2 * 430, "{} vertices", vertices.len());
        assert!(vertices.len() >= 400, "{} vertices", vertices.len());
        assert!(vertices.windows(2).all(|w| w[0].0 <= w[1].0), "x in order");
        assert!(vertices.iter().any(|v| v.1 == TOP), "the spike");
        assert!(vertices.iter().any(|v| v.1 == PLOT_BOTTOM), "the dip");
        assert!(!svg.contains("<circle"));
    }

    #[test]
    fn a_chart_without_points_says_no_data_yet() {
        let svg = line_chart(&one_series(vec![]));
        assert!(svg.as_str().starts_with("<svg"));
        assert!(svg.as_str().contains("no data yet"));
    }

    #[test]
    fn two_axes_draw_both_series_and_name_the_empty_one() {
        let chart = LineChart {
            title: "returns".into(),
            x_label: "env steps".into(),
            y_label: "true".into(),
            y2_label: "predicted".into(),
            x_ticks: XTicks::Number,
            y_range: None,
            series: vec![
                Series::new("true", "#000", vec![(0.0, 10.0), (100.0, 500.0)]),
                Series::new("predicted", "#f00", vec![(0.0, -1.0), (100.0, 3.0)]).on_right(),
                Series::new("eval", "#0f0", vec![]),
            ],
        };
        let svg = line_chart(&chart);
        assert_eq!(svg.as_str().matches("<polyline").count(), 2);
        assert!(svg.as_str().contains("(right axis)"));
        assert!(svg.as_str().contains("eval — no data yet"));
    }

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        let t = nice_ticks(0.0, 1.0, 5);
        let want = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0];
        assert_eq!(t.len(), want.len(), "{t:?}");
        assert!(
            t.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-9),
            "{t:?}"
        );
        let t = nice_ticks(-213.0, 498.0, 5);
        assert!(t.iter().all(|v| (v / 100.0).fract().abs() < 1e-9), "{t:?}");
        assert_eq!(short_number(12_500.0), "12.5k");
        assert_eq!(short_number(2_000_000.0), "2M");
        assert_eq!(short_number(0.25), "0.25");
        assert_eq!(short_number(-0.0), "0");
    }
}
