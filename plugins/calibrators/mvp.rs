//! `mvp`: multivalid prediction (Bastani, Gupta, Jung, Noarov, Ramalingam & Roth,
//! "Practical Adversarial Multivalid Conformal Prediction", NeurIPS 2022; SPEC §6
//! "Groups"; issue 19, item 2): online thresholds whose coverage is 1 − alpha
//! conditional on every group at once (groups may overlap: a step in speed bin 2 and
//! sigma bin 4 counts for both), and on every threshold bucket, even against an
//! adversarial stream.
//!
//! Scores are normalised to [0, 1] by a bound B: `bound`, or (null, the default)
//! `bound_factor` × the largest finite validation score (1 if there is none). The
//! threshold lives on the grid of `n_buckets` buckets of [0, 1]; the score threshold is
//! q = B · threshold. Clipping: a threshold never exceeds 1, so q ≤ B is always finite,
//! and a score above B is a miss at every threshold (it is fed as s/B > 1, unclipped,
//! so the learner sees the miss the harness counts). Coverage above
//! 1 − P(s > B) is therefore out of reach: B must be generous, hence the factor.
//!
//! For each group g and bucket i the learner keeps v[g][i] = Σ (alpha − e_t) over the
//! past steps of g played in bucket i, and its count n[g][i]. For the next step, in
//! groups G (the steps' groups plus the group of all steps, the reference's default),
//! it scans the buckets for the first sign change of the soft-max-weighted
//! over-/under-coverage c_i = log Σ_g b exp(eta b v) − log Σ_g b exp(−eta b v)
//! (b = 1/√((n+1) log2²(n+2)) with `normalize_by_counts`, else 1) and randomises
//! between the two buckets in proportion to |c| (the minimax equilibrium of the
//! paper's Algorithm 1). Guarantee (Bastani et al., Theorem 3.2, for bounded scores):
//! for every group g, |coverage on g − (1 − alpha)| = O(√(log(|G| n)/T_g)) on its T_g
//! steps, up to the bucket resolution 1/n; never infinite. O(n_buckets · |G|) per step.
//!
//! State: the validation stream is buffered (the bound needs all of it) and fed
//! through the learner at `start_test`; during validation the threshold is 0 (it is
//! only initialisation, the pipeline discards it).
//!
//! Reference: ProgBelarus/MultiValidPrediction, `src/MultiValidPrediction.py`
//! (`MultiValidPrediction.predict` / `update`; defaults `n_buckets` 50, `eta` 0.5,
//! `r` 1000, `normalize_by_counts` True), transcribed in the test
//! `matches_the_transcription_of_multivalid_prediction_py`. Differences in
//! conventions:
//! * randomness: one uniform u_t per step from ChaCha8 (seeded by the run's seed),
//!   drawn after each update, so the threshold is a pure function of the state; the
//!   reference calls `np.random.random_sample()` inside `predict`, only when it finds a
//!   sign change. The transcription takes the same u_t and matches bit for bit;
//! * `logsumexp(x, b)` is computed as max + ln Σ b exp(x − max), summed in group
//!   order (scipy's classic formula; scipy ≥ 1.15 sums in another order and rounds
//!   differently in the last bits);
//! * the miss e_t = 1{s/B > threshold} (the reference's `score > threshold` on the
//!   normalised score); the harness counts 1{s > B·threshold}, equal up to one rounding;
//! * groups are the cell's groups plus the group of all steps (the reference's groups
//!   are user functions; its default is that one group only); a step therefore always
//!   has a group, and the reference's "no group: threshold 0" never happens.
use cuqds_contract::{defaults, is_miss, Calibrator, GroupStream, Plugin};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::cell::Cell;

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "multivalid prediction (Bastani et al. 2022): coverage conditional on every group, overlapping groups allowed",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("n_buckets", p.n_buckets, 2);
        c.positive("eta", p.eta);
        c.positive("r", p.r);
        c.positive("bound_factor", p.bound_factor);
        if let Some(b) = p.bound {
            c.positive("bound", b);
        }
        c.finish()?;
        Ok(Box::new(Mvp::new(ctx.alpha, &p, ctx.seed)))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Buckets of the normalised threshold in [0, 1] (the reference's 50).
    pub n_buckets: usize,
    /// Learning rate of the exponential weights (the reference's 0.5).
    pub eta: f64,
    /// The reference's nuisance parameter: the lower of two adjacent buckets plays
    /// i/n − 1/(r n).
    pub r: f64,
    /// Normalise the weights by the bucket-group counts (the reference's default).
    pub normalize_by_counts: bool,
    /// The score bound B; null = `bound_factor` × the largest validation score.
    pub bound: Option<f64>,
    /// Multiplies the largest validation score when `bound` is null.
    pub bound_factor: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            n_buckets: 50,
            eta: 0.5,
            r: 1000.0,
            normalize_by_counts: true,
            bound: None,
            bound_factor: 1.5,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Mvp {
    delta: f64,
    n: usize,
    eta: f64,
    r: f64,
    normalize: bool,
    bound: Option<f64>,
    bound_factor: f64,
    /// B: 1 until fitted at `start_test`.
    b: f64,
    /// v[g·n + i], counts and the cached count weights b of group g, bucket i.
    v: Vec<f64>,
    count: Vec<u64>,
    weight: Vec<f64>,
    rng: ChaCha8Rng,
    /// The uniform of the next step's randomisation.
    u: f64,
    /// Validation steps (score, groups) until `start_test`.
    buffer: Option<(Vec<f64>, Vec<Vec<u32>>)>,
    /// The normalised threshold `threshold_in` played, for the `update_in` after it.
    played: Cell<Option<f64>>,
}

/// 1/√((c + 1) log2²(c + 2)), as the reference's `norm_fn`.
fn count_weight(c: u64) -> f64 {
    let l = ((c + 2) as f64).log2();
    1.0 / ((c + 1) as f64 * (l * l)).sqrt()
}

impl Mvp {
    pub fn new(alpha: f64, p: &Params, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6d76_705f_6d76_7000);
        let u = rng.random();
        Self {
            delta: alpha,
            n: p.n_buckets,
            eta: p.eta,
            r: p.r,
            normalize: p.normalize_by_counts,
            bound: p.bound,
            bound_factor: p.bound_factor,
            b: p.bound.unwrap_or(1.0),
            v: Vec::new(),
            count: Vec::new(),
            weight: Vec::new(),
            rng,
            u,
            buffer: Some((Vec::new(), Vec::new())),
            played: Cell::new(None),
        }
    }

    /// (eta·v·b, b) of group g (0 = all steps, the cell's group k is k + 1), bucket i;
    /// a group not seen yet has v = 0, count 0.
    #[inline]
    fn cell(&self, g: usize, i: usize) -> (f64, f64) {
        let k = g * self.n + i;
        let (v, b) = match self.v.get(k) {
            Some(&v) => (v, self.weight[k]),
            None => (0.0, 1.0),
        };
        if self.normalize {
            (self.eta * v * b, b)
        } else {
            (self.eta * v, 1.0)
        }
    }

    /// ln Σ b exp(a) and ln Σ b exp(−a) over the groups, bucket i (max-shifted).
    #[inline]
    fn log_over_under(&self, groups: &[u32], i: usize) -> (f64, f64) {
        let all = std::iter::once(0usize).chain(groups.iter().map(|&g| g as usize + 1));
        let (mut mx, mut mn) = (f64::NEG_INFINITY, f64::INFINITY);
        for g in all.clone() {
            let a = self.cell(g, i).0;
            mx = mx.max(a);
            mn = mn.min(a);
        }
        let (mut so, mut su) = (0.0, 0.0);
        for g in all {
            let (a, b) = self.cell(g, i);
            so += b * (a - mx).exp();
            su += b * (-a + mn).exp();
        }
        (mx + so.ln(), -mn + su.ln())
    }

    /// The reference's `predict`: the normalised threshold in [0, 1].
    fn predict(&self, groups: &[u32]) -> f64 {
        let n = self.n as f64;
        let mut all_c_neg = true;
        let (mut cmp_prev, mut over_prev, mut under_prev) = (0.0f64, 0.0f64, 0.0f64);
        for i in 0..self.n {
            let (over, under) = self.log_over_under(groups, i);
            let cmp = over - under;
            if cmp > 0.0 {
                all_c_neg = false;
            }
            if i != 0 && ((cmp >= 0.0 && cmp_prev <= 0.0) || (cmp <= 0.0 && cmp_prev >= 0.0)) {
                let c_prev = over_prev.exp() - under_prev.exp();
                let c_cur = over.exp() - under.exp();
                let z = c_prev.abs() + c_cur.abs();
                let p_prev = if z == 0.0 { 1.0 } else { c_cur.abs() / z };
                return if self.u <= p_prev {
                    i as f64 / n - 1.0 / (self.r * n)
                } else {
                    i as f64 / n
                };
            }
            cmp_prev = cmp;
            over_prev = over;
            under_prev = under;
        }
        if all_c_neg {
            1.0
        } else {
            0.0
        }
    }

    /// The reference's `update` for a step played at normalised threshold `t`, then
    /// the next step's uniform.
    fn learn(&mut self, t: f64, score: f64, groups: &[u32]) {
        let n = self.n;
        let bucket = ((t * n as f64 + 0.5 / self.r) as usize).min(n - 1);
        let e = is_miss(score / self.b, t) as u8 as f64;
        let top = groups.iter().map(|&g| g as usize + 2).max().unwrap_or(1);
        if self.v.len() < top * n {
            self.v.resize(top * n, 0.0);
            self.count.resize(top * n, 0);
            self.weight.resize(top * n, 1.0);
        }
        let all = std::iter::once(0usize).chain(groups.iter().map(|&g| g as usize + 1));
        for g in all {
            let k = g * n + bucket;
            self.v[k] += self.delta - e;
            self.count[k] += 1;
            self.weight[k] = count_weight(self.count[k]);
        }
        self.u = self.rng.random();
    }

    /// B from the buffered validation scores (or `bound`), then feed them.
    fn replay_validation(&mut self) {
        let Some((scores, groups)) = self.buffer.take() else {
            return;
        };
        self.b = self.bound.unwrap_or_else(|| {
            let max = scores
                .iter()
                .copied()
                .filter(|s| s.is_finite() && *s > 0.0)
                .fold(0.0, f64::max);
            if max > 0.0 {
                self.bound_factor * max
            } else {
                1.0
            }
        });
        for (s, g) in scores.iter().zip(&groups) {
            let t = self.predict(g);
            self.learn(t, *s, g);
        }
    }
}

impl Calibrator for Mvp {
    fn threshold(&self) -> f64 {
        self.threshold_in(&[])
    }
    fn update(&mut self, score: f64) {
        self.update_in(score, &[])
    }
    fn start_test(&mut self) {
        self.replay_validation();
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
    fn threshold_in(&self, groups: &[u32]) -> f64 {
        if self.buffer.is_some() {
            return 0.0;
        }
        let t = self.predict(groups);
        self.played.set(Some(t));
        self.b * t
    }
    fn update_in(&mut self, score: f64, groups: &[u32]) {
        let played = self.played.take();
        if let Some((scores, gs)) = &mut self.buffer {
            scores.push(score);
            gs.push(groups.to_vec());
            return;
        }
        let t = played.unwrap_or_else(|| self.predict(groups));
        self.learn(t, score, groups);
    }
    fn run_grouped(&mut self, scores: &[f64], groups: GroupStream, thresholds: &mut Vec<f64>) {
        cuqds_contract::run_grouped_by_step(self, scores, groups, thresholds)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrators::CALIBRATORS;
    use cuqds_contract::{BuildCtx, PluginSpec};

    /// A line-by-line transcription of `MultiValidPrediction.py` (`predict`, `update`)
    /// with numpy's arrays as vectors; `u` replaces `np.random.random_sample()`.
    struct Reference {
        delta: f64,
        n_buckets: usize,
        eta: f64,
        r: f64,
        normalize_by_counts: bool,
        vvals: Vec<Vec<f64>>,
        bg_counts: Vec<Vec<i64>>,
    }

    fn logsumexp(a: &[f64], b: &[f64]) -> f64 {
        let a_max = a.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let s: f64 = a.iter().zip(b).map(|(a, b)| b * (a - a_max).exp()).sum();
        s.ln() + a_max
    }

    impl Reference {
        fn predict(&self, curr_groups: &[usize], u: f64) -> f64 {
            let mut all_c_neg = true;
            let mut cmps_prev = 0.0f64;
            let mut overcalibr_log_prev = 0.0f64;
            let mut undercalibr_log_prev = 0.0f64;
            for i in 0..self.n_buckets {
                let norm_fn = |x: i64| {
                    let l = ((x + 2) as f64).log2();
                    ((x + 1) as f64 * (l * l)).sqrt()
                };
                let bg_counts_norm: Vec<f64> = curr_groups
                    .iter()
                    .map(|&g| 1.0 / norm_fn(self.bg_counts[i][g]))
                    .collect();
                let mut a: Vec<f64> = curr_groups
                    .iter()
                    .map(|&g| self.eta * self.vvals[i][g])
                    .collect();
                let ones = vec![1.0; a.len()];
                let b = if self.normalize_by_counts {
                    a.iter_mut().zip(&bg_counts_norm).for_each(|(a, b)| *a *= b);
                    &bg_counts_norm
                } else {
                    &ones
                };
                let mx = a.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let mn = a.iter().copied().fold(f64::INFINITY, f64::min);
                let up: Vec<f64> = a.iter().map(|a| a - mx).collect();
                let down: Vec<f64> = a.iter().map(|a| -a + mn).collect();
                let overcalibr_log_curr = mx + logsumexp(&up, b);
                let undercalibr_log_curr = -mn + logsumexp(&down, b);
                let cmps_curr = overcalibr_log_curr - undercalibr_log_curr;
                if cmps_curr > 0.0 {
                    all_c_neg = false;
                }
                if i != 0
                    && ((cmps_curr >= 0.0 && cmps_prev <= 0.0)
                        || (cmps_curr <= 0.0 && cmps_prev >= 0.0))
                {
                    let cvalue_prev = overcalibr_log_prev.exp() - undercalibr_log_prev.exp();
                    let cvalue_curr = overcalibr_log_curr.exp() - undercalibr_log_curr.exp();
                    let z = cvalue_prev.abs() + cvalue_curr.abs();
                    let prob_prev = if z == 0.0 { 1.0 } else { cvalue_curr.abs() / z };
                    let n = self.n_buckets as f64;
                    return if u <= prob_prev {
                        (1.0 * i as f64) / n - 1.0 / (self.r * n)
                    } else {
                        1.0 * i as f64 / n
                    };
                }
                cmps_prev = cmps_curr;
                overcalibr_log_prev = overcalibr_log_curr;
                undercalibr_log_prev = undercalibr_log_curr;
            }
            if all_c_neg {
                1.0
            } else {
                0.0
            }
        }

        fn update(&mut self, curr_groups: &[usize], threshold: f64, score: f64) {
            let n = self.n_buckets;
            let bucket = ((threshold * n as f64 + 0.5 / self.r) as i64).min(n as i64 - 1) as usize;
            let err_ind = (score > threshold) as i64;
            for &g in curr_groups {
                self.vvals[bucket][g] += self.delta - err_ind as f64;
                self.bg_counts[bucket][g] += 1;
            }
        }
    }

    /// Scores whose scale depends on two overlapping groupings (3 and 2 groups), with
    /// a twofold jump halfway through the test stream.
    fn stream(n: usize, seed: u64, jump: bool) -> (Vec<f64>, Vec<u32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut ids = Vec::new();
        let scores = (0..n)
            .map(|t| {
                let (a, b) = (rng.random_range(0..3u32), rng.random_range(0..2u32));
                ids.extend([a, 3 + b]);
                let u: f64 = rng.random();
                let scale = (1.0 + a as f64) * (1.0 + 0.5 * b as f64);
                let scale = if jump && t > n / 2 {
                    2.0 * scale
                } else {
                    scale
                };
                -(1.0 - u).ln() * scale
            })
            .collect();
        (scores, ids)
    }

    fn build(yaml: &str, seed: u64) -> Result<Box<dyn Calibrator>, cuqds_contract::Problems> {
        let ctx = BuildCtx {
            seed,
            ..BuildCtx::standalone("calibrator")
        };
        let spec = PluginSpec {
            name: "mvp".into(),
            params: serde_yaml::from_str(yaml).unwrap(),
        };
        CALIBRATORS.build(&spec, &ctx)
    }

    #[test]
    fn matches_the_transcription_of_multivalid_prediction_py() {
        for (yaml, normalize) in [
            ("null", true),
            ("{normalize_by_counts: false, n_buckets: 40}", false),
        ] {
            let p: Params =
                cuqds_contract::params::parse_params(&serde_yaml::from_str(yaml).unwrap(), "p")
                    .unwrap();
            let (val, val_ids) = stream(400, 3, false);
            let (test, test_ids) = stream(3000, 4, true);
            let mut ours = build(yaml, 11).unwrap();
            let mut q = Vec::new();
            ours.run_grouped(&val, GroupStream::new(&val_ids, 2), &mut q);
            ours.start_test();
            q.clear();
            ours.run_grouped(&test, GroupStream::new(&test_ids, 2), &mut q);

            let bound = 1.5 * val.iter().copied().fold(0.0, f64::max);
            let mut rng = ChaCha8Rng::seed_from_u64(11 ^ 0x6d76_705f_6d76_7000);
            let mut u: f64 = rng.random();
            let mut r = Reference {
                delta: 0.1,
                n_buckets: p.n_buckets,
                eta: 0.5,
                r: 1000.0,
                normalize_by_counts: normalize,
                vvals: vec![vec![0.0; 6]; p.n_buckets],
                bg_counts: vec![vec![0; 6]; p.n_buckets],
            };
            let mut want = Vec::new();
            let all = val
                .iter()
                .zip(val_ids.chunks(2))
                .chain(test.iter().zip(test_ids.chunks(2)));
            for (k, (&s, ids)) in all.enumerate() {
                let curr_groups = [0, ids[0] as usize + 1, ids[1] as usize + 1];
                let threshold = r.predict(&curr_groups, u);
                r.update(&curr_groups, threshold, s / bound);
                u = rng.random();
                if k >= val.len() {
                    want.push(bound * threshold);
                }
            }
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&q), bits(&want), "{yaml}");
            // The stream moves the threshold across many buckets.
            let distinct: std::collections::BTreeSet<u64> = bits(&q).into_iter().collect();
            assert!(distinct.len() > 20, "{yaml}: {} thresholds", distinct.len());
        }
    }

    #[test]
    fn bad_parameters_name_the_key() {
        for (yaml, key) in [
            ("{bound: 0}", "calibrator.params.bound"),
            ("{bound: -1.5}", "calibrator.params.bound"),
            ("{n_buckets: 1}", "calibrator.params.n_buckets"),
            ("{eta: 0}", "calibrator.params.eta"),
            ("{bound_factor: -1}", "calibrator.params.bound_factor"),
        ] {
            let e = build(yaml, 0).err().unwrap().to_string();
            assert!(e.contains(key), "{yaml}: {e}");
        }
    }

    /// Never infinite: a score far above the bound is a miss, the threshold stays ≤ B.
    #[test]
    fn thresholds_stay_within_the_bound() {
        let mut c = build("{bound: 2.0}", 0).unwrap();
        c.run(&[1.0; 10], &mut Vec::new());
        c.start_test();
        let mut q = Vec::new();
        c.run(&[1e9; 500], &mut q);
        assert!(q.iter().all(|q| q.is_finite() && *q <= 2.0));
        assert_eq!(*q.last().unwrap(), 2.0);
    }
}
