//! Retention curves (SPEC §7, `retention_auc`; the Shifts benchmark): per group of
//! cells that share every axis but the estimator, the calibrator and the region, one
//! figure with one line per estimator — the top-mode ADE summed over the retained
//! samples, divided by N (rejected samples count as 0), against the fraction retained
//! when samples are retained by ascending sigma — with the oracle ordering (by the
//! error itself) and the random one (a straight line) for reference. Read from the
//! cells' `steps.parquet` (`sigma`, `min_ade_1`: the top mode's ADE).
use super::{cells_by, colour, titled, write_figure, LineChart};
use crate::config::{Cell, Experiment};
use crate::metrics::region::retention_curve;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// (label, points) of one curve, thinned to at most 400 points.
type Curve = (String, Vec<(f64, f64)>);

fn thin(curve: &[f64]) -> Vec<(f64, f64)> {
    let n = curve.len().saturating_sub(1).max(1);
    let step = n.div_ceil(400).max(1);
    (0..=n)
        .step_by(step)
        .chain(std::iter::once(n))
        .map(|k| (k as f64 / n as f64, curve[k.min(curve.len() - 1)]))
        .collect()
}

/// One curve per estimator of a group (its first cell with sigma and a top-mode ADE),
/// then the oracle and the random ordering of the first estimator's errors.
fn curves(dir: &Path, cells: &[&Cell]) -> Result<Vec<Curve>, String> {
    let mut out: Vec<Curve> = Vec::new();
    let mut reference: Option<Vec<f64>> = None;
    for c in cells {
        let label = c
            .axes
            .iter()
            .find(|(a, _)| a == "estimator")
            .map(|(_, v)| v.clone())
            .unwrap_or_else(|| c.config.estimator.name.clone());
        let path = dir.join("cells").join(&c.id).join("steps.parquet");
        if out.iter().any(|(l, _)| *l == label) || !path.exists() {
            continue;
        }
        let t = crate::output::tabular::Table::read(&path).map_err(|e| e.to_string())?;
        if !t.has("min_ade_1") {
            continue;
        }
        let sigma: Option<Vec<f64>> = t
            .f64s("sigma")
            .map_err(|e| e.to_string())?
            .into_iter()
            .collect();
        let ade: Option<Vec<f64>> = t
            .f64s("min_ade_1")
            .map_err(|e| e.to_string())?
            .into_iter()
            .collect();
        let (Some(sigma), Some(ade)) = (sigma, ade) else {
            continue;
        };
        out.push((label, thin(&retention_curve(&sigma, &ade))));
        reference.get_or_insert(ade);
    }
    if let Some(e) = reference {
        let mean = e.iter().sum::<f64>() / e.len().max(1) as f64;
        out.push((
            "oracle (by the error)".into(),
            thin(&retention_curve(&e, &e)),
        ));
        out.push(("random".into(), vec![(0.0, 0.0), (1.0, mean)]));
    }
    Ok(out)
}

/// The retention figure: one line per estimator, then the oracle (black) and the
/// random ordering (grey).
fn chart<'a>(title: &'a str, curves: &[Curve]) -> LineChart<'a> {
    let top = curves
        .iter()
        .flat_map(|(_, p)| p.iter().map(|x| x.1))
        .fold(0.0f64, f64::max)
        .max(1e-9);
    let n = curves.len();
    let lines = curves
        .iter()
        .enumerate()
        .map(|(i, (label, pts))| {
            let c = match n - i {
                2 => BLACK.to_rgba(),
                1 => RGBColor(150, 150, 150).to_rgba(),
                _ => colour(i),
            };
            (label.clone(), pts.clone(), c)
        })
        .collect();
    LineChart {
        title,
        x: 0.0..1.0,
        y: 0.0..top * 1.05,
        y_label_area: 60,
        x_desc: "fraction of test samples retained (ascending sigma)",
        y_desc: "Σ top-mode ADE of the retained / N (m)",
        lines,
    }
}

/// Write `plots/retention-<n>.svg` (and `.png` with a font) per group; returns the
/// files written.
pub fn plot_retention(dir: &Path, exp: &Experiment, png: bool) -> Result<Vec<PathBuf>, String> {
    let mut written = Vec::new();
    for (g, (key, cells)) in cells_by(exp, &["estimator", "calibrator", "region", "score"])
        .iter()
        .enumerate()
    {
        let curves = curves(dir, cells)?;
        if curves.is_empty() {
            continue;
        }
        let title = titled(&exp.name, "retention of the top-mode ADE by sigma", key);
        let fig = chart(&title, &curves);
        let stem = format!("retention-{:02}", g + 1);
        written.extend(write_figure(dir, &stem, (800, 650), png, &fig)?);
    }
    Ok(written)
}
