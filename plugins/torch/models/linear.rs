//! `linear`: ridge regression from the flattened history to the future, K modes.
//!
//! A compact re-implementation of the linear-regression baseline family (e.g. the
//! Argoverse "NN/linear" baselines), **not** any published network. Each of the K
//! modes is an affine map of the flattened, normalised history (relative to its last
//! point), and the mode logits are another affine map:
//!
//! ```text
//! history [B, L, 2] − last point, ÷ hist_scale → flatten [B, 2L]
//!   → Linear(2L, K·J·2) → × future_scale + last point     modes  [B, K, J, 2]
//!   → Linear(2L, K)                                       logits [B, K]
//! ```
//!
//! **Fitted in closed form** (f64, in `TrainableModel::initialise`, i.e. only when no
//! cached checkpoint is loaded, before any gradient step):
//!
//! 1. one ridge regression of the normalised future on the normalised history,
//!    W = (X̃ᵀX̃/n + λI)⁻¹ X̃ᵀỸ/n on centred data, the intercept unpenalised;
//! 2. with K > 1, a **mixture of K ridge regressions** fitted by hard EM on the
//!    winner-takes-all criterion of L1: the modes start as that regression plus the
//!    K k-means centroids of its residuals, then alternately every sample goes to
//!    the mode with the smallest final displacement error (the mode minFDE picks)
//!    and every mode is refitted in closed form on its samples, until no sample
//!    moves or `iterations` rounds are done;
//! 3. the mode logits by linear discriminant analysis of the final assignment
//!    (class means, pooled covariance + λI, log class frequencies), the closed-form
//!    linear classifier.
//!
//! Because constant velocity is itself a linear map of the history, step 1 can only
//! do better than it on the training data (in squared error). With
//! `fine_tune: true` the closed-form fit is the starting point of gradient training
//! with L1 + `ridge · ΣW²` (and the estimator's joint loss); by default the model is
//! frozen after the fit and only a joint estimator loss is trained. At the defaults
//! (K = 6) and L = 20, J = 30 it has **15,006** parameters. Built on `network::Model`
//! without the prior: the encoding is the flattened history itself, and the shared
//! heads are the two affine maps (their initial values are replaced by the fit).
use super::nets::{self, Heads, Norm};
use super::network::{Dims, Input, Network, Shared};
use cuqds_contract::{Checker, PluginResult, Trajectories, D};
use cuqds_contract_torch::train::derive_seed;
use serde::{Deserialize, Serialize};
use tch::{nn, Kind, Tensor};

type Res<T> = PluginResult<T>;

crate::network_plugin!(Linear);

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default)]
pub struct Params {
    /// λ of the ridge penalty λ‖W‖² (normalised units; also the LDA covariance
    /// regulariser, and the weight of `ridge · ΣW²` added to L1 when fine-tuning).
    pub ridge: f64,
    /// Hard-EM rounds of the K-mode mixture (0 = the k-means start only).
    pub iterations: usize,
    /// Fine-tune the closed-form fit by gradient descent with L1 (and the joint loss).
    pub fine_tune: bool,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            ridge: 1e-4,
            iterations: 20,
            fine_tune: false,
        }
    }
}

/// No layers of its own: the heads read the flattened history.
pub struct Linear {
    p: Params,
}

impl Network for Linear {
    type Params = Params;
    const SUMMARY: &'static str =
        "ridge regression from the flattened history to K futures, with mode logits (closed form)";
    const PRIOR: bool = false;

    fn check(p: &Params, c: &mut Checker) {
        c.non_negative("ridge", p.ridge);
    }
    fn build(p: &Params, _root: &nn::Path, dims: &Dims) -> (Self, i64) {
        (Linear { p: p.clone() }, dims.flat())
    }
    fn encode(&self, x: &Input) -> Tensor {
        x.flat()
    }
    fn penalty(&self, s: &Shared) -> Option<Tensor> {
        let h = s.heads.as_ref()?;
        let penalty = h.modes.ws.square().sum(Kind::Float) + h.logits.ws.square().sum(Kind::Float);
        Some(penalty * self.p.ridge)
    }
    fn initialise(&self, s: &Shared, train: &Trajectories, seed: u64) -> PluginResult<()> {
        let heads = s.heads.as_ref().ok_or_else(|| nets::unprepared("linear"))?;
        let k = s.dims.modes;
        let fit = closed_form(train, &s.norm, &self.p, k, derive_seed(seed, "kmeans"))?;
        fit.store(heads);
        Ok(())
    }
    fn trains(p: &Params) -> bool {
        p.fine_tune
    }
}

/// The closed-form solution, in the layout of the two linear layers of [`Heads`].
struct Fit {
    /// `[K·J·2, 2L]` and `[K·J·2]`.
    modes_w: Tensor,
    modes_b: Tensor,
    /// `[K, 2L]` and `[K]`.
    logits_w: Tensor,
    logits_b: Tensor,
}

impl Fit {
    fn store(self, net: &Heads) {
        tch::no_grad(|| {
            let put = |dst: &Tensor, src: &Tensor| {
                dst.shallow_clone()
                    .copy_(&src.to_kind(Kind::Float).to_device(dst.device()));
            };
            put(&net.modes.ws, &self.modes_w);
            put(net.modes.bs.as_ref().expect("bias"), &self.modes_b);
            put(&net.logits.ws, &self.logits_w);
            put(net.logits.bs.as_ref().expect("bias"), &self.logits_b);
        });
    }
}

/// `[n, 2L]` normalised histories and `[n, 2J]` normalised futures (f64), both
/// relative to the last observed point.
fn design(train: &Trajectories, norm: &Norm) -> (Tensor, Tensor) {
    let (l, j, n) = (train.obs_len, train.pred_len, train.len());
    let (hs, fs) = norm.scales();
    let mut x = Vec::with_capacity(n * l * D);
    let mut y = Vec::with_capacity(n * j * D);
    for i in 0..n {
        let h = train.history_of(i);
        let last = [h[(l - 1) * D], h[(l - 1) * D + 1]];
        x.extend(
            h.chunks(D)
                .flat_map(|p| [(p[0] - last[0]) / hs, (p[1] - last[1]) / hs]),
        );
        let f = train.future_of(i);
        y.extend(
            f.chunks(D)
                .flat_map(|p| [(p[0] - last[0]) / fs, (p[1] - last[1]) / fs]),
        );
    }
    (
        Tensor::from_slice(&x).view([n as i64, (l * D) as i64]),
        Tensor::from_slice(&y).view([n as i64, (j * D) as i64]),
    )
}

/// Ridge regression of `y` on `x` (f64): `([d, p]` slope, `[p]` intercept), the
/// intercept unpenalised (centred data).
fn ridge(x: &Tensor, y: &Tensor, lambda: f64) -> Res<(Tensor, Tensor)> {
    let n = x.size()[0] as f64;
    let xm = x.mean_dim(0, false, Kind::Double);
    let ym = y.mean_dim(0, false, Kind::Double);
    let xc = x - &xm;
    let yc = y - &ym;
    let xt = xc.transpose(0, 1);
    let d = x.size()[1];
    let a = xt.matmul(&xc) / n + Tensor::eye(d, (Kind::Double, x.device())) * lambda;
    let b = xt.matmul(&yc) / n;
    let slope = solve_spd(&a, &b)?;
    let intercept = ym - xm.unsqueeze(0).matmul(&slope).squeeze_dim(0);
    Ok((slope, intercept))
}

/// Row indices per mode of an assignment.
fn members(assign: &[i64], k: usize) -> Vec<Vec<i64>> {
    let mut out = vec![Vec::new(); k];
    for (i, &a) in assign.iter().enumerate() {
        out[a as usize].push(i as i64);
    }
    out
}

/// `A⁻¹ B` for a symmetric positive definite `A` (Cholesky, f64).
fn solve_spd(a: &Tensor, b: &Tensor) -> Res<Tensor> {
    let (l, info) = a.linalg_cholesky_ex(false, false);
    if info.int64_value(&[]) != 0 {
        return Err(cuqds_contract::PluginError::runtime(
            "linear: the ridge system is not positive definite (set `ridge` > 0)",
        ));
    }
    Ok(b.cholesky_solve(&l, false))
}

/// Steps 1-3 of the module docs.
fn closed_form(train: &Trajectories, norm: &Norm, p: &Params, k: usize, seed: u64) -> Res<Fit> {
    if train.is_empty() {
        return Err(cuqds_contract::PluginError::runtime(
            "linear: the training split is empty",
        ));
    }
    let (x, y) = design(train, norm);
    let (n, dx, dy) = (x.size()[0], x.size()[1], y.size()[1]);
    let (modes, k) = (k, k as i64);
    let (w0, b0) = ridge(&x, &y, p.ridge)?;
    let mut slopes: Vec<Tensor> = (0..modes).map(|_| w0.shallow_clone()).collect();
    let mut icepts: Vec<Tensor> = (0..modes).map(|_| b0.shallow_clone()).collect();
    let mut assign: Vec<i64> = vec![0; n as usize];
    if k > 1 {
        // The k-means start only needs the residuals' shape: a strided subset.
        let sub = Tensor::from_slice(&nets::strided_rows(n as usize, nets::KMEANS_SAMPLES));
        let resid = y.index_select(0, &sub) - x.index_select(0, &sub).matmul(&w0) - &b0;
        let r = Vec::<f64>::try_from(resid.flatten(0, -1)).map_err(tch_err)?;
        let c = nets::kmeans(&r, dy as usize, modes, seed, 30);
        let ct = Tensor::from_slice(&c).view([k, dy]);
        for (m, b) in icepts.iter_mut().enumerate() {
            *b = &b0 + ct.get(m as i64);
        }
        assign = winners(&x, &y, &slopes, &icepts)?;
        for _ in 0..p.iterations {
            for (m, rows) in members(&assign, modes).into_iter().enumerate() {
                // A mode without samples keeps its map (it may win samples back).
                if !rows.is_empty() {
                    let rows = Tensor::from_slice(&rows);
                    (slopes[m], icepts[m]) = ridge(
                        &x.index_select(0, &rows),
                        &y.index_select(0, &rows),
                        p.ridge,
                    )?;
                }
            }
            let next = winners(&x, &y, &slopes, &icepts)?;
            let moved = next != assign;
            assign = next;
            if !moved {
                break;
            }
        }
    }
    let (logits_w, logits_b) = lda(&x, &assign, modes, p.ridge)?;
    let modes_w = Tensor::cat(
        &slopes.iter().map(|s| s.transpose(0, 1)).collect::<Vec<_>>(),
        0,
    );
    let modes_b = Tensor::cat(&icepts, 0);
    debug_assert_eq!(modes_w.size(), [k * dy, dx]);
    Ok(Fit {
        modes_w,
        modes_b,
        logits_w,
        logits_b,
    })
}

/// Per sample, the mode with the smallest final displacement error (first on ties).
fn winners(x: &Tensor, y: &Tensor, slopes: &[Tensor], icepts: &[Tensor]) -> Res<Vec<i64>> {
    let dy = y.size()[1];
    let end = y.narrow(1, dy - D as i64, D as i64);
    let fde: Vec<Tensor> = slopes
        .iter()
        .zip(icepts)
        .map(|(s, b)| {
            let pred = x.matmul(&s.narrow(1, dy - D as i64, D as i64))
                + b.narrow(0, dy - D as i64, D as i64);
            (pred - &end)
                .square()
                .sum_dim_intlist(1, false, Kind::Double)
        })
        .collect();
    Vec::<i64>::try_from(Tensor::stack(&fde, 1).argmin(1, false)).map_err(tch_err)
}

/// Linear discriminant analysis: logits_k(x) = xᵀΣ⁻¹μ_k − ½μ_kᵀΣ⁻¹μ_k + ln π_k with
/// pooled within-class covariance Σ (+ λ·mean variance·I, since two features, the
/// last point, are always 0) and add-one class frequencies π_k.
fn lda(x: &Tensor, assign: &[i64], k: usize, lambda: f64) -> Res<(Tensor, Tensor)> {
    let (n, d) = (x.size()[0], x.size()[1]);
    let a = Tensor::from_slice(assign);
    let mean = x.mean_dim(0, false, Kind::Double);
    let mut means = Vec::with_capacity(k);
    let mut centred = x.copy();
    let mut prior = Vec::with_capacity(k);
    for m in 0..k {
        let mask = a.eq(m as i64);
        let cnt = mask.sum(Kind::Int64).int64_value(&[]);
        let mu = if cnt > 0 {
            (x * mask.to_kind(Kind::Double).unsqueeze(1)).sum_dim_intlist(0, false, Kind::Double)
                / cnt as f64
        } else {
            mean.shallow_clone()
        };
        centred -= mask.to_kind(Kind::Double).unsqueeze(1) * mu.unsqueeze(0);
        means.push(mu);
        prior.push(((cnt as f64 + 1.0) / (n as f64 + k as f64)).ln());
    }
    let cov = centred.transpose(0, 1).matmul(&centred) / n as f64;
    let scale = (cov.trace().double_value(&[]) / d as f64).max(1e-12);
    let cov = cov + Tensor::eye(d, (Kind::Double, x.device())) * (lambda.max(1e-6) * scale);
    let mu = Tensor::stack(&means, 0); // [K, d]
    let sol = solve_spd(&cov, &mu.transpose(0, 1))?; // [d, K]
    let w = sol.transpose(0, 1); // [K, d]
    let b = Tensor::from_slice(&prior) - (&w * &mu).sum_dim_intlist(1, false, Kind::Double) * 0.5;
    Ok((w, b))
}

fn tch_err(e: tch::TchError) -> cuqds_contract::PluginError {
    cuqds_contract::PluginError::runtime(format!("linear: {e}"))
}
