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
//! Only the encoder is this file's; normalisation, prior, heads and the plugin
//! scaffolding come from `network::Model`. Trained by the harness' trainer with the
//! winner-takes-all loss L1 (SPEC §3). At the defaults (`hidden: [128, 128]`, K = 6)
//! and L = 20, J = 30 it has **68,974** parameters (5,248 + 16,512 + 46,440 + 774).
use super::nets;
use super::network::{Dims, Input, Network};
use cuqds_contract::Checker;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::Tensor;

crate::network_plugin!(Mlp);

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default)]
pub struct Params {
    /// Widths of the hidden layers of the encoder.
    pub hidden: Vec<usize>,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            hidden: vec![128, 128],
        }
    }
}

pub struct Mlp {
    encoder: nn::Sequential,
}

impl Network for Mlp {
    type Params = Params;
    const SUMMARY: &'static str =
        "MLP encoder of the flattened history, K regression heads and a mode classifier (trained)";

    fn check(p: &Params, c: &mut Checker) {
        c.require(
            "hidden",
            !p.hidden.is_empty(),
            "a non-empty list of layer widths",
            format!("{:?}", p.hidden),
        );
        for (i, &w) in p.hidden.iter().enumerate() {
            c.at_least(&format!("hidden[{i}]"), w, 1);
        }
    }
    fn build(p: &Params, root: &nn::Path, dims: &Dims) -> (Self, i64) {
        let mut widths = vec![dims.flat()];
        widths.extend(p.hidden.iter().map(|&w| w as i64));
        let h = *widths.last().unwrap_or(&1);
        let encoder = nets::mlp(root / "encoder", &widths);
        (Mlp { encoder }, h)
    }
    fn encode(&self, x: &Input) -> Tensor {
        self.encoder.forward(&x.flat())
    }
}
