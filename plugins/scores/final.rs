//! `final`: the final-step displacement / sigma_J only.
use super::sigma_at;
use cuqds_contract::{defaults, Plugin, Score};

pub const PLUGIN: Plugin<dyn Score> = Plugin {
    summary: "final-step Euclidean displacement / sigma_J",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let _: Params = ctx.params(raw)?;
        Ok(Box::new(FinalScore))
    },
};

#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {}

pub struct FinalScore;

impl Score for FinalScore {
    fn score(&self, pred: &[f64], truth: &[f64], sigma: &[f64]) -> f64 {
        let n = pred.len();
        if n < 2 {
            return 0.0;
        }
        let j = n / 2 - 1;
        (truth[n - 2] - pred[n - 2]).hypot(truth[n - 1] - pred[n - 1]) / sigma_at(sigma, j)
    }
}
