//! `spci`: the paper's SPCI baseline as an uncertainty estimator (SPEC §5): sigma_t is
//! predicted from the window of the last `window` observed residual magnitudes, in
//! stream order, by log-linear regression trained with the Gaussian NLL.
//!
//! * Magnitude of a step: r = sqrt(mean over the J×2 coordinates of e²), e = y − f(x)
//!   of the top mode; features are r / r̄ (r̄: the mean magnitude of the stream the
//!   head is fitted on) for the last `window` steps, newest first, padded with 1 until
//!   enough outcomes have been seen.
//! * sigma_t = r̄ · (softplus(a + b · features) + floor), fitted by minimising
//!   Σ_t [e_t·e_t / (2 sigma_t²) + JD log sigma_t].
//! * Post-hoc (`joint: false`), after the base model is trained, on the residuals of
//!   `fit_on`: `train` (default), the training stream in its time order, or
//!   `validation`, the held-out stream in its time order, whose window starts from the
//!   last training steps — out-of-sample residuals, from which the window's weights
//!   could learn how the error follows recent errors. The study (docs/uq-study.md)
//!   found `validation` worse on every dataset (interval-score skill −0.15 ± 0.09 on
//!   the synthetic stream against −0.02 ± 0.01 for `train`; 5,000 validation steps
//!   leave the 31 weights overfitted), hence the default.
//! * Jointly (`joint: true`, the paper's comparison: "an additional module whose
//!   structure is the same as the estimator in SPCI … and the KLD loss term"): the
//!   head's NLL is the joint loss L2, its residual keeps the base model's graph, so
//!   w2·L2 trains the base model too. Features come from the training stream as the
//!   trainer feeds it: sample i of a minibatch sees the magnitudes of the `window`
//!   training samples fed before it (detached), the earlier minibatches' last ones
//!   included — causal in training order. Only steps with gradient (training, not the
//!   trainer's validation loss) advance that window.
//! * Strictly causal at test: the pipeline asks [`OnlineEstimator::next_sigma`] for
//!   step t before passing step t's residual to `observe`, so sigma_t depends on
//!   outcomes of steps < t only. The window carries over from training to validation
//!   to test, which are consecutive in time.
use super::residuals::{magnitude, naive_residuals, top_mode_residuals};
use cuqds_contract::{
    defaults, BaseModel, Estimator, OnlineEstimator, Plugin, PluginError, PluginResult,
    Predictions, Sigmas, Stage, Trajectories, D,
};
use cuqds_contract_torch::torch_error;
use cuqds_contract_torch::train::{Batch, Forward, JointLoss};
use cuqds_contract_torch::{state_values, take_state, FitState, TorchEstimator};
use serde::{Deserialize, Serialize};
use std::cell::RefCell;
use std::collections::VecDeque;
use tch::{nn, nn::OptimizerConfig, Device, Kind, Tensor};

pub const PLUGIN: Plugin<dyn TorchEstimator> = Plugin {
    summary: "SPCI baseline: sigma_t from the last w residual magnitudes (causal), Gaussian-NLL trained (post-hoc or joint)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("window", p.window, 1);
        c.positive("lr", p.lr);
        c.positive("floor", p.floor);
        c.finish()?;
        Ok(Box::new(SpciEstimator::new(p)))
    },
};

/// The stream a post-hoc fit uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitOn {
    Train,
    Validation,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// w: past residual magnitudes used as features.
    pub window: usize,
    /// Full-batch Adam steps of a post-hoc fit.
    pub steps: usize,
    pub lr: f64,
    /// Relative floor of sigma (in units of the mean magnitude r̄).
    pub floor: f64,
    /// Train the head with the base model under the Gaussian-NLL ("KLD") term.
    pub joint: bool,
    /// The residuals of a post-hoc fit (also used when `joint` cannot apply: a frozen
    /// model or w2 = 0).
    pub fit_on: FitOn,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            window: 30,
            steps: 300,
            lr: 0.05,
            floor: 1e-3,
            joint: false,
            fit_on: FitOn::Train,
        }
    }
}

/// The head's variables in joint training (f64, in `SpciEstimator::vs`), and its
/// training-order window.
struct JointHead {
    bias: Tensor,
    weights: Tensor,
    /// The last `window` training magnitudes / r̄ fed to `loss`, newest last.
    window: RefCell<VecDeque<f64>>,
}

pub struct SpciEstimator {
    p: Params,
    /// Mean magnitude r̄ of the fitted stream.
    scale: f64,
    bias: f64,
    weights: Vec<f64>,
    /// The last `window` magnitudes / r̄, newest last.
    recent: VecDeque<f64>,
    /// The joint head's var store (empty until `prepare`).
    vs: nn::VarStore,
    head: Option<JointHead>,
    /// The trainer trained the head jointly with the base model, or loaded it so
    /// trained (`JointLoss::finish`): `fit` then keeps it.
    trained_jointly: bool,
}

fn softplus(z: f64) -> f64 {
    if z > 30.0 {
        z
    } else {
        z.exp().ln_1p()
    }
}

/// softplus(z0) = 1: the head starts at sigma = r̄.
fn initial_bias() -> f64 {
    (1f64.exp() - 1.0).ln()
}

/// Causal feature rows `[n, w]` (newest first) for a stream of magnitudes / r̄ that
/// follows `before` (newest last), padded with 1.
fn causal_features(before: &[f64], stream: &[f64], w: usize) -> Vec<f64> {
    let all: Vec<f64> = before.iter().chain(stream).copied().collect();
    let start = before.len();
    let mut x = Vec::with_capacity(stream.len() * w);
    for t in 0..stream.len() {
        let now = start + t;
        for k in 0..w {
            x.push(if now > k { all[now - 1 - k] } else { 1.0 });
        }
    }
    x
}

/// The NLL Σ-per-sample mean of e² (`sq` `[n]`, in units of r̄²) under sigma `[n]`.
fn nll(sq: &Tensor, sigma: &Tensor, jd: usize) -> Tensor {
    (sq / (sigma.square() * 2.0) + sigma.log() * jd as f64).mean(Kind::Double)
}

impl SpciEstimator {
    pub fn new(p: Params) -> Self {
        Self {
            weights: vec![0.0; p.window],
            p,
            scale: 1.0,
            bias: 0.0,
            recent: VecDeque::new(),
            vs: nn::VarStore::new(Device::Cpu),
            head: None,
            trained_jointly: false,
        }
    }

    /// Features of the next step from the window, newest first, padded with 1.
    fn features(&self) -> Vec<f64> {
        let w = self.p.window;
        (0..w)
            .map(|k| {
                let n = self.recent.len();
                if k < n {
                    self.recent[n - 1 - k]
                } else {
                    1.0
                }
            })
            .collect()
    }

    fn push(&mut self, r: f64) {
        self.recent.push_back(r / self.scale);
        while self.recent.len() > self.p.window {
            self.recent.pop_front();
        }
    }

    fn sigma_now(&self) -> f64 {
        let z = self.bias
            + self
                .features()
                .iter()
                .zip(&self.weights)
                .map(|(f, w)| f * w)
                .sum::<f64>();
        self.scale * (softplus(z) + self.p.floor)
    }

    /// Fit the head post hoc on `stream`'s residuals (magnitudes `mags`, squared norms
    /// `sq`), whose window starts from `before` (raw magnitudes, newest last).
    fn fit_head(
        &mut self,
        before: &[f64],
        mags: &[f64],
        sq: &[f64],
        jd: usize,
    ) -> PluginResult<()> {
        let n = mags.len();
        self.scale = (mags.iter().sum::<f64>() / n.max(1) as f64).max(1e-9);
        let w = self.p.window;
        let norm = |m: &[f64]| m.iter().map(|v| v / self.scale).collect::<Vec<_>>();
        let x = causal_features(&norm(before), &norm(mags), w);
        let xt = Tensor::from_slice(&x).view([n as i64, w as i64]);
        let st = Tensor::from_slice(sq) / (self.scale * self.scale);
        let mut vs = nn::VarStore::new(Device::Cpu);
        let b = vs
            .root()
            .var_copy("bias", &Tensor::from_slice(&[initial_bias()]));
        let wt = vs.root().var_copy(
            "weights",
            &Tensor::zeros([w as i64], (Kind::Double, Device::Cpu)),
        );
        // Variables are created as f32; converting in place keeps the handles valid.
        vs.double();
        let mut opt = nn::Adam::default()
            .build(&vs, self.p.lr)
            .map_err(torch_error)?;
        for _ in 0..self.p.steps {
            let sigma = (xt.matmul(&wt) + &b).softplus() + self.p.floor;
            opt.backward_step(&nll(&st, &sigma, jd));
        }
        self.bias = b.double_value(&[0]);
        self.weights = Vec::<f64>::try_from(wt.detach()).unwrap_or_else(|_| vec![0.0; w]);
        Ok(())
    }

    /// sigma `[B]` (in units of r̄) of a training minibatch with magnitudes / r̄ `mags`
    /// `[B]` (detached), each sample seeing the `window` magnitudes fed before it.
    fn batch_sigma(&self, head: &JointHead, mags: &[f64]) -> Tensor {
        let w = self.p.window;
        let before: Vec<f64> = head.window.borrow().iter().copied().collect();
        let x = causal_features(&before, mags, w);
        let xt = Tensor::from_slice(&x)
            .view([mags.len() as i64, w as i64])
            .to_device(head.weights.device());
        (xt.matmul(&head.weights) + &head.bias).softplus() + self.p.floor
    }
}

fn squared_norms(res: &[f64], jd: usize) -> Vec<f64> {
    res.chunks_exact(jd)
        .map(|e| e.iter().map(|v| v * v).sum::<f64>())
        .collect()
}

impl JointLoss for SpciEstimator {
    fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
    fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }
    fn prepare(&mut self, train: &Trajectories) -> PluginResult<()> {
        // r̄ before any training: the magnitude of a constant-velocity extrapolation.
        let jd = train.pred_len * D;
        let res = naive_residuals(train);
        let mags: Vec<f64> = res.chunks_exact(jd).map(magnitude).collect();
        self.scale = (mags.iter().sum::<f64>() / mags.len().max(1) as f64).max(1e-9);
        let mut vs = nn::VarStore::new(self.vs.device());
        let bias = vs
            .root()
            .var_copy("bias", &Tensor::from_slice(&[initial_bias()]));
        let weights = vs.root().var_copy(
            "weights",
            &Tensor::zeros([self.p.window as i64], (Kind::Double, Device::Cpu)),
        );
        vs.double();
        self.vs = vs;
        self.head = Some(JointHead {
            bias,
            weights,
            window: RefCell::new(VecDeque::new()),
        });
        self.trained_jointly = false;
        Ok(())
    }
    fn loss(&self, batch: &Batch, top: &Tensor, _fwd: &Forward) -> PluginResult<Tensor> {
        let head = self
            .head
            .as_ref()
            .ok_or_else(|| PluginError::runtime("spci: loss before prepare"))?;
        let future = batch
            .future
            .as_ref()
            .ok_or_else(|| PluginError::runtime("a training batch without futures"))?;
        // The KLD / Gaussian-NLL term on the top mode's residual, attached to the model.
        let e = (future - top).to_kind(Kind::Double) / self.scale;
        let sq = e
            .square()
            .sum_dim_intlist(&[1i64, 2][..], false, Kind::Double); // [B]
        let jd = (e.size()[1] * e.size()[2]) as usize;
        let mags: Vec<f64> =
            Vec::<f64>::try_from((sq.detach() / jd as f64).sqrt().to_device(Device::Cpu))
                .map_err(torch_error)?;
        let sigma = self.batch_sigma(head, &mags);
        if top.requires_grad() {
            // A training step: these outcomes are now in the past of the next batch.
            let mut win = head.window.borrow_mut();
            win.extend(mags.iter().copied());
            while win.len() > self.p.window {
                win.pop_front();
            }
        }
        Ok(nll(&sq, &sigma, jd))
    }
    fn finish(&mut self, trained: bool) -> PluginResult<()> {
        self.trained_jointly = trained;
        Ok(())
    }
}

impl Estimator for SpciEstimator {
    fn fit(
        &mut self,
        train: &Trajectories,
        val: &Trajectories,
        model: &dyn BaseModel,
    ) -> PluginResult<()> {
        let jd = train.pred_len * D;
        let train_res = top_mode_residuals(train, &model.predict(train)?);
        let train_mags: Vec<f64> = train_res.chunks_exact(jd).map(magnitude).collect();
        let w = self.p.window;
        if let Some(head) = self.head.as_ref().filter(|_| self.trained_jointly) {
            self.bias = head.bias.double_value(&[0]);
            self.weights =
                Vec::<f64>::try_from(head.weights.detach()).unwrap_or_else(|_| vec![0.0; w]);
        } else if self.p.fit_on == FitOn::Validation && !val.is_empty() {
            let res = top_mode_residuals(val, &model.predict(val)?);
            let mags: Vec<f64> = res.chunks_exact(jd).map(magnitude).collect();
            let before = &train_mags[train_mags.len().saturating_sub(w)..];
            self.fit_head(before, &mags, &squared_norms(&res, jd), jd)?;
        } else {
            self.fit_head(&[], &train_mags, &squared_norms(&train_res, jd), jd)?;
        }
        // The window carries over into the validation stream, which follows in time.
        self.recent.clear();
        for &m in train_mags.iter().skip(train_mags.len().saturating_sub(w)) {
            self.push(m);
        }
        Ok(())
    }

    fn sigma(&self, data: &Trajectories, _: &Predictions) -> PluginResult<Option<Sigmas>> {
        // Without outcomes the best causal guess is the current window's prediction;
        // the pipeline uses `online()` instead, which sees outcomes step by step.
        Ok(Some(Sigmas::constant(data.len(), self.sigma_now())))
    }

    fn online(&mut self) -> Option<&mut dyn OnlineEstimator> {
        Some(self)
    }

    fn fit_report(&self) -> Vec<(String, f64)> {
        let mut r = vec![
            ("scale".to_string(), self.scale),
            ("bias".to_string(), self.bias),
            ("weight_sum".to_string(), self.weights.iter().sum()),
            (
                "weight_newest".to_string(),
                self.weights.first().copied().unwrap_or(0.0),
            ),
        ];
        r.push((
            "trained_jointly".to_string(),
            f64::from(u8::from(self.trained_jointly)),
        ));
        r
    }
}

impl TorchEstimator for SpciEstimator {
    fn joint(&mut self) -> Option<&mut dyn JointLoss> {
        if self.p.joint {
            Some(self)
        } else {
            None
        }
    }
    /// Everything `sigma`, the online interface and `fit_report` read after a fit.
    fn fit_state(&self) -> Option<FitState> {
        let t = |v: &[f64]| Tensor::from_slice(v);
        let recent: Vec<f64> = self.recent.iter().copied().collect();
        Some(vec![
            ("scale".into(), t(&[self.scale])),
            ("bias".into(), t(&[self.bias])),
            ("weights".into(), t(&self.weights)),
            ("recent".into(), t(&recent)),
            (
                "trained_jointly".into(),
                t(&[f64::from(u8::from(self.trained_jointly))]),
            ),
        ])
    }
    fn restore_fit(&mut self, _train: &Trajectories, mut state: FitState) -> PluginResult<()> {
        let mut take = |name| state_values(&take_state(&mut state, name)?);
        let (scale, bias) = (take("scale")?, take("bias")?);
        let (weights, recent) = (take("weights")?, take("recent")?);
        let jointly = take("trained_jointly")?;
        if scale.len() != 1 || bias.len() != 1 || jointly.len() != 1 {
            return Err(PluginError::runtime(
                "spci: a cached scalar is not one value",
            ));
        }
        if weights.len() != self.p.window || recent.len() > self.p.window {
            return Err(PluginError::runtime(format!(
                "spci: the cached fit has {} weights and {} recent magnitudes, the window is {}",
                weights.len(),
                recent.len(),
                self.p.window
            )));
        }
        (self.scale, self.bias, self.weights) = (scale[0], bias[0], weights);
        self.recent = recent.into();
        self.trained_jointly = jointly[0] != 0.0;
        Ok(())
    }
}

impl OnlineEstimator for SpciEstimator {
    fn begin_stream(&mut self, _stage: Stage) {}
    fn next_sigma(&mut self) -> Vec<f64> {
        vec![self.sigma_now()]
    }
    fn observe(&mut self, residual: &[f64]) {
        self.push(magnitude(residual));
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{golden_data, Stay};
    use super::*;

    fn fitted() -> SpciEstimator {
        let mut e = SpciEstimator::new(Params {
            window: 5,
            ..Params::default()
        });
        e.scale = 2.0;
        e.bias = 0.1;
        e.weights = vec![0.5, 0.2, 0.1, 0.05, 0.0];
        e
    }

    /// sigma along a stream of `outcomes`, from a copy of `e`'s online state.
    fn stream_sigmas(e: &SpciEstimator, outcomes: &[Vec<f64>]) -> Vec<f64> {
        let mut e = SpciEstimator {
            p: e.p.clone(),
            scale: e.scale,
            bias: e.bias,
            weights: e.weights.clone(),
            recent: e.recent.clone(),
            vs: nn::VarStore::new(Device::Cpu),
            head: None,
            trained_jointly: false,
        };
        e.begin_stream(Stage::Test);
        outcomes
            .iter()
            .map(|o| {
                let s = e.next_sigma()[0];
                e.observe(o);
                s
            })
            .collect()
    }

    /// Reversing the outcomes from step t on leaves sigma_0..=sigma_t unchanged.
    fn assert_causal(e: &SpciEstimator, n: usize) -> Vec<f64> {
        let outcomes: Vec<Vec<f64>> = (0..n)
            .map(|i| vec![((i * 7919) % 13) as f64 / 3.0, 1.0])
            .collect();
        let base = stream_sigmas(e, &outcomes);
        for t in [0, 1, n / 2, n - 1] {
            let mut shuffled = outcomes.clone();
            shuffled[t..].reverse();
            assert_eq!(
                base[..=t],
                stream_sigmas(e, &shuffled)[..=t],
                "sigma_{t} saw a future outcome"
            );
        }
        base
    }

    #[test]
    fn sigma_is_causal_shuffling_future_outcomes_changes_nothing() {
        let base = assert_causal(&fitted(), 200);
        assert!(
            base.windows(2).any(|w| w[0] != w[1]),
            "sigma reacts to past outcomes"
        );
    }

    /// A joint head prepared on the test stream, with non-zero window weights (as
    /// joint training would leave them).
    fn joint_head() -> SpciEstimator {
        let mut e = SpciEstimator::new(Params {
            window: 5,
            joint: true,
            ..Params::default()
        });
        JointLoss::prepare(&mut e, &golden_data(50)).unwrap();
        let h = e.head.as_ref().unwrap();
        tch::no_grad(|| {
            h.weights
                .shallow_clone()
                .copy_(&Tensor::from_slice(&[0.5f64, 0.3, 0.2, 0.1, 0.05]));
        });
        e
    }

    /// In joint training, sample i of a minibatch sees only the magnitudes fed before
    /// it: changing sample k's outcome leaves sigma of samples ≤ k unchanged.
    #[test]
    fn joint_training_features_are_causal_in_training_order() {
        let e = joint_head();
        let h = e.head.as_ref().unwrap();
        let mags: Vec<f64> = (0..12).map(|i| 0.5 + ((i * 7) % 5) as f64 / 4.0).collect();
        let base = Vec::<f64>::try_from(e.batch_sigma(h, &mags)).unwrap();
        for k in [0usize, 3, 11] {
            let mut other = mags.clone();
            other[k] += 3.0;
            let s = Vec::<f64>::try_from(e.batch_sigma(h, &other)).unwrap();
            assert_eq!(
                base[..=k],
                s[..=k],
                "sigma up to sample {k} saw its outcome"
            );
            if k + 1 < mags.len() {
                assert!(s[k + 1] > base[k + 1], "the next sample sees sample {k}");
            }
        }
    }

    /// Only training steps (with gradient) advance the training-order window; the
    /// trainer's validation loss (no gradient) does not.
    #[test]
    fn only_training_steps_advance_the_window() {
        let e = joint_head();
        let data = golden_data(8);
        let batch = Batch::from_trajectories(&data, &(0..8).collect::<Vec<_>>(), Device::Cpu, true);
        let preds = Stay.predict(&data).unwrap();
        let top = Tensor::from_slice(&preds.modes.iter().map(|&v| v as f32).collect::<Vec<_>>())
            .view([8, 6, 2]);
        let fwd = Forward {
            modes: top.unsqueeze(1),
            logits: Tensor::zeros([8, 1], (Kind::Float, Device::Cpu)),
            encoding: None,
        };
        let len = |e: &SpciEstimator| e.head.as_ref().unwrap().window.borrow().len();
        let _ = e.loss(&batch, &top, &fwd).unwrap();
        assert_eq!(len(&e), 0, "a loss without gradient is not a training step");
        let top = top.set_requires_grad(true);
        let loss = e.loss(&batch, &top, &fwd).unwrap();
        assert!(loss.double_value(&[]).is_finite());
        assert_eq!(
            len(&e),
            5,
            "the window keeps the last `window` training magnitudes"
        );
        loss.backward();
        assert!(
            top.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0,
            "L2 reaches the base model"
        );
    }

    /// With `joint: true` the test stream is as causal as post hoc: `fit` takes the
    /// jointly trained head, and sigma_t never sees the outcome of step t or later.
    #[test]
    fn joint_sigma_is_causal_on_the_stream() {
        let mut e = joint_head();
        // The trainer says the head was trained (its weights are not `prepare`'s).
        JointLoss::finish(&mut e, true).unwrap();
        let data = golden_data(60);
        e.fit(&data, &golden_data(0), &Stay).unwrap();
        assert_eq!(e.weights[0], 0.5, "fit kept the jointly trained head");
        assert_causal(&e, 100);
    }

    #[test]
    fn larger_recent_residuals_give_larger_sigma() {
        let mut e = fitted();
        let s0 = e.next_sigma()[0];
        e.observe(&[10.0, 10.0]);
        assert!(e.next_sigma()[0] > s0);
    }
}
