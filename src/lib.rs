//! # cuqds — the harness
//!
//! Composes the plugins of `cuqds-plugins` through the contract of `cuqds-contract`,
//! without linking libtorch (the trainer, the model and estimator registries and the
//! fit stage are in `cuqds-engine`, reached through [`pipeline::Backend`]).
//!
//! The modules are layers; each imports only from the layers below it (checked by the
//! `layers` test below):
//!
//! | layer | modules | what |
//! |---|---|---|
//! | 0 | [`error`], [`metrics`], [`progress`] | the one error type with its exit codes; SPEC §7; progress on stderr |
//! | 1 | [`config`] | reads and checks experiment files (SPEC §9) into an [`config::Experiment`], with the table requests |
//! | 2 | [`pipeline`] | runs the cells in stages — load, fit, infer, calibrate, record (SPEC §3) |
//! | 3 | [`report`] | evaluates and renders tables (Markdown, CSV, LaTeX) from results or summary rows |
//! | 4 | [`output`] | SPEC §8's run directory: typed records, the one [`output::RunWriter`], the readers of every table file ([`output::tabular`]) |
//! | 5 | [`verbs`] | the library side of `calibrate`, `evaluate`, `check`, `merge`, `slurm`, `plot` |
//! | 6 | [`cli`] | argument parsing and the verbs' entry points |
pub mod cli;
pub mod config;
pub mod error;
pub mod metrics;
pub mod output;
pub mod pipeline;
pub mod progress;
pub mod report;
pub mod verbs;

pub use cuqds_contract as contract;
pub use cuqds_plugins as plugins;
pub use error::{Error, Result};

#[cfg(test)]
mod layers;
