//! `aci`: adaptive conformal inference (Gibbs & Candès, "Adaptive Conformal Inference
//! Under Distribution Shift", NeurIPS 2021; SPEC §6).
//!
//! alpha_{t+1} = alpha_t + gamma (alpha − e_t), starting from alpha_1 = `alpha0`
//! (default: the run's alpha). The threshold is the conformal (1 − alpha_t) quantile of
//! the past scores — the ceil((n + 1)(1 − alpha_t))-th smallest of the n scores seen
//! (validation included), all of them (`window: null`, the default) or a trailing
//! window. alpha_t <= 0 or a rank above n gives +inf (always covered), alpha_t >= 1
//! −inf (an empty interval, always a miss). With `clipped: true` the +inf is replaced
//! by the largest finite score seen (Angelopoulos et al.'s "clipped ACI"), which gives
//! up the guarantee below for finite intervals.
//!
//! Unclipped, |Σ_{t≤T}(e_t − alpha)| ≤ (max(alpha_1, 1 − alpha_1) + gamma)/gamma for
//! every T. Past scores live in an order-statistics treap: O(log n) per step.
use super::order_stats::ScoreStore;
use cuqds_contract::{defaults, is_miss, Calibrator, Plugin};
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "adaptive conformal inference: alpha_t += gamma (alpha - e_t), q = (1-alpha_t) quantile of past scores",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.positive("gamma", p.gamma);
        if let Some(w) = p.window {
            c.at_least("window", w, 1);
        }
        if let Some(a) = p.alpha0 {
            c.between("alpha0", a, 0.0, 1.0);
        }
        c.finish()?;
        Ok(Box::new(Aci::new(ctx.alpha, &p)))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Step size of the miscoverage level.
    pub gamma: f64,
    /// Trailing window of past scores; null = all past scores.
    pub window: Option<usize>,
    /// Replace an infinite threshold by the largest score seen.
    pub clipped: bool,
    /// Initial level alpha_1; null = the run's alpha.
    pub alpha0: Option<f64>,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            gamma: 0.005,
            window: None,
            clipped: false,
            alpha0: None,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Aci {
    alpha: f64,
    gamma: f64,
    clipped: bool,
    alpha_t: f64,
    scores: ScoreStore,
    q: f64,
}

impl Aci {
    pub fn new(alpha: f64, p: &Params) -> Self {
        let mut c = Self {
            alpha,
            gamma: p.gamma,
            clipped: p.clipped,
            alpha_t: p.alpha0.unwrap_or(alpha),
            scores: ScoreStore::new(p.window),
            q: 0.0,
        };
        c.q = c.compute_q();
        c
    }

    /// The current miscoverage level alpha_t.
    pub fn level(&self) -> f64 {
        self.alpha_t
    }

    fn compute_q(&self) -> f64 {
        let q = self.scores.conformal_quantile(self.alpha_t);
        if self.clipped && q == f64::INFINITY {
            // Before any finite score there is nothing to clip to.
            self.scores.max_finite().unwrap_or(q)
        } else {
            q
        }
    }
}

impl Calibrator for Aci {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn update(&mut self, score: f64) {
        let e = is_miss(score, self.q) as u8 as f64;
        self.alpha_t += self.gamma * (self.alpha - e);
        self.scores.push(score);
        self.q = self.compute_q();
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn infinite_before_enough_scores_then_quantile() {
        let mut c = Aci::new(0.1, &Params::default());
        assert_eq!(c.threshold(), f64::INFINITY);
        // Decreasing scores: each is covered (+inf first, then the smallest so far).
        for s in (1..=20).rev() {
            c.update(s as f64);
        }
        // 20 covered steps at level 0.1: alpha_t = 0.1 + 20·0.005·0.1 = 0.11 →
        // rank ceil(21 · 0.89) = 19.
        assert!((c.level() - 0.11).abs() < 1e-12);
        assert_eq!(c.threshold(), 19.0);
    }

    #[test]
    fn clipped_replaces_infinity_with_the_largest_score() {
        let p = Params {
            clipped: true,
            ..Params::default()
        };
        let mut c = Aci::new(0.1, &p);
        c.update(3.0);
        c.update(f64::INFINITY);
        assert_eq!(c.threshold(), 3.0);
    }

    #[test]
    fn level_at_or_above_one_gives_an_empty_interval() {
        let p = Params {
            gamma: 0.5,
            ..Params::default()
        };
        let mut c = Aci::new(0.1, &p);
        // Every covered step raises alpha_t by gamma·alpha = 0.05.
        let mut steps = 0;
        while c.level() < 1.0 && steps < 100 {
            c.update(0.0);
            steps += 1;
        }
        assert!(c.level() >= 1.0);
        assert_eq!(c.threshold(), f64::NEG_INFINITY);
        let before = c.level();
        c.update(0.0); // a miss, even for the smallest score
        assert!((c.level() - (before - 0.45)).abs() < 1e-12);
    }
}
