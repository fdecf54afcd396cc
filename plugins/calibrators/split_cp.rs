//! `split_cp`: split conformal prediction (SPEC §6; the paper's "CP" ablation).
//!
//! q is the ceil((N2 + 1)(1 − alpha))-th smallest validation score, +inf when that
//! rank exceeds N2, and stays fixed over the test stream.
use cuqds_contract::{defaults, Calibrator, Plugin};

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "split conformal: q = the ceil((N2+1)(1-alpha))-th smallest validation score, fixed during test",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let _: Params = ctx.params(raw)?;
        Ok(Box::new(SplitCp::new(ctx.alpha)))
    },
};

#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {}

#[derive(Debug, Clone)]
pub struct SplitCp {
    alpha: f64,
    validation: Vec<f64>,
    q: f64,
    testing: bool,
}

impl SplitCp {
    pub fn new(alpha: f64) -> Self {
        Self {
            alpha,
            validation: Vec::new(),
            q: 1.0,
            testing: false,
        }
    }
}

/// The conformal rank ceil((n + 1)(1 − alpha)), 1-based. The product is computed in
/// floating point, so e.g. 10 × 0.9 = 9.000000000000002 would round up to 10; a
/// relative tolerance keeps exact integers exact.
pub fn conformal_rank(n: usize, alpha: f64) -> usize {
    let x = (n as f64 + 1.0) * (1.0 - alpha);
    (x - 1e-9 * x.max(1.0)).ceil().max(1.0) as usize
}

/// The `rank`-th smallest (1-based) of `scores`, +inf when rank > len.
pub fn kth_smallest(scores: &mut [f64], rank: usize) -> f64 {
    if rank == 0 || rank > scores.len() {
        return f64::INFINITY;
    }
    let (_, kth, _) = scores.select_nth_unstable_by(rank - 1, f64::total_cmp);
    *kth
}

impl Calibrator for SplitCp {
    fn threshold(&self) -> f64 {
        self.q
    }
    fn update(&mut self, score: f64) {
        if !self.testing {
            self.validation.push(score);
        }
    }
    fn start_test(&mut self) {
        self.testing = true;
        let rank = conformal_rank(self.validation.len(), self.alpha);
        self.q = kth_smallest(&mut self.validation, rank);
        self.validation = Vec::new();
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rank_is_exact_for_round_products() {
        assert_eq!(conformal_rank(9, 0.1), 9);
        assert_eq!(conformal_rank(10, 0.1), 10);
        assert_eq!(conformal_rank(99, 0.1), 90);
        assert_eq!(conformal_rank(100, 0.1), 91);
    }

    #[test]
    fn quantile_of_validation_scores() {
        let mut c = SplitCp::new(0.1);
        for s in (1..=99).rev() {
            c.update(s as f64);
        }
        c.start_test();
        assert_eq!(c.threshold(), 90.0);
        c.update(1000.0);
        assert_eq!(c.threshold(), 90.0, "fixed during test");
    }

    #[test]
    fn too_few_scores_give_infinity() {
        let mut c = SplitCp::new(0.1);
        for s in 0..5 {
            c.update(s as f64);
        }
        c.start_test();
        assert_eq!(c.threshold(), f64::INFINITY);
    }
}
