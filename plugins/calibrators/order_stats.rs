//! Shared building blocks of the calibrators (not a plugin): an order-statistics
//! multiset with O(log n) insert / remove / k-th smallest / rank queries, the
//! trailing-window score store built on it, and the conformal threshold of a
//! miscoverage level.
//!
//! The multiset is a treap (randomised binary search tree; priorities from a fixed
//! xorshift sequence, so it is deterministic) stored in an arena of `u32`-linked nodes
//! with a free list, augmented with subtree sizes. Keys compare with `f64::total_cmp`;
//! callers pass scores through [`sanitize`] first, so NaN never enters (it would sort
//! after +inf and could come back out as a NaN threshold).
use super::split_cp::conformal_rank;
use std::collections::VecDeque;

const NIL: u32 = u32::MAX;

#[derive(Debug, Clone, Copy)]
struct Node {
    key: f64,
    left: u32,
    right: u32,
    size: u32,
    prio: u32,
}

/// A multiset of f64 with order statistics, O(log n) expected per operation.
#[derive(Debug, Clone)]
pub struct OrderStats {
    nodes: Vec<Node>,
    free: Vec<u32>,
    root: u32,
    rng: u64,
}

impl Default for OrderStats {
    fn default() -> Self {
        Self::new()
    }
}

impl OrderStats {
    pub fn new() -> Self {
        Self {
            nodes: Vec::new(),
            free: Vec::new(),
            root: NIL,
            rng: 0x9E37_79B9_7F4A_7C15,
        }
    }

    pub fn len(&self) -> usize {
        self.size(self.root) as usize
    }

    pub fn is_empty(&self) -> bool {
        self.root == NIL
    }

    #[inline]
    fn size(&self, t: u32) -> u32 {
        if t == NIL {
            0
        } else {
            self.nodes[t as usize].size
        }
    }

    #[inline]
    fn pull(&mut self, t: u32) {
        let n = self.nodes[t as usize];
        self.nodes[t as usize].size = 1 + self.size(n.left) + self.size(n.right);
    }

    fn next_prio(&mut self) -> u32 {
        self.rng ^= self.rng << 13;
        self.rng ^= self.rng >> 7;
        self.rng ^= self.rng << 17;
        (self.rng >> 32) as u32
    }

    /// Split `t` into (keys < key, keys >= key).
    fn split(&mut self, t: u32, key: f64) -> (u32, u32) {
        if t == NIL {
            return (NIL, NIL);
        }
        if self.nodes[t as usize].key.total_cmp(&key).is_lt() {
            let (l, r) = self.split(self.nodes[t as usize].right, key);
            self.nodes[t as usize].right = l;
            self.pull(t);
            (t, r)
        } else {
            let (l, r) = self.split(self.nodes[t as usize].left, key);
            self.nodes[t as usize].left = r;
            self.pull(t);
            (l, t)
        }
    }

    /// Merge two treaps where every key of `a` is <= every key of `b`.
    fn merge(&mut self, a: u32, b: u32) -> u32 {
        if a == NIL {
            return b;
        }
        if b == NIL {
            return a;
        }
        if self.nodes[a as usize].prio > self.nodes[b as usize].prio {
            let r = self.merge(self.nodes[a as usize].right, b);
            self.nodes[a as usize].right = r;
            self.pull(a);
            a
        } else {
            let l = self.merge(a, self.nodes[b as usize].left);
            self.nodes[b as usize].left = l;
            self.pull(b);
            b
        }
    }

    fn insert_at(&mut self, t: u32, n: u32) -> u32 {
        if t == NIL {
            return n;
        }
        if self.nodes[n as usize].prio > self.nodes[t as usize].prio {
            let (l, r) = self.split(t, self.nodes[n as usize].key);
            self.nodes[n as usize].left = l;
            self.nodes[n as usize].right = r;
            self.pull(n);
            return n;
        }
        if self.nodes[n as usize].key.total_cmp(&self.nodes[t as usize].key).is_lt() {
            let l = self.insert_at(self.nodes[t as usize].left, n);
            self.nodes[t as usize].left = l;
        } else {
            let r = self.insert_at(self.nodes[t as usize].right, n);
            self.nodes[t as usize].right = r;
        }
        self.pull(t);
        t
    }

    pub fn insert(&mut self, key: f64) {
        let prio = self.next_prio();
        let node = Node {
            key,
            left: NIL,
            right: NIL,
            size: 1,
            prio,
        };
        let id = match self.free.pop() {
            Some(id) => {
                self.nodes[id as usize] = node;
                id
            }
            None => {
                self.nodes.push(node);
                (self.nodes.len() - 1) as u32
            }
        };
        self.root = self.insert_at(self.root, id);
    }

    /// Remove one occurrence of `key` (compared with `total_cmp`); false if absent.
    pub fn remove(&mut self, key: f64) -> bool {
        let (root, found) = self.remove_at(self.root, key);
        self.root = root;
        found
    }

    fn remove_at(&mut self, t: u32, key: f64) -> (u32, bool) {
        if t == NIL {
            return (NIL, false);
        }
        let n = self.nodes[t as usize];
        match key.total_cmp(&n.key) {
            std::cmp::Ordering::Equal => {
                self.free.push(t);
                (self.merge(n.left, n.right), true)
            }
            std::cmp::Ordering::Less => {
                let (l, f) = self.remove_at(n.left, key);
                self.nodes[t as usize].left = l;
                self.pull(t);
                (t, f)
            }
            std::cmp::Ordering::Greater => {
                let (r, f) = self.remove_at(n.right, key);
                self.nodes[t as usize].right = r;
                self.pull(t);
                (t, f)
            }
        }
    }

    /// The `rank`-th smallest (1-based); None when rank is 0 or exceeds the length.
    pub fn kth(&self, rank: usize) -> Option<f64> {
        if rank == 0 || rank > self.len() {
            return None;
        }
        let mut k = rank as u32;
        let mut t = self.root;
        loop {
            let n = &self.nodes[t as usize];
            let ls = self.size(n.left);
            if k <= ls {
                t = n.left;
            } else if k == ls + 1 {
                return Some(n.key);
            } else {
                k -= ls + 1;
                t = n.right;
            }
        }
    }

    /// How many stored keys are strictly smaller than `key`.
    pub fn count_less(&self, key: f64) -> usize {
        let mut t = self.root;
        let mut c = 0u32;
        while t != NIL {
            let n = &self.nodes[t as usize];
            if n.key.total_cmp(&key).is_lt() {
                c += self.size(n.left) + 1;
                t = n.right;
            } else {
                t = n.left;
            }
        }
        c as usize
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
}

/// min and max of the finite scores in a trailing window, O(1) amortised per step with
/// two monotone deques (the step size of the quantile tracker and of PID).
#[derive(Debug, Clone)]
pub struct WindowRange {
    window: usize,
    t: u64,
    maxq: VecDeque<(u64, f64)>,
    minq: VecDeque<(u64, f64)>,
}

impl WindowRange {
    pub fn new(window: usize) -> Self {
        Self {
            window: window.max(1),
            t: 0,
            maxq: VecDeque::new(),
            minq: VecDeque::new(),
        }
    }

    /// Add the score of the current step; infinite or NaN scores take part in no
    /// range (an infinite step size would turn the threshold into inf − inf = NaN).
    pub fn push(&mut self, s: f64) {
        let t = self.t;
        self.t += 1;
        let oldest = t + 1 - (self.window as u64).min(t + 1);
        if s.is_finite() {
            while self.maxq.back().is_some_and(|&(_, v)| v <= s) {
                self.maxq.pop_back();
            }
            self.maxq.push_back((t, s));
            while self.minq.back().is_some_and(|&(_, v)| v >= s) {
                self.minq.pop_back();
            }
            self.minq.push_back((t, s));
        }
        while self.maxq.front().is_some_and(|&(i, _)| i < oldest) {
            self.maxq.pop_front();
        }
        while self.minq.front().is_some_and(|&(i, _)| i < oldest) {
            self.minq.pop_front();
        }
    }

    /// max − min of the finite scores in the window (0 when there are none).
    pub fn range(&self) -> f64 {
        match (self.maxq.front(), self.minq.front()) {
            (Some(&(_, hi)), Some(&(_, lo))) => hi - lo,
            _ => 0.0,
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
}
