//! `dtaci`: dynamically-tuned adaptive conformal inference (Gibbs & Candès,
//! "Conformal Inference for Online Prediction with Arbitrary Distribution Shifts",
//! JMLR 2024 / arXiv 2022, Algorithm 1; SPEC §6).
//!
//! K ACI experts, expert k with step gamma_k (default grid 0.001·2^k, k = 0..7), each
//! with its own level alpha^k_t. The output level is the weight-averaged
//! ᾱ_t = Σ_k p^k_t alpha^k_t (the paper's deterministic variant; it also allows
//! sampling an expert) and the threshold the conformal (1 − ᾱ_t) quantile of the past
//! scores, as in `aci`. After observing s_t:
//! * beta_t = sup{b : s_t <= Q_t(1 − b)} = 1 − #{past scores < s_t}/(n + 1);
//! * weights: w̄^k = w^k exp(−eta ℓ(beta_t, alpha^k_t)) with the pinball loss
//!   ℓ(b, θ) = alpha (b − θ) − min(0, b − θ), then w^k ← (1 − sigma) w̄^k/W̄ + sigma/K;
//! * experts: alpha^k ← alpha^k + gamma_k (alpha − err^k_t), err^k_t = 1{s_t > Q_t(1 −
//!   alpha^k_t)} (computed by rank, exactly as the threshold would be).
//!
//! Defaults of the paper for a local interval I (`interval`, default 100):
//! sigma = 1/(2I), eta = sqrt(3/I) · sqrt((ln(K I) + 2)/((1 − alpha)² alpha³ +
//! alpha² (1 − alpha)³)). Past scores: all (default) or a trailing window, in an
//! order-statistics treap: O(K + log n) per step.
//!
//! `convention: reference` runs the loop of salesforce/online_conformal instead
//! (`online_conformal/faci.py`, `FACI`; transcribed in the test
//! `reference_convention_matches_the_transcription_of_faci_py`). Every difference
//! from `cuqds` (the default):
//!
//! | | `cuqds` | `reference` |
//! |---|---|---|
//! | calibration | the validation scores update the experts online | buffered; at `start_test` NaNs dropped and outliers (z-score ≥ 5) removed, then fed through the same update (threshold 0 until then) |
//! | first updates | from the first score | none until more than ⌊1/alpha⌋ scores are stored (the scores are still stored) |
//! | beta_t | 1 − #{past < s}/(n + 1) | #{past ≥ s}/n |
//! | expert error | 1{s_t > Q_t(1 − alpha^k)} by the conformal rank | 1{alpha^k > beta_t} |
//! | expert levels | unclipped | clipped to [0, 1] after every step |
//! | eta (default) | √(3/I) · √((ln(KI) + 2)/((1 − a)² a³ + a² (1 − a)³)) | the same with the denominator divided by 3: √3 times larger |
//! | weights | w̄ = w e^{−eta ℓ} (shifted by the smallest loss), mixed in linear space | the same in log space with scipy's `logsumexp` |
//! | threshold | the conformal (1 − ᾱ) quantile: ⌈(n + 1)(1 − ᾱ)⌉-th smallest, +inf beyond n, −inf for ᾱ ≥ 1 | numpy's `inverted_cdf` quantile at clip(1 − ᾱ, 0, 1): the ⌈n(1 − ᾱ)⌉-th smallest, always finite (0 with no scores) |
//! | NaN score | stored as +inf | also (the reference would store the NaN, and its quantiles become NaN) |
//!
//! ᾱ = Σ p^k alpha^k is summed in expert order; the reference's `np.dot` may use
//! another order (BLAS), which moves ᾱ by rounding only — the expert state does not
//! depend on ᾱ. `gammas`, `interval`, `eta`, `sigma` and `window` keep their meaning
//! under `reference` (the defaults are the reference's constants).
//!
//! `space: radius` (FACI-S; default `alpha`) runs the experts on the threshold itself
//! instead of on the level: expert k is an online-gradient learner of the radius,
//! s^k ← s^k − gamma_k · D · ∂ℓ(s_t, s^k) (pinball loss at 1 − alpha, D = √3 · the
//! largest calibration score), the weights are DtACI's with eta_t =
//! √((ln(KI) + 2)/L_t), L_t = I × the mean of the last I expected squared losses
//! (I (D (1 − alpha))² before any), and the threshold is Σ p^k s^k: always finite,
//! never infinite. It is `FACI_S` of salesforce/online_conformal's `faci.py` with that
//! file's conventions (transcribed in the test
//! `radius_space_matches_the_transcription_of_faci_s`): the calibration of the
//! `reference` rows above (buffered, outliers removed, then fed through the update;
//! threshold 0 until then) whatever `convention` says, experts starting at 0,
//! unclamped; `window` does not apply (no stored scores), and `eta` (null: the
//! adaptive rate above) replaces eta_t when given. The expected squared loss
//! Σ p^k ℓ_k² and Σ p^k s^k are summed in expert order (the reference's `np.dot` may
//! use another order, a rounding-level difference that here feeds back into the
//! state). A NaN score counts as +inf, and an infinite score moves the radii but
//! leaves the weights and the loss history (the reference's weights become NaN).
use super::online_conformal::{
    logsumexp, logsumexp2, np_clip, pinball_loss, pinball_loss_grad, Buffered, Convention,
    ReferenceLoop,
};
use super::order_stats::ScoreStore;
use cuqds_contract::{defaults, Calibrator, Plugin};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "DtACI: exponentially weighted mixture of ACI experts over a grid of gamma values",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.require(
            "gammas",
            !p.gammas.is_empty() && p.gammas.iter().all(|g| g.is_finite() && *g > 0.0),
            "a non-empty list of finite numbers > 0",
            format!("{:?}", p.gammas),
        );
        c.at_least("interval", p.interval, 1);
        if let Some(w) = p.window {
            c.at_least("window", w, 1);
        }
        if let Some(e) = p.eta {
            c.positive("eta", e);
        }
        if let Some(s) = p.sigma {
            c.within("sigma", s, 0.0, 1.0);
        }
        c.finish()?;
        if p.space == Space::Radius {
            return Ok(Box::new(Buffered::new(FaciS::new(ctx.alpha, &p))));
        }
        if p.convention == Convention::Reference {
            return Ok(Box::new(Buffered::new(ReferenceDtAci::new(ctx.alpha, &p))));
        }
        Ok(Box::new(DtAci::new(ctx.alpha, &p)))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Step sizes of the experts.
    pub gammas: Vec<f64>,
    /// Local interval I that sets the default eta and sigma.
    pub interval: usize,
    /// Learning rate of the weights; null = the paper's value for `interval`.
    pub eta: Option<f64>,
    /// Mixing with the uniform weights; null = 1/(2·interval).
    pub sigma: Option<f64>,
    /// Trailing window of past scores; null = all past scores.
    pub window: Option<usize>,
    /// `cuqds` (default) or `reference` (salesforce/online_conformal's `faci.py`).
    pub convention: Convention,
    /// `alpha` (default: experts on the level) or `radius` (FACI-S: on the threshold).
    pub space: Space,
}

/// What DtACI's experts learn.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Space {
    /// The miscoverage level alpha^k (DtACI / FACI).
    #[default]
    Alpha,
    /// The threshold itself (FACI-S).
    Radius,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            gammas: (0..8).map(|k| 0.001 * f64::powi(2.0, k)).collect(),
            interval: 100,
            eta: None,
            sigma: None,
            window: None,
            convention: Convention::Cuqds,
            space: Space::Alpha,
        }
    }
}

#[derive(Debug, Clone)]
pub struct DtAci {
    alpha: f64,
    gammas: Vec<f64>,
    levels: Vec<f64>,
    weights: Vec<f64>,
    eta: f64,
    sigma: f64,
    scores: ScoreStore,
    level: f64,
    q: f64,
}

impl DtAci {
    pub fn new(alpha: f64, p: &Params) -> Self {
        let k = p.gammas.len();
        let i = p.interval as f64;
        let a = alpha;
        let eta = p.eta.unwrap_or_else(|| {
            (3.0 / i).sqrt()
                * (((k as f64 * i).ln() + 2.0)
                    / ((1.0 - a).powi(2) * a.powi(3) + a.powi(2) * (1.0 - a).powi(3)))
                .sqrt()
        });
        let mut c = Self {
            alpha,
            gammas: p.gammas.clone(),
            levels: vec![alpha; k],
            weights: vec![1.0 / k as f64; k],
            eta,
            sigma: p.sigma.unwrap_or(1.0 / (2.0 * i)),
            scores: ScoreStore::new(p.window),
            level: alpha,
            q: 0.0,
        };
        c.q = c.scores.conformal_quantile(c.level);
        c
    }

    fn pinball(&self, b: f64, theta: f64) -> f64 {
        self.alpha * (b - theta) - (b - theta).min(0.0)
    }
}

impl Calibrator for DtAci {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn update(&mut self, score: f64) {
        // The rule uses the experts' misses only, not the miss of the mixture.
        let n = self.scores.len();
        let less = self.scores.count_less(score);
        let beta = 1.0 - less as f64 / (n as f64 + 1.0);
        // Weights: exponential reweighting by pinball loss, then uniform mixing. The
        // losses are shifted by their minimum before exponentiating so that the
        // weights cannot all underflow to 0 (a common factor cancels in W̄).
        let losses: Vec<f64> = self.levels.iter().map(|&l| self.pinball(beta, l)).collect();
        let lmin = losses.iter().cloned().fold(f64::INFINITY, f64::min);
        let mut total = 0.0;
        for (w, l) in self.weights.iter_mut().zip(&losses) {
            *w *= (-self.eta * (l - lmin)).exp();
            total += *w;
        }
        let k = self.weights.len() as f64;
        for w in &mut self.weights {
            *w = (1.0 - self.sigma) * *w / total + self.sigma / k;
        }
        for (l, g) in self.levels.iter_mut().zip(&self.gammas) {
            let err = !self.scores.covered_at(*l, less) as u8 as f64;
            *l += g * (self.alpha - err);
        }
        self.level = self
            .weights
            .iter()
            .zip(&self.levels)
            .map(|(w, l)| w * l)
            .sum::<f64>();
        self.scores.push(score);
        self.q = self.scores.conformal_quantile(self.level);
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}

/// `FACI` of salesforce/online_conformal (`convention: reference`).
#[derive(Debug, Clone)]
pub struct ReferenceDtAci {
    coverage: f64,
    gammas: Vec<f64>,
    alphas: Vec<f64>,
    log_w: Vec<f64>,
    eta: f64,
    sigma: f64,
    /// Updates start once more than this many scores are stored.
    min_scores: usize,
    scores: ScoreStore,
    q: f64,
}

impl ReferenceDtAci {
    pub fn new(alpha: f64, p: &Params) -> Self {
        let coverage = 1.0 - alpha;
        let k = p.gammas.len();
        let i = p.interval as f64;
        let eta = p.eta.unwrap_or_else(|| {
            let a = 1.0 - coverage;
            let denom =
                ((1.0 - a).powf(2.0) * a.powf(3.0) + a.powf(2.0) * (1.0 - a).powf(3.0)) / 3.0;
            (3.0 / i).sqrt() * ((((p.interval * k) as f64).ln() + 2.0) / denom).sqrt()
        });
        Self {
            coverage,
            gammas: p.gammas.clone(),
            alphas: vec![1.0 - coverage; k],
            log_w: vec![0.0; k],
            eta,
            sigma: p.sigma.unwrap_or(1.0 / (2.0 * i)),
            min_scores: (1.0 / (1.0 - coverage)).floor() as usize,
            scores: ScoreStore::new(p.window),
            q: 0.0,
        }
    }

    /// `predict`: the inverted-CDF quantile at 1 − ᾱ.
    fn predict(&self) -> f64 {
        let lse = logsumexp(&self.log_w);
        let a = self
            .log_w
            .iter()
            .zip(&self.alphas)
            .fold(0.0, |s, (w, a)| s + (w - lse).exp() * a);
        self.scores.inverted_cdf(1.0 - a)
    }

    /// One pass of the loop body of `FACI.update`.
    fn step(&mut self, score: f64) {
        let n = self.scores.len();
        if n > self.min_scores {
            let beta = (n - self.scores.count_less(score)) as f64 / n as f64;
            let q = 1.0 - self.coverage;
            let wbar: Vec<f64> = self
                .log_w
                .iter()
                .zip(&self.alphas)
                .map(|(w, &a)| w - self.eta * pinball_loss(beta, a, q))
                .collect();
            let all = logsumexp(&wbar);
            let k = self.gammas.len() as f64;
            for (lw, &wb) in self.log_w.iter_mut().zip(&wbar) {
                *lw = logsumexp2(wb, all, 1.0 - self.sigma, self.sigma / k);
            }
            let norm = logsumexp(&self.log_w);
            for lw in &mut self.log_w {
                *lw -= norm;
            }
            for (a, g) in self.alphas.iter_mut().zip(&self.gammas) {
                let err = (*a > beta) as u8 as f64;
                *a = np_clip(*a + g * (q - err), 0.0, 1.0);
            }
        }
        self.scores.push(score);
        self.q = self.predict();
    }
}

impl ReferenceLoop for ReferenceDtAci {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn step(&mut self, score: f64) {
        ReferenceDtAci::step(self, score);
    }
}

/// `FACI_S` of salesforce/online_conformal (`space: radius`).
#[derive(Debug, Clone)]
pub struct FaciS {
    coverage: f64,
    gammas: Vec<f64>,
    s_hats: Vec<f64>,
    log_w: Vec<f64>,
    interval: usize,
    eta: Option<f64>,
    sigma: f64,
    scale: f64,
    /// The last `interval` expected squared losses, oldest first.
    loss_sq: VecDeque<f64>,
    q: f64,
}

impl FaciS {
    pub fn new(alpha: f64, p: &Params) -> Self {
        let k = p.gammas.len();
        Self {
            coverage: 1.0 - alpha,
            gammas: p.gammas.clone(),
            s_hats: vec![0.0; k],
            log_w: vec![0.0; k],
            interval: p.interval,
            eta: p.eta,
            sigma: p.sigma.unwrap_or(1.0 / (2.0 * p.interval as f64)),
            scale: 1.0,
            loss_sq: VecDeque::with_capacity(p.interval + 1),
            q: 0.0,
        }
    }

    /// `FACI_S.eta`: from the mean of the last I expected squared losses.
    fn eta(&self) -> f64 {
        if let Some(e) = self.eta {
            return e;
        }
        let i = self.interval as f64;
        let sum = if self.loss_sq.is_empty() {
            i * (self.scale * self.coverage).powf(2.0)
        } else {
            let (a, b) = self.loss_sq.as_slices();
            let v: Vec<f64> = a.iter().chain(b).copied().collect();
            super::online_conformal::np_sum(&v) * (i / v.len() as f64)
        };
        // All recent losses 0 (zero scores met by radii at 0: a category of standing
        // agents predicted exactly) makes eta infinite and eta · 0 NaN (the
        // reference's too). A floor of 1e-300 keeps eta finite (≈ 3e150): the limit,
        // all weight to the experts of least loss. Any sum above it is unchanged.
        let sum = sum.max(1e-300);
        ((((self.gammas.len() * self.interval) as f64).ln() + 2.0) / sum).sqrt()
    }

    fn weights(&self) -> Vec<f64> {
        let lse = logsumexp(&self.log_w);
        self.log_w.iter().map(|w| (w - lse).exp()).collect()
    }

    /// One pass of the loop body of `FACI_S.update`.
    fn step(&mut self, score: f64) {
        let s = if score.is_nan() { f64::INFINITY } else { score };
        if s == f64::INFINITY {
            // Every loss is infinite, so the reference's weights become NaN; the radii
            // still move up, the weights and the loss history stay.
            for (sh, g) in self.s_hats.iter_mut().zip(&self.gammas) {
                *sh -= g * self.scale * pinball_loss_grad(s, *sh, self.coverage);
            }
            self.q = self.mixture();
            return;
        }
        let w = self.weights();
        let losses: Vec<f64> = self
            .s_hats
            .iter()
            .map(|&sh| pinball_loss(s, sh, self.coverage))
            .collect();
        let eta = self.eta();
        let wbar: Vec<f64> = self
            .log_w
            .iter()
            .zip(&losses)
            .map(|(lw, l)| lw - eta * l)
            .collect();
        let all = logsumexp(&wbar);
        let k = self.gammas.len() as f64;
        for (lw, &wb) in self.log_w.iter_mut().zip(&wbar) {
            *lw = logsumexp2(wb, all, 1.0 - self.sigma, self.sigma / k);
        }
        let norm = logsumexp(&self.log_w);
        for lw in &mut self.log_w {
            *lw -= norm;
        }
        let expected = w.iter().zip(&losses).fold(0.0, |a, (w, l)| a + w * (l * l));
        self.loss_sq.push_back(expected);
        if self.loss_sq.len() > self.interval {
            self.loss_sq.pop_front();
        }
        for (sh, g) in self.s_hats.iter_mut().zip(&self.gammas) {
            let grad = pinball_loss_grad(s, *sh, self.coverage);
            *sh -= g * self.scale * grad;
        }
        self.q = self.mixture();
    }

    /// `predict`: Σ p^k s^k.
    fn mixture(&self) -> f64 {
        self.weights()
            .iter()
            .zip(&self.s_hats)
            .fold(0.0, |a, (w, sh)| a + w * sh)
    }
}

impl ReferenceLoop for FaciS {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn step(&mut self, score: f64) {
        FaciS::step(self, score);
    }
    fn calibrate(&mut self, calibration: &[f64]) {
        self.scale = super::online_conformal::reference_scale(calibration);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cuqds_contract::is_miss;

    #[test]
    fn expert_errors_match_their_thresholds() {
        // err^k by rank must equal is_miss against the expert's own quantile.
        let mut st = ScoreStore::new(None);
        for i in 0..50 {
            st.push(((i * 37) % 17) as f64);
        }
        for s in [0.0, 3.0, 8.0, 16.0, 17.0, f64::INFINITY] {
            let less = st.count_less(s);
            for a in [-0.1, 0.01, 0.05, 0.1, 0.3, 0.9, 1.0] {
                let q = st.conformal_quantile(a);
                assert_eq!(st.covered_at(a, less), !is_miss(s, q), "s={s} a={a}");
            }
        }
    }

    #[test]
    fn weights_stay_a_distribution() {
        let mut c = DtAci::new(0.1, &Params::default());
        for i in 0..2000 {
            let s = if i < 1000 {
                (i % 10) as f64
            } else {
                (i % 10) as f64 * 5.0
            };
            c.update(s);
            let total: f64 = c.weights.iter().sum();
            assert!((total - 1.0).abs() < 1e-9);
            assert!(!c.threshold().is_nan());
        }
    }

    /// A transcription of `FACI` in salesforce/online_conformal,
    /// `online_conformal/faci.py`, for one horizon: built `from_other` (the calibration
    /// residuals go through `update`), then the forecast loop (`predict`, then `update`).
    /// scipy's `logsumexp` and numpy's sums and quantile are the shared transcriptions
    /// in `online_conformal.rs`; `np.dot` is summed in order.
    // Index loops and literal factors as the reference writes them.
    #[allow(clippy::needless_range_loop, clippy::neg_multiply, clippy::identity_op)]
    fn faci_py(calib: &[f64], test: &[f64], coverage: f64) -> Vec<f64> {
        use crate::calibrators::online_conformal::{logsumexp, logsumexp2};
        let gammas: Vec<f64> = (0..8).map(|k| 0.001 * 2f64.powi(k)).collect();
        let k = gammas.len();
        let mut alphas = vec![1.0 - coverage; k];
        let mut log_w = vec![0.0f64; k];
        let big_i = 100usize;
        let sigma = 1.0 / (2 * big_i) as f64;
        let eta = {
            let alpha = 1.0 - coverage;
            let denom = ((1.0 - alpha).powf(2.0) * alpha.powf(3.0)
                + alpha.powf(2.0) * (1.0 - alpha).powf(3.0))
                / 3.0;
            (3.0 / big_i as f64).sqrt() * ((((big_i * k) as f64).ln() + 2.0) / denom).sqrt()
        };
        let mut residuals: Vec<f64> = Vec::new();
        let predict = |log_w: &[f64], alphas: &[f64], residuals: &[f64]| -> f64 {
            let lse = logsumexp(log_w);
            let mut alpha = 0.0;
            for j in 0..k {
                alpha += (log_w[j] - lse).exp() * alphas[j];
            }
            // utils.quantile: np.quantile(arr, clip(q, 0, 1), method="inverted_cdf")
            if residuals.is_empty() {
                return 0.0;
            }
            let q = (1.0 - alpha).clamp(0.0, 1.0);
            let mut sorted: Vec<f64> = residuals.iter().map(|r| r.abs()).collect();
            sorted.sort_by(f64::total_cmp);
            let index = sorted.len() as f64 * q - 1.0;
            let previous = index.floor();
            let i = if index - previous == 0.0 {
                previous
            } else {
                previous + 1.0
            };
            sorted[(i.max(0.0) as usize).min(sorted.len() - 1)]
        };
        let update =
            |s: f64, log_w: &mut Vec<f64>, alphas: &mut Vec<f64>, residuals: &mut Vec<f64>| {
                if residuals.len() > (1.0 / (1.0 - coverage)).floor() as usize {
                    // beta = np.mean(residuals >= s)
                    let beta = residuals.iter().filter(|&&r| r >= s).count() as f64
                        / residuals.len() as f64;
                    // losses = pinball_loss(beta, self.alphas[h], 1 - self.coverage)
                    let q = 1.0 - coverage;
                    let losses: Vec<f64> = alphas
                        .iter()
                        .map(|&a| (q * (beta - a)).max((1.0 - q) * (a - beta)))
                        .collect();
                    let wbar: Vec<f64> = (0..k).map(|j| log_w[j] - eta * losses[j]).collect();
                    let l = logsumexp(&wbar);
                    let mixed: Vec<f64> = (0..k)
                        .map(|j| logsumexp2(wbar[j], l, 1.0 - sigma, sigma / k as f64))
                        .collect();
                    let norm = logsumexp(&mixed);
                    *log_w = mixed.iter().map(|m| m - norm).collect();
                    // err = self.alphas[h] > beta; alphas = clip(alphas + gammas * (a - err), 0, 1)
                    for j in 0..k {
                        let err = if alphas[j] > beta { 1.0 } else { 0.0 };
                        alphas[j] =
                            (alphas[j] + gammas[j] * ((1.0 - coverage) - err)).clamp(0.0, 1.0);
                    }
                }
                residuals.push(s);
            };
        for &s in calib {
            update(s, &mut log_w, &mut alphas, &mut residuals);
        }
        let mut out = Vec::new();
        for &s in test {
            out.push(predict(&log_w, &alphas, &residuals));
            update(s, &mut log_w, &mut alphas, &mut residuals);
        }
        out
    }

    #[test]
    fn reference_convention_matches_the_transcription_of_faci_py() {
        use crate::calibrators::online_conformal::*;
        let (val, test) = reference_stream();
        let want = faci_py(&remove_outliers(&val), &test, 1.0 - 0.1);
        let ours = run_reference_stream("dtaci", "{convention: reference}");
        assert_same_bits(&ours, &want);
        assert_ne!(run_reference_stream("dtaci", "{}"), ours);
    }

    /// A transcription of `FACI_S` in salesforce/online_conformal,
    /// `online_conformal/faci.py`: `__init__` (scale from the calibration residuals,
    /// which then go through `update`) and the forecast loop. `np.dot` in order.
    // Index loops and literal factors as the reference writes them.
    #[allow(clippy::needless_range_loop, clippy::neg_multiply, clippy::identity_op)]
    fn faci_s_py(calib: &[f64], test: &[f64], coverage: f64) -> Vec<f64> {
        use crate::calibrators::online_conformal::{logsumexp, logsumexp2, np_sum};
        let gammas: Vec<f64> = (0..8).map(|k| 0.001 * 2f64.powi(k)).collect();
        let k = gammas.len();
        let mut s_hats = vec![0.0f64; k];
        let mut log_w = vec![0.0f64; k];
        let big_i = 100usize;
        let sigma = 1.0 / (2 * big_i) as f64;
        let scale = if calib.is_empty() {
            1.0
        } else {
            calib.iter().map(|r| r.abs()).fold(f64::MIN, f64::max) * 3f64.sqrt()
        };
        let mut prev_loss_sq: Vec<f64> = Vec::new();
        let pinball = |y: f64, yhat: f64, q: f64| (q * (y - yhat)).max((1.0 - q) * (yhat - y));
        let grad = |y: f64, yhat: f64, q: f64| {
            -q * (y > yhat) as i32 as f64 + (1.0 - q) * (y < yhat) as i32 as f64
        };
        let dot = |a: &[f64], b: &[f64]| {
            let mut s = 0.0;
            for j in 0..a.len() {
                s += a[j] * b[j];
            }
            s
        };
        let update = |s: f64, s_hats: &mut Vec<f64>, log_w: &mut Vec<f64>, prev: &mut Vec<f64>| {
            let lse = logsumexp(log_w);
            let w: Vec<f64> = log_w.iter().map(|x| (x - lse).exp()).collect();
            let losses: Vec<f64> = s_hats.iter().map(|&sh| pinball(s, sh, coverage)).collect();
            // def eta(self, horizon)
            let loss_sq = &prev[prev.len().saturating_sub(big_i)..];
            let loss_sq_sum = if loss_sq.is_empty() {
                big_i as f64 * (scale * coverage).powf(2.0)
            } else {
                np_sum(loss_sq) * (big_i as f64 / loss_sq.len() as f64)
            };
            let eta = ((((k * big_i) as f64).ln() + 2.0) / loss_sq_sum).sqrt();
            let wbar: Vec<f64> = (0..k).map(|j| log_w[j] - eta * losses[j]).collect();
            let l = logsumexp(&wbar);
            let mixed: Vec<f64> = (0..k)
                .map(|j| logsumexp2(wbar[j], l, 1.0 - sigma, sigma / k as f64))
                .collect();
            let norm = logsumexp(&mixed);
            *log_w = mixed.iter().map(|m| m - norm).collect();
            let sq: Vec<f64> = losses.iter().map(|l| l.powi(2)).collect();
            prev.push(dot(&w, &sq));
            for j in 0..k {
                s_hats[j] -= gammas[j] * scale * grad(s, s_hats[j], coverage);
            }
        };
        for &s in calib {
            update(s, &mut s_hats, &mut log_w, &mut prev_loss_sq);
        }
        let mut out = Vec::new();
        for &s in test {
            let lse = logsumexp(&log_w);
            let w: Vec<f64> = log_w.iter().map(|x| (x - lse).exp()).collect();
            out.push(dot(&w, &s_hats));
            update(s, &mut s_hats, &mut log_w, &mut prev_loss_sq);
        }
        out
    }

    #[test]
    fn radius_space_survives_zero_scores() {
        // A category of standing agents predicted exactly: zero scores, D = 0.
        let spec = cuqds_contract::PluginSpec {
            name: "dtaci".into(),
            params: serde_yaml::from_str("{space: radius}").unwrap(),
        };
        let ctx = cuqds_contract::BuildCtx::standalone("calibrator");
        let mut c = crate::calibrators::CALIBRATORS.build(&spec, &ctx).unwrap();
        let mut q = Vec::new();
        c.run(&[0.0; 50], &mut q);
        c.start_test();
        q.clear();
        // Zeros met by radii at 0 (every loss 0), then misses.
        let test: Vec<f64> = (0..300)
            .map(|t| if t > 200 && t % 7 == 0 { 1.5 } else { 0.0 })
            .collect();
        c.run(&test, &mut q);
        assert!(q.iter().all(|q| q.is_finite()), "{q:?}");
    }

    #[test]
    fn radius_space_matches_the_transcription_of_faci_s() {
        use crate::calibrators::online_conformal::*;
        let (val, test) = reference_stream();
        let want = faci_s_py(&remove_outliers(&val), &test, 1.0 - 0.1);
        let ours = run_reference_stream("dtaci", "{space: radius}");
        assert_same_bits(&ours, &want);
        assert!(ours.iter().all(|q| q.is_finite()));
    }
}
