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
use crate::nn::bins::{nocs_bin, rows, to_rows};
use crate::nn::dense3d::{UNet3D, UNet3DConfig};
use crate::nn::grid::{grid_index, scatter_max_volume, trilinear_sample};
use crate::nn::point::{MlpOrder, SharedMlp};
use crate::{Error, Result};
use candle_core::{Device, Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

fn default_warp_base_sigma() -> f32 {
    0.02
}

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
    /// Warp-field volume edge (voxels per axis).
    pub volume_size: usize,
    /// Per-point MLP before the scatter: hidden width (its output is `unet.in_channels`).
    pub volume_hidden: usize,
    /// The warp field's UNet3D.
    pub unet: UNet3DConfig,
    /// Warp decoder hidden widths.
    pub warp_hidden: [usize; 2],
    /// Not in the released code: the warp field sees positions relative to the frame's centroid and adds it
    /// back (docs/models.md, "Decisions"). Off in `paper()`, on in `tiny()`.
    #[serde(default)]
    pub warp_centered: bool,
    /// Not in the released code: the warp decoder predicts an offset from a base position, the Gaussian-weighted
    /// mean (σ = [`Config::warp_base_sigma`], NOCS units) of the observed positions of the `warp_base_knn` points
    /// whose NOCS are nearest the query, and sees that base and the NOCS distance to the nearest point; 0 = off
    /// (absolute positions, as released). Visible parts then start where nearest-neighbour placement puts them
    /// and the field learns what is hidden (docs/models.md, "Decisions"). Off in `paper()`, 8 in `tiny()`.
    #[serde(default)]
    pub warp_base_knn: usize,
    /// σ of the kernel base's weights, NOCS units.
    #[serde(default = "default_warp_base_sigma")]
    pub warp_base_sigma: f32,
    /// The released code's volume axes: the warp decoder's `grid_sample` gets the query `(x, y, z)` un-flipped,
    /// so query x reads the volume's last axis (NOCS z). Off (each query axis reads its own axis, our fix) in
    /// `paper()` and `tiny()`, on in `released()` (docs/compatibility.md).
    #[serde(default)]
    pub released_volume_axes: bool,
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
            volume_size: 32,
            volume_hidden: 256,
            unet: UNet3DConfig::paper(),
            warp_hidden: [256, 256],
            warp_centered: false,
            warp_base_knn: 0,
            warp_base_sigma: default_warp_base_sigma(),
            released_volume_axes: false,
            inference: InferenceOptions::default(),
            training: TrainingSettings::default(),
        }
    }

    /// The released code's computation, so that its checkpoints load and compute what it computes:
    /// [`Config::paper`] with its un-flipped volume axes ([`Config::released_volume_axes`]) and its refiner
    /// ([`FusionConfig::released`]). `tests/released_parity.rs` checks it stage by stage against the released
    /// code run by `scripts/released/golden.py` (docs/compatibility.md).
    pub fn released() -> Self {
        Config {
            fusion: FusionConfig::released(),
            released_volume_axes: true,
            ..Config::paper()
        }
    }

    /// A CPU preset: [`FusionConfig::tiny`], a 16³ volume and a narrow UNet3D (docs/models.md has the
    /// measurements behind it).
    pub fn tiny() -> Self {
        Config {
            model: MODEL_NAME.into(),
            fusion: FusionConfig::tiny(),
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
            warp_base_knn: 8,
            warp_base_sigma: default_warp_base_sigma(),
            released_volume_axes: false,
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
        let _span = tracing::info_span!("warp_field").entered();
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
        // grid_sample's x reads the last axis (iz): pass (z, y, x) so every query axis reads its own axis, or
        // (x, y, z) as released.
        let grid: Vec<[f32; 3]> = queries
            .iter()
            .map(|q| {
                let g = q.map(|v| v * 2.0 - 1.0);
                if cfg.released_volume_axes {
                    g
                } else {
                    [g[2], g[1], g[0]]
                }
            })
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
/// query rows). With `k = 1` this is nearest-neighbour placement ([`crate::models::NearestNeighborTracker`]).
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
        let b = x.batch_size;
        let [ce, rce, mesh] = self.fusion.losses(&out, x)?;
        let warped = self.warp(&out.features, &x.gt_nocs2, &x.pos2, &x.gt_mesh_nocs, train)?;
        let warp = candle_nn::loss::mse(&warped, &rows(&x.gt_mesh_points, b, &self.device)?)?;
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
