//! Property tests of the calibrators (issue 5), on generated score streams: i.i.d.,
//! alternating, regime switches, slow drift and "always just above the threshold"
//! (an adversary that reads q_{t-1} and puts the score just above it).
//!
//! All randomness is seeded: proptest runs with `RngSeed::Fixed`, and the streams come
//! from ChaCha8 seeded by the generated case, so every run checks the same cases.
//!
//! 1. `quantile_tracker`, fixed eta, scores in [0, B]: |Σ_{t≤T}(e_t − alpha)| ≤
//!    (B + eta)/eta for every T — exactly.
//! 2. `aci`: |Σ_{t≤T}(e_t − alpha)| ≤ (max(alpha_1, 1 − alpha_1) + gamma)/gamma for
//!    every T — exactly; with `burn_in: N` the same bound for the sums over t ≥ N
//!    (the level starts moving at step N from alpha_1).
//! 3. `p_control` (paper rule): |mean(e) − alpha| ≤ 0.01 after 10^5 steps.
//! 4. `split_cp` on exchangeable data: mean coverage over many seeds in
//!    [1 − alpha, 1 − alpha + 1/(n+1)] within 3 standard errors.
//! 5. Recovery after a threefold jump in score scale does not slow down as the stream
//!    ages (`quantile_tracker`); the same figures recorded for `p_control`.
//! 6. Scale equivariance.
//!
//! The contract and long-run coverage checks that every calibrator must pass (the
//! former property 7, a `suite!` macro here with a hand list) are one suite over the
//! registry: `plugins/calibrators/suite.rs`, run by
//! `cargo test --release -p cuqds-plugins --lib calibrators::suite`.
use cuqds::contract::{is_miss, BuildCtx, Calibrator, PluginSpec};
use cuqds::metrics::{recovery_time, RECOVERY_TOLERANCE, RECOVERY_WINDOW};
use cuqds::plugins::CALIBRATORS;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn config(cases: u32) -> Config {
    Config {
        cases,
        rng_seed: RngSeed::Fixed(20251213),
        failure_persistence: None,
        ..Config::default()
    }
}

fn build(name: &str, params: &str, alpha: f64) -> Box<dyn Calibrator> {
    let ctx = BuildCtx {
        alpha,
        ..BuildCtx::standalone("calibrator")
    };
    let spec = PluginSpec {
        name: name.into(),
        params: serde_yaml::from_str(params).expect("test params are YAML"),
    };
    CALIBRATORS
        .build(&spec, &ctx)
        .unwrap_or_else(|e| panic!("{name} {params}: {e}"))
}

/// The stream generators. Scores lie in [0, b] (except where noted).
#[derive(Debug, Clone, Copy)]
enum Gen {
    /// i.i.d. uniform on [0, b].
    Iid,
    /// 0 and b alternating, with a random phase.
    Alternating,
    /// Blocks of random length (50..500) whose scale switches between b/10 and b.
    Regimes,
    /// Uniform on [0, b·(0.1 + 0.9 t/T)]: a slow drift of the scale.
    Drift,
    /// Just above the current threshold (clamped to [0, b]).
    JustAbove,
}

fn gen_strategy() -> impl Strategy<Value = Gen> {
    prop_oneof![
        Just(Gen::Iid),
        Just(Gen::Alternating),
        Just(Gen::Regimes),
        Just(Gen::Drift),
        Just(Gen::JustAbove),
    ]
}

/// Feed `n` generated scores to `c` (which reads q_{t-1} first); returns the misses.
fn drive(c: &mut dyn Calibrator, gen: Gen, n: usize, b: f64, seed: u64) -> Vec<bool> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut regime_left = 0usize;
    let mut scale = b;
    let phase = rng.random_range(0..2usize);
    (0..n)
        .map(|t| {
            let q = c.threshold();
            let s = match gen {
                Gen::Iid => rng.random::<f64>() * b,
                Gen::Alternating => {
                    if (t + phase) % 2 == 0 {
                        0.0
                    } else {
                        b
                    }
                }
                Gen::Regimes => {
                    if regime_left == 0 {
                        regime_left = rng.random_range(50..500);
                        scale = if scale == b { b / 10.0 } else { b };
                    }
                    regime_left -= 1;
                    rng.random::<f64>() * scale
                }
                Gen::Drift => rng.random::<f64>() * b * (0.1 + 0.9 * t as f64 / n as f64),
                Gen::JustAbove => {
                    let just = if q.is_finite() {
                        q + 1e-9 * b.max(q.abs())
                    } else {
                        q
                    };
                    just.clamp(0.0, b)
                }
            };
            let miss = is_miss(s, q);
            c.update(s);
            miss
        })
        .collect()
}

/// max over T of |Σ_{t≤T} (e_t − alpha)|, with the miss count kept as an integer.
fn worst_partial_sum(misses: &[bool], alpha: f64) -> f64 {
    let mut count = 0u64;
    let mut worst = 0.0f64;
    for (t, &m) in misses.iter().enumerate() {
        count += m as u64;
        worst = worst.max((count as f64 - alpha * (t + 1) as f64).abs());
    }
    worst
}

// ---------------------------------------------------------------------------------
// Property 1: the quantile tracker with a fixed step.
proptest! {
    #![proptest_config(config(256))]
    #[test]
    fn p1_quantile_tracker_fixed_step_partial_sums_are_bounded(
        gen in gen_strategy(),
        seed in any::<u64>(),
        alpha in 0.01f64..0.5,
        eta in 0.01f64..2.0,
        b in 0.5f64..20.0,
        q0_frac in 0.0f64..=1.0,
    ) {
        let q0 = q0_frac * b; // q0 ∈ [0, B] is what the bound assumes
        let mut c = build("quantile_tracker", &format!("{{step: fixed, lr: {eta}, q0: {q0}}}"), alpha);
        let misses = drive(c.as_mut(), gen, 4000, b, seed);
        let worst = worst_partial_sum(&misses, alpha);
        prop_assert!(worst <= (b + eta) / eta, "{gen:?}: worst {worst} > bound {}", (b + eta) / eta);
    }
}

// ---------------------------------------------------------------------------------
// Property 2: ACI, all past scores or a trailing window.
proptest! {
    #![proptest_config(config(256))]
    #[test]
    fn p2_aci_partial_sums_are_bounded(
        gen in gen_strategy(),
        seed in any::<u64>(),
        alpha in 0.01f64..0.5,
        alpha1 in 0.01f64..0.99,
        gamma in 0.001f64..0.2,
        window in prop_oneof![Just(None), (5usize..300).prop_map(Some)],
        b in 0.5f64..20.0,
    ) {
        let w = window.map_or("null".to_string(), |w| w.to_string());
        let mut c = build("aci", &format!("{{gamma: {gamma}, alpha0: {alpha1}, window: {w}}}"), alpha);
        let misses = drive(c.as_mut(), gen, 4000, b, seed);
        let worst = worst_partial_sum(&misses, alpha);
        let bound = (alpha1.max(1.0 - alpha1) + gamma) / gamma;
        prop_assert!(worst <= bound, "{gen:?}: worst {worst} > bound {bound}");
    }
}

// Property 2 after a burn-in: the level is frozen at alpha_1 for N steps, so the
// standard argument starts at step N (the scores of the burn-in stay in the store).
proptest! {
    #![proptest_config(config(128))]
    #[test]
    fn p2_aci_partial_sums_after_the_burn_in_are_bounded(
        gen in gen_strategy(),
        seed in any::<u64>(),
        alpha in 0.01f64..0.5,
        alpha1 in 0.01f64..0.99,
        gamma in 0.001f64..0.2,
        burn_in in 0usize..1000,
        b in 0.5f64..20.0,
    ) {
        let params = format!("{{gamma: {gamma}, alpha0: {alpha1}, burn_in: {burn_in}}}");
        let mut c = build("aci", &params, alpha);
        let misses = drive(c.as_mut(), gen, 4000, b, seed);
        let worst = worst_partial_sum(&misses[burn_in..], alpha);
        let bound = (alpha1.max(1.0 - alpha1) + gamma) / gamma;
        prop_assert!(worst <= bound, "{gen:?}: worst {worst} > bound {bound}");
    }
}

// ---------------------------------------------------------------------------------
// Property 3: P-control's long-run error after 10^5 steps.
const P3_STEPS: usize = 100_000;

/// Exponential scores with scale `scale(t)`.
fn p3_error(gen: &str, seed: u64) -> f64 {
    let mut c = build("p_control", "null", 0.1);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut misses = 0usize;
    for t in 0..P3_STEPS {
        let q = c.threshold();
        let u: f64 = rng.random();
        let e = -(1.0 - u).ln();
        let s = match gen {
            "iid" => e,
            "abrupt" => e * if t >= P3_STEPS / 2 { 3.0 } else { 1.0 },
            "drift" => e * (1.0 + 2.0 * t as f64 / P3_STEPS as f64),
            "regimes" => e * if (t / 5000) % 2 == 1 { 3.0 } else { 1.0 },
            "just_above" => {
                if q.is_finite() {
                    (q + 1e-9).clamp(0.0, 10.0)
                } else {
                    10.0
                }
            }
            _ => unreachable!(),
        };
        misses += is_miss(s, q) as usize;
        c.update(s);
    }
    (misses as f64 / P3_STEPS as f64 - 0.1).abs()
}

#[test]
fn p3_p_control_long_run_error_within_0_01() {
    for gen in ["iid", "abrupt", "drift", "regimes", "just_above"] {
        let mut worst = 0.0f64;
        for seed in 0..3 {
            let err = p3_error(gen, seed);
            assert!(err <= 0.01, "{gen} seed {seed}: |mean(e) - alpha| = {err}");
            worst = worst.max(err);
        }
        eprintln!("p_control after {P3_STEPS} steps, {gen}: worst |mean(e) - alpha| = {worst:.2e}");
    }
}

// ---------------------------------------------------------------------------------
// Property 4: split conformal on exchangeable data.
#[test]
fn p4_split_cp_marginal_coverage() {
    for (n, alpha, dist) in [
        (19usize, 0.1, 0u8),
        (50, 0.1, 1),
        (99, 0.05, 2),
        (30, 0.2, 0),
    ] {
        let seeds = 2000;
        let per_seed_test = 50;
        let draw = |rng: &mut ChaCha8Rng| -> f64 {
            let u: f64 = rng.random();
            match dist {
                0 => u,
                1 => -(1.0 - u).ln(),
                _ => (u / (1.0 - u)).ln().abs(), // |logistic|
            }
        };
        let mut covs = Vec::with_capacity(seeds);
        for seed in 0..seeds as u64 {
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
            let mut c = build("split_cp", "null", alpha);
            for _ in 0..n {
                c.update(draw(&mut rng));
            }
            c.start_test();
            let covered = (0..per_seed_test)
                .filter(|_| !is_miss(draw(&mut rng), c.threshold()))
                .count();
            covs.push(covered as f64 / per_seed_test as f64);
        }
        let mean = covs.iter().sum::<f64>() / seeds as f64;
        let var = covs.iter().map(|c| (c - mean).powi(2)).sum::<f64>() / (seeds - 1) as f64;
        let se = (var / seeds as f64).sqrt();
        let (lo, hi) = (1.0 - alpha, 1.0 - alpha + 1.0 / (n as f64 + 1.0));
        assert!(
            mean >= lo - 3.0 * se && mean <= hi + 3.0 * se,
            "n {n} alpha {alpha}: mean coverage {mean} (se {se}) outside [{lo}, {hi}]"
        );
    }
}

// ---------------------------------------------------------------------------------
// Property 5: recovery after a threefold jump in score scale.

/// Mean recovery time (steps, see `cuqds::metrics::recovery_time`) over `seeds`
/// streams of exponential scores whose scale triples at step `cp`; also the number of
/// streams that never recovered.
fn recovery(name: &str, cp: usize, seeds: u64) -> (f64, usize) {
    let after = 5000;
    let mut total = 0.0;
    let mut never = 0;
    for seed in 0..seeds {
        let mut c = build(name, "null", 0.1);
        let mut rng = ChaCha8Rng::seed_from_u64(77 + seed);
        let misses: Vec<bool> = (0..cp + after)
            .map(|t| {
                let u: f64 = rng.random();
                let s = -(1.0 - u).ln() * if t >= cp { 3.0 } else { 1.0 };
                let m = is_miss(s, c.threshold());
                c.update(s);
                m
            })
            .collect();
        let r = recovery_time(&misses, cp, 0.1, RECOVERY_WINDOW, RECOVERY_TOLERANCE)
            .expect("5000 steps follow the change");
        if r.is_finite() {
            total += r;
        } else {
            never += 1;
            total += after as f64; // censored at the end of the stream
        }
    }
    (total / seeds as f64, never)
}

#[test]
fn p5_quantile_tracker_recovery_does_not_slow_down() {
    let (early, never_early) = recovery("quantile_tracker", 1_000, 20);
    let (late, never_late) = recovery("quantile_tracker", 10_000, 20);
    eprintln!("quantile_tracker recovery: change at 1000 → {early} steps, at 10000 → {late} steps");
    assert_eq!(
        (never_early, never_late),
        (0, 0),
        "the miss rate always gets back within alpha + 0.05"
    );
    assert!(
        late <= 1.5 * early,
        "recovery slowed down: {late} > 1.5 × {early}"
    );
}

#[test]
fn p5_p_control_recovery_recorded() {
    let (early, never_early) = recovery("p_control", 1_000, 20);
    let (late, never_late) = recovery("p_control", 10_000, 20);
    eprintln!(
        "p_control recovery: change at 1000 → {early} steps ({never_early}/20 never), at 10000 → {late} steps ({never_late}/20 never)"
    );
    // P-control steps by beta·max(S)·(mean(E) − alpha) with mean(E) over the whole
    // history: after a change at step c the cumulative error rate moves by about 1/c
    // per miss, so the controller reacts more slowly the later the change comes. This
    // asserts the measured limitation (see the closing note of issue 5): it is slower
    // after the late change than after the early one.
    assert!(
        late > early,
        "expected P-control to slow down as the stream ages: {late} vs {early}"
    );
}

// ---------------------------------------------------------------------------------
// Property 6: scale equivariance. Parameters in score units (q0, K_I, a fixed lr)
// are scaled with the scores; `none` (q = 1) is not equivariant and is left out, and
// so is the tracker's `step_window: exclusive` (its first step is the raw lr, in score
// units, as in the reference code).
const EQUIVARIANT: &[(&str, &str)] = &[
    ("split_cp", "{}"),
    ("window_cp", "{window: 50}"),
    ("p_control", "{q0: Q0}"),
    ("quantile_tracker", "{q0: Q0}"),
    ("quantile_tracker", "{step: fixed, lr: LR, q0: Q0}"),
    ("aci", "{}"),
    ("aci", "{clipped: true, window: 100}"),
    ("aci", "{quantile: higher, burn_in: 100, window: 100}"),
    ("pid", "{q0: Q0, ki: KI}"),
    ("pid", "{q0: Q0, ki: KI, scorecaster: ewma}"),
    ("dtaci", "{}"),
    ("sf_ogd", "{q0: Q0}"),
    ("saocp", "{q0: Q0}"),
    ("dtaci", "{convention: reference}"),
    ("sf_ogd", "{convention: reference}"),
    ("saocp", "{convention: reference}"),
    ("log_tracker", "{q0: Q0}"),
];

fn scaled(params: &str, c: f64) -> String {
    params
        .replace("Q0", &format!("{:e}", 1.0 * c))
        .replace("KI", &format!("{:e}", 1.0 * c))
        .replace("LR", &format!("{:e}", 0.05 * c))
}

fn run_stream(c: &mut dyn Calibrator, val: &[f64], test: &[f64]) -> Vec<f64> {
    let mut q = Vec::new();
    c.run(val, &mut q);
    c.start_test();
    q.clear();
    c.run(test, &mut q);
    q
}

proptest! {
    #![proptest_config(config(64))]
    #[test]
    fn p6_scale_equivariance(seed in any::<u64>(), k in -6i32..=6, other in 1.1f64..9.0) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let scores: Vec<f64> = (0..1500)
            .map(|t| {
                let u: f64 = rng.random();
                -(1.0 - u).ln() * if t > 900 { 3.0 } else { 1.0 }
            })
            .collect();
        let (val, test) = scores.split_at(400);
        for &(name, params) in EQUIVARIANT {
            let base = run_stream(build(name, &scaled(params, 1.0), 0.1).as_mut(), val, test);
            prop_assert!(base.iter().all(|q| !q.is_nan()));
            let miss = |q: &[f64], s: &[f64]| -> Vec<bool> {
                s.iter().zip(q).map(|(&s, &q)| is_miss(s, q)).collect()
            };
            // A power of two scales every floating-point operation exactly: equality.
            let c = 2f64.powi(k);
            let (sv, st): (Vec<f64>, Vec<f64>) = (val.iter().map(|s| s * c).collect(), test.iter().map(|s| s * c).collect());
            let q = run_stream(build(name, &scaled(params, c), 0.1).as_mut(), &sv, &st);
            for (a, b) in base.iter().zip(&q) {
                prop_assert_eq!((a * c).to_bits(), b.to_bits(), "{} {}: c = {}", name, params, c);
            }
            prop_assert_eq!(miss(&base, test), miss(&q, &st));
            // Any other c: thresholds equal up to rounding, same errors. Not for saocp:
            // its coin-betting weights are clipped on the sign of w (w ≤ 0 → only
            // positive regret counts), so a rounding-level difference near w = 0 can
            // switch an expert on or off and the two runs part ways; the exact
            // power-of-two check above still holds for it.
            if name == "saocp" {
                continue;
            }
            let (sv, st): (Vec<f64>, Vec<f64>) = (val.iter().map(|s| s * other).collect(), test.iter().map(|s| s * other).collect());
            let q = run_stream(build(name, &scaled(params, other), 0.1).as_mut(), &sv, &st);
            prop_assert_eq!(miss(&base, test), miss(&q, &st), "{} {}: c = {}", name, params, other);
            for (a, b) in base.iter().zip(&q) {
                let want = a * other;
                prop_assert!(want == *b || ((want - b) / want).abs() < 1e-9, "{} {}: {} vs {}", name, params, want, b);
            }
        }
    }
}

/// Property 8, group-conditional coverage (issue 19, item 2): three groups of equal
/// share whose exponential scores have scales 1, 3 and 9, so that a marginal threshold
/// over-covers the first and under-covers the last. After 10^5 test steps (2000
/// validation steps) `mondrian` (one quantile tracker per group) and `mvp`
/// (multivalid, groups passed per step) bring every group within 0.02 of 1 − alpha;
/// the control shows that the marginal `quantile_tracker` on the same stream misses a
/// group by more than 0.1, so the check can fail. Returns the coverage per group.
fn group_coverage(name: &str, params: &str, seed: u64) -> Vec<f64> {
    use cuqds::contract::GroupStream;
    const SCALES: [f64; 3] = [1.0, 3.0, 9.0];
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut draw = |n: usize| -> (Vec<f64>, Vec<u32>) {
        (0..n)
            .map(|_| {
                let g = rng.random_range(0..3u32);
                let u: f64 = rng.random();
                (-(1.0 - u).ln() * SCALES[g as usize], g)
            })
            .unzip()
    };
    let (val, val_g) = draw(2000);
    let (test, test_g) = draw(100_000);
    let mut c = build(name, params, 0.1);
    let mut q = Vec::new();
    c.run_grouped(&val, GroupStream::new(&val_g, 1), &mut q);
    c.start_test();
    q.clear();
    c.run_grouped(&test, GroupStream::new(&test_g, 1), &mut q);
    let mut hits = [0usize; 3];
    let mut count = [0usize; 3];
    for ((&s, &q), &g) in test.iter().zip(&q).zip(&test_g) {
        count[g as usize] += 1;
        hits[g as usize] += !is_miss(s, q) as usize;
    }
    (0..3).map(|g| hits[g] as f64 / count[g] as f64).collect()
}

#[test]
fn p8_group_conditional_coverage() {
    for seed in [1u64, 2] {
        for (name, params) in [
            ("mondrian", "null"),
            (
                "mondrian",
                "{calibrator: {name: quantile_tracker, params: {step_window: exclusive}}}",
            ),
            ("mvp", "null"),
        ] {
            let cov = group_coverage(name, params, seed);
            eprintln!("{name} {params} (seed {seed}): per-group coverage {cov:.4?}");
            for (g, c) in cov.iter().enumerate() {
                assert!(
                    (c - 0.9).abs() <= 0.02,
                    "{name} {params} (seed {seed}): group {g} covers {c:.4} ({cov:?})"
                );
            }
        }
        // The control: the marginal rule ignores the groups.
        let cov = group_coverage("quantile_tracker", "null", seed);
        eprintln!("quantile_tracker (seed {seed}): per-group coverage {cov:.4?}");
        let worst = cov.iter().map(|c| (c - 0.9).abs()).fold(0.0, f64::max);
        assert!(worst > 0.1, "quantile_tracker (seed {seed}): {cov:?}");
    }
}
