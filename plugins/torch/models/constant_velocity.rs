//! `constant_velocity`: extrapolate the last observed velocity (SPEC §1 baseline).
//!
//! The velocity is the mean displacement over the last `window` observed steps. With
//! `modes: K > 1`, mode 0 is the plain extrapolation and the others perturb speed (by
//! multiples of `speed_spread`) and heading (by multiples of `heading_spread_deg`) on
//! rings of growing size; a mode's probability is proportional to
//! exp(−(a² + b²)/2) for its offsets (a, b) in units of the spreads, so mode 0 is the
//! most probable.
use cuqds_contract::{defaults, BaseModel, Plugin, PluginResult, Predictions, Trajectories, D};
use cuqds_contract_torch::TorchModel;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn TorchModel> = Plugin {
    summary: "constant-velocity extrapolation; K modes by perturbing speed and heading",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("modes", p.modes, 1);
        c.at_least("window", p.window, 1);
        c.non_negative("speed_spread", p.speed_spread);
        c.non_negative("heading_spread_deg", p.heading_spread_deg);
        c.finish()?;
        Ok(Box::new(ConstantVelocity::new(&p)))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// K, the number of modes.
    pub modes: usize,
    /// Observed steps averaged for the velocity (1 = last displacement).
    pub window: usize,
    /// Relative speed change per ring (0.15 = ±15 %).
    pub speed_spread: f64,
    /// Heading change per ring, degrees.
    pub heading_spread_deg: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            modes: 1,
            window: 1,
            speed_spread: 0.15,
            heading_spread_deg: 8.0,
        }
    }
}

pub struct ConstantVelocity {
    window: usize,
    /// (speed factor, heading offset in rad, unnormalised probability) per mode.
    modes: Vec<(f64, f64, f64)>,
}

/// Integer offsets (a, b) ordered by ring: (0,0), (1,0), (−1,0), (0,1), (0,−1), (1,1), …
fn offsets(k: usize) -> Vec<(i32, i32)> {
    let mut out = vec![(0, 0)];
    let mut r: i32 = 1;
    while out.len() < k {
        let mut ring: Vec<(i32, i32)> = (-r..=r)
            .flat_map(|a| (-r..=r).map(move |b| (a, b)))
            .filter(|&(a, b)| a.abs().max(b.abs()) == r)
            .collect();
        // Closest to the centre first; ties broken deterministically.
        ring.sort_by_key(|&(a, b)| (a * a + b * b, -a, -b));
        out.extend(ring);
        r += 1;
    }
    out.truncate(k);
    out
}

impl ConstantVelocity {
    pub fn new(p: &Params) -> Self {
        let modes = offsets(p.modes)
            .into_iter()
            .map(|(a, b)| {
                let (a, b) = (a as f64, b as f64);
                let speed = (1.0 + a * p.speed_spread).max(0.0);
                let heading = (b * p.heading_spread_deg).to_radians();
                (speed, heading, (-(a * a + b * b) / 2.0).exp())
            })
            .collect();
        Self {
            window: p.window,
            modes,
        }
    }

    fn predict_one(
        &self,
        hist: &[f64],
        pred_len: usize,
        out_modes: &mut [f64],
        out_probs: &mut [f64],
    ) {
        let l = hist.len() / D;
        let w = self.window.min(l.saturating_sub(1)).max(1);
        let last = [hist[(l - 1) * D], hist[(l - 1) * D + 1]];
        let (vx, vy) = if l >= 2 {
            let first = [hist[(l - 1 - w) * D], hist[(l - 1 - w) * D + 1]];
            (
                (last[0] - first[0]) / w as f64,
                (last[1] - first[1]) / w as f64,
            )
        } else {
            (0.0, 0.0)
        };
        let m = pred_len * D;
        for (k, &(speed, heading, prob)) in self.modes.iter().enumerate() {
            let (s, c) = heading.sin_cos();
            let (ux, uy) = (speed * (c * vx - s * vy), speed * (s * vx + c * vy));
            let dst = &mut out_modes[k * m..(k + 1) * m];
            for j in 0..pred_len {
                let t = (j + 1) as f64;
                dst[j * D] = last[0] + t * ux;
                dst[j * D + 1] = last[1] + t * uy;
            }
            out_probs[k] = prob;
        }
    }
}

impl BaseModel for ConstantVelocity {
    fn modes(&self) -> usize {
        self.modes.len()
    }

    fn predict(&self, data: &Trajectories) -> PluginResult<Predictions> {
        let (k, j) = (self.modes.len(), data.pred_len);
        let mut modes = vec![0.0; data.len() * k * j * D];
        let mut probs = vec![0.0; data.len() * k];
        modes
            .par_chunks_mut(k * j * D)
            .zip(probs.par_chunks_mut(k))
            .enumerate()
            .for_each(|(i, (m, p))| self.predict_one(data.history_of(i), j, m, p));
        Ok(Predictions {
            modes_per_sample: k,
            pred_len: j,
            modes,
            probs,
        })
    }
}
impl TorchModel for ConstantVelocity {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn extrapolates_a_straight_line() {
        let mut t = Trajectories::new(3, 2, 0.1);
        t.scene_names = vec!["s".into()];
        t.ids.push(0);
        t.scene.push(0);
        t.timestamp.push(0.0);
        t.history.extend([-2.0, 0.0, -1.0, 0.0, 0.0, 0.0]);
        t.future.extend([1.0, 0.0, 2.0, 0.0]);
        let m = ConstantVelocity::new(&Params::default());
        let p = m.predict(&t).unwrap();
        assert_eq!(p.mode(0, 0), &[1.0, 0.0, 2.0, 0.0]);
    }

    #[test]
    fn offsets_are_distinct_and_centre_is_most_probable() {
        let o = offsets(9);
        let mut d = o.clone();
        d.sort();
        d.dedup();
        assert_eq!(d.len(), 9);
        let m = ConstantVelocity::new(&Params {
            modes: 6,
            ..Params::default()
        });
        let best = m.modes.iter().map(|x| x.2).fold(0.0, f64::max);
        assert_eq!(m.modes[0].2, best);
    }
}
