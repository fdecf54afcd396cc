//! Inference throughput of a user's PyTorch model (issue 14): samples per second of
//! the same model (`scripts/export_model.py`'s example, L = 20, J = 30, K = 6)
//! through the `torchscript` plugin (`torch.jit.script`) and the `torch_export`
//! plugin (`torch.export` + AOTInductor), one forward pass over a batch of 4096
//! samples at a time, at one libtorch thread and at all cores; prints the ratio.
//!
//! Run with `cargo bench --bench inference`. `CUQDS_BENCH_REPEATS` (default 5) is
//! how many alternating timings of each cell the median is taken of (each timing is
//! `CUQDS_BENCH_CALLS`, default 20, forward passes after 3 untimed ones).
use cuqds_contract::{BuildCtx, PluginSpec};
use cuqds_contract_torch::train::Batch;
use cuqds_plugins::DATASETS;
use cuqds_plugins_torch::MODELS;
use std::path::Path;
use std::time::Instant;

const BATCH: usize = 4096;
const L: usize = 20;
const J: usize = 30;
const K: usize = 6;

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn build(yaml: &str) -> Box<dyn cuqds_contract_torch::TorchModel> {
    let spec: PluginSpec = serde_yaml::from_str(yaml).unwrap();
    MODELS.build(&spec, &BuildCtx::standalone("model")).unwrap()
}

/// Samples per second of `calls` forward passes over `batch`.
fn time(model: &mut dyn cuqds_contract_torch::TorchModel, batch: &Batch, calls: usize) -> f64 {
    let m = model.trainable().unwrap();
    let start = Instant::now();
    for _ in 0..calls {
        let f = tch::no_grad(|| m.forward(batch, false)).unwrap();
        // Touch the result so that nothing is left pending.
        assert_eq!(f.modes.size()[0], BATCH as i64);
    }
    (BATCH * calls) as f64 / start.elapsed().as_secs_f64()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let repeats = env_usize("CUQDS_BENCH_REPEATS", 5).max(1);
    let calls = env_usize("CUQDS_BENCH_CALLS", 20).max(1);
    let dir = tempfile::tempdir().unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    eprintln!("exporting the example model (AOTInductor compiles C++: about a minute)");
    let out = std::process::Command::new(root.join(".venv/bin/python"))
        .arg(root.join("scripts/export_model.py"))
        .args(["--out", dir.path().to_str().unwrap()])
        .args(["--obs-len", &L.to_string(), "--pred-len", &J.to_string()])
        .args(["--modes", &K.to_string()])
        .output()
        .expect("run the virtualenv's python");
    assert!(
        out.status.success(),
        "export failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let yaml = format!(
        "{{name: synthetic, params: {{train: 1, val: 1, test: {BATCH}, obs_len: {L}, pred_len: {J}}}}}"
    );
    let spec: PluginSpec = serde_yaml::from_str(&yaml).unwrap();
    let data = DATASETS
        .build(&spec, &BuildCtx::standalone("dataset"))
        .unwrap()
        .load()
        .unwrap();
    let idx: Vec<usize> = (0..BATCH).collect();
    let batch = Batch::from_trajectories(&data.test, &idx, tch::Device::Cpu, false);
    let mut models = [
        (
            "torchscript",
            build(&format!(
                "{{name: torchscript, params: {{path: {}, modes: {K}}}}}",
                dir.path().join("example.pt").display()
            )),
        ),
        (
            "torch_export",
            build(&format!(
                "{{name: torch_export, params: {{path: {}, modes: {K}}}}}",
                dir.path().join("example.pt2").display()
            )),
        ),
    ];
    for (_, m) in models.iter_mut() {
        m.trainable().unwrap().prepare(&data.train).unwrap();
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut threads = vec![1];
    if cores > 1 {
        threads.push(cores);
    }
    println!(
        "inference, batch {BATCH}, L = {L}, J = {J}, K = {K}; median of {repeats} x {calls} calls"
    );
    println!("| threads | torchscript samples/s | torch_export samples/s | ratio |");
    println!("|---|---|---|---|");
    for &n in &threads {
        tch::set_num_threads(n as i32);
        let mut rates = [Vec::new(), Vec::new()];
        for (_, m) in models.iter_mut() {
            time(m.as_mut(), &batch, 3);
        }
        for _ in 0..repeats {
            for (i, (_, m)) in models.iter_mut().enumerate() {
                rates[i].push(time(m.as_mut(), &batch, calls));
            }
        }
        let ts = median(rates[0].clone());
        let te = median(rates[1].clone());
        println!("| {n} | {ts:.0} | {te:.0} | {:.2} |", te / ts);
    }
}
