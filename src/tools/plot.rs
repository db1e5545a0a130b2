//! Line charts as SVG files, for figures a person looks at rather than columns to read.
//!
//! One small API for every figure the project draws (the paper's Figs. 2, 4-9 from the
//! engineering tools, traces from `vscreen demo`): a [`Chart`] is one panel with a title,
//! labelled axes (put the unit in the label, e.g. `"q (deg)"`) and one or more named
//! [`Series`] (drawn in order, each over the previous ones: put reference lines first
//! and the main curve last); [`line_chart`] writes one panel, [`figure`] stacks several panels
//! vertically in one file under a common title.
//!
//! The SVG is rendered in memory with plotters' SVG backend (no system libraries, no
//! fonts needed) and written through a temporary file that is renamed into place, so a
//! failed or interrupted plot never leaves a half-written figure behind.
//!
//! Data are checked first: a non-finite point or a panel with no points at all is a
//! [`PlotError`] naming the panel and series, never a silently broken figure.
use std::fmt::Write as _;
use std::path::Path;

use plotters::prelude::*;

/// One named curve: `(x, y)` points in drawing order.
#[derive(Debug, Clone, Copy)]
pub struct Series<'a> {
    /// Legend entry, e.g. `"x"` or `"q"`.
    pub name: &'a str,
    /// The points, in the units named by the chart's axis labels.
    pub points: &'a [(f64, f64)],
}

/// One panel: a title, two axis labels with units, and its curves.
#[derive(Debug, Clone, Copy)]
pub struct Chart<'a> {
    /// Panel caption.
    pub title: &'a str,
    /// Horizontal axis label with its unit, e.g. `"t (s)"`.
    pub x_label: &'a str,
    /// Vertical axis label with its unit, e.g. `"q (deg)"`.
    pub y_label: &'a str,
    /// The curves; each gets its own colour and legend entry.
    pub series: &'a [Series<'a>],
}

/// Why a figure could not be drawn or written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlotError {
    /// A figure needs at least one panel.
    #[error("figure {figure:?} has no panels")]
    NoPanels {
        /// The figure's title.
        figure: String,
    },
    /// A panel whose series hold no points at all.
    #[error("panel {panel:?} has no data points")]
    NoData {
        /// The panel's title.
        panel: String,
    },
    /// A NaN or infinite coordinate.
    #[error("panel {panel:?}, series {series:?}: point {index} is not finite ({x}, {y})")]
    NonFinite {
        /// The panel's title.
        panel: String,
        /// The series' name.
        series: String,
        /// Index of the offending point in the series.
        index: usize,
        /// Its x value.
        x: f64,
        /// Its y value.
        y: f64,
    },
    /// plotters refused to draw.
    #[error("drawing {path}: {message}")]
    Draw {
        /// Output file.
        path: String,
        /// plotters' message.
        message: String,
    },
    /// The file could not be written.
    #[error("writing {path}: {source}")]
    Io {
        /// Output file (or its temporary sibling).
        path: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
}

/// Pixel width of every figure; wide enough for a 0.15 s trace to show its detail.
const WIDTH_PX: u32 = 900;
/// Pixel height of one panel; stacked figures grow by this much per panel.
const PANEL_HEIGHT_PX: u32 = 320;
/// Height reserved for a stacked figure's common title.
const TITLE_HEIGHT_PX: u32 = 40;

/// Colours for successive series: matplotlib's first five (tab:blue, orange, green,
/// red, purple), readable on white and distinct for the usual x/y/z triple.
const COLOURS: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
];

/// Write one panel to `path` as an SVG file.
pub fn line_chart(path: &Path, chart: &Chart<'_>) -> Result<(), PlotError> {
    let svg = render(None, std::slice::from_ref(chart), path)?;
    write_atomic(path, svg.as_bytes())
}

/// Write several panels stacked top to bottom in one SVG file, under `title`.
pub fn figure(path: &Path, title: &str, panels: &[Chart<'_>]) -> Result<(), PlotError> {
    if panels.is_empty() {
        return Err(PlotError::NoPanels {
            figure: title.to_owned(),
        });
    }
    let svg = render(Some(title), panels, path)?;
    write_atomic(path, svg.as_bytes())
}

/// Render the panels to an SVG string (exposed for callers that embed or test the SVG).
pub fn render_svg(title: Option<&str>, panels: &[Chart<'_>]) -> Result<String, PlotError> {
    render(title, panels, Path::new("<memory>"))
}

fn render(title: Option<&str>, panels: &[Chart<'_>], path: &Path) -> Result<String, PlotError> {
    if panels.is_empty() {
        return Err(PlotError::NoPanels {
            figure: title.unwrap_or("").to_owned(),
        });
    }
    let ranges = panels
        .iter()
        .map(data_range)
        .collect::<Result<Vec<_>, _>>()?;
    let draw_err = |e: &dyn std::fmt::Display| PlotError::Draw {
        path: path.display().to_string(),
        message: e.to_string(),
    };

    let n = u32::try_from(panels.len()).unwrap_or(u32::MAX);
    let title_px = if title.is_some() { TITLE_HEIGHT_PX } else { 0 };
    let height = PANEL_HEIGHT_PX.saturating_mul(n).saturating_add(title_px);
    let mut buf = String::new();
    {
        let root = SVGBackend::with_string(&mut buf, (WIDTH_PX, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_err(&e))?;
        let body = match title {
            Some(t) => root
                .titled(t, ("sans-serif", 24))
                .map_err(|e| draw_err(&e))?,
            None => root.clone(),
        };
        let areas = body.split_evenly((panels.len(), 1));
        for ((area, chart), range) in areas.iter().zip(panels).zip(&ranges) {
            draw_panel(area, chart, range).map_err(|e| draw_err(&e))?;
        }
        root.present().map_err(|e| draw_err(&e))?;
    }
    Ok(buf)
}

/// Axis ranges of one panel, padded so curves do not touch the frame.
#[derive(Debug, Clone, Copy)]
struct Range {
    x: (f64, f64),
    y: (f64, f64),
}

fn data_range(chart: &Chart<'_>) -> Result<Range, PlotError> {
    let mut x = (f64::INFINITY, f64::NEG_INFINITY);
    let mut y = (f64::INFINITY, f64::NEG_INFINITY);
    for s in chart.series {
        for (index, &(px, py)) in s.points.iter().enumerate() {
            if !px.is_finite() || !py.is_finite() {
                return Err(PlotError::NonFinite {
                    panel: chart.title.to_owned(),
                    series: s.name.to_owned(),
                    index,
                    x: px,
                    y: py,
                });
            }
            x = (x.0.min(px), x.1.max(px));
            y = (y.0.min(py), y.1.max(py));
        }
    }
    if x.0 > x.1 {
        return Err(PlotError::NoData {
            panel: chart.title.to_owned(),
        });
    }
    Ok(Range {
        x: widen(x, 0.0),
        y: widen(y, 0.05),
    })
}

/// Pad a range by `frac` of its span on each side; a flat range (a constant curve)
/// gets a span of its own so the axis still has ticks.
fn widen((lo, hi): (f64, f64), frac: f64) -> (f64, f64) {
    let span = hi - lo;
    if span <= f64::EPSILON * lo.abs().max(hi.abs()).max(1e-300) {
        let half = if lo == 0.0 { 1.0 } else { 0.05 * lo.abs() };
        return (lo - half, hi + half);
    }
    (lo - frac * span, hi + frac * span)
}

/// Tick label: plain decimals for ordinary magnitudes, scientific for tiny or huge
/// ones, and always short (plotters' default prints every digit of an f64). `span` is
/// the axis' extent: a tick within 1e-9 of it from zero is zero (the tick positions are
/// computed in floating point and land on -1.1e-16 rather than on 0).
fn tick(v: f64, span: f64) -> String {
    let a = v.abs();
    let mut s = String::new();
    if a <= 1e-9 * span.abs() || a == 0.0 {
        s.push('0');
    } else if !(1e-3..1e5).contains(&a) {
        let _ = write!(s, "{v:.2e}");
    } else {
        // Enough decimals for three significant digits, trailing zeros dropped.
        let decimals = (2 - a.log10().floor() as i32).clamp(0, 6) as usize;
        let _ = write!(s, "{v:.decimals$}");
        if s.contains('.') {
            let trimmed = s.trim_end_matches('0').trim_end_matches('.').len();
            s.truncate(trimmed);
        }
    }
    s
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    chart: &Chart<'_>,
    range: &Range,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let (corner, range) = legend_layout(chart, range);
    let range = &range;
    let mut ctx = ChartBuilder::on(area)
        .caption(chart.title, ("sans-serif", 20))
        .margin(14)
        .x_label_area_size(50)
        .y_label_area_size(90)
        .build_cartesian_2d(range.x.0..range.x.1, range.y.0..range.y.1)?;
    let (x_span, y_span) = (range.x.1 - range.x.0, range.y.1 - range.y.0);
    let x_tick = move |v: &f64| tick(*v, x_span);
    let y_tick = move |v: &f64| tick(*v, y_span);
    ctx.configure_mesh()
        .x_desc(chart.x_label)
        .y_desc(chart.y_label)
        .x_label_formatter(&x_tick)
        .y_label_formatter(&y_tick)
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 16))
        .light_line_style(RGBColor(238, 238, 238))
        .draw()?;
    for (i, s) in chart.series.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        ctx.draw_series(LineSeries::new(
            s.points.iter().copied(),
            colour.stroke_width(2),
        ))?
        .label(s.name)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], colour.stroke_width(2)));
    }
    ctx.configure_series_labels()
        .position(corner)
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(160, 160, 160))
        .label_font(("sans-serif", 15))
        .draw()?;
    Ok(())
}

/// Where the legend goes: the corner of the panel whose box (a quarter of the width, a
/// third of the height, about the legend's size) holds no data point, preferring the
/// upper right, then the upper left, lower right, lower left. When every corner has
/// data, the y range is extended upward to leave an empty band for the legend at the
/// upper right, so it never hides a curve.
fn legend_layout(chart: &Chart<'_>, range: &Range) -> (SeriesLabelPosition, Range) {
    let (x_span, y_span) = (range.x.1 - range.x.0, range.y.1 - range.y.0);
    // (right?, upper?) in order of preference.
    const CORNERS: [(bool, bool); 4] = [(true, true), (false, true), (true, false), (false, false)];
    let mut crowded = [false; 4];
    for s in chart.series {
        for &(x, y) in s.points {
            let (u, v) = ((x - range.x.0) / x_span, (y - range.y.0) / y_span);
            for (c, &(right, upper)) in crowded.iter_mut().zip(&CORNERS) {
                let in_x = if right { u >= 0.75 } else { u <= 0.25 };
                let in_y = if upper {
                    v >= 2.0 / 3.0
                } else {
                    v <= 1.0 / 3.0
                };
                *c |= in_x && in_y;
            }
        }
    }
    let position = |(right, upper): (bool, bool)| match (right, upper) {
        (true, true) => SeriesLabelPosition::UpperRight,
        (false, true) => SeriesLabelPosition::UpperLeft,
        (true, false) => SeriesLabelPosition::LowerRight,
        (false, false) => SeriesLabelPosition::LowerLeft,
    };
    if let Some(i) = crowded.iter().position(|c| !c) {
        return (position(CORNERS[i]), *range);
    }
    // A legend entry is ~20 px of a ~230 px plot: reserve that much per series, plus a
    // margin, as the top fraction `frac` of the new range.
    let frac = (0.09 * chart.series.len() as f64 + 0.05).min(0.5);
    let mut r = *range;
    r.y.1 += y_span * frac / (1.0 - frac);
    (SeriesLabelPosition::UpperRight, r)
}

/// Write `bytes` to `path` through a temporary sibling file and a rename, so readers
/// see either the old file or the complete new one, never a partial write.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), PlotError> {
    let file_name = path.file_name().map(|n| n.to_string_lossy().into_owned());
    let tmp = path.with_file_name(format!(
        ".{}.tmp{}",
        file_name.as_deref().unwrap_or("out"),
        std::process::id()
    ));
    let io = |p: &Path| {
        let p = p.display().to_string();
        move |source| PlotError::Io { path: p, source }
    };
    std::fs::write(&tmp, bytes).map_err(io(&tmp))?;
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(io(path)(e));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const SINE: [(f64, f64); 4] = [(0.0, 0.0), (1.0, 1.0), (2.0, 0.0), (3.0, -1.0)];

    #[test]
    fn svg_has_title_labels_and_legend() {
        let s = [
            Series {
                name: "alpha_series",
                points: &SINE,
            },
            Series {
                name: "beta_series",
                points: &SINE[..2],
            },
        ];
        let c = Chart {
            title: "Panel one",
            x_label: "t (s)",
            y_label: "q (deg)",
            series: &s,
        };
        let svg = render_svg(Some("Figure"), &[c, c]).unwrap();
        assert!(svg.starts_with("<svg"));
        for needle in [
            "Figure",
            "Panel one",
            "t (s)",
            "q (deg)",
            "alpha_series",
            "beta_series",
        ] {
            assert!(svg.contains(needle), "missing {needle}");
        }
        assert!(svg.contains("<polyline"), "no curve drawn");
    }

    #[test]
    fn non_finite_point_is_named() {
        let pts = [(0.0, 1.0), (1.0, f64::NAN)];
        let s = [Series {
            name: "z",
            points: &pts,
        }];
        let c = Chart {
            title: "P",
            x_label: "x",
            y_label: "y",
            series: &s,
        };
        let e = render_svg(None, &[c]).unwrap_err();
        assert!(matches!(e, PlotError::NonFinite { index: 1, .. }), "{e}");
        assert!(e.to_string().contains("\"z\""));
    }

    #[test]
    fn empty_panel_and_empty_figure_refused() {
        let c = Chart {
            title: "Empty",
            x_label: "x",
            y_label: "y",
            series: &[],
        };
        assert!(matches!(
            render_svg(None, &[c]),
            Err(PlotError::NoData { .. })
        ));
        assert!(matches!(
            render_svg(None, &[]),
            Err(PlotError::NoPanels { .. })
        ));
    }

    #[test]
    fn constant_curve_gets_a_nonzero_axis_span() {
        assert_eq!(widen((0.0, 0.0), 0.05), (-1.0, 1.0));
        let (lo, hi) = widen((2.0, 2.0), 0.05);
        assert!(lo < 2.0 && hi > 2.0);
    }

    #[test]
    fn legend_goes_to_an_empty_corner_or_gets_headroom() {
        let layout = |pts: &[(f64, f64)]| {
            let series = [Series {
                name: "s",
                points: pts,
            }];
            let c = Chart {
                title: "t",
                x_label: "x",
                y_label: "y",
                series: &series,
            };
            let r = data_range(&c).unwrap();
            let (pos, r2) = legend_layout(&c, &r);
            (pos, r, r2)
        };
        // Rising line: the upper right is crowded, the upper left is empty.
        let (pos, r, r2) = layout(&[(0.0, 0.0), (0.5, 0.5), (1.0, 1.0)]);
        assert!(matches!(pos, SeriesLabelPosition::UpperLeft));
        assert_eq!(r2.y, r.y, "no headroom needed");
        // A point in every corner: the range grows upward and the legend sits there.
        let (pos, r, r2) = layout(&[(0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0)]);
        assert!(matches!(pos, SeriesLabelPosition::UpperRight));
        assert!(r2.y.1 > r.y.1 && r2.y.0 == r.y.0);
    }

    #[test]
    fn tick_labels_are_short() {
        assert_eq!(tick(0.0, 1.0), "0");
        assert_eq!(tick(-1.11e-16, 0.8), "0", "rounding residue is zero");
        assert_eq!(tick(0.15, 0.15), "0.15");
        assert_eq!(tick(120.0, 100.0), "120");
        assert_eq!(tick(1.25e-5, 1e-4), "1.25e-5");
        assert_eq!(tick(-2.5, 10.0), "-2.5");
    }
}
