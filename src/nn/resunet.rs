//! The FCGF-style sparse ResUNet of GarmentTracking (`networks/resunet.py::SparseResUNet2`).
//!
//! Encoder: conv1 (k5 by default) → BN → BasicBlock → ReLU = s1; then three times a k3 s2 conv → BN → BasicBlock
//! → ReLU (s2, s4, s8). Decoder: three k3 s2 transposed convs → BN → BasicBlock → ReLU, each followed by a channel
//! concat with the encoder tensor of the same stride (taken *before* its ReLU, as upstream); then a 1×1 conv →
//! ReLU → final 1×1 conv with bias. Checkpoint names follow upstream (`conv1.kernel`, `norm1.bn.weight`,
//! `block1.conv1.kernel`, `conv4_tr.kernel`, `final.kernel`, `final.bias`, ...).
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use candle_nn::{VarBuilder, VarMap};
//! use gaptdar::nn::resunet::{ResUNetConfig, SparseResUNet};
//! use gaptdar::nn::sparse::{Voxelization, VoxelReduce};
//!
//! // a small point cloud with RGB features
//! let pts: Vec<[f32; 3]> = (0..200).map(|i| [(i % 20) as f32 * 0.01, (i / 20) as f32 * 0.01, 0.0]).collect();
//! let rgb = Tensor::ones((200, 3), DType::F32, &Device::Cpu)?;
//! let vox = Voxelization::new(&pts, None, &rgb, 0.01, [0.0; 3], VoxelReduce::Mean)?;
//!
//! let vm = VarMap::new();
//! let net = SparseResUNet::new(&ResUNetConfig::small(), VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
//! let out = net.forward_t(vox.tensor(), false)?;       // (voxels, 64) on the input sites
//! let per_point = vox.to_points(out.features())?;      // (200, 64), in input point order
//! assert_eq!(per_point.dims(), &[200, 64]);
//! # Ok::<(), gaptdar::Error>(())
//! ```

use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::sparse::{SparseBatchNorm, SparseConv3d, SparseConvTranspose3d, SparseTensor};
use crate::{Error, Result};

/// Configuration of [`SparseResUNet`] (upstream names: `CHANNELS[1..]`, `TR_CHANNELS[1..]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResUNetConfig {
    /// Input feature channels (3 = RGB).
    pub in_channels: usize,
    /// Output feature channels.
    pub out_channels: usize,
    /// Encoder widths at strides 1, 2, 4, 8.
    pub channels: [usize; 4],
    /// Decoder widths at strides 1, 2, 4, 8 (`TR_CHANNELS[1..]`).
    pub tr_channels: [usize; 4],
    /// Kernel size of conv1.
    pub conv1_kernel: usize,
    /// BatchNorm momentum (torch convention).
    pub bn_momentum: f64,
}

impl ResUNetConfig {
    /// GarmentTracking's defaults: in 3, out 64, channels 64/64/128/256, tr 64/64/64/128, conv1 k5.
    pub fn paper() -> Self {
        Self {
            in_channels: 3,
            out_channels: 64,
            channels: [64, 64, 128, 256],
            tr_channels: [64, 64, 64, 128],
            conv1_kernel: 5,
            bn_momentum: 0.1,
        }
    }
    /// A CPU-friendly preset: channels 16/16/32/64, tr 16/16/16/32, conv1 k3, out 64.
    pub fn small() -> Self {
        Self {
            in_channels: 3,
            out_channels: 64,
            channels: [16, 16, 32, 64],
            tr_channels: [16, 16, 16, 32],
            conv1_kernel: 3,
            bn_momentum: 0.1,
        }
    }
}

/// `conv3 → BN → ReLU → conv3 → BN → (+x) → ReLU` on the input sites.
#[derive(Debug, Clone)]
pub struct BasicBlock {
    conv1: SparseConv3d,
    norm1: SparseBatchNorm,
    conv2: SparseConv3d,
    norm2: SparseBatchNorm,
}

impl BasicBlock {
    /// A residual block of width `c`.
    pub fn new(c: usize, momentum: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv1: SparseConv3d::new(c, c, 3, 1, false, vb.pp("conv1"))?,
            norm1: SparseBatchNorm::new(c, momentum, 1e-5, vb.pp("norm1"))?,
            conv2: SparseConv3d::new(c, c, 3, 1, false, vb.pp("conv2"))?,
            norm2: SparseBatchNorm::new(c, momentum, 1e-5, vb.pp("norm2"))?,
        })
    }
    /// Forward; `train` selects batch statistics.
    pub fn forward_t(&self, x: &SparseTensor, train: bool) -> Result<SparseTensor> {
        let h = self.norm1.forward_relu_t(&self.conv1.forward(x)?, train)?;
        let h = self.norm2.forward_t(&self.conv2.forward(&h)?, train)?;
        h.map_features(|f| (f + x.features())?.relu())
    }
}

#[derive(Debug, Clone)]
struct Stage<C> {
    conv: C,
    norm: SparseBatchNorm,
    block: BasicBlock,
}

/// The FCGF-style sparse ResUNet (see the module docs for the layout and an example).
#[derive(Debug, Clone)]
pub struct SparseResUNet {
    enc1: Stage<SparseConv3d>,
    enc: Vec<Stage<SparseConv3d>>,
    dec: Vec<Stage<SparseConvTranspose3d>>,
    conv1_tr: SparseConv3d,
    final_: SparseConv3d,
    cfg: ResUNetConfig,
}

impl SparseResUNet {
    /// Builds the network; names follow upstream (`conv{1..4}`, `norm{..}`, `block{..}`, `conv{4..2}_tr`,
    /// `norm{..}_tr`, `block{..}_tr`, `conv1_tr`, `final`).
    pub fn new(cfg: &ResUNetConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.channels.contains(&0) || cfg.tr_channels.contains(&0) || cfg.in_channels == 0 {
            return Err(Error::Config("ResUNet widths must be > 0".into()));
        }
        let m = cfg.bn_momentum;
        let ch = cfg.channels;
        let tr = cfg.tr_channels;
        let enc1 = Stage {
            conv: SparseConv3d::new(
                cfg.in_channels,
                ch[0],
                cfg.conv1_kernel,
                1,
                false,
                vb.pp("conv1"),
            )?,
            norm: SparseBatchNorm::new(ch[0], m, 1e-5, vb.pp("norm1"))?,
            block: BasicBlock::new(ch[0], m, vb.pp("block1"))?,
        };
        let mut enc = Vec::new();
        for l in 1..4 {
            let i = l + 1;
            enc.push(Stage {
                conv: SparseConv3d::new(ch[l - 1], ch[l], 3, 2, false, vb.pp(format!("conv{i}")))?,
                norm: SparseBatchNorm::new(ch[l], m, 1e-5, vb.pp(format!("norm{i}")))?,
                block: BasicBlock::new(ch[l], m, vb.pp(format!("block{i}")))?,
            });
        }
        // conv4_tr: ch[3] → tr[3]; conv3_tr: ch[2] + tr[3] → tr[2]; conv2_tr: ch[1] + tr[2] → tr[1]
        let mut dec = Vec::new();
        for l in (1..4).rev() {
            let i = l + 1;
            let cin = if l == 3 { ch[3] } else { ch[l] + tr[l + 1] };
            dec.push(Stage {
                conv: SparseConvTranspose3d::new(
                    cin,
                    tr[l],
                    3,
                    false,
                    vb.pp(format!("conv{i}_tr")),
                )?,
                norm: SparseBatchNorm::new(tr[l], m, 1e-5, vb.pp(format!("norm{i}_tr")))?,
                block: BasicBlock::new(tr[l], m, vb.pp(format!("block{i}_tr")))?,
            });
        }
        let conv1_tr = SparseConv3d::new(ch[0] + tr[1], tr[0], 1, 1, false, vb.pp("conv1_tr"))?;
        let final_ = SparseConv3d::new(tr[0], cfg.out_channels, 1, 1, true, vb.pp("final"))?;
        Ok(Self {
            enc1,
            enc,
            dec,
            conv1_tr,
            final_,
            cfg: cfg.clone(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ResUNetConfig {
        &self.cfg
    }

    /// Forward over a stride-1 tensor; returns (N, out_channels) on the input's sites, same row order.
    pub fn forward_t(&self, x: &SparseTensor, train: bool) -> Result<SparseTensor> {
        if x.stride() != 1 || x.channels() != self.cfg.in_channels {
            return Err(Error::invalid(format!(
                "ResUNet expects a stride-1 tensor with {} channels, got stride {} and {} channels",
                self.cfg.in_channels,
                x.stride(),
                x.channels()
            )));
        }
        let st = &self.enc1;
        // skip tensors are taken before the ReLU, as upstream (out_s1 = block1(norm1(conv1(x))))
        let s1 = st
            .block
            .forward_t(&st.norm.forward_t(&st.conv.forward(x)?, train)?, train)?;
        let mut skips = vec![s1.clone()];
        let mut out = s1.relu()?;
        for st in &self.enc {
            let s = st
                .block
                .forward_t(&st.norm.forward_t(&st.conv.forward(&out)?, train)?, train)?;
            out = s.relu()?;
            skips.push(s);
        }
        // skips: s1, s2, s4, s8; decoder targets s4, s2, s1
        for (j, st) in self.dec.iter().enumerate() {
            let target = &skips[2 - j];
            let h = st.conv.forward(&out, target)?;
            let h = st
                .block
                .forward_t(&st.norm.forward_t(&h, train)?, train)?
                .relu()?;
            out = SparseTensor::cat(&[&h, target])?;
        }
        let out = self.conv1_tr.forward(&out)?.relu()?;
        self.final_.forward(&out)
    }
}
