//! Build script: compiles the Kortex .proto files and, with libtorch, sets an
//! rpath so that binaries and tests find libtorch without LD_LIBRARY_PATH
//! (cargo overwrites LD_LIBRARY_PATH for the processes it spawns) and compiles
//! the one-function C++ shim src/model/qengine.cpp against libtorch's headers.
fn main() {
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
        if std::env::var_os("CARGO_FEATURE_LIBTORCH").is_some() {
            compile_qengine_shim(std::path::Path::new(&dir));
        }
    }
    compile_kortex_protos();
}

/// `at::globalContext().setQEngine(..)` for any engine (tch's `QEngine` stops at QNNPACK;
/// onednn runs int8 Linear layers on AMX/VNNI, 3-4x faster than fbgemm here).
fn compile_qengine_shim(libtorch_lib: &std::path::Path) {
    const SRC: &str = "src/model/qengine.cpp";
    println!("cargo:rerun-if-changed={SRC}");
    let include = libtorch_lib.parent().expect("libtorch lib dir has a parent").join("include");
    cc::Build::new()
        .cpp(true)
        .std("c++20")
        .define("_GLIBCXX_USE_CXX11_ABI", "1") // PyTorch >= 2.7 wheels use the C++11 ABI
        .include(&include)
        .file(SRC)
        .warnings(false)
        .compile("graspd_qengine");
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
