//! The library side of the CLI verbs other than `run`, one module each, named like the
//! verb: [`calibrate`], [`evaluate`], [`check`], [`merge`], [`slurm`], [`plot`].
//! `cli` parses the arguments and calls these; `run` itself is the pipeline.
//!
//! Layer: above `output` (they read and write run directories through it).
pub mod calibrate;
pub mod check;
pub mod evaluate;
pub mod merge;
pub mod plot;
pub mod slurm;
