//! `cuqds calibrate`: run calibrators on an external score stream, without any model.
//!
//! Input: a Parquet or CSV file (by extension) with one row per step, in stream order:
//! * `score` (required, numeric): the nonconformity score s_t; `inf` is allowed (always
//!   a miss for a finite threshold), NaN and missing values are not;
//! * `sigma` (optional, numeric, finite and > 0): the scale; half-widths are
//!   q·sigma, else q itself (score units);
//! * `split` (optional, `val` / `validation` or `test`): which stream a row belongs to;
//!   without it the first `--val N` rows (or the first ⌊F·n⌋ rows for
//!   `--val-fraction F`) are the validation stream and the rest the test stream;
//! * `group_<name>` (optional, any number, text or integer labels): a grouping (SPEC §6
//!   "Groups") — each distinct label is a group, in order of first appearance; the
//!   group-conditional calibrators (`mondrian`, `mvp`) read them, the others ignore
//!   them. Labels must come from a step's inputs, never its outcome.
//!
//! Each calibrator runs over the validation stream, then `start_test`, then the test
//! stream (reading q_{t-1} before observing s_t), exactly as in the pipeline.
//!
//! The output is a run directory like `cuqds run`'s, so that `cuqds plot`, `tables` and
//! `check` read it: `config.yaml` (one cell per calibrator, axis `calibrator`; each
//! cell's config records the invocation: input file, split, alpha, seed, calibrator),
//! `cells/<i>-<name>/steps.parquet` (step, score, sigma, q, covered, half_width) and
//! `result.json`, `summary.parquet` / `summary.json` (a `cell` column, the calibrator,
//! every coverage and width metric, the interval score — with sigma = 1 when the file
//! has no sigma, as for the half-widths, so it is then in score units — and
//! `interval_score_finite`, the interval score over the steps with a finite threshold,
//! beside an `interval_score` that one infinite q makes infinite), `timings.json`
//! (ns/step), `tables.md` / `tables.tex` / `tables/*.csv`.
//!
//! `--out` must be empty or hold the output of the same invocation (equal
//! `config.yaml`; then every file is rewritten and nothing stale remains). Any other
//! content is refused with exit code 2, naming what differs: calibrate never deletes.
use crate::config::{Cell, CellConfig, Experiment};
use crate::error::{Error, Result};
use crate::metrics::{self, names, Metrics};
use crate::output::tabular::Table;
use crate::output::{Column, RunWriter};
use crate::pipeline::calibrate::{calibrate_grouped, group_metrics, Groups};
use crate::pipeline::CellResult;
use cuqds_contract::{is_miss, BuildCtx, PluginError, PluginSpec, Problems};
use cuqds_plugins::CALIBRATORS;
use std::path::{Path, PathBuf};

/// Bad input data at row `i`, column `col` of a score file.
fn bad(t: &Table, i: usize, col: &str, reason: impl Into<String>) -> Error {
    let at = format!("{}, column `{col}`", t.at(i));
    PluginError::input(t.path().display(), Some(at), reason).into()
}

/// How the rows are split into validation and test streams when there is no `split`
/// column.
#[derive(Debug, Clone, Copy)]
pub enum ValSplit {
    Rows(usize),
    Fraction(f64),
}

pub struct Options {
    pub input: PathBuf,
    pub out: PathBuf,
    pub alpha: f64,
    /// Calibrator specifications: a registry name or a YAML `{name, params}` mapping;
    /// empty = every registered calibrator with its defaults.
    pub calibrators: Vec<String>,
    pub val: Option<ValSplit>,
    /// Known change points, as test-step indices (for recovery times).
    pub change_points: Vec<usize>,
    pub seed: u64,
}

/// The parsed input: one entry per row.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct ScoreTable {
    pub score: Vec<f64>,
    pub sigma: Option<Vec<f64>>,
    /// true = validation row.
    pub is_val: Option<Vec<bool>>,
    /// `group_<name>` columns: (name, the group id of each row).
    pub groups: Vec<(String, Vec<u32>)>,
}

/// The two streams.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Streams {
    pub val: Vec<f64>,
    pub test: Vec<f64>,
    pub test_sigma: Option<Vec<f64>>,
    /// The memberships of the `group_<name>` columns (none: `per_step` 0).
    pub groups: Groups,
}

/// What one calibrator produced on the test stream.
pub struct CalibratorResult {
    pub label: String,
    pub dir_name: String,
    pub thresholds: Vec<f64>,
    pub metrics: Metrics,
    pub ns_per_step: f64,
}

/// Read a Parquet or CSV score file (chosen by extension).
pub fn read_scores(path: &Path) -> Result<ScoreTable> {
    scores_of(&Table::read(path)?)
}

/// Parse CSV text as a score file (`path` names it in errors).
pub fn parse_csv(path: &Path, text: &str) -> Result<ScoreTable> {
    scores_of(&Table::parse_csv(path, text)?)
}

/// The `score` column and the optional `sigma` and `split` columns of a table.
fn scores_of(t: &Table) -> Result<ScoreTable> {
    t.require(&["score"])?;
    let score = t.required_f64s("score")?;
    if let Some(i) = score.iter().position(|v| v.is_nan()) {
        return Err(bad(t, i, "score", "NaN is not a score"));
    }
    let sigma = match t.has("sigma") {
        false => None,
        true => {
            let sigma = t.required_f64s("sigma")?;
            if let Some(i) = sigma.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
                let found = format!("expected a finite number > 0, found {}", sigma[i]);
                return Err(bad(t, i, "sigma", found));
            }
            Some(sigma)
        }
    };
    let is_val = match t.has("split") {
        false => None,
        true => Some(
            t.required_texts("split")?
                .iter()
                .enumerate()
                .map(|(i, v)| match v.to_ascii_lowercase().as_str() {
                    "val" | "validation" => Ok(true),
                    "test" => Ok(false),
                    other => Err(bad(
                        t,
                        i,
                        "split",
                        format!("expected `val` or `test`, found `{other}`"),
                    )),
                })
                .collect::<Result<Vec<bool>>>()?,
        ),
    };
    Ok(ScoreTable {
        score,
        sigma,
        is_val,
        groups: group_columns(t)?,
    })
}

/// The `group_<name>` columns: each distinct label a group id, by first appearance.
fn group_columns(t: &Table) -> Result<Vec<(String, Vec<u32>)>> {
    let cols = t
        .names()
        .iter()
        .filter_map(|c| c.strip_prefix("group_").map(|n| (c, n)));
    let mut out = Vec::new();
    for (col, name) in cols.filter(|(_, n)| !n.is_empty()) {
        let mut labels: Vec<String> = Vec::new();
        let mut ids = Vec::with_capacity(t.len());
        for (i, v) in t.required_texts(col)?.into_iter().enumerate() {
            if v.trim().is_empty() {
                return Err(bad(t, i, col, "a group label is missing"));
            }
            match labels.iter().position(|l| *l == v) {
                Some(k) => ids.push(k as u32),
                None => {
                    labels.push(v);
                    ids.push(labels.len() as u32 - 1);
                }
            }
        }
        out.push((name.to_string(), ids));
    }
    Ok(out)
}

/// Split rows into the validation and test streams.
pub fn split_streams(path: &Path, t: &ScoreTable, val: Option<ValSplit>) -> Result<Streams> {
    let n = t.score.len();
    let is_val: Vec<bool> = match (&t.is_val, val) {
        (Some(_), Some(_)) => {
            return Err(Error::usage(format!(
                "{}: the file has a `split` column; --val / --val-fraction would override it (drop one)",
                path.display()
            )))
        }
        (Some(v), None) => v.clone(),
        (None, Some(ValSplit::Rows(k))) => {
            if k > n {
                return Err(Error::usage(format!(
                    "--val {k}: the file has only {n} rows"
                )));
            }
            (0..n).map(|i| i < k).collect()
        }
        (None, Some(ValSplit::Fraction(f))) => {
            if !(0.0..1.0).contains(&f) {
                return Err(Error::usage(format!(
                    "--val-fraction {f}: expected a number in [0, 1)"
                )));
            }
            let k = (f * n as f64).floor() as usize;
            (0..n).map(|i| i < k).collect()
        }
        (None, None) => {
            return Err(Error::usage(format!(
                "{}: no `split` column; say which rows are validation with --val N or --val-fraction F",
                path.display()
            )))
        }
    };
    let mut s = Streams {
        test_sigma: t.sigma.as_ref().map(|_| Vec::new()),
        ..Streams::default()
    };
    s.groups = split_groups(t, &is_val);
    for i in 0..n {
        if is_val[i] {
            s.val.push(t.score[i]);
        } else {
            s.test.push(t.score[i]);
            if let (Some(out), Some(sig)) = (s.test_sigma.as_mut(), &t.sigma) {
                out.push(sig[i]);
            }
        }
    }
    if s.test.is_empty() {
        let e = PluginError::input(
            path.display(),
            None,
            "the test stream is empty (no `test` rows)",
        );
        return Err(e.into());
    }
    Ok(s)
}

/// The group columns as [`Groups`] of the two streams (ids global over the columns).
fn split_groups(t: &ScoreTable, is_val: &[bool]) -> Groups {
    let k = t.groups.len();
    let mut g = Groups {
        per_step: k,
        val: Vec::new(),
        test: Vec::new(),
        groupings: Vec::new(),
    };
    let mut first = 0u32;
    let mut offsets = Vec::with_capacity(k);
    for (name, ids) in &t.groups {
        let n = ids.iter().max().map_or(0, |m| m + 1);
        g.groupings.push((name.clone(), first, n));
        offsets.push(first);
        first += n;
    }
    for (i, &v) in is_val.iter().enumerate() {
        let row = t
            .groups
            .iter()
            .zip(&offsets)
            .map(|((_, ids), o)| o + ids[i]);
        if v {
            g.val.extend(row);
        } else {
            g.test.extend(row);
        }
    }
    g
}

/// Parse a calibrator specification: a bare registry name or a YAML mapping.
pub fn parse_spec(text: &str) -> Result<PluginSpec> {
    let trimmed = text.trim();
    if !trimmed.starts_with('{') {
        return Ok(PluginSpec::named(trimmed));
    }
    serde_yaml::from_str(trimmed).map_err(|e| {
        Error::usage(format!(
            "--calibrator `{text}`: expected a name or {{name: ..., params: {{...}}}}: {e}"
        ))
    })
}

/// Run every calibrator over the streams.
pub fn run_calibrators(
    specs: &[PluginSpec],
    s: &Streams,
    alpha: f64,
    seed: u64,
    change_points: &[usize],
) -> Result<Vec<CalibratorResult>> {
    let mut problems = Problems::default();
    let mut built = Vec::new();
    for (i, spec) in specs.iter().enumerate() {
        let ctx = BuildCtx {
            alpha,
            seed,
            ..BuildCtx::standalone(format!("calibrator[{i}]"))
        };
        match CALIBRATORS.build(spec, &ctx) {
            Ok(c) => built.push((spec, c)),
            Err(p) => problems.0.extend(p.0),
        }
    }
    if !problems.is_empty() {
        return Err(Error::Problems(problems));
    }
    let mut out = Vec::new();
    for (i, (spec, mut cal)) in built.into_iter().enumerate() {
        let c = calibrate_grouped(&spec.name, cal.as_mut(), &s.val, &s.test, Some(&s.groups))?;
        let q = c.thresholds;
        let mut m = metrics::coverage_metrics(alpha, &s.test, &q, change_points);
        let sigma = |t: usize| s.test_sigma.as_ref().map_or(1.0, |v| v[t]);
        m.extend(metrics::width_metrics(
            &q,
            (0..q.len()).map(|t| metrics::half_width(q[t], sigma(t))),
        ));
        m.push(
            names::INTERVAL_SCORE,
            metrics::uq::interval_score(alpha, &s.test, &q, sigma),
        );
        m.push(
            names::INTERVAL_SCORE_FINITE,
            finite_interval_score(alpha, &s.test, &q, sigma),
        );
        if s.groups.per_step > 0 {
            m.extend(group_metrics(&s.groups, alpha, &s.test, &q));
        }
        out.push(CalibratorResult {
            dir_name: format!("{:02}-{}", i, spec.name),
            label: spec_label(spec),
            thresholds: q,
            metrics: m,
            ns_per_step: c.ns_per_step,
        });
    }
    Ok(out)
}

/// The mean interval score over the steps whose threshold is finite (`None` when none
/// is): the companion of an `interval_score` that one infinite q makes infinite. A
/// finite q with an infinite score still gives an infinite step (a real miss).
fn finite_interval_score(
    alpha: f64,
    scores: &[f64],
    q: &[f64],
    sigma: impl Fn(usize) -> f64,
) -> Option<f64> {
    let steps: Vec<f64> = (0..scores.len())
        .filter(|&t| q[t].is_finite())
        .map(|t| metrics::uq::interval_score_step(alpha, q[t], sigma(t), scores[t]))
        .collect();
    (!steps.is_empty()).then(|| steps.iter().sum::<f64>() / steps.len() as f64)
}

fn spec_label(spec: &PluginSpec) -> String {
    if spec.params.is_null() {
        spec.name.clone()
    } else {
        let p = serde_json::to_string(&spec.params).unwrap_or_default();
        format!("{} {}", spec.name, p)
    }
}

/// The whole subcommand: read, split, run, write. Returns the league table (Markdown).
pub fn calibrate(o: &Options) -> Result<String> {
    if !(o.alpha > 0.0 && o.alpha < 1.0) {
        return Err(Error::usage(format!(
            "--alpha {}: expected a number in (0, 1)",
            o.alpha
        )));
    }
    let table = read_scores(&o.input)?;
    let streams = split_streams(&o.input, &table, o.val)?;
    if let Some(&cp) = o.change_points.iter().find(|&&c| c >= streams.test.len()) {
        return Err(Error::usage(format!(
            "--change-point {cp}: the test stream has {} steps",
            streams.test.len()
        )));
    }
    let specs: Vec<PluginSpec> = if o.calibrators.is_empty() {
        CALIBRATORS.names().map(PluginSpec::named).collect()
    } else {
        o.calibrators
            .iter()
            .map(|c| parse_spec(c))
            .collect::<Result<_, _>>()?
    };
    let results = run_calibrators(&specs, &streams, o.alpha, o.seed, &o.change_points)?;
    let exp = experiment(o, &streams, &specs, &results);
    // A run directory like `cuqds run`'s: one writer at a time.
    let _lock = crate::output::RunLock::acquire(&o.out)?;
    refuse_other_output(&o.out, &exp)?;
    write_outputs(o, &exp, &streams, &results)
}

/// The run directory's manifest: one cell per calibrator (axis `calibrator`), whose
/// config records the invocation — the input file, the split, alpha, the seed and the
/// calibrator — so that `plot`, `tables` and `check` read it as a run, and a rerun can
/// tell its own output from another's.
fn experiment(
    o: &Options,
    s: &Streams,
    specs: &[PluginSpec],
    r: &[CalibratorResult],
) -> Experiment {
    let split = match o.val {
        None => "the split column".to_string(),
        Some(ValSplit::Rows(n)) => format!("the first {n} rows"),
        Some(ValSplit::Fraction(f)) => format!("the first fraction {f} of the rows"),
    };
    let dataset = PluginSpec {
        name: "scores".into(),
        params: serde_yaml::to_value(serde_json::json!({
            "file": o.input.display().to_string(),
            "validation": split,
            "val_steps": s.val.len(),
            "test_steps": s.test.len(),
            "change_points": o.change_points,
            "sigma": s.test_sigma.is_some(),
            "groups": s.groups.groupings.iter().map(|g| g.0.clone()).collect::<Vec<_>>(),
        }))
        .unwrap_or_default(),
    };
    let cells = specs
        .iter()
        .zip(r)
        .map(|(spec, r)| Cell {
            id: r.dir_name.clone(),
            axes: vec![("calibrator".into(), r.label.clone())],
            config: CellConfig {
                seed: o.seed,
                alpha: o.alpha,
                dataset: dataset.clone(),
                model: PluginSpec::named("external"),
                estimator: PluginSpec::named(if s.test_sigma.is_some() {
                    "sigma_column"
                } else {
                    "none"
                }),
                region: PluginSpec::named("external"),
                calibrator: spec.clone(),
                // The groups come from the file's `group_<name>` columns (recorded in
                // the dataset's params), not from groupings computed by the harness.
                groups: Vec::new(),
                train: Default::default(),
                metrics: Default::default(),
                output: Default::default(),
            },
        })
        .collect();
    Experiment {
        name: "calibrate".into(),
        file: o.input.clone(),
        base_dir: o.out.clone(),
        axes: vec!["calibrator".into()],
        cells,
        source: String::new(),
        tables: Vec::new(),
        plugins: Default::default(),
        notices: Vec::new(),
    }
}

/// `--out` must be empty (but for the lock) or the output of this same invocation
/// (equal manifests: then every file is rewritten and no cell is left over). Anything
/// else is refused, naming what differs: calibrate never deletes files.
fn refuse_other_output(out: &Path, exp: &Experiment) -> Result<()> {
    let entries: Vec<String> = std::fs::read_dir(out)
        .map_err(|e| Error::usage(format!("{}: {e}", out.display())))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n != crate::output::lock::LOCK_FILE)
        .collect();
    if entries.is_empty() {
        return Ok(());
    }
    let why = match crate::output::reader::read_manifest(out) {
        Ok(old) => {
            let d = crate::output::reader::manifest_differences(&old, exp);
            if d.is_empty() {
                return Ok(());
            }
            let shown: Vec<&str> = d.iter().take(3).map(String::as_str).collect();
            format!(
                "it holds the output of another invocation ({})",
                shown.join("; ")
            )
        }
        Err(_) => format!(
            "it is not empty and holds no calibrate output ({})",
            entries.join(", ")
        ),
    };
    Err(Error::usage(format!(
        "--out {}: {why}; choose another --out, or remove the directory first (cuqds \
         calibrate never deletes files)",
        out.display()
    )))
}

/// Everything `cuqds run` writes for its cells: `config.yaml`, per cell
/// `steps.parquet` and `result.json`, then the summaries, timings and tables (the same
/// [`RunWriter::write_summary`], so that `cuqds tables` re-renders the same tables).
fn write_outputs(
    o: &Options,
    exp: &Experiment,
    s: &Streams,
    results: &[CalibratorResult],
) -> Result<String> {
    let w = RunWriter::at(o.out.clone());
    w.write_manifest(exp)?;
    let info = std::sync::Arc::new(cuqds_contract::DatasetInfo {
        protocol: format!(
            "external score stream {} (cuqds calibrate): {} validation and {} test steps, alpha = {}{}",
            o.input.display(),
            s.val.len(),
            s.test.len(),
            o.alpha,
            if s.test_sigma.is_some() { ", sigma from the file" } else { ", no sigma: half-widths and interval scores in score units" }
        ),
        change_points: o.change_points.clone(),
        skipped: Vec::new(),
    });
    let mut done = Vec::new();
    for (r, cell) in results.iter().zip(&exp.cells) {
        let meta = vec![
            ("cuqds.calibrator".to_string(), r.label.clone()),
            ("cuqds.input".to_string(), o.input.display().to_string()),
            ("cuqds.alpha".to_string(), o.alpha.to_string()),
            (
                "cuqds.version".to_string(),
                env!("CARGO_PKG_VERSION").to_string(),
            ),
        ];
        w.write_steps_table(&r.dir_name, steps_columns(s, r), meta)?;
        let result = CellResult {
            cell: cell.clone(),
            metrics: r.metrics.clone(),
            ns_per_step: Some(r.ns_per_step),
            info: info.clone(),
            strata: None,
            per_horizon: None,
        };
        w.write_result(&result)?;
        done.push(result);
    }
    Ok(w.write_summary(exp, &done)?)
}

/// Per-step columns of one calibrator: step, score, [sigma,] q, covered, half_width.
/// Without sigma there is no sigma column (rather than one of nulls), so that a steps
/// file can be read back as input.
fn steps_columns(s: &Streams, r: &CalibratorResult) -> Vec<(String, Column)> {
    let n = s.test.len();
    let q = &r.thresholds;
    let sigma = |i: usize| s.test_sigma.as_ref().map_or(1.0, |v| v[i]);
    let some = |v: &[f64]| Column::F64(v.iter().map(|&x| Some(x)).collect());
    let mut cols = vec![
        ("step".to_string(), Column::U64((0..n as u64).collect())),
        ("score".into(), some(&s.test)),
        ("q".into(), some(q)),
        (
            "covered".into(),
            Column::Bool((0..n).map(|i| Some(!is_miss(s.test[i], q[i]))).collect()),
        ),
        (
            "half_width".into(),
            Column::F64(
                (0..n)
                    .map(|i| Some(metrics::half_width(q[i], sigma(i))))
                    .collect(),
            ),
        ),
    ];
    if let Some(sg) = &s.test_sigma {
        cols.insert(2, ("sigma".into(), some(sg)));
    }
    cols
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("in.csv")
    }

    /// `group_<name>` columns become groupings: the marginal calibrators ignore them,
    /// `mondrian` calibrates each group, and the group metrics are reported.
    #[test]
    fn group_columns_reach_the_calibrators() {
        let mut csv = String::from("score,group_speed,split\n");
        for t in 0..6000 {
            let (g, scale) = if t % 2 == 0 {
                ("slow", 1.0)
            } else {
                ("fast", 5.0)
            };
            let u = ((t * 7919) % 1000) as f64 / 1000.0 + 0.0005;
            let split = if t < 2000 { "val" } else { "test" };
            csv += &format!("{},{g},{split}\n", -(1.0 - u).ln() * scale);
        }
        let t = parse_csv(p(), &csv).unwrap();
        assert_eq!(t.groups.len(), 1);
        assert_eq!(&t.groups[0].1[..4], &[0, 1, 0, 1]);
        let s = split_streams(p(), &t, None).unwrap();
        assert_eq!((s.groups.per_step, s.groups.test.len()), (1, 4000));
        let specs = [
            PluginSpec::named("quantile_tracker"),
            PluginSpec::named("mondrian"),
        ];
        let r = run_calibrators(&specs, &s, 0.1, 0, &[]).unwrap();
        let gap = |i: usize| r[i].metrics.get("group_gap_speed").unwrap();
        assert!(gap(0) > 0.05 && gap(1) < 0.02, "{} {}", gap(0), gap(1));
        let mut plain = s.clone();
        plain.groups = Groups::default();
        let r0 = run_calibrators(&specs[..1], &plain, 0.1, 0, &[]).unwrap();
        assert_eq!(r0[0].thresholds, r[0].thresholds);
        let e = parse_csv(p(), "score,group_x\n1,a\n2,\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("column `group_x`") && e.contains("missing"),
            "{e}"
        );
    }

    #[test]
    fn csv_with_split_and_sigma() {
        let t = parse_csv(
            p(),
            "score,sigma,split\n1.5,2,val\n\"2\",1,test\ninf,0.5,test\n",
        )
        .unwrap();
        assert_eq!(t.score, vec![1.5, 2.0, f64::INFINITY]);
        assert_eq!(t.sigma, Some(vec![2.0, 1.0, 0.5]));
        let s = split_streams(p(), &t, None).unwrap();
        assert_eq!((s.val.len(), s.test.len()), (1, 2));
        assert_eq!(s.test_sigma, Some(vec![1.0, 0.5]));
    }

    #[test]
    fn bad_rows_name_line_column_and_reason() {
        let e = parse_csv(p(), "score\n1\nabc\n").unwrap_err().to_string();
        assert!(
            e.contains("in.csv")
                && e.contains("line 3")
                && e.contains("`score`")
                && e.contains("abc"),
            "{e}"
        );
        let e = parse_csv(p(), "x,y\n1,2\n").unwrap_err().to_string();
        assert!(e.contains("no `score` column"), "{e}");
        let e = parse_csv(p(), "score,sigma\n1,0\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("line 2, column `sigma`: expected a finite number > 0, found 0"),
            "{e}"
        );
        let e = parse_csv(p(), "score,split\n1,train\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("`split`") && e.contains("train"), "{e}");
        let e = parse_csv(p(), "score\nNaN\n").unwrap_err().to_string();
        assert!(e.contains("NaN"), "{e}");
        let e = parse_csv(p(), "score,sigma\n1\n").unwrap_err().to_string();
        assert!(e.contains("1 fields, the header has 2"), "{e}");
    }

    #[test]
    fn val_options() {
        let t = parse_csv(p(), "score\n1\n2\n3\n4\n").unwrap();
        let s = split_streams(p(), &t, Some(ValSplit::Fraction(0.5))).unwrap();
        assert_eq!((s.val, s.test), (vec![1.0, 2.0], vec![3.0, 4.0]));
        assert!(split_streams(p(), &t, None).is_err());
        assert!(
            split_streams(p(), &t, Some(ValSplit::Rows(4))).is_err(),
            "empty test"
        );
        assert!(split_streams(p(), &t, Some(ValSplit::Rows(9))).is_err());
        let ts = parse_csv(p(), "score,split\n1,val\n2,test\n").unwrap();
        assert!(split_streams(p(), &ts, Some(ValSplit::Rows(1))).is_err());
    }

    #[test]
    fn interval_score_uses_sigma_or_one() {
        // Calibrator `none`: q = 1. alpha = 0.5; scores 0.5 (covered), 3 (missed by 2).
        let mut s = Streams {
            val: vec![1.0],
            test: vec![0.5, 3.0],
            test_sigma: Some(vec![2.0, 1.0]),
            ..Streams::default()
        };
        let run = |s: &Streams| {
            let r = run_calibrators(&[PluginSpec::named("none")], s, 0.5, 0, &[]).unwrap();
            r[0].metrics.get(names::INTERVAL_SCORE).unwrap()
        };
        // sigma [2, 1]: (2·1·2 + (2·1·1 + (2/0.5)·1·2)) / 2 = (4 + 10) / 2.
        assert_eq!(run(&s), 7.0);
        // No sigma column: sigma = 1, (2 + 10) / 2.
        s.test_sigma = None;
        assert_eq!(run(&s), 6.0);
    }

    #[test]
    fn finite_interval_score_skips_infinite_thresholds() {
        // alpha 0.5, sigma 1: step 0 covered (2·1), step 1 infinite q, step 2 missed by
        // 2 (2·1 + (2/0.5)·2 = 10), step 3 finite q with an infinite score.
        let (s, q) = ([0.5, 0.5, 3.0], [1.0, f64::INFINITY, 1.0]);
        assert_eq!(finite_interval_score(0.5, &s, &q, |_| 1.0), Some(6.0));
        let all = metrics::uq::interval_score(0.5, &s, &q, |_| 1.0);
        assert_eq!(all, Some(f64::INFINITY));
        let e = finite_interval_score(0.5, &[f64::INFINITY], &[1.0], |_| 1.0);
        assert_eq!(e, Some(f64::INFINITY), "a real miss stays infinite");
        assert_eq!(
            finite_interval_score(0.5, &[1.0], &[f64::INFINITY], |_| 1.0),
            None
        );
    }

    #[test]
    fn end_to_end_on_csv_and_parquet() {
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("s.csv");
        let mut text = String::from("score,split\n");
        for i in 0..400 {
            let split = if i < 100 { "val" } else { "test" };
            text.push_str(&format!("{},{split}\n", (i * 37 % 101) as f64 / 10.0));
        }
        std::fs::write(&csv, text).unwrap();
        let o = Options {
            input: csv.clone(),
            out: dir.path().join("out"),
            alpha: 0.1,
            calibrators: vec![
                "split_cp".into(),
                "{name: aci, params: {clipped: true}}".into(),
            ],
            val: None,
            change_points: vec![100],
            seed: 0,
        };
        let md = calibrate(&o).unwrap();
        assert!(
            md.contains("split_cp") && md.contains("aci {\"clipped\":true}"),
            "{md}"
        );
        assert!(md.contains("interval_score"), "{md}");
        assert!(o.out.join("cells/01-aci/steps.parquet").exists());
        // The per-step file written for the CSV, read back as input, gives the same
        // results (score column, test rows only → --val 0).
        let o2 = Options {
            input: o.out.join("cells/00-split_cp/steps.parquet"),
            out: dir.path().join("out2"),
            val: Some(ValSplit::Rows(0)),
            calibrators: vec!["window_cp".into()],
            change_points: vec![],
            ..o
        };
        let t = read_scores(&o2.input).unwrap();
        assert_eq!(t.score.len(), 300);
        assert_eq!(t.sigma, None);
        let md2 = calibrate(&o2).unwrap();
        assert!(md2.contains("window_cp"), "{md2}");
        // A Parquet file with a null score names the row and column.
        let bad_pq = dir.path().join("bad.parquet");
        crate::output::write_parquet(
            &bad_pq,
            vec![("score".into(), Column::F64(vec![Some(1.0), None]))],
            vec![],
        )
        .unwrap();
        let e = read_scores(&bad_pq).unwrap_err();
        assert_eq!(e.exit_code(), 2);
        let e = e.to_string();
        assert!(
            e.contains("bad.parquet") && e.contains("row 2") && e.contains("`score`"),
            "{e}"
        );
        let e = read_scores(&dir.path().join("x.txt"))
            .unwrap_err()
            .to_string();
        assert!(e.contains(".csv or .parquet"), "{e}");
    }
}
