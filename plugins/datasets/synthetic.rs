//! `synthetic`: the embedded generator of SPEC §2 (no files needed).
//!
//! Agents follow a unicycle model — position, heading θ, speed v, turn rate ω,
//! acceleration a — with per-agent ω₀, a₀, v₀ drawn from a base distribution, random
//! walks on ω and a (process noise), and Gaussian observation noise on positions. A
//! fraction of agents is "aggressive" (faster, sharper turns, more noise). Train and
//! validation share the base distribution; the test stream applies a **shift
//! schedule** as a function of the stream position u = t/T ∈ [0, 1], composed of any
//! number of [`Shift`]s. Each sample draws from its own RNG seeded by (seed, split,
//! index), so the data are deterministic for a seed and generated in parallel.
//!
//! Shift semantics (multipliers compose by product, in list order):
//! * `noise_ramp {from, to}`: process and observation noise × (from + (to − from)·u);
//! * `abrupt {at, factor, target}`: from u ≥ at, `target` (noise, dynamics or both) × factor;
//!   the change point (first index with u ≥ at) is reported to the metrics;
//! * `periodic {period, amplitude}`: noise × max(0.05, 1 + amplitude·sin(2πu/period));
//! * `regime_mix {from, to}`: the fraction of aggressive agents is from + (to − from)·u.
//!
//! **Oracle scale.** Because the generator is known, each sample also carries the true
//! conditional error scale of its future (`Trajectories::oracle_sigma`, read by the
//! `oracle` estimator): from the agent's exact state at the last observed step
//! (position, heading, speed, turn rate, acceleration — which the history only shows
//! through noise), [`ORACLE_DRAWS`] futures are re-simulated with fresh process and
//! observation noise, and sigma_j is the root-mean-square deviation per coordinate of
//! their step-j positions from the mean of the draws. This is the spread an ideal
//! predictor of the conditional mean would face (it ignores the uncertainty about the
//! state itself, so it is a lower bound on the error scale of any model). The draws use
//! their own RNG (seeded by seed, split, index and a label), so the samples themselves
//! are exactly those of a generator without the oracle.
use super::Frame;
use cuqds_contract::{
    defaults, Dataset, DatasetInfo, Neighbours, Plugin, PluginResult, Problems, Splits,
    Trajectories, D,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub const PLUGIN: Plugin<dyn Dataset> = Plugin {
    summary:
        "embedded unicycle-agent generator with a configurable shift schedule on the test stream",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let mut p: Params = ctx.params(raw)?;
        p.apply_preset(&ctx.path)?;
        p.check(ctx.checker())?;
        Ok(Box::new(Synthetic { p, seed: ctx.seed }))
    },
};

/// Per future step j: the RMS over draws and both coordinates of the deviation of the
/// draws' step-j position from their mean; `draws` is `[R, J, 2]`. Floored at 1e-9 so
/// that sigma stays > 0 even for a noise-free generator.
fn oracle_scales(draws: &[f64], j: usize) -> Vec<f64> {
    let r = draws.len() / (j * D);
    (0..j)
        .map(|s| {
            let at = |k: usize, d: usize| draws[(k * j + s) * D + d];
            let mut ss = 0.0;
            for d in 0..D {
                let mean = (0..r).map(|k| at(k, d)).sum::<f64>() / r as f64;
                ss += (0..r).map(|k| (at(k, d) - mean).powi(2)).sum::<f64>();
            }
            (ss / (r * D) as f64).sqrt().max(1e-9)
        })
        .collect()
}

/// One component of the test stream's shift schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Shift {
    None,
    NoiseRamp {
        from: f64,
        to: f64,
    },
    Abrupt {
        at: f64,
        factor: f64,
        #[serde(default)]
        target: AbruptTarget,
    },
    Periodic {
        period: f64,
        amplitude: f64,
    },
    RegimeMix {
        from: f64,
        to: f64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AbruptTarget {
    Noise,
    Dynamics,
    #[default]
    Both,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// `paper`: 166,470 / 39,472 / 39,472 samples (the paper's Argoverse 1 split);
    /// overrides `train`, `val`, `test`.
    pub preset: Option<String>,
    pub train: usize,
    pub val: usize,
    pub test: usize,
    /// L, observed steps.
    pub obs_len: usize,
    /// J, future steps.
    pub pred_len: usize,
    /// Seconds per step.
    pub dt: f64,
    pub frame: Frame,
    /// Neighbour slots per sample (0 = no neighbours); each sample has 0..=max.
    pub neighbours: usize,
    /// Initial speed, m/s: mean and standard deviation.
    pub speed_mean: f64,
    pub speed_std: f64,
    /// Standard deviation of the initial turn rate (rad/s) and acceleration (m/s²).
    pub turn_rate_std: f64,
    pub accel_std: f64,
    /// Random-walk intensity of turn rate and acceleration (per √s).
    pub turn_noise: f64,
    pub accel_noise: f64,
    /// Position observation noise, m.
    pub obs_noise: f64,
    /// Fraction of aggressive agents before any shift.
    pub aggressive_fraction: f64,
    /// Aggressive agents: speed ×1.5 and this factor on turn rate, acceleration and noise.
    pub aggressive_factor: f64,
    /// Shift schedule over the test stream.
    pub shift: Vec<Shift>,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            preset: None,
            train: 20_000,
            val: 5_000,
            test: 10_000,
            obs_len: 20,
            pred_len: 30,
            dt: 0.1,
            frame: Frame::Agent,
            neighbours: 0,
            speed_mean: 8.0,
            speed_std: 3.0,
            turn_rate_std: 0.05,
            accel_std: 0.3,
            turn_noise: 0.05,
            accel_noise: 0.4,
            obs_noise: 0.03,
            aggressive_fraction: 0.1,
            aggressive_factor: 3.0,
            shift: Vec::new(),
        }
    }
}

impl Params {
    fn apply_preset(&mut self, path: &str) -> Result<(), Problems> {
        match self.preset.as_deref() {
            None => Ok(()),
            Some("paper") => {
                (self.train, self.val, self.test) = (166_470, 39_472, 39_472);
                Ok(())
            }
            Some(other) => Err(Problems::one(
                cuqds_contract::params::join(path, "preset"),
                format!("unknown preset `{other}`; known: paper"),
            )),
        }
    }

    fn check(&self, mut c: cuqds_contract::Checker) -> Result<(), Problems> {
        c.at_least("train", self.train, 1);
        c.at_least("val", self.val, 1);
        c.at_least("test", self.test, 1);
        c.at_least("obs_len", self.obs_len, 2);
        c.at_least("pred_len", self.pred_len, 1);
        c.positive("dt", self.dt);
        for (k, v) in [
            ("speed_mean", self.speed_mean),
            ("speed_std", self.speed_std),
            ("turn_rate_std", self.turn_rate_std),
            ("accel_std", self.accel_std),
            ("turn_noise", self.turn_noise),
            ("accel_noise", self.accel_noise),
            ("obs_noise", self.obs_noise),
        ] {
            c.non_negative(k, v);
        }
        c.within("aggressive_fraction", self.aggressive_fraction, 0.0, 1.0);
        c.positive("aggressive_factor", self.aggressive_factor);
        for (i, s) in self.shift.iter().enumerate() {
            let key = |f: &str| format!("shift[{i}].{f}");
            match *s {
                Shift::None => {}
                Shift::NoiseRamp { from, to } => {
                    c.non_negative(&key("from"), from);
                    c.non_negative(&key("to"), to);
                }
                Shift::Abrupt { at, factor, .. } => {
                    c.within(&key("at"), at, 0.0, 1.0);
                    c.non_negative(&key("factor"), factor);
                }
                Shift::Periodic { period, amplitude } => {
                    c.positive(&key("period"), period);
                    c.non_negative(&key("amplitude"), amplitude);
                }
                Shift::RegimeMix { from, to } => {
                    c.within(&key("from"), from, 0.0, 1.0);
                    c.within(&key("to"), to, 0.0, 1.0);
                }
            }
        }
        c.finish()
    }
}

/// Generation conditions at one stream position.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Condition {
    noise: f64,
    dynamics: f64,
    aggressive: f64,
}

fn condition(p: &Params, shifts: &[Shift], u: f64) -> Condition {
    let mut c = Condition {
        noise: 1.0,
        dynamics: 1.0,
        aggressive: p.aggressive_fraction,
    };
    for s in shifts {
        match *s {
            Shift::None => {}
            Shift::NoiseRamp { from, to } => c.noise *= from + (to - from) * u,
            Shift::Abrupt { at, factor, target } if u >= at => match target {
                AbruptTarget::Noise => c.noise *= factor,
                AbruptTarget::Dynamics => c.dynamics *= factor,
                AbruptTarget::Both => {
                    c.noise *= factor;
                    c.dynamics *= factor;
                }
            },
            Shift::Abrupt { .. } => {}
            Shift::Periodic { period, amplitude } => {
                c.noise *= (1.0 + amplitude * (std::f64::consts::TAU * u / period).sin()).max(0.05)
            }
            Shift::RegimeMix { from, to } => c.aggressive = from + (to - from) * u,
        }
    }
    c
}

/// First test index with u = t/T ≥ at, for every abrupt shift (sorted, unique).
fn change_points(shifts: &[Shift], n: usize) -> Vec<usize> {
    let mut cps: Vec<usize> = shifts
        .iter()
        .filter_map(|s| match *s {
            Shift::Abrupt { at, .. } => Some(((at * n as f64).ceil() as usize).min(n)),
            _ => None,
        })
        .collect();
    cps.sort_unstable();
    cps.dedup();
    cps
}

pub struct Synthetic {
    p: Params,
    seed: u64,
}

fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample(StandardNormal)
}

/// Futures re-simulated per sample for the oracle scale (see the module docs): the
/// relative standard error of a standard deviation from 32 draws is about 1/√64 ≈ 12 %.
pub const ORACLE_DRAWS: usize = 32;

/// One simulated sample: L + J observed points and neighbour histories.
struct Simulated {
    points: Vec<f64>,
    neighbours: Vec<f64>,
    mask: Vec<bool>,
    aggressive: bool,
    /// `[J]`: the oracle scale of each future step.
    oracle: Vec<f64>,
}

/// The exact state of a unicycle agent, and the noise it is driven by.
#[derive(Debug, Clone, Copy)]
struct Agent {
    x: f64,
    y: f64,
    th: f64,
    v: f64,
    w: f64,
    a: f64,
    /// Process and observation noise multiplier (regime × shift).
    noise: f64,
}

impl Agent {
    /// Append one noisy observation of the position, then advance by dt.
    fn step(&mut self, p: &Params, rng: &mut ChaCha8Rng, out: &mut Vec<f64>) {
        out.push(self.x + p.obs_noise * self.noise * normal(rng));
        out.push(self.y + p.obs_noise * self.noise * normal(rng));
        let sq = p.dt.sqrt();
        // Mean reversion keeps turn rates and accelerations bounded over 5 s.
        self.w = 0.97 * self.w + p.turn_noise * self.noise * sq * normal(rng);
        self.a = 0.95 * self.a + p.accel_noise * self.noise * sq * normal(rng);
        self.v = (self.v + self.a * p.dt).max(0.0);
        self.th += self.w * p.dt;
        self.x += self.v * self.th.cos() * p.dt;
        self.y += self.v * self.th.sin() * p.dt;
    }
}

impl Synthetic {
    /// A new agent at `start` (draws its speed, turn rate, acceleration and heading).
    fn spawn(
        &self,
        rng: &mut ChaCha8Rng,
        c: Condition,
        aggressive: bool,
        start: [f64; 2],
    ) -> Agent {
        let p = &self.p;
        let agg = if aggressive { p.aggressive_factor } else { 1.0 };
        let speed_mult = if aggressive { 1.5 } else { 1.0 };
        let dyn_scale = agg * c.dynamics;
        let v = (speed_mult * p.speed_mean + p.speed_std * normal(rng)).max(0.5);
        let w = p.turn_rate_std * dyn_scale * normal(rng);
        let a = p.accel_std * dyn_scale * normal(rng);
        let th = rng.random::<f64>() * std::f64::consts::TAU;
        Agent {
            x: start[0],
            y: start[1],
            th,
            v,
            w,
            a,
            noise: agg * c.noise,
        }
    }

    /// Simulate `steps` noisy positions of one agent starting at `start`.
    fn agent(
        &self,
        rng: &mut ChaCha8Rng,
        c: Condition,
        aggressive: bool,
        start: [f64; 2],
        steps: usize,
    ) -> Vec<f64> {
        let mut agent = self.spawn(rng, c, aggressive, start);
        let mut out = Vec::with_capacity(steps * D);
        for _ in 0..steps {
            agent.step(&self.p, rng, &mut out);
        }
        out
    }

    /// L + J positions of the sample's agent, and the oracle scale of its J future
    /// steps from [`ORACLE_DRAWS`] re-simulations of the future (own RNG `oracle_rng`).
    fn observed_and_oracle(
        &self,
        rng: &mut ChaCha8Rng,
        oracle_rng: &mut ChaCha8Rng,
        c: Condition,
        aggressive: bool,
        start: [f64; 2],
    ) -> (Vec<f64>, Vec<f64>) {
        let p = &self.p;
        let mut agent = self.spawn(rng, c, aggressive, start);
        let mut out = Vec::with_capacity((p.obs_len + p.pred_len) * D);
        for _ in 0..p.obs_len {
            agent.step(p, rng, &mut out);
        }
        let at_last_observation = agent;
        for _ in 0..p.pred_len {
            agent.step(p, rng, &mut out);
        }
        let j = p.pred_len;
        let mut draws = Vec::with_capacity(ORACLE_DRAWS * j * D);
        for _ in 0..ORACLE_DRAWS {
            let mut a = at_last_observation;
            for _ in 0..j {
                a.step(p, oracle_rng, &mut draws);
            }
        }
        (out, oracle_scales(&draws, j))
    }

    fn sample(&self, split: u64, i: usize, c: Condition) -> Simulated {
        let p = &self.p;
        let key = splitmix(splitmix(self.seed ^ (split << 56)) ^ i as u64);
        let mut rng = ChaCha8Rng::seed_from_u64(key);
        // The oracle's draws never touch `rng`: the samples do not depend on them.
        let mut oracle_rng = ChaCha8Rng::seed_from_u64(splitmix(key ^ 0x6f72_6163_6c65));
        let aggressive = rng.random::<f64>() < c.aggressive;
        let start = [rng.random::<f64>() * 1000.0, rng.random::<f64>() * 1000.0];
        let (points, oracle) =
            self.observed_and_oracle(&mut rng, &mut oracle_rng, c, aggressive, start);
        let mut neighbours = vec![0.0; p.neighbours * p.obs_len * D];
        let mut mask = vec![false; p.neighbours];
        if p.neighbours > 0 {
            let count = rng.random_range(0..=p.neighbours);
            for k in 0..count {
                let at = [
                    start[0] + 20.0 * normal(&mut rng),
                    start[1] + 20.0 * normal(&mut rng),
                ];
                let nb = self.agent(&mut rng, c, false, at, p.obs_len);
                neighbours[k * p.obs_len * D..(k + 1) * p.obs_len * D].copy_from_slice(&nb);
                mask[k] = true;
            }
        }
        Simulated {
            points,
            neighbours,
            mask,
            aggressive,
            oracle,
        }
    }

    fn split(&self, split: u64, n: usize, t0: usize, shifts: &[Shift]) -> Trajectories {
        let p = &self.p;
        let sims: Vec<Simulated> = (0..n)
            .into_par_iter()
            .map(|i| {
                let u = if n > 1 {
                    i as f64 / (n - 1) as f64
                } else {
                    0.0
                };
                let mut s = self.sample(split, i, condition(p, shifts, u));
                let (hist, fut) = s.points.split_at_mut(p.obs_len * D);
                p.frame.apply(p.obs_len, hist, fut, &mut s.neighbours);
                s
            })
            .collect();
        let mut t = Trajectories::new(p.obs_len, p.pred_len, p.dt);
        t.scene_names = vec!["calm".into(), "aggressive".into()];
        let (hl, total) = (p.obs_len * D, (p.obs_len + p.pred_len) * D);
        t.history.reserve(n * hl);
        t.future.reserve(n * (total - hl));
        let mut nb = Neighbours {
            max: p.neighbours,
            ..Default::default()
        };
        let mut oracle = Vec::with_capacity(n * p.pred_len);
        for (i, s) in sims.into_iter().enumerate() {
            oracle.extend_from_slice(&s.oracle);
            t.ids.push((split << 40) | (t0 + i) as u64);
            t.scene.push(s.aggressive as u32);
            t.timestamp.push((t0 + i) as f64);
            t.history.extend_from_slice(&s.points[..hl]);
            t.future.extend_from_slice(&s.points[hl..]);
            nb.history.extend(s.neighbours);
            nb.mask.extend(s.mask);
        }
        if p.neighbours > 0 {
            t.neighbours = Some(nb);
        }
        t.oracle_sigma = Some(oracle);
        t
    }
}

impl Dataset for Synthetic {
    fn load(&self) -> PluginResult<Splits> {
        let p = &self.p;
        let train = self.split(0, p.train, 0, &[]);
        let val = self.split(1, p.val, p.train, &[]);
        let test = self.split(2, p.test, p.train + p.val, &p.shift);
        let protocol = format!(
            "synthetic unicycle agents: {}/{}/{} samples, L={} J={} dt={}s, shift {}",
            p.train,
            p.val,
            p.test,
            p.obs_len,
            p.pred_len,
            p.dt,
            if p.shift.is_empty() {
                "none".to_string()
            } else {
                serde_json::to_string(&p.shift).unwrap_or_default()
            }
        );
        Ok(Splits {
            train,
            val,
            test,
            info: DatasetInfo {
                protocol,
                change_points: change_points(&p.shift, p.test),
                skipped: Vec::new(),
            },
        })
    }

    fn describe(&self) -> String {
        format!(
            "synthetic seed={} {}",
            self.seed,
            serde_json::to_string(&self.p).unwrap_or_default()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn make(shift: Vec<Shift>) -> Synthetic {
        Synthetic {
            p: Params {
                train: 50,
                val: 20,
                test: 400,
                neighbours: 3,
                shift,
                ..Params::default()
            },
            seed: 11,
        }
    }

    #[test]
    fn deterministic_and_valid() {
        let a = make(vec![]).load().unwrap();
        let b = make(vec![]).load().unwrap();
        assert_eq!(a.test, b.test);
        for s in [&a.train, &a.val, &a.test] {
            s.validate().unwrap();
        }
        // Agent frame: last observed point at the origin.
        assert_eq!(&a.test.history_of(0)[38..40], &[0.0, 0.0]);
        assert!(a.train.timestamp.last() < a.val.timestamp.first());
        assert!(a.val.timestamp.last() < a.test.timestamp.first());
    }

    #[test]
    fn shift_schedules_compose() {
        let p = Params::default();
        let s = vec![
            Shift::NoiseRamp { from: 1.0, to: 3.0 },
            Shift::Abrupt {
                at: 0.5,
                factor: 2.0,
                target: AbruptTarget::Noise,
            },
            Shift::RegimeMix { from: 0.0, to: 1.0 },
        ];
        let c0 = condition(&p, &s, 0.0);
        let c1 = condition(&p, &s, 1.0);
        assert_eq!((c0.noise, c0.dynamics, c0.aggressive), (1.0, 1.0, 0.0));
        assert_eq!((c1.noise, c1.dynamics, c1.aggressive), (6.0, 1.0, 1.0));
        assert_eq!(condition(&p, &s, 0.49).noise, 1.0 + 2.0 * 0.49);
        let per = condition(
            &p,
            &[Shift::Periodic {
                period: 1.0,
                amplitude: 0.5,
            }],
            0.25,
        );
        assert!((per.noise - 1.5).abs() < 1e-12);
        assert_eq!(change_points(&s, 400), vec![200]);
    }

    #[test]
    fn noise_ramp_makes_the_end_of_the_stream_harder() {
        let d = make(vec![Shift::NoiseRamp { from: 1.0, to: 5.0 }])
            .load()
            .unwrap();
        // Jerk of observed histories grows with the noise multiplier.
        let rough = |i: usize| {
            let h = d.test.history_of(i);
            (2..20)
                .map(|k| (h[2 * k] - 2.0 * h[2 * k - 2] + h[2 * k - 4]).abs())
                .sum::<f64>()
        };
        let first: f64 = (0..100).map(rough).sum();
        let last: f64 = (300..400).map(rough).sum();
        assert!(last > 2.0 * first, "first {first} last {last}");
    }

    #[test]
    fn oracle_scale_grows_with_the_horizon_and_the_noise() {
        let d = make(vec![Shift::NoiseRamp { from: 1.0, to: 5.0 }])
            .load()
            .unwrap();
        let j = d.test.pred_len;
        let o = d
            .test
            .oracle_sigma
            .as_ref()
            .expect("synthetic data carry the oracle");
        d.test.validate().unwrap();
        let mean_at = |range: std::ops::Range<usize>, step: usize| {
            range.clone().map(|i| o[i * j + step]).sum::<f64>() / range.len() as f64
        };
        // Process noise accumulates: the last step is far less certain than the first.
        assert!(mean_at(0..400, j - 1) > 10.0 * mean_at(0..400, 0));
        // Every noise term grows ×1 → ×5 along the ramp: the multiplier averages 1.5 over
        // the first 100 samples and 4.5 over the last 100, a ratio of 3 (less the
        // Monte-Carlo error of 32 draws and the mix of calm and aggressive agents).
        let (first, last) = (mean_at(0..100, j - 1), mean_at(300..400, j - 1));
        assert!(last > 2.0 * first, "first {first} last {last}");
        // At the first future step only that step's observation noise is left: its RMS
        // is obs_noise × the sample's multiplier (× √(31/32), the 1/R estimate's bias).
        let obs = Params::default().obs_noise;
        let calm: Vec<usize> = (0..100).filter(|&i| d.test.scene[i] == 0).collect();
        let got = calm.iter().map(|&i| o[i * j]).sum::<f64>() / calm.len() as f64;
        let want = calm
            .iter()
            .map(|&i| obs * (1.0 + 4.0 * i as f64 / 399.0) * (31.0f64 / 32.0).sqrt())
            .sum::<f64>()
            / calm.len() as f64;
        assert!(
            (got / want - 1.0).abs() < 0.05,
            "step-0 oracle {got}, expected {want}"
        );
    }

    #[test]
    fn shift_yaml_is_tagged() {
        let s: Vec<Shift> = serde_yaml::from_str("[{kind: abrupt, at: 0.5, factor: 3}]").unwrap();
        assert_eq!(
            s[0],
            Shift::Abrupt {
                at: 0.5,
                factor: 3.0,
                target: AbruptTarget::Both
            }
        );
        assert!(serde_yaml::from_str::<Vec<Shift>>("[{kind: abrupt, at: 0.5, factr: 3}]").is_err());
    }
}
