//! The model suite: every model of the registry `MODELS`, checked the same way; a new
//! model is covered by its file and its registry line, nothing else.
//!
//! ```text
//! cargo test --release -p cuqds-engine --test models            # every model
//! cargo test --release -p cuqds-engine --test models -- mlp     # one model
//! ```
//!
//! Per model, built with its defaults (seed 1) on small synthetic data (L = 8, J = 12):
//!
//! * **shapes**: trained (or fitted) and predicted, the predictions have K = `modes()`
//!   modes of J steps for every sample, finite values, probabilities ≥ 0 that sum to 1
//!   (the trainer's and inference's own output checks run on the way);
//! * **determinism**: two trainings with the same seed give identical weights and
//!   predictions (and a gradient-trained model with another seed other weights);
//! * **training**: for a model the optimiser steps, the validation loss falls from the
//!   first epoch to the last;
//! * **checkpoint**: the trained weights saved and loaded into a model built with
//!   another seed give identical predictions;
//! * **parameters**: where `docs/models.md`'s table of built-in models documents a
//!   count, the model has it at L = 20, J = 30.
//!
//! A model whose parameters include `path` needs a file (TorchScript, `torch.export`
//! package, predictions file) and is reported as skipped: its own tests cover it
//! (`engine/tests/training/external.rs`, `tests/integration/torch_export.rs`).
//!
//! The binary has its own small test runner (`harness = false`): the checks are
//! driven by the registry at run time, one case per model, and a filter selects cases
//! by substring as libtest's does. The case `broken_models_fail_the_suite` runs the
//! suite over a test-only registry of deliberately broken models (`broken.rs` next to this file)
//! and asserts that each fails the check it breaks.
mod broken;
#[path = "../common/mod.rs"]
mod common;

// The worked example of docs/models.md, registered exactly as a shipped model is (its
// file `models/tcn.rs` and this line), to show that the suite covers a new model.
cuqds_contract::registry!(static EXAMPLES: "model", dyn TorchModel = [tcn]);

use common::*;
use cuqds::config::TrainConfig;
use cuqds_contract::{PluginSpec, Predictions, Registry, Splits, Trajectories};
use cuqds_contract_torch::train::parameter_count;
use cuqds_contract_torch::TorchModel;
use cuqds_engine::train::{load_store, save_store, CacheOptions, TrainReport};
use cuqds_plugins_torch::MODELS;
use std::panic::{catch_unwind, AssertUnwindSafe};

/// What one model's run of the suite found.
#[derive(Debug, Default)]
pub struct Outcome {
    /// `(check, why)` of every failed check.
    pub failures: Vec<(&'static str, String)>,
    /// Checks that do not apply, and why.
    pub notes: Vec<String>,
}

impl Outcome {
    fn fail(&mut self, check: &'static str, why: impl Into<String>) {
        self.failures.push((check, why.into()));
    }
    /// Whether `check` failed with a message containing every one of `words`.
    pub fn failed(&self, check: &str, words: &[&str]) -> bool {
        self.failures
            .iter()
            .any(|(c, why)| *c == check && words.iter().all(|w| why.contains(w)))
    }
}

/// A built model of `registry` with its defaults.
fn build(
    registry: &Registry<dyn TorchModel>,
    name: &str,
    seed: u64,
) -> Result<Box<dyn TorchModel>, String> {
    registry
        .build(&PluginSpec::named(name), &ctx("model", seed))
        .map_err(|p| p.to_string())
}

/// Train (or fit) a model with `cfg` on `data`: the report (`None` when the model is
/// not trained by gradient).
fn fit(
    m: &mut dyn TorchModel,
    name: &str,
    seed: u64,
    cfg: &TrainConfig,
    data: &Splits,
) -> Result<Option<TrainReport>, String> {
    let Some(tm) = m.trainable() else {
        m.fit(&data.train, &data.val).map_err(|e| e.to_string())?;
        return Ok(None);
    };
    let spec = PluginSpec::named(name);
    let est = PluginSpec::named("none");
    let cache = CacheOptions::default();
    trainer(cfg, seed, &spec, &est, &cache)
        .run(tm, None, &data.train, &data.val)
        .map(Some)
        .map_err(|e| e.to_string())
}

/// A trained model, its weights and its predictions on the test split.
struct Trained {
    model: Box<dyn TorchModel>,
    report: Option<TrainReport>,
    weights: Vec<(String, Vec<f32>)>,
    predictions: Predictions,
}

fn train(
    registry: &Registry<dyn TorchModel>,
    name: &str,
    seed: u64,
    cfg: &TrainConfig,
    data: &Splits,
) -> Result<Trained, String> {
    let mut model = build(registry, name, seed)?;
    let report = fit(model.as_mut(), name, seed, cfg, data)?;
    let predictions = model.predict(&data.test).map_err(|e| e.to_string())?;
    let weights = model
        .trainable()
        .map(|t| weights(t.var_store()))
        .unwrap_or_default();
    Ok(Trained {
        model,
        report,
        weights,
        predictions,
    })
}

/// The shape and probability rules of predictions of `data` at K = `k` (the
/// inference check of the engine), and a positive sum of every sample's probabilities
/// (the contract does not require them to sum to one).
fn check_predictions(
    name: &str,
    p: &Predictions,
    data: &Trajectories,
    k: usize,
) -> Result<(), String> {
    let (n, j) = (data.len(), data.pred_len);
    cuqds_contract_torch::train::check_predictions(name, "test split", p, n, k, j)
        .map_err(|e| e.to_string())?;
    for (i, row) in p.probs.chunks(k.max(1)).enumerate() {
        let sum: f64 = row.iter().sum();
        // NaN fails too.
        if sum.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
            return Err(format!("sample {i}: probabilities {row:?} sum to {sum}"));
        }
    }
    Ok(())
}

/// The documented parameter count of `name`: the last cell of its row in the table of
/// built-in models of `docs/models.md` (`| \`name\` | … | 68,974 |`), if a number.
fn documented_parameters(name: &str) -> Option<usize> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/models.md");
    let text = std::fs::read_to_string(path).ok()?;
    let row = text
        .lines()
        .find(|l| l.starts_with(&format!("| `{name}` |")))?;
    let last = row.trim_end_matches('|').rsplit('|').next()?.trim();
    last.replace(',', "").parse().ok()
}

/// The data every check uses (L = 8, J = 12) and the data of the documented counts.
fn suite_data() -> (Splits, Splits) {
    let small = small_data(1);
    let docs = load_data("{name: synthetic, params: {train: 20, val: 5, test: 5}}", 0);
    (small, docs)
}

/// Every check of the suite for `name` of `registry`.
pub fn check_model(registry: &Registry<dyn TorchModel>, name: &str) -> Outcome {
    one_thread();
    let mut out = Outcome::default();
    let needs_file = registry
        .get(name)
        .map(|p| (p.defaults)()["path"].is_string())
        .unwrap_or(false);
    if needs_file {
        out.notes.push(format!(
            "skipped: `{name}` needs a file (params.path); its own tests cover it"
        ));
        return out;
    }
    let (data, docs) = suite_data();
    let cfg = TrainConfig {
        epochs: 2,
        ..quick_cfg()
    };
    // shapes
    let a = match train(registry, name, 5, &cfg, &data) {
        Ok(a) => a,
        Err(e) => {
            out.fail("shapes", format!("training or prediction failed: {e}"));
            return out;
        }
    };
    if let Err(e) = check_predictions(name, &a.predictions, &data.test, a.model.modes()) {
        out.fail("shapes", e);
    }
    determinism(registry, name, &cfg, &data, &a, &mut out);
    loss_falls(registry, name, &data, &mut out);
    round_trip(registry, name, &data, a, &mut out);
    parameters(registry, name, &docs, &mut out);
    out
}

fn determinism(
    registry: &Registry<dyn TorchModel>,
    name: &str,
    cfg: &TrainConfig,
    data: &Splits,
    a: &Trained,
    out: &mut Outcome,
) {
    match train(registry, name, 5, cfg, data) {
        Err(e) => out.fail("determinism", format!("second training failed: {e}")),
        Ok(b) => {
            if b.weights != a.weights {
                out.fail("determinism", "the same seed gave other weights");
            }
            if b.predictions != a.predictions {
                out.fail("determinism", "the same seed gave other predictions");
            }
            let losses = |r: &Option<TrainReport>| {
                r.as_ref().map(|r| {
                    let e = &r.epochs;
                    e.iter()
                        .map(|e| (e.train_loss, e.val_loss))
                        .collect::<Vec<_>>()
                })
            };
            if losses(&a.report) != losses(&b.report) {
                out.fail("determinism", "the same seed gave other losses");
            }
        }
    }
    let stepped = a.report.as_ref().is_some_and(|r| !r.epochs.is_empty());
    if stepped {
        match train(registry, name, 6, cfg, data) {
            Ok(c) if c.weights == a.weights => {
                out.fail("determinism", "another seed gave the same weights")
            }
            Ok(_) => {}
            Err(e) => out.fail("determinism", format!("training with seed 6 failed: {e}")),
        }
    }
}

fn loss_falls(registry: &Registry<dyn TorchModel>, name: &str, data: &Splits, out: &mut Outcome) {
    let cfg = TrainConfig {
        epochs: 4,
        lr: 3e-3,
        ..quick_cfg()
    };
    let r = match train(registry, name, 1, &cfg, data) {
        Ok(t) => t.report,
        Err(e) => return out.fail("training", e),
    };
    match r.as_ref().map(|r| &r.epochs[..]) {
        None | Some([]) => out
            .notes
            .push("training: not trained by gradient (fitted, frozen or analytic)".into()),
        Some(epochs) => {
            let (first, last) = (epochs[0].val_loss, epochs[epochs.len() - 1].val_loss);
            // A NaN loss fails too.
            if last.partial_cmp(&first) != Some(std::cmp::Ordering::Less) {
                out.fail(
                    "training",
                    format!("the validation loss did not fall in 4 epochs: {first} -> {last}"),
                );
            }
        }
    }
}

fn round_trip(
    registry: &Registry<dyn TorchModel>,
    name: &str,
    data: &Splits,
    mut a: Trained,
    out: &mut Outcome,
) {
    let Some(tm) = a.model.trainable() else {
        return out
            .notes
            .push("checkpoint: no weights (not a trainable model)".into());
    };
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("model.safetensors");
    let result = (|| -> Result<Predictions, String> {
        save_store(tm.var_store(), &path).map_err(|e| e.to_string())?;
        let mut b = build(registry, name, 99)?;
        let tb = b.trainable().ok_or("a rebuilt model is not trainable")?;
        tb.prepare(&data.train).map_err(|e| e.to_string())?;
        load_store(tb.var_store(), &path).map_err(|e| e.to_string())?;
        b.predict(&data.test).map_err(|e| e.to_string())
    })();
    match result {
        Err(e) => out.fail("checkpoint", e),
        Ok(p) if p != a.predictions => {
            out.fail("checkpoint", "the loaded weights predict differently")
        }
        Ok(_) => {}
    }
}

fn parameters(registry: &Registry<dyn TorchModel>, name: &str, docs: &Splits, out: &mut Outcome) {
    let Some(want) = documented_parameters(name) else {
        return out
            .notes
            .push("parameters: no count in docs/models.md".into());
    };
    let got = build(registry, name, 0).and_then(|mut m| match m.trainable() {
        None => Ok(0),
        Some(tm) => {
            tm.prepare(&docs.train).map_err(|e| e.to_string())?;
            Ok(parameter_count(tm.var_store()))
        }
    });
    match got {
        Ok(n) if n == want => {}
        Ok(n) => out.fail(
            "parameters",
            format!("{n} parameters at L = 20, J = 30; docs/models.md says {want}"),
        ),
        Err(e) => out.fail("parameters", e),
    }
}

/// `docs/models.md` shows `models/tcn.rs` (from its first `use` on) verbatim.
fn docs_example_is_tcn_rs() -> Result<Vec<String>, String> {
    let root = env!("CARGO_MANIFEST_DIR");
    let read = |p: &str| std::fs::read_to_string(format!("{root}/{p}")).map_err(|e| e.to_string());
    let (docs, tcn) = (read("../docs/models.md")?, read("tests/models/tcn.rs")?);
    let code = tcn.find("use ").map_or(&tcn[..], |i| &tcn[i..]);
    if docs.contains(code) {
        Ok(Vec::new())
    } else {
        Err("docs/models.md's tcn example differs from engine/tests/models/tcn.rs".into())
    }
}

/// One case of the runner: its name and what it runs (`Err`: why it failed).
type Case = (String, Box<dyn Fn() -> Result<Vec<String>, String>>);

fn model_case(registry: &'static Registry<dyn TorchModel>, name: &'static str) -> Case {
    let run = move || {
        let out = check_model(registry, name);
        if out.failures.is_empty() {
            Ok(out.notes)
        } else {
            let lines: Vec<String> = out
                .failures
                .iter()
                .map(|(c, why)| format!("  {c}: {why}"))
                .collect();
            Err(format!("model `{name}` failed:\n{}", lines.join("\n")))
        }
    };
    (format!("models::{name}"), Box::new(run))
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (mut filters, mut skips, mut list) = (Vec::new(), Vec::new(), false);
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--list" => list = true,
            "--skip" => skips.extend(it.next().cloned()),
            // libtest options that take a value: the value is not a filter.
            "--test-threads" | "--format" | "--color" | "-Z" | "--logfile" => {
                it.next();
            }
            s if s.starts_with('-') => {}
            s => filters.push(s.to_string()),
        }
    }
    let mut cases: Vec<Case> = MODELS.names().map(|n| model_case(&MODELS, n)).collect();
    cases.extend(
        EXAMPLES
            .names()
            .map(|n| (format!("examples::{n}"), model_case(&EXAMPLES, n).1)),
    );
    cases.push((
        "examples::tcn_is_the_example_of_docs_models_md".into(),
        Box::new(docs_example_is_tcn_rs),
    ));
    cases.push((
        "broken_models_fail_the_suite".into(),
        Box::new(broken::broken_models_fail_the_suite),
    ));
    let chosen: Vec<&Case> = cases
        .iter()
        .filter(|(n, _)| filters.is_empty() || filters.iter().any(|f| n.contains(f.as_str())))
        .filter(|(n, _)| !skips.iter().any(|s| n.contains(s.as_str())))
        .collect();
    if list {
        for (n, _) in &chosen {
            println!("{n}: test");
        }
        return;
    }
    let plural = if chosen.len() == 1 { "" } else { "s" };
    println!("\nrunning {} test{plural}", chosen.len());
    let mut failed = Vec::new();
    for (n, run) in &chosen {
        let result = catch_unwind(AssertUnwindSafe(run))
            .unwrap_or_else(|p| Err(format!("panicked: {:?}", p.downcast_ref::<String>())));
        match result {
            Ok(notes) => {
                println!("test {n} ... ok");
                for note in notes {
                    println!("    {note}");
                }
            }
            Err(why) => {
                println!("test {n} ... FAILED\n{why}");
                failed.push(n.clone());
            }
        }
    }
    let (passed, n_failed) = (chosen.len() - failed.len(), failed.len());
    let status = if failed.is_empty() { "ok" } else { "FAILED" };
    println!("\ntest result: {status}. {passed} passed; {n_failed} failed");
    if !failed.is_empty() {
        std::process::exit(101);
    }
}
