//! `cuqds evaluate PREDICTIONS --truth F | --config C`: Argoverse metrics of external
//! predictions (`crate::verbs::evaluate`, docs/evaluate.md).
use crate::error::{Error, Result};
use crate::verbs::evaluate;
use std::path::PathBuf;

#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("truth_source").required(true).args(["truth", "config"])))]
pub struct Args {
    /// Predictions: `sample_id, mode, step, x, y[, probability]`, one row per point.
    pub predictions: PathBuf,
    /// Ground truth file: `sample_id, step, x, y`.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Ground truth from the dataset of this experiment config.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Split of the config's dataset: train, val or test.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// k values (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "1,6")]
    pub k: Vec<usize>,
    /// Miss threshold on minFDE, metres (strict `>`).
    #[arg(long, default_value_t = 2.0)]
    pub miss_threshold: f64,
    /// JSON output (default: the predictions' path with extension `.metrics.json`).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn exec(a: Args) -> Result<()> {
    if a.k.is_empty() || a.k.contains(&0) {
        return Err(Error::usage("--k needs k values >= 1"));
    }
    let truth = match (&a.truth, &a.config) {
        (Some(t), _) => evaluate::truth_from_file(t)?,
        (_, Some(c)) => evaluate::truth_from_config(c, &a.split)?,
        (None, None) => return Err(Error::usage("give --truth FILE or --config FILE")),
    };
    let report = evaluate::evaluate(&a.predictions, &truth, &a.k, a.miss_threshold)?;
    let out = a
        .out
        .unwrap_or_else(|| a.predictions.with_extension("metrics.json"));
    let json =
        serde_json::to_string_pretty(&report.json()).map_err(|e| Error::failed(e.to_string()))?;
    crate::output::write_text(&out, &(json + "\n"))?;
    println!(
        "{} samples (up to {} modes, probabilities: {})\n\n{}",
        report.samples,
        report.max_modes,
        if report.probabilities { "yes" } else { "no" },
        report.markdown()
    );
    eprintln!("metrics written to {}", out.display());
    Ok(())
}
