//! Plugin parameters and the name → builder registry.
//!
//! Every plugin is configured as `{ name, params }`. A plugin's parameters are a
//! plain serde struct with `#[serde(default, deny_unknown_fields)]` and a `Default`
//! impl; the default value, serialised, is what `cuqds plugins` prints, and its keys
//! are the known keys used to report *every* unknown key at once (serde alone stops at
//! the first). Range checks go through [`Checker`], which also collects all problems.
use crate::error::{Problem, Problems};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_yaml::Value;
use std::path::Path;

/// `{ name: <registry name>, params: {...} }` as written in YAML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PluginSpec {
    pub name: String,
    #[serde(default, skip_serializing_if = "Value::is_null")]
    pub params: Value,
}

impl PluginSpec {
    pub fn named(name: &str) -> Self {
        Self {
            name: name.to_string(),
            params: Value::Null,
        }
    }
}

/// What a builder knows besides its own parameters.
#[derive(Debug, Clone)]
pub struct BuildCtx<'a> {
    /// Key path of the parameters, e.g. `calibrator.params`; prefixes every problem.
    pub path: String,
    /// Target miscoverage of the run.
    pub alpha: f64,
    /// Run seed.
    pub seed: u64,
    /// Directory of the config file: relative paths in parameters resolve against it.
    pub base_dir: &'a Path,
}

impl BuildCtx<'static> {
    /// A context outside any config file (tools, tests, benches): `alpha` 0.1, seed 0,
    /// relative paths resolved against the working directory; `path` prefixes the
    /// problems. Override fields with struct update syntax.
    pub fn standalone(path: impl Into<String>) -> Self {
        BuildCtx {
            path: path.into(),
            alpha: 0.1,
            seed: 0,
            base_dir: Path::new("."),
        }
    }
}

impl BuildCtx<'_> {
    /// Parse this plugin's parameters (null or missing → all defaults).
    pub fn params<P: DeserializeOwned + Serialize + Default>(
        &self,
        raw: &Value,
    ) -> Result<P, Problems> {
        parse_params(raw, &self.path)
    }
    pub fn checker(&self) -> Checker {
        Checker {
            path: self.path.clone(),
            problems: Problems::default(),
        }
    }
    /// A path relative to the config file's directory (absolute paths stay as they are).
    pub fn resolve(&self, p: &str) -> std::path::PathBuf {
        let p = Path::new(p);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.base_dir.join(p)
        }
    }
}

/// Serialised defaults of a parameter struct (for `cuqds plugins` and key checks).
pub fn defaults<P: Serialize + Default>() -> Value {
    serde_yaml::to_value(P::default()).unwrap_or(Value::Null)
}

/// Parse `raw` into `P`, reporting all unknown keys (with the closest known one) and
/// the first type error with its full key path.
pub fn parse_params<P: DeserializeOwned + Serialize + Default>(
    raw: &Value,
    path: &str,
) -> Result<P, Problems> {
    let raw = match raw {
        Value::Null => return Ok(P::default()),
        Value::Mapping(m) => m,
        other => {
            return Err(Problems::one(
                path,
                format!("expected a mapping of parameters, found {}", kind_of(other)),
            ))
        }
    };
    let known: Vec<String> = match defaults::<P>() {
        Value::Mapping(m) => m
            .keys()
            .filter_map(|k| k.as_str().map(str::to_string))
            .collect(),
        _ => Vec::new(),
    };
    let mut problems = Problems::default();
    for key in raw.keys() {
        let Some(key) = key.as_str() else {
            problems.push(
                path,
                format!("parameter names must be strings, found {}", kind_of(key)),
            );
            continue;
        };
        if !known.iter().any(|k| k == key) {
            problems.0.push(unknown_name(
                &join(path, key),
                "parameter",
                key,
                known.iter().map(String::as_str),
            ));
        }
    }
    if !problems.is_empty() {
        return Err(problems);
    }
    from_value(Value::Mapping(raw.clone()), path).map_err(|p| Problems(vec![p]))
}

/// Deserialize `value` (found at key path `path`) as `T`. The first error becomes one
/// [`Problem`] at the full key path serde reached, with serde's message made friendly
/// (see [`friendly_serde_message`]). Every YAML section and plugin spec of a config, and
/// every plugin's parameters, are read through here so that they report alike.
pub fn from_value<T: DeserializeOwned>(value: Value, path: &str) -> Result<T, Problem> {
    serde_path_to_error::deserialize::<_, T>(value).map_err(|e| {
        let inner = e.path().to_string();
        let at = if inner == "." {
            path.to_string()
        } else {
            join(path, &inner)
        };
        Problem::new(at, friendly_serde_message(&e.inner().to_string()))
    })
}

/// Accumulates range problems of one plugin's parameters.
#[derive(Debug)]
pub struct Checker {
    path: String,
    problems: Problems,
}

impl Checker {
    pub fn fail(&mut self, key: &str, message: impl Into<String>) {
        self.problems.push(join(&self.path, key), message);
    }
    /// Require `ok`, else record "expected {what}, got {value}".
    pub fn require(&mut self, key: &str, ok: bool, what: &str, value: impl std::fmt::Display) {
        if !ok {
            self.fail(key, format!("expected {what}, got {value}"));
        }
    }
    pub fn positive(&mut self, key: &str, v: f64) {
        self.require(key, v.is_finite() && v > 0.0, "a finite number > 0", v);
    }
    pub fn non_negative(&mut self, key: &str, v: f64) {
        self.require(key, v.is_finite() && v >= 0.0, "a finite number >= 0", v);
    }
    /// Closed interval [lo, hi].
    pub fn within(&mut self, key: &str, v: f64, lo: f64, hi: f64) {
        self.require(
            key,
            v >= lo && v <= hi,
            &format!("a number in [{lo}, {hi}]"),
            v,
        );
    }
    /// Open interval (lo, hi).
    pub fn between(&mut self, key: &str, v: f64, lo: f64, hi: f64) {
        self.require(
            key,
            v > lo && v < hi,
            &format!("a number in ({lo}, {hi})"),
            v,
        );
    }
    pub fn at_least(&mut self, key: &str, v: usize, lo: usize) {
        self.require(key, v >= lo, &format!("an integer >= {lo}"), v);
    }
    pub fn finish(self) -> Result<(), Problems> {
        self.problems.into_result(())
    }
}

/// "unknown {what} `x`; known: a, b, c (did you mean `b`?)"
pub fn unknown_name<'a>(
    path: &str,
    what: &str,
    name: &str,
    known: impl Iterator<Item = &'a str> + Clone,
) -> Problem {
    let list: Vec<&str> = known.clone().collect();
    let mut msg = format!("unknown {what} `{name}`; known: {}", list.join(", "));
    if let Some(best) = closest(name, known) {
        msg.push_str(&format!(" (did you mean `{best}`?)"));
    }
    Problem::new(path, msg)
}

/// The closest candidate by normalised Damerau–Levenshtein similarity, if any is close.
pub fn closest<'a>(name: &str, candidates: impl Iterator<Item = &'a str>) -> Option<&'a str> {
    candidates
        .map(|c| (strsim::normalized_damerau_levenshtein(name, c), c))
        .filter(|(s, _)| *s >= 0.5)
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, c)| c)
}

/// A human word for the YAML type of `v`.
pub fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Sequence(_) => "a list",
        Value::Mapping(_) => "a mapping",
        Value::Tagged(_) => "a tagged value",
    }
}

pub fn join(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_string()
    } else {
        format!("{path}.{key}")
    }
}

/// serde's messages say "invalid type: string \"x\", expected f64"; keep them, but
/// drop serde_yaml's location suffix (it refers to a re-serialised value, not the
/// file), add the closest known field to "unknown field `x`, expected ...", and say
/// "expected one of a, b, found x" for an unknown enum value (serde's "unknown variant"
/// speaks of Rust, not of the YAML the user wrote).
pub fn friendly_serde_message(msg: &str) -> String {
    let msg = msg.split(" at line ").next().unwrap_or(msg);
    if let Some((field, known)) = unknown_and_expected(msg, "field") {
        if let Some(best) = closest(field, known.iter().copied()) {
            return format!("{msg} (did you mean `{best}`?)");
        }
    } else if let Some((value, known)) = unknown_and_expected(msg, "variant") {
        return format!("expected one of {}, found {value}", known.join(", "));
    }
    msg.to_string()
}

/// The name and the expected names of serde's "unknown {what} `x`, expected `a` or `b`"
/// (or "expected one of `a`, `b`, `c`", or "expected `a`"). The name is everything up to
/// the last "`, expected ", so a value that itself holds a backtick stays whole.
fn unknown_and_expected<'m>(msg: &'m str, what: &str) -> Option<(&'m str, Vec<&'m str>)> {
    let rest = msg.strip_prefix(&format!("unknown {what} `"))?;
    let (name, tail) = rest.rsplit_once("`, expected ")?;
    // tail: "`a` or `b`" / "one of `a`, `b`, `c`": every odd piece is a name.
    let known = tail.split('`').skip(1).step_by(2).collect();
    Some((name, known))
}

/// How to build one plugin: a one-line summary, its defaults, and the builder.
pub struct Plugin<T: ?Sized + 'static> {
    pub summary: &'static str,
    pub defaults: fn() -> Value,
    pub build: fn(&Value, &BuildCtx) -> Result<Box<T>, Problems>,
}

/// A plugin under its YAML name (the name of its file).
pub struct Registered<T: ?Sized + 'static> {
    pub name: &'static str,
    pub plugin: Plugin<T>,
}

/// All plugins of one family.
pub struct Registry<T: ?Sized + 'static> {
    /// `dataset`, `model`, `estimator`, `calibrator` or `score`.
    pub family: &'static str,
    pub entries: &'static [Registered<T>],
}

impl<T: ?Sized + 'static> Registry<T> {
    pub fn names(&self) -> impl Iterator<Item = &'static str> + Clone + '_ {
        self.entries.iter().map(|e| e.name)
    }
    pub fn get(&self, name: &str) -> Option<&Plugin<T>> {
        self.entries
            .iter()
            .find(|e| e.name == name)
            .map(|e| &e.plugin)
    }
    /// Build the plugin of `spec`; `ctx.path` is the key path of the plugin
    /// (e.g. `calibrator`), its parameters live under `<path>.params`.
    pub fn build(&self, spec: &PluginSpec, ctx: &BuildCtx) -> Result<Box<T>, Problems> {
        let Some(plugin) = self.get(&spec.name) else {
            return Err(Problems(vec![unknown_name(
                &join(&ctx.path, "name"),
                self.family,
                &spec.name,
                self.names(),
            )]));
        };
        let ctx = BuildCtx {
            path: join(&ctx.path, "params"),
            ..ctx.clone()
        };
        (plugin.build)(&spec.params, &ctx)
    }
}

/// The YAML name of a plugin module: its identifier without a raw-identifier prefix
/// (`r#box` is the module of `box`, a reserved word in Rust).
pub const fn yaml_name(ident: &'static str) -> &'static str {
    let b = ident.as_bytes();
    if b.len() > 2 && b[0] == b'r' && b[1] == b'#' {
        ident.split_at(2).1
    } else {
        ident
    }
}

/// Declare a family's plugin modules and its registry in one place: each plugin is a
/// file `<name>.rs` exporting `pub const PLUGIN: Plugin<dyn Trait>`, and one line here.
///
/// ```ignore
/// cuqds_contract::registry!(pub static CALIBRATORS: "calibrator", dyn Calibrator = [
///     none,
///     p_control,
/// ]);
/// ```
#[macro_export]
macro_rules! registry {
    ($vis:vis static $reg:ident : $family:literal, $tr:ty = [ $($m:ident),* $(,)? ]) => {
        $( pub mod $m; )*
        $vis static $reg: $crate::Registry<$tr> = $crate::Registry {
            family: $family,
            entries: &[ $( $crate::Registered {
                name: $crate::params::yaml_name(stringify!($m)),
                plugin: $m::PLUGIN,
            } ),* ],
        };
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Serialize, Deserialize, PartialEq)]
    #[serde(default, deny_unknown_fields)]
    struct P {
        beta: f64,
        window: usize,
    }
    impl Default for P {
        fn default() -> Self {
            P {
                beta: 0.01,
                window: 100,
            }
        }
    }

    fn parse(yaml: &str) -> Result<P, Problems> {
        parse_params(&serde_yaml::from_str(yaml).unwrap(), "calibrator.params")
    }

    #[test]
    fn missing_params_are_defaults() {
        assert_eq!(parse("null").unwrap(), P::default());
        assert_eq!(
            parse("{beta: 0.5}").unwrap(),
            P {
                beta: 0.5,
                window: 100
            }
        );
    }

    #[test]
    fn every_unknown_key_is_reported_with_suggestion() {
        let err = parse("{betta: 1, windw: 3, zzz: 1}").unwrap_err();
        assert_eq!(err.0.len(), 3);
        assert_eq!(err.0[0].path, "calibrator.params.betta");
        assert!(
            err.0[0].message.contains("did you mean `beta`"),
            "{}",
            err.0[0].message
        );
        assert!(!err.0[2].message.contains("did you mean"));
    }

    #[derive(Debug, Serialize, Deserialize, PartialEq)]
    #[serde(rename_all = "snake_case")]
    enum Shape {
        Round,
        Square,
        Flat,
    }

    #[test]
    fn unknown_enum_values_list_the_choices() {
        let err = from_value::<Shape>(Value::String("oval".into()), "model.params.shape");
        let p = err.unwrap_err();
        assert_eq!(p.path, "model.params.shape");
        assert_eq!(p.message, "expected one of round, square, flat, found oval");
        // A value holding the separator serde uses stays whole.
        let odd = from_value::<Shape>(Value::String("a`, expected `b".into()), "s").unwrap_err();
        assert_eq!(
            odd.message,
            "expected one of round, square, flat, found a`, expected `b"
        );
    }

    #[test]
    fn unknown_fields_of_nested_structs_get_a_suggestion() {
        let p = from_value::<P>(serde_yaml::from_str("{windoww: 1}").unwrap(), "c").unwrap_err();
        assert_eq!(p.path, "c.windoww");
        assert!(
            p.message.starts_with("unknown field `windoww`")
                && p.message.ends_with("(did you mean `window`?)"),
            "{}",
            p.message
        );
    }

    #[test]
    fn type_errors_name_the_key() {
        let err = parse("{window: abc}").unwrap_err();
        assert_eq!(err.0[0].path, "calibrator.params.window");
        assert!(
            err.0[0].message.contains("invalid type"),
            "{}",
            err.0[0].message
        );
    }
}
