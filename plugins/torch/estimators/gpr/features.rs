//! `gpr`'s inputs: flattened, standardised histories (`standardise`) and, with
//! `scale_features`, the two globally standardised scale features that per-sample
//! standardisation removes — log of the last displacement (speed) and log of the mean
//! second difference (roughness). One path serves the whole-stream inputs (fit, sigma)
//! and the minibatches of joint training alike.
use super::f64s;
use super::params::{Resolved, Standardise};
use cuqds_contract::{Trajectories, D};
use tch::{Device, Kind, Tensor};

/// Offset inside the log of the scale features (metres per step).
const SCALE_OFFSET: f64 = 1e-2;

/// Mean and std of the two scale features over the training inputs.
type ScaleStats = ([f64; 2], [f64; 2]);

/// The input map x(history) and the training statistics it standardises with.
pub struct Features {
    standardise: Standardise,
    eps: f64,
    scale_features: bool,
    /// Per-feature mean and std of the flattened training histories (`global`).
    global: Option<(Vec<f64>, Vec<f64>)>,
    scale_stats: Option<ScaleStats>,
}

impl Features {
    /// The map before any statistics are known (`fit` sets them).
    pub fn new(r: &Resolved) -> Self {
        Features {
            standardise: r.standardise,
            eps: r.std_eps,
            scale_features: r.scale_features,
            global: None,
            scale_stats: None,
        }
    }

    /// Take the statistics the map needs from the training sample `train`.
    pub fn fit(&mut self, train: &Trajectories) {
        let (n, l) = (train.len(), train.obs_len);
        if self.standardise == Standardise::Global {
            self.global = Some(column_stats(&train.history, l * D));
        }
        if self.scale_features {
            let h = Tensor::from_slice(&train.history).view([n as i64, l as i64, D as i64]);
            let (mean, std) = column_stats(&f64s(&raw_scale_features(&h)), 2);
            self.scale_stats = Some(([mean[0], mean[1]], [std[0].max(1e-6), std[1].max(1e-6)]));
        }
    }

    /// The inputs `[N, F]` f64 of a whole stream (F = L·D, + 2 scale features), on
    /// `device`.
    pub fn of(&self, data: &Trajectories, device: Device) -> Tensor {
        let shape = [data.len() as i64, data.obs_len as i64, D as i64];
        self.of_batch(
            &Tensor::from_slice(&data.history)
                .view(shape)
                .to_device(device),
        )
    }

    /// The inputs `[B, F]` f64 of histories `[B, L, 2]` (any float kind and device).
    /// Standardisation runs on the host, in f64 and in time order ([`standardise`]):
    /// libtorch's reductions round differently, and the golden sigma of `variant:
    /// paper` pins these values.
    pub fn of_batch(&self, history: &Tensor) -> Tensor {
        let h = history.to_kind(Kind::Double);
        let (b, l) = (h.size()[0], h.size()[1] as usize);
        let global = self.global.as_ref();
        let x = standardise(&f64s(&h), l, self.standardise, self.eps, global);
        let x = Tensor::from_slice(&x).view([b, -1]).to_device(h.device());
        if self.scale_features {
            Tensor::cat(&[x, self.scale_features(&h)], 1)
        } else {
            x
        }
    }

    /// `[B, 2]` standardised scale features of histories `[B, L, 2]`.
    fn scale_features(&self, h: &Tensor) -> Tensor {
        let s = raw_scale_features(h);
        match &self.scale_stats {
            Some((mean, std)) => {
                let dev = s.device();
                (s - Tensor::from_slice(mean).to_device(dev))
                    / Tensor::from_slice(std).to_device(dev)
            }
            None => s,
        }
    }
}

/// Standardise flattened histories `[N, L·D]` (module docs: `standardise`).
pub fn standardise(
    hist: &[f64],
    l: usize,
    mode: Standardise,
    eps: f64,
    global: Option<&(Vec<f64>, Vec<f64>)>,
) -> Vec<f64> {
    let f = l * D;
    let mut out = hist.to_vec();
    match (mode, global) {
        (Standardise::PerSample, _) => {
            for row in out.chunks_exact_mut(f) {
                for d in 0..D {
                    let mean = (0..l).map(|t| row[t * D + d]).sum::<f64>() / l as f64;
                    let var =
                        (0..l).map(|t| (row[t * D + d] - mean).powi(2)).sum::<f64>() / l as f64;
                    let s = var.sqrt() + eps;
                    for t in 0..l {
                        // A constant coordinate (s = 0 only when eps = 0) maps to 0, not NaN.
                        row[t * D + d] = if s > 0.0 {
                            (row[t * D + d] - mean) / s
                        } else {
                            0.0
                        };
                    }
                }
            }
        }
        (Standardise::Global, Some((mean, std))) => {
            for row in out.chunks_exact_mut(f) {
                for (k, v) in row.iter_mut().enumerate() {
                    *v = (*v - mean[k]) / (std[k] + eps);
                }
            }
        }
        _ => {}
    }
    out
}

/// Feature means and stds over rows (for `standardise: global`).
fn column_stats(x: &[f64], f: usize) -> (Vec<f64>, Vec<f64>) {
    let n = (x.len() / f).max(1) as f64;
    let mut mean = vec![0.0; f];
    for row in x.chunks_exact(f) {
        for (m, v) in mean.iter_mut().zip(row) {
            *m += v / n;
        }
    }
    let mut var = vec![0.0; f];
    for row in x.chunks_exact(f) {
        for k in 0..f {
            var[k] += (row[k] - mean[k]).powi(2) / n;
        }
    }
    (mean, var.into_iter().map(f64::sqrt).collect())
}

/// `[B, 2]` f64, before standardisation: ln(offset + |x_{L−1} − x_{L−2}|) and
/// ln(offset + mean_t |x_{t+1} − 2 x_t + x_{t−1}|) of histories `[B, L, 2]`.
pub fn raw_scale_features(history: &Tensor) -> Tensor {
    let h = history.to_kind(Kind::Double);
    let l = h.size()[1];
    let norm = |t: Tensor| t.square().sum_dim_intlist(-1, false, Kind::Double).sqrt();
    // Too short a history for a difference: 0 (the log offset alone).
    let zero = || Tensor::zeros([h.size()[0]], (Kind::Double, h.device()));
    let last = if l >= 2 {
        norm(h.select(1, l - 1) - h.select(1, l - 2))
    } else {
        zero()
    };
    let rough = if l >= 3 {
        let d2 = h.narrow(1, 2, l - 2) - h.narrow(1, 1, l - 2) * 2.0 + h.narrow(1, 0, l - 2);
        norm(d2).mean_dim(1, false, Kind::Double)
    } else {
        zero()
    };
    Tensor::stack(
        &[(last + SCALE_OFFSET).log(), (rough + SCALE_OFFSET).log()],
        1,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_sample_standardisation() {
        let h = [0.0, 10.0, 2.0, 10.0];
        let s = standardise(&h, 2, Standardise::PerSample, 0.0, None);
        assert_eq!(s, vec![-1.0, 0.0, 1.0, 0.0]);
    }
}
