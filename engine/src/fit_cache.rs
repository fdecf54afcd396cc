//! The cache of post-hoc estimator fits (issue 25: warm reruns). A run whose model is
//! loaded from the checkpoint cache still fitted its estimator again: `direct` on
//! `constant_velocity` (five epochs of its attention head, a model without a
//! checkpoint) and `spci`'s head on the training residuals were about half of a warm
//! rerun of `configs/paper.yaml`. An estimator that can say what its fit left
//! ([`TorchEstimator::fit_state`]) has it saved here after the fit, and a later run
//! with the same fit restores it ([`TorchEstimator::restore_fit`]) instead of fitting.
//!
//! An entry `<cache>/fits/<name>/` holds `state.safetensors`, `key.json` (the key
//! before hashing, for people) and `report.json`, written last, with the format and
//! the state file's SHA-256: an entry whose file does not match is reported and fitted
//! over, never restored. `<name>` is the SHA-256 of the key ([`fit_key_json`]), which
//! holds everything a fit depends on, the code identity included, so an entry of other
//! code is simply not found (entries are a few kilobytes; old ones are not removed).
//! `--retrain` fits again and overwrites; `train.cache: false` neither reads nor
//! writes. A lock per entry ([`FitCache::lock`]) makes a second group or process with
//! the same fit wait for the first and restore its entry.
use crate::train::{code_identity, resolve_device, save_tensors, sha256_hex};
use cuqds::output::lock::{EntryLock, Holder};
use cuqds::pipeline::{GroupCtx, Loaded};
use cuqds::Result;
use cuqds_contract::{BaseModel, PluginError, Trajectories};
use cuqds_contract_torch::{FitState, TorchEstimator, TorchModel};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use tch::{nn, Device, Kind, Tensor};

/// Bump when an entry's layout or meaning changes.
const FIT_FORMAT: u32 = 1;
const STATE_FILE: &str = "state.safetensors";
/// The completion marker of an entry, written last.
const MARKER: &str = "report.json";

/// One group's estimator fit in the cache: its entry, and whether it may be read and
/// written.
pub struct FitCache {
    key_json: String,
    /// `<cache>/fits/<name>` (`None`: no cache directory, or `train.cache: false`).
    entry: Option<PathBuf>,
    /// Restore a complete entry instead of fitting (not with `--retrain`).
    reuse: bool,
}

/// SHA-256 over a var store's variables (names, kinds, shapes and values, in name
/// order): which weights the estimator is fitted on.
fn digest_store(h: &mut Sha256, vs: &nn::VarStore) {
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, t) in vars {
        h.update(name.as_bytes());
        h.update([0u8]);
        h.update(format!("{:?}{:?}", t.kind(), t.size()).as_bytes());
        let values = Vec::<f64>::try_from(
            t.detach()
                .to_device(Device::Cpu)
                .to_kind(Kind::Double)
                .flatten(0, -1),
        )
        .unwrap_or_default();
        for v in values {
            h.update(v.to_bits().to_le_bytes());
        }
    }
}

/// Hex SHA-256 of the trained weights a fit starts from: the model's var store (for a
/// gradient-trained model) and the estimator's joint-loss var store (when it has one).
/// `None` for a model without a var store (its `fit` is a function of the data, the
/// specification and the seed, which the key holds).
pub fn weights_digest(
    model: &mut dyn TorchModel,
    estimator: &mut dyn TorchEstimator,
) -> Option<String> {
    let tm = model.trainable()?;
    let mut h = Sha256::new();
    digest_store(&mut h, tm.var_store());
    if let Some(j) = estimator.joint() {
        h.update(b"joint");
        digest_store(&mut h, j.var_store());
    }
    Some(hex(h))
}

/// Samples of the training split that [`probe_digest`] predicts.
const PROBE: usize = 256;

/// Hex SHA-256 of the model's predictions (modes and probabilities) on an evenly
/// strided probe of at most [`PROBE`] training samples. Part of the key for every
/// model, because a model's weights need not be in a var store: `torchscript` and
/// `torch_export` read theirs from a file that can change under the same path, and
/// their predictions change with it. `None` when the model cannot predict the
/// training split (`predictions` holds validation and test samples only): its
/// estimator's fit is then not cached.
pub fn probe_digest(model: &dyn BaseModel, train: &Trajectories) -> Option<String> {
    let stride = train.len().div_ceil(PROBE).max(1);
    let idx: Vec<usize> = (0..train.len()).step_by(stride).collect();
    let preds = model.predict(&train.select(&idx)).ok()?;
    let mut h = Sha256::new();
    h.update((preds.modes_per_sample as u64).to_le_bytes());
    for v in preds.modes.iter().chain(&preds.probs) {
        h.update(v.to_bits().to_le_bytes());
    }
    Some(hex(h))
}

/// Everything a post-hoc fit depends on, as canonical JSON: the data, both
/// specifications, the weights it starts from ([`weights_digest`]) and the model's
/// predictions on a probe ([`probe_digest`]), the seed, the device and libtorch's
/// thread count (which can change libtorch's sums), and the code identity.
pub fn fit_key_json(ctx: &GroupCtx, data: &Loaded, weights: Option<&str>, probe: &str) -> String {
    let cfg = ctx.config();
    let device = resolve_device(cfg.train.device)
        .map(|d| format!("{d:?}"))
        .unwrap_or_default();
    serde_json::json!({
        "stage": "estimator fit",
        "format": FIT_FORMAT,
        "version": env!("CARGO_PKG_VERSION"),
        "dataset": data.described,
        "model": cfg.model,
        "weights": weights,
        "probe": probe,
        "estimator": cfg.estimator,
        "seed": cfg.seed,
        "device": device,
        "threads": tch::get_num_threads(),
        "code": code_identity(),
    })
    .to_string()
}

/// A finished hash in hex.
fn hex(h: Sha256) -> String {
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

fn runtime(msg: String) -> cuqds::Error {
    cuqds::Error::from(PluginError::runtime(msg))
}

impl FitCache {
    /// The entry of the group's fit; `weights` is the [`weights_digest`], `probe` the
    /// [`probe_digest`] (`None`: the fit is not cached).
    pub fn new(ctx: &GroupCtx, data: &Loaded, weights: Option<&str>, probe: Option<&str>) -> Self {
        let key_json = fit_key_json(ctx, data, weights, probe.unwrap_or_default());
        let opts = &ctx.opts.cache;
        let entry = match (&opts.dir, probe) {
            (Some(dir), Some(_)) if ctx.config().train.cache => {
                Some(dir.join("fits").join(sha256_hex(key_json.as_bytes())))
            }
            _ => None,
        };
        Self {
            key_json,
            entry,
            reuse: !opts.retrain,
        }
    }

    /// The entry's directory, when fits are cached.
    pub fn entry(&self) -> Option<&Path> {
        self.entry.as_deref()
    }

    /// The lock on the entry, `<cache>/fits/<name>.lock` ([`EntryLock`]), to hold from
    /// before [`Self::load`] until [`Self::save`]: a second group (or process) with
    /// the same fit waits, then restores the entry, and two writers never interleave
    /// their files. Taken after the checkpoint's lock, never before one, so the two
    /// cannot deadlock. `waiting` is called once, with the holder, before a wait.
    pub fn lock(&self, waiting: impl FnOnce(Option<Holder>)) -> Result<Option<EntryLock>> {
        let Some(dir) = &self.entry else {
            return Ok(None);
        };
        EntryLock::wait(&dir.with_extension("lock"), waiting).map(Some)
    }

    /// The cached state, when reuse is allowed and a complete entry exists. An error:
    /// the entry exists but is damaged (the caller reports it and fits over it).
    pub fn load(&self) -> Result<Option<FitState>> {
        let Some(dir) = self.entry.as_deref().filter(|_| self.reuse) else {
            return Ok(None);
        };
        let marker = dir.join(MARKER);
        let Ok(text) = std::fs::read_to_string(&marker) else {
            return Ok(None);
        };
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| runtime(format!("{}: {e}", marker.display())))?;
        if v["format"].as_u64() != Some(u64::from(FIT_FORMAT)) {
            return Err(runtime(format!(
                "{}: format {}, expected {FIT_FORMAT}",
                marker.display(),
                v["format"]
            )));
        }
        let path = dir.join(STATE_FILE);
        let bytes = std::fs::read(&path)
            .map_err(|e| runtime(format!("cannot read {}: {e}", path.display())))?;
        if v["files"][STATE_FILE].as_str() != Some(sha256_hex(&bytes).as_str()) {
            return Err(runtime(format!(
                "{}: SHA-256 does not match {MARKER} ({} bytes; corrupt or truncated)",
                path.display(),
                bytes.len()
            )));
        }
        let state = Tensor::read_safetensors(&path)
            .map_err(|e| runtime(format!("{}: {e}", path.display())))?;
        Ok(Some(state))
    }

    /// Save what the estimator's fit left (nothing when it has no `fit_state`, or fits
    /// are not cached). The old marker goes first, the new one, with the state's
    /// checksum, last.
    pub fn save(&self, estimator: &dyn TorchEstimator) -> Result<()> {
        let (Some(dir), Some(state)) = (self.entry.as_deref(), estimator.fit_state()) else {
            return Ok(());
        };
        let io = |what: &str, p: &Path, e: std::io::Error| {
            runtime(format!("cannot {what} {}: {e}", p.display()))
        };
        std::fs::create_dir_all(dir).map_err(|e| io("create", dir, e))?;
        let marker = dir.join(MARKER);
        match std::fs::remove_file(&marker) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(io("remove", &marker, e))
            }
            _ => {}
        }
        let path = dir.join(STATE_FILE);
        save_tensors(&state, &path).map_err(|e| runtime(format!("{}: {e}", path.display())))?;
        let bytes = std::fs::read(&path).map_err(|e| io("read", &path, e))?;
        let write = |name: &str, text: String| {
            cuqds::output::write_text(&dir.join(name), &text).map_err(cuqds::Error::from)
        };
        write("key.json", format!("{}\n", self.key_json))?;
        let report = serde_json::json!({
            "format": FIT_FORMAT,
            "files": { STATE_FILE: sha256_hex(&bytes) },
        });
        write(MARKER, format!("{report:#}\n"))
    }
}
