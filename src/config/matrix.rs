//! The `matrix:` section: its axes and `exclude` / `include` rules (matrix parse), and
//! the cell documents they make from the rest of the file (expand).
//!
//! An axis is a dotted key path (`calibrator`, `train.lr`) with a list of values; the
//! cells are the cartesian product of the axes (last axis fastest) minus the cells an
//! `exclude` rule matches, then one cell per `include` rule. Each cell remembers where
//! each of its values came from, so that a problem found when the cell is checked
//! points at the matrix entry that set it (`matrix.calibrator[1].name`).
use super::TOP_KEYS;
use cuqds_contract::params::{join, kind_of, unknown_name};
use cuqds_contract::{Problem, Problems};
use serde_yaml::{Mapping, Value};

/// (axis index, value) pairs that a rule matches or sets.
type Rule = Vec<(usize, Value)>;

/// The parsed `matrix:` section.
#[derive(Debug, Default)]
pub(super) struct Matrix {
    /// Axis names (dotted key paths) in file order.
    pub axes: Vec<String>,
    /// The values of each axis.
    values: Vec<Vec<Value>>,
    exclude: Vec<Rule>,
    include: Vec<Rule>,
}

/// One cell before it is checked: the file with the cell's axis values set.
#[derive(Debug)]
pub(super) struct CellDoc {
    pub doc: Mapping,
    /// (axis, value) labels in axis order; `default` or the file's value for an axis an
    /// `include` rule leaves out.
    pub labels: Vec<(String, String)>,
    /// The value per axis (`None`: not set by this cell).
    vals: Vec<Option<Value>>,
    /// Where each value came from: `matrix.<axis>[i]` or `matrix.include[r].<axis>`.
    origin: Vec<String>,
}

impl Matrix {
    /// Read `root["matrix"]`, recording problems (a section that is not a mapping,
    /// unknown axes, empty axes, bad rules).
    pub fn parse(root: &Mapping, problems: &mut Problems) -> Matrix {
        let mut matrix = match root.get("matrix") {
            None | Some(Value::Null) => Mapping::new(),
            Some(Value::Mapping(m)) => m.clone(),
            Some(other) => {
                problems.push(
                    "matrix",
                    format!(
                        "expected a mapping of axis → list of values, found {}",
                        kind_of(other)
                    ),
                );
                Mapping::new()
            }
        };
        let exclude = matrix.remove("exclude");
        let include = matrix.remove("include");
        let (axes, values) = matrix_axes(&matrix, problems);
        let exclude = rules(exclude.as_ref(), "exclude", &axes, problems);
        let include = rules(include.as_ref(), "include", &axes, problems);
        excludes_match(&exclude, &axes, &values, problems);
        Matrix {
            axes,
            values,
            exclude,
            include,
        }
    }

    /// Every cell's document: `base` (the file without `matrix`, `name`, `tables`) with
    /// the cell's values set. A value that cannot be set is recorded as a problem at
    /// its origin; the cell is still returned so that its other problems show too.
    pub fn expand(&self, base: &Mapping, problems: &mut Problems) -> Vec<CellDoc> {
        let mut cells = Vec::new();
        for (vals, origin) in self.assignments() {
            let mut doc = base.clone();
            let mut labels = Vec::new();
            for (a, (axis, value)) in self.axes.iter().zip(&vals).enumerate() {
                let label = match value {
                    Some(value) => {
                        if let Err(p) = set_path(&mut doc, axis, value.clone()) {
                            problems.push(origin[a].clone(), p);
                        }
                        show(value)
                    }
                    None => get_path(base, axis)
                        .map(show)
                        .unwrap_or_else(|| "default".into()),
                };
                labels.push((axis.clone(), label));
            }
            cells.push(CellDoc {
                doc,
                labels,
                vals,
                origin,
            });
        }
        cells
    }

    /// Every cell as (value per axis, where each value came from).
    fn assignments(&self) -> Vec<(Vec<Option<Value>>, Vec<String>)> {
        let mut out = Vec::new();
        for combo in cartesian(&self.values.iter().map(Vec::len).collect::<Vec<_>>()) {
            let vals: Vec<Option<Value>> = combo
                .iter()
                .enumerate()
                .map(|(a, &c)| Some(self.values[a][c].clone()))
                .collect();
            let excluded = self.exclude.iter().any(|rule| {
                rule.iter().all(|(a, v)| {
                    vals[*a]
                        .as_ref()
                        .is_some_and(|x| x == v || show(x) == show(v))
                })
            });
            if !excluded {
                let origin = combo
                    .iter()
                    .enumerate()
                    .map(|(a, c)| format!("matrix.{}[{c}]", self.axes[a]))
                    .collect();
                out.push((vals, origin));
            }
        }
        for (r, rule) in self.include.iter().enumerate() {
            let mut vals = vec![None; self.axes.len()];
            for (a, v) in rule {
                vals[*a] = Some(v.clone());
            }
            let origin = self
                .axes
                .iter()
                .map(|a| format!("matrix.include[{r}].{a}"))
                .collect();
            out.push((vals, origin));
        }
        out
    }
}

impl CellDoc {
    /// A problem inside an axis' value points at the matrix entry that set it.
    pub fn relocate(&self, p: Problem, axes: &[String]) -> Problem {
        for (a, axis) in axes.iter().enumerate() {
            if self.vals[a].is_some()
                && (p.path == *axis || p.path.starts_with(&format!("{axis}.")))
            {
                return Problem::new(
                    format!("{}{}", self.origin[a], &p.path[axis.len()..]),
                    p.message,
                );
            }
        }
        p
    }
}

/// Every value of an `exclude` rule is a value of its axis: a rule that matches no cell
/// (a misspelt value) is a problem naming the rule and listing the axis' values.
fn excludes_match(rules: &[Rule], axes: &[String], values: &[Vec<Value>], problems: &mut Problems) {
    for (i, rule) in rules.iter().enumerate() {
        for (a, v) in rule {
            let Some(vals) = values.get(*a) else { continue };
            if !vals.iter().any(|x| x == v || show(x) == show(v)) {
                let shown: Vec<String> = vals.iter().map(show).collect();
                problems.push(
                    format!("matrix.exclude[{i}].{}", axes[*a]),
                    format!(
                        "`{}` is not a value of axis `{}`, so the rule excludes nothing; values: {}",
                        show(v),
                        axes[*a],
                        shown.join(", ")
                    ),
                );
            }
        }
    }
}

/// `exclude` / `include` rules: a list of mappings from axis name to value.
fn rules(v: Option<&Value>, key: &str, axes: &[String], problems: &mut Problems) -> Vec<Rule> {
    let path = join("matrix", key);
    let list = match v {
        None | Some(Value::Null) => return Vec::new(),
        Some(Value::Sequence(s)) => s,
        Some(other) => {
            problems.push(
                path,
                format!(
                    "expected a list of mappings from axis to value, found {}",
                    kind_of(other)
                ),
            );
            return Vec::new();
        }
    };
    let mut out = Vec::new();
    for (i, rule) in list.iter().enumerate() {
        let Value::Mapping(m) = rule else {
            problems.push(
                format!("{path}[{i}]"),
                format!(
                    "expected a mapping from axis to value, found {}",
                    kind_of(rule)
                ),
            );
            continue;
        };
        let mut r = Vec::new();
        for (k, v) in m {
            let name = k.as_str().unwrap_or_default();
            match axes.iter().position(|a| a == name) {
                Some(a) => r.push((a, v.clone())),
                None => problems.0.push(unknown_name(
                    &format!("{path}[{i}].{name}"),
                    "matrix axis",
                    name,
                    axes.iter().map(String::as_str),
                )),
            }
        }
        if r.is_empty() {
            problems.push(format!("{path}[{i}]"), "a rule must name at least one axis");
        }
        out.push(r);
    }
    out
}

fn matrix_axes(m: &Mapping, problems: &mut Problems) -> (Vec<String>, Vec<Vec<Value>>) {
    let (mut axes, mut values) = (Vec::new(), Vec::new());
    for (k, v) in m {
        let Some(axis) = k.as_str() else {
            problems.push(
                "matrix",
                format!("axis names must be strings, found {}", kind_of(k)),
            );
            continue;
        };
        let path = join("matrix", axis);
        let root = axis.split('.').next().unwrap_or_default();
        if !TOP_KEYS.contains(&root) || root == "matrix" || root == "name" {
            let known = TOP_KEYS
                .iter()
                .copied()
                .filter(|k| !matches!(*k, "matrix" | "name"));
            problems
                .0
                .push(unknown_name(&path, "matrix axis", root, known));
            continue;
        }
        match v {
            Value::Sequence(s) if s.is_empty() => {
                problems.push(path, "an axis must list at least one value")
            }
            Value::Sequence(s) => {
                axes.push(axis.to_string());
                values.push(s.clone());
            }
            other => problems.push(
                path,
                format!("expected a list of values, found {}", kind_of(other)),
            ),
        }
    }
    (axes, values)
}

/// All index combinations, last axis fastest; one empty combination for no axes.
fn cartesian(sizes: &[usize]) -> Vec<Vec<usize>> {
    let mut out = vec![Vec::new()];
    for &n in sizes {
        out = out
            .into_iter()
            .flat_map(|c| {
                (0..n).map(move |i| {
                    let mut c = c.clone();
                    c.push(i);
                    c
                })
            })
            .collect();
    }
    out
}

/// The value at a dotted key path, if present.
fn get_path<'a>(doc: &'a Mapping, path: &str) -> Option<&'a Value> {
    let mut parts = path.split('.');
    let mut cur = doc.get(parts.next()?)?;
    for part in parts {
        cur = cur.as_mapping()?.get(part)?;
    }
    Some(cur)
}

/// Set a dotted key path in a YAML mapping, creating intermediate mappings.
fn set_path(doc: &mut Mapping, path: &str, value: Value) -> Result<(), String> {
    let parts: Vec<&str> = path.split('.').collect();
    let mut cur = doc;
    for (i, part) in parts.iter().enumerate() {
        let key = Value::String(part.to_string());
        if i + 1 == parts.len() {
            cur.insert(key, value);
            return Ok(());
        }
        let entry = cur
            .entry(key)
            .or_insert_with(|| Value::Mapping(Mapping::new()));
        if entry.is_null() {
            *entry = Value::Mapping(Mapping::new());
        }
        cur = match entry {
            Value::Mapping(m) => m,
            other => {
                return Err(format!(
                    "`{}` is {}, not a mapping",
                    parts[..=i].join("."),
                    kind_of(other)
                ))
            }
        };
    }
    Ok(())
}

/// A short one-line rendering of a YAML value (axis labels, messages).
pub fn show(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        Value::Number(n) => n.to_string(),
        Value::Bool(b) => b.to_string(),
        Value::Null => "null".into(),
        Value::Mapping(m) if m.get("name").is_some() && m.len() <= 2 => {
            let name = show(&m["name"]);
            match m.get("params") {
                Some(Value::Mapping(p)) if !p.is_empty() => {
                    let ps: Vec<String> = p
                        .iter()
                        .map(|(k, v)| format!("{}={}", show(k), show(v)))
                        .collect();
                    format!("{name}({})", ps.join(","))
                }
                _ => name,
            }
        }
        other => serde_json::to_string(other).unwrap_or_default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cartesian_sizes() {
        assert_eq!(cartesian(&[]).len(), 1);
        assert_eq!(cartesian(&[2, 3]).len(), 6);
        assert_eq!(cartesian(&[2, 0]).len(), 0);
        assert_eq!(cartesian(&[2, 2])[1], [0, 1], "last axis fastest");
    }
}
