//! `nexcp`: non-exchangeable split conformal prediction (Barber, Candès, Ramdas &
//! Tibshirani, "Conformal Prediction Beyond Exchangeability", Ann. Statist. 2023;
//! SPEC §6), as the online baseline of salesforce/online_conformal.
//!
//! The threshold is the weighted (1 − alpha) quantile of all past scores (validation
//! included), score i of n weighted gamma^(n − 1 − i): the smallest stored score v
//! with W(scores ≤ v)/W ≥ 1 − alpha. The default gamma = 1 − alpha/4 (0.975 at
//! alpha 0.1) is the reference's `coverage + 3 (1 − coverage)/4`. Barber et al.'s
//! bound: coverage ≥ 1 − alpha − Σ_i w̃_i d_TV(R, R^i), so it is exact only for
//! exchangeable scores; on a shift it adapts at the speed 1/(1 − gamma) (≈ 40 steps).
//! The threshold is a stored score: finite whenever the scores are (0 before any).
//!
//! Reference: salesforce/online_conformal, `online_conformal/nex_conformal.py`
//! (`NExConformal`: the quantile of `utils.quantile` with weights
//! exp(ln gamma · age)), transcribed in the test `matches_the_transcription_of_nex_conformal_py`.
//! Differences in conventions:
//! * scores whose weight gamma^age drops below `min_weight` (default 1e-18) are
//!   forgotten, which keeps a step O(M) with M = ln(min_weight)/ln(gamma) (1638 at
//!   gamma 0.975) instead of the reference's O(n log n) over the whole past; the
//!   forgotten mass is below min_weight/(1 − gamma) of the total;
//! * the weighted CDF is accumulated from the largest score down and the total in
//!   age order, where the reference takes a cumulative sum from the smallest up. Both
//!   only decide which order statistic is the threshold, so thresholds agree unless a
//!   cumulative weight lies within rounding of 1 − alpha;
//! * validation scores are stored as they come (the reference's driver first removes
//!   calibration outliers with a z-score ≥ 5); a NaN score is stored as +inf (the
//!   reference drops it).
use super::order_stats::sanitize;
use cuqds_contract::{defaults, Calibrator, Plugin};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "NExCP (Barber et al. 2023): weighted quantile of past scores with weights gamma^age",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        if let Some(g) = p.gamma {
            c.between("gamma", g, 0.0, 1.0);
        }
        c.between("min_weight", p.min_weight, 0.0, 1.0);
        c.finish()?;
        Ok(Box::new(NexCp::new(ctx.alpha, &p)))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Weight decay per step; null = 1 − alpha/4 (the reference's choice).
    pub gamma: Option<f64>,
    /// Scores whose weight gamma^age is below this are forgotten.
    pub min_weight: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            gamma: None,
            min_weight: 1e-18,
        }
    }
}

#[derive(Debug, Clone)]
pub struct NexCp {
    coverage: f64,
    /// pw[age] = exp(ln gamma · age), as the reference computes its weights.
    pw: Vec<f64>,
    /// total[n] = pw[0] + … + pw[n − 1].
    total: Vec<f64>,
    /// Stored scores by (value, step), ascending.
    sorted: Vec<(f64, u64)>,
    /// Stored scores by age, oldest first.
    recent: VecDeque<(f64, u64)>,
    step: u64,
    q: f64,
}

impl NexCp {
    pub fn new(alpha: f64, p: &Params) -> Self {
        let coverage = 1.0 - alpha;
        let gamma = p.gamma.unwrap_or(coverage + 3.0 * (1.0 - coverage) / 4.0);
        let m = (p.min_weight.ln() / gamma.ln()).ceil().max(1.0) as usize;
        let ln_g = gamma.ln();
        let pw: Vec<f64> = (0..m).map(|age| (ln_g * age as f64).exp()).collect();
        let mut total = vec![0.0];
        for w in &pw {
            total.push(total.last().unwrap() + w);
        }
        Self {
            coverage,
            pw,
            total,
            sorted: Vec::new(),
            recent: VecDeque::new(),
            step: 0,
            q: 0.0,
        }
    }

    /// The smallest stored score v with (cumulative weight up to v)/W ≥ coverage,
    /// found from the top: step down while the score below still qualifies.
    fn quantile(&self) -> f64 {
        let n = self.sorted.len();
        if n == 0 {
            return 0.0;
        }
        let w = self.total[n];
        let newest = self.step - 1;
        let mut above = 0.0;
        let mut j = n - 1;
        while j > 0 {
            let (_, seq) = self.sorted[j];
            let wj = self.pw[(newest - seq) as usize];
            if (w - above - wj) / w >= self.coverage {
                above += wj;
                j -= 1;
            } else {
                break;
            }
        }
        self.sorted[j].0
    }
}

impl Calibrator for NexCp {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn update(&mut self, score: f64) {
        let entry = (sanitize(score), self.step);
        let cmp = |a: &(f64, u64), b: &(f64, u64)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        if self.recent.len() == self.pw.len() {
            let old = self.recent.pop_front().expect("a full window");
            let i = self
                .sorted
                .binary_search_by(|e| cmp(e, &old))
                .expect("stored");
            self.sorted.remove(i);
        }
        let i = self
            .sorted
            .binary_search_by(|e| cmp(e, &entry))
            .unwrap_or_else(|i| i);
        self.sorted.insert(i, entry);
        self.recent.push_back(entry);
        self.step += 1;
        self.q = self.quantile();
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

    /// A transcription of `NExConformal.quantile` / `utils.quantile` with weights
    /// (salesforce/online_conformal, `online_conformal/nex_conformal.py` and
    /// `utils.py`) and of `SplitConformal.update` (every residual is appended): the
    /// whole past, sorted, cumulative weights from the smallest up, `searchsorted`.
    // Index loops and literal factors as the reference writes them.
    #[allow(clippy::needless_range_loop, clippy::neg_multiply, clippy::identity_op)]
    fn nex_conformal_py(calib: &[f64], test: &[f64], coverage: f64) -> Vec<f64> {
        let gamma = coverage + 3.0 * (1.0 - coverage) / 4.0;
        let mut residuals: Vec<f64> = calib.to_vec();
        let mut out = Vec::new();
        for &s in test {
            let n = residuals.len();
            let q = if n == 0 {
                0.0
            } else {
                // weights = np.exp(np.log(self.gamma) * np.arange(len(arr) - 1, -1, -1))
                let weights: Vec<f64> = (0..n)
                    .map(|i| (gamma.ln() * (n - 1 - i) as f64).exp())
                    .collect();
                let arr: Vec<f64> = residuals.iter().map(|r| r.abs()).collect();
                let mut idx: Vec<usize> = (0..n).collect();
                idx.sort_by(|&a, &b| arr[a].total_cmp(&arr[b]));
                let mut cw = Vec::with_capacity(n);
                let mut acc = 0.0;
                for &i in &idx {
                    acc += weights[i];
                    cw.push(acc);
                }
                let last = cw[n - 1];
                let q_idx = cw
                    .iter()
                    .position(|c| c / last >= coverage)
                    .unwrap_or(n - 1);
                arr[idx[q_idx]]
            };
            out.push(q);
            residuals.push(s);
        }
        out
    }

    #[test]
    fn matches_the_transcription_of_nex_conformal_py() {
        let (val, test) = reference_stream();
        let want = nex_conformal_py(&val, &test, 1.0 - 0.1);
        assert_same_bits(&run_reference_stream("nexcp", "{}"), &want);
    }

    #[test]
    fn forgets_old_scores() {
        let mut c = NexCp::new(0.1, &Params::default());
        let m = c.pw.len();
        assert_eq!(m, 1638);
        for i in 0..3 * m {
            c.update((i % 17) as f64);
        }
        assert_eq!(c.sorted.len(), m);
        assert!(c.threshold() <= 16.0);
    }
}
