//! Statistics across replicates (seeds) for the leaderboard (issue 24): mean and sample
//! standard deviation, Student-t quantiles, and the 95 % interval of a paired mean
//! difference — a t-interval below [`BOOTSTRAP_FROM`] pairs, a seeded percentile
//! bootstrap of the pairs from there on (deterministic: the same pairs give the same
//! interval).
//!
//! The t quantile is exact up to rounding: for integer degrees of freedom the two-sided
//! distribution function P(|T| ≤ t) is a finite trigonometric series (Abramowitz &
//! Stegun 26.7.3–4), and [`t_quantile`] bisects it to the last bit. (For df = 2 the
//! closed form is √(2p²/(1 − p²)): 4.302652729749464 at p = 0.95; the value often
//! quoted from SciPy, 4.302652729911275, is 1.6e-10 higher.)
use crate::metrics::quantile_sorted;
use crate::metrics::uq::{SplitMix64, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED};

/// The two-sided level of every interval of the leaderboard.
pub const LEVEL: f64 = 0.95;
/// From this many pairs on, the interval is a paired bootstrap instead of a t-interval.
pub const BOOTSTRAP_FROM: usize = 10;

/// Mean and sample standard deviation (n − 1; `None` below two values). `None` for
/// no values; the mean of values with an infinity is that infinity (`None` when both
/// signs occur), without a deviation.
pub fn mean_std(v: &[f64]) -> Option<(f64, Option<f64>)> {
    if v.is_empty() {
        return None;
    }
    if v.iter().any(|x| !x.is_finite()) {
        let pos = v.contains(&f64::INFINITY);
        let neg = v.contains(&f64::NEG_INFINITY);
        return match (pos, neg) {
            (true, false) => Some((f64::INFINITY, None)),
            (false, true) => Some((f64::NEG_INFINITY, None)),
            _ => None,
        };
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let sd = (v.len() > 1)
        .then(|| (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt());
    Some((mean, sd))
}

/// P(|T| ≤ t) for Student's t with `df` ≥ 1 degrees of freedom.
pub fn t_two_sided_cdf(t: f64, df: usize) -> f64 {
    let theta = (t.abs() / (df as f64).sqrt()).atan();
    let (s, c) = theta.sin_cos();
    let c2 = c * c;
    if df % 2 == 1 {
        // (2/π)[θ + sin θ (cos θ + (2/3) cos³θ + … + (2·4⋯(df−3))/(1·3⋯(df−2)) cos^(df−2) θ)]
        let mut sum = 0.0;
        if df > 1 {
            let mut term = c;
            sum = c;
            for k in 1..(df - 1) / 2 {
                term *= c2 * (2 * k) as f64 / (2 * k + 1) as f64;
                sum += term;
            }
        }
        std::f64::consts::FRAC_2_PI * (theta + s * sum)
    } else {
        // sin θ [1 + (1/2) cos²θ + (1·3)/(2·4) cos⁴θ + … + (1·3⋯(df−3))/(2·4⋯(df−2)) cos^(df−2) θ]
        let (mut term, mut sum) = (1.0, 1.0);
        for k in 1..df / 2 {
            term *= c2 * (2 * k - 1) as f64 / (2 * k) as f64;
            sum += term;
        }
        s * sum
    }
}

/// The t with P(|T| ≤ t) = `level` for `df` ≥ 1 degrees of freedom, e.g. the 97.5 %
/// quantile for `level` 0.95 (bisection to adjacent floats).
pub fn t_quantile(level: f64, df: usize) -> f64 {
    let mut hi = 1.0;
    while t_two_sided_cdf(hi, df) < level {
        hi *= 2.0;
    }
    let mut lo = 0.0;
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if t_two_sided_cdf(mid, df) < level {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    hi
}

/// How a difference's interval was computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// mean ± t_(0.975, n−1) · sd / √n.
    T,
    /// Percentiles 2.5 and 97.5 of [`BOOTSTRAP_RESAMPLES`] means of n pairs drawn with
    /// replacement (seed [`BOOTSTRAP_SEED`]).
    Bootstrap,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::T => "t",
            Method::Bootstrap => "bootstrap",
        }
    }
}

/// The mean of paired differences `d` (one per replicate), its deviation and its
/// [`LEVEL`] interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Diff {
    pub n: usize,
    pub mean: f64,
    pub std: Option<f64>,
    /// Both bounds, from two pairs on.
    pub ci: Option<(f64, f64, Method)>,
}

impl Diff {
    /// The interval lies entirely on one side of 0.
    pub fn excludes_zero(&self) -> bool {
        self.ci.is_some_and(|(lo, hi, _)| lo > 0.0 || hi < 0.0)
    }
}

/// The paired difference of `d`; `None` without pairs or with a non-finite difference
/// (an infinite metric on either side: no mean difference is meaningful).
pub fn paired(d: &[f64]) -> Option<Diff> {
    if d.iter().any(|x| !x.is_finite()) {
        return None;
    }
    let (mean, std) = mean_std(d)?;
    let n = d.len();
    let ci = match std {
        None => None,
        Some(_) if n >= BOOTSTRAP_FROM => {
            let (lo, hi) = bootstrap(d);
            Some((lo, hi, Method::Bootstrap))
        }
        Some(sd) => {
            let h = t_quantile(LEVEL, n - 1) * sd / (n as f64).sqrt();
            Some((mean - h, mean + h, Method::T))
        }
    };
    Some(Diff { n, mean, std, ci })
}

/// Percentile bootstrap interval of the mean of `d` (n ≥ 1).
fn bootstrap(d: &[f64]) -> (f64, f64) {
    let n = d.len();
    let mut rng = SplitMix64(BOOTSTRAP_SEED);
    let mut means: Vec<f64> = (0..BOOTSTRAP_RESAMPLES)
        .map(|_| (0..n).map(|_| d[rng.below(n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let tail = (1.0 - LEVEL) / 2.0;
    let q = |p: f64| quantile_sorted(&means, p).unwrap_or(f64::NAN);
    (q(tail), q(1.0 - tail))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::excessive_precision)] // quoted as computed (mpmath, 17 digits)
    fn t_quantiles_are_exact() {
        // df = 2: closed form √(2p²/(1 − p²)).
        let exact = (2.0 * 0.95f64.powi(2) / (1.0 - 0.95f64.powi(2))).sqrt();
        assert!(
            (t_quantile(0.95, 2) - exact).abs() < 1e-13,
            "{}",
            t_quantile(0.95, 2)
        );
        // df = 1: Cauchy, tan(0.95·π/2).
        let cauchy = (0.95 * std::f64::consts::FRAC_PI_2).tan();
        assert!((t_quantile(0.95, 1) - cauchy).abs() < 1e-11);
        // Published 97.5 % quantiles (mpmath, 17 digits).
        for (df, want) in [
            (3, 3.1824463052837095),
            (4, 2.7764451051977943),
            (5, 2.5705818356363155),
            (8, 2.3060041352041666),
            (30, 2.0422724563012383),
        ] {
            let got = t_quantile(0.95, df);
            assert!((got - want).abs() < 1e-12, "df {df}: {got} vs {want}");
        }
    }

    #[test]
    #[allow(clippy::excessive_precision)]
    fn paired_interval_t_then_bootstrap() {
        // d = [1, 2, 4]: mean 7/3, sd √(7/3), half-width t₂·sd/√3.
        let d = paired(&[1.0, 2.0, 4.0]).unwrap();
        let sd = (7.0f64 / 3.0).sqrt();
        let h = 4.3026527297494639 * sd / 3f64.sqrt();
        let (lo, hi, m) = d.ci.unwrap();
        assert_eq!(m, Method::T);
        assert!((d.mean - 7.0 / 3.0).abs() < 1e-15 && (d.std.unwrap() - sd).abs() < 1e-15);
        assert!((lo - (7.0 / 3.0 - h)).abs() < 1e-12 && (hi - (7.0 / 3.0 + h)).abs() < 1e-12);
        assert!(!d.excludes_zero(), "[{lo}, {hi}]");
        // Ten pairs: a bootstrap, inside the data's range, deterministic, and it
        // excludes 0 for differences that are all positive.
        let ten: Vec<f64> = (1..=10).map(|k| k as f64 / 10.0).collect();
        let a = paired(&ten).unwrap();
        let (lo, hi, m) = a.ci.unwrap();
        assert_eq!(m, Method::Bootstrap);
        assert!(
            0.1 <= lo && lo < a.mean && a.mean < hi && hi <= 1.0,
            "[{lo}, {hi}]"
        );
        assert!(a.excludes_zero());
        assert_eq!(paired(&ten), Some(a));
        // One pair: no interval; an infinite difference: nothing.
        assert_eq!(paired(&[0.5]).unwrap().ci, None);
        assert_eq!(paired(&[1.0, f64::INFINITY]), None);
        assert_eq!(paired(&[]), None);
        assert_eq!(mean_std(&[1.0, f64::INFINITY]), Some((f64::INFINITY, None)));
    }
}
