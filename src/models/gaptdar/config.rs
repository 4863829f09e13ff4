//! GaPT-DAR's configuration: the architecture ([`Config`], the fusion stage's fields flattened into it), the
//! inference options (`config.json`'s `"inference"`: decoding and the ablation switches) and the training settings
//! (`training.json`: loss weights, forcing, the GT plane search), with the presets `paper()` and `tiny()`.

use serde::{Deserialize, Serialize};

use crate::hub::ModelConfig;
use crate::models::fusion::{FusionConfig, NocsDecoding};
use crate::models::warp_field::WarpFieldConfig;
use crate::{Error, Result};

/// The model name stored in `config.json`.
pub const MODEL_NAME: &str = "gaptdar";

/// How the projection planes are found (paper Table 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Projection {
    /// §4.2: learned per-point votes.
    Voting,
    /// Normal = the smallest singular vector of the stream's points, pivot = their centroid.
    Svd,
    /// Normal = world Y, pivot = the centroid.
    Xoz,
}

/// How the queries reach task space (paper Fig. 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Deformation {
    /// §4.3–4.4: TPS in the plane, then depth along the normal.
    Tps2d,
    /// Regress the queries' task-space positions directly from the same features (no plane).
    Direct3d,
}

/// Weights of the loss terms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    /// Stage-1 bin cross-entropy.
    pub nocs_ce: f64,
    /// Refined bin cross-entropy.
    pub refined_ce: f64,
    /// Refined mesh NOCS MSE.
    pub mesh_nocs: f64,
    /// Voting normal loss (both streams).
    pub vote_normal: f64,
    /// Voting offset loss (both streams).
    pub vote_offset: f64,
    /// Voting heat loss (both streams).
    pub vote_heat: f64,
    /// `L_GD` (or the direct3d position loss).
    pub deformation: f64,
    /// λ_c of eq. (7).
    pub depth_consistency: f64,
    /// λ_g of eq. (7).
    pub depth_gradient: f64,
    /// Symmetric Chamfer distance (metres) of the predicted query positions to their GT positions; not in the
    /// paper (docs/gaptdar.md, "Chamfer term"). 0 (absent in older `training.json`) = off.
    #[serde(default)]
    pub chamfer: f64,
    /// GarmentTracking's warp-field MSE, for [`Config::aux_warp_field`] (absent in older `training.json`: its
    /// weight there, 10).
    #[serde(default = "warp_field_weight")]
    pub warp_field: f64,
    /// L1 (cm) of the layered depth ([`Config::layer_depth`]) against each query's GT depth with the map's read-out
    /// detached: it trains the layered-depth head alone, pulling a query 5 cm off as hard as one 0.5 cm off (the
    /// log-L1 `L_c` pulls it a sixth as hard); not in the paper (docs/gaptdar.md, "Layered depth"). 0 (absent in
    /// older `training.json`) = off.
    #[serde(default)]
    pub layer_depth_l1: f64,
}

fn warp_field_weight() -> f64 {
    10.0
}

/// How a GaPT-DAR checkpoint tracks (inference options; `config.json`'s `"inference"`): the fusion stage's
/// decoding and the ablation switches of Table 2 and Fig. 4, which one checkpoint serves.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InferenceOptions {
    /// How the point-NOCS logits are decoded.
    #[serde(flatten)]
    pub decoding: NocsDecoding,
    /// How the projection planes are found.
    #[serde(default = "voting")]
    pub projection: Projection,
    /// How the queries reach task space.
    #[serde(default = "tps2d")]
    pub deformation: Deformation,
    /// Iterations of the coverage fit of θ after the regressor (docs/gaptdar.md, "Coverage fit"): each observed
    /// point pulls its nearest warped query onto itself in the plane, θ refitted by the regularised TPS fit. 0
    /// (absent in older configs) = the regressed θ, as printed.
    #[serde(default)]
    pub coverage_iters: u32,
    /// The ridge of each coverage-fit refit towards the current θ, weighted as `tps_fit_ridge` is: the smaller,
    /// the further θ moves per iteration. Absent: `tps_fit_ridge` (at least 1e-3), as before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coverage_ridge: Option<f32>,
}

fn voting() -> Projection {
    Projection::Voting
}

fn teacher() -> Forcing {
    Forcing::Teacher
}

fn tps2d() -> Deformation {
    Deformation::Tps2d
}

impl Default for InferenceOptions {
    /// The paper's model: voting planes, TPS in 2D; the released decoding.
    fn default() -> Self {
        InferenceOptions {
            decoding: NocsDecoding::default(),
            projection: voting(),
            deformation: tps2d(),
            coverage_iters: 0,
            coverage_ridge: None,
        }
    }
}

fn yes() -> bool {
    true
}

/// What the deformation stage is trained on ([`TrainingSettings::forcing`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Forcing {
    /// Teacher forcing: the GT planes and the GT point NOCS (how the checkpoints before session 8 were trained).
    Teacher,
    /// What inference gives it: the planes of the configured projection (the voted ones, detached) and the
    /// fusion stage's own decoded point NOCS, so that the TPS and depth heads learn on the inputs they track with
    /// (docs/gaptdar.md, "Training on the inference planes").
    #[default]
    Inference,
}

/// How GaPT-DAR trains (`training.json`): loss weights, the voting targets' σ, the GT plane search.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainingSettings {
    /// σ of the heat targets, metres.
    pub heat_sigma: f32,
    /// Train the direct3d head alongside tps2d (on detached features), so one checkpoint serves both arms of
    /// the deformation ablation. Absent: on (how every checkpoint so far was trained).
    #[serde(default = "yes")]
    pub aux_direct_head: bool,
    /// What the deformation stage sees in training. Absent: teacher forcing (how every checkpoint before this
    /// field was trained).
    #[serde(default = "teacher")]
    pub forcing: Forcing,
    /// GT plane search: candidate normals.
    pub gt_plane_candidates: usize,
    /// GT plane search: raster resolution.
    pub gt_plane_resolution: usize,
    /// Weights of the loss terms.
    pub loss_weights: LossWeights,
}

impl TrainingSettings {
    /// The paper preset's settings (1024 candidate normals on a 128² raster).
    pub fn paper() -> Self {
        TrainingSettings {
            heat_sigma: 0.05,
            aux_direct_head: true,
            forcing: Forcing::Inference,
            gt_plane_candidates: 1024,
            gt_plane_resolution: 128,
            loss_weights: LossWeights::default_weights(),
        }
    }

    /// The CPU preset's: 256 directions (≈ 9° apart) on a 64² raster, ≈ 40 ms per mesh, cached per frame.
    pub fn tiny() -> Self {
        TrainingSettings {
            gt_plane_candidates: 256,
            gt_plane_resolution: 64,
            ..TrainingSettings::paper()
        }
    }
}

impl Default for TrainingSettings {
    fn default() -> Self {
        TrainingSettings::paper()
    }
}

/// Configuration: the architecture (the fusion-stage fields flattened into it), mirroring `config.json`; the
/// inference options under `"inference"`; the training settings, which `config.json` never holds
/// (`training.json`; [`crate::hub::ModelConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Config {
    /// Always `"gaptdar"`.
    pub model: String,
    /// §4.1, GarmentTracking's stages 1–2.
    #[serde(flatten)]
    pub fusion: FusionConfig,
    /// Hidden widths of the voting MLPs (three layers: input → h1 → h2 → 7).
    pub vote_hidden: [usize; 2],
    /// Widths of the 2D PointNets over `(a, b, NOCS)`.
    pub pointnet2d: [usize; 2],
    /// TPS control grid edge g (g² control points).
    pub tps_grid: usize,
    /// θ = the least-squares affine map between the planes given by the observed points' NOCS, plus the
    /// regressor's residual (docs/gaptdar.md, "TPS initialisation"); off: the regressor alone, as printed.
    #[serde(default)]
    pub tps_affine_init: bool,
    /// Not in the paper: with the affine start on, θ starts at the least-squares TPS fit to the same
    /// correspondences, pulled towards the affine map by a ridge of this weight (× N / g²); 0 = the affine map
    /// alone (how checkpoints before this field were built; docs/gaptdar.md, "TPS initialisation").
    #[serde(default)]
    pub tps_fit_ridge: f32,
    /// The correlation layer pools the mesh stream where θ's start puts it in the observed plane, so that one
    /// grid cell holds the same garment part in both streams; off: at the mesh plane's own coordinates, as printed
    /// (and as checkpoints before this field were built; docs/gaptdar.md, "Correlation after alignment").
    #[serde(default)]
    pub correlate_aligned: bool,
    /// Not in the paper: each stream's per-point normal votes are a residual on the SVD normal of the stream's
    /// points, so the voting heads start at the SVD plane and learn what it misses; off: the votes alone, as printed
    /// (docs/gaptdar.md, "Votes on the SVD normal").
    #[serde(default)]
    pub vote_svd_prior: bool,
    /// Not in the paper: the voting heads' last layer starts at zero, so that with [`Config::vote_svd_prior`] a
    /// fresh model votes exactly the SVD plane instead of the SVD normal plus a random residual about as long as the
    /// normal itself; off (both presets, and absent): the default uniform initialisation. Run G8 measured no effect
    /// beyond the draw-to-draw spread (docs/gaptdar.md, "Votes start at the prior"). Only training from scratch
    /// sees it.
    #[serde(default)]
    pub vote_zero_init: bool,
    /// Not in the paper: the voting heads see the points in the fusion stage's local frame (canonical yaw) and
    /// vote normals and offsets there, turned back to task space, so that they need not learn equivariance to the
    /// garment's yaw from the raw coordinates next to yaw-invariant fused features; off (absent): task space, how
    /// checkpoints before this field were built (docs/gaptdar.md, "Votes in the local frame"). Without the fusion
    /// stage's canonical yaw the local frame is the world's, and the switch changes nothing.
    #[serde(default)]
    pub votes_local_frame: bool,
    /// Not in the paper: with [`Config::vote_svd_prior`], the SVD normal enters each point's vote with the sign
    /// that agrees with the point's residual, so that the vote depends on the SVD plane, not on the sign its
    /// normal happened to get (up-oriented, which flips for a hanging garment); off (absent): the up-oriented
    /// normal, how checkpoints before this field were built (docs/gaptdar.md, "Unsigned prior").
    #[serde(default)]
    pub vote_prior_unsigned: bool,
    /// Not in the paper: with [`Config::vote_svd_prior`], each component of a point's normal residual is bounded
    /// to ±β (`β·tanh(x/β)`), so a vote leans at most `atan(β√3)` from the SVD normal (≈ 10° at 0.1); 0 (absent):
    /// unbounded, how checkpoints before this field were built. Unbounded residuals drift away from the prior under
    /// the flattening frames' noisy GT planes (docs/gaptdar.md, "Bounded residual").
    #[serde(default)]
    pub vote_residual_bound: f32,
    /// Not in the paper: the depth map is a residual on the splatted observed depth, so where the garment is seen
    /// its surface starts exactly there; off: the regressor's map alone (docs/gaptdar.md, "Depth on the observed
    /// depth").
    #[serde(default)]
    pub depth_residual: bool,
    /// Not in the paper: a per-query head (the query's mesh-stream feature, its warped position and read-out
    /// depth → a bounded in-plane offset, ≤ 0.1 footprint radius, and depth offset, ≤ 2 cm) after the TPS and the
    /// depth map, so that queries can leave the smooth warp and the single-valued depth surface (folded layers);
    /// off: the TPS and the map alone, as printed (docs/gaptdar.md, "Per-query residual").
    #[serde(default)]
    pub query_residual: bool,
    /// Not in the paper: each query's depth moves off the single-valued depth map by a bounded residual (≤ 10 cm)
    /// from what tells a hidden layer from the visible one at its warped position — its NOCS against the observed
    /// points' NOCS there, the observed density there, its mesh-stream feature and read-out depth (tensor names
    /// `layer_head.*`, last layer zero-initialised). The map holds one depth per plane cell, so a layer under the
    /// visible one gets the visible one's depth (docs/gaptdar.md, "Layered depth"). Off: the map alone, as printed.
    #[serde(default)]
    pub layer_depth: bool,
    /// Not in the paper: the observed stream's 2D PointNet also sees each point's fused feature, undetached, so the
    /// deformation loss trains the fusion stage as GarmentTracking's warp loss trains its own; off: `[(a, b) / r,
    /// NOCS]` only, as printed. Off in both presets: a tie on Shirt's val split, worse on the other three
    /// categories' (docs/gaptdar.md, "Session 15").
    #[serde(default)]
    pub deform_on_features: bool,
    /// Not in the paper, as in the released code (GarmentTracking's pipeline plus a TPS branch): GarmentTracking's
    /// warp field trains alongside on the undetached fused features (tensor names `warp.*`, built right after the
    /// fusion stage, teacher-forced with GT NOCS as GarmentTracking's; `LossWeights::warp_field`), so that the
    /// shared fusion stage gets exactly the gradients GarmentTracking's gets; training only, inference never
    /// reads it. Off (`None`, and absent) in both presets: worse D_corr on five of the eight (category, task) val
    /// cells; it serves the controlled comparison of the deformation stages (docs/gaptdar.md, "Session 16").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aux_warp_field: Option<WarpFieldConfig>,
    /// Hidden widths of the θ regressor.
    pub regressor_hidden: [usize; 2],
    /// Depth map edge (H = W).
    pub depth_grid: usize,
    /// Channels of the depth regressor's hidden convolutions.
    pub depth_channels: usize,
    /// Inference options.
    #[serde(default)]
    pub inference: InferenceOptions,
    /// Training settings (`training.json`, not `config.json`).
    #[serde(default, skip_serializing)]
    pub training: TrainingSettings,
}

impl ModelConfig for Config {
    const MODEL: &'static str = MODEL_NAME;
    const LEGACY_INFERENCE_KEYS: &'static [&'static str] = &[
        "soft_decode_window",
        "tracked_nocs_head",
        "report_decode_window",
        "projection",
        "deformation",
    ];
    const LEGACY_TRAINING_KEYS: &'static [&'static str] = &[
        "heat_sigma",
        "aux_direct_head",
        "gt_plane_candidates",
        "gt_plane_resolution",
        "loss_weights",
    ];
    fn training_json(&self) -> Result<serde_json::Value> {
        Ok(serde_json::to_value(&self.training)?)
    }
}

/// Both presets' bound on the normal residual of a vote (docs/gaptdar.md, "Bounded residual": 0.05, 0.1, 0.2 and
/// unbounded measured on the val split).
const VOTE_RESIDUAL_BOUND: f32 = 0.1;

/// Both presets' coverage-fit iterations (docs/gaptdar.md, "Coverage fit": 5 until session 20, 20 in session 20; 80
/// since session 21 made an iteration 2.4× cheaper, chosen on the 16-video selection set, "Session 21").
const COVERAGE_ITERS: u32 = 80;

impl Config {
    /// The paper's sizes on GarmentTracking's released fusion stage.
    pub fn paper() -> Self {
        Config {
            model: MODEL_NAME.into(),
            fusion: FusionConfig::paper(),
            vote_hidden: [256, 256],
            pointnet2d: [128, 256],
            tps_grid: 6,
            tps_affine_init: true,
            tps_fit_ridge: 0.1,
            correlate_aligned: true,
            vote_svd_prior: true,
            vote_zero_init: true,
            votes_local_frame: true,
            vote_prior_unsigned: true,
            vote_residual_bound: VOTE_RESIDUAL_BOUND,
            depth_residual: true,
            query_residual: false,
            layer_depth: false,
            deform_on_features: false,
            aux_warp_field: None,
            regressor_hidden: [512, 256],
            depth_grid: 64,
            depth_channels: 64,
            inference: InferenceOptions {
                coverage_iters: COVERAGE_ITERS,
                ..InferenceOptions::default()
            },
            training: TrainingSettings::paper(),
        }
    }

    /// The CPU preset on [`FusionConfig::tiny`] with [`NocsDecoding::tracking`]: the same fusion stage and decoding
    /// as GarmentTracking's `tiny()` (its run T1), so the two cannot drift apart.
    pub fn tiny() -> Self {
        Config {
            model: MODEL_NAME.into(),
            fusion: FusionConfig::tiny(),
            vote_hidden: [64, 64],
            pointnet2d: [32, 32],
            tps_grid: 5,
            tps_affine_init: true,
            tps_fit_ridge: 0.1,
            correlate_aligned: true,
            vote_svd_prior: true,
            vote_zero_init: true,
            votes_local_frame: true,
            vote_prior_unsigned: true,
            vote_residual_bound: VOTE_RESIDUAL_BOUND,
            depth_residual: true,
            query_residual: false,
            layer_depth: true,
            deform_on_features: false,
            aux_warp_field: None,
            regressor_hidden: [128, 64],
            depth_grid: 32,
            depth_channels: 16,
            inference: InferenceOptions {
                decoding: NocsDecoding::tracking(),
                coverage_iters: COVERAGE_ITERS,
                ..InferenceOptions::default()
            },
            training: TrainingSettings::tiny(),
        }
    }

    /// Checks the fields' consistency (typed `Error::Config` naming the field).
    pub(super) fn check(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("gaptdar config: {m}")));
        if self.model != MODEL_NAME {
            return bad(format!("model is {:?}", self.model));
        }
        self.fusion.check(MODEL_NAME)?;
        self.inference
            .decoding
            .check(MODEL_NAME, self.fusion.nocs_bins)?;
        if let Some(w) = &self.aux_warp_field {
            w.check(MODEL_NAME)?;
        }
        let t = &self.training;
        if self.tps_grid < 2 || self.depth_grid < 4 {
            return bad("tps_grid must be ≥ 2 and depth_grid ≥ 4".into());
        }
        if !(self.tps_fit_ridge >= 0.0 && self.tps_fit_ridge.is_finite()) {
            return bad(format!(
                "tps_fit_ridge {} must be finite and ≥ 0",
                self.tps_fit_ridge
            ));
        }
        if let Some(r) = self.inference.coverage_ridge {
            if !(r > 0.0 && r.is_finite()) {
                return bad(format!(
                    "inference coverage_ridge {r} must be finite and > 0"
                ));
            }
        }
        if !(self.vote_residual_bound >= 0.0 && self.vote_residual_bound.is_finite()) {
            return bad(format!(
                "vote_residual_bound {} must be finite and ≥ 0",
                self.vote_residual_bound
            ));
        }
        if t.heat_sigma.is_nan()
            || t.heat_sigma <= 0.0
            || t.gt_plane_candidates == 0
            || t.gt_plane_resolution < 4
        {
            return bad("heat_sigma, GT plane candidates and resolution must be positive".into());
        }
        Ok(())
    }
}

impl LossWeights {
    /// GarmentTracking's weights for its terms; metre-valued terms ×10 so that each starts near CE/10
    /// (docs/gaptdar.md, "Loss weights").
    pub fn default_weights() -> Self {
        LossWeights {
            nocs_ce: 1.0,
            refined_ce: 1.0,
            mesh_nocs: 10.0,
            vote_normal: 1.0,
            vote_offset: 10.0,
            vote_heat: 1.0,
            deformation: 10.0,
            depth_consistency: 1.0,
            depth_gradient: 1.0,
            chamfer: 0.0,
            warp_field: warp_field_weight(),
            layer_depth_l1: 0.0,
        }
    }
}
