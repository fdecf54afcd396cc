//! The interval-score skill of the `uq_quality` table: each cell against the cell of
//! the `constant` estimator at the same other axes (SPEC §7), with the paired
//! moving-block bootstrap of [`crate::metrics::uq::skill`].
//!
//! The skill compares two cells, so it is computed where every cell is at hand — when
//! the summaries and tables are written (`cuqds run`, `tables`, `merge`), not in the
//! record stage, which sees one training group at a time — and it is no metric of a
//! cell (not in `summary.json`). The bootstrap needs the per-step interval scores of
//! both cells: they are recomputed from the cells' `steps.parquet` (sigma, q and score
//! per step; sigma is the scalar the record stage used, so the means equal the cells'
//! `interval_score`). Without steps (`output.steps: false`) the skill comes from the two
//! cells' `interval_score` and has no interval.
use super::{read_f64_columns, OutputError};
use crate::config::Experiment;
use crate::metrics::names;
use crate::metrics::uq::{self, interval_score_step, skill_of_means, Skill};
use crate::pipeline::CellResult;
use crate::report::{plugin_name, SkillEntry, Skills};
use std::collections::HashMap;
use std::path::Path;

/// Per-step interval scores of a cell from its steps file; `None` when it has no
/// steps or was not calibrated (null sigma, q or score).
fn step_scores(dir: &Path, r: &CellResult) -> Result<Option<Vec<f64>>, OutputError> {
    let path = dir.join("cells").join(&r.cell.id).join("steps.parquet");
    if !path.exists() {
        return Ok(None);
    }
    let cols =
        read_f64_columns(&path, &["sigma", "q", "score"]).map_err(|e| OutputError::Format {
            path: path.clone(),
            message: e.to_string(),
        })?;
    let alpha = r.cell.config.alpha;
    Ok((0..cols[0].len())
        .map(|t| {
            Some(interval_score_step(
                alpha,
                cols[1][t]?,
                cols[0][t]?,
                cols[2][t]?,
            ))
        })
        .collect())
}

/// The reference of `r`: the cell whose estimator is `constant` (exactly that label
/// first, else the first `constant(...)`) and whose other axes equal `r`'s.
fn reference<'a>(r: &CellResult, results: &'a [CellResult]) -> Option<&'a CellResult> {
    let others = |c: &CellResult| -> Vec<(String, String)> {
        c.cell
            .axes
            .iter()
            .filter(|(a, _)| a != "estimator")
            .cloned()
            .collect()
    };
    let mine = others(r);
    let candidates: Vec<&CellResult> = results
        .iter()
        .filter(|c| {
            c.cell
                .axes
                .iter()
                .any(|(a, v)| a == "estimator" && plugin_name(v) == "constant")
                && others(c) == mine
        })
        .collect();
    let exact = candidates.iter().find(|c| {
        c.cell
            .axes
            .iter()
            .any(|(a, v)| a == "estimator" && v == "constant")
    });
    exact.or(candidates.first()).copied()
}

/// The skill of every cell that has a reference (see the module docs).
pub fn interval_score_skills(
    dir: &Path,
    exp: &Experiment,
    results: &[CellResult],
) -> Result<Skills, OutputError> {
    let mut out = Skills::new();
    if !exp.axes.iter().any(|a| a == "estimator") {
        return Ok(out);
    }
    let mut steps: HashMap<String, Option<Vec<f64>>> = HashMap::new();
    let mut scores_of = |r: &CellResult| -> Result<Option<Vec<f64>>, OutputError> {
        if !steps.contains_key(&r.cell.id) {
            steps.insert(r.cell.id.clone(), step_scores(dir, r)?);
        }
        Ok(steps[&r.cell.id].clone())
    };
    for r in results {
        let Some(c) = reference(r, results) else {
            continue;
        };
        if c.cell.id == r.cell.id {
            out.insert(r.cell.id.clone(), SkillEntry::Reference);
            continue;
        }
        let s = match (scores_of(r)?, scores_of(c)?) {
            (Some(a), Some(b)) => uq::skill(&a, &b, uq::BOOTSTRAP_SEED),
            // No steps: the point skill from the summaries, without an interval.
            _ => Skill {
                point: r
                    .metrics
                    .get(names::INTERVAL_SCORE)
                    .zip(c.metrics.get(names::INTERVAL_SCORE))
                    .and_then(|(a, b)| skill_of_means(a, b)),
                interval: None,
            },
        };
        out.insert(r.cell.id.clone(), SkillEntry::Skill(s));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::Metrics;
    use crate::output::{write_parquet, Column};
    use std::sync::Arc;

    fn result(exp: &Experiment, i: usize, is: f64) -> CellResult {
        CellResult {
            cell: exp.cells[i].clone(),
            metrics: Metrics(vec![(names::INTERVAL_SCORE.into(), Some(is))]),
            ns_per_step: None,
            info: Arc::new(Default::default()),
            strata: None,
            per_horizon: None,
        }
    }

    fn steps(dir: &Path, id: &str, sigma: f64, q: &[f64], score: &[f64]) {
        let f = |v: &[f64]| Column::F64(v.iter().map(|&x| Some(x)).collect());
        let cols = vec![
            ("sigma".to_string(), f(&vec![sigma; q.len()])),
            ("q".into(), f(q)),
            ("score".into(), f(score)),
        ];
        write_parquet(
            &dir.join("cells").join(id).join("steps.parquet"),
            cols,
            vec![],
        )
        .unwrap();
    }

    #[test]
    fn skills_pair_each_cell_with_constant_from_the_steps() {
        let exp = crate::config::parse(
            "model: {name: constant_velocity}\nalpha: 0.5\nmatrix:\n  estimator: [constant, direct]\n",
            "t",
            Path::new("."),
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let n = 64;
        // constant: sigma 1, q 2, always covered → IS_t = 4. direct: sigma 0.5, q 2,
        // covered → 2, except step 0 missed by 1: 2 + (2/0.5)·0.5·1 = 4.
        let mut score = vec![1.0; n];
        steps(dir.path(), &exp.cells[0].id, 1.0, &vec![2.0; n], &score);
        score[0] = 3.0;
        steps(dir.path(), &exp.cells[1].id, 0.5, &vec![2.0; n], &score);
        let results = [result(&exp, 0, 4.0), result(&exp, 1, 0.0)];
        let s = interval_score_skills(dir.path(), &exp, &results).unwrap();
        assert_eq!(s[&exp.cells[0].id], SkillEntry::Reference);
        let SkillEntry::Skill(k) = s[&exp.cells[1].id] else {
            panic!("a skill")
        };
        let want = 1.0 - (2.0 * (n - 1) as f64 + 4.0) / n as f64 / 4.0;
        assert!((k.point.unwrap() - want).abs() < 1e-12, "{k:?}");
        assert!(k
            .interval
            .is_some_and(|(lo, hi)| lo <= want && want <= hi && lo > 0.0));
        // Without steps: the point from the summaries' interval scores, no interval.
        std::fs::remove_file(
            dir.path()
                .join("cells")
                .join(&exp.cells[1].id)
                .join("steps.parquet"),
        )
        .unwrap();
        let results = [result(&exp, 0, 4.0), result(&exp, 1, 3.0)];
        let s = interval_score_skills(dir.path(), &exp, &results).unwrap();
        assert_eq!(
            s[&exp.cells[1].id],
            SkillEntry::Skill(Skill {
                point: Some(0.25),
                interval: None
            })
        );
    }
}
