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

/// A table request in a config's `tables:` list.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum TableSpec {
    Preset { preset: String },
    Pivot(Pivot),
}

pub const PRESETS: &[&str] = &[
    "accuracy",
    "nll_cr",
    "uc",
    "gpr_vs_direct",
    "cp_vs_pcontrol",
    "uq_quality",
    "regions",
    "conditional",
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

/// The paper's tables (SPEC §8) as pivots over the axes `model`, `estimator`,
/// `calibrator` (each used only where the run has it).
pub fn preset(name: &str) -> Option<Pivot> {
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
        "regions" => Pivot {
            title: "Regions — coverage and size (m²) by region × calibrator".into(),
            rows: strs(&["estimator", "region"]),
            cols: strs(&["calibrator"]),
            metrics: strs(&["cr", "area_mean", "area_final", "horizon_gap", "lce_100"]),
            filter,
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
    for (i, t) in tables.iter().enumerate() {
        let TableSpec::Pivot(p) = t else { continue };
        for (key, list) in [("rows", &p.rows), ("cols", &p.cols)] {
            for (k, axis) in list.iter().enumerate() {
                if !axes.contains(&axis.as_str()) {
                    problems.0.push(unknown_name(
                        &format!("tables[{i}].{key}[{k}]"),
                        "axis",
                        axis,
                        axes.iter().copied(),
                    ));
                }
            }
        }
        for (axis, wanted) in &p.filter {
            if !axes.contains(&axis.as_str()) {
                problems.0.push(unknown_name(
                    &format!("tables[{i}].where.{axis}"),
                    "axis",
                    axis,
                    axes.iter().copied(),
                ));
                continue;
            }
            let have = values(axis);
            for w in wanted {
                let hit = have.iter().any(|v| v == w || plugin_name(v) == w);
                if !hit {
                    problems.push(
                        format!("tables[{i}].where.{axis}"),
                        format!(
                            "`{w}` matches no cell, so the table would be empty; values of `{axis}`: {}",
                            have.join(", ")
                        ),
                    );
                }
            }
        }
    }
}

/// The plugin name of an axis label: `p_control(beta=0.1)` → `p_control`.
pub fn plugin_name(label: &str) -> &str {
    label.split('(').next().unwrap_or(label)
}
