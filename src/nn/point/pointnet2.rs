//! PointNet++ (GarmentNets' canonicalisation backbone): farthest point sampling, ball query and grouping, set
//! abstraction, feature propagation (3-NN inverse-distance interpolation), batched over clouds of different sizes,
//! and the segmentation network [`PointNet2`].

use candle_core::Tensor;
use candle_nn::VarBuilder;
use rayon::prelude::*;

use super::{MlpOrder, SharedMlp};
use crate::{Error, Result};

mod pyg;
pub use pyg::PygOptions;

fn d2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

/// Farthest point sampling of `m` points starting at index `start` (deterministic); returns indices.
pub fn farthest_point_sampling(points: &[[f32; 3]], m: usize, start: usize) -> Result<Vec<u32>> {
    if points.is_empty() || m == 0 || m > points.len() || start >= points.len() {
        return Err(Error::invalid(format!(
            "FPS: cannot pick {m} of {} points from index {start}",
            points.len()
        )));
    }
    let mut dist = vec![f32::INFINITY; points.len()];
    let mut out = Vec::with_capacity(m);
    let mut cur = start;
    for _ in 0..m {
        out.push(cur as u32);
        let c = points[cur];
        let mut best = (f32::NEG_INFINITY, 0usize);
        for (i, p) in points.iter().enumerate() {
            let v = dist[i].min(d2(p, &c));
            dist[i] = v;
            if v > best.0 {
                best = (v, i);
            }
        }
        cur = best.1;
    }
    Ok(out)
}

/// Ball query: for each centre, up to `k` points within `radius` in index order (PyG's `radius`); a centre with
/// no point in range gets its nearest point. Returns (M·k) indices, row-major, each row padded by repeating its
/// first neighbour, and the number of real neighbours per row ([`group_and_pool`] masks the padding out, so a
/// duplicate never receives a second copy of the gradient).
pub fn ball_query(
    points: &[[f32; 3]],
    centres: &[[f32; 3]],
    radius: f32,
    k: usize,
) -> Result<(Vec<u32>, Vec<usize>)> {
    if points.is_empty() || k == 0 || radius.is_nan() || radius <= 0.0 {
        return Err(Error::invalid(
            "ball query needs points, k > 0 and radius > 0",
        ));
    }
    let r2 = radius * radius;
    let rows: Vec<(Vec<u32>, usize)> = centres
        .par_iter()
        .map(|c| {
            let mut row = Vec::with_capacity(k);
            for (i, p) in points.iter().enumerate() {
                if d2(p, c) <= r2 {
                    row.push(i as u32);
                    if row.len() == k {
                        break;
                    }
                }
            }
            if row.is_empty() {
                let near = points
                    .iter()
                    .enumerate()
                    .min_by(|a, b| d2(a.1, c).total_cmp(&d2(b.1, c)))
                    .map_or(0, |(i, _)| i as u32);
                row.push(near);
            }
            let (first, count) = (row[0], row.len());
            row.resize(k, first);
            (row, count)
        })
        .collect();
    let counts = rows.iter().map(|r| r.1).collect();
    Ok((rows.into_iter().flat_map(|r| r.0).collect(), counts))
}

/// For each target, its `k` nearest sources (brute force, ties by index) and squared distances.
pub fn knn(sources: &[[f32; 3]], targets: &[[f32; 3]], k: usize) -> Result<(Vec<u32>, Vec<f32>)> {
    if k == 0 || k > sources.len() {
        return Err(Error::invalid(format!(
            "kNN: k = {k} with {} sources",
            sources.len()
        )));
    }
    let rows: Vec<(Vec<u32>, Vec<f32>)> = targets
        .par_iter()
        .map(|t| {
            let mut best: Vec<(f32, u32)> = Vec::with_capacity(k + 1);
            for (i, s) in sources.iter().enumerate() {
                let d = d2(s, t);
                if best.len() < k || d < best[best.len() - 1].0 {
                    let pos = best.partition_point(|b| b.0 <= d);
                    best.insert(pos, (d, i as u32));
                    best.truncate(k);
                }
            }
            (
                best.iter().map(|b| b.1).collect(),
                best.iter().map(|b| b.0).collect(),
            )
        })
        .collect();
    let mut idx = Vec::with_capacity(targets.len() * k);
    let mut dist = Vec::with_capacity(targets.len() * k);
    for (i, d) in rows {
        idx.extend(i);
        dist.extend(d);
    }
    Ok((idx, dist))
}

fn pos_tensor(p: &[[f32; 3]], like: &Tensor) -> Result<Tensor> {
    let flat: Vec<f32> = p.iter().flatten().copied().collect();
    Ok(Tensor::from_vec(flat, (p.len(), 3), like.device())?.to_dtype(like.dtype())?)
}

/// PointNet++ set abstraction (PyG `PointConv` with max aggregation): FPS by `ratio`, ball query
/// (`radius`, `k`), messages `[x_j, pos_j − pos_i]` through a [`SharedMlp`], max over neighbours.
#[derive(Debug, Clone)]
pub struct SetAbstraction {
    ratio: f32,
    radius: f32,
    k: usize,
    mlp: SharedMlp,
}

impl SetAbstraction {
    /// `channels[0]` must be the feature width + 3.
    pub fn new(
        ratio: f32,
        radius: f32,
        k: usize,
        channels: &[usize],
        vb: VarBuilder,
    ) -> Result<Self> {
        if !(ratio > 0.0 && ratio <= 1.0) {
            return Err(Error::Config(format!(
                "SA ratio must be in (0, 1], got {ratio}"
            )));
        }
        Ok(Self {
            ratio,
            radius,
            k,
            mlp: SharedMlp::new(channels, MlpOrder::ReluBn, false, vb.pp("mlp"))?,
        })
    }

    /// One point cloud: features (N, C) at `pos` → (sampled positions, their indices, features (M, C')).
    pub fn forward_t(
        &self,
        x: &Tensor,
        pos: &[[f32; 3]],
        train: bool,
    ) -> Result<(Vec<[f32; 3]>, Vec<u32>, Tensor)> {
        let n = pos.len();
        let m = ((n as f32 * self.ratio).ceil() as usize).clamp(1, n);
        let idx = farthest_point_sampling(pos, m, 0)?;
        let centres: Vec<[f32; 3]> = idx.iter().map(|&i| pos[i as usize]).collect();
        let (nb, counts) = ball_query(pos, &centres, self.radius, self.k)?;
        let y = group_and_pool(x, pos, &centres, &nb, &counts, self.k, |g| {
            self.mlp.forward_t(g, train)
        })?;
        Ok((centres, idx, y))
    }
}

/// Gathers `[x_j, pos_j − pos_i]` for the (M, k) neighbour table, applies `f` on (M, k, C + 3), max over the
/// first `counts[i]` neighbours of each row.
pub fn group_and_pool(
    x: &Tensor,
    pos: &[[f32; 3]],
    centres: &[[f32; 3]],
    neighbours: &[u32],
    counts: &[usize],
    k: usize,
    f: impl Fn(&Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    let m = centres.len();
    let (n, c) = x.dims2()?;
    if neighbours.len() != m * k
        || counts.len() != m
        || counts.iter().any(|&c| c == 0 || c > k)
        || neighbours.iter().any(|&i| i as usize >= n)
        || pos.len() != n
    {
        return Err(Error::invalid("group: neighbour table does not fit"));
    }
    let ids = Tensor::from_vec(neighbours.to_vec(), m * k, x.device())?;
    let p = pos_tensor(pos, x)?;
    let ctr = pos_tensor(centres, x)?.reshape((m, 1, 3))?;
    // (M, k, 3) relative positions and (M, k, C) features
    let rel = p
        .index_select(&ids, 0)?
        .reshape((m, k, 3))?
        .broadcast_sub(&ctr)?;
    let xj = x.index_select(&ids, 0)?.reshape((m, k, c))?;
    let h = f(&Tensor::cat(&[&xj, &rel], 2)?)?;
    // padded slots get −1e30 so that they never win the max
    let mask: Vec<f32> = (0..m * k)
        .map(|j| if j % k < counts[j / k] { 0.0 } else { -1e30 })
        .collect();
    let mask = Tensor::from_vec(mask, (m, k, 1), x.device())?.to_dtype(h.dtype())?;
    Ok(h.broadcast_add(&mask)?.max(1)?)
}

/// `Σ_j w_j f_j / Σ_j w_j` over the `k` nearest sources with `w = 1 / max(d², 1e-16)` (PyG `knn_interpolate`).
pub fn knn_interpolate(
    x: &Tensor,
    sources: &[[f32; 3]],
    targets: &[[f32; 3]],
    k: usize,
) -> Result<Tensor> {
    let (n, c) = x.dims2()?;
    if n != sources.len() {
        return Err(Error::invalid(
            "knn_interpolate: features and sources differ",
        ));
    }
    let (idx, dist) = knn(sources, targets, k)?;
    let t = targets.len();
    let mut w: Vec<f32> = dist.iter().map(|d| 1.0 / d.max(1e-16)).collect();
    for row in w.chunks_mut(k) {
        let s: f32 = row.iter().sum();
        row.iter_mut().for_each(|v| *v /= s);
    }
    let ids = Tensor::from_vec(idx, t * k, x.device())?;
    let w = Tensor::from_vec(w, (t, k, 1), x.device())?.to_dtype(x.dtype())?;
    // (T, k, C) · (T, k, 1) summed over k
    Ok(x.index_select(&ids, 0)?
        .reshape((t, k, c))?
        .broadcast_mul(&w)?
        .sum(1)?)
}

/// PointNet++ feature propagation: k-NN interpolation (k = 3, or 1 to broadcast a global feature), concat
/// the skip features, [`SharedMlp`].
#[derive(Debug, Clone)]
pub struct FeaturePropagation {
    k: usize,
    mlp: SharedMlp,
}

impl FeaturePropagation {
    /// `channels[0]` = coarse width + skip width.
    pub fn new(k: usize, channels: &[usize], vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            k,
            mlp: SharedMlp::new(channels, MlpOrder::ReluBn, false, vb.pp("mlp"))?,
        })
    }
    /// Coarse features (M, C) at `coarse` → (N, C') at `fine`, with skip features (N, S).
    pub fn forward_t(
        &self,
        x: &Tensor,
        coarse: &[[f32; 3]],
        skip: &Tensor,
        fine: &[[f32; 3]],
        train: bool,
    ) -> Result<Tensor> {
        let h = knn_interpolate(x, coarse, fine, self.k.min(coarse.len()))?;
        self.mlp.forward_t(&Tensor::cat(&[&h, skip], 1)?, train)
    }
}

// ---------------------------------------------------------------------------------------------------------------
// Batched PointNet++ (several clouds of different sizes in one call, one BatchNorm over all of them)
// ---------------------------------------------------------------------------------------------------------------

/// Row ranges of consecutive clouds of `sizes` points.
fn offsets(sizes: &[usize]) -> Vec<usize> {
    let mut o = Vec::with_capacity(sizes.len() + 1);
    o.push(0);
    for s in sizes {
        o.push(o[o.len() - 1] + s);
    }
    o
}

impl SetAbstraction {
    /// Several clouds at once: features (ΣN, C) at `pos` (ΣN rows), cloud `b` being the next `sizes[b]` rows.
    /// FPS and ball query run per cloud, the MLP once over all groups (so BatchNorm sees the whole batch).
    /// Returns the centres (ΣM rows), their per-cloud counts, and features (ΣM, C').
    pub fn forward_batch_t(
        &self,
        x: &Tensor,
        pos: &[[f32; 3]],
        sizes: &[usize],
        train: bool,
    ) -> Result<(Vec<[f32; 3]>, Vec<usize>, Tensor)> {
        let off = offsets(sizes);
        if off[sizes.len()] != pos.len() || sizes.contains(&0) {
            return Err(Error::invalid(format!(
                "set abstraction: cloud sizes {sizes:?} do not cover {} points",
                pos.len()
            )));
        }
        let mut centres = Vec::new();
        let mut counts_out = Vec::with_capacity(sizes.len());
        let mut table = Vec::new();
        let mut counts = Vec::new();
        for (b, &n) in sizes.iter().enumerate() {
            let cloud = &pos[off[b]..off[b + 1]];
            let m = ((n as f32 * self.ratio).ceil() as usize).clamp(1, n);
            let idx = farthest_point_sampling(cloud, m, 0)?;
            let c: Vec<[f32; 3]> = idx.iter().map(|&i| cloud[i as usize]).collect();
            let (nb, cnt) = ball_query(cloud, &c, self.radius, self.k)?;
            table.extend(nb.into_iter().map(|i| i + off[b] as u32));
            counts.extend(cnt);
            centres.extend(c);
            counts_out.push(m);
        }
        let y = group_and_pool(x, pos, &centres, &table, &counts, self.k, |g| {
            self.mlp.forward_t(g, train)
        })?;
        Ok((centres, counts_out, y))
    }
}

/// PointNet++'s global set abstraction: a [`SharedMlp`] on `[x, pos]`, then a max over each cloud's points.
#[derive(Debug, Clone)]
pub struct GlobalAbstraction {
    mlp: SharedMlp,
}

impl GlobalAbstraction {
    /// `channels[0]` must be the feature width + 3.
    pub fn new(channels: &[usize], vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            mlp: SharedMlp::new(channels, MlpOrder::ReluBn, false, vb.pp("mlp"))?,
        })
    }
    /// Features (ΣN, C) at `pos`, clouds of `sizes` → one feature per cloud (B, C').
    pub fn forward_batch_t(
        &self,
        x: &Tensor,
        pos: &[[f32; 3]],
        sizes: &[usize],
        train: bool,
    ) -> Result<Tensor> {
        let h = self
            .mlp
            .forward_t(&Tensor::cat(&[x, &pos_tensor(pos, x)?], 1)?, train)?;
        let off = offsets(sizes);
        let pooled = (0..sizes.len())
            .map(|b| h.narrow(0, off[b], sizes[b])?.max_keepdim(0))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Tensor::cat(&pooled, 0)?)
    }
}

impl FeaturePropagation {
    /// Several clouds at once: coarse features (ΣM, C) at `coarse` (clouds of `coarse_sizes`) interpolated to
    /// `fine` (clouds of `fine_sizes`), concatenated with `skip` (ΣN, S), one MLP over all points.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_batch_t(
        &self,
        x: &Tensor,
        coarse: &[[f32; 3]],
        coarse_sizes: &[usize],
        skip: &Tensor,
        fine: &[[f32; 3]],
        fine_sizes: &[usize],
        train: bool,
    ) -> Result<Tensor> {
        let (co, fo) = (offsets(coarse_sizes), offsets(fine_sizes));
        if coarse_sizes.len() != fine_sizes.len()
            || co[coarse_sizes.len()] != coarse.len()
            || fo[fine_sizes.len()] != fine.len()
        {
            return Err(Error::invalid(
                "feature propagation: cloud sizes do not fit the points",
            ));
        }
        let parts = (0..coarse_sizes.len())
            .map(|b| {
                knn_interpolate(
                    &x.narrow(0, co[b], coarse_sizes[b])?,
                    &coarse[co[b]..co[b + 1]],
                    &fine[fo[b]..fo[b + 1]],
                    self.k.min(coarse_sizes[b]),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let h = Tensor::cat(&parts, 0)?;
        self.mlp.forward_t(&Tensor::cat(&[&h, skip], 1)?, train)
    }
}

/// One set-abstraction level of [`PointNet2Config`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SaLevel {
    /// Fraction of the level's input points kept as centres (FPS).
    pub ratio: f32,
    /// Ball-query radius, metres.
    pub radius: f32,
    /// Neighbours per centre at most.
    pub k: usize,
    /// MLP widths after the input (`[x_j, pos_j − pos_i]`).
    pub mlp: Vec<usize>,
}

/// GarmentNets' PointNet++ segmentation network (PyG `pointnet2_segmentation`): two set abstractions, a global
/// one, three feature propagations back to the input points.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PointNet2Config {
    /// Input feature width (RGB: 3).
    pub in_channels: usize,
    /// The first set abstraction, on the input points.
    pub sa1: SaLevel,
    /// The second set abstraction, on SA1's centres.
    pub sa2: SaLevel,
    /// Global abstraction MLP widths (its input is SA2's width + 3).
    pub global_mlp: Vec<usize>,
    /// FP3 (global → SA2 centres, k = 1), FP2 (→ SA1 centres, k = 3), FP1 (→ input points, k = 3) widths.
    pub fp3: Vec<usize>,
    /// FP2 MLP widths (SA1 centres, k = 3; its input is FP3's width + SA1's width).
    pub fp2: Vec<usize>,
    /// FP1 MLP widths (input points, k = 3; its input is FP2's width + `in_channels`); the last is the output width.
    pub fp1: Vec<usize>,
    /// The released libraries' sampling and grouping (all off by default; on in GarmentNets' `released()`).
    #[serde(default)]
    pub pyg: PygOptions,
}

impl PointNet2Config {
    /// GarmentNets' released sizes (`networks/pointnet2_nocs.py`).
    pub fn paper() -> Self {
        PointNet2Config {
            in_channels: 3,
            sa1: SaLevel {
                ratio: 0.5,
                radius: 0.05,
                k: 64,
                mlp: vec![64, 64, 128],
            },
            sa2: SaLevel {
                ratio: 0.25,
                radius: 0.1,
                k: 64,
                mlp: vec![128, 128, 256],
            },
            global_mlp: vec![256, 512, 1024],
            fp3: vec![256, 256],
            fp2: vec![256, 128],
            fp1: vec![128, 128, 128],
            pyg: PygOptions::default(),
        }
    }

    /// Output width per point.
    pub fn out_channels(&self) -> usize {
        *self.fp1.last().unwrap_or(&0)
    }

    fn check(&self) -> Result<()> {
        let levels = [
            &self.sa1.mlp,
            &self.sa2.mlp,
            &self.global_mlp,
            &self.fp3,
            &self.fp2,
            &self.fp1,
        ];
        if levels.iter().any(|l| l.is_empty()) || self.in_channels == 0 {
            return Err(Error::Config(
                "PointNet++: every level needs MLP widths".into(),
            ));
        }
        for sa in [&self.sa1, &self.sa2] {
            if !(sa.radius > 0.0 && sa.radius.is_finite()) || sa.k == 0 {
                return Err(Error::Config(format!(
                    "PointNet++: bad set abstraction {sa:?}"
                )));
            }
        }
        Ok(())
    }
}

/// One set abstraction's output: centres, per-cloud counts, features.
type SaLevelOut = (Vec<[f32; 3]>, Vec<usize>, Tensor);

fn widths(first: usize, rest: &[usize]) -> Vec<usize> {
    std::iter::once(first).chain(rest.iter().copied()).collect()
}

/// The network of [`PointNet2Config`]. Names: `sa1.*`, `sa2.*`, `sa3.*`, `fp3.*`, `fp2.*`, `fp1.*`.
#[derive(Debug, Clone)]
pub struct PointNet2 {
    pyg: PygOptions,
    sa1: SetAbstraction,
    sa2: SetAbstraction,
    sa3: GlobalAbstraction,
    fp3: FeaturePropagation,
    fp2: FeaturePropagation,
    fp1: FeaturePropagation,
}

impl PointNet2 {
    /// Builds the network.
    pub fn new(cfg: &PointNet2Config, vb: VarBuilder) -> Result<Self> {
        cfg.check()?;
        let c1 = *cfg.sa1.mlp.last().unwrap_or(&0);
        let c2 = *cfg.sa2.mlp.last().unwrap_or(&0);
        let cg = *cfg.global_mlp.last().unwrap_or(&0);
        let f3 = *cfg.fp3.last().unwrap_or(&0);
        let f2 = *cfg.fp2.last().unwrap_or(&0);
        let sa = |l: &SaLevel, cin: usize, name: &str| {
            SetAbstraction::new(
                l.ratio,
                l.radius,
                l.k,
                &widths(cin + 3, &l.mlp),
                vb.pp(name),
            )
        };
        Ok(Self {
            pyg: cfg.pyg,
            sa1: sa(&cfg.sa1, cfg.in_channels, "sa1")?,
            sa2: sa(&cfg.sa2, c1, "sa2")?,
            sa3: GlobalAbstraction::new(&widths(c2 + 3, &cfg.global_mlp), vb.pp("sa3"))?,
            fp3: FeaturePropagation::new(1, &widths(cg + c2, &cfg.fp3), vb.pp("fp3"))?,
            fp2: FeaturePropagation::new(3, &widths(f3 + c1, &cfg.fp2), vb.pp("fp2"))?,
            fp1: FeaturePropagation::new(3, &widths(f2 + cfg.in_channels, &cfg.fp1), vb.pp("fp1"))?,
        })
    }

    /// Clouds of `sizes` points (features (ΣN, C) at `pos`) → per-point features (ΣN, C') and the global
    /// feature of each cloud (B, C_g).
    pub fn forward_t(
        &self,
        x: &Tensor,
        pos: &[[f32; 3]],
        sizes: &[usize],
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        self.forward_with_starts_t(x, pos, sizes, None, train)
    }

    /// The global abstraction and the three feature propagations after the two set abstractions `l1`, `l2`
    /// (centres, per-cloud counts, features).
    fn propagate_t(
        &self,
        x: &Tensor,
        pos: &[[f32; 3]],
        sizes: &[usize],
        (p1, s1, x1): SaLevelOut,
        (p2, s2, x2): SaLevelOut,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let g = self.sa3.forward_batch_t(&x2, &p2, &s2, train)?;
        // The global feature sits at each cloud's origin-free "centre": with k = 1 it is broadcast to every point.
        let origins = vec![[0f32; 3]; sizes.len()];
        let ones = vec![1usize; sizes.len()];
        let h3 = self
            .fp3
            .forward_batch_t(&g, &origins, &ones, &x2, &p2, &s2, train)?;
        let h2 = self
            .fp2
            .forward_batch_t(&h3, &p2, &s2, &x1, &p1, &s1, train)?;
        let h1 = self
            .fp1
            .forward_batch_t(&h2, &p1, &s1, x, pos, sizes, train)?;
        Ok((h1, g))
    }
}
