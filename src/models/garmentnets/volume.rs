//! Stage 2 of GarmentNets: the canonical volume (per-point features scattered into a NOCS grid, UNet3D) and the
//! implicit decoders read from it (winding number, task-space warp).

use super::Config;
use crate::nn::bins::{nocs_bin, rows};
use crate::nn::dense3d::UNet3D;
use crate::nn::grid::{grid_index, sample_at_nocs, scatter_max_volume};
use crate::nn::point::{MlpOrder, SharedMlp};
use crate::Result;
use candle_core::{Device, Module, Tensor};
use candle_nn::VarBuilder;

#[derive(Debug, Clone)]
pub(super) struct VolumeNet {
    point_mlp: SharedMlp,
    unet: UNet3D,
    pub(super) wnf_decoder: SharedMlp,
    pub(super) warp_decoder: SharedMlp,
}

impl VolumeNet {
    pub(super) fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let [h0, h1] = cfg.decoder_hidden;
        let c = cfg.unet.out_channels;
        Ok(Self {
            point_mlp: SharedMlp::new(
                &[cfg.feature_dim + 9, cfg.volume_hidden, cfg.unet.in_channels],
                MlpOrder::ReluBn,
                false,
                vb.pp("point_mlp"),
            )?,
            unet: UNet3D::new(&cfg.unet, vb.pp("unet"))?,
            wnf_decoder: SharedMlp::new(
                &[c, h0, h1, 1],
                MlpOrder::ReluBn,
                !cfg.decoder_last_relu_bn,
                vb.pp("wnf_decoder"),
            )?,
            warp_decoder: SharedMlp::new(
                &[c, h0, h1, 3],
                MlpOrder::ReluBn,
                !cfg.decoder_last_relu_bn,
                vb.pp("warp_decoder"),
            )?,
        })
    }

    /// The feature volume (B, C, d, d, d) from per-point features placed at their predicted NOCS.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn volume(
        &self,
        cfg: &Config,
        features: &Tensor,
        nocs: &[[f32; 3]],
        confidence: &Tensor,
        pos: &[[f32; 3]],
        b: usize,
        dev: &Device,
        train: bool,
    ) -> Result<Tensor> {
        let d = cfg.volume_size;
        let n = nocs.len() / b;
        let batch: Vec<u32> = (0..nocs.len()).map(|i| (i / n) as u32).collect();
        let index = grid_index(nocs, Some(&batch), d)?;
        // Offset of each point from its cell's grid point, p − idx/(d−1).
        let offsets: Vec<[f32; 3]> = nocs
            .iter()
            .map(|p| p.map(|x| x - nocs_bin(x, d) as f32 / (d - 1) as f32))
            .collect();
        let per_point = Tensor::cat(
            &[
                features.clone(),
                rows(&offsets, b, dev)?,
                rows(pos, b, dev)?,
                confidence.clone(),
            ],
            2,
        )?;
        let h = self.point_mlp.forward_t(&per_point, train)?;
        let c = h.dim(2)?;
        // (B, N, C) -> (B·N, C) -> volume (B, C, d, d, d) indexed [b, c, ix, iy, iz]
        let volume = scatter_max_volume(&h.reshape((b * n, c))?, &index, b, d)?;
        Ok(self.unet.forward(&volume)?)
    }

    /// Volume features at NOCS `queries` (B·Q rows) → (B, Q, C).
    pub(super) fn read(
        &self,
        cfg: &Config,
        volume: &Tensor,
        queries: &[[f32; 3]],
    ) -> Result<Tensor> {
        sample_at_nocs(volume, queries, cfg.released_volume_axes)
    }
}
