//! The pipeline of SPEC §3 (paper Algorithms 1 and 2) in five stages.
//!
//! ```text
//!            Experiment::groups(): cells that share a training and an inference pass
//!                                        │  (one group per worker at a time; groups that
//!                                        │  share a checkpoint never at the same time:
//!                                        │  `schedule`, Backend::checkpoint_key)
//!  load ──── Arc<Splits> of (seed, dataset), loaded once per process (a second group
//!            waits for the first load), shared across groups, never copied
//!  fit ───── model + estimator built once per group; trained jointly (w1·L1 + w2·L2)
//!            through the trainer, or fitted; then the estimator's post-hoc fit
//!            (by the libtorch [`Backend`] of `cuqds-engine`)
//!  infer ─── predictions of the validation and test streams (batched), sigma
//!            (batched, or causal step by step for online estimators)
//!  for each cell of the group:
//!  calibrate  scores of the cell's score (cached per score), then the calibrator over
//!            the validation stream and the test stream, reading q_{t-1} before s_t
//!  record ── metrics (SPEC §7) → CellResult, per-step columns → the CellSink
//! ```
//!
//! [`calibrate()`] is also what `cuqds calibrate` runs on an external score stream, so
//! the two paths share the NaN guard and the timing.
pub mod calibrate;
pub mod fit;
pub mod gallery;
mod infer;
pub mod interrupt;
pub mod load;
mod record;
mod schedule;

pub use calibrate::{calibrate, Calibration};
pub use fit::{Backend, Fitted};
pub use load::Loaded;
pub use record::{CellResult, StepColumns};

use crate::config::{Cell, CellConfig, Experiment};
use crate::error::Result;
use crate::progress::Progress;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// Receives each finished cell so that outputs are written as soon as they exist, and
/// knows which cells are already complete (for `--resume`). Shared by worker threads.
pub trait CellSink: Sync {
    fn cell_done(&self, result: &CellResult, steps: StepColumns) -> Result<()>;
    /// The stored result of a cell that is already complete, if any.
    fn completed(&self, _cell: &Cell) -> Result<Option<CellResult>> {
        Ok(None)
    }
}

/// Where checkpoints live and whether a cached one may be used.
#[derive(Debug, Clone, Default)]
pub struct CacheOptions {
    /// Root of the cache (`None`: no caching, always train and keep nothing).
    pub dir: Option<PathBuf>,
    /// Train even when a checkpoint exists (it is then overwritten).
    pub retrain: bool,
}

/// The checkpoint cache of a run directory: `<out>/../.cache` (for the default
/// `results/<name>` that is `results/.cache`, shared by every experiment).
pub fn default_cache_dir(out: &Path) -> PathBuf {
    match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.join(".cache"),
        _ => PathBuf::from(".cache"),
    }
}

/// How the training stage treats checkpoints and where it writes its logs.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Checkpoint cache (none by default: library callers and tests opt in).
    pub cache: CacheOptions,
    /// The run directory: per-training logs go to `<run_dir>/training/<first cell>/`.
    pub run_dir: Option<PathBuf>,
}

/// What every stage of one group sees: the group's pending cells (all share the
/// inference key, so the first cell's configuration stands for the group's training).
pub struct GroupCtx<'a> {
    pub exp: &'a Experiment,
    pub cells: Vec<&'a Cell>,
    /// Prefix of progress lines, e.g. `[group 2/5]`.
    pub tag: String,
    pub progress: &'a Progress,
    pub opts: &'a RunOptions,
}

impl GroupCtx<'_> {
    /// The configuration that determines the group's data, training and inference.
    pub fn config(&self) -> &CellConfig {
        &self.cells[0].config
    }
    /// Relative paths in plugin parameters resolve against the config file's directory.
    pub fn base_dir(&self) -> &Path {
        &self.exp.base_dir
    }

    /// The `family` plugin `spec` of a cell of this group: the instance the config check
    /// built and kept ([`crate::config::Built`]), or, for a second use of the same
    /// specification, a new one from `build`.
    pub fn plugin<T: 'static>(
        &self,
        family: &'static str,
        spec: &cuqds_contract::PluginSpec,
        cell: &CellConfig,
        build: impl FnOnce(
            &cuqds_contract::PluginSpec,
            &cuqds_contract::BuildCtx,
        ) -> std::result::Result<T, cuqds_contract::Problems>,
    ) -> Result<T> {
        let ctx = cell.build_ctx(family, self.base_dir());
        self.exp
            .plugins
            .take(family, spec, &ctx, || build(spec, &ctx))
            .map_err(crate::Error::Problems)
    }
}

/// Run every cell of an experiment, handing each finished cell to `sink`. Cells the
/// sink reports as already complete (`--resume`) are not recomputed; a group whose
/// cells are all complete is skipped entirely. Up to `jobs` groups run at once, each
/// on its own thread with its own tensors; results come back in cell order. Groups
/// that share a checkpoint ([`Backend::checkpoint_key`]) never run at the same time:
/// a worker passes over a group whose checkpoint another worker is training and takes
/// the next one, so the checkpoint is trained once and the later groups load it.
pub fn run(
    exp: &Experiment,
    backend: &dyn Backend,
    progress: &Progress,
    sink: &dyn CellSink,
    jobs: usize,
    opts: &RunOptions,
) -> Result<Vec<CellResult>> {
    let groups = exp.groups();
    // Without a cache directory nothing is saved, so nothing can be shared.
    let keys = match opts.cache.dir {
        Some(_) => checkpoint_keys(exp, backend),
        None => vec![None; groups.len()],
    };
    let runner = Runner {
        exp,
        backend,
        queue: schedule::Queue::new(keys),
        groups,
        data: load::DataCache::default(),
        progress,
        sink,
        bar: progress.bar(exp.cells.len() as u64, "cells"),
        opts,
    };
    let outcome: Mutex<Vec<Result<Vec<CellResult>>>> = Mutex::new(Vec::new());
    let worker = || {
        while let Some((gi, trained)) = runner.queue.take() {
            let r = interrupt::check().and_then(|()| runner.group(gi, trained));
            runner.queue.done(gi, r.is_ok());
            if let Ok(mut o) = outcome.lock() {
                o.push(r);
            }
        }
    };
    std::thread::scope(|s| {
        for _ in 1..jobs.clamp(1, runner.groups.len().max(1)) {
            s.spawn(worker);
        }
        worker();
    });
    runner.bar.finish();
    let mut results = Vec::new();
    for r in outcome.into_inner().unwrap_or_default() {
        results.extend(r?);
    }
    results.sort_by(|a, b| a.cell.id.cmp(&b.cell.id));
    Ok(results)
}

/// The checkpoint cache key of each group of [`Experiment::groups`]
/// ([`Backend::checkpoint_key`]); groups with one key share one training.
pub fn checkpoint_keys(exp: &Experiment, backend: &dyn Backend) -> Vec<Option<String>> {
    exp.groups()
        .iter()
        .map(|g| backend.checkpoint_key(exp, g))
        .collect()
}

/// What the worker threads share.
struct Runner<'a> {
    exp: &'a Experiment,
    backend: &'a dyn Backend,
    groups: Vec<Vec<&'a Cell>>,
    queue: schedule::Queue,
    data: load::DataCache,
    progress: &'a Progress,
    sink: &'a dyn CellSink,
    bar: indicatif::ProgressBar,
    opts: &'a RunOptions,
}

impl Runner<'_> {
    /// Group `gi` through the stages; cells the sink already holds are taken from it.
    /// `trained`: an earlier group of this run trained its checkpoint, which it then
    /// loads even with `--retrain`.
    fn group(&self, gi: usize, trained: bool) -> Result<Vec<CellResult>> {
        let mut results = Vec::new();
        let mut pending = Vec::new();
        for &c in &self.groups[gi] {
            match self.sink.completed(c)? {
                Some(r) => {
                    results.push(r);
                    self.bar.inc(1);
                }
                None => pending.push(c),
            }
        }
        if pending.is_empty() {
            return Ok(results);
        }
        let reuse;
        let mut opts = self.opts;
        if trained && opts.cache.retrain {
            let mut o = opts.clone();
            o.cache.retrain = false;
            reuse = o;
            opts = &reuse;
        }
        let ctx = GroupCtx {
            exp: self.exp,
            cells: pending,
            tag: format!("[group {}/{}]", gi + 1, self.groups.len()),
            progress: self.progress,
            opts,
        };
        let loaded = load::load(&ctx, &self.data)?;
        let fitted = self.backend.fit(&ctx, &loaded)?;
        let inference = infer::infer(&ctx, fitted, &loaded)?;
        results.extend(record::record(&ctx, &inference, self.sink, &self.bar)?);
        Ok(results)
    }
}

/// Shard `i` of `n` (1-based) of an experiment: the cells of every training group `g`
/// with `c mod n = i − 1`, where `c` is the first group with `g`'s checkpoint
/// (`checkpoints`, [`checkpoint_keys`]; `g` itself for a group without one), so that
/// groups sharing a checkpoint land in one shard: shards never train the same model,
/// and together hold every cell once. Without shared checkpoints `c = g`.
pub fn shard(exp: &Experiment, checkpoints: &[Option<String>], i: usize, n: usize) -> Experiment {
    let class = |g: usize| {
        checkpoints
            .get(g)
            .and_then(Option::as_ref)
            .and_then(|k| checkpoints.iter().position(|c| c.as_ref() == Some(k)))
            .unwrap_or(g)
    };
    let keep: std::collections::HashSet<&str> = exp
        .groups()
        .into_iter()
        .enumerate()
        .filter(|(g, _)| n > 0 && class(*g) % n == i.wrapping_sub(1))
        .flat_map(|(_, cells)| cells.into_iter().map(|c| c.id.as_str()))
        .collect();
    let mut part = exp.clone();
    part.cells.retain(|c| keep.contains(c.id.as_str()));
    part
}
