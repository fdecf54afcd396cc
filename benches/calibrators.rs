//! Calibrator throughput on a 10-million-step score stream (issue: foundation).
//! Run with `cargo bench --bench calibrators`; prints steps per second per calibrator
//! (every registered one with its defaults, then the options in `OPTIONS`), the median
//! of `CUQDS_BENCH_RUNS` runs (default 5). The machine may be shared: report what else
//! ran. The group-conditional calibrators (`GROUPED`) also run with groups: two
//! overlapping groupings per step (5 and 3 groups, as speed and heading bins), fed
//! through `run_grouped` as the pipeline does.
use cuqds::contract::{BuildCtx, GroupStream, PluginSpec};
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

/// Calibrators that read groups: benched again with two groupings per step.
const GROUPED: &[(&str, &str)] = &[
    ("mondrian", "null"),
    ("mondrian", "{calibrator: dtaci}"),
    ("mvp", "null"),
    ("mvp", "{n_buckets: 200}"),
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
        bench(&label, &spec, &ctx, val, &scores, None, runs);
    }
    // Group ids of step t: (t·7 mod 5, 5 + t·3 mod 3 shuffled by the score's bits).
    let ids: Vec<u32> = scores
        .iter()
        .enumerate()
        .flat_map(|(t, s)| {
            let h = s.to_bits() >> 20;
            [(h % 5) as u32, 5 + ((h / 5 + t as u64) % 3) as u32]
        })
        .collect();
    for &(n, p) in GROUPED {
        let spec = PluginSpec {
            name: n.into(),
            params: serde_yaml::from_str(p).expect("bench options are YAML"),
        };
        let label = format!("{n} {p} + 2 groupings");
        bench(&label, &spec, &ctx, val, &scores, Some(&ids), runs);
    }
    reference_side_by_side(&scores, &ctx);
}

/// ECI and NExCP against their reference Python loops (`calibrators_reference.py`),
/// timed in this run on the same scores (the first `CUQDS_BENCH_REF_STEPS`, default
/// 2·10^5, as one stream). Needs `CUQDS_ECI_REPO` (creator-xi/Error-quantified-
/// Conformal-Inference) and `CUQDS_ONLINE_CONFORMAL_REPO` (salesforce/online_conformal)
/// checkouts and a Python with numpy (`CUQDS_BENCH_PYTHON`, default `python3`).
fn reference_side_by_side(scores: &[f64], ctx: &BuildCtx) {
    let env = |k: &str| std::env::var(k).ok();
    let (Some(eci_repo), Some(oc_repo)) =
        (env("CUQDS_ECI_REPO"), env("CUQDS_ONLINE_CONFORMAL_REPO"))
    else {
        println!("reference loops: skipped (set CUQDS_ECI_REPO and CUQDS_ONLINE_CONFORMAL_REPO)");
        return;
    };
    let n: usize = env("CUQDS_BENCH_REF_STEPS")
        .and_then(|s| s.parse().ok())
        .unwrap_or(200_000);
    let stream = &scores[..n.min(scores.len())];
    let dir = std::env::temp_dir().join(format!("cuqds-bench-ref-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let bytes: Vec<u8> = stream.iter().flat_map(|s| s.to_le_bytes()).collect();
    std::fs::write(dir.join("scores.f64"), bytes).expect("write the stream");
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/benches/calibrators_reference.py"
    );
    let python = env("CUQDS_BENCH_PYTHON").unwrap_or_else(|| "python3".into());
    let out = std::process::Command::new(&python)
        .args([
            script,
            &dir.join("scores.f64").to_string_lossy(),
            &dir.to_string_lossy(),
        ])
        .args([&eci_repo, &oc_repo])
        .output();
    let out = match out {
        Ok(o) if o.status.success() => String::from_utf8_lossy(&o.stdout).into_owned(),
        Ok(o) => {
            println!(
                "reference loops: failed: {}",
                String::from_utf8_lossy(&o.stderr)
            );
            return;
        }
        Err(e) => return println!("reference loops: cannot run {python}: {e}"),
    };
    println!("\nside by side (one stream, no validation):");
    for line in out.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        let [name, steps, secs] = f[..] else { continue };
        let (steps, secs): (usize, f64) = (steps.parse().unwrap(), secs.parse().unwrap());
        let mut c = CALIBRATORS
            .build(&PluginSpec::named(name), ctx)
            .expect(name);
        let mut q = Vec::with_capacity(stream.len());
        c.start_test();
        let t0 = Instant::now();
        c.run(stream, &mut q);
        let ours = t0.elapsed().as_secs_f64() / stream.len() as f64;
        let raw = std::fs::read(dir.join(format!("{name}.f64"))).expect("reference output");
        let reference: Vec<f64> = raw
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
            .collect();
        let equal = reference
            .iter()
            .zip(&q)
            .filter(|(a, b)| a.to_bits() == b.to_bits())
            .count();
        let worst = reference
            .iter()
            .zip(&q)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        let theirs = secs / steps as f64;
        println!(
            "{name:<8} ours {:>10.1} ns/step ({} steps)  reference {:>10.1} ns/step ({steps} steps)  {:>8.0}x  thresholds bit-equal {equal}/{steps}, max |diff| {worst:.2e}",
            ours * 1e9,
            stream.len(),
            theirs * 1e9,
            theirs / ours
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Median test-pass time of one calibrator (validation on `val` first); with `ids`,
/// two groups per step through `run_grouped`.
fn bench(
    label: &str,
    spec: &PluginSpec,
    ctx: &BuildCtx,
    val: &[f64],
    scores: &[f64],
    ids: Option<&[u32]>,
    runs: usize,
) {
    let build = || CALIBRATORS.build(spec, ctx).expect(label);
    let k = if ids.is_some() { 2 } else { 0 };
    let groups = |from: usize, len: usize| match ids {
        Some(ids) => GroupStream::new(&ids[from * k..(from + len) * k], k),
        None => GroupStream::NONE,
    };
    let pass = |c: &mut dyn cuqds::contract::Calibrator, s: &[f64], g, q: &mut Vec<f64>| {
        if ids.is_some() {
            c.run_grouped(s, g, q)
        } else {
            c.run(s, q)
        }
    };
    // The validation stream is the first 10^4 scores, the test stream starts there too
    // (as before), so its groups are the same ids.
    let timed = |n: usize, q: &mut Vec<f64>| -> f64 {
        let mut c = build();
        q.clear();
        pass(c.as_mut(), val, groups(0, val.len()), q);
        c.start_test();
        q.clear();
        let t0 = Instant::now();
        pass(c.as_mut(), &scores[..n], groups(0, n), q);
        t0.elapsed().as_secs_f64()
    };
    let mut q = Vec::new();
    // Slow calibrators (e.g. spci) run on a prefix sized to take about a second.
    let probe = timed(1000, &mut q) / 1000.0;
    let n = scores
        .len()
        .min(((1.0 / probe.max(1e-12)) as usize).max(1000));
    let mut times: Vec<f64> = (0..runs.max(1))
        .map(|_| {
            let t = timed(n, &mut q);
            std::hint::black_box(&q);
            t
        })
        .collect();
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
