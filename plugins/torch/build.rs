//! Build script of the cuqds-plugins-torch crate.
//!
//! * The same link-time setup as the workspace's `build.rs` (libtorch's rpath; keep
//!   `libtorch_cuda.so` linked), included from there so the two cannot drift.
//! * Compile `models/torch_export_shim.cpp`, the C interface of the `torch_export`
//!   model plugin over libtorch's `AOTIModelPackageLoader`, against the headers of
//!   the libtorch that torch-sys links (the flags torch-sys compiles its own wrapper
//!   with: C++17, the wheel's C++11 ABI).
#[path = "../../build.rs"]
mod rpath;

use std::path::PathBuf;

fn main() {
    rpath::main();
    println!("cargo:rerun-if-changed=models/torch_export_shim.cpp");
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");
    // torch-sys exports `<libtorch>/lib`; the headers are next to it.
    let root = match std::env::var("DEP_TCH_LIBTORCH_LIB") {
        Ok(lib) => PathBuf::from(lib).join(".."),
        Err(_) => match std::env::var("LIBTORCH") {
            Ok(dir) => PathBuf::from(dir),
            Err(_) => panic!(
                "cuqds-plugins-torch: neither DEP_TCH_LIBTORCH_LIB (from torch-sys) nor LIBTORCH \
                 is set; run scripts/setup.sh (it makes .venv/torch, which .cargo/config.toml \
                 names)"
            ),
        },
    };
    let include = root.join("include");
    let header = include.join("torch/csrc/inductor/aoti_package/model_package_loader.h");
    if !header.exists() {
        panic!(
            "cuqds-plugins-torch: {} is missing: the torch_export plugin needs libtorch's \
             AOTInductor headers (the PyTorch wheel of scripts/setup.sh has them)",
            header.display()
        );
    }
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".into());
    cc::Build::new()
        .cpp(true)
        .pic(true)
        .warnings(false)
        // A thin C interface: its compile time is libtorch's headers, its run time is
        // AOTInductor's; -O1 halves the former and does not touch the latter.
        .opt_level(1)
        .include(&include)
        .include(include.join("torch/csrc/api/include"))
        .flag("-std=c++17")
        .flag(format!("-D_GLIBCXX_USE_CXX11_ABI={abi}"))
        .flag("-DGLOG_USE_GLOG_EXPORT")
        // libtorch 2.13's headers use C++20 bit-field initialisers (GCC accepts them in
        // C++17 with a warning per include); torch-sys builds with -std=c++17 too.
        .flag_if_supported("-Wno-c++20-extensions")
        .file("models/torch_export_shim.cpp")
        .compile("cuqds_torch_export_shim");
}
