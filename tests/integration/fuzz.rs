//! No panics on any input (issue 13 item 4): random, truncated and mutated bytes fed
//! to every parser of user files, each of which must answer with an `Err` or a valid
//! result — never a panic (caught with `catch_unwind`) and never a hang (each case runs
//! on its own thread and must answer within [`CASE_LIMIT`]).
//!
//! Parsers (one test each): the YAML experiment config (`cuqds::config::parse`), the
//! Argoverse 1 CSV, ETH/UCY text and Argoverse 2 Parquet dataset plugins (built through
//! `cuqds::plugins::DATASETS` on a temporary directory), `calibrate` CSV and Parquet
//! (`cuqds::verbs::calibrate::read_scores` and the stream split), `evaluate` CSV and Parquet
//! (`truth_from_file`, and `evaluate` on mutated predictions), the `predictions` model's
//! Parquet file, and a run directory's records (`config.yaml` and `result.json` through
//! `cuqds::output::load_run`, as `tables`, `plot`, `merge` and `--resume` read them).
//! The checkpoint cache reader is fuzzed in `engine/tests/training/cache.rs`.
//!
//! Inputs start from real files: the shipped samples in `../shared/data` (override with
//! `CUQDS_DATA`; read from there, never copied into the repository — a temporary
//! directory holds each case), the repository's `configs/*.yaml`, and small CSV and
//! Parquet files this test writes. A case is either random bytes (1 in 8) or a seed
//! file with 1–5 mutations: a flipped or overwritten byte, a flipped byte in the last
//! 64 (the Parquet footer), truncation, deletion of a range, insertion of random bytes
//! or of a hostile token (`nan`, `inf`, `1e400`, `-1`, `18446744073709551616`, a quote,
//! a delimiter, a newline, ...), or a duplicated line.
//!
//! Case counts: [`DEFAULT_CASES`] (300) per target in the default suite (13 targets:
//! evaluate truth and predictions, manifest and cell result count apart; 3,900 cases,
//! about 20 s on 2 shared cores); set `CUQDS_FUZZ_CASES=10000` for the full run
//! (10,000 per parser). The generator is deterministic (a fixed ChaCha seed), so a
//! failure reproduces; `CUQDS_FUZZ_SEED=<u64>` explores another sequence. Without the
//! shipped samples the three dataset tests skip with a message (fail with `CI` set).
use crate::common::{data_root, repo};
use cuqds::contract::{BuildCtx, PluginSpec};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestRng, TestRunner};
use std::path::Path;
use std::time::Duration;

const DEFAULT_CASES: u32 = 300;
/// Generous: two loaded cores; a hang is orders of magnitude longer.
const CASE_LIMIT: Duration = Duration::from_secs(20);

fn cases() -> u32 {
    std::env::var("CUQDS_FUZZ_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(DEFAULT_CASES)
}

/// A shipped sample file, or `None` (the test skips) when the data is missing outside CI.
fn sample(rel: &str) -> Option<Vec<u8>> {
    let p = data_root().join(rel);
    match std::fs::read(&p) {
        Ok(b) => Some(b),
        Err(_) if std::env::var_os("CI").is_some() => {
            panic!("CI is set but {} is missing", p.display())
        }
        Err(e) => {
            eprintln!("SKIPPED: {}: {e} (set CUQDS_DATA)", p.display());
            None
        }
    }
}

/// The first `n` lines of a text file (keeps each case small).
fn head(bytes: &[u8], n: usize) -> Vec<u8> {
    let end = bytes
        .iter()
        .enumerate()
        .filter(|(_, &b)| b == b'\n')
        .nth(n - 1)
        .map_or(bytes.len(), |(i, _)| i + 1);
    bytes[..end].to_vec()
}

const TOKENS: &[&str] = &[
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e400",
    "-1",
    "0",
    "-0",
    "18446744073709551616",
    "9999999999999999999999",
    "4294967296",
    "\"",
    "'",
    ",",
    "\t",
    " ",
    "\n",
    "\r\n",
    ":",
    "- ",
    "{",
    "[",
    "&a",
    "*a",
    "!!binary",
    "~",
    "\u{feff}",
    "\u{0}",
    "é",
    "test",
    "val",
];

#[derive(Debug, Clone)]
enum Mutation {
    Flip(usize, u8),
    Set(usize, u8),
    FlipTail(usize, u8),
    Truncate(usize),
    Delete(usize, usize),
    Insert(usize, Vec<u8>),
    Token(usize, usize),
    DuplicateLine(usize),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let pos = any::<usize>();
    prop_oneof![
        (pos, 1..=255u8).prop_map(|(p, b)| Mutation::Flip(p, b)),
        (pos, any::<u8>()).prop_map(|(p, b)| Mutation::Set(p, b)),
        (0..64usize, 1..=255u8).prop_map(|(p, b)| Mutation::FlipTail(p, b)),
        pos.prop_map(Mutation::Truncate),
        (pos, 1..256usize).prop_map(|(p, n)| Mutation::Delete(p, n)),
        (pos, prop::collection::vec(any::<u8>(), 1..16)).prop_map(|(p, b)| Mutation::Insert(p, b)),
        (pos, 0..TOKENS.len()).prop_map(|(p, t)| Mutation::Token(p, t)),
        pos.prop_map(Mutation::DuplicateLine),
    ]
}

fn apply(seed: &[u8], ms: &[Mutation]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for m in ms {
        let n = b.len().max(1);
        match m {
            Mutation::Flip(p, x) if !b.is_empty() => b[p % n] ^= x,
            Mutation::Set(p, x) if !b.is_empty() => b[p % n] = *x,
            Mutation::FlipTail(p, x) if !b.is_empty() => {
                let i = b.len() - 1 - p % b.len().min(64);
                b[i] ^= x;
            }
            Mutation::Truncate(p) => b.truncate(p % (b.len() + 1)),
            Mutation::Delete(p, k) if !b.is_empty() => {
                let s = p % n;
                b.drain(s..(s + k).min(b.len()));
            }
            Mutation::Insert(p, x) => {
                let s = p % (b.len() + 1);
                b.splice(s..s, x.iter().copied());
            }
            Mutation::Token(p, t) => {
                let s = p % (b.len() + 1);
                b.splice(s..s, TOKENS[*t].bytes());
            }
            Mutation::DuplicateLine(p) if !b.is_empty() => {
                let s = b[..p % n]
                    .iter()
                    .rposition(|&c| c == b'\n')
                    .map_or(0, |i| i + 1);
                let e = b[s..]
                    .iter()
                    .position(|&c| c == b'\n')
                    .map_or(b.len(), |i| s + i + 1);
                let line = b[s..e].to_vec();
                b.splice(e..e, line);
            }
            _ => {}
        }
    }
    b
}

/// Random bytes, or one of `seeds` mutated.
fn input(seeds: Vec<Vec<u8>>) -> impl Strategy<Value = Vec<u8>> {
    let n = seeds.len();
    prop_oneof![
        1 => prop::collection::vec(any::<u8>(), 0..1024),
        7 => (0..n, prop::collection::vec(mutation(), 1..6))
            .prop_map(move |(i, ms)| apply(&seeds[i], &ms)),
    ]
}

/// Run `f` on its own thread: a panic or no answer within [`CASE_LIMIT`] fails the
/// case; `Err` and `Ok` (after `f`'s own validity checks) pass.
fn no_panic(f: impl FnOnce() -> Result<(), String> + Send + 'static) -> Result<(), TestCaseError> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
        let _ = tx.send(r);
    });
    match rx.recv_timeout(CASE_LIMIT) {
        Ok(Ok(Ok(()))) => Ok(()),
        // An error is a fine answer; an invalid `Ok` is reported by `f` as a panic.
        Ok(Ok(Err(_))) => Ok(()),
        Ok(Err(p)) => {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            Err(TestCaseError::fail(format!("panicked: {msg}")))
        }
        Err(_) => Err(TestCaseError::fail(format!(
            "no answer within {CASE_LIMIT:?} (a hang?)"
        ))),
    }
}

/// Fuzz one parser: `check` gets each case's bytes.
fn fuzz(name: &str, seeds: Vec<Vec<u8>>, check: impl Fn(Vec<u8>) -> Result<(), TestCaseError>) {
    let config = Config {
        cases: cases(),
        failure_persistence: None,
        max_shrink_iters: 256,
        ..Config::default()
    };
    let seed: u64 = std::env::var("CUQDS_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(13);
    let mut bytes = [0u8; 32];
    bytes[..8].copy_from_slice(&seed.to_le_bytes());
    let rng = TestRng::from_seed(RngAlgorithm::ChaCha, &bytes);
    let mut runner = TestRunner::new_with_rng(config, rng);
    if let Err(e) = runner.run(&input(seeds), check) {
        panic!("{name}: {e}");
    }
}

/// A case's files: `(relative path, bytes)` written under a fresh temporary directory.
fn write_tree(files: &[(String, Vec<u8>)]) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    for (rel, bytes) in files {
        let p = tmp.path().join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, bytes).unwrap();
    }
    tmp
}

/// Load dataset `name` with `params` (`{root}` replaced by the case's directory); a
/// loaded dataset must pass `Trajectories::validate` on every split.
fn load_dataset(name: &str, params: &str, root: &Path) -> Result<(), String> {
    let ctx = BuildCtx::standalone("dataset");
    let yaml = params.replace("{root}", &root.display().to_string());
    let spec = PluginSpec {
        name: name.into(),
        params: serde_yaml::from_str(&yaml).unwrap(),
    };
    let ds = cuqds::plugins::DATASETS
        .build(&spec, &ctx)
        .map_err(|e| e.to_string())?;
    let s = ds.load().map_err(|e| e.to_string())?;
    for t in [&s.train, &s.val, &s.test] {
        if let Err(e) = t.validate() {
            panic!("{name}: loaded an invalid split: {e}");
        }
    }
    Ok(())
}

/// Fuzz a dataset plugin: `fixed` files stay as they are, the case's bytes go to `target`.
fn fuzz_dataset(
    name: &'static str,
    params: &'static str,
    fixed: Vec<(String, Vec<u8>)>,
    target: &'static str,
    seed: Vec<u8>,
) {
    // The unmutated files load: mutations start from an input that reaches the end.
    let mut files = fixed.clone();
    files.push((target.to_string(), seed.clone()));
    let tmp = write_tree(&files);
    if let Err(e) = load_dataset(name, params, tmp.path()) {
        panic!("{name}: the seed files do not load: {e}");
    }
    fuzz(name, vec![seed], |bytes| {
        let mut files = fixed.clone();
        files.push((target.to_string(), bytes));
        no_panic(move || {
            let tmp = write_tree(&files);
            load_dataset(name, params, tmp.path())
        })
    });
}

#[test]
fn yaml_configs_never_panic() {
    let dir = repo().join("configs");
    let mut seeds: Vec<Vec<u8>> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        .map(|p| std::fs::read(p).unwrap())
        .collect();
    seeds.push(
        b"name: t\nseed: 1\nalpha: 0.1\nmodel: {name: constant_velocity}\n\
          matrix:\n  alpha: [0.1, 0.2]\n  calibrator: [none, {name: p_control, params: {beta: 0.1}}]\n  \
          include:\n    - {seed: 7}\ntables:\n  - {rows: [alpha], cols: [calibrator], metrics: [cr]}\n"
            .to_vec(),
    );
    assert!(seeds.len() >= 3);
    fuzz("config", seeds, |bytes| {
        no_panic(move || {
            let text = String::from_utf8_lossy(&bytes);
            let tmp = tempfile::tempdir().unwrap();
            match cuqds::config::parse(&text, "fuzz", tmp.path()) {
                Ok(e) => {
                    assert!(!e.cells.is_empty(), "an experiment without cells");
                    Ok(())
                }
                Err(p) => {
                    assert!(!p.0.is_empty(), "an error without problems");
                    Err(p.to_string())
                }
            }
        })
    });
}

const AV1: &str = "argoverse1_sample";

#[test]
fn argoverse1_csv_never_panics() {
    // Nine sequences: enough for a non-empty validation split (0.15 of them).
    let extra = ["122", "20", "53", "16", "40", "30", "137", "109"];
    let mut fixed = Vec::new();
    for n in extra {
        let Some(b) = sample(&format!("{AV1}/extra_sequences/data/{n}.csv")) else {
            return;
        };
        fixed.push((format!("{n}.csv"), b));
    }
    let Some(seed) = sample(&format!("{AV1}/forecasting_sample/data/2645.csv")) else {
        return;
    };
    fuzz_dataset("argoverse1", "{root: '{root}'}", fixed, "2645.csv", seed);
}

#[test]
fn eth_ucy_text_never_panics() {
    let raw = "eth_ucy/raw/eth";
    let mut fixed = Vec::new();
    for (sub, f) in [
        ("train", "biwi_hotel_train.txt"),
        ("val", "biwi_hotel_val.txt"),
    ] {
        let Some(b) = sample(&format!("{raw}/{sub}/{f}")) else {
            return;
        };
        fixed.push((format!("eth/{sub}/{f}"), head(&b, 400)));
    }
    let Some(seed) = sample(&format!("{raw}/test/biwi_eth.txt")) else {
        return;
    };
    fuzz_dataset(
        "eth_ucy",
        "{root: '{root}', scene: eth}",
        fixed,
        "eth/test/biwi_eth.txt",
        head(&seed, 400),
    );
}

#[test]
fn argoverse2_parquet_never_panics() {
    let id = "0a1e6f0a-1817-4a98-b02e-db8c9327d151";
    let Some(seed) = sample(&format!(
        "av2_sample/forecasting_scenarios/{id}/scenario_{id}.parquet"
    )) else {
        return;
    };
    fuzz_dataset(
        "argoverse2",
        "{root: '{root}', obs_len: 20, pred_len: 30, stride: 10}",
        Vec::new(),
        "s/scenario_x.parquet",
        seed,
    );
}

/// A column's values: numbers (Float64) or strings (Utf8).
type Values<'a> = Result<Vec<f64>, Vec<&'a str>>;

/// A Parquet file of `columns` (Float64 or Utf8 by the values given).
fn parquet(columns: Vec<(&str, Values)>) -> Vec<u8> {
    use arrow_array::{ArrayRef, Float64Array, StringArray};
    use std::sync::Arc;
    let cols: Vec<(&str, ArrayRef)> = columns
        .into_iter()
        .map(|(n, v)| {
            let a: ArrayRef = match v {
                Ok(f) => Arc::new(Float64Array::from(f)),
                Err(s) => Arc::new(StringArray::from(s)),
            };
            (n, a)
        })
        .collect();
    let batch = arrow_array::RecordBatch::try_from_iter(cols).unwrap();
    let mut out = Vec::new();
    let mut w = parquet::arrow::ArrowWriter::try_new(&mut out, batch.schema(), None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
    out
}

fn score_seeds() -> (Vec<u8>, Vec<u8>) {
    let n = 40;
    let score: Vec<f64> = (0..n)
        .map(|i| (i as f64 * 0.37).sin().abs() * 3.0)
        .collect();
    let sigma: Vec<f64> = (0..n).map(|i| 1.0 + i as f64 / 10.0).collect();
    let split: Vec<&str> = (0..n)
        .map(|i| if i < 15 { "val" } else { "test" })
        .collect();
    let mut csv = String::from("score,sigma,split\n");
    for i in 0..n {
        csv.push_str(&format!("{},{},{}\n", score[i], sigma[i], split[i]));
    }
    csv.push_str("inf,2,test\n");
    let pq = parquet(vec![
        ("score", Ok(score)),
        ("sigma", Ok(sigma)),
        ("split", Err(split)),
    ]);
    (csv.into_bytes(), pq)
}

/// `read_scores` and the stream split; a parsed table has equal column lengths.
fn fuzz_scores(name: &'static str, ext: &'static str, seed: Vec<u8>) {
    fuzz(name, vec![seed], |bytes| {
        no_panic(move || {
            let tmp = write_tree(&[(format!("s.{ext}"), bytes)]);
            let path = tmp.path().join(format!("s.{ext}"));
            let t = cuqds::verbs::calibrate::read_scores(&path).map_err(|e| e.to_string())?;
            let n = t.score.len();
            assert!(
                t.sigma.as_ref().is_none_or(|s| s.len() == n),
                "sigma length"
            );
            assert!(
                t.is_val.as_ref().is_none_or(|s| s.len() == n),
                "split length"
            );
            let val = t
                .is_val
                .is_none()
                .then_some(cuqds::verbs::calibrate::ValSplit::Fraction(0.5));
            let s = cuqds::verbs::calibrate::split_streams(&path, &t, val)
                .map_err(|e| e.to_string())?;
            assert_eq!(s.val.len() + s.test.len(), n, "every row in one stream");
            Ok(())
        })
    });
}

#[test]
fn calibrate_csv_never_panics() {
    fuzz_scores("calibrate csv", "csv", score_seeds().0);
}

#[test]
fn calibrate_parquet_never_panics() {
    fuzz_scores("calibrate parquet", "parquet", score_seeds().1);
}

/// (truth, predictions) as CSV and Parquet: 3 samples, 4 steps, 2 modes.
fn evaluate_seeds() -> [(Vec<u8>, Vec<u8>); 2] {
    let (mut t_csv, mut p_csv) = (
        String::from("sample_id,step,x,y\n"),
        String::from("sample_id,mode,step,x,y,probability\n"),
    );
    let (mut t_cols, mut p_cols) = (vec![Vec::new(); 4], vec![Vec::new(); 6]);
    for id in 0..3 {
        for s in 0..4 {
            let (x, y) = (s as f64 + id as f64, 0.5 * s as f64);
            t_csv.push_str(&format!("{id},{s},{x},{y}\n"));
            for (c, v) in t_cols.iter_mut().zip([id as f64, s as f64, x, y]) {
                c.push(v);
            }
            for m in 0..2 {
                let p = if m == 0 { 0.7 } else { 0.3 };
                let px = x + m as f64;
                p_csv.push_str(&format!("{id},{m},{s},{px},{y},{p}\n"));
                for (c, v) in p_cols
                    .iter_mut()
                    .zip([id as f64, m as f64, s as f64, px, y, p])
                {
                    c.push(v);
                }
            }
        }
    }
    let named = |names: &[&'static str], cols: Vec<Vec<f64>>| {
        parquet(
            names
                .iter()
                .copied()
                .zip(cols.into_iter().map(Ok))
                .collect(),
        )
    };
    [
        (t_csv.into_bytes(), p_csv.into_bytes()),
        (
            named(&["sample_id", "step", "x", "y"], t_cols),
            named(
                &["sample_id", "mode", "step", "x", "y", "probability"],
                p_cols,
            ),
        ),
    ]
}

/// Evaluate with one of the two files (`mutate_truth`) taken from the case.
fn evaluate_case(ext: &str, truth: Vec<u8>, preds: Vec<u8>) -> Result<(), String> {
    let (t, p) = (format!("truth.{ext}"), format!("preds.{ext}"));
    let tmp = write_tree(&[(t.clone(), truth), (p.clone(), preds)]);
    let truth =
        cuqds::verbs::evaluate::truth_from_file(&tmp.path().join(t)).map_err(|e| e.to_string())?;
    assert!(truth
        .futures
        .values()
        .all(|f| f.len() == 2 * truth.pred_len));
    let r = cuqds::verbs::evaluate::evaluate(&tmp.path().join(p), &truth, &[1, 2], 2.0)
        .map_err(|e| e.to_string())?;
    assert_eq!(r.samples, truth.futures.len(), "every truth sample scored");
    Ok(())
}

fn fuzz_evaluate(ext: &'static str, idx: usize) {
    let [a, b] = evaluate_seeds();
    let (truth, preds) = if idx == 0 { a } else { b };
    let p = preds.clone();
    fuzz(
        &format!("evaluate {ext} truth"),
        vec![truth.clone()],
        move |bytes| {
            let p = p.clone();
            no_panic(move || evaluate_case(ext, bytes, p))
        },
    );
    fuzz(
        &format!("evaluate {ext} predictions"),
        vec![preds],
        move |bytes| {
            let t = truth.clone();
            no_panic(move || evaluate_case(ext, t, bytes))
        },
    );
}

#[test]
fn evaluate_csv_never_panics() {
    fuzz_evaluate("csv", 0);
}

#[test]
fn evaluate_parquet_never_panics() {
    fuzz_evaluate("parquet", 1);
}

/// The seeds themselves are valid inputs: the mutations start from files that parse.
#[test]
fn seeds_parse() {
    let (csv, pq) = score_seeds();
    for (ext, b) in [("csv", csv), ("parquet", pq)] {
        let tmp = write_tree(&[(format!("s.{ext}"), b)]);
        let t = cuqds::verbs::calibrate::read_scores(&tmp.path().join(format!("s.{ext}"))).unwrap();
        assert!(t.score.len() >= 40, "{ext}");
    }
    let [a, b] = evaluate_seeds();
    evaluate_case("csv", a.0, a.1).unwrap();
    evaluate_case("parquet", b.0, b.1).unwrap();
}

/// Decode every batch of the Parquet file `path` with the `parquet` crate directly (no
/// guard): the rows read, 0 on an error.
fn raw_decode(path: &Path) -> usize {
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let f = std::fs::File::open(path).unwrap();
    let Ok(r) = ParquetRecordBatchReaderBuilder::try_new(f).and_then(|b| b.build()) else {
        return 0;
    };
    r.filter_map(Result::ok).map(|b| b.num_rows()).sum()
}

/// Regression test of the panics the fuzzer found: every single-byte change in the
/// footer region of the seed files (the last 250 bytes, 4 values each) on which the
/// `parquet` crate itself panics is an error naming the file from our readers. The
/// count of panicking inputs must be > 0, or the test proves nothing.
#[test]
fn parquet_decoder_panics_are_input_errors() {
    let [_, (truth, preds)] = evaluate_seeds();
    let (_, scores) = score_seeds();
    let tmp = tempfile::tempdir().unwrap();
    let truth_path = tmp.path().join("truth.parquet");
    std::fs::write(&truth_path, &truth).unwrap();
    let truth = cuqds::verbs::evaluate::truth_from_file(&truth_path).unwrap();
    let mut panics = [0usize; 2];
    for (k, seed) in [preds, scores].into_iter().enumerate() {
        for i in seed.len().saturating_sub(250)..seed.len() {
            for x in [0x01u8, 0x10, 0x80, 0xff] {
                let mut b = seed.clone();
                b[i] ^= x;
                let path = tmp.path().join("case.parquet");
                std::fs::write(&path, &b).unwrap();
                if cuqds::contract::catch_decoder_panic(|| raw_decode(&path)).is_ok() {
                    continue;
                }
                panics[k] += 1;
                let err = match k {
                    0 => cuqds::verbs::evaluate::evaluate(&path, &truth, &[1], 2.0).map(|_| ()),
                    _ => cuqds::verbs::calibrate::read_scores(&path).map(|_| ()),
                }
                .expect_err("a file the decoder panics on is not valid")
                .to_string();
                assert!(
                    err.contains("case.parquet") && err.contains("the decoder failed"),
                    "byte {i} ^ {x:#x}: {err}"
                );
            }
        }
    }
    assert!(
        panics.iter().all(|&n| n > 0),
        "no decoder panics found: {panics:?}"
    );
    eprintln!("decoder panics turned into errors: {panics:?} (predictions, scores)");
}

/// A predictions file (the `predictions` model's schema): 4 samples, K = 2, J = 3.
fn predictions_seed() -> Vec<u8> {
    use arrow_array::types::Float64Type;
    use arrow_array::{ArrayRef, ListArray, UInt64Array};
    use std::sync::Arc;
    let list = |rows: Vec<Vec<f64>>| -> ArrayRef {
        Arc::new(ListArray::from_iter_primitive::<Float64Type, _, _>(
            rows.into_iter()
                .map(|r| Some(r.into_iter().map(Some).collect::<Vec<_>>())),
        ))
    };
    let ids: ArrayRef = Arc::new(UInt64Array::from(vec![0u64, 1, 2, 3]));
    let probs = list((0..4).map(|_| vec![0.6, 0.4]).collect());
    let modes = list(
        (0..4)
            .map(|i| (0..12).map(|j| (i * j) as f64 * 0.1).collect())
            .collect(),
    );
    let sigma = list((0..4).map(|i| vec![1.0 + i as f64]).collect());
    let batch = arrow_array::RecordBatch::try_from_iter([
        ("sample_id", ids),
        ("probs", probs),
        ("modes", modes),
        ("sigma", sigma),
    ])
    .unwrap();
    let mut out = Vec::new();
    let mut w = parquet::arrow::ArrowWriter::try_new(&mut out, batch.schema(), None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
    out
}

/// Build the `predictions` model on the file `path` (the file is read at build).
fn predictions_model(path: &Path) -> Result<(), String> {
    let ctx = BuildCtx::standalone("model");
    let spec = PluginSpec {
        name: "predictions".into(),
        params: serde_yaml::from_str(&format!("{{path: '{}'}}", path.display())).unwrap(),
    };
    cuqds_plugins_torch::MODELS
        .build(&spec, &ctx)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

#[test]
fn predictions_parquet_never_panics() {
    let seed = predictions_seed();
    let tmp = write_tree(&[("p.parquet".into(), seed.clone())]);
    predictions_model(&tmp.path().join("p.parquet")).expect("the seed file builds");
    fuzz("predictions parquet", vec![seed], |bytes| {
        no_panic(move || {
            let tmp = write_tree(&[("p.parquet".into(), bytes)]);
            predictions_model(&tmp.path().join("p.parquet"))
        })
    });
}

/// A complete run directory of a 2-cell constant-velocity experiment, written in
/// process: `(config.yaml, cells/000/result.json)`.
fn run_dir_seeds() -> (Vec<u8>, Vec<u8>) {
    let tmp = tempfile::tempdir().unwrap();
    let exp = cuqds::config::parse(
        "name: f\ndataset: {name: synthetic, params: {train: 60, val: 60, test: 60}}\n\
         model: {name: constant_velocity}\nmatrix:\n  calibrator: [none, split_cp]\n",
        "f",
        tmp.path(),
    )
    .unwrap();
    let writer = cuqds::output::RunWriter::new(tmp.path().to_path_buf(), &exp);
    writer.write_manifest(&exp).unwrap();
    let quiet = cuqds::progress::Progress { quiet: true };
    let opts = cuqds::pipeline::RunOptions::default();
    cuqds::pipeline::run(&exp, &cuqds_engine::TorchBackend, &quiet, &writer, 1, &opts).unwrap();
    let read = |rel: &str| std::fs::read(tmp.path().join(rel)).unwrap();
    (read("config.yaml"), read("cells/000/result.json"))
}

/// `load_run` (`tables`, `plot`, `merge`, `--resume`) on a run directory whose file
/// `target` is the case's bytes; a loaded run has one result per complete cell at most.
fn load_run_case(files: Vec<(String, Vec<u8>)>) -> Result<(), String> {
    let tmp = write_tree(&files);
    let (exp, results) = cuqds::output::load_run(tmp.path()).map_err(|e| e.to_string())?;
    assert!(results.len() <= exp.cells.len());
    Ok(())
}

#[test]
fn run_directory_records_never_panic() {
    let (manifest, result) = run_dir_seeds();
    let both = |m: Vec<u8>, r: Vec<u8>| {
        vec![
            ("config.yaml".to_string(), m),
            ("cells/000/result.json".to_string(), r),
        ]
    };
    load_run_case(both(manifest.clone(), result.clone())).expect("the seed run loads");
    let r = result.clone();
    fuzz("run manifest", vec![manifest.clone()], move |bytes| {
        let files = both(bytes, r.clone());
        no_panic(move || load_run_case(files))
    });
    fuzz("cell result", vec![result], move |bytes| {
        let files = both(manifest.clone(), bytes);
        no_panic(move || load_run_case(files))
    });
}
