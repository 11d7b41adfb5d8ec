// The shared rpath logic of build-support/rpath.rs (an rpath to the libtorch that torch-sys
// linked against), plus, for this crate's binaries (pm-eval), an explicit link to
// libtorch_cuda when the libtorch has one: nothing in a plain Rust binary references its
// symbols, so `--as-needed` would drop it and libtorch would then see no CUDA device.
// (The Python extension gets libtorch_cuda from `import torch`.)
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
        let cuda = std::path::Path::new(&lib).join("libtorch_cuda.so");
        if cuda.exists() {
            println!("cargo:rustc-link-arg-bins=-Wl,--no-as-needed,-ltorch_cuda");
            println!("cargo:rustc-link-arg-bins=-Wl,--as-needed");
        }
    }
}
