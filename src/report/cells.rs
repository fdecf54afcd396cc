//! The per-cell tables of a run (SPEC §8): accuracy, uncertainty and calibration, the
//! calibrator league table, the config's extra `tables:`, and the dry run's cell list.
use super::leaderboard::{leaderboard, Leaderboard};
use super::{csv_number, fmt_metric, markdown_table, pivot, uq_quality, Rendered, Skills};
use super::{where_text, SummaryRow, Table};
use crate::config::{preset, Experiment, LeaderboardSpec, TableSpec, NAMED_BY};
use crate::metrics::{bar, names, Metrics};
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
            TableSpec::Preset { preset: name } if name == "bar" => {
                bar_table(rows).map(Rendered::Table)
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
         {w}-step miss rate is ≤ alpha + {tol} (– without change points); bar: ✓ where {bar}.\n\n",
        w = crate::metrics::RECOVERY_WINDOW,
        tol = crate::metrics::RECOVERY_TOLERANCE,
        bar = bar::text(),
    );
    let mut table = cell_table(
        "Calibrator league table (test stream)",
        &exp.axes,
        &rows,
        names::LEAGUE_TABLE,
    );
    let marks: Vec<Option<bool>> = results.iter().map(|r| bar::meets(&r.metrics)).collect();
    add_bar_column(&mut table, &marks);
    Some(Section {
        stem: "league",
        note,
        table,
    })
}

/// The text of a bar mark: ✓ where met, blank where missed, – where not judged.
fn mark(m: Option<bool>) -> &'static str {
    match m {
        Some(true) => "✓",
        Some(false) => "",
        None => "–",
    }
}

/// A bar mark in a CSV: `true`, `false`, empty where not judged.
fn csv_mark(m: Option<bool>) -> String {
    m.map(|b| b.to_string()).unwrap_or_default()
}

/// Appends the `bar` column ([`bar::meets`] of each row, in row order) to a per-cell
/// table: ✓ / blank in the text, `true` / `false` in the CSV.
fn add_bar_column(t: &mut Table, marks: &[Option<bool>]) {
    t.header.push("bar".into());
    for (row, &m) in t.rows.iter_mut().zip(marks) {
        row.push(mark(m).into());
    }
    if let Some((header, lines)) = &mut t.data {
        header.push("bar".into());
        for (line, &m) in lines.iter_mut().zip(marks) {
            line.push(csv_mark(m));
        }
    }
}

/// The `bar` preset: one row per calibrator (with the other plugin axes that vary),
/// one column per combination of the remaining axes that vary (the ETH/UCY league:
/// the scenes), each entry CR / LCE_100 / infinite share with ✓ where the cell meets
/// [`bar`], and a last column saying whether the row meets it everywhere (`yes
/// (5/5)`). Cells without a CR are left out. The CSV has one line per cell: its
/// axes, the three metrics and the mark.
pub fn bar_table(rows: &[SummaryRow]) -> Option<Table> {
    let kept: Vec<&SummaryRow> = rows
        .iter()
        .filter(|r| r.metrics.get(names::CR).is_some())
        .collect();
    let (row_axes, col_axes) = bar_axes(&kept)?;
    let key = |r: &SummaryRow, on: &[&str]| -> Vec<String> {
        on.iter()
            .map(|a| r.axis(a).unwrap_or("–").to_string())
            .collect()
    };
    let mut row_keys: Vec<Vec<String>> = Vec::new();
    let mut col_keys: Vec<Vec<String>> = Vec::new();
    for r in &kept {
        for (k, on) in [(&mut row_keys, &row_axes), (&mut col_keys, &col_axes)] {
            let v = key(r, on);
            if !k.contains(&v) {
                k.push(v);
            }
        }
    }
    let mut header: Vec<String> = row_axes.iter().map(|a| a.to_string()).collect();
    header.extend(col_keys.iter().map(|ck| match ck.is_empty() {
        true => BAR_METRICS.join(" / "),
        false => ck.join(", "),
    }));
    header.push("bar everywhere".into());
    let (mut body, mut data) = (Vec::new(), Vec::new());
    for rk in &row_keys {
        let mut line = rk.clone();
        let mut met = 0;
        for ck in &col_keys {
            let found = kept
                .iter()
                .find(|r| key(r, &row_axes) == *rk && key(r, &col_axes) == *ck);
            let Some(cell) = found else {
                line.push("–".into());
                continue;
            };
            let (text, csv, m) = bar_entry(&cell.metrics);
            met += (m == Some(true)) as usize;
            line.push(text);
            data.push(rk.iter().chain(ck).cloned().chain(csv).collect());
        }
        let all = if met == col_keys.len() { "yes" } else { "no" };
        line.push(format!("{all} ({met}/{})", col_keys.len()));
        body.push(line);
    }
    let mut data_header: Vec<String> = row_axes
        .iter()
        .chain(&col_axes)
        .map(|a| a.to_string())
        .collect();
    data_header.extend(BAR_METRICS.iter().map(|m| m.to_string()));
    data_header.push("bar".into());
    Some(Table {
        title: format!(
            "The bar — {}, ✓ where {}",
            BAR_METRICS.join(" / "),
            bar::text()
        ),
        header,
        rows: body,
        data: Some((data_header, data)),
        label_cols: row_axes.len(),
    })
}

/// The metrics the bar judges, in the order of the `bar` table's entries.
const BAR_METRICS: [&str; 3] = [names::CR, names::LCE_100, names::INFINITE_SHARE];

/// The row axes of the `bar` table (the calibrator, and the other plugin axes where
/// they vary) and its column axes (every other axis that varies); `None` without cells.
fn bar_axes<'a>(kept: &[&'a SummaryRow]) -> Option<(Vec<&'a str>, Vec<&'a str>)> {
    let varies = |a: &str| {
        let mut v = kept.iter().filter_map(|r| r.axis(a));
        let first = v.next();
        v.any(|x| Some(x) != first)
    };
    let plugin = |a: &str| NAMED_BY.contains(&a) || a == "region";
    let axes: Vec<&'a str> = kept.first()?.axes.iter().map(|(a, _)| a.as_str()).collect();
    let rows = axes
        .iter()
        .copied()
        .filter(|a| *a == "calibrator" || (plugin(a) && varies(a)))
        .collect();
    let cols = axes
        .iter()
        .copied()
        .filter(|a| !plugin(a) && varies(a))
        .collect();
    Some((rows, cols))
}

/// One entry of the `bar` table: its text (`CR / LCE_100 / infinite share ✓`), its
/// CSV fields (the three metrics and the mark) and the mark.
fn bar_entry(m: &Metrics) -> (String, Vec<String>, Option<bool>) {
    let meets = bar::meets(m);
    let vals: Vec<String> = BAR_METRICS.iter().map(|n| fmt_metric(m.get(n))).collect();
    let text = format!("{} {}", vals.join(" / "), mark(meets));
    let mut csv: Vec<String> = BAR_METRICS.iter().map(|n| csv_number(m.get(n))).collect();
    csv.push(csv_mark(meets));
    (text.trim_end().to_string(), csv, meets)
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A league cell: the scene, the calibrator, and the bar's three metrics.
    fn cell(scene: &str, cal: &str, gap: f64, lce: f64, inf: f64) -> SummaryRow {
        SummaryRow {
            cell: format!("{scene}-{cal}"),
            axes: vec![
                ("dataset.params.scene".into(), scene.into()),
                ("calibrator".into(), cal.into()),
                ("model".into(), "constant_velocity".into()),
            ],
            metrics: Metrics(vec![
                (names::CR.into(), Some(0.9 - gap)),
                (names::COVERAGE_GAP.into(), Some(gap)),
                (names::LCE_100.into(), Some(lce)),
                (names::INFINITE_SHARE.into(), Some(inf)),
            ]),
        }
    }

    #[test]
    fn bar_table_marks_cells_that_meet_all_three() {
        let rows = vec![
            cell("eth", "good", 0.005, 0.08, 0.0),
            cell("hotel", "good", 0.0, 0.10, 0.01),
            cell("eth", "bad", 0.02, 0.05, 0.0),  // CR too far
            cell("hotel", "bad", 0.0, 0.12, 0.0), // LCE_100 too large
            cell("eth", "inf", 0.0, 0.05, 0.02),  // too many infinite intervals
            cell("hotel", "inf", 0.001, 0.05, 0.0),
        ];
        let t = bar_table(&rows).unwrap();
        assert_eq!(t.header, ["calibrator", "eth", "hotel", "bar everywhere"]);
        assert_eq!(t.rows[0][1], "0.8950 / 0.0800 / 0.0000 ✓");
        assert_eq!(t.rows[0][2], "0.9000 / 0.1000 / 0.0100 ✓");
        assert_eq!(t.rows[0][3], "yes (2/2)");
        assert_eq!(
            t.rows[1][1..],
            [
                "0.8800 / 0.0500 / 0.0000",
                "0.9000 / 0.1200 / 0.0000",
                "no (0/2)"
            ]
        );
        assert_eq!(t.rows[2][1], "0.9000 / 0.0500 / 0.0200");
        assert!(t.rows[2][2].ends_with('✓') && t.rows[2][3] == "no (1/2)");
        let csv = t.csv();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(
            lines[0],
            "calibrator,dataset.params.scene,cr,lce_100,infinite_share,bar"
        );
        assert_eq!(lines[1], "good,eth,0.895,0.08,0,true");
        assert!(lines[3].ends_with(",false"), "{}", lines[3]);
        assert!(t.latex().contains("$\\checkmark$"));
        // Uncalibrated cells are left out; nothing calibrated, no table.
        let mut none = cell("eth", "none", 0.0, 0.0, 0.0);
        none.metrics = Metrics::default();
        assert!(bar_table(&[none]).is_none());
    }

    #[test]
    fn the_bar_column_follows_the_rows() {
        let rows = [
            cell("eth", "good", 0.0, 0.1, 0.0),
            cell("eth", "bad", 0.0, 0.2, 0.0),
        ];
        let labelled: Vec<(Vec<String>, &Metrics)> = rows
            .iter()
            .map(|r| (vec![r.cell.clone()], &r.metrics))
            .collect();
        let mut t = cell_table("t", &["cell".into()], &labelled, &[names::CR]);
        let marks: Vec<Option<bool>> = rows.iter().map(|r| bar::meets(&r.metrics)).collect();
        add_bar_column(&mut t, &marks);
        assert_eq!(t.header, ["cell", "cr", "bar"]);
        assert_eq!(t.rows[0], ["eth-good", "0.9000", "✓"]);
        assert_eq!(t.rows[1], ["eth-bad", "0.9000", ""]);
        let csv = t.csv();
        assert_eq!(csv.lines().nth(1), Some("eth-good,0.9,true"));
        assert_eq!(csv.lines().nth(2), Some("eth-bad,0.9,false"));
    }
}
