//! `cuqds` command line. Exit codes: 0 success, 2 bad configuration or input,
//! 1 failure at run time.
use clap::{Parser, Subcommand};
use cuqds::config::{self, ConfigError};
use cuqds::pipeline::{self, RunError};
use cuqds::progress::Progress;
use cuqds::rundir::RunDir;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "cuqds",
    version,
    about = "Uncertainty quantification of trajectory prediction under distribution shift"
)]
struct Cli {
    /// No progress output on stderr.
    #[arg(long, short, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run an experiment (all cells of its matrix) and write its run directory.
    Run {
        config: PathBuf,
        /// Output directory (default: `output.dir` of the config, else results/<name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Train every model even when a cached checkpoint of the same training exists
        /// (checkpoints are cached in `<out>/../.cache/`, e.g. `results/.cache/`).
        #[arg(long)]
        retrain: bool,
    },
    /// Check experiment files and report every problem, without running anything.
    Validate {
        #[arg(required = true)]
        configs: Vec<PathBuf>,
    },
    /// List every plugin with a one-line summary and its parameters with defaults.
    Plugins,
    /// Show the libtorch setup (version check, CUDA).
    Info,
}

/// A failure and the exit code it maps to.
struct Failure(u8, anyhow::Error);

impl From<ConfigError> for Failure {
    fn from(e: ConfigError) -> Self {
        Failure(2, e.into())
    }
}

impl From<RunError> for Failure {
    fn from(e: RunError) -> Self {
        Failure(e.exit_code(), e.into())
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match dispatch(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure(code, e)) => {
            eprintln!("error: {e:#}");
            ExitCode::from(code)
        }
    }
}

fn dispatch(cli: Cli) -> Result<(), Failure> {
    let progress = Progress { quiet: cli.quiet };
    match cli.command {
        Command::Run {
            config,
            out,
            retrain,
        } => run(&config, out, retrain, progress),
        Command::Validate { configs } => validate(&configs),
        Command::Plugins => {
            print!("{}", plugin_listing());
            Ok(())
        }
        Command::Info => {
            println!("cuqds {}", env!("CARGO_PKG_VERSION"));
            println!(
                "libtorch smoke test: sum(0..=10) = {}",
                cuqds::torch::smoke_sum(10)
            );
            println!("CUDA available: {}", cuqds::torch::cuda_available());
            Ok(())
        }
    }
}

fn run(
    path: &std::path::Path,
    out: Option<PathBuf>,
    retrain: bool,
    progress: Progress,
) -> Result<(), Failure> {
    let exp = config::load(path)?;
    let dir = out.unwrap_or_else(|| exp.output_dir());
    progress.note(format!(
        "{}: {} cell(s) → {}",
        path.display(),
        exp.cells.len(),
        dir.display()
    ));
    let mut sink = RunDir::new(dir.clone(), &exp);
    sink.write_config(&exp).map_err(RunError::from)?;
    let opts = pipeline::RunOptions {
        cache: cuqds::train::CacheOptions {
            dir: Some(cuqds::train::default_cache_dir(&dir)),
            retrain,
        },
        run_dir: Some(dir.clone()),
    };
    let results = pipeline::run_with(&exp, &progress, &mut sink, &opts)?;
    let md = sink.write_summary(&exp, &results).map_err(RunError::from)?;
    println!("{md}");
    progress.note(format!("results in {}", dir.display()));
    Ok(())
}

fn validate(paths: &[PathBuf]) -> Result<(), Failure> {
    let mut failed = 0;
    for p in paths {
        match config::load(p) {
            Ok(e) => println!("{}: ok ({} cell(s))", p.display(), e.cells.len()),
            Err(e) => {
                failed += 1;
                eprintln!("{e}");
            }
        }
    }
    if failed > 0 {
        return Err(Failure(
            2,
            anyhow::anyhow!("{failed} of {} file(s) have problems", paths.len()),
        ));
    }
    Ok(())
}

fn family<T: ?Sized>(out: &mut String, reg: &cuqds_contract::Registry<T>) {
    out.push_str(&format!("{}s:\n", reg.family));
    for e in reg.entries {
        out.push_str(&format!("  {:<20} {}\n", e.name, e.plugin.summary));
        if let serde_yaml::Value::Mapping(m) = (e.plugin.defaults)() {
            for (k, v) in m {
                let v = serde_json::to_string(&v).unwrap_or_default();
                out.push_str(&format!("      {}: {}\n", k.as_str().unwrap_or("?"), v));
            }
        }
    }
    out.push('\n');
}

fn plugin_listing() -> String {
    use cuqds::plugins::*;
    let mut out = String::new();
    family(&mut out, &DATASETS);
    family(&mut out, &MODELS);
    family(&mut out, &ESTIMATORS);
    family(&mut out, &SCORES);
    family(&mut out, &CALIBRATORS);
    out
}
