//! `linear`: ridge regression from the flattened history to the future, K modes.
//!
//! A compact re-implementation of the linear-regression baseline family (e.g. the
//! Argoverse "NN/linear" baselines), **not** any published network. Each of the K
//! modes is an affine map of the flattened, normalised history (relative to its last
//! point), and the mode logits are another affine map:
//!
//! ```text
//! history [B, L, 2] − last point, ÷ hist_scale → flatten [B, 2L]
//!   → Linear(2L, K·J·2) → × future_scale + last point     modes  [B, K, J, 2]
//!   → Linear(2L, K)                                       logits [B, K]
//! ```
//!
//! Trained by gradient descent (not in closed form) because the K modes are fitted
//! jointly with the winner-takes-all loss L1; the ridge penalty
//! `ridge · Σ W²` over the weight matrices is added to L1 (with K = 1 this is exactly
//! ridge regression, solved iteratively). At the defaults (K = 6) and L = 20, J = 30
//! it has **15,006** parameters.
use super::nets::{self, Norm};
use cuqds_contract::train::{derive_seed, Batch, Forward, TrainableModel};
use cuqds_contract::{defaults, BaseModel, Plugin, PluginResult, Predictions, Trajectories, D};
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

pub const PLUGIN: Plugin<dyn BaseModel> = Plugin {
    summary: "ridge regression from the flattened history to K futures, with mode logits (trained)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("modes", p.modes, 1);
        c.non_negative("ridge", p.ridge);
        c.finish()?;
        Ok(Box::new(Linear::new(p, derive_seed(ctx.seed, "model"))))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// K, the number of modes.
    pub modes: usize,
    /// Ridge penalty on the weight matrices (added to L1).
    pub ridge: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            modes: 6,
            ridge: 1e-4,
        }
    }
}

struct Net {
    norm: Norm,
    modes: nn::Linear,
    logits: nn::Linear,
    obs_len: usize,
    pred_len: usize,
}

pub struct Linear {
    p: Params,
    seed: u64,
    vs: nn::VarStore,
    net: Option<Net>,
}

impl Linear {
    pub fn new(p: Params, seed: u64) -> Self {
        Self {
            p,
            seed,
            vs: nn::VarStore::new(tch::Device::Cpu),
            net: None,
        }
    }
}

impl TrainableModel for Linear {
    fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
    fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }
    fn prepare(&mut self, train: &Trajectories) -> PluginResult<()> {
        if self.net.is_none() {
            let root = self.vs.root();
            let (l, j, k) = (train.obs_len, train.pred_len, self.p.modes as i64);
            let inp = (l * D) as i64;
            let net = nets::seeded(self.seed, || Net {
                norm: Norm::new(&root / "norm"),
                modes: nn::linear(&root / "modes", inp, k * (j * D) as i64, Default::default()),
                logits: nn::linear(&root / "logits", inp, k, Default::default()),
                obs_len: l,
                pred_len: j,
            });
            self.net = Some(net);
        }
        self.net.as_ref().map(|n| n.norm.fit(train)).transpose()?;
        Ok(())
    }
    fn forward(&self, batch: &Batch, _train: bool) -> PluginResult<Forward> {
        let net = self.net.as_ref().ok_or_else(|| nets::unprepared("linear"))?;
        nets::check_pred_len(batch, net.pred_len as i64, "linear")?;
        let (rel, last) = net.norm.input(batch);
        let b = rel.size()[0];
        let x = rel.view([b, (net.obs_len * D) as i64]);
        let k = self.p.modes as i64;
        let modes = net
            .modes
            .forward(&x)
            .view([b, k, net.pred_len as i64, D as i64]);
        Ok(Forward {
            modes: net.norm.output(&modes, &last),
            logits: net.logits.forward(&x),
            encoding: Some(x),
        })
    }
    fn loss(&self, batch: &Batch, fwd: &Forward) -> PluginResult<Tensor> {
        let net = self.net.as_ref().ok_or_else(|| nets::unprepared("linear"))?;
        let future = batch
            .future
            .as_ref()
            .ok_or_else(|| cuqds_contract::PluginError::runtime("a training batch without futures"))?;
        let l1 = cuqds_contract::train::multimodal_loss(fwd, future);
        let penalty = net.modes.ws.square().sum(Kind::Float) + net.logits.ws.square().sum(Kind::Float);
        Ok(l1 + penalty * self.p.ridge)
    }
}

impl BaseModel for Linear {
    fn modes(&self) -> usize {
        self.p.modes
    }
    fn predict(&self, data: &Trajectories) -> PluginResult<Predictions> {
        self.predict_batched(data, 4096)
    }
    fn trainable(&mut self) -> Option<&mut dyn TrainableModel> {
        Some(self)
    }
}
