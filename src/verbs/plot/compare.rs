//! The comparison figure (issue 24; SPEC §8 plots): per block of cells that share every
//! axis but the estimator, the calibrator and the seed, one figure with one line per
//! estimator × calibrator — the rolling coverage over a stated trailing window (with
//! the 1 − alpha line) and the rolling mean of the finite half-widths q_t·sigma_t over
//! the same window — each the mean over the seeds at every test step, with a band of
//! ± one standard deviation across the seeds (no band for one seed). Drawn when a
//! block has two seeds or two estimators (one of each is the group figure already);
//! `plots/compare-NN.{svg,png}`.
//!
//! The seeds' streams are compared step by step, so they are cut to the shortest one.
use super::{cells_by, read_steps, rolling, titled, width_desc, window_of, write_figure};
use super::{Panel, Stacked};
use crate::config::{Cell, Experiment};
use std::path::{Path, PathBuf};

/// At most this many points per curve.
const POINTS: usize = 800;

/// One line: its label and, per plotted step, (t, mean, std) over the seeds.
struct Line {
    label: String,
    seeds: usize,
    coverage: Vec<(f64, f64, f64)>,
    width: Vec<(f64, f64, f64)>,
}

/// Rolling mean of the finite values of the last `window` steps, from the first full
/// window on (`None` where the window holds no finite value).
fn rolling_finite_mean(v: &[Option<f64>], window: usize) -> Vec<Option<f64>> {
    let (mut sum, mut n) = (0.0, 0usize);
    let finite = |x: Option<f64>| x.filter(|x| x.is_finite());
    let mut out = Vec::new();
    for t in 0..v.len() {
        if let Some(x) = finite(v[t]) {
            sum += x;
            n += 1;
        }
        if t >= window {
            if let Some(x) = finite(v[t - window]) {
                sum -= x;
                n -= 1;
            }
        }
        if t + 1 >= window {
            out.push((n > 0).then(|| sum / n as f64));
        }
    }
    out
}

/// Mean and standard deviation (n − 1; 0 for one value) at each plotted position of
/// per-seed curves that start at step `first`.
fn across_seeds(curves: &[Vec<Option<f64>>], first: usize) -> Vec<(f64, f64, f64)> {
    let len = curves.iter().map(Vec::len).min().unwrap_or(0);
    let step = len.div_ceil(POINTS).max(1);
    (0..len)
        .step_by(step)
        .filter_map(|i| {
            let v: Vec<f64> = curves.iter().filter_map(|c| c[i]).collect();
            if v.len() < curves.len() {
                return None; // a seed without a value here: no honest mean
            }
            let n = v.len() as f64;
            let mean = v.iter().sum::<f64>() / n;
            let var = match v.len() {
                1 => 0.0,
                _ => v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0),
            };
            Some(((first + i) as f64, mean, var.sqrt()))
        })
        .collect()
}

/// The lines of a block: its cells grouped by estimator and calibrator (the seeds of a
/// line), each with calibrated steps; the window and the common stream length.
fn lines(dir: &Path, cells: &[&Cell], shown: &[&str]) -> Result<(Vec<Line>, usize, usize), String> {
    let mut groups: Vec<(String, Vec<&Cell>)> = Vec::new();
    for c in cells {
        let label: Vec<&str> = shown
            .iter()
            .filter_map(|a| c.axes.iter().find(|(k, _)| k == a).map(|(_, v)| v.as_str()))
            .collect();
        let label = if label.is_empty() {
            c.config.calibrator.name.clone()
        } else {
            label.join(" / ")
        };
        match groups.iter_mut().find(|(l, _)| *l == label) {
            Some((_, v)) => v.push(c),
            None => groups.push((label, vec![c])),
        }
    }
    let mut steps = Vec::new();
    for (label, cells) in groups {
        let mut seeds = Vec::new();
        for c in cells {
            let path = dir.join("cells").join(&c.id).join("steps.parquet");
            if path.exists() {
                let (cov, _, w) = read_steps(&path)?;
                if cov.iter().any(Option::is_some) {
                    seeds.push((cov, w));
                }
            }
        }
        if !seeds.is_empty() {
            steps.push((label, seeds));
        }
    }
    let len = steps
        .iter()
        .flat_map(|(_, s)| s.iter().map(|(c, _)| c.len()))
        .min()
        .unwrap_or(0);
    let window = window_of(len);
    let out = steps
        .into_iter()
        .map(|(label, seeds)| {
            let cov: Vec<Vec<Option<f64>>> = seeds
                .iter()
                .map(|(c, _)| {
                    rolling(&c[..len], window)
                        .into_iter()
                        .map(|p| Some(p.1))
                        .collect()
                })
                .collect();
            let width: Vec<Vec<Option<f64>>> = seeds
                .iter()
                .map(|(_, w)| rolling_finite_mean(&w[..len], window))
                .collect();
            Line {
                label,
                seeds: seeds.len(),
                coverage: across_seeds(&cov, window - 1),
                width: across_seeds(&width, window - 1),
            }
        })
        .collect();
    Ok((out, window, len))
}

/// The two panels of a comparison figure: rolling coverage (with the legend) and the
/// mean half-width, each line with its band (coverage bands clamped to [0, 1]).
fn compare_panels<'a>(
    lines: &[Line],
    window: usize,
    alpha: f64,
    width_desc: &'a str,
) -> Vec<Panel<'a>> {
    let pick = |f: fn(&Line) -> &Vec<(f64, f64, f64)>, clamp: (f64, f64)| {
        let series = lines
            .iter()
            .map(|l| (l.label.clone(), f(l).iter().map(|p| (p.0, p.1)).collect()))
            .collect();
        let bands = lines
            .iter()
            .map(|l| {
                f(l).iter()
                    .map(|p| (p.0, (p.1 - p.2).max(clamp.0), (p.1 + p.2).min(clamp.1)))
                    .collect()
            })
            .collect();
        (series, bands)
    };
    let w = window;
    let (cov, cov_bands) = pick(|l| &l.coverage, (0.0, 1.0));
    let (width, width_bands) = pick(|l| &l.width, (0.0, f64::INFINITY));
    vec![
        Panel {
            title: format!("rolling coverage (trailing window of {w} test steps)"),
            y_desc: "coverage",
            series: cov,
            bands: cov_bands,
            target: Some(1.0 - alpha),
            legend: true,
        },
        Panel {
            title: format!(
                "mean half-width q_t·sigma_t over the window of {w} steps (finite values)"
            ),
            y_desc: width_desc,
            series: width,
            bands: width_bands,
            target: None,
            legend: false,
        },
    ]
}

/// Write `plots/compare-<n>.svg` (and `.png` with a font) per block with at least two
/// lines or two seeds; returns the files written.
pub fn plot_compare(
    dir: &Path,
    exp: &Experiment,
    change_points: &[usize],
    png: bool,
) -> Result<Vec<PathBuf>, String> {
    let compared = ["estimator", "calibrator"];
    let varies = |a: &str| {
        let mut v = exp
            .cells
            .iter()
            .filter_map(|c| c.axes.iter().find(|(k, _)| k == a));
        let first = v.next();
        v.any(|x| Some(x) != first)
    };
    let shown: Vec<&str> = compared.iter().copied().filter(|a| varies(a)).collect();
    let mut written = Vec::new();
    let blocks = cells_by(exp, &["estimator", "calibrator", "seed"]);
    for (g, (key, cells)) in blocks.iter().enumerate() {
        let (lines, window, len) = lines(dir, cells, &shown)?;
        let seeds = lines.iter().map(|l| l.seeds).max().unwrap_or(0);
        // One seed and one estimator: the group figure already shows these lines.
        let mut estimators: Vec<String> = cells
            .iter()
            .map(|c| serde_json::to_string(&c.config.estimator).unwrap_or_default())
            .collect();
        estimators.sort();
        estimators.dedup();
        if lines.is_empty() || (estimators.len() < 2 && seeds < 2) || len < window {
            continue;
        }
        let what = match seeds {
            1 => "estimators × calibrators (one seed)".to_string(),
            n => format!("estimators × calibrators, mean ± std over {n} seeds"),
        };
        let title = titled(&exp.name, &what, key);
        let fig = Stacked {
            title: &title,
            panels: compare_panels(&lines, window, cells[0].config.alpha, width_desc(exp)),
            len,
            change_points,
        };
        let stem = format!("compare-{:02}", g + 1);
        written.extend(write_figure(dir, &stem, (1100, 800), png, &fig)?);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rolling_finite_mean_and_seed_statistics() {
        let v = [Some(1.0), Some(f64::INFINITY), Some(3.0), None, Some(5.0)];
        // Windows of 2: [1, inf] → 1; [inf, 3] → 3; [3, –] → 3; [–, 5] → 5.
        let m = rolling_finite_mean(&v, 2);
        assert_eq!(m, [Some(1.0), Some(3.0), Some(3.0), Some(5.0)]);
        let s = across_seeds(&[vec![Some(1.0), Some(2.0)], vec![Some(3.0), None]], 5);
        // Step 1 has a seed without a value: left out.
        assert_eq!(s, [(5.0, 2.0, 2f64.sqrt())]);
        assert_eq!(across_seeds(&[vec![Some(1.0)]], 0), [(0.0, 1.0, 0.0)]);
    }
}
