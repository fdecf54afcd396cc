//! The `cuqds` crate's integration tests, in one test binary.
//!
//! One binary rather than one per file: the test build links once instead of six
//! times, and libtest schedules every test of these modules on its threads at once,
//! so the long ones overlap instead of running one binary after the other: the
//! AOTInductor export that `torch_export` needs (one core for about 25 s, started by
//! `background`) runs beside `faults` and the rest (issue 20, item 6; docs/build.md).
//! Run one topic with its module path, e.g.
//! `cargo test --release --test integration -- faults::`.
//!
//! * [`background`]: starts the slow shared fixtures early (first in libtest's order).
//! * [`calibration_properties`]: property tests of the calibrators on generated streams.
//! * [`datasets`]: the dataset loaders on the shipped samples and the dataset suite.
//! * [`faults`]: crashes and signals at every write boundary of a run.
//! * [`fuzz`]: no panics on any input to any parser of user files.
//! * [`harness`]: configuration errors and the CLI end to end.
//! * [`torch_export`]: the `torch_export` model plugin against the virtualenv's PyTorch.
mod common;

mod background;
mod calibration_properties;
mod datasets;
mod faults;
mod fuzz;
mod harness;
mod torch_export;
