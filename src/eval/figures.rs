//! PNG figures for `ac3 eval`: line plots (speed vs distance, acceleration split, reward curves),
//! panels of line plots stacked in one figure (speed and speed error), and grouped bar charts (one
//! group per scenario, one bar per controller).
//!
//! Text is rendered with the DejaVu Sans font bundled in `assets/fonts/` through `ab_glyph`, so a
//! fresh machine without fontconfig or freetype draws the same pixels as a developer's.
//!
//! Colors come from a fixed palette indexed by series position ([`series_color`]): series `i` of
//! every line plot and the `i`-th distinct controller of every bar chart share a color, so a
//! controller looks the same in every figure as long as callers pass controllers in one order.
//!
//! Files are written atomically (rendered to a temporary file in the destination directory, then
//! renamed), so a reader never sees a half-written PNG and a failed run leaves no partial file.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

/// Width and height of every single-panel figure [px].
pub const FIGURE_SIZE_PX: (u32, u32) = (1280, 800);

/// Height of each panel of a [`stacked_line_plots_png`] figure [px] (same width).
pub const PANEL_HEIGHT_PX: u32 = 550;

/// Font family name under which the bundled font is registered with plotters.
const FONT_FAMILY: &str = "sans-serif";

/// DejaVu Sans 2.37 (Bitstream Vera license, see `assets/fonts/DejaVuSans-LICENSE.txt`).
static FONT_TTF: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Okabe–Ito palette (distinguishable with the common color-vision deficiencies), yellow left out
/// because it is unreadable on white. Series beyond its length wrap around.
/// Vermillion and orange are far apart in the order, so that neighbouring controllers of a
/// table (series 1 and 3) are told apart at a glance.
const PALETTE: [(u8, u8, u8); 7] = [
    (0, 114, 178),   // blue
    (213, 94, 0),    // vermillion
    (0, 158, 115),   // bluish green
    (204, 121, 167), // reddish purple
    (230, 159, 0),   // orange
    (86, 180, 233),  // sky blue
    (0, 0, 0),       // black
];

/// RGB color of series `index` (wraps around after the palette's 7 colors).
pub fn series_color(index: usize) -> (u8, u8, u8) {
    PALETTE[index % PALETTE.len()]
}

fn palette_color(index: usize) -> RGBColor {
    let (r, g, b) = series_color(index);
    RGBColor(r, g, b)
}

/// One line of a [`LinePlot`]: `(x, y)` points in drawing order.
#[derive(Debug, Clone, Copy)]
pub struct Series<'a> {
    /// Legend entry.
    pub label: &'a str,
    /// Points `(x, y)`, drawn in the order given; all coordinates must be finite.
    pub points: &'a [(f64, f64)],
    /// Palette index of its color ([`series_color`]); `None`: the series' position. Give it
    /// when a figure shows a subset of the controllers, so each keeps its color.
    pub color: Option<usize>,
}

/// A line plot: title, axis labels (with units) and one or more series.
#[derive(Debug, Clone, Copy)]
pub struct LinePlot<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub series: &'a [Series<'a>],
}

/// How a panel of a [`stacked_line_plots_png`] figure is drawn besides its [`LinePlot`].
#[derive(Debug, Clone, Copy, Default)]
pub struct PanelStyle {
    /// Draw the legend (upper right, above the data). Panels of one figure share colors, so
    /// one legend is enough.
    pub legend: bool,
    /// Draw a black line at y = 0 (for error plots).
    pub zero_line: bool,
}

/// One bar of a [`BarGroup`].
#[derive(Debug, Clone, Copy)]
pub struct Bar<'a> {
    /// Legend entry; picks the color.
    pub label: &'a str,
    pub value: f64,
    /// Drawn pale with a dagger after its value (e.g. an episode that did not finish).
    pub marked: bool,
}

/// One group of a grouped bar chart (one scenario): bars left to right.
#[derive(Debug, Clone, Copy)]
pub struct BarGroup<'a> {
    /// Group name written under the bars.
    pub group: &'a str,
    pub bars: &'a [Bar<'a>],
}

/// A grouped bar chart: title, y axis label (with unit), groups, and the note explaining marked
/// bars (written under the chart when a bar is marked).
#[derive(Debug, Clone, Copy)]
pub struct BarChart<'a> {
    pub title: &'a str,
    pub y_label: &'a str,
    pub groups: &'a [BarGroup<'a>],
    pub marked_note: &'a str,
    /// Top of the y axis when a few bars would otherwise squash the rest: taller bars are cut
    /// there (a white break near their top, `↑` before their true value). `None`, or a value
    /// at or above the tallest bar: no cut.
    pub cut_above: Option<f64>,
}

/// Why a figure was not written. Every variant names the destination file.
#[derive(Debug, thiserror::Error)]
pub enum FigureError {
    /// No series / groups, or only empty ones.
    #[error("{}: nothing to plot: {what}", .path.display())]
    Empty { path: PathBuf, what: String },
    /// A coordinate or bar value is NaN or infinite.
    #[error("{}: {what} is not finite ({value})", .path.display())]
    NonFinite {
        path: PathBuf,
        what: String,
        value: f64,
    },
    /// The path has no file name component (e.g. `/` or `..`).
    #[error("{}: not a file path", .path.display())]
    NotAFile { path: PathBuf },
    /// The bundled font could not be parsed (a corrupted build).
    #[error("{}: bundled font cannot be loaded", .path.display())]
    Font { path: PathBuf },
    /// Rendering or encoding failed (includes failing to create the temporary file).
    #[error("{}: cannot draw figure: {message}", .path.display())]
    Draw { path: PathBuf, message: String },
    /// Moving the finished temporary file into place failed.
    #[error("{}: cannot write: {source}", .path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Registers the bundled font once per process.
fn ensure_font(path: &Path) -> Result<(), FigureError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT_FAMILY, FontStyle::Normal, FONT_TTF).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(FigureError::Font {
            path: path.to_path_buf(),
        })
    }
}

fn draw_error(path: &Path, e: impl std::fmt::Display) -> FigureError {
    FigureError::Draw {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn check_finite(path: &Path, what: impl FnOnce() -> String, value: f64) -> Result<(), FigureError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(FigureError::NonFinite {
            path: path.to_path_buf(),
            what: what(),
            value,
        })
    }
}

/// Renders through `draw` into a temporary `.png` next to `path`, then renames it onto `path`.
fn write_png_atomic(
    path: &Path,
    size_px: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), FigureError>,
) -> Result<(), FigureError> {
    // A process-wide counter keeps concurrent writers of the same path (threads) apart.
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    ensure_font(path)?;
    let name = path.file_name().ok_or_else(|| FigureError::NotAFile {
        path: path.to_path_buf(),
    })?;
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    // The backend picks the encoder from the extension, hence the trailing `.png`.
    let tmp = dir.join(format!(
        ".{}.tmp{}-{}.png",
        name.to_string_lossy(),
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let rendered = (|| {
        let root = BitMapBackend::new(&tmp, size_px).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_error(path, e))?;
        draw(&root)?;
        root.present().map_err(|e| draw_error(path, e))
    })();
    let result = rendered.and_then(|()| {
        std::fs::rename(&tmp, path).map_err(|source| FigureError::Io {
            path: path.to_path_buf(),
            source,
        })
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Axis range `[lo, hi]` padded by `margin` of its span; a degenerate span is widened so that
/// plotters gets a non-empty range.
fn padded_range(lo: f64, hi: f64, margin: f64) -> (f64, f64) {
    let span = hi - lo;
    if span > 0.0 && span.is_finite() {
        (lo - margin * span, hi + margin * span)
    } else {
        let half = if lo == 0.0 { 1.0 } else { 0.05 * lo.abs() };
        (lo - half, hi + half)
    }
}

/// Raises `hi` so that the top band of a plotting area `plot_height_px` tall, tall enough for a
/// legend of `entries` rows, holds no data: the legend (upper right) then never hides a line.
fn with_legend_headroom(lo: f64, hi: f64, entries: usize, plot_height_px: f64) -> f64 {
    let fraction = ((entries as f64 * 24.0 + 30.0) / plot_height_px.max(1.0)).min(0.5);
    (hi - fraction * lo) / (1.0 - fraction)
}

/// Tick label formatter for an axis spanning `span`: one digit finer than a tenth of the span,
/// and never "-0.0".
fn tick_formatter(span: f64) -> impl Fn(&f64) -> String {
    let decimals = (-(span / 10.0).log10().floor()).clamp(0.0, 12.0) as usize;
    move |v: &f64| {
        let scale = 10f64.powi(decimals as i32);
        let mut r = (v * scale).round() / scale;
        if r == 0.0 {
            r = 0.0; // turns -0.0 into 0.0
        }
        format!("{r:.decimals$}")
    }
}

fn text(size: f64) -> TextStyle<'static> {
    (FONT_FAMILY, size).into_font().color(&BLACK)
}

/// `((x_min, x_max), (y_min, y_max))` of a line plot's points.
type DataRanges = ((f64, f64), (f64, f64));

/// The finite data range of a plot's points, or `Empty`.
fn line_ranges(path: &Path, plot: &LinePlot<'_>) -> Result<DataRanges, FigureError> {
    let mut x_min = f64::INFINITY;
    let mut x_max = f64::NEG_INFINITY;
    let mut y_min = f64::INFINITY;
    let mut y_max = f64::NEG_INFINITY;
    for s in plot.series {
        for (i, &(x, y)) in s.points.iter().enumerate() {
            check_finite(path, || format!("series '{}' point {i} x", s.label), x)?;
            check_finite(path, || format!("series '{}' point {i} y", s.label), y)?;
            x_min = x_min.min(x);
            x_max = x_max.max(x);
            y_min = y_min.min(y);
            y_max = y_max.max(y);
        }
    }
    if x_min > x_max {
        return Err(FigureError::Empty {
            path: path.to_path_buf(),
            what: format!("line plot '{}' has no points", plot.title),
        });
    }
    Ok(((x_min, x_max), (y_min, y_max)))
}

/// Draws one line plot into `area` (checked by [`line_ranges`] first).
fn draw_line_plot(
    path: &Path,
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    plot: &LinePlot<'_>,
    style: PanelStyle,
    ranges: DataRanges,
) -> Result<(), FigureError> {
    let ((x_min, x_max), (y_min, y_max)) = ranges;
    let (x_lo, x_hi) = padded_range(x_min, x_max, 0.0);
    let (y_lo, y_hi) = padded_range(y_min, y_max, 0.05);
    let height_px = f64::from(area.dim_in_pixel().1);
    let y_hi = if style.legend {
        // The plotting area is the panel minus caption and x label area (~150 px).
        with_legend_headroom(y_lo, y_hi, plot.series.len(), height_px - 150.0)
    } else {
        y_hi
    };
    let x_fmt = tick_formatter(x_hi - x_lo);
    let y_fmt = tick_formatter(y_hi - y_lo);
    let de = |e| draw_error(path, e);
    let mut chart = ChartBuilder::on(area)
        .caption(plot.title, text(30.0))
        .margin(20)
        // Room for the last x tick label, centred on the right edge.
        .margin_right(45)
        .x_label_area_size(60)
        .y_label_area_size(90)
        .build_cartesian_2d(x_lo..x_hi, y_lo..y_hi)
        .map_err(de)?;
    chart
        .configure_mesh()
        .x_desc(plot.x_label)
        .y_desc(plot.y_label)
        .x_label_formatter(&x_fmt)
        .y_label_formatter(&y_fmt)
        .label_style(text(18.0))
        .axis_desc_style(text(22.0))
        .light_line_style(RGBColor(235, 235, 235))
        .bold_line_style(RGBColor(200, 200, 200))
        .draw()
        .map_err(de)?;
    if style.zero_line && y_lo < 0.0 && y_hi > 0.0 {
        chart
            .draw_series(std::iter::once(PathElement::new(
                [(x_lo, 0.0), (x_hi, 0.0)],
                BLACK.stroke_width(1),
            )))
            .map_err(de)?;
    }
    for (i, s) in plot.series.iter().enumerate() {
        let color = palette_color(s.color.unwrap_or(i));
        let line = color.stroke_width(2);
        let drawn = if s.points.len() == 1 {
            // A lone point has no line segment; mark it so it is not invisible.
            chart
                .draw_series(std::iter::once(Circle::new(s.points[0], 4, color.filled())))
                .map_err(de)?
        } else {
            chart
                .draw_series(LineSeries::new(s.points.iter().copied(), line))
                .map_err(de)?
        };
        drawn
            .label(s.label)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 24, y)], line));
    }
    if style.legend {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font(text(18.0))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.5))
            .draw()
            .map_err(de)?;
    }
    Ok(())
}

/// Writes a line plot as a PNG of [`FIGURE_SIZE_PX`] to `path`.
///
/// Series `i` is drawn in [`series_color`]`(i)` and listed in the legend. Fails (without creating
/// `path`) if there is no point at all or a coordinate is not finite.
pub fn line_plot_png(path: &Path, plot: &LinePlot<'_>) -> Result<(), FigureError> {
    let ranges = line_ranges(path, plot)?;
    let style = PanelStyle {
        legend: true,
        zero_line: false,
    };
    write_png_atomic(path, FIGURE_SIZE_PX, |root| {
        draw_line_plot(path, root, plot, style, ranges)
    })
}

/// Writes line plots stacked top to bottom in one PNG, each panel [`FIGURE_SIZE_PX`]`.0` ×
/// [`PANEL_HEIGHT_PX`], each with its own title, axes and [`PanelStyle`]. Series `i` has
/// [`series_color`]`(i)` in every panel, so pass the series in the same order in each. Fails
/// (without creating `path`) if there is no panel, a panel has no point, or a coordinate is not
/// finite.
pub fn stacked_line_plots_png(
    path: &Path,
    panels: &[(LinePlot<'_>, PanelStyle)],
) -> Result<(), FigureError> {
    if panels.is_empty() {
        return Err(FigureError::Empty {
            path: path.to_path_buf(),
            what: "no panel".into(),
        });
    }
    let ranges = panels
        .iter()
        .map(|(plot, _)| line_ranges(path, plot))
        .collect::<Result<Vec<_>, _>>()?;
    let size = (FIGURE_SIZE_PX.0, PANEL_HEIGHT_PX * panels.len() as u32);
    write_png_atomic(path, size, |root| {
        let areas = root.split_evenly((panels.len(), 1));
        for ((area, (plot, style)), r) in areas.iter().zip(panels).zip(ranges) {
            draw_line_plot(path, area, plot, *style, r)?;
        }
        Ok(())
    })
}

/// Value labels of a bar chart: font size and orientation that keep neighbouring labels apart.
#[derive(Debug, Clone, Copy, PartialEq)]
enum ValueLabels {
    /// Horizontal, centred above the bar.
    Horizontal(f64),
    /// Rotated to read bottom to top, one text line per bar (for narrow bars).
    Vertical(f64),
    /// Bars too narrow for any readable label.
    None,
}

/// Smallest value-label font size [px] drawn; narrower bars get no labels.
const MIN_VALUE_FONT_PX: f64 = 10.0;

/// Picks [`ValueLabels`] for bars `pitch_px` apart whose longest label is `widest_px` wide at
/// 14 px: horizontal if every label fits its bar's slot, else vertical with the font shrunk until
/// a text line (≈ the font size) fits the slot, else none. Labels then never overlap each other.
fn value_labels(pitch_px: f64, widest_px: f64) -> ValueLabels {
    if widest_px + 4.0 <= pitch_px {
        ValueLabels::Horizontal(14.0)
    } else {
        let size = (pitch_px - 2.0).min(14.0).floor();
        if size >= MIN_VALUE_FONT_PX {
            ValueLabels::Vertical(size)
        } else {
            ValueLabels::None
        }
    }
}

/// Writes a grouped bar chart as a PNG of [`FIGURE_SIZE_PX`] to `path`: one cluster per
/// [`BarGroup`], one bar per [`Bar`] with its value written above it.
///
/// A bar label's color is [`series_color`] of the order in which that label first appears
/// across the groups, so the same controller has the same color in every group and the legend
/// lists each label once. Value labels are horizontal when they fit the bar's width, else
/// rotated (one text line per bar), else left out (bars narrower than a 10 px line): they never
/// overlap each other, a bar, or the legend. Marked bars are drawn pale with their color as
/// outline and `†` after their value, and `marked_note` is written under the chart. Negative
/// values are drawn below a zero line. Fails (without creating `path`) if there is no bar at all
/// or a value is not finite.
pub fn grouped_bars_png(path: &Path, chart_spec: &BarChart<'_>) -> Result<(), FigureError> {
    let BarChart {
        title,
        y_label,
        groups,
        marked_note,
        cut_above,
    } = *chart_spec;
    // Distinct bar labels in first-appearance order (a Vec: deterministic, and there are few).
    let mut labels: Vec<&str> = Vec::new();
    let mut widest = 0usize;
    let mut v_min = 0.0f64;
    let mut v_max = 0.0f64;
    let mut any_marked = false;
    for g in groups {
        widest = widest.max(g.bars.len());
        for bar in g.bars {
            check_finite(
                path,
                || format!("bar '{}' of group '{}'", bar.label, g.group),
                bar.value,
            )?;
            v_min = v_min.min(bar.value);
            v_max = v_max.max(bar.value);
            any_marked |= bar.marked;
            if !labels.contains(&bar.label) {
                labels.push(bar.label);
            }
        }
    }
    if widest == 0 {
        return Err(FigureError::Empty {
            path: path.to_path_buf(),
            what: format!("bar chart '{title}' has no bars"),
        });
    }
    let cut = cut_above.filter(|&c| c.is_finite() && c > 0.0 && c < v_max);
    let is_cut = |v: f64| cut.is_some_and(|c| v > c);
    let any_cut = groups
        .iter()
        .any(|g| g.bars.iter().any(|b| is_cut(b.value)));
    if let Some(c) = cut {
        v_max = c;
    }
    let value_text = |bar: &Bar<'_>| {
        let mut t = format_value(bar.value);
        if is_cut(bar.value) {
            t = format!("↑ {t}");
        }
        if bar.marked {
            t.push_str(" †");
        }
        t
    };
    let n_groups = groups.len() as f64;
    // Each group occupies [g, g + 1) on the x axis; bars fill the middle 80 %.
    let bar_width = 0.8 / widest as f64;
    let notes: Vec<String> = [
        any_marked.then(|| format!("† {marked_note}")),
        any_cut.then(|| "↑ bar cut at the top of the axis; its value is written above it".into()),
    ]
    .into_iter()
    .flatten()
    .collect();
    let x_label_area_px = 50 + 26 * notes.len() as u32;

    write_png_atomic(path, FIGURE_SIZE_PX, |root| {
        let de = |e| draw_error(path, e);
        // Label layout from the plot's width (figure minus margins and the y label area).
        let plot_w_px = f64::from(FIGURE_SIZE_PX.0) - 2.0 * 20.0 - 90.0;
        let pitch_px = plot_w_px / n_groups * bar_width;
        let mut widest_label_px = 0.0f64;
        for g in groups {
            for bar in g.bars {
                let (w, _) = root
                    .estimate_text_size(&value_text(bar), &text(14.0))
                    .map_err(de)?;
                widest_label_px = widest_label_px.max(f64::from(w));
            }
        }
        let layout = value_labels(pitch_px, widest_label_px);
        // Bars start at zero, so zero is always in range. Above the tallest bar: its label (in
        // pixels) and the legend's band.
        let label_px = match layout {
            ValueLabels::Horizontal(size) => size + 6.0,
            ValueLabels::Vertical(size) => widest_label_px * size / 14.0 + 8.0,
            ValueLabels::None => 0.0,
        };
        let plot_h_px = f64::from(FIGURE_SIZE_PX.1) - 2.0 * 20.0 - 45.0 - x_label_area_px as f64;
        let (y_lo, y_top) = if v_max > v_min {
            let span = v_max - v_min;
            (
                if v_min < 0.0 {
                    v_min - 0.1 * span - span * label_px / plot_h_px
                } else {
                    0.0
                },
                v_max.max(0.0),
            )
        } else {
            (-1.0, 1.0)
        };
        let band_px = labels.len() as f64 * 24.0 + 30.0 + label_px;
        let fraction = (band_px / plot_h_px).min(0.6);
        let y_hi = (y_top - fraction * y_lo) / (1.0 - fraction);
        let y_fmt = tick_formatter(y_hi - y_lo);

        let mut chart = ChartBuilder::on(root)
            .caption(title, text(30.0))
            .margin(20)
            .x_label_area_size(x_label_area_px)
            .y_label_area_size(90)
            .build_cartesian_2d(0.0..n_groups, y_lo..y_hi)
            .map_err(de)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(0)
            .x_label_formatter(&|_| String::new())
            .y_desc(y_label)
            .y_label_formatter(&y_fmt)
            .label_style(text(18.0))
            .axis_desc_style(text(22.0))
            .light_line_style(RGBColor(235, 235, 235))
            .bold_line_style(RGBColor(200, 200, 200))
            .draw()
            .map_err(de)?;

        for (li, &label) in labels.iter().enumerate() {
            let color = palette_color(li);
            let mut bars = Vec::new();
            for (gi, g) in groups.iter().enumerate() {
                for (bi, bar) in g.bars.iter().enumerate() {
                    if bar.label == label {
                        let x0 = gi as f64 + 0.1 + bi as f64 * bar_width;
                        let x1 = x0 + bar_width * 0.92;
                        let top = cut.map_or(bar.value, |c| bar.value.min(c));
                        let corners = [(x0, 0.0), (x1, top)];
                        if bar.marked {
                            bars.push(Rectangle::new(corners, color.mix(0.25).filled()));
                            bars.push(Rectangle::new(corners, color.stroke_width(2)));
                        } else {
                            bars.push(Rectangle::new(corners, color.filled()));
                        }
                        if is_cut(bar.value) {
                            // The break: a white band 4 px high, 8 px below the cut.
                            let px = (y_hi - y_lo) / plot_h_px;
                            bars.push(Rectangle::new(
                                [(x0 - 0.01, top - 12.0 * px), (x1 + 0.01, top - 8.0 * px)],
                                WHITE.filled(),
                            ));
                        }
                    }
                }
            }
            chart
                .draw_series(bars)
                .map_err(de)?
                .label(label)
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 7), (x + 20, y + 7)], color.filled())
                });
        }
        if y_lo < 0.0 {
            chart
                .draw_series(std::iter::once(PathElement::new(
                    [(0.0, 0.0), (n_groups, 0.0)],
                    BLACK.stroke_width(1),
                )))
                .map_err(de)?;
        }

        // Value above (or below, if negative) each bar, and the group name under the axis, both
        // placed in pixels on the root area because they sit outside or at the edge of the plot.
        for (gi, g) in groups.iter().enumerate() {
            for (bi, bar) in g.bars.iter().enumerate() {
                let v = cut.map_or(bar.value, |c| bar.value.min(c));
                let xc = gi as f64 + 0.1 + (bi as f64 + 0.46) * bar_width;
                let (px, py) = chart.backend_coord(&(xc, v));
                let style = match layout {
                    ValueLabels::None => continue,
                    ValueLabels::Horizontal(size) => {
                        let (anchor, dy) = if v >= 0.0 {
                            (VPos::Bottom, -3)
                        } else {
                            (VPos::Top, 3)
                        };
                        root.draw(&Text::new(
                            value_text(bar),
                            (px, py + dy),
                            text(size).pos(Pos::new(HPos::Center, anchor)),
                        ))
                        .map_err(de)?;
                        continue;
                    }
                    ValueLabels::Vertical(size) => text(size).transform(FontTransform::Rotate270),
                };
                // Rotated 270°: the text's start is its lower end; Left/Right pick which end
                // sits at the anchor point, Center centres the line on the bar.
                let (h, dy) = if v >= 0.0 {
                    (HPos::Left, -4)
                } else {
                    (HPos::Right, 4)
                };
                root.draw(&Text::new(
                    value_text(bar),
                    (px, py + dy),
                    style.pos(Pos::new(h, VPos::Center)),
                ))
                .map_err(de)?;
            }
            let (px, py) = chart.backend_coord(&(gi as f64 + 0.5, y_lo));
            root.draw(&Text::new(
                g.group.to_string(),
                (px, py + 10),
                text(20.0).pos(Pos::new(HPos::Center, VPos::Top)),
            ))
            .map_err(de)?;
        }
        let (px, py) = chart.backend_coord(&(0.0, y_lo));
        for (i, note) in notes.iter().enumerate() {
            root.draw(&Text::new(
                note.as_str(),
                (px, py + 44 + 26 * i as i32),
                text(18.0).pos(Pos::new(HPos::Left, VPos::Top)),
            ))
            .map_err(de)?;
        }

        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font(text(18.0))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.5))
            .draw()
            .map_err(de)?;
        Ok(())
    })
}

/// Three significant digits, so bars of metrics spanning decades stay readable.
fn format_value(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".to_string()
    } else if !(1e-3..1e4).contains(&a) {
        format!("{v:.2e}")
    } else {
        let decimals = (2 - a.log10().floor() as i32).max(0) as usize;
        format!("{v:.decimals$}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Width and height from a PNG's IHDR chunk, after checking the 8-byte signature.
    fn png_size(bytes: &[u8]) -> (u32, u32) {
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
        assert_eq!(&bytes[12..16], b"IHDR");
        let w = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        let h = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
        (w, h)
    }

    fn no_temp_files_left(dir: &Path) {
        let left: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains(".tmp"))
            .collect();
        assert!(left.is_empty(), "temporary files left: {left:?}");
    }

    type Points = Vec<(f64, f64)>;

    fn b(values: &[(&'static str, f64)]) -> Vec<Bar<'static>> {
        values
            .iter()
            .map(|&(label, value)| Bar {
                label,
                value,
                marked: false,
            })
            .collect()
    }

    fn chart<'a>(title: &'a str, y_label: &'a str, groups: &'a [BarGroup<'a>]) -> BarChart<'a> {
        BarChart {
            title,
            y_label,
            groups,
            marked_note: "did not finish",
            cut_above: None,
        }
    }

    fn speed_series() -> (Points, Points) {
        let reference: Points = (0..=200)
            .map(|i| {
                let d = i as f64 * 2.0;
                (d, 8.0 + 3.0 * (d / 60.0).sin())
            })
            .collect();
        let actual = reference
            .iter()
            .map(|&(d, v)| (d, v - 0.6 * (d / 25.0).cos()))
            .collect();
        (reference, actual)
    }

    #[test]
    fn line_plot_writes_png_of_figure_size() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("speed.png");
        let (reference, actual) = speed_series();
        let series = [
            Series {
                label: "reference",
                points: &reference,
                color: None,
            },
            Series {
                label: "AC3MPC",
                points: &actual,
                color: None,
            },
            Series {
                label: "single point",
                points: &[(100.0, 9.0)],
                color: None,
            },
        ];
        line_plot_png(
            &path,
            &LinePlot {
                title: "T3_C: speed vs distance",
                x_label: "distance [m]",
                y_label: "speed [m/s]",
                series: &series,
            },
        )
        .unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(png_size(&bytes), FIGURE_SIZE_PX);
        no_temp_files_left(dir.path());
    }

    #[test]
    fn grouped_bars_write_png_of_figure_size() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rms.png");
        let groups = [
            BarGroup {
                group: "T1",
                bars: &b(&[("MPC", 0.412), ("RL", 0.9), ("AC3MPC", 0.2)]),
            },
            BarGroup {
                group: "T3_C",
                bars: &b(&[("MPC", 1.3), ("RL", 0.05), ("AC3MPC", 0.33)]),
            },
            // A group missing a controller and one with a negative value.
            BarGroup {
                group: "T3_V",
                bars: &b(&[("MPC", -0.25), ("AC3MPC", 0.7)]),
            },
        ];
        grouped_bars_png(
            &path,
            &chart("Speed tracking error", "δV_rms [m/s]", &groups),
        )
        .unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(png_size(&bytes), FIGURE_SIZE_PX);
        no_temp_files_left(dir.path());
    }

    #[test]
    fn rewriting_replaces_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bars.png");
        std::fs::write(&path, b"old").unwrap();
        let groups = [BarGroup {
            group: "T0",
            bars: &b(&[("MPC", 1.0)]),
        }];
        grouped_bars_png(&path, &chart("t", "y", &groups)).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(png_size(&bytes), FIGURE_SIZE_PX);
    }

    #[test]
    fn unwritable_path_names_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("no_such_dir").join("fig.png");
        let series = [Series {
            label: "a",
            points: &[(0.0, 0.0), (1.0, 1.0)],
            color: None,
        }];
        let plot = LinePlot {
            title: "t",
            x_label: "x",
            y_label: "y",
            series: &series,
        };
        let err = line_plot_png(&path, &plot).unwrap_err();
        assert!(matches!(err, FigureError::Draw { .. }), "{err:?}");
        assert!(
            err.to_string().contains(&path.display().to_string()),
            "{err}"
        );

        let groups = [BarGroup {
            group: "g",
            bars: &b(&[("a", 1.0)]),
        }];
        let err = grouped_bars_png(&path, &chart("t", "y", &groups)).unwrap_err();
        assert!(
            err.to_string().contains(&path.display().to_string()),
            "{err}"
        );
        assert!(!path.exists());
    }

    #[test]
    fn bad_data_is_rejected_before_writing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.png");
        let nan = [Series {
            label: "speed",
            points: &[(0.0, 1.0), (1.0, f64::NAN)],
            color: None,
        }];
        let err = line_plot_png(
            &path,
            &LinePlot {
                title: "t",
                x_label: "x",
                y_label: "y",
                series: &nan,
            },
        )
        .unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, FigureError::NonFinite { .. }), "{msg}");
        assert!(
            msg.contains("bad.png") && msg.contains("'speed' point 1 y"),
            "{msg}"
        );

        let empty = [Series {
            label: "e",
            points: &[],
            color: None,
        }];
        let err = line_plot_png(
            &path,
            &LinePlot {
                title: "t",
                x_label: "x",
                y_label: "y",
                series: &empty,
            },
        )
        .unwrap_err();
        assert!(matches!(err, FigureError::Empty { .. }), "{err}");

        let err = grouped_bars_png(&path, &chart("t", "y", &[])).unwrap_err();
        assert!(matches!(err, FigureError::Empty { .. }), "{err}");
        let inf = [BarGroup {
            group: "T1",
            bars: &b(&[("RL", f64::INFINITY)]),
        }];
        let err = grouped_bars_png(&path, &chart("t", "y", &inf)).unwrap_err();
        assert!(err.to_string().contains("bar 'RL' of group 'T1'"), "{err}");
        assert!(!path.exists());
        no_temp_files_left(dir.path());
    }

    #[test]
    fn constant_series_and_all_zero_bars_still_draw() {
        let dir = tempfile::tempdir().unwrap();
        let flat = [Series {
            label: "flat",
            points: &[(0.0, 5.0), (0.0, 5.0)],
            color: None,
        }];
        let path = dir.path().join("flat.png");
        line_plot_png(
            &path,
            &LinePlot {
                title: "t",
                x_label: "x",
                y_label: "y",
                series: &flat,
            },
        )
        .unwrap();
        assert_eq!(png_size(&std::fs::read(&path).unwrap()), FIGURE_SIZE_PX);
        let zero = [BarGroup {
            group: "g",
            bars: &b(&[("a", 0.0), ("b", 0.0)]),
        }];
        let path = dir.path().join("zero.png");
        grouped_bars_png(&path, &chart("t", "y", &zero)).unwrap();
        assert_eq!(png_size(&std::fs::read(&path).unwrap()), FIGURE_SIZE_PX);
    }

    /// Labels that fit their slot stay horizontal; narrower slots rotate them with a font no
    /// taller than the slot, so neighbours never overlap; slots under 12 px get none.
    #[test]
    fn value_labels_fit_their_bar_slot() {
        assert_eq!(value_labels(60.0, 40.0), ValueLabels::Horizontal(14.0));
        assert_eq!(value_labels(14.0, 40.0), ValueLabels::Vertical(12.0));
        assert_eq!(value_labels(30.0, 40.0), ValueLabels::Vertical(14.0));
        assert_eq!(value_labels(11.0, 40.0), ValueLabels::None);
        for pitch in [8.0, 12.0, 13.5, 16.0, 25.0, 45.0, 80.0] {
            match value_labels(pitch, 40.0) {
                ValueLabels::Horizontal(_) => assert!(40.0 < pitch),
                ValueLabels::Vertical(size) => assert!(size < pitch && size >= MIN_VALUE_FONT_PX),
                ValueLabels::None => assert!(pitch - 2.0 < MIN_VALUE_FONT_PX),
            }
        }
    }

    /// The full evaluation's chart: 13 groups of 5 bars, one of them marked.
    #[test]
    fn many_bars_with_a_marked_one_draw() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("many.png");
        let names: Vec<String> = (0..13).map(|i| format!("T{i}_V_u")).collect();
        let bars: Vec<Vec<Bar<'_>>> = (0..13)
            .map(|g| {
                ["MPC", "MPC+DOB", "AC", "AC2MPC", "AC3MPC"]
                    .iter()
                    .enumerate()
                    .map(|(i, &label)| Bar {
                        label,
                        value: 0.1 + 0.37 * ((g * 5 + i) as f64).sin().abs(),
                        marked: g == 4 && i == 2,
                    })
                    .collect()
            })
            .collect();
        let groups: Vec<BarGroup<'_>> = names
            .iter()
            .zip(&bars)
            .map(|(group, bars)| BarGroup { group, bars })
            .collect();
        grouped_bars_png(&path, &chart("t", "y", &groups)).unwrap();
        assert_eq!(png_size(&std::fs::read(&path).unwrap()), FIGURE_SIZE_PX);
        // Cut above 0.3: the taller bars are cut, the chart still draws.
        let cut = BarChart {
            cut_above: Some(0.3),
            ..chart("t", "y", &groups)
        };
        grouped_bars_png(&path, &cut).unwrap();
        assert_eq!(png_size(&std::fs::read(&path).unwrap()), FIGURE_SIZE_PX);
    }

    #[test]
    fn stacked_panels_share_the_width_and_stack_their_heights() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("stacked.png");
        let (reference, actual) = speed_series();
        let error: Points = actual
            .iter()
            .zip(&reference)
            .map(|(&(d, v), &(_, r))| (d, v - r))
            .collect();
        let speed = [
            Series {
                label: "AC3MPC",
                points: &actual,
                color: None,
            },
            Series {
                label: "reference",
                points: &reference,
                color: None,
            },
        ];
        let err = [Series {
            label: "AC3MPC",
            points: &error,
            color: None,
        }];
        let plot = |title, series| LinePlot {
            title,
            x_label: "distance [m]",
            y_label: "y",
            series,
        };
        stacked_line_plots_png(
            &path,
            &[
                (
                    plot("speed", &speed[..]),
                    PanelStyle {
                        legend: true,
                        zero_line: false,
                    },
                ),
                (
                    plot("error", &err[..]),
                    PanelStyle {
                        legend: false,
                        zero_line: true,
                    },
                ),
            ],
        )
        .unwrap();
        assert_eq!(
            png_size(&std::fs::read(&path).unwrap()),
            (FIGURE_SIZE_PX.0, 2 * PANEL_HEIGHT_PX)
        );
        let e = stacked_line_plots_png(&path, &[]).unwrap_err();
        assert!(matches!(e, FigureError::Empty { .. }), "{e}");
        no_temp_files_left(dir.path());
    }

    #[test]
    fn tick_labels_never_show_negative_zero() {
        let f = tick_formatter(1.8);
        assert_eq!(f(&-1e-17), "0.0");
        assert_eq!(f(&0.2), "0.2");
        assert_eq!(tick_formatter(400.0)(&50.0), "50");
    }

    #[test]
    fn legend_headroom_keeps_data_below_the_legend_band() {
        let hi = with_legend_headroom(0.0, 1.0, 3, 650.0);
        let band = (3.0 * 24.0 + 30.0) / 650.0;
        assert!(((hi - 1.0) / hi - band).abs() < 1e-12);
    }

    #[test]
    fn palette_is_fixed_and_wraps() {
        assert_eq!(series_color(0), (0, 114, 178));
        assert_eq!(series_color(PALETTE.len()), series_color(0));
        assert_ne!(series_color(0), series_color(1));
    }

    #[test]
    fn value_labels_have_three_significant_digits() {
        assert_eq!(format_value(0.41234), "0.412");
        assert_eq!(format_value(12.345), "12.3");
        assert_eq!(format_value(-1.0), "-1.00");
        assert_eq!(format_value(0.0), "0");
        assert_eq!(format_value(123456.0), "1.23e5");
    }
}
