//! `mlp`: an MLP encoder with K regression heads and a mode classifier.
//!
//! A compact re-implementation of the "MLP over the flattened history" family of
//! trajectory predictors (as used for multimodal baselines on Argoverse), **not** any
//! published network. Architecture:
//!
//! ```text
//! history [B, L, 2] − last point, ÷ hist_scale → flatten [B, 2L]
//!   → Linear(2L, h) → ReLU → … (one per entry of `hidden`)          encoding [B, h]
//!   → K regression heads Linear(h, J·2) each (one [K·J·2, h] matrix, starting at
//!     zero) → (+ anchor_k) × future_scale + constant-velocity extrapolation
//!     + last point (`nets::Prior`)                                    modes [B, K, J, 2]
//!   → mode classifier Linear(h, K)                                    logits [B, K]
//! ```
//!
//! Trained by the harness' trainer with the winner-takes-all loss L1 (SPEC §3). At the
//! defaults (`hidden: [128, 128]`, K = 6) and L = 20, J = 30 it has **68,974**
//! parameters (5,248 + 16,512 + 46,440 + 774).
use super::nets::{self, Core, Heads, Norm, Prior};
use cuqds_contract::{defaults, BaseModel, Plugin, PluginResult, Predictions, Trajectories, D};
use cuqds_contract_torch::train::{derive_seed, Batch, Forward, TrainableModel};
use cuqds_contract_torch::TorchModel;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};

pub const PLUGIN: Plugin<dyn TorchModel> = Plugin {
    summary:
        "MLP encoder of the flattened history, K regression heads and a mode classifier (trained)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("modes", p.modes, 1);
        c.require(
            "hidden",
            !p.hidden.is_empty(),
            "a non-empty list of layer widths",
            format!("{:?}", p.hidden),
        );
        for (i, &w) in p.hidden.iter().enumerate() {
            c.at_least(&format!("hidden[{i}]"), w, 1);
        }
        c.finish()?;
        Ok(Box::new(Mlp::new(p, derive_seed(ctx.seed, "model"))))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// K, the number of modes.
    pub modes: usize,
    /// Widths of the hidden layers of the encoder.
    pub hidden: Vec<usize>,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            modes: 6,
            hidden: vec![128, 128],
        }
    }
}

struct Net {
    norm: Norm,
    prior: Prior,
    encoder: nn::Sequential,
    heads: Heads,
    obs_len: usize,
}

pub struct Mlp {
    p: Params,
    core: Core<Net>,
}

impl Mlp {
    pub fn new(p: Params, seed: u64) -> Self {
        Self {
            p,
            core: Core::new("mlp", seed),
        }
    }
}

impl TrainableModel for Mlp {
    nets::core_var_store!();
    fn prepare(&mut self, train: &Trajectories) -> PluginResult<()> {
        let seed = self.core.seed();
        let net = self.core.build_once(|root| {
            let (l, j) = (train.obs_len, train.pred_len);
            let mut dims = vec![(l * D) as i64];
            dims.extend(self.p.hidden.iter().map(|&w| w as i64));
            let h = *dims.last().unwrap_or(&1);
            Net {
                norm: Norm::new(&root / "norm"),
                prior: Prior::new(&root / "anchors", self.p.modes, j),
                encoder: nets::mlp(&root / "encoder", &dims),
                heads: Heads::new(&root / "heads", h, self.p.modes, j),
                obs_len: l,
            }
        });
        nets::fit_scales_and_anchors(&net.norm, &net.prior, train, seed)
    }
    fn forward(&self, batch: &Batch, _train: bool) -> PluginResult<Forward> {
        let net = self.core.net()?;
        nets::check_pred_len(batch, net.heads.j, "mlp")?;
        let (rel, _) = net.norm.input(batch);
        let b = rel.size()[0];
        let enc = net
            .encoder
            .forward(&rel.view([b, (net.obs_len * D) as i64]));
        let (modes, logits) = net.heads.apply(&enc);
        Ok(Forward {
            modes: net.prior.apply(&modes, batch, &net.norm),
            logits,
            encoding: Some(enc),
        })
    }
}

impl BaseModel for Mlp {
    fn modes(&self) -> usize {
        self.p.modes
    }
    fn predict(&self, data: &Trajectories) -> PluginResult<Predictions> {
        self.predict_batched(data, 4096)
    }
}
impl TorchModel for Mlp {
    fn trainable(&mut self) -> Option<&mut dyn TrainableModel> {
        Some(self)
    }
}
