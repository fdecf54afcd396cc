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
//! parameters (the neighbour branch included, used or not).
use super::nets::{self, Core, Heads, Norm, Prior};
use cuqds_contract::{defaults, BaseModel, Plugin, PluginResult, Predictions, Trajectories, D};
use cuqds_contract_torch::train::{derive_seed, Batch, Forward, TrainableModel};
use cuqds_contract_torch::TorchModel;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

pub const PLUGIN: Plugin<dyn TorchModel> = Plugin {
    summary:
        "temporal self-attention over the history + agent-to-neighbour attention, K modes (trained)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("modes", p.modes, 1);
        c.at_least("heads", p.heads, 1);
        c.at_least("layers", p.layers, 1);
        c.at_least("dim", p.dim, 1);
        c.require(
            "dim",
            p.heads > 0 && p.dim.is_multiple_of(p.heads),
            "a multiple of `heads`",
            p.dim,
        );
        c.finish()?;
        Ok(Box::new(Transformer::new(
            p,
            derive_seed(ctx.seed, "model"),
        )))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// K, the number of modes.
    pub modes: usize,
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
            modes: 6,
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

struct Net {
    norm: Norm,
    prior: Prior,
    embed: nn::Linear,
    pos: Tensor,
    layers: Vec<Layer>,
    readout: nn::Linear,
    nb_embed: nn::Linear,
    null: Tensor,
    nb_att: Attention,
    nb_ln: nn::LayerNorm,
    heads: Heads,
    obs_len: usize,
}

pub struct Transformer {
    p: Params,
    core: Core<Net>,
}

impl Transformer {
    pub fn new(p: Params, seed: u64) -> Self {
        Self {
            p,
            core: Core::new("transformer", seed),
        }
    }
}

impl TrainableModel for Transformer {
    nets::core_var_store!();
    fn prepare(&mut self, train: &Trajectories) -> PluginResult<()> {
        let seed = self.core.seed();
        let net = self.core.build_once(|root| {
            let (d, h) = (self.p.dim as i64, self.p.heads as i64);
            let l = train.obs_len;
            let p = &self.p;
            {
                let ln = |path: nn::Path| nn::layer_norm(path, vec![d], Default::default());
                Net {
                    norm: Norm::new(&root / "norm"),
                    prior: Prior::new(&root / "anchors", p.modes, train.pred_len),
                    embed: nn::linear(&root / "embed", 4, d, Default::default()),
                    pos: root.var(
                        "pos",
                        &[l as i64, d],
                        nn::Init::Randn {
                            mean: 0.0,
                            stdev: 0.02,
                        },
                    ),
                    layers: (0..p.layers)
                        .map(|i| {
                            let lp = &root / format!("layer{i}");
                            Layer {
                                att: Attention::new(&lp / "att", d, h),
                                ln1: ln(&lp / "ln1"),
                                ff1: nn::linear(&lp / "ff1", d, 2 * d, Default::default()),
                                ff2: nn::linear(&lp / "ff2", 2 * d, d, Default::default()),
                                ln2: ln(&lp / "ln2"),
                            }
                        })
                        .collect(),
                    readout: nn::linear(&root / "readout", l as i64 * d, d, Default::default()),
                    nb_embed: nn::linear(&root / "nb_embed", (l * D) as i64, d, Default::default()),
                    null: root.var(
                        "nb_null",
                        &[1, 1, d],
                        nn::Init::Randn {
                            mean: 0.0,
                            stdev: 0.02,
                        },
                    ),
                    nb_att: Attention::new(&root / "nb_att", d, h),
                    nb_ln: ln(&root / "nb_ln"),
                    heads: Heads::new(&root / "heads", d, p.modes, train.pred_len),
                    obs_len: l,
                }
            }
        });
        nets::fit_scales_and_anchors(&net.norm, &net.prior, train, seed)
    }
    fn forward(&self, batch: &Batch, _train: bool) -> PluginResult<Forward> {
        let net = self.core.net()?;
        nets::check_pred_len(batch, net.heads.j, "transformer")?;
        let (rel, last) = net.norm.input(batch);
        let b = rel.size()[0];
        let mut x = net.embed.forward(&nets::step_features(&rel)) + &net.pos;
        for layer in &net.layers {
            x = layer.ln1.forward(&(&x + layer.att.apply(&x, &x, None)));
            let ff = layer.ff2.forward(&layer.ff1.forward(&x).relu());
            x = layer.ln2.forward(&(&x + ff));
        }
        // The agent token: the last step's token plus a learned linear readout of all
        // L tokens. The last token alone summarises the others by one softmax average
        // per head, a convex combination that cannot express differences between
        // steps (accelerations, turning); measured, it stayed at the loss of the
        // prior however wide or deep the encoder (dim 64, 2 layers included).
        let flat = x.view([b, -1]);
        let mut agent = (x.select(1, -1) + net.readout.forward(&flat)).unsqueeze(1); // [B, 1, d]
        let d = agent.size()[2];
        let null = net.null.expand([b, 1, d], false);
        let (keys, mask) = match (&batch.neighbours, &batch.neighbour_mask) {
            (Some(nb), Some(m)) if nb.size()[1] > 0 => {
                let mm = nb.size()[1];
                let rel_nb = (nb - last.unsqueeze(1)) / &net.norm.hist; // [B, M, L, 2]
                let tok = net
                    .nb_embed
                    .forward(&rel_nb.view([b, mm, (net.obs_len * D) as i64]))
                    .relu();
                let keep = Tensor::ones([b, 1], (Kind::Bool, rel.device()));
                (
                    Tensor::cat(&[null, tok], 1),
                    Some(Tensor::cat(&[keep, m.shallow_clone()], 1)),
                )
            }
            _ => (null, None),
        };
        agent = net
            .nb_ln
            .forward(&(&agent + net.nb_att.apply(&agent, &keys, mask.as_ref())));
        let enc = agent.squeeze_dim(1);
        let (modes, logits) = net.heads.apply(&enc);
        Ok(Forward {
            modes: net.prior.apply(&modes, batch, &net.norm),
            logits,
            encoding: Some(enc),
        })
    }
}

impl BaseModel for Transformer {
    fn modes(&self) -> usize {
        self.p.modes
    }
    fn predict(&self, data: &Trajectories) -> PluginResult<Predictions> {
        self.predict_batched(data, 2048)
    }
}
impl TorchModel for Transformer {
    fn trainable(&mut self) -> Option<&mut dyn TrainableModel> {
        Some(self)
    }
}
