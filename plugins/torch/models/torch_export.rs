//! `torch_export`: a user's model exported from today's PyTorch with `torch.export`
//! and compiled by AOTInductor into a `.pt2` package
//! (`torch._inductor.aoti_compile_and_package`); SPEC §1 (base models f(x) → K modes
//! with probabilities). `scripts/export_model.py` exports an example model this way
//! (and, for comparison, with `torch.jit.script` for the legacy `torchscript` plugin).
//!
//! Input/output contract (the same as the `torchscript` plugin's):
//!
//! ```text
//! forward(history: Tensor[B, L, 2] float32)                      (neighbours: false)
//! forward(history, neighbours: Tensor[B, M, L, 2] float32,
//!         mask: Tensor[B, M] bool)                                 (neighbours: true)
//!   -> (modes: Tensor[B, K, J, 2] float32, logits: Tensor[B, K] float32)
//! ```
//!
//! B must be exported as a dynamic dimension; predictions run in chunks of
//! `batch_size` samples. Coordinates are in the dataset's frame, metres; the
//! probabilities are `softmax(logits)`. With `neighbours: true` and data without
//! neighbours, `M = 0` (the package must accept that).
//!
//! A package holds compiled code for one device and one libtorch: it is frozen
//! (inference only, no fine-tuning) and runs only on the device it was compiled for
//! (`AOTI_DEVICE_KEY` in its metadata; a cuda package is loaded when the trainer moves
//! the model to `train.device: cuda`). Checked when the config is checked: the
//! metadata can be read, the PyTorch version the exporter recorded
//! (`cuqds.torch_version`) is the linked libtorch's, and `modes` agrees with
//! `cuqds.modes`. Once the data are known: L agrees with `cuqds.obs_len`, then a
//! dummy batch of two samples checks the output shapes against B, K and J, with a
//! message naming the expected and the actual shapes (as `torchscript`).
//!
//! libtorch's `AOTIModelPackageLoader` is C++; `torch_export_shim.cpp` (built by
//! `plugins/build.rs`) wraps it in a C interface that returns C++ exceptions as
//! error strings.
use cuqds_contract::{
    defaults, BaseModel, Plugin, PluginError, PluginResult, Predictions, Problems, Trajectories,
};
use cuqds_contract_torch::train::{Batch, Forward, TrainableModel};
use cuqds_contract_torch::TorchModel;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::ffi::{c_char, c_int, CStr, CString};
use std::path::{Path, PathBuf};
use tch::{nn, Device, Kind, Tensor};

pub const PLUGIN: Plugin<dyn TorchModel> = Plugin {
    summary: "a torch.export / AOTInductor .pt2 package from PyTorch (frozen; the current way to bring a PyTorch model)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("modes", p.modes, 1);
        c.at_least("batch_size", p.batch_size, 1);
        c.require("path", !p.path.is_empty(), "the path of a .pt2 package", "an empty path");
        if p.trainable {
            c.fail(
                "trainable",
                "a torch.export package is compiled code and cannot be fine-tuned: \
                 fine-tune in PyTorch and export again, or use the torchscript plugin \
                 with trainable: true",
            );
        }
        c.finish()?;
        let key = |k: &str| cuqds_contract::params::join(&ctx.path, k);
        let path = ctx.resolve(&p.path);
        let meta = Metadata::read(&path).map_err(|e| Problems::one(key("path"), e.to_string()))?;
        meta.check_version(&path)
            .map_err(|e| Problems::one(key("path"), e.to_string()))?;
        if let Some(k) = meta.usize("cuqds.modes") {
            if k != p.modes {
                return Err(Problems::one(
                    key("modes"),
                    format!(
                        "expected {k} (the package {} returns K = {k} modes, cuqds.modes in \
                         its metadata), got {}",
                        path.display(),
                        p.modes
                    ),
                ));
            }
        }
        if let Some(nb) = meta.get("cuqds.neighbours") {
            let nb = nb == "true";
            if nb != p.neighbours {
                return Err(Problems::one(
                    key("neighbours"),
                    format!(
                        "expected {nb} (the package {} was exported {} neighbours, \
                         cuqds.neighbours in its metadata), got {}",
                        path.display(),
                        if nb { "with" } else { "without" },
                        p.neighbours
                    ),
                ));
            }
        }
        let mut m = TorchExport {
            p,
            path,
            meta,
            package: None,
            vs: nn::VarStore::new(Device::Cpu),
            checked: None,
        };
        // A CPU package is loaded now (a broken one is a configuration error, as
        // in `torchscript`); a CUDA package when the trainer moves the model there.
        if m.meta.device() == "cpu" {
            m.package = Some(Package::load(&m.path, Device::Cpu).map_err(|e| {
                Problems::one(key("path"), e.to_string())
            })?);
        }
        Ok(Box::new(m))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// The `.pt2` package (relative to the config file's directory).
    pub path: String,
    /// K, the number of modes the model returns (checked at load).
    pub modes: usize,
    /// Call `forward(history, neighbours, mask)` instead of `forward(history)`.
    pub neighbours: bool,
    /// Samples per call of the compiled model when predicting a split.
    pub batch_size: usize,
    /// Must stay false: a package is inference only (accepted so that the error can
    /// say what to do instead).
    pub trainable: bool,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            path: String::new(),
            modes: 6,
            neighbours: false,
            batch_size: 1024,
            trainable: false,
        }
    }
}

/// Failures of the AOTInductor package interface.
#[derive(Debug, thiserror::Error)]
pub enum PackageError {
    #[error("cannot read the AOTInductor package {path}: {message}")]
    Metadata { path: String, message: String },
    #[error(
        "the AOTInductor package {path} was exported with PyTorch {package} \
         (cuqds.torch_version in its metadata), but cuqds runs libtorch {linked}: \
         export it again with the virtualenv's PyTorch (scripts/export_model.py)"
    )]
    Version {
        path: String,
        package: String,
        linked: String,
    },
    #[error(
        "the AOTInductor package {path} was compiled for {package} (AOTI_DEVICE_KEY in \
         its metadata), but the model runs on {device}: {hint}"
    )]
    Device {
        path: String,
        package: String,
        device: String,
        hint: &'static str,
    },
    #[error(
        "cannot load the AOTInductor package {path} on {device} (a package compiled by \
         another PyTorch version, or for another machine?): {message}"
    )]
    Load {
        path: String,
        device: String,
        message: String,
    },
    #[error("torch_export model {path}: {message}")]
    Run { path: String, message: String },
}

mod ffi {
    use std::ffi::{c_char, c_int};
    use torch_sys::C_tensor;

    /// `struct cuqds_aoti` of the shim: an owned `AOTIModelPackageLoader`.
    #[repr(C)]
    pub struct Aoti {
        _private: [u8; 0],
    }

    extern "C" {
        pub fn cuqds_aoti_torch_version() -> *const c_char;
        pub fn cuqds_aoti_free_string(s: *mut c_char);
        pub fn cuqds_aoti_metadata(
            path: *const c_char,
            model_name: *const c_char,
            err: *mut *mut c_char,
        ) -> *mut c_char;
        pub fn cuqds_aoti_load(
            path: *const c_char,
            model_name: *const c_char,
            device_index: c_int,
            err: *mut *mut c_char,
        ) -> *mut Aoti;
        pub fn cuqds_aoti_free(h: *mut Aoti);
        pub fn cuqds_aoti_run(
            h: *mut Aoti,
            inputs: *const *mut C_tensor,
            n_in: usize,
            outputs: *mut *mut C_tensor,
            max_out: usize,
            n_out: *mut usize,
            err: *mut *mut c_char,
        ) -> c_int;
    }
}

/// Take ownership of a malloc'd C string from the shim.
fn take_string(s: *mut c_char) -> String {
    if s.is_null() {
        return "(no message)".into();
    }
    // SAFETY: the shim returns NUL-terminated strings from malloc, freed here once.
    let out = unsafe { CStr::from_ptr(s) }.to_string_lossy().into_owned();
    unsafe { ffi::cuqds_aoti_free_string(s) };
    out
}

fn c_path(path: &Path) -> Result<CString, String> {
    CString::new(path.to_string_lossy().as_bytes())
        .map_err(|_| "the path contains a NUL byte".to_string())
}

/// The model name `aoti_compile_and_package` gives a single model in a package.
const MODEL_NAME: &CStr = c"model";

/// The libtorch version the harness is linked with (as `torch.__version__` without
/// the local `+cu…` tag).
pub fn linked_torch_version() -> String {
    // SAFETY: a static string literal in the shim.
    unsafe { CStr::from_ptr(ffi::cuqds_aoti_torch_version()) }
        .to_string_lossy()
        .into_owned()
}

/// A package's metadata: `AOTI_*` keys written by AOTInductor, `cuqds.*` keys by
/// `scripts/export_model.py` (optional: packages from elsewhere lack them).
#[derive(Debug, Clone)]
struct Metadata(HashMap<String, String>);

impl Metadata {
    fn read(path: &Path) -> Result<Self, PackageError> {
        let fail = |message: String| PackageError::Metadata {
            path: path.display().to_string(),
            message,
        };
        if !path.is_file() {
            return Err(fail("no such file".into()));
        }
        let cpath = c_path(path).map_err(fail)?;
        let mut err = std::ptr::null_mut();
        // SAFETY: valid C strings; the result and the error are owned C strings.
        let raw =
            unsafe { ffi::cuqds_aoti_metadata(cpath.as_ptr(), MODEL_NAME.as_ptr(), &mut err) };
        if raw.is_null() {
            return Err(fail(take_string(err)));
        }
        let text = take_string(raw);
        let map: HashMap<String, String> = text
            .split('\x1e')
            .filter(|r| !r.is_empty())
            .filter_map(|r| r.split_once('\x1f'))
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        if !map.contains_key("AOTI_DEVICE_KEY") {
            return Err(fail(
                "its metadata has no AOTI_DEVICE_KEY (not a package written by \
                 torch._inductor.aoti_compile_and_package?)"
                    .into(),
            ));
        }
        Ok(Self(map))
    }
    fn get(&self, k: &str) -> Option<&str> {
        self.0.get(k).map(String::as_str)
    }
    fn usize(&self, k: &str) -> Option<usize> {
        self.get(k).and_then(|v| v.parse().ok())
    }
    /// "cpu" or "cuda" (AOTInductor's device key).
    fn device(&self) -> &str {
        self.get("AOTI_DEVICE_KEY").unwrap_or("cpu")
    }
    fn check_version(&self, path: &Path) -> Result<(), PackageError> {
        let linked = linked_torch_version();
        match self.get("cuqds.torch_version") {
            Some(v) if v != linked => Err(PackageError::Version {
                path: path.display().to_string(),
                package: v.to_string(),
                linked,
            }),
            _ => Ok(()),
        }
    }
}

/// A loaded package (its compiled code extracted and opened) for one device.
struct Package {
    handle: std::ptr::NonNull<ffi::Aoti>,
    device: Device,
}

// SAFETY: the loader owns its runner and extracted files; nothing in it is tied to
// the thread that created it. `&Package` is only used through `run`, which the
// runner serialises (one model instance, callers wait for it).
unsafe impl Send for Package {}

impl Drop for Package {
    fn drop(&mut self) {
        // SAFETY: created by cuqds_aoti_load, freed once.
        unsafe { ffi::cuqds_aoti_free(self.handle.as_ptr()) }
    }
}

fn device_name(d: Device) -> String {
    match d {
        Device::Cpu => "cpu".into(),
        Device::Cuda(i) => format!("cuda:{i}"),
        other => format!("{other:?}"),
    }
}

impl Package {
    fn load(path: &Path, device: Device) -> Result<Self, PackageError> {
        let fail = |message: String| PackageError::Load {
            path: path.display().to_string(),
            device: device_name(device),
            message,
        };
        let cpath = c_path(path).map_err(fail)?;
        let index: c_int = match device {
            Device::Cuda(i) => i as c_int,
            _ => -1,
        };
        let mut err = std::ptr::null_mut();
        // SAFETY: valid C strings; on failure the shim returns NULL and an error.
        let h =
            unsafe { ffi::cuqds_aoti_load(cpath.as_ptr(), MODEL_NAME.as_ptr(), index, &mut err) };
        match std::ptr::NonNull::new(h) {
            Some(handle) => Ok(Self { handle, device }),
            None => Err(fail(take_string(err))),
        }
    }

    /// Run the compiled model; returns its output tensors.
    fn run(&self, inputs: &[Tensor]) -> Result<Vec<Tensor>, String> {
        const MAX_OUT: usize = 8;
        let ptrs: Vec<*mut torch_sys::C_tensor> =
            inputs.iter().map(|t| t.as_ptr() as *mut _).collect();
        let mut out = [std::ptr::null_mut::<torch_sys::C_tensor>(); MAX_OUT];
        let mut n_out = 0usize;
        let mut err = std::ptr::null_mut();
        // SAFETY: the inputs outlive the call (the shim copies the at::Tensor
        // handles); the outputs are fresh `new at::Tensor` that tch's Tensor owns
        // (its Drop deletes them).
        let rc = unsafe {
            ffi::cuqds_aoti_run(
                self.handle.as_ptr(),
                ptrs.as_ptr(),
                ptrs.len(),
                out.as_mut_ptr(),
                MAX_OUT,
                &mut n_out,
                &mut err,
            )
        };
        if rc != 0 {
            return Err(take_string(err));
        }
        Ok(out[..n_out]
            .iter()
            .map(|&p| unsafe { Tensor::from_ptr(p) })
            .collect())
    }
}

pub struct TorchExport {
    p: Params,
    path: PathBuf,
    meta: Metadata,
    /// Loaded for `vs`'s device; `None` until a CUDA package reaches its device.
    package: Option<Package>,
    /// Empty: the weights live in the package. Its device is where inputs go (the
    /// trainer moves it, and checkpoints of a frozen model are then empty).
    vs: nn::VarStore,
    /// (L, J) the output shapes were checked for.
    checked: Option<(usize, usize)>,
}

impl TorchExport {
    fn device_error(&self, device: Device) -> PackageError {
        let package = self.meta.device().to_string();
        PackageError::Device {
            path: self.path.display().to_string(),
            hint: if package == "cpu" {
                "export it again on the GPU (scripts/export_model.py --device cuda) or set train.device: cpu"
            } else {
                "set train.device: cuda on a GPU machine, or export it again for the CPU (scripts/export_model.py --device cpu)"
            },
            package,
            device: device_name(device),
        }
    }

    fn package(&self) -> PluginResult<&Package> {
        self.package
            .as_ref()
            .filter(|p| p.device == self.vs.device())
            .ok_or_else(|| PluginError::runtime(self.device_error(self.vs.device()).to_string()))
    }

    fn call(&self, batch: &Batch) -> PluginResult<(Tensor, Tensor)> {
        let package = self.package()?;
        let mut args = vec![batch.history.to_kind(Kind::Float).contiguous()];
        if self.p.neighbours {
            let b = batch.history.size()[0];
            let l = batch.history.size()[1];
            let dev = batch.history.device();
            let nb = batch
                .neighbours
                .as_ref()
                .map(|t| t.contiguous())
                .unwrap_or_else(|| Tensor::zeros([b, 0, l, 2], (Kind::Float, dev)));
            let mask = batch
                .neighbour_mask
                .as_ref()
                .map(|t| t.contiguous())
                .unwrap_or_else(|| Tensor::zeros([b, 0], (Kind::Bool, dev)));
            args.push(nb);
            args.push(mask);
        }
        // With its input checks on (see the shim), a package exported with AOTInductor's
        // default check_lowerbound rejects a dynamic size below 2: a batch of one sample
        // (the last chunk of a split, say) runs as two copies of it.
        let single = batch.history.size()[0] == 1;
        if single {
            args = args
                .into_iter()
                .map(|t| Tensor::cat(&[&t, &t], 0))
                .collect();
        }
        let shapes: Vec<String> = args.iter().map(|t| format!("{:?}", t.size())).collect();
        let out = package.run(&args).map_err(|message| {
            PluginError::runtime(
                PackageError::Run {
                    path: self.path.display().to_string(),
                    message: format!(
                        "the compiled model failed on inputs of shapes {} ({}): {message}",
                        shapes.join(", "),
                        if self.p.neighbours {
                            "history, neighbours, mask"
                        } else {
                            "history"
                        }
                    ),
                }
                .to_string(),
            )
        })?;
        let [mut modes, mut logits] = <[Tensor; 2]>::try_from(out).map_err(|out| {
            PluginError::runtime(format!(
                "torch_export model: forward must return a tuple (modes [B, K, J, 2], logits [B, K]), got {} tensors",
                out.len()
            ))
        })?;
        for (name, t) in [("modes", &modes), ("logits", &logits)] {
            if !matches!(
                t.kind(),
                Kind::Float | Kind::Double | Kind::Half | Kind::BFloat16
            ) {
                return Err(PluginError::runtime(format!(
                    "torch_export model: {name} has dtype {:?}, expected float32",
                    t.kind()
                )));
            }
        }
        if single {
            modes = modes.narrow(0, 0, 1);
            logits = logits.narrow(0, 0, 1);
        }
        Ok((modes.to_kind(Kind::Float), logits.to_kind(Kind::Float)))
    }

    /// Check L against the metadata, then run a dummy batch of two samples and compare
    /// the output shapes.
    fn check_shapes(&self, obs_len: usize, pred_len: usize) -> PluginResult<()> {
        if let Some(l) = self.meta.usize("cuqds.obs_len") {
            if l != obs_len {
                return Err(PluginError::runtime(format!(
                    "torch_export model: the data's histories have shape [B, {obs_len}, 2], \
                     the package {} expects [B, {l}, 2] (exported for L = {l} observed steps, \
                     cuqds.obs_len in its metadata): export it again with --obs-len {obs_len}",
                    self.path.display()
                )));
            }
        }
        let dev = self.vs.device();
        let k = self.p.modes;
        cuqds_contract_torch::train::check_dummy_batch(
            "torch_export",
            obs_len,
            pred_len,
            k,
            dev,
            |b| self.call(b),
        )
    }
}

impl TrainableModel for TorchExport {
    fn name(&self) -> &str {
        "torch_export"
    }
    fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
    fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }
    fn to_device(&mut self, device: Device) -> PluginResult<()> {
        let compiled_for = self.meta.device();
        let fits = match device {
            Device::Cpu => compiled_for == "cpu",
            Device::Cuda(_) => compiled_for == "cuda",
            _ => false,
        };
        if !fits {
            return Err(PluginError::runtime(self.device_error(device).to_string()));
        }
        if self.package.as_ref().map(|p| p.device) != Some(device) {
            self.package = None; // free the old runner first (device memory)
            self.package = Some(
                Package::load(&self.path, device)
                    .map_err(|e| PluginError::runtime(e.to_string()))?,
            );
            self.checked = None;
        }
        self.vs.set_device(device);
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
        Forward::checked("torch_export", modes, logits, batch, self.p.modes)
    }
    fn trains(&self) -> bool {
        false
    }
}

impl BaseModel for TorchExport {
    fn modes(&self) -> usize {
        self.p.modes
    }
    fn predict(&self, data: &Trajectories) -> PluginResult<Predictions> {
        if self.checked != Some((data.obs_len, data.pred_len)) {
            self.check_shapes(data.obs_len, data.pred_len)?;
        }
        self.predict_batched(data, self.p.batch_size)
    }
}

impl TorchModel for TorchExport {
    fn trainable(&mut self) -> Option<&mut dyn TrainableModel> {
        Some(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cuqds_contract::{BuildCtx, PluginSpec};

    fn build(yaml: &str) -> Result<Box<dyn TorchModel>, Problems> {
        let spec: PluginSpec = serde_yaml::from_str(yaml).unwrap();
        crate::MODELS.build(&spec, &BuildCtx::standalone("model"))
    }

    #[test]
    fn linked_version_is_the_virtualenvs() {
        let v = linked_torch_version();
        assert!(v.starts_with("2."), "{v}");
    }

    #[test]
    fn a_missing_or_invalid_package_is_a_configuration_error_naming_the_key() {
        let e = build("{name: torch_export, params: {path: /nonexistent/model.pt2}}")
            .err()
            .unwrap();
        assert_eq!(e.0[0].path, "model.params.path");
        assert!(e.0[0].message.contains("/nonexistent/model.pt2"), "{e}");
        // Not a zip archive at all: libtorch's loader throws; the shim returns it.
        let tmp = tempfile::tempdir().unwrap();
        let bad = tmp.path().join("bad.pt2");
        std::fs::write(&bad, b"not a package").unwrap();
        let e = build(&format!(
            "{{name: torch_export, params: {{path: {}}}}}",
            bad.display()
        ))
        .err()
        .unwrap();
        assert_eq!(e.0[0].path, "model.params.path");
        assert!(
            e.0[0]
                .message
                .starts_with("cannot read the AOTInductor package"),
            "{e}"
        );
    }

    #[test]
    fn trainable_and_empty_path_are_rejected_with_the_key() {
        let e = build("{name: torch_export, params: {path: '', trainable: true, batch_size: 0}}")
            .err()
            .unwrap();
        let paths: Vec<&str> = e.0.iter().map(|p| p.path.as_str()).collect();
        assert_eq!(
            paths,
            [
                "model.params.batch_size",
                "model.params.path",
                "model.params.trainable"
            ]
        );
        assert!(e.0[2].message.contains("torchscript"), "{e}");
    }
}
