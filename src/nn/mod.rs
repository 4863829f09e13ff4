//! Network building blocks shared by the models: sparse 3D convolution and the sparse ResUNet, dense 3D ops and
//! the UNet3D, grid ops (scatter-max, trilinear sampling; 2-D splat, bilinear read-out, Sobel and the depth losses), point
//! blocks, the Chamfer loss and attention; and a seeded weight initialisation (`init`).
//!
//! Every op here is differentiable with respect to its floating-point inputs and checked in `tests/nn_*.rs`
//! against naive loops and f64 finite differences. See `docs/nn.md` for the decisions taken where the upstream
//! code is ambiguous.

pub mod attention;
pub mod batch_norm;
pub mod bins;
pub mod chamfer;
mod conv3d_cpu;
#[cfg(feature = "cuda")]
mod cuda;
pub mod dense3d;
pub mod grid;
pub mod grid2d;
pub mod init;
pub mod ops;
pub mod point;
pub mod resunet;
pub mod sparse;
pub mod torch_import;

/// The contiguous part of a CPU custom op's input `v` under layout `l`; `op` names the op in the error.
pub(crate) fn contiguous_slice<'a, T>(
    v: &'a [T],
    l: &candle_core::Layout,
    op: &str,
) -> candle_core::Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{op} needs contiguous inputs"),
    }
}

/// The code blocks of `docs/nn.md`, compiled and run as doc tests.
#[cfg(doctest)]
#[doc = include_str!("../../docs/nn.md")]
pub struct NnGuideDocTests;
