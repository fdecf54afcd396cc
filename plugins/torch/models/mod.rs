//! Base models (SPEC §1): f(x) → K modes with probabilities.
use cuqds_contract_torch::TorchModel;

/// Layers and normalisation shared by the trained models (not a plugin).
pub mod nets;

/// The GRU layer of `gru`, its CPU recurrence and backward written by hand (not a
/// plugin).
pub mod gru_layer;

/// A model is its network: the helper every gradient-trained model is built on (not a
/// plugin).
pub mod network;

cuqds_contract::registry!(pub static MODELS: "model", dyn TorchModel = [
    constant_velocity,
    linear,
    mlp,
    gru,
    transformer,
    torch_export,
    torchscript,
    predictions,
]);
