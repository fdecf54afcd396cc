//! `weighted` (SPEC §4, after Cleaveland et al., AAAI 2024): s = max_j w_j ‖e_j‖ /
//! sigma_j around the top mode, so the step-j region is the disc of radius
//! q·sigma_j / w_j, area π (q sigma_j / w_j)². The step weights are fitted on the
//! validation stream to minimise the mean area at the split-conformal 1 − alpha
//! quantile of the validation scores:
//!
//! minimise  F(w) = q(w)² · Σ_j m_j / w_j²,  q(w) = quantile_{1−α}{ max_j w_j r_ij },
//!
//! with r_ij = ‖e_ij‖ / sigma_ij the normalised errors and m_j = mean_i sigma_ij² (F is
//! the mean area up to the constant π / J). F is scale free (w → c·w leaves it
//! unchanged), piecewise smooth and not convex, so the fit is a deterministic search:
//! start from the better of uniform weights (the `tube` with the same horizon) and the
//! equal-marginal-level weights w_j = 1 / quantile_{1−α}(r_·j); then coordinate descent
//! on log w_j with steps ±δ (δ = 0.5, halved whenever a sweep improves nothing, down to
//! 0.002; at most 60 sweeps), accepting a step only when F drops. F(w) at the result is
//! never above either start, in particular never above the tube's. Finally w is
//! normalised to a geometric mean of 1. Samples with a non-finite r are left out.
//!
//! `horizon` (default `fitted`) sets the profile s_j inside sigma_j before the weights
//! are fitted; the weights could absorb it, so it only changes the start of the search.
use super::common::{
    conformal_quantile, displacement, draw_level, fill_area, max_residual, norm, point,
    write_residual, Horizon, StepScale,
};
use cuqds_contract::{defaults, Plugin, PluginResult, Region, SampleView, Shape, StreamView};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

pub const PLUGIN: Plugin<dyn Region> = Plugin {
    summary: "disc per step, max_j w_j |e_j| / sigma_j, weights fitted to minimise area",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        Ok(Box::new(Weighted {
            scale: StepScale::new(p.horizon, &ctx.path),
            alpha: ctx.alpha,
            w: Vec::new(),
        }))
    },
};

#[derive(Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    pub horizon: Horizon,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            horizon: Horizon::Fitted,
        }
    }
}

pub struct Weighted {
    scale: StepScale,
    alpha: f64,
    /// w_j (empty before `fit`: every weight 1).
    w: Vec<f64>,
}

impl Weighted {
    #[inline]
    fn weight(&self, j: usize) -> f64 {
        self.w.get(j).copied().unwrap_or(1.0)
    }
    #[inline]
    fn step(&self, s: &SampleView, j: usize, ex: f64, ey: f64) -> f64 {
        self.weight(j) * norm(ex, ey) / self.scale.sigma(s, j)
    }
    /// Radius of the step-j disc at q.
    #[inline]
    fn radius(&self, s: &SampleView, q: f64, j: usize) -> f64 {
        q * self.scale.sigma(s, j) / self.weight(j)
    }
}

impl Region for Weighted {
    fn fit(&mut self, val: &StreamView) -> PluginResult<()> {
        let keys = &self.scale.keys;
        keys.need_validation(val, keys.name(), "`weighted` fits its step weights")?;
        self.scale
            .fit(val, |s, truth, j| displacement(s.top_mode(), truth, j))?;
        let problem = Problem::from_stream(val, &self.scale);
        self.w = problem.solve(self.alpha);
        Ok(())
    }
    fn fit_report(&self) -> Vec<(String, f64)> {
        let mut out = Vec::new();
        self.scale.profile.report(&mut out);
        for (j, &w) in self.w.iter().enumerate() {
            out.push((format!("w_{j}"), w));
        }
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
        fill_area(q, out, |q, j| PI * self.radius(s, q, j).powi(2));
    }
    fn shapes(&self, s: &SampleView, q: f64, j: usize, out: &mut Vec<Shape>) {
        if let Some(q) = draw_level(q, out) {
            let r = self.radius(s, q, j);
            out.push(Shape::Ellipse {
                centre: point(s.top_mode(), j),
                semi: [r, r],
                angle: 0.0,
            });
        }
    }
}

/// max_k w_k r_k (and 0) of a row.
#[inline]
fn weighted_max(row: &[f64], w: &[f64]) -> f64 {
    row.iter().zip(w).fold(0.0f64, |m, (r, w)| m.max(w * r))
}

/// Each sample's largest and second-largest w_k r_ik (from 0) and the step of the
/// largest, so that the max over the other steps of one coordinate is O(1) per sample
/// (recomputed only when a weight changes).
struct Top2 {
    first: Vec<f64>,
    arg: Vec<usize>,
    second: Vec<f64>,
}

impl Top2 {
    fn of(r: &[f64], j_len: usize, w: &[f64]) -> Self {
        let n = r.len() / j_len.max(1);
        let mut t = Top2 {
            first: Vec::with_capacity(n),
            arg: Vec::with_capacity(n),
            second: Vec::with_capacity(n),
        };
        for row in r.chunks_exact(j_len) {
            let (mut a, mut at, mut b) = (0.0f64, usize::MAX, 0.0f64);
            for (k, (x, w)) in row.iter().zip(w).enumerate() {
                let v = w * x;
                if v > a {
                    (b, a, at) = (a, v, k);
                } else if v > b {
                    b = v;
                }
            }
            t.first.push(a);
            t.arg.push(at);
            t.second.push(b);
        }
        t
    }
    /// max over k != j of w_k r_ik (and 0).
    #[inline]
    fn without(&self, i: usize, j: usize) -> f64 {
        if self.arg[i] == j {
            self.second[i]
        } else {
            self.first[i]
        }
    }
}

/// The weight problem on the validation stream: r (`n × J`) and m_j.
pub(crate) struct Problem {
    r: Vec<f64>,
    m: Vec<f64>,
    j_len: usize,
}

impl Problem {
    fn from_stream(val: &StreamView, scale: &StepScale) -> Self {
        let j_len = val.pred_len();
        let (mut r, mut m, mut n) = (Vec::new(), vec![0.0; j_len], 0usize);
        let mut row = vec![0.0; j_len];
        for i in 0..val.len() {
            let (s, truth) = (val.sample(i), val.truth(i));
            for (j, x) in row.iter_mut().enumerate() {
                *x = displacement(s.top_mode(), truth, j) / scale.sigma(&s, j);
            }
            if row.iter().all(|x| x.is_finite()) {
                r.extend_from_slice(&row);
                for (j, mj) in m.iter_mut().enumerate() {
                    *mj += scale.sigma(&s, j).powi(2);
                }
                n += 1;
            }
        }
        m.iter_mut().for_each(|x| *x /= n.max(1) as f64);
        Problem { r, m, j_len }
    }

    /// The mean area up to π/J at weights `w`, given each sample's score.
    fn objective(&self, scores: &mut [f64], w: &[f64], alpha: f64) -> f64 {
        let q = conformal_quantile(scores, alpha);
        let sum: f64 = self.m.iter().zip(w).map(|(m, w)| m / (w * w)).sum();
        q * q * sum
    }

    fn scores(&self, w: &[f64], out: &mut Vec<f64>) {
        out.clear();
        out.extend(
            self.r
                .chunks_exact(self.j_len)
                .map(|row| weighted_max(row, w)),
        );
    }

    fn eval(&self, w: &[f64], alpha: f64, buf: &mut Vec<f64>) -> f64 {
        self.scores(w, buf);
        self.objective(buf, w, alpha)
    }

    /// The starting weights: equal marginal levels, w_j = 1 / quantile(r_·j).
    fn marginal(&self, alpha: f64) -> Vec<f64> {
        let mut col = Vec::new();
        (0..self.j_len)
            .map(|j| {
                col.clear();
                col.extend(self.r.chunks_exact(self.j_len).map(|row| row[j]));
                let q = conformal_quantile(&mut col, alpha);
                if q > 0.0 && q.is_finite() {
                    1.0 / q
                } else {
                    1.0
                }
            })
            .collect()
    }

    /// Minimise F (module docs); weights normalised to geometric mean 1.
    pub(crate) fn solve(&self, alpha: f64) -> Vec<f64> {
        let j_len = self.j_len;
        if self.r.is_empty() || j_len == 0 {
            return vec![1.0; j_len];
        }
        let mut buf = Vec::new();
        let uniform = vec![1.0; j_len];
        let marginal = self.marginal(alpha);
        let (fu, fm) = (
            self.eval(&uniform, alpha, &mut buf),
            self.eval(&marginal, alpha, &mut buf),
        );
        let (mut w, mut best) = if fm < fu {
            (marginal, fm)
        } else {
            (uniform, fu)
        };
        let mut delta = 0.5f64;
        let mut top = Top2::of(&self.r, j_len, &w);
        for _ in 0..60 {
            let mut improved = false;
            for j in 0..j_len {
                let (wj, f) = self.line_search(&top, &w, j, best, delta, alpha, &mut buf);
                if f < best {
                    w[j] = wj;
                    best = f;
                    improved = true;
                    top = Top2::of(&self.r, j_len, &w);
                }
            }
            if !improved {
                delta *= 0.5;
                if delta < 0.002 {
                    break;
                }
            }
        }
        let log_mean = w.iter().map(|x| x.ln()).sum::<f64>() / j_len as f64;
        let g = log_mean.exp();
        w.iter().map(|x| x / g).collect()
    }

    /// The best w_j among w_j·e^{±kδ} (k = 1, 2, … while F keeps dropping), with the
    /// other weights fixed: each sample's max over the other steps is computed once.
    #[allow(clippy::too_many_arguments)]
    fn line_search(
        &self,
        top: &Top2,
        w: &[f64],
        j: usize,
        f0: f64,
        delta: f64,
        alpha: f64,
        buf: &mut Vec<f64>,
    ) -> (f64, f64) {
        let j_len = self.j_len;
        let others: Vec<f64> = (0..top.first.len()).map(|i| top.without(i, j)).collect();
        let mut trial = w.to_vec();
        let mut eval = |wj: f64| {
            trial[j] = wj;
            buf.clear();
            buf.extend(
                others
                    .iter()
                    .zip(self.r.chunks_exact(j_len))
                    .map(|(o, row)| o.max(wj * row[j])),
            );
            self.objective(buf, &trial, alpha)
        };
        let (mut best_w, mut best_f) = (w[j], f0);
        for dir in [1.0, -1.0] {
            let mut wj = w[j];
            loop {
                let next = wj * (dir * delta).exp();
                let f = eval(next);
                if f < best_f {
                    best_f = f;
                    best_w = next;
                    wj = next;
                } else {
                    break;
                }
            }
            if best_w != w[j] {
                break;
            }
        }
        (best_w, best_f)
    }
}

#[cfg(test)]
mod tests {
    use super::super::common::conformal_quantile;
    use super::super::suite::{build, validation};
    use super::super::{area_stream, score_stream};
    use cuqds_contract::Region;

    /// The mean area over the stream and the steps at the region's own split-conformal
    /// 90 % threshold on that stream.
    fn mean_area_at_quantile(r: &dyn Region) -> f64 {
        let v = validation().view();
        let mut s = score_stream(r, &v);
        let q = conformal_quantile(&mut s, 0.1);
        let a = area_stream(r, &v, &vec![q; v.len()]);
        a.iter().sum::<f64>() / a.len() as f64
    }

    #[test]
    fn weights_never_lose_to_the_tube_on_validation() {
        for horizon in ["fitted", "flat"] {
            let p = format!("{{horizon: {horizon}}}");
            let mut w = build("weighted", &p).unwrap();
            let mut t = build("tube", &p).unwrap();
            w.fit(&validation().view()).unwrap();
            t.fit(&validation().view()).unwrap();
            let (aw, at) = (
                mean_area_at_quantile(w.as_ref()),
                mean_area_at_quantile(t.as_ref()),
            );
            eprintln!("horizon {horizon}: weighted {aw:.4} m², tube {at:.4} m²");
            assert!(aw <= at * (1.0 + 1e-9), "{horizon}: {aw} > {at}");
            let ws: Vec<f64> = w
                .fit_report()
                .into_iter()
                .filter(|(k, _)| k.starts_with("w_"))
                .map(|(_, v)| v)
                .collect();
            assert_eq!(ws.len(), 6);
            let g = ws.iter().map(|x| x.ln()).sum::<f64>() / 6.0;
            assert!(g.abs() < 1e-12, "{ws:?}");
        }
    }

    #[test]
    fn flat_sigma_needs_weights_that_fall_with_the_step() {
        // The error grows with the step and sigma does not: the weights must shrink
        // the far steps' score (w_j decreasing) for the area to be small.
        let mut w = build("weighted", "{horizon: flat}").unwrap();
        w.fit(&validation().view()).unwrap();
        let ws: Vec<f64> = w.fit_report().into_iter().map(|(_, v)| v).collect();
        assert!(ws.windows(2).all(|p| p[1] < p[0]), "{ws:?}");
    }
}
