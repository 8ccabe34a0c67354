//! Small PNG plotting helpers shared by every stage (EKF traces, FOV error maps, width curves,
//! precision curves). Built on plotters' bitmap backend with the embedded DejaVu Sans font
//! (`assets/fonts/DejaVuSans.ttf`, registered once as `"sans-serif"`), so plots render the
//! same on any machine without system fonts.
//!
//! Every helper renders into memory and writes the PNG atomically ([`crate::io::AtomicFile`]:
//! a temporary name in the same directory, then a rename), so a reader never sees half a plot.
//! Non-finite points are dropped, as are non-positive values on a log axis; an empty plot
//! (nothing left to draw) is an error, not a blank image.

use crate::io::AtomicFile;
use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};
use std::path::Path;
use std::sync::Once;
use thiserror::Error;

/// Why a plot could not be written; every message is one line naming the file.
#[derive(Debug, Error)]
pub enum PlotError {
    /// No finite point (or, on a log axis, no positive one) was left to draw.
    #[error("{0}: nothing to plot (no finite points)")]
    Empty(String),
    /// The plotting backend failed while drawing.
    #[error("{file}: drawing failed: {message}")]
    Draw { file: String, message: String },
    /// The image could not be encoded as PNG.
    #[error("{file}: PNG encoding failed: {message}")]
    Encode { file: String, message: String },
    /// The PNG file could not be written.
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
}

type Result<T> = std::result::Result<T, PlotError>;

/// Default image size \[px\].
pub const SIZE: (u32, u32) = (1000, 640);

static FONT: Once = Once::new();

/// Register the embedded font as `"sans-serif"` (idempotent, thread safe).
pub fn ensure_font() {
    FONT.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");
        // The embedded file is a valid TrueType font; a failure here would be a packaging bug
        // and is surfaced as missing text rather than a panic.
        let _ = register_font("sans-serif", FontStyle::Normal, bytes);
    });
}

/// Series colours: distinct, readable on white, in a fixed order.
pub const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(23, 190, 207),
    RGBColor(140, 86, 75),
    RGBColor(127, 127, 127),
];

/// Value → colour on the viridis scale (matplotlib's default), `t` clamped to [0, 1].
pub fn viridis(t: f64) -> RGBColor {
    const STOPS: [(u8, u8, u8); 8] = [
        (68, 1, 84),
        (70, 50, 127),
        (54, 92, 141),
        (39, 127, 143),
        (31, 162, 136),
        (74, 194, 110),
        (160, 219, 57),
        (254, 232, 37),
    ];
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let x = t * (STOPS.len() - 1) as f64;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f64;
    let mix = |a: u8, b: u8| (a as f64 + f * (b as f64 - a as f64)).round() as u8;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// Axis range of finite values with a small margin; a degenerate range is widened.
fn padded_range(values: impl Iterator<Item = f64>, log: bool) -> Option<(f64, f64)> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite() && (!log || *v > 0.0)) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if lo > hi {
        return None;
    }
    if log {
        let (l, h) = (lo.log10(), hi.log10());
        let pad = ((h - l) * 0.05).max(0.05);
        return Some((10f64.powf(l - pad), 10f64.powf(h + pad)));
    }
    let span = hi - lo;
    let pad = if span > 0.0 { 0.04 * span } else { lo.abs().max(1.0) * 0.05 };
    Some((lo - pad, hi + pad))
}

/// Encode an RGB buffer as PNG and write it atomically to `path`.
fn write_png(path: &Path, buf: &[u8], (w, h): (u32, u32)) -> Result<()> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    use image::ImageEncoder;
    let name = path.to_string_lossy().into_owned();
    let mut file = AtomicFile::create(&name)?;
    // One filter (Paeth) for every row rather than the adaptive choice among five: a calibration
    // map of 940 x 820 encodes in 3.0 ms instead of 4.6 ms, 2.7 % larger.
    PngEncoder::new_with_quality(&mut file, CompressionType::Fast, FilterType::Paeth)
        .write_image(buf, w, h, image::ExtendedColorType::Rgb8)
        .map_err(|e| PlotError::Encode { file: name.clone(), message: e.to_string() })?;
    file.commit()?;
    Ok(())
}

/// Turn a plotters drawing error into one line.
fn draw_err<E: std::fmt::Display>(path: &Path) -> impl Fn(E) -> PlotError + '_ {
    move |e| PlotError::Draw { file: path.display().to_string(), message: e.to_string() }
}

/// A line plot of one or more named series `(label, [(x, y)])`, linear or logarithmic y axis.
///
/// Series are drawn in [`PALETTE`] order with a legend. A series with an empty label has no
/// legend entry and continues the previous series' colour (e.g. the second of a pair of bound
/// lines). With `log_y`, points with `y <= 0` are dropped. Writes a PNG of [`SIZE`] atomically.
pub fn line_plot(
    path: impl AsRef<Path>,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(&str, Vec<(f64, f64)>)],
    log_y: bool,
) -> Result<()> {
    xy_plot(path.as_ref(), title, (x_label, y_label), series, log_y, true)
}

/// [`line_plot`] with every point a dot and no lines: scattered designs (Monte Carlo draws,
/// the points of a multi-key grid against one key).
pub fn scatter_plot(
    path: impl AsRef<Path>,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(&str, Vec<(f64, f64)>)],
    log_y: bool,
) -> Result<()> {
    xy_plot(path.as_ref(), title, (x_label, y_label), series, log_y, false)
}

fn xy_plot(
    path: &Path,
    title: &str,
    (x_label, y_label): (&str, &str),
    series: &[(&str, Vec<(f64, f64)>)],
    log_y: bool,
    lines: bool,
) -> Result<()> {
    ensure_font();
    let keep = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite() && (!log_y || y > 0.0);
    let clean: Vec<(&str, Vec<(f64, f64)>)> =
        series.iter().map(|(n, pts)| (*n, pts.iter().copied().filter(keep).collect())).collect();
    let all = || clean.iter().flat_map(|(_, p)| p.iter());
    let (Some(xr), Some(yr)) = (padded_range(all().map(|p| p.0), false), padded_range(all().map(|p| p.1), log_y))
    else {
        return Err(PlotError::Empty(path.display().to_string()));
    };
    let mut buf = vec![255u8; (SIZE.0 * SIZE.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err(path))?;
        let mut cb = ChartBuilder::on(&root);
        cb.caption(title, ("sans-serif", 24)).margin(14).x_label_area_size(48).y_label_area_size(90);
        if log_y {
            let mut chart = cb.build_cartesian_2d(xr.0..xr.1, (yr.0..yr.1).log_scale()).map_err(draw_err(path))?;
            chart
                .configure_mesh()
                .x_desc(x_label)
                .y_desc(y_label)
                .y_label_formatter(&|v| decade_label(*v))
                .label_style(("sans-serif", 15))
                .draw()
                .map_err(draw_err(path))?;
            draw_series_lines(&mut chart, &clean, path, lines)?;
        } else {
            let mut chart = cb.build_cartesian_2d(xr.0..xr.1, yr.0..yr.1).map_err(draw_err(path))?;
            let zero = 1e-9 * yr.0.abs().max(yr.1.abs());
            chart
                .configure_mesh()
                .x_desc(x_label)
                .y_desc(y_label)
                .y_label_formatter(&|v| format_tick(if v.abs() < zero { 0.0 } else { *v }))
                .label_style(("sans-serif", 15))
                .draw()
                .map_err(draw_err(path))?;
            draw_series_lines(&mut chart, &clean, path, lines)?;
        }
        root.present().map_err(draw_err(path))?;
    }
    write_png(path, &buf, SIZE)
}

/// Tick text of a log axis: `1e-3`-style at exact decades, the mantissa (2, 5) elsewhere.
fn decade_label(v: f64) -> String {
    if !(v > 0.0) {
        return String::new();
    }
    let e = v.log10();
    if (e - e.round()).abs() < 1e-6 {
        format!("1e{}", e.round() as i32)
    } else {
        // Only 2 and 5 between decades: every minor tick labelled would be unreadable.
        let m = (v / 10f64.powf(e.floor())).round();
        if m == 2.0 || m == 5.0 {
            format!("{m:.0}e{}", e.floor() as i32)
        } else {
            String::new()
        }
    }
}

/// Compact tick text: plain for ordinary magnitudes, exponent form for tiny or huge ones.
fn format_tick(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-2..1e4).contains(&a) {
        format!("{v:.1e}")
    } else {
        format!("{v:.3}").trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

fn draw_series_lines<'a, DB, CT>(
    chart: &mut ChartContext<'a, DB, CT>,
    series: &[(&str, Vec<(f64, f64)>)],
    path: &Path,
    lines: bool,
) -> Result<()>
where
    DB: DrawingBackend + 'a,
    CT: CoordTranslate<From = (f64, f64)>,
{
    let mut labelled = false;
    let mut slot = 0usize;
    for (i, (name, pts)) in series.iter().enumerate() {
        if i > 0 && !name.is_empty() {
            slot += 1;
        }
        let color = PALETTE[slot % PALETTE.len()];
        let style = ShapeStyle { color: color.to_rgba(), filled: false, stroke_width: 2 };
        let drawn = if lines {
            chart.draw_series(LineSeries::new(pts.iter().copied(), style)).map_err(draw_err(path))?
        } else {
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled()))).map_err(draw_err(path))?
        };
        if !name.is_empty() {
            labelled = true;
            drawn.label(*name).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(3)));
        }
    }
    if labelled {
        let corner = emptiest_corner(chart.plotting_area(), series, lines);
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 15))
            .position(corner)
            .draw()
            .map_err(draw_err(path))?;
    }
    Ok(())
}

/// The legend corner that covers the fewest data points (a legend must hide no curve).
fn emptiest_corner<DB, CT>(
    area: &DrawingArea<DB, CT>,
    series: &[(&str, Vec<(f64, f64)>)],
    lines: bool,
) -> SeriesLabelPosition
where
    DB: DrawingBackend,
    CT: CoordTranslate<From = (f64, f64)>,
{
    let (xs, ys) = area.get_pixel_range();
    let (w, h) = ((xs.end - xs.start) as f64, (ys.end - ys.start) as f64);
    let corners = [
        (SeriesLabelPosition::UpperRight, 0.62, 0.0),
        (SeriesLabelPosition::UpperLeft, 0.0, 0.0),
        (SeriesLabelPosition::LowerRight, 0.62, 0.62),
        (SeriesLabelPosition::LowerLeft, 0.0, 0.62),
    ];
    let covered = |fx: f64, fy: f64| {
        let (bx, by) = (xs.start as f64 + fx * w, ys.start as f64 + fy * h);
        // Points along every segment, not only its ends: a line may cross a corner between samples.
        let inside = |pt: (f64, f64)| {
            let (px, py) = area.map_coordinate(&pt);
            let (px, py) = (px as f64, py as f64);
            px >= bx && px <= bx + 0.38 * w && py >= by && py <= by + 0.38 * h
        };
        let dots = series.iter().filter(|_| !lines).flat_map(|(_, p)| p.iter().copied());
        series
            .iter()
            .filter(|_| lines)
            .flat_map(|(_, p)| p.windows(2))
            .flat_map(|seg| {
                (0..=16).map(move |k| {
                    let f = k as f64 / 16.0;
                    (seg[0].0 + f * (seg[1].0 - seg[0].0), seg[0].1 + f * (seg[1].1 - seg[0].1))
                })
            })
            .chain(dots)
            .filter(|&pt| inside(pt))
            .count()
    };
    corners
        .into_iter()
        .min_by_key(|&(_, fx, fy)| covered(fx, fy))
        .map(|c| c.0)
        .unwrap_or(SeriesLabelPosition::UpperRight)
}

/// A colour-coded scatter map: every `(x, y, value)` drawn as a filled dot whose colour is
/// `value` on the viridis scale between the smallest and largest finite value, with a colour
/// bar labelled `value_label` (its unit included, e.g. "error \[mrad\]"). Points whose value is
/// not finite (a failed centre, no detection) are drawn as grey crosses and counted on the bar.
/// Used for field-of-view maps (x, y = zeta cos(azimuth), zeta sin(azimuth) in degrees).
/// Writes a PNG atomically; the axes share one scale so circles stay round.
pub fn scatter_map(
    path: impl AsRef<Path>,
    title: &str,
    x_label: &str,
    y_label: &str,
    value_label: &str,
    points: &[(f64, f64, f64)],
) -> Result<()> {
    scatter_map_on(path, title, x_label, y_label, value_label, points, None)
}

/// The colour range of [`scatter_map_on`]: the finite values' span, or `None`.
pub fn value_range(points: &[(f64, f64, f64)]) -> Option<(f64, f64)> {
    let (lo, hi) = points
        .iter()
        .filter(|p| p.2.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.2), b.max(p.2)));
    (lo <= hi).then_some((lo, hi))
}

/// [`scatter_map`] on a given colour range (`None`: the points' own), so that sibling maps
/// (before and after calibration) share one scale; values outside the range take its end colours.
pub fn scatter_map_on(
    path: impl AsRef<Path>,
    title: &str,
    x_label: &str,
    y_label: &str,
    value_label: &str,
    points: &[(f64, f64, f64)],
    range: Option<(f64, f64)>,
) -> Result<()> {
    ensure_font();
    let path = path.as_ref();
    let pts: Vec<(f64, f64, f64)> = points.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
    let Some((vmin, vmax)) = range.or_else(|| value_range(&pts)) else {
        return Err(PlotError::Empty(path.display().to_string()));
    };
    let missing = pts.iter().filter(|p| !p.2.is_finite()).count();
    let half = pts.iter().map(|p| p.0.abs().max(p.1.abs())).fold(0.0, f64::max).max(1e-12) * 1.05;
    let size = (940u32, 820u32);
    let mut buf = vec![255u8; (size.0 * size.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err(path))?;
        let (map_area, bar_area) = root.split_horizontally(size.0 - 130);
        let mut chart = ChartBuilder::on(&map_area)
            .caption(title, ("sans-serif", 20))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(60)
            .build_cartesian_2d(-half..half, -half..half)
            .map_err(draw_err(path))?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .label_style(("sans-serif", 15))
            .draw()
            .map_err(draw_err(path))?;
        let scale = ColourScale::new(vmin, vmax);
        let dots = pts
            .iter()
            .filter(|p| p.2.is_finite())
            .map(|&(x, y, v)| Circle::new((x, y), 4, viridis(scale.t(v)).filled()));
        chart.draw_series(dots).map_err(draw_err(path))?;
        let grey = RGBColor(150, 150, 150);
        let crosses =
            pts.iter().filter(|p| !p.2.is_finite()).map(|&(x, y, _)| Cross::new((x, y), 5, grey.stroke_width(2)));
        chart.draw_series(crosses).map_err(draw_err(path))?;
        colour_bar(&bar_area, value_label, &scale, missing, path)?;
        root.present().map_err(draw_err(path))?;
    }
    write_png(path, &buf, size)
}

/// A heat map of a two-key grid: cell `z[ix][iy]` coloured on the viridis scale over the
/// rectangle around `(xs[ix], ys[iy])` (edges half way to the neighbours), with a colour bar
/// labelled `value_label` (unit included) and, on grids up to 12 × 12, each cell's value written
/// in it. Non-finite cells are grey and counted on the bar. Writes a PNG atomically.
#[allow(clippy::too_many_arguments)]
pub fn heat_map(
    path: impl AsRef<Path>,
    title: &str,
    x_label: &str,
    y_label: &str,
    value_label: &str,
    xs: &[f64],
    ys: &[f64],
    z: &[Vec<f64>],
) -> Result<()> {
    ensure_font();
    let path = path.as_ref();
    let vals: Vec<(f64, f64, f64)> =
        xs.iter().enumerate().flat_map(|(i, &x)| ys.iter().enumerate().map(move |(j, &y)| (x, y, z[i][j]))).collect();
    let Some((vmin, vmax)) = value_range(&vals) else {
        return Err(PlotError::Empty(path.display().to_string()));
    };
    let edges = |v: &[f64]| -> Vec<f64> {
        let n = v.len();
        let half = |a: f64, b: f64| 0.5 * (a + b);
        let step = if n > 1 { v[1] - v[0] } else { v[0].abs().max(1e-12) * 0.1 };
        let last = if n > 1 { v[n - 1] - v[n - 2] } else { step };
        let mut e = vec![v[0] - 0.5 * step];
        e.extend(v.windows(2).map(|w| half(w[0], w[1])));
        e.push(v[n - 1] + 0.5 * last);
        e
    };
    let (ex, ey) = (edges(xs), edges(ys));
    let (xr, yr) = ((ex[0], ex[ex.len() - 1]), (ey[0], ey[ey.len() - 1]));
    let missing = vals.iter().filter(|v| !v.2.is_finite()).count();
    let size = (1040u32, 780u32);
    let mut buf = vec![255u8; (size.0 * size.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err(path))?;
        let (map_area, bar_area) = root.split_horizontally(size.0 - 150);
        let mut chart = ChartBuilder::on(&map_area)
            .caption(title, ("sans-serif", 20))
            .margin(14)
            .x_label_area_size(48)
            .y_label_area_size(90)
            .build_cartesian_2d(xr.0.min(xr.1)..xr.0.max(xr.1), yr.0.min(yr.1)..yr.0.max(yr.1))
            .map_err(draw_err(path))?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .x_label_formatter(&|v| format_tick(*v))
            .y_label_formatter(&|v| format_tick(*v))
            .label_style(("sans-serif", 15))
            .draw()
            .map_err(draw_err(path))?;
        let scale = ColourScale::new(vmin, vmax);
        let grey = RGBColor(190, 190, 190);
        let cells = (0..xs.len()).flat_map(|i| (0..ys.len()).map(move |j| (i, j)));
        let rects = cells.clone().map(|(i, j)| {
            let v = z[i][j];
            let c = if v.is_finite() { viridis(scale.t(v)) } else { grey };
            Rectangle::new([(ex[i], ey[j]), (ex[i + 1], ey[j + 1])], c.filled())
        });
        chart.draw_series(rects).map_err(draw_err(path))?;
        if xs.len() <= 12 && ys.len() <= 12 {
            let text = cells.filter(|&(i, j)| z[i][j].is_finite()).map(|(i, j)| {
                let t = scale.t(z[i][j]);
                let ink = if t > 0.6 { BLACK } else { WHITE };
                let style = ("sans-serif", 13).into_font().color(&ink).pos(plotters::style::text_anchor::Pos::new(
                    plotters::style::text_anchor::HPos::Center,
                    plotters::style::text_anchor::VPos::Center,
                ));
                Text::new(format_tick(z[i][j]), (xs[i], ys[j]), style)
            });
            chart.draw_series(text).map_err(draw_err(path))?;
        }
        colour_bar(&bar_area, value_label, &scale, missing, path)?;
        root.present().map_err(draw_err(path))?;
    }
    write_png(path, &buf, size)
}

/// Value → position on the colour bar: linear, or logarithmic when the values are positive and
/// span more than two decades (errors before and after a calibration on one bar).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColourScale {
    pub lo: f64,
    pub hi: f64,
    pub log: bool,
}

impl ColourScale {
    /// The scale for values in `[lo, hi]`.
    pub fn new(lo: f64, hi: f64) -> ColourScale {
        ColourScale { lo, hi, log: lo > 0.0 && hi / lo > 100.0 }
    }

    /// Position of `v` in [0, 1] (clamped).
    pub fn t(&self, v: f64) -> f64 {
        let t = if self.log {
            (v.max(self.lo).ln() - self.lo.ln()) / (self.hi.ln() - self.lo.ln())
        } else if self.hi > self.lo {
            (v - self.lo) / (self.hi - self.lo)
        } else {
            0.5
        };
        t.clamp(0.0, 1.0)
    }

    /// The value at position `t`.
    pub fn value(&self, t: f64) -> f64 {
        if self.log {
            (self.lo.ln() + t * (self.hi.ln() - self.lo.ln())).exp()
        } else {
            self.lo + t * (self.hi - self.lo)
        }
    }
}

/// A vertical viridis bar from the scale's low end (bottom) to its high end (top) with five
/// labelled ticks, the quantity and unit above it (with "log scale" when it is one), and the
/// count of points without a value below it.
fn colour_bar<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    label: &str,
    scale: &ColourScale,
    missing: usize,
    path: &Path,
) -> Result<()> {
    let (w, h) = area.dim_in_pixel();
    let (top, bottom) = (70i32, h as i32 - 90);
    let (x0, x1) = (12i32, 40i32);
    let font = ("sans-serif", 14).into_font();
    area.draw(&Text::new(label.to_string(), (4, 30), font.clone())).map_err(draw_err(path))?;
    if scale.log {
        area.draw(&Text::new("log scale", (4, 48), font.clone())).map_err(draw_err(path))?;
    }
    let rows = (bottom - top).max(1);
    for k in 0..rows {
        let t = 1.0 - k as f64 / rows as f64;
        let rect = Rectangle::new([(x0, top + k), (x1, top + k + 1)], viridis(t).filled());
        area.draw(&rect).map_err(draw_err(path))?;
    }
    area.draw(&Rectangle::new([(x0, top), (x1, bottom)], BLACK.stroke_width(1))).map_err(draw_err(path))?;
    for i in 0..5 {
        let f = i as f64 / 4.0;
        let y = bottom - (f * rows as f64).round() as i32;
        let v = scale.value(f);
        area.draw(&PathElement::new(vec![(x1, y), (x1 + 5, y)], BLACK)).map_err(draw_err(path))?;
        area.draw(&Text::new(format_tick(v), (x1 + 8, y - 7), font.clone())).map_err(draw_err(path))?;
    }
    if missing > 0 {
        let note = format!("x: {missing} without value");
        area.draw(&Text::new(note, (4, bottom + 24), font.clone())).map_err(draw_err(path))?;
    }
    let _ = w;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn viridis_ends_and_middle() {
        assert_eq!(viridis(0.0), RGBColor(68, 1, 84));
        assert_eq!(viridis(1.0), RGBColor(254, 232, 37));
        assert_eq!(viridis(-3.0), viridis(0.0));
        assert_eq!(viridis(f64::NAN), viridis(0.0));
        // Half way between stop 3 and 4 (t = 3.5 / 7).
        assert_eq!(viridis(0.5), RGBColor(35, 145, 140));
    }

    #[test]
    fn ranges_drop_bad_values() {
        let r = padded_range([1.0, f64::NAN, 3.0].into_iter(), false).unwrap();
        assert!((r.0 - 0.92).abs() < 1e-12 && (r.1 - 3.08).abs() < 1e-12, "{r:?}");
        let r = padded_range([-1.0, 0.0, 1e-3, 1e-1].into_iter(), true).unwrap();
        assert!(r.0 < 1e-3 && r.0 > 5e-4 && r.1 > 1e-1 && r.1 < 2e-1, "{r:?}");
        assert!(padded_range([f64::NAN].into_iter(), false).is_none());
    }

    #[test]
    fn log_ticks_name_their_decade() {
        assert_eq!(decade_label(1e-3), "1e-3");
        assert_eq!(decade_label(100.0), "1e2");
        assert_eq!(decade_label(5e-4), "5e-4");
        assert_eq!(decade_label(7e-4), "");
        assert_eq!(decade_label(0.0), "");
    }

    #[test]
    fn colour_scales_round_trip_and_go_log_over_two_decades() {
        let lin = ColourScale::new(1.0, 5.0);
        let log = ColourScale::new(1e-3, 1.0);
        assert!(!lin.log && log.log);
        for s in [lin, log] {
            for t in [0.0, 0.25, 0.5, 1.0] {
                assert!((s.t(s.value(t)) - t).abs() < 1e-12);
            }
        }
        assert!((log.t(0.031_622_776_601_683_79) - 0.5).abs() < 1e-12, "a decade and a half is half way");
        assert_eq!(lin.t(-3.0), 0.0);
    }

    #[test]
    fn plots_write_valid_pngs_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("l.png");
        let s = vec![("a", (0..50).map(|i| (i as f64, (i as f64 * 0.2).sin() + 1.5)).collect())];
        line_plot(&p, "t", "x", "y", &s, true).unwrap();
        let img = image::open(&p).unwrap();
        assert_eq!((img.width(), img.height()), SIZE);
        let m = dir.path().join("m.png");
        scatter_map(&m, "map", "x", "y", "v", &[(0.0, 0.0, 1.0), (1.0, 1.0, 2.0)]).unwrap();
        assert!(image::open(&m).is_ok());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2, "temporary file left behind");
        let e = line_plot(dir.path().join("e.png"), "t", "x", "y", &[("a", vec![(0.0, -1.0)])], true).unwrap_err();
        assert!(e.to_string().contains("nothing to plot"), "{e}");
    }

    #[test]
    fn heat_maps_write_and_refuse_empty_grids() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("h.png");
        let z = vec![vec![1.0, 2.0, f64::NAN], vec![3.0, 4.0, 5.0]];
        heat_map(&p, "t", "x [m]", "y [m]", "v [mrad]", &[1e-3, 2e-3], &[0.1, 0.2, 0.4], &z).unwrap();
        assert_eq!(image::open(&p).unwrap().width(), 1040);
        let nan = vec![vec![f64::NAN]];
        assert!(matches!(
            heat_map(dir.path().join("e.png"), "t", "x", "y", "v", &[1.0], &[1.0], &nan),
            Err(PlotError::Empty(_))
        ));
    }

    #[test]
    fn empty_maps_name_their_file() {
        let e = scatter_map("dir/m.png", "t", "x", "y", "v", &[(f64::NAN, 0.0, 1.0)]).unwrap_err();
        assert!(matches!(e, PlotError::Empty(_)), "{e:?}");
        assert_eq!(e.to_string(), "dir/m.png: nothing to plot (no finite points)");
    }
}
