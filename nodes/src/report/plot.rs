//! Plots of one metric against another, one series per label value (per
//! method, say), like the dissertation's figures 4.2, 4.4 and 4.7: SVG for
//! documents and PNG for a quick look, both from the same drawing code.

use super::table::Table;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// What to plot, as written in a `Report`'s `plots` list.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlotSpec {
    /// Output path without extension; `.svg` and `.png` are written.
    pub file: PathBuf,
    pub x: String,
    pub y: String,
    /// The label whose values make the series (a sweep variable, `template` or `node`).
    #[serde(default = "default_series")]
    pub series: String,
    /// Only rows whose labels have these values.
    #[serde(default)]
    pub select: BTreeMap<String, String>,
    #[serde(default)]
    pub log_x: bool,
    #[serde(default)]
    pub log_y: bool,
    #[serde(default)]
    pub title: Option<String>,
    /// Axis labels; by default the metric's name and unit.
    #[serde(default)]
    pub x_label: Option<String>,
    #[serde(default)]
    pub y_label: Option<String>,
    #[serde(default)]
    pub legend: Legend,
    /// The label written beside each point (a sweep variable such as `rank`);
    /// by default the first variable other than the series' that varies.
    #[serde(default)]
    pub point_label: Option<String>,
}

fn default_series() -> String {
    "template".into()
}

impl PlotSpec {
    /// Whether the plot shows a timing (and so differs from run to run).
    pub fn is_timing(&self) -> bool {
        meso_engine::Metrics::is_timing(&self.x) || meso_engine::Metrics::is_timing(&self.y)
    }
}

/// A plot's points, grouped into series in first-seen order, sorted by x.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    /// Per point, the value of the plot's point label (empty when there is none).
    pub tags: Vec<String>,
}

/// Why a plot could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("plot {file}: no row has finite `{x}` and `{y}`{log} (rows: {rows})")]
    NoPoints { file: String, x: String, y: String, log: &'static str, rows: usize },
    #[error("plot {file}: drawing failed: {reason}")]
    Draw { file: String, reason: String },
}

/// The series of `spec` from `table`; points that a log axis cannot show are dropped.
pub fn series(spec: &PlotSpec, table: &Table) -> Result<Vec<Series>, PlotError> {
    let mut out: Vec<Series> = Vec::new();
    let tag_key = point_label(spec, table);
    for r in table.rows.iter().filter(|r| r.matches(&spec.select)) {
        let (Some(&x), Some(&y)) = (r.metrics.get(&spec.x), r.metrics.get(&spec.y)) else { continue };
        let shown = |v: f64, log: bool| v.is_finite() && (!log || v > 0.0);
        if !shown(x, spec.log_x) || !shown(y, spec.log_y) {
            continue;
        }
        let name = r.label(&spec.series).unwrap_or("(none)").to_string();
        let tag = tag_key.as_deref().and_then(|k| r.label(k)).map(|v| v.to_string()).unwrap_or_default();
        match out.iter_mut().find(|s| s.name == name) {
            Some(s) => {
                s.points.push((x, y));
                s.tags.push(tag);
            }
            None => out.push(Series { name, points: vec![(x, y)], tags: vec![tag] }),
        }
    }
    if out.is_empty() {
        return Err(PlotError::NoPoints {
            file: spec.file.display().to_string(),
            x: spec.x.clone(),
            y: spec.y.clone(),
            log: if spec.log_x || spec.log_y { " (positive on log axes)" } else { "" },
            rows: table.rows.len(),
        });
    }
    for s in &mut out {
        let mut order: Vec<usize> = (0..s.points.len()).collect();
        order.sort_by(|&a, &b| {
            let (pa, pb) = (s.points[a], s.points[b]);
            pa.0.total_cmp(&pb.0).then(pa.1.total_cmp(&pb.1))
        });
        s.points = order.iter().map(|&i| s.points[i]).collect();
        s.tags = order.iter().map(|&i| std::mem::take(&mut s.tags[i])).collect();
    }
    Ok(out)
}

/// The label written beside each point: the spec's, else [`varying_label`].
pub fn point_label(spec: &PlotSpec, table: &Table) -> Option<String> {
    spec.point_label.clone().or_else(|| varying_label(spec, table))
}

/// The first sweep variable, other than the series' and the selected ones,
/// that takes more than one value among the plotted rows: what a reader
/// needs beside each point to tell them apart (the rank along a curve).
fn varying_label(spec: &PlotSpec, table: &Table) -> Option<String> {
    let rows: Vec<_> = table.rows.iter().filter(|r| r.matches(&spec.select)).collect();
    let fixed = |k: &str| k == "sweep" || k == "template" || k == spec.series || spec.select.contains_key(k);
    let first = rows.first()?;
    first.labels.iter().map(|(k, _)| k).filter(|k| !fixed(k)).find_map(|k| {
        let v0 = first.label(k);
        rows.iter().any(|r| r.label(k) != v0).then(|| k.clone())
    })
}

/// The default axis label: what the metric is and its unit.
pub fn axis_label(metric: &str) -> String {
    let known = match metric {
        "rmse" => Some("RMSE (mean per-texel RMS, linear radiance)"),
        "psnr_db" => Some("PSNR (dB)"),
        "compression_ratio" => Some("compression ratio (raw half-float / stored)"),
        "stored_bytes" => Some("stored size (bytes)"),
        "fit_seconds" => Some("fit time (s)"),
        "decode_ns_per_element" => Some("decode cost (ns per sample)"),
        "decode_ns_per_image" => Some("decode cost (ns per image)"),
        "decode_ns_per_image_batched" => Some("decode cost, batched (ns per image)"),
        _ => None,
    };
    if let Some(k) = known {
        return k.to_string();
    }
    let unit = if metric.ends_with("_seconds") {
        " (s)"
    } else if metric.ends_with("_ms") {
        " (ms)"
    } else if metric.ends_with("_ns") || metric.contains("_ns_per_") {
        " (ns)"
    } else if metric.ends_with("_bytes") {
        " (bytes)"
    } else if metric.ends_with("_db") {
        " (dB)"
    } else if metric.ends_with("_deg") {
        " (degrees)"
    } else {
        ""
    };
    format!("{}{unit}", metric.replace('_', " "))
}

const WIDTH: u32 = 800;
const HEIGHT: u32 = 560;

/// The plot as an SVG document.
pub fn svg(spec: &PlotSpec, table: &Table) -> Result<String, PlotError> {
    register_font();
    let s = series(spec, table)?;
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (WIDTH, HEIGHT)).into_drawing_area();
        draw(&root, spec, &s, point_label(spec, table).as_deref()).map_err(|e| draw_error(spec, e))?;
        root.present().map_err(|e| draw_error(spec, e))?;
    }
    Ok(out)
}

/// The plot as a PNG file's bytes.
pub fn png(spec: &PlotSpec, table: &Table) -> Result<Vec<u8>, PlotError> {
    register_font();
    let s = series(spec, table)?;
    let mut rgb = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (WIDTH, HEIGHT)).into_drawing_area();
        draw(&root, spec, &s, point_label(spec, table).as_deref()).map_err(|e| draw_error(spec, e))?;
        root.present().map_err(|e| draw_error(spec, e))?;
    }
    let mut bytes = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut bytes),
        &rgb,
        WIDTH,
        HEIGHT,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| PlotError::Draw { file: spec.file.display().to_string(), reason: e.to_string() })?;
    Ok(bytes)
}

fn draw_error(spec: &PlotSpec, e: impl std::fmt::Display) -> PlotError {
    PlotError::Draw { file: spec.file.display().to_string(), reason: e.to_string() }
}

/// Both backends lay text out (and the bitmap one draws it) with this font,
/// DejaVu Sans shipped in nodes/assets, so plots need no system fonts.
fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../../assets/DejaVuSans.ttf");
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .unwrap_or_else(|_| panic!("the shipped DejaVu Sans is a valid font"));
    });
}

/// Axis range padded by 5 % (multiplicatively on log axes).
fn range(values: impl Iterator<Item = f64>, log: bool) -> std::ops::Range<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values {
        let t = if log { v.log10() } else { v };
        lo = lo.min(t);
        hi = hi.max(t);
    }
    let (lo, hi) = if hi - lo < 1e-12 * hi.abs().max(1.0) {
        let pad = if log { 0.5 } else { hi.abs().max(1.0) * 0.1 };
        (lo - pad, hi + pad)
    } else {
        let pad = (hi - lo) * 0.05;
        (lo - pad, hi + pad)
    };
    if log {
        10f64.powf(lo)..10f64.powf(hi)
    } else {
        lo..hi
    }
}

fn tick(x: f64) -> String {
    if x != 0.0 && (x.abs() >= 1e5 || x.abs() < 1e-3) {
        format!("{x:.1e}")
    } else {
        let s = format!("{x:.4}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        if s.is_empty() || s == "-" || s == "-0" {
            "0".to_string()
        } else {
            s.to_string()
        }
    }
}

/// Tick positions on a log axis. Plotters labels only powers of ten, so an
/// axis whose data stays within one decade had no labels at all: take
/// 1-2-5 steps, then every integer mantissa, then evenly spaced round values,
/// whichever first gives at least three ticks.
fn log_ticks(r: &std::ops::Range<f64>) -> Vec<f64> {
    let (lo, hi) = (r.start.min(r.end), r.start.max(r.end));
    if !(lo > 0.0 && hi.is_finite()) {
        return Vec::new();
    }
    let inside = |mantissas: &[f64]| -> Vec<f64> {
        let (e0, e1) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
        let mut out = Vec::new();
        for e in e0..=e1 {
            for m in mantissas {
                let v = m * 10f64.powi(e);
                if v >= lo && v <= hi {
                    out.push(v);
                }
            }
        }
        out
    };
    for mantissas in [&[1.0][..], &[1.0, 2.0, 5.0], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]] {
        let t = inside(mantissas);
        if t.len() >= 3 {
            return thin(t, 12);
        }
    }
    linear_ticks(lo, hi)
}

/// About five round values between `lo` and `hi` (steps of 1, 2 or 5 times a power of ten).
fn linear_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let raw = (hi - lo) / 5.0;
    if !(raw > 0.0 && raw.is_finite()) {
        return vec![lo];
    }
    let p = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * p).find(|s| *s >= raw).unwrap_or(10.0 * p);
    let mut v = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while v <= hi && out.len() < 20 {
        out.push(v);
        v += step;
    }
    out
}

/// At most `max` of the ticks, evenly picked, so that labels do not overlap.
fn thin(t: Vec<f64>, max: usize) -> Vec<f64> {
    if t.len() <= max {
        return t;
    }
    let every = t.len().div_ceil(max);
    t.into_iter().step_by(every).collect()
}

/// Where the legend goes. By default in a panel beside the plot, where it
/// can never cover data; the inside corners remain for narrow layouts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Legend {
    #[default]
    Outside,
    UpperLeft,
    UpperRight,
    LowerLeft,
    LowerRight,
}

const LEGEND_WIDTH: u32 = 190;

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    spec: &PlotSpec,
    series: &[Series],
    tag_key: Option<&str>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    root.fill(&WHITE)?;
    let (area, panel) = match spec.legend {
        Legend::Outside => {
            let (a, b) = root.split_horizontally(WIDTH - LEGEND_WIDTH);
            (a, Some(b))
        }
        _ => (root.clone(), None),
    };
    let all = || series.iter().flat_map(|s| s.points.iter());
    let xr = range(all().map(|p| p.0), spec.log_x);
    let yr = range(all().map(|p| p.1), spec.log_y);
    let title = spec.title.clone().unwrap_or_else(|| format!("{} against {}", spec.y, spec.x));
    let log_note = |log: bool| if log { ", log scale" } else { "" };
    let x_desc = format!("{}{}", spec.x_label.clone().unwrap_or_else(|| axis_label(&spec.x)), log_note(spec.log_x));
    let y_desc = format!("{}{}", spec.y_label.clone().unwrap_or_else(|| axis_label(&spec.y)), log_note(spec.log_y));
    let inside = match spec.legend {
        Legend::Outside => None,
        Legend::UpperLeft => Some(SeriesLabelPosition::UpperLeft),
        Legend::UpperRight => Some(SeriesLabelPosition::UpperRight),
        Legend::LowerLeft => Some(SeriesLabelPosition::LowerLeft),
        Legend::LowerRight => Some(SeriesLabelPosition::LowerRight),
    };
    // Log and linear axes are different coordinate types; one body serves all four pairs.
    macro_rules! body {
        ($x:expr, $y:expr) => {{
            let mut chart = ChartBuilder::on(&area)
                .caption(title, ("sans-serif", 22))
                .margin(16)
                .x_label_area_size(48)
                .y_label_area_size(84)
                .build_cartesian_2d($x, $y)?;
            chart
                .configure_mesh()
                .x_desc(x_desc)
                .y_desc(y_desc)
                .x_label_formatter(&|v| tick(*v))
                .y_label_formatter(&|v| tick(*v))
                .label_style(("sans-serif", 14))
                .axis_desc_style(("sans-serif", 16))
                .draw()?;
            for (i, s) in series.iter().enumerate() {
                let colour = Palette99::pick(i).to_rgba();
                chart
                    .draw_series(LineSeries::new(s.points.iter().copied(), colour.stroke_width(2)))?
                    .label(s.name.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
                chart.draw_series(s.points.iter().map(|&p| Circle::new(p, 4, colour.filled())))?;
                chart.draw_series(s.points.iter().zip(&s.tags).filter(|(_, t)| !t.is_empty()).map(|(&p, t)| {
                    EmptyElement::at(p) + Text::new(t.clone(), (6, -16), ("sans-serif", 12).into_font().color(&colour))
                }))?;
            }
            if let Some(position) = inside {
                chart
                    .configure_series_labels()
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .label_font(("sans-serif", 14))
                    .position(position)
                    .draw()?;
            }
        }};
    }
    let log_axis = |r: std::ops::Range<f64>| {
        let ticks = log_ticks(&r);
        r.log_scale().with_key_points(ticks)
    };
    match (spec.log_x, spec.log_y) {
        (true, true) => body!(log_axis(xr), log_axis(yr)),
        (true, false) => body!(log_axis(xr), yr),
        (false, true) => body!(xr, log_axis(yr)),
        (false, false) => body!(xr, yr),
    }
    if let Some(panel) = panel {
        let tagged = series.iter().any(|s| s.tags.iter().any(|t| !t.is_empty()));
        draw_legend(&panel, series, if tagged { tag_key } else { None })?;
    }
    Ok(())
}

/// The legend in its own panel: a line and a dot per series in its colour,
/// and what the numbers beside the points are.
fn draw_legend<DB: DrawingBackend>(
    panel: &DrawingArea<DB, plotters::coord::Shift>,
    series: &[Series],
    tag_key: Option<&str>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let font = ("sans-serif", 14).into_font();
    let mut y = 64;
    for (i, s) in series.iter().enumerate() {
        let colour = Palette99::pick(i).to_rgba();
        panel.draw(&PathElement::new(vec![(6, y), (30, y)], colour.stroke_width(2)))?;
        panel.draw(&Circle::new((18, y), 4, colour.filled()))?;
        panel.draw(&Text::new(short(&s.name, 22), (38, y - 8), font.clone()))?;
        y += 22;
    }
    if let Some(key) = tag_key {
        panel.draw(&Text::new(short(&format!("numbers: {key}"), 24), (6, y + 10), ("sans-serif", 13).into_font()))?;
    }
    Ok(())
}

/// At most `n` characters, with an ellipsis when cut.
fn short(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        let mut t: String = s.chars().take(n - 1).collect();
        t.push('…');
        t
    }
}

#[cfg(test)]
mod tests {
    use super::super::table::Row;
    use super::*;
    use meso_engine::Metrics;

    fn table() -> Table {
        let mut rows = Vec::new();
        for (m, k) in [("Global", 1.0), ("Tensor", 2.0)] {
            for rank in [4.0, 8.0, 16.0] {
                let mut x = Metrics::new();
                x.set("compression_ratio", 1000.0 / rank).set("rmse", k * 0.1 / rank).set("fit_seconds", rank);
                rows.push(Row::new(&format!("s/fit[method={m},rank={rank}]"), &x));
            }
        }
        Table { rows }
    }

    fn spec() -> PlotSpec {
        ron::from_str(r#"(file: "p", x: "compression_ratio", y: "rmse", series: "method", log_x: true, log_y: true)"#)
            .unwrap()
    }

    #[test]
    fn series_group_by_label_and_sort_by_x() {
        let s = series(&spec(), &table()).unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!(s[0].name, "Global");
        assert_eq!(s[1].points, vec![(62.5, 0.0125), (125.0, 0.025), (250.0, 0.05)]);
        let mut sel = spec();
        sel.select.insert("method".into(), "Tensor".into());
        assert_eq!(series(&sel, &table()).unwrap().len(), 1);
        let mut missing = spec();
        missing.y = "rmsee".into();
        let e = series(&missing, &table()).unwrap_err().to_string();
        assert!(e.contains("no row has finite `compression_ratio` and `rmsee`"), "{e}");
    }

    #[test]
    fn svg_and_png_carry_labels_legend_and_units_and_are_deterministic() {
        let svg = svg(&spec(), &table()).unwrap();
        for text in ["Global", "Tensor", "RMSE (mean per-texel RMS, linear radiance), log scale", "compression ratio"] {
            assert!(svg.contains(text), "SVG lacks {text}");
        }
        let a = png(&spec(), &table()).unwrap();
        let b = png(&spec(), &table()).unwrap();
        assert_eq!(a, b);
        let img = image::load_from_memory(&a).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
        // Text and series were drawn: many dark and many coloured pixels, not a blank canvas.
        let dark = img.pixels().filter(|p| p.0.iter().all(|&c| c < 80)).count();
        let coloured = img.pixels().filter(|p| p.0.iter().max().unwrap() - p.0.iter().min().unwrap() > 100).count();
        assert!(dark > 2000 && coloured > 500, "dark {dark}, coloured {coloured}");
    }

    #[test]
    fn log_axes_within_one_decade_still_have_ticks() {
        // 0.0123..0.0187 holds no power of ten: plotters alone labels nothing.
        let t = log_ticks(&(0.0123..0.0187));
        assert!(t.len() >= 3, "{t:?}");
        assert!(t.iter().all(|v| (0.0123..=0.0187).contains(v)), "{t:?}");
        // Several decades: the powers of ten.
        assert_eq!(log_ticks(&(0.5..2000.0)), vec![1.0, 10.0, 100.0, 1000.0]);
        // Two decades: 1-2-5 steps between them.
        let t = log_ticks(&(15.0..90.0));
        assert_eq!(t, vec![20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0]);
        assert!(log_ticks(&(0.0..1.0)).is_empty());
    }

    #[test]
    fn points_are_labelled_with_the_varying_sweep_value() {
        let s = series(&spec(), &table()).unwrap();
        // Sorted by x (compression ratio falls with the rank), tags follow their points.
        assert_eq!(s[0].tags, vec!["16", "8", "4"]);
        assert_eq!(point_label(&spec(), &table()).as_deref(), Some("rank"));
        let mut named = spec();
        named.point_label = Some("method".into());
        assert_eq!(series(&named, &table()).unwrap()[1].tags, vec!["Tensor"; 3]);
        let svg = svg(&spec(), &table()).unwrap();
        assert!(text_x(&svg, "16").is_some() && text_x(&svg, "numbers: rank").is_some(), "point labels missing");
    }

    /// The x of the SVG text element whose content is `content`.
    fn text_x(svg: &str, content: &str) -> Option<f64> {
        svg.split("<text").skip(1).find_map(|t| {
            let (attrs, rest) = t.split_once('>')?;
            let body = rest.split("</text>").next()?.trim();
            (body == content).then(|| attrs.split("x=\"").nth(1)?.split('"').next()?.parse().ok())?
        })
    }

    #[test]
    fn the_default_legend_sits_beside_the_plot() {
        // Every series name is drawn right of the plotting area, where no data is.
        let svg = svg(&spec(), &table()).unwrap();
        for name in ["Global", "Tensor"] {
            let x = text_x(&svg, name).unwrap_or_else(|| panic!("no legend entry {name}"));
            assert!(x >= (WIDTH - LEGEND_WIDTH) as f64, "{name} at x={x}");
        }
    }

    #[test]
    fn ticks_read_as_values() {
        assert_eq!(tick(100.0), "100");
        assert_eq!(tick(0.1), "0.1");
        assert_eq!(tick(0.0125), "0.0125");
        assert_eq!(tick(1e-4), "1.0e-4");
        assert_eq!(tick(-0.0), "0");
    }
}
