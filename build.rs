//! Build script: compiles the Kortex .proto files and, with libtorch, sets an
//! rpath so that binaries and tests find libtorch without LD_LIBRARY_PATH
//! (cargo overwrites LD_LIBRARY_PATH for the processes it spawns).
fn main() {
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
