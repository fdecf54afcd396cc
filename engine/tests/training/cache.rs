//! The checkpoint cache: reuse, stale and damaged entries, the code identity, the
//! closed-form fit skipped on a hit, a fuzz of the reader.
use super::*;
use cuqds_plugins_torch::models::linear::Linear;
use cuqds_plugins_torch::models::network::Model;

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

/// `linear` with a counter on `initialise`, its closed-form fit.
struct CountInit {
    inner: Model<Linear>,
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
            inner: Model::new("linear", Default::default(), 1),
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
        cuqds_engine::train::code_identity(),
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

/// An edit of the training code that keeps the weights' names and shapes (another
/// activation, padding or loop) must not reuse the old weights: the entry trained
/// under code identity A is stale under identity B, retrained (with B's weights, not
/// A's) and then reused under B.
#[test]
fn an_entry_trained_by_other_code_is_retrained_not_reused() {
    one_thread();
    let tmp = tempfile::tempdir().unwrap();
    let data = small_data(6);
    let cache = CacheOptions {
        dir: Some(tmp.path().to_path_buf()),
        retrain: false,
    };
    let cfg = quick_cfg();
    let spec: PluginSpec = serde_yaml::from_str(CACHED_MODEL).unwrap();
    let est = PluginSpec::named("none");
    let t = trainer(&cfg, 7, &spec, &est, &cache);
    let run = |code: &str, seed: u64| {
        // The model's seed stands for the edit: same names and shapes, other weights.
        let mut m = model(CACHED_MODEL, seed);
        let r = t
            .run_as(code, m.trainable().unwrap(), None, &data.train, &data.val)
            .unwrap();
        (r, weights(m.trainable().unwrap().var_store()))
    };
    let (a, wa) = run("code-a", 7);
    assert!(!a.cached);
    assert_eq!(a.code, "code-a");
    let (again, w_again) = run("code-a", 8);
    assert!(again.cached, "same code: the entry is reused");
    assert_eq!(w_again, wa, "reused weights are A's");
    let (b, wb) = run("code-b", 8);
    assert!(!b.cached, "other code: the entry must be retrained");
    assert_eq!(
        (b.key.as_str(), b.code.as_str()),
        (a.key.as_str(), "code-b")
    );
    assert_ne!(wb, wa, "B's training, not A's weights");
    let entry = tmp.path().join(&a.key);
    let key_json = std::fs::read_to_string(entry.join("key.json")).unwrap();
    assert!(key_json.contains(r#""code":"code-b""#), "{key_json}");
    let (b2, wb2) = run("code-b", 9);
    assert!(b2.cached && wb2 == wb, "the retrained entry is B's");
    // What the one-line notice says (the trainer prints "retraining: the cached
    // checkpoint <dir> is stale (…)").
    let json = cuqds_engine::train::cache_key_json(
        "small",
        &spec,
        None,
        &cfg,
        tch::Device::Cpu,
        7,
        "code-c",
    );
    let c = cuqds_engine::train::CheckpointCache::new(json, &cache, true);
    let mut m = model(CACHED_MODEL, 7);
    let tm = m.trainable().unwrap();
    tm.prepare(&data.train).unwrap();
    let err = c.load(tm, None).unwrap_err().to_string();
    assert_eq!(
        err,
        "trained by other code (code identity code-b, now code-c)"
    );
    // The real identity is neither: the entry is stale for the binary under test.
    let mut m = model(CACHED_MODEL, 7);
    let r = t
        .run(m.trainable().unwrap(), None, &data.train, &data.val)
        .unwrap();
    assert!(!r.cached);
    assert_eq!(r.code, cuqds_engine::train::code_identity());
}

/// The state files of the cached estimator fits under `cache`, with their bytes.
fn fit_states(cache: &Path) -> Vec<(std::path::PathBuf, Vec<u8>)> {
    let Ok(dirs) = std::fs::read_dir(cache.join("fits")) else {
        return Vec::new();
    };
    let mut out: Vec<_> = dirs
        .map(|d| d.unwrap().path().join("state.safetensors"))
        .filter(|p| p.exists())
        .map(|p| {
            let bytes = std::fs::read(&p).unwrap();
            (p, bytes)
        })
        .collect();
    out.sort();
    out
}

/// Post-hoc estimator fits (issue 25, warm reruns): saved after the fit, restored by
/// the next run with the same weights (identical metrics, the fit not run: its entry
/// left as it was), fitted over when damaged or under `--retrain`; and another
/// model's weights are another entry.
#[test]
fn estimator_fits_are_cached_restored_and_refitted_when_damaged() {
    one_thread();
    let tmp = tempfile::tempdir().unwrap();
    let yaml = EXPERIMENT.replace(
        "matrix:\n  calibrator: [none, split_cp]",
        "calibrator: {name: split_cp}\n\
         matrix:\n  model: [constant_velocity, mlp]\n  \
         estimator: [spci, {name: direct, params: {fit_epochs: 1}}]",
    );
    let exp = parse(&yaml, "t", tmp.path()).unwrap();
    let cache = tmp.path().join(".cache");
    let run = |name: &str, retrain: bool| {
        let opts = RunOptions {
            cache: CacheOptions {
                dir: Some(cache.clone()),
                retrain,
            },
            run_dir: Some(tmp.path().join(name)),
        };
        metrics_of(&pipeline::run(&exp, &TorchBackend, &QUIET, &NoSink, 1, &opts).unwrap())
    };
    let first = run("a", false);
    let states = fit_states(&cache);
    // constant_velocity + spci, + direct (post hoc); mlp + spci. mlp + direct trains
    // the head jointly: its fit keeps the trained head and leaves nothing to cache.
    assert_eq!(states.len(), 3, "{states:?}");
    let modified = |p: &Path| std::fs::metadata(p).unwrap().modified().unwrap();
    let before: Vec<_> = states.iter().map(|(p, _)| modified(p)).collect();

    assert_eq!(
        run("b", false),
        first,
        "restored fits give the same metrics"
    );
    let after: Vec<_> = states.iter().map(|(p, _)| modified(p)).collect();
    assert_eq!(
        before, after,
        "a restored fit is not fitted and saved again"
    );

    // A flipped byte: reported, fitted over (the same metrics), the entry rewritten.
    let (path, bytes) = &states[0];
    let mut bad = bytes.clone();
    let last = bad.len() - 1;
    bad[last] ^= 0x55;
    std::fs::write(path, &bad).unwrap();
    assert_eq!(run("c", false), first);
    assert_eq!(
        &std::fs::read(path).unwrap(),
        bytes,
        "the entry is fitted over"
    );

    // --retrain fits again and writes the same state.
    assert_eq!(run("d", true), first);
    assert_eq!(fit_states(&cache), states);

    // Another seed: other weights and data, other entries.
    let exp2 = parse(&yaml.replace("seed: 3", "seed: 4"), "t", tmp.path()).unwrap();
    let opts = RunOptions {
        cache: CacheOptions {
            dir: Some(cache.clone()),
            retrain: false,
        },
        run_dir: Some(tmp.path().join("e")),
    };
    pipeline::run(&exp2, &TorchBackend, &QUIET, &NoSink, 1, &opts).unwrap();
    assert_eq!(fit_states(&cache).len(), 6);
}
