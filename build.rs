//! Build script: compiles the Kortex .proto files and, with libtorch, sets an
//! rpath so that binaries and tests find libtorch without LD_LIBRARY_PATH
//! (cargo overwrites LD_LIBRARY_PATH for the processes it spawns).
fn main() {
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    compile_kortex_protos();
}

/// Our own Kortex message subset (src/arm/kortex/proto), compiled with the
/// `protoc` from PATH or $PROTOC (Debian `protobuf-compiler`); nothing is downloaded.
fn compile_kortex_protos() {
    const DIR: &str = "src/arm/kortex/proto";
    const FILES: [&str; 5] = [
        "errors.proto",
        "frame.proto",
        "common.proto",
        "session.proto",
        "base.proto",
    ];
    let paths: Vec<String> = FILES.iter().map(|f| format!("{DIR}/{f}")).collect();
    for p in &paths {
        println!("cargo:rerun-if-changed={p}");
    }
    prost_build::Config::new()
        .compile_protos(&paths, &[DIR])
        .unwrap_or_else(|e| panic!("compiling Kortex protos in {DIR} failed (is protoc installed? apt-get install protobuf-compiler): {e}"));
}
