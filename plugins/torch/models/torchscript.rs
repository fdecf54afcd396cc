//! `torchscript`: a user's model exported from PyTorch with `torch.jit.script` (or
//! `torch.jit.trace`) and saved with `.save(path)`.
//!
//! Input/output contract of the module's `forward`:
//!
//! ```text
//! forward(history: Tensor[B, L, 2] float32)                      (neighbours: false)
//! forward(history, neighbours: Tensor[B, M, L, 2] float32,
//!         mask: Tensor[B, M] bool)                                 (neighbours: true)
//!   -> (modes: Tensor[B, K, J, 2] float32, logits: Tensor[B, K] float32)
//! ```
//!
//! Coordinates are in the dataset's frame (agent-centric by default: the last
//! observed point is the origin), metres; the probabilities are `softmax(logits)`.
//! With `neighbours: true` and data without neighbours, `M = 0`. The module runs in
//! eval mode (dropout and batch-norm statistics frozen) during training too, which
//! keeps fine-tuning deterministic.
//!
//! The file is loaded when the config is checked (a missing or invalid file is a
//! configuration error). Once the data are known, a dummy batch of two samples checks
//! the output shapes against B, K (`modes`) and J, with a message naming the
//! expected and the actual shapes. Frozen by default: the trainer then only trains an
//! estimator's joint loss (if any). `trainable: true` fine-tunes every parameter of
//! the module with the joint loss L (checkpoints save them like any model's).
use cuqds_contract::{
    defaults, BaseModel, Plugin, PluginError, PluginResult, Predictions, Problems, Trajectories,
};
use cuqds_contract_torch::torch_error;
use cuqds_contract_torch::train::{Batch, Forward, TrainableModel};
use cuqds_contract_torch::TorchModel;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use tch::{nn, CModule, Device, IValue, Kind, Tensor, TrainableCModule};

pub const PLUGIN: Plugin<dyn TorchModel> = Plugin {
    summary:
        "a TorchScript model exported from PyTorch (frozen, or fine-tuned with trainable: true)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("modes", p.modes, 1);
        c.require(
            "path",
            !p.path.is_empty(),
            "the path of a TorchScript file",
            "an empty path",
        );
        c.finish()?;
        let path = ctx.resolve(&p.path);
        let loaded = Loaded::load(&path, Device::Cpu, p.trainable).map_err(|e| {
            Problems::one(
                cuqds_contract::params::join(&ctx.path, "path"),
                format!("cannot load the TorchScript file {}: {e}", path.display()),
            )
        })?;
        Ok(Box::new(TorchScript {
            p,
            path,
            loaded,
            checked: None,
        }))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// The TorchScript file (relative to the config file's directory).
    pub path: String,
    /// K, the number of modes the module returns (checked at load).
    pub modes: usize,
    /// Fine-tune the module's parameters with the joint loss (default: frozen).
    pub trainable: bool,
    /// Call `forward(history, neighbours, mask)` instead of `forward(history)`.
    pub neighbours: bool,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            path: String::new(),
            modes: 6,
            trainable: false,
            neighbours: false,
        }
    }
}

struct Loaded {
    vs: nn::VarStore,
    module: TrainableCModule,
}

impl Loaded {
    fn load(
        path: &std::path::Path,
        device: Device,
        trainable: bool,
    ) -> Result<Self, tch::TchError> {
        // Fail early with libtorch's message if the file is not TorchScript at all.
        drop(CModule::load_on_device(path, device)?);
        let mut vs = nn::VarStore::new(device);
        let mut module = TrainableCModule::load(path, vs.root())?;
        module.set_eval();
        if !trainable {
            vs.freeze();
        }
        Ok(Self { vs, module })
    }
}

pub struct TorchScript {
    p: Params,
    path: PathBuf,
    loaded: Loaded,
    /// (L, J) the output shapes were checked for.
    checked: Option<(usize, usize)>,
}

impl TorchScript {
    fn call(&self, batch: &Batch) -> PluginResult<(Tensor, Tensor)> {
        let mut args = vec![IValue::Tensor(batch.history.shallow_clone())];
        if self.p.neighbours {
            let b = batch.history.size()[0];
            let l = batch.history.size()[1];
            let dev = batch.history.device();
            let nb = batch
                .neighbours
                .as_ref()
                .map(|t| t.shallow_clone())
                .unwrap_or_else(|| Tensor::zeros([b, 0, l, 2], (Kind::Float, dev)));
            let mask = batch
                .neighbour_mask
                .as_ref()
                .map(|t| t.shallow_clone())
                .unwrap_or_else(|| Tensor::zeros([b, 0], (Kind::Bool, dev)));
            args.push(IValue::Tensor(nb));
            args.push(IValue::Tensor(mask));
        }
        let out = self.loaded.module.forward_is(&args).map_err(torch_error)?;
        match out {
            IValue::Tuple(mut v) if v.len() == 2 => {
                let logits = v.pop();
                let modes = v.pop();
                match (modes, logits) {
                    (Some(IValue::Tensor(m)), Some(IValue::Tensor(l))) => {
                        Ok((m.to_kind(Kind::Float), l.to_kind(Kind::Float)))
                    }
                    _ => Err(PluginError::runtime(
                        "TorchScript model: forward must return a tuple of two tensors (modes, logits)",
                    )),
                }
            }
            other => Err(PluginError::runtime(format!(
                "TorchScript model: forward must return a tuple (modes [B, K, J, 2], logits [B, K]), got {}",
                describe(&other)
            ))),
        }
    }

    /// Run a dummy batch of two samples and compare the output shapes.
    fn check_shapes(&self, obs_len: usize, pred_len: usize) -> PluginResult<()> {
        let dev = self.loaded.vs.device();
        let k = self.p.modes;
        cuqds_contract_torch::train::check_dummy_batch(
            "torchscript",
            obs_len,
            pred_len,
            k,
            dev,
            |b| self.call(b),
        )
    }
}

fn describe(v: &IValue) -> String {
    match v {
        IValue::Tensor(t) => format!("a single tensor of shape {:?}", t.size()),
        IValue::Tuple(v) => format!("a tuple of {} values", v.len()),
        IValue::None => "None".into(),
        _ => "a value that is not a tuple of tensors".into(),
    }
}

impl TrainableModel for TorchScript {
    fn name(&self) -> &str {
        "torchscript"
    }
    fn var_store(&self) -> &nn::VarStore {
        &self.loaded.vs
    }
    fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.loaded.vs
    }
    fn to_device(&mut self, device: Device) -> PluginResult<()> {
        if self.loaded.vs.device() != device {
            // Reload on the device: the module's own tensors move with it.
            self.loaded =
                Loaded::load(&self.path, device, self.p.trainable).map_err(torch_error)?;
            self.checked = None;
        }
        Ok(())
    }
    fn prepare(&mut self, train: &Trajectories) -> PluginResult<()> {
        let dims = (train.obs_len, train.pred_len);
        if self.checked != Some(dims) {
            self.check_shapes(dims.0, dims.1)?;
            self.checked = Some(dims);
        }
        Ok(())
    }
    fn forward(&self, batch: &Batch, _train: bool) -> PluginResult<Forward> {
        let (modes, logits) = self.call(batch)?;
        Forward::checked("torchscript", modes, logits, batch, self.p.modes)
    }
    fn trains(&self) -> bool {
        self.p.trainable
    }
}

impl BaseModel for TorchScript {
    fn modes(&self) -> usize {
        self.p.modes
    }
    fn predict(&self, data: &Trajectories) -> PluginResult<Predictions> {
        if self.checked != Some((data.obs_len, data.pred_len)) {
            self.check_shapes(data.obs_len, data.pred_len)?;
        }
        self.predict_batched(data, 1024)
    }
}
impl TorchModel for TorchScript {
    fn trainable(&mut self) -> Option<&mut dyn TrainableModel> {
        Some(self)
    }
}
