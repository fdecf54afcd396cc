//! Residual helpers shared by the estimators that learn from the base model's errors
//! (`gpr`, `direct`, `spci`; SPEC §5): the top mode's residuals, the residuals of a
//! constant-velocity extrapolation used before the base model is trained, and their
//! per-sample magnitude.
use cuqds_contract::{Predictions, Trajectories, D};

/// Top-mode residuals y − f(x), `[N, J, 2]` flat.
pub fn top_mode_residuals(data: &Trajectories, preds: &Predictions) -> Vec<f64> {
    let mut out = Vec::with_capacity(data.future.len());
    for i in 0..data.len() {
        let m = preds.mode(i, preds.top_mode(i));
        out.extend(data.future_of(i).iter().zip(m).map(|(y, f)| y - f));
    }
    out
}

/// Residuals of a plain constant-velocity extrapolation (last displacement): the scale
/// that initialises an estimator before joint training, when the base model is not
/// trained yet.
pub fn naive_residuals(train: &Trajectories) -> Vec<f64> {
    let mut out = Vec::with_capacity(train.future.len());
    for i in 0..train.len() {
        let h = train.history_of(i);
        let n = h.len();
        let (x, y) = (h[n - 2], h[n - 1]);
        let (vx, vy) = if n >= 4 {
            (x - h[n - 4], y - h[n - 3])
        } else {
            (0.0, 0.0)
        };
        for (j, p) in train.future_of(i).chunks_exact(D).enumerate() {
            let t = (j + 1) as f64;
            out.push(p[0] - (x + t * vx));
            out.push(p[1] - (y + t * vy));
        }
    }
    out
}

/// The residual rows `idx` of `res` (rows of `width` values each).
pub fn rows(res: &[f64], idx: &[usize], width: usize) -> Vec<f64> {
    idx.iter()
        .flat_map(|&i| res[i * width..(i + 1) * width].iter().copied())
        .collect()
}

/// RMS of a residual over its coordinates.
pub fn magnitude(residual: &[f64]) -> f64 {
    (residual.iter().map(|e| e * e).sum::<f64>() / residual.len().max(1) as f64).sqrt()
}
