//! The estimator suite (issue 20): every estimator registered in [`ESTIMATORS`], at its
//! defaults, is fitted on a small stream and driven as the pipeline drives it (SPEC §5;
//! batched `sigma`, or step by step through `online()`), and must
//!
//! * give sigma finite and > 0, with 1 or J values per sample (or no sigma at all, the
//!   contract's "no uncertainty", as `none`);
//! * give the same sigma, bit for bit, when built and fitted again with the same seed;
//! * be causal: sigma_t unchanged when the outcomes of test steps ≥ t change (for a
//!   batched estimator, which sees no outcome, t = 0: none may matter);
//! * with a joint loss, fit after `prepare` + `finish(false)` (w2 = 0: nothing was
//!   trained) exactly as without the hook;
//! * with a `fit_state`, built anew and restored from it (through a safetensors file)
//!   give the fitted estimator's sigma and `fit_report` (the engine's cache of
//!   post-hoc fits relies on it).
//!
//! The checks are functions over a factory, so that a new estimator is covered by its
//! file and its registry line alone; the tests at the end show that each check fails
//! for a deliberately broken estimator.
use super::residuals::top_mode_residuals;
use super::test_support::{stream, Stay};
use super::ESTIMATORS;
use cuqds_contract::{BaseModel, BuildCtx, PluginSpec, Sigmas, Stage, Trajectories, D};
use cuqds_contract_torch::TorchEstimator;

/// Builds a fresh estimator (the same seed every call).
type Factory<'a> = &'a dyn Fn() -> Box<dyn TorchEstimator>;
type Check = Result<(), String>;
/// One check of the suite.
type CheckFn = fn(Factory, &Streams) -> Check;

/// The suite's streams: training, validation and test, consecutive in time, with the
/// generator's noise model (`oracle_sigma`) as the synthetic dataset has it.
pub struct Streams {
    train: Trajectories,
    val: Trajectories,
    test: Trajectories,
}

impl Streams {
    pub fn new() -> Self {
        Streams {
            train: with_oracle(stream(160, 31)),
            val: with_oracle(stream(60, 32)),
            test: with_oracle(stream(60, 33)),
        }
    }
}

/// A positive per-step spread, growing with the speed and the horizon.
fn with_oracle(mut t: Trajectories) -> Trajectories {
    let (l, j) = (t.obs_len, t.pred_len);
    let sigma = (0..t.len())
        .flat_map(|i| {
            let h = t.history_of(i);
            let speed =
                (h[(l - 1) * D] - h[(l - 2) * D]).hypot(h[(l - 1) * D + 1] - h[(l - 2) * D + 1]);
            (1..=j).map(move |k| 0.05 * (1.0 + speed) * k as f64)
        })
        .collect();
    t.oracle_sigma = Some(sigma);
    t
}

/// The test stream's sigma: fitted on train and validation, then driven like the
/// pipeline (an online estimator sees the validation stream, then the test stream
/// step by step, each outcome after its sigma). `None`: no uncertainty.
fn test_sigma(make: Factory, s: &Streams, test: &Trajectories) -> Result<Option<Sigmas>, String> {
    let mut est = make();
    est.fit(&s.train, &s.val, &Stay)
        .map_err(|e| format!("fit: {e}"))?;
    Ok(drive(est.as_mut(), s, test)?.pop().flatten())
}

/// The sigma of the validation stream, then of `test`, of a fitted estimator driven
/// like the pipeline.
fn drive(
    est: &mut dyn TorchEstimator,
    s: &Streams,
    test: &Trajectories,
) -> Result<Vec<Option<Sigmas>>, String> {
    let predicted = |d: &Trajectories| Stay.predict(d).map_err(|e| e.to_string());
    let Some(online) = est.online() else {
        let sigma = |d: &Trajectories| {
            est.sigma(d, &predicted(d)?)
                .map_err(|e| format!("sigma: {e}"))
        };
        return Ok(vec![sigma(&s.val)?, sigma(test)?]);
    };
    let mut out = Vec::new();
    for (stage, data) in [(Stage::Validation, &s.val), (Stage::Test, test)] {
        let res = top_mode_residuals(data, &predicted(data)?);
        let jd = data.pred_len * D;
        online.begin_stream(stage);
        let mut sig = Sigmas::default();
        for e in res.chunks_exact(jd) {
            let v = online.next_sigma();
            if sig.per_sample == 0 {
                sig.per_sample = v.len();
            } else if v.len() != sig.per_sample {
                return Err(format!(
                    "{} then {} sigmas per step",
                    sig.per_sample,
                    v.len()
                ));
            }
            sig.values.extend(v);
            online.observe(e);
        }
        out.push(Some(sig));
    }
    Ok(out)
}

/// sigma finite and > 0, 1 or J values for each test sample.
pub fn check_sigma(make: Factory, s: &Streams) -> Check {
    let Some(sig) = test_sigma(make, s, &s.test)? else {
        return Ok(());
    };
    let (n, j) = (s.test.len(), s.test.pred_len);
    if sig.per_sample != 1 && sig.per_sample != j {
        return Err(format!(
            "{} sigmas per sample, expected 1 or {j}",
            sig.per_sample
        ));
    }
    if sig.values.len() != n * sig.per_sample {
        return Err(format!("{} sigma values for {n} samples", sig.values.len()));
    }
    match sig.values.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
        Some(i) => Err(format!(
            "sigma[{i}] = {} (must be finite and > 0)",
            sig.values[i]
        )),
        None => Ok(()),
    }
}

fn bits(s: &Option<Sigmas>) -> Option<(usize, Vec<u64>)> {
    s.as_ref()
        .map(|s| (s.per_sample, s.values.iter().map(|v| v.to_bits()).collect()))
}

/// Built and fitted twice with the same seed: the same sigma, bit for bit.
pub fn check_deterministic(make: Factory, s: &Streams) -> Check {
    let (a, b) = (test_sigma(make, s, &s.test)?, test_sigma(make, s, &s.test)?);
    if bits(&a) == bits(&b) {
        Ok(())
    } else {
        Err("two fits with the same seed give different sigma".into())
    }
}

/// The test stream with the outcomes of steps ≥ t changed: reversed in order and
/// moved by 3 m.
fn changed_from(test: &Trajectories, t: usize) -> Trajectories {
    let mut out = test.clone();
    let jd = test.pred_len * D;
    let n = test.len();
    for i in t..n {
        let src = &test.future[(n - 1 - (i - t)) * jd..][..jd];
        for (dst, v) in out.future[i * jd..][..jd].iter_mut().zip(src) {
            *dst = v + 3.0;
        }
    }
    out
}

/// sigma_0..=sigma_t unchanged when the outcomes of steps ≥ t change (t = 0 alone for
/// batched estimators: their sigma may not depend on any outcome of the stream).
pub fn check_causal(make: Factory, s: &Streams) -> Check {
    let base = test_sigma(make, s, &s.test)?;
    let Some(base) = base else { return Ok(()) };
    let n = s.test.len();
    let online = make().online().is_some();
    let steps: &[usize] = if online { &[0, n / 2, n - 1] } else { &[0] };
    for &t in steps {
        let other = test_sigma(make, s, &changed_from(&s.test, t))?;
        let Some(other) = other else {
            return Err("sigma vanished when outcomes changed".into());
        };
        // Batched: every sample; online: samples 0..=t.
        let upto = if online { t + 1 } else { n } * base.per_sample;
        if base.values[..upto] != other.values[..upto] {
            return Err(format!(
                "sigma up to step {t} depends on outcomes of steps ≥ {t}"
            ));
        }
    }
    Ok(())
}

/// A joint loss prepared and finished untrained (w2 = 0) leaves the post-hoc fit as it
/// is without the hook.
pub fn check_untrained_joint_is_post_hoc(make: Factory, s: &Streams) -> Check {
    let mut est = make();
    let Some(joint) = est.joint() else {
        return Ok(());
    };
    joint
        .prepare(&s.train)
        .map_err(|e| format!("prepare: {e}"))?;
    joint.finish(false).map_err(|e| format!("finish: {e}"))?;
    est.fit(&s.train, &s.val, &Stay)
        .map_err(|e| format!("fit: {e}"))?;
    let preds = Stay.predict(&s.test).map_err(|e| e.to_string())?;
    let hooked = est.sigma(&s.test, &preds).map_err(|e| e.to_string())?;
    let mut plain = make();
    plain
        .fit(&s.train, &s.val, &Stay)
        .map_err(|e| format!("fit: {e}"))?;
    let plain = plain.sigma(&s.test, &preds).map_err(|e| e.to_string())?;
    if bits(&hooked) == bits(&plain) {
        Ok(())
    } else {
        Err("prepare + finish(false) changed the post-hoc fit".into())
    }
}

/// An estimator with a [`TorchEstimator::fit_state`] that is built anew and restored
/// from it (without `fit`) gives the fitted one's sigma on the validation and the test
/// stream and its `fit_report`, bit for bit.
/// The state goes through a safetensors file on the way, as in the engine's cache.
pub fn check_restored_fit(make: Factory, s: &Streams) -> Check {
    let mut fitted = make();
    fitted
        .fit(&s.train, &s.val, &Stay)
        .map_err(|e| format!("fit: {e}"))?;
    let Some(state) = fitted.fit_state() else {
        return Ok(());
    };
    let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
    let path = dir.path().join("fit.safetensors");
    tch::Tensor::write_safetensors(&state, &path).map_err(|e| e.to_string())?;
    let state = tch::Tensor::read_safetensors(&path).map_err(|e| e.to_string())?;
    let mut restored = make();
    restored
        .restore_fit(&s.train, state)
        .map_err(|e| format!("restore_fit: {e}"))?;
    let report = |e: &dyn TorchEstimator| -> Vec<(String, u64)> {
        let r = e.fit_report().into_iter();
        r.map(|(k, v)| (k, v.to_bits())).collect()
    };
    if report(fitted.as_ref()) != report(restored.as_ref()) {
        return Err("the restored fit has another fit_report".into());
    }
    let a = drive(fitted.as_mut(), s, &s.test)?;
    let b = drive(restored.as_mut(), s, &s.test)?;
    for (stage, (a, b)) in ["validation", "test"].iter().zip(a.iter().zip(&b)) {
        if bits(a) != bits(b) {
            return Err(format!("the restored fit gives another {stage} sigma"));
        }
    }
    Ok(())
}

/// Every check of the suite, with the name of the one that failed.
pub fn run_suite(make: Factory, s: &Streams) -> Check {
    let checks: [(&str, CheckFn); 5] = [
        ("sigma", check_sigma),
        ("deterministic", check_deterministic),
        ("causal", check_causal),
        ("untrained joint", check_untrained_joint_is_post_hoc),
        ("restored fit", check_restored_fit),
    ];
    for (name, check) in checks {
        check(make, s).map_err(|e| format!("{name}: {e}"))?;
    }
    Ok(())
}

#[test]
fn every_registered_estimator_passes_the_suite() {
    tch::set_num_threads(1);
    let s = Streams::new();
    let ctx = BuildCtx {
        seed: 5,
        ..BuildCtx::standalone("estimator")
    };
    let mut failures = Vec::new();
    let mut checked = 0;
    for name in ESTIMATORS.names() {
        let make = || ESTIMATORS.build(&PluginSpec::named(name), &ctx).unwrap();
        if let Err(e) = run_suite(&make, &s) {
            failures.push(format!("{name}: {e}"));
        }
        checked += 1;
    }
    assert!(failures.is_empty(), "{failures:#?}");
    assert_eq!(checked, ESTIMATORS.names().count());
    assert!(
        checked >= 6,
        "none, constant, gpr, spci, direct, oracle: {checked}"
    );
}

/// Deliberately broken estimators (test-only): each fails the check made for it.
mod broken {
    use super::*;
    use cuqds_contract::{Estimator, PluginResult, Predictions};
    use cuqds_contract_torch::train::{Batch, Forward, JointLoss};
    use std::sync::atomic::{AtomicU64, Ordering};
    use tch::{nn, Tensor};

    /// sigma = `value`, `per` values per sample.
    struct Fixed {
        value: f64,
        per: usize,
    }
    impl Estimator for Fixed {
        fn sigma(&self, d: &Trajectories, _: &Predictions) -> PluginResult<Option<Sigmas>> {
            Ok(Some(Sigmas {
                per_sample: self.per,
                values: vec![self.value; d.len() * self.per],
            }))
        }
    }
    impl TorchEstimator for Fixed {}

    /// sigma from a process-wide counter: not a function of the seed.
    static DRAWS: AtomicU64 = AtomicU64::new(1);
    struct Unseeded;
    impl Estimator for Unseeded {
        fn sigma(&self, d: &Trajectories, _: &Predictions) -> PluginResult<Option<Sigmas>> {
            let v = DRAWS.fetch_add(1, Ordering::Relaxed) as f64;
            Ok(Some(Sigmas::constant(d.len(), v)))
        }
    }
    impl TorchEstimator for Unseeded {}

    /// sigma from the outcome it should predict: |y_J − x_L|.
    struct Peeking;
    impl Estimator for Peeking {
        fn sigma(&self, d: &Trajectories, _: &Predictions) -> PluginResult<Option<Sigmas>> {
            let (l, j) = (d.obs_len, d.pred_len);
            let values = (0..d.len())
                .map(|i| {
                    let (h, f) = (d.history_of(i), d.future_of(i));
                    0.1 + (f[(j - 1) * D] - h[(l - 1) * D]).abs()
                })
                .collect();
            Ok(Some(Sigmas {
                per_sample: 1,
                values,
            }))
        }
    }
    impl TorchEstimator for Peeking {}

    /// A joint hook whose `fit` keeps whatever `prepare` left, trained or not.
    struct IgnoresFinish {
        vs: nn::VarStore,
        value: Option<f64>,
    }
    impl JointLoss for IgnoresFinish {
        fn var_store(&self) -> &nn::VarStore {
            &self.vs
        }
        fn var_store_mut(&mut self) -> &mut nn::VarStore {
            &mut self.vs
        }
        fn prepare(&mut self, _: &Trajectories) -> PluginResult<()> {
            self.value = Some(0.5);
            Ok(())
        }
        fn loss(&self, _: &Batch, top: &Tensor, _: &Forward) -> PluginResult<Tensor> {
            Ok(top.sum(tch::Kind::Float))
        }
    }
    impl Estimator for IgnoresFinish {
        fn fit(
            &mut self,
            _: &Trajectories,
            _: &Trajectories,
            _: &dyn BaseModel,
        ) -> PluginResult<()> {
            self.value.get_or_insert(2.0);
            Ok(())
        }
        fn sigma(&self, d: &Trajectories, _: &Predictions) -> PluginResult<Option<Sigmas>> {
            Ok(Some(Sigmas::constant(d.len(), self.value.unwrap_or(1.0))))
        }
    }
    impl TorchEstimator for IgnoresFinish {
        fn joint(&mut self) -> Option<&mut dyn JointLoss> {
            Some(self)
        }
    }

    /// A fit whose cached state leaves out what the fit measured.
    struct ForgetsOnRestore {
        value: f64,
    }
    impl Estimator for ForgetsOnRestore {
        fn fit(
            &mut self,
            t: &Trajectories,
            _: &Trajectories,
            _: &dyn BaseModel,
        ) -> PluginResult<()> {
            self.value = 1.0 + t.len() as f64;
            Ok(())
        }
        fn sigma(&self, d: &Trajectories, _: &Predictions) -> PluginResult<Option<Sigmas>> {
            Ok(Some(Sigmas::constant(d.len(), self.value)))
        }
    }
    impl TorchEstimator for ForgetsOnRestore {
        fn fit_state(&self) -> Option<cuqds_contract_torch::FitState> {
            Some(vec![("unused".into(), Tensor::from_slice(&[0.0f64]))])
        }
        fn restore_fit(
            &mut self,
            _: &Trajectories,
            _: cuqds_contract_torch::FitState,
        ) -> PluginResult<()> {
            Ok(())
        }
    }

    fn fails(make: Factory, check: CheckFn, what: &str) {
        let s = Streams::new();
        let e = check(make, &s).expect_err(what);
        println!("{what}: {e}");
        assert!(run_suite(make, &s).is_err(), "{what}: the suite passed");
    }

    #[test]
    fn the_suite_fails_broken_estimators() {
        let sane = || -> Box<dyn TorchEstimator> { Box::new(Fixed { value: 1.0, per: 1 }) };
        assert_eq!(
            run_suite(&sane, &Streams::new()),
            Ok(()),
            "a sound estimator passes"
        );
        let nan = || -> Box<dyn TorchEstimator> {
            Box::new(Fixed {
                value: f64::NAN,
                per: 1,
            })
        };
        fails(&nan, check_sigma, "NaN sigma");
        let zero = || -> Box<dyn TorchEstimator> { Box::new(Fixed { value: 0.0, per: 6 }) };
        fails(&zero, check_sigma, "zero sigma");
        let two = || -> Box<dyn TorchEstimator> { Box::new(Fixed { value: 1.0, per: 2 }) };
        fails(&two, check_sigma, "2 sigmas per sample with J = 6");
        fails(&|| Box::new(Unseeded), check_deterministic, "unseeded");
        fails(&|| Box::new(Peeking), check_causal, "reads the outcomes");
        let hook = || -> Box<dyn TorchEstimator> {
            Box::new(IgnoresFinish {
                vs: nn::VarStore::new(tch::Device::Cpu),
                value: None,
            })
        };
        fails(
            &hook,
            check_untrained_joint_is_post_hoc,
            "ignores finish(false)",
        );
        fails(
            &|| Box::new(ForgetsOnRestore { value: 1.0 }),
            check_restored_fit,
            "forgets its fit on restore",
        );
    }
}
