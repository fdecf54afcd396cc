//! Nonconformity scores (SPEC §4). `covered` means `score <= q`.
use cuqds_contract::Score;

cuqds_contract::registry!(pub static SCORES: "score", dyn Score = [
    r#box,
    tube,
    r#final,
]);

/// sigma for future step `j` (scalar sigma applies to every step).
#[inline]
pub(crate) fn sigma_at(sigma: &[f64], j: usize) -> f64 {
    if sigma.len() == 1 {
        sigma[0]
    } else {
        sigma[j]
    }
}

#[cfg(test)]
mod tests {
    use super::SCORES;
    use cuqds_contract::{BuildCtx, PluginSpec};

    fn score(name: &str, pred: &[f64], truth: &[f64], sigma: &[f64]) -> f64 {
        let ctx = BuildCtx::standalone("score");
        SCORES
            .build(&PluginSpec::named(name), &ctx)
            .unwrap()
            .score(pred, truth, sigma)
    }

    #[test]
    fn hand_computed_scores() {
        let pred = [0.0, 0.0, 1.0, 1.0];
        let truth = [3.0, 4.0, 1.0, 2.0];
        // box: max |coordinate error| / sigma = 4 / 2
        assert_eq!(score("box", &pred, &truth, &[2.0]), 2.0);
        // tube: max Euclidean step error / sigma = 5 / 2
        assert_eq!(score("tube", &pred, &truth, &[2.0]), 2.5);
        // final: last step only, 1 / 2
        assert_eq!(score("final", &pred, &truth, &[2.0]), 0.5);
        // per-step sigma divides each step by its own sigma
        assert_eq!(score("box", &pred, &truth, &[8.0, 0.5]), 2.0);
        assert_eq!(score("tube", &pred, &truth, &[10.0, 0.25]), 4.0);
    }

    #[test]
    fn names_match_yaml() {
        let names: Vec<_> = SCORES.names().collect();
        assert_eq!(names, ["box", "tube", "final"]);
    }
}
