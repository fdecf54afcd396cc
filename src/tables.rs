//! Tables rendered with `tabled` (SPEC §8): the run table of every cell.
use crate::metrics::Metrics;
use tabled::builder::Builder;
use tabled::settings::Style;

/// Format a metric for a table: 4 significant decimals, `inf`, or `–` when missing.
pub fn fmt_metric(v: Option<f64>) -> String {
    match v {
        None => "–".into(),
        Some(x) if x.is_infinite() => if x > 0.0 { "inf" } else { "-inf" }.into(),
        Some(x) if x.abs() >= 100.0 => format!("{x:.1}"),
        Some(x) => format!("{x:.4}"),
    }
}

/// One row per cell: its axis values, then the chosen metrics (missing columns dropped).
pub fn markdown(axes: &[String], rows: &[(Vec<String>, &Metrics)], metrics: &[&str]) -> String {
    let present: Vec<&str> = metrics
        .iter()
        .copied()
        .filter(|m| rows.iter().any(|(_, r)| r.0.iter().any(|(n, _)| n == m)))
        .collect();
    let mut b = Builder::default();
    let mut header: Vec<String> = if axes.is_empty() {
        vec!["cell".into()]
    } else {
        axes.to_vec()
    };
    header.extend(present.iter().map(|s| s.to_string()));
    b.push_record(header);
    for (labels, m) in rows {
        let mut r = labels.clone();
        r.extend(present.iter().map(|n| fmt_metric(m.get(n))));
        b.push_record(r);
    }
    b.build().with(Style::markdown()).to_string()
}
