//! The run directory (SPEC §8):
//!
//! ```text
//! <out>/config.yaml            resolved cells (id, axes, full config)
//! <out>/cells/<id>/steps.parquet   one row per test step, cell config in metadata
//! <out>/summary.parquet        one row per cell: axis values and every metric
//! <out>/summary.json           the same as JSON (byte-identical for the same config)
//! <out>/timings.json           calibrator ns/step per cell (varies run to run)
//! <out>/tables.md              the tables printed at the end of the run
//! ```
use crate::config::{Cell, Experiment};
use crate::metrics::Metrics;
use crate::output::{self, json_metric, metric_names, Column, OutputError};
use crate::pipeline::{CellResult, CellSink, RunError, StepColumns};
use crate::tables;
use std::path::{Path, PathBuf};

pub struct RunDir {
    pub dir: PathBuf,
    write_steps: bool,
}

impl RunDir {
    pub fn new(dir: PathBuf, exp: &Experiment) -> Self {
        let write_steps = exp.cells.iter().all(|c| c.config.output.steps);
        Self { dir, write_steps }
    }

    pub fn steps_path(&self, cell: &Cell) -> PathBuf {
        self.dir.join("cells").join(&cell.id).join("steps.parquet")
    }

    /// The resolved configuration, written before anything runs.
    pub fn write_config(&self, exp: &Experiment) -> Result<(), OutputError> {
        let cells: Vec<serde_json::Value> = exp
            .cells
            .iter()
            .map(|c| {
                serde_json::json!({
                    "id": c.id,
                    "axes": axes_json(c),
                    "config": c.config,
                })
            })
            .collect();
        let doc = serde_json::json!({ "name": exp.name, "axes": exp.axes, "cells": cells });
        let yaml = serde_yaml::to_string(&doc).map_err(|e| OutputError::Format {
            path: self.dir.join("config.yaml"),
            message: e.to_string(),
        })?;
        output::write_text(&self.dir.join("config.yaml"), &yaml)
    }

    /// summary.parquet, summary.json, timings.json and tables.md.
    pub fn write_summary(
        &self,
        exp: &Experiment,
        results: &[CellResult],
    ) -> Result<String, OutputError> {
        let names = metric_names(results.iter().map(|r| &r.metrics));
        let mut cols: Vec<(String, Column)> = vec![(
            "cell".into(),
            Column::Str(results.iter().map(|r| r.cell.id.clone()).collect()),
        )];
        for (a, axis) in exp.axes.iter().enumerate() {
            cols.push((
                axis.clone(),
                Column::Str(results.iter().map(|r| r.cell.axes[a].1.clone()).collect()),
            ));
        }
        for n in &names {
            cols.push((
                n.clone(),
                Column::F64(results.iter().map(|r| r.metrics.get(n)).collect()),
            ));
        }
        output::write_parquet(
            &self.dir.join("summary.parquet"),
            cols,
            vec![("cuqds.experiment".into(), exp.name.clone())],
        )?;

        let json: Vec<serde_json::Value> = results
            .iter()
            .map(|r| {
                let metrics: serde_json::Map<String, serde_json::Value> =
                    r.metrics.0.iter().map(|(k, v)| (k.clone(), json_metric(*v))).collect();
                serde_json::json!({ "cell": r.cell.id, "axes": axes_json(&r.cell), "metrics": metrics })
            })
            .collect();
        output::write_text(
            &self.dir.join("summary.json"),
            &(serde_json::to_string_pretty(&json).unwrap_or_default() + "\n"),
        )?;
        let timings: serde_json::Map<String, serde_json::Value> = results
            .iter()
            .map(|r| (r.cell.id.clone(), json_metric(r.ns_per_step)))
            .collect();
        output::write_text(
            &self.dir.join("timings.json"),
            &(serde_json::to_string_pretty(&timings).unwrap_or_default() + "\n"),
        )?;

        let md = render_tables(exp, results);
        output::write_text(&self.dir.join("tables.md"), &md)?;
        Ok(md)
    }
}

fn axes_json(c: &Cell) -> serde_json::Map<String, serde_json::Value> {
    c.axes
        .iter()
        .map(|(k, v)| (k.clone(), v.clone().into()))
        .collect()
}

/// The run's tables in Markdown.
pub fn render_tables(exp: &Experiment, results: &[CellResult]) -> String {
    let mut out = format!("# {}\n\n", exp.name);
    if let Some(info) = results.first().map(|r| &r.info) {
        out.push_str(&format!("Data: {}\n\n", info.protocol));
        if !info.change_points.is_empty() {
            out.push_str(&format!(
                "Known change points (test step): {:?}\n\n",
                info.change_points
            ));
        }
        for (why, n) in &info.skipped {
            out.push_str(&format!("Skipped while loading: {n} × {why}\n\n"));
        }
    }
    let rows: Vec<(Vec<String>, &Metrics)> = results
        .iter()
        .map(|r| {
            let labels = if r.cell.axes.is_empty() {
                vec![r.cell.id.clone()]
            } else {
                r.cell.axes.iter().map(|(_, v)| v.clone()).collect()
            };
            (labels, &r.metrics)
        })
        .collect();
    let accuracy: Vec<String> = results
        .first()
        .map(|r| r.cell.config.metrics.ks.clone())
        .unwrap_or_default()
        .iter()
        .flat_map(|k| {
            [
                format!("min_ade_{k}"),
                format!("min_fde_{k}"),
                format!("mr_{k}"),
            ]
        })
        .collect();
    let acc_refs: Vec<&str> = accuracy.iter().map(String::as_str).collect();
    out.push_str("## Accuracy (test stream)\n\n");
    out.push_str(&tables::markdown(&exp.axes, &rows, &acc_refs));
    out.push_str("\n\n## Uncertainty and calibration (test stream)\n\n");
    out.push_str(&tables::markdown(
        &exp.axes,
        &rows,
        &[
            "cr",
            "coverage_gap",
            "cr_q1",
            "cr_q2",
            "cr_q3",
            "cr_q4",
            "nll",
            "nll_raw",
            "half_width_mean",
            "half_width_median",
            "half_width_p90",
            "infinite_share",
        ],
    ));
    out.push_str(&league_table(exp, results));
    out.push('\n');
    out
}

/// The calibrator league table (SPEC §8): one row per cell (its axis values, so one
/// row per calibrator in a calibrator matrix) with the coverage, local-coverage,
/// recovery, width and speed columns. ns/step is wall time and varies run to run;
/// it is shown here but kept out of `summary.json`. Empty when no cell was calibrated.
pub fn league_table(exp: &Experiment, results: &[CellResult]) -> String {
    if !results.iter().any(|r| r.metrics.get("cr").is_some()) {
        return String::new();
    }
    let with_time: Vec<Metrics> = results
        .iter()
        .map(|r| {
            let mut m = r.metrics.clone();
            m.push("ns_per_step", r.ns_per_step);
            m
        })
        .collect();
    let rows: Vec<(Vec<String>, &Metrics)> = results
        .iter()
        .zip(&with_time)
        .map(|(r, m)| {
            let labels = if r.cell.axes.is_empty() {
                vec![r.cell.id.clone()]
            } else {
                r.cell.axes.iter().map(|(_, v)| v.clone()).collect()
            };
            (labels, m)
        })
        .collect();
    let mut out = String::from("\n\n## Calibrator league table (test stream)\n\n");
    out.push_str(&format!(
        "LCE_w: worst |coverage of w consecutive steps − (1 − alpha)|; recovery: mean steps, \
         after the first {w}-step window past each known change point, until the trailing \
         {w}-step miss rate is ≤ alpha + {tol} (– without change points).\n\n",
        w = crate::metrics::RECOVERY_WINDOW,
        tol = crate::metrics::RECOVERY_TOLERANCE
    ));
    out.push_str(&tables::markdown(
        &exp.axes,
        &rows,
        &[
            "cr",
            "coverage_gap",
            "lce_20",
            "lce_100",
            "longest_miss_run",
            "recovery_steps",
            "half_width_mean",
            "ns_per_step",
        ],
    ));
    out
}

impl CellSink for RunDir {
    fn cell_done(&mut self, r: &CellResult, s: StepColumns) -> Result<(), RunError> {
        if !self.write_steps {
            return Ok(());
        }
        write_steps(&self.steps_path(&r.cell), r, &s).map_err(RunError::from)
    }
}

fn write_steps(path: &Path, r: &CellResult, s: &StepColumns) -> Result<(), OutputError> {
    let n = s.data.len();
    let sigma: Vec<Option<f64>> = (0..n).map(|i| s.sigma.map(|sg| sg.scalar(i))).collect();
    let q: Vec<Option<f64>> = (0..n).map(|i| s.thresholds.map(|t| t[i])).collect();
    let score: Vec<Option<f64>> = (0..n).map(|i| s.scores.map(|t| t[i])).collect();
    let covered: Vec<Option<bool>> = (0..n)
        .map(|i| Some(!cuqds_contract::is_miss(score[i]?, q[i]?)))
        .collect();
    let hw: Vec<Option<f64>> = (0..n)
        .map(|i| Some(crate::metrics::half_width(q[i]?, sigma[i]?)))
        .collect();
    let mut cols = vec![
        ("step".to_string(), Column::U64((0..n as u64).collect())),
        ("sample_id".into(), Column::U64(s.data.ids.clone())),
        (
            "scene".into(),
            Column::Str((0..n).map(|i| s.data.scene_name(i).to_string()).collect()),
        ),
        (
            "timestamp".into(),
            Column::F64(s.data.timestamp.iter().map(|&t| Some(t)).collect()),
        ),
        ("sigma".into(), Column::F64(sigma)),
        ("q".into(), Column::F64(q)),
        ("score".into(), Column::F64(score)),
        ("covered".into(), Column::Bool(covered)),
        ("half_width".into(), Column::F64(hw)),
    ];
    for (kk, k) in s.accuracy.ks.iter().enumerate() {
        cols.push((
            format!("min_ade_{k}"),
            Column::F64(s.accuracy.ade[kk].iter().map(|&v| Some(v)).collect()),
        ));
        cols.push((
            format!("min_fde_{k}"),
            Column::F64(s.accuracy.fde[kk].iter().map(|&v| Some(v)).collect()),
        ));
    }
    let meta = vec![
        ("cuqds.cell".to_string(), r.cell.id.clone()),
        (
            "cuqds.config".to_string(),
            serde_yaml::to_string(&r.cell.config).unwrap_or_default(),
        ),
        (
            "cuqds.axes".to_string(),
            serde_json::Value::Object(axes_json(&r.cell)).to_string(),
        ),
        (
            "cuqds.version".to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
        ),
    ];
    output::write_parquet(path, cols, meta)
}
