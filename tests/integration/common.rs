//! Helpers more than one module of the integration tests needs.
use std::path::{Path, PathBuf};

/// The repository's root (configs, scripts, the virtualenv).
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The shipped real-data samples: `$CUQDS_DATA`, or `../shared/data` beside the
/// repository (read from there, never copied into it).
pub fn data_root() -> PathBuf {
    std::env::var_os("CUQDS_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
}

/// The bytes of a run directory's `summary.json` (a run's reproducible record: two runs
/// that must agree compare these).
pub fn summary(run_dir: &Path) -> Vec<u8> {
    let p = run_dir.join("summary.json");
    std::fs::read(&p).unwrap_or_else(|e| panic!("cannot read {}: {e}", p.display()))
}
