//! Real-data tests of the dataset loaders on the shipped samples in `../shared/data`
//! (override with `CUQDS_DATA`). Without the data these tests print why they skip;
//! with the `CI` environment variable set, missing data is a failure.
use crate::common::{data_root, repo};
use cuqds::config;
use cuqds::contract::{BuildCtx, Dataset, PluginSpec, Splits, Trajectories, D};
use cuqds::plugins::DATASETS;
use std::collections::HashMap;
use std::path::PathBuf;

/// The data folder `sub`, or `None` (test skipped) when it is missing outside CI.
fn data(sub: &str) -> Option<PathBuf> {
    let p = data_root().join(sub);
    if p.is_dir() {
        return Some(p);
    }
    if std::env::var_os("CI").is_some() {
        panic!(
            "CI is set but the real data folder {} is missing",
            p.display()
        );
    }
    eprintln!(
        "SKIPPED: {} is missing (set CUQDS_DATA or provide ../shared/data)",
        p.display()
    );
    None
}

fn build(name: &str, params: &str) -> Box<dyn Dataset> {
    let ctx = BuildCtx::standalone("dataset");
    let spec = PluginSpec {
        name: name.into(),
        params: serde_yaml::from_str(params).unwrap(),
    };
    DATASETS
        .build(&spec, &ctx)
        .unwrap_or_else(|e| panic!("{e}"))
}

fn check_split(t: &Trajectories) {
    t.validate().unwrap();
    assert!(!t.is_empty());
    assert!(t.timestamp.windows(2).all(|w| w[0] <= w[1]), "stream order");
    // Agent-centric: the last observed point of every sample is the origin.
    for i in 0..t.len() {
        let h = t.history_of(i);
        assert_eq!(&h[(t.obs_len - 1) * D..], &[0.0, 0.0]);
    }
}

fn skipped(s: &Splits) -> HashMap<String, usize> {
    s.info.skipped.iter().cloned().collect()
}

#[test]
fn argoverse1_all_shipped_files() {
    let Some(root) = data("argoverse1_sample") else {
        return;
    };
    let ds = build(
        "argoverse1",
        &format!(
            "{{root: '{}', split: {{kind: time, train: 0.6, val: 0.2, test: 0.2}}}}",
            root.display()
        ),
    );
    let s = ds.load().unwrap();
    for t in [&s.train, &s.val, &s.test] {
        check_split(t);
        assert_eq!((t.obs_len, t.pred_len), (20, 30));
    }
    // 150 real sequences; the 2-timestamp API fixture is skipped and counted.
    assert_eq!(s.train.len() + s.val.len() + s.test.len(), 150);
    assert_eq!((s.train.len(), s.val.len(), s.test.len()), (90, 30, 30));
    assert_eq!(
        skipped(&s)["sequences whose AGENT track is shorter than 50 steps"],
        1
    );
    assert!(
        s.info.protocol.contains("151 sequences: 81 MIA, 70 PIT"),
        "{}",
        s.info.protocol
    );
    // Time split: train ends before validation starts, which ends before test.
    assert!(s.train.timestamp.last() <= s.val.timestamp.first());
    assert!(s.val.timestamp.last() <= s.test.timestamp.first());
    // Sequence 4791 (MIA, 60 tracks): neighbours present and masked.
    let all: Vec<&Trajectories> = vec![&s.train, &s.val, &s.test];
    let (t, i) = all
        .iter()
        .find_map(|t| t.ids.iter().position(|&id| id == 4791).map(|i| (*t, i)))
        .expect("sequence 4791 loaded");
    assert_eq!(t.scene_name(i), "MIA");
    let nb = t.neighbours.as_ref().unwrap();
    assert_eq!(nb.max, 10);
    assert!(nb.mask[i * 10..(i + 1) * 10].iter().all(|&m| m));
    // Agents move: the 3 s future of a real sequence is not all at the origin.
    let fde = |t: &Trajectories, i: usize| {
        let f = t.future_of(i);
        f[f.len() - 2].hypot(f[f.len() - 1])
    };
    assert!(fde(t, i) > 1.0);
}

#[test]
fn argoverse1_city_shift() {
    let Some(root) = data("argoverse1_sample/extra_sequences/data") else {
        return;
    };
    let ds = build(
        "argoverse1",
        &format!(
            "{{root: '{}', split: {{kind: city, train: [MIA], test: [PIT], val_fraction: 0.25}}}}",
            root.display()
        ),
    );
    let s = ds.load().unwrap();
    for t in [&s.train, &s.val, &s.test] {
        check_split(t);
    }
    // SOURCE.md: 77 MIA / 68 PIT sequences.
    assert_eq!(s.train.len() + s.val.len(), 77);
    assert_eq!(s.val.len(), 19);
    assert_eq!(s.test.len(), 68);
    assert_eq!(s.train.scene_names, vec!["MIA"]);
    assert_eq!(s.test.scene_names, vec!["PIT"]);
    assert!(s.train.timestamp.last() <= s.val.timestamp.first());
}

#[test]
fn argoverse2_shipped_scenario() {
    let Some(root) = data("av2_sample") else {
        return;
    };
    // The focal track has all 110 timesteps: sliding windows of 50 with stride 10 start
    // at 0, 10, …, 60 → 7 samples, split 5 / 1 / 1 in time order.
    let ds = build(
        "argoverse2",
        &format!(
            "{{root: '{}', obs_len: 20, pred_len: 30, stride: 10}}",
            root.display()
        ),
    );
    let s = ds.load().unwrap();
    for t in [&s.train, &s.val, &s.test] {
        check_split(t);
        assert_eq!(t.scene_names, vec!["austin"]);
    }
    assert_eq!((s.train.len(), s.val.len(), s.test.len()), (5, 1, 1));
    assert!(s.train.timestamp.last() < s.val.timestamp.first());
    // All tracks: more samples; tracks not covering a window are skipped and counted.
    let ds = build(
        "argoverse2",
        &format!(
            "{{root: '{}', obs_len: 20, pred_len: 30, stride: 10, agents: all}}",
            root.display()
        ),
    );
    let s = ds.load().unwrap();
    let n = s.train.len() + s.val.len() + s.test.len();
    let sk = skipped(&s);
    let not_covering = sk
        .get("tracks not covering the 50-step window (history + future)")
        .copied()
        .unwrap_or(0);
    // 58 tracks × 7 windows, each either a sample or counted as skipped.
    assert_eq!(n + not_covering, 58 * 7, "{sk:?}");
    assert!(n > 7);
    // The standard AV2 window (50 observed, 60 future) on the focal track alone is one
    // sample: too few for three splits, which is reported as an error.
    let ds = build("argoverse2", &format!("{{root: '{}'}}", root.display()));
    let e = ds.load().unwrap_err().to_string();
    assert!(e.contains("split is empty"), "{e}");
}

#[test]
fn eth_ucy_five_leave_one_out_splits() {
    let Some(root) = data("eth_ucy/raw") else {
        return;
    };
    let test_files: [(&str, &[&str]); 5] = [
        ("eth", &["biwi_eth"]),
        ("hotel", &["biwi_hotel"]),
        ("univ", &["students001", "students003"]),
        ("zara1", &["crowds_zara01"]),
        ("zara2", &["crowds_zara02"]),
    ];
    for (scene, files) in test_files {
        let ds = build(
            "eth_ucy",
            &format!("{{root: '{}', scene: {scene}}}", root.display()),
        );
        let s = ds.load().unwrap();
        for t in [&s.train, &s.val, &s.test] {
            check_split(t);
            assert_eq!((t.obs_len, t.pred_len, t.dt), (8, 12, 0.4));
        }
        assert_eq!(s.test.scene_names, files.to_vec(), "{scene}");
        // Leave one out: the held-out files are not in training.
        for f in files {
            assert!(
                !s.train.scene_names.iter().any(|n| n.starts_with(f)),
                "{scene}"
            );
        }
        assert!(s.train.len() > s.test.len() || scene == "univ", "{scene}");
        assert!(
            s.info.protocol.contains("Social-GAN windowing"),
            "{}",
            s.info.protocol
        );
        // Every sample of a kept window has at least one neighbour (windows have ≥ 2).
        let nb = s.test.neighbours.as_ref().unwrap();
        for i in 0..s.test.len() {
            assert!(nb.mask[i * nb.max], "{scene} sample {i} has no neighbour");
        }
        eprintln!(
            "{scene}: {} / {} / {} samples; skipped {:?}",
            s.train.len(),
            s.val.len(),
            s.test.len(),
            s.info.skipped
        );
    }
}

#[test]
fn shipped_configs_validate() {
    let dir = repo().join("configs");
    for (name, cells) in [
        ("argoverse1-city-shift.yaml", 3),
        ("eth-ucy.yaml", 15),
        ("argoverse2.yaml", 3),
    ] {
        let e = config::load(&dir.join(name)).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(e.cells.len(), cells, "{name}");
    }
}

/// `cuqds evaluate` end to end: predictions = ground truth shifted 1 m along x, so
/// minADE = minFDE = 1 exactly and nothing is a miss.
#[test]
fn evaluate_cli_against_a_dataset_config() {
    let Some(root) = data("eth_ucy/raw") else {
        return;
    };
    let s = build(
        "eth_ucy",
        &format!("{{root: '{}', scene: eth}}", root.display()),
    )
    .load()
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut csv = String::from("sample_id,mode,step,x,y,probability\n");
    for i in 0..s.test.len() {
        for (j, p) in s.test.future_of(i).chunks(2).enumerate() {
            csv.push_str(&format!(
                "{},0,{j},{},{},1\n",
                s.test.ids[i],
                p[0] + 1.0,
                p[1]
            ));
        }
    }
    let preds = dir.path().join("p.csv");
    std::fs::write(&preds, csv).unwrap();
    let out = dir.path().join("m.json");
    let config = repo().join("configs/eth-ucy.yaml");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_cuqds"))
        .args([
            "evaluate",
            preds.to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
        ])
        .args(["--k", "1,6", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        stdout.contains("| 1 | 1.0000 | 1.0000 | 0.0000 | 1.0000 "),
        "{stdout}"
    );
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(j["samples"], s.test.len());
    assert!((j["metrics"]["min_fde_6"].as_f64().unwrap() - 1.0).abs() < 1e-9);
}

/// Bad prediction files exit with code 2 and a located message (no data needed).
#[test]
fn evaluate_cli_rejects_bad_input_with_exit_code_2() {
    let dir = tempfile::tempdir().unwrap();
    let truth = dir.path().join("t.csv");
    std::fs::write(&truth, "sample_id,step,x,y\n1,0,0,0\n").unwrap();
    let preds = dir.path().join("p.csv");
    std::fs::write(&preds, "sample_id,mode,step,x,y\n1,0,0,inf,0\n").unwrap();
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_cuqds"))
        .args([
            "evaluate",
            preds.to_str().unwrap(),
            "--truth",
            truth.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("p.csv:line 2: x is NaN or infinite"), "{err}");
    // A good file with the default output path next to the predictions.
    std::fs::write(&preds, "sample_id,mode,step,x,y\n1,0,0,3,4\n").unwrap();
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_cuqds"))
        .args([
            "evaluate",
            preds.to_str().unwrap(),
            "--truth",
            truth.to_str().unwrap(),
            "--k",
            "1",
        ])
        .output()
        .unwrap();
    assert!(run.status.success());
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("p.metrics.json")).unwrap())
            .unwrap();
    assert_eq!(j["metrics"]["min_fde_1"], 5.0);
    assert_eq!(j["metrics"]["mr_1"], 1.0);
    assert_eq!(j["metrics"]["brier_min_fde_1"], serde_json::Value::Null);
}

/// The `oracle` estimator needs the generator's noise model: on recorded data it is a
/// configuration error (exit 2) that names the dataset.
#[test]
fn oracle_estimator_refuses_recorded_data_naming_the_dataset() {
    let Some(root) = data("eth_ucy/raw") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("o.yaml");
    std::fs::write(
        &cfg,
        format!(
            "dataset: {{name: eth_ucy, params: {{root: {}, scene: hotel}}}}\n\
             model: {{name: constant_velocity, params: {{modes: 1}}}}\nestimator: oracle\n",
            root.display()
        ),
    )
    .unwrap();
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_cuqds"))
        .args(["run", cfg.to_str().unwrap(), "--quiet", "--out"])
        .arg(dir.path().join("out"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{err}");
    assert!(
        err.contains("`oracle` needs the data generator's noise model")
            && err.contains("(dataset `eth_ucy`)"),
        "{err}"
    );
}

// ---------------------------------------------------------------------------------------
// The dataset family suite: every dataset in the `DATASETS` registry, with no hand list.
// A dataset is exercised on the parameters of the first config in `configs/` (by file
// name) that uses it, resolved against that config's folder as a run would — so a new
// dataset is covered by its file, its registry line and the example config that shows
// users how to point it at data. A registered dataset that no config uses fails here.

/// The `dataset:` spec of the first shipped config that names `name`, with the folder
/// its relative paths resolve against.
fn example_spec(name: &str) -> Option<(PluginSpec, PathBuf)> {
    let dir = repo().join("configs");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        .collect();
    files.sort();
    files.into_iter().find_map(|f| {
        let v: serde_yaml::Value = serde_yaml::from_str(&std::fs::read_to_string(&f).ok()?).ok()?;
        let spec: PluginSpec = serde_yaml::from_value(v.get("dataset")?.clone()).ok()?;
        (spec.name == name).then(|| (spec, dir.clone()))
    })
}

/// Every sample as one key: its scene, its time, and its observed history and future
/// bit for bit. (Content alone is not enough: in the agent frame a standing pedestrian
/// is all zeros, in every scene.)
fn sample_keys(t: &Trajectories) -> Vec<(String, u64, Vec<u64>)> {
    (0..t.len())
        .map(|i| {
            let bits = t.history_of(i).iter().chain(t.future_of(i));
            let bits = bits.map(|v| v.to_bits()).collect();
            (t.scene_name(i).to_string(), t.timestamp[i].to_bits(), bits)
        })
        .collect()
}

/// The family's contract on one dataset; the failures found (empty: it passes).
fn dataset_suite(name: &str, ds: &dyn Dataset) -> Vec<String> {
    let mut fails = Vec::new();
    let s = match ds.load() {
        Ok(s) => s,
        Err(e) => return vec![format!("{name}: load failed: {e}")],
    };
    let splits = [("train", &s.train), ("val", &s.val), ("test", &s.test)];
    for (split, t) in splits {
        if let Err(e) = t.validate() {
            fails.push(format!("{name}/{split}: invalid: {e}"));
        }
        if t.is_empty() {
            fails.push(format!("{name}/{split}: empty"));
        }
        if !t.timestamp.windows(2).all(|w| w[0] <= w[1]) {
            fails.push(format!("{name}/{split}: not in stream (timestamp) order"));
        }
    }
    // Disjoint splits: no sample is in two of them (that would leak the test stream
    // into training or calibration).
    let mut seen: HashMap<(String, u64, Vec<u64>), &str> = HashMap::new();
    for (split, t) in splits {
        for k in sample_keys(t) {
            if let Some(other) = seen.insert(k, split) {
                if other != split {
                    fails.push(format!("{name}: a sample is in both {other} and {split}"));
                    break;
                }
            }
        }
    }
    // The same specification loads the same splits.
    match ds.load() {
        Ok(again)
            if again.train.history == s.train.history && again.test.future == s.test.future => {}
        Ok(_) => fails.push(format!("{name}: a second load gives other samples")),
        Err(e) => fails.push(format!("{name}: a second load failed: {e}")),
    }
    fails
}

/// A dataset with a `root` parameter pointed at a folder that does not exist fails
/// to build or to load, with an error that names the folder.
fn missing_root_fails(name: &str, spec: &PluginSpec) -> Option<String> {
    let mut params = spec.params.clone();
    let map = params.as_mapping_mut()?;
    map.get(serde_yaml::Value::from("root"))?;
    let missing = std::env::temp_dir().join("cuqds-no-such-data-root");
    map.insert("root".into(), missing.display().to_string().into());
    let spec = PluginSpec {
        name: name.into(),
        params,
    };
    let ctx = BuildCtx::standalone("dataset");
    let err = match DATASETS.build(&spec, &ctx) {
        Err(e) => e.to_string(),
        Ok(ds) => match ds.load() {
            Err(e) => e.to_string(),
            Ok(_) => return Some(format!("{name}: a missing root loaded without an error")),
        },
    };
    (!err.contains("cuqds-no-such-data-root"))
        .then(|| format!("{name}: the missing-root error does not name the folder: {err}"))
}

#[test]
fn every_registered_dataset_passes_the_family_suite() {
    let mut fails = Vec::new();
    for name in DATASETS.names() {
        let Some((spec, base)) = example_spec(name) else {
            fails.push(format!(
                "{name}: no config in configs/ uses it (add an example)"
            ));
            continue;
        };
        // Data the example points at must be there in CI; elsewhere a missing folder
        // skips that dataset with a printed reason.
        let root = spec.params.get("root").and_then(|r| r.as_str());
        if let Some(path) = root.map(|r| base.join(r)).filter(|p| !p.exists()) {
            assert!(
                std::env::var_os("CI").is_none(),
                "CI is set but {name}'s example data {} is missing",
                path.display()
            );
            eprintln!("SKIPPED {name}: {} is missing", path.display());
            continue;
        }
        let ctx = BuildCtx {
            base_dir: &base,
            ..BuildCtx::standalone("dataset")
        };
        match DATASETS.build(&spec, &ctx) {
            Ok(ds) => fails.extend(dataset_suite(name, ds.as_ref())),
            Err(e) => fails.push(format!("{name}: its example does not build: {e}")),
        }
        fails.extend(missing_root_fails(name, &spec));
    }
    assert!(fails.is_empty(), "dataset suite:\n{}", fails.join("\n"));
}

/// The suite can fail: a dataset whose test stream is out of order and repeats a
/// training sample is caught twice.
#[test]
fn the_dataset_suite_catches_a_broken_dataset() {
    struct Broken;
    impl Dataset for Broken {
        fn load(&self) -> cuqds::contract::PluginResult<Splits> {
            let ctx = BuildCtx::standalone("dataset");
            let spec = PluginSpec {
                name: "synthetic".into(),
                params: serde_yaml::from_str("{train: 300, val: 100, test: 100}").unwrap(),
            };
            let good = DATASETS.build(&spec, &ctx).unwrap().load()?;
            let mut s = good;
            let idx: Vec<usize> = (0..s.test.len()).rev().collect();
            s.test = s.test.select(&idx);
            // Leak: the validation stream is a training sample.
            s.val = s.train.select(&[0]);
            Ok(s)
        }
        fn describe(&self) -> String {
            "broken".into()
        }
    }
    let fails = dataset_suite("broken", &Broken);
    assert!(
        fails.iter().any(|f| f.contains("test: not in stream")),
        "{fails:?}"
    );
    assert!(
        fails.iter().any(|f| f.contains("both train and val")),
        "{fails:?}"
    );
}
