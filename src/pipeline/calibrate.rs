//! Stage `calibrate` (SPEC §4, §6): the scalar score stream of a cell and its
//! calibrator's thresholds. One function for `cuqds run` and `cuqds calibrate`: the
//! calibrator sees the validation stream (initialisation), `start_test`, then the test
//! stream, reading q_{t-1} before observing s_t; the test pass is timed, and a NaN
//! threshold is a failure of the calibrator (never a silently uncovered step).
use crate::config::groups::{GroupBy, Grouping};
use crate::error::Result;
use crate::metrics::{uq::last_speed, Metrics};
use cuqds_contract::{is_miss, Calibrator, GroupStream, PluginError, Sigmas, Trajectories, D};
use std::time::Instant;

/// What a calibrator produced on the test stream.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// q_{t-1} at each test step (may be +inf, never NaN).
    pub thresholds: Vec<f64>,
    /// Wall time of the test pass per step, nanoseconds (varies run to run).
    pub ns_per_step: f64,
}

/// Run `cal` (named `name` in messages) over the validation and then the test scores.
pub fn calibrate(
    name: &str,
    cal: &mut dyn Calibrator,
    val: &[f64],
    test: &[f64],
) -> Result<Calibration> {
    calibrate_grouped(name, cal, val, test, None)
}

/// [`calibrate`] with each step's group memberships (SPEC §6 "Groups"): `None`, or
/// groups without groupings, is exactly [`calibrate`] (the calibrator's `run`).
pub fn calibrate_grouped(
    name: &str,
    cal: &mut dyn Calibrator,
    val: &[f64],
    test: &[f64],
    groups: Option<&Groups>,
) -> Result<Calibration> {
    let grouped = groups.filter(|g| g.per_step > 0);
    let mut q = Vec::with_capacity(val.len().max(test.len()));
    match grouped {
        Some(g) => cal.run_grouped(val, g.val_stream(), &mut q),
        None => cal.run(val, &mut q),
    }
    cal.start_test();
    q.clear();
    let t0 = Instant::now();
    match grouped {
        Some(g) => cal.run_grouped(test, g.test_stream(), &mut q),
        None => cal.run(test, &mut q),
    }
    let ns_per_step = t0.elapsed().as_nanos() as f64 / test.len().max(1) as f64;
    if let Some(bad) = q.iter().position(|v| v.is_nan()) {
        return Err(PluginError::runtime(format!(
            "calibrator {name} returned invalid output: a NaN threshold at test step {bad}"
        ))
        .into());
    }
    Ok(Calibration {
        thresholds: q,
        ns_per_step,
    })
}

/// The group memberships of the validation and test streams of a cell (SPEC §6
/// "Groups"): per step one group per grouping, ids global over the groupings.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Groups {
    pub per_step: usize,
    /// `[N_val, per_step]`.
    pub val: Vec<u32>,
    /// `[N_test, per_step]`.
    pub test: Vec<u32>,
    /// Per grouping: its name, its first id and its number of groups.
    pub groupings: Vec<(String, u32, u32)>,
}

impl Groups {
    pub fn val_stream(&self) -> GroupStream<'_> {
        GroupStream::new(&self.val, self.per_step)
    }
    pub fn test_stream(&self) -> GroupStream<'_> {
        GroupStream::new(&self.test, self.per_step)
    }
}

/// One stream's inputs: its samples and the estimator's sigmas (outcomes unused).
pub type StreamInputs<'a> = (&'a Trajectories, &'a Sigmas);

/// The memberships of `specs` on both streams, from inputs and sigma only (the
/// `future` of a sample is never read); bin edges are validation quantiles.
pub fn groups(specs: &[Grouping], val: StreamInputs, test: StreamInputs) -> Groups {
    let (nv, nt, k) = (val.0.ids.len(), test.0.ids.len(), specs.len());
    let mut out = Groups {
        per_step: k,
        val: vec![0; nv * k],
        test: vec![0; nt * k],
        groupings: Vec::with_capacity(k),
    };
    let mut first = 0u32;
    for (j, spec) in specs.iter().enumerate() {
        let (bv, bt, n) = match spec.by {
            GroupBy::Scene => scene_groups(val.0, test.0),
            by => {
                let (fv, ft) = (feature(by, val), feature(by, test));
                let edges = quantile_edges(&fv, spec.bins);
                let bin = |x: &f64| edges.partition_point(|e| e <= x) as u32;
                (
                    fv.iter().map(bin).collect(),
                    ft.iter().map(bin).collect(),
                    spec.bins as u32,
                )
            }
        };
        for (i, b) in bv.iter().enumerate() {
            out.val[i * k + j] = first + b;
        }
        for (i, b) in bt.iter().enumerate() {
            out.test[i * k + j] = first + b;
        }
        out.groupings.push((spec.by.name().to_string(), first, n));
        first += n;
    }
    out
}

/// The quantity a grouping bins, per sample of a stream.
fn feature(by: GroupBy, (data, sigma): StreamInputs) -> Vec<f64> {
    (0..data.ids.len())
        .map(|i| match by {
            GroupBy::Speed => last_speed(data, i).unwrap_or(0.0),
            GroupBy::Sigma => sigma.scalar(i),
            GroupBy::Heading => heading_change(data, i),
            GroupBy::Scene => 0.0,
        })
        .collect()
}

/// |Angle| between the first and the last observed displacement, in [0, π].
fn heading_change(data: &Trajectories, i: usize) -> f64 {
    let (h, l) = (data.history_of(i), data.obs_len);
    if l < 3 {
        return 0.0;
    }
    let d = |t: usize| (h[(t + 1) * D] - h[t * D], h[(t + 1) * D + 1] - h[t * D + 1]);
    let ((x0, y0), (x1, y1)) = (d(0), d(l - 2));
    if x0.hypot(y0) == 0.0 || x1.hypot(y1) == 0.0 {
        return 0.0;
    }
    (x0 * y1 - y0 * x1).atan2(x0 * x1 + y0 * y1).abs()
}

/// The `bins − 1` interior edges: the validation values at ranks ⌊k n / bins⌋.
fn quantile_edges(val: &[f64], bins: usize) -> Vec<f64> {
    let mut v: Vec<f64> = val.iter().copied().filter(|x| !x.is_nan()).collect();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return Vec::new();
    }
    (1..bins)
        .map(|k| v[(k * v.len() / bins).min(v.len() - 1)])
        .collect()
}

/// One group per scene name, validation names first.
fn scene_groups(val: &Trajectories, test: &Trajectories) -> (Vec<u32>, Vec<u32>, u32) {
    let mut names: Vec<String> = Vec::new();
    let mut ids = |d: &Trajectories| -> Vec<u32> {
        d.scene
            .iter()
            .map(|&s| {
                let name = d.scene_names.get(s as usize).map_or("", String::as_str);
                match names.iter().position(|n| n == name) {
                    Some(p) => p as u32,
                    None => {
                        names.push(name.to_string());
                        (names.len() - 1) as u32
                    }
                }
            })
            .collect()
    };
    let (v, t) = (ids(val), ids(test));
    let n = names.len().max(1) as u32;
    (v, t, n)
}

/// Coverage per group (`group_cr_<grouping>_<k>`, absent for a group without test
/// steps) and the worst |coverage − (1 − alpha)| per grouping (`group_gap_<grouping>`).
pub fn group_metrics(g: &Groups, alpha: f64, scores: &[f64], thresholds: &[f64]) -> Metrics {
    let mut m = Metrics::default();
    for (j, (name, first, n)) in g.groupings.iter().enumerate() {
        let (first, n) = (*first, *n);
        let (mut hits, mut count) = (vec![0usize; n as usize], vec![0usize; n as usize]);
        for (t, (&s, &q)) in scores.iter().zip(thresholds).enumerate() {
            let b = (g.test[t * g.per_step + j] - first) as usize;
            count[b] += 1;
            hits[b] += !is_miss(s, q) as usize;
        }
        let mut gap: Option<f64> = None;
        for b in 0..n as usize {
            let cov = (count[b] > 0).then(|| hits[b] as f64 / count[b] as f64);
            if let Some(c) = cov {
                gap = Some(gap.unwrap_or(0.0).max((c - (1.0 - alpha)).abs()));
            }
            m.push(format!("group_cr_{name}_{b}"), cov);
        }
        m.push(format!("group_gap_{name}"), gap);
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A calibrator whose threshold becomes NaN after its first test step.
    #[derive(Clone)]
    struct Broken(f64);
    impl Calibrator for Broken {
        fn threshold(&self) -> f64 {
            self.0
        }
        fn update(&mut self, _: f64) {
            self.0 = f64::NAN;
        }
        fn start_test(&mut self) {
            self.0 = 1.0;
        }
        fn clone_box(&self) -> Box<dyn Calibrator> {
            Box::new(self.clone())
        }
    }

    /// Samples with random histories and futures; sigma from the history only.
    fn stream(n: usize, seed: u64) -> (Trajectories, Sigmas) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut d = Trajectories::new(8, 12, 0.4);
        d.scene_names = vec!["a".into(), "b".into()];
        for i in 0..n {
            d.ids.push(i as u64);
            d.scene.push(rng.random_range(0..2));
            d.timestamp.push(i as f64);
            let v: f64 = rng.random_range(0.0..3.0);
            let turn: f64 = rng.random_range(-0.3..0.3);
            for t in 0..8 {
                let a = turn * t as f64;
                d.history
                    .extend([v * t as f64 * a.cos(), v * t as f64 * a.sin()]);
            }
            d.future.extend((0..24).map(|_| rng.random::<f64>() * 10.0));
        }
        let sigma = Sigmas {
            per_sample: 1,
            values: (0..n).map(|i| 1.0 + d.history_of(i)[14].abs()).collect(),
        };
        (d, sigma)
    }

    fn specs() -> Vec<Grouping> {
        [
            (GroupBy::Speed, 5),
            (GroupBy::Sigma, 3),
            (GroupBy::Heading, 2),
            (GroupBy::Scene, 0),
        ]
        .map(|(by, bins)| Grouping { by, bins })
        .to_vec()
    }

    #[test]
    fn groups_come_from_inputs_only_with_validation_quantile_edges() {
        let (val, sv) = stream(1000, 1);
        let (mut test, st) = stream(400, 2);
        let g = groups(&specs(), (&val, &sv), (&test, &st));
        assert_eq!(g.per_step, 4);
        assert_eq!(
            g.groupings,
            [
                ("speed", 0, 5),
                ("sigma", 5, 3),
                ("heading", 8, 2),
                ("scene", 10, 2)
            ]
            .map(|(n, f, k)| (n.to_string(), f, k))
            .to_vec()
        );
        // Equal shares of the validation steps per bin (edges at its quantiles).
        for (j, (_, first, n)) in g.groupings.iter().enumerate().take(3) {
            let (first, n) = (*first, *n);
            for b in 0..n {
                let c = g.val.chunks(4).filter(|s| s[j] == first + b).count();
                assert!(
                    (c as f64 - 1000.0 / n as f64).abs() <= 1.0,
                    "grouping {j} bin {b}: {c}"
                );
            }
        }
        // Permuting the test truths (futures) changes no membership.
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(9);
        let mut order: Vec<usize> = (0..400).collect();
        rand::seq::SliceRandom::shuffle(&mut order[..], &mut rng);
        let fut = test.future.clone();
        for (i, &o) in order.iter().enumerate() {
            test.future[i * 24..(i + 1) * 24].copy_from_slice(&fut[o * 24..(o + 1) * 24]);
        }
        assert_ne!(test.future, fut);
        assert_eq!(groups(&specs(), (&val, &sv), (&test, &st)), g);
    }

    #[test]
    fn group_metrics_per_group_and_worst_gap() {
        let g = Groups {
            per_step: 1,
            val: vec![],
            test: vec![0, 0, 1, 1],
            groupings: vec![("speed".into(), 0, 3)],
        };
        let m = group_metrics(&g, 0.1, &[1.0, 3.0, 1.0, 1.0], &[2.0; 4]);
        assert_eq!(m.get("group_cr_speed_0"), Some(0.5));
        assert_eq!(m.get("group_cr_speed_1"), Some(1.0));
        assert_eq!(m.get("group_cr_speed_2"), None);
        assert_eq!(m.get("group_gap_speed"), Some(0.4));
    }

    /// With groups configured, a calibrator that ignores them gives exactly its
    /// marginal thresholds.
    #[test]
    fn calibrators_without_groups_ignore_them() {
        use cuqds_contract::{BuildCtx, PluginSpec};
        let (val, sv) = stream(300, 3);
        let (test, st) = stream(500, 4);
        let g = groups(&specs(), (&val, &sv), (&test, &st));
        let scores =
            |d: &Trajectories| -> Vec<f64> { d.future.iter().step_by(24).copied().collect() };
        let (vs, ts) = (scores(&val), scores(&test));
        for name in ["quantile_tracker", "aci", "dtaci"] {
            let build = || {
                cuqds_plugins::CALIBRATORS
                    .build(
                        &PluginSpec::named(name),
                        &BuildCtx::standalone("calibrator"),
                    )
                    .unwrap()
            };
            let a = calibrate(name, build().as_mut(), &vs, &ts).unwrap();
            let b = calibrate_grouped(name, build().as_mut(), &vs, &ts, Some(&g)).unwrap();
            assert_eq!(a.thresholds, b.thresholds, "{name}");
        }
    }

    #[test]
    fn thresholds_are_read_before_each_update_and_nan_fails() {
        let e = calibrate("broken", &mut Broken(0.0), &[1.0], &[1.0, 2.0]).unwrap_err();
        assert_eq!(e.exit_code(), 1);
        assert!(
            e.to_string().contains(
                "calibrator broken returned invalid output: a NaN threshold at test step 1"
            ),
            "{e}"
        );
        let ok = calibrate("broken", &mut Broken(0.0), &[1.0], &[3.0]).unwrap();
        assert_eq!(ok.thresholds, vec![1.0]);
    }
}
