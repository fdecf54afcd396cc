//! Calibrators (SPEC §6): online rules over the scalar score stream.
use cuqds_contract::Calibrator;

cuqds_contract::registry!(pub static CALIBRATORS: "calibrator", dyn Calibrator = [
    none,
    split_cp,
    p_control,
    spci,
]);

#[cfg(test)]
mod suite;
