//! `cuqds-engine`: the `cuqds` command line with the libtorch backend. The `cuqds`
//! launcher starts it for the verbs that need a model; it runs every verb.
fn main() {
    let code = cuqds::cli::run_with(Some(&cuqds_engine::TorchBackend));
    // Skips libtorch's exit handlers (a fifth of a short run's time; see `exit_now`).
    cuqds::cli::exit_now(code)
}
