//! GarmentNets (Chi & Song, ICCV 2021): category-level pose estimation of a garment from one frame, by canonical
//! coordinates, a canonical-space volume, a winding-number field and a warp field.
//!
//! The file follows the released code (`networks/pointnet2_nocs.py`, `networks/conv_implicit_wnf.py`, facts in
//! `../shared/notes/garmentnets.md` §1–§2) in its order:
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
//! prediction is unused (and mis-decoded) in the original evaluation.

use crate::contracts::{
    Observation, PairBatch, PairSizes, PoseTracker, Prediction, Surface, Trainable, VolumeSampling,
    NUM_PRESAMPLE,
};
use crate::geom::knn::check_points;
use crate::geom::local_frame::{fit_clouds, LocalFrame};
use crate::geom::marching_cubes::{
    gaussian_gradient_magnitude, marching_cubes, remove_faces_below,
};
use crate::hub::ModelConfig;
use crate::nn::bins::{bin_cross_entropy, decode_bins, nocs_bin, rows, to_rows};
use crate::nn::dense3d::{UNet3D, UNet3DConfig};
use crate::nn::grid::{grid_index, scatter_max_volume, trilinear_sample};
use crate::nn::point::{MlpOrder, PointNet2, PointNet2Config, SaLevel, SharedMlp};
use crate::{Error, Result};
use candle_core::{Device, Module, ModuleT, Tensor};
use candle_nn::{Dropout, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

/// The model name stored in `config.json`.
pub const MODEL_NAME: &str = "garmentnets";

/// How a GarmentNets checkpoint reconstructs the surface (inference options; `config.json`'s `"inference"`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Inference {
    /// Grid on which the winding number is decoded for marching cubes (128 in the original).
    pub surface_resolution: usize,
    /// Iso-level of the surface (0.5).
    pub surface_level: f32,
    /// GarmentNets' hole filter: faces with a vertex whose Gaussian gradient magnitude (σ = 0.5 voxel) of the
    /// decoded field is below this are removed; `None` keeps every face.
    pub hole_gradient_threshold: Option<f32>,
}

impl Inference {
    /// The original's: 128³, level 0.5, hole filter at 0.13.
    pub fn paper() -> Self {
        Inference {
            surface_resolution: 128,
            surface_level: 0.5,
            hole_gradient_threshold: Some(0.13),
        }
    }

    /// The CPU preset's: 64³, level 0.5, every face kept.
    pub fn tiny() -> Self {
        Inference {
            surface_resolution: 64,
            hole_gradient_threshold: None,
            ..Inference::paper()
        }
    }
}

impl Default for Inference {
    fn default() -> Self {
        Inference::paper()
    }
}

/// How GarmentNets trains (`training.json`): the winding-number queries and the loss weights.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Training {
    /// Winding-number training queries per frame.
    pub volume_queries: VolumeSampling,
    /// Loss weights: NOCS CE (stage 1); winding-number MSE and warp MSE (stage 2).
    pub loss_weights: [f64; 3],
}

impl Training {
    /// The original's: 6000 uniform queries, unit weights.
    pub fn paper() -> Self {
        Training {
            volume_queries: VolumeSampling {
                count: 6000,
                near_surface_fraction: 0.0,
                near_surface_sigma: 0.0,
                resolution: 128,
            },
            loss_weights: [1.0, 1.0, 1.0],
        }
    }

    /// The CPU preset's: 2000 queries, half near the surface; warp ×10.
    pub fn tiny() -> Self {
        Training {
            volume_queries: VolumeSampling {
                count: 2000,
                near_surface_fraction: 0.5,
                near_surface_sigma: 0.02,
                resolution: 64,
            },
            loss_weights: [1.0, 1.0, 10.0],
        }
    }
}

impl Default for Training {
    fn default() -> Self {
        Training::paper()
    }
}

/// Configuration: the architecture, mirroring `config.json`; the inference options under `"inference"`; the
/// training settings, which `config.json` never holds (`training.json`; [`crate::hub::ModelConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Config {
    /// Always `"garmentnets"`: a checkpoint of another model is refused by name.
    pub model: String,
    /// Points per frame.
    pub num_points: usize,
    /// Mesh NOCS queries per frame (tracking protocol and warp-field training targets).
    pub num_mesh_queries: usize,
    /// Voxel edge of the per-frame downsampling (the tracking models' input pipeline), metres.
    pub voxel_size: f32,
    /// Stage 1 backbone.
    pub pointnet2: PointNet2Config,
    /// Width of the per-point feature after the head (128).
    pub feature_dim: usize,
    /// Dropout of the per-point head (0.5 in the original).
    pub dropout: f32,
    /// NOCS bins per axis.
    pub nocs_bins: usize,
    /// Canonical volume edge (cells per axis).
    pub volume_size: usize,
    /// Hidden width of the per-point MLP before the scatter (its output is `unet.in_channels`).
    pub volume_hidden: usize,
    pub unet: UNet3DConfig,
    /// Hidden widths of both implicit decoders.
    pub decoder_hidden: [usize; 2],
    /// Not in the original, which works in the gripper frame (gripper at the origin): positions relative to the
    /// frame's centroid, added back to the warp output, since VR-Folding's world frame puts the garment anywhere
    /// on the table (the same decision as GarmentTracking's `warp_centered`).
    pub centered: bool,
    /// Not in the original: each frame is also turned about the vertical (Y) axis so that the principal axis of
    /// its points' horizontal spread lies along +x (the sign fixed by a positive third moment), and the warp output
    /// is turned back. VR-Folding garments lie on the table at any yaw, and one frame carries no memory of it
    /// (docs/models.md, "GarmentNets", run GN1: without it stage 1 learns only the marginal NOCS in 15 minutes).
    #[serde(default)]
    pub canonical_yaw: bool,
    /// Not in the original: each point's local (centred, turned) position joins its RGB as an input feature, as
    /// PointNet++'s own segmentation networks feed normalised xyz. The set abstractions see only relative
    /// positions, so without it a point's feature knows its neighbourhood's shape but not where on the garment it
    /// lies (docs/models.md, "GarmentNets", run GN2).
    #[serde(default)]
    pub xyz_features: bool,
    /// Inference options.
    #[serde(default)]
    pub inference: Inference,
    /// Training settings (`training.json`, not `config.json`).
    #[serde(default, skip_serializing)]
    pub training: Training,
}

impl ModelConfig for Config {
    const MODEL: &'static str = MODEL_NAME;
    const LEGACY_INFERENCE_KEYS: &'static [&'static str] = &[
        "surface_resolution",
        "surface_level",
        "hole_gradient_threshold",
    ];
    const LEGACY_TRAINING_KEYS: &'static [&'static str] = &["volume_queries", "loss_weights"];
    fn training_json(&self) -> Result<serde_json::Value> {
        Ok(serde_json::to_value(self.training)?)
    }
}

impl Config {
    /// The released code's settings (6000 points and queries, 32³ volume, 4-level UNet, 128³ decoding).
    pub fn paper() -> Self {
        Config {
            model: MODEL_NAME.into(),
            num_points: 6000,
            num_mesh_queries: 6000,
            voxel_size: 0.0025,
            pointnet2: PointNet2Config::paper(),
            feature_dim: 128,
            dropout: 0.5,
            nocs_bins: 64,
            volume_size: 32,
            volume_hidden: 137,
            unet: UNet3DConfig::paper(),
            decoder_hidden: [256, 256],
            centered: false,
            canonical_yaw: false,
            xyz_features: false,
            inference: Inference::paper(),
            training: Training::paper(),
        }
    }

    /// The CPU preset (docs/models.md, "GarmentNets"): 1000 points, narrow PointNet++ (32 neighbours), 64-d
    /// features, a 16³ volume with a 3-level UNet, half of the winding-number queries near the surface, 64³
    /// decoding, no dropout (short runs do not need it, and it keeps CPU training deterministic).
    pub fn tiny() -> Self {
        Config {
            model: MODEL_NAME.into(),
            num_points: 1000,
            num_mesh_queries: 2000,
            voxel_size: 0.005,
            pointnet2: PointNet2Config {
                in_channels: 6,
                sa1: SaLevel {
                    ratio: 0.5,
                    radius: 0.05,
                    k: 32,
                    mlp: vec![32, 32, 64],
                },
                sa2: SaLevel {
                    ratio: 0.25,
                    radius: 0.1,
                    k: 32,
                    mlp: vec![64, 64, 128],
                },
                global_mlp: vec![128, 256],
                fp3: vec![128, 128],
                fp2: vec![128, 64],
                fp1: vec![64, 64],
            },
            feature_dim: 64,
            dropout: 0.0,
            nocs_bins: 64,
            volume_size: 16,
            volume_hidden: 64,
            unet: UNet3DConfig {
                in_channels: 32,
                out_channels: 32,
                f_maps: 8,
                num_levels: 3,
                num_groups: 4,
            },
            decoder_hidden: [64, 64],
            centered: true,
            canonical_yaw: true,
            xyz_features: true,
            inference: Inference::tiny(),
            training: Training::tiny(),
        }
    }

    /// The per-frame sizes it trains and tracks at.
    pub fn pair_sizes(&self) -> PairSizes {
        PairSizes {
            num_presample: NUM_PRESAMPLE,
            num_points: self.num_points,
            num_mesh_queries: self.num_mesh_queries,
            voxel_size: self.voxel_size,
            volume: Some(self.training.volume_queries),
            planes: None,
        }
    }

    fn check(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("garmentnets config: {m}")));
        if self.model != MODEL_NAME {
            return bad(format!("model is {:?}", self.model));
        }
        if self.nocs_bins < 2 || self.num_points == 0 || self.num_mesh_queries == 0 {
            return bad("bins, points and queries must be positive".into());
        }
        if self.volume_size < 2 || self.inference.surface_resolution < 2 {
            return bad("volume and surface resolutions must be at least 2".into());
        }
        if self.training.volume_queries.count == 0 {
            return bad("volume_queries.count must be positive".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("dropout {} must be in [0, 1)", self.dropout));
        }
        let want = if self.xyz_features { 6 } else { 3 };
        if self.pointnet2.in_channels != want {
            return bad(format!(
                "the point features are RGB{}: pointnet2.in_channels must be {want}",
                if self.xyz_features {
                    " + local xyz"
                } else {
                    ""
                }
            ));
        }
        Ok(())
    }
}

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
    pub total: Tensor,
    pub nocs_ce: f32,
    pub wnf_mse: f32,
    pub warp_mse: f32,
}

/// Stage 1's output for a batch.
#[derive(Debug, Clone)]
pub struct Canonical {
    /// (B, N, bins, 3).
    pub logits: Tensor,
    /// (B, N, F) per-point features.
    pub features: Tensor,
    /// The input points in their frames' local coordinates (B·N rows), and the frames.
    pub local: Vec<[f32; 3]>,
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

// ---------------------------------------------------------------------------------------------------------------
// Stage 1: canonical coordinates
// ---------------------------------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
struct CanonicalNet {
    backbone: PointNet2,
    head: [Linear; 2],
    dropout: Dropout,
    nocs_head: Linear,
}

impl CanonicalNet {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let c = cfg.pointnet2.out_channels();
        let f = cfg.feature_dim;
        Ok(Self {
            backbone: PointNet2::new(&cfg.pointnet2, vb.pp("backbone"))?,
            head: [
                candle_nn::linear(c, f, vb.pp("head.0"))?,
                candle_nn::linear(f, f, vb.pp("head.1"))?,
            ],
            dropout: Dropout::new(cfg.dropout),
            nocs_head: candle_nn::linear(f, cfg.nocs_bins * 3, vb.pp("nocs_head"))?,
        })
    }

    fn forward(
        &self,
        cfg: &Config,
        pos: &[[f32; 3]],
        rgb: &[[f32; 3]],
        b: usize,
        dev: &Device,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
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
        let (h, _global) = self.backbone.forward_t(&x, pos, &vec![n; b], train)?;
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
        // (logits (B, N, bins, 3), features (B, N, F))
        Ok((logits, features.reshape((b, n, cfg.feature_dim))?))
    }
}

/// Per point and axis, the largest softmax probability over the bins of (B, N, bins, 3) logits → (B, N, 3).
pub fn bin_confidence(logits: &Tensor) -> Result<Tensor> {
    Ok(candle_nn::ops::softmax(logits, 2)?.max(2)?)
}

// ---------------------------------------------------------------------------------------------------------------
// Stage 2: canonical volume and implicit decoders
// ---------------------------------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
struct VolumeNet {
    point_mlp: SharedMlp,
    unet: UNet3D,
    wnf_decoder: SharedMlp,
    warp_decoder: SharedMlp,
}

impl VolumeNet {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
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
                true,
                vb.pp("wnf_decoder"),
            )?,
            warp_decoder: SharedMlp::new(
                &[c, h0, h1, 3],
                MlpOrder::ReluBn,
                true,
                vb.pp("warp_decoder"),
            )?,
        })
    }

    /// The feature volume (B, C, d, d, d) from per-point features placed at their predicted NOCS.
    #[allow(clippy::too_many_arguments)]
    fn volume(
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
    fn read(&self, volume: &Tensor, queries: &[[f32; 3]], dev: &Device) -> Result<Tensor> {
        let b = volume.dim(0)?;
        // grid_sample's x reads the last axis (iz): pass (z, y, x) so that each query axis reads its own axis.
        let grid: Vec<[f32; 3]> = queries
            .iter()
            .map(|q| [q[2] * 2.0 - 1.0, q[1] * 2.0 - 1.0, q[0] * 2.0 - 1.0])
            .collect();
        trilinear_sample(volume, &rows(&grid, b, dev)?)
    }
}

// ---------------------------------------------------------------------------------------------------------------
// The model
// ---------------------------------------------------------------------------------------------------------------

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
        let n = self.cfg.num_points;
        check_rows("points", pos, b * n)?;
        check_rows("colours", rgb, b * n)?;
        let (local, frames) = fit_clouds(pos, b, self.cfg.centered, self.cfg.canonical_yaw);
        let (logits, features) =
            self.canonical
                .forward(&self.cfg, &local, rgb, b, &self.device, train)?;
        Ok(Canonical {
            logits,
            features,
            local,
            frames,
        })
    }

    /// Stage 2's feature volume from stage 1's (detached) output: points placed at their argmax NOCS.
    /// `nocs` and `confidence` (B, N, 3) are the decoded logits, computed once by the caller.
    fn feature_volume(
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
        let f = self.volume.read(volume, queries, &self.device)?;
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
        let f = self.volume.read(volume, queries, &self.device)?;
        // (B, Q, 3) in each frame's local coordinates
        let out = self.volume.warp_decoder.forward_t(&f, train)?;
        let rot: Vec<f32> = frames
            .iter()
            .flat_map(|fr| LocalFrame::rotation_rows(-fr.yaw).into_iter().flatten())
            .collect();
        let rot = Tensor::from_vec(rot, (b, 3, 3), &self.device)?;
        let shift: Vec<[f32; 3]> = frames.iter().map(|fr| fr.centroid).collect();
        let shift = rows(&shift, b, &self.device)?;
        Ok(out
            .matmul(&rot)?
            .broadcast_add(&shift.broadcast_as((b, q, 3))?)?)
    }

    /// The training loss of the current [`Stage`] on frame k+1 of each pair (GarmentNets sees one frame).
    pub fn forward_train(&self, x: &PairBatch) -> Result<Losses> {
        let _span = tracing::info_span!("garmentnets.loss").entered();
        let b = x.batch_size;
        if b == 0 {
            return Err(Error::invalid("garmentnets: empty batch"));
        }
        check_rows("gt_nocs2", &x.gt_nocs2, b * self.cfg.num_points)?;
        let [w_ce, w_wnf, w_warp] = self.cfg.training.loss_weights;
        match self.stage {
            Stage::Canonical => {
                let c = self.canonical(&x.pos2, &x.rgb2, b, true)?;
                let ce = bin_cross_entropy(&c.logits, &x.gt_nocs2)?;
                Ok(Losses {
                    nocs_ce: ce.to_scalar::<f32>()?,
                    wnf_mse: f32::NAN,
                    warp_mse: f32::NAN,
                    total: (ce * w_ce)?,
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
                let volume = self.feature_volume(&c, &nocs, &bin_confidence(&c.logits)?, true)?;
                let frames = &c.frames;
                let wnf = self.winding_number(&volume, &x.volume_queries, true)?;
                let wnf_gt = Tensor::from_vec(x.volume_wnf.clone(), (b, q), &self.device)?;
                let wnf_mse = candle_nn::loss::mse(&wnf, &wnf_gt)?;
                let warped = self.warp(&volume, &x.gt_mesh_nocs, frames, true)?;
                let warp_mse =
                    candle_nn::loss::mse(&warped, &rows(&x.gt_mesh_points, b, &self.device)?)?;
                let total = ((&wnf_mse * w_wnf)? + (&warp_mse * w_warp)?)?;
                Ok(Losses {
                    nocs_ce: f32::NAN,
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

    /// The winding number decoded on the `surface_resolution`³ NOCS grid (x slowest), in chunks.
    pub fn decode_field(&self, volume: &Tensor) -> Result<Vec<f32>> {
        let r = self.cfg.inference.surface_resolution;
        let step = 1.0 / (r - 1) as f32;
        let grid: Vec<[f32; 3]> = (0..r * r * r)
            .map(|i| [i / (r * r), (i / r) % r, i % r].map(|v| v as f32 * step))
            .collect();
        let mut out = Vec::with_capacity(grid.len());
        for chunk in grid.chunks(1 << 16) {
            out.extend(
                self.winding_number(volume, chunk, false)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            );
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
        if self.stage == Stage::Canonical {
            s.volume = None; // stage 1 needs no winding-number targets
        }
        s
    }

    fn loss(&self, batch: &PairBatch) -> Result<(Tensor, Vec<(&'static str, f32)>)> {
        let l = self.forward_train(batch)?;
        let terms = match self.stage {
            Stage::Canonical => vec![("ce", l.nocs_ce)],
            Stage::Volume => vec![("wnf", l.wnf_mse), ("warp", l.warp_mse)],
        };
        Ok((l.total, terms))
    }
}
