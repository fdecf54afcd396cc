//! `gpr`'s training loss L2, a Gaussian NLL of the top mode's residual e over its J·D
//! coordinates (module docs of [`super`]), and the joint-training hook that hands it
//! to the trainer (SPEC §3, §5): the trainer minimises w1·L1 + w2·L2.
use super::kernel::{log_r, GprKernel};
use super::params::{KernelOptimiser, Reduction, Variant};
use super::Gpr;
use crate::estimators::residuals::naive_residuals;
use cuqds_contract::{PluginError, PluginResult, Trajectories, D};
use cuqds_contract_torch::train::{routed_residual, Batch, Forward, JointLoss, JointOptimiser};
use tch::{nn, Kind, Tensor};

const LN_2PI: f64 = 1.837_877_066_409_345_5;

impl GprKernel {
    /// The paper's v_i = l1² mean_j r(x_i, v_j) + sigma_eps², `[B, P]`.
    fn paper_variance(&self, x: &Tensor) -> Tensor {
        let r = log_r(x, &self.inducing, &self.lengths())
            .exp()
            .mean_dim(1, false, Kind::Double); // [B]
        let (l1, eps) = (self.l1(), self.eps());
        r.unsqueeze(1) * l1.square().unsqueeze(0) + eps.square().unsqueeze(0)
    }

    /// L2 as an NLL: `x` `[B, F]` inputs, `e` `[B, J, 2]` residuals (may carry the
    /// base model's gradient). Per-step parameters give a variance per future step.
    pub fn loss(&self, x: &Tensor, e: &Tensor) -> PluginResult<Tensor> {
        let e = e.to_kind(Kind::Double);
        let v = match self.variant {
            Variant::Paper => self.paper_variance(x),
            Variant::Consistent => self.variance(x, true)?,
        };
        let p = v.size()[1];
        let sq = e.square().sum_dim_intlist(2, false, Kind::Double); // [B, J]
        let j = sq.size()[1];
        let (sq, per) = if p == 1 {
            (
                sq.sum_dim_intlist(1, true, Kind::Double),
                (j * D as i64) as f64,
            )
        } else {
            (sq, D as f64)
        };
        let nll = &sq / (&v * 2.0) + v.log() * (per / 2.0) + per / 2.0 * LN_2PI;
        let total = nll
            .sum_dim_intlist(1, false, Kind::Double)
            .mean(Kind::Double);
        Ok(match self.reduction {
            Reduction::Sum => total,
            Reduction::Mean => total / (j * D as i64) as f64,
        })
    }
}

/// Joint training (SPEC §3, §5): the trainer minimises w1·L1 + w2·L2 with this L2.
impl JointLoss for Gpr {
    fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
    fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }
    fn prepare(&mut self, train: &Trajectories) -> PluginResult<()> {
        Gpr::prepare(self, train, &naive_residuals(train))
    }
    fn loss(&self, batch: &Batch, top: &Tensor, fwd: &Forward) -> PluginResult<Tensor> {
        let k = self
            .kernel
            .as_ref()
            .ok_or_else(|| PluginError::runtime("gpr: loss before prepare"))?;
        let future = batch
            .future
            .as_ref()
            .ok_or_else(|| PluginError::runtime("a training batch without futures"))?;
        // e = y − f(x) keeps the graph of the mode `model_grad` names: L2's gradient
        // reaches the base model there.
        let e = routed_residual(self.r.model_grad, future, top, fwd);
        k.loss(&self.features.of_batch(&batch.history), &e)
    }
    fn finish(&mut self, trained: bool) -> PluginResult<()> {
        if let Some(k) = &self.kernel {
            k.invalidate();
        }
        self.trained_jointly = trained;
        Ok(())
    }
    fn optimiser(&self) -> JointOptimiser {
        match self.r.optimiser {
            KernelOptimiser::Shared => JointOptimiser::Shared,
            KernelOptimiser::Own => JointOptimiser::Own {
                lr: self.r.kernel_lr,
            },
        }
    }
}
