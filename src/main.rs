//! `cuqds` command line. Exit codes: 0 success, 2 bad configuration or input,
//! 1 failure at run time.
use clap::{Parser, Subcommand};
use cuqds::config::{self, ConfigError};
use cuqds::pipeline::{self, RunError};
use cuqds::progress::Progress;
use cuqds::rundir::RunDir;
use std::path::PathBuf;
use std::process::ExitCode;

mod evaluate;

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
    /// Score external predictions (CSV or Parquet) with the Argoverse rules; see
    /// docs/evaluate.md for the format.
    Evaluate(EvaluateArgs),
}

#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("truth_source").required(true).args(["truth", "config"])))]
struct EvaluateArgs {
    /// Predictions: `sample_id, mode, step, x, y[, probability]`, one row per point.
    predictions: PathBuf,
    /// Ground truth file: `sample_id, step, x, y`.
    #[arg(long)]
    truth: Option<PathBuf>,
    /// Ground truth from the dataset of this experiment config.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Split of the config's dataset: train, val or test.
    #[arg(long, default_value = "test")]
    split: String,
    /// k values (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "1,6")]
    k: Vec<usize>,
    /// Miss threshold on minFDE, metres (strict `>`).
    #[arg(long, default_value_t = 2.0)]
    miss_threshold: f64,
    /// JSON output (default: the predictions' path with extension `.metrics.json`).
    #[arg(long)]
    out: Option<PathBuf>,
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
        Command::Run { config, out } => run(&config, out, progress),
        Command::Validate { configs } => validate(&configs),
        Command::Plugins => {
            print!("{}", plugin_listing());
            Ok(())
        }
        Command::Evaluate(args) => run_evaluate(args),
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

fn run(path: &std::path::Path, out: Option<PathBuf>, progress: Progress) -> Result<(), Failure> {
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
    let results = pipeline::run(&exp, &progress, &mut sink)?;
    let md = sink.write_summary(&exp, &results).map_err(RunError::from)?;
    println!("{md}");
    progress.note(format!("results in {}", dir.display()));
    Ok(())
}

fn run_evaluate(a: EvaluateArgs) -> Result<(), Failure> {
    let fail = |e: evaluate::EvalError| Failure(e.exit_code(), e.into());
    if a.k.is_empty() || a.k.contains(&0) {
        return Err(Failure(2, anyhow::anyhow!("--k needs k values >= 1")));
    }
    let truth = match (&a.truth, &a.config) {
        (Some(t), _) => evaluate::truth_from_file(t),
        (None, Some(c)) => evaluate::truth_from_config(c, &a.split),
        (None, None) => unreachable!("clap requires one truth source"),
    }
    .map_err(fail)?;
    let report =
        evaluate::evaluate(&a.predictions, &truth, &a.k, a.miss_threshold).map_err(fail)?;
    let out = a
        .out
        .unwrap_or_else(|| a.predictions.with_extension("metrics.json"));
    let json = serde_json::to_string_pretty(&report.json()).map_err(|e| Failure(1, e.into()))?;
    cuqds::output::write_text(&out, &(json + "\n")).map_err(|e| Failure(1, e.into()))?;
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
