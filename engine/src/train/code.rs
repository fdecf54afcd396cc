//! The code identity of the checkpoint cache: SHA-256 of the sources of the code that
//! trains the weights, embedded at build time (see `engine/build.rs` for the list:
//! model and estimator plugins, data sets, contracts, the trainer, `Cargo.lock`).
//!
//! Why sources and not the engine binary: the identity of a checkout is the same on
//! every machine and build (a binary's bytes change with the compiler, flags and
//! paths, and any unrelated edit would retrain every model), while every edit that can
//! change trained weights — including one that keeps the weights' names and shapes —
//! changes it. What it does not see: edits outside those files (the harness in `src/`
//! reads the data through the data-set plugins, which it does see).
use sha2::{Digest, Sha256};
use std::sync::OnceLock;

include!(concat!(env!("OUT_DIR"), "/code_sources.rs"));

/// Hex SHA-256 over every embedded source: its path, a NUL, its length (8 bytes, little
/// endian) and its bytes, in path order. Computed once per process.
pub fn code_identity() -> &'static str {
    static ID: OnceLock<String> = OnceLock::new();
    ID.get_or_init(|| {
        let mut h = Sha256::new();
        for (path, bytes) in CODE_SOURCES {
            h.update(path.as_bytes());
            h.update([0u8]);
            h.update((bytes.len() as u64).to_le_bytes());
            h.update(bytes);
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    })
}

/// How many files the identity covers (for `cuqds info` and tests).
pub fn code_files() -> usize {
    CODE_SOURCES.len()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_identity_covers_the_model_plugins_and_the_trainer() {
        let paths: Vec<&str> = CODE_SOURCES.iter().map(|(p, _)| *p).collect();
        for want in [
            "plugins/torch/models/mlp.rs",
            "plugins/torch/models/network.rs",
            "engine/src/train/mod.rs",
            "contract/torch/src/train.rs",
        ] {
            assert!(paths.contains(&want), "{want} missing from {paths:?}");
        }
        let id = code_identity();
        assert_eq!(id.len(), 64);
        assert_eq!(id, code_identity());
    }
}
