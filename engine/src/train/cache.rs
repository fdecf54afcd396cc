//! The checkpoint cache: one directory per training under the cache root, named by
//! the hex SHA-256 of everything that affects the trained weights ([`cache_key_json`])
//! except the code identity ([`super::code_identity`]), which is checked when the
//! entry is loaded: an entry of the same training by other code is *stale*, reported
//! in one line and retrained over (one entry per training, never a stale one reused).
//!
//! An entry `<cache>/<key>/` holds `model.safetensors`, `estimator.safetensors` (only
//! when the estimator's joint loss was trained), `train_log.csv`, `key.json` (the key
//! before hashing, for people) and `report.json`, written last so that its presence
//! marks a complete entry. `report.json` also records the cache format and the SHA-256
//! of each tensor file: an entry whose files do not match (a flipped byte, a truncated
//! write, a file from another training) is reported and retrained, never loaded.
use super::{io, log_csv, write_file, EpochLog, TrainError, TrainReport, CACHE_FORMAT};
use cuqds::config::TrainConfig;
use cuqds_contract::{PluginError, PluginSpec};
use cuqds_contract_torch::train::{copy_pairs, pair_with_store, JointLoss, TrainableModel};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use tch::nn;
use tch::{Device, Tensor};

pub use cuqds::pipeline::{default_cache_dir, CacheOptions};

pub(super) fn device_name(d: Device) -> String {
    match d {
        Device::Cpu => "cpu".into(),
        Device::Cuda(i) => format!("cuda:{i}"),
        other => format!("{other:?}"),
    }
}

/// Everything that affects the trained weights, as canonical JSON: the training (data
/// set, specs, settings, device, seed, versions) and `code`, the identity of the code
/// that trains them ([`super::code_identity`]).
pub fn cache_key_json(
    dataset: &str,
    model: &PluginSpec,
    estimator: Option<&PluginSpec>,
    cfg: &TrainConfig,
    device: Device,
    seed: u64,
    code: &str,
) -> String {
    let mut train = serde_json::to_value(cfg).unwrap_or_default();
    if let Some(m) = train.as_object_mut() {
        m.remove("cache");
        // Where the cache is does not change what is in it.
        m.remove("cache_dir");
        // w2 only matters when an L2 is trained; otherwise trainings that differ only
        // in w2 (or in an estimator without a joint loss) share one checkpoint.
        if estimator.is_none() {
            m.remove("w2");
        }
        // The resolved device replaces `auto`.
        m.remove("device");
    }
    serde_json::json!({
        "format": CACHE_FORMAT,
        "version": env!("CARGO_PKG_VERSION"),
        "dataset": dataset,
        "model": model,
        "estimator": estimator,
        "train": train,
        "device": device_name(device),
        "seed": seed,
        "code": code,
    })
    .to_string()
}

/// The training part of a key: the key without its `code` field, as canonical JSON
/// (a key that is not a JSON object stays as it is).
fn training_part(json: &str) -> String {
    match serde_json::from_str::<serde_json::Value>(json) {
        Ok(serde_json::Value::Object(mut m)) => {
            m.remove("code");
            serde_json::Value::Object(m).to_string()
        }
        _ => json.to_string(),
    }
}

/// The `code` field of a key (empty if it has none: an entry written before the code
/// identity was recorded).
fn code_part(json: &str) -> String {
    serde_json::from_str::<serde_json::Value>(json)
        .ok()
        .and_then(|v| v["code"].as_str().map(str::to_string))
        .unwrap_or_default()
}

/// Hex SHA-256 of the training part of a [`cache_key_json`] (the code identity left
/// out): the name of the training's entry.
pub fn cache_key(json: &str) -> String {
    sha256_hex(training_part(json).as_bytes())
}

/// One training's place in the checkpoint cache: its key and, when a cache directory
/// is configured, its entry there, with whether the entry may be read and written.
#[derive(Debug, Clone)]
pub struct CheckpointCache {
    key_json: String,
    key: String,
    /// The code identity in the key.
    code: String,
    /// `<cache>/<key>` (`None`: no cache directory).
    entry: Option<PathBuf>,
    /// Load a complete entry instead of training (not with `--retrain` or
    /// `train.cache: false`).
    reuse: bool,
    /// Save the trained weights (not with `train.cache: false`).
    keep: bool,
}

impl CheckpointCache {
    /// The entry of the training whose [`cache_key_json`] is `key_json`; `use_cache` is
    /// `train.cache`.
    pub fn new(key_json: String, opts: &CacheOptions, use_cache: bool) -> Self {
        let key = cache_key(&key_json);
        Self {
            entry: opts.dir.as_ref().map(|d| d.join(&key)),
            reuse: use_cache && !opts.retrain,
            keep: use_cache,
            key,
            code: code_part(&key_json),
            key_json,
        }
    }

    /// Hex SHA-256 of the key's training part (the entry's name).
    pub fn key(&self) -> &str {
        &self.key
    }

    /// The code identity of the key.
    pub fn code(&self) -> &str {
        &self.code
    }

    /// The entry's directory, when there is a cache directory.
    pub fn entry(&self) -> Option<&Path> {
        self.entry.as_deref()
    }

    /// Load a complete cached entry into `model` (and `joint`) when reuse is allowed.
    /// `Ok(None)`: nothing to reuse; an error: the entry exists but is damaged or does
    /// not fit (the caller reports it, trains and overwrites it). Every file is checked
    /// against `report.json` (format, key, SHA-256 of each tensor file) and every tensor
    /// against the networks before the first weight is copied, so a rejected entry
    /// leaves the networks as they were. The report's parameter counts and preparation
    /// time are left 0 for the caller to fill in.
    pub fn load<'j>(
        &self,
        model: &mut dyn TrainableModel,
        joint: Option<&mut (dyn JointLoss + 'j)>,
    ) -> Result<Option<TrainReport>, TrainError> {
        let Some(dir) = self.entry.as_deref().filter(|_| self.reuse) else {
            return Ok(None);
        };
        let report_path = dir.join(MARKER);
        if !report_path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&report_path)
            .map_err(io(format!("cannot read {}", report_path.display())))?;
        let bad =
            |e: serde_json::Error| PluginError::runtime(format!("{}: {e}", report_path.display()));
        let v: serde_json::Value = serde_json::from_str(&text).map_err(bad)?;
        self.check_entry(dir, &v, joint.is_some())?;
        let epochs: Vec<EpochLog> = serde_json::from_value(v["epochs"].clone()).map_err(bad)?;
        let model_pairs = checked_tensors(model.var_store(), &dir.join(MODEL_FILE))?;
        let joint_pairs = match &joint {
            Some(j) => checked_tensors(j.var_store(), &dir.join(ESTIMATOR_FILE))?,
            None => Vec::new(),
        };
        copy_tensors(model_pairs.into_iter().chain(joint_pairs))?;
        Ok(Some(TrainReport {
            key: v["key"].as_str().unwrap_or_default().to_string(),
            cached: true,
            epochs,
            best_epoch: v["best_epoch"].as_u64().unwrap_or(0) as usize,
            stopped_early: v["stopped_early"].as_bool().unwrap_or(false),
            device: v["device"].as_str().unwrap_or_default().to_string(),
            model_parameters: 0,
            estimator_parameters: 0,
            samples_per_second: v["samples_per_second"].as_f64().unwrap_or(f64::NAN),
            seconds: v["seconds"].as_f64().unwrap_or(f64::NAN),
            prepare_seconds: 0.0,
            code: self.code.clone(),
        }))
    }

    /// The entry's marker `v` is of this format and this training (its key, and
    /// `key.json` hashing to it), and every tensor file it needs has the recorded
    /// SHA-256 (a flipped byte or a truncated file is caught here, not loaded).
    fn check_entry(
        &self,
        dir: &Path,
        v: &serde_json::Value,
        joint: bool,
    ) -> Result<(), TrainError> {
        let marker = dir.join(MARKER);
        let fail = |why: String| TrainError::from(PluginError::runtime(why));
        if v["format"].as_u64() != Some(u64::from(CACHE_FORMAT)) {
            let found = &v["format"];
            return Err(fail(format!(
                "{}: cache format {found}, expected {CACHE_FORMAT}",
                marker.display()
            )));
        }
        let key_file = dir.join("key.json");
        let key_text = std::fs::read_to_string(&key_file).unwrap_or_default();
        if v["key"].as_str() != Some(self.key.as_str()) || cache_key(key_text.trim()) != self.key {
            return Err(fail(format!(
                "{}: the entry's key (or {}) is not this training's {}",
                marker.display(),
                key_file.display(),
                self.key
            )));
        }
        let was = code_part(key_text.trim());
        if was != self.code {
            return Err(TrainError::StaleCode {
                was,
                now: self.code.clone(),
            });
        }
        let names: &[&str] = if joint {
            &[MODEL_FILE, ESTIMATOR_FILE]
        } else {
            &[MODEL_FILE]
        };
        for name in names {
            let want = v["files"][*name]
                .as_str()
                .ok_or_else(|| fail(format!("{}: no checksum of {name}", marker.display())))?;
            let path = dir.join(name);
            let bytes =
                std::fs::read(&path).map_err(io(format!("cannot read {}", path.display())))?;
            if sha256_hex(&bytes) != want {
                return Err(fail(format!(
                    "{}: SHA-256 does not match {MARKER} ({} bytes; corrupt or truncated)",
                    path.display(),
                    bytes.len()
                )));
            }
        }
        Ok(())
    }

    /// Save the trained weights and `report` as the entry (when there is a cache
    /// directory and `train.cache` is on). The old completion marker goes first (and
    /// durably), so that a crash while the new files are written never leaves an old
    /// marker over new tensors; the new marker, with the files' checksums, goes last.
    pub fn save<'j>(
        &self,
        report: &TrainReport,
        model: &dyn TrainableModel,
        joint: Option<&(dyn JointLoss + 'j)>,
    ) -> Result<(), TrainError> {
        let Some(dir) = self.entry.as_deref().filter(|_| self.keep) else {
            return Ok(());
        };
        std::fs::create_dir_all(dir).map_err(io(format!("cannot create {}", dir.display())))?;
        invalidate(dir)?;
        let mut files = serde_json::Map::new();
        let mut store = |vs: &nn::VarStore, name: &str| -> Result<(), TrainError> {
            let path = dir.join(name);
            save_store(vs, &path)?;
            let bytes =
                std::fs::read(&path).map_err(io(format!("cannot read {}", path.display())))?;
            files.insert(name.to_string(), sha256_hex(&bytes).into());
            Ok(())
        };
        store(model.var_store(), MODEL_FILE)?;
        if let Some(j) = joint {
            store(j.var_store(), ESTIMATOR_FILE)?;
        }
        write_file(&dir.join("train_log.csv"), &log_csv(&report.epochs))?;
        write_file(&dir.join("key.json"), &format!("{}\n", self.key_json))?;
        let mut marker = serde_json::to_value(report).unwrap_or_default();
        marker["format"] = CACHE_FORMAT.into();
        marker["files"] = files.into();
        write_file(
            &dir.join(MARKER),
            &serde_json::to_string_pretty(&marker).unwrap_or_default(),
        )
    }
}

/// The completion marker of an entry, written last.
const MARKER: &str = "report.json";
const MODEL_FILE: &str = "model.safetensors";
const ESTIMATOR_FILE: &str = "estimator.safetensors";

/// Hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Remove an entry's completion marker and make the removal durable (fsync of the
/// directory) before anything else in the entry changes.
fn invalidate(dir: &Path) -> Result<(), TrainError> {
    let marker = dir.join(MARKER);
    match std::fs::remove_file(&marker) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io(format!("cannot remove {}", marker.display()))(e)),
    }
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io(format!("cannot sync {}", dir.display())))
}

/// Save a var store as safetensors (CPU copies, written to a temporary name first).
pub fn save_store(vs: &nn::VarStore, path: &Path) -> Result<(), TrainError> {
    let mut named: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(k, v)| (k, v.detach().to_device(Device::Cpu).contiguous()))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    save_tensors(&named, path)
}

/// Save named tensors as safetensors: to a temporary name, synced, then renamed.
pub fn save_tensors(named: &[(String, Tensor)], path: &Path) -> Result<(), TrainError> {
    let tmp = path.with_extension("safetensors.tmp");
    Tensor::write_safetensors(named, &tmp)?;
    std::fs::File::open(&tmp)
        .and_then(|f| f.sync_all())
        .map_err(io(format!("cannot sync {}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(io(format!("cannot rename {}", tmp.display())))?;
    cuqds::output::fault::durable_write(path);
    Ok(())
}

/// Load a safetensors checkpoint into an existing var store: every variable must be
/// present with the same shape (a mismatch means the checkpoint is stale). Nothing is
/// copied unless every tensor fits.
pub fn load_store(vs: &nn::VarStore, path: &Path) -> Result<(), TrainError> {
    copy_tensors(checked_tensors(vs, path)?)
}

/// (variable, tensor of the file) for every variable of `vs`, after checking names,
/// count and shapes.
fn checked_tensors(vs: &nn::VarStore, path: &Path) -> Result<Vec<(Tensor, Tensor)>, TrainError> {
    let file = Tensor::read_safetensors(path)?;
    Ok(pair_with_store(vs, file, &path.display().to_string())?)
}

fn copy_tensors(pairs: impl IntoIterator<Item = (Tensor, Tensor)>) -> Result<(), TrainError> {
    Ok(copy_pairs(pairs)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_ignores_w2_without_a_joint_loss() {
        let m = PluginSpec::named("mlp");
        let e = PluginSpec::named("gpr");
        let a = TrainConfig::default();
        let b = TrainConfig {
            w2: 0.5,
            ..Default::default()
        };
        let k = |c: &TrainConfig, e: Option<&PluginSpec>| {
            cache_key(&cache_key_json("d", &m, e, c, Device::Cpu, 1, "c"))
        };
        assert_eq!(k(&a, None), k(&b, None));
        assert_ne!(k(&a, Some(&e)), k(&b, Some(&e)));
        assert_ne!(
            cache_key(&cache_key_json("d", &m, None, &a, Device::Cpu, 1, "c")),
            cache_key(&cache_key_json("d", &m, None, &a, Device::Cpu, 2, "c"))
        );
    }

    /// The code identity is part of the key but not of the entry's name: another
    /// identity finds the same entry, whose recorded code then differs.
    #[test]
    fn the_code_identity_is_checked_not_hashed_into_the_name() {
        let m = PluginSpec::named("mlp");
        let cfg = TrainConfig::default();
        let json = |code| cache_key_json("d", &m, None, &cfg, Device::Cpu, 1, code);
        assert!(json("abc").contains(r#""code":"abc""#), "{}", json("abc"));
        assert_eq!(cache_key(&json("abc")), cache_key(&json("xyz")));
        let opts = CacheOptions::default();
        let c = CheckpointCache::new(json("abc"), &opts, true);
        assert_eq!(
            (c.code(), c.key()),
            ("abc", cache_key(&json("xyz")).as_str())
        );
        assert_eq!(code_part("{}"), "");
    }

    /// The key names the optimiser and schedule by the strings of the config file (as
    /// before they were enums), so existing cache entries stay valid.
    #[test]
    fn key_spells_choices_as_written() {
        let json = cache_key_json(
            "d",
            &PluginSpec::named("mlp"),
            None,
            &TrainConfig::default(),
            Device::Cpu,
            1,
            "c",
        );
        assert!(
            json.contains(r#""optimizer":"adamw""#) && json.contains(r#""schedule":"cosine""#),
            "{json}"
        );
        assert!(
            json.contains(r#""device":"cpu""#) && !json.contains("auto"),
            "{json}"
        );
    }

    #[test]
    fn entries_are_read_and_written_only_when_allowed() {
        let opts = |retrain| CacheOptions {
            dir: Some(PathBuf::from("/c")),
            retrain,
        };
        let c = CheckpointCache::new("{}".into(), &opts(false), true);
        assert_eq!(c.key(), cache_key("{}"));
        assert_eq!(
            c.entry(),
            Some(Path::new("/c").join(cache_key("{}")).as_path())
        );
        assert!(c.reuse && c.keep);
        let r = CheckpointCache::new("{}".into(), &opts(true), true);
        assert!(!r.reuse && r.keep, "--retrain trains and overwrites");
        let off = CheckpointCache::new("{}".into(), &opts(false), false);
        assert!(!off.reuse && !off.keep, "train.cache: false keeps nothing");
        let none = CheckpointCache::new("{}".into(), &CacheOptions::default(), true);
        assert_eq!(none.entry(), None);
    }
}
