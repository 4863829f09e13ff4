//! GarmentTracking's stage 3, the warp field: per-point `[fused feature | offset inside its voxel | pos]` → MLP →
//! scatter-max into a NOCS volume → UNet3D → trilinear sampling at the mesh NOCS queries → MLP → each query's
//! task-space position. [`crate::models::garmenttracking`] tracks with it; [`crate::models::gaptdar`] can train
//! it alongside as an auxiliary head, so that its fusion stage gets the gradient GarmentTracking's gets
//! (`Config::aux_warp_field`, docs/gaptdar.md, "Session 16").

use crate::models::fusion::Batch;
use crate::nn::bins::{nocs_bin, rows};
use crate::nn::dense3d::{UNet3D, UNet3DConfig};
use crate::nn::grid::{grid_index, sample_at_nocs, scatter_max_volume};
use crate::nn::point::{MlpOrder, SharedMlp};
use crate::{Error, Result};
use candle_core::{Device, Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

fn default_warp_base_sigma() -> f32 {
    0.02
}

/// The warp field's sizes and switches (flattened into GarmentTracking's `config.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WarpFieldConfig {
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
    /// mean (σ = [`WarpFieldConfig::warp_base_sigma`], NOCS units) of the observed positions of the
    /// `warp_base_knn` points whose NOCS are nearest the query, and sees that base and the NOCS distance to the
    /// nearest point; 0 = off (absolute positions, as released). Visible parts then start where nearest-neighbour placement puts them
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
}

impl WarpFieldConfig {
    /// The released code's sizes (a 32³ volume).
    pub fn paper() -> Self {
        WarpFieldConfig {
            volume_size: 32,
            volume_hidden: 256,
            unet: UNet3DConfig::paper(),
            warp_hidden: [256, 256],
            warp_centered: false,
            warp_base_knn: 0,
            warp_base_sigma: default_warp_base_sigma(),
            released_volume_axes: false,
        }
    }

    /// The CPU preset: a 16³ volume, a narrow UNet3D, centred positions and the kernel base (docs/models.md has
    /// the measurements behind it).
    pub fn tiny() -> Self {
        WarpFieldConfig {
            volume_size: 16,
            volume_hidden: 64,
            unet: UNet3DConfig::small(),
            warp_hidden: [64, 64],
            warp_centered: true,
            warp_base_knn: 8,
            warp_base_sigma: default_warp_base_sigma(),
            released_volume_axes: false,
        }
    }

    /// Checks the fields' consistency (typed `Error::Config` naming the field; `model` names the config).
    pub fn check(&self, model: &str) -> Result<()> {
        if self.warp_base_knn > 0
            && !(self.warp_base_sigma > 0.0 && self.warp_base_sigma.is_finite())
        {
            return Err(Error::Config(format!(
                "{model} config: warp_base_sigma {} must be finite and > 0",
                self.warp_base_sigma
            )));
        }
        if self.volume_size < 2 {
            return Err(Error::Config(format!(
                "{model} config: volume size must be at least 2"
            )));
        }
        Ok(())
    }
}

/// The warp field: fused features placed at their NOCS, a UNet3D over the NOCS volume, and a decoder of each
/// query's task-space position (tensor names `point_mlp.*`, `unet.*`, `decoder.*` under the caller's prefix).
#[derive(Debug, Clone)]
pub struct WarpField {
    cfg: WarpFieldConfig,
    point_mlp: SharedMlp,
    unet: UNet3D,
    decoder: SharedMlp,
}

impl WarpField {
    /// Builds the field for fused features of width `feature_dim`.
    pub fn new(cfg: &WarpFieldConfig, feature_dim: usize, vb: VarBuilder) -> Result<Self> {
        let c = cfg.unet.in_channels;
        Ok(Self {
            cfg: cfg.clone(),
            point_mlp: SharedMlp::new(
                &[feature_dim + 6, cfg.volume_hidden, c],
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

    /// GarmentTracking's warp loss: the MSE of the queries' positions to their GT task-space positions, the field
    /// teacher-forced with the GT point and mesh NOCS of `x` (the batch the fused `features` (B, N, f) came from,
    /// in the fusion stage's frame). One function for both models, so their warp terms cannot drift apart.
    pub fn teacher_forced_loss(&self, features: &Tensor, x: &Batch, train: bool) -> Result<Tensor> {
        let (b, dev) = (x.batch_size, features.device());
        let warped = self.forward(
            features,
            &x.gt_nocs2,
            &x.pos2,
            &x.gt_mesh_nocs,
            b,
            dev,
            train,
        )?;
        Ok(candle_nn::loss::mse(
            &warped,
            &rows(&x.gt_mesh_points, b, dev)?,
        )?)
    }

    /// Task-space positions (B, M, 3) of `queries` (B·M NOCS rows), from features placed at `point_nocs`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        features: &Tensor,
        point_nocs: &[[f32; 3]],
        pos2: &[[f32; 3]],
        queries: &[[f32; 3]],
        b: usize,
        dev: &Device,
        train: bool,
    ) -> Result<Tensor> {
        let _span = tracing::info_span!("warp_field").entered();
        let cfg = &self.cfg;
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
        let sampled = sample_at_nocs(&volume, queries, cfg.released_volume_axes)?;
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
