//! GaPT-DAR: *Category-level Garments Pose Tracking via Integrated 2D Deformation and 3D Reconstruction* (2024),
//! as the paper describes it (`../shared/notes/gaptdar-paper.md` §3–4), in its order:
//!
//! - §4.1 inter-frame fusion: GarmentTracking's stages 1–2 ([`FusionStage`], shared code), giving the PC NOCS
//!   `P*_{k+1}` of the observed points, the refined mesh NOCS `P′_{k+1}` of the M queries and fused features;
//! - §4.2 voting-based projection, one plane per stream: the observed points (task space) and the pre-aligned
//!   mesh queries (rest state, eq. 3); a three-layer MLP per point regresses `V_i ∈ R⁷` (normal, offset to the
//!   pivot, heat) and [`vote_plane`] aggregates them; ablations `svd` and `xoz`;
//! - §4.3 garment deformation: 2D PointNet features of both projections, a correlation layer (features pooled
//!   onto the TPS control grid, multiplied element-wise), a regressor to θ, the TPS warp `T(S′_m | θ)` from the
//!   mesh plane to the observed plane, `L_GD` (eq. 4); ablation `direct3d`;
//! - §4.4 depth reconstruction: the observed depths and the warped queries splatted onto an H × W grid over the
//!   observed plane, a conv2d regressor to the depth map, bilinear read-out per query, `L_c` (eq. 5), `L_g`
//!   (eq. 6); output `q + a·e₁ + b·e₂ + d·u` per query (the "mesh Task").
//!
//! Decisions where the paper is silent are in `docs/gaptdar.md`; each has a one-line comment here.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::data::sample::rotate_y;
use crate::geom::gt_plane::{gt_plane, heat_targets, GtPlaneOptions};
use crate::geom::plane::{BatchPlanes, Plane};
use crate::geom::prealign::PreAlignment;
use crate::geom::tps::Tps;
use crate::geom::voting::{vote_losses, vote_plane, VoteHeads, VoteTargets};
use crate::geom::TriMesh;
use crate::models::garmenttracking::{
    check_batch, rows, to_rows, Batch, FusionConfig, FusionStage,
};
use crate::nn::grid2d::{
    bilinear_sample, depth_log_l1, sobel_gradient_loss, splat_bilinear, GridBox,
};
use crate::nn::ops;
use crate::nn::point::{MlpOrder, SharedMlp};
use crate::track::{Observation, PlaneView, PoseTracker, Prediction};
use crate::train::{PairBatch, PairSizes, Trainable};
use crate::{Error, Result};

fn yes() -> bool {
    true
}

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
    pub nocs_ce: f64,
    pub refined_ce: f64,
    pub mesh_nocs: f64,
    pub vote_normal: f64,
    pub vote_offset: f64,
    pub vote_heat: f64,
    /// `L_GD` (or the direct3d position loss).
    pub deformation: f64,
    /// λ_c of eq. (7).
    pub depth_consistency: f64,
    /// λ_g of eq. (7).
    pub depth_gradient: f64,
}

/// Configuration; mirrors `config.json` (the fusion-stage fields are flattened into it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Config {
    /// Always `"gaptdar"`.
    pub model: String,
    /// §4.1, GarmentTracking's stages 1–2.
    #[serde(flatten)]
    pub fusion: FusionConfig,
    pub projection: Projection,
    pub deformation: Deformation,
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
    /// Hidden widths of the θ regressor.
    pub regressor_hidden: [usize; 2],
    /// Depth map edge (H = W).
    pub depth_grid: usize,
    /// Channels of the depth regressor's hidden convolutions.
    pub depth_channels: usize,
    /// σ of the heat targets, metres.
    pub heat_sigma: f32,
    /// Train the direct3d head alongside tps2d (on detached features), so one checkpoint serves both arms of
    /// the deformation ablation. Absent in a config: on (how every checkpoint so far was trained).
    #[serde(default = "yes")]
    pub aux_direct_head: bool,
    /// GT plane search: candidate normals and raster resolution.
    pub gt_plane_candidates: usize,
    pub gt_plane_resolution: usize,
    pub loss_weights: LossWeights,
}

impl Config {
    /// The paper's sizes on GarmentTracking's released fusion stage.
    pub fn paper() -> Self {
        Config {
            model: MODEL_NAME.into(),
            fusion: FusionConfig::paper(),
            projection: Projection::Voting,
            deformation: Deformation::Tps2d,
            vote_hidden: [256, 256],
            pointnet2d: [128, 256],
            tps_grid: 6,
            tps_affine_init: true,
            regressor_hidden: [512, 256],
            depth_grid: 64,
            depth_channels: 64,
            heat_sigma: 0.05,
            aux_direct_head: true,
            gt_plane_candidates: 1024,
            gt_plane_resolution: 128,
            loss_weights: LossWeights::default_weights(),
        }
    }

    /// The CPU preset on [`FusionConfig::tiny`] (the same fusion stage as `garmenttracking-shirt`).
    pub fn tiny() -> Self {
        Config {
            model: MODEL_NAME.into(),
            fusion: FusionConfig::tiny(),
            projection: Projection::Voting,
            deformation: Deformation::Tps2d,
            vote_hidden: [64, 64],
            pointnet2d: [32, 32],
            tps_grid: 5,
            tps_affine_init: true,
            regressor_hidden: [128, 64],
            depth_grid: 32,
            depth_channels: 16,
            heat_sigma: 0.05,
            // 256 directions (≈ 9° apart) on a 64² raster: ≈ 40 ms per mesh; cached per frame in training.
            aux_direct_head: true,
            gt_plane_candidates: 256,
            gt_plane_resolution: 64,
            loss_weights: LossWeights::default_weights(),
        }
    }

    fn check(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("gaptdar config: {m}")));
        if self.model != MODEL_NAME {
            return bad(format!("model is {:?}", self.model));
        }
        self.fusion.check(MODEL_NAME)?;
        if self.tps_grid < 2 || self.depth_grid < 4 {
            return bad("tps_grid must be ≥ 2 and depth_grid ≥ 4".into());
        }
        if self.heat_sigma.is_nan()
            || self.heat_sigma <= 0.0
            || self.gt_plane_candidates == 0
            || self.gt_plane_resolution < 4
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
        }
    }
}

// ---------------------------------------------------------------------------------------------------------------
// Small blocks
// ---------------------------------------------------------------------------------------------------------------

/// A plain linear stack (ReLU between layers, none after the last), on rows of a (B, C) tensor: the θ regressor
/// and the direct3d head see one row per sample, too few for BatchNorm statistics.
#[derive(Debug, Clone)]
struct PlainMlp {
    layers: Vec<(Tensor, Tensor)>,
}

impl PlainMlp {
    /// `zero_last`: the last layer starts at zero (θ = 0 is the identity warp).
    fn new(channels: &[usize], zero_last: bool, vb: VarBuilder) -> Result<Self> {
        let n = channels.len() - 1;
        let mut layers = Vec::with_capacity(n);
        for i in 0..n {
            let (cin, cout) = (channels[i], channels[i + 1]);
            let vb = vb.pp(format!("layers.{i}"));
            let bound = 1.0 / (cin as f64).sqrt();
            let init = if zero_last && i == n - 1 {
                Init::Const(0.0)
            } else {
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                }
            };
            layers.push((
                vb.get_with_hints((cout, cin), "weight", init)?,
                vb.get_with_hints(cout, "bias", Init::Const(0.0))?,
            ));
        }
        Ok(Self { layers })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let c = *dims.last().unwrap_or(&0);
        // (..., C) -> (P, C)
        let mut h = x.reshape(((), c))?;
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = ops::add_bias(&h.matmul(&w.t()?)?, b)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        let mut out = dims;
        *out.last_mut().unwrap_or(&mut 0) = h.dim(1)?;
        Ok(h.reshape(out)?)
    }
}

/// The voting MLP of one stream: a per-point layer, the max-pooled global feature joined to every point, two
/// more layers → `V_i ∈ R⁷`. The global join lets a point regress its offset to a pivot it cannot see.
#[derive(Debug, Clone)]
struct VoteNet {
    local: SharedMlp,
    head: SharedMlp,
}

impl VoteNet {
    fn new(cin: usize, [h1, h2]: [usize; 2], vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            local: SharedMlp::new(&[cin, h1], MlpOrder::BnRelu, false, vb.pp("local"))?,
            head: SharedMlp::new(&[2 * h1, h2, 7], MlpOrder::BnRelu, true, vb.pp("head"))?,
        })
    }

    /// (B, N, cin) → raw votes (B, N, 7).
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let n = x.dim(1)?;
        let local = self.local.forward_t(x, train)?;
        let global = ops::expand_points(&ops::max_points(&local)?, n)?;
        self.head
            .forward_t(&Tensor::cat(&[&local, &global], 2)?, train)
    }
}

/// The depth regressor: three 3 × 3 convolutions (ReLU between) over the splatted grid → one depth channel.
#[derive(Debug, Clone)]
struct DepthNet {
    convs: Vec<(Conv2d, Tensor)>,
}

impl DepthNet {
    fn new(cin: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        let cfg = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let widths = [cin, hidden, hidden, 1];
        let mut convs = Vec::new();
        for i in 0..3 {
            let vb = vb.pp(format!("conv{i}"));
            // Bias added with a ones-product (nn::ops) rather than candle's broadcast, whose backward is slow.
            let conv = candle_nn::conv2d_no_bias(widths[i], widths[i + 1], 3, cfg, vb.clone())?;
            let bias = vb.get_with_hints(widths[i + 1], "bias", Init::Const(0.0))?;
            convs.push((conv, bias));
        }
        Ok(Self { convs })
    }

    /// (B, cin, H, W) → (B, 1, H, W).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, (conv, bias)) in self.convs.iter().enumerate() {
            h = ops::channel_affine(&conv.forward(&h)?, None, Some(bias))?;
            if i + 1 < self.convs.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

// ---------------------------------------------------------------------------------------------------------------
// Ground-truth planes (training targets)
// ---------------------------------------------------------------------------------------------------------------

/// The two GT planes of one frame: the task-space surface's and the rest (NOCS) surface's, both as stored
/// (unrotated); the rest pivot is in NOCS units.
#[derive(Debug, Clone, Copy)]
struct FramePlanes {
    observed: Plane,
    rest: Plane,
}

fn rotate_plane(p: &Plane, angle: f32) -> Result<Plane> {
    let n = rotate_y(&[p.normal()], angle)[0];
    let q = rotate_y(&[p.pivot()], angle)[0];
    Plane::new(n, q)
}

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
pub struct Inference {
    /// Decoded NOCS of the observed points to report, and the tracked ones to carry where they differ, as
    /// [`Prediction::nocs`] / [`Prediction::carried_nocs`] (`FusionConfig::reported_point_nocs`; by default the
    /// refined head's argmax, nothing else carried).
    pub nocs: Vec<[f32; 3]>,
    pub carried_nocs: Option<Vec<[f32; 3]>>,
    /// The refiner's mesh NOCS of the queries.
    pub refined_mesh_nocs: Vec<[f32; 3]>,
    pub deformed: Deformed,
}

/// The named loss terms of one training step.
#[derive(Debug, Clone)]
pub struct Losses {
    pub total: Tensor,
    pub terms: Vec<(&'static str, f32)>,
}

/// GaPT-DAR: fusion stage + voting projection + 2D deformation + depth reconstruction.
#[derive(Debug, Clone)]
pub struct GaptDar {
    cfg: Config,
    fusion: FusionStage,
    vote_observed: VoteNet,
    vote_mesh: VoteNet,
    pointnet_observed: SharedMlp,
    pointnet_mesh: SharedMlp,
    regressor: PlainMlp,
    tps: Tps,
    depth: DepthNet,
    direct: PlainMlp,
    gt_planes: Arc<Mutex<HashMap<String, Plane>>>,
    device: Device,
}

impl GaptDar {
    /// Builds the network; tensor names `predictor.*`, `refiner.*` (the fusion stage, as GarmentTracking's),
    /// `vote_observed.*`, `vote_mesh.*`, `pointnet_observed.*`, `pointnet_mesh.*`, `regressor.*`, `depth.*`,
    /// `direct.*`.
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        cfg.check()?;
        let f = cfg.fusion.feature_dim;
        let [c1, c2] = cfg.pointnet2d;
        let g2 = cfg.tps_grid * cfg.tps_grid;
        let [r1, r2] = cfg.regressor_hidden;
        Ok(Self {
            cfg: cfg.clone(),
            fusion: FusionStage::new(&cfg.fusion, vb.clone())?,
            // observed stream: [fused feature, xyz − centroid]; mesh stream: [aligned xyz − centroid, NOCS]
            vote_observed: VoteNet::new(f + 3, cfg.vote_hidden, vb.pp("vote_observed"))?,
            vote_mesh: VoteNet::new(6, cfg.vote_hidden, vb.pp("vote_mesh"))?,
            // (a, b) / radius and the point's NOCS: without the NOCS the correlation sees two silhouettes only
            pointnet_observed: SharedMlp::new(
                &[5, c1, c2],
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
            gt_planes: Arc::new(Mutex::new(HashMap::new())),
            device: vb.device().clone(),
        })
    }

    /// Loads a checkpoint by name or path (see [`crate::hub::resolve`]).
    pub fn from_pretrained(name: &str, device: &Device) -> Result<Self> {
        crate::hub::load_model(name, MODEL_NAME, device, |cfg: &Config, vb| {
            Self::new(cfg, vb)
        })
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// This model with another projection or deformation switch (the ablations evaluated on one checkpoint).
    pub fn with_ablation(mut self, projection: Projection, deformation: Deformation) -> Self {
        self.cfg.projection = projection;
        self.cfg.deformation = deformation;
        self
    }

    // -- §4.2 voting-based projection ---------------------------------------------------------------------------

    /// Raw votes (B, N, 7) of the observed stream and (B, M, 7) of the mesh stream.
    fn votes(
        &self,
        features: &Tensor,
        pos2: &Tensor,
        aligned: &Tensor,
        queries: &Tensor,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let (n, m) = (pos2.dim(1)?, aligned.dim(1)?);
        let centred = |p: &Tensor, k: usize| -> Result<Tensor> {
            Ok((p - ops::expand_points(&ops::mean_points(p)?, k)?)?)
        };
        let obs_in = Tensor::cat(&[features, &centred(pos2, n)?], 2)?;
        let mesh_in = Tensor::cat(&[&centred(aligned, m)?, queries], 2)?;
        Ok((
            self.vote_observed.forward(&obs_in, train)?,
            self.vote_mesh.forward(&mesh_in, train)?,
        ))
    }

    /// The planes the configured projection gives from the votes (or from the points, for svd / xoz).
    fn predicted_planes(
        &self,
        pos2: &Tensor,
        aligned: &Tensor,
        votes: &(Tensor, Tensor),
    ) -> Result<(BatchPlanes, BatchPlanes)> {
        match self.cfg.projection {
            Projection::Voting => {
                let (no, qo) = vote_plane(pos2, &VoteHeads::from_raw(&votes.0)?)?;
                let (nm, qm) = vote_plane(aligned, &VoteHeads::from_raw(&votes.1)?)?;
                Ok((
                    BatchPlanes::new(&no.detach(), &qo.detach())?,
                    BatchPlanes::new(&nm.detach(), &qm.detach())?,
                ))
            }
            p => {
                let fit = |t: &Tensor| -> Result<BatchPlanes> {
                    let b = t.dim(0)?;
                    let all = to_rows(t)?;
                    let k = all.len() / b;
                    let planes = (0..b)
                        .map(|i| {
                            let pts = &all[i * k..(i + 1) * k];
                            if p == Projection::Svd {
                                Plane::svd(pts)
                            } else {
                                Plane::xoz(pts)
                            }
                        })
                        .collect::<Result<Vec<_>>>()?;
                    planes_tensor(&planes, &self.device)
                };
                Ok((fit(pos2)?, fit(aligned)?))
            }
        }
    }

    // -- §4.3 deformation and §4.4 depth -------------------------------------------------------------------------

    /// Maps the pre-aligned queries to task space. `point_nocs` (B, N, 3) are the observed points' NOCS,
    /// `queries` (B, M, 3) the queries' NOCS; `planes` (observed, mesh).
    #[allow(clippy::too_many_arguments)]
    fn deform(
        &self,
        features: &Tensor,
        pos2: &Tensor,
        point_nocs: &Tensor,
        point_aligned: &Tensor,
        aligned: &Tensor,
        queries: &Tensor,
        planes: (BatchPlanes, BatchPlanes),
        train: bool,
    ) -> Result<Deformed> {
        let (b, n, _) = pos2.dims3()?;
        let m = aligned.dim(1)?;
        if self.cfg.deformation == Deformation::Direct3d {
            let points = self.direct_positions(features, aligned, queries)?;
            return Ok(Deformed {
                points,
                warped: None,
                depth: None,
                depth_map: None,
                radius: vec![1.0; b],
                planes,
                aligned: aligned.clone(),
                view: None,
            });
        }
        let (obs_plane, mesh_plane) = &planes;
        let sw = obs_plane.project(pos2)?; // (B, N, 3): a, b, d
        let sm = mesh_plane.project(aligned)?; // (B, M, 3)
                                               // Radius of the observed footprint (constant for the gradient): both planes share it (same metric scale).
        let radius: Vec<f32> = {
            let ab = to_rows(&sw)?;
            (0..b)
                .map(|i| {
                    let r = ab[i * n..(i + 1) * n]
                        .iter()
                        .map(|p| (p[0] * p[0] + p[1] * p[1]).sqrt())
                        .fold(0.0f32, f32::max);
                    1.05 * r.max(1e-3)
                })
                .collect()
        };
        let inv_r = Tensor::from_vec(
            radius.iter().map(|r| 1.0 / r).collect::<Vec<_>>(),
            (b, 1, 1),
            &self.device,
        )?;
        let norm2 = |s: &Tensor, k: usize| -> Result<Tensor> {
            Ok(s.narrow(2, 0, 2)?
                .broadcast_mul(&inv_r.broadcast_as((b, k, 1))?.contiguous()?)?)
        };
        let (sw2, sm2) = (norm2(&sw, n)?, norm2(&sm, m)?);
        // 2D PointNets and the correlation layer on the control grid.
        let fw = self
            .pointnet_observed
            .forward_t(&Tensor::cat(&[&sw2, point_nocs], 2)?, train)?;
        let fm = self
            .pointnet_mesh
            .forward_t(&Tensor::cat(&[&sm2, queries], 2)?, train)?;
        let g = self.cfg.tps_grid;
        let unit = GridBox::unit();
        let (pw, _) = splat_bilinear(&sw2, &fw, &unit, g, g)?.mean(1e-3)?;
        let (pm, _) = splat_bilinear(&sm2, &fm, &unit, g, g)?.mean(1e-3)?;
        let c = fw.dim(2)?;
        // (B, C, g, g) ⊙ (B, C, g, g) -> (B, C·g²) -> θ (B, g², 2)
        let corr = (pw * pm)?.reshape((b, c * g * g))?;
        let mut theta = self.regressor.forward(&corr)?.reshape((b, g * g, 2))?;
        if self.cfg.tps_affine_init {
            // The observed points' NOCS, pre-aligned and projected on the mesh plane, pair each point's mesh-plane
            // position with its observed-plane one: their least-squares affine map starts θ.
            let spn = norm2(&mesh_plane.project(point_aligned)?, n)?;
            let init = self
                .tps
                .affine_theta(&to_rows2(&spn)?, &to_rows2(&sw2)?, b)?;
            theta = (theta + Tensor::from_vec(init, (b, g * g, 2), &self.device)?)?;
        }
        // (B, M, 2), normalised observed-plane coordinates
        let warped = self.tps.warp(&sm2, &theta)?;
        // Depth: observed depths (cm) and warped-query features splatted on the observed plane.
        let (hw, dn) = (self.cfg.depth_grid, 100.0);
        let obs_vals = Tensor::cat(
            &[
                (sw.narrow(2, 2, 1)? * dn)?,
                Tensor::ones((b, n, 1), DType::F32, &self.device)?,
            ],
            2,
        )?;
        let so = splat_bilinear(&sw2, &obs_vals, &unit, hw, hw)?;
        // channel 0 of the weighted mean: the observed depth
        let obs_depth = so.mean(1e-3)?.0.narrow(1, 0, 1)?;
        let wd = warped.detach();
        let sq = splat_bilinear(&wd, &fm, &unit, hw, hw)?;
        let grid = Tensor::cat(&[&obs_depth, &so.weight, &sq.sum, &sq.weight], 1)?;
        let depth_map = self.depth.forward(&grid)?; // (B, 1, H, W), cm
        let depth_cm = bilinear_sample(&depth_map, &wd, &unit)?; // (B, M, 1)
        let r = Tensor::from_vec(radius.clone(), (b, 1, 1), &self.device)?;
        let ab = warped.broadcast_mul(&r.broadcast_as((b, m, 1))?.contiguous()?)?;
        let depth = (&depth_cm / dn)?;
        let points = planes.0.unproject(&Tensor::cat(&[&ab, &depth], 2)?)?;
        let view = (!train)
            .then(|| -> Result<PlaneView> {
                Ok(PlaneView {
                    observed: to_rows2(&sw2)?,
                    mesh_before: to_rows2(&sm2)?,
                    mesh_after: to_rows2(&warped)?,
                })
            })
            .transpose()?;
        Ok(Deformed {
            view,
            points,
            warped: Some(ab),
            depth: Some(depth),
            depth_map: Some(depth_map),
            radius,
            planes,
            aligned: aligned.clone(),
        })
    }

    /// The direct3d ablation head: `[aligned − centroid, NOCS, global fused feature]` → displacement of each
    /// pre-aligned query, (B, M, 3) task-space positions.
    fn direct_positions(
        &self,
        features: &Tensor,
        aligned: &Tensor,
        queries: &Tensor,
    ) -> Result<Tensor> {
        let m = aligned.dim(1)?;
        let centre = ops::expand_points(&ops::mean_points(aligned)?, m)?;
        let global = ops::expand_points(&ops::max_points(features)?, m)?;
        let x = Tensor::cat(&[&(aligned - &centre)?, queries, &global], 2)?;
        Ok((aligned + self.direct.forward(&x)?)?)
    }

    /// Pre-aligns each batch element's queries (B·M NOCS rows) onto its observed points (eq. 3), (B, M, 3).
    fn prealign(
        &self,
        queries: &[[f32; 3]],
        pos2: &[[f32; 3]],
        b: usize,
    ) -> Result<(Tensor, Vec<PreAlignment>)> {
        let (m, n) = (queries.len() / b, pos2.len() / b);
        let mut out = Vec::with_capacity(queries.len());
        let mut fits = Vec::with_capacity(b);
        for i in 0..b {
            // Target = the observed task-space points (docs/gaptdar.md, "Pre-alignment").
            let fit = PreAlignment::fit(&queries[i * m..(i + 1) * m], &pos2[i * n..(i + 1) * n])?;
            out.extend(fit.apply(&queries[i * m..(i + 1) * m]));
            fits.push(fit);
        }
        Ok((rows(&out, b, &self.device)?, fits))
    }

    /// GT planes of pair `i`, rotated by its augmentation. Cached: the observed plane by frame key, the rest plane
    /// by video (the key without its frame number; the rest mesh is fixed per instance).
    fn gt_planes_of(&self, x: &Batch, i: usize) -> Result<FramePlanes> {
        let need = || {
            Error::invalid(
                "gaptdar training needs batches from train::pair_batch (frame keys and meshes)",
            )
        };
        let key = x.keys2.get(i).ok_or_else(need)?;
        let mesh = x.meshes2.get(i).ok_or_else(need)?;
        let video_key = format!(
            "rest:{}",
            key.rsplit_once('_').map_or(key.as_str(), |k| k.0)
        );
        let opts = GtPlaneOptions {
            candidates: self.cfg.gt_plane_candidates,
            resolution: self.cfg.gt_plane_resolution,
        };
        let cached = |k: &str| -> Result<Option<Plane>> {
            Ok(self
                .gt_planes
                .lock()
                .map_err(|_| Error::invalid("GT plane cache poisoned"))?
                .get(k)
                .copied())
        };
        let store = |k: String, p: Plane| -> Result<()> {
            self.gt_planes
                .lock()
                .map_err(|_| Error::invalid("GT plane cache poisoned"))?
                .insert(k, p);
            Ok(())
        };
        let observed = match cached(key)? {
            Some(p) => p,
            None => {
                let tm = TriMesh {
                    verts: mesh.verts.clone(),
                    faces: mesh.faces.clone(),
                };
                let p = gt_plane(&tm, &opts)?.plane;
                store(key.clone(), p)?;
                p
            }
        };
        let rest = match cached(&video_key)? {
            Some(p) => p,
            None => {
                let tm = TriMesh {
                    verts: mesh.nocs_verts.clone(),
                    faces: mesh.faces.clone(),
                };
                let p = gt_plane(&tm, &opts)?.plane;
                store(video_key, p)?;
                p
            }
        };
        let angle = x.y_rotations.get(i).copied().unwrap_or(0.0);
        Ok(FramePlanes {
            observed: rotate_plane(&observed, angle)?,
            rest,
        })
    }

    /// The training loss: fusion terms, voting terms of both streams against the GT planes, and — projected
    /// with the GT planes and teacher-forced with GT point and mesh NOCS — `L_GD`, `L_c`, `L_g`.
    pub fn forward_train(&self, x: &Batch) -> Result<Losses> {
        check_batch(x, &self.cfg.fusion, true)?;
        let b = x.batch_size;
        let (n, m) = (self.cfg.fusion.num_points, self.cfg.fusion.num_mesh_queries);
        if x.meshes2.len() != b || x.y_rotations.len() != b {
            return Err(Error::invalid(
                "gaptdar training needs batches from train::pair_batch (frame keys and meshes)",
            ));
        }
        let out = self.fusion.forward(x, true)?;
        let [ce, rce, mesh_mse] = self.fusion.losses(&out, x)?;
        let dev = &self.device;
        let pos2 = rows(&x.pos2, b, dev)?;
        let gt_q = rows(&x.gt_mesh_nocs, b, dev)?;
        let (aligned, fits) = self.prealign(&x.gt_mesh_nocs, &x.pos2, b)?;
        let votes = self.votes(&out.features, &pos2, &aligned, &gt_q, true)?;
        // GT planes: observed from the task-space mesh; mesh stream = the rest plane moved by the pre-alignment.
        let mut obs_planes = Vec::with_capacity(b);
        let mut mesh_planes = Vec::with_capacity(b);
        for (i, fit) in fits.iter().enumerate() {
            let p = self.gt_planes_of(x, i)?;
            obs_planes.push(p.observed);
            mesh_planes.push(Plane::new(
                p.rest.normal(),
                fit.apply_point(p.rest.pivot()),
            )?);
        }
        let aligned_rows = to_rows(&aligned)?;
        let vt_obs = vote_targets(&obs_planes, &x.pos2, n, self.cfg.heat_sigma, dev)?;
        let vt_mesh = vote_targets(&mesh_planes, &aligned_rows, m, self.cfg.heat_sigma, dev)?;
        let lo = vote_losses(&VoteHeads::from_raw(&votes.0)?, &vt_obs)?;
        let lm = vote_losses(&VoteHeads::from_raw(&votes.1)?, &vt_mesh)?;
        let planes = (
            planes_tensor(&obs_planes, dev)?,
            planes_tensor(&mesh_planes, dev)?,
        );
        let gt_pts = rows(&x.gt_mesh_points, b, dev)?;
        let point_nocs = rows(&x.gt_nocs2, b, dev)?;
        let point_aligned = apply_fits(&fits, &x.gt_nocs2, b, dev)?;
        let d = self.deform(
            &out.features,
            &pos2,
            &point_nocs,
            &point_aligned,
            &aligned,
            &gt_q,
            planes,
            true,
        )?;
        let w = &self.cfg.loss_weights;
        let s = |t: &Tensor| t.to_scalar::<f32>();
        let mut terms = vec![
            ("ce", s(&ce)?),
            ("ce_ref", s(&rce)?),
            ("mesh", s(&mesh_mse)?),
        ];
        let mut total = ((((&ce * w.nocs_ce)? + (&rce * w.refined_ce)?)?
            + (&mesh_mse * w.mesh_nocs)?)?
            + ((&lo.normal + &lm.normal)? * w.vote_normal)?)?;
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
                // The direct3d head trains alongside on detached features (its own parameters only), so one
                // checkpoint serves both arms of the deformation ablation (docs/gaptdar.md, "Ablations").
                if self.cfg.aux_direct_head {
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
        Ok(Losses { total, terms })
    }

    /// One inference step: fusion, predicted planes, deformation.
    pub fn infer(&self, x: &Batch, refine_mesh: bool) -> Result<Inference> {
        let out = self.fusion.forward(x, false)?;
        let b = x.batch_size;
        let dev = &self.device;
        // The fusion stage's decoding options (defaults: the refined logits' argmax, as GarmentTracking's code).
        let tracked = self.cfg.fusion.tracked_point_nocs(&out)?;
        let nocs = rows(&tracked, b, dev)?;
        let refined = to_rows(&out.refined_mesh_nocs)?;
        // Queries: the refined mesh NOCS on the steps that refine, else the carried ones (as GarmentTracking).
        let queries = if refine_mesh {
            refined.clone()
        } else {
            x.mesh_nocs.clone()
        };
        let pos2 = rows(&x.pos2, b, dev)?;
        let (aligned, fits) = self.prealign(&queries, &x.pos2, b)?;
        let point_aligned = apply_fits(&fits, &tracked, b, dev)?;
        let q = rows(&queries, b, dev)?;
        let votes = self.votes(&out.features, &pos2, &aligned, &q, false)?;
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
        let (reported, carried_nocs) = self.cfg.fusion.reported_point_nocs(&out, tracked)?;
        Ok(Inference {
            nocs: reported,
            carried_nocs,
            refined_mesh_nocs: refined,
            deformed,
        })
    }
}

/// `points` (B·N rows) moved by each element's pre-alignment, (B, N, 3).
fn apply_fits(
    fits: &[PreAlignment],
    points: &[[f32; 3]],
    b: usize,
    dev: &Device,
) -> Result<Tensor> {
    let n = points.len() / b;
    let moved: Vec<[f32; 3]> = (0..b)
        .flat_map(|i| fits[i].apply(&points[i * n..(i + 1) * n]))
        .collect();
    rows(&moved, b, dev)
}

/// A (B, N, 2) tensor as rows.
fn to_rows2(t: &Tensor) -> Result<Vec<[f32; 2]>> {
    let v = t.flatten_all()?.to_vec1::<f32>()?;
    Ok(v.chunks_exact(2).map(|c| [c[0], c[1]]).collect())
}

/// Tensors of per-element planes.
fn planes_tensor(planes: &[Plane], dev: &Device) -> Result<BatchPlanes> {
    let b = planes.len();
    let normals: Vec<f32> = planes.iter().flat_map(|p| p.normal()).collect();
    let pivots: Vec<f32> = planes.iter().flat_map(|p| p.pivot()).collect();
    BatchPlanes::new(
        &Tensor::from_vec(normals, (b, 3), dev)?,
        &Tensor::from_vec(pivots, (b, 3), dev)?,
    )
}

/// Voting targets of `points` (B·k rows) for the per-element planes.
fn vote_targets(
    planes: &[Plane],
    points: &[[f32; 3]],
    k: usize,
    sigma: f32,
    dev: &Device,
) -> Result<VoteTargets> {
    let b = planes.len();
    let mut offsets = Vec::with_capacity(b * k);
    let mut heat = Vec::with_capacity(b * k);
    for (i, p) in planes.iter().enumerate() {
        let pts = &points[i * k..(i + 1) * k];
        let q = p.pivot();
        offsets.extend(pts.iter().map(|x| [q[0] - x[0], q[1] - x[1], q[2] - x[2]]));
        heat.extend(heat_targets(pts, q, sigma)?);
    }
    let normals: Vec<f32> = planes.iter().flat_map(|p| p.normal()).collect();
    Ok(VoteTargets {
        normals: Tensor::from_vec(normals, (b, 3), dev)?,
        offsets: rows(&offsets, b, dev)?,
        heat: Tensor::from_vec(heat, (b, k), dev)?,
    })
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
        self.cfg.fusion.pair_sizes()
    }

    fn loss(&self, batch: &PairBatch) -> Result<(Tensor, Vec<(&'static str, f32)>)> {
        let l = self.forward_train(batch)?;
        Ok((l.total, l.terms))
    }
}
