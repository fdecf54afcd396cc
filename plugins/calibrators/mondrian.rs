//! `mondrian`: group-conditional calibration by running one calibrator per group
//! (SPEC §6 "Groups"; issue 19, item 2). Mondrian conformal prediction (Vovk et al.,
//! "Algorithmic Learning in a Random World", §4.5) splits the stream into categories
//! known before the outcome and calibrates each separately, so each category gets the
//! guarantee of the inner rule (long-run coverage for the online trackers) on its own
//! steps.
//!
//! A step's category is the tuple of its groups, one per grouping (`groups:` of the
//! cell: e.g. its speed bin, or its (speed bin, sigma bin) pair when two groupings are
//! given): the groups of one grouping partition the stream, and several groupings are
//! partitioned by their intersection. Each category runs its own copy of `calibrator`
//! (any registered calibrator, with its parameters), started from the fresh state, and
//! sees only its own steps, validation included. A pooled copy sees every step; a
//! category that has seen fewer than `min_steps` steps plays the pooled threshold (its
//! own copy still learns), so a rare category never plays the inner rule's
//! uninformed start. Without groups every step is in the one empty category, which is
//! then the pooled rule itself.
//!
//! Guarantee: per category, that of the inner rule on the category's own subsequence
//! (once past `min_steps`); coverage conditional on a single group of an overlapping
//! grouping is not targeted (that is `mvp`). Infinite exactly when the inner rule is.
//! Cost per step: the inner rule's twice (pooled and category) plus one hash lookup.
use super::CALIBRATORS;
use cuqds_contract::params::{from_value, join};
use cuqds_contract::{defaults, BuildCtx, Calibrator, GroupStream, Plugin, PluginSpec, Problems};
use serde::{Deserialize, Serialize};
use serde_yaml::Value;
use std::collections::HashMap;

pub const PLUGIN: Plugin<dyn Calibrator> = Plugin {
    summary: "Mondrian: one copy of any calibrator per group (category = the step's groups), pooled below min_steps",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.at_least("min_steps", p.min_steps, 1);
        c.finish()?;
        let inner = build_inner(&p.calibrator, ctx)?;
        Ok(Box::new(Mondrian::new(inner, p.min_steps as u64)))
    },
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// The calibrator run per category: a registered name, or `{name, params}`.
    pub calibrator: Value,
    /// A category plays its own threshold once it has seen this many steps (>= 1).
    pub min_steps: usize,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            calibrator: Value::String("quantile_tracker".into()),
            min_steps: 100,
        }
    }
}

/// Build the inner calibrator; its problems are reported under
/// `<path>.calibrator.name` / `<path>.calibrator.params`.
pub fn build_inner(raw: &Value, ctx: &BuildCtx) -> Result<Box<dyn Calibrator>, Problems> {
    let path = join(&ctx.path, "calibrator");
    let spec = match raw {
        Value::String(s) => PluginSpec::named(s),
        v => from_value::<PluginSpec>(v.clone(), &path).map_err(|p| Problems(vec![p]))?,
    };
    CALIBRATORS.build(
        &spec,
        &BuildCtx {
            path,
            ..ctx.clone()
        },
    )
}

/// One category's calibrator and the steps it has seen.
struct Category {
    cal: Box<dyn Calibrator>,
    seen: u64,
}

impl Clone for Category {
    fn clone(&self) -> Self {
        Self {
            cal: self.cal.clone_box(),
            seen: self.seen,
        }
    }
}

pub struct Mondrian {
    /// The inner rule's fresh state: each new category starts from a copy of it.
    fresh: Box<dyn Calibrator>,
    pooled: Box<dyn Calibrator>,
    categories: Vec<Category>,
    index: HashMap<Box<[u32]>, usize>,
    min_steps: u64,
    testing: bool,
}

impl Clone for Mondrian {
    fn clone(&self) -> Self {
        Self {
            fresh: self.fresh.clone_box(),
            pooled: self.pooled.clone_box(),
            categories: self.categories.clone(),
            index: self.index.clone(),
            min_steps: self.min_steps,
            testing: self.testing,
        }
    }
}

impl Mondrian {
    pub fn new(inner: Box<dyn Calibrator>, min_steps: u64) -> Self {
        Self {
            pooled: inner.clone_box(),
            fresh: inner,
            categories: Vec::new(),
            index: HashMap::new(),
            min_steps,
            testing: false,
        }
    }

    /// The category of `groups`, created (from the fresh state) on first sight.
    fn category(&mut self, groups: &[u32]) -> &mut Category {
        let i = match self.index.get(groups) {
            Some(&i) => i,
            None => {
                let mut cal = self.fresh.clone_box();
                if self.testing {
                    cal.start_test();
                }
                self.categories.push(Category { cal, seen: 0 });
                let i = self.categories.len() - 1;
                self.index.insert(groups.into(), i);
                i
            }
        };
        &mut self.categories[i]
    }
}

impl Calibrator for Mondrian {
    fn threshold(&self) -> f64 {
        self.threshold_in(&[])
    }
    fn update(&mut self, score: f64) {
        self.update_in(score, &[])
    }
    fn start_test(&mut self) {
        self.testing = true;
        self.pooled.start_test();
        for c in &mut self.categories {
            c.cal.start_test();
        }
    }
    fn clone_box(&self) -> Box<dyn Calibrator> {
        Box::new(self.clone())
    }
    #[inline]
    fn threshold_in(&self, groups: &[u32]) -> f64 {
        match self.index.get(groups) {
            Some(&i) if self.categories[i].seen >= self.min_steps => {
                self.categories[i].cal.threshold()
            }
            _ => self.pooled.threshold(),
        }
    }
    #[inline]
    fn update_in(&mut self, score: f64, groups: &[u32]) {
        self.pooled.update(score);
        let c = self.category(groups);
        c.cal.update(score);
        c.seen += 1;
    }
    fn run_grouped(&mut self, scores: &[f64], groups: GroupStream, thresholds: &mut Vec<f64>) {
        cuqds_contract::run_grouped_by_step(self, scores, groups, thresholds)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn build(yaml: &str) -> Result<Box<dyn Calibrator>, Problems> {
        let ctx = BuildCtx::standalone("calibrator");
        let spec = PluginSpec {
            name: "mondrian".into(),
            params: serde_yaml::from_str(yaml).unwrap(),
        };
        CALIBRATORS.build(&spec, &ctx)
    }

    #[test]
    fn bad_parameters_name_the_key() {
        let e = build("{min_steps: 0}").err().unwrap().to_string();
        assert!(e.contains("calibrator.params.min_steps"), "{e}");
        let e = build("{calibrator: quantile_trackr}")
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("calibrator.params.calibrator.name"), "{e}");
        assert!(e.contains("did you mean `quantile_tracker`"), "{e}");
        let e = build("{calibrator: {name: aci, params: {gamma: -1}}}")
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("calibrator.params.calibrator.params.gamma"),
            "{e}"
        );
    }

    /// Each category's thresholds are those of its own copy of the inner rule on its
    /// own subsequence (once past `min_steps`); before that, the pooled rule's.
    #[test]
    fn each_category_runs_its_own_copy() {
        let inner = || {
            build_inner(
                &Value::String("quantile_tracker".into()),
                &BuildCtx::standalone("c"),
            )
            .unwrap()
        };
        let scores: Vec<f64> = (0..400).map(|t| ((t * 37) % 101) as f64 / 10.0).collect();
        let ids: Vec<u32> = (0..400).map(|t| (t % 3 == 0) as u32).collect();
        let mut m = Mondrian::new(inner(), 20);
        let mut q = Vec::new();
        m.run_grouped(&scores, GroupStream::new(&ids, 1), &mut q);
        let (mut pooled, mut own) = (inner(), [inner(), inner()]);
        let mut seen = [0u64; 2];
        for (t, &s) in scores.iter().enumerate() {
            let g = ids[t] as usize;
            let want = if seen[g] >= 20 {
                own[g].threshold()
            } else {
                pooled.threshold()
            };
            assert_eq!(q[t].to_bits(), want.to_bits(), "step {t}");
            pooled.update(s);
            own[g].update(s);
            seen[g] += 1;
        }
    }
}
