//! Build script:
//! * embeds an rpath to libtorch so that binaries, tests and doctests run without
//!   LD_LIBRARY_PATH (the directory comes from torch-sys as `DEP_TCH_LIBTORCH_LIB`);
//! * enables the embedded default model when `models/default.safetensors` exists;
//! * compiles the WebSocket protobuf schema (`proto/drsc/v1/stream.proto`) with pure-Rust
//!   tools (protox parses, prost-build generates), so no system `protoc` is needed;
//! * with the `cuda` feature, links libtorch_cuda.so for real (see `link_cuda`).
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    embed_if_present("models/default.safetensors", "drsc_default_model");
    embed_if_present("models/selfdrsc-lite.safetensors", "drsc_selfdrsc_model");
    if std::env::var_os("CARGO_FEATURE_CUDA").is_some() {
        link_cuda();
    }
    compile_protos();
}

/// Sets `cfg` when the model file `path` exists. A present file is watched; for an absent one
/// the `models` folder is (its entries change when the file appears): Cargo treats a watched
/// path that does not exist as always stale, which would rebuild the crate on every build.
fn embed_if_present(path: &str, cfg: &str) {
    println!("cargo::rustc-check-cfg=cfg({cfg})");
    if std::path::Path::new(path).exists() {
        println!("cargo:rerun-if-changed={path}");
        println!("cargo:rustc-cfg={cfg}");
    } else {
        println!("cargo:rerun-if-changed=models");
    }
}

fn compile_protos() {
    const PROTO: &str = "proto/drsc/v1/stream.proto";
    println!("cargo:rerun-if-changed={PROTO}");
    let fds = match protox::compile([PROTO], ["proto"]) {
        Ok(fds) => fds,
        Err(e) => panic!("{PROTO}: {e}"),
    };
    if let Err(e) = prost_build::Config::new().compile_fds(fds) {
        panic!("generating Rust for {PROTO}: {e}");
    }
}

/// `--features cuda`: torch-sys passes `-ltorch_cuda` when libtorch_cuda.so exists, but rustc
/// links with `--as-needed`, and nothing in tch references a libtorch_cuda symbol directly (the
/// CUDA backend registers itself from the library's static initialisers), so the linker drops it
/// and `tch::Cuda::is_available()` is false even on a GPU machine. Link it `--no-as-needed`.
/// The CUDA libraries it needs (cuBLAS, cuDNN, ...) are found through its own RUNPATH
/// (`$ORIGIN/../../nvidia/...`, the wheel layout kept by scripts/setup-libtorch-cuda.sh).
fn link_cuda() {
    let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        panic!("feature `cuda`: torch-sys did not report its libtorch lib directory");
    };
    if !std::path::Path::new(&dir).join("libtorch_cuda.so").exists() {
        panic!(
            "feature `cuda` needs a CUDA libtorch, but {dir} has no libtorch_cuda.so: run \
             scripts/setup-libtorch-cuda.sh and build with LIBTORCH=$(scripts/setup-libtorch-cuda.sh \
             --print-libtorch) (or `make build-cuda`)"
        );
    }
    println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
    println!("cargo:rustc-link-arg=-ltorch_cuda");
    println!("cargo:rustc-link-arg=-Wl,--as-needed");
}
