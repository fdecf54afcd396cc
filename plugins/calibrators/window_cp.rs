//! `window_cp`: split conformal prediction over a trailing window of recent scores
//! (SPEC §6). q_t = the ceil((n + 1)(1 − alpha))-th smallest of the last n ≤ W
//! observed scores; +inf when that rank exceeds n. The window is filled by the
//! validation stream and then slides over the test stream, so the test starts from
//! the last W validation scores. O(log W) per step (order-statistics treap).
use super::order_stats::ScoreStore;
use cuqds_contract::{defaults, Calibrator, Plugin};
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "split conformal over a trailing window of the last W observed scores",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("window", p.window, 1);
        c.finish()?;
        Ok(Box::new(WindowCp::new(ctx.alpha, p.window)))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Number of most recent scores the quantile is taken over.
    pub window: usize,
}

impl Default for Params {
    fn default() -> Self {
        Self { window: 1000 }
    }
}

#[derive(Debug, Clone)]
pub struct WindowCp {
    alpha: f64,
    scores: ScoreStore,
    q: f64,
}

impl WindowCp {
    pub fn new(alpha: f64, window: usize) -> Self {
        Self {
            alpha,
            scores: ScoreStore::new(Some(window)),
            q: f64::INFINITY,
        }
    }
}

impl Calibrator for WindowCp {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn update(&mut self, score: f64) {
        self.scores.push(score);
        self.q = self.scores.conformal_quantile(self.alpha);
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrators::split_cp::{conformal_rank, kth_smallest};

    #[test]
    fn equals_split_cp_on_the_trailing_window() {
        let scores: Vec<f64> = (0..3000).map(|i| ((i * 7919) % 1009) as f64).collect();
        let w = 250;
        let mut c = WindowCp::new(0.1, w);
        for (t, &s) in scores.iter().enumerate() {
            let lo = t.saturating_sub(w);
            let mut win = scores[lo..t].to_vec();
            let want = kth_smallest(&mut win, conformal_rank(t - lo, 0.1));
            assert_eq!(c.threshold(), want, "step {t}");
            c.update(s);
        }
    }
}
