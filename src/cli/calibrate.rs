//! `cuqds calibrate SCORES --out DIR`: calibrators on an external score stream
//! (`crate::verbs::calibrate`, docs/calibrate.md).
use crate::error::Result;
use crate::verbs::calibrate::{self, Options, ValSplit};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Score file: .parquet or .csv, one row per step in stream order.
    pub input: PathBuf,
    /// Output directory (a run directory that `plot`, `tables` and `check` read): empty,
    /// or the output of this same invocation, which is rewritten; anything else is
    /// refused (calibrate never deletes files).
    #[arg(long)]
    pub out: PathBuf,
    /// Target miscoverage.
    #[arg(long, default_value_t = 0.1)]
    pub alpha: f64,
    /// Calibrator: a name or a YAML mapping `{name: aci, params: {clipped: true}}`;
    /// repeat for several. Default: every registered calibrator with its defaults.
    #[arg(long = "calibrator", short = 'c')]
    pub calibrators: Vec<String>,
    /// Without a `split` column: the first N rows are the validation stream.
    #[arg(long, conflicts_with = "val_fraction")]
    pub val: Option<usize>,
    /// Without a `split` column: the first ⌊F·rows⌋ rows are the validation stream.
    #[arg(long)]
    pub val_fraction: Option<f64>,
    /// A known change point (test-step index) for recovery times; repeatable.
    #[arg(long = "change-point")]
    pub change_points: Vec<usize>,
    /// Seed passed to the calibrators.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn exec(a: Args) -> Result<()> {
    let val = match (a.val, a.val_fraction) {
        (Some(n), _) => Some(ValSplit::Rows(n)),
        (None, Some(f)) => Some(ValSplit::Fraction(f)),
        (None, None) => None,
    };
    let o = Options {
        input: a.input,
        out: a.out,
        alpha: a.alpha,
        calibrators: a.calibrators,
        val,
        change_points: a.change_points,
        seed: a.seed,
    };
    println!("{}", calibrate::calibrate(&o)?);
    Ok(())
}
