//! BatchNorm in training mode (optionally followed by a ReLU) as one CPU op with its own backward.
//!
//! candle's `BatchNorm::forward_train` runs about ten tensor ops (a transposed copy, two means, broadcasts, the
//! affine map) and its backward about twice as many, each a pass over the (rows, C) features with a fresh buffer:
//! ≈ 15 % of a GarmentTracking `tiny()` training step (docs/benchmarks.md, "Fused BatchNorm"). This op makes three
//! passes forward and two backward, and updates the running statistics as candle does. Inference, other devices
//! and batches of one row keep candle's ops.

use std::sync::{Arc, Mutex};

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor, Var, WithDType};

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

fn slice<'a, T>(v: &'a [T], l: &Layout) -> candle_core::Result<&'a [T]> {
    super::contiguous_slice(v, l, "fused batch norm")
}

/// f32 or f64 only (candle's other float types are not run here).
fn check_float(dtype: DType) -> candle_core::Result<()> {
    if !matches!(dtype, DType::F32 | DType::F64) {
        candle_core::bail!("fused batch norm supports f32 and f64, got {dtype:?}")
    }
    Ok(())
}

/// Per-channel mean and biased variance of (P, C) rows, two passes in f64.
fn moments<T: WithDType>(x: &[T], c: usize) -> (Vec<f64>, Vec<f64>) {
    let p = (x.len() / c).max(1) as f64;
    let mut mean = vec![0f64; c];
    for row in x.chunks_exact(c) {
        mean.iter_mut().zip(row).for_each(|(m, v)| *m += v.to_f64());
    }
    mean.iter_mut().for_each(|m| *m /= p);
    let mut var = vec![0f64; c];
    for row in x.chunks_exact(c) {
        for ((s, v), m) in var.iter_mut().zip(row).zip(&mean) {
            let d = v.to_f64() - m;
            *s += d * d;
        }
    }
    var.iter_mut().for_each(|s| *s /= p);
    (mean, var)
}

impl BatchNormTrain {
    fn forward<T: WithDType>(&self, x: &[T], gamma: &[T], beta: &[T]) -> (Vec<T>, Stats) {
        let c = gamma.len();
        let (mean, var) = moments(x, c);
        let inv_std: Vec<f64> = var.iter().map(|v| 1.0 / (v + self.eps).sqrt()).collect();
        let gamma: Vec<f64> = gamma.iter().map(|g| g.to_f64()).collect();
        // y = x · scale + shift per channel, scale = γ / σ, shift = β − μ · scale
        let scale: Vec<T> = (0..c).map(|k| T::from_f64(gamma[k] * inv_std[k])).collect();
        let shift: Vec<T> = (0..c)
            .map(|k| T::from_f64(beta[k].to_f64() - mean[k] * gamma[k] * inv_std[k]))
            .collect();
        let zero = T::zero();
        let mut y = Vec::with_capacity(x.len());
        for row in x.chunks_exact(c) {
            let out = row
                .iter()
                .zip(&scale)
                .zip(&shift)
                .map(|((&v, &a), &b)| v * a + b);
            if self.relu {
                y.extend(out.map(|v| if v > zero { v } else { zero }));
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
        check_float(s1.dtype())?;
        fn run<T: WithDType>(
            op: &BatchNormTrain,
            (s1, l1): (&CpuStorage, &Layout),
            (s2, l2): (&CpuStorage, &Layout),
            (s3, l3): (&CpuStorage, &Layout),
        ) -> candle_core::Result<(CpuStorage, Stats)> {
            let x = slice(T::cpu_storage_as_slice(s1)?, l1)?;
            let g = slice(T::cpu_storage_as_slice(s2)?, l2)?;
            let b = slice(T::cpu_storage_as_slice(s3)?, l3)?;
            let (y, stats) = op.forward(x, g, b);
            Ok((T::to_cpu_storage_owned(y), stats))
        }
        let args = ((s1, l1), (s2, l2), (s3, l3));
        let (y, stats) = match s1.dtype() {
            DType::F32 => run::<f32>(self, args.0, args.1, args.2)?,
            _ => run::<f64>(self, args.0, args.1, args.2)?,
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
    fn backward<T: WithDType>(&self, s: &Stats, x: &[T], grad: &[T], y: &[T]) -> Vec<T> {
        let c = s.mean.len();
        let p = (x.len() / c).max(1);
        // the ReLU's mask, then Σ g and Σ g (x − μ) per channel
        let zero = T::zero();
        let mut g: Vec<T> = Vec::with_capacity(x.len());
        if self.relu {
            g.extend(
                grad.iter()
                    .zip(y)
                    .map(|(&d, &v)| if v > zero { d } else { zero }),
            );
        } else {
            g.extend_from_slice(grad);
        }
        let mut sum_g = vec![0f64; c];
        let mut sum_gx = vec![0f64; c];
        for (gr, xr) in g.chunks_exact(c).zip(x.chunks_exact(c)) {
            for k in 0..c {
                let gi = gr[k].to_f64();
                sum_g[k] += gi;
                sum_gx[k] += gi * (xr[k].to_f64() - s.mean[k]);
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
            a.push(T::from_f64(gs));
            b.push(T::from_f64(bk));
            c0.push(T::from_f64(-bk * s.mean[k] - gs * dbeta[k] / pf));
        }
        let mut out = Vec::with_capacity((p + 2) * c);
        for (gr, xr) in g.chunks_exact(c).zip(x.chunks_exact(c)) {
            for k in 0..c {
                out.push(a[k] * gr[k] + b[k] * xr[k] + c0[k]);
            }
        }
        out.extend(dgamma.iter().map(|&v| T::from_f64(v)));
        out.extend(dbeta.iter().map(|&v| T::from_f64(v)));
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
        check_float(s1.dtype())?;
        fn run<T: WithDType>(
            op: &BatchNormBwd,
            s: &Stats,
            (s1, l1): (&CpuStorage, &Layout),
            (s2, l2): (&CpuStorage, &Layout),
            (s3, l3): (&CpuStorage, &Layout),
        ) -> candle_core::Result<CpuStorage> {
            let x = slice(T::cpu_storage_as_slice(s1)?, l1)?;
            let g = slice(T::cpu_storage_as_slice(s2)?, l2)?;
            let y = slice(T::cpu_storage_as_slice(s3)?, l3)?;
            Ok(T::to_cpu_storage_owned(op.backward(s, x, g, y)))
        }
        let args = ((s1, l1), (s2, l2), (s3, l3));
        let out = match s1.dtype() {
            DType::F32 => run::<f32>(self, s, args.0, args.1, args.2)?,
            _ => run::<f64>(self, s, args.0, args.1, args.2)?,
        };
        let (p, c) = l1.shape().dims2()?;
        Ok((out, Shape::from((p + 2, c))))
    }
}
