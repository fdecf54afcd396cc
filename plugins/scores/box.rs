//! `box` (default, the paper's score): max over every future coordinate of
//! |y − f(x)| / sigma. The interval f ± q·sigma is a box around every future point.
use super::sigma_at;
use cuqds_contract::{defaults, Plugin, Score};

pub const PLUGIN: Plugin<dyn Score> = Plugin {
    summary: "max over all J×D coordinates of |y - f(x)| / sigma (the paper's score)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let _: Params = ctx.params(raw)?;
        Ok(Box::new(BoxScore))
    },
};

#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {}

pub struct BoxScore;

impl Score for BoxScore {
    fn score(&self, pred: &[f64], truth: &[f64], sigma: &[f64]) -> f64 {
        let mut s = 0.0f64;
        for (j, (p, t)) in pred.chunks_exact(2).zip(truth.chunks_exact(2)).enumerate() {
            let e = (t[0] - p[0]).abs().max((t[1] - p[1]).abs());
            s = s.max(e / sigma_at(sigma, j));
        }
        s
    }
}
