//! The leaderboard over replicates (issue 24; a table of SPEC §8 beyond the paper's):
//! which configuration is best, and is it beyond the seed-to-seed noise?
//!
//! * **Rows**: one per combination of every axis but the replicate axis (`over`,
//!   default `seed`); its cells are the replicates.
//! * **Entries**: mean ± sample std and n (replicates with a value) of each metric.
//! * **Paired difference** to the reference row (default: estimator `constant`) at the
//!   same other axes: the metric's difference per replicate (same seed on both sides),
//!   its mean and a 95 % interval across replicates ([`super::stats::paired`]: a
//!   t-interval below 10 pairs, a seeded paired bootstrap from there on), marked `*`
//!   when the interval excludes 0. An infinite value on either side of a pair gives no
//!   difference (`–`).
//! * **Best** per column, by [`crate::metrics::direction`] (lower, higher, or for
//!   coverage the closest to 1 − alpha), among the rows that share every axis outside
//!   `compare` (so scenes or models are ranked separately); ties are all marked.
//!
//! Rendered as Markdown (two tables: means, then differences), CSV in long format (one
//! line per row × metric with numeric `n`, `mean`, `std`, `diff_mean`, `ci_lo`, `ci_hi`)
//! and LaTeX (`table` environments with `\caption` and `\label`, the best in bold).
use super::stats::{self, Diff};
use super::{
    csv_line, csv_number, markdown_table, passes, plugin_name, tex, tex_table, SummaryRow,
};
use crate::config::LeaderboardSpec;
use crate::metrics::{direction, uq, Direction};

/// One metric of one row.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    /// Replicates with a value.
    pub n: usize,
    pub mean: Option<f64>,
    pub std: Option<f64>,
    /// The paired difference to the reference row (`None` for the reference itself).
    pub diff: Option<Diff>,
    pub best: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// Every axis but the replicate axis, with its value.
    pub key: Vec<(String, String)>,
    /// Cells (replicates) of the row.
    pub cells: usize,
    pub is_reference: bool,
    /// One per metric of the leaderboard.
    pub entries: Vec<Entry>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Leaderboard {
    pub title: String,
    pub label: String,
    pub over: String,
    /// The axes shown as row labels: those whose value varies between rows.
    pub shown: Vec<String>,
    pub metrics: Vec<String>,
    /// The reference as `axis=value`, e.g. `estimator=constant`.
    pub reference: String,
    /// The shown axes that separate rows ranked apart (outside `compare`).
    pub blocks: Vec<String>,
    /// 1 − alpha: the target of coverage metrics.
    pub target: Option<f64>,
    pub digits: usize,
    pub rows: Vec<Row>,
}

/// Rows of the leaderboard: (key, its cells), in order of first appearance.
type Groups<'a> = Vec<(Vec<(String, String)>, Vec<&'a SummaryRow>)>;

fn group<'a>(rows: &[&'a SummaryRow], over: &str) -> Groups<'a> {
    let mut out: Groups = Vec::new();
    for r in rows {
        let key: Vec<(String, String)> =
            r.axes.iter().filter(|(a, _)| a != over).cloned().collect();
        match out.iter_mut().find(|(k, _)| *k == key) {
            Some((_, cells)) => cells.push(r),
            None => out.push((key, vec![r])),
        }
    }
    out
}

/// The reference row of row `g`: its key with each reference axis set to the reference
/// value (a label, or a plugin name; an exact label wins). `None` when a reference axis
/// is not an axis of the rows or no row matches.
fn reference_of(groups: &Groups, g: &[(String, String)], spec: &LeaderboardSpec) -> Option<usize> {
    if spec.reference.is_empty()
        || spec
            .reference
            .keys()
            .any(|a| !g.iter().any(|(k, _)| k == a))
    {
        return None;
    }
    let matches = |key: &[(String, String)], exact: bool| {
        key.len() == g.len()
            && key.iter().zip(g).all(|((a, v), (b, w))| {
                a == b
                    && match spec.reference.get(a) {
                        Some(r) => v == r || (!exact && plugin_name(v) == r),
                        None => v == w,
                    }
            })
    };
    let find = |exact: bool| groups.iter().position(|(k, _)| matches(k, exact));
    find(true).or_else(|| find(false))
}

/// The paired difference `a − ref` of `metric`, replicates matched by their `over`
/// value (replicates on one side only are left out).
fn paired_diff(
    a: &[&SummaryRow],
    reference: &[&SummaryRow],
    metric: &str,
    over: &str,
) -> Option<Diff> {
    let d: Vec<f64> = a
        .iter()
        .filter_map(|r| {
            let x = r.metrics.get(metric)?;
            let b = reference.iter().find(|c| c.axis(over) == r.axis(over))?;
            Some(x - b.metrics.get(metric)?)
        })
        .collect();
    stats::paired(&d)
}

/// A row's distance from the best value of `metric` (smaller is better); `None`
/// where the metric has no direction or no target is known.
fn badness(metric: &str, mean: f64, target: Option<f64>) -> Option<f64> {
    match direction(metric)? {
        Direction::Lower => Some(mean),
        Direction::Higher => Some(-mean),
        Direction::Target => target.map(|t| (mean - t).abs()),
    }
}

/// Mark the best entry of each metric within each block of rows that share every axis
/// outside `compare` (when at least two rows of the block have a value and not all of
/// them are equally good).
fn mark_best(rows: &mut [Row], metrics: &[String], compare: &[String], target: Option<f64>) {
    let block = |r: &Row| -> Vec<(String, String)> {
        r.key
            .iter()
            .filter(|(a, _)| !compare.contains(a))
            .cloned()
            .collect()
    };
    let blocks: Vec<Vec<(String, String)>> = rows.iter().map(block).collect();
    for (k, m) in metrics.iter().enumerate() {
        for b in &blocks {
            let members: Vec<(usize, f64)> = (0..rows.len())
                .filter(|&i| blocks[i] == *b)
                .filter_map(|i| Some((i, badness(m, rows[i].entries[k].mean?, target)?)))
                .collect();
            let Some(best) = members.iter().map(|&(_, v)| v).min_by(f64::total_cmp) else {
                continue;
            };
            // A best shared by every row of the block says nothing (e.g. accuracy,
            // which the calibrators share): not marked.
            if members.len() < 2 || members.iter().all(|&(_, v)| v == best) {
                continue;
            }
            for &(i, v) in &members {
                rows[i].entries[k].best = v == best;
            }
        }
    }
}

/// Evaluate a leaderboard over summary rows; `target` is 1 − alpha (when every cell
/// has the same alpha). `None` when no cell is left or no metric is present.
pub fn leaderboard(
    spec: &LeaderboardSpec,
    rows: &[SummaryRow],
    target: Option<f64>,
) -> Option<Leaderboard> {
    let kept: Vec<&SummaryRow> = rows.iter().filter(|r| passes(&spec.filter, r)).collect();
    let metrics: Vec<String> = spec
        .metrics
        .iter()
        .filter(|m| kept.iter().any(|r| r.metrics.get(m).is_some()))
        .cloned()
        .collect();
    if kept.is_empty() || metrics.is_empty() {
        return None;
    }
    let groups = group(&kept, &spec.over);
    let mut out: Vec<Row> = Vec::new();
    for (g, (key, cells)) in groups.iter().enumerate() {
        let reference = reference_of(&groups, key, spec);
        let entries = metrics
            .iter()
            .map(|m| {
                let vals: Vec<f64> = cells.iter().filter_map(|r| r.metrics.get(m)).collect();
                let ms = stats::mean_std(&vals);
                let diff = match reference {
                    Some(h) if h != g => paired_diff(cells, &groups[h].1, m, &spec.over),
                    _ => None,
                };
                Entry {
                    n: vals.len(),
                    mean: ms.map(|x| x.0),
                    std: ms.and_then(|x| x.1),
                    diff,
                    best: false,
                }
            })
            .collect();
        out.push(Row {
            key: key.clone(),
            cells: cells.len(),
            is_reference: reference == Some(g),
            entries,
        });
    }
    mark_best(&mut out, &metrics, &spec.compare, target);
    let axes: Vec<String> = groups[0].0.iter().map(|(a, _)| a.clone()).collect();
    let varies = |a: &String| {
        out.iter()
            .any(|r| r.key.iter().find(|(k, _)| k == a) != out[0].key.iter().find(|(k, _)| k == a))
    };
    let mut shown: Vec<String> = axes.iter().filter(|a| varies(a)).cloned().collect();
    if shown.is_empty() {
        shown = axes;
    }
    let blocks = shown
        .iter()
        .filter(|a| !spec.compare.contains(a))
        .cloned()
        .collect();
    let reference: Vec<String> = spec
        .reference
        .iter()
        .map(|(a, v)| format!("{a}={v}"))
        .collect();
    Some(Leaderboard {
        title: title(spec),
        label: if spec.label.is_empty() {
            "tab:leaderboard".into()
        } else {
            spec.label.clone()
        },
        over: spec.over.clone(),
        shown,
        metrics,
        reference: reference.join(", "),
        blocks,
        target,
        digits: spec.digits,
        rows: out,
    })
}

fn title(spec: &LeaderboardSpec) -> String {
    let t = if spec.title.is_empty() {
        format!("Leaderboard — mean ± std over {}", spec.over)
    } else {
        spec.title.clone()
    };
    t + &super::where_text(&spec.filter)
}

/// A number with `digits` decimals; `inf`, `-inf`; `–` for none.
fn num(v: Option<f64>, digits: usize) -> String {
    match v {
        None => "–".into(),
        Some(x) if x.is_infinite() => if x > 0.0 { "inf" } else { "-inf" }.into(),
        Some(x) => format!("{x:.digits$}"),
    }
}

/// How an entry is decorated: the best mean in bold, `*` after a difference whose
/// interval excludes 0.
struct Style {
    bold: fn(&str) -> String,
    pm: &'static str,
    star: &'static str,
}

const MD: Style = Style {
    bold: |s| format!("**{s}**"),
    pm: " ± ",
    star: " *",
};
const TEX: Style = Style {
    bold: |s| format!("\\textbf{{{s}}}"),
    pm: " $\\pm$ ",
    star: "$^{*}$",
};

impl Leaderboard {
    fn labels(&self, r: &Row) -> Vec<String> {
        self.shown
            .iter()
            .map(|a| {
                r.key
                    .iter()
                    .find(|(k, _)| k == a)
                    .map(|(_, v)| v.clone())
                    .unwrap_or_default()
            })
            .collect()
    }

    fn mean_text(&self, e: &Entry, s: &Style) -> String {
        let m = num(e.mean, self.digits);
        let mut t = if e.best { (s.bold)(&m) } else { m };
        if let Some(sd) = e.std {
            t = format!("{t}{}{}", s.pm, num(Some(sd), self.digits));
        }
        if e.diff.is_some_and(|d| d.excludes_zero()) {
            t.push_str(s.star);
        }
        t
    }

    fn diff_text(&self, r: &Row, e: &Entry, s: &Style) -> String {
        let Some(d) = e.diff else {
            return if r.is_reference {
                "ref".into()
            } else {
                "–".into()
            };
        };
        let sign = |x: f64| {
            let t = num(Some(x), self.digits);
            if x >= 0.0 {
                format!("+{t}")
            } else {
                t
            }
        };
        match d.ci {
            None => sign(d.mean),
            Some((lo, hi, _)) => format!(
                "{} [{}, {}]{}",
                sign(d.mean),
                num(Some(lo), self.digits),
                num(Some(hi), self.digits),
                if d.excludes_zero() { s.star } else { "" }
            ),
        }
    }

    fn has_diffs(&self) -> bool {
        self.rows
            .iter()
            .any(|r| r.entries.iter().any(|e| e.diff.is_some()))
    }

    fn body(&self, s: &Style, text: impl Fn(&Row, &Entry, &Style) -> String) -> Vec<Vec<String>> {
        self.rows
            .iter()
            .map(|r| {
                let mut line = self.labels(r);
                line.push(r.cells.to_string());
                line.extend(r.entries.iter().map(|e| text(r, e, s)));
                line
            })
            .collect()
    }

    fn header(&self) -> Vec<String> {
        let mut h = self.shown.clone();
        h.push("n".into());
        h.extend(self.metrics.iter().cloned());
        h
    }

    /// How to read the table (the Markdown paragraph and the LaTeX caption).
    pub fn legend(&self) -> String {
        let dir = |want: Direction| -> Vec<&str> {
            self.metrics
                .iter()
                .filter(|m| direction(m) == Some(want))
                .map(String::as_str)
                .collect()
        };
        let mut better = Vec::new();
        for (want, how) in [(Direction::Lower, "lower"), (Direction::Higher, "higher")] {
            let ms = dir(want);
            if !ms.is_empty() {
                better.push(format!("{how} for {}", ms.join(", ")));
            }
        }
        let targets = dir(Direction::Target);
        if !targets.is_empty() {
            better.push(match self.target {
                Some(t) => format!("closest to 1 − alpha = {t} for {}", targets.join(", ")),
                None => format!(
                    "not ranked for {} (cells differ in alpha)",
                    targets.join(", ")
                ),
            });
        }
        let within = match self.blocks.is_empty() {
            true => String::new(),
            false => format!(" among rows of equal {}", self.blocks.join(", ")),
        };
        let mut out = format!(
            "n: {over} values per row; mean ± std over them. Bold: the best mean per column{within} (better: {}).",
            better.join("; "),
            over = self.over,
        );
        if self.has_diffs() {
            out.push_str(&format!(
                " Δ: the paired difference to the row with {r} at the same other axes (same {over} on both sides), its mean and \
                 [{lvl} % t-interval across {over} values; a paired bootstrap of {b} resamples, seed {seed}, from {k} pairs on]; \
                 *: the interval excludes 0.",
                r = self.reference,
                over = self.over,
                lvl = (stats::LEVEL * 100.0).round(),
                b = uq::BOOTSTRAP_RESAMPLES,
                seed = uq::BOOTSTRAP_SEED,
                k = stats::BOOTSTRAP_FROM,
            ));
        }
        out
    }

    pub fn markdown(&self) -> String {
        let mut out = format!(
            "## {}\n\n{}\n\n{}\n",
            self.title,
            self.legend(),
            markdown_table(
                &self.header(),
                &self.body(&MD, |_, e, s| self.mean_text(e, s))
            )
        );
        if self.has_diffs() {
            out.push_str(&format!(
                "\n### Δ to {} (paired over {})\n\n{}\n",
                self.reference,
                self.over,
                markdown_table(
                    &self.header(),
                    &self.body(&MD, |r, e, s| self.diff_text(r, e, s))
                )
            ));
        }
        out
    }

    /// Long format: one line per row × metric, numbers at full precision.
    pub fn csv(&self) -> String {
        let axes: Vec<String> = self.rows[0].key.iter().map(|(a, _)| a.clone()).collect();
        let mut header = axes.clone();
        header.extend(
            [
                "metric",
                "direction",
                "n",
                "mean",
                "std",
                "best",
                "is_reference",
                "reference",
                "diff_n",
                "diff_mean",
                "diff_std",
                "ci_lo",
                "ci_hi",
                "ci_method",
                "excludes_zero",
            ]
            .map(String::from),
        );
        let mut out = csv_line(&header);
        for r in &self.rows {
            for (m, e) in self.metrics.iter().zip(&r.entries) {
                let mut line: Vec<String> = r.key.iter().map(|(_, v)| v.clone()).collect();
                let d = e.diff;
                let ci = d.and_then(|d| d.ci);
                line.extend([
                    m.clone(),
                    direction(m)
                        .map(|d| format!("{d:?}").to_lowercase())
                        .unwrap_or_default(),
                    e.n.to_string(),
                    csv_number(e.mean),
                    csv_number(e.std),
                    e.best.to_string(),
                    r.is_reference.to_string(),
                    self.reference.clone(),
                    d.map(|d| d.n.to_string()).unwrap_or_default(),
                    csv_number(d.map(|d| d.mean)),
                    csv_number(d.and_then(|d| d.std)),
                    csv_number(ci.map(|c| c.0)),
                    csv_number(ci.map(|c| c.1)),
                    ci.map(|c| c.2.name().to_string()).unwrap_or_default(),
                    d.map(|d| d.excludes_zero().to_string()).unwrap_or_default(),
                ]);
                out.push_str(&csv_line(&line));
            }
        }
        out
    }

    /// Two `table` environments (means; differences, when there are any).
    pub fn latex(&self) -> String {
        let header: Vec<String> = self.header().iter().map(|h| tex(h)).collect();
        let esc_rows = |body: Vec<Vec<String>>| -> Vec<Vec<String>> {
            body.into_iter()
                .map(|line| {
                    let k = self.shown.len();
                    line.iter()
                        .enumerate()
                        .map(|(i, c)| {
                            if i < k {
                                tex(c)
                            } else {
                                c.replace('–', "--")
                            }
                        })
                        .collect()
                })
                .collect()
        };
        let caption = format!("{}. {}", tex(&self.title), tex(&self.legend()));
        let means = esc_rows(self.body(&TEX, |_, e, s| self.mean_text(e, s)));
        let mut out = tex_table(&caption, &self.label, &header, &means, self.shown.len());
        if self.has_diffs() {
            let caption = format!(
                "{}: paired difference to {} (mean over {}, 95\\,\\% interval); $^{{*}}$: the interval excludes 0.",
                tex(&self.title),
                tex(&self.reference),
                tex(&self.over)
            );
            let diffs = esc_rows(self.body(&TEX, |r, e, s| self.diff_text(r, e, s)));
            out.push('\n');
            out.push_str(&tex_table(
                &caption,
                &format!("{}-diff", self.label),
                &header,
                &diffs,
                self.shown.len(),
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::Metrics;

    fn row(est: &str, seed: &str, cr: f64, is: f64) -> SummaryRow {
        SummaryRow {
            cell: format!("{est}-{seed}"),
            axes: vec![
                ("estimator".into(), est.into()),
                ("calibrator".into(), "p_control".into()),
                ("seed".into(), seed.into()),
            ],
            metrics: Metrics(vec![
                ("cr".into(), Some(cr)),
                ("interval_score".into(), Some(is)),
            ]),
        }
    }

    /// Two estimators × three seeds at one calibrator.
    fn toy() -> Vec<SummaryRow> {
        vec![
            row("constant", "1", 0.88, 10.0),
            row("constant", "2", 0.90, 12.0),
            row("constant", "3", 0.92, 14.0),
            row("gpr(variant=paper)", "1", 0.85, 9.0),
            row("gpr(variant=paper)", "2", 0.87, 10.0),
            row("gpr(variant=paper)", "3", 0.86, 12.5),
        ]
    }

    /// A 3-seed toy: every number against a hand computation.
    #[test]
    fn three_seeds_against_a_hand_computation() {
        let rows = toy();
        let l = leaderboard(&LeaderboardSpec::default(), &rows, Some(0.9)).unwrap();
        // Rows: the two estimators (the calibrator does not vary, so it is not shown).
        assert_eq!(l.shown, ["estimator"]);
        assert_eq!(l.metrics, ["cr", "interval_score"]);
        let (c, g) = (&l.rows[0], &l.rows[1]);
        assert!(c.is_reference && !g.is_reference);
        assert_eq!((c.cells, g.entries[1].n), (3, 3));
        // gpr interval score: mean (9 + 10 + 12.5)/3 = 10.5; deviations −1.5, −0.5, 2:
        // variance (2.25 + 0.25 + 4)/2 = 3.25.
        let e = &g.entries[1];
        assert!((e.mean.unwrap() - 10.5).abs() < 1e-12);
        assert!((e.std.unwrap() - 3.25f64.sqrt()).abs() < 1e-12);
        // Paired by seed: d = (9 − 10, 10 − 12, 12.5 − 14) = (−1, −2, −1.5): mean −1.5,
        // sd 0.5, 95 % t-interval −1.5 ± t(0.975, 2) · 0.5/√3.
        let d = e.diff.unwrap();
        let h = 4.302652729911275 * 0.5 / 3f64.sqrt();
        let (lo, hi, m) = d.ci.unwrap();
        assert_eq!((d.n, m), (3, stats::Method::T));
        assert!((d.mean + 1.5).abs() < 1e-12 && (d.std.unwrap() - 0.5).abs() < 1e-12);
        assert!((lo - (-1.5 - h)).abs() < 1e-9 && (hi - (-1.5 + h)).abs() < 1e-9);
        assert!(d.excludes_zero(), "[{lo}, {hi}]");
        // cr: d = (−0.03, −0.03, −0.06): mean −0.04, sd √((1e-4 + 1e-4 + 4e-4)/2).
        let d = g.entries[0].diff.unwrap();
        let sd = (6e-4f64 / 2.0).sqrt();
        assert!((d.mean + 0.04).abs() < 1e-12 && (d.std.unwrap() - sd).abs() < 1e-12);
        let (lo, hi, _) = d.ci.unwrap();
        let h = 4.302652729911275 * sd / 3f64.sqrt();
        assert!((lo - (-0.04 - h)).abs() < 1e-9 && (hi - (-0.04 + h)).abs() < 1e-9);
        assert!(!d.excludes_zero(), "[{lo}, {hi}] holds 0");
        // Best: the lower interval score (gpr); the coverage closest to 0.9 (constant's
        // 0.90 against gpr's 0.86).
        assert!(g.entries[1].best && !c.entries[1].best);
        assert!(c.entries[0].best && !g.entries[0].best);
    }

    /// The toy's Markdown, CSV and LaTeX: bold best, `*`, `ref`, full-precision numbers.
    #[test]
    fn three_seeds_rendered() {
        let rows = toy();
        let l = leaderboard(&LeaderboardSpec::default(), &rows, Some(0.9)).unwrap();
        // Markdown: bold best, the star where the interval excludes 0, `ref`.
        let md = l.markdown();
        let cells = |start: &str| -> Vec<Vec<String>> {
            md.lines()
                .filter(|l| l.starts_with(start))
                .map(|l| l.split('|').map(|c| c.trim().to_string()).collect())
                .collect()
        };
        let gpr = cells("| gpr");
        assert_eq!(
            gpr[0][2..5],
            ["3", "0.8600 ± 0.0100", "**10.5000** ± 1.8028 *"],
            "{md}"
        );
        // −1.5 ± 1.2421 (h = 4.3027 · 0.2887).
        assert_eq!(
            gpr[1][3..5],
            ["-0.0400 [-0.0830, 0.0030]", "-1.5000 [-2.7421, -0.2579] *"]
        );
        assert_eq!(cells("| constant")[1][3..5], ["ref", "ref"]);
        // CSV: numbers at full precision, one line per row × metric.
        let csv = l.csv();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 1 + 2 * 2);
        assert!(lines[0].starts_with("estimator,calibrator,metric,direction,n,mean,std,"));
        let f: Vec<&str> = lines[4].split(',').collect();
        assert_eq!(
            &f[..5],
            [
                "gpr(variant=paper)",
                "p_control",
                "interval_score",
                "lower",
                "3"
            ]
        );
        assert_eq!(f[5].parse::<f64>().unwrap(), 10.5);
        let h = 4.302652729911275 * 0.5 / 3f64.sqrt();
        assert_eq!(f[11].parse::<f64>().unwrap(), -1.5);
        assert!(
            (f[13].parse::<f64>().unwrap() - (-1.5 - h)).abs() < 1e-9,
            "{}",
            f[13]
        );
        assert!(
            (f[14].parse::<f64>().unwrap() - (-1.5 + h)).abs() < 1e-9,
            "{}",
            f[14]
        );
        assert_eq!(&f[15..], ["t", "true"]);
        // LaTeX: caption, label, the best in bold.
        let tex = l.latex();
        assert!(tex.contains("\\caption{Leaderboard") && tex.contains("\\label{tab:leaderboard}"));
        assert!(
            tex.contains("\\textbf{10.5000} $\\pm$ 1.8028$^{*}$"),
            "{tex}"
        );
        assert!(tex.contains("\\label{tab:leaderboard-diff}"));
        // The reference by plugin name, and `digits`.
        let spec = LeaderboardSpec {
            reference: [("estimator".to_string(), "gpr".to_string())].into(),
            digits: 2,
            ..LeaderboardSpec::default()
        };
        let l = leaderboard(&spec, &rows, Some(0.9)).unwrap();
        assert!(l.rows[1].is_reference && l.rows[0].entries[1].diff.unwrap().mean == 1.5);
        assert!(l.markdown().contains("12.00 ± 2.00"), "{}", l.markdown());
    }
}
