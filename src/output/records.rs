//! The run directory's records as serde types (SPEC §8), in one place.
//!
//! * [`Manifest`] — `config.yaml`: the experiment's name, axes, tables and resolved cells;
//! * [`CellRecord`] — `cells/<id>/result.json`: a finished cell (written last), with
//!   the per-bin stratified coverage in [`StrataRecord`] (optional, so result files
//!   written before it existed still read);
//! * [`SummaryEntry`] — one object of `summary.json`;
//! * [`Timings`] — `timings.json`: calibrator ns per test step per cell.
//!
//! Records are written through [`canonical`]: a JSON value whose object keys are sorted
//! at every level, so the bytes of a record do not depend on the order of struct fields
//! and the same results always give the same files. Metric values go through
//! [`Metric`]: finite numbers as numbers, ±inf as `"inf"` / `"-inf"` (JSON has no
//! infinity), not applicable as `null`.
use crate::config::CellConfig;
use crate::config::TableSpec;
use crate::metrics::uq::{Bin, Strata};
use crate::metrics::Metrics;
use cuqds_contract::DatasetInfo;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::collections::BTreeMap;

/// A metric value as stored in JSON (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Metric(pub Option<f64>);

impl Serialize for Metric {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self.0 {
            // NaN never reaches a result (metrics are means of finite values), but
            // if it did it would be "not applicable", not a number.
            None => s.serialize_none(),
            Some(x) if x.is_nan() => s.serialize_none(),
            Some(x) if x.is_finite() => s.serialize_f64(x),
            Some(x) if x > 0.0 => s.serialize_str("inf"),
            Some(_) => s.serialize_str("-inf"),
        }
    }
}

impl<'de> Deserialize<'de> for Metric {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Number(f64),
            Text(String),
            Null(()),
        }
        match Option::<Raw>::deserialize(d)? {
            None | Some(Raw::Null(())) => Ok(Metric(None)),
            Some(Raw::Number(x)) => Ok(Metric(Some(x))),
            Some(Raw::Text(t)) if t == "inf" => Ok(Metric(Some(f64::INFINITY))),
            Some(Raw::Text(t)) if t == "-inf" => Ok(Metric(Some(f64::NEG_INFINITY))),
            Some(Raw::Text(t)) => Err(serde::de::Error::custom(format!(
                "expected a number, \"inf\", \"-inf\" or null, found \"{t}\""
            ))),
        }
    }
}

/// Metrics by name, as stored.
pub type MetricMap = BTreeMap<String, Metric>;

pub fn metric_map(m: &Metrics) -> MetricMap {
    m.0.iter().map(|(k, v)| (k.clone(), Metric(*v))).collect()
}

pub fn metrics_of(map: &MetricMap) -> Metrics {
    Metrics(map.iter().map(|(k, v)| (k.clone(), v.0)).collect())
}

/// `config.yaml`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub name: String,
    pub axes: Vec<String>,
    #[serde(default)]
    pub tables: Vec<TableSpec>,
    pub cells: Vec<ManifestCell>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ManifestCell {
    pub id: String,
    /// Axis name → the cell's value label.
    pub axes: BTreeMap<String, String>,
    pub config: CellConfig,
}

/// The data facts of a cell (`DatasetInfo`), as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InfoRecord {
    pub protocol: String,
    pub change_points: Vec<usize>,
    pub skipped: Vec<(String, usize)>,
}

impl From<&DatasetInfo> for InfoRecord {
    fn from(i: &DatasetInfo) -> Self {
        Self {
            protocol: i.protocol.clone(),
            change_points: i.change_points.clone(),
            skipped: i.skipped.clone(),
        }
    }
}

impl From<InfoRecord> for DatasetInfo {
    fn from(i: InfoRecord) -> Self {
        Self {
            protocol: i.protocol,
            change_points: i.change_points,
            skipped: i.skipped,
        }
    }
}

/// `cells/<id>/result.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CellRecord {
    pub cell: String,
    pub config: CellConfig,
    pub axes: BTreeMap<String, String>,
    pub metrics: MetricMap,
    pub ns_per_step: Metric,
    pub info: InfoRecord,
    /// Coverage by sigma and by speed quintile; absent for cells without an estimator
    /// and in older files.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub strata: Option<StrataRecord>,
    /// Coverage of each future step j by the step-j region (SPEC §7
    /// `coverage_per_horizon`); absent without an estimator and in older files.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub per_horizon: Option<Vec<f64>>,
}

/// One bin of a stratified coverage, as stored: its key range, size and coverage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BinRecord {
    pub lo: Metric,
    pub hi: Metric,
    pub n: usize,
    pub coverage: Metric,
}

/// The strata of a cell (`metrics::uq`); a stratification that is undefined (e.g. by
/// a constant sigma) is absent.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StrataRecord {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<Vec<BinRecord>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed: Option<Vec<BinRecord>>,
}

fn bins_record(bins: &Option<Vec<Bin>>) -> Option<Vec<BinRecord>> {
    bins.as_ref().map(|v| {
        v.iter()
            .map(|b| BinRecord {
                lo: Metric(Some(b.lo)),
                hi: Metric(Some(b.hi)),
                n: b.n,
                coverage: Metric(Some(b.coverage)),
            })
            .collect()
    })
}

fn bins_of(bins: Option<Vec<BinRecord>>) -> Option<Vec<Bin>> {
    // Bins hold finite values, so a null is never written; read one as 0, not NaN.
    let num = |m: Metric| m.0.unwrap_or(0.0);
    bins.map(|v| {
        v.into_iter()
            .map(|b| Bin {
                lo: num(b.lo),
                hi: num(b.hi),
                n: b.n,
                coverage: num(b.coverage),
            })
            .collect()
    })
}

impl From<&Strata> for StrataRecord {
    fn from(s: &Strata) -> Self {
        Self {
            sigma: bins_record(&s.sigma),
            speed: bins_record(&s.speed),
        }
    }
}

impl From<StrataRecord> for Strata {
    fn from(s: StrataRecord) -> Self {
        Self {
            sigma: bins_of(s.sigma),
            speed: bins_of(s.speed),
        }
    }
}

/// One object of `summary.json`: a cell of a run (`axes`) or a calibrator of
/// `cuqds calibrate` (`calibrator`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SummaryEntry {
    pub cell: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axes: Option<BTreeMap<String, String>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibrator: Option<String>,
    pub metrics: MetricMap,
}

/// `timings.json`: cell id → calibrator ns per test step.
pub type Timings = BTreeMap<String, Metric>;

/// `value` as JSON with sorted object keys (see the module docs).
pub fn canonical<T: Serialize>(value: &T) -> Result<serde_json::Value, String> {
    serde_json::to_value(value).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_round_trip_with_infinities_and_nulls() {
        let m: MetricMap = [
            ("a".to_string(), Metric(Some(0.25))),
            ("b".into(), Metric(Some(f64::INFINITY))),
            ("c".into(), Metric(Some(f64::NEG_INFINITY))),
            ("d".into(), Metric(None)),
        ]
        .into();
        let text = serde_json::to_string(&m).unwrap();
        assert_eq!(text, r#"{"a":0.25,"b":"inf","c":"-inf","d":null}"#);
        let back: MetricMap = serde_json::from_str(&text).unwrap();
        assert_eq!(back, m);
        let bad = serde_json::from_str::<MetricMap>(r#"{"a":"lots"}"#).unwrap_err();
        assert!(bad.to_string().contains("\"lots\""), "{bad}");
    }

    #[test]
    fn strata_are_optional_and_round_trip() {
        let exp = crate::config::parse(
            "model: {name: constant_velocity}\n",
            "t",
            std::path::Path::new("."),
        )
        .unwrap();
        let old = serde_json::json!({
            "cell": "000", "axes": {}, "metrics": {}, "ns_per_step": null,
            "config": exp.cells[0].config,
            "info": {"protocol": "p", "change_points": [], "skipped": []},
        });
        // An older result file (no `strata`) still reads, and writes no `strata` back.
        let rec: CellRecord = serde_json::from_value(old).unwrap();
        assert_eq!(rec.strata, None);
        assert!(!serde_json::to_string(&rec).unwrap().contains("strata"));
        let s = Strata {
            sigma: Some(vec![Bin {
                lo: 0.5,
                hi: 1.5,
                n: 3,
                coverage: 2.0 / 3.0,
            }]),
            speed: None,
        };
        let text = serde_json::to_string(&StrataRecord::from(&s)).unwrap();
        assert!(!text.contains("speed"), "{text}");
        let back: StrataRecord = serde_json::from_str(&text).unwrap();
        assert_eq!(Strata::from(back), s);
    }
}
