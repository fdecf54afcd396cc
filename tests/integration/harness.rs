//! Integration tests of the harness: configuration errors, the CLI end to end on small
//! synthetic data, determinism, and the libtorch setup.
use crate::common::{repo, summary};
use cuqds::config;
use cuqds::plugins::CALIBRATORS;
use std::path::{Path, PathBuf};
use std::process::Command;

fn problems(yaml: &str) -> Vec<String> {
    match config::parse_with(yaml, "t", Path::new("."), cuqds_engine::families()) {
        Ok(_) => Vec::new(),
        Err(p) => p.0.iter().map(|p| p.to_string()).collect(),
    }
}

const OK_BASE: &str = "model: {name: constant_velocity}\n";

#[test]
fn bad_configs_give_exact_messages() {
    let calibrators = CALIBRATORS.names().collect::<Vec<_>>().join(", ");
    let cases: Vec<(String, String)> = vec![
        (
            format!("{OK_BASE}modle: {{name: constant_velocity}}\n"),
            "modle: unknown key `modle`; known: name, seed, alpha, dataset, model, estimator, region, calibrator, train, metrics, output, groups, tables, matrix, score (did you mean `model`?)".into(),
        ),
        (
            format!("{OK_BASE}calibrator: {{name: p_contrl}}\n"),
            format!("calibrator.name: unknown calibrator `p_contrl`; known: {calibrators} (did you mean `p_control`?)"),
        ),
        (
            format!("{OK_BASE}calibrator: {{name: p_control, params: {{beta: abc}}}}\n"),
            "calibrator.params.beta: invalid type: string \"abc\", expected f64".into(),
        ),
        (
            format!("{OK_BASE}calibrator: {{name: p_control, params: {{beta: -1}}}}\n"),
            "calibrator.params.beta: expected a finite number > 0, got -1".into(),
        ),
        (
            format!("{OK_BASE}calibrator: {{name: p_control, params: {{betta: 1}}}}\n"),
            "calibrator.params.betta: unknown parameter `betta`; known: beta, q0 (did you mean `beta`?)".into(),
        ),
        (format!("{OK_BASE}alpha: 1.5\n"), "alpha: expected a number in (0, 1), found 1.5".into()),
        (
            format!("{OK_BASE}matrix:\n  calibrator: []\n"),
            "matrix.calibrator: an axis must list at least one value".into(),
        ),
        (
            format!("{OK_BASE}matrix:\n  calibrator: [none, {{name: splitcp}}]\n"),
            format!("matrix.calibrator[1].name: unknown calibrator `splitcp`; known: {calibrators} (did you mean `split_cp`?)"),
        ),
        (
            format!("{OK_BASE}train: {{epochs: many}}\n"),
            "train.epochs: invalid type: string \"many\", expected usize".into(),
        ),
        ("dataset: synthetic\n".into(), "model: missing: expected `{ name: ..., params: {...} }`".into()),
        (
            format!("{OK_BASE}score: box\nregion: tube\n"),
            "score: `score` is the old name of `region`: give one of them, not both".into(),
        ),
        (
            format!("{OK_BASE}region: {{name: modes, params: {{m: 2, p: 0.5}}}}\n"),
            "region.params.p: give either m (the top m modes) or p (the modes holding mass p), not both".into(),
        ),
        // Filters that match nothing (issue 24): they would silently change nothing.
        (
            format!("{OK_BASE}matrix:\n  calibrator: [none, p_control]\n  exclude: [{{calibrator: p_contrl}}]\n"),
            "matrix.exclude[0].calibrator: `p_contrl` is not a value of axis `calibrator`, so the rule excludes nothing; values: none, p_control".into(),
        ),
        (
            format!("{OK_BASE}matrix: {{calibrator: [none, p_control]}}\ntables:\n  - {{rows: [calibrator], metrics: [cr], where: {{estimatr: [gpr]}}}}\n"),
            "tables[0].where.estimatr: unknown axis `estimatr`; known: calibrator, model, estimator (did you mean `estimator`?)".into(),
        ),
        (
            format!("{OK_BASE}matrix: {{calibrator: [none, p_control]}}\ntables:\n  - {{rows: [calibrator], metrics: [cr], where: {{calibrator: [p_contrl]}}}}\n"),
            "tables[0].where.calibrator: `p_contrl` matches no cell, so the table would be empty; values of `calibrator`: none, p_control".into(),
        ),
        (
            format!("{OK_BASE}matrix: {{calibrator: [none, p_control]}}\ntables:\n  - {{rows: [seed], metrics: [cr]}}\n"),
            "tables[0].rows[0]: unknown axis `seed`; known: calibrator, model, estimator".into(),
        ),
        // Leaderboard options (issue 24): metrics of the harness, a reference that exists.
        (
            format!("{OK_BASE}matrix: {{calibrator: [none, p_control]}}\ntables:\n  - {{leaderboard: {{metrics: [cr, crr]}}}}\n"),
            "tables[0].leaderboard.metrics[1]: unknown metric `crr`".into(),
        ),
        (
            format!("{OK_BASE}matrix: {{calibrator: [none, p_control]}}\ntables:\n  - {{leaderboard: {{reference: {{calibrator: split_cp}}}}}}\n"),
            "tables[0].leaderboard.reference.calibrator: `split_cp` matches no cell, so no row would be the reference; values of `calibrator`: none, p_control".into(),
        ),
        (
            format!("{OK_BASE}matrix: {{calibrator: [none, p_control]}}\ntables:\n  - {{leaderboard: {{digits: 3, refrence: {{}}}}}}\n"),
            "tables.[0]: unknown field `refrence`, expected one of `title`, `label`, `over`, `metrics`, `reference`, `compare`, `digits`, `where` (did you mean `reference`?)".into(),
        ),
    ];
    for (yaml, want) in cases {
        let got = problems(&yaml);
        assert_eq!(got, vec![want.clone()], "config:\n{yaml}");
    }
}

/// `score:` is read as `region:`, and the run is told so.
#[test]
fn score_is_the_old_name_of_region() {
    let e = config::parse_with(
        &format!("{OK_BASE}score: tube\n"),
        "t",
        Path::new("."),
        cuqds_engine::families(),
    )
    .unwrap();
    assert_eq!(e.cells[0].config.region.name, "tube");
    assert!(
        e.notices[0].contains("`score` is the old name of `region`"),
        "{:?}",
        e.notices
    );
    let e = config::parse_with(
        &format!("{OK_BASE}region: tube\n"),
        "t",
        Path::new("."),
        cuqds_engine::families(),
    )
    .unwrap();
    assert!(e.notices.is_empty());
}

#[test]
fn every_problem_of_a_file_is_reported_at_once() {
    let got = problems("modle: 1\nalpha: 0\nmodel: {name: nope}\ncalibrator: {name: p_control, params: {beta: x}}\nmatrix: {seed: []}\n");
    assert_eq!(got.len(), 5, "{got:#?}");
}

#[test]
fn every_shipped_config_validates() {
    let mut n = 0;
    for entry in std::fs::read_dir(repo().join("configs")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "yaml" || e == "yml") {
            if let Err(e) = cuqds_engine::load_config(&path) {
                panic!("{e}");
            }
            n += 1;
        }
    }
    assert!(n >= 1);
}

#[test]
fn libtorch_runs_a_tensor_op() {
    assert_eq!(cuqds_engine::torch::smoke_sum(10), 55.0);
}

fn cuqds(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_cuqds"))
        .args(args)
        .output()
        .expect("run cuqds")
}

const TINY: &str = "\
name: tiny
seed: 3
alpha: 0.1
dataset:
  name: synthetic
  params: {train: 200, val: 300, test: 500, shift: [{kind: abrupt, at: 0.5, factor: 3}]}
model: {name: constant_velocity, params: {modes: 3}}
estimator: {name: constant}
matrix:
  calibrator: [none, split_cp, {name: p_control, params: {beta: 0.05}}]
";

/// `cuqds run CFG --out OUT -q`, which must succeed; returns OUT.
fn run_quietly(cfg: &Path, out: &Path) -> PathBuf {
    let o = cuqds(&[
        "run",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out.to_path_buf()
}

fn run_tiny(dir: &Path) -> PathBuf {
    let cfg = dir.join("tiny.yaml");
    std::fs::write(&cfg, TINY).unwrap();
    let out = dir.join("out");
    let o = cuqds(&[
        "run",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("| cr "),
        "tables printed"
    );
    out
}

#[test]
fn end_to_end_run_writes_consistent_outputs() {
    use arrow_array::{Array, BooleanArray};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let tmp = tempfile::tempdir().unwrap();
    let out = run_tiny(tmp.path());
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let cells = summary.as_array().unwrap();
    assert_eq!(cells.len(), 3);
    for f in [
        "config.yaml",
        "summary.parquet",
        "tables.md",
        "timings.json",
        "plots/group-01.svg",
    ] {
        assert!(out.join(f).exists(), "{f}");
    }
    for cell in cells {
        let id = cell["cell"].as_str().unwrap();
        let file = std::fs::File::open(out.join("cells").join(id).join("steps.parquet")).unwrap();
        let builder = ParquetRecordBatchReaderBuilder::try_new(file).unwrap();
        let kv = builder
            .metadata()
            .file_metadata()
            .key_value_metadata()
            .unwrap()
            .clone();
        assert!(kv
            .iter()
            .any(|k| k.key == "cuqds.config"
                && k.value.as_deref().unwrap_or("").contains("calibrator")));
        let schema = builder.schema().clone();
        let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
        for col in [
            "step",
            "sample_id",
            "scene",
            "timestamp",
            "sigma",
            "q",
            "score",
            "covered",
            "half_width",
            "min_ade_1",
            "min_fde_6",
        ] {
            assert!(names.contains(&col), "missing column {col} in {names:?}");
        }
        let (mut rows, mut covered) = (0usize, 0usize);
        for batch in builder.build().unwrap() {
            let batch = batch.unwrap();
            rows += batch.num_rows();
            let c = batch
                .column_by_name("covered")
                .unwrap()
                .as_any()
                .downcast_ref::<BooleanArray>()
                .unwrap();
            assert_eq!(c.null_count(), 0);
            covered += c.true_count();
        }
        assert_eq!(rows, 500, "one row per test step");
        let cr = cell["metrics"]["cr"].as_f64().unwrap();
        assert!(
            (cr - covered as f64 / rows as f64).abs() < 1e-12,
            "cr {cr} vs covered column"
        );
    }
    // One seed: no leaderboard; tables.tex and tables/*.csv hold the per-cell tables,
    // the CSV with numbers (issue 24).
    let md = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert!(!md.contains("Leaderboard"), "{md}");
    let tex = std::fs::read_to_string(out.join("tables.tex")).unwrap();
    assert!(tex.contains("\\caption{Calibrator league table") && tex.contains("\\label{tab:"));
    let csv = std::fs::read_to_string(out.join("tables/calibration.csv")).unwrap();
    let cr: f64 = csv
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .nth(1)
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(cr, cells[0]["metrics"]["cr"].as_f64().unwrap(), "{csv}");
    // `cuqds plot` redraws from the files alone.
    std::fs::remove_dir_all(out.join("plots")).unwrap();
    let o = cuqds(&["plot", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let svg = std::fs::read_to_string(out.join("plots/group-01.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("rolling coverage") && svg.contains("p_control"));
    // P-control reacts to the threefold jump; split CP's fixed threshold does not.
    let cr = |i: usize, k: &str| cells[i]["metrics"][k].as_f64().unwrap();
    assert!(
        cr(2, "cr_q4") > cr(1, "cr_q4"),
        "p_control recovers after the shift better than split_cp"
    );
}

#[test]
fn same_config_and_seed_give_identical_summary() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let sa = summary(&run_tiny(a.path()));
    let sb = summary(&run_tiny(b.path()));
    assert_eq!(sa, sb);
}

#[test]
fn cli_exit_codes_and_messages() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("bad.yaml");
    std::fs::write(&bad, "model: {name: constant_velocity}\nalpha: 2\n").unwrap();
    let o = cuqds(&["validate", bad.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("bad.yaml: 1 problem")
            && err.contains("alpha: expected a number in (0, 1), found 2"),
        "{err}"
    );
    let o = cuqds(&["run", bad.to_str().unwrap(), "-q"]);
    assert_eq!(o.status.code(), Some(2));
    let o = cuqds(&[
        "validate",
        repo().join("configs/quickstart.yaml").to_str().unwrap(),
    ]);
    assert!(o.status.success());
    let o = cuqds(&["plugins"]);
    let listing = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && listing.contains("p_control") && listing.contains("beta: 0.01"),
        "{listing}"
    );
}

/// Six cells, the spci ones slow: a run that can be interrupted between cells.
const RESUMABLE: &str = include_str!("fixtures/resumable.yaml");

#[test]
fn parallel_jobs_give_the_same_summary() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("resumable.yaml");
    std::fs::write(&cfg, RESUMABLE.replace("spci, ", "")).unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    for (dir, jobs) in [(&a, "1"), (&b, "2")] {
        let o = cuqds(&[
            "run",
            cfg.to_str().unwrap(),
            "--out",
            dir.to_str().unwrap(),
            "-q",
            "--jobs",
            jobs,
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    assert_eq!(summary(&a), summary(&b));
}

#[test]
fn committed_regression_baseline_holds() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("reg");
    let cfg = repo().join("configs/regression.yaml");
    run_quietly(&cfg, &out);
    let baseline = repo().join("results/baselines/regression.yaml");
    let o = cuqds(&[
        "check",
        out.to_str().unwrap(),
        "--baseline",
        baseline.to_str().unwrap(),
    ]);
    assert!(
        o.status.success(),
        "metrics regressed against {}:\n{}",
        baseline.display(),
        String::from_utf8_lossy(&o.stdout)
    );
    // A perturbed baseline is reported as a regression with exit code 1 and a diff.
    let text = std::fs::read_to_string(&baseline).unwrap();
    let b: cuqds::verbs::check::Baseline = serde_yaml::from_str(&text).unwrap();
    let mut worse = b.clone();
    let cr = worse.cells[2].metrics.get_mut("cr").unwrap();
    *cr = cr.map(|v| v + 0.01);
    let path = tmp.path().join("worse.yaml");
    std::fs::write(&path, serde_yaml::to_string(&worse).unwrap()).unwrap();
    let o = cuqds(&[
        "check",
        out.to_str().unwrap(),
        "--baseline",
        path.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let diff = String::from_utf8_lossy(&o.stdout);
    assert!(
        diff.contains("| cr ") && diff.contains("-1.000e-2"),
        "{diff}"
    );
}

#[test]
fn shards_merge_into_the_unsharded_summary_and_tables_rerender() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("m.yaml");
    std::fs::write(
        &cfg,
        RESUMABLE.replace("spci, ", "")
            + "tables:\n  - {preset: cp_vs_pcontrol}\n  - {rows: [estimator], cols: [calibrator], metrics: [cr]}\n",
    )
    .unwrap();
    let full = tmp.path().join("full");
    assert!(cuqds(&[
        "run",
        cfg.to_str().unwrap(),
        "--out",
        full.to_str().unwrap(),
        "-q"
    ])
    .status
    .success());
    let mut shards = Vec::new();
    for i in 1..=3 {
        let d = tmp.path().join(format!("s{i}"));
        let o = cuqds(&[
            "run",
            cfg.to_str().unwrap(),
            "--out",
            d.to_str().unwrap(),
            "-q",
            "--shard",
            &format!("{i}/3"),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        shards.push(d.to_str().unwrap().to_string());
    }
    let merged = tmp.path().join("merged");
    // Two training groups over three shards: the third is empty, and the first alone
    // is not enough — the missing cells are named.
    let o = cuqds(&[
        "merge",
        &shards[0],
        &shards[2],
        "--out",
        merged.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("cells missing from every shard"));
    let mut args = vec!["merge"];
    args.extend(shards.iter().map(String::as_str));
    args.extend(["--out", merged.to_str().unwrap()]);
    assert!(cuqds(&args).status.success());
    let read = |d: &Path, f: &str| std::fs::read_to_string(d.join(f)).unwrap();
    assert_eq!(read(&full, "summary.json"), read(&merged, "summary.json"));
    assert!(merged.join("cells/003/steps.parquet").exists());
    // Tables re-render from the files alone, identically; the extra tables exist.
    let before = read(&full, "tables.md");
    assert!(
        before.contains("## cr by estimator × calibrator"),
        "{before}"
    );
    assert!(
        !before.contains("Table 5"),
        "no gpr cells: the preset does not apply"
    );
    assert!(full.join("tables.tex").exists() && full.join("tables/01.csv").exists());
    std::fs::remove_file(full.join("tables.md")).unwrap();
    let parquet = std::fs::read(full.join("summary.parquet")).unwrap();
    assert!(cuqds(&["tables", full.to_str().unwrap()]).status.success());
    assert_eq!(before, read(&full, "tables.md"));
    // `tables` and `--resume` rewrite summary.parquet byte for byte.
    assert!(std::fs::read(full.join("summary.parquet")).unwrap() == parquet);
    let o = cuqds(&[
        "run",
        cfg.to_str().unwrap(),
        "--out",
        full.to_str().unwrap(),
        "-q",
        "--resume",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(std::fs::read(full.join("summary.parquet")).unwrap() == parquet);
}

/// A single-cell run labels its rows with its model, estimator and calibrator, in the
/// per-cell tables and in a paper table, never with a bare cell id or "all".
#[test]
fn a_single_cell_run_names_its_configuration() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("one.yaml");
    std::fs::write(
        &cfg,
        "seed: 1\ndataset: {name: synthetic, params: {train: 100, val: 200, test: 200}}\n\
         model: {name: constant_velocity, params: {modes: 2}}\nestimator: {name: constant}\n\
         calibrator: {name: p_control, params: {beta: 0.05}}\n\
         tables:\n  - {preset: accuracy}\n",
    )
    .unwrap();
    let out = tmp.path().join("out");
    run_quietly(&cfg, &out);
    let md = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert!(md.contains("| model "), "{md}");
    let named = |l: &&str| {
        let cells: Vec<&str> = l.split('|').map(str::trim).collect();
        cells.get(1..4)
            == Some(
                &[
                    "constant_velocity(modes=2)",
                    "constant",
                    "p_control(beta=0.05)",
                ][..],
            )
    };
    assert!(md.lines().filter(named).count() >= 3, "{md}");
    assert!(!md.contains("| 000 ") && !md.contains("| all "), "{md}");
}

/// The entries of `dir`, sorted (`[]` when it is empty).
fn listing(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn dry_run_lists_cells_and_groups() {
    let tmp = tempfile::tempdir().unwrap();
    let (cfg_dir, work) = (tmp.path().join("cfg"), tmp.path().join("work"));
    std::fs::create_dir_all(&cfg_dir).unwrap();
    std::fs::create_dir_all(&work).unwrap();
    let cfg = cfg_dir.join("m.yaml");
    std::fs::write(&cfg, RESUMABLE).unwrap();
    // The default output (`results/resumable`) is relative to the working directory:
    // run from an empty one, so that a write there is seen.
    let run = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_cuqds"))
            .args(["run", cfg.to_str().unwrap(), "-q"])
            .args(extra)
            .current_dir(&work)
            .output()
            .expect("run cuqds")
    };
    let o = run(&["--dry-run"]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && text.contains("6 cell(s), 2 training/inference group(s)"),
        "{text}"
    );
    assert_eq!(
        listing(&work),
        Vec::<String>::new(),
        "a dry run wrote nothing"
    );
    assert_eq!(listing(&cfg_dir), vec!["m.yaml"]);
    // Control: a run without --dry-run writes exactly there.
    std::fs::write(
        &cfg,
        "name: small\ndataset: {name: synthetic, params: {train: 50, val: 50, test: 50}}\n\
         model: {name: constant_velocity}\n",
    )
    .unwrap();
    let o = run(&[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(work.join("results/small/summary.json").exists());
    assert_eq!(listing(&work), vec!["results"]);
}

/// Wait (at most a minute) until `path` exists and holds `what`.
fn wait_for(path: &Path, what: &str) -> String {
    let t0 = std::time::Instant::now();
    loop {
        let text = std::fs::read_to_string(path).unwrap_or_default();
        if text.contains(what) || t0.elapsed().as_secs() >= 60 {
            return text;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

#[test]
fn one_run_per_directory_stale_locks_and_resume_from_another_config() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("resumable.yaml");
    std::fs::write(&cfg, RESUMABLE).unwrap();
    let out = tmp.path().join("out");
    let (cfg_s, out_s) = (cfg.to_str().unwrap(), out.to_str().unwrap());
    let mut child = Command::new(env!("CARGO_BIN_EXE_cuqds"))
        .args(["run", cfg_s, "--out", out_s, "-q"])
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // The launcher execs the engine: the child's pid is the holder's.
    let pid = format!("pid: {}", child.id());
    let lock = out.join("cuqds.lock");
    let held = wait_for(&lock, &pid);
    let second = cuqds(&["run", cfg_s, "--out", out_s, "-q", "--resume"]);
    child.kill().unwrap(); // SIGKILL: the lock file stays behind, its flock does not
    child.wait().unwrap();
    assert!(held.contains(&pid), "lock file: {held:?}");
    assert_eq!(second.status.code(), Some(2));
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(
        err.contains("is in use by another cuqds process")
            && err.contains(&format!("pid {}", child.id()))
            && err.contains("cuqds.lock"),
        "{err}"
    );
    assert!(lock.exists(), "a killed run leaves its lock file");

    // --resume with another configuration names the differing keys (exit 2), after
    // taking over the stale lock.
    let other = tmp.path().join("other.yaml");
    std::fs::write(&other, format!("alpha: 0.2\n{RESUMABLE}")).unwrap();
    let o = cuqds(&[
        "run",
        other.to_str().unwrap(),
        "--out",
        out_s,
        "-q",
        "--resume",
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("taking over the stale lock")
            && err.contains("different configuration")
            && err.contains("cells[000].config.alpha: 0.1 → 0.2")
            && err.contains(" more"),
        "{err}"
    );
    assert!(!lock.exists(), "the failed run released its lock");
    // The right configuration resumes and releases the lock.
    let o = cuqds(&["run", cfg_s, "--out", out_s, "-q", "--resume"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.join("summary.json").exists() && !lock.exists());
}

/// The launcher links no libtorch (its verbs that need no model start in milliseconds)
/// and hands `info` to the engine, which does.
#[test]
fn launcher_links_no_libtorch_and_hands_model_verbs_to_the_engine() {
    let ldd = |bin: &str| {
        let out = Command::new("ldd").arg(bin).output().expect("ldd runs");
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let launcher = env!("CARGO_BIN_EXE_cuqds");
    assert!(!ldd(launcher).contains("libtorch"), "{}", ldd(launcher));
    let engine = Path::new(launcher).with_file_name("cuqds-engine");
    assert!(ldd(engine.to_str().unwrap()).contains("libtorch_cpu"));
    let out = cuqds(&["info"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains("sum(0..=10) = 55"),
        "{text}"
    );
    // build.rs links libtorch_cuda only where CUDA can serve; `info` tells the truth
    // about it (the line names the reason when it is not linked).
    let cuda = ldd(engine.to_str().unwrap()).contains("libtorch_cuda.so");
    assert_eq!(text.contains("libtorch_cuda not linked"), !cuda, "{text}");
}

/// The leaderboard of a 3-seed toy run against a hand computation from its
/// `summary.json` (issue 24): mean, std, the paired difference to `constant` and its
/// 95 % t-interval (t quantile for df = 2: 4.302652729911275).
#[test]
fn leaderboard_of_three_seeds_matches_a_hand_computation() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("seeds.yaml");
    let three = TINY.replace("seed: 3\n", "").replace(
        "estimator: {name: constant}\nmatrix:\n",
        "matrix:\n  seed: [1, 2, 3]\n  estimator: [constant, oracle]\n",
    );
    std::fs::write(&cfg, three).unwrap();
    let out = run_quietly(&cfg, &tmp.path().join("out"));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    // interval_score of (estimator, seed) at calibrator split_cp.
    let is = |est: &str, seed: &str| -> f64 {
        let c = summary
            .as_array()
            .unwrap()
            .iter()
            .find(|c| {
                c["axes"]["estimator"] == est
                    && c["axes"]["seed"] == seed
                    && c["axes"]["calibrator"] == "split_cp"
            })
            .unwrap();
        c["metrics"]["interval_score"].as_f64().unwrap()
    };
    let seeds = ["1", "2", "3"];
    let x: Vec<f64> = seeds.iter().map(|s| is("oracle", s)).collect();
    let d: Vec<f64> = seeds
        .iter()
        .map(|s| is("oracle", s) - is("constant", s))
        .collect();
    let mean = |v: &[f64]| (v[0] + v[1] + v[2]) / 3.0;
    let sd = |v: &[f64]| {
        let m = mean(v);
        (((v[0] - m).powi(2) + (v[1] - m).powi(2) + (v[2] - m).powi(2)) / 2.0).sqrt()
    };
    let h = 4.302652729911275 * sd(&d) / 3f64.sqrt();
    let csv = std::fs::read_to_string(out.join("tables/leaderboard.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let line: Vec<&str> = lines
        .map(|l| l.split(',').collect::<Vec<&str>>())
        .find(|f| {
            f[col("estimator")] == "oracle"
                && f[col("calibrator")] == "split_cp"
                && f[col("metric")] == "interval_score"
        })
        .unwrap_or_else(|| panic!("{csv}"));
    let num = |name: &str| line[col(name)].parse::<f64>().unwrap();
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + b.abs());
    assert_eq!(line[col("n")], "3");
    assert!(
        close(num("mean"), mean(&x)) && close(num("std"), sd(&x)),
        "{line:?}"
    );
    assert!(close(num("diff_mean"), mean(&d)), "{line:?}");
    assert!(
        close(num("ci_lo"), mean(&d) - h) && close(num("ci_hi"), mean(&d) + h),
        "{line:?}"
    );
    let excludes = mean(&d) - h > 0.0 || mean(&d) + h < 0.0;
    assert_eq!(line[col("excludes_zero")], excludes.to_string());
    let md = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert!(md.contains("## Leaderboard — mean ± std over seed"), "{md}");
    let tex = std::fs::read_to_string(out.join("tables.tex")).unwrap();
    assert!(
        tex.contains("\\label{tab:leaderboard}") && tex.contains("\\textbf{"),
        "{tex}"
    );
    // The comparison figure: mean ± std over the seeds, the window stated, titles from
    // axis values (no internal group numbers).
    let svg = std::fs::read_to_string(out.join("plots/compare-01.svg")).unwrap();
    assert!(svg.contains("mean ± std over 3 seeds") && svg.contains("oracle / split_cp"));
    let group = std::fs::read_to_string(out.join("plots/group-01.svg")).unwrap();
    assert!(group.contains("trailing window of 20 test steps") && group.contains("seed=1"));
    assert!(!group.contains("group 1"));
}

/// `cuqds calibrate` writes a run directory that `tables`, `plot` and `check` accept
/// (issue 24); another invocation into it is refused, the same one rewrites it.
#[test]
fn calibrate_output_passes_tables_plot_and_check() {
    let tmp = tempfile::tempdir().unwrap();
    let scores = tmp.path().join("scores.csv");
    let mut text = String::from("score,sigma\n");
    for i in 0..600u64 {
        let drift = 1.0 + i as f64 / 300.0;
        text.push_str(&format!(
            "{},{}\n",
            (i * 37 % 101) as f64 / 50.0 * drift,
            1.0 + (i % 7) as f64 / 10.0
        ));
    }
    std::fs::write(&scores, text).unwrap();
    let out = tmp.path().join("cal");
    let (s, o) = (scores.to_str().unwrap(), out.to_str().unwrap());
    let cal = |extra: &[&str]| {
        let mut args = vec!["calibrate", s, "--out", o, "--val", "100", "-c", "split_cp"];
        args.extend(extra);
        cuqds(&args)
    };
    let ok = |r: std::process::Output| {
        assert!(
            r.status.success(),
            "{}{}",
            String::from_utf8_lossy(&r.stdout),
            String::from_utf8_lossy(&r.stderr)
        );
        String::from_utf8_lossy(&r.stdout).into_owned()
    };
    let md = ok(cal(&["-c", "p_control"]));
    assert!(md.contains("interval_score_finite"), "{md}");
    for f in [
        "config.yaml",
        "summary.parquet",
        "cells/00-split_cp/result.json",
        "tables/league.csv",
    ] {
        assert!(out.join(f).exists(), "{f}");
    }
    let parquet = std::fs::read(out.join("summary.parquet")).unwrap();
    ok(cuqds(&["tables", o]));
    assert!(std::fs::read(out.join("summary.parquet")).unwrap() == parquet);
    ok(cuqds(&["plot", o]));
    let svg = std::fs::read_to_string(out.join("plots/group-01.svg")).unwrap();
    assert!(svg.contains("rolling coverage") && svg.contains("p_control"));
    let base = tmp.path().join("base.yaml");
    let b = base.to_str().unwrap();
    ok(cuqds(&["check", o, "--baseline", b, "--update"]));
    assert!(ok(cuqds(&["check", o, "--baseline", b])).contains("no regressions"));
    // The same invocation rewrites its own output; another one is refused (exit 2).
    ok(cal(&["-c", "p_control"]));
    let r = cal(&[]);
    assert_eq!(r.status.code(), Some(2));
    let e = String::from_utf8_lossy(&r.stderr);
    assert!(
        e.contains("another invocation") && e.contains("never deletes"),
        "{e}"
    );
}

/// Two groups (estimators `constant` 1 and 2, neither with a joint loss) that share one
/// mlp checkpoint, trained for a few seconds (issue 25).
const SHARED_CHECKPOINT: &str = "\
name: shared
seed: 5
dataset: {name: synthetic, params: {train: 6000, val: 300, test: 300}}
model: {name: mlp, params: {hidden: [128, 128]}}
train: {epochs: 3, batch_size: 64, device: cpu, threads: 1}
matrix:
  estimator: [{name: constant, params: {value: 1}}, {name: constant, params: {value: 2}}]
";

/// `constant_velocity` with a post-hoc `direct` fit of a second or so: the estimator
/// fit is the group's only long stage (issue 25, the cache of estimator fits).
const SHARED_FIT: &str = "\
name: shared-fit
seed: 5
dataset: {name: synthetic, params: {train: 6000, val: 300, test: 300}}
model: {name: constant_velocity}
estimator: {name: direct, params: {fit_epochs: 4}}
";

#[test]
fn two_processes_on_one_cache_fit_an_estimator_once() {
    let tmp = tempfile::tempdir().unwrap();
    let [cfg, cache, a, b] = ["fit.yaml", "cache", "a", "b"].map(|n| tmp.path().join(n));
    std::fs::write(&cfg, SHARED_FIT).unwrap();
    // Without -q: the notes say which process restored the fit.
    let runs = [
        spawn_noting(&cfg, &a, &cache, &[]),
        spawn_noting(&cfg, &b, &cache, &[]),
    ];
    let mut restored = 0;
    for r in runs {
        let o = r.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{err}");
        restored += err
            .matches("reusing the cached fit of estimator direct")
            .count();
    }
    assert_eq!(restored, 1, "one process fits, the other restores its fit");
    let fits = std::fs::read_dir(cache.join("fits")).unwrap();
    let entries = fits.filter(|e| e.as_ref().unwrap().path().is_dir()).count();
    assert_eq!(entries, 1);
    assert_eq!(summary(&a), summary(&b));
}

/// `cuqds run cfg --out out --cache-dir cache -q` plus `extra`, as a started child.
fn spawn_run(cfg: &Path, out: &Path, cache: &Path, extra: &[&str]) -> std::process::Child {
    let quiet: Vec<&str> = ["-q"].iter().chain(extra).copied().collect();
    spawn_noting(cfg, out, cache, &quiet)
}

/// [`spawn_run`] without `-q`: the progress notes go to the child's stderr.
fn spawn_noting(cfg: &Path, out: &Path, cache: &Path, extra: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_cuqds"))
        .args(["run", cfg.to_str().unwrap(), "--out"])
        .args([out, Path::new("--cache-dir"), cache])
        .args(extra)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run cuqds")
}

/// `cached` of every `training/*/train.json` of run directories `runs`, in order.
fn cached_flags(runs: &[&Path]) -> Vec<bool> {
    let mut flags = Vec::new();
    for run in runs {
        let mut logs: Vec<PathBuf> = std::fs::read_dir(run.join("training"))
            .unwrap()
            .map(|e| e.unwrap().path().join("train.json"))
            .collect();
        logs.sort();
        for log in logs {
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&log).unwrap()).unwrap();
            flags.push(v["cached"].as_bool().unwrap());
        }
    }
    flags
}

/// Complete cache entries (directories with their `report.json`).
fn entries(cache: &Path) -> usize {
    std::fs::read_dir(cache)
        .unwrap()
        .filter(|e| e.as_ref().unwrap().path().join("report.json").exists())
        .count()
}

#[test]
fn two_groups_sharing_a_checkpoint_train_it_once_with_two_jobs() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("shared.yaml");
    std::fs::write(&cfg, SHARED_CHECKPOINT).unwrap();
    let (out, cache) = (tmp.path().join("out"), tmp.path().join("cache"));
    let o = spawn_run(&cfg, &out, &cache, &["--jobs", "2"])
        .wait_with_output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Group 1 trains; group 2 waits for it (the scheduler gives its worker nothing
    // else to do here) and loads the checkpoint.
    assert_eq!(cached_flags(&[&out]), [false, true]);
    assert_eq!(entries(&cache), 1);
    let o = cuqds(&["run", cfg.to_str().unwrap(), "--dry-run"]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("2 training/inference group(s), 1 checkpoint(s) to train")
            && text.contains("group(s) 2 reuse the checkpoint of group 1"),
        "{text}"
    );
}

#[test]
fn two_processes_on_one_cache_train_a_key_once() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("shared.yaml");
    // One group: each process needs the one checkpoint.
    let one = SHARED_CHECKPOINT.replace(", {name: constant, params: {value: 2}}", "");
    std::fs::write(&cfg, one).unwrap();
    let cache = tmp.path().join("cache");
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let runs = [
        spawn_run(&cfg, &a, &cache, &[]),
        spawn_run(&cfg, &b, &cache, &[]),
    ];
    for r in runs {
        let o = r.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let mut flags = cached_flags(&[&a, &b]);
    flags.sort();
    assert_eq!(flags, [false, true], "one process trains, the other loads");
    assert_eq!(entries(&cache), 1);
    assert_eq!(summary(&a), summary(&b));
}

#[test]
fn groups_sharing_a_checkpoint_land_in_one_shard() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("shared.yaml");
    std::fs::write(&cfg, SHARED_CHECKPOINT).unwrap();
    let cache = tmp.path().join("cache");
    let (s1, s2) = (tmp.path().join("s1"), tmp.path().join("s2"));
    for (out, shard) in [(&s1, "1/2"), (&s2, "2/2")] {
        let o = spawn_run(&cfg, out, &cache, &["--shard", shard])
            .wait_with_output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    // Both groups in shard 1 (one training, one reuse); shard 2 trains nothing.
    assert_eq!(cached_flags(&[&s1]), [false, true]);
    assert!(!s2.join("training").exists());
    assert_eq!(entries(&cache), 1);
}
