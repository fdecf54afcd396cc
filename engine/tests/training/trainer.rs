//! The trainer's settings and stages: bad settings reported together, early
//! stopping, plugins built once per run.
use super::*;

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
