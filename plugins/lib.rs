//! # cuqds-plugins
//!
//! The built-in plugins, one file per plugin, grouped by family. Each family's
//! `mod.rs` holds its registry: a new plugin is a file `<name>.rs` that exports
//! `pub const PLUGIN` plus one line in that list. Names in YAML are file names.
pub mod calibrators;
pub mod datasets;
pub mod estimators;
pub mod models;
pub mod scores;

pub use calibrators::CALIBRATORS;
pub use datasets::DATASETS;
pub use estimators::ESTIMATORS;
pub use models::MODELS;
pub use scores::SCORES;
