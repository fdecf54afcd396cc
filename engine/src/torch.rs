//! libtorch facts for `cuqds info` and the setup smoke test.
use tch::Tensor;

/// Sum of 1..=n computed by libtorch (proves that the library loads and runs).
pub fn smoke_sum(n: i64) -> f64 {
    Tensor::arange(n + 1, (tch::Kind::Double, tch::Device::Cpu))
        .sum(tch::Kind::Double)
        .double_value(&[])
}

/// Whether libtorch sees a CUDA device.
pub fn cuda_available() -> bool {
    tch::Cuda::is_available()
}

/// Whether this build links `libtorch_cuda` (the workspace's `build.rs` decides), and
/// why. Without it libtorch sees no CUDA device even on a GPU machine.
pub fn cuda_linked() -> (bool, &'static str) {
    (
        env!("CUQDS_CUDA_LINKED") == "1",
        env!("CUQDS_CUDA_LINK_REASON"),
    )
}

/// The `CUDA available` line of `cuqds info`: the answer, and where CUDA was not
/// linked, why.
pub fn cuda_line() -> String {
    match cuda_linked() {
        (true, _) => format!("CUDA available: {}", cuda_available()),
        (false, why) => format!("CUDA available: false (libtorch_cuda not linked: {why})"),
    }
}
