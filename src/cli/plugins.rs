//! `cuqds plugins`: every registered plugin, its summary and its parameter defaults.
use crate::error::Result;
use crate::pipeline::Backend;
use cuqds_contract::Registry;

pub fn exec(backend: &dyn Backend) -> Result<()> {
    print!("{}", listing(backend));
    Ok(())
}

/// Datasets, then the backend's models and estimators, then regions and calibrators.
pub fn listing(backend: &dyn Backend) -> String {
    use crate::plugins::*;
    let mut out = String::new();
    family(&mut out, &DATASETS);
    out.push_str(&backend.plugin_listing());
    family(&mut out, &REGIONS);
    family(&mut out, &CALIBRATORS);
    out
}

/// One family: each plugin's name and summary, then its parameters with defaults.
pub fn family<T: ?Sized>(out: &mut String, reg: &Registry<T>) {
    out.push_str(&format!("{}s:\n", reg.family));
    for e in reg.entries {
        out.push_str(&format!("  {:<20} {}\n", e.name, e.plugin.summary));
        if let serde_yaml::Value::Mapping(m) = (e.plugin.defaults)() {
            for (k, v) in m {
                let v = serde_json::to_string(&v).unwrap_or_default();
                out.push_str(&format!("      {}: {}\n", k.as_str().unwrap_or("?"), v));
            }
        }
    }
    out.push('\n');
}
