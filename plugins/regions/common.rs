//! Helpers shared by the region plugins (not a plugin): the `horizon` option and its
//! fitted per-step profile, key paths for errors found at fit time, the area
//! conventions for infinite and non-positive thresholds, and the conformal quantile.
use cuqds_contract::{PluginError, PluginResult, Problems, SampleView, Shape, StreamView};
use serde::{Deserialize, Serialize};

/// `horizon: flat | fitted` (SPEC §4): sigma_j as the estimator gives it, or times a
/// per-step profile s_j fitted on the validation stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Horizon {
    Flat,
    Fitted,
}

/// The per-step profile s_j (empty: flat, every s_j = 1).
///
/// `fitted` sets s_j to the RMS over the validation stream of the region's own per-step
/// error of the top mode divided by the estimator's sigma_j (the "RMS normalised error
/// of step j" of SPEC §4). It carries the growth of the error over the horizon that a
/// scalar sigma cannot; with J sigma values it rescales them. s_j keeps the scale of a
/// calibrated sigma (s_j ≈ 1 when sigma_j already is the RMS error of step j), so
/// thresholds stay of the order of 1 for calibrators that start from q0 = 1.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Profile(Vec<f64>);

impl Profile {
    /// s_j; 1 for a flat profile (and past the fitted horizon, which the harness never
    /// asks for: validation and test share J).
    #[inline]
    pub fn at(&self, j: usize) -> f64 {
        self.0.get(j).copied().unwrap_or(1.0)
    }

    /// Fit s_j on `val` when `horizon` is `fitted` (else flat). `err(sample, truth, j)`
    /// is the region's unnormalised per-step error of the top mode (e.g. the Euclidean
    /// displacement). Non-finite ratios are skipped. A step whose errors are all zero
    /// gets a floor of 1e-6 × the mean s_j (a zero scale would make 0/0 scores), and an
    /// all-zero profile is flat.
    pub fn fit(
        horizon: Horizon,
        val: &StreamView,
        keys: &Keys,
        err: impl Fn(&SampleView, &[f64], usize) -> f64,
    ) -> PluginResult<Profile> {
        if horizon == Horizon::Flat {
            return Ok(Profile::default());
        }
        keys.need_validation(val, keys.param("horizon"), "`horizon: fitted` fits s_j")?;
        let j_len = val.pred_len();
        let mut sum = vec![0.0f64; j_len];
        let mut count = vec![0usize; j_len];
        for i in 0..val.len() {
            let (s, truth) = (val.sample(i), val.truth(i));
            for j in 0..j_len {
                let r = err(&s, truth, j) / s.sigma_at(j);
                if r.is_finite() {
                    sum[j] += r * r;
                    count[j] += 1;
                }
            }
        }
        let rms: Vec<f64> = sum
            .iter()
            .zip(&count)
            .map(|(&s, &n)| if n > 0 { (s / n as f64).sqrt() } else { 0.0 })
            .collect();
        let mean = rms.iter().sum::<f64>() / j_len.max(1) as f64;
        if !(mean > 0.0 && mean.is_finite()) {
            return Ok(Profile::default());
        }
        Ok(Profile(rms.iter().map(|&r| r.max(1e-6 * mean)).collect()))
    }

    /// `s_0 .. s_{J-1}` for the fit report (nothing when flat).
    pub fn report(&self, out: &mut Vec<(String, f64)>) {
        for (j, &s) in self.0.iter().enumerate() {
            out.push((format!("s_{j}"), s));
        }
    }
}

/// The `horizon` option of one region and what it fitted: sigma_j · s_j.
#[derive(Debug, Clone)]
pub struct StepScale {
    pub horizon: Horizon,
    pub keys: Keys,
    pub profile: Profile,
}

impl StepScale {
    /// `params_path` is the builder's `ctx.path` (`region.params`).
    pub fn new(horizon: Horizon, params_path: &str) -> Self {
        Self {
            horizon,
            keys: Keys::new(params_path),
            profile: Profile::default(),
        }
    }
    /// Fit the profile (see [`Profile::fit`]).
    pub fn fit(
        &mut self,
        val: &StreamView,
        err: impl Fn(&SampleView, &[f64], usize) -> f64,
    ) -> PluginResult<()> {
        self.profile = Profile::fit(self.horizon, val, &self.keys, err)?;
        Ok(())
    }
    /// sigma_j · s_j. In `flat` mode s_j = 1 and the product is sigma_j bit for bit.
    #[inline]
    pub fn sigma(&self, s: &SampleView, j: usize) -> f64 {
        s.sigma_at(j) * self.profile.at(j)
    }
}

/// max(0, f(0, e_0), …) over the steps of the residual e_j = truth_j − mode_j, folded
/// left to right (the order and the start at 0 keep the old `score` plugins' results
/// bit for bit). `f(j, e_x, e_y)` is the step score.
#[inline]
pub fn max_residual(mode: &[f64], truth: &[f64], f: impl Fn(usize, f64, f64) -> f64) -> f64 {
    let mut s = 0.0f64;
    for (j, (p, t)) in mode.chunks_exact(2).zip(truth.chunks_exact(2)).enumerate() {
        s = s.max(f(j, t[0] - p[0], t[1] - p[1]));
    }
    s
}

/// `out[j] = f(j, e_x, e_y)` for the residual of every step.
#[inline]
pub fn write_residual(
    mode: &[f64],
    truth: &[f64],
    out: &mut [f64],
    f: impl Fn(usize, f64, f64) -> f64,
) {
    let steps = mode.chunks_exact(2).zip(truth.chunks_exact(2));
    for (j, ((p, t), o)) in steps.zip(out.iter_mut()).enumerate() {
        *o = f(j, t[0] - p[0], t[1] - p[1]);
    }
}

/// The Euclidean norm without `hypot`'s overflow care (several times faster; residuals
/// over sigma never approach 1e154). The old `tube`/`final` keep `hypot` bit for bit.
#[inline]
pub fn norm(x: f64, y: f64) -> f64 {
    (x * x + y * y).sqrt()
}

/// Point j of a `J × 2` trajectory.
#[inline]
pub fn point(traj: &[f64], j: usize) -> [f64; 2] {
    [traj[2 * j], traj[2 * j + 1]]
}

/// The threshold at which to draw shapes, after handling what q alone decides: the
/// plane for q = +inf, nothing for q < 0 (or NaN); `Some(q)` for 0 <= q < inf.
#[inline]
pub fn draw_level(q: f64, out: &mut Vec<Shape>) -> Option<f64> {
    if q == f64::INFINITY {
        out.push(Shape::Plane);
        None
    } else if q >= 0.0 {
        Some(q)
    } else {
        None
    }
}

/// Key paths of one region's configuration, for errors that only the data reveal.
#[derive(Debug, Clone)]
pub struct Keys {
    /// `region.params` (the builder's `ctx.path`).
    params: String,
}

impl Keys {
    pub fn new(params_path: &str) -> Self {
        Self {
            params: params_path.to_string(),
        }
    }
    /// `region.params.<key>`.
    pub fn param(&self, key: &str) -> String {
        cuqds_contract::params::join(&self.params, key)
    }
    /// `region.name`: the choice of the family itself.
    pub fn name(&self) -> String {
        let region = self.params.strip_suffix(".params").unwrap_or(&self.params);
        cuqds_contract::params::join(region, "name")
    }
    /// A configuration error at `path`.
    pub fn error(&self, path: String, message: impl Into<String>) -> PluginError {
        PluginError::Config(Problems::one(path, message))
    }
    /// Fail (naming `path`) when the validation stream is empty.
    pub fn need_validation(&self, val: &StreamView, path: String, what: &str) -> PluginResult<()> {
        if val.is_empty() {
            return Err(self.error(
                path,
                format!("{what} on the validation stream, which is empty"),
            ));
        }
        Ok(())
    }
}

/// How a threshold bounds a region (SPEC §7 conventions).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Level {
    /// q <= 0 (or NaN, which the harness rejects before): an empty or measure-zero set.
    Null,
    /// 0 < q < inf.
    Finite(f64),
    /// q = +inf: every future is covered.
    Infinite,
}

impl Level {
    #[inline]
    pub fn of(q: f64) -> Self {
        if q == f64::INFINITY {
            Level::Infinite
        } else if q > 0.0 {
            Level::Finite(q)
        } else {
            Level::Null
        }
    }
}

/// Fill `out` with the area of each step: `per_step(q, j)` for a finite positive q, 0
/// for q <= 0, +inf for q = +inf.
#[inline]
pub fn fill_area(q: f64, out: &mut [f64], mut per_step: impl FnMut(f64, usize) -> f64) {
    match Level::of(q) {
        Level::Null => out.fill(0.0),
        Level::Infinite => out.fill(f64::INFINITY),
        Level::Finite(q) => {
            for (j, a) in out.iter_mut().enumerate() {
                *a = per_step(q, j);
            }
        }
    }
}

/// The split-conformal (1 − alpha) quantile of `scores`: the ⌈(1 − alpha)(n + 1)⌉-th
/// smallest, capped at the largest (so it stays finite for small n). Reorders `scores`.
pub fn conformal_quantile(scores: &mut [f64], alpha: f64) -> f64 {
    let n = scores.len();
    if n == 0 {
        return f64::INFINITY;
    }
    let k = (((1.0 - alpha) * (n as f64 + 1.0)).ceil() as usize).clamp(1, n);
    *scores.select_nth_unstable_by(k - 1, f64::total_cmp).1
}

/// Euclidean displacement of point j of `truth` from point j of `mode`.
#[inline]
pub fn displacement(mode: &[f64], truth: &[f64], j: usize) -> f64 {
    (truth[2 * j] - mode[2 * j]).hypot(truth[2 * j + 1] - mode[2 * j + 1])
}

/// The heading frame of a sample: the unit vector (cos, sin) of the last observed
/// velocity, or the world frame (1, 0) when the agent moves slower than `speed_floor`
/// m/s (a standing agent has no heading) or the history is too short to tell.
#[inline]
pub fn heading(s: &SampleView, speed_floor: f64) -> (f64, f64) {
    let h = s.history;
    let n = h.len();
    if n < 4 {
        return (1.0, 0.0);
    }
    let (vx, vy) = (h[n - 2] - h[n - 4], h[n - 1] - h[n - 3]);
    let norm = vx.hypot(vy);
    let speed = norm / s.dt;
    if norm > 0.0 && norm.is_finite() && speed >= speed_floor {
        (vx / norm, vy / norm)
    } else {
        (1.0, 0.0)
    }
}

/// A world-frame vector in the heading frame (cos, sin): Rᵀ·(x, y).
#[inline]
pub fn to_frame((c, s): (f64, f64), x: f64, y: f64) -> (f64, f64) {
    (c * x + s * y, -s * x + c * y)
}
