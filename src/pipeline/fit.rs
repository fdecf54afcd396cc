//! Stage `fit` (SPEC §3 step 1), as the core sees it: the [`Backend`] builds the
//! group's model and estimator (their registries use libtorch) and trains them —
//! jointly through the trainer for gradient-trained models, by `fit` otherwise — and
//! hands them over as plain [`BaseModel`] / [`Estimator`] for inference. The backend
//! is `cuqds-engine`'s; this crate never links libtorch.
use super::load::Loaded;
use super::GroupCtx;
use crate::config::{Cell, Experiment, Families};
use crate::error::Result;
use cuqds_contract::{BaseModel, Estimator};

/// The group's trained model and fitted estimator.
pub struct Fitted {
    pub model: Box<dyn BaseModel>,
    pub estimator: Box<dyn Estimator>,
}

/// What the harness needs from libtorch, provided by the engine.
pub trait Backend: Sync {
    /// Checks of the model and estimator families for config files.
    fn families(&self) -> Families;
    /// libtorch's intra-op threads (process-wide; set once by the verb that owns the
    /// process; 0 = libtorch's default).
    fn set_threads(&self, threads: usize);
    /// Build, train and fit the group's model and estimator.
    fn fit(&self, ctx: &GroupCtx, data: &Loaded) -> Result<Fitted>;
    /// The checkpoint cache key the group `cells` of `exp` trains (the entry's name),
    /// `None` where it trains nothing another group could reuse (no gradient-trained
    /// model, `train.cache: false`, a plugin that does not build). Groups with one key
    /// share one training: [`crate::pipeline::run`] never runs two of them at once, so
    /// the later ones load the checkpoint the first one saved. Default: `None`.
    fn checkpoint_key(&self, _exp: &Experiment, _cells: &[&Cell]) -> Option<String> {
        None
    }
    /// `cuqds plugins`: the listing of the model and estimator families.
    fn plugin_listing(&self) -> String;
    /// `cuqds info`: lines about libtorch (version check, CUDA).
    fn info(&self) -> String;
}
