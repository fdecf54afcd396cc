//! Training throughput (issue 3): samples per second of `mlp` and `gru` at batch 256
//! on synthetic data (L = 20, J = 30, K = 6), measured through the real trainer
//! (`cuqds_engine::train::Trainer`: batch assembly from the f64 data, forward, the
//! winner-takes-all loss, backward, global-norm clipping, AdamW), against the same
//! networks and training step written in PyTorch (`benches/torch_reference.py`, run
//! with the repository's virtualenv in the same invocation and at the same thread
//! count).
//!
//! Run with `cargo bench --bench training`. `CUQDS_BENCH_THREADS` (default `1,2`)
//! lists the thread counts, `CUQDS_BENCH_REPEATS` (default 3) how many alternating
//! tch / PyTorch runs each cell takes its best of (the best, because the other
//! processes on a shared machine only ever slow a run down).
//!
//! The tch figure is `TrainReport::samples_per_second`, which also counts one
//! validation pass of 256 samples per epoch; the PyTorch figure counts training steps
//! only, so the comparison is slightly in PyTorch's favour.
use cuqds::config::{DeviceChoice, TrainConfig};
use cuqds::progress::Progress;
use cuqds_contract::{BuildCtx, PluginSpec, Splits};
use cuqds_engine::train::{CacheOptions, Trainer};
use cuqds_plugins::DATASETS;
use cuqds_plugins_torch::MODELS;
use std::path::{Path, PathBuf};
use std::process::Command;

const BATCH: usize = 256;

fn synthetic(train: usize) -> Splits {
    let yaml = format!(
        "{{name: synthetic, params: {{train: {train}, val: {BATCH}, test: 1, obs_len: 20, pred_len: 30}}}}"
    );
    let spec: PluginSpec = serde_yaml::from_str(&yaml).unwrap();
    DATASETS
        .build(&spec, &BuildCtx::standalone("dataset"))
        .unwrap()
        .load()
        .unwrap()
}

/// Build a fresh default `model` (K = 6), warm it up with one epoch on `warm` (as
/// the PyTorch script's untimed first steps: libtorch's thread pool and allocator,
/// the model's code paths), then train it for `epochs` on `data` and return the
/// trainer's samples per second of that second run.
fn tch_run(model: &str, warm: &Splits, data: &Splits, epochs: usize, threads: usize) -> f64 {
    let spec = PluginSpec::named(model);
    let mut m = MODELS.build(&spec, &BuildCtx::standalone("model")).unwrap();
    let m = m.trainable().unwrap();
    train(m, &spec, warm, 1, threads);
    train(m, &spec, data, epochs, threads)
}

fn train(
    m: &mut dyn cuqds_contract_torch::train::TrainableModel,
    spec: &PluginSpec,
    data: &Splits,
    epochs: usize,
    threads: usize,
) -> f64 {
    let cfg = TrainConfig {
        epochs,
        batch_size: BATCH,
        device: DeviceChoice::Cpu,
        threads,
        cache: false,
        ..Default::default()
    };
    let est = PluginSpec::named("none");
    // The trainer leaves libtorch's process-wide thread pool alone: this benchmark owns
    // the process and sets it for each measurement.
    if let Some(n) = cuqds::cli::run::thread_count(threads, 1, 1) {
        tch::set_num_threads(n as i32);
    }
    let report = Trainer {
        cfg: &cfg,
        seed: 0,
        dataset: "bench",
        model_spec: spec,
        estimator_spec: &est,
        cache: &CacheOptions::default(),
        progress: &Progress { quiet: true },
        tag: "bench",
    }
    .run(m, None, &data.train, &data.val)
    .unwrap();
    report.samples_per_second
}

fn python() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python")
}

fn torch_run(model: &str, train: usize, epochs: usize, threads: usize) -> Result<f64, String> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/torch_reference.py");
    let out = Command::new(python())
        .arg(&script)
        .args(["--model", model, "--threads", &threads.to_string()])
        .args([
            "--train",
            &train.to_string(),
            "--epochs",
            &epochs.to_string(),
        ])
        .args(["--batch", &BATCH.to_string()])
        // The Python interpreter must not add OpenMP threads of its own beyond n.
        .env("OMP_NUM_THREADS", threads.to_string())
        .output()
        .map_err(|e| format!("cannot run {}: {e}", python().display()))?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    stdout
        .lines()
        .find_map(|l| l.strip_prefix("samples_per_second ")?.trim().parse().ok())
        .ok_or_else(|| {
            format!(
                "{} failed ({}): {}",
                script.display(),
                out.status,
                String::from_utf8_lossy(&out.stderr)
            )
        })
}

fn main() {
    let threads: Vec<usize> = std::env::var("CUQDS_BENCH_THREADS")
        .unwrap_or_else(|_| "1,2".into())
        .split(',')
        .filter_map(|t| t.trim().parse().ok())
        .collect();
    let repeats: usize = std::env::var("CUQDS_BENCH_REPEATS")
        .ok()
        .and_then(|r| r.parse().ok())
        .unwrap_or(3)
        .max(1);
    // (model, training samples, epochs): 160 mlp steps (about 0.4 s at one thread)
    // and 24 gru steps (about 3.5 s; its step costs ~60x the mlp step).
    let cells = [("mlp", 80 * BATCH, 2), ("gru", 24 * BATCH, 1)];
    let warm = synthetic(5 * BATCH);
    println!(
        "| model | threads | tch samples/s | PyTorch samples/s | ratio tch/PyTorch |\n|---|---|---|---|---|"
    );
    for (model, n, epochs) in cells {
        let data = synthetic(n);
        for &t in &threads {
            let (mut best_tch, mut best_py) = (0f64, 0f64);
            let mut py_err = None;
            for _ in 0..repeats {
                best_tch = best_tch.max(tch_run(model, &warm, &data, epochs, t));
                match torch_run(model, n, epochs, t) {
                    Ok(s) => best_py = best_py.max(s),
                    Err(e) => py_err = Some(e),
                }
            }
            if let Some(e) = py_err.filter(|_| best_py == 0.0) {
                eprintln!("PyTorch reference unavailable: {e}");
                println!("| {model} | {t} | {best_tch:.0} | – | – |");
            } else {
                println!(
                    "| {model} | {t} | {best_tch:.0} | {best_py:.0} | {:.2} |",
                    best_tch / best_py
                );
            }
        }
    }
}
