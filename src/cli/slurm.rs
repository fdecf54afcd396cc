//! `cuqds slurm CONFIG --shards N`: Slurm scripts for a sharded run (`crate::verbs::slurm`).
use crate::config;
use crate::error::{Error, Result};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    pub config: PathBuf,
    #[arg(long)]
    pub shards: usize,
    /// Run directory of the merged result (default: as `cuqds run` would use).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// CPUs per shard task.
    #[arg(long, default_value_t = 2)]
    pub cpus: usize,
    #[arg(long, default_value = "8G")]
    pub mem: String,
    #[arg(long, default_value = "04:00:00")]
    pub time: String,
    #[arg(long)]
    pub partition: Option<String>,
    /// Extra `#SBATCH` lines, e.g. `--sbatch=--account=lab` (repeatable).
    #[arg(long = "sbatch")]
    pub extra: Vec<String>,
}

pub fn exec(a: Args) -> Result<()> {
    let exp = config::load(&a.config)?;
    if a.shards == 0 {
        return Err(Error::usage("--shards must be at least 1"));
    }
    let out = a.out.unwrap_or_else(|| exp.output_dir());
    let binary = std::env::current_exe().map_err(|e| Error::failed(e.to_string()))?;
    let o = crate::verbs::slurm::SlurmOptions {
        config: a.config,
        shards: a.shards,
        out,
        binary,
        cpus: a.cpus,
        mem: a.mem,
        time: a.time,
        partition: a.partition,
        extra: a.extra,
        job_name: format!("cuqds-{}", exp.name),
    };
    for path in crate::verbs::slurm::write_scripts(&o)? {
        println!("{}", path.display());
    }
    Ok(())
}
