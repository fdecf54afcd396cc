//! The trainer (SPEC §3 step 1): one loop for every gradient-trained base model.
//!
//! Minimises L = w1·L1(theta) + w2·L2(omega, theta) over minibatches, where L1 comes
//! from the model ([`TrainableModel::loss`]) and L2 from the estimator's joint hook
//! ([`JointLoss::loss`], only when the estimator has one and w2 > 0). [`Trainer::run`]
//! composes the parts, each in its own file:
//!
//! * `cache.rs` — [`CheckpointCache`]: after training, the var stores are saved as
//!   safetensors under `<cache>/<key>/` with the per-epoch log; a later run whose
//!   [`cache_key`] is equal loads them instead of training (`--retrain` or
//!   `train.cache: false` forces training). The key hashes the dataset's `describe()`,
//!   the model spec, the estimator spec (only when its joint loss is used), the
//!   training settings (w2 only when L2 is used), the resolved device, the seed and the
//!   crate version.
//! * `optim.rs` — the optimiser set: both parameter sets stepped after every minibatch
//!   with the same settings, after clipping the *global* gradient norm over both; the
//!   learning rate per epoch, `constant`, `cosine` (lr → lr_min) or `step` ([`lr_at`]).
//! * `stopping.rs` — early stopping: after every epoch the same loss on the whole
//!   validation split (no gradients); with `patience > 0` training stops when it no
//!   longer improves and the best epoch's weights are restored.
//!
//! * Order of samples: a fresh permutation per epoch from a ChaCha8 generator seeded by
//!   the run seed; the last partial batch is kept.
//! * Determinism: initial weights come from `with_seed` (see the contract), shuffles
//!   from the seed, models draw no random numbers in `forward`; on the CPU the same
//!   config and seed therefore give identical weights (a test checks this).
//! * Threads: libtorch's intra-op thread pool belongs to the whole process, so the
//!   trainer never sets it (a group training on one thread of `--jobs N` would change
//!   it for every other). The command that owns the process sets it once, before any
//!   training (`cuqds::cli::run::thread_count`, applied by the engine's backend).
mod cache;
mod code;
mod optim;
mod stopping;

pub use cache::{
    cache_key, cache_key_json, default_cache_dir, load_store, save_store, save_tensors, sha256_hex,
    CacheOptions, CheckpointCache,
};
pub use code::{code_files, code_identity};
pub use optim::lr_at;

use cache::device_name;
use cuqds::config::{DeviceChoice, TrainConfig};
use cuqds::progress::Progress;
use cuqds_contract::{PluginError, PluginSpec, Trajectories};
use cuqds_contract_torch::train::{
    check_output, derive_seed, parameter_count, Batch, JointLoss, TrainableModel,
};
use optim::OptimiserSet;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use std::time::Instant;
use stopping::EarlyStopping;
use tch::{Device, Tensor};

/// Bump when the checkpoint layout or the training loop changes meaning, so that old
/// cache entries are not reused. 3: `report.json` records the format and the SHA-256
/// of each tensor file (checked before loading).
const CACHE_FORMAT: u32 = 3;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{0}")]
    Plugin(#[from] PluginError),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("training diverged: the loss is {loss} at epoch {epoch}, batch {batch} (try a smaller train.lr or train.grad_clip)")]
    Diverged {
        epoch: usize,
        batch: usize,
        loss: f64,
    },
    #[error("train.device is `cuda` but libtorch sees no CUDA device")]
    NoCuda,
    /// A cache entry of this training written by other code (see [`code_identity`]).
    #[error(
        "trained by other code (code identity {}, now {})",
        short(was),
        short(now)
    )]
    StaleCode { was: String, now: String },
    #[error("{context}: {source}")]
    Io {
        context: String,
        #[source]
        source: std::io::Error,
    },
}

/// One row of the per-epoch log (JSON writes NaN as `null`; it reads back as NaN).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpochLog {
    pub epoch: usize,
    #[serde(deserialize_with = "nan_or_f64")]
    pub lr: f64,
    #[serde(deserialize_with = "nan_or_f64")]
    pub train_loss: f64,
    #[serde(deserialize_with = "nan_or_f64")]
    pub train_l1: f64,
    /// NaN when no L2 is trained.
    #[serde(deserialize_with = "nan_or_f64")]
    pub train_l2: f64,
    #[serde(deserialize_with = "nan_or_f64")]
    pub val_loss: f64,
    #[serde(deserialize_with = "nan_or_f64")]
    pub val_l1: f64,
    #[serde(deserialize_with = "nan_or_f64")]
    pub val_l2: f64,
    #[serde(deserialize_with = "nan_or_f64")]
    pub seconds: f64,
}

fn nan_or_f64<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    use serde::Deserialize;
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The first 12 hex digits of a code identity (`none` for an entry without one).
fn short(id: &str) -> &str {
    if id.is_empty() {
        "none"
    } else {
        &id[..id.len().min(12)]
    }
}

/// What a training (or a cache hit) produced.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainReport {
    /// Hex SHA-256 of the cache key's training part (the cache entry's name).
    pub key: String,
    /// The identity of the code that trained the weights ([`code_identity`]).
    pub code: String,
    pub cached: bool,
    pub epochs: Vec<EpochLog>,
    /// The epoch whose weights were kept (1-based).
    pub best_epoch: usize,
    pub stopped_early: bool,
    pub device: String,
    /// Parameters stepped by the optimiser (0 for a frozen or closed-form model).
    pub model_parameters: usize,
    pub estimator_parameters: usize,
    pub samples_per_second: f64,
    /// Seconds of gradient training (0 without epochs).
    pub seconds: f64,
    /// Seconds of `TrainableModel::prepare` (normalisation, anchors) plus, without a
    /// cached checkpoint, `TrainableModel::initialise` (e.g. a closed-form fit).
    pub prepare_seconds: f64,
}

/// The device `train.device` names on this machine.
pub fn resolve_device(choice: DeviceChoice) -> Result<Device, TrainError> {
    match choice {
        DeviceChoice::Cpu => Ok(Device::Cpu),
        DeviceChoice::Cuda if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        DeviceChoice::Cuda => Err(TrainError::NoCuda),
        DeviceChoice::Auto => Ok(Device::cuda_if_available()),
    }
}

fn io(context: impl Into<String>) -> impl FnOnce(std::io::Error) -> TrainError {
    let context = context.into();
    move |source| TrainError::Io { context, source }
}

/// A one-element loss as a 0-dimensional tensor (plugins may return `[1]`).
fn scalar(t: Tensor, what: &str) -> Result<Tensor, TrainError> {
    if t.numel() != 1 {
        return Err(PluginError::runtime(format!(
            "{what} must be a scalar, got a tensor of shape {:?}",
            t.size()
        ))
        .into());
    }
    Ok(t.reshape([] as [i64; 0]))
}

struct Losses {
    total: Tensor,
    l1: f64,
    l2: f64,
}

/// How [`batch_loss`] checks the model's output before the loss sees it
/// ([`check_output`]): the shapes on every batch (a mismatch would otherwise panic in
/// libtorch), the values too where `values` (the first training batch, before the
/// first optimisation step).
#[derive(Clone, Copy)]
struct OutputCheck<'a> {
    /// The model's registry name.
    model: &'a str,
    stage: &'static str,
    values: bool,
}

fn batch_loss<'j>(
    model: &dyn TrainableModel,
    joint: Option<&(dyn JointLoss + 'j)>,
    batch: &Batch,
    cfg: &TrainConfig,
    check: OutputCheck,
) -> Result<Losses, TrainError> {
    let train = check.stage == TRAINING;
    let fwd = model.forward(batch, train)?;
    let (b, j) = (batch.len(), batch.pred_len);
    check_output(check.model, check.stage, &fwd, b, None, j, check.values)?;
    let l1 = scalar(model.loss(batch, &fwd)?, "the model's loss L1")?;
    let mut l2v = f64::NAN;
    // Not `+=`: on tensors that is an in-place add, which would modify L1's graph.
    let total = match joint {
        Some(j) => {
            let l2 = scalar(
                j.loss(batch, &fwd.top_mode(), &fwd)?,
                "the estimator's loss L2",
            )?;
            l2v = l2.double_value(&[]);
            &l1 * cfg.w1 + &l2 * cfg.w2
        }
        None => &l1 * cfg.w1,
    };
    Ok(Losses {
        l1: l1.double_value(&[]),
        l2: l2v,
        total,
    })
}

/// The stage names of [`OutputCheck`].
const TRAINING: &str = "training";
const VALIDATION: &str = "validation";

/// Mean losses over a whole split (no gradients), weighted by batch size.
fn evaluate<'j>(
    model: &dyn TrainableModel,
    name: &str,
    joint: Option<&(dyn JointLoss + 'j)>,
    data: &Trajectories,
    cfg: &TrainConfig,
    device: Device,
) -> Result<(f64, f64, f64), TrainError> {
    let idx: Vec<usize> = (0..data.len()).collect();
    let (mut t, mut a, mut b, mut n) = (0.0, 0.0, 0.0, 0usize);
    for chunk in idx.chunks(cfg.batch_size.max(1) * 4) {
        let batch = Batch::from_trajectories(data, chunk, device, true);
        let check = OutputCheck {
            model: name,
            stage: VALIDATION,
            values: false,
        };
        let l = tch::no_grad(|| batch_loss(model, joint, &batch, cfg, check))?;
        let w = chunk.len();
        t += l.total.double_value(&[]) * w as f64;
        a += l.l1 * w as f64;
        b += l.l2 * w as f64;
        n += w;
    }
    let n = n.max(1) as f64;
    Ok((t / n, a / n, b / n))
}

/// The training stage for one model (and optionally its estimator's joint loss).
pub struct Trainer<'a> {
    pub cfg: &'a TrainConfig,
    pub seed: u64,
    /// `Dataset::describe()` of the training data.
    pub dataset: &'a str,
    pub model_spec: &'a PluginSpec,
    pub estimator_spec: &'a PluginSpec,
    pub cache: &'a CacheOptions,
    pub progress: &'a Progress,
    /// Prefix of progress lines, e.g. `[group 1/2]`.
    pub tag: &'a str,
}

impl Trainer<'_> {
    /// Train `model` (and `joint`) or load them from the cache.
    pub fn run(
        &self,
        model: &mut dyn TrainableModel,
        joint: Option<&mut dyn JointLoss>,
        train: &Trajectories,
        val: &Trajectories,
    ) -> Result<TrainReport, TrainError> {
        self.run_as(code_identity(), model, joint, train, val)
    }

    /// [`Trainer::run`] as if the training code had the identity `code` (tests of the
    /// cache use it to stand for an edited model).
    pub fn run_as(
        &self,
        code: &str,
        model: &mut dyn TrainableModel,
        mut joint: Option<&mut dyn JointLoss>,
        train: &Trajectories,
        val: &Trajectories,
    ) -> Result<TrainReport, TrainError> {
        let cfg = self.cfg;
        let device = resolve_device(cfg.device)?;
        let mut prepare_seconds = prepare(model, joint.as_deref_mut(), train, device)?;
        // The hook is prepared (and finished) even with w2 = 0, so that state its
        // estimator derives in `prepare` exists; L2 only takes part with w2 > 0.
        if cfg.w2 == 0.0 {
            if let Some(j) = joint.take() {
                j.finish(false)?;
            }
        }
        let cache = self.checkpoint(joint.is_some(), device, code);
        let (model_parameters, estimator_parameters) = parameter_counts(model, joint.as_deref());
        if let Some(mut report) = self.cached(&cache, model, joint.as_deref_mut()) {
            if let Some(j) = joint {
                j.finish(true)?;
            }
            report.model_parameters = model_parameters;
            report.estimator_parameters = estimator_parameters;
            report.prepare_seconds = prepare_seconds;
            return Ok(report);
        }

        let t_init = Instant::now();
        model.initialise(train)?;
        prepare_seconds += t_init.elapsed().as_secs_f64();
        let start = Instant::now();
        let fit = Fit {
            trainer: self,
            model: &*model,
            joint: joint.as_deref(),
            device,
        };
        let (epochs, best_epoch, stopped_early) = fit.train(train, val)?;
        if let Some(j) = joint.as_deref_mut() {
            j.finish(true)?;
        }
        let seconds = start.elapsed().as_secs_f64();
        let report = TrainReport {
            key: cache.key().to_string(),
            code: cache.code().to_string(),
            cached: false,
            samples_per_second: (train.len() * epochs.len()) as f64 / seconds.max(1e-9),
            epochs,
            best_epoch,
            stopped_early,
            device: device_name(device),
            model_parameters,
            estimator_parameters,
            seconds,
            prepare_seconds,
        };
        cache.save(&report, model, joint.as_deref())?;
        Ok(report)
    }

    /// This training's place in the checkpoint cache; `trains_l2`: the estimator's
    /// joint loss takes part (its spec then enters the key).
    fn checkpoint(&self, trains_l2: bool, device: Device, code: &str) -> CheckpointCache {
        let key_json = cache_key_json(
            self.dataset,
            self.model_spec,
            trains_l2.then_some(self.estimator_spec),
            self.cfg,
            device,
            self.seed,
            code,
        );
        CheckpointCache::new(key_json, self.cache, self.cfg.cache)
    }

    /// The cached checkpoint, loaded into the networks, when one may be reused; an
    /// entry that does not load is reported and ignored (training overwrites it).
    fn cached<'j>(
        &self,
        cache: &CheckpointCache,
        model: &mut dyn TrainableModel,
        joint: Option<&mut (dyn JointLoss + 'j)>,
    ) -> Option<TrainReport> {
        let dir = cache.entry().map(|d| d.display().to_string());
        let dir = dir.unwrap_or_default();
        match cache.load(model, joint) {
            Ok(Some(report)) => {
                let note = format!("reusing the cached checkpoint {dir}");
                self.progress.note(format!("{} {note}", self.tag));
                Some(report)
            }
            Ok(None) => None,
            Err(e @ TrainError::StaleCode { .. }) => {
                self.progress.note(format!(
                    "{} retraining: the cached checkpoint {dir} is stale: {e}",
                    self.tag
                ));
                None
            }
            Err(e) => {
                self.progress.note(format!(
                    "{} ignoring the cached checkpoint {dir} ({e}); training",
                    self.tag
                ));
                None
            }
        }
    }
}

/// Parameters the optimiser steps: the model's (0 for a frozen or closed-form model)
/// and the joint loss estimator's.
fn parameter_counts<'j>(
    model: &dyn TrainableModel,
    joint: Option<&(dyn JointLoss + 'j)>,
) -> (usize, usize) {
    let m = if model.trains() {
        parameter_count(model.var_store())
    } else {
        0
    };
    (m, joint.map_or(0, |j| parameter_count(j.var_store())))
}

/// Move the networks to `device` and prepare them on the training split; the seconds
/// the model's `prepare` took (normalisation, anchors).
fn prepare<'j>(
    model: &mut dyn TrainableModel,
    joint: Option<&mut (dyn JointLoss + 'j)>,
    train: &Trajectories,
    device: Device,
) -> Result<f64, TrainError> {
    model.to_device(device)?;
    let t_prepare = Instant::now();
    model.prepare(train)?;
    let seconds = t_prepare.elapsed().as_secs_f64();
    if let Some(j) = joint {
        j.to_device(device)?;
        j.prepare(train)?;
    }
    Ok(seconds)
}

/// One gradient training in progress: the networks it steps and where.
struct Fit<'a, 'j> {
    trainer: &'a Trainer<'a>,
    model: &'a dyn TrainableModel,
    /// The estimator's joint loss, when L2 is trained.
    joint: Option<&'a (dyn JointLoss + 'j)>,
    device: Device,
}

/// Per-epoch sums over the training batches, weighted by batch size.
#[derive(Default)]
struct EpochSums {
    loss: f64,
    l1: f64,
    l2: f64,
    seen: usize,
}

impl Fit<'_, '_> {
    /// Every epoch (or until early stopping): the per-epoch log, the epoch whose weights
    /// are kept (1-based) and whether training stopped early.
    fn train(
        &self,
        train: &Trajectories,
        val: &Trajectories,
    ) -> Result<(Vec<EpochLog>, usize, bool), TrainError> {
        let cfg = self.trainer.cfg;
        let mut opts = OptimiserSet::new(self.model, self.joint, cfg)?;
        if opts.is_empty() {
            // A frozen model without a joint loss: nothing to optimise.
            return Ok((Vec::new(), 0, false));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(self.trainer.seed, "shuffle"));
        let mut order: Vec<usize> = (0..train.len()).collect();
        let mut stopping = EarlyStopping::new(cfg);
        let (mut log, mut stopped_early) = (Vec::new(), false);
        for epoch in 0..cfg.epochs {
            let t0 = Instant::now();
            let lr = lr_at(cfg, epoch);
            opts.set_lr(lr);
            order.shuffle(&mut rng);
            let sums = self.epoch(&mut opts, train, &order, epoch)?;
            let name = &self.trainer.model_spec.name;
            let (val_loss, val_l1, val_l2) =
                evaluate(self.model, name, self.joint, val, cfg, self.device)?;
            let n = sums.seen.max(1) as f64;
            let row = EpochLog {
                epoch: epoch + 1,
                lr,
                train_loss: sums.loss / n,
                train_l1: sums.l1 / n,
                train_l2: sums.l2 / n,
                val_loss,
                val_l1,
                val_l2,
                seconds: t0.elapsed().as_secs_f64(),
            };
            self.trainer.progress.note(format!(
                "{} epoch {}/{}: train loss {:.4}, validation loss {:.4} ({:.1}s)",
                self.trainer.tag,
                epoch + 1,
                cfg.epochs,
                row.train_loss,
                row.val_loss,
                row.seconds
            ));
            log.push(row);
            let weights = || EarlyStopping::weights(self.model, self.joint);
            if stopping.observe(epoch + 1, val_loss, weights) {
                stopped_early = epoch + 1 < cfg.epochs;
                break;
            }
        }
        let best_epoch = stopping.finish(log.len(), self.model, self.joint)?;
        Ok((log, best_epoch, stopped_early))
    }

    /// One pass over the training split in `order`, a step after every minibatch.
    fn epoch(
        &self,
        opts: &mut OptimiserSet,
        train: &Trajectories,
        order: &[usize],
        epoch: usize,
    ) -> Result<EpochSums, TrainError> {
        let (cfg, tag) = (self.trainer.cfg, self.trainer.tag);
        let bs = cfg.batch_size.max(1);
        let label = format!("{tag} epoch {}/{}", epoch + 1, cfg.epochs);
        let bar = self
            .trainer
            .progress
            .bar(order.len().div_ceil(bs) as u64, &label);
        let mut sums = EpochSums::default();
        for (bi, chunk) in order.chunks(bs).enumerate() {
            let batch = Batch::from_trajectories(train, chunk, self.device, true);
            let check = OutputCheck {
                model: &self.trainer.model_spec.name,
                stage: TRAINING,
                values: epoch == 0 && bi == 0,
            };
            let l = batch_loss(self.model, self.joint, &batch, cfg, check)?;
            let lv = l.total.double_value(&[]);
            if !lv.is_finite() {
                bar.finish_and_clear();
                return Err(TrainError::Diverged {
                    epoch: epoch + 1,
                    batch: bi + 1,
                    loss: lv,
                });
            }
            opts.step(&l.total, self.model);
            let w = chunk.len() as f64;
            sums.loss += lv * w;
            sums.l1 += l.l1 * w;
            sums.l2 += l.l2 * w;
            sums.seen += chunk.len();
            bar.set_message(format!("{label} loss {:.4}", sums.loss / sums.seen as f64));
            bar.inc(1);
        }
        bar.finish_and_clear();
        Ok(sums)
    }
}

fn write_file(path: &Path, text: &str) -> Result<(), TrainError> {
    cuqds::output::write_text(path, text).map_err(|e| TrainError::Io {
        context: e.to_string(),
        source: std::io::Error::other("write failed"),
    })
}

/// The per-epoch log as CSV (NaN columns are written as empty fields).
pub fn log_csv(rows: &[EpochLog]) -> String {
    let f = |v: f64| {
        if v.is_finite() {
            format!("{v}")
        } else {
            String::new()
        }
    };
    let mut s =
        String::from("epoch,lr,train_loss,train_l1,train_l2,val_loss,val_l1,val_l2,seconds\n");
    for r in rows {
        s.push_str(&format!(
            "{},{},{},{},{},{},{},{},{}\n",
            r.epoch,
            f(r.lr),
            f(r.train_loss),
            f(r.train_l1),
            f(r.train_l2),
            f(r.val_loss),
            f(r.val_l1),
            f(r.val_l2),
            f(r.seconds)
        ));
    }
    s
}

/// Write the per-training log into the run directory: `train_log.csv` and
/// `train.json` (the report plus the cells that share this training).
pub fn write_run_log(dir: &Path, report: &TrainReport, cells: &[String]) -> Result<(), TrainError> {
    write_file(&dir.join("train_log.csv"), &log_csv(&report.epochs))?;
    let mut v = serde_json::to_value(report).unwrap_or_default();
    v["cells"] = serde_json::json!(cells);
    write_file(
        &dir.join("train.json"),
        &(serde_json::to_string_pretty(&v).unwrap_or_default() + "\n"),
    )
}

/// `estimator.json`: what the estimator's fit found (`Estimator::fit_report`), a flat
/// object (keys sorted); non-finite values are written as null.
pub fn write_estimator_log(dir: &Path, report: &[(String, f64)]) -> Result<(), TrainError> {
    let mut map = serde_json::Map::new();
    for (k, v) in report {
        map.insert(
            k.clone(),
            serde_json::Number::from_f64(*v).map_or(serde_json::Value::Null, Into::into),
        );
    }
    write_file(
        &dir.join("estimator.json"),
        &(serde_json::to_string_pretty(&serde_json::Value::Object(map)).unwrap_or_default() + "\n"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_resolve_by_choice() {
        assert_eq!(resolve_device(DeviceChoice::Cpu).unwrap(), Device::Cpu);
        let auto = resolve_device(DeviceChoice::Auto).unwrap();
        match resolve_device(DeviceChoice::Cuda) {
            Ok(d) => assert_eq!((d, auto), (Device::Cuda(0), Device::Cuda(0))),
            Err(TrainError::NoCuda) => assert_eq!(auto, Device::Cpu),
            Err(e) => panic!("{e}"),
        }
    }
}
