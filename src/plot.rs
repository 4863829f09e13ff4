//! Plots of tracking errors, drawn with [`plotters`] into an [`RgbImage`] (bitmap backend; plotters' font is the
//! crate's embedded [`viz::FONT_TTF`](crate::viz::FONT_TTF), registered through its `ab_glyph` feature, and the
//! labels are drawn with the same font by [`viz`](crate::viz): no system font is read and the pixels are the
//! same on every machine): line charts ([`line_chart`]; per-frame errors of a run and of a baseline, [`errors_chart`];
//! robustness curves) and grouped bar charts ([`bar_chart`]; a Table-1 cell per metric and model).
//!
//! Every function checks its input and returns [`Error::InvalidInput`] for an empty or inconsistent chart;
//! drawing failures are [`Error::Plot`].

use crate::metrics::FrameRecord;
use crate::viz::FONT_TTF;
use crate::{Error, Result};
use image::RgbImage;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;
use std::sync::OnceLock;

/// The font family every plot uses (the embedded DejaVu Sans, registered under this name).
const FAMILY: &str = "sans-serif";

/// Colours of the series, in order (the first eight of matplotlib's "tab10").
pub const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
];

/// One curve of a [`LineChart`].
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Its legend entry.
    pub label: String,
    /// `(x, y)` points in drawing order; non-finite points are left out.
    pub points: Vec<(f64, f64)>,
    /// Its colour.
    pub color: [u8; 3],
    /// Dashed instead of solid.
    pub dashed: bool,
    /// A dot at every point (for curves of a few points, such as robustness levels).
    pub markers: bool,
}

/// A line chart: curves on shared axes with a legend.
#[derive(Debug, Clone, PartialEq)]
pub struct LineChart {
    /// The caption above the chart.
    pub title: String,
    /// The x axis' description.
    pub x_label: String,
    /// The y axis' description.
    pub y_label: String,
    /// The curves.
    pub series: Vec<Series>,
    /// Width in pixels (at least 200).
    pub width: u32,
    /// Height in pixels (at least 150).
    pub height: u32,
}

/// A grouped bar chart: one sub-chart per group (each with its own y scale), one bar per series in each.
#[derive(Debug, Clone, PartialEq)]
pub struct BarChart {
    /// The caption above the chart.
    pub title: String,
    /// The y axis' description of every group (e.g. "cm").
    pub y_label: String,
    /// The groups (e.g. the metrics D_corr, D_chamf, D_nocs).
    pub groups: Vec<String>,
    /// `(legend entry, one value per group)`; a NaN value is a missing bar.
    pub series: Vec<(String, Vec<f64>)>,
    /// Width in pixels (at least 200).
    pub width: u32,
    /// Height in pixels (at least 150).
    pub height: u32,
}

/// Width of [`errors_chart`]'s picture (px).
pub const ERRORS_W: u32 = 960;
/// Height of [`errors_chart`]'s picture (px).
pub const ERRORS_H: u32 = 440;

fn plot_err(e: impl std::fmt::Display) -> Error {
    Error::Plot(e.to_string())
}

/// Registers the embedded font with plotters (once per process).
fn register_font() -> Result<()> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT_TTF).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(Error::Plot(
            "the embedded font does not register with plotters".into(),
        ))
    }
}

fn check_size(width: u32, height: u32) -> Result<()> {
    if width < 200 || height < 150 || width > 8192 || height > 8192 {
        return Err(Error::invalid(format!(
            "plot size {width}×{height}: expected 200–8192 × 150–8192 pixels"
        )));
    }
    Ok(())
}

/// Draws into a white `width`×`height` RGB buffer and returns it as an image.
fn render(
    width: u32,
    height: u32,
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<()>,
) -> Result<RgbImage> {
    register_font()?;
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer_and_format(&mut buf, (width, height))
            .map_err(plot_err)?
            .into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        draw(&root)?;
        root.present().map_err(plot_err)?;
    }
    RgbImage::from_raw(width, height, buf).ok_or_else(|| Error::Plot("buffer size".into()))
}

fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// Pads a degenerate range (all values equal) to a drawable one.
fn padded(lo: f64, hi: f64) -> (f64, f64) {
    if hi > lo {
        (lo, hi)
    } else {
        (lo - 0.5, hi + 0.5)
    }
}

/// Height (px) of the band above a chart that holds its title.
const TITLE_BAND: u32 = 34;
/// Width (px) of the column right of a line chart that holds its legend.
const LEGEND_W: u32 = 250;

/// Draws a chart's title centred in its top band. All text of a chart — title, legend, group names, tick labels,
/// axis descriptions, bar values — is drawn with the crate's own text drawing
/// ([`viz::draw_label`](crate::viz::draw_label)) after plotters has drawn the axes, grid and marks: plotters
/// 0.3's ab_glyph layout ignores glyph bearings, which misplaces "_" and "." (D_corr, 0.25).
fn draw_title(img: &mut RgbImage, title: &str) -> Result<()> {
    let w = img.width();
    let tw = crate::viz::label_width(17.0, title)?.min(w.saturating_sub(16));
    let x = (w - tw) / 2;
    crate::viz::draw_label(
        img,
        (x as i32, 8),
        17.0,
        [0, 0, 0],
        title,
        w.saturating_sub(16),
    )
}

/// A legend line sample, solid or dashed, `len` pixels long from `(x, y)`.
fn legend_line(img: &mut RgbImage, (x, y): (f32, f32), len: f32, color: [u8; 3], dashed: bool) {
    let step = if dashed { 9.0 } else { len };
    let mut a = 0.0;
    while a < len {
        let b = (a + if dashed { 6.0 } else { len }).min(len);
        for dy in [0.0, 1.0] {
            imageproc::drawing::draw_line_segment_mut(
                img,
                (x + a, y + dy),
                (x + b, y + dy),
                image::Rgb(color),
            );
        }
        a += step;
    }
}

/// Round tick values inside `[lo, hi]` — multiples of 1, 2 or 5 × 10^k, at most about `n` of them — with their
/// labels, every label with the decimals the step needs (0.5, 0.6; 0.002, 0.004; 10, 20).
fn nice_ticks(lo: f64, hi: f64, n: usize) -> Vec<(f64, String)> {
    let span = hi - lo;
    if !span.is_finite() || span <= 0.0 {
        return vec![(lo, format!("{lo}"))];
    }
    let raw = span / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|&s| s >= raw * (1.0 - 1e-9))
        .unwrap_or(10.0 * mag);
    let decimals = ((-step.log10().floor()).max(0.0) as usize).min(12);
    let scale = 10f64.powi(decimals as i32);
    let (first, last) = (
        (lo / step - 1e-9).ceil() as i64,
        (hi / step + 1e-9).floor() as i64,
    );
    (first..=last)
        .map(|k| {
            let v = (k as f64 * step * scale).round() / scale;
            let v = if v == 0.0 { 0.0 } else { v };
            (v, format!("{v:.decimals$}"))
        })
        .collect()
}

type Chart2d<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Where a chart's text goes, in pixels of the whole picture, drawn after plotters is done (see [`draw_title`]).
#[derive(Default)]
struct AxisText {
    /// `(x, y, text)`: a tick label centred below `(x, y)`.
    below: Vec<(i32, i32, String)>,
    /// `(x, y, text)`: a tick label right-aligned left of `(x, y)`.
    left: Vec<(i32, i32, String)>,
    /// `(x, y, text)`: a label centred on and just above `(x, y)` (bar values).
    above: Vec<(i32, i32, String)>,
    /// The x axis' description, centred below the ticks, and the plotting area's pixel ranges.
    x_desc: Option<(String, std::ops::Range<i32>, std::ops::Range<i32>)>,
    /// The y axes' descriptions (one per sub-chart), rotated, left of the ticks.
    y_desc: Vec<(String, std::ops::Range<i32>, std::ops::Range<i32>)>,
}

/// Draws the axes of `c` (no plotters text), light grid lines at round ticks (`x_ticks` of them on x, none for
/// `0`) and notes where their labels go.
fn axes(
    c: &mut Chart2d<'_, '_>,
    x_ticks: usize,
    y_ticks: usize,
    text: &mut AxisText,
) -> Result<()> {
    c.configure_mesh()
        .disable_mesh()
        .set_all_tick_mark_size(0)
        .x_label_formatter(&|_| String::new())
        .y_label_formatter(&|_| String::new())
        .draw()
        .map_err(plot_err)?;
    let (xr, yr) = (c.x_range(), c.y_range());
    let grid = RGBColor(228, 228, 228);
    for (y, label) in nice_ticks(yr.start, yr.end, y_ticks) {
        c.draw_series(std::iter::once(PathElement::new(
            vec![(xr.start, y), (xr.end, y)],
            grid,
        )))
        .map_err(plot_err)?;
        let (px, py) = c.backend_coord(&(xr.start, y));
        text.left.push((px - 6, py, label));
    }
    if x_ticks > 0 {
        for (x, label) in nice_ticks(xr.start, xr.end, x_ticks) {
            c.draw_series(std::iter::once(PathElement::new(
                vec![(x, yr.start), (x, yr.end)],
                grid,
            )))
            .map_err(plot_err)?;
            let (px, py) = c.backend_coord(&(x, yr.start));
            text.below.push((px, py + 6, label));
        }
    }
    Ok(())
}

/// Draws what [`axes`] and the charts noted, with the crate's text drawing.
fn draw_axis_text(img: &mut RgbImage, text: &AxisText) -> Result<()> {
    use crate::viz::{draw_label, label_width};
    let ink = [40, 40, 40];
    for (x, y, t) in &text.below {
        let w = label_width(12.0, t)? as i32;
        draw_label(img, (x - w / 2, *y), 12.0, ink, t, 200)?;
    }
    for (x, y, t) in &text.left {
        let w = label_width(12.0, t)? as i32;
        draw_label(img, (x - w, y - 8), 12.0, ink, t, 200)?;
    }
    for (x, y, t) in &text.above {
        let w = label_width(12.0, t)? as i32;
        draw_label(img, (x - w / 2, y - 17), 12.0, [0, 0, 0], t, 200)?;
    }
    if let Some((t, xr, yr)) = &text.x_desc {
        let w = label_width(14.0, t)? as i32;
        draw_label(
            img,
            ((xr.start + xr.end) / 2 - w / 2, yr.end + 22),
            14.0,
            [0, 0, 0],
            t,
            img.width(),
        )?;
    }
    for (t, xr, yr) in &text.y_desc {
        // Drawn level into a strip, turned a quarter counter-clockwise, pasted left of the tick labels.
        let w = label_width(14.0, t)?.min(yr.len() as u32).max(1);
        let mut strip = RgbImage::from_pixel(w + 4, 18, image::Rgb([255, 255, 255]));
        draw_label(&mut strip, (2, 1), 14.0, [0, 0, 0], t, w)?;
        let turned = image::imageops::rotate270(&strip);
        let y = (yr.start + yr.end) / 2 - turned.height() as i32 / 2;
        image::imageops::overlay(img, &turned, i64::from(xr.start - 56), i64::from(y));
    }
    Ok(())
}

/// Draws `chart`: the curves on shared axes, the title above and the legend in a column on the right. An empty
/// chart (no series, or no finite point in any) and a bad size are [`Error::InvalidInput`].
pub fn line_chart(chart: &LineChart) -> Result<RgbImage> {
    check_size(chart.width, chart.height)?;
    if chart.width < LEGEND_W + 200 {
        return Err(Error::invalid(format!(
            "line chart width {}: at least {} pixels (the legend takes {LEGEND_W})",
            chart.width,
            LEGEND_W + 200
        )));
    }
    let finite = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite();
    let series: Vec<(&Series, Vec<(f64, f64)>)> = chart
        .series
        .iter()
        .map(|s| {
            (
                s,
                s.points.iter().copied().filter(finite).collect::<Vec<_>>(),
            )
        })
        .filter(|(_, p)| !p.is_empty())
        .collect();
    if series.is_empty() {
        return Err(Error::invalid(format!(
            "line chart {:?}: no series with a finite point",
            chart.title
        )));
    }
    let all = series.iter().flat_map(|(_, p)| p.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, 0f64, 0f64);
    for &(x, y) in all {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    let (x0, x1) = padded(x0, x1);
    let (y0, y1) = padded(y0, y1 * 1.08);
    let mut text = AxisText::default();
    let mut img = render(chart.width, chart.height, |root| {
        let (area, _) = root.split_horizontally(chart.width - LEGEND_W);
        let mut c = ChartBuilder::on(&area)
            .margin(12)
            .margin_top(TITLE_BAND)
            .x_label_area_size(42)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(plot_err)?;
        axes(&mut c, 10, 8, &mut text)?;
        let (xr, yr) = c.plotting_area().get_pixel_range();
        text.x_desc = Some((chart.x_label.clone(), xr.clone(), yr.clone()));
        text.y_desc.push((chart.y_label.clone(), xr, yr));
        for (s, pts) in &series {
            let color = rgb(s.color);
            let style = color.stroke_width(2);
            if s.dashed {
                c.draw_series(DashedLineSeries::new(pts.iter().copied(), 6, 4, style))
                    .map_err(plot_err)?;
            } else {
                c.draw_series(LineSeries::new(pts.iter().copied(), style))
                    .map_err(plot_err)?;
            }
            if s.markers {
                c.draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                    .map_err(plot_err)?;
            }
        }
        Ok(())
    })?;
    draw_title(&mut img, &chart.title)?;
    draw_axis_text(&mut img, &text)?;
    let x = (chart.width - LEGEND_W + 8) as f32;
    let rows = ((chart.height - TITLE_BAND - 8) / 18) as usize;
    for (i, (s, _)) in series.iter().enumerate().take(rows) {
        let y = (TITLE_BAND + 12 + 18 * i as u32) as f32;
        let label = if i + 1 == rows && series.len() > rows {
            format!("… and {} more", series.len() - i)
        } else {
            legend_line(&mut img, (x, y + 7.0), 28.0, s.color, s.dashed);
            s.label.clone()
        };
        crate::viz::draw_label(
            &mut img,
            (x as i32 + 36, y as i32),
            13.0,
            [0, 0, 0],
            &label,
            LEGEND_W - 48,
        )?;
    }
    Ok(img)
}

/// Draws `chart`: the title, a legend row (a swatch and a name per series), and one bar sub-chart per group
/// under its name, each bar labelled with its value. No group, no series, a series without one value per group,
/// an infinite value, no finite value at all and a bad size are [`Error::InvalidInput`].
pub fn bar_chart(chart: &BarChart) -> Result<RgbImage> {
    check_size(chart.width, chart.height)?;
    let bad = |why: String| {
        Err(Error::invalid(format!(
            "bar chart {:?}: {why}",
            chart.title
        )))
    };
    if chart.groups.is_empty() {
        return bad("no groups".into());
    }
    if chart.series.is_empty() {
        return bad("no series".into());
    }
    for (name, v) in &chart.series {
        if v.len() != chart.groups.len() {
            return bad(format!(
                "series {name:?} has {} values for {} groups",
                v.len(),
                chart.groups.len()
            ));
        }
        if v.iter().any(|x| x.is_infinite()) {
            return bad(format!("series {name:?} has an infinite value"));
        }
    }
    if chart
        .series
        .iter()
        .all(|(_, v)| v.iter().all(|x| x.is_nan()))
    {
        return bad("no finite value".into());
    }
    // The legend's rows: where each swatch goes, wrapped to the width.
    let mut spots = Vec::new();
    let (mut x, mut y) = (12u32, TITLE_BAND);
    for (name, _) in &chart.series {
        let w = 20 + crate::viz::label_width(13.0, name)?.min(chart.width / 2) + 18;
        if x > 12 && x + w > chart.width - 12 {
            (x, y) = (12, y + 20);
        }
        spots.push((x, y));
        x += w;
    }
    let top = (y + 24 + 24).min(chart.height - 80);
    let n = chart.series.len();
    let groups = chart.groups.len() as u32;
    let mut text = AxisText::default();
    let mut img = render(chart.width, chart.height, |root| {
        let (_, body) = root.split_vertically(top);
        let areas = body.split_evenly((1, chart.groups.len()));
        for (g, area) in areas.iter().enumerate() {
            let values: Vec<f64> = chart.series.iter().map(|(_, v)| v[g]).collect();
            let hi = values
                .iter()
                .copied()
                .filter(|v| v.is_finite())
                .fold(0f64, f64::max);
            let lo = values
                .iter()
                .copied()
                .filter(|v| v.is_finite())
                .fold(0f64, f64::min);
            let (y0, y1) = padded(lo * 1.1, hi * 1.15);
            let mut c = ChartBuilder::on(area)
                .margin(10)
                .x_label_area_size(6)
                .y_label_area_size(50)
                .build_cartesian_2d(0f64..n as f64, y0..y1)
                .map_err(plot_err)?;
            axes(&mut c, 0, 6, &mut text)?;
            let (xr, yr) = c.plotting_area().get_pixel_range();
            text.y_desc.push((chart.y_label.clone(), xr, yr));
            for (s, &v) in values.iter().enumerate().filter(|(_, v)| v.is_finite()) {
                let color = rgb(PALETTE[s % PALETTE.len()]);
                let (l, r) = (s as f64 + 0.14, s as f64 + 0.86);
                c.draw_series(std::iter::once(Rectangle::new(
                    [(l, 0.0), (r, v)],
                    color.filled(),
                )))
                .map_err(plot_err)?;
                let (px, py) = c.backend_coord(&(s as f64 + 0.5, v.max(0.0)));
                text.above.push((px, py, format!("{v:.2}")));
            }
        }
        Ok(())
    })?;
    draw_title(&mut img, &chart.title)?;
    draw_axis_text(&mut img, &text)?;
    for ((name, _), (i, &(x, y))) in chart.series.iter().zip(spots.iter().enumerate()) {
        let color = image::Rgb(PALETTE[i % PALETTE.len()]);
        let r = imageproc::rect::Rect::at(x as i32, y as i32 + 2).of_size(14, 12);
        imageproc::drawing::draw_filled_rect_mut(&mut img, r, color);
        crate::viz::draw_label(
            &mut img,
            (x as i32 + 20, y as i32),
            13.0,
            [0, 0, 0],
            name,
            chart.width / 2,
        )?;
    }
    // Each group's name, centred over its sub-chart.
    let gw = chart.width / groups;
    for (g, name) in chart.groups.iter().enumerate() {
        let tw = crate::viz::label_width(15.0, name)?.min(gw);
        let x = g as u32 * gw + (gw - tw) / 2;
        crate::viz::draw_label(
            &mut img,
            (x as i32, top as i32 - 22),
            15.0,
            [0, 0, 0],
            name,
            gw,
        )?;
    }
    Ok(img)
}

/// Per-frame errors of one or more runs of the same video on shared axes: D_corr, D_chamf and D_nocs (cm) against
/// the tracked step, one colour per metric, the first run solid and the others (e.g. the nn-propagation baseline)
/// dashed. `runs` are `(name, records)`; no run, or only runs without records, is [`Error::InvalidInput`].
pub fn errors_chart(title: &str, runs: &[(&str, &[FrameRecord])]) -> Result<RgbImage> {
    if runs.iter().all(|(_, r)| r.is_empty()) {
        return Err(Error::invalid("errors chart of no frames"));
    }
    type Metric = fn(&FrameRecord) -> f64;
    let metrics: [(&str, Metric, [u8; 3]); 3] = [
        ("D_corr", |r| r.d_corr, PALETTE[3]),
        ("D_chamf", |r| r.d_chamf, PALETTE[0]),
        ("D_nocs", |r| r.d_nocs, PALETTE[2]),
    ];
    let mut series = Vec::new();
    for (i, (name, records)) in runs.iter().enumerate() {
        for (m, value, color) in metrics {
            series.push(Series {
                label: format!("{name} {m}"),
                points: records
                    .iter()
                    .enumerate()
                    .map(|(k, r)| ((k + 1) as f64, 100.0 * value(r)))
                    .collect(),
                color,
                dashed: i > 0,
                markers: false,
            });
        }
    }
    line_chart(&LineChart {
        title: title.into(),
        x_label: "tracked frame (step after the first frame)".into(),
        y_label: "error (cm)".into(),
        series,
        width: ERRORS_W,
        height: ERRORS_H,
    })
}

#[cfg(test)]
mod tests {
    use super::nice_ticks;

    #[test]
    fn ticks_are_round_inside_the_range_and_labelled_with_the_step_decimals() {
        let labels = |lo, hi, n| -> Vec<String> {
            nice_ticks(lo, hi, n).into_iter().map(|(_, l)| l).collect()
        };
        assert_eq!(labels(0.0, 10.0, 5), ["0", "2", "4", "6", "8", "10"]);
        assert_eq!(
            labels(0.5, 1.0, 5),
            ["0.5", "0.6", "0.7", "0.8", "0.9", "1.0"]
        );
        assert_eq!(
            labels(0.0, 0.012, 6),
            ["0.000", "0.002", "0.004", "0.006", "0.008", "0.010", "0.012"]
        );
        assert_eq!(labels(-1.0, 1.0, 4), ["-1.0", "-0.5", "0.0", "0.5", "1.0"]);
        assert_eq!(nice_ticks(0.5, 1.0, 5)[1].0, 0.6);
        assert_eq!(nice_ticks(1.0, 1.0, 5).len(), 1);
        assert_eq!(nice_ticks(0.0, f64::NAN, 5).len(), 1);
    }
}
