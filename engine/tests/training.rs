//! Training: determinism, checkpoint cache, the joint-loss gradient, user models.
//!
//! Everything runs at one libtorch thread on small synthetic data (1–2 epochs).
use cuqds::config::{self, DeviceChoice, Optimizer, TrainConfig};
use cuqds::pipeline::{self, CellResult, CellSink, RunOptions, StepColumns};
use cuqds::progress::Progress;
use cuqds_contract::{BaseModel, BuildCtx, PluginResult, PluginSpec, Splits};
use cuqds_contract_torch::train::{Batch, Forward, JointLoss, TrainableModel};
use cuqds_contract_torch::TorchModel;
use cuqds_engine::train::{CacheOptions, Trainer};
use cuqds_engine::TorchBackend;
use cuqds_plugins::DATASETS;
use cuqds_plugins_torch::MODELS;
use std::collections::HashMap;
use std::path::Path;
use tch::{nn, Kind, Tensor};

const QUIET: Progress = Progress { quiet: true };

fn one_thread() {
    tch::set_num_threads(1);
}

fn ctx(path: &str, seed: u64) -> BuildCtx<'static> {
    BuildCtx {
        seed,
        ..BuildCtx::standalone(path)
    }
}

fn load_data(yaml: &str, seed: u64) -> Splits {
    let spec: PluginSpec = serde_yaml::from_str(yaml).unwrap();
    DATASETS
        .build(&spec, &ctx("dataset", seed))
        .unwrap()
        .load()
        .unwrap()
}

fn small_data(seed: u64) -> Splits {
    load_data(
        "{name: synthetic, params: {train: 300, val: 100, test: 100, obs_len: 8, pred_len: 12}}",
        seed,
    )
}

fn model(yaml: &str, seed: u64) -> Box<dyn TorchModel> {
    let spec: PluginSpec = serde_yaml::from_str(yaml).unwrap();
    MODELS.build(&spec, &ctx("model", seed)).unwrap()
}

fn quick_cfg() -> TrainConfig {
    TrainConfig {
        epochs: 2,
        batch_size: 64,
        lr: 1e-3,
        device: DeviceChoice::Cpu,
        threads: 1,
        ..Default::default()
    }
}

fn weights(vs: &nn::VarStore) -> Vec<(String, Vec<f32>)> {
    let mut v: Vec<(String, Vec<f32>)> = vs
        .variables()
        .into_iter()
        .map(|(k, t)| (k, Vec::<f32>::try_from(t.detach().flatten(0, -1)).unwrap()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// A trainer on the data set "small" with quiet progress.
fn trainer<'a>(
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

fn train_once(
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

const TRAINED_MODELS: &[&str] = &[
    "{name: mlp, params: {hidden: [32]}}",
    "{name: linear, params: {fine_tune: true}}",
    "{name: gru, params: {hidden: 16}}",
    "{name: transformer, params: {dim: 16}}",
];

#[test]
fn same_seed_gives_identical_weights_and_losses() {
    one_thread();
    let data = small_data(1);
    let cfg = quick_cfg();
    for yaml in TRAINED_MODELS {
        let (mut a, ra) = train_once(yaml, 5, &cfg, &data, None);
        let (mut b, rb) = train_once(yaml, 5, &cfg, &data, None);
        let (mut c, _) = train_once(yaml, 6, &cfg, &data, None);
        let wa = weights(a.trainable().unwrap().var_store());
        assert_eq!(wa, weights(b.trainable().unwrap().var_store()), "{yaml}");
        assert_ne!(
            wa,
            weights(c.trainable().unwrap().var_store()),
            "{yaml}: seed ignored"
        );
        let losses = |r: &cuqds_engine::train::TrainReport| {
            r.epochs
                .iter()
                .map(|e| (e.train_loss, e.val_loss))
                .collect::<Vec<_>>()
        };
        assert_eq!(losses(&ra), losses(&rb));
        assert_eq!(ra.epochs.len(), 2);
        // Predictions (and hence every metric) are identical too.
        assert_eq!(
            a.predict(&data.test).unwrap(),
            b.predict(&data.test).unwrap(),
            "{yaml}"
        );
    }
}

#[test]
fn training_reduces_the_validation_loss() {
    one_thread();
    let data = small_data(2);
    let cfg = TrainConfig {
        epochs: 4,
        lr: 3e-3,
        ..quick_cfg()
    };
    for yaml in TRAINED_MODELS {
        let (_, r) = train_once(yaml, 1, &cfg, &data, None);
        let first = r.epochs.first().unwrap().val_loss;
        let last = r.epochs.last().unwrap().val_loss;
        assert!(last < first, "{yaml}: validation loss {first} -> {last}");
    }
}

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

#[test]
fn joint_loss_gradient_reaches_the_base_model() {
    one_thread();
    let data = small_data(3);
    // L2 alone (w1 = 0) and no weight decay: only L2's gradient can move theta.
    let cfg = TrainConfig {
        w1: 0.0,
        w2: 1.0,
        epochs: 1,
        optimizer: Optimizer::Adam,
        weight_decay: 0.0,
        ..quick_cfg()
    };
    let yaml = "{name: mlp, params: {hidden: [16]}}";
    let initial = {
        let mut m = model(yaml, 9);
        let tm = m.trainable().unwrap();
        tm.prepare(&data.train).unwrap();
        weights(tm.var_store())
    };
    let mut toy = ToyJoint::new(true);
    let (mut m, report) = train_once(yaml, 9, &cfg, &data, Some(&mut toy));
    assert!(toy.prepared);
    assert!(report.epochs[0].train_l2.is_finite());
    let after = weights(m.trainable().unwrap().var_store());
    assert_eq!(initial.len(), after.len());
    let moved: Vec<&String> = initial
        .iter()
        .zip(&after)
        .filter(|(a, b)| a.1 != b.1)
        .map(|(a, _)| &a.0)
        .collect();
    // The mode heads and the encoder receive L2's gradient through the residual.
    assert!(
        moved.iter().any(|n| n.contains("heads.modes")),
        "moved: {moved:?}"
    );
    assert!(
        moved.iter().any(|n| n.contains("encoder")),
        "moved: {moved:?}"
    );
    assert_ne!(toy.log_var.double_value(&[0]), 0.0, "omega was not stepped");

    // Control: an L2 that ignores the prediction leaves theta untouched.
    let mut blind = ToyJoint::new(false);
    let (mut m2, _) = train_once(yaml, 9, &cfg, &data, Some(&mut blind));
    assert_eq!(initial, weights(m2.trainable().unwrap().var_store()));
    assert_ne!(blind.log_var.double_value(&[0]), 0.0);
}

#[test]
fn direct_gradient_of_l2_on_theta_is_nonzero() {
    one_thread();
    let data = small_data(4);
    let mut m = model("{name: mlp, params: {hidden: [16]}}", 2);
    let tm = m.trainable().unwrap();
    tm.prepare(&data.train).unwrap();
    let toy = ToyJoint::new(true);
    let idx: Vec<usize> = (0..32).collect();
    let batch = Batch::from_trajectories(&data.train, &idx, tch::Device::Cpu, true);
    let fwd = tm.forward(&batch, true).unwrap();
    let l2 = toy.loss(&batch, &fwd.top_mode(), &fwd).unwrap();
    l2.backward();
    let total: f64 = tm
        .var_store()
        .trainable_variables()
        .iter()
        .map(|v| v.grad())
        .filter(|g| g.defined())
        .map(|g| g.abs().sum(Kind::Double).double_value(&[]))
        .sum();
    assert!(total > 0.0);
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

#[test]
fn pipeline_is_deterministic_and_reuses_the_checkpoint() {
    one_thread();
    let tmp = tempfile::tempdir().unwrap();
    let exp = parse(EXPERIMENT, "t", tmp.path()).unwrap();
    let run = |name: &str, retrain: bool| {
        let opts = RunOptions {
            cache: CacheOptions {
                dir: Some(tmp.path().join(".cache")),
                retrain,
            },
            run_dir: Some(tmp.path().join(name)),
        };
        pipeline::run(&exp, &TorchBackend, &QUIET, &NoSink, 1, &opts).unwrap()
    };
    let first = run("a", false);
    let j1 = train_json(&tmp.path().join("a"));
    assert_eq!(j1["cached"], false);
    assert_eq!(j1["cells"], serde_json::json!(["000", "001"]));
    let log = std::fs::read_to_string(tmp.path().join("a/training/000/train_log.csv")).unwrap();
    assert_eq!(log.lines().count(), 3, "{log}");
    let key = j1["key"].as_str().unwrap().to_string();
    assert!(tmp
        .path()
        .join(".cache")
        .join(&key)
        .join("model.safetensors")
        .exists());

    // Second run: same key → cache hit, identical metrics.
    let second = run("b", false);
    let j2 = train_json(&tmp.path().join("b"));
    assert_eq!(j2["cached"], true, "{j1}\n{j2}");
    assert_eq!(j2["key"], j1["key"]);
    assert_eq!(j2["epochs"], j1["epochs"]);
    assert_eq!(metrics_of(&first), metrics_of(&second));

    // --retrain trains again, and training is deterministic: identical metrics.
    let third = run("c", true);
    assert_eq!(train_json(&tmp.path().join("c"))["cached"], false);
    assert_eq!(metrics_of(&first), metrics_of(&third));

    // A different seed is a different training.
    let exp2 = parse(&EXPERIMENT.replace("seed: 3", "seed: 4"), "t", tmp.path()).unwrap();
    let opts = RunOptions {
        cache: CacheOptions {
            dir: Some(tmp.path().join(".cache")),
            retrain: false,
        },
        run_dir: Some(tmp.path().join("d")),
    };
    pipeline::run(&exp2, &TorchBackend, &QUIET, &NoSink, 1, &opts).unwrap();
    let j4 = train_json(&tmp.path().join("d"));
    assert_eq!(j4["cached"], false);
    assert_ne!(j4["key"], j1["key"]);
}

/// A jointly trained consistent gpr (own kernel optimiser, refit on validation) logs
/// what it fitted: the kernel parameters, the jitter, raw sigma's fit on validation.
#[test]
fn joint_gpr_writes_its_fit_report() {
    one_thread();
    let tmp = tempfile::tempdir().unwrap();
    let yaml = EXPERIMENT
        .replace(
            "estimator: {name: constant}",
            "estimator: {name: gpr, params: {variant: consistent}}",
        )
        .replace("threads: 1}", "threads: 1, w2: 1.0}");
    let exp = parse(&yaml, "t", tmp.path()).unwrap();
    let opts = RunOptions {
        cache: CacheOptions {
            dir: Some(tmp.path().join(".cache")),
            retrain: false,
        },
        run_dir: Some(tmp.path().join("a")),
    };
    pipeline::run(&exp, &TorchBackend, &QUIET, &NoSink, 1, &opts).unwrap();
    assert!(
        train_json(&tmp.path().join("a"))["estimator_parameters"]
            .as_u64()
            .unwrap()
            > 0
    );
    let text = std::fs::read_to_string(tmp.path().join("a/training/000/estimator.json")).unwrap();
    let r: serde_json::Value = serde_json::from_str(&text).unwrap();
    for key in [
        "l1",
        "l2",
        "l3",
        "sigma_eps",
        "val_z2_mean",
        "val_cover_1sigma",
    ] {
        let v = r[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} missing: {text}"));
        assert!(v.is_finite() && v > 0.0, "{key} = {v}");
    }
    assert!(r["jitter_train"].as_f64().unwrap() >= 0.0, "{text}");
    // Re-fitted on the validation residuals by maximum likelihood: E z² near 1.
    let z2 = r["val_z2_mean"].as_f64().unwrap();
    assert!((0.5..2.0).contains(&z2), "val_z2_mean {z2}");
}

#[test]
fn a_stale_checkpoint_is_rejected_not_loaded() {
    one_thread();
    let tmp = tempfile::tempdir().unwrap();
    let data = small_data(5);
    let (mut a, _) = train_once(
        "{name: mlp, params: {hidden: [16]}}",
        1,
        &quick_cfg(),
        &data,
        None,
    );
    let path = tmp.path().join("m.safetensors");
    cuqds_engine::train::save_store(a.trainable().unwrap().var_store(), &path).unwrap();
    // Same architecture: loads and reproduces the predictions.
    let mut b = model("{name: mlp, params: {hidden: [16]}}", 2);
    b.trainable().unwrap().prepare(&data.train).unwrap();
    cuqds_engine::train::load_store(b.trainable().unwrap().var_store(), &path).unwrap();
    assert_eq!(
        a.predict(&data.test).unwrap(),
        b.predict(&data.test).unwrap()
    );
    // Different width: a clear error naming the tensor and both shapes.
    let mut c = model("{name: mlp, params: {hidden: [24]}}", 2);
    c.trainable().unwrap().prepare(&data.train).unwrap();
    let err = cuqds_engine::train::load_store(c.trainable().unwrap().var_store(), &path)
        .unwrap_err()
        .to_string();
    assert!(err.contains("shape"), "{err}");
}

#[test]
fn bad_train_settings_are_reported_together() {
    let yaml = EXPERIMENT.replace(
        "train: {epochs: 2, batch_size: 64, device: cpu, threads: 1}",
        "train: {epochs: 0, optimizer: sgd, schedule: linear, grad_clip: -1, device: tpu}",
    );
    let err = parse(&yaml, "t", Path::new(".")).unwrap_err();
    let paths: HashMap<String, String> = err
        .0
        .iter()
        .map(|p| (p.path.clone(), p.message.clone()))
        .collect();
    for k in [
        "train.epochs",
        "train.optimizer",
        "train.schedule",
        "train.grad_clip",
        "train.device",
    ] {
        assert!(paths.contains_key(k), "{k} missing from {paths:?}");
    }
    assert!(paths["train.optimizer"].contains("adam, adamw"));
}

/// The virtualenv's Python with PyTorch (scripts/setup.sh makes `.venv`).
fn python() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python")
}

/// Export a small TorchScript model with the real PyTorch: an MLP over the history
/// relative to its last point, K modes of J steps. `j_out` lets a test export a
/// model with the wrong J.
fn export_torchscript(path: &Path, l: usize, j_out: usize, k: usize) {
    let script = format!(
        r#"
import torch
class M(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.enc = torch.nn.Linear({l} * 2, 32)
        self.modes = torch.nn.Linear(32, {k} * {j} * 2)
        self.logits = torch.nn.Linear(32, {k})
    def forward(self, history):
        b = history.shape[0]
        last = history[:, -1:, :]
        h = torch.relu(self.enc((history - last).reshape(b, -1)))
        modes = self.modes(h).reshape(b, {k}, {j}, 2) + last.unsqueeze(1)
        return modes, self.logits(h)
torch.manual_seed(0)
torch.jit.script(M()).save(r"{path}")
"#,
        l = l,
        j = j_out,
        k = k,
        path = path.display()
    );
    // A file, not `python -c`: torch.jit.script reads the class' source code.
    let py = path.with_extension("py");
    std::fs::write(&py, script).unwrap();
    let out = std::process::Command::new(python())
        .arg(&py)
        .env("OMP_NUM_THREADS", "1")
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", python().display()));
    assert!(
        out.status.success(),
        "torch.jit.script export failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn torchscript_model_runs_end_to_end_frozen_and_fine_tuned() {
    one_thread();
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("user.pt");
    export_torchscript(&file, 8, 12, 3);
    let base = "
seed: 1
dataset: {name: synthetic, params: {train: 200, val: 100, test: 100, obs_len: 8, pred_len: 12}}
model: {name: torchscript, params: {path: user.pt, modes: 3, trainable: TRAINABLE}}
estimator: {name: constant}
train: {epochs: 1, batch_size: 50, device: cpu, threads: 1}
matrix:
  calibrator: [split_cp]
";
    let mut mades = Vec::new();
    for trainable in ["false", "true"] {
        let yaml = base.replace("TRAINABLE", trainable);
        let exp = parse(&yaml, "ts", tmp.path()).unwrap();
        let opts = RunOptions {
            cache: CacheOptions::default(),
            run_dir: Some(tmp.path().join(format!("run-{trainable}"))),
        };
        let res = pipeline::run(&exp, &TorchBackend, &QUIET, &NoSink, 1, &opts).unwrap();
        let ade = res[0].metrics.get("min_ade_1").unwrap();
        assert!(ade.is_finite() && ade > 0.0);
        assert!(res[0].metrics.get("cr").unwrap().is_finite());
        let j = train_json(&tmp.path().join(format!("run-{trainable}")));
        // Frozen: nothing to optimise, no epochs; fine-tuned: one epoch.
        let epochs = j["epochs"].as_array().unwrap().len();
        assert_eq!(epochs, if trainable == "true" { 1 } else { 0 });
        mades.push(res[0].metrics.get("min_ade_6").unwrap());
    }
    // Fine-tuning changed the model (and hence its accuracy).
    assert_ne!(mades[0], mades[1]);

    // Frozen predictions equal the module's own output computed by a fresh load.
    let data = small_data(1);
    let spec = format!(
        "{{name: torchscript, params: {{path: {}, modes: 3}}}}",
        file.display()
    );
    let a = model(&spec, 0);
    let p1 = a.predict(&data.test).unwrap();
    assert_eq!(p1.modes_per_sample, 3);
    let m = tch::CModule::load(&file).unwrap();
    let idx: Vec<usize> = (0..data.test.len()).collect();
    let batch = Batch::from_trajectories(&data.test, &idx, tch::Device::Cpu, false);
    let out = m.forward_is(&[tch::IValue::Tensor(batch.history)]).unwrap();
    let tch::IValue::Tuple(v) = out else {
        panic!("not a tuple")
    };
    let tch::IValue::Tensor(modes) = &v[0] else {
        panic!()
    };
    let direct: Vec<f64> = Vec::<f32>::try_from(modes.flatten(0, -1))
        .unwrap()
        .into_iter()
        .map(f64::from)
        .collect();
    assert_eq!(p1.modes, direct);
}

#[test]
fn torchscript_shape_mismatch_names_expected_and_actual() {
    one_thread();
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("wrong.pt");
    export_torchscript(&file, 8, 10, 3); // J = 10, the data have 12
    let spec = format!(
        "{{name: torchscript, params: {{path: {}, modes: 3}}}}",
        file.display()
    );
    let mut m = model(&spec, 0);
    let data = small_data(1);
    let err = m
        .trainable()
        .unwrap()
        .prepare(&data.train)
        .unwrap_err()
        .to_string();
    assert!(err.contains("[2, 3, 10, 2]"), "{err}");
    assert!(err.contains("[2, 3, 12, 2]"), "{err}");
    // A missing file is a configuration error naming the key.
    let bad: PluginSpec =
        serde_yaml::from_str("{name: torchscript, params: {path: /nonexistent/model.pt}}").unwrap();
    let problems = MODELS.build(&bad, &ctx("model", 0)).err().unwrap();
    assert_eq!(problems.0[0].path, "model.params.path");
}

/// Write a predictions file (see the `predictions` plugin's schema).
fn write_predictions(path: &Path, ids: &[u64], probs: &[Vec<f64>], modes: &[Vec<f64>]) {
    use arrow::array::{ArrayRef, ListArray, UInt64Array};
    use arrow::datatypes::Float64Type;
    use std::sync::Arc;
    let list = |rows: &[Vec<f64>]| -> ArrayRef {
        Arc::new(ListArray::from_iter_primitive::<Float64Type, _, _>(
            rows.iter().map(|r| Some(r.iter().map(|&v| Some(v)))),
        ))
    };
    let batch = arrow::record_batch::RecordBatch::try_from_iter([
        (
            "sample_id",
            Arc::new(UInt64Array::from(ids.to_vec())) as ArrayRef,
        ),
        ("probs", list(probs)),
        ("modes", list(modes)),
    ])
    .unwrap();
    let file = std::fs::File::create(path).unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(file, batch.schema(), None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

/// Rows (ids, probs, modes) of a model's predictions on the given streams.
fn rows_of(
    m: &dyn BaseModel,
    streams: &[&cuqds_contract::Trajectories],
) -> (Vec<u64>, Vec<Vec<f64>>, Vec<Vec<f64>>) {
    let (mut ids, mut probs, mut modes) = (Vec::new(), Vec::new(), Vec::new());
    for s in streams {
        let p = m.predict(s).unwrap();
        for i in 0..s.len() {
            ids.push(s.ids[i]);
            probs.push(p.probs_of(i).to_vec());
            let k = p.modes_per_sample;
            let mut flat = Vec::new();
            for kk in 0..k {
                flat.extend_from_slice(p.mode(i, kk));
            }
            modes.push(flat);
        }
    }
    (ids, probs, modes)
}

#[test]
fn predictions_file_reproduces_the_model_it_came_from() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = "
seed: 2
dataset: {name: synthetic, params: {train: 50, val: 80, test: 120, obs_len: 8, pred_len: 12}}
model: MODEL
estimator: {name: constant}
matrix:
  calibrator: [split_cp, p_control]
";
    let cv = "{name: constant_velocity, params: {modes: 3, window: 2}}";
    let data = DATASETS
        .build(
            &serde_yaml::from_str(
                "{name: synthetic, params: {train: 50, val: 80, test: 120, obs_len: 8, pred_len: 12}}",
            )
            .unwrap(),
            &ctx("dataset", 2),
        )
        .unwrap()
        .load()
        .unwrap();
    let m = model(cv, 2);
    let (ids, probs, modes) = rows_of(m.as_ref(), &[&data.val, &data.test]);
    write_predictions(&tmp.path().join("p.parquet"), &ids, &probs, &modes);
    let run = |model_yaml: &str| {
        let exp = parse(&yaml.replace("MODEL", model_yaml), "p", tmp.path()).unwrap();
        metrics_of(
            &pipeline::run(&exp, &TorchBackend, &QUIET, &NoSink, 1, &Default::default()).unwrap(),
        )
    };
    let direct = run(cv);
    let from_file = run("{name: predictions, params: {path: p.parquet}}");
    assert_eq!(direct, from_file);
}

#[test]
fn predictions_file_errors_are_clear() {
    let tmp = tempfile::tempdir().unwrap();
    let data = small_data(7);
    let m = model("{name: constant_velocity, params: {modes: 2}}", 0);
    let (ids, probs, modes) = rows_of(m.as_ref(), &[&data.val, &data.test]);
    let build = |name: &str| -> Result<Box<dyn TorchModel>, String> {
        let spec: PluginSpec = serde_yaml::from_str(&format!(
            "{{name: predictions, params: {{path: {}}}}}",
            tmp.path().join(name).display()
        ))
        .unwrap();
        MODELS
            .build(&spec, &ctx("model", 0))
            .map_err(|p| p.to_string())
    };
    let predict_both = |mut m: Box<dyn TorchModel>| -> Result<(), String> {
        m.fit(&data.train, &data.val).map_err(|e| e.to_string())?;
        m.predict(&data.val).map_err(|e| e.to_string())?;
        m.predict(&data.test).map_err(|e| e.to_string())?;
        Ok(())
    };
    // The complete file works.
    write_predictions(&tmp.path().join("ok.parquet"), &ids, &probs, &modes);
    predict_both(build("ok.parquet").unwrap()).unwrap();

    // A missing test id.
    let n = ids.len();
    write_predictions(
        &tmp.path().join("missing.parquet"),
        &ids[..n - 1],
        &probs[..n - 1],
        &modes[..n - 1],
    );
    let err = predict_both(build("missing.parquet").unwrap()).unwrap_err();
    assert!(
        err.contains("no predictions for sample id(s)") && err.contains(&ids[n - 1].to_string()),
        "{err}"
    );

    // An extra id (neither validation nor test).
    let mut ids2 = ids.clone();
    ids2.push(987_654_321);
    let mut probs2 = probs.clone();
    probs2.push(probs[0].clone());
    let mut modes2 = modes.clone();
    modes2.push(modes[0].clone());
    write_predictions(&tmp.path().join("extra.parquet"), &ids2, &probs2, &modes2);
    let err = predict_both(build("extra.parquet").unwrap()).unwrap_err();
    assert!(
        err.contains("987654321") && err.contains("neither validation nor test"),
        "{err}"
    );

    // Wrong list length of `modes` (one step short).
    let mut modes3 = modes.clone();
    let short = modes3[3].len() - 2;
    modes3[3].truncate(short);
    write_predictions(&tmp.path().join("short.parquet"), &ids, &probs, &modes3);
    let err = predict_both(build("short.parquet").unwrap()).unwrap_err();
    assert!(
        err.contains("row 3") && err.contains("expected K·J·2"),
        "{err}"
    );

    // Wrong number of probabilities: found when the file is read (config check).
    let mut probs4 = probs.clone();
    probs4[5].push(0.1);
    write_predictions(&tmp.path().join("probs.parquet"), &ids, &probs4, &modes);
    let err = build("probs.parquet").err().unwrap();
    assert!(
        err.contains("model.params.path")
            && err.contains("row 5")
            && err.contains("expected K = 2"),
        "{err}"
    );

    // NaN.
    let mut modes5 = modes.clone();
    modes5[4][0] = f64::NAN;
    write_predictions(&tmp.path().join("nan.parquet"), &ids, &probs, &modes5);
    let err = build("nan.parquet").err().unwrap();
    assert!(err.contains("row 4") && err.contains("NaN"), "{err}");

    // Duplicate ids.
    let mut ids6 = ids.clone();
    ids6[1] = ids6[0];
    write_predictions(&tmp.path().join("dup.parquet"), &ids6, &probs, &modes);
    let err = build("dup.parquet").err().unwrap();
    assert!(err.contains("duplicate sample_id"), "{err}");
}

/// Mean squared error (m², over all future coordinates) of every sample's top mode.
fn top_mode_mse(m: &dyn BaseModel, data: &cuqds_contract::Trajectories) -> f64 {
    let p = m.predict(data).unwrap();
    let (k, j) = (p.modes_per_sample, data.pred_len);
    let mut sum = 0.0;
    for i in 0..data.len() {
        let top = (0..k)
            .max_by(|&a, &b| p.probs[i * k + a].total_cmp(&p.probs[i * k + b]))
            .unwrap();
        let pred = &p.modes[(i * k + top) * j * 2..(i * k + top + 1) * j * 2];
        sum += pred
            .iter()
            .zip(data.future_of(i))
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>();
    }
    sum / (data.len() * j * 2) as f64
}

/// `linear` is fitted in closed form (no epochs): on noise-free straight-line
/// motion, a linear rule of the history, it is exact; and with K = 1 no nearby
/// linear map fits the training data better (it is the least-squares solution).
#[test]
fn linear_closed_form_is_the_least_squares_fit() {
    one_thread();
    let clean = load_data(
        "{name: synthetic, params: {train: 300, val: 50, test: 50, obs_len: 8, pred_len: 12,
          turn_rate_std: 0, accel_std: 0, turn_noise: 0, accel_noise: 0, obs_noise: 0}}",
        3,
    );
    for yaml in [
        "{name: linear, params: {modes: 1, ridge: 1.0e-9}}",
        "{name: linear}",
    ] {
        let (m, r) = train_once(yaml, 1, &quick_cfg(), &clean, None);
        assert!(r.epochs.is_empty(), "{yaml}: trained by gradient");
        let mse = top_mode_mse(m.as_ref(), &clean.test);
        assert!(mse < 1e-4, "{yaml}: mse {mse} m² on exactly linear motion");
    }

    let data = small_data(4);
    let (mut m, _) = train_once(
        "{name: linear, params: {modes: 1, ridge: 1.0e-9}}",
        1,
        &quick_cfg(),
        &data,
        None,
    );
    let best = top_mode_mse(m.as_ref(), &data.train);
    let vs = m.trainable().unwrap().var_store();
    let w = vs.variables()["modes.weight"].shallow_clone();
    let saved = w.copy();
    for eps in [1e-3, 1e-2, 1e-1] {
        tch::no_grad(|| {
            let noise = Tensor::randn(w.size(), (Kind::Float, w.device())) * eps;
            w.shallow_clone().copy_(&(&saved + noise));
        });
        let perturbed = top_mode_mse(m.as_ref(), &data.train);
        assert!(
            perturbed >= best * (1.0 - 1e-6),
            "perturbing the weights by {eps} lowered the training MSE {best} -> {perturbed}"
        );
    }
    tch::no_grad(|| {
        w.shallow_clone().copy_(&saved);
    });
    // A closed-form fit beats constant velocity on data with turns and accelerations.
    let cv = model("{name: constant_velocity, params: {window: 4}}", 0);
    assert!(best < top_mode_mse(cv.as_ref(), &data.train));
}

/// `linear` with a counter on `initialise`, its closed-form fit.
struct CountInit {
    inner: cuqds_plugins_torch::models::linear::Linear,
    inits: usize,
}

impl TrainableModel for CountInit {
    fn var_store(&self) -> &nn::VarStore {
        self.inner.var_store()
    }
    fn var_store_mut(&mut self) -> &mut nn::VarStore {
        self.inner.var_store_mut()
    }
    fn forward(&self, batch: &Batch, train: bool) -> PluginResult<Forward> {
        self.inner.forward(batch, train)
    }
    fn prepare(&mut self, train: &cuqds_contract::Trajectories) -> PluginResult<()> {
        self.inner.prepare(train)
    }
    fn initialise(&mut self, train: &cuqds_contract::Trajectories) -> PluginResult<()> {
        self.inits += 1;
        self.inner.initialise(train)
    }
    fn trains(&self) -> bool {
        self.inner.trains()
    }
}

/// A cache hit loads `linear`'s closed-form weights instead of refitting them.
#[test]
fn cached_checkpoint_skips_the_closed_form_fit() {
    one_thread();
    let tmp = tempfile::tempdir().unwrap();
    let data = small_data(6);
    let spec = PluginSpec::named("linear");
    let est = PluginSpec::named("none");
    let cache = CacheOptions {
        dir: Some(tmp.path().to_path_buf()),
        retrain: false,
    };
    let cfg = quick_cfg();
    let trainer = trainer(&cfg, 1, &spec, &est, &cache);
    let mut runs = Vec::new();
    for _ in 0..2 {
        let mut m = CountInit {
            inner: cuqds_plugins_torch::models::linear::Linear::new(Default::default(), 1),
            inits: 0,
        };
        let r = trainer.run(&mut m, None, &data.train, &data.val).unwrap();
        let preds = m.predict_batched(&data.test, 64).unwrap();
        runs.push((r.cached, m.inits, preds));
    }
    assert_eq!((runs[0].0, runs[0].1), (false, 1));
    assert_eq!(
        (runs[1].0, runs[1].1),
        (true, 0),
        "the fit ran despite the cache hit"
    );
    assert_eq!(runs[0].2, runs[1].2);
}

/// Mean (minADE, minFDE) over a split at k modes, as the accuracy metrics define them.
fn mean_min_fde(m: &dyn BaseModel, data: &cuqds_contract::Trajectories, k: usize) -> f64 {
    let p = m.predict(data).unwrap();
    (0..data.len())
        .map(|i| cuqds::metrics::step_accuracy(&p, i, data.future_of(i), k).1)
        .sum::<f64>()
        / data.len() as f64
}

/// Issue 3's acceptance criterion as a regression guard, on a budget a test can
/// afford (8,000 samples, 8 epochs): on synthetic agents (turn rates and
/// accelerations that the history reveals) every learned model beats 6-mode
/// constant velocity in minFDE6 on the held-out test split, and the closed-form
/// `linear` also in minFDE1. (At this budget the neural models' top mode is not yet
/// reliably better than constant velocity — their mode classifiers are still close to
/// uniform; with the budget of configs/models.yaml they beat it at k = 1 as well, see
/// docs/models.md.)
#[test]
fn learned_models_beat_constant_velocity() {
    one_thread();
    let data = load_data(
        "{name: synthetic, params: {train: 8000, val: 300, test: 2000}}",
        11,
    );
    let cv = model(
        "{name: constant_velocity, params: {modes: 6, window: 4}}",
        0,
    );
    let base = [1, 6].map(|k| mean_min_fde(cv.as_ref(), &data.test, k));
    let cfg = TrainConfig {
        epochs: 8,
        batch_size: 64,
        lr: 2e-3,
        ..quick_cfg()
    };
    for yaml in [
        "{name: linear}",
        "{name: mlp, params: {hidden: [64, 64]}}",
        "{name: gru, params: {hidden: 32}}",
        "{name: transformer, params: {dim: 16}}",
    ] {
        let (m, _) = train_once(yaml, 1, &cfg, &data, None);
        let got = [1, 6].map(|k| mean_min_fde(m.as_ref(), &data.test, k));
        eprintln!("{yaml}: minFDE1/6 {got:?} vs constant velocity {base:?}");
        let k1 = yaml.contains("linear");
        assert!(
            got[1] < base[1] && (!k1 || got[0] < base[0]),
            "{yaml}: minFDE1/6 {got:?} vs constant velocity {base:?}"
        );
    }
}

/// The parameter counts the model docs state (defaults, L = 20, J = 30).
#[test]
fn documented_parameter_counts() {
    let spec: PluginSpec =
        serde_yaml::from_str("{name: synthetic, params: {train: 20, val: 5, test: 5}}").unwrap();
    let data = DATASETS
        .build(&spec, &ctx("dataset", 0))
        .unwrap()
        .load()
        .unwrap();
    assert_eq!((data.train.obs_len, data.train.pred_len), (20, 30));
    for (name, want) in [
        ("mlp", 68_974),
        ("linear", 15_006),
        ("gru", 32_018),
        ("transformer", 47_566),
    ] {
        let mut m = model(&format!("{{name: {name}}}"), 0);
        assert_eq!(m.modes(), 6);
        let tm = m.trainable().unwrap();
        tm.prepare(&data.train).unwrap();
        assert_eq!(
            cuqds_contract_torch::train::parameter_count(tm.var_store()),
            want,
            "{name}"
        );
    }
}

#[test]
fn transformer_attends_to_real_neighbours_only() {
    one_thread();
    let spec: PluginSpec = serde_yaml::from_str(
        "{name: synthetic, params: {train: 60, val: 20, test: 20, obs_len: 8, pred_len: 12, neighbours: 3}}",
    )
    .unwrap();
    let data = DATASETS
        .build(&spec, &ctx("dataset", 0))
        .unwrap()
        .load()
        .unwrap();
    let nb = data.train.neighbours.as_ref().expect("neighbours");
    let mut m = model("{name: transformer, params: {dim: 16}}", 0);
    let tm = m.trainable().unwrap();
    tm.prepare(&data.train).unwrap();
    let idx: Vec<usize> = (0..data.train.len()).collect();
    let batch = Batch::from_trajectories(&data.train, &idx, tch::Device::Cpu, true);
    // The encoding, not the modes: the untrained regression heads start at zero
    // (every mode at its prior), so the modes do not depend on the encoder yet.
    let out = |b: &Batch| {
        let f = tm.forward(b, false).unwrap();
        Vec::<f32>::try_from(f.encoding.unwrap().flatten(0, -1)).unwrap()
    };
    let with = out(&batch);
    // Moving padded (masked) slots changes nothing; dropping all neighbours does.
    let mask = batch.neighbour_mask.as_ref().unwrap();
    let pad = mask
        .logical_not()
        .unsqueeze(-1)
        .unsqueeze(-1)
        .to_kind(Kind::Float);
    let moved = Batch {
        history: batch.history.shallow_clone(),
        future: None,
        neighbours: Some(batch.neighbours.as_ref().unwrap() + pad * 100.0),
        neighbour_mask: Some(mask.shallow_clone()),
        pred_len: batch.pred_len,
    };
    assert_eq!(with, out(&moved));
    assert!(
        nb.mask.iter().any(|&m| m),
        "the data have no real neighbour"
    );
    let without = Batch {
        history: batch.history.shallow_clone(),
        future: None,
        neighbours: None,
        neighbour_mask: None,
        pred_len: batch.pred_len,
    };
    assert_ne!(with, out(&without));
}

#[test]
fn early_stopping_restores_the_best_epoch() {
    one_thread();
    let data = small_data(8);
    let yaml = "{name: mlp, params: {hidden: [16]}}";
    // No later epoch can beat the first by more than min_delta: stop after
    // `patience` = 1 more epoch and restore epoch 1's weights.
    let cfg = TrainConfig {
        epochs: 5,
        patience: 1,
        min_delta: 1e9,
        ..quick_cfg()
    };
    let (mut a, ra) = train_once(yaml, 3, &cfg, &data, None);
    assert_eq!(ra.epochs.len(), 2);
    assert!(ra.stopped_early);
    assert_eq!(ra.best_epoch, 1);
    // The same first epoch without early stopping (the schedule starts at `lr` in both).
    let one = TrainConfig {
        epochs: 1,
        ..quick_cfg()
    };
    let (mut b, _) = train_once(yaml, 3, &one, &data, None);
    assert_eq!(
        weights(a.trainable().unwrap().var_store()),
        weights(b.trainable().unwrap().var_store())
    );
}

/// Every registered estimator with a joint loss (gpr, direct, …): after `prepare`, its
/// L2 is finite and its gradient reaches the base model's parameters through the
/// residual, and the estimator's own parameters receive a gradient too.
#[test]
fn every_joint_estimator_sends_its_l2_gradient_into_the_base_model() {
    use cuqds_plugins_torch::ESTIMATORS;
    one_thread();
    let data = small_data(5);
    let mut checked = 0;
    for name in ESTIMATORS.names() {
        let mut est = ESTIMATORS
            .build(&PluginSpec::named(name), &ctx("estimator", 3))
            .unwrap();
        let Some(joint) = est.joint() else { continue };
        let mut m = model("{name: mlp, params: {hidden: [16]}}", 2);
        let tm = m.trainable().unwrap();
        tm.prepare(&data.train).unwrap();
        joint.prepare(&data.train).unwrap();
        let idx: Vec<usize> = (0..64).collect();
        let batch = Batch::from_trajectories(&data.train, &idx, tch::Device::Cpu, true);
        let fwd = tm.forward(&batch, true).unwrap();
        let l2 = joint.loss(&batch, &fwd.top_mode(), &fwd).unwrap();
        assert_eq!(l2.dim(), 0, "{name}: L2 must be a scalar");
        assert!(l2.double_value(&[]).is_finite(), "{name}: L2 not finite");
        l2.backward();
        let grad = |vs: &nn::VarStore| -> f64 {
            vs.trainable_variables()
                .iter()
                .map(|v| v.grad())
                .filter(|g| g.defined())
                .map(|g| g.abs().sum(Kind::Double).double_value(&[]))
                .sum()
        };
        assert!(
            grad(tm.var_store()) > 0.0,
            "{name}: no gradient reached theta"
        );
        assert!(
            grad(joint.var_store()) > 0.0,
            "{name}: omega got no gradient"
        );
        checked += 1;
    }
    assert!(checked >= 2, "gpr and direct have joint losses");
}

/// A tiny joint training through the cache in `cache`: the model's and the joint
/// loss's weights and the report.
type Trained = (
    Vec<(String, Vec<f32>)>,
    Vec<(String, Vec<f32>)>,
    cuqds_engine::train::TrainReport,
);

const CACHED_MODEL: &str = "{name: mlp, params: {hidden: [16]}}";

fn joint_cfg() -> TrainConfig {
    TrainConfig {
        w2: 1.0,
        ..quick_cfg()
    }
}

fn train_cached(data: &Splits, cache: &CacheOptions) -> Result<Trained, String> {
    let cfg = joint_cfg();
    let spec: PluginSpec = serde_yaml::from_str(CACHED_MODEL).unwrap();
    let est = PluginSpec::named("toy");
    let mut m = model(CACHED_MODEL, 7);
    let mut toy = ToyJoint::new(true);
    let r = trainer(&cfg, 7, &spec, &est, cache)
        .run(
            m.trainable().unwrap(),
            Some(&mut toy),
            &data.train,
            &data.val,
        )
        .map_err(|e| e.to_string())?;
    Ok((
        weights(m.trainable().unwrap().var_store()),
        weights(&toy.vs),
        r,
    ))
}

/// Load the entry in `dir` into a fresh model and toy joint loss: whether it loaded
/// (`Err` with the message on a reject), and whether the networks were left untouched.
fn load_entry(data: &Splits, dir: &Path) -> (Result<bool, String>, bool) {
    let spec: PluginSpec = serde_yaml::from_str(CACHED_MODEL).unwrap();
    let est = PluginSpec::named("toy");
    let json = cuqds_engine::train::cache_key_json(
        "small",
        &spec,
        Some(&est),
        &joint_cfg(),
        tch::Device::Cpu,
        7,
    );
    let opts = CacheOptions {
        dir: Some(dir.to_path_buf()),
        retrain: false,
    };
    let cache = cuqds_engine::train::CheckpointCache::new(json, &opts, true);
    let mut m = model(CACHED_MODEL, 7);
    let tm = m.trainable().unwrap();
    tm.prepare(&data.train).unwrap();
    let before = weights(tm.var_store());
    let mut toy = ToyJoint::new(true);
    let outcome = cache
        .load(tm, Some(&mut toy))
        .map(|r| r.is_some())
        .map_err(|e| e.to_string());
    let untouched = before == weights(tm.var_store()) && toy.log_var.double_value(&[0]) == 0.0;
    (outcome, untouched)
}

/// What loading the damaged entry in `dir` says, and whether the networks were left
/// untouched.
fn load_error(data: &Splits, dir: &Path) -> (String, bool) {
    match load_entry(data, dir) {
        (Ok(loaded), _) => panic!("a damaged entry loaded (entry found: {loaded})"),
        (Err(e), untouched) => (e, untouched),
    }
}

#[test]
fn a_damaged_cache_entry_is_reported_and_retrained_never_loaded() {
    one_thread();
    let tmp = tempfile::tempdir().unwrap();
    let data = small_data(6);
    let cache = CacheOptions {
        dir: Some(tmp.path().to_path_buf()),
        retrain: false,
    };
    let fresh = train_cached(&data, &CacheOptions::default()).unwrap();
    let first = train_cached(&data, &cache).unwrap();
    assert!(!first.2.cached);
    assert_eq!((&first.0, &first.1), (&fresh.0, &fresh.1), "deterministic");
    let entry = tmp.path().join(&first.2.key);
    assert!(entry.join("estimator.safetensors").exists());
    assert!(
        train_cached(&data, &cache).unwrap().2.cached,
        "a sound entry is reused"
    );

    // A flipped byte in the model's tensors (in the data, after the header), then a
    // truncated estimator file: each is reported by name and retrained.
    fn flip(p: &Path) {
        let mut b = std::fs::read(p).unwrap();
        let i = b.len() - 3;
        b[i] ^= 0x10;
        std::fs::write(p, b).unwrap();
    }
    fn truncate(p: &Path) {
        let b = std::fs::read(p).unwrap();
        std::fs::write(p, &b[..b.len() / 2]).unwrap();
    }
    let flip: fn(&Path) = flip;
    for (file, damage) in [
        ("model.safetensors", flip),
        ("estimator.safetensors", truncate),
    ] {
        damage(&entry.join(file));
        let (err, untouched) = load_error(&data, tmp.path());
        assert!(
            err.contains(file) && err.contains("SHA-256 does not match"),
            "{file}: {err}"
        );
        assert!(untouched, "{file}: a rejected entry copied weights");
        let again = train_cached(&data, &cache).unwrap();
        assert!(!again.2.cached, "{file}: retrained");
        assert_eq!((&again.0, &again.1), (&fresh.0, &fresh.1), "{file}");
        assert!(
            train_cached(&data, &cache).unwrap().2.cached,
            "{file}: rewritten"
        );
    }
}

#[test]
fn retrain_removes_the_old_marker_before_writing_new_files() {
    one_thread();
    let tmp = tempfile::tempdir().unwrap();
    let data = small_data(6);
    let opts = |retrain| CacheOptions {
        dir: Some(tmp.path().to_path_buf()),
        retrain,
    };
    let first = train_cached(&data, &opts(false)).unwrap();
    let entry = tmp.path().join(&first.2.key);
    // A fault at the first tensor write of --retrain (its temporary name is taken).
    std::fs::create_dir(entry.join("model.safetensors.tmp")).unwrap();
    let err = train_cached(&data, &opts(true)).unwrap_err();
    assert!(
        !entry.join("report.json").exists(),
        "the old marker survived a failed rewrite ({err})"
    );
    std::fs::remove_dir(entry.join("model.safetensors.tmp")).unwrap();
    let again = train_cached(&data, &opts(false)).unwrap();
    assert!(
        !again.2.cached,
        "an entry without a marker is trained again"
    );
    assert_eq!(again.0, first.0);
}

/// Fuzz of the checkpoint cache reader (issue 13 item 4): random changes to one file
/// of a sound entry (`report.json`, `key.json`, a tensor file: flipped bytes,
/// truncation, inserted bytes) never panic the loader, and whenever it loads the
/// entry, both tensor files are byte-identical to the sound ones (a checksum can only
/// pass on the original bytes). 200 cases; `CUQDS_FUZZ_CASES` for more.
#[test]
fn checkpoint_cache_reader_never_panics_and_never_loads_changed_tensors() {
    use rand::{Rng, SeedableRng};
    one_thread();
    let tmp = tempfile::tempdir().unwrap();
    let data = small_data(6);
    let cache = CacheOptions {
        dir: Some(tmp.path().to_path_buf()),
        retrain: false,
    };
    let first = train_cached(&data, &cache).unwrap();
    let entry = tmp.path().join(&first.2.key);
    let names = [
        "report.json",
        "key.json",
        "model.safetensors",
        "estimator.safetensors",
    ];
    let sound: Vec<Vec<u8>> = names
        .iter()
        .map(|n| std::fs::read(entry.join(n)).unwrap())
        .collect();
    let cases: usize = std::env::var("CUQDS_FUZZ_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(200);
    assert!(
        load_outcome(&data, tmp.path()),
        "control: the sound entry loads"
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
    let (mut loaded, mut rejected) = (0, 0);
    for case in 0..cases {
        let f = rng.random_range(0..names.len());
        let mut b = sound[f].clone();
        for _ in 0..rng.random_range(1..4) {
            let at = rng.random_range(0..b.len().max(1));
            match rng.random_range(0..3) {
                0 if !b.is_empty() => b[at] ^= rng.random_range(1..=255u8),
                1 => b.truncate(at),
                _ => b.insert(at.min(b.len()), rng.random()),
            }
        }
        std::fs::write(entry.join(names[f]), &b).unwrap();
        let outcome = std::panic::catch_unwind(|| load_outcome(&data, tmp.path()));
        let ok = outcome.unwrap_or_else(|_| panic!("case {case}: {} {b:?}", names[f]));
        if ok {
            loaded += 1;
            for (n, s) in names.iter().zip(&sound).skip(2) {
                assert_eq!(
                    &std::fs::read(entry.join(n)).unwrap(),
                    s,
                    "case {case}: {n} changed"
                );
            }
        } else {
            rejected += 1;
        }
        std::fs::write(entry.join(names[f]), &sound[f]).unwrap();
    }
    eprintln!("cache fuzz: {cases} cases, {loaded} loaded (harmless changes), {rejected} rejected");
    assert!(rejected > cases / 2, "most changes must be caught");
}

/// Whether the entry in `dir` loads (without panicking the caller on a reject).
fn load_outcome(data: &Splits, dir: &Path) -> bool {
    matches!(load_entry(data, dir).0, Ok(true))
}

/// Plugins are built once: the config check keeps each plugin it built, and a run takes
/// every one of them instead of building the same specification again.
#[test]
fn a_run_uses_the_plugins_the_config_check_built() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = "seed: 2\n\
        dataset: {name: synthetic, params: {train: 200, val: 100, test: 150}}\n\
        model: {name: constant_velocity, params: {modes: 2}}\n\
        matrix:\n  estimator: [constant, {name: constant, params: {value: 2}}]\n  \
        calibrator: [none, split_cp, p_control]\n";
    let exp = parse(yaml, "b", tmp.path()).unwrap();
    // One dataset, one model and one score spec, two estimators, three calibrators.
    assert_eq!(exp.plugins.len(), 1 + 1 + 2 + 1 + 3);
    let opts = RunOptions::default();
    pipeline::run(&exp, &TorchBackend, &QUIET, &NoSink, 1, &opts).unwrap();
    assert_eq!(
        exp.plugins.len(),
        0,
        "every plugin the check built was used"
    );
}
