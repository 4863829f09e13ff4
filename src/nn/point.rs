//! Point-set blocks: shared MLP / PointNet (3-D or 2-D input), and PointNet++ set abstraction (farthest point
//! sampling, ball query, grouping) and feature propagation (3-NN inverse-distance interpolation).

use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};

use super::batch_norm::batch_norm_rows;
use super::ops::{add_bias, max_points};
use crate::{Error, Result};

mod pointnet2;
pub use pointnet2::*;

/// Order of BatchNorm and ReLU in a [`SharedMlp`] layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MlpOrder {
    /// `Linear/Conv1d → BN → ReLU` (GarmentTracking's MLP_V2 / MiniPointNet).
    BnRelu,
    /// `Linear → ReLU → BN` (GarmentNets' PyG MLPs).
    ReluBn,
}

/// A per-point MLP on the last axis of (..., C) tensors (Conv1d k1 ≡ Linear per point), with BatchNorm over
/// all points. Layer `i` has `layers.{i}.weight` (out, in), `layers.{i}.bias` (out) and `layers.{i}.bn.*`.
///
/// ```
/// use candle_core::{DType, Device, Tensor};
/// use candle_nn::{VarBuilder, VarMap};
/// use gaptdar::nn::point::{MlpOrder, SharedMlp};
/// let vm = VarMap::new();
/// let mlp = SharedMlp::new(&[3, 16, 8], MlpOrder::BnRelu, true, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
/// let x = Tensor::zeros((2, 100, 3), DType::F32, &Device::Cpu).unwrap();
/// assert_eq!(mlp.forward_t(&x, false).unwrap().dims(), &[2, 100, 8]);
/// ```
#[derive(Debug, Clone)]
pub struct SharedMlp {
    layers: Vec<(Tensor, Tensor, Option<candle_nn::BatchNorm>)>,
    order: MlpOrder,
}

impl SharedMlp {
    /// `channels = [in, h1, ..., out]`; `plain_last`: the last layer is a bare linear map (no BN/ReLU).
    pub fn new(
        channels: &[usize],
        order: MlpOrder,
        plain_last: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::build(channels, order, plain_last, false, vb)
    }

    /// As [`SharedMlp::new`] with a plain last layer whose weight and bias start at zero, so that a freshly
    /// initialised block outputs exactly zero (a residual head that starts at its prior). Loading ignores it.
    pub fn new_zero_last(channels: &[usize], order: MlpOrder, vb: VarBuilder) -> Result<Self> {
        Self::build(channels, order, true, true, vb)
    }

    fn build(
        channels: &[usize],
        order: MlpOrder,
        plain_last: bool,
        zero_last: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        if channels.len() < 2 || channels.contains(&0) {
            return Err(Error::Config(format!("bad MLP channels {channels:?}")));
        }
        let n = channels.len() - 1;
        let mut layers = Vec::with_capacity(n);
        for i in 0..n {
            let (cin, cout) = (channels[i], channels[i + 1]);
            let vb = vb.pp(format!("layers.{i}"));
            let bound = 1.0 / (cin as f64).sqrt();
            let init = if zero_last && i == n - 1 {
                Init::Const(0.0)
            } else {
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                }
            };
            let w = vb.get_with_hints((cout, cin), "weight", init)?;
            let b = vb.get_with_hints(cout, "bias", init)?;
            let bn = if plain_last && i == n - 1 {
                None
            } else {
                Some(candle_nn::batch_norm(cout, 1e-5, vb.pp("bn"))?)
            };
            layers.push((w, b, bn));
        }
        Ok(Self { layers, order })
    }

    /// Output channels.
    pub fn out_channels(&self) -> usize {
        self.layers.last().map_or(0, |l| l.1.dim(0).unwrap_or(0))
    }

    /// Applies layer `i` only (for taking intermediate point features).
    pub fn layer_t(&self, i: usize, x: &Tensor, train: bool) -> Result<Tensor> {
        let (w, b, bn) = self
            .layers
            .get(i)
            .ok_or_else(|| Error::invalid(format!("MLP has no layer {i}")))?;
        let dims = x.dims().to_vec();
        let c = *dims
            .last()
            .ok_or_else(|| Error::invalid("MLP input must have rank ≥ 1"))?;
        // (..., C) -> (P, C)
        let flat = x.reshape(((), c))?;
        let y = add_bias(&flat.matmul(&w.t()?)?, b)?;
        let y = match bn {
            None => y,
            Some(bn) => match self.order {
                MlpOrder::BnRelu => batch_norm_rows(bn, &y, train, true)?,
                MlpOrder::ReluBn => batch_norm_rows(bn, &y.relu()?, train, false)?,
            },
        };
        let mut out = dims;
        *out.last_mut().unwrap_or(&mut 0) = y.dim(1)?;
        Ok(y.reshape(out)?)
    }

    /// All layers.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut h = x.clone();
        for i in 0..self.layers.len() {
            h = self.layer_t(i, &h, train)?;
        }
        Ok(h)
    }
}

/// PointNet: a [`SharedMlp`] followed by a max over the points, for (B, N, C) sets of any input dimension (use
/// `in = 2` for the 2-D PointNet over (N, 2) plane coordinates). Returns the global (B, C') and the point-wise
/// feature after the first layer (B, N, C1), as GarmentTracking's MiniPointNet.
#[derive(Debug, Clone)]
pub struct PointNet {
    mlp: SharedMlp,
    last_bn: Option<candle_nn::BatchNorm>,
}

impl PointNet {
    /// `channels = [in, ..., out]`; BN → ReLU on every layer but the last (MiniPointNet).
    pub fn new(channels: &[usize], vb: VarBuilder) -> Result<Self> {
        Self::with_last_bn(channels, false, vb)
    }

    /// As [`PointNet::new`]; with `last_bn` the last layer is followed by a BatchNorm (no ReLU,
    /// `layers.{last}.bn.*`), as the released `MiniPointNetfeat`'s `bn3(conv3(x))`.
    pub fn with_last_bn(channels: &[usize], last_bn: bool, vb: VarBuilder) -> Result<Self> {
        let last = channels.len().saturating_sub(2);
        let bn = if last_bn {
            let c = *channels.last().unwrap_or(&0);
            Some(candle_nn::batch_norm(
                c,
                1e-5,
                vb.pp(format!("layers.{last}.bn")),
            )?)
        } else {
            None
        };
        Ok(Self {
            mlp: SharedMlp::new(channels, MlpOrder::BnRelu, true, vb)?,
            last_bn: bn,
        })
    }

    /// (global (B, C'), point features after layer 1 (B, N, C1)).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let p1 = self.mlp.layer_t(0, x, train)?;
        let mut h = p1.clone();
        for i in 1..self.mlp.layers.len() {
            h = self.mlp.layer_t(i, &h, train)?;
        }
        if let Some(bn) = &self.last_bn {
            // (B, N, C) -> (B·N, C) for the BatchNorm over all points
            let dims = h.dims().to_vec();
            let c = *dims.last().unwrap_or(&0);
            h = batch_norm_rows(bn, &h.reshape(((), c))?, train, false)?.reshape(dims)?;
        }
        Ok((max_points(&h)?, p1))
    }
}

/// A [`SharedMlp`] in inference mode with every BatchNorm folded into a neighbouring linear map: each layer is
/// `x · Wᵀ + b`, then a ReLU or nothing. With `BnRelu` the BatchNorm scales its own layer's rows; with `ReluBn`
/// it follows the ReLU and folds into the next layer's columns (a last `ReluBn` layer keeps a diagonal map of its
/// own). The same maps as [`SharedMlp::forward_t`] with `train = false`, to rounding; made for dense decoders
/// that read millions of queries per frame (GarmentNets' winding-number grid), where the BatchNorm's broadcasts
/// cost more than the layers' GEMMs. Built from the running statistics at the time of the call.
///
/// ```
/// use candle_core::{DType, Device, Tensor};
/// use candle_nn::{VarBuilder, VarMap};
/// use gaptdar::nn::point::{MlpOrder, SharedMlp};
/// let vm = VarMap::new();
/// let mlp = SharedMlp::new(&[3, 16, 1], MlpOrder::ReluBn, true, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
/// let x = Tensor::ones((5, 3), DType::F32, &Device::Cpu).unwrap();
/// let folded = mlp.folded().unwrap().forward(&x).unwrap();
/// let plain = mlp.forward_t(&x, false).unwrap();
/// let gap = (folded - plain).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
/// assert!(gap < 1e-5);
/// ```
#[derive(Debug, Clone)]
pub struct FoldedMlp {
    /// (Wᵀ (in, out), bias (1, out), ReLU after the map)
    layers: Vec<(Tensor, Tensor, bool)>,
    /// The same maps on the host, f32: (Wᵀ row-major (in, out), bias, in, ReLU after), for
    /// [`FoldedMlp::forward_rows_after_affine`]
    host: Vec<(Vec<f32>, Vec<f32>, usize, bool)>,
}

/// A BatchNorm in inference mode as `a ⊙ x + c` (f64, per channel).
fn batch_norm_affine(bn: &candle_nn::BatchNorm) -> Result<(Vec<f64>, Vec<f64>)> {
    let host =
        |t: &Tensor| -> Result<Vec<f64>> { Ok(t.to_dtype(candle_core::DType::F64)?.to_vec1()?) };
    let mean = host(bn.running_mean())?;
    let var = host(bn.running_var())?;
    let (gamma, beta) = match bn.weight_and_bias() {
        Some((w, b)) => (host(w)?, host(b)?),
        None => (vec![1.0; mean.len()], vec![0.0; mean.len()]),
    };
    let a: Vec<f64> = var
        .iter()
        .zip(&gamma)
        .map(|(v, g)| g / (v + bn.eps()).sqrt())
        .collect();
    let c = beta
        .iter()
        .zip(&mean)
        .zip(&a)
        .map(|((b, m), a)| b - m * a)
        .collect();
    Ok((a, c))
}

impl SharedMlp {
    /// This MLP's inference-mode maps with the BatchNorms folded in ([`FoldedMlp`]).
    pub fn folded(&self) -> Result<FoldedMlp> {
        let host = |t: &Tensor| -> Result<Vec<f64>> {
            Ok(t.to_dtype(candle_core::DType::F64)?
                .flatten_all()?
                .to_vec1()?)
        };
        // (W (out, in) row-major, b, relu) in f64; `pending`: the previous layer's BatchNorm after its ReLU
        let mut maps: Vec<(Vec<f64>, Vec<f64>, usize, bool)> = Vec::new();
        let mut pending: Option<(Vec<f64>, Vec<f64>)> = None;
        for (w, b, bn) in &self.layers {
            let (cout, cin) = w.dims2()?;
            let (mut w, mut b) = (host(w)?, host(b)?);
            if let Some((a, c)) = pending.take() {
                // W (a ⊙ x + c) + b = (W diag a) x + (W c + b)
                for o in 0..cout {
                    let row = &mut w[o * cin..(o + 1) * cin];
                    b[o] += row.iter().zip(&c).map(|(w, c)| w * c).sum::<f64>();
                    row.iter_mut().zip(&a).for_each(|(w, a)| *w *= a);
                }
            }
            let relu = match (bn, self.order) {
                (None, _) => false,
                (Some(bn), MlpOrder::BnRelu) => {
                    // a ⊙ (W x + b) + c
                    let (a, c) = batch_norm_affine(bn)?;
                    for o in 0..cout {
                        w[o * cin..(o + 1) * cin]
                            .iter_mut()
                            .for_each(|w| *w *= a[o]);
                        b[o] = a[o] * b[o] + c[o];
                    }
                    true
                }
                (Some(bn), MlpOrder::ReluBn) => {
                    pending = Some(batch_norm_affine(bn)?);
                    true
                }
            };
            maps.push((w, b, cin, relu));
        }
        if let Some((a, c)) = pending {
            // the last layer's BatchNorm as a diagonal map of its own
            let n = a.len();
            let mut w = vec![0.0; n * n];
            (0..n).for_each(|i| w[i * n + i] = a[i]);
            maps.push((w, c, n, false));
        }
        let dev = self.layers.first().map(|l| l.0.device().clone());
        let dev = dev.ok_or_else(|| Error::invalid("MLP has no layers"))?;
        let dt = self.layers[0].0.dtype();
        let host = maps
            .iter()
            .map(|(w, b, cin, relu)| {
                let cout = b.len();
                let wt = (0..cin * cout)
                    .map(|k| w[(k % cout) * cin + k / cout] as f32)
                    .collect();
                (wt, b.iter().map(|&v| v as f32).collect(), *cin, *relu)
            })
            .collect();
        let layers = maps
            .into_iter()
            .map(|(w, b, cin, relu)| {
                let cout = b.len();
                let w = Tensor::from_vec(w, (cout, cin), &dev)?.t()?.contiguous()?;
                let b = Tensor::from_vec(b, (1, cout), &dev)?;
                Ok((w.to_dtype(dt)?, b.to_dtype(dt)?, relu))
            })
            .collect::<Result<_>>()?;
        Ok(FoldedMlp { layers, host })
    }
}

impl FoldedMlp {
    /// Number of maps (the MLP's layers, plus one when a last `ReluBn` BatchNorm stands alone).
    pub fn len(&self) -> usize {
        self.layers.len()
    }

    /// Whether there are no maps (never, for a folded [`SharedMlp`]).
    pub fn is_empty(&self) -> bool {
        self.layers.is_empty()
    }

    /// Map `i`'s affine part, `x · Wᵀ + b`, before its ReLU: (P, in) → (P, out).
    pub fn affine(&self, i: usize, x: &Tensor) -> Result<Tensor> {
        let (w, b, _) = self
            .layers
            .get(i)
            .ok_or_else(|| Error::invalid(format!("folded MLP has no map {i}")))?;
        Ok(x.matmul(w)?.broadcast_add(b)?)
    }

    /// From map `i`'s affine output (P, out_i): its ReLU, then maps `i + 1 ..` → (P, out).
    pub fn forward_after_affine(&self, i: usize, pre: &Tensor) -> Result<Tensor> {
        let relu = self
            .layers
            .get(i)
            .ok_or_else(|| Error::invalid(format!("folded MLP has no map {i}")))?
            .2;
        let mut h = if relu { pre.relu()? } else { pre.clone() };
        for j in i + 1..self.layers.len() {
            h = self.affine(j, &h)?;
            if self.layers[j].2 {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    /// [`FoldedMlp::forward_after_affine`] on host rows: `pre` holds P rows of map `i`'s affine output
    /// (row-major, out_i wide; overwritten), the result P rows of the last map's. Blocks of rows run on rayon's
    /// threads, each block's maps as one single-threaded GEMM over the bias, so the hidden activations stay in
    /// cache and no element-wise pass runs on one core (f32 CPU only; the GEMMs sum in their own order).
    pub fn forward_rows_after_affine(&self, i: usize, pre: &mut [f32]) -> Result<Vec<f32>> {
        use rayon::prelude::*;
        const BLOCK: usize = 512;
        let width = self
            .host
            .get(i)
            .ok_or_else(|| Error::invalid(format!("folded MLP has no map {i}")))?
            .1
            .len();
        if !pre.len().is_multiple_of(width) {
            return Err(Error::invalid(format!(
                "folded MLP: {} values are not rows of map {i}'s {width} outputs",
                pre.len()
            )));
        }
        let out_width = self.host.last().map_or(width, |m| m.1.len());
        let rows = pre.len() / width;
        let mut out = vec![0f32; rows * out_width];
        let relu_first = self.host[i].3;
        pre.par_chunks_mut(BLOCK * width)
            .zip(out.par_chunks_mut(BLOCK * out_width))
            .for_each(|(h0, dst)| {
                let m = h0.len() / width;
                if relu_first {
                    h0.iter_mut().for_each(|v| *v = v.max(0.0));
                }
                let mut h: Vec<f32> = Vec::new();
                let mut next: Vec<f32> = Vec::new();
                for (j, (wt, bias, cin, relu)) in self.host.iter().enumerate().skip(i + 1) {
                    let n = bias.len();
                    next.clear();
                    (0..m).for_each(|_| next.extend_from_slice(bias));
                    let lhs = if j == i + 1 { &h0[..] } else { &h[..] };
                    // SAFETY: lhs is m × cin and wt cin × n, both row-major and contiguous; next is m × n.
                    unsafe {
                        super::sparse::ops::gemm_into(
                            &mut next,
                            true,
                            m,
                            n,
                            *cin,
                            super::sparse::ops::Mat {
                                ptr: lhs.as_ptr(),
                                rs: *cin as isize,
                                cs: 1,
                            },
                            super::sparse::ops::Mat {
                                ptr: wt.as_ptr(),
                                rs: n as isize,
                                cs: 1,
                            },
                        );
                    }
                    if *relu {
                        next.iter_mut().for_each(|v| *v = v.max(0.0));
                    }
                    std::mem::swap(&mut h, &mut next);
                }
                if self.host.len() == i + 1 {
                    dst.copy_from_slice(h0);
                } else {
                    dst.copy_from_slice(&h);
                }
            });
        Ok(out)
    }

    /// All maps: (P, in) → (P, out).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_after_affine(0, &self.affine(0, x)?)
    }
}
