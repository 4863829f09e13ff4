//! Point-set blocks: shared MLP / PointNet (3-D or 2-D input), and PointNet++ set abstraction (farthest point
//! sampling, ball query, grouping) and feature propagation (3-NN inverse-distance interpolation).

use candle_core::{ModuleT, Tensor};
use candle_nn::{Init, VarBuilder};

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
                MlpOrder::BnRelu => bn.forward_t(&y, train)?.relu()?,
                MlpOrder::ReluBn => bn.forward_t(&y.relu()?, train)?,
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
            h = bn.forward_t(&h.reshape(((), c))?, train)?.reshape(dims)?;
        }
        Ok((max_points(&h)?, p1))
    }
}
