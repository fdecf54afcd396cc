//! The per-cell tables of a run (SPEC §8): accuracy, uncertainty and calibration, the
//! calibrator league table, the config's extra `tables:`, and the dry run's cell list.
use super::leaderboard::{leaderboard, Leaderboard};
use super::{csv_number, fmt_metric, markdown_table, pivot, uq_quality, Rendered, Skills};
use super::{where_text, SummaryRow, Table};
use crate::config::{preset, Experiment, LeaderboardSpec, TableSpec, NAMED_BY};
use crate::metrics::{names, Metrics};
use crate::pipeline::CellResult;

/// One row per cell: its axis values, then the chosen metrics (missing columns dropped).
pub fn markdown(axes: &[String], rows: &[(Vec<String>, &Metrics)], metrics: &[&str]) -> String {
    let t = cell_table("", axes, rows, metrics);
    markdown_table(&t.header, &t.rows)
}

/// [`markdown`]'s table with its numeric CSV form (full precision).
fn cell_table(
    title: &str,
    axes: &[String],
    rows: &[(Vec<String>, &Metrics)],
    metrics: &[&str],
) -> Table {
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
    let line = |labels: &[String], m: &Metrics, f: &dyn Fn(Option<f64>) -> String| {
        let mut r = labels.to_vec();
        r.extend(present.iter().map(|n| f(m.get(n))));
        r
    };
    let body = rows
        .iter()
        .map(|(l, m)| line(l, m, &|v| fmt_metric(v)))
        .collect();
    let data = rows
        .iter()
        .map(|(l, m)| line(l, m, &|v| csv_number(v)))
        .collect();
    Table {
        title: title.to_string(),
        data: Some((header.clone(), data)),
        label_cols: header.len() - present.len(),
        header,
        rows: body,
    }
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

/// 1 − alpha when every cell has the same alpha (the target of coverage metrics).
pub fn target(exp: &Experiment) -> Option<f64> {
    let alpha = exp.cells.first()?.config.alpha;
    exp.cells
        .iter()
        .all(|c| c.config.alpha == alpha)
        .then_some(1.0 - alpha)
}

/// The config's `tables:` (presets, leaderboards and pivots) that apply to this run;
/// `skills` feeds the `uq_quality` preset. A pivot's `where` is named in its title.
pub fn extra_tables(exp: &Experiment, rows: &[SummaryRow], skills: &Skills) -> Vec<Rendered> {
    let board =
        |spec: &LeaderboardSpec| leaderboard(spec, rows, target(exp)).map(Rendered::Leaderboard);
    exp.tables
        .iter()
        .filter_map(|t| match t {
            TableSpec::Preset { preset: name } if name == "uq_quality" => {
                uq_quality(rows, skills).map(Rendered::Table)
            }
            TableSpec::Preset { preset: name } if name == "leaderboard" => {
                board(&LeaderboardSpec::default())
            }
            TableSpec::Preset { preset: name } => preset(name)
                .and_then(|p| pivot(&p, rows))
                .map(Rendered::Table),
            TableSpec::Leaderboard { leaderboard: spec } => board(spec),
            TableSpec::Pivot(p) => pivot(p, rows).map(|mut t| {
                t.title.push_str(&where_text(&p.filter));
                Rendered::Table(t)
            }),
        })
        .collect()
}

/// The leaderboard a run gets without asking (issue 24): when it has more than one
/// seed and its `tables:` hold no leaderboard.
pub fn default_leaderboard(exp: &Experiment, rows: &[SummaryRow]) -> Option<Leaderboard> {
    let asked = exp.tables.iter().any(|t| match t {
        TableSpec::Preset { preset } => preset == "leaderboard",
        TableSpec::Leaderboard { .. } => true,
        TableSpec::Pivot(_) => false,
    });
    let spec = LeaderboardSpec::default();
    let mut seeds: Vec<&str> = rows.iter().filter_map(|r| r.axis(&spec.over)).collect();
    seeds.sort();
    seeds.dedup();
    if asked || seeds.len() < 2 {
        return None;
    }
    leaderboard(&spec, rows, target(exp))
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

/// One per-cell table of a run: its CSV stem, the Markdown heading's note, the table.
pub struct Section {
    pub stem: &'static str,
    pub note: String,
    pub table: Table,
}

/// The per-cell tables of a run (SPEC §8), in the order of `tables.md`: accuracy,
/// calibration, uncertainty quality and regions (where the run has them), and the
/// calibrator league table (when any cell was calibrated).
pub fn sections(exp: &Experiment, results: &[CellResult]) -> Vec<Section> {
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
    let has = |m: &str| {
        results
            .iter()
            .any(|r| r.metrics.0.iter().any(|(n, _)| n == m))
    };
    let section = |stem, title: &str, note: &str, metrics: &[&str]| Section {
        stem,
        note: note.to_string(),
        table: cell_table(title, &exp.axes, &rows, metrics),
    };
    // No accuracy without a model (`cuqds calibrate`'s score streams).
    let mut out: Vec<Section> = acc_refs
        .iter()
        .any(|m| has(m))
        .then(|| section("accuracy", "Accuracy (test stream)", "", &acc_refs))
        .into_iter()
        .collect();
    out.push(section(
        "calibration",
        "Uncertainty and calibration (test stream)",
        "",
        names::CALIBRATION_TABLE,
    ));
    if has(names::INTERVAL_SCORE) {
        out.push(section(
            "uq",
            "Uncertainty quality (test stream)",
            "sigma_rank_corr: Spearman(sigma, top-mode ADE); ssc_gap_*: worst |coverage − \
             (1 − alpha)| over the sigma / last-speed quintiles; interval_score: mean \
             2q·sigma + (2/alpha)·sigma·max(0, s − q).\n\n",
            names::UQ_TABLE,
        ));
    }
    if has(names::AREA_MEAN) {
        out.push(section(
            "regions",
            "Regions (test stream)",
            "area_*: m² of the region at q, mean over future steps (area_final: the last \
             step), over the steps with a finite q; horizon_gap: worst |coverage of future \
             step j − (1 − alpha)|; retention_auc: area under the top-mode ADE retention \
             curve by sigma (_norm: 1 oracle, 0 random).\n\n",
            names::REGION_TABLE,
        ));
    }
    out.extend(league_table(exp, results));
    out
}

/// The run's tables in Markdown: the data facts and the per-cell [`sections`].
pub fn render_tables(exp: &Experiment, results: &[CellResult]) -> String {
    let mut out = format!("# {}\n\n{}", exp.name, data_facts(results));
    for (i, s) in sections(exp, results).iter().enumerate() {
        if i > 0 {
            out.push_str("\n\n");
        }
        out.push_str(&format!("## {}\n\n{}", s.table.title, s.note));
        out.push_str(&markdown_table(&s.table.header, &s.table.rows));
    }
    out.push('\n');
    out
}

/// The calibrator league table (SPEC §8): one row per cell (its axis values, so one
/// row per calibrator in a calibrator matrix) with the coverage, local-coverage,
/// recovery, width and speed columns. ns/step is wall time and varies run to run;
/// it is shown here but kept out of `summary.json`. `None` when no cell was calibrated.
pub fn league_table(exp: &Experiment, results: &[CellResult]) -> Option<Section> {
    if !results.iter().any(|r| r.metrics.get(names::CR).is_some()) {
        return None;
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
    let note = format!(
        "LCE_w: worst |coverage of w consecutive steps − (1 − alpha)|; recovery: mean steps, \
         after the first {w}-step window past each known change point, until the trailing \
         {w}-step miss rate is ≤ alpha + {tol} (– without change points).\n\n",
        w = crate::metrics::RECOVERY_WINDOW,
        tol = crate::metrics::RECOVERY_TOLERANCE
    );
    Some(Section {
        stem: "league",
        note,
        table: cell_table(
            "Calibrator league table (test stream)",
            &exp.axes,
            &rows,
            names::LEAGUE_TABLE,
        ),
    })
}

/// `cuqds run --dry-run`: the cells of an experiment, one row each, with the training
/// and inference group they share.
pub fn dry_run(exp: &Experiment) -> String {
    let groups = exp.groups();
    let mut header = vec!["cell".to_string()];
    header.extend(exp.axes.iter().cloned());
    header.push("group".into());
    let mut body = Vec::new();
    for c in &exp.cells {
        let g = groups
            .iter()
            .position(|g| g.iter().any(|x| x.id == c.id))
            .unwrap_or(0);
        let mut row = vec![c.id.clone()];
        row.extend(c.axes.iter().map(|(_, v)| v.clone()));
        row.push((g + 1).to_string());
        body.push(row);
    }
    format!(
        "{}\n{} cell(s), {} training/inference group(s)\n",
        markdown_table(&header, &body),
        exp.cells.len(),
        groups.len()
    )
}
