//! # cuqds — the harness
//!
//! Composes the plugins of `cuqds-plugins` through the contract of `cuqds-contract`:
//! [`config`] reads and checks experiment files (SPEC §9), [`pipeline`] runs the
//! training, validation and online test stages (SPEC §3), [`train`] trains neural base
//! models with the joint loss, [`metrics`] computes SPEC §7,
//! and [`rundir`] / [`output`] / [`tables`] write SPEC §8's outputs.
pub mod calibrate;
pub mod check;
pub mod config;
pub mod metrics;
pub mod output;
pub mod pipeline;
pub mod plot;
pub mod progress;
pub mod report;
pub mod rundir;
pub mod slurm;
pub mod tables;
pub mod torch;
pub mod train;

pub use cuqds_contract as contract;
pub use cuqds_plugins as plugins;
