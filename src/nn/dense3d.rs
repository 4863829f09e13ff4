//! Dense 3D ops candle lacks (conv3d, max-pool, nearest upsampling), a hand-written GroupNorm, and the
//! pytorch-3dunet `UNet3D` used by GarmentNets and GarmentTracking.

use candle_core::{Module, Tensor, D};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use super::ops::channel_affine;
use crate::{Error, Result};

/// Stride-1 3D cross-correlation of `x` (B, C, D, H, W) with `w` (O, C, kd, kh, kw), zero padding `pad` on every
/// side. Differentiable in `x` and `w`. On the CPU (f32/f64, cubic kernel) it runs a fused GEMM-per-tap kernel on
/// a channels-last copy, as on CUDA tensors with the `cuda` feature (cuBLAS); elsewhere [`conv3d_composed`].
///
/// ```
/// use candle_core::{DType, Device, Tensor};
/// let x = Tensor::ones((1, 2, 4, 4, 4), DType::F32, &Device::Cpu).unwrap();
/// let w = Tensor::ones((3, 2, 3, 3, 3), DType::F32, &Device::Cpu).unwrap();
/// let y = gaptdar::nn::dense3d::conv3d(&x, &w, 1).unwrap();
/// assert_eq!(y.dims(), &[1, 3, 4, 4, 4]);
/// // an interior site sees all 27 taps of both channels
/// assert_eq!(y.get(0).unwrap().get(0).unwrap().get(1).unwrap().get(1).unwrap().get(1).unwrap().to_scalar::<f32>().unwrap(), 54.0);
/// ```
pub fn conv3d(x: &Tensor, w: &Tensor, pad: usize) -> Result<Tensor> {
    let (_, c, d, h, wd) = x.dims5()?;
    let (_, wc, kd, kh, kw) = w.dims5()?;
    let fused = (x.device().is_cpu() || x.device().is_cuda())
        && matches!(x.dtype(), candle_core::DType::F32 | candle_core::DType::F64)
        && x.dtype() == w.dtype()
        && kd == kh
        && kh == kw;
    if !fused || wc != c || d + 2 * pad < kd || h + 2 * pad < kh || wd + 2 * pad < kw {
        return conv3d_composed(x, w, pad);
    }
    // (B, C, D, H, W) -> (B, D+2p, H+2p, W+2p, C), channels last, zero padded
    let xcl = x
        .permute((0, 2, 3, 4, 1))?
        .pad_with_zeros(1, pad, pad)?
        .pad_with_zeros(2, pad, pad)?
        .pad_with_zeros(3, pad, pad)?
        .contiguous()?;
    let y = xcl.apply_op2(&w.contiguous()?, super::conv3d_cpu::Conv3dValid)?;
    // (B, D', H', W', O) -> (B, O, D', H', W')
    Ok(y.permute((0, 4, 1, 2, 3))?)
}

/// [`conv3d`] composed from candle ops (any device): `kd` conv2d calls with the depth folded into the batch.
pub fn conv3d_composed(x: &Tensor, w: &Tensor, pad: usize) -> Result<Tensor> {
    let (b, c, d, h, wd) = x.dims5()?;
    let (o, wc, kd, kh, kw) = w.dims5()?;
    if wc != c {
        return Err(Error::invalid(format!(
            "conv3d: input has {c} channels, weight {wc}"
        )));
    }
    if d + 2 * pad < kd || h + 2 * pad < kh || wd + 2 * pad < kw {
        return Err(Error::invalid(
            "conv3d: kernel larger than the padded input",
        ));
    }
    let d_out = d + 2 * pad - kd + 1;
    // (B, C, D+2p, H, W) -> (B, D+2p, C, H, W)
    let xp = x
        .pad_with_zeros(2, pad, pad)?
        .permute((0, 2, 1, 3, 4))?
        .contiguous()?;
    let mut acc: Option<Tensor> = None;
    for i in 0..kd {
        // (B, D_out, C, H, W) -> (B·D_out, C, H, W)
        let xi = xp.narrow(1, i, d_out)?.reshape((b * d_out, c, h, wd))?;
        // (O, C, kh, kw)
        let wi = w.narrow(2, i, 1)?.squeeze(2)?;
        let yi = xi.conv2d(&wi, pad, 1, 1, 1)?;
        acc = Some(match acc {
            None => yi,
            Some(a) => (a + yi)?,
        });
    }
    let y = acc.ok_or_else(|| Error::invalid("conv3d: empty kernel"))?;
    let (_, _, ho, wo) = y.dims4()?;
    // (B·D_out, O, H', W') -> (B, D_out, O, H', W') -> (B, O, D_out, H', W')
    Ok(y.reshape((b, d_out, o, ho, wo))?.permute((0, 2, 1, 3, 4))?)
}

/// Max pooling with kernel = stride = 2 over (B, C, D, H, W); even sizes required. The gradient goes to the
/// maximum (candle's `max` backward; tied maxima each receive it).
pub fn max_pool3d_2(x: &Tensor) -> Result<Tensor> {
    let (b, c, d, h, w) = x.dims5()?;
    if !d.is_multiple_of(2) || !h.is_multiple_of(2) || !w.is_multiple_of(2) {
        return Err(Error::invalid(format!(
            "max_pool3d_2 needs even sizes, got {:?}",
            x.dims()
        )));
    }
    // (B·C, D/2, 2, H/2, 2, W/2, 2): rank 7 needs a Vec shape
    let y = x.reshape(vec![b * c, d / 2, 2, h / 2, 2, w / 2, 2])?;
    let y = y.max(6)?.max(4)?.max(2)?;
    Ok(y.reshape((b, c, d / 2, h / 2, w / 2))?)
}

/// Nearest-neighbour resize of (B, C, D, H, W) to `size` with torch's rule `src = floor(dst · in / out)`.
pub fn upsample_nearest3d(x: &Tensor, size: (usize, usize, usize)) -> Result<Tensor> {
    let (_, _, d, h, w) = x.dims5()?;
    let mut y = x.clone();
    for (dim, (n_in, n_out)) in [(2, (d, size.0)), (3, (h, size.1)), (4, (w, size.2))] {
        if n_out == 0 {
            return Err(Error::invalid("upsample to a zero size"));
        }
        if n_in == n_out {
            continue;
        }
        let ids: Vec<u32> = (0..n_out)
            .map(|i| ((i * n_in) / n_out).min(n_in - 1) as u32)
            .collect();
        let ids = Tensor::from_vec(ids, n_out, x.device())?;
        y = y.index_select(&ids, dim)?;
    }
    Ok(y)
}

/// Group normalisation over (B, C, ...) written with plain differentiable ops (biased variance, like torch).
/// Parameters `weight`, `bias` (C).
#[derive(Debug, Clone)]
pub struct GroupNorm {
    weight: Tensor,
    bias: Tensor,
    groups: usize,
    eps: f64,
}

impl GroupNorm {
    /// `groups` must divide `channels`.
    pub fn new(groups: usize, channels: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        if groups == 0 || !channels.is_multiple_of(groups) {
            return Err(Error::Config(format!(
                "GroupNorm: {groups} groups do not divide {channels} channels"
            )));
        }
        Ok(Self {
            weight: vb.get_with_hints(channels, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(channels, "bias", Init::Const(0.0))?,
            groups,
            eps,
        })
    }
}

impl Module for GroupNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dims = x.dims().to_vec();
        if dims.len() < 3 {
            candle_core::bail!("GroupNorm needs (B, C, ...), got {dims:?}");
        }
        let (b, c) = (dims[0], dims[1]);
        // (B, G, C/G · spatial)
        let xg = x.reshape((b, self.groups, ()))?;
        let mean = xg.mean_keepdim(D::Minus1)?;
        let xc = xg.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let xn = xc
            .broadcast_div(&(var + self.eps)?.sqrt()?)?
            .reshape(dims.as_slice())?;
        debug_assert_eq!(self.weight.dim(0).ok(), Some(c));
        channel_affine(&xn, Some(&self.weight), Some(&self.bias)).map_err(candle_core::Error::wrap)
    }
}

/// A 3D convolution layer (O, C, k, k, k), stride 1, padding `k / 2`, optional bias.
#[derive(Debug, Clone)]
pub struct Conv3d {
    weight: Tensor,
    bias: Option<Tensor>,
    pad: usize,
}

impl Conv3d {
    /// `cin → cout`, odd kernel `k`; names `weight`, `bias`.
    pub fn new(cin: usize, cout: usize, k: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        if k.is_multiple_of(2) {
            return Err(Error::Config(format!("Conv3d kernel must be odd, got {k}")));
        }
        let fan_in = (cin * k * k * k) as f64;
        let bound = 1.0 / fan_in.sqrt();
        let weight = vb.get_with_hints(
            (cout, cin, k, k, k),
            "weight",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let bias = if bias {
            Some(vb.get_with_hints(
                cout,
                "bias",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?)
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            pad: k / 2,
        })
    }
}

impl Module for Conv3d {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let y = conv3d(x, &self.weight, self.pad).map_err(candle_core::Error::wrap)?;
        match &self.bias {
            None => Ok(y),
            Some(b) => channel_affine(&y, None, Some(b)).map_err(candle_core::Error::wrap),
        }
    }
}

/// pytorch-3dunet `SingleConv` with order `gcr`: GroupNorm (on the input) → Conv3d k3 (no bias) → ReLU.
#[derive(Debug, Clone)]
struct SingleConv {
    norm: GroupNorm,
    conv: Conv3d,
}

impl SingleConv {
    fn new(cin: usize, cout: usize, groups: usize, vb: VarBuilder) -> Result<Self> {
        // pytorch-3dunet: one group when the channels are fewer than the groups
        let g = if cin < groups { 1 } else { groups };
        Ok(Self {
            norm: GroupNorm::new(g, cin, 1e-5, vb.pp("groupnorm"))?,
            conv: Conv3d::new(cin, cout, 3, false, vb.pp("conv"))?,
        })
    }
}

impl Module for SingleConv {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.conv.forward(&self.norm.forward(x)?)?.relu()
    }
}

#[derive(Debug, Clone)]
struct DoubleConv {
    c1: SingleConv,
    c2: SingleConv,
}

impl DoubleConv {
    fn new(cin: usize, cout: usize, encoder: bool, groups: usize, vb: VarBuilder) -> Result<Self> {
        let mid = if encoder { (cout / 2).max(cin) } else { cout };
        let vb = vb.pp("basic_module");
        Ok(Self {
            c1: SingleConv::new(cin, mid, groups, vb.pp("SingleConv1"))?,
            c2: SingleConv::new(mid, cout, groups, vb.pp("SingleConv2"))?,
        })
    }
}

impl Module for DoubleConv {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.c2.forward(&self.c1.forward(x)?)
    }
}

/// Configuration of [`UNet3D`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UNet3DConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Width of the first level; level l has `f_maps · 2^l`.
    pub f_maps: usize,
    /// Number of levels (spatial size halves num_levels − 1 times).
    pub num_levels: usize,
    /// GroupNorm groups.
    pub num_groups: usize,
}

impl UNet3DConfig {
    /// GarmentNets / GarmentTracking: in 128, out 128, f_maps 32, 4 levels, 8 groups.
    pub fn paper() -> Self {
        Self {
            in_channels: 128,
            out_channels: 128,
            f_maps: 32,
            num_levels: 4,
            num_groups: 8,
        }
    }
    /// A small preset: in 32, out 32, f_maps 8, 3 levels, 4 groups.
    pub fn small() -> Self {
        Self {
            in_channels: 32,
            out_channels: 32,
            f_maps: 8,
            num_levels: 3,
            num_groups: 4,
        }
    }
}

/// pytorch-3dunet's `UNet3D` (`DoubleConv` blocks, order `gcr`, max-pool 2, nearest upsampling, concat
/// `[encoder, upsampled]`, final 1×1×1 conv with bias). Names: `encoders.{l}.basic_module.SingleConv{1,2}.
/// {groupnorm,conv}.*`, `decoders.{l}...`, `final_conv.{weight,bias}`.
///
/// ```
/// use candle_core::{DType, Device, Module, Tensor};
/// use candle_nn::{VarBuilder, VarMap};
/// use gaptdar::nn::dense3d::{UNet3D, UNet3DConfig};
/// let vm = VarMap::new();
/// let net = UNet3D::new(&UNet3DConfig::small(), VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
/// let x = Tensor::zeros((1, 32, 8, 8, 8), DType::F32, &Device::Cpu).unwrap();
/// assert_eq!(net.forward(&x).unwrap().dims(), &[1, 32, 8, 8, 8]);
/// ```
#[derive(Debug, Clone)]
pub struct UNet3D {
    encoders: Vec<DoubleConv>,
    decoders: Vec<DoubleConv>,
    final_conv: Conv3d,
}

impl UNet3D {
    /// Builds the network.
    pub fn new(cfg: &UNet3DConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.num_levels < 1 || cfg.f_maps == 0 {
            return Err(Error::Config(
                "UNet3D needs ≥ 1 level and f_maps > 0".into(),
            ));
        }
        let f: Vec<usize> = (0..cfg.num_levels).map(|l| cfg.f_maps << l).collect();
        let mut encoders = Vec::new();
        for l in 0..cfg.num_levels {
            let cin = if l == 0 { cfg.in_channels } else { f[l - 1] };
            encoders.push(DoubleConv::new(
                cin,
                f[l],
                true,
                cfg.num_groups,
                vb.pp(format!("encoders.{l}")),
            )?);
        }
        let mut decoders = Vec::new();
        for (i, l) in (0..cfg.num_levels - 1).rev().enumerate() {
            decoders.push(DoubleConv::new(
                f[l + 1] + f[l],
                f[l],
                false,
                cfg.num_groups,
                vb.pp(format!("decoders.{i}")),
            )?);
        }
        let final_conv = Conv3d::new(f[0], cfg.out_channels, 1, true, vb.pp("final_conv"))?;
        Ok(Self {
            encoders,
            decoders,
            final_conv,
        })
    }
}

impl Module for UNet3D {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut feats = Vec::new();
        let mut h = x.clone();
        for (l, enc) in self.encoders.iter().enumerate() {
            if l > 0 {
                h = max_pool3d_2(&h).map_err(candle_core::Error::wrap)?;
            }
            h = enc.forward(&h)?;
            feats.push(h.clone());
        }
        feats.pop();
        for dec in &self.decoders {
            let skip = feats
                .pop()
                .ok_or_else(|| candle_core::Error::Msg("UNet3D: missing skip".into()))?;
            let (_, _, d, hh, w) = skip.dims5()?;
            let up = upsample_nearest3d(&h, (d, hh, w)).map_err(candle_core::Error::wrap)?;
            h = dec.forward(&Tensor::cat(&[&skip, &up], 1)?)?;
        }
        self.final_conv.forward(&h)
    }
}
