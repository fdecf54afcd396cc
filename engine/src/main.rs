//! `cuqds-engine`: the `cuqds` command line with the libtorch backend. The `cuqds`
//! launcher starts it for the verbs that need a model; it runs every verb.
fn main() -> std::process::ExitCode {
    cuqds::cli::main_with(Some(&cuqds_engine::TorchBackend))
}
