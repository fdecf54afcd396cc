//! The layer rule of the crate (see the table in `lib.rs`): a module may use the
//! modules of lower layers and itself, never a module of its own or a higher layer.
//! The test reads every source file under `src/` and resolves each `crate::…` and
//! `super::…` path in code (comments are skipped) to the top-level module it names.

/// (module, layer), bottom first. A new top-level module must be added here.
pub const LAYERS: &[(&str, u8)] = &[
    ("error", 0),
    ("metrics", 0),
    ("progress", 0),
    ("config", 1),
    ("pipeline", 2),
    ("report", 3),
    ("output", 4),
    ("verbs", 5),
    ("cli", 6),
];

/// Crate-root items that are not modules of the harness: re-exports of other crates,
/// and the error type's re-export (which belongs to `error`). A glob (`super::*`, in a
/// file's inline test module) names no module.
fn top_module(name: &str) -> Option<&str> {
    match name {
        "" | "contract" | "plugins" => None,
        "Error" | "Result" => Some("error"),
        n => Some(n),
    }
}

/// The module path of a source file relative to `src/`: `output/writer.rs` →
/// `[output, writer]`, `output/mod.rs` → `[output]`.
fn module_path(rel: &str) -> Vec<String> {
    let mut parts: Vec<String> = rel
        .trim_end_matches(".rs")
        .split('/')
        .map(str::to_string)
        .collect();
    if parts.last().is_some_and(|p| p == "mod") {
        parts.pop();
    }
    parts
}

/// Every top-level module that the code of `text` refers to (file at `module`).
pub fn references(module: &[String], text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let code = line.split("//").next().unwrap_or("");
        for (start, _) in code.match_indices("crate::") {
            // `cuqds_contract::` and the like are other crates, not `crate::`.
            let before = code[..start].chars().last();
            if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
                continue;
            }
            let rest = &code[start + "crate::".len()..];
            let name: String = rest
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            if let Some(m) = top_module(&name) {
                out.push((n + 1, m.to_string()));
            }
        }
        for (start, _) in code.match_indices("super::") {
            let before = code[..start].chars().last();
            if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':') {
                continue;
            }
            let mut rest = &code[start..];
            let mut ups = 0;
            while let Some(r) = rest.strip_prefix("super::") {
                ups += 1;
                rest = r;
            }
            // Only a path that climbs out of the file's top-level module names another.
            if ups >= module.len() {
                let name: String = rest
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect();
                if let Some(m) = top_module(&name) {
                    out.push((n + 1, m.to_string()));
                }
            }
        }
    }
    out
}

/// Every violation of the layer rule in the sources under `src` (`file:line: …`).
pub fn violations(src: &std::path::Path) -> Vec<String> {
    let layer = |m: &str| LAYERS.iter().find(|(n, _)| *n == m).map(|(_, l)| *l);
    let mut out = Vec::new();
    let mut stack = vec![src.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).expect("src is readable") {
            let path = entry.expect("entry").path();
            if path.is_dir() {
                stack.push(path);
                continue;
            }
            let rel = path.strip_prefix(src).expect("under src").to_string_lossy();
            let rel = rel.replace('\\', "/");
            // lib.rs, main.rs and this file sit above every layer.
            if !rel.ends_with(".rs") || matches!(rel.as_str(), "lib.rs" | "main.rs" | "layers.rs") {
                continue;
            }
            let module = module_path(&rel);
            let Some(me) = layer(&module[0]) else {
                out.push(format!("{rel}: module `{}` is not in LAYERS", module[0]));
                continue;
            };
            let text = std::fs::read_to_string(&path).expect("source is readable");
            for (line, target) in references(&module, &text) {
                match layer(&target) {
                    _ if target == module[0] => {}
                    Some(t) if t < me => {}
                    Some(t) => out.push(format!(
                        "{rel}:{line}: `{}` (layer {me}) uses `{target}` (layer {t}); \
                         a module may use only lower layers",
                        module[0]
                    )),
                    None => out.push(format!("{rel}:{line}: `{target}` is not in LAYERS")),
                }
            }
        }
    }
    out.sort();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_module_imports_only_lower_layers() {
        let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        let v = violations(&src);
        assert!(
            v.is_empty(),
            "upward or sideways imports:\n{}",
            v.join("\n")
        );
    }

    #[test]
    fn references_resolve_crate_and_super_paths() {
        let m = module_path("output/writer.rs");
        let text = "use crate::config::Experiment;\nuse super::records;\n\
                    // crate::cli in a comment\nuse cuqds_contract::Score;\n\
                    fn f() -> crate::Result<()> { super::super::verbs::x() }";
        let refs: Vec<String> = references(&m, text).into_iter().map(|r| r.1).collect();
        assert_eq!(refs, ["config", "error", "verbs"]);
        // An upward import is reported with its place.
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("config")).unwrap();
        std::fs::write(dir.path().join("config/mod.rs"), "use crate::output::x;\n").unwrap();
        let v = violations(dir.path());
        assert_eq!(v.len(), 1);
        assert!(v[0].starts_with("config/mod.rs:1: `config` (layer 1) uses `output` (layer 4)"));
    }
}
