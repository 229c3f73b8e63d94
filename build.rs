//! Build script:
//! * embeds an rpath to libtorch so that binaries, tests and doctests run without
//!   LD_LIBRARY_PATH (the directory comes from torch-sys as `DEP_TCH_LIBTORCH_LIB`);
//! * enables the embedded default model when `models/default.safetensors` exists;
//! * compiles the WebSocket protobuf schema (`proto/drsc/v1/stream.proto`) with pure-Rust
//!   tools (protox parses, prost-build generates), so no system `protoc` is needed.
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    println!("cargo::rustc-check-cfg=cfg(drsc_default_model)");
    println!("cargo:rerun-if-changed=models/default.safetensors");
    if std::path::Path::new("models/default.safetensors").exists() {
        println!("cargo:rustc-cfg=drsc_default_model");
    }
    compile_protos();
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
