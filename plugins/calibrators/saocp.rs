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
//!
//! `convention: reference` runs the loop of salesforce/online_conformal instead
//! (`online_conformal/saocp.py`: `_OGD` experts in `SAOCP`; transcribed in the test
//! `reference_convention_matches_the_transcription_of_saocp_py`). Every difference
//! from `cuqds` (the default):
//!
//! | | `cuqds` | `reference` |
//! |---|---|---|
//! | calibration | the validation scores update the ensemble online, from `q0` | buffered; at `start_test` NaNs dropped and outliers (z-score ≥ 5) removed, then fed through the update from an empty ensemble (threshold 0 until then) |
//! | scale D (regret normaliser, expert step) | the largest finite score seen so far (running) | fixed: √3 · max of the calibration scores (1 without any) |
//! | expert step | lr · D (e − alpha)/√Σg², lr = 1/√3 | D/√3 · (e − alpha)/√Σg² (with D = √3 · max: max · …, √3 times larger) |
//! | a score equal to an expert's q | a covered step (gradient −alpha) | gradient 0 |
//! | expert thresholds | unclamped | clamped to ≥ 0 after every step |
//! | regret g̃ | clip((ℓ(q̄) − ℓ(q_i))/D, …) | clip((ℓ(q̄) − ℓ(q_i))/D/max(alpha, 1 − alpha), …) |
//! | q̄ in the regret | the ensemble before the new expert | the ensemble with the new expert (its weight is 0, but it counts in the prior fallback) |
//! | KT weight | Σg̃/(n + 1) · (1 + Σg̃w), n the expert's steps | Σg̃/n · (1 + Σg̃w), 0 before its first step |
//! | lifetime | g · 2^u, u capped at `max_level`; an expert takes g · 2^u steps | g · 2^u, uncapped; an expert takes g · 2^u + 1 steps (removed once its count exceeds the lifetime) |
//! | new expert | starts at the ensemble of the experts that survive this step | starts at the last threshold (the ensemble including the experts about to expire) |
//! | infinite or NaN score | the loss difference is its limit (1 − alpha)(q_i − q̄) | the same limit (the reference computes inf − inf = NaN there, which would zero that expert's weight for good); NaN is +inf |
//!
//! `lr`, `max_level` and `q0` are not used by `reference`; `lifetime` is its g.
use super::online_conformal::{
    np_clip, pinball_loss, pinball_loss_grad, py_max0, reference_scale, Buffered, Convention,
    ReferenceLoop,
};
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
        if p.convention == Convention::Reference {
            return Ok(Box::new(Buffered::new(ReferenceSaocp::new(
                ctx.alpha,
                p.lifetime as u64,
            ))));
        }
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
    /// `cuqds` (default) or `reference` (salesforce/online_conformal's `saocp.py`).
    pub convention: Convention,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            lr: 1.0 / 3f64.sqrt(),
            lifetime: 8,
            max_level: 10,
            q0: 1.0,
            convention: Convention::Cuqds,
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

/// One `_OGD` expert of the reference.
#[derive(Debug, Clone)]
struct RefExpert {
    prior: f64,
    base_lr: f64,
    yhat: f64,
    grad_norm: f64,
    lifetime: u64,
    z: f64,
    wz: f64,
    s_t: u64,
}

impl RefExpert {
    fn w(&self) -> f64 {
        if self.s_t == 0 {
            0.0
        } else {
            self.z / self.s_t as f64 * (1.0 + self.wz)
        }
    }
}

/// `SAOCP` of salesforce/online_conformal (`convention: reference`).
#[derive(Debug, Clone)]
pub struct ReferenceSaocp {
    coverage: f64,
    /// The experts' alpha, 1 − coverage (as the reference computes it).
    alpha: f64,
    g: u64,
    scale: f64,
    t: u64,
    experts: Vec<RefExpert>,
    q: f64,
}

impl ReferenceSaocp {
    pub fn new(alpha: f64, g: u64) -> Self {
        let coverage = 1.0 - alpha;
        Self {
            coverage,
            alpha: 1.0 - coverage,
            g,
            scale: 1.0,
            t: 1,
            experts: Vec::new(),
            q: 0.0,
        }
    }

    /// `predict`: the prior-normalised, [w]⁺-weighted mean of the experts (the prior
    /// when no weight is positive), summed in the experts' order.
    fn predict(&self) -> f64 {
        let z = self.experts.iter().fold(0.0, |z, e| z + e.prior);
        let p: Vec<f64> = self
            .experts
            .iter()
            .map(|e| e.prior / z * py_max0(e.w()))
            .collect();
        let sum_p = p.iter().fold(0.0, |s, p| s + p);
        self.experts.iter().zip(&p).fold(0.0, |d, (e, &p)| {
            let weight = if sum_p > 0.0 { p / sum_p } else { e.prior / z };
            d + weight * e.yhat
        })
    }

    /// One pass of the loop body of `SAOCP.update`.
    fn step(&mut self, score: f64) {
        let s = if score.is_nan() { f64::INFINITY } else { score };
        let s_hat = self.q;
        self.experts.retain(|e| e.s_t <= e.lifetime);
        let t = self.t;
        let tf = t as f64;
        self.experts.push(RefExpert {
            prior: 1.0 / ((t * t) as f64 * (1.0 + tf.log2().floor())),
            base_lr: self.scale / 3f64.sqrt(),
            yhat: s_hat,
            grad_norm: 0.0,
            lifetime: self.g.saturating_mul(1u64 << t.trailing_zeros()),
            z: 0.0,
            wz: 0.0,
            s_t: 0,
        });
        let p = self.predict();
        let meta_loss = pinball_loss(s, p, self.coverage);
        let (alpha, q) = (self.alpha, 1.0 - self.alpha);
        for e in &mut self.experts {
            let w = e.w();
            let diff = if s == f64::INFINITY {
                self.coverage * (e.yhat - p)
            } else {
                meta_loss - pinball_loss(s, e.yhat, q)
            };
            let lo = if w > 0.0 { -1.0 } else { 0.0 };
            let g = np_clip(diff / self.scale / alpha.max(q), lo, 1.0);
            e.z += g;
            e.wz += g * w;
            e.s_t += 1;
            let grad = pinball_loss_grad(s, e.yhat, q);
            e.grad_norm += grad * grad;
            if e.grad_norm != 0.0 {
                e.yhat = py_max0(e.yhat - e.base_lr / e.grad_norm.sqrt() * grad);
            }
        }
        self.t += 1;
        self.q = self.predict();
    }
}

impl ReferenceLoop for ReferenceSaocp {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn step(&mut self, score: f64) {
        ReferenceSaocp::step(self, score);
    }
    fn calibrate(&mut self, calibration: &[f64]) {
        self.scale = reference_scale(calibration);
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

    /// A transcription of `SAOCP` and its experts `_OGD` in salesforce/online_conformal,
    /// `online_conformal/saocp.py`, for one horizon: `__init__` (the scale from the
    /// calibration residuals, which then go through `update`) and the forecast loop
    /// (`predict`, then `update`). The dict of experts is a Vec in insertion order.
    // Index loops and literal factors as the reference writes them.
    #[allow(clippy::needless_range_loop, clippy::neg_multiply, clippy::identity_op)]
    fn saocp_py(calib: &[f64], test: &[f64], coverage: f64, lifetime: u64) -> Vec<f64> {
        struct Ogd {
            scale: f64,
            base_lr: f64,
            alpha: f64,
            yhat: f64,
            grad_norm: f64,
            lifetime: u64,
            z: f64,
            wz: f64,
            s_t: u64,
        }
        impl Ogd {
            fn new(t: u64, scale: f64, alpha: f64, yhat_0: f64, g: u64) -> Self {
                let (mut t, mut u) = (t, 0);
                while t % 2 == 0 {
                    t /= 2;
                    u += 1;
                }
                Ogd {
                    scale,
                    base_lr: scale / 3f64.sqrt(),
                    alpha,
                    yhat: yhat_0,
                    grad_norm: 0.0,
                    lifetime: g * 2u64.pow(u),
                    z: 0.0,
                    wz: 0.0,
                    s_t: 0,
                }
            }
            fn expired(&self) -> bool {
                self.s_t > self.lifetime
            }
            fn loss(&self, y: f64) -> f64 {
                pinball(y, self.yhat, 1.0 - self.alpha)
            }
            fn w(&self) -> f64 {
                if self.s_t == 0 {
                    0.0
                } else {
                    self.z / self.s_t as f64 * (1.0 + self.wz)
                }
            }
            fn update(&mut self, y: f64, meta_loss: f64) {
                let w = self.w();
                let lo = -1.0 * (w > 0.0) as i32 as f64;
                let g =
                    ((meta_loss - self.loss(y)) / self.scale / self.alpha.max(1.0 - self.alpha))
                        .max(lo)
                        .min(1.0);
                self.z += g;
                self.wz += g * w;
                self.s_t += 1;
                let q = 1.0 - self.alpha;
                let grad =
                    -q * (y > self.yhat) as i32 as f64 + (1.0 - q) * (y < self.yhat) as i32 as f64;
                self.grad_norm += grad.powi(2);
                if self.grad_norm != 0.0 {
                    let x = self.yhat - self.base_lr / self.grad_norm.sqrt() * grad;
                    self.yhat = if x > 0.0 { x } else { 0.0 };
                }
            }
        }
        fn pinball(y: f64, yhat: f64, q: f64) -> f64 {
            (q * (y - yhat)).max((1.0 - q) * (yhat - y))
        }
        fn predict(experts: &[(u64, Ogd)]) -> f64 {
            // get_p
            let prior: Vec<f64> = experts
                .iter()
                .map(|(t, _)| 1.0 / ((t * t) as f64 * (1.0 + (*t as f64).log2().floor())))
                .collect();
            let mut z = 0.0;
            for v in &prior {
                z += v;
            }
            let prior: Vec<f64> = prior.iter().map(|v| v / z).collect();
            let p: Vec<f64> = experts
                .iter()
                .zip(&prior)
                .map(|((_, e), pr)| pr * if e.w() > 0.0 { e.w() } else { 0.0 })
                .collect();
            let mut sum_p = 0.0;
            for v in &p {
                sum_p += v;
            }
            let p: Vec<f64> = if sum_p > 0.0 {
                p.iter().map(|v| v / sum_p).collect()
            } else {
                prior
            };
            let mut delta = 0.0;
            for ((_, e), p) in experts.iter().zip(&p) {
                delta += p * e.yhat;
            }
            delta
        }
        let scale = if calib.is_empty() {
            1.0
        } else {
            calib.iter().map(|r| r.abs()).fold(f64::MIN, f64::max) * 3f64.sqrt()
        };
        let mut experts: Vec<(u64, Ogd)> = Vec::new();
        let mut t = 1u64;
        let mut update = |s: f64, experts: &mut Vec<(u64, Ogd)>| {
            let s_hat = predict(experts);
            experts.retain(|(_, e)| !e.expired());
            experts.push((t, Ogd::new(t, scale, 1.0 - coverage, s_hat, lifetime)));
            let meta_loss = pinball(s, predict(experts), coverage);
            for (_, e) in experts.iter_mut() {
                e.update(s, meta_loss);
            }
            t += 1;
        };
        for &s in calib {
            update(s, &mut experts);
        }
        let mut out = Vec::new();
        for &s in test {
            out.push(predict(&experts));
            update(s, &mut experts);
        }
        out
    }

    #[test]
    fn reference_convention_matches_the_transcription_of_saocp_py() {
        use crate::calibrators::online_conformal::*;
        let (val, test) = reference_stream();
        let want = saocp_py(&remove_outliers(&val), &test, 1.0 - 0.1, 8);
        let ours = run_reference_stream("saocp", "{convention: reference}");
        assert_same_bits(&ours, &want);
        assert_ne!(run_reference_stream("saocp", "{}"), ours);
        let g4 = run_reference_stream("saocp", "{convention: reference, lifetime: 4}");
        assert_same_bits(&g4, &saocp_py(&remove_outliers(&val), &test, 0.9, 4));
    }

    #[test]
    fn a_bad_convention_names_the_key_and_both_choices() {
        use cuqds_contract::{BuildCtx, PluginSpec};
        for name in ["saocp", "sf_ogd", "dtaci"] {
            let spec = PluginSpec {
                name: name.into(),
                params: serde_yaml::from_str("{convention: salesforce}").unwrap(),
            };
            let e = crate::calibrators::CALIBRATORS
                .build(&spec, &BuildCtx::standalone("calibrator"))
                .err()
                .expect("a bad convention is an error")
                .to_string();
            assert!(
                e.contains("convention") && e.contains("cuqds") && e.contains("reference"),
                "{name}: {e}"
            );
        }
    }
}
