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
