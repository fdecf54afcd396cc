//! `quantile_tracker`: the "P" part of conformal PID control (Angelopoulos, Candès &
//! Tibshirani, "Conformal PID Control for Time Series Prediction", NeurIPS 2023;
//! SPEC §6): q_{t+1} = q_t + eta_t (e_t − alpha), with e_t = 1{s_t > q_t}.
//!
//! Step sizes (`step`):
//! * `range` (default): eta_t = lr · (max − min) of the finite scores in a trailing
//!   window of `window` steps (the paper's scale-adaptive choice; it makes the rule
//!   scale-equivariant when q0 scales with the scores);
//! * `fixed`: eta_t = lr;
//! * `decaying`: eta_t = lr · t^-0.6 (t = 1, 2, … counts every step seen, validation
//!   included).
//!
//! It runs from q0 through the validation stream and continues on the test stream.
//! O(1) per step. With a fixed step and scores in [0, B] the tracker guarantees
//! |Σ_{t≤T}(e_t − alpha)| ≤ (B + eta)/eta for every T when q0 ∈ [0, B].
use super::order_stats::WindowRange;
use cuqds_contract::{defaults, is_miss, Calibrator, Plugin};
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "quantile tracker (conformal PID's P term): q += eta_t (e_t - alpha), eta fixed, windowed range or decaying",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.positive("lr", p.lr);
        c.at_least("window", p.window, 1);
        c.require("q0", p.q0.is_finite(), "a finite number", p.q0);
        c.finish()?;
        Ok(Box::new(QuantileTracker::new(ctx.alpha, &p)))
    },
};

/// How the step size eta_t is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepRule {
    Fixed,
    Range,
    Decaying,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Learning rate (multiplies the window range, or is eta itself when `fixed`).
    pub lr: f64,
    /// `range` (default), `fixed` or `decaying`.
    pub step: StepRule,
    /// Trailing window of the `range` step size.
    pub window: usize,
    /// Initial threshold before the validation stream.
    pub q0: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            lr: 0.05,
            step: StepRule::Range,
            window: 100,
            q0: 1.0,
        }
    }
}

/// The step-size schedule, shared with `pid`.
#[derive(Debug, Clone)]
pub struct StepSize {
    rule: StepRule,
    lr: f64,
    range: Option<WindowRange>,
    t: u64,
}

impl StepSize {
    pub fn new(rule: StepRule, lr: f64, window: usize) -> Self {
        Self {
            rule,
            lr,
            range: (rule == StepRule::Range).then(|| WindowRange::new(window)),
            t: 0,
        }
    }

    /// Record the score of the current step and return the step size for its update.
    /// Always finite and >= 0.
    #[inline]
    pub fn observe(&mut self, score: f64) -> f64 {
        self.t += 1;
        match self.rule {
            StepRule::Fixed => self.lr,
            StepRule::Decaying => self.lr * (self.t as f64).powf(-0.6),
            StepRule::Range => {
                let r = self.range.as_mut().expect("range rule has a window");
                r.push(score);
                self.lr * r.range()
            }
        }
    }
}

#[derive(Debug, Clone)]
pub struct QuantileTracker {
    alpha: f64,
    q: f64,
    step: StepSize,
}

impl QuantileTracker {
    pub fn new(alpha: f64, p: &Params) -> Self {
        Self {
            alpha,
            q: p.q0,
            step: StepSize::new(p.step, p.lr, p.window),
        }
    }
}

impl Calibrator for QuantileTracker {
    fn threshold(&self) -> f64 {
        self.q
    }
    #[inline]
    fn update(&mut self, score: f64) {
        let e = is_miss(score, self.q) as u8 as f64;
        let eta = self.step.observe(score);
        self.q += eta * (e - self.alpha);
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_step_moves_by_eta() {
        let p = Params {
            lr: 0.5,
            step: StepRule::Fixed,
            ..Params::default()
        };
        let mut c = QuantileTracker::new(0.1, &p);
        c.update(2.0); // miss: q = 1 + 0.5 * 0.9
        assert!((c.threshold() - 1.45).abs() < 1e-12);
        c.update(0.0); // covered: q -= 0.05
        assert!((c.threshold() - 1.40).abs() < 1e-12);
    }

    #[test]
    fn infinite_scores_do_not_poison_the_step() {
        let mut c = QuantileTracker::new(0.1, &Params::default());
        for s in [1.0, f64::INFINITY, 3.0, f64::NAN, 0.5] {
            c.update(s);
            assert!(c.threshold().is_finite());
        }
    }
}
