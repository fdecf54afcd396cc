//! `cuqds merge`: the run directories of the shards of one experiment (`cuqds run
//! --shard I/N`) combined into one run directory. Every shard's manifest must list the
//! same cells with the same configurations; each complete cell's files are copied, and
//! the summaries and tables are written as an unsharded run writes them (so the merged
//! `summary.json` is byte-identical to the unsharded one).
use crate::config::Experiment;
use crate::error::{Error, Result};
use crate::output::{load_run, RunLock, RunWriter};
use crate::pipeline::CellResult;
use std::path::{Path, PathBuf};

/// Merge `dirs` into `out`; returns the tables (Markdown).
pub fn merge(dirs: &[PathBuf], out: &Path) -> Result<String> {
    // `out` is a run directory like any other: one writer at a time.
    let _lock = RunLock::acquire(out)?;
    let mut exp: Option<Experiment> = None;
    let mut results = Vec::new();
    for d in dirs {
        let (e, r) = load_run(d)?;
        if let Some(first) = &exp {
            if !same_cells(first, &e) {
                return Err(Error::usage(format!(
                    "{}: not a shard of the same experiment as {}",
                    d.display(),
                    dirs[0].display()
                )));
            }
        }
        for res in r {
            copy_cell(d, out, &res)?;
            results.push(res);
        }
        exp.get_or_insert(e);
    }
    let exp = exp.ok_or_else(|| Error::usage("no run directories to merge"))?;
    results.sort_by(|a, b| a.cell.id.cmp(&b.cell.id));
    results.dedup_by(|a, b| a.cell.id == b.cell.id);
    let missing: Vec<&str> = exp
        .cells
        .iter()
        .filter(|c| !results.iter().any(|r| r.cell.id == c.id))
        .map(|c| c.id.as_str())
        .collect();
    if !missing.is_empty() {
        let list = missing.join(", ");
        return Err(Error::usage(format!(
            "cells missing from every shard: {list}"
        )));
    }
    let writer = RunWriter::new(out.to_path_buf(), &exp);
    writer.write_manifest(&exp)?;
    Ok(writer.write_summary(&exp, &results)?)
}

fn same_cells(a: &Experiment, b: &Experiment) -> bool {
    a.cells.len() == b.cells.len()
        && a.cells
            .iter()
            .zip(&b.cells)
            .all(|(x, y)| x.id == y.id && x.config == y.config)
}

/// Copy a complete cell's files from a shard (the result record last, as a run writes
/// it, so an interrupted merge never shows a cell as complete without its steps).
fn copy_cell(from_dir: &Path, out: &Path, r: &CellResult) -> Result<()> {
    let from = from_dir.join("cells").join(&r.cell.id);
    let to = out.join("cells").join(&r.cell.id);
    for f in ["steps.parquet", "result.json"] {
        if !from.join(f).exists() {
            continue;
        }
        let bytes = std::fs::read(from.join(f))
            .map_err(|e| Error::usage(format!("{}: {e}", from.join(f).display())))?;
        crate::output::write_atomic(&to.join(f), |file| {
            use std::io::Write;
            file.write_all(&bytes).map_err(|e| e.to_string())
        })?;
    }
    Ok(())
}
