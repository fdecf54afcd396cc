//! Stage `fit` (SPEC §3 step 1): the group's model and estimator, each built once,
//! then trained. Gradient-trained models go through the trainer (joint loss with the
//! estimator's hook, checkpoint cache, per-training logs in the run directory); other
//! models `fit`. The estimator's own post-hoc fit follows, on the trained model, or is
//! restored from the cache of fits (`fit_cache.rs`); both are then handed to the core
//! pipeline as plain `dyn BaseModel` / `dyn Estimator`, the model behind [`Checked`],
//! which checks every prediction it returns.
use crate::fit_cache::{probe_digest, weights_digest, FitCache};
use crate::train::{TrainReport, Trainer};
use cuqds::pipeline::{Fitted, GroupCtx, Loaded};
use cuqds::Result;
use cuqds_contract::{BaseModel, PluginResult, Predictions, Trajectories};
use cuqds_contract_torch::train::check_predictions;
use cuqds_contract_torch::{TorchEstimator, TorchModel};
use cuqds_plugins_torch::{ESTIMATORS, MODELS};

/// A fitted model whose predictions are checked before anyone uses them: K =
/// `modes()` modes of J steps for every sample, finite coordinates, finite
/// non-negative probabilities (`check_predictions`). Gradient-trained models also
/// check every batch (`TrainableModel::predict_batched`); this covers every model,
/// also those that predict without tensors. An error names the model and the stage.
pub struct Checked {
    name: String,
    inner: Box<dyn TorchModel>,
}

impl Checked {
    pub fn new(name: impl Into<String>, inner: Box<dyn TorchModel>) -> Self {
        Self {
            name: name.into(),
            inner,
        }
    }
}

impl BaseModel for Checked {
    fn modes(&self) -> usize {
        self.inner.modes()
    }
    fn predict(&self, data: &Trajectories) -> PluginResult<Predictions> {
        let p = self.inner.predict(data)?;
        let (n, k, j) = (data.len(), self.inner.modes(), data.pred_len);
        check_predictions(&self.name, "inference", &p, n, k, j)?;
        Ok(p)
    }
    fn fit(&mut self, train: &Trajectories, val: &Trajectories) -> PluginResult<()> {
        self.inner.fit(train, val)
    }
}

pub fn fit(ctx: &GroupCtx, data: &Loaded) -> Result<Fitted> {
    let cfg = ctx.config();
    let mut model = ctx.plugin("model", &cfg.model, cfg, |s, c| MODELS.build(s, c))?;
    let mut estimator = ctx.plugin("estimator", &cfg.estimator, cfg, |s, c| {
        ESTIMATORS.build(s, c)
    })?;
    if model.trainable().is_some() {
        train(ctx, data, model.as_mut(), estimator.as_mut())?;
    } else {
        let sp = ctx
            .progress
            .spinner(format!("{} fitting {}", ctx.tag, cfg.model.name));
        model.fit(&data.splits.train, &data.splits.val)?;
        sp.finish();
    }
    let weights = weights_digest(model.as_mut(), estimator.as_mut());
    let model = Checked::new(&cfg.model.name, model);
    let probe = probe_digest(&model, &data.splits.train);
    let cache = FitCache::new(ctx, data, weights.as_deref(), probe.as_deref());
    let _lock = cache.lock(|holder| {
        let who = holder.map_or("another group".into(), |h| h.to_string());
        ctx.progress.note(format!(
            "{} waiting for {who}, which fits the same estimator {}",
            ctx.tag, cfg.estimator.name
        ));
    })?;
    if !restore_fit(ctx, &cache, data, estimator.as_mut())? {
        let sp = ctx.progress.spinner(format!(
            "{} fitting estimator {}",
            ctx.tag, cfg.estimator.name
        ));
        estimator.fit(&data.splits.train, &data.splits.val, &model)?;
        sp.finish();
        cache.save(estimator.as_ref())?;
    }
    report_fit(ctx, estimator.as_ref())?;
    Ok(Fitted {
        model: Box::new(model),
        estimator,
    })
}

/// Gradient training (or a cache hit) of a trainable model with the estimator's
/// joint hook; the report goes to `<run_dir>/training/<first cell>/`.
fn train(
    ctx: &GroupCtx,
    data: &Loaded,
    model: &mut dyn TorchModel,
    estimator: &mut dyn TorchEstimator,
) -> Result<()> {
    let cfg = ctx.config();
    let Some(tm) = model.trainable() else {
        return Ok(());
    };
    ctx.progress
        .note(format!("{} training {}", ctx.tag, cfg.model.name));
    let trainer = Trainer {
        cfg: &cfg.train,
        seed: cfg.seed,
        dataset: &data.described,
        model_spec: &cfg.model,
        estimator_spec: &cfg.estimator,
        cache: &ctx.opts.cache,
        progress: ctx.progress,
        tag: &ctx.tag,
    };
    let report = trainer.run(tm, estimator.joint(), &data.splits.train, &data.splits.val)?;
    note_training(ctx, &report);
    if let Some(dir) = &ctx.opts.run_dir {
        let ids: Vec<String> = ctx.cells.iter().map(|c| c.id.clone()).collect();
        let dir = dir.join("training").join(&ctx.cells[0].id);
        crate::train::write_run_log(&dir, &report, &ids)?;
    }
    Ok(())
}

/// Restore the estimator's fit from the cache when an entry exists; `false`: it must
/// be fitted. A damaged entry, or a state the estimator does not accept, is reported
/// in one line and fitted over.
fn restore_fit(
    ctx: &GroupCtx,
    cache: &FitCache,
    data: &Loaded,
    estimator: &mut dyn TorchEstimator,
) -> Result<bool> {
    let dir = cache.entry().map(|d| d.display().to_string());
    let dir = dir.unwrap_or_default();
    let name = &ctx.config().estimator.name;
    let restored = match cache.load() {
        Ok(None) => return Ok(false),
        Ok(Some(state)) => estimator
            .restore_fit(&data.splits.train, state)
            .map_err(cuqds::Error::from),
        Err(e) => Err(e),
    };
    let note = match &restored {
        Ok(()) => format!("reusing the cached fit of estimator {name} {dir}"),
        Err(e) => format!("ignoring the cached fit {dir} ({e}); fitting {name}"),
    };
    ctx.progress.note(format!("{} {note}", ctx.tag));
    Ok(restored.is_ok())
}

fn note_training(ctx: &GroupCtx, report: &TrainReport) {
    let name = &ctx.config().model.name;
    if report.cached {
        return; // the trainer said which checkpoint it reused
    }
    if report.epochs.is_empty() {
        ctx.progress.note(format!(
            "{} {name} needs no gradient training (frozen or fitted in closed form; \
             prepared in {:.1}s)",
            ctx.tag, report.prepare_seconds
        ));
    } else {
        ctx.progress.note(format!(
            "{} trained {name} ({} model + {} estimator parameters) in {:.1}s, {:.0} samples/s",
            ctx.tag,
            report.model_parameters,
            report.estimator_parameters,
            report.seconds,
            report.samples_per_second
        ));
    }
}

/// The estimator's [`cuqds_contract::Estimator::fit_report`], if it has one: a note on
/// the progress line and `<run_dir>/training/<first cell>/estimator.json`.
fn report_fit(ctx: &GroupCtx, estimator: &dyn TorchEstimator) -> Result<()> {
    let report = estimator.fit_report();
    if report.is_empty() {
        return Ok(());
    }
    let line: Vec<String> = report.iter().map(|(k, v)| format!("{k} {v:.4}")).collect();
    ctx.progress.note(format!(
        "{} {} fitted: {}",
        ctx.tag,
        ctx.config().estimator.name,
        line.join(", ")
    ));
    if let Some(dir) = &ctx.opts.run_dir {
        let dir = dir.join("training").join(&ctx.cells[0].id);
        crate::train::write_estimator_log(&dir, &report)?;
    }
    Ok(())
}
