//! Stage `record`: per cell of a group, the accuracy metrics (cached per set of k),
//! the calibration of its region's score by its calibrator (each region fitted on the
//! validation stream once per group, its scores cached), the calibration,
//! uncertainty-quality and region metrics (SPEC §7, [`metrics::uq`],
//! [`metrics::region`]), and the hand-over to the [`CellSink`].
use super::calibrate::{calibrate_grouped, group_metrics, groups, Calibration};
use super::infer::Inference;
use super::{CellSink, GroupCtx};
use crate::config::Cell;
use crate::error::Result;
use crate::metrics::{self, Metrics, StepAccuracy};
use cuqds_contract::{DatasetInfo, PluginSpec, Region, Sigmas, StreamView, Trajectories};
use cuqds_plugins::regions::{area_stream, score_stream, step_score_stream};
use cuqds_plugins::{CALIBRATORS, REGIONS};
use std::sync::Arc;

/// What the test stream of one cell produced.
#[derive(Debug, Clone)]
pub struct CellResult {
    pub cell: Cell,
    pub metrics: Metrics,
    /// Calibrator wall time per test step, nanoseconds (not part of `summary.json`,
    /// which must be reproducible byte for byte).
    pub ns_per_step: Option<f64>,
    pub info: Arc<DatasetInfo>,
    /// Coverage by sigma and by speed quintile (`result.json` only); `None` without
    /// an estimator.
    pub strata: Option<metrics::uq::Strata>,
    /// Coverage of each future step j (point j in the step-j region), `result.json`
    /// only; `None` without an estimator.
    pub per_horizon: Option<Vec<f64>>,
}

/// Per-step output of one cell (SPEC §8 `steps.parquet`).
pub struct StepColumns<'a> {
    pub data: &'a Trajectories,
    pub sigma: Option<&'a Sigmas>,
    pub thresholds: Option<&'a [f64]>,
    pub scores: Option<&'a [f64]>,
    /// `[N, J]`: the area in m² of each step's region at q_{t-1}.
    pub areas: Option<&'a [f64]>,
    /// Six samples with their calibrated regions, for the gallery plot.
    pub gallery: Option<&'a super::gallery::Gallery>,
    pub accuracy: &'a StepAccuracy,
}

/// A region of the group, fitted on the validation stream, with its score streams.
struct Scored {
    spec: PluginSpec,
    region: Box<dyn Region>,
    val: Vec<f64>,
    test: Vec<f64>,
    /// `[N_test, J]` per-step scores (coverage per horizon).
    test_steps: Vec<f64>,
}

/// Values shared by the cells of a group, computed on first use.
#[derive(Default)]
struct Shared {
    accuracy: Vec<(Vec<usize>, StepAccuracy)>,
    scores: Vec<Scored>,
    /// Retention of the top-mode ADE by sigma (independent of region and calibrator).
    retention: Option<Metrics>,
}

pub(super) fn record(
    ctx: &GroupCtx,
    inf: &Inference,
    sink: &dyn CellSink,
    bar: &indicatif::ProgressBar,
) -> Result<Vec<CellResult>> {
    let mut shared = Shared::default();
    let mut results = Vec::with_capacity(ctx.cells.len());
    for cell in &ctx.cells {
        super::interrupt::check()?;
        results.push(record_cell(ctx, cell, inf, &mut shared, sink)?);
        bar.inc(1);
    }
    Ok(results)
}

fn record_cell(
    ctx: &GroupCtx,
    cell: &Cell,
    inf: &Inference,
    shared: &mut Shared,
    sink: &dyn CellSink,
) -> Result<CellResult> {
    let c = &cell.config;
    let ai = shared.accuracy_of(inf, &c.metrics.ks);
    let si = shared.scores_of(ctx, cell, inf)?;
    let mut m = metrics::accuracy_metrics(&shared.accuracy[ai].1, c.metrics.miss_threshold);
    let mut calibration: Option<(Calibration, &[f64], Vec<f64>)> = None;
    let mut gallery = None;
    let mut strata = None;
    let mut per_horizon = None;
    if let (Some(si), Some(sigma)) = (si, &inf.test.sigma) {
        let retention = shared.retention(inf, sigma);
        let mut cal = ctx.plugin("calibrator", &c.calibrator, c, |s, b| {
            CALIBRATORS.build(s, b)
        })?;
        let scored = &shared.scores[si];
        let ts = &scored.test;
        // Groups (SPEC §6) from inputs and sigma only; none configured: `calibrate`.
        let groups = match (&c.groups[..], &inf.val.sigma) {
            ([], _) | (_, None) => None,
            (specs, Some(sv)) => Some(groups(specs, (inf.val.data, sv), (inf.test.data, sigma))),
        };
        let q = calibrate_grouped(
            &c.calibrator.name,
            cal.as_mut(),
            &scored.val,
            ts,
            groups.as_ref(),
        )?;
        m.extend(metrics::calibration_metrics(&metrics::CalibrationInput {
            alpha: c.alpha,
            scores: ts,
            thresholds: &q.thresholds,
            sigma,
            sq_res: &inf.sq_res,
            pred_len: inf.test.data.pred_len,
            change_points: &inf.info.change_points,
        }));
        let (uq, st) = metrics::uq::uq_metrics(&metrics::uq::UqInput {
            alpha: c.alpha,
            data: inf.test.data,
            preds: &inf.test.preds,
            sigma,
            scores: ts,
            thresholds: &q.thresholds,
        });
        m.extend(uq);
        let view = stream_view(inf.test.data, &inf.test.preds, sigma);
        let areas = area_stream(scored.region.as_ref(), &view, &q.thresholds);
        m.extend(area_metrics(&areas, &q.thresholds, view.pred_len()));
        let j = view.pred_len();
        let per = metrics::region::coverage_per_horizon(&scored.test_steps, &q.thresholds, j);
        m.extend(metrics::region::horizon_metrics(&per, c.alpha));
        per_horizon = Some(per);
        m.extend(retention);
        if let Some(g) = &groups {
            m.extend(group_metrics(g, c.alpha, ts, &q.thresholds));
        }
        strata = Some(st);
        let (data, preds) = (inf.test.data, &inf.test.preds);
        gallery = Some(super::gallery::gallery(
            scored.region.as_ref(),
            data,
            preds,
            sigma,
            &q.thresholds,
        ));
        calibration = Some((q, ts, areas));
    }
    let result = CellResult {
        cell: cell.clone(),
        metrics: m,
        ns_per_step: calibration.as_ref().map(|(q, _, _)| q.ns_per_step),
        info: inf.info.clone(),
        strata,
        per_horizon,
    };
    let steps = StepColumns {
        data: inf.test.data,
        sigma: inf.test.sigma.as_ref(),
        thresholds: calibration
            .as_ref()
            .map(|(q, _, _)| q.thresholds.as_slice()),
        scores: calibration.as_ref().map(|(_, s, _)| *s),
        areas: calibration.as_ref().map(|(_, _, a)| a.as_slice()),
        gallery: gallery.as_ref(),
        accuracy: &shared.accuracy[ai].1,
    };
    sink.cell_done(&result, steps)?;
    Ok(result)
}

impl Shared {
    /// Index of the per-step accuracy for `ks`, computed on first use.
    fn accuracy_of(&mut self, inf: &Inference, ks: &[usize]) -> usize {
        if let Some(i) = self.accuracy.iter().position(|(k, _)| k == ks) {
            return i;
        }
        let acc = metrics::accuracy(inf.test.data, &inf.test.preds, ks);
        self.accuracy.push((ks.to_vec(), acc));
        self.accuracy.len() - 1
    }

    /// Index of the fitted region of the cell and its score streams, computed on
    /// first use; `None` when the group has no sigma (estimator `none`: nothing to
    /// calibrate). The region is fitted on the validation stream only.
    fn scores_of(&mut self, ctx: &GroupCtx, cell: &Cell, inf: &Inference) -> Result<Option<usize>> {
        let c = &cell.config;
        let (Some(sv), Some(st)) = (&inf.val.sigma, &inf.test.sigma) else {
            return Ok(None);
        };
        if let Some(i) = self.scores.iter().position(|s| s.spec == c.region) {
            return Ok(Some(i));
        }
        let mut region = ctx.plugin("region", &c.region, c, |s, b| REGIONS.build(s, b))?;
        let val = stream_view(inf.val.data, &inf.val.preds, sv);
        let test = stream_view(inf.test.data, &inf.test.preds, st);
        region.fit(&val)?;
        self.scores.push(Scored {
            spec: c.region.clone(),
            val: score_stream(region.as_ref(), &val),
            test: score_stream(region.as_ref(), &test),
            test_steps: step_score_stream(region.as_ref(), &test),
            region,
        });
        Ok(Some(self.scores.len() - 1))
    }

    /// `retention_auc` of the group's test stream, computed once.
    fn retention(&mut self, inf: &Inference, sigma: &Sigmas) -> Metrics {
        self.retention
            .get_or_insert_with(|| {
                let data = inf.test.data;
                let ade: Vec<f64> = (0..data.len())
                    .map(|i| {
                        let top = inf.test.preds.mode(i, inf.test.preds.top_mode(i));
                        metrics::ade_fde(top, data.future_of(i)).0
                    })
                    .collect();
                let s: Vec<f64> = (0..data.len()).map(|i| sigma.scalar(i)).collect();
                metrics::region::retention_metrics(&s, &ade)
            })
            .clone()
    }
}

fn stream_view<'a>(
    data: &'a Trajectories,
    preds: &'a cuqds_contract::Predictions,
    sigma: &'a Sigmas,
) -> StreamView<'a> {
    StreamView { data, preds, sigma }
}

/// Area and per-horizon coverage of one cell (SPEC §7, region size).
fn area_metrics(areas: &[f64], q: &[f64], j: usize) -> Metrics {
    metrics::region::area_metrics(areas, q, j)
}
