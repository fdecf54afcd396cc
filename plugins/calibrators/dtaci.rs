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
use super::order_stats::ScoreStore;
use cuqds_contract::{defaults, Calibrator, Plugin};
use serde::{Deserialize, Serialize};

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
}

impl Default for Params {
    fn default() -> Self {
        Self {
            gammas: (0..8).map(|k| 0.001 * f64::powi(2.0, k)).collect(),
            interval: 100,
            eta: None,
            sigma: None,
            window: None,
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
}
