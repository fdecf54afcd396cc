//! The joint loss L2: its gradient reaches the base model, every joint estimator
//! sends it, gpr's fit report.
use super::*;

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
