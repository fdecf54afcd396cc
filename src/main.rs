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
        /// Run only shard I of N (1-based): a deterministic partition of the training
        /// groups, so no two shards train the same model. Combine with `cuqds merge`.
        #[arg(long, value_parser = parse_shard)]
        shard: Option<(usize, usize)>,
        /// Train every model even when a cached checkpoint of the same training exists
        /// (checkpoints are cached in `<out>/../.cache/`, e.g. `results/.cache/`).
        #[arg(long)]
        retrain: bool,
    },
    /// Draw a run's plots (rolling coverage, q_t, half-width per calibrator) into
    /// RUN_DIR/plots/ as SVG and PNG.
    Plot { run_dir: PathBuf },
    /// Write Slurm scripts: a job array over N shards and a dependent merge job.
    Slurm {
        config: PathBuf,
        #[arg(long)]
        shards: usize,
        /// Run directory of the merged result (default: as `cuqds run` would use).
        #[arg(long)]
        out: Option<PathBuf>,
        /// CPUs per shard task.
        #[arg(long, default_value_t = 2)]
        cpus: usize,
        #[arg(long, default_value = "8G")]
        mem: String,
        #[arg(long, default_value = "04:00:00")]
        time: String,
        #[arg(long)]
        partition: Option<String>,
        /// Extra `#SBATCH` lines, e.g. `--sbatch=--account=lab` (repeatable).
        #[arg(long = "sbatch")]
        extra: Vec<String>,
    },
    /// Re-render a run's tables (tables.md, tables/*.csv, tables.tex) from its files.
    Tables { run_dir: PathBuf },
    /// Compare every metric of a run with a baseline file; exit 1 on regression.
    Check {
        run_dir: PathBuf,
        #[arg(long)]
        baseline: PathBuf,
        /// Write the run's metrics as the new baseline (keeping its tolerances).
        #[arg(long)]
        update: bool,
    },
    /// Combine the outputs of shards of one experiment into one run directory.
    Merge {
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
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
    /// Run calibrators on an external score stream (Parquet or CSV with a `score`
    /// column; optional `sigma` and `split` = val/test columns). See docs/calibrate.md.
    Calibrate(CalibrateArgs),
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

#[derive(clap::Args)]
struct CalibrateArgs {
    /// Score file: .parquet or .csv, one row per step in stream order.
    input: PathBuf,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Target miscoverage.
    #[arg(long, default_value_t = 0.1)]
    alpha: f64,
    /// Calibrator: a name or a YAML mapping `{name: aci, params: {clipped: true}}`;
    /// repeat for several. Default: every registered calibrator with its defaults.
    #[arg(long = "calibrator", short = 'c')]
    calibrators: Vec<String>,
    /// Without a `split` column: the first N rows are the validation stream.
    #[arg(long, conflicts_with = "val_fraction")]
    val: Option<usize>,
    /// Without a `split` column: the first ⌊F·rows⌋ rows are the validation stream.
    #[arg(long)]
    val_fraction: Option<f64>,
    /// A known change point (test-step index) for recovery times; repeatable.
    #[arg(long = "change-point")]
    change_points: Vec<usize>,
    /// Seed passed to the calibrators.
    #[arg(long, default_value_t = 0)]
    seed: u64,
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
            shard,
            retrain,
            ..
        } => run(
            &config,
            out,
            RunFlags {
                resume,
                jobs,
                shard,
                retrain,
            },
            progress,
        ),
        Command::Tables { run_dir } => {
            let (exp, results) =
                cuqds::rundir::load_run(&run_dir).map_err(|e| Failure(2, anyhow::anyhow!(e)))?;
            if results.len() != exp.cells.len() {
                return Err(Failure(
                    2,
                    anyhow::anyhow!(
                        "{}: {} of {} cells are complete",
                        run_dir.display(),
                        results.len(),
                        exp.cells.len()
                    ),
                ));
            }
            let md = RunDir::new(run_dir, &exp)
                .write_summary(&exp, &results)
                .map_err(RunError::from)?;
            println!("{md}");
            Ok(())
        }
        Command::Check {
            run_dir,
            baseline,
            update,
        } => check(&run_dir, &baseline, update),
        Command::Plot { run_dir } => {
            let (exp, results) =
                cuqds::rundir::load_run(&run_dir).map_err(|e| Failure(2, anyhow::anyhow!(e)))?;
            let cps = results
                .first()
                .map(|r| r.info.change_points.clone())
                .unwrap_or_default();
            let files = cuqds::plot::plot_run(&run_dir, &exp, &cps)
                .map_err(|e| Failure(1, anyhow::anyhow!(e)))?;
            for f in files {
                println!("{}", f.display());
            }
            Ok(())
        }
        Command::Merge { dirs, out } => merge(&dirs, &out),
        Command::Slurm {
            config: cfg,
            shards,
            out,
            cpus,
            mem,
            time,
            partition,
            extra,
        } => {
            let exp = config::load(&cfg)?;
            if shards == 0 {
                return Err(Failure(2, anyhow::anyhow!("--shards must be at least 1")));
            }
            let out = out.unwrap_or_else(|| exp.output_dir());
            let binary = std::env::current_exe().map_err(|e| Failure(1, e.into()))?;
            let o = cuqds::slurm::SlurmOptions {
                config: cfg,
                shards,
                out: out.clone(),
                binary,
                cpus,
                mem,
                time,
                partition,
                extra,
                job_name: format!("cuqds-{}", exp.name),
            };
            for (name, text) in cuqds::slurm::scripts(&o) {
                let path = out.join("slurm").join(&name);
                cuqds::output::write_text(&path, &text).map_err(RunError::from)?;
                if name.ends_with(".sh") || name.ends_with(".sbatch") {
                    use std::os::unix::fs::PermissionsExt;
                    let _ = std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755));
                }
                println!("{}", path.display());
            }
            Ok(())
        }
        Command::Validate { configs } => validate(&configs),
        Command::Plugins => {
            print!("{}", plugin_listing());
            Ok(())
        }
        Command::Evaluate(args) => run_evaluate(args),
        Command::Calibrate(a) => calibrate(a),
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
    shard: Option<(usize, usize)>,
    retrain: bool,
}

fn parse_shard(s: &str) -> Result<(usize, usize), String> {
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

fn check(
    run_dir: &std::path::Path,
    baseline: &std::path::Path,
    update: bool,
) -> Result<(), Failure> {
    use cuqds::check::{compare, render, Baseline};
    let bad = |e: String| Failure(2, anyhow::anyhow!(e));
    let rows = cuqds::report::read_summary(&run_dir.join("summary.parquet")).map_err(bad)?;
    let existing: Option<Baseline> = match std::fs::read_to_string(baseline) {
        Ok(t) => Some(
            serde_yaml::from_str(&t).map_err(|e| bad(format!("{}: {e}", baseline.display())))?,
        ),
        Err(_) if update => None,
        Err(e) => return Err(bad(format!("{}: {e}", baseline.display()))),
    };
    if update {
        let tol = existing.map(|b| b.tolerances).unwrap_or_else(|| {
            std::iter::once(("default".to_string(), cuqds::check::Tolerance::default())).collect()
        });
        let text = serde_yaml::to_string(&Baseline::from_rows(&rows, tol))
            .map_err(|e| bad(e.to_string()))?;
        cuqds::output::write_text(baseline, &text).map_err(RunError::from)?;
        println!("wrote {} ({} cells)", baseline.display(), rows.len());
        return Ok(());
    }
    let b = existing.expect("read above unless updating");
    let regressions = compare(&rows, &b);
    if regressions.is_empty() {
        println!(
            "{}: no regressions against {} ({} cells)",
            run_dir.display(),
            baseline.display(),
            b.cells.len()
        );
        Ok(())
    } else {
        println!("{}", render(&regressions));
        Err(Failure(
            1,
            anyhow::anyhow!(
                "{} regression(s) against {}",
                regressions.len(),
                baseline.display()
            ),
        ))
    }
}

fn merge(dirs: &[PathBuf], out: &std::path::Path) -> Result<(), Failure> {
    let bad = |e: String| Failure(2, anyhow::anyhow!(e));
    let mut exp: Option<config::Experiment> = None;
    let mut results = Vec::new();
    for d in dirs {
        let (e, r) = cuqds::rundir::load_run(d).map_err(bad)?;
        if let Some(first) = &exp {
            let same = first.cells.len() == e.cells.len()
                && first
                    .cells
                    .iter()
                    .zip(&e.cells)
                    .all(|(a, b)| a.id == b.id && a.config == b.config);
            if !same {
                return Err(bad(format!(
                    "{}: not a shard of the same experiment as {}",
                    d.display(),
                    dirs[0].display()
                )));
            }
        }
        for res in r {
            let from = d.join("cells").join(&res.cell.id);
            let to = out.join("cells").join(&res.cell.id);
            std::fs::create_dir_all(&to).map_err(|e| bad(format!("{}: {e}", to.display())))?;
            for f in ["steps.parquet", "result.json"] {
                if from.join(f).exists() {
                    std::fs::copy(from.join(f), to.join(f))
                        .map_err(|e| bad(format!("{}: {e}", to.join(f).display())))?;
                }
            }
            results.push(res);
        }
        exp.get_or_insert(e);
    }
    let exp = exp.expect("at least one directory");
    results.sort_by(|a, b| a.cell.id.cmp(&b.cell.id));
    results.dedup_by(|a, b| a.cell.id == b.cell.id);
    let missing: Vec<&str> = exp
        .cells
        .iter()
        .filter(|c| !results.iter().any(|r| r.cell.id == c.id))
        .map(|c| c.id.as_str())
        .collect();
    if !missing.is_empty() {
        return Err(bad(format!(
            "cells missing from every shard: {}",
            missing.join(", ")
        )));
    }
    let sink = RunDir::new(out.to_path_buf(), &exp);
    sink.write_config(&exp).map_err(RunError::from)?;
    let md = sink.write_summary(&exp, &results).map_err(RunError::from)?;
    println!("{md}");
    Ok(())
}

fn run(
    path: &std::path::Path,
    out: Option<PathBuf>,
    flags: RunFlags,
    progress: Progress,
) -> Result<(), Failure> {
    let full = config::load(path)?;
    let mut exp = full.clone();
    let dir = out.unwrap_or_else(|| exp.output_dir());
    if let Some((i, n)) = flags.shard {
        let keep: Vec<String> = pipeline::groups(&exp.cells)
            .into_iter()
            .enumerate()
            .filter(|(g, _)| g % n == i - 1)
            .flat_map(|(_, cells)| cells.into_iter().map(|c| c.id.clone()))
            .collect();
        exp.cells.retain(|c| keep.contains(&c.id));
        progress.note(format!("shard {i}/{n}: {} cell(s)", exp.cells.len()));
    }
    progress.note(format!(
        "{}: {} cell(s) → {}",
        path.display(),
        exp.cells.len(),
        dir.display()
    ));
    let mut sink = RunDir::new(dir.clone(), &exp);
    sink.resume = flags.resume;
    // The whole experiment's cells, also for a shard: `merge` checks shards against it.
    sink.write_config(&full).map_err(RunError::from)?;
    let jobs = flags.jobs.max(1);
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    if jobs > 1 {
        // libtorch's intra-op pool is process-wide: share the cores among the jobs.
        tch::set_num_threads((cores / jobs).max(1) as i32);
    }
    let opts = pipeline::RunOptions {
        cache: cuqds::train::CacheOptions {
            dir: Some(cuqds::train::default_cache_dir(&dir)),
            retrain: flags.retrain,
        },
        run_dir: Some(dir.clone()),
    };
    let results = pipeline::run(&exp, &progress, &sink, jobs, &opts)?;
    let md = sink.write_summary(&exp, &results).map_err(RunError::from)?;
    println!("{md}");
    if exp
        .cells
        .iter()
        .all(|c| c.config.output.plots && c.config.output.steps)
    {
        let cps = results
            .first()
            .map(|r| r.info.change_points.clone())
            .unwrap_or_default();
        match cuqds::plot::plot_run(&dir, &exp, &cps) {
            Ok(files) => progress.note(format!(
                "{} plot file(s) in {}",
                files.len(),
                dir.join("plots").display()
            )),
            // Plots are a convenience: the results are complete without them.
            Err(e) => eprintln!("warning: plots not drawn: {e}"),
        }
    }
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

fn calibrate(a: CalibrateArgs) -> Result<(), Failure> {
    use cuqds::calibrate::{Options, ValSplit};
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
    let md = cuqds::calibrate::calibrate(&o).map_err(|e| Failure(e.exit_code(), e.into()))?;
    println!("{md}");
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
