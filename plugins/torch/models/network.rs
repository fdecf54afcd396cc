//! A gradient-trained base model is its network (not a plugin): the [`Network`] trait
//! and the generic [`Model`] that turns one into a `model` plugin (SPEC §1, §3 step 1).
//!
//! A model supplies only its own parameters ([`Network::Params`], with defaults and
//! checks), how to build its layers for given L, J and input features
//! ([`Network::build`]) and how to encode a batch to `[B, H]` ([`Network::encode`]).
//! [`Model`] adds what every such model shares:
//!
//! * the `modes` parameter (K, default 6, checked ≥ 1) in front of the model's own;
//! * the name, taken from the registry: [`network_plugin!`](crate::network_plugin)
//!   reads it from the module path, which the `registry!` line declares;
//! * input normalisation ([`Norm`]) and the constant-velocity + anchor output prior
//!   ([`Prior`]), both fitted on the training split in `prepare`;
//! * K regression heads and the mode classifier ([`Heads`]) on the encoding (or the
//!   model's own output stage, [`Network::decode`], with `HEADS = false`);
//! * the prediction-length check, batched prediction and `TorchModel::trainable`;
//! * optional hooks with defaults: a loss penalty, a data-dependent initialisation
//!   (e.g. a closed-form fit) and whether the optimiser steps the model.
//!
//! The layers are built once, seeded, in the order norm, anchors, the network's own
//! layers, heads (the order of the hand-written models before, so their initial
//! weights, parameter counts and results are unchanged). See `docs/models.md`, "Adding
//! a base model", for a worked example.
use super::nets::{self, Core, Heads, Norm, Prior};
use cuqds_contract::{Checker, PluginResult, Predictions, Trajectories, D};
use cuqds_contract_torch::train::{multimodal_loss, Batch, Forward, TrainableModel};
use serde::{de::DeserializeOwned, Deserialize, Serialize};
use tch::{nn, Tensor};

pub use cuqds_contract::{defaults, BaseModel, BuildCtx, Plugin, Problems};

/// The data shape a network is built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    /// L, observed steps.
    pub obs_len: usize,
    /// J, future steps.
    pub pred_len: usize,
    /// K, modes.
    pub modes: usize,
}

impl Dims {
    /// Width of [`Input::flat`]: 2L.
    pub fn flat(&self) -> i64 {
        (self.obs_len * D) as i64
    }
    /// Width of one step of [`Input::steps`].
    pub const STEP_FEATURES: i64 = 4;
}

/// One batch as a network sees it.
pub struct Input<'a> {
    pub batch: &'a Batch,
    /// `[B, L, 2]` history relative to its last point, ÷ `norm.hist_scale`.
    pub rel: Tensor,
    /// `[B, 1, 2]` the last observed point (metres).
    pub last: Tensor,
    pub norm: &'a Norm,
}

impl Input<'_> {
    /// B.
    pub fn len(&self) -> i64 {
        self.rel.size()[0]
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// `[B, 2L]` the flattened normalised history.
    pub fn flat(&self) -> Tensor {
        self.rel.view([self.len(), -1])
    }
    /// `[B, L, 4]` per step: position and velocity × (L − 1) ([`nets::step_features`]).
    pub fn steps(&self) -> Tensor {
        nets::step_features(&self.rel)
    }
}

/// What [`Model`] builds around every network: normalisation, the prior, the heads.
pub struct Shared {
    pub norm: Norm,
    /// `None` when [`Network::PRIOR`] is false (outputs are then scaled offsets from
    /// the last point, [`Norm::output`]).
    pub prior: Option<Prior>,
    /// `None` when [`Network::HEADS`] is false (the network's [`Network::decode`]).
    pub heads: Option<Heads>,
    pub dims: Dims,
}

/// A base model's network. Implement this, then `crate::network_plugin!(MyNet);`.
pub trait Network: Sized + Send + 'static {
    /// The model's own parameters (`modes` is added by [`Model`]): `#[serde(default)]`
    /// with a `Default`; unknown keys are reported by the harness.
    type Params: Serialize + DeserializeOwned + Default + Clone + Send + 'static;
    /// One line for `cuqds plugins`.
    const SUMMARY: &'static str;
    /// Samples per forward pass when a whole split is predicted.
    const PREDICT_BATCH: usize = 4096;
    /// Whether outputs are corrections to constant velocity + anchors ([`Prior`]).
    const PRIOR: bool = true;
    /// Whether the shared [`Heads`] read the encoding (false: override `decode`).
    const HEADS: bool = true;

    /// Range checks of the parameters (keys relative to `model.params`).
    fn check(_p: &Self::Params, _c: &mut Checker) {}
    /// The layers under `root` for `dims`, and H, the width of the encoding. Runs
    /// once, seeded; initialise randomly only through `nn` initialisers here.
    fn build(p: &Self::Params, root: &nn::Path, dims: &Dims) -> (Self, i64);
    /// `[B, H]` the encoding of a batch.
    fn encode(&self, x: &Input) -> Tensor;
    /// `([B, K, J, 2]` modes in metres, `[B, K]` logits) when `HEADS` is false.
    fn decode(&self, _enc: &Tensor, _x: &Input, _s: &Shared) -> PluginResult<(Tensor, Tensor)> {
        Err(cuqds_contract::PluginError::runtime(
            "a network without shared heads must implement Network::decode",
        ))
    }
    /// A term added to L1 (e.g. a ridge penalty). Default: none.
    fn penalty(&self, _s: &Shared) -> Option<Tensor> {
        None
    }
    /// Data-dependent initial weights (skipped on a cache hit); `seed` is the model's.
    fn initialise(&self, _s: &Shared, _train: &Trajectories, _seed: u64) -> PluginResult<()> {
        Ok(())
    }
    /// Whether the optimiser steps the model. Default: true.
    fn trains(_p: &Self::Params) -> bool {
        true
    }
    /// The gradient stages the network computes by hand, run right after autograd's
    /// `loss.backward()` (see `TrainableModel::backward`). Default: none.
    fn after_backward(&self) {}
}

/// The parameters of a [`Model`]: the shared `modes` and the network's own.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, bound(deserialize = "P: DeserializeOwned + Default"))]
pub struct Params<P> {
    /// K, the number of modes.
    pub modes: usize,
    #[serde(flatten)]
    pub net: P,
}

impl<P: Default> Default for Params<P> {
    fn default() -> Self {
        Self {
            modes: 6,
            net: P::default(),
        }
    }
}

/// The built layers: what [`Model`] shares, and the network.
pub struct Layers<N> {
    pub shared: Shared,
    pub net: N,
}

/// A [`Network`] as a `model` plugin.
pub struct Model<N: Network> {
    p: Params<N::Params>,
    core: Core<Layers<N>>,
}

impl<N: Network> Model<N> {
    /// `name` is the registry name; `seed` the model's (derived from the run seed).
    pub fn new(name: &'static str, p: Params<N::Params>, seed: u64) -> Self {
        Self {
            p,
            core: Core::new(name, seed),
        }
    }
    pub fn params(&self) -> &Params<N::Params> {
        &self.p
    }
    /// The layers, once prepared.
    pub fn layers(&self) -> PluginResult<&Layers<N>> {
        self.core.net()
    }
}

/// The builder of `PLUGIN` (see [`network_plugin!`](crate::network_plugin)).
pub fn build<N: Network>(
    name: &'static str,
    raw: &serde_yaml::Value,
    ctx: &BuildCtx,
) -> Result<Box<dyn TorchModel>, Problems> {
    let p: Params<N::Params> = ctx.params(raw)?;
    let mut c = ctx.checker();
    c.at_least("modes", p.modes, 1);
    N::check(&p.net, &mut c);
    c.finish()?;
    let seed = cuqds_contract_torch::train::derive_seed(ctx.seed, "model");
    Ok(Box::new(Model::<N>::new(name, p, seed)))
}

/// The last segment of a module path (`cuqds_plugins_torch::models::mlp` → `mlp`),
/// as the registry names the module's plugin.
pub const fn module_name(path: &'static str) -> &'static str {
    let b = path.as_bytes();
    let mut i = b.len();
    while i > 0 && b[i - 1] != b':' {
        i -= 1;
    }
    cuqds_contract::params::yaml_name(path.split_at(i).1)
}

/// `pub const PLUGIN` of a [`Network`]: summary, defaults (`modes` + the network's
/// parameters) and builder; the plugin's name is its module's, as in the registry.
#[macro_export]
macro_rules! network_plugin {
    ($net:ty) => {
        pub const PLUGIN: $crate::models::network::Plugin<dyn $crate::models::network::TorchModel> =
            $crate::models::network::Plugin {
                summary: <$net as $crate::models::network::Network>::SUMMARY,
                defaults: $crate::models::network::defaults::<
                    $crate::models::network::Params<
                        <$net as $crate::models::network::Network>::Params,
                    >,
                >,
                build: |raw, ctx| {
                    $crate::models::network::build::<$net>(
                        $crate::models::network::module_name(module_path!()),
                        raw,
                        ctx,
                    )
                },
            };
    };
}

pub use cuqds_contract_torch::TorchModel;

impl<N: Network> TrainableModel for Model<N> {
    nets::core_var_store!();
    fn name(&self) -> &str {
        self.core.name()
    }
    fn prepare(&mut self, train: &Trajectories) -> PluginResult<()> {
        let seed = self.core.seed();
        let p = &self.p;
        let layers = self.core.build_once(|root| {
            let dims = Dims {
                obs_len: train.obs_len,
                pred_len: train.pred_len,
                modes: p.modes,
            };
            let norm = Norm::new(&root / "norm");
            let prior = N::PRIOR.then(|| Prior::new(&root / "anchors", p.modes, dims.pred_len));
            let (net, h) = N::build(&p.net, &root, &dims);
            let heads = N::HEADS.then(|| Heads::new(&root / "heads", h, p.modes, dims.pred_len));
            Layers {
                shared: Shared {
                    norm,
                    prior,
                    heads,
                    dims,
                },
                net,
            }
        });
        let s = &layers.shared;
        match &s.prior {
            Some(prior) => nets::fit_scales_and_anchors(&s.norm, prior, train, seed),
            None => s.norm.fit(train),
        }
    }
    fn initialise(&mut self, train: &Trajectories) -> PluginResult<()> {
        let layers = self.core.net()?;
        layers
            .net
            .initialise(&layers.shared, train, self.core.seed())
    }
    fn trains(&self) -> bool {
        N::trains(&self.p.net)
    }
    fn forward(&self, batch: &Batch, _train: bool) -> PluginResult<Forward> {
        let Layers { shared: s, net } = self.core.net()?;
        let name = self.core.name();
        nets::check_pred_len(batch, s.dims.pred_len as i64, name)?;
        let (rel, last) = s.norm.input(batch);
        let x = Input {
            batch,
            rel,
            last,
            norm: &s.norm,
        };
        let enc = net.encode(&x);
        let (modes, logits) = match &s.heads {
            Some(heads) => {
                let (scaled, logits) = heads.apply(&enc);
                let modes = match &s.prior {
                    Some(prior) => prior.apply(&scaled, batch, &s.norm),
                    None => s.norm.output(&scaled, &x.last),
                };
                (modes, logits)
            }
            None => net.decode(&enc, &x, s)?,
        };
        Ok(Forward {
            modes,
            logits,
            encoding: Some(enc),
        })
    }
    fn backward(&self, loss: &Tensor) {
        loss.backward();
        if let Ok(layers) = self.core.net() {
            layers.net.after_backward();
        }
    }
    fn loss(&self, batch: &Batch, fwd: &Forward) -> PluginResult<Tensor> {
        let layers = self.core.net()?;
        let future = batch.future.as_ref().ok_or_else(|| {
            cuqds_contract::PluginError::runtime("a training batch without futures")
        })?;
        let l1 = multimodal_loss(fwd, future);
        Ok(match layers.net.penalty(&layers.shared) {
            Some(pen) => l1 + pen,
            None => l1,
        })
    }
}

impl<N: Network> BaseModel for Model<N> {
    fn modes(&self) -> usize {
        self.p.modes
    }
    fn predict(&self, data: &Trajectories) -> PluginResult<Predictions> {
        self.predict_batched(data, N::PREDICT_BATCH)
    }
}

impl<N: Network> TorchModel for Model<N> {
    fn trainable(&mut self) -> Option<&mut dyn TrainableModel> {
        Some(self)
    }
}
