//! Stage 2 of the fusion stage: GarmentTracking's NOCS refiner (`networks/tracking_network.py`).

use super::{Batch, FusionConfig};
use crate::nn::bins::{decode_bins, rows};
use crate::nn::ops::expand_points;
use crate::nn::point::{MlpOrder, PointNet, SharedMlp};
use crate::Result;
use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;

/// Stage 2: point and mesh MiniPointNets giving Δlogits for the points and a per-axis scale and offset for the
/// mesh queries.
#[derive(Debug, Clone)]
pub(super) struct Refiner {
    point_net: PointNet,
    mesh_net: PointNet,
    mesh_global_net: PointNet,
    point_head: SharedMlp,
    mesh_head: SharedMlp,
}

impl Refiner {
    pub(super) fn new(cfg: &FusionConfig, vb: VarBuilder) -> Result<Self> {
        let [p1, _, pg] = cfg.refiner_point;
        let [m1, _, mg] = cfg.refiner_mesh;
        let point_in = 3 + 3 + 3 * cfg.nocs_bins + cfg.feature_dim;
        let mesh_global_in = mg + m1 + pg;
        let [h1, h2] = cfg.refiner_point_head;
        let [k1, k2] = cfg.refiner_mesh_head;
        let [_, _, mgg] = cfg.refiner_mesh_global;
        Ok(Self {
            point_net: PointNet::with_last_bn(
                &[point_in, cfg.refiner_point[0], cfg.refiner_point[1], pg],
                cfg.refiner_last_bn,
                vb.pp("point_net"),
            )?,
            mesh_net: PointNet::with_last_bn(
                &[3, m1, cfg.refiner_mesh[1], mg],
                cfg.refiner_last_bn,
                vb.pp("mesh_net"),
            )?,
            mesh_global_net: PointNet::with_last_bn(
                &[
                    mesh_global_in,
                    cfg.refiner_mesh_global[0],
                    cfg.refiner_mesh_global[1],
                    mgg,
                ],
                cfg.refiner_last_bn,
                vb.pp("mesh_global_net"),
            )?,
            point_head: SharedMlp::new(
                &[pg + p1 + mgg, h1, h2, 3 * cfg.nocs_bins],
                MlpOrder::BnRelu,
                true,
                vb.pp("point_head"),
            )?,
            mesh_head: SharedMlp::new(
                &[mgg, k1, k2, 6],
                MlpOrder::BnRelu,
                true,
                vb.pp("mesh_head"),
            )?,
        })
    }

    /// (refined logits (B, N, bins, 3), refined mesh NOCS (B, M, 3)).
    pub(super) fn forward(
        &self,
        cfg: &FusionConfig,
        logits: &Tensor,
        features: &Tensor,
        x: &Batch,
        dev: &Device,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let _span = tracing::info_span!("refiner").entered();
        let (b, n, bins, _) = logits.dims4()?;
        let m = cfg.num_mesh_queries;
        let logits_d = logits.detach();
        let nocs = decode_bins(&logits_d)?;
        let pos2 = rows(&x.pos2, b, dev)?;
        // Point input (B, N, 3 + 3 + bins·3 + f).
        let pin = Tensor::cat(
            &[
                nocs,
                pos2,
                logits_d.reshape((b, n, bins * 3))?,
                features.detach(),
            ],
            2,
        )?;
        let (pglobal, ppoint) = self.point_net.forward_t(&pin, train)?;
        let q = rows(&x.mesh_nocs, b, dev)?;
        let (mglobal, mpoint) = self.mesh_net.forward_t(&q, train)?;
        // Mesh dense (B, M, mg + m1 + pg): its own global, its point feature, the point global (not detached).
        let mdense = Tensor::cat(
            &[
                expand_points(&mglobal, m)?,
                mpoint,
                expand_points(&pglobal, m)?,
            ],
            2,
        )?;
        let (mesh_global, _) = self.mesh_global_net.forward_t(&mdense, train)?;
        // Point refinement input (B, N, pg + p1 + mgg).
        let pdense = Tensor::cat(
            &[
                expand_points(&pglobal, n)?,
                ppoint,
                expand_points(&mesh_global.detach(), n)?,
            ],
            2,
        )?;
        let delta = self
            .point_head
            .forward_t(&pdense, train)?
            .reshape((b, n, bins, 3))?;
        let refined = (logits_d + delta)?;
        // (B, 6) -> offset (B, 1, 3), scale (B, 1, 3); q' = (q − 0.5)·scale + 0.5 + offset (raw scale, as released).
        let os = self.mesh_head.forward_t(&mesh_global, train)?;
        let offset = os.narrow(1, 0, 3)?.unsqueeze(1)?;
        let scale = os.narrow(1, 3, 3)?.unsqueeze(1)?;
        let qref = ((q - 0.5)?.broadcast_mul(&scale)? + 0.5)?.broadcast_add(&offset)?;
        Ok((refined, qref))
    }
}
