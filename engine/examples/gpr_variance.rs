//! The GPR-variance leg of the GPU check (`scripts/gpu-bundle.sh`, docs/models.md
//! "The GPU check"): `gpr`'s test-time variance (`gp_variance`: Cholesky factor of the
//! inducing-point system, then the solve for every test sample) at paper scale,
//! N = 39,472 test samples, M = 32 inducing variables, L·D = 40 features, f64 — the
//! size of `benches/estimators.rs`, here on the CPU and, with `--device cuda`, on the
//! GPU for the same inputs (drawn on the CPU, then copied), so that the two can be
//! compared: the CUDA leg also reports the largest relative difference to the CPU's
//! variances.
//!
//! Usage: `gpr_variance [--device cpu|cuda] [--repeat R]`; prints one JSON object
//! (`cpu_ms`, and with cuda `cuda_ms` and `max_rel_diff`; best of R timings, after one
//! untimed call that pays for the device's start-up and its libraries' first load).
//! Exit status 1 on an error (no GPU for `--device cuda`, a failed factorisation).
use cuqds_plugins_torch::estimators::gpr::gp_variance;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

type Res<T> = Result<T, Box<dyn std::error::Error>>;

const N: i64 = 39_472;
const M: i64 = 32;
const FEATURES: i64 = 40;

/// x `[N, F]`, inducing `[M, F]`, l1, eps: the bench's inputs.
fn inputs() -> [Tensor; 4] {
    tch::manual_seed(0);
    let cpu = (Kind::Double, Device::Cpu);
    [
        Tensor::randn([N, FEATURES], cpu),
        Tensor::randn([M, FEATURES], cpu),
        Tensor::from_slice(&[1.3f64]),
        Tensor::from_slice(&[0.2f64]),
    ]
}

fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// Best-of-`repeat` milliseconds of one variance computation on `device`, and its result
/// (on the CPU).
fn time_on(device: Device, x: &[Tensor; 4], repeat: usize) -> Res<(f64, Tensor)> {
    let [x, v, l1, eps] = x.each_ref().map(|t| t.to_device(device));
    let run = || gp_variance(&x, &v, &l1, 6.0, &eps, 1e-9);
    let out = run()?;
    sync(device);
    let mut best = f64::INFINITY;
    for _ in 0..repeat {
        let t0 = Instant::now();
        drop(std::hint::black_box(run()?));
        sync(device);
        best = best.min(t0.elapsed().as_secs_f64() * 1e3);
    }
    Ok((best, out.to_device(Device::Cpu)))
}

fn parse() -> Res<(bool, usize)> {
    let (mut cuda, mut repeat) = (false, 10usize);
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match (a.as_str(), args.next()) {
            ("--device", Some(d)) if d == "cpu" || d == "cuda" => cuda = d == "cuda",
            ("--repeat", Some(r)) => {
                repeat = r.parse().map_err(|e| format!("--repeat {r}: {e}"))?
            }
            _ => {
                return Err(format!(
                    "usage: gpr_variance [--device cpu|cuda] [--repeat R] (got `{a}`)"
                )
                .into())
            }
        }
    }
    Ok((cuda, repeat.max(1)))
}

fn main() -> Res<()> {
    let (cuda, repeat) = parse()?;
    let x = inputs();
    let (cpu_ms, cpu_var) = time_on(Device::Cpu, &x, repeat)?;
    let mut out = serde_json::json!({
        "n": N, "m": M, "features": FEATURES, "repeat": repeat,
        "torch_threads": tch::get_num_threads(),
        "cpu_ms": cpu_ms,
        "mean_variance": cpu_var.mean(Kind::Double).double_value(&[]),
    });
    if cuda {
        if !tch::Cuda::is_available() {
            return Err("--device cuda: libtorch reports no CUDA device".into());
        }
        let (cuda_ms, cuda_var) = time_on(Device::Cuda(0), &x, repeat)?;
        let rel = ((&cuda_var - &cpu_var).abs() / cpu_var.abs().clamp_min(1e-300))
            .max()
            .double_value(&[]);
        out["cuda_ms"] = cuda_ms.into();
        out["max_rel_diff"] = rel.into();
    }
    println!("{out}");
    Ok(())
}
