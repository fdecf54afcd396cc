//! `eci`: error-quantified conformal inference (Wu, Hu, Bao, Xia & Zou, "Error-quantified
//! Conformal Inference for Time Series", ICLR 2025; SPEC §6).
//!
//! A quantile tracker whose threshold gets an error-quantification term: with
//! x_t = s_t − q_t and f the sigmoid with slope c (f′(x) = c e^{−cx}/(1 + e^{−cx})²),
//!
//!   qt_{t+1} = qt_t + eta_t (e_t − alpha),   q_{t+1} = qt_{t+1} + eta_t · EQ_t,
//!
//! eta_t = lr · (max − min of the `window` scores before s_t), lr itself at t = 0 (the
//! tracker's `step_window: exclusive` rule). The EQ term is not accumulated: it is the
//! current step's only. `variant` chooses it:
//! * `basic` (the paper's ECI): EQ_t = x_t f′(x_t);
//! * `cutoff` (ECI-cutoff): the same, but 0 when |x_t| is below the window's range, and
//!   no update at all at the first step;
//! * `integral` (ECI-integral): EQ_t = Σ_{j<t} w_j x_j f′(x_j) / Σ_{j<t} w_j with
//!   w_j = `decay`^(t−1−j), the past steps' terms (not the current one).
//!
//! The threshold is always finite; by the paper's argument (the EQ term is bounded by
//! eta_t · max_x x f′(x) < eta_t/2 for c = 1 and the tracker's step is
//! proportional to the score range) the long-run miss rate tends to alpha; the suite
//! checks it on shifted streams. O(1) per step for every variant.
//!
//! Reference: creator-xi/Error-quantified-Conformal-Inference, `core/methods.py`
//! (`ECI`, `ECI_cutoff`, `ECI_integral`, with `ahead = 1` and `proportional_lr`),
//! transcribed in the test `matches_the_transcription_of_methods_py`. The validation
//! and test streams are one stream of the reference (it has no calibration stage).
//! Differences in conventions:
//! * `q0` (default 0, the reference's start) is the first threshold;
//! * non-finite scores take no part in the window's range (the reference's max − min
//!   would be inf or NaN and so would every later threshold);
//! * where the reference's EQ term is NaN — an infinite or NaN score, or
//!   |c x| beyond ~709 where e^{−cx} overflows — we use its limit 0;
//! * `cutoff`: the reference fixes its window at 100 whatever `T_burnin` says; here
//!   `window` (default 100) sets it for every variant;
//! * `integral`: the weighted mean is kept as two running sums (O(1) per step) where
//!   the reference recomputes it over the whole past with numpy's pairwise sums
//!   (O(t)); the thresholds agree within 1e-12 (relative), not bit for bit.
use super::order_stats::WindowRange;
use cuqds_contract::{defaults, is_miss, Calibrator, Plugin};
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "ECI (ICLR 2025): quantile tracker + eta_t (s-q) f'(s-q) error quantification (basic, cutoff, integral)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.positive("lr", p.lr);
        c.at_least("window", p.window, 1);
        c.positive("c", p.c);
        c.between("decay", p.decay, 0.0, 1.0);
        c.require("q0", p.q0.is_finite(), "a finite number", p.q0);
        c.finish()?;
        Ok(Box::new(Eci::new(ctx.alpha, &p)))
    },
};

/// Which error-quantification term.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    Basic,
    Cutoff,
    Integral,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// eta_t = lr × the range of the last `window` scores.
    pub lr: f64,
    /// Scores (before the current one) whose range sets the step.
    pub window: usize,
    /// `basic`, `cutoff` or `integral`.
    pub variant: Variant,
    /// Slope of the sigmoid f.
    pub c: f64,
    /// Weight decay of `integral` (0.95 in the reference).
    pub decay: f64,
    /// The first threshold.
    pub q0: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            lr: 0.05,
            window: 100,
            variant: Variant::Basic,
            c: 1.0,
            decay: 0.95,
            q0: 0.0,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Eci {
    alpha: f64,
    lr: f64,
    c: f64,
    decay: f64,
    variant: Variant,
    /// Steps seen (validation included).
    t: u64,
    range: WindowRange,
    /// The tracker part qt.
    qt: f64,
    q: f64,
    /// `integral`: Σ decay^(t−1−j) EQ_j and Σ decay^(t−1−j) over the past steps.
    past_eq: f64,
    past_w: f64,
}

impl Eci {
    pub fn new(alpha: f64, p: &Params) -> Self {
        Self {
            alpha,
            lr: p.lr,
            c: p.c,
            decay: p.decay,
            variant: p.variant,
            t: 0,
            range: WindowRange::new(p.window),
            qt: p.q0,
            q: p.q0,
            past_eq: 0.0,
            past_w: 0.0,
        }
    }

    /// x f′(x), written as the reference writes it; its limit 0 where that is NaN.
    fn eq(&self, x: f64) -> f64 {
        let c = self.c;
        let e = (-c * x).exp();
        let v = x * c * e / ((1.0 + e) * (1.0 + e));
        if v.is_nan() {
            0.0
        } else {
            v
        }
    }

    /// The error-quantification term of this step, or None for no update.
    fn term(&mut self, x: f64, range: f64) -> Option<f64> {
        match self.variant {
            Variant::Basic => Some(self.eq(x)),
            Variant::Cutoff if self.t == 0 => None,
            Variant::Cutoff => Some(if x.abs() < range { 0.0 } else { self.eq(x) }),
            Variant::Integral => {
                let past = if self.past_w > 0.0 {
                    self.past_eq / self.past_w
                } else {
                    0.0
                };
                self.past_eq = self.decay * self.past_eq + self.eq(x);
                self.past_w = self.decay * self.past_w + 1.0;
                Some(past)
            }
        }
    }
}

impl Calibrator for Eci {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn update(&mut self, s: f64) {
        let range = self.range.range();
        let lr_t = if self.t == 0 {
            self.lr
        } else {
            self.lr * range
        };
        let grad = if is_miss(s, self.q) {
            -(1.0 - self.alpha)
        } else {
            self.alpha
        };
        if let Some(integrator) = self.term(s - self.q, range) {
            self.qt -= lr_t * grad;
            self.q = self.qt + lr_t * integrator;
        }
        self.range.push(s);
        self.t += 1;
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrators::online_conformal::{reference_stream, run_reference_stream};

    /// A transcription of `ECI`, `ECI_cutoff` and `ECI_integral` in
    /// creator-xi/Error-quantified-Conformal-Inference, `core/methods.py`, with
    /// `ahead = 1`, `proportional_lr = True`, c = 1 (numpy's sums as sequential or
    /// pairwise as noted).
    // Index loops and literal factors as the reference writes them.
    #[allow(clippy::needless_range_loop, clippy::neg_multiply, clippy::identity_op)]
    fn methods_py(scores: &[f64], alpha: f64, lr: f64, t_burnin: usize, variant: &str) -> Vec<f64> {
        let n = scores.len();
        let mut qs = vec![0.0f64; n];
        let mut qts = vec![0.0f64; n];
        let mut integrators = vec![0.0f64; n];
        let c = 1.0f64;
        let t_burnin = if variant == "cutoff" { 100 } else { t_burnin };
        let f = |s: f64, q: f64| {
            (s - q) * c * (-c * (s - q)).exp() / (1.0 + (-c * (s - q)).exp()).powi(2)
        };
        for t in 0..n {
            let t_lr_min = t.saturating_sub(t_burnin);
            let window = &scores[t_lr_min..t];
            let (max, min) = window
                .iter()
                .fold((f64::MIN, f64::MAX), |(a, b), &x| (a.max(x), b.min(x)));
            let lr_t = if t > 0 { lr * (max - min) } else { lr };
            let covered = qs[t] >= scores[t];
            let grad = if covered { alpha } else { -(1.0 - alpha) };
            let integrator = match variant {
                "basic" => f(scores[t], qs[t]),
                "cutoff" => {
                    if t == 0 {
                        continue;
                    }
                    let eq = f(scores[t], qs[t]);
                    if (scores[t] - qs[t]).abs() < 1.0 * (max - min) {
                        0.0
                    } else {
                        eq
                    }
                }
                _ => {
                    // weight = 0.95 ** (t - arange(1, t + 1)); weight /= sum(weight)
                    let weight: Vec<f64> = (1..=t).map(|j| 0.95f64.powf((t - j) as f64)).collect();
                    let total = crate::calibrators::online_conformal::np_sum(&weight);
                    let terms: Vec<f64> = (0..t)
                        .map(|j| weight[j] / total * f(scores[j], qs[j]))
                        .collect();
                    crate::calibrators::online_conformal::np_sum(&terms)
                }
            };
            if t < n - 1 {
                qts[t + 1] = qts[t] - lr_t * grad;
                integrators[t + 1] = lr_t * integrator;
                qs[t + 1] = qts[t + 1] + integrators[t + 1];
            }
        }
        qs
    }

    #[test]
    fn matches_the_transcription_of_methods_py() {
        let (val, test) = reference_stream();
        let all: Vec<f64> = val.iter().chain(&test).copied().collect();
        for variant in ["basic", "cutoff", "integral"] {
            let want = methods_py(&all, 0.1, 0.05, 100, variant);
            let ours = run_reference_stream("eci", &format!("{{variant: {variant}}}"));
            let want = &want[val.len()..];
            if variant == "integral" {
                for (t, (a, b)) in ours.iter().zip(want).enumerate() {
                    assert!(
                        (a - b).abs() <= 1e-12 * b.abs().max(1.0),
                        "step {t}: {a} vs {b}"
                    );
                }
            } else {
                crate::calibrators::online_conformal::assert_same_bits(&ours, want);
            }
        }
    }

    #[test]
    fn variants_differ_and_stay_finite() {
        let a = run_reference_stream("eci", "{variant: basic}");
        let b = run_reference_stream("eci", "{variant: cutoff}");
        let c = run_reference_stream("eci", "{variant: integral}");
        assert_ne!(a, b);
        assert_ne!(a, c);
        let mut e = Eci::new(0.1, &Params::default());
        for s in [f64::INFINITY, f64::NAN, 1e300, -5.0, 0.0, 1e-300, 800.0] {
            e.update(s);
            assert!(e.threshold().is_finite(), "after {s}: {}", e.threshold());
        }
    }
}
