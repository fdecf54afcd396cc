//! Models from outside: TorchScript files (frozen and fine-tuned) and predictions
//! files.
use super::*;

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
    // The same through the CLI: an error exit naming the model and both shapes,
    // not a panic.
    let cfg = tmp.path().join("wrong.yaml");
    let yaml = format!(
        "dataset: {{name: synthetic, params: {{train: 100, val: 50, test: 50, obs_len: 8, \
         pred_len: 12}}}}\nmodel: {{name: torchscript, params: {{path: {}, modes: 3}}}}\n\
         estimator: {{name: constant}}\ncalibrator: {{name: none}}\n\
         train: {{epochs: 1, device: cpu, threads: 1}}\n",
        file.display()
    );
    std::fs::write(&cfg, yaml).unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_cuqds-engine"))
        .args(["run", cfg.to_str().unwrap(), "--quiet", "--out"])
        .arg(tmp.path().join("out"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        matches!(o.status.code(), Some(1 | 2)),
        "{:?}: {stderr}",
        o.status
    );
    for w in ["torchscript", "[2, 3, 10, 2]", "[2, 3, 12, 2]"] {
        assert!(stderr.contains(w), "{w} missing: {stderr}");
    }
    assert!(!stderr.contains("panicked"), "{stderr}");
    // A missing file is a configuration error naming the key.
    let bad: PluginSpec =
        serde_yaml::from_str("{name: torchscript, params: {path: /nonexistent/model.pt}}").unwrap();
    let problems = MODELS.build(&bad, &ctx("model", 0)).err().unwrap();
    assert_eq!(problems.0[0].path, "model.params.path");
}

/// Write a predictions file (see the `predictions` plugin's schema).
fn write_predictions(path: &Path, ids: &[u64], probs: &[Vec<f64>], modes: &[Vec<f64>]) {
    use arrow_array::types::Float64Type;
    use arrow_array::{ArrayRef, ListArray, UInt64Array};
    use std::sync::Arc;
    let list = |rows: &[Vec<f64>]| -> ArrayRef {
        Arc::new(ListArray::from_iter_primitive::<Float64Type, _, _>(
            rows.iter().map(|r| Some(r.iter().map(|&v| Some(v)))),
        ))
    };
    let batch = arrow_array::RecordBatch::try_from_iter([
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
