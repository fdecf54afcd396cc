//! `sf_ogd`: scale-free online gradient descent on the pinball loss (Bhatnagar, Wang,
//! Xiong & Bai, "Improved Online Conformal Prediction via Strongly Adaptive Online
//! Learning", ICML 2023, the SF-OGD baseline; SPEC §6).
//!
//! The threshold q is the online estimate of the (1 − alpha) quantile under the
//! pinball loss ℓ(s, q) = (1 − alpha)(s − q)⁺ + alpha (q − s)⁺, whose gradient in q
//! is alpha − e_t. Scale-free OGD normalises by the accumulated squared gradients:
//! q_{t+1} = q_t + eta_t (e_t − alpha) / sqrt(Σ_{i≤t} (e_i − alpha)²), with
//! eta_t = lr · D_t and D_t the largest finite |score| seen so far (the paper sets
//! eta = D/√3 for scores in [0, D]; default lr = 1/√3). O(1) per step; q stays finite.
use cuqds_contract::{defaults, is_miss, Calibrator, Plugin};
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "scale-free OGD on the pinball loss: q += lr*D_t (e_t - alpha)/sqrt(sum of squared gradients)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.positive("lr", p.lr);
        c.require("q0", p.q0.is_finite(), "a finite number", p.q0);
        c.finish()?;
        Ok(Box::new(SfOgdCalibrator {
            alpha: ctx.alpha,
            lr: p.lr,
            scale: 0.0,
            inner: SfOgd::new(p.q0),
        }))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// eta = lr × the largest score seen.
    pub lr: f64,
    /// Initial threshold before the validation stream.
    pub q0: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            lr: 1.0 / 3f64.sqrt(),
            q0: 1.0,
        }
    }
}

/// One SF-OGD learner (also an expert of `saocp`).
#[derive(Debug, Clone, Copy)]
pub struct SfOgd {
    pub q: f64,
    sum_sq: f64,
}

impl SfOgd {
    pub fn new(q0: f64) -> Self {
        Self { q: q0, sum_sq: 0.0 }
    }

    /// One step with miss indicator `e` and step scale `eta` (finite, >= 0).
    #[inline]
    pub fn step(&mut self, e: f64, alpha: f64, eta: f64) {
        let g = e - alpha;
        self.sum_sq += g * g;
        if self.sum_sq > 0.0 {
            self.q += eta * g / self.sum_sq.sqrt();
        }
    }
}

/// Largest finite |score| seen: the scale D_t of the step size.
#[inline]
pub fn track_scale(scale: &mut f64, score: f64) {
    if score.is_finite() && score.abs() > *scale {
        *scale = score.abs();
    }
}

#[derive(Debug, Clone)]
pub struct SfOgdCalibrator {
    alpha: f64,
    lr: f64,
    scale: f64,
    inner: SfOgd,
}

impl Calibrator for SfOgdCalibrator {
    fn threshold(&self) -> f64 {
        self.inner.q
    }
    fn update(&mut self, score: f64) {
        let e = is_miss(score, self.inner.q) as u8 as f64;
        track_scale(&mut self.scale, score);
        self.inner.step(e, self.alpha, self.lr * self.scale);
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_miss_moves_by_eta() {
        let mut c = SfOgdCalibrator {
            alpha: 0.1,
            lr: 0.5,
            scale: 0.0,
            inner: SfOgd::new(1.0),
        };
        c.update(4.0); // miss; D = 4, eta = 2, g = 0.9, step = 2 · 0.9 / 0.9 = 2
        assert!((c.threshold() - 3.0).abs() < 1e-12);
        c.update(f64::INFINITY);
        assert!(c.threshold().is_finite());
    }
}
