//! The optimiser set of one training: one optimiser per var store (the model's and the
//! joint-loss estimator's), stepped together after clipping the *global* gradient norm
//! over both, and the per-epoch learning-rate schedule.
//!
//! Adam(W) is per-parameter, so one optimiser per var store steps exactly as one over
//! their union would.
use super::TrainError;
use cuqds::config::{Optimizer, Schedule, TrainConfig};
use cuqds_contract_torch::train::{JointLoss, JointOptimiser, TrainableModel};
use tch::nn::{self, OptimizerConfig};
use tch::{Kind, Tensor};

/// Learning rate of `epoch` (0-based).
pub fn lr_at(cfg: &TrainConfig, epoch: usize) -> f64 {
    match cfg.schedule {
        Schedule::Cosine if cfg.epochs > 1 => {
            let t = epoch as f64 / (cfg.epochs - 1) as f64;
            cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1.0 + (std::f64::consts::PI * t).cos())
        }
        // One epoch: the cosine starts (and ends) at `lr`.
        Schedule::Cosine | Schedule::Constant => cfg.lr,
        Schedule::Step => cfg.lr * cfg.gamma.powi((epoch / cfg.step_epochs.max(1)) as i32),
    }
}

/// The optimisers of the trained var stores and the variables they step.
pub(super) struct OptimiserSet {
    /// Optimisers that follow the learning-rate schedule (`set_lr`).
    scheduled: Vec<nn::Optimizer>,
    /// A joint loss' own optimiser (`JointOptimiser::Own`): a constant learning rate.
    own: Vec<nn::Optimizer>,
    /// Every trainable variable of every optimiser, for the global gradient norm.
    vars: Vec<Tensor>,
    /// Clip the global gradient norm to this; 0 = off.
    grad_clip: f64,
}

impl OptimiserSet {
    /// Optimisers for the model (when it trains) and the joint loss (when it has
    /// trainable variables).
    pub fn new<'j>(
        model: &dyn TrainableModel,
        joint: Option<&(dyn JointLoss + 'j)>,
        cfg: &TrainConfig,
    ) -> Result<Self, TrainError> {
        let mut set = Self {
            scheduled: Vec::new(),
            own: Vec::new(),
            vars: Vec::new(),
            grad_clip: cfg.grad_clip,
        };
        if model.trains() {
            set.vars.extend(model.var_store().trainable_variables());
            set.scheduled.push(build(model.var_store(), cfg)?);
        }
        if let Some(j) = joint {
            let v = j.var_store().trainable_variables();
            if !v.is_empty() {
                set.vars.extend(v);
                match j.optimiser() {
                    JointOptimiser::Shared => set.scheduled.push(build(j.var_store(), cfg)?),
                    JointOptimiser::Own { lr } => {
                        set.own.push(nn::Adam::default().build(j.var_store(), lr)?)
                    }
                }
            }
        }
        Ok(set)
    }

    /// Nothing to optimise (a frozen model without a joint loss).
    pub fn is_empty(&self) -> bool {
        self.scheduled.is_empty() && self.own.is_empty()
    }

    pub fn set_lr(&mut self, lr: f64) {
        for o in self.scheduled.iter_mut() {
            o.set_lr(lr);
        }
    }

    /// One step on `loss`: zero the gradients, back-propagate through the model
    /// (`TrainableModel::backward`), clip, step.
    pub fn step(&mut self, loss: &Tensor, model: &dyn TrainableModel) {
        for o in self.scheduled.iter_mut().chain(self.own.iter_mut()) {
            o.zero_grad();
        }
        model.backward(loss);
        clip_global_norm(&self.vars, self.grad_clip);
        for o in self.scheduled.iter_mut().chain(self.own.iter_mut()) {
            o.step();
        }
    }
}

fn build(vs: &nn::VarStore, cfg: &TrainConfig) -> Result<nn::Optimizer, TrainError> {
    Ok(match cfg.optimizer {
        Optimizer::Adam => nn::Adam {
            wd: cfg.weight_decay,
            ..Default::default()
        }
        .build(vs, cfg.lr)?,
        Optimizer::AdamW => nn::AdamW {
            wd: cfg.weight_decay,
            ..Default::default()
        }
        .build(vs, cfg.lr)?,
    })
}

/// Global L2 norm of all gradients; scales them down to `max` if it is larger.
fn clip_global_norm(vars: &[Tensor], max: f64) -> f64 {
    tch::no_grad(|| {
        let grads: Vec<Tensor> = vars
            .iter()
            .map(|v| v.grad())
            .filter(|g| g.defined())
            .collect();
        if grads.is_empty() {
            return 0.0;
        }
        let sq: f64 = grads
            .iter()
            .map(|g| g.square().sum(Kind::Double).double_value(&[]))
            .sum();
        let norm = sq.sqrt();
        if max > 0.0 && norm > max {
            let f = max / (norm + 1e-6);
            for g in &grads {
                let _ = g.shallow_clone().f_mul_scalar_(f);
            }
        }
        norm
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedules() {
        let mut c = TrainConfig {
            epochs: 5,
            lr: 1.0,
            lr_min: 0.0,
            ..Default::default()
        };
        assert_eq!(lr_at(&c, 0), 1.0);
        assert!(lr_at(&c, 4).abs() < 1e-12);
        assert!((lr_at(&c, 2) - 0.5).abs() < 1e-12);
        c.schedule = Schedule::Step;
        c.step_epochs = 2;
        c.gamma = 0.5;
        assert_eq!(lr_at(&c, 1), 1.0);
        assert_eq!(lr_at(&c, 2), 0.5);
        c.schedule = Schedule::Constant;
        assert_eq!(lr_at(&c, 4), 1.0);
        let one = TrainConfig { epochs: 1, ..c };
        assert_eq!(
            lr_at(
                &TrainConfig {
                    schedule: Schedule::Cosine,
                    ..one
                },
                0
            ),
            1.0
        );
    }

    #[test]
    fn clipping_scales_the_global_norm_down_only() {
        let a = Tensor::from_slice(&[3.0f32]).set_requires_grad(true);
        let b = Tensor::from_slice(&[4.0f32]).set_requires_grad(true);
        let vars = [a.shallow_clone(), b.shallow_clone()];
        // d/dv of v²/2 is v: gradients (3, 4), global norm 5.
        (&a * &a / 2.0 + &b * &b / 2.0).sum(Kind::Float).backward();
        assert!((clip_global_norm(&vars, 10.0) - 5.0).abs() < 1e-6);
        assert_eq!(
            a.grad().double_value(&[0]),
            3.0,
            "under the limit: untouched"
        );
        assert!((clip_global_norm(&vars, 1.0) - 5.0).abs() < 1e-6);
        let clipped = (a.grad().square() + b.grad().square())
            .sqrt()
            .double_value(&[0]);
        assert!((clipped - 1.0).abs() < 1e-5, "{clipped}");
    }
}
