//! The five plugin families (SPEC §1–§6). Every trait is object-safe: the harness
//! holds plugins as `Box<dyn …>` built by name from YAML through a [`crate::Registry`].
use crate::data::{Predictions, Sigmas, Splits, Trajectories};
use crate::error::PluginResult;

/// Which stream a step belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stage {
    Train,
    Validation,
    Test,
}

/// Produces the three splits (SPEC §2).
pub trait Dataset: Send + Sync {
    /// Load or generate the splits; each split is in stream (timestamp) order.
    fn load(&self) -> PluginResult<Splits>;
    /// Identity of the data for caching and reports (e.g. generator settings or paths).
    fn describe(&self) -> String;
}

/// A base trajectory predictor f(x): K modes with probabilities (SPEC §1).
pub trait BaseModel: Send {
    /// K, the number of modes returned per sample.
    fn modes(&self) -> usize;
    /// Predict every sample of `data` (batched; the order of samples is kept).
    fn predict(&self, data: &Trajectories) -> PluginResult<Predictions>;
    /// Fit on the training split (the pipeline's training stage; SPEC §3 step 1). The
    /// default does nothing: analytic models such as constant velocity need no training.
    fn fit(&mut self, _train: &Trajectories, _val: &Trajectories) -> PluginResult<()> {
        Ok(())
    }
}

/// An uncertainty estimator: sigma(x) > 0 for the most probable mode (SPEC §5).
pub trait Estimator: Send {
    /// Fit after the base model is trained (a no-op for estimators without
    /// parameters); `model` predicts the samples if that is needed. `val` is the
    /// validation stream, in stream order, which the calibrator is initialised on next:
    /// an estimator may fit on it (e.g. `gpr`'s `refit: validation`, `spci`'s
    /// `fit_on: validation`) but must stay causal on the test stream.
    fn fit(
        &mut self,
        _train: &Trajectories,
        _val: &Trajectories,
        _model: &dyn BaseModel,
    ) -> PluginResult<()> {
        Ok(())
    }
    /// What the fit found, for the run's logs (e.g. trained kernel parameters, the
    /// jitter a Cholesky factor needed, calibration of raw sigma on validation), as
    /// (name, value) pairs; written next to the training logs. Default: nothing.
    fn fit_report(&self) -> Vec<(String, f64)> {
        Vec::new()
    }
    /// Sigma for every sample of a stream, from inputs and predictions only, or `None`
    /// if this estimator gives no uncertainty at all (estimator `none`: the base model
    /// alone, no calibrated metrics).
    fn sigma(&self, data: &Trajectories, preds: &Predictions) -> PluginResult<Option<Sigmas>>;
    /// Estimators whose sigma_t depends on outcomes of earlier steps return their online
    /// interface here; the pipeline then feeds the stream step by step, in order.
    fn online(&mut self) -> Option<&mut dyn OnlineEstimator> {
        None
    }
}

/// Causal online estimation: `next_sigma` for step t is asked before the outcome of t
/// is passed to `observe`, so sigma_t can only depend on outcomes of steps < t.
pub trait OnlineEstimator {
    /// A new stream starts (validation, then test); the estimator may keep its state.
    fn begin_stream(&mut self, stage: Stage);
    /// Sigma (1 or J values) for the next step of the stream.
    fn next_sigma(&mut self) -> Vec<f64>;
    /// The outcome of that step: the residual y - f(x) of the top mode, `J × 2`.
    fn observe(&mut self, residual: &[f64]);
}

/// A nonconformity score s(x, y) (SPEC §4). The interval f(x) ± q·sigma contains y
/// exactly when `score <= q`.
pub trait Score: Send + Sync {
    /// `pred` and `truth` are `J × 2` row-major; `sigma` has 1 or J entries (> 0).
    fn score(&self, pred: &[f64], truth: &[f64], sigma: &[f64]) -> f64;
}

/// An online calibrator over the scalar score stream (SPEC §6).
///
/// The pipeline first feeds the validation stream (initialisation), calls
/// [`Calibrator::start_test`], then feeds the test stream. At each step it reads the
/// threshold q_{t-1} *before* passing the step's score to `update`.
pub trait Calibrator: Send {
    /// The current threshold; may be `+inf` (always covered), never NaN.
    fn threshold(&self) -> f64;
    /// Observe the score s_t of the current step (error e_t = 1{s_t > threshold}).
    fn update(&mut self, score: f64);
    /// Called once between the validation and the test stream.
    fn start_test(&mut self) {}
    /// Feed a whole stream: append q_{t-1} for each step to `thresholds`, then update.
    /// Calibrators may override this with a tighter loop; results must be identical.
    fn run(&mut self, scores: &[f64], thresholds: &mut Vec<f64>) {
        thresholds.reserve(scores.len());
        for &s in scores {
            thresholds.push(self.threshold());
            self.update(s);
        }
    }
    /// A copy of the current state (the validated state is shared by test runs).
    fn clone_box(&self) -> Box<dyn Calibrator>;

    // Group-conditional calibration (SPEC §6 "Groups"; issue 19, item 2). The
    // pipeline passes each step's groups, computed from its inputs and sigma only
    // (never from its outcome), with its threshold and its update. The defaults ignore
    // them, so a calibrator that does not override these is exactly the marginal rule
    // above, and `run_grouped` is its `run`: every existing result stays bit-identical.

    /// The threshold q_{t-1} for a step in `groups` (see [`GroupStream::step`]).
    fn threshold_in(&self, _groups: &[u32]) -> f64 {
        self.threshold()
    }
    /// Observe the score of a step in `groups`.
    fn update_in(&mut self, score: f64, _groups: &[u32]) {
        self.update(score)
    }
    /// Feed a whole stream with its groups (`groups.len()` = `scores.len()`): append
    /// q_{t-1} for each step, then update. The default ignores the groups and is
    /// [`Calibrator::run`]; calibrators that read groups override it with
    /// [`run_grouped_by_step`].
    fn run_grouped(&mut self, scores: &[f64], _groups: GroupStream, thresholds: &mut Vec<f64>) {
        self.run(scores, thresholds)
    }
}

/// The step loop of a group-reading calibrator's [`Calibrator::run_grouped`]: for each
/// step, append q_{t-1} from `threshold_in`, then `update_in` with the step's groups.
pub fn run_grouped_by_step<C: Calibrator + ?Sized>(
    c: &mut C,
    scores: &[f64],
    groups: GroupStream,
    thresholds: &mut Vec<f64>,
) {
    thresholds.reserve(scores.len());
    for (t, &s) in scores.iter().enumerate() {
        let g = groups.step(t);
        thresholds.push(c.threshold_in(g));
        c.update_in(s, g);
    }
}

/// The group memberships of a stream of steps: step t belongs to the groups
/// `ids[t·per_step .. (t+1)·per_step]`, one per grouping (e.g. its speed bin and its
/// sigma bin; groupings may overlap, a step is in one group of each). Ids are global
/// over the groupings (grouping k's bins follow grouping k−1's), so two groupings never
/// share an id. With `per_step` 0 no step belongs to any group.
#[derive(Debug, Clone, Copy)]
pub struct GroupStream<'a> {
    ids: &'a [u32],
    per_step: usize,
}

impl<'a> GroupStream<'a> {
    /// `ids.len()` must be a multiple of `per_step` (a `per_step` of 0 takes no ids).
    pub fn new(ids: &'a [u32], per_step: usize) -> Self {
        debug_assert!(per_step == 0 && ids.is_empty() || ids.len().is_multiple_of(per_step.max(1)));
        Self { ids, per_step }
    }
    /// No groups at all.
    pub const NONE: GroupStream<'static> = GroupStream {
        ids: &[],
        per_step: 0,
    };
    /// Groups per step (the number of groupings).
    pub fn per_step(&self) -> usize {
        self.per_step
    }
    /// The groups of step t (empty when `per_step` is 0 or t is past the stream).
    #[inline]
    pub fn step(&self, t: usize) -> &'a [u32] {
        let k = self.per_step;
        self.ids.get(t * k..(t + 1) * k).unwrap_or(&[])
    }
}

/// The miss indicator e_t = 1{s_t > q}: covered means `s <= q` (inclusive), so an
/// infinite threshold always covers and a NaN score (never produced by the built-in
/// scores) counts as a miss.
#[inline]
pub fn is_miss(score: f64, threshold: f64) -> bool {
    // Written as a partial comparison on purpose: NaN compares as "not covered".
    score
        .partial_cmp(&threshold)
        .is_none_or(|o| o == std::cmp::Ordering::Greater)
}
