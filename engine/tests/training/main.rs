//! Training: the trainer, the checkpoint cache, the joint-loss gradient, user models
//! and model quality, one module per topic under `engine/tests/training/` (one test
//! binary: each costs a link with libtorch). The per-model checks (shapes,
//! determinism, loss reduction, checkpoint round trip, parameter counts) are the model
//! suite, `engine/tests/models/main.rs`.
//!
//! Everything runs at one libtorch thread on small synthetic data (1–2 epochs).
#[path = "../common/mod.rs"]
mod common;

mod cache;
mod external;
mod joint;
mod quality;
mod trainer;

use common::*;
use cuqds::config::{self, Optimizer, TrainConfig};
use cuqds::pipeline::{self, CellResult, CellSink, RunOptions, StepColumns};
use cuqds_contract::{BaseModel, PluginResult, PluginSpec, Splits};
use cuqds_contract_torch::train::{Batch, Forward, JointLoss, TrainableModel};
use cuqds_contract_torch::TorchModel;
use cuqds_engine::train::CacheOptions;
use cuqds_engine::TorchBackend;
use cuqds_plugins::DATASETS;
use cuqds_plugins_torch::MODELS;
use std::collections::HashMap;
use std::path::Path;
use tch::{nn, Kind, Tensor};

/// A toy L2: Gaussian NLL of the top-mode residual with one learnable log-variance.
/// With `use_residual: false` it ignores the base model's prediction entirely.
struct ToyJoint {
    vs: nn::VarStore,
    log_var: Tensor,
    use_residual: bool,
    prepared: bool,
}

impl ToyJoint {
    fn new(use_residual: bool) -> Self {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let log_var = vs.root().zeros("log_var", &[1]);
        Self {
            vs,
            log_var,
            use_residual,
            prepared: false,
        }
    }
}

impl JointLoss for ToyJoint {
    fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
    fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }
    fn prepare(&mut self, _train: &cuqds_contract::Trajectories) -> PluginResult<()> {
        self.prepared = true;
        Ok(())
    }
    fn loss(&self, batch: &Batch, top: &Tensor, _fwd: &Forward) -> PluginResult<Tensor> {
        let future = batch.future.as_ref().unwrap();
        let sq = if self.use_residual {
            (future - top).square().mean(Kind::Float)
        } else {
            future.square().mean(Kind::Float)
        };
        Ok(sq / self.log_var.exp() + &self.log_var)
    }
}

/// Collects nothing: the tests read the returned results.
struct NoSink;
impl CellSink for NoSink {
    fn cell_done(&self, _: &CellResult, _: StepColumns) -> cuqds::Result<()> {
        Ok(())
    }
}

/// Parse an experiment with every plugin family checked (models included).
fn parse(
    yaml: &str,
    name: &str,
    dir: &Path,
) -> Result<cuqds::config::Experiment, cuqds_contract::Problems> {
    config::parse_with(yaml, name, dir, cuqds_engine::families())
}

const EXPERIMENT: &str = "
seed: 3
dataset: {name: synthetic, params: {train: 400, val: 150, test: 150, obs_len: 8, pred_len: 12}}
model: {name: mlp, params: {hidden: [32]}}
estimator: {name: constant}
train: {epochs: 2, batch_size: 64, device: cpu, threads: 1}
matrix:
  calibrator: [none, split_cp]
";

fn metrics_of(results: &[CellResult]) -> Vec<Vec<(String, Option<f64>)>> {
    results
        .iter()
        .map(|r| {
            r.metrics
                .0
                .iter()
                .map(|(k, v)| (k.clone(), *v))
                .collect::<Vec<_>>()
        })
        .collect()
}

fn train_json(run: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(run.join("training/000/train.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}
