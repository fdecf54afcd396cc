//! Calibrator throughput on a 10-million-step score stream (issue: foundation).
//! Run with `cargo bench --bench calibrators`; prints steps per second per calibrator
//! (every registered one with its defaults, then the options in `OPTIONS`), the median
//! of `CUQDS_BENCH_RUNS` runs (default 5). The machine may be shared: report what else
//! ran.
use cuqds::contract::{BuildCtx, PluginSpec};
use cuqds::plugins::CALIBRATORS;
use std::time::Instant;

/// Non-default options whose cost differs from the defaults'.
const OPTIONS: &[(&str, &str)] = &[
    ("sf_ogd", "{convention: reference}"),
    ("saocp", "{convention: reference}"),
    ("dtaci", "{convention: reference}"),
    ("dtaci", "{space: radius}"),
    ("eci", "{variant: cutoff}"),
    ("eci", "{variant: integral}"),
];

fn main() {
    let n: usize = std::env::var("CUQDS_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10_000_000);
    // Exponential scores with a threefold scale jump halfway (a shifted stream).
    let mut x = 0x2545F4914F6CDD1Du64;
    let scores: Vec<f64> = (0..n)
        .map(|i| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let u = (x >> 11) as f64 / (1u64 << 53) as f64;
            (if i > n / 2 { 3.0 } else { 1.0 }) * -(1.0 - u).ln()
        })
        .collect();
    let val = &scores[..10_000];
    let ctx = BuildCtx::standalone("calibrator");
    println!(
        "{:<34} {:>12} {:>14} {:>12}",
        "calibrator", "steps", "steps/s", "ns/step"
    );
    let runs: usize = std::env::var("CUQDS_BENCH_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let specs = CALIBRATORS
        .names()
        .map(|n| (n.to_string(), PluginSpec::named(n)))
        .chain(OPTIONS.iter().map(|&(n, p)| {
            let spec = PluginSpec {
                name: n.into(),
                params: serde_yaml::from_str(p).expect("bench options are YAML"),
            };
            (format!("{n} {p}"), spec)
        }));
    for (label, spec) in specs {
        let build = || CALIBRATORS.build(&spec, &ctx).expect(&label);
        // Slow calibrators (e.g. spci) run on a prefix sized to take about a second.
        let probe = {
            let mut c = build();
            let mut q = Vec::new();
            c.run(val, &mut q);
            c.start_test();
            q.clear();
            let t0 = Instant::now();
            c.run(&scores[..1000], &mut q);
            t0.elapsed().as_secs_f64() / 1000.0
        };
        let n = n.min(((1.0 / probe.max(1e-12)) as usize).max(1000));
        let scores = &scores[..n];
        let mut times = Vec::with_capacity(runs);
        let mut q = Vec::with_capacity(n);
        for _ in 0..runs.max(1) {
            let mut c = build();
            q.clear();
            c.run(val, &mut q);
            c.start_test();
            q.clear();
            let t0 = Instant::now();
            c.run(scores, &mut q);
            times.push(t0.elapsed().as_secs_f64());
            std::hint::black_box(&q);
        }
        times.sort_by(f64::total_cmp);
        let median = times[times.len() / 2];
        println!(
            "{:<34} {:>12} {:>14.3e} {:>12.2}",
            label,
            n,
            n as f64 / median,
            median * 1e9 / n as f64
        );
    }
}
