//! GarmentTracking (Xue et al., CVPR 2023): category-level garment pose tracking by inter-frame fusion, NOCS
//! refinement and a canonical-to-task-space warp field.
//!
//! The model follows the released pipeline (`networks/tracking_network.py::GarmentTrackingPipeline`, facts in
//! `../shared/notes/garmenttracking.md` §2) in its order; stages 1–2 are the shared [`crate::models::fusion`]
//! stage, stage 3 is this file:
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
//! (NOCS z); here each query axis samples its own axis. [`Config::released`] restores that and the other released
//! behaviours, so the original checkpoints load ([`released::convert_checkpoint`], docs/compatibility.md).

pub mod released;

use crate::contracts::{
    tracked_queries, Observation, PairBatch, PairSizes, PoseTracker, Prediction, Trainable,
};
use crate::geom::local_frame::LocalFrame;
use crate::hub::ModelConfig;
use crate::models::fusion::{check_batch, Batch, FusionConfig, FusionStage, NocsDecoding, Output};
pub use crate::models::warp_field::nocs_kernel_base;
use crate::models::warp_field::{WarpField, WarpFieldConfig};
use crate::nn::bins::to_rows;
use crate::{Error, Result};
use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

/// The model name stored in `config.json`.
pub const MODEL_NAME: &str = "garmenttracking";

/// How a GarmentTracking checkpoint tracks (inference options; `config.json`'s `"inference"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct InferenceOptions {
    /// How the point-NOCS logits are decoded.
    #[serde(flatten)]
    pub decoding: NocsDecoding,
}

/// How GarmentTracking trains (`training.json`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainingSettings {
    /// Loss weights: CE, refined CE, mesh NOCS MSE, warp MSE.
    pub loss_weights: [f64; 4],
}

impl Default for TrainingSettings {
    /// The released code's weights.
    fn default() -> Self {
        TrainingSettings {
            loss_weights: [1.0, 1.0, 10.0, 10.0],
        }
    }
}

/// Configuration: the architecture (the fusion-stage fields flattened into it), mirroring `config.json`; the
/// inference options under `"inference"`; the training settings, which `config.json` never holds
/// (`training.json`; [`crate::hub::ModelConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Config {
    /// Always `"garmenttracking"`: a checkpoint of another model is refused by name.
    pub model: String,
    /// Stages 1 and 2.
    #[serde(flatten)]
    pub fusion: FusionConfig,
    /// Stage 3, the warp field.
    #[serde(flatten)]
    pub warp: WarpFieldConfig,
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
    ];
    const LEGACY_TRAINING_KEYS: &'static [&'static str] = &["loss_weights"];
    fn training_json(&self) -> Result<serde_json::Value> {
        Ok(serde_json::to_value(self.training)?)
    }
}

impl Config {
    /// The released code's settings.
    pub fn paper() -> Self {
        Config {
            model: MODEL_NAME.into(),
            fusion: FusionConfig::paper(),
            warp: WarpFieldConfig::paper(),
            inference: InferenceOptions::default(),
            training: TrainingSettings::default(),
        }
    }

    /// The released code's computation, so that its checkpoints load and compute what it computes:
    /// [`Config::paper`] with its un-flipped volume axes ([`WarpFieldConfig::released_volume_axes`]) and its refiner
    /// ([`FusionConfig::released`]). `tests/released_parity.rs` checks it stage by stage against the released
    /// code run by `scripts/released/golden.py` (docs/compatibility.md).
    pub fn released() -> Self {
        Config {
            fusion: FusionConfig::released(),
            warp: WarpFieldConfig {
                released_volume_axes: true,
                ..WarpFieldConfig::paper()
            },
            ..Config::paper()
        }
    }

    /// A CPU preset: [`FusionConfig::tiny`], a 16³ volume and a narrow UNet3D (docs/models.md has the
    /// measurements behind it).
    pub fn tiny() -> Self {
        Config {
            model: MODEL_NAME.into(),
            fusion: FusionConfig::tiny(),
            warp: WarpFieldConfig::tiny(),
            inference: InferenceOptions {
                decoding: NocsDecoding::tracking(),
            },
            training: TrainingSettings::default(),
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
        self.inference
            .decoding
            .check(MODEL_NAME, self.fusion.nocs_bins)?;
        self.warp.check(MODEL_NAME)
    }
}

/// The named loss terms of one training step (weighted sum in `total`).
#[derive(Debug, Clone)]
pub struct Losses {
    /// The weighted sum (what the optimiser steps on).
    pub total: Tensor,
    /// Stage-1 bin cross-entropy.
    pub nocs_ce: f32,
    /// Refined bin cross-entropy.
    pub refined_ce: f32,
    /// Refined mesh NOCS MSE.
    pub mesh_mse: f32,
    /// Warp-field position MSE.
    pub warp_mse: f32,
}

// ---------------------------------------------------------------------------------------------------------------
// The model
// ---------------------------------------------------------------------------------------------------------------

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
            warp: WarpField::new(&cfg.warp, cfg.fusion.feature_dim, vb.pp("warp"))?,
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
        crate::hub::load_model(name, device, |cfg: &Config, vb| Self::new(cfg, vb))
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Replaces the inference options (the weights do not depend on them).
    pub fn set_inference(&mut self, inference: InferenceOptions) -> Result<()> {
        inference
            .decoding
            .check(MODEL_NAME, self.cfg.fusion.nocs_bins)?;
        self.cfg.inference = inference;
        Ok(())
    }

    /// The fusion stage (stages 1–2 of GarmentTracking, §4.1 of GaPT-DAR: the same code in both models).
    pub fn fusion(&self) -> &FusionStage {
        &self.fusion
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
        self.warp
            .forward(features, point_nocs, pos2, queries, b, &self.device, train)
    }

    /// The batch in each pair's local frame ([`FusionStage::localise`]), and the frames.
    pub fn localise(&self, x: &Batch) -> (Batch, Vec<LocalFrame>) {
        self.fusion.localise(x)
    }

    /// The training loss, stage 3 teacher-forced with GT point and mesh NOCS.
    pub fn forward_train(&self, x: &Batch) -> Result<Losses> {
        self.forward_train_t(x, true)
    }

    /// [`GarmentTracking::forward_train`] in training (`train`) or inference mode (validation).
    pub fn forward_train_t(&self, x: &Batch, train: bool) -> Result<Losses> {
        let _span = tracing::info_span!("garmenttracking.loss").entered();
        check_batch(x, &self.cfg.fusion, true)?;
        let (x, _) = self.localise(x);
        let x = &x;
        let out = self.forward(x, train)?;
        let [ce, rce, mesh] = self.fusion.losses(&out, x)?;
        let warp = self.warp.teacher_forced_loss(&out.features, x, train)?;
        let [w0, w1, w2, w3] = self.cfg.training.loss_weights;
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
        let decoding = self.cfg.inference.decoding;
        let nocs = decoding.tracked_point_nocs(&out)?;
        let refined = to_rows(&out.refined_mesh_nocs)?;
        let queries = tracked_queries(obs.refine_mesh, obs.mesh_nocs, &refined);
        let mesh_points = frames[0].to_world(&to_rows(&self.warp(
            &out.features,
            &nocs,
            &x.pos2,
            &queries,
            false,
        )?)?);
        let (reported, carried) = decoding.reported_point_nocs(&out, nocs)?;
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

    fn loss_t(&self, batch: &PairBatch, train: bool) -> Result<(Tensor, Vec<(&'static str, f32)>)> {
        let l = self.forward_train_t(batch, train)?;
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
