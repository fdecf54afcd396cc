//! `gpr`'s kernel and noise model (module docs of [`super`]):
//! k(x, x') = l1² exp(−‖x_a − x'_a‖²/(2 l2²) − ‖s − s'‖²/(2 l3²)) (the scale part only
//! with `scale_features`), l1, l2, l3 and sigma_eps kept positive as softplus(raw) +
//! floor; the noise sigma_eps² or, with `noise: scale`, sigma_eps² · exp(w · s(x)).
//!
//! The posterior variance sigma² = k(x,x) − K_xM [K_MM + sigma_eps² I]⁻¹ K_Mx has one
//! path, [`GprKernel::variance`], with the gradient as a flag: in training a fresh
//! differentiable f64 Cholesky factor (with the jitter a fixed-parameter factor
//! needed), at test time the same factor without gradient, cached until the
//! parameters change. Clamped at max(`variance_floor`, `relative_floor`·l1²).
use super::f64s;
use super::params::{Noise, Reduction, Resolved, Variant};
use cuqds_contract::{PluginError, PluginResult, D};
use std::cell::{Cell, RefCell};
use tch::{nn, Kind, Tensor};

/// softplus⁻¹(v − floor): the raw value whose positive transform is v.
fn inv_positive(v: f64, floor: f64) -> f64 {
    let y = (v - floor).max(1e-12);
    // log(exp(y) − 1), stable for large y.
    if y > 30.0 {
        y
    } else {
        y.exp_m1().ln()
    }
}

/// Squared distances `[N, M]` between rows of x `[N, F]` and v `[M, F]` (f64, ≥ 0).
fn sq_dist(x: &Tensor, v: &Tensor) -> Tensor {
    let xx = x.square().sum_dim_intlist(1, true, Kind::Double);
    let vv = v
        .square()
        .sum_dim_intlist(1, true, Kind::Double)
        .transpose(0, 1);
    (xx + vv - x.matmul(&v.transpose(0, 1)) * 2.0).clamp_min(0.0)
}

/// Lower Cholesky factor of the SPD batch `a` `[P, M, M]` and the jitter it needed:
/// growing jitter on failure (1e-10 up to 1e-2 of the mean diagonal).
pub fn robust_cholesky(a: &Tensor) -> PluginResult<(Tensor, f64)> {
    let m = a.size()[a.dim() - 1];
    let eye = Tensor::eye(m, (Kind::Double, a.device()));
    let scale = a
        .diagonal(0, -2, -1)
        .mean(Kind::Double)
        .double_value(&[])
        .abs()
        .max(1e-300);
    let mut jitter = 0.0;
    loop {
        let (l, info) = (a + &eye * jitter).linalg_cholesky_ex(false, false);
        let ok = info.abs().sum(Kind::Int64).int64_value(&[]) == 0
            && l.isfinite().all().int64_value(&[]) == 1;
        if ok {
            return Ok((l, jitter));
        }
        jitter = if jitter == 0.0 {
            1e-10 * scale
        } else {
            jitter * 10.0
        };
        if jitter > 1e-2 * scale {
            return Err(PluginError::runtime(
                "gpr: K_MM + sigma_eps² I is not positive definite even with jitter 1e-2·mean(diag)",
            ));
        }
    }
}

/// The lengthscales: l2 of the history part and, with scale features, l3 of the last
/// 2 columns (`[1]` f64 tensors, with gradient when they come from the kernel).
pub(super) struct Lengths {
    l2: Tensor,
    l3: Option<Tensor>,
}

impl Lengths {
    fn fixed(l2: f64, l3: Option<f64>) -> Self {
        let t = |v: f64| Tensor::from_slice(&[v]);
        Lengths {
            l2: t(l2),
            l3: l3.map(t),
        }
    }
}

/// log r(x, v) = −‖x_a − v_a‖²/(2 l2²) (− ‖x_s − v_s‖²/(2 l3²) with scale features),
/// `[N, M]`: the kernel's exponent, for training (gradient) and test alike.
pub(super) fn log_r(x: &Tensor, v: &Tensor, len: &Lengths) -> Tensor {
    let l2 = len.l2.to_device(x.device());
    match &len.l3 {
        None => sq_dist(x, v) / (l2.square() * -2.0),
        Some(l3) => {
            let (xa, xs) = split_scale(x);
            let (va, vs) = split_scale(v);
            sq_dist(&xa, &va) / (l2.square() * -2.0)
                + sq_dist(&xs, &vs) / (l3.to_device(x.device()).square() * -2.0)
        }
    }
}

/// (history part, scale part) of inputs with scale features (the last 2 columns).
fn split_scale(x: &Tensor) -> (Tensor, Tensor) {
    let f = x.size()[1];
    (x.narrow(1, 0, f - 2), x.narrow(1, f - 2, 2))
}

/// The identity `[1, M, M]` of the inducing variables `v` `[M, F]`.
fn eye(v: &Tensor) -> Tensor {
    Tensor::eye(v.size()[0], (Kind::Double, v.device())).unsqueeze(0)
}

/// The GP posterior variance `[P, N]`, unclamped and without noise, for l1 and eps
/// `[P]` (one per variance group) and the lengthscales `len` (a fresh node per use, as
/// the kernel's are). `factor` gets a builder of K_MM + eps² I = l1² R + eps² I,
/// R = exp(log r(v_i, v_j)), and returns its Cholesky factor. The one path of training
/// (with gradient) and test; l1² enters K_MM and K_Mx through one node, because the
/// gradient's summation order, and so the trained values bit for bit, follow the
/// graph's shape.
fn posterior(
    x: &Tensor,
    v: &Tensor,
    l1: &Tensor,
    eps: &Tensor,
    len: &dyn Fn() -> Lengths,
    factor: impl FnOnce(&dyn Fn() -> Tensor) -> PluginResult<Tensor>,
) -> PluginResult<Tensor> {
    let l1sq = l1.square().view([-1, 1, 1]); // [P, 1, 1]
    let eye = eye(v);
    let kmm =
        || log_r(v, v, &len()).exp().unsqueeze(0) * &l1sq + &eye * eps.square().view([-1, 1, 1]);
    let chol = factor(&kmm)?;
    let k_mx = log_r(x, v, &len()).exp().transpose(0, 1).unsqueeze(0) * &l1sq; // [P, M, N]
    let w = chol.linalg_solve_triangular(&k_mx, false, true, false); // L w = K_Mx
    Ok(l1.square().view([-1, 1]) - w.square().sum_dim_intlist(1, false, Kind::Double))
}

/// GP posterior variance `[N, P]` (module docs), for explicit parameters and an
/// absolute floor: the kernel's computation, for the property tests and the
/// benchmark.
pub fn gp_variance(
    x: &Tensor,
    v: &Tensor,
    l1: &Tensor,
    l2: f64,
    eps: &Tensor,
    floor: f64,
) -> PluginResult<Tensor> {
    let _g = tch::no_grad_guard();
    let len = || Lengths::fixed(l2, None);
    let var = posterior(x, v, l1, eps, &len, |a| Ok(robust_cholesky(&a())?.0))?;
    Ok(var.clamp_min(floor).transpose(0, 1).contiguous())
}

/// The factor of the current parameters: their values, the factor and its jitter.
type Factor = (Vec<f64>, Tensor, f64);

/// The learnable kernel, its noise model and its inducing variables.
pub struct GprKernel {
    pub(super) raw_l1: Tensor,
    pub(super) raw_l2: Tensor,
    pub(super) raw_eps: Tensor,
    /// The scale features' lengthscale (only with `scale_features`).
    pub(super) raw_l3: Option<Tensor>,
    /// w of the heteroscedastic noise (only with `noise: scale`).
    pub(super) noise_w: Option<Tensor>,
    pub inducing: Tensor,
    floor: f64,
    pub(super) variant: Variant,
    pub(super) reduction: Reduction,
    /// Lower clamp of the variance: absolute and relative to l1².
    var_floor: f64,
    relative_floor: f64,
    /// sigma_eps² (or the heteroscedastic noise) is part of the variance.
    predictive_noise: bool,
    /// The jitter the last differentiable Cholesky factor needed (consistent L2).
    pub(super) jitter: Cell<f64>,
    /// The test-time factor, until the parameters change.
    cache: RefCell<Option<Factor>>,
}

impl GprKernel {
    /// The kernel at its data-driven initial values (`init_scales`, `initial_lengths`)
    /// for training inputs `x` `[n, F]` and their residuals `res` `[n, J, 2]` flat,
    /// its variables in `vs` (converted to f64).
    pub fn initialise(
        vs: &mut nn::VarStore,
        x: &Tensor,
        inducing: Tensor,
        res: &[f64],
        j: usize,
        r: &Resolved,
    ) -> GprKernel {
        let inducing = inducing.to_device(x.device());
        let len = initial_lengths(x, r.scale_features);
        let r_mean = log_r(x, &inducing, &len)
            .exp()
            .mean(Kind::Double)
            .double_value(&[])
            .max(1e-6);
        let (l1_init, eps_init) = init_scales(res, j, r, r_mean);
        let floor = r.param_floor;
        let raw = |t: &Tensor| vec![inv_positive(t.double_value(&[0]), floor)];
        let root = vs.root();
        let var = |name: &str, vals: Vec<f64>| root.var_copy(name, &Tensor::from_slice(&vals));
        let raw_l1 = var("raw_l1", l1_init);
        let raw_l2 = var("raw_l2", raw(&len.l2));
        let raw_eps = var("raw_eps", eps_init);
        let raw_l3 = len.l3.as_ref().map(|l3| var("raw_l3", raw(l3)));
        // w = 0: the noise starts homoscedastic.
        let noise_w =
            (r.noise == Noise::Scale && r.scale_features).then(|| var("noise_w", vec![0.0, 0.0]));
        // Variables are created as f32; the kernel works in f64 (converted in place, so
        // the handles above stay valid).
        vs.double();
        GprKernel {
            raw_l1,
            raw_l2,
            raw_eps,
            raw_l3,
            noise_w,
            inducing: inducing.to_device(vs.device()),
            floor,
            variant: r.variant,
            reduction: r.l2_reduction,
            var_floor: r.variance_floor,
            relative_floor: r.relative_floor,
            predictive_noise: r.predictive_noise,
            jitter: Cell::new(0.0),
            cache: RefCell::new(None),
        }
    }

    pub fn l1(&self) -> Tensor {
        self.raw_l1.softplus() + self.floor
    }
    pub fn l2(&self) -> Tensor {
        self.raw_l2.softplus() + self.floor
    }
    pub fn eps(&self) -> Tensor {
        self.raw_eps.softplus() + self.floor
    }
    pub fn l3(&self) -> Option<Tensor> {
        self.raw_l3.as_ref().map(|r| r.softplus() + self.floor)
    }

    /// The noise variance `[B, P]` at inputs `x`: sigma_eps² or sigma_eps² exp(w · s).
    pub fn noise(&self, x: &Tensor) -> Tensor {
        let e2 = self.eps().square().unsqueeze(0);
        match &self.noise_w {
            None => e2,
            Some(w) => e2 * split_scale(x).1.matmul(w).exp().unsqueeze(1),
        }
    }

    pub(super) fn lengths(&self) -> Lengths {
        Lengths {
            l2: self.l2(),
            l3: self.l3(),
        }
    }

    /// The variance floor `[1, P]`, or the absolute floor alone.
    fn clamp(&self, var: Tensor, l1: &Tensor) -> Tensor {
        if self.relative_floor > 0.0 {
            let f = (l1.square() * self.relative_floor)
                .clamp_min(self.var_floor)
                .unsqueeze(0);
            var.maximum(&f)
        } else {
            var.clamp_min(self.var_floor)
        }
    }

    /// The predictive variance `[N, P]` at inputs `x`: sigma²(x), clamped, + the noise
    /// with `predictive_noise`. With `grad` it is differentiable in l1, l2, l3,
    /// sigma_eps and w (`variant: consistent`'s training variance, through a fresh
    /// factor); without, it uses the cached factor (test time).
    pub fn variance(&self, x: &Tensor, grad: bool) -> PluginResult<Tensor> {
        let _g = (!grad).then(tch::no_grad_guard);
        let (l1, eps) = (self.l1(), self.eps());
        let var = posterior(x, &self.inducing, &l1, &eps, &|| self.lengths(), |kmm| {
            if !grad {
                return self.cached_factor(kmm);
            }
            let a = kmm();
            // The jitter the fixed-parameter factor needs, then the same factor with grad.
            let (_, jitter) = tch::no_grad(|| robust_cholesky(&a.detach()))?;
            self.jitter.set(jitter);
            Ok((a + eye(&self.inducing) * jitter).linalg_cholesky(false))
        })?;
        let var = self.clamp(var.transpose(0, 1), &l1);
        Ok(if self.predictive_noise {
            var + self.noise(x)
        } else {
            var
        })
    }

    /// The test-time factor of K_MM + sigma_eps² I (`kmm` builds it), computed again
    /// only when the parameters have changed.
    fn cached_factor(&self, kmm: &dyn Fn() -> Tensor) -> PluginResult<Tensor> {
        let now = self.values();
        let fresh = self
            .cache
            .borrow()
            .as_ref()
            .filter(|(vals, _, _)| *vals == now)
            .map(|(_, chol, _)| chol.shallow_clone());
        if let Some(chol) = fresh {
            return Ok(chol);
        }
        let (chol, jitter) = robust_cholesky(&kmm())?;
        self.cache
            .replace(Some((now, chol.shallow_clone(), jitter)));
        Ok(chol)
    }

    /// The jitter of the cached test-time factor, if one was computed.
    pub fn test_jitter(&self) -> Option<f64> {
        self.cache.borrow().as_ref().map(|c| c.2)
    }

    /// Drop the test-time factor (the parameters were trained or loaded).
    pub fn invalidate(&self) {
        self.cache.replace(None);
    }

    /// Every raw parameter value, in a fixed order.
    pub fn values(&self) -> Vec<f64> {
        let mut v = f64s(&self.raw_l1);
        v.extend(f64s(&self.raw_l2));
        v.extend(f64s(&self.raw_eps));
        for r in self.raw_l3.iter().chain(&self.noise_w) {
            v.extend(f64s(r));
        }
        v
    }
}

/// Initial l2 (and l3): the median distance between inputs over fixed pseudo-random
/// pairs, per part of the input.
fn initial_lengths(x: &Tensor, scale_features: bool) -> Lengths {
    let n = x.size()[0] as usize;
    let pairs = 2000.min(n * (n - 1) / 2).max(1);
    let index = |mul: usize, add: usize| {
        let idx: Vec<i64> = (0..pairs).map(|k| ((k * mul + add) % n) as i64).collect();
        Tensor::from_slice(&idx)
    };
    let (a, b) = (index(7919, 0), index(104_729, 1));
    let median_dist = |x: &Tensor| {
        let d = (x.index_select(0, &a) - x.index_select(0, &b))
            .square()
            .sum_dim_intlist(1, false, Kind::Double)
            .sqrt();
        d.median().double_value(&[]).max(1e-3)
    };
    if scale_features {
        let (xa, xs) = split_scale(x);
        Lengths::fixed(median_dist(&xa), Some(median_dist(&xs)))
    } else {
        Lengths::fixed(median_dist(x), None)
    }
}

/// Raw initial (l1, sigma_eps) per variance group from the residual variance per
/// coordinate of `res` `[n, J, 2]`: 90 % kernel, 10 % noise. The paper's v_i scales
/// l1² by the mean kernel value r_mean; the consistent variance tends to l1² + eps²
/// away from the inducing points.
fn init_scales(res: &[f64], j: usize, r: &Resolved, r_mean: f64) -> (Vec<f64>, Vec<f64>) {
    let p = if r.per_step { j } else { 1 };
    let mut var = vec![0.0; p];
    for row in res.chunks_exact(j * D) {
        for (step, c) in row.chunks_exact(D).enumerate() {
            let k = if p == 1 { 0 } else { step };
            var[k] += (c[0] * c[0] + c[1] * c[1]) / D as f64;
        }
    }
    let n = res.len() / (j * D);
    let per = if p == 1 { (n * j) as f64 } else { n as f64 };
    let floor = r.param_floor;
    let scale = if r.variant == Variant::Paper {
        r_mean
    } else {
        1.0
    };
    let raw = |share: f64, by: f64| -> Vec<f64> {
        var.iter()
            .map(|v| inv_positive((share * v / per / by).sqrt().max(2.0 * floor), floor))
            .collect()
    };
    (raw(0.9, scale), raw(0.1, 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Plain-Rust f64 reference of the test-time variance (tests only).
    fn reference(x: &[f64], v: &[Vec<f64>], l1: f64, l2: f64, eps: f64) -> f64 {
        let k = |a: &[f64], b: &[f64]| {
            l1 * l1
                * (-a.iter().zip(b).map(|(p, q)| (p - q) * (p - q)).sum::<f64>() / (2.0 * l2 * l2))
                    .exp()
        };
        let m = v.len();
        let mut a = vec![vec![0.0; m]; m];
        for i in 0..m {
            for j in 0..m {
                a[i][j] = k(&v[i], &v[j]) + if i == j { eps * eps } else { 0.0 };
            }
        }
        // Cholesky.
        let mut l = vec![vec![0.0; m]; m];
        for i in 0..m {
            for j in 0..=i {
                let s: f64 = (0..j).map(|t| l[i][t] * l[j][t]).sum();
                if i == j {
                    l[i][i] = (a[i][i] - s).max(1e-300).sqrt();
                } else {
                    l[i][j] = (a[i][j] - s) / l[j][j];
                }
            }
        }
        // Forward substitution L w = k_Mx.
        let kx: Vec<f64> = v.iter().map(|vi| k(x, vi)).collect();
        let mut w = vec![0.0; m];
        for i in 0..m {
            let s: f64 = (0..i).map(|t| l[i][t] * w[t]).sum();
            w[i] = (kx[i] - s) / l[i][i];
        }
        (l1 * l1 - w.iter().map(|x| x * x).sum::<f64>()).max(0.0)
    }
    fn tensor(rows: &[Vec<f64>]) -> Tensor {
        let f = rows[0].len() as i64;
        Tensor::from_slice(&rows.concat()).view([rows.len() as i64, f])
    }

    fn var1(x: &[f64], v: &[Vec<f64>], l1: f64, l2: f64, eps: f64) -> f64 {
        gp_variance(
            &tensor(&[x.to_vec()]),
            &tensor(v),
            &Tensor::from_slice(&[l1]),
            l2,
            &Tensor::from_slice(&[eps]),
            0.0,
        )
        .unwrap()
        .double_value(&[0, 0])
    }

    fn setup() -> impl Strategy<Value = (Vec<f64>, Vec<Vec<f64>>, f64, f64, f64)> {
        (2usize..6, 1usize..8).prop_flat_map(|(f, m)| {
            (
                proptest::collection::vec(-3.0f64..3.0, f),
                proptest::collection::vec(proptest::collection::vec(-3.0f64..3.0, f), m),
                0.1f64..3.0,
                0.3f64..3.0,
                0.05f64..1.0,
            )
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, rng_seed: proptest::test_runner::RngSeed::Fixed(7), ..ProptestConfig::default() })]

        #[test]
        fn variance_is_bounded((x, v, l1, l2, eps) in setup()) {
            let s = var1(&x, &v, l1, l2, eps);
            prop_assert!(s >= 0.0 && s <= l1 * l1 * (1.0 + 1e-12), "{s} vs {}", l1 * l1);
        }

        #[test]
        fn tch_equals_reference((x, v, l1, l2, eps) in setup()) {
            let a = var1(&x, &v, l1, l2, eps);
            let b = reference(&x, &v, l1, l2, eps);
            prop_assert!((a - b).abs() <= 1e-8 * b.abs().max(1e-12 * l1 * l1) + 1e-14, "{a} vs {b}");
        }

        #[test]
        fn adding_an_inducing_variable_never_increases_variance((x, v, l1, l2, eps) in setup(), extra in proptest::collection::vec(-3.0f64..3.0, 6)) {
            let f = x.len();
            let mut more = v.clone();
            more.push(extra[..f].to_vec());
            prop_assert!(var1(&x, &more, l1, l2, eps) <= var1(&x, &v, l1, l2, eps) + 1e-10 * l1 * l1);
        }

        #[test]
        fn order_of_inducing_variables_does_not_matter((x, v, l1, l2, eps) in setup()) {
            let mut rev = v.clone();
            rev.reverse();
            let (a, b) = (var1(&x, &v, l1, l2, eps), var1(&x, &rev, l1, l2, eps));
            prop_assert!((a - b).abs() <= 1e-9 * l1 * l1, "{a} vs {b}");
        }
    }

    #[test]
    fn rank_deficient_inducing_set_survives() {
        // The same point three times and a tiny noise: K_MM is singular up to eps².
        let v = vec![
            vec![1.0, 2.0],
            vec![1.0, 2.0],
            vec![1.0, 2.0],
            vec![0.0, 0.0],
        ];
        let s = var1(&[1.0, 2.0], &v, 1.0, 1.0, 1e-9);
        assert!(s.is_finite() && (0.0..=1.0).contains(&s), "{s}");
        let with_noise = gp_variance(
            &tensor(&[vec![1.0, 2.0]]),
            &tensor(&v),
            &Tensor::from_slice(&[1.0]),
            1.0,
            &Tensor::from_slice(&[0.0]),
            1e-9,
        );
        assert!(
            with_noise.is_ok(),
            "zero noise needs jitter but must not fail"
        );
    }
}
