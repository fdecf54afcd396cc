//! Stage `calibrate` (SPEC §4, §6): the scalar score stream of a cell and its
//! calibrator's thresholds. One function for `cuqds run` and `cuqds calibrate`: the
//! calibrator sees the validation stream (initialisation), `start_test`, then the test
//! stream, reading q_{t-1} before observing s_t; the test pass is timed, and a NaN
//! threshold is a failure of the calibrator (never a silently uncovered step).
use crate::error::Result;
use cuqds_contract::{Calibrator, PluginError};
use std::time::Instant;

/// What a calibrator produced on the test stream.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// q_{t-1} at each test step (may be +inf, never NaN).
    pub thresholds: Vec<f64>,
    /// Wall time of the test pass per step, nanoseconds (varies run to run).
    pub ns_per_step: f64,
}

/// Run `cal` (named `name` in messages) over the validation and then the test scores.
pub fn calibrate(
    name: &str,
    cal: &mut dyn Calibrator,
    val: &[f64],
    test: &[f64],
) -> Result<Calibration> {
    let mut q = Vec::with_capacity(val.len().max(test.len()));
    cal.run(val, &mut q);
    cal.start_test();
    q.clear();
    let t0 = Instant::now();
    cal.run(test, &mut q);
    let ns_per_step = t0.elapsed().as_nanos() as f64 / test.len().max(1) as f64;
    if let Some(bad) = q.iter().position(|v| v.is_nan()) {
        return Err(PluginError::runtime(format!(
            "calibrator {name} returned invalid output: a NaN threshold at test step {bad}"
        ))
        .into());
    }
    Ok(Calibration {
        thresholds: q,
        ns_per_step,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A calibrator whose threshold becomes NaN after its first test step.
    #[derive(Clone)]
    struct Broken(f64);
    impl Calibrator for Broken {
        fn threshold(&self) -> f64 {
            self.0
        }
        fn update(&mut self, _: f64) {
            self.0 = f64::NAN;
        }
        fn start_test(&mut self) {
            self.0 = 1.0;
        }
        fn clone_box(&self) -> Box<dyn Calibrator> {
            Box::new(self.clone())
        }
    }

    #[test]
    fn thresholds_are_read_before_each_update_and_nan_fails() {
        let e = calibrate("broken", &mut Broken(0.0), &[1.0], &[1.0, 2.0]).unwrap_err();
        assert_eq!(e.exit_code(), 1);
        assert!(
            e.to_string().contains(
                "calibrator broken returned invalid output: a NaN threshold at test step 1"
            ),
            "{e}"
        );
        let ok = calibrate("broken", &mut Broken(0.0), &[1.0], &[3.0]).unwrap();
        assert_eq!(ok.thresholds, vec![1.0]);
    }
}
