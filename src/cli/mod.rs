//! The command line: one file per verb, each with its arguments (`Args`) and `exec`.
//! Verbs only parse arguments, call the library and print; `main` maps the one
//! [`crate::Error`] they return to the exit code.
//!
//! Two binaries share these verbs. `cuqds` (this crate, no libtorch) runs every verb
//! that needs no model itself — `calibrate`, `evaluate`, `check`, `tables`, `merge`,
//! `plot`, `slurm`, `--help` — and hands `run`, `validate`, `plugins` and `info` to
//! `cuqds-engine` beside it (same arguments, by `exec`), which links libtorch and
//! runs them with its [`Backend`].
use crate::error::{Error, Result};
use crate::pipeline::Backend;
use crate::progress::Progress;
use clap::{Parser, Subcommand};
use std::process::ExitCode;

pub mod calibrate;
pub mod check;
pub mod evaluate;
pub mod info;
pub mod merge;
pub mod plot;
pub mod plugins;
pub mod run;
pub mod slurm;
pub mod tables;
pub mod validate;

#[derive(Parser)]
#[command(
    name = "cuqds",
    version,
    about = "Uncertainty quantification of trajectory prediction under distribution shift"
)]
pub struct Cli {
    /// No progress output on stderr.
    #[arg(long, short, global = true)]
    pub quiet: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// Run an experiment (all cells of its matrix) and write its run directory.
    Run(run::Args),
    /// Draw a run's plots (rolling coverage, q_t, half-width per calibrator) into
    /// RUN_DIR/plots/ as SVG and PNG.
    Plot(plot::Args),
    /// Write Slurm scripts: a job array over N shards and a dependent merge job.
    Slurm(slurm::Args),
    /// Re-render a run's tables (tables.md, tables/*.csv, tables.tex) from its files.
    Tables(tables::Args),
    /// Compare every metric of a run with a baseline file; exit 1 on regression.
    Check(check::Args),
    /// Combine the outputs of shards of one experiment into one run directory.
    Merge(merge::Args),
    /// Check experiment files and report every problem, without running anything.
    Validate(validate::Args),
    /// List every plugin with a one-line summary and its parameters with defaults.
    Plugins,
    /// Show the libtorch setup (version check, CUDA).
    Info,
    /// Score external predictions (CSV or Parquet) with the Argoverse rules; see
    /// docs/evaluate.md for the format.
    Evaluate(evaluate::Args),
    /// Run calibrators on an external score stream (Parquet or CSV with a `score`
    /// column; optional `sigma` and `split` = val/test columns). See docs/calibrate.md.
    Calibrate(calibrate::Args),
}

/// The engine binary's file name; the launcher looks for it beside itself.
pub const ENGINE: &str = "cuqds-engine";

/// Run one parsed command line. `backend` is the engine's (in `cuqds-engine`);
/// without one, the verbs that need libtorch are handed to the engine binary.
pub fn dispatch(cli: Cli, backend: Option<&dyn Backend>) -> Result<()> {
    let progress = Progress { quiet: cli.quiet };
    let needs_engine = matches!(
        cli.command,
        Command::Run(_) | Command::Validate(_) | Command::Plugins | Command::Info
    );
    let backend = match backend {
        Some(b) => b,
        None if needs_engine => return exec_engine(),
        None => &NoBackend,
    };
    match cli.command {
        Command::Run(a) => run::exec(a, progress, backend),
        Command::Plot(a) => plot::exec(a),
        Command::Slurm(a) => slurm::exec(a),
        Command::Tables(a) => tables::exec(a),
        Command::Check(a) => check::exec(a),
        Command::Merge(a) => merge::exec(a),
        Command::Validate(a) => validate::exec(a, backend),
        Command::Plugins => plugins::exec(backend),
        Command::Info => info::exec(backend),
        Command::Evaluate(a) => evaluate::exec(a),
        Command::Calibrate(a) => calibrate::exec(a),
    }
}

/// Replace this process by the engine binary beside it, with the same arguments
/// (returns only if that fails).
fn exec_engine() -> Result<()> {
    use std::os::unix::process::CommandExt;
    let me =
        std::env::current_exe().map_err(|e| Error::failed(format!("cannot find myself: {e}")))?;
    let engine = me.with_file_name(ENGINE);
    if !engine.exists() {
        return Err(Error::failed(format!(
            "{} is missing: this verb needs the libtorch engine; build it with \
             `cargo build --release --workspace` (or run `bash scripts/quickstart.sh`)",
            engine.display()
        )));
    }
    let e = std::process::Command::new(&engine)
        .args(std::env::args_os().skip(1))
        .exec();
    Err(Error::failed(format!(
        "cannot start {}: {e}",
        engine.display()
    )))
}

/// The launcher's stand-in for the verbs that need no libtorch (never called: those
/// verbs do not use a backend).
struct NoBackend;

impl Backend for NoBackend {
    fn families(&self) -> crate::config::Families {
        crate::config::Families::default()
    }
    fn set_threads(&self, _: usize) {}
    fn fit(
        &self,
        _: &crate::pipeline::GroupCtx,
        _: &crate::pipeline::Loaded,
    ) -> Result<crate::pipeline::Fitted> {
        Err(Error::failed("no libtorch engine in this process"))
    }
    fn plugin_listing(&self) -> String {
        String::new()
    }
    fn info(&self) -> String {
        String::new()
    }
}

/// Parse the command line, run it, print the error once and map it to the exit code.
pub fn main_with(backend: Option<&dyn Backend>) -> ExitCode {
    ExitCode::from(run_with(backend))
}

/// [`main_with`] as a plain exit status, for a `main` that ends the process itself
/// (the engine's, through [`exit_now`]).
pub fn run_with(backend: Option<&dyn Backend>) -> u8 {
    // As `Cli::parse`, but returning: help, version and usage errors print here and
    // give clap's status (0 or 2) instead of ending the process inside clap.
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return u8::try_from(e.exit_code()).unwrap_or(2);
        }
    };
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
    // The backend is only read; a panic ends the process right after.
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| dispatch(cli, backend))) {
        Ok(Ok(())) => 0,
        Ok(Err(e)) => {
            eprintln!("error: {e}");
            e.exit_code()
        }
        Err(_) => 1,
    }
}

/// End the process with `code` once the verb has returned, without running the exit
/// handlers of the libraries linked in.
///
/// libtorch's static destructors deregister every operator of its dispatcher, about a
/// fifth of a short engine process's time (`cuqds-engine --help` 0.37 s with them,
/// 0.30 s without; docs/build.md), and they guard nothing of ours: by the time a verb
/// returns, every file it wrote is closed, synced and renamed into place
/// ([`crate::output::write_atomic`]), its temporary directories and locks are dropped,
/// the pipeline's threads (scoped) have joined and rayon's pool is idle. Only buffered
/// output is left, flushed here first.
pub fn exit_now(code: u8) -> ! {
    use std::io::Write;
    let _ = std::io::stdout().flush();
    let _ = std::io::stderr().flush();
    #[cfg(unix)]
    // SAFETY: fflush(NULL) flushes every C stdio stream (libtorch's warnings may
    // use them); _exit takes no pointers and does not return.
    unsafe {
        libc::fflush(std::ptr::null_mut());
        libc::_exit(i32::from(code))
    }
    #[cfg(not(unix))]
    std::process::exit(i32::from(code))
}
