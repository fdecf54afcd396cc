//! Building blocks shared by the gradient-trained base models (not a plugin).
//!
//! Every model works on histories translated so that the last observed point is the
//! origin (whatever the dataset's frame) and divided by a scale measured on the
//! training split, and predicts futures in units of a second scale; both scales are
//! `*_no_train` variables of the model's var store, so checkpoints restore them.
use cuqds_contract::train::{with_seed, Batch};

use cuqds_contract::{PluginResult, Trajectories, D};
use tch::{nn, Kind, Tensor};

/// Normalisation constants (root-mean-square coordinate of histories relative to the
/// last observed point, and of futures relative to it), measured by [`Norm::fit`].
#[derive(Debug)]
pub struct Norm {
    pub hist: Tensor,
    pub fut: Tensor,
}

impl Norm {
    pub fn new(p: nn::Path) -> Self {
        Self {
            hist: p.ones_no_train("hist_scale", &[1]),
            fut: p.ones_no_train("future_scale", &[1]),
        }
    }

    /// Measure both scales on the training split (f64, then stored as f32).
    pub fn fit(&self, train: &Trajectories) -> PluginResult<()> {
        let (l, j) = (train.obs_len, train.pred_len);
        let (mut sh, mut nh, mut sf, mut nf) = (0.0f64, 0usize, 0.0f64, 0usize);
        for i in 0..train.len() {
            let h = train.history_of(i);
            let last = [h[(l - 1) * D], h[(l - 1) * D + 1]];
            for t in 0..l {
                for c in 0..D {
                    sh += (h[t * D + c] - last[c]).powi(2);
                }
            }
            nh += l * D;
            let f = train.future_of(i);
            for t in 0..j {
                for c in 0..D {
                    sf += (f[t * D + c] - last[c]).powi(2);
                }
            }
            nf += j * D;
        }
        // A floor keeps degenerate data (agents standing still) finite.
        let rms = |s: f64, n: usize| ((s / n.max(1) as f64).sqrt()).max(1e-3);
        tch::no_grad(|| {
            let _ = self.hist.shallow_clone().fill_(rms(sh, nh));
            let _ = self.fut.shallow_clone().fill_(rms(sf, nf));
        });
        Ok(())
    }

    /// `[B, L, 2]` history relative to its last point, scaled; and `[B, 1, 2]` the
    /// last point (added back to the predicted futures).
    pub fn input(&self, batch: &Batch) -> (Tensor, Tensor) {
        let last = batch.history.select(1, -1).unsqueeze(1);
        ((&batch.history - &last) / &self.hist, last)
    }

    /// `[B, K, J, 2]` predicted futures in metres from scaled offsets.
    ///
    /// (Adding a constant-velocity prior here was tried: every mode then starts at
    /// the same extrapolation, the winner-takes-all loss trains one mode at a time,
    /// and after 8 epochs minFDE6 was worse than without the prior.)
    pub fn output(&self, scaled: &Tensor, last: &Tensor) -> Tensor {
        scaled * &self.fut + last.unsqueeze(1)
    }
}

/// A stack of `Linear → ReLU` layers (`dims[0]` → … → `dims[n]`, ReLU after each).
pub fn mlp(p: nn::Path, dims: &[i64]) -> nn::Sequential {
    let mut s = nn::seq();
    for (i, w) in dims.windows(2).enumerate() {
        s = s
            .add(nn::linear(
                &p / format!("fc{i}"),
                w[0],
                w[1],
                Default::default(),
            ))
            .add_fn(|x| x.relu());
    }
    s
}

/// K regression heads (one linear map per mode, stored as one `[K·J·2, H]` matrix)
/// and a mode classifier.
#[derive(Debug)]
pub struct Heads {
    pub modes: nn::Linear,
    pub logits: nn::Linear,
    pub k: i64,
    pub j: i64,
}

impl Heads {
    pub fn new(p: nn::Path, hidden: i64, k: usize, j: usize) -> Self {
        let (k, j) = (k as i64, j as i64);
        Self {
            modes: nn::linear(&p / "modes", hidden, k * j * D as i64, Default::default()),
            logits: nn::linear(&p / "logits", hidden, k, Default::default()),
            k,
            j,
        }
    }
    /// `([B, K, J, 2]` scaled offsets, `[B, K]` logits) from `[B, H]` encodings.
    pub fn apply(&self, h: &Tensor) -> (Tensor, Tensor) {
        use tch::nn::Module;
        let b = h.size()[0];
        (
            self.modes.forward(h).view([b, self.k, self.j, D as i64]),
            self.logits.forward(h),
        )
    }
}

/// Build layers into `vs` with a seeded generator (random initialisation is a
/// function of `seed` alone).
pub fn seeded<T>(seed: u64, f: impl FnOnce() -> T) -> T {
    with_seed(seed, f)
}

/// "not prepared" error for a model whose layers do not exist yet.
pub fn unprepared(model: &str) -> cuqds_contract::PluginError {
    cuqds_contract::PluginError::runtime(format!(
        "model {model} has no weights yet: it must be trained (or loaded) before it predicts"
    ))
}

/// Check that a batch has the J the model was built for.
pub fn check_pred_len(batch: &Batch, j: i64, model: &str) -> PluginResult<()> {
    if batch.pred_len as i64 != j {
        return Err(cuqds_contract::PluginError::runtime(format!(
            "model {model} was built for {j} future steps, the data have {}",
            batch.pred_len
        )));
    }
    Ok(())
}

/// `[B, L, 4]`: scaled positions relative to the last point and scaled velocities
/// (the first step's velocity is zero), a per-step input for sequence encoders.
pub fn step_features(rel: &Tensor) -> Tensor {
    let l = rel.size()[1];
    let vel = rel.narrow(1, 1, l - 1) - rel.narrow(1, 0, l - 1);
    let first = Tensor::zeros_like(&rel.narrow(1, 0, 1));
    Tensor::cat(&[rel.shallow_clone(), Tensor::cat(&[first, vel], 1)], 2).to_kind(Kind::Float)
}

/// Observed steps averaged for the constant-velocity prior (as `constant_velocity`'s
/// `window`; averaging damps the observation noise of the last displacement).
pub const CV_WINDOW: i64 = 4;

/// `[B, J, 2]` constant-velocity extrapolation relative to the last observed point:
/// step t (1-based) is t · v with v the mean displacement over the last
/// `CV_WINDOW` observed steps (fewer if the history is shorter).
pub fn cv_prior(history: &Tensor, pred_len: usize) -> Tensor {
    let l = history.size()[1];
    if l < 2 {
        let b = history.size()[0];
        return Tensor::zeros(
            [b, pred_len as i64, D as i64],
            (Kind::Float, history.device()),
        );
    }
    let w = CV_WINDOW.min(l - 1);
    let v = (history.select(1, l - 1) - history.select(1, l - 1 - w)) / w as f64; // [B, 2]
    let t = Tensor::arange_start(1, pred_len as i64 + 1, (Kind::Float, history.device()))
        .view([1, -1, 1]);
    v.unsqueeze(1) * t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cv_prior_extrapolates_the_mean_recent_velocity() {
        // x = 0, 1, 2, 3, 5 (last displacement 2, mean over the last 4 steps 1.25)
        let h = Tensor::from_slice(&[0.0f32, 0.0, 1.0, 0.0, 2.0, 0.0, 3.0, 0.0, 5.0, 0.0])
            .view([1, 5, 2]);
        let p = Vec::<f32>::try_from(cv_prior(&h, 2).flatten(0, -1)).unwrap();
        assert_eq!(p, vec![1.25, 0.0, 2.5, 0.0]);
    }

    #[test]
    fn norm_measures_rms_relative_to_the_last_point() {
        let mut t = Trajectories::new(2, 1, 0.1);
        t.scene_names = vec!["s".into()];
        t.ids.push(0);
        t.scene.push(0);
        t.timestamp.push(0.0);
        // history (3, 4) then (5, 4): offsets (-2, 0), (0, 0); future (5, 8): (0, 4)
        t.history.extend([3.0, 4.0, 5.0, 4.0]);
        t.future.extend([5.0, 8.0]);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let n = Norm::new(vs.root());
        n.fit(&t).unwrap();
        assert_eq!(n.hist.double_value(&[0]), 1.0); // sqrt(4 / 4)
        assert!((n.fut.double_value(&[0]) - 8f64.sqrt()).abs() < 1e-6); // sqrt(16 / 2)
    }
}
