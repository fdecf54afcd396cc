//! Shared building blocks of the calibrators (not a plugin): an order-statistics
//! multiset with O(log n) search / k-th smallest / rank queries, the trailing-window
//! score store built on it, and the conformal threshold of a miscoverage level.
//!
//! The multiset is a list of sorted blocks (at most `2 · BLOCK` keys each, split when
//! full) with a Fenwick tree over the block sizes, as in Python's `sortedcontainers`:
//! a key is located by binary search over the block maxima and inside its block
//! (O(log n)), the Fenwick tree turns ranks into (block, offset) pairs and back
//! (O(log(n / BLOCK))), and an insert or removal moves at most 2 · BLOCK contiguous
//! keys (a bounded memmove, cache-friendly, unlike a pointer tree whose depth of
//! cache misses dominated at 10^6 keys). The tree is rebuilt only when a block splits
//! or empties, O(n / BLOCK) every ≥ BLOCK updates. Keys compare with `f64::total_cmp`;
//! callers pass scores through [`sanitize`] first, so NaN never enters (it would sort
//! after +inf and could come back out as a NaN threshold).
use super::split_cp::conformal_rank;
use std::collections::VecDeque;

const BLOCK: usize = 512;

/// A multiset of f64 with order statistics.
#[derive(Debug, Clone, Default)]
pub struct OrderStats {
    blocks: Vec<Vec<f64>>,
    /// Largest key of each block (blocks are never empty).
    maxes: Vec<f64>,
    /// Fenwick tree over block sizes (1-based internally).
    fenwick: Vec<usize>,
    len: usize,
}

impl OrderStats {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn rebuild(&mut self) {
        let m = self.blocks.len();
        self.fenwick = vec![0; m + 1];
        for i in 0..m {
            let j = i + 1;
            self.fenwick[j] += self.blocks[i].len();
            let parent = j + (j & j.wrapping_neg());
            if parent <= m {
                self.fenwick[parent] += self.fenwick[j];
            }
        }
    }

    fn fenwick_add(&mut self, block: usize, delta: isize) {
        let mut j = block + 1;
        while j < self.fenwick.len() {
            self.fenwick[j] = (self.fenwick[j] as isize + delta) as usize;
            j += j & j.wrapping_neg();
        }
    }

    /// Number of keys in blocks 0..block.
    fn prefix(&self, block: usize) -> usize {
        let mut j = block;
        let mut s = 0;
        while j > 0 {
            s += self.fenwick[j];
            j &= j - 1;
        }
        s
    }

    /// The first block whose maximum is >= key (the last block if none).
    #[inline]
    fn block_of(&self, key: f64) -> usize {
        let b = self.maxes.partition_point(|m| m.total_cmp(&key).is_lt());
        b.min(self.blocks.len().saturating_sub(1))
    }

    pub fn insert(&mut self, key: f64) {
        self.len += 1;
        if self.blocks.is_empty() {
            self.blocks.push(vec![key]);
            self.maxes.push(key);
            self.rebuild();
            return;
        }
        let b = self.block_of(key);
        let blk = &mut self.blocks[b];
        let at = blk.partition_point(|x| x.total_cmp(&key).is_lt());
        blk.insert(at, key);
        if at + 1 == blk.len() {
            self.maxes[b] = key;
        }
        if blk.len() > 2 * BLOCK {
            let tail = blk.split_off(BLOCK);
            self.maxes[b] = blk[BLOCK - 1];
            self.maxes.insert(b + 1, tail[tail.len() - 1]);
            self.blocks.insert(b + 1, tail);
            self.rebuild();
        } else {
            self.fenwick_add(b, 1);
        }
    }

    /// Remove one occurrence of `key` (compared with `total_cmp`); false if absent.
    pub fn remove(&mut self, key: f64) -> bool {
        if self.blocks.is_empty() {
            return false;
        }
        // Every key of the blocks before `b` is < key, and the first key >= key in
        // block `b` is the only candidate.
        let b = self.block_of(key);
        let blk = &mut self.blocks[b];
        let at = blk.partition_point(|x| x.total_cmp(&key).is_lt());
        if at == blk.len() || blk[at].total_cmp(&key).is_ne() {
            return false;
        }
        blk.remove(at);
        self.len -= 1;
        if blk.is_empty() {
            self.blocks.remove(b);
            self.maxes.remove(b);
            self.rebuild();
        } else {
            if at == blk.len() {
                self.maxes[b] = blk[at - 1];
            }
            self.fenwick_add(b, -1);
        }
        true
    }

    /// The `rank`-th smallest (1-based); None when rank is 0 or exceeds the length.
    pub fn kth(&self, rank: usize) -> Option<f64> {
        if rank == 0 || rank > self.len {
            return None;
        }
        // Fenwick descent: the block holding the rank-th key and the offset in it.
        let m = self.blocks.len();
        let mut pos = 0;
        let mut rem = rank;
        let mut step = m.next_power_of_two();
        while step > 0 {
            let next = pos + step;
            if next <= m && self.fenwick[next] < rem {
                pos = next;
                rem -= self.fenwick[next];
            }
            step >>= 1;
        }
        Some(self.blocks[pos][rem - 1])
    }

    /// How many stored keys are strictly smaller than `key`.
    pub fn count_less(&self, key: f64) -> usize {
        if self.blocks.is_empty() {
            return 0;
        }
        let b = self.maxes.partition_point(|m| m.total_cmp(&key).is_lt());
        if b == self.blocks.len() {
            return self.len;
        }
        self.prefix(b) + self.blocks[b].partition_point(|x| x.total_cmp(&key).is_lt())
    }
}

/// NaN scores count as misses (see `is_miss`); stored as +inf so that no quantile of
/// the stored scores can be NaN.
#[inline]
pub fn sanitize(score: f64) -> f64 {
    if score.is_nan() {
        f64::INFINITY
    } else {
        score
    }
}

/// Past scores: all of them (`window = None`) or the trailing `window`, in an
/// [`OrderStats`] so that every query is O(log n).
#[derive(Debug, Clone)]
pub struct ScoreStore {
    window: Option<usize>,
    recent: VecDeque<f64>,
    set: OrderStats,
    /// Largest finite score ever stored (for ACI's `clipped` option).
    max_finite: f64,
}

impl ScoreStore {
    pub fn new(window: Option<usize>) -> Self {
        Self {
            window,
            recent: VecDeque::with_capacity(window.unwrap_or(0)),
            set: OrderStats::new(),
            max_finite: f64::NEG_INFINITY,
        }
    }

    pub fn len(&self) -> usize {
        self.set.len()
    }

    pub fn is_empty(&self) -> bool {
        self.set.is_empty()
    }

    pub fn push(&mut self, score: f64) {
        let s = sanitize(score);
        if s.is_finite() && s > self.max_finite {
            self.max_finite = s;
        }
        self.set.insert(s);
        if let Some(w) = self.window {
            self.recent.push_back(s);
            if self.recent.len() > w {
                let old = self.recent.pop_front().expect("non-empty window");
                let removed = self.set.remove(old);
                debug_assert!(removed);
            }
        }
    }

    /// The largest finite score ever pushed, if any.
    pub fn max_finite(&self) -> Option<f64> {
        self.max_finite.is_finite().then_some(self.max_finite)
    }

    /// The conformal (1 − a) quantile of the stored scores: the
    /// ceil((n + 1)(1 − a))-th smallest; +inf when a <= 0 or that rank exceeds n,
    /// −inf (an empty interval) when a >= 1.
    pub fn conformal_quantile(&self, a: f64) -> f64 {
        if a >= 1.0 {
            return f64::NEG_INFINITY;
        }
        if a <= 0.0 || a.is_nan() {
            return f64::INFINITY;
        }
        self.set
            .kth(conformal_rank(self.len(), a))
            .unwrap_or(f64::INFINITY)
    }

    /// The "higher" empirical (1 − a) quantile of the stored scores, as the ACI
    /// reference code computes it (`np.quantile(window, 1 − clip(a, 0, 1),
    /// method="higher")`, guarded by `a <= 1/(seen + 1)` → +inf): +inf when
    /// a <= 1/(seen + 1), where `seen` counts every score pushed (not only those in the
    /// window, as in the reference); otherwise the (⌈(n − 1)(1 − min(a, 1))⌉ + 1)-th
    /// smallest of the n stored scores — numpy's 0-based index ⌈(n − 1) p⌉, with the
    /// same floating-point product, so it picks the same order statistic. a >= 1 gives
    /// the smallest stored score (not an empty interval); no stored score (only possible
    /// when seen = 0, hence a > 1) gives −inf.
    pub fn higher_quantile(&self, a: f64, seen: usize) -> f64 {
        if a.is_nan() || a <= 1.0 / (seen as f64 + 1.0) {
            return f64::INFINITY;
        }
        let n = self.len();
        if n == 0 {
            return f64::NEG_INFINITY;
        }
        let p = 1.0 - a.min(1.0);
        let index = (((n - 1) as f64) * p).ceil() as usize;
        self.set.kth(index.min(n - 1) + 1).unwrap_or(f64::INFINITY)
    }

    /// Whether `score` would be covered by [`Self::conformal_quantile`]`(a)`, without
    /// computing it: s <= X_(k) iff fewer than k stored scores are below s.
    pub fn covered_at(&self, a: f64, less: usize) -> bool {
        if a >= 1.0 {
            return false;
        }
        if a <= 0.0 || a.is_nan() {
            return true;
        }
        let k = conformal_rank(self.len(), a);
        k > self.len() || less < k
    }

    pub fn count_less(&self, score: f64) -> usize {
        self.set.count_less(sanitize(score))
    }

    /// numpy's `quantile(scores, clip(p, 0, 1), method="inverted_cdf")` of the stored
    /// scores, 0 when there are none (salesforce/online_conformal's `utils.quantile`):
    /// the order statistic at 0-based index ⌈n p − 1⌉ (≥ 0), with numpy's product.
    pub fn inverted_cdf(&self, p: f64) -> f64 {
        let n = self.len();
        if n == 0 {
            return 0.0;
        }
        let p = if p.is_nan() { p } else { p.clamp(0.0, 1.0) };
        let index = n as f64 * p - 1.0;
        let previous = index.floor();
        let i = if index - previous == 0.0 {
            previous
        } else {
            previous + 1.0
        };
        let i = if i < 0.0 { 0 } else { (i as usize).min(n - 1) };
        self.set.kth(i + 1).unwrap_or(f64::INFINITY)
    }
}

/// min and max of the finite scores in a trailing window (the step size of the
/// quantile tracker and of PID), O(1) amortised per step with the van Herk /
/// Gil–Werman block decomposition: the window is the suffix of the previous block of
/// `window` steps (suffix extrema computed once when that block completes) plus the
/// prefix of the current block (running extrema). Unlike monotone deques, it has no
/// data-dependent loops. Infinite or NaN scores take part in no range (an infinite
/// step size would turn the threshold into inf − inf = NaN).
#[derive(Debug, Clone)]
pub struct WindowRange {
    window: usize,
    /// Finite scores of the current block (non-finite ones as the neutral ±inf).
    cur_hi: Vec<f64>,
    cur_lo: Vec<f64>,
    cur_max: f64,
    cur_min: f64,
    /// Suffix extrema of the previous, complete block (empty before the first).
    suf_max: Vec<f64>,
    suf_min: Vec<f64>,
}

impl WindowRange {
    pub fn new(window: usize) -> Self {
        let w = window.max(1);
        Self {
            window: w,
            cur_hi: Vec::with_capacity(w),
            cur_lo: Vec::with_capacity(w),
            cur_max: f64::NEG_INFINITY,
            cur_min: f64::INFINITY,
            suf_max: Vec::new(),
            suf_min: Vec::new(),
        }
    }

    /// Add the score of the current step.
    #[inline]
    pub fn push(&mut self, s: f64) {
        if self.cur_hi.len() == self.window {
            self.close_block();
        }
        let (hi, lo) = if s.is_finite() {
            (s, s)
        } else {
            (f64::NEG_INFINITY, f64::INFINITY)
        };
        self.cur_hi.push(hi);
        self.cur_lo.push(lo);
        self.cur_max = self.cur_max.max(hi);
        self.cur_min = self.cur_min.min(lo);
    }

    fn close_block(&mut self) {
        let w = self.window;
        self.suf_max.resize(w, f64::NEG_INFINITY);
        self.suf_min.resize(w, f64::INFINITY);
        let (mut hi, mut lo) = (f64::NEG_INFINITY, f64::INFINITY);
        for i in (0..w).rev() {
            hi = hi.max(self.cur_hi[i]);
            lo = lo.min(self.cur_lo[i]);
            self.suf_max[i] = hi;
            self.suf_min[i] = lo;
        }
        self.cur_hi.clear();
        self.cur_lo.clear();
        self.cur_max = f64::NEG_INFINITY;
        self.cur_min = f64::INFINITY;
    }

    /// max − min of the finite scores in the window (0 when there are none).
    #[inline]
    pub fn range(&self) -> f64 {
        let k = self.cur_hi.len();
        let (mut hi, mut lo) = (self.cur_max, self.cur_min);
        // The last window − k steps of the previous block, if there is one.
        if k < self.window && !self.suf_max.is_empty() {
            hi = hi.max(self.suf_max[k]);
            lo = lo.min(self.suf_min[k]);
        }
        if hi >= lo {
            hi - lo
        } else {
            0.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
        /// Against a sorted Vec: every k-th, count_less and removal agree.
        #[test]
        fn order_stats_match_sorted_vec(ops in proptest::collection::vec((0u8..3, 0u32..50), 1..400)) {
            let mut t = OrderStats::new();
            let mut v: Vec<f64> = Vec::new();
            for (op, x) in ops {
                let x = x as f64 / 4.0;
                match op {
                    0 | 1 => { t.insert(x); v.push(x); v.sort_by(f64::total_cmp); }
                    _ => {
                        let had = v.iter().position(|&y| y == x);
                        prop_assert_eq!(t.remove(x), had.is_some());
                        if let Some(i) = had { v.remove(i); }
                    }
                }
                prop_assert_eq!(t.len(), v.len());
                for k in 0..=v.len() + 1 {
                    let want = if k == 0 || k > v.len() { None } else { Some(v[k - 1]) };
                    prop_assert_eq!(t.kth(k), want);
                }
                prop_assert_eq!(t.count_less(x), v.iter().filter(|&&y| y < x).count());
            }
        }

        #[test]
        fn window_range_matches_naive(s in proptest::collection::vec(prop_oneof![0.0f64..10.0, Just(f64::INFINITY)], 1..300), w in 1usize..20) {
            let mut r = WindowRange::new(w);
            for i in 0..s.len() {
                r.push(s[i]);
                let win: Vec<f64> = s[i + 1 - (i + 1).min(w)..=i].iter().copied().filter(|x| x.is_finite()).collect();
                let want = if win.is_empty() { 0.0 } else {
                    win.iter().cloned().fold(f64::NEG_INFINITY, f64::max) - win.iter().cloned().fold(f64::INFINITY, f64::min)
                };
                prop_assert_eq!(r.range(), want);
            }
        }
    }

    /// Enough keys to split blocks many times, with removals emptying some.
    #[test]
    fn order_stats_many_blocks() {
        let mut t = OrderStats::new();
        let mut v: Vec<f64> = Vec::new();
        let mut x = 12345u64;
        for i in 0..20_000 {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let key = ((x >> 40) % 3000) as f64;
            if i % 3 == 2 && !v.is_empty() {
                let k = v[(x as usize >> 3) % v.len()];
                assert!(t.remove(k));
                let p = v.iter().position(|&y| y == k).unwrap();
                v.remove(p);
            } else {
                t.insert(key);
                let p = v.partition_point(|&y| y < key);
                v.insert(p, key);
            }
            if i % 97 == 0 {
                assert_eq!(t.len(), v.len());
                for r in [1, v.len() / 3 + 1, v.len() / 2 + 1, v.len()] {
                    assert_eq!(t.kth(r), Some(v[r - 1]));
                }
                assert_eq!(t.count_less(key), v.partition_point(|&y| y < key));
            }
        }
        // Remove everything: the structure empties cleanly.
        for k in v.clone() {
            assert!(t.remove(k));
        }
        assert!(t.is_empty() && t.kth(1).is_none() && !t.remove(1.0));
    }

    #[test]
    fn store_window_and_conformal_quantile() {
        let mut s = ScoreStore::new(Some(9));
        for x in 0..100 {
            s.push(x as f64);
        }
        // Window holds 91..=99; rank ceil(10 * 0.9) = 9 → 99.
        assert_eq!(s.len(), 9);
        assert_eq!(s.conformal_quantile(0.1), 99.0);
        assert_eq!(s.conformal_quantile(0.0), f64::INFINITY);
        assert_eq!(s.conformal_quantile(1.0), f64::NEG_INFINITY);
        assert_eq!(s.conformal_quantile(0.05), f64::INFINITY);
        s.push(f64::NAN);
        assert_eq!(s.conformal_quantile(0.1), f64::INFINITY);
        assert!(!s.conformal_quantile(0.5).is_nan());
    }

    /// numpy's method="higher" on 0..=9 (n = 10): index ⌈9 p⌉. p = 0.9 → 9 (8.1 → 9),
    /// p = 0.5 → 5 (4.5 → 5); a = 2/3 gives p = 0.33333333333333337 in f64 and
    /// 9 p = 3.0000000000000004, so ⌈·⌉ = 4 exactly as numpy (no tolerance, unlike
    /// the conformal rank); the 1/(seen + 1) guard counts every score pushed, the
    /// window only the last 10.
    #[test]
    fn store_higher_quantile() {
        let mut s = ScoreStore::new(Some(10));
        assert_eq!(s.higher_quantile(0.5, 0), f64::INFINITY);
        assert_eq!(s.higher_quantile(1.5, 0), f64::NEG_INFINITY);
        for x in 0..10 {
            s.push(x as f64);
        }
        assert_eq!(s.higher_quantile(0.1, 10), 9.0);
        assert_eq!(s.higher_quantile(0.5, 10), 5.0);
        assert_eq!(s.higher_quantile(2.0 / 3.0, 10), 4.0);
        assert_eq!(s.higher_quantile(0.75, 10), 3.0);
        assert_eq!(s.higher_quantile(1.0, 10), 0.0);
        assert_eq!(s.higher_quantile(7.0, 10), 0.0);
        // a = 1/11 is at the guard: +inf; just above it, the largest score.
        assert_eq!(s.higher_quantile(1.0 / 11.0, 10), f64::INFINITY);
        assert_eq!(s.higher_quantile(0.0, 10), f64::INFINITY);
        assert_eq!(s.higher_quantile(0.095, 10), 9.0);
        // With 1000 scores seen the guard is 1/1001, the window still holds 10.
        assert_eq!(s.higher_quantile(0.05, 1000), 9.0);
        assert_eq!(s.higher_quantile(0.05, 10), f64::INFINITY);
        assert!(!s.higher_quantile(f64::NAN, 10).is_nan());
    }
}
