//! The `torch_export` model plugin (AOTInductor `.pt2` packages; issue 14) against
//! the real PyTorch of the virtualenv: `scripts/export_model.py` exports one example
//! model both ways (once per test binary, started early by the `background` module:
//! AOTInductor compiles C++, ~25 s on one core) and writes the eager model's outputs
//! on the test split; the plugin's predictions must match them and the `torchscript` plugin's, and a whole
//! `cuqds run` (torch_export + gpr with w2 = 0 + p_control) must work. Error cases:
//! wrong J, wrong L, wrong modes / neighbours, a package for another device or
//! another PyTorch, and the generated input checks of a package without metadata.
use crate::common::repo;
use cuqds_contract::{BuildCtx, PluginSpec, Problems, Splits};
use cuqds_plugins::DATASETS;
use cuqds_plugins_torch::MODELS;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};
use std::thread::JoinHandle;

const K: usize = 3;
const L: usize = 8;
const J: usize = 12;

fn data(obs_len: usize, pred_len: usize) -> Splits {
    let yaml = format!(
        "{{name: synthetic, params: {{train: 300, val: 100, test: 157, obs_len: {obs_len}, pred_len: {pred_len}}}}}"
    );
    let spec: PluginSpec = serde_yaml::from_str(&yaml).unwrap();
    DATASETS
        .build(&spec, &BuildCtx::standalone("dataset"))
        .unwrap()
        .load()
        .unwrap()
}

fn build(yaml: &str) -> Result<Box<dyn cuqds_contract_torch::TorchModel>, Problems> {
    let spec: PluginSpec = serde_yaml::from_str(yaml).unwrap();
    MODELS.build(&spec, &BuildCtx::standalone("model"))
}

/// The virtualenv's Python, with the PyTorch that libtorch comes from.
pub fn python() -> PathBuf {
    repo().join(".venv/bin/python")
}

fn run_python(args: &[&str]) {
    let out = Command::new(python())
        .args(args)
        .env("OMP_NUM_THREADS", "1")
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", python().display()));
    assert!(
        out.status.success(),
        "{args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

struct Exported {
    dir: PathBuf,
    /// The eager model's outputs on `data(L, J).test`: `[N, K, J, 2]` and `[N, K]`.
    modes: Vec<f32>,
    logits: Vec<f32>,
}

fn read_f32(path: &Path) -> Vec<f32> {
    std::fs::read(path)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// The export, started at most once per test binary on a thread of its own.
static EXPORT: OnceLock<Mutex<Option<JoinHandle<Exported>>>> = OnceLock::new();

/// Start exporting `example.pt2` and `example.pt` (K = 3, L = 8, J = 12) in the
/// background, unless it has started already. The `background` module calls this
/// first thing, so that the export's ~25 s of Python and g++ overlap the other
/// modules' tests instead of holding this module's tests (and libtest's threads) up.
pub fn start_export() {
    EXPORT.get_or_init(|| Mutex::new(Some(std::thread::spawn(export))));
}

/// The finished export, waiting for it (and starting it) if need be.
fn exported() -> &'static Exported {
    static E: OnceLock<Exported> = OnceLock::new();
    start_export();
    E.get_or_init(|| {
        let handle = EXPORT.get().unwrap().lock().unwrap().take();
        // Taken by an earlier caller whose export panicked: report it here too.
        let handle = handle.expect("the PyTorch export failed in another test (see there)");
        handle
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
    })
}

fn export() -> Exported {
    // Kept for the whole binary (a static has no destructor): under target/tmp,
    // which `cargo clean` removes, rather than in /tmp.
    let dir = tempfile::tempdir_in(env!("CARGO_TARGET_TMPDIR"))
        .unwrap()
        .keep();
    let test = data(L, J).test;
    let input: Vec<u8> = test
        .history
        .iter()
        .flat_map(|&v| (v as f32).to_le_bytes())
        .collect();
    let inp = dir.join("history.f32");
    std::fs::write(&inp, input).unwrap();
    let script = repo().join("scripts/export_model.py");
    let (k, l, j) = (K.to_string(), L.to_string(), J.to_string());
    run_python(&[
        script.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
        "--modes",
        &k,
        "--obs-len",
        &l,
        "--pred-len",
        &j,
        "--eval",
        inp.to_str().unwrap(),
        dir.join("eager").to_str().unwrap(),
    ]);
    Exported {
        modes: read_f32(&dir.join("eager.modes")),
        logits: read_f32(&dir.join("eager.logits")),
        dir,
    }
}

fn pt2() -> PathBuf {
    exported().dir.join("example.pt2")
}

/// A copy of the package whose metadata JSON has `patch` applied (a null value
/// removes the key): packages "from elsewhere" without rebuilding one.
fn patched(name: &str, patch: &str) -> PathBuf {
    let dst = exported().dir.join(name);
    let code = r#"
import json, sys, zipfile
src, dst, patch = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
with zipfile.ZipFile(src) as zi, zipfile.ZipFile(dst, "w") as zo:
    for info in zi.infolist():
        data = zi.read(info.filename)
        if info.filename.endswith("_metadata.json"):
            meta = json.loads(data)
            for k, v in patch.items():
                if v is None:
                    meta.pop(k, None)
                else:
                    meta[k] = v
            data = json.dumps(meta).encode()
        zo.writestr(info, data)
"#;
    run_python(&[
        "-c",
        code,
        pt2().to_str().unwrap(),
        dst.to_str().unwrap(),
        patch,
    ]);
    dst
}

fn spec(path: &Path, extra: &str) -> String {
    format!(
        "{{name: torch_export, params: {{path: {}, modes: {K}{extra}}}}}",
        path.display()
    )
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn predictions_equal_eager_pytorch_and_the_torchscript_plugin() {
    tch::set_num_threads(1);
    let e = exported();
    let test = data(L, J).test;
    // 157 samples = 39 chunks of 4 and a last one of a single sample (dynamic B,
    // and B = 1, which the plugin runs as two copies).
    let m = build(&spec(&pt2(), ", batch_size: 4")).unwrap();
    let p = m.predict(&test).unwrap();
    assert_eq!(
        (p.modes_per_sample, p.pred_len, p.len()),
        (K, J, test.len())
    );

    let eager_modes: Vec<f64> = e.modes.iter().map(|&v| f64::from(v)).collect();
    assert_eq!(eager_modes.len(), test.len() * K * J * 2);
    let d = max_abs_diff(&p.modes, &eager_modes);
    assert!(d <= 1e-5, "modes differ from eager PyTorch by {d}");
    // Probabilities: softmax of the eager logits.
    let mut eager_probs = Vec::new();
    for row in e.logits.chunks(K) {
        let mx = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as f64;
        let ex: Vec<f64> = row.iter().map(|&v| (v as f64 - mx).exp()).collect();
        let s: f64 = ex.iter().sum();
        eager_probs.extend(ex.iter().map(|v| v / s));
    }
    let d = max_abs_diff(&p.probs, &eager_probs);
    assert!(d <= 1e-5, "probabilities differ from eager PyTorch by {d}");
    // Not vacuous: the model's modes are not all equal to the last observed point.
    assert!(p.modes.iter().any(|v| v.abs() > 0.1));

    let ts = build(&format!(
        "{{name: torchscript, params: {{path: {}, modes: {K}}}}}",
        e.dir.join("example.pt").display()
    ))
    .unwrap();
    let q = ts.predict(&test).unwrap();
    let d = max_abs_diff(&p.modes, &q.modes);
    assert!(
        d <= 1e-5,
        "modes differ from the torchscript plugin's by {d}"
    );
    let d = max_abs_diff(&p.probs, &q.probs);
    assert!(
        d <= 1e-5,
        "probabilities differ from the torchscript plugin's by {d}"
    );
}

fn summary_metric(out: &Path, metric: &str) -> Vec<f64> {
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    s.as_array()
        .unwrap()
        .iter()
        .map(|c| {
            c["metrics"][metric]
                .as_f64()
                .unwrap_or_else(|| panic!("no metric {metric} in {c}"))
        })
        .collect()
}

#[test]
fn cuqds_run_with_gpr_and_p_control_matches_the_torchscript_model() {
    let dir = tempfile::tempdir().unwrap();
    let e = exported();
    let config = |model: &str| {
        format!(
            "name: te
seed: 1
dataset: {{name: synthetic, params: {{train: 300, val: 100, test: 200, obs_len: {L}, pred_len: {J}}}}}
model: {model}
estimator: {{name: gpr}}
train: {{w2: 0.0, epochs: 1, batch_size: 64, device: cpu, threads: 1}}
matrix:
  calibrator: [none, {{name: p_control, params: {{beta: 0.05}}}}]
"
        )
    };
    let mut outs = Vec::new();
    for (name, model) in [
        ("te", spec(&pt2(), "")),
        (
            "ts",
            format!(
                "{{name: torchscript, params: {{path: {}, modes: {K}}}}}",
                e.dir.join("example.pt").display()
            ),
        ),
    ] {
        let cfg = dir.path().join(format!("{name}.yaml"));
        std::fs::write(&cfg, config(&model)).unwrap();
        let out = dir.path().join(name);
        let o = Command::new(env!("CARGO_BIN_EXE_cuqds"))
            .args(["run", cfg.to_str().unwrap(), "--out", out.to_str().unwrap()])
            .env("OMP_NUM_THREADS", "1")
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{name}: {stderr}");
        outs.push(out);
        if name == "te" {
            assert!(stderr.contains("needs no gradient training"), "{stderr}");
        }
    }
    for metric in ["min_ade_1", "min_fde_1", "cr"] {
        let a = summary_metric(&outs[0], metric);
        let b = summary_metric(&outs[1], metric);
        assert_eq!(a.len(), 2);
        assert!(a.iter().all(|v| v.is_finite()), "{metric}: {a:?}");
        for (x, y) in a.iter().zip(&b) {
            assert!(
                (x - y).abs() <= 1e-4,
                "{metric}: torch_export {x}, torchscript {y}"
            );
        }
    }
}

#[test]
fn output_and_input_shape_mismatches_name_expected_and_actual() {
    tch::set_num_threads(1);
    let mut m = build(&spec(&pt2(), "")).unwrap();
    // J = 10 in the data, the package returns 12 steps.
    let err = m
        .trainable()
        .unwrap()
        .prepare(&data(L, 10).train)
        .unwrap_err()
        .to_string();
    assert!(err.contains("[2, 3, 12, 2]"), "{err}");
    assert!(err.contains("[2, 3, 10, 2]"), "{err}");
    // L = 6 in the data, the package was exported for 8 (cuqds.obs_len).
    let err = m.predict(&data(6, J).test).unwrap_err().to_string();
    assert!(
        err.contains("[B, 8, 2]") && err.contains("[B, 6, 2]"),
        "{err}"
    );
    // Without the exporter's metadata the package's own generated checks (enabled by
    // the shim) reject the wrong L instead of reading out of bounds.
    let bare = patched(
        "bare.pt2",
        r#"{"cuqds.obs_len": null, "cuqds.modes": null}"#,
    );
    let m = build(&spec(&bare, "")).unwrap();
    let err = m.predict(&data(6, J).test).unwrap_err().to_string();
    assert!(
        err.contains("failed on inputs of shapes [2, 6, 2]"),
        "{err}"
    );
    assert!(err.contains("expected: 8, but got: 6"), "{err}");
}

#[test]
fn configuration_errors_name_the_key() {
    // K disagrees with the package's metadata.
    let e = build(&spec(&pt2(), ", modes: 4").replace(&format!("modes: {K}, "), ""))
        .err()
        .unwrap();
    assert_eq!(e.0[0].path, "model.params.modes", "{e}");
    assert!(e.0[0].message.contains("K = 3"), "{e}");
    let e = build(&spec(&pt2(), ", neighbours: true")).err().unwrap();
    assert_eq!(e.0[0].path, "model.params.neighbours", "{e}");
    // Another PyTorch: named in the message with the linked version.
    let old = patched("old.pt2", r#"{"cuqds.torch_version": "2.99.0"}"#);
    let e = build(&spec(&old, "")).err().unwrap();
    assert_eq!(e.0[0].path, "model.params.path");
    assert!(
        e.0[0].message.contains("PyTorch 2.99.0") && e.0[0].message.contains("libtorch 2."),
        "{e}"
    );
}

#[test]
fn a_package_for_another_device_is_a_clear_error() {
    // The metadata of a package compiled for CUDA (it is not loaded on the CPU).
    let cuda = patched(
        "cuda.pt2",
        r#"{"AOTI_DEVICE_KEY": "cuda", "cuqds.device": "cuda"}"#,
    );
    let mut m = build(&spec(&cuda, "")).unwrap();
    let err = m.predict(&data(L, J).test).unwrap_err().to_string();
    assert!(
        err.contains("compiled for cuda") && err.contains("runs on cpu"),
        "{err}"
    );
    let err = m
        .trainable()
        .unwrap()
        .to_device(tch::Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("train.device: cuda"), "{err}");
    // And a CPU package asked to run on a GPU.
    let mut m = build(&spec(&pt2(), "")).unwrap();
    let err = m
        .trainable()
        .unwrap()
        .to_device(tch::Device::Cuda(0))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("compiled for cpu") && err.contains("cuda:0"),
        "{err}"
    );
}
