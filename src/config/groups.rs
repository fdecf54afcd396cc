//! The `groups:` key of a cell (SPEC §6 "Groups"; issue 19, item 2): the groupings
//! whose memberships the calibrator receives with each step. Each grouping partitions
//! the stream by a quantity known before the step's outcome — never the outcome
//! itself — and several groupings may be given at once (they overlap: a step is in one
//! group of each). The memberships are computed by `pipeline::calibrate::groups`.
//!
//! ```yaml
//! groups:
//!   - speed                      # last observed speed, 5 bins (the default)
//!   - {by: sigma, bins: 4}       # the estimator's sigma (mean over the horizon)
//!   - {by: heading, bins: 3}     # |heading change| over the observed history
//!   - scene                      # the sample's scene (one group per scene name)
//! ```
//!
//! Bin edges are the validation stream's quantiles k/bins (k = 1 .. bins − 1), so the
//! bins hold about equal shares of the validation steps. Without `groups:` (the
//! default) no step has a group and every calibrator runs exactly as before.
use cuqds_contract::params::{from_value, unknown_name};
use cuqds_contract::Problems;
use serde::{Deserialize, Serialize};
use serde_yaml::{Mapping, Value};

/// What a grouping bins.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroupBy {
    /// Last observed speed |x_{L−1} − x_{L−2}| / dt (0 with fewer than 2 observed steps).
    Speed,
    /// The estimator's sigma of the step (mean over the horizon).
    Sigma,
    /// |Heading change| between the first and the last observed displacement, radians
    /// in [0, π] (0 with fewer than 3 observed steps or a standing agent).
    Heading,
    /// The sample's scene name: one group per name (validation names first); `bins`
    /// is not used.
    Scene,
}

impl GroupBy {
    pub const NAMES: &'static [&'static str] = &["speed", "sigma", "heading", "scene"];
    pub fn name(self) -> &'static str {
        match self {
            GroupBy::Speed => "speed",
            GroupBy::Sigma => "sigma",
            GroupBy::Heading => "heading",
            GroupBy::Scene => "scene",
        }
    }
}

/// One grouping of `groups:`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grouping {
    pub by: GroupBy,
    /// Number of quantile bins (>= 2; ignored by `scene`).
    #[serde(default = "default_bins")]
    pub bins: usize,
}

fn default_bins() -> usize {
    5
}

/// Read `groups:` of a cell document (absent or null: no groups), recording every
/// problem with its key path: an unknown grouping, `bins` < 2, a grouping given twice.
pub fn parse(doc: &Mapping, problems: &mut Problems) -> Vec<Grouping> {
    let list = match doc.get("groups") {
        None | Some(Value::Null) => return Vec::new(),
        Some(Value::Sequence(s)) => s,
        Some(v) => {
            problems.push(
                "groups",
                format!(
                    "expected a list of groupings ({}), found {}",
                    GroupBy::NAMES.join(", "),
                    cuqds_contract::params::kind_of(v)
                ),
            );
            return Vec::new();
        }
    };
    let mut out: Vec<Grouping> = Vec::new();
    for (i, item) in list.iter().enumerate() {
        let path = format!("groups[{i}]");
        let map = match item {
            Value::String(s) => {
                let mut m = Mapping::new();
                m.insert("by".into(), Value::String(s.clone()));
                m
            }
            Value::Mapping(m) => m.clone(),
            v => {
                let kind = cuqds_contract::params::kind_of(v);
                problems.push(
                    &path,
                    format!("expected a grouping name or {{by, bins}}, found {kind}"),
                );
                continue;
            }
        };
        if let Some(Value::String(by)) = map.get("by") {
            if !GroupBy::NAMES.contains(&by.as_str()) {
                let known = GroupBy::NAMES.iter().copied();
                problems
                    .0
                    .push(unknown_name(&format!("{path}.by"), "grouping", by, known));
                continue;
            }
        }
        match from_value::<Grouping>(Value::Mapping(map), &path) {
            Ok(g) if g.by != GroupBy::Scene && g.bins < 2 => problems.push(
                format!("{path}.bins"),
                format!("expected an integer >= 2, got {}", g.bins),
            ),
            Ok(g) if out.iter().any(|o| o.by == g.by) => problems.push(
                &path,
                format!("the grouping `{}` is given twice", g.by.name()),
            ),
            Ok(g) => out.push(g),
            Err(p) => problems.0.push(p),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse_str(yaml: &str) -> Result<Vec<Grouping>, String> {
        let doc: Mapping = serde_yaml::from_str(yaml).unwrap();
        let mut p = Problems::default();
        let g = parse(&doc, &mut p);
        if p.is_empty() {
            Ok(g)
        } else {
            Err(p.to_string())
        }
    }

    #[test]
    fn groupings_parse_with_defaults() {
        let g = parse_str("groups: [speed, {by: sigma, bins: 3}, scene]").unwrap();
        assert_eq!(g.len(), 3);
        assert_eq!((g[0].by, g[0].bins), (GroupBy::Speed, 5));
        assert_eq!((g[1].by, g[1].bins), (GroupBy::Sigma, 3));
        assert!(parse_str("seed: 1").unwrap().is_empty());
    }

    #[test]
    fn bad_groupings_name_the_key() {
        let e = parse_str("groups: [sped]").unwrap_err();
        assert!(
            e.contains("groups[0].by") && e.contains("unknown grouping `sped`"),
            "{e}"
        );
        assert!(e.contains("did you mean `speed`"), "{e}");
        let e = parse_str("groups: [speed, {by: sigma, bins: 1}]").unwrap_err();
        assert!(
            e.contains("groups[1].bins: expected an integer >= 2, got 1"),
            "{e}"
        );
        let e = parse_str("groups: [{by: speed, bin: 3}]").unwrap_err();
        assert!(e.contains("groups[0]") && e.contains("bin"), "{e}");
        let e = parse_str("groups: [speed, speed]").unwrap_err();
        assert!(e.contains("groups[1]") && e.contains("twice"), "{e}");
        let e = parse_str("groups: speed").unwrap_err();
        assert!(e.contains("groups: expected a list"), "{e}");
    }
}
