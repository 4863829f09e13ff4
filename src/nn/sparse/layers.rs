//! Sparse layers: [`SparseConv3d`] (submanifold / strided), [`SparseConvTranspose3d`], [`SparseBatchNorm`].

use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};

use super::kmap::{Direction, KernelMap};
use super::ops::{sparse_conv, ConvPath};
use super::tensor::SparseTensor;
use crate::nn::batch_norm::batch_norm_rows;
use crate::nn::ops::add_bias;
use crate::{Error, Result};

fn conv_weight(cin: usize, cout: usize, kernel: usize, vb: &VarBuilder) -> Result<Tensor> {
    let kvol = kernel * kernel * kernel;
    // kaiming normal, fan_out, as FCGF initialises MinkowskiEngine convs
    let init = Init::Randn {
        mean: 0.0,
        stdev: (2.0 / (kvol * cout) as f64).sqrt(),
    };
    // MinkowskiEngine stores a (K, Cin, Cout) `kernel`, and (Cin, Cout) when K = 1 (see docs/nn.md)
    let w = if kvol == 1 {
        vb.get_with_hints((cin, cout), "kernel", init)?
            .reshape((1, cin, cout))?
    } else {
        vb.get_with_hints((kvol, cin, cout), "kernel", init)?
    };
    Ok(w)
}

fn check_kernel(kernel: usize) -> Result<()> {
    if matches!(kernel, 1 | 3 | 5 | 7) {
        Ok(())
    } else {
        Err(Error::Config(format!(
            "sparse kernel size must be 1, 3, 5 or 7, got {kernel}"
        )))
    }
}

/// A sparse 3D convolution, stride 1 (submanifold: output sites = input sites) or 2 (output sites
/// `unique(floor(c / 2))`, MinkowskiEngine's rule).
///
/// Weight `kernel` is (k³, Cin, Cout) (checkpoint name `<prefix>.kernel`), bias `<prefix>.bias` optional.
///
/// ```
/// use candle_core::{DType, Device, Tensor};
/// use candle_nn::{VarBuilder, VarMap};
/// use gaptdar::nn::sparse::{SparseConv3d, SparseTensor};
/// let vm = VarMap::new();
/// let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
/// let conv = SparseConv3d::new(4, 8, 3, 1, false, vb.pp("conv")).unwrap();
/// let x = SparseTensor::from_coords(
///     vec![[0, 0, 0, 0], [0, 1, 0, 0], [0, 5, 5, 5]],
///     Tensor::ones((3, 4), DType::F32, &Device::Cpu).unwrap(),
/// ).unwrap();
/// let y = conv.forward(&x).unwrap();
/// assert_eq!(y.features().dims(), &[3, 8]);
/// let down = SparseConv3d::new(8, 8, 3, 2, false, vb.pp("down")).unwrap().forward(&y).unwrap();
/// assert_eq!((down.len(), down.stride()), (2, 2));
/// ```
#[derive(Debug, Clone)]
pub struct SparseConv3d {
    weight: Tensor,
    bias: Option<Tensor>,
    kernel: usize,
    stride: usize,
    path: ConvPath,
}

impl SparseConv3d {
    /// `cin → cout` with kernel size 1/3/5/7 and stride 1 or 2.
    pub fn new(
        cin: usize,
        cout: usize,
        kernel: usize,
        stride: usize,
        bias: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        check_kernel(kernel)?;
        if !matches!(stride, 1 | 2) {
            return Err(Error::Config(format!(
                "sparse conv stride must be 1 or 2, got {stride}"
            )));
        }
        let weight = conv_weight(cin, cout, kernel, &vb)?;
        let bias = if bias {
            Some(vb.get_with_hints(cout, "bias", Init::Const(0.0))?)
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            kernel,
            stride,
            path: ConvPath::Auto,
        })
    }

    /// Chooses the implementation (default [`ConvPath::Auto`]).
    pub fn with_path(mut self, path: ConvPath) -> Self {
        self.path = path;
        self
    }
    /// The weight (k³, Cin, Cout).
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// Applies the conv; the kernel map comes from (and goes into) `x`'s cache.
    pub fn forward(&self, x: &SparseTensor) -> Result<SparseTensor> {
        let ctx = x.context();
        let fine = x.coord_set();
        let out_set = if self.stride == 1 {
            fine.clone()
        } else {
            ctx.downsample(fine)
        };
        let map = KernelMap::cached(ctx, fine, &out_set, self.stride, self.kernel)?;
        let mut y = sparse_conv(
            x.features(),
            &self.weight,
            &map,
            Direction::FineToCoarse,
            self.path,
        )?;
        if let Some(b) = &self.bias {
            y = add_bias(&y, b)?;
        }
        SparseTensor::new(out_set, y, ctx.clone())
    }
}

/// A stride-2 transposed sparse conv from a coarse tensor back onto the sites of a finer `target` tensor
/// (MinkowskiEngine's `MinkowskiConvolutionTranspose` onto the cached finer coordinates): each coarse site `o`
/// adds `x[o] · W[kk]` to the fine site `2·o + d_kk` where that site is active.
#[derive(Debug, Clone)]
pub struct SparseConvTranspose3d {
    weight: Tensor,
    bias: Option<Tensor>,
    kernel: usize,
    path: ConvPath,
}

impl SparseConvTranspose3d {
    /// `cin → cout`, kernel 1/3/5/7, stride 2; weight `<prefix>.kernel` (k³, Cin, Cout).
    pub fn new(cin: usize, cout: usize, kernel: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        check_kernel(kernel)?;
        let weight = conv_weight(cin, cout, kernel, &vb)?;
        let bias = if bias {
            Some(vb.get_with_hints(cout, "bias", Init::Const(0.0))?)
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            kernel,
            path: ConvPath::Auto,
        })
    }
    /// Chooses the implementation.
    pub fn with_path(mut self, path: ConvPath) -> Self {
        self.path = path;
        self
    }
    /// The weight (k³, Cin, Cout).
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// Upsamples `x` (stride 2s) onto `target`'s sites (stride s).
    pub fn forward(&self, x: &SparseTensor, target: &SparseTensor) -> Result<SparseTensor> {
        if x.stride() != 2 * target.stride() {
            return Err(Error::invalid(format!(
                "transposed conv: input stride {} is not twice the target stride {}",
                x.stride(),
                target.stride()
            )));
        }
        let ctx = x.context();
        let map = KernelMap::cached(ctx, target.coord_set(), x.coord_set(), 2, self.kernel)?;
        let mut y = sparse_conv(
            x.features(),
            &self.weight,
            &map,
            Direction::CoarseToFine,
            self.path,
        )?;
        if let Some(b) = &self.bias {
            y = add_bias(&y, b)?;
        }
        SparseTensor::new(target.coord_set().clone(), y, ctx.clone())
    }
}

/// Batch normalisation over the active sites (MinkowskiEngine's `MinkowskiBatchNorm`, a `BatchNorm1d` named
/// `<prefix>.bn`): statistics over all N rows of all batches, running statistics kept in the VarMap.
#[derive(Debug, Clone)]
pub struct SparseBatchNorm {
    bn: candle_nn::BatchNorm,
}

impl SparseBatchNorm {
    /// `channels` features; `momentum` as torch (0.1 in FCGF), `eps` 1e-5.
    pub fn new(channels: usize, momentum: f64, eps: f64, vb: VarBuilder) -> Result<Self> {
        let cfg = candle_nn::BatchNormConfig {
            eps,
            remove_mean: true,
            affine: true,
            momentum,
        };
        Ok(Self {
            bn: candle_nn::batch_norm(channels, cfg, vb.pp("bn"))?,
        })
    }
    /// Normalises `x`'s features; `train` uses and updates batch statistics.
    pub fn forward_t(&self, x: &SparseTensor, train: bool) -> Result<SparseTensor> {
        self.normalise(x, train, false)
    }
    /// [`SparseBatchNorm::forward_t`], then a ReLU (one fused op in training on the CPU).
    pub fn forward_relu_t(&self, x: &SparseTensor, train: bool) -> Result<SparseTensor> {
        self.normalise(x, train, true)
    }
    fn normalise(&self, x: &SparseTensor, train: bool, relu: bool) -> Result<SparseTensor> {
        if train && x.len() < 2 {
            return Err(Error::invalid(
                "sparse batch norm in training needs at least 2 active sites",
            ));
        }
        x.with_features(batch_norm_rows(&self.bn, x.features(), train, relu)?)
    }
    /// The underlying candle BatchNorm (running statistics).
    pub fn inner(&self) -> &candle_nn::BatchNorm {
        &self.bn
    }
}
