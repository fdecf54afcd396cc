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
use super::{cells_by, colour, titled, write_figure, LineChart};
use crate::config::{Cell, Experiment};
use crate::metrics::uq::{raw_coverage, reliability_levels};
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

/// The reliability figure: the diagonal, then one line per estimator.
fn chart<'a>(title: &'a str, lines: &[Line]) -> LineChart<'a> {
    let diagonal = (
        "diagonal (per-coordinate level)".to_string(),
        vec![(0.5, 0.5), (1.0, 1.0)],
        BLACK.to_rgba(),
    );
    let estimators = lines
        .iter()
        .enumerate()
        .map(|(i, (label, pts))| (label.clone(), pts.clone(), colour(i)));
    LineChart {
        title,
        x: 0.5..1.0,
        y: 0.0..1.0,
        y_label_area: 56,
        x_desc: "nominal level p of f ± z_p·sigma per coordinate",
        y_desc: "share of test steps with score ≤ z_p",
        lines: std::iter::once(diagonal).chain(estimators).collect(),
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
        let fig = chart(&title, &lines);
        let stem = format!("reliability-{:02}", g + 1);
        written.extend(write_figure(dir, &stem, (800, 650), png, &fig)?);
    }
    Ok(written)
}
