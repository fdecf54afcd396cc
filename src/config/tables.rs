//! The table requests of a config's `tables:` section (SPEC §8): pivots over the
//! matrix axes and the paper's five tables (plus `uq_quality`) as named presets. This
//! is configuration data only: `report` evaluates and renders it.
use crate::metrics::{names, uq};
use cuqds_contract::params::unknown_name;
use cuqds_contract::Problems;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A pivot table: `rows` × `cols` axes, one column group per metric.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Pivot {
    pub title: String,
    pub rows: Vec<String>,
    pub cols: Vec<String>,
    pub metrics: Vec<String>,
    /// Keep cells whose axis value (or its plugin name, the part before `(`) is one of
    /// the listed values.
    #[serde(rename = "where")]
    pub filter: BTreeMap<String, Vec<String>>,
}

/// A table request in a config's `tables:` list: chosen by its keys (`preset`,
/// `leaderboard`, else a pivot), so that an unknown key is named in the error rather
/// than "did not match any variant".
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum TableSpec {
    Preset {
        preset: String,
    },
    /// `{leaderboard: {...}}`: the leaderboard with options (`{preset: leaderboard}` is
    /// the same with the defaults).
    Leaderboard {
        leaderboard: LeaderboardSpec,
    },
    Pivot(Pivot),
}

impl<'de> Deserialize<'de> for TableSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct PresetForm {
            preset: String,
        }
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct LeaderboardForm {
            leaderboard: LeaderboardSpec,
        }
        let v = serde_yaml::Value::deserialize(d)?;
        let has = |k: &str| v.as_mapping().is_some_and(|m| m.contains_key(k));
        let spec = if has("preset") {
            serde_yaml::from_value::<PresetForm>(v).map(|p| TableSpec::Preset { preset: p.preset })
        } else if has("leaderboard") {
            serde_yaml::from_value::<LeaderboardForm>(v).map(|l| TableSpec::Leaderboard {
                leaderboard: l.leaderboard,
            })
        } else {
            serde_yaml::from_value(v).map(TableSpec::Pivot)
        };
        spec.map_err(serde::de::Error::custom)
    }
}

/// The leaderboard over replicates (issue 24; evaluated by `report::leaderboard`): one
/// row per combination of every axis but `over` (the seed), with mean ± std and n of
/// each metric over the replicates, the paired difference to the `reference` row at the
/// same other axes with its 95 % interval across replicates, and the best row per
/// column (by [`crate::metrics::direction`]) within each block of rows that share every
/// axis outside `compare`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LeaderboardSpec {
    /// Empty: a title that says what the table holds.
    pub title: String,
    /// The LaTeX `\label`; empty: `tab:leaderboard`.
    pub label: String,
    /// The replicate axis the statistics run over.
    pub over: String,
    /// Metrics (columns); those no cell has are dropped.
    pub metrics: Vec<String>,
    /// The reference row: axis → value (a label, or a plugin name as in `where`).
    pub reference: BTreeMap<String, String>,
    /// The axes whose rows compete for "best"; rows that differ in any other axis
    /// (model, dataset, …) are ranked separately.
    pub compare: Vec<String>,
    /// Decimal places of the Markdown and LaTeX numbers (the CSV has full precision).
    pub digits: usize,
    /// Keep cells whose axis value (or plugin name) is listed, as a pivot's `where`.
    #[serde(rename = "where")]
    pub filter: BTreeMap<String, Vec<String>>,
}

/// The leaderboard's default metrics: coverage, its gap, local coverage, interval
/// score, NLL, accuracy and region size.
pub const LEADERBOARD_METRICS: &[&str] = &[
    names::CR,
    names::COVERAGE_GAP,
    names::LCE_100,
    names::INTERVAL_SCORE,
    names::NLL,
    "min_ade_6",
    "min_fde_6",
    names::AREA_MEAN,
];

impl Default for LeaderboardSpec {
    fn default() -> Self {
        Self {
            title: String::new(),
            label: String::new(),
            over: "seed".into(),
            metrics: strs(LEADERBOARD_METRICS),
            reference: [("estimator".to_string(), "constant".to_string())].into(),
            compare: strs(&["estimator", "calibrator", "region"]),
            digits: 4,
            filter: BTreeMap::new(),
        }
    }
}

pub const PRESETS: &[&str] = &[
    "accuracy",
    "nll_cr",
    "uc",
    "gpr_vs_direct",
    "cp_vs_pcontrol",
    "uq_quality",
    "regions",
    "leaderboard",
    "conditional",
    "bar",
];

fn accuracy_metrics() -> Vec<String> {
    [
        "min_ade_6",
        "min_fde_6",
        "mr_6",
        "min_ade_1",
        "min_fde_1",
        "mr_1",
    ]
    .map(String::from)
    .to_vec()
}

fn strs(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// A named preset as a pivot over the run's axes (each used only where the run has it):
/// one of the paper's tables (SPEC §8) or one of the harness's own.
pub fn preset(name: &str) -> Option<Pivot> {
    paper_preset(name).or_else(|| harness_preset(name))
}

/// The paper's Tables 1–5 (SPEC §8).
fn paper_preset(name: &str) -> Option<Pivot> {
    let mut filter = BTreeMap::new();
    let p = match name {
        "accuracy" => {
            filter.insert("estimator".into(), strs(&["none", "spci", "gpr"]));
            Pivot {
                title: "Table 1 — accuracy: base vs +SPCI vs +CUQDS".into(),
                rows: strs(&["model"]),
                cols: strs(&["estimator"]),
                metrics: accuracy_metrics(),
                filter,
            }
        }
        "nll_cr" => {
            filter.insert("estimator".into(), strs(&["spci", "gpr"]));
            filter.insert("calibrator".into(), strs(&["p_control"]));
            Pivot {
                title: "Table 2 — NLL and CR: +SPCI vs +CUQDS (P-control)".into(),
                rows: strs(&["model"]),
                cols: strs(&["estimator"]),
                metrics: strs(&["nll", "cr"]),
                filter,
            }
        }
        "uc" => {
            filter.insert("estimator".into(), strs(&["gpr"]));
            filter.insert("calibrator".into(), strs(&["none", "p_control"]));
            Pivot {
                title: "Table 3 — CR with vs without the calibrator (UC), +CUQDS".into(),
                // One row per gpr configuration (e.g. `variant: paper` next to the
                // default), rather than their mean.
                rows: strs(&["model", "estimator"]),
                cols: strs(&["calibrator"]),
                metrics: strs(&["cr"]),
                filter,
            }
        }
        "gpr_vs_direct" => {
            filter.insert("estimator".into(), strs(&["gpr", "direct"]));
            Pivot {
                title: "Table 4 — GPR vs direct modelling (accuracy)".into(),
                rows: strs(&["model"]),
                cols: strs(&["estimator"]),
                metrics: accuracy_metrics(),
                filter,
            }
        }
        "cp_vs_pcontrol" => {
            filter.insert("estimator".into(), strs(&["gpr"]));
            filter.insert("calibrator".into(), strs(&["split_cp", "p_control"]));
            Pivot {
                title: "Table 5 — split CP vs P-control (CR), +CUQDS".into(),
                rows: strs(&["model", "estimator"]),
                cols: strs(&["calibrator"]),
                metrics: strs(&["cr"]),
                filter,
            }
        }
        _ => return None,
    };
    Some(p)
}

/// The harness's own tables: regions, the leaderboard, uncertainty quality, groups and
/// the bar.
fn harness_preset(name: &str) -> Option<Pivot> {
    let filter = BTreeMap::new();
    let p = match name {
        "regions" => Pivot {
            title: "Regions — coverage and size (m²) by region × calibrator".into(),
            rows: strs(&["estimator", "region"]),
            cols: strs(&["calibrator"]),
            metrics: strs(&["cr", "area_mean", "area_final", "horizon_gap", "lce_100"]),
            filter,
        },
        // Evaluated by `report::leaderboard` from [`LeaderboardSpec::default`]; this
        // form names its metrics for the config checks.
        "leaderboard" => Pivot {
            title: "Leaderboard".into(),
            rows: strs(&["estimator", "calibrator"]),
            metrics: strs(LEADERBOARD_METRICS),
            ..Pivot::default()
        },
        // Evaluated by [`uq_quality`] (its rows depend on the run, its skill column on
        // the cells' steps); this form names its metrics for the config checks.
        "uq_quality" => Pivot {
            title: uq_quality_title(),
            rows: strs(&["estimator"]),
            cols: strs(&["calibrator"]),
            metrics: names::UQ_TABLE
                .iter()
                .chain(&[names::INTERVAL_SCORE_SKILL])
                .map(|s| s.to_string())
                .collect(),
            filter,
        },
        "conditional" => Pivot {
            title: "Group-conditional coverage — CR per group (group_cr_<grouping>_<bin>) \
                    and the worst |CR − (1 − alpha)| per grouping (group_gap_<grouping>)"
                .into(),
            rows: strs(&["estimator", "calibrator"]),
            cols: Vec::new(),
            metrics: conditional_metrics(),
            filter,
        },
        // Evaluated by `report::cells::bar_table` (its entries are marks, its rows and
        // columns follow the run's axes); this form names its metrics.
        "bar" => Pivot {
            title: "The bar (issue 19)".into(),
            rows: strs(&["calibrator"]),
            metrics: strs(&[names::CR, names::LCE_100, names::INFINITE_SHARE]),
            ..Pivot::default()
        },
        _ => return None,
    };
    Some(p)
}

/// The `conditional` preset's metrics (`pipeline::calibrate::group_metrics`; those no
/// cell has are dropped): `cr`, `ssc_gap_speed`, the gap of each grouping, then the
/// coverage of each of up to 10 groups per grouping.
fn conditional_metrics() -> Vec<String> {
    let by = ["speed", "sigma", "heading", "scene"];
    let mut m = strs(&[names::CR, names::SSC_GAP_SPEED]);
    m.extend(by.iter().map(|b| format!("group_gap_{b}")));
    m.extend(
        by.iter()
            .flat_map(|b| (0..10).map(move |k| format!("group_cr_{b}_{k}"))),
    );
    m
}

/// The title of the `uq_quality` table (it says how to read the skill column).
pub fn uq_quality_title() -> String {
    format!(
        "Uncertainty quality — {skill} = 1 − IS / IS(constant, same other axes), \
         [{lvl} % moving-block bootstrap over test steps, block ⌈n^(1/3)⌉, {b} resamples, \
         seed {seed}]; ~: the interval contains 0",
        skill = names::INTERVAL_SCORE_SKILL,
        lvl = (uq::BOOTSTRAP_LEVEL * 100.0).round(),
        b = uq::BOOTSTRAP_RESAMPLES,
        seed = uq::BOOTSTRAP_SEED,
    )
}

/// A user's pivot may only name what the run has: its row and column axes and the
/// keys of `where` must be matrix axes or one of the plugins every cell names
/// ([`super::NAMED_BY`]), and each `where` value must match some cell (by its label or
/// its plugin name). A filter that matches nothing is a problem naming the key and
/// listing the values that exist. (Presets are exempt: they use what the run has.)
pub fn check_pivots(tables: &[TableSpec], cells: &[super::Cell], problems: &mut Problems) {
    let named: Vec<Vec<(String, String)>> = cells.iter().map(super::Cell::named_axes).collect();
    let axes: Vec<&str> = named[0].iter().map(|(a, _)| a.as_str()).collect();
    let values = |axis: &str| -> Vec<&str> {
        let mut v: Vec<&str> = named
            .iter()
            .filter_map(|c| c.iter().find(|(a, _)| a == axis).map(|(_, v)| v.as_str()))
            .collect();
        v.dedup();
        v
    };
    let c = Checker {
        axes: &axes,
        values: &values,
    };
    for (i, t) in tables.iter().enumerate() {
        match t {
            TableSpec::Pivot(p) => {
                for (key, list) in [("rows", &p.rows), ("cols", &p.cols)] {
                    for (k, axis) in list.iter().enumerate() {
                        c.axis(&format!("tables[{i}].{key}[{k}]"), axis, problems);
                    }
                }
                c.filter(&format!("tables[{i}].where"), &p.filter, problems);
            }
            TableSpec::Leaderboard { leaderboard: l } => {
                check_leaderboard(&c, &format!("tables[{i}].leaderboard"), l, problems)
            }
            TableSpec::Preset { .. } => {}
        }
    }
}

/// What a table request may name: the run's axes and their values.
struct Checker<'a> {
    axes: &'a [&'a str],
    values: &'a dyn Fn(&str) -> Vec<&'a str>,
}

impl Checker<'_> {
    /// Whether `axis` is one of the run's; a problem at `at` if not.
    fn axis(&self, at: &str, axis: &str, problems: &mut Problems) -> bool {
        let known = self.axes.contains(&axis);
        if !known {
            problems
                .0
                .push(unknown_name(at, "axis", axis, self.axes.iter().copied()));
        }
        known
    }

    /// `value` matches a cell's value of `axis` (its label or plugin name); a problem
    /// saying `so` (what follows) and listing the values if not.
    fn value(&self, at: &str, axis: &str, value: &str, so: &str, problems: &mut Problems) {
        let have = (self.values)(axis);
        if !have.iter().any(|v| *v == value || plugin_name(v) == value) {
            problems.push(
                at.to_string(),
                format!(
                    "`{value}` matches no cell, so {so}; values of `{axis}`: {}",
                    have.join(", ")
                ),
            );
        }
    }

    fn filter(&self, at: &str, filter: &BTreeMap<String, Vec<String>>, problems: &mut Problems) {
        for (axis, wanted) in filter {
            let at = format!("{at}.{axis}");
            if self.axis(&at, axis, problems) {
                for w in wanted {
                    self.value(&at, axis, w, "the table would be empty", problems);
                }
            }
        }
    }
}

/// A leaderboard names metrics of the harness, and its reference and `where` name axes
/// and values of the run (its `over` axis too, unless it is the default `seed`, which
/// a run of one seed does not have as an axis).
fn check_leaderboard(c: &Checker, at: &str, l: &LeaderboardSpec, problems: &mut Problems) {
    for (k, m) in l.metrics.iter().enumerate() {
        if crate::metrics::direction(m).is_none() {
            problems.push(
                format!("{at}.metrics[{k}]"),
                format!("unknown metric `{m}`"),
            );
        }
    }
    if l.over != "seed" {
        c.axis(&format!("{at}.over"), &l.over, problems);
    }
    for (axis, value) in &l.reference {
        let at = format!("{at}.reference.{axis}");
        if c.axis(&at, axis, problems) {
            c.value(&at, axis, value, "no row would be the reference", problems);
        }
    }
    c.filter(&format!("{at}.where"), &l.filter, problems);
}

/// The plugin name of an axis label: `p_control(beta=0.1)` → `p_control`.
pub fn plugin_name(label: &str) -> &str {
    label.split('(').next().unwrap_or(label)
}
