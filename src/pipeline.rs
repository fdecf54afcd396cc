//! The pipeline of SPEC §3 (paper Algorithms 1 and 2), composed from plugins.
//!
//! Cells are grouped by [`CellConfig::inference_key`]: each group loads its data,
//! trains once, predicts the validation and test streams once (batched), computes
//! sigma (step by step only for causal online estimators), and then every calibrator
//! cell of the group runs over the scalar score stream: validation pass to initialise,
//! then the test stream in order, reading q_{t-1} before observing s_t.
use crate::config::{Cell, CellConfig, Experiment};
use crate::metrics::{self, Metrics, StepAccuracy};
use crate::progress::Progress;
use cuqds_contract::{
    BaseModel, DatasetInfo, Estimator, PluginError, Predictions, Problems, Sigmas, Splits, Stage,
    Trajectories,
};
use cuqds_plugins::{CALIBRATORS, DATASETS, ESTIMATORS, MODELS, SCORES};
use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::sync::Mutex;
use std::time::Instant;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{0}")]
    Config(Problems),
    #[error("{0}")]
    Plugin(#[from] PluginError),
    #[error("{0}")]
    Output(#[from] crate::output::OutputError),
    #[error("training: {0}")]
    Train(#[from] crate::train::TrainError),
}

impl RunError {
    /// 2 for bad configuration or input data, 1 for failures at run time.
    pub fn exit_code(&self) -> u8 {
        match self {
            RunError::Config(_) => 2,
            RunError::Plugin(e) if e.is_bad_input() => 2,
            RunError::Train(crate::train::TrainError::Plugin(e)) if e.is_bad_input() => 2,
            RunError::Train(crate::train::TrainError::NoCuda) => 2,
            _ => 1,
        }
    }
}

/// What the test stream of one calibrator cell produced.
pub struct CellResult {
    pub cell: Cell,
    pub metrics: Metrics,
    /// Calibrator wall time per test step, nanoseconds (not part of `summary.json`,
    /// which must be reproducible byte for byte).
    pub ns_per_step: Option<f64>,
    pub info: Arc<DatasetInfo>,
}

/// Per-step columns shared by every cell of an inference group.
struct Stream {
    data: Trajectories,
    preds: Predictions,
    sigma: Option<Sigmas>,
}

/// Everything computed once per inference group.
struct Group {
    info: Arc<DatasetInfo>,
    val: Stream,
    test: Stream,
    /// `[N_test, J]` squared top-mode residuals.
    sq_res: Vec<f64>,
}

/// Receives each finished cell so that outputs are written as soon as they exist, and
/// knows which cells are already complete (for `--resume`). Shared by worker threads.
pub trait CellSink: Sync {
    fn cell_done(&self, result: &CellResult, steps: StepColumns) -> Result<(), RunError>;
    /// The stored result of a cell that is already complete, if any.
    fn completed(&self, _cell: &Cell) -> Option<CellResult> {
        None
    }
}

/// Per-step output of one cell (SPEC §8 `steps.parquet`).
pub struct StepColumns<'a> {
    pub data: &'a Trajectories,
    pub sigma: Option<&'a Sigmas>,
    pub thresholds: Option<&'a [f64]>,
    pub scores: Option<&'a [f64]>,
    pub accuracy: &'a StepAccuracy,
}

fn build<T: ?Sized>(
    reg: &cuqds_contract::Registry<T>,
    spec: &cuqds_contract::PluginSpec,
    key: &str,
    cfg: &CellConfig,
    base: &Path,
) -> Result<Box<T>, RunError> {
    reg.build(spec, &cfg.build_ctx(key, base))
        .map_err(RunError::Config)
}

fn bad_output(plugin: &str, what: String) -> RunError {
    RunError::Plugin(PluginError::runtime(format!(
        "{plugin} returned invalid output: {what}"
    )))
}

fn predict(
    model: &dyn BaseModel,
    name: &str,
    data: &Trajectories,
) -> Result<Predictions, RunError> {
    let p = model.predict(data)?;
    p.validate(data.len()).map_err(|e| bad_output(name, e))?;
    if p.pred_len != data.pred_len {
        return Err(bad_output(
            name,
            format!(
                "{} future steps, the data have {}",
                p.pred_len, data.pred_len
            ),
        ));
    }
    Ok(p)
}

fn check_sigma(s: &Sigmas, n: usize, j: usize, name: &str) -> Result<(), RunError> {
    if s.per_sample != 1 && s.per_sample != j {
        return Err(bad_output(
            name,
            format!("{} sigmas per sample, expected 1 or {j}", s.per_sample),
        ));
    }
    if s.values.len() != n * s.per_sample {
        return Err(bad_output(
            name,
            format!("{} sigma values for {n} samples", s.values.len()),
        ));
    }
    if let Some(v) = s.values.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
        return Err(bad_output(
            name,
            format!("sigma {v} (sigma must be finite and > 0)"),
        ));
    }
    Ok(())
}

/// Residual y − f(x) of the top mode of sample i, `J × 2`.
fn residual(data: &Trajectories, preds: &Predictions, i: usize) -> Vec<f64> {
    let m = preds.mode(i, preds.top_mode(i));
    data.future_of(i)
        .iter()
        .zip(m)
        .map(|(y, f)| y - f)
        .collect()
}

/// Sigma of both streams: batched, or causal step by step for online estimators.
fn sigmas(
    est: &mut dyn Estimator,
    name: &str,
    val: &Stream,
    test: &Stream,
) -> Result<(Option<Sigmas>, Option<Sigmas>), RunError> {
    let j = val.data.pred_len;
    let (sv, st) = if let Some(online) = est.online() {
        let mut out = Vec::new();
        for (stage, s) in [(Stage::Validation, val), (Stage::Test, test)] {
            online.begin_stream(stage);
            let mut sig = Sigmas::default();
            for i in 0..s.data.len() {
                let v = online.next_sigma();
                if sig.per_sample == 0 {
                    sig.per_sample = v.len();
                }
                if v.len() != sig.per_sample {
                    return Err(bad_output(
                        name,
                        "a varying number of sigmas per step".into(),
                    ));
                }
                sig.values.extend(v);
                online.observe(&residual(&s.data, &s.preds, i));
            }
            out.push(Some(sig));
        }
        (out[0].take(), out[1].take())
    } else {
        (
            est.sigma(&val.data, &val.preds)?,
            est.sigma(&test.data, &test.preds)?,
        )
    };
    for (s, stream) in [(&sv, val), (&st, test)] {
        if let Some(s) = s {
            check_sigma(s, stream.data.len(), j, name)?;
        }
    }
    Ok((sv, st))
}

fn scores(score: &dyn cuqds_contract::Score, s: &Stream, sigma: &Sigmas) -> Vec<f64> {
    use rayon::prelude::*;
    (0..s.data.len())
        .into_par_iter()
        .map(|i| {
            score.score(
                s.preds.mode(i, s.preds.top_mode(i)),
                s.data.future_of(i),
                sigma.of(i),
            )
        })
        .collect()
}

/// How the training stage treats checkpoints and where it writes its logs.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Checkpoint cache (none by default: library callers and tests opt in).
    pub cache: crate::train::CacheOptions,
    /// The run directory: per-training logs go to `<run_dir>/training/<first cell>/`.
    pub run_dir: Option<std::path::PathBuf>,
}

/// Cells grouped by [`CellConfig::inference_key`], groups in order of first appearance:
/// one training and one inference pass per group.
pub fn groups(cells: &[Cell]) -> Vec<Vec<&Cell>> {
    let mut keys: Vec<String> = Vec::new();
    let mut out: Vec<Vec<&Cell>> = Vec::new();
    for c in cells {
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

/// Run every cell of an experiment, handing each finished cell to `sink`. Cells the
/// sink reports as already complete (`--resume`) are not recomputed; a group whose
/// cells are all complete is skipped entirely. Up to `jobs` groups run at once, each
/// on its own thread with its own tensors; results come back in cell order.
pub fn run(
    exp: &Experiment,
    progress: &Progress,
    sink: &dyn CellSink,
    jobs: usize,
    opts: &RunOptions,
) -> Result<Vec<CellResult>, RunError> {
    let groups = groups(&exp.cells);
    let data_cache: Mutex<HashMap<String, (Arc<Splits>, String)>> = Mutex::new(HashMap::new());
    let cells_bar = progress.bar(exp.cells.len() as u64, "cells");
    let next = AtomicUsize::new(0);
    let outcome: Mutex<Vec<Result<Vec<CellResult>, RunError>>> = Mutex::new(Vec::new());
    let worker = || loop {
        let gi = next.fetch_add(1, Ordering::SeqCst);
        let Some(cells) = groups.get(gi) else { break };
        let failed = outcome
            .lock()
            .map(|o| o.iter().any(Result::is_err))
            .unwrap_or(true);
        if failed {
            break;
        }
        let mut done = Vec::new();
        let mut pending = Vec::new();
        for &c in cells {
            match sink.completed(c) {
                Some(r) => {
                    done.push(r);
                    cells_bar.inc(1);
                }
                None => pending.push(c),
            }
        }
        let r = if pending.is_empty() {
            Ok(done)
        } else {
            run_group(
                exp,
                gi,
                groups.len(),
                &pending,
                &data_cache,
                progress,
                sink,
                &cells_bar,
                opts,
            )
            .map(|mut r| {
                r.extend(done);
                r
            })
        };
        if let Ok(mut o) = outcome.lock() {
            o.push(r);
        }
    };
    std::thread::scope(|s| {
        for _ in 1..jobs.max(1).min(groups.len().max(1)) {
            s.spawn(worker);
        }
        worker();
    });
    cells_bar.finish();
    let mut results = Vec::new();
    for r in outcome.into_inner().unwrap_or_default() {
        results.extend(r?);
    }
    results.sort_by(|a, b| a.cell.id.cmp(&b.cell.id));
    Ok(results)
}

#[allow(clippy::too_many_arguments)]
fn run_group(
    exp: &Experiment,
    gi: usize,
    ngroups: usize,
    cells: &[&Cell],
    data_cache: &Mutex<HashMap<String, (Arc<Splits>, String)>>,
    progress: &Progress,
    sink: &dyn CellSink,
    cells_bar: &indicatif::ProgressBar,
    opts: &RunOptions,
) -> Result<Vec<CellResult>, RunError> {
    let base = exp.base_dir.as_path();
    let mut results = Vec::new();
    let cfg = &cells[0].config;
    let tag = format!("[group {}/{}]", gi + 1, ngroups);

    let data_key = serde_json::json!({"seed": cfg.seed, "dataset": cfg.dataset}).to_string();
    let cached = data_cache
        .lock()
        .ok()
        .and_then(|c| c.get(&data_key).cloned());
    let (splits, described) = match cached {
        Some(s) => s,
        None => {
            let sp = progress.spinner(format!("{tag} loading dataset {}", cfg.dataset.name));
            let ds = build(&DATASETS, &cfg.dataset, "dataset", cfg, base)?;
            let s = Arc::new(ds.load()?);
            for (name, split) in [
                ("train", &s.train),
                ("validation", &s.val),
                ("test", &s.test),
            ] {
                if split.is_empty() {
                    return Err(PluginError::input(
                        &cfg.dataset.name,
                        None,
                        format!("the {name} split is empty"),
                    )
                    .into());
                }
                split.validate().map_err(|e| {
                    bad_output(&format!("dataset {} ({name} split)", cfg.dataset.name), e)
                })?;
            }
            sp.finish();
            let d = ds.describe();
            if let Ok(mut c) = data_cache.lock() {
                c.insert(data_key, (s.clone(), d.clone()));
            }
            (s, d)
        }
    };

    // Training stage (SPEC §3 step 1): gradient-trained models go through the
    // trainer (joint loss with the estimator's hook, checkpoint cache); others fit.
    let mut model = build(&MODELS, &cfg.model, "model", cfg, base)?;
    let mut est = build(&ESTIMATORS, &cfg.estimator, "estimator", cfg, base)?;
    if let Some(tm) = model.trainable() {
        progress.note(format!("{tag} training {}", cfg.model.name));
        let trainer = crate::train::Trainer {
            cfg: &cfg.train,
            seed: cfg.seed,
            dataset: &described,
            model_spec: &cfg.model,
            estimator_spec: &cfg.estimator,
            cache: &opts.cache,
            progress,
            tag: &tag,
        };
        let report = trainer.run(tm, est.joint(), &splits.train, &splits.val)?;
        if !report.cached && report.epochs.is_empty() {
            progress.note(format!(
                "{tag} {} needs no gradient training (frozen or fitted in closed form; \
                 prepared in {:.1}s)",
                cfg.model.name, report.prepare_seconds
            ));
        } else if !report.cached {
            progress.note(format!(
                "{tag} trained {} ({} model + {} estimator parameters) in {:.1}s, {:.0} samples/s",
                cfg.model.name,
                report.model_parameters,
                report.estimator_parameters,
                report.seconds,
                report.samples_per_second
            ));
        }
        if let Some(dir) = &opts.run_dir {
            let ids: Vec<String> = cells.iter().map(|c| c.id.clone()).collect();
            crate::train::write_run_log(&dir.join("training").join(&cells[0].id), &report, &ids)?;
        }
    } else {
        let sp = progress.spinner(format!("{tag} fitting {}", cfg.model.name));
        model.fit(&splits.train, &splits.val)?;
        sp.finish();
    }
    let sp = progress.spinner(format!("{tag} fitting estimator {}", cfg.estimator.name));
    est.fit(&splits.train, model.as_ref())?;
    sp.finish();

    let sp = progress.spinner(format!("{tag} inference on validation and test streams"));
    let mname = format!("model {}", cfg.model.name);
    let mut val = Stream {
        preds: predict(model.as_ref(), &mname, &splits.val)?,
        data: splits.val.clone(),
        sigma: None,
    };
    let mut test = Stream {
        preds: predict(model.as_ref(), &mname, &splits.test)?,
        data: splits.test.clone(),
        sigma: None,
    };
    let (sv, st) = sigmas(
        est.as_mut(),
        &format!("estimator {}", cfg.estimator.name),
        &val,
        &test,
    )?;
    val.sigma = sv;
    test.sigma = st;
    let sq_res = metrics::top_mode_sq_residuals(&test.data, &test.preds);
    sp.finish();
    let group = Group {
        info: Arc::new(splits.info.clone()),
        val,
        test,
        sq_res,
    };

    let mut acc_cache: Vec<(Vec<usize>, StepAccuracy)> = Vec::new();
    let mut score_cache: Vec<(cuqds_contract::PluginSpec, Vec<f64>, Vec<f64>)> = Vec::new();
    for cell in cells {
        let c = &cell.config;
        if !acc_cache.iter().any(|(k, _)| *k == c.metrics.ks) {
            acc_cache.push((
                c.metrics.ks.clone(),
                metrics::accuracy(&group.test.data, &group.test.preds, &c.metrics.ks),
            ));
        }
        let acc = &acc_cache
            .iter()
            .find(|(k, _)| *k == c.metrics.ks)
            .unwrap()
            .1;
        let mut m = metrics::accuracy_metrics(acc, c.metrics.miss_threshold);
        let (mut ns, mut thresholds, mut test_scores) = (None, None, None);
        if let (Some(sval), Some(stest)) = (&group.val.sigma, &group.test.sigma) {
            if !score_cache.iter().any(|(s, _, _)| *s == c.score) {
                let score = build(&SCORES, &c.score, "score", c, base)?;
                score_cache.push((
                    c.score.clone(),
                    scores(score.as_ref(), &group.val, sval),
                    scores(score.as_ref(), &group.test, stest),
                ));
            }
            let (_, vs, ts) = score_cache.iter().find(|(s, _, _)| *s == c.score).unwrap();
            let mut cal = build(&CALIBRATORS, &c.calibrator, "calibrator", c, base)?;
            let mut q = Vec::with_capacity(vs.len().max(ts.len()));
            cal.run(vs, &mut q);
            cal.start_test();
            q.clear();
            let t0 = Instant::now();
            cal.run(ts, &mut q);
            ns = Some(t0.elapsed().as_nanos() as f64 / ts.len().max(1) as f64);
            if let Some(bad) = q.iter().position(|v| v.is_nan()) {
                return Err(bad_output(
                    &format!("calibrator {}", c.calibrator.name),
                    format!("a NaN threshold at test step {bad}"),
                ));
            }
            m.extend(metrics::calibration_metrics(&metrics::CalibrationInput {
                alpha: c.alpha,
                scores: ts,
                thresholds: &q,
                sigma: stest,
                sq_res: &group.sq_res,
                pred_len: group.test.data.pred_len,
                change_points: &group.info.change_points,
            }));
            thresholds = Some(q);
            test_scores = Some(ts.as_slice());
        }
        let result = CellResult {
            cell: (*cell).clone(),
            metrics: m,
            ns_per_step: ns,
            info: group.info.clone(),
        };
        sink.cell_done(
            &result,
            StepColumns {
                data: &group.test.data,
                sigma: group.test.sigma.as_ref(),
                thresholds: thresholds.as_deref(),
                scores: test_scores,
                accuracy: acc,
            },
        )?;
        results.push(result);
        cells_bar.inc(1);
    }
    Ok(results)
}
