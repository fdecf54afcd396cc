//! Helpers shared by the engine's test binaries (`training`, `models`): small
//! synthetic data, plugin builders, a quiet trainer.
#![allow(dead_code)]
use cuqds::config::{DeviceChoice, TrainConfig};
use cuqds::progress::Progress;
use cuqds_contract::{BuildCtx, PluginSpec, Splits};
use cuqds_contract_torch::train::JointLoss;
use cuqds_contract_torch::TorchModel;
use cuqds_engine::train::{CacheOptions, Trainer};
use cuqds_plugins::DATASETS;
use cuqds_plugins_torch::MODELS;
use tch::nn;

pub const QUIET: Progress = Progress { quiet: true };

pub fn one_thread() {
    tch::set_num_threads(1);
}

pub fn ctx(path: &str, seed: u64) -> BuildCtx<'static> {
    BuildCtx {
        seed,
        ..BuildCtx::standalone(path)
    }
}

pub fn load_data(yaml: &str, seed: u64) -> Splits {
    let spec: PluginSpec = serde_yaml::from_str(yaml).unwrap();
    DATASETS
        .build(&spec, &ctx("dataset", seed))
        .unwrap()
        .load()
        .unwrap()
}

pub fn small_data(seed: u64) -> Splits {
    load_data(
        "{name: synthetic, params: {train: 300, val: 100, test: 100, obs_len: 8, pred_len: 12}}",
        seed,
    )
}

pub fn model(yaml: &str, seed: u64) -> Box<dyn TorchModel> {
    let spec: PluginSpec = serde_yaml::from_str(yaml).unwrap();
    MODELS.build(&spec, &ctx("model", seed)).unwrap()
}

pub fn quick_cfg() -> TrainConfig {
    TrainConfig {
        epochs: 2,
        batch_size: 64,
        lr: 1e-3,
        device: DeviceChoice::Cpu,
        threads: 1,
        ..Default::default()
    }
}

pub fn weights(vs: &nn::VarStore) -> Vec<(String, Vec<f32>)> {
    let mut v: Vec<(String, Vec<f32>)> = vs
        .variables()
        .into_iter()
        .map(|(k, t)| (k, Vec::<f32>::try_from(t.detach().flatten(0, -1)).unwrap()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// A trainer on the data set "small" with quiet progress.
pub fn trainer<'a>(
    cfg: &'a TrainConfig,
    seed: u64,
    model_spec: &'a PluginSpec,
    estimator_spec: &'a PluginSpec,
    cache: &'a CacheOptions,
) -> Trainer<'a> {
    Trainer {
        cfg,
        seed,
        dataset: "small",
        model_spec,
        estimator_spec,
        cache,
        progress: &QUIET,
        tag: "test",
    }
}

pub fn train_once(
    yaml: &str,
    seed: u64,
    cfg: &TrainConfig,
    data: &Splits,
    joint: Option<&mut dyn JointLoss>,
) -> (Box<dyn TorchModel>, cuqds_engine::train::TrainReport) {
    let mut m = model(yaml, seed);
    let spec: PluginSpec = serde_yaml::from_str(yaml).unwrap();
    let est = PluginSpec::named("toy");
    let cache = CacheOptions::default();
    let report = trainer(cfg, seed, &spec, &est, &cache)
        .run(
            m.trainable().expect("trainable"),
            joint,
            &data.train,
            &data.val,
        )
        .unwrap();
    (m, report)
}
