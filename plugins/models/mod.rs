//! Base models (SPEC §1): f(x) → K modes with probabilities.
use cuqds_contract::BaseModel;

cuqds_contract::registry!(pub static MODELS: "model", dyn BaseModel = [
    constant_velocity,
]);
