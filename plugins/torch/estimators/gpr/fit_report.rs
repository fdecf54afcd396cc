//! `gpr`'s fit report (`Estimator::fit_report`, written next to the training logs):
//! the trained parameters, the jitter the Cholesky factors needed, and how raw sigma
//! fits the validation residuals (z = e / sigma per coordinate: E z² = 1 and 68.3 %
//! of |z| ≤ 1 for a calibrated Gaussian sigma; box coverage at q = 1).
use super::f64s;
use super::kernel::GprKernel;
use cuqds_contract::{Sigmas, D};
use tch::{Kind, Tensor};

/// The kernel's part of the report: its parameters (means over variance groups), the
/// number of inducing variables and the training jitter.
pub fn kernel_report(k: &GprKernel) -> Vec<(String, f64)> {
    let mean = |t: Tensor| t.mean(Kind::Double).double_value(&[]);
    let mut r = vec![
        ("l1".to_string(), mean(k.l1())),
        ("l2".to_string(), mean(k.l2())),
        ("sigma_eps".to_string(), mean(k.eps())),
        ("inducing_points".to_string(), k.inducing.size()[0] as f64),
        ("jitter_train".to_string(), k.jitter.get()),
    ];
    if let Some(l3) = k.l3() {
        r.push(("l3".to_string(), mean(l3)));
    }
    if let Some(w) = &k.noise_w {
        let w = f64s(w);
        r.push(("noise_w_speed".to_string(), w[0]));
        r.push(("noise_w_roughness".to_string(), w[1]));
    }
    r
}

/// Raw sigma against the validation residuals `res` `[n, J, 2]` flat: E z², the share
/// of coordinates with |z| ≤ 1, and the share of samples with every |z| ≤ 1.
pub fn validation_report(sigma: &Sigmas, res: &[f64], pred_len: usize) -> Vec<(String, f64)> {
    let jd = pred_len * D;
    let (mut z2, mut inside, mut boxed, mut n) = (0.0, 0usize, 0usize, 0usize);
    for (i, e) in res.chunks_exact(jd).enumerate() {
        let s = sigma.of(i);
        let mut all = true;
        for (c, v) in e.iter().enumerate() {
            let sd = if s.len() == 1 { s[0] } else { s[c / D] };
            let z = v / sd;
            z2 += z * z;
            inside += usize::from(z.abs() <= 1.0);
            all &= z.abs() <= 1.0;
        }
        boxed += usize::from(all);
        n += 1;
    }
    let coords = res.len().max(1) as f64;
    vec![
        ("val_z2_mean".to_string(), z2 / coords),
        ("val_cover_1sigma".to_string(), inside as f64 / coords),
        ("val_box_cover_q1".to_string(), boxed as f64 / n as f64),
    ]
}
