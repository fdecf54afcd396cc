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
    /// Reuse complete cells found in the directory (`--resume`).
    pub resume: bool,
}

impl RunDir {
    pub fn new(dir: PathBuf, exp: &Experiment) -> Self {
        let write_steps = exp.cells.iter().all(|c| c.config.output.steps);
        Self {
            dir,
            write_steps,
            resume: false,
        }
    }

    /// `cells/<id>/result.json`: written last, so its presence means the cell is complete.
    pub fn result_path(&self, cell: &Cell) -> PathBuf {
        self.dir.join("cells").join(&cell.id).join("result.json")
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
        let doc = serde_json::json!({ "name": exp.name, "axes": exp.axes, "tables": exp.tables, "cells": cells });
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

        let mut md = render_tables(exp, results);
        let rows = summary_rows(results);
        let extra = extra_tables(exp, &rows);
        let mut tex = String::new();
        for (i, t) in extra.iter().enumerate() {
            md.push('\n');
            md.push_str(&t.markdown());
            output::write_text(
                &self.dir.join("tables").join(format!("{:02}.csv", i + 1)),
                &t.csv(),
            )?;
            tex.push_str(&t.latex());
            tex.push('\n');
        }
        if !extra.is_empty() {
            output::write_text(&self.dir.join("tables.tex"), &tex)?;
        }
        output::write_text(&self.dir.join("tables.md"), &md)?;
        Ok(md)
    }
}

/// Results as summary rows (the form `summary.parquet` holds).
pub fn summary_rows(results: &[CellResult]) -> Vec<crate::report::SummaryRow> {
    results
        .iter()
        .map(|r| crate::report::SummaryRow {
            cell: r.cell.id.clone(),
            axes: r.cell.axes.clone(),
            metrics: r.metrics.clone(),
        })
        .collect()
}

/// The config's `tables:` (presets and pivots) that apply to this run.
pub fn extra_tables(
    exp: &Experiment,
    rows: &[crate::report::SummaryRow],
) -> Vec<crate::report::Table> {
    use crate::report::{pivot, preset, TableSpec};
    exp.tables
        .iter()
        .filter_map(|t| match t {
            TableSpec::Preset { preset: name } => preset(name).and_then(|p| pivot(&p, rows)),
            TableSpec::Pivot(p) => pivot(p, rows),
        })
        .collect()
}

/// Read a run directory back: its resolved cells (`config.yaml`) and the results of
/// every complete cell (`cells/<id>/result.json`).
pub fn load_run(dir: &Path) -> Result<(Experiment, Vec<CellResult>), String> {
    let path = dir.join("config.yaml");
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let doc: serde_json::Value = serde_yaml::from_str(&text)
        .map_err(|e| format!("{}: not a run configuration: {e}", path.display()))?;
    let axes: Vec<String> = serde_json::from_value(doc["axes"].clone())
        .map_err(|e| format!("{}: axes: {e}", path.display()))?;
    let tables = serde_json::from_value(doc["tables"].clone()).unwrap_or_default();
    let mut cells = Vec::new();
    for (i, c) in doc["cells"].as_array().into_iter().flatten().enumerate() {
        let config = serde_json::from_value(c["config"].clone())
            .map_err(|e| format!("{}: cells[{i}].config: {e}", path.display()))?;
        let cell_axes = axes
            .iter()
            .map(|a| {
                (
                    a.clone(),
                    c["axes"][a].as_str().unwrap_or_default().to_string(),
                )
            })
            .collect();
        cells.push(Cell {
            id: c["id"].as_str().unwrap_or_default().to_string(),
            axes: cell_axes,
            config,
        });
    }
    let exp = Experiment {
        name: doc["name"].as_str().unwrap_or("run").to_string(),
        file: path.clone(),
        base_dir: dir.to_path_buf(),
        axes,
        cells,
        source: text,
        tables,
    };
    let rd = RunDir {
        dir: dir.to_path_buf(),
        write_steps: false,
        resume: true,
    };
    let results = exp.cells.iter().filter_map(|c| rd.completed(c)).collect();
    Ok((exp, results))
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
    // Every distinct dataset of the run (a matrix may hold several, e.g. the five
    // ETH/UCY held-out scenes), each once, with the cells that used it.
    let mut seen: Vec<(&cuqds_contract::DatasetInfo, Vec<&str>)> = Vec::new();
    for r in results {
        match seen.iter_mut().find(|(i, _)| **i == *r.info) {
            Some((_, cells)) => cells.push(&r.cell.id),
            None => seen.push((&r.info, vec![&r.cell.id])),
        }
    }
    for (info, cells) in &seen {
        if seen.len() > 1 {
            out.push_str(&format!("Cells {}:\n", cells.join(", ")));
        }
        out.push_str(&format!("Data: {}\n\n", info.protocol));
        if !info.change_points.is_empty() {
            out.push_str(&format!(
                "Known change points (test step): {:?}\n\n",
                info.change_points
            ));
        }
        if !info.skipped.is_empty() {
            let list: Vec<String> = info
                .skipped
                .iter()
                .map(|(why, n)| format!("{n} × {why}"))
                .collect();
            out.push_str(&format!("Skipped while loading: {}\n\n", list.join("; ")));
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
    fn cell_done(&self, r: &CellResult, s: StepColumns) -> Result<(), RunError> {
        if self.write_steps {
            write_steps(&self.steps_path(&r.cell), r, &s)?;
        }
        output::write_text(
            &self.result_path(&r.cell),
            &(result_json(r).to_string() + "\n"),
        )?;
        Ok(())
    }

    fn completed(&self, cell: &Cell) -> Option<CellResult> {
        if !self.resume {
            return None;
        }
        let text = std::fs::read_to_string(self.result_path(cell)).ok()?;
        let r = parse_result(&text, cell)?;
        // Steps are part of a complete cell when the run writes them.
        if self.write_steps && !self.steps_path(cell).exists() {
            return None;
        }
        Some(r)
    }
}

/// A finished cell as stored in `cells/<id>/result.json`.
pub fn result_json(r: &CellResult) -> serde_json::Value {
    let metrics: serde_json::Map<String, serde_json::Value> = r
        .metrics
        .0
        .iter()
        .map(|(k, v)| (k.clone(), json_metric(*v)))
        .collect();
    serde_json::json!({
        "cell": r.cell.id,
        "config": r.cell.config,
        "axes": axes_json(&r.cell),
        "metrics": metrics,
        "ns_per_step": json_metric(r.ns_per_step),
        "info": {
            "protocol": r.info.protocol,
            "change_points": r.info.change_points,
            "skipped": r.info.skipped,
        },
    })
}

/// Read a stored result back; `None` unless it belongs to exactly this cell config.
pub fn parse_result(text: &str, cell: &Cell) -> Option<CellResult> {
    let v: serde_json::Value = serde_json::from_str(text).ok()?;
    if v["cell"] != cell.id || v["config"] != serde_json::to_value(&cell.config).ok()? {
        return None;
    }
    let metric = |x: &serde_json::Value| match x {
        serde_json::Value::Number(n) => n.as_f64(),
        serde_json::Value::String(s) if s == "inf" => Some(f64::INFINITY),
        serde_json::Value::String(s) if s == "-inf" => Some(f64::NEG_INFINITY),
        _ => None,
    };
    let metrics = Metrics(
        v["metrics"]
            .as_object()?
            .iter()
            .map(|(k, x)| (k.clone(), metric(x)))
            .collect(),
    );
    let info = &v["info"];
    let info = cuqds_contract::DatasetInfo {
        protocol: info["protocol"].as_str().unwrap_or_default().to_string(),
        change_points: serde_json::from_value(info["change_points"].clone()).unwrap_or_default(),
        skipped: serde_json::from_value(info["skipped"].clone()).unwrap_or_default(),
    };
    Some(CellResult {
        cell: cell.clone(),
        metrics,
        ns_per_step: metric(&v["ns_per_step"]),
        info: std::sync::Arc::new(info),
    })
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
