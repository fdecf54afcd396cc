//! The one error type of the harness library, and its exit codes.
//!
//! Every verb returns [`Error`]; `main` prints it once (variants that wrap another error
//! are `transparent`, so a message is never repeated by the error chain) and exits
//! with [`Error::exit_code`]: 2 for the user's input (configuration, data files,
//! options), 1 for failures at run time, 128 + n for a run stopped by signal n.
//!
//! This is the bottom layer of the harness (with `metrics` and `progress`): it imports
//! nothing from the crate, so every layer above can return these types.
use cuqds_contract::{PluginError, Problems};
use std::fmt;
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An experiment file with problems (every problem, with key paths).
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// Problems of plugin specifications given outside a file (e.g. `--calibrator`).
    #[error("{0}")]
    Problems(Problems),
    /// A plugin failed; bad input data (file, line, reason) is the user's.
    #[error(transparent)]
    Plugin(#[from] PluginError),
    #[error(transparent)]
    Output(#[from] OutputError),
    /// Bad command-line options or a run directory that is not what the verb needs.
    #[error("{0}")]
    Usage(String),
    /// SIGINT or SIGTERM stopped a run between two cells (every complete cell is kept).
    #[error("interrupted by signal {signal}: the complete cells are kept; rerun with --resume to finish")]
    Interrupted { signal: i32 },
    /// A failure at run time that is not the user's input (including a regression
    /// found by `cuqds check`).
    #[error("{0}")]
    Failed(String),
}

impl Error {
    pub fn usage(msg: impl Into<String>) -> Self {
        Self::Usage(msg.into())
    }
    pub fn failed(msg: impl Into<String>) -> Self {
        Self::Failed(msg.into())
    }

    /// 2 for bad configuration, input data or options; 1 for failures at run time.
    pub fn exit_code(&self) -> u8 {
        match self {
            Error::Config(_) | Error::Problems(_) | Error::Usage(_) => 2,
            Error::Plugin(e) if e.is_bad_input() => 2,
            // The shell's convention for a process ended by a signal.
            Error::Interrupted { signal } => (128 + signal).clamp(0, 255) as u8,
            _ => 1,
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// A file that could not be read or has problems.
#[derive(Debug)]
pub struct ConfigError {
    pub file: PathBuf,
    pub problems: Problems,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.problems.0.len();
        write!(
            f,
            "{}: {n} problem{}",
            self.file.display(),
            if n == 1 { "" } else { "s" }
        )?;
        for p in &self.problems.0 {
            write!(f, "\n  - {p}")?;
        }
        Ok(())
    }
}

impl std::error::Error for ConfigError {}

/// A run-directory file that could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {path}: {message}")]
    Format { path: PathBuf, message: String },
}
