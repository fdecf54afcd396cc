//! `p_control`: the CUQDS conformal P-control rule (paper Algorithms 1–2, SPEC §6).
//!
//! q0 = 1; after each step s_t joins S and e_t = 1{s_t > q_{t-1}} joins E, then
//! eta = beta · max(S) and q_t = q_{t-1} + eta · (mean(E) − alpha). S and E include the
//! validation steps. O(1) per step: a running max and a running error count.
use cuqds_contract::{defaults, Calibrator, Plugin};
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "CUQDS P-control: q += beta*max(S)*(mean(E) - alpha), S and E from validation on",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.positive("beta", p.beta);
        c.require("q0", p.q0.is_finite(), "a finite number", p.q0);
        c.finish()?;
        Ok(Box::new(PControl::new(ctx.alpha, p.beta, p.q0)))
    },
};

#[derive(Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Gain: the step is beta times the largest score seen.
    pub beta: f64,
    /// Initial threshold (the paper starts from 1).
    pub q0: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            beta: 0.01,
            q0: 1.0,
        }
    }
}

#[derive(Debug, Clone)]
pub struct PControl {
    alpha: f64,
    beta: f64,
    q: f64,
    max_score: f64,
    errors: u64,
    steps: u64,
}

impl PControl {
    pub fn new(alpha: f64, beta: f64, q0: f64) -> Self {
        Self {
            alpha,
            beta,
            q: q0,
            max_score: f64::NEG_INFINITY,
            errors: 0,
            steps: 0,
        }
    }

    #[inline(always)]
    fn step(&mut self, score: f64) {
        self.errors += cuqds_contract::is_miss(score, self.q) as u64;
        self.steps += 1;
        // An infinite score would make eta infinite and q NaN on the next 0·inf;
        // it still counts as a miss but does not enter the step size.
        if score.is_finite() && score > self.max_score {
            self.max_score = score;
        }
        let eta = self.beta * self.max_score.max(0.0);
        let mean_e = self.errors as f64 / self.steps as f64;
        self.q += eta * (mean_e - self.alpha);
    }
}

impl Calibrator for PControl {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn update(&mut self, score: f64) {
        self.step(score);
    }
    /// Same arithmetic as [`PControl::step`], bit for bit, arranged for speed: both
    /// candidate means E/n and (E+1)/n are computed from the previous error count, so
    /// the division no longer waits for this step's comparison with q (the loop-carried
    /// dependency is then compare → select → multiply-add).
    fn run(&mut self, scores: &[f64], thresholds: &mut Vec<f64>) {
        thresholds.reserve(scores.len());
        let (alpha, beta) = (self.alpha, self.beta);
        let (mut q, mut errors, mut steps, mut max) =
            (self.q, self.errors, self.steps, self.max_score);
        for &s in scores {
            thresholds.push(q);
            steps += 1;
            let (e, n) = (errors as f64, steps as f64);
            let (m0, m1) = (e / n, (e + 1.0) / n);
            if s.is_finite() && s > max {
                max = s;
            }
            let eta = beta * max.max(0.0);
            let miss = cuqds_contract::is_miss(s, q);
            errors += miss as u64;
            q += eta * (if miss { m1 } else { m0 } - alpha);
        }
        (self.q, self.errors, self.steps, self.max_score) = (q, errors, steps, max);
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The rule as written in the paper, recomputing max(S) and mean(E) from the full
    /// lists at every step.
    fn naive(alpha: f64, beta: f64, scores: &[f64]) -> Vec<f64> {
        let (mut q, mut s_set, mut e_set, mut out) = (1.0f64, Vec::new(), Vec::new(), Vec::new());
        for &s in scores {
            out.push(q);
            e_set.push(if s > q { 1.0 } else { 0.0 });
            s_set.push(s);
            let max = s_set.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let mean = e_set.iter().sum::<f64>() / e_set.len() as f64;
            q += beta * max * (mean - alpha);
        }
        out
    }

    proptest! {
        #[test]
        fn equals_naive_reference(scores in proptest::collection::vec(0.0f64..10.0, 1..400),
                                  alpha in 0.01f64..0.5, beta in 0.001f64..0.5) {
            let mut c = PControl::new(alpha, beta, 1.0);
            let mut q = Vec::new();
            c.run(&scores, &mut q);
            prop_assert_eq!(q, naive(alpha, beta, &scores));
        }
    }

    #[test]
    fn run_and_update_agree() {
        let scores: Vec<f64> = (0..100).map(|i| ((i * 37) % 11) as f64 / 3.0).collect();
        let mut a = PControl::new(0.1, 0.05, 1.0);
        let mut b = a.clone();
        let mut qa = Vec::new();
        a.run(&scores, &mut qa);
        let qb: Vec<f64> = scores
            .iter()
            .map(|&s| {
                let q = b.threshold();
                b.update(s);
                q
            })
            .collect();
        assert_eq!(qa, qb);
    }

    #[test]
    fn infinite_score_never_makes_nan() {
        let mut c = PControl::new(0.1, 0.1, 1.0);
        for s in [1.0, f64::INFINITY, 2.0, f64::INFINITY] {
            c.update(s);
            assert!(!c.threshold().is_nan());
        }
    }
}
