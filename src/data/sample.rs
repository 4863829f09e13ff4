//! From a frame to model inputs: foreground filtering, voxel-unique downsampling, fixed-count sampling, surface
//! samples of the canonical mesh with exact correspondences, Y rotation, first-frame NOCS noise and frame-keep
//! subsampling. Every random choice takes an explicit seed.
//!
//! ```
//! use gaptdar::data::sample::{voxel_unique, sample_indices, SurfaceSamples};
//! let pts = [[0.0, 0.0, 0.0], [0.001, 0.0, 0.0], [0.01, 0.0, 0.0]];
//! assert_eq!(voxel_unique(&pts, 0.0025).unwrap(), vec![0, 2]);
//! assert_eq!(sample_indices(3, 5, 7).len(), 5);
//! // Two triangles of a unit square, 100 samples: positions on any deformed copy of the mesh correspond.
//! let verts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]];
//! let faces = [[0, 1, 2], [0, 2, 3]];
//! let s = SurfaceSamples::new(&verts, &faces, 100, 0).unwrap();
//! assert_eq!(s.eval(&verts).len(), 100);
//! ```

use crate::data::Frame;
use crate::geom::knn::check_points;
use crate::{Error, Result};
use rand::seq::index;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::collections::HashSet;

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// One point per occupied voxel of size `voxel` (coordinates `floor(p / voxel)`), the first in input order —
/// GarmentTracking's `ME.utils.sparse_quantize(pos / voxel, return_index=True)`. Returns indices, ascending.
pub fn voxel_unique(points: &[[f32; 3]], voxel: f32) -> Result<Vec<usize>> {
    crate::geom::knn::check_points(points, "voxel downsampling")?;
    if !(voxel > 0.0 && voxel.is_finite()) {
        return Err(Error::invalid(format!(
            "voxel size must be positive, got {voxel}"
        )));
    }
    let mut seen = HashSet::with_capacity(points.len());
    let mut keep = Vec::new();
    for (i, p) in points.iter().enumerate() {
        let key = p.map(|x| (x / voxel).floor() as i64);
        if seen.insert(key) {
            keep.push(i);
        }
    }
    Ok(keep)
}

/// `count` indices into `0..n`: without replacement when `n ≥ count` (a seeded random subset, in random order),
/// otherwise every index once followed by `count − n` seeded draws with replacement. Empty if `n == 0`.
pub fn sample_indices(n: usize, count: usize, seed: u64) -> Vec<usize> {
    if n == 0 {
        return Vec::new();
    }
    let mut r = rng(seed);
    if n >= count {
        return index::sample(&mut r, n, count).into_vec();
    }
    let mut v: Vec<usize> = (0..n).collect();
    v.extend((0..count - n).map(|_| r.random_range(0..n)));
    v
}

/// Points on a triangle mesh, chosen with probability proportional to triangle area, stored as (face,
/// barycentric) pairs so that the same samples can be placed on any vertex array of the same topology: the
/// canonical (NOCS) mesh, or the task-space mesh of any frame — exact cross-frame correspondences.
#[derive(Debug, Clone, PartialEq)]
pub struct SurfaceSamples {
    /// The mesh's triangles (vertex indices), shared by every vertex array the samples are placed on.
    pub faces: Vec<[u32; 3]>,
    /// Face index of each sample.
    pub face: Vec<u32>,
    /// Barycentric weights of each sample (sum 1).
    pub bary: Vec<[f32; 3]>,
}

fn tri_area(a: [f32; 3], b: [f32; 3], c: [f32; 3]) -> f64 {
    let u: [f64; 3] = std::array::from_fn(|k| f64::from(b[k]) - f64::from(a[k]));
    let v: [f64; 3] = std::array::from_fn(|k| f64::from(c[k]) - f64::from(a[k]));
    let x = [
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ];
    0.5 * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt()
}

impl SurfaceSamples {
    /// Draws `count` area-weighted samples on the mesh `(verts, faces)`; areas are measured on `verts` (the
    /// canonical mesh in GarmentTracking).
    pub fn new(verts: &[[f32; 3]], faces: &[[u32; 3]], count: usize, seed: u64) -> Result<Self> {
        crate::geom::knn::check_points(verts, "surface sampling")?;
        if let Some(f) = faces.iter().flatten().find(|&&i| i as usize >= verts.len()) {
            return Err(Error::invalid(format!(
                "face index {f} out of range for {} vertices",
                verts.len()
            )));
        }
        let mut cum = Vec::with_capacity(faces.len());
        let mut total = 0.0f64;
        for f in faces {
            total += tri_area(
                verts[f[0] as usize],
                verts[f[1] as usize],
                verts[f[2] as usize],
            );
            cum.push(total);
        }
        if total.is_nan() || total <= 0.0 {
            return Err(Error::invalid("surface sampling: the mesh has no area"));
        }
        let mut r = rng(seed);
        let mut face = Vec::with_capacity(count);
        let mut bary = Vec::with_capacity(count);
        for _ in 0..count {
            let t = r.random::<f64>() * total;
            let fi = cum.partition_point(|&c| c <= t).min(faces.len() - 1);
            // Uniform on the triangle (Osada et al. 2002).
            let (r1, r2) = (r.random::<f32>().sqrt(), r.random::<f32>());
            face.push(fi as u32);
            bary.push([1.0 - r1, r1 * (1.0 - r2), r1 * r2]);
        }
        Ok(SurfaceSamples {
            faces: faces.to_vec(),
            face,
            bary,
        })
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.face.len()
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.face.is_empty()
    }

    /// The sample positions on a vertex array of the same topology.
    pub fn eval(&self, verts: &[[f32; 3]]) -> Vec<[f32; 3]> {
        self.face
            .iter()
            .zip(&self.bary)
            .map(|(&fi, w)| {
                let f = self.faces[fi as usize];
                std::array::from_fn(|k| {
                    w[0] * verts[f[0] as usize][k]
                        + w[1] * verts[f[1] as usize][k]
                        + w[2] * verts[f[2] as usize][k]
                })
            })
            .collect()
    }
}

pub use crate::geom::rotate_y;

/// The first-frame noise of the robustness study (GaPT-DAR Table 3, following GarmentTracking's
/// `predict_tracking_noise.yaml`). Point NOCS: `y' = (y − 0.5)⊙s + 0.5 + o + n` with one `s ~ U(a,b)³`, one
/// `o ~ U(0, o_max)³` and per-point `n ~ N(0, σ²)`; mesh NOCS: `q' = (q − 0.5)⊙s_m + 0.5`. Nothing is clipped.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NocsNoise {
    /// Range `(a, b)` of the per-axis point-NOCS scale `s ~ U(a, b)³`.
    pub pc_scale: (f32, f32),
    /// Upper bound of the per-axis point-NOCS offset `o ~ U(0, o_max)³`, in NOCS units.
    pub pc_offset_max: f32,
    /// Standard deviation `σ` of the per-point Gaussian noise `n`, in NOCS units.
    pub pc_sigma: f32,
    /// Range `(a, b)` of the per-axis mesh-NOCS scale `s_m ~ U(a, b)³`.
    pub mesh_scale: (f32, f32),
}

impl NocsNoise {
    /// Noise level 0 (none) to 3, as Table 3: 1x = scale [0.8,1.2], offset [0,0.1], σ 0.05; 2x and 3x widen
    /// each linearly.
    pub fn level(level: u32) -> Result<NocsNoise> {
        match level {
            0..=3 => Ok(NocsNoise::scaled(level as f32)),
            _ => Err(Error::invalid(format!("noise level {level} (0 to 3)"))),
        }
    }

    /// The 1x ranges times `k ≥ 0` (any real scale; [`NocsNoise::level`] is the integer levels): scale
    /// `[1 − 0.2k, 1 + 0.2k]`, offset `[0, 0.1k]`, σ `0.05k`.
    pub fn scaled(k: f32) -> NocsNoise {
        let s = 0.2 * k;
        NocsNoise {
            pc_scale: (1.0 - s, 1.0 + s),
            pc_offset_max: 0.1 * k,
            pc_sigma: 0.05 * k,
            mesh_scale: (1.0 - s, 1.0 + s),
        }
    }

    fn uniform3(r: &mut ChaCha8Rng, (a, b): (f32, f32)) -> [f32; 3] {
        std::array::from_fn(|_| if b > a { r.random_range(a..b) } else { a })
    }

    /// Whether this is level 0: no noise at all.
    pub fn is_none(&self) -> bool {
        self.pc_scale == (1.0, 1.0)
            && self.pc_offset_max == 0.0
            && self.pc_sigma == 0.0
            && self.mesh_scale == (1.0, 1.0)
    }

    /// Noised point NOCS (draw order s, o, n as in GarmentTracking). Level 0 returns the input bit-exactly.
    pub fn apply_points(&self, nocs: &[[f32; 3]], seed: u64) -> Vec<[f32; 3]> {
        if self.is_none() {
            return nocs.to_vec();
        }
        let mut r = rng(seed);
        let s = Self::uniform3(&mut r, self.pc_scale);
        let o = Self::uniform3(&mut r, (0.0, self.pc_offset_max));
        let normal = Normal::new(0.0f32, self.pc_sigma.max(0.0)).ok();
        nocs.iter()
            .map(|y| {
                std::array::from_fn(|k| {
                    let n = normal.map_or(0.0, |d| d.sample(&mut r));
                    (y[k] - 0.5) * s[k] + 0.5 + o[k] + n
                })
            })
            .collect()
    }

    /// Noised mesh NOCS queries (one global scale, no offset).
    pub fn apply_mesh(&self, nocs: &[[f32; 3]], seed: u64) -> Vec<[f32; 3]> {
        if self.mesh_scale == (1.0, 1.0) {
            return nocs.to_vec();
        }
        let mut r = rng(seed);
        let s = Self::uniform3(&mut r, self.mesh_scale);
        nocs.iter()
            .map(|q| std::array::from_fn(|k| (q[k] - 0.5) * s[k] + 0.5))
            .collect()
    }
}

/// The frame-keep study (GaPT-DAR §5.4): keep a fraction `ratio` of a video's `n` frames, chosen at random but
/// always keeping the first and last, so the duration stays the same. Returns sorted positions in `0..n`.
/// `ratio` is 1, 1/2, 1/4, 1/6 or 1/8 in the paper; any value in (0, 1] is accepted.
pub fn keep_frames(n: usize, ratio: f64, seed: u64) -> Result<Vec<usize>> {
    if !(ratio > 0.0 && ratio <= 1.0) {
        return Err(Error::invalid(format!(
            "frame-keep ratio must be in (0, 1], got {ratio}"
        )));
    }
    if n <= 2 {
        return Ok((0..n).collect());
    }
    let k = ((n as f64 * ratio).round() as usize).clamp(2, n);
    let mut r = rng(seed);
    let mut mid = index::sample(&mut r, n - 2, k - 2).into_vec();
    mid.iter_mut().for_each(|i| *i += 1);
    mid.push(0);
    mid.push(n - 1);
    mid.sort_unstable();
    Ok(mid)
}

/// One frame's model input: sampled garment points with colours and their GT NOCS.
#[derive(Debug, Clone, PartialEq)]
pub struct SampledFrame {
    /// The frame's sample key.
    pub key: String,
    /// Task-space points, metres.
    pub points: Vec<[f32; 3]>,
    /// Their colours in \[0,1\].
    pub rgb: Vec<[f32; 3]>,
    /// Their GT NOCS.
    pub gt_nocs: Vec<[f32; 3]>,
}

/// The model-input sampling of one cloud, as indices into `points`: `presample` random points, one per `voxel`
/// cell, then `count` of those (with replacement when fewer) — GarmentTracking's pipeline, which
/// [`sample_frame`] runs on a frame's garment points and a live caller runs on its own cloud.
pub fn sample_points(
    points: &[[f32; 3]],
    presample: usize,
    voxel: f32,
    count: usize,
    seed: u64,
) -> Result<Vec<usize>> {
    if points.is_empty() {
        return Err(Error::invalid("no points to sample"));
    }
    let pre = sample_indices(points.len(), presample.min(points.len()), seed);
    let pts: Vec<[f32; 3]> = pre.iter().map(|&i| points[i]).collect();
    let keep = voxel_unique(&pts, voxel)?;
    let pick = sample_indices(keep.len(), count, seed.wrapping_add(1));
    Ok(pick.iter().map(|&j| pre[keep[j]]).collect())
}

/// GarmentTracking's per-frame input pipeline: garment points (cls 0) → `presample` of them at random → one
/// per `voxel` cell → `count` at random (seeded). Where fewer than `count` cells are occupied, points repeat
/// (GarmentTracking asserts instead; small synthetic frames need the padding).
pub fn sample_frame(
    frame: &Frame,
    presample: usize,
    voxel: f32,
    count: usize,
    seed: u64,
) -> Result<SampledFrame> {
    let fg = frame.foreground();
    if fg.is_empty() {
        return Err(Error::invalid(format!(
            "frame {}: no garment points (cls 0)",
            frame.key
        )));
    }
    let all: Vec<[f32; 3]> = fg.iter().map(|&i| frame.points[i]).collect();
    check_points(&all, &format!("frame {} points", frame.key))?;
    let idx: Vec<usize> = sample_points(&all, presample, voxel, count, seed)?
        .into_iter()
        .map(|j| fg[j])
        .collect();
    Ok(SampledFrame {
        key: frame.key.clone(),
        points: idx.iter().map(|&i| frame.points[i]).collect(),
        rgb: idx
            .iter()
            .map(|&i| frame.rgb[i].map(|c| f32::from(c) / 255.0))
            .collect(),
        gt_nocs: idx.iter().map(|&i| frame.nocs[i]).collect(),
    })
}
