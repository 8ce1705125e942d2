//! With the `cuda` feature and tools/build-cuda.sh's run-time loader (SURGWAM_CUDA_LAZY_DIR), links
//! the loader whole, ahead of the CUDA libraries, so that the binaries do not depend on them at start
//! (docs/GPU.md). Without either, nothing happens.

fn main() {
    println!("cargo::rustc-check-cfg=cfg(surgwam_cuda_lazy)");
    println!("cargo::rerun-if-env-changed=SURGWAM_CUDA_LAZY_DIR");
    println!("cargo::rerun-if-changed=build.rs");
    if std::env::var_os("CARGO_FEATURE_CUDA").is_none() {
        return;
    }
    match std::env::var("SURGWAM_CUDA_LAZY_DIR") {
        Ok(dir) if std::path::Path::new(&dir).join("libsurgwam_cuda_lazy.a").exists() => {
            println!("cargo::rerun-if-changed={dir}/libsurgwam_cuda_lazy.a");
            println!("cargo::rustc-link-search=native={dir}");
            println!("cargo::rustc-link-lib=static:+whole-archive=surgwam_cuda_lazy");
            println!("cargo::rustc-cfg=surgwam_cuda_lazy");
        }
        _ => println!(
            "cargo::warning=cuda build without the run-time loader (tools/build-cuda.sh makes it): the binaries \
             will need the CUDA driver and libraries to start"
        ),
    }
}
