//! `oracle`: sigma from the data generator's own noise model — the ceiling of what an
//! uncertainty estimator could know (issue 12). Per sample and future step it returns
//! `Trajectories::oracle_sigma`: the root-mean-square spread of futures re-simulated
//! from the agent's exact state at the last observation (see the `synthetic` dataset).
//! Only generated data carry it; on recorded data (Argoverse, ETH/UCY) the estimator
//! is a configuration error, reported with the dataset's name by the pipeline.
//!
//! The oracle sees the true state, which no model observes, so it bounds what the
//! inputs could tell from above: an estimator's `sigma_rank_corr` or interval score
//! against the oracle's says how much of the attainable information it captures.
use cuqds_contract::{
    defaults, Estimator, Plugin, PluginError, PluginResult, Predictions, Problems, Sigmas,
    Trajectories,
};
use cuqds_contract_torch::TorchEstimator;
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn TorchEstimator> = Plugin {
    summary:
        "sigma from the synthetic generator's own noise model (a ceiling; synthetic data only)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let _: Params = ctx.params(raw)?;
        Ok(Box::new(Oracle))
    },
};

/// No parameters.
#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Params {}

pub struct Oracle;

impl Estimator for Oracle {
    fn sigma(&self, data: &Trajectories, _: &Predictions) -> PluginResult<Option<Sigmas>> {
        let Some(o) = &data.oracle_sigma else {
            return Err(PluginError::Config(Problems::one(
                "estimator",
                "`oracle` needs the data generator's noise model, which only the `synthetic` \
                 dataset has",
            )));
        };
        Ok(Some(Sigmas {
            per_sample: data.pred_len,
            values: o.clone(),
        }))
    }
}

impl TorchEstimator for Oracle {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_generator_scale_and_refuses_recorded_data() {
        let mut t = Trajectories::new(2, 3, 0.1);
        t.ids = vec![1, 2];
        let p = Predictions::default();
        let e = Oracle.sigma(&t, &p).unwrap_err();
        assert!(e.is_bad_input(), "a configuration error (exit 2): {e}");
        assert!(e.to_string().contains("only the `synthetic`"), "{e}");
        t.oracle_sigma = Some(vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6]);
        let s = Oracle.sigma(&t, &p).unwrap().unwrap();
        assert_eq!(s.per_sample, 3);
        assert_eq!(s.of(1), &[0.4, 0.5, 0.6]);
    }
}
