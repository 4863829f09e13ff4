//! Stage 1 of the fusion stage: GarmentTracking's NOCS predictor (`networks/tracking_network.py`), with the
//! nearest-previous-NOCS prior options of `tiny()` (docs/models.md, "Decisions").

use super::{Batch, FusionConfig};
use crate::geom::knn::propagate;
use crate::nn::attention::FusionTransformer;
use crate::nn::bins::{bin_centre, rows};
use crate::nn::point::{MlpOrder, SharedMlp};
use crate::nn::resunet::SparseResUNet;
use crate::nn::sparse::{VoxelReduce, Voxelization};
use crate::Result;
use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;

/// Stage 1: the sparse ResUNet shared by both frames, the fusion transformer, the fused-feature MLP and the NOCS
/// classification head.
#[derive(Debug, Clone)]
pub(super) struct NocsPredictor {
    backbone: SparseResUNet,
    transformer: FusionTransformer,
    fea_layer: SharedMlp,
    nocs_layer: SharedMlp,
}

impl NocsPredictor {
    pub(super) fn new(cfg: &FusionConfig, vb: VarBuilder) -> Result<Self> {
        let f = cfg.feature_dim;
        Ok(Self {
            backbone: SparseResUNet::new(&cfg.backbone, vb.pp("backbone"))?,
            transformer: FusionTransformer::with_pos_dims(
                cfg.d_model,
                cfg.ffn_hidden,
                cfg.dropout,
                0,
                [6, if cfg.search_nocs_prior { 6 } else { 3 }],
                vb.pp("transformer"),
            )?
            .with_temperature(cfg.attention_temperature),
            // Linear → ReLU → BN, plain last layer (GarmentTracking's MLP).
            fea_layer: SharedMlp::new(
                &[cfg.d_model, f, f],
                MlpOrder::ReluBn,
                true,
                vb.pp("fea_layer"),
            )?,
            nocs_layer: SharedMlp::new(
                &[f, f, f, 3 * cfg.nocs_bins],
                MlpOrder::ReluBn,
                true,
                vb.pp("nocs_layer"),
            )?,
        })
    }

    /// Per-point backbone features (B, N, d) of one frame.
    fn frame_features(
        &self,
        cfg: &FusionConfig,
        pos: &[[f32; 3]],
        rgb: &[[f32; 3]],
        b: usize,
        dev: &Device,
        train: bool,
    ) -> Result<Tensor> {
        let _span = tracing::info_span!("backbone").entered();
        let n = pos.len() / b;
        let batch: Vec<u32> = (0..pos.len()).map(|i| (i / n) as u32).collect();
        let feats = rows(rgb, 1, dev)?.squeeze(0)?;
        let vox = Voxelization::new(
            pos,
            Some(&batch),
            &feats,
            cfg.voxel_size,
            [0.0; 3],
            VoxelReduce::Mean,
        )?;
        let out = self.backbone.forward_t(vox.tensor(), train)?;
        // (B·N, d) -> (B, N, d)
        Ok(vox
            .to_points(out.features())?
            .reshape((b, n, cfg.d_model))?)
    }

    /// (logits (B, N, bins, 3), fused features (B, N, f)).
    pub(super) fn forward(
        &self,
        cfg: &FusionConfig,
        x: &Batch,
        dev: &Device,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let _span = tracing::info_span!("nocs_predictor").entered();
        let b = x.batch_size;
        // In inference the two frames' backbones are independent: one per core (a tracker's single stream leaves
        // one idle). In training both update the same BatchNorms' running statistics, in this order.
        let (f1, f2) = if train {
            let f1 = self.frame_features(cfg, &x.pos1, &x.rgb1, b, dev, train)?;
            (
                f1,
                self.frame_features(cfg, &x.pos2, &x.rgb2, b, dev, train)?,
            )
        } else {
            let (f1, f2) = rayon::join(
                || self.frame_features(cfg, &x.pos1, &x.rgb1, b, dev, train),
                || self.frame_features(cfg, &x.pos2, &x.rgb2, b, dev, train),
            );
            (f1?, f2?)
        };
        // Template position = [xyz, previous NOCS] (B, N, 6); search position = xyz (B, N, 3), or with the
        // nearest-point prior [xyz, previous NOCS of the nearest frame-k point] (B, N, 6).
        let p1 = Tensor::cat(&[rows(&x.pos1, b, dev)?, rows(&x.nocs1, b, dev)?], 2)?;
        let prior = if cfg.search_nocs_prior || cfg.nocs_logit_prior > 0.0 {
            Some(nearest_previous_nocs(x, b)?)
        } else {
            None
        };
        let p2 = match (&prior, cfg.search_nocs_prior) {
            (Some(prior), true) => Tensor::cat(&[rows(&x.pos2, b, dev)?, rows(prior, b, dev)?], 2)?,
            _ => rows(&x.pos2, b, dev)?,
        };
        let fused = {
            let _span = tracing::info_span!("transformer").entered();
            self.transformer.forward_t(&f1, &p1, &f2, &p2, train)?
        };
        let features = self.fea_layer.forward_t(&fused, train)?;
        let logits = self.nocs_layer.forward_t(&features, train)?;
        // (B, N, bins·3) -> (B, N, bins, 3): the flat index is bin·3 + axis.
        let mut logits = logits.reshape((b, cfg.num_points, cfg.nocs_bins, 3))?;
        if let (Some(prior), true) = (&prior, cfg.nocs_logit_prior > 0.0) {
            logits = (logits
                + nocs_log_prior(
                    prior,
                    cfg.nocs_bins,
                    cfg.nocs_logit_prior,
                    cfg.nocs_prior_floor,
                    b,
                    dev,
                )?)?;
        }
        Ok((logits, features))
    }
}

/// For every frame-(k+1) point, the frame-k NOCS of its nearest frame-k point (per batch element; B·N rows).
fn nearest_previous_nocs(x: &Batch, b: usize) -> Result<Vec<[f32; 3]>> {
    let n = x.pos1.len() / b;
    let m = x.pos2.len() / b;
    let mut out = Vec::with_capacity(x.pos2.len());
    for i in 0..b {
        out.extend(propagate(
            &x.pos1[i * n..(i + 1) * n],
            &x.nocs1[i * n..(i + 1) * n],
            &x.pos2[i * m..(i + 1) * m],
        )?);
    }
    Ok(out)
}

/// The Gaussian log-prior (B, N, bins, 3) over the bins, centred on `nocs` (B·N rows), σ in NOCS units: bin `j`
/// covers `[j, j+1)/(bins−1)` (the `trunc` encoding), so its centre is `(j + ½)/(bins−1)` and the prior's argmax is
/// the bin that `nocs` falls in. With `floor` = ε > 0 it is the log of the robust mixture
/// `(1 − ε)·Gaussian + ε·uniform` (each normalised over the bins), whose far bins stay at `ln(ε/bins)` instead of
/// `−d²/2σ²`; with ε = 0 it is the bare exponent `−d²/2σ²` (the same softmax).
pub fn nocs_log_prior(
    nocs: &[[f32; 3]],
    bins: usize,
    sigma: f64,
    floor: f64,
    b: usize,
    dev: &Device,
) -> Result<Tensor> {
    let n = nocs.len() / b.max(1);
    let scale = 1.0 / (2.0 * sigma * sigma);
    let centres: Vec<f64> = (0..bins).map(|j| bin_centre(j, bins)).collect();
    let mut data = vec![0f32; nocs.len() * bins * 3];
    let mut exponent = vec![0f64; bins];
    for (i, p) in nocs.iter().enumerate() {
        for (a, &x) in p.iter().enumerate() {
            for (e, &centre) in exponent.iter_mut().zip(&centres) {
                *e = -(centre - x as f64).powi(2) * scale;
            }
            if floor > 0.0 {
                // ln((1−ε)·exp(e_j)/Z + ε/bins), Z = Σ exp(e_j) taken relative to the largest exponent.
                let top = exponent.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = exponent.iter().map(|e| (e - top).exp()).sum();
                for e in exponent.iter_mut() {
                    *e = ((1.0 - floor) * (*e - top).exp() / z + floor / bins as f64).ln();
                }
            }
            // Layout (B, N, bins, 3): row i, bin j, axis a.
            for (j, e) in exponent.iter().enumerate() {
                data[(i * bins + j) * 3 + a] = *e as f32;
            }
        }
    }
    Ok(Tensor::from_vec(data, (b, n, bins, 3), dev)?)
}
