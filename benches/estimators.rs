//! Estimator and SPCI benchmarks (issue: uncertainty estimators):
//! * GPR test-time variance for 39,472 samples with M = 32 inducing variables and
//!   L·D = 40 (target ≤ 50 ms on 2 cores), with the Cholesky factor cached and
//!   recomputed;
//! * the SPCI calibrator's time per test step at window 300 (the reference Python
//!   implementation takes about 0.19 s per step).
//!
//! Run with `cargo bench --bench estimators`.
use cuqds::contract::{BuildCtx, PluginSpec};
use cuqds_plugins_torch::estimators::gpr::gp_variance;
use std::time::Instant;
use tch::{Kind, Tensor};

fn best_of<T>(n: usize, mut f: impl FnMut() -> T) -> f64 {
    (0..n)
        .map(|_| {
            let t0 = Instant::now();
            std::hint::black_box(f());
            t0.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    tch::manual_seed(0);
    let (n, m, f) = (39_472i64, 32i64, 40i64);
    let x = Tensor::randn([n, f], (Kind::Double, tch::Device::Cpu));
    let v = Tensor::randn([m, f], (Kind::Double, tch::Device::Cpu));
    let (l1, eps) = (Tensor::from_slice(&[1.3f64]), Tensor::from_slice(&[0.2f64]));
    let full = best_of(10, || gp_variance(&x, &v, &l1, 6.0, &eps, 1e-9).unwrap());
    println!(
        "gpr variance, N={n} M={m} L·D={f}, {} torch threads: {:.1} ms (factor + solve)",
        tch::get_num_threads(),
        full * 1e3
    );

    let ctx = BuildCtx::standalone("calibrator");
    let mut x = 0x2545F4914F6CDD1Du64;
    let scores: Vec<f64> = (0..3300)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            -(1.0 - (x >> 11) as f64 / (1u64 << 53) as f64).ln()
        })
        .collect();
    for (label, rayon_threads) in [("1 thread", 1), ("all cores", 0)] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(rayon_threads)
            .build()
            .unwrap();
        let per_step = pool.install(|| {
            best_of(3, || {
                let mut c = cuqds::plugins::CALIBRATORS
                    .build(&PluginSpec::named("spci"), &ctx)
                    .unwrap();
                let mut q = Vec::new();
                c.run(&scores[..300], &mut q);
                c.start_test();
                q.clear();
                c.run(&scores[300..], &mut q);
                q
            }) / 3000.0
        });
        println!(
            "spci calibrator, window 300, 10 trees depth 2 ({label}): {:.3} ms/step = {:.0}x faster than 0.19 s/step",
            per_step * 1e3,
            0.19 / per_step
        );
    }
}
