//! `argoverse2`: Argoverse 2 motion-forecasting scenario parquet files (SPEC §2).
//!
//! One row per (track, timestep); the columns used are `track_id`, `timestep`,
//! `observed`, `object_category`, `position_x`, `position_y`, `scenario_id`,
//! `start_timestamp`, `focal_track_id` and `city`. Every column is cast to the type the
//! loader needs, so int64 or double timestamps, dictionary-encoded strings and strings
//! that carry only the legacy `UTF8` converted type all read the same.
//!
//! Window: the anchor is the last observed timestep of the scenario (49 in the
//! standard layout); the history is the L timesteps ending there, the future the next
//! J. A predicted track (the focal track; or all scored tracks; or every track,
//! `agents`) must cover the whole window, otherwise it is skipped and counted, which is
//! how a focal track that is not full length, or a test-split file without future
//! rows, is handled. With `stride > 0`, windows instead slide over the scenario's
//! timesteps (starts 0, stride, 2·stride, …), so that short windows (e.g. L = 20,
//! J = 30) turn one 11 s scenario into several samples per track.
//!
//! Neighbours: the other tracks present at the window's last observed timestep, gaps
//! filled, the nearest `max_neighbours` kept. Timestamps: `start_timestamp` (ns) in
//! seconds plus the anchor timestep × dt. Scenes are cities. Files are read in
//! parallel, one at a time per worker.
use super::loader::{self, Fractions, RawSample, Skips};
use super::Frame;
use arrow_array::{Array, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::DataType;
use cuqds_contract::{defaults, Dataset, Plugin, PluginError, PluginResult, Splits, D};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

pub const PLUGIN: Plugin<dyn Dataset> = Plugin {
    summary:
        "Argoverse 2 scenario parquet files; focal, scored or all tracks; splits by time or city",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.require(
            "root",
            !p.root.is_empty(),
            "the path of a directory of scenario parquet files",
            "\"\"",
        );
        c.at_least("obs_len", p.obs_len, 2);
        c.at_least("pred_len", p.pred_len, 1);
        c.positive("dt", p.dt);
        match &p.split {
            Split::Time(f) => f.check(&mut c, "split"),
            Split::City {
                train,
                test,
                val_fraction,
            } => {
                c.require("split.train", !train.is_empty(), "at least one city", "[]");
                c.require("split.test", !test.is_empty(), "at least one city", "[]");
                c.between("split.val_fraction", *val_fraction, 0.0, 1.0);
            }
        }
        c.finish()?;
        Ok(Box::new(Argoverse2 {
            root: ctx.resolve(&p.root),
            p,
        }))
    },
};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Agents {
    /// The focal track only (the AV2 single-agent benchmark).
    #[default]
    Focal,
    /// Focal and scored tracks (`object_category` >= 2).
    Scored,
    /// Every track that covers the window.
    All,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Split {
    /// Fractions of the samples in time order.
    Time(Fractions),
    /// Train/val on `train` cities (val = the latest `val_fraction`), test on `test`.
    City {
        train: Vec<String>,
        test: Vec<String>,
        val_fraction: f64,
    },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Directory of scenario parquet files (searched recursively).
    pub root: String,
    pub obs_len: usize,
    pub pred_len: usize,
    pub dt: f64,
    pub agents: Agents,
    /// 0: the standard window ending at the last observed timestep; > 0: sliding
    /// windows with this stride over all timesteps.
    pub stride: usize,
    pub frame: Frame,
    pub max_neighbours: usize,
    pub split: Split,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            root: String::new(),
            obs_len: 50,
            pred_len: 60,
            dt: 0.1,
            agents: Agents::Focal,
            stride: 0,
            frame: Frame::Agent,
            max_neighbours: 10,
            split: Split::Time(Fractions::default()),
        }
    }
}

pub struct Argoverse2 {
    p: Params,
    root: PathBuf,
}

/// The columns of one scenario, cast to the loader's types.
struct Rows {
    track: Vec<String>,
    timestep: Vec<i64>,
    observed: Vec<bool>,
    category: Vec<i64>,
    x: Vec<f64>,
    y: Vec<f64>,
    scenario: String,
    start_ns: f64,
    focal: String,
    city: String,
}

fn bad(file: &Path, row: Option<usize>, reason: impl Into<String>) -> PluginError {
    PluginError::input(file.display(), row.map(|r| format!("row {r}")), reason)
}

/// Column `name` of `batch` cast to `to`.
fn column(
    file: &Path,
    batch: &RecordBatch,
    name: &str,
    to: &DataType,
) -> PluginResult<std::sync::Arc<dyn Array>> {
    let col = batch
        .column_by_name(name)
        .ok_or_else(|| bad(file, None, format!("missing column `{name}`")))?;
    arrow_cast::cast(col, to).map_err(|e| {
        bad(
            file,
            None,
            format!(
                "column `{name}` has type {}, expected {to}: {e}",
                col.data_type()
            ),
        )
    })
}

/// Reject nulls: every row needs a value in the columns used.
fn no_nulls(file: &Path, a: &dyn Array, name: &str, row0: usize) -> PluginResult<()> {
    if a.null_count() > 0 {
        let i = (0..a.len()).find(|&i| a.is_null(i)).unwrap_or(0);
        return Err(bad(file, Some(row0 + i + 1), format!("`{name}` is null")));
    }
    Ok(())
}

/// Read one scenario file: every row, with located errors for bad values; a decoder
/// panic (malformed file) is an input error too.
fn read_rows(file: &Path) -> PluginResult<Rows> {
    cuqds_contract::catch_decoder_panic(|| read_rows_unguarded(file)).unwrap_or_else(|msg| {
        Err(bad(
            file,
            None,
            format!("not a readable parquet file (the decoder failed: {msg})"),
        ))
    })
}

fn read_rows_unguarded(file: &Path) -> PluginResult<Rows> {
    let f = std::fs::File::open(file).map_err(|e| bad(file, None, format!("cannot open: {e}")))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(f)
        .and_then(|b| b.build())
        .map_err(|e| bad(file, None, format!("not a readable parquet file: {e}")))?;
    let mut r = Rows {
        track: Vec::new(),
        timestep: Vec::new(),
        observed: Vec::new(),
        category: Vec::new(),
        x: Vec::new(),
        y: Vec::new(),
        scenario: String::new(),
        start_ns: 0.0,
        focal: String::new(),
        city: String::new(),
    };
    let mut row0 = 0;
    for batch in reader {
        let batch =
            batch.map_err(|e| bad(file, Some(row0 + 1), format!("corrupt parquet data: {e}")))?;
        let n = batch.num_rows();
        let s = |name| -> PluginResult<StringArray> {
            let a = column(file, &batch, name, &DataType::Utf8)?;
            no_nulls(file, a.as_ref(), name, row0)?;
            Ok(a.as_any()
                .downcast_ref::<StringArray>()
                .expect("cast to Utf8")
                .clone())
        };
        let i = |name| -> PluginResult<Int64Array> {
            let a = column(file, &batch, name, &DataType::Int64)?;
            no_nulls(file, a.as_ref(), name, row0)?;
            Ok(a.as_any()
                .downcast_ref::<Int64Array>()
                .expect("cast to Int64")
                .clone())
        };
        let fl = |name| -> PluginResult<Float64Array> {
            let a = column(file, &batch, name, &DataType::Float64)?;
            no_nulls(file, a.as_ref(), name, row0)?;
            Ok(a.as_any()
                .downcast_ref::<Float64Array>()
                .expect("cast to Float64")
                .clone())
        };
        let track = s("track_id")?;
        let timestep = i("timestep")?;
        let observed = {
            let a = column(file, &batch, "observed", &DataType::Boolean)?;
            no_nulls(file, a.as_ref(), "observed", row0)?;
            a.as_any()
                .downcast_ref::<BooleanArray>()
                .expect("cast to Boolean")
                .clone()
        };
        let category = i("object_category")?;
        let (x, y) = (fl("position_x")?, fl("position_y")?);
        let (scenario, focal, city) = (s("scenario_id")?, s("focal_track_id")?, s("city")?);
        let start = fl("start_timestamp")?;
        for k in 0..n {
            for (v, name) in [(x.value(k), "position_x"), (y.value(k), "position_y")] {
                if !v.is_finite() {
                    return Err(bad(
                        file,
                        Some(row0 + k + 1),
                        format!("{name} is NaN or infinite"),
                    ));
                }
            }
            let row_scn = scenario.value(k);
            if r.scenario.is_empty() && r.track.is_empty() {
                r.scenario = row_scn.to_string();
                r.focal = focal.value(k).to_string();
                r.city = city.value(k).to_string();
                r.start_ns = start.value(k);
            } else if row_scn != r.scenario || focal.value(k) != r.focal {
                return Err(bad(
                    file,
                    Some(row0 + k + 1),
                    "scenario_id or focal_track_id differs from the first row (one scenario per file)",
                ));
            }
            r.track.push(track.value(k).to_string());
            r.timestep.push(timestep.value(k));
            r.observed.push(observed.value(k));
            r.category.push(category.value(k));
            r.x.push(x.value(k));
            r.y.push(y.value(k));
        }
        row0 += n;
    }
    if r.track.is_empty() {
        return Err(bad(file, None, "the file has no rows"));
    }
    if !r.start_ns.is_finite() {
        return Err(bad(file, Some(1), "start_timestamp is NaN or infinite"));
    }
    Ok(r)
}

/// The anchors (last observed timesteps) of the sliding windows `s + l - 1` for
/// `s = 0, stride, 2·stride, …` while the window's last timestep `s + l + j - 1` is at
/// most `max_t`: those at a timestep some row has, in order, and how many others
/// there are (they give no sample: a window needs its anchor's point). Bounded by the
/// rows, whatever the timestep values; computed in i128 so that nothing overflows.
fn sliding_anchors(
    timesteps: &[i64],
    l: i64,
    j: i64,
    stride: usize,
    max_t: i64,
) -> (Vec<i64>, usize) {
    let (l, j, stride, max_t) = (l as i128, j as i128, stride as i128, max_t as i128);
    let total = if max_t >= l + j - 1 {
        (max_t - (l + j - 1)) / stride + 1
    } else {
        0
    };
    let mut present: Vec<i64> = timesteps
        .iter()
        .copied()
        .filter(|&a| {
            let s = a as i128 - (l - 1);
            s >= 0 && s % stride == 0 && s + l + j - 1 <= max_t
        })
        .collect();
    present.sort_unstable();
    present.dedup();
    let absent = usize::try_from(total - present.len() as i128).unwrap_or(usize::MAX);
    (present, absent)
}

/// Per track: timestep → (x, y).
type Tracks = BTreeMap<String, (i64, BTreeMap<i64, (f64, f64)>)>;

/// The skip reason of a track without every point of a `len`-step window.
fn not_covering(who: &str, len: i64) -> String {
    format!("{who} not covering the {len}-step window (history + future)")
}

impl Argoverse2 {
    /// The anchors (last observed timesteps) of a scenario's windows: the last observed
    /// timestep with `stride: 0`, else the sliding windows'. A sliding window whose
    /// anchor no row has skips every wanted track, as the sample loop would; those are
    /// counted into `skips` without visiting each (a hostile timestep of 2^60 would
    /// otherwise mean 2^60 windows).
    fn anchors(
        &self,
        file: &Path,
        r: &Rows,
        tracks: &Tracks,
        wanted: &dyn Fn(&str, i64) -> bool,
        skips: &mut Skips,
    ) -> PluginResult<Vec<i64>> {
        let p = &self.p;
        let (l, j) = (p.obs_len as i64, p.pred_len as i64);
        if p.stride == 0 {
            let last_obs = (0..r.track.len())
                .filter(|&k| r.observed[k])
                .map(|k| r.timestep[k])
                .max();
            return match last_obs {
                Some(a) => Ok(vec![a]),
                None => Err(bad(file, None, "no row is marked observed")),
            };
        }
        let max_t = r.timestep.iter().copied().max().unwrap_or(0);
        let (present, absent) = sliding_anchors(&r.timestep, l, j, p.stride, max_t);
        let (mut focal, mut others) = (0usize, 0usize);
        for (id, (cat, _)) in tracks {
            if wanted(id, *cat) {
                *(if *id == r.focal {
                    &mut focal
                } else {
                    &mut others
                }) += 1;
            }
        }
        skips.add(
            not_covering("focal tracks", l + j),
            absent.saturating_mul(focal),
        );
        skips.add(not_covering("tracks", l + j), absent.saturating_mul(others));
        Ok(present)
    }

    /// Samples of one scenario file and what was skipped.
    fn scenario(&self, file: &Path) -> PluginResult<(Vec<RawSample>, Skips, String)> {
        let p = &self.p;
        let r = read_rows(file)?;
        let mut tracks: Tracks = BTreeMap::new();
        for k in 0..r.track.len() {
            let t = tracks
                .entry(r.track[k].clone())
                .or_insert_with(|| (r.category[k], BTreeMap::new()));
            if t.1.insert(r.timestep[k], (r.x[k], r.y[k])).is_some() {
                return Err(bad(
                    file,
                    Some(k + 1),
                    format!(
                        "track {} has two rows at timestep {}",
                        r.track[k], r.timestep[k]
                    ),
                ));
            }
        }
        if !tracks.contains_key(&r.focal) {
            return Err(bad(
                file,
                None,
                format!("the focal track {} has no rows", r.focal),
            ));
        }
        let (l, j) = (p.obs_len as i64, p.pred_len as i64);
        let mut skips = Skips::default();
        let wanted = |id: &str, cat: i64| match p.agents {
            Agents::Focal => id == r.focal,
            Agents::Scored => id == r.focal || cat >= 2,
            Agents::All => true,
        };
        let not_covering = |who: &str| not_covering(who, l + j);
        let anchors = self.anchors(file, &r, &tracks, &wanted, &mut skips)?;
        let mut out = Vec::new();
        for &a in &anchors {
            for (id, (cat, pts)) in &tracks {
                if !wanted(id, *cat) {
                    continue;
                }
                // Checked: an anchor near i64::MAX has no window (and must not wrap).
                let window: Option<Vec<f64>> = a
                    .checked_sub(l - 1)
                    .zip(a.checked_add(j))
                    .and_then(|(lo, hi)| {
                        (lo..=hi)
                            .map(|t| pts.get(&t).map(|&(x, y)| [x, y]))
                            .collect::<Option<Vec<_>>>()
                    })
                    .map(|v| v.concat());
                let Some(points) = window else {
                    let who = if *id == r.focal {
                        "focal tracks"
                    } else {
                        "tracks"
                    };
                    skips.add(not_covering(who), 1);
                    continue;
                };
                let mut neighbours = Vec::new();
                for (other, (_, op)) in &tracks {
                    if other == id || !op.contains_key(&a) {
                        continue;
                    }
                    let mut h = vec![0.0; p.obs_len * D];
                    let mut present = vec![false; p.obs_len];
                    for (k, t) in (a - l + 1..=a).enumerate() {
                        if let Some(&(x, y)) = op.get(&t) {
                            h[k * D] = x;
                            h[k * D + 1] = y;
                            present[k] = true;
                        }
                    }
                    loader::fill_gaps(&mut h, &present);
                    neighbours.push(h);
                }
                out.push(RawSample {
                    id: 0,
                    scene: r.city.clone(),
                    timestamp: r.start_ns * 1e-9 + a as f64 * p.dt,
                    points,
                    neighbours,
                });
            }
        }
        Ok((out, skips, r.scenario))
    }
}

impl Dataset for Argoverse2 {
    fn load(&self) -> PluginResult<Splits> {
        let p = &self.p;
        let files = loader::list_files(&self.root, "parquet", true)?;
        let parts: Vec<(Vec<RawSample>, Skips, String)> = files
            .par_iter()
            .map(|f| self.scenario(f))
            .collect::<PluginResult<_>>()?;
        let mut skips = Skips::default();
        let mut all = Vec::new();
        let mut seen: HashMap<String, usize> = HashMap::new();
        for (i, (s, sk, scn)) in parts.into_iter().enumerate() {
            if let Some(j) = seen.insert(scn.clone(), i) {
                return Err(PluginError::input(
                    files[i].display(),
                    None,
                    format!("scenario {scn} also in {}", files[j].display()),
                ));
            }
            all.extend(s);
            skips.merge(sk);
        }
        let (rule, [tr, va, te]) = self.split(all, &mut skips);
        for (name, part) in [("train", &tr), ("validation", &va), ("test", &te)] {
            if part.is_empty() {
                return Err(loader::empty_split(&self.root, name, &rule));
            }
        }
        let mut out = Vec::new();
        for (k, part) in [tr, va, te].into_iter().enumerate() {
            let (mut t, dropped) =
                loader::assemble(part, p.obs_len, p.pred_len, p.dt, p.frame, p.max_neighbours);
            skips.add(
                format!(
                    "neighbours beyond max_neighbours = {} (nearest kept)",
                    p.max_neighbours
                ),
                dropped,
            );
            for (i, id) in t.ids.iter_mut().enumerate() {
                *id = ((k as u64) << 40) | i as u64;
            }
            out.push(t);
        }
        let test = out.pop().expect("three splits");
        let val = out.pop().expect("three splits");
        let train = out.pop().expect("three splits");
        let protocol = format!(
            "Argoverse 2 scenarios ({} files); agents {:?}, {}; {rule}; L={} J={} dt={}s, frame {:?}; {}/{}/{} samples",
            files.len(),
            p.agents,
            if p.stride == 0 {
                "window ending at the last observed timestep".to_string()
            } else {
                format!("sliding windows, stride {}", p.stride)
            },
            p.obs_len,
            p.pred_len,
            p.dt,
            p.frame,
            train.len(),
            val.len(),
            test.len()
        );
        Ok(skips.into_splits(train, val, test, protocol))
    }

    fn describe(&self) -> String {
        super::loader::describe("argoverse2", &self.root, &self.p)
    }
}

impl Argoverse2 {
    /// The samples of every scenario in train / validation / test by the split rule,
    /// with the rule's description.
    fn split(&self, all: Vec<RawSample>, skips: &mut Skips) -> (String, [Vec<RawSample>; 3]) {
        match &self.p.split {
            Split::Time(f) => (
                format!(
                    "split by time: first {} / next {} / last {} of the samples",
                    f.train, f.val, f.test
                ),
                loader::split_by_time(all, f),
            ),
            Split::City {
                train,
                test,
                val_fraction,
            } => {
                let sorted = loader::time_sorted(all);
                let (parts, other) = loader::split_by_city(sorted, train, test, *val_fraction);
                skips.add(
                    "samples of a city in neither split.train nor split.test",
                    other,
                );
                let rule = format!(
                    "split by city: train/val on {} (val = latest {val_fraction}), test on {}",
                    train.join("+"),
                    test.join("+")
                );
                (rule, parts)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use parquet::data_type::{BoolType, ByteArray, ByteArrayType, DoubleType, Int64Type};
    use parquet::file::properties::WriterProperties;
    use parquet::file::writer::SerializedFileWriter;
    use parquet::schema::parser::parse_message_type;
    use std::sync::Arc;

    /// One fixture track: (id, category, first timestep, last timestep, y offset).
    type Track = (&'static str, i64, i64, i64, f64);

    /// Write a scenario with the low-level writer: strings with only the legacy `UTF8`
    /// converted type, `start_timestamp` as int64 or double (`ts_double`), `bad_x` puts
    /// a NaN at that row.
    fn write(path: &Path, tracks: &[Track], focal: &str, ts_double: bool, bad_x: Option<usize>) {
        let ts_type = if ts_double { "DOUBLE" } else { "INT64" };
        let schema = format!(
            "message schema {{
              REQUIRED BOOLEAN observed;
              REQUIRED BYTE_ARRAY track_id (UTF8);
              REQUIRED INT64 object_category;
              REQUIRED INT64 timestep;
              REQUIRED DOUBLE position_x;
              REQUIRED DOUBLE position_y;
              REQUIRED BYTE_ARRAY scenario_id (UTF8);
              REQUIRED {ts_type} start_timestamp;
              REQUIRED BYTE_ARRAY focal_track_id (UTF8);
              REQUIRED BYTE_ARRAY city (UTF8);
            }}"
        );
        let schema = Arc::new(parse_message_type(&schema).unwrap());
        let mut rows: Vec<(bool, &str, i64, i64, f64, f64)> = Vec::new();
        for &(id, cat, a, b, off) in tracks {
            for t in a..=b {
                rows.push((t < 5, id, cat, t, t as f64, off));
            }
        }
        if let Some(k) = bad_x {
            rows[k].4 = f64::NAN;
        }
        let file = std::fs::File::create(path).unwrap();
        let mut w =
            SerializedFileWriter::new(file, schema, Arc::new(WriterProperties::builder().build()))
                .unwrap();
        let mut g = w.next_row_group().unwrap();
        let n = rows.len();
        let bytes = |s: &str| ByteArray::from(s);
        let mut col = 0;
        while let Some(mut c) = g.next_column().unwrap() {
            match col {
                0 => c.typed::<BoolType>().write_batch(
                    &rows.iter().map(|r| r.0).collect::<Vec<_>>(),
                    None,
                    None,
                ),
                1 => c.typed::<ByteArrayType>().write_batch(
                    &rows.iter().map(|r| bytes(r.1)).collect::<Vec<_>>(),
                    None,
                    None,
                ),
                2 => c.typed::<Int64Type>().write_batch(
                    &rows.iter().map(|r| r.2).collect::<Vec<_>>(),
                    None,
                    None,
                ),
                3 => c.typed::<Int64Type>().write_batch(
                    &rows.iter().map(|r| r.3).collect::<Vec<_>>(),
                    None,
                    None,
                ),
                4 => c.typed::<DoubleType>().write_batch(
                    &rows.iter().map(|r| r.4).collect::<Vec<_>>(),
                    None,
                    None,
                ),
                5 => c.typed::<DoubleType>().write_batch(
                    &rows.iter().map(|r| r.5).collect::<Vec<_>>(),
                    None,
                    None,
                ),
                6 => c
                    .typed::<ByteArrayType>()
                    .write_batch(&vec![bytes("scn"); n], None, None),
                7 if ts_double => c
                    .typed::<DoubleType>()
                    .write_batch(&vec![2e9; n], None, None),
                7 => c
                    .typed::<Int64Type>()
                    .write_batch(&vec![2_000_000_000; n], None, None),
                8 => c
                    .typed::<ByteArrayType>()
                    .write_batch(&vec![bytes(focal); n], None, None),
                _ => c
                    .typed::<ByteArrayType>()
                    .write_batch(&vec![bytes("austin"); n], None, None),
            }
            .unwrap();
            c.close().unwrap();
            col += 1;
        }
        g.close().unwrap();
        w.close().unwrap();
    }

    fn load(dir: &Path, p: Params) -> PluginResult<Splits> {
        Argoverse2 {
            root: dir.to_path_buf(),
            p: Params {
                root: "x".into(),
                obs_len: 3,
                pred_len: 4,
                ..p
            },
        }
        .load()
    }

    fn thirds() -> Split {
        Split::Time(Fractions {
            train: 1.0 / 3.0,
            val: 1.0 / 3.0,
            test: 1.0 / 3.0,
        })
    }

    /// Regression (found by tests/integration/fuzz.rs): one row at a huge timestep made the sliding
    /// windows run to it — 2^50 windows, memory until the OOM killer; near i64::MAX
    /// the window arithmetic overflowed. Now the windows without an anchor row are
    /// counted, not visited.
    #[test]
    fn huge_timesteps_are_counted_not_iterated() {
        let tracks: [Track; 4] = [
            ("f", 3, 0, 19, 0.0),
            ("s", 2, 0, 19, 1.0),
            ("far", 1, 1 << 50, 1 << 50, 2.0),
            ("edge", 1, i64::MAX - 1, i64::MAX - 1, 3.0),
        ];
        let d = tempfile::tempdir().unwrap();
        write(&d.path().join("a.parquet"), &tracks, "f", false, None);
        let t0 = std::time::Instant::now();
        let p = Params {
            stride: 1,
            agents: Agents::All,
            split: thirds(),
            ..Params::default()
        };
        let s = load(d.path(), p).unwrap();
        assert!(t0.elapsed().as_secs() < 10, "{:?}", t0.elapsed());
        // Windows 0..=6 .. 13..=19: 14 per regular track.
        assert_eq!(s.train.len() + s.val.len() + s.test.len(), 28);
        let skipped: std::collections::HashMap<_, _> = s.info.skipped.iter().cloned().collect();
        let others = skipped["tracks not covering the 7-step window (history + future)"];
        assert_eq!(others, usize::MAX, "saturated, not wrapped");
    }

    #[test]
    fn legacy_strings_int_and_double_timestamps_short_focal() {
        // Observed timesteps 0..=4 (anchor 4): window 2..=8.
        let tracks: [Track; 4] = [
            ("f", 3, 0, 9, 0.0),
            ("s", 2, 0, 9, 1.0),
            ("late", 1, 3, 9, 2.0), // starts after the window: not predictable, a neighbour
            ("u", 1, 0, 9, -3.0),
        ];
        for ts_double in [false, true] {
            let d = tempfile::tempdir().unwrap();
            write(&d.path().join("a.parquet"), &tracks, "f", ts_double, None);
            let s = load(
                d.path(),
                Params {
                    agents: Agents::All,
                    split: thirds(),
                    ..Params::default()
                },
            )
            .unwrap();
            assert_eq!(s.train.len() + s.val.len() + s.test.len(), 3);
            assert_eq!(s.test.scene_names, vec!["austin"]);
            // 2e9 ns = 2 s, plus anchor 4 × 0.1 s.
            assert!(
                (s.test.timestamp[0] - 2.4).abs() < 1e-9,
                "{}",
                s.test.timestamp[0]
            );
            assert_eq!(&s.test.history_of(0)[4..6], &[0.0, 0.0]);
            assert_eq!(&s.test.future_of(0)[6..8], &[4.0, 0.0]);
            let sk: HashMap<_, _> = s.info.skipped.iter().cloned().collect();
            assert_eq!(
                sk["tracks not covering the 7-step window (history + future)"],
                1
            );
        }
        // A focal track that is not full length: skipped and counted; the split is
        // then empty, which is an error naming the rule.
        let d = tempfile::tempdir().unwrap();
        write(
            &d.path().join("a.parquet"),
            &[("f", 3, 3, 9, 0.0), ("s", 2, 0, 9, 1.0)],
            "f",
            true,
            None,
        );
        let e = load(d.path(), Params::default()).unwrap_err().to_string();
        assert!(e.contains("train split is empty"), "{e}");
        let s = load(
            d.path(),
            Params {
                agents: Agents::Scored,
                split: Split::Time(Fractions {
                    train: 1.0,
                    val: 0.0,
                    test: 0.0,
                }),
                ..Params::default()
            },
        );
        assert!(s
            .unwrap_err()
            .to_string()
            .contains("validation split is empty"));
    }

    #[test]
    fn sliding_windows() {
        let d = tempfile::tempdir().unwrap();
        write(
            &d.path().join("a.parquet"),
            &[("f", 3, 0, 9, 0.0), ("s", 2, 0, 9, 1.0)],
            "f",
            false,
            None,
        );
        // 10 timesteps, window 7, stride 1: starts 0..=3, focal only.
        let s = load(
            d.path(),
            Params {
                stride: 1,
                split: Split::Time(Fractions {
                    train: 0.5,
                    val: 0.25,
                    test: 0.25,
                }),
                ..Params::default()
            },
        )
        .unwrap();
        assert_eq!((s.train.len(), s.val.len(), s.test.len()), (2, 1, 1));
        assert!(s.val.timestamp[0] < s.test.timestamp[0]);
        assert!(s.test.neighbours.as_ref().unwrap().mask[0]);
    }

    #[test]
    fn bad_files_name_file_row_and_reason() {
        let d = tempfile::tempdir().unwrap();
        write(
            &d.path().join("a.parquet"),
            &[("f", 3, 0, 9, 0.0)],
            "f",
            false,
            Some(3),
        );
        let e = load(d.path(), Params::default()).unwrap_err();
        assert!(e.is_bad_input());
        assert!(
            e.to_string()
                .contains("a.parquet:row 4: position_x is NaN or infinite"),
            "{e}"
        );
        // Truncated file.
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.parquet");
        write(&p, &[("f", 3, 0, 9, 0.0)], "f", false, None);
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        let e = load(d.path(), Params::default()).unwrap_err().to_string();
        assert!(e.contains("a.parquet: not a readable parquet file"), "{e}");
        // Not parquet at all.
        std::fs::write(&p, b"hello").unwrap();
        let e = load(d.path(), Params::default()).unwrap_err().to_string();
        assert!(e.contains("not a readable parquet file"), "{e}");
        // Empty directory.
        let d = tempfile::tempdir().unwrap();
        let e = load(d.path(), Params::default()).unwrap_err().to_string();
        assert!(e.contains("no *.parquet files"), "{e}");
    }

    #[test]
    fn missing_column_is_named() {
        let d = tempfile::tempdir().unwrap();
        let schema =
            Arc::new(parse_message_type("message s { REQUIRED INT64 timestep; }").unwrap());
        let f = std::fs::File::create(d.path().join("b.parquet")).unwrap();
        let mut w =
            SerializedFileWriter::new(f, schema, Arc::new(WriterProperties::builder().build()))
                .unwrap();
        let mut g = w.next_row_group().unwrap();
        let mut c = g.next_column().unwrap().unwrap();
        c.typed::<Int64Type>()
            .write_batch(&[1], None, None)
            .unwrap();
        c.close().unwrap();
        g.close().unwrap();
        w.close().unwrap();
        let e = load(d.path(), Params::default()).unwrap_err().to_string();
        assert!(e.contains("b.parquet: missing column `track_id`"), "{e}");
    }
}
