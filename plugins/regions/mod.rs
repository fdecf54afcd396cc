//! Prediction regions (SPEC §4, issue 18): `region(q) = {y : s(x, y) <= q}` with an area
//! per future step in m². One file per region, named like its YAML name; `common.rs`,
//! `covariance.rs` and `union.rs` are shared helpers, not plugins.
//!
//! The stream functions below are what the harness calls: fit once on the validation
//! stream, then score both streams and take the areas at the calibrated thresholds
//! (all in parallel over samples: regions are pure once fitted).
use cuqds_contract::{Region, StreamView};

cuqds_contract::registry!(pub static REGIONS: "region", dyn Region = [
    r#box,
    tube,
    r#final,
    ellipse,
    modes,
    weighted,
]);

pub mod common;
pub mod covariance;
pub mod union;

#[cfg(test)]
mod suite;
#[cfg(test)]
pub(crate) mod testkit;

/// s(x_t, y_t) for every sample of a stream, in stream order.
pub fn score_stream(region: &dyn Region, stream: &StreamView) -> Vec<f64> {
    use rayon::prelude::*;
    (0..stream.len())
        .into_par_iter()
        .map(|i| region.score(&stream.sample(i), stream.truth(i)))
        .collect()
}

/// The per-step scores of every sample, `[N, J]` row-major: point j of sample i lies in
/// its step-j region at threshold q exactly when `out[i * J + j] <= q`.
pub fn step_score_stream(region: &dyn Region, stream: &StreamView) -> Vec<f64> {
    per_sample_rows(stream, |i, row| {
        region.step_scores(&stream.sample(i), stream.truth(i), row)
    })
}

/// The area in m² of every sample's step-j region at its threshold `thresholds[i]`
/// (the calibrator's q_{t-1}), `[N, J]` row-major. `+inf` where q is infinite or the
/// region leaves a step free; `thresholds` has one entry per sample.
pub fn area_stream(region: &dyn Region, stream: &StreamView, thresholds: &[f64]) -> Vec<f64> {
    per_sample_rows(stream, |i, row| {
        region.area(&stream.sample(i), thresholds[i], row)
    })
}

fn per_sample_rows(stream: &StreamView, f: impl Fn(usize, &mut [f64]) + Sync) -> Vec<f64> {
    use rayon::prelude::*;
    let j = stream.pred_len();
    let mut out = vec![0.0; stream.len() * j];
    if j > 0 {
        out.par_chunks_mut(j)
            .enumerate()
            .for_each(|(i, row)| f(i, row));
    }
    out
}
