//! Metric regression checks: `cuqds check RUN_DIR --baseline FILE [--update]`.
//!
//! A baseline is YAML: per-metric tolerances and the expected metrics of each cell,
//! cells matched by their axis values (not by id, so adding an axis value elsewhere in
//! the matrix does not shift them):
//!
//! ```yaml
//! tolerances:
//!   default: {abs: 1.0e-9, rel: 1.0e-9}
//!   cr: {abs: 0.005}
//! cells:
//!   - axes: {calibrator: p_control}
//!     metrics: {cr: 0.899, nll: 217.8}
//! ```
//!
//! The schema: `tolerances` maps `default` or a metric name to `{abs, rel}` (both
//! optional, default 1e-9); `cells` lists `{axes, metrics}`. A metric name that is
//! neither a metric of the harness ([`crate::metrics::direction`]) nor one of the
//! run's is an error (exit 2) naming the key, so a misspelt `crr:` cannot silently
//! check nothing; unknown keys anywhere else are errors too.
//!
//! A metric is within tolerance when |current − baseline| ≤ abs + rel·|baseline|
//! (infinities and "not applicable" must match exactly). Outside it, the metric's
//! direction says whether it got *worse* or *better*; a metric with a target instead of
//! a direction (`cr`) counts as worse. Cells are paired by equal axes; a baseline cell
//! left over is paired with the one left-over run cell that differs from it in the
//! fewest axes (a *renamed* cell, e.g. after changing a calibrator parameter), and
//! compared with it; cells only in the baseline are *missing*, cells only in the run
//! are *new*. `--fail-on worse` (default) fails on worse and missing; `--fail-on any`
//! on every finding. Metrics the baseline does not list are not checked.
use crate::report::SummaryRow;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Tolerance {
    pub abs: f64,
    pub rel: f64,
}

impl Default for Tolerance {
    fn default() -> Self {
        Self {
            abs: 1e-9,
            rel: 1e-9,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaselineCell {
    pub axes: BTreeMap<String, String>,
    /// Metric → value; `.inf` for infinity, `~` for not applicable.
    pub metrics: BTreeMap<String, Option<f64>>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Baseline {
    /// `default` applies to metrics without their own entry.
    pub tolerances: BTreeMap<String, Tolerance>,
    pub cells: Vec<BaselineCell>,
}

impl Baseline {
    pub fn tolerance(&self, metric: &str) -> Tolerance {
        self.tolerances
            .get(metric)
            .or_else(|| self.tolerances.get("default"))
            .copied()
            .unwrap_or_default()
    }

    /// A baseline of every metric of every row, keeping `tolerances`.
    pub fn from_rows(rows: &[SummaryRow], tolerances: BTreeMap<String, Tolerance>) -> Self {
        let cells = rows
            .iter()
            .map(|r| BaselineCell {
                axes: r.axes.iter().cloned().collect(),
                metrics: r.metrics.0.iter().cloned().collect(),
            })
            .collect();
        Self { tolerances, cells }
    }
}

/// What a comparison found about one cell or metric.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Kind {
    /// Outside tolerance in the metric's worse direction, or a metric with a target
    /// (no better direction) outside tolerance.
    Worse,
    /// Outside tolerance in the better direction.
    Better,
    /// A baseline cell or metric that the run lacks.
    Missing,
    /// A run cell that the baseline lacks.
    New,
    /// A baseline cell whose axes changed (paired with the run cell that differs from it
    /// in the fewest axes): its metrics are compared as the new cell's.
    Renamed,
}

/// When `check` fails.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum FailOn {
    /// Worse metrics and missing cells or metrics fail; improvements, renamed and new
    /// cells are reported.
    #[default]
    Worse,
    /// Every difference fails.
    Any,
}

impl FailOn {
    pub fn fails(self, k: Kind) -> bool {
        match self {
            FailOn::Any => true,
            FailOn::Worse => matches!(k, Kind::Worse | Kind::Missing),
        }
    }
}

/// One difference between the run and the baseline.
#[derive(Debug, Clone, PartialEq)]
pub struct Regression {
    pub cell: String,
    pub metric: String,
    pub baseline: Option<f64>,
    pub current: Option<f64>,
    pub reason: String,
    pub kind: Kind,
}

/// Everything a comparison found, and the per-metric counts.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Comparison {
    pub findings: Vec<Regression>,
    /// metric → (within tolerance, better, worse).
    pub per_metric: BTreeMap<String, (usize, usize, usize)>,
    pub cells: usize,
}

impl Comparison {
    pub fn failures(&self, policy: FailOn) -> usize {
        self.findings
            .iter()
            .filter(|f| policy.fails(f.kind))
            .count()
    }
}

fn label(axes: &BTreeMap<String, String>) -> String {
    if axes.is_empty() {
        return "(single cell)".into();
    }
    axes.iter()
        .map(|(k, v)| format!("{k}={v}"))
        .collect::<Vec<_>>()
        .join(" ")
}

fn within(current: Option<f64>, baseline: Option<f64>, tol: Tolerance) -> bool {
    match (current, baseline) {
        (None, None) => true,
        (Some(c), Some(b)) if c.is_infinite() || b.is_infinite() => c == b,
        (Some(c), Some(b)) => (c - b).abs() <= tol.abs + tol.rel * b.abs(),
        _ => false,
    }
}

/// Worse or better, for a difference outside tolerance.
fn judge(metric: &str, current: Option<f64>, baseline: Option<f64>) -> Kind {
    use crate::metrics::Direction;
    let (Some(c), Some(b)) = (current, baseline) else {
        return Kind::Worse;
    };
    match crate::metrics::direction(metric) {
        Some(Direction::Lower) if c < b => Kind::Better,
        Some(Direction::Higher) if c > b => Kind::Better,
        _ => Kind::Worse,
    }
}

fn axes_of(r: &SummaryRow) -> BTreeMap<String, String> {
    r.axes.iter().cloned().collect()
}

/// The axes on which two cells differ (`None` if they have other axis names).
fn differing(a: &BTreeMap<String, String>, b: &BTreeMap<String, String>) -> Option<Vec<String>> {
    if a.len() != b.len() || a.keys().any(|k| !b.contains_key(k)) {
        return None;
    }
    Some(a.keys().filter(|k| a[*k] != b[*k]).cloned().collect())
}

/// Pairs (baseline cell, run row): equal axes first; then each unpaired baseline cell
/// with the unpaired run row it differs from in the fewest axes, when that row is the
/// only one at that distance (a renamed cell: e.g. a calibrator parameter changed).
fn pair_cells(rows: &[SummaryRow], baseline: &Baseline) -> Vec<(usize, Option<usize>)> {
    let run_axes: Vec<_> = rows.iter().map(axes_of).collect();
    let mut taken = vec![false; rows.len()];
    let mut pairs: Vec<(usize, Option<usize>)> = Vec::new();
    for (i, cell) in baseline.cells.iter().enumerate() {
        let hit = (0..rows.len()).find(|&j| !taken[j] && run_axes[j] == cell.axes);
        if let Some(j) = hit {
            taken[j] = true;
        }
        pairs.push((i, hit));
    }
    for (i, hit) in pairs.iter_mut() {
        if hit.is_some() {
            continue;
        }
        let cell = &baseline.cells[*i].axes;
        let dist: Vec<(usize, usize)> = (0..rows.len())
            .filter(|&j| !taken[j])
            .filter_map(|j| differing(cell, &run_axes[j]).map(|d| (d.len(), j)))
            .collect();
        let Some(&(best, j)) = dist.iter().min() else {
            continue;
        };
        if best < cell.len() && dist.iter().filter(|(d, _)| *d == best).count() == 1 {
            taken[j] = true;
            *hit = Some(j);
        }
    }
    pairs
}

/// Compare a run with a baseline.
pub fn compare(rows: &[SummaryRow], baseline: &Baseline) -> Comparison {
    let mut c = Comparison {
        cells: baseline.cells.len(),
        ..Comparison::default()
    };
    let pairs = pair_cells(rows, baseline);
    for (i, hit) in &pairs {
        let cell = &baseline.cells[*i];
        let name = label(&cell.axes);
        let Some(j) = *hit else {
            c.findings.push(Regression {
                cell: name,
                metric: "*".into(),
                baseline: None,
                current: None,
                reason: "cell missing from the run".into(),
                kind: Kind::Missing,
            });
            continue;
        };
        let row = &rows[j];
        let now = axes_of(row);
        let name = if now != cell.axes {
            let changes: Vec<String> = differing(&cell.axes, &now)
                .unwrap_or_default()
                .iter()
                .map(|k| format!("{k}: {} → {}", cell.axes[k], now[k]))
                .collect();
            c.findings.push(Regression {
                cell: name,
                metric: "*".into(),
                baseline: None,
                current: None,
                reason: format!("renamed: {}", changes.join(", ")),
                kind: Kind::Renamed,
            });
            label(&now)
        } else {
            name
        };
        compare_metrics(&mut c, &name, cell, row, baseline);
    }
    let paired: Vec<usize> = pairs.iter().filter_map(|p| p.1).collect();
    for (_, row) in rows.iter().enumerate().filter(|(j, _)| !paired.contains(j)) {
        c.findings.push(Regression {
            cell: label(&axes_of(row)),
            metric: "*".into(),
            baseline: None,
            current: None,
            reason: "cell not in the baseline (`--update` adds it)".into(),
            kind: Kind::New,
        });
    }
    c
}

fn compare_metrics(
    c: &mut Comparison,
    name: &str,
    cell: &BaselineCell,
    row: &SummaryRow,
    baseline: &Baseline,
) {
    for (metric, &want) in &cell.metrics {
        let present = row.metrics.0.iter().any(|(n, _)| n == metric);
        let got = row.metrics.get(metric);
        let tol = baseline.tolerance(metric);
        let counts = c.per_metric.entry(metric.clone()).or_default();
        let (kind, reason) = if !present {
            (Kind::Missing, "metric missing from the run".to_string())
        } else if within(got, want, tol) {
            counts.0 += 1;
            continue;
        } else {
            let k = judge(metric, got, want);
            let why = match k {
                Kind::Better => "better",
                _ if crate::metrics::direction(metric)
                    == Some(crate::metrics::Direction::Target) =>
                {
                    "changed (a target metric)"
                }
                _ => "worse",
            };
            (
                k,
                format!("{why}: outside abs {} + rel {}", tol.abs, tol.rel),
            )
        };
        match kind {
            Kind::Better => counts.1 += 1,
            _ => counts.2 += 1,
        }
        c.findings.push(Regression {
            cell: name.to_string(),
            metric: metric.clone(),
            baseline: want,
            current: got,
            reason,
            kind,
        });
    }
}

/// Every metric name in the baseline (tolerance keys other than `default`, and cell
/// metrics) must be a metric of the harness or of the run: a misspelt key is an error.
pub fn check_names(path: &Path, rows: &[SummaryRow], baseline: &Baseline) -> crate::Result<()> {
    let mut known: Vec<String> = rows
        .iter()
        .flat_map(|r| r.metrics.0.iter().map(|(n, _)| n.clone()))
        .collect();
    known.sort();
    known.dedup();
    let is_known = |m: &str| crate::metrics::direction(m).is_some() || known.iter().any(|k| k == m);
    let mut problems = cuqds_contract::Problems::default();
    for key in baseline.tolerances.keys().filter(|k| *k != "default") {
        if !is_known(key) {
            problems.0.push(cuqds_contract::params::unknown_name(
                &format!("tolerances.{key}"),
                "metric",
                key,
                known.iter().map(String::as_str),
            ));
        }
    }
    for (i, cell) in baseline.cells.iter().enumerate() {
        for key in cell.metrics.keys().filter(|k| !is_known(k)) {
            problems.0.push(cuqds_contract::params::unknown_name(
                &format!("cells[{i}].metrics.{key}"),
                "metric",
                key,
                known.iter().map(String::as_str),
            ));
        }
    }
    if problems.is_empty() {
        return Ok(());
    }
    Err(crate::error::ConfigError {
        file: path.to_path_buf(),
        problems,
    }
    .into())
}

/// A readable diff (Markdown table) and one summary line per metric that differed.
pub fn render(c: &Comparison) -> String {
    use crate::report::{fmt_metric, markdown_table};
    let header = ["cell", "metric", "baseline", "current", "diff", "why"].map(String::from);
    let mut rows = Vec::new();
    let mut findings = c.findings.clone();
    findings.sort_by(|a, b| (a.kind, &a.cell, &a.metric).cmp(&(b.kind, &b.cell, &b.metric)));
    for r in &findings {
        let diff = match (r.current, r.baseline) {
            (Some(c), Some(b)) if c.is_finite() && b.is_finite() => format!("{:+.3e}", c - b),
            _ => "–".into(),
        };
        rows.push(vec![
            r.cell.clone(),
            r.metric.clone(),
            fmt_metric(r.baseline),
            fmt_metric(r.current),
            diff,
            r.reason.clone(),
        ]);
    }
    let mut out = if rows.is_empty() {
        String::new()
    } else {
        markdown_table(&header, &rows) + "\n"
    };
    for (m, (same, better, worse)) in &c.per_metric {
        if better + worse > 0 {
            out.push_str(&format!(
                "{m}: {worse} worse, {better} better, {same} within tolerance\n"
            ));
        }
    }
    out
}

fn read_baseline(path: &Path) -> crate::Result<Option<Baseline>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(crate::Error::usage(format!("{}: {e}", path.display()))),
    };
    serde_yaml::from_str(&text)
        .map(Some)
        .map_err(|e| crate::Error::usage(format!("{}: {e}", path.display())))
}

fn run_rows(run_dir: &Path) -> crate::Result<Vec<SummaryRow>> {
    Ok(crate::output::read_summary(
        &run_dir.join("summary.parquet"),
    )?)
}

/// Compare the run in `run_dir` with the baseline file.
pub fn check_run(run_dir: &Path, baseline: &Path) -> crate::Result<Comparison> {
    let rows = run_rows(run_dir)?;
    let b = read_baseline(baseline)?.ok_or_else(|| {
        crate::Error::usage(format!(
            "{}: no such baseline; write one from this run with `cuqds check {} --baseline {} --update`",
            baseline.display(),
            run_dir.display(),
            baseline.display()
        ))
    })?;
    check_names(baseline, &rows, &b)?;
    Ok(compare(&rows, &b))
}

/// Write the run's metrics as the baseline file (keeping its tolerances, if it exists);
/// returns the number of cells.
pub fn update_baseline(run_dir: &Path, baseline: &Path) -> crate::Result<usize> {
    let rows = run_rows(run_dir)?;
    let tol = read_baseline(baseline)?
        .map(|b| b.tolerances)
        .unwrap_or_else(|| {
            std::iter::once(("default".to_string(), Tolerance::default())).collect()
        });
    let text = serde_yaml::to_string(&Baseline::from_rows(&rows, tol))
        .map_err(|e| crate::Error::failed(e.to_string()))?;
    crate::output::write_text(baseline, &text)?;
    Ok(rows.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::Metrics;

    fn rows(cr: f64) -> Vec<SummaryRow> {
        vec![SummaryRow {
            cell: "000".into(),
            axes: vec![("calibrator".into(), "p_control".into())],
            metrics: Metrics(vec![
                ("cr".into(), Some(cr)),
                ("nll".into(), Some(f64::INFINITY)),
            ]),
        }]
    }

    fn tol(abs: f64) -> Tolerance {
        Tolerance { abs, rel: 0.0 }
    }

    #[test]
    fn tolerances_and_missing_cells() {
        let mut b = Baseline::from_rows(&rows(0.9), BTreeMap::new());
        b.tolerances.insert("cr".into(), tol(0.01));
        assert!(compare(&rows(0.905), &b).findings.is_empty());
        let r = compare(&rows(0.92), &b);
        assert_eq!(r.findings.len(), 1);
        assert_eq!(r.findings[0].metric, "cr");
        assert_eq!(r.failures(FailOn::Worse), 1, "a target metric that moved");
        assert!(render(&r).contains("+2.000e-2"), "{}", render(&r));
        assert!(render(&r).contains("cr: 1 worse, 0 better, 0 within tolerance"));
        // A cell with other axis names cannot be a renamed one: missing plus new.
        b.cells[0].axes.insert("score".into(), "box".into());
        let r = compare(&rows(0.9), &b);
        let kinds: Vec<Kind> = r.findings.iter().map(|f| f.kind).collect();
        assert_eq!(kinds, [Kind::Missing, Kind::New]);
        // YAML round trip keeps infinities.
        let b = Baseline::from_rows(&rows(0.9), BTreeMap::new());
        let back: Baseline = serde_yaml::from_str(&serde_yaml::to_string(&b).unwrap()).unwrap();
        assert_eq!(back, b);
    }

    fn cell(cal: &str, nll: f64) -> SummaryRow {
        SummaryRow {
            cell: String::new(),
            axes: vec![
                ("calibrator".into(), cal.into()),
                ("seed".into(), "1".into()),
            ],
            metrics: Metrics(vec![("nll".into(), Some(nll))]),
        }
    }

    #[test]
    fn a_renamed_cell_is_reported_as_changed_and_compared() {
        let old = vec![cell("none", 10.0), cell("p_control(beta=0.01)", 5.0)];
        let b = Baseline::from_rows(&old, BTreeMap::new());
        let new = vec![cell("none", 10.0), cell("p_control(beta=0.1)", 5.0)];
        let r = compare(&new, &b);
        assert_eq!(r.findings.len(), 1, "{:?}", r.findings);
        assert_eq!(r.findings[0].kind, Kind::Renamed);
        assert!(r.findings[0]
            .reason
            .contains("calibrator: p_control(beta=0.01) → p_control(beta=0.1)"));
        assert_eq!(r.failures(FailOn::Worse), 0);
        assert_eq!(r.failures(FailOn::Any), 1);
        // The renamed cell's metrics are still checked.
        let worse = vec![cell("none", 10.0), cell("p_control(beta=0.1)", 6.0)];
        assert_eq!(compare(&worse, &b).failures(FailOn::Worse), 1);
    }

    #[test]
    fn an_extra_run_cell_is_reported() {
        let b = Baseline::from_rows(&[cell("none", 10.0)], BTreeMap::new());
        let r = compare(&[cell("none", 10.0), cell("aci", 4.0)], &b);
        assert_eq!(r.findings.len(), 1);
        assert_eq!(r.findings[0].kind, Kind::New);
        assert!(render(&r).contains("calibrator=aci seed=1"));
        assert_eq!(r.failures(FailOn::Worse), 0);
        assert_eq!(r.failures(FailOn::Any), 1);
    }

    #[test]
    fn an_improvement_passes_under_worse_and_fails_under_any() {
        let b = Baseline::from_rows(&[cell("none", 10.0)], BTreeMap::new());
        let r = compare(&[cell("none", 9.0)], &b);
        assert_eq!(r.findings[0].kind, Kind::Better);
        assert_eq!(r.failures(FailOn::Worse), 0);
        assert_eq!(r.failures(FailOn::Any), 1);
        let r = compare(&[cell("none", 11.0)], &b);
        assert_eq!(r.findings[0].kind, Kind::Worse);
        assert!(render(&r).contains("nll: 1 worse, 0 better"));
    }

    #[test]
    fn an_unknown_metric_name_is_an_error() {
        let rows = [cell("none", 10.0)];
        let mut b = Baseline::from_rows(&rows, BTreeMap::new());
        b.tolerances.insert("crr".into(), tol(0.01));
        let e = check_names(Path::new("b.yaml"), &rows, &b).unwrap_err();
        assert_eq!(e.exit_code(), 2);
        let msg = e.to_string();
        assert!(
            msg.contains("tolerances.crr: unknown metric `crr`"),
            "{msg}"
        );
        b.tolerances.clear();
        b.cells[0].metrics.insert("nlll".into(), Some(1.0));
        let msg = check_names(Path::new("b.yaml"), &rows, &b)
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("cells[0].metrics.nlll") && msg.contains("did you mean `nll`"),
            "{msg}"
        );
        // Harness metrics are known even when this run lacks them.
        b.cells[0].metrics.clear();
        b.tolerances.insert("area_mean".into(), tol(1.0));
        assert!(check_names(Path::new("b.yaml"), &rows, &b).is_ok());
    }
}
