//! The shared test suite every region in the registry must pass: a new region is
//! covered by its file and its registry line (plus, for other code paths, a line in
//! [`VARIANTS`]). Family-specific tests are in the families' files.
use super::testkit::{stream, with_truths_permuted, Gen, Owned};
use super::{area_stream, score_stream, step_score_stream, REGIONS};
use cuqds_contract::{BuildCtx, PluginSpec, Problems, Region, SampleView, Shape};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::OnceLock;

/// Non-default parameter sets that take other code paths; every registered region is
/// also built with its defaults.
pub const VARIANTS: &[(&str, &str)] = &[
    ("box", "{horizon: fitted}"),
    ("tube", "{horizon: fitted}"),
    ("final", "{horizon: fitted}"),
    ("ellipse", "{horizon: flat}"),
    ("ellipse", "{shrinkage: 0.0, speed_floor: 0.0}"),
    ("modes", "{m: 3}"),
    ("modes", "{p: 0.7, shape: ellipse}"),
    ("modes", "{m: 1, horizon: flat}"),
    ("modes", "{shape: ellipse, shrinkage: 0.0}"),
    ("weighted", "{horizon: flat}"),
];

pub fn spec(name: &str, params: &str) -> PluginSpec {
    PluginSpec {
        name: name.to_string(),
        params: serde_yaml::from_str(params).unwrap(),
    }
}

pub fn build(name: &str, params: &str) -> Result<Box<dyn Region>, Problems> {
    REGIONS.build(&spec(name, params), &BuildCtx::standalone("region"))
}

/// (label, name, params) of every registered region with its defaults, then the
/// variants.
fn every_config() -> Vec<(String, &'static str, &'static str)> {
    REGIONS
        .names()
        .map(|n| (n.to_string(), n, "{}"))
        .chain(VARIANTS.iter().map(|&(n, p)| (format!("{n} {p}"), n, p)))
        .collect()
}

/// The validation stream every fitted region of the suite is fitted on.
pub fn validation() -> &'static Owned {
    static V: OnceLock<Owned> = OnceLock::new();
    V.get_or_init(|| stream(Gen::new(3000, 11)))
}

type Fitted = Vec<(String, Box<dyn Region>)>;

/// Every configuration, built and fitted on [`validation`].
fn fitted() -> &'static Fitted {
    static F: OnceLock<Fitted> = OnceLock::new();
    F.get_or_init(|| {
        every_config()
            .into_iter()
            .map(|(label, name, params)| {
                let mut r = build(name, params).unwrap_or_else(|e| panic!("{label}: {e}"));
                r.fit(&validation().view())
                    .unwrap_or_else(|e| panic!("{label}: {e}"));
                (label, r)
            })
            .collect()
    })
}

/// Point of a shape's boundary at parameter t in [0, 1), the shape scaled by `scale`
/// about its centre.
fn boundary(shape: &Shape, t: f64, scale: f64) -> [f64; 2] {
    let (centre, (u, v), angle) = match *shape {
        Shape::Ellipse {
            centre,
            semi,
            angle,
        } => {
            let a = t * std::f64::consts::TAU;
            (centre, (semi[0] * a.cos(), semi[1] * a.sin()), angle)
        }
        Shape::Rect {
            centre,
            half,
            angle,
        } => {
            let (side, f) = ((t * 4.0).floor() as u8, (t * 4.0).fract());
            let g = 2.0 * f - 1.0;
            let local = match side {
                0 => (half[0], half[1] * g),
                1 => (-half[0] * g, half[1]),
                2 => (-half[0], -half[1] * g),
                _ => (half[0] * g, -half[1]),
            };
            (centre, local, angle)
        }
        Shape::Plane => panic!("the plane has no boundary"),
    };
    let (s, c) = angle.sin_cos();
    let (u, v) = (u * scale, v * scale);
    [centre[0] + c * u - s * v, centre[1] + s * u + c * v]
}

/// The step scores of `truth` with point j replaced by `p`.
fn step_score_at(r: &dyn Region, s: &SampleView, truth: &[f64], j: usize, p: [f64; 2]) -> f64 {
    ScoreAt::new(truth).score(r, s, j, p)
}

/// [`step_score_at`] with its buffers kept between calls: the Monte Carlo areas call
/// it about 10^6 times per case, and the two allocations were a quarter of that time.
struct ScoreAt {
    truth: Vec<f64>,
    out: Vec<f64>,
}

impl ScoreAt {
    fn new(truth: &[f64]) -> Self {
        Self {
            truth: truth.to_vec(),
            out: vec![0.0; truth.len() / 2],
        }
    }

    /// Step j's score with point j at `p`; the other points stay those of `new`'s
    /// truth as long as the caller keeps to one j.
    fn score(&mut self, r: &dyn Region, s: &SampleView, j: usize, p: [f64; 2]) -> f64 {
        self.truth[2 * j] = p[0];
        self.truth[2 * j + 1] = p[1];
        r.step_scores(s, &self.truth, &mut self.out);
        self.out[j]
    }
}

const EPS: f64 = 1e-6;
const FAR: [f64; 2] = [1e6, -1e6];

/// Points just inside (≤ q) and just outside (> q) every shape's boundary, per step and
/// jointly (a future inside mode n's region at every step is covered; one step outside
/// every shape is not).
fn check_containment(label: &str, r: &dyn Region, s: &SampleView, truth: &[f64], q: f64) {
    let j_len = truth.len() / 2;
    let per_step: Vec<Vec<Shape>> = (0..j_len)
        .map(|j| {
            let mut v = Vec::new();
            r.shapes(s, q, j, &mut v);
            v
        })
        .collect();
    let mut joint = truth.to_vec();
    let mut outside_at = None;
    for (j, shapes) in per_step.iter().enumerate() {
        assert!(!shapes.is_empty(), "{label}: no shape at step {j}, q {q}");
        for (n, sh) in shapes.iter().enumerate() {
            if *sh == Shape::Plane {
                let v = step_score_at(r, s, truth, j, FAR);
                assert!(
                    v <= q,
                    "{label}: step {j} is free but a far point scores {v} > {q}"
                );
                continue;
            }
            for t in 0..24 {
                let t = (t as f64 + 0.37) / 24.0;
                let inside = boundary(sh, t, 1.0 - EPS);
                let v = step_score_at(r, s, truth, j, inside);
                assert!(
                    v <= q,
                    "{label}: step {j} shape {n} just inside scores {v} > {q}"
                );
                let out = boundary(sh, t, 1.0 + EPS);
                let other = shapes
                    .iter()
                    .enumerate()
                    .any(|(m, o)| m != n && o.contains_scaled(out, 1.0 + 3.0 * EPS));
                if !other {
                    let v = step_score_at(r, s, truth, j, out);
                    assert!(
                        v > q,
                        "{label}: step {j} shape {n} just outside scores {v} <= {q}"
                    );
                    outside_at.get_or_insert((j, out));
                }
            }
        }
        let p = match per_step[j][0] {
            Shape::Plane => FAR,
            sh => boundary(&sh, 0.61, 1.0 - EPS),
        };
        joint[2 * j] = p[0];
        joint[2 * j + 1] = p[1];
    }
    let v = r.score(s, &joint);
    assert!(
        v <= q,
        "{label}: inside mode 0's region at every step, score {v} > {q}"
    );
    if let Some((j, p)) = outside_at {
        joint[2 * j] = p[0];
        joint[2 * j + 1] = p[1];
        let v = r.score(s, &joint);
        assert!(
            v > q,
            "{label}: step {j} outside every shape, score {v} <= {q}"
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn containment_at_the_boundary(
        seed in any::<u64>(),
        k in 1usize..=6,
        per_step in any::<bool>(),
        q in 0.05f64..4.0,
    ) {
        let o = stream(Gen { modes: k, per_step, ..Gen::new(1, seed) });
        let v = o.view();
        for (label, r) in fitted() {
            check_containment(label, r.as_ref(), &v.sample(0), v.truth(0), q);
        }
    }
}

#[test]
fn every_region_builds_fits_and_names_are_unique() {
    let names: Vec<_> = REGIONS.names().collect();
    let mut unique = names.clone();
    unique.sort();
    unique.dedup();
    assert_eq!(unique.len(), names.len(), "{names:?}");
    assert!(names.len() >= 6, "{names:?}");
    let test = stream(Gen::new(400, 5));
    let v = test.view();
    let j_len = v.pred_len();
    for (label, r) in fitted() {
        let r = r.as_ref();
        let scores = score_stream(r, &v);
        let steps = step_score_stream(r, &v);
        let areas = area_stream(r, &v, &vec![1.0; v.len()]);
        for i in 0..v.len() {
            let s = scores[i];
            assert!(s.is_finite() && s >= 0.0, "{label}: score {s}");
            let row = &steps[i * j_len..(i + 1) * j_len];
            let max = row.iter().fold(0.0f64, |a, &b| a.max(b));
            assert!(
                row.iter().all(|x| x.is_finite() && *x >= 0.0),
                "{label}: {row:?}"
            );
            // Each step's region is a projection of the region: max_j step_j <= s.
            assert!(max <= s, "{label}: max step score {max} > score {s}");
            let a = &areas[i * j_len..(i + 1) * j_len];
            assert!(
                a.iter().all(|x| *x > 0.0 && !x.is_nan()),
                "{label}: area {a:?}"
            );
        }
    }
}

#[test]
fn infinite_zero_and_negative_thresholds() {
    let test = stream(Gen::new(20, 6));
    let v = test.view();
    let j_len = v.pred_len();
    let mut out = vec![0.0; j_len];
    let mut shapes = Vec::new();
    for (label, r) in fitted() {
        for i in 0..v.len() {
            let s = v.sample(i);
            r.area(&s, f64::INFINITY, &mut out);
            assert!(out.iter().all(|a| *a == f64::INFINITY), "{label}: {out:?}");
            r.area(&s, -1.0, &mut out);
            assert!(out.iter().all(|a| *a == 0.0), "{label}: {out:?}");
            r.area(&s, 0.0, &mut out);
            for (j, &a) in out.iter().enumerate() {
                shapes.clear();
                r.shapes(&s, 1.0, j, &mut shapes);
                let free = shapes == [Shape::Plane];
                // A step the region leaves free is the whole plane for every q >= 0.
                assert_eq!(
                    a,
                    if free { f64::INFINITY } else { 0.0 },
                    "{label} step {j}"
                );
                shapes.clear();
                r.shapes(&s, f64::INFINITY, j, &mut shapes);
                assert_eq!(shapes, [Shape::Plane], "{label}");
                shapes.clear();
                r.shapes(&s, -0.5, j, &mut shapes);
                assert!(shapes.is_empty(), "{label}: {shapes:?}");
            }
            // An infinite threshold covers every future.
            assert!(r.score(&s, v.truth(i)) <= f64::INFINITY);
        }
    }
}

/// Monte Carlo area of the step-j region at q with about `n` points, stratified over
/// the oriented bounding rectangles of the region's shapes (each 10 % larger than its
/// shape; a point counts in the first rectangle that holds it). The rectangles come
/// from `shapes`, but membership is decided by the step score alone, and the test
/// checks that no point on the rectangles' outer boundary is in the region.
fn monte_carlo(r: &dyn Region, s: &SampleView, q: f64, j: usize, n: usize, seed: u64) -> f64 {
    let mut shapes = Vec::new();
    r.shapes(s, q, j, &mut shapes);
    let strata: Vec<Shape> = shapes
        .iter()
        .map(|sh| match *sh {
            Shape::Ellipse {
                centre,
                semi,
                angle,
            } => Shape::Rect {
                centre,
                half: [semi[0] * 1.1, semi[1] * 1.1],
                angle,
            },
            Shape::Rect {
                centre,
                half,
                angle,
            } => Shape::Rect {
                centre,
                half: [half[0] * 1.1, half[1] * 1.1],
                angle,
            },
            Shape::Plane => panic!("no area to sample"),
        })
        .collect();
    let size = |b: &Shape| match b {
        Shape::Rect { half, .. } => 4.0 * half[0] * half[1],
        _ => unreachable!(),
    };
    let mut at = ScoreAt::new(s.top_mode());
    let total: f64 = strata.iter().map(size).sum();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut estimate = 0.0;
    for (b, rect) in strata.iter().enumerate() {
        for t in 0..1000 {
            let p = boundary(rect, t as f64 / 1000.0, 1.0);
            let inner = strata
                .iter()
                .enumerate()
                .any(|(c, o)| c != b && o.contains_scaled(p, 1.0 - 1e-9));
            if !inner {
                let v = at.score(r, s, j, p);
                assert!(
                    v > q,
                    "the region reaches the sampling boundary: {v} <= {q}"
                );
            }
        }
        let m = ((n as f64 * size(rect) / total) as usize).max(10_000);
        let mut hits = 0usize;
        let Shape::Rect {
            centre,
            half,
            angle,
        } = *rect
        else {
            unreachable!()
        };
        let (sn, cs) = angle.sin_cos();
        for _ in 0..m {
            let u = rng.random_range(-1.0..1.0) * half[0];
            let w = rng.random_range(-1.0..1.0) * half[1];
            let p = [centre[0] + cs * u - sn * w, centre[1] + sn * u + cs * w];
            if strata[..b].iter().any(|o| o.contains_scaled(p, 1.0)) {
                continue;
            }
            hits += (at.score(r, s, j, p) <= q) as usize;
        }
        estimate += size(rect) * hits as f64 / m as f64;
    }
    estimate
}

/// Samples where unions overlap, nest (coincident and nearly coincident modes) and
/// separate, around a moving agent.
pub fn crafted_samples() -> Vec<Owned> {
    let base = stream(Gen {
        modes: 6,
        ..Gen::new(1, 3)
    });
    let layouts: [[[f64; 2]; 6]; 3] = [
        // Overlapping fan, spaced below a radius.
        [
            [0.0, 0.0],
            [0.6, 0.2],
            [1.1, -0.3],
            [0.3, 0.9],
            [-0.5, 0.4],
            [1.6, 0.8],
        ],
        // Nested: three coincident, one 1e-9 away, one overlapping, one apart.
        [
            [0.0, 0.0],
            [0.0, 0.0],
            [1e-9, 0.0],
            [0.0, 0.0],
            [0.4, 0.1],
            [5.0, 5.0],
        ],
        // Disjoint.
        [
            [0.0, 0.0],
            [9.0, 0.0],
            [0.0, 9.0],
            [-9.0, 0.0],
            [0.0, -9.0],
            [9.0, 9.0],
        ],
    ];
    layouts
        .iter()
        .map(|offsets| {
            let mut o = base.clone();
            let j_len = o.data.pred_len;
            for (k, off) in offsets.iter().enumerate() {
                for j in 0..j_len {
                    let at = (k * j_len + j) * 2;
                    o.preds.modes[at] = 2.0 + off[0];
                    o.preds.modes[at + 1] = -1.0 + off[1];
                }
            }
            o.preds.probs = vec![0.3, 0.25, 0.2, 0.1, 0.1, 0.05];
            o.sigma.values = vec![0.8];
            o
        })
        .collect()
}

#[test]
fn area_matches_monte_carlo_within_one_percent() {
    let test = stream(Gen::new(2, 8));
    let mut cases: Vec<Owned> = crafted_samples();
    cases.push(test);
    for (label, r) in fitted() {
        let r = r.as_ref();
        for (c, o) in cases.iter().enumerate() {
            let v = o.view();
            let s = v.sample(0);
            let j_len = v.pred_len();
            let (q, j) = (
                [0.9, 1.3, 0.7, 2.0][c],
                [j_len - 1, j_len - 1, j_len - 1, 1][c],
            );
            let mut area = vec![0.0; j_len];
            r.area(&s, q, &mut area);
            let mut shapes = Vec::new();
            r.shapes(&s, q, j, &mut shapes);
            if shapes == [Shape::Plane] {
                assert_eq!(area[j], f64::INFINITY, "{label}");
                continue;
            }
            let mc = monte_carlo(r, &s, q, j, 1_000_000, 17 + c as u64);
            let rel = (area[j] - mc).abs() / mc;
            assert!(
                rel <= 0.01,
                "{label} case {c}: area {} vs MC {mc} ({rel})",
                area[j]
            );
        }
    }
}

#[test]
fn fit_sees_validation_only() {
    let other = stream(Gen::new(1500, 12));
    let test = stream(Gen::new(300, 13));
    let perm: Vec<usize> = (0..test.data.len()).map(|i| (i * 7 + 3) % 300).collect();
    let permuted = with_truths_permuted(&test, &perm);
    for (label, name, params) in every_config() {
        let fit = |streams: &[&Owned]| {
            let mut r = build(name, params).unwrap();
            for s in streams {
                r.fit(&s.view()).unwrap();
            }
            r
        };
        let a = fit(&[validation()]);
        let ra = a.fit_report();
        // The fitted state is a function of the validation stream alone: test truths
        // do not reach it, and refitting forgets an earlier stream.
        let b = fit(&[validation()]);
        let c = fit(&[&other, validation()]);
        for r in [&b, &c] {
            assert_eq!(bits(&r.fit_report()), bits(&ra), "{label}");
        }
        // The same state scores alike: regions fitted apart agree on any test stream.
        for t in [&test, &permuted] {
            let (sa, sc) = (
                score_stream(a.as_ref(), &t.view()),
                score_stream(c.as_ref(), &t.view()),
            );
            assert_eq!(bits_of(&sa), bits_of(&sc), "{label}");
            let _ = area_stream(a.as_ref(), &t.view(), &sa);
        }
        // Scoring the test stream (original or permuted) left the fitted state alone.
        assert_eq!(bits(&a.fit_report()), bits(&ra), "{label}");
        // What is fitted does depend on the validation stream.
        if !ra.is_empty() {
            let d = fit(&[&other]);
            assert_ne!(bits(&d.fit_report()), bits(&ra), "{label}");
        }
    }
}

fn bits_of(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn bits(r: &[(String, f64)]) -> Vec<(String, u64)> {
    r.iter().map(|(k, v)| (k.clone(), v.to_bits())).collect()
}

#[test]
fn fitted_horizon_grows_with_the_step() {
    // The validation errors grow linearly with the step (testkit), so every fitted
    // profile must too: the scale is what `horizon: fitted` is for.
    for (label, r) in fitted() {
        let s: Vec<f64> = r
            .fit_report()
            .into_iter()
            .filter(|(k, _)| k.starts_with("s_"))
            .map(|(_, v)| v)
            .collect();
        if s.is_empty() {
            continue;
        }
        assert!(s.windows(2).all(|w| w[1] > w[0]), "{label}: {s:?}");
        assert!(s[s.len() - 1] > 3.0 * s[0], "{label}: {s:?}");
    }
}

#[test]
fn fitted_options_need_a_validation_stream() {
    let empty = stream(Gen::new(0, 1));
    for name in REGIONS.names() {
        let mut r = build(name, "{horizon: fitted}").unwrap();
        let e = r.fit(&empty.view()).unwrap_err();
        let cuqds_contract::PluginError::Config(p) = &e else {
            panic!("{name}: {e}");
        };
        let at = &p.0[0].path;
        assert!(
            [
                "region.params.horizon",
                "region.name",
                "region.params.shape"
            ]
            .contains(&at.as_str()),
            "{name}: {e}"
        );
        assert!(
            e.to_string().contains("validation stream, which is empty"),
            "{e}"
        );
    }
    // Flat regions without fitted state need none.
    for name in ["box", "tube", "final"] {
        build(name, "{}").unwrap().fit(&empty.view()).unwrap();
    }
}

#[test]
fn bad_parameters_name_their_key() {
    let cases = [
        (
            "box",
            "{horizon: curved}",
            "region.params.horizon",
            "expected one of flat, fitted",
        ),
        (
            "tube",
            "{horizn: flat}",
            "region.params.horizn",
            "did you mean `horizon`",
        ),
        (
            "ellipse",
            "{shrinkage: 1.5}",
            "region.params.shrinkage",
            "[0, 1]",
        ),
        (
            "ellipse",
            "{speed_floor: -1}",
            "region.params.speed_floor",
            ">= 0",
        ),
        ("modes", "{m: 0}", "region.params.m", ">= 1"),
        ("modes", "{p: 0.0}", "region.params.p", "(0, 1]"),
        ("modes", "{p: 1.5}", "region.params.p", "(0, 1]"),
        ("modes", "{m: 2, p: 0.5}", "region.params.p", "not both"),
        (
            "modes",
            "{shape: square}",
            "region.params.shape",
            "tube, ellipse",
        ),
        ("weighted", "{horizon: 3}", "region.params.horizon", ""),
    ];
    for (name, params, path, msg) in cases {
        let Err(e) = build(name, params) else {
            panic!("{name} {params} built");
        };
        assert_eq!(e.0[0].path, path, "{name} {params}: {e}");
        assert!(e.0[0].message.contains(msg), "{name} {params}: {e}");
    }
    let e = build("nope", "{}").err().unwrap();
    assert_eq!(e.0[0].path, "region.name");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// `box`, `tube` and `final` with their defaults give the old scores bit for bit.
    #[test]
    fn old_scores_are_kept_bit_for_bit(
        j_len in 1usize..12,
        xs in proptest::collection::vec(-60.0f64..60.0, 48),
        sig in proptest::collection::vec(0.001f64..20.0, 12),
        per_step in any::<bool>(),
    ) {
        let (pred, truth) = (&xs[..2 * j_len], &xs[24..24 + 2 * j_len]);
        let sigma = if per_step { &sig[..j_len] } else { &sig[..1] };
        let s = SampleView { modes: pred, probs: &[1.0], top: 0, sigma, history: &[0.0; 4], dt: 0.1 };
        for name in ["box", "tube", "final"] {
            let old = crate::scores::SCORES
                .build(&PluginSpec::named(name), &BuildCtx::standalone("score"))
                .unwrap()
                .score(pred, truth, sigma);
            let new = build(name, "{}").unwrap().score(&s, truth);
            prop_assert_eq!(new.to_bits(), old.to_bits(), "{}", name);
        }
    }
}

#[test]
fn old_scores_on_a_stream_of_the_top_mode() {
    let o = stream(Gen {
        per_step: true,
        ..Gen::new(2000, 21)
    });
    let v = o.view();
    for name in ["box", "tube", "final"] {
        let old = crate::scores::SCORES
            .build(&PluginSpec::named(name), &BuildCtx::standalone("score"))
            .unwrap();
        let new = score_stream(build(name, "{}").unwrap().as_ref(), &v);
        for (i, n) in new.iter().enumerate() {
            let p = o.preds.mode(i, o.preds.top_mode(i));
            let want = old.score(p, v.truth(i), o.sigma.of(i));
            assert_eq!(n.to_bits(), want.to_bits(), "{name} sample {i}");
        }
    }
}

#[test]
fn max_type_regions_score_the_max_of_their_steps() {
    let o = stream(Gen::new(300, 22));
    let v = o.view();
    let j_len = v.pred_len();
    for (label, r) in fitted() {
        if label.starts_with("modes") {
            continue; // a union: max_j step_j <= s (checked for all regions above)
        }
        let s = score_stream(r.as_ref(), &v);
        let st = step_score_stream(r.as_ref(), &v);
        for i in 0..v.len() {
            let max = st[i * j_len..(i + 1) * j_len]
                .iter()
                .fold(0.0f64, |a, &b| a.max(b));
            assert_eq!(max.to_bits(), s[i].to_bits(), "{label}");
        }
    }
}

#[test]
fn degenerate_ellipses_are_safe_and_their_areas_exact() {
    let val = super::testkit::on_heading_line(validation(), 0.5);
    let cases = crafted_samples();
    let test = stream(Gen::new(3, 9));
    for (name, params) in [
        ("ellipse", "{shrinkage: 0.0}"),
        ("modes", "{shape: ellipse, shrinkage: 0.0}"),
        ("modes", "{shape: ellipse, shrinkage: 0.0, m: 2}"),
    ] {
        let mut r = build(name, params).unwrap();
        r.fit(&val.view()).unwrap();
        let report = r.fit_report();
        assert!(report.iter().all(|(_, v)| v.is_finite()), "{report:?}");
        // The singular S_j got a floor: a needle, but a finite one.
        let mut shapes = Vec::new();
        let v = test.view();
        r.shapes(&v.sample(0), 1.0, 2, &mut shapes);
        let Shape::Ellipse { semi, .. } = shapes[0] else {
            panic!("{shapes:?}")
        };
        assert!(semi[0] / semi[1] > 100.0 && semi[1] > 0.0, "{semi:?}");
        for (c, o) in cases.iter().chain([&test]).enumerate() {
            let v = o.view();
            let s = v.sample(0);
            let j = v.pred_len() - 1 - c % 2;
            let q = 1.0 + 0.3 * c as f64;
            let mut area = vec![0.0; v.pred_len()];
            r.area(&s, q, &mut area);
            let mc = monte_carlo(r.as_ref(), &s, q, j, 1_000_000, 40 + c as u64);
            let rel = (area[j] - mc).abs() / mc;
            assert!(
                rel <= 0.01,
                "{name} {params} case {c}: {} vs {mc} ({rel})",
                area[j]
            );
            check_containment(name, r.as_ref(), &s, v.truth(0), q);
        }
    }
}
