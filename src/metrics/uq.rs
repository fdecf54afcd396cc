//! Uncertainty quality (SPEC §7, "does sigma carry information, not only does the
//! interval cover"): rank correlation of sigma with the realised error, coverage
//! stratified by sigma and by speed, the interval score, its skill against a reference
//! cell with a moving-block bootstrap interval, and the raw-sigma reliability curve.
//!
//! Definitions and the conventions decided here (n = test steps, t = 0..n−1, sigma_t
//! the scalar sigma of step t: the mean over the J future steps when sigma is per step,
//! the same value the half-width q·sigma_t uses; q_t the threshold read before s_t):
//!
//! * **`sigma_rank_corr`** — Spearman's rho between sigma_t and the ADE of the top mode
//!   (the mode the interval is built around) at step t: the Pearson correlation of
//!   their ranks, ties given the average of the ranks they span. `None` when it is
//!   undefined: fewer than 2 steps, a constant sigma (or a constant error), or a NaN.
//! * **Stratified coverage** — the steps sorted by a key (stable sort, so tied keys
//!   keep stream order and the bins are deterministic) and cut by rank into
//!   [`STRATA_BINS`] bins of ⌊b·n/5⌋..⌊(b+1)·n/5⌋; per bin its key range, size and
//!   coverage (share of s_t ≤ q_t). Keys: sigma_t (`ssc_gap_sigma`) and the
//!   last-observed speed, |x_{L−1} − x_{L−2}| / dt in m/s (`ssc_gap_speed`; the division
//!   by dt does not change the bins, it makes the stored ranges read as speeds).
//!   `ssc_gap_* = max_b |coverage_b − (1 − alpha)|` (MAPIE's size-stratified coverage).
//!   `None` (and no bins) when n < 5, when the key is the same at every step (a
//!   constant sigma has no sigma strata: cutting it by rank would only stratify by
//!   stream position), or for speed when fewer than 2 steps are observed.
//! * **`interval_score`** — the Winkler / Gneiting–Raftery interval score in score
//!   units, mean over t of IS_t = 2·q⁺·sigma_t + (2/alpha)·sigma_t·max(0, s_t − q⁺) with
//!   q⁺ = max(q_t, 0) (a negative threshold is the empty interval of half-width 0, as for
//!   the half-width metrics). An infinite threshold covers and gives IS_t = +inf
//!   (never NaN: the penalty is 0 by definition, not inf − inf); an infinite score at a
//!   finite threshold gives +inf. Lower is better.
//! * **Interval-score skill** of cell a against reference cell c on the same test
//!   stream: 1 − mean(IS^a) / mean(IS^c). `None` when both means are infinite or the
//!   reference mean is 0; −inf when only a's is infinite, 1 when only c's is.
//!   Its interval: a paired moving-block bootstrap ([`skill`]) — the stream is
//!   autocorrelated (shifts, regimes), so i.i.d. resampling of steps would be too
//!   narrow. Blocks of ⌈n^(1/3)⌉ consecutive steps (the classic rate for a block
//!   bootstrap of a mean), starts uniform in 0..=n−b, ⌈n/b⌉ blocks cut to n steps, the
//!   same blocks for both cells; [`BOOTSTRAP_RESAMPLES`] resamples from SplitMix64
//!   seeded with [`BOOTSTRAP_SEED`], so tables are reproducible; the 2.5 % and 97.5 %
//!   percentiles (linear interpolation). No interval when any IS_t is infinite.
//! * **Reliability of raw sigma** ([`raw_coverage`]) — for nominal level p, the share of
//!   steps covered by f ± z_p·sigma with z_p = Φ⁻¹((1 + p)/2), the two-sided Gaussian
//!   quantile of one coordinate. Covered at threshold z ⇔ s_t ≤ z, so it is the share of
//!   s_t ≤ z_p — read from the score alone, whatever the calibrator. Caveat: z_p is a
//!   per-coordinate quantile, while `box` and `tube` cover all J·2 coordinates (J discs)
//!   at once and `final` a disc: even a sigma that is exactly each coordinate's standard
//!   deviation gives a curve below the diagonal (p^{2J} for `box` with independent
//!   errors). Compare estimators with each other; the diagonal is not their ideal.
use super::{ade_fde, mean, names as n, quantile_sorted, Metrics};
use cuqds_contract::{is_miss, Predictions, Sigmas, Trajectories, D};

/// Bins of the stratified coverage (quintiles).
pub const STRATA_BINS: usize = 5;
/// Resamples of the moving-block bootstrap.
pub const BOOTSTRAP_RESAMPLES: usize = 1000;
/// Seed of the bootstrap's generator: fixed, so the tables are reproducible.
pub const BOOTSTRAP_SEED: u64 = 12;
/// Two-sided level of the bootstrap interval.
pub const BOOTSTRAP_LEVEL: f64 = 0.95;

/// Ranks 1..=n of `v` (ascending, `total_cmp`), ties given their average rank.
pub fn average_ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut ranks = vec![0.0; v.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && v[order[j + 1]] == v[order[i]] {
            j += 1;
        }
        // Positions i..=j (0-based) hold ranks i+1..=j+1: their mean.
        let r = (i + j) as f64 / 2.0 + 1.0;
        for &k in &order[i..=j] {
            ranks[k] = r;
        }
        i = j + 1;
    }
    ranks
}

/// Spearman's rho (see the module docs); `None` when undefined.
pub fn spearman(a: &[f64], b: &[f64]) -> Option<f64> {
    if a.len() != b.len() || a.len() < 2 || a.iter().chain(b).any(|x| x.is_nan()) {
        return None;
    }
    let (ra, rb) = (average_ranks(a), average_ranks(b));
    // Average ranks always have mean (n + 1) / 2.
    let m = (a.len() as f64 + 1.0) / 2.0;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        sab += (x - m) * (y - m);
        saa += (x - m) * (x - m);
        sbb += (y - m) * (y - m);
    }
    (saa > 0.0 && sbb > 0.0).then(|| (sab / (saa * sbb).sqrt()).clamp(-1.0, 1.0))
}

/// One bin of a stratified coverage.
#[derive(Debug, Clone, PartialEq)]
pub struct Bin {
    /// Smallest and largest key in the bin.
    pub lo: f64,
    pub hi: f64,
    pub n: usize,
    pub coverage: f64,
}

/// Coverage in [`STRATA_BINS`] bins by rank of `key` (see the module docs); `None`
/// when n < bins or the key is constant.
pub fn stratified_coverage(key: &[f64], covered: &[bool]) -> Option<Vec<Bin>> {
    let n = key.len();
    if n < STRATA_BINS || n != covered.len() || key.iter().all(|k| *k == key[0]) {
        return None;
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| key[a].total_cmp(&key[b])); // stable: ties in stream order
    let bins = (0..STRATA_BINS)
        .map(|b| {
            let idx = &order[b * n / STRATA_BINS..(b + 1) * n / STRATA_BINS];
            let hits = idx.iter().filter(|&&i| covered[i]).count();
            Bin {
                lo: key[idx[0]],
                hi: key[idx[idx.len() - 1]],
                n: idx.len(),
                coverage: hits as f64 / idx.len() as f64,
            }
        })
        .collect();
    Some(bins)
}

/// Worst |bin coverage − (1 − alpha)|.
pub fn ssc_gap(bins: &[Bin], alpha: f64) -> Option<f64> {
    bins.iter()
        .map(|b| (b.coverage - (1.0 - alpha)).abs())
        .reduce(f64::max)
}

/// Last observed speed of sample `i`: |x_{L−1} − x_{L−2}| / dt (m/s); `None` when fewer
/// than 2 steps are observed.
pub fn last_speed(data: &Trajectories, i: usize) -> Option<f64> {
    let h = data.history_of(i);
    let l = data.obs_len;
    if l < 2 {
        return None;
    }
    let (a, b) = (&h[(l - 2) * D..(l - 1) * D], &h[(l - 1) * D..l * D]);
    let step = (b[0] - a[0]).hypot(b[1] - a[1]);
    Some(if data.dt > 0.0 { step / data.dt } else { step })
}

/// IS_t of one step (see the module docs): never NaN.
pub fn interval_score_step(alpha: f64, q: f64, sigma: f64, s: f64) -> f64 {
    let q = q.max(0.0);
    if q == f64::INFINITY {
        return f64::INFINITY;
    }
    let miss = (s - q).max(0.0);
    let penalty = if miss > 0.0 {
        2.0 / alpha * sigma * miss
    } else {
        0.0
    };
    2.0 * q * sigma + penalty
}

/// Mean interval score over a stream; `sigma(t)` is the scalar sigma of step t.
pub fn interval_score(
    alpha: f64,
    scores: &[f64],
    thresholds: &[f64],
    sigma: impl Fn(usize) -> f64,
) -> Option<f64> {
    mean((0..scores.len()).map(|t| interval_score_step(alpha, thresholds[t], sigma(t), scores[t])))
}

/// Per-bin strata of one cell (stored in `result.json`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Strata {
    pub sigma: Option<Vec<Bin>>,
    pub speed: Option<Vec<Bin>>,
}

/// What the uncertainty-quality metrics of one cell need.
pub struct UqInput<'a> {
    pub alpha: f64,
    pub data: &'a Trajectories,
    pub preds: &'a Predictions,
    pub sigma: &'a Sigmas,
    pub scores: &'a [f64],
    /// q_{t-1} at each step.
    pub thresholds: &'a [f64],
}

/// `sigma_rank_corr`, `ssc_gap_sigma`, `ssc_gap_speed`, `interval_score` and the bins.
pub fn uq_metrics(c: &UqInput) -> (Metrics, Strata) {
    let len = c.scores.len();
    let sigma: Vec<f64> = (0..len).map(|i| c.sigma.scalar(i)).collect();
    let ade: Vec<f64> = (0..len)
        .map(|i| ade_fde(c.preds.mode(i, c.preds.top_mode(i)), c.data.future_of(i)).0)
        .collect();
    let covered: Vec<bool> = (0..len)
        .map(|t| !is_miss(c.scores[t], c.thresholds[t]))
        .collect();
    let speed: Option<Vec<f64>> = (0..len).map(|i| last_speed(c.data, i)).collect();
    let strata = Strata {
        sigma: stratified_coverage(&sigma, &covered),
        speed: speed.and_then(|v| stratified_coverage(&v, &covered)),
    };
    let mut m = Metrics::default();
    m.push(n::SIGMA_RANK_CORR, spearman(&sigma, &ade));
    let gap = |b: &Option<Vec<Bin>>| b.as_deref().and_then(|b| ssc_gap(b, c.alpha));
    m.push(n::SSC_GAP_SIGMA, gap(&strata.sigma));
    m.push(n::SSC_GAP_SPEED, gap(&strata.speed));
    m.push(
        n::INTERVAL_SCORE,
        interval_score(c.alpha, c.scores, c.thresholds, |t| sigma[t]),
    );
    (m, strata)
}

/// An interval-score skill and its bootstrap interval.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Skill {
    pub point: Option<f64>,
    /// Bounds of the [`BOOTSTRAP_LEVEL`] interval (both or neither).
    pub interval: Option<(f64, f64)>,
}

impl Skill {
    /// The interval contains 0: no evidence of a difference at this level.
    pub fn contains_zero(&self) -> bool {
        self.interval.is_some_and(|(lo, hi)| lo <= 0.0 && 0.0 <= hi)
    }
}

/// 1 − a/c from the two mean interval scores (see the module docs).
pub fn skill_of_means(a: f64, c: f64) -> Option<f64> {
    match (a.is_finite(), c.is_finite()) {
        (false, false) => None,
        (false, true) => Some(f64::NEG_INFINITY),
        (true, false) => Some(1.0),
        (true, true) => (c != 0.0).then(|| 1.0 - a / c),
    }
}

/// Block length of the moving-block bootstrap: ⌈n^(1/3)⌉, at least 1, at most n.
pub fn block_length(n: usize) -> usize {
    let mut b = (n as f64).cbrt().ceil() as usize;
    // Exact integer correction of the floating-point cube root.
    while b > 1 && (b - 1).pow(3) >= n {
        b -= 1;
    }
    while b.pow(3) < n {
        b += 1;
    }
    b.clamp(1, n.max(1))
}

/// SplitMix64 (Steele et al. 2014): tiny, and its stream is fixed by definition, so a
/// seed gives the same tables with any version of any dependency.
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in 0..m (multiply-shift; its bias of at most m/2^64 is immaterial here).
    pub fn below(&mut self, m: usize) -> usize {
        ((self.next() as u128 * m as u128) >> 64) as usize
    }
}

/// Interval-score skill of `is_a` against `is_ref` (per-step interval scores of two
/// cells on the same test stream) with its paired moving-block bootstrap interval.
pub fn skill(is_a: &[f64], is_ref: &[f64], seed: u64) -> Skill {
    let n = is_a.len();
    if n == 0 || n != is_ref.len() {
        return Skill::default();
    }
    let point = match (mean(is_a.iter().copied()), mean(is_ref.iter().copied())) {
        (Some(a), Some(c)) => skill_of_means(a, c),
        _ => None,
    };
    let finite = is_a.iter().chain(is_ref).all(|x| x.is_finite());
    if point.is_none() || !finite {
        return Skill {
            point,
            interval: None,
        };
    }
    // Prefix sums: each block's sum in O(1).
    let prefix = |v: &[f64]| {
        let mut p = Vec::with_capacity(n + 1);
        p.push(0.0);
        for x in v {
            p.push(p[p.len() - 1] + x);
        }
        p
    };
    let (pa, pc) = (prefix(is_a), prefix(is_ref));
    let b = block_length(n);
    let blocks = n.div_ceil(b);
    let mut rng = SplitMix64(seed);
    let mut draws = Vec::with_capacity(BOOTSTRAP_RESAMPLES);
    for _ in 0..BOOTSTRAP_RESAMPLES {
        let (mut sa, mut sc) = (0.0, 0.0);
        for k in 0..blocks {
            let start = rng.below(n - b + 1);
            // The last block is cut so that every resample has n steps.
            let len = b.min(n - k * b);
            sa += pa[start + len] - pa[start];
            sc += pc[start + len] - pc[start];
        }
        match skill_of_means(sa, sc) {
            Some(s) => draws.push(s),
            // A resample with a zero reference score: no interval rather than a guess.
            None => {
                return Skill {
                    point,
                    interval: None,
                }
            }
        }
    }
    draws.sort_by(f64::total_cmp);
    let tail = (1.0 - BOOTSTRAP_LEVEL) / 2.0;
    let interval = quantile_sorted(&draws, tail).zip(quantile_sorted(&draws, 1.0 - tail));
    Skill { point, interval }
}

/// Φ⁻¹(p), the standard normal quantile (Acklam's rational approximation, relative
/// error below 1.2e-9: plenty for a reliability curve); ±inf at 0 and 1.
// The coefficients are quoted as published, digits beyond f64 included.
#[allow(clippy::excessive_precision)]
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.383577518672690e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const E: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996,
        3.754408661907416,
    ];
    if p <= 0.0 {
        return f64::NEG_INFINITY;
    }
    if p >= 1.0 {
        return f64::INFINITY;
    }
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((E[0] * q + E[1]) * q + E[2]) * q + E[3]) * q + 1.0)
    };
    const LOW: f64 = 0.02425;
    if p < LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - LOW {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// The nominal levels of the reliability curve: 0.50, 0.51, …, 0.99.
pub fn reliability_levels() -> Vec<f64> {
    (50..100).map(|p| p as f64 / 100.0).collect()
}

/// (p, share of steps with s_t ≤ z_p) for each level p (see the module docs); empty
/// for an empty stream.
pub fn raw_coverage(scores: &[f64], levels: &[f64]) -> Vec<(f64, f64)> {
    if scores.is_empty() {
        return Vec::new();
    }
    let mut sorted = scores.to_vec();
    sorted.sort_by(f64::total_cmp);
    levels
        .iter()
        .map(|&p| {
            let z = normal_quantile((1.0 + p) / 2.0);
            let covered = sorted.partition_point(|&s| s <= z);
            (p, covered as f64 / sorted.len() as f64)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn ranks_average_ties_and_spearman_by_hand() {
        assert_eq!(
            average_ranks(&[10.0, 20.0, 10.0, 5.0]),
            vec![2.5, 4.0, 2.5, 1.0]
        );
        // a = [1, 2, 3, 4], b = [1, 3, 2, 4]: rho = 1 − 6·Σd²/(n(n²−1)) = 1 − 6·2/60 = 0.8.
        let r = spearman(&[1.0, 2.0, 3.0, 4.0], &[1.0, 3.0, 2.0, 4.0]).unwrap();
        assert!(close(r, 0.8, 1e-12), "{r}");
        // Monotone transforms do not matter; reversing flips the sign.
        let r = spearman(&[1.0, 2.0, 3.0], &[1.0, 100.0, 1000.0]).unwrap();
        assert!(close(r, 1.0, 1e-12));
        let r = spearman(&[1.0, 2.0, 3.0], &[9.0, 4.0, 1.0]).unwrap();
        assert!(close(r, -1.0, 1e-12));
        // Ties: a = [1, 1, 2] → ranks [1.5, 1.5, 3]; b = [1, 2, 3]. Centred (mean 2):
        // a: [−.5, −.5, 1], b: [−1, 0, 1]; Σab = 1.5, Σaa = 1.5, Σbb = 2 → 1.5/√3.
        let r = spearman(&[1.0, 1.0, 2.0], &[1.0, 2.0, 3.0]).unwrap();
        assert!(close(r, 1.5 / 3f64.sqrt(), 1e-12), "{r}");
        // Undefined: constant sigma, too short, NaN.
        assert_eq!(spearman(&[2.0, 2.0, 2.0], &[1.0, 2.0, 3.0]), None);
        assert_eq!(spearman(&[1.0], &[1.0]), None);
        assert_eq!(spearman(&[1.0, f64::NAN], &[1.0, 2.0]), None);
    }

    #[test]
    fn stratified_coverage_by_rank() {
        // 10 steps, key descending so rank order reverses stream order; two per bin.
        let key: Vec<f64> = (0..10).map(|i| (10 - i) as f64).collect();
        // Covered everywhere but the two smallest keys (steps 8 and 9) and step 0.
        let mut cov = vec![true; 10];
        cov[8] = false;
        cov[9] = false;
        cov[0] = false;
        let bins = stratified_coverage(&key, &cov).unwrap();
        assert_eq!(bins.len(), 5);
        assert_eq!((bins[0].lo, bins[0].hi, bins[0].n), (1.0, 2.0, 2));
        assert_eq!(bins[0].coverage, 0.0);
        assert_eq!(bins[4].coverage, 0.5, "keys 9, 10: steps 1 and 0");
        assert_eq!(bins[2].coverage, 1.0);
        // alpha = 0.1: worst |0 − 0.9| = 0.9.
        assert!(close(ssc_gap(&bins, 0.1).unwrap(), 0.9, 1e-12));
        // Ties keep stream order: keys [1, 1, 1, 1, 1, 2] → first bin is step 0.
        let tied = [1.0, 1.0, 1.0, 1.0, 1.0, 2.0];
        let b = stratified_coverage(&tied, &[false, true, true, true, true, true]).unwrap();
        assert_eq!(b.iter().map(|b| b.n).sum::<usize>(), 6);
        assert_eq!(b[0].coverage, 0.0);
        // Constant key or fewer steps than bins: no strata.
        assert_eq!(stratified_coverage(&[3.0; 10], &[true; 10]), None);
        assert_eq!(stratified_coverage(&[1.0, 2.0], &[true; 2]), None);
    }

    #[test]
    fn interval_score_by_hand_with_infinities() {
        // Covered: 2·q·sigma = 2·2·0.5 = 2.
        assert_eq!(interval_score_step(0.1, 2.0, 0.5, 1.0), 2.0);
        // Missed by 1: 2 + (2/0.1)·0.5·1 = 12.
        assert!(close(interval_score_step(0.1, 2.0, 0.5, 3.0), 12.0, 1e-12));
        // Infinite q covers everything, also an infinite score: +inf, not NaN.
        assert_eq!(
            interval_score_step(0.1, f64::INFINITY, 1.0, 5.0),
            f64::INFINITY
        );
        assert_eq!(
            interval_score_step(0.1, f64::INFINITY, 1.0, f64::INFINITY),
            f64::INFINITY
        );
        // Infinite score at a finite q: +inf; negative q is the empty interval.
        assert_eq!(
            interval_score_step(0.5, 1.0, 1.0, f64::INFINITY),
            f64::INFINITY
        );
        assert_eq!(interval_score_step(0.5, -3.0, 2.0, 1.0), 8.0);
        assert_eq!(interval_score_step(0.5, f64::NEG_INFINITY, 2.0, 0.0), 0.0);
        // The mean: (2 + 12) / 2 = 7; with an infinite threshold the mean is +inf.
        let s = [1.0, 3.0];
        let is = interval_score(0.1, &s, &[2.0, 2.0], |_| 0.5).unwrap();
        assert!(close(is, 7.0, 1e-12));
        let inf = interval_score(0.1, &s, &[2.0, f64::INFINITY], |_| 0.5).unwrap();
        assert_eq!(inf, f64::INFINITY);
        assert_eq!(interval_score(0.1, &[], &[], |_| 1.0), None);
    }

    fn one_step_stream(futures: &[[f64; 2]]) -> (Trajectories, Predictions) {
        let mut t = Trajectories::new(2, 2, 0.5);
        t.scene_names = vec!["s".into()];
        for (i, f) in futures.iter().enumerate() {
            t.ids.push(i as u64);
            t.scene.push(0);
            t.timestamp.push(i as f64);
            // Last observed displacement (i, 0): speed i / 0.5 = 2i m/s.
            t.history.extend([0.0, 0.0, i as f64, 0.0]);
            t.future.extend([f[0], 0.0, f[1], 0.0]);
        }
        let preds = Predictions {
            modes_per_sample: 1,
            pred_len: 2,
            modes: vec![0.0; futures.len() * 4],
            probs: vec![1.0; futures.len()],
        };
        (t, preds)
    }

    #[test]
    fn uq_metrics_with_per_step_sigma() {
        // Per-step sigma (J = 2): scalar sigma_t = mean = [1, 2, 3, 4, 5].
        let sig = Sigmas {
            per_sample: 2,
            values: vec![0.5, 1.5, 1.0, 3.0, 2.0, 4.0, 3.0, 5.0, 4.0, 6.0],
        };
        // Top-mode ADE = mean(|f0|, |f1|): [1, 3, 2, 4, 5] → rho with sigma = 0.9.
        let (data, preds) =
            one_step_stream(&[[1.0, 1.0], [3.0, 3.0], [2.0, 2.0], [4.0, 4.0], [5.0, 5.0]]);
        let scores = [0.5, 2.0, 0.5, 0.5, f64::INFINITY];
        let q = [1.0, 1.0, 1.0, f64::INFINITY, 1.0];
        let (m, strata) = uq_metrics(&UqInput {
            alpha: 0.5,
            data: &data,
            preds: &preds,
            sigma: &sig,
            scores: &scores,
            thresholds: &q,
        });
        assert!(close(m.get(n::SIGMA_RANK_CORR).unwrap(), 0.9, 1e-12));
        // One step per bin: coverage [1, 0, 1, 1, 0]; worst |c − 0.5| = 0.5.
        let sb = strata.sigma.unwrap();
        assert_eq!(
            sb.iter().map(|b| b.coverage).collect::<Vec<_>>(),
            [1.0, 0.0, 1.0, 1.0, 0.0]
        );
        assert_eq!(m.get(n::SSC_GAP_SIGMA), Some(0.5));
        let sp = strata.speed.unwrap();
        assert_eq!((sp[4].lo, sp[4].hi), (8.0, 8.0), "speed 2i m/s");
        assert_eq!(m.get(n::SSC_GAP_SPEED), Some(0.5));
        // Steps 3 (infinite q) and 4 (infinite score): +inf.
        assert_eq!(m.get(n::INTERVAL_SCORE), Some(f64::INFINITY));
        // Finite part by hand with scalar sigma: step 1 = 2·1·2 + (2/0.5)·2·1 = 12.
        let finite = interval_score(0.5, &scores[..3], &q[..3], |t| sig.scalar(t)).unwrap();
        assert!(close(finite, (2.0 + 12.0 + 6.0) / 3.0, 1e-12), "{finite}");
        // A constant sigma: no rank correlation and no sigma strata, speed strata kept.
        let (m, strata) = uq_metrics(&UqInput {
            alpha: 0.5,
            data: &data,
            preds: &preds,
            sigma: &Sigmas::constant(5, 1.0),
            scores: &scores,
            thresholds: &q,
        });
        assert_eq!(m.get(n::SIGMA_RANK_CORR), None);
        assert!(m
            .0
            .iter()
            .any(|(k, v)| k == n::SSC_GAP_SIGMA && v.is_none()));
        assert!(strata.sigma.is_none() && strata.speed.is_some());
        assert!(m.0.iter().all(|(_, v)| v.is_none_or(|v| !v.is_nan())));
    }

    #[test]
    fn block_length_is_the_integer_cube_root_ceiling() {
        assert_eq!(block_length(1), 1);
        assert_eq!(block_length(8), 2);
        assert_eq!(block_length(9), 3);
        assert_eq!(block_length(27), 3);
        assert_eq!(block_length(28), 4);
        assert_eq!(block_length(20_000), 28);
    }

    /// Per-step interval scores of two cells on one autocorrelated stream of errors
    /// e_t = level_t·g_t (g_t ≈ N(0, 1), level_t a slowly wandering log-AR(1) scale):
    /// the reference has sigma = 1, `a` has sigma = level_t (it knows the scale); each
    /// has its own threshold at the empirical 90 % quantile of its scores, so both
    /// cover 90 % — `a`'s intervals are narrower where the errors are small.
    fn synthetic_pair(n: usize) -> (Vec<f64>, Vec<f64>) {
        let mut rng = SplitMix64(99);
        let mut u = || rng.below(1_000_000) as f64 / 1e6;
        let mut log_level = 0.0f64;
        let (mut sa, mut sc, mut level) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..n {
            log_level = 0.95 * log_level + 0.3 * (u() - 0.5);
            let g = (0..12).map(|_| u()).sum::<f64>() - 6.0;
            let l = log_level.exp();
            sc.push((l * g).abs());
            sa.push(g.abs());
            level.push(l);
        }
        let q90 = |s: &[f64]| {
            let mut v = s.to_vec();
            v.sort_by(f64::total_cmp);
            v[(0.9 * n as f64).ceil() as usize - 1]
        };
        let (qa, qc) = (q90(&sa), q90(&sc));
        let a = (0..n)
            .map(|t| interval_score_step(0.1, qa, level[t], sa[t]))
            .collect();
        let c = (0..n)
            .map(|t| interval_score_step(0.1, qc, 1.0, sc[t]))
            .collect();
        (a, c)
    }

    #[test]
    fn bootstrap_is_deterministic_contains_the_point_and_sees_a_clear_gain() {
        let (a, c) = synthetic_pair(3000);
        let s = skill(&a, &c, BOOTSTRAP_SEED);
        let (point, (lo, hi)) = (s.point.unwrap(), s.interval.unwrap());
        assert!(lo <= point && point <= hi, "{lo} {point} {hi}");
        assert!(lo > 0.05, "clearly positive: {point} [{lo}, {hi}]");
        assert!(!s.contains_zero());
        assert_eq!(skill(&a, &c, BOOTSTRAP_SEED), s, "same seed, same interval");
        assert_ne!(skill(&a, &c, BOOTSTRAP_SEED + 1).interval, s.interval);
        // A pair with no real difference (the reference times symmetric noise of mean
        // 1): the interval holds 0.
        let mut rng = SplitMix64(5);
        let noise: Vec<f64> = c
            .iter()
            .map(|x| x * (0.9 + rng.below(201) as f64 / 1000.0))
            .collect();
        let s1 = skill(&noise, &c, BOOTSTRAP_SEED);
        let (lo, hi) = s1.interval.unwrap();
        assert!(lo <= s1.point.unwrap() && s1.point.unwrap() <= hi);
        assert!(s1.contains_zero(), "{s1:?}");
        // Infinite scores: the point follows the means, no interval.
        let mut inf = a.clone();
        inf[7] = f64::INFINITY;
        let si = skill(&inf, &c, 1);
        assert_eq!((si.point, si.interval), (Some(f64::NEG_INFINITY), None));
        assert_eq!(skill(&c, &inf, 1).point, Some(1.0));
        assert_eq!(skill(&inf, &inf, 1).point, None);
    }

    #[test]
    fn normal_quantiles_and_raw_coverage() {
        assert!(close(normal_quantile(0.975), 1.959_963_985, 1e-8));
        assert!(close(normal_quantile(0.75), 0.674_489_750, 1e-8));
        assert!(close(normal_quantile(0.995), 2.575_829_304, 1e-8));
        assert!(close(normal_quantile(0.005), -2.575_829_304, 1e-8));
        assert_eq!(normal_quantile(1.0), f64::INFINITY);
        // Scores 0.5, 1, 2, inf: z_0.5 = 0.674 covers one, z_0.95 = 1.96 covers two,
        // z_0.99 = 2.58 covers three; an infinite score is never covered.
        let c = raw_coverage(&[2.0, 0.5, f64::INFINITY, 1.0], &[0.5, 0.95, 0.99]);
        assert_eq!(c, vec![(0.5, 0.25), (0.95, 0.5), (0.99, 0.75)]);
        assert_eq!(reliability_levels().len(), 50);
        assert!(raw_coverage(&[], &[0.5]).is_empty());
    }
}
