//! Tables from a run's summary (SPEC §8): the paper's five tables as presets, a
//! generic pivot (rows and columns from axes, chosen metrics, mean ± std over the
//! remaining axes such as seeds), and Markdown / CSV / LaTeX (booktabs) rendering.
//! Everything here works from [`SummaryRow`]s, so `cuqds tables RUN_DIR` re-renders
//! from `summary.parquet` without rerunning, and new plugins need no code here.
use crate::metrics::uq::{self, Skill};
use crate::metrics::{names, Metrics};
use crate::output::tables::fmt_metric;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// One cell of a run's summary.
#[derive(Debug, Clone, PartialEq)]
pub struct SummaryRow {
    pub cell: String,
    pub axes: Vec<(String, String)>,
    pub metrics: Metrics,
}

impl SummaryRow {
    pub fn axis(&self, name: &str) -> Option<&str> {
        self.axes
            .iter()
            .find(|(a, _)| a == name)
            .map(|(_, v)| v.as_str())
    }
}

/// A pivot table: `rows` × `cols` axes, one column group per metric.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Pivot {
    pub title: String,
    pub rows: Vec<String>,
    pub cols: Vec<String>,
    pub metrics: Vec<String>,
    /// Keep cells whose axis value (or its plugin name, the part before `(`) is one of
    /// the listed values.
    #[serde(rename = "where")]
    pub filter: BTreeMap<String, Vec<String>>,
}

/// A table request in a config's `tables:` list.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum TableSpec {
    Preset { preset: String },
    Pivot(Pivot),
}

pub const PRESETS: &[&str] = &[
    "accuracy",
    "nll_cr",
    "uc",
    "gpr_vs_direct",
    "cp_vs_pcontrol",
    "uq_quality",
];

fn accuracy_metrics() -> Vec<String> {
    [
        "min_ade_6",
        "min_fde_6",
        "mr_6",
        "min_ade_1",
        "min_fde_1",
        "mr_1",
    ]
    .map(String::from)
    .to_vec()
}

fn strs(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// The paper's tables (SPEC §8) as pivots over the axes `model`, `estimator`,
/// `calibrator` (each used only where the run has it).
pub fn preset(name: &str) -> Option<Pivot> {
    let mut filter = BTreeMap::new();
    let p = match name {
        "accuracy" => {
            filter.insert("estimator".into(), strs(&["none", "spci", "gpr"]));
            Pivot {
                title: "Table 1 — accuracy: base vs +SPCI vs +CUQDS".into(),
                rows: strs(&["model"]),
                cols: strs(&["estimator"]),
                metrics: accuracy_metrics(),
                filter,
            }
        }
        "nll_cr" => {
            filter.insert("estimator".into(), strs(&["spci", "gpr"]));
            filter.insert("calibrator".into(), strs(&["p_control"]));
            Pivot {
                title: "Table 2 — NLL and CR: +SPCI vs +CUQDS (P-control)".into(),
                rows: strs(&["model"]),
                cols: strs(&["estimator"]),
                metrics: strs(&["nll", "cr"]),
                filter,
            }
        }
        "uc" => {
            filter.insert("estimator".into(), strs(&["gpr"]));
            filter.insert("calibrator".into(), strs(&["none", "p_control"]));
            Pivot {
                title: "Table 3 — CR with vs without the calibrator (UC), +CUQDS".into(),
                // One row per gpr configuration (e.g. `variant: paper` next to the
                // default), rather than their mean.
                rows: strs(&["model", "estimator"]),
                cols: strs(&["calibrator"]),
                metrics: strs(&["cr"]),
                filter,
            }
        }
        "gpr_vs_direct" => {
            filter.insert("estimator".into(), strs(&["gpr", "direct"]));
            Pivot {
                title: "Table 4 — GPR vs direct modelling (accuracy)".into(),
                rows: strs(&["model"]),
                cols: strs(&["estimator"]),
                metrics: accuracy_metrics(),
                filter,
            }
        }
        "cp_vs_pcontrol" => {
            filter.insert("estimator".into(), strs(&["gpr"]));
            filter.insert("calibrator".into(), strs(&["split_cp", "p_control"]));
            Pivot {
                title: "Table 5 — split CP vs P-control (CR), +CUQDS".into(),
                rows: strs(&["model", "estimator"]),
                cols: strs(&["calibrator"]),
                metrics: strs(&["cr"]),
                filter,
            }
        }
        // Evaluated by [`uq_quality`] (its rows depend on the run, its skill column on
        // the cells' steps); this form names its metrics for the config checks.
        "uq_quality" => Pivot {
            title: uq_quality_title(),
            rows: strs(&["estimator"]),
            cols: strs(&["calibrator"]),
            metrics: names::UQ_TABLE
                .iter()
                .chain(&[names::INTERVAL_SCORE_SKILL])
                .map(|s| s.to_string())
                .collect(),
            filter,
        },
        _ => return None,
    };
    Some(p)
}

/// The plugin name of an axis label: `p_control(beta=0.1)` → `p_control`.
pub(crate) fn plugin_name(label: &str) -> &str {
    label.split('(').next().unwrap_or(label)
}

/// A rendered table: header and string cells.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    pub title: String,
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

/// Mean and sample standard deviation; no deviation for one value or for identical
/// values (cells that share one inference pass, e.g. accuracy across calibrators).
fn mean_std(v: &[f64]) -> (f64, Option<f64>) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    if v.len() < 2 || !mean.is_finite() || v.iter().all(|x| *x == v[0]) {
        return (mean, None);
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, Some(var.sqrt()))
}

/// Evaluate a pivot. Axes the run does not have are dropped from rows/cols/filters;
/// `None` when no cell is left or no metric is present.
pub fn pivot(p: &Pivot, rows: &[SummaryRow]) -> Option<Table> {
    pivot_with(p, rows, &|_, _| None)
}

/// The text of one table entry: mean ± std of the metric over the entry's cells.
fn mean_text(metric: &str, cells: &[&SummaryRow]) -> String {
    let vals: Vec<f64> = cells.iter().filter_map(|r| r.metrics.get(metric)).collect();
    if vals.is_empty() {
        return "–".into();
    }
    match mean_std(&vals) {
        (mean, Some(sd)) => format!("{} ± {}", fmt_metric(Some(mean)), fmt_metric(Some(sd))),
        (mean, None) => fmt_metric(Some(mean)),
    }
}

/// `metric, metric by row axis × col axis` when a pivot has no title.
fn default_title(metrics: &[&String], axes: &[&String]) -> String {
    let mut t = metrics
        .iter()
        .map(|m| m.as_str())
        .collect::<Vec<_>>()
        .join(", ");
    if !axes.is_empty() {
        let by: Vec<&str> = axes.iter().map(|a| a.as_str()).collect();
        t.push_str(&format!(" by {}", by.join(" × ")));
    }
    t
}

/// The row axes, then one column per metric × column key.
fn header(row_axes: &[&String], metrics: &[&String], col_keys: &[Vec<String>]) -> Vec<String> {
    let mut header: Vec<String> = if row_axes.is_empty() {
        vec!["".into()]
    } else {
        row_axes.iter().map(|a| a.to_string()).collect()
    };
    for m in metrics {
        for ck in col_keys {
            header.push(if ck.is_empty() {
                m.to_string()
            } else {
                format!("{m} [{}]", ck.join(", "))
            });
        }
    }
    header
}

/// Text of an entry (metric, the entry's cells) where a table formats it itself;
/// `None` leaves the mean ± std.
type EntryText<'a> = dyn Fn(&str, &[&SummaryRow]) -> Option<String> + 'a;

/// [`pivot`] with some entries formatted by `text`.
fn pivot_with(p: &Pivot, rows: &[SummaryRow], text: &EntryText) -> Option<Table> {
    let has_axis = |a: &str| rows.iter().any(|r| r.axis(a).is_some());
    let row_axes: Vec<&String> = p.rows.iter().filter(|a| has_axis(a)).collect();
    let col_axes: Vec<&String> = p.cols.iter().filter(|a| has_axis(a)).collect();
    let kept: Vec<&SummaryRow> = rows
        .iter()
        .filter(|r| {
            p.filter.iter().all(|(axis, allowed)| match r.axis(axis) {
                None => true,
                Some(v) => allowed.iter().any(|a| a == v || a == plugin_name(v)),
            })
        })
        .collect();
    let metrics: Vec<&String> = p
        .metrics
        .iter()
        .filter(|m| {
            kept.iter()
                .any(|r| r.metrics.0.iter().any(|(n, _)| n == *m))
        })
        .collect();
    if kept.is_empty() || metrics.is_empty() {
        return None;
    }
    let key = |r: &SummaryRow, axes: &[&String]| -> Vec<String> {
        axes.iter()
            .map(|a| r.axis(a).unwrap_or("–").to_string())
            .collect()
    };
    let mut row_keys: Vec<Vec<String>> = Vec::new();
    let mut col_keys: Vec<Vec<String>> = Vec::new();
    for r in &kept {
        let (rk, ck) = (key(r, &row_axes), key(r, &col_axes));
        if !row_keys.contains(&rk) {
            row_keys.push(rk);
        }
        if !col_keys.contains(&ck) {
            col_keys.push(ck);
        }
    }
    let header = header(&row_axes, &metrics, &col_keys);
    let mut out = Vec::new();
    for rk in &row_keys {
        let mut line = if rk.is_empty() {
            vec!["all".to_string()]
        } else {
            rk.clone()
        };
        for m in &metrics {
            for ck in &col_keys {
                let cells: Vec<&SummaryRow> = kept
                    .iter()
                    .copied()
                    .filter(|r| key(r, &row_axes) == *rk && key(r, &col_axes) == *ck)
                    .collect();
                line.push(text(m, &cells).unwrap_or_else(|| mean_text(m, &cells)));
            }
        }
        out.push(line);
    }
    let title = if p.title.is_empty() {
        let by: Vec<&String> = row_axes.iter().chain(&col_axes).copied().collect();
        default_title(&metrics, &by)
    } else {
        p.title.clone()
    };
    Some(Table {
        title,
        header,
        rows: out,
    })
}

/// A cell's interval-score skill in the `uq_quality` table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SkillEntry {
    /// The `constant` cell the others are compared with.
    Reference,
    Skill(Skill),
}

/// Cell id → its skill entry (cells without a reference are absent).
pub type Skills = BTreeMap<String, SkillEntry>;

/// `0.1530 [0.1210, 0.1840]`; `~` in front when the interval contains 0; no interval
/// when the bootstrap was not possible (infinite interval scores, no steps).
pub fn skill_text(e: Option<&SkillEntry>) -> String {
    match e {
        None => "–".into(),
        Some(SkillEntry::Reference) => "ref".into(),
        Some(SkillEntry::Skill(s)) => match (s.point, s.interval) {
            (None, _) => "–".into(),
            (Some(p), None) => fmt_metric(Some(p)),
            (Some(p), Some((lo, hi))) => format!(
                "{}{} [{}, {}]",
                if s.contains_zero() { "~" } else { "" },
                fmt_metric(Some(p)),
                fmt_metric(Some(lo)),
                fmt_metric(Some(hi))
            ),
        },
    }
}

/// The title of the `uq_quality` table (it says how to read the skill column).
pub fn uq_quality_title() -> String {
    format!(
        "Uncertainty quality — {skill} = 1 − IS / IS(constant, same other axes), \
         [{lvl} % moving-block bootstrap over test steps, block ⌈n^(1/3)⌉, {b} resamples, \
         seed {seed}]; ~: the interval contains 0",
        skill = names::INTERVAL_SCORE_SKILL,
        lvl = (uq::BOOTSTRAP_LEVEL * 100.0).round(),
        b = uq::BOOTSTRAP_RESAMPLES,
        seed = uq::BOOTSTRAP_SEED,
    )
}

/// The `uq_quality` preset: estimators × the uncertainty-quality metrics at each
/// calibrator, with the interval-score skill and its bootstrap interval from `skills`.
/// A bootstrap interval is a statement about one cell, and intervals of several cells
/// do not average into one, so this table averages nothing: every axis other than the
/// calibrator that takes more than one value (seed, model, …) joins the estimator as a
/// row key. Cells without an interval score (estimator `none`) are left out.
pub fn uq_quality(rows: &[SummaryRow], skills: &Skills) -> Option<Table> {
    let rows: Vec<SummaryRow> = rows
        .iter()
        .filter(|r| r.metrics.0.iter().any(|(n, _)| n == names::INTERVAL_SCORE))
        .cloned()
        .collect();
    let mut row_axes = vec!["estimator".to_string()];
    for (a, _) in &rows.first()?.axes {
        let mut values = rows.iter().filter_map(|r| r.axis(a));
        let first = values.next();
        let varies = values.any(|v| Some(v) != first);
        if a != "estimator" && a != "calibrator" && varies {
            row_axes.push(a.clone());
        }
    }
    let mut with_skill = rows;
    for r in &mut with_skill {
        match skills.get(&r.cell) {
            Some(SkillEntry::Reference) => r.metrics.push(names::INTERVAL_SCORE_SKILL, Some(0.0)),
            Some(SkillEntry::Skill(s)) => r.metrics.push(names::INTERVAL_SCORE_SKILL, s.point),
            None => {}
        }
    }
    let mut p = preset("uq_quality")?;
    p.rows = row_axes;
    pivot_with(&p, &with_skill, &|m, cells| match cells {
        [one] if m == names::INTERVAL_SCORE_SKILL => Some(skill_text(skills.get(&one.cell))),
        _ => None,
    })
}

impl Table {
    pub fn markdown(&self) -> String {
        let mut b = tabled::builder::Builder::default();
        b.push_record(self.header.clone());
        for r in &self.rows {
            b.push_record(r.clone());
        }
        format!(
            "## {}\n\n{}\n",
            self.title,
            b.build().with(tabled::settings::Style::markdown())
        )
    }

    pub fn csv(&self) -> String {
        let esc = |s: &str| {
            if s.contains([',', '"', '\n']) {
                format!("\"{}\"", s.replace('"', "\"\""))
            } else {
                s.to_string()
            }
        };
        let mut out = String::new();
        for r in std::iter::once(&self.header).chain(&self.rows) {
            out.push_str(&r.iter().map(|c| esc(c)).collect::<Vec<_>>().join(","));
            out.push('\n');
        }
        out
    }

    /// A LaTeX `booktabs` table.
    pub fn latex(&self) -> String {
        let esc = |s: &str| {
            s.replace('\\', "\\textbackslash{}")
                .replace('_', "\\_")
                .replace('%', "\\%")
                .replace('&', "\\&")
                .replace('#', "\\#")
                .replace('±', "$\\pm$")
                .replace('–', "--")
        };
        let mut out = format!(
            "% {}\n\\begin{{tabular}}{{l{}}}\n\\toprule\n",
            self.title,
            "r".repeat(self.header.len().saturating_sub(1))
        );
        out.push_str(
            &self
                .header
                .iter()
                .map(|h| esc(h))
                .collect::<Vec<_>>()
                .join(" & "),
        );
        out.push_str(" \\\\\n\\midrule\n");
        for r in &self.rows {
            out.push_str(&r.iter().map(|c| esc(c)).collect::<Vec<_>>().join(" & "));
            out.push_str(" \\\\\n");
        }
        out.push_str("\\bottomrule\n\\end{tabular}\n");
        out
    }
}

/// Read `summary.parquet` back into rows: string columns other than `cell` are axes,
/// float columns are metrics (null = not applicable).
pub fn read_summary(path: &std::path::Path) -> Result<Vec<SummaryRow>, String> {
    use arrow::array::{Array, Float64Array, StringArray};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let file = std::fs::File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| format!("{}: not a readable Parquet file: {e}", path.display()))?;
    let mut out = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|e| format!("{}: {e}", path.display()))?;
        let schema = batch.schema();
        let cell = batch
            .column_by_name("cell")
            .and_then(|c| c.as_any().downcast_ref::<StringArray>())
            .ok_or_else(|| format!("{}: no string column `cell`", path.display()))?;
        for i in 0..batch.num_rows() {
            let mut row = SummaryRow {
                cell: cell.value(i).to_string(),
                axes: Vec::new(),
                metrics: Metrics::default(),
            };
            for (f, col) in schema.fields().iter().zip(batch.columns()) {
                if f.name() == "cell" {
                    continue;
                }
                if let Some(s) = col.as_any().downcast_ref::<StringArray>() {
                    row.axes.push((f.name().clone(), s.value(i).to_string()));
                } else if let Some(x) = col.as_any().downcast_ref::<Float64Array>() {
                    row.metrics
                        .push(f.name().clone(), (!x.is_null(i)).then(|| x.value(i)));
                }
            }
            out.push(row);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(model: &str, est: &str, cal: &str, seed: &str, cr: f64) -> SummaryRow {
        SummaryRow {
            cell: String::new(),
            axes: vec![
                ("model".into(), model.into()),
                ("estimator".into(), est.into()),
                ("calibrator".into(), cal.into()),
                ("seed".into(), seed.into()),
            ],
            metrics: Metrics(vec![("cr".into(), Some(cr)), ("nll".into(), None)]),
        }
    }

    #[test]
    fn pivot_means_over_seeds_and_filters_by_plugin_name() {
        let rows = vec![
            row("mlp", "gpr", "split_cp", "1", 0.8),
            row("mlp", "gpr", "split_cp", "2", 0.6),
            row("mlp", "gpr", "p_control(beta=0.1)", "1", 0.9),
            row("mlp", "gpr", "p_control(beta=0.1)", "2", 0.9),
            row("mlp", "spci", "p_control(beta=0.1)", "1", 0.5),
        ];
        let t = pivot(&preset("cp_vs_pcontrol").unwrap(), &rows).unwrap();
        assert_eq!(
            t.header,
            vec![
                "model",
                "estimator",
                "cr [split_cp]",
                "cr [p_control(beta=0.1)]"
            ]
        );
        assert_eq!(
            t.rows,
            vec![vec![
                "mlp".to_string(),
                "gpr".into(),
                "0.7000 ± 0.1414".into(),
                "0.9000".into()
            ]]
        );
        // Two gpr configurations are two rows, not one mean.
        let mut two = rows.clone();
        two.push(row("mlp", "gpr(variant=paper)", "split_cp", "1", 0.3));
        let t2 = pivot(&preset("cp_vs_pcontrol").unwrap(), &two).unwrap();
        assert_eq!(t2.rows.len(), 2, "{:?}", t2.rows);
        assert_eq!(t2.rows[1][1], "gpr(variant=paper)");
        assert_eq!(t2.rows[1][2], "0.3000");
        assert!(t.latex().contains("\\toprule") && t.latex().contains("$\\pm$"));
        assert_eq!(t.csv().lines().count(), 2);
        // Table 4 needs a `direct` estimator: absent here, so nothing is produced.
        assert!(pivot(&preset("gpr_vs_direct").unwrap(), &rows).is_none());
    }

    fn uq_row(cell: &str, est: &str, cal: &str, seed: &str, is: f64) -> SummaryRow {
        SummaryRow {
            cell: cell.into(),
            axes: vec![
                ("model".into(), "mlp".into()),
                ("estimator".into(), est.into()),
                ("calibrator".into(), cal.into()),
                ("seed".into(), seed.into()),
            ],
            metrics: Metrics(vec![
                (
                    names::SIGMA_RANK_CORR.into(),
                    (est != "constant").then_some(0.25),
                ),
                (names::SSC_GAP_SPEED.into(), Some(0.05)),
                (names::INTERVAL_SCORE.into(), Some(is)),
            ]),
        }
    }

    #[test]
    fn uq_quality_preset_on_a_tiny_summary() {
        let rows = vec![
            uq_row("0", "constant", "none", "1", 10.0),
            uq_row("1", "constant", "p_control", "1", 20.0),
            uq_row("2", "gpr", "none", "1", 8.0),
            uq_row("3", "gpr", "p_control", "1", 19.0),
        ];
        let skill = |p: f64, lo: f64, hi: f64| {
            SkillEntry::Skill(Skill {
                point: Some(p),
                interval: Some((lo, hi)),
            })
        };
        let skills: Skills = [
            ("0".to_string(), SkillEntry::Reference),
            ("1".into(), SkillEntry::Reference),
            ("2".into(), skill(0.2, 0.1, 0.3)),
            ("3".into(), skill(0.05, -0.01, 0.1)),
        ]
        .into();
        let t = uq_quality(&rows, &skills).unwrap();
        // One value of model and of seed: the estimator alone keys the rows; metrics
        // absent from every cell (ssc_gap_sigma) are dropped.
        assert_eq!(
            t.header,
            [
                "estimator",
                "sigma_rank_corr [none]",
                "sigma_rank_corr [p_control]",
                "ssc_gap_speed [none]",
                "ssc_gap_speed [p_control]",
                "interval_score [none]",
                "interval_score [p_control]",
                "interval_score_skill [none]",
                "interval_score_skill [p_control]",
            ]
        );
        assert_eq!(
            t.rows[0],
            ["constant", "–", "–", "0.0500", "0.0500", "10.0000", "20.0000", "ref", "ref"]
        );
        assert_eq!(t.rows[1][7], "0.2000 [0.1000, 0.3000]");
        assert_eq!(
            t.rows[1][8], "~0.0500 [-0.0100, 0.1000]",
            "interval holds 0"
        );
        assert!(t.title.contains("moving-block bootstrap"));
        // A second seed becomes a row key: intervals of cells are never averaged.
        let mut more = rows.clone();
        more.push(uq_row("4", "gpr", "none", "2", 9.0));
        // An uncalibrated cell (estimator `none`: no interval score) is left out.
        more.push(SummaryRow {
            metrics: Metrics::default(),
            ..uq_row("5", "none", "none", "1", 0.0)
        });
        let t = uq_quality(&more, &skills).unwrap();
        assert_eq!(t.header[..2], ["estimator", "seed"]);
        assert_eq!(t.rows.len(), 3);
        assert_eq!(t.rows[2][1], "2");
        assert_eq!(t.rows[2][7], "–", "no skill for cell 4");
        // Without a `constant` reference there is no skill column.
        let t = uq_quality(&rows[2..], &Skills::new()).unwrap();
        assert!(!t
            .header
            .iter()
            .any(|h| h.starts_with("interval_score_skill")));
        assert!(preset("uq_quality").is_some() && PRESETS.contains(&"uq_quality"));
    }

    #[test]
    fn table_specs_parse_from_yaml() {
        let specs: Vec<TableSpec> =
            serde_yaml::from_str("[{preset: accuracy}, {rows: [calibrator], metrics: [cr]}]")
                .unwrap();
        assert_eq!(
            specs[0],
            TableSpec::Preset {
                preset: "accuracy".into()
            }
        );
        assert!(matches!(&specs[1], TableSpec::Pivot(p) if p.rows == ["calibrator"]));
    }
}
