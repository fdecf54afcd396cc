//! Tables from a run's summary (SPEC §8): the paper's five tables as presets, a
//! generic pivot (rows and columns from axes, chosen metrics, mean ± std over the
//! remaining axes such as seeds), and Markdown / CSV / LaTeX (booktabs) rendering.
//! Everything here works from [`SummaryRow`]s, so `cuqds tables RUN_DIR` re-renders
//! from `summary.parquet` without rerunning, and new plugins need no code here.
//!
//! Layer: above `config` (the table requests, [`crate::config::TableSpec`]) and
//! `pipeline` (results); below `output`, which reads the rows and writes the text this
//! module renders. [`cells`] renders the per-cell tables of a run.
use crate::config::{preset, Pivot};
use crate::metrics::uq::Skill;
use crate::metrics::{names, Metrics};
use std::collections::BTreeMap;

pub mod cells;
pub mod leaderboard;
pub mod stats;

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

pub use crate::config::plugin_name;

/// A rendered table: header and string cells.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    pub title: String,
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
    /// The CSV form, numbers at full precision (header, lines); `None`: the text cells.
    pub data: Option<(Vec<String>, Vec<Vec<String>>)>,
    /// The leading label columns (left-aligned in LaTeX).
    pub label_cols: usize,
}

/// A table of `tables.md`, `tables.tex` and `tables/*.csv`: a pivot or per-cell table,
/// or a leaderboard.
#[derive(Debug, Clone, PartialEq)]
pub enum Rendered {
    Table(Table),
    Leaderboard(leaderboard::Leaderboard),
}

impl Rendered {
    pub fn markdown(&self) -> String {
        match self {
            Rendered::Table(t) => t.markdown(),
            Rendered::Leaderboard(l) => l.markdown(),
        }
    }
    pub fn csv(&self) -> String {
        match self {
            Rendered::Table(t) => t.csv(),
            Rendered::Leaderboard(l) => l.csv(),
        }
    }
    pub fn latex(&self) -> String {
        match self {
            Rendered::Table(t) => t.latex(),
            Rendered::Leaderboard(l) => l.latex(),
        }
    }
}

/// Whether a row passes a `where` filter: each filtered axis it has holds one of the
/// listed values (a label, or its plugin name).
pub(crate) fn passes(filter: &BTreeMap<String, Vec<String>>, r: &SummaryRow) -> bool {
    filter.iter().all(|(axis, allowed)| match r.axis(axis) {
        None => true,
        Some(v) => allowed.iter().any(|a| a == v || a == plugin_name(v)),
    })
}

/// ` (where calibrator: p_control, split_cp; …)` for a title; empty without a filter.
pub(crate) fn where_text(filter: &BTreeMap<String, Vec<String>>) -> String {
    if filter.is_empty() {
        return String::new();
    }
    let parts: Vec<String> = filter
        .iter()
        .map(|(a, v)| format!("{a}: {}", v.join(", ")))
        .collect();
    format!(" (where {})", parts.join("; "))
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
    let kept: Vec<&SummaryRow> = rows.iter().filter(|r| passes(&p.filter, r)).collect();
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
    let cells_of = |rk: &Vec<String>, ck: &Vec<String>| -> Vec<&SummaryRow> {
        kept.iter()
            .copied()
            .filter(|r| key(r, &row_axes) == *rk && key(r, &col_axes) == *ck)
            .collect()
    };
    let mut out = Vec::new();
    for rk in &row_keys {
        let mut line = if rk.is_empty() {
            vec!["all".to_string()]
        } else {
            rk.clone()
        };
        for m in &metrics {
            for ck in &col_keys {
                let cells = cells_of(rk, ck);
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
    let axes: Vec<&String> = row_axes.iter().chain(&col_axes).copied().collect();
    let mut data = Vec::new();
    for (rk, ck) in row_keys
        .iter()
        .flat_map(|r| col_keys.iter().map(move |c| (r, c)))
    {
        let cells = cells_of(rk, ck);
        for m in &metrics {
            let vals: Vec<f64> = cells.iter().filter_map(|r| r.metrics.get(m)).collect();
            let ms = stats::mean_std(&vals);
            let mut line: Vec<String> = rk.iter().chain(ck).cloned().collect();
            line.extend([
                m.to_string(),
                vals.len().to_string(),
                csv_number(ms.map(|x| x.0)),
                csv_number(ms.and_then(|x| x.1)),
            ]);
            data.push(line);
        }
    }
    let mut data_header: Vec<String> = axes.iter().map(|a| a.to_string()).collect();
    data_header.extend(["metric", "n", "mean", "std"].map(String::from));
    Some(Table {
        title,
        header,
        rows: out,
        data: Some((data_header, data)),
        label_cols: row_axes.len().max(1),
    })
}

/// A CSV number at full precision (the shortest text that reads back exactly), `inf`
/// / `-inf`; empty for none.
pub fn csv_number(v: Option<f64>) -> String {
    match v {
        None => String::new(),
        Some(x) if x.is_infinite() => if x > 0.0 { "inf" } else { "-inf" }.into(),
        Some(x) => format!("{x}"),
    }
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

/// Format a metric for a table: 4 significant decimals, `inf`, or `–` when missing.
pub fn fmt_metric(v: Option<f64>) -> String {
    match v {
        None => "–".into(),
        Some(x) if x.is_infinite() => if x > 0.0 { "inf" } else { "-inf" }.into(),
        Some(x) if x.abs() >= 100.0 => format!("{x:.1}"),
        Some(x) => format!("{x:.4}"),
    }
}

/// The one Markdown table renderer of the harness (GitHub pipe tables, via `tabled`).
pub fn markdown_table(header: &[String], rows: &[Vec<String>]) -> String {
    let mut b = tabled::builder::Builder::default();
    b.push_record(header.to_vec());
    for r in rows {
        b.push_record(r.clone());
    }
    b.build()
        .with(tabled::settings::Style::markdown())
        .to_string()
}

impl Table {
    pub fn markdown(&self) -> String {
        format!(
            "## {}\n\n{}\n",
            self.title,
            markdown_table(&self.header, &self.rows)
        )
    }

    /// The numeric form where the table has one ([`Table::data`]), else the text cells.
    pub fn csv(&self) -> String {
        let (header, rows) = match &self.data {
            Some((h, r)) => (h, r),
            None => (&self.header, &self.rows),
        };
        std::iter::once(header)
            .chain(rows)
            .map(|r| csv_line(r))
            .collect()
    }

    /// A LaTeX `table` with `booktabs` rules, `\caption` (the title) and `\label`
    /// (`tab:` and the title's words).
    pub fn latex(&self) -> String {
        let header: Vec<String> = self.header.iter().map(|h| tex(h)).collect();
        let rows: Vec<Vec<String>> = self
            .rows
            .iter()
            .map(|r| r.iter().map(|c| tex(c)).collect())
            .collect();
        let left = self.label_cols;
        tex_table(
            &tex(&self.title),
            &label_of(&self.title),
            &header,
            &rows,
            left,
        )
    }
}

/// One CSV line (RFC 4180 quoting where needed), with its newline.
pub fn csv_line(fields: &[String]) -> String {
    let esc = |s: &str| {
        if s.contains([',', '"', '\n']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s.to_string()
        }
    };
    let mut out = fields.iter().map(|c| esc(c)).collect::<Vec<_>>().join(",");
    out.push('\n');
    out
}

/// Text for LaTeX: special characters escaped, the symbols of the tables as math.
pub fn tex(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '\\' => out.push_str("\\textbackslash{}"),
            '_' | '%' | '&' | '#' | '$' | '{' | '}' => {
                out.push('\\');
                out.push(c);
            }
            '~' => out.push_str("\\textasciitilde{}"),
            '^' => out.push_str("\\textasciicircum{}"),
            '±' => out.push_str("$\\pm$"),
            '–' => out.push_str("--"),
            '—' => out.push_str("---"),
            '−' => out.push_str("$-$"),
            '×' => out.push_str("$\\times$"),
            '·' => out.push_str("$\\cdot$"),
            'Δ' => out.push_str("$\\Delta$"),
            '≤' => out.push_str("$\\leq$"),
            '≥' => out.push_str("$\\geq$"),
            '²' => out.push_str("$^2$"),
            '∈' => out.push_str("$\\in$"),
            '⌈' => out.push_str("$\\lceil$"),
            '⌉' => out.push_str("$\\rceil$"),
            '✓' => out.push_str("$\\checkmark$"),
            c => out.push(c),
        }
    }
    out
}

/// `tab:` and the lower-case words of a title joined by `-` (at most 40 characters).
pub fn label_of(title: &str) -> String {
    let mut slug = String::new();
    for w in title
        .split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
    {
        if slug.len() + w.len() + 1 > 40 {
            break;
        }
        if !slug.is_empty() {
            slug.push('-');
        }
        slug.push_str(&w.to_ascii_lowercase());
    }
    format!("tab:{slug}")
}

/// A LaTeX `table` environment: `caption` and cells are LaTeX already; the first
/// `left` columns are left-aligned, the others right-aligned.
pub fn tex_table(
    caption: &str,
    label: &str,
    header: &[String],
    rows: &[Vec<String>],
    left: usize,
) -> String {
    let left = left.clamp(1, header.len().max(1));
    let mut out = format!(
        "\\begin{{table}}[t]\n\\centering\n\\caption{{{caption}}}\n\\label{{{label}}}\n\\begin{{tabular}}{{{}{}}}\n\\toprule\n",
        "l".repeat(left),
        "r".repeat(header.len().saturating_sub(left))
    );
    out.push_str(&header.join(" & "));
    out.push_str(" \\\\\n\\midrule\n");
    for r in rows {
        out.push_str(&r.join(" & "));
        out.push_str(" \\\\\n");
    }
    out.push_str("\\bottomrule\n\\end{tabular}\n\\end{table}\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{TableSpec, PRESETS};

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
        // The CSV is long and numeric: one line per row × column key × metric.
        let csv = t.csv();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines[0], "model,estimator,calibrator,metric,n,mean,std");
        let f: Vec<&str> = lines[1].split(',').collect();
        assert_eq!(f[..5], ["mlp", "gpr", "split_cp", "cr", "2"]);
        assert_eq!(f[5].parse::<f64>().unwrap(), 0.7);
        assert!((f[6].parse::<f64>().unwrap() - 0.02f64.sqrt()).abs() < 1e-15);
        assert_eq!(lines[2], "mlp,gpr,p_control(beta=0.1),cr,2,0.9,0");
        assert!(
            t.latex().contains("\\caption{Table 5") && t.latex().contains("\\label{tab:table-5")
        );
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
        // Leaderboards: the preset, and the options over the defaults.
        let specs: Vec<TableSpec> = serde_yaml::from_str(
            "[{preset: leaderboard}, {leaderboard: {reference: {calibrator: split_cp}, digits: 2}}]",
        )
        .unwrap();
        assert!(matches!(&specs[0], TableSpec::Preset { preset } if preset == "leaderboard"));
        let TableSpec::Leaderboard { leaderboard: l } = &specs[1] else {
            panic!("{specs:?}")
        };
        assert_eq!((l.digits, l.over.as_str()), (2, "seed"));
        assert_eq!(
            l.reference.get("calibrator").map(String::as_str),
            Some("split_cp")
        );
        assert_eq!(l.metrics, crate::config::LeaderboardSpec::default().metrics);
        // An unknown key is named, not "did not match any variant".
        let e = serde_yaml::from_str::<Vec<TableSpec>>("[{preset: accuracy, title: x}]")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field `title`"), "{e}");
    }
}
