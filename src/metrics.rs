//! Metrics of SPEC §7: Argoverse accuracy rules, coverage, NLL and interval widths;
//! the uncertainty-quality metrics (rank correlation, stratified coverage, interval
//! score and its skill, raw reliability) are in [`uq`], with their definitions.
//!
//! Conventions the SPEC leaves open, decided here:
//! * all-zero mode probabilities count as uniform when renormalising;
//! * a negative threshold q gives an empty interval: half-width max(q, 0)·sigma;
//! * an infinite threshold gives an infinite half-width and an infinite NLL (the
//!   Gaussian with infinite scale has zero density); means over steps are then +inf and
//!   are reported as such — never NaN. `infinite_share` says how often it happened;
//! * quantiles of widths use linear interpolation between order statistics (an
//!   infinite neighbour with non-zero weight gives +inf);
//! * local coverage error LCE_w: the largest |coverage of w consecutive steps −
//!   (1 − alpha)| over every window of w steps of the test stream (all n − w + 1
//!   positions); `None` when the stream is shorter than w;
//! * recovery time after a known change point c ([`recovery_time`]): with
//!   m_t the miss rate of the trailing window of [`RECOVERY_WINDOW`] steps ending at t,
//!   the number of steps after the first window that lies entirely after the change
//!   (t0 = c + W − 1) until m_t ≤ alpha + [`RECOVERY_TOLERANCE`]: 0 when the first
//!   post-change window is already within tolerance, +inf when the stream ends first;
//!   a change point with fewer than W steps after it is not counted.
//!   `recovery_steps` is the mean over the counted change points (`None` if none).
use cuqds_contract::{is_miss, Predictions, Sigmas, Trajectories, D};

pub mod region;
pub mod uq;

/// Metric names: the keys of `summary.*` and `result.json`, the columns of the tables.
/// Every writer and table refers to these, never to a repeated literal.
pub mod names {
    pub const CR: &str = "cr";
    pub const COVERAGE_GAP: &str = "coverage_gap";
    /// Coverage per quarter of the test stream.
    pub const CR_QUARTERS: [&str; 4] = ["cr_q1", "cr_q2", "cr_q3", "cr_q4"];
    pub const LCE_20: &str = "lce_20";
    pub const LCE_100: &str = "lce_100";
    pub const LONGEST_MISS_RUN: &str = "longest_miss_run";
    pub const RECOVERY_STEPS: &str = "recovery_steps";
    pub const NLL: &str = "nll";
    pub const NLL_RAW: &str = "nll_raw";
    pub const HALF_WIDTH_MEAN: &str = "half_width_mean";
    pub const HALF_WIDTH_MEDIAN: &str = "half_width_median";
    pub const HALF_WIDTH_P90: &str = "half_width_p90";
    pub const INFINITE_SHARE: &str = "infinite_share";
    /// Uncertainty quality ([`super::uq`]): Spearman(sigma_t, top-mode ADE).
    pub const SIGMA_RANK_CORR: &str = "sigma_rank_corr";
    /// Worst |coverage − (1 − alpha)| over the sigma quintiles.
    pub const SSC_GAP_SIGMA: &str = "ssc_gap_sigma";
    /// Worst |coverage − (1 − alpha)| over the last-observed-speed quintiles.
    pub const SSC_GAP_SPEED: &str = "ssc_gap_speed";
    /// Mean Winkler interval score in score units × sigma.
    pub const INTERVAL_SCORE: &str = "interval_score";
    /// The interval score over the steps with a finite threshold only (`cuqds
    /// calibrate`, beside an `interval_score` that one infinite q makes infinite).
    pub const INTERVAL_SCORE_FINITE: &str = "interval_score_finite";
    /// 1 − IS / IS(constant estimator): a column of the `uq_quality` table only (it
    /// compares two cells, so it is no metric of one cell's `summary.json` entry).
    pub const INTERVAL_SCORE_SKILL: &str = "interval_score_skill";
    /// Calibrator wall time per test step: in `timings.json` and the league table only.
    pub const NS_PER_STEP: &str = "ns_per_step";
    /// Region size and per-horizon coverage ([`super::region`]).
    pub const AREA_MEAN: &str = "area_mean";
    pub const AREA_MEDIAN: &str = "area_median";
    pub const AREA_FINAL: &str = "area_final";
    pub const LOG_AREA: &str = "log_area";
    pub const HORIZON_GAP: &str = "horizon_gap";
    pub const HORIZON_CR_MIN: &str = "horizon_cr_min";
    pub const RETENTION_AUC: &str = "retention_auc";
    pub const RETENTION_AUC_NORM: &str = "retention_auc_norm";

    pub fn min_ade(k: usize) -> String {
        format!("min_ade_{k}")
    }
    pub fn min_fde(k: usize) -> String {
        format!("min_fde_{k}")
    }
    pub fn miss_rate(k: usize) -> String {
        format!("mr_{k}")
    }
    pub fn brier_min_fde(k: usize) -> String {
        format!("brier_min_fde_{k}")
    }

    /// The uncertainty and calibration table of a run.
    pub const CALIBRATION_TABLE: &[&str] = &[
        CR,
        COVERAGE_GAP,
        CR_QUARTERS[0],
        CR_QUARTERS[1],
        CR_QUARTERS[2],
        CR_QUARTERS[3],
        NLL,
        NLL_RAW,
        HALF_WIDTH_MEAN,
        HALF_WIDTH_MEDIAN,
        HALF_WIDTH_P90,
        INFINITE_SHARE,
    ];
    /// The uncertainty-quality table of a run (one row per cell).
    pub const UQ_TABLE: &[&str] = &[
        SIGMA_RANK_CORR,
        SSC_GAP_SIGMA,
        SSC_GAP_SPEED,
        INTERVAL_SCORE,
    ];
    /// The calibrator league table of a run (SPEC §8). Of the uncertainty-quality
    /// metrics only the interval score: it weighs width against misses, which is what
    /// ranks calibrators; the rank correlation and the strata describe the estimator
    /// and have their own table (nine columns stay readable, thirteen would not).
    pub const LEAGUE_TABLE: &[&str] = &[
        CR,
        COVERAGE_GAP,
        LCE_20,
        LCE_100,
        LONGEST_MISS_RUN,
        RECOVERY_STEPS,
        HALF_WIDTH_MEAN,
        AREA_MEAN,
        INTERVAL_SCORE,
        INTERVAL_SCORE_FINITE,
        NS_PER_STEP,
    ];
    /// The region table of a run: size, per-horizon coverage, retention (SPEC §7).
    pub const REGION_TABLE: &[&str] = &[
        CR,
        AREA_MEAN,
        AREA_MEDIAN,
        AREA_FINAL,
        LOG_AREA,
        HORIZON_GAP,
        HORIZON_CR_MIN,
        RETENTION_AUC,
        RETENTION_AUC_NORM,
    ];
    /// The league table of `cuqds calibrate` (no NLL: no residuals there).
    pub const CALIBRATE_TABLE: &[&str] = &[
        CR,
        COVERAGE_GAP,
        LCE_20,
        LCE_100,
        LONGEST_MISS_RUN,
        RECOVERY_STEPS,
        HALF_WIDTH_MEAN,
        HALF_WIDTH_MEDIAN,
        HALF_WIDTH_P90,
        INFINITE_SHARE,
        INTERVAL_SCORE,
        NS_PER_STEP,
    ];
}
use names as n;

/// The bar an online calibrator must meet on a test stream to be of use to a planner
/// (issue 19): coverage within [`CR_TOLERANCE`](bar::CR_TOLERANCE) of 1 − alpha, local
/// coverage error over 100 steps at most [`LCE_100_MAX`](bar::LCE_100_MAX), and at most
/// [`INFINITE_SHARE_MAX`](bar::INFINITE_SHARE_MAX) of the intervals infinite. The
/// league table's `bar` column and the `bar` table preset read it; it is not a metric
/// of `summary.json` (it is a judgement on three of them).
pub mod bar {
    use super::{names, Metrics};

    /// |CR − (1 − alpha)| (the `coverage_gap` metric) at most this.
    pub const CR_TOLERANCE: f64 = 0.01;
    /// `lce_100` at most this.
    pub const LCE_100_MAX: f64 = 0.10;
    /// `infinite_share` at most this (1 %).
    pub const INFINITE_SHARE_MAX: f64 = 0.01;
    /// Slack of each comparison. The three metrics are ratios of counts, and the gaps
    /// are computed in floating point: 89 covered steps of 100 give a gap of
    /// |0.89 − 0.9| = 0.010000000000000009. A value at the bar that rounding puts just
    /// above it still meets it. With alpha in hundredths and fewer than 10^7 test
    /// steps, a gap k/n − (1 − alpha) that is not exactly at the bar is at least
    /// 1/(100 n) > slack away from it, so the slack admits nothing else.
    pub const SLACK: f64 = 1e-9;

    /// Whether a cell's metrics meet the bar; `None` when one of the three is missing
    /// (an uncalibrated cell, or a test stream shorter than 100 steps: no `lce_100`).
    pub fn meets(m: &Metrics) -> Option<bool> {
        let gap = m.get(names::COVERAGE_GAP)?;
        let lce = m.get(names::LCE_100)?;
        let inf = m.get(names::INFINITE_SHARE)?;
        Some(
            gap <= CR_TOLERANCE + SLACK
                && lce <= LCE_100_MAX + SLACK
                && inf <= INFINITE_SHARE_MAX + SLACK,
        )
    }

    /// The bar in words, from the constants (titles and notes of the tables).
    pub fn text() -> String {
        format!(
            "CR within {CR_TOLERANCE} of 1 − alpha, LCE_100 ≤ {LCE_100_MAX:.2}, infinite share ≤ \
             {INFINITE_SHARE_MAX}"
        )
    }
}

/// Which way a metric is better — the one table that `cuqds check --fail-on worse`
/// (and any ranking) reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    Lower,
    Higher,
    /// Neither: the metric has a target (e.g. coverage at 1 − alpha, whose distance is
    /// `coverage_gap`), so any change beyond tolerance counts as worse.
    Target,
}

/// The direction of a metric by name (`None` for a name that is not a metric).
pub fn direction(metric: &str) -> Option<Direction> {
    use names::*;
    let lower = [
        COVERAGE_GAP,
        LCE_20,
        LCE_100,
        LONGEST_MISS_RUN,
        RECOVERY_STEPS,
        NLL,
        NLL_RAW,
        HALF_WIDTH_MEAN,
        HALF_WIDTH_MEDIAN,
        HALF_WIDTH_P90,
        INFINITE_SHARE,
        SSC_GAP_SIGMA,
        SSC_GAP_SPEED,
        INTERVAL_SCORE,
        INTERVAL_SCORE_FINITE,
        AREA_MEAN,
        AREA_MEDIAN,
        AREA_FINAL,
        LOG_AREA,
        HORIZON_GAP,
        RETENTION_AUC,
        NS_PER_STEP,
    ];
    let higher = [SIGMA_RANK_CORR, RETENTION_AUC_NORM, INTERVAL_SCORE_SKILL];
    let target = [
        CR,
        CR_QUARTERS[0],
        CR_QUARTERS[1],
        CR_QUARTERS[2],
        CR_QUARTERS[3],
        HORIZON_CR_MIN,
    ];
    let per_k = ["min_ade_", "min_fde_", "mr_", "brier_min_fde_"];
    if lower.contains(&metric) {
        Some(Direction::Lower)
    } else if higher.contains(&metric) {
        Some(Direction::Higher)
    } else if target.contains(&metric) {
        Some(Direction::Target)
    } else if per_k.iter().any(|p| {
        metric
            .strip_prefix(p)
            .is_some_and(|k| !k.is_empty() && k.bytes().all(|b| b.is_ascii_digit()))
    }) {
        Some(Direction::Lower)
    } else {
        None
    }
}

/// Ordered metric names and values; `None` = not applicable (e.g. no estimator).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Metrics(pub Vec<(String, Option<f64>)>);

impl Metrics {
    pub fn push(&mut self, name: impl Into<String>, v: Option<f64>) {
        self.0.push((name.into(), v));
    }
    pub fn get(&self, name: &str) -> Option<f64> {
        self.0.iter().find(|(n, _)| n == name).and_then(|(_, v)| *v)
    }
    pub fn extend(&mut self, other: Metrics) {
        self.0.extend(other.0);
    }
}

/// Per-step accuracy of one sample for one k: (minADE, minFDE, renormalised p).
pub fn step_accuracy(preds: &Predictions, i: usize, truth: &[f64], k: usize) -> (f64, f64, f64) {
    let probs = preds.probs_of(i);
    let mut order: Vec<usize> = (0..probs.len()).collect();
    // Stable sort, descending by probability: equal probabilities keep mode order.
    order.sort_by(|&a, &b| probs[b].total_cmp(&probs[a]));
    order.truncate(k.max(1));
    let total: f64 = order.iter().map(|&m| probs[m]).sum();
    let mut best: Option<(f64, f64, f64)> = None;
    for &m in &order {
        let (ade, fde) = ade_fde(preds.mode(i, m), truth);
        let p = if total > 0.0 {
            probs[m] / total
        } else {
            1.0 / order.len() as f64
        };
        if best.is_none_or(|b| fde < b.1) {
            best = Some((ade, fde, p));
        }
    }
    best.unwrap_or((f64::INFINITY, f64::INFINITY, 0.0))
}

/// Average and final displacement error of one mode.
pub fn ade_fde(mode: &[f64], truth: &[f64]) -> (f64, f64) {
    let mut sum = 0.0;
    let mut last = 0.0;
    let mut n = 0;
    for (p, t) in mode.chunks_exact(D).zip(truth.chunks_exact(D)) {
        last = (p[0] - t[0]).hypot(p[1] - t[1]);
        sum += last;
        n += 1;
    }
    (sum / n.max(1) as f64, last)
}

/// Per-step accuracy columns for every k: `ade[k_index][step]`, `fde[...]`, `p[...]`.
pub struct StepAccuracy {
    pub ks: Vec<usize>,
    pub ade: Vec<Vec<f64>>,
    pub fde: Vec<Vec<f64>>,
    pub prob: Vec<Vec<f64>>,
}

pub fn accuracy(data: &Trajectories, preds: &Predictions, ks: &[usize]) -> StepAccuracy {
    use rayon::prelude::*;
    let per: Vec<Vec<(f64, f64, f64)>> = (0..data.len())
        .into_par_iter()
        .map(|i| {
            ks.iter()
                .map(|&k| step_accuracy(preds, i, data.future_of(i), k))
                .collect()
        })
        .collect();
    let col = |kk: usize, f: fn(&(f64, f64, f64)) -> f64| {
        per.iter().map(|r| f(&r[kk])).collect::<Vec<_>>()
    };
    StepAccuracy {
        ks: ks.to_vec(),
        ade: (0..ks.len()).map(|kk| col(kk, |r| r.0)).collect(),
        fde: (0..ks.len()).map(|kk| col(kk, |r| r.1)).collect(),
        prob: (0..ks.len()).map(|kk| col(kk, |r| r.2)).collect(),
    }
}

fn mean(v: impl IntoIterator<Item = f64>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v {
        s += x;
        n += 1;
    }
    (n > 0).then(|| s / n as f64)
}

/// minADE_k, minFDE_k, MR_k, brier-minFDE_k for every k.
pub fn accuracy_metrics(acc: &StepAccuracy, miss_threshold: f64) -> Metrics {
    let mut m = Metrics::default();
    for (kk, k) in acc.ks.iter().enumerate() {
        m.push(n::min_ade(*k), mean(acc.ade[kk].iter().copied()));
        m.push(n::min_fde(*k), mean(acc.fde[kk].iter().copied()));
        m.push(
            n::miss_rate(*k),
            mean(
                acc.fde[kk]
                    .iter()
                    .map(|&f| (f > miss_threshold) as u8 as f64),
            ),
        );
        m.push(
            n::brier_min_fde(*k),
            mean(
                acc.fde[kk]
                    .iter()
                    .zip(&acc.prob[kk])
                    .map(|(f, p)| f + (1.0 - p) * (1.0 - p)),
            ),
        );
    }
    m
}

/// Squared residual of the top mode per future step, `[N, J]` (summed over x and y).
pub fn top_mode_sq_residuals(data: &Trajectories, preds: &Predictions) -> Vec<f64> {
    let mut out = Vec::with_capacity(data.len() * data.pred_len);
    for i in 0..data.len() {
        let m = preds.mode(i, preds.top_mode(i));
        for (p, t) in m.chunks_exact(D).zip(data.future_of(i).chunks_exact(D)) {
            out.push((p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2));
        }
    }
    out
}

pub const SCALE_FLOOR: f64 = 1e-6;
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// -log N(y; f, (q sigma)^2 I) summed over the J×2 coordinates of one step.
pub fn step_nll(q: f64, sigma: &[f64], sq_res: &[f64]) -> f64 {
    let mut nll = 0.0;
    for (j, r2) in sq_res.iter().enumerate() {
        let s = if sigma.len() == 1 { sigma[0] } else { sigma[j] };
        let scale = (q * s).max(SCALE_FLOOR);
        if scale.is_infinite() {
            return f64::INFINITY;
        }
        nll += r2 / (2.0 * scale * scale) + D as f64 * (scale.ln() + HALF_LN_2PI);
    }
    nll
}

/// Linear-interpolation quantile of sorted values (see module docs for infinities).
pub fn quantile_sorted(sorted: &[f64], p: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let h = (sorted.len() - 1) as f64 * p;
    let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
    let w = h - lo as f64;
    Some(if w == 0.0 || lo == hi {
        sorted[lo]
    } else if sorted[hi].is_infinite() {
        f64::INFINITY
    } else {
        sorted[lo] + w * (sorted[hi] - sorted[lo])
    })
}

/// Calibration metrics of one calibrator on the test stream.
pub struct CalibrationInput<'a> {
    pub alpha: f64,
    pub scores: &'a [f64],
    /// q_{t-1} at each step.
    pub thresholds: &'a [f64],
    pub sigma: &'a Sigmas,
    /// `[N, J]` squared top-mode residuals.
    pub sq_res: &'a [f64],
    pub pred_len: usize,
    /// Known change points of the test stream (step indices), for recovery times.
    pub change_points: &'a [usize],
}

/// Trailing window of the recovery time (steps).
pub const RECOVERY_WINDOW: usize = 100;
/// Recovered means a trailing miss rate of at most alpha + this.
pub const RECOVERY_TOLERANCE: f64 = 0.05;

/// Largest |coverage over `w` consecutive steps − (1 − alpha)|, None if fewer than w
/// steps. O(n) with a running count.
pub fn local_coverage_error(misses: &[bool], alpha: f64, w: usize) -> Option<f64> {
    if w == 0 || misses.len() < w {
        return None;
    }
    let mut count = misses[..w].iter().filter(|&&m| m).count();
    let dev = |c: usize| ((w - c) as f64 / w as f64 - (1.0 - alpha)).abs();
    let mut worst = dev(count);
    for i in w..misses.len() {
        count += misses[i] as usize;
        count -= misses[i - w] as usize;
        worst = worst.max(dev(count));
    }
    Some(worst)
}

/// Length of the longest run of consecutive misses.
pub fn longest_miss_run(misses: &[bool]) -> usize {
    let (mut best, mut cur) = (0, 0);
    for &m in misses {
        cur = if m { cur + 1 } else { 0 };
        best = best.max(cur);
    }
    best
}

/// Recovery time after change point `cp` (see the module docs); None when fewer than
/// `window` steps follow the change, +inf when the miss rate never gets back within
/// `alpha + tol`.
pub fn recovery_time(
    misses: &[bool],
    cp: usize,
    alpha: f64,
    window: usize,
    tol: f64,
) -> Option<f64> {
    let w = window.max(1);
    if cp + w > misses.len() {
        return None;
    }
    // Integer comparison: misses ≤ (alpha + tol)·w, with a tolerance for the product.
    let limit = (alpha + tol) * w as f64 + 1e-9;
    let mut count = misses[cp..cp + w].iter().filter(|&&m| m).count();
    let mut t = cp + w - 1;
    loop {
        if count as f64 <= limit {
            return Some((t - (cp + w - 1)) as f64);
        }
        t += 1;
        if t >= misses.len() {
            return Some(f64::INFINITY);
        }
        count += misses[t] as usize;
        count -= misses[t - w] as usize;
    }
}

pub fn half_width(q: f64, sigma_scalar: f64) -> f64 {
    if q.is_infinite() && q > 0.0 {
        f64::INFINITY
    } else {
        q.max(0.0) * sigma_scalar
    }
}

pub fn calibration_metrics(c: &CalibrationInput) -> Metrics {
    let n = c.scores.len();
    let mut m = coverage_metrics(c.alpha, c.scores, c.thresholds, c.change_points);
    let j = c.pred_len;
    let nll = |unit: bool| {
        mean((0..n).map(|i| {
            let q = if unit { 1.0 } else { c.thresholds[i] };
            step_nll(q, c.sigma.of(i), &c.sq_res[i * j..(i + 1) * j])
        }))
    };
    m.push(n::NLL, nll(false));
    m.push(n::NLL_RAW, nll(true));
    m.extend(width_metrics(
        c.thresholds,
        (0..n).map(|i| half_width(c.thresholds[i], c.sigma.scalar(i))),
    ));
    m
}

/// The metrics that need only the score stream and the thresholds: CR, gap, coverage
/// per quarter, LCE_20, LCE_100, longest miss run, recovery time.
pub fn coverage_metrics(
    alpha: f64,
    scores: &[f64],
    thresholds: &[f64],
    change_points: &[usize],
) -> Metrics {
    let n = scores.len();
    let misses: Vec<bool> = scores
        .iter()
        .zip(thresholds)
        .map(|(&s, &q)| is_miss(s, q))
        .collect();
    let cr = mean(misses.iter().map(|&b| (!b) as u8 as f64));
    let mut m = Metrics::default();
    m.push(n::CR, cr);
    m.push(n::COVERAGE_GAP, cr.map(|cr| (cr - (1.0 - alpha)).abs()));
    // Coverage per quarter of the stream: shows how coverage moves under the shift.
    for qi in 0..4 {
        let (a, b) = (qi * n / 4, (qi + 1) * n / 4);
        m.push(
            n::CR_QUARTERS[qi],
            mean(misses[a..b].iter().map(|&x| (!x) as u8 as f64)),
        );
    }
    m.push(n::LCE_20, local_coverage_error(&misses, alpha, 20));
    m.push(n::LCE_100, local_coverage_error(&misses, alpha, 100));
    m.push(
        n::LONGEST_MISS_RUN,
        (n > 0).then(|| longest_miss_run(&misses) as f64),
    );
    m.push(
        n::RECOVERY_STEPS,
        mean(change_points.iter().filter_map(|&cp| {
            recovery_time(&misses, cp, alpha, RECOVERY_WINDOW, RECOVERY_TOLERANCE)
        })),
    );
    m
}

/// Half-width mean / median / p90 and the share of infinite intervals.
pub fn width_metrics(thresholds: &[f64], half_widths: impl Iterator<Item = f64>) -> Metrics {
    let mut m = Metrics::default();
    let mut widths: Vec<f64> = half_widths.collect();
    m.push(n::HALF_WIDTH_MEAN, mean(widths.iter().copied()));
    widths.sort_by(f64::total_cmp);
    m.push(n::HALF_WIDTH_MEDIAN, quantile_sorted(&widths, 0.5));
    m.push(n::HALF_WIDTH_P90, quantile_sorted(&widths, 0.9));
    m.push(
        n::INFINITE_SHARE,
        mean(
            thresholds
                .iter()
                .map(|q| (q.is_infinite() && *q > 0.0) as u8 as f64),
        ),
    );
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bar_cell(gap: f64, lce: Option<f64>, inf: f64) -> Metrics {
        let mut m = Metrics::default();
        m.push(n::CR, Some(0.9 - gap));
        m.push(n::COVERAGE_GAP, Some(gap));
        m.push(n::LCE_100, lce);
        m.push(n::INFINITE_SHARE, Some(inf));
        m
    }

    #[test]
    fn the_bar_needs_all_three() {
        // At the bar, as the stream's own arithmetic computes it, is in.
        let gap = (89.0f64 / 100.0 - 0.9).abs();
        assert!(gap > bar::CR_TOLERANCE, "the case the slack exists for");
        assert_eq!(bar::meets(&bar_cell(gap, Some(0.1), 0.01)), Some(true));
        assert_eq!(bar::meets(&bar_cell(0.0, Some(0.05), 0.0)), Some(true));
        // Missing any one of the three is out.
        assert_eq!(bar::meets(&bar_cell(0.011, Some(0.05), 0.0)), Some(false));
        assert_eq!(bar::meets(&bar_cell(0.0, Some(0.11), 0.0)), Some(false));
        assert_eq!(bar::meets(&bar_cell(0.0, Some(0.05), 0.011)), Some(false));
        assert_eq!(
            bar::meets(&bar_cell(0.0, Some(0.05), 1.0 / 90.0)),
            Some(false)
        );
        // Too short for LCE_100, or uncalibrated: not judged.
        assert_eq!(bar::meets(&bar_cell(0.0, None, 0.0)), None);
        assert_eq!(bar::meets(&Metrics::default()), None);
        assert!(bar::text().contains("LCE_100 ≤ 0.10"), "{}", bar::text());
    }

    fn preds(modes: Vec<Vec<[f64; 2]>>, probs: Vec<f64>) -> Predictions {
        let j = modes[0].len();
        Predictions {
            modes_per_sample: modes.len(),
            pred_len: j,
            modes: modes.into_iter().flatten().flatten().collect(),
            probs,
        }
    }

    #[test]
    fn argoverse_selection_rule() {
        // truth: (0,0) -> (0,2). Mode 0: FDE 1; mode 1: FDE 0 but ADE larger; mode 2: FDE 3.
        let truth = [0.0, 0.0, 0.0, 2.0];
        let p = preds(
            vec![
                vec![[0.0, 0.0], [1.0, 2.0]],
                vec![[3.0, 0.0], [0.0, 2.0]],
                vec![[0.0, 0.0], [0.0, 5.0]],
            ],
            vec![0.5, 0.3, 0.2],
        );
        // k = 1: the most probable mode.
        let (ade, fde, pr) = step_accuracy(&p, 0, &truth, 1);
        assert_eq!((ade, fde, pr), (0.5, 1.0, 1.0));
        // k = 2: mode 1 wins on FDE; minADE is the ADE of that same mode (1.5), not the
        // smaller ADE of mode 0.
        let (ade, fde, pr) = step_accuracy(&p, 0, &truth, 2);
        assert_eq!((ade, fde), (1.5, 0.0));
        assert!((pr - 0.375).abs() < 1e-12);
        // k larger than K uses every mode.
        assert_eq!(step_accuracy(&p, 0, &truth, 6).1, 0.0);
    }

    #[test]
    fn ties_and_unnormalised_probabilities() {
        let truth = [0.0, 1.0];
        // Equal FDE: the first in probability order wins. Equal probabilities keep mode
        // order (stable sort).
        let p = preds(vec![vec![[1.0, 1.0]], vec![[-1.0, 1.0]]], vec![2.0, 2.0]);
        let (_, fde, pr) = step_accuracy(&p, 0, &truth, 2);
        assert_eq!((fde, pr), (1.0, 0.5));
        // k = 1 with a tie in probability picks mode 0.
        let p2 = preds(vec![vec![[0.0, 3.0]], vec![[0.0, 1.0]]], vec![3.0, 3.0]);
        assert_eq!(step_accuracy(&p2, 0, &truth, 1).1, 2.0);
        // All-zero probabilities: uniform.
        let p3 = preds(vec![vec![[0.0, 1.0]], vec![[0.0, 2.0]]], vec![0.0, 0.0]);
        assert_eq!(step_accuracy(&p3, 0, &truth, 2).2, 0.5);
        // Brier with unnormalised probabilities renormalises first: p = 1/4.
        let p4 = preds(vec![vec![[0.0, 5.0]], vec![[0.0, 1.0]]], vec![3.0, 1.0]);
        let mut acc_t = Trajectories::new(0, 1, 0.1);
        acc_t.ids.push(0);
        acc_t.scene.push(0);
        acc_t.timestamp.push(0.0);
        acc_t.future.extend(truth);
        let acc = accuracy(&acc_t, &p4, &[2]);
        let m = accuracy_metrics(&acc, 2.0);
        assert_eq!(m.get("min_fde_2"), Some(0.0));
        assert_eq!(m.get("brier_min_fde_2"), Some(0.5625));
        assert_eq!(m.get("mr_2"), Some(0.0));
    }

    #[test]
    fn nll_matches_closed_form_and_handles_infinity() {
        // One step, residual (1, 0), scale 2: 2 coordinates.
        let v = step_nll(2.0, &[1.0], &[1.0]);
        let want = 1.0 / 8.0 + 2.0 * (2f64.ln() + HALF_LN_2PI);
        assert!((v - want).abs() < 1e-12);
        assert_eq!(step_nll(f64::INFINITY, &[1.0], &[1.0]), f64::INFINITY);
        assert!(step_nll(0.0, &[1.0], &[0.0]).is_finite());
    }

    #[test]
    fn widths_and_coverage() {
        let scores = [0.5, 2.0, 1.0, 3.0];
        let qs = [1.0, 1.0, f64::INFINITY, -1.0];
        let sigma = Sigmas::constant(4, 2.0);
        let m = calibration_metrics(&CalibrationInput {
            alpha: 0.5,
            scores: &scores,
            thresholds: &qs,
            sigma: &sigma,
            sq_res: &[0.0; 4],
            pred_len: 1,
            change_points: &[],
        });
        assert_eq!(m.get("longest_miss_run"), Some(1.0));
        assert_eq!(m.get("lce_20"), None, "shorter than the window");
        assert!(m
            .0
            .iter()
            .any(|(n, v)| n == "recovery_steps" && v.is_none()));
        assert_eq!(m.get("cr"), Some(0.5));
        assert_eq!(m.get("coverage_gap"), Some(0.0));
        assert_eq!(m.get("infinite_share"), Some(0.25));
        assert_eq!(m.get("half_width_mean"), Some(f64::INFINITY));
        assert_eq!(m.get("half_width_median"), Some(2.0));
        assert!(m.0.iter().all(|(_, v)| v.is_none_or(|v| !v.is_nan())));
    }

    #[test]
    fn local_coverage_and_miss_runs() {
        // 20 covered, then 5 misses, then 75 covered; alpha = 0.1.
        let mut m = vec![false; 100];
        for x in &mut m[20..25] {
            *x = true;
        }
        // Worst 20-window holds all 5 misses: coverage 0.75, deviation 0.15.
        assert!((local_coverage_error(&m, 0.1, 20).unwrap() - 0.15).abs() < 1e-12);
        // The only 100-window: coverage 0.95, deviation 0.05.
        assert!((local_coverage_error(&m, 0.1, 100).unwrap() - 0.05).abs() < 1e-12);
        assert_eq!(local_coverage_error(&m, 0.1, 101), None);
        assert_eq!(longest_miss_run(&m), 5);
        assert_eq!(longest_miss_run(&[]), 0);
    }

    #[test]
    fn recovery_time_definition() {
        let w = RECOVERY_WINDOW;
        // Change at 100, then 40 consecutive misses, then all covered.
        let mut m = vec![false; 1000];
        for x in &mut m[100..140] {
            *x = true;
        }
        // The window ending at t holds the misses in (t - w, t]; it is within 0.15 (15
        // misses) once t - w + 1 >= 125, i.e. t = 224; the first post-change window ends
        // at 199, so recovery = 25.
        assert_eq!(recovery_time(&m, 100, 0.1, w, 0.05), Some(25.0));
        // Unaffected: 0. Never recovering: +inf. Too close to the end: None.
        assert_eq!(
            recovery_time(&vec![false; 500], 100, 0.1, w, 0.05),
            Some(0.0)
        );
        assert_eq!(
            recovery_time(&vec![true; 500], 100, 0.1, w, 0.05),
            Some(f64::INFINITY)
        );
        assert_eq!(recovery_time(&m, 950, 0.1, w, 0.05), None);
        let sigma = Sigmas::constant(1000, 1.0);
        let scores: Vec<f64> = m.iter().map(|&x| if x { 2.0 } else { 0.0 }).collect();
        let metrics = calibration_metrics(&CalibrationInput {
            alpha: 0.1,
            scores: &scores,
            thresholds: &vec![1.0; 1000],
            sigma: &sigma,
            sq_res: &vec![0.0; 1000],
            pred_len: 1,
            change_points: &[100, 990],
        });
        assert_eq!(metrics.get("recovery_steps"), Some(25.0));
        assert_eq!(metrics.get("longest_miss_run"), Some(40.0));
    }
}
