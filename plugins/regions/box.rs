//! `box` (the paper's region, the default; SPEC §4): s = max over all J×2 coordinates
//! of |y − f(x)| / sigma_j around the top mode, so the step-j region is the square of
//! half-width q·sigma_j and its area (2 q sigma_j)². With `horizon: flat` (the default)
//! the score is the old `score: box` bit for bit.
use super::common::{
    draw_level, fill_area, max_residual, point, write_residual, Horizon, StepScale,
};
use cuqds_contract::{defaults, Plugin, PluginResult, Region, SampleView, Shape, StreamView};
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn Region> = Plugin {
    summary: "square per step: max over all J×D coordinates of |y - f(x)| / sigma_j (the paper's)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        Ok(Box::new(BoxRegion {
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

pub struct BoxRegion {
    scale: StepScale,
}

/// The Chebyshev (max-coordinate) error of step j.
#[inline]
fn chebyshev(mode: &[f64], truth: &[f64], j: usize) -> f64 {
    (truth[2 * j] - mode[2 * j])
        .abs()
        .max((truth[2 * j + 1] - mode[2 * j + 1]).abs())
}

impl BoxRegion {
    /// The step-j score of the residual (ex, ey).
    #[inline]
    fn step(&self, s: &SampleView, j: usize, ex: f64, ey: f64) -> f64 {
        ex.abs().max(ey.abs()) / self.scale.sigma(s, j)
    }
}

impl Region for BoxRegion {
    fn fit(&mut self, val: &StreamView) -> PluginResult<()> {
        self.scale
            .fit(val, |s, truth, j| chebyshev(s.top_mode(), truth, j))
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
        fill_area(q, out, |q, j| (2.0 * q * self.scale.sigma(s, j)).powi(2));
    }
    fn shapes(&self, s: &SampleView, q: f64, j: usize, out: &mut Vec<Shape>) {
        if let Some(q) = draw_level(q, out) {
            let h = q * self.scale.sigma(s, j);
            out.push(Shape::Rect {
                centre: point(s.top_mode(), j),
                half: [h, h],
                angle: 0.0,
            });
        }
    }
}
