//! The region gallery's data (issue 18, SPEC §8 plots): for every calibrated cell, six
//! test samples at fixed quantiles of sigma, each with its history, truth, modes and
//! the cell's calibrated region at three future steps (a third, two thirds and all of
//! the horizon), as primitive shapes ([`Region::shapes`]). Written as
//! `cells/<id>/gallery.json`; `cuqds plot` draws it (`plots/gallery-NN.svg`), so the
//! figure can be redrawn from the run directory alone.
//!
//! The samples depend only on the group's sigma, so every region and calibrator of a
//! group shows the same six agents, side by side.
use cuqds_contract::{Predictions, Region, Shape, Sigmas, StreamView, Trajectories, D};
use serde::{Deserialize, Serialize};

/// Quantiles of the test stream's sigma at which the samples are taken.
pub const SIGMA_QUANTILES: [f64; 6] = [0.05, 0.25, 0.5, 0.75, 0.95, 0.99];

/// A primitive shape of a region (the contract's [`Shape`], as a record).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ShapeRecord {
    Ellipse {
        centre: [f64; 2],
        semi: [f64; 2],
        angle: f64,
    },
    Rect {
        centre: [f64; 2],
        half: [f64; 2],
        angle: f64,
    },
    Plane,
}

impl From<Shape> for ShapeRecord {
    fn from(s: Shape) -> Self {
        match s {
            Shape::Ellipse {
                centre,
                semi,
                angle,
            } => ShapeRecord::Ellipse {
                centre,
                semi,
                angle,
            },
            Shape::Rect {
                centre,
                half,
                angle,
            } => ShapeRecord::Rect {
                centre,
                half,
                angle,
            },
            Shape::Plane => ShapeRecord::Plane,
        }
    }
}

/// One sample of the gallery.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GallerySample {
    /// Test step (index in the stream) and the sigma quantile it was taken at.
    pub step: usize,
    pub sigma_quantile: f64,
    pub sigma: f64,
    /// The calibrated threshold q_{t-1} of the cell at that step (`None`: infinite).
    pub q: Option<f64>,
    pub history: Vec<[f64; 2]>,
    pub truth: Vec<[f64; 2]>,
    /// The K modes (J points each) and their probabilities.
    pub modes: Vec<Vec<[f64; 2]>>,
    pub probs: Vec<f64>,
    /// (future step j, the step-j region as shapes).
    pub regions: Vec<(usize, Vec<ShapeRecord>)>,
}

/// `cells/<id>/gallery.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gallery {
    pub dt: f64,
    pub samples: Vec<GallerySample>,
}

fn points(v: &[f64]) -> Vec<[f64; 2]> {
    v.chunks_exact(D).map(|p| [p[0], p[1]]).collect()
}

/// The test steps at [`SIGMA_QUANTILES`] of the (scalar) sigma, ties in stream order.
pub fn pick(sigma: &Sigmas, n: usize) -> Vec<(usize, f64)> {
    if n == 0 {
        return Vec::new();
    }
    let mut idx: Vec<usize> = (0..n).collect();
    idx.sort_by(|&a, &b| sigma.scalar(a).total_cmp(&sigma.scalar(b)));
    SIGMA_QUANTILES
        .iter()
        .map(|&p| (idx[((p * (n - 1) as f64).round() as usize).min(n - 1)], p))
        .collect()
}

/// The gallery of one cell: its fitted `region` at its thresholds `q`.
pub fn gallery(
    region: &dyn Region,
    data: &Trajectories,
    preds: &Predictions,
    sigma: &Sigmas,
    q: &[f64],
) -> Gallery {
    let view = StreamView { data, preds, sigma };
    let j = data.pred_len;
    let steps: Vec<usize> = [j / 3, 2 * j / 3, j]
        .iter()
        .map(|s| s.saturating_sub(1))
        .collect();
    let samples = pick(sigma, data.len())
        .into_iter()
        .map(|(i, p)| {
            let s = view.sample(i);
            let regions = steps
                .iter()
                .map(|&step| {
                    let mut out = Vec::new();
                    region.shapes(&s, q[i], step, &mut out);
                    (step, out.into_iter().map(ShapeRecord::from).collect())
                })
                .collect();
            GallerySample {
                step: i,
                sigma_quantile: p,
                sigma: sigma.scalar(i),
                q: q[i].is_finite().then_some(q[i]),
                history: points(data.history_of(i)),
                truth: points(data.future_of(i)),
                modes: (0..s.k()).map(|k| points(s.mode(k))).collect(),
                probs: s.probs.to_vec(),
                regions,
            }
        })
        .collect();
    Gallery {
        dt: data.dt,
        samples,
    }
}
