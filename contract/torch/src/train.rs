//! The training contract (SPEC §3 step 1, §5): tensors in, the paper's joint loss out.
//!
//! A gradient-trained base model implements [`TrainableModel`] and hands it out through
//! [`crate::TorchModel::trainable`]; an estimator with parameters that are trained
//! jointly with the base model implements [`JointLoss`] and hands it out through
//! [`crate::TorchEstimator::joint`]. The harness' trainer (`cuqds::train`) then minimises
//!
//! ```text
//! L = w1 · L1(theta) + w2 · L2(omega, theta)
//! ```
//!
//! where L1 is [`TrainableModel::loss`] (by default [`multimodal_loss`]) and L2 is
//! [`JointLoss::loss`], and steps the parameters of *both* var stores after every
//! minibatch. L2 receives the top-mode prediction as a tensor that is still attached
//! to the base model's graph, so that its gradient reaches theta through the residual
//! y − f(x) (this is how CUQDS changes the base model).
//!
//! Conventions:
//! * every tensor is `f32`; shapes are written `[B, …]` for a minibatch of B samples;
//! * coordinates are in the dataset's frame (agent-centric by default), metres;
//! * everything a plugin needs to predict after training lives in its var store
//!   (trainable variables and `*_no_train` buffers such as normalisation constants),
//!   because the trainer's checkpoints save and restore exactly the var stores;
//! * var stores are created on the CPU when the plugin is built; the trainer moves
//!   them with [`TrainableModel::to_device`] / [`JointLoss::to_device`];
//! * random initialisation must run inside [`with_seed`], which serialises access to
//!   libtorch's global generator so that equal seeds give equal weights even when
//!   several models are built concurrently (tests run in parallel threads). Models
//!   must not draw random numbers in `forward` (no dropout), so that training is a
//!   deterministic function of the seed on the CPU.
use cuqds_contract::{PluginError, PluginResult};
use cuqds_contract::{Predictions, Trajectories, D};
use std::sync::Mutex;
use tch::{nn, Device, Kind, Tensor};

/// One minibatch as tensors.
#[derive(Debug)]
pub struct Batch {
    /// `[B, L, 2]`.
    pub history: Tensor,
    /// `[B, J, 2]`; `None` when the batch is only predicted (no outcomes known).
    pub future: Option<Tensor>,
    /// `[B, M, L, 2]` neighbour histories (zero padding), when the data have them.
    pub neighbours: Option<Tensor>,
    /// `[B, M]` boolean, true where a neighbour slot is real.
    pub neighbour_mask: Option<Tensor>,
    /// J, the number of future steps to predict.
    pub pred_len: usize,
}

impl Batch {
    /// The samples `idx` of `data` (in that order) on `device`; `with_future` also
    /// copies the outcomes (training and validation losses need them).
    pub fn from_trajectories(
        data: &Trajectories,
        idx: &[usize],
        device: Device,
        with_future: bool,
    ) -> Batch {
        let (l, j) = (data.obs_len, data.pred_len);
        let b = idx.len() as i64;
        let gather = |src: &[f64], per: usize| -> Vec<f32> {
            let mut out = Vec::with_capacity(idx.len() * per);
            for &i in idx {
                out.extend(src[i * per..(i + 1) * per].iter().map(|&v| v as f32));
            }
            out
        };
        let history = Tensor::from_slice(&gather(&data.history, l * D))
            .view([b, l as i64, D as i64])
            .to_device(device);
        let future = with_future.then(|| {
            Tensor::from_slice(&gather(&data.future, j * D))
                .view([b, j as i64, D as i64])
                .to_device(device)
        });
        let (neighbours, neighbour_mask) = match &data.neighbours {
            Some(nb) if nb.max > 0 => {
                let m = nb.max;
                let hist = Tensor::from_slice(&gather(&nb.history, m * l * D))
                    .view([b, m as i64, l as i64, D as i64])
                    .to_device(device);
                let mut mask = Vec::with_capacity(idx.len() * m);
                for &i in idx {
                    mask.extend(nb.mask[i * m..(i + 1) * m].iter().copied());
                }
                let mask = Tensor::from_slice(&mask)
                    .view([b, m as i64])
                    .to_device(device);
                (Some(hist), Some(mask))
            }
            _ => (None, None),
        };
        Batch {
            history,
            future,
            neighbours,
            neighbour_mask,
            pred_len: j,
        }
    }

    /// B, the number of samples.
    pub fn len(&self) -> usize {
        self.history.size().first().copied().unwrap_or(0) as usize
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The output of a forward pass.
#[derive(Debug)]
pub struct Forward {
    /// `[B, K, J, 2]`.
    pub modes: Tensor,
    /// `[B, K]` unnormalised mode logits (probabilities are their softmax).
    pub logits: Tensor,
    /// `[B, H]` an encoding of the history, for estimator heads that build on it
    /// (e.g. the `direct` estimator); `None` if the model has none to offer.
    pub encoding: Option<Tensor>,
}

impl Forward {
    /// `[B, J, 2]` the most probable mode of each sample (first one wins a tie, as
    /// [`Predictions::top_mode`]). The selection is not differentiable, the gathered
    /// coordinates are: gradients flow into the chosen mode.
    pub fn top_mode(&self) -> Tensor {
        let idx = self.logits.argmax(-1, false);
        gather_mode(&self.modes, &idx)
    }
}

/// `"{model}: {what} has shape {got:?}, expected {expected}"`, a runtime failure.
pub fn shape_error(model: &str, what: &str, expected: String, got: Vec<i64>) -> PluginError {
    PluginError::runtime(format!(
        "{model}: {what} has shape {got:?}, expected {expected}"
    ))
}

/// Check a model's output for a batch of `b` samples and J = `pred_len`: modes
/// `[B, K, J, 2]` and logits `[B, K]` with one K (`k`, when the model declares it), and
/// with `finite` every value finite. The one check of every model's output: the
/// trainer runs it on every batch (values on the first), inference on every batch,
/// `torchscript` and `torch_export` on a dummy batch. The error names the model, the
/// stage (e.g. `training`, `inference`), and the expected and actual shapes, instead
/// of the libtorch panic a mismatched shape would cause in the loss.
pub fn check_output(
    model: &str,
    stage: &str,
    fwd: &Forward,
    b: usize,
    k: Option<usize>,
    pred_len: usize,
    finite: bool,
) -> PluginResult<()> {
    let (m, l) = (fwd.modes.size(), fwd.logits.size());
    let who = format!("model `{model}` ({stage})");
    let b = b as i64;
    let kname = k.map_or("K".to_string(), |k| k.to_string());
    let modes_ok = m.len() == 4
        && m[0] == b
        && m[1] >= 1
        && k.is_none_or(|k| m[1] == k as i64)
        && m[2] == pred_len as i64
        && m[3] == D as i64;
    if !modes_ok {
        return Err(shape_error(
            &who,
            "modes",
            format!("[{b}, {kname}, {pred_len}, {D}] = [B, K, J, 2]"),
            m,
        ));
    }
    let kk = m[1]; // K, as the modes have it
    if l != [b, kk] {
        return Err(shape_error(
            &who,
            "logits",
            format!("{:?} = [B, K] (K = {kk}, as the modes)", [b, kk]),
            l,
        ));
    }
    if finite {
        for (what, t) in [("modes", &fwd.modes), ("logits", &fwd.logits)] {
            if t.numel() > 0 && t.isfinite().all().int64_value(&[]) == 0 {
                return Err(PluginError::runtime(format!(
                    "{who}: {what} have non-finite values (NaN or infinite)"
                )));
            }
        }
    }
    Ok(())
}

/// Check a model's predictions of a whole split of `n` samples: K = `k` modes of
/// J = `pred_len` steps each (`[N, K, J, 2]` coordinates, `[N, K]` probabilities),
/// finite coordinates, finite non-negative probabilities. The inference check of
/// every model, also those that predict without tensors (`constant_velocity`,
/// `predictions`); errors name the model and the stage as [`check_output`]'s do.
pub fn check_predictions(
    model: &str,
    stage: &str,
    p: &Predictions,
    n: usize,
    k: usize,
    pred_len: usize,
) -> PluginResult<()> {
    let who = format!("model `{model}` ({stage})");
    let (got_k, got_j) = (p.modes_per_sample, p.pred_len);
    let shape = |m: usize, q: usize| format!("{m} coordinates and {q} probabilities");
    if (got_k, got_j) != (k, pred_len)
        || p.modes.len() != n * k * pred_len * D
        || p.probs.len() != n * k
    {
        return Err(PluginError::runtime(format!(
            "{who}: predictions of K = {got_k} modes of {got_j} steps ({}), expected \
             [{n}, {k}, {pred_len}, {D}] = [N, K, J, 2] with K = modes = {k} ({})",
            shape(p.modes.len(), p.probs.len()),
            shape(n * k * pred_len * D, n * k)
        )));
    }
    if let Some(i) = p.modes.iter().position(|v| !v.is_finite()) {
        let sample = i / (k * pred_len * D).max(1);
        return Err(PluginError::runtime(format!(
            "{who}: sample {sample} has a non-finite coordinate ({})",
            p.modes[i]
        )));
    }
    if let Some(i) = p.probs.iter().position(|q| !(q.is_finite() && *q >= 0.0)) {
        return Err(PluginError::runtime(format!(
            "{who}: sample {} has mode probability {}, expected a finite number >= 0",
            i / k.max(1),
            p.probs[i]
        )));
    }
    Ok(())
}

/// Run a dummy batch of two samples of `obs_len` observed steps through an external
/// model (`call`) and check its output ([`check_output`]) against K = `k` modes of
/// `pred_len` steps: the check both `torchscript` and `torch_export` run once per
/// data shape.
pub fn check_dummy_batch(
    model: &str,
    obs_len: usize,
    pred_len: usize,
    k: usize,
    device: Device,
    call: impl FnOnce(&Batch) -> PluginResult<(Tensor, Tensor)>,
) -> PluginResult<()> {
    let batch = Batch {
        history: Tensor::zeros([2, obs_len as i64, 2], (Kind::Float, device)),
        future: None,
        neighbours: None,
        neighbour_mask: None,
        pred_len,
    };
    let (modes, logits) = tch::no_grad(|| call(&batch))?;
    let fwd = Forward {
        modes,
        logits,
        encoding: None,
    };
    let stage = "a dummy batch of 2 samples";
    check_output(model, stage, &fwd, 2, Some(k), pred_len, true)
}

impl Forward {
    /// The outputs of an external model (TorchScript, AOTInductor package) for `batch`,
    /// checked ([`check_output`], shapes only): `modes` `[B, K, J, 2]` and `logits`
    /// `[B, K]`; `model` names the model in the error.
    pub fn checked(
        model: &str,
        modes: Tensor,
        logits: Tensor,
        batch: &Batch,
        k: usize,
    ) -> PluginResult<Forward> {
        let fwd = Forward {
            modes,
            logits,
            encoding: None,
        };
        check_output(
            model,
            "forward",
            &fwd,
            batch.len(),
            Some(k),
            batch.pred_len,
            false,
        )?;
        Ok(fwd)
    }
}

/// `[B, J, 2]` mode `idx[b]` of `modes[b]` (`modes` `[B, K, J, 2]`, `idx` `[B]` int64).
pub fn gather_mode(modes: &Tensor, idx: &Tensor) -> Tensor {
    let s = modes.size();
    let (j, d) = (s[2], s[3]);
    let index = idx.view([-1, 1, 1, 1]).expand([-1, 1, j, d], false);
    modes.gather(1, &index, false).squeeze_dim(1)
}

/// L1 of SPEC §3 for multimodal models, averaged over the batch:
///
/// * regression: smooth-L1 (Huber, beta = 1 m) over the J × 2 coordinates of the
///   *winning* mode only — the mode with the smallest final displacement error, the
///   mode the minFDE metric picks (winner-takes-all keeps the modes diverse);
/// * classification: cross-entropy of the mode logits against the winner's index.
///
/// `future` is `[B, J, 2]`. The winner's index carries no gradient.
pub fn multimodal_loss(fwd: &Forward, future: &Tensor) -> Tensor {
    let winner = winner_by_fde(&fwd.modes, future);
    let best = gather_mode(&fwd.modes, &winner);
    let reg = best
        .smooth_l1_loss(future, tch::Reduction::None, 1.0)
        .sum_dim_intlist([2i64].as_slice(), false, Kind::Float)
        .mean(Kind::Float);
    let cls = fwd.logits.cross_entropy_for_logits(&winner);
    reg + cls
}

/// `[B]` int64: the mode with the smallest final displacement (first wins a tie).
pub fn winner_by_fde(modes: &Tensor, future: &Tensor) -> Tensor {
    tch::no_grad(|| {
        let last_pred = modes.select(2, -1); // [B, K, 2]
        let last_true = future.select(1, -1).unsqueeze(1); // [B, 1, 2]
        let fde = (last_pred - last_true).square().sum_dim_intlist(
            [-1i64].as_slice(),
            false,
            Kind::Float,
        );
        // argmin returns the first minimum on CPU and CUDA.
        fde.argmin(-1, false)
    })
}

/// Which mode an estimator's L2 is computed on, and so reaches with its gradient, in
/// joint training (issue 12). The paper uses the most probable mode, the one the
/// interval is built around.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelGrad {
    /// The top mode (the paper's choice): L2 pulls it towards the conditional mean.
    Top,
    /// The *winning* mode (the one L1 trains, by final displacement): L2 moves only the
    /// mode L1 moves, so the other modes keep their spread. During training sigma then
    /// fits the winner's error, smaller than the top mode's; an estimator that uses it
    /// should re-fit its scale on the top mode's held-out residuals afterwards.
    Winner,
    /// The top mode without gradient: omega is trained on the model's residuals only.
    None,
}

/// `[B, J, 2]` the residual y − mode an estimator's L2 uses in joint training: of the
/// top mode (`top`, attached or detached) or of the winner (see [`ModelGrad`]).
pub fn routed_residual(grad: ModelGrad, future: &Tensor, top: &Tensor, fwd: &Forward) -> Tensor {
    match grad {
        ModelGrad::Top => future - top,
        ModelGrad::None => future - top.detach(),
        ModelGrad::Winner => future - gather_mode(&fwd.modes, &winner_by_fde(&fwd.modes, future)),
    }
}

/// A base model trained by gradient descent through the harness' trainer.
///
/// Object-safe; reached through [`crate::TorchModel::trainable`].
pub trait TrainableModel: Send {
    /// The parameters (and buffers) saved in checkpoints and stepped by the optimiser.
    fn var_store(&self) -> &nn::VarStore;
    fn var_store_mut(&mut self) -> &mut nn::VarStore;
    /// The model's name in errors (its registry name). Default: `model`.
    fn name(&self) -> &str {
        "model"
    }
    /// Forward pass; `train` is true while training (models without train-only
    /// behaviour may ignore it).
    fn forward(&self, batch: &Batch, train: bool) -> PluginResult<Forward>;
    /// Back-propagate `loss` (computed from this model's latest [`forward`]) into
    /// the model's variables and whatever else it depends on. Default: autograd's
    /// `loss.backward()`. A model whose layers compute part of their gradient by hand
    /// (`gru`'s CPU recurrence) runs those stages here, after autograd's; the trainer
    /// therefore calls this, never `loss.backward()` itself.
    ///
    /// [`forward`]: TrainableModel::forward
    fn backward(&self, loss: &Tensor) {
        loss.backward()
    }
    /// L1 of the batch (`batch.future` is set). Default: [`multimodal_loss`].
    fn loss(&self, batch: &Batch, fwd: &Forward) -> PluginResult<Tensor> {
        let future = batch
            .future
            .as_ref()
            .ok_or_else(|| PluginError::runtime("a training batch without futures"))?;
        Ok(multimodal_loss(fwd, future))
    }
    /// Called once before training and before a checkpoint is loaded, with the
    /// training split: compute data-dependent constants (e.g. normalisation scales,
    /// stored as `*_no_train` variables) here. Default: nothing.
    fn prepare(&mut self, _train: &Trajectories) -> PluginResult<()> {
        Ok(())
    }
    /// Called after `prepare` only when the weights are **not** loaded from a cached
    /// checkpoint, before the first epoch (also when there are no epochs, e.g. a
    /// frozen model): data-dependent initial weights, such as a closed-form fit,
    /// belong here so that a cache hit does not recompute them. Default: nothing.
    fn initialise(&mut self, _train: &Trajectories) -> PluginResult<()> {
        Ok(())
    }
    /// Move the parameters to `device` (called before `prepare`).
    fn to_device(&mut self, device: Device) -> PluginResult<()> {
        self.var_store_mut().set_device(device);
        Ok(())
    }
    /// Whether the optimiser should step this model's parameters (false for a frozen
    /// user model: the trainer then only trains the estimator's joint loss, if any).
    fn trains(&self) -> bool {
        true
    }
    /// Predict a whole split in batches of `batch_size` (no gradients, eval mode).
    fn predict_batched(&self, data: &Trajectories, batch_size: usize) -> PluginResult<Predictions> {
        predict_batched(self, data, batch_size)
    }
}

/// The default inference loop of every [`TrainableModel`]: batched forward passes
/// without gradients; probabilities are the softmax of the logits.
pub fn predict_batched<M: TrainableModel + ?Sized>(
    model: &M,
    data: &Trajectories,
    batch_size: usize,
) -> PluginResult<Predictions> {
    let device = model.var_store().device();
    let n = data.len();
    let j = data.pred_len;
    let mut out = Predictions {
        modes_per_sample: 0,
        pred_len: j,
        modes: Vec::with_capacity(n * 6 * j * D),
        probs: Vec::with_capacity(n * 6),
    };
    let bs = batch_size.max(1);
    let idx: Vec<usize> = (0..n).collect();
    for chunk in idx.chunks(bs) {
        let batch = Batch::from_trajectories(data, chunk, device, false);
        let fwd = tch::no_grad(|| model.forward(&batch, false))?;
        check_output(model.name(), "inference", &fwd, chunk.len(), None, j, true)?;
        let k = fwd.modes.size()[1] as usize;
        out.modes_per_sample = k;
        let modes = fwd
            .modes
            .to_kind(Kind::Double)
            .to_device(Device::Cpu)
            .contiguous();
        let probs = fwd
            .logits
            .to_kind(Kind::Double)
            .softmax(-1, Kind::Double)
            .to_device(Device::Cpu)
            .contiguous();
        out.modes
            .extend(Vec::<f64>::try_from(modes.view([-1])).map_err(crate::torch_error)?);
        out.probs
            .extend(Vec::<f64>::try_from(probs.view([-1])).map_err(crate::torch_error)?);
    }
    Ok(out)
}

/// An estimator's loss L2, trained jointly with the base model (SPEC §5).
///
/// Object-safe; reached through [`crate::TorchEstimator::joint`]. The trainer calls, in
/// order: [`JointLoss::to_device`], [`JointLoss::prepare`] (training split, and the
/// base model in its initial state), then per minibatch [`JointLoss::loss`]; after
/// training (or after loading a checkpoint) [`JointLoss::finish`]. The estimator's
/// `Estimator::fit` and `sigma` follow as before.
pub trait JointLoss: Send {
    /// omega: the estimator's parameters and buffers (saved with the checkpoint).
    fn var_store(&self) -> &nn::VarStore;
    fn var_store_mut(&mut self) -> &mut nn::VarStore;
    /// Move the parameters to `device` (called first).
    fn to_device(&mut self, device: Device) -> PluginResult<()> {
        self.var_store_mut().set_device(device);
        Ok(())
    }
    /// Data-dependent setup before training and before a checkpoint is loaded (e.g.
    /// PCA inducing points of the standardised training histories).
    fn prepare(&mut self, _train: &Trajectories) -> PluginResult<()> {
        Ok(())
    }
    /// L2 of the batch, a scalar. `top` is `[B, J, 2]`, the base model's most probable
    /// mode, attached to the model's graph (its gradient reaches theta); `fwd` is the
    /// whole forward pass (modes, logits and the optional encoding); `batch.future`
    /// is set.
    fn loss(&self, batch: &Batch, top: &Tensor, fwd: &Forward) -> PluginResult<Tensor>;
    /// The trainer is done with omega: `trained` is true when it trained omega with
    /// the base model or loaded such a trained omega from the checkpoint, false when
    /// it prepared the hook but trained nothing (w2 = 0). An estimator keeps its
    /// jointly trained parameters only after `finish(true)`, and drops caches that
    /// depend on the parameters. Default: nothing.
    fn finish(&mut self, _trained: bool) -> PluginResult<()> {
        Ok(())
    }
    /// How the trainer steps omega. Default: [`JointOptimiser::Shared`], the model's
    /// optimiser settings (learning rate, schedule, weight decay), as the paper trains.
    fn optimiser(&self) -> JointOptimiser {
        JointOptimiser::Shared
    }
}

/// The optimiser of a joint loss' parameters (see [`JointLoss::optimiser`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum JointOptimiser {
    /// The training config's optimiser, learning rate, schedule and weight decay.
    Shared,
    /// Adam at a constant learning rate `lr` without weight decay: a few kernel
    /// hyperparameters should neither decay to zero nor follow the model's cosine.
    Own { lr: f64 },
}

/// Serialises use of libtorch's process-wide random generator.
static TORCH_RNG: Mutex<()> = Mutex::new(());

/// Run `f` with libtorch's global generator seeded by `seed`, holding a process-wide
/// lock so that no other [`with_seed`] caller draws from the generator meanwhile.
/// Use it around the random initialisation of a var store.
pub fn with_seed<T>(seed: u64, f: impl FnOnce() -> T) -> T {
    let _guard = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    // manual_seed takes an i64; keep all 64 bits.
    tch::manual_seed(seed as i64);
    f()
}

/// A seed for one plugin derived from the run seed and a label (so that the model
/// and the estimator draw different initial weights from the same run seed).
pub fn derive_seed(seed: u64, label: &str) -> u64 {
    // FNV-1a over the label, mixed with the seed (splitmix64 finaliser).
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in label.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    let mut z = seed ^ h;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Number of scalar parameters of a var store (trainable ones only).
pub fn parameter_count(vs: &nn::VarStore) -> usize {
    vs.trainable_variables().iter().map(|t| t.numel()).sum()
}

/// (variable, tensor) for every variable of `vs`, from `named` (a checkpoint file, a
/// cached fit), after checking that the names, their number and every shape match:
/// a mismatch means the tensors are of another network, and nothing is paired.
/// `what` names the source in the error.
pub fn pair_with_store(
    vs: &nn::VarStore,
    named: Vec<(String, Tensor)>,
    what: &str,
) -> PluginResult<Vec<(Tensor, Tensor)>> {
    let mut named: std::collections::HashMap<String, Tensor> = named.into_iter().collect();
    let vars = vs.variables();
    if named.len() != vars.len() {
        return Err(PluginError::runtime(format!(
            "{what} holds {} tensors, the network has {}",
            named.len(),
            vars.len()
        )));
    }
    let mut pairs = Vec::with_capacity(vars.len());
    for (name, var) in vars {
        let src = named
            .remove(&name)
            .ok_or_else(|| PluginError::runtime(format!("{what} has no tensor `{name}`")))?;
        if src.size() != var.size() {
            return Err(PluginError::runtime(format!(
                "{what}: `{name}` has shape {:?}, the network expects {:?}",
                src.size(),
                var.size()
            )));
        }
        pairs.push((var, src));
    }
    Ok(pairs)
}

/// Copy each source into its variable ([`pair_with_store`]), outside autograd, to the
/// variable's device and kind.
pub fn copy_pairs(pairs: impl IntoIterator<Item = (Tensor, Tensor)>) -> PluginResult<()> {
    tch::no_grad(|| {
        for (mut var, src) in pairs {
            var.f_copy_(&src.to_device(var.device()).to_kind(var.kind()))
                .map_err(crate::torch_error)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn winner_is_the_mode_with_smallest_final_displacement() {
        // Two modes, J = 2: mode 1 is further away on average but closer at the end.
        let modes =
            Tensor::from_slice(&[0.0f32, 0.0, 1.0, 0.0, 5.0, 0.0, 2.0, 0.0]).view([1, 2, 2, 2]);
        let future = Tensor::from_slice(&[0.0f32, 0.0, 2.0, 0.0]).view([1, 2, 2]);
        assert_eq!(winner_by_fde(&modes, &future).int64_value(&[0]), 1);
        let fwd = Forward {
            modes: modes.shallow_clone(),
            logits: Tensor::from_slice(&[3.0f32, 0.0]).view([1, 2]),
            encoding: None,
        };
        // top mode follows the logits, not the winner
        let top = fwd.top_mode();
        assert_eq!(
            Vec::<f32>::try_from(top.view([-1])).unwrap(),
            vec![0.0, 0.0, 1.0, 0.0]
        );
    }

    #[test]
    fn loss_trains_only_the_winner() {
        let modes = Tensor::from_slice(&[0.0f32, 0.0, 1.0, 0.0, 5.0, 0.0, 2.5, 0.0])
            .view([1, 2, 2, 2])
            .set_requires_grad(true);
        let logits = Tensor::zeros([1, 2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let future = Tensor::from_slice(&[0.0f32, 0.0, 2.0, 0.0]).view([1, 2, 2]);
        let fwd = Forward {
            modes: modes.shallow_clone(),
            logits: logits.shallow_clone(),
            encoding: None,
        };
        multimodal_loss(&fwd, &future).backward();
        let g = Vec::<f32>::try_from(modes.grad().view([-1])).unwrap();
        assert!(
            g[..4].iter().all(|&v| v == 0.0),
            "loser got a gradient: {g:?}"
        );
        assert!(g[4..].iter().any(|&v| v != 0.0));
        // cross-entropy pushes the winner's logit up
        let gl = Vec::<f32>::try_from(logits.grad().view([-1])).unwrap();
        assert!(gl[1] < 0.0 && gl[0] > 0.0, "{gl:?}");
    }

    /// Two modes of one sample: mode 0 is the most probable, mode 1 ends nearer the
    /// truth (the winner). `top` and `none` give the top mode's residual, with and
    /// without its gradient; `winner` the winner's, whose gradient reaches only it.
    #[test]
    fn routed_residual_picks_the_mode_and_its_gradient() {
        let future = Tensor::from_slice(&[0.0f32, 0.0, 2.0, 0.0]).view([1, 2, 2]);
        let run = |grad: ModelGrad| {
            let modes = Tensor::from_slice(&[0.0f32, 0.0, 1.0, 0.0, 5.0, 0.0, 2.5, 0.0])
                .view([1, 2, 2, 2])
                .set_requires_grad(true);
            let logits = Tensor::from_slice(&[1.0f32, 0.0]).view([1, 2]);
            let fwd = Forward {
                modes: modes.shallow_clone(),
                logits,
                encoding: None,
            };
            let e = routed_residual(grad, &future, &fwd.top_mode(), &fwd);
            let value = Vec::<f32>::try_from(e.view([-1])).unwrap();
            let g = if e.requires_grad() {
                e.square().sum(Kind::Float).backward();
                Vec::<f32>::try_from(modes.grad().view([-1])).unwrap()
            } else {
                vec![0.0; 8]
            };
            (value, g)
        };
        let (v, g) = run(ModelGrad::Top);
        assert_eq!(v, vec![0.0, 0.0, 1.0, 0.0]);
        assert!(
            g[..4].iter().any(|&x| x != 0.0) && g[4..].iter().all(|&x| x == 0.0),
            "{g:?}"
        );
        let (v, g) = run(ModelGrad::Winner);
        assert_eq!(v, vec![-5.0, 0.0, -0.5, 0.0]);
        assert!(
            g[..4].iter().all(|&x| x == 0.0) && g[4..].iter().any(|&x| x != 0.0),
            "{g:?}"
        );
        let (v, g) = run(ModelGrad::None);
        assert_eq!(v, vec![0.0, 0.0, 1.0, 0.0]);
        assert!(g.iter().all(|&x| x == 0.0));
    }

    #[test]
    fn with_seed_is_reproducible() {
        let a = with_seed(3, || Tensor::randn([4], (Kind::Float, Device::Cpu)));
        let b = with_seed(3, || Tensor::randn([4], (Kind::Float, Device::Cpu)));
        assert_eq!(
            Vec::<f32>::try_from(a).unwrap(),
            Vec::<f32>::try_from(b).unwrap()
        );
        assert_ne!(derive_seed(1, "model"), derive_seed(1, "estimator"));
    }
}
