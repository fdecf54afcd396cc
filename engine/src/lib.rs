//! # cuqds-engine
//!
//! The libtorch side of the harness: the trainer ([`train`]: joint loss, checkpoint
//! cache, early stopping), the fit stage of the pipeline ([`fit`]) over the model and
//! estimator registries of `cuqds-plugins-torch`, and [`TorchBackend`], which hands
//! both to the core pipeline of `cuqds`. Its binary `cuqds-engine` runs every verb;
//! the `cuqds` launcher starts it for `run`, `validate`, `plugins` and `info`.
pub mod fit;
pub mod fit_cache;
pub mod torch;
pub mod train;

use cuqds::config::{Cell, Erased, Experiment, Families};
use cuqds::output::lock::{EntryLock, Holder};
use cuqds::pipeline::{Backend, Fitted, GroupCtx, Loaded};
use cuqds_contract::{BuildCtx, PluginSpec, Problems};
use cuqds_plugins::DATASETS;
use cuqds_plugins_torch::{ESTIMATORS, MODELS};

/// The libtorch backend of the pipeline.
pub struct TorchBackend;

/// Checks build the plugin; the config keeps it (a `Box<dyn TorchModel>`) for the run.
fn check_model(spec: &PluginSpec, ctx: &BuildCtx) -> Result<Erased, Problems> {
    MODELS.build(spec, ctx).map(|m| Box::new(m) as Erased)
}

fn check_estimator(spec: &PluginSpec, ctx: &BuildCtx) -> Result<Erased, Problems> {
    ESTIMATORS.build(spec, ctx).map(|e| Box::new(e) as Erased)
}

/// Checks of every plugin family, for reading config files with models.
pub fn families() -> Families {
    Families {
        model: Some(check_model),
        estimator: Some(check_estimator),
    }
}

/// Read and check an experiment file, models and estimators included.
pub fn load_config(
    path: &std::path::Path,
) -> Result<cuqds::config::Experiment, cuqds::config::ConfigError> {
    cuqds::config::load_with(path, families())
}

/// The cache key (entry name) of the checkpoint that `cell`'s group trains, as
/// [`train::Trainer`] computes it, from plugins built afresh (the config check's
/// instances stay for the run): `None` for a model without gradient training or with
/// `train.cache: false`, or where a plugin does not build (the run then reports it).
fn checkpoint_key(exp: &Experiment, cell: &Cell) -> Option<String> {
    let cfg = &cell.config;
    if !cfg.train.cache {
        return None;
    }
    let ctx = |family| cfg.build_ctx(family, &exp.base_dir);
    let mut model = MODELS.build(&cfg.model, &ctx("model")).ok()?;
    model.trainable()?;
    let mut estimator = ESTIMATORS.build(&cfg.estimator, &ctx("estimator")).ok()?;
    // As in `Trainer::run_as`: the estimator's spec is part of the key only when its
    // joint loss takes part (w2 > 0).
    let trains_l2 = estimator.joint().is_some() && cfg.train.w2 != 0.0;
    let dataset = DATASETS.build(&cfg.dataset, &ctx("dataset")).ok()?;
    let device = train::resolve_device(cfg.train.device).ok()?;
    let json = train::cache_key_json(
        &dataset.describe(),
        &cfg.model,
        trains_l2.then_some(&cfg.estimator),
        &cfg.train,
        device,
        cfg.seed,
        train::code_identity(),
    );
    Some(train::cache_key(&json))
}

/// The lock on the cache entry of the group's checkpoint, `<cache>/<key>.lock`
/// ([`EntryLock`]), when the group trains one that is kept (issue 25): whoever trains
/// an entry holds it from before the trainer looks into the cache until the entry is
/// saved. Taken here, around the fit stage, rather than in the trainer, so that the
/// code identity of the cache (`engine/src/train`, `fit.rs`) and with it every cached
/// checkpoint stays valid. A wait is reported in one progress line.
fn entry_lock(ctx: &GroupCtx) -> cuqds::Result<Option<EntryLock>> {
    let (Some(dir), Some(cell)) = (&ctx.opts.cache.dir, ctx.cells.first()) else {
        return Ok(None);
    };
    let Some(key) = checkpoint_key(ctx.exp, cell) else {
        return Ok(None);
    };
    let waiting = |holder: Option<Holder>| {
        let who = holder.map_or("another training".into(), |h| h.to_string());
        ctx.progress.note(format!(
            "{} waiting for {who}, which trains the same checkpoint {}",
            ctx.tag,
            &key[..12]
        ));
    };
    EntryLock::wait(&dir.join(format!("{key}.lock")), waiting).map(Some)
}

impl Backend for TorchBackend {
    fn families(&self) -> Families {
        families()
    }

    fn set_threads(&self, threads: usize) {
        if threads > 0 {
            tch::set_num_threads(threads as i32);
        }
    }

    fn fit(&self, ctx: &GroupCtx, data: &Loaded) -> cuqds::Result<Fitted> {
        // Held until the group's model is trained and saved: another process (or
        // thread) that needs this checkpoint waits, then loads it.
        let _lock = entry_lock(ctx)?;
        fit::fit(ctx, data)
    }

    fn checkpoint_key(&self, exp: &Experiment, cells: &[&Cell]) -> Option<String> {
        checkpoint_key(exp, cells.first()?)
    }

    fn plugin_listing(&self) -> String {
        let mut out = String::new();
        cuqds::cli::plugins::family(&mut out, &MODELS);
        cuqds::cli::plugins::family(&mut out, &ESTIMATORS);
        out
    }

    fn info(&self) -> String {
        format!(
            "libtorch smoke test: sum(0..=10) = {}\n{}\n\
             code identity of the checkpoint cache: {} ({} files)\n",
            torch::smoke_sum(10),
            torch::cuda_line(),
            train::code_identity(),
            train::code_files()
        )
    }
}

impl From<train::TrainError> for cuqds::Error {
    fn from(e: train::TrainError) -> Self {
        use train::TrainError;
        match e {
            TrainError::Plugin(p) => cuqds::Error::Plugin(p),
            // The hint lives here, not in `train`: its sources are the checkpoint
            // cache's code identity, and a message must not make every entry stale.
            TrainError::NoCuda => match torch::cuda_linked() {
                (true, _) => cuqds::Error::usage(e.to_string()),
                (false, why) => {
                    cuqds::Error::usage(format!("{e} (libtorch_cuda is not linked: {why})"))
                }
            },
            other => cuqds::Error::failed(format!("training: {other}")),
        }
    }
}
