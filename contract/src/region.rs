//! The region family (SPEC §4, issue 18): prediction regions over the J future steps.
//!
//! A region plugin turns one sample's K modes, its sigma and a scalar threshold q into
//! a set of futures, region(q) = {y : score(y) <= q}, so that every calibrator (which
//! only ever sees the scalar score stream) works with every region. The region also
//! says where each future point may lie on its own (`step_scores`, for
//! `coverage_per_horizon`), how large that per-step set is in m² (`area`), and which
//! primitive shapes draw it (`shapes`, for the gallery). Shape parameters may be fitted
//! on the validation stream (`fit`); the test stream is never shown to a region.
//!
//! The views borrow the harness's flat buffers ([`Trajectories`], [`Predictions`],
//! [`Sigmas`]) without copying, so scoring a stream is one pass over slices.
use crate::data::{Predictions, Sigmas, Trajectories, D};
use crate::error::PluginResult;

/// One sample as a region sees it: inputs and predictions, never the truth (which is
/// passed separately, only when scoring).
#[derive(Debug, Clone, Copy)]
pub struct SampleView<'a> {
    /// The K modes, `K × J × 2` row-major, in the sample's frame.
    pub modes: &'a [f64],
    /// Their probabilities (K, non-negative, need not sum to one).
    pub probs: &'a [f64],
    /// Index of the most probable mode (first one wins a tie): the interval's mode.
    pub top: usize,
    /// Sigma of the top mode: 1 value (every step) or J values, each > 0.
    pub sigma: &'a [f64],
    /// The observed history, `L × 2` row-major (the last point is the present).
    pub history: &'a [f64],
    /// Seconds between steps (for speeds, e.g. the heading's speed floor).
    pub dt: f64,
}

impl<'a> SampleView<'a> {
    /// K, the number of modes.
    pub fn k(&self) -> usize {
        self.probs.len()
    }
    /// J, the number of future steps.
    pub fn pred_len(&self) -> usize {
        self.modes.len() / (D * self.probs.len().max(1))
    }
    /// Mode `k`, `J × 2`.
    pub fn mode(&self, k: usize) -> &'a [f64] {
        let m = self.pred_len() * D;
        &self.modes[k * m..(k + 1) * m]
    }
    /// The top mode, `J × 2`.
    pub fn top_mode(&self) -> &'a [f64] {
        self.mode(self.top)
    }
    /// Sigma of future step `j` (a scalar sigma applies to every step).
    #[inline]
    pub fn sigma_at(&self, j: usize) -> f64 {
        if self.sigma.len() == 1 {
            self.sigma[0]
        } else {
            self.sigma[j]
        }
    }
}

/// A whole stream (in practice: the validation stream given to [`Region::fit`]): the
/// samples, the model's predictions and the estimator's sigma, index-aligned.
#[derive(Debug, Clone, Copy)]
pub struct StreamView<'a> {
    pub data: &'a Trajectories,
    pub preds: &'a Predictions,
    pub sigma: &'a Sigmas,
}

impl<'a> StreamView<'a> {
    pub fn len(&self) -> usize {
        self.data.len()
    }
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
    /// J.
    pub fn pred_len(&self) -> usize {
        self.data.pred_len
    }
    /// Sample `i` (everything but its truth).
    pub fn sample(&self, i: usize) -> SampleView<'a> {
        let k = self.preds.modes_per_sample;
        let m = self.preds.pred_len * D * k;
        SampleView {
            modes: &self.preds.modes[i * m..(i + 1) * m],
            probs: self.preds.probs_of(i),
            top: self.preds.top_mode(i),
            sigma: self.sigma.of(i),
            history: self.data.history_of(i),
            dt: self.data.dt,
        }
    }
    /// The observed future of sample `i`, `J × 2`.
    pub fn truth(&self, i: usize) -> &'a [f64] {
        self.data.future_of(i)
    }
}

/// A primitive planar set, in the sample's frame: a step's region is the union of the
/// shapes [`Region::shapes`] returns for it. Used to draw regions; the tests also use it
/// to check that scores, areas and shapes describe the same set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// `{centre + rot(angle)·(a·cos t, b·sin t)}` filled: semi-axes `semi = [a, b]`,
    /// `angle` in radians from +x (a disc when a == b).
    Ellipse {
        centre: [f64; 2],
        semi: [f64; 2],
        angle: f64,
    },
    /// A rectangle with half side lengths `half`, rotated by `angle` (radians).
    Rect {
        centre: [f64; 2],
        half: [f64; 2],
        angle: f64,
    },
    /// The whole plane: the step is not constrained (infinite q, or a step `final`
    /// leaves free).
    Plane,
}

impl Shape {
    /// Whether `p` lies in the shape after scaling it by `scale` about its centre
    /// (`scale` 1 is the shape itself; the tests probe 1 ± ε).
    pub fn contains_scaled(&self, p: [f64; 2], scale: f64) -> bool {
        let local = |centre: [f64; 2], angle: f64| {
            let (s, c) = angle.sin_cos();
            let (dx, dy) = (p[0] - centre[0], p[1] - centre[1]);
            (c * dx + s * dy, -s * dx + c * dy)
        };
        match *self {
            Shape::Ellipse {
                centre,
                semi,
                angle,
            } => {
                let (u, v) = local(centre, angle);
                (u / (semi[0] * scale)).powi(2) + (v / (semi[1] * scale)).powi(2) <= 1.0
            }
            Shape::Rect {
                centre,
                half,
                angle,
            } => {
                let (u, v) = local(centre, angle);
                u.abs() <= half[0] * scale && v.abs() <= half[1] * scale
            }
            Shape::Plane => true,
        }
    }
    /// Axis-aligned bounding box `[x_min, y_min, x_max, y_max]`; `None` for the plane.
    pub fn bbox(&self) -> Option<[f64; 4]> {
        let (centre, ex, ey) = match *self {
            Shape::Ellipse {
                centre,
                semi,
                angle,
            } => {
                let (s, c) = angle.sin_cos();
                (
                    centre,
                    (semi[0] * c).hypot(semi[1] * s),
                    (semi[0] * s).hypot(semi[1] * c),
                )
            }
            Shape::Rect {
                centre,
                half,
                angle,
            } => {
                let (s, c) = angle.sin_cos();
                let (s, c) = (s.abs(), c.abs());
                (centre, half[0] * c + half[1] * s, half[0] * s + half[1] * c)
            }
            Shape::Plane => return None,
        };
        Some([
            centre[0] - ex,
            centre[1] - ey,
            centre[0] + ex,
            centre[1] + ey,
        ])
    }
}

/// A prediction region (SPEC §4). `region(q) = {y : score(y) <= q}`; covered means
/// `score <= q` (inclusive, [`crate::is_miss`]).
///
/// Every method but `fit` is pure (`&self`) and is called in parallel over samples.
/// `truth` and the modes are `J × 2` in the sample's frame; `out` has J entries.
pub trait Region: Send + Sync {
    /// Fit shape parameters on the validation stream, in stream order, before any
    /// scoring. The harness calls it once per region, with the validation stream only,
    /// so a region is causal on the test stream by construction. Errors that depend on
    /// the data (e.g. more modes asked for than the model predicts, or a fitted option
    /// with an empty validation stream) are `PluginError::Config` naming the key.
    fn fit(&mut self, _val: &StreamView) -> PluginResult<()> {
        Ok(())
    }
    /// What `fit` found (per-step scales, covariances, weights), as (name, value)
    /// pairs for the run's logs. Default: nothing.
    fn fit_report(&self) -> Vec<(String, f64)> {
        Vec::new()
    }
    /// The nonconformity score s(x, y) >= 0.
    fn score(&self, sample: &SampleView, truth: &[f64]) -> f64;
    /// Per-step scores: point j of `truth` lies in the step-j region at q exactly when
    /// `out[j] <= q` (the step-j region is the projection of region(q) on step j). For
    /// the max-type regions `score == max_j out[j]`; for unions of modes
    /// `max_j out[j] <= score` (a point may be near different modes at different steps).
    fn step_scores(&self, sample: &SampleView, truth: &[f64], out: &mut [f64]);
    /// Area in m² of the step-j region at threshold `q`, for each step j. `+inf` q gives
    /// `+inf`; q <= 0 gives 0 (a measure-zero or empty set), except that a step the
    /// region does not constrain is `+inf` for every q >= 0.
    fn area(&self, sample: &SampleView, q: f64, out: &mut [f64]);
    /// The step-j region at q as a union of primitive shapes (appended to `out`, which
    /// the caller clears). For unions of modes the n-th shape belongs to the n-th kept
    /// mode at every step. Empty when the region is empty (q < 0).
    fn shapes(&self, sample: &SampleView, q: f64, j: usize, out: &mut Vec<Shape>);
}
