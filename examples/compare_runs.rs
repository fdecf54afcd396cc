//! Compare two run directories for the refactoring check of `scripts/same-results.sh`:
//! `summary.json` byte for byte, and every `cells/<id>/steps.parquet` row for row
//! (same schema, same values; NaN equals NaN). Exit 0 when everything matches, 1 with
//! a line per difference otherwise.
//!
//! `cargo run --release --example compare_runs -- BEFORE AFTER`
use arrow_array::RecordBatch;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

fn read_steps(path: &Path) -> Result<RecordBatch, String> {
    let file = std::fs::File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.with_batch_size(usize::MAX >> 8).build())
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let batches: Vec<RecordBatch> = reader
        .collect::<Result<_, _>>()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let schema = batches
        .first()
        .map(|b| b.schema())
        .ok_or_else(|| format!("{}: no rows", path.display()))?;
    arrow_select::concat::concat_batches(&schema, &batches).map_err(|e| e.to_string())
}

/// Files named `steps.parquet` below `dir/cells`, as paths relative to `dir`.
fn step_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(entries) = std::fs::read_dir(dir.join("cells")) {
        for e in entries.flatten() {
            let p = e.path().join("steps.parquet");
            if p.exists() {
                out.push(p.strip_prefix(dir).unwrap_or(&p).to_path_buf());
            }
        }
    }
    out.sort();
    out
}

fn compare(a: &Path, b: &Path) -> Vec<String> {
    let mut diffs = Vec::new();
    let (sa, sb) = (
        std::fs::read(a.join("summary.json")),
        std::fs::read(b.join("summary.json")),
    );
    match (sa, sb) {
        (Ok(x), Ok(y)) if x == y => {}
        (Ok(_), Ok(_)) => diffs.push("summary.json differs".to_string()),
        (x, y) => diffs.push(format!(
            "summary.json unreadable: {:?} / {:?}",
            x.err(),
            y.err()
        )),
    }
    let (fa, fb) = (step_files(a), step_files(b));
    if fa != fb {
        diffs.push(format!("different steps files: {fa:?} vs {fb:?}"));
    }
    for f in fa.iter().filter(|f| fb.contains(f)) {
        match (read_steps(&a.join(f)), read_steps(&b.join(f))) {
            (Ok(x), Ok(y)) if x.schema().fields() != y.schema().fields() => {
                diffs.push(format!("{}: schemas differ", f.display()))
            }
            (Ok(x), Ok(y)) if x.columns() != y.columns() => {
                diffs.push(format!("{}: values differ", f.display()))
            }
            (Ok(_), Ok(_)) => {}
            (x, y) => diffs.push(format!("{}: {:?} / {:?}", f.display(), x.err(), y.err())),
        }
    }
    if diffs.is_empty() {
        println!(
            "{} = {}: summary.json identical, {} steps file(s) equal row for row",
            a.display(),
            b.display(),
            fa.len()
        );
    }
    diffs
}

fn main() -> ExitCode {
    let args: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    let [a, b] = args.as_slice() else {
        eprintln!("usage: compare_runs BEFORE_DIR AFTER_DIR");
        return ExitCode::from(2);
    };
    let diffs = compare(a, b);
    for d in &diffs {
        println!("DIFF {}: {d}", b.display());
    }
    if diffs.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}
