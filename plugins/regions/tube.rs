//! `tube` (SPEC §4): s = max over future steps of the Euclidean displacement of the top
//! mode / sigma_j, so the step-j region is the disc of radius q·sigma_j and its area
//! π (q sigma_j)². With `horizon: flat` (the default) the score is the old
//! `score: tube` bit for bit.
use super::common::{
    displacement, draw_level, fill_area, max_residual, point, write_residual, Horizon, StepScale,
};
use cuqds_contract::{defaults, Plugin, PluginResult, Region, SampleView, Shape, StreamView};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

pub const PLUGIN: Plugin<dyn Region> = Plugin {
    summary: "disc per step: max over steps of the Euclidean displacement / sigma_j",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        Ok(Box::new(Tube {
            scale: StepScale::new(p.horizon, &ctx.path),
        }))
    },
};

#[derive(Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// `flat` (sigma_j as given) or `fitted` (times a per-step profile from validation).
    pub horizon: Horizon,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            horizon: Horizon::Flat,
        }
    }
}

pub struct Tube {
    scale: StepScale,
}

impl Tube {
    /// The step-j score of the residual (ex, ey) (`hypot`, as the old `tube`).
    #[inline]
    fn step(&self, s: &SampleView, j: usize, ex: f64, ey: f64) -> f64 {
        ex.hypot(ey) / self.scale.sigma(s, j)
    }
}

impl Region for Tube {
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
        max_residual(s.top_mode(), truth, |j, ex, ey| self.step(s, j, ex, ey))
    }
    fn step_scores(&self, s: &SampleView, truth: &[f64], out: &mut [f64]) {
        write_residual(s.top_mode(), truth, out, |j, ex, ey| {
            self.step(s, j, ex, ey)
        });
    }
    fn area(&self, s: &SampleView, q: f64, out: &mut [f64]) {
        fill_area(q, out, |q, j| PI * (q * self.scale.sigma(s, j)).powi(2));
    }
    fn shapes(&self, s: &SampleView, q: f64, j: usize, out: &mut Vec<Shape>) {
        if let Some(q) = draw_level(q, out) {
            let r = q * self.scale.sigma(s, j);
            out.push(Shape::Ellipse {
                centre: point(s.top_mode(), j),
                semi: [r, r],
                angle: 0.0,
            });
        }
    }
}
