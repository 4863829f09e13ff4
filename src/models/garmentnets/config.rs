//! GarmentNets' configuration in its three parts: the architecture ([`Config`]), the surface extraction
//! ([`InferenceOptions`]) and the training settings ([`TrainingSettings`]).

use super::MODEL_NAME;
use crate::contracts::{GripTarget, PairSizes, VolumeSampling, NUM_PRESAMPLE};
use crate::hub::ModelConfig;
use crate::nn::dense3d::UNet3DConfig;
use crate::nn::point::{PointNet2Config, PygOptions, SaLevel};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// How a GarmentNets checkpoint reconstructs the surface (inference options; `config.json`'s `"inference"`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct InferenceOptions {
    /// Grid on which the winding number is decoded for marching cubes (128 in the original).
    pub surface_resolution: usize,
    /// Iso-level of the surface (0.5).
    pub surface_level: f32,
    /// GarmentNets' hole filter: faces with a vertex whose Gaussian gradient magnitude (σ = 0.5 voxel) of the
    /// decoded field is below this are removed; `None` keeps every face.
    pub hole_gradient_threshold: Option<f32>,
}

impl InferenceOptions {
    /// The original's: 128³, level 0.5, hole filter at 0.13.
    pub fn paper() -> Self {
        InferenceOptions {
            surface_resolution: 128,
            surface_level: 0.5,
            hole_gradient_threshold: Some(0.13),
        }
    }

    /// The CPU preset's: 64³, level 0.5, every face kept.
    pub fn tiny() -> Self {
        InferenceOptions {
            surface_resolution: 64,
            hole_gradient_threshold: None,
            ..InferenceOptions::paper()
        }
    }
}

impl Default for InferenceOptions {
    fn default() -> Self {
        InferenceOptions::paper()
    }
}

/// How GarmentNets trains (`training.json`): the winding-number queries and the loss weights.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainingSettings {
    /// Winding-number training queries per frame.
    pub volume_queries: VolumeSampling,
    /// Loss weights: NOCS CE (stage 1); winding-number MSE and warp MSE (stage 2).
    pub loss_weights: [f64; 3],
    /// Weight of the grip-point CE in stage 1, with [`Config::grip_head`] (the released
    /// `grip_point_loss_weight: 1`); absent from older `training.json` files = 1.
    pub grip_loss_weight: f64,
    /// Which point is the grip target, with [`Config::grip_head`] (absent = [`GripTarget::FirstVertex`], the
    /// released code's on VR-Folding).
    pub grip_target: GripTarget,
}

impl TrainingSettings {
    /// The original's: 6000 uniform queries, unit weights (the grip CE's too, used only with the grip head).
    pub fn paper() -> Self {
        TrainingSettings {
            volume_queries: VolumeSampling {
                count: 6000,
                near_surface_fraction: 0.0,
                near_surface_sigma: 0.0,
                resolution: 128,
            },
            loss_weights: [1.0, 1.0, 1.0],
            grip_loss_weight: 1.0,
            grip_target: GripTarget::FirstVertex,
        }
    }

    /// The CPU preset's: 2000 queries, half near the surface; warp ×10.
    pub fn tiny() -> Self {
        TrainingSettings {
            volume_queries: VolumeSampling {
                count: 2000,
                near_surface_fraction: 0.5,
                near_surface_sigma: 0.02,
                resolution: 64,
            },
            loss_weights: [1.0, 1.0, 10.0],
            ..TrainingSettings::paper()
        }
    }
}

impl Default for TrainingSettings {
    fn default() -> Self {
        TrainingSettings::paper()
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
    /// The canonical volume's UNet3D.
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
    /// The released code's volume axes: its decoders' `grid_sample` gets the query `(x, y, z)` un-flipped, so
    /// query x reads the volume's last axis (NOCS z). Off (our fix) in `paper()`/`tiny()`, on in `released()`.
    #[serde(default)]
    pub released_volume_axes: bool,
    /// The released decoders' last layer is `Linear → ReLU → BatchNorm` like the others (its `MLP` helper); off
    /// (a plain Linear output, our fix) in `paper()`/`tiny()`, on in `released()`.
    #[serde(default)]
    pub decoder_last_relu_bn: bool,
    /// The released stage 1's global head, which predicts the grip point's NOCS bins from the global feature:
    /// `ReLU → Dropout → Linear(g, g) → Dropout → Linear(g, bins·3)` (`grip_head.{0,1}`). Off in
    /// `paper()`/`tiny()` (no grip loss), on in `released()` so that the released weights load and stage 1 trains
    /// with the released grip CE ([`super::grip_cross_entropy`], [`TrainingSettings::grip_loss_weight`]).
    #[serde(default)]
    pub grip_head: bool,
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
            released_volume_axes: false,
            decoder_last_relu_bn: false,
            grip_head: false,
            inference: InferenceOptions::paper(),
            training: TrainingSettings::paper(),
        }
    }

    /// The released code's computation, so that its checkpoints load and compute what it computes:
    /// [`Config::paper`] with its volume axes, decoders ending in ReLU + BN, the grip head, and PyG 1.7.2's
    /// sampling and grouping (random FPS start, `dist < r`, `PointConv`'s self loop; [`PygOptions`]).
    /// `tests/released_parity.rs` checks it against the released code (docs/compatibility.md).
    pub fn released() -> Self {
        let mut c = Config {
            released_volume_axes: true,
            decoder_last_relu_bn: true,
            grip_head: true,
            ..Config::paper()
        };
        c.pointnet2.pyg = PygOptions {
            fps_random_start: true,
            strict_radius: true,
            self_loop: true,
        };
        c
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
                pyg: Default::default(),
            },
            feature_dim: 64,
            dropout: 0.0,
            nocs_bins: 64,
            volume_size: 16,
            volume_hidden: 64,
            unet: UNet3DConfig::small(),
            decoder_hidden: [64, 64],
            centered: true,
            canonical_yaw: true,
            xyz_features: true,
            released_volume_axes: false,
            decoder_last_relu_bn: false,
            grip_head: false,
            inference: InferenceOptions::tiny(),
            training: TrainingSettings::tiny(),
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
            grip: self.grip_head.then_some(self.training.grip_target),
        }
    }

    pub(super) fn check(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("garmentnets config: {m}")));
        if self.model != MODEL_NAME {
            return bad(format!("model is {:?}", self.model));
        }
        if self.nocs_bins < 2 || self.num_points == 0 || self.num_mesh_queries == 0 {
            return bad("bins, points and queries must be positive".into());
        }
        crate::models::check_sizes(
            MODEL_NAME,
            self.num_points,
            self.num_mesh_queries,
            self.nocs_bins,
            self.voxel_size,
        )?;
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
