//! CUDA implementations of the crate's custom ops (the `cuda` feature): the `cuda_fwd` of
//! [`crate::nn::grid::scatter_max`], the fused sparse conv ([`crate::nn::sparse::sparse_conv`]) and the fused dense
//! conv3d ([`crate::nn::dense3d::conv3d`]), forward and backward.
//!
//! The kernels (`kernels/*.cu`) are compiled to PTX at build time by build.rs (cudaforge, as candle-kernels does)
//! and loaded once per device through candle's `CudaDevice::get_or_load_custom_func`. They only move rows
//! (gathers, scatters, layout changes, the scatter-max reduction); every GEMM runs in cuBLAS on candle's stream,
//! with candle's handle, so the ops order correctly with candle's own kernels. Each op mirrors its CPU twin
//! operation for operation, which is what the parity tests (tests/cuda_parity.rs) compare.

pub(crate) mod conv3d;
pub(crate) mod grid;
pub(crate) mod sparse;

use candle_core::backend::BackendStorage;
use candle_core::cuda_backend::cudarc::cublas::result::CublasError;
use candle_core::cuda_backend::cudarc::cublas::sys::cublasOperation_t;
use candle_core::cuda_backend::cudarc::cublas::{CudaBlas, Gemm, GemmConfig};
use candle_core::cuda_backend::cudarc::driver::{
    CudaFunction, CudaSlice, CudaView, CudaViewMut, DeviceRepr, LaunchConfig, ValidAsZeroBits,
};
use candle_core::cuda_backend::{CudaDType, WrapErr};
use candle_core::{CudaDevice, CudaStorage, Layout};

mod ptx {
    include!(concat!(env!("OUT_DIR"), "/gaptdar_ptx.rs"));
}

/// Element types the kernels are instantiated for (`<kernel>_f32`, `<kernel>_f64`).
pub(crate) trait Float:
    DeviceRepr + ValidAsZeroBits + CudaDType + Copy + Send + Sync + 'static
{
    /// Kernel-name suffix.
    const SUFFIX: &'static str;
    /// 1, as a GEMM `beta` that accumulates.
    const ONE: Self;
    /// 0, as a GEMM `beta` that overwrites.
    const ZERO: Self;
    /// cuBLAS's GEMM for this type.
    ///
    /// # Safety
    /// The views must hold the matrices `cfg` describes.
    unsafe fn blas_gemm(
        blas: &CudaBlas,
        cfg: GemmConfig<Self>,
        a: &CudaView<'_, Self>,
        b: &CudaView<'_, Self>,
        c: &mut CudaViewMut<'_, Self>,
    ) -> Result<(), CublasError>;
}

macro_rules! float {
    ($t:ty, $s:literal) => {
        impl Float for $t {
            const SUFFIX: &'static str = $s;
            const ONE: Self = 1.0;
            const ZERO: Self = 0.0;
            unsafe fn blas_gemm(
                blas: &CudaBlas,
                cfg: GemmConfig<Self>,
                a: &CudaView<'_, Self>,
                b: &CudaView<'_, Self>,
                c: &mut CudaViewMut<'_, Self>,
            ) -> Result<(), CublasError> {
                // SAFETY: forwarded from the caller.
                unsafe { Gemm::<$t>::gemm(blas, cfg, a, b, c) }
            }
        }
    };
}
float!(f32, "f32");
float!(f64, "f64");

/// The kernel `name_<T>` of kernels/gaptdar.cu on `dev` (the module is loaded on first use, then cached by candle).
/// Launch it with `dev.cuda_stream().launch_builder(&f)`: candle's stream, so it orders with candle's kernels.
pub(crate) fn func<T: Float>(dev: &CudaDevice, name: &str) -> candle_core::Result<CudaFunction> {
    Ok(dev
        .get_or_load_custom_func(&format!("{name}_{}", T::SUFFIX), "gaptdar", ptx::GAPTDAR)?
        .into_cuda_function())
}

/// A grid-stride launch over `n` > 0 elements: 256 threads a block, at most 65 535 blocks.
pub(crate) fn launch_cfg(n: u32) -> LaunchConfig {
    LaunchConfig {
        grid_dim: (n.div_ceil(256).clamp(1, 65_535), 1, 1),
        block_dim: (256, 1, 1),
        shared_mem_bytes: 0,
    }
}

/// `n` as the kernels' u32 element count, or an error for sizes they cannot index.
pub(crate) fn u32_of(n: usize, what: &str) -> candle_core::Result<u32> {
    u32::try_from(n)
        .ok()
        .filter(|&v| v < u32::MAX)
        .ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "{what}: {n} elements exceed the CUDA kernels' u32 range"
            ))
        })
}

fn i32_of(n: usize) -> candle_core::Result<i32> {
    i32::try_from(n).map_err(|_| {
        candle_core::Error::Msg(format!("GEMM dimension {n} exceeds cuBLAS's i32 range"))
    })
}

/// The contiguous elements of a tensor's storage as a device view.
pub(crate) fn view<'a, T: Float>(
    s: &'a CudaStorage,
    l: &Layout,
    what: &str,
) -> candle_core::Result<CudaView<'a, T>> {
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{what} needs contiguous inputs")))?;
    Ok(s.as_cuda_slice::<T>()?.slice(a..b))
}

/// `n` zeros on `dev`; at least one element, as CUDA refuses empty allocations (the tensor's shape says how many
/// are used).
pub(crate) fn zeros<T: Float>(dev: &CudaDevice, n: usize) -> candle_core::Result<CudaSlice<T>> {
    dev.alloc_zeros::<T>(n.max(1))
}

/// Wraps a result buffer as candle storage on `dev`.
pub(crate) fn storage<T: Float>(slice: CudaSlice<T>, dev: &CudaDevice) -> CudaStorage {
    CudaStorage::wrap_cuda_slice(slice, dev.clone())
}

/// The device of an op's first operand, checking that the second lives on the same one.
pub(crate) fn same_device<'a>(
    a: &'a CudaStorage,
    b: &CudaStorage,
    what: &str,
) -> candle_core::Result<&'a CudaDevice> {
    if a.device().id() != b.device().id() {
        candle_core::bail!("{what}: operands on different CUDA devices");
    }
    Ok(a.device())
}

/// Row-major operands of one GEMM, written as the column-major call cuBLAS takes (`C = op(A) · op(B)`, every
/// matrix column-major with its leading dimension; a row-major (r × c) matrix is a column-major (c × r) one).
pub(crate) struct GemmArgs {
    pub transa: bool,
    pub transb: bool,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub lda: usize,
    pub ldb: usize,
    pub ldc: usize,
}

/// `c = op(a) · op(b) + beta · c` on candle's cuBLAS handle (and so on candle's stream).
pub(crate) fn gemm<T: Float>(
    dev: &CudaDevice,
    g: &GemmArgs,
    a: &CudaView<'_, T>,
    b: &CudaView<'_, T>,
    beta: T,
    c: &mut CudaViewMut<'_, T>,
) -> candle_core::Result<()> {
    if g.m == 0 || g.n == 0 || g.k == 0 {
        // nothing to add (every caller's output starts zeroed or accumulates)
        return Ok(());
    }
    let op = |t: bool| {
        if t {
            cublasOperation_t::CUBLAS_OP_T
        } else {
            cublasOperation_t::CUBLAS_OP_N
        }
    };
    let cfg = GemmConfig {
        transa: op(g.transa),
        transb: op(g.transb),
        m: i32_of(g.m)?,
        n: i32_of(g.n)?,
        k: i32_of(g.k)?,
        alpha: T::ONE,
        lda: i32_of(g.lda)?,
        ldb: i32_of(g.ldb)?,
        beta,
        ldc: i32_of(g.ldc)?,
    };
    // SAFETY: every caller sizes the views for these dimensions from shapes it validated first.
    unsafe { T::blas_gemm(&dev.cublas_handle(), cfg, a, b, c) }.w()
}
