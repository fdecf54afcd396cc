//! `constant`: sigma = a fixed value (1 by default), i.e. plain residual conformal
//! prediction (SPEC §5).
use cuqds_contract::{
    defaults, Estimator, Plugin, PluginResult, Predictions, Sigmas, Trajectories,
};
use cuqds_contract_torch::TorchEstimator;
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn TorchEstimator> = Plugin {
    summary: "sigma = value (default 1): plain residual conformal",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.positive("value", p.value);
        c.finish()?;
        Ok(Box::new(Constant(p.value)))
    },
};

#[derive(Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    pub value: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self { value: 1.0 }
    }
}

pub struct Constant(f64);

impl Estimator for Constant {
    fn sigma(&self, data: &Trajectories, _: &Predictions) -> PluginResult<Option<Sigmas>> {
        Ok(Some(Sigmas::constant(data.len(), self.0)))
    }
}
impl TorchEstimator for Constant {}
