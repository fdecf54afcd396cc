//! Progress reporting on stderr (hidden with `--quiet` or when stderr is not a terminal
//! for bars; stage lines are printed unless quiet).
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::time::{Duration, Instant};

#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub quiet: bool,
}

/// A running stage; prints its duration when finished.
pub struct Stage {
    bar: ProgressBar,
    label: String,
    start: Instant,
    quiet: bool,
}

impl Stage {
    pub fn finish(self) {
        self.bar.finish_and_clear();
        if !self.quiet {
            eprintln!(
                "{} ({:.1}s)",
                self.label,
                self.start.elapsed().as_secs_f64()
            );
        }
    }
}

impl Progress {
    fn target(&self) -> ProgressDrawTarget {
        if self.quiet {
            ProgressDrawTarget::hidden()
        } else {
            ProgressDrawTarget::stderr()
        }
    }

    pub fn spinner(&self, label: impl Into<String>) -> Stage {
        let label = label.into();
        let bar = ProgressBar::with_draw_target(None, self.target());
        bar.set_style(
            ProgressStyle::with_template("{spinner} {msg} {elapsed}")
                .unwrap_or_else(|_| ProgressStyle::default_spinner()),
        );
        bar.set_message(label.clone());
        bar.enable_steady_tick(Duration::from_millis(120));
        Stage {
            bar,
            label,
            start: Instant::now(),
            quiet: self.quiet,
        }
    }

    pub fn bar(&self, len: u64, label: &str) -> ProgressBar {
        let bar = ProgressBar::with_draw_target(Some(len), self.target());
        bar.set_style(
            ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {elapsed}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_message(label.to_string());
        bar
    }

    pub fn note(&self, msg: impl AsRef<str>) {
        if !self.quiet {
            eprintln!("{}", msg.as_ref());
        }
    }
}
