//! Uncertainty estimators (SPEC §5).
use cuqds_contract_torch::TorchEstimator;

pub mod residuals;
#[cfg(test)]
mod suite;
#[cfg(test)]
mod test_support;

cuqds_contract::registry!(pub static ESTIMATORS: "estimator", dyn TorchEstimator = [
    none,
    constant,
    gpr,
    spci,
    direct,
    oracle,
]);
