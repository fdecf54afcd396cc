//! Test data shared by the estimators' unit tests: a random-walk stream whose errors
//! grow with speed, and a base model that predicts "stay at the last point".
use cuqds_contract::{BaseModel, PluginResult, Predictions, Trajectories, D};

/// A small random-walk stream with speeds that vary by sample, and a base model
/// that predicts "stay at the last point": residuals grow with speed.
pub fn golden_data(n: usize) -> Trajectories {
    stream(n, 5)
}

/// `golden_data` from another seed: an independent sample of the same stream.
pub fn stream(n: usize, seed: u64) -> Trajectories {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (l, j) = (8, 6);
    let mut t = Trajectories::new(l, j, 0.1);
    for i in 0..n {
        let speed = 0.2 + 2.0 * rng.random::<f64>();
        // 6.283, not TAU: the golden sigma of the paper variant was pinned on this data.
        #[allow(clippy::approx_constant)]
        let heading = rng.random::<f64>() * 6.283;
        let (mut x, mut y) = (0.0, 0.0);
        for k in 0..l + j {
            x += speed * heading.cos() + 0.1 * (rng.random::<f64>() - 0.5);
            y += speed * heading.sin() + 0.1 * (rng.random::<f64>() - 0.5);
            if k < l {
                t.history.extend([x, y]);
            } else {
                t.future.extend([x, y]);
            }
        }
        t.ids.push(i as u64);
        t.scene.push(0);
        t.timestamp.push(i as f64);
    }
    t.scene_names = vec!["s".into()];
    t
}

/// Predicts the last observed point for every future step (one mode).
pub struct Stay;
impl BaseModel for Stay {
    fn modes(&self) -> usize {
        1
    }
    fn predict(&self, data: &Trajectories) -> PluginResult<Predictions> {
        let (l, j) = (data.obs_len, data.pred_len);
        let mut modes = Vec::with_capacity(data.len() * j * D);
        for i in 0..data.len() {
            let h = data.history_of(i);
            for _ in 0..j {
                modes.extend([h[(l - 1) * D], h[(l - 1) * D + 1]]);
            }
        }
        Ok(Predictions {
            modes_per_sample: 1,
            pred_len: j,
            modes,
            probs: vec![1.0; data.len()],
        })
    }
}
