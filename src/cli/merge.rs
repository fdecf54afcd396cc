//! `cuqds merge DIR... --out DIR`: combine the run directories of shards.
use crate::error::Result;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
}

pub fn exec(a: Args) -> Result<()> {
    println!("{}", crate::verbs::merge::merge(&a.dirs, &a.out)?);
    Ok(())
}
