//! Experiment configuration: the one module that reads YAML (SPEC §9).
//!
//! A file is read in passes, each collecting every problem it finds (unknown keys,
//! unknown plugin names with the closest match, wrong types, out-of-range values, empty
//! matrix axes, problems of individual matrix cells), so that all of them are reported
//! at once, each with its key path, before anything runs:
//!
//! 1. **read** ([`parse`]): YAML → the top-level mapping, its keys, `name`, `tables`;
//! 2. **matrix parse** (`matrix.rs`): the axes and the `exclude` / `include` rules;
//! 3. **expand** (`matrix.rs`): one document per cell, the file with the cell's values;
//! 4. **check cell** (`cell.rs`): each document → a [`CellConfig`], its plugins built
//!    to check their parameters and kept in [`Built`] for the run, so that no plugin is
//!    built twice (`built.rs`).
//!
//! `train.rs` holds the `train:` section with its typed choices; the cells that share
//! one training are [`Experiment::groups`].
mod built;
mod cell;
pub mod groups;
mod matrix;
mod tables;
mod train;

pub use built::Built;

pub use cell::{CellConfig, MetricsConfig, OutputConfig};
pub use matrix::show;
pub use tables::{plugin_name, preset, uq_quality_title, Pivot, TableSpec, PRESETS};
pub use tables::{LeaderboardSpec, LEADERBOARD_METRICS};
pub use train::{DeviceChoice, Optimizer, Schedule, TrainConfig};

pub use crate::error::ConfigError;
use cuqds_contract::params::{kind_of, unknown_name};
use cuqds_contract::{BuildCtx, PluginSpec, Problems};
use matrix::Matrix;
use serde_yaml::{Mapping, Value};
use std::path::{Path, PathBuf};

/// One cell of the experiment matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    /// Zero-padded index, e.g. `003`; every id of a run has the same width (four
    /// digits from 1,000 cells on), so ids sort in cell order.
    pub id: String,
    /// (axis, value) pairs that distinguish this cell, in matrix order.
    pub axes: Vec<(String, String)>,
    pub config: CellConfig,
}

/// The plugins a table row is named by where the run does not vary them, so that a
/// table of a single-cell run (or of one axis of a matrix) says what it shows.
pub const NAMED_BY: [&str; 3] = ["model", "estimator", "calibrator"];

impl Cell {
    /// The label of one of the cell's plugins ([`NAMED_BY`]), as a matrix axis shows it.
    pub fn plugin_label(&self, axis: &str) -> String {
        let spec = match axis {
            "model" => &self.config.model,
            "estimator" => &self.config.estimator,
            _ => &self.config.calibrator,
        };
        show(&serde_yaml::to_value(spec).unwrap_or_default())
    }

    /// The matrix axes, followed by those of [`NAMED_BY`] that are not axes.
    pub fn named_axes(&self) -> Vec<(String, String)> {
        let mut axes = self.axes.clone();
        for a in NAMED_BY {
            if !axes.iter().any(|(n, _)| n == a) {
                axes.push((a.to_string(), self.plugin_label(a)));
            }
        }
        axes
    }
}

/// A checked experiment file.
#[derive(Debug, Clone)]
pub struct Experiment {
    pub name: String,
    pub file: PathBuf,
    /// Directory of the file; relative paths in parameters resolve against it.
    pub base_dir: PathBuf,
    /// Matrix axis names in order.
    pub axes: Vec<String>,
    pub cells: Vec<Cell>,
    /// The file's YAML as read.
    pub source: String,
    /// Extra tables (presets of the paper's tables, pivots) for `tables.md`.
    pub tables: Vec<TableSpec>,
    /// The plugins built while the cells were checked, for the run to take.
    pub plugins: Built,
    /// Things that are not problems but that the user should know (`validate` prints
    /// them), e.g. a key given by its old name.
    pub notices: Vec<String>,
}

impl Experiment {
    pub fn output_dir(&self) -> PathBuf {
        match self.cells.first().and_then(|c| c.config.output.dir.clone()) {
            Some(d) => self.base_dir.join(d),
            None => PathBuf::from("results").join(&self.name),
        }
    }

    /// The cells that share one training and inference pass (equal
    /// [`CellConfig::inference_key`]), groups in order of their first cell, cells in
    /// file order within a group.
    pub fn groups(&self) -> Vec<Vec<&Cell>> {
        let mut keys: Vec<String> = Vec::new();
        let mut out: Vec<Vec<&Cell>> = Vec::new();
        for c in &self.cells {
            let key = c.config.inference_key();
            match keys.iter().position(|k| *k == key) {
                Some(g) => out[g].push(c),
                None => {
                    keys.push(key);
                    out.push(vec![c]);
                }
            }
        }
        out
    }
}

const TOP_KEYS: &[&str] = &[
    "name",
    "seed",
    "alpha",
    "dataset",
    "model",
    "estimator",
    "region",
    "calibrator",
    "train",
    "metrics",
    "output",
    "groups",
    "tables",
    "matrix",
    // The old name of `region` (read as `region`; `validate` says so).
    "score",
];

/// Checks a plugin specification of one family by building it (name and parameters).
/// It returns the built plugin type-erased: the `Box<dyn …>` of its registry in an
/// [`Erased`] box, which the stage that uses it takes from [`Built`].
pub type CheckFn = fn(&PluginSpec, &BuildCtx) -> Result<Erased, Problems>;

/// A built plugin of any family.
pub type Erased = Box<dyn std::any::Any + Send>;

/// How the plugin families that need libtorch — models and estimators — are checked.
/// `cuqds-engine` supplies both; without them (`Families::default()`, as the verbs
/// that never load a model use it) a config's model and estimator are checked for
/// their form (`{name, params}`) only, and `cuqds validate` checks the rest.
#[derive(Debug, Clone, Copy, Default)]
pub struct Families {
    pub model: Option<CheckFn>,
    pub estimator: Option<CheckFn>,
}

/// Read and check an experiment file (models and estimators for form only, see
/// [`Families`]).
pub fn load(path: &Path) -> Result<Experiment, ConfigError> {
    load_with(path, Families::default())
}

/// Read and check an experiment file, model and estimator specs by `families`.
pub fn load_with(path: &Path, families: Families) -> Result<Experiment, ConfigError> {
    let err = |problems: Problems| ConfigError {
        file: path.to_path_buf(),
        problems,
    };
    let source = std::fs::read_to_string(path)
        .map_err(|e| err(Problems::one("", format!("cannot read the file: {e}"))))?;
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "experiment".into());
    let base_dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
    parse_with(&source, &name, &base_dir, families)
        .map(|mut e| {
            e.file = path.to_path_buf();
            e
        })
        .map_err(err)
}

/// Parse and check YAML text. `default_name` names the experiment when the file has
/// no `name:` key.
pub fn parse(source: &str, default_name: &str, base_dir: &Path) -> Result<Experiment, Problems> {
    parse_with(source, default_name, base_dir, Families::default())
}

/// [`parse`] with the model and estimator checks of `families`.
pub fn parse_with(
    source: &str,
    default_name: &str,
    base_dir: &Path,
    families: Families,
) -> Result<Experiment, Problems> {
    let root = read(source)?;
    let mut problems = Problems::default();
    for key in root.keys() {
        match key.as_str() {
            Some(k) if TOP_KEYS.contains(&k) => {}
            Some(k) => problems
                .0
                .push(unknown_name(k, "key", k, TOP_KEYS.iter().copied())),
            None => problems.push("", format!("keys must be strings, found {}", kind_of(key))),
        }
    }
    let root_keys: Vec<String> = root
        .keys()
        .filter_map(|k| k.as_str().map(str::to_string))
        .collect();
    let name = experiment_name(&root, default_name, &mut problems);
    let matrix = Matrix::parse(&root, &mut problems);
    let tables = tables(&root, &mut problems);
    let mut base = root;
    base.remove("matrix");
    base.remove("name");
    base.remove("tables");
    let docs = matrix.expand(&base, &mut problems);
    let plugins = Built::default();
    let mut configs = Vec::new();
    for cell in docs {
        match cell::check_cell(&cell.doc, base_dir, families, &plugins) {
            Ok(config) => configs.push((cell.labels, config)),
            Err(ps) => {
                for p in ps.0 {
                    let p = cell.relocate(p, &matrix.axes);
                    if !problems.0.contains(&p) {
                        problems.0.push(p);
                    }
                }
            }
        }
    }
    if configs.is_empty() && problems.is_empty() {
        problems.push("matrix", "the matrix has no cells");
    }
    let ids = cell_ids(configs.len());
    let cells: Vec<Cell> = ids
        .zip(configs)
        .map(|(id, (axes, config))| Cell { id, axes, config })
        .collect();
    if !cells.is_empty() {
        tables::check_pivots(&tables, &cells, &mut problems);
    }
    let notices = old_names(&root_keys, &matrix.axes);
    problems.into_result(Experiment {
        name,
        file: PathBuf::new(),
        base_dir: base_dir.to_path_buf(),
        axes: matrix.axes,
        cells,
        source: source.to_string(),
        tables,
        plugins,
        notices,
    })
}

/// Notices for keys given by an old name.
fn old_names(top: &[String], axes: &[String]) -> Vec<String> {
    let at = top
        .iter()
        .any(|k| k == "score")
        .then_some("score")
        .or_else(|| axes.iter().any(|a| a == "score").then_some("matrix.score"));
    at.map(|at| {
        format!(
            "{at}: `score` is the old name of `region` (SPEC §4); it is read as `region`, and \
             problems name it so"
        )
    })
    .into_iter()
    .collect()
}

/// Pass 1: the YAML text as the top-level mapping of settings.
fn read(source: &str) -> Result<Mapping, Problems> {
    let root: Value = serde_yaml::from_str(source)
        .map_err(|e| Problems::one("", format!("invalid YAML: {e}")))?;
    match root {
        Value::Mapping(root) => Ok(root),
        other => Err(Problems::one(
            "",
            format!(
                "expected a mapping of settings at the top level, found {}",
                kind_of(&other)
            ),
        )),
    }
}

fn experiment_name(root: &Mapping, default_name: &str, problems: &mut Problems) -> String {
    match root.get("name") {
        None => default_name.to_string(),
        Some(Value::String(s)) if is_safe_name(s) => s.clone(),
        Some(v) => {
            problems.push(
                "name",
                format!(
                    "expected a name of letters, digits, `-`, `_` or `.`, found {}",
                    show(v)
                ),
            );
            default_name.to_string()
        }
    }
}

/// The `tables:` section: presets must exist, pivots must name metrics.
fn tables(root: &Mapping, problems: &mut Problems) -> Vec<TableSpec> {
    let tables: Vec<TableSpec> = cell::section(root, "tables", problems);
    for (i, t) in tables.iter().enumerate() {
        match t {
            TableSpec::Preset { preset: name } if preset(name).is_none() => {
                problems.0.push(unknown_name(
                    &format!("tables[{i}].preset"),
                    "table preset",
                    name,
                    PRESETS.iter().copied(),
                ))
            }
            TableSpec::Pivot(p) if p.metrics.is_empty() => problems.push(
                format!("tables[{i}].metrics"),
                "expected a non-empty list of metric names",
            ),
            _ => {}
        }
    }
    tables
}

/// Ids of `n` cells: their zero-padded indices, all of one width (at least 3, more
/// when 1,000 cells or more need it) so that they sort as numbers do, as strings and
/// as directory names.
fn cell_ids(n: usize) -> impl Iterator<Item = String> {
    let width = n.saturating_sub(1).to_string().len().max(3);
    (0..n).map(move |i| format!("{i:0width$}"))
}

fn is_safe_name(s: &str) -> bool {
    !s.is_empty()
        && !s.starts_with('.')
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrix_expands_last_axis_fastest() {
        let e = parse(
            "model: {name: constant_velocity}\nmatrix:\n  alpha: [0.1, 0.2]\n  calibrator: [none, {name: p_control, params: {beta: 0.1}}]\n",
            "t",
            Path::new("."),
        )
        .unwrap();
        assert_eq!(e.cells.len(), 4);
        assert_eq!(e.cells[1].axes[1].1, "p_control(beta=0.1)");
        assert_eq!(e.cells[2].config.alpha, 0.2);
        assert_eq!(
            e.cells[0].config.inference_key(),
            e.cells[3].config.inference_key()
        );
    }

    #[test]
    fn groups_share_a_training_in_order_of_first_appearance() {
        // Cells: (seed 1, none), (seed 1, split_cp), (seed 2, none), (seed 2, split_cp),
        // then an included cell of seed 1 again: it joins the first group.
        let e = parse(
            "model: {name: constant_velocity}\nmatrix:\n  seed: [1, 2]\n  calibrator: [none, split_cp]\n  include:\n    - {seed: 1, calibrator: p_control}\n",
            "t",
            Path::new("."),
        )
        .unwrap();
        let ids: Vec<Vec<&str>> = e
            .groups()
            .iter()
            .map(|g| g.iter().map(|c| c.id.as_str()).collect())
            .collect();
        assert_eq!(ids, [vec!["000", "001", "004"], vec!["002", "003"]]);
    }

    #[test]
    fn cell_ids_have_one_width_that_sorts_numerically() {
        let last = |n: usize| cell_ids(n).last();
        assert_eq!(last(0), None);
        assert_eq!(last(1).as_deref(), Some("000"));
        // Below 1,000 cells the ids are as they always were.
        assert_eq!(last(1000).as_deref(), Some("999"));
        assert_eq!(cell_ids(1001).next().as_deref(), Some("0000"));
        assert_eq!(last(1001).as_deref(), Some("1000"));
        assert_eq!(last(10_001).as_deref(), Some("10000"));
    }

    #[test]
    fn a_1001_cell_matrix_keeps_its_order_when_ids_are_sorted() {
        let seeds: Vec<String> = (0..100).map(|s| s.to_string()).collect();
        let yaml = format!(
            "model: {{name: constant_velocity}}\nmatrix:\n  alpha: [0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5]\n  seed: [{}]\n  include:\n    - {{seed: 1000}}\n",
            seeds.join(", ")
        );
        let e = parse(&yaml, "t", Path::new(".")).unwrap();
        assert_eq!(e.cells.len(), 1001);
        let ids: Vec<&str> = e.cells.iter().map(|c| c.id.as_str()).collect();
        assert!(ids.iter().all(|id| id.len() == 4), "{:?}", &ids[..3]);
        let mut sorted = ids.clone();
        sorted.sort();
        assert_eq!(sorted, ids);
        assert_eq!((ids[101], ids[1000]), ("0101", "1000"));
        assert_eq!(e.cells[1000].config.seed, 1000);
    }

    #[test]
    fn unknown_choices_of_train_are_reported_like_other_values() {
        let err = parse(
            "model: {name: constant_velocity}\ntrain: {optimizer: sgd, schedule: 3, device: tpu, epochs: 0, lr: x}\n",
            "t",
            Path::new("."),
        )
        .unwrap_err();
        let got: Vec<String> = err.0.iter().map(|p| p.to_string()).collect();
        assert_eq!(
            got,
            [
                // serde reads the section in file order and stops at the first bad
                // field; every bad field is still reported.
                "train.optimizer: expected one of adam, adamw, found sgd",
                "train.schedule: invalid type: integer `3`, expected a string",
                "train.device: expected one of auto, cpu, cuda, found tpu",
                "train.lr: invalid type: string \"x\", expected f64",
                "train.epochs: expected an integer >= 1, found 0",
            ]
        );
    }
}

#[cfg(test)]
mod matrix_rules {
    use super::*;

    const BASE: &str = "model: {name: constant_velocity}\nmatrix:\n  estimator: [none, constant]\n  calibrator: [none, split_cp, p_control]\n";

    #[test]
    fn exclude_and_include() {
        let yaml = format!(
            "{BASE}  exclude:\n    - {{estimator: none, calibrator: split_cp}}\n    - {{estimator: none, calibrator: {{name: p_control}}}}\n  include:\n    - {{estimator: {{name: constant, params: {{value: 2}}}}, calibrator: p_control}}\n"
        );
        let e = parse(&yaml, "t", Path::new(".")).unwrap();
        let labels: Vec<String> = e
            .cells
            .iter()
            .map(|c| format!("{}/{}", c.axes[0].1, c.axes[1].1))
            .collect();
        assert_eq!(
            labels,
            [
                "none/none",
                "constant/none",
                "constant/split_cp",
                "constant/p_control",
                "constant(value=2)/p_control"
            ]
        );
        assert_eq!(e.cells[4].id, "004");
    }

    #[test]
    fn rules_name_existing_axes() {
        let yaml = format!("{BASE}  exclude:\n    - {{calibratr: none}}\n");
        let err = parse(&yaml, "t", Path::new(".")).unwrap_err();
        assert_eq!(
            err.0[0].to_string(),
            "matrix.exclude[0].calibratr: unknown matrix axis `calibratr`; known: estimator, calibrator (did you mean `calibrator`?)"
        );
        let yaml = format!("{BASE}  include:\n    - {{calibrator: {{name: nope}}}}\n");
        let err = parse(&yaml, "t", Path::new(".")).unwrap_err();
        assert!(
            err.0[0].path == "matrix.include[0].calibrator.name",
            "{err}"
        );
    }
}
