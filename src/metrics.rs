//! The tracking metrics exactly as GarmentTracking's `eval_tracking.py` computes them.
//!
//! All functions take and return metres; [`Summary`] reports centimetres, as the papers' tables do.
//! - [`d_nocs`]: predicted and GT NOCS mapped to metres with the category's canonical box,
//!   `p_m = (p − 0.5)·L + c` (`L` the box's longest edge, `c` its centre), then the mean per-point L2 distance.
//! - [`d_nocs_mirror`]: the same, minimised over the garment's two mirror planes (left/right, front/back): how far
//!   the prediction is from the GT labelling or from one of its mirror images (not in the papers; docs/results.md,
//!   "Symmetric garments").
//! - [`d_chamfer`]: `½ (mean_x min_y ‖x−y‖ + mean_y min_x ‖x−y‖)`, unsquared, in task space, over the mesh query
//!   points.
//! - [`d_corr`]: mean over index-aligned query points of `‖pred_j − gt_j‖`.
//! - [`accuracy`]: `A@t` = the fraction of frames with `D_corr ≤ t` (inclusive); a NaN frame stays in the
//!   denominator, so it counts as a failure. Means over frames skip NaN (pandas' default).
//!
//! ```
//! use gaptdar::metrics::{d_corr, accuracy};
//! let pred = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
//! let gt = [[0.0, 0.03, 0.0], [1.0, 0.0, 0.04]];
//! assert!((d_corr(&pred, &gt).unwrap() - 0.035).abs() < 1e-7);
//! assert_eq!(accuracy(&[0.02, 0.03, 0.2, f64::NAN], 0.03), 0.5);
//! ```

use crate::data::sample::SurfaceSamples;
use crate::data::Aabb;
use crate::geom::knn::{dist, NearestNeighbors};
use crate::{Error, Result};
use std::collections::BTreeMap;

/// The A@t thresholds of GarmentTracking's evaluation, metres.
pub const ACCURACY_THRESHOLDS_M: [f64; 5] = [0.03, 0.05, 0.08, 0.10, 0.15];

fn same_len(a: usize, b: usize, what: &str) -> Result<()> {
    if a != b {
        return Err(Error::invalid(format!(
            "{what}: {a} predictions for {b} ground-truth points"
        )));
    }
    if a == 0 {
        return Err(Error::invalid(format!("{what}: no points")));
    }
    Ok(())
}

/// Maps NOCS in \[0,1\]³ to the category's canonical metric frame: `(p − 0.5)·L + c`.
pub fn nocs_to_metric(p: [f32; 3], aabb: &Aabb) -> [f64; 3] {
    let edge = (0..3)
        .map(|k| f64::from(aabb[1][k]) - f64::from(aabb[0][k]))
        .fold(f64::MIN, f64::max);
    std::array::from_fn(|k| {
        let c = (f64::from(aabb[0][k]) + f64::from(aabb[1][k])) / 2.0;
        (f64::from(p[k]) - 0.5) * edge + c
    })
}

/// D_nocs in metres: the mean distance between predicted and GT NOCS after mapping both to metres.
pub fn d_nocs(pred: &[[f32; 3]], gt: &[[f32; 3]], aabb: &Aabb) -> Result<f64> {
    same_len(pred.len(), gt.len(), "D_nocs")?;
    let sum: f64 = pred
        .iter()
        .zip(gt)
        .map(|(p, g)| {
            let (a, b) = (nocs_to_metric(*p, aabb), nocs_to_metric(*g, aabb));
            (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
        })
        .sum();
    Ok(sum / pred.len() as f64)
}

/// D_nocs (metres) up to the mirror symmetries every garment template has: the least [`d_nocs`] over the
/// prediction and its reflections through the canonical box's mid-planes `x = c_x` (left/right) and `z = c_z`
/// (front/back), each reflection applied to the whole frame. A gap between it and [`d_nocs`] measures predictions
/// that picked a mirror image of the labelling (front and back panels share one outline, so one frame alone cannot
/// tell them apart).
pub fn d_nocs_mirror(pred: &[[f32; 3]], gt: &[[f32; 3]], aabb: &Aabb) -> Result<f64> {
    let sums = mirrored_nocs_sums(pred, gt, aabb)?;
    Ok(sums.iter().copied().fold(f64::INFINITY, f64::min) / pred.len() as f64)
}

/// Σ per-point metric NOCS distance of the prediction (index 0: as predicted, the sum [`d_nocs`] takes; 1: mirrored
/// in x; 2: in z; 3: both) to the GT, in one pass.
fn mirrored_nocs_sums(pred: &[[f32; 3]], gt: &[[f32; 3]], aabb: &Aabb) -> Result<[f64; 4]> {
    same_len(pred.len(), gt.len(), "D_nocs")?;
    let centre: [f64; 3] =
        std::array::from_fn(|k| (f64::from(aabb[0][k]) + f64::from(aabb[1][k])) / 2.0);
    let mut sums = [0.0f64; 4];
    for (p, g) in pred.iter().zip(gt) {
        let (a, b) = (nocs_to_metric(*p, aabb), nocs_to_metric(*g, aabb));
        for (m, sum) in sums.iter_mut().enumerate() {
            let mut q = a;
            if m & 1 == 1 {
                q[0] = 2.0 * centre[0] - q[0];
            }
            if m & 2 == 2 {
                q[2] = 2.0 * centre[2] - q[2];
            }
            *sum += (0..3).map(|k| (q[k] - b[k]).powi(2)).sum::<f64>().sqrt();
        }
    }
    Ok(sums)
}

/// D_corr in metres: mean distance between index-aligned predicted and GT query positions.
pub fn d_corr(pred: &[[f32; 3]], gt: &[[f32; 3]]) -> Result<f64> {
    same_len(pred.len(), gt.len(), "D_corr")?;
    Ok(pred.iter().zip(gt).map(|(p, g)| dist(*p, *g)).sum::<f64>() / pred.len() as f64)
}

/// D_chamf in metres: the symmetric, unsquared Chamfer distance (average of the two directional means).
///
/// A prediction with a non-finite point has no meaningful nearest neighbours: the result is NaN, which the
/// aggregate treats as a failed frame, as the Python evaluation does.
pub fn d_chamfer(pred: &[[f32; 3]], gt: &[[f32; 3]]) -> Result<f64> {
    if pred.is_empty() || gt.is_empty() {
        return Err(Error::invalid("D_chamf: empty point set"));
    }
    if pred.iter().flatten().any(|x| !x.is_finite()) {
        return Ok(f64::NAN);
    }
    Ok(0.5 * (chamfer_directed(pred, gt)? + chamfer_directed(gt, pred)?))
}

/// One direction of [`d_chamfer`]: the mean distance (metres) from each point of `from` to its nearest point of
/// `to` (finite points; `from` non-empty). `chamfer_directed(pred, gt)` is D_chamf's accuracy term,
/// `chamfer_directed(gt, pred)` its completeness term.
pub fn chamfer_directed(from: &[[f32; 3]], to: &[[f32; 3]]) -> Result<f64> {
    let nn = NearestNeighbors::new(to)?;
    Ok(from.iter().map(|&p| nn.nearest(p).1).sum::<f64>() / from.len() as f64)
}

/// A@t: the fraction of frames whose `D_corr ≤ t`; NaN frames count as failures.
pub fn accuracy(d_corr_per_frame: &[f64], t: f64) -> f64 {
    if d_corr_per_frame.is_empty() {
        return f64::NAN;
    }
    d_corr_per_frame.iter().filter(|&&d| d <= t).count() as f64 / d_corr_per_frame.len() as f64
}

/// The standard error of the mean of per-video values: the sample standard deviation (n − 1) over √n. A cell
/// of a few videos is decided by its worst one (a mirror swap that never recovers costs ~30 cm on its frames), so
/// eval reports this beside the pooled means to say how far they could move with other videos of the same kind.
/// `None` below two values; NaN values propagate.
pub fn standard_error(values: &[f64]) -> Option<f64> {
    let n = values.len();
    if n < 2 {
        return None;
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    Some((var / n as f64).sqrt())
}

/// The metrics of one tracked frame, metres.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FrameRecord {
    /// The sample key of the frame the prediction is for.
    pub key: String,
    /// [`d_nocs`] of the frame's point NOCS, metres.
    pub d_nocs: f64,
    /// [`d_nocs_mirror`] of the frame's point NOCS, metres (absent in records written before it existed).
    #[serde(default = "nan", skip_serializing_if = "is_nan")]
    pub d_nocs_mirror: f64,
    /// [`d_chamfer`] of the predicted mesh query positions, metres.
    pub d_chamf: f64,
    /// [`d_corr`] of the predicted mesh query positions, metres.
    pub d_corr: f64,
    /// Chamfer distance of a model's reconstructed surface to the GT mesh (GarmentNets), where it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub surface_chamf: Option<f64>,
    /// Angle (degrees, sign-free: a plane has no sign) between a model's projection plane and the frame's GT plane
    /// (GaPT-DAR), where it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plane_angle_deg: Option<f64>,
    /// Mesh queries a model's 2D deformation put outside its depth grid (GaPT-DAR), where it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub queries_outside: Option<usize>,
}

impl FrameRecord {
    /// Computes all three metrics for one frame: point NOCS (pred, GT), and mesh query positions (pred, GT).
    pub fn compute(
        key: impl Into<String>,
        pred_nocs: &[[f32; 3]],
        gt_nocs: &[[f32; 3]],
        pred_points: &[[f32; 3]],
        gt_points: &[[f32; 3]],
        aabb: &Aabb,
    ) -> Result<FrameRecord> {
        // One pass for both NOCS errors: the unmirrored sum is D_nocs's, in the same order.
        let sums = mirrored_nocs_sums(pred_nocs, gt_nocs, aabb)?;
        let n = pred_nocs.len() as f64;
        Ok(FrameRecord {
            key: key.into(),
            d_nocs: sums[0] / n,
            d_nocs_mirror: sums.iter().copied().fold(f64::INFINITY, f64::min) / n,
            d_chamf: d_chamfer(pred_points, gt_points)?,
            d_corr: d_corr(pred_points, gt_points)?,
            surface_chamf: None,
            plane_angle_deg: None,
            queries_outside: None,
        })
    }
}

/// Means over frames (NaN skipped) and accuracies, in centimetres, as the papers report them.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    /// Number of frames summarised.
    pub frames: usize,
    /// Frames with a NaN metric.
    pub nan_frames: usize,
    /// Mean D_nocs over frames, centimetres.
    pub d_nocs_cm: f64,
    /// Mean [`d_nocs_mirror`] over frames, centimetres (NaN for records without it).
    #[serde(default = "nan")]
    pub d_nocs_mirror_cm: f64,
    /// Mean D_chamf over frames, centimetres.
    pub d_chamf_cm: f64,
    /// Mean D_corr over frames, centimetres.
    pub d_corr_cm: f64,
    /// `"A@3cm"` → fraction of frames, for each of [`ACCURACY_THRESHOLDS_M`].
    pub accuracy: BTreeMap<String, f64>,
    /// Mean reconstructed-surface Chamfer distance (cm) over the frames that have one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub surface_chamf_cm: Option<f64>,
    /// Mean projection-plane angle to the GT plane (degrees) over the frames that have one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plane_angle_deg: Option<f64>,
}

impl Summary {
    /// The metric keys the `track` and `eval` examples write: `D_nocs`, `D_chamf_cm`, `D_corr_cm` (cm) and
    /// `A_<t>cm` for every threshold of [`ACCURACY_THRESHOLDS_M`] (NaN, written as JSON null, where missing).
    pub fn metric_fields(&self) -> serde_json::Map<String, serde_json::Value> {
        let mut m = serde_json::Map::new();
        m.insert("D_nocs".into(), self.d_nocs_cm.into());
        m.insert("D_nocs_mirror".into(), self.d_nocs_mirror_cm.into());
        m.insert("D_chamf_cm".into(), self.d_chamf_cm.into());
        m.insert("D_corr_cm".into(), self.d_corr_cm.into());
        if let Some(c) = self.surface_chamf_cm {
            m.insert("surface_chamf_cm".into(), c.into());
        }
        if let Some(a) = self.plane_angle_deg {
            m.insert("plane_angle_deg".into(), a.into());
        }
        for t in ACCURACY_THRESHOLDS_M {
            let cm = (t * 100.0).round();
            let a = self
                .accuracy
                .get(&format!("A@{cm}cm"))
                .copied()
                .unwrap_or(f64::NAN);
            m.insert(format!("A_{cm}cm"), a.into());
        }
        m
    }
}

fn nan() -> f64 {
    f64::NAN
}

fn is_nan(v: &f64) -> bool {
    v.is_nan()
}

fn nan_mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v
        .filter(|x| !x.is_nan())
        .fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}

/// Per-frame records and their summary; serialises to the JSON that `eval` writes.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Report {
    /// The summary of `records`.
    pub summary: Summary,
    /// One record per evaluated frame.
    pub records: Vec<FrameRecord>,
}

impl Report {
    /// Summarises records as `eval_tracking.py` does.
    pub fn new(records: Vec<FrameRecord>) -> Report {
        let corr: Vec<f64> = records.iter().map(|r| r.d_corr).collect();
        let accuracy = ACCURACY_THRESHOLDS_M
            .iter()
            .map(|&t| (format!("A@{}cm", (t * 100.0).round()), accuracy(&corr, t)))
            .collect();
        let summary = Summary {
            frames: records.len(),
            nan_frames: records
                .iter()
                .filter(|r| r.d_nocs.is_nan() || r.d_chamf.is_nan() || r.d_corr.is_nan())
                .count(),
            d_nocs_cm: 100.0 * nan_mean(records.iter().map(|r| r.d_nocs)),
            d_nocs_mirror_cm: 100.0 * nan_mean(records.iter().map(|r| r.d_nocs_mirror)),
            d_chamf_cm: 100.0 * nan_mean(records.iter().map(|r| r.d_chamf)),
            d_corr_cm: 100.0 * nan_mean(records.iter().map(|r| r.d_corr)),
            accuracy,
            surface_chamf_cm: records
                .iter()
                .any(|r| r.surface_chamf.is_some())
                .then(|| 100.0 * nan_mean(records.iter().filter_map(|r| r.surface_chamf))),
            plane_angle_deg: records
                .iter()
                .any(|r| r.plane_angle_deg.is_some())
                .then(|| nan_mean(records.iter().filter_map(|r| r.plane_angle_deg))),
        };
        Report { summary, records }
    }

    /// The report as pretty JSON (NaN written as `null`, since JSON has no NaN).
    pub fn to_json(&self) -> Result<String> {
        Ok(serde_json::to_string_pretty(self)?)
    }
}

/// The angle in degrees between two planes' normals, sign-free (`acos |n̂·m̂|`, in [0°, 90°]); NaN for a zero
/// or non-finite normal.
pub fn plane_angle_deg(n: [f32; 3], m: [f32; 3]) -> f64 {
    let (n, m) = (n.map(f64::from), m.map(f64::from));
    let dot = n[0] * m[0] + n[1] * m[1] + n[2] * m[2];
    let len = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let c = dot.abs() / (len(n) * len(m));
    if c.is_finite() {
        c.min(1.0).acos().to_degrees()
    } else {
        f64::NAN
    }
}

/// Chamfer distance (metres, symmetric, as D_chamf) between a reconstructed task-space surface (`verts`, `faces`) and the frame's
/// GT mesh, each sampled at 10 000 area-weighted points (GarmentNets' `chamfer_symmetrical_sim_no_hole`); NaN
/// for an empty surface.
pub fn surface_chamfer(
    verts: &[[f32; 3]],
    faces: &[[u32; 3]],
    gt: &crate::data::Mesh,
    seed: u64,
) -> Result<f64> {
    const SAMPLES: usize = 10_000;
    if faces.is_empty() {
        return Ok(f64::NAN);
    }
    let pred = SurfaceSamples::new(verts, faces, SAMPLES, seed)?.eval(verts);
    let truth =
        SurfaceSamples::new(&gt.verts, &gt.faces, SAMPLES, seed.wrapping_add(1))?.eval(&gt.verts);
    d_chamfer(&pred, &truth)
}
