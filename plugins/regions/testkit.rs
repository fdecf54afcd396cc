//! Synthetic streams for the region tests and bench helpers (test-only): agents with a
//! heading and a speed (a fifth of them standing), a constant-velocity top mode and a
//! fan of turning modes, and a truth whose error grows over the horizon and is wider
//! along the heading than across it.
use cuqds_contract::{Predictions, Sigmas, StreamView, Trajectories};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// A stream that owns its buffers.
#[derive(Debug, Clone)]
pub struct Owned {
    pub data: Trajectories,
    pub preds: Predictions,
    pub sigma: Sigmas,
}

impl Owned {
    pub fn view(&self) -> StreamView<'_> {
        StreamView {
            data: &self.data,
            preds: &self.preds,
            sigma: &self.sigma,
        }
    }
}

/// Shape of a generated stream.
#[derive(Debug, Clone, Copy)]
pub struct Gen {
    pub n: usize,
    pub obs_len: usize,
    pub pred_len: usize,
    pub modes: usize,
    /// J sigma values per sample instead of one.
    pub per_step: bool,
    pub seed: u64,
}

impl Gen {
    pub fn new(n: usize, seed: u64) -> Self {
        Gen {
            n,
            obs_len: 4,
            pred_len: 6,
            modes: 6,
            per_step: false,
            seed,
        }
    }
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

pub fn stream(g: Gen) -> Owned {
    let mut rng = ChaCha8Rng::seed_from_u64(g.seed);
    let (l, j_len, k_len) = (g.obs_len, g.pred_len, g.modes);
    let dt = 0.4;
    let mut data = Trajectories::new(l, j_len, dt);
    data.scene_names = vec!["s".into()];
    let mut preds = Predictions {
        modes_per_sample: k_len,
        pred_len: j_len,
        ..Default::default()
    };
    let mut sigma = Sigmas {
        per_sample: if g.per_step { j_len } else { 1 },
        values: Vec::new(),
    };
    for i in 0..g.n {
        let theta = rng.random_range(0.0..std::f64::consts::TAU);
        let speed = if rng.random_bool(0.2) {
            rng.random_range(0.0..0.2)
        } else {
            rng.random_range(0.5..3.0)
        };
        let (c, s) = (theta.cos(), theta.sin());
        data.ids.push(i as u64);
        data.scene.push(0);
        data.timestamp.push(i as f64);
        for step in 0..l {
            let back = (l - 1 - step) as f64 * speed * dt;
            data.history.extend([-back * c, -back * s]);
        }
        let top = rng.random_range(0..k_len);
        let mut probs: Vec<f64> = (0..k_len).map(|_| rng.random_range(0.0..1.0)).collect();
        probs[top] = 1.1;
        let scale = (0.3 * normal(&mut rng)).exp();
        for k in 0..k_len {
            let turn = if k == top {
                0.0
            } else {
                (k as f64 - k_len as f64 / 2.0) * 0.3
            };
            for j in 0..j_len {
                let reach = (j + 1) as f64 * speed.max(0.3) * dt;
                let a = theta + turn * (j + 1) as f64 / j_len as f64;
                preds.modes.extend([reach * a.cos(), reach * a.sin()]);
            }
        }
        preds.probs.extend(probs);
        let top_mode = &preds.modes[(i * k_len + top) * j_len * 2..][..j_len * 2];
        let truth: Vec<f64> = (0..j_len)
            .flat_map(|j| {
                let spread = scale * 0.15 * (j + 1) as f64;
                let (along, across) = (spread * normal(&mut rng), 0.3 * spread * normal(&mut rng));
                [
                    top_mode[2 * j] + along * c - across * s,
                    top_mode[2 * j + 1] + along * s + across * c,
                ]
            })
            .collect();
        data.future.extend(truth);
        if g.per_step {
            sigma
                .values
                .extend((0..j_len).map(|j| scale * 0.1 * (j + 1) as f64));
        } else {
            sigma.values.push(scale);
        }
    }
    Owned { data, preds, sigma }
}

/// The samples of `o` with their truths permuted by `perm` (inputs unchanged).
pub fn with_truths_permuted(o: &Owned, perm: &[usize]) -> Owned {
    let mut out = o.clone();
    out.data.future.clear();
    for &p in perm {
        out.data.future.extend_from_slice(o.data.future_of(p));
    }
    out
}

/// `o` with every residual moved onto the sample's heading line (the world x axis for
/// standing agents): the residual covariance of every step is singular.
pub fn on_heading_line(o: &Owned, speed_floor: f64) -> Owned {
    let mut out = o.clone();
    let m = o.data.pred_len * 2;
    for i in 0..o.data.len() {
        let v = o.view();
        let s = v.sample(i);
        let (c, sn) = super::common::heading(&s, speed_floor);
        let top = s.top_mode();
        for j in 0..o.data.pred_len {
            let (ex, ey) = (
                v.truth(i)[2 * j] - top[2 * j],
                v.truth(i)[2 * j + 1] - top[2 * j + 1],
            );
            let along = c * ex + sn * ey;
            out.data.future[i * m + 2 * j] = top[2 * j] + along * c;
            out.data.future[i * m + 2 * j + 1] = top[2 * j + 1] + along * sn;
        }
    }
    out
}
