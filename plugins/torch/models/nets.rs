//! Building blocks shared by the gradient-trained base models (not a plugin).
//!
//! Every model works on histories translated so that the last observed point is the
//! origin (whatever the dataset's frame) and divided by a scale measured on the
//! training split, and predicts futures in units of a second scale; both scales are
//! `*_no_train` variables of the model's var store, so checkpoints restore them.
use cuqds_contract_torch::train::{with_seed, Batch};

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

    /// `[B, K, J, 2]` predicted futures in metres from scaled offsets (no prior).
    pub fn output(&self, scaled: &Tensor, last: &Tensor) -> Tensor {
        scaled * &self.fut + last.unsqueeze(1)
    }

    /// The two scales as f64 (history, future).
    pub fn scales(&self) -> (f64, f64) {
        (self.hist.double_value(&[0]), self.fut.double_value(&[0]))
    }
}

/// The output prior of the neural models: constant velocity plus K **anchors**.
///
/// Each mode predicts a correction to `constant-velocity extrapolation + anchor_k`,
/// where the anchors are the K k-means centroids of the training futures' residuals
/// to constant velocity (in future-scale units, stored as the `*_no_train` variable
/// `anchors.anchors` `[K, J, 2]`, so checkpoints restore them). Why: with a bare
/// constant-velocity prior every mode starts at the same trajectory, the
/// winner-takes-all loss then trains one mode at a time and the others stay dead
/// (measured: minFDE6 worse than without a prior); without any prior the networks
/// must learn the speed-proportional extrapolation themselves, which the smaller
/// ones (`linear` trained by gradient, `transformer`) did not manage in 8 epochs.
/// Distinct, data-supported anchors give each mode its own region from the first
/// step (the anchor idea of MultiPath, applied to residuals of a physical prior).
#[derive(Debug)]
pub struct Prior {
    pub anchors: Tensor,
}

/// Samples k-means runs on (anchors, `linear`'s start): an evenly strided subset of
/// larger training splits, since centroids of 50,000 samples are as good a start
/// as those of all of them and k-means is O(n·K·dims) per round.
pub const KMEANS_SAMPLES: usize = 50_000;

/// `0, s, 2s, …` below `n`, with the smallest stride s that keeps at most `cap` rows.
pub fn strided_rows(n: usize, cap: usize) -> Vec<i64> {
    let stride = n.div_ceil(cap.max(1)).max(1);
    (0..n).step_by(stride).map(|i| i as i64).collect()
}

impl Prior {
    pub fn new(p: nn::Path, k: usize, j: usize) -> Self {
        Self {
            anchors: p.zeros_no_train("anchors", &[k as i64, j as i64, D as i64]),
        }
    }

    /// Place the anchors on the training split (`norm` must be fitted already).
    pub fn fit(&self, train: &Trajectories, norm: &Norm, seed: u64) -> PluginResult<()> {
        let (k, j) = (self.anchors.size()[0] as usize, train.pred_len);
        let (_, fs) = norm.scales();
        let rows = strided_rows(train.len(), KMEANS_SAMPLES);
        let mut r = Vec::with_capacity(rows.len() * j * D);
        for i in rows.into_iter().map(|i| i as usize) {
            let h = train.history_of(i);
            let v = cv_velocity(h, train.obs_len);
            let last = [h[(train.obs_len - 1) * D], h[(train.obs_len - 1) * D + 1]];
            let f = train.future_of(i);
            for t in 0..j {
                for c in 0..D {
                    r.push((f[t * D + c] - last[c] - (t + 1) as f64 * v[c]) / fs);
                }
            }
        }
        let centroids = kmeans(&r, j * D, k, seed, 30);
        let c32: Vec<f32> = centroids.iter().map(|&x| x as f32).collect();
        tch::no_grad(|| {
            let src = Tensor::from_slice(&c32)
                .view([k as i64, j as i64, D as i64])
                .to_device(self.anchors.device());
            self.anchors.shallow_clone().copy_(&src);
        });
        Ok(())
    }

    /// `[B, K, J, 2]` futures in metres: `(scaled + anchors) · future_scale` plus the
    /// constant-velocity extrapolation of the (unscaled) history plus the last point.
    pub fn apply(&self, scaled: &Tensor, batch: &Batch, norm: &Norm) -> Tensor {
        let j = self.anchors.size()[1] as usize;
        let last = batch.history.select(1, -1).unsqueeze(1); // [B, 1, 2]
        let base = cv_prior(&batch.history, j) + &last; // [B, J, 2]
        (scaled + &self.anchors) * &norm.fut + base.unsqueeze(1)
    }

    /// `[B, K, J, 2]` anchors in metres, to add to positions built elsewhere.
    pub fn offsets(&self, norm: &Norm) -> Tensor {
        (&self.anchors * &norm.fut).unsqueeze(0)
    }
}

/// The constant-velocity step (metres per step) of one flattened `[L, 2]` history, as
/// [`cv_prior`] computes it.
pub fn cv_velocity(h: &[f64], l: usize) -> [f64; 2] {
    if l < 2 {
        return [0.0, 0.0];
    }
    let w = (CV_WINDOW as usize).min(l - 1);
    let (a, b) = ((l - 1) * D, (l - 1 - w) * D);
    [(h[a] - h[b]) / w as f64, (h[a + 1] - h[b + 1]) / w as f64]
}

/// Lloyd's k-means on the rows of `x` (`[n, d]`, row-major), f64, with k-means++
/// seeding from `seed`: `[k, d]` centroids, deterministic for the same input and
/// seed. A cluster that empties keeps its previous centroid; with fewer distinct rows
/// than `k` some centroids coincide. `n = 0` gives zeros.
pub fn kmeans(x: &[f64], d: usize, k: usize, seed: u64, iters: usize) -> Vec<f64> {
    use rand::{Rng, SeedableRng};
    let n = x.len().checked_div(d).unwrap_or(0);
    let mut c = vec![0.0; k * d];
    if n == 0 || k == 0 {
        return c;
    }
    let row = |i: usize| &x[i * d..(i + 1) * d];
    let dist = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(p, q)| (p - q) * (p - q)).sum::<f64>();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // k-means++: the first centroid uniformly, then each with probability ∝ D².
    let first = rng.random_range(0..n);
    c[..d].copy_from_slice(row(first));
    let mut best: Vec<f64> = (0..n).map(|i| dist(row(i), &c[..d])).collect();
    for m in 1..k {
        let total: f64 = best.iter().sum();
        let pick = if total > 0.0 {
            let mut u = rng.random::<f64>() * total;
            let mut pick = n - 1;
            for (i, &b) in best.iter().enumerate() {
                if u < b {
                    pick = i;
                    break;
                }
                u -= b;
            }
            pick
        } else {
            rng.random_range(0..n)
        };
        c[m * d..(m + 1) * d].copy_from_slice(row(pick));
        for (i, b) in best.iter_mut().enumerate() {
            *b = b.min(dist(row(i), &c[m * d..(m + 1) * d]));
        }
    }
    let mut assign = vec![usize::MAX; n];
    for _ in 0..iters {
        let mut changed = false;
        for (i, a) in assign.iter_mut().enumerate() {
            let (mut bi, mut bd) = (0, f64::INFINITY);
            for m in 0..k {
                let dd = dist(row(i), &c[m * d..(m + 1) * d]);
                if dd < bd {
                    (bi, bd) = (m, dd);
                }
            }
            changed |= *a != bi;
            *a = bi;
        }
        if !changed {
            break;
        }
        let mut sum = vec![0.0; k * d];
        let mut cnt = vec![0usize; k];
        for (i, &a) in assign.iter().enumerate() {
            cnt[a] += 1;
            for (s, v) in sum[a * d..(a + 1) * d].iter_mut().zip(row(i)) {
                *s += v;
            }
        }
        for m in 0..k {
            if cnt[m] > 0 {
                for t in 0..d {
                    c[m * d + t] = sum[m * d + t] / cnt[m] as f64;
                }
            }
        }
    }
    c
}

/// What every gradient-trained model keeps besides its hyper-parameters: the var
/// store, the seed of its initialisation, and its layers once `prepare` has seen the
/// data (L and J are only known then). [`core_var_store!`] implements
/// `TrainableModel::var_store{,_mut}` from a field `core`.
pub struct Core<N> {
    pub vs: nn::VarStore,
    seed: u64,
    name: &'static str,
    net: Option<N>,
}

impl<N> Core<N> {
    /// `name` is the model's YAML name (for errors).
    pub fn new(name: &'static str, seed: u64) -> Self {
        Self {
            vs: nn::VarStore::new(tch::Device::Cpu),
            seed,
            name,
            net: None,
        }
    }
    pub fn seed(&self) -> u64 {
        self.seed
    }
    /// The model's YAML name.
    pub fn name(&self) -> &'static str {
        self.name
    }
    /// The layers; built by `build(root of the var store)` inside [`seeded`] on the
    /// first call, returned as they are afterwards.
    pub fn build_once(&mut self, build: impl FnOnce(nn::Path) -> N) -> &N {
        let Self { vs, seed, net, .. } = self;
        net.get_or_insert_with(|| seeded(*seed, || build(vs.root())))
    }
    /// The layers, or the error of a model that was never prepared.
    pub fn net(&self) -> PluginResult<&N> {
        self.net.as_ref().ok_or_else(|| unprepared(self.name))
    }
}

/// `fn var_store` / `fn var_store_mut` of a `TrainableModel` whose [`Core`] is the
/// field `core`.
macro_rules! core_var_store {
    () => {
        fn var_store(&self) -> &tch::nn::VarStore {
            &self.core.vs
        }
        fn var_store_mut(&mut self) -> &mut tch::nn::VarStore {
            &mut self.core.vs
        }
    };
}
pub(crate) use core_var_store;

/// Fit the normalisation scales, then the anchors (seeded from the model's seed), on
/// the training split: the data-dependent constants of [`Norm`] and [`Prior`].
pub fn fit_scales_and_anchors(
    norm: &Norm,
    prior: &Prior,
    train: &Trajectories,
    model_seed: u64,
) -> PluginResult<()> {
    norm.fit(train)?;
    prior.fit(
        train,
        norm,
        cuqds_contract_torch::train::derive_seed(model_seed, "anchors"),
    )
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
            modes: nn::linear(&p / "modes", hidden, k * j * D as i64, zero_init()),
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

/// A linear layer that starts at zero (weights and bias): the last layer of every
/// regression output, so that each mode starts exactly at its prior (constant
/// velocity + its anchor) instead of at a random offset of about one future scale.
pub fn zero_init() -> nn::LinearConfig {
    nn::LinearConfig {
        ws_init: nn::Init::Const(0.0),
        bs_init: Some(nn::Init::Const(0.0)),
        bias: true,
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
/// × [`velocity_gain`] (the first step's velocity is zero), a per-step input for
/// sequence encoders.
pub fn step_features(rel: &Tensor) -> Tensor {
    let l = rel.size()[1];
    let vel = (rel.narrow(1, 1, l - 1) - rel.narrow(1, 0, l - 1)) * velocity_gain(l);
    let first = Tensor::zeros_like(&rel.narrow(1, 0, 1));
    Tensor::cat(&[rel.shallow_clone(), Tensor::cat(&[first, vel], 1)], 2).to_kind(Kind::Float)
}

/// L − 1: a per-step displacement times this is the distance the velocity covers over
/// the whole history, of the same order as the scaled positions (RMS ≈ 1). Why: the
/// raw per-step velocity is about 1/L of the position scale, the gates and tanh of
/// a GRU (and the attention logits) then start out ignoring it, and Adam, whose steps
/// are about `lr` in absolute size, needs thousands of steps to grow the weights:
/// measured, `gru` needed 30 epochs to beat constant velocity without the gain.
pub fn velocity_gain(obs_len: i64) -> f64 {
    (obs_len - 1).max(1) as f64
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
    fn kmeans_finds_separated_clusters_deterministically() {
        // Two tight groups around (0, 0) and (10, 10).
        let x = [
            0.0, 0.1, 0.1, 0.0, -0.1, 0.0, 10.0, 10.1, 10.1, 10.0, 9.9, 10.0,
        ];
        let c = kmeans(&x, 2, 2, 3, 20);
        let mut cs = [(c[0], c[1]), (c[2], c[3])];
        cs.sort_by(|a, b| a.0.total_cmp(&b.0));
        assert!(
            (cs[0].0 - 0.0).abs() < 1e-9 && (cs[0].1 - 1.0 / 30.0).abs() < 1e-9,
            "{cs:?}"
        );
        assert!((cs[1].0 - 10.0).abs() < 1e-9 && (cs[1].1 - 10.0 - 1.0 / 30.0).abs() < 1e-9);
        assert_eq!(c, kmeans(&x, 2, 2, 3, 20));
        // One cluster is the mean; no rows gives zeros.
        let m = kmeans(&x, 2, 1, 0, 5);
        assert!((m[0] - 5.0).abs() < 1e-9);
        assert_eq!(kmeans(&[], 2, 3, 0, 5), vec![0.0; 6]);
    }

    #[test]
    fn cv_velocity_matches_cv_prior() {
        let h = [0.0, 0.0, 1.0, 0.0, 2.0, 0.5, 3.0, 0.5, 5.0, 1.0];
        let v = cv_velocity(&h, 5);
        let t = Tensor::from_slice(&h.map(|x| x as f32)).view([1, 5, 2]);
        let p = Vec::<f32>::try_from(cv_prior(&t, 1).flatten(0, -1)).unwrap();
        assert_eq!(v, [1.25, 0.25]);
        assert_eq!(p, vec![1.25, 0.25]);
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
