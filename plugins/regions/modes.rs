//! `modes` (SPEC §4, after PCP and HD-PCP): the union over the kept modes of per-mode
//! tubes or ellipses, so that a multimodal future is covered by regions around several
//! modes instead of one large region around the top mode.
//!
//! * Kept modes: the top `m` by probability, or the smallest set holding probability
//!   mass `p` (probabilities renormalised; HD-PCP style); neither given: all K modes.
//!   Ties keep the earlier mode (a stable sort, as the accuracy metrics do), so the top
//!   mode is always kept.
//! * Each kept mode k has the tube (or, with `shape: ellipse`, the heading-frame
//!   ellipse fitted on the top mode's residuals) of the top mode, translated to mode k;
//!   every mode uses the sample's sigma_j · s_j (the estimator gives one sigma).
//! * s = min over kept modes of that mode's max-over-steps score: y is covered when one
//!   mode's region holds the whole future. The step-j region (the projection) is the
//!   union of the modes' step-j discs or ellipses, so the step score is the min over
//!   modes of the mode's step-j score, and max_j step_j <= s.
//! * Area: the exact area of that union, overlaps counted once (`union.rs`: Green's
//!   theorem on the uncovered arcs; ellipses whitened to discs first).
use super::common::{
    displacement, draw_level, fill_area, heading, max_residual, norm, point, to_frame, Horizon,
    StepScale,
};
use super::covariance::{
    self, ellipse_shape, fit_shapes, mahalanobis, residual, shape_at, StepShape,
};
use super::union::{union_area, UnionScratch};
use cuqds_contract::{defaults, Plugin, PluginResult, Region, SampleView, Shape, StreamView};
use serde::{Deserialize, Serialize};
use std::cell::RefCell;

pub const PLUGIN: Plugin<dyn Region> = Plugin {
    summary: "union over the kept modes (top m, or mass p) of per-mode tubes or ellipses",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        if let Some(m) = p.m {
            c.at_least("m", m, 1);
        }
        if let Some(mass) = p.p {
            c.require("p", mass > 0.0 && mass <= 1.0, "a number in (0, 1]", mass);
        }
        if p.m.is_some() && p.p.is_some() {
            c.fail(
                "p",
                "give either m (the top m modes) or p (the modes holding mass p), not both",
            );
        }
        c.within("shrinkage", p.shrinkage, 0.0, 1.0);
        c.non_negative("speed_floor", p.speed_floor);
        c.finish()?;
        let keep = match (p.m, p.p) {
            (Some(m), _) => Keep::Top(m),
            (None, Some(mass)) => Keep::Mass(mass),
            (None, None) => Keep::All,
        };
        Ok(Box::new(Modes {
            keep,
            shape: p.shape,
            scale: StepScale::new(p.horizon, &ctx.path),
            shrinkage: p.shrinkage,
            speed_floor: p.speed_floor,
            shapes: Vec::new(),
        }))
    },
};

/// The region around each kept mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModeShape {
    Tube,
    Ellipse,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Keep the top m modes (at most K; checked when the model's K is known).
    pub m: Option<usize>,
    /// Keep the smallest set of modes holding this probability mass, in (0, 1].
    pub p: Option<f64>,
    /// `tube` or `ellipse` (then `shrinkage` and `speed_floor` as for `ellipse`).
    pub shape: ModeShape,
    pub horizon: Horizon,
    pub shrinkage: f64,
    pub speed_floor: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            m: None,
            p: None,
            shape: ModeShape::Tube,
            horizon: Horizon::Fitted,
            shrinkage: 0.1,
            speed_floor: 0.5,
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum Keep {
    All,
    Top(usize),
    Mass(f64),
}

pub struct Modes {
    keep: Keep,
    shape: ModeShape,
    scale: StepScale,
    shrinkage: f64,
    speed_floor: f64,
    shapes: Vec<StepShape>,
}

thread_local! {
    /// Scratch space of the union areas, reused by the samples a thread scores.
    static SCRATCH: RefCell<(UnionScratch, Vec<[f64; 2]>)> = RefCell::default();
}

/// The modes kept by `keep`, most probable first (stable: ties keep the earlier mode).
fn kept(keep: Keep, probs: &[f64]) -> Vec<usize> {
    let k = probs.len();
    let mut idx: Vec<usize> = (0..k).collect();
    idx.sort_by(|&a, &b| probs[b].total_cmp(&probs[a]));
    let n = match keep {
        Keep::All => k,
        Keep::Top(m) => m.min(k),
        Keep::Mass(mass) => {
            let total: f64 = probs.iter().sum();
            let uniform = !(total > 0.0 && total.is_finite());
            // Rounding must not drop the last mode when p = 1.
            let need = mass * (1.0 - 1e-12);
            let mut cum = 0.0;
            let mut n = k;
            for (c, &i) in idx.iter().enumerate() {
                cum += if uniform {
                    1.0 / k as f64
                } else {
                    probs[i] / total
                };
                if cum >= need {
                    n = c + 1;
                    break;
                }
            }
            n
        }
    };
    idx.truncate(n.max(1));
    idx
}

impl Modes {
    /// Mode `mode`'s step-j score (sigma_j includes the profile).
    #[inline]
    fn step(&self, s: &SampleView, frame: (f64, f64), j: usize, ex: f64, ey: f64) -> f64 {
        let sigma = self.scale.sigma(s, j);
        match self.shape {
            ModeShape::Tube => norm(ex, ey) / sigma,
            ModeShape::Ellipse => mahalanobis(shape_at(&self.shapes, j), frame, ex, ey, sigma),
        }
    }
    /// The union area of every step at q into `out` (scratch space from the caller).
    #[allow(clippy::too_many_arguments)]
    fn union_areas(
        &self,
        s: &SampleView,
        frame: (f64, f64),
        keep: &[usize],
        q: f64,
        out: &mut [f64],
        scratch: &mut UnionScratch,
        centres: &mut Vec<[f64; 2]>,
    ) {
        let m = s.pred_len() * 2;
        fill_area(q, out, |q, j| {
            let sigma = self.scale.sigma(s, j);
            centres.clear();
            let mut unit_area = 0.0;
            for &k in keep {
                let c = [s.modes[k * m + 2 * j], s.modes[k * m + 2 * j + 1]];
                let (c, a) = self.unit(frame, c, j, sigma);
                centres.push(c);
                unit_area = a;
            }
            union_area(centres, q, scratch) * unit_area
        });
    }
    /// Point c in the units where every step-j region is a disc of radius q, and the
    /// area of one such unit in m².
    #[inline]
    fn unit(&self, frame: (f64, f64), c: [f64; 2], j: usize, sigma: f64) -> ([f64; 2], f64) {
        match self.shape {
            ModeShape::Tube => ([c[0] / sigma, c[1] / sigma], sigma * sigma),
            ModeShape::Ellipse => {
                let shape = shape_at(&self.shapes, j);
                let (z0, z1) = to_frame(frame, c[0] / sigma, c[1] / sigma);
                let (w0, w1) = shape.whiten(z0, z1);
                ([w0, w1], sigma * sigma * shape.sqrt_det())
            }
        }
    }
}

impl Region for Modes {
    fn fit(&mut self, val: &StreamView) -> PluginResult<()> {
        let keys = &self.scale.keys;
        let k = val.preds.modes_per_sample;
        if let Keep::Top(m) = self.keep {
            if k > 0 && m > k {
                return Err(keys.error(
                    keys.param("m"),
                    format!("m = {m} modes asked for, but the model predicts K = {k}"),
                ));
            }
        }
        if self.shape == ModeShape::Ellipse {
            let path = keys.param("shape");
            self.shapes = fit_shapes(val, keys, path, self.shrinkage, self.speed_floor)?;
        }
        let (shapes, floor, shape) = (&self.shapes, self.speed_floor, self.shape);
        self.scale.fit(val, |s, truth, j| match shape {
            ModeShape::Tube => displacement(s.top_mode(), truth, j),
            ModeShape::Ellipse => {
                let (ex, ey) = residual(s.top_mode(), truth, j);
                mahalanobis(shape_at(shapes, j), heading(s, floor), ex, ey, 1.0)
            }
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
        kept(self.keep, s.probs)
            .iter()
            .map(|&k| max_residual(s.mode(k), truth, |j, ex, ey| self.step(s, frame, j, ex, ey)))
            .fold(f64::INFINITY, f64::min)
    }
    fn step_scores(&self, s: &SampleView, truth: &[f64], out: &mut [f64]) {
        let frame = heading(s, self.speed_floor);
        out.fill(f64::INFINITY);
        for k in kept(self.keep, s.probs) {
            let steps = s.mode(k).chunks_exact(2).zip(truth.chunks_exact(2));
            for (j, ((p, t), o)) in steps.zip(out.iter_mut()).enumerate() {
                *o = o.min(self.step(s, frame, j, t[0] - p[0], t[1] - p[1]));
            }
        }
    }
    fn area(&self, s: &SampleView, q: f64, out: &mut [f64]) {
        let frame = heading(s, self.speed_floor);
        let keep = kept(self.keep, s.probs);
        SCRATCH.with(|cell| {
            let (scratch, centres) = &mut *cell.borrow_mut();
            self.union_areas(s, frame, &keep, q, out, scratch, centres);
        });
    }
    fn shapes(&self, s: &SampleView, q: f64, j: usize, out: &mut Vec<Shape>) {
        let Some(q) = draw_level(q, out) else {
            return;
        };
        let frame = heading(s, self.speed_floor);
        let rho = q * self.scale.sigma(s, j);
        for k in kept(self.keep, s.probs) {
            let centre = point(s.mode(k), j);
            out.push(match self.shape {
                ModeShape::Tube => Shape::Ellipse {
                    centre,
                    semi: [rho, rho],
                    angle: 0.0,
                },
                ModeShape::Ellipse => ellipse_shape(shape_at(&self.shapes, j), frame, centre, rho),
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::suite::{build, validation};
    use super::super::testkit::{stream, Gen};
    use super::{kept, Keep};
    use cuqds_contract::{PluginError, Region};

    fn fitted(name: &str, params: &str) -> Box<dyn Region> {
        let mut r = build(name, params).unwrap();
        r.fit(&validation().view()).unwrap();
        r
    }

    #[test]
    fn one_mode_is_the_tube_or_the_ellipse() {
        let o = stream(Gen {
            modes: 1,
            ..Gen::new(200, 31)
        });
        let v = o.view();
        let pairs = [
            ("{}", "tube", "{horizon: fitted}"),
            ("{m: 1}", "tube", "{horizon: fitted}"),
            ("{p: 0.5}", "tube", "{horizon: fitted}"),
            ("{m: 3, horizon: flat}", "tube", "{}"),
            ("{shape: ellipse}", "ellipse", "{}"),
        ];
        let (mut a, mut b) = (vec![0.0; 6], vec![0.0; 6]);
        for (params, single, sp) in pairs {
            let (m, t) = (fitted("modes", params), fitted(single, sp));
            for i in 0..v.len() {
                let s = v.sample(i);
                // `modes` uses sqrt(x² + y²), `tube` keeps the old score's hypot.
                let (x, y) = (m.score(&s, v.truth(i)), t.score(&s, v.truth(i)));
                assert!((x - y).abs() <= 1e-14 * y, "{params}: {x} vs {y}");
                m.area(&s, 1.7, &mut a);
                t.area(&s, 1.7, &mut b);
                for (x, y) in a.iter().zip(&b) {
                    assert!((x - y).abs() <= 1e-12 * y, "{params}: {x} vs {y}");
                }
            }
        }
    }

    #[test]
    fn more_modes_than_the_model_has_fail_at_fit_naming_m() {
        let mut r = build("modes", "{m: 7}").unwrap();
        let e = r.fit(&validation().view()).unwrap_err();
        let PluginError::Config(p) = &e else {
            panic!("{e}")
        };
        assert_eq!(p.0[0].path, "region.params.m");
        assert!(p.0[0].message.contains("K = 6"), "{e}");
        fitted("modes", "{m: 6}");
    }

    #[test]
    fn kept_modes_by_count_and_by_mass() {
        let p = [0.2, 0.5, 0.3];
        assert_eq!(kept(Keep::All, &p), [1, 2, 0]);
        assert_eq!(kept(Keep::Top(2), &p), [1, 2]);
        assert_eq!(kept(Keep::Top(9), &p), [1, 2, 0]);
        assert_eq!(kept(Keep::Mass(0.5), &p), [1]);
        assert_eq!(kept(Keep::Mass(0.8), &p), [1, 2]);
        assert_eq!(kept(Keep::Mass(0.81), &p), [1, 2, 0]);
        assert_eq!(kept(Keep::Mass(1.0), &p), [1, 2, 0]);
        // Unnormalised, tied and all-zero probabilities: ties keep the earlier mode.
        assert_eq!(kept(Keep::Mass(0.5), &[4.0, 6.0, 10.0]), [2]);
        assert_eq!(kept(Keep::Top(2), &[0.3, 0.3, 0.4]), [2, 0]);
        assert_eq!(kept(Keep::Mass(0.5), &[0.0, 0.0, 0.0, 0.0]), [0, 1]);
    }

    #[test]
    fn the_union_is_between_its_largest_part_and_their_sum() {
        let o = stream(Gen::new(100, 32));
        let v = o.view();
        let r = fitted("modes", "{}");
        let t = fitted("tube", "{horizon: fitted}");
        let (mut u, mut one) = (vec![0.0; 6], vec![0.0; 6]);
        let mut shapes = Vec::new();
        for i in 0..v.len() {
            let s = v.sample(i);
            r.area(&s, 1.2, &mut u);
            t.area(&s, 1.2, &mut one);
            for j in 0..6 {
                shapes.clear();
                r.shapes(&s, 1.2, j, &mut shapes);
                assert_eq!(shapes.len(), 6);
                assert!(u[j] >= one[j] * (1.0 - 1e-12) && u[j] <= 6.0 * one[j] * (1.0 + 1e-12));
            }
        }
    }
}
