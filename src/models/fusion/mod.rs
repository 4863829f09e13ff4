//! The inter-frame fusion stage of GarmentTracking (Xue et al., CVPR 2023), which GaPT-DAR's §4.1 reuses: stage 1
//! NOCS predictor ([`predictor`]: sparse ResUNet, fusion transformer, NOCS classification head) and stage 2
//! refiner ([`refiner`]: Δlogits for the points, scale and offset for the mesh queries). One config
//! ([`FusionConfig`], flattened into both models' `config.json`) and one implementation ([`FusionStage`]), so the
//! two models cannot drift apart; how tracking decodes the logits is the inference option [`NocsDecoding`].

pub mod predictor;
pub mod refiner;

pub use predictor::nocs_log_prior;

use crate::contracts::{Observation, PairBatch, PairSizes, NUM_PRESAMPLE};
use crate::geom::local_frame::{fit_clouds, to_local_clouds, LocalFrame};
use crate::nn::bins::{bin_cross_entropy, decode_bins, rows, to_rows};
use crate::nn::resunet::ResUNetConfig;
use crate::{Error, Result};
use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;
use predictor::NocsPredictor;
use refiner::Refiner;
use serde::{Deserialize, Serialize};

fn unit_temperature() -> f64 {
    1.0
}

/// Which head's logits tracking decodes the point NOCS from ([`NocsDecoding::tracked_nocs_head`]).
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
/// ([`NocsDecoding::reported_point_nocs`]).
pub type ReportedNocs = (Vec<[f32; 3]>, Option<Vec<[f32; 3]>>);

/// Point NOCS rows from logits (B, N, bins, 3): the released `argmax/(bins − 1)` for window 0, else the windowed
/// soft decoding ([`crate::nn::bins::decode_bins_soft`]).
fn decode_window(logits: &Tensor, window: usize) -> Result<Vec<[f32; 3]>> {
    match window {
        0 => to_rows(&decode_bins(logits)?),
        w => crate::nn::bins::decode_bins_soft(logits, w),
    }
}

/// How tracking decodes the fusion stage's point-NOCS logits: an inference option (overridable per run; a
/// checkpoint's `config.json` states its defaults under `"inference"`). The default is the released code's
/// (the refined head's `argmax/(bins − 1)`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct NocsDecoding {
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
    /// ([`crate::contracts::Prediction::nocs`]) where it differs from the [`NocsDecoding::soft_decode_window`] of those it carries to
    /// the next step and places the warp field by ([`crate::contracts::Prediction::carried_nocs`]); `None` = the same (every preset:
    /// the bundled checkpoint was trained and carded without it). 63 reports the whole softmax expectation (the
    /// posterior mean) while the next step's prior stays centred on the sharp windowed mode: the same tracking,
    /// lower D_nocs (docs/models.md, "Decisions").
    #[serde(default)]
    pub report_decode_window: Option<usize>,
}

impl NocsDecoding {
    /// The CPU presets' decoding (GarmentTracking's run T1, shared by GaPT-DAR's `tiny()`): both heads' ensemble,
    /// soft-decoded within 2 bins of the argmax.
    pub fn tracking() -> Self {
        NocsDecoding {
            soft_decode_window: 2,
            tracked_nocs_head: NocsHead::Ensemble,
            report_decode_window: None,
        }
    }

    /// Point NOCS rows from logits (B, N, bins, 3), by [`NocsDecoding::soft_decode_window`].
    pub fn decode_point_nocs(&self, logits: &Tensor) -> Result<Vec<[f32; 3]>> {
        decode_window(logits, self.soft_decode_window)
    }

    /// The tracked point NOCS rows of a forward pass: the logits of [`NocsDecoding::tracked_nocs_head`], decoded by
    /// [`NocsDecoding::decode_point_nocs`].
    pub fn tracked_point_nocs(&self, out: &Output) -> Result<Vec<[f32; 3]>> {
        self.decode_point_nocs(&self.tracked_logits(out)?)
    }

    /// The logits (B, N, bins, 3) of [`NocsDecoding::tracked_nocs_head`].
    pub fn tracked_logits(&self, out: &Output) -> Result<Tensor> {
        Ok(match self.tracked_nocs_head {
            NocsHead::Refined => out.refined_logits.clone(),
            NocsHead::Stage1 => out.logits.clone(),
            NocsHead::Ensemble => ((&out.logits + &out.refined_logits)? * 0.5)?,
        })
    }

    /// The point NOCS a tracking step reports and, where they differ from the `tracked` ones
    /// ([`NocsDecoding::tracked_point_nocs`] of the same output), the tracked ones to carry instead: by
    /// [`NocsDecoding::report_decode_window`]. Without a report window the tracked rows are returned as they are.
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

    /// Checks the windows against the number of bins; `model` names the model in the error.
    pub fn check(&self, model: &str, bins: usize) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("{model} config: {m}")));
        if self.soft_decode_window >= bins {
            return bad(format!(
                "soft_decode_window {} must be below nocs_bins {}",
                self.soft_decode_window, bins
            ));
        }
        if let Some(w) = self.report_decode_window.filter(|&w| w >= bins) {
            return bad(format!(
                "report_decode_window {w} must be below nocs_bins {}",
                bins
            ));
        }
        Ok(())
    }
}

/// The architecture of the fusion stage (stage 1 NOCS predictor and stage 2 refiner), shared with GaPT-DAR, whose
/// §4.1 is this stage: everything that determines its weights and what it computes from them. Flattened into each
/// model's `config.json`; how tracking decodes its logits is [`NocsDecoding`], an inference option.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FusionConfig {
    /// Points per frame (the transformer needs exactly this many).
    pub num_points: usize,
    /// Mesh NOCS queries per frame.
    pub num_mesh_queries: usize,
    /// Voxel edge of the sparse backbone, metres.
    pub voxel_size: f32,
    /// The sparse ResUNet shared by both frames (RGB in, `d_model` features out).
    pub backbone: ResUNetConfig,
    /// Transformer width (= backbone output channels).
    pub d_model: usize,
    /// Hidden width of the transformer's feed-forward layers.
    pub ffn_hidden: usize,
    /// Dropout of the transformer (training only).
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
    /// Not in the released code: both frames of a pair are taken into frame k+1's local frame on the table (its
    /// centroid, and the yaw that puts the principal axis of its horizontal spread along +x,
    /// [`crate::geom::local_frame`]) before the network ([`FusionStage::localise`]); a model's task-space outputs go
    /// back to the world. Garments lie on the table at any yaw; without it the network must learn rotation
    /// equivariance (docs/models.md, run C4). Off in `paper()`, on in `tiny()`.
    #[serde(default)]
    pub canonical_yaw: bool,
    /// Fused per-point feature width.
    pub feature_dim: usize,
    /// NOCS bins per axis.
    pub nocs_bins: usize,
    /// Refiner widths: point MiniPointNet (the mesh nets and the two heads' hidden layers below).
    pub refiner_point: [usize; 3],
    /// Refiner widths: mesh MiniPointNet.
    pub refiner_mesh: [usize; 3],
    /// Refiner widths: the mesh global MiniPointNet.
    pub refiner_mesh_global: [usize; 3],
    /// Refiner widths: hidden layers of the point Δlogits head.
    pub refiner_point_head: [usize; 2],
    /// Refiner widths: hidden layers of the mesh scale-and-offset head.
    pub refiner_mesh_head: [usize; 2],
    /// The released refiner's MiniPointNets end in `bn3(conv3(x))`: a BatchNorm (no ReLU) after their last
    /// layer. Off (a plain last layer) in `paper()` and `tiny()`, on in the models' `released()` presets
    /// (docs/compatibility.md); checkpoints without the field load with it off.
    #[serde(default)]
    pub refiner_last_bn: bool,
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
            canonical_yaw: false,
            feature_dim: 128,
            nocs_bins: 64,
            refiner_point: [256, 256, 1024],
            refiner_mesh: [64, 128, 1024],
            refiner_mesh_global: [512, 512, 1024],
            refiner_point_head: [1024, 512],
            refiner_mesh_head: [512, 256],
            refiner_last_bn: false,
        }
    }

    /// [`FusionConfig::paper`] with the released code's refiner ([`FusionConfig::refiner_last_bn`]), so the
    /// released checkpoints load (docs/compatibility.md).
    pub fn released() -> Self {
        FusionConfig {
            refiner_last_bn: true,
            ..FusionConfig::paper()
        }
    }

    /// The CPU preset: 1000 points, 2000 queries, 5 mm voxels, d = 32, features 64, narrow refiner, the
    /// nearest-previous-NOCS prior on the search side, the robust logit prior (σ 0.03, ε 0.2) and the canonical yaw:
    /// GarmentTracking's run T1, which GaPT-DAR's `tiny()` shares (docs/models.md has the measurements behind it).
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
            nocs_logit_prior: 0.03,
            nocs_prior_floor: 0.2,
            canonical_yaw: true,
            feature_dim: 64,
            nocs_bins: 64,
            refiner_point: [64, 64, 128],
            refiner_mesh: [32, 64, 128],
            refiner_mesh_global: [64, 64, 128],
            refiner_point_head: [128, 64],
            refiner_mesh_head: [64, 32],
            refiner_last_bn: false,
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
            num_presample: NUM_PRESAMPLE,
            num_points: self.num_points,
            num_mesh_queries: self.num_mesh_queries,
            voxel_size: self.voxel_size,
            volume: None,
            planes: None,
            grip: None,
        }
    }

    /// Checks the fields' consistency; `model` names the model in the error.
    pub fn check(&self, model: &str) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("{model} config: {m}")));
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
        super::check_sizes(
            model,
            self.num_points,
            self.num_mesh_queries,
            self.nocs_bins,
            self.voxel_size,
        )?;
        Ok(())
    }
}

/// A batch of frame pairs (shared by the fusion-stage models; see [`PairBatch`]).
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

/// What the network predicts for a batch.
#[derive(Debug, Clone)]
pub struct Output {
    /// (B, N, bins, 3) stage-1 logits.
    pub logits: Tensor,
    /// (B, N, bins, 3) the refiner's logits (stage-1 logits + Δlogits).
    pub refined_logits: Tensor,
    /// (B, M, 3) refined mesh NOCS.
    pub refined_mesh_nocs: Tensor,
    /// (B, N, 128) fused features.
    pub features: Tensor,
}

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
        let _span = tracing::info_span!("fusion").entered();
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

    /// The batch in each pair's local frame (frame k+1's, [`FusionConfig::canonical_yaw`]), and the frames; the
    /// batch itself and world frames when the option is off. Moves `pos1`, `pos2` and `gt_mesh_points`; NOCS and
    /// plane targets stay as they are.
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
