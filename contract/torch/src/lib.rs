//! # cuqds-contract-torch
//!
//! The part of the plugin contract that needs libtorch, kept out of `cuqds-contract`
//! so that datasets, scores, calibrators, metrics and outputs — and the CLI verbs that
//! use only them — never link or load libtorch:
//!
//! * [`TorchModel`]: a [`BaseModel`] as the model registry builds it, which may hand
//!   out its tensor interface ([`TrainableModel`]) to the harness' trainer;
//! * [`TorchEstimator`]: an [`Estimator`] as the estimator registry builds it, which
//!   may hand out a loss L2 trained jointly with the base model ([`JointLoss`]);
//! * [`train`]: the tensor interface itself (SPEC §3 step 1, §5).
//!
//! Model and estimator plugins implement the core trait (prediction, sigma) and this
//! one (training); after training the harness uses them as plain `dyn BaseModel` /
//! `dyn Estimator`.
pub mod train;

pub use cuqds_contract::{BaseModel, Estimator, PluginError};
use cuqds_contract::{PluginResult, Trajectories};
pub use train::{Batch, Forward, JointLoss, TrainableModel};

/// A base model (SPEC §1) as built by the `model` registry.
pub trait TorchModel: BaseModel {
    /// Gradient-trained models return their tensor interface here; the pipeline then
    /// trains them with the harness' trainer (joint loss, checkpoints, cache) instead
    /// of calling [`BaseModel::fit`]. Default: `None` (not trained by gradient).
    fn trainable(&mut self) -> Option<&mut dyn TrainableModel> {
        None
    }
}

/// An uncertainty estimator (SPEC §5) as built by the `estimator` registry.
pub trait TorchEstimator: Estimator {
    /// Estimators trained jointly with the base model (loss L2 of SPEC §3/§5) return
    /// their hook here; the trainer minimises w1·L1 + w2·L2 over both parameter sets.
    /// It is called before [`Estimator::fit`]. Default: `None` (nothing to train
    /// jointly; the estimator does not affect the base model's training).
    fn joint(&mut self) -> Option<&mut dyn JointLoss> {
        None
    }
    /// What the last [`Estimator::fit`] left, as named tensors (host numbers as f64
    /// tensors), so that the engine can cache the fit: a later run with the same model
    /// weights, data, specification and code restores it with [`Self::restore_fit`]
    /// instead of fitting again. Default: `None` (the fit runs in every run).
    fn fit_state(&self) -> Option<FitState> {
        None
    }
    /// Make this estimator, built and prepared as before that fit, what `fit` on
    /// `train` left: afterwards sigma, the online interface and
    /// [`Estimator::fit_report`] are as after the fit, bit for bit (the estimator
    /// suite checks it). Only called with a [`Self::fit_state`] of the same plugin.
    fn restore_fit(&mut self, _train: &Trajectories, _state: FitState) -> PluginResult<()> {
        Err(PluginError::runtime(
            "this estimator's fit cannot be restored (it has no fit_state)",
        ))
    }
}

/// An estimator's fitted state by name ([`TorchEstimator::fit_state`]).
pub type FitState = Vec<(String, tch::Tensor)>;

/// Take the tensor `name` out of a [`FitState`], or say which one is missing.
pub fn take_state(state: &mut FitState, name: &str) -> PluginResult<tch::Tensor> {
    let i = state
        .iter()
        .position(|(n, _)| n == name)
        .ok_or_else(|| PluginError::runtime(format!("the cached fit has no tensor `{name}`")))?;
    Ok(state.swap_remove(i).1)
}

/// The f64 values of a state tensor (any kind; converted).
pub fn state_values(t: &tch::Tensor) -> PluginResult<Vec<f64>> {
    Vec::<f64>::try_from(t.to_kind(tch::Kind::Double).flatten(0, -1)).map_err(torch_error)
}

/// libtorch's error as a plugin error (the core contract does not know libtorch).
pub fn torch_error(e: tch::TchError) -> PluginError {
    PluginError::runtime(format!("libtorch: {e}"))
}
