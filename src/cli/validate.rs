//! `cuqds validate CONFIG...`: every problem of every file, nothing run.
use crate::config;
use crate::error::{Error, Result};
use crate::pipeline::Backend;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[arg(required = true)]
    pub configs: Vec<PathBuf>,
}

pub fn exec(a: Args, backend: &dyn Backend) -> Result<()> {
    let mut failed = 0;
    for p in &a.configs {
        match config::load_with(p, backend.families()) {
            Ok(e) => {
                println!("{}: ok ({} cell(s))", p.display(), e.cells.len());
                for n in &e.notices {
                    eprintln!("{}: note: {n}", p.display());
                }
            }
            Err(e) => {
                failed += 1;
                eprintln!("{e}");
            }
        }
    }
    if failed > 0 {
        let n = a.configs.len();
        return Err(Error::usage(format!(
            "{failed} of {n} file(s) have problems"
        )));
    }
    Ok(())
}
