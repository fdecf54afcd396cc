//! Build script of cuqds-engine.
//!
//! * The workspace's link-time setup for libtorch (`../build.rs`, included as a module).
//! * The **code identity** of the checkpoint cache: every source file of the code that
//!   trains the weights (below) is embedded in the library as `(path, bytes)` pairs,
//!   `$OUT_DIR/code_sources.rs`; `train::code_identity` hashes them (SHA-256) when a
//!   training first asks. Any edit of one of these files — another activation, padding
//!   or loop that keeps the weights' names and shapes — changes the identity, and a
//!   cached checkpoint trained by other code is then retrained, not reused. Paths are
//!   relative to the workspace, so the identity is the same in every checkout of the
//!   same sources (it does not depend on the build directory or compiler flags).
#[path = "../build.rs"]
mod rpath;

use std::path::{Path, PathBuf};

/// What trains the weights, relative to the workspace root: the model and estimator
/// plugins (and the `torch_export` shim), the data sets they are trained on, the plugin
/// contracts (data, batches, the losses), the trainer and the fit stage, and the
/// locked dependency versions (tch and libtorch among them).
const CODE: &[&str] = &[
    "plugins/torch",
    "plugins/datasets",
    "contract/src",
    "contract/torch/src",
    "engine/src/train",
    "engine/src/fit.rs",
    "Cargo.lock",
];

fn collect(path: &Path, out: &mut Vec<PathBuf>) {
    if path.is_dir() {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(path)
            .map(|rd| rd.filter_map(|e| e.ok().map(|e| e.path())).collect())
            .unwrap_or_default();
        entries.sort();
        for e in entries {
            collect(&e, out);
        }
    } else if matches!(
        path.extension().and_then(|e| e.to_str()),
        Some("rs" | "cpp" | "lock")
    ) {
        out.push(path.to_path_buf());
    }
}

fn main() {
    rpath::main();
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it"));
    let root = manifest.parent().expect("engine/ is inside the workspace");
    let mut files = Vec::new();
    for rel in CODE {
        let p = root.join(rel);
        println!("cargo:rerun-if-changed={}", p.display());
        collect(&p, &mut files);
    }
    let mut src = String::from(
        "/// `(path relative to the workspace, contents)` of the code that trains the weights.\n\
         pub const CODE_SOURCES: &[(&str, &[u8])] = &[\n",
    );
    for f in &files {
        let rel = f.strip_prefix(root).unwrap_or(f);
        src.push_str(&format!(
            "    ({:?}, include_bytes!({:?})),\n",
            rel.to_string_lossy(),
            f.to_string_lossy()
        ));
    }
    src.push_str("];\n");
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets it"));
    std::fs::write(out.join("code_sources.rs"), src).expect("write code_sources.rs");
}
