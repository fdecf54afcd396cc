//! [`RunWriter`]: every file of a run directory (SPEC §8), for `cuqds run`, `merge`,
//! `tables` and `cuqds calibrate` alike.
//!
//! ```text
//! <out>/config.yaml                 Manifest: resolved cells (id, axes, full config)
//! <out>/cells/<id>/steps.parquet    one row per test step, cell config in metadata
//! <out>/cells/<id>/result.json      CellRecord, written last: the cell is complete
//! <out>/summary.parquet             one row per cell: labels and every metric
//! <out>/summary.json                SummaryEntry per cell (byte-identical per config)
//! <out>/timings.json                Timings: calibrator ns/step per cell (varies)
//! <out>/tables.md                  the tables printed at the end
//! <out>/tables.tex, tables/*.csv    the per-cell tables (accuracy, calibration, uq,
//!                                   regions, league), the leaderboard, the config's
//!                                   tables (NN.csv): numbers at full precision
//! ```
//!
//! Every file goes through [`super::write_atomic`] (temporary name, fsync, rename).
use super::records::{self, CellRecord, Manifest, ManifestCell, SummaryEntry, Timings};
use super::{write_parquet, write_text, Column, OutputError};
use crate::config::{Cell, Experiment};
use crate::metrics::Metrics;
use crate::pipeline::{CellResult, CellSink, StepColumns};
use crate::report::cells as tables;
use crate::report::Rendered;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub struct RunWriter {
    pub dir: PathBuf,
    /// Write `steps.parquet` for each cell (`output.steps` of every cell).
    write_steps: bool,
    /// Reuse complete cells found in the directory (`--resume`).
    pub resume: bool,
}

/// The label columns and metrics of `summary.parquet` / `summary.json`.
pub struct Summary<'a> {
    /// (column name, value per row): `cell` and the axes, or `calibrator`.
    pub labels: Vec<(String, Vec<String>)>,
    pub entries: Vec<SummaryEntry>,
    pub metrics: Vec<&'a Metrics>,
    /// Key-value metadata of `summary.parquet`.
    pub meta: Vec<(String, String)>,
}

fn format_err(path: &Path, e: impl ToString) -> OutputError {
    OutputError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Pretty JSON with sorted keys and a final newline.
fn json_text<T: serde::Serialize>(path: &Path, v: &T) -> Result<String, OutputError> {
    let v = records::canonical(v).map_err(|e| format_err(path, e))?;
    let text = serde_json::to_string_pretty(&v).map_err(|e| format_err(path, e))?;
    Ok(text + "\n")
}

pub fn axes_map(c: &Cell) -> BTreeMap<String, String> {
    c.axes.iter().cloned().collect()
}

impl RunWriter {
    /// A writer for the run of `exp` (steps as its cells' `output.steps` say).
    pub fn new(dir: PathBuf, exp: &Experiment) -> Self {
        Self {
            write_steps: exp.cells.iter().all(|c| c.config.output.steps),
            ..Self::at(dir)
        }
    }

    /// A writer into `dir` that writes steps and reuses nothing.
    pub fn at(dir: PathBuf) -> Self {
        Self {
            dir,
            write_steps: true,
            resume: false,
        }
    }

    pub fn cell_dir(&self, id: &str) -> PathBuf {
        self.dir.join("cells").join(id)
    }

    /// `config.yaml`: the resolved configuration, written before anything runs.
    pub fn write_manifest(&self, exp: &Experiment) -> Result<(), OutputError> {
        let path = self.dir.join("config.yaml");
        let m = Manifest {
            name: exp.name.clone(),
            axes: exp.axes.clone(),
            tables: exp.tables.clone(),
            cells: exp
                .cells
                .iter()
                .map(|c| ManifestCell {
                    id: c.id.clone(),
                    axes: axes_map(c),
                    config: c.config.clone(),
                })
                .collect(),
        };
        let v = records::canonical(&m).map_err(|e| format_err(&path, e))?;
        let yaml = serde_yaml::to_string(&v).map_err(|e| format_err(&path, e))?;
        write_text(&path, &yaml)
    }

    /// `cells/<id>/steps.parquet` of any table of per-step columns.
    pub fn write_steps_table(
        &self,
        id: &str,
        columns: Vec<(String, Column)>,
        meta: Vec<(String, String)>,
    ) -> Result<(), OutputError> {
        write_parquet(&self.cell_dir(id).join("steps.parquet"), columns, meta)
    }

    /// `cells/<id>/result.json` of a finished run cell.
    pub fn write_result(&self, r: &CellResult) -> Result<(), OutputError> {
        let path = self.cell_dir(&r.cell.id).join("result.json");
        let rec = CellRecord {
            cell: r.cell.id.clone(),
            config: r.cell.config.clone(),
            axes: axes_map(&r.cell),
            metrics: records::metric_map(&r.metrics),
            ns_per_step: records::Metric(r.ns_per_step),
            info: r.info.as_ref().into(),
            strata: r.strata.as_ref().map(Into::into),
            per_horizon: r.per_horizon.clone(),
        };
        let v = records::canonical(&rec).map_err(|e| format_err(&path, e))?;
        write_text(&path, &(v.to_string() + "\n"))
    }

    /// `summary.parquet` and `summary.json`.
    pub fn write_summary_files(&self, s: &Summary) -> Result<(), OutputError> {
        // Metric columns in name order, as `summary.json`'s keys: a run, `cuqds tables`
        // and `--resume` (which read the metrics back from sorted records) then write
        // the same bytes.
        let mut names = super::metric_names(s.metrics.iter().copied());
        names.sort();
        let mut cols: Vec<(String, Column)> = s
            .labels
            .iter()
            .map(|(n, v)| (n.clone(), Column::Str(v.clone())))
            .collect();
        for n in &names {
            let v = s.metrics.iter().map(|m| m.get(n)).collect();
            cols.push((n.clone(), Column::F64(v)));
        }
        write_parquet(&self.dir.join("summary.parquet"), cols, s.meta.clone())?;
        let path = self.dir.join("summary.json");
        write_text(&path, &json_text(&path, &s.entries)?)
    }

    pub fn write_timings(&self, t: &Timings) -> Result<(), OutputError> {
        let path = self.dir.join("timings.json");
        write_text(&path, &json_text(&path, t)?)
    }

    /// `tables.md`, and for each of `tables` (CSV stem, table) `tables/<stem>.csv` and
    /// its part of `tables.tex`.
    pub fn write_tables(
        &self,
        md: &str,
        tables: &[(String, crate::report::Rendered)],
    ) -> Result<(), OutputError> {
        let mut tex = String::new();
        for (stem, t) in tables {
            let csv = self.dir.join("tables").join(format!("{stem}.csv"));
            write_text(&csv, &t.csv())?;
            tex.push_str(&t.latex());
            tex.push('\n');
        }
        if !tables.is_empty() {
            write_text(&self.dir.join("tables.tex"), &tex)?;
        }
        write_text(&self.dir.join("tables.md"), md)
    }

    /// Everything after the cells of a run: summaries, timings and tables; returns
    /// the Markdown tables.
    pub fn write_summary(
        &self,
        exp: &Experiment,
        results: &[CellResult],
    ) -> Result<String, OutputError> {
        let mut labels = vec![(
            "cell".to_string(),
            results.iter().map(|r| r.cell.id.clone()).collect(),
        )];
        for (a, axis) in exp.axes.iter().enumerate() {
            let v = results.iter().map(|r| r.cell.axes[a].1.clone()).collect();
            labels.push((axis.clone(), v));
        }
        let entries = results
            .iter()
            .map(|r| SummaryEntry {
                cell: r.cell.id.clone(),
                axes: Some(axes_map(&r.cell)),
                calibrator: None,
                metrics: records::metric_map(&r.metrics),
            })
            .collect();
        self.write_summary_files(&Summary {
            labels,
            entries,
            metrics: results.iter().map(|r| &r.metrics).collect(),
            meta: vec![("cuqds.experiment".into(), exp.name.clone())],
        })?;
        let timings = results
            .iter()
            .map(|r| (r.cell.id.clone(), records::Metric(r.ns_per_step)))
            .collect();
        self.write_timings(&timings)?;
        let skills = if tables::wants_uq_quality(exp) {
            super::skill::interval_score_skills(&self.dir, exp, results)?
        } else {
            Default::default()
        };
        let rows = tables::summary_rows(results);
        let extra = tables::extra_tables(exp, &rows, &skills);
        let board = tables::default_leaderboard(exp, &rows).map(Rendered::Leaderboard);
        let mut md = tables::render_tables(exp, results);
        for t in board.iter().chain(&extra) {
            md.push('\n');
            md.push_str(&t.markdown());
        }
        // tables.tex and tables/*.csv: the per-cell tables by name, the default
        // leaderboard, then the config's tables numbered as listed (01.csv, …).
        let mut files: Vec<(String, Rendered)> = tables::sections(exp, results)
            .into_iter()
            .map(|s| (s.stem.to_string(), Rendered::Table(s.table)))
            .collect();
        files.extend(board.map(|b| ("leaderboard".to_string(), b)));
        files.extend(
            extra
                .into_iter()
                .enumerate()
                .map(|(i, t)| (format!("{:02}", i + 1), t)),
        );
        self.write_tables(&md, &files)?;
        Ok(md)
    }
}

impl RunWriter {
    /// Whether the cell's record is on disk (its last file: the cell is complete).
    pub fn completed_on_disk(&self, cell: &Cell) -> bool {
        self.cell_dir(&cell.id).join("result.json").exists()
    }
}

impl CellSink for RunWriter {
    fn cell_done(&self, r: &CellResult, s: StepColumns) -> crate::Result<()> {
        if self.write_steps {
            let (cols, meta) = steps_columns(r, &s);
            self.write_steps_table(&r.cell.id, cols, meta)?;
            if let Some(g) = s.gallery {
                let path = self.cell_dir(&r.cell.id).join("gallery.json");
                let v = records::canonical(g).map_err(|e| format_err(&path, e))?;
                write_text(&path, &(v.to_string() + "\n"))?;
            }
        }
        // Written last: a cell is complete once its result.json exists.
        self.write_result(r)?;
        Ok(())
    }

    fn completed(&self, cell: &Cell) -> crate::Result<Option<CellResult>> {
        if !self.resume {
            return Ok(None);
        }
        let r = super::reader::read_result(&self.dir, cell)?;
        // Steps are part of a complete cell when the run writes them.
        let steps = self.cell_dir(&cell.id).join("steps.parquet");
        Ok(r.filter(|_| !self.write_steps || steps.exists()))
    }
}

/// Named columns of a Parquet table.
type Columns = Vec<(String, Column)>;
/// Key-value metadata of a Parquet file.
type Meta = Vec<(String, String)>;

/// The columns and metadata of a run cell's `steps.parquet`.
fn steps_columns(r: &CellResult, s: &StepColumns) -> (Columns, Meta) {
    let n = s.data.len();
    let sigma: Vec<Option<f64>> = (0..n).map(|i| s.sigma.map(|sg| sg.scalar(i))).collect();
    let q: Vec<Option<f64>> = (0..n).map(|i| s.thresholds.map(|t| t[i])).collect();
    let score: Vec<Option<f64>> = (0..n).map(|i| s.scores.map(|t| t[i])).collect();
    let covered = (0..n)
        .map(|i| Some(!cuqds_contract::is_miss(score[i]?, q[i]?)))
        .collect();
    let hw = (0..n)
        .map(|i| Some(crate::metrics::half_width(q[i]?, sigma[i]?)))
        .collect();
    let scenes = (0..n).map(|i| s.data.scene_name(i).to_string()).collect();
    // The region's mean area over the future steps at q (m²; +inf for an infinite q).
    let j = s.data.pred_len.max(1);
    let area = (0..n)
        .map(|i| {
            let row = &s.areas?[i * j..(i + 1) * j];
            Some(row.iter().sum::<f64>() / j as f64)
        })
        .collect();
    let mut cols = vec![
        ("step".to_string(), Column::U64((0..n as u64).collect())),
        ("sample_id".into(), Column::U64(s.data.ids.clone())),
        ("scene".into(), Column::Str(scenes)),
        (
            "timestamp".into(),
            Column::F64(s.data.timestamp.iter().map(|&t| Some(t)).collect()),
        ),
        ("sigma".into(), Column::F64(sigma)),
        ("q".into(), Column::F64(q)),
        ("score".into(), Column::F64(score)),
        ("covered".into(), Column::Bool(covered)),
        ("half_width".into(), Column::F64(hw)),
        ("area".into(), Column::F64(area)),
    ];
    for (kk, &k) in s.accuracy.ks.iter().enumerate() {
        let some = |v: &[f64]| Column::F64(v.iter().map(|&x| Some(x)).collect());
        cols.push((crate::metrics::names::min_ade(k), some(&s.accuracy.ade[kk])));
        cols.push((crate::metrics::names::min_fde(k), some(&s.accuracy.fde[kk])));
    }
    let axes = serde_json::to_string(&axes_map(&r.cell)).unwrap_or_default();
    let meta = vec![
        ("cuqds.cell".to_string(), r.cell.id.clone()),
        (
            "cuqds.config".to_string(),
            serde_yaml::to_string(&r.cell.config).unwrap_or_default(),
        ),
        ("cuqds.axes".to_string(), axes),
        (
            "cuqds.version".to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
        ),
    ];
    (cols, meta)
}
