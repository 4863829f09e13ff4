//! BatchNorm in training mode (optionally followed by a ReLU) as one CPU op with its own backward.
//!
//! candle's `BatchNorm::forward_train` runs about ten tensor ops (a transposed copy, two means, broadcasts, the
//! affine map) and its backward about twice as many, each a pass over the (rows, C) features with a fresh buffer:
//! ≈ 15 % of a GarmentTracking `tiny()` training step (docs/benchmarks.md, "Fused BatchNorm"). This op makes three
//! passes forward and two backward, and updates the running statistics as candle does. Inference, other devices
//! and batches of one row keep candle's ops.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor, Var};

use crate::{Error, Result};

/// `bn` over the rows of `x` (P, C) — statistics per channel over all P rows — then a ReLU if `relu`. In training
/// (`train`) the batch statistics normalise and update `bn`'s running mean and variance (momentum and the unbiased
/// variance as candle and torch); otherwise the running statistics normalise. The same values as
/// `bn.forward_t(x, train)` (and `.relu()`) to rounding.
///
/// ```
/// use candle_core::{DType, Device, Tensor};
/// use candle_nn::{VarBuilder, VarMap};
/// let vm = VarMap::new();
/// let bn = candle_nn::batch_norm(2, 1e-5, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
/// let x = Tensor::new(&[[1f32, -4.], [3., 4.]], &Device::Cpu).unwrap();
/// let y = gaptdar::nn::batch_norm::batch_norm_rows(&bn, &x, true, true).unwrap();
/// let y = y.to_vec2::<f32>().unwrap();
/// assert!((y[0][0] - 0.0).abs() < 1e-6 && (y[1][0] - 1.0).abs() < 1e-4 && y[0][1] == 0.0);
/// ```
pub fn batch_norm_rows(
    bn: &candle_nn::BatchNorm,
    x: &Tensor,
    train: bool,
    relu: bool,
) -> Result<Tensor> {
    let (rows, c) = x.dims2()?;
    let fused = train
        && rows >= 2
        && x.device().is_cpu()
        && matches!(x.dtype(), DType::F32 | DType::F64)
        && bn.running_mean().dim(0)? == c;
    if !fused {
        let y = candle_core::ModuleT::forward_t(bn, x, train)?;
        return Ok(if relu { y.relu()? } else { y });
    }
    let (gamma, beta) = match bn.weight_and_bias() {
        Some((w, b)) => (w.to_dtype(x.dtype())?, b.to_dtype(x.dtype())?),
        None => (
            Tensor::ones(c, x.dtype(), x.device())?,
            Tensor::zeros(c, x.dtype(), x.device())?,
        ),
    };
    let stats = Arc::new(Mutex::new(None));
    let op = BatchNormTrain {
        eps: bn.eps(),
        relu,
        stats: stats.clone(),
    };
    let y = x
        .contiguous()?
        .apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)?;
    let guard = stats
        .lock()
        .map_err(|_| Error::invalid("batch norm: statistics lock poisoned"))?;
    let s = guard
        .as_ref()
        .ok_or_else(|| Error::invalid("batch norm: the forward pass left no statistics"))?;
    // running ← (1 − m)·running + m·batch, the variance unbiased (P / (P − 1)), as candle's forward_train
    let m = bn.momentum();
    let unbias = rows as f64 / (rows - 1) as f64;
    let update = |running: &Tensor, batch: &[f64], scale: f64| -> Result<()> {
        let old: Vec<f64> = running.to_dtype(DType::F64)?.to_vec1()?;
        let new: Vec<f64> = old
            .iter()
            .zip(batch)
            .map(|(r, b)| (1.0 - m) * r + m * scale * b)
            .collect();
        let new = Tensor::from_vec(new, c, running.device())?.to_dtype(running.dtype())?;
        // the BatchNorm's running tensors are variables (a VarMap's): set them in place
        Var::from_tensor(running)?.set(&new)?;
        Ok(())
    };
    update(bn.running_mean(), &s.mean, 1.0)?;
    update(bn.running_var(), &s.var, unbias)?;
    Ok(y)
}

/// Batch statistics of one forward pass, kept for its backward and the running update.
struct Stats {
    mean: Vec<f64>,
    /// biased (÷ P) variance
    var: Vec<f64>,
    inv_std: Vec<f64>,
    gamma: Vec<f64>,
}

/// (x (P, C), γ (C), β (C)) → y = [ReLU](γ ⊙ (x − μ) / √(σ² + ε) + β).
struct BatchNormTrain {
    eps: f64,
    relu: bool,
    stats: Arc<Mutex<Option<Stats>>>,
}

/// f32 / f64 element for the host loops: per-element work in the element type (vectorisable), sums in f64.
trait Real:
    Copy
    + Send
    + Sync
    + 'static
    + std::ops::Add<Output = Self>
    + std::ops::Mul<Output = Self>
    + PartialOrd
{
    const ZERO: Self;
    fn f64(self) -> f64;
    fn of(v: f64) -> Self;
}
impl Real for f32 {
    const ZERO: Self = 0.0;
    fn f64(self) -> f64 {
        f64::from(self)
    }
    fn of(v: f64) -> Self {
        v as f32
    }
}
impl Real for f64 {
    const ZERO: Self = 0.0;
    fn f64(self) -> f64 {
        self
    }
    fn of(v: f64) -> Self {
        v
    }
}

fn slice<'a, T>(v: &'a [T], l: &Layout) -> candle_core::Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("fused batch norm needs contiguous inputs"),
    }
}

/// Per-channel mean and biased variance of (P, C) rows, two passes in f64.
fn moments<T: Real>(x: &[T], c: usize) -> (Vec<f64>, Vec<f64>) {
    let p = (x.len() / c).max(1) as f64;
    let mut mean = vec![0f64; c];
    for row in x.chunks_exact(c) {
        mean.iter_mut().zip(row).for_each(|(m, v)| *m += v.f64());
    }
    mean.iter_mut().for_each(|m| *m /= p);
    let mut var = vec![0f64; c];
    for row in x.chunks_exact(c) {
        for ((s, v), m) in var.iter_mut().zip(row).zip(&mean) {
            let d = v.f64() - m;
            *s += d * d;
        }
    }
    var.iter_mut().for_each(|s| *s /= p);
    (mean, var)
}

impl BatchNormTrain {
    fn forward<T: Real>(&self, x: &[T], gamma: &[T], beta: &[T]) -> (Vec<T>, Stats) {
        let c = gamma.len();
        let (mean, var) = moments(x, c);
        let inv_std: Vec<f64> = var.iter().map(|v| 1.0 / (v + self.eps).sqrt()).collect();
        let gamma: Vec<f64> = gamma.iter().map(|g| g.f64()).collect();
        // y = x · scale + shift per channel, scale = γ / σ, shift = β − μ · scale
        let scale: Vec<T> = (0..c).map(|k| T::of(gamma[k] * inv_std[k])).collect();
        let shift: Vec<T> = (0..c)
            .map(|k| T::of(beta[k].f64() - mean[k] * gamma[k] * inv_std[k]))
            .collect();
        let mut y = Vec::with_capacity(x.len());
        for row in x.chunks_exact(c) {
            let out = row
                .iter()
                .zip(&scale)
                .zip(&shift)
                .map(|((&v, &a), &b)| v * a + b);
            if self.relu {
                y.extend(out.map(|v| if v > T::ZERO { v } else { T::ZERO }));
            } else {
                y.extend(out);
            }
        }
        let stats = Stats {
            mean,
            var,
            inv_std,
            gamma,
        };
        (y, stats)
    }
}

impl CustomOp3 for BatchNormTrain {
    fn name(&self) -> &'static str {
        "batch-norm-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (y, stats) = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(g), CpuStorage::F32(b)) => {
                let (y, s) = self.forward(slice(x, l1)?, slice(g, l2)?, slice(b, l3)?);
                (CpuStorage::F32(y), s)
            }
            (CpuStorage::F64(x), CpuStorage::F64(g), CpuStorage::F64(b)) => {
                let (y, s) = self.forward(slice(x, l1)?, slice(g, l2)?, slice(b, l3)?);
                (CpuStorage::F64(y), s)
            }
            _ => candle_core::bail!("fused batch norm supports f32 and f64"),
        };
        match self.stats.lock() {
            Ok(mut slot) => *slot = Some(stats),
            Err(_) => candle_core::bail!("batch norm: statistics lock poisoned"),
        }
        Ok((y, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        _gamma: &Tensor,
        _beta: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (p, c) = x.dims2()?;
        let packed = x.apply_op3(
            &grad.contiguous()?,
            y,
            BatchNormBwd {
                relu: self.relu,
                stats: self.stats.clone(),
            },
        )?;
        // packed (P + 2, C): dx, then dγ and dβ as two more rows
        let dx = packed.narrow(0, 0, p)?;
        let dgamma = packed.narrow(0, p, 1)?.reshape(c)?;
        let dbeta = packed.narrow(0, p + 1, 1)?.reshape(c)?;
        Ok((Some(dx), Some(dgamma), Some(dbeta)))
    }
}

/// (x, ∂L/∂y, y) → (P + 2, C): ∂L/∂x, then ∂L/∂γ and ∂L/∂β as two more rows.
struct BatchNormBwd {
    relu: bool,
    stats: Arc<Mutex<Option<Stats>>>,
}

impl BatchNormBwd {
    fn backward<T: Real>(&self, s: &Stats, x: &[T], grad: &[T], y: &[T]) -> Vec<T> {
        let c = s.mean.len();
        let p = (x.len() / c).max(1);
        // the ReLU's mask, then Σ g and Σ g (x − μ) per channel
        let mut g: Vec<T> = Vec::with_capacity(x.len());
        if self.relu {
            g.extend(
                grad.iter()
                    .zip(y)
                    .map(|(&d, &v)| if v > T::ZERO { d } else { T::ZERO }),
            );
        } else {
            g.extend_from_slice(grad);
        }
        let mut sum_g = vec![0f64; c];
        let mut sum_gx = vec![0f64; c];
        for (gr, xr) in g.chunks_exact(c).zip(x.chunks_exact(c)) {
            for k in 0..c {
                let gi = gr[k].f64();
                sum_g[k] += gi;
                sum_gx[k] += gi * (xr[k].f64() - s.mean[k]);
            }
        }
        // dβ = Σ g, dγ = Σ g x̂; dx = γ/σ · (g − dβ/P − x̂ dγ/P) = a g + b x + c0 per channel
        let pf = p as f64;
        let dbeta = sum_g;
        let dgamma: Vec<f64> = (0..c).map(|k| sum_gx[k] * s.inv_std[k]).collect();
        let (mut a, mut b, mut c0) = (Vec::new(), Vec::new(), Vec::new());
        for k in 0..c {
            let gs = s.gamma[k] * s.inv_std[k];
            let bk = -gs * s.inv_std[k] * dgamma[k] / pf;
            a.push(T::of(gs));
            b.push(T::of(bk));
            c0.push(T::of(-bk * s.mean[k] - gs * dbeta[k] / pf));
        }
        let mut out = Vec::with_capacity((p + 2) * c);
        for (gr, xr) in g.chunks_exact(c).zip(x.chunks_exact(c)) {
            for k in 0..c {
                out.push(a[k] * gr[k] + b[k] * xr[k] + c0[k]);
            }
        }
        out.extend(dgamma.iter().map(|&v| T::of(v)));
        out.extend(dbeta.iter().map(|&v| T::of(v)));
        out
    }
}

impl CustomOp3 for BatchNormBwd {
    fn name(&self) -> &'static str {
        "batch-norm-train-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let guard = match self.stats.lock() {
            Ok(g) => g,
            Err(_) => candle_core::bail!("batch norm: statistics lock poisoned"),
        };
        let Some(s) = guard.as_ref() else {
            candle_core::bail!("batch norm backward before its forward")
        };
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(g), CpuStorage::F32(y)) => {
                CpuStorage::F32(self.backward(s, slice(x, l1)?, slice(g, l2)?, slice(y, l3)?))
            }
            (CpuStorage::F64(x), CpuStorage::F64(g), CpuStorage::F64(y)) => {
                CpuStorage::F64(self.backward(s, slice(x, l1)?, slice(g, l2)?, slice(y, l3)?))
            }
            _ => candle_core::bail!("fused batch norm supports f32 and f64"),
        };
        let (p, c) = l1.shape().dims2()?;
        Ok((out, Shape::from((p + 2, c))))
    }
}
