//! Link-time setup for libtorch, shared by every crate of the workspace that links it.
//!
//! * Embed libtorch's library directory as an rpath so that the binaries and test
//!   binaries find `libtorch_cpu.so` without `LD_LIBRARY_PATH`. torch-sys exports the
//!   directory to its direct dependents as `DEP_TCH_LIBTORCH_LIB`.
//! * Where CUDA can be used, link `libtorch_cuda.so` with `--no-as-needed`: nothing
//!   references its symbols directly, so the default `--as-needed` would drop it and
//!   libtorch would then report that CUDA is unavailable even on a GPU machine.
//!   Linking it costs every start of the engine 0.13 s and 390 MB of resident memory
//!   on the 2-core development machine (`cuqds info`: 0.42 s and 516 MB with it, 0.29 s
//!   and 122 MB without; the loader maps libtorch_cuda and the ~2 GB of CUDA libraries
//!   behind it), and the test suite starts it often (136 s against 123 s for the whole
//!   run, 2026-12-23); so it is linked only where it can serve:
//!   `CUQDS_LINK_CUDA=1` (the GPU bundle sets it) or `=0` decide, and unset it is
//!   linked when the build machine has an NVIDIA driver (`/dev/nvidiactl` or
//!   `/proc/driver/nvidia`). The choice and its reason reach the crates as the
//!   compile-time variables `CUQDS_CUDA_LINKED` (`1`/`0`) and `CUQDS_CUDA_LINK_REASON`,
//!   which `cuqds info` and the `train.device: cuda` error print. Cargo does not watch
//!   the device files: after installing a GPU driver, rebuild with `CUQDS_LINK_CUDA=1`
//!   once (or `cargo clean -p cuqds-engine -p cuqds-plugins-torch`).
//!
//! The root crate `cuqds` (its library and the `cuqds` launcher) does not depend on
//! libtorch at all; only its tests and benches do, through dev-dependencies, which do
//! not pass `DEP_TCH_LIBTORCH_LIB`. For them the directory comes from `LIBTORCH`
//! (set by `.cargo/config.toml`), and the link arguments go to tests and benches only,
//! so that the launcher stays free of libtorch.
//!
//! `plugins/torch/build.rs` includes this file as a module and calls `main` (hence `pub`).
/// Whether to link `libtorch_cuda.so` from `dir`, and why (see the module doc).
fn cuda_choice(dir: &str) -> (bool, &'static str) {
    if !std::path::Path::new(dir).join("libtorch_cuda.so").exists() {
        return (
            false,
            "the libtorch it was built against has no libtorch_cuda.so",
        );
    }
    match std::env::var("CUQDS_LINK_CUDA").as_deref() {
        Ok("1") => (true, "CUQDS_LINK_CUDA=1 at build time"),
        Ok("0") => (false, "CUQDS_LINK_CUDA=0 at build time"),
        Ok(other) => panic!("CUQDS_LINK_CUDA must be `0` or `1` (or unset), got `{other}`"),
        Err(_) => {
            let driver = ["/dev/nvidiactl", "/proc/driver/nvidia"]
                .iter()
                .any(|p| std::path::Path::new(p).exists());
            if driver {
                (true, "the build machine has an NVIDIA driver")
            } else {
                (
                    false,
                    "built on a machine without an NVIDIA driver; rebuild with \
                     CUQDS_LINK_CUDA=1 to link libtorch_cuda",
                )
            }
        }
    }
}

fn link(dir: &str, kind: &str) {
    println!("cargo:{kind}=-Wl,-rpath,{dir}");
    let (cuda, reason) = cuda_choice(dir);
    if cuda {
        println!("cargo:{kind}=-Wl,--no-as-needed,-L{dir},-ltorch_cuda,--as-needed");
    }
    println!("cargo:rustc-env=CUQDS_CUDA_LINKED={}", u8::from(cuda));
    println!("cargo:rustc-env=CUQDS_CUDA_LINK_REASON={reason}");
}

pub fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=CUQDS_LINK_CUDA");
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        link(&dir, "rustc-link-arg");
    } else if let Ok(root) = std::env::var("LIBTORCH") {
        let dir = std::path::Path::new(&root).join("lib");
        let dir = dir.to_string_lossy();
        link(&dir, "rustc-link-arg-tests");
        link(&dir, "rustc-link-arg-benches");
    }
}
