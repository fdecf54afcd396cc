//! libtorch facts for `cuqds info` and the setup smoke test, and the allocator
//! settings the `cuqds-engine` binary starts with.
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

/// Keep freed memory in the heap instead of returning it to the kernel (glibc only).
///
/// A training step allocates and frees the same large buffers every minibatch: the GRU
/// layer's tapes are about 12 MB per tensor at batch 512, libtorch's activations and
/// gradients a few MB. glibc serves blocks above its mmap threshold (128 kB at first,
/// raised by each freed block, up to 32 MB) with a fresh `mmap`, and gives the top
/// of the heap back with `brk` once more than twice that is free, so every step paid
/// for page faults and the kernel's zeroing of new pages: about 8 % of a `gru`
/// training step under `perf` (`clear_page_rep`, `exc_page_fault`, `unmap_page_range`).
/// With the threshold at its maximum and trimming and padding set high, the buffers
/// are reused from the heap. Values are not touched, so results are unchanged;
/// the cost is that memory freed after a peak stays with the process until it exits.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called at start-up,
    // before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}
