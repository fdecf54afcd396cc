//! `saocp`: strongly adaptive online conformal prediction (Bhatnagar, Wang, Xiong &
//! Bai, ICML 2023, Algorithm 1; SPEC §6).
//!
//! Experts are SF-OGD learners (see `sf_ogd`) on geometric covering intervals: at every
//! step t = 1, 2, … a new expert starts, initialised at the current ensemble
//! threshold, and lives for L(t) = g · 2^u steps, u the number of trailing zero bits of
//! t (`lifetime` g, default 8). To keep the per-step cost bounded as the stream ages,
//! u is capped at `max_level` (default 10: lifetimes up to 8192 steps, ≈ 50 active
//! experts); the paper's uncapped schedule has O(log t) experts.
//!
//! The ensemble is the coin-betting meta-algorithm CBCE (Jun et al., AISTATS 2017) that
//! SAOCP uses: each active expert i bets with the Krichevsky–Trofimov fraction
//! w_i = (Σ g̃_i)/(n_i + 1) · (1 + Σ g̃_i w_i) on its normalised regret
//! g̃_i = clip((ℓ(q̄) − ℓ(q_i))/D_t, −1, 1) (only the positive part while w_i <= 0),
//! with ℓ the pinball loss and D_t the largest finite score seen. The threshold is
//! q̄ = Σ π_i [w_i]⁺ q_i / Σ π_i [w_i]⁺ with prior π_i ∝ 1/(τ_i² (1 + ⌊log₂ τ_i⌋)) for
//! an expert started at τ_i, or the π-weighted mean when no weight is positive. An
//! infinite score enters the loss difference as its limit (1 − alpha)(q_i − q̄); every
//! threshold is finite.
use super::sf_ogd::{track_scale, SfOgd};
use cuqds_contract::{defaults, is_miss, Calibrator, Plugin};
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary:
        "SAOCP: SF-OGD experts on geometric covering intervals, combined by coin betting (CBCE)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.positive("lr", p.lr);
        c.at_least("lifetime", p.lifetime, 1);
        c.require(
            "max_level",
            p.max_level <= 30,
            "an integer <= 30",
            p.max_level,
        );
        c.require("q0", p.q0.is_finite(), "a finite number", p.q0);
        c.finish()?;
        Ok(Box::new(Saocp::new(ctx.alpha, &p)))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// SF-OGD learning rate of the experts (eta = lr × the largest score seen).
    pub lr: f64,
    /// Lifetime multiplier g.
    pub lifetime: usize,
    /// Cap on the level u of the lifetime g · 2^u.
    pub max_level: u32,
    /// Threshold of the first expert.
    pub q0: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            lr: 1.0 / 3f64.sqrt(),
            lifetime: 8,
            max_level: 10,
            q0: 1.0,
        }
    }
}

#[derive(Debug, Clone)]
struct Expert {
    learner: SfOgd,
    /// Last step (1-based) the expert is active.
    end: u64,
    prior: f64,
    sum_g: f64,
    wealth: f64,
    n: u64,
    w: f64,
}

#[derive(Debug, Clone)]
pub struct Saocp {
    alpha: f64,
    lr: f64,
    lifetime: u64,
    max_level: u32,
    scale: f64,
    /// The step about to be predicted (1-based).
    t: u64,
    experts: Vec<Expert>,
    q: f64,
}

impl Saocp {
    pub fn new(alpha: f64, p: &Params) -> Self {
        let mut c = Self {
            alpha,
            lr: p.lr,
            lifetime: p.lifetime as u64,
            max_level: p.max_level,
            scale: 0.0,
            t: 1,
            experts: Vec::new(),
            q: p.q0,
        };
        c.spawn();
        c.q = c.combine();
        c
    }

    /// Start the expert of step `t` at the current ensemble threshold.
    fn spawn(&mut self) {
        let t = self.t;
        let u = t.trailing_zeros().min(self.max_level);
        let tau = t as f64;
        self.experts.push(Expert {
            learner: SfOgd::new(self.q),
            end: t + self.lifetime * (1u64 << u) - 1,
            prior: 1.0 / (tau * tau * (1.0 + tau.log2().floor())),
            sum_g: 0.0,
            wealth: 1.0,
            n: 0,
            w: 0.0,
        });
    }

    fn combine(&self) -> f64 {
        let (mut num, mut den, mut pnum, mut pden) = (0.0, 0.0, 0.0, 0.0);
        for e in &self.experts {
            let pw = e.prior * e.w.max(0.0);
            num += pw * e.learner.q;
            den += pw;
            pnum += e.prior * e.learner.q;
            pden += e.prior;
        }
        if den > 0.0 && (num / den).is_finite() {
            num / den
        } else {
            pnum / pden
        }
    }

    fn pinball(&self, s: f64, q: f64) -> f64 {
        if s > q {
            (1.0 - self.alpha) * (s - q)
        } else {
            self.alpha * (q - s)
        }
    }

    /// ℓ(s, a) − ℓ(s, b), with the limit for s = +inf.
    fn loss_diff(&self, s: f64, a: f64, b: f64) -> f64 {
        if s == f64::INFINITY {
            (1.0 - self.alpha) * (b - a)
        } else {
            self.pinball(s, a) - self.pinball(s, b)
        }
    }
}

impl Calibrator for Saocp {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn update(&mut self, score: f64) {
        let s = if score.is_nan() { f64::INFINITY } else { score };
        track_scale(&mut self.scale, s);
        let eta = self.lr * self.scale;
        let qbar = self.q;
        for i in 0..self.experts.len() {
            let qi = self.experts[i].learner.q;
            let diff = self.loss_diff(s, qbar, qi);
            let mut g = if self.scale > 0.0 {
                (diff / self.scale).clamp(-1.0, 1.0)
            } else {
                0.0
            };
            let e = &mut self.experts[i];
            if e.w <= 0.0 {
                g = g.max(0.0);
            }
            e.wealth += g * e.w;
            e.sum_g += g;
            e.n += 1;
            e.w = e.sum_g / (e.n + 1) as f64 * e.wealth;
            let miss = is_miss(s, qi) as u8 as f64;
            e.learner.step(miss, self.alpha, eta);
        }
        self.t += 1;
        let t = self.t;
        self.experts.retain(|e| e.end >= t);
        // The new expert starts from the ensemble of the surviving ones.
        if !self.experts.is_empty() {
            self.q = self.combine();
        }
        self.spawn();
        self.q = self.combine();
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn active_experts_stay_bounded() {
        let mut c = Saocp::new(0.1, &Params::default());
        let mut most = 0;
        for i in 0..100_000u64 {
            c.update((i % 13) as f64 * if i > 50_000 { 3.0 } else { 1.0 });
            most = most.max(c.experts.len());
            assert!(c.threshold().is_finite());
        }
        assert!(most <= 64, "{most} experts");
    }

    #[test]
    fn lifetimes_follow_the_geometric_cover() {
        let c = Saocp::new(0.1, &Params::default());
        assert_eq!(c.experts[0].end, 8); // t = 1: u = 0, 8 steps (1..=8)
        let mut c = c;
        c.update(1.0);
        assert_eq!(c.experts.last().unwrap().end, 2 + 16 - 1); // t = 2: u = 1
    }
}
