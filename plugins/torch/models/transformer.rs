//! `transformer`: temporal self-attention over the history plus attention from the
//! agent to its neighbours, in the spirit of HiVT's local encoder (a compact
//! re-implementation of that family, **not** the published network: no lane graph,
//! no rotation-invariant embedding, no global interaction module).
//!
//! ```text
//! per step: [position − last point, velocity·(L−1)] ÷ hist_scale → Linear(4, d) + learned
//!   position embedding                                               [B, L, d]
//!   → `layers` × { multi-head self-attention (`heads`) + residual + LayerNorm,
//!                   feed-forward d → 2d → d (ReLU) + residual + LayerNorm }
//!   → agent token = the last step's token + Linear(L·d, d)(all L tokens)   [B, d]
//!   → neighbours (when the data have them): each neighbour's history relative to the
//!     agent's last point, flattened, ÷ hist_scale → Linear(2L, d) → ReLU; the agent
//!     token attends to [a learned "no neighbour" token, neighbours] (padding masked)
//!     + residual + LayerNorm                                  encoding [B, d]
//!   → K regression heads Linear(d, J·2) (starting at zero), + anchor_k, × future_scale
//!     + constant-velocity extrapolation + last point (`nets::Prior`) modes [B, K, J, 2]
//!   → mode classifier Linear(d, K)                                   logits [B, K]
//! ```
//!
//! The "no neighbour" token keeps the softmax defined for agents without neighbours.
//! No dropout (training stays a deterministic function of the seed). At the defaults
//! (`dim: 32`, `heads: 2`, `layers: 1`, K = 6) and L = 20, J = 30 it has **47,566**
//! parameters (the neighbour branch included, used or not). Normalisation, prior,
//! heads and the plugin scaffolding come from `network::Model`.
use super::network::{Dims, Input, Network};
use cuqds_contract::{Checker, D};
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

crate::network_plugin!(Transformer);

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default)]
pub struct Params {
    /// Model width d.
    pub dim: usize,
    /// Attention heads (d must be a multiple).
    pub heads: usize,
    /// Temporal self-attention layers.
    pub layers: usize,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            dim: 32,
            heads: 2,
            layers: 1,
        }
    }
}

/// Multi-head attention projections.
struct Attention {
    q: nn::Linear,
    k: nn::Linear,
    v: nn::Linear,
    o: nn::Linear,
    heads: i64,
}

impl Attention {
    fn new(p: nn::Path, d: i64, heads: i64) -> Self {
        let l = |n: &str| nn::linear(&p / n, d, d, Default::default());
        Self {
            q: l("q"),
            k: l("k"),
            v: l("v"),
            o: l("o"),
            heads,
        }
    }
    /// `xq` `[B, Tq, d]` attends to `xkv` `[B, Tk, d]`; `mask` `[B, Tk]` (true = keep).
    fn apply(&self, xq: &Tensor, xkv: &Tensor, mask: Option<&Tensor>) -> Tensor {
        let (b, tq, d) = (xq.size()[0], xq.size()[1], xq.size()[2]);
        let tk = xkv.size()[1];
        let dh = d / self.heads;
        let split = |x: Tensor, t: i64| x.view([b, t, self.heads, dh]).transpose(1, 2);
        let q = split(self.q.forward(xq), tq);
        let k = split(self.k.forward(xkv), tk);
        let v = split(self.v.forward(xkv), tk);
        let mut att = q.matmul(&k.transpose(-2, -1)) / (dh as f64).sqrt();
        if let Some(m) = mask {
            // A large negative number rather than -inf: never NaN.
            att = att.masked_fill(&m.logical_not().view([b, 1, 1, tk]), -1e9);
        }
        let out = att
            .softmax(-1, Kind::Float)
            .matmul(&v)
            .transpose(1, 2)
            .contiguous()
            .view([b, tq, d]);
        self.o.forward(&out)
    }
}

struct Layer {
    att: Attention,
    ln1: nn::LayerNorm,
    ff1: nn::Linear,
    ff2: nn::Linear,
    ln2: nn::LayerNorm,
}

pub struct Transformer {
    embed: nn::Linear,
    pos: Tensor,
    layers: Vec<Layer>,
    readout: nn::Linear,
    nb_embed: nn::Linear,
    null: Tensor,
    nb_att: Attention,
    nb_ln: nn::LayerNorm,
}

/// A learned token initialised as N(0, 0.02²).
fn token(root: &nn::Path, name: &str, shape: &[i64]) -> Tensor {
    let init = nn::Init::Randn {
        mean: 0.0,
        stdev: 0.02,
    };
    root.var(name, shape, init)
}

impl Network for Transformer {
    type Params = Params;
    const SUMMARY: &'static str =
        "temporal self-attention over the history + agent-to-neighbour attention, K modes (trained)";
    const PREDICT_BATCH: usize = 2048;

    fn check(p: &Params, c: &mut Checker) {
        c.at_least("heads", p.heads, 1);
        c.at_least("layers", p.layers, 1);
        c.at_least("dim", p.dim, 1);
        c.require(
            "dim",
            p.heads > 0 && p.dim.is_multiple_of(p.heads),
            "a multiple of `heads`",
            p.dim,
        );
    }
    fn build(p: &Params, root: &nn::Path, dims: &Dims) -> (Self, i64) {
        let (d, h) = (p.dim as i64, p.heads as i64);
        let l = dims.obs_len as i64;
        let ln = |path: nn::Path| nn::layer_norm(path, vec![d], Default::default());
        let lin = |name: &str, i: i64, o: i64| nn::linear(root / name, i, o, Default::default());
        let embed = lin("embed", Dims::STEP_FEATURES, d);
        let pos = token(root, "pos", &[l, d]);
        let layers = (0..p.layers)
            .map(|i| {
                let lp = root / format!("layer{i}");
                Layer {
                    att: Attention::new(&lp / "att", d, h),
                    ln1: ln(&lp / "ln1"),
                    ff1: nn::linear(&lp / "ff1", d, 2 * d, Default::default()),
                    ff2: nn::linear(&lp / "ff2", 2 * d, d, Default::default()),
                    ln2: ln(&lp / "ln2"),
                }
            })
            .collect();
        let net = Transformer {
            embed,
            pos,
            layers,
            readout: lin("readout", l * d, d),
            nb_embed: lin("nb_embed", dims.flat(), d),
            null: token(root, "nb_null", &[1, 1, d]),
            nb_att: Attention::new(root / "nb_att", d, h),
            nb_ln: ln(root / "nb_ln"),
        };
        (net, d)
    }
    fn encode(&self, x: &Input) -> Tensor {
        let b = x.len();
        let mut t = self.embed.forward(&x.steps()) + &self.pos;
        for layer in &self.layers {
            t = layer.ln1.forward(&(&t + layer.att.apply(&t, &t, None)));
            let ff = layer.ff2.forward(&layer.ff1.forward(&t).relu());
            t = layer.ln2.forward(&(&t + ff));
        }
        // The agent token: the last step's token plus a learned linear readout of all
        // L tokens. The last token alone summarises the others by one softmax average
        // per head, a convex combination that cannot express differences between
        // steps (accelerations, turning); measured, it stayed at the loss of the
        // prior however wide or deep the encoder (dim 64, 2 layers included).
        let flat = t.view([b, -1]);
        let agent = (t.select(1, -1) + self.readout.forward(&flat)).unsqueeze(1); // [B, 1, d]
        let d = agent.size()[2];
        let null = self.null.expand([b, 1, d], false);
        let (keys, mask) = match (&x.batch.neighbours, &x.batch.neighbour_mask) {
            (Some(nb), Some(m)) if nb.size()[1] > 0 => {
                let (mm, l) = (nb.size()[1], nb.size()[2]);
                let rel_nb = (nb - x.last.unsqueeze(1)) / &x.norm.hist; // [B, M, L, 2]
                let tok = self
                    .nb_embed
                    .forward(&rel_nb.view([b, mm, l * D as i64]))
                    .relu();
                let keep = Tensor::ones([b, 1], (Kind::Bool, x.rel.device()));
                (
                    Tensor::cat(&[null, tok], 1),
                    Some(Tensor::cat(&[keep, m.shallow_clone()], 1)),
                )
            }
            _ => (null, None),
        };
        let agent = self
            .nb_ln
            .forward(&(&agent + self.nb_att.apply(&agent, &keys, mask.as_ref())));
        agent.squeeze_dim(1)
    }
}
