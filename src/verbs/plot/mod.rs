//! Plots of a run (SPEC §8): per training group, one figure with one line per
//! calibrator — rolling coverage over a stated trailing window with the 1 − alpha line,
//! the threshold q_t, and the rolling median of the half-width q_t·sigma_t (raw
//! half-widths are spikes that hide the level) over the test stream — with known change
//! points marked; the comparison across estimators and calibrators, mean ± std over
//! seeds ([`compare`]); and the reliability of raw sigma, one line per estimator
//! ([`reliability`]). Titles name the figure's axis values, never an internal index.
//! Written as SVG always and as PNG when a TrueType font is available for the labels
//! (`CUQDS_FONT`, else DejaVu Sans or Liberation Sans from the system font folders).
use crate::config::{Cell, Experiment};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

mod compare;
mod gallery;
mod reliability;
mod retention;

/// Per-step series of one cell.
struct Series {
    label: String,
    rolling: Vec<(f64, f64)>,
    q: Vec<(f64, f64)>,
    /// Rolling median of the half-width.
    width: Vec<(f64, f64)>,
}

/// The trailing window of the rolling curves for a stream of `len` steps: 1/40 of the
/// stream, between 20 and 500 steps.
fn window_of(len: usize) -> usize {
    (len / 40).clamp(20, 500)
}

/// The rolling median of the last `window` finite values at every `step`-th position
/// from the first full window on (an infinite median is left out).
fn rolling_median(v: &[Option<f64>], window: usize, step: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let mut t = window.saturating_sub(1);
    while t < v.len() {
        let mut w: Vec<f64> = v[t + 1 - window..=t].iter().flatten().copied().collect();
        w.sort_by(f64::total_cmp);
        if let Some(m) = crate::metrics::quantile_sorted(&w, 0.5).filter(|m| m.is_finite()) {
            out.push((t as f64, m));
        }
        t += step.max(1);
    }
    out
}

/// `covered`, `q` and `half_width` of a steps file.
type StepColumns = (Vec<Option<bool>>, Vec<Option<f64>>, Vec<Option<f64>>);

fn read_steps(path: &Path) -> Result<StepColumns, String> {
    let read = || -> Result<StepColumns, cuqds_contract::PluginError> {
        let t = crate::output::tabular::Table::read(path)?;
        Ok((t.bools("covered")?, t.f64s("q")?, t.f64s("half_width")?))
    };
    read().map_err(|e| e.to_string())
}

/// Trailing-window coverage, plotted from the first full window on.
fn rolling(cov: &[Option<bool>], window: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let mut sum = 0usize;
    for (t, c) in cov.iter().enumerate() {
        sum += c.unwrap_or(false) as usize;
        if t >= window {
            sum -= cov[t - window].unwrap_or(false) as usize;
        }
        if t + 1 >= window {
            out.push((t as f64, sum as f64 / window as f64));
        }
    }
    out
}

/// At most `n` evenly spaced finite points (keeps SVGs small).
fn thin(points: impl Iterator<Item = (f64, Option<f64>)>, len: usize, n: usize) -> Vec<(f64, f64)> {
    let step = (len / n.max(1)).max(1);
    points
        .enumerate()
        .filter(|(i, _)| i % step == 0)
        .filter_map(|(_, (t, v))| v.filter(|x| x.is_finite()).map(|x| (t, x)))
        .collect()
}

fn font() -> Option<&'static [u8]> {
    let candidates = std::env::var_os("CUQDS_FONT")
        .map(PathBuf::from)
        .into_iter()
        .chain(
            [
                "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
                "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
                "/usr/share/fonts/TTF/DejaVuSans.ttf",
            ]
            .map(PathBuf::from),
        );
    for c in candidates {
        if let Ok(bytes) = std::fs::read(&c) {
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                return Some(bytes);
            }
        }
    }
    None
}

/// Matplotlib's tab10 colours: distinct and readable on white (Palette99 has yellows).
fn colour(i: usize) -> RGBAColor {
    const TAB10: [(u8, u8, u8); 10] = [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ];
    let (r, g, b) = TAB10[i % 10];
    // Past ten series the colours repeat, fainter.
    RGBColor(r, g, b).mix(if i < 10 { 1.0 } else { 0.55 })
}

/// One panel of a stacked figure: its title, y-axis label and lines.
struct Panel<'a> {
    title: String,
    y_desc: &'a str,
    series: Vec<(String, Vec<(f64, f64)>)>,
    /// A shaded band (t, low, high) per line, in the line's colour (empty: none).
    bands: Vec<Vec<(f64, f64, f64)>>,
    /// A horizontal reference line (1 − alpha).
    target: Option<f64>,
    legend: bool,
}

/// The y range of a panel: its lines, bands and target (0..1 when empty).
fn y_range(p: &Panel) -> (f64, f64) {
    let ys = p.series.iter().flat_map(|(_, pts)| pts.iter().map(|q| q.1));
    let bands = p.bands.iter().flatten().flat_map(|b| [b.1, b.2]);
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for y in ys.chain(bands).chain(p.target) {
        lo = lo.min(y);
        hi = hi.max(y);
    }
    if !lo.is_finite() || !hi.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    (lo, hi)
}

fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    p: &Panel,
    len: usize,
    change_points: &[usize],
) -> Result<(), String> {
    let (title, series, target, legend) = (p.title.as_str(), &p.series, p.target, p.legend);
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let (lo, hi) = y_range(p);
    let pad = ((hi - lo) * 0.05).max(1e-9);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(8)
        .margin_right(30)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0f64..len.max(1) as f64, (lo - pad)..(hi + pad))
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("test step")
        .y_desc(p.y_desc)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .light_line_style(WHITE)
        .draw()
        .map_err(err)?;
    for &cp in change_points {
        chart
            .draw_series(LineSeries::new(
                [(cp as f64, lo - pad), (cp as f64, hi + pad)],
                BLACK.mix(0.4).stroke_width(1),
            ))
            .map_err(err)?;
    }
    if let Some(t) = target {
        chart
            .draw_series(LineSeries::new(
                [(0.0, t), (len as f64, t)],
                BLACK.stroke_width(2),
            ))
            .map_err(err)?
            .label(format!("1 − alpha = {t}"))
            .legend(|(x, y)| PathElement::new([(x, y), (x + 16, y)], BLACK.stroke_width(2)));
    }
    for (i, band) in p.bands.iter().enumerate().filter(|(_, b)| b.len() > 1) {
        let outline = band
            .iter()
            .map(|b| (b.0, b.2))
            .chain(band.iter().rev().map(|b| (b.0, b.1)));
        chart
            .draw_series(std::iter::once(Polygon::new(
                outline.collect::<Vec<_>>(),
                colour(i).mix(0.18).filled(),
            )))
            .map_err(err)?;
    }
    for (i, (label, pts)) in series.iter().enumerate() {
        let colour = colour(i);
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), colour.stroke_width(1)))
            .map_err(err)?
            .label(label.clone())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], colour.stroke_width(2)));
    }
    if legend {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.3))
            .position(SeriesLabelPosition::LowerLeft)
            .draw()
            .map_err(err)?;
    }
    Ok(())
}

/// The three panels of a group figure: rolling coverage (with the legend; the
/// colours are the same in all three), q_t, and the half-width's rolling median.
fn group_panels<'a>(
    series: &[Series],
    window: usize,
    alpha: f64,
    width_desc: &'a str,
) -> Vec<Panel<'a>> {
    let pick = |g: fn(&Series) -> &Vec<(f64, f64)>| {
        series
            .iter()
            .map(|s| (s.label.clone(), g(s).clone()))
            .collect::<Vec<_>>()
    };
    let w = window;
    vec![
        Panel {
            title: format!("rolling coverage (trailing window of {w} test steps)"),
            y_desc: "coverage",
            series: pick(|s| &s.rolling),
            bands: Vec::new(),
            target: Some(1.0 - alpha),
            legend: true,
        },
        Panel {
            title: "threshold q_t (finite values)".into(),
            y_desc: "q_t (score units)",
            series: pick(|s| &s.q),
            bands: Vec::new(),
            target: None,
            legend: false,
        },
        Panel {
            title: format!(
                "half-width q_t·sigma_t: rolling median over {w} test steps (finite values)"
            ),
            y_desc: width_desc,
            series: pick(|s| &s.width),
            bands: Vec::new(),
            target: None,
            legend: false,
        },
    ]
}

/// A titled figure of panels stacked over the test stream (the group and comparison
/// figures).
struct Stacked<'a> {
    title: &'a str,
    panels: Vec<Panel<'a>>,
    len: usize,
    change_points: &'a [usize],
}

impl Figure for Stacked<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String> {
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let root = root
            .titled(self.title, ("sans-serif", 20))
            .map_err(|e| e.to_string())?;
        let parts = root.split_evenly((self.panels.len(), 1));
        for (area, p) in parts.iter().zip(&self.panels) {
            panel(area, p, self.len, self.change_points)?;
        }
        root.present().map_err(|e| e.to_string())
    }
}

/// A figure that draws on any plotters backend (SVG always, PNG with a font).
trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String>;
}

/// Write `plots/<stem>.svg`, and `.png` when `png` (a font is available), each
/// atomically; returns the files written.
fn write_figure(
    dir: &Path,
    stem: &str,
    size: (u32, u32),
    png: bool,
    fig: &impl Figure,
) -> Result<Vec<PathBuf>, String> {
    let svg = dir.join("plots").join(format!("{stem}.svg"));
    std::fs::create_dir_all(svg.parent().unwrap_or(dir)).map_err(|e| e.to_string())?;
    atomic_image(&svg, |p| {
        fig.draw(SVGBackend::new(p, size).into_drawing_area())
    })?;
    let mut written = vec![svg.clone()];
    if png {
        let png = svg.with_extension("png");
        atomic_image(&png, |p| {
            fig.draw(BitMapBackend::new(p, size).into_drawing_area())
        })?;
        written.push(png);
    }
    Ok(written)
}

/// `<run> — <what> (a=v, b=w)`: a figure's title from the run's name and the axes its
/// group shares.
fn titled(run: &str, what: &str, key: &[(String, String)]) -> String {
    let others: Vec<String> = key.iter().map(|(a, v)| format!("{a}={v}")).collect();
    match others.is_empty() {
        true => format!("{run} — {what}"),
        false => format!("{run} — {what} ({})", others.join(", ")),
    }
}

/// One line of a [`LineChart`]: label, points, colour.
type ChartLine = (String, Vec<(f64, f64)>, RGBAColor);

/// A line chart with a legend in the upper left: the reliability and retention
/// figures. `lines` are (label, points, colour), drawn and listed in order.
struct LineChart<'a> {
    title: &'a str,
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
    y_label_area: u32,
    x_desc: &'a str,
    y_desc: &'a str,
    lines: Vec<ChartLine>,
}

impl Figure for LineChart<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String> {
        let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(self.title, ("sans-serif", 18))
            .margin(12)
            .margin_right(30)
            .x_label_area_size(40)
            .y_label_area_size(self.y_label_area)
            .build_cartesian_2d(self.x.clone(), self.y.clone())
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(self.x_desc)
            .y_desc(self.y_desc)
            .light_line_style(WHITE)
            .draw()
            .map_err(err)?;
        for (label, pts, c) in &self.lines {
            let c = *c;
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                .map_err(err)?
                .label(label.clone())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], c.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.3))
            .position(SeriesLabelPosition::UpperLeft)
            .draw()
            .map_err(err)?;
        root.present().map_err(|e| e.to_string())
    }
}

/// The cells grouped by every axis but `except`, in order of first appearance: (the
/// axes the group shares, its cells).
type CellGroup<'a> = (Vec<(String, String)>, Vec<&'a Cell>);

fn cells_by<'a>(exp: &'a Experiment, except: &[&str]) -> Vec<CellGroup<'a>> {
    let mut out: Vec<CellGroup> = Vec::new();
    for c in &exp.cells {
        let key: Vec<(String, String)> = c
            .axes
            .iter()
            .filter(|(a, _)| !except.contains(&a.as_str()))
            .cloned()
            .collect();
        match out.iter_mut().find(|(k, _)| *k == key) {
            Some((_, cells)) => cells.push(c),
            None => out.push((key, vec![c])),
        }
    }
    out
}

/// The y label of half-widths: metres, or score units for `cuqds calibrate`'s external
/// streams (no trajectories).
fn width_desc(exp: &Experiment) -> &'static str {
    match exp.cells.first().map(|c| c.config.model.name.as_str()) {
        Some("external") => "half-width (score units × sigma)",
        _ => "half-width (m)",
    }
}

/// Write `plots/group-<n>.svg` (and `.png`) for every training group of a run whose
/// cells have steps; returns the files written.
pub fn plot_run(
    dir: &Path,
    exp: &Experiment,
    change_points: &[usize],
) -> Result<Vec<PathBuf>, String> {
    let font = font();
    let mut written = Vec::new();
    for (g, cells) in exp.groups().iter().enumerate() {
        let (series, len) = group_series(dir, exp, cells)?;
        if series.is_empty() {
            continue;
        }
        let c0 = &cells[0];
        let key: Vec<(String, String)> = c0
            .axes
            .iter()
            .filter(|(a, _)| a != "calibrator")
            .cloned()
            .collect();
        let title = titled(&exp.name, "calibrators over the test stream", &key);
        let fig = Stacked {
            title: &title,
            panels: group_panels(&series, window_of(len), c0.config.alpha, width_desc(exp)),
            len,
            change_points,
        };
        let stem = format!("group-{:02}", g + 1);
        written.extend(write_figure(
            dir,
            &stem,
            (1100, 1000),
            font.is_some(),
            &fig,
        )?);
    }
    written.extend(compare::plot_compare(
        dir,
        exp,
        change_points,
        font.is_some(),
    )?);
    written.extend(reliability::plot_reliability(dir, exp, font.is_some())?);
    written.extend(gallery::plot_gallery(dir, exp, font.is_some())?);
    written.extend(retention::plot_retention(dir, exp, font.is_some())?);
    Ok(written)
}

/// One series per calibrated cell of a group that has steps (rolling coverage and q_t
/// thinned to 2,000 points, the half-width's rolling median at 1,000), and the length
/// of the test stream.
fn group_series(
    dir: &Path,
    exp: &Experiment,
    cells: &[&Cell],
) -> Result<(Vec<Series>, usize), String> {
    let mut series = Vec::new();
    let mut len = 0;
    for c in cells {
        let path = dir.join("cells").join(&c.id).join("steps.parquet");
        if !path.exists() {
            continue;
        }
        let (cov, q, w) = read_steps(&path)?;
        if cov.iter().all(Option::is_none) {
            continue; // no estimator: nothing calibrated to plot
        }
        len = cov.len();
        let window = window_of(len);
        let points =
            |v: &[Option<f64>]| thin(v.iter().enumerate().map(|(t, v)| (t as f64, *v)), len, 2000);
        series.push(Series {
            label: label(c, &exp.axes),
            rolling: thin(
                rolling(&cov, window).into_iter().map(|(t, v)| (t, Some(v))),
                len,
                2000,
            ),
            q: points(&q),
            width: rolling_median(&w, window, (len / 1000).max(1)),
        });
    }
    Ok((series, len))
}

/// Draw into a temporary file beside `path` and rename it, so a plot is never seen
/// half-written. The temporary name keeps the extension: the bitmap backend picks the
/// image format from it.
fn atomic_image(path: &Path, draw: impl FnOnce(&Path) -> Result<(), String>) -> Result<(), String> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or_default();
    let tmp = path.with_extension(format!("{}.tmp.{ext}", std::process::id()));
    let result = draw(&tmp).and_then(|()| {
        std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))?;
        crate::output::fault::durable_write(path);
        Ok(())
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// A cell's legend label: its calibrator and any other axis values that differ within
/// the group.
fn label(c: &Cell, _axes: &[String]) -> String {
    c.axes
        .iter()
        .find(|(a, _)| a == "calibrator")
        .map(|(_, v)| v.clone())
        .unwrap_or_else(|| c.config.calibrator.name.clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rolling_coverage_and_thinning() {
        let cov = [Some(true), Some(false), Some(true), Some(true)];
        assert_eq!(rolling(&cov, 2), vec![(1.0, 0.5), (2.0, 0.5), (3.0, 1.0)]);
        let pts = thin(
            (0..10).map(|t| (t as f64, Some(if t == 4 { f64::INFINITY } else { 1.0 }))),
            10,
            5,
        );
        assert_eq!(
            pts.iter().map(|p| p.0).collect::<Vec<_>>(),
            vec![0.0, 2.0, 6.0, 8.0]
        );
    }
}
