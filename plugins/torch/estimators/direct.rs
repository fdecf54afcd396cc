//! `direct`: direct modelling of the uncertainty — the paper's "DM" ablation (SPEC §5).
//!
//! A small self-attention head over the history predicts log sigma² (one value, or one
//! per future step with `per_step`), trained with the Gaussian negative log-likelihood
//! of the base model's residual (the paper's "KLD loss"):
//! L2 = mean_i Σ_{j,d} [e_ijd² / (2 sigma_ij²) + ½ log sigma_ij² + ½ log 2π].
//!
//! ```text
//! history [B, L, 2] − last point, ÷ scale → Linear(2, d) + positional embedding [L, d]
//!   → multi-head self-attention (heads) + residual → LayerNorm → mean over time [B, d]
//!   → Linear(d, d) → ReLU → Linear(d, P) = log sigma²  (P = 1 or J)
//! ```
//!
//! The head reads the history itself rather than the base model's encoding, so it
//! works with any base model (trained jointly when the model is trainable; otherwise
//! fitted afterwards on the fixed model's training residuals) and predicts sigma from
//! the inputs alone at test time. At the defaults (d = 32, 4 heads, L = 20) it has
//! 6,113 parameters (measured by the trainer).
use super::residuals::top_mode_residuals;
use cuqds_contract::{
    defaults, BaseModel, Estimator, Plugin, PluginError, PluginResult, Predictions, Sigmas,
    Trajectories, D,
};
use cuqds_contract_torch::torch_error;
use cuqds_contract_torch::train::{
    copy_pairs, derive_seed, pair_with_store, routed_residual, with_seed, Batch, Forward,
    JointLoss, ModelGrad,
};
use cuqds_contract_torch::{FitState, TorchEstimator};
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

pub const PLUGIN: Plugin<dyn TorchEstimator> = Plugin {
    summary: "direct modelling (DM ablation): self-attention head predicting log sigma², Gaussian-NLL trained",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("width", p.width, 1);
        c.at_least("heads", p.heads, 1);
        c.require("heads", p.heads > 0 && p.width.is_multiple_of(p.heads.max(1)), "a divisor of width", p.heads);
        c.positive("fit_lr", p.fit_lr);
        c.at_least("fit_batch", p.fit_batch, 1);
        c.finish()?;
        Ok(Box::new(Direct::new(p, derive_seed(ctx.seed, "estimator"))))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// d, the attention width.
    pub width: usize,
    pub heads: usize,
    /// One sigma per future step.
    pub per_step: bool,
    /// Epochs over the training residuals when not trained jointly.
    pub fit_epochs: usize,
    pub fit_lr: f64,
    pub fit_batch: usize,
    /// Which mode L2's gradient reaches in joint training (`top`: the paper's).
    pub model_grad: ModelGrad,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            width: 32,
            heads: 4,
            per_step: false,
            fit_epochs: 5,
            fit_lr: 2e-3,
            fit_batch: 256,
            model_grad: ModelGrad::Top,
        }
    }
}

struct Net {
    embed: nn::Linear,
    pos: Tensor,
    q: nn::Linear,
    k: nn::Linear,
    v: nn::Linear,
    o: nn::Linear,
    norm: nn::LayerNorm,
    hidden: nn::Linear,
    out: nn::Linear,
    /// History scale (metres), a buffer set in `prepare`.
    scale: Tensor,
    heads: i64,
}

impl Net {
    fn new(vs: &nn::Path, l: i64, p: &Params, out: i64) -> Self {
        let d = p.width as i64;
        Net {
            embed: nn::linear(vs / "embed", D as i64, d, Default::default()),
            pos: vs.randn("pos", &[l, d], 0.0, 0.1),
            q: nn::linear(vs / "q", d, d, Default::default()),
            k: nn::linear(vs / "k", d, d, Default::default()),
            v: nn::linear(vs / "v", d, d, Default::default()),
            o: nn::linear(vs / "o", d, d, Default::default()),
            norm: nn::layer_norm(vs / "norm", vec![d], Default::default()),
            hidden: nn::linear(vs / "hidden", d, d, Default::default()),
            out: nn::linear(vs / "out", d, out, Default::default()),
            scale: vs.ones_no_train("scale", &[1]),
            heads: p.heads as i64,
        }
    }

    /// log sigma² `[B, P]` from histories `[B, L, 2]`.
    fn forward(&self, history: &Tensor) -> Tensor {
        let s = history.size();
        let (b, l) = (s[0], s[1]);
        let last = history.narrow(1, l - 1, 1);
        let x = self.embed.forward(&((history - last) / &self.scale)) + &self.pos;
        let d = x.size()[2];
        let h = self.heads;
        let split = |t: Tensor| t.view([b, l, h, d / h]).transpose(1, 2); // [B, h, L, d/h]
        let (q, k, v) = (
            split(self.q.forward(&x)),
            split(self.k.forward(&x)),
            split(self.v.forward(&x)),
        );
        let att =
            (q.matmul(&k.transpose(-2, -1)) / ((d / h) as f64).sqrt()).softmax(-1, Kind::Float);
        let ctx = att.matmul(&v).transpose(1, 2).contiguous().view([b, l, d]);
        let y = self.norm.forward(&(x + self.o.forward(&ctx)));
        self.out.forward(
            &self
                .hidden
                .forward(&y.mean_dim(1, false, Kind::Float))
                .relu(),
        )
    }
}

pub struct Direct {
    p: Params,
    seed: u64,
    vs: nn::VarStore,
    net: Option<Net>,
    /// The trainer trained the head jointly with the base model, or loaded it so
    /// trained (`JointLoss::finish`): `fit` then keeps it.
    trained_jointly: bool,
}

const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

impl Direct {
    pub fn new(p: Params, seed: u64) -> Self {
        Self {
            p,
            seed,
            vs: nn::VarStore::new(Device::Cpu),
            net: None,
            trained_jointly: false,
        }
    }

    fn build_net(&mut self, train: &Trajectories) {
        let (l, j) = (train.obs_len as i64, train.pred_len as i64);
        let out = if self.p.per_step { j } else { 1 };
        self.vs = nn::VarStore::new(self.vs.device());
        let root = self.vs.root();
        let mut net = with_seed(self.seed, || Net::new(&root, l, &self.p, out));
        // Scale: RMS of agent-relative history coordinates (a buffer, checkpointed).
        let n = train.len().max(1);
        let mut sq = 0.0;
        for i in 0..train.len() {
            let h = train.history_of(i);
            let (lx, ly) = (h[h.len() - 2], h[h.len() - 1]);
            for p in h.chunks_exact(D) {
                sq += (p[0] - lx).powi(2) + (p[1] - ly).powi(2);
            }
        }
        let rms = (sq / (n * train.obs_len * D) as f64).sqrt().max(1e-3) as f32;
        tch::no_grad(|| {
            net.scale
                .copy_(&Tensor::from_slice(&[rms]).to_device(net.scale.device()))
        });
        self.net = Some(net);
        self.trained_jointly = false;
    }

    fn nll(log_var: &Tensor, e: &Tensor) -> Tensor {
        // log_var [B, P] → [B, P or 1, 1] against e² [B, J, 2]
        let lv = log_var.unsqueeze(-1);
        let per = (e.square() / (lv.exp() * 2.0) + &lv * 0.5 + HALF_LN_2PI).sum_dim_intlist(
            &[1i64, 2][..],
            false,
            Kind::Float,
        );
        per.mean(Kind::Float)
    }

    fn log_var(&self, data: &Trajectories, idx: &[usize]) -> PluginResult<Tensor> {
        let net = self
            .net
            .as_ref()
            .ok_or_else(|| PluginError::runtime("direct: sigma requested before fit"))?;
        let b = Batch::from_trajectories(data, idx, self.vs.device(), false);
        Ok(net.forward(&b.history))
    }
}

impl JointLoss for Direct {
    fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
    fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }
    fn prepare(&mut self, train: &Trajectories) -> PluginResult<()> {
        self.build_net(train);
        Ok(())
    }
    fn loss(&self, batch: &Batch, top: &Tensor, fwd: &Forward) -> PluginResult<Tensor> {
        let net = self
            .net
            .as_ref()
            .ok_or_else(|| PluginError::runtime("direct: loss before prepare"))?;
        let future = batch
            .future
            .as_ref()
            .ok_or_else(|| PluginError::runtime("a training batch without futures"))?;
        let e = routed_residual(self.p.model_grad, future, top, fwd);
        Ok(Self::nll(&net.forward(&batch.history), &e))
    }
    fn finish(&mut self, trained: bool) -> PluginResult<()> {
        self.trained_jointly = trained;
        Ok(())
    }
}

impl Estimator for Direct {
    fn fit(
        &mut self,
        train: &Trajectories,
        _val: &Trajectories,
        model: &dyn BaseModel,
    ) -> PluginResult<()> {
        if self.net.is_some() && self.trained_jointly {
            return Ok(());
        }
        // Fit on the fixed base model's residuals.
        self.build_net(train);
        let preds = model.predict(train)?;
        let res = top_mode_residuals(train, &preds);
        let (n, j) = (train.len(), train.pred_len);
        let e_all = Tensor::from_slice(&res.iter().map(|&v| v as f32).collect::<Vec<_>>())
            .view([n as i64, j as i64, D as i64])
            .to_device(self.vs.device());
        let mut opt = nn::Adam::default()
            .build(&self.vs, self.p.fit_lr)
            .map_err(torch_error)?;
        let net = self.net.as_ref().expect("built above");
        let b = self.p.fit_batch;
        for epoch in 0..self.p.fit_epochs {
            // A deterministic permutation per epoch.
            let order: Vec<usize> = {
                use rand::{seq::SliceRandom, SeedableRng};
                let mut idx: Vec<usize> = (0..n).collect();
                idx.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(
                    self.seed ^ epoch as u64,
                ));
                idx
            };
            for chunk in order.chunks(b) {
                let batch = Batch::from_trajectories(train, chunk, self.vs.device(), false);
                let ids = Tensor::from_slice(&chunk.iter().map(|&i| i as i64).collect::<Vec<_>>())
                    .to_device(self.vs.device());
                let loss = Self::nll(&net.forward(&batch.history), &e_all.index_select(0, &ids));
                opt.backward_step(&loss);
            }
        }
        Ok(())
    }

    fn sigma(&self, data: &Trajectories, _preds: &Predictions) -> PluginResult<Option<Sigmas>> {
        let _g = tch::no_grad_guard();
        let mut values = Vec::new();
        let mut per = 1;
        let idx: Vec<usize> = (0..data.len()).collect();
        for chunk in idx.chunks(4096) {
            let lv = self.log_var(data, chunk)?;
            per = lv.size()[1] as usize;
            // sigma = exp(log_var / 2), clamped so that it stays finite and > 0.
            let s = (lv.to_kind(Kind::Double) * 0.5).clamp(-30.0, 30.0).exp();
            values.extend(
                Vec::<f64>::try_from(s.flatten(0, -1).to_device(Device::Cpu))
                    .map_err(torch_error)?,
            );
        }
        Ok(Some(Sigmas {
            per_sample: per,
            values,
        }))
    }
}
impl TorchEstimator for Direct {
    fn joint(&mut self) -> Option<&mut dyn JointLoss> {
        Some(self)
    }
    /// The head's variables after a post-hoc fit (its history scale included). After
    /// joint training `fit` keeps the trained head and there is nothing to cache.
    fn fit_state(&self) -> Option<FitState> {
        if self.trained_jointly || self.net.is_none() {
            return None;
        }
        let mut vars: FitState = self.vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        Some(
            vars.into_iter()
                .map(|(k, v)| (k, v.detach().to_device(Device::Cpu).copy()))
                .collect(),
        )
    }
    fn restore_fit(&mut self, train: &Trajectories, state: FitState) -> PluginResult<()> {
        // The head's shape comes from the data, as in `fit`; its values from the state.
        self.build_net(train);
        copy_pairs(pair_with_store(&self.vs, state, "direct: the cached fit")?)
    }
}
