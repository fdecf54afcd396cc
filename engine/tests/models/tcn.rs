//! `tcn`: the worked example of `docs/models.md` ("Adding a base model"), a causal
//! temporal convolutional network over the history. Not a shipped plugin: the model
//! suite runs it from a test-only registry, to show that a new model is this code and
//! a registry line, and that the suite then covers it.
use cuqds_contract::Checker;
use cuqds_plugins_torch::models::network::{Dims, Input, Network};
use serde::{Deserialize, Serialize};
use tch::{nn, Tensor};

cuqds_plugins_torch::network_plugin!(Tcn);

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default)]
pub struct Params {
    /// Channels of every convolution (H, the width of the encoding).
    pub channels: usize,
    /// Kernel width; there are 3 layers, layer i dilated by 2^i.
    pub kernel: usize,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            channels: 32,
            kernel: 3,
        }
    }
}

pub struct Tcn(Vec<nn::Conv1D>);

impl Network for Tcn {
    type Params = Params;
    const SUMMARY: &'static str = "causal temporal convolutions over the history, K modes";

    fn check(p: &Params, c: &mut Checker) {
        c.at_least("channels", p.channels, 1);
        c.at_least("kernel", p.kernel, 1);
    }
    fn build(p: &Params, root: &nn::Path, _: &Dims) -> (Self, i64) {
        let (c, k) = (p.channels as i64, p.kernel as i64);
        let conv = |i: usize| {
            let mut cfg = nn::ConvConfig::default();
            (cfg.dilation, cfg.padding) = (1 << i, (k - 1) << i); // both sides
            let inputs = if i == 0 { Dims::STEP_FEATURES } else { c };
            nn::conv1d(root / format!("conv{i}"), inputs, c, k, cfg)
        };
        (Tcn((0..3).map(conv).collect()), c)
    }
    fn encode(&self, x: &Input) -> Tensor {
        // The first L outputs of each convolution are the causal ones (step t sees
        // steps up to t); the encoding is the last step's, [B, C].
        let causal = |h: Tensor, c: &nn::Conv1D| h.apply(c).narrow(2, 0, x.rel.size()[1]).relu();
        let steps = x.steps().transpose(1, 2); // [B, 4, L]
        self.0.iter().fold(steps, causal).select(2, -1)
    }
}
