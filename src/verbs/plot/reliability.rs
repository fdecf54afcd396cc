//! Reliability of raw sigma (SPEC §7): per group of cells that share every axis but
//! the estimator and the calibrator, one figure with one line per estimator — the
//! share of test steps covered by the raw Gaussian interval f ± z_p·sigma against the
//! nominal level p = 0.50 … 0.99, with the diagonal for reference.
//!
//! What is plotted, exactly: for each p, the share of steps with score s_t ≤ z_p, where
//! z_p = Φ⁻¹((1 + p)/2) is the two-sided Gaussian quantile of one coordinate
//! ([`crate::metrics::uq::raw_coverage`]); covered at threshold z ⇔ s_t ≤ z, so this
//! is read from the cells' `score` column and does not depend on the calibrator (the
//! first calibrated cell of each estimator is used). Caveat: the `box` and `tube` scores
//! cover all J·2 coordinates (J discs) at once and `final` a disc, so a sigma that is
//! exactly each coordinate's standard deviation still lies below the diagonal (p^{2J}
//! for `box` with independent errors): compare the estimators' lines with each other;
//! the diagonal marks the per-coordinate level, not their ideal.
use super::{cells_by, colour, titled, write_figure, Figure};
use crate::config::{Cell, Experiment};
use crate::metrics::uq::{raw_coverage, reliability_levels};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// One line: an estimator's label and its (p, coverage) points.
type Line = (String, Vec<(f64, f64)>);

fn axis<'a>(c: &'a Cell, name: &str) -> Option<&'a str> {
    c.axes
        .iter()
        .find(|(a, _)| a == name)
        .map(|(_, v)| v.as_str())
}

/// One line per estimator of a group: the first of its cells with calibrated steps.
fn lines(dir: &Path, cells: &[&Cell]) -> Result<Vec<Line>, String> {
    let mut out: Vec<Line> = Vec::new();
    for c in cells {
        let label = axis(c, "estimator")
            .map(str::to_string)
            .unwrap_or_else(|| c.config.estimator.name.clone());
        if out.iter().any(|(l, _)| *l == label) {
            continue;
        }
        let path = dir.join("cells").join(&c.id).join("steps.parquet");
        if !path.exists() {
            continue;
        }
        let cols = crate::output::read_f64_columns(&path, &["score"]).map_err(|e| e.to_string())?;
        let scores: Option<Vec<f64>> = cols[0].iter().copied().collect();
        // Null scores: no estimator, nothing to plot.
        if let Some(s) = scores.filter(|s| !s.is_empty()) {
            out.push((label, raw_coverage(&s, &reliability_levels())));
        }
    }
    Ok(out)
}

fn figure<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    lines: &[Line],
) -> Result<(), String> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .margin_right(30)
        .x_label_area_size(40)
        .y_label_area_size(56)
        .build_cartesian_2d(0.5f64..1.0f64, 0f64..1f64)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("nominal level p of f ± z_p·sigma per coordinate")
        .y_desc("share of test steps with score ≤ z_p")
        .light_line_style(WHITE)
        .draw()
        .map_err(err)?;
    chart
        .draw_series(LineSeries::new(
            [(0.5, 0.5), (1.0, 1.0)],
            BLACK.stroke_width(2),
        ))
        .map_err(err)?
        .label("diagonal (per-coordinate level)")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 16, y)], BLACK.stroke_width(2)));
    for (i, (label, pts)) in lines.iter().enumerate() {
        let c = colour(i);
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

struct Reliability<'a> {
    title: &'a str,
    lines: &'a [Line],
}

impl Figure for Reliability<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String> {
        figure(root, self.title, self.lines)
    }
}

/// Write `plots/reliability-<n>.svg` (and `.png` with a font) per group; returns the
/// files written.
pub fn plot_reliability(dir: &Path, exp: &Experiment, png: bool) -> Result<Vec<PathBuf>, String> {
    let mut written = Vec::new();
    for (g, (key, cells)) in cells_by(exp, &["estimator", "calibrator"])
        .iter()
        .enumerate()
    {
        let lines = lines(dir, cells)?;
        if lines.is_empty() {
            continue;
        }
        let title = titled(&exp.name, "reliability of raw sigma", key);
        let fig = Reliability {
            title: &title,
            lines: &lines,
        };
        let stem = format!("reliability-{:02}", g + 1);
        written.extend(write_figure(dir, &stem, (800, 650), png, &fig)?);
    }
    Ok(written)
}
