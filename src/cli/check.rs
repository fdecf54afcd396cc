//! `cuqds check RUN_DIR --baseline FILE [--update] [--fail-on worse|any]`: metric
//! regression check (the baseline schema is in `verbs::check`).
use crate::error::{Error, Result};
use crate::verbs::check::{self, FailOn};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    pub run_dir: PathBuf,
    #[arg(long)]
    pub baseline: PathBuf,
    /// Write the run's metrics as the new baseline (keeping its tolerances).
    #[arg(long)]
    pub update: bool,
    /// `worse`: fail on worse or missing metrics and missing cells (improvements, new
    /// and renamed cells are reported); `any`: fail on every difference.
    #[arg(long, value_enum, default_value_t = FailOn::Worse)]
    pub fail_on: FailOn,
}

pub fn exec(a: Args) -> Result<()> {
    let base = a.baseline.display();
    if a.update {
        let cells = check::update_baseline(&a.run_dir, &a.baseline)?;
        println!("wrote {base} ({cells} cells)");
        return Ok(());
    }
    let c = check::check_run(&a.run_dir, &a.baseline)?;
    print!("{}", check::render(&c));
    let failures = c.failures(a.fail_on);
    let run = a.run_dir.display();
    if failures == 0 {
        println!(
            "{run}: no regressions against {base} ({} cells; {} finding(s) reported)",
            c.cells,
            c.findings.len()
        );
        return Ok(());
    }
    Err(Error::failed(format!(
        "{failures} regression(s) against {base} (--fail-on {})",
        match a.fail_on {
            FailOn::Worse => "worse",
            FailOn::Any => "any",
        }
    )))
}
