//! `ellipse` (SPEC §4, after MultiDimSPCI's residual ellipsoids): per future step a
//! 2×2 shape S_j of the top mode's residual in the sample's heading frame (the last
//! observed velocity; the world frame below `speed_floor`), fitted on the validation
//! stream with shrinkage (see `covariance.rs`). s = max_j sqrt(e_jᵀ S_j⁻¹ e_j) / sigma_j
//! with e_j in the heading frame and sigma_j = sigma(x)_j · s_j; the step-j region is an
//! ellipse of area π q² sigma_j² sqrt(det S_j).
//!
//! S_j is normalised to det 1 (orientation and aspect ratio), so `horizon` carries the
//! size: `fitted` (the default) fits s_j as the RMS Mahalanobis norm of step j, `flat`
//! gives every step the same size.
use super::common::{
    draw_level, fill_area, heading, max_residual, point, write_residual, Horizon, StepScale,
};
use super::covariance::{
    self, ellipse_shape, fit_shapes, mahalanobis, residual, shape_at, StepShape,
};
use cuqds_contract::{defaults, Plugin, PluginResult, Region, SampleView, Shape, StreamView};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

pub const PLUGIN: Plugin<dyn Region> = Plugin {
    summary: "ellipse per step from the residual covariance in the heading frame (fitted)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.within("shrinkage", p.shrinkage, 0.0, 1.0);
        c.non_negative("speed_floor", p.speed_floor);
        c.finish()?;
        Ok(Box::new(Ellipse {
            scale: StepScale::new(p.horizon, &ctx.path),
            shrinkage: p.shrinkage,
            speed_floor: p.speed_floor,
            shapes: Vec::new(),
        }))
    },
};

#[derive(Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// `fitted` (per-step size from validation) or `flat` (one size for all steps).
    pub horizon: Horizon,
    /// λ in [0, 1]: S ← (1 − λ) S + λ (tr S / 2) I.
    pub shrinkage: f64,
    /// m/s: slower agents have no heading and use the world frame.
    pub speed_floor: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            horizon: Horizon::Fitted,
            shrinkage: 0.1,
            speed_floor: 0.5,
        }
    }
}

pub struct Ellipse {
    scale: StepScale,
    shrinkage: f64,
    speed_floor: f64,
    shapes: Vec<StepShape>,
}

impl Ellipse {
    #[inline]
    fn step(&self, s: &SampleView, frame: (f64, f64), j: usize, ex: f64, ey: f64) -> f64 {
        let sigma = self.scale.sigma(s, j);
        mahalanobis(shape_at(&self.shapes, j), frame, ex, ey, sigma)
    }
}

impl Region for Ellipse {
    fn fit(&mut self, val: &StreamView) -> PluginResult<()> {
        let keys = &self.scale.keys;
        self.shapes = fit_shapes(val, keys, keys.name(), self.shrinkage, self.speed_floor)?;
        let (shapes, floor) = (&self.shapes, self.speed_floor);
        self.scale.fit(val, |s, truth, j| {
            let (ex, ey) = residual(s.top_mode(), truth, j);
            mahalanobis(shape_at(shapes, j), heading(s, floor), ex, ey, 1.0)
        })
    }
    fn fit_report(&self) -> Vec<(String, f64)> {
        let mut out = Vec::new();
        covariance::report(&self.shapes, &mut out);
        self.scale.profile.report(&mut out);
        out
    }
    fn score(&self, s: &SampleView, truth: &[f64]) -> f64 {
        let frame = heading(s, self.speed_floor);
        max_residual(s.top_mode(), truth, |j, ex, ey| {
            self.step(s, frame, j, ex, ey)
        })
    }
    fn step_scores(&self, s: &SampleView, truth: &[f64], out: &mut [f64]) {
        let frame = heading(s, self.speed_floor);
        write_residual(s.top_mode(), truth, out, |j, ex, ey| {
            self.step(s, frame, j, ex, ey)
        });
    }
    fn area(&self, s: &SampleView, q: f64, out: &mut [f64]) {
        fill_area(q, out, |q, j| {
            PI * (q * self.scale.sigma(s, j)).powi(2) * shape_at(&self.shapes, j).sqrt_det()
        });
    }
    fn shapes(&self, s: &SampleView, q: f64, j: usize, out: &mut Vec<Shape>) {
        if let Some(q) = draw_level(q, out) {
            let frame = heading(s, self.speed_floor);
            let rho = q * self.scale.sigma(s, j);
            let centre = point(s.top_mode(), j);
            out.push(ellipse_shape(shape_at(&self.shapes, j), frame, centre, rho));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::suite::{build, validation};
    use cuqds_contract::{Region, SampleView, Shape};

    fn fitted(params: &str) -> Box<dyn Region> {
        let mut r = build("ellipse", params).unwrap();
        r.fit(&validation().view()).unwrap();
        r
    }

    const MODES: [f64; 12] = [0.9, 0.4, 1.8, 0.9, 2.6, 1.5, 3.5, 2.0, 4.4, 2.4, 5.2, 3.1];
    const TRUTH: [f64; 12] = [1.0, 0.1, 2.2, 0.8, 2.1, 1.9, 3.9, 2.6, 4.0, 2.0, 6.0, 3.0];

    fn view<'a>(history: &'a [f64], modes: &'a [f64]) -> SampleView<'a> {
        SampleView {
            modes,
            probs: &[1.0],
            top: 0,
            sigma: &[0.7],
            history,
            dt: 0.4,
        }
    }

    /// Step scores, areas and shapes at q = 1.3 of a sample.
    fn outputs(r: &dyn Region, s: &SampleView, truth: &[f64]) -> (Vec<u64>, Vec<u64>, Vec<Shape>) {
        let (mut st, mut a, mut sh) = (vec![0.0; 6], vec![0.0; 6], Vec::new());
        r.step_scores(s, truth, &mut st);
        r.area(s, 1.3, &mut a);
        for j in 0..6 {
            r.shapes(s, 1.3, j, &mut sh);
        }
        let bits = |v: Vec<f64>| v.into_iter().map(f64::to_bits).collect();
        (bits(st), bits(a), sh)
    }

    #[test]
    fn standing_agents_fall_back_to_the_world_frame() {
        let r = fitted("{}");
        // Below the 0.5 m/s floor (0.05 m in 0.4 s) in two directions, a one-point
        // history and a still one: all the world frame.
        let still = outputs(r.as_ref(), &view(&[0.0, 0.0, 0.0, 0.0], &MODES), &TRUTH);
        for h in [
            &[-0.05, 0.0, 0.0, 0.0][..],
            &[0.0, 0.05, 0.0, 0.0],
            &[0.0, 0.0],
        ] {
            assert_eq!(
                outputs(r.as_ref(), &view(h, &MODES), &TRUTH),
                still,
                "{h:?}"
            );
        }
        // A walking agent (2.5 m/s along +y) turns the anisotropic shape.
        let moving = outputs(r.as_ref(), &view(&[0.0, -1.0, 0.0, 0.0], &MODES), &TRUTH);
        assert_ne!(moving.0, still.0);
        let Shape::Ellipse { angle, .. } = moving.2[0] else {
            panic!()
        };
        let Shape::Ellipse { angle: world, .. } = still.2[0] else {
            panic!()
        };
        let turn = (angle - world).rem_euclid(std::f64::consts::PI);
        assert!((turn - std::f64::consts::FRAC_PI_2).abs() < 1e-9, "{turn}");
    }

    #[test]
    fn rotating_a_moving_sample_rotates_its_region() {
        let r = fitted("{}");
        let rot = |v: &[f64], a: f64| -> Vec<f64> {
            let (s, c) = a.sin_cos();
            v.chunks(2)
                .flat_map(|p| [c * p[0] - s * p[1], s * p[0] + c * p[1]])
                .collect()
        };
        let h = [-1.0, -0.3, 0.0, 0.0];
        let (s0, a0) = {
            let v = view(&h, &MODES);
            (r.score(&v, &TRUTH), outputs(r.as_ref(), &v, &TRUTH).1)
        };
        for a in [0.4, 2.0, -2.9] {
            let (h, m, t) = (rot(&h, a), rot(&MODES, a), rot(&TRUTH, a));
            let v = view(&h, &m);
            let s = r.score(&v, &t);
            assert!((s - s0).abs() <= 1e-12 * s0, "{s} vs {s0}");
            let area = outputs(r.as_ref(), &v, &t).1;
            for (x, y) in area.iter().zip(&a0) {
                let (x, y) = (f64::from_bits(*x), f64::from_bits(*y));
                assert!((x - y).abs() <= 1e-12 * y);
            }
        }
    }

    #[test]
    fn the_fitted_shape_is_long_along_the_heading() {
        // The testkit's error is 0.3 times as wide across the heading as along it for
        // moving agents (variances 1 : 0.09); a fifth of the agents stand, so their
        // residuals are in the world frame, isotropic on average (0.545 : 0.545). The
        // mixture's ratio is (0.8 + 0.109) / (0.072 + 0.109) ≈ 5.0.
        let r = fitted("{shrinkage: 0.0}");
        let rep = r.fit_report();
        let get = |k: &str| rep.iter().find(|(n, _)| n == k).unwrap().1;
        for j in 0..6 {
            let (a, c) = (get(&format!("S_{j}.00")), get(&format!("S_{j}.11")));
            let det = a * c - get(&format!("S_{j}.01")).powi(2);
            assert!((det - 1.0).abs() < 1e-9, "{det}");
            assert!(a / c > 4.0 && a / c < 6.2, "step {j}: {a} / {c}");
        }
    }
}
