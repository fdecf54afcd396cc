//! `none`: no estimator — the base model alone; calibrated metrics are not reported
//! (SPEC §5).
use cuqds_contract::{
    defaults, Estimator, Plugin, PluginResult, Predictions, Sigmas, Trajectories,
};
use cuqds_contract_torch::TorchEstimator;

pub const PLUGIN: Plugin<dyn TorchEstimator> = Plugin {
    summary: "no uncertainty: the base model alone (accuracy metrics only)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let _: Params = ctx.params(raw)?;
        Ok(Box::new(NoEstimator))
    },
};

#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {}

pub struct NoEstimator;

impl Estimator for NoEstimator {
    fn sigma(&self, _: &Trajectories, _: &Predictions) -> PluginResult<Option<Sigmas>> {
        Ok(None)
    }
}
impl TorchEstimator for NoEstimator {}
