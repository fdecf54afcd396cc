//! Uncertainty estimators (SPEC §5).
use cuqds_contract_torch::TorchEstimator;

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
