//! `quantile_tracker`: the "P" part of conformal PID control (Angelopoulos, Candès &
//! Tibshirani, "Conformal PID Control for Time Series Prediction", NeurIPS 2023;
//! SPEC §6): q_{t+1} = q_t + eta_t (e_t − alpha), with e_t = 1{s_t > q_t}.
//!
//! Step sizes (`step`):
//! * `range` (default): eta_t = lr · (max − min) of the finite scores in a trailing
//!   window of `window` steps (the paper's scale-adaptive choice; it makes the rule
//!   scale-equivariant when q0 scales with the scores). Which steps the window holds
//!   is `step_window`:
//!   - `inclusive` (default): s_{t−W+1} .. s_t, the current score included (at t = 0
//!     a window of one score, range 0, so the first step does not move q);
//!   - `exclusive`: s_{t−W} .. s_{t−1}, the scores *before* the current one, and the
//!     raw lr at t = 0 where there are none. This is the convention of the authors'
//!     reference code (`conformal-time-series`, `core/methods.py`, where
//!     `lr_t = lr · (max − min)(scores[max(t − W, 0) : t])` for t > 0, else `lr`); with
//!     `q0: 0` (the reference starts at q = 0) it reproduces that code's sequence
//!     step for step (its window length is its `T_burnin`). That first raw lr is in
//!     score units, so this convention is not exactly scale-equivariant;
//! * `fixed`: eta_t = lr;
//! * `decaying`: eta_t = lr · t^-0.6 (t = 1, 2, … counts every step seen, validation
//!   included).
//!
//! `step_window` only matters for `range`. The default stays `inclusive`: it is the
//! rule SPEC §6 states and every committed result used, so the regression baseline
//! and published numbers stay bit-identical. `exclusive` chooses eta_t from the past
//! only (before s_t is seen, the usual condition of adaptive-step online learning) and
//! is what people comparing against the reference code expect; the inclusive window
//! lets a large missed score enlarge its own upward step, and covers slightly more.
//! Measured with `cuqds calibrate` (alpha 0.1, 2000 validation + 10^4 test steps):
//! coverage 0.8986 (inclusive) vs 0.8969 (exclusive) on exponential scores with a
//! drifting log-scale and a ×3 shift, 0.9007 vs 0.8993 on i.i.d. exponential scores.
//! A window whose scores are all non-finite has range 0 under both conventions.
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

/// Which scores the `range` step's window holds (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepWindow {
    /// s_{t−W+1} .. s_t: the current score included (SPEC §6, the default).
    Inclusive,
    /// s_{t−W} .. s_{t−1}, raw lr at t = 0: the reference code's convention.
    Exclusive,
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
    /// `inclusive` (default: the window ends at the current score) or `exclusive`
    /// (it ends at the previous one, as in the reference code); `range` only.
    pub step_window: StepWindow,
    /// Initial threshold before the validation stream.
    pub q0: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            lr: 0.05,
            step: StepRule::Range,
            window: 100,
            step_window: StepWindow::Inclusive,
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
    exclusive: bool,
    t: u64,
}

impl StepSize {
    pub fn new(rule: StepRule, lr: f64, window: usize, step_window: StepWindow) -> Self {
        Self {
            rule,
            lr,
            range: (rule == StepRule::Range).then(|| WindowRange::new(window)),
            exclusive: step_window == StepWindow::Exclusive,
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
                if self.exclusive {
                    // The range of the scores before this one, read before pushing it;
                    // the first step has none, and the reference then uses lr itself.
                    let eta = if self.t == 1 {
                        self.lr
                    } else {
                        self.lr * r.range()
                    };
                    r.push(score);
                    eta
                } else {
                    r.push(score);
                    self.lr * r.range()
                }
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
            step: StepSize::new(p.step, p.lr, p.window, p.step_window),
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

    fn run(p: &Params, alpha: f64, scores: &[f64]) -> Vec<f64> {
        let mut c = QuantileTracker::new(alpha, p);
        let mut q: Vec<f64> = scores
            .iter()
            .map(|&s| {
                let q = c.threshold();
                c.update(s);
                q
            })
            .collect();
        q.push(c.threshold());
        q
    }

    fn range_params(lr: f64, window: usize, step_window: StepWindow, q0: f64) -> Params {
        Params {
            lr,
            step: StepRule::Range,
            window,
            step_window,
            q0,
        }
    }

    /// A deterministic exponential stream whose scale triples halfway (a shift).
    fn stream(n: usize) -> Vec<f64> {
        crate::calibrators::suite::shifted_exponential(n, 0x9E37_79B9_7F4A_7C15u64)
    }

    /// max − min of a slice of finite scores (0 for one score).
    fn naive_range(win: &[f64]) -> f64 {
        let hi = win.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let lo = win.iter().copied().fold(f64::INFINITY, f64::min);
        hi - lo
    }

    /// The reference code's loop (`core/methods.py`, one step ahead, no integrator,
    /// no scorecaster) transcribed literally: lr_t = lr · range(scores[max(t − W, 0)
    /// .. t]) for t > 0, lr at t = 0; covered = q_t >= s_t; grad = alpha if covered
    /// else −(1 − alpha); q_{t+1} = q_t − lr_t · grad. Returns q_0 .. q_T.
    fn reference(scores: &[f64], alpha: f64, lr: f64, w: usize, q0: f64) -> Vec<f64> {
        let mut q = vec![q0];
        for t in 0..scores.len() {
            let lr_t = if t > 0 {
                lr * naive_range(&scores[t.saturating_sub(w)..t])
            } else {
                lr
            };
            let grad = if q[t] >= scores[t] {
                alpha
            } else {
                -(1.0 - alpha)
            };
            q.push(q[t] - lr_t * grad);
        }
        q
    }

    /// Today's rule (the default), written out naively: the window ends at s_t.
    fn inclusive_naive(scores: &[f64], alpha: f64, lr: f64, w: usize, q0: f64) -> Vec<f64> {
        let mut q = vec![q0];
        for t in 0..scores.len() {
            let eta = lr * naive_range(&scores[(t + 1).saturating_sub(w)..=t]);
            let e = if scores[t] > q[t] { 1.0 } else { 0.0 };
            q.push(q[t] + eta * (e - alpha));
        }
        q
    }

    const HAND: [f64; 8] = [2.0, 0.5, 3.0, 1.0, 0.0, 4.0, 1.5, 0.2];

    /// alpha 0.1, lr 0.1, W = 3, q0 = 0, the window before s_t:
    /// t=0 raw lr 0.1, miss → 0.09; t=1 range{2} = 0, q stays; t=2 range{2, .5} = 1.5,
    /// miss → 0.09 + 0.135; t=3 range{2, .5, 3} = 2.5, miss → 0.45; t=4 range{.5, 3, 1}
    /// = 2.5, covered → 0.425; t=5 range{3, 1, 0} = 3, miss → 0.695; t=6 range{1, 0, 4}
    /// = 4, miss → 1.055; t=7 range{0, 4, 1.5} = 4, covered → 1.015.
    #[test]
    fn exclusive_window_matches_the_hand_computed_reference_sequence() {
        let want = [0.0, 0.09, 0.09, 0.225, 0.45, 0.425, 0.695, 1.055, 1.015];
        let p = range_params(0.1, 3, StepWindow::Exclusive, 0.0);
        let got = run(&p, 0.1, &HAND);
        assert_eq!(got.len(), want.len());
        for (t, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() < 1e-12, "step {t}: {g} vs {w}");
        }
    }

    /// The same stream under the default (window ending at s_t): t=0 range{2} = 0;
    /// t=1 range{2, .5} = 1.5, miss → 0.135; t=2 2.5 → 0.36; t=3 range{.5, 3, 1} = 2.5,
    /// miss → 0.585; t=4 range{3, 1, 0} = 3, covered → 0.555; t=5 range{1, 0, 4} = 4,
    /// miss → 0.915; t=6 range{0, 4, 1.5} = 4, miss → 1.275; t=7 range{4, 1.5, .2}
    /// = 3.8, covered → 1.237.
    #[test]
    fn inclusive_window_matches_the_hand_computed_sequence() {
        let want = [0.0, 0.0, 0.135, 0.36, 0.585, 0.555, 0.915, 1.275, 1.237];
        let p = range_params(0.1, 3, StepWindow::Inclusive, 0.0);
        let got = run(&p, 0.1, &HAND);
        for (t, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() < 1e-12, "step {t}: {g} vs {w}");
        }
    }

    /// Bit for bit against the literal reference loop on a long shifted stream, for
    /// several windows (W = 1 makes the step lr · 0 after the first step).
    #[test]
    fn exclusive_window_reproduces_the_reference_loop_bit_for_bit() {
        let s = stream(3000);
        for (w, lr, alpha) in [(100, 0.05, 0.1), (7, 0.2, 0.05), (1, 0.1, 0.3)] {
            let p = range_params(lr, w, StepWindow::Exclusive, 0.0);
            let got = run(&p, alpha, &s);
            let want = reference(&s, alpha, lr, w, 0.0);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "window {w}");
        }
    }

    /// The defaults are today's rule (window ending at s_t, q0 = 1), bit for bit, and
    /// differ from the reference convention on the same stream.
    #[test]
    fn default_is_the_inclusive_rule_bit_for_bit() {
        let s = stream(3000);
        let d = Params::default();
        assert_eq!(d.step_window, StepWindow::Inclusive);
        let got = run(&d, 0.1, &s);
        let want = inclusive_naive(&s, 0.1, d.lr, d.window, d.q0);
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&want));
        assert_ne!(got, reference(&s, 0.1, d.lr, d.window, d.q0));
    }

    #[test]
    fn infinite_scores_do_not_poison_the_step() {
        for step_window in [StepWindow::Inclusive, StepWindow::Exclusive] {
            let p = Params {
                step_window,
                ..Params::default()
            };
            let mut c = QuantileTracker::new(0.1, &p);
            for s in [1.0, f64::INFINITY, 3.0, f64::NAN, 0.5] {
                c.update(s);
                assert!(c.threshold().is_finite());
            }
        }
    }
}
