//! `cuqds plot RUN_DIR`: redraw a run's plots.
use crate::error::{Error, Result};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    pub run_dir: PathBuf,
}

pub fn exec(a: Args) -> Result<()> {
    let (exp, results) = crate::output::load_run(&a.run_dir)?;
    let cps = results
        .first()
        .map(|r| r.info.change_points.clone())
        .unwrap_or_default();
    let files = crate::verbs::plot::plot_run(&a.run_dir, &exp, &cps).map_err(Error::failed)?;
    for f in files {
        println!("{}", f.display());
    }
    Ok(())
}
