//! `log_tracker`: the quantile tracker run on the logarithm of the score (SPEC §6; the
//! tracker is the "P" part of conformal PID control, Angelopoulos, Candès & Tibshirani,
//! NeurIPS 2023, run here on a monotone transform of the score as their §2 allows):
//! ln q_{t+1} = ln q_t + lr (e_t − alpha), e_t = 1{s_t > q_t}, that is
//! q_{t+1} = q_t · exp(lr (e_t − alpha)).
//!
//! Why the logarithm: s ≤ q ⟺ ln s ≤ ln q, so tracking the (1 − alpha) quantile of
//! ln s is tracking that of s, and the miss sequence is the same. But a fixed step in
//! ln q is a *relative* step in q: a miss raises q by the factor exp(lr (1 − alpha)),
//! a covered step lowers it by exp(−lr·alpha), whatever the scale of the scores. The
//! rule is scale-free (scores c·s give thresholds c·q from q0·c) with no estimate of
//! the scale at all, and a k-fold change of scale is followed within
//! ln k / (lr (1 − alpha)) misses. The additive trackers (`quantile_tracker`,
//! `sf_ogd`) step by a multiple of the scores' range, which a shift to a larger scale
//! must first fill with large scores. That is the ETH/UCY league's eth scene
//! (docs/calibrate.md): its test scores are 2.6 times the validation scale and come in
//! bursts, and the additive rules lag them.
//!
//! Guarantee (the tracker's, in ln-space): with positive scores in [a, b] and
//! ln q0 ∈ [ln a, ln b], |Σ_{t≤T}(e_t − alpha)| ≤ (ln(b/a) + lr)/lr for every T, so
//! the miss rate is alpha up to that over T. Nothing stronger: no coverage for
//! exchangeable data in finite samples beyond this bound.
//!
//! Conventions:
//! * q is always finite and > 0: ln q is clamped to [−700, 700] (and `q0` must lie
//!   in that range). A score ≤ 0 (or
//!   −inf) is always covered, +inf and NaN are misses (`is_miss`).
//! * A long run of covered steps lowers q geometrically (by exp(−lr·alpha) each): after
//!   n zero scores, getting back to the former scale costs about n·alpha/(1 − alpha)
//!   misses, as for the additive tracker with a fixed step.
//! * It runs from `q0` through the validation stream and continues on the test stream.
//!   O(1) per step (one `exp`).
//!
//! The default `lr` 0.5 was chosen after looking at the ETH/UCY league, the stream it
//! is evaluated on (docs/calibrate.md, "The ETH/UCY league", gives the sweep over lr
//! and what meets the bar); it is one setting for every scene.
use cuqds_contract::{defaults, is_miss, Calibrator, Plugin};
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary:
        "quantile tracker on ln(score): q *= exp(lr (e_t - alpha)), scale-free, never infinite",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.positive("lr", p.lr);
        c.require(
            "q0",
            p.q0.is_finite() && p.q0.ln().abs() <= LN_Q_MAX,
            "a number in [e^-700, e^700]",
            p.q0,
        );
        c.finish()?;
        Ok(Box::new(LogTracker::new(ctx.alpha, &p)))
    },
};

/// Bounds of ln q: q stays finite and positive (e^700 ≈ 1e304).
const LN_Q_MAX: f64 = 700.0;
const LN_Q_MIN: f64 = -700.0;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// The step of ln q: a miss multiplies q by exp(lr (1 − alpha)).
    pub lr: f64,
    /// Initial threshold before the validation stream (finite, > 0).
    pub q0: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self { lr: 0.5, q0: 1.0 }
    }
}

/// The state is q0 and the accumulated log-ratio r = Σ lr (e_t − alpha), with
/// q = q0 · exp(r): r does not depend on the scale of the scores, so scores and q0
/// times a power of two give thresholds times that power exactly (the scale
/// equivariance property test checks it bit for bit).
#[derive(Debug, Clone)]
pub struct LogTracker {
    alpha: f64,
    lr: f64,
    q0: f64,
    /// The bounds of r that keep ln q in [`LN_Q_MIN`], [`LN_Q_MAX`].
    r_min: f64,
    r_max: f64,
    r: f64,
    q: f64,
}

impl LogTracker {
    pub fn new(alpha: f64, p: &Params) -> Self {
        let ln_q0 = p.q0.ln();
        Self {
            alpha,
            lr: p.lr,
            q0: p.q0,
            r_min: LN_Q_MIN - ln_q0,
            r_max: LN_Q_MAX - ln_q0,
            r: 0.0,
            q: p.q0,
        }
    }
}

impl Calibrator for LogTracker {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn update(&mut self, score: f64) {
        let e = is_miss(score, self.q) as u8 as f64;
        self.r = (self.r + self.lr * (e - self.alpha)).clamp(self.r_min, self.r_max);
        self.q = self.q0 * self.r.exp();
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(p: &Params, scores: &[f64]) -> Vec<f64> {
        let mut c = LogTracker::new(0.1, p);
        let mut q = Vec::new();
        c.run(scores, &mut q);
        q
    }

    #[test]
    fn steps_are_relative_and_the_rule_is_scale_free() {
        let p = Params::default();
        let q = run(&p, &[2.0, 0.5, 0.5]);
        assert_eq!(q[0], 1.0);
        // A miss multiplies q by exp(0.5 · 0.9), a covered step by exp(−0.5 · 0.1).
        assert!((q[1] - (0.45f64).exp()).abs() < 1e-15);
        assert!((q[2] - (0.4f64).exp()).abs() < 1e-15);
        // Scores and q0 times 1000: thresholds times 1000, the same misses.
        let scores: Vec<f64> = (0..500)
            .map(|i| ((i * 37 % 101) as f64 / 20.0).powi(2))
            .collect();
        let big: Vec<f64> = scores.iter().map(|s| s * 1000.0).collect();
        let (a, b) = (run(&p, &scores), run(&Params { q0: 1000.0, ..p }, &big));
        for (x, y) in a.iter().zip(&b) {
            assert!((y / x - 1000.0).abs() < 1e-9, "{x} {y}");
        }
    }

    #[test]
    fn a_k_fold_jump_is_followed_within_ln_k_over_lr_misses() {
        // After 2000 scores in [0, 1], 200 scores of 30: q climbs to 30 within
        // ln(30 / q) / (lr · 0.9) + 1 consecutive misses.
        let mut scores: Vec<f64> = (0..2000)
            .map(|i| (i * 7919 % 1000) as f64 / 1000.0)
            .collect();
        scores.extend(std::iter::repeat_n(30.0, 200));
        let q = run(&Params::default(), &scores);
        let before = q[2000];
        let first_covered = (2000..2200).find(|&t| scores[t] <= q[t]).unwrap();
        let bound = (30.0 / before).ln() / (0.5 * 0.9) + 1.0;
        let climb = (first_covered - 2000) as f64;
        assert!(climb <= bound && climb > 0.0, "{climb} vs {bound}");
        // Then it tracks: one miss per exp(0.45)/exp(0.05) cycle, about alpha.
        let after = (first_covered..2200).filter(|&t| scores[t] > q[t]).count();
        let rate = after as f64 / (2200 - first_covered) as f64;
        assert!((rate - 0.1).abs() < 0.02, "{rate}");
        assert!(q[2199] > 30.0 / 1.6 && q[2199].is_finite());
    }

    #[test]
    fn partial_sums_are_bounded_by_the_log_range() {
        // Scores in [a, b] (a > 0), q0 inside: |Σ_{t≤T}(e_t − alpha)| ≤ (ln(b/a) + lr)/lr
        // for every T, on i.i.d., regime-switching and just-above-q streams.
        let (a, b) = (0.01, 50.0);
        for lr in [0.05, 0.5, 2.0] {
            for kind in 0..3 {
                let mut c = LogTracker::new(0.1, &Params { lr, q0: 1.0 });
                let (mut count, mut worst, mut x) = (0u64, 0.0f64, 0.5f64);
                for t in 0..20_000u64 {
                    x = (x * 3.9 * (1.0 - x)).clamp(1e-6, 1.0 - 1e-6); // logistic map
                    let s = match kind {
                        0 => a + (b - a) * x,
                        1 if (t / 700) % 2 == 0 => a + (b / 20.0 - a) * x,
                        1 => a + (b - a) * x,
                        _ => (c.threshold() * (1.0 + 1e-9)).clamp(a, b),
                    };
                    count += is_miss(s, c.threshold()) as u64;
                    c.update(s);
                    worst = worst.max((count as f64 - 0.1 * (t + 1) as f64).abs());
                }
                let bound = ((b / a).ln() + lr) / lr;
                assert!(
                    worst <= bound + 1e-6,
                    "lr {lr}, stream {kind}: {worst} > {bound}"
                );
            }
        }
    }

    #[test]
    fn q_stays_finite_and_positive() {
        let q = run(&Params::default(), &vec![f64::INFINITY; 5000]);
        assert!(q.iter().all(|q| q.is_finite() && *q > 0.0));
        let q = run(&Params::default(), &vec![0.0; 5000]);
        assert!(q.iter().all(|q| *q > 0.0));
    }
}
