//! Sparse 3D convolution (MinkowskiEngine semantics) on candle.
//!
//! - [`SparseTensor`]: features on integer voxel sites, with a shared cache ([`SparseContext`]).
//! - [`KernelMap`]: the rulebook (per kernel offset, input/output row pairs), hashed and cached per
//!   (coordinate sets, stride, kernel).
//! - [`SparseConv3d`] (submanifold, strided s2), [`SparseConvTranspose3d`] (s2), [`SparseBatchNorm`].
//! - [`sparse_conv`]: the raw op, on a composed candle path or a fused CPU path ([`ConvPath`]).

mod coords;
mod kmap;
mod layers;
pub(crate) mod ops;
mod tensor;

pub use coords::{Coord, CoordSet, SparseContext};
pub use kmap::{kernel_offsets, Direction, KernelMap, OffsetPairs};
pub use layers::{SparseBatchNorm, SparseConv3d, SparseConvTranspose3d};
pub use ops::{sparse_conv, ConvPath};
pub use tensor::{voxelize_min_corner, SparseTensor, VoxelReduce, Voxelization};
