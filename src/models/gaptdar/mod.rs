//! GaPT-DAR: *Category-level Garments Pose Tracking via Integrated 2D Deformation and 3D Reconstruction* (2024),
//! as the paper describes it (`../shared/notes/gaptdar-paper.md` §3–4), in its order:
//!
//! - §4.1 inter-frame fusion: GarmentTracking's stages 1–2 ([`FusionStage`], shared code), giving the PC NOCS
//!   `P*_{k+1}` of the observed points, the refined mesh NOCS `P′_{k+1}` of the M queries and fused features;
//! - §4.2 voting-based projection, one plane per stream: the observed points (task space) and the pre-aligned
//!   mesh queries (rest state, eq. 3); a three-layer MLP per point regresses `V_i ∈ R⁷` (normal, offset to the
//!   pivot, heat) and [`voting::vote_plane`] aggregates them; ablations `svd` and `xoz`;
//! - §4.3 garment deformation: 2D PointNet features of both projections, a correlation layer (features pooled
//!   onto the TPS control grid, multiplied element-wise), a regressor to θ, the TPS warp `T(S′_m | θ)` from the
//!   mesh plane to the observed plane, `L_GD` (eq. 4); ablation `direct3d`;
//! - §4.4 depth reconstruction: the observed depths and the warped queries splatted onto an H × W grid over the
//!   observed plane, a conv2d regressor to the depth map, bilinear read-out per query, `L_c` (eq. 5), `L_g`
//!   (eq. 6); output `q + a·e₁ + b·e₂ + d·u` per query (the "mesh Task").
//!
//! The parts: [`config`] (architecture, inference options, training settings, presets), [`blocks`] (the learned
//! blocks), [`planes`] and [`voting`] (§4.2 on tensors), [`deform`] (§4.2–4.4 of a forward pass), [`coverage`] (the
//! coverage fit's pairing). The ground-truth planes the voting heads learn from are training targets, built by
//! `train::targets` into [`PairBatch::gt_planes`], never here.
//!
//! Decisions where the paper is silent are in `docs/gaptdar.md`; each has a one-line comment here.

pub mod blocks;
pub mod config;
pub mod coverage;
pub mod deform;
pub mod planes;
pub mod voting;

use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;

use crate::contracts::{
    tracked_queries, Observation, PairBatch, PairSizes, PlaneSearch, PlaneView, PoseTracker,
    Prediction, Trainable,
};
use crate::geom::plane::Plane;
use crate::geom::tps::Tps;
use crate::models::fusion::{check_batch, Batch, FusionStage};
use crate::models::warp_field::WarpField;
use crate::nn::bins::{rows, to_rows};
use crate::nn::chamfer::chamfer_distance;
use crate::nn::grid2d::{depth_log_l1, sobel_gradient_loss, splat_bilinear, GridBox};
use crate::nn::point::{MlpOrder, SharedMlp};
use crate::{Error, Result};
use blocks::{DepthNet, PlainMlp, VoteNet};
pub use config::{
    Config, Deformation, Forcing, InferenceOptions, LossWeights, Projection, TrainingSettings,
    MODEL_NAME,
};
use deform::apply_fits;
use deform::layer_depth_l1;
use planes::{plane_of, planes_tensor, BatchPlanes};
use voting::{vote_losses, vote_targets, VoteHeads};

// ---------------------------------------------------------------------------------------------------------------
// The model
// ---------------------------------------------------------------------------------------------------------------

/// What the deformation stage produced for a batch.
#[derive(Debug, Clone)]
pub struct Deformed {
    /// (B, M, 3) task-space query positions.
    pub points: Tensor,
    /// (B, M, 2) warped queries in the observed plane (metres), for tps2d.
    pub warped: Option<Tensor>,
    /// (B, M, 1) read-out depths (metres), for tps2d.
    pub depth: Option<Tensor>,
    /// (B, 1, H, W) the depth map (centimetres), for tps2d.
    pub depth_map: Option<Tensor>,
    /// (B, M, C + 5) the layered-depth head's inputs, with `layer_depth` (`GaptDar::layer_inputs`).
    pub layer_inputs: Option<Tensor>,
    /// Normalisation radius per batch element (metres): plane coordinates / radius ∈ [−1, 1]².
    pub radius: Vec<f32>,
    /// The planes used (observed, mesh).
    pub planes: (BatchPlanes, BatchPlanes),
    /// Normalised plane coordinates (B·N / B·M rows): observed points, queries before and after the TPS.
    pub view: Option<PlaneView>,
    /// (B, M, 3) pre-aligned queries.
    pub aligned: Tensor,
}

/// What one inference step returns.
#[derive(Debug, Clone)]
pub struct InferenceOutput {
    /// Decoded NOCS of the observed points to report, and the tracked ones to carry where they differ, as
    /// [`Prediction::nocs`] / [`Prediction::carried_nocs`] (`NocsDecoding::reported_point_nocs`; by default the
    /// refined head's argmax, nothing else carried).
    pub nocs: Vec<[f32; 3]>,
    /// The tracked NOCS to carry where they differ from the reported ones.
    pub carried_nocs: Option<Vec<[f32; 3]>>,
    /// The refiner's mesh NOCS of the queries.
    pub refined_mesh_nocs: Vec<[f32; 3]>,
    /// The deformation stage's outputs.
    pub deformed: Deformed,
}

/// The named loss terms of one training step.
#[derive(Debug, Clone)]
pub struct Losses {
    /// The weighted sum (what the optimiser steps on).
    pub total: Tensor,
    /// Each term's unweighted value, by name.
    pub terms: Vec<(&'static str, f32)>,
}

/// GaPT-DAR: fusion stage + voting projection + 2D deformation + depth reconstruction.
#[derive(Debug, Clone)]
pub struct GaptDar {
    cfg: Config,
    fusion: FusionStage,
    aux_warp: Option<WarpField>,
    vote_observed: VoteNet,
    vote_mesh: VoteNet,
    pointnet_observed: SharedMlp,
    pointnet_mesh: SharedMlp,
    regressor: PlainMlp,
    tps: Tps,
    depth: DepthNet,
    direct: PlainMlp,
    query_head: Option<PlainMlp>,
    layer_head: Option<PlainMlp>,
    device: Device,
}

impl GaptDar {
    /// Builds the network; tensor names `predictor.*`, `refiner.*` (the fusion stage, as GarmentTracking's),
    /// `vote_observed.*`, `vote_mesh.*`, `pointnet_observed.*`, `pointnet_mesh.*`, `regressor.*`, `depth.*`,
    /// `direct.*` (and `query_head.*` with `query_residual`, `layer_head.*` with `layer_depth`, `warp.*` with
    /// `aux_warp_field`).
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        cfg.check()?;
        let f = cfg.fusion.feature_dim;
        let [c1, c2] = cfg.pointnet2d;
        let g2 = cfg.tps_grid * cfg.tps_grid;
        let [r1, r2] = cfg.regressor_hidden;
        Ok(Self {
            cfg: cfg.clone(),
            fusion: FusionStage::new(&cfg.fusion, vb.clone())?,
            // Built second, as in GarmentTracking, so a seeded draw gives both models the same fusion and warp weights.
            aux_warp: cfg
                .aux_warp_field
                .as_ref()
                .map(|w| WarpField::new(w, f, vb.pp("warp")))
                .transpose()?,
            // observed stream: [fused feature, xyz − centroid]; mesh stream: [aligned xyz − centroid, NOCS]
            vote_observed: VoteNet::new(
                f + 3,
                cfg.vote_hidden,
                cfg.vote_zero_init,
                vb.pp("vote_observed"),
            )?,
            vote_mesh: VoteNet::new(6, cfg.vote_hidden, cfg.vote_zero_init, vb.pp("vote_mesh"))?,
            // (a, b) / radius and the point's NOCS: without the NOCS the correlation sees two silhouettes only
            // (and, with `deform_on_features`, the fused feature)
            pointnet_observed: SharedMlp::new(
                &[5 + if cfg.deform_on_features { f } else { 0 }, c1, c2],
                MlpOrder::BnRelu,
                false,
                vb.pp("pointnet_observed"),
            )?,
            pointnet_mesh: SharedMlp::new(
                &[5, c1, c2],
                MlpOrder::BnRelu,
                false,
                vb.pp("pointnet_mesh"),
            )?,
            regressor: PlainMlp::new(&[c2 * g2, r1, r2, 2 * g2], true, vb.pp("regressor"))?,
            tps: Tps::new(cfg.tps_grid)?,
            // splatted channels: observed depth mean and density, warped-query features and density
            depth: DepthNet::new(2 + c2 + 1, cfg.depth_channels, vb.pp("depth"))?,
            direct: PlainMlp::new(&[6 + f, r1, r2, 3], true, vb.pp("direct"))?,
            // [mesh-stream feature, warped (a, b), depth / 10 cm] → (Δa, Δb, Δd) before the bounds
            query_head: cfg
                .query_residual
                .then(|| PlainMlp::new(&[c2 + 3, r2, r2, 3], true, vb.pp("query_head")))
                .transpose()?,
            // [mesh-stream feature, query NOCS − observed NOCS there, ln(1 + observed density there), depth / 10 cm]
            // → Δdepth before the bound
            layer_head: cfg
                .layer_depth
                .then(|| PlainMlp::new(&[c2 + 5, r2, r2, 1], true, vb.pp("layer_head")))
                .transpose()?,
            device: vb.device().clone(),
        })
    }

    /// Loads a checkpoint by name or path (see [`crate::hub::resolve`]).
    pub fn from_pretrained(name: &str, device: &Device) -> Result<Self> {
        crate::hub::load_model(name, device, |cfg: &Config, vb| Self::new(cfg, vb))
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The fusion stage (stages 1–2 of GarmentTracking, §4.1 of GaPT-DAR: the same code in both models).
    pub fn fusion(&self) -> &FusionStage {
        &self.fusion
    }

    /// This model with another projection or deformation switch (the ablations evaluated on one checkpoint).
    pub fn with_ablation(mut self, projection: Projection, deformation: Deformation) -> Self {
        self.cfg.inference.projection = projection;
        self.cfg.inference.deformation = deformation;
        self
    }

    /// Replaces the inference options (the weights do not depend on them).
    pub fn set_inference(&mut self, inference: InferenceOptions) -> Result<()> {
        let cfg = Config {
            inference,
            ..self.cfg.clone()
        };
        cfg.check()?;
        self.cfg = cfg;
        Ok(())
    }

    /// The training loss: fusion terms, voting terms of both streams against the GT planes, and `L_GD`, `L_c`,
    /// `L_g` — projected with the planes and point NOCS that [`TrainingSettings::forcing`] picks (by default those
    /// inference uses), with GT mesh NOCS as the queries.
    pub fn forward_train(&self, x: &Batch) -> Result<Losses> {
        self.forward_train_t(x, true)
    }

    /// [`GaptDar::forward_train`] in training (`train`) or inference mode (validation).
    pub fn forward_train_t(&self, x: &Batch, train: bool) -> Result<Losses> {
        let _span = tracing::info_span!("gaptdar.loss").entered();
        check_batch(x, &self.cfg.fusion, true)?;
        let b = x.batch_size;
        let (n, m) = (self.cfg.fusion.num_points, self.cfg.fusion.num_mesh_queries);
        if x.gt_planes.len() != b {
            return Err(Error::invalid(format!(
                "gaptdar training needs the GT plane targets of every pair (train::pair_batch with the model's \
                 pair sizes): {} for {b} pairs",
                x.gt_planes.len()
            )));
        }
        // The fusion stage sees the pair in its local frame (canonical yaw); the planes stay in task space.
        let (local, frames) = self.fusion.localise(x);
        let out = self.fusion.forward(&local, train)?;
        let [ce, rce, mesh_mse] = self.fusion.losses(&out, &local)?;
        let dev = &self.device;
        let pos2 = rows(&x.pos2, b, dev)?;
        let gt_q = rows(&x.gt_mesh_nocs, b, dev)?;
        let (aligned, fits) = self.prealign(&x.gt_mesh_nocs, &x.pos2, b)?;
        let votes = self.votes(&out.features, &pos2, &aligned, &gt_q, &frames, train)?;
        // GT planes: observed from the task-space mesh; mesh stream = the rest plane moved by the pre-alignment.
        let mut obs_planes = Vec::with_capacity(b);
        let mut mesh_planes = Vec::with_capacity(b);
        for (p, fit) in x.gt_planes.iter().zip(&fits) {
            obs_planes.push(plane_of(&p.observed)?);
            mesh_planes.push(Plane::new(p.rest.normal, fit.apply_point(p.rest.pivot))?);
        }
        let aligned_rows = to_rows(&aligned)?;
        let vt_obs = vote_targets(&obs_planes, &x.pos2, n, self.cfg.training.heat_sigma, dev)?;
        let vt_mesh = vote_targets(
            &mesh_planes,
            &aligned_rows,
            m,
            self.cfg.training.heat_sigma,
            dev,
        )?;
        let lo = vote_losses(&VoteHeads::from_raw(&votes.0)?, &vt_obs)?;
        let lm = vote_losses(&VoteHeads::from_raw(&votes.1)?, &vt_mesh)?;
        let (planes, nocs_rows) = match self.cfg.training.forcing {
            Forcing::Teacher => (
                (
                    planes_tensor(&obs_planes, dev)?,
                    planes_tensor(&mesh_planes, dev)?,
                ),
                x.gt_nocs2.clone(),
            ),
            // docs/gaptdar.md, "Training on the inference planes"
            Forcing::Inference => (
                self.predicted_planes(&pos2, &aligned, &votes)?,
                self.cfg.inference.decoding.tracked_point_nocs(&out)?,
            ),
        };
        let gt_pts = rows(&x.gt_mesh_points, b, dev)?;
        let point_nocs = rows(&nocs_rows, b, dev)?;
        let point_aligned = apply_fits(&fits, &nocs_rows, b, dev)?;
        let d = self.deform(
            &out.features,
            &pos2,
            &point_nocs,
            &point_aligned,
            &aligned,
            &gt_q,
            planes,
            train,
        )?;
        let w = &self.cfg.training.loss_weights;
        let s = |t: &Tensor| t.to_scalar::<f32>();
        let mut terms = vec![
            ("ce", s(&ce)?),
            ("ce_ref", s(&rce)?),
            ("mesh", s(&mesh_mse)?),
        ];
        let mut total =
            (((&ce * w.nocs_ce)? + (&rce * w.refined_ce)?)? + (&mesh_mse * w.mesh_nocs)?)?;
        // GarmentTracking's warp loss on the undetached fused features, as GarmentTracking computes it.
        if let Some(warp) = &self.aux_warp {
            let l = warp.teacher_forced_loss(&out.features, &local, train)?;
            total = (total + (&l * w.warp_field)?)?;
            terms.push(("warp", s(&l)?));
        }
        total = (total + ((&lo.normal + &lm.normal)? * w.vote_normal)?)?;
        total = ((total + ((&lo.offset + &lm.offset)? * w.vote_offset)?)?
            + ((&lo.heat + &lm.heat)? * w.vote_heat)?)?;
        terms.push(("vote_n", s(&(&lo.normal + &lm.normal)?)?));
        terms.push(("vote_o", s(&(&lo.offset + &lm.offset)?)?));
        terms.push(("vote_h", s(&(&lo.heat + &lm.heat)?)?));
        match (&d.warped, &d.depth, &d.depth_map) {
            (Some(ab), Some(depth), Some(map)) => {
                // Targets: each query's GT position in the observed plane (a, b) and its depth d along u.
                let gt_abd = d.planes.0.project(&gt_pts)?;
                let gt_ab = gt_abd.narrow(2, 0, 2)?;
                let gt_d = gt_abd.narrow(2, 2, 1)?;
                // L_GD (eq. 4): L1 of the warp error, metres (the printed ∇ read as the difference itself).
                let l_gd = ((ab - &gt_ab)?.abs()?.sum_keepdim(2)?.mean_all())?;
                let l_c = depth_log_l1(&(depth * 100.0)?, &(&gt_d * 100.0)?, None)?;
                let inv_r = Tensor::from_vec(
                    d.radius.iter().map(|r| 1.0 / r).collect::<Vec<_>>(),
                    (b, 1, 1),
                    dev,
                )?;
                let gt_ab_n = gt_ab.broadcast_mul(&inv_r.broadcast_as((b, m, 1))?.contiguous()?)?;
                let hw = self.cfg.depth_grid;
                let sg = splat_bilinear(&gt_ab_n, &(&gt_d * 100.0)?, &GridBox::unit(), hw, hw)?;
                let (gt_map, mask) = sg.mean(1e-3)?;
                let l_g = sobel_gradient_loss(map, &gt_map, Some(&mask))?;
                total = (((total + (&l_gd * w.deformation)?)? + (&l_c * w.depth_consistency)?)?
                    + (&l_g * w.depth_gradient)?)?;
                terms.push(("gd", s(&l_gd)?));
                terms.push(("depth_c", s(&l_c)?));
                terms.push(("depth_g", s(&l_g)?));
                if let (Some(head), Some(x), true) =
                    (&self.layer_head, &d.layer_inputs, w.layer_depth_l1 > 0.0)
                {
                    let l = layer_depth_l1(head, x, &(depth * 100.0)?, &(&gt_d * 100.0)?)?;
                    total = (total + (&l * w.layer_depth_l1)?)?;
                    terms.push(("layer_l1", s(&l)?));
                }
                // The direct3d head trains alongside on detached features (its own parameters only), so one
                // checkpoint serves both arms of the deformation ablation (docs/gaptdar.md, "Ablations").
                if self.cfg.training.aux_direct_head {
                    let direct = self.direct_positions(&out.features.detach(), &aligned, &gt_q)?;
                    let l = ((direct - &gt_pts)?.abs()?.sum_keepdim(2)?.mean_all())?;
                    total = (total + (&l * w.deformation)?)?;
                    terms.push(("direct", s(&l)?));
                }
            }
            _ => {
                let l = ((&d.points - &gt_pts)?.abs()?.sum_keepdim(2)?.mean_all())?;
                total = (total + (&l * w.deformation)?)?;
                terms.push(("direct", s(&l)?));
            }
        }
        // docs/gaptdar.md, "Chamfer term": rewards covering the garment, which the per-query L1 terms do not.
        if w.chamfer > 0.0 {
            let l = chamfer_distance(&d.points, &gt_pts)?;
            total = (total + (&l * w.chamfer)?)?;
            terms.push(("chamfer", s(&l)?));
        }
        Ok(Losses { total, terms })
    }

    /// One inference step: fusion, predicted planes, deformation.
    pub fn infer(&self, x: &Batch, refine_mesh: bool) -> Result<InferenceOutput> {
        let _span = tracing::info_span!("gaptdar.infer").entered();
        let (local, frames) = self.fusion.localise(x);
        let out = self.fusion.forward(&local, false)?;
        let b = x.batch_size;
        let dev = &self.device;
        // The fusion stage's decoding options (defaults: the refined logits' argmax, as GarmentTracking's code).
        let decoding = self.cfg.inference.decoding;
        let tracked = decoding.tracked_point_nocs(&out)?;
        let nocs = rows(&tracked, b, dev)?;
        let refined = to_rows(&out.refined_mesh_nocs)?;
        let queries = tracked_queries(refine_mesh, &x.mesh_nocs, &refined);
        let pos2 = rows(&x.pos2, b, dev)?;
        let (aligned, fits) = self.prealign(&queries, &x.pos2, b)?;
        let point_aligned = apply_fits(&fits, &tracked, b, dev)?;
        let q = rows(&queries, b, dev)?;
        let votes = self.votes(&out.features, &pos2, &aligned, &q, &frames, false)?;
        let planes = self.predicted_planes(&pos2, &aligned, &votes)?;
        let deformed = self.deform(
            &out.features,
            &pos2,
            &nocs,
            &point_aligned,
            &aligned,
            &q,
            planes,
            false,
        )?;
        let (reported, carried_nocs) = decoding.reported_point_nocs(&out, tracked)?;
        Ok(InferenceOutput {
            nocs: reported,
            carried_nocs,
            refined_mesh_nocs: refined,
            deformed,
        })
    }
}

impl PoseTracker for GaptDar {
    fn name(&self) -> &str {
        MODEL_NAME
    }

    fn sizes(&self) -> Option<PairSizes> {
        Some(self.cfg.fusion.pair_sizes())
    }

    fn step(&mut self, obs: &Observation) -> Result<Prediction> {
        let x = self.cfg.fusion.observation_batch(MODEL_NAME, obs)?;
        let inf = self.infer(&x, obs.refine_mesh)?;
        Ok(Prediction {
            nocs: inf.nocs,
            mesh_points: to_rows(&inf.deformed.points)?,
            refined_mesh_nocs: obs.refine_mesh.then_some(inf.refined_mesh_nocs),
            carried_nocs: inf.carried_nocs,
            plane_view: inf.deformed.view,
            surface: None,
        })
    }
}

impl Trainable for GaptDar {
    fn pair_sizes(&self) -> PairSizes {
        PairSizes {
            planes: Some(PlaneSearch {
                candidates: self.cfg.training.gt_plane_candidates,
                resolution: self.cfg.training.gt_plane_resolution,
            }),
            ..self.cfg.fusion.pair_sizes()
        }
    }

    fn loss_t(&self, batch: &PairBatch, train: bool) -> Result<(Tensor, Vec<(&'static str, f32)>)> {
        let l = self.forward_train_t(batch, train)?;
        Ok((l.total, l.terms))
    }
}
