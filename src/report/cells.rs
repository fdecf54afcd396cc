//! The per-cell tables of a run (SPEC §8): accuracy, uncertainty and calibration, the
//! calibrator league table, the config's extra `tables:`, and the dry run's cell list.
use super::{fmt_metric, markdown_table, pivot, uq_quality, Skills, SummaryRow, Table};
use crate::config::{preset, Experiment, TableSpec, NAMED_BY};
use crate::metrics::{names, Metrics};
use crate::pipeline::CellResult;

/// One row per cell: its axis values, then the chosen metrics (missing columns dropped).
pub fn markdown(axes: &[String], rows: &[(Vec<String>, &Metrics)], metrics: &[&str]) -> String {
    let present: Vec<&str> = metrics
        .iter()
        .copied()
        .filter(|m| rows.iter().any(|(_, r)| r.0.iter().any(|(n, _)| n == m)))
        .collect();
    let mut header: Vec<String> = if axes.is_empty() {
        NAMED_BY.map(String::from).to_vec()
    } else {
        axes.to_vec()
    };
    header.extend(present.iter().map(|s| s.to_string()));
    let body: Vec<Vec<String>> = rows
        .iter()
        .map(|(labels, m)| {
            let mut r = labels.clone();
            r.extend(present.iter().map(|n| fmt_metric(m.get(n))));
            r
        })
        .collect();
    markdown_table(&header, &body)
}

/// Results as summary rows for the pivots, named by their axes and plugins.
pub fn summary_rows(results: &[CellResult]) -> Vec<SummaryRow> {
    results
        .iter()
        .map(|r| SummaryRow {
            cell: r.cell.id.clone(),
            axes: r.cell.named_axes(),
            metrics: r.metrics.clone(),
        })
        .collect()
}

/// Whether the config asks for the `uq_quality` table (which needs `output::skill`).
pub fn wants_uq_quality(exp: &Experiment) -> bool {
    exp.tables
        .iter()
        .any(|t| matches!(t, TableSpec::Preset { preset } if preset == "uq_quality"))
}

/// The config's `tables:` (presets and pivots) that apply to this run; `skills` feeds
/// the `uq_quality` preset.
pub fn extra_tables(exp: &Experiment, rows: &[SummaryRow], skills: &Skills) -> Vec<Table> {
    exp.tables
        .iter()
        .filter_map(|t| match t {
            TableSpec::Preset { preset: name } if name == "uq_quality" => uq_quality(rows, skills),
            TableSpec::Preset { preset: name } => preset(name).and_then(|p| pivot(&p, rows)),
            TableSpec::Pivot(p) => pivot(p, rows),
        })
        .collect()
}

/// Row labels of a result: its axis values, or for a single-cell run its model,
/// estimator and calibrator (never a bare cell id).
fn labels(r: &CellResult) -> Vec<String> {
    if r.cell.axes.is_empty() {
        NAMED_BY.iter().map(|a| r.cell.plugin_label(a)).collect()
    } else {
        r.cell.axes.iter().map(|(_, v)| v.clone()).collect()
    }
}

/// Every distinct dataset of the run (a matrix may hold several, e.g. the five
/// ETH/UCY held-out scenes), each once, with the cells that used it.
fn data_facts(results: &[CellResult]) -> String {
    let mut seen: Vec<(&cuqds_contract::DatasetInfo, Vec<&str>)> = Vec::new();
    for r in results {
        match seen.iter_mut().find(|(i, _)| **i == *r.info) {
            Some((_, cells)) => cells.push(&r.cell.id),
            None => seen.push((&r.info, vec![&r.cell.id])),
        }
    }
    let mut out = String::new();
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
    out
}

/// The run's tables in Markdown.
pub fn render_tables(exp: &Experiment, results: &[CellResult]) -> String {
    let mut out = format!("# {}\n\n{}", exp.name, data_facts(results));
    let rows: Vec<(Vec<String>, &Metrics)> =
        results.iter().map(|r| (labels(r), &r.metrics)).collect();
    let ks = results
        .first()
        .map(|r| r.cell.config.metrics.ks.clone())
        .unwrap_or_default();
    let accuracy: Vec<String> = ks
        .iter()
        .flat_map(|&k| [names::min_ade(k), names::min_fde(k), names::miss_rate(k)])
        .collect();
    let acc_refs: Vec<&str> = accuracy.iter().map(String::as_str).collect();
    out.push_str("## Accuracy (test stream)\n\n");
    out.push_str(&markdown(&exp.axes, &rows, &acc_refs));
    out.push_str("\n\n## Uncertainty and calibration (test stream)\n\n");
    out.push_str(&markdown(&exp.axes, &rows, names::CALIBRATION_TABLE));
    if results
        .iter()
        .any(|r| r.metrics.0.iter().any(|(n, _)| n == names::INTERVAL_SCORE))
    {
        out.push_str(
            "\n\n## Uncertainty quality (test stream)\n\nsigma_rank_corr: Spearman(sigma, \
             top-mode ADE); ssc_gap_*: worst |coverage − (1 − alpha)| over the sigma / \
             last-speed quintiles; interval_score: mean 2q·sigma + (2/alpha)·sigma·max(0, s − q).\n\n",
        );
        out.push_str(&markdown(&exp.axes, &rows, names::UQ_TABLE));
    }
    if results
        .iter()
        .any(|r| r.metrics.0.iter().any(|(n, _)| n == names::AREA_MEAN))
    {
        out.push_str(
            "\n\n## Regions (test stream)\n\narea_*: m² of the region at q, mean over future \
             steps (area_final: the last step), over the steps with a finite q; horizon_gap: \
             worst |coverage of future step j − (1 − alpha)|; retention_auc: area under the \
             top-mode ADE retention curve by sigma (_norm: 1 oracle, 0 random).\n\n",
        );
        out.push_str(&markdown(&exp.axes, &rows, names::REGION_TABLE));
    }
    out.push_str(&league_table(exp, results));
    out.push('\n');
    out
}

/// The calibrator league table (SPEC §8): one row per cell (its axis values, so one
/// row per calibrator in a calibrator matrix) with the coverage, local-coverage,
/// recovery, width and speed columns. ns/step is wall time and varies run to run;
/// it is shown here but kept out of `summary.json`. Empty when no cell was calibrated.
pub fn league_table(exp: &Experiment, results: &[CellResult]) -> String {
    if !results.iter().any(|r| r.metrics.get(names::CR).is_some()) {
        return String::new();
    }
    let with_time: Vec<Metrics> = results
        .iter()
        .map(|r| {
            let mut m = r.metrics.clone();
            m.push(names::NS_PER_STEP, r.ns_per_step);
            m
        })
        .collect();
    let rows: Vec<(Vec<String>, &Metrics)> = results.iter().map(labels).zip(&with_time).collect();
    let mut out = String::from("\n\n## Calibrator league table (test stream)\n\n");
    out.push_str(&format!(
        "LCE_w: worst |coverage of w consecutive steps − (1 − alpha)|; recovery: mean steps, \
         after the first {w}-step window past each known change point, until the trailing \
         {w}-step miss rate is ≤ alpha + {tol} (– without change points).\n\n",
        w = crate::metrics::RECOVERY_WINDOW,
        tol = crate::metrics::RECOVERY_TOLERANCE
    ));
    out.push_str(&markdown(&exp.axes, &rows, names::LEAGUE_TABLE));
    out
}

/// `cuqds run --dry-run`: the cells of an experiment, one row each, with the training
/// and inference group they share and, from `checkpoints` (each group's cache key,
/// `pipeline::checkpoint_keys`), the group whose training of the checkpoint they use
/// (groups with one key train it once; `–`: no cached checkpoint).
pub fn dry_run(exp: &Experiment, checkpoints: &[Option<String>]) -> String {
    let groups = exp.groups();
    // The first group with each key trains it.
    let trains = |g: usize| {
        let key = checkpoints.get(g)?.as_ref()?;
        checkpoints.iter().position(|k| k.as_ref() == Some(key))
    };
    let mut header = vec!["cell".to_string()];
    header.extend(exp.axes.iter().cloned());
    header.extend(["group".into(), "checkpoint".into()]);
    let mut body = Vec::new();
    for c in &exp.cells {
        let g = groups
            .iter()
            .position(|g| g.iter().any(|x| x.id == c.id))
            .unwrap_or(0);
        let mut row = vec![c.id.clone()];
        row.extend(c.axes.iter().map(|(_, v)| v.clone()));
        row.push((g + 1).to_string());
        row.push(trains(g).map_or("–".into(), |t| format!("group {}", t + 1)));
        body.push(row);
    }
    let mut shared = Vec::new();
    for t in 0..groups.len() {
        let users: Vec<String> = (0..groups.len())
            .filter(|&g| g != t && trains(g) == Some(t))
            .map(|g| (g + 1).to_string())
            .collect();
        if !users.is_empty() {
            shared.push(format!(
                "group(s) {} reuse the checkpoint of group {}",
                users.join(", "),
                t + 1
            ));
        }
    }
    let distinct = (0..groups.len()).filter(|&g| trains(g) == Some(g)).count();
    format!(
        "{}\n{} cell(s), {} training/inference group(s), {distinct} checkpoint(s) to train{}\n",
        markdown_table(&header, &body),
        exp.cells.len(),
        groups.len(),
        shared.iter().map(|l| format!("\n{l}")).collect::<String>()
    )
}
