//! `tube`: max over future steps of the Euclidean displacement / sigma_j; the interval
//! is a disc of radius q·sigma_j around each future point.
use super::sigma_at;
use cuqds_contract::{defaults, Plugin, Score};

pub const PLUGIN: Plugin<dyn Score> = Plugin {
    summary: "max over future steps of the Euclidean displacement / sigma_j (discs)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let _: Params = ctx.params(raw)?;
        Ok(Box::new(TubeScore))
    },
};

#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {}

pub struct TubeScore;

impl Score for TubeScore {
    fn score(&self, pred: &[f64], truth: &[f64], sigma: &[f64]) -> f64 {
        let mut s = 0.0f64;
        for (j, (p, t)) in pred.chunks_exact(2).zip(truth.chunks_exact(2)).enumerate() {
            s = s.max((t[0] - p[0]).hypot(t[1] - p[1]) / sigma_at(sigma, j));
        }
        s
    }
}
