//! Compiles `kernels/*.cu` to PTX when the `cuda` feature is on; does nothing otherwise.
//!
//! The PTX is embedded with `include_str!` (src/nn/cuda/mod.rs) and loaded by candle's `CudaDevice` on first use,
//! the same mechanism candle-kernels uses, so no CUDA compiler (NVRTC) runs at run time and a build error in a
//! kernel is a build error here. The target architecture comes from `CUDA_COMPUTE_CAP` (or `nvidia-smi`);
//! scripts/cuda-toolchain.sh sets 90 (H100/H200). The driver JIT-compiles the PTX for newer GPUs.

fn main() {
    println!("cargo::rerun-if-changed=build.rs");
    #[cfg(feature = "cuda")]
    cuda();
}

#[cfg(feature = "cuda")]
fn cuda() {
    println!("cargo::rerun-if-changed=kernels");
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    let ptx = cudaforge::KernelBuilder::new()
        .source_dir("kernels")
        .arg("-std=c++17")
        .arg("-O3")
        .build_ptx()
        .unwrap_or_else(|e| panic!("compiling kernels/*.cu to PTX: {e}"));
    ptx.write(out_dir.join("gaptdar_ptx.rs"))
        .unwrap_or_else(|e| panic!("writing the PTX bindings: {e}"));
}
