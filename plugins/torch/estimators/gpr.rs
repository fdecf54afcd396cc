//! `gpr`: the CUQDS Gaussian-process uncertainty estimator (paper section "Gaussian
//! Process Regression Module"; SPEC §5), in two variants.
//!
//! * Kernel k(x, x') = l1² exp(−‖x − x'‖² / (2 l2²)) on flattened, standardised
//!   histories; l1, l2 and sigma_eps are kept positive as softplus(raw) + floor. With
//!   `scale_features`, two globally standardised features the per-sample
//!   standardisation removes — log of the last displacement (speed) and log of the
//!   mean second difference (roughness) — join the input with their own lengthscale
//!   l3: k = l1² exp(−‖x_a − x'_a‖²/(2 l2²) − ‖s − s'‖²/(2 l3²)).
//! * Inducing variables: PCA of the training inputs — the F×F covariance, never an
//!   N×N matrix — v_i = sqrt(λ_i) u_i for the top M eigenpairs (M ≤ F), optionally
//!   without the components whose eigenvalue is below `pca_min_eigen`·λ_max
//!   (per-sample standardisation makes two of them exactly zero: inducing points at
//!   the centre that carry no x-dependent information); or k-means centroids
//!   (`inducing: kmeans`, any M).
//! * Test-time variance: sigma² = k(x,x) − K_xM [K_MM + sigma_eps² I]⁻¹ K_Mx via an f64
//!   Cholesky factor, cached until the parameters change; retried with growing jitter
//!   if it fails; clamped at max(`variance_floor`, `relative_floor`·l1²).
//! * Training loss L2, a Gaussian NLL of the top mode's residual e over its J·D
//!   coordinates, L2 = mean_i [e_i·e_i/(2 v_i) + (JD/2) log v_i + (JD/2) log 2π]
//!   (`l2_reduction: mean` divides it by J·D, so that per coordinate it weighs like L1):
//!   - `variant: paper` — v_i = l1² mean_j r(x_i, v_j) + sigma_eps², the paper's form.
//!     It rises near the inducing points while the test-time variance falls there, so
//!     L2 does not determine the test-time scale (SPEC §5);
//!   - `variant: consistent` — v_i = sigma²(x_i) + sigma_eps², the very predictive
//!     variance used at test time (with predictive noise), through a differentiable f64
//!     Cholesky of K_MM + sigma_eps² I (+ the jitter it needs).
//! * In joint training e keeps the base model's graph (`model_grad` says which mode
//!   L2 is computed on and reaches); otherwise `fit` minimises L2 over the kernel
//!   parameters alone, on the fixed model's training residuals. `refit: validation`
//!   then re-fits them on the final model's validation residuals (held out from
//!   training).
//! * `per_step`: separate (l1, sigma_eps) per future step, giving sigma_j.
//! * `noise: scale` (consistent only; needs `scale_features`): a heteroscedastic
//!   observation noise sigma_eps² · exp(w · s(x)) on the standardised scale features s,
//!   w learnt from 0, in the predictive variance (training and test alike). K_MM keeps
//!   the homoscedastic sigma_eps². The GP's posterior variance says where the inputs
//!   are rare; this term says where the outcome is noisy, which a stationary kernel
//!   cannot express.
//!
//! Options left out (`null`) take the variant's value: `variant: paper` alone is the
//! estimator exactly as published (and as this harness had it before issue 12, pinned
//! bit for bit by a test); `variant: consistent` alone is the configuration the study
//! in `docs/uq-study.md` chose. [`Params::resolved`] lists both.
use cuqds_contract::{
    defaults, BaseModel, Estimator, Plugin, PluginError, PluginResult, Predictions, Sigmas,
    Trajectories, D,
};
use cuqds_contract_torch::torch_error;
use cuqds_contract_torch::train::{
    derive_seed, routed_residual, Batch, Forward, JointLoss, JointOptimiser, ModelGrad,
};
use cuqds_contract_torch::TorchEstimator;
use serde::{Deserialize, Serialize};
use std::cell::{Cell, RefCell};
use tch::{nn, nn::OptimizerConfig, Device, Kind, Tensor};

pub const PLUGIN: Plugin<dyn TorchEstimator> = Plugin {
    summary: "CUQDS Gaussian process regression (variant paper | consistent): RBF kernel, PCA inducing variables, f64 Cholesky variance",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("inducing_points", p.inducing_points, 1);
        c.positive("variance_floor", p.variance_floor);
        c.positive("param_floor", p.param_floor);
        c.positive("std_eps", p.std_eps);
        c.positive("fit_lr", p.fit_lr);
        c.at_least("fit_batch", p.fit_batch, 1);
        c.at_least("fit_samples", p.fit_samples, 2);
        if let Some(lr) = p.kernel_lr {
            c.positive("kernel_lr", lr);
        }
        if let Some(f) = p.relative_floor {
            c.require("relative_floor", (0.0..1.0).contains(&f), "a number in [0, 1)", f);
        }
        if let Some(t) = p.pca_min_eigen {
            c.require("pca_min_eigen", (0.0..1.0).contains(&t), "a number in [0, 1)", t);
        }
        let r = p.resolved();
        c.require(
            "noise",
            r.noise == Noise::Constant || r.scale_features,
            "`constant` unless `scale_features: true` (`scale` reads the scale features)",
            "scale",
        );
        c.require(
            "noise",
            r.noise == Noise::Constant || p.variant == Variant::Consistent,
            "`constant` with `variant: paper` (its L2 has no place for it)",
            "scale",
        );
        c.finish()?;
        Ok(Box::new(Gpr::new(p, ctx.seed)))
    },
};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// The paper's L2 (module docs): the published method.
    Paper,
    /// L2 on the test-time predictive variance.
    Consistent,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Inducing {
    Pca,
    Kmeans,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Standardise {
    /// Each history by its own mean and std along time, per coordinate (the paper's).
    PerSample,
    /// Each flattened feature by the training set's mean and std.
    Global,
    None,
}

/// How L2 reduces over the J·D coordinates of a residual.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reduction {
    /// Summed (the paper's NLL): per coordinate ~J·D times L1's pull.
    Sum,
    /// Averaged: the NLL per coordinate.
    Mean,
}

/// Where the kernel parameters are fitted after the base model is final.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Refit {
    /// Joint training's values (or the post-hoc fit on training residuals) are kept.
    None,
    /// Re-fit on the final model's validation residuals (held out from training).
    Validation,
}

/// The kernel parameters' optimiser in joint training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KernelOptimiser {
    /// The model's optimiser, schedule and weight decay (the paper's joint training).
    Shared,
    /// Adam at `kernel_lr`, constant, no weight decay.
    Own,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    pub variant: Variant,
    pub inducing: Inducing,
    /// M, the number of inducing variables (`pca`: capped at the input width).
    pub inducing_points: usize,
    pub standardise: Standardise,
    /// Added to the std in standardisation (metres).
    pub std_eps: f64,
    /// Add sigma_eps² to the test-time variance (`consistent` always does: its L2 is
    /// fitted on that variance).
    pub predictive_noise: bool,
    /// One (l1, sigma_eps) per future step: sigma_j.
    pub per_step: bool,
    /// Lower clamp of the test-time variance.
    pub variance_floor: f64,
    /// Floor added after softplus to l1, l2 and sigma_eps.
    pub param_floor: f64,
    /// Optimiser steps on the kernel parameters in a post-hoc fit or refit (0 = keep
    /// the data-driven initialisation).
    pub fit_steps: usize,
    pub fit_lr: f64,
    pub fit_batch: usize,
    /// Training samples used for PCA / k-means, initialisation and fitting (a
    /// deterministic subsample when the split is larger).
    pub fit_samples: usize,
    // Options whose `null` means "the variant's value" (`Params::resolved`).
    pub l2_reduction: Option<Reduction>,
    pub model_grad: Option<ModelGrad>,
    pub refit: Option<Refit>,
    pub optimiser: Option<KernelOptimiser>,
    /// Learning rate of `optimiser: own`.
    pub kernel_lr: Option<f64>,
    /// The variance floor relative to l1² (per future step with `per_step`).
    pub relative_floor: Option<f64>,
    /// Drop PCA components whose eigenvalue is below this share of the largest.
    pub pca_min_eigen: Option<f64>,
    pub scale_features: Option<bool>,
    /// The observation noise: `constant` sigma_eps², or `scale`, sigma_eps² ·
    /// exp(w · s(x)) on the standardised scale features s (needs `scale_features`).
    pub noise: Option<Noise>,
}

/// The noise term of the predictive variance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Noise {
    /// One sigma_eps² (per future step with `per_step`), the paper's.
    Constant,
    /// Heteroscedastic: sigma_eps² · exp(w · s(x)), w learnt (starts at 0).
    Scale,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            variant: Variant::Consistent,
            inducing: Inducing::Pca,
            inducing_points: 32,
            standardise: Standardise::PerSample,
            std_eps: 1e-3,
            predictive_noise: false,
            per_step: false,
            variance_floor: 1e-9,
            param_floor: 1e-4,
            fit_steps: 300,
            fit_lr: 0.05,
            fit_batch: 1024,
            fit_samples: 20_000,
            l2_reduction: None,
            model_grad: None,
            refit: None,
            optimiser: None,
            kernel_lr: None,
            relative_floor: None,
            pca_min_eigen: None,
            scale_features: None,
            noise: None,
        }
    }
}

/// The options after the variant has filled in what the config left out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Resolved {
    pub l2_reduction: Reduction,
    pub model_grad: ModelGrad,
    pub refit: Refit,
    pub optimiser: KernelOptimiser,
    pub kernel_lr: f64,
    pub relative_floor: f64,
    pub pca_min_eigen: f64,
    pub scale_features: bool,
    pub noise: Noise,
    /// sigma_eps² is part of the test-time variance.
    pub predictive_noise: bool,
}

impl Params {
    /// `variant: paper` fills in the published method (sum, top mode, no refit, the
    /// model's optimiser, no extra floor, every PCA component, no scale features);
    /// `variant: consistent` the choices of the study (`docs/uq-study.md`).
    pub fn resolved(&self) -> Resolved {
        let (red, grad, refit, opt, rel, eig, scale) = match self.variant {
            Variant::Paper => (
                Reduction::Sum,
                ModelGrad::Top,
                Refit::None,
                KernelOptimiser::Shared,
                0.0,
                0.0,
                false,
            ),
            Variant::Consistent => (
                Reduction::Mean,
                ModelGrad::Top,
                Refit::Validation,
                KernelOptimiser::Own,
                1e-3,
                1e-6,
                true,
            ),
        };
        Resolved {
            l2_reduction: self.l2_reduction.unwrap_or(red),
            model_grad: self.model_grad.unwrap_or(grad),
            refit: self.refit.unwrap_or(refit),
            optimiser: self.optimiser.unwrap_or(opt),
            kernel_lr: self.kernel_lr.unwrap_or(0.01),
            relative_floor: self.relative_floor.unwrap_or(rel),
            pca_min_eigen: self.pca_min_eigen.unwrap_or(eig),
            scale_features: self.scale_features.unwrap_or(scale),
            // The heteroscedastic noise reads the scale features: without them the
            // consistent default falls back to a constant noise.
            noise: self.noise.unwrap_or(
                if self.variant == Variant::Consistent && self.scale_features.unwrap_or(scale) {
                    NOISE_CONSISTENT
                } else {
                    Noise::Constant
                },
            ),
            predictive_noise: self.predictive_noise || self.variant == Variant::Consistent,
        }
    }
}

/// `variant: consistent`'s noise model (the study's choice).
const NOISE_CONSISTENT: Noise = Noise::Scale;

const LN_2PI: f64 = 1.837_877_066_409_345_5;
/// Offset inside the log of the scale features (metres per step).
const SCALE_OFFSET: f64 = 1e-2;

fn f64s(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(
        t.to_kind(Kind::Double)
            .flatten(0, -1)
            .to_device(Device::Cpu),
    )
    .unwrap_or_default()
}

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

/// Standardise flattened histories `[N, L·D]` (module docs: `standardise`).
pub fn standardise(
    hist: &[f64],
    n: usize,
    l: usize,
    mode: Standardise,
    eps: f64,
    global: Option<&(Vec<f64>, Vec<f64>)>,
) -> Vec<f64> {
    let f = l * D;
    let mut out = hist.to_vec();
    match mode {
        Standardise::None => {}
        Standardise::Global => {
            if let Some((mean, std)) = global {
                for row in out.chunks_exact_mut(f) {
                    for (k, v) in row.iter_mut().enumerate() {
                        *v = (*v - mean[k]) / (std[k] + eps);
                    }
                }
            }
        }
        Standardise::PerSample => {
            for row in out.chunks_exact_mut(f).take(n) {
                for d in 0..D {
                    let mean = (0..l).map(|t| row[t * D + d]).sum::<f64>() / l as f64;
                    let var =
                        (0..l).map(|t| (row[t * D + d] - mean).powi(2)).sum::<f64>() / l as f64;
                    let s = var.sqrt() + eps;
                    for t in 0..l {
                        // A constant coordinate (s = 0 only when eps = 0) maps to 0, not NaN.
                        row[t * D + d] = if s > 0.0 {
                            (row[t * D + d] - mean) / s
                        } else {
                            0.0
                        };
                    }
                }
            }
        }
    }
    out
}

/// Feature means and stds over rows (for `standardise: global`).
fn column_stats(x: &[f64], f: usize) -> (Vec<f64>, Vec<f64>) {
    let n = (x.len() / f).max(1) as f64;
    let mut mean = vec![0.0; f];
    for row in x.chunks_exact(f) {
        for (m, v) in mean.iter_mut().zip(row) {
            *m += v / n;
        }
    }
    let mut var = vec![0.0; f];
    for row in x.chunks_exact(f) {
        for k in 0..f {
            var[k] += (row[k] - mean[k]).powi(2) / n;
        }
    }
    (mean, var.into_iter().map(f64::sqrt).collect())
}

/// `[B, 2]` f64, before standardisation: ln(offset + |x_{L−1} − x_{L−2}|) and
/// ln(offset + mean_t |x_{t+1} − 2 x_t + x_{t−1}|) of histories `[B, L, 2]`.
pub fn raw_scale_features(history: &Tensor) -> Tensor {
    let h = history.to_kind(Kind::Double);
    let l = h.size()[1];
    let norm = |t: Tensor| t.square().sum_dim_intlist(-1, false, Kind::Double).sqrt();
    // Too short a history for a difference: 0 (the log offset alone).
    let zero = || Tensor::zeros([h.size()[0]], (Kind::Double, h.device()));
    let last = if l >= 2 {
        norm(h.select(1, l - 1) - h.select(1, l - 2))
    } else {
        zero()
    };
    let rough = if l >= 3 {
        let d2 = h.narrow(1, 2, l - 2) - h.narrow(1, 1, l - 2) * 2.0 + h.narrow(1, 0, l - 2);
        norm(d2).mean_dim(1, false, Kind::Double)
    } else {
        zero()
    };
    Tensor::stack(
        &[(last + SCALE_OFFSET).log(), (rough + SCALE_OFFSET).log()],
        1,
    )
}

/// PCA of the rows of `x` `[N, F]` from the (F×F) covariance: the top `m` components
/// v_i = sqrt(λ_i) u_i `[m, F]`, largest first, and their eigenvalues λ_i.
fn pca_components(x: &Tensor, m: usize) -> (Tensor, Vec<f64>) {
    let n = x.size()[0].max(1) as f64;
    let xc = x - x.mean_dim(0, true, Kind::Double);
    let cov = xc.transpose(0, 1).matmul(&xc) / n;
    let (evals, evecs) = cov.linalg_eigh("L");
    // eigh sorts ascending: take the last m, largest first.
    let f = evals.size()[0];
    let idx = Tensor::arange_start_step(f - 1, f - 1 - m as i64, -1, (Kind::Int64, Device::Cpu));
    let lam = evals.index_select(0, &idx).clamp_min(0.0);
    let u = evecs.index_select(1, &idx); // [F, m]
    let v = (u * lam.sqrt().unsqueeze(0)).transpose(0, 1).contiguous();
    (v, f64s(&lam))
}

/// PCA inducing variables v_i = sqrt(λ_i) u_i, the top `m`.
pub fn pca_inducing(x: &Tensor, m: usize) -> Tensor {
    pca_components(x, m).0
}

/// PCA inducing variables without the components whose eigenvalue is below
/// `min_eigen`·λ_max (`min_eigen = 0` keeps all, as [`pca_inducing`]); at least one.
pub fn pca_inducing_filtered(x: &Tensor, m: usize, min_eigen: f64) -> Tensor {
    let (v, lam) = pca_components(x, m);
    if min_eigen <= 0.0 {
        return v;
    }
    let max = lam.first().copied().unwrap_or(0.0);
    let keep = lam
        .iter()
        .take_while(|&&l| l >= min_eigen * max && l > 0.0)
        .count()
        .max(1);
    v.narrow(0, 0, keep as i64).contiguous()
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
struct Lengths {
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
fn log_r(x: &Tensor, v: &Tensor, len: &Lengths) -> Tensor {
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

/// GP posterior variance `[N, P]` (module docs), for explicit parameters: used by
/// the property tests.
pub fn gp_variance(
    x: &Tensor,
    v: &Tensor,
    l1: &Tensor,
    l2: f64,
    eps: &Tensor,
    floor: f64,
) -> PluginResult<Tensor> {
    let len = Lengths::fixed(l2, None);
    let (chol, _) = factor(v, l1, &len, eps)?;
    Ok(variance_with(&chol, x, v, l1, &len, floor))
}

/// Cholesky factors `[P, M, M]` of l1_p² R + eps_p² I, R = exp(log r(v_i, v_j)), and
/// the jitter they needed.
fn factor(v: &Tensor, l1: &Tensor, len: &Lengths, eps: &Tensor) -> PluginResult<(Tensor, f64)> {
    let _g = tch::no_grad_guard();
    let m = v.size()[0];
    let r = log_r(v, v, len).exp();
    let eye = Tensor::eye(m, (Kind::Double, v.device()));
    let a = r.unsqueeze(0) * l1.square().view([-1, 1, 1])
        + eye.unsqueeze(0) * eps.square().view([-1, 1, 1]);
    robust_cholesky(&a)
}

/// sigma² `[N, P]` without noise, unclamped.
fn posterior_variance(chol: &Tensor, x: &Tensor, v: &Tensor, l1: &Tensor, len: &Lengths) -> Tensor {
    let _g = tch::no_grad_guard();
    let r = log_r(x, v, len).exp(); // [N, M]
    let l1sq = l1.square().view([-1, 1, 1]); // [P,1,1]
    let k_mx = r.transpose(0, 1).unsqueeze(0) * &l1sq; // [P, M, N]
    let w = chol.linalg_solve_triangular(&k_mx, false, true, false); // L w = K_Mx
    l1.square().view([-1, 1]) - w.square().sum_dim_intlist(1, false, Kind::Double)
    // [P, N]
}

fn variance_with(
    chol: &Tensor,
    x: &Tensor,
    v: &Tensor,
    l1: &Tensor,
    len: &Lengths,
    floor: f64,
) -> Tensor {
    let var = posterior_variance(chol, x, v, l1, len);
    var.clamp_min(floor).transpose(0, 1).contiguous()
}

/// The learnable kernel and its inducing variables.
pub struct GprKernel {
    raw_l1: Tensor,
    raw_l2: Tensor,
    raw_eps: Tensor,
    /// The scale features' lengthscale (only with `scale_features`).
    raw_l3: Option<Tensor>,
    /// w of the heteroscedastic noise (only with `noise: scale`).
    noise_w: Option<Tensor>,
    pub inducing: Tensor,
    floor: f64,
    variant: Variant,
    reduction: Reduction,
    /// Lower clamp of the variance: absolute and relative to l1².
    var_floor: f64,
    relative_floor: f64,
    /// The jitter the last differentiable Cholesky factor needed (consistent L2).
    jitter: Cell<f64>,
}

impl GprKernel {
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

    fn lengths(&self) -> Lengths {
        Lengths {
            l2: self.l2(),
            l3: self.l3(),
        }
    }

    /// log r(x, v) `[N, M]` with the gradient of the lengthscales.
    fn log_r(&self, x: &Tensor, v: &Tensor) -> Tensor {
        log_r(x, v, &self.lengths())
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

    /// `variant: consistent`'s training variance `[B, P]`: the test-time predictive
    /// variance sigma²(x) + sigma_eps², differentiable in l1, l2, l3 and sigma_eps.
    pub fn train_variance(&self, x: &Tensor) -> PluginResult<Tensor> {
        let (l1, eps) = (self.l1(), self.eps());
        let v = &self.inducing;
        let m = v.size()[0];
        let l1sq = l1.square().view([-1, 1, 1]);
        let eye = Tensor::eye(m, (Kind::Double, v.device())).unsqueeze(0);
        let a = self.log_r(v, v).exp().unsqueeze(0) * &l1sq + &eye * eps.square().view([-1, 1, 1]);
        // The jitter the fixed-parameter factor needs, then the same factor with grad.
        let (_, jitter) = tch::no_grad(|| robust_cholesky(&a.detach()))?;
        self.jitter.set(jitter);
        let chol = (a + eye * jitter).linalg_cholesky(false);
        let k_mx = self.log_r(x, v).exp().transpose(0, 1).unsqueeze(0) * &l1sq; // [P, M, B]
        let w = chol.linalg_solve_triangular(&k_mx, false, true, false);
        let var = l1.square().view([-1, 1]) - w.square().sum_dim_intlist(1, false, Kind::Double); // [P, B]
        Ok(self.clamp(var.transpose(0, 1), &l1) + self.noise(x))
    }

    /// The paper's v_i = l1² mean_j r(x_i, v_j) + sigma_eps², `[B, P]`.
    fn paper_variance(&self, x: &Tensor) -> Tensor {
        let r = self
            .log_r(x, &self.inducing)
            .exp()
            .mean_dim(1, false, Kind::Double); // [B]
        let (l1, eps) = (self.l1(), self.eps());
        r.unsqueeze(1) * l1.square().unsqueeze(0) + eps.square().unsqueeze(0)
    }

    /// L2 as an NLL: `x` `[B, F]` inputs, `e` `[B, J, 2]` residuals (may carry the
    /// base model's gradient). Per-step parameters give a variance per future step.
    pub fn loss(&self, x: &Tensor, e: &Tensor) -> PluginResult<Tensor> {
        let e = e.to_kind(Kind::Double);
        let v = match self.variant {
            Variant::Paper => self.paper_variance(x),
            Variant::Consistent => self.train_variance(x)?,
        };
        let p = v.size()[1];
        let sq = e.square().sum_dim_intlist(2, false, Kind::Double); // [B, J]
        let j = sq.size()[1];
        let (sq, per) = if p == 1 {
            (
                sq.sum_dim_intlist(1, true, Kind::Double),
                (j * D as i64) as f64,
            )
        } else {
            (sq, D as f64)
        };
        let nll = &sq / (&v * 2.0) + v.log() * (per / 2.0) + per / 2.0 * LN_2PI;
        let total = nll
            .sum_dim_intlist(1, false, Kind::Double)
            .mean(Kind::Double);
        Ok(match self.reduction {
            Reduction::Sum => total,
            Reduction::Mean => total / (j * D as i64) as f64,
        })
    }

    fn values(&self) -> Vec<f64> {
        let mut v = f64s(&self.raw_l1);
        v.extend(f64s(&self.raw_l2));
        v.extend(f64s(&self.raw_eps));
        for r in self.raw_l3.iter().chain(&self.noise_w) {
            v.extend(f64s(r));
        }
        v
    }
}

/// Mean and std of the two scale features over the training inputs.
type ScaleStats = ([f64; 2], [f64; 2]);

pub struct Gpr {
    p: Params,
    r: Resolved,
    seed: u64,
    /// omega (raw l1, l2, sigma_eps, l3), f64; checkpointed by the trainer in joint training.
    vs: nn::VarStore,
    kernel: Option<GprKernel>,
    /// Parameter values right after `prepare`: still equal at `fit` means the kernel
    /// was not trained jointly (nor loaded from a checkpoint), so `fit` trains it.
    initial: Option<Vec<f64>>,
    global: Option<(Vec<f64>, Vec<f64>)>,
    scale_stats: Option<ScaleStats>,
    /// (parameter values the factor was computed for, factor, its jitter).
    cache: RefCell<Option<(Vec<f64>, Tensor, f64)>>,
    /// What `fit` measured (`Estimator::fit_report`).
    report: Vec<(String, f64)>,
}

impl Gpr {
    pub fn new(p: Params, seed: u64) -> Self {
        Self {
            r: p.resolved(),
            p,
            seed,
            vs: nn::VarStore::new(Device::Cpu),
            kernel: None,
            initial: None,
            global: None,
            scale_stats: None,
            cache: RefCell::new(None),
            report: Vec::new(),
        }
    }

    pub fn kernel(&self) -> Option<&GprKernel> {
        self.kernel.as_ref()
    }

    /// Standardised flattened inputs of `data` as a `[N, F]` f64 tensor (F = L·D, + 2
    /// scale features).
    pub fn inputs(&self, data: &Trajectories) -> Tensor {
        let x = standardise(
            &data.history,
            data.len(),
            data.obs_len,
            self.p.standardise,
            self.p.std_eps,
            self.global.as_ref(),
        );
        let x = Tensor::from_slice(&x)
            .view([data.len() as i64, (data.obs_len * D) as i64])
            .to_device(self.vs.device());
        if !self.r.scale_features {
            return x;
        }
        let h = Tensor::from_slice(&data.history)
            .view([data.len() as i64, data.obs_len as i64, D as i64])
            .to_device(self.vs.device());
        Tensor::cat(&[x, self.scale_features(&h)], 1)
    }

    /// `[B, 2]` standardised scale features of histories `[B, L, 2]`.
    fn scale_features(&self, h: &Tensor) -> Tensor {
        let s = raw_scale_features(h);
        match &self.scale_stats {
            Some((mean, std)) => {
                let dev = s.device();
                (s - Tensor::from_slice(mean).to_device(dev))
                    / Tensor::from_slice(std).to_device(dev)
            }
            None => s,
        }
    }

    /// The same inputs for a batch of histories `[B, L, 2]` (any float kind, on the
    /// var store's device), as a `[B, F]` f64 tensor.
    fn batch_inputs(&self, history: &Tensor) -> Tensor {
        let h = history.to_kind(Kind::Double);
        let b = h.size()[0];
        let x = match self.p.standardise {
            Standardise::None => h.shallow_clone(),
            Standardise::PerSample => {
                let mean = h.mean_dim(1, true, Kind::Double);
                let std =
                    (&h - &mean).square().mean_dim(1, true, Kind::Double).sqrt() + self.p.std_eps;
                (&h - mean) / std
            }
            Standardise::Global => match &self.global {
                Some((mean, std)) => {
                    let dev = h.device();
                    let shape = h.size();
                    let m = Tensor::from_slice(mean).to_device(dev).view(&shape[1..]);
                    let s =
                        Tensor::from_slice(std).to_device(dev).view(&shape[1..]) + self.p.std_eps;
                    (&h - m) / s
                }
                None => h.shallow_clone(),
            },
        };
        let x = x.reshape([b, -1]);
        if self.r.scale_features {
            Tensor::cat(&[x, self.scale_features(&h)], 1)
        } else {
            x
        }
    }

    /// Inducing variables, data-driven initial parameters, and the kernel's var store,
    /// from training inputs and residuals of the base model.
    pub fn prepare(&mut self, train: &Trajectories, residuals: &[f64]) -> PluginResult<()> {
        let (l, j) = (train.obs_len, train.pred_len);
        let f = l * D;
        // Deterministic evenly spaced subsample keeps PCA and fitting bounded.
        let n_all = train.len();
        let n = n_all.min(self.p.fit_samples);
        let idx: Vec<usize> = (0..n).map(|k| k * n_all / n).collect();
        let sub = train.select(&idx);
        let res: Vec<f64> = idx
            .iter()
            .flat_map(|&i| residuals[i * j * D..(i + 1) * j * D].iter().copied())
            .collect();
        if self.p.standardise == Standardise::Global {
            self.global = Some(column_stats(&sub.history, f));
        }
        if self.r.scale_features {
            let h = Tensor::from_slice(&sub.history).view([n as i64, l as i64, D as i64]);
            let (mean, std) = column_stats(&f64s(&raw_scale_features(&h)), 2);
            self.scale_stats = Some(([mean[0], mean[1]], [std[0].max(1e-6), std[1].max(1e-6)]));
        }
        let x = self.inputs(&sub);
        let inducing = self.inducing_variables(&x);
        let len = self.initial_lengths(&x);
        // l1, eps from the residual variance per coordinate (`init_scales`).
        let p = if self.p.per_step { j } else { 1 };
        let mut var = vec![0.0; p];
        for r in res.chunks_exact(j * D) {
            for (step, c) in r.chunks_exact(D).enumerate() {
                let k = if p == 1 { 0 } else { step };
                var[k] += (c[0] * c[0] + c[1] * c[1]) / D as f64;
            }
        }
        let per = if p == 1 { (n * j) as f64 } else { n as f64 };
        let r_mean = log_r(&x, &inducing, &len)
            .exp()
            .mean(Kind::Double)
            .double_value(&[])
            .max(1e-6);
        let floor = self.p.param_floor;
        let (l1_init, eps_init) = self.init_scales(&var, per, r_mean);
        let mut vs = nn::VarStore::new(self.vs.device());
        let init = |vals: Vec<f64>| Tensor::from_slice(&vals);
        let raw_l1 = vs.root().var_copy("raw_l1", &init(l1_init));
        let raw_l2 = vs.root().var_copy(
            "raw_l2",
            &init(vec![inv_positive(len.l2.double_value(&[0]), floor)]),
        );
        let raw_eps = vs.root().var_copy("raw_eps", &init(eps_init));
        let raw_l3 = len.l3.as_ref().map(|l3| {
            vs.root().var_copy(
                "raw_l3",
                &init(vec![inv_positive(l3.double_value(&[0]), floor)]),
            )
        });
        // w = 0: the noise starts homoscedastic.
        let noise_w = (self.r.noise == Noise::Scale && self.r.scale_features)
            .then(|| vs.root().var_copy("noise_w", &init(vec![0.0, 0.0])));
        // Variables are created as f32; the kernel works in f64 (converted in place, so
        // the handles above stay valid).
        vs.double();
        self.vs = vs;
        self.kernel = Some(GprKernel {
            raw_l1,
            raw_l2,
            raw_eps,
            raw_l3,
            noise_w,
            inducing: inducing.to_device(self.vs.device()),
            floor,
            variant: self.p.variant,
            reduction: self.r.l2_reduction,
            var_floor: self.p.variance_floor,
            relative_floor: self.r.relative_floor,
            jitter: Cell::new(0.0),
        });
        self.initial = self.kernel.as_ref().map(GprKernel::values);
        self.cache.replace(None);
        Ok(())
    }

    /// The inducing variables `[M, F]` of the training inputs `x` `[n, F]`.
    fn inducing_variables(&self, x: &Tensor) -> Tensor {
        let (n, width) = (x.size()[0] as usize, x.size()[1] as usize);
        let m = self.p.inducing_points;
        match self.p.inducing {
            // PCA has at most F components: the default (32) is capped there so that
            // short histories (ETH/UCY: L·D = 16) work without configuration.
            Inducing::Pca => pca_inducing_filtered(x, m.min(width), self.r.pca_min_eigen),
            Inducing::Kmeans => {
                let m = m.min(n);
                // The models' k-means (k-means++ seeding, Lloyd), with its own seed stream.
                let seed = derive_seed(self.seed, "gpr-kmeans");
                let c = crate::models::nets::kmeans(&f64s(x), width, m, seed, 20);
                Tensor::from_slice(&c).view([m as i64, width as i64])
            }
        }
    }

    /// Initial l2 (and l3): the median distance between inputs over fixed pseudo-random
    /// pairs, per part of the input.
    fn initial_lengths(&self, x: &Tensor) -> Lengths {
        let n = x.size()[0] as usize;
        let pairs = 2000.min(n * (n - 1) / 2).max(1);
        let a = Tensor::from_slice(
            &(0..pairs)
                .map(|k| ((k * 7919) % n) as i64)
                .collect::<Vec<_>>(),
        );
        let b = Tensor::from_slice(
            &(0..pairs)
                .map(|k| ((k * 104_729 + 1) % n) as i64)
                .collect::<Vec<_>>(),
        );
        let median_dist = |x: &Tensor| {
            let d = (x.index_select(0, &a) - x.index_select(0, &b))
                .square()
                .sum_dim_intlist(1, false, Kind::Double)
                .sqrt();
            d.median().double_value(&[]).max(1e-3)
        };
        if self.r.scale_features {
            let (xa, xs) = split_scale(x);
            Lengths::fixed(median_dist(&xa), Some(median_dist(&xs)))
        } else {
            Lengths::fixed(median_dist(x), None)
        }
    }

    /// Raw initial (l1, sigma_eps) per variance group from the residual variance per
    /// coordinate `var[k] / per`: 90 % kernel, 10 % noise. The paper's v_i scales l1²
    /// by the mean kernel value r_mean; the consistent variance tends to l1² + eps²
    /// away from the inducing points.
    fn init_scales(&self, var: &[f64], per: f64, r_mean: f64) -> (Vec<f64>, Vec<f64>) {
        let floor = self.p.param_floor;
        let r = if self.p.variant == Variant::Paper {
            r_mean
        } else {
            1.0
        };
        let l1 = var
            .iter()
            .map(|v| inv_positive((0.9 * v / per / r).sqrt().max(2.0 * floor), floor))
            .collect();
        let eps = var
            .iter()
            .map(|v| inv_positive((0.1 * v / per).sqrt().max(2.0 * floor), floor))
            .collect();
        (l1, eps)
    }

    /// Minimise L2 over the kernel parameters alone (base model fixed), on `data`'s
    /// residuals.
    fn optimise(&mut self, data: &Trajectories, residuals: &[f64]) -> PluginResult<()> {
        let Some(k) = &self.kernel else { return Ok(()) };
        if self.p.fit_steps == 0 {
            return Ok(());
        }
        let n_all = data.len();
        let n = n_all.min(self.p.fit_samples);
        let idx: Vec<usize> = (0..n).map(|i| i * n_all / n).collect();
        let sub = data.select(&idx);
        let x = self.inputs(&sub);
        let (j, b) = (data.pred_len, self.p.fit_batch.min(n));
        let res: Vec<f64> = idx
            .iter()
            .flat_map(|&i| residuals[i * j * D..(i + 1) * j * D].iter().copied())
            .collect();
        let e = Tensor::from_slice(&res)
            .view([n as i64, j as i64, D as i64])
            .to_device(self.vs.device());
        let mut opt = nn::Adam::default()
            .build(&self.vs, self.p.fit_lr)
            .map_err(torch_error)?;
        let mut start = 0usize;
        for _ in 0..self.p.fit_steps {
            // Sequential minibatches over the fixed subsample: deterministic.
            let ids =
                Tensor::from_slice(&(0..b).map(|t| ((start + t) % n) as i64).collect::<Vec<_>>())
                    .to_device(self.vs.device());
            start = (start + b) % n;
            let loss = k.loss(&x.index_select(0, &ids), &e.index_select(0, &ids))?;
            opt.backward_step(&loss);
        }
        self.cache.replace(None);
        Ok(())
    }

    /// sigma² `[N, P]` for standardised inputs, using (and refreshing) the cached factor.
    pub fn variance(&self, x: &Tensor) -> PluginResult<Tensor> {
        let k = self
            .kernel
            .as_ref()
            .ok_or_else(|| PluginError::runtime("gpr: sigma requested before fit"))?;
        let _g = tch::no_grad_guard();
        let (l1, eps) = (k.l1(), k.eps());
        let len = k.lengths();
        let now = k.values();
        let stale = self
            .cache
            .borrow()
            .as_ref()
            .is_none_or(|(vals, _, _)| *vals != now);
        if stale {
            let (chol, jitter) = factor(&k.inducing, &l1, &len, &eps)?;
            self.cache.replace(Some((now, chol, jitter)));
        }
        let cache = self.cache.borrow();
        let chol = &cache.as_ref().expect("factor cached above").1;
        let var = k
            .clamp(
                posterior_variance(chol, x, &k.inducing, &l1, &len).transpose(0, 1),
                &l1,
            )
            .contiguous();
        Ok(if self.r.predictive_noise {
            var + k.noise(x)
        } else {
            var
        })
    }

    /// The fit report: trained parameters, the jitter used, and how raw sigma fits the
    /// validation residuals (z = e / sigma per coordinate: E z² = 1 and 68.3 % of
    /// |z| ≤ 1 for a calibrated Gaussian sigma; box coverage at q = 1).
    fn measure(&mut self, val: Option<(&Trajectories, &Predictions, &[f64])>) -> PluginResult<()> {
        let Some(k) = &self.kernel else { return Ok(()) };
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
        if let Some((val, preds, res)) = val {
            let sigma = self.sigma(val, preds)?.expect("gpr always gives sigma");
            let jd = val.pred_len * D;
            let (mut z2, mut inside, mut boxed) = (0.0, 0usize, 0usize);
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
            }
            let coords = res.len().max(1) as f64;
            r.push(("val_z2_mean".to_string(), z2 / coords));
            r.push(("val_cover_1sigma".to_string(), inside as f64 / coords));
            r.push((
                "val_box_cover_q1".to_string(),
                boxed as f64 / val.len() as f64,
            ));
        }
        if let Some((_, _, jitter)) = self.cache.borrow().as_ref() {
            r.push(("jitter_test".to_string(), *jitter));
        }
        self.report = r;
        Ok(())
    }
}

/// Top-mode residuals y − f(x), `[N, J, 2]` flat.
pub fn top_mode_residuals(data: &Trajectories, preds: &Predictions) -> Vec<f64> {
    let mut out = Vec::with_capacity(data.future.len());
    for i in 0..data.len() {
        let m = preds.mode(i, preds.top_mode(i));
        out.extend(data.future_of(i).iter().zip(m).map(|(y, f)| y - f));
    }
    out
}

/// Residuals of a plain constant-velocity extrapolation (last displacement): the scale
/// that initialises l1 and sigma_eps before joint training, when the base model is
/// not trained yet.
pub(crate) fn naive_residuals(train: &Trajectories) -> Vec<f64> {
    let mut out = Vec::with_capacity(train.future.len());
    for i in 0..train.len() {
        let h = train.history_of(i);
        let n = h.len();
        let (x, y) = (h[n - 2], h[n - 1]);
        let (vx, vy) = if n >= 4 {
            (x - h[n - 4], y - h[n - 3])
        } else {
            (0.0, 0.0)
        };
        for (j, p) in train.future_of(i).chunks_exact(D).enumerate() {
            let t = (j + 1) as f64;
            out.push(p[0] - (x + t * vx));
            out.push(p[1] - (y + t * vy));
        }
    }
    out
}

/// Joint training (SPEC §3, §5): the trainer minimises w1·L1 + w2·L2 with this L2.
impl JointLoss for Gpr {
    fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
    fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }
    fn prepare(&mut self, train: &Trajectories) -> PluginResult<()> {
        Gpr::prepare(self, train, &naive_residuals(train))
    }
    fn loss(&self, batch: &Batch, top: &Tensor, fwd: &Forward) -> PluginResult<Tensor> {
        let k = self
            .kernel
            .as_ref()
            .ok_or_else(|| PluginError::runtime("gpr: loss before prepare"))?;
        let future = batch
            .future
            .as_ref()
            .ok_or_else(|| PluginError::runtime("a training batch without futures"))?;
        // e = y − f(x) keeps the graph of the mode `model_grad` names: L2's gradient
        // reaches the base model there.
        let e = routed_residual(self.r.model_grad, future, top, fwd);
        k.loss(&self.batch_inputs(&batch.history), &e)
    }
    fn finish(&mut self) -> PluginResult<()> {
        self.cache.replace(None);
        Ok(())
    }
    fn optimiser(&self) -> JointOptimiser {
        match self.r.optimiser {
            KernelOptimiser::Shared => JointOptimiser::Shared,
            KernelOptimiser::Own => JointOptimiser::Own {
                lr: self.r.kernel_lr,
            },
        }
    }
}

impl Estimator for Gpr {
    fn fit(
        &mut self,
        train: &Trajectories,
        val: &Trajectories,
        model: &dyn BaseModel,
    ) -> PluginResult<()> {
        let trained = match (&self.kernel, &self.initial) {
            (Some(k), Some(init)) => k.values() != *init,
            _ => false,
        };
        if trained {
            // Trained jointly with the base model (or loaded from its checkpoint).
            self.cache.replace(None);
        } else {
            let preds = model.predict(train)?;
            let res = top_mode_residuals(train, &preds);
            self.prepare(train, &res)?;
            self.optimise(train, &res)?;
        }
        if val.is_empty() {
            return self.measure(None);
        }
        let preds = model.predict(val)?;
        let res = top_mode_residuals(val, &preds);
        if self.r.refit == Refit::Validation {
            self.optimise(val, &res)?;
        }
        self.measure(Some((val, &preds, &res)))
    }

    fn sigma(&self, data: &Trajectories, _preds: &Predictions) -> PluginResult<Option<Sigmas>> {
        let var = self.variance(&self.inputs(data))?;
        let per = var.size()[1] as usize;
        Ok(Some(Sigmas {
            per_sample: per,
            values: f64s(&var.sqrt()),
        }))
    }

    fn fit_report(&self) -> Vec<(String, f64)> {
        self.report.clone()
    }
}

impl TorchEstimator for Gpr {
    fn joint(&mut self) -> Option<&mut dyn JointLoss> {
        Some(self)
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{golden_data, stream, Stay};
    use super::*;
    use proptest::prelude::*;

    const GOLDEN_PAPER_SIGMA: u64 = 0x9323_f222_6336_5ae6;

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

    #[test]
    fn pca_inducing_spans_the_top_components() {
        // Data along the x axis with variance 4, y small: the first inducing vector is ±(2, 0).
        let rows: Vec<f64> = (0..400)
            .flat_map(|i| {
                [
                    if i % 2 == 0 { 2.0 } else { -2.0 },
                    if i % 4 < 2 { 0.1 } else { -0.1 },
                ]
            })
            .collect();
        let x = Tensor::from_slice(&rows).view([400, 2]);
        let v = f64s(&pca_inducing(&x, 2));
        assert!(
            (v[0].abs() - 2.0).abs() < 1e-9 && v[1].abs() < 1e-9,
            "{v:?}"
        );
        assert!((v[3].abs() - 0.1).abs() < 1e-9, "{v:?}");
    }

    fn fnv(values: &[f64]) -> u64 {
        values.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, v| {
            (h ^ v.to_bits()).wrapping_mul(0x100_0000_01b3)
        })
    }

    /// `variant: paper` is the estimator as it was before the consistent variant was
    /// added (issue 12): its post-hoc fit and sigma are pinned bit for bit.
    #[test]
    fn paper_variant_sigma_is_unchanged_bit_for_bit() {
        tch::set_num_threads(1);
        let (train, test) = (golden_data(600), golden_data(50));
        let paper = Params {
            variant: Variant::Paper,
            ..Params::default()
        };
        let mut g = Gpr::new(paper, 3);
        g.fit(&train, &golden_data(0), &Stay).unwrap();
        let s = g
            .sigma(&test, &Stay.predict(&test).unwrap())
            .unwrap()
            .unwrap();
        println!("golden {:#x} first {:?}", fnv(&s.values), &s.values[..3]);
        assert_eq!(fnv(&s.values), GOLDEN_PAPER_SIGMA);
    }

    fn consistent(per_step: bool, scale: bool) -> Params {
        Params {
            variant: Variant::Consistent,
            per_step,
            scale_features: Some(scale),
            ..Params::default()
        }
    }

    /// A consistent gpr prepared on `data` (not optimised) with raw parameters
    /// overwritten by `raw` = (l1, l2, eps, l3), each broadcast to its shape.
    fn prepared(p: Params, data: &Trajectories, raw: [f64; 4]) -> Gpr {
        let mut g = Gpr::new(p, 1);
        let res = top_mode_residuals(data, &Stay.predict(data).unwrap());
        g.prepare(data, &res).unwrap();
        let k = g.kernel.as_ref().unwrap();
        tch::no_grad(|| {
            let mut l3 = k.raw_l3.as_ref().map(Tensor::shallow_clone);
            for (t, v) in [&k.raw_l1, &k.raw_l2, &k.raw_eps]
                .into_iter()
                .zip(raw)
                .chain(l3.iter_mut().map(|t| (&*t, raw[3])))
            {
                let _ = t.shallow_clone().fill_(v);
            }
        });
        g
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 24, rng_seed: proptest::test_runner::RngSeed::Fixed(11), ..ProptestConfig::default() })]

        /// `variant: consistent` trains on the variance it predicts with: on the
        /// training inputs, L2's v_i equals the test-time sigma² (+ sigma_eps²).
        #[test]
        fn consistent_training_variance_is_the_test_variance(
            per_step in any::<bool>(), scale in any::<bool>(),
            raw in (-3.0f64..2.0, -1.0f64..2.0, -6.0f64..0.0, -1.0f64..2.0),
            w in (-1.0f64..1.0, -1.0f64..1.0),
        ) {
            let data = golden_data(120);
            let g = prepared(consistent(per_step, scale), &data, [raw.0, raw.1, raw.2, raw.3]);
            if let Some(nw) = &g.kernel.as_ref().unwrap().noise_w {
                tch::no_grad(|| nw.shallow_clone().copy_(&Tensor::from_slice(&[w.0, w.1])));
            }
            let x = g.inputs(&data);
            let train = g.kernel.as_ref().unwrap().train_variance(&x).unwrap().detach();
            let test = g.variance(&x).unwrap();
            prop_assert_eq!(train.size(), test.size());
            let (a, b) = (f64s(&train), f64s(&test));
            for (u, v) in a.iter().zip(&b) {
                prop_assert!((u - v).abs() <= 1e-9 * v.abs(), "train {u} vs test {v}");
            }
            // The minibatch inputs of joint training are the same features.
            let h = Tensor::from_slice(&data.history).view([120, 8, 2]);
            let diff = (g.batch_inputs(&h) - &x).abs().max().double_value(&[]);
            prop_assert!(diff < 1e-9, "batch inputs differ by {diff}");
        }
    }

    #[test]
    fn mean_reduction_is_the_sum_per_coordinate() {
        let data = golden_data(50);
        let res = top_mode_residuals(&data, &Stay.predict(&data).unwrap());
        let e = Tensor::from_slice(&res).view([50, 6, 2]);
        for variant in [Variant::Paper, Variant::Consistent] {
            let loss = |red| {
                let p = Params {
                    variant,
                    l2_reduction: Some(red),
                    ..Params::default()
                };
                let mut g = Gpr::new(p, 1);
                g.prepare(&data, &res).unwrap();
                g.kernel
                    .as_ref()
                    .unwrap()
                    .loss(&g.inputs(&data), &e)
                    .unwrap()
                    .double_value(&[])
            };
            let (sum, mean) = (loss(Reduction::Sum), loss(Reduction::Mean));
            assert!(
                (sum / 12.0 - mean).abs() <= 1e-12 * sum.abs(),
                "{variant:?}: {sum} / 12 vs {mean}"
            );
        }
    }

    #[test]
    fn pca_cut_drops_the_components_per_sample_standardisation_zeroes() {
        // Per-sample standardisation centres each coordinate's series: 2 of the 16
        // covariance eigenvalues are zero, the inducing points at the centre.
        let data = golden_data(300);
        let res = top_mode_residuals(&data, &Stay.predict(&data).unwrap());
        let m = |eig| {
            let mut g = Gpr::new(
                Params {
                    variant: Variant::Paper,
                    pca_min_eigen: Some(eig),
                    ..Params::default()
                },
                1,
            );
            g.prepare(&data, &res).unwrap();
            g.kernel.as_ref().unwrap().inducing.size()[0]
        };
        assert_eq!((m(0.0), m(1e-6)), (16, 14));
    }

    /// Spearman's rho by ranks (no ties in continuous test data).
    fn spearman(a: &[f64], b: &[f64]) -> f64 {
        let rank = |v: &[f64]| {
            let mut idx: Vec<usize> = (0..v.len()).collect();
            idx.sort_by(|&i, &j| v[i].total_cmp(&v[j]));
            let mut r = vec![0.0; v.len()];
            for (k, &i) in idx.iter().enumerate() {
                r[i] = k as f64;
            }
            r
        };
        let (ra, rb) = (rank(a), rank(b));
        let n = a.len() as f64;
        let m = (n - 1.0) / 2.0;
        let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - m) * (y - m)).sum();
        let var: f64 = ra.iter().map(|x| (x - m) * (x - m)).sum();
        cov / var
    }

    /// The consistent variant fits the *size* of its raw sigma: trained on the variance
    /// it predicts with and re-fitted on held-out residuals, E z² ≈ 1 on new data of
    /// the same distribution, where the paper's L2 leaves the test-time scale to the
    /// initialisation (SPEC §5). Ranking the errors is another matter: a stationary
    /// GP's posterior variance grows where inputs are rare, which on this stream
    /// (uniform speeds, errors ∝ speed) is the *slow* end — with `noise: constant` the
    /// rank correlation is negative; the heteroscedastic noise on the scale features
    /// (`noise: scale`, the consistent default) finds the speed.
    #[test]
    fn consistent_variant_sigma_has_the_size_and_the_ranking_of_the_error() {
        tch::set_num_threads(1);
        let (train, val, test) = (stream(800, 21), stream(400, 22), stream(400, 23));
        let preds = Stay.predict(&test).unwrap();
        let res = top_mode_residuals(&test, &preds);
        let err: Vec<f64> = res.chunks_exact(12).map(magnitude_of).collect();
        let fitted = |p: Params| {
            let mut g = Gpr::new(p, 1);
            g.fit(&train, &val, &Stay).unwrap();
            let s = g.sigma(&test, &preds).unwrap().unwrap().values;
            let z2 = res
                .chunks_exact(12)
                .zip(&s)
                .map(|(e, s)| e.iter().map(|v| (v / s).powi(2)).sum::<f64>() / 12.0)
                .sum::<f64>()
                / s.len() as f64;
            (spearman(&s, &err), z2)
        };
        let (rho_s, z2_s) = fitted(Params {
            variant: Variant::Consistent,
            ..Params::default()
        });
        let (rho_c, z2_c) = fitted(Params {
            variant: Variant::Consistent,
            noise: Some(Noise::Constant),
            ..Params::default()
        });
        let (rho_p, z2_p) = fitted(Params {
            variant: Variant::Paper,
            ..Params::default()
        });
        println!("rho: consistent {rho_s:.3}, with constant noise {rho_c:.3}, paper {rho_p:.3}; E z²: {z2_s:.3}, {z2_c:.3}, {z2_p:.3}");
        for z2 in [z2_s, z2_c] {
            assert!((0.8..1.25).contains(&z2), "consistent: E z² = {z2}");
        }
        assert!(
            !(0.8..1.25).contains(&z2_p),
            "paper: E z² = {z2_p} (its scale is not fitted)"
        );
        assert!(
            rho_s > 0.8,
            "consistent with heteroscedastic noise: rank correlation {rho_s}"
        );
        assert!(
            rho_c < 0.2,
            "the posterior variance alone does not rank these errors: {rho_c}"
        );
    }

    fn magnitude_of(e: &[f64]) -> f64 {
        (e.iter().map(|v| v * v).sum::<f64>() / e.len() as f64).sqrt()
    }

    #[test]
    fn heteroscedastic_noise_needs_the_consistent_variant_and_the_scale_features() {
        use cuqds_contract::{BuildCtx, PluginSpec};
        let build = |yaml: &str| {
            let spec: PluginSpec = serde_yaml::from_str(yaml).unwrap();
            let ctx = BuildCtx::standalone("estimator");
            crate::ESTIMATORS
                .build(&spec, &ctx)
                .err()
                .map(|e| e.to_string())
        };
        assert_eq!(build("{name: gpr}"), None);
        assert_eq!(build("{name: gpr, params: {variant: paper}}"), None);
        // Without scale features the consistent default falls back to constant noise.
        assert_eq!(build("{name: gpr, params: {scale_features: false}}"), None);
        let e = build("{name: gpr, params: {scale_features: false, noise: scale}}").unwrap();
        assert!(
            e.contains("estimator.params.noise") && e.contains("scale_features: true"),
            "{e}"
        );
        let e = build("{name: gpr, params: {variant: paper, scale_features: true, noise: scale}}")
            .unwrap();
        assert!(
            e.contains("estimator.params.noise") && e.contains("variant: paper"),
            "{e}"
        );
    }

    #[test]
    fn kmeans_inducing_variables_give_a_finite_sigma() {
        let data = golden_data(200);
        let mut g = Gpr::new(
            Params {
                inducing: Inducing::Kmeans,
                inducing_points: 40,
                ..Params::default()
            },
            2,
        );
        g.fit(&data, &golden_data(0), &Stay).unwrap();
        // 40 centroids of the 18 input features (more than PCA's 18 components).
        assert_eq!(g.kernel.as_ref().unwrap().inducing.size(), [40, 18]);
        let s = g
            .sigma(&data, &Stay.predict(&data).unwrap())
            .unwrap()
            .unwrap();
        assert!(s.values.iter().all(|v| v.is_finite() && *v > 0.0));
    }

    #[test]
    fn per_sample_standardisation() {
        let h = [0.0, 10.0, 2.0, 10.0];
        let s = standardise(&h, 1, 2, Standardise::PerSample, 0.0, None);
        assert_eq!(s, vec![-1.0, 0.0, 1.0, 0.0]);
    }
}
