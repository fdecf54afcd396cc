//! Run outputs (SPEC §8): Parquet and JSON files, each written under a temporary name
//! and renamed when complete, so an interrupted run never leaves a partial file that
//! looks complete.
//!
//! [`records`] holds the serde types of the run directory's files, [`writer`] the one
//! [`RunWriter`] that writes them, [`reader`] reads the records back, [`tabular`] is the
//! one reader of table files (CSV and Parquet), [`skill`] compares cells for the
//! `uq_quality` table, [`lock`] keeps one writer per run directory.
//!
//! Layer: above `report` (it writes the tables that `report` renders).
pub mod fault;
pub mod lock;
pub mod reader;
pub mod records;
pub mod skill;
pub mod tabular;
pub mod writer;

pub use crate::error::OutputError;
use crate::metrics::Metrics;
use crate::report::SummaryRow;
use arrow_array::{ArrayRef, BooleanArray, Float64Array, RecordBatch, StringArray, UInt64Array};
use arrow_schema::{DataType, Field, Schema};
use cuqds_contract::PluginError;
pub use lock::{EntryLock, RunLock};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
pub use reader::load_run;
use std::path::{Path, PathBuf};
use std::sync::Arc;
pub use writer::RunWriter;

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> OutputError + '_ {
    move |source| OutputError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".{}.tmp", std::process::id()));
    path.with_file_name(name)
}

/// Write `path` atomically: create the parent, write a temporary file, fsync, rename.
pub fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut std::fs::File) -> Result<(), String>,
) -> Result<(), OutputError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    }
    let tmp = tmp_path(path);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(io_err(&tmp))?;
        write(&mut f).map_err(|message| OutputError::Format {
            path: path.to_path_buf(),
            message,
        })?;
        f.sync_all().map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, path).map_err(io_err(path))?;
        fault::durable_write(path);
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

pub fn write_text(path: &Path, text: &str) -> Result<(), OutputError> {
    use std::io::Write;
    write_atomic(path, |f| {
        f.write_all(text.as_bytes()).map_err(|e| e.to_string())
    })
}

/// A column of a table to be written as Parquet.
pub enum Column {
    U64(Vec<u64>),
    F64(Vec<Option<f64>>),
    Bool(Vec<Option<bool>>),
    Str(Vec<String>),
}

impl Column {
    fn array(self) -> (DataType, ArrayRef) {
        match self {
            Column::U64(v) => (DataType::UInt64, Arc::new(UInt64Array::from(v))),
            Column::F64(v) => (DataType::Float64, Arc::new(Float64Array::from(v))),
            Column::Bool(v) => (DataType::Boolean, Arc::new(BooleanArray::from(v))),
            Column::Str(v) => (DataType::Utf8, Arc::new(StringArray::from(v))),
        }
    }
}

/// Write named columns as one zstd-compressed Parquet file with key-value metadata.
pub fn write_parquet(
    path: &Path,
    columns: Vec<(String, Column)>,
    metadata: Vec<(String, String)>,
) -> Result<(), OutputError> {
    let (fields, arrays): (Vec<Field>, Vec<ArrayRef>) = columns
        .into_iter()
        .map(|(name, col)| {
            let nullable = matches!(col, Column::F64(_) | Column::Bool(_));
            let (dt, arr) = col.array();
            (Field::new(name, dt, nullable), arr)
        })
        .unzip();
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema.clone(), arrays).map_err(|e| OutputError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::default()))
        .set_key_value_metadata(Some(
            metadata
                .into_iter()
                .map(|(k, v)| KeyValue::new(k, v))
                .collect(),
        ))
        .build();
    write_atomic(path, |f| {
        let mut w = ArrowWriter::try_new(f, schema, Some(props)).map_err(|e| e.to_string())?;
        w.write(&batch).map_err(|e| e.to_string())?;
        w.close().map(|_| ()).map_err(|e| e.to_string())
    })
}

/// The float columns `names` of a table file (null = `None`), in that order.
pub fn read_f64_columns(path: &Path, names: &[&str]) -> Result<Vec<Vec<Option<f64>>>, PluginError> {
    let t = tabular::Table::read(path)?;
    names.iter().map(|n| t.f64s(n)).collect()
}

/// Read `summary.parquet` back into rows: text columns other than `cell` are axes,
/// the other columns are metrics (null = not applicable).
pub fn read_summary(path: &Path) -> Result<Vec<SummaryRow>, PluginError> {
    let t = tabular::Table::read(path)?;
    if !t.is_text("cell") {
        return Err(t.error(
            None,
            "no text column `cell`: not a summary.parquet of cuqds",
        ));
    }
    let cells = t.required_texts("cell")?;
    let mut rows: Vec<SummaryRow> = cells
        .into_iter()
        .map(|cell| SummaryRow {
            cell,
            axes: Vec::new(),
            metrics: Metrics::default(),
        })
        .collect();
    for name in t.names().iter().filter(|n| *n != "cell") {
        if t.is_text(name) {
            for (r, v) in rows.iter_mut().zip(t.texts(name)?) {
                r.axes.push((name.clone(), v.unwrap_or_default()));
            }
        } else {
            for (r, v) in rows.iter_mut().zip(t.f64s(name)?) {
                r.metrics.push(name.clone(), v);
            }
        }
    }
    Ok(rows)
}

/// A metric value for JSON: finite numbers as numbers, ±inf as the strings "inf" /
/// "-inf" (JSON has no infinity), missing as null.
pub fn json_metric(v: Option<f64>) -> serde_json::Value {
    match v {
        None => serde_json::Value::Null,
        Some(x) if x.is_finite() => serde_json::json!(x),
        Some(x) if x > 0.0 => "inf".into(),
        Some(_) => "-inf".into(),
    }
}

/// Metric names in order of first appearance over all cells.
pub fn metric_names<'a>(all: impl Iterator<Item = &'a Metrics>) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    for m in all {
        for (n, _) in &m.0 {
            if !names.contains(n) {
                names.push(n.clone());
            }
        }
    }
    names
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A writer that fails part-way (a full disk, a dead device) leaves neither the
    /// final file nor its temporary, and the error names the final path.
    #[test]
    fn a_failed_write_leaves_nothing_under_any_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/summary.json");
        let e = write_atomic(&path, |f| {
            use std::io::Write;
            f.write_all(b"{\"half\":").map_err(|e| e.to_string())?;
            Err("No space left on device (simulated)".into())
        })
        .unwrap_err();
        assert!(
            e.to_string().contains("sub/summary.json") && e.to_string().contains("No space"),
            "{e}"
        );
        let left: Vec<_> = std::fs::read_dir(dir.path().join("sub")).unwrap().collect();
        assert!(left.is_empty(), "{left:?}");
        // An existing complete file is not touched by a failed rewrite.
        write_text(&path, "{}\n").unwrap();
        assert!(write_atomic(&path, |_| Err("boom".into())).is_err());
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "{}\n");
    }
}
