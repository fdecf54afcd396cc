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
        /// Print the resolved cells and how they share training, then stop.
        #[arg(long)]
        dry_run: bool,
        /// Skip cells whose results in the output directory are complete.
        #[arg(long)]
        resume: bool,
        /// Independent training groups run at once (libtorch threads are divided
        /// among them so that jobs × threads never exceeds the cores).
        #[arg(long, default_value_t = 1)]
        jobs: usize,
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
    // A panic inside a plugin (e.g. a libtorch error surfacing through tch's unwrapping
    // wrappers) is a runtime failure: one line on stderr and exit code 1, no backtrace
    // unless RUST_BACKTRACE asks for it.
    if std::env::var_os("RUST_BACKTRACE").is_none() {
        std::panic::set_hook(Box::new(|info| {
            let msg = info
                .payload()
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| info.payload().downcast_ref::<&str>().copied())
                .unwrap_or("unknown panic");
            let first = msg.lines().next().unwrap_or(msg);
            let at = info
                .location()
                .map(|l| format!(" ({}:{})", l.file(), l.line()))
                .unwrap_or_default();
            eprintln!("error: internal failure: {first}{at}");
        }));
    }
    match std::panic::catch_unwind(|| dispatch(cli)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(Failure(code, e))) => {
            eprintln!("error: {e:#}");
            ExitCode::from(code)
        }
        Err(_) => ExitCode::from(1),
    }
}

fn dispatch(cli: Cli) -> Result<(), Failure> {
    let progress = Progress { quiet: cli.quiet };
    match cli.command {
        Command::Run {
            config,
            dry_run: true,
            ..
        } => {
            print!("{}", dry_run(&config::load(&config)?));
            Ok(())
        }
        Command::Run {
            config,
            out,
            resume,
            jobs,
            ..
        } => run(&config, out, RunFlags { resume, jobs }, progress),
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

struct RunFlags {
    resume: bool,
    jobs: usize,
}

fn run(
    path: &std::path::Path,
    out: Option<PathBuf>,
    flags: RunFlags,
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
    sink.resume = flags.resume;
    sink.write_config(&exp).map_err(RunError::from)?;
    let jobs = flags.jobs.max(1);
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    if jobs > 1 {
        // libtorch's intra-op pool is process-wide: share the cores among the jobs.
        tch::set_num_threads((cores / jobs).max(1) as i32);
    }
    let results = pipeline::run(&exp, &progress, &sink, jobs)?;
    let md = sink.write_summary(&exp, &results).map_err(RunError::from)?;
    println!("{md}");
    progress.note(format!("results in {}", dir.display()));
    Ok(())
}

/// The cells of an experiment, one row each, with the inference group they share.
fn dry_run(exp: &config::Experiment) -> String {
    let mut keys: Vec<String> = Vec::new();
    let mut b = tabled::builder::Builder::default();
    let mut header = vec!["cell".to_string()];
    header.extend(exp.axes.iter().cloned());
    header.push("group".into());
    b.push_record(header);
    for c in &exp.cells {
        let key = c.config.inference_key();
        let g = keys.iter().position(|k| *k == key).unwrap_or_else(|| {
            keys.push(key);
            keys.len() - 1
        });
        let mut row = vec![c.id.clone()];
        row.extend(c.axes.iter().map(|(_, v)| v.clone()));
        row.push((g + 1).to_string());
        b.push_record(row);
    }
    format!(
        "{}\n{} cell(s), {} training/inference group(s)\n",
        b.build().with(tabled::settings::Style::markdown()),
        exp.cells.len(),
        keys.len()
    )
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
