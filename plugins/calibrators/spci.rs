//! `spci`: Sequential Predictive Conformal Inference (Xu & Xie, ICML 2023), the
//! paper's SPCI baseline as a calibrator (SPEC §5).
//!
//! At every test step a quantile random forest (Meinshausen 2006) is fitted on the
//! most recent `window` scores: each example's features are the `lags` scores before
//! it, its target the score itself. The forest predicts the conditional distribution of
//! the next score from the last `lags` scores; for beta in linspace(0, alpha, `betas`)
//! it takes the quantiles Q(beta) and Q(1 − alpha + beta) and keeps the narrowest pair.
//! Our intervals are one-sided in the score (covered iff s ≤ q), so the threshold is
//! that pair's upper quantile Q(1 − alpha + beta*); the lower one only selects beta*.
//!
//! Cost per step is independent of the stream length: O(window · log window) for one
//! sort that orders every feature, shared by all trees (bootstrap counts act as
//! weights), then O(trees · depth · lags · window): each level of a tree reads every
//! in-bag example once per feature, since a node's members are kept as a segment of
//! each feature order and split by a stable partition. Each step's bootstrap draws come
//! from an RNG seeded by (seed, step), so the result does not depend on how the stream
//! was fed (whole-stream `run` or single `update`s) and clones continue identically.
//! Before the test stream starts the threshold is +inf: the validation pass only fills
//! the score window.
use cuqds_contract::{defaults, Calibrator, Plugin};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "SPCI (Xu & Xie 2023): quantile random forest on a sliding window of past scores",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("trees", p.trees, 1);
        c.at_least("depth", p.depth, 1);
        c.require("depth", p.depth <= 8, "an integer <= 8", p.depth);
        c.at_least("lags", p.lags, 1);
        c.at_least("betas", p.betas, 1);
        c.require(
            "window",
            p.window > p.lags + 1,
            "an integer > lags + 1",
            p.window,
        );
        c.finish()?;
        Ok(Box::new(Spci::new(p, ctx.alpha, ctx.seed)))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Past scores the forest is trained on at each step.
    pub window: usize,
    /// Features per example: the scores just before it.
    pub lags: usize,
    pub trees: usize,
    pub depth: usize,
    /// Points of the beta grid linspace(0, alpha, betas).
    pub betas: usize,
    /// Minimum examples in a leaf.
    pub min_leaf: usize,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            window: 300,
            lags: 10,
            trees: 10,
            depth: 2,
            betas: 5,
            min_leaf: 1,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Spci {
    p: Params,
    alpha: f64,
    seed: u64,
    /// The last `window + lags` scores.
    recent: VecDeque<f64>,
    q: f64,
    testing: bool,
    step: u64,
}

impl Spci {
    pub fn new(p: Params, alpha: f64, seed: u64) -> Self {
        Self {
            recent: VecDeque::with_capacity(p.window + p.lags + 1),
            p,
            alpha,
            seed,
            q: f64::INFINITY,
            testing: false,
            step: 0,
        }
    }

    fn refit(&mut self) {
        let s: Vec<f64> = self.recent.iter().copied().collect();
        self.q = predict_threshold(&self.p, self.alpha, &s, self.seed, self.step);
    }
}

/// One fitted tree: internal nodes in heap order (children of k: 2k+1, 2k+2).
struct Node {
    feature: usize,
    threshold: f64,
    leaf: bool,
}

/// The SPCI threshold for the next score given the recent scores `s` (oldest first).
pub fn predict_threshold(p: &Params, alpha: f64, s: &[f64], seed: u64, step: u64) -> f64 {
    let lags = p.lags;
    if s.len() < lags + 2 {
        return f64::INFINITY;
    }
    let n = s.len() - lags; // examples: target s[i + lags], features s[i..i + lags]
    let feat = |i: usize, f: usize| s[i + f];
    let target = |i: usize| s[i + lags];
    let query: Vec<f64> = s[s.len() - lags..].to_vec();
    // Each feature's order of the examples, shared by all trees (bootstrap counts act
    // as weights). Feature f of example i is s[i + f], so every feature is a window of
    // the one series: one stable sort of `s` gives all of them, each the sorted
    // positions j in [f, f + n) mapped to i = j − f. Ties keep ascending i, as a
    // stable sort of each feature on its own would.
    let by_value: Vec<usize> = {
        let mut o: Vec<usize> = (0..s.len()).collect();
        o.sort_by(|&a, &b| s[a].total_cmp(&s[b]));
        o
    };
    let order: Vec<Vec<usize>> = (0..lags)
        .map(|f| {
            by_value
                .iter()
                .filter(|&&j| j >= f && j < f + n)
                .map(|&j| j - f)
                .collect()
        })
        .collect();
    let mut rng =
        rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let mut scratch = Scratch::new(lags, n);
    // Weighted conditional distribution of the next score: (target, weight).
    let mut dist: Vec<(f64, f64)> = Vec::new();
    for _ in 0..p.trees {
        let mut counts = vec![0u32; n];
        for _ in 0..n {
            counts[rng.random_range(0..n)] += 1;
        }
        let leaf = grow_tree(p, &order, &counts, &feat, &target, &query, &mut scratch);
        // The leaf's members in ascending example index.
        let members = &scratch.lists[lags][leaf];
        let total: u32 = members.iter().map(|&i| counts[i]).sum();
        if total == 0 {
            continue;
        }
        for &i in members {
            dist.push((target(i), counts[i] as f64 / total as f64));
        }
    }
    if dist.is_empty() {
        return f64::INFINITY;
    }
    narrowest_upper(&mut dist, alpha, p.betas)
}

/// The buffers of one step's trees, reused from tree to tree.
///
/// `lists[f]` for f < lags holds the examples in feature f's order, `lists[lags]` in
/// ascending index; in each, every node's members are one contiguous segment (the same
/// offsets in every list). Splitting a node partitions its segment stably, so a node's
/// members in an order are its parent's in that order, filtered — exactly what
/// filtering the whole order by node membership gives, without reading the examples
/// of the other nodes.
struct Scratch {
    lists: Vec<Vec<usize>>,
    tmp: Vec<usize>,
    left: Vec<bool>,
    /// Per split position: the left side's weight, sum, sum of squares, and the
    /// split's sum of squared errors.
    lw: Vec<f64>,
    ls: Vec<f64>,
    lq: Vec<f64>,
    sse: Vec<f64>,
}

impl Scratch {
    fn new(lags: usize, n: usize) -> Self {
        Self {
            lists: vec![vec![0; n]; lags + 1],
            tmp: vec![0; n],
            left: vec![false; n],
            lw: vec![0.0; n],
            ls: vec![0.0; n],
            lq: vec![0.0; n],
            sse: vec![0.0; n],
        }
    }
}

/// Writes the in-bag examples of `src` (in its order) to the front of `dst`, without
/// a branch (membership is a coin flip per example); returns how many.
fn in_bag(src: impl Iterator<Item = usize>, counts: &[u32], dst: &mut [usize]) -> usize {
    let mut m = 0;
    for i in src {
        dst[m] = i;
        m += usize::from(counts[i] > 0);
    }
    m
}

/// Stable partition of `seg` by `left`, in place (`tmp` holds the right side); returns
/// the size of the left side. Branch-free: each element is written to both sides and
/// only the side it belongs to advances (a left write at `l` ≤ the read position
/// never clobbers an element not yet read).
fn partition(seg: &mut [usize], left: &[bool], tmp: &mut [usize]) -> usize {
    let (mut l, mut r) = (0, 0);
    for j in 0..seg.len() {
        let i = seg[j];
        let go = usize::from(left[i]);
        seg[l] = i;
        tmp[r] = i;
        l += go;
        r += 1 - go;
    }
    seg[l..].copy_from_slice(&tmp[..r]);
    l
}

/// One tree of the quantile forest on the bootstrap `counts`: the query's leaf, as the
/// range of its members in `scratch.lists[lags]` (ascending example index).
fn grow_tree(
    p: &Params,
    order: &[Vec<usize>],
    counts: &[u32],
    feat: &impl Fn(usize, usize) -> f64,
    target: &impl Fn(usize) -> f64,
    query: &[f64],
    scratch: &mut Scratch,
) -> std::ops::Range<usize> {
    let lags = order.len();
    let n = counts.len();
    let nodes = (1usize << (p.depth + 1)) - 1;
    let inner = nodes >> 1;
    let (by_feature, by_index) = scratch.lists.split_at_mut(lags);
    for (ord, list) in order.iter().zip(by_feature) {
        in_bag(ord.iter().copied(), counts, list);
    }
    // Every list holds the same in-bag examples, so one count serves all.
    let m = in_bag(0..n, counts, &mut by_index[0]);
    let mut seg = vec![0..0; nodes];
    seg[0] = 0..m;
    let mut tree: Vec<Node> = (0..nodes)
        .map(|_| Node {
            feature: 0,
            threshold: 0.0,
            leaf: true,
        })
        .collect();
    for k in 0..inner {
        if k > 0 && tree[(k - 1) / 2].leaf {
            continue;
        }
        let range = seg[k].clone();
        let Some((f, thr)) = best_split(scratch, range.clone(), counts, feat, target, p.min_leaf)
        else {
            continue;
        };
        tree[k] = Node {
            feature: f,
            threshold: thr,
            leaf: false,
        };
        let Scratch {
            lists, tmp, left, ..
        } = scratch;
        for &i in &lists[lags][range.clone()] {
            left[i] = feat(i, f) <= thr;
        }
        // The children's feature orders only where they are split in turn; every
        // node's members in index order (the query's leaf reads them).
        let first = if 2 * k + 1 < inner { 0 } else { lags };
        let mut size = 0;
        for list in &mut lists[first..] {
            size = partition(&mut list[range.clone()], left, tmp);
        }
        seg[2 * k + 1] = range.start..range.start + size;
        seg[2 * k + 2] = range.start + size..range.end;
    }
    // The query's leaf.
    let mut k = 0;
    while k < nodes && !tree[k].leaf {
        k = if query[tree[k].feature] <= tree[k].threshold {
            2 * k + 1
        } else {
            2 * k + 2
        };
    }
    seg[k].clone()
}

/// The upper end of the narrowest interval `[F⁻¹(beta), F⁻¹(1 − alpha + beta)]` of the
/// weighted distribution `dist` (target, weight) over `betas` values of beta in
/// `[0, alpha]`.
fn narrowest_upper(dist: &mut [(f64, f64)], alpha: f64, betas: usize) -> f64 {
    dist.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = dist.iter().map(|d| d.1).sum();
    let quantile = |level: f64| {
        let goal = level * total;
        let mut acc = 0.0;
        for &(v, w) in dist.iter() {
            acc += w;
            if acc >= goal - 1e-12 * total {
                return v;
            }
        }
        dist[dist.len() - 1].0
    };
    let mut best = (f64::INFINITY, f64::INFINITY);
    for b in 0..betas {
        let beta = if betas == 1 {
            0.0
        } else {
            alpha * b as f64 / (betas - 1) as f64
        };
        let (lo, hi) = (quantile(beta), quantile(1.0 - alpha + beta));
        if hi - lo < best.0 {
            best = (hi - lo, hi);
        }
    }
    best.1
}

/// The variance-reducing split over all features of the node whose members are
/// `range` of `scratch.lists`, if any improves it.
fn best_split(
    scratch: &mut Scratch,
    range: std::ops::Range<usize>,
    counts: &[u32],
    feat: &impl Fn(usize, usize) -> f64,
    target: &impl Fn(usize) -> f64,
    min_leaf: usize,
) -> Option<(usize, f64)> {
    let Scratch {
        lists,
        lw,
        ls,
        lq,
        sse,
        ..
    } = scratch;
    let lags = lists.len() - 1;
    let (mut w_all, mut s_all, mut q_all) = (0.0, 0.0, 0.0);
    // In ascending example index, the order the sums were defined in.
    for &i in &lists[lags][range.clone()] {
        let (w, y) = (counts[i] as f64, target(i));
        w_all += w;
        s_all += w * y;
        q_all += w * y * y;
    }
    if w_all < 2.0 * min_leaf as f64 {
        return None;
    }
    let parent = q_all - s_all * s_all / w_all;
    let bar = parent - 1e-12 * parent.abs();
    let mut best: Option<(f64, usize, f64)> = None;
    // Per split position p (between the p-th and (p+1)-th member): the left side's
    // weight, sum and sum of squares, and its sum of squared errors. The sums are a
    // running total (one chain); the errors, two divisions each, are computed in a
    // separate loop without dependences, which the compiler turns into vector
    // divisions — the same IEEE operations in the same order per position, so the same
    // bits as computing each in the running loop.
    for (f, list) in lists[..lags].iter().enumerate() {
        // The node's members in feature order.
        let members = &list[range.clone()];
        if members.len() < 2 {
            continue;
        }
        let splits = members.len() - 1;
        let (mut w, mut s, mut q) = (0.0, 0.0, 0.0);
        for (p, &i) in members[..splits].iter().enumerate() {
            let (c, y) = (counts[i] as f64, target(i));
            w += c;
            s += c * y;
            q += c * y * y;
            (lw[p], ls[p], lq[p]) = (w, s, q);
        }
        for (((e, &w), &s), &q) in sse[..splits]
            .iter_mut()
            .zip(&lw[..splits])
            .zip(&ls[..splits])
            .zip(&lq[..splits])
        {
            let (wr, sr, qr) = (w_all - w, s_all - s, q_all - q);
            *e = (q - s * s / w) + (qr - sr * sr / wr);
        }
        for p in 0..splits {
            let (a, b) = (feat(members[p], f), feat(members[p + 1], f));
            let w = lw[p];
            if a == b || w < min_leaf as f64 || w_all - w < min_leaf as f64 {
                continue;
            }
            let e = sse[p];
            if e < bar && best.is_none_or(|b| e < b.0) {
                best = Some((e, f, 0.5 * (a + b)));
            }
        }
    }
    best.map(|(_, f, t)| (f, t))
}

impl Calibrator for Spci {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn update(&mut self, score: f64) {
        self.recent.push_back(score);
        while self.recent.len() > self.p.window + self.p.lags {
            self.recent.pop_front();
        }
        if self.testing {
            self.step += 1;
            self.refit();
        }
    }
    fn start_test(&mut self) {
        self.testing = true;
        self.refit();
    }
    /// The threshold before each step is a pure function of the scores before it (and
    /// of the step index, which seeds the bootstrap), not of earlier thresholds, so
    /// the test stream is computed in parallel with results identical to `update`.
    fn run(&mut self, scores: &[f64], thresholds: &mut Vec<f64>) {
        use rayon::prelude::*;
        if !self.testing || scores.is_empty() {
            for &s in scores {
                thresholds.push(self.q);
                self.update(s);
            }
            return;
        }
        let keep = self.p.window + self.p.lags;
        let base = self.recent.len();
        let hist: Vec<f64> = self
            .recent
            .iter()
            .copied()
            .chain(scores.iter().copied())
            .collect();
        let (p, alpha, seed, step0) = (&self.p, self.alpha, self.seed, self.step);
        thresholds.push(self.q);
        let rest: Vec<f64> = (1..=scores.len())
            .into_par_iter()
            .map(|k| {
                let end = base + k;
                predict_threshold(
                    p,
                    alpha,
                    &hist[end.saturating_sub(keep)..end],
                    seed,
                    step0 + k as u64,
                )
            })
            .collect();
        self.q = rest[rest.len() - 1];
        thresholds.extend_from_slice(&rest[..rest.len() - 1]);
        self.step += scores.len() as u64;
        self.recent = hist[hist.len().saturating_sub(keep)..]
            .iter()
            .copied()
            .collect();
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threshold_tracks_the_scale_of_recent_scores() {
        let p = Params::default();
        let lo: Vec<f64> = (0..310).map(|i| ((i * 37) % 100) as f64 / 100.0).collect();
        // Scaling by a power of two is exact, so every split decision is the same.
        let hi: Vec<f64> = lo.iter().map(|v| v * 8.0).collect();
        let (a, b) = (
            predict_threshold(&p, 0.1, &lo, 1, 0),
            predict_threshold(&p, 0.1, &hi, 1, 0),
        );
        assert!(a > 0.5 && a <= 0.99, "{a}");
        assert_eq!(b, 8.0 * a, "scale equivariant");
    }

    #[test]
    fn long_run_coverage_on_iid_scores() {
        let mut c = Spci::new(Params::default(), 0.1, 3);
        let mut x = 12345u64;
        let mut next = || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            -(1.0 - (x >> 11) as f64 / (1u64 << 53) as f64).ln()
        };
        for _ in 0..300 {
            c.update(next());
        }
        c.start_test();
        let mut miss = 0;
        for _ in 0..3000 {
            let s = next();
            miss += cuqds_contract::is_miss(s, c.threshold()) as usize;
            c.update(s);
        }
        let rate = miss as f64 / 3000.0;
        assert!((0.04..0.16).contains(&rate), "miss rate {rate}");
    }

    /// The thresholds of three parameter sets over every window of a stream with
    /// ties, infinities, NaN, zeros, negatives and a constant tail, pinned by a hash
    /// of their bits. The value was computed by the version that sorted each feature
    /// on its own and filtered members with a branch (5ff5450, before the speed-up).
    /// The stream uses only +, × and /, exact in IEEE arithmetic on every CPU; moving
    /// one split threshold (the midpoint rule) makes the test fail.
    #[test]
    fn thresholds_are_pinned_bit_for_bit() {
        let mut x = 99u64;
        let mut s: Vec<f64> = (0..1500)
            .map(|i| {
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let u = (x >> 11) as f64 / (1u64 << 53) as f64;
                // Heavy-tailed without libm (whose last bit may differ between CPUs).
                let v = u / (1.0 - 0.999 * u) * if i > 700 { 3.0 } else { 1.0 };
                if i % 41 == 3 {
                    [f64::INFINITY, f64::NAN, 0.0, -2.0, 1e300, 0.5][i % 6]
                } else if i % 13 == 0 {
                    1.0
                } else {
                    v
                }
            })
            .collect();
        s.extend((0..200).map(|i| (i % 3) as f64));
        let params = [
            Params::default(),
            Params {
                window: 60,
                lags: 5,
                ..Params::default()
            },
            Params {
                depth: 4,
                min_leaf: 3,
                trees: 3,
                betas: 1,
                ..Params::default()
            },
        ];
        // FNV-1a over the thresholds' bits, in order.
        let mut hash = 0xcbf2_9ce4_8422_2325u64;
        let mut count = 0;
        for p in &params {
            for end in (p.lags + 1)..s.len() {
                let lo = end.saturating_sub(p.window + p.lags);
                let q = predict_threshold(p, 0.1, &s[lo..end], 7, end as u64);
                hash = (hash ^ q.to_bits()).wrapping_mul(0x0000_0100_0000_01b3);
                count += 1;
            }
        }
        assert_eq!(count, 5072);
        assert_eq!(hash, 0xa20e_a359_7aaa_6ce0, "{hash:#x}");
    }
}
