//! `cuqds run CONFIG`: every cell of an experiment into its run directory.
use crate::config::{self, Experiment};
use crate::error::Result;
use crate::output::{RunLock, RunWriter};
use crate::pipeline::{self, Backend, CellResult, RunOptions};
use crate::progress::Progress;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    pub config: PathBuf,
    /// Output directory (default: `output.dir` of the config, else results/<name>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the resolved cells and how they share training, then stop.
    #[arg(long)]
    pub dry_run: bool,
    /// Skip cells whose results in the output directory are complete.
    #[arg(long)]
    pub resume: bool,
    /// Independent training groups run at once (libtorch threads are divided
    /// among them so that jobs × threads never exceeds the cores).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Run only shard I of N (1-based): a deterministic partition of the training
    /// groups, so no two shards train the same model. Combine with `cuqds merge`.
    #[arg(long, value_parser = parse_shard)]
    pub shard: Option<(usize, usize)>,
    /// Train every model even when a cached checkpoint of the same training exists
    /// (checkpoints are cached in `<out>/../.cache/`, e.g. `results/.cache/`). A cached
    /// checkpoint trained by other code (another code identity) is retrained anyway.
    #[arg(long)]
    pub retrain: bool,
    /// The checkpoint cache directory (default: the config's `output.cache`, else
    /// `<out>/../.cache`).
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
}

/// `--cache-dir`, else the config's `output.cache` (relative to the config file), else
/// the default beside the run directory.
fn cache_dir(flag: Option<&Path>, exp: &Experiment, out: &Path) -> PathBuf {
    let configured = exp
        .cells
        .first()
        .and_then(|c| c.config.output.cache.as_ref());
    match (flag, configured) {
        (Some(d), _) => d.to_path_buf(),
        (None, Some(c)) => exp.base_dir.join(c),
        (None, None) => pipeline::default_cache_dir(out),
    }
}

fn parse_shard(s: &str) -> std::result::Result<(usize, usize), String> {
    let (i, n) = s.split_once('/').ok_or("expected I/N, e.g. 2/4")?;
    let (i, n): (usize, usize) = (
        i.parse().map_err(|_| "I is not a number")?,
        n.parse().map_err(|_| "N is not a number")?,
    );
    if n == 0 || i == 0 || i > n {
        return Err(format!("expected 1 <= I <= N, got {i}/{n}"));
    }
    Ok((i, n))
}

pub fn exec(a: Args, progress: Progress, backend: &dyn Backend) -> Result<()> {
    let full = config::load_with(&a.config, backend.families())?;
    if a.dry_run {
        let keys = pipeline::checkpoint_keys(&full, backend);
        print!("{}", crate::report::cells::dry_run(&full, &keys));
        return Ok(());
    }
    let exp = match a.shard {
        Some((i, n)) => {
            let keys = pipeline::checkpoint_keys(&full, backend);
            let part = pipeline::shard(&full, &keys, i, n);
            progress.note(format!("shard {i}/{n}: {} cell(s)", part.cells.len()));
            part
        }
        None => full.clone(),
    };
    let dir = a.out.unwrap_or_else(|| full.output_dir());
    progress.note(format!(
        "{}: {} cell(s) → {}",
        a.config.display(),
        exp.cells.len(),
        dir.display()
    ));
    // Held until the run returns: a second run on `dir` fails at once (exit 2).
    let _lock = RunLock::acquire(&dir)?;
    if a.resume {
        crate::output::reader::check_resume(&dir, &full)?;
    }
    let mut writer = RunWriter::new(dir.clone(), &exp);
    writer.resume = a.resume;
    // The whole experiment's cells, also for a shard: `merge` checks shards against it.
    writer.write_manifest(&full)?;
    let requested = exp.cells.iter().map(|c| c.config.train.threads).max();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    if let Some(n) = thread_count(requested.unwrap_or(0), a.jobs, cores) {
        backend.set_threads(n);
    }
    let opts = RunOptions {
        cache: pipeline::CacheOptions {
            dir: Some(cache_dir(a.cache_dir.as_deref(), &full, &dir)),
            retrain: a.retrain,
        },
        run_dir: Some(dir.clone()),
    };
    pipeline::interrupt::install()?;
    let results = pipeline::run(&exp, backend, &progress, &writer, a.jobs.max(1), &opts)
        .inspect_err(|e| {
            if matches!(e, crate::Error::Interrupted { .. }) {
                let done = exp.cells.iter().filter(|c| writer.completed_on_disk(c));
                let (done, all) = (done.count(), exp.cells.len());
                eprintln!("{done} of {all} cell(s) complete in {}", dir.display());
            }
        })?;
    println!("{}", writer.write_summary(&exp, &results)?);
    draw_plots(&dir, &exp, &results, &progress);
    progress.note(format!("results in {}", dir.display()));
    Ok(())
}

/// The run's plots, when every cell writes steps and plots. Plots are a convenience:
/// the results are complete without them, so a failure is a warning.
fn draw_plots(dir: &Path, exp: &Experiment, results: &[CellResult], progress: &Progress) {
    let cells = &exp.cells;
    if !cells
        .iter()
        .all(|c| c.config.output.plots && c.config.output.steps)
    {
        return;
    }
    let cps = results
        .first()
        .map(|r| r.info.change_points.clone())
        .unwrap_or_default();
    match crate::verbs::plot::plot_run(dir, exp, &cps) {
        Ok(files) => {
            let at = dir.join("plots");
            progress.note(format!("{} plot file(s) in {}", files.len(), at.display()))
        }
        Err(e) => eprintln!("warning: plots not drawn: {e}"),
    }
}

/// libtorch's intra-op thread pool belongs to the whole process, so its size is decided
/// here, once, by the verb that owns the process: for `jobs` training groups at once on
/// `cores` cores with `train.threads` = `requested` (the largest of the cells; 0 =
/// libtorch's default): with one job, `requested`; with several, the cores shared among
/// them so that jobs × threads never exceeds the cores. `None`: leave the default.
pub fn thread_count(requested: usize, jobs: usize, cores: usize) -> Option<usize> {
    match jobs {
        0 | 1 if requested > 0 => Some(requested),
        0 | 1 => None,
        _ => Some((cores / jobs).max(1)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thread_count_follows_train_threads_only_for_one_job() {
        assert_eq!(thread_count(0, 1, 16), None, "libtorch's default");
        assert_eq!(thread_count(2, 1, 16), Some(2));
        // Several jobs share the cores, whatever one config asks for.
        assert_eq!(thread_count(8, 4, 16), Some(4));
        assert_eq!(thread_count(0, 3, 2), Some(1), "never 0");
    }
}
