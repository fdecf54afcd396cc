//! `agaci`: online expert aggregation of ACI (Zaffran, Féron, Goude, Josse & Dieuleveut,
//! "Adaptive Conformal Predictions for Time Series", ICML 2022; SPEC §6).
//!
//! K ACI experts (the `aci` rule: alpha^k += gamma_k (alpha − e^k_t), threshold the
//! conformal (1 − alpha^k) quantile of the past scores), gamma_k from `gammas`
//! (default 0.001·2^k, k = 0..7). An expert's infinite threshold is replaced by the
//! largest finite score seen (0 before any) and −inf by 0, so every expert is finite.
//! The threshold is the BOA aggregate (Bernstein online aggregation, Wintenberger
//! 2017) of the finite expert thresholds under the gradient of the pinball loss at
//! 1 − alpha: q = Σ p_k x_k with, for r_k = ((s < q) − (1 − alpha))(q − x_k) the
//! instantaneous regret, V_k = Σ 2.2 r_k², R̃_k = Σ (r_k − r_k²/√V_k) and
//! p_k ∝ exp(−ln(V_k)/2 + ln(w0_k) + R̃_k/√V_k) (w0 uniform; experts with V_k = 0
//! keep w0_k). The threshold is a convex combination of finite values: never
//! infinite. The aggregation has BOA's regret bound against the best expert on every
//! interval (second-order, Wintenberger 2017), hence AgACI's long-run coverage is
//! that of a good expert; it is not a finite-sample guarantee. O(K log n) per step.
//!
//! Reference: mzaffran/AdaptiveConformalPredictionsTimeSeries, `AgACI/Script/acp_gamma.R`
//! (the aggregation of ACI experts with `opera::mixture(model = "BOA",
//! loss.gradient = TRUE, loss.type = list(name = "pinball", tau))`), whose BOA is
//! Dralliag/opera `R/BOA.R` (with `loss` and `gradient_pinball` of `R/loss.R`),
//! transcribed in the test `matches_the_transcription_of_boa_r`. Differences in
//! conventions:
//! * one-sided: one aggregation of the thresholds at tau = 1 − alpha (the reference
//!   aggregates lower and upper bounds at alpha/2 and 1 − alpha/2);
//! * the experts are cuqds' `aci` (conformal quantile of all past scores, or of a
//!   trailing `window`), where the reference's ACP refits its model and takes numpy's
//!   linear quantile of a sliding calibration set;
//! * infinite expert thresholds become the largest finite score seen, where the
//!   reference substitutes the constant 1000 (−1000 or −100 for the lower bounds);
//! * its default grid is 8 values (DtACI's); the paper's grid is `gammas: [0,
//!   0.000005, 0.00005, 0.0001, …, 0.09]` (30 values);
//! * R sums in extended precision (`sum`) and BLAS (`%*%`); here every sum runs in
//!   expert order in f64.
use super::order_stats::ScoreStore;
use cuqds_contract::{defaults, is_miss, Calibrator, Plugin};
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "AgACI (Zaffran et al. 2022): BOA aggregation of ACI experts over a grid of gammas",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.require(
            "gammas",
            !p.gammas.is_empty() && p.gammas.iter().all(|g| g.is_finite() && *g >= 0.0),
            "a non-empty list of finite numbers >= 0",
            format!("{:?}", p.gammas),
        );
        if let Some(w) = p.window {
            c.at_least("window", w, 1);
        }
        c.finish()?;
        Ok(Box::new(AgAci::new(ctx.alpha, &p)))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Step sizes of the ACI experts.
    pub gammas: Vec<f64>,
    /// Trailing window of past scores; null = all past scores.
    pub window: Option<usize>,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            gammas: (0..8).map(|k| 0.001 * f64::powi(2.0, k)).collect(),
            window: None,
        }
    }
}

/// `R/BOA.R` of opera for one stream, step by step.
#[derive(Debug, Clone)]
pub struct Boa {
    tau: f64,
    w0: Vec<f64>,
    /// eta_inv2 = Σ 2.2 r².
    eta_inv2: Vec<f64>,
    r_reg: Vec<f64>,
    big_r_reg: Vec<f64>,
    empty: bool,
}

impl Boa {
    pub fn new(k: usize, tau: f64) -> Self {
        Self {
            tau,
            w0: vec![1.0 / k as f64; k],
            eta_inv2: vec![0.0; k],
            r_reg: vec![0.0; k],
            big_r_reg: vec![0.0; k],
            empty: true,
        }
    }

    /// The weights p of the next step.
    pub fn weights(&self) -> Vec<f64> {
        let mut w = self.w0.clone();
        if !self.empty {
            let nz: Vec<usize> = (0..w.len()).filter(|&k| self.eta_inv2[k] > 0.0).collect();
            let aux: Vec<f64> = nz
                .iter()
                .map(|&k| {
                    -self.eta_inv2[k].ln() / 2.0
                        + self.w0[k].ln()
                        + self.big_r_reg[k] / self.eta_inv2[k].sqrt()
                })
                .collect();
            let max = aux.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let w0_sum = nz.iter().fold(0.0, |s, &k| s + self.w0[k]);
            let e_sum = aux.iter().fold(0.0, |s, a| s + (a - max).exp());
            for (&k, a) in nz.iter().zip(&aux) {
                w[k] = w0_sum * (a - max).exp() / e_sum;
            }
        }
        let total = w.iter().fold(0.0, |s, w| s + w);
        w.iter().map(|w| w / total).collect()
    }

    /// Observe y after predicting `pred` from `experts`.
    pub fn update(&mut self, experts: &[f64], pred: f64, y: f64) {
        let grad = (y < pred) as u8 as f64 - self.tau;
        let lpred = grad * pred;
        for (k, &x) in experts.iter().enumerate() {
            let r = lpred - grad * x;
            self.eta_inv2[k] += 2.2 * (r * r);
            if self.eta_inv2[k] > 0.0 {
                self.empty = false;
                self.r_reg[k] = r - (r * r) / self.eta_inv2[k].sqrt();
            }
        }
        for (big, r) in self.big_r_reg.iter_mut().zip(&self.r_reg) {
            *big += r;
        }
    }
}

#[derive(Debug, Clone)]
pub struct AgAci {
    alpha: f64,
    gammas: Vec<f64>,
    levels: Vec<f64>,
    scores: ScoreStore,
    /// The experts' own thresholds (their misses) and the finite ones aggregated.
    raw: Vec<f64>,
    finite: Vec<f64>,
    boa: Boa,
    q: f64,
}

impl AgAci {
    pub fn new(alpha: f64, p: &Params) -> Self {
        let k = p.gammas.len();
        let mut c = Self {
            alpha,
            gammas: p.gammas.clone(),
            levels: vec![alpha; k],
            scores: ScoreStore::new(p.window),
            raw: vec![0.0; k],
            finite: vec![0.0; k],
            boa: Boa::new(k, 1.0 - alpha),
            q: 0.0,
        };
        c.refresh();
        c
    }

    /// Expert thresholds and the aggregate for the next step.
    fn refresh(&mut self) {
        let top = self.scores.max_finite().unwrap_or(0.0);
        for k in 0..self.levels.len() {
            let x = self.scores.conformal_quantile(self.levels[k]);
            self.raw[k] = x;
            self.finite[k] = if x == f64::INFINITY {
                top
            } else if x == f64::NEG_INFINITY {
                0.0
            } else {
                x
            };
        }
        let p = self.boa.weights();
        self.q = self.finite.iter().zip(&p).fold(0.0, |s, (x, p)| s + x * p);
    }
}

impl Calibrator for AgAci {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn update(&mut self, score: f64) {
        self.boa.update(&self.finite, self.q, score);
        for k in 0..self.levels.len() {
            let err = is_miss(score, self.raw[k]) as u8 as f64;
            self.levels[k] += self.gammas[k] * (self.alpha - err);
        }
        self.scores.push(score);
        self.refresh();
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrators::online_conformal::{
        assert_same_bits, reference_stream, run_reference_stream,
    };

    /// A transcription of `BOA` in Dralliag/opera, `R/BOA.R`, with `loss.gradient =
    /// TRUE`, the pinball loss at `tau` (`R/loss.R`: `gradient_pinball(x, y, tau) =
    /// (y < x) - tau`, `loss(x, y, pred, ..., loss.gradient = TRUE) =
    /// gradient(pred, y) * x`), uniform `w0 = 1/N` and every expert awake, over
    /// experts given as a T × N matrix; R's vector operations are written as loops in
    /// index order.
    // Index loops and literal factors as the reference writes them.
    #[allow(clippy::needless_range_loop, clippy::neg_multiply, clippy::identity_op)]
    fn boa_r(y: &[f64], experts: &[Vec<f64>], tau: f64) -> Vec<f64> {
        let n = experts[0].len();
        let w0 = vec![1.0 / n as f64; n];
        let mut r_reg_total = vec![0.0f64; n];
        let mut eta_inv2 = vec![0.0f64; n];
        let mut r_reg = vec![0.0f64; n];
        let mut idx_nonzero: Vec<bool> = eta_inv2.iter().map(|e| *e > 0.0).collect();
        let mut empty = idx_nonzero.iter().all(|b| !b);
        let mut prediction = Vec::new();
        for t in 0..y.len() {
            let mut w = w0.clone();
            if !empty {
                let ks: Vec<usize> = (0..n).filter(|&k| idx_nonzero[k]).collect();
                let r_aux: Vec<f64> = ks
                    .iter()
                    .map(|&k| {
                        -eta_inv2[k].ln() / 2.0 + w0[k].ln() + r_reg_total[k] / eta_inv2[k].sqrt()
                    })
                    .collect();
                let r_max = r_aux.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let mut sum_w0 = 0.0;
                for &k in &ks {
                    sum_w0 += w0[k];
                }
                let mut sum_e = 0.0;
                for a in &r_aux {
                    sum_e += (a - r_max).exp();
                }
                for (i, &k) in ks.iter().enumerate() {
                    w[k] = sum_w0 * (r_aux[i] - r_max).exp() / sum_e;
                }
            }
            let mut sum_w = 0.0;
            for k in 0..n {
                sum_w += 1.0 * w[k];
            }
            let p: Vec<f64> = (0..n).map(|k| 1.0 * w[k] / sum_w).collect();
            let mut pred = 0.0;
            for k in 0..n {
                pred += experts[t][k] * p[k];
            }
            prediction.push(pred);
            let g = (y[t] < pred) as i32 as f64 - tau;
            let lpred = g * pred;
            let r: Vec<f64> = (0..n).map(|k| 1.0 * (lpred - g * experts[t][k])).collect();
            for k in 0..n {
                eta_inv2[k] += 2.2 * r[k].powi(2);
            }
            idx_nonzero = eta_inv2.iter().map(|e| *e > 0.0).collect();
            if empty {
                empty = idx_nonzero.iter().all(|b| !b);
            }
            if !empty {
                for k in 0..n {
                    if idx_nonzero[k] {
                        r_reg[k] = r[k] - r[k].powi(2) / eta_inv2[k].sqrt();
                    }
                }
            }
            for k in 0..n {
                r_reg_total[k] += r_reg[k];
            }
        }
        prediction
    }

    /// The ACI experts of AgACI as the module docs define them (`aci`'s conformal
    /// quantile over all past scores, infinite thresholds replaced), by sorting.
    // Index loops and literal factors as the reference writes them.
    #[allow(clippy::needless_range_loop, clippy::neg_multiply, clippy::identity_op)]
    fn aci_experts(scores: &[f64], gammas: &[f64], alpha: f64) -> Vec<Vec<f64>> {
        let mut levels = vec![alpha; gammas.len()];
        let mut past: Vec<f64> = Vec::new();
        let mut out = Vec::new();
        for &s in scores {
            let mut sorted = past.clone();
            sorted.sort_by(f64::total_cmp);
            let top = sorted
                .iter()
                .rev()
                .find(|x| x.is_finite())
                .copied()
                .unwrap_or(0.0);
            let raw: Vec<f64> = levels
                .iter()
                .map(|&a| {
                    if a >= 1.0 {
                        return f64::NEG_INFINITY;
                    }
                    if a <= 0.0 {
                        return f64::INFINITY;
                    }
                    let rank = crate::calibrators::split_cp::conformal_rank(sorted.len(), a);
                    sorted.get(rank - 1).copied().unwrap_or(f64::INFINITY)
                })
                .collect();
            out.push(
                raw.iter()
                    .map(|&x| {
                        if x == f64::INFINITY {
                            top
                        } else if x == f64::NEG_INFINITY {
                            0.0
                        } else {
                            x
                        }
                    })
                    .collect(),
            );
            for (l, (g, x)) in levels.iter_mut().zip(gammas.iter().zip(&raw)) {
                *l += g * (alpha - if s > *x { 1.0 } else { 0.0 });
            }
            past.push(s);
        }
        out
    }

    #[test]
    fn matches_the_transcription_of_boa_r() {
        let (val, test) = reference_stream();
        let all: Vec<f64> = val.iter().chain(&test).copied().collect();
        let gammas = Params::default().gammas;
        let experts = aci_experts(&all, &gammas, 0.1);
        let want = boa_r(&all, &experts, 0.9);
        assert_same_bits(&run_reference_stream("agaci", "{}"), &want[val.len()..]);
        // The paper's 30-value grid (with gamma = 0, a fixed expert).
        let paper = "{gammas: [0, 0.000005, 0.00005, 0.0001, 0.0002, 0.0003, 0.0004, 0.0005, 0.0006, 0.0007, 0.0008, 0.0009, 0.001, 0.002, 0.003, 0.004, 0.005, 0.006, 0.007, 0.008, 0.009, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09]}";
        let grid: Vec<f64> = serde_yaml::from_str::<Params>(paper).unwrap().gammas;
        let want = boa_r(&all, &aci_experts(&all, &grid, 0.1), 0.9);
        assert_same_bits(&run_reference_stream("agaci", paper), &want[val.len()..]);
    }
}
