//! Stage 1 of GarmentNets: canonical coordinates — PointNet++ per-point features and the NOCS bin head.

use super::Config;
use crate::nn::attention::SeededDropout;
use crate::nn::point::PointNet2;
use crate::Result;
use candle_core::{Device, Module, Tensor};
use candle_nn::{Linear, VarBuilder};

/// The dropout generator's seed (the network's weights are seeded by the trainer's `--seed`).
const CANONICAL_DROPOUT_SEED: u64 = 0x6a7d;

#[derive(Debug, Clone)]
pub(super) struct CanonicalNet {
    backbone: PointNet2,
    head: [Linear; 2],
    dropout: SeededDropout,
    nocs_head: Linear,
    /// The released global head (grip-point NOCS bins), when [`Config::grip_head`].
    grip_head: Option<[Linear; 2]>,
}

impl CanonicalNet {
    pub(super) fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let c = cfg.pointnet2.out_channels();
        let f = cfg.feature_dim;
        Ok(Self {
            backbone: PointNet2::new(&cfg.pointnet2, vb.pp("backbone"))?,
            head: [
                candle_nn::linear(c, f, vb.pp("head.0"))?,
                candle_nn::linear(f, f, vb.pp("head.1"))?,
            ],
            // seeded (candle's dropout draws from the CPU's unseeded RNG): one command trains one network
            dropout: SeededDropout::new(cfg.dropout as f64, CANONICAL_DROPOUT_SEED)?,
            nocs_head: candle_nn::linear(f, cfg.nocs_bins * 3, vb.pp("nocs_head"))?,
            grip_head: if cfg.grip_head {
                let g = *cfg.pointnet2.global_mlp.last().unwrap_or(&0);
                Some([
                    candle_nn::linear(g, g, vb.pp("grip_head.0"))?,
                    candle_nn::linear(g, cfg.nocs_bins * 3, vb.pp("grip_head.1"))?,
                ])
            } else {
                None
            },
        })
    }

    /// (logits (B, N, bins, 3), features (B, N, F), grip logits (B, bins, 3) with the grip head); `fps_starts`:
    /// the set abstractions' FPS start rows ([`crate::nn::point::PointNet2::forward_with_starts_t`]).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn forward(
        &self,
        cfg: &Config,
        pos: &[[f32; 3]],
        rgb: &[[f32; 3]],
        b: usize,
        fps_starts: Option<&[usize]>,
        dev: &Device,
        train: bool,
    ) -> Result<(Tensor, Tensor, Option<Tensor>)> {
        let _span = tracing::info_span!("garmentnets.canonical").entered();
        let n = pos.len() / b;
        let mut x = Tensor::from_vec(
            rgb.iter().flatten().copied().collect::<Vec<f32>>(),
            (b * n, 3),
            dev,
        )?;
        if cfg.xyz_features {
            // (B·N, 3) local positions beside the colours
            let p = Tensor::from_vec(
                pos.iter().flatten().copied().collect::<Vec<f32>>(),
                (b * n, 3),
                dev,
            )?;
            x = Tensor::cat(&[&x, &p], 1)?;
        }
        let (h, global) =
            self.backbone
                .forward_with_starts_t(&x, pos, &vec![n; b], fps_starts, train)?;
        // ReLU → Dropout → Linear → Dropout → Linear (no nonlinearity between the two, as released)
        let grip = match &self.grip_head {
            Some([l1, l2]) => {
                let g = self.dropout.forward_t(&global.relu()?, train)?;
                let g = self.dropout.forward_t(&l1.forward(&g)?, train)?;
                Some(l2.forward(&g)?.reshape((b, cfg.nocs_bins, 3))?)
            }
            None => None,
        };
        // Linear → ReLU → Dropout → Linear → Dropout: the 128-d per-point feature.
        let h = self
            .dropout
            .forward_t(&self.head[0].forward(&h)?.relu()?, train)?;
        let features = self.dropout.forward_t(&self.head[1].forward(&h)?, train)?;
        // (B·N, bins·3) -> (B, N, bins, 3), the original's layout
        let logits = self
            .nocs_head
            .forward(&features)?
            .reshape((b, n, cfg.nocs_bins, 3))?;
        // (logits (B, N, bins, 3), features (B, N, F), grip logits)
        Ok((logits, features.reshape((b, n, cfg.feature_dim))?, grip))
    }
}

/// Per point and axis, the largest softmax probability over the bins of (B, N, bins, 3) logits → (B, N, 3).
pub fn bin_confidence(logits: &Tensor) -> Result<Tensor> {
    Ok(candle_nn::ops::softmax(logits, 2)?.max(2)?)
}
