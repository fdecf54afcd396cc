//! Uncertainty estimators (SPEC §5).
use cuqds_contract::Estimator;

cuqds_contract::registry!(pub static ESTIMATORS: "estimator", dyn Estimator = [
    none,
    constant,
    gpr,
    spci,
    direct,
]);
