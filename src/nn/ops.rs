//! Broadcasts and reductions written as products with a ones vector, so that both directions run on the GEMM.
//!
//! candle 0.11 reduces a broadcast's gradient (and any `sum_keepdim` over a non-trailing axis) with a per-element
//! index loop: summing an 8000 × 256 tensor over its rows takes 23 ms on this machine, over its columns 0.5 ms.
//! Every bias add, per-channel scale, point-axis mean and global-feature broadcast in a training step hits that
//! loop in its backward pass (a quarter of a GarmentTracking step, `docs/models.md`). Writing the broadcast as
//! `ones · v` gives the same values and a GEMM for the gradient (`onesᵀ · grad`).
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use gaptdar::nn::ops;
//! let x = Tensor::new(&[[1f32, 2.], [3., 4.]], &Device::Cpu).unwrap();
//! let b = Tensor::new(&[10f32, 20.], &Device::Cpu).unwrap();
//! let y = ops::add_bias(&x, &b).unwrap();
//! assert_eq!(y.to_vec2::<f32>().unwrap(), [[11., 22.], [13., 24.]]);
//! ```

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};

use crate::{Error, Result};

fn last_dim(x: &Tensor) -> Result<usize> {
    x.dims()
        .last()
        .copied()
        .ok_or_else(|| Error::invalid("expected a tensor of rank ≥ 1"))
}

/// (rows, C): every row equal to `v` (C), as `ones(rows, 1) · v`.
pub fn repeat_rows(v: &Tensor, rows: usize) -> Result<Tensor> {
    let c = v.elem_count();
    let ones = Tensor::ones((rows, 1), v.dtype(), v.device())?;
    Ok(ones.matmul(&v.reshape((1, c))?)?)
}

/// `x (..., C) + b (C)`.
pub fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    let c = last_dim(x)?;
    let rows = x.elem_count() / c.max(1);
    Ok((x + repeat_rows(b, rows)?.reshape(x.shape())?)?)
}

/// `x (..., C) · w (C)`, channel-wise.
pub fn mul_channels(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let c = last_dim(x)?;
    let rows = x.elem_count() / c.max(1);
    Ok((x * repeat_rows(w, rows)?.reshape(x.shape())?)?)
}

/// Sum over the points axis: (B, N, C) → (B, 1, C), as `ones(B, 1, N) · x`.
pub fn sum_points(x: &Tensor) -> Result<Tensor> {
    let (b, n, _) = x.dims3()?;
    let ones = Tensor::ones((b, 1, n), x.dtype(), x.device())?;
    Ok(ones.matmul(&x.contiguous()?)?)
}

/// Mean over the points axis: (B, N, C) → (B, 1, C).
pub fn mean_points(x: &Tensor) -> Result<Tensor> {
    let n = x.dim(1)?;
    Ok((sum_points(x)? / n as f64)?)
}

/// (B, 1, C) or (B, C) → (B, N, C), as `ones(B, N, 1) · v`.
pub fn expand_points(v: &Tensor, n: usize) -> Result<Tensor> {
    let b = v.dim(0)?;
    let c = v.elem_count() / b.max(1);
    let ones = Tensor::ones((b, n, 1), v.dtype(), v.device())?;
    Ok(ones.matmul(&v.reshape((b, 1, c))?)?)
}

/// Channels-first per-channel affine map on (B, C, ...): `x · w[c] + b[c]` (either part optional).
pub fn channel_affine(x: &Tensor, w: Option<&Tensor>, b: Option<&Tensor>) -> Result<Tensor> {
    let dims = x.dims();
    if dims.len() < 2 {
        return Err(Error::invalid(format!(
            "channel_affine needs (B, C, ...), got {dims:?}"
        )));
    }
    let (bs, c) = (dims[0], dims[1]);
    let s = x.elem_count() / (bs * c).max(1);
    let ones = Tensor::ones((1, s), x.dtype(), x.device())?;
    // (C) -> (B·C, 1) -> (B·C, S): the batch broadcast is tiny; the spatial one is a GEMM.
    let expand = |v: &Tensor| -> Result<Tensor> {
        let per_batch = v
            .reshape((1, c))?
            .broadcast_as((bs, c))?
            .reshape((bs * c, 1))?;
        Ok(per_batch.matmul(&ones)?.reshape(dims)?)
    };
    let mut y = x.clone();
    if let Some(w) = w {
        y = (y * expand(w)?)?;
    }
    if let Some(b) = b {
        y = (y + expand(b)?)?;
    }
    Ok(y)
}

/// Max over the points axis, (B, N, C) → (B, C), reduced along a contiguous axis.
pub fn max_points(x: &Tensor) -> Result<Tensor> {
    Ok(x.transpose(1, 2)?.contiguous()?.max(2)?)
}

/// `exp(x · scale + shift)`, element-wise, the two N² passes of an attention's scores as one pass on rayon's
/// threads (CPU f32 / f64; other devices run candle's `affine` and `exp`). The same operations as
/// `x.affine(scale, shift)?.exp()` element by element, so the same values; differentiable in `x`.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let s = Tensor::new(&[0f32, 1.0], &Device::Cpu).unwrap();
/// let e = gaptdar::nn::ops::exp_affine(&s, 2.0, -2.0).unwrap().to_vec1::<f32>().unwrap();
/// assert!((e[0] - (-2f32).exp()).abs() < 1e-7 && e[1] == 1.0);
/// ```
pub fn exp_affine(x: &Tensor, scale: f64, shift: f64) -> Result<Tensor> {
    if !x.device().is_cpu() || !matches!(x.dtype(), DType::F32 | DType::F64) {
        return Ok(x.affine(scale, shift)?.exp()?);
    }
    Ok(x.contiguous()?.apply_op1(ExpAffine { scale, shift })?)
}

/// `f` of every element, in chunks on rayon's threads.
fn par_map<T: Copy + Default + Send + Sync>(v: &[T], f: impl Fn(T) -> T + Sync) -> Vec<T> {
    use rayon::prelude::*;
    const CHUNK: usize = 1 << 14;
    let mut out = vec![T::default(); v.len()];
    out.par_chunks_mut(CHUNK)
        .zip(v.par_chunks(CHUNK))
        .for_each(|(o, x)| o.iter_mut().zip(x).for_each(|(o, &x)| *o = f(x)));
    out
}

struct ExpAffine {
    scale: f64,
    shift: f64,
}

impl CustomOp1 for ExpAffine {
    fn name(&self) -> &'static str {
        "exp-affine"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        const OP: &str = "exp_affine";
        let out = match s {
            CpuStorage::F32(v) => {
                // candle's affine casts its factors to the element type
                let (m, c) = (self.scale as f32, self.shift as f32);
                CpuStorage::F32(par_map(super::contiguous_slice(v, l, OP)?, |x| {
                    (x * m + c).exp()
                }))
            }
            CpuStorage::F64(v) => {
                let (m, c) = (self.scale, self.shift);
                CpuStorage::F64(par_map(super::contiguous_slice(v, l, OP)?, |x| {
                    (x * m + c).exp()
                }))
            }
            _ => candle_core::bail!("exp_affine supports f32 and f64"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        // d/dx exp(x·m + c) = m · exp(x·m + c)
        Ok(Some((grad * res)?.affine(self.scale, 0.0)?))
    }
}
