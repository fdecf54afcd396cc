//! # cuqds-plugins
//!
//! The built-in plugins that need no libtorch — datasets, scores, regions and
//! calibrators — one file per plugin, grouped by family (base models and estimators are
//! in `cuqds-plugins-torch`, `plugins/torch/`). Each family's `mod.rs` holds its
//! registry: a new plugin is a file `<name>.rs` that exports `pub const PLUGIN` plus one
//! line in that list. Names in YAML are file names.
pub mod calibrators;
pub mod datasets;
pub mod regions;
pub mod scores;

pub use calibrators::CALIBRATORS;
pub use datasets::DATASETS;
pub use regions::REGIONS;
pub use scores::SCORES;
