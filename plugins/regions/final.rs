//! `final` (SPEC §4): s = the final-step Euclidean displacement of the top mode /
//! sigma_J; the old `score: final` bit for bit with `horizon: flat` (the default).
//!
//! The region constrains the last step only: its projection on any earlier step is the
//! whole plane. So the step scores are 0 before the last step (every point is in the
//! step-j region whenever q >= 0) and the area there is +inf for q >= 0 (0 for q < 0,
//! where the region is empty). That is the honest size of what `final` certifies; a
//! mean area over the horizon is therefore infinite, and `area_final` (the last step,
//! π (q sigma_J)²) is the number to compare it by.
use super::common::{displacement, draw_level, Horizon, Level, StepScale};
use cuqds_contract::{defaults, Plugin, PluginResult, Region, SampleView, Shape, StreamView};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

pub const PLUGIN: Plugin<dyn Region> = Plugin {
    summary: "final step only: the last step's Euclidean displacement / sigma_J",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        Ok(Box::new(Final {
            scale: StepScale::new(p.horizon, &ctx.path),
        }))
    },
};

#[derive(Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// `flat` (sigma_J as given) or `fitted` (times s_J fitted on validation).
    pub horizon: Horizon,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            horizon: Horizon::Flat,
        }
    }
}

pub struct Final {
    scale: StepScale,
}

impl Region for Final {
    fn fit(&mut self, val: &StreamView) -> PluginResult<()> {
        self.scale
            .fit(val, |s, truth, j| displacement(s.top_mode(), truth, j))
    }
    fn fit_report(&self) -> Vec<(String, f64)> {
        let mut out = Vec::new();
        self.scale.profile.report(&mut out);
        out
    }
    fn score(&self, s: &SampleView, truth: &[f64]) -> f64 {
        let pred = s.top_mode();
        let n = pred.len();
        if n < 2 {
            return 0.0;
        }
        let j = n / 2 - 1;
        (truth[n - 2] - pred[n - 2]).hypot(truth[n - 1] - pred[n - 1]) / self.scale.sigma(s, j)
    }
    fn step_scores(&self, s: &SampleView, truth: &[f64], out: &mut [f64]) {
        out.fill(0.0);
        if let Some(last) = out.last_mut() {
            *last = self.score(s, truth);
        }
    }
    fn area(&self, s: &SampleView, q: f64, out: &mut [f64]) {
        let free = if q >= 0.0 { f64::INFINITY } else { 0.0 };
        out.fill(free);
        let j = out.len().saturating_sub(1);
        if let Some(last) = out.last_mut() {
            *last = match Level::of(q) {
                Level::Null => 0.0,
                Level::Infinite => f64::INFINITY,
                Level::Finite(q) => PI * (q * self.scale.sigma(s, j)).powi(2),
            };
        }
    }
    fn shapes(&self, s: &SampleView, q: f64, j: usize, out: &mut Vec<Shape>) {
        let Some(q) = draw_level(q, out) else {
            return;
        };
        let last = s.pred_len().saturating_sub(1);
        if j < last {
            out.push(Shape::Plane);
        } else {
            let r = q * self.scale.sigma(s, last);
            let m = s.top_mode();
            out.push(Shape::Ellipse {
                centre: [m[2 * last], m[2 * last + 1]],
                semi: [r, r],
                angle: 0.0,
            });
        }
    }
}
