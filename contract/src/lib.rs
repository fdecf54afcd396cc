//! # cuqds-contract
//!
//! The plugin contract of cuqds, kept apart from the plugin implementations
//! (`cuqds-plugins`) and from the harness that composes them (`cuqds`):
//!
//! * [`data`]: samples, predictions and uncertainty scales (SPEC §2);
//! * [`traits`]: the plugin families — [`Dataset`], [`BaseModel`], [`Estimator`],
//!   [`Score`], [`Calibrator`] (SPEC §3–§6);
//! * [`region`]: the [`Region`] family (SPEC §4, the successor of [`Score`]) and the
//!   sample and stream views it reads;
//! * [`params`]: `{name, params}` specs, parameter parsing with full key paths, and the
//!   [`Registry`] that maps YAML names to builders;
//! * the tensor interface of gradient-trained models and jointly trained estimators
//!   is in `cuqds-contract-torch`, so that this crate does not link libtorch;
//! * [`error`]: collected configuration [`Problems`] and runtime [`PluginError`]s.
pub mod data;
pub mod error;
pub mod params;
pub mod region;
pub mod traits;
pub mod untrusted;

pub use data::{DatasetInfo, Neighbours, Predictions, Sigmas, Splits, Trajectories, D};
pub use error::{PluginError, PluginResult, Problem, Problems};
pub use params::{defaults, BuildCtx, Checker, Plugin, PluginSpec, Registered, Registry};
pub use region::{Region, SampleView, Shape, StreamView};
pub use traits::{
    is_miss, run_grouped_by_step, BaseModel, Calibrator, Dataset, Estimator, GroupStream,
    OnlineEstimator, Score, Stage,
};
pub use untrusted::catch_decoder_panic;
