//! The one test suite every calibrator in the registry must pass (issue 20, item 5).
//!
//! It runs over `CALIBRATORS` — every registered name with its defaults, plus the
//! parameter sets in [`VARIANTS`] that take other code paths — so a new calibrator is
//! covered by its file and its registry line alone. The checks:
//! * the contract: deterministic, never NaN (also on hostile scores), `run` equals
//!   `threshold`/`update` step by step, a clone of the validated state continues
//!   identically, the test stage starts from the validated state (and, for rules that
//!   learn, depends on the validation stream);
//! * long-run coverage on shifted streams: after [`LONG_RUN_STEPS`] test steps of an
//!   abrupt jump, a slow drift or switching regimes (with outliers), the miss rate is
//!   within [`COVERAGE_TOL`] of alpha (`long_run_table` prints every gap).
//!
//! Where a calibrator genuinely differs from that default (`none` never targets alpha,
//! `split_cp` does not adapt, `spci` is too costly for 10^4-step streams, our `saocp`
//! adapts slowly, …), the difference is declared once, in [`EXPECTATIONS`], with the
//! reason; a name absent there (every new calibrator) gets every check at full
//! strength. Each check is a function over a builder, so a deliberately
//! broken calibrator runs through the same functions (`the_suite_fails_broken_calibrators`
//! asserts that each check rejects one).
use super::CALIBRATORS;
use cuqds_contract::{is_miss, BuildCtx, Calibrator, PluginSpec};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Non-default parameter sets that take other code paths; every registered
/// calibrator is also built with its defaults.
pub const VARIANTS: &[(&str, &str)] = &[
    ("quantile_tracker", "{step: fixed, lr: 0.1}"),
    ("quantile_tracker", "{step: decaying, lr: 1.0}"),
    ("quantile_tracker", "{step: decaying}"),
    ("quantile_tracker", "{step_window: exclusive, q0: 0.0}"),
    ("aci", "{clipped: true}"),
    ("aci", "{window: 50}"),
    ("aci", "{quantile: higher}"),
    ("aci", "{quantile: higher, window: 50, burn_in: 100}"),
    ("aci", "{burn_in: 1000, clipped: true}"),
    ("aci", "{clipped: true, window: 100}"),
    ("aci", "{quantile: higher, burn_in: 200, window: 100}"),
    ("pid", "{scorecaster: ewma}"),
    ("pid", "{scorecaster: ewma, c_sat: 0.2}"),
    ("pid", "{step_window: exclusive}"),
    ("pid", "{ki: 0.0, step: fixed, lr: 0.1}"),
    ("dtaci", "{window: 200}"),
    ("dtaci", "{convention: reference}"),
    ("sf_ogd", "{convention: reference}"),
    ("saocp", "{convention: reference}"),
    ("dtaci", "{space: radius}"),
    ("eci", "{variant: cutoff}"),
    ("eci", "{variant: integral}"),
    ("window_cp", "{window: 20}"),
    (
        "mondrian",
        "{calibrator: {name: aci, params: {clipped: true}}, min_steps: 1}",
    ),
    ("mondrian", "{calibrator: dtaci}"),
    ("mvp", "{normalize_by_counts: false}"),
    ("mvp", "{bound: 20.0, n_buckets: 100}"),
    ("spci", "{window: 60, lags: 5}"),
];

/// How a calibrator's long-run miss rate is expected to behave.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Coverage {
    /// Within the tolerance of alpha on every stream (the default).
    Adaptive,
    /// Fixed after validation, or adapting too slowly to follow a shift: within the
    /// tolerance on exchangeable scores, off by more than it after the abrupt jump.
    Fixed,
    /// Does not reach alpha at all (`none`, q = 1): off by more than the tolerance on
    /// every stream.
    Never,
}

/// What the suite expects of one calibrator or parameter set.
#[derive(Debug, Clone, Copy)]
pub struct Expect {
    pub coverage: Coverage,
    /// |miss rate − alpha| allowed after [`LONG_RUN_STEPS`] steps.
    pub tol: f64,
    /// The test thresholds depend on the validation stream.
    pub learns: bool,
    /// Test steps of each long-run coverage stream.
    pub long_run_steps: usize,
}

/// Test steps of each long-run coverage stream.
pub const LONG_RUN_STEPS: usize = 20_000;
/// |miss rate − alpha| allowed after [`LONG_RUN_STEPS`] steps by default.
pub const COVERAGE_TOL: f64 = 0.02;

/// The default: every check at full strength.
pub const DEFAULT: Expect = Expect {
    coverage: Coverage::Adaptive,
    tol: COVERAGE_TOL,
    learns: true,
    long_run_steps: LONG_RUN_STEPS,
};

/// The one place where calibrators differ from [`DEFAULT`]: by registry name (all its
/// parameter sets), or by an entry's label (`name {params}`, which wins). The gaps
/// quoted are those `long_run_table` measured.
pub const EXPECTATIONS: &[(&str, Expect)] = &[
    (
        "none",
        Expect {
            coverage: Coverage::Never,
            learns: false,
            ..DEFAULT
        },
    ),
    (
        "split_cp",
        Expect {
            coverage: Coverage::Fixed,
            ..DEFAULT
        },
    ),
    // A quantile random forest per step (milliseconds): a shorter stream, with a
    // correspondingly looser bar (see `long_run_coverage`).
    (
        "spci",
        Expect {
            long_run_steps: 2_000,
            ..DEFAULT
        },
    ),
    // Ours adapts slowly (issue 23): it over-covers by 0.019–0.040 on the shifted
    // streams (miss rate below alpha); `convention: reference` is within 0.02.
    (
        "saocp",
        Expect {
            tol: 0.045,
            ..DEFAULT
        },
    ),
    // Its window of 1000 scores lags the 1000-step regimes: +0.026–0.029 there.
    (
        "window_cp",
        Expect {
            tol: 0.03,
            ..DEFAULT
        },
    ),
    // lr · t^-0.6 in score units: from q0 = 1 the step is too small to reach the
    // quantile in 2·10^4 steps (+0.085 even on i.i.d. scores).
    (
        "quantile_tracker {step: decaying}",
        Expect {
            coverage: Coverage::Never,
            ..DEFAULT
        },
    ),
    // Converges on i.i.d. scores, but the step has decayed when the shift comes.
    (
        "quantile_tracker {step: decaying, lr: 1.0}",
        Expect {
            coverage: Coverage::Fixed,
            ..DEFAULT
        },
    ),
];

/// The expectation of an entry: its label's, else its name's, else [`DEFAULT`].
pub fn expect_for(label: &str, name: &str) -> Expect {
    let find = |key: &str| {
        EXPECTATIONS
            .iter()
            .find(|(n, _)| *n == key)
            .map(|(_, e)| *e)
    };
    find(label).or_else(|| find(name)).unwrap_or(DEFAULT)
}

/// A fresh calibrator at a given alpha.
pub type Builder<'a> = &'a dyn Fn(f64) -> Box<dyn Calibrator>;
/// One check of the suite: `Err` says what failed.
pub type Check = fn(Builder, &Expect) -> Result<(), String>;

/// One parameter set of one registered calibrator.
pub struct Entry {
    pub name: &'static str,
    pub params: &'static str,
}

impl Entry {
    pub fn label(&self) -> String {
        if self.params.is_empty() {
            self.name.to_string()
        } else {
            format!("{} {}", self.name, self.params)
        }
    }
    pub fn build(&self, alpha: f64) -> Box<dyn Calibrator> {
        let ctx = BuildCtx {
            alpha,
            seed: 1,
            ..BuildCtx::standalone("calibrator")
        };
        let spec = if self.params.is_empty() {
            PluginSpec::named(self.name)
        } else {
            PluginSpec {
                name: self.name.to_string(),
                params: serde_yaml::from_str(self.params).expect("variant params are YAML"),
            }
        };
        CALIBRATORS
            .build(&spec, &ctx)
            .unwrap_or_else(|e| panic!("{}: {e}", self.label()))
    }
}

/// Every registered calibrator with its defaults, then every variant.
pub fn entries() -> Vec<Entry> {
    let defaults = CALIBRATORS.names().map(|name| Entry { name, params: "" });
    let variants = VARIANTS.iter().map(|&(n, params)| Entry {
        name: CALIBRATORS
            .names()
            .find(|r| *r == n)
            .unwrap_or_else(|| panic!("variant of unregistered calibrator {n}")),
        params,
    });
    defaults.chain(variants).collect()
}

/// Run `check` over every entry; all failures are reported at once.
fn check_registry(check: Check) {
    let failures: Vec<String> = entries()
        .iter()
        .filter_map(|e| {
            let build = |alpha: f64| e.build(alpha);
            check(&build, &expect_for(&e.label(), e.name))
                .err()
                .map(|why| format!("{}: {why}", e.label()))
        })
        .collect();
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

macro_rules! ensure {
    ($cond:expr, $($msg:tt)+) => {
        if !$cond {
            return Err(format!($($msg)+));
        }
    };
}

fn stream(n: usize, seed: u64) -> Vec<f64> {
    shifted_exponential(n, seed.wrapping_mul(6364136223846793005).wrapping_add(1))
}

/// A deterministic exponential score stream whose scale triples halfway (a shift),
/// from an LCG started at `state`; shared by the calibrators' unit tests.
pub(crate) fn shifted_exponential(n: usize, state: u64) -> Vec<f64> {
    let mut x = state;
    (0..n)
        .map(|i| {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u = (x >> 11) as f64 / (1u64 << 53) as f64;
            let scale = if i > n / 2 { 3.0 } else { 1.0 };
            scale * -(1.0 - u).ln()
        })
        .collect()
}

/// Exponential scores from ChaCha8 whose scale triples halfway; with `hostile`, every
/// 37th score is one of inf, NaN, 0, −2, 1e300 (the former `suite!` of
/// `tests/integration/calibration_properties.rs`).
fn chacha_stream(seed: u64, n: usize, hostile: bool) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|t| {
            let u: f64 = rng.random();
            if hostile && t % 37 == 5 {
                [f64::INFINITY, f64::NAN, 0.0, -2.0, 1e300][t % 5]
            } else {
                -(1.0 - u).ln() * if t > n / 2 { 3.0 } else { 1.0 }
            }
        })
        .collect()
}

/// The seeds of the seeded checks (eight cases, as the proptest suite ran).
fn seeds() -> impl Iterator<Item = u64> {
    (0..8u64).map(|i| i.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(20251213))
}

pub fn run(c: &mut dyn Calibrator, val: &[f64], test: &[f64]) -> Vec<f64> {
    let mut q = Vec::new();
    c.run(val, &mut q);
    c.start_test();
    q.clear();
    c.run(test, &mut q);
    q
}

fn bits(q: &[f64]) -> Vec<u64> {
    q.iter().map(|q| q.to_bits()).collect()
}

pub fn deterministic_and_never_nan(build: Builder, _: &Expect) -> Result<(), String> {
    let (val, test) = (stream(500, 1), stream(2000, 2));
    let qa = run(build(0.1).as_mut(), &val, &test);
    let qb = run(build(0.1).as_mut(), &val, &test);
    ensure!(bits(&qa) == bits(&qb), "not deterministic");
    ensure!(qa.iter().all(|q| !q.is_nan()), "produced NaN");
    ensure!(qa.len() == test.len(), "{} thresholds", qa.len());
    for seed in seeds() {
        for hostile in [false, true] {
            let (val, test) = (
                chacha_stream(seed, 300, hostile),
                chacha_stream(seed ^ 1, 600, hostile),
            );
            let a = run(build(0.1).as_mut(), &val, &test);
            let b = run(build(0.1).as_mut(), &val, &test);
            ensure!(bits(&a) == bits(&b), "not deterministic (seed {seed})");
            ensure!(
                a.len() == test.len(),
                "{} thresholds (seed {seed})",
                a.len()
            );
            ensure!(
                a.iter().all(|q| !q.is_nan()),
                "NaN (seed {seed}, hostile {hostile})"
            );
        }
    }
    Ok(())
}

pub fn clone_after_validation_continues_identically(
    build: Builder,
    _: &Expect,
) -> Result<(), String> {
    let (val, test) = (stream(300, 3), stream(300, 4));
    let mut c = build(0.1);
    let mut q = Vec::new();
    c.run(&val, &mut q);
    c.start_test();
    let mut copy = c.clone_box();
    let (mut qa, mut qb) = (Vec::new(), Vec::new());
    c.run(&test, &mut qa);
    copy.run(&test, &mut qb);
    ensure!(bits(&qa) == bits(&qb), "the cloned state differs");
    Ok(())
}

/// `run` over both streams equals `threshold`/`update` step by step, and a clone taken
/// after a step-by-step validation continues like the original.
pub fn run_matches_step_by_step(build: Builder, _: &Expect) -> Result<(), String> {
    let (val, test) = (stream(200, 5), stream(400, 6));
    let step = |c: &mut dyn Calibrator, s: &[f64]| -> Vec<f64> {
        s.iter()
            .map(|&s| {
                let q = c.threshold();
                c.update(s);
                q
            })
            .collect()
    };
    let qa = run(build(0.1).as_mut(), &val, &test);
    let mut b = build(0.1);
    step(b.as_mut(), &val);
    b.start_test();
    ensure!(
        bits(&qa) == bits(&step(b.as_mut(), &test)),
        "run() differs from threshold()/update()"
    );
    for seed in seeds() {
        let (val, test) = (
            chacha_stream(seed, 300, false),
            chacha_stream(seed ^ 3, 400, false),
        );
        let mut a = build(0.1);
        step(a.as_mut(), &val);
        a.start_test();
        let validated = a.threshold();
        let mut copy = a.clone_box();
        let mut qa = Vec::new();
        a.run(&test, &mut qa);
        let qc = step(copy.as_mut(), &test);
        ensure!(
            qa[0].to_bits() == validated.to_bits(),
            "first test threshold is not the validated one (seed {seed})"
        );
        ensure!(bits(&qa) == bits(&qc), "clone differs (seed {seed})");
        let qb = run(build(0.1).as_mut(), &val, &test);
        ensure!(bits(&qa) == bits(&qb), "run() differs (seed {seed})");
    }
    Ok(())
}

/// Scores with infinities, NaN, zeros, negatives and huge values: no calibrator may
/// turn them into a NaN threshold.
pub fn hostile_scores_never_make_nan(build: Builder, _: &Expect) -> Result<(), String> {
    let mut hostile = stream(300, 7);
    for (i, v) in [
        f64::INFINITY,
        f64::NAN,
        0.0,
        -1.0,
        1e300,
        f64::INFINITY,
        f64::INFINITY,
        5e-324,
    ]
    .into_iter()
    .enumerate()
    {
        hostile[i * 30] = v;
    }
    let all_inf = vec![f64::INFINITY; 200];
    for alpha in [0.01, 0.1, 0.5] {
        let mut c = build(alpha);
        let q = run(c.as_mut(), &hostile, &hostile);
        ensure!(q.iter().all(|q| !q.is_nan()), "NaN at alpha {alpha}");
        let q = run(c.as_mut(), &all_inf, &all_inf);
        ensure!(q.iter().all(|q| !q.is_nan()), "NaN on infinite scores");
    }
    Ok(())
}

/// The test stage starts from the validated state: the first test threshold is the
/// threshold after the validation pass, and (for every rule that learns) a different
/// validation stream gives different test thresholds.
pub fn test_stage_starts_from_the_validated_state(
    build: Builder,
    expect: &Expect,
) -> Result<(), String> {
    let test = stream(300, 9);
    let small = stream(400, 10);
    let big: Vec<f64> = small.iter().map(|s| 10.0 * s + 5.0).collect();
    let mut a = build(0.1);
    let mut q = Vec::new();
    a.run(&small, &mut q);
    a.start_test();
    let after_val = a.threshold();
    q.clear();
    a.run(&test, &mut q);
    ensure!(
        q[0].to_bits() == after_val.to_bits(),
        "first test threshold {} is not the validated {after_val}",
        q[0]
    );
    let qb = run(build(0.1).as_mut(), &big, &test);
    if expect.learns {
        ensure!(q != qb, "the validation stream left no trace");
    }
    Ok(())
}

/// The long-run coverage streams: (name, validation, test). Exponential scores with
/// an abrupt threefold jump halfway, a slow drift of the scale from 1 to 3, and
/// regimes of 1000 steps switching between scale 1 and 3; every 97th test score is an
/// outlier (×20). Plus the i.i.d. control stream for `Coverage::Fixed`.
fn long_run_streams(n: usize, seed: u64) -> Vec<(&'static str, Vec<f64>, Vec<f64>)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut exp = move || -> f64 { -(1.0 - rng.random::<f64>()).ln() };
    let val: Vec<f64> = (0..1000).map(|_| exp()).collect();
    let mut make = |scale: &dyn Fn(usize) -> f64, outliers: bool| -> Vec<f64> {
        (0..n)
            .map(|t| {
                let o = if outliers && t % 97 == 13 { 20.0 } else { 1.0 };
                exp() * scale(t) * o
            })
            .collect()
    };
    let abrupt = make(&|t| if t >= n / 2 { 3.0 } else { 1.0 }, true);
    let drift = make(&|t| 1.0 + 2.0 * t as f64 / n as f64, true);
    let regimes = make(&|t| if (t / 1000) % 2 == 1 { 3.0 } else { 1.0 }, true);
    let iid = make(&|_| 1.0, false);
    vec![
        ("abrupt", val.clone(), abrupt),
        ("drift", val.clone(), drift),
        ("regimes", val.clone(), regimes),
        ("iid", val, iid),
    ]
}

/// Long-run coverage on shifted streams, as [`Expect::coverage`] says. The tolerance
/// is [`Expect::tol`] at [`LONG_RUN_STEPS`] steps, scaled by √(LONG_RUN_STEPS / n)
/// for a shorter stream.
pub fn long_run_coverage(build: Builder, expect: &Expect) -> Result<(), String> {
    let n = expect.long_run_steps;
    let tol = expect.tol * (LONG_RUN_STEPS as f64 / n as f64).sqrt();
    let alpha = 0.1;
    for seed in [1u64, 2] {
        for (stream, val, test) in long_run_streams(n, seed) {
            let want = match (expect.coverage, stream) {
                (Coverage::Adaptive, _) => true,
                (Coverage::Fixed, "iid") => true,
                (Coverage::Fixed, "abrupt") => false,
                (Coverage::Fixed, _) => continue,
                (Coverage::Never, _) => false,
            };
            let q = run(build(alpha).as_mut(), &val, &test);
            let misses = test.iter().zip(&q).filter(|(&s, &q)| is_miss(s, q)).count();
            let gap = (misses as f64 / n as f64 - alpha).abs();
            ensure!(
                (gap <= tol) == want,
                "{stream} (seed {seed}): |miss rate - alpha| = {gap:.4}, expected {} {tol:.4} ({:?})",
                if want { "<=" } else { ">" },
                expect.coverage
            );
        }
    }
    Ok(())
}

#[test]
fn every_calibrator_builds_with_defaults_and_names_are_unique() {
    let names: Vec<_> = CALIBRATORS.names().collect();
    let mut dedup = names.clone();
    dedup.sort();
    dedup.dedup();
    assert_eq!(names.len(), dedup.len());
    let all = entries();
    assert_eq!(all.len(), names.len() + VARIANTS.len());
    for e in &all {
        e.build(0.1);
    }
}

#[test]
fn expectations_name_registered_calibrators() {
    let labels: Vec<String> = entries().iter().map(Entry::label).collect();
    for (key, _) in EXPECTATIONS {
        assert!(
            labels.iter().any(|l| l == key) || CALIBRATORS.names().any(|n| n == *key),
            "EXPECTATIONS names `{key}`, which is neither a registered calibrator nor an entry"
        );
    }
}

#[test]
fn deterministic_and_never_nan_for_every_calibrator() {
    check_registry(deterministic_and_never_nan);
}

#[test]
fn clone_after_validation_continues_identically_for_every_calibrator() {
    check_registry(clone_after_validation_continues_identically);
}

#[test]
fn run_matches_step_by_step_for_every_calibrator() {
    check_registry(run_matches_step_by_step);
}

#[test]
fn hostile_scores_never_make_nan_for_every_calibrator() {
    check_registry(hostile_scores_never_make_nan);
}

#[test]
fn test_stage_starts_from_the_validated_state_for_every_calibrator() {
    check_registry(test_stage_starts_from_the_validated_state);
}

#[test]
fn long_run_coverage_for_every_calibrator() {
    check_registry(long_run_coverage);
}

/// The suite can fail: a small tracker, broken in one way at a time, runs through the
/// same check functions, and each breakage must be rejected by the check aimed at it
/// (the unbroken tracker passes them all, so the failures are the breakages').
mod broken {
    use super::*;
    use std::sync::atomic::{AtomicU64, Ordering};

    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Breakage {
        Nothing,
        NanAfter50,
        Nondeterministic,
        CloneForgets,
        RunDiffers,
        ForgetsValidation,
        Stuck,
    }

    static BUILT: AtomicU64 = AtomicU64::new(0);

    /// q += 0.05 (e − alpha), q0 = 1.
    #[derive(Debug, Clone)]
    struct Tracker {
        alpha: f64,
        q: f64,
        n: u64,
        breakage: Breakage,
    }

    impl Calibrator for Tracker {
        fn threshold(&self) -> f64 {
            if self.breakage == Breakage::NanAfter50 && self.n > 50 {
                f64::NAN
            } else {
                self.q
            }
        }
        fn update(&mut self, s: f64) {
            self.n += 1;
            if self.breakage != Breakage::Stuck {
                let e = is_miss(s, self.q) as u8 as f64;
                self.q += 0.05 * (e - self.alpha);
            }
        }
        fn start_test(&mut self) {
            if self.breakage == Breakage::ForgetsValidation {
                self.q = 1.0;
            }
        }
        fn run(&mut self, scores: &[f64], thresholds: &mut Vec<f64>) {
            for &s in scores {
                let bump = (self.breakage == Breakage::RunDiffers) as u8 as f64 * 1e-12;
                thresholds.push(self.threshold() + bump);
                self.update(s);
            }
        }
        fn clone_box(&self) -> Box<dyn Calibrator> {
            let mut c = self.clone();
            if self.breakage == Breakage::CloneForgets {
                c.q = 1.0;
            }
            Box::new(c)
        }
    }

    fn builder(breakage: Breakage) -> impl Fn(f64) -> Box<dyn Calibrator> {
        move |alpha| {
            let built = BUILT.fetch_add(1, Ordering::Relaxed);
            let q = if breakage == Breakage::Nondeterministic {
                1.0 + (built % 7) as f64 * 1e-3
            } else {
                1.0
            };
            Box::new(Tracker {
                alpha,
                q,
                n: 0,
                breakage,
            })
        }
    }

    const CHECKS: &[(&str, Check)] = &[
        ("deterministic_and_never_nan", deterministic_and_never_nan),
        (
            "clone_after_validation_continues_identically",
            clone_after_validation_continues_identically,
        ),
        ("run_matches_step_by_step", run_matches_step_by_step),
        (
            "hostile_scores_never_make_nan",
            hostile_scores_never_make_nan,
        ),
        (
            "test_stage_starts_from_the_validated_state",
            test_stage_starts_from_the_validated_state,
        ),
        ("long_run_coverage", long_run_coverage),
    ];

    fn outcome(breakage: Breakage, expect: &Expect, check: &str) -> Result<(), String> {
        let (_, f) = CHECKS.iter().find(|(n, _)| *n == check).unwrap();
        f(&builder(breakage), expect)
    }

    #[test]
    fn the_unbroken_tracker_passes_every_check() {
        for (name, f) in CHECKS {
            let r = f(&builder(Breakage::Nothing), &DEFAULT);
            assert!(r.is_ok(), "{name}: {r:?}");
        }
    }

    #[test]
    fn the_suite_fails_broken_calibrators() {
        for (breakage, check) in [
            (Breakage::NanAfter50, "deterministic_and_never_nan"),
            (Breakage::NanAfter50, "hostile_scores_never_make_nan"),
            (Breakage::Nondeterministic, "deterministic_and_never_nan"),
            (
                Breakage::CloneForgets,
                "clone_after_validation_continues_identically",
            ),
            (Breakage::CloneForgets, "run_matches_step_by_step"),
            (Breakage::RunDiffers, "run_matches_step_by_step"),
            (
                Breakage::ForgetsValidation,
                "test_stage_starts_from_the_validated_state",
            ),
            (Breakage::Stuck, "long_run_coverage"),
        ] {
            let r = outcome(breakage, &DEFAULT, check);
            assert!(
                r.is_err(),
                "{check} passed a calibrator broken by {breakage:?}"
            );
            eprintln!("{breakage:?} fails {check}: {}", r.unwrap_err());
        }
    }

    /// The expectations are load-bearing: an adaptive rule declared `Fixed` or `Never`
    /// fails the coverage check, and `Stuck` (q = 1, like `none`) passes only as `Never`.
    #[test]
    fn wrong_expectations_fail() {
        for coverage in [Coverage::Fixed, Coverage::Never] {
            let e = Expect {
                coverage,
                ..DEFAULT
            };
            let r = outcome(Breakage::Nothing, &e, "long_run_coverage");
            assert!(r.is_err(), "an adaptive tracker passed as {coverage:?}");
        }
        let never = Expect {
            coverage: Coverage::Never,
            learns: false,
            ..DEFAULT
        };
        assert!(outcome(Breakage::Stuck, &never, "long_run_coverage").is_ok());
    }
}

/// Throughput of parameter sets the bench (`cargo bench --bench calibrators`, defaults
/// only) does not cover: the O(1) fixed-step tracker and window quantiles at
/// W = 10^4. Timing, not a check: run with
/// `cargo test --release -p cuqds-plugins throughput -- --ignored --nocapture`.
#[test]
#[ignore]
fn throughput_of_variants() {
    let n = 1_000_000;
    let scores = stream(n, 11);
    let ctx = BuildCtx::standalone("calibrator");
    for (name, params) in [
        ("quantile_tracker", "{step: fixed, lr: 0.05}"),
        ("quantile_tracker", "{step: decaying}"),
        ("window_cp", "{window: 10000}"),
        ("aci", "{window: 10000}"),
        ("dtaci", "{window: 10000}"),
    ] {
        let spec = PluginSpec {
            name: name.into(),
            params: serde_yaml::from_str(params).unwrap(),
        };
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let mut c = CALIBRATORS.build(&spec, &ctx).unwrap();
            let mut q = Vec::with_capacity(n);
            c.run(&scores[..10_000], &mut q);
            c.start_test();
            q.clear();
            let t0 = std::time::Instant::now();
            c.run(&scores, &mut q);
            best = best.min(t0.elapsed().as_secs_f64());
            std::hint::black_box(&q);
        }
        println!("{name} {params}: {:.1} ns/step", best * 1e9 / n as f64);
    }
}

/// The long-run gaps of every entry on every stream (for docs/calibrate.md). Run with
/// `cargo test --release -p cuqds-plugins long_run_table -- --ignored --nocapture`.
#[test]
#[ignore]
fn long_run_table() {
    for e in entries() {
        let n = expect_for(&e.label(), e.name).long_run_steps;
        let mut row = format!("{:<55}", e.label());
        for seed in [1u64, 2] {
            for (stream, val, test) in long_run_streams(n, seed) {
                let q = run(e.build(0.1).as_mut(), &val, &test);
                let misses = test.iter().zip(&q).filter(|(&s, &q)| is_miss(s, q)).count();
                let inf = q.iter().filter(|q| q.is_infinite()).count();
                row += &format!(
                    " {stream}{seed} {:+.4} ({:.3} inf)",
                    misses as f64 / n as f64 - 0.1,
                    inf as f64 / n as f64
                );
            }
        }
        println!("{row}");
    }
}
