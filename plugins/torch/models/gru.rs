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
//! Normalisation, anchors and the plugin scaffolding come from `network::Model`; the
//! output stage is this file's own (`HEADS = false`, `decode`).
//!
//! Both GRUs are [`GruLayer`]s: on the CPU their recurrence and its backward are
//! written by hand (the training bench measured about 1.7× PyTorch's samples/s for the
//! same model, where `at::gru` with autograd gave 1.0; see `gru_layer.rs` and
//! docs/paper-matrix.md); on a GPU they run `at::gru`. The variables, their names and
//! initial values are `nn::gru`'s, so the parameter count and a seed's initial weights
//! are unchanged.
use super::gru_layer::GruLayer;
use super::nets;
use super::network::{Dims, Input, Network, Shared};
use cuqds_contract::{Checker, PluginResult};
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

crate::network_plugin!(Gru);

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default)]
pub struct Params {
    /// Hidden size of encoder and decoder.
    pub hidden: usize,
}

impl Default for Params {
    fn default() -> Self {
        Self { hidden: 64 }
    }
}

pub struct Gru {
    encoder: GruLayer,
    decoder: GruLayer,
    init: nn::Linear,
    out: nn::Linear,
    logits: nn::Linear,
    hidden: i64,
}

impl Network for Gru {
    type Params = Params;
    const SUMMARY: &'static str =
        "GRU encoder-decoder over the history, K decoded modes and a mode classifier (trained)";
    const HEADS: bool = false;

    fn check(p: &Params, c: &mut Checker) {
        c.at_least("hidden", p.hidden, 1);
    }
    fn build(p: &Params, root: &nn::Path, dims: &Dims) -> (Self, i64) {
        let (h, k) = (p.hidden as i64, dims.modes as i64);
        let net = Gru {
            encoder: GruLayer::new(root / "encoder", Dims::STEP_FEATURES, h),
            decoder: GruLayer::new(root / "decoder", 3, h),
            init: nn::linear(root / "init", h, h, Default::default()),
            out: nn::linear(root / "out", h, k * 2, nets::zero_init()),
            logits: nn::linear(root / "logits", h, k, Default::default()),
            hidden: h,
        };
        (net, h)
    }
    fn encode(&self, x: &Input) -> Tensor {
        let zero = Tensor::zeros([x.len(), self.hidden], (Kind::Float, x.rel.device()));
        // Each forward pass starts both layers' tapes anew (`true`).
        self.encoder.forward(&x.steps(), &zero, true).select(1, -1) // [B, h]
    }
    fn decode(&self, enc: &Tensor, x: &Input, s: &Shared) -> PluginResult<(Tensor, Tensor)> {
        let (b, k) = (x.len(), s.dims.modes as i64);
        let logits = self.logits.forward(enc);
        let s0 = self.init.forward(enc).tanh();
        let j = s.dims.pred_len as i64;
        let dev = x.rel.device();
        // Decoder input per step: the (scaled) constant-velocity estimate and the
        // normalised time t/J. One fused GRU call over the J steps.
        let v0 = nets::cv_prior(&x.rel, 1); // [B, 1, 2] scaled velocity
        let time = (Tensor::arange_start(1, j + 1, (Kind::Float, dev)) / j as f64)
            .view([1, j, 1])
            .expand([b, j, 1], false);
        let gain = nets::velocity_gain(x.rel.size()[1]);
        let inp = Tensor::cat(&[(&v0 * gain).expand([b, j, 2], false), time], 2);
        let out = self.decoder.forward(&inp, &s0, true); // [B, J, h]
                                                         // at::linear (one fused addmm over the flattened [B·J, h] rows, as PyTorch's
                                                         // nn.Linear) rather than nn::Linear::forward (matmul, then a separate bias
                                                         // add and its own backward): the bench against PyTorch measured the
                                                         // difference on this, the largest linear layer of the model.
        let corr = out
            .linear(&self.out.ws, self.out.bs.as_ref())
            .view([b, j, k, 2])
            .permute([0, 2, 1, 3]); // [B, K, J, 2]
                                    // The corrections are integrated over J steps, so a unit of output moves the
                                    // final point J times further than a position head's would; dividing by J
                                    // gives Adam's absolute step the same reach as in the other models (without
                                    // it training diverged after two epochs at lr 0.002).
        let vel = v0.unsqueeze(1) + corr / j as f64;
        let prior = s.prior.as_ref().ok_or_else(|| nets::unprepared("gru"))?;
        let pos = vel.cumsum(2, Kind::Float) * &s.norm.hist
            + prior.offsets(&s.norm)
            + x.last.unsqueeze(1);
        Ok((pos, logits))
    }
    fn after_backward(&self) {
        // The decoder's backward feeds the encoder's (through its initial state).
        self.decoder.backward();
        self.encoder.backward();
    }
}
