//! Deliberately broken models in a test-only registry, each built on the `Network`
//! helper as a real model would be: the suite must fail each one in the check it
//! breaks, and the output check must name the model, the stage and both shapes in
//! training and at inference (never a libtorch panic).
use crate::common::*;
use crate::{check_model, Outcome};
use cuqds_contract::{PluginSpec, Registered, Registry};
use cuqds_contract_torch::TorchModel;
use cuqds_plugins_torch::models::nets::Heads;
use cuqds_plugins_torch::models::network::{Dims, Input, Network, Shared};
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::Tensor;

/// The parameters of every broken model: none of their own.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct NoParams {}

/// A one-layer encoder `[B, 2L] → [B, 16]`.
fn encoder(root: &nn::Path, dims: &Dims) -> nn::Linear {
    nn::linear(root / "enc", dims.flat(), 16, Default::default())
}

/// Heads that predict J − 1 steps: modes `[B, K, J − 1, 2]`.
pub mod wrong_shape {
    use super::*;
    cuqds_plugins_torch::network_plugin!(WrongShape);
    pub struct WrongShape {
        enc: nn::Linear,
        heads: Heads,
    }
    impl Network for WrongShape {
        type Params = NoParams;
        const SUMMARY: &'static str = "broken: J - 1 steps";
        const HEADS: bool = false;
        fn build(_: &NoParams, root: &nn::Path, d: &Dims) -> (Self, i64) {
            let heads = Heads::new(root / "heads", 16, d.modes, d.pred_len - 1);
            (
                Self {
                    enc: encoder(root, d),
                    heads,
                },
                16,
            )
        }
        fn encode(&self, x: &Input) -> Tensor {
            self.enc.forward(&x.flat()).relu()
        }
        fn decode(
            &self,
            enc: &Tensor,
            x: &Input,
            s: &Shared,
        ) -> cuqds_contract::PluginResult<(Tensor, Tensor)> {
            let (m, l) = self.heads.apply(enc);
            Ok((s.norm.output(&m, &x.last), l))
        }
    }
}

/// Depends on how many times it was built: two trainings with one seed differ.
pub mod nondeterministic {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};
    static BUILDS: AtomicUsize = AtomicUsize::new(0);
    cuqds_plugins_torch::network_plugin!(Nondeterministic);
    pub struct Nondeterministic {
        enc: nn::Linear,
        offset: f64,
    }
    impl Network for Nondeterministic {
        type Params = NoParams;
        const SUMMARY: &'static str = "broken: not a function of the seed";
        fn build(_: &NoParams, root: &nn::Path, d: &Dims) -> (Self, i64) {
            let offset = BUILDS.fetch_add(1, Ordering::SeqCst) as f64 * 0.01;
            (
                Self {
                    enc: encoder(root, d),
                    offset,
                },
                16,
            )
        }
        fn encode(&self, x: &Input) -> Tensor {
            self.enc.forward(&x.flat()).relu() + self.offset
        }
    }
}

/// Its outputs do not depend on its weights: training cannot lower the loss.
pub mod untrainable {
    use super::*;
    cuqds_plugins_torch::network_plugin!(Untrainable);
    pub struct Untrainable {
        enc: nn::Linear,
    }
    impl Network for Untrainable {
        type Params = NoParams;
        const SUMMARY: &'static str = "broken: outputs ignore the weights";
        const HEADS: bool = false;
        fn build(_: &NoParams, root: &nn::Path, d: &Dims) -> (Self, i64) {
            (
                Self {
                    enc: encoder(root, d),
                },
                16,
            )
        }
        fn encode(&self, x: &Input) -> Tensor {
            self.enc.forward(&x.flat()).relu()
        }
        fn decode(
            &self,
            enc: &Tensor,
            x: &Input,
            s: &Shared,
        ) -> cuqds_contract::PluginResult<(Tensor, Tensor)> {
            // Attached to the graph (the loss has a gradient) but multiplied by 0.
            let (b, k, j) = (x.len(), s.dims.modes as i64, s.dims.pred_len as i64);
            let zero = enc.sum(tch::Kind::Float) * 0.0;
            let scaled = Tensor::zeros([b, k, j, 2], (tch::Kind::Float, enc.device())) + &zero;
            let prior = s.prior.as_ref().expect("PRIOR is on");
            let logits = Tensor::zeros([b, k], (tch::Kind::Float, enc.device())) + zero;
            Ok((prior.apply(&scaled, x.batch, &s.norm), logits))
        }
    }
}

/// The test-only registry.
pub static BROKEN: Registry<dyn TorchModel> = Registry {
    family: "model",
    entries: &[
        Registered {
            name: "wrong_shape",
            plugin: wrong_shape::PLUGIN,
        },
        Registered {
            name: "nondeterministic",
            plugin: nondeterministic::PLUGIN,
        },
        Registered {
            name: "untrainable",
            plugin: untrainable::PLUGIN,
        },
    ],
};

/// The failure of `check` (with every one of `words`) the suite must find, as a line
/// for the runner's output.
fn expect(out: &Outcome, name: &str, check: &str, words: &[&str]) -> Result<String, String> {
    if out.failed(check, words) {
        let why = out.failures.iter().find(|(c, _)| *c == check).map(|f| &f.1);
        Ok(format!(
            "{name} fails {check}: {}",
            why.cloned().unwrap_or_default()
        ))
    } else {
        Err(format!(
            "`{name}` should fail `{check}` with {words:?}; the suite found {:?}",
            out.failures
        ))
    }
}

/// The suite fails each broken model in the check it breaks, and the output check
/// names the model, the stage and both shapes in training and at inference.
pub fn broken_models_fail_the_suite() -> Result<Vec<String>, String> {
    // The name comes from the module, as the registry's does.
    for n in BROKEN.names() {
        let mut m = BROKEN
            .build(&PluginSpec::named(n), &ctx("model", 0))
            .unwrap();
        let got = m.trainable().unwrap().name().to_string();
        if got != n {
            return Err(format!("model `{n}` calls itself `{got}`"));
        }
    }
    // small_data: 300 training samples in batches of 64, J = 12.
    let out = check_model(&BROKEN, "wrong_shape");
    let training = [
        "model `wrong_shape` (training)",
        "[64, 6, 11, 2]",
        "expected [64, K, 12, 2]",
    ];
    let mut found = vec![expect(&out, "wrong_shape", "shapes", &training)?];
    let out = check_model(&BROKEN, "nondeterministic");
    found.push(expect(
        &out,
        "nondeterministic",
        "determinism",
        &["same seed"],
    )?);
    let out = check_model(&BROKEN, "untrainable");
    found.push(expect(&out, "untrainable", "training", &["did not fall"])?);
    // At inference (a prepared, untrained model; 100 test samples).
    one_thread();
    let data = small_data(1);
    let mut m = BROKEN
        .build(&PluginSpec::named("wrong_shape"), &ctx("model", 0))
        .unwrap();
    m.trainable().unwrap().prepare(&data.train).unwrap();
    let err = m.predict(&data.test).unwrap_err().to_string();
    for w in [
        "model `wrong_shape` (inference)",
        "[100, 6, 11, 2]",
        "expected [100, K, 12, 2]",
    ] {
        if !err.contains(w) {
            return Err(format!("inference error {err:?} lacks {w:?}"));
        }
    }
    found.push(format!("wrong_shape at inference: {err}"));
    Ok(found)
}
