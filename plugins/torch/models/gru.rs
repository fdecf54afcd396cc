//! `gru`: a recurrent encoder–decoder, in the spirit of Trajectron++'s sequence
//! models (a compact re-implementation of that family, **not** the published network:
//! no graph, no CVAE latent, no dynamics integration beyond a velocity recurrence).
//!
//! ```text
//! per step: [position − last point, velocity·(L−1)] ÷ hist_scale   [B, L, 4]
//!   → GRU encoder (hidden h)                                 encoding [B, h]
//!   → mode classifier Linear(h, K)                            logits  [B, K]
//!   → initial decoder state tanh(Linear(h, h))                [B, h]
//!   → GRU decoder over J steps, input [v_cv·(L−1), t/J] at step t (v_cv = the mean
//!     displacement over the last 4 observed steps), output state_t;
//!     per mode k: v_kt = v_cv + Linear(h, K·2)(state_t)_k; positions = cumulative
//!     sum of v_kt × hist_scale + anchor_k + last point        modes   [B, K, J, 2]
//! ```
//!
//! One decoder run serves all K modes (they differ by their rows of the output layer
//! and by their anchors, see `nets::Prior`): a decoder per mode ran B·K sequences and
//! made training about K times slower for no measured gain. The decoder is not
//! autoregressive (its input does not depend on its own outputs) so that libtorch
//! runs the J steps as one fused GRU call: an autoregressive decoder of 30
//! single-step calls was about an order of magnitude slower on the CPU. The
//! velocities are corrections to constant velocity and the output layer starts at
//! zero, so every mode starts at constant velocity plus its anchor. At the defaults
//! (`hidden: 64`, K = 6) it has **32,018** parameters (independent of L and J).
use super::nets::{self, Core, Norm, Prior};
use cuqds_contract::{defaults, BaseModel, Plugin, PluginResult, Predictions, Trajectories};
use cuqds_contract_torch::train::{derive_seed, Batch, Forward, TrainableModel};
use cuqds_contract_torch::TorchModel;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module, RNN};
use tch::{Kind, Tensor};

pub const PLUGIN: Plugin<dyn TorchModel> = Plugin {
    summary:
        "GRU encoder-decoder over the history, K decoded modes and a mode classifier (trained)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("modes", p.modes, 1);
        c.at_least("hidden", p.hidden, 1);
        c.finish()?;
        Ok(Box::new(Gru::new(p, derive_seed(ctx.seed, "model"))))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// K, the number of modes.
    pub modes: usize,
    /// Hidden size of encoder and decoder.
    pub hidden: usize,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            modes: 6,
            hidden: 64,
        }
    }
}

struct Net {
    norm: Norm,
    prior: Prior,
    encoder: nn::GRU,
    decoder: nn::GRU,
    init: nn::Linear,
    out: nn::Linear,
    logits: nn::Linear,
    pred_len: usize,
}

pub struct Gru {
    p: Params,
    core: Core<Net>,
}

impl Gru {
    pub fn new(p: Params, seed: u64) -> Self {
        Self {
            p,
            core: Core::new("gru", seed),
        }
    }
}

impl TrainableModel for Gru {
    nets::core_var_store!();
    fn prepare(&mut self, train: &Trajectories) -> PluginResult<()> {
        let seed = self.core.seed();
        let net = self.core.build_once(|root| {
            let (h, k) = (self.p.hidden as i64, self.p.modes as i64);
            let cfg = nn::RNNConfig {
                batch_first: true,
                ..Default::default()
            };
            Net {
                norm: Norm::new(&root / "norm"),
                prior: Prior::new(&root / "anchors", self.p.modes, train.pred_len),
                encoder: nn::gru(&root / "encoder", 4, h, cfg),
                decoder: nn::gru(&root / "decoder", 3, h, cfg),
                init: nn::linear(&root / "init", h, h, Default::default()),
                out: nn::linear(&root / "out", h, k * 2, nets::zero_init()),
                logits: nn::linear(&root / "logits", h, k, Default::default()),
                pred_len: train.pred_len,
            }
        });
        nets::fit_scales_and_anchors(&net.norm, &net.prior, train, seed)
    }
    fn forward(&self, batch: &Batch, _train: bool) -> PluginResult<Forward> {
        let net = self.core.net()?;
        nets::check_pred_len(batch, net.pred_len as i64, "gru")?;
        let (h, k) = (self.p.hidden as i64, self.p.modes as i64);
        let (rel, last) = net.norm.input(batch);
        let b = rel.size()[0];
        let feats = nets::step_features(&rel);
        // The state is built on the input's device (nn::GRU remembers the device it
        // was created on, which is the CPU before the trainer moves the var store).
        let zero = Tensor::zeros([1, b, h], (Kind::Float, rel.device()));
        let (_, state) = net.encoder.seq_init(&feats, &nn::GRUState(zero));
        let enc = state.value().squeeze_dim(0); // [B, h]
        let logits = net.logits.forward(&enc);
        let s0 = nn::GRUState(net.init.forward(&enc).tanh().unsqueeze(0));
        let j = net.pred_len as i64;
        let dev = rel.device();
        // Decoder input per step: the (scaled) constant-velocity estimate and the
        // normalised time t/J. One fused GRU call over the J steps.
        let v0 = nets::cv_prior(&rel, 1); // [B, 1, 2] scaled velocity
        let time = (Tensor::arange_start(1, j + 1, (Kind::Float, dev)) / j as f64)
            .view([1, j, 1])
            .expand([b, j, 1], false);
        let gain = nets::velocity_gain(rel.size()[1]);
        let inp = Tensor::cat(&[(&v0 * gain).expand([b, j, 2], false), time], 2);
        let (out, _) = net.decoder.seq_init(&inp, &s0); // [B, J, h]
                                                        // at::linear (one fused addmm over the flattened [B·J, h] rows, as PyTorch's
                                                        // nn.Linear) rather than nn::Linear::forward (matmul, then a separate bias
                                                        // add and its own backward): the bench against PyTorch measured the
                                                        // difference on this, the largest linear layer of the model.
        let corr = out
            .linear(&net.out.ws, net.out.bs.as_ref())
            .view([b, j, k, 2])
            .permute([0, 2, 1, 3]); // [B, K, J, 2]
                                    // The corrections are integrated over J steps, so a unit of output moves the
                                    // final point J times further than a position head's would; dividing by J
                                    // gives Adam's absolute step the same reach as in the other models (without
                                    // it training diverged after two epochs at lr 0.002).
        let vel = v0.unsqueeze(1) + corr / j as f64;
        let pos = vel.cumsum(2, Kind::Float) * &net.norm.hist
            + net.prior.offsets(&net.norm)
            + last.unsqueeze(1);
        Ok(Forward {
            modes: pos,
            logits,
            encoding: Some(enc),
        })
    }
}

impl BaseModel for Gru {
    fn modes(&self) -> usize {
        self.p.modes
    }
    fn predict(&self, data: &Trajectories) -> PluginResult<Predictions> {
        self.predict_batched(data, 4096)
    }
}
impl TorchModel for Gru {
    fn trainable(&mut self) -> Option<&mut dyn TrainableModel> {
        Some(self)
    }
}
