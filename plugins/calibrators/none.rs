//! `none`: no calibration, q = 1 always, i.e. the raw interval f ± sigma (SPEC §6).
use cuqds_contract::{defaults, Calibrator, Plugin};

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "no calibration: q = 1, the interval is f(x) ± sigma(x)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let _: Params = ctx.params(raw)?;
        Ok(Box::new(NoCalibration))
    },
};

#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {}

#[derive(Debug, Clone)]
pub struct NoCalibration;

impl Calibrator for NoCalibration {
    fn threshold(&self) -> f64 {
        1.0
    }
    fn update(&mut self, _score: f64) {}
    fn run(&mut self, scores: &[f64], thresholds: &mut Vec<f64>) {
        thresholds.extend(std::iter::repeat_n(1.0, scores.len()));
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
}
