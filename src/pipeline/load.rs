//! Stage `load`: the three splits of a group's dataset (SPEC §2), checked once and
//! shared. Groups of the same (seed, dataset) — e.g. different models on one stream —
//! reuse one `Arc<Splits>`; nothing downstream copies a split.
use super::GroupCtx;
use crate::error::Result;
use cuqds_contract::{DatasetInfo, PluginError, Splits};
use cuqds_plugins::DATASETS;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// A loaded dataset as the later stages use it.
#[derive(Clone)]
pub struct Loaded {
    pub splits: Arc<Splits>,
    /// The dataset's `describe()`: part of the checkpoint cache key.
    pub described: String,
    pub info: Arc<DatasetInfo>,
}

/// Loaded datasets by (seed, dataset spec), shared by the worker threads. Each key has
/// its own slot, locked while the first group loads it: a second group of the same
/// data waits for that load and shares its `Arc`, instead of generating (or reading)
/// the splits a second time at the same moment; groups of other data load meanwhile.
#[derive(Default)]
pub(super) struct DataCache(Mutex<HashMap<String, Arc<Mutex<Option<Loaded>>>>>);

/// The group's splits, from the cache or loaded (and checked) now.
pub(super) fn load(ctx: &GroupCtx, cache: &DataCache) -> Result<Loaded> {
    let cfg = ctx.config();
    let key = serde_json::json!({"seed": cfg.seed, "dataset": cfg.dataset}).to_string();
    let slot = match cache.0.lock() {
        Ok(mut c) => c.entry(key).or_default().clone(),
        Err(_) => Arc::default(),
    };
    let mut slot = slot.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(hit) = slot.as_ref() {
        return Ok(hit.clone());
    }
    let loaded = load_now(ctx)?;
    *slot = Some(loaded.clone());
    Ok(loaded)
}

/// Load and check the group's dataset.
fn load_now(ctx: &GroupCtx) -> Result<Loaded> {
    let cfg = ctx.config();
    let name = &cfg.dataset.name;
    let sp = ctx
        .progress
        .spinner(format!("{} loading dataset {name}", ctx.tag));
    let ds = ctx.plugin("dataset", &cfg.dataset, cfg, |s, c| DATASETS.build(s, c))?;
    let splits = ds.load()?;
    for (split, part) in [
        ("train", &splits.train),
        ("validation", &splits.val),
        ("test", &splits.test),
    ] {
        if part.is_empty() {
            let reason = format!("the {split} split is empty");
            return Err(PluginError::input(name, None, reason).into());
        }
        part.validate()
            .map_err(|e| super::infer::bad_output(&format!("dataset {name} ({split} split)"), e))?;
    }
    sp.finish();
    Ok(Loaded {
        info: Arc::new(splits.info.clone()),
        splits: Arc::new(splits),
        described: ds.describe(),
    })
}
