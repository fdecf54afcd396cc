//! The one reader of tabular input files: CSV with a header line, and Parquet, chosen
//! by the file's extension (`.csv`; `.parquet` or `.pq`). Every verb that reads a table
//! — `calibrate` (score streams), `evaluate` (predictions and truths), `tables` and
//! `check` (`summary.parquet`), `plot` and the skill bootstrap (`steps.parquet`) —
//! reads it here, so one file reads the same way everywhere.
//!
//! * CSV follows RFC 4180 quoting: a field may be enclosed in double quotes (then it
//!   may hold commas; `""` is a quote); fields are trimmed; blank lines are skipped; a
//!   UTF-8 byte-order mark before the header is ignored. Every data line must have as
//!   many fields as the header. An empty field is a missing value.
//! * Parquet is decoded with the file's own types, numeric columns cast to the type
//!   asked for. A panic inside the decoder (a malformed file) becomes an input error
//!   ([`cuqds_contract::catch_decoder_panic`]): this is the one place that guards it.
//!
//! Errors are [`PluginError::Input`] (exit code 2) and name the file, the place — `line
//! N` (CSV, counting every line of the file) or `row N` (Parquet, from 1), with the
//! column — and what was expected. Missing values come back as `None`; the `required_*`
//! accessors turn them into an error at their place.
use arrow_array::cast::AsArray;
use arrow_array::types::{Float64Type, UInt64Type};
use arrow_array::{Array, RecordBatch};
use arrow_schema::DataType;
use cuqds_contract::PluginError;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::path::{Path, PathBuf};

type Result<T> = std::result::Result<T, PluginError>;

/// A table read from a file: its column names and rows, typed on access.
#[derive(Debug)]
pub struct Table {
    path: PathBuf,
    names: Vec<String>,
    source: Source,
}

#[derive(Debug)]
enum Source {
    /// Fields per row, and the file's line number of each row.
    Csv {
        rows: Vec<Vec<String>>,
        lines: Vec<usize>,
        header_line: usize,
    },
    /// Every record batch of the file, concatenated.
    Parquet(RecordBatch),
}

/// Whether a path names a Parquet file (`.parquet` / `.pq`, any case).
pub fn is_parquet(path: &Path) -> bool {
    has_extension(path, &["parquet", "pq"])
}

fn has_extension(path: &Path, exts: &[&str]) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| exts.iter().any(|x| e.eq_ignore_ascii_case(x)))
}

fn bad(path: &Path, location: Option<String>, reason: impl Into<String>) -> PluginError {
    PluginError::input(path.display(), location, reason)
}

/// Split one CSV line into trimmed fields (RFC 4180 quoting within the line).
fn csv_fields(line: &str) -> std::result::Result<Vec<String>, String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut chars = line.chars().peekable();
    let mut quoted = false;
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                cur.push('"');
                chars.next();
            }
            ('"', true) => quoted = false,
            ('"', false) if cur.trim().is_empty() => {
                cur.clear();
                quoted = true;
            }
            (',', false) => out.push(std::mem::take(&mut cur)),
            (c, _) => cur.push(c),
        }
    }
    if quoted {
        return Err("unterminated quoted field".into());
    }
    out.push(cur);
    Ok(out.into_iter().map(|f| f.trim().to_string()).collect())
}

impl Table {
    /// Read `path` by its extension: `.csv`, or `.parquet` / `.pq`.
    pub fn read(path: &Path) -> Result<Table> {
        if is_parquet(path) {
            Self::read_parquet(path)
        } else if has_extension(path, &["csv"]) {
            let text = std::fs::read_to_string(path)
                .map_err(|e| bad(path, None, format!("cannot read: {e}")))?;
            Self::parse_csv(path, &text)
        } else {
            Err(bad(
                path,
                None,
                "unknown file type: expected a .csv or .parquet file",
            ))
        }
    }

    /// Parse CSV text; `path` names the file in errors.
    pub fn parse_csv(path: &Path, text: &str) -> Result<Table> {
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l))
            .filter(|(_, l)| !l.trim().is_empty());
        let Some((header_line, header)) = lines.next() else {
            return Err(bad(
                path,
                None,
                "the file is empty (expected a header line)",
            ));
        };
        let at = |n: usize| Some(format!("line {n}"));
        let names = csv_fields(header.trim_start_matches('\u{feff}'))
            .map_err(|e| bad(path, at(header_line), e))?;
        let (mut rows, mut line_nos) = (Vec::new(), Vec::new());
        for (n, line) in lines {
            let f = csv_fields(line).map_err(|e| bad(path, at(n), e))?;
            if f.len() != names.len() {
                return Err(bad(
                    path,
                    at(n),
                    format!("{} fields, the header has {}", f.len(), names.len()),
                ));
            }
            rows.push(f);
            line_nos.push(n);
        }
        Ok(Table {
            path: path.to_path_buf(),
            names,
            source: Source::Csv {
                rows,
                lines: line_nos,
                header_line,
            },
        })
    }

    fn read_parquet(path: &Path) -> Result<Table> {
        cuqds_contract::catch_decoder_panic(|| Self::read_parquet_unguarded(path)).unwrap_or_else(
            |msg| {
                Err(bad(
                    path,
                    None,
                    format!("not a readable Parquet file (the decoder failed: {msg})"),
                ))
            },
        )
    }

    fn read_parquet_unguarded(path: &Path) -> Result<Table> {
        let file =
            std::fs::File::open(path).map_err(|e| bad(path, None, format!("cannot open: {e}")))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| bad(path, None, format!("not a readable Parquet file: {e}")))?;
        let schema = builder.schema().clone();
        let reader = builder
            .build()
            .map_err(|e| bad(path, None, format!("cannot read: {e}")))?;
        let mut batches = Vec::new();
        let mut row0 = 0;
        for batch in reader {
            let batch = batch.map_err(|e| {
                bad(
                    path,
                    Some(format!("row {}", row0 + 1)),
                    format!("corrupt Parquet data: {e}"),
                )
            })?;
            row0 += batch.num_rows();
            batches.push(batch);
        }
        let batch = arrow_select::concat::concat_batches(&schema, &batches)
            .map_err(|e| bad(path, None, format!("cannot read: {e}")))?;
        Ok(Table {
            path: path.to_path_buf(),
            names: schema.fields().iter().map(|f| f.name().clone()).collect(),
            source: Source::Parquet(batch),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Column names in file order.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    pub fn has(&self, name: &str) -> bool {
        self.names.iter().any(|n| n == name)
    }

    pub fn len(&self) -> usize {
        match &self.source {
            Source::Csv { rows, .. } => rows.len(),
            Source::Parquet(b) => b.num_rows(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Where row `i` is: `line N` (CSV) or `row N` (Parquet).
    pub fn at(&self, i: usize) -> String {
        match &self.source {
            Source::Csv { lines, .. } => format!("line {}", lines[i]),
            Source::Parquet(_) => format!("row {}", i + 1),
        }
    }

    /// An input error of this file at row `i` (None: the whole file).
    pub fn error(&self, i: Option<usize>, reason: impl Into<String>) -> PluginError {
        bad(&self.path, i.map(|i| self.at(i)), reason)
    }

    fn error_in(&self, i: usize, col: &str, reason: impl Into<String>) -> PluginError {
        bad(
            &self.path,
            Some(format!("{}, column `{col}`", self.at(i))),
            reason,
        )
    }

    /// Every column of `names` exists, or an error listing the columns found.
    pub fn require(&self, names: &[&str]) -> Result<()> {
        let Some(missing) = names.iter().find(|n| !self.has(n)) else {
            return Ok(());
        };
        let location = match &self.source {
            Source::Csv { header_line, .. } => Some(format!("line {header_line}")),
            Source::Parquet(_) => None,
        };
        Err(bad(
            &self.path,
            location,
            format!("no `{missing}` column (found: {})", self.names.join(", ")),
        ))
    }

    /// Whether a column holds text (Parquet: a string type; CSV: always).
    pub fn is_text(&self, name: &str) -> bool {
        match &self.source {
            Source::Csv { .. } => self.has(name),
            Source::Parquet(b) => b
                .column_by_name(name)
                .is_some_and(|c| matches!(c.data_type(), DataType::Utf8 | DataType::LargeUtf8)),
        }
    }

    fn csv_column<T>(
        &self,
        name: &str,
        parse: impl Fn(&str) -> std::result::Result<T, String>,
    ) -> Result<Vec<Option<T>>> {
        let Source::Csv { rows, .. } = &self.source else {
            unreachable!("csv_column on a Parquet table")
        };
        self.require(&[name])?;
        let k = self.names.iter().position(|n| n == name).expect("required");
        rows.iter()
            .enumerate()
            .map(|(i, r)| match r[k].as_str() {
                "" => Ok(None),
                v => parse(v).map(Some).map_err(|e| self.error_in(i, name, e)),
            })
            .collect()
    }

    /// A Parquet column cast to `to` (an error naming the column's own type if it
    /// cannot be).
    fn parquet_column(&self, name: &str, to: &DataType) -> Result<arrow_array::ArrayRef> {
        let Source::Parquet(b) = &self.source else {
            unreachable!("parquet_column on a CSV table")
        };
        self.require(&[name])?;
        let col = b.column_by_name(name).expect("required");
        let numeric_ok = col.data_type().is_numeric() || col.data_type() == &DataType::Null;
        if (to.is_numeric() && !numeric_ok) || !arrow_cast::can_cast_types(col.data_type(), to) {
            return Err(self.error(
                None,
                format!(
                    "column `{name}`: expected a {} column, found {}",
                    if to.is_numeric() { "numeric" } else { "string" },
                    col.data_type()
                ),
            ));
        }
        arrow_cast::cast(col, to).map_err(|e| self.error(None, format!("column `{name}`: {e}")))
    }

    /// A column as numbers (missing values `None`).
    pub fn f64s(&self, name: &str) -> Result<Vec<Option<f64>>> {
        if let Source::Csv { .. } = self.source {
            return self.csv_column(name, |v| {
                v.parse::<f64>()
                    .map_err(|_| format!("expected a number, found `{v}`"))
            });
        }
        let a = self.parquet_column(name, &DataType::Float64)?;
        let a = a.as_primitive::<Float64Type>();
        Ok((0..a.len())
            .map(|i| a.is_valid(i).then(|| a.value(i)))
            .collect())
    }

    /// A column as non-negative integers (missing values `None`).
    pub fn u64s(&self, name: &str) -> Result<Vec<Option<u64>>> {
        if let Source::Csv { .. } = self.source {
            return self.csv_column(name, |v| {
                v.parse::<u64>()
                    .map_err(|_| format!("expected a non-negative integer, found `{v}`"))
            });
        }
        let b = match &self.source {
            Source::Parquet(b) => b,
            Source::Csv { .. } => unreachable!(),
        };
        self.require(&[name])?;
        let raw = b.column_by_name(name).expect("required");
        let a = self.parquet_column(name, &DataType::UInt64)?;
        let a = a.as_primitive::<UInt64Type>();
        (0..a.len())
            .map(|i| match (raw.is_valid(i), a.is_valid(i)) {
                (false, _) => Ok(None),
                (true, true) => Ok(Some(a.value(i))),
                // The cast gives null for a value that is not a u64 (e.g. negative).
                (true, false) => Err(self.error_in(i, name, "expected a non-negative integer")),
            })
            .collect()
    }

    /// A column as text (missing values `None`).
    pub fn texts(&self, name: &str) -> Result<Vec<Option<String>>> {
        if let Source::Csv { .. } = self.source {
            return self.csv_column(name, |v| Ok(v.to_string()));
        }
        let a = self.parquet_column(name, &DataType::Utf8)?;
        let a = a.as_string::<i32>();
        Ok((0..a.len())
            .map(|i| a.is_valid(i).then(|| a.value(i).to_string()))
            .collect())
    }

    /// A column of booleans (`true`/`false`; CSV also `1`/`0`; missing values `None`).
    pub fn bools(&self, name: &str) -> Result<Vec<Option<bool>>> {
        if let Source::Csv { .. } = self.source {
            return self.csv_column(name, |v| match v.to_ascii_lowercase().as_str() {
                "true" | "1" => Ok(true),
                "false" | "0" => Ok(false),
                _ => Err(format!("expected true or false, found `{v}`")),
            });
        }
        let a = self.parquet_column(name, &DataType::Boolean)?;
        let a = a.as_boolean();
        Ok((0..a.len())
            .map(|i| a.is_valid(i).then(|| a.value(i)))
            .collect())
    }

    /// A column of numbers with a value in every row.
    pub fn required_f64s(&self, name: &str) -> Result<Vec<f64>> {
        self.required(name, self.f64s(name)?)
    }

    /// A column of non-negative integers with a value in every row.
    pub fn required_u64s(&self, name: &str) -> Result<Vec<u64>> {
        self.required(name, self.u64s(name)?)
    }

    /// A column of text with a value in every row.
    pub fn required_texts(&self, name: &str) -> Result<Vec<String>> {
        self.required(name, self.texts(name)?)
    }

    fn required<T>(&self, name: &str, v: Vec<Option<T>>) -> Result<Vec<T>> {
        v.into_iter()
            .enumerate()
            .map(|(i, x)| x.ok_or_else(|| self.error_in(i, name, "missing value")))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::output::{write_parquet, Column};

    fn csv(text: &str) -> Result<Table> {
        Table::parse_csv(Path::new("t.csv"), text)
    }

    #[test]
    fn csv_quotes_blank_lines_bom_and_places() {
        let t = csv("\u{feff}a, \"b,c\"\n\n1, \"x \"\"y\"\"\"\n2,\n").unwrap();
        assert_eq!(t.names(), ["a", "b,c"]);
        assert_eq!(t.required_u64s("a").unwrap(), [1, 2]);
        assert_eq!(t.texts("b,c").unwrap(), [Some("x \"y\"".to_string()), None]);
        // Line numbers count every line of the file, blank ones too.
        assert_eq!(t.at(1), "line 4");
        let e = t.required_texts("b,c").unwrap_err().to_string();
        assert_eq!(e, "t.csv:line 4, column `b,c`: missing value");
    }

    #[test]
    fn csv_errors_name_the_line_and_column() {
        let e = csv("a,b\n1,2\n3\n").unwrap_err().to_string();
        assert_eq!(e, "t.csv:line 3: 1 fields, the header has 2");
        let t = csv("a,b\n1,x\n").unwrap();
        let e = t.f64s("b").unwrap_err().to_string();
        assert_eq!(e, "t.csv:line 2, column `b`: expected a number, found `x`");
        let e = t.require(&["a", "c"]).unwrap_err().to_string();
        assert_eq!(e, "t.csv:line 1: no `c` column (found: a, b)");
        assert!(csv("").unwrap_err().to_string().contains("empty"));
        assert!(csv("a\n\"x\n")
            .unwrap_err()
            .to_string()
            .contains("unterminated"));
    }

    #[test]
    fn parquet_columns_cast_with_places() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.parquet");
        let cols = vec![
            ("x".to_string(), Column::F64(vec![Some(1.5), None])),
            ("n".to_string(), Column::U64(vec![3, 4])),
            ("s".to_string(), Column::Str(vec!["a".into(), "b".into()])),
        ];
        write_parquet(&path, cols, vec![]).unwrap();
        let t = Table::read(&path).unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(t.f64s("x").unwrap(), [Some(1.5), None]);
        assert_eq!(t.f64s("n").unwrap(), [Some(3.0), Some(4.0)]);
        assert_eq!(t.required_u64s("n").unwrap(), [3, 4]);
        assert!(t.is_text("s") && !t.is_text("x"));
        let e = t.required_f64s("x").unwrap_err().to_string();
        assert!(
            e.ends_with("t.parquet:row 2, column `x`: missing value"),
            "{e}"
        );
        let e = t.f64s("s").unwrap_err().to_string();
        assert!(
            e.contains("column `s`: expected a numeric column, found Utf8"),
            "{e}"
        );
        let e = Table::read(&dir.path().join("t.txt"))
            .unwrap_err()
            .to_string();
        assert!(e.contains(".csv or .parquet"), "{e}");
    }
}
