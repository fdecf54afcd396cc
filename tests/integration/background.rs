//! Slow shared fixtures, started first so that they are ready when their tests run.
//!
//! libtest runs a binary's tests in the order of their names, on as many threads as
//! there are cores. The `torch_export` tests all need one PyTorch export (about 25 s
//! of Python and g++ on one core); left to them, it would start when their module's
//! turn comes, last, with nothing left to run beside it, and hold every test thread
//! that reaches one of them. This module's name sorts before every other, so its test
//! starts the export on a thread of its own at the beginning of the run; the other
//! modules' tests run meanwhile. With a filter that skips this module, the first
//! `torch_export` test starts the export itself, as before.

/// Starts the export, after checking what it needs: a missing virtualenv fails here,
/// first thing, with the fix, instead of in each `torch_export` test.
#[test]
fn start_the_torch_export() {
    let python = crate::torch_export::python();
    assert!(
        python.is_file(),
        "{} is missing: `bash scripts/setup.sh` creates the virtualenv",
        python.display()
    );
    crate::torch_export::start_export();
}
