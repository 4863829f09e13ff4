//! GarmentTracking (Xue et al., CVPR 2023): category-level garment pose tracking by inter-frame fusion, NOCS
//! refinement and a canonical-to-task-space warp field.
//!
//! The file follows the released pipeline (`networks/tracking_network.py::GarmentTrackingPipeline`, facts in
//! `../shared/notes/garmenttracking.md` §2) in its order:
//! - **Stage 1 — NOCS predictor**: one sparse ResUNet shared by frames k and k+1 (RGB features, 2.5 mm voxels);
//!   a fusion transformer whose template is frame k with `[xyz, previous NOCS]` as positional embedding and
//!   whose search is frame k+1 with its xyz; a fused-feature MLP 64→128→128; a NOCS head 128→128→128→192 that
//!   classifies each axis into 64 bins (`clamp(trunc(p·63), 0, 63)`, decoded `idx/63`).
//! - **Stage 2 — NOCS refiner**: a point MiniPointNet over `[nocs, pos, logits.detach(), feature.detach()]`
//!   gives Δlogits; a mesh MiniPointNet over the mesh NOCS queries gives a per-axis scale and offset about 0.5.
//! - **Stage 3 — warp field**: per-point `[feature | offset inside its voxel | pos]` → MLP → scatter-max into a
//!   32³ NOCS volume → UNet3D → trilinear sampling at the mesh NOCS queries → MLP → the task-space position of
//!   each query.
//! - **Loss**: `CE + CE(refined) + 10·MSE(mesh NOCS) + 10·MSE(warp)`; stage 3 is teacher-forced with GT NOCS.
//!
//! Deviation (docs/models.md): the released code samples the volume with query x on the volume's last axis
//! (NOCS z); here each query axis samples its own axis. Checkpoints of the original code therefore do not load.

use crate::geom::knn::propagate;
use crate::geom::local_frame::{fit_clouds, to_local_clouds, LocalFrame};
use crate::nn::attention::FusionTransformer;
use crate::nn::dense3d::{UNet3D, UNet3DConfig};
use crate::nn::grid::{grid_index, scatter_max_volume, trilinear_sample};
use crate::nn::ops::expand_points;
use crate::nn::point::{MlpOrder, PointNet, SharedMlp};
use crate::nn::resunet::{ResUNetConfig, SparseResUNet};
use crate::nn::sparse::{VoxelReduce, Voxelization};
use crate::track::{Observation, PoseTracker, Prediction};
use crate::train::{PairBatch, PairSizes, Trainable};
use crate::{Error, Result};
use candle_core::{Device, Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

fn unit_temperature() -> f64 {
    1.0
}

fn default_warp_base_sigma() -> f32 {
    0.02
}

/// The model name stored in `config.json`.
pub const MODEL_NAME: &str = "garmenttracking";

/// Which head's logits tracking decodes the point NOCS from ([`FusionConfig::tracked_nocs_head`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NocsHead {
    /// The refiner's logits, as the released code tracks.
    #[default]
    Refined,
    /// The stage-1 predictor's logits.
    Stage1,
    /// The mean of both heads' logits: the softmax of the mean is the normalised geometric mean of the two
    /// heads' distributions (a product of experts of two heads trained on the same target).
    Ensemble,
}

/// The point NOCS a tracking step reports and, where they differ, the ones it carries
/// ([`FusionConfig::reported_point_nocs`]).
pub type ReportedNocs = (Vec<[f32; 3]>, Option<Vec<[f32; 3]>>);

/// Point NOCS rows from logits (B, N, bins, 3): the released `argmax/(bins − 1)` for window 0, else the windowed
/// soft decoding ([`crate::nn::bins::decode_bins_soft`]).
fn decode_window(logits: &Tensor, window: usize) -> Result<Vec<[f32; 3]>> {
    match window {
        0 => to_rows(&decode_bins(logits)?),
        w => crate::nn::bins::decode_bins_soft(logits, w),
    }
}

/// Settings of the fusion stage (stage 1 NOCS predictor and stage 2 refiner), shared with GaPT-DAR, whose §4.1
/// is this stage. Flattened into each model's `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FusionConfig {
    /// Points per frame (the transformer needs exactly this many).
    pub num_points: usize,
    /// Mesh NOCS queries per frame.
    pub num_mesh_queries: usize,
    /// Voxel edge of the sparse backbone, metres.
    pub voxel_size: f32,
    pub backbone: ResUNetConfig,
    /// Transformer width (= backbone output channels).
    pub d_model: usize,
    pub ffn_hidden: usize,
    pub dropout: f64,
    /// Softmax temperature of the attention scores (cosine similarities): 1 in the released code.
    #[serde(default = "unit_temperature")]
    pub attention_temperature: f64,
    /// Not in the released code: the search side's positional embedding also gets the previous NOCS of each
    /// point's nearest frame-k point, `[xyz, nocs_k(nn)]` (docs/models.md, "Decisions").
    #[serde(default)]
    pub search_nocs_prior: bool,
    /// Not in the released code: the stage-1 logits are a residual on a Gaussian log-prior over the bins centred
    /// on that same nearest-previous NOCS, `−(centre − nocs_k(nn))² / 2σ²`, with σ this value in NOCS units; 0 =
    /// off (docs/models.md, "Decisions"). The network then starts from nearest-neighbour propagation and learns
    /// the correction instead of learning to copy the previous NOCS through 64 bins.
    #[serde(default)]
    pub nocs_logit_prior: f64,
    /// Not in the released code: the weight ε of a uniform component in the logit prior,
    /// `ln((1 − ε)·Gaussian + ε/bins)`, so that where the nearest previous NOCS is far off (a fold brings another
    /// layer under the point) the cross-entropy is bounded by `−ln(ε/bins)` instead of growing with the squared
    /// distance — otherwise those points dominate the loss and the head learns to flatten the prior everywhere
    /// (docs/models.md, "Decisions"). 0 = the bare Gaussian.
    #[serde(default)]
    pub nocs_prior_floor: f64,
    /// Not in the released code: tracking decodes point NOCS as the softmax-weighted mean of the bin centres within
    /// this many bins of the argmax ([`crate::nn::bins::decode_bins_soft`]); 0 = the released `argmax/(bins−1)`,
    /// which sits on a bin's lower edge and so half a bin low (docs/models.md, "Decisions").
    #[serde(default)]
    pub soft_decode_window: usize,
    /// Not in the released code (which tracks with the refined logits, the default): the head whose logits give
    /// the tracked point NOCS. Inference only; both heads are trained either way (docs/models.md, "Decisions").
    #[serde(default)]
    pub tracked_nocs_head: NocsHead,
    /// Not in the released code: the soft-decoding window of the point NOCS a tracking step *reports*
    /// ([`Prediction::nocs`]) where it differs from the [`FusionConfig::soft_decode_window`] of those it carries to
    /// the next step and places the warp field by ([`Prediction::carried_nocs`]); `None` = the same (every preset:
    /// the bundled checkpoint was trained and carded without it). 63 reports the whole softmax expectation (the
    /// posterior mean) while the next step's prior stays centred on the sharp windowed mode: the same tracking,
    /// lower D_nocs (docs/models.md, "Decisions").
    #[serde(default)]
    pub report_decode_window: Option<usize>,
    /// Fused per-point feature width.
    pub feature_dim: usize,
    /// NOCS bins per axis.
    pub nocs_bins: usize,
    /// Refiner widths: point MiniPointNet, mesh MiniPointNet, mesh global MiniPointNet, the two heads' hidden.
    pub refiner_point: [usize; 3],
    pub refiner_mesh: [usize; 3],
    pub refiner_mesh_global: [usize; 3],
    pub refiner_point_head: [usize; 2],
    pub refiner_mesh_head: [usize; 2],
}

impl FusionConfig {
    /// The released code's settings: 4000 points, 6000 queries, 2.5 mm voxels, d = 64, features 128.
    pub fn paper() -> Self {
        FusionConfig {
            num_points: 4000,
            num_mesh_queries: 6000,
            voxel_size: 0.0025,
            backbone: ResUNetConfig::paper(),
            d_model: 64,
            ffn_hidden: 64,
            dropout: 0.1,
            attention_temperature: 1.0,
            search_nocs_prior: false,
            nocs_logit_prior: 0.0,
            nocs_prior_floor: 0.0,
            soft_decode_window: 0,
            tracked_nocs_head: NocsHead::Refined,
            report_decode_window: None,
            feature_dim: 128,
            nocs_bins: 64,
            refiner_point: [256, 256, 1024],
            refiner_mesh: [64, 128, 1024],
            refiner_mesh_global: [512, 512, 1024],
            refiner_point_head: [1024, 512],
            refiner_mesh_head: [512, 256],
        }
    }

    /// The CPU preset: 1000 points, 2000 queries, 5 mm voxels, d = 32, features 64, narrow refiner, and the
    /// nearest-previous-NOCS prior on the search side (docs/models.md has the measurements behind it).
    pub fn tiny() -> Self {
        let mut backbone = ResUNetConfig::small();
        backbone.out_channels = 32;
        FusionConfig {
            num_points: 1000,
            num_mesh_queries: 2000,
            voxel_size: 0.005,
            backbone,
            d_model: 32,
            ffn_hidden: 32,
            dropout: 0.0,
            attention_temperature: 1.0,
            search_nocs_prior: true,
            nocs_logit_prior: 0.0,
            nocs_prior_floor: 0.0,
            soft_decode_window: 0,
            tracked_nocs_head: NocsHead::Refined,
            report_decode_window: None,
            feature_dim: 64,
            nocs_bins: 64,
            refiner_point: [64, 64, 128],
            refiner_mesh: [32, 64, 128],
            refiner_mesh_global: [64, 64, 128],
            refiner_point_head: [128, 64],
            refiner_mesh_head: [64, 32],
        }
    }

    /// A tracking step's observation as a batch of one, after checking its sizes against this config (`model`
    /// names the model in the error).
    pub fn observation_batch(&self, model: &str, obs: &Observation) -> Result<Batch> {
        let (n, m) = (self.num_points, self.num_mesh_queries);
        if obs.points.len() != n || obs.prev_points.len() != n || obs.mesh_nocs.len() != m {
            return Err(Error::invalid(format!(
                "{model} expects {n} points and {m} mesh queries per frame, got {} / {} / {}",
                obs.points.len(),
                obs.prev_points.len(),
                obs.mesh_nocs.len()
            )));
        }
        Ok(Batch {
            batch_size: 1,
            pos1: obs.prev_points.to_vec(),
            rgb1: obs.prev_rgb.to_vec(),
            nocs1: obs.prev_nocs.to_vec(),
            pos2: obs.points.to_vec(),
            rgb2: obs.rgb.to_vec(),
            mesh_nocs: obs.mesh_nocs.to_vec(),
            ..Default::default()
        })
    }

    /// The per-frame sizes the fusion stage trains and tracks at.
    pub fn pair_sizes(&self) -> PairSizes {
        PairSizes {
            num_presample: 8000,
            num_points: self.num_points,
            num_mesh_queries: self.num_mesh_queries,
            voxel_size: self.voxel_size,
            volume: None,
        }
    }

    /// Point NOCS rows from logits (B, N, bins, 3), by [`FusionConfig::soft_decode_window`].
    pub fn decode_point_nocs(&self, logits: &Tensor) -> Result<Vec<[f32; 3]>> {
        decode_window(logits, self.soft_decode_window)
    }

    /// The tracked point NOCS rows of a forward pass: the logits of [`FusionConfig::tracked_nocs_head`], decoded by
    /// [`FusionConfig::decode_point_nocs`].
    pub fn tracked_point_nocs(&self, out: &Output) -> Result<Vec<[f32; 3]>> {
        self.decode_point_nocs(&self.tracked_logits(out)?)
    }

    /// The logits (B, N, bins, 3) of [`FusionConfig::tracked_nocs_head`].
    pub fn tracked_logits(&self, out: &Output) -> Result<Tensor> {
        Ok(match self.tracked_nocs_head {
            NocsHead::Refined => out.refined_logits.clone(),
            NocsHead::Stage1 => out.logits.clone(),
            NocsHead::Ensemble => ((&out.logits + &out.refined_logits)? * 0.5)?,
        })
    }

    /// The point NOCS a tracking step reports and, where they differ from the `tracked` ones
    /// ([`FusionConfig::tracked_point_nocs`] of the same output), the tracked ones to carry instead: by
    /// [`FusionConfig::report_decode_window`]. Without a report window the tracked rows are returned as they are.
    pub fn reported_point_nocs(
        &self,
        out: &Output,
        tracked: Vec<[f32; 3]>,
    ) -> Result<ReportedNocs> {
        match self.report_decode_window {
            Some(w) if w != self.soft_decode_window => {
                Ok((decode_window(&self.tracked_logits(out)?, w)?, Some(tracked)))
            }
            _ => Ok((tracked, None)),
        }
    }

    /// Checks the fields' consistency; `model` names the model in the error.
    pub fn check(&self, model: &str) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("{model} config: {m}")));
        if self.soft_decode_window >= self.nocs_bins {
            return bad(format!(
                "soft_decode_window {} must be below nocs_bins {}",
                self.soft_decode_window, self.nocs_bins
            ));
        }
        if let Some(w) = self.report_decode_window.filter(|&w| w >= self.nocs_bins) {
            return bad(format!(
                "report_decode_window {w} must be below nocs_bins {}",
                self.nocs_bins
            ));
        }
        if self.backbone.out_channels != self.d_model {
            return bad(format!(
                "backbone out_channels {} must equal d_model {}",
                self.backbone.out_channels, self.d_model
            ));
        }
        if !(self.attention_temperature > 0.0 && self.attention_temperature <= 80.0) {
            return bad(format!(
                "attention_temperature {} must be in (0, 80]",
                self.attention_temperature
            ));
        }
        if !(self.nocs_logit_prior >= 0.0 && self.nocs_logit_prior.is_finite()) {
            return bad(format!(
                "nocs_logit_prior {} must be finite and ≥ 0",
                self.nocs_logit_prior
            ));
        }
        if !(0.0..1.0).contains(&self.nocs_prior_floor) {
            return bad(format!(
                "nocs_prior_floor {} must be in [0, 1)",
                self.nocs_prior_floor
            ));
        }
        if self.nocs_bins < 2 || self.num_points == 0 || self.num_mesh_queries == 0 {
            return bad("bins, points and queries must be positive".into());
        }
        Ok(())
    }
}

/// Configuration; mirrors `config.json` (the fusion-stage fields are flattened into it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Config {
    /// Always `"garmenttracking"`: a checkpoint of another model is refused by name.
    pub model: String,
    /// Stages 1 and 2.
    #[serde(flatten)]
    pub fusion: FusionConfig,
    /// Warp-field volume edge (voxels per axis).
    pub volume_size: usize,
    /// Per-point MLP before the scatter: hidden width (its output is `unet.in_channels`).
    pub volume_hidden: usize,
    pub unet: UNet3DConfig,
    /// Warp decoder hidden widths.
    pub warp_hidden: [usize; 2],
    /// Not in the released code: the warp field sees positions relative to the frame's centroid and adds it
    /// back (docs/models.md, "Decisions"). Off in `paper()`, on in `tiny()`.
    #[serde(default)]
    pub warp_centered: bool,
    /// Not in the released code: both frames of a pair are taken into frame k+1's local frame on the table (its
    /// centroid, and the yaw that puts the principal axis of its horizontal spread along +x,
    /// [`crate::geom::local_frame`]) before the network, and the warp output back to the world. Garments lie on the
    /// table at any yaw; without it the warp field must learn rotation equivariance (docs/models.md, run C4).
    /// Off in `paper()`, on in `tiny()`.
    #[serde(default)]
    pub canonical_yaw: bool,
    /// Not in the released code: the warp decoder predicts an offset from a base position, the Gaussian-weighted
    /// mean (σ = [`Config::warp_base_sigma`], NOCS units) of the observed positions of the `warp_base_knn` points
    /// whose NOCS are nearest the query, and sees that base and the NOCS distance to the nearest point; 0 = off
    /// (absolute positions, as released). Visible parts then start where nearest-neighbour placement puts them
    /// and the field learns what is hidden (docs/models.md, "Decisions"). Off in `paper()`, 8 in `tiny()`.
    #[serde(default)]
    pub warp_base_knn: usize,
    #[serde(default = "default_warp_base_sigma")]
    pub warp_base_sigma: f32,
    /// Loss weights: CE, refined CE, mesh NOCS MSE, warp MSE.
    pub loss_weights: [f64; 4],
}

impl Config {
    /// The released code's settings.
    pub fn paper() -> Self {
        Config {
            model: MODEL_NAME.into(),
            fusion: FusionConfig::paper(),
            volume_size: 32,
            volume_hidden: 256,
            unet: UNet3DConfig::paper(),
            warp_hidden: [256, 256],
            warp_centered: false,
            canonical_yaw: false,
            warp_base_knn: 0,
            warp_base_sigma: default_warp_base_sigma(),
            loss_weights: [1.0, 1.0, 10.0, 10.0],
        }
    }

    /// A CPU preset: [`FusionConfig::tiny`], a 16³ volume and a narrow UNet3D (docs/models.md has the
    /// measurements behind it).
    pub fn tiny() -> Self {
        Config {
            model: MODEL_NAME.into(),
            fusion: FusionConfig {
                nocs_logit_prior: 0.03,
                nocs_prior_floor: 0.2,
                soft_decode_window: 2,
                tracked_nocs_head: NocsHead::Ensemble,
                ..FusionConfig::tiny()
            },
            volume_size: 16,
            volume_hidden: 64,
            unet: UNet3DConfig {
                in_channels: 32,
                out_channels: 32,
                f_maps: 8,
                num_levels: 3,
                num_groups: 4,
            },
            warp_hidden: [64, 64],
            warp_centered: true,
            canonical_yaw: true,
            warp_base_knn: 8,
            warp_base_sigma: default_warp_base_sigma(),
            loss_weights: [1.0, 1.0, 10.0, 10.0],
        }
    }

    fn check(&self) -> Result<()> {
        if self.model != MODEL_NAME {
            return Err(Error::Config(format!(
                "garmenttracking config: model is {:?}",
                self.model
            )));
        }
        self.fusion.check(MODEL_NAME)?;
        if self.warp_base_knn > 0
            && !(self.warp_base_sigma > 0.0 && self.warp_base_sigma.is_finite())
        {
            return Err(Error::Config(format!(
                "garmenttracking config: warp_base_sigma {} must be finite and > 0",
                self.warp_base_sigma
            )));
        }
        if self.volume_size < 2 {
            return Err(Error::Config(
                "garmenttracking config: volume size must be at least 2".into(),
            ));
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------------------------
// NOCS bins
// ---------------------------------------------------------------------------------------------------------------

pub use crate::nn::bins::{bin_centre, bin_cross_entropy, decode_bins, nocs_bin, rows, to_rows};

// ---------------------------------------------------------------------------------------------------------------
// Inputs
// ---------------------------------------------------------------------------------------------------------------

/// A batch of frame pairs (shared by the fusion-stage models; see [`crate::train::PairBatch`]).
pub type Batch = PairBatch;

/// Checks a batch's row counts against `cfg` and its inputs for non-finite values (typed errors, no panics).
pub fn check_batch(x: &Batch, cfg: &FusionConfig, targets: bool) -> Result<()> {
    let (b, n, m) = (x.batch_size, cfg.num_points, cfg.num_mesh_queries);
    let mut parts = vec![
        ("pos1", x.pos1.len(), b * n),
        ("rgb1", x.rgb1.len(), b * n),
        ("nocs1", x.nocs1.len(), b * n),
        ("pos2", x.pos2.len(), b * n),
        ("rgb2", x.rgb2.len(), b * n),
        ("mesh_nocs", x.mesh_nocs.len(), b * m),
    ];
    if targets {
        parts.push(("gt_nocs2", x.gt_nocs2.len(), b * n));
        parts.push(("gt_mesh_nocs", x.gt_mesh_nocs.len(), b * m));
        parts.push(("gt_mesh_points", x.gt_mesh_points.len(), b * m));
    }
    if b == 0 {
        return Err(Error::invalid("empty batch"));
    }
    for (name, got, want) in parts {
        if got != want {
            return Err(Error::invalid(format!(
                "batch {name}: {got} rows, expected {want} ({b} × config)"
            )));
        }
    }
    for (name, v) in [
        ("pos1", &x.pos1),
        ("pos2", &x.pos2),
        ("nocs1", &x.nocs1),
        ("mesh_nocs", &x.mesh_nocs),
    ] {
        if let Some(i) = v.iter().position(|p| !p.iter().all(|x| x.is_finite())) {
            return Err(Error::invalid(format!(
                "batch {name}: row {i} is not finite"
            )));
        }
    }
    Ok(())
}

/// The named loss terms of one training step (weighted sum in `total`).
#[derive(Debug, Clone)]
pub struct Losses {
    pub total: Tensor,
    pub nocs_ce: f32,
    pub refined_ce: f32,
    pub mesh_mse: f32,
    pub warp_mse: f32,
}

/// What the network predicts for a batch.
#[derive(Debug, Clone)]
pub struct Output {
    /// (B, N, bins, 3) stage-1 logits and their refinement.
    pub logits: Tensor,
    pub refined_logits: Tensor,
    /// (B, M, 3) refined mesh NOCS.
    pub refined_mesh_nocs: Tensor,
    /// (B, N, 128) fused features.
    pub features: Tensor,
}

// ---------------------------------------------------------------------------------------------------------------
// Stage 1: NOCS predictor
// ---------------------------------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
struct NocsPredictor {
    backbone: SparseResUNet,
    transformer: FusionTransformer,
    fea_layer: SharedMlp,
    nocs_layer: SharedMlp,
}

impl NocsPredictor {
    fn new(cfg: &FusionConfig, vb: VarBuilder) -> Result<Self> {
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
    fn forward(
        &self,
        cfg: &FusionConfig,
        x: &Batch,
        dev: &Device,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let b = x.batch_size;
        let f1 = self.frame_features(cfg, &x.pos1, &x.rgb1, b, dev, train)?;
        let f2 = self.frame_features(cfg, &x.pos2, &x.rgb2, b, dev, train)?;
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
        let fused = self.transformer.forward_t(&f1, &p1, &f2, &p2, train)?;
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

// ---------------------------------------------------------------------------------------------------------------
// Stage 2: NOCS refiner
// ---------------------------------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
struct Refiner {
    point_net: PointNet,
    mesh_net: PointNet,
    mesh_global_net: PointNet,
    point_head: SharedMlp,
    mesh_head: SharedMlp,
}

impl Refiner {
    fn new(cfg: &FusionConfig, vb: VarBuilder) -> Result<Self> {
        let [p1, _, pg] = cfg.refiner_point;
        let [m1, _, mg] = cfg.refiner_mesh;
        let point_in = 3 + 3 + 3 * cfg.nocs_bins + cfg.feature_dim;
        let mesh_global_in = mg + m1 + pg;
        let [h1, h2] = cfg.refiner_point_head;
        let [k1, k2] = cfg.refiner_mesh_head;
        let [_, _, mgg] = cfg.refiner_mesh_global;
        Ok(Self {
            point_net: PointNet::new(
                &[point_in, cfg.refiner_point[0], cfg.refiner_point[1], pg],
                vb.pp("point_net"),
            )?,
            mesh_net: PointNet::new(&[3, m1, cfg.refiner_mesh[1], mg], vb.pp("mesh_net"))?,
            mesh_global_net: PointNet::new(
                &[
                    mesh_global_in,
                    cfg.refiner_mesh_global[0],
                    cfg.refiner_mesh_global[1],
                    mgg,
                ],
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
    fn forward(
        &self,
        cfg: &FusionConfig,
        logits: &Tensor,
        features: &Tensor,
        x: &Batch,
        dev: &Device,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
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

// ---------------------------------------------------------------------------------------------------------------
// Stage 3: warp field
// ---------------------------------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
struct WarpField {
    point_mlp: SharedMlp,
    unet: UNet3D,
    decoder: SharedMlp,
}

impl WarpField {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let c = cfg.unet.in_channels;
        Ok(Self {
            point_mlp: SharedMlp::new(
                &[cfg.fusion.feature_dim + 6, cfg.volume_hidden, c],
                MlpOrder::BnRelu,
                true,
                vb.pp("point_mlp"),
            )?,
            unet: UNet3D::new(&cfg.unet, vb.pp("unet"))?,
            // With a base (tiny): the sampled feature, the base (3) and the NOCS gap to the nearest point (1).
            decoder: SharedMlp::new(
                &[
                    cfg.unet.out_channels + if cfg.warp_base_knn > 0 { 4 } else { 0 },
                    cfg.warp_hidden[0],
                    cfg.warp_hidden[1],
                    3,
                ],
                MlpOrder::BnRelu,
                true,
                vb.pp("decoder"),
            )?,
        })
    }

    /// Task-space positions (B, M, 3) of `queries` (B·M NOCS rows), from features placed at `point_nocs`.
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        cfg: &Config,
        features: &Tensor,
        point_nocs: &[[f32; 3]],
        pos2: &[[f32; 3]],
        queries: &[[f32; 3]],
        b: usize,
        dev: &Device,
        train: bool,
    ) -> Result<Tensor> {
        let d = cfg.volume_size;
        let n = point_nocs.len() / b;
        let batch: Vec<u32> = (0..point_nocs.len()).map(|i| (i / n) as u32).collect();
        let index = grid_index(point_nocs, Some(&batch), d)?;
        // Offset of each point from its voxel's grid point, p − idx/(d−1).
        let offsets: Vec<[f32; 3]> = point_nocs
            .iter()
            .map(|p| p.map(|x| x - nocs_bin(x, d) as f32 / (d - 1) as f32))
            .collect();
        // Not in the released code (tiny preset): positions relative to each frame's centroid, added back to the
        // output, so the field need not learn where the garment lies on the table (docs/models.md, "Decisions").
        let centroids: Vec<[f32; 3]> = (0..b)
            .map(|i| {
                let pts = &pos2[i * n..(i + 1) * n];
                let mut c = [0f32; 3];
                if cfg.warp_centered {
                    for p in pts {
                        (0..3).for_each(|k| c[k] += p[k] / n as f32);
                    }
                }
                c
            })
            .collect();
        let centred: Vec<[f32; 3]> = pos2
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let c = centroids[i / n];
                [p[0] - c[0], p[1] - c[1], p[2] - c[2]]
            })
            .collect();
        let per_point = Tensor::cat(
            &[
                features.clone(),
                rows(&offsets, b, dev)?,
                rows(&centred, b, dev)?,
            ],
            2,
        )?;
        let h = self.point_mlp.forward_t(&per_point, train)?;
        let c = h.dim(2)?;
        // (B, N, C) -> (B·N, C) -> volume (B, C, d, d, d) indexed [b, c, ix, iy, iz].
        let volume = scatter_max_volume(&h.reshape((b * n, c))?, &index, b, d)?;
        let volume = self.unet.forward(&volume)?;
        // grid_sample's x reads the last axis (iz): pass (z, y, x) so every query axis reads its own axis.
        let grid: Vec<[f32; 3]> = queries
            .iter()
            .map(|q| [q[2] * 2.0 - 1.0, q[1] * 2.0 - 1.0, q[0] * 2.0 - 1.0])
            .collect();
        let sampled = trilinear_sample(&volume, &rows(&grid, b, dev)?)?;
        let m = queries.len() / b;
        let shift = Tensor::from_vec(
            centroids.iter().flatten().copied().collect::<Vec<f32>>(),
            (b, 1, 3),
            dev,
        )?;
        let out = if cfg.warp_base_knn > 0 {
            let (base, gap) = nocs_kernel_base(
                point_nocs,
                &centred,
                queries,
                b,
                cfg.warp_base_knn,
                cfg.warp_base_sigma,
            )?;
            let base = rows(&base, b, dev)?;
            // (B·M) gaps -> (B, M, 1).
            let gap = Tensor::from_vec(gap, (b, m, 1), dev)?;
            let input = Tensor::cat(&[sampled, base.clone(), gap], 2)?;
            (self.decoder.forward_t(&input, train)? + base)?
        } else {
            self.decoder.forward_t(&sampled, train)?
        };
        Ok((out + shift.broadcast_as((b, m, 3))?.contiguous()?)?)
    }
}

/// For each query NOCS, the Gaussian-weighted mean (σ in NOCS units) of the `positions` of the `k` points whose
/// `point_nocs` are nearest to it, and the NOCS distance to the nearest one (per batch element; B·N point rows, B·M
/// query rows). With `k = 1` this is nearest-neighbour placement ([`crate::track::NearestNeighborTracker`]).
pub fn nocs_kernel_base(
    point_nocs: &[[f32; 3]],
    positions: &[[f32; 3]],
    queries: &[[f32; 3]],
    b: usize,
    k: usize,
    sigma: f32,
) -> Result<(Vec<[f32; 3]>, Vec<f32>)> {
    let b = b.max(1);
    let (n, m) = (point_nocs.len() / b, queries.len() / b);
    let inv = 1.0 / (2.0 * sigma as f64 * sigma as f64);
    let mut base = Vec::with_capacity(queries.len());
    let mut gap = Vec::with_capacity(queries.len());
    for i in 0..b {
        let nn = crate::geom::knn::NearestNeighbors::new(&point_nocs[i * n..(i + 1) * n])?;
        let pos = &positions[i * n..(i + 1) * n];
        for q in &queries[i * m..(i + 1) * m] {
            let near = nn.nearest_k(*q, k);
            let d0 = near[0].1;
            let (mut acc, mut wsum) = ([0f64; 3], 0f64);
            for &(j, d) in &near {
                // Relative to the nearest, so the weights never all underflow.
                let w = (-(d * d - d0 * d0) * inv).exp();
                (0..3).for_each(|a| acc[a] += w * pos[j][a] as f64);
                wsum += w;
            }
            base.push(acc.map(|v| (v / wsum) as f32));
            gap.push(d0 as f32);
        }
    }
    Ok((base, gap))
}

// ---------------------------------------------------------------------------------------------------------------
// The model
// ---------------------------------------------------------------------------------------------------------------

/// Stages 1 and 2 (NOCS predictor and refiner): GarmentTracking's inter-frame fusion, which GaPT-DAR's §4.1
/// reuses. Tensor names `predictor.*`, `refiner.*` under the model's root.
#[derive(Debug, Clone)]
pub struct FusionStage {
    cfg: FusionConfig,
    predictor: NocsPredictor,
    refiner: Refiner,
    device: Device,
}

impl FusionStage {
    /// Builds both stages under `vb` (`vb.pp("predictor")`, `vb.pp("refiner")`).
    pub fn new(cfg: &FusionConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            cfg: cfg.clone(),
            predictor: NocsPredictor::new(cfg, vb.pp("predictor"))?,
            refiner: Refiner::new(cfg, vb.pp("refiner"))?,
            device: vb.device().clone(),
        })
    }

    /// Logits, refined logits, refined mesh NOCS and fused features of a checked batch.
    pub fn forward(&self, x: &Batch, train: bool) -> Result<Output> {
        check_batch(x, &self.cfg, false)?;
        let (logits, features) = self.predictor.forward(&self.cfg, x, &self.device, train)?;
        let (refined_logits, refined_mesh_nocs) =
            self.refiner
                .forward(&self.cfg, &logits, &features, x, &self.device, train)?;
        Ok(Output {
            logits,
            refined_logits,
            refined_mesh_nocs,
            features,
        })
    }

    /// The stage's loss terms `(CE, refined CE, mesh NOCS MSE)` against the batch's targets.
    pub fn losses(&self, out: &Output, x: &Batch) -> Result<[Tensor; 3]> {
        check_batch(x, &self.cfg, true)?;
        let ce = bin_cross_entropy(&out.logits, &x.gt_nocs2)?;
        let rce = bin_cross_entropy(&out.refined_logits, &x.gt_nocs2)?;
        let mesh = candle_nn::loss::mse(
            &out.refined_mesh_nocs,
            &rows(&x.gt_mesh_nocs, x.batch_size, &self.device)?,
        )?;
        Ok([ce, rce, mesh])
    }
}

/// GarmentTracking: stage 1 + refiner + warp field.
#[derive(Debug, Clone)]
pub struct GarmentTracking {
    cfg: Config,
    fusion: FusionStage,
    warp: WarpField,
    device: Device,
}

impl GarmentTracking {
    /// Builds the network; tensor names are `predictor.*`, `refiner.*`, `warp.*`.
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        cfg.check()?;
        Ok(Self {
            cfg: cfg.clone(),
            fusion: FusionStage::new(&cfg.fusion, vb.clone())?,
            warp: WarpField::new(cfg, vb.pp("warp"))?,
            device: vb.device().clone(),
        })
    }

    /// Loads a checkpoint by name or path (`hub::resolve`: a directory, the crate's `checkpoints/`, or the
    /// HuggingFace cache), checking its config names this model and its weights match the config.
    ///
    /// ```
    /// use gaptdar::models::garmenttracking::GarmentTracking;
    /// let model = GarmentTracking::from_pretrained("garmenttracking-shirt", &candle_core::Device::Cpu)?;
    /// assert_eq!(model.config().fusion.num_points, 1000);
    /// # Ok::<(), gaptdar::Error>(())
    /// ```
    pub fn from_pretrained(name: &str, device: &Device) -> Result<Self> {
        crate::hub::load_model(name, MODEL_NAME, device, |cfg: &Config, vb| {
            Self::new(cfg, vb)
        })
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Stages 1 and 2.
    pub fn forward(&self, x: &Batch, train: bool) -> Result<Output> {
        self.fusion.forward(x, train)
    }

    /// Task-space positions (B, M, 3) of mesh NOCS `queries` given stage-1 `features` placed at `point_nocs`.
    pub fn warp(
        &self,
        features: &Tensor,
        point_nocs: &[[f32; 3]],
        pos2: &[[f32; 3]],
        queries: &[[f32; 3]],
        train: bool,
    ) -> Result<Tensor> {
        let b = features.dim(0)?;
        self.warp.forward(
            &self.cfg,
            features,
            point_nocs,
            pos2,
            queries,
            b,
            &self.device,
            train,
        )
    }

    /// The batch in each pair's local frame (frame k+1's, [`Config::canonical_yaw`]), and the frames; the batch
    /// itself and world frames when the option is off.
    pub fn localise(&self, x: &Batch) -> (Batch, Vec<LocalFrame>) {
        let b = x.batch_size.max(1);
        if !self.cfg.canonical_yaw {
            return (x.clone(), vec![LocalFrame::WORLD; b]);
        }
        let (pos2, frames) = fit_clouds(&x.pos2, b, true, true);
        let mut y = x.clone();
        y.pos1 = to_local_clouds(&x.pos1, &frames);
        y.pos2 = pos2;
        if !x.gt_mesh_points.is_empty() {
            y.gt_mesh_points = to_local_clouds(&x.gt_mesh_points, &frames);
        }
        (y, frames)
    }

    /// The training loss, stage 3 teacher-forced with GT point and mesh NOCS.
    pub fn forward_train(&self, x: &Batch) -> Result<Losses> {
        check_batch(x, &self.cfg.fusion, true)?;
        let (x, _) = self.localise(x);
        let x = &x;
        let out = self.forward(x, true)?;
        let b = x.batch_size;
        let [ce, rce, mesh] = self.fusion.losses(&out, x)?;
        let warped = self.warp(&out.features, &x.gt_nocs2, &x.pos2, &x.gt_mesh_nocs, true)?;
        let warp = candle_nn::loss::mse(&warped, &rows(&x.gt_mesh_points, b, &self.device)?)?;
        let [w0, w1, w2, w3] = self.cfg.loss_weights;
        let total = ((((&ce * w0)? + (&rce * w1)?)? + (&mesh * w2)?)? + (&warp * w3)?)?;
        let s = |t: &Tensor| t.to_scalar::<f32>();
        Ok(Losses {
            nocs_ce: s(&ce)?,
            refined_ce: s(&rce)?,
            mesh_mse: s(&mesh)?,
            warp_mse: s(&warp)?,
            total,
        })
    }
}

impl PoseTracker for GarmentTracking {
    fn name(&self) -> &str {
        MODEL_NAME
    }

    fn sizes(&self) -> Option<PairSizes> {
        Some(self.cfg.fusion.pair_sizes())
    }

    fn step(&mut self, obs: &Observation) -> Result<Prediction> {
        let x = self.cfg.fusion.observation_batch(MODEL_NAME, obs)?;
        let (x, frames) = self.localise(&x);
        let out = self.forward(&x, false)?;
        // Carried to the next step and placed by the warp field; the reported NOCS may be decoded more broadly.
        let nocs = self.cfg.fusion.tracked_point_nocs(&out)?;
        let refined = to_rows(&out.refined_mesh_nocs)?;
        // Queries: the refined mesh NOCS on the steps that refine, else the carried ones (as the released code).
        let queries = if obs.refine_mesh {
            refined.clone()
        } else {
            obs.mesh_nocs.to_vec()
        };
        let mesh_points = frames[0].to_world(&to_rows(&self.warp(
            &out.features,
            &nocs,
            &x.pos2,
            &queries,
            false,
        )?)?);
        let (reported, carried) = self.cfg.fusion.reported_point_nocs(&out, nocs)?;
        Ok(Prediction {
            nocs: reported,
            carried_nocs: carried,
            mesh_points,
            refined_mesh_nocs: obs.refine_mesh.then_some(refined),
            plane_view: None,
            surface: None,
        })
    }
}

impl Trainable for GarmentTracking {
    fn pair_sizes(&self) -> PairSizes {
        self.cfg.fusion.pair_sizes()
    }

    fn loss(&self, batch: &PairBatch) -> Result<(Tensor, Vec<(&'static str, f32)>)> {
        let l = self.forward_train(batch)?;
        Ok((
            l.total,
            vec![
                ("ce", l.nocs_ce),
                ("ce_ref", l.refined_ce),
                ("mesh", l.mesh_mse),
                ("warp", l.warp_mse),
            ],
        ))
    }
}
