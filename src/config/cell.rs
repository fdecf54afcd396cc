//! The last pass of `config::parse`: one fully resolved cell document (the file with a
//! matrix assignment applied) checked into a [`CellConfig`] — its plugin specs, each
//! built once purely to check its parameters, and its `train`, `metrics` and `output`
//! sections.
use super::matrix::show;
use super::TrainConfig;
use super::{Built, CheckFn, Erased, Families};
use cuqds_contract::params::from_value;
use cuqds_contract::{BuildCtx, PluginSpec, Problems};
use cuqds_plugins::{CALIBRATORS, DATASETS, REGIONS};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_yaml::{Mapping, Value};
use std::path::Path;

/// Which accuracy metrics to compute (SPEC §7).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MetricsConfig {
    /// k values for minADE/minFDE/MR/brier-minFDE.
    pub ks: Vec<usize>,
    /// Miss-rate threshold on minFDE, metres (strict `>`).
    pub miss_threshold: f64,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        Self {
            ks: vec![1, 6],
            miss_threshold: 2.0,
        }
    }
}

/// What a run writes (SPEC §8).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OutputConfig {
    /// Output directory; default `results/<name>` (relative to the working directory).
    pub dir: Option<String>,
    /// Write `steps.parquet` for every cell.
    pub steps: bool,
    /// Draw `plots/` at the end of the run (needs `steps`).
    pub plots: bool,
    /// The checkpoint cache directory, relative to the config file; default
    /// `<out>/../.cache` (`results/.cache`). `cuqds run --cache-dir` overrides it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cache: Option<String>,
}

impl Default for OutputConfig {
    fn default() -> Self {
        Self {
            dir: None,
            steps: true,
            plots: true,
            cache: None,
        }
    }
}

/// The configuration of one matrix cell: everything a single run needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CellConfig {
    pub seed: u64,
    pub alpha: f64,
    pub dataset: PluginSpec,
    pub model: PluginSpec,
    pub estimator: PluginSpec,
    /// The prediction region (SPEC §4); `score` is its old name, still read.
    #[serde(alias = "score")]
    pub region: PluginSpec,
    pub calibrator: PluginSpec,
    pub train: TrainConfig,
    pub metrics: MetricsConfig,
    pub output: OutputConfig,
    /// Groupings whose memberships the calibrator receives (SPEC §6 "Groups"); none
    /// by default, and then not serialised, so existing records stay byte-identical.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub groups: Vec<super::groups::Grouping>,
}

impl CellConfig {
    /// Everything that determines the trained model and its predictions and sigmas:
    /// cells with equal keys share one training and one inference pass.
    pub fn inference_key(&self) -> String {
        serde_json::json!({
            "seed": self.seed,
            "dataset": self.dataset,
            "model": self.model,
            "estimator": self.estimator,
            "train": self.train,
        })
        .to_string()
    }
    pub fn build_ctx<'a>(&self, path: &str, base_dir: &'a Path) -> BuildCtx<'a> {
        BuildCtx {
            path: path.to_string(),
            alpha: self.alpha,
            seed: self.seed,
            base_dir,
        }
    }
}

/// The plugin keys of a cell: (key, default name when the key is absent, check), in
/// the order of [`CellConfig`]'s fields (and of the problems reported). A check builds
/// the plugin from its spec and returns it type-erased (the registries hold different
/// trait objects, `Registry<dyn Dataset>`, …); the first instance of each specification
/// is kept in the experiment's [`super::Built`] for the run. Models and estimators are
/// checked by `families` (the engine's registries), or for form only without.
fn plugins(families: Families) -> [(&'static str, Option<&'static str>, Option<CheckFn>); 5] {
    [
        (
            "dataset",
            Some("synthetic"),
            Some(|s, c| DATASETS.build(s, c).map(|p| Box::new(p) as Erased)),
        ),
        ("model", None, families.model),
        ("estimator", Some("constant"), families.estimator),
        (
            "region",
            Some("box"),
            Some(|s, c| REGIONS.build(s, c).map(|p| Box::new(p) as Erased)),
        ),
        (
            "calibrator",
            Some("p_control"),
            Some(|s, c| CALIBRATORS.build(s, c).map(|p| Box::new(p) as Erased)),
        ),
    ]
}

/// Check one fully resolved cell document.
pub(super) fn check_cell(
    doc: &Mapping,
    base_dir: &Path,
    families: Families,
    built: &Built,
) -> Result<CellConfig, Problems> {
    let table = plugins(families);
    let mut problems = Problems::default();
    let doc = &region_alias(doc, &mut problems);
    let seed = seed(doc, &mut problems);
    let alpha = alpha(doc, &mut problems);
    let specs = table.map(|(key, default, _)| plugin_spec(doc, key, default, &mut problems));
    let train: TrainConfig = section(doc, "train", &mut problems);
    let metrics: MetricsConfig = section(doc, "metrics", &mut problems);
    let output: OutputConfig = section(doc, "output", &mut problems);
    let groups = super::groups::parse(doc, &mut problems);
    for ((key, _, check), spec) in table.iter().zip(&specs) {
        if let (Some(check), Some(spec)) = (check, spec) {
            let ctx = BuildCtx {
                path: key.to_string(),
                alpha,
                seed,
                base_dir,
            };
            if built.has(key, spec, &ctx) {
                continue; // the same specification was built (and kept) for another cell
            }
            match check(spec, &ctx) {
                Ok(instance) => built.keep(key, spec, &ctx, instance),
                Err(ps) => problems.0.extend(ps.0),
            }
        }
    }
    train.check(&mut problems);
    if metrics.ks.is_empty() || metrics.ks.contains(&0) {
        problems.push("metrics.ks", "expected a non-empty list of integers >= 1");
    }
    if metrics.miss_threshold.is_nan() || metrics.miss_threshold <= 0.0 {
        problems.push(
            "metrics.miss_threshold",
            format!("expected a number > 0, found {}", metrics.miss_threshold),
        );
    }
    match specs {
        [Some(dataset), Some(model), Some(estimator), Some(region), Some(calibrator)]
            if problems.is_empty() =>
        {
            Ok(CellConfig {
                seed,
                alpha,
                dataset,
                model,
                estimator,
                region,
                calibrator,
                train,
                metrics,
                output,
                groups,
            })
        }
        _ => Err(problems),
    }
}

/// `score:` is the old name of `region:` (SPEC §4): a document that uses it is read as
/// if it said `region:` (problems then name `region`); giving both is a problem.
fn region_alias(doc: &Mapping, problems: &mut Problems) -> Mapping {
    let mut doc = doc.clone();
    if let Some(v) = doc.remove("score") {
        if doc.contains_key("region") {
            problems.push(
                "score",
                "`score` is the old name of `region`: give one of them, not both",
            );
        } else {
            doc.insert("region".into(), v);
        }
    }
    doc
}

fn seed(doc: &Mapping, problems: &mut Problems) -> u64 {
    match doc.get("seed") {
        None => 0,
        Some(v) => v.as_u64().unwrap_or_else(|| {
            problems.push(
                "seed",
                format!("expected a non-negative integer, found {}", show(v)),
            );
            0
        }),
    }
}

fn alpha(doc: &Mapping, problems: &mut Problems) -> f64 {
    match doc.get("alpha") {
        None => 0.1,
        Some(v) => match v.as_f64() {
            Some(a) if a > 0.0 && a < 1.0 => a,
            _ => {
                problems.push(
                    "alpha",
                    format!("expected a number in (0, 1), found {}", show(v)),
                );
                0.1
            }
        },
    }
}

/// Deserialize the mapping `doc[key]` (or the default when absent), recording
/// problems. serde stops at the first bad field; so that every bad field of the
/// section is reported at once (and the range checks still see the good ones), the
/// offending top-level field is dropped, taking its default, and the rest is read
/// again. With problems recorded the cell is rejected, so the partly defaulted value
/// is only ever range-checked, never run.
pub(super) fn section<T: DeserializeOwned + Default>(
    doc: &Mapping,
    key: &str,
    problems: &mut Problems,
) -> T {
    let mut value = match doc.get(key) {
        None | Some(Value::Null) => return T::default(),
        Some(v) => v.clone(),
    };
    loop {
        match from_value::<T>(value.clone(), key) {
            Ok(t) => return t,
            Err(p) => {
                let field = p
                    .path
                    .strip_prefix(key)
                    .and_then(|rest| rest.strip_prefix('.'))
                    .map(|rest| rest.split(['.', '[']).next().unwrap_or(rest).to_string());
                problems.0.push(p);
                // Only a field that is really there can be dropped; anything else (an
                // unknown key, a section that is not a mapping) ends the reading.
                let dropped = match (&mut value, field) {
                    // `shift_remove`: the fields after it keep their order, and with it the
                    // order in which their problems are reported.
                    (Value::Mapping(m), Some(f)) => m.shift_remove(f.as_str()).is_some(),
                    _ => false,
                };
                if !dropped {
                    return T::default();
                }
            }
        }
    }
}

fn plugin_spec(
    doc: &Mapping,
    key: &str,
    default: Option<&str>,
    problems: &mut Problems,
) -> Option<PluginSpec> {
    match doc.get(key) {
        None | Some(Value::Null) => match default {
            Some(d) => Some(PluginSpec::named(d)),
            None => {
                problems.push(key, "missing: expected `{ name: ..., params: {...} }`");
                None
            }
        },
        // A bare string is shorthand for `{ name: ... }`.
        Some(Value::String(s)) => Some(PluginSpec::named(s)),
        Some(v) => from_value(v.clone(), key)
            .map_err(|p| problems.0.push(p))
            .ok(),
    }
}
