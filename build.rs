//! Build script: compiles the Kortex .proto files and, with libtorch, sets an
//! rpath so that binaries and tests find libtorch without LD_LIBRARY_PATH
//! (cargo overwrites LD_LIBRARY_PATH for the processes it spawns) and compiles
//! the C++ shims src/model/{qengine,kernels,profiler}.cpp against libtorch's headers, and
//! compiles src/camera/jpeg_turbo.c against libjpeg-turbo.
fn main() {
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
        if std::env::var_os("CARGO_FEATURE_LIBTORCH").is_some() {
            compile_torch_shims(std::path::Path::new(&dir));
        }
    }
    // `graspd` itself runs no model (src/cli/mod.rs): it must not load libtorch at start-up. The
    // library's archives still bring libtorch-calling objects into its link; with their symbols
    // kept out of its dynamic symbol table, none of that code stays live (rust-lld collects it),
    // and libtorch drops out of its DT_NEEDED list (`tests/cli.rs` checks with ldd).
    println!("cargo:rustc-link-arg-bin=graspd=-Wl,--exclude-libs,ALL");
    compile_kortex_protos();
    compile_triton_proto();
    compile_jpeg_shim();
}

/// jpeg_turbo.c: Pillow's JPEG decode (libjpeg-turbo's libjpeg API, islow IDCT, fancy
/// upsampling) against Debian's libjpeg62-turbo-dev, the library Pillow's wheels bundle.
fn compile_jpeg_shim() {
    const SRC: &str = "src/camera/jpeg_turbo.c";
    println!("cargo:rerun-if-changed={SRC}");
    cc::Build::new().file(SRC).opt_level(2).warnings(true).compile("graspd_jpeg");
    println!("cargo:rustc-link-lib=jpeg");
}

/// qengine.cpp: `at::globalContext().setQEngine(..)` for any engine (tch's `QEngine` stops at
/// QNNPACK; onednn runs int8 Linear layers on AMX/VNNI, 3-4x faster than fbgemm there).
/// kernels.cpp: graspd's own operators (`graspd::gelu_tanh`, ...), registered at start-up.
/// profiler.cpp: libtorch's CPU profiler around Rust code (the vcot bench's `--profile`).
/// packed.cpp: frees the int8 originals that oneDNN's packed Linear weights keep.
fn compile_torch_shims(libtorch_lib: &std::path::Path) {
    const SRC: [&str; 4] =
        ["src/model/qengine.cpp", "src/model/kernels.cpp", "src/model/profiler.cpp", "src/model/packed.cpp"];
    for f in SRC {
        println!("cargo:rerun-if-changed={f}");
    }
    let lib = libtorch_lib.parent().expect("libtorch lib dir has a parent");
    cc::Build::new()
        .cpp(true)
        .std("c++20")
        .define("_GLIBCXX_USE_CXX11_ABI", "1") // PyTorch >= 2.7 wheels use the C++11 ABI
        .include(lib.join("include"))
        .files(SRC)
        // The kernels are the point of the file: vectorized even in debug builds (tests, dry-run).
        .opt_level(3)
        // No fused multiply-adds: every ISA clone of a kernel rounds alike (ISO C++ modes default
        // to this already; GNU modes do not).
        .flag_if_supported("-ffp-contract=off")
        .debug(false)
        .warnings(false)
        .compile("graspd_torch_shims");
}

/// Our own Kortex message subset (src/arm/kortex/proto), compiled with the
/// `protoc` from PATH or $PROTOC (Debian `protobuf-compiler`); nothing is downloaded.
fn compile_kortex_protos() {
    const DIR: &str = "src/arm/kortex/proto";
    const FILES: [&str; 5] = ["errors.proto", "frame.proto", "common.proto", "session.proto", "base.proto"];
    let paths: Vec<String> = FILES.iter().map(|f| format!("{DIR}/{f}")).collect();
    for p in &paths {
        println!("cargo:rerun-if-changed={p}");
    }
    prost_build::Config::new().compile_protos(&paths, &[DIR]).unwrap_or_else(|e| {
        panic!("compiling Kortex protos in {DIR} failed (is protoc installed? apt-get install protobuf-compiler): {e}")
    });
}

/// Our subset of Triton's gRPC service (src/model/remote/proto): the remote model backend's client.
fn compile_triton_proto() {
    const PROTO: &str = "src/model/remote/proto/grpc_service.proto";
    println!("cargo:rerun-if-changed={PROTO}");
    tonic_prost_build::configure()
        .build_server(false)
        .compile_protos(&[PROTO], &["src/model/remote/proto"])
        .unwrap_or_else(|e| {
            panic!("compiling {PROTO} failed (is protoc installed? apt-get install protobuf-compiler): {e}")
        });
}
