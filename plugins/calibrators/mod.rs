//! Calibrators (SPEC §6): online rules over the scalar score stream.
use cuqds_contract::Calibrator;

cuqds_contract::registry!(pub static CALIBRATORS: "calibrator", dyn Calibrator = [
    none,
    split_cp,
    p_control,
    quantile_tracker,
    aci,
    pid,
    dtaci,
    sf_ogd,
    saocp,
    window_cp,
    spci,
    eci,
    agaci,
    nexcp,
    mondrian,
    mvp,
    log_tracker,
]);

/// Shared pieces of the salesforce/online_conformal conventions (not a plugin).
pub mod online_conformal;
/// Shared order-statistics structures (not a plugin).
pub mod order_stats;

#[cfg(test)]
mod suite;
