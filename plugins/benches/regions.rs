//! Region scoring and area throughput (issue 18 target: score + area for K = 6, J = 30
//! within 2 µs per stream step and family). Run with
//! `cargo bench -p cuqds-plugins --bench regions`; prints ns per stream step (one
//! sample: its score and its J areas) and per future step, single-threaded.
use cuqds_contract::{BuildCtx, PluginSpec, Predictions, Sigmas, StreamView, Trajectories};
use cuqds_plugins::REGIONS;
use std::time::Instant;

const K: usize = 6;
const J: usize = 30;
const L: usize = 20;

/// A xorshift stream of uniforms in [0, 1).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let (u, v) = (self.next().max(1e-300), self.next());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// Agents at 10 Hz with a heading and a speed, six modes fanning out (they overlap at
/// the first steps and separate later, as real multimodal predictions do), and a truth
/// whose error grows with the step.
fn stream(n: usize, seed: u64) -> (Trajectories, Predictions, Sigmas) {
    let mut rng = Rng(seed | 1);
    let mut data = Trajectories::new(L, J, 0.1);
    data.scene_names = vec!["bench".into()];
    let mut preds = Predictions {
        modes_per_sample: K,
        pred_len: J,
        ..Default::default()
    };
    let mut sigma = Sigmas {
        per_sample: 1,
        values: Vec::new(),
    };
    for i in 0..n {
        let (theta, speed) = (rng.next() * std::f64::consts::TAU, 0.5 + 10.0 * rng.next());
        let (c, s) = (theta.cos(), theta.sin());
        data.ids.push(i as u64);
        data.scene.push(0);
        data.timestamp.push(i as f64);
        for l in 0..L {
            let back = (L - 1 - l) as f64 * speed * 0.1;
            data.history.extend([-back * c, -back * s]);
        }
        for k in 0..K {
            let turn = (k as f64 - 2.5) * 0.15;
            for j in 0..J {
                let a = theta + turn * (j + 1) as f64 / J as f64;
                let reach = (j + 1) as f64 * speed * 0.1;
                preds.modes.extend([reach * a.cos(), reach * a.sin()]);
            }
        }
        preds
            .probs
            .extend((0..K).map(|k| if k == 0 { 1.0 } else { rng.next() }));
        for j in 0..J {
            let spread = 0.05 * (j + 1) as f64;
            let (m, e) = (&preds.modes[(i * K) * J * 2..], spread);
            data.future.extend([
                m[2 * j] + e * rng.normal(),
                m[2 * j + 1] + 0.5 * e * rng.normal(),
            ]);
        }
        sigma.values.push(0.5 + rng.next());
    }
    (data, preds, sigma)
}

/// CPU time of this thread in seconds (Linux schedstat; wall time elsewhere): the
/// machines this runs on are often shared, and wall time then counts the neighbours.
fn cpu_now(t0: Instant) -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map(|ns| ns * 1e-9)
        .unwrap_or_else(|| t0.elapsed().as_secs_f64())
}

/// CPU seconds per call of `f`: the best of three windows of at least 0.3 s each
/// (schedstat advances at scheduler ticks, so short windows would read 0).
fn best_of_3(mut f: impl FnMut()) -> f64 {
    let t0 = Instant::now();
    (0..3)
        .map(|_| {
            let (a, mut calls) = (cpu_now(t0), 0u32);
            while cpu_now(t0) - a < 0.3 {
                f();
                calls += 1;
            }
            (cpu_now(t0) - a) / calls as f64
        })
        .fold(f64::INFINITY, f64::min)
}

/// Every registered region with its defaults, and `modes` with ellipses.
fn configs() -> Vec<(String, PluginSpec)> {
    let mut configs: Vec<(String, PluginSpec)> = REGIONS
        .names()
        .map(|name| (name.to_string(), PluginSpec::named(name)))
        .collect();
    configs.push((
        "modes {shape: ellipse}".into(),
        PluginSpec {
            name: "modes".into(),
            params: serde_yaml::from_str("{shape: ellipse}").unwrap(),
        },
    ));
    configs
}

fn main() {
    let n: usize = std::env::var("CUQDS_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20_000);
    let (vd, vp, vs) = stream(5_000, 7);
    let (td, tp, ts) = stream(n, 8);
    let val = StreamView {
        data: &vd,
        preds: &vp,
        sigma: &vs,
    };
    let test = StreamView {
        data: &td,
        preds: &tp,
        sigma: &ts,
    };
    let ctx = BuildCtx::standalone("region");
    let configs = configs();
    println!(
        "K = {K}, J = {J}, {n} stream steps, single-threaded, best of 3 windows of thread CPU time"
    );
    // Baseline on the same machine and data: the old `score: box` on the top modes.
    let old = cuqds_plugins::SCORES
        .build(&PluginSpec::named("box"), &BuildCtx::standalone("score"))
        .expect("builds");
    let base = best_of_3(|| {
        let mut sum = 0.0;
        for i in 0..test.len() {
            let s = test.sample(i);
            sum += old.score(s.top_mode(), test.truth(i), s.sigma);
        }
        std::hint::black_box(sum);
    });
    println!(
        "baseline: old score box {:.0} ns/step",
        base * 1e9 / n as f64
    );
    union_alone();
    println!(
        "{:<24} {:>10} {:>12} {:>12} {:>14} {:>16}",
        "region", "fit ms", "score ns", "area ns", "total ns/step", "ns/future step"
    );
    for (label, spec) in configs {
        let mut r = REGIONS.build(&spec, &ctx).expect("builds");
        let t0 = Instant::now();
        r.fit(&val).expect("fits");
        let fit_ms = t0.elapsed().as_secs_f64() * 1e3;
        let mut area = vec![0.0; J];
        let best_s = best_of_3(|| {
            let mut sum = 0.0;
            for i in 0..test.len() {
                sum += r.score(&test.sample(i), test.truth(i));
            }
            std::hint::black_box(sum);
        });
        let best_a = best_of_3(|| {
            for i in 0..test.len() {
                r.area(&test.sample(i), 1.5, &mut area);
                std::hint::black_box(&area);
            }
        });
        let (s, a) = (best_s * 1e9 / n as f64, best_a * 1e9 / n as f64);
        println!(
            "{:<24} {:>10.1} {:>12.0} {:>12.0} {:>14.0} {:>16.1}",
            label,
            fit_ms,
            s,
            a,
            s + a,
            (s + a) / J as f64
        );
    }
}

/// The union area alone, on six equal discs at the spacings of a mode fan (every pair
/// overlapping, the worst case) and on six disjoint ones.
fn union_alone() {
    use cuqds_plugins::regions::union::{union_area, UnionScratch};
    let fan: Vec<[f64; 2]> = (0..6)
        .map(|k| {
            let a = (k as f64 - 2.5) * 0.15;
            [10.0 * a.cos(), 10.0 * a.sin()]
        })
        .collect();
    let apart: Vec<[f64; 2]> = (0..6).map(|k| [5.0 * k as f64, 0.0]).collect();
    let mut scratch = UnionScratch::default();
    for (name, c, r) in [("overlapping fan", &fan, 2.0), ("disjoint", &apart, 1.0)] {
        let t = best_of_3(|| {
            let mut sum = 0.0;
            for i in 0..1000 {
                sum += union_area(c, r + 1e-6 * i as f64, &mut scratch);
            }
            std::hint::black_box(sum);
        });
        println!("union of 6 discs, {name}: {:.0} ns", t * 1e9 / 1000.0);
    }
}
