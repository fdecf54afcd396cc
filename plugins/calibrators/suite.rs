//! The shared test suite every calibrator in the registry must pass.
use super::CALIBRATORS;
use cuqds_contract::{BuildCtx, PluginSpec};

/// Non-default parameter sets that take other code paths; every registered
/// calibrator is also built with its defaults.
pub const VARIANTS: &[(&str, &str)] = &[
    ("quantile_tracker", "{step: fixed, lr: 0.1}"),
    ("quantile_tracker", "{step: decaying, lr: 1.0}"),
    ("quantile_tracker", "{step_window: exclusive, q0: 0.0}"),
    ("aci", "{clipped: true}"),
    ("aci", "{window: 50}"),
    ("aci", "{quantile: higher}"),
    ("aci", "{quantile: higher, window: 50, burn_in: 100}"),
    ("aci", "{burn_in: 1000, clipped: true}"),
    ("pid", "{scorecaster: ewma}"),
    ("pid", "{step_window: exclusive}"),
    ("pid", "{ki: 0.0, step: fixed, lr: 0.1}"),
    ("dtaci", "{window: 200}"),
    ("window_cp", "{window: 20}"),
];

fn build_all(alpha: f64) -> Vec<(String, Box<dyn cuqds_contract::Calibrator>)> {
    let ctx = BuildCtx {
        alpha,
        seed: 1,
        ..BuildCtx::standalone("calibrator")
    };
    let mut out: Vec<(String, Box<dyn cuqds_contract::Calibrator>)> = CALIBRATORS
        .names()
        .map(|n| {
            (
                n.to_string(),
                CALIBRATORS.build(&PluginSpec::named(n), &ctx).expect(n),
            )
        })
        .collect();
    for (n, params) in VARIANTS {
        let spec = PluginSpec {
            name: n.to_string(),
            params: serde_yaml::from_str(params).unwrap(),
        };
        let label = format!("{n} {params}");
        let c = CALIBRATORS.build(&spec, &ctx).expect(&label);
        out.push((label, c));
    }
    out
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

fn run(c: &mut dyn cuqds_contract::Calibrator, val: &[f64], test: &[f64]) -> Vec<f64> {
    let mut q = Vec::new();
    c.run(val, &mut q);
    c.start_test();
    q.clear();
    c.run(test, &mut q);
    q
}

#[test]
fn every_calibrator_builds_with_defaults_and_names_are_unique() {
    let names: Vec<_> = CALIBRATORS.names().collect();
    let mut dedup = names.clone();
    dedup.sort();
    dedup.dedup();
    assert_eq!(names.len(), dedup.len());
    assert_eq!(build_all(0.1).len(), names.len() + VARIANTS.len());
}

#[test]
fn deterministic_and_never_nan() {
    let (val, test) = (stream(500, 1), stream(2000, 2));
    for ((name, mut a), (_, mut b)) in build_all(0.1).into_iter().zip(build_all(0.1)) {
        let qa = run(a.as_mut(), &val, &test);
        let qb = run(b.as_mut(), &val, &test);
        assert_eq!(qa, qb, "{name} is not deterministic");
        assert!(qa.iter().all(|q| !q.is_nan()), "{name} produced NaN");
        assert_eq!(qa.len(), test.len(), "{name}");
    }
}

#[test]
fn clone_after_validation_continues_identically() {
    let (val, test) = (stream(300, 3), stream(300, 4));
    for (name, mut c) in build_all(0.1) {
        let mut q = Vec::new();
        c.run(&val, &mut q);
        c.start_test();
        let mut copy = c.clone_box();
        let (mut qa, mut qb) = (Vec::new(), Vec::new());
        c.run(&test, &mut qa);
        copy.run(&test, &mut qb);
        assert_eq!(qa, qb, "{name}: the cloned state differs");
    }
}

#[test]
fn run_matches_step_by_step() {
    let (val, test) = (stream(200, 5), stream(400, 6));
    for ((name, mut a), (_, mut b)) in build_all(0.1).into_iter().zip(build_all(0.1)) {
        let qa = run(a.as_mut(), &val, &test);
        for &s in &val {
            b.update(s);
        }
        b.start_test();
        let qb: Vec<f64> = test
            .iter()
            .map(|&s| {
                let q = b.threshold();
                b.update(s);
                q
            })
            .collect();
        assert_eq!(qa, qb, "{name}: run() differs from threshold()/update()");
    }
}

/// Scores with infinities, NaN, zeros, negatives and huge values: no calibrator may
/// turn them into a NaN threshold.
#[test]
fn hostile_scores_never_make_nan() {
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
        for (name, mut c) in build_all(alpha) {
            let q = run(c.as_mut(), &hostile, &hostile);
            assert!(q.iter().all(|q| !q.is_nan()), "{name} alpha {alpha}");
            let q = run(c.as_mut(), &all_inf, &all_inf);
            assert!(q.iter().all(|q| !q.is_nan()), "{name} on infinite scores");
        }
    }
}

/// The test stage starts from the validated state: the first test threshold is the
/// threshold after the validation pass, and (for every rule that learns) a different
/// validation stream gives different test thresholds.
#[test]
fn test_stage_starts_from_the_validated_state() {
    let test = stream(300, 9);
    let small = stream(400, 10);
    let big: Vec<f64> = small.iter().map(|s| 10.0 * s + 5.0).collect();
    for ((name, mut a), (_, mut b)) in build_all(0.1).into_iter().zip(build_all(0.1)) {
        let mut q = Vec::new();
        a.run(&small, &mut q);
        a.start_test();
        let after_val = a.threshold();
        q.clear();
        a.run(&test, &mut q);
        assert_eq!(q[0].to_bits(), after_val.to_bits(), "{name}");
        let qb = run(b.as_mut(), &big, &test);
        if name != "none" {
            assert_ne!(q, qb, "{name}: the validation stream left no trace");
        }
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
