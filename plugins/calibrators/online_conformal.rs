//! Shared pieces of the `convention: reference` options (issue 23), which reproduce the
//! loops of salesforce/online_conformal (Bhatnagar et al., ICML 2023), the reference
//! implementation of SAOCP, SF-OGD and FACI (= DtACI). Not a plugin.
//!
//! What every reference convention shares, from `online_conformal/base.py`,
//! `utils.py` and the driver `time_series.py` (a base predictor calibrates, every other
//! method is built `from_other` with its calibration residuals):
//! * the validation stream is the calibration set: its scores are buffered, and at
//!   [`Calibrator::start_test`](cuqds_contract::Calibrator::start_test) NaNs are
//!   dropped and outliers removed (`Residuals.remove_outliers`: kept iff
//!   |r − mean| / std < 5, numpy's pairwise sums, population std), then the remaining
//!   scores go through the method's `update` in order. Before that the threshold is 0
//!   (the reference's initial delta);
//! * a second `start_test` (a test stream after a test stream) changes nothing.
use cuqds_contract::Calibrator;
use serde::{Deserialize, Serialize};

/// Which implementation's conventions a calibrator follows.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Convention {
    /// cuqds' own (SPEC §6, the default; committed baselines use it).
    #[default]
    Cuqds,
    /// salesforce/online_conformal, bit for bit.
    Reference,
}

/// numpy's float64 `np.add.reduce` over a contiguous array: pairwise summation with
/// an 8-way unrolled base case of at most 128 elements (`pairwise_sum_DOUBLE`).
pub fn np_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        a.iter().fold(-0.0, |s, x| s + x)
    } else if n <= 128 {
        let mut r = [a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]];
        let whole = n - n % 8;
        let mut i = 8;
        while i < whole {
            for (j, r) in r.iter_mut().enumerate() {
                *r += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for x in &a[whole..] {
            res += x;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        np_sum(&a[..n2]) + np_sum(&a[n2..])
    }
}

/// `Residuals.remove_outliers` for one horizon: NaNs dropped, then the scores with a
/// z-score (population std) below 5 kept, in order. A constant or non-finite set has a
/// NaN z-score and is removed whole, as numpy does.
pub fn remove_outliers(scores: &[f64]) -> Vec<f64> {
    let r: Vec<f64> = scores.iter().copied().filter(|s| !s.is_nan()).collect();
    let n = r.len() as f64;
    let mean = np_sum(&r) / n;
    let sq: Vec<f64> = r
        .iter()
        .map(|x| {
            let d = x - mean;
            d * d
        })
        .collect();
    let std = (np_sum(&sq) / n).sqrt();
    r.into_iter()
        .filter(|x| (x - mean).abs() / std < 5.0)
        .collect()
}

/// The reference's scale of SF-OGD, SAOCP and FACI-S: √3 · max |r| of the calibration
/// scores, 1 without any.
pub fn reference_scale(calibration: &[f64]) -> f64 {
    if calibration.is_empty() {
        1.0
    } else {
        let max = calibration
            .iter()
            .map(|r| r.abs())
            .fold(f64::NEG_INFINITY, |m, x| if x > m { x } else { m });
        max * 3f64.sqrt()
    }
}

/// `utils.pinball_loss(y, yhat, q)` = max(q (y − yhat), (1 − q)(yhat − y)), NaN
/// propagating like `np.maximum`.
#[inline]
pub fn pinball_loss(y: f64, yhat: f64, q: f64) -> f64 {
    let (a, b) = (q * (y - yhat), (1.0 - q) * (yhat - y));
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else if a >= b {
        a
    } else {
        b
    }
}

/// `utils.pinball_loss_grad(y, yhat, q)` = −q·[y > yhat] + (1 − q)·[y < yhat] (0 on a
/// tie and for NaN).
#[inline]
pub fn pinball_loss_grad(y: f64, yhat: f64, q: f64) -> f64 {
    -q * ((y > yhat) as u8 as f64) + (1.0 - q) * ((y < yhat) as u8 as f64)
}

/// Python's `max(0, x)`: x when x > 0, else 0 (also for NaN).
#[inline]
pub fn py_max0(x: f64) -> f64 {
    if x > 0.0 {
        x
    } else {
        0.0
    }
}

/// `np.clip(x, lo, hi)` (NaN stays NaN).
#[inline]
pub fn np_clip(x: f64, lo: f64, hi: f64) -> f64 {
    if x.is_nan() {
        x
    } else {
        x.max(lo).min(hi)
    }
}

/// One reference loop: the body of the reference's `update`, and what it takes from
/// the calibration set before that set goes through it.
pub trait ReferenceLoop: Clone + Send + 'static {
    /// The reference's `predict` (the current threshold).
    fn threshold(&self) -> f64;
    /// One pass of the loop body of the reference's `update`.
    fn step(&mut self, score: f64);
    /// Called with the calibration scores (outliers removed) before they are stepped
    /// through (e.g. to fix the scale).
    fn calibrate(&mut self, _calibration: &[f64]) {}
}

/// A reference loop behind the shared calibration of the module docs: validation
/// scores are buffered, the first `start_test` removes outliers and feeds them through
/// the loop, later scores are online.
#[derive(Debug, Clone)]
pub struct Buffered<L> {
    pub inner: L,
    buffer: Vec<f64>,
    testing: bool,
}

impl<L: ReferenceLoop> Buffered<L> {
    pub fn new(inner: L) -> Self {
        Self {
            inner,
            buffer: Vec::new(),
            testing: false,
        }
    }
}

impl<L: ReferenceLoop> Calibrator for Buffered<L> {
    fn threshold(&self) -> f64 {
        self.inner.threshold()
    }
    fn update(&mut self, score: f64) {
        if self.testing {
            self.inner.step(score);
        } else {
            self.buffer.push(score);
        }
    }
    fn start_test(&mut self) {
        if !self.testing {
            self.testing = true;
            let r = remove_outliers(&std::mem::take(&mut self.buffer));
            self.inner.calibrate(&r);
            for s in r {
                self.inner.step(s);
            }
        }
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}

/// scipy.special.logsumexp (scipy 1.17) of a 1-D array: the largest element is taken
/// out of the sum (log1p of the rest scaled by it, divided by how often it occurs);
/// a non-finite result falls back to log(sum(exp(a))).
pub fn logsumexp(a: &[f64]) -> f64 {
    let max = a.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let m = np_sum(
        &a.iter()
            .map(|&x| (x == max) as u8 as f64)
            .collect::<Vec<_>>(),
    );
    let e: Vec<f64> = a
        .iter()
        .map(|&x| if x == max { 0.0 } else { (x - max).exp() })
        .collect();
    let mut s = np_sum(&e);
    if s != 0.0 {
        s /= m;
    }
    let out = s.ln_1p() + m.ln() + max;
    if out.is_finite() {
        out
    } else {
        np_sum(&a.iter().map(|x| x.exp()).collect::<Vec<_>>()).ln()
    }
}

/// scipy's logsumexp of the two elements a0, a1 with weights b0, b1 (> 0): one column
/// of `logsumexp([wbar, full(k, L)], b=[[1 − σ], [σ/k]], axis=0)` in FACI.
pub fn logsumexp2(a0: f64, a1: f64, b0: f64, b1: f64) -> f64 {
    let max = a0.max(a1);
    let (m0, m1) = ((a0 == max) as u8 as f64, (a1 == max) as u8 as f64);
    let m = b0 * m0 + b1 * m1;
    let e = |a: f64, b: f64| {
        if a == max {
            b * 0.0
        } else {
            b * (a - max).exp()
        }
    };
    let mut s = e(a0, b0) + e(a1, b1);
    if s != 0.0 {
        s /= m;
    }
    let out = s.ln_1p() + m.ln() + max;
    if out.is_finite() {
        out
    } else {
        (b0 * a0.exp() + b1 * a1.exp()).ln()
    }
}

/// The shared stream of the transcription tests: 400 validation scores (exponential,
/// three of them outliers ×40 that the z-score rule removes) and 2000 test scores whose
/// scale jumps fourfold at step 1000, every 61st an outlier ×25.
#[cfg(test)]
pub(crate) fn reference_stream() -> (Vec<f64>, Vec<f64>) {
    let all = super::suite::shifted_exponential(2400, 0x5DEE_CE66_D1CE_4E5B);
    let unshift = |i: usize| if i > 1200 { 3.0 } else { 1.0 };
    let mut val: Vec<f64> = (0..400).map(|i| all[i] / unshift(i)).collect();
    for i in [17, 150, 333] {
        val[i] *= 40.0;
    }
    let test = (0..2000)
        .map(|t| {
            let s = all[400 + t] / unshift(400 + t);
            let o = if t % 61 == 30 { 25.0 } else { 1.0 };
            s * o * if t >= 1000 { 4.0 } else { 1.0 }
        })
        .collect();
    (val, test)
}

/// Build `name` with `params` at alpha 0.1 and run it over [`reference_stream`];
/// with `CUQDS_DUMP_REFERENCE=dir` set, the stream and thresholds are written there
/// (one line each, shortest round-trip decimals) for a side-by-side run of the
/// Python reference.
#[cfg(test)]
pub(crate) fn run_reference_stream(name: &str, params: &str) -> Vec<f64> {
    use cuqds_contract::{BuildCtx, PluginSpec};
    let (val, test) = reference_stream();
    let spec = PluginSpec {
        name: name.into(),
        params: serde_yaml::from_str(params).unwrap(),
    };
    let mut c = super::CALIBRATORS
        .build(&spec, &BuildCtx::standalone("calibrator"))
        .unwrap();
    let q = super::suite::run(c.as_mut(), &val, &test);
    if let Ok(dir) = std::env::var("CUQDS_DUMP_REFERENCE") {
        let line = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x:?}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        std::fs::write(
            format!("{dir}/stream.in"),
            format!("{}\n{}\n", line(&val), line(&test)),
        )
        .unwrap();
        let tag = params.replace(|c: char| !c.is_alphanumeric(), "");
        std::fs::write(format!("{dir}/{name}-{tag}.out"), line(&q)).unwrap();
    }
    q
}

/// Bits of two threshold sequences are equal; on failure, the first difference.
#[cfg(test)]
pub(crate) fn assert_same_bits(ours: &[f64], reference: &[f64]) {
    assert_eq!(ours.len(), reference.len());
    if let Some(t) = (0..ours.len()).find(|&t| ours[t].to_bits() != reference[t].to_bits()) {
        panic!("step {t}: ours {} vs reference {}", ours[t], reference[t]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn np_sum_is_pairwise() {
        // 1 + 8 tiny values: sequential summation loses them, the 8 accumulators of
        // numpy keep them together.
        let mut a = vec![1.0];
        a.extend(std::iter::repeat_n(1e-16, 15));
        let seq: f64 = a.iter().sum();
        assert_eq!(seq, 1.0);
        assert!(np_sum(&a) > 1.0);
        assert_eq!(np_sum(&[1.0, 2.0, 3.0]), 6.0);
    }

    #[test]
    fn outliers_are_removed_by_z_score() {
        let mut r: Vec<f64> = (0..100).map(|i| (i % 10) as f64).collect();
        r.push(1000.0);
        r.push(f64::NAN);
        let kept = remove_outliers(&r);
        assert_eq!(kept.len(), 100);
        assert!(remove_outliers(&[2.0; 5]).is_empty(), "std 0: NaN z-scores");
    }

    #[test]
    fn logsumexp_matches_the_direct_formula() {
        let a = [0.1, -3.0, 2.5, 2.5, -0.7, 1.0, 0.0, -10.0];
        let direct = a.iter().map(|x: &f64| x.exp()).sum::<f64>().ln();
        assert!((logsumexp(&a) - direct).abs() < 1e-14);
        let two = logsumexp2(0.3, -1.2, 0.995, 0.005 / 8.0);
        let direct = (0.995 * 0.3f64.exp() + 0.005 / 8.0 * (-1.2f64).exp()).ln();
        assert!((two - direct).abs() < 1e-14);
        assert_eq!(logsumexp(&[f64::NEG_INFINITY; 3]), f64::NEG_INFINITY);
    }
}
