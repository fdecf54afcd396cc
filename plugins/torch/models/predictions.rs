//! `predictions`: precomputed predictions of any external model, read from Parquet,
//! so that they can be calibrated and scored without Rust code.
//!
//! Schema (one row per sample; other columns are ignored):
//!
//! | column      | type                              | content                                   |
//! |-------------|-----------------------------------|-------------------------------------------|
//! | `sample_id` | uint64 or int64                   | the dataset's sample id (unique)          |
//! | `probs`     | list<float64>, length K           | mode probabilities, >= 0 (need not sum to 1) |
//! | `modes`     | list<float64>, length K·J·2       | row-major `[K, J, 2]` futures, metres, in the dataset's frame (agent-centric by default: the last observed point is the origin) |
//! | `sigma`     | list<float64>, length 1 or J, optional | a scale per sample or per step (> 0); validated, not yet consumed by a built-in estimator |
//!
//! K is the length of the first row's `probs` and must be the same in every row; J is
//! the data's. The file must hold exactly the validation and test samples: when a
//! stream is predicted, every one of its ids must be in the file (missing ids are
//! an error naming them), and when the test stream is predicted (any stream that
//! is not the validation split seen at fit) every id of the file must be a
//! validation or test id (extra ids are an error too). Wrong list lengths, NaN or
//! infinite values, negative probabilities and duplicate ids are errors naming the
//! row and the column. The file is read when the config is checked.
use cuqds_contract::{
    defaults, BaseModel, Plugin, PluginError, PluginResult, Predictions, Problems, Trajectories, D,
};
use cuqds_contract_torch::TorchModel;
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

pub const PLUGIN: Plugin<dyn TorchModel> = Plugin {
    summary:
        "precomputed predictions (modes, probs, optional sigma) per sample id from a Parquet file",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        if p.path.is_empty() {
            return Err(Problems::one(
                cuqds_contract::params::join(&ctx.path, "path"),
                "expected the path of a Parquet file of predictions",
            ));
        }
        let path = ctx.resolve(&p.path);
        let table = Table::read(&path).map_err(|e| {
            Problems::one(
                cuqds_contract::params::join(&ctx.path, "path"),
                e.to_string(),
            )
        })?;
        Ok(Box::new(FromFile {
            path,
            table,
            val_ids: HashSet::new(),
        }))
    },
};

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// The Parquet file (relative to the config file's directory).
    pub path: String,
}

/// The file's rows, validated except for J (known only with the data).
#[derive(Debug)]
pub struct Table {
    pub k: usize,
    /// id → row.
    pub index: HashMap<u64, usize>,
    pub ids: Vec<u64>,
    pub probs: Vec<Vec<f64>>,
    pub modes: Vec<Vec<f64>>,
    pub sigma: Option<Vec<Vec<f64>>>,
}

fn bad(path: &Path, row: Option<usize>, reason: impl Into<String>) -> PluginError {
    PluginError::input(path.display(), row.map(|r| format!("row {r}")), reason)
}

fn list_column(
    path: &Path,
    batch: &arrow_array::RecordBatch,
    name: &str,
    required: bool,
) -> PluginResult<Option<Vec<Vec<f64>>>> {
    use arrow_array::{Array, Float64Array, ListArray};
    let Some(col) = batch.column_by_name(name) else {
        return if required {
            Err(bad(
                path,
                None,
                format!("no column `{name}` (see the `predictions` schema)"),
            ))
        } else {
            Ok(None)
        };
    };
    let list = col.as_any().downcast_ref::<ListArray>().ok_or_else(|| {
        bad(
            path,
            None,
            format!(
                "column `{name}` is {}, expected list<float64>",
                col.data_type()
            ),
        )
    })?;
    let mut out = Vec::with_capacity(list.len());
    for i in 0..list.len() {
        if list.is_null(i) {
            return Err(bad(path, Some(i), format!("`{name}` is null")));
        }
        let v = list.value(i);
        let f = v.as_any().downcast_ref::<Float64Array>().ok_or_else(|| {
            bad(
                path,
                None,
                format!("column `{name}` holds {}, expected float64", v.data_type()),
            )
        })?;
        if f.null_count() > 0 {
            return Err(bad(path, Some(i), format!("`{name}` has a null entry")));
        }
        out.push(f.values().to_vec());
    }
    Ok(Some(out))
}

impl Table {
    /// [`Table::read_unguarded`] with a decoder panic (malformed file) as an input error.
    pub fn read(path: &Path) -> PluginResult<Table> {
        cuqds_contract::catch_decoder_panic(|| Self::read_unguarded(path)).unwrap_or_else(|msg| {
            Err(bad(
                path,
                None,
                format!("not a readable Parquet file (the decoder failed: {msg})"),
            ))
        })
    }

    fn read_unguarded(path: &Path) -> PluginResult<Table> {
        use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
        let file = std::fs::File::open(path)
            .map_err(|e| PluginError::io(format!("cannot open {}", path.display()), e))?;
        let reader = ParquetRecordBatchReaderBuilder::try_new(file)
            .and_then(|b| b.build())
            .map_err(|e| bad(path, None, format!("not a readable Parquet file: {e}")))?;
        let (mut ids, mut probs, mut modes, mut sigma): (Vec<u64>, Vec<_>, Vec<_>, Option<Vec<_>>) =
            (Vec::new(), Vec::new(), Vec::new(), None);
        for batch in reader {
            let batch = batch.map_err(|e| bad(path, None, format!("cannot read: {e}")))?;
            push_ids(path, &batch, &mut ids)?;
            probs.extend(list_column(path, &batch, "probs", true)?.unwrap_or_default());
            modes.extend(list_column(path, &batch, "modes", true)?.unwrap_or_default());
            if let Some(s) = list_column(path, &batch, "sigma", false)? {
                sigma.get_or_insert_with(Vec::new).extend(s);
            }
        }
        if ids.is_empty() {
            return Err(bad(path, None, "the file has no rows"));
        }
        let k = probs[0].len();
        if k == 0 {
            return Err(bad(
                path,
                Some(0),
                "`probs` is empty: at least one mode is needed",
            ));
        }
        let mut index = HashMap::with_capacity(ids.len());
        for (r, &id) in ids.iter().enumerate() {
            if let Some(first) = index.insert(id, r) {
                return Err(bad(
                    path,
                    Some(r),
                    format!("duplicate sample_id {id} (first in row {first})"),
                ));
            }
            if probs[r].len() != k {
                return Err(bad(
                    path,
                    Some(r),
                    format!(
                        "`probs` has {} entries, expected K = {k} (the first row's)",
                        probs[r].len()
                    ),
                ));
            }
            if let Some(v) = probs[r].iter().find(|v| !v.is_finite() || **v < 0.0) {
                return Err(bad(
                    path,
                    Some(r),
                    format!("`probs` holds {v} (must be finite and >= 0)"),
                ));
            }
            if modes[r].iter().any(|v| !v.is_finite()) {
                return Err(bad(path, Some(r), "`modes` holds NaN or an infinite value"));
            }
            if let Some(s) = sigma.as_ref().map(|s| &s[r]) {
                if let Some(v) = s.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
                    return Err(bad(
                        path,
                        Some(r),
                        format!("`sigma` holds {v} (must be finite and > 0)"),
                    ));
                }
            }
        }
        Ok(Table {
            k,
            index,
            ids,
            probs,
            modes,
            sigma,
        })
    }
}

/// Appends one batch's `sample_id` column (uint64, or int64 without negative values) to
/// `ids`.
fn push_ids(path: &Path, batch: &arrow_array::RecordBatch, ids: &mut Vec<u64>) -> PluginResult<()> {
    use arrow_array::{Array, Int64Array, UInt64Array};
    let col = batch.column_by_name("sample_id").ok_or_else(|| {
        bad(
            path,
            None,
            "no column `sample_id` (see the `predictions` schema)",
        )
    })?;
    if col.null_count() > 0 {
        return Err(bad(path, None, "`sample_id` has nulls"));
    }
    if let Some(a) = col.as_any().downcast_ref::<UInt64Array>() {
        ids.extend(a.values().iter().copied());
    } else if let Some(a) = col.as_any().downcast_ref::<Int64Array>() {
        // Rows are counted over the whole file: this batch starts at row `first`.
        let first = ids.len();
        for (i, &v) in a.values().iter().enumerate() {
            let v = u64::try_from(v)
                .map_err(|_| bad(path, Some(first + i), format!("negative sample_id {v}")))?;
            ids.push(v);
        }
    } else {
        return Err(bad(
            path,
            None,
            format!(
                "column `sample_id` is {}, expected uint64 or int64",
                col.data_type()
            ),
        ));
    }
    Ok(())
}

pub struct FromFile {
    path: PathBuf,
    table: Table,
    /// Ids of the validation split (seen in `fit`), for the extra-ids check.
    val_ids: HashSet<u64>,
}

fn some_ids(ids: &[u64]) -> String {
    let shown: Vec<String> = ids.iter().take(5).map(u64::to_string).collect();
    let more = if ids.len() > 5 {
        format!(", … ({} in all)", ids.len())
    } else {
        String::new()
    };
    format!("{}{more}", shown.join(", "))
}

impl BaseModel for FromFile {
    fn modes(&self) -> usize {
        self.table.k
    }

    fn fit(&mut self, _train: &Trajectories, val: &Trajectories) -> PluginResult<()> {
        self.val_ids = val.ids.iter().copied().collect();
        Ok(())
    }

    fn predict(&self, data: &Trajectories) -> PluginResult<Predictions> {
        let t = &self.table;
        let (k, j) = (t.k, data.pred_len);
        let missing: Vec<u64> = data
            .ids
            .iter()
            .copied()
            .filter(|id| !t.index.contains_key(id))
            .collect();
        if !missing.is_empty() {
            return Err(bad(
                &self.path,
                None,
                format!("no predictions for sample id(s) {}", some_ids(&missing)),
            ));
        }
        let is_val =
            !self.val_ids.is_empty() && data.ids.iter().all(|id| self.val_ids.contains(id));
        if !is_val {
            let here: HashSet<u64> = data.ids.iter().copied().collect();
            let extra: Vec<u64> = t
                .ids
                .iter()
                .copied()
                .filter(|id| !here.contains(id) && !self.val_ids.contains(id))
                .collect();
            if !extra.is_empty() {
                return Err(bad(
                    &self.path,
                    None,
                    format!(
                        "predictions for sample id(s) {} that are neither validation nor test samples",
                        some_ids(&extra)
                    ),
                ));
            }
        }
        let mut out = Predictions {
            modes_per_sample: k,
            pred_len: j,
            modes: Vec::with_capacity(data.len() * k * j * D),
            probs: Vec::with_capacity(data.len() * k),
        };
        for id in &data.ids {
            let r = t.index[id];
            if t.modes[r].len() != k * j * D {
                return Err(bad(
                    &self.path,
                    Some(r),
                    format!(
                        "`modes` of sample_id {id} has {} entries, expected K·J·2 = {k}·{j}·2 = {}",
                        t.modes[r].len(),
                        k * j * D
                    ),
                ));
            }
            if let Some(s) = t.sigma.as_ref().map(|s| &s[r]) {
                if s.len() != 1 && s.len() != j {
                    return Err(bad(
                        &self.path,
                        Some(r),
                        format!(
                            "`sigma` of sample_id {id} has {} entries, expected 1 or J = {j}",
                            s.len()
                        ),
                    ));
                }
            }
            out.modes.extend_from_slice(&t.modes[r]);
            out.probs.extend_from_slice(&t.probs[r]);
        }
        Ok(out)
    }
}
impl TorchModel for FromFile {}
