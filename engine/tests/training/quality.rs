//! What the built-in models achieve: linear's closed form, every learned model beats
//! constant velocity, the transformer's neighbour attention.
use super::*;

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
    let w = vs.variables()["heads.modes.weight"].shallow_clone();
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
/// docs/models.md.) One test per model, so that libtest trains them side by side.
fn beats_constant_velocity(yaml: &str) {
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
    let (m, _) = train_once(yaml, 1, &cfg, &data, None);
    let got = [1, 6].map(|k| mean_min_fde(m.as_ref(), &data.test, k));
    eprintln!("{yaml}: minFDE1/6 {got:?} vs constant velocity {base:?}");
    let k1 = yaml.contains("linear");
    assert!(
        got[1] < base[1] && (!k1 || got[0] < base[0]),
        "{yaml}: minFDE1/6 {got:?} vs constant velocity {base:?}"
    );
}

#[test]
fn linear_beats_constant_velocity() {
    beats_constant_velocity("{name: linear}");
}

#[test]
fn mlp_beats_constant_velocity() {
    beats_constant_velocity("{name: mlp, params: {hidden: [64, 64]}}");
}

#[test]
fn gru_beats_constant_velocity() {
    beats_constant_velocity("{name: gru, params: {hidden: 32}}");
}

#[test]
fn transformer_beats_constant_velocity() {
    beats_constant_velocity("{name: transformer, params: {dim: 16}}");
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
