//! `cuqds evaluate`: score external predictions with the Argoverse rules of SPEC §7.
//!
//! Predictions are a long table (CSV with a header, or Parquet), one row per
//! (sample, mode, future step): `sample_id, mode, step, x, y` and optionally
//! `probability` (the same value on every row of a mode). Ground truth is either a
//! second table `sample_id, step, x, y`, or a split of the dataset of an experiment
//! config (then in that dataset's `frame`). Every truth sample needs predictions and
//! every predicted sample needs a truth; steps must be 0..J-1, each once. The format
//! is documented in `docs/evaluate.md`.
//!
//! Without probabilities every mode counts as equally likely, so the first k modes
//! (in mode-index order) are the top k, and brier-minFDE is not reported (it would
//! only measure 1/k).
use crate::error::{Error, Result};
use crate::metrics::{self, Metrics, StepAccuracy};
use crate::output::tabular;
use cuqds_contract::{PluginError, Predictions};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

fn input(file: &Path, location: Option<String>, reason: impl Into<String>) -> Error {
    PluginError::input(file.display(), location, reason).into()
}

/// A table read through [`crate::output::tabular`]: `sample_id` as u64, every other
/// column as f64.
struct Table {
    file: tabular::Table,
    path: PathBuf,
    ids: Vec<u64>,
    columns: HashMap<String, Vec<f64>>,
}

impl Table {
    fn at(&self, i: usize) -> Option<String> {
        Some(self.file.at(i))
    }
    fn col(&self, name: &str) -> Result<&[f64]> {
        self.columns
            .get(name)
            .map(Vec::as_slice)
            .ok_or_else(|| input(&self.path, None, format!("missing column `{name}`")))
    }
    fn len(&self) -> usize {
        self.ids.len()
    }
}

/// Read the columns `wanted` (all required except those in `optional`).
fn read_table(path: &Path, wanted: &[&str], optional: &[&str]) -> Result<Table> {
    let file = tabular::Table::read(path)?;
    let required: Vec<&str> = wanted
        .iter()
        .copied()
        .filter(|n| !optional.contains(n))
        .collect();
    file.require(&required)?;
    if file.is_empty() {
        return Err(input(path, None, "the table has no rows"));
    }
    let mut t = Table {
        path: path.to_path_buf(),
        ids: Vec::new(),
        columns: HashMap::new(),
        file,
    };
    for name in wanted.iter().filter(|n| t.file.has(n)) {
        if *name == "sample_id" {
            t.ids = t.file.required_u64s(name)?;
        } else {
            let v = t.file.required_f64s(name)?;
            t.columns.insert(name.to_string(), v);
        }
    }
    Ok(t)
}

fn index(t: &Table, i: usize, name: &str, v: f64) -> Result<usize> {
    if v.is_finite() && v >= 0.0 && v.fract() == 0.0 && v < 1e9 {
        Ok(v as usize)
    } else {
        Err(input(
            &t.path,
            t.at(i),
            format!("{name} must be a non-negative integer, got {v}"),
        ))
    }
}

fn finite(t: &Table, i: usize, name: &str, v: f64) -> Result<f64> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(input(
            &t.path,
            t.at(i),
            format!("{name} is NaN or infinite"),
        ))
    }
}

/// Ground truth: per sample id, the `J × 2` future.
#[derive(Debug)]
pub struct Truth {
    pub description: String,
    pub pred_len: usize,
    pub futures: BTreeMap<u64, Vec<f64>>,
}

/// Read a truth table `sample_id, step, x, y`.
pub fn truth_from_file(path: &Path) -> Result<Truth> {
    let t = read_table(path, &["sample_id", "step", "x", "y"], &[])?;
    let (step, x, y) = (t.col("step")?, t.col("x")?, t.col("y")?);
    let mut per: BTreeMap<u64, BTreeMap<usize, (f64, f64, usize)>> = BTreeMap::new();
    for i in 0..t.len() {
        let s = index(&t, i, "step", step[i])?;
        let p = (finite(&t, i, "x", x[i])?, finite(&t, i, "y", y[i])?, i);
        if let Some(prev) = per.entry(t.ids[i]).or_default().insert(s, p) {
            return Err(input(
                path,
                t.at(i),
                format!(
                    "sample {} has step {s} twice (also {})",
                    t.ids[i],
                    t.at(prev.2).unwrap_or_default()
                ),
            ));
        }
    }
    let j = per.values().next().map(BTreeMap::len).unwrap_or(0);
    let mut futures = BTreeMap::new();
    for (id, steps) in per {
        if steps.len() != j || steps.keys().next_back() != Some(&(j - 1)) {
            return Err(input(
                path,
                None,
                format!(
                    "sample {id} has steps {:?}; every sample needs steps 0..{}",
                    steps.keys().collect::<Vec<_>>(),
                    j - 1
                ),
            ));
        }
        futures.insert(id, steps.values().flat_map(|p| [p.0, p.1]).collect());
    }
    Ok(Truth {
        description: path.display().to_string(),
        pred_len: j,
        futures,
    })
}

/// Ground truth from the dataset of an experiment config (its first cell), split
/// `train`, `val` or `test`.
pub fn truth_from_config(path: &Path, split: &str) -> Result<Truth> {
    let exp = crate::config::load(path)?;
    let cell = &exp.cells[0].config;
    let ds = cuqds_plugins::DATASETS
        .build(&cell.dataset, &cell.build_ctx("dataset", &exp.base_dir))
        .map_err(|p| crate::config::ConfigError {
            file: path.to_path_buf(),
            problems: p,
        })?;
    let s = ds.load()?;
    let t = match split {
        "train" => &s.train,
        "val" | "validation" => &s.val,
        "test" => &s.test,
        other => {
            return Err(input(
                path,
                None,
                format!("unknown split `{other}`; known: train, val, test"),
            ))
        }
    };
    let mut futures = BTreeMap::new();
    for i in 0..t.len() {
        if futures.insert(t.ids[i], t.future_of(i).to_vec()).is_some() {
            return Err(input(
                path,
                None,
                format!("the dataset has sample id {} twice", t.ids[i]),
            ));
        }
    }
    Ok(Truth {
        description: format!(
            "{} ({split} split of dataset {}, frame as configured)",
            path.display(),
            cell.dataset.name
        ),
        pred_len: t.pred_len,
        futures,
    })
}

/// Per sample: modes in mode-index order, each `J × 2`, and probabilities.
struct SamplePreds {
    modes: Vec<Vec<f64>>,
    probs: Vec<f64>,
}

/// Read a prediction table and check it against the truth's J.
fn read_predictions(path: &Path, j: usize) -> Result<(BTreeMap<u64, SamplePreds>, bool)> {
    let t = read_table(
        path,
        &["sample_id", "mode", "step", "x", "y", "probability"],
        &["probability"],
    )?;
    let (mode, step, x, y) = (t.col("mode")?, t.col("step")?, t.col("x")?, t.col("y")?);
    let prob = t.columns.get("probability");
    let mut per: BTreeMap<u64, BTreeMap<usize, ModeRows>> = BTreeMap::new();
    for i in 0..t.len() {
        let m = index(&t, i, "mode", mode[i])?;
        let s = index(&t, i, "step", step[i])?;
        if s >= j {
            let why = format!("step {s} is beyond the truth's {j} future steps");
            return Err(input(path, t.at(i), why));
        }
        let p = match prob {
            Some(p) if !(p[i].is_finite() && p[i] >= 0.0) => {
                let why = format!("probability must be finite and >= 0, got {}", p[i]);
                return Err(input(path, t.at(i), why));
            }
            Some(p) => p[i],
            None => 1.0,
        };
        let pt = [finite(&t, i, "x", x[i])?, finite(&t, i, "y", y[i])?];
        let e = per
            .entry(t.ids[i])
            .or_default()
            .entry(m)
            .or_insert((p, i, BTreeMap::new()));
        if e.0 != p {
            let first = t.at(e.1).unwrap_or_default();
            let why = format!(
                "sample {} mode {m}: probability {p} differs from {} on {first}",
                t.ids[i], e.0
            );
            return Err(input(path, t.at(i), why));
        }
        if e.2.insert(s, pt).is_some() {
            let why = format!("sample {} mode {m} has step {s} twice", t.ids[i]);
            return Err(input(path, t.at(i), why));
        }
    }
    Ok((complete_samples(path, j, per)?, prob.is_some()))
}

/// Per (sample, mode): the probability, the first row, step → point.
type ModeRows = (f64, usize, BTreeMap<usize, [f64; 2]>);

/// Every mode of every sample with all of its `j` steps, in mode-index order.
fn complete_samples(
    path: &Path,
    j: usize,
    per: BTreeMap<u64, BTreeMap<usize, ModeRows>>,
) -> Result<BTreeMap<u64, SamplePreds>> {
    let mut out = BTreeMap::new();
    for (id, modes) in per {
        let mut sp = SamplePreds {
            modes: Vec::new(),
            probs: Vec::new(),
        };
        for (m, (p, _, steps)) in modes {
            if steps.len() != j {
                let n = steps.len();
                let why = format!("sample {id} mode {m} has {n} of the {j} future steps");
                return Err(input(path, None, why));
            }
            sp.modes.push(steps.values().flatten().copied().collect());
            sp.probs.push(p);
        }
        out.insert(id, sp);
    }
    Ok(out)
}

/// The scores of one prediction file.
#[derive(Debug)]
pub struct Report {
    pub predictions: String,
    pub truth: String,
    pub samples: usize,
    pub max_modes: usize,
    pub probabilities: bool,
    pub ks: Vec<usize>,
    pub miss_threshold: f64,
    pub metrics: Metrics,
}

/// Score `predictions` against `truth` at every k (SPEC §7).
pub fn evaluate(
    predictions: &Path,
    truth: &Truth,
    ks: &[usize],
    miss_threshold: f64,
) -> Result<Report> {
    let j = truth.pred_len;
    let (preds, has_prob) = read_predictions(predictions, j)?;
    if let Some(id) = preds.keys().find(|id| !truth.futures.contains_key(id)) {
        return Err(input(
            predictions,
            None,
            format!(
                "sample {id} is not in the ground truth ({})",
                truth.description
            ),
        ));
    }
    let missing: Vec<&u64> = truth
        .futures
        .keys()
        .filter(|id| !preds.contains_key(id))
        .collect();
    if let Some(first) = missing.first() {
        return Err(input(
            predictions,
            None,
            format!(
                "{} ground-truth sample(s) have no predictions (first: {first})",
                missing.len()
            ),
        ));
    }
    let mut acc = StepAccuracy {
        ks: ks.to_vec(),
        ade: vec![Vec::new(); ks.len()],
        fde: vec![Vec::new(); ks.len()],
        prob: vec![Vec::new(); ks.len()],
    };
    let mut max_modes = 0;
    for (id, sp) in &preds {
        // One sample at a time: samples may have different numbers of modes.
        let p = Predictions {
            modes_per_sample: sp.modes.len(),
            pred_len: j,
            modes: sp.modes.concat(),
            probs: sp.probs.clone(),
        };
        max_modes = max_modes.max(sp.modes.len());
        for (kk, &k) in ks.iter().enumerate() {
            let (ade, fde, pr) = metrics::step_accuracy(&p, 0, &truth.futures[id], k);
            acc.ade[kk].push(ade);
            acc.fde[kk].push(fde);
            acc.prob[kk].push(pr);
        }
    }
    let mut m = metrics::accuracy_metrics(&acc, miss_threshold);
    if !has_prob {
        for (name, v) in &mut m.0 {
            if name.starts_with("brier_") {
                *v = None;
            }
        }
    }
    Ok(Report {
        predictions: predictions.display().to_string(),
        truth: truth.description.clone(),
        samples: preds.len(),
        max_modes,
        probabilities: has_prob,
        ks: ks.to_vec(),
        miss_threshold,
        metrics: m,
    })
}

impl Report {
    /// One row per k: minADE, minFDE, MR, brier-minFDE.
    pub fn markdown(&self) -> String {
        use crate::report::{fmt_metric, markdown_table};
        let header = ["k", "minADE", "minFDE", "MR", "brier-minFDE"].map(String::from);
        let rows: Vec<Vec<String>> = self
            .ks
            .iter()
            .map(|k| {
                let g = |n: &str| fmt_metric(self.metrics.get(&format!("{n}_{k}")));
                vec![
                    k.to_string(),
                    g("min_ade"),
                    g("min_fde"),
                    g("mr"),
                    g("brier_min_fde"),
                ]
            })
            .collect();
        markdown_table(&header, &rows)
    }

    pub fn json(&self) -> serde_json::Value {
        let metrics: serde_json::Map<String, serde_json::Value> = self
            .metrics
            .0
            .iter()
            .map(|(n, v)| (n.clone(), crate::output::json_metric(*v)))
            .collect();
        serde_json::json!({
            "predictions": self.predictions,
            "truth": self.truth,
            "samples": self.samples,
            "max_modes": self.max_modes,
            "probabilities": self.probabilities,
            "ks": self.ks,
            "miss_threshold": self.miss_threshold,
            "metrics": metrics,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    /// Truth: sample 1 moves (0,1),(0,2); sample 2 stays at (5,5),(5,5).
    const TRUTH: &str = "sample_id,step,x,y\n1,0,0,1\n1,1,0,2\n2,0,5,5\n2,1,5,5\n";

    #[test]
    fn scores_with_and_without_probabilities() {
        let d = tempfile::tempdir().unwrap();
        let truth = truth_from_file(&write(d.path(), "t.csv", TRUTH)).unwrap();
        assert_eq!(truth.pred_len, 2);
        // Sample 1: mode 0 (p .3) is exact; mode 1 (p .7) ends 3 m off. Sample 2: one
        // mode, 1 m off at the end.
        let preds = "sample_id,mode,step,x,y,probability\n\
            1,0,0,0,1,0.3\n1,0,1,0,2,0.3\n1,1,0,0,1,0.7\n1,1,1,3,2,0.7\n\
            2,0,0,5,5,1\n2,0,1,6,5,1\n";
        let r = evaluate(&write(d.path(), "p.csv", preds), &truth, &[1, 6], 2.0).unwrap();
        // k = 1: sample 1 uses mode 1 (FDE 3, ADE 1.5), sample 2 FDE 1 (ADE 0.5).
        assert_eq!(r.metrics.get("min_fde_1"), Some(2.0));
        assert_eq!(r.metrics.get("min_ade_1"), Some(1.0));
        assert_eq!(r.metrics.get("mr_1"), Some(0.5));
        // k = 6: sample 1 uses mode 0 (FDE 0, renormalised p .3 → (1-.3)^2 = .49).
        assert_eq!(r.metrics.get("min_fde_6"), Some(0.5));
        let brier = r.metrics.get("brier_min_fde_6").unwrap();
        assert!(
            (brier - (0.5 + (0.49 + 0.0) / 2.0)).abs() < 1e-12,
            "{brier}"
        );
        assert!(r.markdown().contains("| 6 "));
        assert_eq!(r.json()["samples"], 2);
        // Without probabilities the first mode is the top one; no brier.
        let nop = "sample_id,mode,step,x,y\n1,0,0,0,1\n1,0,1,0,2\n1,1,0,0,1\n1,1,1,3,2\n2,0,0,5,5\n2,0,1,6,5\n";
        let r = evaluate(&write(d.path(), "q.csv", nop), &truth, &[1], 2.0).unwrap();
        assert_eq!(r.metrics.get("min_fde_1"), Some(0.5));
        assert_eq!(r.metrics.get("brier_min_fde_1"), None);
        assert!(r.markdown().contains("–"));
    }

    #[test]
    fn parquet_predictions_match_csv() {
        use crate::output::{write_parquet, Column};
        let d = tempfile::tempdir().unwrap();
        let truth = truth_from_file(&write(d.path(), "t.csv", TRUTH)).unwrap();
        let p = d.path().join("p.parquet");
        let f = |v: &[f64]| Column::F64(v.iter().map(|x| Some(*x)).collect());
        write_parquet(
            &p,
            vec![
                ("sample_id".into(), Column::U64(vec![1, 1, 2, 2])),
                ("mode".into(), f(&[0.0, 0.0, 0.0, 0.0])),
                ("step".into(), f(&[0.0, 1.0, 0.0, 1.0])),
                ("x".into(), f(&[0.0, 0.0, 5.0, 6.0])),
                ("y".into(), f(&[1.0, 2.0, 5.0, 5.0])),
            ],
            vec![],
        )
        .unwrap();
        let r = evaluate(&p, &truth, &[1], 2.0).unwrap();
        assert_eq!(r.metrics.get("min_fde_1"), Some(0.5));
        assert_eq!(r.metrics.get("min_ade_1"), Some(0.25));
    }

    fn bad(preds: &str) -> String {
        let d = tempfile::tempdir().unwrap();
        let truth = truth_from_file(&write(d.path(), "t.csv", TRUTH)).unwrap();
        let e = evaluate(&write(d.path(), "p.csv", preds), &truth, &[1], 2.0).unwrap_err();
        assert_eq!(e.exit_code(), 2);
        e.to_string()
    }

    #[test]
    fn bad_predictions_are_located() {
        let h = "sample_id,mode,step,x,y\n";
        let ok2 = "2,0,0,5,5\n2,0,1,6,5\n";
        assert!(bad("sample_id,mode,x,y\n1,0,0,1\n").contains("p.csv:line 1: no `step` column"));
        assert!(bad(&format!("{h}1,0,0,abc,1\n"))
            .contains("line 2, column `x`: expected a number, found `abc`"));
        assert!(bad(&format!("{h}1,0,0,NaN,1\n")).contains("line 2: x is NaN or infinite"));
        assert!(bad(&format!("{h}1,0,0,0,1\n1,0,0,0,1\n"))
            .contains("line 3: sample 1 mode 0 has step 0 twice"));
        assert!(bad(&format!("{h}1,0,5,0,1\n")).contains("step 5 is beyond"));
        assert!(bad(&format!("{h}1,0,0,0,1\n{ok2}"))
            .contains("sample 1 mode 0 has 1 of the 2 future steps"));
        assert!(bad(&format!("{h}1,0,0,0,1\n1,0,1,0,2\n"))
            .contains("1 ground-truth sample(s) have no predictions (first: 2)"));
        assert!(bad(&format!(
            "{h}1,0,0,0,1\n1,0,1,0,2\n{ok2}9,0,0,0,0\n9,0,1,0,0\n"
        ))
        .contains("sample 9 is not in the ground truth"));
        assert!(bad(&format!("{h}-1,0,0,0,1\n"))
            .contains("column `sample_id`: expected a non-negative integer"));
        assert!(
            bad("sample_id,mode,step,x,y,probability\n1,0,0,0,1,0.5\n1,0,1,0,2,0.6\n")
                .contains("line 3: sample 1 mode 0: probability 0.6 differs")
        );
        assert!(bad("sample_id,mode,step,x,y,probability\n1,0,0,0,1,-1\n")
            .contains("probability must be finite and >= 0"));
        assert!(bad(h).contains("no rows"));
        assert!(bad(&format!("{h}1,0.5,0,0,1\n")).contains("mode must be a non-negative integer"));
    }
}
