//! The shared test suite every calibrator in the registry must pass.
use super::CALIBRATORS;
use cuqds_contract::{BuildCtx, PluginSpec};

fn build_all(alpha: f64) -> Vec<(&'static str, Box<dyn cuqds_contract::Calibrator>)> {
    let ctx = BuildCtx {
        path: "calibrator".into(),
        alpha,
        seed: 1,
        base_dir: std::path::Path::new("."),
    };
    CALIBRATORS
        .names()
        .map(|n| (n, CALIBRATORS.build(&PluginSpec::named(n), &ctx).expect(n)))
        .collect()
}

fn stream(n: usize, seed: u64) -> Vec<f64> {
    // A deterministic shifted stream: scale triples halfway.
    let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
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
    assert_eq!(build_all(0.1).len(), names.len());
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
