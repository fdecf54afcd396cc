//! Reading a run directory back (`cuqds tables`, `plot`, `merge`, `--resume`): the
//! manifest and the records of complete cells. A record that is missing where it must
//! exist, or that does not parse, is an error that names the file — never a default.
use super::records::{self, CellRecord, Manifest};
use crate::config::{Cell, Experiment};
use crate::error::{Error, Result};
use crate::pipeline::CellResult;
use std::path::Path;
use std::sync::Arc;

fn read(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::usage(format!("{}: {e}", path.display())))
}

/// The resolved cells of a run (`config.yaml`). Relative paths in the cells'
/// parameters resolve against the run directory.
pub fn read_manifest(dir: &Path) -> Result<Experiment> {
    let path = dir.join("config.yaml");
    let text = read(&path)?;
    let m: Manifest = serde_yaml::from_str(&text)
        .map_err(|e| Error::usage(format!("{}: not a run configuration: {e}", path.display())))?;
    let mut cells = Vec::with_capacity(m.cells.len());
    for (i, c) in m.cells.into_iter().enumerate() {
        let axes = m
            .axes
            .iter()
            .map(|a| match c.axes.get(a) {
                Some(v) => Ok((a.clone(), v.clone())),
                None => Err(Error::usage(format!(
                    "{}: cells[{i}].axes: no value for axis `{a}`",
                    path.display()
                ))),
            })
            .collect::<Result<_>>()?;
        cells.push(Cell {
            id: c.id,
            axes,
            config: c.config,
        });
    }
    Ok(Experiment {
        name: m.name,
        file: path,
        base_dir: dir.to_path_buf(),
        axes: m.axes,
        cells,
        source: text,
        tables: m.tables,
        // Nothing built: a run directory is read back to render, plot or merge.
        plugins: Default::default(),
        notices: Vec::new(),
    })
}

/// The stored result of `cell`: `None` when the cell has no `result.json` yet or its
/// record belongs to another configuration (then the cell is run again).
pub fn read_result(dir: &Path, cell: &Cell) -> Result<Option<CellResult>> {
    let path = dir.join("cells").join(&cell.id).join("result.json");
    if !path.exists() {
        return Ok(None);
    }
    let rec: CellRecord = serde_json::from_str(&read(&path)?)
        .map_err(|e| Error::usage(format!("{}: not a cell result: {e}", path.display())))?;
    // Compared as canonical JSON: the stored config went through JSON once.
    let same = records::canonical(&rec.config).ok() == records::canonical(&cell.config).ok();
    if rec.cell != cell.id || !same {
        return Ok(None);
    }
    Ok(Some(CellResult {
        cell: cell.clone(),
        metrics: records::metrics_of(&rec.metrics),
        ns_per_step: rec.ns_per_step.0,
        info: Arc::new(rec.info.into()),
        strata: rec.strata.map(Into::into),
        per_horizon: rec.per_horizon,
    }))
}

/// A run directory: its manifest and the results of every complete cell.
pub fn load_run(dir: &Path) -> Result<(Experiment, Vec<CellResult>)> {
    let exp = read_manifest(dir)?;
    let mut results = Vec::new();
    for c in &exp.cells {
        if let Some(r) = read_result(dir, c)? {
            results.push(r);
        }
    }
    Ok((exp, results))
}

/// How many differing key paths a `--resume` mismatch names (then "and N more").
const SHOWN_DIFFERENCES: usize = 5;

/// `--resume` into `dir`: its manifest must come from the same configuration as `exp`,
/// or the run would silently recompute (or mix) cells of another experiment. A
/// directory without a manifest has nothing to resume and passes. The error (exit 2)
/// names the first differing key paths, e.g. `cells[001].config.alpha: 0.1 → 0.2`.
pub fn check_resume(dir: &Path, exp: &Experiment) -> Result<()> {
    if !dir.join("config.yaml").exists() {
        return Ok(());
    }
    let old = read_manifest(dir)?;
    let diffs = manifest_differences(&old, exp);
    if diffs.is_empty() {
        return Ok(());
    }
    let mut list: Vec<String> = diffs.iter().take(SHOWN_DIFFERENCES).cloned().collect();
    if diffs.len() > SHOWN_DIFFERENCES {
        list.push(format!("and {} more", diffs.len() - SHOWN_DIFFERENCES));
    }
    Err(Error::usage(format!(
        "--resume: {} was written by a different configuration than {} (old → new):\n  \
         {}\nrun without --resume to overwrite it, or choose another --out",
        dir.join("config.yaml").display(),
        exp.file.display(),
        list.join("\n  ")
    )))
}

/// The differences between two manifests as `path: old → new`, cells matched by id.
pub fn manifest_differences(old: &Experiment, new: &Experiment) -> Vec<String> {
    let mut out = Vec::new();
    if old.name != new.name {
        out.push(format!("name: {:?} → {:?}", old.name, new.name));
    }
    for c in &old.cells {
        let path = format!("cells[{}]", c.id);
        match new.cells.iter().find(|n| n.id == c.id) {
            None => out.push(format!("{path}: only in the old configuration")),
            Some(n) => {
                let (a, b) = (
                    records::canonical(&c.config).unwrap_or_default(),
                    records::canonical(&n.config).unwrap_or_default(),
                );
                json_diff(&format!("{path}.config"), &a, &b, &mut out);
            }
        }
    }
    for n in new
        .cells
        .iter()
        .filter(|n| !old.cells.iter().any(|c| c.id == n.id))
    {
        out.push(format!("cells[{}]: only in the new configuration", n.id));
    }
    out
}

/// Key paths where `a` and `b` differ (objects by key, arrays by index).
fn json_diff(path: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            for k in keys {
                let (va, vb) = (
                    x.get(k).unwrap_or(&Value::Null),
                    y.get(k).unwrap_or(&Value::Null),
                );
                json_diff(&format!("{path}.{k}"), va, vb, out);
            }
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => {
            for (i, (va, vb)) in x.iter().zip(y).enumerate() {
                json_diff(&format!("{path}[{i}]"), va, vb, out);
            }
        }
        _ if a != b => out.push(format!("{path}: {} → {}", short(a), short(b))),
        _ => {}
    }
}

/// A value for a message: compact JSON, at most 40 characters.
fn short(v: &serde_json::Value) -> String {
    let s = v.to_string();
    match s.char_indices().nth(40) {
        Some((i, _)) => format!("{}…", &s[..i]),
        None => s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exp(yaml: &str) -> Experiment {
        crate::config::parse(yaml, "t", Path::new(".")).unwrap()
    }

    #[test]
    fn manifest_differences_name_the_key_paths() {
        let base = "model: {name: constant_velocity}\nmatrix:\n  calibrator: [none, split_cp]\n";
        let a = exp(base);
        assert!(manifest_differences(&a, &a).is_empty());
        let b = exp(&format!("alpha: 0.2\n{base}"));
        let d = manifest_differences(&a, &b);
        assert_eq!(
            d,
            vec![
                "cells[000].config.alpha: 0.1 → 0.2",
                "cells[001].config.alpha: 0.1 → 0.2"
            ],
            "{d:#?}"
        );
        let c = exp(&base.replace("none, split_cp", "none, split_cp, p_control"));
        let d = manifest_differences(&a, &c);
        assert_eq!(
            d,
            vec!["cells[002]: only in the new configuration"],
            "{d:#?}"
        );
    }
}
