//! GarmentNets (Chi & Song, ICCV 2021): category-level pose estimation of a garment from one frame, by canonical
//! coordinates, a canonical-space volume, a winding-number field and a warp field.
//!
//! The model follows the released code (`networks/pointnet2_nocs.py`, `networks/conv_implicit_wnf.py`, facts in
//! `../shared/notes/garmentnets.md` §1–§2) in its order; the parts are [`config`], [`canonical`] (stage 1) and
//! [`volume`] (stage 2), the model and its inference here:
//! - **Stage 1 — canonical coordinates**: PointNet++ over the frame's points (RGB features; set abstraction at ½
//!   and ¼ of the points, radii 5 and 10 cm, ≤ 64 neighbours, a global layer, three feature propagations), a
//!   per-point head to a 128-d feature, and NOCS as classification into 64 bins per axis (argmax decode,
//!   confidence = the largest softmax probability per axis); cross-entropy loss.
//! - **Stage 2 — canonical volume**: per point `[feature, offset inside its cell, xyz, confidence]` → MLP →
//!   scatter-max into a NOCS grid at the *predicted* NOCS → UNet3D; two decoders read the volume by trilinear
//!   sampling at query points: the **winding number** (1 value) and the **warp field** (the task-space position
//!   of a canonical point, 3 values); MSE losses on both. Stage 1 is frozen (eval mode, no gradient).
//! - **Inference**: the winding number on a grid, marching cubes at 0.5, optionally GarmentNets' hole filter
//!   (faces where the field's Gaussian gradient magnitude is low are the caps over openings), and the warp field
//!   at every vertex → a task-space mesh. For the tracking comparison each frame is estimated on its own; the
//!   warp field gives the positions of the same mesh NOCS queries as the other models.
//!
//! Fixed quirks of the released code (docs/models.md, "GarmentNets"): the volume is read with each query axis on
//! its own axis (the original reads it with x and z swapped relative to the splat); the decoders' output layers
//! are plain linear maps (the original ends them in ReLU + BatchNorm). The grip-point head is left out: its
//! prediction is unused (and mis-decoded) in the original evaluation. [`Config::released`] has all three as
//! released, the grip head trained by the released grip CE in stage 1 ([`grip_cross_entropy`], weight
//! [`TrainingSettings::grip_loss_weight`], target [`crate::contracts::GripTarget`]).

use crate::contracts::{
    Observation, PairBatch, PairSizes, PoseTracker, Prediction, Surface, Trainable,
};
use crate::geom::knn::check_points;
use crate::geom::local_frame::{fit_clouds, turn_matrices, LocalFrame};
use crate::geom::marching_cubes::{
    gaussian_gradient_magnitude, marching_cubes, remove_faces_below,
};
use crate::nn::bins::{bin_cross_entropy, decode_bins, rows, to_rows};
use crate::nn::grid::{nocs_grid, trilinear_sample_rows};
use crate::{Error, Result};
use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

pub mod canonical;
pub mod config;
pub mod released;
pub mod volume;

pub use canonical::bin_confidence;
use canonical::CanonicalNet;
pub use config::{Config, InferenceOptions, TrainingSettings};
use volume::VolumeNet;

/// The model name stored in `config.json`.
pub const MODEL_NAME: &str = "garmentnets";

/// Which stage a [`GarmentNets`] trains (the original trains them one after the other).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Stage 1: PointNet++ and the NOCS head, cross-entropy.
    Canonical,
    /// Stage 2: volume, UNet3D and decoders, stage 1 frozen.
    Volume,
}

/// The named loss terms of one training step (weighted sum in `total`; terms of the other stage are NaN).
#[derive(Debug, Clone)]
pub struct Losses {
    /// The weighted sum of the active stage's terms (what the optimiser steps on).
    pub total: Tensor,
    /// Stage 1: NOCS bin cross-entropy.
    pub nocs_ce: f32,
    /// Stage 1 with [`Config::grip_head`]: the grip point's bin cross-entropy (NaN without the head, and on a
    /// batch with no grip target).
    pub grip_ce: f32,
    /// Stage 2: winding-number MSE.
    pub wnf_mse: f32,
    /// Stage 2: warp-field position MSE.
    pub warp_mse: f32,
}

/// Stage 1's output for a batch.
#[derive(Debug, Clone)]
pub struct Canonical {
    /// (B, N, bins, 3).
    pub logits: Tensor,
    /// (B, N, F) per-point features.
    pub features: Tensor,
    /// (B, bins, 3) the grip point's NOCS logits, with [`Config::grip_head`].
    pub grip_logits: Option<Tensor>,
    /// The input points in their frames' local coordinates (B·N rows), and the frames.
    pub local: Vec<[f32; 3]>,
    /// The per-frame local frames the network worked in (world frames without canonical yaw).
    pub frames: Vec<LocalFrame>,
}

/// One frame's full inference.
#[derive(Debug, Clone)]
pub struct InferenceOutput {
    /// Argmax NOCS of the points.
    pub nocs: Vec<[f32; 3]>,
    /// Largest softmax probability per axis.
    pub confidence: Vec<[f32; 3]>,
    /// Warp-field positions of the mesh queries.
    pub mesh_points: Vec<[f32; 3]>,
    /// The reconstructed surface, when asked for.
    pub surface: Option<Surface>,
}

/// GarmentNets: stage 1 (`canonical.*`) and stage 2 (`volume.*`).
#[derive(Debug, Clone)]
pub struct GarmentNets {
    cfg: Config,
    canonical: CanonicalNet,
    volume: VolumeNet,
    stage: Stage,
    extract_surface: bool,
    device: Device,
}

fn check_rows(name: &str, v: &[[f32; 3]], want: usize) -> Result<()> {
    if v.len() != want {
        return Err(Error::invalid(format!(
            "garmentnets: {name} has {} rows, expected {want}",
            v.len()
        )));
    }
    if v.is_empty() {
        return Ok(());
    }
    check_points(v, &format!("garmentnets: {name}"))
}

impl GarmentNets {
    /// Builds the network (training stage 1, no surface extraction).
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        cfg.check()?;
        Ok(Self {
            cfg: cfg.clone(),
            canonical: CanonicalNet::new(cfg, vb.pp("canonical"))?,
            volume: VolumeNet::new(cfg, vb.pp("volume"))?,
            stage: Stage::Canonical,
            extract_surface: false,
            device: vb.device().clone(),
        })
    }

    /// Loads a checkpoint by name or path (`hub::resolve`).
    ///
    /// ```
    /// use gaptdar::models::garmentnets::GarmentNets;
    /// let model = GarmentNets::from_pretrained("garmentnets-shirt", &candle_core::Device::Cpu)?;
    /// assert_eq!(model.config().num_points, 1000);
    /// # Ok::<(), gaptdar::Error>(())
    /// ```
    pub fn from_pretrained(name: &str, device: &Device) -> Result<Self> {
        crate::hub::load_model(name, device, |cfg: &Config, vb| Self::new(cfg, vb))
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Chooses the stage [`Trainable::loss`] trains.
    pub fn set_stage(&mut self, stage: Stage) {
        self.stage = stage;
    }

    /// The stage being trained.
    pub fn stage(&self) -> Stage {
        self.stage
    }

    /// Stage 1 on B frames (B·N rows of positions and colours).
    pub fn canonical(
        &self,
        pos: &[[f32; 3]],
        rgb: &[[f32; 3]],
        b: usize,
        train: bool,
    ) -> Result<Canonical> {
        self.canonical_with_fps_starts(pos, rgb, b, None, train)
    }

    /// [`GarmentNets::canonical`] with the PointNet++ FPS start rows given (SA1's B, then SA2's B; e.g. those
    /// the released code drew at random, [`crate::nn::point::PointNet2::forward_with_starts_t`]).
    pub fn canonical_with_fps_starts(
        &self,
        pos: &[[f32; 3]],
        rgb: &[[f32; 3]],
        b: usize,
        fps_starts: Option<&[usize]>,
        train: bool,
    ) -> Result<Canonical> {
        let n = self.cfg.num_points;
        check_rows("points", pos, b * n)?;
        check_rows("colours", rgb, b * n)?;
        let (local, frames) = fit_clouds(pos, b, self.cfg.centered, self.cfg.canonical_yaw);
        let (logits, features, grip_logits) =
            self.canonical
                .forward(&self.cfg, &local, rgb, b, fps_starts, &self.device, train)?;
        Ok(Canonical {
            logits,
            features,
            grip_logits,
            local,
            frames,
        })
    }

    /// Stage 2's feature volume from stage 1's (detached) output: points placed at their argmax NOCS.
    /// `nocs` and `confidence` (B, N, 3) are the decoded logits, computed once by the caller.
    pub fn feature_volume(
        &self,
        c: &Canonical,
        nocs: &[[f32; 3]],
        confidence: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let b = c.frames.len();
        self.volume.volume(
            &self.cfg,
            &c.features.detach(),
            nocs,
            &confidence.detach(),
            &c.local,
            b,
            &self.device,
            train,
        )
    }

    /// Winding numbers (B, Q) at NOCS queries (B·Q rows).
    pub fn winding_number(
        &self,
        volume: &Tensor,
        queries: &[[f32; 3]],
        train: bool,
    ) -> Result<Tensor> {
        let f = self.volume.read(&self.cfg, volume, queries)?;
        Ok(self.volume.wnf_decoder.forward_t(&f, train)?.squeeze(2)?)
    }

    /// Task-space positions (B, Q, 3) of NOCS queries (B·Q rows); `frames` take the decoder's local output back
    /// to the world (turn by −yaw, add the centroid).
    pub fn warp(
        &self,
        volume: &Tensor,
        queries: &[[f32; 3]],
        frames: &[LocalFrame],
        train: bool,
    ) -> Result<Tensor> {
        let b = volume.dim(0)?;
        let q = queries.len() / b.max(1);
        let f = self.volume.read(&self.cfg, volume, queries)?;
        // (B, Q, 3) in each frame's local coordinates
        let out = self.volume.warp_decoder.forward_t(&f, train)?;
        let rot = turn_matrices(frames, true, &self.device)?;
        let shift: Vec<[f32; 3]> = frames.iter().map(|fr| fr.centroid).collect();
        let shift = rows(&shift, b, &self.device)?;
        Ok(out
            .matmul(&rot)?
            .broadcast_add(&shift.broadcast_as((b, q, 3))?)?)
    }

    /// The training loss of the current [`Stage`] on frame k+1 of each pair (GarmentNets sees one frame).
    pub fn forward_train(&self, x: &PairBatch) -> Result<Losses> {
        self.forward_train_t(x, true)
    }

    /// [`GarmentNets::forward_train`] in training (`train`) or inference mode (validation).
    pub fn forward_train_t(&self, x: &PairBatch, train: bool) -> Result<Losses> {
        let _span = tracing::info_span!("garmentnets.loss").entered();
        let b = x.batch_size;
        if b == 0 {
            return Err(Error::invalid("garmentnets: empty batch"));
        }
        check_rows("gt_nocs2", &x.gt_nocs2, b * self.cfg.num_points)?;
        let [w_ce, w_wnf, w_warp] = self.cfg.training.loss_weights;
        match self.stage {
            Stage::Canonical => {
                let c = self.canonical(&x.pos2, &x.rgb2, b, train)?;
                let ce = bin_cross_entropy(&c.logits, &x.gt_nocs2)?;
                let nocs_ce = ce.to_scalar::<f32>()?;
                let mut total = (ce * w_ce)?;
                let mut grip_ce = f32::NAN;
                if let Some(logits) = &c.grip_logits {
                    if let Some(g) = grip_cross_entropy(logits, &x.gt_grip_nocs)? {
                        grip_ce = g.to_scalar::<f32>()?;
                        total = (total + (g * self.cfg.training.grip_loss_weight)?)?;
                    }
                }
                Ok(Losses {
                    nocs_ce,
                    grip_ce,
                    wnf_mse: f32::NAN,
                    warp_mse: f32::NAN,
                    total,
                })
            }
            Stage::Volume => {
                let q = self.cfg.training.volume_queries.count;
                check_rows("volume_queries", &x.volume_queries, b * q)?;
                if x.volume_wnf.len() != b * q {
                    return Err(Error::invalid(format!(
                        "garmentnets: {} winding-number targets for {} queries",
                        x.volume_wnf.len(),
                        b * q
                    )));
                }
                check_rows(
                    "gt_mesh_nocs",
                    &x.gt_mesh_nocs,
                    b * self.cfg.num_mesh_queries,
                )?;
                // Stage 1 frozen: eval mode, and its outputs detached.
                let c = self.canonical(&x.pos2, &x.rgb2, b, false)?;
                let nocs = to_rows(&decode_bins(&c.logits)?)?;
                let volume = self.feature_volume(&c, &nocs, &bin_confidence(&c.logits)?, train)?;
                let frames = &c.frames;
                let wnf = self.winding_number(&volume, &x.volume_queries, train)?;
                let wnf_gt = Tensor::from_vec(x.volume_wnf.clone(), (b, q), &self.device)?;
                let wnf_mse = candle_nn::loss::mse(&wnf, &wnf_gt)?;
                let warped = self.warp(&volume, &x.gt_mesh_nocs, frames, train)?;
                let warp_mse =
                    candle_nn::loss::mse(&warped, &rows(&x.gt_mesh_points, b, &self.device)?)?;
                let total = ((&wnf_mse * w_wnf)? + (&warp_mse * w_warp)?)?;
                Ok(Losses {
                    nocs_ce: f32::NAN,
                    grip_ce: f32::NAN,
                    wnf_mse: wnf_mse.to_scalar::<f32>()?,
                    warp_mse: warp_mse.to_scalar::<f32>()?,
                    total,
                })
            }
        }
    }

    /// One frame: point NOCS, warp-field positions of `mesh_nocs`, and (if `surface`) the reconstructed mesh.
    pub fn infer(
        &self,
        pos: &[[f32; 3]],
        rgb: &[[f32; 3]],
        mesh_nocs: &[[f32; 3]],
        surface: bool,
    ) -> Result<InferenceOutput> {
        let _span = tracing::info_span!("garmentnets.infer").entered();
        check_rows("mesh queries", mesh_nocs, mesh_nocs.len())?;
        let c = self.canonical(pos, rgb, 1, false)?;
        let nocs = to_rows(&decode_bins(&c.logits)?)?;
        let confidence = bin_confidence(&c.logits)?;
        let volume = self.feature_volume(&c, &nocs, &confidence, false)?;
        let confidence = to_rows(&confidence)?;
        let frames = &c.frames;
        let mesh_points = to_rows(&self.warp(&volume, mesh_nocs, frames, false)?)?;
        let surface = if surface {
            Some(self.surface(&volume, frames)?)
        } else {
            None
        };
        Ok(InferenceOutput {
            nocs,
            confidence,
            mesh_points,
            surface,
        })
    }

    /// The winding number decoded on the `surface_resolution`³ NOCS grid (x slowest) of a one-frame volume
    /// (1, C, d, d, d), in chunks. On the CPU with inference maps only: the decoder's BatchNorms folded into its linear maps
    /// ([`FoldedMlp`](crate::nn::point::FoldedMlp)), and its first map applied to the d³ voxels before the
    /// trilinear read, which commutes with an affine map (the corner weights sum to one): the same field as
    /// [`GarmentNets::winding_number`] to rounding, at a fraction of the cost (docs/benchmarks.md, "GarmentNets").
    pub fn decode_field(&self, volume: &Tensor) -> Result<Vec<f32>> {
        let (b, c, d, h, w) = volume.dims5()?;
        if b != 1 {
            return Err(Error::invalid(format!(
                "garmentnets: the surface is decoded one frame at a time, got a volume of {b}"
            )));
        }
        let r = self.cfg.inference.surface_resolution;
        let step = 1.0 / (r - 1) as f32;
        let grid: Vec<[f32; 3]> = (0..r * r * r)
            .map(|i| [i / (r * r), (i / r) % r, i % r].map(|v| v as f32 * step))
            .collect();
        if !volume.device().is_cpu() {
            // a GPU decodes the grid with the tensor ops where the volume lives
            let mut out = Vec::with_capacity(grid.len());
            for chunk in grid.chunks(1 << 16) {
                let field = self.winding_number(volume, chunk, false)?;
                out.extend(field.flatten_all()?.to_vec1::<f32>()?);
            }
            return Ok(out);
        }
        let mlp = self.volume.wnf_decoder.folded()?;
        // (1, C, d, h, w) -> (d·h·w, C) -> first map (d·h·w, H1), read at the queries below
        let voxels = volume.permute((0, 2, 3, 4, 1))?.reshape((d * h * w, c))?;
        let first = mlp.affine(0, &voxels)?;
        let hidden = first.dim(1)?;
        let first = first.flatten_all()?.to_vec1::<f32>()?;
        let mut out = Vec::with_capacity(grid.len());
        for chunk in grid.chunks(1 << 16) {
            let at = nocs_grid(chunk, self.cfg.released_volume_axes);
            let mut pre = trilinear_sample_rows(&first, [1, d, h, w, hidden], &at)?;
            out.extend(mlp.forward_rows_after_affine(0, &mut pre)?);
        }
        Ok(out)
    }

    /// Marching cubes on the decoded field, the optional hole filter, and the warp field at every vertex.
    fn surface(&self, volume: &Tensor, frames: &[LocalFrame]) -> Result<Surface> {
        let _span = tracing::info_span!("garmentnets.surface").entered();
        let r = self.cfg.inference.surface_resolution;
        let field = self.decode_field(volume)?;
        let step = 1.0 / (r - 1) as f32;
        let mut canonical = marching_cubes(
            &field,
            [r, r, r],
            self.cfg.inference.surface_level,
            [0.0; 3],
            [step; 3],
        )?;
        if let Some(t) = self.cfg.inference.hole_gradient_threshold {
            let g = gaussian_gradient_magnitude(&field, [r, r, r], 0.5)?;
            // GarmentNets reads the gradient at each vertex's floor voxel.
            let at: Vec<f32> = canonical
                .verts
                .iter()
                .map(|v| {
                    let i = v.map(|x| ((x / step).floor().max(0.0) as usize).min(r - 1));
                    g[(i[0] * r + i[1]) * r + i[2]]
                })
                .collect();
            canonical = remove_faces_below(&canonical, &at, t);
        }
        let nocs = canonical.verts.clone();
        let verts = if nocs.is_empty() {
            Vec::new()
        } else {
            to_rows(&self.warp(volume, &nocs, frames, false)?)?
        };
        Ok(Surface {
            verts,
            faces: canonical.faces,
            nocs,
        })
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }
}

/// The released grip-point loss: cross-entropy over the bins per axis of grip logits (B, bins, 3) against
/// [`PairBatch::gt_grip_nocs`] (one target per frame, binned as the released `VirtualGrid` bins NOCS, like the
/// per-point targets), the mean over the frames that have a target × 3 axes (`nn.CrossEntropyLoss` on
/// `(B, bins, 3)` logits). `None` when no frame has a target; an error when the targets are not one per frame.
pub fn grip_cross_entropy(logits: &Tensor, targets: &[Option<[f32; 3]>]) -> Result<Option<Tensor>> {
    let (b, bins, _) = logits.dims3()?;
    if targets.len() != b {
        return Err(Error::invalid(format!(
            "garmentnets: {} grip targets for {b} frames (the grip head needs PairSizes::grip)",
            targets.len()
        )));
    }
    let (rows, points): (Vec<u32>, Vec<[f32; 3]>) = targets
        .iter()
        .enumerate()
        .filter_map(|(i, t)| t.map(|p| (i as u32, p)))
        .unzip();
    if rows.is_empty() {
        return Ok(None);
    }
    check_rows("gt_grip_nocs", &points, rows.len())?;
    let k = rows.len();
    let picked = if k == b {
        logits.clone()
    } else {
        logits.index_select(&Tensor::new(rows, logits.device())?, 0)?
    };
    Ok(Some(bin_cross_entropy(
        &picked.reshape((k, 1, bins, 3))?,
        &points,
    )?))
}

impl PoseTracker for GarmentNets {
    fn name(&self) -> &str {
        MODEL_NAME
    }

    fn sizes(&self) -> Option<PairSizes> {
        Some(self.cfg.pair_sizes())
    }

    fn set_surface_extraction(&mut self, on: bool) {
        self.extract_surface = on;
    }

    /// Frame by frame: the previous frame and NOCS are not used (GarmentNets has no memory).
    fn step(&mut self, obs: &Observation) -> Result<Prediction> {
        let n = self.cfg.num_points;
        if obs.points.len() != n {
            return Err(Error::invalid(format!(
                "garmentnets expects {n} points per frame, got {}",
                obs.points.len()
            )));
        }
        let inf = self.infer(obs.points, obs.rgb, obs.mesh_nocs, self.extract_surface)?;
        Ok(Prediction {
            nocs: inf.nocs,
            mesh_points: inf.mesh_points,
            refined_mesh_nocs: None,
            carried_nocs: None,
            plane_view: None,
            surface: inf.surface,
        })
    }
}

impl Trainable for GarmentNets {
    fn pair_sizes(&self) -> PairSizes {
        let mut s = self.cfg.pair_sizes();
        match self.stage {
            Stage::Canonical => s.volume = None, // stage 1 needs no winding-number targets
            Stage::Volume => s.grip = None,      // nor stage 2 grip targets (stage 1 is frozen)
        }
        s
    }

    fn loss_t(&self, batch: &PairBatch, train: bool) -> Result<(Tensor, Vec<(&'static str, f32)>)> {
        let l = self.forward_train_t(batch, train)?;
        let terms = match self.stage {
            Stage::Canonical if self.cfg.grip_head => vec![("ce", l.nocs_ce), ("grip", l.grip_ce)],
            Stage::Canonical => vec![("ce", l.nocs_ce)],
            Stage::Volume => vec![("wnf", l.wnf_mse), ("warp", l.warp_mse)],
        };
        Ok((l.total, terms))
    }
}
