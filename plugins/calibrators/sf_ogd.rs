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
//!
//! `convention: reference` runs the loop of salesforce/online_conformal instead
//! (`online_conformal/ogd.py`, `ScaleFreeOGD`, transcribed in the test
//! `reference_convention_matches_the_transcription_of_ogd_py`), which differs from
//! `cuqds` (the default) in:
//!
//! | | `cuqds` | `reference` |
//! |---|---|---|
//! | calibration | the validation scores update q online, from `q0` | buffered; at `start_test` NaNs dropped and outliers (z-score ≥ 5) removed, then fed through the update from delta = 0 (the threshold is 0 until then) |
//! | scale D | the largest finite score seen so far (running) | fixed: √3 · max of the calibration scores (1 without any) |
//! | step | lr · D · (e − alpha)/√Σg² (lr = 1/√3: D/√3) | D/√(3 Σg²) · (e − alpha): with D = √3 · max that is max · (e − alpha)/√Σg², √3 times larger than `cuqds` for the same scores |
//! | a score equal to q | a covered step: gradient −alpha | gradient 0 (no step, Σg² unchanged) |
//! | q | unclamped | clamped to ≥ 0 after every step |
//! | NaN score | a miss | gradient 0 (no step) |
//!
//! `lr` and `q0` are not used by `reference` (its step and start are fixed).
use super::online_conformal::{
    pinball_loss_grad, py_max0, reference_scale, Buffered, Convention, ReferenceLoop,
};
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
        if p.convention == Convention::Reference {
            return Ok(Box::new(Buffered::new(ReferenceSfOgd::new(ctx.alpha))));
        }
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
    /// `cuqds` (default) or `reference` (salesforce/online_conformal's `ogd.py`).
    pub convention: Convention,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            lr: 1.0 / 3f64.sqrt(),
            q0: 1.0,
            convention: Convention::Cuqds,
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

/// `ScaleFreeOGD` of salesforce/online_conformal (`convention: reference`).
#[derive(Debug, Clone)]
pub struct ReferenceSfOgd {
    coverage: f64,
    scale: f64,
    delta: f64,
    grad_norm: f64,
}

impl ReferenceSfOgd {
    pub fn new(alpha: f64) -> Self {
        Self {
            coverage: 1.0 - alpha,
            scale: 1.0,
            delta: 0.0,
            grad_norm: 0.0,
        }
    }

    /// One pass of the loop body of `ScaleFreeOGD.update`.
    fn step(&mut self, s: f64) {
        let grad = pinball_loss_grad(s, self.delta, self.coverage);
        self.grad_norm += grad * grad;
        if self.grad_norm != 0.0 {
            self.delta = py_max0(self.delta - self.scale / (3.0 * self.grad_norm).sqrt() * grad);
        }
    }
}

impl ReferenceLoop for ReferenceSfOgd {
    fn threshold(&self) -> f64 {
        self.delta
    }
    fn step(&mut self, score: f64) {
        ReferenceSfOgd::step(self, score);
    }
    fn calibrate(&mut self, calibration: &[f64]) {
        self.scale = reference_scale(calibration);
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

    /// A transcription of `ScaleFreeOGD` in salesforce/online_conformal,
    /// `online_conformal/ogd.py`, for one horizon: `__init__` (the scale from the
    /// calibration residuals, which then go through `update`) and the forecast loop
    /// (`predict`, then `update` with the step's residual).
    // Index loops and literal factors as the reference writes them.
    #[allow(clippy::needless_range_loop, clippy::neg_multiply, clippy::identity_op)]
    fn ogd_py(calib: &[f64], test: &[f64], coverage: f64) -> Vec<f64> {
        // self.delta = defaultdict(float); self.grad_norm = defaultdict(float)
        let mut delta = 0.0f64;
        let mut grad_norm = 0.0f64;
        // self.scale[h] = 1 if len(r) == 0 else np.max(np.abs(r)) * np.sqrt(3)
        let scale = if calib.is_empty() {
            1.0
        } else {
            calib.iter().map(|r| r.abs()).fold(f64::MIN, f64::max) * 3f64.sqrt()
        };
        // def update(...): for s in residuals: ...
        let update = |s: f64, delta: &mut f64, grad_norm: &mut f64| {
            let y = s.abs();
            // grad = pinball_loss_grad(np.abs(s), delta, self.coverage)
            //      = -q * (y > yhat) + (1 - q) * (y < yhat)
            let grad = -coverage * (y > *delta) as i32 as f64
                + (1.0 - coverage) * (y < *delta) as i32 as f64;
            *grad_norm += grad.powi(2);
            if *grad_norm != 0.0 {
                // max(0, delta - self.scale[h] / np.sqrt(3 * self.grad_norm[h]) * grad)
                let x = *delta - scale / (3.0 * *grad_norm).sqrt() * grad;
                *delta = if x > 0.0 { x } else { 0.0 };
            }
        };
        for &s in calib {
            update(s, &mut delta, &mut grad_norm);
        }
        let mut out = Vec::new();
        for &s in test {
            out.push(delta); // predict(h) = (-delta, delta)
            update(s, &mut delta, &mut grad_norm);
        }
        out
    }

    #[test]
    fn reference_convention_matches_the_transcription_of_ogd_py() {
        use crate::calibrators::online_conformal::*;
        let (val, test) = reference_stream();
        let want = ogd_py(&remove_outliers(&val), &test, 1.0 - 0.1);
        let ours = run_reference_stream("sf_ogd", "{convention: reference}");
        assert_same_bits(&ours, &want);
        // The default stays the default, and differs.
        assert_ne!(run_reference_stream("sf_ogd", "{}"), ours);
    }
}
