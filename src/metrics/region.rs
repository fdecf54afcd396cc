//! Region size, per-horizon coverage and retention (SPEC §7, "Region size"): what a
//! user of the uncertainty gets from a region, comparable across region shapes.
//!
//! * `area_mean`: m², the mean over test steps of the mean over future steps of the
//!   region's area at q_{t-1}; `area_median` (over test steps of that mean),
//!   `area_final` (the last future step), `log_area` (mean of ln of the per-step mean,
//!   the area floored at [`AREA_FLOOR`] m² so that a zero-size region stays finite).
//!   With an infinite threshold the area is infinite: these are over the finite steps,
//!   and `infinite_share` (of the calibration metrics) says how many there were.
//! * `horizon_gap`: the worst |coverage of future step j − (1 − alpha)| over j, where
//!   point j is covered when it lies in the step-j region (its step score ≤ q);
//!   `horizon_cr_min`: the lowest per-step coverage.
//! * `retention_auc`: the Shifts benchmark's area under the ADE retention curve —
//!   samples retained by ascending sigma, rejected ones counted as error 0, so the curve
//!   at retention k/N is Σ_{i<k} e_(i) / N — by the trapezoid rule over k = 0..N.
//!   Samples with equal sigma are interchangeable, so a tie group contributes its mean
//!   error at each of its positions (the expectation over tie orders): a constant sigma
//!   scores exactly the random ordering. `retention_auc_norm` = (AUC_random − AUC) /
//!   (AUC_random − AUC_oracle), 1 for the oracle ordering (by error), 0 for a random
//!   one, where AUC_random = mean error / 2; `None` when every error is equal.
use super::{mean, names as n, quantile_sorted, Metrics};

/// The smallest area (m²) that `log_area` takes.
pub const AREA_FLOOR: f64 = 1e-6;

/// The area metrics of a test stream: `areas` is `N × J` (row-major) at each step's
/// threshold `thresholds[t]`. Steps with an infinite threshold are left out; a region
/// that leaves a future step free (`final`) has an infinite area there, so its
/// `area_mean` is infinite while its `area_final` is not.
pub fn area_metrics(areas: &[f64], thresholds: &[f64], j: usize) -> Metrics {
    let mut m = Metrics::default();
    let rows: Vec<&[f64]> = areas
        .chunks_exact(j.max(1))
        .zip(thresholds)
        .filter(|(_, q)| q.is_finite())
        .map(|(r, _)| r)
        .collect();
    let per_step: Vec<f64> = rows
        .iter()
        .map(|r| r.iter().sum::<f64>() / r.len() as f64)
        .collect();
    let mut sorted = per_step.clone();
    sorted.sort_by(f64::total_cmp);
    m.push(n::AREA_MEAN, mean(per_step.iter().copied()));
    m.push(n::AREA_MEDIAN, quantile_sorted(&sorted, 0.5));
    m.push(n::AREA_FINAL, mean(rows.iter().map(|r| r[r.len() - 1])));
    m.push(
        n::LOG_AREA,
        mean(per_step.iter().map(|a| a.max(AREA_FLOOR).ln())),
    );
    m
}

/// Coverage of each future step: `step_scores` is `N × J`, point j of step t covered
/// when its score is ≤ q_{t-1} (`thresholds[t]`).
pub fn coverage_per_horizon(step_scores: &[f64], thresholds: &[f64], j: usize) -> Vec<f64> {
    let mut covered = vec![0usize; j];
    for (row, &q) in step_scores.chunks_exact(j.max(1)).zip(thresholds) {
        for (c, &s) in covered.iter_mut().zip(row) {
            *c += !cuqds_contract::is_miss(s, q) as usize;
        }
    }
    let n = thresholds.len().max(1) as f64;
    covered.into_iter().map(|c| c as f64 / n).collect()
}

/// `horizon_gap` and `horizon_cr_min` of per-step coverages.
pub fn horizon_metrics(per_step: &[f64], alpha: f64) -> Metrics {
    let mut m = Metrics::default();
    let gap = per_step
        .iter()
        .map(|c| (c - (1.0 - alpha)).abs())
        .fold(None, |a: Option<f64>, g| Some(a.map_or(g, |a| a.max(g))));
    m.push(n::HORIZON_GAP, gap);
    m.push(n::HORIZON_CR_MIN, per_step.iter().copied().reduce(f64::min));
    m
}

/// The retention curve of `errors` retained in ascending order of `order_key`:
/// R(k) = Σ_{i<k} e_(i) / N for k = 0..=N (rejected samples count as error 0), a tie
/// group contributing its mean error at each of its positions.
pub fn retention_curve(order_key: &[f64], errors: &[f64]) -> Vec<f64> {
    let n = errors.len();
    let mut idx: Vec<usize> = (0..n).collect();
    idx.sort_by(|&a, &b| order_key[a].total_cmp(&order_key[b]));
    let mut e = vec![0.0; n];
    let mut start = 0;
    while start < n {
        let mut end = start + 1;
        while end < n && order_key[idx[end]] == order_key[idx[start]] {
            end += 1;
        }
        let m = idx[start..end].iter().map(|&i| errors[i]).sum::<f64>() / (end - start) as f64;
        e[start..end].fill(m);
        start = end;
    }
    let mut curve = Vec::with_capacity(n + 1);
    let mut cum = 0.0;
    curve.push(0.0);
    for x in e {
        cum += x / n as f64;
        curve.push(cum);
    }
    curve
}

/// Area under the retention curve (trapezoid rule over k = 0..N, x = k / N).
fn retention_area(order_key: &[f64], errors: &[f64]) -> f64 {
    let c = retention_curve(order_key, errors);
    let n = errors.len() as f64;
    c.windows(2).map(|w| (w[0] + w[1]) / 2.0).sum::<f64>() / n
}

/// `retention_auc` and `retention_auc_norm` of per-sample `sigma` and `errors` (ADE).
pub fn retention_metrics(sigma: &[f64], errors: &[f64]) -> Metrics {
    let mut m = Metrics::default();
    if errors.is_empty() || errors.iter().any(|e| !e.is_finite()) {
        m.push(n::RETENTION_AUC, None);
        m.push(n::RETENTION_AUC_NORM, None);
        return m;
    }
    let auc = retention_area(sigma, errors);
    let oracle = retention_area(errors, errors);
    let random = errors.iter().sum::<f64>() / errors.len() as f64 / 2.0;
    m.push(n::RETENTION_AUC, Some(auc));
    let span = random - oracle;
    m.push(
        n::RETENTION_AUC_NORM,
        (span > 1e-12 * random.abs().max(1.0)).then(|| (random - auc) / span),
    );
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn areas_over_finite_steps() {
        // Three steps of J = 2, the second at an infinite threshold.
        let a = [1.0, 3.0, f64::INFINITY, f64::INFINITY, 4.0, 8.0];
        let m = area_metrics(&a, &[1.0, f64::INFINITY, 2.0], 2);
        assert_eq!(m.get(n::AREA_MEAN), Some(4.0)); // (2 + 6) / 2
        assert_eq!(m.get(n::AREA_FINAL), Some(5.5)); // (3 + 8) / 2
        assert_eq!(m.get(n::AREA_MEDIAN), Some(4.0));
        let log = (2f64.ln() + 6f64.ln()) / 2.0;
        assert!((m.get(n::LOG_AREA).unwrap() - log).abs() < 1e-15);
        // A zero-size region has a finite log area.
        let m = area_metrics(&[0.0], &[0.0], 1);
        assert_eq!(m.get(n::LOG_AREA), Some(AREA_FLOOR.ln()));
        // Every threshold infinite: nothing to average.
        let inf = [f64::INFINITY];
        assert_eq!(area_metrics(&inf, &inf, 1).get(n::AREA_MEAN), None);
        // A free step (region `final`): the mean is infinite, the final step is not.
        let m = area_metrics(&[f64::INFINITY, 2.0], &[1.0], 2);
        assert_eq!(m.get(n::AREA_MEAN), Some(f64::INFINITY));
        assert_eq!(m.get(n::AREA_FINAL), Some(2.0));
    }

    #[test]
    fn per_horizon_coverage_counts_each_step() {
        // Step scores of 2 samples, J = 3; q = 1 then q = inf.
        let s = [0.5, 1.0, 1.5, 2.0, 2.0, 2.0];
        let c = coverage_per_horizon(&s, &[1.0, f64::INFINITY], 3);
        assert_eq!(c, [1.0, 1.0, 0.5]);
        let m = horizon_metrics(&c, 0.1);
        assert!((m.get(n::HORIZON_GAP).unwrap() - 0.4).abs() < 1e-12);
        assert_eq!(m.get(n::HORIZON_CR_MIN), Some(0.5));
    }

    #[test]
    fn retention_by_hand() {
        // Errors 1, 2, 3 (mean 2). Ordered by error (the oracle): R = 0, 1/3, 1, 2;
        // trapezoid area = (1/6 + 2/3 + 3/2) / 3 = 7/9.
        let e = [3.0, 1.0, 2.0];
        let m = retention_metrics(&[3.0, 1.0, 2.0], &e);
        assert!((m.get(n::RETENTION_AUC).unwrap() - 7.0 / 9.0).abs() < 1e-12);
        assert!((m.get(n::RETENTION_AUC_NORM).unwrap() - 1.0).abs() < 1e-12);
        // A constant sigma is the random ordering exactly: AUC = mean / 2.
        let m = retention_metrics(&[5.0; 3], &e);
        assert!((m.get(n::RETENTION_AUC).unwrap() - 1.0).abs() < 1e-12);
        assert!(m.get(n::RETENTION_AUC_NORM).unwrap().abs() < 1e-12);
        // The reverse ordering is worse than random.
        let m = retention_metrics(&[1.0, 3.0, 2.0], &e);
        assert!(m.get(n::RETENTION_AUC_NORM).unwrap() < 0.0);
        // Equal errors: no ordering is better than another.
        assert_eq!(
            retention_metrics(&[1.0, 2.0], &[1.0, 1.0]).get(n::RETENTION_AUC_NORM),
            None
        );
    }

    proptest! {
        /// The normalised AUC is 1 at the oracle ordering and never above it.
        #[test]
        fn retention_norm_at_most_one(e in proptest::collection::vec(0.0f64..10.0, 2..60),
                                      key in proptest::collection::vec(0.0f64..1.0, 60)) {
            let sigma = &key[..e.len()];
            let m = retention_metrics(sigma, &e);
            if let Some(v) = m.get(n::RETENTION_AUC_NORM) {
                prop_assert!(v <= 1.0 + 1e-9);
                let o = retention_metrics(&e, &e).get(n::RETENTION_AUC_NORM).unwrap();
                prop_assert!((o - 1.0).abs() < 1e-9);
            }
        }
    }
}
